"""The extension as a user gets it: built with Blender's tool, installed from the zip, enabled."""
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
PACKAGE = "bl_ext.user_default.editable_humans"


def blender_ext(*args):
    import bpy

    tool = f"{bpy.utils.system_resource('SCRIPTS')}/addons_core/bl_pkg/cli/blender_ext.py"
    return subprocess.run([sys.executable, tool, *args], capture_output=True, text=True)


def test_manifest_and_zip_pass_blenders_validator(extension_zip):
    for source in (ROOT, extension_zip):
        result = blender_ext("validate", str(source))
        assert result.returncode == 0, result.stdout + result.stderr
    import zipfile

    names = zipfile.ZipFile(extension_zip).namelist()
    assert "blender_manifest.toml" in names and "core/body/base.py" in names
    assert not [n for n in names if n.startswith(("tests/", "bench/", ".venv/", "docs/")) or n == "Makefile"]


def add_body(**phenotypes):
    import bpy

    assert bpy.ops.editable_humans.add_body(**phenotypes) == {"FINISHED"}
    armature = bpy.context.view_layer.objects.active
    (body,) = armature.children
    return armature, body


def test_add_body_runs_from_installed_package(scene, installed):
    import bpy

    assert installed.__name__ == PACKAGE
    assert type(bpy.ops.editable_humans.add_body.get_rna_type()).__module__.startswith("bpy")
    operator_class = bpy.types.EDITABLE_HUMANS_OT_add_body
    assert operator_class.__module__ == f"{PACKAGE}.operators.add_body"
    assert {"REGISTER", "UNDO"} <= set(operator_class.bl_options)
    armature, body = add_body(gender=0.2, height=0.8)
    assert armature.type == "ARMATURE" and body.type == "MESH" and body.parent == armature
    assert len(armature.data.bones) == 104 and len(body.data.vertices) == 13718
    assert armature.editable_humans.role == "ARMATURE" and body.editable_humans.role == "BODY"
    assert body.editable_humans.shape.height == pytest.approx(0.8)
    (modifier,) = body.modifiers
    assert modifier.type == "ARMATURE" and modifier.object == armature
    bone_groups = [g for g in body.vertex_groups if g.name in armature.data.bones]
    assert len(bone_groups) == 104
    # Feet stand on the floor at the cursor.
    lowest = min((body.matrix_world @ v.co).z for v in body.data.vertices)
    assert abs(lowest) < 1e-4


def test_region_groups_cover_the_body_and_are_disjoint(scene, installed):
    armature, body = add_body()
    members = {
        name: installed.blender_data.vertex_group_members(body, installed.blender_data.REGION_PREFIX + name)
        for name in ("head", "torso", "hips", "arms", "hands", "legs", "feet", "upper_body", "lower_body")
    }
    assert all(len(m) > 0 for m in members.values())
    fine = np.concatenate([members[p] for p in ("head", "torso", "hips", "arms", "hands", "legs", "feet")])
    assert len(fine) == len(np.unique(fine)) == len(body.data.vertices)
    assert len(np.intersect1d(members["upper_body"], members["lower_body"])) == 0
    assert len(members["upper_body"]) + len(members["lower_body"]) == len(body.data.vertices)
    np.testing.assert_array_equal(np.sort(np.concatenate([members[p] for p in ("arms", "hands")])),
                                  np.sort(np.intersect1d(members["upper_body"], np.concatenate([members["arms"], members["hands"]]))))


def test_posing_in_blender_matches_core_lbs(scene, installed):
    import bpy

    armature, body = add_body(weight=0.7, muscle=0.3)
    bones = armature.pose.bones
    bones["upperarm01.L"].rotation_mode = "XYZ"
    bones["upperarm01.L"].rotation_euler = (0.3, 0.5, 1.1)
    bones["lowerarm01.L"].rotation_quaternion = (0.9, 0.3, 0.1, 0.2)
    bones["lowerarm01.L"].rotation_quaternion.normalize()
    bones["upperleg01.R"].rotation_quaternion = (0.95, -0.3, 0.0, 0.1)
    bones["upperleg01.R"].rotation_quaternion.normalize()
    bones["root"].location = (0.05, 0.1, 0.02)
    blender = installed.blender_data.evaluated_vertices(body, bpy.context.evaluated_depsgraph_get())

    body_model = installed.core.body.load_body("anny")
    rest = body_model.rest({"weight": 0.7, "muscle": 0.3})
    # BodyModel.pose takes each bone's matrix_basis (its pose in its rest frame)
    basis = np.array([np.array(armature.pose.bones[name].matrix_basis) for name in body_model.bone_names])
    rotations, translations = basis[:, :3, :3], basis[:, :3, 3]
    core = body_model.pose(rest, rotations, translations)[0].numpy()
    assert np.abs(core - rest.vertices).max() > 0.2  # the arm really moved
    assert np.linalg.norm(core - blender, axis=1).max() < 1e-3


def test_out_of_range_phenotype_is_clamped(scene):
    armature, body = add_body(height=1.5, age=-2.0)
    assert armature.editable_humans.shape.height == 1.0
    assert armature.editable_humans.shape.age == 0.0


def test_add_body_from_edit_mode(scene):
    import bpy

    bpy.ops.mesh.primitive_cube_add()
    bpy.ops.object.mode_set(mode="EDIT")
    armature, body = add_body()
    assert bpy.context.mode == "OBJECT" and armature.type == "ARMATURE"


def test_a_linked_active_collection_sends_the_avatar_to_the_scene_collection(scene, tmp_path):
    """No object can be added to a collection linked from a library: the avatar goes where
    Blender's Add menu puts objects then, the scene's own collection, and nothing is left over."""
    import bpy

    props = bpy.data.collections.new("Props")
    scene.collection.children.link(props)
    props.objects.link(bpy.data.objects.new("Crate", bpy.data.meshes.new("Crate")))
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "props.blend"))
    bpy.ops.wm.read_homefile(use_empty=True)
    with bpy.data.libraries.load(str(tmp_path / "props.blend"), link=True) as (_, linked):
        linked.collections = ["Props"]
    bpy.context.scene.collection.children.link(linked.collections[0])
    layer = bpy.context.view_layer
    layer.active_layer_collection = layer.layer_collection.children["Props"]
    assert bpy.context.collection.library is not None
    armature, body = add_body()
    scene_collection = bpy.context.scene.collection
    assert list(armature.users_collection) == [scene_collection] and list(body.users_collection) == [scene_collection]
    assert all(obj.users_collection for obj in bpy.data.objects)  # no object left out of every collection


def test_missing_dependency_is_reported_with_install_hint(scene, monkeypatch):
    import bpy

    monkeypatch.setenv("EDITABLE_HUMANS_RAISE_ERRORS", "0")  # the user-facing path
    monkeypatch.setitem(sys.modules, "anny", None)  # makes `import anny` fail like a missing package
    before = len(bpy.data.objects)
    with pytest.raises(RuntimeError, match=r"anny==0\.6\.2.*pip install anny==0\.6\.2"):
        bpy.ops.editable_humans.add_body()
    assert len(bpy.data.objects) == before


def test_unregister_leaves_nothing_and_register_twice_works(scene, installed):
    import bpy

    installed.register()  # already registered by enabling: must not fail
    installed.unregister()
    assert not hasattr(bpy.types, "EDITABLE_HUMANS_OT_add_body")
    assert not hasattr(bpy.types, "EDITABLE_HUMANS_PT_main")
    assert not hasattr(bpy.types.Object, "editable_humans")
    assert not hasattr(bpy.types.Scene, "editable_humans_new_body")
    assert not hasattr(bpy.ops.editable_humans, "add_body") or not _operator_exists("add_body")
    installed.register()
    installed.register()
    assert hasattr(bpy.types, "EDITABLE_HUMANS_OT_add_body")
    add_body()


def _operator_exists(name):
    import bpy

    try:
        getattr(bpy.ops.editable_humans, name).get_rna_type()
        return True
    except KeyError:
        return False


def test_every_engine_package_is_checked_and_pinned_as_in_requirements(scene, monkeypatch):
    import importlib

    import bpy

    dependencies = importlib.import_module(f"{PACKAGE}.dependencies")
    pinned = set((ROOT / "requirements.txt").read_text().split())
    assert set(dependencies.ENGINE_PACKAGES.values()) <= pinned
    assert {"skimage", "warp", "fast_simplification", "igl", "PIL", "trimesh", "xatlas"} <= dependencies.ENGINE_PACKAGES.keys()
    dependencies.require()  # all import here (anny imports PIL: blocked first, anny would fail too)
    monkeypatch.setenv("EDITABLE_HUMANS_RAISE_ERRORS", "0")  # the user-facing path
    for name in ("skimage", "PIL"):  # import names that differ from the pip names
        monkeypatch.setitem(sys.modules, name, None)
    with pytest.raises(RuntimeError, match=r"scikit-image==0\.26\.0, pillow==13\.0\.0.*"
                                           r"pip install scikit-image==0\.26\.0 pillow==13\.0\.0"):
        bpy.ops.editable_humans.add_body()


@pytest.mark.parametrize("name, requirement, error", [
    ("fcpw", "fcpw==1.2.0", OSError("libfcpw_deps.so.1: cannot open shared object file")),
    # An extension module for another architecture: an ImportError, which was reported as missing
    # with a pip install that found it "already satisfied".
    ("xatlas", "xatlas==0.0.11", ImportError("xatlas.cpython-311-x86_64-linux-gnu.so: invalid ELF header")),
])
def test_a_package_that_is_installed_but_fails_to_load_is_named(name, requirement, error, scene, monkeypatch):
    """The usual failure of a wheel built for another glibc, CUDA or architecture: an error at import."""
    import importlib.abc

    import bpy

    class BrokenLibrary(importlib.abc.MetaPathFinder):
        def find_spec(self, wanted, path, target=None):
            if wanted == name:
                raise error
            return None

    monkeypatch.delitem(sys.modules, name, raising=False)
    monkeypatch.setattr(sys, "meta_path", [BrokenLibrary(), *sys.meta_path])
    monkeypatch.setenv("EDITABLE_HUMANS_RAISE_ERRORS", "0")
    with pytest.raises(RuntimeError, match=rf"{re.escape(requirement)} is installed but fails to load "
                                           rf"\({type(error).__name__}: .*pip install --force-reinstall "
                                           rf"{re.escape(requirement)}$"):
        bpy.ops.editable_humans.add_body()


def test_clearing_the_cache_preference_falls_back_to_the_environment(installed, tmp_path):
    import importlib
    import os

    import bpy

    engine = importlib.import_module(f"{PACKAGE}.engine")
    prefs = bpy.context.preferences.addons[installed.__name__].preferences
    before = os.environ.get("EDITABLE_HUMANS_CACHE")
    prefs.cache_folder = ""
    fallback = engine.cache_folder()  # $EDITABLE_HUMANS_CACHE as Blender started, else the user folder
    try:
        prefs.cache_folder = str(tmp_path / "chosen")
        engine.configure()
        assert engine.cache_folder() == tmp_path / "chosen" and os.environ["EDITABLE_HUMANS_CACHE"] == str(tmp_path / "chosen")
        prefs.cache_folder = ""  # no restart: the next engine work uses the fallback again
        engine.configure()
        assert engine.cache_folder() == fallback and os.environ["EDITABLE_HUMANS_CACHE"] == str(fallback)
        # A file where the folder should be: refused naming the preference, the environment unchanged.
        (tmp_path / "a_file").write_text("")
        prefs.cache_folder = str(tmp_path / "a_file")
        with pytest.raises(engine.UserError, match="The cache folder .*a_file: .*a_file is a file, not a folder.*Preferences > Add-ons > Editable Humans > Cache"):
            engine.configure()
        assert os.environ["EDITABLE_HUMANS_CACHE"] == str(fallback)
    finally:
        prefs.cache_folder = ""
        if before is None:
            os.environ.pop("EDITABLE_HUMANS_CACHE", None)
        else:
            os.environ["EDITABLE_HUMANS_CACHE"] = before


def test_a_y_up_body_stands_upright_on_the_floor(scene, installed, tmp_path):
    """SMPL-X's frame is Y up: its armature turns +90 degrees about X, the body keeps its own
    frame in armature space, and its lowest point touches the floor at the cursor."""
    import importlib

    import bpy

    from core.body.smplx_body import SMPLXBody
    from tests.core.synthetic_smplx import write_synthetic_smplx

    write_synthetic_smplx(tmp_path / "SMPLX_NEUTRAL.npz")
    body_model = SMPLXBody(tmp_path)
    avatars = importlib.import_module(f"{installed.__name__}.avatars")
    avatar = avatars.create(bpy.context, body_model, {}, "Y-up")
    rest = body_model.rest().vertices
    local = np.array([v.co[:] for v in avatar.body.data.vertices])
    np.testing.assert_allclose(local, rest, atol=1e-5)  # the engine's frame, unrotated, in armature space
    bpy.context.view_layer.update()  # the new transforms into matrix_world
    world = np.array([(avatar.body.matrix_world @ v.co)[:] for v in avatar.body.data.vertices])
    height = np.ptp(rest[:, 1])
    assert abs(world[:, 2].min()) < 1e-4 and np.ptp(world[:, 2]) == pytest.approx(height, rel=1e-4)
