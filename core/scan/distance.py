"""Signed distance, closest point and barycentrics of query points against a triangle mesh.

One routine serves the synthetic generator (distance to the posed body) and ground-truth sampling
(distance to a scan). libigl's AABB tree gives the exact unsigned distance and closest face; the
sign comes from the fast generalised winding number (Barill et al. 2018, w > 0.5 means inside),
which stays right for scans with holes or small self-intersections, where a pseudo-normal sign
flips whole regions. Measured on this machine: ~210k queries/s on the 27k-face Anny body.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

CHUNK = 200_000  # queries per libigl call: bounds memory and gives progress on big jobs


@dataclass
class Closest:
    signed_distance: np.ndarray  # (N,) negative inside
    face: np.ndarray  # (N,) int64 closest triangle
    barycentric: np.ndarray  # (N, 3) weights of the triangle's three corners
    point: np.ndarray  # (N, 3) closest point on the surface


def closest(
    vertices: np.ndarray,
    faces: np.ndarray,
    queries: np.ndarray,
    signed: bool = True,
    progress: Callable[[int, int], None] | None = None,
) -> Closest:
    """Closest surface point of every query; `progress(done, total)` is called per chunk."""
    import igl

    vertices = np.ascontiguousarray(vertices, dtype=np.float64)
    faces = np.ascontiguousarray(faces, dtype=np.int64)
    queries = np.ascontiguousarray(queries, dtype=np.float64).reshape(-1, 3)
    sign_type = (
        igl.SIGNED_DISTANCE_TYPE_FAST_WINDING_NUMBER if signed else igl.SIGNED_DISTANCE_TYPE_UNSIGNED
    )
    total = len(queries)
    distance = np.empty(total)
    face = np.empty(total, dtype=np.int64)
    point = np.empty((total, 3))
    for start in range(0, total, CHUNK):
        stop = min(start + CHUNK, total)
        s, i, c, _ = igl.signed_distance(queries[start:stop], vertices, faces, sign_type)
        distance[start:stop], face[start:stop], point[start:stop] = s, i, c
        if progress is not None:
            progress(stop, total)
    return Closest(distance, face, barycentric(vertices, faces, face, point), point)


def barycentric(vertices: np.ndarray, faces: np.ndarray, face: np.ndarray, point: np.ndarray) -> np.ndarray:
    """Barycentric weights of points lying on the given faces (clipped to the triangle)."""
    corners = vertices[faces[face]]  # (N, 3, 3)
    e1 = corners[:, 1] - corners[:, 0]
    e2 = corners[:, 2] - corners[:, 0]
    p = point - corners[:, 0]
    d11 = np.einsum("ij,ij->i", e1, e1)
    d12 = np.einsum("ij,ij->i", e1, e2)
    d22 = np.einsum("ij,ij->i", e2, e2)
    p1 = np.einsum("ij,ij->i", p, e1)
    p2 = np.einsum("ij,ij->i", p, e2)
    denominator = d11 * d22 - d12 * d12
    denominator = np.where(np.abs(denominator) > 1e-30, denominator, 1e-30)
    w1 = (d22 * p1 - d12 * p2) / denominator
    w2 = (d11 * p2 - d12 * p1) / denominator
    weights = np.clip(np.stack([1.0 - w1 - w2, w1, w2], axis=1), 0.0, 1.0)
    return weights / np.maximum(weights.sum(axis=1, keepdims=True), 1e-12)


def interpolate(values: np.ndarray, faces: np.ndarray, hit: Closest) -> np.ndarray:
    """Per-vertex values (V, K) blended at the closest points -> (N, K)."""
    return np.einsum("nk,nkc->nc", hit.barycentric, values[faces[hit.face]])
