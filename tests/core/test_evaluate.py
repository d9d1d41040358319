"""Metrics on known cases and the SMPL+D baseline on a generated scan."""
import json
import os
import re
from pathlib import Path

import numpy as np
import pytest

from core.progress import run_steps
from core.workflow.evaluate import smpl_d_fit_steps, surface_color_error, surface_metrics


def _sphere(radius=0.5):
    import trimesh

    mesh = trimesh.creation.icosphere(subdivisions=5, radius=radius)
    return mesh.vertices, mesh.faces


def test_metrics_of_known_shapes():
    v, f = _sphere()
    same = surface_metrics(v, f, v, f, points=20_000)
    assert same["chamfer_pred_to_gt_mm"] < 0.05 and same["normal_consistency"] > 0.999 and same["fscore"] == 1.0
    bigger = surface_metrics(v * 1.01, f, v, f, points=20_000)  # 5 mm further out everywhere
    assert abs(bigger["chamfer_pred_to_gt_mm"] - 5.0) < 0.2 and abs(bigger["chamfer_gt_to_pred_mm"] - 5.0) < 0.2
    assert bigger["fscore"] == 1.0  # within tau
    far = surface_metrics(v * 1.05, f, v, f, points=20_000)  # 25 mm: outside tau
    assert far["fscore"] == 0.0


def _square(size=1.0, cells=10):
    """A flat square at z = 0 centred on the origin, facing +z."""
    axis = np.linspace(-size / 2, size / 2, cells + 1)
    x, y = np.meshgrid(axis, axis, indexing="ij")
    vertices = np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=1)
    corner = (np.arange(cells)[:, None] * (cells + 1) + np.arange(cells)[None, :]).ravel()
    faces = np.concatenate([np.stack([corner, corner + cells + 1, corner + 1], 1),
                            np.stack([corner + 1, corner + cells + 1, corner + cells + 2], 1)])
    return vertices, faces


def test_normal_consistency_and_fscore_between_known_values():
    """NC is the mean |cos| between the normals at closest points: cos 30 deg for a square against
    itself tilted by 30 deg. F: a prediction half on the truth and half 5 cm off has precision 1/2
    and recall 1, so F = 2/3."""
    v, f = _square()
    angle = np.radians(30)
    tilt = np.array([[1, 0, 0], [0, np.cos(angle), -np.sin(angle)], [0, np.sin(angle), np.cos(angle)]])
    tilted = surface_metrics(v, f, v @ tilt.T, f, points=20_000)
    assert tilted["normal_consistency"] == pytest.approx(np.cos(angle), abs=1e-6)
    halves = np.concatenate([v, v + [0, 0, 0.05]]), np.concatenate([f, f + len(v)])
    split = surface_metrics(*halves, v, f, points=20_000)
    assert split["recall"] == 1.0 and split["precision"] == pytest.approx(0.5, abs=0.01)
    assert split["fscore"] == pytest.approx(2 / 3, abs=0.01) and split["normal_consistency"] == pytest.approx(1.0)


def test_smpl_d_beats_the_bare_body(synth_records, anny):
    scan, registered = synth_records[0].load()
    body = np.asarray(registered.posed_vertices(anny))
    bare = surface_metrics(body, anny.query_faces(), scan.vertices, scan.faces, points=20_000)
    vertices, faces, colors = run_steps(smpl_d_fit_steps(body, anny.query_faces(), scan, steps=40, points=20_000))
    fitted = surface_metrics(vertices, faces, scan.vertices, scan.faces, points=20_000)
    assert fitted["chamfer_gt_to_pred_mm"] < 0.8 * bare["chamfer_gt_to_pred_mm"], (fitted, bare)
    assert colors.shape == (len(vertices), 3) and 0 <= colors.min() and colors.max() <= 1
    # Fitted to the subdivided body itself, the offsets stay near 0: the smoothness term acts on
    # them, not on the positions (which flattened the body's own curvature: 0.30 mm each way).
    from core.scan.io import Scan
    from core.workflow.evaluate import subdivide_body
    from core.scan.io import without_unused_vertices

    own = Scan(*without_unused_vertices(*subdivide_body(body, anny.query_faces())))
    vertices, faces, _ = run_steps(smpl_d_fit_steps(body, anny.query_faces(), own, steps=40, points=20_000))
    itself = surface_metrics(vertices, faces, own.vertices, own.faces, points=20_000)
    assert max(itself["chamfer_pred_to_gt_mm"], itself["chamfer_gt_to_pred_mm"]) < 0.23, itself
    # The same seed, the same baseline, bit for bit (a few steps show it).
    short = run_steps(smpl_d_fit_steps(body, anny.query_faces(), own, steps=5, points=20_000))[0]
    again = run_steps(smpl_d_fit_steps(body, anny.query_faces(), own, steps=5, points=20_000))[0]
    np.testing.assert_array_equal(again, short)



def test_colour_error_is_measured_on_the_scan_surface(synth_records):
    """Colours copied from the scan at the scan's own vertices still miss the texture between
    them (the old per-vertex measure scored that 0); one mean colour misses more; copies at the
    vertices of a once-subdivided scan miss less."""
    import trimesh

    from core.scan.distance import MeshQuery

    scan, _ = synth_records[0].load()

    def copied_colours(vertices):
        hit = MeshQuery(scan.vertices, scan.faces).closest(vertices)
        return scan.colors_at(hit.face, hit.barycentric)

    at_vertices = copied_colours(scan.vertices)
    copied = surface_color_error(scan.vertices, scan.faces, at_vertices, scan, points=20_000)
    mean = np.broadcast_to(at_vertices.mean(0), at_vertices.shape)
    flat = surface_color_error(scan.vertices, scan.faces, mean, scan, points=20_000)
    finer_v, finer_f = trimesh.remesh.subdivide(scan.vertices, scan.faces)
    finer = surface_color_error(finer_v, finer_f, copied_colours(finer_v), scan, points=20_000)
    assert 0 < finer < copied < flat, (finer, copied, flat)


def test_table_replaces_only_its_block_and_refuses_a_file_without_one(tmp_path, capsys):
    from core.__main__ import main
    from core.workflow.evaluate import GENERATED_BEGIN, GENERATED_END, write_generated

    table = tmp_path / "EVALUATION.md"
    write_generated(table, "# Evaluation\n\n| old table |\n")
    assert table.read_text() == f"{GENERATED_BEGIN}\n# Evaluation\n\n| old table |\n{GENERATED_END}\n"
    table.write_text("Intro by hand.\n\n" + table.read_text() + "\nAnalysis by hand.\n")
    write_generated(table, "# Evaluation\n\n| new table |\n")
    assert table.read_text() == (f"Intro by hand.\n\n{GENERATED_BEGIN}\n# Evaluation\n\n| new table |\n{GENERATED_END}\n"
                                 "\nAnalysis by hand.\n")

    notes = tmp_path / "notes.md"
    notes.write_text("A page with no generated block.\n")
    # The data folder does not exist: the refusal must come before any loading or fitting.
    model = Path(__file__).resolve().parents[2] / "models" / "default.safetensors"
    argv = ["evaluate", "--data", str(tmp_path / "missing"), "--checkpoint", str(model), "--table", str(notes)]
    assert main(argv) == 2
    error = capsys.readouterr().err
    assert error.startswith("error: ") and "no generated block" in error and error.count("\n") == 1
    assert notes.read_text() == "A page with no generated block.\n"


def test_a_table_write_that_fails_keeps_the_page(tmp_path):
    import resource

    from core.workflow.evaluate import write_generated

    page = tmp_path / "EVALUATION.md"
    write_generated(page, "| old table |\n")
    page.write_text("Analysis by hand.\n" * 500 + page.read_text())  # 9 KB
    before = page.read_text()
    limits = resource.getrlimit(resource.RLIMIT_FSIZE)
    resource.setrlimit(resource.RLIMIT_FSIZE, (4096, limits[1]))  # a full disk after 4 KiB (Python ignores SIGXFSZ)
    try:
        with pytest.raises(OSError):
            write_generated(page, "| new table |\n")
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, limits)
    assert page.read_text() == before and [p.name for p in tmp_path.iterdir()] == ["EVALUATION.md"]


def test_a_voxel_far_too_fine_is_refused_before_the_fits(synth_dir, capsys):
    from core.__main__ import main

    assert main(["evaluate", "--data", str(synth_dir), "--voxel", "0.0002"]) == 2
    error = capsys.readouterr().err
    assert error.startswith("error: a grid of ") and "use a voxel size of" in error and error.count("\n") == 1, error


def test_a_missing_data_folder_is_refused_before_outputs_are_made(tmp_path, capsys):
    from core.__main__ import main

    argv = ["evaluate", "--data", str(tmp_path / "missing"), "--json", str(tmp_path / "new" / "results.json")]
    assert main(argv) == 2
    assert capsys.readouterr().err == f"error: Dataset folder not found: {tmp_path / 'missing'}\n"
    assert not (tmp_path / "new").exists()


@pytest.mark.parametrize("argv, message", [
    (["evaluate"], "give --pred and --gt"),
    (["evaluate", "--checkpoint", "missing.safetensors", "--data", "."], "No model at missing.safetensors"),
    (["synth", "--out", "unused", "--subjects", "0"], "--subjects and --poses must be at least 1"),
])
def test_bad_command_line_input_is_one_error_line_and_exit_2(argv, message, capsys):
    from core.__main__ import main

    assert main(argv) == 2
    error = capsys.readouterr().err
    assert error.startswith("error: ") and message in error and error.count("\n") == 1


def test_pred_and_gt_of_different_kinds_are_refused(tmp_path, capsys):
    from core.__main__ import main

    (tmp_path / "pred.ply").write_text("")
    assert main(["evaluate", "--pred", str(tmp_path / "pred.ply"), "--gt", str(tmp_path)]) == 2
    assert "must both be files or both be folders" in capsys.readouterr().err


@pytest.mark.parametrize("options, message", [
    (["--checkpoint", "m.safetensors"], "--checkpoint: only for --data (a held-out dataset), ignored by --pred/--gt; "
                                        "drop it, or pass --data"),
    (["--data", "d", "--pred-up", "z"], "--pred-up: only for --pred/--gt (the meshes' frames), ignored by --data; "
                                        "drop it, or pass --pred and --gt"),
    (["--data", "d", "--pred-units", "mm", "--pred-up", "y"], "--pred-up, --pred-units: only for --pred/--gt"),
    (["--data", "d", "--gt-up", "y"], "--gt-up: only for --pred/--gt"),
])
def test_options_of_the_other_mode_are_refused(options, message, tmp_path, capsys):
    """Each option is refused where it would be ignored, even at its default value."""
    from core.__main__ import main

    files = ["--pred", str(tmp_path / "p.ply"), "--gt", str(tmp_path / "g.ply")] if "--data" not in options else []
    assert main(["evaluate", *files, *options]) == 2
    error = capsys.readouterr().err
    assert error.startswith(f"error: {message}") and error.count("\n") == 1, error


@pytest.mark.parametrize("pred, gt, missing", [("folder", "missing", "--gt"), ("missing.ply", "folder", "--pred"),
                                                ("missing.ply", "pred.ply", "--pred")])
def test_a_missing_pred_or_gt_is_named(pred, gt, missing, tmp_path, capsys):
    from core.__main__ import main

    (tmp_path / "folder").mkdir()
    (tmp_path / "pred.ply").write_text("")
    report = tmp_path / "out" / "scores.json"
    assert main(["evaluate", "--pred", str(tmp_path / pred), "--gt", str(tmp_path / gt), "--json", str(report)]) == 2
    path = tmp_path / (pred if missing == "--pred" else gt)
    assert capsys.readouterr().err == f"error: {missing} {path} does not exist: pass an existing mesh file or folder of meshes\n"
    assert not report.parent.exists()  # refused before the output folder is made


def test_pred_up_and_units_read_a_blender_export_like_the_engine_frame_original(synth_records, tmp_path, capsys):
    """A prediction exported Y-up in millimetres scores the same as its Z-up metre original; read
    in the wrong frame, it does not."""
    import dataclasses
    import json

    from core.__main__ import main
    from core.scan.io import save_scan

    scan, _ = synth_records[0].load()
    gt = tmp_path / "gt" / "scan.ply"
    save_scan(scan, gt, up="y")
    pred = dataclasses.replace(scan, vertices=scan.vertices * 1.01)  # a few mm off: non-trivial metrics
    save_scan(pred, tmp_path / "z_up" / "scan.ply", up="z")
    save_scan(dataclasses.replace(pred, vertices=pred.vertices * 1000), tmp_path / "y_up_mm" / "scan.ply", up="y")

    def evaluate(folder, *options):
        out = tmp_path / f"{folder}{len(options)}.json"
        assert main(["evaluate", "--pred", str(tmp_path / folder / "scan.ply"), "--gt", str(gt), "--points", "20000",
                     "--json", str(out), *options]) == 0
        return json.loads(out.read_text())[0]["metrics"]

    original = evaluate("z_up", "--pred-up", "z")
    exported = evaluate("y_up_mm", "--pred-units", "mm")  # default --pred-up y
    assert original == pytest.approx(exported, rel=1e-4, abs=1e-4), (original, exported)  # PLY stores float32
    assert 1 < original["chamfer_pred_to_gt_mm"] < 10
    wrong_frame = evaluate("z_up")  # a Z-up file read as Y-up: the body lies on its back
    assert wrong_frame["chamfer_pred_to_gt_mm"] > 10 * original["chamfer_pred_to_gt_mm"]
    # Folders pair files by stem, whatever their formats: a .glb prediction with its .ply scan.
    save_scan(pred, tmp_path / "as_glb" / "scan.glb", up="y")
    out = tmp_path / "folders.json"
    assert main(["evaluate", "--pred", str(tmp_path / "as_glb"), "--gt", str(gt.parent), "--points", "20000",
                 "--json", str(out)]) == 0
    assert json.loads(out.read_text())[0]["metrics"] == pytest.approx(original, rel=1e-3, abs=1e-3)
    # A Z-up ground truth is read with --gt-up z; one in cm read as metres is refused, not scored;
    # two ground truths of one name leave the pairing a guess; a ground truth without a prediction
    # is named.
    save_scan(scan, tmp_path / "gt_z_up" / "scan.ply", up="z")
    assert evaluate("z_up", "--pred-up", "z", "--gt", str(tmp_path / "gt_z_up" / "scan.ply"), "--gt-up", "z") == \
        pytest.approx(original, rel=1e-4, abs=1e-4)
    save_scan(dataclasses.replace(pred, vertices=pred.vertices * 100), tmp_path / "y_up_cm" / "scan.ply", up="y")
    assert main(["evaluate", "--pred", str(tmp_path / "y_up_cm" / "scan.ply"), "--gt", str(gt)]) == 2
    assert re.search(r"read in m, its largest extent is 1\d\d m .*: pass --pred-units cm$", capsys.readouterr().err.strip())
    save_scan(dataclasses.replace(pred, vertices=pred.vertices / 0.0254), tmp_path / "y_up_in" / "scan.ply", up="y")
    assert main(["evaluate", "--pred", str(tmp_path / "y_up_in" / "scan.ply"), "--gt", str(gt)]) == 2
    assert capsys.readouterr().err.strip().endswith("pass --pred-units in")
    assert evaluate("y_up_in", "--pred-units", "in") == pytest.approx(original, rel=1e-4, abs=1e-4)
    # One a metre off (an export from where the avatar stands in a Blender scene) is refused too:
    # its scores would measure the offset (Chamfer 0.58 m).
    save_scan(dataclasses.replace(pred, vertices=pred.vertices + [1.0, 0.0, 0.0]), tmp_path / "off" / "scan.ply", up="y")
    assert main(["evaluate", "--pred", str(tmp_path / "off" / "scan.ply"), "--gt", str(gt)]) == 2
    assert re.search(r"its centre is 1 m from the ground truth's \(scan.ply, 1.\d+ m across\): the two are not in "
                     r"one frame", capsys.readouterr().err)
    # Strays far away (0.9 % of the vertices, 150 m off) move the plain mean by over 1 m, not the
    # centre the check uses: such a prediction is scored.
    strays = 3 * (len(pred.vertices) // 330)
    far = [150.0, 0.0, 0.0] + np.random.default_rng(0).uniform(0.0, 0.1, (strays, 3))
    floater = dataclasses.replace(pred, vertices=np.concatenate([pred.vertices, far]), face_uvs=None, texture=None,
                                  faces=np.concatenate([pred.faces, len(pred.vertices) + np.arange(strays).reshape(-1, 3)]))
    assert np.linalg.norm(floater.vertices.mean(0) - pred.vertices.mean(0)) > 1.0
    save_scan(floater, tmp_path / "strays" / "scan.ply", up="y")
    assert main(["evaluate", "--pred", str(tmp_path / "strays" / "scan.ply"), "--gt", str(gt), "--points", "20000"]) == 0
    capsys.readouterr()
    save_scan(scan, tmp_path / "gt" / "scan.obj", up="y")
    assert main(["evaluate", "--pred", str(tmp_path / "as_glb"), "--gt", str(gt.parent)]) == 2
    assert "holds meshes of one name in several formats (scan.obj, scan.ply): keep one" in capsys.readouterr().err
    (tmp_path / "gt" / "scan.obj").unlink()
    save_scan(scan, tmp_path / "gt" / "other.ply", up="y")
    assert main(["evaluate", "--pred", str(tmp_path / "as_glb"), "--gt", str(gt.parent), "--points", "2000"]) == 0
    assert "1 ground truth(s) in" in capsys.readouterr().err


def test_data_refuses_a_scan_without_registered_body_before_fitting(synth_dir, tmp_path, capsys, monkeypatch):
    """Also from another folder, with the default model (the shipped one, found from the package);
    the folders made for --table and --json go again with the refusal."""
    import shutil

    from core.__main__ import main

    unregistered = tmp_path / "data" / "0000"
    unregistered.mkdir(parents=True)
    for suffix in (".obj", ".mtl", ".png"):  # the scan, without its _smpl.obj and parameter json
        shutil.copy(synth_dir / "0000" / f"mesh-f00000{suffix}", unregistered)
    monkeypatch.chdir(tmp_path)
    assert main(["evaluate", "--data", "data", "--table", "out/docs/EVALUATION.md", "--json", "results/r.json"]) == 2
    error = capsys.readouterr().err
    assert error.startswith(f"error: {Path('data') / '0000' / 'mesh-f00000.obj'} has no registered body: register it "
                            f"first (python -m core register --scan "), error
    assert sorted(p.name for p in tmp_path.iterdir()) == ["data"]


def test_outputs_that_would_replace_inputs_or_cannot_be_written_are_named(synth_dir, tmp_path, capsys):
    from core.__main__ import main

    scan = synth_dir / "0000" / "mesh-f00000.obj"
    body = synth_dir / "0000" / "mesh-f00000_smpl.obj"
    folder = tmp_path / "page.md"
    folder.mkdir()
    (tmp_path / "binary.md").write_bytes(b"\xff\xfe not text")
    for argv, message in (
            (["--pred", str(body), "--gt", str(scan), "--json", str(scan)],
             f"--json {scan}: the report is JSON: name it *.json"),
            (["--data", str(synth_dir), "--json", str(synth_dir / "0000" / "r.json")],
             f"--json {synth_dir / '0000' / 'r.json'} is within the input {synth_dir}: write it elsewhere"),
            (["--data", str(synth_dir), "--table", str(tmp_path / "t.txt")], "the table is a markdown page: name it *.md"),
            (["--data", str(synth_dir), "--table", str(folder)], f"--table {folder} is a folder: give a file path"),
            (["--data", str(synth_dir), "--table", str(tmp_path / "binary.md")], "is not a text page"),
            (["--data", str(synth_dir), "--voxel", "inf"], "--voxel must be a positive size in metres, not inf")):
        assert main(["evaluate", *argv]) == 2, argv
        error = capsys.readouterr().err
        assert error.startswith("error: ") and message in error and error.count("\n") == 1, (argv, error)
    assert scan.read_bytes().startswith(b"#") or scan.read_bytes()[:2] in (b"v ", b"mt")  # still the mesh


def test_bad_input_is_an_error_line_not_a_traceback(tmp_path):
    import subprocess
    import sys

    root = Path(__file__).resolve().parents[2]
    missing = tmp_path / "missing"
    for command in (["evaluate", "--data", str(missing)],
                    ["info", "--checkpoint", str(missing / "model.safetensors")],
                    ["register", "--scan", str(missing / "scan.obj"), "--out", str(tmp_path / "body.obj")]):
        done = subprocess.run([sys.executable, "-m", "core", *command], cwd=root, capture_output=True, text=True)
        assert done.returncode == 2 and "Traceback" not in done.stderr, (command, done.stderr)
        assert done.stderr.strip().splitlines()[-1].startswith("error: ") and str(missing) in done.stderr, done.stderr
    debugging = subprocess.run([sys.executable, "-m", "core", "info", "--checkpoint", str(missing / "model.safetensors")],
                               cwd=root, capture_output=True, text=True,
                               env={**os.environ, "EDITABLE_HUMANS_TRACEBACK": "1"})
    assert debugging.returncode == 2 and "Traceback" in debugging.stderr
    assert debugging.stderr.strip().splitlines()[-1].startswith("error: ")


def test_table_records_the_command_given_to_main(synth_dir, tmp_path, capsys):
    """main(argv) from Python (here under pytest, whose sys.argv is something else) records argv;
    --json and --table make their folders; each stage of each subject shows its progress on stderr
    (minutes each with the defaults), a few lines a stage."""
    import shlex

    from core.__main__ import main

    model = Path(__file__).resolve().parents[2] / "models" / "default.safetensors"
    argv = ["evaluate", "--data", str(synth_dir), "--checkpoint", str(model), "--scans", "1", "--fit-steps", "2",
            "--smpl-d-steps", "5", "--voxel", "0.05", "--points", "2000", "--table", str(tmp_path / "docs" / "EVALUATION.md"),
            "--json", str(tmp_path / "results" / "evaluation.json")]
    assert main(argv) == 0
    text = (tmp_path / "docs" / "EVALUATION.md").read_text()
    assert f"Command: `python -m core {shlex.join(argv)}`" in text and "(SMPL+D: 5 steps)" in text
    assert "| ours | 1 |" in text and "| ours, reposed | 1 |" in text
    assert {r["method"] for r in json.loads((tmp_path / "results" / "evaluation.json").read_text())} == \
        {"ours", "bare body", "SMPL+D", "ours, reposed"}
    progress = capsys.readouterr().err.splitlines()
    for stage in ("fit [0/2] ", "fit [2/2] ", "extraction [0/",  # the ground truth may be cached already
                  "SMPL+D baseline [1/5] ", "SMPL+D baseline [5/5] ", "extraction reposed to mesh-f00001 [0/"):
        assert any(line.startswith(f"0000/mesh-f00000: {stage}") for line in progress), (stage, progress)
    assert len(progress) < 40, progress


def test_evaluating_without_the_smpl_d_baseline_leaves_it_out(synth_dir):
    from core.workflow.evaluate import evaluate_dataset
    from core.workflow.fit import FitOptions

    model = Path(__file__).resolve().parents[2] / "models" / "default.safetensors"
    lines = []
    results = evaluate_dataset(synth_dir, model, count=1, resolution_voxel=0.05, fit_options=FitOptions(steps=2),
                               smpl_d_steps=None, points=2000, repose=False, log=lines.append)
    assert {r.method for r in results} == {"ours", "bare body"}
    assert len(lines) == 1 and lines[0].startswith("0000/mesh-f00000: ours CD ") and " | bare CD " in lines[0]
    assert "SMPL+D" not in lines[0]
