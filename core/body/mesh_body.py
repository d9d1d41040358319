"""Any rigged, fixed-topology mesh as a body model (the paper needs nothing more): vertices,
triangles, skin weights and a bone hierarchy with rest matrices. No shape parameters."""
from __future__ import annotations

import os
from typing import Mapping, Sequence

import numpy as np

from .base import BodyModel, RestPose, bone_display_lengths, read_npz, regions_from_weights, sparse_skin

NPZ_KEYS = ("vertices", "faces", "weights", "bone_names", "bone_parents", "bone_matrices")


class MeshBody(BodyModel):
    kind = "mesh"

    def __init__(
        self,
        vertices: np.ndarray,
        faces: np.ndarray,
        weights: np.ndarray,
        bone_names: Sequence[str],
        bone_parents: Sequence[int],
        bone_matrices: np.ndarray,
        bone_parts: Sequence[str] | None = None,
    ):
        """vertices (M, 3); faces (F, 3); weights (M, J) dense skin weights; bone_parents (J,)
        with -1 for roots, parents before children; bone_matrices (J, 4, 4) world-from-bone rest
        matrices. bone_parts (J,) names each bone's base.FINE_PARTS part for the standard regions;
        without it each bone's dominant vertices form a region named after the bone."""
        self._vertices = np.asarray(vertices, dtype=np.float64)
        count = len(self._vertices)
        if self._vertices.ndim != 2 or self._vertices.shape[1] != 3:
            raise ValueError(f"vertices must be (M, 3), got {self._vertices.shape}")
        self.faces = np.asarray(faces, dtype=np.int64)
        if self.faces.ndim != 2 or self.faces.shape[1] != 3 or self.faces.min() < 0 or self.faces.max() >= count:
            raise ValueError(f"faces must be (F, 3) triangles indexing 0..{count - 1}")
        self.bone_names = [str(name) for name in bone_names]
        joints = len(self.bone_names)
        self.bone_parents = np.asarray(bone_parents, dtype=np.int64)
        if self.bone_parents.shape != (joints,) or any(
            not -1 <= p < j for j, p in enumerate(self.bone_parents)
        ):
            raise ValueError("bone_parents must give, for each bone, -1 or the index of an earlier bone")
        self._matrices = np.asarray(bone_matrices, dtype=np.float64)
        if self._matrices.shape != (joints, 4, 4):
            raise ValueError(f"bone_matrices must be ({joints}, 4, 4), got {self._matrices.shape}")
        weights = np.asarray(weights, dtype=np.float64)
        if weights.shape != (count, joints):
            raise ValueError(f"weights must be ({count}, {joints}) (vertices x bones), got {weights.shape}")
        self.skin_indices, self.skin_weights = sparse_skin(weights)
        if bone_parts is not None:
            self.regions = regions_from_weights(self.skin_indices, self.skin_weights, list(bone_parts))
        else:
            dominant = self.skin_indices[:, 0]
            self.regions = {name: np.flatnonzero(dominant == j) for j, name in enumerate(self.bone_names)}

    @classmethod
    def from_npz(cls, path: str | os.PathLike) -> "MeshBody":
        """A body saved with keys NPZ_KEYS (+ optional bone_parts)."""
        arrays = read_npz(path, NPZ_KEYS, optional=("bone_parts",), what="mesh-body")
        return cls(*(arrays[key] for key in NPZ_KEYS), bone_parts=arrays.get("bone_parts"))

    def rest(self, shape: Mapping[str, float] | None = None) -> RestPose:
        self.check_shape(shape)
        return RestPose(self._vertices.copy(), self._matrices.copy(), bone_display_lengths(self._matrices, self.bone_parents))
