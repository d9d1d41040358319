"""Ground truth for the 3D losses (paper Sec. 3.2): points on and around a scan with
their signed distance to it, its colour and its normal at the closest point, cached per scan.

Samples (fractions of the total, fixed by `SamplingConfig`):
- "surface": uniform by area on the scan (d = 0, colour and normal exact at the point);
- "near":    surface points + N(0, sigma^2) per axis (sigma 1 cm);
- "body":    body-surface points + N(0, body_sigma^2) (5 cm), when a registered body is given;
             without one this share goes to "near";
- "space":   uniform in the scan's bounding box grown by 10 cm.
Signed distance: exact unsigned distance to the closest triangle (warp BVH); the sign from the
generalised winding number (> 0.5 inside, libigl fast winding number), which stays right for
non-watertight scans away from their holes. Colours: bilinear texture lookup at the closest point
(or interpolated vertex colours, or grey). Normals: interpolated area-weighted vertex normals.

Cache: <cache_root>/groundtruth/<key>/ with one .npy per array (memory-mapped on read) and
meta.json. The folder key hashes the scan's identity (its file path, else its content) and the
point count, so budgets of different sizes (training's and a fit's) keep separate entries;
meta.json holds the content hash of the scan (geometry + colours), of the body and of the sampling
settings, so a changed scan, body or setting is recomputed in place (so is an entry that cannot be
read). The point count comes from the byte budget: 32 bytes per point (float32 xyz, sdf, normal;
uint8 rgb; uint8 kind).
"""
from __future__ import annotations

import hashlib
import json
import logging
import shutil
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from .defaults import GROUND_TRUTH_MB
from .paths import cache_root
from .progress import Progress, Steps, relabelled, run_steps
from .scan.distance import CHUNK, MeshQuery
from .scan.io import Scan

log = logging.getLogger(__name__)

KINDS = ("surface", "near", "body", "space")
ARRAYS = ("points", "sdf", "rgb", "normals", "kind")  # one .npy each in a cache entry
BYTES_PER_POINT = 12 + 4 + 12 + 3 + 1
MIN_BUDGET_BYTES = (1000 + 64) * BYTES_PER_POINT  # 1000 points and the .npy headers
DEFAULT_BUDGET = GROUND_TRUTH_MB * 2**20
FORMAT_VERSION = 1


@dataclass(frozen=True)
class SamplingConfig:
    surface: float = 0.2
    near: float = 0.45
    body: float = 0.2
    space: float = 0.15
    sigma: float = 0.01
    body_sigma: float = 0.05
    seed: int = 0


@dataclass
class GroundTruth:
    points: np.ndarray  # (N, 3) float32, engine frame
    sdf: np.ndarray  # (N,) float32, negative inside the scan
    rgb: np.ndarray  # (N, 3) uint8
    normals: np.ndarray  # (N, 3) float32 unit
    kind: np.ndarray  # (N,) uint8 index into KINDS
    from_cache: bool = False

    def __len__(self) -> int:
        return len(self.points)

    def batch(self, count: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
        """A random training batch, as float32 arrays (rgb in [0, 1])."""
        index = np.sort(rng.choice(len(self), size=min(count, len(self)), replace=False))
        return {"points": np.asarray(self.points[index]), "sdf": np.asarray(self.sdf[index]),
                "rgb": np.asarray(self.rgb[index], dtype=np.float32) / 255.0,
                "normals": np.asarray(self.normals[index])}


def points_for_budget(budget_bytes: int) -> int:
    count = int(budget_bytes) // BYTES_PER_POINT - 64  # leave room for the .npy headers
    if count < 1000:
        raise ValueError(f"A ground-truth budget of {budget_bytes} bytes holds under 1000 points; "
                         f"give at least {MIN_BUDGET_BYTES} bytes")
    return count


def ground_truth_steps(scan: Scan, count: int, body_vertices: np.ndarray | None = None,
                       body_faces: np.ndarray | None = None, config: SamplingConfig = SamplingConfig()
                       ) -> Steps[GroundTruth]:
    """`count` samples around the scan (see the module doc); yields Progress (off-surface samples
    done / total) while their distances are found, chunk by chunk. Each chunk is written straight
    into the result's arrays, so memory stays near the result's size (float64 intermediates for
    all points took 12-15 times more). The random draws come in the same order as for one batch
    of all points, so the samples do not depend on the chunk size."""
    rng = np.random.default_rng(config.seed)
    shares = np.array([config.surface, config.near, config.body if body_vertices is not None else 0.0, config.space])
    if body_vertices is None:
        shares[1] += config.body
    counts = np.floor(shares / shares.sum() * count).astype(int)
    counts[1] += count - counts.sum()
    truth = GroundTruth(points=np.empty((count, 3), np.float32), sdf=np.zeros(count, np.float32),
                        rgb=np.empty((count, 3), np.uint8), normals=np.empty((count, 3), np.float32),
                        kind=np.repeat(np.arange(len(KINDS), dtype=np.uint8), counts))
    scan_cdf = _area_cdf(scan.vertices, scan.faces)
    vertex_normals = scan.vertex_normals()

    def on_surface(n: int, vertices, faces, face_cdf):
        """Chunks (face, barycentrics, points) of n points uniform by area."""
        face = np.minimum(np.searchsorted(face_cdf, rng.random(n)), len(faces) - 1)
        r1, r2 = np.sqrt(rng.random(n)), rng.random(n)
        for lo in range(0, n, CHUNK):
            f, s1, s2 = face[lo:lo + CHUNK], r1[lo:lo + CHUNK], r2[lo:lo + CHUNK]
            bary = np.stack([1 - s1, s1 * (1 - s2), s1 * s2], axis=1)
            yield f, bary, np.einsum("nk,nkc->nc", bary, vertices[faces[f]])

    def off_surface():
        """Chunks of the near, body and space samples, in this order."""
        for _, _, points in on_surface(counts[1], scan.vertices, scan.faces, scan_cdf):
            yield points + rng.normal(0.0, config.sigma, points.shape)
        if counts[2]:
            body_cdf = _area_cdf(body_vertices, body_faces)
            for _, _, points in on_surface(counts[2], body_vertices, body_faces, body_cdf):
                yield points + rng.normal(0.0, config.body_sigma, points.shape)
        low, high = scan.vertices.min(0) - 0.1, scan.vertices.max(0) + 0.1
        for lo in range(0, counts[3], CHUNK):
            yield low + rng.random((min(CHUNK, counts[3] - lo), 3)) * (high - low)

    def write(rows: slice, points, face, bary) -> None:
        """Points, closest-point normals and colours of rows (their sdf is written by the caller)."""
        truth.points[rows] = points
        normals = np.einsum("nk,nkc->nc", bary, vertex_normals[scan.faces[face]])
        truth.normals[rows] = normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
        truth.rgb[rows] = np.round(np.clip(scan.colors_at(face, bary), 0, 1) * 255)

    lo = 0
    for face, bary, points in on_surface(counts[0], scan.vertices, scan.faces, scan_cdf):
        write(slice(lo, lo + len(face)), points, face, bary)
        lo += len(face)
    query = MeshQuery(scan.vertices, scan.faces)
    total, message = count - counts[0], "sampling the scan's ground truth"
    yield Progress(0, total, message)
    for queries in off_surface():
        done = lo - counts[0]
        hit = yield from relabelled(query.closest_steps(queries, sign="winding"),
                                    lambda p, done=done: Progress(done + p.step, total, message))
        rows = slice(lo, lo + len(queries))
        truth.sdf[rows] = hit.distance
        write(rows, queries, hit.face, hit.barycentric)
        lo += len(queries)
    return truth


def _area_cdf(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    areas = Scan(vertices, faces).face_areas()
    return np.cumsum(areas) / areas.sum()


def _reporter(progress: Callable[[int, int], None] | None) -> Callable[[Progress], None] | None:
    return None if progress is None else lambda p: progress(p.step, p.total)


def sample_ground_truth(scan: Scan, count: int, body_vertices: np.ndarray | None = None,
                        body_faces: np.ndarray | None = None, config: SamplingConfig = SamplingConfig(),
                        progress: Callable[[int, int], None] | None = None) -> GroundTruth:
    """`ground_truth_steps` run to the end, `progress(done, total)` called at each step."""
    return run_steps(ground_truth_steps(scan, count, body_vertices, body_faces, config), _reporter(progress))


def _hash(*parts) -> str:
    digest = hashlib.sha256()
    for part in parts:
        digest.update(part if isinstance(part, bytes) else str(part).encode())
    return digest.hexdigest()[:20]


def cached_ground_truth_steps(scan: Scan, body_vertices: np.ndarray | None = None,
                              body_faces: np.ndarray | None = None, budget_bytes: int = DEFAULT_BUDGET,
                              config: SamplingConfig = SamplingConfig(), cache_dir: str | Path | None = None
                              ) -> Steps[GroundTruth]:
    """Ground truth for a scan, from the cache when scan, body, budget and settings are unchanged;
    else sampled (yielding `ground_truth_steps`' Progress) and written (atomically) within
    `budget_bytes`. Closed while sampling, it writes nothing."""
    count = points_for_budget(budget_bytes)
    root = Path(cache_dir) if cache_dir else cache_root() / "groundtruth"
    identity = str(Path(scan.source).resolve()) if scan.source else scan.content_hash()
    folder = root / _hash("scan", identity, count)
    body_hash = "none" if body_vertices is None else _hash(np.ascontiguousarray(body_vertices, np.float64).tobytes(),
                                                         np.ascontiguousarray(body_faces, np.int64).tobytes())
    meta = {"version": FORMAT_VERSION, "scan": scan.content_hash(), "body": body_hash, "points": count,
            "config": asdict(config), "source": identity}  # resolved: any path to the same file hits
    cached = _read_entry(folder, meta)
    if cached is not None:
        return cached
    start = time.perf_counter()
    truth = yield from ground_truth_steps(scan, count, body_vertices, body_faces, config)
    seconds = round(time.perf_counter() - start, 3)
    root.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(dir=root, prefix=".tmp-"))
    try:  # a failed or interrupted write (disk full, Ctrl-C) leaves no staging folder behind
        for name in ARRAYS:
            np.save(staging / f"{name}.npy", getattr(truth, name))
        (staging / "meta.json").write_text(json.dumps({**meta, "seconds": seconds}, indent=1))
        size = sum(f.stat().st_size for f in staging.iterdir())
        if size > budget_bytes:  # cannot happen with BYTES_PER_POINT right; refuse rather than overrun
            raise RuntimeError(f"ground-truth cache would take {size} bytes, over the {budget_bytes} budget")
        if folder.exists():
            # Another process sampling the same scan (a torchrun rank on a cold cache, or on a stale
            # entry) may have renamed its entry into place since the check above: that entry is the
            # same ground truth, kept rather than removed. Only an entry that is still stale goes.
            written = _read_entry(folder, meta, report=False)
            if written is not None:
                return written
            shutil.rmtree(folder)
        try:
            staging.rename(folder)
        except OSError:
            # Another process renamed its entry into place between the removal above and this rename.
            written = _read_entry(folder, meta)
            if written is None:
                raise
            return written
    finally:
        shutil.rmtree(staging, ignore_errors=True)  # gone already once renamed
    return truth


def _read_entry(folder: Path, meta: dict, report: bool = True) -> GroundTruth | None:
    """The cache entry in `folder` when it was written for `meta` and is whole, else None (the
    caller then recomputes it and replaces the folder). An entry that cannot be read (cut short
    by a crash or a full disk, a file missing) is recomputed like a stale one, with a warning,
    instead of failing every later run. `report=False`: no log (a second look at an entry
    already reported)."""
    if not folder.exists():
        return None
    try:
        stored = json.loads((folder / "meta.json").read_text())
        if not isinstance(stored, dict) or {k: stored.get(k) for k in meta} != meta:
            if report:
                log.info("ground truth for %s is stale (scan, body or settings changed); recomputing", meta["source"])
            return None
        arrays = {name: np.load(folder / f"{name}.npy", mmap_mode="r") for name in ARRAYS}
        if any(len(array) != meta["points"] for array in arrays.values()):
            raise ValueError(f"arrays of {sorted({len(a) for a in arrays.values()})} points, not {meta['points']}")
        return GroundTruth(**arrays, from_cache=True)
    except (OSError, ValueError, EOFError) as error:  # json's and numpy's errors on cut-short files are ValueErrors
        if report:
            log.warning("ground-truth cache entry %s is unreadable (%s): recomputing it", folder, error)
        return None


def cached_ground_truth(scan: Scan, body_vertices: np.ndarray | None = None, body_faces: np.ndarray | None = None,
                        budget_bytes: int = DEFAULT_BUDGET, config: SamplingConfig = SamplingConfig(),
                        cache_dir: str | Path | None = None,
                        progress: Callable[[int, int], None] | None = None) -> GroundTruth:
    """`cached_ground_truth_steps` run to the end, `progress(done, total)` called while sampling."""
    return run_steps(cached_ground_truth_steps(scan, body_vertices, body_faces, budget_bytes, config, cache_dir),
                     _reporter(progress))
