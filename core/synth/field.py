"""The clothed subject as an implicit surface, meshed with marching cubes.

f(x) = min( d_body(x) - max_layers(offset_layer(x)),  volume_layers(x) )

d_body is the signed distance to the posed body (warp BVH, pseudo-normal sign: the skin is closed;
by winding number where that reads a point deeper than FOLD_CHECK_DEPTH); each offset layer
pushes the surface out by its thickness where its mask covers the closest body point; volumes
(skirts, hair) are analytic shapes in a bone's rest frame. The field is negative on the body
(every layer is at least SKIN_OFFSET out); the meshed scan holds the body up to the meshing
and decimation error (a few body vertices on hands, arms and head end up to ~3 mm outside at the
default spacing). Marching cubes of a field that
is positive on the grid border gives a closed, manifold mesh. The grid is refined only in a
narrow band around the surface (coarse-to-fine), which keeps distance queries to ~15% of the
fine grid.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..body.base import BodyModel, RestPose
from ..scan.distance import MeshQuery, interpolate
from ..synth.outfit import PART, RAMP, SKIN_EXTRA, Garment, Landmarks, Subject


def _ramp(x: np.ndarray) -> np.ndarray:
    return np.clip(0.5 + x / RAMP, 0.0, 1.0)


def _folds(garment: Garment, p: np.ndarray) -> np.ndarray:
    """Low-frequency folds in [-1, 1], fixed to the rest-pose body."""
    directions = np.asarray(garment.params["directions"])
    phases = np.asarray(garment.params["phases"])
    return np.mean(np.sin(p @ directions.T * 22.0 + phases), axis=1)


def offset_mask(garment: Garment, attrs: np.ndarray, marks: Landmarks) -> np.ndarray:
    """How much (0..1) the garment covers each closest body point."""
    p, w, t = attrs[:, :3], attrs[:, 3:10], attrs[:, 10]
    x, y, z = p.T
    trunk = w[:, PART["torso"]] + w[:, PART["hips"]]
    arms, legs, head = w[:, PART["arms"]], w[:, PART["legs"]], w[:, PART["head"]]
    front = _ramp(marks.head_centre[1] - 0.02 - y)
    params = garment.params
    name = garment.name
    if name == "skin":  # scaled by the thickness: 1 + the part's extra offset in units of it
        extra = sum(w[:, PART[part]] * amount for part, amount in SKIN_EXTRA.items())
        return 1.0 + extra / garment.thickness
    if name == "top":
        body = trunk * _ramp(z - (marks.waist_z + params["hem"]))
        if params["vneck"]:
            body = body * (1 - _ramp(z - (marks.neck_z - 0.13 + 1.5 * np.abs(x))) * front)
        return body + arms * _ramp((params["sleeve"] - t) * 0.5)
    if name in ("trousers", "shorts"):
        return trunk * _ramp(marks.waist_z - z) + legs * _ramp((params["length"] - t) * 0.5)
    if name == "skirt":  # the waistband and the legs under the skirt, in the skirt's cloth
        hem = marks.waist_z - params["length"]
        return trunk * _ramp(marks.waist_z - z) + legs * _ramp(z - hem)
    if name == "jacket":
        body = trunk * _ramp(z - (marks.waist_z + params["hem"]))
        if params["open"] > 0:
            body = body * (1 - _ramp(params["open"] - np.abs(x)) * front)
        collar = head * _ramp(marks.neck_z + 0.05 - z) if params["collar"] else 0.0
        return body + arms * _ramp((0.97 - t) * 0.5) + collar
    if name == "hair":
        frontness = np.clip((marks.head_centre[1] - y) / 0.06, 0.0, 1.0)
        hairline = marks.neck_z + 0.08 + (marks.eye_z + 0.045 - marks.neck_z - 0.08) * frontness
        return head * _ramp(z - hairline)
    if name == "shoes":
        return w[:, PART["feet"]] + legs * _ramp((t - 0.95) * 0.5)
    if name.startswith("hair_"):
        return np.zeros(len(p))
    raise ValueError(f"No mask for garment '{name}'")


def volume_field(garment: Garment, q: np.ndarray, marks: Landmarks) -> np.ndarray:
    """Approximate signed distance of a volume garment, q in its bone's rest frame."""
    x, y, z = q.T
    params = garment.params
    if garment.name == "skirt":
        top, hem = marks.waist_z, marks.waist_z - params["length"]
        slabs = marks.slabs
        # Wide enough for everything above each height, then flared: it hangs, it does not follow legs.
        below = np.where((slabs <= top)[:, None], marks.slab_radii, 0.0)
        needed = np.maximum.accumulate(below[::-1], axis=0)[::-1] + 0.012
        kernel = np.ones(7) / 7  # smooth the 2 cm slab steps away
        needed = np.stack([np.convolve(np.pad(c, 3, mode="edge"), kernel, "valid") for c in needed.T], 1)
        flare = params["flare"] * np.clip(top - slabs, 0.0, None)[:, None]
        radii = needed + flare
        a = np.interp(z, slabs, radii[:, 0])
        b = np.interp(z, slabs, radii[:, 1])
        cx = np.interp(z, slabs, marks.slab_centre[:, 0])
        cy = np.interp(z, slabs, marks.slab_centre[:, 1])
        r = np.sqrt(((x - cx) / a) ** 2 + ((y - cy) / b) ** 2)
        return np.maximum.reduce([(r - 1.0) * np.minimum(a, b), z - top, hem - z])
    if garment.name in ("hair_long", "hair_bun"):
        centre, radii = marks.head_centre.copy(), marks.head_radii + params["volume"]
        if garment.name == "hair_long":
            centre = centre + np.array([0.0, 0.015, -params["length"] / 2])
            radii = radii + np.array([0.0, 0.0, params["length"] / 2])
        else:
            centre = centre + np.array([0.0, marks.head_radii[1] + 0.01, 0.03])
            radii = np.full(3, 0.035 + params["volume"])
        d = q - centre
        ellipsoid = (np.linalg.norm(d / radii, axis=1) - 1.0) * radii.min()
        face = np.maximum(y - (marks.head_centre[1] - 0.01), z - (marks.eye_z + 0.05))
        return np.maximum(ellipsoid, -face)  # the face stays uncovered
    raise ValueError(f"No volume for garment '{garment.name}'")


VOLUME_BONES = {"skirt": "root", "hair_long": "head", "hair_bun": "head"}
# Where the skinned body folds onto itself (bent elbows) the pseudo-normal sign is wrong for some
# points outside it, 6-8 cm away: they read as inside and grew fins of cloth. Points read deeper
# than this are signed again by winding number (a limb is thinner; inside the torso it agrees).
FOLD_CHECK_DEPTH = 0.03


@dataclass
class PosedSubject:
    """A subject in one pose: what the field needs."""

    subject: Subject
    vertices: np.ndarray  # (M, 3) posed body
    faces: np.ndarray
    attrs: np.ndarray  # (M, 11) rest-pose body coordinates
    marks: Landmarks
    to_rest: dict[str, np.ndarray]  # bone -> 4x4 posed-to-rest transform

    def __post_init__(self) -> None:
        self._query = MeshQuery(self.vertices, self.faces)

    def evaluate(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Field value, winning garment index and pattern coordinates (rest frame) per point."""
        hit = self._query.closest(points, sign="normal")
        deep = np.flatnonzero(hit.distance < -FOLD_CHECK_DEPTH)
        if len(deep):
            hit.distance[deep] = np.abs(hit.distance[deep]) * self._query.winding_sign(points[deep])
        attrs = interpolate(self.attrs, self.faces, hit)
        garments = self.subject.garments
        offsets = np.full((len(points), len(garments)), -np.inf)
        for index, garment in enumerate(garments):
            if garment.kind == "offset" or garment.name == "skirt":
                thickness = garment.thickness if garment.kind == "offset" else 0.004
                mask = offset_mask(garment, attrs, self.marks)
                bump = thickness + garment.wrinkle * _folds(garment, attrs[:, :3])
                offsets[:, index] = np.where(mask > 0, mask * bump, -np.inf)
        # Skin everywhere (its mask is never 0), also where masks of other garments end.
        layer = offsets.argmax(axis=1)
        value = hit.distance - offsets[np.arange(len(points)), layer]
        coords = attrs[:, :3].copy()
        for index, garment in enumerate(garments):
            if garment.kind != "volume":
                continue
            transform = self.to_rest[VOLUME_BONES[garment.name]]
            local = points @ transform[:3, :3].T + transform[:3, 3]
            volume = volume_field(garment, local, self.marks)
            wins = volume < value
            value = np.where(wins, volume, value)
            layer = np.where(wins, index, layer)
            coords[wins] = local[wins]
        return value, layer, coords

    def bounds(self, margin: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
        low, high = self.vertices.min(0) - margin, self.vertices.max(0) + margin
        for garment in self.subject.garments:
            if garment.kind != "volume":
                continue
            transform = np.linalg.inv(self.to_rest[VOLUME_BONES[garment.name]])
            # Rest-frame box that holds the volume: the skirt's hem circle or the hair volume.
            if garment.name == "skirt":
                reach = self.marks.slab_radii.max() + garment.params["flare"] * garment.params["length"] + 0.05
                z0, z1 = self.marks.waist_z - garment.params["length"], self.marks.waist_z
                centre = np.array([0.0, 0.0, 0.0])
            else:
                reach = self.marks.head_radii.max() + 0.1
                z0, z1 = self.marks.head_centre[2] - 0.35, self.marks.head_top + 0.05
                centre = self.marks.head_centre * np.array([1, 1, 0])
            corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (z0, z1)])
            corners[:, :2] = corners[:, :2] * reach + centre[:2]
            posed = corners @ transform[:3, :3].T + transform[:3, 3]
            low, high = np.minimum(low, posed.min(0)), np.maximum(high, posed.max(0))
        return low, high


def pose_subject(body: BodyModel, rest: RestPose, subject: Subject, attrs: np.ndarray,
                 marks: Landmarks, rotations: np.ndarray) -> PosedSubject:
    import torch

    rotations_t = torch.as_tensor(rotations, dtype=torch.float64)[None]
    vertices = body.pose(rest, rotations_t)[0].numpy()
    local = torch.eye(4, dtype=torch.float64).repeat(1, len(body.bone_names), 1, 1)
    local[..., :3, :3] = rotations_t
    posed = body.posed_bone_matrices(rest, local)[0].numpy()
    to_rest = {}
    for bone in set(VOLUME_BONES.values()):
        index = body.bone_names.index(bone)
        to_rest[bone] = rest.bone_matrices[index] @ np.linalg.inv(posed[index])
    # The skin only (no eyeballs inside it): one closed surface, so the pseudo-normal sign is exact.
    return PosedSubject(subject, vertices, body.query_faces(), attrs, marks, to_rest)



def _upsample(values: np.ndarray) -> np.ndarray:
    """Trilinear x2 refinement of a grid of n points per axis to 2n-1."""
    for axis in range(3):
        shape = list(values.shape)
        shape[axis] = 2 * shape[axis] - 1
        fine = np.empty(shape)
        even = [slice(None)] * 3
        odd = [slice(None)] * 3
        even[axis], odd[axis] = slice(0, None, 2), slice(1, None, 2)
        fine[tuple(even)] = values
        a = np.take(values, np.arange(values.shape[axis] - 1), axis=axis)
        b = np.take(values, np.arange(1, values.shape[axis]), axis=axis)
        fine[tuple(odd)] = 0.5 * (a + b)
        values = fine
    return values


def sample_grid(posed: PosedSubject, spacing: float, levels: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """Field on a regular grid of `spacing` (returns values, grid origin). Exact values within
    a narrow band of the surface, trilinear estimates (right sign) elsewhere."""
    low, high = posed.bounds()
    coarse = spacing * 2 ** (levels - 1)
    counts = np.ceil((high - low) / coarse).astype(int) + 1
    axes = [low[i] + coarse * np.arange(counts[i]) for i in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    values = posed.evaluate(grid)[0].reshape(counts)
    step = coarse
    for _ in range(levels - 1):
        values = _upsample(values)
        step /= 2
        # Trilinear estimates from the previous level are off by < ~1.7 cells where |grad f| ~ 1;
        # three cells also covers the steeper garment edges.
        band = np.flatnonzero(np.abs(values.ravel()) < 3.0 * step)
        index = np.stack(np.unravel_index(band, values.shape), axis=1)
        flat = values.ravel()
        flat[band] = posed.evaluate(low + index * step)[0]
        values = flat.reshape(values.shape)
    # A closed surface needs an outside border.
    values[[0, -1], :, :] = values[:, [0, -1], :] = values[:, :, [0, -1]] = np.abs(values).max()
    return values, low
