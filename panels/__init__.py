"""Panels: the 3D View sidebar tab "Humans" and the Image Editor's paint-and-refit panel."""
from ..registration import register_classes, unregister_classes
from .humans import EDITABLE_HUMANS_PT_main
from .image_paint import EDITABLE_HUMANS_PT_image_paint

CLASSES = (EDITABLE_HUMANS_PT_main, EDITABLE_HUMANS_PT_image_paint)


def register() -> None:
    register_classes(CLASSES)


def unregister() -> None:
    unregister_classes(CLASSES)
