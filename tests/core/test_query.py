"""Local coordinates on the real Anny body: against libigl's exact closest points, gradients,
continuity at ties (edges and vertices), both BVH backends."""
import numpy as np
import pytest
import torch

from core.body import load_body
from core.query import BodyQuery, blend


@pytest.fixture(scope="module")
def posed():
    body = load_body("anny")
    rest = body.rest({"weight": 0.7})
    rotations = torch.eye(3, dtype=torch.float64).repeat(1, len(body.bone_names), 1, 1)
    elbow = body.bone_names.index(next(b for b in body.bone_names if b.startswith("lowerarm")))
    angle = torch.tensor(0.4, dtype=torch.float64)  # no self-contact: the winding sign is exact
    rotations[0, elbow] = torch.tensor([[1, 0, 0], [0, angle.cos(), -angle.sin()], [0, angle.sin(), angle.cos()]])
    vertices = body.pose(rest, rotations)[0]
    return body, vertices, body.query_faces()


def near_surface(vertices, count, sigma=0.03, seed=0):
    rng = np.random.default_rng(seed)
    v = vertices.numpy()
    return torch.tensor(v[rng.integers(0, len(v), count)] + rng.normal(0, sigma, (count, 3)))


@pytest.mark.parametrize("backend", ["warp", "fcpw"])
def test_matches_exact_closest_points(posed, backend):
    import igl

    body, vertices, faces = posed
    query = BodyQuery(vertices, faces, backend=backend)
    x = torch.cat([near_surface(vertices, 3000), torch.tensor([[0.0, 0.0, 3.0], [2.0, -1.0, 0.5]])])
    local = query.local_coords(x)
    squared, face, closest = igl.point_mesh_squared_distance(x.numpy(), vertices.numpy(), faces)
    np.testing.assert_allclose(local.d.abs().numpy(), np.sqrt(squared), atol=1e-5)
    # Where the closest point is well inside one face, that face is the only answer.
    clear = (local.bary > 1e-3).all(dim=1).numpy()
    assert clear.mean() > 0.3
    assert (local.face.numpy()[clear] == face[clear]).mean() > 0.999
    # Sign: negative exactly inside the skin (winding number), away from the surface.
    inside = igl.winding_number(vertices.numpy(), faces, x.numpy()) > 0.5
    far = np.sqrt(squared) > 1e-4
    assert ((local.d.numpy() < 0) == inside)[far].all()
    # The closest point is libigl's, and so is the blend of the reported vertices by the weights
    # (a few near-ties aside: two faces at nearly the same distance); n points from x to it,
    # weights are convex.
    for point in (local.closest, (local.bary[..., None] * vertices[local.vertex_ids]).sum(1)):
        off = np.linalg.norm(point.numpy() - closest, axis=1)
        assert (off > 1e-5).mean() < 3e-3 and off.max() < 1e-3
    # and face, weights and closest point agree exactly, near-ties included
    tri = vertices[query.faces[local.face]]
    np.testing.assert_allclose(local.closest.numpy(), (local.bary[..., None] * tri).sum(1).numpy(), atol=1e-12)
    assert (local.bary >= 0).all() and torch.allclose(local.bary.sum(1), torch.ones(len(x), dtype=x.dtype))
    np.testing.assert_allclose((x + local.d.abs()[:, None] * local.n).numpy(), local.closest.numpy(), atol=1e-6)


def test_internal_shells_are_left_out(posed):
    body, vertices, faces = posed
    assert len(faces) < body.face_count
    used = np.unique(faces)
    assert np.intersect1d(used, body.regions["eyes"]).size == 0
    # Points at the eyeballs' centres land on the skin, not on the eyes.
    eye_centre = vertices[body.regions["eyes"]].mean(0, keepdim=True)
    local = BodyQuery(vertices, faces).local_coords(eye_centre)
    assert not np.isin(local.vertex_ids.numpy(), body.regions["eyes"]).any()


def test_gradients_in_x_for_fixed_faces(posed):
    _, vertices, faces = posed
    query = BodyQuery(vertices, faces)
    x = near_surface(vertices, 40, sigma=0.02, seed=1)
    face_ids = query.closest_faces(x)

    def outputs(points):
        local = query.local_coords(points, face_ids)
        return local.bary, local.d, local.n, local.closest

    assert torch.autograd.gradcheck(outputs, (x.clone().requires_grad_(True),), eps=1e-7, atol=1e-5)


def test_ties_give_the_same_answer_from_every_face(posed):
    """Points closest to an edge or a vertex: each face sharing it gives the same closest point,
    distance, direction and blended features, so the fields do not jump across edges."""
    _, vertices, faces = posed
    query = BodyQuery(vertices, faces)
    codebook = torch.randn(len(vertices), 8, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    # Vertex ties: a point off a skin vertex along its normal, against every face around it;
    # the faces whose closest point is that vertex (several at once) must agree. (Points with two
    # distinct closest points, on the medial axis, are discontinuous for any closest-point map.)
    checked = 0
    for vertex in np.unique(faces[::500, 0]):
        ring = torch.as_tensor(np.flatnonzero((faces == vertex).any(1)))
        for offset in (0.004, -0.004):
            x = (vertices[vertex] + offset * query._vertex_normals[vertex]).expand(len(ring), 3)
            local = query.local_coords(x, ring)
            at_vertex = (local.bary * (local.vertex_ids == vertex)).sum(1) == 1
            tied = at_vertex & (local.d.abs() < local.d.abs().min() + 1e-12)
            if tied.sum() < 3:
                continue
            for values in (local.closest, local.d, local.n, blend(codebook, local)):
                assert (values[tied] - values[tied][0]).abs().max() < 1e-9
            assert torch.sign(local.d[0]) == np.sign(offset)
            checked += 1
    assert checked > 20
    # Crossing a convex edge outside the skin (inside for a concave one): closest point, d and
    # features move continuously from one face through the edge to the other. (Across the
    # bisector of the other side the closest point jumps: that is the medial axis.)
    a_face = 5000
    normals = query._face_normals
    shares = [(b, set(faces[a_face]) & set(faces[b])) for b in np.flatnonzero(np.isin(faces, faces[a_face]).sum(1) == 2)]
    b_face, edge = max(shares, key=lambda item: (normals[a_face] - normals[item[0]]).norm())
    tip = vertices[list(set(faces[b_face]) - edge)[0]]
    convex = float(normals[a_face] @ (tip - vertices[faces[a_face, 0]])) < 0
    centroid = vertices[faces[[a_face, b_face]]].mean(1)
    lift = (normals[a_face] + normals[b_face]) / 2 * (5e-4 if convex else -5e-4)  # below the edge cone
    s = torch.linspace(0, 1, 2001, dtype=torch.float64)[:, None]
    path = centroid[0] + s * (centroid[1] - centroid[0]) + lift
    local = query.local_coords(path)
    assert set(local.face.tolist()) >= {a_face, b_face}
    step = (path[1] - path[0]).norm()
    # Lipschitz bounds: closest point and d move at most as fast as x, n turns at <= 1/|d| rad/m,
    # the features at |codebook| / (smallest edge) per metre; a jump would exceed them.
    edge = min((vertices[faces[f, i]] - vertices[faces[f, (i + 1) % 3]]).norm() for f in (a_face, b_face) for i in range(3))
    bounds = {"closest": 1.0, "d": 1.0, "n": 1.0 / local.d.abs().min(), "features": 3 * codebook.abs().max() / edge}
    fields = {"closest": local.closest, "d": local.d[:, None], "n": local.n, "features": blend(codebook, local)}
    for name, values in fields.items():
        jumps = (values[1:] - values[:-1]).norm(dim=1)
        assert jumps.max() <= 1.5 * bounds[name] * step, name
    # Points closest to that edge (in its wedge, 5 mm off) or to a vertex (off it along its
    # normal) get one face, hence one (u, v), in float64 and in float32 (one warp kernel):
    # the lower id of the edge's two faces, the lowest id around the vertex. Rounding decided it
    # before, and (u, v) flipped from point to point.
    ends = vertices[sorted(set(faces[a_face]) & set(faces[b_face]))]
    side = (normals[a_face] + normals[b_face]) / (normals[a_face] + normals[b_face]).norm() * (1 if convex else -1)
    wedge = ends[0] + torch.linspace(0.2, 0.8, 400, dtype=torch.float64)[:, None] * (ends[1] - ends[0]) + 0.005 * side
    fast_query = BodyQuery(vertices.float(), faces)
    assert set(query.local_coords(wedge).face.tolist()) == {min(a_face, b_face)}
    assert set(fast_query.local_coords(wedge.float()).face.tolist()) == {min(a_face, b_face)}
    lowest = {}
    for face_id, corners in enumerate(faces):
        for vertex in corners:
            lowest.setdefault(int(vertex), face_id)
    checked = 0
    for vertex in np.unique(faces[::300, 0]):
        x = vertices[vertex] + torch.linspace(0.002, 0.008, 50, dtype=torch.float64)[:, None] * query._vertex_normals[vertex]
        local = query.local_coords(x)
        at_vertex = (local.bary * (local.vertex_ids == vertex)).sum(1) == 1
        if not at_vertex.all():  # the vertex is not the closest feature all along (a concave corner)
            continue
        assert set(local.face.tolist()) == {lowest[int(vertex)]}
        assert set(fast_query.local_coords(x.float()).face.tolist()) == {lowest[int(vertex)]}
        checked += 1
    assert checked > 20


def test_a_non_manifold_edge_answers_with_one_face():
    """Three faces on one edge (a fin): points closest to the edge all get its lowest face."""
    angles = np.radians([0, 10, 20])
    vertices = torch.tensor([[0, 0, 0], [0, 0, 1]] + [[np.cos(t), np.sin(t), 0.5] for t in angles], dtype=torch.float64)
    faces = torch.tensor([[2, 0, 1], [0, 1, 3], [4, 1, 0]])  # the fin's faces, corners in different orders
    rng = np.random.default_rng(0)
    x = torch.tensor(np.column_stack([-1 + 0.05 * rng.standard_normal(400), 0.05 * rng.standard_normal(400),
                                      0.2 + 0.6 * rng.random(400)]))
    assert set(BodyQuery(vertices, faces).local_coords(x).face.tolist()) == {0}
    assert set(BodyQuery(vertices.float(), faces).local_coords(x.float()).face.tolist()) == {0}


@pytest.mark.parametrize("shape", ["cap", "needle"])
@pytest.mark.parametrize("sine", [1.05e-3, 2e-3, 1e-2])
def test_slivers_get_exact_distances_in_float32(sine, shape):
    """20 cm slivers with an angle of this sine at their first corner: caps (the third corner
    near the middle of the first edge, the widest angle about twice as flat) and needles (that
    corner their tip), points 1e-8 to 1e-3 m over the centroid. Plane weights from |ab|^2 |ac|^2 -
    (ab.ac)^2 were a centimetre off on the caps at 1.05e-3 and 70 microns at 1e-2 in float32, on
    both paths; from the needles' tips the cross products still left 1.5e-5 m."""
    rng = np.random.default_rng(int(sine * 1e5))
    along = rng.normal(size=(20, 3))
    along /= np.linalg.norm(along, axis=1, keepdims=True)
    side = np.cross(along, rng.normal(size=(20, 3)))
    side /= np.linalg.norm(side, axis=1, keepdims=True)
    a = rng.uniform(-0.3, 0.3, (20, 3))
    reach = 0.1 if shape == "cap" else 0.2
    corners = np.stack([a, a + 0.2 * along, a + reach * (np.sqrt(1 - sine**2) * along + sine * side)], axis=1)
    normal = np.cross(along, side)
    height = rng.choice([-1.0, 1.0], (20, 10)) * 10 ** rng.uniform(-8, -3, (20, 10))  # on the face, where its weights count
    x = corners.mean(axis=1)[:, None] + height[..., None] * normal[:, None]
    for face in range(20):  # one face per body: no neighbour is nearer
        query = BodyQuery(torch.tensor(corners[face], dtype=torch.float32), np.array([[0, 1, 2]]))
        points = torch.tensor(x[face], dtype=torch.float32)
        for local in (query.local_coords(points), query.local_coords(points, torch.zeros(10, dtype=torch.int64))):
            np.testing.assert_allclose(local.d.abs().double().numpy(), np.abs(height[face]), atol=1e-6)


def test_the_border_check_measures_needles_as_the_closest_point_does():
    """Five needles of a 1 m fan (from a helper's review): the tree finds face 2, 6.5 um from x,
    whose closest point is on its border. The kernel's check of the neighbours measured faces 2
    and 3 at 4.2 mm with the Gram-form region test in float32 and moved to face 1, 0.85 mm away."""
    vertices = torch.tensor([[0.30000013, -0.20000008, 1.2000004], [-0.2484974, -1.0361521, 0.9000004],
                             [-0.2474464, -1.0368408, 0.90000045], [-0.2463947, -1.0375282, 0.9000001],
                             [-0.24534167, -1.0382136, 0.89999986], [-0.24428762, -1.0388987, 0.90000015],
                             [-0.24323316, -1.039582, 0.90000045]], dtype=torch.float32)
    faces = np.array([[0, 1, 2], [3, 0, 2], [0, 3, 4], [0, 4, 5], [0, 5, 6]])
    x = torch.tensor([[-0.06750741, -0.7648748, 0.99782234]], dtype=torch.float32)
    exact = BodyQuery(vertices.double(), faces).local_coords(x.double())
    local = BodyQuery(vertices, faces).local_coords(x)
    assert abs(float(exact.d[0]) + 6.4656e-6) < 1e-9 and int(exact.face[0]) in (2, 3)
    assert int(local.face[0]) in (2, 3) and abs(float(local.d[0] - exact.d[0])) < 1e-7


def test_compiled_path_matches_the_torch_path(posed):
    """float32 without gradient goes through one warp kernel (with the spatial ordering of large
    batches); it must give what the exact float64 torch path gives for the same points."""
    _, vertices, faces = posed
    query, exact_query = BodyQuery(vertices.float(), faces), BodyQuery(vertices, faces)
    x = torch.cat([near_surface(vertices, 80_000, seed=3), near_surface(vertices, 100, sigma=0.5, seed=4)])
    assert query._compiled_path(x.float()) and not exact_query._compiled_path(x)
    fast, exact = query.local_coords(x.float()), exact_query.local_coords(x)
    assert torch.equal(query.closest_faces(x.float()), fast.face)
    assert (fast.d - exact.d).abs().max() < 1e-6
    # Ties (closest point on a shared edge or vertex) may go to another face in float32; the
    # closest point is then the same. Float32 resolves a closest point only to about
    # sqrt(eps) |d| where a vertex and an edge (or two faces of a flat crease) nearly tie: tens
    # of microns at a few cm, in a few points in a thousand. Far points (the last 100) have
    # nearly equidistant closest points all over the body.
    moved = (fast.closest - exact.closest).norm(dim=1)[:80_000]
    assert (moved > 1e-5).float().mean() < 3e-3 and moved.max() < 1e-4
    assert (fast.face == exact.face).float().mean() > 0.995  # ties go to one face on both paths
    # The weights on the reported vertices give the exact path's closest point too (same bounds).
    on_vertices = (fast.bary[..., None] * query.vertices[fast.vertex_ids]).sum(1).double()
    off = (on_vertices - exact.closest).norm(dim=1)[:80_000]
    assert (off > 1e-5).float().mean() < 3e-3 and off.max() < 1e-4
    # the kernel's closest point, face and weights agree with each other everywhere
    assert ((fast.bary[..., None] * query.vertices[query.faces[fast.face]]).sum(1) - fast.closest).abs().max() < 1e-6
    assert torch.equal(fast.vertex_ids, query.faces[fast.face])
    assert (fast.bary >= 0).all() and (fast.bary.sum(1) - 1).abs().max() < 1e-6
    assert ((x.float() + fast.d.abs()[:, None] * fast.n) - fast.closest).abs().max() < 1e-5
    with torch.enable_grad():  # a point that wants a gradient takes the torch path
        grad_x = x[:10].float().requires_grad_(True)
        assert query.local_coords(grad_x).d.requires_grad


def test_the_compiled_path_ignores_the_default_dtype(posed):
    """Scripts may set torch's default dtype to float64; the float32 kernel's outputs must not follow it."""
    _, vertices, faces = posed
    query = BodyQuery(vertices.float(), faces)
    x = near_surface(vertices, 20_000, seed=5).float()  # over 4096 per thread: both threads launch
    expected = query.local_coords(x)
    saved = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    try:
        got = query.local_coords(x)
    finally:
        torch.set_default_dtype(saved)
    assert got.d.dtype == torch.float32 and torch.equal(got.face, expected.face) and torch.equal(got.d, expected.d)


def test_an_inference_query_leaves_the_gradients_of_body_vertices_alone(posed):
    """The kernel path under no_grad on vertices that are being optimised: their .grad stays
    None, or an optimiser would step them with its momentum."""
    _, vertices, faces = posed
    body = vertices.float().clone().requires_grad_(True)
    query = BodyQuery(body, faces)
    with torch.no_grad():
        query.local_coords(near_surface(vertices, 10_000).float())
    assert body.grad is None


def test_bad_input_is_refused(posed):
    _, vertices, faces = posed
    query = BodyQuery(vertices, faces)
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        query.local_coords(torch.zeros(4, 2, dtype=torch.float64))
    with pytest.raises(ValueError, match="non-finite"):
        query.closest_faces(torch.tensor([[float("nan"), 0.0, 0.0]]))
    for half in (torch.float16, torch.bfloat16):  # millimetres off, as half-precision vertices (refused too)
        with pytest.raises(ValueError, match=f"query points must be float32 or float64, got {half}"):
            query.local_coords(vertices[:4].to(half))
    with pytest.raises(ValueError, match="more than 1e15 m from every face"):
        query.closest_faces(torch.tensor([[0.0, 0.0, 0.0], [0.0, 2e15, 0.0]]))
    with pytest.raises(ValueError, match="backend"):
        BodyQuery(vertices, faces, backend="open3d")
    with pytest.raises(ValueError, match="outside"):
        BodyQuery(vertices, faces + len(vertices))
    x = near_surface(vertices, 3)
    for ids in ([0, -1, 2], [0, len(faces), 2]):  # -1 would otherwise pick the last face unnoticed
        with pytest.raises(ValueError, match=rf"1 face_ids are not faces of this body \(0 to {len(faces) - 1}\), "
                                             rf"e.g. {ids[1]}"):
            query.local_coords(x, torch.tensor(ids))
    with pytest.raises(ValueError, match="face_ids must be integers .*, got torch.float32: a cast would truncate"):
        query.local_coords(x, torch.tensor([0.9, 1.9, 2.9]))  # faces 0, 1, 2 before
    assert torch.equal(query.local_coords(x, np.array([0, 1, 2], np.int32)).face, torch.tensor([0, 1, 2]))
    broken = vertices.clone()
    broken[[5, 9], 0] = float("nan")  # the faces around them would silently drop out of the tree
    with pytest.raises(ValueError, match="2 body vertices are NaN or infinite"):
        BodyQuery(broken, faces)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
def test_cuda_matches_cpu(posed):
    _, vertices, faces = posed
    x = near_surface(vertices, 5000)
    cpu = BodyQuery(vertices, faces).local_coords(x)
    gpu = BodyQuery(vertices.cuda(), faces).local_coords(x.cuda())
    assert (gpu.d.cpu() - cpu.d).abs().max() < 1e-5
