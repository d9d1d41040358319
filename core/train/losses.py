"""The 3D reconstruction losses (paper Sec. 3.2, eq. 1-3), shared by training and fitting.

L = w_sdf |s - s*| + w_normal |1 - n* . grad s| + w_rgb |c - c*| + w_reg mean(C^2), each term a
mean over the points (the regulariser over the codebook entries)."""
from __future__ import annotations

import torch


def reconstruction_losses(
    sdf: torch.Tensor | None = None, target_sdf: torch.Tensor | None = None,
    grad: torch.Tensor | None = None, target_normal: torch.Tensor | None = None,
    rgb: torch.Tensor | None = None, target_rgb: torch.Tensor | None = None,
    codebooks: tuple[torch.Tensor, ...] = (),
) -> dict[str, torch.Tensor]:
    """The terms whose inputs are given: sdf (N,) vs target; grad (N, 3) of the sdf in x vs the
    target unit normals; rgb (N, 3) vs target; the Gaussian regulariser of `codebooks`."""
    losses = {}
    if sdf is not None:
        losses["sdf"] = (sdf - target_sdf).abs().mean()
    if grad is not None:
        losses["normal"] = (1.0 - (grad * target_normal).sum(dim=1)).abs().mean()
    if rgb is not None:
        losses["rgb"] = (rgb - target_rgb).abs().mean()
    if codebooks:
        losses["reg"] = sum(codebook.square().mean() for codebook in codebooks)
    return losses


def weighted_loss(losses: dict[str, torch.Tensor], weights: dict[str, float]) -> torch.Tensor:
    """sum_k weights[k] * losses[k] over the terms present."""
    return sum(weights[key] * value for key, value in losses.items())
