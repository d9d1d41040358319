"""SMPL-X from the user's own `SMPLX_{NEUTRAL,MALE,FEMALE}.npz` (licence-gated: never fetched).

10,475 vertices, 20,908 faces, 55 joints. Bones sit at the regressed joints with identity
orientation, so a bone's local rotation is SMPL-X's joint rotation and the shared Blender-style
FK/LBS of BodyModel reproduces SMPL-X; pose correctives (posedirs) enter through
`corrected_rest_vertices`. The frame stays SMPL-X's own (Y up, metres): the decoders see the
direction n in the body frame, so official checkpoints only reproduce in it.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Mapping

import numpy as np
import torch

from .base import (BodyModel, RestPose, axis_angle_to_matrix, bone_display_lengths, checked_array, checked_faces,
                   checked_parents, read_npz, regions_from_weights, sparse_skin)

SMPLX_DIR_ENV = "EDITABLE_HUMANS_SMPLX_DIR"
GENDERS = ("neutral", "male", "female")
REQUIRED_KEYS = ("v_template", "f", "shapedirs", "posedirs", "J_regressor", "kintree_table", "weights")

_HAND = [f"{finger}{i}" for finger in ("index", "middle", "pinky", "ring", "thumb") for i in (1, 2, 3)]
JOINT_NAMES = (
    "pelvis", "left_hip", "right_hip", "spine1", "left_knee", "right_knee", "spine2", "left_ankle",
    "right_ankle", "spine3", "left_foot", "right_foot", "neck", "left_collar", "right_collar", "head",
    "left_shoulder", "right_shoulder", "left_elbow", "right_elbow", "left_wrist", "right_wrist", "jaw",
    "left_eye_smplhf", "right_eye_smplhf", *[f"left_{h}" for h in _HAND], *[f"right_{h}" for h in _HAND],
)
# Joint ranges of the usual SMPL-X pose vectors (axis-angle, 3 per joint).
POSE_GROUPS = {
    "global_orient": (0, 1), "body_pose": (1, 22), "jaw_pose": (22, 23), "leye_pose": (23, 24),
    "reye_pose": (24, 25), "left_hand_pose": (25, 40), "right_hand_pose": (40, 55),
}


def smplx_dir(folder: str | os.PathLike | None = None) -> Path:
    """Where the SMPL-X files are looked for: `folder`, else $EDITABLE_HUMANS_SMPLX_DIR, else
    <cache>/smplx."""
    if folder is not None:
        return Path(folder).expanduser()
    env = os.environ.get(SMPLX_DIR_ENV)
    if env:
        return Path(env).expanduser()  # a ~ in a variable is not expanded by the shell when quoted
    from ..paths import cache_root

    return cache_root() / "smplx"


def smplx_file(folder: str | os.PathLike | None, gender: str) -> Path:
    """The model file of a gender in the folder smplx_dir(folder) picks."""
    return smplx_dir(folder) / f"SMPLX_{str(gender).upper()}.npz"


def _fine_part(joint: str) -> str:
    for names, part in (
        (("pelvis",), "hips"), (("hip", "knee"), "legs"), (("ankle", "foot"), "feet"),
        (("spine", "collar"), "torso"), (("neck", "head", "jaw", "eye"), "head"),
        (("shoulder", "elbow"), "arms"), (("wrist", *_HAND), "hands"),
    ):
        if any(name in joint for name in names):
            return part
    raise ValueError(f"SMPL-X joint '{joint}' has no body part")


class SMPLXBody(BodyModel):
    kind = "smplx"
    up_axis = "y"
    shape_range = (-5.0, 5.0)  # betas and expression coefficients, in standard deviations

    def __init__(self, folder: str | os.PathLike | None = None, gender: str = "neutral",
                 num_betas: int = 10, num_expressions: int = 10):
        if gender not in GENDERS:
            raise ValueError(f"Unknown SMPL-X gender '{gender}'; use one of {list(GENDERS)}")
        self.gender = gender
        path = smplx_file(folder, gender)
        directory = path.parent
        if not path.is_file():
            raise FileNotFoundError(
                f"SMPL-X model file not found: looked for {path.name} in {directory}. SMPL-X is licence-gated and "
                f"never downloaded: register at smpl-x.is.tue.mpg.de, then put "
                f"{', '.join(f'SMPLX_{g.upper()}.npz' for g in GENDERS)} in that folder"
                + ("" if folder is not None else f" (or set {SMPLX_DIR_ENV})")  # a given folder overrides it
            )
        self.path = path
        arrays = read_npz(path, REQUIRED_KEYS, what="SMPL-X")
        joints = len(JOINT_NAMES)
        try:  # the official layout; checked here so that a damaged file fails now, not in pose()
            self._template = checked_array("v_template", arrays["v_template"], ("M", 3))
            count = len(self._template)
            self.faces = checked_faces("f", arrays["f"], count)
            kintree = checked_array("kintree_table", arrays["kintree_table"], (2, joints), np.int64)
            kintree[0, 0] = -1  # stored as uint32 max
            self.bone_parents = checked_parents("kintree_table[0]", kintree[0], joints)
            self._regressor = checked_array("J_regressor", arrays["J_regressor"], (joints, count))
            # shapedirs: 300 shape + 100 expression components (v1.1), or 10 + 10 (v1.0).
            shapedirs = checked_array("shapedirs", arrays["shapedirs"], (count, 3, "C"))
            split = {400: 300, 20: 10}.get(shapedirs.shape[-1])
            if split is None:
                raise ValueError(f"shapedirs has {shapedirs.shape[-1]} components; SMPL-X files have 400 or 20")
            posedirs = checked_array("posedirs", arrays["posedirs"], (count, 3, 9 * (joints - 1)))
            self.skin_indices, self.skin_weights = sparse_skin(arrays["weights"], (count, joints))
        except ValueError as error:
            raise ValueError(f"{path}: {error}; is it an official SMPL-X model file? Copy it again") from error
        self.bone_names = list(JOINT_NAMES)
        for option, value, available, what in (("num_betas", num_betas, split, "shape"),
                                               ("num_expressions", num_expressions, shapedirs.shape[-1] - split, "expression")):
            if not isinstance(value, (int, np.integer)) or not 0 <= value <= available:
                raise ValueError(f"{option}={value!r}: {path} has {available} {what} components; use 0 to {available}")
        self._shapedirs = np.concatenate(
            [shapedirs[..., :num_betas], shapedirs[..., split:split + num_expressions]], axis=-1
        )
        self.shape_names = tuple(f"beta{i}" for i in range(num_betas)) + tuple(
            f"expression{i}" for i in range(num_expressions)
        )
        self._posedirs = torch.as_tensor(posedirs.reshape(count * 3, -1).T.copy())  # (9(J-1), 3M)
        self.regions = regions_from_weights(self.skin_indices, self.skin_weights, [_fine_part(j) for j in JOINT_NAMES])
        dominant = self.skin_indices[:, 0]
        self.regions["eyes"] = np.flatnonzero(np.isin(dominant, [JOINT_NAMES.index(j) for j in JOINT_NAMES if "eye" in j]))

    def rest(self, shape: Mapping[str, float] | None = None) -> RestPose:
        shape = self.check_shape(shape)
        coefficients = np.array([shape.get(name, 0.0) for name in self.shape_names])
        vertices = self._template + self._shapedirs @ coefficients
        matrices = np.tile(np.eye(4), (len(self.bone_names), 1, 1))
        matrices[:, :3, 3] = self._regressor @ vertices
        return RestPose(vertices, matrices, bone_display_lengths(matrices, self.bone_parents))

    def corrected_rest_vertices(self, rest: RestPose, rotations: torch.Tensor) -> torch.Tensor:
        eye = torch.eye(3, dtype=rotations.dtype)
        features = (rotations[:, 1:] - eye).reshape(len(rotations), -1)  # (B, 9(J-1))
        offsets = (features @ self._posedirs.to(rotations.dtype)).reshape(len(rotations), -1, 3)
        return torch.as_tensor(rest.vertices, dtype=rotations.dtype)[None] + offsets

    def rotations(self, batch: int = 1, **poses: torch.Tensor | np.ndarray) -> torch.Tensor:
        """(B, 55, 3, 3) joint rotations from SMPL-X axis-angle pose vectors named as in
        POSE_GROUPS (e.g. body_pose (B, 63), left_hand_pose (B, 45)); missing groups are rest."""
        axis_angle = torch.zeros(batch, len(self.bone_names), 3, dtype=torch.float64)
        for name, value in poses.items():
            if name not in POSE_GROUPS:
                raise ValueError(f"Unknown SMPL-X pose '{name}'; known: {list(POSE_GROUPS)}")
            lo, hi = POSE_GROUPS[name]
            value = torch.as_tensor(value, dtype=torch.float64)
            if value.numel() != batch * (hi - lo) * 3:
                raise ValueError(f"{name} needs {batch} x {(hi - lo) * 3} values, got shape {tuple(value.shape)}")
            axis_angle[:, lo:hi] = value.reshape(batch, hi - lo, 3)
        return axis_angle_to_matrix(axis_angle)


def add_smplx_arguments(parser) -> None:
    """--smplx-dir and --gender, the SMPL-X body's command-line options (import-official, info)."""
    parser.add_argument("--smplx-dir", metavar="DIR", help=f"folder with your SMPLX_<GENDER>.npz (default "
                                                           f"${SMPLX_DIR_ENV}, else <cache>/smplx)")
    parser.add_argument("--gender", choices=GENDERS, help="which SMPLX_<GENDER>.npz to load (default neutral)")


def smplx_from_arguments(args) -> "SMPLXBody":
    """The SMPL-X body that add_smplx_arguments' options name (--gender defaults to None there, so
    that a command can tell a given --gender from none)."""
    from . import load_body

    return load_body("smplx", folder=args.smplx_dir, gender=args.gender or "neutral")
