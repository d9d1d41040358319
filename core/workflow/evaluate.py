"""Fitting accuracy (Chamfer, normal consistency, F-score, colour) and the baselines it is compared with, plus the `evaluate` command.

Metrics, as the official tools/evaluate.py defines them, with one change: distances are from
points sampled by area on one mesh to the other *surface* (closest point on its triangles), not
to a second point sample, so a perfect prediction scores 0 instead of the sampling noise
(~0.5 mm at 1M points). Chamfer: mean prediction->scan and scan->prediction distance, in mm,
reported separately. Normal consistency: mean |n . n'| (face normals at the sample and at its
closest point), averaged over both directions. F-score at tau = 1 cm (fraction, not %).

Baselines on the same scans: the bare registered body, and SMPL+D (Alldieck et al. 2019 style):
the body subdivided once, one free 3D offset per vertex fitted to the scan with a two-way loss
(each vertex to its closest point on the scan, each scan sample to its nearest vertex) and a
Laplacian smoothness term on the offsets (a smooth displacement of the body, whose own curvature
is not penalised), coloured per vertex from the scan.
"""
from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch
import torch.nn.functional as F

from ..trimesh_loader import load_trimesh

SMPL_D_STEPS = 150  # Adam steps of the SMPL+D baseline, for the evaluation and the bench alike
SURFACE_POINTS = 200_000  # samples per mesh and direction of the surface metrics


def sample_surface(vertices: np.ndarray, faces: np.ndarray, count: int, rng: np.random.Generator):
    """`count` points uniform by area: (points (N, 3), face ids (N,), barycentrics (N, 3))."""
    corners = vertices[faces]
    areas = 0.5 * np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]), axis=1)
    if not areas.sum() > 0:
        raise ValueError("mesh has no area: nothing to sample")
    face = rng.choice(len(faces), size=count, p=areas / areas.sum())
    r1, r2 = np.sqrt(rng.random(count)), rng.random(count)
    bary = np.stack([1 - r1, r1 * (1 - r2), r1 * r2], axis=1)
    return np.einsum("nk,nkc->nc", bary, corners[face]), face, bary


def _face_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    corners = vertices[faces]
    normal = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    return normal / np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-20)


def surface_metrics(pred_vertices, pred_faces, gt_vertices, gt_faces, points: int = SURFACE_POINTS, tau: float = 0.01,
                    seed: int = 0) -> dict[str, float]:
    """{"chamfer_pred_to_gt_mm", "chamfer_gt_to_pred_mm", "normal_consistency", "fscore", ...}."""
    from ..scan.distance import MeshQuery

    meshes = [(np.asarray(pred_vertices, np.float64), np.asarray(pred_faces, np.int64)),
              (np.asarray(gt_vertices, np.float64), np.asarray(gt_faces, np.int64))]
    rng = np.random.default_rng(seed)
    distances, dots = [], []
    for (src_v, src_f), (dst_v, dst_f) in (meshes, meshes[::-1]):
        x, face, _ = sample_surface(src_v, src_f, points, rng)
        hit = MeshQuery(dst_v, dst_f).closest(x)
        distances.append(hit.distance)
        dots.append(np.abs((_face_normals(src_v, src_f)[face] * _face_normals(dst_v, dst_f)[hit.face]).sum(1)))
    precision, recall = (float((d <= tau).mean()) for d in distances)
    return {
        "chamfer_pred_to_gt_mm": float(distances[0].mean() * 1000),
        "chamfer_gt_to_pred_mm": float(distances[1].mean() * 1000),
        "normal_consistency": float((dots[0].mean() + dots[1].mean()) / 2),
        "fscore": 2 * precision * recall / max(precision + recall, 1e-12),
        "precision": precision,
        "recall": recall,
    }


def subdivide_body(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One midpoint subdivision (each triangle -> 4), shared edge midpoints."""
    trimesh = load_trimesh()

    return trimesh.remesh.subdivide(np.asarray(vertices, np.float64), np.asarray(faces, np.int64))


def _laplacian(faces: np.ndarray, count: int):
    """Uniform graph Laplacian L = I - D^-1 A as a torch sparse matrix."""
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    edges = np.unique(np.sort(np.concatenate([edges, edges[:, ::-1]]), axis=1), axis=0)
    edges = np.concatenate([edges, edges[:, ::-1]])
    degree = np.bincount(edges[:, 0], minlength=count).astype(np.float64)
    values = -1.0 / degree[edges[:, 0]]
    index = np.concatenate([edges.T, np.stack([np.arange(count)] * 2)], axis=1)
    values = np.concatenate([values, np.ones(count)])
    return torch.sparse_coo_tensor(torch.as_tensor(index), torch.as_tensor(values, dtype=torch.float32), (count, count),
                                   check_invariants=True).coalesce()


def smpl_d_fit_steps(body_vertices, body_faces, scan, steps: int = SMPL_D_STEPS, points: int = 50_000,
                     smooth: float = 10.0, lr: float = 2e-3, seed: int = 0):
    """SMPL+D-style baseline, Progress after each step: returns (vertices, faces, vertex colours
    in [0, 1]) of the once-subdivided body with per-vertex offsets fitted to the scan (module doc)."""
    from scipy.spatial import cKDTree

    from ..progress import Progress

    from ..scan.distance import MeshQuery, interpolate

    from ..scan.io import without_unused_vertices

    # without the vertices no query face uses (Anny's eyes, tongue)
    vertices, faces = without_unused_vertices(*subdivide_body(body_vertices, body_faces))
    rng = np.random.default_rng(seed)
    scan_points = torch.as_tensor(sample_surface(scan.vertices, scan.faces, points, rng)[0], dtype=torch.float32)
    scan_query = MeshQuery(scan.vertices, scan.faces)
    base = torch.as_tensor(vertices, dtype=torch.float32)
    offsets = torch.zeros_like(base, requires_grad=True)
    laplacian = _laplacian(faces, len(vertices))
    optimizer = torch.optim.Adam([offsets], lr=lr)
    for step in range(steps):
        current = (base + offsets).detach().numpy()
        to_scan = interpolate(scan_query.vertices, scan_query.faces, scan_query.closest(current))  # mesh -> scan
        to_scan = torch.as_tensor(to_scan, dtype=torch.float32)
        nearest = torch.as_tensor(cKDTree(current).query(scan_points.numpy(), workers=-1)[1])  # scan -> mesh
        moved = base + offsets
        # embedding, not indexing: its backward is deterministic on several threads (query.blend_rows)
        loss = (moved - to_scan).norm(dim=1).mean() + (F.embedding(nearest, moved) - scan_points).norm(dim=1).mean() \
            + smooth * torch.sparse.mm(laplacian, offsets).norm(dim=1).mean()  # smooth offsets, the body's curvature kept
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        yield Progress(step + 1, steps, "fitting offsets", {"loss": float(loss.detach())})
    fitted = (base + offsets).detach().numpy().astype(np.float64)
    hit = scan_query.closest(fitted)
    colors = scan.colors_at(hit.face, hit.barycentric)
    return fitted, faces, np.asarray(colors, np.float32)


def surface_color_error(vertices, faces, colors, scan, points: int = SURFACE_POINTS, seed: int = 0) -> float:
    """Mean L1 (0..1 per channel) between the scan's colour at points sampled on the scan and
    the prediction's vertex colours interpolated at its closest surface point. Every method is
    measured on the same scan points, so per-vertex colours copied from the scan (SMPL+D) do
    not score 0 by construction: they still miss the texture between their vertices."""
    from ..scan.distance import MeshQuery, interpolate

    faces = np.asarray(faces, np.int64)
    x, face, bary = sample_surface(np.asarray(scan.vertices, np.float64), np.asarray(scan.faces, np.int64), points,
                                   np.random.default_rng(seed))
    truth = np.asarray(scan.colors_at(face, bary), np.float32)
    hit = MeshQuery(np.asarray(vertices, np.float64), faces).closest(x)
    return float(np.abs(interpolate(np.asarray(colors, np.float32), faces, hit) - truth).mean())


@dataclass
class ScanResult:
    name: str
    method: str
    metrics: dict[str, float]


def _stage_reporter(report: Callable[[str], None], name: str, stage: str) -> Callable:
    """A run_steps reporter that passes `name: stage [step/total] ...` to `report` at each new
    message and each tenth of the way: a few lines a stage, not one per step."""
    seen = set()

    def show(progress) -> None:
        key = (progress.message, int(10 * progress.fraction))
        if key not in seen:
            seen.add(key)
            report(f"{name}: {stage} {progress}")
    return show


def timed_fit(checkpoint, body, scan, body_vertices, options, show: Callable = lambda progress: None):
    """fit_scan_steps run to the end, `show` getting its progress: (geometry, texture, seconds of
    the fit itself, from its first progress after the ground-truth sampling, cached or not)."""
    from ..progress import run_steps
    from .fit import fit_scan_steps

    started = None

    def time_the_fit(progress):
        nonlocal started
        if started is None and "sampled" not in progress.values:
            started = time.perf_counter()
        show(progress)

    geometry, texture = run_steps(fit_scan_steps(checkpoint, body, scan, body_vertices, options=options), time_the_fit)
    return geometry, texture, time.perf_counter() - started


def score_fit(avatar, body, scan, body_vertices, extract, points: int = SURFACE_POINTS,
              smpl_d_steps: int | None = SMPL_D_STEPS,
              report: Callable[[str], None] = lambda line: None, name: str = "") -> dict[str, dict[str, float]]:
    """Metrics against `scan` of the avatar fitted to it, extracted with `extract` ("ours", with
    colour L1), of its bare body ("bare body") and of the SMPL+D baseline on that body ("SMPL+D",
    with colour L1 and its fit_seconds; left out with smpl_d_steps None)."""
    from ..progress import run_steps
    from .extract import extract_steps

    mesh = run_steps(extract_steps(avatar, extract), _stage_reporter(report, name, "extraction"))
    ours = surface_metrics(mesh.vertices, mesh.faces, scan.vertices, scan.faces, points)
    ours.update(rgb_l1=surface_color_error(mesh.vertices, mesh.faces, mesh.vertex_colors, scan, points))
    scores = {"ours": ours, "bare body": surface_metrics(body_vertices, body.query_faces(), scan.vertices, scan.faces,
                                                         points)}
    if smpl_d_steps is not None:
        started = time.perf_counter()
        d_v, d_f, d_c = run_steps(smpl_d_fit_steps(body_vertices, body.query_faces(), scan, steps=smpl_d_steps),
                                  _stage_reporter(report, name, "SMPL+D baseline"))
        smpl_d = surface_metrics(d_v, d_f, scan.vertices, scan.faces, points)
        smpl_d.update(rgb_l1=surface_color_error(d_v, d_f, d_c, scan, points), fit_seconds=time.perf_counter() - started)
        scores["SMPL+D"] = smpl_d
    return scores


def score_reposed(avatar, target_scan, target_body_vertices, extract, points: int = SURFACE_POINTS,
                  show: Callable = lambda progress: None) -> dict[str, float]:
    """Metrics of the avatar reposed to another scan's body, extracted with `extract`, against that scan."""
    from ..progress import run_steps
    from .edit import repose
    from .extract import extract_steps

    moved = repose(avatar, torch.as_tensor(target_body_vertices, dtype=torch.float32))
    mesh = run_steps(extract_steps(moved, extract), show)
    return surface_metrics(mesh.vertices, mesh.faces, target_scan.vertices, target_scan.faces, points)


def evaluate_dataset(data_dir, checkpoint_path, count: int | None = None, resolution_voxel: float | None = None,
                     fit_options=None, smpl_d_steps: int | None = SMPL_D_STEPS, points: int = SURFACE_POINTS,
                     repose: bool = True, log=print, report: Callable[[str], None] = lambda line: None
                     ) -> list[ScanResult]:
    """Fit each scan's first frame with the model, compare with the baselines (SMPL+D left out
    with smpl_d_steps None); with `repose`, also repose the fitted avatar to the subject's second
    frame and score it there. `log` gets each subject's metrics, `report` the progress of each
    subject's stages (minutes each)."""
    from ..body import load_body
    from ..checkpoint import load_checkpoint
    from ..scan.layouts import open_dataset, unregistered_scans_error
    from .extract import ExtractOptions, make_grid
    from .fit import FitOptions
    from ..model import NeuralAvatar

    records = list(open_dataset(data_dir).records())
    by_subject: dict[str, list] = {}
    for record in records:
        by_subject.setdefault(record.subject, []).append(record)
    subjects = sorted(by_subject)[:count] if count is not None else sorted(by_subject)
    # The first scan of a subject is fitted, its second the reposing target: both need their body,
    # checked before the model loads and any fit runs.
    unregistered = [r.scan_path for subject in subjects for r in by_subject[subject][:2]
                    if r.body_mesh is None and r.body_params is None]
    if unregistered:
        raise unregistered_scans_error(unregistered)
    body = load_body("anny")
    if resolution_voxel is not None:  # a voxel far too fine (mm for m) is refused before the first fit
        make_grid(body.rest().vertices, voxel_size=resolution_voxel)
    checkpoint = load_checkpoint(checkpoint_path, body)
    extract = ExtractOptions(voxel_size=resolution_voxel, atlas=False)
    sdf_net, rgb_net = checkpoint.decoders()
    results = []
    for subject in subjects:
        frames = by_subject[subject]
        scan, registered = frames[0].load()
        body_vertices = registered.posed_vertices(body)
        name = frames[0].name
        geometry, texture, fit_seconds = timed_fit(checkpoint, body, scan, body_vertices, fit_options or FitOptions(),
                                                   _stage_reporter(report, name, "fit"))
        avatar = NeuralAvatar(torch.as_tensor(body_vertices, dtype=torch.float32), body.query_faces(), geometry, texture,
                              sdf_net, rgb_net)
        scores = score_fit(avatar, body, scan, body_vertices, extract, points, smpl_d_steps, report, name)
        scores["ours"]["fit_seconds"] = fit_seconds
        results += [ScanResult(name, method, metrics) for method, metrics in scores.items()]
        log(f"{name}: " + " | ".join(f"{label} {_short(scores[method])}" for method, label in
                                     (("ours", "ours"), ("bare body", "bare"), ("SMPL+D", "SMPL+D")) if method in scores))
        if repose and len(frames) > 1:
            target_scan, target_registered = frames[1].load()
            reposed = score_reposed(avatar, target_scan, target_registered.posed_vertices(body), extract, points,
                                    _stage_reporter(report, name, f"extraction reposed to {frames[1].frame}"))
            results.append(ScanResult(frames[1].name, "ours, reposed", reposed))
            log(f"  reposed to {frames[1].frame}: {_short(reposed)}")
    return results


def _short(metrics: dict) -> str:
    return (f"CD {metrics['chamfer_pred_to_gt_mm']:.2f}/{metrics['chamfer_gt_to_pred_mm']:.2f} mm "
            f"NC {metrics['normal_consistency']:.3f} F {metrics['fscore']:.3f}")


METHODS = ("ours", "SMPL+D", "bare body", "ours, reposed")


def summary(results: list[ScanResult]) -> dict[str, dict[str, float]]:
    """Mean of each metric per method."""
    out = {}
    for method in METHODS:
        rows = [r.metrics for r in results if r.method == method]
        if rows:
            out[method] = {k: float(np.mean([r[k] for r in rows])) for k in rows[0]} | {"scans": len(rows)}
    return out


def markdown_table(results: list[ScanResult], command: str) -> str:
    means = summary(results)
    lines = ["| method | scans | CD pred->scan (mm) | CD scan->pred (mm) | NC | F-score (1 cm) | colour L1 |",
             "|---|---|---|---|---|---|---|"]
    for method, m in means.items():
        colour = f"{m['rgb_l1']:.4f}" if "rgb_l1" in m else "-"
        lines.append(f"| {method} | {m['scans']} | {m['chamfer_pred_to_gt_mm']:.3f} | {m['chamfer_gt_to_pred_mm']:.3f} | "
                     f"{m['normal_consistency']:.3f} | {m['fscore']:.4f} | {colour} |")
    return "\n".join(lines) + f"\n\nCommand: `{command}`\n"


DEFAULT_CHECKPOINT = Path(__file__).resolve().parents[2] / "models" / "default.safetensors"  # from any folder


def add_arguments(parser) -> None:
    from ..scan.io import UNIT_SCALE

    parser.add_argument("--pred", type=Path, help="predicted mesh (OBJ/PLY/GLB) or folder of them")
    # --pred-up, --pred-units and --checkpoint default to None so that _check_options can tell them given
    parser.add_argument("--pred-up", choices=("y", "z"),
                        help="--pred files' up axis (default y, as Blender's glTF/OBJ exporters and "
                             "core.workflow.export_mesh write; z: Z-up files)")
    parser.add_argument("--pred-units", choices=("auto", *UNIT_SCALE),
                        help="--pred files' units (default m, as Blender exports; auto: m, cm or mm by size)")
    parser.add_argument("--gt", type=Path, help="ground-truth scan or folder (same file stems as --pred, any format; "
                                                "units detected, like every scan)")
    parser.add_argument("--gt-up", choices=("y", "z"), help="--gt files' up axis (default y, like every scan)")
    parser.add_argument("--data", type=Path, help="held-out dataset folder: fit + baselines + table")
    parser.add_argument("--checkpoint", type=Path, help="model for --data (default: the shipped models/default.safetensors)")
    parser.add_argument("--scans", type=int, help="--data: evaluate the first N subjects")
    parser.add_argument("--voxel", type=float, help="--data: marching-cubes voxel size in m (default 300^3-equivalent)")
    parser.add_argument("--fit-steps", type=int, help="--data: fit step budget")
    parser.add_argument("--smpl-d-steps", type=int, help=f"--data: SMPL+D baseline steps (default {SMPL_D_STEPS})")
    parser.add_argument("--points", type=int, default=SURFACE_POINTS, help="surface samples per mesh and direction")
    parser.add_argument("--table", type=Path,
                        help="--data: write the markdown table here (a new file, or the generated block of an "
                             "existing one: the text around the block is kept)")
    parser.add_argument("--json", type=Path, help="write all per-scan results as JSON")


def _check_options(args) -> None:
    """Refuse, before any loading or fitting, options that would be ignored or misread."""
    def given(*names):
        return [f"--{name.replace('_', '-')}" for name in names if getattr(args, name) is not None]

    data_only = given("checkpoint", "scans", "voxel", "fit_steps", "smpl_d_steps", "table")
    files_only = given("pred_up", "pred_units", "gt_up")
    if args.data is not None and (args.pred is not None or args.gt is not None):
        raise ValueError("--data evaluates a held-out dataset, --pred/--gt compare meshes: give one or the other")
    if args.data is None and (args.pred is None or args.gt is None):
        raise ValueError("give --pred and --gt (meshes or folders), or --data (a held-out dataset)")
    if args.data is None and data_only:
        raise ValueError(f"{', '.join(data_only)}: only for --data (a held-out dataset), ignored by --pred/--gt; "
                         f"drop {'it' if len(data_only) == 1 else 'them'}, or pass --data")
    if args.data is not None and files_only:
        raise ValueError(f"{', '.join(files_only)}: only for --pred/--gt (the meshes' frames), ignored by --data; "
                         f"drop {'it' if len(files_only) == 1 else 'them'}, or pass --pred and --gt")
    for option, value in (("--scans", args.scans), ("--fit-steps", args.fit_steps),
                          ("--smpl-d-steps", args.smpl_d_steps), ("--points", args.points)):
        if value is not None and value < 1:
            raise ValueError(f"{option} must be at least 1, not {value}")
    if args.voxel is not None and not 0 < args.voxel < float("inf"):
        raise ValueError(f"--voxel must be a positive size in metres, not {args.voxel:g}")
    inputs = [p.resolve() for p in (args.data, args.pred, args.gt) if p is not None]
    for option, path, suffix, what in (("--json", args.json, ".json", "the report is JSON"),
                                       ("--table", args.table, ".md", "the table is a markdown page")):
        if path is None:
            continue
        if path.suffix.lower() != suffix:  # a scan or mesh given by mistake is not replaced
            raise ValueError(f"{option} {path}: {what}: name it *{suffix}")
        within = [p for p in inputs if path.resolve().is_relative_to(p)]
        if within:  # it would replace, or be read as, one of the data
            raise ValueError(f"{option} {path} is within the input {within[0]}: write it elsewhere")


def run(args) -> int:
    from contextlib import ExitStack

    from ..paths import output_folder
    from ..scan.layouts import open_dataset

    _check_options(args)
    args.checkpoint = args.checkpoint or DEFAULT_CHECKPOINT  # after the check, which refuses it given with --pred
    if args.data is not None:
        if not args.checkpoint.is_file():
            raise ValueError(f"No model at {args.checkpoint}: train one (python -m core train ...) or pass --checkpoint")
        if args.table and args.table.is_file():  # refuse a page without a generated block before the fits
            try:
                page = args.table.read_text()
            except UnicodeDecodeError as error:
                raise ValueError(f"--table {args.table} is not a text page ({error.reason}): give a markdown page, or "
                                 f"a new file") from None
            generated_span(page, args.table)
        open_dataset(args.data)  # a missing or scan-less folder, before --table/--json folders are made
    else:  # existence first: a missing path is neither a file nor a folder
        for option, path in (("--pred", args.pred), ("--gt", args.gt)):
            if not path.exists():
                raise ValueError(f"{option} {path} does not exist: pass an existing mesh file or folder of meshes")
        if args.pred.is_dir() != args.gt.is_dir():
            raise ValueError("--pred and --gt must both be files or both be folders")
    with ExitStack() as outputs:  # their folders made before the work, after every check; gone if it fails
        for option, path in (("--table", args.table), ("--json", args.json)):
            if path is not None:
                outputs.enter_context(output_folder(path, option, folder=False))
        _evaluate_and_write(args)
    return 0


def _evaluate_and_write(args) -> None:
    import shlex

    from ..paths import replaced_when_written

    if args.data is not None:
        command = "python -m core " + shlex.join(args.argv)  # args.argv: set by core.__main__.main
        from .fit import FitOptions

        options = FitOptions(**({"steps": args.fit_steps} if args.fit_steps is not None else {}))
        results = evaluate_dataset(args.data, args.checkpoint, args.scans, args.voxel, options,
                                   args.smpl_d_steps or SMPL_D_STEPS, args.points,
                                   report=lambda line: print(line, file=sys.stderr, flush=True))
        table = markdown_table(results, command)
        print(table)
        if args.table:
            write_generated(args.table, _document(table, args))
    else:
        results = _evaluate_files(args.pred, args.gt, args.points, args.pred_units or "m", args.pred_up or "y",
                                  args.gt_up or "y")
        for r in results:
            print(f"{r.name}: {_short(r.metrics)}")
        if len(results) > 1:
            print(f"mean: {_short(summary(results)['ours'])}")
    if args.json:
        with replaced_when_written(args.json) as temporary:
            temporary.write_text(json.dumps([r.__dict__ for r in results], indent=1))


def _evaluate_files(pred: Path, gt: Path, points: int, pred_units: str, pred_up: str, gt_up: str = "y",
                    log: Callable[[str], None] = lambda line: print(line, file=sys.stderr)) -> list[ScanResult]:
    from ..scan.io import SCAN_SUFFIXES, UNIT_SCALE, load_scan, robust_box

    if pred.is_dir():  # run() checked that both exist and are of one kind
        # paired by file stem, so a .glb prediction finds its .obj scan
        meshes, truths = ([p for p in sorted(folder.iterdir()) if p.suffix.lower() in SCAN_SUFFIXES]
                          for folder in (pred, gt))
        for folder, files in ((pred, meshes), (gt, truths)):
            stems = [f.stem for f in files]
            twins = [f.name for f in files if stems.count(f.stem) > 1]
            if twins:  # which of them would be compared is a guess
                raise ValueError(f"{folder} holds meshes of one name in several formats ({', '.join(twins[:4])}): "
                                 f"keep one of each")
        truth = {g.stem: g for g in truths}
        missing = [p.name for p in meshes if p.stem not in truth]
        if missing or not meshes:
            raise ValueError(f"no ground truth in {gt} with the name of {missing[:3]} (any mesh format)" if missing
                             else f"no meshes in {pred}")
        unmatched = sorted(set(truth) - {p.stem for p in meshes})
        if unmatched:
            log(f"note: {len(unmatched)} ground truth(s) in {gt} have no prediction and are not scored: "
                f"{', '.join(unmatched[:5])}")
        pairs = [(p, truth[p.stem]) for p in meshes]
    else:
        pairs = [(pred, gt)]
    results = []
    for p, g in pairs:
        a, b = load_scan(p, units=pred_units, up=pred_up), load_scan(g, units="auto", up=gt_up)
        # the middle 98 % of each mesh's vertices: a few strays move neither its size nor its centre
        (low, high), (truth_low, truth_high) = robust_box(a.vertices), robust_box(b.vertices)
        size, truth_size = (high - low).max(), (truth_high - truth_low).max()
        if not 0.2 < size / truth_size < 5:  # units: cm read as m is 100x
            scale = UNIT_SCALE[a.file_units] * truth_size / size  # metres per file unit that would match
            units = min(UNIT_SCALE, key=lambda u: abs(np.log(UNIT_SCALE[u] / scale)))
            hint = (f"pass --pred-units {units}" if 0.2 < UNIT_SCALE[units] / scale < 5 else
                    "no units (m, cm, mm, in) match: check the file")
            raise ValueError(f"{p}: read in {a.file_units}, its largest extent is {size:.3g} m against the ground "
                             f"truth's {truth_size:.3g} m ({g.name}): {hint}")
        gap = np.linalg.norm((low + high) / 2 - (truth_low + truth_high) / 2)
        if gap > truth_size / 2:  # the scores would measure the offset, not the surface
            raise ValueError(f"{p}: its centre is {gap:.3g} m from the ground truth's ({g.name}, {truth_size:.3g} m "
                             f"across): the two are not in one frame. A surface exported from Blender sits where its "
                             f"avatar stands in the scene: compare it with its scan reference exported from the same "
                             f"scene, or check --pred-up / --gt-up")
        results.append(ScanResult(p.name, "ours", surface_metrics(a.vertices, a.faces, b.vertices, b.faces, points)))
    return results


GENERATED_BEGIN = "<!-- written by `python -m core evaluate --table`: begin -->"
GENERATED_END = "<!-- written by `python -m core evaluate --table`: end -->"


def generated_span(text: str, path: Path) -> tuple[int, int]:
    """Where the generated block in `text` (the content of `path`) starts and stops (characters)."""
    start = text.find(GENERATED_BEGIN)
    stop = text.find(GENERATED_END, start + 1)
    if start < 0 or stop < 0:
        raise ValueError(f"{path} exists but has no generated block, so --table would overwrite what is in it: "
                         f"pass a new path, or put the lines {GENERATED_BEGIN} and {GENERATED_END} where the table goes")
    return start, stop + len(GENERATED_END)


def write_generated(path: Path, document: str) -> None:
    """Write `document` as the generated block of `path`: the whole file when it is new, else in
    place of the old block, keeping the text around it (analysis written by hand)."""
    from ..paths import replaced_when_written

    block = f"{GENERATED_BEGIN}\n{document}{GENERATED_END}"
    if path.exists():
        text = path.read_text()
        start, stop = generated_span(text, path)
        text = text[:start] + block + text[stop:]
    else:
        path.parent.mkdir(parents=True, exist_ok=True)
        text = block + "\n"
    with replaced_when_written(path) as temporary:  # a failed write keeps the page and its hand-written text
        temporary.write_text(text)


def _document(table: str, args) -> str:
    grid = f"{args.voxel * 1000:g} mm voxels" if args.voxel else "the default 300^3-equivalent grid"
    steps = f" ({args.fit_steps} fit steps)" if args.fit_steps else ""
    baseline_steps = f" (SMPL+D: {args.smpl_d_steps} steps)" if args.smpl_d_steps else ""
    model = Path(args.checkpoint).resolve()
    shown = model.relative_to(Path.cwd()) if model.is_relative_to(Path.cwd()) else model  # no machine's folders
    return (
        "# Evaluation\n\nFitting accuracy on a held-out generated set (metrics in "
        f"core/workflow/evaluate.py): each subject's first scan is fitted{steps} (decoders frozen) and extracted at "
        f"{grid}; baselines on the same scans{baseline_steps}. 'ours, reposed' is the fitted avatar "
        "reposed to the subject's second scan's body and scored against that scan.\n\n"
        f"Model: `{shown}`. Paper (SIZER, Table 1): ours 1.364/1.423 mm, NC 0.949, F 0.997; "
        "SMPL+D 5.192/2.854 mm, 0.911, 0.962.\n\n" + table
    )
