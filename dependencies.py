"""Which Python packages the engine needs inside Blender, and a clear message when one is missing."""
from __future__ import annotations

import importlib
import sys

# import name -> pinned pip requirement (kept in step with requirements.txt)
ENGINE_PACKAGES = {
    "numpy": "numpy==1.26.4",
    "torch": "torch==2.13.0",
    "anny": "anny==0.6.2",
}


class MissingDependency(RuntimeError):
    pass


def require(packages=ENGINE_PACKAGES) -> None:
    """Raise MissingDependency naming every package this Blender cannot import, and how to fix it."""
    missing = []
    for name, requirement in packages.items():
        try:
            importlib.import_module(name)
        except ImportError:
            missing.append(requirement)
    if missing:
        raise MissingDependency(
            f"Editable Humans needs the Python package(s) {', '.join(missing)}, which this Blender "
            f"cannot import. Install the extension zip that bundles its wheels (README: 'Build the "
            f"extension'), or run: \"{sys.executable}\" -m pip install {' '.join(missing)}"
        )
