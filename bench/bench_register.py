"""Registration accuracy and time on generated clothed scans with known parameters (issue 8):
A-pose, T-pose and everyday poses, loose garments included. Prints JSON.

    EDITABLE_HUMANS_CACHE=/tmp/ac .venv/bin/python bench/bench_register.py [--cases seed:pose ...]

Per scan: mean body-vertex error and mean bone-head (joint) error against the generator's truth,
mean |phenotype| error, seconds (wall and CPU) of `core.register.register`, its diagnostics and
warnings. Targets: vertex <= 2 cm, joint <= 3 cm, <= 60 s per scan. The codebook criterion (a
codebook fitted on the estimated registration within 1.25x of the Chamfer with the true one)
needs the neural fitting API, which does not exist yet: it is reported as not measured.
"""
from __future__ import annotations

import argparse
import json
import platform
import sys
import time
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

# Subjects of the generator (seeds) with their outfits: loose tops, skirts, jackets, long hair.
DEFAULT_CASES = ("1:a_pose", "2:tpose", "3:walk", "4:knees_bent", "5:wave", "6:arms_raised", "7:elbows_bent")
TARGETS = {"vertex_error_m": 0.02, "joint_error_m": 0.03, "seconds": 60.0}


def bench_case(body, seed: int, pose: str) -> dict:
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
                "vertex_error_m": float("nan"), "joint_error_m": float("nan"),
                "seconds": round(time.perf_counter() - start, 2), "meets_targets": False}
    seconds, cpu_seconds = time.perf_counter() - start, time.process_time() - cpu
    vertex_error = float(np.linalg.norm(result.vertices - truth["vertices"], axis=1).mean())
    joint_error = float(np.linalg.norm(result.joints - truth["joints"], axis=1).mean())
    shape_error = float(np.mean([abs(result.shape[k] - truth["shape"][k]) for k in truth["shape"]]))
    return {
        "seed": seed, "pose": pose, "garments": truth["garments"], "scan_faces": int(len(faces)),
        "vertex_error_m": round(vertex_error, 5), "joint_error_m": round(joint_error, 5),
        "shape_abs_error": round(shape_error, 4), "seconds": round(seconds, 2), "cpu_seconds": round(cpu_seconds, 2),
        "diagnostics": {k: round(v, 5) for k, v in result.diagnostics.items()}, "warnings": result.warnings,
        "meets_targets": vertex_error <= TARGETS["vertex_error_m"] and joint_error <= TARGETS["joint_error_m"]
        and seconds <= TARGETS["seconds"],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", nargs="*", default=list(DEFAULT_CASES), help="seed:pose (pose: tpose or a core.synth.poses name)")
    args = parser.parse_args()
    import warp

    warp.config.quiet = True  # its start-up banner would go to stdout, before the JSON
    from core.body import load_body

    body = load_body("anny")
    cases = []
    for case in args.cases:
        seed, pose = case.split(":")
        cases.append(bench_case(body, int(seed), pose))
        print(json.dumps(cases[-1]), file=sys.stderr, flush=True)
    summary = {k: round(float(np.mean([c[k] for c in cases])), 5) for k in ("vertex_error_m", "joint_error_m", "seconds")}
    summary["max_seconds"] = max(c["seconds"] for c in cases)
    summary["all_meet_targets"] = all(c["meets_targets"] for c in cases)
    print(json.dumps({
        "bench": "register", "machine": f"{platform.machine()}, {__import__('os').cpu_count()} CPUs (shared)",
        "targets": TARGETS, "cases": cases, "summary": summary,
        "codebook_chamfer_ratio": {"status": "not measured",
                                   "why": "needs the neural codebook fitting API (another issue), not yet in core"},
    }, indent=1))


if __name__ == "__main__":
    main()
