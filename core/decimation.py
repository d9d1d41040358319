"""Quadric decimation (fast-simplification) that keeps a closed surface closed: generated scans
and the extracted surface before its UV atlas."""
from __future__ import annotations

import numpy as np

from .scan.io import OBJ_DECIMALS, edge_face_counts, weld_indices, without_fins, without_unused_vertices
from .trimesh_loader import load_trimesh

AGGRESSIVENESS = (7, 5, 3, 6, 4)  # fast-simplification's default first, then others that fold elsewhere


def closed_decimation(vertices: np.ndarray, faces: np.ndarray, target_faces: int, keep_radius: float,
                      aggressiveness: tuple[float, ...] = AGGRESSIVENESS, largest_piece: bool = True
                      ) -> tuple[np.ndarray, np.ndarray] | None:
    """A closed mesh of about target_faces faces from a closed one, or None. Quadric decimation
    now and then folds a pair of triangles; each setting of `aggressiveness` is tried in turn.
    Where two sheets nearly touch (fingers, hands on a skirt) every setting glues them along
    edges of 4 faces: then the faces within keep_radius of those edges are kept as they are and
    only the rest is decimated. largest_piece: keep only the largest connected piece (see tidied)."""
    if (edge_face_counts(faces)[1] != 2).any():  # open already: no setting closes it (6 tries for nothing)
        return None
    folds = []
    for setting in aggressiveness:
        reduced = decimated(vertices, faces, target_faces, setting, largest_piece)
        if closed(*reduced):
            return reduced
        folds.append(_folded_points(*reduced))
    folds = np.concatenate(folds)
    for _ in range(4):  # new folds can appear next to the kept faces: keep those too
        reduced = _decimate_around(vertices, faces, folds, keep_radius, target_faces, largest_piece) \
            if len(folds) else None
        if reduced is None:
            return None
        if closed(*reduced):
            return reduced
        folds = np.concatenate([folds, _folded_points(*reduced)])
    return None


def tidied(vertices: np.ndarray, faces: np.ndarray, largest_piece: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """The largest piece (every piece without `largest_piece`), without fins, with the vertices a
    file writes at one position (OBJ's 6 decimals) merged and the faces that collapses dropped:
    where the surface passes through a grid point, marching cubes puts several vertices there,
    whose needles read as degenerate."""
    kept, merged = weld_indices(np.round(vertices, OBJ_DECIMALS))
    faces = merged[faces]
    faces = faces[(faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 2] != faces[:, 0])]
    faces = without_fins(faces)
    return _largest_piece(vertices[kept], faces) if largest_piece else without_unused_vertices(vertices[kept], faces)


def closed(vertices: np.ndarray, faces: np.ndarray) -> bool:
    trimesh = load_trimesh()

    mesh = trimesh.Trimesh(vertices, faces, process=False)
    return bool(mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0)


def decimated(vertices: np.ndarray, faces: np.ndarray, target_faces: int,
              aggressiveness: float = AGGRESSIVENESS[0], largest_piece: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """One quadric decimation to about target_faces, tidied; closed or not."""
    import fast_simplification

    reduced_v, reduced_f = fast_simplification.simplify(
        vertices.astype(np.float32), faces.astype(np.int32), target_reduction=1.0 - target_faces / len(faces),
        agg=aggressiveness)
    return tidied(reduced_v.astype(np.float64), reduced_f.astype(np.int64), largest_piece)


def _folded_points(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """The vertices of edges that do not have exactly two faces."""
    edges, counts = edge_face_counts(faces)
    return vertices[np.unique(edges[counts != 2])]


def _decimate_around(vertices: np.ndarray, faces: np.ndarray, folds: np.ndarray, radius: float,
                     target_faces: int, largest_piece: bool) -> tuple[np.ndarray, np.ndarray] | None:
    """~target_faces faces: the faces within `radius` of `folds` as they are, the rest decimated with
    its border fixed and joined back on. None when that would keep more than half the target."""
    import fast_simplification
    from scipy.spatial import cKDTree

    kept = (cKDTree(folds).query(vertices, distance_upper_bound=radius)[0] < np.inf)[faces].any(axis=1)
    if kept.sum() > target_faces / 2:
        return None
    rest_v, rest_f = without_unused_vertices(vertices, faces[~kept])
    reduced_v, reduced_f = fast_simplification.simplify(
        rest_v.astype(np.float32), rest_f.astype(np.int32), target_count=target_faces - int(kept.sum()),
        preserve_border=True)
    # Border vertices never move: find the kept faces' outer vertices in the result by position.
    position = {p.tobytes(): i for i, p in enumerate(reduced_v)}
    exact = vertices.astype(np.float32).astype(np.float64)
    kept_ids = np.unique(faces[kept])
    border = np.isin(kept_ids, faces[~kept])
    index = np.full(len(vertices), -1)
    index[kept_ids[border]] = [position.get(p.tobytes(), -1) for p in exact[kept_ids[border]]]
    if (index[kept_ids[border]] < 0).any():
        return None
    inner = kept_ids[~border]
    index[inner] = len(reduced_v) + np.arange(len(inner))
    return tidied(np.concatenate([reduced_v, exact[inner]]),
                  np.concatenate([reduced_f.astype(np.int64), index[faces[kept]]]), largest_piece)


def _largest_piece(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Keep the biggest connected surface (drops air pockets under loose cloth and specks)."""
    trimesh = load_trimesh()

    labels = trimesh.graph.connected_component_labels(trimesh.graph.face_adjacency(faces), node_count=len(faces))
    return without_unused_vertices(vertices, faces[labels == np.bincount(labels).argmax()])
