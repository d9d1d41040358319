"""Clothed scans with known registration for registration tests and benches: the synthetic
generator's subjects, garments (loose tops, skirts, jackets, hair volumes, shoes), field and
mesher (core/synth), without texture, in any pose including a T-pose (not among the generator's
named poses). The decimated marching-cubes mesh shares nothing with the body's topology."""
from __future__ import annotations

import numpy as np
import torch

from core.body.base import BodyModel
from core.register import tpose_rotations
from core.synth.poses import POSES

TPOSE = "tpose"  # not among the generator's named poses
POSE_NAMES = (TPOSE, *POSES)


def clothed_scan(body: BodyModel, seed: int, pose: str, spacing: float = 0.006, jitter: float = 1.0):
    """(vertices, faces, truth) in the engine frame for generator subject `seed` in `pose`
    (one of POSE_NAMES: TPOSE or a core.synth.poses name, jittered like the generator does); truth holds the shape,
    rotations (J, 3, 3), posed body vertices, bone heads and garment names."""
    from core.synth.field import pose_subject, sample_grid
    from core.synth.generate import mesh_field
    from core.synth.outfit import body_attributes, sample_subject
    from core.synth.poses import pose_rotations

    subject = sample_subject(seed, body)
    rest = body.rest(subject.shape)
    if pose == TPOSE:
        rotations = tpose_rotations(body, rest)
    else:
        rotations = pose_rotations(body, rest, pose, jitter=0.0 if pose == "a_pose" else jitter,
                                   rng=np.random.default_rng(seed))
    attrs, marks = body_attributes(body, rest)
    posed = pose_subject(body, rest, subject, attrs, marks, rotations)
    values, origin = sample_grid(posed, spacing)
    vertices, faces = mesh_field(values, origin, spacing, 40_000, f"subject {seed} pose {pose}")
    local = torch.eye(4, dtype=torch.float64).repeat(1, len(body.bone_names), 1, 1)
    local[0, :, :3, :3] = torch.from_numpy(rotations)
    joints = body.posed_bone_matrices(rest, local)[0, :, :3, 3].numpy()
    truth = {"shape": subject.shape, "rotations": rotations, "vertices": posed.vertices, "joints": joints,
             "garments": [g.name for g in subject.garments[1:]]}
    return vertices, faces.astype(np.int64), truth
