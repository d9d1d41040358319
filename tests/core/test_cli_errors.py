"""Bad command lines are refused at once, as one `error: ...` line (exit 2), before any long work
and without touching the inputs or leaving half-written outputs."""
import io
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from core.__main__ import main

MODEL = Path(__file__).resolve().parents[2] / "models" / "default.safetensors"
# Small enough that the old code, which accepted some of the refused values, still ended quickly.
SYNTH = ["synth", "--subjects", "1", "--poses", "1", "--faces", "2000", "--texture", "64", "--spacing", "0.01"]


def _error_line(capsys) -> str:
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.startswith("error: ")]
    assert len(lines) == 1, err
    return lines[0]


@pytest.fixture
def scan_copy(synth_dir, tmp_path) -> Path:
    """A scan with its generator parameter json, as in a CustomHumans-layout subject folder."""
    folder = tmp_path / "0000"
    folder.mkdir()
    for suffix in (".obj", ".mtl", ".png", ".json"):
        shutil.copy(synth_dir / "0000" / f"mesh-f00000{suffix}", folder)
    return folder / "mesh-f00000.obj"


@pytest.mark.parametrize("argv, message", [
    ([*SYNTH, "--spacing", "0"], "--spacing must be a positive grid spacing in metres, not 0"),
    ([*SYNTH, "--spacing", "-0.01"], "--spacing must be a positive"),
    ([*SYNTH, "--spacing", "nan"], "--spacing must be a positive"),
    ([*SYNTH, "--spacing", "0.0001"], "--spacing must be at least 0.003 m, not 0.0001"),  # 38 GB before
    ([*SYNTH, "--faces", "0"], "--faces must be at least 1000"),
    ([*SYNTH, "--faces", "-5"], "--faces must be at least 1000"),
    ([*SYNTH, "--texture", "0"], "--texture must be a size of 1 to 8192 pixels, not 0"),
    ([*SYNTH, "--texture", "-3"], "--texture must be a size of 1 to 8192 pixels"),
    ([*SYNTH, "--texture", "1000000"], "--texture must be a size of 1 to 8192 pixels, not 1000000"),
    (["evaluate", "--data", "missing", "--checkpoint", str(MODEL), "--scans", "0"], "--scans must be at least 1, not 0"),
    (["evaluate", "--data", "missing", "--checkpoint", str(MODEL), "--scans", "-2"], "--scans must be at least 1"),
    (["evaluate", "--data", "missing", "--checkpoint", str(MODEL), "--fit-steps", "0"], "--fit-steps must be at least 1"),
    (["evaluate", "--data", "missing", "--checkpoint", str(MODEL), "--points", "0"], "--points must be at least 1"),
    (["evaluate", "--data", "missing", "--smpl-d-steps", "0"], "--smpl-d-steps must be at least 1, not 0"),
    (["evaluate", "--pred", "a.ply", "--gt", "b.ply", "--smpl-d-steps", "5"], "--smpl-d-steps: only for --data"),
    (["evaluate", "--pred", "a.ply", "--gt", "b.ply", "--points", "-5"], "--points must be at least 1, not -5"),
    (["evaluate", "--data", "missing", "--pred", "a.ply", "--gt", "b.ply"], "give one or the other"),
    (["evaluate", "--pred", "a.ply", "--gt", "b.ply", "--table", "t.md"], "--table: only for --data"),
])
def test_bad_values_are_refused_first(argv, message, tmp_path, capsys):
    argv = [str(tmp_path / a) if a in ("missing", "a.ply", "b.ply", "t.md") else a for a in argv]
    if argv[0] == "synth":
        argv[1:1] = ["--out", str(tmp_path / "out")]
    assert main(argv) == 2
    assert message in _error_line(capsys)
    assert not (tmp_path / "out").exists() and not (tmp_path / "t.md").exists()


def test_register_refuses_to_overwrite_the_scan_or_its_parameters(scan_copy, capsys):
    before = {p.name: p.read_bytes() for p in scan_copy.parent.iterdir()}
    same_file = scan_copy.parent / ".." / "0000" / "mesh-f00000.obj"
    for out in (scan_copy, same_file):
        assert main(["register", "--scan", str(scan_copy), "--out", str(out)]) == 2
        line = _error_line(capsys)
        assert "would overwrite the scan" in line and f"--out {scan_copy.with_name('mesh-f00000_smpl.obj')}" in line
    ply = scan_copy.with_suffix(".ply")  # was renamed to X.obj, over the scan: not an OBJ path, refused
    assert main(["register", "--scan", str(scan_copy), "--out", str(ply)]) == 2
    assert f"--out {ply} must be an .obj path" in _error_line(capsys)
    assert {p.name: p.read_bytes() for p in scan_copy.parent.iterdir()} == before


def test_register_says_a_three_vertex_scan_has_too_few_vertices(tmp_path, capsys):
    (tmp_path / "tri.obj").write_text("v 0 0 0\nv 0.4 0 0\nv 0 1.7 0\nf 1 2 3\n")
    assert main(["register", "--scan", str(tmp_path / "tri.obj"), "--out", str(tmp_path / "tri_smpl.obj")]) == 2
    assert "the scan has only 3 vertices, too few to register a body to" in _error_line(capsys)


def test_register_names_the_units_given_when_they_make_no_person(scan_copy, capsys):
    """A scan in metres registered with --units cm is 1.7 cm tall: the refusal says it was read
    in cm (the units given), not in the metres the engine works in."""
    out = scan_copy.with_name("mesh-f00000_smpl.obj")
    assert main(["register", "--scan", str(scan_copy), "--out", str(out), "--units", "cm"]) == 2
    line = _error_line(capsys)
    assert re.search(r"the scan is 0\.01\d+ m across in cm: not the size of one standing person", line), line
    assert "a child under about 0.8 m tall is not registered: give its registered body beside the scan" in line
    assert re.search(r"check the units \(in m it is 1\.\d+ m: units='m', --units m\) or that", line), line
    assert not out.exists()
    # An adult in inches is a child's size in cm, which the size tells: the refusal names inches.
    from core.scan.io import Scan, load_scan, save_scan

    scan = load_scan(scan_copy)
    inches = scan_copy.with_name("inches.ply")
    save_scan(Scan(scan.vertices / 0.0254, scan.faces), inches, up="z")
    assert main(["register", "--scan", str(inches), "--out", str(out), "--up", "z"]) == 2
    line = _error_line(capsys)
    assert re.search(r"across in cm: .* \(in in it is 1\.\d+ m: units='in', --units in\)", line), line


def _unwritable_locations(tmp_path, scan, synth_dir):
    """A path below a regular file: no folder can be made there."""
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    return [
        (["register", "--scan", str(scan), "--out", str(blocker / "body.obj")], "--out"),
        (["evaluate", "--data", str(synth_dir), "--checkpoint", str(MODEL), "--fit-steps", "1", "--points", "100",
          "--voxel", "0.1", "--json", str(blocker / "r.json")], "--json"),
        (["evaluate", "--data", str(synth_dir), "--checkpoint", str(MODEL), "--fit-steps", "1", "--points", "100",
          "--voxel", "0.1", "--table", str(blocker / "t.md")], "--table"),
        ([*SYNTH, "--out", str(blocker / "data")], "--out"),
    ]


def test_output_locations_are_checked_before_the_work(scan_copy, synth_dir, tmp_path, capsys, monkeypatch):
    # The work itself fails the test: the refusal must come first.
    for work in ("core.synth.write_dataset", "core.workflow.evaluate.evaluate_dataset"):
        monkeypatch.setattr(work, lambda *args, **kwargs: pytest.fail("the work began before the refusal"))
    for argv, option in _unwritable_locations(tmp_path, scan_copy, synth_dir):
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        line = err.strip().splitlines()[-1]
        assert line.startswith(f"error: {option} {tmp_path / 'a_file'}/") and "a_file is a file, not a folder" in line, err
        assert "trying start" not in err  # refused before registering


def test_paths_of_the_wrong_kind_are_named_as_such(scan_copy, tmp_path, capsys):
    """A folder given for a file or a file for a folder is said to be one, not "not found"; a
    run inside its dataset and a missing official checkpoint are refused before any work."""
    data = scan_copy.parent.parent
    for argv, message in [
        (["register", "--scan", str(data), "--out", str(tmp_path / "b.obj")], f"{data} is a folder: give a scan file"),
        (["train", "--data", str(scan_copy), "--out", str(tmp_path / "run")], f"{scan_copy} is a file: give the dataset folder"),
        ([*SYNTH, "--out", str(scan_copy)], f"--out {scan_copy}: {scan_copy} is a file, not a folder: give a folder"),
        (["train", "--data", str(data), "--out", str(data / "run")], "is inside --data"),
        (["train", "--data", str(data), "--out", str(data)], "is inside --data"),
        (["import-official", str(tmp_path / "missing.pth"), "--out", str(tmp_path / "m.safetensors")],
         "No official checkpoint at"),
        (["import-official", str(tmp_path), "--out", str(tmp_path / "m.safetensors")], "is a folder: give the official"),
    ]:
        assert main(argv) == 2, argv
        assert message in _error_line(capsys), argv
    assert sorted(p.name for p in data.iterdir()) == ["0000"] and not (tmp_path / "run").exists()


def test_register_that_fails_late_takes_away_the_folders_it_made(scan_copy, tmp_path, capsys):
    """Landmarks of vertices the body does not have are refused once the body and scan are
    loaded: the folders made for --out go again."""
    (tmp_path / "landmarks.json").write_text('{"99999": [0.0, 1.0, 0.0]}')
    out = tmp_path / "made" / "deeper" / "body.obj"
    assert main(["register", "--scan", str(scan_copy), "--out", str(out), "--landmarks",
                 str(tmp_path / "landmarks.json")]) == 2
    assert "landmark vertex ids must be in 0..13717" in _error_line(capsys)
    assert not (tmp_path / "made").exists()


def test_register_leaves_neither_file_when_the_second_write_fails(scan_copy, monkeypatch, capsys):
    """A disk that fills up between the two files: no body OBJ without its parameters, no
    temporary files. The registration starts from the generator's parameters (no search of
    starts: 13 s instead of 30 s here); a successful register command writing both files is
    test_register.py's test_register_command_params_imply_the_params_start."""
    real_open, writes = io.open, []

    def full_disk_on_second_write(file, mode="r", *args, **kwargs):
        if "w" in mode:
            writes.append(str(file))
            if str(file).endswith("_smpl.json.partial"):  # the parameters, written after the body OBJ
                raise OSError(28, "No space left on device")
        return real_open(file, mode, *args, **kwargs)

    out = scan_copy.with_name("mesh-f00000_smpl.obj")
    command = ["register", "--scan", str(scan_copy), "--out", str(out), "--params", str(scan_copy.with_suffix(".json"))]
    before = sorted(p.name for p in scan_copy.parent.iterdir())
    monkeypatch.setattr(io, "open", full_disk_on_second_write)
    assert main(command) == 2
    assert "No space left on device" in _error_line(capsys)
    assert any(w.endswith("_smpl.obj.partial") for w in writes)  # the body was written first, then taken away
    assert sorted(p.name for p in scan_copy.parent.iterdir()) == before


def test_synth_refuses_a_folder_that_is_not_empty(tmp_path, capsys):
    old = tmp_path / "data" / "0007"
    old.mkdir(parents=True)
    (old / "mesh-f00000.obj").write_text("an old subject")
    assert main([*SYNTH, "--out", str(tmp_path / "data")]) == 2
    assert f"--out {tmp_path / 'data'} is not empty" in _error_line(capsys)
    assert [p.name for p in (tmp_path / "data").iterdir()] == ["0007"]


def test_synth_that_stops_midway_leaves_its_folder_empty(tmp_path, monkeypatch):
    """An interrupted run leaves nothing (scripts/train_default_model.sh runs synth again while the
    folder lacks synth.json, which a refusal of the half-written folder would stop)."""
    def interrupted(out, *args, **kwargs):
        (Path(out) / "0000").mkdir(parents=True)
        (Path(out) / "0000" / "mesh-f00000.obj").write_text("half a dataset")
        raise KeyboardInterrupt

    monkeypatch.setattr("core.synth.write_dataset", interrupted)
    assert main([*SYNTH, "--out", str(tmp_path / "data")]) != 0  # core.__main__ turns Ctrl-C into a line
    assert not (tmp_path / "data").exists()  # made by the run, so taken away
    (tmp_path / "mine").mkdir()
    assert main([*SYNTH, "--out", str(tmp_path / "mine")]) != 0
    assert list((tmp_path / "mine").iterdir()) == []  # the user's own folder stays, empty


def test_settings_that_ask_for_more_memory_than_there_is_are_one_error_line(tmp_path, capsys):
    """numpy's MemoryError ("Unable to allocate ... TiB") was a traceback."""
    import trimesh

    person = trimesh.creation.capsule(height=1.4, radius=0.2)
    person.apply_transform(trimesh.transformations.rotation_matrix(-np.pi / 2, [1, 0, 0]))  # Y up
    person.export(tmp_path / "pred.ply")
    person.export(tmp_path / "gt.ply")
    assert main(["evaluate", "--pred", str(tmp_path / "pred.ply"), "--gt", str(tmp_path / "gt.ply"),
                 "--points", str(10**13)]) == 2
    line = _error_line(capsys)
    assert "Unable to allocate" in line and line.endswith("(out of memory: choose smaller settings)")
