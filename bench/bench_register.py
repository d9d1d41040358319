"""Registration accuracy and time on generated clothed scans with known parameters (issue 8):
A-pose, T-pose and everyday poses, loose garments included. Prints JSON.

    EDITABLE_HUMANS_CACHE=/tmp/ac .venv/bin/python bench/bench_register.py [--cases seed:pose ...]
        [--checkpoint models/default.safetensors] [--fit-steps 60] [--fit-points 4096] [--voxel 0.01]
        [--no-codebook]

Per scan: mean body-vertex error and mean bone-head (joint) error against the generator's truth,
mean |phenotype| error, seconds (wall and CPU) of `core.register.register`, its diagnostics and
warnings. Targets: vertex <= 2 cm, joint <= 3 cm, <= 60 s per scan.

Codebook criterion (target: ratio <= 1.25): with the checkpoint's decoders, a geometry codebook
is fitted (core.workflow.fit_scan_steps, the same FitOptions for both, from the dictionary mean;
--fit-steps steps of --fit-points samples out of 50k kept)
once on the true posed body and once on the registered one, each avatar is extracted on the body
it was fitted on (voxel --voxel) and its Chamfer to the scan (core.workflow.evaluate, mean of the
two directions) is compared: ratio = estimated / true. The scans are untextured, so the texture
codebook is not fitted. Without a checkpoint the criterion is reported as not measured.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import re
import sys
import time
import warnings
from pathlib import Path
from typing import NamedTuple

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from core.cli_types import above_zero, at_least  # noqa: E402

# Subjects of the generator (seeds) with their outfits: loose tops, skirts, jackets, long hair.
DEFAULT_CASES = ("1:a_pose", "2:tpose", "3:walk", "4:knees_bent", "5:wave", "6:arms_raised", "7:elbows_bent")
TARGETS = {"vertex_error_m": 0.02, "joint_error_m": 0.03, "seconds": 60.0, "chamfer_ratio": 1.25}
DEFAULT_CHECKPOINT = ROOT / "models" / "default.safetensors"


class FitSettings(NamedTuple):
    steps: int
    points: int  # per step
    voxel: float  # extraction, metres


def codebook_chamfer(checkpoint, body, vertices, faces, body_vertices, fit: FitSettings) -> dict:
    """Chamfer (mm, mean of both directions) to the scan of an avatar fitted on `body_vertices`."""
    import torch

    from core.model import NeuralAvatar
    from core.progress import run_steps
    from core.scan.io import Scan
    from core.workflow import FitOptions, extract_steps, fit_scan_steps
    from core.workflow.evaluate import surface_metrics

    scan = Scan(np.asarray(vertices, np.float64), np.asarray(faces, np.int64))
    started = time.perf_counter()
    geometry, texture = run_steps(fit_scan_steps(checkpoint, body, scan, body_vertices,
                                                 options=FitOptions(steps=fit.steps, points_per_step=fit.points,
                                                                    max_points=50_000, texture=False)))
    sdf, rgb = checkpoint.decoders()
    avatar = NeuralAvatar(torch.as_tensor(body_vertices, dtype=torch.float32), body.query_faces(), geometry, texture, sdf, rgb)
    mesh = run_steps(extract_steps(avatar, voxel_size=fit.voxel, atlas=False))
    metrics = surface_metrics(mesh.vertices, mesh.faces, vertices, faces, points=50_000)
    chamfer = (metrics["chamfer_pred_to_gt_mm"] + metrics["chamfer_gt_to_pred_mm"]) / 2
    return {"chamfer_mm": round(chamfer, 3), "fscore_1cm": round(metrics["fscore"], 4),
            "seconds": round(time.perf_counter() - started, 1)}


def bench_case(body, seed: int, pose: str, checkpoint=None, fit: FitSettings | None = None) -> dict:
    from bench.synthetic_scans import clothed_scan
    from core.register import RegistrationError, register

    vertices, faces, truth = clothed_scan(body, seed, pose)
    start, cpu = time.perf_counter(), time.process_time()
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # kept in the result's warnings
            result = register(vertices, faces, body)
    except RegistrationError as error:  # a refused person scan is a failed case, not a crash
        return {"seed": seed, "pose": pose, "garments": truth["garments"], "refused": str(error),
                "vertex_error_m": None, "joint_error_m": None,
                "seconds": round(time.perf_counter() - start, 2), "meets_targets": False}
    seconds, cpu_seconds = time.perf_counter() - start, time.process_time() - cpu
    vertex_error = float(np.linalg.norm(result.vertices - truth["vertices"], axis=1).mean())
    joint_error = float(np.linalg.norm(result.joints - truth["joints"], axis=1).mean())
    shape_error = float(np.mean([abs(result.shape[k] - truth["shape"][k]) for k in truth["shape"]]))
    codebook = {}
    if checkpoint is not None:
        for name, body_vertices in (("true", truth["vertices"]), ("estimated", result.vertices)):
            codebook[name] = codebook_chamfer(checkpoint, body, vertices, faces, body_vertices, fit)
        codebook["ratio"] = round(codebook["estimated"]["chamfer_mm"] / codebook["true"]["chamfer_mm"], 3)
    return {
        "seed": seed, "pose": pose, "garments": truth["garments"], "scan_faces": int(len(faces)),
        "vertex_error_m": round(vertex_error, 5), "joint_error_m": round(joint_error, 5),
        "shape_abs_error": round(shape_error, 4), "seconds": round(seconds, 2), "cpu_seconds": round(cpu_seconds, 2),
        "diagnostics": {k: round(v, 5) for k, v in result.diagnostics.items()}, "warnings": result.warnings,
        **({"codebook": codebook} if codebook else {}),
        "meets_targets": vertex_error <= TARGETS["vertex_error_m"] and joint_error <= TARGETS["joint_error_m"]
        and seconds <= TARGETS["seconds"] and codebook.get("ratio", 0.0) <= TARGETS["chamfer_ratio"],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", nargs="*", default=list(DEFAULT_CASES), help="seed:pose (pose: tpose or a core.synth.poses name)")
    parser.add_argument("--checkpoint", type=Path, default=None,
                        help=f"model for the codebook criterion (default {DEFAULT_CHECKPOINT.relative_to(ROOT)} when present)")
    parser.add_argument("--fit-steps", type=at_least(1), default=60, help="codebook fitting steps (criterion)")
    parser.add_argument("--fit-points", type=at_least(1), default=4096, help="samples per fitting step (criterion)")
    parser.add_argument("--voxel", type=above_zero, default=0.01, help="extraction voxel size in metres (criterion)")
    parser.add_argument("--no-codebook", action="store_true", help="skip the codebook criterion")
    args = parser.parse_args()
    bad = [case for case in args.cases if not re.fullmatch(r"\d+:\w+", case)]
    if bad or not args.cases:
        parser.error(f"--cases takes SEED:POSE items such as 1:a_pose, got {bad or 'none'}")
    from bench.synthetic_scans import POSE_NAMES

    # here, not in the case that meets it: the cases before it would run (minutes) and be lost
    unknown = [case for case in args.cases if case.split(":")[1] not in POSE_NAMES]
    if unknown:
        parser.error(f"--cases: unknown pose in {', '.join(unknown)}; poses: {', '.join(POSE_NAMES)}")
    print(json.dumps(run(args), indent=1, allow_nan=False))


def run(args) -> dict:
    from core.body import load_body

    body = load_body("anny")
    checkpoint_path = args.checkpoint or (DEFAULT_CHECKPOINT if DEFAULT_CHECKPOINT.is_file() else None)
    checkpoint = None
    if args.no_codebook:
        codebook_status = {"status": "not measured", "why": "--no-codebook"}
    elif checkpoint_path is None:
        codebook_status = {"status": "not measured",
                           "why": f"no {DEFAULT_CHECKPOINT.relative_to(ROOT)} yet: pass --checkpoint RUN/model.safetensors"}
    else:
        from core.checkpoint import load_checkpoint

        checkpoint = load_checkpoint(checkpoint_path, body)  # a missing or foreign file stops here, loudly
        codebook_status = {"status": "measured", "checkpoint": str(checkpoint_path), "fit_steps": args.fit_steps,
                           "fit_points": args.fit_points, "voxel_m": args.voxel, "fitted": "geometry codebook (untextured scans)"}
    cases = []
    for case in args.cases:
        seed, pose = case.split(":")
        cases.append(bench_case(body, int(seed), pose, checkpoint, FitSettings(args.fit_steps, args.fit_points, args.voxel)))
        print(json.dumps(cases[-1]), file=sys.stderr, flush=True)
    registered = [c for c in cases if "refused" not in c]  # a refused case has no errors to average (null)
    summary = {k: round(float(np.mean([c[k] for c in registered])), 5) if registered else None
               for k in ("vertex_error_m", "joint_error_m")}
    summary["seconds"] = round(float(np.mean([c["seconds"] for c in cases])), 5)
    summary["max_seconds"] = max(c["seconds"] for c in cases)
    if checkpoint is not None:
        ratios = [c["codebook"]["ratio"] for c in cases if "codebook" in c]
        summary["max_chamfer_ratio"] = max(ratios) if ratios else None
    summary["all_meet_targets"] = all(c["meets_targets"] for c in cases)
    return {
        "bench": "register", "machine": f"{platform.machine()}, {os.cpu_count()} CPUs (shared)",
        "load_1min": os.getloadavg()[0], "targets": TARGETS, "cases": cases, "summary": summary,
        "codebook_chamfer_ratio": codebook_status,
    }


if __name__ == "__main__":
    main()
