"""`python -m core train --data DIR --out RUN [--config FILE] [--preset P] [--resume]`.

Single process: `python -m core train ...`. Distributed: `torchrun --nproc_per_node K -m core train
...` (gloo on CPU, nccl on GPU); rank 0 writes logs and checkpoints.
"""
from __future__ import annotations

import argparse
import csv
import math
import os
import pickle
import signal
import sys
from pathlib import Path

import torch

from ..defaults import GROUND_TRUTH_MB
from ..groundtruth import MIN_BUDGET_BYTES
from ..paths import output_folder, prepare_output, replaced_when_written
from .config import DEFAULT_PRESET, FLAG_OPTIONS, PRESETS, load_config


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", type=Path, required=True, help="dataset folder (CustomHumans or THuman2.0 layout)")
    parser.add_argument("--out", type=Path, required=True, help="run folder: train_state.pt, model.safetensors, log.csv")
    parser.add_argument("--config", type=Path, help="JSON file of training options (see core/train/config.py)")
    parser.add_argument("--preset", choices=sorted(PRESETS),
                        help=f"hyper-parameter preset (default: the --config file's \"preset\", else {DEFAULT_PRESET}; "
                             f"on --resume: the run's own)")
    parser.add_argument("--epochs", type=int, help="override the number of epochs")
    parser.add_argument("--steps", type=int,
                        help="stop after this many steps in all (default: epochs; on --resume without --epochs: the "
                             "run's own)")
    parser.add_argument("--adversarial-from-epoch", type=int, help="start of the 2D stage (-1: off)")
    parser.add_argument("--points-per-scan", type=int, help="override sampled points per scan and step")
    parser.add_argument("--batch-size", type=int, help="override scans per step (global)")
    parser.add_argument("--seed", type=int, help="override the seed")
    parser.add_argument("--lr-decay-from-step", type=int,
                        help="from this step on, halve every learning rate each --lr-half-life-steps (default: constant)")
    parser.add_argument("--lr-half-life-steps", type=int, help="steps per halving of the learning rates (default 500)")
    parser.add_argument("--resume", action="store_true", help="continue from RUN/train_state.pt")
    parser.add_argument("--device", default="auto", help="cpu, cuda, cuda:N or auto (default)")
    parser.add_argument("--cache", type=Path, help="ground-truth cache folder (default: <engine cache>/groundtruth; "
                                                   "on --resume: the run's own)")
    parser.add_argument("--budget-mb", type=float, help=f"ground-truth cache size per scan in MiB (default {GROUND_TRUTH_MB}; "
                                                        f"a resumed run's own)")


MAX_BUDGET_MB = 4096


def run(args: argparse.Namespace) -> int:
    from ..body import load_body
    from ..progress import run_steps
    from .data import load_training_scans, training_records
    from .trainer import (MIN_SUBJECTS_2D, MODEL_FILE, STATE_FILE, Trainer, TrainingDiverged, check_resumed_scans,
                          init_distributed, launched_world_size, planned_steps, resume_path, resumed_config_changes,
                          steps_per_epoch)

    # Every option is checked before the scans load (minutes) and training starts (hours).
    device = process_device(parse_device(args.device))
    overrides = {name: getattr(args, name) for name in FLAG_OPTIONS if getattr(args, name) is not None}
    # A resumed run goes on with the options it was saved with, but those given now.
    state = load_state(resume_path(args.out), device) if args.resume else None
    config = load_config(args.config, args.preset, state.get("config") if state else None, **overrides)
    if args.steps is not None and args.steps < 1:
        raise ValueError(f"--steps must be >= 1 (the total, resumed steps included), got {args.steps}")
    steps = args.steps
    # The total the run was given (None: its epochs; states before 2026-12-25), unless the epochs
    # are set anew (--epochs, or a --config or --preset that changes them).
    if state is not None and steps is None and config.epochs == state.get("config", {}).get("epochs"):
        steps = state.get("total_steps")
    if steps is None and config.epochs < 1:
        raise ValueError("epochs is 0 (set by --epochs or --config): nothing would be trained; give --epochs or "
                         "--steps of 1 or more")
    min_budget_mb = math.ceil(MIN_BUDGET_BYTES / 2 ** 20 * 1000) / 1000  # as printed: 0.033
    if args.budget_mb is not None and not min_budget_mb <= args.budget_mb <= MAX_BUDGET_MB:
        raise ValueError(f"--budget-mb must be {min_budget_mb:g} (1000 points) to {MAX_BUDGET_MB} (MiB of ground "
                         f"truth per scan, all held in memory), got {args.budget_mb:g}")
    budget_mb = args.budget_mb
    if state is not None:  # the samples of another budget differ: found only after every scan loads
        saved_budget = state.get("budget_mb")  # states saved before 2026-12-25 have none
        if budget_mb is not None and saved_budget is not None and budget_mb != saved_budget:
            raise ValueError(f"--resume: the run was started with --budget-mb {saved_budget:g}, not {budget_mb:g}, "
                             f"so its samples differ: drop --budget-mb, or start a new run")
        budget_mb = saved_budget if budget_mb is None else budget_mb
    budget_mb = GROUND_TRUTH_MB if budget_mb is None else budget_mb
    world = launched_world_size()
    if world > config.batch_size:
        raise ValueError(f"batch_size {config.batch_size} is global, split over the {world} processes torchrun "
                         f"starts: {world - config.batch_size} would have no scan and idle; pass --batch-size {world} "
                         f"or more, or start at most {config.batch_size} processes (torchrun --nproc_per_node)")
    changes = []
    if args.resume:
        changes = resumed_config_changes(state.get("config", {}), config)
        done, scan_count = int(state["step"]), len(state["scans"])
        total = planned_steps(config, scan_count, steps)
        if total <= done:
            given = f"--steps {steps}" if steps is not None else \
                f"{config.epochs} epochs of {scan_count} scans ({total} steps)"
            raise ValueError(f"--resume: the run in {args.out} is already at step {done}, so {given} trains nothing: "
                             f"pass --steps {done + 1} or more (the total, resumed steps included)")
    elif (args.out / STATE_FILE).exists():
        raise ValueError(f"--out {args.out} already holds a run ({STATE_FILE}): pass --resume to continue it, "
                         f"or choose another --out")
    elif (args.out / MODEL_FILE).exists():  # a model kept without its run state: a new run would replace it
        raise ValueError(f"--out {args.out} already holds a model ({MODEL_FILE}) but no {STATE_FILE} to resume: "
                         f"choose another --out, or move the model away first")
    records = training_records(args.data)  # a missing or scan-less --data is refused before --out is created
    if world > len(records):  # a step draws each scan once at most
        raise ValueError(f"--data {args.data} has {len(records)} scans, fewer than the {world} processes torchrun "
                         f"starts: {world - len(records)} would have no scan and idle on every step; start at most "
                         f"{len(records)} processes (torchrun --nproc_per_node)")
    if Path(args.data).resolve() in (Path(args.out).resolve(), *Path(args.out).resolve().parents):
        raise ValueError(f"--out {args.out} is inside --data {args.data}: the run's files would be written into the "
                         f"dataset; choose an --out outside it")
    cache = args.cache
    if cache is None and state is not None and state.get("cache_dir"):
        cache = Path(state["cache_dir"])  # the run's own (sampling every scan again takes minutes to hours)
    if cache is not None:  # a file there would fail only after the first scan's ground truth (minutes)
        prepare_output(cache, "--cache", folder=True)
    if args.resume:  # before the scans load and sample (minutes)
        check_resumed_scans(state["scans"], [record.name for record in records])
    with output_folder(args.out, "--out"):  # taken away again if the scans fail to load
        distributed = init_distributed(device)
        say = print if distributed.is_main else (lambda *a, **k: None)
        if changes:
            say(f"warning: resuming with options changed from those the run was saved with: {', '.join(changes)}; it "
                f"goes on with the new values", file=sys.stderr)
        body = load_body("anny")
        say(f"Loading scans from {args.data} ...", flush=True)
        # The real views (ray-cast per scan, minutes) only for a 2D stage this run reaches.
        start_2d = config.adversarial_from_epoch
        first_2d_step = None if start_2d is None else start_2d * steps_per_epoch(len(records), config.batch_size)
        renders_2d = first_2d_step is not None and planned_steps(config, len(records), steps) > first_2d_step
        scans = run_steps(load_training_scans(args.data, body, cache_dir=cache, budget_mb=budget_mb,
                                              render_views=renders_2d,
                                              resolution=config.render_resolution),
                          lambda p: say(f"  {p}", flush=True))
        trainer = Trainer(scans, body, config, args.out, device=device, distributed=distributed, budget_mb=budget_mb,
                          total_steps=steps, cache_dir=cache)
        if args.resume:
            trainer.load_state_dict(state)
            del state  # its tensors, on the device, are copies of the trainer's now
            say(f"Resumed at step {trainer.step}")
    if config.adversarial_from_epoch is not None and not trainer.enough_subjects_for_2d:
        say(f"The 2D stage (adversarial_from_epoch {config.adversarial_from_epoch}) stays off: it renders avatars "
            f"sampled from the dictionary's PCA, which needs scans of {MIN_SUBJECTS_2D} or more subjects, and "
            f"{args.data} has {len(trainer.geometry)}")
    total = planned_steps(config, len(scans), steps)
    say(f"Training {len(scans)} scans of {len(trainer.geometry)} subjects, {total} steps "
        f"({trainer.steps_per_epoch}/epoch), preset '{config.preset}', on {device} x {distributed.world}")
    bar = _progress_bar(total, trainer.step) if distributed.is_main else None
    stop = StopRequest()
    together = False  # the ranks leave together (finished or stopped), so they can meet at a barrier
    try:
        with stop:
            for progress in trainer.run(total):
                if bar is not None:
                    bar.set_postfix({k: f"{v:.3g}" for k, v in progress.values.items()}, refresh=False)
                    bar.update(1)
                elif distributed.is_main and progress.step % config.log_every == 0:
                    say(str(progress), flush=True)
                # Between steps, where the state is whole; after the last one the run ends and saves anyway.
                if trainer.step < total and trainer.on_any_rank(stop.requested):
                    together = True
                    if distributed.is_main:
                        saved = trainer.save()
                        say(f"\nStopped at step {trainer.step}: " + (
                            f"saved {saved}; continue with --resume" if saved is not None else
                            f"nothing saved, its last {trainer.skipped_in_a_row} updates were skipped (non-finite "
                            f"losses); --resume continues from the last state saved in {args.out}, if any"))
                    return 130
        together = True
    except KeyboardInterrupt:  # a second Ctrl-C or SIGTERM: at once, mid-step (or once the stop's save is done)
        if distributed.is_main:
            if trainer.saved_step == trainer.step:
                say(f"\nInterrupted after step {trainer.step}, whose state is saved in {args.out}: continue with "
                    f"--resume")
            else:
                say(f"\nInterrupted during step {trainer.step + 1}: nothing saved; --resume continues from the "
                    f"last state saved in {args.out}, if any")
        return 130
    except TrainingDiverged as error:  # nothing saved: the last saved state is the good one
        print(f"\n{error}", file=sys.stderr)
        return 1
    finally:
        if bar is not None:
            bar.close()
        if distributed.is_main:
            write_log(args.out / "log.csv", trainer.history)
        if distributed.world > 1:
            # Leaving with a live gloo group can abort a rank at interpreter exit. After an error
            # on one rank the others may wait in a collective: a barrier would hang until the
            # timeout, while closing the group makes their collective fail at once.
            import torch.distributed as dist

            if together:
                dist.barrier()
            dist.destroy_process_group()
    if trainer.skipped_in_a_row:
        say(f"Done, but the last {trainer.skipped_in_a_row} updates were skipped (non-finite losses): "
            f"{args.out} holds the state saved before them")
    else:
        say(f"Done: {args.out / 'model.safetensors'}")
    return 0


def parse_device(text: str) -> torch.device:
    """--device: cpu, cuda, cuda:N (a device this machine has) or auto (cuda where available)."""
    if text == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    kind, colon, index = text.partition(":")
    if text != "cpu" and (kind != "cuda" or colon and not index.isdigit()):
        raise ValueError(f"--device {text} is not a device: use --device cpu, cuda, cuda:N or auto")
    if kind == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"--device {text}: CUDA is not available to this PyTorch (no GPU, or a CPU-only build); "
                         f"use --device cpu or auto")
    if index and int(index) >= torch.cuda.device_count():
        raise ValueError(f"--device {text}: this machine has {torch.cuda.device_count()} CUDA device(s), "
                         f"cuda:0 to cuda:{torch.cuda.device_count() - 1}; use one of them or --device auto")
    return torch.device(text)


def process_device(device: torch.device) -> torch.device:
    """This process's device, made current (NCCL and bare "cuda" tensors use the current one).
    Under torchrun each of the LOCAL_WORLD_SIZE processes on a machine takes GPU LOCAL_RANK."""
    if device.type != "cuda":
        return device
    local_world, count = int(os.environ.get("LOCAL_WORLD_SIZE", "1")), torch.cuda.device_count()
    if local_world > 1:
        if local_world > count:
            raise ValueError(f"torchrun starts {local_world} processes on this machine, which has {count} CUDA "
                             f"device(s): pass --nproc_per_node {count} or less (one process per GPU), or --device cpu")
        if device.index is not None:
            raise ValueError(f"--device {device}: under torchrun each process takes the GPU of its LOCAL_RANK; pass "
                             f"--device cuda or auto (CUDA_VISIBLE_DEVICES picks the GPUs)")
        device = torch.device("cuda", int(os.environ["LOCAL_RANK"]))
    elif device.index is None:
        device = torch.device("cuda", torch.cuda.current_device())
    torch.cuda.set_device(device)
    return device


def load_state(path: Path, device: torch.device) -> dict:
    """The training state to resume, onto this run's device wherever it was saved."""
    try:
        state = torch.load(path, map_location=device, weights_only=True)  # tensors and plain values only: no code runs
    except Exception as error:  # torch and pickle raise many types for a truncated or foreign file
        if isinstance(error, pickle.UnpicklingError) and "Weights only load failed" in str(error):
            raise ValueError(f"--resume: {path} is not a readable training state: it holds Python objects besides "
                             f"tensors and plain values, which `python -m core train` never saves and which could "
                             f"run code when loaded; start again without --resume into another --out") from error
        raise ValueError(f"--resume: {path} is not a readable training state ({str(error).split('. ')[0]}); it may "
                         f"be truncated: restore it, or start again without --resume into another --out") from error
    if not isinstance(state, dict) or not {"step", "scans"} <= state.keys():
        raise ValueError(f"--resume: {path} is not a training state saved by `python -m core train`; restore it, "
                         f"or start again without --resume into another --out")
    return state


class StopRequest:
    """Ctrl-C or SIGTERM (a cluster's time limit, `kill`) asks training to stop after the step
    under way, which is then saved whole; a second one stops at once (KeyboardInterrupt)."""

    def __init__(self) -> None:
        self.requested = False
        self._previous: dict = {}

    def __enter__(self) -> "StopRequest":
        self._previous = {s: signal.signal(s, self._handle) for s in (signal.SIGINT, signal.SIGTERM)}
        return self

    def __exit__(self, *exc) -> None:
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)

    def _handle(self, signum, frame) -> None:
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True
        print(f"\n{signal.Signals(signum).name}: stopping after this step (again: stop at once, unsaved)",
              file=sys.stderr, flush=True)


def _progress_bar(total: int, start: int):
    """tqdm in a terminal; None (plain log lines) otherwise."""
    if not sys.stderr.isatty():
        return None
    from tqdm import tqdm

    return tqdm(total=total, initial=start, unit="step", dynamic_ncols=True)


def write_log(path: Path, history: list[dict]) -> None:
    if not history:
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    first = ["step", "epoch", "seconds", "loss"]
    columns = first + sorted({key for record in history for key in record} - set(first))
    with replaced_when_written(path) as partial, partial.open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=columns)
        writer.writeheader()
        writer.writerows(history)
