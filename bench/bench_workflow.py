"""Workflow speed and accuracy (issue 6 targets), printed as JSON.

    python bench/bench_workflow.py --data HELDOUT [--checkpoint models/default.safetensors] [--scans 5]

Per held-out subject: fit its first scan (geometry + texture, timed), extract at the default
300^3-equivalent grid and score against the scan (Chamfer both ways, NC, F-score) next to the
SMPL+D and bare-body baselines, repose the fit to the subject's second scan and score there.
Once: texture refit from one 1024^2 painted view, and 300^3-equivalent textured extraction
against dense evaluation of the same grid. Each timed stage runs in its own process, so its
peak memory (max RSS) is its own.
"""
from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import resource
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from core.cli_types import at_least  # noqa: E402


def _isolated(function, *args):
    """Run function(*args) in a fresh process: (result, seconds, peak RSS in GB)."""
    context = multiprocessing.get_context("spawn")
    with context.Pool(1) as pool:
        return pool.apply(_measured, (function, *args))


def _measured(function, *args):
    sys.stdout = sys.stderr  # library banners (warp) must not mix with the JSON on stdout
    started = time.perf_counter()
    result = function(*args)
    seconds = time.perf_counter() - started
    return result, seconds, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20


def _setup(checkpoint_path, record_index, data):
    from core.body import load_body
    from core.checkpoint import load_checkpoint
    from core.scan.layouts import open_dataset

    body = load_body("anny")
    records = list(open_dataset(data).records())
    scan, registered = records[record_index].load()
    return body, load_checkpoint(checkpoint_path, body), scan, registered.posed_vertices(body)


def _avatar(checkpoint, body, vertices, geometry, texture):
    import torch

    from core.model import NeuralAvatar

    sdf, rgb = checkpoint.decoders()
    return NeuralAvatar(torch.as_tensor(vertices, dtype=torch.float32), body.query_faces(), geometry, texture, sdf, rgb)


def fit_stage(checkpoint_path, data, index, fit_steps):
    """Fit (timed inside, ground truth from the cache) and write the codebooks for later stages."""
    import torch

    from core.groundtruth import cached_ground_truth
    from core.progress import run_steps
    from core.workflow import FitOptions, FitSamples, fit_steps as fit

    body, checkpoint, scan, vertices = _setup(checkpoint_path, index, data)
    truth = cached_ground_truth(scan, vertices, body.faces)  # the engine's default budget, as fits use
    started = time.perf_counter()
    geometry, texture = run_steps(fit(checkpoint, vertices, body.query_faces(), FitSamples.from_ground_truth(truth),
                                      options=FitOptions(steps=fit_steps)))
    seconds = time.perf_counter() - started
    out = Path(os.environ.get("TMPDIR", "/tmp")) / f"bench_fit_{index}.pt"
    torch.save({"geometry": geometry, "texture": texture}, out)
    return {"fit_seconds": seconds, "codebooks": str(out)}


def score_stage(checkpoint_path, data, index, codebooks, target_index, smpl_d):
    import torch

    from core.progress import run_steps
    from core.workflow import extract_steps, repose
    from core.workflow.evaluate import smpl_d_fit, surface_metrics

    body, checkpoint, scan, vertices = _setup(checkpoint_path, index, data)
    books = torch.load(codebooks)
    avatar = _avatar(checkpoint, body, vertices, books["geometry"], books["texture"])
    mesh = run_steps(extract_steps(avatar, atlas=False))
    out = {"ours": surface_metrics(mesh.vertices, mesh.faces, scan.vertices, scan.faces)}
    out["bare body"] = surface_metrics(vertices, body.query_faces(), scan.vertices, scan.faces)
    if smpl_d:
        d_v, d_f, _ = smpl_d_fit(vertices, body.query_faces(), scan)
        out["SMPL+D"] = surface_metrics(d_v, d_f, scan.vertices, scan.faces)
    if target_index is not None:
        _, _, target_scan, target_vertices = _setup(checkpoint_path, target_index, data)
        moved = run_steps(extract_steps(repose(avatar, torch.as_tensor(target_vertices, dtype=torch.float32)), atlas=False))
        out["reposed"] = surface_metrics(moved.vertices, moved.faces, target_scan.vertices, target_scan.faces)
    return out


def refit_stage(checkpoint_path, data, codebooks):
    import numpy as np

    from core.progress import run_steps
    from core.train.render import ring_cameras
    from core.workflow import refit_texture_steps, render_paint_views
    import torch

    body, checkpoint, _, vertices = _setup(checkpoint_path, 0, data)
    books = torch.load(codebooks)
    avatar = _avatar(checkpoint, body, vertices, books["geometry"], books["texture"])
    started = time.perf_counter()
    camera = ring_cameras(avatar.body_vertices.mean(0), resolution=1024)[:1]
    views = render_paint_views(avatar, camera)
    render_seconds = time.perf_counter() - started
    edited = views.images.copy()
    rows, cols = np.nonzero(views.mask[0])
    r, c = int(np.median(rows)), int(np.median(cols))
    edited[0, r - 60:r + 60, c - 60:c + 60] = [0.9, 0.1, 0.1]  # a painted square on the chest
    started = time.perf_counter()
    run_steps(refit_texture_steps(avatar, views, edited))
    return {"render_1024_seconds": render_seconds, "refit_seconds": time.perf_counter() - started,
            "pixels_on_body": int(views.mask.sum())}


def extract_stage(checkpoint_path, data, codebooks, dense):
    from core.progress import run_steps
    from core.workflow import extract_steps
    import torch

    body, checkpoint, _, vertices = _setup(checkpoint_path, 0, data)
    books = torch.load(codebooks)
    avatar = _avatar(checkpoint, body, vertices, books["geometry"], books["texture"])
    progress = []
    started = time.perf_counter()
    mesh = run_steps(extract_steps(avatar, dense=dense, atlas=not dense), progress.append)
    return {"seconds": time.perf_counter() - started, "faces": int(len(mesh.faces)), **progress[-1].values}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, required=True, help="held-out dataset (CustomHumans layout)")
    parser.add_argument("--checkpoint", type=Path, default=ROOT / "models" / "default.safetensors")
    parser.add_argument("--scans", type=at_least(1), default=5, help="subjects to fit")
    parser.add_argument("--fit-steps", type=at_least(1), default=300)
    parser.add_argument("--no-smpl-d", action="store_true")
    parser.add_argument("--no-dense", action="store_true", help="skip the (slow) dense reference extraction")
    args = parser.parse_args()
    if not args.data.is_dir():
        parser.error(f"--data {args.data} is not a folder (make one: python -m core synth --out FOLDER)")
    if not args.checkpoint.is_file():
        print(json.dumps({"error": f"no model at {args.checkpoint}: the shipped model is not trained yet; "
                                   f"pass --checkpoint RUN/model.safetensors"}))
        return 1
    from core.scan.layouts import open_dataset

    records = list(open_dataset(args.data).records())
    frames: dict[str, list[int]] = {}
    for i, record in enumerate(records):
        frames.setdefault(record.subject, []).append(i)
    report = {"checkpoint": str(args.checkpoint), "machine": {"cpus": os.cpu_count(), "load_1min": os.getloadavg()[0]},
              "scans": []}
    codebooks = None  # the first fit's, reused for the refit and extraction timings
    for subject in sorted(frames)[:args.scans]:
        first, *rest = frames[subject]
        fit, fit_wall, fit_peak = _isolated(fit_stage, args.checkpoint, args.data, first, args.fit_steps)
        scores, _, _ = _isolated(score_stage, args.checkpoint, args.data, first, fit["codebooks"],
                                 rest[0] if rest else None, not args.no_smpl_d)
        report["scans"].append({"scan": records[first].scan_path.parent.name + "/" + records[first].frame,
                                "fit_seconds": fit["fit_seconds"], "fit_peak_gb": fit_peak, **scores})
        print(json.dumps(report["scans"][-1]), file=sys.stderr, flush=True)
        codebooks = codebooks or fit["codebooks"]
    refit, _, refit_peak = _isolated(refit_stage, args.checkpoint, args.data, codebooks)
    report["refit"] = {**refit, "peak_gb": refit_peak}
    band, _, band_peak = _isolated(extract_stage, args.checkpoint, args.data, codebooks, False)
    report["extract"] = {**band, "peak_gb": band_peak}
    if not args.no_dense:
        dense, _, dense_peak = _isolated(extract_stage, args.checkpoint, args.data, codebooks, True)
        report["extract_dense"] = {**dense, "peak_gb": dense_peak}
        report["extract_speedup_sdf"] = dense["sdf"] / band["sdf"]
    report["report_load_1min_end"] = os.getloadavg()[0]
    means = {}
    for method in ("ours", "SMPL+D", "bare body", "reposed"):
        rows = [s[method] for s in report["scans"] if method in s]
        if rows:
            means[method] = {k: sum(r[k] for r in rows) / len(rows) for k in rows[0]}
    report["mean"] = means
    print(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
