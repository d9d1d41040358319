"""Blender tests run the real bpy module against the extension installed from its built zip."""
import importlib
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PACKAGE = "bl_ext.user_default.editable_humans"


@pytest.fixture(scope="session")
def extension_zip(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("dist")
    subprocess.run([sys.executable, str(ROOT / "scripts/build_extension.py"), "--out", str(out)], check=True,
                   capture_output=True)
    (built,) = out.glob("editable_humans-*.zip")
    return built


@pytest.fixture(scope="session")
def installed(extension_zip):
    """The extension's package as Blender imported it after installing the zip."""
    import bpy

    result = bpy.ops.extensions.package_install_files(
        filepath=str(extension_zip), repo="user_default", enable_on_install=True
    )
    assert result == {"FINISHED"}
    # the modules tests reach through the package (the extension imports some only when used)
    for module in ("avatars", "blender_data", "operators.long_job", "operators.paint"):
        importlib.import_module(f"{PACKAGE}.{module}")
    return importlib.import_module(PACKAGE)


@pytest.fixture
def scene(installed):
    """An empty scene with the extension enabled."""
    import bpy

    bpy.ops.wm.read_homefile(use_empty=True)
    return bpy.context.scene


# Two generated subjects (one pose each): scans to fit, and the stand-in model's training data.
SYNTH_ARGS = ["--subjects", "2", "--poses", "1", "--seed", "3", "--faces", "20000", "--texture", "1024",
              "--spacing", "0.008"]
SHIPPED_MODEL = ROOT / "models" / "default.safetensors"
STANDIN_STEPS = 40


@pytest.fixture(scope="session")
def synth_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("synth")
    subprocess.run([sys.executable, "-m", "core", "synth", "--out", str(out), *SYNTH_ARGS], cwd=ROOT, check=True,
                   capture_output=True)
    return out


@pytest.fixture(scope="session")
def checkpoint(synth_dir, tmp_path_factory) -> Path:
    """The shipped model; until it is committed, a stand-in trained for a few steps on the
    generated scans (kept in the engine cache, so only the first run pays for it)."""
    import os

    if SHIPPED_MODEL.is_file():
        path = SHIPPED_MODEL
    else:
        from core.paths import cache_root

        path = cache_root() / "blender_tests" / f"standin-{STANDIN_STEPS}-{'_'.join(SYNTH_ARGS[1::2])}.safetensors"
        if not path.is_file():
            run = tmp_path_factory.mktemp("standin")
            subprocess.run([sys.executable, "-m", "core", "train", "--data", str(synth_dir), "--out", str(run),
                            "--steps", str(STANDIN_STEPS), "--batch-size", "2", "--points-per-scan", "2048",
                            "--adversarial-from-epoch", "-1", "--budget-mb", "1"], cwd=ROOT, check=True,
                           capture_output=True)
            path.parent.mkdir(parents=True, exist_ok=True)
            (run / "model.safetensors").replace(path)
    os.environ["EDITABLE_HUMANS_CHECKPOINT"] = str(path)
    return path
