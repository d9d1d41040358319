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
    return importlib.import_module(PACKAGE)


@pytest.fixture
def scene(installed):
    """An empty scene with the extension enabled."""
    import bpy

    bpy.ops.wm.read_homefile(use_empty=True)
    return bpy.context.scene
