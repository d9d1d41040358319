"""examples/steps.py as a user runs it: one step per command on a .blend, bad arguments refused
before Blender starts, an operator's refusal reported once with exit code 2."""
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def steps(*args):
    # As a user runs it: reports, not raised errors, and its own throw-away Blender folder.
    env = {k: v for k, v in os.environ.items() if k not in ("EDITABLE_HUMANS_RAISE_ERRORS", "BLENDER_USER_RESOURCES")}
    return subprocess.run([sys.executable, str(ROOT / "examples/steps.py"), *map(str, args)],
                          capture_output=True, text=True, timeout=600, env=env)


def test_bad_arguments_are_refused_before_blender_starts(tmp_path):
    for args, message in ((["swap"], "swap needs --source"),
                          (["new", "--seeds", "-1", "2"], "--seeds: -1 is below 0"),
                          (["paint", "--resolution", "0"], "--resolution: 0 is below 64"),
                          (["fit", "--scan", "s.obj", "--steps", "0"], "--steps: 0 is below 1")):
        result = steps(*args, "--save", tmp_path / "a.blend")
        assert result.returncode == 2 and message in result.stderr, (args, result.stderr)
    result = steps("new", "--save", tmp_path / "missing" / "a.blend")
    assert result.returncode == 2 and "the folder" in result.stderr and "does not exist" in result.stderr
    assert not list(tmp_path.iterdir())


def test_a_step_saves_the_blend_and_a_refusal_is_reported_once(extension_zip, checkpoint, tmp_path):
    blend = tmp_path / "a.blend"
    common = ["--extension-dir", extension_zip.parent, "--checkpoint", checkpoint]
    made = steps("new", "--entry", 1, "--save", blend, *common)
    assert made.returncode == 0, made.stderr
    assert "active avatar: Human 1" in made.stdout and blend.stat().st_size > 0
    refused = steps("swap", "--blend", blend, "--source", "nobody", "--save", tmp_path / "b.blend", *common)
    assert refused.returncode == 2
    assert (refused.stdout + refused.stderr).count("No source avatar 'nobody'") == 1
    assert not (tmp_path / "b.blend").exists()
    # A refit of unpainted views names the script's flag, not only the panel's option.
    views = steps("paint", "--blend", blend, "--resolution", 64, "--save", tmp_path / "c.blend", *common)
    assert views.returncode == 0, views.stderr
    unpainted = steps("refit", "--blend", tmp_path / "c.blend", "--save", tmp_path / "d.blend", *common)
    assert unpainted.returncode == 2 and "with --everywhere" in unpainted.stderr, unpainted.stdout + unpainted.stderr
    assert not (tmp_path / "d.blend").exists()
