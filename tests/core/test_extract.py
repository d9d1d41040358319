"""Extraction: narrow band equals dense, textured output, export, cancel."""
import numpy as np
import pytest
import torch

from core.progress import run_steps
from core.workflow import ExtractOptions, export_mesh, extract_steps
from core.workflow.extract import make_grid, rasterize_uv

from .workflow_fixtures import avatar, workflow_model  # noqa: F401  (fixtures)

VOXEL = 0.02


def test_narrow_band_matches_dense(avatar):
    from core.scan.distance import MeshQuery

    # The avatar's surface (its largest piece): a dense grid can also find specks far from the
    # body that the coarse levels step over, which are not part of the result.
    options = ExtractOptions(voxel_size=VOXEL, atlas=False, levels=3)
    band = run_steps(extract_steps(avatar, options))
    dense = run_steps(extract_steps(avatar, options, dense=True))
    assert abs(len(band.faces) - len(dense.faces)) <= 0.01 * len(dense.faces)
    for a, b in ((band, dense), (dense, band)):  # Hausdorff distance both ways
        distance = MeshQuery(b.vertices.astype(np.float64), b.faces.astype(np.int64)).closest(a.vertices.astype(np.float64)).distance
        assert distance.max() < VOXEL / 2


def test_textured_mesh_and_export(avatar, tmp_path):
    import trimesh

    progress = []
    mesh = run_steps(extract_steps(avatar, voxel_size=0.015, texture_size=128, atlas_faces=4000), progress.append)
    assert progress[-1].values["evaluated_fraction"] < 0.25
    assert mesh.has_texture and mesh.texture.shape == (128, 128, 3) and mesh.uv.shape == (len(mesh.vertices), 2)
    assert ((mesh.uv >= 0) & (mesh.uv <= 1)).all()
    assert np.allclose(np.linalg.norm(mesh.normals, axis=1), 1, atol=1e-4)
    closed = trimesh.Trimesh(mesh.vertices, mesh.faces)
    closed.merge_vertices()  # seams split vertices; merged, the surface is one outward piece
    assert closed.volume > 0
    # each covered texel holds the RGB field at its 3D point on the surface
    rows, cols, face, bary = rasterize_uv(mesh.uv, mesh.faces, 128)
    points = np.einsum("nk,nkc->nc", bary, mesh.vertices[mesh.faces[face]])
    field = avatar.rgb(torch.as_tensor(points, dtype=avatar.body_vertices.dtype)).float().numpy()
    error = np.abs(mesh.texture[rows, cols] / 255.0 - field).max(axis=1)
    # most texels exactly (up to 8-bit rounding); chart borders, where texels straddle triangles, less
    assert np.median(error) < 1.5 / 255 and error.mean() < 0.01
    for suffix in (".obj", ".ply", ".glb"):
        path = export_mesh(mesh, tmp_path / f"avatar{suffix}")
        loaded = trimesh.load(path, force="mesh")
        assert len(loaded.faces) == len(mesh.faces)
    with pytest.raises(ValueError, match="Cannot export"):
        export_mesh(mesh, tmp_path / "avatar.fbx")


def test_cancelled_extract_leaves_avatar_unchanged(avatar):
    before = [t.detach().clone() for t in (avatar.geometry_codebook, avatar.texture_codebook, avatar.body_vertices)]
    steps = extract_steps(avatar, voxel_size=0.03)
    next(steps)
    next(steps)
    steps.close()
    after = (avatar.geometry_codebook, avatar.texture_codebook, avatar.body_vertices)
    assert all(torch.equal(a, b.detach()) for a, b in zip(before, after))


def test_grid_options_and_refusals(avatar):
    vertices = avatar.body_vertices.numpy()
    grid = make_grid(vertices, levels=4)
    assert 1 <= grid.size / 300 ** 3 < 1.25 and all((c - 1) % 16 == 0 for c in grid.counts)
    per_axis = make_grid(vertices, resolution=(33, 17, 65))
    assert per_axis.counts == (33, 17, 65)
    with pytest.raises(ValueError, match="not both"):
        make_grid(vertices, resolution=10, voxel_size=0.01)
    with pytest.raises(ValueError, match=">= 2"):
        make_grid(vertices, resolution=1)
