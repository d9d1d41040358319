"""Editable Humans: locally editable neural human avatars (Blender extension entry point)."""
from . import operators, panels, preferences, properties

_MODULES = (preferences, properties, operators, panels)


def register():
    for module in _MODULES:
        module.register()


def unregister():
    for module in reversed(_MODULES):
        module.unregister()
