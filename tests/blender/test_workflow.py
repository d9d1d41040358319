"""The artist's workflow through the installed extension: avatars, fit, swap, paint and refit,
extraction in a pose, undo, save/reload, cancel, and bad input (each refused with a message and
no change)."""
import importlib
import json
import re
import shutil

import numpy as np
import pytest

from .mesh_edits import delete_first_vertex

FAST_FIT = dict(steps=3, samples_mb=1.0, points_per_step=2048)
COARSE = dict(quality="PREVIEW", voxel_size=0.03)


@pytest.fixture
def ops(scene, checkpoint):
    import bpy

    return bpy.ops.editable_humans


@pytest.fixture
def scan_path(synth_dir):
    return synth_dir / "0000" / "mesh-f00000.obj"


def sub(installed, name):
    """A module of the installed extension (engine, avatars: imported on first use)."""
    return importlib.import_module(f"{installed.__name__}.{name}")


def new_avatar(ops, **kwargs):
    import bpy

    assert ops.new_avatar(**kwargs) == {"FINISHED"}
    return bpy.context.view_layer.objects.active


def parts(installed, armature):
    return sub(installed, 'avatars').avatar_of(armature)


def codebooks(installed, armature):
    body = parts(installed, armature).body
    data = installed.blender_data
    return data.read_codebook(body, "geometry"), data.read_codebook(body, "texture")


def user_error(monkeypatch, operator, match, **kwargs):
    """The user-facing path: the operator reports an error (RuntimeError from bpy.ops)."""
    monkeypatch.setenv("EDITABLE_HUMANS_RAISE_ERRORS", "0")
    with pytest.raises(RuntimeError, match=match):
        operator(**kwargs)
    monkeypatch.setenv("EDITABLE_HUMANS_RAISE_ERRORS", "1")


def snapshot(installed):
    """Everything the workflow may change: objects, images, meshes and every avatar's codebooks."""
    import bpy

    books = {o.name: codebooks(installed, o) for o in bpy.data.objects if o.editable_humans.role == "ARMATURE"}
    return sorted(bpy.data.objects.keys()), sorted(bpy.data.images.keys()), sorted(bpy.data.meshes.keys()), books


def assert_unchanged(installed, before):
    after = snapshot(installed)
    assert after[:3] == before[:3]
    for name, (geometry, texture) in before[3].items():
        np.testing.assert_array_equal(after[3][name][0], geometry)
        np.testing.assert_array_equal(after[3][name][1], texture)


def test_new_avatar_from_entry_and_from_samples(ops, installed):
    from core.checkpoint import load_checkpoint

    model = load_checkpoint(sub(installed, 'engine').checkpoint_path())
    armature = new_avatar(ops, source="DICTIONARY", subject=1)
    avatar = parts(installed, armature)
    assert avatar.body.parent == armature and avatar.body.editable_humans.role == "BODY"
    names = sorted(a.name for a in avatar.body.data.attributes if a.name.startswith("editable_humans_"))
    import hashlib

    entry = [codebook[1].numpy().astype(np.float32).tobytes() for codebook in (model.dictionary.geometry,
                                                                                model.dictionary.texture)]
    features = hashlib.sha256(b"".join(entry)).hexdigest()[:16]  # of what the body holds: the panel's stale check
    assert names == [f"editable_humans_features_{features}", "editable_humans_geometry_0",
                     "editable_humans_geometry_1", f"editable_humans_model_{model.decoder_fingerprint}",
                     "editable_humans_texture_0", "editable_humans_texture_1"]
    geometry, texture = codebooks(installed, armature)
    np.testing.assert_array_equal(geometry, model.dictionary.geometry[1].numpy())
    np.testing.assert_array_equal(texture, model.dictionary.texture[1].numpy())

    sampled = new_avatar(ops, source="SAMPLE", seed_geometry=1, seed_texture=2)
    g1, t1 = codebooks(installed, sampled)
    assert not np.array_equal(g1, geometry)
    assert ops.sample(geometry=False, texture=True, seed_texture=7) == {"FINISHED"}
    g2, t2 = codebooks(installed, sampled)
    np.testing.assert_array_equal(g2, g1)  # texture sampled independently of geometry
    assert not np.array_equal(t2, t1)
    settings = sampled.editable_humans  # the panel's seeds follow what was sampled (also from the redo panel)
    assert (settings.seed_geometry, settings.seed_texture) == (1, 7)


def test_import_scan_fits_a_new_avatar_in_the_registered_shape(ops, installed, scan_path):
    import json

    import bpy

    assert ops.import_scan(filepath=str(scan_path), **FAST_FIT) == {"FINISHED"}
    armature = bpy.context.view_layer.objects.active
    avatar = parts(installed, armature)
    shape = json.loads(scan_path.with_suffix(".json").read_text())["body"]["shape"]
    assert armature.editable_humans.shape.height == pytest.approx(shape["height"])
    assert armature.editable_humans.scan_path == str(scan_path)
    (scan,) = [o for o in armature.children if o.editable_humans.role == "SCAN"]
    assert scan.data.materials[0].node_tree.nodes.get("Image Texture").image.size[0] == 1024
    geometry, texture = codebooks(installed, armature)
    assert geometry.shape == (13718, 32) and texture.shape == (13718, 32)
    # Fitted: both codebooks moved from the model's mean, where the fit starts.
    import importlib

    from core.workflow.fit import mean_codebooks

    _, model = importlib.import_module(f"{installed.__name__}.engine").load()
    start = [book.numpy() for book in mean_codebooks(model)]
    assert not np.array_equal(geometry, start[0]) and not np.array_equal(texture, start[1])
    # The avatar's posed body is the registered one (the fit used it).
    from core.scan.registration import load_body_mesh

    registered = load_body_mesh(scan_path.with_name("mesh-f00000_smpl.obj"), up="y").vertices
    assert np.abs(avatar.posed_body(bpy.context) - registered).max() < 1e-3


def test_a_project_folder_moves_with_its_scans(ops, installed, scan_path, tmp_path):
    """In a saved .blend the avatar keeps its scan relative to it ("//scans/..."): the project
    folder moved (another machine, a renamed drive), Fit still finds the scan."""
    import shutil
    from pathlib import Path

    import bpy

    project = tmp_path / "project"
    shutil.copytree(scan_path.parent, project / "scans")
    bpy.ops.wm.save_as_mainfile(filepath=str(project / "avatar.blend"))
    assert ops.import_scan(filepath=str(project / "scans" / scan_path.name), **FAST_FIT) == {"FINISHED"}
    name = bpy.context.view_layer.objects.active.name
    assert bpy.data.objects[name].editable_humans.scan_path == f"//scans/{scan_path.name}"
    bpy.ops.wm.save_mainfile()
    shutil.move(project, tmp_path / "moved")
    bpy.ops.wm.open_mainfile(filepath=str(tmp_path / "moved" / "avatar.blend"))
    bpy.context.view_layer.objects.active = bpy.data.objects[name]
    assert ops.fit(**FAST_FIT) == {"FINISHED"}
    # Saved into another folder (Blender remaps its own relative paths, not the add-on's), the
    # Scan reads the file where the last fit found it.
    (tmp_path / "elsewhere").mkdir()
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "elsewhere" / "avatar.blend"))
    assert not Path(bpy.path.abspath(bpy.data.objects[name].editable_humans.scan_path)).exists()
    assert ops.fit(filepath=bpy.data.objects[name].editable_humans.scan_path, **FAST_FIT) == {"FINISHED"}


def test_interactive_import_reads_the_scan_in_the_job(ops, installed, scan_path, monkeypatch):
    """Started from the UI, Import Scan returns to Blender before the scan is read: the files
    (seconds for a big scan) are read by the job's worker thread, not on the main thread."""
    import threading

    import bpy

    ScanRecord = sub(installed, "core.scan.layouts").ScanRecord
    long_job = installed.operators.long_job
    started, readers = [], []
    read = ScanRecord.load

    def recorded_read(self, *args, **kwargs):
        readers.append(threading.current_thread())
        return read(self, *args, **kwargs)

    def start_interactively(self, context):
        started.append(self)
        return self.start_modal(context)

    monkeypatch.setattr(ScanRecord, "load", recorded_read)
    monkeypatch.setattr(long_job.LongJobOperator, "run", start_interactively)
    other = parts(installed, new_avatar(ops, source="DICTIONARY", subject=0)).body
    assert ops.import_scan(filepath=str(scan_path), **FAST_FIT) == {"RUNNING_MODAL"}
    # While it runs the user edits another avatar's body, which the new avatar then leaves as it is.
    for obj in bpy.context.view_layer.objects:
        obj.select_set(obj == other)
    bpy.context.view_layer.objects.active = other
    bpy.ops.object.mode_set(mode="EDIT")
    # Done but not applied yet (that waits for the next timer event): nothing else may run, since
    # the result would overwrite it.
    assert started[-1]._job.wait(120) and "still running" in long_job.busy_message()
    outcome = until_ended(started[-1])
    assert outcome == {"FINISHED"} and long_job.busy_message() is None
    assert [t.name for t in readers] == ["editable_humans:Import Scan and Fit"]
    assert other.mode == "EDIT" and bpy.context.view_layer.objects.active == other
    assert [o.name for o in bpy.context.view_layer.objects if o.select_get()] == [other.name]
    (imported,) = [o for o in bpy.data.objects if o.editable_humans.scan_path == str(scan_path)]
    assert codebooks(installed, imported)[0].shape == (13718, 32)


def test_import_scan_and_fit_register_a_scan_that_has_no_registered_body(ops, installed, scan_path, tmp_path,
                                                                         monkeypatch, capfd):
    """Import Scan and Fit register a bare scan first; the body is written beside the scan (as the
    register command writes it) when the fit ends, not when Esc cancels the fit after the
    registration; the next fit of the scan takes that registration from memory instead of
    registering again; the next import reads the files and poses the avatar as the generator did."""
    import time

    import bpy

    from core.scan.registration import load_body_mesh

    bare = tmp_path / "bare" / "0000"
    bare.mkdir(parents=True)
    for suffix in (".obj", ".mtl", ".png"):
        shutil.copy(scan_path.with_suffix(suffix), bare)
    scan = bare / scan_path.name
    files = sorted(p.name for p in bare.iterdir())
    long_job = installed.operators.long_job
    started = []

    def start_interactively(self, context):
        started.append(self)
        return self.start_modal(context)

    before = snapshot(installed)
    with monkeypatch.context() as patch:
        patch.setattr(long_job.LongJobOperator, "run", start_interactively)
        assert ops.import_scan(filepath=str(scan), register_start="APOSE", steps=1000) == {"RUNNING_MODAL"}
        job, fractions = long_job.ACTIVE_JOB, []
        while job.progress is None or "loss" not in job.progress.values:  # registered, now fitting
            assert not job.done, job.error
            fractions.append(job.progress.fraction if job.progress is not None else 0.0)
            time.sleep(0.1)
        fitting = job.progress.fraction
        job.cancel()
        outcome = until_ended(started[-1])
    assert outcome == {"CANCELLED"} and sorted(p.name for p in bare.iterdir()) == files
    # The registration fills the first half of the bar, which never goes back.
    assert fractions == sorted(fractions) and 0.25 < fractions[-1] <= 0.5 <= fitting, (fractions[-5:], fitting)
    assert_unchanged(installed, before)
    # A fit whose avatar loses a vertex while it runs fails and writes no registration either.
    damaged = parts(installed, new_avatar(ops, source="DICTIONARY", subject=1)).body
    with monkeypatch.context() as patch:
        patch.setattr(long_job.LongJobOperator, "run", start_interactively)
        patch.setenv("EDITABLE_HUMANS_RAISE_ERRORS", "0")
        assert ops.fit(filepath=str(scan), register_start="APOSE", geometry=False, **FAST_FIT) == {"RUNNING_MODAL"}
        delete_first_vertex(damaged.data)
        outcome = until_ended(started[-1])
    assert outcome == {"CANCELLED"} and sorted(p.name for p in bare.iterdir()) == files
    new_avatar(ops, source="DICTIONARY", subject=1)
    capfd.readouterr()
    assert ops.fit(filepath=str(scan), register_start="APOSE", geometry=False, **FAST_FIT) == {"FINISHED"}
    assert sorted(p.name for p in bare.iterdir()) == sorted(files + ["mesh-f00000_smpl.obj", "mesh-f00000_smpl.json"])
    reports = capfd.readouterr().out
    assert "taken from the unsaved registration of its last fit" in reports and "fitting trunk" not in reports, reports
    assert re.search(r"Info: Registered the scan .*wrote mesh-f00000_smpl.obj", reports), reports
    assert "keeps its own shape and pose" in reports  # fitted on the scan's registered body, not this avatar's
    assert ops.import_scan(filepath=str(scan), **FAST_FIT) == {"FINISHED"}
    assert "Registered the scan" not in capfd.readouterr().out  # read from the files Fit wrote
    armature = bpy.context.view_layer.objects.active
    assert armature.editable_humans.scan_path == str(scan)
    truth = load_body_mesh(scan_path.with_name("mesh-f00000_smpl.obj"), up="y").vertices
    posed = parts(installed, armature).posed_body(bpy.context)
    assert np.linalg.norm(posed - truth, axis=1).mean() < 0.02  # the registration's cm, not the rest pose's


def test_fit_is_one_undo_step(ops, installed, scan_path, capfd):
    import bpy

    armature = new_avatar(ops, source="DICTIONARY", subject=0)
    name = armature.name
    before = codebooks(installed, armature)
    bpy.ops.ed.undo_push(message="before fit")  # the bpy module starts its undo system on the first push
    # ("EXEC_DEFAULT", True): push an undo step, as Blender does for operators run from the UI.
    capfd.readouterr()
    assert ops.fit("EXEC_DEFAULT", True, filepath=str(scan_path), geometry=False, **FAST_FIT) == {"FINISHED"}
    # A dictionary avatar fitted to a scan keeps its shape and pose: said, as Import Scan is the other way.
    assert re.search(r"Warning: .*keeps its own shape and pose.*Import Scan and Fit", capfd.readouterr().out)
    fitted = codebooks(installed, armature)
    np.testing.assert_array_equal(fitted[0], before[0])  # geometry off: kept
    assert not np.array_equal(fitted[1], before[1])
    assert bpy.ops.ed.undo() == {"FINISHED"}
    restored = codebooks(installed, bpy.data.objects[name])  # undo rebuilt the objects
    np.testing.assert_array_equal(restored[1], before[1])
    # The panel's way, its Scan field set and passed by its button: still said.
    armature = bpy.data.objects[name]
    armature.editable_humans.scan_path = str(scan_path)
    bpy.context.view_layer.objects.active = armature
    capfd.readouterr()
    assert ops.fit(filepath=armature.editable_humans.scan_path, geometry=False, **FAST_FIT) == {"FINISHED"}
    assert "keeps its own shape and pose" in capfd.readouterr().out
    # Refitting an avatar to the scan Import Scan and Fit made it from says nothing more.
    imported = new_avatar(ops, source="DICTIONARY", subject=1)
    imported.editable_humans.scan_path = imported.editable_humans.imported_scan = str(scan_path)
    capfd.readouterr()
    assert ops.fit(geometry=False, **FAST_FIT) == {"FINISHED"}
    assert "keeps its own shape" not in capfd.readouterr().out
    # Both kinds on: the geometry codebook is fitted and written too.
    texture_only = codebooks(installed, imported)
    assert ops.fit(**FAST_FIT) == {"FINISHED"}
    both = codebooks(installed, imported)
    assert not np.array_equal(both[0], texture_only[0]) and not np.array_equal(both[1], texture_only[1])


def test_swap_on_a_vertex_group_changes_only_its_rows(ops, installed, monkeypatch):
    import bpy

    source = new_avatar(ops, source="DICTIONARY", subject=1)
    target = new_avatar(ops, source="DICTIONARY", subject=0)
    before = codebooks(installed, target)
    body = parts(installed, target).body
    rows = installed.blender_data.vertex_group_members(body, "region_upper_body")
    assert ops.swap(source=source.name, vertex_group="region_upper_body", texture=False) == {"FINISHED"}
    after = codebooks(installed, target)
    inside = np.zeros(13718, bool)
    inside[rows] = True
    np.testing.assert_array_equal(after[0][inside], codebooks(installed, source)[0][inside])
    np.testing.assert_array_equal(after[0][~inside], before[0][~inside])
    np.testing.assert_array_equal(after[1], before[1])  # texture off

    # No group and the body not in Edit Mode: its mesh keeps a selection the user does not see
    # (a new avatar's is the whole body), so the swap is refused.
    user_error(monkeypatch, ops.swap, f"No vertex group given and '{body.name}' is not in Edit Mode", source=source.name)
    np.testing.assert_array_equal(codebooks(installed, target)[1], after[1])
    # Edit Mode selection: two vertices, geometry and texture.
    bpy.context.view_layer.objects.active = body
    bpy.ops.object.mode_set(mode="EDIT")
    bpy.ops.mesh.select_all(action="DESELECT")
    bpy.ops.object.mode_set(mode="OBJECT")
    body.data.vertices[10].select = body.data.vertices[20].select = True
    bpy.ops.object.mode_set(mode="EDIT")
    assert ops.swap(source=source.name) == {"FINISHED"}
    assert bpy.context.mode == "EDIT_MESH"
    bpy.ops.object.mode_set(mode="OBJECT")
    final = codebooks(installed, target)
    changed = np.flatnonzero((final[1] != after[1]).any(1))
    assert set(changed) <= {10, 20} and len(changed) > 0

    # A vertex group made and assigned (Ctrl+G) in Edit Mode, swapped before leaving it.
    body.data.vertices[10].select = body.data.vertices[20].select = False
    body.data.vertices[30].select = body.data.vertices[40].select = True
    bpy.ops.object.mode_set(mode="EDIT")
    bpy.ops.object.vertex_group_add()
    body.vertex_groups.active.name = "mine"
    bpy.ops.object.vertex_group_assign()
    assert ops.swap(source=source.name, vertex_group="mine") == {"FINISHED"}
    bpy.ops.object.mode_set(mode="OBJECT")
    changed = np.flatnonzero((codebooks(installed, target)[1] != final[1]).any(1))
    assert set(changed) <= {30, 40} and len(changed) > 0


def test_operators_keep_the_user_in_edit_mode(ops, installed, tmp_path):
    """With the body in Edit Mode (selecting a swap), the operators read the posed body and the
    features, store their results and leave the user editing."""
    import bpy

    armature = new_avatar(ops, source="DICTIONARY", subject=0)
    avatar = parts(installed, armature)
    bone = armature.pose.bones["upperarm01.L"]
    bone.rotation_mode = "XYZ"
    bone.rotation_euler = (0.0, 0.0, 1.2)
    posed = avatar.posed_body(bpy.context)
    before = codebooks(installed, armature)
    bpy.context.view_layer.objects.active = avatar.body
    bpy.ops.object.mode_set(mode="EDIT")
    np.testing.assert_allclose(avatar.posed_body(bpy.context), posed, atol=1e-6)  # the pose, not the rest
    assert avatar.body.mode == "EDIT"
    assert ops.sample(geometry=False, texture=True, seed_texture=3) == {"FINISHED"}
    assert ops.extract(**COARSE) == {"FINISHED"}
    assert ops.export_surface(filepath=str(tmp_path / "surface.glb"), file_format="GLB") == {"FINISHED"}
    assert bpy.context.mode == "EDIT_MESH" and bpy.context.view_layer.objects.active == avatar.body
    # Several objects in Edit Mode, one of them not selected: all stay in it, selections kept.
    bpy.ops.object.mode_set(mode="OBJECT")
    cube = bpy.data.objects.new("Cube", bpy.data.meshes.new("Cube"))
    bpy.context.collection.objects.link(cube)
    for obj in (cube, avatar.body):
        obj.select_set(True)
    bpy.context.view_layer.objects.active = avatar.body
    bpy.ops.object.mode_set(mode="EDIT")
    cube.select_set(False)
    assert ops.sample(geometry=False, texture=True, seed_texture=4) == {"FINISHED"}
    assert cube.mode == "EDIT" and avatar.body.mode == "EDIT" and not cube.select_get()
    bpy.ops.object.mode_set(mode="OBJECT")
    surface = parts(installed, armature).surface  # the surface in Edit Mode: exported, and left so
    bpy.context.view_layer.objects.active = surface
    bpy.ops.object.mode_set(mode="EDIT")
    assert ops.export_surface(filepath=str(tmp_path / "editing.glb"), file_format="GLB") == {"FINISHED"}
    assert surface.mode == "EDIT" and (tmp_path / "editing.glb").stat().st_size > 0
    bpy.ops.object.mode_set(mode="OBJECT")
    after = codebooks(installed, armature)
    np.testing.assert_array_equal(after[0], before[0])
    assert not np.array_equal(after[1], before[1])
    vertices = surface_vertices(installed, parts(installed, armature).surface)
    assert np.percentile(distance_to(vertices, posed), 95) < 0.08
    assert (tmp_path / "surface.glb").stat().st_size > 0


def test_features_of_another_model_are_refused(ops, installed, checkpoint, monkeypatch, tmp_path):
    """An avatar keeps which decoders its features were made with: after switching the model, its
    features (garbage to other decoders) are refused until both kinds are made anew."""
    import bpy
    import torch

    from core.checkpoint import load_checkpoint, save_checkpoint

    first = new_avatar(ops, source="DICTIONARY", subject=0)
    model = load_checkpoint(checkpoint)
    model.sdf_state["lout.bias"] = model.sdf_state["lout.bias"] + torch.tensor(0.01)  # other decoders, same shapes
    monkeypatch.setenv("EDITABLE_HUMANS_CHECKPOINT", str(save_checkpoint(tmp_path / "retrained.safetensors", model)))
    second = new_avatar(ops, source="DICTIONARY", subject=1)
    before = snapshot(installed)
    bpy.context.view_layer.objects.active = second
    user_error(monkeypatch, ops.swap, f"'{first.name}' was made with another model .* fit or sample both Geometry "
                                      f"and Texture anew", source=first.name, vertex_group="region_head")
    bpy.context.view_layer.objects.active = first
    user_error(monkeypatch, ops.extract, "was made with another model", **COARSE)
    user_error(monkeypatch, ops.sample, "was made with another model", geometry=True, texture=False)
    assert_unchanged(installed, before)
    # Both anew in Edit Mode, then undone there: the mesh's own undo step brings back the old
    # model's features, and the record of their model with them.
    bpy.context.view_layer.objects.active = parts(installed, first).body
    bpy.ops.object.mode_set(mode="EDIT")
    bpy.ops.ed.undo_push(message="editing")  # the bpy module starts its undo system on the first push
    assert ops.sample("EXEC_DEFAULT", True, geometry=True, texture=True) == {"FINISHED"}
    assert bpy.ops.ed.undo() == {"FINISHED"}
    user_error(monkeypatch, ops.extract, "was made with another model", **COARSE)
    bpy.ops.object.mode_set(mode="OBJECT")
    assert_unchanged(installed, before)
    assert ops.sample(geometry=True, texture=True) == {"FINISHED"}  # both anew: this model's from now on
    assert ops.extract(**COARSE) == {"FINISHED"}


def test_swap_refuses_bad_input(ops, installed, monkeypatch):
    import bpy

    user_error(monkeypatch, ops.swap, "No active avatar", source="x")
    source = new_avatar(ops, source="DICTIONARY", subject=1)
    target = new_avatar(ops, source="DICTIONARY", subject=0)
    before = snapshot(installed)
    user_error(monkeypatch, ops.swap, "No source avatar 'nobody'", source="nobody")
    user_error(monkeypatch, ops.swap, "source is the active avatar", source=target.name)
    body = parts(installed, target).body
    body.data.vertices.foreach_set("select", np.zeros(13718, bool))
    user_error(monkeypatch, ops.swap, f"'{body.name}' is not in Edit Mode", source=source.name)
    bpy.context.view_layer.objects.active = body
    bpy.ops.object.mode_set(mode="EDIT")
    bpy.ops.mesh.select_all(action="DESELECT")
    user_error(monkeypatch, ops.swap, "No vertices to swap", source=source.name)
    bpy.ops.object.mode_set(mode="OBJECT")
    bpy.context.view_layer.objects.active = target
    user_error(monkeypatch, ops.swap, r"no vertex group 'nope': pick one in Humans > Edit > Group \(regions: region_",
               source=source.name, vertex_group="nope")
    assert_unchanged(installed, before)

    # A source of another topology (its body mesh edited): refused, nothing changes.
    source_body = parts(installed, source).body
    bpy.context.view_layer.objects.active = source_body
    bpy.ops.object.mode_set(mode="EDIT")
    bpy.ops.mesh.select_all(action="DESELECT")
    bpy.ops.object.mode_set(mode="OBJECT")
    source_body.data.vertices[0].select = True
    bpy.ops.object.mode_set(mode="EDIT")
    bpy.ops.mesh.delete(type="VERT")
    bpy.ops.object.mode_set(mode="OBJECT")
    bpy.context.view_layer.objects.active = target
    target_before = codebooks(installed, target)
    user_error(monkeypatch, ops.swap, "different body topologies", source=source.name, vertex_group="region_head")
    np.testing.assert_array_equal(codebooks(installed, target)[0], target_before[0])
    # The edited body itself as the target.
    bpy.context.view_layer.objects.active = source
    user_error(monkeypatch, ops.extract, "13717 vertices but its body model has 13718", **COARSE)


def test_paint_views_and_refit_change_the_texture_only(ops, installed, monkeypatch):
    import bpy

    armature = new_avatar(ops, source="DICTIONARY", subject=0)
    before = codebooks(installed, armature)
    assert ops.render_views(resolution=64) == {"FINISHED"}
    paint = installed.operators.paint
    views = paint.view_images(parts(installed, armature).body)
    assert [v.name for v in views] == [f"{armature.name} {n}" for n in paint.RING_VIEW_NAMES]
    points = installed.blender_data.image_to_array(views[0][paint.POINTS])
    mask = points[..., 3] > 0.5
    assert mask.mean() > 0.05 and np.abs(points[mask, :3]).max() < 1.2  # surface points, armature space

    # "Paint a logo": a red block over the middle of the front view.
    pixels = installed.blender_data.image_to_array(views[0])
    block = np.zeros(mask.shape, bool)
    block[20:40, 24:40] = True
    pixels[block & mask, :3] = (1.0, 0.0, 0.0)
    views[0].pixels.foreach_set(np.ascontiguousarray(pixels[::-1]).ravel())
    assert ops.refit_texture(steps=5) == {"FINISHED"}
    geometry, texture = codebooks(installed, armature)
    np.testing.assert_array_equal(geometry, before[0])
    # Only rows under the paint move: vertices of the body faces closest to the painted pixels' points.
    import torch

    from core.query import BodyQuery

    avatar = parts(installed, armature)
    faces = sub(installed, 'engine').body_model(avatar.kind).query_faces()
    body = torch.as_tensor(avatar.posed_body(bpy.context), dtype=torch.float32)
    painted = torch.from_numpy(np.ascontiguousarray(points[block & mask, :3]))
    under = BodyQuery(body, faces).local_coords(painted).vertex_ids
    changed = np.flatnonzero((texture != before[1]).any(1))
    assert len(changed) > 0 and set(changed) <= set(under.flatten().tolist())

    # Bad input: an image that is no paint view, and views of an older pose.
    other = bpy.data.images.new("plain", 64, 64)
    snap = snapshot(installed)
    user_error(monkeypatch, ops.refit_texture, "'plain' was not made by Render Paint Views", image="plain")
    armature.pose.bones["upperarm01.L"].rotation_quaternion = (0.9, 0.0, 0.0, 0.44)
    paint_block(installed, views[1], colour=(0.0, 0.0, 1.0))  # paint on a view of the old pose
    snap = snapshot(installed)
    back = "put the avatar back as it was when they were rendered"
    user_error(monkeypatch, ops.refit_texture, rf"show '{armature.name}' in another pose or geometry: {back}")
    user_error(monkeypatch, ops.refit_texture, f"{views[1].name} show .* in another pose", image=views[1].name)
    user_error(monkeypatch, ops.render_views, "hold paint not refitted yet: put the avatar back in the pose and "
                                              "geometry they were rendered in and Refit Texture", resolution=64)
    assert_unchanged(installed, snap)
    bpy.data.images.remove(other)


def test_views_of_two_resolutions_are_refitted_one_at_a_time(ops, installed, monkeypatch):
    import bpy

    armature = new_avatar(ops, source="DICTIONARY", subject=0)
    camera = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
    bpy.context.collection.objects.link(camera)
    camera.location, camera.rotation_euler = (0.0, -4.0, 1.0), (1.5708, 0.0, 0.0)
    bpy.context.scene.camera = camera
    bpy.context.view_layer.objects.active = armature
    assert ops.render_views(views="RING", resolution=64) == {"FINISHED"}
    assert ops.render_views(views="CAMERA", resolution=96) == {"FINISHED"}
    front = bpy.data.images[f"{armature.name} Front"]
    paint_block(installed, front)
    snap = snapshot(installed)
    user_error(monkeypatch, ops.refit_texture, r"have different resolutions \(.*Camera 96px.*Front 64px.*\): refit "
                                               r"them one at a time")
    assert_unchanged(installed, snap)
    assert ops.refit_texture(image=front.name, steps=2) == {"FINISHED"}


def distance_to(points, vertices):
    from scipy.spatial import cKDTree

    return cKDTree(vertices).query(points)[0]


def surface_vertices(installed, surface):
    import bpy

    return installed.blender_data.evaluated_vertices(surface, bpy.context.evaluated_depsgraph_get())


def paint_block(installed, view, colour=(1.0, 0.0, 0.0)):
    """A colour block on the middle of a view, on the body only; the painted pixel mask."""
    data, paint = sub(installed, "blender_data"), sub(installed, "operators.paint")
    pixels = data.image_to_array(view)
    block = np.zeros(pixels.shape[:2], bool)
    block[20:40, 24:40] = True
    block &= data.image_to_array(view[paint.POINTS])[..., 3] > 0.5
    pixels[block, :3] = colour
    view.pixels.foreach_set(np.ascontiguousarray(pixels[::-1]).ravel())
    return block


def test_paint_is_kept_through_texture_changes_renders_and_saves(ops, installed, monkeypatch, tmp_path, capfd):
    """Paint, then change the texture (a sample): the refit applies the paint on top of the new
    texture; unrefitted paint is not thrown away by a new render and is saved with the file."""
    import bpy

    data, paint = sub(installed, "blender_data"), sub(installed, "operators.paint")
    armature = new_avatar(ops, source="DICTIONARY", subject=0)
    body = parts(installed, armature).body
    assert ops.render_views(resolution=64) == {"FINISHED"}
    front = paint.view_images(body)[0]
    block = paint_block(installed, front)
    assert front.is_dirty
    # Unrefitted paint: a new render of the same views is refused, and a save keeps the paint.
    user_error(monkeypatch, ops.render_views, "hold paint not refitted yet", resolution=64)
    path, name = tmp_path / "painted.blend", armature.name
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    bpy.ops.wm.open_mainfile(filepath=str(path))
    armature = bpy.data.objects[name]
    body = parts(installed, armature).body
    front = paint.view_images(body)[0]
    np.testing.assert_allclose(data.image_to_array(front)[block, :3], [(1.0, 0.0, 0.0)] * int(block.sum()), atol=1e-6)
    bpy.context.view_layer.objects.active = armature
    user_error(monkeypatch, ops.render_views, "hold paint not refitted yet", resolution=64)  # saved, not refitted
    # The texture changes after the render: the refit frees only the painted features and keeps the rest.
    assert ops.sample(geometry=False, texture=True, seed_texture=7) == {"FINISHED"}
    sampled = data.read_codebook(body, "texture")
    capfd.readouterr()
    assert ops.refit_texture(steps=20) == {"FINISHED"}
    # The report says how far the paint comes back: pure red after 20 steps, far (a warning).
    reported = re.search(r"Warning: .*the paint comes back ([0-9.]+) off", capfd.readouterr().out)
    assert reported and 0.08 < float(reported.group(1)) < 1
    refitted = data.read_codebook(body, "texture")
    moved = np.flatnonzero((refitted != sampled).any(1))
    assert 0 < len(moved) < 600  # the rows under the block (a texture-wide undo moved thousands)
    front = paint.view_images(body)[0]
    assert not front.is_dirty and not paint.has_paint(front, refitted)  # packed, in the texture: a render may replace it
    # The warning's advice, more Steps, refits the same paint again, from the texture it made.
    assert ops.refit_texture(steps=40) == {"FINISHED"}
    again = data.read_codebook(body, "texture")
    assert 0 < len(np.flatnonzero((again != refitted).any(1))) < 600
    assert ops.render_views(resolution=64) == {"FINISHED"}
    # A camera view keeps the ring views; one that sees nothing of the avatar is refused.
    camera = bpy.data.objects.new("Cam", bpy.data.cameras.new("Cam"))
    bpy.context.collection.objects.link(camera)
    bpy.context.scene.camera = camera
    camera.location, camera.rotation_euler = (0.0, -4.0, 1.0), (1.5708, 0.0, 0.0)
    assert ops.render_views(views="CAMERA", resolution=64) == {"FINISHED"}
    assert len(paint.view_images(body)) == 5
    camera.rotation_euler = (1.5708, 0.0, 3.1416)  # looking away
    user_error(monkeypatch, ops.render_views, "shows nothing of", views="CAMERA", resolution=64)
    assert len(paint.view_images(body)) == 5
    # Views the refit cannot read right are refused, naming what to do.
    front, left = (next(i for i in paint.view_images(body) if i[paint.LABEL] == label) for label in ("Front", "Left"))
    front.colorspace_settings.name = "Linear Rec.709"
    user_error(monkeypatch, ops.refit_texture, "colour space: set it back to sRGB", image=front.name)
    front.colorspace_settings.name = "sRGB"
    bpy.data.images.remove(front[paint.POINTS])
    user_error(monkeypatch, ops.refit_texture, r"cannot be refitted: its companion images .* were deleted. Delete it "
                                               r"\(Outliner > Blender File > Images\) and render the views again")
    # A 16-bit PNG of the view loaded into it (an outside editor's round trip): float pixels, linear.
    back = next(i for i in paint.view_images(body) if i[paint.LABEL] == "Back")
    sixteen = bpy.data.images.new("sixteen", *back.size, float_buffer=True)
    data.set_image_pixels(sixteen, data.image_to_array(back))
    sixteen.filepath_raw, sixteen.file_format = str(tmp_path / "back16.png"), "PNG"
    sixteen.save()
    back.unpack(method="REMOVE")
    back.filepath, back.source = str(tmp_path / "back16.png"), "FILE"
    back.reload()
    assert back.is_float and back.colorspace_settings.name == "sRGB"
    user_error(monkeypatch, ops.refit_texture, r"cannot be refitted: it holds float pixels", image=back.name)
    # Nor replaced by a render: they may hold paint that can no longer be told from the render.
    left.scale(32, 32)
    user_error(monkeypatch, ops.render_views, r"'.* Front' \(its companion images .* were deleted\), '.* Left' \(it "
                                              r"was resized after rendering\), '.* Back' \(it holds float pixels.*\): "
                                              r"their paint can be neither refitted nor kept, so the render does not "
                                              r"replace them: delete them", resolution=64)
    # Deleted by hand, as advised: its companions go with it at the next save (they have no fake user).
    companions = [left[paint.POINTS].name, left[paint.RENDERED].name]
    bpy.data.images.remove(left)
    path = tmp_path / "deleted_view.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    bpy.ops.wm.open_mainfile(filepath=str(path))
    assert not set(companions) & set(bpy.data.images.keys())


def test_paint_survives_a_colour_space_slip_erasing_a_resize_and_a_missing_view_file(ops, installed, monkeypatch,
                                                                                       tmp_path):
    """Following the colour-space refusal's advice keeps the paint; erased (transparent) pixels
    show the render, so they are no paint; a resized view is named as such by an all-views refit;
    a view whose file went missing neither breaks the save nor costs the other views their paint."""
    import bpy

    data, paint = sub(installed, "blender_data"), sub(installed, "operators.paint")
    armature = new_avatar(ops, source="DICTIONARY", subject=0)
    name, body = armature.name, parts(installed, armature).body
    assert ops.render_views(resolution=64) == {"FINISHED"}
    front, left, back, right = paint.view_images(body)
    # Another colour space picked by mistake, then paint: refused; setting it back reloads the
    # image from its packed copy, which the refusal made hold the paint.
    front.colorspace_settings.name = "Linear Rec.709"
    block = paint_block(installed, front)
    red = [(1.0, 0.0, 0.0)] * int(block.sum())
    user_error(monkeypatch, ops.refit_texture, "colour space: set it back to sRGB", image=front.name)
    front.colorspace_settings.name = "sRGB"
    np.testing.assert_allclose(data.image_to_array(front)[block, :3], red, atol=1e-6)
    # Erased to transparent: the render shows through, nothing to refit; half erased: half paint.
    rendered = data.image_to_array(left[paint.RENDERED])[..., :3]
    pixels = data.image_to_array(left)
    pixels[20:40, 24:40] = (0.0, 0.0, 0.0, 0.0)
    data.set_image_pixels(left, pixels)
    assert not paint.view_paint(left)[1].any()
    user_error(monkeypatch, ops.refit_texture, "do not differ", image=left.name)
    pixels[20:40, 24:40] = (1.0, 0.0, 0.0, 0.5)
    data.set_image_pixels(left, pixels)
    colours = paint.view_paint(left)[0]
    np.testing.assert_allclose(colours[20:40, 24:40], 0.5 * rendered[20:40, 24:40] + [0.5, 0.0, 0.0], atol=3e-3)
    # One view resized: the refit of all views names it, as the render does.
    right.scale(32, 32)
    user_error(monkeypatch, ops.refit_texture, f"'{right.name}' cannot be refitted: it was resized after rendering")
    paint.remove_view(right)
    # The Back view unpacked to a file that then went missing (File > External Data, the .blend
    # moved without it): the save still packs the paint of the others.
    back.filepath_raw, back.file_format = str(tmp_path / "back.png"), "PNG"
    back.save()
    back.unpack(method="REMOVE")
    back.filepath, back.source = str(tmp_path / "back.png"), "FILE"
    (tmp_path / "back.png").unlink()
    back.reload()
    assert tuple(back.size) == (0, 0) and "has no pixels" in paint.unreadable(back)
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "missing_view.blend"))
    bpy.ops.wm.open_mainfile(filepath=str(tmp_path / "missing_view.blend"))
    front = paint.view_images(parts(installed, bpy.data.objects[name]).body)[0]
    np.testing.assert_allclose(data.image_to_array(front)[block, :3], red, atol=1e-6)


def test_a_deleted_avatar_leaves_the_saved_file_with_its_paint_views(ops, installed, tmp_path):
    """Paint views have fake users and point at their body, which kept a deleted avatar, unseen,
    in the .blend: a save drops the views of a body that is in no collection any more."""
    import bpy

    paint = sub(installed, "operators.paint")
    kept = new_avatar(ops, source="DICTIONARY", subject=1)
    kept_name = kept.name
    assert ops.render_views(resolution=64) == {"FINISHED"}
    kept_views = paint.view_images(parts(installed, kept).body)
    kept_images = sorted([i.name for i in kept_views] + [i[key].name for i in kept_views
                                                         for key in (paint.POINTS, paint.RENDERED)])
    deleted = new_avatar(ops, source="DICTIONARY", subject=0)
    assert ops.render_views(resolution=64) == {"FINISHED"}
    kept.editable_humans.swap_source = deleted  # the Edit panel's Source: a pointer that would keep it too
    body = parts(installed, deleted).body
    deleted_name, mesh = deleted.name, body.data.name
    names = {deleted_name, body.name}
    for obj in bpy.context.view_layer.objects:
        obj.select_set(obj.name in names)
    assert bpy.ops.object.delete() == {"FINISHED"}
    assert body.name in bpy.data.objects and len(bpy.data.images) == 2 * len(kept_images)  # held by its views
    path = tmp_path / "deleted.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    bpy.ops.wm.open_mainfile(filepath=str(path))
    assert not names & set(bpy.data.objects.keys()) and mesh not in bpy.data.meshes
    assert deleted_name not in bpy.data.armatures and bpy.data.objects[kept_name].editable_humans.swap_source is None
    assert sorted(bpy.data.images.keys()) == kept_images
    assert len(paint.view_images(parts(installed, bpy.data.objects[kept_name]).body)) == 4


def test_a_body_deleted_beside_its_paint_views_is_no_avatar_any_more(ops, installed, monkeypatch):
    """X leaves a body its paint views point at as an orphan child of the armature, in no
    collection: the operators must not go on writing to it unseen."""
    import bpy

    armature = new_avatar(ops, source="DICTIONARY", subject=0)
    assert ops.render_views(resolution=64) == {"FINISHED"}
    body = parts(installed, armature).body
    for obj in bpy.context.view_layer.objects:
        obj.select_set(obj == body)
    assert bpy.ops.object.delete() == {"FINISHED"}
    assert body in armature.children[:] and not body.users_collection
    bpy.context.view_layer.objects.active = armature
    assert parts(installed, armature) is None
    user_error(monkeypatch, ops.sample, f"'{armature.name}' has no body any more \\(it was deleted or unparented\\): "
                                        f"undo that", geometry=True, texture=True)


def test_paint_is_refitted_after_the_avatar_is_turned_scaled_or_parented(ops, installed, monkeypatch):
    """Turning or scaling the armature, or an Empty it is parented to, changes neither the pose nor
    the body: its paint views stay refittable (inverting the float32 world matrix came ~6e-8 off
    identity, which moved every vertex, so the views read as "another pose")."""
    import bpy

    paint = sub(installed, "operators.paint")
    armature = new_avatar(ops, source="DICTIONARY", subject=0)
    body = parts(installed, armature).body
    layout = bpy.data.objects.new("Layout", None)
    bpy.context.scene.collection.objects.link(layout)
    assert ops.render_views(resolution=64) == {"FINISHED"}
    for move in (lambda: setattr(armature, "rotation_euler", (0.0, 0.0, 0.65)),
                 lambda: setattr(armature, "scale", (1.5, 1.5, 1.5)),
                 lambda: setattr(armature, "parent", layout),
                 lambda: setattr(layout, "rotation_euler", (0.0, 0.0, 0.44))):
        move()
        bpy.context.view_layer.update()
        paint_block(installed, paint.view_images(body)[0])
        bpy.context.view_layer.objects.active = armature
        assert ops.refit_texture(steps=2) == {"FINISHED"}
    assert ops.render_views(resolution=64) == {"FINISHED"}
    # Views rendered before the body's vertices were kept with them: compared by fingerprint.
    for view in paint.view_images(body):
        del view[paint.POSE]
    paint_block(installed, paint.view_images(body)[0])
    assert ops.refit_texture(steps=2) == {"FINISHED"}
    bone = armature.pose.bones["upperarm01.L"]
    bone.rotation_mode, bone.rotation_euler = "XYZ", (0.0, 0.0, 0.2)
    bpy.context.view_layer.update()
    paint_block(installed, paint.view_images(body)[0], colour=(0.0, 0.0, 1.0))
    user_error(monkeypatch, ops.refit_texture, "in another pose or geometry", steps=2)


def test_a_paint_view_linked_from_a_library_stays_linked_through_a_save(ops, installed, tmp_path):
    """A view linked on its own (File > Link > Image, say as a reference): its body is linked along
    in no collection, which a save took for a deleted avatar and removed with the view."""
    import bpy

    paint = installed.operators.paint
    new_avatar(ops, source="DICTIONARY", subject=0)
    assert ops.render_views(resolution=32) == {"FINISHED"}
    library = tmp_path / "views.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(library))
    bpy.ops.wm.read_homefile(use_empty=True)
    with bpy.data.libraries.load(str(library), link=True) as (source, target):
        target.images = [name for name in source.images if name.endswith(" Front")]
    name = target.images[0].name
    reference = bpy.data.materials.new("Reference")  # a user, which a file needs to keep a link
    reference.use_fake_user = True
    reference.node_tree.nodes.new("ShaderNodeTexImage").image = target.images[0]
    path = tmp_path / "linking.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    bpy.ops.wm.open_mainfile(filepath=str(path))
    linked = [i for i in bpy.data.images if paint.FINGERPRINT in i]
    assert [i.name for i in linked] == [name] and linked[0].library is not None


def test_an_undone_refit_leaves_the_paint_not_refitted(ops, installed, monkeypatch, tmp_path):
    """Undo brings the texture back but not an image's pixel buffer: the paint still on the view
    is then paint the texture lacks, which a new render must not throw away."""
    import bpy

    data, paint = sub(installed, "blender_data"), sub(installed, "operators.paint")
    armature = new_avatar(ops, source="DICTIONARY", subject=0)
    name, body = armature.name, parts(installed, armature).body
    assert ops.render_views(resolution=64) == {"FINISHED"}
    block = paint_block(installed, paint.view_images(body)[0])
    before = data.read_codebook(body, "texture")
    bpy.ops.ed.undo_push(message="painted")  # the bpy module starts its undo system on the first push
    assert ops.refit_texture("EXEC_DEFAULT", True, steps=5) == {"FINISHED"}
    assert not paint.has_paint(paint.view_images(body)[0], data.read_codebook(body, "texture"))
    assert bpy.ops.ed.undo() == {"FINISHED"}
    body = parts(installed, bpy.data.objects[name]).body
    np.testing.assert_array_equal(data.read_codebook(body, "texture"), before)
    front = paint.view_images(body)[0]
    np.testing.assert_allclose(data.image_to_array(front)[block, :3], [(1.0, 0.0, 0.0)] * int(block.sum()), atol=1e-6)
    assert paint.has_paint(front, before)
    bpy.context.view_layer.objects.active = bpy.data.objects[name]
    user_error(monkeypatch, ops.render_views, "hold paint not refitted yet", resolution=64)
    # The pixel buffer holds the paint but is not dirty (the refit had packed it): a save keeps it.
    assert not front.is_dirty
    path = tmp_path / "undone.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    bpy.ops.wm.open_mainfile(filepath=str(path))
    body = parts(installed, bpy.data.objects[name]).body
    front = paint.view_images(body)[0]
    np.testing.assert_allclose(data.image_to_array(front)[block, :3], [(1.0, 0.0, 0.0)] * int(block.sum()), atol=1e-6)
    assert paint.has_paint(front, data.read_codebook(body, "texture"))
    bpy.context.view_layer.objects.active = bpy.data.objects[name]
    assert ops.refit_texture(steps=5) == {"FINISHED"}  # and it refits as before the undo


def test_paint_made_while_views_render_is_not_thrown_away(ops, installed, monkeypatch):
    """The UI stays live while Render Paint Views runs: paint put on a view meanwhile stops the
    render from replacing that view when it ends."""

    import bpy

    paint, long_job = sub(installed, "operators.paint"), installed.operators.long_job
    armature = new_avatar(ops, source="DICTIONARY", subject=0)
    body = parts(installed, armature).body
    assert ops.render_views(resolution=64) == {"FINISHED"}
    started = []

    def start_interactively(self, context):
        started.append(self)
        return self.start_modal(context)

    monkeypatch.setattr(long_job.LongJobOperator, "run", start_interactively)
    assert ops.render_views(resolution=64) == {"RUNNING_MODAL"}  # nothing painted yet: it starts
    front = paint.view_images(body)[0]
    block = paint_block(installed, front)
    with pytest.raises(Exception, match="hold paint not refitted yet"):
        until_ended(started[-1])
    views = paint.view_images(body)
    assert len(views) == len(paint.RING_VIEW_NAMES) and views[0] == front
    np.testing.assert_allclose(sub(installed, "blender_data").image_to_array(front)[block, :3],
                               [(1.0, 0.0, 0.0)] * int(block.sum()), atol=1e-6)


def test_extraction_follows_the_pose_and_the_surface_follows_the_armature(ops, installed, tmp_path, monkeypatch):
    import bpy

    armature = new_avatar(ops, source="DICTIONARY", subject=0)
    avatar = parts(installed, armature)
    rest_body = avatar.posed_body(bpy.context)
    bones = armature.pose.bones
    bones["upperarm01.L"].rotation_mode = "XYZ"
    bones["upperarm01.L"].rotation_euler = (0.0, 0.0, 1.2)
    bones["upperleg01.R"].rotation_mode = "XYZ"
    bones["upperleg01.R"].rotation_euler = (0.8, 0.0, 0.0)
    posed_body = avatar.posed_body(bpy.context)
    moved = np.linalg.norm(posed_body - rest_body, axis=1) > 0.15
    assert ops.extract(**COARSE) == {"FINISHED"}
    surface = parts(installed, armature).surface
    assert surface.parent == armature and surface.modifiers[0].type == "ARMATURE"
    vertices = surface_vertices(installed, surface)
    assert np.percentile(distance_to(vertices, posed_body), 95) < 0.08
    # Near the moved limbs the surface is at the posed body, not at the rest pose.
    near_limb = distance_to(vertices, posed_body[moved]) < 0.03
    assert near_limb.sum() > 50
    assert np.median(distance_to(vertices[near_limb], rest_body[moved])) > 0.1

    # Live preview: a new pose moves the surface with the body before any re-extraction.
    bones["upperarm01.L"].rotation_euler = (0.0, 0.0, -0.3)
    new_body = avatar.posed_body(bpy.context)
    follows = surface_vertices(installed, surface)
    assert np.percentile(distance_to(follows, new_body), 95) < 0.08
    assert np.abs(follows - vertices).max() > 0.2

    # Export Surface writes the surface alone through Blender's exporters, whatever is selected.
    import trimesh
    from mathutils import Vector

    # A vertex-coloured (preview) export reads back with its colours, as evaluate and Import read it.
    from core.scan.io import load_scan

    for name, file_format in (("preview.glb", "GLB"), ("preview.obj", "OBJ")):
        assert ops.export_surface(filepath=str(tmp_path / name), file_format=file_format) == {"FINISHED"}
        preview = load_scan(tmp_path / name, units="m")
        assert preview.vertex_colors is not None and not any("grey" in note for note in preview.notes), name
    assert ops.extract(quality="FINAL", voxel_size=0.03, texture_size=128) == {"FINISHED"}  # textured, coarse
    surface = parts(installed, armature).surface
    follows = surface_vertices(installed, surface)
    layer = bpy.context.view_layer
    for obj in layer.objects:
        obj.select_set(True)
    layer.objects.active = armature
    assert ops.export_surface(filepath=str(tmp_path / "a.glb"), file_format="GLB") == {"FINISHED"}
    assert ops.export_surface(filepath=str(tmp_path / "a.glb"), file_format="OBJ") == {"FINISHED"}  # -> a.obj
    assert all(obj.select_get() for obj in layer.objects) and layer.objects.active == armature
    # A folder that cannot be made, one nobody may write to: one line that names the path, no exporter traceback.
    monkeypatch.setenv("EDITABLE_HUMANS_RAISE_ERRORS", "0")
    for target in ("/proc/editable_humans/a.glb", "/proc/a.glb", "/proc/a.obj"):
        with pytest.raises(RuntimeError, match=rf"(Cannot export to|Could not write) {re.escape(target)}") as error:
            ops.export_surface(filepath=target, file_format=target[-3:].upper())
        assert "Traceback" not in str(error.value)
    monkeypatch.setenv("EDITABLE_HUMANS_RAISE_ERRORS", "1")
    # No file name (a folder, the browser's name field cleared, a bare extension): refused; before,
    # a folder 'out/' wrote out.glb beside it and '' failed on Path('.').
    (tmp_path / "out").mkdir()
    for target in (f"{tmp_path}/out/", str(tmp_path / "out"), "", str(tmp_path / ".glb")):
        user_error(monkeypatch, ops.export_surface, "Export Surface needs a file name", filepath=target,
                   file_format="GLB")
    assert not list(tmp_path.glob("*.glb.glb")) and not (tmp_path / "out.glb").exists()
    triangles = sum(len(p.vertices) - 2 for p in surface.data.polygons)
    posed = np.array([armature.matrix_world @ Vector(v) for v in follows])  # world space, as shown
    for name in ("a.glb", "a.obj"):  # both Y up; both as posed on screen, not the stored rest pose
        exported = trimesh.load(tmp_path / name, force="mesh", process=False)
        assert len(exported.faces) == triangles, name
        blender_frame = np.asarray(exported.vertices) @ np.array([[1, 0, 0], [0, 0, 1], [0, -1, 0]])
        assert distance_to(blender_frame, posed).max() < 1e-4, name
    assert "map_Kd a.png" in (tmp_path / "a.mtl").read_text() and (tmp_path / "a.png").stat().st_size > 1000
    # The PNG holds the baked pixels themselves, whatever the scene's view transform (AgX here).
    from PIL import Image

    baked = surface.data.materials[0].node_tree.nodes["Image Texture"].image
    written = np.asarray(Image.open(tmp_path / "a.png").convert("RGBA"), np.float32)[::-1] / 255
    stored = np.asarray(baked.pixels[:], np.float32).reshape(written.shape)
    assert bpy.context.scene.view_settings.view_transform != "Standard"
    assert np.abs(written - stored).max() < 1.5 / 255


def test_extract_and_export_take_the_pose_and_pixels_on_screen_whatever_the_modes(ops, installed, tmp_path):
    """An armature in Edit Mode (Blender then evaluates the body at rest, while the pose bones stay
    posed), a keyed pose at frame 20 (the glTF exporter went to frame 0), a shape key on the
    surface (glTF wrote its Basis), an unselectable surface (an empty file), unsaved paint on the
    texture (the OBJ's PNG was the packed bake) and a surface in Texture Paint mode (left for
    Object Mode): extraction and both exports still give the pose and pixels on screen, and the
    modes and settings come back. The surface goes where the body is, not into a hidden rig's collection."""
    import bpy
    import trimesh
    from mathutils import Vector
    from PIL import Image

    armature = new_avatar(ops, source="DICTIONARY", subject=0)
    avatar = parts(installed, armature)
    layer, scene = bpy.context.view_layer, bpy.context.scene
    rig = bpy.data.collections.new("Rig")
    scene.collection.children.link(rig)
    for collection in armature.users_collection:
        collection.objects.unlink(armature)
    rig.objects.link(armature)
    layer.layer_collection.children["Rig"].exclude = True
    bone = armature.pose.bones["upperarm01.L"]
    bone.rotation_mode = "XYZ"
    scene.frame_set(1)
    bone.keyframe_insert("rotation_euler")
    scene.frame_set(20)
    bone.rotation_euler = (0.0, 0.0, 1.2)
    bone.keyframe_insert("rotation_euler")
    layer.layer_collection.children["Rig"].exclude = False
    layer.objects.active = armature
    bpy.ops.object.mode_set(mode="EDIT")
    assert ops.extract(quality="FINAL", voxel_size=0.03, texture_size=64) == {"FINISHED"}
    assert armature.mode == "EDIT"
    bpy.ops.object.mode_set(mode="OBJECT")
    surface = parts(installed, armature).surface
    assert surface.users_collection == avatar.body.users_collection
    posed_body = avatar.posed_body(bpy.context)
    assert np.percentile(distance_to(surface_vertices(installed, surface), posed_body), 95) < 0.08  # was 0.24 m

    surface.shape_key_add(name="Basis")
    surface.shape_key_add(name="Fix")
    surface.hide_select = True
    image = surface.data.materials[0].node_tree.nodes["Image Texture"].image
    image.pixels.foreach_set(np.tile(np.float32([1.0, 0.0, 0.0, 1.0]), image.size[0] * image.size[1]))
    layer.objects.active = surface
    bpy.ops.object.mode_set(mode="TEXTURE_PAINT")
    seen = np.array([armature.matrix_world @ Vector(v) for v in surface_vertices(installed, surface)])
    for name, file_format in (("posed.glb", "GLB"), ("posed.obj", "OBJ")):
        assert ops.export_surface(filepath=str(tmp_path / name), file_format=file_format) == {"FINISHED"}
        assert surface.mode == "TEXTURE_PAINT" and surface.hide_select and scene.frame_current == 20, name
        exported = trimesh.load(tmp_path / name, force="mesh", process=False)
        blender_frame = np.asarray(exported.vertices) @ np.array([[1, 0, 0], [0, 0, 1], [0, -1, 0]])
        assert distance_to(blender_frame, seen).max() < 1e-4, name  # was 0.43 m for the .glb
        texture = np.asarray(exported.visual.material.baseColorTexture if file_format == "GLB"
                             else Image.open(tmp_path / "posed.png"))
        assert (texture[..., :3].reshape(-1, 3).mean(0) == [255, 0, 0]).all(), name
    # Exported from the armature's Edit Mode: as posed, not at rest.
    bpy.ops.object.mode_set(mode="OBJECT")
    layer.objects.active = armature
    bpy.ops.object.mode_set(mode="EDIT")
    assert ops.export_surface(filepath=str(tmp_path / "edit.glb"), file_format="GLB") == {"FINISHED"}
    assert armature.mode == "EDIT"
    exported = trimesh.load(tmp_path / "edit.glb", force="mesh", process=False)
    blender_frame = np.asarray(exported.vertices) @ np.array([[1, 0, 0], [0, 0, 1], [0, -1, 0]])
    assert distance_to(blender_frame, seen).max() < 1e-4
    bpy.ops.object.mode_set(mode="OBJECT")


def test_a_body_blender_does_not_pose_is_refused(ops, installed, monkeypatch):
    armature = new_avatar(ops, source="DICTIONARY", subject=0)
    body = parts(installed, armature).body
    before = snapshot(installed)
    body.modifiers[0].show_viewport = False
    user_error(monkeypatch, ops.extract, "is not posed in the viewport", **COARSE)
    body.modifiers[0].show_viewport = True
    # A collection disabled in viewports (its monitor icon): Blender does not evaluate the body in it.
    import bpy

    hidden = bpy.data.collections.new("Disabled")
    bpy.context.scene.collection.children.link(hidden)
    for collection in body.users_collection:
        collection.objects.unlink(body)
    hidden.objects.link(body)
    hidden.hide_viewport = True
    user_error(monkeypatch, ops.extract, "a collection it is in is disabled in viewports", **COARSE)
    hidden.hide_viewport = False
    assert ops.extract(**COARSE) == {"FINISHED"}
    # Hidden with H (after extracting, to see the surface): still posed by Blender, so taken.
    posed = parts(installed, armature).posed_body(bpy.context)
    body.hide_set(True)
    np.testing.assert_array_equal(parts(installed, armature).posed_body(bpy.context), posed)
    assert ops.extract(**COARSE) == {"FINISHED"}
    body.hide_set(False)
    before = snapshot(installed)
    body.modifiers.new("Smooth", "SUBSURF")
    user_error(monkeypatch, ops.extract, r"other modifiers on \(Smooth\)", **COARSE)
    body.modifiers.remove(body.modifiers["Smooth"])
    # A bone renamed (F2): the body model poses bones by name; it was a KeyError traceback.
    bone = armature.data.bones["lowerarm01.L"]
    bone.name = "forearm.L"
    user_error(monkeypatch, ops.extract, r"has no bone 'lowerarm01.L': the body model poses its bones by these "
                                         r"names, so rename it back", **COARSE)
    armature.data.bones["forearm.L"].name = "lowerarm01.L"
    # Atlas faces below the engine's least: named by the panel's option; Preview does not atlas.
    user_error(monkeypatch, ops.extract, r"Atlas faces must be 0 \(the engine's default\) or at least 100, not 50",
               quality="FINAL", voxel_size=0.03, atlas_faces=50)
    assert_unchanged(installed, before)
    assert ops.extract(atlas_faces=50, **COARSE) == {"FINISHED"}


def test_a_surface_cut_by_the_grid_is_closed_and_the_user_warned(ops, installed, capfd):
    import trimesh

    import bpy

    armature = new_avatar(ops, source="DICTIONARY", subject=0)
    # No padding, and voxels that divide the body's height into 64 (a count the grid keeps, so
    # its top and bottom are the head's and the soles'): hair and shoes pass the border.
    height = np.ptp(parts(installed, armature).posed_body(bpy.context)[:, 2])
    capfd.readouterr()
    assert ops.extract(quality="PREVIEW", voxel_size=height / 64 * (1 + 1e-6), padding=0.0) == {"FINISHED"}
    assert re.search(r"Warning: .*reaches the edge of the extraction grid.*more Padding", capfd.readouterr().out)
    surface = parts(installed, armature).surface
    mesh = surface.data
    faces = np.array([p.vertices[:] for p in mesh.polygons])
    assert trimesh.Trimesh(surface_vertices(installed, surface), faces, process=False).is_watertight
    assert ops.extract(**COARSE) == {"FINISHED"}  # the default padding holds the whole surface
    assert "reaches the edge" not in capfd.readouterr().out


def test_a_body_moved_off_its_armature_is_extracted_where_it_is_seen(ops, installed):
    """G on the body mesh (an easy slip) moves it away from its armature: the engine takes it
    where it is seen, and a re-extraction puts a moved surface back on the armature."""
    import bpy

    armature = new_avatar(ops, source="DICTIONARY", subject=0)
    avatar = parts(installed, armature)
    avatar.body.location = (0.3, 0.0, 0.0)
    bpy.context.view_layer.update()
    assert ops.extract(**COARSE) == {"FINISHED"}
    surface = parts(installed, armature).surface
    body_world = np.array([avatar.body.matrix_world @ v.co for v in avatar.body.data.vertices])
    surface_world = np.array([surface.matrix_world @ v.co for v in surface.data.vertices])
    assert np.percentile(distance_to(surface_world, body_world), 95) < 0.08
    surface.location = (0.0, 1.0, 0.0)
    assert ops.extract(**COARSE) == {"FINISHED"}
    surface = parts(installed, armature).surface
    assert np.allclose(np.array(surface.matrix_local), np.eye(4))


def test_save_reload_extract_gives_the_same_surface(ops, installed, tmp_path):
    import bpy

    armature = new_avatar(ops, source="DICTIONARY", subject=1)
    name = armature.name
    armature.pose.bones["lowerarm01.R"].rotation_quaternion = (0.9, 0.3, 0.0, 0.0)
    assert ops.extract(**COARSE) == {"FINISHED"}
    first = surface_vertices(installed, parts(installed, armature).surface)
    path = tmp_path / "avatar.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    bpy.ops.wm.open_mainfile(filepath=str(path))
    bpy.context.view_layer.objects.active = bpy.data.objects[name]
    assert ops.extract(**COARSE) == {"FINISHED"}
    surfaces = [o for o in bpy.data.objects if o.editable_humans.role == "SURFACE"]
    assert len(surfaces) == 1  # updated in place
    np.testing.assert_allclose(surface_vertices(installed, surfaces[0]), first, atol=1e-5)


def test_paint_on_the_baked_texture_is_saved_with_the_file(ops, installed, tmp_path):
    """Texture Paint on the surface changes its image's pixel buffer; the .blend kept the packed
    bake, so the paint was gone on reopening (no prompt from File > Save)."""
    import bpy

    armature = new_avatar(ops, source="DICTIONARY", subject=0)
    assert ops.extract(quality="FINAL", voxel_size=0.03, texture_size=64) == {"FINISHED"}
    image = parts(installed, armature).surface.data.materials[0].node_tree.nodes["Image Texture"].image
    name = image.name
    image.pixels.foreach_set(np.tile(np.float32([1.0, 0.0, 0.0, 1.0]), 64 * 64))
    assert image.is_dirty
    path = tmp_path / "painted.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    bpy.ops.wm.open_mainfile(filepath=str(path))
    reopened = np.asarray(bpy.data.images[name].pixels[:], np.float32).reshape(-1, 4)
    np.testing.assert_allclose(reopened.mean(0), [1.0, 0.0, 0.0, 1.0], atol=1e-6)


class Event:
    """What modal() reads of a Blender event (Python cannot make Blender's own)."""

    def __init__(self, type, value="NOTHING"):
        self.type, self.value = type, value


def until_ended(operator, message="did not end"):
    """Timer events for a started modal operator until it ends (it passes them on while its job
    runs); its outcome."""
    import time

    import bpy

    deadline = time.monotonic() + 120
    while (outcome := operator.modal(bpy.context, Event("TIMER"))) & {"RUNNING_MODAL", "PASS_THROUGH"}:
        assert time.monotonic() < deadline, f"{operator.bl_label} {message}"
        time.sleep(0.05)
    return outcome


def test_a_job_ends_on_its_avatar_as_it_is_then(ops, installed, scan_path, monkeypatch):
    """What changed while a job ran counts when it ends: a linked duplicate of the body (Alt+D)
    makes the fit refuse to write (it would change both avatars), as it would at the start; a
    surface extracted while another collection became active goes beside its avatar."""
    import bpy

    long_job = installed.operators.long_job
    started = []

    def start_interactively(self, context):
        started.append(self)
        return self.start_modal(context)

    monkeypatch.setattr(long_job.LongJobOperator, "run", start_interactively)
    armature = new_avatar(ops, source="DICTIONARY", subject=0)
    body = parts(installed, armature).body
    before = codebooks(installed, armature)
    assert ops.fit(filepath=str(scan_path), **FAST_FIT) == {"RUNNING_MODAL"}
    twin = bpy.data.objects.new("Twin Body", body.data)  # the mesh shared, as Alt+D's copy shares it
    bpy.context.collection.objects.link(twin)
    with pytest.raises(Exception, match=f"'{body.name}' shares its mesh with 1 other object"):
        until_ended(started[-1])
    assert all(np.array_equal(a, b) for a, b in zip(codebooks(installed, armature), before))
    bpy.data.objects.remove(twin)

    other = bpy.data.collections.new("Elsewhere")
    bpy.context.scene.collection.children.link(other)
    namesake = new_avatar(ops, source="DICTIONARY", subject=1)
    bpy.context.view_layer.objects.active = armature
    assert ops.extract(**COARSE) == {"RUNNING_MODAL"}
    bpy.context.view_layer.active_layer_collection = bpy.context.view_layer.layer_collection.children["Elsewhere"]
    # Renamed while the job runs, and its old name given to another avatar: the result is still
    # its own (it was found by name, so went to the other one), named as it is now.
    name = armature.name
    armature.name = "Renamed Human"
    namesake.name = name
    assert until_ended(started[-1]) == {"FINISHED"}
    surface = parts(installed, armature).surface
    assert list(surface.users_collection) == list(armature.users_collection) and not other.objects
    assert surface.name == "Renamed Human Surface" and parts(installed, namesake).surface is None
    bpy.context.view_layer.objects.active = armature

    # The body left in Edit Mode in its scene while the window shows another: a refusal that says so.
    scene = bpy.context.window.scene
    assert ops.fit(filepath=str(scan_path), **FAST_FIT) == {"RUNNING_MODAL"}
    layer = bpy.context.view_layer
    layer.objects.active = body
    bpy.ops.object.mode_set(mode="EDIT")
    bpy.context.window.scene = bpy.data.scenes.new("Other Scene")
    try:
        with pytest.raises(Exception, match=f"'{body.name}' is in Edit Mode in another scene or view layer: switch back"):
            until_ended(started[-1])
    finally:
        bpy.context.window.scene = scene
    bpy.ops.object.mode_set(mode="OBJECT")
    assert all(np.array_equal(a, b) for a, b in zip(codebooks(installed, armature), before))


def test_a_surface_goes_into_the_scene_it_is_extracted_in(ops, installed):
    """An avatar linked into a second scene (Ctrl+L > Link Objects to Scene) and extracted there:
    the surface went into the body's first collection, of the other scene, hidden from this one."""
    import bpy

    armature = new_avatar(ops, source="DICTIONARY", subject=0)
    body = parts(installed, armature).body
    scene, layout = bpy.context.window.scene, bpy.data.scenes.new("Layout")
    for obj in (armature, body):
        layout.collection.objects.link(obj)
    bpy.context.window.scene = layout
    try:
        bpy.context.view_layer.objects.active = armature
        assert ops.extract(**COARSE) == {"FINISHED"}
        surface = parts(installed, armature).surface
        assert list(surface.users_collection) == [layout.collection]
        assert surface.name in bpy.context.view_layer.objects
    finally:
        bpy.context.window.scene = scene


def test_cancel_leaves_everything_as_it_was(ops, installed, scan_path, monkeypatch):
    """The interactive path: the job starts in its worker thread, Esc cancels it while its first
    step runs, the timer sees it stop, the operator ends CANCELLED; apply never runs."""
    import threading

    import bpy

    long_job = installed.operators.long_job
    started, applied, esc_pressed = [], [], threading.Event()

    def held_until_esc(steps):
        esc_pressed.wait(60)  # so that the job is still running when Esc comes
        return (yield from steps)

    def start_interactively(self, context):
        """What invoke does in an interactive Blender (bpy as a module always runs in background
        mode, where invoke runs the job synchronously), with a spy on the real prepare's output."""
        real_prepare = self.prepare

        def prepare(context):
            steps, apply = real_prepare(context)

            def spied_apply(context, result):
                applied.append(result)
                return apply(context, result)

            return held_until_esc(steps), spied_apply

        self.prepare = prepare
        started.append(self)
        return self.start_modal(context)

    new_avatar(ops, source="DICTIONARY", subject=0)
    before = snapshot(installed)
    monkeypatch.setattr(long_job.LongJobOperator, "run", start_interactively)
    for operator, kwargs in ((ops.fit, dict(filepath=str(scan_path), **FAST_FIT)), (ops.extract, COARSE),
                             (ops.render_views, dict(resolution=64)), (ops.import_scan, dict(filepath=str(scan_path)))):
        esc_pressed.clear()
        assert operator(**kwargs) == {"RUNNING_MODAL"}  # the modal handler now owns the operator
        job = long_job.ACTIVE_JOB
        assert job is started[-1]._job and not job.done
        assert started[-1].modal(bpy.context, Event("ESC", "PRESS")) == {"RUNNING_MODAL"}  # Esc is the job's
        esc_pressed.set()
        outcome = until_ended(started[-1], "did not stop after Esc")
        assert outcome == {"CANCELLED"}
        assert job.done and job.cancelled and job.result is None and job.error is None
        assert applied == []
        assert_unchanged(installed, before)
    # Esc after the last step, before a timer event applies the result: nothing is applied either.
    esc_pressed.set()  # the job runs through
    assert ops.extract(**COARSE) == {"RUNNING_MODAL"}
    job = long_job.ACTIVE_JOB
    assert job.wait(120) and job.result is not None
    assert started[-1].modal(bpy.context, Event("ESC", "PRESS")) == {"RUNNING_MODAL"}
    assert until_ended(started[-1]) == {"CANCELLED"} and applied == []
    assert_unchanged(installed, before)
    # Blender itself ends the modal handler (a file opened or a new one): cancel() stops the job.
    esc_pressed.clear()
    assert ops.extract(**COARSE) == {"RUNNING_MODAL"}
    job = long_job.ACTIVE_JOB
    threading.Timer(0.5, esc_pressed.set).start()
    started[-1].cancel(bpy.context)  # returns once the job's step has ended
    assert job.done and job.cancelled and job.result is None and applied == []
    assert_unchanged(installed, before)
    # The extension disabled mid-job (Blender then frees the operator without calling cancel):
    # the job is stopped and its timer removed, so none runs on beside a new one.
    esc_pressed.clear()
    assert ops.extract(**COARSE) == {"RUNNING_MODAL"}
    job = long_job.ACTIVE_JOB
    assert long_job.ACTIVE_TIMER is not None
    threading.Timer(0.5, esc_pressed.set).start()
    long_job.stop_active_job()
    assert job.done and job.cancelled and applied == []
    assert long_job.ACTIVE_JOB is None and long_job.ACTIVE_TIMER is None
    assert long_job.busy_message() is None  # free
    assert_unchanged(installed, before)


def test_surface_update_keeps_the_users_material_and_their_edit_mode(ops, installed, monkeypatch):
    """Update Surface interactively while the user edits the surface: the update waits for no
    one, leaves them in Edit Mode, and keeps the material they put on the surface."""

    import bpy

    long_job = installed.operators.long_job
    armature = new_avatar(ops, source="DICTIONARY", subject=0)
    assert ops.extract(quality="FINAL", voxel_size=0.03, texture_size=64) == {"FINISHED"}
    surface = parts(installed, armature).surface
    baked = surface.data.materials[0].node_tree.nodes["Image Texture"].image
    assert not baked.use_fake_user  # its material keeps it; a deleted surface does not leave it behind
    mine = bpy.data.materials.new("Mine")
    surface.data.materials[0] = mine
    smooth = surface.modifiers.new("Smooth", "CORRECTIVE_SMOOTH")  # after the pose, as the user wants it
    surface.modifiers["Armature"].show_viewport = False  # a setting the update puts back
    started = []

    def start_interactively(self, context):
        started.append(self)
        return self.start_modal(context)

    monkeypatch.setattr(long_job.LongJobOperator, "run", start_interactively)
    assert ops.extract(**COARSE) == {"RUNNING_MODAL"}
    bpy.context.view_layer.objects.active = surface
    bpy.ops.object.mode_set(mode="EDIT")
    outcome = until_ended(started[-1])
    assert outcome == {"FINISHED"} and surface.mode == "EDIT"
    bpy.ops.object.mode_set(mode="OBJECT")
    materials = list(surface.data.materials)
    assert materials[0] == mine and len(materials) == 2  # the new baked colours one slot away
    assert {g.name for g in surface.vertex_groups} >= {"root", "upperarm01.L"}
    assert [m.type for m in surface.modifiers] == ["ARMATURE", "CORRECTIVE_SMOOTH"] and surface.modifiers[1] == smooth
    surface.modifiers.remove(smooth)
    assert surface.modifiers["Armature"].show_viewport
    vertices = surface_vertices(installed, surface)
    assert np.percentile(distance_to(vertices, parts(installed, armature).posed_body(bpy.context)), 95) < 0.08


def test_copies_reordered_bodies_and_linked_avatars_are_refused(ops, installed, monkeypatch, tmp_path):
    import bpy

    armature = new_avatar(ops, source="DICTIONARY", subject=0)
    body = parts(installed, armature).body
    # Shift+D on the body alone: a second body mesh under the armature.
    copy = body.copy()
    copy.data = body.data.copy()
    bpy.context.collection.objects.link(copy)
    assert copy.parent == armature
    user_error(monkeypatch, ops.sample, "has 2 body meshes", texture=True)
    bpy.data.objects.remove(copy)
    # Alt+D on the whole avatar: a second avatar whose body shares the mesh, so its features.
    for obj in bpy.context.view_layer.objects:
        obj.select_set(obj in (armature, body))
    bpy.ops.object.duplicate_move_linked()
    twin = parts(installed, bpy.context.view_layer.objects.active)
    assert twin.armature != armature and twin.body.data == body.data
    before = snapshot(installed)
    user_error(monkeypatch, ops.sample, r"shares its mesh with 1 other object\(s\) \(a linked duplicate, Alt\+D\)",
               texture=True)
    assert_unchanged(installed, before)
    # Extraction only reads the shared mesh: the copy gets a surface of its own, the original none.
    assert ops.extract(**COARSE) == {"FINISHED"}
    twin = parts(installed, twin.armature)
    assert twin.surface is not None and parts(installed, armature).surface is None
    # Deleted (X) after views of it were rendered, the copy's body lives on for those views, in no
    # scene: no second avatar any more.
    bpy.context.view_layer.objects.active = twin.armature
    assert ops.render_views(resolution=32) == {"FINISHED"}
    for obj in bpy.context.view_layer.objects:
        obj.select_set(obj in (twin.surface, twin.body, twin.armature))
    twin_body = twin.body.name
    bpy.ops.object.delete()
    assert twin_body in bpy.data.objects and not bpy.data.objects[twin_body].users_collection
    bpy.context.view_layer.objects.active = armature
    assert ops.sample(texture=True) == {"FINISHED"}
    for image in [i for i in bpy.data.images if i.get(installed.operators.paint.BODY) == bpy.data.objects[twin_body]]:
        installed.operators.paint.remove_view(image)
    # A fake user on the mesh (Blender File view, shield icon) is no second avatar.
    body.data.use_fake_user = True
    bpy.context.view_layer.objects.active = armature
    assert ops.sample(texture=True) == {"FINISHED"}
    body.data.use_fake_user = False
    # Sort Elements (vertex count kept, order not): the rows would pair with other vertices.
    data = installed.blender_data
    rows = lambda: (lambda g: g[np.lexsort(g.T)])(data.read_codebook(body, "geometry"))  # in any vertex order
    before = rows()
    bpy.context.view_layer.objects.active = body
    bpy.ops.object.mode_set(mode="EDIT")
    bpy.ops.mesh.select_all(action="SELECT")
    bpy.ops.mesh.sort_elements(type="RANDOMIZE", elements={"VERT"})
    # Still in Edit Mode, sampling both kinds reads nothing: the write itself refuses the order.
    user_error(monkeypatch, ops.sample, "not its triangles", geometry=True, texture=True)
    bpy.ops.object.mode_set(mode="OBJECT")
    np.testing.assert_array_equal(rows(), before)  # the same rows, moved with their vertices only
    user_error(monkeypatch, ops.extract, "not its triangles", **COARSE)
    # An avatar linked from another file (File > Link) beside a local one of the same name.
    path = tmp_path / "library.blend"
    new_avatar(ops, source="DICTIONARY", subject=1)
    local = bpy.context.view_layer.objects.active
    local.editable_humans.swap_source = armature  # linked along with it, in no local collection
    bpy.ops.wm.save_as_mainfile(filepath=str(path), copy=True)
    with bpy.data.libraries.load(str(path), link=True) as (source, target):
        target.objects = [n for n in source.objects if n.startswith(local.name)]
    for obj in target.objects:
        bpy.context.collection.objects.link(obj)
    linked = next(o for o in target.objects if o.name == local.name)
    assert linked.library is not None and linked != local
    bpy.context.view_layer.objects.active = linked
    user_error(monkeypatch, ops.sample, "is linked from .*library.blend", texture=True)
    # Its views (a read) are its own, not those of the local avatar of its name.
    paint, images = installed.operators.paint, set(bpy.data.images)
    assert ops.render_views(resolution=32) == {"FINISHED"}
    views = [image for image in set(bpy.data.images) - images if paint.FINGERPRINT in image]
    assert len(views) == 4 and all(image[paint.BODY].library is not None for image in views)
    # A save takes the linked Swap source for what it is, not for a deleted avatar.
    source = linked.editable_humans.swap_source
    assert source is not None and source.library is not None and not source.users_collection
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "with_link.blend"), copy=True)
    assert linked.editable_humans.swap_source == source
    # A Swap source by name is the local avatar of that name (an override is local too); the
    # linked one is reached with its library's path, which the panel passes.
    bpy.context.view_layer.objects.active = local
    assert ops.sample(texture=True, seed_texture=7) == {"FINISHED"}  # the local one's texture now differs
    destination = new_avatar(ops, source="DICTIONARY", subject=0)
    head = installed.blender_data.vertex_group_members(parts(installed, destination).body, "region_head")
    for source, library in ((local, ""), (linked, linked.library.filepath)):
        assert ops.swap(source=local.name, source_library=library, vertex_group="region_head", geometry=False) == {
            "FINISHED"}
        np.testing.assert_array_equal(codebooks(installed, destination)[1][head], codebooks(installed, source)[1][head])
    assert not np.array_equal(codebooks(installed, local)[1][head], codebooks(installed, linked)[1][head])
    user_error(monkeypatch, ops.swap, f"No source avatar '{local.name}'", source=local.name,
               source_library="//elsewhere.blend", vertex_group="region_head")
    # Library overrides of it (Object > Library Override > Make): writes to their mesh would do nothing.
    linked_body = next(o for o in target.objects if o.parent == linked)
    armature_override = linked.override_create(remap_local_usages=True)
    body_override = linked_body.override_create(remap_local_usages=True)
    body_override.data = linked_body.data.override_create(remap_local_usages=True)
    body_override.parent = armature_override
    for obj in (armature_override, body_override):
        if not obj.users_collection:
            bpy.context.collection.objects.link(obj)
    bpy.context.view_layer.objects.active = armature_override
    user_error(monkeypatch, ops.sample, f"'{armature_override.name}' is a library override of linked data, so it "
                                        f"cannot change here: make it local", texture=True)
    # Overrides of the objects only, as Blender makes them by default: the mesh stays linked, and
    # the hidden linked original that uses it is no linked duplicate (Alt+D), which it was taken for.
    body_override.data = linked_body.data
    user_error(monkeypatch, ops.sample, f"'{armature_override.name}' is a library override of linked data",
               texture=True)


def test_second_long_job_is_refused(ops, installed, monkeypatch):
    import threading

    from core.progress import Progress

    long_job = installed.operators.long_job
    new_avatar(ops, source="DICTIONARY", subject=0)
    gate = threading.Event()

    def waiting():
        gate.wait()
        yield Progress(1, 1)

    long_job.ACTIVE_JOB = long_job.Job("Fit to Scan", waiting()).start()
    before = snapshot(installed)
    try:
        user_error(monkeypatch, ops.extract, "'Fit to Scan' is still running", **COARSE)
        assert ops.cancel_job() == {"FINISHED"}
    finally:
        gate.set()
        long_job.ACTIVE_JOB.wait(10)
    assert long_job.ACTIVE_JOB.cancelled
    assert_unchanged(installed, before)


def test_bad_scans_and_checkpoints_are_refused(ops, installed, scan_path, checkpoint, tmp_path, monkeypatch):
    from dataclasses import replace

    from core.checkpoint import BodyIdentity, load_checkpoint, save_checkpoint

    before = snapshot(installed)
    user_error(monkeypatch, ops.extract, "No active avatar", **COARSE)
    # Unregistered: the scan alone.
    alone = tmp_path / "alone" / "0000"
    alone.mkdir(parents=True)
    for suffix in (".obj", ".mtl", ".png"):
        shutil.copy(scan_path.with_suffix(suffix), alone)
    user_error(monkeypatch, ops.import_scan, "has no registered body.*python -m core register.*or turn on "
               "'Register if needed'", filepath=str(alone / scan_path.name), register_scan=False)
    # Far away: the registered body moved 30 cm sideways.
    far = tmp_path / "far" / "0000"
    shutil.copytree(scan_path.parent, far)
    smpl = far / "mesh-f00000_smpl.obj"
    lines = []
    for line in smpl.read_text().splitlines():
        if line.startswith("v "):
            _, x, y, z = line.split()[:4]
            line = f"v {float(x) + 0.3} {y} {z}"
        lines.append(line)
    smpl.write_text("\n".join(lines) + "\n")
    user_error(monkeypatch, ops.import_scan, "is not registered to it", filepath=str(far / scan_path.name))
    user_error(monkeypatch, ops.import_scan, "No scan file chosen: pick an OBJ, PLY, GLB or glTF scan", filepath="")
    # A pose for a bone the body lacks: refused before the fit (no half-made avatar after it).
    odd = tmp_path / "odd" / "0000"
    shutil.copytree(scan_path.parent, odd)
    params = json.loads(scan_path.with_suffix(".json").read_text())
    params["body"]["pose"]["bones"]["tail01"] = [0.0, 0.0, 0.5]
    odd.joinpath(scan_path.with_suffix(".json").name).write_text(json.dumps(params))
    user_error(monkeypatch, ops.import_scan, "Pose names bone 'tail01'", filepath=str(odd / scan_path.name))
    bone = "upperarm01.L"
    del params["body"]["pose"]["bones"]["tail01"]
    params["body"]["pose"]["bones"][bone] = [0.1, 0.2]  # an axis-angle rotation cut short
    odd.joinpath(scan_path.with_suffix(".json").name).write_text(json.dumps(params))
    user_error(monkeypatch, ops.import_scan, f"Pose of bone '{bone}' is \\[0.1, 0.2\\]: an axis-angle rotation is 3",
               filepath=str(odd / scan_path.name))
    # Missing, and made for another body topology.
    monkeypatch.setenv("EDITABLE_HUMANS_CHECKPOINT", str(tmp_path / "none.safetensors"))
    user_error(monkeypatch, ops.new_avatar, r"No model checkpoint at .*none.safetensors, which "
                                            r"\$EDITABLE_HUMANS_CHECKPOINT names \(it overrides the 'Model checkpoint'")
    model = load_checkpoint(checkpoint)
    other = replace(model, body=BodyIdentity("anny", 13718, 27000, "0123456789abcdef"))
    monkeypatch.setenv("EDITABLE_HUMANS_CHECKPOINT", str(save_checkpoint(tmp_path / "other.safetensors", other)))
    user_error(monkeypatch, ops.new_avatar, "was made for body anny .*load it with the body it was trained on")
    # Features a body mesh cannot hold (in blocks of 16 floats): refused before an avatar is made.
    from core.body import load_body
    from core.checkpoint import Checkpoint
    from core.model import DecoderConfig, Dictionary, rgb_decoder, sdf_decoder

    narrow = DecoderConfig(feature_dim=24)
    odd_model = Checkpoint.from_decoders(load_body("anny"), sdf_decoder(narrow), rgb_decoder(narrow),
                                         Dictionary.random(1, 13718, narrow))
    monkeypatch.setenv("EDITABLE_HUMANS_CHECKPOINT", str(save_checkpoint(tmp_path / "narrow.safetensors", odd_model)))
    user_error(monkeypatch, ops.new_avatar, r"has 24 features per vertex; a body mesh stores them in blocks of 16")
    assert_unchanged(installed, before)


def test_preferences_defaults(installed, monkeypatch, tmp_path):
    import bpy

    engine = sub(installed, 'engine')
    prefs = bpy.context.preferences.addons[installed.__name__].preferences
    assert prefs.checkpoint == "" and prefs.body_model == "anny" and prefs.device == "CPU"
    # SMPL-X chosen without its licensed files: the user's to supply, so a message naming the
    # preference, not a traceback.
    prefs.body_model, prefs.smplx_folder = "smplx", str(tmp_path)
    try:
        with pytest.raises(engine.UserError, match=f"{tmp_path}.*SMPLX_NEUTRAL.npz.*set 'SMPL-X folder' in Preferences"):
            engine.body_model()
    finally:
        prefs.body_model, prefs.smplx_folder = "anny", ""
    assert engine.DEFAULT_CHECKPOINT.parent.parent == engine.EXTENSION_DIR
    user_dir = bpy.utils.extension_path_user(installed.__name__)
    prefs.cache_folder = ""
    monkeypatch.setattr(engine, "ENVIRONMENT_CACHE", None)  # as if Blender started without the variable
    assert str(engine.cache_folder()).startswith(user_dir)
    assert not str(engine.cache_folder()).startswith(str(engine.EXTENSION_DIR))
    # Threads: the preference, else every CPU the process may run on (taskset, a container's share)
    import os

    import torch

    threads, cpus = torch.get_num_threads(), os.sched_getaffinity(0)
    try:
        prefs.threads = 1
        engine.configure()
        assert torch.get_num_threads() == 1
        prefs.threads = 0
        engine.configure()
        assert torch.get_num_threads() == len(cpus)
        os.sched_setaffinity(0, {min(cpus)})
        engine.configure()
        assert torch.get_num_threads() == 1  # was os.cpu_count(), the host's
    finally:
        os.sched_setaffinity(0, cpus)
        prefs.threads = 0
        torch.set_num_threads(threads)


def test_the_model_checkpoint_preference_is_loaded_and_reloaded_when_rewritten(installed, checkpoint, monkeypatch,
                                                                               tmp_path):
    """Without $EDITABLE_HUMANS_CHECKPOINT the preference names the model; a file rewritten in
    place (a retrained model saved over the old one) is read again, not served from memory."""
    import os
    from dataclasses import replace

    import bpy

    from core.checkpoint import load_checkpoint, save_checkpoint
    from core.model import Dictionary

    engine = sub(installed, "engine")
    prefs = bpy.context.preferences.addons[installed.__name__].preferences
    model = load_checkpoint(checkpoint)
    path = save_checkpoint(tmp_path / "mine.safetensors", model)
    monkeypatch.delenv("EDITABLE_HUMANS_CHECKPOINT")
    prefs.checkpoint = str(path)
    try:
        body = engine.body_model()
        assert engine.checkpoint_path() == path
        assert engine.checkpoint(body).dictionary.subjects == model.dictionary.subjects
        one = Dictionary(model.dictionary.geometry[:1], model.dictionary.texture[:1])
        subjects = None if model.subject_vertices is None else model.subject_vertices[:1]
        save_checkpoint(path, replace(model, dictionary=one, subject_vertices=subjects))
        later = path.stat().st_mtime_ns + 10**9  # a file time the cache has not seen, on any file system
        os.utime(path, ns=(later, later))
        assert engine.checkpoint(body).dictionary.subjects == 1
    finally:
        prefs.checkpoint = ""


def test_import_scan_takes_a_scan_with_a_repeated_triangle(ops, installed, scan_path, tmp_path):
    """Blender's mesh check drops a repeated face; the scan's UVs used to be laid out for the file's
    face count, which failed the import after the avatar was made, and left it behind."""
    import shutil

    import bpy

    folder = tmp_path / "0000"
    folder.mkdir()
    for part in scan_path.parent.glob(f"{scan_path.stem}*"):
        shutil.copy2(part, folder / part.name)
    copy = folder / scan_path.name
    lines = copy.read_text().splitlines()
    faces = [line for line in lines if line.startswith("f ")]
    copy.write_text("\n".join(lines + [faces[0]]) + "\n")
    assert ops.import_scan(filepath=str(copy), **FAST_FIT) == {"FINISHED"}
    (scan,) = [o for o in bpy.context.view_layer.objects.active.children if o.editable_humans.role == "SCAN"]
    assert len(scan.data.polygons) == len(faces) and len(scan.data.uv_layers[0].uv) == 3 * len(faces)


def test_import_scan_takes_a_registration_beside_a_ply_scan(ops, installed, scan_path, tmp_path):
    """What `python -m core register --scan scan.ply --out scan_smpl.obj` writes, outside any
    dataset layout: the avatar stands in its shape and pose, root translation included."""
    import json

    import bpy

    from core.scan.io import Scan, save_scan, z_up_to_y_up
    from core.scan.layouts import scan_record
    from core.scan.registration import RegisteredBody, load_body_mesh

    body, _ = sub(installed, "engine").load()
    generated = scan_record(scan_path)
    scan, registered = generated.load()
    params = json.loads(generated.body_params.read_text())["body"]
    translation = [0.12, -0.05, 0.08]
    params["pose"]["root_translation"] = translation
    posed = RegisteredBody("anny", params=params).posed_vertices(body)
    shift = (posed - registered.posed_vertices(body))[0]  # rigid: the whole body moves
    save_scan(Scan(scan.vertices + shift, scan.faces, scan.face_uvs, scan.texture), tmp_path / "scan.ply")
    lines = [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in z_up_to_y_up(posed)]
    lines += [f"f {a} {b} {c}" for a, b, c in body.faces + 1]
    (tmp_path / "scan_smpl.obj").write_text("\n".join(lines) + "\n")
    (tmp_path / "scan_smpl.json").write_text(json.dumps({"body": params}))

    assert ops.import_scan(filepath=str(tmp_path / "scan.ply"), **FAST_FIT) == {"FINISHED"}
    armature = bpy.context.view_layer.objects.active
    assert armature.editable_humans.shape.height == pytest.approx(params["shape"]["height"])
    np.testing.assert_allclose(armature.pose.bones[body.bone_names[0]].location, translation, atol=1e-6)
    registered_mesh = load_body_mesh(tmp_path / "scan_smpl.obj", up="y").vertices
    assert np.abs(parts(installed, armature).posed_body(bpy.context) - registered_mesh).max() < 1e-3
    # As posed, it stands on the floor at the cursor (not lifted by the root translation), inside its scan.
    body_world, scan_world = world_boxes(installed, armature)
    np.testing.assert_allclose(body_world[0, 2], 0.0, atol=1e-4)
    np.testing.assert_allclose(body_world[:, :2].mean(0), 0.0, atol=1e-4)
    np.testing.assert_allclose(scan_world, body_world, atol=0.03)


def world_boxes(installed, armature):
    """(lower, upper) corners of an avatar's posed body and of its scan reference, world space."""
    import bpy

    avatar = parts(installed, armature)
    (scan,) = [o for o in armature.children if o.editable_humans.role == "SCAN"]
    bpy.context.view_layer.update()
    body = installed.blender_data.evaluated_vertices(avatar.body, bpy.context.evaluated_depsgraph_get())
    boxes = []
    for obj, local in ((avatar.body, body), (scan, np.array([v.co[:] for v in scan.data.vertices]))):
        world = local @ np.array(obj.matrix_world)[:3, :3].T + np.array(obj.matrix_world)[:3, 3]
        boxes.append(np.stack([world.min(0), world.max(0)]))
    return boxes


def shifted_obj(source, target, transform) -> None:
    """An OBJ copy with each vertex position replaced by transform(x, y, z)."""
    lines = []
    for line in source.read_text().splitlines():
        if line.startswith("v "):
            line = "v " + " ".join(f"{c:.6f}" for c in transform(*map(float, line.split()[1:4])))
        lines.append(line)
    target.write_text("\n".join(lines) + "\n")


def test_import_scan_of_files_moved_or_turned_keeps_avatar_and_scan_together(ops, installed, scan_path, tmp_path,
                                                                                capfd):
    """A scan and its body mesh 3 m from the origin with the generator's json (which poses the body
    at it): the scan reference stays on the avatar. A scan that lost its texture is shown grey, as
    it was fitted, and its loader's warning is reported. A Z-up scan with a body mesh alone (no
    file records the axis) is read with the Scan up axis given."""
    import shutil

    import bpy

    far = tmp_path / "far"
    far.mkdir()
    shutil.copy2(scan_path.with_suffix(".json"), far)
    shutil.copy2(scan_path.with_suffix(".mtl"), far)  # its png stays behind
    for stem in (scan_path.stem, f"{scan_path.stem}_smpl"):
        shifted_obj(scan_path.with_name(f"{stem}.obj"), far / f"{stem}.obj", lambda x, y, z: (x + 3.0, y + 2.0, z))
    capfd.readouterr()
    assert ops.import_scan(filepath=str(far / scan_path.name), **FAST_FIT) == {"FINISHED"}
    assert re.search(r"Warning: .*texture .*mesh-f00000\.png.* not found", capfd.readouterr().out)
    armature = bpy.context.view_layer.objects.active
    body_world, scan_world = world_boxes(installed, armature)
    np.testing.assert_allclose(body_world[0, 2], 0.0, atol=1e-4)
    np.testing.assert_allclose(scan_world, body_world, atol=0.03)
    (scan,) = [o for o in armature.children if o.editable_humans.role == "SCAN"]
    colours = np.empty(len(scan.data.vertices) * 4, np.float32)
    scan.data.attributes["Col"].data.foreach_get("color_srgb", colours)  # as the file stores colours
    np.testing.assert_allclose(colours.reshape(-1, 4)[:, :3], 0.5, atol=1 / 255)  # bytes

    turned = tmp_path / "turned"
    turned.mkdir()
    for stem in (scan_path.stem, f"{scan_path.stem}_smpl"):  # Y up -> Z up: (x, y, z) -> (x, -z, y)
        shifted_obj(scan_path.with_name(f"{stem}.obj"), turned / f"{stem}.obj", lambda x, y, z: (x, -z, y))
    assert ops.import_scan(filepath=str(turned / scan_path.name), up_axis="Z", **FAST_FIT) == {"FINISHED"}
    _, scan_world = world_boxes(installed, bpy.context.view_layer.objects.active)
    extent = scan_world[1] - scan_world[0]
    assert extent[2] > 1.5 * extent[:2].max()  # standing, not on its side


def test_fit_operators_default_to_the_engine_fit(installed):
    import bpy

    from core.groundtruth import DEFAULT_BUDGET
    from core.workflow.fit import FitOptions

    engine = FitOptions()
    for operator in (bpy.ops.editable_humans.fit, bpy.ops.editable_humans.import_scan):
        properties = operator.get_rna_type().properties
        assert properties["samples_mb"].default * 2**20 == DEFAULT_BUDGET  # training's cache entry
        assert (properties["steps"].default, properties["points_per_step"].default) == (
            engine.steps, engine.points_per_step)
    assert bpy.types.Object.bl_rna.properties["editable_humans"].fixed_type.properties["fit_steps"].default == engine.steps
