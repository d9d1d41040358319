"""Skinning an extracted surface with the body's weights: the rest pose it is stored in gives it
back exactly in the pose it was extracted in, also where the blend of bones is near-singular."""
import numpy as np
import pytest
import trimesh

from core.skin_transfer import transfer_skin


def _twist(angle: float, scale: float = 1.0) -> np.ndarray:
    """A bone turned by `angle` about Z (and scaled) around the joint at z = 0."""
    c, s = np.cos(angle), np.sin(angle)
    transform = np.eye(4)
    transform[:3, :3] = scale * np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    return transform


def _capsule():
    """A capsule 1.2 m long with rings every ~3 cm along its length (the blend zone included)."""
    body = trimesh.creation.capsule(height=1.0, radius=0.1, count=[24, 24])
    vertices, faces = trimesh.remesh.subdivide_to_size(body.vertices, body.faces, max_edge=0.03)
    return np.asarray(vertices), np.asarray(faces)


def _limb():
    """A capsule along Z: below z = -0.1 bone 0, above 0.1 bone 1, blended linearly between."""
    vertices, faces = _capsule()
    upper = np.clip((vertices[:, 2] + 0.1) / 0.2, 0.0, 1.0)
    indices = np.stack([np.zeros(len(vertices), int), np.ones(len(vertices), int)], axis=1)
    return vertices, faces, indices, np.stack([1 - upper, upper], axis=1)


def _lbs(rest, indices, weights, transforms):
    homogeneous = np.concatenate([rest, np.ones((len(rest), 1))], axis=1)
    per_bone = np.einsum("vkij,vj->vki", transforms[indices], homogeneous)[..., :3]
    return (weights[..., None] * per_bone).sum(axis=1)


@pytest.mark.parametrize("angle, scale", [(0.5, 1.0), (np.radians(179.9), 1.0), (np.pi, 1.0), (0.5, 0.0)])
def test_the_stored_rest_pose_gives_the_surface_back(angle, scale):
    vertices, faces, indices, weights = _limb()
    transforms = np.stack([np.eye(4), _twist(angle, scale)])
    posed_body = _lbs(vertices, indices, weights, transforms)
    surface = posed_body + 0.01 * np.asarray(trimesh.Trimesh(posed_body, faces, process=False).vertex_normals)
    skin = transfer_skin(surface, posed_body, faces, indices, weights, transforms)
    assert np.isfinite(skin.rest_vertices).all()
    steps = skin.weights * 1024
    np.testing.assert_array_equal(steps, np.round(steps))  # 1/1024 steps, rows summing to exactly 1
    np.testing.assert_array_equal(skin.weights.sum(axis=1), 1.0)
    if scale > 0:  # a bone scaled to 0 maps every point of its own to the joint: nothing to give back
        np.testing.assert_allclose(_lbs(skin.rest_vertices, skin.indices, skin.weights, transforms), surface, atol=1e-9)
        # near-singular blends follow one bone instead of being thrown far from the body
        assert np.linalg.norm(skin.rest_vertices[:, :2], axis=1).max() < 0.2
