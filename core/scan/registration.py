"""The body registered to a scan: a posed body mesh (`*_smpl.obj`) or body-model parameters
(Anny json written by the generator, SMPL-X json/npz/pkl), plus a check that it overlaps the scan."""
from __future__ import annotations

import json
import pickle
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..body.base import BodyModel
from ..scan.io import UNIT_SCALE, Scan, _warn, robust_extents, to_engine_frame

SMPLX_KEYS = ("betas", "global_orient", "body_pose", "transl")
REREGISTER_HINT = "re-run python -m core register --scan S --out <stem>_smpl.obj"


@dataclass
class RegisteredBody:
    kind: str  # body model kind: "anny", "smplx", ...
    vertices: np.ndarray | None = None  # (M, 3) posed, engine frame
    params: dict = field(default_factory=dict)
    source: Path | None = None
    file_up: str | None = None  # up axis the files it came with record (`register --up`); None: unrecorded
    file_units: str | None = None  # units they record (register's scan_scale, metres per unit); None: unrecorded

    def posed_vertices(self, body: BodyModel) -> np.ndarray:
        """Vertices from the mesh, or by posing the body model with the parameters."""
        if self.vertices is not None:
            check_vertex_count(self.vertices, body, self.source)
            return self.vertices
        if self.kind != body.kind:
            again = f", or {REREGISTER_HINT} (it registers to Anny)" if body.kind == "anny" else ""
            raise ValueError(f"{self.source}: parameters are for a '{self.kind}' body, not '{body.kind}': put the "
                             f"registered mesh beside them (<stem>_smpl.obj, or mesh_smplx.obj for THuman2.0){again}")
        if self.kind == "anny":
            import torch

            from ..synth.poses import axis_angle_to_rotations

            pose = self.params.get("pose", {})
            rest = body.rest(self.params.get("shape", {}))
            rotations = axis_angle_to_rotations(body, pose.get("bones", {}))
            # The root's translation in its rest frame: registrations write it (core.register),
            # the generator's bodies stand at the origin and leave it out.
            translations = np.zeros((len(body.bone_names), 3))
            translations[0] = pose.get("root_translation", (0.0, 0.0, 0.0))
            return body.pose(rest, torch.as_tensor(rotations)[None], torch.from_numpy(translations)[None])[0].numpy()
        raise ValueError(
            f"{self.source}: posing '{self.kind}' parameters needs that body model; "
            f"use the registered mesh (*_smpl.obj / mesh_smplx.obj) instead"
        )


def check_vertex_count(vertices: np.ndarray, body: BodyModel, source) -> None:
    if len(vertices) != body.vertex_count:
        raise ValueError(
            f"{source}: registered body has {len(vertices)} vertices but the {body.kind} body model has "
            f"{body.vertex_count}; register the scan to the {body.kind} body"
            f"{' (python -m core register)' if body.kind == 'anny' else ''}, or use a model made for the body it was "
            f"registered to"
        )


def load_body_mesh(path: str | Path, scale: float = 1.0, up: str = "y") -> RegisteredBody:
    """A posed body mesh in the file's convention (same scale and up axis as its scan). Vertex
    order is kept exactly: it is the body model's topology."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"Registered body not found: {path}")
    rows = [line[2:] for line in path.read_text(errors="replace").splitlines() if line.startswith("v ")]
    if not rows:
        raise ValueError(f"{path}: no vertices in the registered body mesh: {REREGISTER_HINT}")
    try:
        vertices = np.array([r.split()[:3] for r in rows], dtype=np.float64)
    except ValueError as error:  # a cut-off or garbled line: too few or non-numeric coordinates
        raise ValueError(f"{path}: a vertex line of the registered body is broken ({error}): "
                         f"{REREGISTER_HINT}") from error
    if not np.isfinite(vertices).all():
        raise ValueError(f"{path}: registered body has NaN or infinite vertices: {REREGISTER_HINT}")
    kind = "smplx" if len(vertices) == 10475 else "anny" if len(vertices) == 13718 else "mesh"
    return RegisteredBody(kind, to_engine_frame(vertices, up, scale), source=path)


def load_body_params(path: str | Path) -> RegisteredBody:
    """Body-model parameters: the generator's json ({"body": {"model": "anny", "shape", "pose"}}),
    or SMPL-X parameters as json/npz/pkl (betas, global_orient, body_pose, transl, ...).
    pkl files are unpickled: only load ones you trust (THuman2.0 ships its fits that way)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"Body parameters not found: {path}")
    suffix = path.suffix.lower()
    if suffix not in (".json", ".npz", ".pkl"):
        raise ValueError(f"{path}: body parameters must be .json, .npz or .pkl")
    try:
        if suffix == ".json":
            data = json.loads(path.read_text())
        elif suffix == ".npz":
            data = dict(np.load(path, allow_pickle=False))
        else:
            with open(path, "rb") as handle:
                data = pickle.load(handle)
    except Exception as error:  # truncated or corrupt: json, zip and pickle each raise their own types
        raise ValueError(f"{path}: the body parameters cannot be read ({type(error).__name__}: {error}): "
                         f"restore the file or {REREGISTER_HINT}") from error
    if _generator_params(data):
        params = data["body"]
        # register's files record it under "registration", the generator's at the top ("Y")
        file_up = data.get("registration", {}).get("up", str(data.get("up", "")).lower() or None)
        if file_up not in ("y", "z", None):
            raise ValueError(f"{path}: registration.up must be 'y' or 'z', got {file_up!r}")
        scale = data.get("registration", {}).get("scan_scale")
        units = [name for name, metres in UNIT_SCALE.items()
                 if isinstance(scale, (int, float)) and np.isclose(scale, metres, rtol=1e-9)]
        return RegisteredBody(params["model"], params=params, source=path, file_up=file_up,
                              file_units=units[0] if units else None)
    if _smplx_params(data):
        params = {}
        for key, value in data.items():  # numbers only: fits also store gender strings, names, dicts
            try:
                array = np.asarray(value)
            except ValueError:  # ragged nested lists
                continue
            if array.dtype.kind in "biuf":
                params[key] = array.astype(np.float64)
        for key, value in params.items():
            if not np.isfinite(value).all():
                raise ValueError(f"{path}: SMPL-X parameter '{key}' holds NaN or infinite values: "
                                 f"{REREGISTER_HINT}")
        return RegisteredBody("smplx", params=params, source=path)
    raise ValueError(f"{path}: neither Anny parameters nor SMPL-X parameters ({', '.join(SMPLX_KEYS)}): "
                     f"{REREGISTER_HINT}")


def _generator_params(data) -> bool:
    return isinstance(data, dict) and isinstance(data.get("body"), dict) and "model" in data["body"]


def _smplx_params(data) -> bool:
    return isinstance(data, dict) and any(k in data for k in SMPLX_KEYS)


def json_holds_body_params(path: Path) -> bool:
    """Whether a .json file is body parameters load_body_params reads, not another tool's file
    (a capture app's metadata beside a scan). An unreadable one counts: loading it names the
    problem."""
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return True
    return _generator_params(data) or _smplx_params(data)


def check_registration(scan: Scan, body_vertices: np.ndarray, name: str = "scan", advice: str | None = None) -> float:
    """Refuse a body that does not sit in the scan (wrong units, wrong up axis, misregistration),
    ending the message with `advice` when given (else with what to check in the files). Returns
    the median body-to-scan distance in metres: a median, as a scan cut at the knees leaves the
    shins 10 cm from it on average (the mean refused the true body of such a partial scan)."""
    from ..scan.distance import MeshQuery

    # Sizes without stray vertices, as the units check measures them (one floater 3 m away is no
    # reason to say the units differ).
    scan_size = robust_extents(scan.vertices).max()
    body_size = robust_extents(body_vertices).max()
    ratio = body_size / max(scan_size, 1e-12)
    if not 0.6 < ratio < 1.6:
        raise ValueError(
            f"{name}: the registered body is {ratio:.3g}x the scan's size ({body_size:.3g} vs {scan_size:.3g}); "
            + (advice or "their units differ - give both in the same units")
        )
    sample = body_vertices[:: max(1, len(body_vertices) // 2000)]
    median = float(np.median(np.abs(MeshQuery(scan.vertices, scan.faces).closest(sample).distance)))
    if median > 0.05:
        raise ValueError(
            f"{name}: half the registered body is more than {median * 100:.1f} cm from the scan; "
            + (advice or "it is not registered to it (wrong up axis, offset or a different scan). Check the files "
                         "belong together.")
        )
    far = _share_far_from(scan, body_vertices, FAR_FROM_BODY)
    if far > 0.05:  # a wide skirt in motion: 0.7 % (its hem 8-30 cm from the legs); a floor: most of it
        _warn(scan.notes, f"{name}: {far:.0%} of the scan's surface is more than {FAR_FROM_BODY * 100:.0f} cm from "
                          f"the registered body (another object, such as a floor or a chair?): a fit puts it into "
                          f"the avatar; crop the scan to the person")
    return median


FAR_FROM_BODY = 0.3  # m


def _share_far_from(scan: Scan, body_vertices: np.ndarray, distance: float) -> float:
    """The share of the scan's area whose faces' centres lie more than `distance` from every body
    vertex (a vertex is within a few cm of the body's surface: precise enough at 30 cm)."""
    from scipy.spatial import cKDTree

    areas = scan.face_areas()
    centres = scan.vertices[scan.faces].mean(axis=1)
    far = cKDTree(body_vertices).query(centres, distance_upper_bound=distance)[0] == np.inf
    return float(areas[far].sum() / max(areas.sum(), 1e-30))
