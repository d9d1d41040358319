"""Shared pytest set-up: the engine's caches (Anny's ~1 min first build included) go to the
user cache unless EDITABLE_HUMANS_CACHE says otherwise, so a second test run is fast."""
import os
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))
os.environ.setdefault("EDITABLE_HUMANS_RAISE_ERRORS", "1")  # operators re-raise under tests
