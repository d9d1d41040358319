"""Register the body model to a raw scan: global transform, pose and shape (issue 8).

The body must end up *inside* the clothing and close to it. The scan is normalised to metres
(units detected), checked (one person-sized object), then:

1. Candidates: the scan's principal axes give a few up/facing hypotheses; for each, and for an
   A-pose and a T-pose start, a similarity (rotation, translation, scale) of the template body
   is fitted for a few steps; the lowest loss wins. The scale becomes shape: 'height', and 'age'
   and the other parameters that change height where 'height' alone cannot reach it.
2. Coarse-to-fine: global transform + trunk, then all major limbs, then shape with pose.

Energy (metres): scan -> body coverage, Geman-McClure robust (loose garments and hair are far
from the body and must not drag it); body -> scan one-sided 'inside' penalty (a body vertex on
the outer side of the closest scan surface); a weak body -> scan attraction; pose prior (L2 on
axis-angles + soft per-bone angle limits); shape prior (L2 to the mean); optional landmarks.
Distances use nearest neighbours with the neighbour's normal (point-to-plane) on dense samples:
cheap enough to refresh every step on 2 cores. Shape enters through a linearisation of
`body.rest` (finite differences, refreshed during the shape stage) so any BodyModel with shape
parameters works, not only Anny's own torch module.

Orientation is absorbed by the global transform: a Y-up scan gives a body whose root is rotated
into the scan's frame (with a warning); only the scale is normalised (`Registration.scan_scale`).
"""
from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass, field
from typing import Mapping

import numpy as np
import torch

from .body.base import BodyModel, RestPose, axis_angle_to_matrix, bone_turn
from .checks import fits_type
from .progress import Progress, Steps, run_steps
from .scan.io import (UNIT_SCALE, Scan, clean_scan, detect_units, edge_face_counts, inches_hint, large_pieces,
                      robust_extents)

# The bones registration moves, per body kind; all other bones keep their initial local pose.
MAJOR_BONES = {
    "anny": (
        "spine05", "spine03", "spine01", "neck01", "head",
        "clavicle.L", "clavicle.R", "upperarm01.L", "upperarm01.R", "lowerarm01.L", "lowerarm01.R",
        "wrist.L", "wrist.R", "upperleg01.L", "upperleg01.R", "lowerleg01.L", "lowerleg01.R",
        "foot.L", "foot.R",
    ),
}
# Soft limits on each bone's rotation angle (radians), by name prefix.
ANGLE_LIMITS = (
    ("spine", 0.5), ("neck", 0.7), ("head", 0.7), ("clavicle", 0.4), ("upperarm", 2.6),
    ("lowerarm", 2.6), ("wrist", 1.2), ("upperleg", 2.0), ("lowerleg", 2.5), ("foot", 0.8),
)
CANDIDATE_STEPS = (15, 25)  # coarse steps for every start, then for the best quarter
HEIGHT_SOLVE_STEPS = 4  # exact-body evaluations when the start size becomes shape (_height_for_scale)
FINALISTS = 2  # starts that get the trunk and limbs stages before one is chosen
EARLY_COVERAGE = 0.3  # fraction of the scan within 5 cm of the best rigid start; a person in any pose has more
# Per stage: (Geman-McClure scale, inside weight) factors. Wide and lenient while the pose is
# found, so that a limb that starts off its sleeve is still pulled in (a tight GM scale ignores
# it; a forearm in a loose jacket settled inside the jacket's torso at (2, 0.3)) and a body of the
# wrong size is not squeezed into the torso by the inside term; then tight and strict.
STAGE_ANNEALING = {"start": (3.0, 0.1), "trunk": (3.0, 0.1), "limbs": (3.0, 0.1), "all": (1.0, 1.0)}
SETTLE = 0.3  # the last stage's final share of steps, over which its rates decay
FAR = 0.4  # metres: scan points farther from the body than this only count as outliers
PERSON_SIZE = (0.8, 2.6)  # metres: the largest extent of one person, arms spread included
STACKED_GAP = 0.1  # metres: pieces one above the other on one footprint, this close, are one person
INIT_POSES = ("auto", "apose", "tpose", "params")
REGISTRATION_FORMAT = "editable_humans.registration/1"


class RegistrationError(ValueError):
    """The scan cannot be registered (not a person, several people, unknown units, ...)."""


def finite_point(value, what: str) -> np.ndarray:
    """(3,) float64 from a json list of 3 finite numbers; a ValueError naming `what` otherwise."""
    if not isinstance(value, (list, tuple)) or len(value) != 3 or not all(fits_type(c, float) for c in value) \
            or not np.isfinite(value).all():
        raise ValueError(f"{what} must be a list of 3 finite numbers, got {value!r}")
    return np.asarray(value, np.float64)


@dataclass
class RegisterOptions:
    init_pose: str = "auto"  # "auto" (tries A- and T-pose), "apose", "tpose", "params"
    init_params: "Registration | None" = None  # start for init_pose="params"
    landmarks: Mapping[int, tuple[float, float, float]] | None = None  # body vertex -> scan point
    units: str = "auto"  # "auto" (m, cm or mm by size), "m", "cm", "mm" or "in"
    fit_shape: bool = True
    iterations: tuple[int, int, int] = (60, 80, 100)  # trunk, limbs, shape stages
    scan_samples: int = 6000  # scan points of the coverage term per step
    seed: int = 0
    # Energy weights (unitless; distances are divided by their scales below).
    w_cover: float = 1.0
    w_inside: float = 2.0
    w_attach: float = 0.05
    w_pose: float = 0.002
    w_limit: float = 10.0
    w_shape: float = 0.002
    w_landmark: float = 1.0
    cover_scale: float = 0.03  # Geman-McClure scale of scan -> body distances
    inside_scale: float = 0.01
    inside_reach: float = 0.1  # body points farther than this from the scan are ignored (partial scans)


@dataclass
class Registration:
    body_kind: str
    shape: dict[str, float]
    rotations: np.ndarray  # (J, 3, 3) local rotations, BodyModel.pose convention
    translations: np.ndarray  # (J, 3)
    vertices: np.ndarray  # (M, 3) posed body, metres, frame = scan coordinates * scan_scale
    joints: np.ndarray  # (J, 3) posed bone heads, same frame
    scan_scale: float = 1.0  # metres per scan unit
    diagnostics: dict[str, float] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)

    def to_json(self, bone_names: list[str], file_up: str = "y") -> dict:
        """The parameter file written beside the registered body OBJ: the generator's Anny json
        layout ({"body": {"model", "shape", "pose": {"bones"}}}, core/scan/registration.py) plus
        the root translation, the up axis of the scan and body files, and the registration's
        diagnostics (docs/ARCHITECTURE.md)."""
        from scipy.spatial.transform import Rotation

        rotvecs = Rotation.from_matrix(self.rotations).as_rotvec()
        bones = {bone: [float(x) for x in v] for bone, v in zip(bone_names, rotvecs) if np.linalg.norm(v) > 1e-12}
        return {
            "body": {"model": self.body_kind, "shape": self.shape,
                     "pose": {"bones": bones, "root_translation": [float(x) for x in self.translations[0]]}},
            "registration": {"format": REGISTRATION_FORMAT, "scan_scale": self.scan_scale, "up": file_up,
                             "diagnostics": self.diagnostics, "warnings": self.warnings},
        }

    @classmethod
    def from_json(cls, data: Mapping, body: BodyModel) -> "Registration":
        """From `to_json` output or a generator json (whose bodies stand at the origin)."""
        from scipy.spatial.transform import Rotation

        params = data.get("body") if isinstance(data, Mapping) else None
        if not isinstance(params, Mapping) or "model" not in params:
            raise ValueError('not an Anny parameter file: expected {"body": {"model", "shape", "pose"}}')
        if params["model"] != body.kind:
            raise ValueError(f"the parameters are for a '{params['model']}' body, not {body.kind}: registration "
                             f"starts from {body.kind} parameters only")
        pose, shape = params.get("pose", {}), params.get("shape", {})
        if not isinstance(pose, Mapping) or not isinstance(pose.get("bones", {}), Mapping):
            raise ValueError('"pose" must be {"bones": {"bone name": [x, y, z] rotation vector}, '
                             '"root_translation": [x, y, z]}')
        if not isinstance(shape, Mapping) or not all(fits_type(v, float) for v in shape.values()):
            raise ValueError('"shape" must be {"phenotype": number}')
        rotations = np.repeat(np.eye(3)[None], len(body.bone_names), axis=0)
        for bone, rotvec in pose.get("bones", {}).items():
            if bone not in body.bone_names:
                raise ValueError(f"the parameters pose bone '{bone}', which the {body.kind} body lacks")
            rotations[body.bone_names.index(bone)] = Rotation.from_rotvec(
                finite_point(rotvec, f"the rotation of bone '{bone}'")).as_matrix()
        translations = np.zeros((len(body.bone_names), 3))
        translations[0] = finite_point(pose.get("root_translation", (0.0, 0.0, 0.0)), "root_translation")
        shape = body.check_shape(shape)
        vertices, joints = _posed(body, body.rest(shape), rotations, translations)
        info = data.get("registration", {})
        if not isinstance(info, Mapping) or not isinstance(info.get("diagnostics", {}), Mapping) or \
                not isinstance(info.get("warnings", []), list) or not fits_type(info.get("scan_scale", 1.0), float):
            raise ValueError('"registration" must be {"scan_scale": number, "diagnostics": {...}, "warnings": [...]}, '
                             'as register writes it')
        return cls(body.kind, shape, rotations, translations, vertices, joints, float(info.get("scan_scale", 1.0)),
                   dict(info.get("diagnostics", {})), list(info.get("warnings", [])))


@dataclass
class _Scan:
    """The scan in metres: dense oriented samples and its topology facts."""

    vertices: np.ndarray
    faces: np.ndarray
    points: np.ndarray  # (S, 3) area-uniform samples
    normals: np.ndarray  # (S, 3) outward face normals at the samples
    closed: bool


def register(scan_vertices, scan_faces, body: BodyModel, options: RegisterOptions | None = None,
             report=None) -> Registration:
    """Blocking registration; `report(Progress)` is called between steps."""
    return run_steps(register_iter(scan_vertices, scan_faces, body, options), report)


def register_iter(scan_vertices, scan_faces, body: BodyModel,
                  options: RegisterOptions | None = None) -> Steps[Registration]:
    """Registration as a step generator: yields Progress, returns the Registration. Stopping the
    iteration cancels it; the inputs are never modified."""
    # Every step is many small tensor ops: one thread is several times faster than two that
    # compete with other work on a small machine (measured 13 ms vs 130+ ms per FK pass).
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return (yield from _register_steps(scan_vertices, scan_faces, body, options or RegisterOptions()))
    finally:
        torch.set_num_threads(threads)


def _register_steps(scan_vertices, scan_faces, body: BodyModel, options: RegisterOptions) -> Steps[Registration]:
    if options.init_pose not in INIT_POSES:
        raise ValueError(f"init_pose must be one of {INIT_POSES}, not {options.init_pose!r}")
    if options.init_pose == "params" and options.init_params is None:
        raise ValueError("init_pose='params' needs options.init_params (a Registration)")
    started = time.perf_counter()
    notes: list[str] = []
    vertices = np.array(scan_vertices, dtype=np.float64)  # copies: the caller's arrays stay untouched
    faces = np.array(scan_faces, dtype=np.int64)
    scale = _check_scan(vertices, faces, options.units, notes)
    scan = _prepare_scan(vertices * scale, faces, notes, np.random.default_rng(options.seed))
    bones = _major_bones(body)
    rig = _Rig(body, bones)
    shape_model = _ShapeModel(body)
    landmarks = _landmarks(options.landmarks, scale, body)
    fit = _Fit(scan, rig, options, landmarks)
    n1, n2, n3 = options.iterations
    shape = ("shape",) if options.fit_shape and body.shape_names else ()
    candidates = _candidates(scan, options)
    total = len(candidates) + min(FINALISTS, max(1, len(candidates))) * (n1 + n2) + n3
    step = 0

    u = np.full(len(body.shape_names), 0.5)
    if options.init_pose == "params":
        start = options.init_params
        u = np.array([start.shape.get(n, 0.5) for n in body.shape_names])
        shape_model.linearise(u)
        finalists = [_State.from_registration(start, rig, shape_model)]
        yield Progress(step, total, "starting from the given parameters")
    else:
        shape_model.linearise(u)
        # Successive halving: every hypothesis gets a few steps, the best quarter more.
        fit.anneal(STAGE_ANNEALING["start"])
        states = [_State.initial(rig, shape_model, scan, rotation, pose) for rotation, pose in candidates]
        losses = []
        for state, (_, pose_name) in zip(states, candidates):
            losses.append(fit.run(state, shape_model, CANDIDATE_STEPS[0], ("global", "scale"), coarse=True))
            step += 1
            yield Progress(step, total, f"trying start {step}/{len(candidates)} ({pose_name})", {"loss": losses[-1]})
        refined = []
        for index in np.argsort(losses)[:max(1, len(states) // 4)]:
            refined.append((fit.run(states[index], shape_model, CANDIDATE_STEPS[1], ("global", "scale"), coarse=True), index))
            yield Progress(step, total, "refining the best starts", {"loss": refined[-1][0]})
        finalists = [states[index] for _, index in sorted(refined)[:FINALISTS]]
        coverage = max(fit.coverage(state, shape_model) for state in finalists)
        if coverage < EARLY_COVERAGE:  # no start fits: say so now rather than after the whole fit
            raise RegistrationError(
                f"this does not look like a person: the best of {len(candidates)} starts leaves "
                f"{100 * (1 - coverage):.0f}% of the scan over 5 cm from the body. Check that the scan "
                "holds exactly one person, or give landmarks for a hard pose")
        for state in finalists:  # the scale becomes shape (the body has no free scale)
            state.u = torch.tensor(_height_for_scale(shape_model, body, u, state.take_scale()), dtype=torch.float64)
    # Shape stays at the start's size until the pose is found. Free from the start, under the
    # lenient annealing, it inflated into loose garments ('weight') and traded leg length for
    # torso under a skirt ('proportions'): a minimum the strict stage did not leave.
    stages = {"trunk": (n1, ("global", "trunk")), "limbs": (n2, ("global", "trunk", "limbs")),
              "all": (n3, ("global", "trunk", "limbs") + shape)}

    def run_stage(state: _State, name: str):
        nonlocal step
        count, groups = stages[name]
        fit.anneal(STAGE_ANNEALING[name])
        done, loss = 0, float("inf")
        while done < count:
            chunk = min(10, count - done)
            # Around this state's shape (the finalists alternate), then following the non-linear
            # shape space while it moves.
            if done == 0 or ("shape" in groups and done % 30 == 0):
                shape_model.linearise(state.u.detach().numpy())
            loss = fit.run(state, shape_model, chunk, groups, stage_steps=count if name == "all" else None)
            done += chunk
            step += chunk
            yield Progress(step, total, f"fitting {name}", {"loss": loss})
        return loss

    # Front and back can look alike to a rigid fit (an A-pose is nearly symmetric, a crouch is as
    # deep as it is wide): the finalists each get the trunk and limbs stages, where the pose tells
    # them apart, and the lowest energy goes on. For a crouching scan (bench seed 4) the two
    # trunk-stage energies were within 3% and picked the back once; after limbs: 0.21 vs 0.32
    # (limbs annealed (2, 0.3) then).
    losses = []
    for state in finalists:
        yield from run_stage(state, "trunk")
        losses.append((yield from run_stage(state, "limbs")))
    state = finalists[int(np.argmin(losses))]
    yield from run_stage(state, "all")
    result = _result(body, rig, shape_model, state, scan, scale, notes)
    result.diagnostics["seconds"] = time.perf_counter() - started
    _judge(result, notes)
    for note in notes:
        warnings.warn(note, stacklevel=2)
    return result


# ---------------------------------------------------------------- scan checks and preparation

def _check_scan(vertices: np.ndarray, faces: np.ndarray, units: str, notes: list[str]) -> float:
    """Validates the arrays and returns metres per scan unit."""
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise RegistrationError(f"scan vertices must be an (N, 3) array, got shape {vertices.shape}: "
                                f"re-export or repair the mesh")
    if len(vertices) < 4:
        raise RegistrationError(f"the scan has only {len(vertices)} vertices, too few to register a body to "
                                f"(a scanned person has thousands): re-export or repair the mesh")
    if faces.ndim != 2 or faces.shape[1] != 3 or len(faces) < 4:
        raise RegistrationError(
            f"registration needs a triangle mesh (faces (F, 3)), got faces of shape {faces.shape}; "
            "export a triangle mesh, or reconstruct a surface from a point cloud first")
    if not np.isfinite(vertices).all():
        raise RegistrationError("scan vertices contain NaN or infinite coordinates: re-export or repair the mesh")
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise RegistrationError(f"scan faces index vertices outside 0..{len(vertices) - 1}: "
                                f"re-export or repair the mesh")
    used = vertices[np.unique(faces)]
    if units == "auto":
        try:  # the same rule as every scan loader (core/scan/io.py)
            units = detect_units(vertices, "the scan", faces)
        except ValueError as error:
            raise RegistrationError(str(error)) from error
        if units != "m":
            across = float(robust_extents(used).max())
            notes.append(f"the scan is {across:.4g} units across: read as {units} and scaled to metres"
                         + inches_hint(units, across))
    if units not in UNIT_SCALE:
        raise ValueError(f"units must be 'auto' or one of {list(UNIT_SCALE)}, not {units!r}")
    extent = float(robust_extents(used).max()) * UNIT_SCALE[units]  # a floater far off does not count, as in the loader
    if not PERSON_SIZE[0] <= extent <= PERSON_SIZE[1]:
        # other units that would make it one person's size (an adult in inches reads as a child in cm)
        fitting = [(other, extent / UNIT_SCALE[units] * scale) for other, scale in UNIT_SCALE.items()
                   if other != units and PERSON_SIZE[0] <= extent / UNIT_SCALE[units] * scale <= PERSON_SIZE[1]]
        raise RegistrationError(
            f"the scan is {extent:.3g} m across in {units}: not the size of one standing person "
            f"({PERSON_SIZE[0]}-{PERSON_SIZE[1]} m); check the units"
            + "".join(f" (in {other} it is {size:.3g} m: units='{other}', --units {other})" for other, size in fitting)
            + " or that the file holds one person"
            + (f" (a child under about {PERSON_SIZE[0]} m tall is not registered: give its registered body "
               f"beside the scan)" if extent < PERSON_SIZE[0] else ""))
    return UNIT_SCALE[units]


def _prepare_scan(vertices: np.ndarray, faces: np.ndarray, notes: list[str],
                  rng: np.random.Generator) -> _Scan:
    # The rule of every scan loader: degenerate triangles dropped, and an inside-out scan
    # (clean_scan: the volume of its largest piece; a separate closed piece on its own) turned
    # by its faces, so that the diagnostics' signs agree with the normals of the energy.
    # _check_scan has refused empty meshes and bad indices: what clean_scan can still refuse is
    # all-degenerate.
    try:
        cleaned = clean_scan(Scan(vertices, faces, notes=notes))
    except ValueError as error:
        raise RegistrationError("the scan's triangles have no area (all degenerate): re-export or repair the "
                                "mesh") from error
    vertices, faces = cleaned.vertices, cleaned.faces
    corners = vertices[faces]
    cross = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    area = 0.5 * np.linalg.norm(cross, axis=1)
    # Person-sized pieces apart from each other: several people (registering one would silently
    # drop the others); overlapping ones are one person's body and clothing (_people).
    boxes = [(piece.min(0), piece.max(0)) for piece in large_pieces(vertices, faces)
             if (piece.max(0) - piece.min(0)).max() > 0.6 * PERSON_SIZE[0]]
    people = _people(boxes)
    if people > 1:
        raise RegistrationError(
            f"the scan holds {people} separate person-sized parts: it looks like several people; "
            "crop it to one person before registering")
    closed = bool((edge_face_counts(faces)[1] == 2).all())
    if not closed:
        notes.append("the scan is not closed (holes or a partial scan): best effort, the body is only "
                     "kept inside where the scan has a surface nearby")
    normals = cross / np.maximum(np.linalg.norm(cross, axis=1, keepdims=True), 1e-20)
    count = 40_000  # ~7 mm spacing on a person: point-to-plane distances are then accurate
    picked = rng.choice(len(faces), count, p=area / area.sum())
    r1, r2 = rng.random((2, count))
    flip = r1 + r2 > 1
    r1, r2 = np.where(flip, 1 - r1, r1), np.where(flip, 1 - r2, r2)
    tri = corners[picked]
    points = tri[:, 0] + r1[:, None] * (tri[:, 1] - tri[:, 0]) + r2[:, None] * (tri[:, 2] - tri[:, 0])
    return _Scan(vertices, faces, points, normals[picked], closed)


def _people(boxes: list[tuple[np.ndarray, np.ndarray]]) -> int:
    """How many people the person-sized pieces' bounding boxes (low, high; Z up) are. A piece
    whose box holds another's centre is the same person: a garment, hair or a body part of its own
    (load_scan merges a file's objects, e.g. body + dress) lies on the body, inside its box. So is
    a piece above or below another on one footprint, within STACKED_GAP: a top and trousers of
    their own, or a body cut at the waist by a gap in the scan. A second person stands beside or
    behind, their centre outside the first one's footprint."""
    def holds(box, point, axes=slice(None)) -> bool:
        return bool(((box[0][axes] <= point[axes]) & (point[axes] <= box[1][axes])).all())

    def stacked(a, b) -> bool:
        gap = max(a[0][2], b[0][2]) - min(a[1][2], b[1][2])  # < 0 where they overlap in height
        return gap < STACKED_GAP and (holds(a, (b[0] + b[1]) / 2, slice(2)) or holds(b, (a[0] + a[1]) / 2, slice(2)))

    group = list(range(len(boxes)))
    for i, a in enumerate(boxes):
        for j, b in enumerate(boxes[:i]):
            if holds(a, (b[0] + b[1]) / 2) or holds(b, (a[0] + a[1]) / 2) or stacked(a, b):
                group = [group[j] if g == group[i] else g for g in group]
    return len(set(group))


def _major_bones(body: BodyModel) -> list[int]:
    if body.kind not in MAJOR_BONES:
        raise ValueError(f"registration has no major-bone list for body kind '{body.kind}'; add one "
                         "to core.register.MAJOR_BONES")
    return [body.bone_names.index(name) for name in MAJOR_BONES[body.kind]]


def _landmarks(landmarks, scale: float, body: BodyModel) -> tuple[torch.Tensor, torch.Tensor] | None:
    if not landmarks:
        return None
    ids = np.array([int(i) for i in landmarks], dtype=np.int64)
    if ids.min() < 0 or ids.max() >= body.vertex_count:
        raise ValueError(f"landmark vertex ids must be in 0..{body.vertex_count - 1}")
    points = np.array([landmarks[i] for i in landmarks], dtype=np.float64).reshape(-1, 3) * scale
    return torch.from_numpy(ids), torch.from_numpy(points)


# ---------------------------------------------------------------- body: shape, kinematics


class _ShapeModel:
    """rest(u) linearised around u0 by finite differences of body.rest (any BodyModel)."""

    STEP = 0.02

    def __init__(self, body: BodyModel):
        self.body = body
        self.names = body.shape_names

    def linearise(self, u0: np.ndarray) -> None:
        u0 = np.clip(np.asarray(u0, dtype=np.float64), 0.0, 1.0)
        base = self.body.rest(dict(zip(self.names, u0)))
        self.u0 = torch.from_numpy(u0)
        self.v0 = torch.from_numpy(base.vertices)
        self.m0 = torch.from_numpy(base.bone_matrices)
        dv, dm = [], []
        for i in range(len(self.names)):
            h = self.STEP if u0[i] + self.STEP <= 1.0 else -self.STEP
            moved = u0.copy()
            moved[i] += h
            rest = self.body.rest(dict(zip(self.names, moved)))
            dv.append((rest.vertices - base.vertices) / h)
            dm.append((rest.bone_matrices - base.bone_matrices) / h)
        self.dv = torch.from_numpy(np.array(dv)).reshape(len(self.names), -1, 3)
        self.dm = torch.from_numpy(np.array(dm)).reshape(len(self.names), -1, 4, 4)

    def __call__(self, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        delta = u - self.u0
        return self.v0 + torch.einsum("s,smc->mc", delta, self.dv), self.m0 + torch.einsum("s,sjab->jab", delta, self.dm)


class _Rig:
    """Differentiable FK + dense LBS for the registration's free bones (others keep `fixed`)."""

    def __init__(self, body: BodyModel, bones: list[int]):
        self.body = body
        self.bones = torch.tensor(bones)
        self.parents = body.bone_parents
        self.weights = torch.from_numpy(body.dense_skin_weights())  # (M, J)
        self.skin = np.unique(body.query_faces())  # vertices of the outer surface
        self.fixed = torch.eye(3, dtype=torch.float64).repeat(len(body.bone_names), 1, 1)
        self.limits = torch.tensor([_angle_limit(body.bone_names[b]) for b in bones], dtype=torch.float64)

        # Bones grouped by depth: FK is one batched product per level instead of one per bone.
        depth = np.zeros(len(self.parents), dtype=np.int64)
        for bone, parent in enumerate(self.parents):
            depth[bone] = 0 if parent < 0 else depth[parent] + 1
        self.levels = [torch.from_numpy(np.flatnonzero(depth == d)) for d in range(depth.max() + 1)]
        self.level_parents = [torch.from_numpy(self.parents[level.numpy()]) for level in self.levels]
        self.has_parent = torch.from_numpy(self.parents >= 0)
        self.parent_index = torch.from_numpy(np.maximum(self.parents, 0))

    def pose(self, rest_v: torch.Tensor, rest_m: torch.Tensor, rotvecs: torch.Tensor,
             rotation: torch.Tensor, translation: torch.Tensor, scale: torch.Tensor | float = 1.0):
        """Posed vertices (M, 3) and bone heads (J, 3) after the global similarity."""
        local = self.fixed.clone()
        local[self.bones] = axis_angle_to_matrix(rotvecs) @ self.fixed[self.bones]
        inverse = torch.linalg.inv(rest_m)
        # K_c = inv(P_p) P_c (P_c for roots), then W_c = W_p K_c D_c with D_c = [local | 0].
        offsets = torch.where(self.has_parent[:, None, None], inverse[self.parent_index] @ rest_m, rest_m)
        frames = torch.cat([torch.cat([offsets[:, :3, :3] @ local, offsets[:, :3, 3:]], 2), offsets[:, 3:]], 1)
        world = frames.clone()
        for level, parents in zip(self.levels[1:], self.level_parents[1:]):
            world[level] = world[parents] @ frames[level]
        skinning = (world @ inverse)[:, :3, :].reshape(-1, 12)
        blended = (self.weights @ skinning).reshape(-1, 3, 4)
        vertices = (blended[:, :, :3] @ rest_v[:, :, None])[..., 0] + blended[:, :, 3]
        to_world = rotation * scale
        return vertices @ to_world.T + translation, world[:, :3, 3] @ to_world.T + translation


def _angle_limit(bone: str) -> float:
    for prefix, limit in ANGLE_LIMITS:
        if bone.startswith(prefix):
            return limit
    return 0.5


@dataclass
class _State:
    """The free parameters. Global similarity x -> s R x + t applied after FK (equivalent to a
    root bone transform once s is folded into the shape)."""

    root: torch.Tensor  # (3,) global axis-angle
    translation: torch.Tensor  # (3,)
    log_scale: torch.Tensor  # ()
    rotvecs: torch.Tensor  # (B, 3) major bones, local frames
    u: torch.Tensor  # (S,) shape parameters
    log_scale0: float = 0.0  # the size estimate the scale prior holds log_scale near

    @staticmethod
    def initial(rig: _Rig, shape_model: _ShapeModel, scan: _Scan, rotation: np.ndarray, pose: str) -> "_State":
        rotvecs = torch.zeros(len(rig.bones), 3, dtype=torch.float64)
        if pose == "tpose":
            rotvecs = _tpose_rotvecs(rig, shape_model)
        rest_v, rest_m = shape_model(shape_model.u0)
        root = torch.from_numpy(_matrix_to_rotvec(rotation))
        with torch.no_grad():
            posed = rig.pose(rest_v, rest_m, rotvecs, torch.eye(3, dtype=torch.float64), torch.zeros(3))[0].numpy()
        # The size (height, or arm span in a T-pose) compares like with like in every hypothesis,
        # where the extent along a wrong 'up' would shrink the body to fit inside the torso.
        scan_size = max(np.ptp(scan.points @ rotation[:, 0]), np.ptp(scan.points @ rotation[:, 2]))
        body_size = max(np.ptp(posed[:, 0]), np.ptp(posed[:, 2]))
        log_scale = math.log((scan_size - 0.02) / body_size)  # hair and shoes add ~2 cm
        # Bounding-box centres (in the hypothesis' axes) meet: vertex means lean to the dense hands and face.
        in_axes = scan.points @ rotation
        scan_mid = rotation @ (in_axes.min(0) + in_axes.max(0)) / 2
        centre = scan_mid - math.exp(log_scale) * rotation @ (posed.min(0) + posed.max(0)) / 2
        return _State(root, torch.from_numpy(centre), torch.tensor(log_scale, dtype=torch.float64),
                      rotvecs, shape_model.u0.clone(), log_scale)

    @staticmethod
    def from_registration(start: Registration, rig: _Rig, shape_model: _ShapeModel) -> "_State":
        body = rig.body
        if start.body_kind != body.kind or start.rotations.shape != (len(body.bone_names), 3, 3):
            raise ValueError(f"init_params are for a '{start.body_kind}' body with {len(start.rotations)} "
                             f"bones, not this {body.kind} body")
        rest_m = shape_model.m0.numpy()
        # The root's local pose D_0 as a global transform G = P_0 D_0 inv(P_0).
        local = np.eye(4)
        local[:3, :3], local[:3, 3] = start.rotations[0], start.translations[0]
        glob = rest_m[0] @ local @ np.linalg.inv(rest_m[0])
        rig.fixed = torch.from_numpy(np.array(start.rotations, dtype=np.float64))
        rig.fixed[0] = torch.eye(3, dtype=torch.float64)
        return _State(torch.from_numpy(_matrix_to_rotvec(glob[:3, :3])),
                      torch.from_numpy(glob[:3, 3]),
                      torch.tensor(0.0, dtype=torch.float64),
                      torch.zeros(len(rig.bones), 3, dtype=torch.float64), shape_model.u0.clone())

    def take_scale(self) -> float:
        scale = float(self.log_scale.detach().exp())
        self.log_scale = torch.tensor(0.0, dtype=torch.float64)
        self.log_scale0 = 0.0
        return scale


def _matrix_to_rotvec(matrix: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(matrix).as_rotvec()


def tpose_rotations(body: BodyModel, rest: RestPose) -> np.ndarray:
    """(J, 3, 3) local rotations that turn the upper arms from the rest pose to horizontal."""
    rotations = np.repeat(np.eye(3)[None], len(body.bone_names), axis=0)
    for bone, name in enumerate(body.bone_names):
        if name.startswith("upperarm01"):
            frame = rest.bone_matrices[bone, :3, :3]
            rotations[bone] = bone_turn(frame, [np.sign(frame[0, 1]), 0.0, 0.0])  # out to its own side
    return rotations


def _tpose_rotvecs(rig: _Rig, shape_model: _ShapeModel) -> torch.Tensor:
    rest = RestPose(shape_model.v0.numpy(), shape_model.m0.numpy(), np.ones(len(rig.parents)))
    rotations = tpose_rotations(rig.body, rest)[rig.bones.numpy()]
    return torch.from_numpy(np.array([_matrix_to_rotvec(r) for r in rotations]))


def _height_for_scale(shape_model: _ShapeModel, body: BodyModel, u: np.ndarray, scale: float) -> np.ndarray:
    """Shape parameters whose rest height is `scale` times the current one. 'height' moves first;
    a height beyond its range (a 2.2 m adult needs 'age' too: 'height' alone reaches 2.14 m at
    mean age) goes to the parameters still free, in proportion to their effect on height (the
    smallest change of the shape prior). Chord steps with slopes at the linearisation point,
    each checked on the exact body."""
    if "height" not in body.shape_names:
        return u
    names = body.shape_names
    exact = lambda p: float(np.ptp(body.rest(dict(zip(names, p))).vertices[:, 2]))
    now = float(np.ptp(shape_model.v0.numpy()[:, 2]))
    slopes = np.array([float(np.ptp((shape_model.v0 + shape_model.dv[i] * 0.1).numpy()[:, 2])) - now
                       for i in range(len(names))]) / 0.1
    target, u, height = scale * now, u.copy(), now
    for _ in range(HEIGHT_SOLVE_STEPS):
        gap = target - height
        if abs(gap) < 0.002:
            break
        # A parameter is free if moving it towards the target keeps it inside [0, 1].
        rising = np.sign(gap) * slopes > 0
        free = np.where(rising, u < 1.0, u > 0.0) & (np.abs(slopes) > 0.01)
        first = names.index("height")
        direction = np.zeros_like(u)
        if free[first]:
            direction[first] = slopes[first]
        else:
            direction[free] = slopes[free]
        if not direction.any():
            break
        u = np.clip(u + direction * gap / (direction @ slopes), 0.0, 1.0)
        height = exact(u)
    return u


# ---------------------------------------------------------------- candidates and energy


def _candidates(scan: _Scan, options: RegisterOptions) -> list[tuple[np.ndarray, str]]:
    """(global rotation, start pose) hypotheses from the scan's principal axes: up is one of the
    two longest axes (a T-pose is as wide as it is tall), the front is along the shortest."""
    if options.init_pose == "params":
        return []
    centred = scan.points - scan.points.mean(0)
    _, _, axes = np.linalg.svd(centred[::4], full_matrices=False)
    rotations = []
    for up in (axes[0], -axes[0], axes[1], -axes[1]):
        for front in (axes[2], -axes[2]):
            # Body frame: X lateral, -Y front, Z up.
            y = -front
            x = np.cross(y, up)
            rotations.append(np.stack([x, y, up], axis=1))
    poses = ("apose", "tpose") if options.init_pose == "auto" else (options.init_pose,)
    return [(rotation, pose) for rotation in rotations for pose in poses]


class _Fit:
    def __init__(self, scan: _Scan, rig: _Rig, options: RegisterOptions, landmarks):
        from scipy.spatial import cKDTree

        self.scan, self.rig, self.options, self.landmarks = scan, rig, options, landmarks
        self.scan_tree = cKDTree(scan.points)
        self.rng = np.random.default_rng(options.seed)
        self.faces = torch.from_numpy(rig.body.query_faces())
        self.skin = torch.from_numpy(rig.skin)
        self.coarse_skin = self.skin[::5]  # candidates only need the rough shape
        self._stage = None
        self.anneal((1.0, 1.0))

    def anneal(self, factors: tuple[float, float]) -> None:
        self.cover_scale = self.options.cover_scale * factors[0]
        self.w_inside = self.options.w_inside * factors[1]

    def run(self, state: _State, shape_model: _ShapeModel, steps: int, groups: tuple[str, ...],
            coarse: bool = False, stage_steps: int | None = None) -> float:
        """`steps` Adam steps on the groups' parameters; consecutive calls with the same state,
        groups and `stage_steps` continue one stage (same optimiser moments). With `stage_steps`,
        the stage's length, its rates settle over its last SETTLE share (without shape, the last
        stage frees the groups of the stage before it, and must still start its own schedule)."""
        key = (id(state), id(state.log_scale), groups, coarse, stage_steps)
        if key != self._stage:
            params = {"global": [state.root, state.translation], "scale": [state.log_scale],
                      "trunk": [state.rotvecs], "limbs": [state.rotvecs], "shape": [state.u]}
            free = list({id(p): p for g in groups for p in params[g]}.values())
            for p in (state.root, state.translation, state.log_scale, state.rotvecs, state.u):
                p.requires_grad_(any(p is q for q in free))
            rates = {id(state.root): 0.01, id(state.translation): 0.005, id(state.log_scale): 0.01,
                     id(state.rotvecs): 0.02, id(state.u): 0.01}
            self._optimiser = torch.optim.Adam([{"params": [p], "lr": rates[id(p)]} for p in free])
            # Warm-up: Adam's first steps move every parameter by ~lr whatever its gradient (the
            # candidates' few global parameters need no such care).
            warm = 1 if coarse else 10

            def rate_factor(k: int) -> float:
                warm_up = min(1.0, (k + 1) / warm)
                if not stage_steps:
                    return warm_up
                # A cosine decay to 5 %: at constant rates the last stage's random samples kept
                # it moving, and where the last step left it depended on the host's float rounding.
                settled = min(1.0, max(0.0, (k - (1 - SETTLE) * stage_steps) / (SETTLE * stage_steps)))
                return warm_up * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * settled)))
            self._schedule = torch.optim.lr_scheduler.LambdaLR(self._optimiser, rate_factor)
            self._stage = key
        loss_value = 0.0
        for _ in range(steps):
            self._optimiser.zero_grad()
            loss = self.energy(state, shape_model, "limbs" not in groups, coarse)
            loss.backward()
            self._optimiser.step()
            self._schedule.step()
            loss_value = float(loss.detach())
            with torch.no_grad():
                state.u.clamp_(0.0, 1.0)
        return loss_value

    def coverage(self, state: _State, shape_model: _ShapeModel) -> float:
        """Fraction of scan samples within 5 cm of the (coarse) body."""
        from scipy.spatial import cKDTree

        with torch.no_grad():
            rest_v, rest_m = shape_model(state.u)
            rotation = axis_angle_to_matrix(state.root[None])[0]
            vertices, _ = self.rig.pose(rest_v, rest_m, state.rotvecs, rotation, state.translation, state.log_scale.exp())
        distance, _ = cKDTree(vertices[self.skin].numpy()).query(self.scan.points[::10], distance_upper_bound=0.05)
        return float(np.isfinite(distance).mean())

    def energy(self, state: _State, shape_model: _ShapeModel, trunk_only: bool, coarse: bool) -> torch.Tensor:
        from scipy.spatial import cKDTree

        o = self.options
        rest_v, rest_m = shape_model(state.u)
        rotvecs = state.rotvecs
        if trunk_only:  # limbs stay at their start while the trunk and global transform settle
            mask = torch.tensor([not _is_limb(self.rig.body.bone_names[b]) for b in self.rig.bones.tolist()])
            rotvecs = torch.where(mask[:, None], rotvecs, rotvecs.detach())
        rotation = axis_angle_to_matrix(state.root[None])[0]
        vertices, _ = self.rig.pose(rest_v, rest_m, rotvecs, rotation, state.translation, state.log_scale.exp())
        ids = self.coarse_skin if coarse else self.skin
        skin = vertices[ids]
        normals = _vertex_normals(vertices.detach(), self.faces)[ids]
        # Scan -> body coverage (point-to-plane on the nearest body vertex, robust). Samples
        # beyond FAR count as fully robust-saturated (1) without a gradient, like in GM itself.
        count = o.scan_samples // 4 if coarse else o.scan_samples
        samples = self.scan.points[self.rng.integers(len(self.scan.points), size=count)]
        distance, nearest = cKDTree(skin.detach().numpy()).query(samples, distance_upper_bound=FAR, workers=2)
        found = torch.from_numpy(np.isfinite(distance))
        offset = torch.from_numpy(samples)[found] - skin[torch.from_numpy(nearest)[found]]
        normal = (offset * normals[torch.from_numpy(nearest)[found]]).sum(1)
        e2 = normal ** 2 + 0.1 * (offset ** 2).sum(1)
        cover = ((e2 / (e2 + self.cover_scale ** 2)).sum() + (count - len(e2))) / count
        # Body -> scan: inside (one-sided) and a weak attraction.
        distance, index = self.scan_tree.query(skin.detach().numpy(), distance_upper_bound=o.inside_reach, workers=2)
        near = torch.from_numpy(np.isfinite(distance))
        index = torch.from_numpy(np.minimum(index, len(self.scan.points) - 1))
        to_scan = skin - torch.from_numpy(self.scan.points)[index]
        signed = (to_scan * torch.from_numpy(self.scan.normals)[index]).sum(1)
        outside = torch.relu(signed[near] + 0.002) / o.inside_scale
        # Pseudo-Huber: quadratic near the surface, linear far out (a bad start is not drowned in it).
        inside = (torch.sqrt(1 + outside ** 2) - 1).mean() if near.any() else signed.sum() * 0
        a2 = (to_scan[near] ** 2).sum(1)
        attach = (a2 / (a2 + 0.02 ** 2)).mean() if near.any() else signed.sum() * 0
        # The priors see the same (partly frozen) rotations: Adam would move frozen limbs at full
        # rate on the prior's gradient alone, however small.
        angles = rotvecs.norm(dim=1)
        pose = (rotvecs ** 2).sum(1).mean()
        limit = (torch.relu(angles - self.rig.limits) ** 2).sum()
        shape = ((state.u - 0.5) ** 2).sum()
        size = ((state.log_scale - state.log_scale0) / 0.15) ** 2
        energy = (o.w_cover * cover + self.w_inside * inside + o.w_attach * attach + o.w_pose * pose
                  + o.w_limit * limit + o.w_shape * (shape + size))
        if self.landmarks is not None:
            ids, points = self.landmarks
            energy = energy + o.w_landmark * (((vertices[ids] - points) / 0.01) ** 2).sum(1).mean()
        return energy


def _is_limb(bone: str) -> bool:
    return bone.startswith(("upperarm", "lowerarm", "wrist", "upperleg", "lowerleg", "foot"))


def _vertex_normals(vertices: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    corners = vertices[faces]
    cross = torch.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0], dim=1)
    normals = torch.zeros_like(vertices).index_add_(0, faces.reshape(-1), cross.repeat_interleave(3, 0))
    return normals / normals.norm(dim=1, keepdim=True).clamp_min(1e-12)


# ---------------------------------------------------------------- result and judgement


def _result(body: BodyModel, rig: _Rig, shape_model: _ShapeModel, state: _State, scan: _Scan,
            scale: float, notes: list[str]) -> Registration:
    import igl

    u = state.u.detach().numpy().clip(0.0, 1.0)
    shape = {name: float(v) for name, v in zip(body.shape_names, u)}
    rest = body.rest(shape)
    rotations = rig.fixed.numpy().copy()
    rotations[rig.bones.numpy()] = (axis_angle_to_matrix(state.rotvecs.detach()) @ rig.fixed[rig.bones]).numpy()
    # The global similarity (scale folded into the shape) as the root's local pose.
    glob = np.eye(4)
    glob[:3, :3] = axis_angle_to_matrix(state.root.detach()[None])[0].numpy()
    glob[:3, 3] = state.translation.detach().numpy()
    root_local = np.linalg.inv(rest.bone_matrices[0]) @ glob @ rest.bone_matrices[0]
    rotations[0] = root_local[:3, :3]
    translations = np.zeros((len(body.bone_names), 3))
    translations[0] = root_local[:3, 3]
    vertices, joints = _posed(body, rest, rotations, translations)
    # Diagnostics with exact distances: scan samples -> body, body skin -> scan (winding sign).
    faces = body.query_faces()
    to_body = np.sqrt(igl.point_mesh_squared_distance(scan.points[::4], vertices, faces)[0])
    sign_type = (igl.SIGNED_DISTANCE_TYPE_FAST_WINDING_NUMBER if scan.closed
                 else igl.SIGNED_DISTANCE_TYPE_PSEUDONORMAL)
    # Relative to the scan's centre: far from the origin libigl's winding-number signs go wrong (at
    # UTM coordinates over 70 % of a well-fitted body read as outside the scan).
    centre = 0.5 * (scan.vertices.min(0) + scan.vertices.max(0))
    signed = igl.signed_distance(vertices[rig.skin] - centre, scan.vertices - centre, scan.faces, sign_type)[0]
    diagnostics = {
        "mean_scan_to_body_m": float(to_body.mean()),
        "coverage_5cm": float((to_body < 0.05).mean()),
        "inside_fraction": float((signed <= 0.003).mean()),
        "max_outside_m": float(max(signed.max(), 0.0)),
        "body_near_scan_5cm": float((np.abs(signed) < 0.05).mean()),
    }
    up = glob[:3, 2]
    axis = int(np.abs(up).argmax())
    if axis != 2 or up[axis] < 0:
        notes.append(f"the scan's up axis is {'+' if up[axis] > 0 else '-'}{'XYZ'[axis]}, not +Z: the body "
                     "was registered in the scan's own frame (root rotated). If the file's up axis is "
                     "not the one it was read with, register again with the other --up (y or z) to "
                     "work upright in Blender")
    return Registration(body.kind, shape, rotations, translations, vertices, joints, scale, diagnostics, notes)


def _posed(body: BodyModel, rest: RestPose, rotations: np.ndarray, translations: np.ndarray):
    """Posed vertices (M, 3) and bone heads (J, 3) through the body's own FK + LBS."""
    vertices = body.pose(rest, rotations[None], translations[None])[0].numpy()
    local = torch.eye(4, dtype=torch.float64).repeat(1, len(body.bone_names), 1, 1)
    local[0, :, :3, :3] = torch.from_numpy(rotations)
    local[0, :, :3, 3] = torch.from_numpy(translations)
    return vertices, body.posed_bone_matrices(rest, local)[0, :, :3, 3].numpy()


def _judge(result: Registration, notes: list[str]) -> None:
    """Refuses registrations that cannot be right; warns about doubtful ones."""
    d = result.diagnostics
    if d["coverage_5cm"] < 0.6:
        raise RegistrationError(
            f"this does not look like one person: only {100 * d['coverage_5cm']:.0f}% of the scan lies "
            f"within 5 cm of the best-fitting body (mean distance {100 * d['mean_scan_to_body_m']:.1f} cm). "
            "Check that the scan holds exactly one person, or give landmarks for a hard pose")
    if d["coverage_5cm"] < 0.85:
        notes.append(f"{100 * (1 - d['coverage_5cm']):.0f}% of the scan is over 5 cm from the body "
                     "(very loose garments, props or a doubtful fit): check the result")
    if d["inside_fraction"] < 0.9:
        notes.append(f"{100 * (1 - d['inside_fraction']):.0f}% of the body pokes out of the scan: "
                     "check the result or give landmarks")
    # Bench scans (skirts, jackets): 97-100 % of the registered body; their front halves: 79-89 %.
    if d["body_near_scan_5cm"] < 0.9:
        notes.append(f"{100 * (1 - d['body_near_scan_5cm']):.0f}% of the body is over 5 cm from the scan "
                     "(a partial scan, or garments far from the body): there its pose and shape come from "
                     "the body model's priors and may be several cm off")
