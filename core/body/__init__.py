"""Body models behind one interface (see base.BodyModel). Importing this package stays cheap
(no torch) so that Blender can register the extension before checking its dependencies."""
from __future__ import annotations

import functools

BODY_KINDS = ("anny",)
_BASE_NAMES = ("BodyModel", "RestPose", "FINE_PARTS", "COARSE_REGIONS")


@functools.lru_cache(maxsize=None)
def load_body(kind: str = "anny"):
    """The body model (a base.BodyModel) of this kind, built once per process."""
    if kind == "anny":
        from .anny_body import AnnyBody

        return AnnyBody()
    raise ValueError(f"Unknown body model '{kind}'; available: {list(BODY_KINDS)}")


def __getattr__(name: str):
    if name in _BASE_NAMES:  # lazy re-exports of base, which imports torch
        from . import base

        return getattr(base, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = ["BODY_KINDS", "load_body", *_BASE_NAMES]
