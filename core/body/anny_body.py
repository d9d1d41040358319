"""Anny (naver/anny, Apache-2.0 code, CC0 MakeHuman assets): the embedded default body.

13,718 vertices, 27,420 triangles, 104 bones, metres, Z up, rest pose an A-pose with the
soles at z = -0.82 whatever the phenotype (the top of the head at -0.16 for age 0, 0.81 for
0.5, 1.00 for 1). Phenotype parameters (gender, age, muscle, weight, height, proportions)
are in [0, 1], default 0.5.
"""
from __future__ import annotations

import functools
from typing import Mapping

import numpy as np

from .anny_phenotypes import ANNY_PHENOTYPES
from .base import BodyModel, RestPose, bone_display_lengths, regions_from_weights
from ..paths import anny_cache_dir
from ..scan.io import largest_piece_faces


@functools.lru_cache(maxsize=1)
def _anny_model():
    """The anny torch module, built once per process (its first build ever takes ~20 s and is
    cached under `core.paths.anny_cache_dir()`)."""
    try:  # initialised quietly before anny initialises it (anny's skinning, which we do not use)
        from ..warp_runtime import load_warp

        load_warp()
    except ImportError:
        pass
    from ..trimesh_loader import load_trimesh

    load_trimesh()  # anny imports it: first here, where Ctrl-C during its import is not lost
    try:
        import anny
        import anny.paths
    except ImportError as error:
        raise ImportError(
            "The Anny body model needs the 'anny' package: pip install anny==0.6.2"
        ) from error
    import anny.models.full_model as anny_build

    anny.paths.set_anny_cache_path(anny_cache_dir())
    anny_reader = anny_build.load_blend_shape
    anny_build.load_blend_shape = read_target  # for its first build (151 s -> 20 s on 2 cores) only
    try:
        return anny.Anny().eval()
    finally:
        anny_build.load_blend_shape = anny_reader


def read_target(filename, vertices_count: int, world_transformation, dtype):
    """anny 0.6.2's reader of one MakeHuman target (`anny.models.full_model.load_blend_shape`:
    gzipped lines "vertex dx dy dz" in decimetres, as a (vertices_count, 3) tensor in metres),
    giving the same tensor bit for bit (tests/core/test_body.py compares them). anny parses each
    of the ~7 million lines of its ~1,100 targets into its own small tensor, which took most of
    the ~150 s of its first build; numpy's parser reads a file in one call."""
    import gzip

    import torch

    with gzip.open(filename, "rt") as file:
        lines = file.read().splitlines()
    offsets = np.zeros((vertices_count, 3))
    if any(line.strip() for line in lines):  # some targets are empty (no offsets)
        rows = np.loadtxt(lines, dtype=np.float64, ndmin=2)
        ids = rows[:, 0].astype(np.int64)
        if rows.shape[1] != 4 or (ids != rows[:, 0]).any() or ids.min() < 0 or ids.max() >= vertices_count:
            raise ValueError(f"{filename}: not lines of a vertex id below {vertices_count} and three offsets; "
                             f"reinstall the pinned anny==0.6.2")
        last = len(ids) - 1 - np.unique(ids[::-1], return_index=True)[1]  # a vertex listed twice: its last line
        offsets[ids[last]] = rows[last, 1:]
    return world_transformation.apply(torch.from_numpy(offsets).to(dtype))


def _fine_part(bone: str) -> str:
    """The fine part (see base.FINE_PARTS) a bone's dominant vertices belong to."""
    prefixes = (
        (("foot", "toe"), "feet"),
        (("upperleg", "lowerleg"), "legs"),
        (("root", "pelvis"), "hips"),
        (("spine", "clavicle"), "torso"),
        (("shoulder", "upperarm", "lowerarm"), "arms"),
        (("wrist", "finger", "metacarpal"), "hands"),
        (("neck", "head", "eye", "jaw", "tongue"), "head"),
    )
    for names, part in prefixes:
        if bone.startswith(names):
            return part
    raise ValueError(f"Anny bone '{bone}' has no body part; extend _fine_part")


DIAGONAL_TIE = 1e-9  # relative difference of a quad's diagonals below which they tie


def _anny_quads(faces: np.ndarray) -> np.ndarray:
    """(Q, 4) quads [a, b, c, d] back from anny's triangles, which split each quad into a
    consecutive pair: [a b c], [c d a] or [a b d], [d b c]."""
    first, second = faces[0::2], faces[1::2]
    along_ac = (second[:, 0] == first[:, 2]) & (second[:, 2] == first[:, 0])
    along_bd = (second[:, 0] == first[:, 2]) & (second[:, 1] == first[:, 1])
    if len(faces) % 2 or not (along_ac | along_bd).all():
        raise RuntimeError("anny's triangles are not its quads split in pairs: install the pinned anny==0.6.2")
    return np.stack([first[:, 0], first[:, 1], np.where(along_ac, first[:, 2], second[:, 2]),
                     np.where(along_ac, second[:, 1], first[:, 2])], 1)


def _split_quads_canonically(faces: np.ndarray, template: np.ndarray) -> np.ndarray:
    """Anny's triangles with every quad split the same way on every machine. anny splits each
    quad along the shorter diagonal; on 56 quads (the eyeballs, mirror-symmetric) the two
    lengths agree to the last bits, so rounding chose, and the triangles and the topology hash
    differed between machines (a checkpoint made on one was refused on another). Here ties go to
    the (b, d) diagonal, anny's choice for exactly equal lengths."""
    a, b, c, d = _anny_quads(faces).T
    ac = np.linalg.norm(template[a] - template[c], axis=1)
    bd = np.linalg.norm(template[b] - template[d], axis=1)
    split_ac = np.stack([np.stack([a, b, c], 1), np.stack([c, d, a], 1)], 1)
    split_bd = np.stack([np.stack([a, b, d], 1), np.stack([d, b, c], 1)], 1)
    return np.where((ac < bd * (1 - DIAGONAL_TIE))[:, None, None], split_ac, split_bd).reshape(-1, 3)


class AnnyBody(BodyModel):
    kind = "anny"
    shape_range = (0.0, 1.0)

    def __init__(self) -> None:
        model = _anny_model()
        self.shape_names = tuple(model.phenotype_labels)
        if set(self.shape_names) != set(ANNY_PHENOTYPES):
            raise RuntimeError(
                f"anny exposes phenotypes {self.shape_names}, Editable Humans expects "
                f"{tuple(ANNY_PHENOTYPES)}: install the pinned anny==0.6.2"
            )
        self.faces = _split_quads_canonically(model.faces.cpu().numpy().astype(np.int64),
                                              model.template_vertices.detach().cpu().numpy())
        self.bone_names = list(model.bone_labels)
        self.bone_parents = np.asarray(model.bone_parents, dtype=np.int64)
        self.skin_indices = model.vertex_bone_indices.cpu().numpy().astype(np.int64)
        weights = model.vertex_bone_weights.cpu().numpy().astype(np.float64)
        self.skin_weights = weights / weights.sum(axis=1, keepdims=True)
        self.regions = regions_from_weights(
            self.skin_indices, self.skin_weights, [_fine_part(b) for b in self.bone_names]
        )
        eye_bones = [i for i, b in enumerate(self.bone_names) if b.startswith("eye")]
        dominant = self.skin_indices[np.arange(self.vertex_count), self.skin_weights.argmax(1)]
        self.regions["eyes"] = np.flatnonzero(np.isin(dominant, eye_bones))

    def query_faces(self) -> np.ndarray:
        """The skin only: Anny's eyeballs and mouth interior are separate closed shells, inside or
        behind the skin, that a scan never shows and that would flip the sign of d between them
        and the skin."""
        return largest_piece_faces(self.faces, self.vertex_count)

    def rest(self, shape: Mapping[str, float] | None = None) -> RestPose:
        import torch

        shape = self.check_shape(shape)
        model = _anny_model()
        with torch.no_grad():
            output = model(phenotype_kwargs={k: float(v) for k, v in shape.items()} or None)
        matrices = output["rest_bone_poses"][0].cpu().numpy().astype(np.float64)
        vertices = output["rest_vertices"][0].cpu().numpy().astype(np.float64)
        return RestPose(vertices, matrices, bone_display_lengths(matrices, self.bone_parents))
