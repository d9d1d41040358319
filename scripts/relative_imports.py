"""Rewrite `from core.x import y` inside core/ as relative imports.

core/ must import itself relatively: installed as a Blender extension it lives at
`bl_ext.<repo>.editable_humans.core`, where no top-level `core` package exists.
Run: python scripts/relative_imports.py   (idempotent; tests/ and bench/ keep absolute imports)
"""
import re
from pathlib import Path

CORE = Path(__file__).resolve().parents[1] / "core"


def relative(module_file: Path, target: str) -> str:
    package = ["core", *module_file.relative_to(CORE).parts[:-1]]
    parts = target.split(".")
    common = 0
    while common < min(len(package), len(parts)) and package[common] == parts[common]:
        common += 1
    return "." * (len(package) - common + 1) + ".".join(parts[common:])


def main() -> None:
    pattern = re.compile(r"^(\s*)from (core(?:\.[\w.]+)?) import ", re.M)
    for path in CORE.rglob("*.py"):
        text = path.read_text()
        new = pattern.sub(lambda m: f"{m.group(1)}from {relative(path, m.group(2))} import ", text)
        if new != text:
            path.write_text(new)
            print("rewrote", path.relative_to(CORE.parent))
    leftovers = [p for p in CORE.rglob("*.py") if re.search(r"^\s*import core\b", p.read_text(), re.M)]
    if leftovers:
        raise SystemExit(f"absolute 'import core...' left in {leftovers}; use 'from . import ...'")


if __name__ == "__main__":
    main()
