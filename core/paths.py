"""Where the engine keeps its caches (one root, overridable, never inside the extension), and the
check of an output location before long work."""
from __future__ import annotations

import os
from contextlib import ExitStack, contextmanager
from pathlib import Path
from typing import Callable


def cache_root() -> Path:
    """`EDITABLE_HUMANS_CACHE` if set, else ~/.cache/editable_humans."""
    env = os.environ.get("EDITABLE_HUMANS_CACHE")
    root = Path(env) if env else Path.home() / ".cache" / "editable_humans"
    root.mkdir(parents=True, exist_ok=True)
    return root


def anny_cache_dir() -> Path:
    """Anny builds ~800 MB of model data on first use (~20 s); it goes here (ANNY_CACHE_DIR wins if set)."""
    env = os.environ.get("ANNY_CACHE_DIR")
    path = Path(env) if env else cache_root() / "anny"
    path.mkdir(parents=True, exist_ok=True)
    return path


def prepare_output(path: Path, option: str, folder: bool = False) -> None:
    """Create the folder an output file goes into (`folder`: the output folder itself) before any
    long work, so that a location that cannot be written fails at once, naming the option."""
    target = Path(path) if folder else Path(path).parent
    existing = next(p for p in (target, *target.parents) if p.exists())
    if not existing.is_dir():  # mkdir would say only "File exists"
        raise NotADirectoryError(f"{option} {path}: {existing} is a file, not a folder: "
                                 f"give {'a folder' if folder else 'a file path in a folder'}")
    try:
        target.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise OSError(f"{option} {path}: cannot create the folder {target} ({error.strerror or error}): "
                      f"pick a writable location") from error
    if not os.access(target, os.W_OK | os.X_OK):
        raise PermissionError(f"{option} {path}: the folder {target} is not writable: pick a writable location")
    if not folder and Path(path).is_dir():
        raise IsADirectoryError(f"{option} {path} is a folder: give a file path")


@contextmanager
def output_folder(path: Path, option: str, folder: bool = True):
    """prepare_output(path, option, folder) for the work of the block; the folders it had to make
    are taken away again when the block fails (or is interrupted) and left them empty (the
    user's own folders stay)."""
    target = Path(path) if folder else Path(path).parent
    made = [p for p in (target, *target.parents) if not p.exists()]  # deepest first
    prepare_output(path, option, folder=folder)
    try:
        yield
    except BaseException:
        try:
            for created in made:
                if any(created.iterdir()):
                    break
                created.rmdir()
        except OSError:  # gone already (another torchrun rank cleaned up): the work's error is the one to see
            pass
        raise


@contextmanager
def replaced_when_written(path: Path):
    """A temporary name beside `path` to write to: it replaces `path` when the block ends without
    an error and is removed otherwise (a full disk, Ctrl-C), so `path` is never half written."""
    temporary = path.with_name(f".{path.name}.partial")
    try:
        yield temporary
        os.replace(temporary, path)
    finally:
        temporary.unlink(missing_ok=True)  # there only after a failure


def write_together(files: dict[Path, str | bytes | Callable[[Path], object]]) -> None:
    """Write each file (text, bytes, or a function that writes the file at the path it is given)
    under a temporary name beside it, then rename them all into
    place: a failed or interrupted write (disk full, Ctrl-C while writing) leaves none of them new.
    The renames follow one another at once, the last file given first; only a failure between
    two renames (not a full disk: a rename writes no data) would leave the earlier ones new."""
    with ExitStack() as stack:  # renamed in the reverse order: the last file given first
        temporaries = [stack.enter_context(replaced_when_written(Path(path))) for path in files]
        for temporary, data in zip(temporaries, files.values()):
            if callable(data):
                data(temporary)
            elif isinstance(data, bytes):
                temporary.write_bytes(data)
            else:
                temporary.write_text(data)
