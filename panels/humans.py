"""3D View sidebar, tab "Humans"."""
import bpy

from ..core.body.anny_phenotypes import ANNY_PHENOTYPES


class EDITABLE_HUMANS_PT_main(bpy.types.Panel):
    bl_idname = "EDITABLE_HUMANS_PT_main"
    bl_label = "Editable Humans"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "Humans"

    def draw(self, context):
        layout = self.layout
        settings = context.scene.editable_humans_new_body
        column = layout.column(align=True)
        column.label(text="New body (Anny)")
        for name in ANNY_PHENOTYPES:
            column.prop(settings, name, slider=True)
        operator = layout.operator("editable_humans.add_body", icon="OUTLINER_OB_ARMATURE")
        for name in ANNY_PHENOTYPES:
            setattr(operator, name, getattr(settings, name))
        avatar = context.active_object
        if avatar is not None and avatar.editable_humans.role != "NONE":
            box = layout.box()
            box.label(text=f"{avatar.name}: {avatar.editable_humans.body_kind} "
                           f"{avatar.editable_humans.role.lower()}")
