"""The long-job runner (worker thread, cancel) and the codebook stored as mesh attributes."""
import importlib
import threading

import numpy as np
import pytest

from core.progress import Progress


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
    job = long_job.Job("Count", counting_steps(5)).start()
    assert job.wait(10) and job.result == 10 and job.error is None and not job.cancelled
    assert job.progress.fraction == 1.0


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


def test_second_long_job_is_refused_while_one_runs(installed, long_job):
    gate = threading.Event()
    long_job.ACTIVE_JOB = long_job.Job("Fit", counting_steps(3, gate)).start()
    try:
        with pytest.raises(installed.operators.base.UserError, match="'Fit' is still running"):
            long_job.claim("Extract")
    finally:
        gate.set()
        long_job.ACTIVE_JOB.wait(10)
        long_job.ACTIVE_JOB = None
    long_job.claim("Extract")  # free again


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

    with pytest.raises(ValueError, match="has 13718 vertices but its body model has 10475"):
        data.write_codebook(reloaded, "geometry", np.zeros((10475, 32), np.float32))
