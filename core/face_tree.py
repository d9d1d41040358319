"""A bounding-volume hierarchy over a mesh's faces for closest-face queries in warp kernels.

warp's own `mesh_query_point` walks a tree of single triangles and, at each triangle, runs a
sliver test (a square root and a division) before the closest-point test. This tree is built
for the query instead (docs/ARCHITECTURE.md, "BVH library", has the measurements):

* split by the surface area heuristic: each node's faces, in centroid order along one axis, are
  cut where the two parts' box areas, each times its leaf count, add up to the least (up to
  CUTS cuts tried per axis): about 12 % faster queries than halves of equal size;
* the two children's boxes and ids are stored together with their parent (one 64-byte load
  per visit);
* a leaf holds up to LEAF_SIZE = 4 faces, one per lane of a vec4: its LEAF_ROWS rows carry what
  the distance to a face needs, precomputed (corner, edges, unit normal, the dual vectors that give
  the barycentrics in the plane, inverse squared edge lengths), so the four faces are measured
  together, with vec4 arithmetic and no branch or division: about 14 % faster local coordinates
  than one face at a time with the region-by-region test.

It is built in numpy, once per posed mesh (0.23 s for the 26,692-face Anny body on the 2-core
CPU, 4.2-5.5 s for it subdivided twice, 427k faces, against 0.08 and 1.8-2.4 s when it halved
every node), and handed to the kernels as tensors on the mesh's device.
"""

import functools
from dataclasses import dataclass

import numpy as np
import torch

LEAF_SIZE = 4  # the lanes of a vec4; 2, 3, 4, 8, 16 were measured with one face at a time (docs/ARCHITECTURE.md)
# Per leaf, rows of 4 lanes (one per slot), x, y, z rows for each vector: the corner a (the one
# facing the face's longest edge, _leaf_rows), the edges ab, bc, ca, the unit normal, the dual
# vectors g_u and g_v (p = a + u ab + v ac for p in the face's plane, u = (p - a).g_u,
# v = (p - a).g_v), 1/|ab|^2, 1/|bc|^2, 1/|ca|^2 (0 for a zero-length edge), and the limit of
# u + v inside (1; -1 for a degenerate face or an empty slot, which are measured by their edges
# alone).
LEAF_ROWS = 25
# A face with |ab x ac|^2 <= FLAT |ab|^2 |ac|^2 (sine of the angle at a below 1e-3) counts as
# degenerate and is measured by its edges: float32 rounding would leave nothing of its plane
# weights. Judged at the corner facing the longest edge, so only faces flat at their widest angle
# count, in the leaves and in core/query.py's closest-point steps alike.
FLAT = 1.0e-6
STACK_SIZE = 64  # a depth-first walk holds one entry per level at most: MEDIAN_FROM_DEPTH + log2(2^23 / LEAF_SIZE)
MEDIAN_FROM_DEPTH = 32  # deeper nodes split at the median, so the stack suffices for any mesh
CUTS = 64  # cuts tried per node and axis: 64 gave faster queries than 32, for a slower build


@dataclass(frozen=True)
class FaceTree:
    """nodes (I, 16): for internal node i, the (lower, upper) corners of its two children's
    boxes, then the two children's node ids (float32, exact below 2^24) and two zeros. Ids from
    first_leaf on are leaves: leaf j owns slots j*LEAF_SIZE .. +LEAF_SIZE, whose faces are
    slot_faces (-1: empty), and rows j*LEAF_ROWS .. +LEAF_ROWS of leaf_rows (L * LEAF_ROWS, 4),
    lane k for slot k (an empty slot's corner at 3e38, never the closest). A tree of one leaf has
    first_leaf 0 and one unused node."""

    nodes: torch.Tensor
    first_leaf: int
    slot_faces: torch.Tensor
    leaf_rows: torch.Tensor


def build_face_tree(vertices: torch.Tensor, faces: torch.Tensor) -> FaceTree:
    """The tree over faces (F, 3) int64 of vertices (M, 3), float32, on the vertices' device
    (built on the CPU, level by level, each level a few dozen whole-array steps)."""
    tri = vertices.detach().float().cpu().numpy()[faces.cpu().numpy()]  # (F, 3, 3)
    bounds = np.concatenate([tri.min(axis=1), -tri.max(axis=1)], axis=1)  # (F, 6): lower, -upper
    face_count = len(tri)
    if not np.isfinite(tri).all():  # a NaN box would leave no cut to choose
        raise ValueError("face corners are NaN, infinite or beyond float32's range (|x| > 3.4e38): "
                         "no closest face is defined; check what made the vertices")
    if 2 * face_count >= 2**24:
        raise ValueError(f"a face tree holds fewer than {2**23} faces, got {face_count}")
    positions = np.arange(face_count)
    # Per axis, the faces sorted by node, then by centroid along the axis: sorted once, then each
    # split keeps both halves in that order (a stable partition). So a node owns one run of
    # positions [start, start + count) in every axis's order, and its children split that run.
    by_axis = np.argsort(tri.mean(axis=1), axis=0, kind="stable").T  # (3, F)
    node_start, node_count = np.zeros(2 * face_count, np.int64), np.zeros(2 * face_count, np.int64)
    node_depth, node_children = np.zeros(2 * face_count, np.int64), np.full((2 * face_count, 2), -1)
    node_count[0], node_total = face_count, 1
    # The level's runs in position order: the nodes to split and the leaves carried down.
    node = np.zeros(1, np.int64)
    depth = 0
    while (node_count[node] > LEAF_SIZE).any():
        start, count = node_start[node], node_count[node]
        split = count > LEAF_SIZE
        axis, left = _split(bounds, by_axis, start, count, split, median=depth >= MEDIAN_FROM_DEPTH)
        run = np.repeat(np.arange(len(node)), count)  # of each position
        child = run * 2 + (positions - start[run] >= left[run])
        face_child = np.empty(face_count, np.int64)
        face_child[by_axis[axis[run], positions]] = child
        child_start = np.stack([start, start + left], axis=1).reshape(-1)
        by_axis = np.stack([_stable_partition(faces_a, face_child[faces_a], child_start) for faces_a in by_axis])
        depth += 1
        new = node_total + np.arange(2 * split.sum()).reshape(-1, 2)
        node_total += new.size
        node_children[node[split]] = new
        node_start[new] = child_start.reshape(-1, 2)[split]
        node_count[new] = np.stack([left, count - left], axis=1)[split]
        node_depth[new] = depth
        node = np.where(split[:, None], node_children[node], np.stack([node, np.full(len(node), -1)], axis=1))
        node = node[node >= 0]
    return _layout(tri, bounds, by_axis[0], node_start[:node_total], node_count[:node_total],
                   node_depth[:node_total], node_children[:node_total], vertices.device)


def _split(bounds: np.ndarray, by_axis: np.ndarray, start: np.ndarray, count: np.ndarray, split: np.ndarray,
           median: bool):
    """For each run of positions (start, count) in by_axis (3, F) (the faces, with their bounds
    (F, 6), in each axis's centroid order): the axis and the size of the left part with the
    least surface area cost, each part's box area times its leaves, ceil(faces / LEAF_SIZE).
    The cuts tried lie between chunks of ceil(count / CUTS) faces; with median, the one cut is
    between the halves (the left gets the rounded-up one). Runs not to split keep all their
    faces on the left."""
    axis, left = np.zeros(len(start), np.int64), count.copy()
    start, count = start[split], count[split]
    size = (count + 1) // 2 if median else -(-count // CUTS)
    chunks = -(-count // size)
    run = np.repeat(np.arange(len(count)), chunks)  # of each chunk
    first_chunk = np.cumsum(chunks) - chunks
    before = (np.arange(len(run)) - first_chunk[run] + 1) * size[run]  # faces up to this chunk's end
    last = before >= count[run]
    before[last] = count[run[last]]
    lengths = before - np.where(np.arange(len(run)) == first_chunk[run], 0, np.roll(before, 1))
    after = count[run] - before
    taken = np.repeat(start - np.cumsum(count) + count, count) + np.arange(count.sum())  # the runs' positions
    cost = np.empty((len(run), 3))
    for k, faces_a in enumerate(by_axis):
        boxes = _segment_min(bounds[faces_a[taken]], lengths)
        # Each run's prefix and suffix boxes from one cumulative minimum over all runs: each run
        # is shifted below the one before it (above, backwards) by more than the values' span,
        # so none reaches into the next (a step relative to the values keeps tiny meshes exact).
        shift = (run * (4.0 * np.abs(boxes).max()))[:, None]
        prefix = np.minimum.accumulate(boxes - shift, axis=0) + shift
        suffix = np.minimum.accumulate((boxes + shift)[::-1], axis=0)[::-1] - shift
        suffix = np.concatenate([suffix[1:], suffix[-1:]])  # the chunks after this one
        cost[:, k] = np.where(last, np.inf, _area(prefix) * np.ceil(before / LEAF_SIZE)
                              + _area(suffix) * np.ceil(after / LEAF_SIZE))
    least = _segment_min(cost, chunks)
    best_axis = least.argmin(axis=1)
    runs = np.arange(len(count))
    best = cost[np.arange(len(run)), best_axis[run]] == least[runs, best_axis][run]
    cut = _segment_min(np.where(best, before, count.max()).astype(np.float64), chunks)
    axis[split], left[split] = best_axis, cut.astype(np.int64)
    return axis, left


def _area(bounds: np.ndarray) -> np.ndarray:
    """Half the surface of boxes given as (lower, -upper) rows."""
    edge = -bounds[:, 3:] - bounds[:, :3]
    return edge[:, 0] * edge[:, 1] + edge[:, 1] * edge[:, 2] + edge[:, 2] * edge[:, 0]


def _layout(tri, bounds, order, start, count, depth, children, device) -> FaceTree:
    """The FaceTree of built nodes (start, count, depth, children (-1: a leaf)) over the faces
    in `order`: internal nodes numbered depth first (parent, left subtree, right subtree), then
    the leaves left to right, so that neighbouring faces sit in neighbouring memory."""
    internal = children[:, 0] >= 0
    internal_ids, leaf_ids = np.flatnonzero(internal), np.flatnonzero(~internal)
    internal_ids = internal_ids[np.lexsort((depth[internal_ids], start[internal_ids]))]
    leaf_ids = leaf_ids[np.argsort(start[leaf_ids], kind="stable")]
    number = np.empty(len(start), np.int64)
    number[internal_ids] = np.arange(len(internal_ids))
    number[leaf_ids] = len(internal_ids) + np.arange(len(leaf_ids))
    slot = np.arange(LEAF_SIZE)
    leaf_count = count[leaf_ids]
    filled = slot[None] < leaf_count[:, None]  # (leaves, LEAF_SIZE)
    slot_faces = np.where(filled, order[np.where(filled, start[leaf_ids][:, None] + slot[None], 0)], -1).reshape(-1)
    # An empty slot's triangle lies at float32's end, too far to ever be the closest.
    corners = np.where((slot_faces >= 0)[:, None, None], tri[slot_faces], np.float32(3e38))
    boxes = np.empty((len(start), 6), np.float32)  # (lower, -upper), filled from the leaves up
    boxes[leaf_ids] = _segment_min(np.take(bounds, order, axis=0), leaf_count)
    for level in range(depth.max(), -1, -1):
        at_level = internal_ids[depth[internal_ids] == level]
        boxes[at_level] = np.minimum(boxes[children[at_level, 0]], boxes[children[at_level, 1]])
    boxes[:, 3:] *= -1
    nodes = np.zeros((max(1, len(internal_ids)), 16), np.float32)
    if len(internal_ids):
        left, right = children[internal_ids, 0], children[internal_ids, 1]
        nodes[:, :12] = np.concatenate([boxes[left], boxes[right]], axis=1)
        nodes[:, 12], nodes[:, 13] = number[left], number[right]

    def tensor(array, dtype):
        return torch.as_tensor(np.ascontiguousarray(array), dtype=dtype, device=device)

    return FaceTree(nodes=tensor(nodes, torch.float32), first_leaf=len(internal_ids),
                    slot_faces=tensor(slot_faces, torch.int32), leaf_rows=tensor(_leaf_rows(corners), torch.float32))


def _leaf_rows(corners: np.ndarray) -> np.ndarray:
    """The leaves' rows (L * LEAF_ROWS, 4) of the slots' corners (S, 3, 3), in float64 first.
    Each face's corners are turned (order kept) so that a is the corner opposite its longest
    edge: u + v then rounds by at most ~2 eps |p - a| in distance across bc. With the tip of a
    needle at a, g_u and g_v are long and nearly opposite, and their float32 sum moved the inside
    test across bc by microns (a point beyond it read as on the face)."""
    opposite = np.stack([((corners[:, (k + 1) % 3] - corners[:, (k + 2) % 3]).astype(np.float64) ** 2).sum(1)
                         for k in range(3)], axis=1)  # (S, 3): the squared length of the edge facing each corner
    turn = (opposite.argmax(axis=1)[:, None] + np.arange(3)) % 3
    corners = np.take_along_axis(corners, turn[:, :, None], axis=1)
    a = corners[:, 0].astype(np.float64)
    ab, ac = corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]  # in float32, as the corners
    ab, ac = ab.astype(np.float64), ac.astype(np.float64)
    d00, d01, d11 = (ab * ab).sum(1), (ab * ac).sum(1), (ac * ac).sum(1)
    normal = np.cross(ab, ac)
    area2 = (normal * normal).sum(1)
    flat = area2 <= FLAT * d00 * d11  # an empty slot too: its edges are zero
    with np.errstate(divide="ignore", invalid="ignore"):
        g_u = np.where(flat[:, None], 0.0, (d11[:, None] * ab - d01[:, None] * ac) / area2[:, None])
        g_v = np.where(flat[:, None], 0.0, (d00[:, None] * ac - d01[:, None] * ab) / area2[:, None])
        unit_normal = np.where(flat[:, None], 0.0, normal / np.sqrt(area2)[:, None])
        inverse = [np.where(length2 > 0, 1.0 / length2, 0.0) for length2 in (d00, ((ac - ab) ** 2).sum(1), d11)]
    rows = np.concatenate([a, ab, ac - ab, -ac, unit_normal, g_u, g_v, np.stack(inverse, 1), np.where(flat, -1.0, 1.0)[:, None]],
                          axis=1)  # (S, LEAF_ROWS)
    return rows.reshape(-1, LEAF_SIZE, LEAF_ROWS).transpose(0, 2, 1).reshape(-1, LEAF_SIZE)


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


@functools.lru_cache(maxsize=1)
def warp_types():
    """For kernels that take a FaceTree's arrays: the node vector type, and the wp.func
    closest_face(x, *tree arrays) -> (face, squared distance)."""
    from .warp_runtime import load_warp

    wp = load_warp()
    node_type = wp.types.vector(length=16, dtype=wp.float32)
    stack_type = wp.types.vector(length=STACK_SIZE, dtype=wp.int32)
    stack_distance_type = wp.types.vector(length=STACK_SIZE, dtype=wp.float32)

    @wp.func
    def box_distance2(x: wp.vec3, lower: wp.vec3, upper: wp.vec3):
        gap = wp.max(wp.max(lower - x, x - upper), wp.vec3(0.0))
        return wp.dot(gap, gap)

    @wp.func
    def lane_dot(x: wp.vec4, y: wp.vec4, z: wp.vec4, ex: wp.vec4, ey: wp.vec4, ez: wp.vec4):
        return wp.cw_mul(x, ex) + wp.cw_mul(y, ey) + wp.cw_mul(z, ez)

    @wp.func
    def closest_face(x: wp.vec3, nodes: wp.array(dtype=node_type), first_leaf: int,
                     slot_faces: wp.array(dtype=wp.int32), leaf_rows: wp.array(dtype=wp.vec4)):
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
                # the leaf's four faces at once: the plane's distance where x projects inside a
                # face, else the nearest edge's
                leaf = node - first_leaf
                row = leaf * LEAF_ROWS
                px = wp.vec4(x[0]) - leaf_rows[row]
                py = wp.vec4(x[1]) - leaf_rows[row + 1]
                pz = wp.vec4(x[2]) - leaf_rows[row + 2]
                plane = lane_dot(px, py, pz, leaf_rows[row + 12], leaf_rows[row + 13], leaf_rows[row + 14])
                u = lane_dot(px, py, pz, leaf_rows[row + 15], leaf_rows[row + 16], leaf_rows[row + 17])
                v = lane_dot(px, py, pz, leaf_rows[row + 18], leaf_rows[row + 19], leaf_rows[row + 20])
                edge = wp.vec4(3.0e38)
                for side in range(3):  # edges ab, bc, ca, with p - a, p - b, p - c in (px, py, pz)
                    ex = leaf_rows[row + 3 + 3 * side]
                    ey = leaf_rows[row + 4 + 3 * side]
                    ez = leaf_rows[row + 5 + 3 * side]
                    t = wp.min(wp.max(wp.cw_mul(lane_dot(px, py, pz, ex, ey, ez), leaf_rows[row + 21 + side]),
                                      wp.vec4(0.0)), wp.vec4(1.0))
                    gx = px - wp.cw_mul(t, ex)
                    gy = py - wp.cw_mul(t, ey)
                    gz = pz - wp.cw_mul(t, ez)
                    edge = wp.min(edge, lane_dot(gx, gy, gz, gx, gy, gz))
                    px = px - ex
                    py = py - ey
                    pz = pz - ez
                limit = leaf_rows[row + 24]
                for k in range(LEAF_SIZE):
                    distance2 = edge[k]
                    if u[k] >= 0.0 and v[k] >= 0.0 and u[k] + v[k] <= limit[k]:
                        distance2 = plane[k] * plane[k]
                    if distance2 < best:
                        best = distance2
                        best_slot = leaf * LEAF_SIZE + k
                node = -1
            else:
                b = nodes[node]
                left_distance2 = box_distance2(x, wp.vec3(b[0], b[1], b[2]), wp.vec3(b[3], b[4], b[5]))
                right_distance2 = box_distance2(x, wp.vec3(b[6], b[7], b[8]), wp.vec3(b[9], b[10], b[11]))
                left = int(b[12])
                right = int(b[13])
                near = left
                far = right
                near_distance2 = left_distance2
                far_distance2 = right_distance2
                if right_distance2 < left_distance2:
                    near = right
                    far = left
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

    return node_type, closest_face
