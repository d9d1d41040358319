"""PCA codebook sampling and the adversarial losses (paper Sec. 3.2-3.3), and the 2D stage of a
distributed run."""
import time
from datetime import timedelta

import numpy as np
import pytest
import torch

from core.train.adversarial import (
    PatchDiscriminator, PathLengthRegularizer, discriminator_loss, generator_loss, r1_penalty,
)
from core.train.pca import fit_pca, sample_differentiable


def test_pca_sampling_reaches_every_dictionary_entry():
    torch.manual_seed(0)
    dictionary = (0.1 * torch.randn(6, 50, 4, dtype=torch.float64)).requires_grad_(True)
    samples = sample_differentiable(dictionary, dims=4, count=3, generator=torch.Generator().manual_seed(1))
    (samples.square().sum()).backward()
    per_entry = dictionary.grad.flatten(1).abs().sum(1)
    assert (per_entry > 0).all(), per_entry


def test_pca_samples_lie_in_the_fitted_gaussian():
    torch.manual_seed(0)
    # A dictionary with a known 2-d structure: samples must stay in its span around the mean.
    basis = torch.linalg.qr(torch.randn(40, 2, dtype=torch.float64))[0].T  # (2, 40) orthonormal
    coefficients = torch.randn(200, 2, dtype=torch.float64) * torch.tensor([3.0, 0.5], dtype=torch.float64)
    dictionary = (1.0 + coefficients @ basis).reshape(200, 10, 4)
    stats = fit_pca(dictionary, dims=2)
    torch.testing.assert_close(stats.std, torch.tensor([3.0, 0.5], dtype=torch.float64), rtol=0.15, atol=0)
    samples = stats.sample(5000, generator=torch.Generator().manual_seed(0)).reshape(5000, -1)
    centred = samples - stats.mean.reshape(-1)
    residual = centred - (centred @ basis.T) @ basis
    assert residual.abs().max() < 1e-9
    torch.testing.assert_close((centred @ basis.T).std(0).abs(), torch.tensor([3.0, 0.5], dtype=torch.float64), rtol=0.15, atol=0)
    differentiable = sample_differentiable(dictionary, dims=2, count=4000, generator=torch.Generator().manual_seed(0))
    spread = (differentiable.reshape(4000, -1) - stats.mean.reshape(-1)) @ basis.T
    torch.testing.assert_close(spread.std(0).abs(), torch.tensor([3.0, 0.5], dtype=torch.float64), rtol=0.15, atol=0)


def path_penalty(regularizer, images, coefficients, generator):
    """One process's path-length penalty, as the trainer forms it (there the mean is every rank's)."""
    lengths = regularizer.lengths(images, coefficients, generator)
    return regularizer.penalty(lengths, regularizer.update(lengths.mean().item()))


def test_discriminator_losses_r1_and_path_length_behave():
    torch.manual_seed(0)
    discriminator = PatchDiscriminator(size=16, width=8, max_width=16)
    real = torch.rand(4, 3, 16, 16)
    fake = torch.rand(4, 3, 16, 16)
    real_scores, fake_scores = discriminator(real), discriminator(fake)
    d_loss = discriminator_loss(real_scores, fake_scores)
    g_loss = generator_loss(fake_scores)
    assert torch.isfinite(d_loss) and torch.isfinite(g_loss) and d_loss > 0 and g_loss > 0
    # D that scores real higher than fake has a lower D loss and makes the generator's loss higher.
    assert discriminator_loss(torch.full((4,), 5.0), torch.full((4,), -5.0)) < discriminator_loss(torch.zeros(4), torch.zeros(4))
    assert generator_loss(torch.full((4,), -5.0)) > generator_loss(torch.full((4,), 5.0))

    penalty = r1_penalty(discriminator, real)
    assert torch.isfinite(penalty) and penalty > 0
    penalty.backward()  # it trains D: gradients reach its weights
    assert discriminator.stem.weight.grad.abs().sum() > 0
    # Scaling D's output scales its input gradient, so R1 grows quadratically.
    with torch.no_grad():
        discriminator.head[-1].weight.mul_(2.0)
        discriminator.head[-1].bias.mul_(2.0)
    torch.testing.assert_close(r1_penalty(discriminator, real), 4 * penalty.detach(), rtol=1e-4, atol=0)

    regularizer = PathLengthRegularizer(decay=1.0)  # decay 1: the target is this batch's mean length
    coefficients = torch.randn(4, 3, requires_grad=True)
    images = torch.einsum("bc,chw->bhw", coefficients, torch.randn(3, 8, 8)).unsqueeze(1)
    term = path_penalty(regularizer, images, coefficients, torch.Generator().manual_seed(1))
    assert torch.isfinite(term) and term >= 0 and regularizer.mean_length > 0
    # The noise comes from the given generator alone (a resumed run draws the same), not torch's global RNG.
    again = PathLengthRegularizer(decay=1.0)
    torch.manual_seed(123)
    torch.testing.assert_close(path_penalty(again, images, coefficients, torch.Generator().manual_seed(1)), term)
    # With the running mean at 0 (decay 0) the penalty is E|J^T y|^2: it grows with the generator's
    # gain, so minimising it pulls path lengths towards the target.
    gain = torch.tensor(1.0, requires_grad=True)
    pattern = torch.randn(3, 8, 8)
    penalties = []
    for scale in (1.0, 2.0):
        torch.manual_seed(5)
        at_zero = PathLengthRegularizer(decay=0.0)
        coefficients = torch.randn(4, 3, requires_grad=True)
        penalties.append(path_penalty(at_zero, gain * scale * torch.einsum("bc,chw->bhw", coefficients, pattern)[:, None],
                                      coefficients, torch.Generator().manual_seed(6)))
    torch.testing.assert_close(penalties[1], 4 * penalties[0], rtol=1e-4, atol=0)
    (gradient,) = torch.autograd.grad(penalties[0], gain)
    assert gradient > 0


def _toy_scans(body) -> list:
    """Three scans of the rest body with made-up samples: subjects 0, 1, 1, the last without real
    views (the same on every rank: everything is drawn from fixed seeds)."""
    from core.train.trainer import TrainingScan

    generator = torch.Generator().manual_seed(7)
    vertices = torch.as_tensor(body.rest().vertices, dtype=torch.float32)
    scans = []
    for number, (subject, with_views) in enumerate(((0, True), (1, True), (1, False))):
        picked = torch.randint(len(vertices), (512,), generator=generator)
        normal = torch.randn(512, 3, generator=generator)
        scans.append(TrainingScan(
            name=f"toy/{number}", subject=subject, body_vertices=vertices,
            points=vertices[picked] + 0.01 * torch.randn(512, 3, generator=generator),
            sdf=0.01 * torch.randn(512, generator=generator), rgb=torch.rand(512, 3, generator=generator),
            normal=normal / normal.norm(dim=1, keepdim=True),
            real_views=torch.rand(4, 6, 64, 64, generator=generator) if with_views else None))
    return scans


def _train_two_ranks(rank: int, init_file: str, out_dir: str) -> None:
    """One rank of test_adversarial_stage_runs_on_two_ranks: a run with batch size 1 (one rank's
    share is always empty), then one with batch size 2 (shares with and without real views)."""
    import torch.distributed as dist

    from core.body import load_body
    from core.progress import run_steps
    from core.train.config import load_config
    from core.train.trainer import Distributed, Trainer

    torch.set_num_threads(1)
    # A rank left waiting in a collective fails after a minute instead of hanging the test.
    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=2,
                            timeout=timedelta(seconds=60))
    try:
        body, results = load_body("anny"), {}
        for batch_size, steps in ((1, 3), (2, 4)):
            config = load_config(points_per_scan=256, batch_size=batch_size, adversarial_from_epoch=0,
                                 adversarial_every=1, regularize_every=2, patch_size=8, patches_per_step=2,
                                 pca_geometry=1, pca_texture=1, checkpoint_every=10_000)
            trainer = Trainer(_toy_scans(body), body, config, f"{out_dir}/batch{batch_size}",
                              distributed=Distributed(rank, 2))
            initial = [p.detach().clone() for p in trainer.colour_discriminator.parameters()]
            chosen = [trainer.adversarial_scans(trainer.global_batch(step)) for step in range(steps)]
            run_steps(trainer.run(steps))  # ends by checking that both ranks hold the same weights
            results[batch_size] = {
                "chosen": chosen, "history": trainer.history, "path_mean": trainer.path_length.mean_length,
                "discriminator": [p.detach().clone() for p in trainer.colour_discriminator.parameters()],
                "initial": initial}
        torch.save(results, f"{out_dir}/rank{rank}.pt")
    finally:
        dist.destroy_process_group()


def test_discriminator_gradients_stay_finite_on_a_batch_of_one_patch():
    # A one-patch batch has zero minibatch spread, where R1's double backward through a bare
    # sqrt gives NaN weight gradients.
    torch.manual_seed(0)
    discriminator = PatchDiscriminator(size=16, width=8, max_width=16)
    real = torch.rand(1, 3, 16, 16)
    (discriminator_loss(discriminator(real), discriminator(torch.rand(1, 3, 16, 16)))
     + r1_penalty(discriminator, real)).backward()
    grads = [p.grad for p in discriminator.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)
    assert any(g.abs().sum() > 0 for g in grads)


def test_adversarial_stage_runs_on_two_ranks(tmp_path):
    # gloo on the CPU, as torchrun would run it. Every rank must join the adversarial step's
    # collectives, including a rank whose share is empty or has no scan with real views.
    import torch.multiprocessing as mp

    processes = mp.spawn(_train_two_ranks, args=(str(tmp_path / "init"), str(tmp_path)), nprocs=2, join=False)
    deadline = time.monotonic() + 600
    while not processes.join(timeout=5):
        if time.monotonic() > deadline:
            for process in processes.processes:
                process.kill()
            pytest.fail("the two ranks did not finish in 10 minutes")
    ranks = [torch.load(tmp_path / f"rank{rank}.pt", weights_only=False) for rank in range(2)]
    for batch_size, steps in ((1, 3), (2, 4)):
        first, second = ranks[0][batch_size], ranks[1][batch_size]
        # What each step exercised: with batch size 1 rank 1 never has a scan; with batch size 2
        # some step gives one rank the scan without views and the other a scan with them.
        if batch_size == 1:
            assert all(chosen[1] is None for chosen in first["chosen"])
        else:
            assert any(chosen.count(None) == 1 for chosen in first["chosen"]), first["chosen"]
        assert first["chosen"] == second["chosen"]
        assert [r["step"] for r in first["history"]] == list(range(1, steps + 1))
        for chosen, mine, theirs in zip(first["chosen"], first["history"], second["history"]):
            # The adversarial terms are logged on every rank when some rank had a scan with views.
            assert mine.keys() == theirs.keys()
            assert ({"d_loss", "g_loss", "path"} <= mine.keys()) == (chosen != [None, None])
            assert {k: v for k, v in mine.items() if k != "seconds"} == {k: v for k, v in theirs.items() if k != "seconds"}
        for a, b in zip(first["discriminator"], second["discriminator"]):
            assert torch.equal(a, b)
        assert first["path_mean"] == second["path_mean"] > 0  # one running mean (rank 0's is saved)
        assert not all(torch.equal(a, b) for a, b in zip(first["discriminator"], first["initial"]))


def test_ring_cameras_of_a_y_up_body_see_what_the_z_up_ring_sees():
    """SMPL-X's frame is Y up (facing +Z): its ring is the Z-up ring in that frame, so each view
    shows the same side of the body at the same pixels."""
    from core.scan.io import z_up_to_y_up
    from core.train.render import ring_cameras

    centre = torch.tensor([0.1, -0.2, 0.9])
    points = centre + 0.4 * torch.randn(50, 3, generator=torch.Generator().manual_seed(0))
    z_up = ring_cameras(centre, resolution=64)
    y_up = ring_cameras(torch.as_tensor(z_up_to_y_up(centre.numpy())), resolution=64, up_axis="y")
    for a, b in zip(z_up, y_up):
        torch.testing.assert_close(b.project(torch.as_tensor(z_up_to_y_up(points.numpy()))), a.project(points))
        torch.testing.assert_close(b.rotation[1], torch.tensor([0.0, 1.0, 0.0]))  # image up = +Y
    torch.testing.assert_close(y_up[0].origin - y_up[0].rotation.new_tensor(z_up_to_y_up(centre.numpy())),
                               torch.tensor([0.0, 0.0, 2.0]))  # the front view looks at the face (+Z)
    with pytest.raises(ValueError, match="up_axis"):
        ring_cameras(centre, up_axis="x")


def test_ray_casting_and_marching_refuse_what_they_cannot_do():
    """A mesh without faces (warp's BVH of it crashes the process) and a march of one sample."""
    from core.train.render import march, raycast

    origins, directions = torch.zeros(2, 3), torch.tensor([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0]])
    with pytest.raises(ValueError, match="Cannot ray-cast a mesh without faces"):
        raycast(np.zeros((3, 3)), np.zeros((0, 3), np.int64), origins, directions)
    sphere = lambda x: x.norm(dim=1) - 0.5
    near, far = torch.full((2,), 1.0), torch.full((2,), 3.0)
    points, hit = march(sphere, origins - 2 * directions, directions, near, far, samples=9)
    assert hit.all() and torch.allclose(points.norm(dim=1), torch.full((2,), 0.5), atol=1e-6)
    with pytest.raises(ValueError, match="march needs 2 or more samples a ray"):
        march(sphere, origins - 2 * directions, directions, near, far, samples=1)


def test_marching_finds_a_part_thinner_than_its_sample_spacing():
    """A 1.5 cm slab in front of a sphere, rays 0.9 m long with 32 samples (2.9 cm apart): no
    sample falls inside the slab, yet the rays end on it, not on the sphere behind it."""
    from core.train.render import march

    slab = lambda x: torch.maximum(x[:, 2] - 0.515, 0.5 - x[:, 2])
    sphere = lambda x: (x - torch.tensor([0.0, 0.0, 0.75])).norm(dim=1) - 0.1
    scene = lambda x: torch.minimum(slab(x), sphere(x))
    origins = torch.tensor([[0.0, 0.0, 0.0], [0.02, -0.03, 0.0], [0.3, 0.3, 0.0]])
    directions = torch.tensor([[0.0, 0.0, 1.0]]).expand(3, 3)
    near, far = torch.zeros(3), torch.full((3,), 0.9)
    depths = torch.linspace(0.0, 0.9, 32)
    assert not ((depths >= 0.5) & (depths <= 0.515)).any()
    points, hit = march(scene, origins, directions, near, far)
    assert hit.all()
    torch.testing.assert_close(points[:, 2], torch.full((3,), 0.5), atol=1e-4, rtol=0)
    # Nothing thin on the way: the sphere's front, as before.
    points, hit = march(sphere, origins[:2], directions[:2], near[:2], far[:2])
    assert hit.all() and (points - torch.tensor([0.0, 0.0, 0.75])).norm(dim=1).sub(0.1).abs().max() < 1e-3
