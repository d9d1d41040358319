"""warp-lang, imported and initialised quietly in one place for the modules that compile BVH
kernels (core.query, core.scan.distance, core.train.render) and before anny initialises it; and
the split of a CPU launch over threads."""
import os
import sys
import tempfile
import threading

# warp's native init prints this on every machine without an NVIDIA driver; the engine picks
# its device from torch and says so itself, so the line is only noise there.
_NO_DRIVER = "Could not find or load the NVIDIA CUDA driver"
# For @wp.kernel(**KERNEL_OPTIONS). A module per kernel, named by the kernel's code: by default
# warp names a kernel's module (and its disk cache) after the Python module defining it, which is
# `core.query` in scripts and `bl_ext.<repo>.editable_humans.core.query` in Blender, so the same
# kernels were compiled once per name. No adjoint code: nothing differentiates through a kernel
# (torch recomputes what needs a gradient), and without it a first compile of the local
# coordinates kernel takes 4.0 s instead of 7.8 s on the 2-core CPU.
KERNEL_OPTIONS = {"module": "unique", "enable_backward": False}
MIN_PART = 4096  # points per thread at least: below that a thread costs more than it gives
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


def split_over_threads(task, count: int) -> None:
    """task(lo, hi) over [0, count) cut into parts of at least MIN_PART, one per CPU thread (torch's
    setting: OMP_NUM_THREADS, torch.set_num_threads; at most the cores), each on its own thread:
    warp runs a CPU launch on one thread and releases the GIL meanwhile, so the parts run at once.
    The first error is raised once every part has ended (a part's error would otherwise leave its
    rows unset)."""
    import torch

    threads = min(torch.get_num_threads(), os.cpu_count() or 1, max(1, count // MIN_PART))
    if threads <= 1:
        task(0, count)
        return
    bounds = [count * k // threads for k in range(threads + 1)]
    errors = []

    def part(lo: int, hi: int) -> None:
        try:
            task(lo, hi)
        except Exception as error:
            errors.append(error)

    workers = [threading.Thread(target=part, args=(lo, hi)) for lo, hi in zip(bounds[:-1], bounds[1:])]
    for worker in workers:
        worker.start()
    for worker in workers:
        worker.join()
    if errors:
        raise errors[0]
