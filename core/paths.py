"""Where the engine keeps its caches. One root, overridable, never inside the extension."""
from __future__ import annotations

import os
from pathlib import Path


def cache_root() -> Path:
    """`EDITABLE_HUMANS_CACHE` if set, else ~/.cache/editable_humans."""
    env = os.environ.get("EDITABLE_HUMANS_CACHE")
    root = Path(env) if env else Path.home() / ".cache" / "editable_humans"
    root.mkdir(parents=True, exist_ok=True)
    return root


def anny_cache_dir() -> Path:
    """Anny builds ~1 min of model data on first use; it goes here (ANNY_CACHE_DIR wins if set)."""
    env = os.environ.get("ANNY_CACHE_DIR")
    path = Path(env) if env else cache_root() / "anny"
    path.mkdir(parents=True, exist_ok=True)
    return path
