"""PCA codebook sampling and the adversarial losses (paper Sec. 3.2-3.3)."""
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
    term = regularizer(images, coefficients)
    assert torch.isfinite(term) and term >= 0 and regularizer.mean_length > 0
    # With the running mean at 0 (decay 0) the penalty is E|J^T y|^2: it grows with the generator's
    # gain, so minimising it pulls path lengths towards the target.
    gain = torch.tensor(1.0, requires_grad=True)
    pattern = torch.randn(3, 8, 8)
    penalties = []
    for scale in (1.0, 2.0):
        torch.manual_seed(5)
        at_zero = PathLengthRegularizer(decay=0.0)
        coefficients = torch.randn(4, 3, requires_grad=True)
        penalties.append(at_zero(gain * scale * torch.einsum("bc,chw->bhw", coefficients, pattern)[:, None], coefficients))
    torch.testing.assert_close(penalties[1], 4 * penalties[0], rtol=1e-4, atol=0)
    (gradient,) = torch.autograd.grad(penalties[0], gain)
    assert gradient > 0
