"""Properties stored on Blender data: the avatar's state lives on its objects (saved in the .blend,
copied with them, covered by undo); the scene holds the settings for the next body to add."""
from __future__ import annotations

import bpy

from .core.body.anny_phenotypes import ANNY_PHENOTYPES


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


class EDITABLE_HUMANS_PG_object(bpy.types.PropertyGroup):
    """What an object is to Editable Humans."""

    role: bpy.props.EnumProperty(
        name="Role",
        items=[
            ("NONE", "None", "Not part of an avatar"),
            ("ARMATURE", "Armature", "The avatar's armature (root of the avatar)"),
            ("BODY", "Body", "The body mesh deformed by the armature"),
        ],
        default="NONE",
    )
    body_kind: bpy.props.StringProperty(name="Body model", default="")
    shape: bpy.props.PointerProperty(type=EDITABLE_HUMANS_PG_phenotypes)


CLASSES = (EDITABLE_HUMANS_PG_phenotypes, EDITABLE_HUMANS_PG_object)


def register() -> None:
    for cls in CLASSES:
        if not cls.is_registered:
            bpy.utils.register_class(cls)
    bpy.types.Object.editable_humans = bpy.props.PointerProperty(type=EDITABLE_HUMANS_PG_object)
    bpy.types.Scene.editable_humans_new_body = bpy.props.PointerProperty(type=EDITABLE_HUMANS_PG_phenotypes)


def unregister() -> None:
    for owner, name in ((bpy.types.Scene, "editable_humans_new_body"), (bpy.types.Object, "editable_humans")):
        if hasattr(owner, name):
            delattr(owner, name)
    for cls in reversed(CLASSES):
        if cls.is_registered:
            bpy.utils.unregister_class(cls)
