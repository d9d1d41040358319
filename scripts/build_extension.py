"""Build the Blender extension zip with Blender's own packaging tool.

    python scripts/build_extension.py                      # dist/editable_humans-<v>.zip, no wheels
    python scripts/build_extension.py --with-wheels        # + Python dependencies as wheels,
        [--platform linux-x64 --platform windows-x64 ...]  #   one zip per platform

The plain build is for a Python that already has the dependencies (the development venv, or a
Blender whose Python has them installed). --with-wheels downloads unmodified PyPI wheels for
Blender's Python 3.11 with pip into a staged copy of the sources, lists them in the staged
manifest's `wheels`, and builds with --split-platforms. numpy is not bundled: Blender ships it.
"""
from __future__ import annotations

import argparse
import re
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# pip platform tags each Blender platform runs (pip matches a wheel's tag exactly): Blender 5.0
# on Linux needs glibc 2.28, so wheels built for older glibc (2_17 = manylinux2014) run too,
# and some pinned packages (safetensors, xatlas) publish only those.
PIP_PLATFORMS = {
    "linux-x64": ["manylinux_2_28_x86_64", "manylinux_2_27_x86_64", "manylinux_2_24_x86_64",
                  "manylinux_2_17_x86_64", "manylinux2014_x86_64"],
    "windows-x64": ["win_amd64"],
    "macos-arm64": ["macosx_11_0_arm64"],
}
sys.path.insert(0, str(ROOT))
from dependencies import ENGINE_PACKAGES  # noqa: E402  (plain module: no bpy, no package import)

# the engine's run-time packages, which the extension checks for; dependencies of these are
# fetched too
WHEEL_REQUIREMENTS = [requirement for name, requirement in ENGINE_PACKAGES.items() if name != "numpy"]


def blender_ext_tool() -> Path:
    import bpy  # the bpy wheel ships Blender's scripts, packaging tool included

    tool = Path(bpy.utils.system_resource("SCRIPTS")) / "addons_core/bl_pkg/cli/blender_ext.py"
    if not tool.exists():
        raise SystemExit(f"Blender's packaging tool not found at {tool}")
    return tool


def run_tool(*args: str) -> None:
    subprocess.run([sys.executable, str(blender_ext_tool()), *args], check=True)


def stage_with_wheels(stage: Path, platforms: list[str]) -> None:
    """Copy the tracked sources into `stage`, download wheels, and list them in its manifest."""
    if stage.exists():
        shutil.rmtree(stage)
    files = subprocess.run(["git", "ls-files"], cwd=ROOT, check=True, capture_output=True, text=True).stdout.split()
    for name in files:
        target = stage / name
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(ROOT / name, target)
    wheels_dir = stage / "wheels"
    for platform in platforms:
        subprocess.run(
            [sys.executable, "-m", "pip", "download", "--only-binary=:all:", "--python-version", "3.11",
             *(f"--platform={tag}" for tag in PIP_PLATFORMS[platform]), "--dest", str(wheels_dir),
             *WHEEL_REQUIREMENTS],
            check=True,
        )
    for bundled in wheels_dir.glob("numpy-*.whl"):  # Blender ships its own numpy
        bundled.unlink()
    wheels = sorted(f"./wheels/{w.name}" for w in wheels_dir.glob("*.whl"))
    manifest = stage / "blender_manifest.toml"
    text = manifest.read_text()
    listing = "wheels = [\n" + "".join(f'  "{w}",\n' for w in wheels) + "]\n"
    platforms_line = "platforms = [" + ", ".join(f'"{p}"' for p in platforms) + "]\n"
    text = re.sub(r"(\[permissions\])", listing + platforms_line + r"\n\1", text, count=1)
    manifest.write_text(text)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=ROOT / "dist", help="output folder (default dist/)")
    parser.add_argument("--with-wheels", action="store_true", help="bundle the Python dependencies")
    parser.add_argument("--platform", action="append", choices=sorted(PIP_PLATFORMS),
                        help="with --with-wheels: target platform(s), default linux-x64")
    args = parser.parse_args(argv)
    if args.platform and not args.with_wheels:
        parser.error("--platform chooses the bundled wheels: add --with-wheels")
    try:
        args.out.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        parser.error(f"--out {args.out}: {error.strerror or error}")
    if args.with_wheels:
        stage = args.out / "stage"
        stage_with_wheels(stage, args.platform or ["linux-x64"])
        run_tool("build", "--source-dir", str(stage), "--output-dir", str(args.out), "--split-platforms")
    else:
        run_tool("validate", str(ROOT))
        run_tool("build", "--source-dir", str(ROOT), "--output-dir", str(args.out))
    for built in sorted(args.out.glob("editable_humans-*.zip")):
        print(built)
    return 0


if __name__ == "__main__":
    sys.exit(main())
