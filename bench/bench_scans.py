"""Seconds and peak memory to generate one synthetic scan and to build the ground-truth cache of
one 40k-face scan. Each part runs in its own process so peak RSS is its own.

    EDITABLE_HUMANS_CACHE=/tmp/ac .venv/bin/python bench/bench_scans.py [--budget-mib 16]

Prints JSON.
"""
from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from core.cli_types import at_least  # noqa: E402  (after the path; no torch)
from core.defaults import GROUND_TRUTH_MB  # noqa: E402


def _peak_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def bench_synth(out: Path) -> dict:
    from core.body import load_body
    from core.synth import write_dataset

    load_body("anny")  # model build/load is not part of a scan's cost
    start, cpu = time.perf_counter(), time.process_time()
    write_dataset(out, subjects=1, poses=1, seed=0)
    seconds, cpu_seconds = time.perf_counter() - start, time.process_time() - cpu
    second_start = time.perf_counter()
    write_dataset(out / "again", subjects=1, poses=1, seed=1)
    return {"seconds_first_scan": round(seconds, 2), "cpu_seconds_first_scan": round(cpu_seconds, 2),
            "seconds_second_scan": round(time.perf_counter() - second_start, 2),
            "peak_rss_mib": round(_peak_mib(), 1), "settings": "40k faces, 2048 px texture, 6 mm grid"}


def bench_groundtruth(out: Path, budget_mib: int) -> dict:
    from core.body import load_body
    from core.groundtruth import cached_ground_truth
    from core.scan.layouts import open_dataset

    body = load_body("anny")
    scan, registered = next(open_dataset(out).records()).load()
    vertices = registered.posed_vertices(body)
    with tempfile.TemporaryDirectory() as scratch:
        cache = Path(scratch)
        start, cpu = time.perf_counter(), time.process_time()
        truth = cached_ground_truth(scan, vertices, body.faces, budget_bytes=budget_mib * 2**20, cache_dir=cache)
        build, build_cpu = time.perf_counter() - start, time.process_time() - cpu
        start = time.perf_counter()
        again = cached_ground_truth(scan, vertices, body.faces, budget_bytes=budget_mib * 2**20, cache_dir=cache)
        read = time.perf_counter() - start
        assert again.from_cache
        size = sum(f.stat().st_size for f in next(cache.iterdir()).iterdir())
    return {"scan_faces": int(len(scan.faces)), "points": len(truth), "budget_mib": budget_mib,
            "cache_mib": round(size / 2**20, 2), "seconds_build": round(build, 2), "cpu_seconds_build": round(build_cpu, 2),
            "seconds_cached_read": round(read, 3), "peak_rss_mib": round(_peak_mib(), 1)}


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--part", choices=["synth", "groundtruth"])
    parser.add_argument("--out")
    parser.add_argument("--budget-mib", type=at_least(1), default=GROUND_TRUTH_MB,
                        help=f"ground-truth budget (default {GROUND_TRUTH_MB}, the engine's)")
    args = parser.parse_args()
    if args.part == "synth":
        print(json.dumps(bench_synth(Path(args.out))))
        return
    if args.part == "groundtruth":
        print(json.dumps(bench_groundtruth(Path(args.out), args.budget_mib)))
        return
    results = {}
    with tempfile.TemporaryDirectory() as out:  # the generated scan, removed after the run
        for part in ("synth", "groundtruth"):
            done = subprocess.run([sys.executable, __file__, "--part", part, "--out", out,
                                   "--budget-mib", str(args.budget_mib)], capture_output=True, text=True)
            if done.returncode:
                sys.exit(f"bench_scans --part {part} failed:\n{done.stderr.strip()}")
            results[part] = json.loads(done.stdout.strip().splitlines()[-1])
    results["load_average_1min"] = round(__import__("os").getloadavg()[0], 1)  # shared machine: say how busy
    print(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
