"""Everyday poses for the synthetic generator, as bone rotations in Blender's convention.

Each pose is a list of (bone, target direction, angle in degrees): the bone turns by the angle
about the axis that carries its rest direction towards the target direction (-Y is the front of
Anny, +Z is up). Writing poses this way needs no knowledge of each bone's local axes.
"""
from __future__ import annotations

import numpy as np

from ..body.base import BodyModel, RestPose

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


def _rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


def pose_rotations(body: BodyModel, rest: RestPose, name: str, jitter: float = 0.0,
                   rng: np.random.Generator | None = None) -> np.ndarray:
    """(J, 3, 3) local rotations for a named pose; `jitter` scales random angle changes (0..1)."""
    if name not in POSES:
        raise ValueError(f"Unknown pose '{name}'; available: {list(POSES)}")
    rotations = np.repeat(np.eye(3)[None], len(body.bone_names), axis=0)
    for bone, target, degrees in POSES[name]:
        index = body.bone_names.index(bone)
        frame = rest.bone_matrices[index, :3, :3]  # world-from-bone rest rotation
        direction = frame[:, 1]  # bones point along their local Y
        axis = np.cross(direction, np.asarray(target, dtype=float))
        if np.linalg.norm(axis) < 1e-6:
            continue
        if jitter and rng is not None:
            degrees = degrees * (1.0 + jitter * rng.uniform(-0.3, 0.3))
        world = _rotation(axis, np.radians(degrees))
        # The same turn expressed in the bone's rest frame (Blender's matrix_basis).
        rotations[index] = frame.T @ world @ frame
    return rotations


def rotations_to_axis_angle(body: BodyModel, rotations: np.ndarray) -> dict[str, list[float]]:
    """Non-identity rotations as {bone: axis * angle (radians)}, for the scan's json."""
    out = {}
    for index, matrix in enumerate(rotations):
        if np.allclose(matrix, np.eye(3)):
            continue
        angle = np.arccos(np.clip((np.trace(matrix) - 1) / 2, -1, 1))
        axis = np.array([matrix[2, 1] - matrix[1, 2], matrix[0, 2] - matrix[2, 0], matrix[1, 0] - matrix[0, 1]])
        axis = axis / max(np.linalg.norm(axis), 1e-12)
        out[body.bone_names[index]] = [float(v) for v in axis * angle]
    return out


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
            rotations[body.bone_names.index(bone)] = _rotation(vector / angle, angle)
    return rotations
