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
    errors = {}  # import name -> its error
    for name in packages:
        try:
            importlib.import_module(name)
        except Exception as error:
            errors[name] = error
    # Missing: no module of that name. Broken: installed but failing to load (a wheel for another
    # glibc, CUDA, architecture or numpy), unless only for want of an engine package named missing.
    absent = {name for name, error in errors.items()
              if isinstance(error, ModuleNotFoundError) and (error.name or "").split(".")[0] == name}
    missing = [packages[name] for name in packages if name in absent]
    broken = {packages[name]: f"{type(error).__name__}: {error}" for name, error in errors.items()
              if name not in absent and not (isinstance(error, ModuleNotFoundError)
                                             and (error.name or "").split(".")[0] in absent)}
    if missing or broken:
        problems = [f"needs the Python package(s) {', '.join(missing)}, which this Blender cannot import"] if missing else []
        problems += [f"{requirement} is installed but fails to load ({error})" for requirement, error in broken.items()]
        raise MissingDependency(
            f"Editable Humans {'; '.join(problems)}. Install the extension zip that bundles its wheels (README: "
            f"'Build and install the extension'), or run: \"{sys.executable}\" -m pip install "
            f"{'--force-reinstall ' if broken else ''}{' '.join(missing + list(broken))}"
        )
