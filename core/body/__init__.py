"""Body models behind one interface (see base.BodyModel). Importing this package stays cheap
(no torch) so that Blender can register the extension before checking its dependencies."""
from __future__ import annotations

import functools

BODY_KINDS = ("anny", "smplx", "mesh")
_BASE_NAMES = ("BodyModel", "RestPose", "FINE_PARTS", "COARSE_REGIONS")


@functools.lru_cache(maxsize=None)
def load_body(kind: str = "anny", **options):
    """The body model (a base.BodyModel) of this kind, built once per process and options.
    smplx: folder=None (else $EDITABLE_HUMANS_SMPLX_DIR, else <cache>/smplx), gender="neutral", num_betas,
    num_expressions. mesh: path= an .npz with mesh_body.NPZ_KEYS."""
    if kind == "anny":
        from .anny_body import AnnyBody

        return AnnyBody(**options)
    if kind == "smplx":
        from .smplx_body import SMPLXBody

        return SMPLXBody(**options)
    if kind == "mesh":
        from .mesh_body import NPZ_KEYS, MeshBody

        if "path" not in options:
            raise ValueError(f"load_body('mesh') needs path=, the .npz body file: arrays {', '.join(NPZ_KEYS)} "
                             f"(+ optional bone_parts), as MeshBody takes them")

        return MeshBody.from_npz(options["path"])
    raise ValueError(f"Unknown body model '{kind}'; available: {list(BODY_KINDS)}")


def __getattr__(name: str):
    if name in _BASE_NAMES:  # lazy re-exports of base, which imports torch
        from . import base

        return getattr(base, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = ["BODY_KINDS", "load_body", *_BASE_NAMES]
