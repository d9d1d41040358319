"""Panels: the 3D View sidebar tab "Humans"."""
import bpy

from .humans import EDITABLE_HUMANS_PT_main

CLASSES = (EDITABLE_HUMANS_PT_main,)


def register() -> None:
    for cls in CLASSES:
        if not cls.is_registered:
            bpy.utils.register_class(cls)


def unregister() -> None:
    for cls in reversed(CLASSES):
        if cls.is_registered:
            bpy.utils.unregister_class(cls)
