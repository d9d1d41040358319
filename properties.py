"""Properties stored on Blender data: the avatar's state lives on its objects (saved in the .blend,
copied with them, covered by undo); the scene holds the settings for the next body to add."""
from __future__ import annotations

import bpy

from .core.body.anny_phenotypes import ANNY_PHENOTYPES
from .core.defaults import EXTRACT_PADDING, FIT_POINTS_PER_STEP, FIT_STEPS, GROUND_TRUTH_MB, REFIT_STEPS
from .registration import register_classes, unregister_classes

# File paths that may be relative to the .blend ("//scans/x.obj"): Blender 5.0 warns on those
# unless a property says it takes them (a flag Blender 4.2 lacks).
BLEND_RELATIVE = ({"PATH_SUPPORTS_BLEND_RELATIVE"} if "is_path_supports_blend_relative" in
                  bpy.types.Property.bl_rna.properties else set())


SCAN_UP_AXES = [("Y", "Y", "Y up: research scans, glTF, most OBJ exports"),
                ("Z", "Z", "Z up: files written in Blender's convention")]
SCAN_UP_AXIS_HELP = "The scan file's up axis, where its files do not record it: a scan with no registered body, " \
                    "or a body mesh alone (register's and the generator's parameter files record theirs)"
SCAN_UNITS = [("AUTO", "Auto", "Metres, centimetres or millimetres, told by the scan's size"),
              ("M", "m", "Metres"), ("CM", "cm", "Centimetres"), ("MM", "mm", "Millimetres"),
              ("IN", "in", "Inches: never told by size, as an adult in inches is a child's size in cm")]
SCAN_UNITS_HELP = "The scan file's units (its registered body's too)"
REGISTER_STARTS = [("AUTO", "Auto", "Try the A- and the T-pose (slower)"),
                   ("APOSE", "A-pose", "Arms down at an angle"),
                   ("TPOSE", "T-pose", "Arms stretched out sideways")]
REGISTER_START_HELP = "The pose registering a scan that has no registered body starts from"


def phenotype_properties() -> dict:
    """One 0..1 slider per Anny phenotype (hard limits clamp out-of-range values)."""
    return {
        name: bpy.props.FloatProperty(
            name=name.capitalize(), description=description, default=default, min=0.0, max=1.0
        )
        for name, (default, description) in ANNY_PHENOTYPES.items()
    }


class EDITABLE_HUMANS_PG_phenotypes(bpy.types.PropertyGroup):
    __annotations__ = phenotype_properties()


class AvatarStart:
    """The dictionary entry and sample seeds an avatar starts from (a mixin: the scene's settings
    for the next avatar and each avatar's own)."""

    subject: bpy.props.IntProperty(name="Entry", min=0, description="Dictionary entry (trained subject) to start from")
    seed_geometry: bpy.props.IntProperty(name="Geometry seed", min=0, description="Seed of the geometry sample")
    seed_texture: bpy.props.IntProperty(name="Texture seed", min=0, description="Seed of the texture sample")


class ExtractSettings:
    """Extraction settings (a mixin: each avatar's, shown in the Output panel, and the Extract
    operator's, which the panel's button passes on by name, EXTRACT_SETTINGS)."""

    quality: bpy.props.EnumProperty(name="Quality", items=[
        ("PREVIEW", "Preview", "1 cm voxels and vertex colours: quick"),
        ("FINAL", "Final", "The engine's default grid (300^3-equivalent), UV atlas and baked texture"),
    ])
    voxel_size: bpy.props.FloatProperty(name="Voxel size", default=0.0, min=0.0, max=0.2, unit="LENGTH",
                                        description="Overrides the quality's grid; 0: the quality's")
    padding: bpy.props.FloatProperty(name="Padding", default=EXTRACT_PADDING, min=0.0, max=1.0, unit="LENGTH",
                                     description="Room around the body's bounds for clothing and hair; a surface "
                                                 "that reaches the grid's border is closed flat there")
    texture_size: bpy.props.IntProperty(name="Texture size", default=1024, min=64, max=8192,
                                        description="Final: side of the baked texture in pixels")
    atlas_faces: bpy.props.IntProperty(name="Atlas faces", default=0, min=0,
                                       description="Final: decimate to about this many faces (at least 100) "
                                                   "before UV atlasing (atlasing time grows with it); 0: the "
                                                   "engine's default")


EXTRACT_SETTINGS = ("quality", "voxel_size", "padding", "texture_size", "atlas_faces")


class FitSampling:
    """How a fit samples its scan (a mixin: each avatar's, shown in the Fit panel's Options, and
    the fit operators', which the panel's button passes on by name, FIT_SAMPLING)."""

    samples_mb: bpy.props.FloatProperty(name="Samples (MiB)", default=GROUND_TRUTH_MB, min=0.5, max=GROUND_TRUTH_MB,
                                        description="Ground-truth samples around the scan (cached per scan and "
                                                    "size): less is quicker and coarser; the default, training's, "
                                                    "already holds more points than a fit uses")
    points_per_step: bpy.props.IntProperty(name="Points per step", default=FIT_POINTS_PER_STEP, min=256,
                                           description="Samples each optimisation step fits: more is steadier "
                                                       "and slower")


FIT_SAMPLING = ("samples_mb", "points_per_step")


class EDITABLE_HUMANS_PG_new_avatar(AvatarStart, bpy.types.PropertyGroup):
    """Where the next New Avatar starts (the scene's, like its phenotype sliders)."""


def is_other_armature(settings, obj) -> bool:
    """What a Swap Source may be: another avatar's armature than the one `settings` belong to."""
    return obj.editable_humans.role == "ARMATURE" and obj != settings.id_data


class EDITABLE_HUMANS_PG_object(AvatarStart, ExtractSettings, FitSampling, bpy.types.PropertyGroup):
    """What an object is to Editable Humans."""

    role: bpy.props.EnumProperty(
        name="Role",
        items=[
            ("NONE", "None", "Not part of an avatar"),
            ("ARMATURE", "Armature", "The avatar's armature (root of the avatar)"),
            ("BODY", "Body", "The body mesh deformed by the armature; carries the feature codebooks"),
            ("SURFACE", "Surface", "The extracted textured surface"),
            ("SCAN", "Scan", "An imported scan the avatar was fitted to (for reference)"),
        ],
        default="NONE",
    )
    body_kind: bpy.props.StringProperty(name="Body model", default="")
    shape: bpy.props.PointerProperty(type=EDITABLE_HUMANS_PG_phenotypes)
    # Panel settings of the avatar (on its armature): saved with it, one set per avatar.
    scan_path: bpy.props.StringProperty(name="Scan", subtype="FILE_PATH", options=BLEND_RELATIVE,
                                        description="The scan this avatar was fitted to")
    # The scan Import Scan and Fit made the avatar from (its shape and pose are that scan's): the
    # Scan field above is the panel's input too, so it cannot tell.
    imported_scan: bpy.props.StringProperty(options={"HIDDEN"})
    # The absolute path of the scan a fit put in the Scan field (kept relative to the .blend there):
    # Save As into another folder or an Append remaps Blender's own paths, not this one.
    scan_path_absolute: bpy.props.StringProperty(options={"HIDDEN"})
    scan_up_axis: bpy.props.EnumProperty(name="Scan up axis", items=SCAN_UP_AXES, default="Y",
                                         description=SCAN_UP_AXIS_HELP)
    scan_units: bpy.props.EnumProperty(name="Scan units", items=SCAN_UNITS, default="AUTO", description=SCAN_UNITS_HELP)
    scan_start_pose: bpy.props.EnumProperty(name="Start pose", items=REGISTER_STARTS, default="AUTO",
                                            description=REGISTER_START_HELP)
    fit_steps: bpy.props.IntProperty(name="Steps", default=FIT_STEPS, min=1, max=5000, description="Fit optimisation budget")
    fit_geometry: bpy.props.BoolProperty(name="Geometry", default=True, description="Fit the geometry features")
    fit_texture: bpy.props.BoolProperty(name="Texture", default=True, description="Fit the texture features")
    swap_source: bpy.props.PointerProperty(
        name="Source", type=bpy.types.Object, poll=is_other_armature,
        description="The avatar (armature) whose features are copied into this one")
    swap_group: bpy.props.StringProperty(
        name="Vertex group", description="Body vertex group to swap (e.g. region_upper_body); empty: "
                                         "the vertices selected in Edit Mode")
    swap_geometry: bpy.props.BoolProperty(name="Geometry", default=True)
    swap_texture: bpy.props.BoolProperty(name="Texture", default=True)
    feather: bpy.props.IntProperty(name="Feather", min=0, max=20, description="Rings of vertices blended at the seam")
    views: bpy.props.EnumProperty(name="Views", items=[
        ("RING", "Front/Back/Sides", "Four cameras around the body"),
        ("CAMERA", "Active Camera", "The scene's active camera"),
    ])
    view_resolution: bpy.props.IntProperty(name="Resolution", default=512, min=64, max=4096)
    refit_steps: bpy.props.IntProperty(name="Steps", default=REFIT_STEPS, min=1, max=5000,
                                       description="Texture refit optimisation budget")
    refit_only_changed: bpy.props.BoolProperty(name="Only painted areas", default=True,
                                               description="Free only the features under painted pixels; off: "
                                                           "refit to the whole views as they are")


CLASSES = (EDITABLE_HUMANS_PG_phenotypes, EDITABLE_HUMANS_PG_new_avatar, EDITABLE_HUMANS_PG_object)


def register() -> None:
    register_classes(CLASSES)
    bpy.types.Object.editable_humans = bpy.props.PointerProperty(type=EDITABLE_HUMANS_PG_object)
    bpy.types.Scene.editable_humans_new_body = bpy.props.PointerProperty(type=EDITABLE_HUMANS_PG_phenotypes)
    bpy.types.Scene.editable_humans_new_avatar = bpy.props.PointerProperty(type=EDITABLE_HUMANS_PG_new_avatar)


def unregister() -> None:
    for owner, name in ((bpy.types.Scene, "editable_humans_new_avatar"), (bpy.types.Scene, "editable_humans_new_body"),
                        (bpy.types.Object, "editable_humans")):
        if hasattr(owner, name):
            delattr(owner, name)
    unregister_classes(CLASSES)
