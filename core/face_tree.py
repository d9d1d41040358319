"""A bounding-volume hierarchy over a mesh's faces for closest-face queries in warp kernels.

warp's own `mesh_query_point` walks a tree of single triangles and, at each triangle, runs a
sliver test (a square root and a division) before the closest-point test. This tree is built
for the query instead (docs/ARCHITECTURE.md, "BVH library", has the measurements):

* balanced: every node splits its faces in two halves (by centroid) along the axis whose two
  halves have the smaller summed box surface, so the tree is complete and implicit (the children
  of node i are 2i+1 and 2i+2: no child pointers to load);
* the two children's boxes are stored together with their parent (one 48-byte load per visit);
* leaves hold up to LEAF_SIZE faces as (a, b - a, c - a), ready for the closest-point test.

It is built in numpy, once per posed mesh (0.07-0.1 s for the 26,692-face Anny body on the
2-core CPU, 1.9 s for it subdivided twice, 427k faces), and handed to the kernels as tensors on
the mesh's device.
"""

import functools
import math
from dataclasses import dataclass

import numpy as np
import torch

LEAF_SIZE = 4  # 2, 4, 8, 16 measured: 4 fastest on the Anny body
# A face with |ab x ac|^2 <= FLAT |ab|^2 |ac|^2 (sine of the angle at a below 1e-3) counts as
# degenerate and is measured by its edges: float32 rounding would leave nothing of its plane
# weights. The same test in core/query.py's closest-point steps.
FLAT = 1.0e-6
STACK_SIZE = 64  # a depth-first walk needs at most depth + 1 entries; depth is log2(faces / LEAF_SIZE)


@dataclass(frozen=True)
class FaceTree:
    """child_boxes (I, 12): for internal node i, the (lower, upper) corners of children 2i+1 and
    2i+2; leaf j is node first_leaf + j and owns slots j*LEAF_SIZE .. +LEAF_SIZE, whose faces are
    slot_faces (-1: empty) with corners slot_triangles (S, 3, 3) = (a, b - a, c - a) (an empty
    slot's at 3e38, never the closest)."""

    child_boxes: torch.Tensor
    first_leaf: int
    slot_faces: torch.Tensor
    slot_triangles: torch.Tensor


def build_face_tree(vertices: torch.Tensor, faces: torch.Tensor) -> FaceTree:
    """The tree over faces (F, 3) int64 of vertices (M, 3), float32, on the vertices' device
    (built on the CPU, where its few dozen whole-array steps per level are cheapest)."""
    tri = vertices.detach().float().cpu().numpy()[faces.cpu().numpy()]  # (F, 3, 3)
    bounds = np.concatenate([tri.min(axis=1), -tri.max(axis=1)], axis=1)  # (F, 6): lower, -upper
    face_count = len(tri)
    positions = np.arange(face_count)
    levels = max(0, math.ceil(math.log2(math.ceil(face_count / LEAF_SIZE))))
    # Per axis, the faces sorted by node, then by centroid along the axis: sorted once, then
    # each level's split keeps every node's halves in that order (a stable partition).
    by_axis = np.argsort(tri.mean(axis=1), axis=0, kind="stable").T  # (3, F)
    start, count = np.zeros(1, np.int64), np.full(1, face_count, np.int64)
    for _ in range(levels):
        left = (count + 1) // 2  # the halves: left gets the rounded-up one
        child_start = np.stack([start, start + left], axis=1).reshape(-1)
        child_count = np.stack([left, count - left], axis=1).reshape(-1)
        cost = np.stack([_half_area(_segment_min(np.take(bounds, faces_a, axis=0), child_count)).reshape(-1, 2).sum(axis=1)
                         for faces_a in by_axis], axis=1)
        axis = cost.argmin(axis=1)  # per node: the axis whose halves have the smaller surface
        node = np.repeat(np.arange(len(start)), count)  # of each position
        child = node * 2 + (positions - start[node] >= left[node])
        face_child = np.empty(face_count, np.int64)
        face_child[by_axis[axis[node], positions]] = child
        start, count = child_start, child_count
        by_axis = np.stack([_stable_partition(faces_a, face_child[faces_a], start) for faces_a in by_axis])
    slot = np.arange(LEAF_SIZE)
    filled = slot[None] < count[:, None]  # (leaves, LEAF_SIZE)
    slot_faces = np.where(filled, by_axis[0][np.where(filled, start[:, None] + slot[None], 0)], -1).reshape(-1)
    # An empty slot's triangle lies at float32's end, too far to ever be the closest.
    corners = np.where((slot_faces >= 0)[:, None, None], tri[slot_faces], np.float32(3e38))
    slot_triangles = np.stack([corners[:, 0], corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]], axis=1)
    level_boxes = [_segment_min(np.take(bounds, by_axis[0], axis=0), count)]  # the leaves'
    while len(level_boxes[0]) > 1:
        level_boxes.insert(0, level_boxes[0].reshape(-1, 2, 6).min(axis=1))
    nodes = np.concatenate(level_boxes)  # heap order: the root first
    nodes[:, 3:] *= -1
    child_boxes = np.concatenate([nodes[1::2], nodes[2::2]], axis=1) if len(nodes) > 1 else np.zeros((1, 12))
    device = vertices.device

    def tensor(array, dtype):
        return torch.as_tensor(np.ascontiguousarray(array), dtype=dtype, device=device)

    return FaceTree(child_boxes=tensor(child_boxes, torch.float32), first_leaf=len(count) - 1,
                    slot_faces=tensor(slot_faces, torch.int32), slot_triangles=tensor(slot_triangles, torch.float32))


def _stable_partition(faces: np.ndarray, child: np.ndarray, child_start: np.ndarray) -> np.ndarray:
    """faces (in node order, each node's children 2k and 2k+1 mixed) regrouped by child, keeping
    their order within each child; child_start: where each child's faces begin."""
    is_right = child & 1
    node_start = child_start[child - is_right]  # where the parent node's faces begin
    right_before = np.cumsum(is_right) - is_right  # right-half faces before each position
    right_rank = right_before - right_before[node_start]
    rank = np.where(is_right, right_rank, np.arange(len(faces)) - node_start - right_rank)
    out = np.empty_like(faces)
    out[child_start[child] + rank] = faces
    return out


def _segment_min(values: np.ndarray, count: np.ndarray) -> np.ndarray:
    """Column minima of values (rows in segments of `count` rows each; inf for an empty one).
    torch's segment_reduce: numpy's reduceat costs ~10x more for thousands of small segments."""
    return torch.segment_reduce(torch.from_numpy(values), "min", lengths=torch.from_numpy(count), axis=0).numpy()


def _half_area(bounds: np.ndarray) -> np.ndarray:
    """Half the surface of boxes given as (lower, -upper) rows; 0 for an empty box (inf rows)."""
    edge = np.nan_to_num(np.maximum(-bounds[:, 3:] - bounds[:, :3], 0), posinf=0.0)
    return edge[:, 0] * edge[:, 1] + edge[:, 1] * edge[:, 2] + edge[:, 2] * edge[:, 0]


@functools.lru_cache(maxsize=1)
def warp_types():
    """For kernels that take a FaceTree's arrays: the child-box vector type, and the wp.funcs
    closest_face(x, *tree arrays) -> (face, squared distance) and triangle_distance2(x, a, b - a,
    c - a), the squared distance it measures faces by."""
    from .warp_runtime import load_warp

    wp = load_warp()
    child_boxes_type = wp.types.vector(length=12, dtype=wp.float32)
    stack_type = wp.types.vector(length=STACK_SIZE, dtype=wp.int32)
    stack_distance_type = wp.types.vector(length=STACK_SIZE, dtype=wp.float32)

    @wp.func
    def box_distance2(x: wp.vec3, lower: wp.vec3, upper: wp.vec3):
        gap = wp.max(wp.max(lower - x, x - upper), wp.vec3(0.0))
        return wp.dot(gap, gap)

    @wp.func
    def segment_distance2(p: wp.vec3, start: wp.vec3, direction: wp.vec3):
        t = wp.clamp(wp.dot(p - start, direction) / wp.max(wp.dot(direction, direction), 1.0e-30), 0.0, 1.0)
        gap = p - start - t * direction
        return wp.dot(gap, gap)

    @wp.func
    def triangle_distance2(x: wp.vec3, a: wp.vec3, ab: wp.vec3, ac: wp.vec3):
        # Squared distance to the closest point, found region by region (corner, edge, inside).
        # A triangle with a zero-length edge or (nearly) no area (FLAT) is measured by its edges.
        ap = x - a
        d1 = wp.dot(ab, ap)
        d2 = wp.dot(ac, ap)
        if d1 <= 0.0 and d2 <= 0.0:
            return wp.dot(ap, ap)
        bp = ap - ab
        d3 = wp.dot(ab, bp)
        d4 = wp.dot(ac, bp)
        if d3 >= 0.0 and d4 <= d3:
            return wp.dot(bp, bp)
        vc = d1 * d4 - d3 * d2
        if vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0 and d1 > d3:
            gap = ap - (d1 / (d1 - d3)) * ab
            return wp.dot(gap, gap)
        cp = ap - ac
        d5 = wp.dot(ab, cp)
        d6 = wp.dot(ac, cp)
        if d6 >= 0.0 and d5 <= d6:
            return wp.dot(cp, cp)
        vb = d5 * d2 - d1 * d6
        if vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0 and d2 > d6:
            gap = ap - (d2 / (d2 - d6)) * ac
            return wp.dot(gap, gap)
        va = d3 * d6 - d5 * d4
        if va <= 0.0 and d4 - d3 >= 0.0 and d5 - d6 >= 0.0 and (d4 - d3) + (d5 - d6) > 0.0:
            gap = bp - ((d4 - d3) / ((d4 - d3) + (d5 - d6))) * (ac - ab)
            return wp.dot(gap, gap)
        area2 = va + vb + vc  # |ab x ac|^2
        if area2 <= FLAT * wp.dot(ab, ab) * wp.dot(ac, ac):
            return wp.min(wp.min(segment_distance2(x, a, ab), segment_distance2(x, a, ac)),
                          segment_distance2(x, a + ab, ac - ab))
        scale = 1.0 / area2
        gap = ap - (vb * scale) * ab - (vc * scale) * ac
        return wp.dot(gap, gap)

    @wp.func
    def closest_face(x: wp.vec3, child_boxes: wp.array(dtype=child_boxes_type), first_leaf: int,
                     slot_faces: wp.array(dtype=wp.int32), slot_triangles: wp.array(dtype=wp.mat33)):
        """The id of the face closest to x (-1 if none, e.g. x not finite) and its squared
        distance. Depth first, nearer child first; the farther one waits on the stack with its
        box distance."""
        stack = stack_type()
        stack_distance = stack_distance_type()
        count = int(0)
        best = float(1.0e30)
        best_slot = int(-1)
        node = int(0)
        while node >= 0:
            if node >= first_leaf:
                slot = (node - first_leaf) * LEAF_SIZE
                for k in range(LEAF_SIZE):
                    corners = slot_triangles[slot + k]
                    distance2 = triangle_distance2(x, corners[0], corners[1], corners[2])
                    if distance2 < best:
                        best = distance2
                        best_slot = slot + k
                node = -1
            else:
                b = child_boxes[node]
                left_distance2 = box_distance2(x, wp.vec3(b[0], b[1], b[2]), wp.vec3(b[3], b[4], b[5]))
                right_distance2 = box_distance2(x, wp.vec3(b[6], b[7], b[8]), wp.vec3(b[9], b[10], b[11]))
                near = 2 * node + 1
                far = near + 1
                near_distance2 = left_distance2
                far_distance2 = right_distance2
                if right_distance2 < left_distance2:
                    near = far
                    far = near - 1
                    near_distance2 = right_distance2
                    far_distance2 = left_distance2
                node = -1
                if near_distance2 < best:
                    node = near
                    if far_distance2 < best:
                        stack[count] = far
                        stack_distance[count] = far_distance2
                        count += 1
            while node < 0 and count > 0:
                count -= 1
                if stack_distance[count] < best:
                    node = stack[count]
        face = int(-1)
        if best_slot >= 0:
            face = slot_faces[best_slot]
        return face, best

    return child_boxes_type, closest_face, triangle_distance2
