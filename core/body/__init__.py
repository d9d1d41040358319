"""Body models behind one interface (see base.BodyModel)."""
from __future__ import annotations

import functools

from .base import BodyModel, RestPose, FINE_PARTS, COARSE_REGIONS

BODY_KINDS = ("anny",)


@functools.lru_cache(maxsize=None)
def load_body(kind: str = "anny") -> BodyModel:
    """The body model of this kind, built once per process."""
    if kind == "anny":
        from .anny_body import AnnyBody

        return AnnyBody()
    raise ValueError(f"Unknown body model '{kind}'; available: {list(BODY_KINDS)}")


__all__ = ["BodyModel", "RestPose", "FINE_PARTS", "COARSE_REGIONS", "BODY_KINDS", "load_body"]
