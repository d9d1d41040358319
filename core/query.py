"""Local triangle coordinates of query points on a posed body mesh (paper Sec. 3.1).

For each point x: the closest face of the body, the barycentric weights of the closest point
x_c on it, the signed distance d (positive outside) and the direction n = normalize(x_c - x).
Finding the face is a compiled BVH query (no gradient); everything else is recomputed in torch
for that face, so it is differentiable in x (and in the vertices) for a fixed face. Fitting can
find the faces once and reuse them (`local_coords(x, face_ids)`). In float32 with no gradient
wanted, one warp kernel computes all of it instead (the compiled path, same steps).

Ties (points closest to an edge or a vertex, shared by several faces) give the same closest
point, distance, direction and blended features whichever face the BVH returns: the weights are
those of the exact closest point, so a vertex not on the shared feature gets weight 0. The sign
uses the angle-weighted pseudo-normal of the closest feature (face, edge or vertex), which is
correct on closed meshes and continuous across edges.
"""

import functools
from dataclasses import dataclass, fields

import numpy as np
import torch
import torch.nn.functional as F

from .face_tree import FLAT, build_face_tree, warp_types
from .warp_runtime import split_over_threads

BVH_BACKENDS = ("warp", "fcpw")
SPATIAL_ORDER_FROM = 65536  # queries from which sorting them by cell pays for itself

# Codes of the closest feature: 0 interior, 1-3 edge (v0v1, v1v2, v2v0), 4-6 vertex v0, v1, v2.
_INTERIOR, _EDGE, _VERTEX = 0, 1, 4


@dataclass(frozen=True)
class LocalCoords:
    """Local coordinates of N points. `bary` are the weights of the face's three vertices
    (in face order) at the closest point; the paper's x_l is (bary[:, 1], bary[:, 2], d)."""

    face: torch.Tensor  # (N,) int64, row of BodyQuery.faces
    vertex_ids: torch.Tensor  # (N, 3) int64 body vertex ids of that face
    bary: torch.Tensor  # (N, 3) >= 0, rows sum to 1
    d: torch.Tensor  # (N,) signed distance, > 0 outside
    n: torch.Tensor  # (N, 3) unit direction from the point to its closest point
    closest: torch.Tensor  # (N, 3)

    @property
    def uvd(self) -> torch.Tensor:
        """x_l = (u, v, d), the decoders' positional input."""
        return torch.cat([self.bary[:, 1:], self.d[:, None]], dim=1)

    def rows(self, lo: int, hi: int) -> "LocalCoords":
        """The local coordinates of points lo..hi-1 (views, no copy)."""
        return LocalCoords(*(getattr(self, f.name)[lo:hi] for f in fields(self)))


def blend(codebook: torch.Tensor, local: LocalCoords) -> torch.Tensor:
    """Barycentric blend of the codebook rows (M, C) of each point's face vertices -> (N, C)."""
    return blend_rows(codebook, local.vertex_ids, local.bary)


def blend_rows(codebook: torch.Tensor, vertex_ids: torch.Tensor, bary: torch.Tensor) -> torch.Tensor:
    """`blend` from the points' (N, 3) vertex ids and barycentrics."""
    # embedding rather than indexing: its backward is deterministic on CPU (indexing's scatter-add
    # is not), which bit-exact training resumes and repeatable fits rely on.
    rows = F.embedding(vertex_ids, codebook)  # (N, 3, C)
    return (rows * bary.to(codebook.dtype)[..., None]).sum(dim=1)


class BodyQuery:
    """Closest-point queries on one posed body mesh. vertices (M, 3) torch on the device where
    queries run; faces (F, 3) the triangles that take part (see BodyModel.query_faces)."""

    def __init__(self, vertices: torch.Tensor, faces: np.ndarray | torch.Tensor, backend: str = "auto"):
        vertices = torch.as_tensor(vertices)
        if vertices.dim() != 2 or vertices.shape[1] != 3 or not vertices.is_floating_point():
            raise ValueError(f"vertices must be a float (M, 3) tensor, got {tuple(vertices.shape)} {vertices.dtype}")
        if vertices.dtype not in (torch.float32, torch.float64):  # e.g. an avatar moved with .half()
            raise ValueError(f"vertices must be float32 or float64, got {vertices.dtype}: in half precision "
                             f"closest points lose whole triangles (use .float())")
        if not torch.isfinite(vertices).all():
            bad = int((~torch.isfinite(vertices).all(dim=1)).sum())
            raise ValueError(f"{bad} body vertices are NaN or infinite (NaN pose or shape parameters, or an "
                             f"optimisation that diverged): closest points on them are undefined; check what posed "
                             f"the body")
        faces = torch.as_tensor(faces, dtype=torch.int64, device=vertices.device)
        if faces.dim() != 2 or faces.shape[1] != 3 or len(faces) == 0:
            raise ValueError(f"faces must be a non-empty (F, 3) integer array, got {tuple(faces.shape)}")
        if faces.min() < 0 or faces.max() >= len(vertices):
            raise ValueError(f"faces index vertices outside 0..{len(vertices) - 1}")
        if backend == "auto":
            backend = "warp"  # fastest per core here and the only one with a CUDA path (ARCHITECTURE.md)
        if backend not in BVH_BACKENDS:
            raise ValueError(f"Unknown BVH backend '{backend}'; available: {list(BVH_BACKENDS)}")
        if backend == "fcpw" and vertices.device.type != "cpu":
            raise ValueError("The fcpw backend runs on the CPU only; use backend='warp' on CUDA")
        if vertices.device.type not in ("cpu", "cuda"):  # warp would take any other device for a CUDA one
            raise ValueError(f"closest-point queries run on the CPU or CUDA, not on {vertices.device}: move the body "
                             f"(and the points) with .to('cpu')")
        self.vertices = vertices
        self.faces = faces
        self.backend = backend
        with torch.no_grad():
            edges = _edge_ids(faces, len(vertices))
            self._face_normals, self._edge_normals, self._vertex_normals = _pseudo_normals(vertices.detach(), faces, edges)
            self._across = _faces_across_edges(faces, len(vertices))
            self._vertex_face = _lowest_face_per_vertex(faces, len(vertices))
            self._edge_face = _lowest_face_per_edge(edges, len(faces))
            self._faces32 = faces.to(torch.int32).contiguous()
            self._across32 = self._across.to(torch.int32).contiguous()
            self._vertex_face32 = self._vertex_face.to(torch.int32).contiguous()
            self._edge_face32 = self._edge_face.to(torch.int32).contiguous()
        finder = _WarpFinder if backend == "warp" else _FcpwFinder
        self._finder = finder(vertices.detach(), faces)

    @property
    def device(self) -> torch.device:
        return self.vertices.device

    def closest_faces(self, x: torch.Tensor) -> torch.Tensor:
        """(N,) int64 id of the face closest to each point (N, 3); no gradient."""
        x = self._check_points(x)
        if len(x) == 0:
            return torch.zeros(0, dtype=torch.int64, device=self.device)
        with torch.no_grad():
            if self._compiled_path(x.detach()):
                return self._finder.local(x.detach(), self)[0]
            return self._refine(x.detach(), *self._finder.find(x.detach(), self))

    def _refine(self, x: torch.Tensor, faces: torch.Tensor, border: torch.Tensor | None) -> torch.Tensor:
        """The BVH compares distances in float32, so where two faces are within ~1e-7 m of each
        other it may return the one whose closest point is on its border while the true closest
        point is just inside the neighbour: a tiny jump in the blended features. Checking the
        faces across the border edges in x's precision removes it. Then a closest point on an
        edge or a vertex is on every face sharing it (a tie): the face is chosen from the mesh,
        not from distances that differ by rounding (_canonical_faces). `border` flags the points
        whose BVH closest point is (nearly) on the face's border; None: find them here."""
        vertices = self.vertices.to(x.dtype)
        if border is None:
            tri = vertices[self.faces[faces]]
            border = _closest_on_triangles(x, tri[:, 0], tri[:, 1], tri[:, 2])[1] != _INTERIOR
        border = torch.nonzero(border)[:, 0]
        if len(border) == 0:
            return faces
        candidates = torch.cat([faces[border, None], self._across[faces[border]]], dim=1)  # (S, 4)
        points = x[border, None].expand(-1, 4, 3).reshape(-1, 3)
        tri = vertices[self.faces[candidates.reshape(-1)]]
        cand_bary, cand_feature = _closest_on_triangles(points, tri[:, 0], tri[:, 1], tri[:, 2])
        gap = points - (cand_bary[..., None] * tri).sum(dim=1)
        squared = _dot(gap, gap).reshape(-1, 4)
        # Near-equal distances (within _tie_tolerance) go to the lowest face id.
        tied = squared <= squared.min(dim=1, keepdim=True).values * (1 + _tie_tolerance(x.dtype)) + 1e-20
        best = torch.where(tied, candidates, torch.iinfo(torch.int64).max).argmin(dim=1)[:, None]
        faces = faces.clone()
        faces[border] = self._canonical_faces(candidates.gather(1, best)[:, 0],
                                              cand_feature.reshape(-1, 4).gather(1, best)[:, 0])
        return faces

    def _canonical_faces(self, faces: torch.Tensor, feature: torch.Tensor) -> torch.Tensor:
        """The face that answers for a closest point on an edge or a vertex (the lowest id of the
        faces around it), so that the face, hence (u, v), is one over the whole region of points
        closest to that edge or vertex."""
        on_edge = (feature >= _EDGE) & (feature < _VERTEX)
        edge_face = self._edge_face[faces].gather(1, (feature - _EDGE).clamp(0, 2)[:, None])[:, 0]
        corner = self.faces[faces].gather(1, (feature - _VERTEX).clamp(0, 2)[:, None])[:, 0]
        faces = torch.where(on_edge, edge_face, faces)
        return torch.where(feature >= _VERTEX, self._vertex_face[corner], faces)

    def local_coords(self, x: torch.Tensor, face_ids: torch.Tensor | None = None) -> LocalCoords:
        """Local coordinates of points x (N, 3); differentiable in x for the given (or found) faces."""
        x = self._check_points(x)
        if face_ids is None and self._compiled_path(x):
            face, bary, d, n, closest = self._finder.local(x, self)
            # index_select: a third of the time of self.faces[face] here
            return LocalCoords(face=face, vertex_ids=self.faces.index_select(0, face), bary=bary, d=d, n=n, closest=closest)
        if face_ids is None:
            face_ids = self.closest_faces(x)
        face_ids = torch.as_tensor(face_ids, device=self.device)
        if face_ids.is_floating_point() or face_ids.is_complex() or face_ids.dtype == torch.bool:
            raise ValueError(f"face_ids must be integers (face indices), got {face_ids.dtype}: a cast would truncate "
                             f"them to other faces")
        face_ids = face_ids.long()
        if face_ids.shape != (len(x),):
            raise ValueError(f"face_ids must have shape ({len(x)},), got {tuple(face_ids.shape)}")
        outside = (face_ids < 0) | (face_ids >= len(self.faces))
        if outside.any():  # a negative id would index from the end without a word
            raise ValueError(f"{int(outside.sum())} face_ids are not faces of this body (0 to {len(self.faces) - 1}), "
                             f"e.g. {int(face_ids[outside][0])}")
        vertex_ids = self.faces[face_ids]
        tri = self.vertices.to(x.dtype)[vertex_ids]  # (N, 3, 3)
        bary, feature = _closest_on_triangles(x, tri[:, 0], tri[:, 1], tri[:, 2])
        closest = (bary[..., None] * tri).sum(dim=1)
        offset = x - closest
        normal = self._face_normals[face_ids]
        on_edge = (feature >= _EDGE) & (feature < _VERTEX)
        normal = torch.where(on_edge[:, None], self._edge_normals[face_ids, (feature - _EDGE).clamp(0, 2)], normal)
        on_vertex = feature >= _VERTEX
        corner = vertex_ids.gather(1, (feature - _VERTEX).clamp(0, 2)[:, None])[:, 0]
        normal = torch.where(on_vertex[:, None], self._vertex_normals[corner], normal)
        sign = torch.where((offset * normal.to(x.dtype)).sum(dim=1) < 0, -1.0, 1.0).to(x.dtype)
        distance = offset.norm(dim=1)
        return LocalCoords(
            face=face_ids,
            vertex_ids=vertex_ids,
            bary=bary,
            d=sign * distance,
            n=F.normalize(-offset, dim=1, eps=1e-6),  # official eps: n -> 0 on the surface
            closest=closest,
        )

    def _compiled_path(self, x: torch.Tensor) -> bool:
        """Whether the warp kernel may compute the local coordinates in one pass: float32 and no
        gradient wanted (inference, extraction, face finding). Otherwise (training and fitting
        differentiate, tests run in float64) torch recomputes them for the found faces."""
        wants_grad = torch.is_grad_enabled() and (x.requires_grad or self.vertices.requires_grad)
        return (self.backend == "warp" and len(x) > 0 and not wants_grad
                and x.dtype == torch.float32 and self.vertices.dtype == torch.float32)

    def _check_points(self, x: torch.Tensor) -> torch.Tensor:
        if not isinstance(x, torch.Tensor) or x.dim() != 2 or x.shape[1] != 3 or not x.is_floating_point():
            shape = tuple(x.shape) if hasattr(x, "shape") else type(x).__name__
            raise ValueError(f"query points must be a float (N, 3) torch tensor, got {shape}")
        if x.dtype not in (torch.float32, torch.float64):  # the vertices are refused in half precision too
            raise ValueError(f"query points must be float32 or float64, got {x.dtype}: in half precision closest "
                             f"points are millimetres off (use .float())")
        if x.device != self.device:
            raise ValueError(f"query points are on {x.device} but the body is on {self.device}; move one of them")
        return x


def _tie_tolerance(dtype: torch.dtype) -> float:
    """Relative difference of squared distances treated as a tie: a few float32 ulps (2^-19, the
    same in the warp kernel, whose fused multiply-adds round differently from torch), 1e-9 in float64."""
    return 2.0 ** -19 if dtype == torch.float32 else 1e-9


def _dot(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return (a * b).sum(dim=-1)


def _closest_on_triangles(
    x: torch.Tensor, a: torch.Tensor, b: torch.Tensor, c: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Barycentric weights (N, 3) of the closest point to x on triangles (a, b, c), and the code
    of the closest feature. Inside the triangle's prism it is the plane projection; elsewhere the
    closest point of the nearest edge segment (which covers the vertices). Each face is measured
    from the corner facing its longest edge, the widest angle, whose sine is the largest: its
    plane weights then round least (on a needle measured from its tip they were 1e-5 m off in
    float32), and FLAT is judged there, as in the face tree's leaves."""
    # the corner facing the longest edge; ties to the lower corner (argmax's first), as in the kernel
    turn = torch.stack([_dot(c - b, c - b), _dot(a - c, a - c), _dot(b - a, b - a)], dim=1).argmax(dim=1)
    once, twice = (turn == 1)[:, None], (turn == 2)[:, None]  # turned corners (b, c, a) and (c, a, b)
    bary, feature = _closest_on_turned(x, torch.where(once, b, torch.where(twice, c, a)),
                                       torch.where(once, c, torch.where(twice, a, b)),
                                       torch.where(once, a, torch.where(twice, b, c)))
    # where, not gather: its backward adds in a fixed order (fits are reproducible, evaluate.py)
    bary = torch.where(once, bary.roll(1, dims=1), torch.where(twice, bary.roll(2, dims=1), bary))
    edge, vertex = (feature >= _EDGE) & (feature < _VERTEX), feature >= _VERTEX
    feature = torch.where(edge, _EDGE + (feature - _EDGE + turn) % 3,
                          torch.where(vertex, _VERTEX + (feature - _VERTEX + turn) % 3, feature))
    return bary, feature


def _closest_on_turned(
    x: torch.Tensor, a: torch.Tensor, b: torch.Tensor, c: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """_closest_on_triangles in the corners' own order."""
    ab, ac, ap = b - a, c - a, x - a
    d00, d11, d20 = _dot(ab, ab), _dot(ac, ac), _dot(ap, ab)
    # Weights from cross products with the normal: |ab|^2 |ac|^2 - (ab.ac)^2 cancels to a few
    # bits in float32 on slivers (centimetres off at a sine of 1e-3), these do not.
    normal = torch.cross(ab, ac, dim=1)
    den = _dot(normal, normal)
    # A (nearly) degenerate face (FLAT): its plane weights would be rounding noise, its edges decide.
    flat = den <= FLAT * d00 * d11
    den = torch.where(flat, torch.ones_like(den), den)
    w1 = _dot(torch.cross(ap, ac, dim=1), normal) / den
    w2 = _dot(torch.cross(ab, ap, dim=1), normal) / den
    w0 = 1 - w1 - w2
    inside = (w0 >= 0) & (w1 >= 0) & (w2 >= 0) & ~flat

    best_bary = best_dist = best_feature = None
    zero = torch.zeros_like(w0)
    bc = c - b
    # edge k runs from corner k to corner k+1: (p, direction, |direction|^2, projection numerator)
    edges = (
        (a, ab, d00, d20),
        (b, bc, _dot(bc, bc), _dot(x - b, bc)),
        (c, a - c, _dot(ac, ac), -_dot(x - c, ac)),
    )
    for k, (start, direction, length2, numerator) in enumerate(edges):
        t = (numerator / torch.where(length2 > 0, length2, torch.ones_like(length2))).clamp(0, 1)
        dist = _dot(x - start - t[:, None] * direction, x - start - t[:, None] * direction)
        weights = [zero, zero, zero]
        weights[k], weights[(k + 1) % 3] = 1 - t, t
        bary = torch.stack(weights, dim=1)
        feature = torch.full_like(t, _EDGE + k, dtype=torch.int64)
        feature = torch.where(t <= 0, _VERTEX + k, torch.where(t >= 1, _VERTEX + (k + 1) % 3, feature))
        if best_dist is None:
            best_bary, best_dist, best_feature = bary, dist, feature
        else:
            closer = dist < best_dist
            best_bary = torch.where(closer[:, None], bary, best_bary)
            best_dist = torch.where(closer, dist, best_dist)
            best_feature = torch.where(closer, feature, best_feature)
    plane = torch.stack([w0, w1, w2], dim=1)
    bary = torch.where(inside[:, None], plane, best_bary)
    feature = torch.where(inside, torch.full_like(best_feature, _INTERIOR), best_feature)
    return bary, feature


def _edge_keys(faces: torch.Tensor, vertex_count: int) -> torch.Tensor:
    """(F, 3) an id per undirected edge k = (corner k, corner k+1)."""
    ends = faces[:, [[0, 1], [1, 2], [2, 0]]]
    return ends.min(dim=2).values * vertex_count + ends.max(dim=2).values


def _edge_ids(faces: torch.Tensor, vertex_count: int) -> tuple[torch.Tensor, int]:
    """(F*3,) an id in 0..E-1 per face corner k's edge (corner k, corner k+1), and E."""
    unique, inverse = torch.unique(_edge_keys(faces, vertex_count).reshape(-1), return_inverse=True)
    return inverse, len(unique)


def _faces_across_edges(faces: torch.Tensor, vertex_count: int) -> torch.Tensor:
    """(F, 3) the face on the other side of each edge (the face itself on a border edge; one of
    them on a non-manifold edge)."""
    keys = _edge_keys(faces, vertex_count).reshape(-1)
    order = torch.argsort(keys, stable=True)
    sorted_keys, owner = keys[order], order // 3
    across = torch.arange(len(faces), device=faces.device).repeat_interleave(3)
    pair = sorted_keys[1:] == sorted_keys[:-1]
    across[order[1:][pair]] = owner[:-1][pair]
    across[order[:-1][pair]] = owner[1:][pair]
    return across.reshape(-1, 3)


def _lowest_face(corner_keys: torch.Tensor, key_count: int, face_count: int) -> torch.Tensor:
    """(key_count,) the lowest id of the faces whose corners (F*3 keys, three per face) hold each
    key (face_count for a key none holds)."""
    lowest = torch.full((key_count,), face_count, dtype=torch.int64, device=corner_keys.device)
    ids = torch.arange(face_count, device=corner_keys.device).repeat_interleave(3)
    return lowest.scatter_reduce_(0, corner_keys, ids, reduce="amin")


def _lowest_face_per_edge(edges: tuple[torch.Tensor, int], face_count: int) -> torch.Tensor:
    """(F, 3) the lowest id of the faces on each face's edge k (two on a manifold edge, more on a
    non-manifold one); edges from _edge_ids."""
    ids, count = edges
    return _lowest_face(ids, count, face_count)[ids].reshape(-1, 3)


def _lowest_face_per_vertex(faces: torch.Tensor, vertex_count: int) -> torch.Tensor:
    """(M,) the lowest id of the faces around each vertex (len(faces) for a vertex in none)."""
    return _lowest_face(faces.reshape(-1), vertex_count, len(faces))


def _pseudo_normals(vertices: torch.Tensor, faces: torch.Tensor, edges: tuple[torch.Tensor, int]):
    """Unit face normals (F, 3), edge normals (F, 3 edges, 3) summing the faces that share the
    edge (edges from _edge_ids), and angle-weighted vertex normals (M, 3) (Baerentzen & Aanaes'
    pseudo-normals)."""
    tri = vertices[faces]  # (F, 3, 3)
    face_normals = F.normalize(torch.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0], dim=1), dim=1)
    ids, count = edges
    edge_sum = torch.zeros(count, 3, dtype=vertices.dtype, device=vertices.device)
    edge_sum.index_add_(0, ids, face_normals.repeat_interleave(3, dim=0))
    edge_normals = F.normalize(edge_sum[ids], dim=1).reshape(-1, 3, 3)
    angles = []
    for k in range(3):
        u = tri[:, (k + 1) % 3] - tri[:, k]
        v = tri[:, (k + 2) % 3] - tri[:, k]
        angles.append(torch.atan2(torch.cross(u, v, dim=1).norm(dim=1), _dot(u, v)))
    weighted = torch.stack(angles, dim=1)[..., None] * face_normals[:, None]  # (F, 3, 3)
    vertex_normals = torch.zeros_like(vertices)
    vertex_normals.index_add_(0, faces.reshape(-1), weighted.reshape(-1, 3))
    return face_normals, edge_normals, F.normalize(vertex_normals, dim=1)


@functools.lru_cache(maxsize=1)
def _warp_kernels():
    """warp and its kernels, compiled once per process (cached on disk by warp)."""
    from .warp_runtime import KERNEL_OPTIONS, load_warp

    wp = load_warp()
    node_type, tree_closest_face = warp_types()

    # The float32 no-gradient path of BodyQuery.local_coords in one pass per point. It follows
    # _closest_on_triangles, BodyQuery._refine and the sign/direction of local_coords step by step
    # (tests/core/test_query.py compares the two paths).
    @wp.func
    def edge_closest(x: wp.vec3, start: wp.vec3, direction: wp.vec3, length2: float, numerator: float):
        if length2 <= 0.0:
            length2 = 1.0
        t = wp.clamp(numerator / length2, 0.0, 1.0)
        gap = x - start - t * direction
        return t, wp.dot(gap, gap)

    @wp.func
    def closest_on_turned(x: wp.vec3, a: wp.vec3, b: wp.vec3, c: wp.vec3):
        ab = b - a
        ac = c - a
        ap = x - a
        d00 = wp.dot(ab, ab)
        d11 = wp.dot(ac, ac)
        d20 = wp.dot(ap, ab)
        normal = wp.cross(ab, ac)
        den = wp.dot(normal, normal)
        flat = den <= FLAT * d00 * d11
        if flat:
            den = 1.0
        w1 = wp.dot(wp.cross(ap, ac), normal) / den
        w2 = wp.dot(wp.cross(ab, ap), normal) / den
        w0 = 1.0 - w1 - w2
        if w0 >= 0.0 and w1 >= 0.0 and w2 >= 0.0 and not flat:
            return wp.vec3(w0, w1, w2), 0
        bc = c - b
        t0, best = edge_closest(x, a, ab, d00, d20)
        bary = wp.vec3(1.0 - t0, t0, 0.0)
        feature = 1
        if t0 <= 0.0:
            feature = 4
        elif t0 >= 1.0:
            feature = 5
        t1, dist1 = edge_closest(x, b, bc, wp.dot(bc, bc), wp.dot(x - b, bc))
        if dist1 < best:
            best = dist1
            bary = wp.vec3(0.0, 1.0 - t1, t1)
            feature = 2
            if t1 <= 0.0:
                feature = 5
            elif t1 >= 1.0:
                feature = 6
        t2, dist2 = edge_closest(x, c, a - c, d11, -wp.dot(x - c, ac))
        if dist2 < best:
            bary = wp.vec3(t2, 0.0, 1.0 - t2)
            feature = 3
            if t2 <= 0.0:
                feature = 6
            elif t2 >= 1.0:
                feature = 4
        return bary, feature

    @wp.func
    def closest_on_triangle(x: wp.vec3, a: wp.vec3, b: wp.vec3, c: wp.vec3):
        # from the corner facing the longest edge, as _closest_on_triangles
        bc2 = wp.dot(c - b, c - b)
        ca2 = wp.dot(a - c, a - c)
        ab2 = wp.dot(b - a, b - a)
        turn = int(0)
        if ca2 > bc2 and ca2 >= ab2:
            turn = 1
        elif ab2 > bc2 and ab2 > ca2:
            turn = 2
        first = a
        second = b
        third = c
        if turn == 1:
            first = b
            second = c
            third = a
        elif turn == 2:
            first = c
            second = a
            third = b
        turned, feature = closest_on_turned(x, first, second, third)  # one copy of it in the kernel
        bary = turned
        if turn == 1:
            bary = wp.vec3(turned[2], turned[0], turned[1])
        elif turn == 2:
            bary = wp.vec3(turned[1], turned[2], turned[0])
        if feature >= 4:
            feature = 4 + (feature - 4 + turn) % 3
        elif feature >= 1:
            feature = 1 + (feature - 1 + turn) % 3
        return bary, feature

    @wp.func
    def squared_gap(x: wp.vec3, vertices: wp.array(dtype=wp.vec3), tri: wp.vec3i, bary: wp.vec3):
        gap = x - (bary[0] * vertices[tri[0]] + bary[1] * vertices[tri[1]] + bary[2] * vertices[tri[2]])
        return wp.dot(gap, gap)

    @wp.kernel(**KERNEL_OPTIONS)
    def local_coords(nodes: wp.array(dtype=node_type), first_leaf: int, slot_faces: wp.array(dtype=wp.int32),
                     leaf_rows: wp.array(dtype=wp.vec4), points: wp.array(dtype=wp.vec3), vertices: wp.array(dtype=wp.vec3),
                     triangles: wp.array(dtype=wp.vec3i), across: wp.array(dtype=wp.vec3i),
                     edge_faces: wp.array(dtype=wp.vec3i), vertex_faces: wp.array(dtype=wp.int32),
                     face_normals: wp.array(dtype=wp.vec3), edge_normals: wp.array2d(dtype=wp.vec3),
                     vertex_normals: wp.array(dtype=wp.vec3), faces: wp.array(dtype=wp.int32),
                     barys: wp.array(dtype=wp.vec3), distances: wp.array(dtype=float),
                     directions: wp.array(dtype=wp.vec3), closests: wp.array(dtype=wp.vec3)):
        i = wp.tid()
        x = points[i]
        face, best = tree_closest_face(x, nodes, first_leaf, slot_faces, leaf_rows)
        if face < 0:
            faces[i] = -1
            return
        tri = triangles[face]
        bary, feature = closest_on_triangle(x, vertices[tri[0]], vertices[tri[1]], vertices[tri[2]])
        # Closest point on (or within float32 noise of) the face's border: check the neighbours,
        # each measured by its closest point as the face itself is here and in _refine (the tree's
        # four-lane distances round otherwise).
        if wp.min(wp.min(bary[0], bary[1]), bary[2]) < 1.0e-5:
            winner = face
            best = squared_gap(x, vertices, tri, bary)
            neighbours = across[face]
            for k in range(3):
                other = neighbours[k]
                t = triangles[other]
                other_bary, other_feature = closest_on_triangle(x, vertices[t[0]], vertices[t[1]], vertices[t[2]])
                squared = squared_gap(x, vertices, t, other_bary)
                # ties (within _tie_tolerance) go to the lowest face id, as in BodyQuery._refine
                tie = squared <= best * (1.0 + 1.9073486e-6) + 1.0e-20 and best <= squared * (1.0 + 1.9073486e-6) + 1.0e-20
                if (tie and other < winner) or (not tie and squared < best):
                    winner = other
                best = wp.min(best, squared)
            if winner != face:
                face = winner
                tri = triangles[face]
                bary, feature = closest_on_triangle(x, vertices[tri[0]], vertices[tri[1]], vertices[tri[2]])
        # The face for a closest point on an edge or a vertex, as BodyQuery._canonical_faces.
        if feature >= 1:
            other = face
            if feature >= 4:
                other = vertex_faces[tri[feature - 4]]
            else:
                other = edge_faces[face][feature - 1]
            if other != face:
                face = other
                tri = triangles[face]
                bary, feature = closest_on_triangle(x, vertices[tri[0]], vertices[tri[1]], vertices[tri[2]])
        closest = bary[0] * vertices[tri[0]] + bary[1] * vertices[tri[1]] + bary[2] * vertices[tri[2]]
        offset = x - closest
        normal = face_normals[face]
        if feature >= 4:
            normal = vertex_normals[tri[feature - 4]]
        elif feature >= 1:
            normal = edge_normals[face, feature - 1]
        distance = wp.length(offset)
        if wp.dot(offset, normal) < 0.0:
            distance = -distance
        faces[i] = face
        barys[i] = bary
        distances[i] = distance
        directions[i] = -offset / wp.max(wp.length(offset), 1.0e-6)
        closests[i] = closest

    @wp.kernel(**KERNEL_OPTIONS)
    def closest_face(nodes: wp.array(dtype=node_type), first_leaf: int, slot_faces: wp.array(dtype=wp.int32),
                     leaf_rows: wp.array(dtype=wp.vec4), points: wp.array(dtype=wp.vec3),
                     vertices: wp.array(dtype=wp.vec3), triangles: wp.array(dtype=wp.vec3i),
                     faces: wp.array(dtype=wp.int32), border: wp.array(dtype=wp.uint8)):
        i = wp.tid()
        x = points[i]
        face, best = tree_closest_face(x, nodes, first_leaf, slot_faces, leaf_rows)
        faces[i] = face
        # Closest point on (or within float32 noise of) the face's border: refine this one.
        border[i] = wp.uint8(0)
        if face >= 0:
            tri = triangles[face]
            bary, feature = closest_on_triangle(x, vertices[tri[0]], vertices[tri[1]], vertices[tri[2]])
            if wp.min(wp.min(bary[0], bary[1]), bary[2]) < 1.0e-5:
                border[i] = wp.uint8(1)

    return wp, closest_face, local_coords


class _WarpFinder:
    """warp-lang kernels over the project's face tree (core/face_tree.py). On CPU warp runs one
    launch on one thread, so the points are split over threads (warp releases the GIL); on CUDA
    one launch on the device."""

    def __init__(self, vertices: torch.Tensor, faces: torch.Tensor):
        wp, self._closest_face, self._local_coords = _warp_kernels()
        self._wp = wp
        self._device = "cpu" if vertices.device.type == "cpu" else f"cuda:{vertices.device.index or 0}"
        tree = build_face_tree(vertices, faces)
        node_type = warp_types()[0]
        self._tree = [wp.from_torch(tree.nodes, dtype=node_type), tree.first_leaf,
                      wp.from_torch(tree.slot_faces), wp.from_torch(tree.leaf_rows, dtype=wp.vec4)]

    def find(self, x: torch.Tensor, body: "BodyQuery") -> tuple[torch.Tensor, torch.Tensor]:
        """Face ids and border flags (see BodyQuery._refine) of x against body (the one built on)."""
        points = x.float().contiguous()
        out = torch.empty(len(points), dtype=torch.int32, device=x.device)
        border = torch.empty(len(points), dtype=torch.uint8, device=x.device)
        wp = self._wp
        vertices = body.vertices.detach().float().contiguous()  # no copy for a float32 body
        shared = [wp.from_torch(vertices, dtype=wp.vec3), wp.from_torch(body._faces32, dtype=wp.vec3i)]
        self._launch(self._closest_face, points, shared, [out, border])
        return _checked_faces(out.long(), points), border.bool()

    def local(self, x: torch.Tensor, body: "BodyQuery") -> tuple[torch.Tensor, ...]:
        """Float32 (face, bary, d, n, closest) of BodyQuery.local_coords, computed in the kernel."""
        wp = self._wp
        order = spatial_order(x) if self._device == "cpu" and len(x) >= SPATIAL_ORDER_FROM else None
        points = (x if order is None else x.index_select(0, order)).contiguous()
        n = len(points)
        f32 = {"dtype": torch.float32, "device": x.device}  # not the default dtype, which a caller may have changed
        outs = [torch.empty(n, dtype=torch.int32, device=x.device), torch.empty(n, 3, **f32), torch.empty(n, **f32),
                torch.empty(n, 3, **f32), torch.empty(n, 3, **f32)]
        # detached: warp gives a tensor that requires grad a zero .grad, which an optimiser would then step
        shared = [wp.from_torch(body.vertices.detach().contiguous(), dtype=wp.vec3),
                  wp.from_torch(body._faces32, dtype=wp.vec3i), wp.from_torch(body._across32, dtype=wp.vec3i),
                  wp.from_torch(body._edge_face32, dtype=wp.vec3i), wp.from_torch(body._vertex_face32),
                  *(wp.from_torch(normals.float().contiguous(), dtype=wp.vec3)
                    for normals in (body._face_normals, body._edge_normals, body._vertex_normals))]
        results = self._launch(self._local_coords, points, shared, outs, order)
        results[0] = _checked_faces(results[0].long(), x)
        return tuple(results)

    def _launch(self, kernel, points: torch.Tensor, shared: list, outs: list[torch.Tensor],
                order: torch.Tensor | None = None) -> list[torch.Tensor]:
        """kernel(*tree, points, *shared, *outs) over the points, split over CPU threads; the
        outs, or with `order` (points = x[order]; CPU only, where a launch has run when it returns)
        new tensors with the rows back in x's order, each thread putting back its own rows."""
        results = outs if order is None else [torch.empty_like(out) for out in outs]
        wp = self._wp

        def wrap(value: torch.Tensor):
            if value.dim() == 2 and value.shape[1] == 3 and value.is_floating_point():
                return wp.from_torch(value, dtype=wp.vec3)
            return wp.from_torch(value)

        def launch(lo: int, hi: int) -> None:
            inputs = [*self._tree, wrap(points[lo:hi]), *shared, *(wrap(out[lo:hi]) for out in outs)]
            wp.launch(kernel, dim=hi - lo, inputs=inputs, device=self._device)
            if order is not None:
                for result, out in zip(results, outs):
                    result.index_copy_(0, order[lo:hi], out[lo:hi])

        if self._device == "cpu":
            split_over_threads(launch, len(points))
        else:
            launch(0, len(points))
        wp.synchronize_device(self._device)
        return results


def spatial_order(x: torch.Tensor, cell: float = 0.02) -> torch.Tensor:
    """A permutation that visits the points cell by cell: neighbouring queries then walk the same
    BVH nodes, which the CPU caches keep (about 25 % faster on 1M points on the Anny body here;
    core.scan.distance sorts its big batches too). Cells grow past
    `cell` where the points span more than 1000 of them, so the keys fit in int32 (24 ms for 1M
    points instead of 40 with int64 keys)."""
    low, high = torch.aminmax(x, dim=0)
    cell = max(cell, float((high - low).max()) / 1000)
    cells = ((x - low) / cell).int()  # 0 to 1000 along each axis
    return torch.argsort((cells[:, 0] * 1001 + cells[:, 1]) * 1001 + cells[:, 2])


class _FcpwFinder:
    """fcpw's CPU BVH (multithreaded inside one call); the measured alternative."""

    def __init__(self, vertices: torch.Tensor, faces: torch.Tensor):
        import fcpw

        self._fcpw = fcpw
        self._scene = fcpw.scene_3D()
        self._scene.set_object_count(1)
        self._scene.set_object_vertices(np.asfortranarray(vertices.cpu().numpy(), dtype=np.float32), 0)
        self._scene.set_object_triangles(np.asfortranarray(faces.cpu().numpy(), dtype=np.int32), 0)
        self._scene.build(fcpw.aggregate_type.bvh_overlap_surface_area, True)

    def find(self, x: torch.Tensor, body: "BodyQuery") -> tuple[torch.Tensor, None]:
        """Face ids (of the body built on); the border flags are left to BodyQuery._refine."""
        points = np.asfortranarray(x.cpu().numpy(), dtype=np.float32)
        hits = self._fcpw.interaction_3D_list()
        self._scene.find_closest_points(points, np.full(len(points), np.inf, dtype=np.float32), hits)
        faces = np.fromiter((hit.primitive_index for hit in hits), dtype=np.int64, count=len(points))
        return _checked_faces(torch.from_numpy(faces), x), None


def _checked_faces(faces: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """faces, refused where -1: the tree's walk starts from a squared distance of 1e30."""
    if (faces < 0).any():
        bad = points[faces < 0]
        finite = torch.isfinite(bad).all(dim=1)
        if not finite.all():
            raise ValueError(f"Query point {bad[~finite][0].tolist()} has non-finite coordinates: no closest face")
        raise ValueError(f"Query point {bad[0].tolist()} is more than 1e15 m from every face of the body: "
                         "no closest face; check the points' units and transform")
    return faces
