"""Closest point, barycentrics and signed distance of query points against a triangle mesh.

One routine serves the synthetic generator (distance to the posed body) and ground-truth sampling
(distance to a scan). Measured on this 2-core machine with 300k queries on the 27k-face Anny body:
warp-lang's BVH closest point 0.52 s on one thread (2x libigl's AABB tree; each batch is now split
over the CPU threads), libigl's fast winding number 1.0 s (both cores), warp's own winding-number
sign 2.6 s.

Signs:
- "winding": inside where the generalised winding number (Barill et al. 2018, libigl's fast
  approximation) exceeds 0.5. It stays right on scans with holes, gaps or small
  self-intersections, where a normal-based sign flips whole regions. Used for scans.
- "normal": the side of the closest face, from warp's angle-weighted pseudo-normals. Exact and
  3x cheaper on closed meshes; used for the (closed) posed body in the generator.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from ..progress import Progress, Steps, run_steps
from ..warp_runtime import split_over_threads

CHUNK = 100_000  # queries per call: bounds memory and gives progress on big jobs


@dataclass
class Closest:
    distance: np.ndarray  # (N,) signed (negative inside) or unsigned
    face: np.ndarray  # (N,) int64 closest triangle
    barycentric: np.ndarray  # (N, 3) weights of the triangle's three corners (closest point: `interpolate`)


@functools.lru_cache(maxsize=1)
def _kernels():
    from ..warp_runtime import KERNEL_OPTIONS, load_warp

    wp = load_warp()

    @wp.kernel(**KERNEL_OPTIONS)
    def query(mesh: wp.uint64, points: wp.array(dtype=wp.vec3), use_sign: int,
              distance: wp.array(dtype=float), face: wp.array(dtype=int), uv: wp.array(dtype=wp.vec2)):
        i = wp.tid()
        sign = float(1.0)
        if use_sign == 1:
            hit = wp.mesh_query_point_sign_normal(mesh, points[i], 1.0e8)
            sign = hit.sign
        else:
            hit = wp.mesh_query_point_no_sign(mesh, points[i], 1.0e8)
        if hit.result:
            p = wp.mesh_eval_position(mesh, hit.face, hit.u, hit.v)
            distance[i] = sign * wp.length(p - points[i])
            face[i] = hit.face
            uv[i] = wp.vec2(hit.u, hit.v)
        else:
            face[i] = -1

    return wp, query


class MeshQuery:
    """A BVH over one mesh, reusable for many query batches."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray):
        wp, self._kernel = _kernels()
        self._wp = wp
        self.vertices = np.ascontiguousarray(vertices, dtype=np.float64)
        self.faces = np.ascontiguousarray(faces, dtype=np.int64)
        if len(self.faces) == 0:
            raise ValueError("Cannot query a mesh without faces")
        # Coordinates relative to the centre keep float32 precise to ~0.1 um on human-sized meshes.
        self.centre = 0.5 * (self.vertices.min(0) + self.vertices.max(0))
        self._mesh = wp.Mesh(
            points=wp.array((self.vertices - self.centre).astype(np.float32), dtype=wp.vec3),
            indices=wp.array(self.faces.astype(np.int32).ravel(), dtype=int),
        )

    def closest(self, queries: np.ndarray, sign: str | None = None) -> Closest:
        """sign: None (unsigned), "normal" or "winding" (see the module doc)."""
        return run_steps(self.closest_steps(queries, sign))

    def closest_steps(self, queries: np.ndarray, sign: str | None = None,
                      message: str = "closest points") -> Steps[Closest]:
        """`closest` as a step generator: Progress after each chunk of the BVH and sign passes."""
        if sign not in (None, "normal", "winding"):
            raise ValueError(f"sign must be None, 'normal' or 'winding', not {sign!r}")
        import torch

        from ..query import SPATIAL_ORDER_FROM, spatial_order

        wp = self._wp
        queries = np.asarray(queries, dtype=np.float64).reshape(-1, 3)
        total = len(queries)
        distance = np.empty(total)
        face = np.empty(total, dtype=np.int64)
        bary = np.empty((total, 3))
        centred = (queries - self.centre).astype(np.float32)
        # Queried cell by cell (results written back in the caller's order): on a big mesh, whose
        # tree does not fit the caches, random order is what made evaluation's metrics slow.
        order = spatial_order(torch.from_numpy(centred)).numpy() if total >= SPATIAL_ORDER_FROM else np.arange(total)
        for start in range(0, total, CHUNK):
            stop = min(start + CHUNK, total)
            n = stop - start
            out_d, out_f, out_uv = wp.zeros(n, dtype=float), wp.zeros(n, dtype=int), wp.zeros(n, dtype=wp.vec2)
            rows = order[start:stop]
            points = wp.array(centred[rows], dtype=wp.vec3)

            def launch(lo: int, hi: int) -> None:
                wp.launch(self._kernel, dim=hi - lo, inputs=[self._mesh.id, points[lo:hi], int(sign == "normal"),
                                                            out_d[lo:hi], out_f[lo:hi], out_uv[lo:hi]])

            split_over_threads(launch, n)
            uv = out_uv.numpy().astype(np.float64)
            distance[rows], face[rows] = out_d.numpy(), out_f.numpy()
            bary[rows] = np.column_stack([uv, 1.0 - uv.sum(1)])
            yield Progress(stop // 2 if sign == "winding" else stop, total, message)
        missed = face < 0  # a NaN point, or one over 1e8 m away, would read as on face 0
        if missed.any():
            raise ValueError(f"{int(missed.sum())} query points have no closest point on the mesh (NaN or over "
                             f"1e8 m away), e.g. {queries[missed][0].tolist()}")
        if sign == "winding":
            for start in range(0, total, CHUNK):
                stop = min(start + CHUNK, total)
                distance[start:stop] = np.abs(distance[start:stop]) * self.winding_sign(queries[start:stop])
                yield Progress((total + stop) // 2, total, message)
        return Closest(distance, face, bary)

    def winding_sign(self, queries: np.ndarray) -> np.ndarray:
        """-1 inside (winding number > 0.5), +1 outside."""
        # Centred like the BVH: far from the origin libigl's winding number loses the sign (on a
        # test scan 4.5 % of signs flipped 100 km away, 43 % at UTM coordinates).
        centred = np.asarray(queries, dtype=np.float64) - self.centre
        return np.where(self._winding_tree.winding_number(centred) > 0.5, -1.0, 1.0)

    @functools.cached_property
    def _winding_tree(self):
        """libigl's fast-winding-number tree on the centred mesh, built once (~1 s per 1M faces)
        for all chunks and calls: the same numbers as igl.fast_winding_number, which rebuilds it
        on every call."""
        import igl

        tree = igl.FastWindingNumberBVH()
        tree.init(self.vertices - self.centre, self.faces)
        return tree


def interpolate(values: np.ndarray, faces: np.ndarray, hit: Closest) -> np.ndarray:
    """Per-vertex values (V, K) blended at the closest points -> (N, K)."""
    return np.einsum("nk,nkc->nc", hit.barycentric, values[faces[hit.face]])
