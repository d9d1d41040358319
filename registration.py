"""Registering classes with Blender twice, or unregistering them twice, is harmless."""
import bpy


def register_classes(classes) -> None:
    for cls in classes:
        if not cls.is_registered:
            bpy.utils.register_class(cls)


def unregister_classes(classes) -> None:
    for cls in reversed(classes):
        if cls.is_registered:
            bpy.utils.unregister_class(cls)
