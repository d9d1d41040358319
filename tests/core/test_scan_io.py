"""Scan and registered-body loading on generated scans: formats, units, up axis, layouts, bad input."""
import json
import logging
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from core.scan.io import Scan, clean_scan, load_scan, save_scan, signed_volume, vertex_colours, z_up_to_y_up
from core.scan.layouts import THuman2, UnregisteredScanError, open_dataset, scan_record
from core.scan.registration import check_registration, load_body_mesh, load_body_params


@pytest.fixture(scope="module")
def loaded(synth_records):
    return synth_records[0].load()


def _match(reference: Scan, other: Scan):
    """Vertex map other -> reference (nearest position, must be one-to-one and within 1e-5 m) and
    face map other -> reference (same corners in the same cyclic order)."""
    from scipy.spatial import cKDTree

    distance, vertex_map = cKDTree(reference.vertices).query(other.vertices)
    assert distance.max() < 1e-5 and len(np.unique(vertex_map)) == len(reference.vertices)

    def keyed(faces):
        rolled = np.stack([np.roll(f, -int(np.argmin(f))) for f in faces])  # keeps orientation
        return {tuple(f): i for i, f in enumerate(rolled)}, rolled

    ref_keys, _ = keyed(reference.faces)
    _, other_faces = keyed(vertex_map[other.faces])
    face_map = np.array([ref_keys.get(tuple(f), -1) for f in other_faces])
    assert (face_map >= 0).all() and len(np.unique(face_map)) == len(reference.faces)
    # Corners of other's face i start at its smallest id; line the reference corners up the same way.
    return vertex_map, face_map


def test_three_formats_same_geometry_and_colours(loaded, tmp_path):
    scan, _ = loaded
    save_scan(scan, tmp_path / "s.ply")
    save_scan(scan, tmp_path / "s.glb")
    ply, glb = load_scan(tmp_path / "s.ply"), load_scan(tmp_path / "s.glb")
    assert ply.vertex_colors is not None and ply.texture is None
    assert glb.has_texture
    np.testing.assert_array_equal(glb.texture, scan.texture)  # written with a white base colour
    assert not any("base colour" in note for note in glb.notes)
    reference = vertex_colours(scan)
    for other in (ply, glb):
        vertex_map, face_map = _match(scan, other)  # same vertices, same triangles
        # Colours at every vertex: PLY's stored ones and GLB's texture lookups match the OBJ's.
        np.testing.assert_allclose(vertex_colours(other), reference[vertex_map], atol=1.5 / 255)
    # GLB keeps per-corner UVs: colours anywhere on the surface match, not only at vertices.
    rng = np.random.default_rng(0)
    points_faces = rng.integers(0, len(glb.faces), 2000)
    bary = rng.dirichlet(np.ones(3), len(points_faces))
    positions = np.einsum("nk,nkc->nc", bary, glb.vertices[glb.faces[points_faces]])
    from core.scan.distance import MeshQuery

    hit = MeshQuery(scan.vertices, scan.faces).closest(positions)
    np.testing.assert_array_equal(hit.face, face_map[points_faces])
    np.testing.assert_allclose(scan.colors_at(hit.face, hit.barycentric), glb.colors_at(points_faces, bary), atol=0.01)


def test_a_save_that_fails_leaves_the_files_it_would_replace(loaded, tmp_path):
    import resource

    scan, _ = loaded
    path = tmp_path / "scan.obj"
    save_scan(scan, path)
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    assert sorted(before) == ["scan.mtl", "scan.obj", "scan.png"]
    # A full disk after the .mtl and .png: the .obj (the largest) cannot be written whole.
    changed = Scan(scan.vertices + 0.01, scan.faces, scan.face_uvs, np.ascontiguousarray(scan.texture[::-1]))
    limit = int(1.1 * len(before["scan.png"])) + 4096  # the flipped image compresses to about the same size
    assert len(before["scan.obj"]) > limit
    limits = resource.getrlimit(resource.RLIMIT_FSIZE)
    resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limits[1]))  # Python ignores SIGXFSZ: the write raises
    try:
        with pytest.raises(OSError):
            save_scan(changed, path)
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, limits)
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before  # no new .png beside the old .obj
    assert save_scan(changed, path) and load_scan(path).texture.tolist() == changed.texture.tolist()


def test_relative_obj_indices_read_as_the_absolute_ones(synth_records, loaded, tmp_path):
    """OBJ allows negative face indices, counted back from the latest v / vt line: here every face
    follows its own corners. trimesh alone reads them as indices into the file's last vertices
    (every face on the last triangle)."""
    scan, _ = loaded
    source = synth_records[0].scan_path
    lines = source.read_text().splitlines()
    rows = {kind: [line for line in lines if line.startswith(kind + " ")] for kind in ("v", "vt", "f")}
    relative = [line for line in lines if line.split(" ", 1)[0] not in rows]  # mtllib, usemtl
    for face in rows["f"]:
        corners = [corner.split("/") for corner in face.split()[1:]]
        relative += [rows["v"][int(v) - 1] for v, _ in corners] + [rows["vt"][int(t) - 1] for _, t in corners]
        relative.append("f -3/-3 -2/-2 -1/-1")
    for suffix in (".mtl", ".png"):
        shutil.copy(source.with_suffix(suffix), tmp_path / f"{source.stem}{suffix}")
    (tmp_path / source.name).write_text("\n".join(relative) + "\n")
    other = load_scan(tmp_path / source.name)
    vertex_map, _ = _match(scan, other)  # same vertices, same triangles
    np.testing.assert_array_equal(other.texture, scan.texture)
    np.testing.assert_allclose(vertex_colours(other), vertex_colours(scan)[vertex_map], atol=1.5 / 255)


def test_units_detected_and_converted(loaded, tmp_path, caplog):
    scan, _ = loaded
    millimetres = Scan(scan.vertices * 1000.0, scan.faces, scan.face_uvs, scan.texture)
    save_scan(millimetres, tmp_path / "mm.obj")
    with caplog.at_level(logging.WARNING):
        back = load_scan(tmp_path / "mm.obj")
    assert any("in mm" in note and "converted to metres" in note for note in back.notes)
    assert any("converted to metres" in r.message for r in caplog.records)
    np.testing.assert_allclose(back.vertices, scan.vertices, atol=2e-6)
    with pytest.raises(ValueError, match="cannot tell the units"):
        huge = Scan(scan.vertices * 1e5, scan.faces)
        save_scan(huge, tmp_path / "huge.obj")
        load_scan(tmp_path / "huge.obj")


def test_a_scan_in_inches_loads_when_told_and_the_cm_note_says_so(loaded, tmp_path):
    """An adult in inches is a child's size in cm (67 in, 67 cm): read as cm by size, with a
    note naming inches; units='in' reads it as the metre original."""
    scan, _ = loaded
    save_scan(Scan(scan.vertices / 0.0254, scan.faces), tmp_path / "inches.ply")
    guessed = load_scan(tmp_path / "inches.ply")
    assert guessed.file_units == "cm"
    assert any("if the file is in inches, pass units='in'" in note for note in guessed.notes), guessed.notes
    told = load_scan(tmp_path / "inches.ply", units="in")
    assert told.file_units == "in" and not any("units='in'" in note for note in told.notes)
    np.testing.assert_allclose(told.vertices, scan.vertices, atol=1e-5)
    # A scan in cm of someone over 1.2 m is no inch size: no such note.
    save_scan(Scan(scan.vertices * 100, scan.faces), tmp_path / "cm.ply")
    notes = load_scan(tmp_path / "cm.ply").notes
    assert not any("units='in'" in note for note in notes), notes


def test_a_registration_in_inches_reads_its_scan_and_body_in_inches(synth_records, tmp_path):
    """register's json records its units (scan_scale, metres per unit): a scan registered in
    inches loads in inches with units left to auto, scan and body as the metre originals."""
    from core.register import REGISTRATION_FORMAT
    from core.scan.io import body_obj_text

    record = synth_records[0]
    scan, registered = record.load()
    body_faces = np.array([[int(c.split("/")[0]) - 1 for c in line.split()[1:4]]
                           for line in record.body_mesh.read_text().splitlines() if line.startswith("f ")])
    save_scan(Scan(scan.vertices / 0.0254, scan.faces), tmp_path / "scan.ply")  # Y up, like the originals
    (tmp_path / "scan_smpl.obj").write_text(body_obj_text(z_up_to_y_up(registered.vertices) / 0.0254, body_faces))
    params = {"body": json.loads(record.body_params.read_text())["body"],
              "registration": {"format": REGISTRATION_FORMAT, "scan_scale": 0.0254, "up": "y"}}
    (tmp_path / "scan_smpl.json").write_text(json.dumps(params))
    inches, body = scan_record(tmp_path / "scan.ply").load()
    assert inches.file_units == "in" and not any("converted" in note for note in inches.notes)
    np.testing.assert_allclose(inches.vertices, scan.vertices, atol=1e-5)
    np.testing.assert_allclose(body.vertices, registered.vertices, atol=1e-5)


def test_y_up_files_become_z_up_and_bodies_follow(synth_records, loaded, anny):
    scan, body = loaded
    extent = np.ptp(scan.vertices, axis=0)
    assert extent[2] > 1.4 and extent[2] > extent[1]  # standing along Z, metres
    assert check_registration(scan, body.vertices) < 0.03
    # A floater 3 m away is not a difference of units (the sizes leave stray vertices out).
    floater = scan.vertices[scan.faces[0]] + [3.0, 0.0, 0.0]
    far = Scan(np.vstack([scan.vertices, floater]), np.vstack([scan.faces, len(scan.vertices) + np.arange(3)[None]]))
    assert check_registration(far, body.vertices) < 0.03
    # Nor is a scan cut at the knees (the shins 10 cm from it on average) a misregistration.
    z = scan.vertices[:, 2]
    cut = Scan(scan.vertices, scan.faces[(z[scan.faces] > z.min() + 0.28 * np.ptp(z)).all(axis=1)])
    assert check_registration(cut, body.vertices) < 0.03
    assert not cut.notes and not scan.notes  # no more than a skirt's hem far from the body
    # A floor 2 m across in the scan is fitted into the avatar: said so (a registration of a scan
    # without one passes the check).
    low = scan.vertices[:, 2].min()
    floor = np.array([[-1, -1, low], [1, -1, low], [1, 1, low], [-1, 1, low]], float)
    with_floor = Scan(np.vstack([scan.vertices, floor]),
                      np.vstack([scan.faces, len(scan.vertices) + np.array([[0, 1, 2], [0, 2, 3]])]))
    assert check_registration(with_floor, body.vertices) < 0.03
    assert any("of the scan's surface is more than 30 cm from the registered body (another object, such as a floor"
               in note for note in with_floor.notes), with_floor.notes
    # The parameters in the json pose Anny onto the same mesh as the _smpl.obj.
    params = load_body_params(synth_records[0].body_params)
    np.testing.assert_allclose(params.posed_vertices(anny), body.vertices, atol=2e-6)
    # Read as Z-up by mistake, the body lies down: the check says so.
    lying = load_body_mesh(synth_records[0].body_mesh, up="z")
    with pytest.raises(ValueError, match="not registered"):
        check_registration(scan, lying.vertices)


def test_thuman_layout(synth_records, tmp_path):
    record = synth_records[0]
    subject = tmp_path / "thuman" / "0525"
    scan, body = record.load()
    save_scan(scan, subject / "0525.obj")
    shutil.copy(record.body_mesh, subject / "mesh_smplx.obj")
    dataset = open_dataset(tmp_path / "thuman")
    assert isinstance(dataset, THuman2) and len(dataset) == 1
    loaded_scan, loaded_body = next(dataset.records()).load()
    np.testing.assert_allclose(loaded_scan.vertices, scan.vertices, atol=2e-6)
    np.testing.assert_allclose(loaded_body.vertices, body.vertices, atol=2e-6)
    with pytest.raises(ValueError, match="no CustomHumans"):
        open_dataset(tmp_path / "thuman" / "0525")
    # `python -m core register` writes <id>_smpl.obj / .json (what the unregistered-scan error asks
    # for): a dataset record takes that body before THuman2.0's own fit, as a single scan file does.
    registered = subject / "0525_smpl.obj"
    shutil.copy(record.body_mesh, registered)
    shutil.copy(record.body_params, subject / "0525_smpl.json")
    (subject / "mesh_smplx.obj").write_text("v 0 0 0\n")  # not even a mesh: must not be read
    in_dataset = next(open_dataset(tmp_path / "thuman").records())
    assert (in_dataset.body_mesh, in_dataset.body_params) == (registered, subject / "0525_smpl.json")
    single = scan_record(subject / "0525.obj")
    assert (single.body_mesh, single.body_params) == (in_dataset.body_mesh, in_dataset.body_params)
    np.testing.assert_allclose(in_dataset.load()[1].vertices, body.vertices, atol=2e-6)
    # With an SMPL-X body (10,475 vertices) the Y-up files keep their axes: SMPL-X's own frame.
    smplx = tmp_path / "smplx" / "0526"
    smplx.mkdir(parents=True)
    shutil.copy(subject / "0525.obj", smplx / "0526.obj")
    rows = body.vertices[np.arange(10475) % len(body.vertices)] @ np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]])
    (smplx / "mesh_smplx.obj").write_text("".join(f"v {x} {y} {z}\n" for x, y, z in rows))
    smplx_scan, smplx_body = next(open_dataset(tmp_path / "smplx").records()).load()
    assert smplx_body.kind == "smplx"
    assert not any("lies on its side" in note for note in smplx_scan.notes), smplx_scan.notes  # it stands, Y up
    np.testing.assert_allclose(smplx_scan.vertices, z_up_to_y_up(scan.vertices), atol=2e-6)
    np.testing.assert_allclose(smplx_body.vertices, rows, atol=2e-6)


def test_bad_input(loaded, tmp_path, anny, synth_records):
    scan, body = loaded
    (tmp_path / "empty.obj").write_text("# nothing\n")
    with pytest.raises(ValueError, match="no triangles"):
        load_scan(tmp_path / "empty.obj")
    with pytest.raises(FileNotFoundError):
        load_scan(tmp_path / "missing.obj")
    # NaNs in a file
    nan_file = tmp_path / "nan.obj"
    save_scan(Scan(scan.vertices, scan.faces), nan_file)
    text = nan_file.read_text()
    end = text.index("\n")  # the first line is the first vertex
    nan_file.write_text("v nan 0 0" + text[end:])
    with pytest.raises(ValueError, match="1 vertices of its triangles are NaN"):
        load_scan(nan_file)
    # ... but one no triangle uses (a depth camera's pixel without depth, kept in a PLY) is dropped,
    # like any unused vertex
    import trimesh

    trimesh.Trimesh(np.vstack([scan.vertices, np.full((1, 3), np.nan)]), scan.faces, process=False).export(
        tmp_path / "nan_unused.ply")
    assert np.isfinite(load_scan(tmp_path / "nan_unused.ply", up="z").vertices).all()
    # Missing texture: grey, and the warning names the file.
    save_scan(scan, tmp_path / "notex.obj")
    (tmp_path / "notex.png").unlink()
    grey = load_scan(tmp_path / "notex.obj")
    assert any("notex.png" in note and "grey" in note for note in grey.notes)
    assert np.allclose(grey.colors_at(np.arange(3), np.full((3, 3), 1 / 3)), 0.5)
    # Degenerate triangles are dropped with a note; all-degenerate is refused.
    faces = np.concatenate([scan.faces, [[0, 0, 1], [2, 2, 2]]])
    save_scan(Scan(scan.vertices, faces), tmp_path / "degenerate.ply")
    repaired = load_scan(tmp_path / "degenerate.ply")
    assert len(repaired.faces) == len(scan.faces) and any("degenerate" in n for n in repaired.notes)
    with pytest.raises(ValueError, match="degenerate"):
        from core.scan.io import clean_scan
        clean_scan(Scan(np.zeros((3, 3)), np.array([[0, 1, 2]])))
    # A body of another model, and a body in other units.
    with pytest.raises(ValueError, match="13718"):
        from core.scan.registration import RegisteredBody
        RegisteredBody("mesh", body.vertices[:5000]).posed_vertices(anny)
    with pytest.raises(ValueError, match="units differ"):
        check_registration(scan, body.vertices * 1000)
    with pytest.raises(ValueError, match="not registered"):
        check_registration(scan, body.vertices + [0.0, 1.0, 0.0])
    bad = tmp_path / "params.json"
    bad.write_text(json.dumps({"betas": [float("nan")] * 10}))
    with pytest.raises(ValueError, match="NaN"):
        load_body_params(bad)


def write_registered_scan(record, body, folder, name: str, root_translation) -> tuple[np.ndarray, dict]:
    """What `python -m core register --scan <name> --out <stem>_smpl.obj` leaves beside a scan:
    the record's scan moved with its body by a root translation, written as <name>, the posed body
    as <stem>_smpl.obj (file frame, Y up) and its parameters as <stem>_smpl.json. Returns the
    posed body (engine frame) and the parameters."""
    from core.scan.registration import RegisteredBody

    scan, registered = record.load()
    params = json.loads(record.body_params.read_text())["body"]
    params["pose"]["root_translation"] = list(root_translation)
    posed = RegisteredBody("anny", params=params).posed_vertices(body)
    shift = posed - registered.posed_vertices(body)  # a root translation moves the body rigidly
    assert np.ptp(shift, axis=0).max() < 1e-6 and np.linalg.norm(shift[0]) > 0.05
    save_scan(Scan(scan.vertices + shift[0], scan.faces, scan.face_uvs, scan.texture), folder / name)
    stem = folder / Path(name).stem
    lines = [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in z_up_to_y_up(posed)]
    Path(f"{stem}_smpl.obj").write_text("\n".join(lines + [f"f {a} {b} {c}" for a, b, c in body.faces + 1]) + "\n")
    Path(f"{stem}_smpl.json").write_text(json.dumps({"body": params, "registration": {"format": 1}}))
    return posed, params


def test_scan_record_finds_the_registered_body_beside_any_scan_file(synth_records, anny, tmp_path):
    # A PLY outside any dataset layout, registered the way `python -m core register` writes it;
    # a generator json of another pose beside it too: the parameters written with the mesh win.
    posed, params = write_registered_scan(synth_records[0], anny, tmp_path, "scan.ply", (0.1, 0.0, 0.05))
    shutil.copy(synth_records[0].body_params, tmp_path / "scan.json")
    record = scan_record(tmp_path / "scan.ply")
    assert record.body_mesh == tmp_path / "scan_smpl.obj" and record.body_params == tmp_path / "scan_smpl.json"
    scan, registered = record.load()
    np.testing.assert_allclose(registered.vertices, posed, atol=2e-6)
    assert registered.params == params
    from core.scan.registration import RegisteredBody

    np.testing.assert_allclose(RegisteredBody("anny", params=registered.params).posed_vertices(anny), posed, atol=1e-9)
    assert check_registration(scan, registered.vertices) < 0.03
    # The CustomHumans layout finds a registration's json too.
    subject = tmp_path / "dataset" / "0000"
    posed, _ = write_registered_scan(synth_records[0], anny, subject, "mesh-f00000.obj", (0.0, 0.1, 0.0))
    (found,) = open_dataset(tmp_path / "dataset").records()
    assert found.body_params == subject / "mesh-f00000_smpl.json"
    np.testing.assert_allclose(found.load()[1].posed_vertices(anny), posed, atol=2e-6)


def test_scan_record_refusals(synth_records, tmp_path):
    scan, _ = synth_records[0].load()
    save_scan(scan, tmp_path / "alone.glb")
    with pytest.raises(ValueError, match="alone.glb has no registered body.*python -m core register --scan .*alone.glb "
                                         "--out .*alone_smpl.obj"):
        scan_record(tmp_path / "alone.glb")
    # Another tool's alone.json beside it (a capture app's metadata) does not make it registered.
    (tmp_path / "alone.json").write_text(json.dumps({"device": "phone", "frames": 240}))
    with pytest.raises(UnregisteredScanError, match="alone.glb has no registered body"):
        scan_record(tmp_path / "alone.glb")
    (tmp_path / "alone.json").write_text("{ cut off")  # unreadable: taken, and loading names the problem
    with pytest.raises(ValueError, match="alone.json: the body parameters cannot be read"):
        scan_record(tmp_path / "alone.glb").load()
    with pytest.raises(FileNotFoundError, match="Scan file not found"):
        scan_record(tmp_path / "missing.ply")
    (tmp_path / "notes.txt").write_text("not a scan")
    with pytest.raises(ValueError, match="unsupported scan format"):
        scan_record(tmp_path / "notes.txt")
    body = synth_records[0].body_mesh  # picked by mistake: its own json would make it look registered
    with pytest.raises(ValueError, match=f"{body.name} is a registered body, not a scan: pick the scan beside it"):
        scan_record(body)


def test_bad_mesh_errors_say_how_to_repair(loaded, tmp_path, anny):
    """Scan loading, cleaning, GLB export and registration name the problem and the repair."""
    import trimesh

    from core.register import register
    from core.scan.io import clean_scan

    scan, _ = loaded
    trimesh.PointCloud(scan.vertices[:100]).export(str(tmp_path / "points.ply"))
    with pytest.raises(ValueError, match="no triangles .*: export a triangle mesh, or reconstruct a surface first"):
        load_scan(tmp_path / "points.ply")
    repair = ": re-export or repair the mesh"
    for vertices, faces, problem in ((np.zeros((0, 3)), np.zeros((0, 3), int), "the mesh is empty"),
                                     (np.eye(3), np.array([[0, 1, 5]]), "face indices point outside"),
                                     (np.eye(3), np.array([[0, 0, 1]]), "all 1 triangles are degenerate")):
        with pytest.raises(ValueError, match=f"{problem}.*{repair}"):
            clean_scan(Scan(vertices, faces))
    # The same from a file: a PLY's faces are checked before its pieces are welded by index.
    (tmp_path / "bad_index.ply").write_text(
        "ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\n"
        "element face 2\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n0 1 0\n0 0 1.7\n"
        "3 0 1 3\n3 0 2 9\n")
    with pytest.raises(ValueError, match=f"bad_index.ply: face indices point outside the 4 vertices{repair}"):
        load_scan(tmp_path / "bad_index.ply")
    with pytest.raises(ValueError, match="needs a textured scan: save this one as .ply .* or .obj"):
        save_scan(Scan(scan.vertices, scan.faces), tmp_path / "plain.glb")
    with pytest.raises(ValueError, match="up must be 'y' .* or 'z' .*, not 'Y'"):
        save_scan(scan, tmp_path / "upper.ply", up="Y")  # was written Z up
    assert not (tmp_path / "upper.ply").exists()
    assert not (tmp_path / "plain.glb").exists()

    person = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 1.7], [0.4, 0.0, 0.0], [0.0, 0.3, 0.0]])
    triangles = np.array([[0, 1, 2], [0, 1, 3], [0, 2, 3], [1, 2, 3]])
    for vertices, faces, message in ((person[:, :2], triangles, rf"must be an \(N, 3\) array.*{repair}"),
                                     (person, np.zeros((0, 3), int), "export a triangle mesh, or reconstruct"),
                                     (np.where(np.eye(4, 3) > 0, np.nan, person), triangles, f"NaN.*{repair}"),
                                     (person, triangles + 1, f"index vertices outside.*{repair}"),
                                     (person, np.array([[0, 0, 1]] * 4), f"no area.*{repair}")):
        with pytest.raises(ValueError, match=message):
            register(vertices, faces, anny)


def test_registered_body_errors_say_how_to_register_again(tmp_path, anny):
    from core.register import Registration
    from core.scan.registration import RegisteredBody

    again = "re-run python -m core register --scan S --out <stem>_smpl.obj"
    (tmp_path / "empty_smpl.obj").write_text("# no vertices\n")
    with pytest.raises(ValueError, match=f"no vertices in the registered body mesh: {again}"):
        load_body_mesh(tmp_path / "empty_smpl.obj")
    (tmp_path / "nan_smpl.obj").write_text("v nan 0 0\nv 0 1 0\nv 0 0 1\n")
    with pytest.raises(ValueError, match=f"NaN or infinite vertices: {again}"):
        load_body_mesh(tmp_path / "nan_smpl.obj")
    (tmp_path / "other.json").write_text(json.dumps({"height": 1.7}))
    with pytest.raises(ValueError, match=f"neither Anny parameters nor SMPL-X parameters .*: {again}"):
        load_body_params(tmp_path / "other.json")
    # SMPL-X fits that also store strings (gender) or nested values: only the numbers are read
    np.savez(tmp_path / "smplx_param.npz", betas=np.ones(10), body_pose=np.zeros(63), gender="male")
    assert set(load_body_params(tmp_path / "smplx_param.npz").params) == {"betas", "body_pose"}
    (tmp_path / "fit.json").write_text(json.dumps({"betas": [0.5] * 10, "gender": "female", "extra": {"a": 1}}))
    assert load_body_params(tmp_path / "fit.json").params["betas"].tolist() == [0.5] * 10
    smplx = RegisteredBody("smplx", params={"betas": np.zeros(10)}, source=tmp_path / "fit.json")
    with pytest.raises(ValueError, match=f"for a 'smplx' body, not 'anny': put the registered mesh beside them "
                                         rf"\(<stem>_smpl.obj, or mesh_smplx.obj for THuman2.0\), or {again} \(it registers to Anny\)"):
        smplx.posed_vertices(anny)
    with pytest.raises(ValueError, match="for a 'smplx' body, not anny: registration starts from anny parameters only"):
        Registration.from_json({"body": {"model": "smplx"}}, anny)


def test_degenerate_triangles_are_judged_by_the_scan_size_not_its_units():
    """A sliver whose height is 1e-13 of the scan's size is dropped in metres and in millimetres."""
    import trimesh

    from core.scan.io import clean_scan

    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.9)
    a, b = sphere.vertices[sphere.faces[0, :2]]
    across = np.cross(b - a, [0.0, 0.0, 1.0])
    sliver = (a + b) / 2 + 1.8e-13 * across / np.linalg.norm(across)
    for scale in (1.0, 1000.0):
        vertices = np.vstack([sphere.vertices, sliver]) * scale
        faces = np.vstack([sphere.faces, [sphere.faces[0, 0], sphere.faces[0, 1], len(sphere.vertices)]])
        cleaned = clean_scan(Scan(vertices, faces))
        assert len(cleaned.faces) == len(sphere.faces), scale
        assert any("dropped 1 degenerate" in n for n in cleaned.notes), scale


def test_an_inside_out_scan_is_turned_outwards(tmp_path):
    """A closed scan with inward triangles (a mirrored export) loads facing out, with a note,
    so that its ground truth is negative inside."""
    import trimesh

    from core.groundtruth import sample_ground_truth

    capsule = trimesh.creation.capsule(height=1.4, radius=0.15, count=[24, 24])
    inside_out = trimesh.Trimesh(capsule.vertices, capsule.faces[:, ::-1], process=False)
    inside_out.export(tmp_path / "inside_out.ply")
    scan = load_scan(tmp_path / "inside_out.ply", units="m", up="z")
    assert any("inside out" in note for note in scan.notes)
    truth = sample_ground_truth(scan, 20_000)
    axis = np.linalg.norm(truth.points[:, :2], axis=1)
    inner = (axis < 0.1) & (np.abs(truth.points[:, 2]) < 0.6)
    assert inner.sum() > 20 and (truth.sdf[inner] < 0).all()
    capsule.export(tmp_path / "outward.ply")
    assert not any("inside out" in note for note in load_scan(tmp_path / "outward.ply", units="m").notes)


def test_inside_out_is_judged_on_the_largest_piece_whatever_its_fill_or_floaters(anny):
    """A slim body in a T-pose fills under 5 % of its box, and a floater widens the box of the
    whole scan: neither may hide inward triangles, which turn every ground-truth sign."""
    import torch

    from core.register import tpose_rotations
    from core.scan.io import used_vertices

    slim = anny.rest({"weight": 0.0})
    t_pose = anny.pose(slim, torch.as_tensor(tpose_rotations(anny, slim))[None])[0].numpy()
    used, faces = used_vertices(anny.query_faces(), len(t_pose))  # the skin: closed
    body = t_pose[used]
    box = np.prod(np.ptp(body, axis=0))
    assert signed_volume(body, faces) < 0.05 * box  # the old rule's threshold, never reached inside out
    floater = body[:, 1].max() + np.array([[0.0, 0.6, 0.0], [0.01, 0.6, 0.0], [0.0, 0.6, 0.01]])
    with_floater = np.vstack([body, floater]), np.vstack([faces, len(body) + np.array([[0, 1, 2]])])
    for vertices, triangles in ((body, faces), with_floater):
        outward = clean_scan(Scan(vertices.copy(), triangles.copy()))
        assert not any("inside out" in note for note in outward.notes)
        turned = clean_scan(Scan(vertices.copy(), triangles[:, ::-1].copy()))
        assert any("inside out" in note for note in turned.notes)
        np.testing.assert_array_equal(turned.faces, triangles)


def test_a_separate_closed_piece_facing_inwards_is_turned_unless_it_is_a_cavity():
    """A shoe exported mirrored on its own faces inwards while the body faces out: its ground
    truth would be positive inside. That piece alone is turned; a closed inward piece inside the
    body (a cavity, which faces inwards by right) and the body stay as they were."""
    import trimesh

    body = trimesh.creation.capsule(height=1.4, radius=0.15, count=[24, 24])
    ball = trimesh.creation.icosphere(subdivisions=2, radius=0.05)
    pieces = [body.faces, ball.faces[:, ::-1] + len(body.vertices), ball.faces[:, ::-1] + len(body.vertices) + len(ball.vertices)]
    vertices = np.vstack([body.vertices, ball.vertices + [0.4, 0.0, -0.6], ball.vertices])  # the second ball: inside
    scan = clean_scan(Scan(vertices.copy(), np.vstack(pieces)))
    shoe = slice(len(body.faces), len(body.faces) + len(ball.faces))
    np.testing.assert_array_equal(scan.faces[shoe], pieces[1][:, ::-1])
    np.testing.assert_array_equal(scan.faces[:len(body.faces)], body.faces)
    np.testing.assert_array_equal(scan.faces[shoe.stop:], pieces[2])
    assert any(f"{len(ball.faces)} triangles of separate closed pieces faced inwards" in note for note in scan.notes)
    assert signed_volume(vertices, scan.faces[shoe]) > 0
    # The same mesh mirrored as a whole (the shoe now facing out, against the body) loads as the
    # same mesh: the body and the cavity turn, the shoe stays.
    mirrored = clean_scan(Scan(vertices.copy(), np.vstack(pieces)[:, ::-1].copy()))
    assert any(f"the mesh is inside out); turned to face outwards, but for {len(ball.faces)} triangles"
               in note for note in mirrored.notes), mirrored.notes
    np.testing.assert_array_equal(mirrored.faces, scan.faces)
    # Where a scan lies far from the origin (UTM-like coordinates) the cavity is still one.
    far = clean_scan(Scan(vertices + [5e5, 5e6, 0.0], np.vstack(pieces)))
    np.testing.assert_array_equal(far.faces, scan.faces)


def test_two_people_far_apart_are_named_as_such_not_as_unknown_units(loaded, tmp_path):
    """3 m apart, two people are 4 m across: too large for one in metres, too small in cm or mm.
    Two people in cm are not read as one in mm."""
    scan, _ = loaded
    vertices = np.concatenate([scan.vertices, scan.vertices + [3.0, 0, 0]])
    save_scan(Scan(vertices, np.concatenate([scan.faces, scan.faces + len(scan.vertices)])), tmp_path / "two.ply")
    with pytest.raises(ValueError, match=r"2 separate pieces, each the size of a person \(.* m\), .* "
                                         r"it looks like several people; crop the scan to one person"):
        load_scan(tmp_path / "two.ply")
    # In cm, 3.5 m apart, they are 400 across, which is a person's size in mm (a 17 cm person each).
    in_cm = np.concatenate([scan.vertices, scan.vertices + [3.5, 0, 0]]) * 100
    save_scan(Scan(in_cm, np.concatenate([scan.faces, scan.faces + len(scan.vertices)])), tmp_path / "two_cm.ply")
    with pytest.raises(ValueError, match=r"2 separate pieces, each the size of a person \(.* cm\), .* "
                                         r"it looks like several people"):
        load_scan(tmp_path / "two_cm.ply")
    save_scan(Scan(scan.vertices * 3, scan.faces), tmp_path / "giant.ply")  # one piece: the units message
    with pytest.raises(ValueError, match="cannot tell the units"):
        load_scan(tmp_path / "giant.ply")


def test_mixed_winding_is_made_consistent_and_the_signs_come_out_right(loaded, tmp_path):
    """A textured scan with 30 % of its triangles turned the other way (and their texture
    corners with them) loads as the original: same triangles in the same orientation, same
    colours, and its ground truth is negative inside; a note says how many were turned."""
    from core.groundtruth import sample_ground_truth

    scan, _ = loaded
    turned = np.random.default_rng(0).random(len(scan.faces)) < 0.3
    mixed = Scan(scan.vertices.copy(), scan.faces.copy(), scan.face_uvs.copy(), scan.texture)
    mixed.faces[turned] = mixed.faces[turned, ::-1]
    mixed.face_uvs[turned] = mixed.face_uvs[turned, ::-1]
    save_scan(mixed, tmp_path / "mixed.obj", up="z")
    other = load_scan(tmp_path / "mixed.obj", units="m", up="z")
    assert any(f"{turned.sum()} triangles faced the other way" in note for note in other.notes), other.notes
    vertex_map, face_map = _match(scan, other)  # checks the orientation of every triangle
    np.testing.assert_allclose(vertex_colours(other), vertex_colours(scan)[vertex_map], atol=1.5 / 255)
    truth, reference = sample_ground_truth(other, 20_000), sample_ground_truth(scan, 20_000)
    assert ((truth.sdf < -1e-3).mean() - (reference.sdf < -1e-3).mean()) ** 2 < 1e-4
    assert not any("other way" in note for note in scan.notes)
    # clean_scan turns copies: the arrays it was given (a caller's, as register's) stay as they were
    given_faces, given_uvs = mixed.faces, mixed.face_uvs
    before = given_faces.copy(), given_uvs.copy()
    assert any("other way" in note for note in clean_scan(mixed).notes)
    np.testing.assert_array_equal(given_faces, before[0])
    np.testing.assert_array_equal(given_uvs, before[1])


def test_faces_at_the_texture_border_sample_their_own_side(tmp_path):
    """A face whose corners touch u = 1 (or lie in the next UV tile) samples the texels beside
    it, not the opposite edge of the image."""
    import trimesh
    from PIL import Image

    texture = np.zeros((64, 64, 3), np.uint8)
    texture[:, :32] = (255, 0, 0)  # left half red
    texture[:, 32:] = (0, 0, 255)  # right half blue
    vertices = np.array([[0.0, 0, 0], [1.0, 0, 0], [1.0, 1.7, 0], [0.0, 1.7, 0]])
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    for name, uv in (("edge", [[0.8, 0.2], [1.0, 0.2], [1.0, 0.8], [0.8, 0.8]]),
                     ("tiled", [[1.8, 0.2], [2.0, 0.2], [2.0, 0.8], [1.8, 0.8]]),
                     ("on_edge", [[1.0, 0.2], [1.0, 0.2], [1.0, 0.8], [1.0, 0.8]]),
                     ("noise_below_0", [[-1e-7, 0.2], [0.2, 0.2], [0.2, 0.8], [-1e-7, 0.8]])):  # red: the left edge
        mesh = trimesh.Trimesh(vertices, faces, process=False,
                               visual=trimesh.visual.TextureVisuals(uv=np.array(uv), image=Image.fromarray(texture)))
        mesh.export(tmp_path / f"{name}.obj")
        scan = load_scan(tmp_path / f"{name}.obj", units="m")
        colours = scan.colors_at(np.array([0, 1]), np.full((2, 3), 1 / 3))
        expected = [1, 0, 0] if name == "noise_below_0" else [0, 0, 1]
        np.testing.assert_allclose(colours, [expected, expected], atol=0.02, err_msg=name)


def test_textures_of_every_common_pixel_format_give_their_colours(tmp_path):
    """Palette, grey, grey with alpha, RGBA and 16-bit grey images (a 16-bit grey PNG read as white
    before: PIL's convert clips its values instead of scaling them), and a 32-bit integer image of
    0-255 values, which is not scaled."""
    from PIL import Image

    rgb = np.zeros((16, 16, 3), np.uint8)
    rgb[:8], rgb[8:] = (200, 50, 20), (20, 180, 60)  # top half (v > 0.5), bottom half
    grey = rgb[..., 0]
    images = {"palette.png": (Image.fromarray(rgb).convert("P", palette=Image.ADAPTIVE, colors=4), rgb),
              "grey.png": (Image.fromarray(grey, "L"), np.repeat(grey[..., None], 3, 2)),
              "grey_alpha.png": (Image.fromarray(np.dstack([grey, np.full_like(grey, 255)]), "LA"),
                                 np.repeat(grey[..., None], 3, 2)),
              "rgba.png": (Image.fromarray(np.dstack([rgb, np.full_like(grey, 128)]), "RGBA"), rgb),
              "grey16.png": (Image.fromarray(grey.astype(np.uint16) * 257), np.repeat(grey[..., None], 3, 2)),
              "grey32.tif": (Image.fromarray(grey.astype(np.int32), "I"), np.repeat(grey[..., None], 3, 2))}
    corners = "".join(f"v {x} {y} 0\n" for x, y in ((0, 0), (1, 0), (1, 1.7), (0, 1.7)))
    for name, (image, expected) in images.items():
        image.save(tmp_path / name)
        (tmp_path / "scan.mtl").write_text(f"newmtl skin\nmap_Kd {name}\n")
        (tmp_path / "scan.obj").write_text("mtllib scan.mtl\n" + corners + "vt 0.5 0.75\nvt 0.5 0.25\nusemtl skin\n"
                                           "f 1/1 2/1 3/1\nf 1/2 3/2 4/2\n")
        scan = load_scan(tmp_path / "scan.obj", units="m")
        colours = scan.colors_at(np.array([0, 1]), np.full((2, 3), 1 / 3)) * 255
        np.testing.assert_allclose(colours, [expected[4, 8], expected[12, 8]], atol=1.5, err_msg=name)


def test_a_vertex_coloured_scan_saved_as_obj_keeps_its_colours(tmp_path):
    """save_scan wrote a vertex-coloured scan's .obj without colours (grey on loading)."""
    vertices = np.array([[0.0, 0, 0], [1.0, 0, 0], [1.0, 0, 1.7], [0.0, 0, 1.7]])
    colours = np.array([[0.8, 0.4, 0.1], [0.1, 0.7, 0.2], [0.2, 0.3, 0.9], [0.5, 0.5, 0.5]], np.float32)
    save_scan(Scan(vertices, np.array([[0, 1, 2], [0, 2, 3]]), vertex_colors=colours), tmp_path / "coloured.obj")
    loaded = load_scan(tmp_path / "coloured.obj", units="m")
    np.testing.assert_allclose(vertex_colours(loaded), colours, atol=1 / 255)


def test_a_texture_named_after_mtl_options_is_found(tmp_path):
    """`map_Kd -s 1 1 1 tex/skin.png` (scale, clamp, bump options before the name): trimesh took
    the options for part of the name, so the texture was 'not found' and the scan grey."""
    from PIL import Image

    (tmp_path / "tex").mkdir()
    Image.new("RGB", (8, 8), (200, 50, 20)).save(tmp_path / "tex" / "skin.png")
    corners = "".join(f"v {x} {y} 0\n" for x, y in ((0, 0), (1, 0), (1, 1.7), (0, 1.7)))
    for options in ("-s 1 1 1", "-clamp on -bm 1.0", "-o 0.5 -mm 0 1", "-clamp\ton\t"):
        (tmp_path / "scan.mtl").write_text(f"newmtl skin\nmap_Kd {options} tex/skin.png\n")
        (tmp_path / "scan.obj").write_text("mtllib scan.mtl\n" + corners + "vt 0.5 0.5\nusemtl skin\n"
                                           "f 1/1 2/1 3/1\nf 1/1 3/1 4/1\n")
        scan = load_scan(tmp_path / "scan.obj", units="m")
        assert scan.has_texture and not any("not found" in note for note in scan.notes), (options, scan.notes)
        np.testing.assert_allclose(scan.colors_at(np.array([0]), np.full((1, 3), 1 / 3)) * 255, [[200, 50, 20]],
                                   atol=1.5)


def test_materials_naming_one_image_share_its_atlas_block(tmp_path):
    """Four materials on one image file (a photogrammetry export's parts): the atlas holds it once,
    not four times (trimesh decodes it per material)."""
    from PIL import Image

    Image.new("RGB", (64, 64), (200, 50, 20)).save(tmp_path / "atlas.png")
    lines, library = ["mtllib scan.mtl", "vt 0.5 0.5"], ""
    for k in range(4):
        lines += [f"v {0.3 * k + x} {y} 0" for x, y in ((0, 0), (0.25, 0), (0.25, 1.7), (0, 1.7))]
        lines += [f"usemtl part{k}", f"f {4 * k + 1}/1 {4 * k + 2}/1 {4 * k + 3}/1",
                  f"f {4 * k + 1}/1 {4 * k + 3}/1 {4 * k + 4}/1"]
        library += f"newmtl part{k}\nKd 0.8 0.8 0.8\nmap_Kd atlas.png\n"
    (tmp_path / "scan.obj").write_text("\n".join(lines) + "\n")
    (tmp_path / "scan.mtl").write_text(library)
    scan = load_scan(tmp_path / "scan.obj", units="m")
    assert scan.texture.shape == (64, 64, 3), scan.texture.shape
    np.testing.assert_allclose(scan.colors_at(np.arange(8), np.full((8, 3), 1 / 3)) * 255, [[200, 50, 20]] * 8,
                               atol=1.5)


def test_a_missing_image_of_one_material_is_named(tmp_path):
    """Beside a textured part, a part whose image is missing is painted grey and the note names
    that image (it said only 'painted grey')."""
    from PIL import Image

    Image.new("RGB", (8, 8), (200, 50, 20)).save(tmp_path / "skin.png")
    lines = ["mtllib scan.mtl", "vt 0.5 0.5"]
    for k, material in enumerate(("skin", "cloth")):
        lines += [f"v {0.3 * k + x} {y} 0" for x, y in ((0, 0), (0.25, 0), (0.25, 1.7), (0, 1.7))]
        lines += [f"usemtl {material}", f"f {4 * k + 1}/1 {4 * k + 2}/1 {4 * k + 3}/1",
                  f"f {4 * k + 1}/1 {4 * k + 3}/1 {4 * k + 4}/1"]
    (tmp_path / "scan.obj").write_text("\n".join(lines) + "\n")
    (tmp_path / "scan.mtl").write_text("newmtl skin\nmap_Kd skin.png\nnewmtl cloth\nmap_Kd cloth_missing.png\n")
    scan = load_scan(tmp_path / "scan.obj", units="m")
    assert any("1 untextured part(s) are painted grey (texture ['cloth_missing.png'] not found" in note
               for note in scan.notes), scan.notes


def test_a_ply_with_face_colours_keeps_them_on_its_vertices(tmp_path):
    """Per-face colours (no texture, no vertex colours) were dropped: the scan came out grey."""
    import trimesh

    box = trimesh.creation.box(extents=[0.4, 1.8, 0.3])
    box.visual = trimesh.visual.ColorVisuals(box, face_colors=np.tile([[200, 50, 20, 255]], (len(box.faces), 1)))
    box.export(tmp_path / "faces.ply")
    scan = load_scan(tmp_path / "faces.ply", units="m")
    np.testing.assert_allclose(vertex_colours(scan), [[200 / 255, 50 / 255, 20 / 255]] * len(scan.vertices),
                               atol=1 / 255)
    assert any("colours are per face; they are averaged onto the vertices" in note for note in scan.notes)


def test_obj_vertex_colours_on_a_0_255_scale_are_divided(tmp_path):
    """`v x y z 204 102 26`: trimesh clipped such colours to white."""
    corners = "".join(f"v {x} {y} 0 204 102 26\n" for x, y in ((0, 0), (1, 0), (1, 1.7), (0, 1.7)))
    (tmp_path / "scan.obj").write_text(corners + "f 1 2 3\nf 1 3 4\n")
    scan = load_scan(tmp_path / "scan.obj", units="m")
    np.testing.assert_allclose(vertex_colours(scan), [[0.8, 0.4, 26 / 255]] * 4, atol=1e-6)
    assert any("vertex colours are on a 0-255 scale; divided by 255" in note for note in scan.notes)
    # A 0-1 file with one value a hair above 1 (an exporter's rounding) is left as it is.
    corners = "".join(f"v {x} {y} 0 {r} 0.5 0.25\n" for x, y, r in ((0, 0, 1.0004), (1, 0, 0.2), (1, 1.7, 0.2),
                                                                     (0, 1.7, 0.2)))
    (tmp_path / "scan.obj").write_text(corners + "f 1 2 3\nf 1 3 4\n")
    scan = load_scan(tmp_path / "scan.obj", units="m")
    np.testing.assert_allclose(vertex_colours(scan), [[1, 0.5, 0.25]] + [[0.2, 0.5, 0.25]] * 3, atol=1 / 255)


def test_obj_vertex_colours_are_kept_when_its_texture_is_missing(tmp_path):
    corners = "".join(f"v {x} {y} 0 1 0 0\n" for x, y in ((0, 0), (1, 0), (1, 1.7), (0, 1.7)))
    (tmp_path / "scan.mtl").write_text("newmtl skin\nmap_Kd textures\\missing.png\n")
    (tmp_path / "scan.obj").write_text("mtllib scan.mtl\n" + corners + "vt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\n"
                                       "usemtl skin\nf 1/1 2/2 3/3\nf 1/1 3/3 4/4\n")
    scan = load_scan(tmp_path / "scan.obj", units="m")
    assert any("fall back to vertex colours" in note for note in scan.notes)
    np.testing.assert_allclose(vertex_colours(scan), [[1, 0, 0]] * 4)


def test_uvs_without_an_image_are_no_texture(tmp_path):
    """Without a material library (or without its image) trimesh gives UVs a 2x2 grey stand-in
    image: that is no texture, so the file's vertex colours are kept, with a warning; a texture
    the faces cannot use (one face without UVs drops them all) is named too."""
    corners = "".join(f"v {x} {y} 0 1 0 0\n" for x, y in ((0, 0), (1, 0), (1, 1.7), (0, 1.7)))
    uvs = "vt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\n"
    (tmp_path / "plain.obj").write_text(corners + uvs + "f 1/1 2/2 3/3\nf 1/1 3/3 4/4\n")
    plain = load_scan(tmp_path / "plain.obj", units="m")
    assert not plain.has_texture and any("fall back to vertex colours" in note for note in plain.notes)
    np.testing.assert_allclose(vertex_colours(plain), [[1, 0, 0]] * 4)
    (tmp_path / "gone.obj").write_text("mtllib gone.mtl\n" + corners + uvs + "f 1/1 2/2 3/3\nf 1/1 3/3 4/4\n")
    gone = load_scan(tmp_path / "gone.obj", units="m")
    assert any("gone.mtl (the material library)" in note for note in gone.notes)
    np.testing.assert_allclose(vertex_colours(gone), [[1, 0, 0]] * 4)
    from PIL import Image

    Image.fromarray(np.full((8, 8, 3), 200, np.uint8)).save(tmp_path / "skin.png")
    (tmp_path / "skin.mtl").write_text("newmtl skin\nmap_Kd skin.png\n")
    (tmp_path / "partly.obj").write_text("mtllib skin.mtl\n" + corners.replace(" 1 0 0\n", "\n") + uvs +
                                         "usemtl skin\nf 1/1 2/2 3/3\nf 1 3 4\n")
    partly = load_scan(tmp_path / "partly.obj", units="m")
    assert any("['skin.png'] is not used, since not every face has UVs" in note for note in partly.notes)


def test_a_z_up_file_read_y_up_says_it_lies_on_its_side(tmp_path, loaded):
    import trimesh

    trimesh.creation.capsule(height=1.4, radius=0.15).export(tmp_path / "z_up.ply")  # standing along Z
    lying = load_scan(tmp_path / "z_up.ply", units="m")
    assert any("lies on its side" in note and "up='z'" in note for note in lying.notes)
    assert not any("lies on its side" in note for note in load_scan(tmp_path / "z_up.ply", units="m", up="z").notes)
    assert not any("lies on its side" in note for note in loaded[0].notes)  # a Y-up scan read Y up
    trimesh.creation.capsule(height=1.4, radius=0.15).apply_transform(
        trimesh.transformations.rotation_matrix(-np.pi / 2, [1, 0, 0])).export(tmp_path / "y_up.ply")
    assert any("read Z up, the scan lies on its side" in note and "up='y'" in note
               for note in load_scan(tmp_path / "y_up.ply", units="m", up="z").notes)
    assert not any("lies on its side" in note for note in load_scan(tmp_path / "y_up.ply", units="m").notes)


def test_broken_files_in_a_dataset_are_named_by_their_full_path(synth_dir, tmp_path):
    """Every subject has a mesh-f00000.*: the message must say which subject's file is broken."""
    subject = tmp_path / "0003"
    shutil.copytree(synth_dir / "0000", subject)
    scan, params, body = (subject / f"mesh-f00000{end}" for end in (".obj", ".json", "_smpl.obj"))

    def refused(path, message):
        return pytest.raises(ValueError, match=f"^{re.escape(str(path))}: {message}")

    png = scan.with_suffix(".png")
    png.write_bytes(png.read_bytes()[: png.stat().st_size // 2])  # PIL decodes it lazily, past the header
    with refused(scan, r"its texture \['mesh-f00000.png'\] cannot be decoded \(image file is truncated.*\): replace"):
        load_scan(scan)
    params.write_text(params.read_text()[:40])
    with refused(params, r"the body parameters cannot be read \(JSONDecodeError: .*\): restore the file or re-run"):
        load_body_params(params)
    scan.write_text(scan.read_text()[:300])  # cut off before the first triangle
    with refused(scan, "the file holds no triangles"):
        load_scan(scan)
    body.write_text(body.read_text()[:500])  # cut off in the middle of a vertex line
    with refused(body, "a vertex line of the registered body is broken"):
        load_body_mesh(body)


def test_units_ignore_unreferenced_vertices_and_stray_floaters(tmp_path):
    """A 1.8 m capsule stays in metres beside a vertex no triangle uses or a small floater 40
    units away; the vertices dropped take their colours with them."""
    import trimesh

    capsule = trimesh.creation.capsule(height=1.5, radius=0.15, count=[24, 24])  # 1.8 m tall along Z
    colour = lambda points: np.clip(np.abs(points) / [0.15, 0.15, 0.9], 0, 1)  # noqa: E731
    stray = np.array([[40.0, 0.0, 0.0]])
    floater = np.array([[40.0, 0.0, 0.0], [40.01, 0.0, 0.0], [40.0, 0.01, 0.0]])
    for name, extra, extra_faces in (("unreferenced", stray, np.zeros((0, 3), int)),
                                     ("floater", floater, np.array([[0, 1, 2]]))):
        vertices = np.concatenate([extra, capsule.vertices])  # the stray ones first: indices shift
        faces = np.concatenate([extra_faces, capsule.faces + len(extra)])
        rgb = np.round(colour(vertices) * 255).astype(np.uint8)
        trimesh.Trimesh(vertices, faces, vertex_colors=rgb, process=False).export(tmp_path / f"{name}.ply")
        scan = load_scan(tmp_path / f"{name}.ply", up="z")
        assert scan.file_units == "m" and not any("converted to metres" in n for n in scan.notes), name
        body = scan.vertices[np.abs(scan.vertices[:, 0]) < 1]
        np.testing.assert_allclose(np.ptp(body, axis=0), np.ptp(capsule.vertices, axis=0), atol=1e-9, err_msg=name)
        np.testing.assert_allclose(scan.vertex_colors, colour(scan.vertices), atol=0.51 / 255,
                                   err_msg=name)
    assert len(scan.vertices) == len(capsule.vertices) + 3  # the floater is a surface: it is kept
    unused = load_scan(tmp_path / "unreferenced.ply", up="z")
    assert len(unused.vertices) == len(capsule.vertices) and any("no triangle uses" in n for n in unused.notes)


def _textured_box(image, offset, material=None):
    """A 1.8 m box at x = offset whose UVs are a linear function of its position (x, y in the file
    frame, `_box_uv`)."""
    import trimesh

    box = trimesh.creation.box(extents=[0.4, 1.8, 0.3])
    box = trimesh.Trimesh(box.vertices[box.faces].reshape(-1, 3), np.arange(36).reshape(-1, 3), process=False)
    uv = _box_uv(box.vertices)
    box.apply_translation([offset, 0.0, 0.0])
    from PIL import Image

    material = material or trimesh.visual.material.PBRMaterial(baseColorTexture=Image.fromarray(image))
    box.visual = trimesh.visual.TextureVisuals(uv=uv, material=material)
    return box


def _box_uv(file_points):
    """Within 0.5% of the image's edges, not on them (bilinear lookups there read the border
    texels)."""
    return 0.5 + 0.99 * np.stack([file_points[:, 0] / 0.4, file_points[:, 1] / 1.8], axis=1)


def _expected_box_colours(scan, images, factors=None, rng_seed=0):
    """(sampled, expected) colours at random surface points of each box i (file x near 2 i)."""
    from core.scan.io import bilinear

    rng = np.random.default_rng(rng_seed)
    face = rng.integers(0, len(scan.faces), 4000)
    bary = rng.dirichlet(np.ones(3), len(face))
    points = z_up_to_y_up(np.einsum("nk,nkc->nc", bary, scan.vertices[scan.faces[face]]))
    which = np.round(points[:, 0] / 2.0).astype(int)
    expected = np.zeros((len(face), 3), np.float32)
    for i, image in enumerate(images):
        here = which == i
        local = points[here] - [2.0 * i, 0.0, 0.0]
        expected[here] = bilinear(image, _box_uv(local)) * (1.0 if factors is None else factors[i])
    return scan.colors_at(face, bary), expected


def test_parts_sharing_one_texture_share_one_atlas_strip(tmp_path):
    import trimesh
    from PIL import Image

    rng = np.random.default_rng(1)
    image = rng.integers(0, 256, (256, 256, 3), dtype=np.uint8)
    material = trimesh.visual.material.PBRMaterial(baseColorTexture=Image.fromarray(image))
    scene = trimesh.Scene([_textured_box(image, 2.0 * i, material) for i in range(4)])
    scene.export(tmp_path / "shared.glb")
    scan = load_scan(tmp_path / "shared.glb", units="m")
    assert scan.texture.shape == (256, 256, 3)  # the one image, not four copies stacked
    sampled, expected = _expected_box_colours(scan, [image] * 4)
    np.testing.assert_allclose(sampled, expected, atol=5e-4)  # float32 UVs


def test_distinct_textures_are_packed_compactly_and_keep_their_colours(tmp_path):
    import trimesh

    rng = np.random.default_rng(2)
    sizes = [(64, 64), (64, 64), (32, 128), (128, 32), (64, 64), (16, 16)]
    images = [rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for h, w in sizes]
    plain = trimesh.creation.box(extents=[0.4, 1.8, 0.3])
    plain.apply_translation([2.0 * len(images), 0.0, 0.0])  # no material: grey
    scene = trimesh.Scene([_textured_box(im, 2.0 * i) for i, im in enumerate(images)] + [plain])
    scene.export(tmp_path / "several.glb")
    scan = load_scan(tmp_path / "several.glb", units="m")
    height, width = scan.texture.shape[:2]
    texels = sum(h * w for h, w in sizes)
    assert max(height, width) <= 2 * np.sqrt(texels) and height * width <= 2.5 * texels, scan.texture.shape
    sampled, expected = _expected_box_colours(scan, images + [np.full((1, 1, 3), 128, np.uint8)])
    np.testing.assert_allclose(sampled, expected, atol=5e-4)  # float32 UVs
    assert any("1 untextured part(s) are painted grey" in n for n in scan.notes)


def srgb(linear):
    """The sRGB value of a linear one (IEC 61966-2-1): glTF's colours are linear, scans' sRGB."""
    linear = np.asarray(linear, np.float64)
    return np.where(linear <= 0.0031308, 12.92 * linear, 1.055 * linear ** (1 / 2.4) - 0.055)


def test_gltf_material_colours_are_kept(tmp_path):
    """glTF's baseColorFactor: a flat-coloured part (no UVs) takes it as its colour, a textured part's
    texture is multiplied by it; the factor is linear (glTF's rule), so 128/255 tints by its sRGB
    value, 0.737."""
    import trimesh
    from PIL import Image

    red = trimesh.creation.box(extents=[0.4, 1.8, 0.3])
    red.visual = trimesh.visual.TextureVisuals(material=trimesh.visual.material.PBRMaterial(
        baseColorFactor=[255, 0, 0, 255]))
    red.export(tmp_path / "red.glb")
    scan = load_scan(tmp_path / "red.glb", units="m")
    np.testing.assert_allclose(vertex_colours(scan), [[1, 0, 0]] * len(scan.vertices))
    assert not any("no texture and no vertex colours" in n for n in scan.notes)
    # Beside a textured part tinted by its factor, the red part stays red.
    image = np.random.default_rng(3).integers(0, 256, (64, 64, 3), dtype=np.uint8)
    tinted = _textured_box(image, 0.0, trimesh.visual.material.PBRMaterial(
        baseColorTexture=Image.fromarray(image), baseColorFactor=[255, 128, 255, 255]))
    red.apply_translation([2.0, 0.0, 0.0])
    trimesh.Scene([tinted, red]).export(tmp_path / "mixed.glb")
    scan = load_scan(tmp_path / "mixed.glb", units="m")
    factors = [np.array([1.0, srgb(128 / 255), 1.0]), np.ones(3)]
    sampled, expected = _expected_box_colours(scan, [image, np.array([[[255, 0, 0]]], np.uint8)], factors)
    np.testing.assert_allclose(sampled, expected, atol=1.5 / 255)
    assert not any("painted grey" in n for n in scan.notes)
    assert any("base colour (1.0, 0.737, 1.0) multiplies its texture" in n for n in scan.notes), scan.notes


def test_a_vertex_coloured_part_beside_a_textured_one_keeps_its_colours(tmp_path):
    """The vertex-coloured part's faces each get a texel of the atlas holding their mean vertex
    colour (it used to be painted one flat colour), in sRGB (the file's COLOR_0 is linear)."""
    import trimesh

    image = np.random.default_rng(4).integers(0, 256, (64, 64, 3), dtype=np.uint8)
    painted = trimesh.creation.icosphere(subdivisions=3, radius=0.3)
    rainbow = np.clip(0.5 + painted.vertices / 0.6, 0.0, 1.0)  # a colour that varies over the sphere
    painted.visual = trimesh.visual.ColorVisuals(
        painted, vertex_colors=np.c_[np.round(rainbow * 255), np.full(len(rainbow), 255)].astype(np.uint8))
    painted.apply_translation([2.0, 0.0, 0.0])
    trimesh.Scene([_textured_box(image, 0.0), painted]).export(tmp_path / "mixed.glb")
    scan = load_scan(tmp_path / "mixed.glb", units="m")
    assert not any("painted grey" in n for n in scan.notes)
    file_points = z_up_to_y_up(scan.vertices)
    sphere = np.flatnonzero(file_points[scan.faces].mean(axis=1)[:, 0] > 1.0)
    assert len(sphere) == len(painted.faces)
    centres = scan.colors_at(sphere, np.full((len(sphere), 3), 1 / 3))
    corners = file_points[scan.faces[sphere]] - [2.0, 0.0, 0.0]
    expected = np.round(srgb(np.round(np.clip(0.5 + corners / 0.6, 0.0, 1.0) * 255) / 255) * 255).mean(axis=1) / 255
    np.testing.assert_allclose(centres, expected, atol=1 / 255)
    assert np.ptp(centres, axis=0).min() > 0.5
    from core.scan.io import bilinear  # the textured box's colours are unchanged beside the new block

    box = np.setdiff1d(np.arange(len(scan.faces)), sphere)
    bary = np.random.default_rng(5).dirichlet(np.ones(3), len(box))
    points = np.einsum("nk,nkc->nc", bary, file_points[scan.faces[box]])
    np.testing.assert_allclose(scan.colors_at(box, bary), bilinear(image, _box_uv(points)), atol=5e-4)


def _write_gltf(path, vertices, faces, colours, base_colour=None):
    """A .gltf (buffer inline) with COLOR_0 in colours' own component type beside a material
    without texture coordinates, the way Blender exports a vertex-coloured surface."""
    import base64

    types = {np.dtype(np.float32): 5126, np.dtype(np.uint8): 5121, np.dtype(np.uint16): 5123}
    blobs = [np.asarray(vertices, "<f4"), np.asarray(faces, "<u4"), colours]
    data, views = b"", []
    for blob in blobs:
        views.append({"buffer": 0, "byteOffset": len(data), "byteLength": blob.nbytes})
        data += blob.tobytes() + b"\0" * (-blob.nbytes % 4)
    accessors = [
        {"bufferView": 0, "componentType": 5126, "count": len(vertices), "type": "VEC3",
         "min": np.min(vertices, 0).tolist(), "max": np.max(vertices, 0).tolist()},
        {"bufferView": 1, "componentType": 5125, "count": faces.size, "type": "SCALAR"},
        {"bufferView": 2, "componentType": types[colours.dtype], "count": len(colours), "type": "VEC4",
         "normalized": colours.dtype != np.float32}]
    material = {"pbrMetallicRoughness": {} if base_colour is None else {"baseColorFactor": base_colour}}
    document = {"asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0}],
                "meshes": [{"primitives": [{"attributes": {"POSITION": 0, "COLOR_0": 2}, "indices": 1,
                                            "material": 0}]}],
                "materials": [material], "accessors": accessors, "bufferViews": views,
                "buffers": [{"byteLength": len(data),
                             "uri": "data:application/octet-stream;base64," + base64.b64encode(data).decode()}]}
    Path(path).write_text(json.dumps(document))


def test_gltf_vertex_colours_are_read_by_their_component_type(tmp_path):
    """Normalized integers are divided by their type's maximum (a near-black uint8 colour is not
    white, uint16 is not 0..255), floats are taken as 0-1; the material's colour multiplies them,
    and the linear result is read as sRGB (Blender's glTF exports read darker before)."""
    import trimesh

    box = trimesh.creation.box(extents=[0.4, 1.8, 0.3])
    count = len(box.vertices)
    cases = (("dark_u8", np.tile(np.array([[1, 0, 1, 255]], np.uint8), (count, 1)), None, [1 / 255, 0, 1 / 255]),
             ("u16", np.tile(np.array([[65535, 32768, 0, 65535]], np.uint16), (count, 1)), None, [1, 0.5, 0]),
             ("f32", np.tile(np.array([[0.25, 0.5, 1.0, 1.0]], np.float32), (count, 1)), None, [0.25, 0.5, 1]),
             ("tinted", np.tile(np.array([[0.5, 1.0, 1.0, 1.0]], np.float32), (count, 1)), [1, 0.5, 0, 1],
              [0.5, 0.5, 0]))
    for name, colours, base, expected in cases:
        _write_gltf(tmp_path / f"{name}.gltf", box.vertices, box.faces, colours, base)
        scan = load_scan(tmp_path / f"{name}.gltf", units="m")
        np.testing.assert_allclose(vertex_colours(scan), [srgb(expected)] * len(scan.vertices), atol=0.6 / 255,
                                   err_msg=name)


@pytest.mark.parametrize("encoding", ["ascii", "binary_little_endian"])
def test_ply_float_colours_on_a_0_255_scale_are_divided(tmp_path, encoding):
    """`property float red` holding 204.0: trimesh multiplied by 255 and clipped to white."""
    def write(colour):
        header = (f"ply\nformat {encoding} 1.0\nelement vertex 4\n" +
                  "".join(f"property float {p}\n" for p in ("x", "y", "z", "red", "green", "blue")) +
                  "element face 2\nproperty list uchar int vertex_indices\nend_header\n")
        rows = np.array([[x, y, 0, *colour] for x, y in ((0, 0), (1, 0), (1, 1.7), (0, 1.7))], np.float32)
        faces = np.array([[3, 0, 1, 2], [3, 0, 2, 3]])
        if encoding == "ascii":
            data = "".join(" ".join(f"{v:g}" for v in row) + "\n" for row in rows)
            data += "".join(" ".join(map(str, f)) + "\n" for f in faces)
            (tmp_path / "scan.ply").write_text(header + data)
        else:
            data = rows.astype("<f4").tobytes() + b"".join(bytes([3]) + f[1:].astype("<i4").tobytes() for f in faces)
            (tmp_path / "scan.ply").write_bytes(header.encode() + data)
        return load_scan(tmp_path / "scan.ply", units="m")

    scan = write((204, 102, 26))
    np.testing.assert_allclose(vertex_colours(scan), [[0.8, 0.4, 26 / 255]] * 4, atol=1 / 510)
    assert any("vertex colours are on a 0-255 scale; divided by 255" in note for note in scan.notes)
    scan = write((0.8, 0.4, 0.1))  # float colours in 0-1 are read as they are
    np.testing.assert_allclose(vertex_colours(scan), [[0.8, 0.4, 0.1]] * 4, atol=1 / 510)
    assert not any("0-255" in note for note in scan.notes)
