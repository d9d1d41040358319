"""The face tree behind the warp kernels: closest distances against libigl's exact ones on
meshes of every size class (one face, fewer faces than a leaf holds, counts that leave leaves
part-filled, thousands, copies of one face), and its layout on the real Anny body (distances
there: test_query.py)."""
import numpy as np
import pytest
import torch

from core.body import load_body
from core.face_tree import LEAF_ROWS, LEAF_SIZE, MEDIAN_FROM_DEPTH, STACK_SIZE, build_face_tree
from core.query import BodyQuery


def triangle_soup(face_count: int, seed: int):
    """Random triangles of 1-20 cm in a 1 m box, one of them degenerate (collinear corners)
    when there are several: their own corners, not shared, so every face stands alone."""
    rng = np.random.default_rng(seed)
    centres = rng.uniform(-0.5, 0.5, (face_count, 1, 3))
    vertices = centres + rng.normal(0, 1, (face_count, 3, 3)) * rng.uniform(0.01, 0.2, (face_count, 1, 1))
    if face_count > 1:
        vertices[1, 2] = (vertices[1, 0] + vertices[1, 1]) / 2
    return torch.tensor(vertices.reshape(-1, 3)), np.arange(3 * face_count).reshape(-1, 3)


@pytest.mark.parametrize("face_count", [1, LEAF_SIZE - 1, LEAF_SIZE, LEAF_SIZE + 1, 37, 2000])
def test_closest_distances_are_exact(face_count):
    import igl

    vertices, faces = triangle_soup(face_count, seed=face_count)
    rng = np.random.default_rng(1)
    x = torch.tensor(rng.uniform(-0.8, 0.8, (5000, 3)))
    exact = np.sqrt(igl.point_mesh_squared_distance(x.numpy(), vertices.numpy(), faces)[0])
    # float32 and no gradient: the kernel's own path; float64: the kernel finds, torch refines
    for dtype in (torch.float32, torch.float64):
        local = BodyQuery(vertices.to(dtype), faces).local_coords(x.to(dtype))
        np.testing.assert_allclose(local.d.abs().double().numpy(), exact, rtol=1e-5, atol=1e-6)


def test_degenerate_faces_are_measured_by_their_edges():
    """Faces with no plane to project on: collinear corners, two equal corners, and slivers
    just flat enough to count as degenerate (FLAT); a leaf measures them by their edges. libigl
    is the reference but for the collinear ones (it misjudges those by centimetres): their
    segments, in numpy."""
    import igl

    rng = np.random.default_rng(4)
    a, b = rng.uniform(-0.3, 0.3, (2, 30, 3))
    t = rng.uniform(0.2, 0.8, (30, 1))
    side = np.cross(b - a, rng.normal(size=(30, 3)))
    side /= np.linalg.norm(side, axis=1, keepdims=True)
    c = np.concatenate([(a + t * (b - a))[:10], a[10:20], (a + t * (b - a) + 1e-5 * side)[20:]])
    vertices = torch.tensor(np.stack([a, b, c], axis=1).reshape(-1, 3))
    faces = np.arange(90).reshape(-1, 3)
    x = torch.tensor(rng.uniform(-0.4, 0.4, (5000, 3)))
    exact = np.sqrt(igl.point_mesh_squared_distance(x.numpy(), vertices.numpy(), faces[10:])[0])
    p = x.numpy()[:, None]
    for start, end in ((a, b), (b, c), (c, a)):
        edge = (end - start)[:10]
        t = np.clip(((p - start[:10]) * edge).sum(2) / (edge * edge).sum(1), 0, 1)[..., None]
        exact = np.minimum(exact, np.linalg.norm(p - start[:10] - t * edge, axis=2).min(axis=1))
    local = BodyQuery(vertices.float(), faces).local_coords(x.float())
    np.testing.assert_allclose(local.d.abs().double().numpy(), exact, rtol=1e-5, atol=1e-6)
    rows = build_face_tree(vertices.float(), torch.as_tensor(faces)).leaf_rows
    assert (rows.reshape(-1, LEAF_ROWS, LEAF_SIZE)[:, 24] == -1).all()  # every one of them


def test_a_point_just_beyond_a_needles_short_edge_gets_the_nearer_face():
    """A 1 m needle whose tip (corner a) has an angle of 0.095 degrees, just above FLAT, and a
    small plate: the point lies in the needle's plane 1e-5 m beyond its short edge bc and 4.9e-6
    m from the plate. With the needle's tip as the leaf's corner a, u + v (from two long, nearly
    opposite dual vectors) rounded in float32 so that the point read as inside the needle."""
    vertices = torch.tensor([[-0.05261000245809555, -0.45194849371910095, 0.19987551867961884],
                             [-0.2465980052947998, 0.11491768807172775, 1.000519871711731],
                             [-0.24856416881084442, 0.11572029441595078, 1.0016982555389404],
                             [-0.24814604222774506, 0.11604040116071701, 1.0021449327468872],
                             [-0.24870842695236206, 0.11508147418498993, 1.0008140802383423],
                             [-0.24700167775154114, 0.11529872566461563, 1.0010738372802734]], dtype=torch.float32)
    x = torch.tensor([[-0.24795211851596832, 0.11547758430242538, 1.001341462135315]], dtype=torch.float32)
    query = BodyQuery(vertices, np.array([[0, 1, 2], [3, 4, 5]]))
    assert query._finder.find(x, query)[0].tolist() == [1]
    local = query.local_coords(x)
    assert local.face.tolist() == [1] and abs(abs(float(local.d[0])) - 4.9365e-6) < 1e-8


def tree_parts(tree):
    """Per node id: its box (from its parent's row; the root's is None) and its depth, and the
    internal nodes' child ids, read from the FaceTree's rows."""
    nodes = tree.nodes.numpy()
    children = nodes[: tree.first_leaf, 12:14].astype(np.int64)
    node_count = tree.first_leaf + len(tree.slot_faces) // LEAF_SIZE
    boxes = np.full((node_count, 6), np.nan, np.float32)
    depth = np.zeros(node_count, np.int64)
    for parent in range(tree.first_leaf):  # depth first: a parent comes before its children
        for side in range(2):
            boxes[children[parent, side]] = nodes[parent, 6 * side:6 * side + 6]
            depth[children[parent, side]] = depth[parent] + 1
    return boxes, depth, children


def test_every_face_sits_in_one_leaf_slot_inside_its_boxes():
    body = load_body("anny")
    vertices = torch.as_tensor(body.rest().vertices, dtype=torch.float32)
    faces = torch.as_tensor(body.query_faces())
    tree = build_face_tree(vertices, faces)
    slot_faces = tree.slot_faces.long()
    assert sorted(slot_faces[slot_faces >= 0].tolist()) == list(range(len(faces)))
    boxes, depth, children = tree_parts(tree)
    # every node but the root is the child of exactly one internal node, which comes before it
    assert sorted(children.reshape(-1).tolist()) == list(range(1, len(boxes)))
    assert (children > np.arange(tree.first_leaf)[:, None]).all()
    # each leaf's box (stored with its parent) holds the corners of its faces
    leaf = torch.arange(len(slot_faces)) // LEAF_SIZE
    box = torch.from_numpy(boxes[tree.first_leaf + leaf.numpy()])[slot_faces >= 0]
    corners = vertices[faces[slot_faces[slot_faces >= 0]]]
    assert (corners >= box[:, None, :3]).all() and (corners <= box[:, None, 3:]).all()
    # and an internal node's box holds its children's
    inner = np.arange(1, tree.first_leaf)
    for side in range(2):
        child = boxes[children[inner, side]]
        assert (child[:, :3] >= boxes[inner, :3]).all() and (child[:, 3:] <= boxes[inner, 3:]).all()
    assert depth.max() < STACK_SIZE
    # each slot's lane of its leaf's rows: a, the edges ab, bc, ca, a unit normal, and the dual
    # vectors that give back (s, t) of a point a + s ab + t ac of the face's plane; the corners
    # turned (order kept) so that bc is the longest edge
    rows = tree.leaf_rows.reshape(-1, LEAF_ROWS, LEAF_SIZE).permute(0, 2, 1).reshape(-1, LEAF_ROWS)
    lane = rows[slot_faces >= 0].double()
    first = torch.stack([(corners[:, (k + 1) % 3] - corners[:, (k + 2) % 3]).double().norm(dim=1) for k in range(3)],
                        dim=1).argmax(dim=1)
    corners = corners.gather(1, ((first[:, None] + torch.arange(3)) % 3)[:, :, None].expand(-1, 3, 3))
    a, ab, bc, ca = corners[:, 0].double(), *(corners[:, k] - corners[:, j] for j, k in ((0, 1), (1, 2), (2, 0)))
    assert (bc.norm(dim=1) >= torch.maximum(ab.norm(dim=1), ca.norm(dim=1))).all()
    for column, value in ((0, a), (3, ab), (6, bc), (9, ca)):
        np.testing.assert_allclose(lane[:, column:column + 3], value, atol=1e-7)
    normal = lane[:, 12:15]
    np.testing.assert_allclose(normal.norm(dim=1), 1, atol=1e-6)
    assert (torch.einsum("fk,fk->f", normal, ab.double()).abs() < 1e-6).all()
    st = torch.as_tensor(np.random.default_rng(0).uniform(-1, 2, (len(lane), 2)))
    offset = st[:, :1] * ab.double() - st[:, 1:] * ca.double()  # p - a
    np.testing.assert_allclose(torch.stack([torch.einsum("fk,fk->f", offset, lane[:, 15:18]),
                                            torch.einsum("fk,fk->f", offset, lane[:, 18:21])], 1), st, atol=1e-3)
    np.testing.assert_allclose(lane[:, 21] * (ab.double() ** 2).sum(1), 1, rtol=1e-6)
    assert (lane[:, 24] == 1).all() and (rows[slot_faces < 0, 24] == -1).all()  # no Anny face is degenerate


def test_faces_the_area_cost_cannot_tell_apart_still_give_a_shallow_tree():
    """2000 copies of one triangle: every cut costs the same, so each split takes off only the
    first chunk; from MEDIAN_FROM_DEPTH on the halves are equal, so the walk's stack suffices."""
    import igl

    rng = np.random.default_rng(0)
    one = rng.normal(0, 0.1, (3, 3))
    vertices = torch.tensor(np.tile(one, (2000, 1)))
    faces = np.arange(6000).reshape(-1, 3)
    tree = build_face_tree(vertices.float(), torch.as_tensor(faces))
    depth = tree_parts(tree)[1]
    assert MEDIAN_FROM_DEPTH < depth.max() < STACK_SIZE
    x = torch.tensor(rng.uniform(-0.5, 0.5, (2000, 3)))
    exact = np.sqrt(igl.point_mesh_squared_distance(x.numpy(), one, np.array([[0, 1, 2]]))[0])
    local = BodyQuery(vertices.float(), faces).local_coords(x.float())
    np.testing.assert_allclose(local.d.abs().double().numpy(), exact, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("bad", [np.nan, np.inf, 1e39])
def test_corners_without_a_float32_value_are_refused_by_name(bad):
    """A NaN box left no cut to choose (an IndexError); 1e39, a finite float64 coordinate that
    BodyQuery lets through, is inf in float32."""
    vertices, faces = triangle_soup(50, seed=3)
    vertices[7, 1] = bad
    with pytest.raises(ValueError, match="beyond float32's range"):
        build_face_tree(vertices, torch.as_tensor(faces))
    if np.isfinite(bad):
        with pytest.raises(ValueError, match="beyond float32's range"):
            BodyQuery(vertices, faces)
