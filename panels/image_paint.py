"""Image Editor sidebar, tab "Humans": paint on the avatar's rendered views and refit its texture."""
import bpy

from .humans import job_and_column, refit_settings


class EDITABLE_HUMANS_PT_image_paint(bpy.types.Panel):
    bl_idname = "EDITABLE_HUMANS_PT_image_paint"
    bl_label = "Paint and Refit"
    bl_space_type = "IMAGE_EDITOR"
    bl_region_type = "UI"
    bl_category = "Humans"

    def draw(self, context):
        from ..operators.paint import BODY, FINGERPRINT

        column, avatar = job_and_column(self.layout, context)
        if avatar is None:
            column.label(text="Select an avatar in the 3D View", icon="INFO")
            return
        settings = avatar.armature.editable_humans
        column.label(text=f"Avatar: {avatar.armature.name}", icon="OUTLINER_OB_ARMATURE")
        column.prop(settings, "views")
        column.prop(settings, "view_resolution")
        operator = column.operator("editable_humans.render_views", icon="RENDER_STILL")
        operator.views, operator.resolution = settings.views, settings.view_resolution
        space = context.space_data
        image = getattr(space, "image", None)
        if image is None or FINGERPRINT not in image:
            column.label(text="Show one of the rendered views to paint it", icon="INFO")
            return
        if image.get(BODY) != avatar.body:  # the refit works on the active avatar
            owner = image.get(BODY)
            column.label(text=f"This view shows '{owner.parent.name if owner and owner.parent else 'another avatar'}': "
                              f"make it active in the 3D View to refit it", icon="ERROR")
            return
        column.prop(space, "ui_mode", text="Mode")  # Paint: Blender's texture paint on the view
        refit_settings(column, settings)
        for text, chosen in (("Refit Texture (All Views)", ""), ("Refit Texture (This View)", image.name)):
            operator = column.operator("editable_humans.refit_texture", text=text, icon="TPAINT_HLT")
            operator.image, operator.steps, operator.only_changed = chosen, settings.refit_steps, settings.refit_only_changed
