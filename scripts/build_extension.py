"""Build the Blender extension zip with Blender's own packaging tool.

    python scripts/build_extension.py                      # dist/editable_humans-<v>.zip, no wheels
    python scripts/build_extension.py --with-wheels        # + Python dependencies as wheels for
                                                           #   this machine's platform

Both build from a staged copy of the files git shows (tracked, and untracked ones that are not
ignored, as they are in the working tree), so a stray editor folder ignored by git stays out and
both builds pack the same files. The plain build is for a Python that already has the
dependencies (the development venv, or a Blender whose Python has them installed).
--with-wheels downloads unmodified PyPI wheels for Blender's Python 3.11 with pip into the
staged copy, lists them in its manifest's `wheels`, and builds with --split-platforms. numpy is
not bundled: Blender ships it. pip resolves a package's dependencies for the machine it runs
on (torch's are conditional on the OS), so each platform's zip is built on that platform.
"""
from __future__ import annotations

import argparse
import platform
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# pip platform tags each Blender platform runs (pip matches a wheel's tag exactly): Blender 5.0
# on Linux needs glibc 2.28, so wheels built for older glibc (2_17 = manylinux2014) run too,
# and some pinned packages (safetensors, xatlas) publish only those.
PIP_PLATFORMS = {
    "linux-x64": ["manylinux_2_28_x86_64", "manylinux_2_27_x86_64", "manylinux_2_24_x86_64",
                  "manylinux_2_17_x86_64", "manylinux2014_x86_64"],
    "windows-x64": ["win_amd64"],
    # torch 2.13.0's only macOS wheel is macosx_14_0 (scipy 1.17.1's oldest macosx_12_0): macOS 14 or later
    "macos-arm64": ["macosx_14_0_arm64", "macosx_13_0_arm64", "macosx_12_0_arm64", "macosx_11_0_arm64"],
}
HOST_PLATFORM = {("linux", "x86_64"): "linux-x64", ("win32", "AMD64"): "windows-x64",
                 ("darwin", "arm64"): "macos-arm64"}.get((sys.platform, platform.machine()))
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


def git_files(*options: str) -> list[str]:
    """`git ls-files` of the checkout, NUL-separated (names with spaces stay whole)."""
    try:
        listing = subprocess.run(["git", "ls-files", "-z", *options], cwd=ROOT, check=True, capture_output=True,
                                 text=True).stdout
    except (OSError, subprocess.CalledProcessError) as error:
        raise SystemExit(f"{ROOT} is not a git checkout ({error}): build from a clone of the repository") from error
    return [name for name in listing.split("\0") if name]


def stage_sources(stage: Path, out: Path) -> None:
    """Copy the files git shows (tracked, and untracked ones not ignored) into `stage`, leaving
    out the output folder `out` (an unignored one in the checkout would pack the last zip)."""
    out = out.resolve()
    untracked = [name for name in git_files("--others", "--exclude-standard")
                 if not (ROOT / name).resolve().is_relative_to(out)]
    if untracked:
        print(f"packing untracked files too: {', '.join(untracked)}", file=sys.stderr)
    for name in git_files("--cached") + untracked:
        source = ROOT / name
        if source.is_file():  # a tracked file deleted in the working tree stays out
            target = stage / name
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(source, target)


def add_wheels(stage: Path, platform_name: str) -> None:
    """Download the wheels into `stage` and list them in its manifest."""
    wheels_dir = stage / "wheels"
    subprocess.run(
        [sys.executable, "-m", "pip", "download", "--only-binary=:all:", "--python-version", "3.11",
         *(f"--platform={tag}" for tag in PIP_PLATFORMS[platform_name]), "--dest", str(wheels_dir),
         *WHEEL_REQUIREMENTS],
        check=True,
    )
    for bundled in wheels_dir.glob("numpy-*.whl"):  # Blender ships its own numpy
        bundled.unlink()
    manifest = stage / "blender_manifest.toml"
    wheels = sorted(f"./wheels/{w.name}" for w in wheels_dir.glob("*.whl"))
    manifest.write_text(manifest_with_wheels(manifest.read_text(), wheels, platform_name))


def manifest_with_wheels(text: str, wheels: list[str], platform_name: str) -> str:
    """The manifest `text` listing `wheels` (paths in the zip) for one platform."""
    listing = "wheels = [\n" + "".join(f'  "{w}",\n' for w in wheels) + "]\n"
    platforms_line = f'platforms = ["{platform_name}"]\n'
    text = re.sub(r"(\[permissions\])", listing + platforms_line + r"\n\1", text, count=1)
    # The wheels are for Python 3.11 (Blender 4.2 to 5.0); Blender 5.1 runs 3.13 and would skip them.
    return re.sub(r'(blender_version_min = "[^"]*"\n)', r'\1blender_version_max = "5.1.0"\n', text, count=1)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=ROOT / "dist", help="output folder (default dist/)")
    parser.add_argument("--with-wheels", action="store_true", help="bundle the Python dependencies")
    parser.add_argument("--platform", action="append", choices=sorted(PIP_PLATFORMS),
                        help="with --with-wheels: the target platform, which must be this machine's (the default)")
    args = parser.parse_args(argv)
    if args.platform and not args.with_wheels:
        parser.error("--platform chooses the bundled wheels: add --with-wheels")
    foreign = sorted(set(args.platform or []) - {HOST_PLATFORM})
    if foreign:
        parser.error(f"--platform {' '.join(foreign)}: build each platform's zip on that platform (this machine is "
                     f"{HOST_PLATFORM or sys.platform + ' ' + platform.machine()}): pip resolves torch's "
                     f"dependencies for the machine it runs on, so wheels they need would be missing")
    if args.with_wheels and HOST_PLATFORM is None:
        parser.error(f"--with-wheels: no Blender platform for this machine ({sys.platform} {platform.machine()}); "
                     f"build on one of {', '.join(sorted(PIP_PLATFORMS))}")
    try:
        args.out.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        parser.error(f"--out {args.out}: {error.strerror or error}")
    # A folder of its own in --out (beside the zip, on its disk; a user's "stage" there was wiped),
    # removed however the build ends.
    with tempfile.TemporaryDirectory(prefix=".stage-", dir=args.out) as staging:
        stage = Path(staging)
        stage_sources(stage, args.out)
        if args.with_wheels:
            add_wheels(stage, HOST_PLATFORM)
            run_tool("build", "--source-dir", str(stage), "--output-dir", str(args.out), "--split-platforms")
        else:
            run_tool("validate", str(stage))
            run_tool("build", "--source-dir", str(stage), "--output-dir", str(args.out))
    for built in sorted(args.out.glob("editable_humans-*.zip")):
        print(built)
    return 0


if __name__ == "__main__":
    sys.exit(main())
