"""Everyday poses for the synthetic generator, as bone rotations in Blender's convention.

Each pose is a list of (bone, target direction, angle in degrees): the bone turns by the angle
about the axis that carries its rest direction towards the target direction (-Y is the front of
Anny, +Z is up). Writing poses this way needs no knowledge of each bone's local axes.
"""
from __future__ import annotations

import numpy as np

from ..body.base import BodyModel, RestPose, bone_turn, rotation_matrix

FRONT, BACK, UP, DOWN = (0, -1, 0), (0, 1, 0), (0, 0, 1), (0, 0, -1)


def _both(bone: str, target, angle: float) -> list[tuple[str, tuple, float]]:
    return [(f"{bone}.L", target, angle), (f"{bone}.R", target, angle)]


POSES: dict[str, list[tuple[str, tuple, float]]] = {
    "a_pose": [],
    "arms_raised": _both("upperarm01", UP, 55) + _both("lowerarm01", UP, 15),
    "elbows_bent": _both("upperarm01", FRONT, 25) + _both("lowerarm01", FRONT, 80),
    "walk": [
        ("upperleg01.L", FRONT, 25), ("lowerleg01.L", BACK, 30),
        ("upperleg01.R", BACK, 15), ("lowerleg01.R", BACK, 10),
        ("upperarm01.L", BACK, 20), ("upperarm01.R", FRONT, 25), ("lowerarm01.R", FRONT, 30),
    ],
    "knees_bent": _both("upperleg01", FRONT, 35) + _both("lowerleg01", BACK, 60)
    + _both("upperarm01", FRONT, 40) + [("spine03", FRONT, 10)],
    "wave": [("upperarm01.R", UP, 75), ("lowerarm01.R", UP, 70), ("neck01", (1, 0, 0), 8)],
}


def pose_rotations(body: BodyModel, rest: RestPose, name: str, jitter: float = 0.0,
                   rng: np.random.Generator | None = None) -> np.ndarray:
    """(J, 3, 3) local rotations for a named pose; `jitter` scales random angle changes (0..1)."""
    if name not in POSES:
        raise ValueError(f"Unknown pose '{name}'; available: {list(POSES)}")
    rotations = np.repeat(np.eye(3)[None], len(body.bone_names), axis=0)
    for bone, target, degrees in POSES[name]:
        if jitter and rng is not None:
            degrees = degrees * (1.0 + jitter * rng.uniform(-0.3, 0.3))
        index = body.bone_names.index(bone)
        rotations[index] = bone_turn(rest.bone_matrices[index, :3, :3], target, np.radians(degrees))
    return rotations


def rotations_to_axis_angle(body: BodyModel, rotations: np.ndarray) -> dict[str, list[float]]:
    """Non-identity rotations as {bone: axis * angle (radians)}, for the scan's json."""
    from scipy.spatial.transform import Rotation

    # scipy's conversion, not the skew part over sin(angle): that part vanishes at a half turn
    return {body.bone_names[index]: [float(v) for v in Rotation.from_matrix(matrix).as_rotvec()]
            for index, matrix in enumerate(rotations) if not np.allclose(matrix, np.eye(3))}


def axis_angle_to_rotations(body: BodyModel, bones: dict[str, list[float]]) -> np.ndarray:
    """Inverse of rotations_to_axis_angle: (J, 3, 3) with identity for unnamed bones."""
    rotations = np.repeat(np.eye(3)[None], len(body.bone_names), axis=0)
    for bone, vector in bones.items():
        if bone not in body.bone_names:
            raise ValueError(f"Pose names bone '{bone}', which the {body.kind} body does not have")
        try:
            vector = np.asarray(vector, dtype=float).reshape(3)
        except (TypeError, ValueError) as error:
            raise ValueError(f"Pose of bone '{bone}' is {vector!r}: an axis-angle rotation is 3 numbers") from error
        angle = np.linalg.norm(vector)
        if angle > 1e-12:
            rotations[body.bone_names.index(bone)] = rotation_matrix(vector, angle)
    return rotations
