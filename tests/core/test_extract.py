"""Extraction: narrow band equals dense, textured output, export, cancel."""
import re
import tracemalloc

import numpy as np
import pytest
import torch
import trimesh
from scipy.spatial import cKDTree

from core.defaults import EXTRACT_PADDING
from core.progress import run_steps
from core.scan.io import load_scan
from core.workflow import ExtractOptions, export_mesh, extract_steps
from core.workflow.extract import (MAX_GRID_POINTS, Grid, _crossing_cells, _to_uint8, dense_sdf, dilate_texture,
                                   make_grid, narrow_band_sdf, rasterize_uv)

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


def _corners_of(cells: np.ndarray) -> np.ndarray:
    corners = np.zeros(tuple(n + 1 for n in cells.shape), bool)
    for i in (0, 1):
        for j in (0, 1):
            for k in (0, 1):
                corners[i:i + cells.shape[0], j:j + cells.shape[1], k:k + cells.shape[2]] |= cells
    return corners


@pytest.mark.parametrize("band, coarse_band", [(1.0, 2.0), (0.1, 0.25)])
def test_narrow_band_evaluates_every_crossing_cell(band, coarse_band):
    # A large sphere cut by the grid's faces (the closure at the border), a thin shell and a
    # small ball between coarse points. The narrow bands leave most of the work to the closure.
    centres = np.array([[0.2, 0.3, 0.1], [0.9, 0.5, 0.3], [0.55, 0.8, 0.5]])

    def sdf(points):
        ball = np.linalg.norm(points - centres[0], axis=1) - 0.45
        shell = np.abs(np.linalg.norm(points - centres[1], axis=1) - 0.2) - 0.012
        speck = np.linalg.norm(points - centres[2], axis=1) - 0.03
        return np.minimum(np.minimum(ball, shell), speck).astype(np.float32)

    grid = Grid(np.zeros(3), np.full(3, 0.02), (65, 49, 33))
    volume, evaluated = run_steps(narrow_band_sdf(sdf, grid, levels=4, band=band, coarse_band=coarse_band))
    dense = dense_sdf(sdf, grid)
    assert evaluated < 0.25 * grid.size
    corners = _corners_of(_crossing_cells(volume))
    # Every cell the surface crosses has all its corners evaluated: marching cubes sees true values.
    assert np.array_equal(volume[corners], dense[corners])
    if band == 1.0:  # the default band finds all of the dense grid's surface
        assert np.array_equal(_crossing_cells(volume), _crossing_cells(dense))


def _traced_peak(compute):
    """compute()'s result and the peak bytes numpy (and Python) allocated during it."""
    tracemalloc.start()
    try:
        return compute(), tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


@pytest.mark.parametrize("dense", [True, False])
def test_whole_grid_sdf_holds_little_more_than_the_volume(dense):
    # dense_sdf and the coarsest level (levels=0: the whole grid) build their lattice indices and
    # points a chunk at a time: all at once they are 15+ times the volume (a 2.5e8-point grid ran
    # out of memory).
    grid = Grid(np.zeros(3), np.full(3, 0.01), (101, 101, 101))
    calls = []

    def sdf(points):
        calls.append(len(points))
        return (np.linalg.norm(points - 0.5, axis=1) - 0.3).astype(np.float32)

    compute = (lambda: dense_sdf(sdf, grid, chunk=4096)) if dense else \
        (lambda: run_steps(narrow_band_sdf(sdf, grid, levels=0, chunk=4096))[0])
    volume, peak = _traced_peak(compute)
    assert max(calls) <= 4096 and sum(calls) == grid.size
    assert peak < 2 * volume.nbytes  # the volume, levels=0's evaluated mask (a quarter of it), a chunk
    assert np.array_equal(volume, dense_sdf(sdf, grid, chunk=grid.size))  # the same values as in one call


def rasterized(uv, faces, size, **block):
    """rasterize_uv's blocks joined."""
    return tuple(np.concatenate(parts) for parts in zip(*rasterize_uv(uv, faces, size, **block)))


def test_rasterize_covers_each_texel_once_with_its_barycentrics():
    # Two triangles tiling the UV square (v up, row 0 at the top) and one small one inside.
    uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1], [0.2, 0.2], [0.3, 0.2], [0.2, 0.3]], np.float32)
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    rows, cols, face, bary = rasterized(uv, faces, 16)
    assert len(rows) == 256 and len(np.unique(rows * 16 + cols)) == 256
    texel_uv = np.stack([(cols + 0.5) / 16, 1 - (rows + 0.5) / 16], axis=1)
    assert np.allclose(np.einsum("nk,nkc->nc", bary, uv[faces[face]]), texel_uv, atol=1e-6)
    assert np.array_equal(face, (texel_uv[:, 1] > texel_uv[:, 0]).astype(int))  # no texel on the diagonal
    rows, cols, _, _ = rasterized(uv, np.array([[4, 5, 6]]), 100)
    centre = (np.arange(100) + 0.5) / 100  # u of column i, and v of row 99 - i
    u, v = np.meshgrid(centre, centre[::-1])
    expected = np.argwhere((u >= 0.2) & (v >= 0.2) & (u + v <= 0.5))
    assert np.array_equal(np.stack([rows, cols], axis=1), expected)
    # In blocks (an 8192^2 atlas at once peaked at 11.9 GB): the same texels, faces and weights, each
    # texel once, also where blocks meet on an edge (the fan's faces share edges).
    angles = np.linspace(0, 2 * np.pi, 41)[:-1]
    fan_uv = np.concatenate([[[0.5, 0.5]], 0.5 + 0.45 * np.stack([np.cos(angles), np.sin(angles)], 1)]).astype(np.float32)
    fan = np.stack([np.zeros(40, int), 1 + np.arange(40), 1 + (np.arange(40) + 1) % 40], 1)
    whole, blocks = rasterized(fan_uv, fan, 64, block=1 << 30), rasterized(fan_uv, fan, 64, block=300)
    assert len(list(rasterize_uv(fan_uv, fan, 64, block=300))) > 5
    order = [np.argsort(r * 64 + c) for r, c, _, _ in (whole, blocks)]
    for a, b in zip(whole, blocks):
        assert np.array_equal(a[order[0]], b[order[1]])
    assert len(np.unique(blocks[0] * 64 + blocks[1])) == len(blocks[0])


def test_seam_padding_grows_charts_by_the_mean_of_filled_neighbours():
    image = np.zeros((6, 7, 3), np.float32)
    filled = np.zeros((6, 7), bool)
    image[0, 0], image[0, 2], image[5, 6] = (1, 0, 0), (0, 1, 0), (0, 0, 1)
    filled[0, 0] = filled[0, 2] = filled[5, 6] = True
    out = dilate_texture(image, filled, rings=1)
    assert np.allclose(out[0, 1], (0.5, 0.5, 0)) and np.allclose(out[1, 1], (0.5, 0.5, 0))
    assert np.allclose(out[1, 3], (0, 1, 0)) and np.allclose(out[4, 5], (0, 0, 1))
    assert np.allclose(out[0, 6], 0) and np.allclose(out[3, 3], 0)  # nothing wraps around, one ring only
    assert np.array_equal(out[filled], image[filled])
    assert (dilate_texture(image, filled, rings=6).sum(2) > 0).all()


def test_seam_padding_and_the_bytes_copy_the_texture_no_more_than_once():
    # The bake's float image is 0.8 GB at 8192 px: one padded copy while dilating, none in the
    # conversion to bytes but the uint8 result.
    image = np.zeros((512, 512, 3), np.float32)
    filled = np.zeros((512, 512), bool)
    image[200:300, 200:300], filled[200:300, 200:300] = 0.5, True
    out, peak = _traced_peak(lambda: dilate_texture(image, filled, rings=2))
    assert peak < 1.5 * image.nbytes and np.allclose(out[198:302, 198:302], 0.5)
    values = np.random.default_rng(0).uniform(-0.5, 1.5, image.shape).astype(np.float32)
    expected = np.round(np.clip(values, 0, 1) * 255).astype(np.uint8)
    texels, peak = _traced_peak(lambda: _to_uint8(values))
    assert peak < 0.5 * values.nbytes and np.array_equal(texels, expected)


def test_textured_mesh_and_export(avatar, tmp_path):
    progress = []
    mesh = run_steps(extract_steps(avatar, voxel_size=0.015, texture_size=128, atlas_faces=4000), progress.append)
    assert progress[-1].values["evaluated_fraction"] < 0.25
    assert mesh.has_texture and mesh.texture.shape == (128, 128, 3) and mesh.uv.shape == (len(mesh.vertices), 2)
    assert ((mesh.uv >= 0) & (mesh.uv <= 1)).all()
    assert np.allclose(np.linalg.norm(mesh.normals, axis=1), 1, atol=1e-4)
    closed = trimesh.Trimesh(mesh.vertices, mesh.faces)
    closed.merge_vertices()  # seams split vertices; merged, the surface is one outward piece, closed
    assert closed.volume > 0 and closed.is_watertight and closed.is_winding_consistent
    # the copies of a seam vertex share one smooth normal (each chart's own would facet the seams)
    _, first, welded = np.unique(mesh.vertices, axis=0, return_index=True, return_inverse=True)
    assert len(first) < len(mesh.vertices)
    np.testing.assert_allclose(mesh.normals, mesh.normals[first[welded.ravel()]], atol=1e-6)
    # each covered texel holds the RGB field at its 3D point on the surface
    rows, cols, face, bary = rasterized(mesh.uv, mesh.faces, 128)
    points = np.einsum("nk,nkc->nc", bary, mesh.vertices[mesh.faces[face]])
    field = avatar.rgb(torch.as_tensor(points, dtype=avatar.body_vertices.dtype)).float().numpy()
    error = np.abs(mesh.texture[rows, cols] / 255.0 - field).max(axis=1)
    # most texels exactly (up to 8-bit rounding); chart borders, where texels straddle triangles, less
    assert np.median(error) < 1.5 / 255 and error.mean() < 0.01
    for suffix in (".obj", ".ply", ".glb", ".gltf"):
        path = export_mesh(mesh, tmp_path / f"avatar{suffix}")
        loaded = trimesh.load(path, force="mesh", process=False)
        assert len(loaded.faces) == len(mesh.faces)
        # written Y up, so the scan loader (Y up by default) gives back the engine-frame surface
        back = load_scan(path, units="m")
        assert cKDTree(mesh.vertices).query(back.vertices)[0].max() < 1e-5
        assert not any("base colour" in note for note in back.notes)  # the texture's colours as baked
    # The PLY, which has no UVs, is one closed surface: not cut at every UV seam; the OBJ writes
    # each position once too, its UVs indexed apart, so importers keep the surface connected.
    ply = trimesh.load(tmp_path / "avatar.ply", force="mesh", process=False)
    assert len(ply.vertices) == len(np.unique(mesh.vertices, axis=0)) and ply.is_watertight == closed.is_watertight
    obj_lines = (tmp_path / "avatar.obj").read_text().splitlines()
    counts = {kind: sum(line.startswith(kind + " ") for line in obj_lines) for kind in ("v", "vt", "vn", "f")}
    assert counts == {"v": len(ply.vertices), "vt": len(mesh.vertices), "vn": len(ply.vertices), "f": len(mesh.faces)}
    # glTF's metallicFactor defaults to 1 (skin shown as metal): the material says 0.
    import json
    import struct

    data = (tmp_path / "avatar.glb").read_bytes()
    document = json.loads(data[20:20 + struct.unpack("<I", data[12:16])[0]])
    assert document["materials"][0]["pbrMetallicRoughness"]["metallicFactor"] == 0
    engine_frame = trimesh.load(export_mesh(mesh, tmp_path / "z_up.ply", up="z"), force="mesh", process=False)
    assert cKDTree(engine_frame.vertices).query(mesh.vertices)[0].max() < 1e-6
    # a mesh in a Y-up body frame (SMPL-X) is written Y up as it is
    y_up_frame = trimesh.load(export_mesh(mesh, tmp_path / "y_frame.ply", frame_up="y"), force="mesh", process=False)
    assert cKDTree(y_up_frame.vertices).query(mesh.vertices)[0].max() < 1e-6
    with pytest.raises(ValueError, match="Cannot export"):
        export_mesh(mesh, tmp_path / "avatar.fbx")
    # Two textured OBJs in one folder keep their own material and texture files.
    export_mesh(mesh, tmp_path / "second.obj")
    assert (tmp_path / "avatar.mtl").is_file() and (tmp_path / "second.mtl").is_file()
    assert "map_Kd second.png" in (tmp_path / "second.mtl").read_text()
    assert "mtllib avatar.mtl" in (tmp_path / "avatar.obj").read_text()
    # A .gltf holds its buffers and texture: a second one in the folder leaves the first whole.
    export_mesh(mesh, tmp_path / "second.gltf")
    assert len(load_scan(tmp_path / "avatar.gltf", units="m").faces) == len(mesh.faces)
    assert not list(tmp_path.glob("*.bin")) and not list(tmp_path.glob(".*.partial"))


def test_progress_fractions_never_go_back(avatar):
    # The narrow band's levels, then marching cubes, atlas, baking, colours: one rising bar.
    progress = []
    run_steps(extract_steps(avatar, voxel_size=0.03, levels=3, texture_size=64, atlas_faces=2000), progress.append)
    fractions = [p.fraction for p in progress]
    assert any(p.message.startswith("narrow band") for p in progress) and fractions[-1] == 1.0
    assert all(a <= b for a, b in zip(fractions, fractions[1:])), [(p.message, p.fraction) for p in progress]


def test_cancelled_extract_leaves_avatar_unchanged(avatar, monkeypatch):
    import core.workflow.extract as extract

    meshed = []  # a spy on the stage after the narrow band: it still runs when called
    real_marching_cubes = extract.marching_cubes

    def spied_marching_cubes(*args):
        meshed.append(1)
        return real_marching_cubes(*args)

    monkeypatch.setattr(extract, "marching_cubes", spied_marching_cubes)
    before = [t.detach().clone() for t in (avatar.geometry_codebook, avatar.texture_codebook, avatar.body_vertices)]
    steps = extract_steps(avatar, voxel_size=0.03)
    progress = [next(steps), next(steps)]
    assert progress[0].message.startswith("grid") and progress[1].message.startswith("narrow band")
    steps.close()
    # Closed in the narrow band: the generator is finished and no later stage ran.
    with pytest.raises(StopIteration):
        next(steps)
    assert meshed == []
    after = (avatar.geometry_codebook, avatar.texture_codebook, avatar.body_vertices)
    assert all(torch.equal(a, b.detach()) for a, b in zip(before, after))
    # The spy does see the stage in a run that is not closed.
    run_steps(extract_steps(avatar, voxel_size=0.03, atlas=False))
    assert meshed == [1]


def test_a_surface_cut_by_the_grid_is_closed_and_flagged(avatar):
    # No padding and a resolution (spread over the bounds, not rounded outward): the clothed
    # surface passes the body's bounds and meets the grid's border, where marching cubes alone
    # leaves holes.
    cut_options = dict(resolution=(49, 33, 97), atlas=False, padding=0.0)
    progress = []
    cut = run_steps(extract_steps(avatar, **cut_options), progress.append)
    whole = run_steps(extract_steps(avatar, voxel_size=VOXEL, atlas=False))
    assert cut.capped_at_border and progress[-1].values["capped_at_border"]
    assert not whole.capped_at_border
    for mesh in (cut, whole):
        tri = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
        assert tri.is_watertight and tri.volume > 0  # closed, and wound outward
    grid = make_grid(avatar.body_vertices.numpy(), cut_options["resolution"], padding=0.0, levels=4)
    high = grid.low + (np.array(grid.counts) - 1) * grid.spacing
    beyond = np.maximum(grid.low - cut.vertices, cut.vertices - high) / grid.spacing
    assert 0 < beyond.max() <= 1 + 1e-4  # the cap lies in the frame's voxel


def test_subdivided_vertex_coloured_mesh(avatar):
    from core.workflow.extract import ExtractOptions

    coarse = run_steps(extract_steps(avatar, voxel_size=0.02, atlas=False))
    fine = run_steps(extract_steps(avatar, voxel_size=0.02, atlas=False, subdivide=True))
    assert len(fine.faces) == 4 * len(coarse.faces)
    fine_sdf, coarse_sdf = (avatar.sdf(torch.as_tensor(m.vertices, dtype=avatar.body_vertices.dtype)).abs()
                            for m in (fine, coarse))
    # projected onto the zero level (a Newton step) instead of the grid's linear interpolation
    assert fine_sdf.median() < 0.1 * coarse_sdf.median()
    assert fine_sdf.quantile(0.99) <= coarse_sdf.quantile(0.99)
    with pytest.raises(ValueError, match="atlas=False"):
        ExtractOptions(subdivide=True)


def test_decimation_for_the_atlas_keeps_every_piece_unless_asked_for_the_largest():
    """largest_component=False keeps separate pieces through the atlas's decimation too (the
    closed decimation kept the largest one only), each closed."""
    from core.workflow.extract import decimate

    big, small = trimesh.creation.icosphere(subdivisions=5, radius=0.5), trimesh.creation.icosphere(4, radius=0.2)
    vertices = np.concatenate([big.vertices, small.vertices + [1.0, 0, 0]])
    faces = np.concatenate([big.faces, small.faces + len(big.vertices)])
    for largest, pieces in ((False, 2), (True, 1)):
        kept_v, kept_f = decimate(vertices, faces, 3000, 0.02, largest_piece=largest)
        mesh = trimesh.Trimesh(kept_v, kept_f, process=False)
        assert len(mesh.split(only_watertight=True)) == pieces and mesh.is_watertight, largest


def test_an_open_surface_is_decimated_once(monkeypatch):
    """No setting closes an open surface: it used to be decimated six times (each try, its rounds
    and the fallback), 2.5 s instead of 0.4 on 295k faces."""
    import fast_simplification

    from core.workflow.extract import decimate

    sphere = trimesh.creation.icosphere(subdivisions=5, radius=0.5)
    faces = sphere.faces[sphere.triangles_center[:, 2] < 0.3]  # a cap cut off: open
    calls = []
    simplify = fast_simplification.simplify
    monkeypatch.setattr(fast_simplification, "simplify", lambda *a, **k: calls.append(1) or simplify(*a, **k))
    kept_v, kept_f = decimate(sphere.vertices, faces, 3000, 0.02)
    assert len(calls) == 1 and 2500 < len(kept_f) < 3500
    assert not trimesh.Trimesh(kept_v, kept_f, process=False).is_watertight


def test_vertex_colours_are_written_linear_in_gltf_and_srgb_in_ply(avatar, tmp_path):
    """glTF's COLOR_0 is linear by its spec (an sRGB one shows washed out in viewers), PLY's is
    sRGB; both load back as the mesh's own (sRGB) colours."""
    mesh = run_steps(extract_steps(avatar, voxel_size=0.03, atlas=False))
    srgb = np.clip(mesh.vertex_colors, 0, 1).astype(np.float64)
    linear = np.where(srgb <= 0.04045, srgb / 12.92, ((srgb + 0.055) / 1.055) ** 2.4)  # IEC 61966-2-1
    for suffix, written in ((".glb", linear), (".ply", srgb)):
        path = export_mesh(mesh, tmp_path / f"coloured{suffix}")
        raw = trimesh.load(path, force="mesh", process=False).visual.vertex_colors[:, :3] / 255.0
        back = load_scan(path, units="m")
        order = cKDTree(back.vertices).query(mesh.vertices)[1]  # both in the engine frame
        np.testing.assert_allclose(raw.mean(0), written.mean(0), atol=1 / 255, err_msg=suffix)
        # 8-bit linear steps are coarse in the darks: up to 5/255 of sRGB there
        np.testing.assert_allclose(back.vertex_colors[order], srgb, atol=(5 if suffix == ".glb" else 1) / 255,
                                   err_msg=suffix)


def test_grid_options_and_refusals(avatar):
    vertices = avatar.body_vertices.numpy()
    grid = make_grid(vertices, levels=4)
    # More padding (as the capped-surface warning advises) widens the default grid, not its voxels.
    wide = make_grid(vertices, padding=0.5, levels=4)
    np.testing.assert_array_equal(wide.spacing, grid.spacing)
    assert all(w > g for w, g in zip(wide.counts, grid.counts))
    widest = make_grid(vertices, padding=1.0, levels=4)  # past the grid's cap at those voxels: the finest under it
    assert widest.size <= MAX_GRID_POINTS and widest.spacing[0] < 0.006  # 5 mm here, 10.6 mm before
    assert 1 <= grid.size / 300 ** 3 < 1.25 and all((c - 1) % 16 == 0 for c in grid.counts)
    per_axis = make_grid(vertices, resolution=(33, 17, 65))
    assert per_axis.counts == (33, 17, 65)
    with pytest.raises(ValueError, match="not both"):
        make_grid(vertices, resolution=10, voxel_size=0.01)
    with pytest.raises(ValueError, match=">= 2"):
        make_grid(vertices, resolution=1)
    # A count off the coarse-to-fine step is rounded up and spread over the same bounds (finer).
    low, high = vertices.min(0) - 0.1, vertices.max(0) + 0.1
    for resolution in (2, 18, (2, 3, 5)):
        rounded = make_grid(vertices, resolution=resolution, padding=0.1, levels=4)
        far_corner = rounded.low + (np.array(rounded.counts) - 1) * rounded.spacing
        np.testing.assert_allclose(rounded.low, low, atol=1e-9)
        np.testing.assert_allclose(far_corner, high, atol=1e-9)
    for bad in (2.5, (10, 10), "20"):
        with pytest.raises(ValueError, match="resolution must be an integer"):
            make_grid(vertices, resolution=bad)
    for bad in (0.0, -0.01, float("inf"), float("nan")):
        with pytest.raises(ValueError, match="voxel_size must be a positive length"):
            make_grid(vertices, voxel_size=bad)
    thinnest = (vertices.max(0) - vertices.min(0)).min() + 2 * EXTRACT_PADDING
    make_grid(vertices, voxel_size=thinnest / 2)
    with pytest.raises(ValueError, match=r"more than half the padded body's thinnest side .* in metres"):
        make_grid(vertices, voxel_size=thinnest / 2 * 1.001)  # a size in cm read as m: no point inside the body
    with pytest.raises(ValueError, match=r"more than this machine should hold \(2\.5e\+08 points\).* at least \d\.\d mm"):
        make_grid(vertices, voxel_size=0.001)  # 1 mm: 5 GB of volume alone, refused before any work
    # The size the refusal suggests is accepted, and a tenth of a millimetre less is not, for
    # person-sized boxes and coarse-to-fine steps (the grid's rounding counts)
    rng = np.random.default_rng(0)
    for corner in [np.array([0.6, 0.35, 1.75]), *rng.uniform([0.3, 0.2, 1.2], [1.2, 0.8, 2.2], (30, 3))]:
        box = np.stack([np.zeros(3), corner])
        for levels in (0, 4):
            with pytest.raises(ValueError, match="at least") as refused:
                make_grid(box, voxel_size=0.0005, padding=0.05, levels=levels)
            suggested = float(re.search(r"at least (\d+\.\d) mm", str(refused.value)).group(1)) / 1000
            make_grid(box, voxel_size=suggested, padding=0.05, levels=levels)
            with pytest.raises(ValueError, match="at least"):
                make_grid(box, voxel_size=suggested - 1e-4, padding=0.05, levels=levels)
    # The finest coarse-to-fine start still fits the limit; one level more never can (its refusal
    # used to search for a voxel size for ever).
    assert make_grid(box, voxel_size=0.05, levels=9).counts == (513, 513, 513)
    with pytest.raises(ValueError, match="levels must be 0 to 9, got 10"):
        make_grid(box, voxel_size=0.05, levels=10)
    for options in ({"texture_size": 0}, {"texture_size": 16384}, {"atlas_faces": 3}, {"levels": -1},
                    {"levels": 10}, {"padding": -0.5}):
        with pytest.raises(ValueError, match="ExtractOptions out of range: " + next(iter(options))):
            ExtractOptions(**options)


def test_marching_cubes_winds_its_triangles_outward():
    """As its docstring says (it wound them inward, which the extraction's orientation undid)."""
    from core.scan.io import signed_volume
    from core.workflow.extract import marching_cubes

    grid = make_grid(np.array([[-0.3, -0.3, -0.3], [0.3, 0.3, 0.3]]), resolution=33, padding=0.05, levels=0)
    axes = [grid.low[k] + grid.spacing[k] * np.arange(grid.counts[k]) for k in range(3)]
    points = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
    vertices, faces, capped = marching_cubes(np.linalg.norm(points, axis=-1) - 0.25, grid)
    assert not capped and signed_volume(vertices, faces) == pytest.approx(4 / 3 * np.pi * 0.25 ** 3, rel=0.02)


def test_charts_thinner_than_a_texel_are_baked_not_left_black(avatar):
    """At 64 px many faces (whole thin charts) cover no texel centre, and without seam padding
    nothing reaches them: the texel under each one's UV centroid must hold a baked colour, not
    the black background."""
    mesh = run_steps(extract_steps(avatar, voxel_size=0.015, texture_size=64, atlas_faces=4000, seam_padding=0))
    centre = mesh.uv[mesh.faces].astype(np.float64).mean(axis=1)
    rows = np.clip(np.floor((1.0 - centre[:, 1]) * 64), 0, 63).astype(int)
    cols = np.clip(np.floor(centre[:, 0] * 64), 0, 63).astype(int)
    covered = np.zeros(len(mesh.faces), bool)
    for _, _, face, _ in rasterize_uv(mesh.uv, mesh.faces, 64):
        covered[face] = True
    assert (~covered).sum() > 10  # the case at hand
    assert not (mesh.texture[rows[~covered], cols[~covered]] == 0).all(axis=1).any()
