"""The long-job runner (worker thread, cancel) and the codebook stored as mesh attributes."""
import importlib
import threading

import numpy as np
import pytest

from core.progress import Progress

from .mesh_edits import delete_first_vertex


def counting_steps(total, gate=None, touched=None):
    """A step generator like the engine's: yields progress, returns a result, keeps state local."""
    state = []
    try:
        for step in range(total):
            if gate is not None:
                gate.wait()
            state.append(step)
            yield Progress(step + 1, total, "counting")
        return sum(state)
    finally:
        if touched is not None:
            touched.append(len(state))


@pytest.fixture
def long_job(installed):
    return importlib.import_module(installed.__name__ + ".operators.long_job")


def test_job_runs_in_a_thread_and_returns_the_result(long_job):
    ran_in = []

    def steps():
        ran_in.append(threading.current_thread())
        return (yield from counting_steps(5))

    job = long_job.Job("Count", steps()).start()
    assert job.wait(10) and job.result == 10 and job.error is None and not job.cancelled
    assert job.progress.fraction == 1.0
    assert ran_in[0] is not threading.main_thread() and ran_in[0].name == "editable_humans:Count"


def test_job_cancel_stops_between_steps(long_job):
    gate, touched = threading.Event(), []
    job = long_job.Job("Count", counting_steps(1000, gate, touched)).start()
    job.cancel()
    gate.set()
    assert job.wait(10)
    assert job.cancelled and job.result is None and touched and touched[0] < 1000


def test_job_error_is_kept_for_the_main_thread(long_job):
    def failing():
        yield Progress(1, 2, "about to fail")
        raise ValueError("scan is empty")

    job = long_job.Job("Fail", failing()).start()
    assert job.wait(10) and isinstance(job.error, ValueError)


def test_no_operator_but_cancel_runs_beside_a_long_job(scene, installed, long_job, synth_dir, monkeypatch):
    """Short operators too (sample, swap...): a fit applied when it ends would overwrite them."""
    import bpy

    operators = [getattr(bpy.ops.editable_humans, name) for name in (
        "add_body", "new_avatar", "sample", "swap", "extract", "export_surface", "import_scan", "fit",
        "render_views", "refit_texture")]
    gate = threading.Event()
    long_job.ACTIVE_JOB = long_job.Job("Fit", counting_steps(3, gate)).start()
    try:
        assert not any(operator.poll() for operator in operators)
        assert bpy.ops.editable_humans.cancel_job.poll()
        with pytest.raises(RuntimeError, match="'Fit' is still running: wait for it or cancel it"):
            bpy.ops.editable_humans.add_body()
        # Blender runs an operator confirmed in a file browser without polling it again: its
        # execute refuses too, for the long jobs' interactive start and the short operators.
        base = installed.operators.base.HardenedOperator
        monkeypatch.setattr(base, "poll", classmethod(lambda cls, context: True))
        monkeypatch.setattr(long_job.LongJobOperator, "run", lambda self, context: self.start_modal(context))
        running = long_job.ACTIVE_JOB
        scan = synth_dir / "0000" / "mesh-f00000.obj"  # one it would fit
        for call in (lambda: bpy.ops.editable_humans.import_scan(filepath=str(scan)), bpy.ops.editable_humans.add_body):
            with pytest.raises(RuntimeError, match="'Fit' is still running: wait for it or cancel it"):
                call()
        assert long_job.ACTIVE_JOB is running and not bpy.data.objects
    finally:
        gate.set()
        long_job.ACTIVE_JOB.wait(10)
    assert all(operator.poll() for operator in operators)  # free again once it is done
    assert not bpy.ops.editable_humans.cancel_job.poll()
    long_job.ACTIVE_JOB = None


def test_a_cancelled_job_whose_step_outlasts_the_stop_wait_keeps_operators_out(scene, long_job, monkeypatch):
    """A disable (or a file opened) cancels the job and waits STOP_WAIT for its step; a step that
    takes longer (a UV atlas) runs on with no ACTIVE_JOB pointing at it, and until it ends no
    operator may start beside it, and the message says it is ending, not to press Esc."""
    import bpy

    gate = threading.Event()
    long_job.ACTIVE_JOB = job = long_job.Job("Extract Surface", counting_steps(3, gate)).start()
    monkeypatch.setattr(long_job, "STOP_WAIT", 0.05)
    try:
        long_job.stop_active_job()
        assert long_job.ACTIVE_JOB is None and not job.done
        assert not bpy.ops.editable_humans.add_body.poll() and not bpy.ops.editable_humans.cancel_job.poll()
        with pytest.raises(RuntimeError, match="'Extract Surface' was cancelled and is ending its current step, "
                                               "which changes nothing: try again in a moment"):
            bpy.ops.editable_humans.add_body()
    finally:
        gate.set()
    assert job.wait(10) and job.cancelled and job.result is None
    assert long_job.busy_message() is None and bpy.ops.editable_humans.add_body() == {"FINISHED"}


def test_codebook_round_trip_save_reload_and_duplicate(scene, installed, tmp_path):
    import bpy

    bpy.ops.editable_humans.add_body()
    body = bpy.context.view_layer.objects.active.children[0]
    rng = np.random.default_rng(0)
    geometry = rng.normal(0, 0.1, (13718, 32)).astype(np.float32)
    texture = rng.normal(0, 0.1, (13718, 32)).astype(np.float32)
    data = installed.blender_data
    assert data.read_codebook(body, "geometry") is None
    data.write_codebook(body, "geometry", geometry)
    data.write_codebook(body, "texture", texture)
    np.testing.assert_array_equal(data.read_codebook(body, "geometry"), geometry)
    np.testing.assert_array_equal(data.read_codebook(body, "texture"), texture)

    copy = body.copy()
    copy.data = body.data.copy()
    np.testing.assert_array_equal(data.read_codebook(copy, "texture"), texture)

    path = tmp_path / "avatar.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    bpy.ops.wm.open_mainfile(filepath=str(path))
    reloaded = bpy.data.objects["Human Body"]
    np.testing.assert_array_equal(data.read_codebook(reloaded, "geometry"), geometry)

    # A codebook for another body (SMPL-X's 10475 vertices), then the right one on an edited mesh.
    with pytest.raises(ValueError, match="geometry codebook has 10475 rows but 'Human Body' has 13718 vertices"):
        data.write_codebook(reloaded, "geometry", np.zeros((10475, 32), np.float32))
    delete_first_vertex(reloaded.data)
    with pytest.raises(ValueError, match="has 13718 rows but 'Human Body' has 13717 vertices: undo any edit"):
        data.write_codebook(reloaded, "texture", texture)


@pytest.mark.parametrize("width, height, fit", [(1080, 1920, "VERTICAL"), (1080, 1920, "HORIZONTAL"),
                                                (1080, 1920, "AUTO"), (1920, 1080, "AUTO"), (1920, 1080, "VERTICAL")])
def test_camera_in_space_projects_like_blender(scene, installed, width, height, fit):
    import bpy
    import torch
    from bpy_extras.object_utils import world_to_camera_view
    from mathutils import Vector

    from core.train.render import Camera

    scene.render.resolution_x, scene.render.resolution_y = width, height
    data = bpy.data.cameras.new("Camera")
    data.lens, data.sensor_width, data.sensor_height, data.sensor_fit = 50.0, 36.0, 20.0, fit
    camera = bpy.data.objects.new("Camera", data)
    space = bpy.data.objects.new("Space", None)  # stands for the armature
    for obj in (camera, space):
        scene.collection.objects.link(obj)
    camera.location, camera.rotation_euler = (0.3, -3.0, 1.2), (1.4, 0.05, 0.2)
    space.location, space.rotation_euler = (0.5, 0.2, -0.1), (0.1, 0.2, 0.7)
    bpy.context.view_layer.update()
    resolution = 512
    blender_data = importlib.import_module(installed.__name__ + ".blender_data")
    points = np.array([[0.2, 0.1, 0.9], [-0.3, 0.0, 1.5], [0.1, -0.2, 0.4]])  # in the space's frame
    centre, side = (resolution - 1) / 2, max(width, height)
    # As placed; with the space (armature) scaled evenly and the camera unevenly, which Blender
    # renders through unscaled.
    for camera_scale, space_scale in (((1.0, 1.0, 1.0), (1.0, 1.0, 1.0)), ((2.0, 1.0, 0.5), (1.3, 1.3, 1.3))):
        camera.scale, space.scale = camera_scale, space_scale
        bpy.context.view_layer.update()
        origin, rotation, focal = blender_data.camera_in_space(camera, space, scene.render, resolution)
        engine = Camera(torch.tensor(origin, dtype=torch.float64), torch.tensor(rotation, dtype=torch.float64), focal,
                        resolution)
        for point, (row, col) in zip(points, engine.project(torch.tensor(points)).numpy()):
            x, y, depth = world_to_camera_view(scene, camera, space.matrix_world @ Vector(point))
            assert depth > 0
            # The square image spans the frame's longer side, centred; Blender's y counts up from the bottom.
            assert col == pytest.approx(centre + (x - 0.5) * width / side * resolution, abs=1e-3)
            assert row == pytest.approx(centre - (y - 0.5) * height / side * resolution, abs=1e-3)
    space.scale = (1.0, 1.0, 1.5)  # the camera seen from an unevenly scaled avatar is no pinhole camera
    bpy.context.view_layer.update()
    with pytest.raises(ValueError, match=r"'Space' is scaled unevenly \(scale \(1.0, 1.0, 1.5\)\)"):
        blender_data.camera_in_space(camera, space, scene.render, resolution)
    space.scale = (1.0, 1.0, 1.0)
    bpy.context.view_layer.update()
    data.shift_x = 0.1  # an off-centre frame the engine's camera cannot look through: refused
    with pytest.raises(ValueError, match="lens shift"):
        blender_data.camera_in_space(camera, space, scene.render, resolution)
    # Any object can be the scene camera (Ctrl+Numpad0): one that is not a camera is named.
    with pytest.raises(ValueError, match=r"the scene camera 'Space' is not a camera \(its type is Empty\)"):
        blender_data.camera_in_space(space, space, scene.render, resolution)


def test_refit_this_view_refits_from_that_view_only(scene, checkpoint, installed):
    import bpy

    ops, data, paint = bpy.ops.editable_humans, installed.blender_data, installed.operators.paint
    assert ops.new_avatar(source="DICTIONARY", subject=0) == {"FINISHED"}
    armature = bpy.context.view_layer.objects.active
    assert ops.render_views(resolution=64) == {"FINISHED"}
    body = importlib.import_module(installed.__name__ + ".avatars").avatar_of(armature).body
    front, _, back, _ = paint.view_images(body)
    for view in (front, back):  # a red block on the middle of the front and of the back
        pixels = data.image_to_array(view)
        block = np.zeros(pixels.shape[:2], bool)
        block[20:40, 24:40] = True
        pixels[block & (data.image_to_array(view[paint.POINTS])[..., 3] > 0.5), :3] = (1.0, 0.0, 0.0)
        view.pixels.foreach_set(np.ascontiguousarray(pixels[::-1]).ravel())
    before = data.read_codebook(body, "texture")
    moved = {}
    for view in (front, back):
        data.write_codebook(body, "texture", before)
        assert ops.refit_texture(image=view.name, steps=5) == {"FINISHED"}
        moved[view.name] = set(np.flatnonzero((data.read_codebook(body, "texture") != before).any(1)))
    assert moved[front.name] and moved[back.name] and not moved[front.name] & moved[back.name]
