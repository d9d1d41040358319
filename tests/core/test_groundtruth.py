"""Ground-truth sampling and its cache: exact distances on a watertight mesh, signs that survive a
hole, colours from the texture, cache hits/invalidation/budget, a 1M-face scan."""
from pathlib import Path

import numpy as np
import pytest
import trimesh

from core.groundtruth import BYTES_PER_POINT, KINDS, SamplingConfig, cached_ground_truth, points_for_budget, \
    sample_ground_truth
from core.scan.io import Scan, load_scan, save_scan
from core.synth.texture import _cell_barycentrics, atlas


def _box_sdf(p, half):
    q = np.abs(p) - half
    return np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(axis=1), 0)


def test_signed_distance_matches_exact_box():
    half = np.array([0.3, 0.2, 0.8])
    box = trimesh.creation.box(extents=2 * half).subdivide().subdivide()
    scan = Scan(np.asarray(box.vertices), np.asarray(box.faces))
    truth = sample_ground_truth(scan, 20_000, config=SamplingConfig(sigma=0.05))
    np.testing.assert_allclose(truth.sdf, _box_sdf(truth.points.astype(np.float64), half), atol=2e-6)
    assert (truth.sdf < 0).mean() > 0.2 and (truth.sdf > 0).mean() > 0.2
    on = truth.kind == KINDS.index("surface")
    assert np.allclose(np.linalg.norm(truth.normals, axis=1), 1, atol=1e-5)
    assert np.all(np.abs(truth.sdf[on]) == 0)
    # Normals are interpolated vertex normals: in the middle half of each side, whose triangles
    # have no vertex on an edge of the box, each is the side's outward axis.
    p = truth.points[on].astype(np.float64) / half
    side = np.abs(p).argmax(axis=1)
    in_plane = np.abs(p).copy()
    in_plane[np.arange(len(p)), side] = 0
    middle = in_plane.max(axis=1) < 0.45
    assert middle.sum() > 0.15 * on.sum()
    outward = np.zeros((middle.sum(), 3))
    outward[np.arange(len(outward)), side[middle]] = np.sign(p[middle, side[middle]])
    np.testing.assert_allclose(truth.normals[on][middle], outward, atol=1e-5)


def test_a_point_without_a_closest_point_is_refused_not_put_on_face_0():
    from core.scan.distance import MeshQuery

    box = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    query = MeshQuery(np.asarray(box.vertices), np.asarray(box.faces))
    assert np.allclose(query.closest(np.array([[2.0, 0.0, 0.0]]), sign="normal").distance, 1.5)
    with pytest.raises(ValueError, match=r"1 query points have no closest point on the mesh \(NaN or over 1e8 m "
                                         r"away\), e.g. \[nan, 0.0, 0.0\]"):
        query.closest(np.array([[2.0, 0.0, 0.0], [np.nan, 0.0, 0.0]]))


def test_big_query_batches_are_answered_in_the_callers_order():
    """From SPATIAL_ORDER_FROM points on, MeshQuery walks the points cell by cell, over two chunks
    here: every row's answer must still be its own point's (batches below the threshold are not
    reordered), and match libigl's exact closest points."""
    import igl

    from core.query import SPATIAL_ORDER_FROM
    from core.scan.distance import CHUNK, MeshQuery, interpolate

    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.5)
    vertices, faces = np.asarray(sphere.vertices), np.asarray(sphere.faces)
    count = CHUNK + SPATIAL_ORDER_FROM
    points = np.random.default_rng(3).normal(0.0, 0.4, (count, 3))
    query = MeshQuery(vertices, faces)
    whole = query.closest(points, sign="normal")
    small = SPATIAL_ORDER_FROM // 2
    parts = [query.closest(points[k:k + small], sign="normal") for k in range(0, count, small)]
    np.testing.assert_array_equal(whole.face, np.concatenate([part.face for part in parts]))
    np.testing.assert_array_equal(whole.distance, np.concatenate([part.distance for part in parts]))
    np.testing.assert_array_equal(whole.barycentric, np.concatenate([part.barycentric for part in parts]))
    exact = np.sqrt(igl.point_mesh_squared_distance(points, vertices, faces.astype(np.int64))[0])
    np.testing.assert_allclose(np.abs(whole.distance), exact, atol=1e-6)
    point = interpolate(vertices, faces, whole)
    np.testing.assert_allclose(np.linalg.norm(point - points, axis=1), exact, atol=1e-6)


def test_sampling_memory_per_point_stays_near_the_stored_bytes():
    """Samples are built chunk by chunk straight into the result's float32/uint8 arrays: each
    extra point costs its 32 stored bytes and its share of the random draws (~45 bytes in all),
    not the float64 intermediates of all points at once (~250 bytes, 12-15x the budget in RSS on
    a 40k-face scan). Measured as the growth of numpy's traced peak from N to 2N points, past the
    fixed cost of one chunk."""
    import tracemalloc

    sphere = trimesh.creation.icosphere(subdivisions=3)
    scan = Scan(np.asarray(sphere.vertices), np.asarray(sphere.faces))
    sample_ground_truth(scan, 2000)  # warp's and libigl's one-time set-up, outside the measure

    def peak(count: int) -> int:
        tracemalloc.start()
        try:
            sample_ground_truth(scan, count)
            return tracemalloc.get_traced_memory()[1]
        finally:
            tracemalloc.stop()

    per_point = (peak(600_000) - peak(300_000)) / 300_000
    assert per_point < 2 * BYTES_PER_POINT, f"{per_point:.0f} bytes per point"


def test_winding_signs_at_utm_coordinates_match_those_at_the_origin():
    """A scan in UTM coordinates (~500 km east, 5000 km north): libigl's winding number is taken
    relative to the mesh's centre, like the BVH's distances (uncentred, 13 % of these signs flipped)."""
    from core.scan.distance import MeshQuery

    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.5)
    vertices, faces = np.asarray(sphere.vertices), np.asarray(sphere.faces)
    points = np.random.default_rng(0).normal(0.0, 0.4, (20_000, 3))
    offset = np.array([5e5, 5e6, 100.0])
    here = MeshQuery(vertices, faces).closest(points, sign="winding").distance
    far = MeshQuery(vertices + offset, faces).closest(points + offset, sign="winding").distance
    assert 0.2 < (here < 0).mean() < 0.8
    np.testing.assert_array_equal(np.sign(far), np.sign(here))
    np.testing.assert_allclose(far, here, atol=1e-6)


def test_sign_survives_a_hole():
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=0.5)
    centres = sphere.triangles_center
    holed = Scan(np.asarray(sphere.vertices), np.asarray(sphere.faces)[centres[:, 2] < 0.4])  # cap cut off
    truth = sample_ground_truth(holed, 30_000, config=SamplingConfig(sigma=0.03))
    p = truth.points.astype(np.float64)
    exact = np.linalg.norm(p, axis=1) - 0.5
    far_from_hole = np.linalg.norm(p - [0, 0, 0.5], axis=1) > 0.4
    clear = far_from_hole & (np.abs(exact) > 0.002)  # the tessellation is within 1 mm of the sphere
    assert clear.sum() > 10_000
    assert np.mean(np.sign(truth.sdf[clear]) == np.sign(exact[clear])) == 1.0


def _painted_sphere(resolution=1024):
    """A sphere whose texture holds colour = (position + 0.5), painted texel by texel."""
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.5)
    vertices, faces = np.asarray(sphere.vertices), np.asarray(sphere.faces)
    face_uvs, cell = atlas(len(faces), resolution)
    positions = np.einsum("tk,fkc->ftc", _cell_barycentrics(cell), vertices[faces])
    cols = int(np.ceil(np.sqrt(len(faces))))
    image = np.zeros((resolution, resolution, 3), np.uint8)
    for f in range(len(faces)):
        row, col = divmod(f, cols)
        block = np.clip(positions[f].reshape(cell, cell, 3) + 0.5, 0, 1)
        image[row * cell:(row + 1) * cell, col * cell:(col + 1) * cell] = np.round(block * 255)
    return Scan(vertices, faces, face_uvs.astype(np.float32), image)


def test_colours_match_the_texture(tmp_path):
    scan = _painted_sphere()
    save_scan(scan, tmp_path / "painted.obj", up="z")  # and back through a real OBJ + MTL + PNG
    for source in (scan, load_scan(tmp_path / "painted.obj", up="z")):
        truth = sample_ground_truth(source, 10_000)
        on = truth.kind == KINDS.index("surface")
        expected = np.clip(truth.points[on] + 0.5, 0, 1) * 255
        assert np.abs(truth.rgb[on].astype(float) - expected).max() < 3.0
        near = truth.kind == KINDS.index("near")  # off-surface points take the closest point's colour
        closest = truth.points[near] - truth.sdf[near, None] * truth.normals[near]
        assert np.median(np.abs(truth.rgb[near] - (np.clip(closest + 0.5, 0, 1) * 255)).max(axis=1)) < 3.0


def test_cache_hit_budget_and_invalidation(synth_records, anny, tmp_path):
    scan, body = synth_records[0].load()
    vertices = body.posed_vertices(anny)
    budget = 4 * 2**20
    first = cached_ground_truth(scan, vertices, anny.faces, budget_bytes=budget, cache_dir=tmp_path)
    assert not first.from_cache and len(first) == points_for_budget(budget)
    assert set(np.unique(first.kind)) == {0, 1, 2, 3}
    folder = next(p for p in tmp_path.iterdir() if not p.name.startswith("."))
    assert sum(f.stat().st_size for f in folder.iterdir()) <= budget
    second = cached_ground_truth(scan, vertices, anny.faces, budget_bytes=budget, cache_dir=tmp_path)
    assert second.from_cache
    np.testing.assert_array_equal(second.sdf, first.sdf)
    # The same file reached by another path (relative, as a dataset folder gives it): the same entry.
    import dataclasses
    import os

    relative = dataclasses.replace(scan, source=Path(os.path.relpath(scan.source)))
    assert cached_ground_truth(relative, vertices, anny.faces, budget_bytes=budget, cache_dir=tmp_path).from_cache
    # The scan file changes (a vertex moves): the cache for that file is recomputed in place.
    scan.vertices = scan.vertices.copy()
    scan.vertices[0] += 0.01
    third = cached_ground_truth(scan, vertices, anny.faces, budget_bytes=budget, cache_dir=tmp_path)
    assert not third.from_cache
    assert len([p for p in tmp_path.iterdir() if not p.name.startswith(".")]) == 1
    smaller = cached_ground_truth(scan, vertices, anny.faces, budget_bytes=budget // 2, cache_dir=tmp_path)
    assert not smaller.from_cache and len(smaller) == points_for_budget(budget // 2)
    (entry,) = [p for p in tmp_path.iterdir() if not p.name.startswith(".") and p != folder]  # its own entry
    assert sum(f.stat().st_size for f in entry.iterdir()) <= budget // 2
    batch = smaller.batch(512, np.random.default_rng(0))
    assert batch["points"].shape == (512, 3) and batch["rgb"].max() <= 1.0
    # Body samples sit around the body: body-surface points moved by N(0, 5 cm) per axis, so at
    # least P(chi_3 <= 3) = 97.1 % of them lie within 15 cm of the body surface (closer when the
    # offset runs along it), and they are off the surface, not on it.
    body_points = smaller.points[smaller.kind == KINDS.index("body")]
    assert len(body_points) > 0.15 * len(smaller)
    from core.scan.distance import MeshQuery

    to_body = MeshQuery(vertices, anny.faces).closest(body_points).distance
    assert np.mean(to_body < 0.15) > 0.95 and np.median(to_body) > 0.01
    with pytest.raises(ValueError, match="budget"):
        points_for_budget(1000)


def test_million_face_scan_with_progress(synth_records):
    """A generated scan subdivided to 1.3M faces (same surface, so the same distances)."""
    scan, _ = synth_records[0].load()
    vertices, faces = scan.vertices, scan.faces
    for _ in range(3):
        vertices, faces = trimesh.remesh.subdivide(vertices, faces)
    huge = Scan(vertices, faces)
    calls = []
    truth = sample_ground_truth(huge, 150_000, progress=lambda done, total: calls.append((done, total)))
    assert len(huge.faces) > 1_000_000 and len(calls) >= 3 and calls[-1][0] == calls[-1][1]
    from core.scan.distance import MeshQuery

    off = truth.kind != KINDS.index("surface")
    reference = MeshQuery(scan.vertices, scan.faces).closest(truth.points[off], sign="winding").distance
    np.testing.assert_allclose(truth.sdf[off], reference, atol=1e-5)



@pytest.mark.parametrize("damage", ["truncated meta.json", "truncated points.npy", "missing sdf.npy",
                                    "short kind.npy"])
def test_an_unreadable_cache_entry_is_recomputed(damage, tmp_path, caplog):
    """A crash or full disk can leave an entry cut short: it is recomputed (with a warning), not a
    failure of every later train or evaluate until someone deletes it."""
    box = trimesh.creation.box(extents=(0.4, 0.3, 1.6)).subdivide()
    scan = Scan(np.asarray(box.vertices), np.asarray(box.faces))
    first = cached_ground_truth(scan, budget_bytes=2**20, cache_dir=tmp_path)
    (folder,) = tmp_path.iterdir()
    name = damage.split()[-1]
    if damage.startswith("truncated"):
        data = (folder / name).read_bytes()
        (folder / name).write_bytes(data[: len(data) // 2])
    elif damage.startswith("missing"):
        (folder / name).unlink()
    else:  # a whole .npy of the wrong length
        np.save(folder / name, np.asarray(first.kind[:10]))
    again = cached_ground_truth(scan, budget_bytes=2**20, cache_dir=tmp_path)
    assert not again.from_cache and f"ground-truth cache entry {folder} is unreadable" in caplog.text
    np.testing.assert_array_equal(again.sdf, first.sdf)
    assert cached_ground_truth(scan, budget_bytes=2**20, cache_dir=tmp_path).from_cache
    assert [p.name for p in tmp_path.iterdir()] == [folder.name]


def test_an_interrupted_cache_write_leaves_no_staging_folder(tmp_path, monkeypatch):
    box = trimesh.creation.box(extents=(0.4, 0.3, 1.6)).subdivide()
    scan = Scan(np.asarray(box.vertices), np.asarray(box.faces))
    real_save, saved = np.save, []

    def interrupted_save(path, array, *args, **kwargs):
        saved.append(path)
        if len(saved) == 2:
            raise KeyboardInterrupt
        real_save(path, array, *args, **kwargs)

    monkeypatch.setattr(np, "save", interrupted_save)
    with pytest.raises(KeyboardInterrupt):
        cached_ground_truth(scan, budget_bytes=2**20, cache_dir=tmp_path)
    assert list(tmp_path.iterdir()) == []
    monkeypatch.setattr(np, "save", real_save)
    assert not cached_ground_truth(scan, budget_bytes=2**20, cache_dir=tmp_path).from_cache
    assert cached_ground_truth(scan, budget_bytes=2**20, cache_dir=tmp_path).from_cache


def test_a_stale_entry_replaced_by_another_process_meanwhile_is_kept(tmp_path, monkeypatch):
    """Two processes (torchrun ranks) find the same stale entry and both sample the scan: the one
    that finishes second finds the other's new entry in place of the stale one and keeps it,
    instead of removing an entry that another process has just written (and may be reading)."""
    box = trimesh.creation.box(extents=(0.4, 0.3, 1.6)).subdivide()
    scan = Scan(np.asarray(box.vertices), np.asarray(box.faces))
    first = cached_ground_truth(scan, budget_bytes=2**20, cache_dir=tmp_path)
    (folder,) = tmp_path.iterdir()
    (folder / "meta.json").write_text("{}")  # stale: written for other settings
    real_save, others = np.save, []

    def save_after_the_other_fill(*args, **kwargs):  # the first process has sampled, the other has not yet
        if not others:
            others.append(None)
            others[0] = cached_ground_truth(scan, budget_bytes=2**20, cache_dir=tmp_path)
        return real_save(*args, **kwargs)

    monkeypatch.setattr(np, "save", save_after_the_other_fill)
    second = cached_ground_truth(scan, budget_bytes=2**20, cache_dir=tmp_path)
    monkeypatch.setattr(np, "save", real_save)
    assert not others[0].from_cache and second.from_cache  # the other process's entry, read back
    np.testing.assert_array_equal(second.sdf, first.sdf)
    assert [p.name for p in tmp_path.iterdir()] == [folder.name]
    assert cached_ground_truth(scan, budget_bytes=2**20, cache_dir=tmp_path).from_cache
