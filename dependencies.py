"""Which Python packages the engine needs inside Blender, and a clear message when one is missing."""
from __future__ import annotations

import importlib
import sys

# import name -> pinned pip requirement: every run-time package of the engine (kept in step with
# requirements.txt; scripts/build_extension.py bundles these as wheels, numpy aside).
ENGINE_PACKAGES = {
    "numpy": "numpy==1.26.4",
    "torch": "torch==2.13.0",
    "anny": "anny==0.6.2",
    "trimesh": "trimesh==5.2.4",
    "xatlas": "xatlas==0.0.11",
    "rtree": "rtree==1.4.1",
    "scipy": "scipy==1.17.1",
    "skimage": "scikit-image==0.26.0",
    "fcpw": "fcpw==1.2.0",
    "warp": "warp-lang==1.19.0",
    "safetensors": "safetensors==0.8.0",
    "fast_simplification": "fast-simplification==0.2.0",
    "igl": "libigl==2.6.3",
    "PIL": "pillow==13.0.0",
}


class MissingDependency(RuntimeError):
    pass


def require(packages=ENGINE_PACKAGES) -> None:
    """Raise MissingDependency naming every package this Blender cannot import, and how to fix it."""
    missing, broken = [], {}  # requirement -> its import error
    for name, requirement in packages.items():
        try:
            importlib.import_module(name)
        except ModuleNotFoundError as error:
            needed = (error.name or "").split(".")[0]
            if needed == name:
                missing.append(requirement)
            elif needed not in packages:  # it fails for want of something else (an engine package is named itself)
                broken[requirement] = f"{type(error).__name__}: {error}"
        except Exception as error:  # installed but failing to load (a wheel for another glibc, CUDA or numpy)
            broken[requirement] = f"{type(error).__name__}: {error}"
    if missing or broken:
        problems = [f"needs the Python package(s) {', '.join(missing)}, which this Blender cannot import"] if missing else []
        problems += [f"{requirement} is installed but fails to load ({error})" for requirement, error in broken.items()]
        raise MissingDependency(
            f"Editable Humans {'; '.join(problems)}. Install the extension zip that bundles its wheels (README: "
            f"'Build and install the extension'), or run: \"{sys.executable}\" -m pip install "
            f"{'--force-reinstall ' if broken else ''}{' '.join(missing + list(broken))}"
        )
