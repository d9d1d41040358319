"""Shared pytest set-up: the engine's caches (Anny's ~20 s first build included) go to the
user cache unless EDITABLE_HUMANS_CACHE says otherwise, so a second test run is fast."""
import atexit
import os
import shutil
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))
from core.paths import cache_root  # noqa: E402  (after the path; imports no torch)

os.environ.setdefault("EDITABLE_HUMANS_RAISE_ERRORS", "1")  # operators re-raise under tests
# Anny's model data (~800 MB, ~20 s to build) from the user cache for the engine and the
# installed extension alike, kept between runs; other caches stay per test (tests/core/conftest.py)
# or in the throw-away Blender folder.
os.environ.setdefault("ANNY_CACHE_DIR", str(cache_root() / "anny"))
# Blender's user folders (extensions, config) go to a throw-away place, set before bpy imports,
# so that installing the extension in tests never touches a real Blender set-up; removed at exit.
os.environ["BLENDER_USER_RESOURCES"] = tempfile.mkdtemp(prefix="editable_humans_blender_")
atexit.register(shutil.rmtree, os.environ["BLENDER_USER_RESOURCES"], ignore_errors=True)
