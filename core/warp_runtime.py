"""warp-lang, imported and initialised quietly in one place for the modules that compile BVH
kernels (core.query, core.scan.distance, core.train.render) and before anny initialises it."""
import os
import sys
import tempfile
import threading

# warp's native init prints this on every machine without an NVIDIA driver; the engine picks
# its device from torch and says so itself, so the line is only noise there.
_NO_DRIVER = "Could not find or load the NVIDIA CUDA driver"
# For @wp.kernel(module=...): a module per kernel, named by the kernel's code. By default warp
# names a kernel's module (and its disk cache) after the Python module defining it, which is
# `core.query` in scripts and `bl_ext.<repo>.editable_humans.core.query` in Blender: the same
# kernels were compiled (~8 s each on 2 cores) once per name.
KERNEL_MODULE = "unique"
_lock = threading.Lock()
_initialised = False


def load_warp():
    """The initialised `warp` module."""
    global _initialised
    import warp as wp

    with _lock:
        if not _initialised:
            wp.config.log_level = wp.LOG_WARNING  # no start-up banner or module-load lines on stdout
            _without_driver_warning(wp.init)
            _initialised = True
    return wp


def _without_driver_warning(init) -> None:
    """Run `init` with file descriptor 2 caught (native code writes there, not to sys.stderr) and
    pass on everything it wrote but the missing-driver line."""
    sys.stderr.flush()
    try:
        saved = os.dup(2)
    except OSError:  # no stderr at all (a windowed Blender): nothing to filter
        init()
        return
    with tempfile.TemporaryFile() as caught:
        os.dup2(caught.fileno(), 2)
        try:
            init()
        finally:
            os.dup2(saved, 2)
            os.close(saved)
        caught.seek(0)
        text = caught.read().decode(errors="replace")
    kept = "".join(line for line in text.splitlines(keepends=True) if _NO_DRIVER not in line)
    if kept:
        sys.stderr.write(kept)
