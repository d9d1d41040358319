"""Any rigged, fixed-topology mesh as a body model (the paper needs nothing more): vertices,
triangles, skin weights and a bone hierarchy with rest matrices. No shape parameters."""
from __future__ import annotations

import os
from typing import Mapping, Sequence

import numpy as np

from ..scan.io import signed_volume
from .base import (FINE_PARTS, BodyModel, RestPose, bone_display_lengths, checked_array, checked_faces, checked_parents,
                   read_npz, regions_from_weights, sparse_skin)

NPZ_KEYS = ("vertices", "faces", "weights", "bone_names", "bone_parents", "bone_matrices")


def _names(name: str, values) -> list[str]:
    """One str per entry of a 1-D sequence; a plain string is refused, not split into characters.
    Bytes (an .npz written with dtype S, as Python 2 era tools do) are read as UTF-8."""
    if np.ndim(values) != 1:
        raise ValueError(f"{name} must be a sequence of names, one per bone, got {values!r}")
    return [value.decode() if isinstance(value, bytes) else str(value) for value in values]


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
        """vertices (M, 3); faces (F, 3) integer triangles; weights (M, J) dense skin weights;
        bone_names (J,) distinct; bone_parents (J,) with -1 for roots, parents before children;
        bone_matrices (J, 4, 4) rigid world-from-bone rest matrices; faces wound outward. bone_parts (J,) names
        each bone's base.FINE_PARTS part for the standard regions; without it each bone's
        dominant vertices form a region named after the bone. Anything else is a ValueError."""
        self._vertices = checked_array("vertices", vertices, ("M", 3))
        count = len(self._vertices)
        self.faces = checked_faces("faces", faces, count)
        self.bone_names = _names("bone_names", bone_names)
        joints = len(self.bone_names)
        repeated = sorted({name for name in self.bone_names if self.bone_names.count(name) > 1})
        if repeated:
            raise ValueError(f"bone_names must be distinct; {repeated} appear more than once")
        self.bone_parents = checked_parents("bone_parents", bone_parents, joints)
        self._matrices = checked_array("bone_matrices", bone_matrices, (joints, 4, 4))
        # A bone's rest frame is a rotation and a position, as Blender's edit bones hold it: scale
        # or shear would stretch the skin under a pure rotation, a mirror turn it the wrong way.
        linear = self._matrices[:, :3, :3]
        rigid = (np.abs(linear @ linear.transpose(0, 2, 1) - np.eye(3)).max(axis=(1, 2)) < 1e-5) & \
            (np.linalg.det(linear) > 0)
        bad = ~rigid | (np.abs(self._matrices[:, 3] - [0, 0, 0, 1]).max(axis=1) > 1e-6)
        if bad.any():
            raise ValueError(f"bone_matrices must be rigid rest frames (a rotation, no scale, shear or mirror, and a "
                             f"position; last row 0 0 0 1); those of bone(s) "
                             f"{[self.bone_names[j] for j in np.flatnonzero(bad)][:5]} are not: apply the scale of "
                             f"the rig before exporting it")
        volume = signed_volume(self._vertices, self.faces)
        if volume < 0:  # the sign of every distance to the body would flip
            raise ValueError(f"faces are wound inward (the mesh encloses {volume:.3g} m^3, a negative volume): flip "
                             f"them (Blender: Mesh > Normals > Flip, or Recalculate Outside) before exporting")
        self.skin_indices, self.skin_weights = sparse_skin(weights, (count, joints))
        if bone_parts is not None:
            parts = _names("bone_parts", bone_parts)
            unknown = sorted(set(parts) - set(FINE_PARTS))
            if len(parts) != joints or unknown:  # else the regions would not partition the vertices
                raise ValueError(f"bone_parts must give each of the {joints} bones one of {list(FINE_PARTS)}; "
                                 f"got {len(parts)} entries" + (f", unknown {unknown}" if unknown else ""))
            self.regions = regions_from_weights(self.skin_indices, self.skin_weights, parts)
        else:
            dominant = self.skin_indices[:, 0]
            self.regions = {name: np.flatnonzero(dominant == j) for j, name in enumerate(self.bone_names)}

    @classmethod
    def from_npz(cls, path: str | os.PathLike) -> "MeshBody":
        """A body saved with keys NPZ_KEYS (+ optional bone_parts)."""
        arrays = read_npz(path, NPZ_KEYS, optional=("bone_parts",), what="mesh-body")
        try:
            return cls(*(arrays[key] for key in NPZ_KEYS), bone_parts=arrays.get("bone_parts"))
        except ValueError as error:
            raise ValueError(f"{path}: {error}") from error

    def rest(self, shape: Mapping[str, float] | None = None) -> RestPose:
        self.check_shape(shape)
        return RestPose(self._vertices.copy(), self._matrices.copy(), bone_display_lengths(self._matrices, self.bone_parents))
