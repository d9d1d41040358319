"""trimesh, imported in one place with Ctrl-C held back until the import is done: trimesh wraps
its optional imports in `except BaseException`, so a KeyboardInterrupt that arrived during
them (its first import takes about a second) was swallowed and the command ran on."""
import signal
import sys
import threading


def load_trimesh():
    """The `trimesh` module; KeyboardInterrupt after the import if Ctrl-C came during it."""
    # Handlers are set on the main thread only, and one set outside Python (None) cannot be put back.
    if "trimesh" in sys.modules or threading.current_thread() is not threading.main_thread() \
            or signal.getsignal(signal.SIGINT) is None:
        import trimesh

        return trimesh
    interrupted = []
    previous = signal.signal(signal.SIGINT, lambda signum, frame: interrupted.append(signum))
    try:
        import trimesh
    finally:
        signal.signal(signal.SIGINT, previous)
    if interrupted:  # delivered again, to the handler before: Python's own raises KeyboardInterrupt
        signal.raise_signal(signal.SIGINT)
    return trimesh
