"""Body models behind one interface (see base.BodyModel). Importing this package stays cheap
(no torch) so that Blender can register the extension before checking its dependencies."""
from __future__ import annotations

import functools
from pathlib import Path

BODY_KINDS = ("anny", "smplx", "mesh")
_BASE_NAMES = ("BodyModel", "RestPose", "FINE_PARTS", "COARSE_REGIONS")


def load_body(kind: str = "anny", **options):
    """The body model (a base.BodyModel) of this kind, built once per process, options and model
    file: another $EDITABLE_HUMANS_SMPLX_DIR, or a file rewritten since, loads anew.
    smplx: folder=None (else $EDITABLE_HUMANS_SMPLX_DIR, else <cache>/smplx), gender="neutral", num_betas,
    num_expressions. mesh: path= an .npz with mesh_body.NPZ_KEYS."""
    return _load_body(kind, _model_file_version(kind, options), **options)


def _model_file_version(kind: str, options: dict) -> tuple | None:
    """(resolved path, modification time, size) of the file the body loads from; None for Anny
    (its assets are inside the installed package) and for a file that is not there (the load
    then says what is missing)."""
    if kind == "smplx":
        from .smplx_body import smplx_file

        path = smplx_file(options.get("folder"), options.get("gender", "neutral"))
    elif kind == "mesh" and "path" in options:
        path = Path(options["path"])
    else:
        return None
    try:
        stat = path.stat()
    except OSError:
        return None
    return str(path.resolve()), stat.st_mtime_ns, stat.st_size


@functools.lru_cache(maxsize=None)
def _load_body(kind: str, file_version: tuple | None, **options):
    if kind == "anny":
        from .anny_body import AnnyBody

        return AnnyBody(**options)
    if kind == "smplx":
        from .smplx_body import SMPLXBody

        return SMPLXBody(**options)
    if kind == "mesh":
        from .mesh_body import NPZ_KEYS, MeshBody

        if set(options) != {"path"}:
            raise ValueError(f"load_body('mesh') takes path= only, the .npz body file: arrays {', '.join(NPZ_KEYS)} "
                             f"(+ optional bone_parts), as MeshBody takes them; got {sorted(options)}")

        return MeshBody.from_npz(options["path"])
    raise ValueError(f"Unknown body model '{kind}'; available: {list(BODY_KINDS)}")


def __getattr__(name: str):
    if name in _BASE_NAMES:  # lazy re-exports of base, which imports torch
        from . import base

        return getattr(base, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = ["BODY_KINDS", "load_body", *_BASE_NAMES]
