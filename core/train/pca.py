"""PCA codebook sampling (paper Sec. 3.2, Supp. B.1).

The dictionary D (N subjects x M*F features) is centred and decomposed, D - mu = U S V^T. A random
codebook is mu + k V with PCA coefficients k ~ N(0, diag(S^2 / (N - 1))), the Gaussian fitted to
the subjects' own coefficients. During training the basis is expressed through the dictionary
itself, V_d = S_d^-1 U_d^T (D - mu), with U and S treated as constants: the sample is then a linear
combination of dictionary rows, so a loss on it sends gradients to every entry (the adversarial
loss reaches the whole dictionary), without differentiating through the SVD.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass
class PCAStats:
    """What sampling needs after training: stored in checkpoints."""

    mean: torch.Tensor  # (M, F)
    basis: torch.Tensor  # (D, M, F), orthonormal rows when flattened
    std: torch.Tensor  # (D,), standard deviation of each coefficient over the dictionary

    def sample(self, count: int, generator: torch.Generator | None = None, scale: float = 1.0) -> torch.Tensor:
        """`count` random codebooks (count, M, F), seeded by `generator`."""
        coefficients = torch.randn(count, len(self.std), generator=generator, dtype=self.std.dtype)
        return self.from_coefficients(coefficients.to(self.std.device) * self.std * scale)

    def from_coefficients(self, coefficients: torch.Tensor) -> torch.Tensor:
        return self.mean + torch.einsum("cd,dmf->cmf", coefficients, self.basis)


def fit_pca(dictionary: torch.Tensor, dims: int) -> PCAStats:
    """PCA statistics of a dictionary (N, M, F), keeping `dims` components (at most N - 1)."""
    count, rows, features = dictionary.shape
    if count < 2:
        raise ValueError(f"PCA needs at least 2 dictionary entries, got {count}")
    flat = dictionary.detach().reshape(count, -1)
    mean = flat.mean(0)
    _, singular, right = torch.linalg.svd(flat - mean, full_matrices=False)
    dims = min(dims, count - 1)
    return PCAStats(
        mean=mean.reshape(rows, features),
        basis=right[:dims].reshape(dims, rows, features),
        std=singular[:dims] / (count - 1) ** 0.5,
    )


def pca_entries(geometry: torch.Tensor, texture: torch.Tensor, geometry_dims: int, texture_dims: int
                ) -> dict[str, torch.Tensor]:
    """A checkpoint's `pca` of dictionaries (N, M, F): {kind}_mean, _basis, _std for geometry and
    texture; none for fewer than 2 subjects, where there is nothing to sample from."""
    entries = {}
    if len(geometry) >= 2:
        for kind, dims, dictionary in (("geometry", geometry_dims, geometry), ("texture", texture_dims, texture)):
            stats = fit_pca(dictionary, dims)
            entries.update({f"{kind}_mean": stats.mean, f"{kind}_basis": stats.basis, f"{kind}_std": stats.std})
    return entries


def sample_differentiable(
    dictionary: torch.Tensor, dims: int, count: int = 1, generator: torch.Generator | None = None,
    latent: torch.Tensor | None = None,
) -> torch.Tensor:
    """`count` random codebooks (count, M, F) that are linear combinations of the dictionary rows,
    differentiable with respect to every entry of `dictionary` (N, M, F) and to `latent`
    (count, dims) standard-normal PCA coordinates (drawn from `generator` when not given)."""
    entries, rows, features = dictionary.shape
    if entries < 2:
        raise ValueError(f"PCA sampling needs at least 2 dictionary entries, got {entries}")
    flat = dictionary.reshape(entries, -1)
    mean = flat.mean(0)
    centred = flat - mean
    with torch.no_grad():
        left, singular, _ = torch.linalg.svd(centred, full_matrices=False)
        dims = min(dims, entries - 1)
        left, singular = left[:, :dims], singular[:dims].clamp_min(1e-12)
        std = singular / (entries - 1) ** 0.5
    if latent is None:
        latent = torch.randn(count, dims, generator=generator, dtype=flat.dtype).to(flat.device)
    elif latent.shape[-1] != dims:
        raise ValueError(f"latent must have {dims} PCA coordinates, got shape {tuple(latent.shape)}")
    # k V = k S^-1 U^T (D - mu) with k = latent * std: weights of the centred dictionary rows
    weights = (latent * std / singular) @ left.T  # (count, N)
    return (mean + weights @ centred).reshape(len(latent), rows, features)
