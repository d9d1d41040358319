"""Skin an extracted surface with the body's weights, so that posing the body's armature moves it
at once (a live preview until the next extraction).

Each surface vertex takes the barycentric blend of the skin weights of its closest face on the
posed body, and is moved back to the rest pose by the inverse of its blended bone transform
(inverse linear blend skinning): LBS with the same weights and transforms then gives the
surface back exactly where it was extracted, and any other pose moves it like the body.

The weights are rounded to 1/`weight_steps` before the inversion (rows summing to exactly 1; few
distinct values, so Blender's vertex groups fill in few calls), so the inversion uses the weights
Blender applies. Where
the blend of the weights' transforms is near-singular (bones twisted far apart, a bone scaled to
0), its inverse would throw the rest vertex metres away: such a vertex follows its single
best-conditioned bone instead, which still gives it back exactly in this pose.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch


@dataclass
class SurfaceSkin:
    """rest_vertices (V, 3) float64; per surface vertex up to K (bone index, weight) pairs,
    indices (V, K) int64 and weights (V, K) float64 (unused slots weight 0)."""

    rest_vertices: np.ndarray
    indices: np.ndarray
    weights: np.ndarray


MIN_CONDITION = 0.1  # smallest / largest singular value of a vertex's blended 3x3 kept as a blend


def transfer_skin(surface_vertices, body_vertices, body_faces, skin_indices, skin_weights, transforms,
                  slots: int = 4, weight_steps: int = 1024) -> SurfaceSkin:
    """surface_vertices (V, 3) and body_vertices (M, 3) in the same (posed) space; body_faces
    (F, 3); skin_indices/weights (M, K) the body's sparse weights; transforms (J, 4, 4) each
    bone's posed @ inverse(rest) matrix in that space (what LBS applies)."""
    from .query import BodyQuery

    surface = torch.as_tensor(np.asarray(surface_vertices, np.float32))
    query = BodyQuery(torch.as_tensor(np.asarray(body_vertices, np.float32)), body_faces)
    local = query.local_coords(surface)
    corner_ids, bary = local.vertex_ids.numpy(), local.bary.double().numpy()  # (V, 3)
    skin_indices, skin_weights = np.asarray(skin_indices), np.asarray(skin_weights, np.float64)
    count, k = len(surface), skin_indices.shape[1]
    # Blend the three corners' sparse weights: sum equal bones, keep the `slots` largest.
    bones = skin_indices[corner_ids].reshape(count, 3 * k)
    weights = (skin_weights[corner_ids] * bary[:, :, None]).reshape(count, 3 * k)
    joints = int(np.asarray(transforms).shape[0])
    keys = np.arange(count)[:, None] * joints + bones
    unique, inverse = np.unique(keys.ravel(), return_inverse=True)
    summed = np.bincount(inverse, weights.ravel())
    vertex, bone = unique // joints, unique % joints
    order = np.lexsort((-summed, vertex))  # per vertex, heaviest first
    vertex, bone, summed = vertex[order], bone[order], summed[order]
    starts = np.searchsorted(vertex, np.arange(count))
    rank = np.arange(len(vertex)) - starts[vertex]
    keep = rank < slots
    indices = np.zeros((count, slots), np.int64)
    out_weights = np.zeros((count, slots))
    indices[vertex[keep], rank[keep]] = bone[keep]
    out_weights[vertex[keep], rank[keep]] = summed[keep]
    out_weights = _rounded(out_weights / np.maximum(out_weights.sum(1, keepdims=True), 1e-12), weight_steps)
    per_slot = np.asarray(transforms, np.float64)[indices]  # (V, slots, 4, 4)
    blended = np.einsum("vk,vkij->vij", out_weights, per_slot)
    weak = _condition(blended[:, :3, :3]) < MIN_CONDITION
    if weak.any():  # one bone each: the best-conditioned of the vertex's weighted ones
        quality = np.where(out_weights[weak] > 0, _condition(per_slot[weak][..., :3, :3]), -1.0)
        single = np.zeros((int(weak.sum()), slots))
        single[np.arange(len(single)), quality.argmax(axis=1)] = 1.0
        out_weights[weak] = single
        blended[weak] = np.einsum("vk,vkij->vij", single, per_slot[weak])
    posed = np.asarray(surface_vertices, np.float64)
    # pinv: a vertex whose every bone is singular (all scaled to 0) stays finite instead of raising
    rest = np.einsum("vij,vj->vi", np.linalg.pinv(blended[:, :3, :3]), posed - blended[:, :3, 3])
    return SurfaceSkin(rest, indices, out_weights)


def _condition(matrices: np.ndarray) -> np.ndarray:
    """Smallest over largest singular value of each 3x3 (0 for a zero matrix)."""
    values = np.linalg.svd(matrices, compute_uv=False)
    return values[..., -1] / np.maximum(values[..., 0], 1e-300)


def _rounded(weights: np.ndarray, steps: int) -> np.ndarray:
    """Weights rounded to 1/steps, each row's heaviest slot taking the remainder so rows sum to 1."""
    rounded = np.round(weights * steps)
    heaviest = weights.argmax(axis=1)
    rows = np.arange(len(weights))
    rounded[rows, heaviest] += steps - rounded.sum(axis=1)
    return rounded / steps
