"""Training data: every registered scan of a dataset folder with its cached ground truth (and, for
the 2D stage, its four real colour+normal views)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from ..defaults import GROUND_TRUTH_MB
from ..groundtruth import cached_ground_truth_steps
from ..progress import Progress, Steps, relabelled
from ..scan.layouts import open_dataset, unregistered_scan_error, unregistered_scans_error
from .render import render_mesh_views, ring_cameras
from .trainer import MIN_SUBJECTS_2D, TrainingScan


def training_records(data_dir: str | Path) -> list:
    """The scan records of `data_dir`; a missing folder, one without scans or with a scan that has
    no registered body is refused (before any scan loads and samples)."""
    records = list(open_dataset(data_dir).records())
    if not records:
        raise ValueError(f"No scans found in {data_dir}: expected <subject>/mesh-fXXXXX.obj "
                         f"(CustomHumans) or <subject>/<subject>.obj (THuman2.0)")
    unregistered = [r.scan_path for r in records if r.body_mesh is None and r.body_params is None]
    if unregistered:
        raise unregistered_scans_error(unregistered)
    return records


def load_training_scans(data_dir: str | Path, body, cache_dir: str | Path | None = None,
                        budget_mb: float = GROUND_TRUTH_MB, render_views: bool = False,
                        resolution: int = 256) -> Steps[list[TrainingScan]]:
    """All scans of `data_dir` (CustomHumans or THuman2.0 layout) as TrainingScans. Scans of the
    same subject folder share one dictionary entry. The real views are rendered only where the
    2D stage can run, with MIN_SUBJECTS_2D or more subjects (it samples avatars from the
    dictionary's PCA)."""
    records = training_records(data_dir)
    subjects = {name: i for i, name in enumerate(sorted({r.subject for r in records}))}
    render_views = render_views and len(subjects) >= MIN_SUBJECTS_2D
    scans = []
    for number, record in enumerate(records):
        scan, registered = record.load()
        if registered is None:
            raise unregistered_scan_error(record.scan_path)
        vertices = registered.posed_vertices(body)
        name = record.name
        sampling = cached_ground_truth_steps(scan, vertices, body.faces, budget_bytes=int(budget_mb * 2**20),
                                             cache_dir=cache_dir)  # yields nothing on a cache hit
        truth = yield from relabelled(sampling, lambda p: Progress(number, len(records), f"{name}: {p.message}",
                                                                   {"sampled": p.fraction}))
        views = None
        if render_views:
            cameras = ring_cameras(torch.as_tensor(vertices, dtype=torch.float32).mean(0), resolution=resolution,
                                   up_axis=body.up_axis)
            views = render_mesh_views(scan.vertices, scan.faces, scan.colors_at, cameras)
        scans.append(TrainingScan(
            name=name, subject=subjects[record.subject],
            body_vertices=torch.as_tensor(vertices, dtype=torch.float32),
            points=torch.from_numpy(np.array(truth.points, np.float32)),
            sdf=torch.from_numpy(np.array(truth.sdf, np.float32)),
            rgb=torch.from_numpy(np.array(truth.rgb, np.float32) / 255.0),
            normal=torch.from_numpy(np.array(truth.normals, np.float32)),
            real_views=views,
        ))
        yield Progress(number + 1, len(records), name + (" (cached)" if truth.from_cache else ""))
    return scans
