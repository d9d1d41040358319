"""Skin an extracted surface with the body's weights, so that posing the body's armature moves it
at once (a live preview until the next extraction).

Each surface vertex takes the barycentric blend of the skin weights of its closest face on the
posed body, and is moved back to the rest pose by the inverse of its blended bone transform
(inverse linear blend skinning): LBS with the same weights and transforms then gives the
surface back exactly where it was extracted, and any other pose moves it like the body.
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


def transfer_skin(surface_vertices, body_vertices, body_faces, skin_indices, skin_weights, transforms,
                  slots: int = 4) -> SurfaceSkin:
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
    out_weights /= np.maximum(out_weights.sum(1, keepdims=True), 1e-12)
    blended = np.einsum("vk,vkij->vij", out_weights, np.asarray(transforms, np.float64)[indices])
    posed = np.asarray(surface_vertices, np.float64)
    rest = np.linalg.solve(blended[:, :3, :3], (posed - blended[:, :3, 3])[..., None])[..., 0]
    return SurfaceSkin(rest, indices, out_weights)
