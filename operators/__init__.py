"""Operators: thin wrappers that gather inputs, call the engine in core/, apply the result."""
import bpy

from .add_body import EDITABLE_HUMANS_OT_add_body

CLASSES = (EDITABLE_HUMANS_OT_add_body,)


def register() -> None:
    for cls in CLASSES:
        if not cls.is_registered:
            bpy.utils.register_class(cls)


def unregister() -> None:
    for cls in reversed(CLASSES):
        if cls.is_registered:
            bpy.utils.unregister_class(cls)
