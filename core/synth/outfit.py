"""Subjects and outfits of the synthetic generator: phenotype, skin tone and garment layers.

A garment is either an *offset layer* (the body surface pushed out by a thickness wherever the
garment's mask covers it: tops, sleeves, trousers, shorts, jackets, collars, short hair, shoes)
or a *volume* attached to a bone (a skirt/dress frustum on the pelvis, a hair volume on the head)
that does not follow the limbs inside it. Masks are functions of body coordinates taken in the
rest pose (rest position, body part, position along a limb), so the same outfit sits the same way
in every pose and its printed patterns stay put on the cloth.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..body.base import FINE_PARTS, BodyModel, RestPose

PART = {name: index for index, name in enumerate(FINE_PARTS)}
SKIN_OFFSET = 0.0015  # exposed skin sits 1.5 mm out, so the body is inside the field's surface
# Fingers and ears are thinner than the marching-cubes grid; more offset there keeps them inside
# the scan (scanners fuse fingers the same way).
SKIN_EXTRA = {"hands": 0.003, "head": 0.001}
RAMP = 0.006  # width (m, or limb fraction x 0.5 m) over which a garment edge goes from 0 to 1

# Fitzpatrick-like range of skin albedos, light to deep (sRGB 0..1).
SKIN_TONES = np.array([
    [0.96, 0.80, 0.69], [0.92, 0.74, 0.60], [0.87, 0.66, 0.52], [0.78, 0.57, 0.43],
    [0.67, 0.47, 0.34], [0.55, 0.37, 0.26], [0.43, 0.29, 0.20], [0.32, 0.21, 0.15],
])
HAIR_COLOURS = np.array([
    [0.08, 0.06, 0.05], [0.22, 0.14, 0.08], [0.42, 0.28, 0.16], [0.72, 0.58, 0.36], [0.55, 0.20, 0.10],
    [0.60, 0.60, 0.58],
])
CLOTH_COLOURS = np.array([
    [0.10, 0.12, 0.25], [0.75, 0.10, 0.12], [0.95, 0.95, 0.93], [0.12, 0.12, 0.12], [0.20, 0.45, 0.25],
    [0.85, 0.70, 0.20], [0.40, 0.55, 0.80], [0.55, 0.35, 0.25], [0.85, 0.45, 0.60], [0.45, 0.45, 0.48],
    [0.90, 0.50, 0.15], [0.30, 0.20, 0.45],
])
PATTERNS = ("solid", "stripes", "checks", "print")


@dataclass
class Garment:
    name: str  # "skin", "top", "jacket", "trousers", "skirt", "hair", "shoes", ...
    kind: str  # "offset" or "volume"
    colours: np.ndarray  # (2, 3) base and accent colour
    pattern: str = "solid"  # one of PATTERNS
    thickness: float = 0.0  # offset layers: metres out from the body
    wrinkle: float = 0.0  # amplitude (m) of low-frequency folds
    params: dict = field(default_factory=dict)


@dataclass
class Subject:
    seed: int
    shape: dict[str, float]
    skin: np.ndarray  # (3,) skin colour
    garments: list[Garment]  # garments[0] is the skin

    def describe(self) -> dict:
        return {
            "seed": self.seed,
            "shape": self.shape,
            "skin_rgb": [round(float(c), 4) for c in self.skin],
            "garments": [
                {"name": g.name, "kind": g.kind, "pattern": g.pattern, "thickness_m": g.thickness,
                 "colours": np.round(g.colours, 4).tolist(),
                 "params": {k: v for k, v in g.params.items() if k != "text"}}
                for g in self.garments
            ],
        }


def sample_subject(seed: int, body: BodyModel) -> Subject:
    """A random phenotype, skin tone and outfit; the same seed gives the same subject."""
    rng = np.random.default_rng(seed)
    shape = {name: float(np.round(rng.uniform(0.15, 0.85), 3)) for name in body.shape_names}
    if "age" in shape:
        shape["age"] = float(np.round(rng.uniform(0.5, 0.9), 3))  # adults
    skin = SKIN_TONES[rng.integers(len(SKIN_TONES))] * rng.uniform(0.95, 1.05, 3)
    garments = [Garment("skin", "offset", np.stack([skin, skin * 0.85]), thickness=SKIN_OFFSET)]

    def cloth(pattern_choices=PATTERNS) -> tuple[np.ndarray, str]:
        picks = rng.choice(len(CLOTH_COLOURS), 2, replace=False)
        return CLOTH_COLOURS[picks] * rng.uniform(0.9, 1.05, (2, 3)), str(rng.choice(pattern_choices))

    dress = rng.random() < 0.2
    colours, pattern = cloth()
    loose = bool(rng.random() < 0.4)
    top = Garment(
        "top", "offset", colours, pattern,
        thickness=float(rng.uniform(0.014, 0.026) if loose else rng.uniform(0.003, 0.006)),
        wrinkle=0.004 if loose else 0.0008,
        params={"sleeve": float(rng.choice([0.0, 0.3, 0.5, 0.97])), "hem": float(rng.uniform(-0.04, 0.03)),
                "vneck": bool(rng.random() < 0.3), "text": _text(rng)},
    )
    garments.append(top)
    if dress:
        garments.append(Garment("skirt", "volume", colours, pattern if pattern != "print" else "solid",
                                params={"length": float(rng.uniform(0.45, 0.8)), "flare": float(rng.uniform(0.08, 0.2))}))
    else:
        colours, pattern = cloth(("solid", "solid", "stripes", "checks"))
        choice = rng.choice(["trousers", "shorts", "skirt"], p=[0.55, 0.25, 0.2])
        if choice == "skirt":
            garments.append(Garment("skirt", "volume", colours, pattern,
                                    params={"length": float(rng.uniform(0.3, 0.65)), "flare": float(rng.uniform(0.08, 0.25))}))
        else:
            loose_legs = bool(rng.random() < 0.4)
            garments.append(Garment(
                str(choice), "offset", colours, pattern,
                thickness=float(rng.uniform(0.012, 0.02) if loose_legs else rng.uniform(0.004, 0.008)),
                wrinkle=0.003 if loose_legs else 0.001,
                params={"length": float(rng.uniform(0.9, 0.97) if choice == "trousers" else rng.uniform(0.25, 0.45))},
            ))
    if rng.random() < 0.3:
        colours, _ = cloth()
        garments.append(Garment(
            "jacket", "offset", colours, "solid", thickness=float(rng.uniform(0.02, 0.03)), wrinkle=0.004,
            params={"open": float(rng.choice([0.0, rng.uniform(0.03, 0.07)])), "collar": bool(rng.random() < 0.6),
                    "hem": float(rng.uniform(-0.1, 0.0))},
        ))
    hair_style = str(rng.choice(["short", "long", "bun", "none"], p=[0.4, 0.35, 0.15, 0.1]))
    if hair_style != "none":
        hair = HAIR_COLOURS[rng.integers(len(HAIR_COLOURS))] * rng.uniform(0.9, 1.1, 3)
        garments.append(Garment("hair", "offset", np.stack([hair, hair * 0.7]), "hair",
                                thickness=float(rng.uniform(0.008, 0.015)), wrinkle=0.002))
        if hair_style in ("long", "bun"):
            garments.append(Garment(f"hair_{hair_style}", "volume", np.stack([hair, hair * 0.7]), "hair",
                                    params={"volume": float(rng.uniform(0.015, 0.03)),
                                            "length": float(rng.uniform(0.12, 0.3))}))
    shoe = CLOTH_COLOURS[rng.choice([0, 3, 7, 2])] * 0.8
    garments.append(Garment("shoes", "offset", np.stack([shoe, shoe * 0.6]), "solid", thickness=0.008))
    for g in garments:
        g.colours = np.clip(g.colours, 0.0, 1.0)
        g.params["phases"] = rng.uniform(0, 2 * np.pi, 3).tolist()
        g.params["directions"] = rng.normal(size=(3, 3)).tolist()
    return Subject(seed, shape, np.clip(skin, 0, 1), garments)


def _text(rng: np.random.Generator) -> str:
    words = ["EDIT", "CVPR", "HUMAN", "SCAN", "AVATAR", "BLEND", "2023", "LOCAL"]
    return str(rng.choice(words))


@dataclass
class Landmarks:
    """Rest-pose measurements the garments are cut to (metres, Z up, front is -Y)."""

    waist_z: float
    neck_z: float
    eye_z: float
    head_top: float
    head_centre: np.ndarray
    head_radii: np.ndarray
    slabs: np.ndarray  # (S,) z of horizontal body slabs
    slab_centre: np.ndarray  # (S, 2) x, y centre of the trunk+legs in each slab
    slab_radii: np.ndarray  # (S, 2) half width, half depth


def body_attributes(body: BodyModel, rest: RestPose) -> tuple[np.ndarray, Landmarks]:
    """Per-vertex coordinates the garment masks read: rest position (3), fine-part one-hot (7),
    position along the limb (1: 0 at shoulder/hip, 1 at wrist/ankle)."""
    vertices = rest.vertices
    parts = np.zeros((len(vertices), len(FINE_PARTS)))
    for name, index in PART.items():
        parts[body.regions[name], index] = 1.0
    limb = np.zeros(len(vertices))
    heads = rest.bone_heads
    for region, start, stop in (("arms", "upperarm01", "wrist"), ("hands", "upperarm01", "wrist"),
                                ("legs", "upperleg01", "foot"), ("feet", "upperleg01", "foot")):
        ids = body.regions[region]
        for side, sign in (("L", 1.0), ("R", -1.0)):
            mine = ids[np.sign(vertices[ids, 0]) == sign]
            a = heads[body.bone_names.index(f"{start}.{side}")]
            b = heads[body.bone_names.index(f"{stop}.{side}")]
            axis = b - a
            limb[mine] = (vertices[mine] - a) @ axis / (axis @ axis)
    names = body.bone_names
    head_ids = body.regions["head"]
    neck_z = float(heads[names.index("neck01"), 2])
    skull = head_ids[vertices[head_ids, 2] > neck_z + 0.08]
    low, high = vertices[skull].min(0), vertices[skull].max(0)
    root_z = float(heads[names.index("root"), 2])
    trunk = np.concatenate([body.regions[p] for p in ("torso", "hips", "legs")])
    slabs = np.arange(vertices[trunk, 2].min(), root_z + 0.4, 0.02)
    centre = np.zeros((len(slabs), 2))
    radii = np.zeros((len(slabs), 2))
    for i, z in enumerate(slabs):
        near = trunk[np.abs(vertices[trunk, 2] - z) < 0.015]
        if len(near) == 0:
            centre[i], radii[i] = centre[i - 1], radii[i - 1]
            continue
        lo, hi = vertices[near, :2].min(0), vertices[near, :2].max(0)
        centre[i], radii[i] = (lo + hi) / 2, (hi - lo) / 2
    landmarks = Landmarks(
        waist_z=root_z + 0.1, neck_z=neck_z, eye_z=float(heads[names.index("eye.L"), 2]),
        head_top=float(high[2]), head_centre=(low + high) / 2, head_radii=(high - low) / 2,
        slabs=slabs, slab_centre=centre, slab_radii=radii,
    )
    return np.concatenate([vertices, parts, limb[:, None]], axis=1), landmarks
