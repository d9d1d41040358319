"""3D View sidebar, tab "Humans": the running job, then avatar, fit, edit, paint, pose and output
sections for the active avatar (state lives on its objects; the panel only shows it)."""
import bpy

from ..core.body.anny_phenotypes import ANNY_PHENOTYPES
from ..properties import EXTRACT_SETTINGS, FIT_SAMPLING


def _draw_job(layout) -> bool:
    """Progress bar and Cancel for the running long job; True while one runs."""
    from ..operators import long_job

    job = long_job.unfinished_job()
    if job is None:
        return False
    row = layout.row(align=True)
    fraction = job.progress.fraction if job.progress is not None else 0.0
    text = f"{job.label}: {job.progress}" if job.progress is not None else f"{job.label}: starting"
    if job.cancelled_but_running:
        text = f"{job.label}: cancelled, ending its current step"
    row.progress(factor=fraction, type="BAR", text=text)
    row.operator("editable_humans.cancel_job", text="", icon="CANCEL")
    return True


def job_and_column(layout, context):
    """Draws the running job's row; returns a column below it (greyed out while a job runs) and
    the active avatar (None without one): how every Humans panel starts."""
    from ..avatars import avatar_of

    busy = _draw_job(layout)
    column = layout.column()
    column.enabled = not busy
    return column, avatar_of(context.active_object)


class EDITABLE_HUMANS_PT_main(bpy.types.Panel):
    bl_idname = "EDITABLE_HUMANS_PT_main"
    bl_label = "Editable Humans"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "Humans"

    def draw(self, context):
        column, avatar = job_and_column(self.layout, context)

        header, body = column.panel("editable_humans_new", default_closed=avatar is not None)
        header.label(text="New Avatar", icon="ADD")
        if body:
            settings = context.scene.editable_humans_new_body
            shape = body.column(align=True)
            for name in ANNY_PHENOTYPES:
                shape.prop(settings, name, slider=True)
            start = context.scene.editable_humans_new_avatar
            row = body.row(align=True)
            row.prop(start, "subject")
            operator = row.operator("editable_humans.new_avatar", text="From Entry", icon="OUTLINER_OB_ARMATURE")
            operator.source, operator.subject = "DICTIONARY", start.subject
            row = body.row(align=True)
            row.prop(start, "seed_geometry", text="Geometry")
            row.prop(start, "seed_texture", text="Texture")
            operator = row.operator("editable_humans.new_avatar", text="Random", icon="MOD_NOISE")
            operator.source = "SAMPLE"
            operator.seed_geometry, operator.seed_texture = start.seed_geometry, start.seed_texture
            body.operator("editable_humans.import_scan", text="Import Scan and Fit...", icon="IMPORT")
            operator = body.operator("editable_humans.add_body", text="Body Only", icon="ARMATURE_DATA")
            for name in ANNY_PHENOTYPES:
                setattr(operator, name, getattr(settings, name))

        if avatar is None:
            column.label(text="Select an avatar to edit it", icon="INFO")
            return
        settings = avatar.armature.editable_humans
        from .. import avatars, blender_data, engine

        has_features = blender_data.has_codebook(avatar.body, "geometry")
        made_with, loaded = blender_data.read_model_stamp(avatar.body), engine.loaded_fingerprint()
        other_model = bool(made_with and loaded and made_with != loaded)  # one kind alone would be refused
        complete = has_features and blender_data.has_codebook(avatar.body, "texture") and not other_model
        header, body = column.panel("editable_humans_avatar")
        header.label(text=f"Avatar: {avatar.armature.name}", icon="OUTLINER_OB_ARMATURE")
        if body:
            body.label(text=f"{avatar.kind} body, {len(avatar.body.data.vertices)} vertices, "
                            f"{'features stored' if has_features else 'no features yet'}")
            if other_model:
                body.label(text="Features made with another model: sample or fit both kinds anew", icon="ERROR")
            # One kind alone can be sampled once both exist with the loaded model (Body Only has
            # neither): until then, both at once.
            for kind, seed in (("geometry", "seed_geometry"), ("texture", "seed_texture")):
                row = body.row(align=True)
                row.prop(settings, seed, text=kind.capitalize())
                if complete:
                    operator = row.operator("editable_humans.sample", text="", icon="FILE_REFRESH")
                    operator.geometry, operator.texture = kind == "geometry", kind == "texture"
                    setattr(operator, seed, getattr(settings, seed))
            if not complete:
                operator = body.operator("editable_humans.sample", text="Sample Geometry and Texture",
                                         icon="FILE_REFRESH")
                operator.geometry, operator.texture = True, True
                operator.seed_geometry, operator.seed_texture = settings.seed_geometry, settings.seed_texture

        header, body = column.panel("editable_humans_fit", default_closed=True)
        header.label(text="Fit", icon="MOD_SHRINKWRAP")
        if body:
            body.prop(settings, "scan_path")
            body.prop(settings, "scan_up_axis")
            body.prop(settings, "scan_units")
            body.prop(settings, "scan_start_pose")
            body.prop(settings, "fit_steps")
            row = body.row(align=True)
            row.prop(settings, "fit_geometry", toggle=True)
            row.prop(settings, "fit_texture", toggle=True)
            options_header, options = body.panel("editable_humans_fit_options", default_closed=True)
            options_header.label(text="Options")
            if options:
                for name in FIT_SAMPLING:
                    options.prop(settings, name)
            operator = body.operator("editable_humans.fit", icon="PLAY")
            operator.filepath, operator.up_axis, operator.units = (settings.scan_path, settings.scan_up_axis,
                                                                   settings.scan_units)
            operator.register_start = settings.scan_start_pose
            operator.steps, operator.geometry, operator.texture = (settings.fit_steps, settings.fit_geometry,
                                                                   settings.fit_texture)
            for name in FIT_SAMPLING:
                setattr(operator, name, getattr(settings, name))

        header, body = column.panel("editable_humans_edit")
        header.label(text="Edit", icon="MOD_DATA_TRANSFER")
        if body:
            body.prop(settings, "swap_source")
            body.prop_search(settings, "swap_group", avatar.body, "vertex_groups", text="Group")
            if not settings.swap_group:
                body.label(text="Swaps the body vertices selected in Edit Mode", icon="EDITMODE_HLT")
            row = body.row(align=True)
            row.prop(settings, "swap_geometry", toggle=True)
            row.prop(settings, "swap_texture", toggle=True)
            body.prop(settings, "feather")
            source = settings.swap_source
            row = body.row()
            # enabled for an avatar other than this one (the field also keeps a deleted one's object)
            row.enabled = source is not None and source != avatar.armature and avatars.avatar_of(source) is not None
            operator = row.operator("editable_humans.swap", icon="UV_SYNC_SELECT")
            operator.source = source.name if source else ""
            operator.source_library = source.library.filepath if source and source.library else ""
            operator.vertex_group = settings.swap_group
            operator.geometry, operator.texture = settings.swap_geometry, settings.swap_texture
            operator.feather = settings.feather

        header, body = column.panel("editable_humans_paint", default_closed=True)
        header.label(text="Paint", icon="BRUSH_DATA")
        if body:
            body.prop(settings, "views")
            body.prop(settings, "view_resolution")
            operator = body.operator("editable_humans.render_views", icon="RENDER_STILL")
            operator.views, operator.resolution = settings.views, settings.view_resolution
            refit_settings(body, settings)
            operator = body.operator("editable_humans.refit_texture", icon="TPAINT_HLT")
            operator.steps, operator.only_changed = settings.refit_steps, settings.refit_only_changed
            body.label(text="Paint the views in the Image Editor", icon="INFO")

        header, body = column.panel("editable_humans_pose")
        header.label(text="Pose", icon="POSE_HLT")
        if body:
            if context.mode == "POSE":
                body.label(text="Posing: the surface follows the armature", icon="INFO")
            elif context.active_object == avatar.armature:
                body.operator("object.posemode_toggle", text="Pose the Armature", icon="POSE_HLT")
            else:
                body.label(text="Select the armature to pose it", icon="INFO")

        header, body = column.panel("editable_humans_output")
        header.label(text="Output", icon="OUTPUT")
        if body:
            body.prop(settings, "quality", expand=True)
            options_header, options = body.panel("editable_humans_output_options", default_closed=True)
            options_header.label(text="Options")
            if options:
                for name in EXTRACT_SETTINGS[1:]:
                    options.prop(settings, name)
            operator = body.operator("editable_humans.extract", icon="MESH_MONKEY",
                                     text="Update Surface" if avatar.surface else "Extract Surface")
            for name in EXTRACT_SETTINGS:
                setattr(operator, name, getattr(settings, name))
            if avatar.surface is not None:
                shown = avatar.surface.data.get(blender_data.SURFACE_FEATURES)
                stored = blender_data.read_features_stamp(avatar.body)
                if shown and stored and shown != stored:
                    body.label(text="The features changed since this surface: Update Surface", icon="ERROR")
            row = body.row(align=True)
            row.enabled = avatar.surface is not None
            row.operator("editable_humans.export_surface", text="glTF").file_format = "GLB"
            row.operator("editable_humans.export_surface", text="OBJ").file_format = "OBJ"
            if avatar.surface is None and avatar.body.hide_render:
                # Extraction hid the body from renders for its surface; with the surface deleted,
                # F12 would render nothing of the avatar.
                body.prop(avatar.body, "hide_render", text="Render the Body (no surface)", invert_checkbox=True)


def refit_settings(layout, settings) -> None:
    """The texture refit's settings, drawn in both panels."""
    row = layout.row(align=True)
    row.prop(settings, "refit_steps")
    row.prop(settings, "refit_only_changed", toggle=True)
