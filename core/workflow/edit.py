"""Codebook edits (paper Sec. 3.4): swap rows between avatars, sample from the PCA statistics,
repose. All are pure functions: inputs are never modified, results are new arrays."""
from __future__ import annotations

import copy

import numpy as np
import torch

from ..model import NeuralAvatar
from ..train.pca import PCAStats


def _as_torch(array, name: str) -> torch.Tensor:
    if array is None:
        raise ValueError(f"{name} codebook is missing")
    tensor = torch.as_tensor(array).detach()  # an avatar's codebook Parameters: the results carry no graph
    if tensor.dim() != 2 or not tensor.is_floating_point():
        raise ValueError(f"{name} codebook must be a float (M, F) array, got {tuple(tensor.shape)} {tensor.dtype}")
    return tensor


def _like(result: torch.Tensor, template):
    """Give the result back in the caller's kind: numpy for numpy, torch for torch."""
    return result.numpy() if isinstance(template, np.ndarray) else result


def ring_distances(vertex_ids: np.ndarray, faces: np.ndarray, vertex_count: int, rings: int) -> np.ndarray:
    """(M,) int: 0 on the vertex set, k for vertices k edges away (k <= rings), -1 beyond."""
    from scipy.sparse import coo_matrix

    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    adjacency = coo_matrix((np.ones(len(edges), bool), (edges[:, 0], edges[:, 1])),
                           shape=(vertex_count, vertex_count)).tocsr()
    adjacency = adjacency + adjacency.T
    distance = np.full(vertex_count, -1, np.int64)
    frontier = np.zeros(vertex_count, bool)
    frontier[vertex_ids] = True
    distance[frontier] = 0
    for ring in range(1, rings + 1):
        reached = (adjacency @ frontier.astype(np.float32)) > 0
        frontier = reached & (distance < 0)
        distance[frontier] = ring
    return distance


def feather_weights(vertex_ids, vertex_count: int, rings: int = 0, faces=None) -> np.ndarray:
    """(M,) blend weights of the source: 1 on the set, a cosine fall-off over `rings` rings of
    neighbours (1 > w > 0), 0 beyond."""
    vertex_ids = _vertex_set(vertex_ids, vertex_count)
    if rings < 0:
        raise ValueError(f"feather_rings must be >= 0, got {rings}")
    weights = np.zeros(vertex_count)
    weights[vertex_ids] = 1.0
    if rings == 0:
        return weights
    if faces is None:
        raise ValueError("feathering needs the body's faces (faces=...) to find neighbour rings")
    faces = np.asarray(faces, np.int64)
    if faces.ndim != 2 or faces.shape[1] != 3 or not len(faces) or faces.min() < 0 or faces.max() >= vertex_count:
        raise ValueError(f"feathering: faces must be a non-empty (F, 3) array of ids of the codebooks' {vertex_count} "
                         f"vertices (the body's query faces), got shape {faces.shape}")
    distance = ring_distances(vertex_ids, faces, vertex_count, rings)
    ring = distance > 0
    weights[ring] = 0.5 * (1 + np.cos(np.pi * distance[ring] / (rings + 1)))
    return weights


def _vertex_set(vertex_ids, vertex_count: int) -> np.ndarray:
    if np.asarray(vertex_ids).dtype == bool:  # as int64 a mask would be the ids 0 and 1
        raise ValueError("vertex_ids are ids, not a mask: pass np.flatnonzero(mask)")
    given = np.asarray(vertex_ids)
    if given.size and not np.issubdtype(given.dtype, np.integer):  # as int64, 1.7 would be vertex 1
        raise ValueError(f"vertex ids must be integers, got {given.dtype} values")
    ids = np.unique(given.astype(np.int64).reshape(-1))
    if len(ids) == 0:
        raise ValueError("the vertex set is empty: select some body vertices (or a vertex group) first")
    if ids[0] < 0 or ids[-1] >= vertex_count:
        raise ValueError(f"vertex ids must be in 0..{vertex_count - 1}, got {ids[0]}..{ids[-1]}")
    return ids


def swap(dst_geometry, dst_texture, src_geometry, src_texture, vertex_ids, geometry: bool = True,
         texture: bool = True, feather_rings: int = 0, faces=None):
    """Copy the rows of `vertex_ids` from the source codebooks into (copies of) the destination
    ones: geometry and/or texture. With feather_rings > 0 the rows of the next rings of
    neighbours (through `faces`) blend from source to destination, to hide the seam. Arrays are
    (M, F), numpy or torch; returns (geometry, texture) of the destination's kind."""
    if not (geometry or texture):
        raise ValueError("swap: nothing to copy (geometry and texture both off)")
    pairs = []
    for name, dst, src in (("geometry", dst_geometry, src_geometry), ("texture", dst_texture, src_texture)):
        d, s = _as_torch(dst, f"destination {name}"), _as_torch(src, f"source {name}")
        if d.shape != s.shape:
            raise ValueError(f"{name} codebooks differ in shape: destination {tuple(d.shape)}, source {tuple(s.shape)}")
        pairs.append((d, s))
    count = pairs[0][0].shape[0]
    if pairs[1][0].shape[0] != count:
        raise ValueError(f"geometry ({count} rows) and texture ({pairs[1][0].shape[0]} rows) codebooks differ")
    weights = feather_weights(vertex_ids, count, feather_rings, faces)
    touched = np.flatnonzero(weights > 0)
    results = []
    for (dst, src), wanted in zip(pairs, (geometry, texture)):
        out = dst.clone()
        if wanted:
            w = torch.as_tensor(weights[touched], dtype=dst.dtype, device=dst.device)[:, None]
            rows = torch.as_tensor(touched, device=dst.device)
            source = src.to(dst.device, dst.dtype)[rows]
            # w == 1 rows copy the source exactly (no rounding through the blend)
            out[rows] = torch.where(w == 1, source, dst[rows] + w * (source - dst[rows]))
        results.append(out)
    return _like(results[0], dst_geometry), _like(results[1], dst_texture)


def pca_stats(checkpoint, kind: str) -> PCAStats:
    """The checkpoint's PCA statistics of one codebook kind ("geometry" or "texture")."""
    keys = [f"{kind}_{name}" for name in ("mean", "basis", "std")]
    missing = [k for k in keys if k not in checkpoint.pca]
    if missing:
        raise ValueError(f"the checkpoint has no PCA statistics ({', '.join(missing)}): it was trained on fewer "
                         f"than 2 subjects, so there is nothing to sample (or it was imported from an official .pth "
                         f"before imports computed them: import it again); start from a dictionary entry instead")
    return PCAStats(*(checkpoint.pca[k].float() for k in keys))


def sample_codebooks(checkpoint, seed_geometry: int, seed_texture: int, scale: float = 1.0):
    """A random avatar: geometry and texture codebooks (M, F) float32 torch drawn independently
    from the checkpoint's PCA Gaussians (paper Sec. 3.2), each from its own seed; scale < 1
    stays closer to the mean. Each kind draws from its own stream (2 seed, 2 seed + 1), so equal
    seeds do not give the two the same whitened coordinates."""
    if not 0 <= scale < float("inf"):  # NaN fails too
        raise ValueError(f"sample scale must be a finite number >= 0 (1: the PCA spread), got {scale}")
    out = []
    for stream, (kind, seed) in enumerate((("geometry", seed_geometry), ("texture", seed_texture))):
        generator = torch.Generator().manual_seed(2 * int(seed) + stream)
        out.append(pca_stats(checkpoint, kind).sample(1, generator, scale)[0])
    return out[0], out[1]


def repose(avatar, body_vertices=None, *, body=None, shape=None, rotations=None, translations=None):
    """The same codebooks on a differently posed body: give the posed vertices (M, 3), or a
    body model with shape parameters and bone rotations (J, 3, 3) (+ translations (J, 3)).
    Returns a new NeuralAvatar with copies of the codebooks and decoders: casting, moving or
    training either avatar leaves the other as it is."""
    if body_vertices is None:
        if body is None:
            raise ValueError("repose: give body_vertices, or body= with shape/rotations")
        rest = body.rest(shape)
        # One pose: (J, 3, 3) and (J, 3), made a batch of one for body.pose
        for name, value, ndim, shape_text in (("rotations", rotations, 3, "(J, 3, 3)"),
                                              ("translations", translations, 2, "(J, 3)")):
            if value is not None and np.ndim(value) != ndim:
                raise ValueError(f"repose: {name} are one pose, {shape_text}, got shape {tuple(np.shape(value))}; "
                                 f"repose each pose of a batch on its own")
        if rotations is not None:
            rotations = torch.as_tensor(rotations, dtype=torch.float64)[None]
        if translations is not None:
            translations = torch.as_tensor(translations, dtype=torch.float64)[None]
        body_vertices = body.pose(rest, rotations, translations)[0]
    body_vertices = torch.as_tensor(body_vertices)
    if tuple(body_vertices.shape) != tuple(avatar.body_vertices.shape):
        raise ValueError(f"the posed body has shape {tuple(body_vertices.shape)} but the avatar's body is "
                         f"{tuple(avatar.body_vertices.shape)}: repose needs the same body topology")
    # the decoders copied (~100k weights each): shared, `.double()` on one broke the other
    return NeuralAvatar(body_vertices.to(avatar.body_vertices), avatar.faces, avatar.geometry_codebook.detach(),
                        avatar.texture_codebook.detach(), copy.deepcopy(avatar.sdf_decoder),
                        copy.deepcopy(avatar.rgb_decoder), memory_budget=avatar.memory_budget, backend=avatar.backend)
