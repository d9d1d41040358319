"""`python -m core train` refuses bad input with one `error: ...` line (exit 2) before the scans load,
and leaves nothing written; a run folder is continued only with --resume."""
import json
import os
import shutil

import pytest
import torch

from core.__main__ import main
from core.train.config import load_config

SMALL = ["--steps", "1", "--batch-size", "2", "--points-per-scan", "1024", "--adversarial-from-epoch", "-1",
         "--budget-mb", "1"]


@pytest.fixture
def refuse_loading(monkeypatch):
    """Every check here comes before the scans load: loading them fails the test."""
    def load(*args, **kwargs):
        raise AssertionError("the scans were loaded before the bad input was refused")

    monkeypatch.setattr("core.train.data.load_training_scans", load)


def train_error(capsys, tmp_path, *options: str, out=None, data=None) -> str:
    """The one error line of a refused `train` run (on an empty data folder unless `data` is given)."""
    out = tmp_path / "run" if out is None else out
    code = main(["train", "--data", str(tmp_path if data is None else data), "--out", str(out), *options])
    printed, errors = capsys.readouterr()
    assert code == 2, printed + errors
    lines = errors.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), errors
    return lines[0]


def test_the_device_is_checked_first(tmp_path, capsys, monkeypatch, refuse_loading):
    assert "--device gpu is not a device: use --device cpu, cuda, cuda:N or auto" in train_error(
        capsys, tmp_path, "--device", "gpu")
    assert "is not a device" in train_error(capsys, tmp_path, "--device", "cuda:x")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    for device in ("cuda", "cuda:0"):
        message = train_error(capsys, tmp_path, "--device", device)
        assert "CUDA is not available" in message and message.endswith("use --device cpu or auto")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    assert "--device cuda:1: this machine has 1 CUDA device(s), cuda:0 to cuda:0" in train_error(
        capsys, tmp_path, "--device", "cuda:1")
    assert not (tmp_path / "run").exists()


def test_the_resume_file_is_checked_before_the_scans_load(tmp_path, capsys, refuse_loading):
    run = tmp_path / "run"
    assert "--resume: no train_state.pt in" in train_error(capsys, tmp_path, "--resume")
    run.mkdir()
    state = run / "train_state.pt"
    torch.save({"step": 3, "weights": torch.zeros(10_000)}, state)
    state.write_bytes(state.read_bytes()[:5000])  # cut short, as by a full disk
    cut = train_error(capsys, tmp_path, "--resume")
    assert f"--resume: {state} is not a readable training state" in cut and "truncated" in cut and len(cut) < 300
    state.write_text("step = 3\n")
    assert f"--resume: {state} is not a readable training state" in train_error(capsys, tmp_path, "--resume")
    torch.save([1, 2], state)
    assert f"--resume: {state} is not a training state saved by" in train_error(capsys, tmp_path, "--resume")
    torch.save({"step": 3, "scans": [], "extra": RunsCode(tmp_path / "ran")}, state)  # a pickle that runs code
    refused = train_error(capsys, tmp_path, "--resume")
    assert f"--resume: {state} is not a readable training state: it holds Python objects" in refused, refused
    assert not (tmp_path / "ran").exists()


class RunsCode:
    """Unpickling this makes a folder: what a training state from elsewhere could do on load."""

    def __init__(self, folder):
        self.folder = str(folder)

    def __reduce__(self):
        return os.mkdir, (self.folder,)


@pytest.mark.parametrize("options, expected", [
    ([1, 2], 'must hold a JSON object of options such as {"batch_size": 4}, not [1, 2]'),
    ({"batch_size": "four"}, "batch_size must be an integer, got 'four' (set by --batch-size or --config)"),
    ({"batch_size": 2.5}, "batch_size must be an integer, got 2.5"),
    ({"batch_size": True}, "batch_size must be an integer, got True"),
    ({"betas": 5}, "betas must be a list of 2 numbers, got 5 (set by --config)"),
    ({"betas": [0.5, "x"]}, "betas must be a list of 2 numbers, got (0.5, 'x')"),
    ({"betas": [0.5, 0.9, 0.99]}, "betas must be a list of 2 numbers"),
    ({"w_sdf": None}, "w_sdf must be a number, got None"),
    ({"lr_decay_from_step": "soon"}, "lr_decay_from_step must be an integer or null, got 'soon'"),
    ({"preset": ["paper"]}, "Unknown training preset '['paper']'"),
    ({"patch_size": 12}, "patch_size must be a power of two >= 8, got 12 (set by --config)"),
    ({"checkpoint_every": 0}, "checkpoint_every must be >= 1, got 0 (set by --config)"),
    ({"pca_texture": 0}, "pca_texture must be >= 1, got 0 (set by --config)"),
    ({"w_sdf": -1}, "w_sdf must be >= 0.0, got -1 (set by --config)"),
    ({"render_resolution": 8}, "render_resolution must be >= 32, got 8"),
    ({"w_rgb": float("nan")}, "w_rgb must be >= 0.0, got nan"),
    ({"lr_decoder": float("inf")}, "lr_decoder must be finite, got inf (set by --config)"),  # JSON's Infinity
    # Adam would refuse these only after the scans load, naming no option.
    ({"lr_decoder": -1}, "lr_decoder must be >= 0.0, got -1 (set by --config)"),
    ({"lr_discriminator": float("nan")}, "lr_discriminator must be >= 0.0, got nan"),
    ({"betas": [0.5, 1.5]}, "betas must be two numbers in [0, 1), got [0.5, 1.5] (set by --config)"),
    ({"betas": [-0.1, 0.9]}, "betas must be two numbers in [0, 1), got [-0.1, 0.9]"),
    # Patches larger than the views they are cut from would be compared misaligned.
    ({"patch_size": 64, "render_resolution": 32}, "patch_size 64 is larger than render_resolution 32"),
])
def test_a_config_of_the_wrong_shape_or_type_is_named(tmp_path, capsys, refuse_loading, options, expected):
    path = tmp_path / "options.json"
    path.write_text(json.dumps(options))
    message = train_error(capsys, tmp_path, "--config", str(path))
    assert expected in message and len(message) < 200, message


def test_flag_values_are_named_by_their_flag_and_allowed_values_pass(tmp_path, capsys, refuse_loading):
    message = train_error(capsys, tmp_path, "--batch-size", "0")
    assert message == "error: batch_size must be >= 1, got 0 (set by --batch-size or --config)"
    assert "lr_half_life_steps must be >= 1, got 0 (set by --lr-half-life-steps" in train_error(
        capsys, tmp_path, "--lr-half-life-steps", "0")
    # Null where an option may be off, an integer for a float, a list for betas.
    path = tmp_path / "options.json"
    path.write_text('{"lr_decay_from_step": null, "adversarial_from_epoch": null, "w_sdf": 100, "betas": [0, 0.9]}')
    config = load_config(path, lr_decay_from_step=None)
    assert (config.lr_decay_from_step, config.adversarial_from_epoch, config.w_sdf, config.betas) == (
        None, None, 100, (0, 0.9))


def test_steps_epochs_and_budget_must_be_positive(tmp_path, capsys, refuse_loading):
    for steps in ("0", "-3"):
        assert f"--steps must be >= 1 (the total, resumed steps included), got {steps}" in train_error(
            capsys, tmp_path, "--steps", steps)
    assert "nothing would be trained" in train_error(capsys, tmp_path, "--epochs", "0")
    for budget in ("0", "-1", "nan", "inf", "1e9", "0.01"):  # 0.01 failed after the body and a scan had loaded
        assert "--budget-mb must be 0.033 (1000 points) to 4096" in train_error(capsys, tmp_path, "--budget-mb", budget)
    for seed in (str(2 ** 64), "-1"):  # 2^64 failed in torch.manual_seed after the scans had loaded
        assert f"seed must be 0 to 2^63 - 1, got {seed} (set by --seed or --config)" in train_error(
            capsys, tmp_path, "--seed", seed)
    assert not (tmp_path / "run").exists()


def test_an_existing_run_is_not_overwritten_without_resume(tmp_path, capsys, refuse_loading):
    run = tmp_path / "run"
    run.mkdir()
    (run / "train_state.pt").write_bytes(b"a run's state")
    (run / "log.csv").write_text("step\n1\n")
    message = train_error(capsys, tmp_path)
    assert f"--out {run} already holds a run (train_state.pt): pass --resume to continue it, or choose another " \
           f"--out" in message
    assert sorted(p.name for p in run.iterdir()) == ["log.csv", "train_state.pt"]
    assert (run / "train_state.pt").read_bytes() == b"a run's state"


def test_an_unregistered_scan_is_refused_before_any_scan_loads(synth_dir, tmp_path, capsys, refuse_loading):
    data = tmp_path / "data"
    shutil.copytree(synth_dir, data)
    for suffix in (".json", "_smpl.obj", "_smpl.json"):
        (data / "0000" / f"mesh-f00001{suffix}").unlink(missing_ok=True)
    message = train_error(capsys, tmp_path, data=data)
    assert f"{data / '0000' / 'mesh-f00001.obj'} has no registered body: register it first (python -m core " \
           f"register --scan" in message
    assert not (tmp_path / "run").exists()


def test_a_kept_model_is_not_overwritten_by_a_new_run(synth_dir, tmp_path, capsys, refuse_loading):
    run = tmp_path / "run"
    run.mkdir()
    (run / "model.safetensors").write_bytes(b"a model worth keeping")
    assert f"--out {run} already holds a model (model.safetensors) but no train_state.pt to resume" in train_error(
        capsys, tmp_path, data=synth_dir)
    assert (run / "model.safetensors").read_bytes() == b"a model worth keeping"


def test_an_unwritable_out_is_refused_before_the_scans_load(synth_dir, tmp_path, capsys, refuse_loading):
    taken = tmp_path / "a_file"
    taken.write_text("not a folder")
    assert f"--out {taken}: {taken} is a file, not a folder" in train_error(capsys, tmp_path, out=taken,
                                                                               data=synth_dir)
    assert f"--out {taken / 'run'}: {taken} is a file, not a folder" in train_error(capsys, tmp_path, out=taken / "run",
                                                                              data=synth_dir)
    assert taken.read_text() == "not a folder"


def test_a_cache_that_cannot_be_a_folder_is_refused_before_the_scans_load(synth_dir, tmp_path, capsys,
                                                                          refuse_loading):
    (tmp_path / "cache.json").write_text("{}")
    message = train_error(capsys, tmp_path, "--cache", str(tmp_path / "cache.json"), data=synth_dir)
    assert f"--cache {tmp_path / 'cache.json'}: {tmp_path / 'cache.json'} is a file, not a folder" in message
    assert not (tmp_path / "run").exists()


def test_the_work_s_error_survives_a_run_folder_another_rank_took_away(tmp_path):
    """Each torchrun rank may have made --out; the first to fail removes it, and the others'
    cleanup must not replace their error with a missing folder's."""
    from core.paths import output_folder

    with pytest.raises(ValueError, match="a scan has no faces"):
        with output_folder(tmp_path / "run", "--out"):
            (tmp_path / "run").rmdir()  # another rank's cleanup
            raise ValueError("a scan has no faces")


def test_data_without_scans_is_refused_before_out_is_created(tmp_path, capsys, refuse_loading):
    missing = tmp_path / "no_such_folder"
    assert train_error(capsys, tmp_path, data=missing) == f"error: Dataset folder not found: {missing}"
    (tmp_path / "subject").mkdir()  # a folder, but no scan in any layout
    assert "no CustomHumans (<subject>/mesh-fXXXXX.obj) or THuman2.0 (<id>/<id>.obj) scans found" in train_error(
        capsys, tmp_path)
    assert not (tmp_path / "run").exists()


def test_a_scan_that_fails_to_load_leaves_no_run_folder(synth_dir, tmp_path, capsys):
    """--out is made before the scans load (an unwritable one fails at once); a run that then fails
    while loading them takes away the empty folder it made, and only that."""
    data = tmp_path / "data"
    shutil.copytree(synth_dir, data)
    (data / "0000" / "mesh-f00001.obj").write_text("v 0 0 0\nv 1 0 0\n")  # cut short: no faces
    message = train_error(capsys, tmp_path, *SMALL, data=data)
    assert str(data / "0000" / "mesh-f00001.obj") in message
    assert not (tmp_path / "run").exists()
    kept = tmp_path / "kept"
    kept.mkdir()  # the user's own empty folder stays
    train_error(capsys, tmp_path, *SMALL, data=data, out=kept)
    assert kept.is_dir()


def test_a_state_copied_into_a_new_folder_resumes_there(synth_dir, tmp_path, capsys):
    # As scripts/train_default_model.sh branches a run: copy its train_state.pt, then --resume.
    first, branch = tmp_path / "first", tmp_path / "branch"
    assert main(["train", "--data", str(synth_dir), "--out", str(first), *SMALL]) == 0
    umask = os.umask(0)
    os.umask(umask)
    assert (first / "model.safetensors").stat().st_mode & 0o777 == 0o666 & ~umask
    branch.mkdir()
    shutil.copy(first / "train_state.pt", branch)
    capsys.readouterr()
    assert main(["train", "--data", str(synth_dir), "--out", str(branch), "--resume", *SMALL, "--steps", "2"]) == 0
    assert "Resumed at step 1" in capsys.readouterr().out
    assert torch.load(branch / "train_state.pt", weights_only=False)["step"] == 2
    assert main(["train", "--data", str(synth_dir), "--out", str(first), *SMALL]) == 2
    assert "pass --resume to continue it" in capsys.readouterr().err


@pytest.fixture(scope="module")
def saved_run(synth_dir, tmp_path_factory):
    """The train_state.pt of a real one-step run with SMALL's options."""
    out = tmp_path_factory.mktemp("saved") / "run"
    assert main(["train", "--data", str(synth_dir), "--out", str(out), *SMALL]) == 0
    return out / "train_state.pt"


def resumable(saved_run, tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    shutil.copy(saved_run, run)
    return run


def test_a_resume_that_would_train_nothing_is_refused(saved_run, tmp_path, capsys, refuse_loading):
    run = resumable(saved_run, tmp_path)
    saved = (run / "train_state.pt").read_bytes()
    assert f"--resume: the run in {run} is already at step 1, so --steps 1 trains nothing: pass --steps 2 or more" \
           in train_error(capsys, tmp_path, "--resume", *SMALL)
    epochs = [*SMALL[2:], "--epochs", "1"]  # no --steps: 1 epoch of 2 scans in batches of 2
    assert "already at step 1, so 1 epochs of 2 scans (1 steps) trains nothing" in train_error(
        capsys, tmp_path, "--resume", *epochs)
    assert (run / "train_state.pt").read_bytes() == saved and sorted(p.name for p in run.iterdir()) == ["train_state.pt"]


def test_a_resume_with_another_patch_size_is_refused_before_the_scans_load(saved_run, tmp_path, capsys,
                                                                             refuse_loading):
    resumable(saved_run, tmp_path)
    path = tmp_path / "options.json"
    path.write_text('{"patch_size": 16}')
    message = train_error(capsys, tmp_path, "--resume", *SMALL, "--steps", "2", "--config", str(path))
    assert "--resume: the run was saved with patch_size 32, this one has 16" in message


def test_a_resume_on_other_data_is_refused(saved_run, synth_dir, tmp_path, capsys, refuse_loading):
    """Other scan names: before the scans load. The same names with other samples (another
    --budget-mb, or another dataset of the same layout): once they are loaded."""
    resumable(saved_run, tmp_path)
    other = tmp_path / "other"
    shutil.copytree(synth_dir / "0000", other / "0007")
    assert "--resume: the run was trained on 2 scans, --data gives 2; scan 1 was '0000/mesh-f00000', --data gives " \
           "'0007/mesh-f00000': resume with the same data folder" in train_error(
               capsys, tmp_path, "--resume", *SMALL, "--steps", "2", data=other)
    shutil.rmtree(other / "0007")  # the same first scan, the second one missing
    shutil.copytree(synth_dir / "0000", other / "0000")
    (other / "0000" / "mesh-f00001.obj").unlink()
    assert "the run was trained on 2 scans, --data gives 1; scan 2 was '0000/mesh-f00001', --data gives nothing" in \
        train_error(capsys, tmp_path, "--resume", *SMALL, "--steps", "2", data=other)


def test_a_resume_with_another_budget_is_refused(saved_run, synth_dir, tmp_path, capsys, monkeypatch):
    """The budget is in the state: another one is refused before the scans load (a resume without
    --budget-mb takes the run's, test_a_resume_goes_on_with_the_options_it_was_saved_with); a
    state saved before it was kept is refused once the samples are found to differ."""
    import torch

    run = resumable(saved_run, tmp_path)
    saved = (run / "train_state.pt").read_bytes()
    with monkeypatch.context() as patch:
        patch.setattr("core.train.data.load_training_scans", lambda *a, **k: pytest.fail("the scans were loaded"))
        assert main(["train", "--data", str(synth_dir), "--out", str(run), "--resume", *SMALL[:-1], "2",
                     "--steps", "2"]) == 2
    assert capsys.readouterr().err.strip().splitlines()[-1] == (
        "error: --resume: the run was started with --budget-mb 1, not 2, so its samples differ: drop --budget-mb, or "
        "start a new run")
    older = torch.load(run / "train_state.pt", weights_only=True)
    del older["budget_mb"]
    torch.save(older, run / "train_state.pt")
    saved = (run / "train_state.pt").read_bytes()
    assert main(["train", "--data", str(synth_dir), "--out", str(run), "--resume", *SMALL[:-1], "2", "--steps", "2"]) == 2
    error = capsys.readouterr().err.strip().splitlines()[-1]
    assert error == ("error: --resume: the training samples of 0000/mesh-f00000 and 1 more differ from the saved "
                     "run's (another scan or registered body under the same name, or another --budget-mb): resume "
                     "with the data folder and --budget-mb the run was started with, or start a new run")
    assert (run / "train_state.pt").read_bytes() == saved


def test_a_resume_with_changed_options_names_them(saved_run, synth_dir, tmp_path, capsys):
    run = resumable(saved_run, tmp_path)
    assert main(["train", "--data", str(synth_dir), "--out", str(run), "--resume", *SMALL, "--steps", "2",
                 "--batch-size", "1", "--seed", "4"]) == 0
    warnings = [line for line in capsys.readouterr().err.splitlines() if line.startswith("warning:")]
    assert warnings == ["warning: resuming with options changed from those the run was saved with: batch_size 2 -> 1, "
                        "seed 0 -> 4; it goes on with the new values"]


def test_a_resume_goes_on_with_the_options_it_was_saved_with(saved_run, synth_dir, tmp_path, capsys):
    """`--resume` alone (as the refusal of an existing --out suggests) keeps the run's own options;
    it took the preset's before (batch_size 4, 20,480 points, the 2D stage from epoch 10)."""
    import torch

    run = resumable(saved_run, tmp_path)
    saved = torch.load(run / "train_state.pt", weights_only=True)["config"]
    assert main(["train", "--data", str(synth_dir), "--out", str(run), "--resume", "--steps", "2",
                 "--budget-mb", "1"]) == 0
    assert not [line for line in capsys.readouterr().err.splitlines() if line.startswith("warning:")]
    resumed = torch.load(run / "train_state.pt", weights_only=True)
    assert resumed["step"] == 2 and resumed["config"] == saved
    assert (saved["batch_size"], saved["points_per_scan"], saved["adversarial_from_epoch"]) == (2, 1024, None)


def test_a_plain_resume_trains_to_the_total_the_run_was_given(saved_run, synth_dir, tmp_path, capsys):
    """The state keeps --steps: a stopped run resumed as its message says (--resume alone) goes on
    to that total, not to its epochs (200 steps for a run asked for 400, or 1,600 for 219);
    epochs given again (--epochs, or a --config) count instead."""
    run = resumable(saved_run, tmp_path)
    state = torch.load(run / "train_state.pt", weights_only=True)
    assert (state["step"], state["total_steps"]) == (1, 1)
    state["total_steps"] = 3  # as saved by a run asked for --steps 3 and stopped after step 1
    torch.save(state, run / "train_state.pt")
    assert main(["train", "--data", str(synth_dir), "--out", str(run), "--resume"]) == 0
    assert "2 scans of 1 subjects, 3 steps" in capsys.readouterr().out
    assert torch.load(run / "train_state.pt", weights_only=True)["step"] == 3
    assert "already at step 3, so 1 epochs of 2 scans (1 steps) trains nothing" in train_error(
        capsys, tmp_path, "--resume", "--epochs", "1")
    (tmp_path / "epochs.json").write_text('{"epochs": 2}')  # so does a --config that sets them
    assert "already at step 3, so 2 epochs of 2 scans (2 steps) trains nothing" in train_error(
        capsys, tmp_path, "--resume", "--config", str(tmp_path / "epochs.json"))


def test_a_plain_resume_reads_the_run_s_own_cache(synth_dir, tmp_path, capsys, monkeypatch):
    """A run given --cache resumes from that cache without it: before, it sampled every scan
    again into the default cache (minutes to hours on a real dataset)."""
    own, run = tmp_path / "own_cache", tmp_path / "run"
    assert main(["train", "--data", str(synth_dir), "--out", str(run), *SMALL, "--cache", str(own)]) == 0
    monkeypatch.setenv("EDITABLE_HUMANS_CACHE", str(tmp_path / "empty_default"))
    capsys.readouterr()
    assert main(["train", "--data", str(synth_dir), "--out", str(run), "--resume", "--steps", "2"]) == 0
    printed = capsys.readouterr().out
    assert "0000/mesh-f00000 (cached)" in printed and "0000/mesh-f00001 (cached)" in printed, printed
    assert not (tmp_path / "empty_default" / "groundtruth").exists()


def test_a_half_life_without_a_decay_start_is_refused(tmp_path, capsys, refuse_loading):
    assert ("lr_half_life_steps 100 (set by --lr-half-life-steps or --config) does nothing without "
            "lr_decay_from_step (--lr-decay-from-step") in train_error(capsys, tmp_path, *SMALL, "--lr-half-life-steps",
                                                                       "100")
    # From a --config file too, where it changed nothing before.
    (tmp_path / "decay.json").write_text('{"lr_half_life_steps": 300}')
    assert "lr_half_life_steps 300 (set by --lr-half-life-steps or --config) does nothing" in train_error(
        capsys, tmp_path, *SMALL, "--config", str(tmp_path / "decay.json"))
    # A full dump of the options (the preset's half-life, no decay) is read as before.
    from core.train.config import TrainConfig
    (tmp_path / "dump.json").write_text(json.dumps(TrainConfig().to_dict()))
    assert "does nothing" not in train_error(capsys, tmp_path, *SMALL, "--config", str(tmp_path / "dump.json"))
    (tmp_path / "decay.json").write_text('{"lr_half_life_steps": 300, "lr_decay_from_step": 5}')
    assert "does nothing" not in train_error(capsys, tmp_path, *SMALL, "--config", str(tmp_path / "decay.json"))


def test_a_one_subject_dataset_says_the_2d_stage_stays_off(synth_dir, tmp_path, capsys):
    # The official preset turns the 2D stage on from epoch 10; it needs 2 or more subjects.
    small = SMALL[:6] + SMALL[8:]  # no --adversarial-from-epoch
    assert "--adversarial-from-epoch" not in small
    assert main(["train", "--data", str(synth_dir), "--out", str(tmp_path / "run"), *small]) == 0
    lines = [line for line in capsys.readouterr().out.splitlines() if "2D stage" in line]
    assert lines == [f"The 2D stage (adversarial_from_epoch 10) stays off: it renders avatars sampled from the "
                     f"dictionary's PCA, which needs scans of 2 or more subjects, and {synth_dir} has 1"]


def test_more_processes_than_the_batch_are_refused_before_joining(tmp_path, capsys, monkeypatch, refuse_loading):
    monkeypatch.setenv("WORLD_SIZE", "3")  # as torchrun --nproc_per_node 3 sets it
    assert "batch_size 2 is global, split over the 3 processes torchrun starts: 1 would have no scan and idle; pass " \
           "--batch-size 3 or more, or start at most 2 processes" in train_error(capsys, tmp_path, *SMALL)


def test_more_processes_than_scans_are_refused_before_joining(synth_dir, tmp_path, capsys, monkeypatch,
                                                              refuse_loading):
    """A batch of 4 from 2 scans holds 2: of 3 processes, one had nothing to do on every step."""
    monkeypatch.setenv("WORLD_SIZE", "3")
    assert f"--data {synth_dir} has 2 scans, fewer than the 3 processes torchrun starts: 1 would have no scan and " \
           f"idle on every step; start at most 2 processes" in train_error(
               capsys, tmp_path, *SMALL, "--batch-size", "4", data=synth_dir)


def test_each_torchrun_process_needs_its_own_gpu(tmp_path, capsys, monkeypatch, refuse_loading):
    # No GPU here: the checks that come before any CUDA call, under torchrun's variables.
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    monkeypatch.setenv("LOCAL_WORLD_SIZE", "2")
    monkeypatch.setenv("LOCAL_RANK", "1")
    assert "torchrun starts 2 processes on this machine, which has 1 CUDA device(s): pass --nproc_per_node 1 or " \
           "less" in train_error(capsys, tmp_path, "--device", "cuda")
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    assert "--device cuda:0: under torchrun each process takes the GPU of its LOCAL_RANK; pass --device cuda or " \
           "auto" in train_error(capsys, tmp_path, "--device", "cuda:0")
