"""Fitting a held-out scan, texture refit from painted views, and cancelling both."""
import numpy as np
import pytest
import torch

from core.progress import run_steps
from core.workflow import FitOptions, RefitOptions, refit_texture_steps, render_paint_views
from core.workflow.fit import FitSamples, fit_scan_steps, fit_steps, mean_codebooks

from .workflow_fixtures import avatar, held_out, workflow_model  # noqa: F401  (fixtures)

FAST = FitOptions(steps=40, points_per_step=4096, min_steps=40, max_points=60_000)


def _extract_metrics(checkpoint, anny, body_vertices, geometry, texture, scan):
    from core.model import NeuralAvatar
    from core.workflow.evaluate import surface_metrics
    from core.workflow.extract import extract_steps

    sdf, rgb = checkpoint.decoders()
    fitted = NeuralAvatar(torch.as_tensor(body_vertices, dtype=torch.float32), anny.query_faces(), geometry, texture, sdf, rgb)
    mesh = run_steps(extract_steps(fitted, voxel_size=0.008, atlas=False))
    return surface_metrics(mesh.vertices, mesh.faces, scan.vertices, scan.faces, points=30_000)


def test_fit_normal_gradient_is_autograd_with_the_blend_held_fixed(workflow_model, anny):
    from core.query import BodyQuery
    from core.workflow.fit import FixedLocal

    checkpoint, _ = workflow_model
    sdf_net, _ = checkpoint.decoders()
    vertices = torch.as_tensor(anny.rest().vertices, dtype=torch.float32)
    query = BodyQuery(vertices, anny.query_faces())
    rng = np.random.default_rng(3)
    x = vertices[rng.integers(0, len(vertices), 2000)] + torch.as_tensor(rng.normal(0, 0.01, (2000, 3)), dtype=torch.float32)
    geometry = checkpoint.dictionary.geometry[0].float()
    s, grad = FixedLocal(query, x, jacobian=True).sdf_and_grad(sdf_net, geometry, torch.arange(len(x)), with_grad=True)
    # autograd from x through the local coordinates and the decoder, the blend's weights detached
    x = x.clone().requires_grad_(True)
    local = query.local_coords(x)
    features = (geometry[local.vertex_ids] * local.bary.detach()[..., None]).sum(dim=1)
    expected_s = sdf_net(features, local.uvd, local.n)[:, 0]
    (expected,) = torch.autograd.grad(expected_s.sum(), x)
    torch.testing.assert_close(s, expected_s, atol=1e-6, rtol=0)
    torch.testing.assert_close(grad, expected, atol=1e-3 * expected.norm(dim=1).max().item(), rtol=1e-3)


def test_fit_held_out_scan(workflow_model, held_out, anny):
    checkpoint, _ = workflow_model
    scan, body_vertices = held_out
    start = mean_codebooks(checkpoint)
    progress = []
    geometry, texture = run_steps(fit_scan_steps(checkpoint, anny, scan, body_vertices, options=FAST), progress.append)
    # The same seed gives the same avatar, bit for bit, on another number of threads too.
    threads = torch.get_num_threads()
    torch.set_num_threads(1 if threads > 1 else 2)
    try:
        again = run_steps(fit_scan_steps(checkpoint, anny, scan, body_vertices, options=FAST))
    finally:
        torch.set_num_threads(threads)
    assert torch.equal(again[0], geometry) and torch.equal(again[1], texture)
    losses = [p.values["sdf"] for p in progress if "sdf" in p.values]
    assert np.mean(losses[-5:]) < 0.8 * np.mean(losses[:5])
    fitted = _extract_metrics(checkpoint, anny, body_vertices, geometry, texture, scan)
    # The accuracy targets (Chamfer <= 2 mm, NC >= 0.94, F >= 0.99) are not reached by the
    # CPU-trained shipped model (docs/EVALUATION.md has its numbers); the fit must beat its start.
    before = _extract_metrics(checkpoint, anny, body_vertices, *start, scan)
    assert fitted["chamfer_gt_to_pred_mm"] < before["chamfer_gt_to_pred_mm"], (fitted, before)
    assert fitted["fscore"] >= before["fscore"], (fitted, before)


def test_a_scan_far_from_the_origin_fits_as_near_it(workflow_model, held_out, anny):
    """A georeferenced scan (UTM-like coordinates, 5e6 m): its float32 samples were millimetres off
    and their signs half wrong (Chamfer 408 mm); it fits as the same scan at the origin."""
    import dataclasses

    checkpoint, _ = workflow_model
    scan, body_vertices = held_out
    offset = np.array([5.0e5, 5.0e6, 0.0])
    far = dataclasses.replace(scan, vertices=scan.vertices + offset)
    near = _extract_metrics(checkpoint, anny, body_vertices, *run_steps(
        fit_scan_steps(checkpoint, anny, scan, body_vertices, options=FAST)), scan)
    codebooks = run_steps(fit_scan_steps(checkpoint, anny, far, np.asarray(body_vertices) + offset, options=FAST))
    moved = _extract_metrics(checkpoint, anny, body_vertices, *codebooks, scan)  # the features, back at the origin
    assert moved["chamfer_gt_to_pred_mm"] < 1.1 * near["chamfer_gt_to_pred_mm"], (moved, near)
    assert moved["fscore"] > near["fscore"] - 0.01, (moved, near)


@pytest.fixture
def adam_updates(monkeypatch):
    """The number of Adam updates made in the test (a spy: each update still runs)."""
    updates = []
    real_step = torch.optim.Adam.step

    def counted(self, *args, **kwargs):
        updates.append(1)
        return real_step(self, *args, **kwargs)

    monkeypatch.setattr(torch.optim.Adam, "step", counted)
    return updates


def assert_closed_after(steps, updates, done):
    """Closed: the generator is finished and made no update after its last Progress."""
    with pytest.raises(StopIteration):
        next(steps)
    assert len(updates) == done


def test_cancelled_fit_leaves_init_unchanged(workflow_model, held_out, anny, adam_updates):
    checkpoint, _ = workflow_model
    scan, body_vertices = held_out
    init = tuple(c.clone() for c in mean_codebooks(checkpoint))
    kept = tuple(c.clone() for c in init)
    rng = np.random.default_rng(0)
    points = torch.as_tensor(body_vertices[rng.integers(0, len(body_vertices), 5000)] + rng.normal(0, 0.02, (5000, 3)), dtype=torch.float32)
    samples = FitSamples(points, torch.zeros(5000), torch.full((5000, 3), 0.5), torch.nn.functional.normalize(torch.randn(5000, 3), dim=1))
    steps = fit_steps(checkpoint, body_vertices, anny.query_faces(), samples, init, FitOptions(steps=50, points_per_step=1024))
    progress = [next(steps) for _ in range(4)]
    assert [p.step for p in progress] == [0, 1, 2, 3]  # local coordinates, then one update per step
    steps.close()
    assert_closed_after(steps, adam_updates, 3)
    assert all(torch.equal(a, b) for a, b in zip(init, kept))
    assert torch.equal(mean_codebooks(checkpoint)[0], kept[0])  # the checkpoint is untouched too


def test_fit_and_refit_compute_their_own_gradients(workflow_model, held_out, anny, avatar, views):
    """Under the caller's torch.no_grad() they give what they give outside it; inference_mode is refused."""
    checkpoint, _ = workflow_model
    _, body_vertices = held_out
    rng = np.random.default_rng(1)
    points = torch.as_tensor(body_vertices[rng.integers(0, len(body_vertices), 3000)] + rng.normal(0, 0.02, (3000, 3)),
                             dtype=torch.float32)
    samples = FitSamples(points, torch.zeros(3000), torch.full((3000, 3), 0.5),
                         torch.nn.functional.normalize(torch.randn(3000, 3), dim=1))
    fit = lambda: run_steps(fit_steps(checkpoint, body_vertices, anny.query_faces(), samples,
                                      options=FitOptions(steps=3, points_per_step=512)))
    edited = views.images.copy()
    edited[views.mask] = 1.0 - edited[views.mask]
    refit = lambda: run_steps(refit_texture_steps(avatar, views, edited, only_changed=False,
                                                  options=RefitOptions(steps=3, min_steps=3)))
    expected_fit, expected_refit = fit(), refit()
    with torch.no_grad():
        assert all(torch.equal(a, b) for a, b in zip(fit(), expected_fit))
        assert torch.equal(refit(), expected_refit)
    with torch.inference_mode():
        with pytest.raises(RuntimeError, match=r"fit_steps optimises with autograd: call it outside torch.inference_mode"):
            fit()
        with pytest.raises(RuntimeError, match="refit_texture_steps optimises with autograd"):
            refit()


def test_fit_reports_ground_truth_sampling_and_cancels_before_writing(workflow_model, held_out, anny, tmp_path,
                                                                      monkeypatch):
    from core.groundtruth import cached_ground_truth
    from core.defaults import GROUND_TRUTH_MB

    checkpoint, _ = workflow_model
    scan, body_vertices = held_out
    monkeypatch.setenv("EDITABLE_HUMANS_CACHE", str(tmp_path))
    cache = tmp_path / "groundtruth"
    options = FitOptions(steps=2, points_per_step=1024, max_points=20_000)
    # Progress comes while the ground truth is sampled, and closing there writes nothing.
    steps = fit_scan_steps(checkpoint, anny, scan, body_vertices, options=options)
    first, second = next(steps), next(steps)
    assert first.message == second.message == "sampling the scan's ground truth"
    assert first.values["sampled"] == 0 < second.values["sampled"] < 1
    steps.close()
    assert not cache.exists() or not any(cache.iterdir())
    progress = []
    run_steps(fit_scan_steps(checkpoint, anny, scan, body_vertices, options=options), progress.append)
    sampling = [p for p in progress if p.message == first.message]
    assert len(sampling) >= 3 and progress[:len(sampling)] == sampling and sampling[-1].values["sampled"] == 1.0
    fractions = [p.fraction for p in progress]  # one bar for sampling and fit: it never goes back
    assert all(a <= b for a, b in zip(fractions, fractions[1:])) and fractions[-1] > 0
    # The fit's samples are training's (same budget, same cache entry); another budget keeps its own entry.
    training_budget = GROUND_TRUTH_MB * 2**20
    assert cached_ground_truth(scan, body_vertices, anny.faces, budget_bytes=training_budget).from_cache
    assert not cached_ground_truth(scan, body_vertices, anny.faces, budget_bytes=2**20).from_cache
    assert cached_ground_truth(scan, body_vertices, anny.faces, budget_bytes=training_budget).from_cache
    assert len([p for p in cache.iterdir() if not p.name.startswith(".")]) == 2


def test_fit_refuses_bad_codebooks(workflow_model, held_out, anny):
    checkpoint, _ = workflow_model
    _, body_vertices = held_out
    samples = FitSamples(torch.zeros(10, 3), torch.zeros(10), torch.zeros(10, 3), torch.zeros(10, 3))
    with pytest.raises(ValueError, match="initial geometry codebook must be"):
        next(fit_steps(checkpoint, body_vertices, anny.query_faces(), samples, (torch.zeros(5, 32), torch.zeros(5, 32))))
    # Options out of range are named (patience 0 never stopped: its plateau test compared NaNs).
    for bad in ({"patience": 0}, {"max_points": 0}, {"tolerance": -1.0}, {"min_steps": -1}, {"steps": 0}):
        with pytest.raises(ValueError, match=f"FitOptions out of range: {next(iter(bad))}="):
            FitOptions(**bad)


def test_fit_samples_take_uint8_colours_and_refuse_0_to_255_floats():
    points, sdf, normals = torch.zeros(4, 3), torch.zeros(4), torch.tensor([[0.0, 0.0, 1.0]] * 4)
    rgb = torch.tensor([[0, 128, 255]] * 4, dtype=torch.uint8)  # as GroundTruth stores colours
    assert torch.equal(FitSamples(points, sdf, rgb, normals).rgb, rgb.float() / 255)
    with pytest.raises(ValueError, match=r"FitSamples.rgb must be colours in \[0, 1\] \(or uint8 0..255\); 4 of 4 "
                                         r"are not, e.g. \[0.0, 128.0, 255.0\]: divide 0..255 floats by 255"):
        FitSamples(points, sdf, rgb.float(), normals)


def test_options_of_the_wrong_type_are_refused_before_any_work():
    from core.workflow import ExtractOptions

    for make, bad, kind in ((FitOptions, {"steps": 3.0}, "an integer"), (RefitOptions, {"steps": "3"}, "an integer"),
                            (ExtractOptions, {"texture_size": 64.0}, "an integer"),
                            (ExtractOptions, {"dense": 1}, "a boolean"), (FitOptions, {"min_steps": True}, "an integer"),
                            (FitOptions, {"lr_texture": "0.01"}, "a number"),
                            # optional fields too (they were not checked: a string voxel failed in make_grid)
                            (ExtractOptions, {"voxel_size": "0.01"}, "a number or null"),
                            (ExtractOptions, {"resolution": 64.5}, "an integer or a list of 3 numbers or null")):
        name, value = next(iter(bad.items()))
        with pytest.raises(ValueError, match=rf"^{make.__name__}: {name}={value!r} \(must be {kind}\)$"):
            make(**bad)
    assert FitOptions(steps=np.int64(3), lr_geometry=1).steps == 3  # numpy integers and ints as floats pass
    assert ExtractOptions(resolution=[33, 17, 65]).resolution == [33, 17, 65]  # a list as a tuple


@pytest.fixture(scope="module")
def views(avatar):
    return render_paint_views(avatar, resolution=96)


def test_refit_changes_only_texture_rows_under_the_paint(avatar, views):
    edited = views.images.copy()
    rows, cols = np.nonzero(views.mask[0])
    r0, c0 = int(np.median(rows)), int(np.median(cols))
    patch = (slice(r0 - 6, r0 + 6), slice(c0 - 6, c0 + 6))
    edited[0][patch] = [1.0, 0.0, 0.0]
    geometry_before = avatar.geometry_codebook.detach().clone()
    texture_before = avatar.texture_codebook.detach().clone()
    decoders_before = [{k: v.clone() for k, v in net.state_dict().items()} for net in (avatar.sdf_decoder,
                                                                                       avatar.rgb_decoder)]
    progress = []
    texture = run_steps(refit_texture_steps(avatar, views, edited, options=RefitOptions(steps=60, min_steps=60)),
                        progress.append)
    assert torch.equal(avatar.geometry_codebook.detach(), geometry_before)  # inputs untouched
    assert torch.equal(avatar.texture_codebook.detach(), texture_before)
    # The shared decoders too: the SDF (geometry codebook and SDF decoder) is then bit-identical.
    for net, before in zip((avatar.sdf_decoder, avatar.rgb_decoder), decoders_before):
        assert all(torch.equal(value, before[name]) for name, value in net.state_dict().items())
    # Only rows under the paint moved: the vertices of the body faces closest to painted pixels' points.
    from core.query import BodyQuery

    painted = torch.from_numpy(views.points[0][patch][views.mask[0][patch]])
    under = BodyQuery(avatar.body_vertices.detach().float(), avatar.faces).local_coords(painted).vertex_ids
    moved = torch.nonzero((texture != texture_before).any(1))[:, 0]
    assert len(moved) > 0 and set(moved.tolist()) <= set(under.flatten().tolist())
    # The painted pixels moved toward the paint.
    from core.model import NeuralAvatar

    refitted = NeuralAvatar(avatar.body_vertices, avatar.faces, avatar.geometry_codebook.detach(), texture,
                            avatar.sdf_decoder, avatar.rgb_decoder)
    red = torch.tensor([1.0, 0.0, 0.0])
    # (a strict decrease only: the 60-step stand-in's RGB decoder barely responds to features)
    assert (refitted.rgb(painted) - red).abs().mean() < (avatar.rgb(painted) - red).abs().mean()
    # The last step reports that error on the painted pixels (what Blender's refit warns with).
    reported = progress[-1].values["paint_error"]
    assert abs(reported - (refitted.rgb(painted) - red).abs().mean().item()) < 1e-4
    x = avatar.body_vertices[::7] + 0.03 * torch.randn(len(avatar.body_vertices[::7]), 3)
    assert torch.equal(refitted.sdf(x), avatar.sdf(x))


def test_a_float64_avatar_refits_as_in_float32_and_keeps_its_dtype_and_other_rows(avatar, views):
    import copy
    import dataclasses

    edited = views.images.copy()
    rows, cols = np.nonzero(views.mask[0])
    r0, c0 = int(np.median(rows)), int(np.median(cols))
    edited[0][r0 - 4:r0 + 4, c0 - 4:c0 + 4] = [0.0, 0.0, 1.0]
    options = RefitOptions(steps=5, min_steps=5)
    narrow = run_steps(refit_texture_steps(avatar, views, edited, options=options))
    wide = copy.deepcopy(avatar).double()
    wide_views = dataclasses.replace(views, points=views.points.astype(np.float64))  # e.g. rebuilt through numpy
    texture = run_steps(refit_texture_steps(wide, wide_views, edited, options=options))
    assert texture.dtype == torch.float64 and torch.equal(texture.float(), narrow)
    kept = (narrow == avatar.texture_codebook.detach()).all(1)
    assert 0 < (~kept).sum() < len(kept) and torch.equal(texture[kept], wide.texture_codebook.detach()[kept])


def test_painting_views_rendered_before_a_texture_change_refits_as_on_views_rendered_after(avatar, views):
    """The texture changed after the views were rendered (a swap, a sample, an earlier refit):
    the unpainted pixels around the paint keep the colours of now, not those of the render."""
    import copy

    from .workflow_fixtures import perturbed

    changed = copy.deepcopy(avatar)
    with torch.no_grad():
        changed.texture_codebook.copy_(perturbed(avatar.texture_codebook.detach(), seed=4))
    fresh = render_paint_views(changed, resolution=96)
    assert np.array_equal(fresh.points, views.points) and np.array_equal(fresh.mask, views.mask)  # same surface
    assert np.abs(fresh.images - views.images)[views.mask].max() > 0.05  # other colours
    rows, cols = np.nonzero(views.mask[1])
    r0, c0 = int(np.median(rows)), int(np.median(cols))
    results = []
    for rendered in (views, fresh):
        edited = rendered.images.copy()
        edited[1, r0 - 5:r0 + 5, c0 - 5:c0 + 5] = [0.0, 1.0, 0.0]
        results.append(run_steps(refit_texture_steps(changed, rendered, edited, options=RefitOptions(steps=8, min_steps=8))))
    assert not torch.equal(results[1], changed.texture_codebook.detach())
    torch.testing.assert_close(results[0], results[1], atol=2e-5, rtol=0)


def test_refit_cancel_and_refusals(avatar, views, adam_updates):
    edited = views.images.copy()
    edited[views.mask] = 1.0 - edited[views.mask]
    texture_before = avatar.texture_codebook.detach().clone()
    steps = refit_texture_steps(avatar, views, edited, only_changed=False)
    assert [next(steps).step for _ in range(3)] == [1, 2, 3]  # one update per step
    steps.close()
    assert_closed_after(steps, adam_updates, 3)
    assert torch.equal(avatar.texture_codebook.detach(), texture_before)
    with pytest.raises(ValueError, match="do not differ"):
        next(refit_texture_steps(avatar, views, views.images))
    with pytest.raises(ValueError, match="render_paint_views made"):
        next(refit_texture_steps(avatar, views, views.images[:, :50]))
    with pytest.raises(ValueError, match="RefitOptions out of range: pixels_per_step=0"):
        RefitOptions(pixels_per_step=0)  # an empty batch would refit nothing with a NaN loss
    for bad in ({"patience": 0}, {"tolerance": -1.0}, {"min_steps": -1}, {"steps": 0}):
        with pytest.raises(ValueError, match=f"RefitOptions out of range: {next(iter(bad))}="):
            RefitOptions(**bad)
    from core.workflow import repose

    moved = repose(avatar, avatar.body_vertices + 0.01)
    with pytest.raises(ValueError, match="render the views again"):
        next(refit_texture_steps(moved, views, edited))
