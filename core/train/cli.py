"""`python -m core train --data DIR --out RUN [--config FILE] [--preset P] [--resume]`.

Single process: `python -m core train ...`. Distributed: `torchrun --nproc_per_node K -m core train
...` (gloo on CPU, nccl on GPU); rank 0 writes logs and checkpoints.
"""
from __future__ import annotations

import argparse
import csv
import signal
import sys
from pathlib import Path

import torch

from ..defaults import GROUND_TRUTH_MB
from .config import DEFAULT_PRESET, PRESETS, load_config


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", type=Path, required=True, help="dataset folder (CustomHumans or THuman2.0 layout)")
    parser.add_argument("--out", type=Path, required=True, help="run folder: train_state.pt, model.safetensors, log.csv")
    parser.add_argument("--config", type=Path, help="JSON file of training options (see core/train/config.py)")
    parser.add_argument("--preset", choices=sorted(PRESETS), default=DEFAULT_PRESET,
                        help=f"hyper-parameter preset (default {DEFAULT_PRESET})")
    parser.add_argument("--epochs", type=int, help="override the number of epochs")
    parser.add_argument("--steps", type=int, help="stop after this many steps in all (default: epochs)")
    parser.add_argument("--adversarial-from-epoch", type=int, help="start of the 2D stage (-1: off)")
    parser.add_argument("--points-per-scan", type=int, help="override sampled points per scan and step")
    parser.add_argument("--batch-size", type=int, help="override scans per step (global)")
    parser.add_argument("--seed", type=int, help="override the seed")
    parser.add_argument("--lr-decay-from-step", type=int,
                        help="from this step on, halve every learning rate each --lr-half-life-steps (default: constant)")
    parser.add_argument("--lr-half-life-steps", type=int, help="steps per halving of the learning rates (default 500)")
    parser.add_argument("--resume", action="store_true", help="continue from RUN/train_state.pt")
    parser.add_argument("--device", default="auto", help="cpu, cuda, cuda:N or auto (default)")
    parser.add_argument("--cache", type=Path, help="ground-truth cache folder (default: the engine cache)")
    parser.add_argument("--budget-mb", type=float, help=f"ground-truth cache size per scan in MiB (default {GROUND_TRUTH_MB})")


def run(args: argparse.Namespace) -> int:
    from ..body import load_body
    from ..progress import run_steps
    from .data import load_training_scans
    from .trainer import Trainer, TrainingDiverged, init_distributed, resume_path

    device = torch.device("cuda" if args.device == "auto" and torch.cuda.is_available() else
                          "cpu" if args.device == "auto" else args.device)
    distributed = init_distributed(device)
    if device.type == "cuda" and distributed.world > 1:
        device = torch.device("cuda", distributed.rank % torch.cuda.device_count())
    overrides = {name: getattr(args, name) for name in ("epochs", "seed", "points_per_scan", "batch_size",
                                                     "lr_decay_from_step", "lr_half_life_steps")
                 if getattr(args, name) is not None}
    if args.adversarial_from_epoch is not None:
        overrides["adversarial_from_epoch"] = None if args.adversarial_from_epoch < 0 else args.adversarial_from_epoch
    config = load_config(args.config, args.preset, **overrides)
    say = print if distributed.is_main else (lambda *a, **k: None)
    body = load_body("anny")
    say(f"Loading scans from {args.data} ...", flush=True)
    budget = {"budget_mb": args.budget_mb} if args.budget_mb else {}
    scans = run_steps(load_training_scans(args.data, body, cache_dir=args.cache, **budget,
                                          render_views=config.adversarial_from_epoch is not None,
                                          resolution=config.render_resolution),
                      lambda p: say(f"  {p}", flush=True))
    trainer = Trainer(scans, body, config, args.out, device=device, distributed=distributed)
    if args.resume:  # onto this run's device, wherever the state was saved
        trainer.load_state_dict(torch.load(resume_path(args.out), map_location=trainer.device, weights_only=False))
        say(f"Resumed at step {trainer.step}")
    total = args.steps if args.steps is not None else config.epochs * trainer.steps_per_epoch
    say(f"Training {len(scans)} scans of {len(trainer.geometry)} subjects, {total} steps "
        f"({trainer.steps_per_epoch}/epoch), preset '{config.preset}', on {device} x {distributed.world}")
    bar = _progress_bar(total, trainer.step) if distributed.is_main else None
    stop = StopRequest()
    try:
        with stop:
            for progress in trainer.run(total):
                if bar is not None:
                    bar.set_postfix({k: f"{v:.3g}" for k, v in progress.values.items()}, refresh=False)
                    bar.update(1)
                elif distributed.is_main and progress.step % config.log_every == 0:
                    say(str(progress), flush=True)
                if trainer.on_any_rank(stop.requested):  # between steps, where the state is whole
                    if distributed.is_main:
                        say(f"\nStopped at step {trainer.step}: saved {trainer.save()}; continue with --resume")
                    return 130
    except KeyboardInterrupt:  # a second Ctrl-C or SIGTERM: at once, mid-step, so nothing is saved
        if distributed.is_main:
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
            # Leaving with a live gloo group can abort a rank at interpreter exit.
            import torch.distributed as dist

            dist.barrier()
            dist.destroy_process_group()
    say(f"Done: {args.out / 'model.safetensors'}")
    return 0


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
    with path.open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=columns)
        writer.writeheader()
        writer.writerows(history)
