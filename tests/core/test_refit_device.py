"""Paint views as a step generator (progress per view, bad cameras refused before any work) and
the texture refit on the avatar's own device."""
import copy

import numpy as np
import pytest
import torch

from core.progress import run_steps
from core.train.render import ring_cameras
from core.workflow.refit import RefitOptions, refit_texture_steps, render_paint_views_steps

from .workflow_fixtures import avatar, workflow_model  # noqa: F401  (fixtures)


def test_paint_views_yield_progress_per_view(avatar):
    cameras = ring_cameras(avatar.body_vertices.mean(0), resolution=32)[:2]
    progress = []
    views = run_steps(render_paint_views_steps(avatar, cameras), progress.append)
    assert [(p.step, p.total) for p in progress] == [(0, 3), (1, 3), (2, 3)]
    assert progress[-1].message == "rendering paint view 2/2"
    assert views.images.shape == (2, 32, 32, 3) and views.mask.any(axis=(1, 2)).all()


def test_paint_views_refuse_mixed_resolutions_before_rendering(avatar):
    centre = avatar.body_vertices.mean(0)
    cameras = [ring_cameras(centre, resolution=32)[0], ring_cameras(centre, resolution=48)[1]]
    steps = render_paint_views_steps(avatar, cameras)
    with pytest.raises(ValueError, match=r"same resolution, got \[32, 48\]"):
        next(steps)  # the first step: nothing was rendered yet


def test_paint_views_refuse_a_resolution_below_one_pixel(avatar):
    camera = ring_cameras(avatar.body_vertices.mean(0), resolution=0)[0]
    with pytest.raises(ValueError, match="the resolution must be at least 1 pixel, got 0"):
        next(render_paint_views_steps(avatar, [camera]))


def test_views_that_miss_the_avatar_are_refused(avatar):
    away = ring_cameras(avatar.body_vertices.mean(0) + torch.tensor([0.0, 50.0, 0.0]), resolution=16)[:1]
    views = run_steps(render_paint_views_steps(avatar, away))
    assert not views.mask.any()
    with pytest.raises(ValueError, match="the views see none of the avatar"):
        next(refit_texture_steps(avatar, views, views.images, only_changed=False))


def painted_front(views):
    """Views with a red patch on the middle of the front view, and that patch's index."""
    edited = views.images.copy()
    rows, cols = np.nonzero(views.mask[0])
    r0, c0 = int(np.median(rows)), int(np.median(cols))
    patch = (slice(r0 - 5, r0 + 5), slice(c0 - 5, c0 + 5))
    edited[0][patch] = [1.0, 0.0, 0.0]
    return edited, patch


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
def test_refit_on_cuda(avatar):
    from core.model import NeuralAvatar

    gpu = copy.deepcopy(avatar).to("cuda")  # the session's avatar stays on the CPU
    views = run_steps(render_paint_views_steps(gpu, ring_cameras(avatar.body_vertices.mean(0), resolution=64)))
    edited, patch = painted_front(views)
    texture_before = gpu.texture_codebook.detach().clone()
    texture = run_steps(refit_texture_steps(gpu, views, edited, options=RefitOptions(steps=40, min_steps=40)))
    assert texture.device == gpu.body_vertices.device
    moved = (texture != texture_before).any(1)
    assert 0 < int(moved.sum()) < 0.1 * len(texture)
    refitted = NeuralAvatar(gpu.body_vertices, gpu.faces, gpu.geometry_codebook.detach(), texture,
                            gpu.sdf_decoder, gpu.rgb_decoder)
    painted = torch.from_numpy(views.points[0][patch][views.mask[0][patch]])
    red = torch.tensor([1.0, 0.0, 0.0], device="cuda")
    assert (refitted.rgb(painted) - red).abs().mean() < (gpu.rgb(painted) - red).abs().mean()
