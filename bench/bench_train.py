"""Training iterations per second at the default batch (official preset: 4 scans x 20,480 points),
3D-only and with the 2D adversarial stage, printed as JSON.

    python bench/bench_train.py [--data DIR] [--steps 10] [--device cpu|cuda]

Without --data it generates 4 small scans (2 subjects x 2 poses) into a temporary folder first.
With fewer than trainer.MIN_SUBJECTS_2D subjects the 2D stage cannot run: only 3d_only is
measured, the adversarial rows say why not.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from bench.machine import machine  # noqa: E402
from core.cli_types import at_least  # noqa: E402


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path)
    parser.add_argument("--steps", type=at_least(1), default=10)
    parser.add_argument("--device", default="cpu")
    args = parser.parse_args()
    from core.train.cli import parse_device

    try:  # before the scans are generated and loaded (minutes)
        parse_device(args.device)
    except ValueError as error:
        parser.error(str(error))
    # The scan generator prints its summary line on stdout: keep it off the JSON.
    with contextlib.redirect_stdout(sys.stderr):
        results = measure(args)
    print(json.dumps(results, indent=1))
    return 0


def measure(args) -> dict:
    from core.__main__ import main as core_main
    from core.body import load_body
    from core.progress import run_steps
    from core.train.config import load_config
    from core.train.data import load_training_scans
    from core.train.trainer import MIN_SUBJECTS_2D, Trainer

    body = load_body("anny")
    with tempfile.TemporaryDirectory() as scratch:
        data = args.data
        if data is None:
            data = Path(scratch) / "data"
            core_main(["synth", "--out", str(data), "--subjects", "2", "--poses", "2", "--seed", "5",
                       "--faces", "20000", "--texture", "1024", "--spacing", "0.008"])
        scans = run_steps(load_training_scans(data, body, budget_mb=4, render_views=True))
        subjects = len({scan.subject for scan in scans})
        results = {"device": args.device, "machine": machine(), "scans": len(scans), "subjects": subjects, "steps": args.steps}
        for name, options in (("3d_only", {"adversarial_from_epoch": None}),
                              ("with_adversarial_default", {"adversarial_from_epoch": 0}),
                              ("adversarial_every_step", {"adversarial_from_epoch": 0, "adversarial_every": 1})):
            if options["adversarial_from_epoch"] is not None and subjects < MIN_SUBJECTS_2D:
                # the trainer would quietly stay 3D-only: such a row would be 3d_only again under another name
                results[name] = {"status": "not measured",
                                 "why": f"the 2D stage needs scans of {MIN_SUBJECTS_2D} or more subjects, {data} has "
                                        f"{subjects}"}
                continue
            config = load_config(checkpoint_every=10**9, **options)
            trainer = Trainer(scans, body, config, Path(scratch) / name, device=args.device)
            run_steps(trainer.run(1))  # warm-up: face ids, kernels
            start = end = time.perf_counter()
            for _ in trainer.run(1 + args.steps):
                end = time.perf_counter()  # at each step's end, so the final save is not counted
            seconds = end - start
            results[name] = {"iterations_per_second": round(args.steps / seconds, 4),
                             "seconds_per_iteration": round(seconds / args.steps, 3),
                             # scans a step trains: the config's batch, or every scan when fewer
                             "batch": min(config.batch_size, len(scans)), "points_per_scan": config.points_per_scan}
    return results


if __name__ == "__main__":
    raise SystemExit(main())
