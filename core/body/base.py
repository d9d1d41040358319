"""The body-model interface every body (Anny, SMPL-X, any rigged mesh) implements.

A body is a fixed-topology triangle mesh with a skeleton. Shape parameters give a rest pose
(vertices + bone rest matrices); bone rotations give a posed mesh through forward kinematics
and linear blend skinning (LBS). The kinematic convention is Blender's, so that an armature
posed in Blender and `BodyModel.pose` agree:

    W_c = W_p @ inv(P_p) @ P_c @ D_c      (W_0 = P_0 @ D_0 for a root)

with P the rest matrices (world-from-bone, the bone's Y axis along head->tail), D_c = [R_c | t_c]
the bone's local pose (Blender's `PoseBone.matrix_basis`) and W the posed matrices. Skinning then
applies T_c = W_c @ inv(P_c) blended by the skin weights.
"""
from __future__ import annotations

import hashlib
import math
import os
import zipfile
import zlib
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np
import torch

# Fine parts partition the vertices; coarse regions are unions of them.
FINE_PARTS = ("head", "torso", "hips", "arms", "hands", "legs", "feet")
COARSE_REGIONS = {
    "upper_body": ("head", "torso", "arms", "hands"),
    "lower_body": ("hips", "legs", "feet"),
}


@dataclass(frozen=True)
class RestPose:
    """One body shape in its rest pose, in metres, in the body's own frame (`BodyModel.up_axis` up)."""

    vertices: np.ndarray  # (M, 3) float64
    bone_matrices: np.ndarray  # (J, 4, 4) float64, world-from-bone
    bone_lengths: np.ndarray  # (J,) float64, for drawing bones (tail = head + Y * length)

    @property
    def bone_heads(self) -> np.ndarray:
        return self.bone_matrices[:, :3, 3]


class BodyModel(ABC):
    """A rigged, fixed-topology body. Subclasses fill the attributes and implement `rest`."""

    kind: str  # "anny", "smplx", "mesh", ...
    up_axis: str = "z"  # the body frame's up axis: "z" (Anny, Blender) or "y" (SMPL-X, its decoders' frame)
    faces: np.ndarray  # (F, 3) int64 triangles
    bone_names: list[str]
    bone_parents: np.ndarray  # (J,) int64, -1 for roots; parents come before children
    skin_indices: np.ndarray  # (M, K) int64 bone ids
    skin_weights: np.ndarray  # (M, K) float64, rows sum to 1
    shape_names: tuple[str, ...] = ()
    shape_range: tuple[float, float] = (0.0, 1.0)
    regions: dict[str, np.ndarray]  # name -> sorted int64 vertex ids

    @abstractmethod
    def rest(self, shape: Mapping[str, float] | None = None) -> RestPose:
        """The rest pose for these shape parameters (missing names take their default)."""

    @property
    def vertex_count(self) -> int:
        return int(self.skin_weights.shape[0])

    @property
    def face_count(self) -> int:
        return int(self.faces.shape[0])

    def topology_hash(self) -> str:
        """Identifies the mesh connectivity: codebooks are only valid on the same topology."""
        digest = hashlib.sha256()
        digest.update(np.int64(self.vertex_count).tobytes())
        digest.update(np.ascontiguousarray(self.faces, dtype=np.int64).tobytes())
        return digest.hexdigest()[:16]

    def check_shape(self, shape: Mapping[str, float] | None) -> dict[str, float]:
        """Validated shape parameters; unknown names or values outside the range are refused."""
        if shape is not None and not isinstance(shape, Mapping):
            raise ValueError(f"{self.kind} shape parameters are a mapping of names to values (e.g. "
                             f"{{{self.shape_names[0]!r}: 0.5}}), not {type(shape).__name__}" if self.shape_names else
                             f"a {self.kind} body has no shape parameters, got {type(shape).__name__}")
        shape = dict(shape or {})
        unknown = sorted(set(shape) - set(self.shape_names))
        if unknown:
            raise ValueError(
                f"Unknown {self.kind} shape parameter(s) {unknown}; known: {list(self.shape_names)}"
            )
        low, high = self.shape_range
        for name, value in shape.items():
            try:
                value = shape[name] = float(value)
            except (TypeError, ValueError):
                raise ValueError(f"{self.kind} shape parameter '{name}'={value!r} is not a number; use a value in "
                                 f"[{low}, {high}]") from None
            if not low <= value <= high:  # NaN too
                raise ValueError(
                    f"{self.kind} shape parameter '{name}'={value} is outside [{low}, {high}]; "
                    f"use a value in that range"
                )
        return shape

    def query_faces(self) -> np.ndarray:
        """The faces that take part in closest-point queries: all of them unless a body leaves
        out separate inner shells (see docs/ARCHITECTURE.md, "Internal parts")."""
        return self.faces

    def dense_skin_weights(self) -> np.ndarray:
        """(M, J) weights, for Blender vertex groups and dense LBS."""
        dense = np.zeros((self.vertex_count, len(self.bone_names)))
        rows = np.repeat(np.arange(self.vertex_count), self.skin_indices.shape[1])
        np.add.at(dense, (rows, self.skin_indices.ravel()), self.skin_weights.ravel())
        return dense

    def posed_bone_matrices(
        self, rest: RestPose, local_poses: torch.Tensor
    ) -> torch.Tensor:
        """Forward kinematics. local_poses: (B, J, 4, 4) Blender `matrix_basis`; returns W (B, J, 4, 4)."""
        rest_m = torch.as_tensor(rest.bone_matrices, dtype=local_poses.dtype, device=local_poses.device)
        # K_c = inv(P_p) @ P_c: the bone's rest offset from its parent (P_c for roots).
        offsets = rest_m.clone()
        parents = self.bone_parents
        has_parent = parents >= 0
        offsets[has_parent] = torch.linalg.inv(rest_m[parents[has_parent]]) @ rest_m[has_parent]
        posed: list[torch.Tensor] = []
        for bone, parent in enumerate(parents):
            local = offsets[bone] @ local_poses[:, bone]
            posed.append(local if parent < 0 else posed[parent] @ local)
        return torch.stack(posed, dim=1)

    def pose(
        self,
        rest: RestPose,
        rotations: torch.Tensor | np.ndarray | None = None,
        translations: torch.Tensor | np.ndarray | None = None,
    ) -> torch.Tensor:
        """Posed vertices (B, M, 3) for bone rotations (B, J, 3, 3) and translations (B, J, 3)
        (or (J, 3, 3) and (J, 3) for one pose), both in each bone's rest frame like Blender's
        pose bones; None means rest. The kinematics run on the CPU in float64, like the rest
        pose: inputs of any device and dtype are moved there, and the vertices are a CPU
        float64 tensor."""
        joints = len(self.bone_names)
        if rotations is None:  # as many rest rotations as there are translations
            poses = 1 if translations is None or np.ndim(translations) < 3 else len(translations)
            rotations = torch.eye(3, dtype=torch.float64).expand(poses, joints, 3, 3)
        rotations = torch.as_tensor(rotations).to("cpu", torch.float64)
        if rotations.dim() == 3:
            rotations = rotations[None]
        if rotations.shape[1:] != (joints, 3, 3):
            raise ValueError(
                f"rotations must have shape (B, {joints}, 3, 3) for {self.kind}, got {tuple(rotations.shape)}"
            )
        batch = rotations.shape[0]
        local = torch.eye(4, dtype=rotations.dtype).repeat(batch, joints, 1, 1)
        local[..., :3, :3] = rotations
        if translations is not None:
            given = torch.as_tensor(translations).to("cpu", torch.float64)
            layouts = ((joints, 3), (len(given), joints, 3))
            translations = given.reshape(-1, joints, 3) if given.shape in layouts else None
            if translations is None or len(translations) not in (1, batch):
                raise ValueError(f"translations must have shape ({batch}, {joints}, 3) for {self.kind}, "
                                 f"got {tuple(given.shape)}")
            local[..., :3, 3] = translations
        posed = self.posed_bone_matrices(rest, local)
        rest_m = torch.as_tensor(rest.bone_matrices, dtype=rotations.dtype)
        transforms = posed @ torch.linalg.inv(rest_m)
        return linear_blend_skinning(
            self.corrected_rest_vertices(rest, rotations),
            torch.as_tensor(self.skin_indices),
            torch.as_tensor(self.skin_weights, dtype=rotations.dtype),
            transforms,
        )


    def corrected_rest_vertices(self, rest: RestPose, rotations: torch.Tensor) -> torch.Tensor:
        """The rest vertices that LBS moves: (M, 3), or (B, M, 3) for bodies with pose
        correctives (SMPL-X's posedirs)."""
        return torch.as_tensor(rest.vertices, dtype=rotations.dtype)


def read_npz(path: str | os.PathLike, keys: Sequence[str], optional: Sequence[str] = (),
             what: str = "body") -> dict[str, np.ndarray]:
    """The arrays `keys` (all required) and `optional` of an .npz body file. A file that is not
    a readable .npz, lacks a key or holds an array that does not load raises ValueError."""
    key = None
    try:
        data = np.load(path, allow_pickle=False)
        if not isinstance(data, np.lib.npyio.NpzFile):
            raise ValueError("it is a single .npy array, not an .npz of named arrays")
        with data:
            missing = [k for k in keys if k not in data.files]
            arrays = {}
            for key in [k for k in (*keys, *optional) if k in data.files]:
                arrays[key] = data[key]
    except FileNotFoundError:
        raise  # its message names the file
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error) as error:
        if key is None:
            raise ValueError(f"{path} is not a readable {what} .npz ({error}); copy or export the file again") from error
        if "allow_pickle" in str(error):  # object arrays (np.array(names, dtype=object)) are pickles, never loaded
            raise ValueError(f"{path}: its array '{key}' holds Python objects, which are not loaded; export the file "
                             f"again with plain arrays (names as np.array(names, dtype=str); for SMPL-X the official "
                             f".npz, not one converted from the .pkl)") from error
        raise ValueError(f"{path}: its array '{key}' does not load ({error}); the file is damaged: copy or export "
                         f"it again") from error
    if missing:
        raise ValueError(f"{path} lacks the {what} key(s) {missing}; expected {list(keys)}")
    return arrays


def checked_array(name: str, array, shape: tuple[int | str, ...], dtype=np.float64) -> np.ndarray:
    """A copy of `array` as `dtype` (a body keeps its own arrays: a caller reusing its buffer must
    not move the body or change its topology hash), refused unless it has `shape` (a str entry:
    any size, that name in the message), holds numbers (integers for an integer dtype) and only
    finite ones."""
    array = np.asarray(array)
    if array.ndim != len(shape) or any(isinstance(n, int) and n != m for n, m in zip(shape, array.shape)):
        raise ValueError(f"{name} must have shape ({', '.join(map(str, shape))}), got {array.shape}")
    integer = np.issubdtype(dtype, np.integer)
    if not np.issubdtype(array.dtype, np.integer if integer else np.number):
        raise ValueError(f"{name} must hold {'integers' if integer else 'numbers'}, got dtype {array.dtype}")
    array = array.astype(dtype, copy=True)
    if not np.isfinite(array).all():
        raise ValueError(f"{name} has NaN or infinite values")
    return array


def checked_faces(name: str, faces, vertex_count: int) -> np.ndarray:
    """(F, 3) int64 triangles, refused unless there is at least one and all index 0..vertex_count-1."""
    faces = checked_array(name, faces, ("F", 3), np.int64)
    if not len(faces) or faces.min() < 0 or faces.max() >= vertex_count:
        found = f"indices {faces.min()}..{faces.max()}" if len(faces) else "none"
        raise ValueError(f"{name} must be triangles indexing vertices 0..{vertex_count - 1}, got {found}")
    return faces


def checked_parents(name: str, parents, joints: int) -> np.ndarray:
    """(J,) int64 parent ids, refused unless each is -1 (a root) or an earlier bone, as FK needs."""
    parents = checked_array(name, parents, (joints,), np.int64)
    wrong = [(j, int(p)) for j, p in enumerate(parents) if not -1 <= p < j]
    if wrong:
        j, p = wrong[0]
        raise ValueError(f"{name} must give, for each bone, -1 or the index of an earlier bone; bone {j} has parent "
                         f"{p}" + (f" ({len(wrong) - 1} more)" if len(wrong) > 1 else "") +
                         ": order the bones parents first")
    return parents


def linear_blend_skinning(
    vertices: torch.Tensor, indices: torch.Tensor, weights: torch.Tensor, transforms: torch.Tensor
) -> torch.Tensor:
    """vertices (M, 3) or (B, M, 3), indices/weights (M, K), transforms (B, J, 4, 4) -> (B, M, 3).
    One influence at a time, of the transforms' top 3 rows: gathering all K at once held
    (B, M, K, 4, 4) twice, 29 MB a pose for Anny (1.8 GB more for 64 poses, and 30 % slower)."""
    top = transforms[..., :3, :]  # (B, J, 3, 4)
    blended = sum(top[:, indices[:, k]] * weights[None, :, k, None, None] for k in range(indices.shape[1]))
    return (blended[..., :3] @ vertices[..., None]).squeeze(-1) + blended[..., 3]


def regions_from_weights(
    skin_indices: np.ndarray, skin_weights: np.ndarray, bone_parts: list[str]
) -> dict[str, np.ndarray]:
    """Named vertex regions: each vertex goes to the fine part of its most-weighted bone;
    coarse regions are unions of fine parts. bone_parts[j] is the fine part of bone j."""
    dominant = skin_indices[np.arange(len(skin_indices)), skin_weights.argmax(axis=1)]
    part_of_vertex = np.asarray(bone_parts)[dominant]
    regions = {part: np.flatnonzero(part_of_vertex == part) for part in FINE_PARTS}
    for name, parts in COARSE_REGIONS.items():
        regions[name] = np.sort(np.concatenate([regions[p] for p in parts]))
    return regions


def bone_display_lengths(matrices: np.ndarray, parents: np.ndarray) -> np.ndarray:
    """Display length of each bone: distance to its farthest child's head; leaves take half
    their parent's length. Never below 1 cm so that Blender keeps the bone."""
    heads = matrices[:, :3, 3]
    lengths = np.zeros(len(parents))
    for bone in range(len(parents)):
        children = np.flatnonzero(parents == bone)
        if len(children):
            lengths[bone] = np.linalg.norm(heads[children] - heads[bone], axis=1).max()
    for bone in range(len(parents)):
        if lengths[bone] < 1e-6 and parents[bone] >= 0:
            lengths[bone] = 0.5 * lengths[parents[bone]]
    return np.maximum(lengths, 0.01)


def sparse_skin(dense, shape: tuple[int | str, int | str] = ("M", "J")) -> tuple[np.ndarray, np.ndarray]:
    """(M, J) skin weights (checked against `shape`, as `checked_array` does) -> (M, K) bone ids
    and weights (rows sum to 1), K the most bones any vertex has, so nothing is dropped."""
    dense = checked_array("weights", dense, shape)
    if (dense < 0).any():
        raise ValueError("weights must not be negative")
    totals = dense.sum(axis=1)
    if (totals <= 0).any():
        raise ValueError(f"{int((totals <= 0).sum())} vertices have no skin weight; every vertex needs a bone")
    k = max(1, int((dense > 0).sum(axis=1).max()))
    indices = np.argsort(-dense, axis=1, kind="stable")[:, :k]
    weights = np.take_along_axis(dense, indices, axis=1) / totals[:, None]
    return indices.astype(np.int64), weights


def rotation_matrix(axis: np.ndarray, radians: float) -> np.ndarray:
    """Rodrigues in numpy: the (3, 3) turn by `radians` about `axis` (any length but zero)."""
    axis = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(radians) * k + (1 - np.cos(radians)) * k @ k


def bone_turn(rest_frame: np.ndarray, target, radians: float | None = None) -> np.ndarray:
    """A bone's local rotation (Blender's matrix_basis) that turns it about the axis carrying its
    rest direction (local Y of `rest_frame`, its world-from-bone rest rotation) towards the world
    direction `target`: by `radians`, or all the way when None. Identity when the bone already
    lies along `target` (or against it), where that axis is undefined."""
    direction = rest_frame[:, 1]
    target = np.asarray(target, dtype=float) / np.linalg.norm(target)
    axis = np.cross(direction, target)
    sine = float(np.linalg.norm(axis))
    if sine < 1e-6:
        return np.eye(3)
    if radians is None:
        radians = math.atan2(sine, float(direction @ target))
    return rest_frame.T @ rotation_matrix(axis, radians) @ rest_frame  # the world turn in the bone's rest frame


def axis_angle_to_matrix(axis_angle: torch.Tensor) -> torch.Tensor:
    """Rodrigues: (..., 3) axis-angle -> (..., 3, 3) rotation matrices (matrix_exp: smooth
    through zero angle, for gradients)."""
    zero = torch.zeros_like(axis_angle[..., 0])
    x, y, z = axis_angle.unbind(-1)
    skew = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], dim=-1).reshape(*axis_angle.shape[:-1], 3, 3)
    return torch.linalg.matrix_exp(skew)
