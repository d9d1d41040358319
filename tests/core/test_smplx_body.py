"""SMPL-X behind the BodyModel interface, on a synthetic file with the official key layout,
against the SMPL-X formula written out here (the generic mesh body: test_mesh_body.py)."""
import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from core.body import FINE_PARTS, load_body
from core.body.smplx_body import SMPLXBody
from tests.core.synthetic_smplx import PARENTS, write_synthetic_smplx


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory):
    folder = tmp_path_factory.mktemp("smplx")
    write_synthetic_smplx(folder / "SMPLX_NEUTRAL.npz")
    return folder


def reference_smplx(data, betas, expression, axis_angle, transl):
    """The SMPL-X forward pass: blend shapes, joint regression, pose correctives, LBS."""
    shapedirs = data["shapedirs"].astype(np.float64)
    v = data["v_template"] + shapedirs[..., :len(betas)] @ betas + shapedirs[..., 300:300 + len(expression)] @ expression
    joints = data["J_regressor"].astype(np.float64) @ v
    rot = Rotation.from_rotvec(axis_angle).as_matrix()
    v = v + (data["posedirs"].reshape(len(v) * 3, -1) @ (rot[1:] - np.eye(3)).ravel()).reshape(-1, 3)
    world = np.zeros((len(PARENTS), 4, 4))
    for j, p in enumerate(PARENTS):
        local = np.eye(4)
        local[:3, :3], local[:3, 3] = rot[j], joints[j] - (joints[p] if p >= 0 else 0)
        world[j] = local if p < 0 else world[p] @ local
    world[:, :3, 3] -= np.einsum("jab,jb->ja", world[:, :3, :3], joints)
    blended = np.einsum("vj,jab->vab", data["weights"].astype(np.float64), world)
    return np.einsum("vab,vb->va", blended[:, :3, :3], v) + blended[:, :3, 3] + transl


def test_pose_matches_the_smplx_formula(model_dir):
    body = SMPLXBody(model_dir)
    data = np.load(model_dir / "SMPLX_NEUTRAL.npz")
    rng = np.random.default_rng(1)
    betas, expression = rng.normal(size=10), rng.normal(size=10)
    shape = {**{f"beta{i}": b for i, b in enumerate(betas)}, **{f"expression{i}": e for i, e in enumerate(expression)}}
    axis_angle = 0.4 * rng.normal(size=(55, 3))
    rest = body.rest(shape)
    rotations = body.rotations(
        global_orient=axis_angle[:1], body_pose=axis_angle[1:22], jaw_pose=axis_angle[22], leye_pose=axis_angle[23],
        reye_pose=axis_angle[24], left_hand_pose=axis_angle[25:40], right_hand_pose=axis_angle[40:],
    )
    translations = torch.zeros(1, 55, 3, dtype=torch.float64)
    translations[0, 0] = torch.tensor([0.1, 0.2, -0.3])
    ours = body.pose(rest, rotations, translations)[0].numpy()
    theirs = reference_smplx(data, betas, expression, axis_angle, np.array([0.1, 0.2, -0.3]))
    np.testing.assert_allclose(ours, theirs, atol=1e-6)  # the file is float32; we renormalise its weights
    assert np.abs(ours - rest.vertices).max() > 0.05  # it did move
    np.testing.assert_allclose(body.pose(rest)[0].numpy(), rest.vertices, atol=1e-12)  # correctives vanish at rest


def test_interface_facts(model_dir):
    body = load_body("smplx", folder=str(model_dir))
    assert body is load_body("smplx", folder=str(model_dir))  # built once
    assert body.vertex_count == 360 and body.face_count == 720 and len(body.bone_names) == 55
    assert list(body.bone_parents) == PARENTS and body.bone_names[22] == "jaw"
    everything = np.concatenate([body.regions[p] for p in FINE_PARTS])
    assert len(everything) == len(np.unique(everything)) == body.vertex_count
    np.testing.assert_allclose(body.skin_weights.sum(1), 1.0)
    np.testing.assert_allclose(body.rest().bone_matrices[:, :3, :3], np.tile(np.eye(3), (55, 1, 1)))
    assert len(body.query_faces()) == body.face_count  # the official release queries all faces
    with pytest.raises(ValueError, match="outside"):
        body.rest({"beta0": 9.0})
    with pytest.raises(ValueError, match="body_pose needs"):
        body.rotations(body_pose=np.zeros(10))


def test_another_folder_or_a_rewritten_file_loads_anew(tmp_path, monkeypatch):
    """load_body keeps one body per model file: a changed $EDITABLE_HUMANS_SMPLX_DIR or a file
    copied over the old one gives the new body, not the one loaded first."""
    for name, rings in (("a", 12), ("b", 8)):
        (tmp_path / name).mkdir()
        write_synthetic_smplx(tmp_path / name / "SMPLX_NEUTRAL.npz", rings=rings)
    monkeypatch.setenv("EDITABLE_HUMANS_SMPLX_DIR", str(tmp_path / "a"))
    first = load_body("smplx")
    assert first.vertex_count == 360 and load_body("smplx") is first
    monkeypatch.setenv("EDITABLE_HUMANS_SMPLX_DIR", str(tmp_path / "b"))
    assert load_body("smplx").vertex_count == 240
    (tmp_path / "b" / "SMPLX_NEUTRAL.npz").replace(tmp_path / "a" / "SMPLX_NEUTRAL.npz")
    monkeypatch.setenv("EDITABLE_HUMANS_SMPLX_DIR", str(tmp_path / "a"))
    assert load_body("smplx").vertex_count == 240


def test_missing_files_name_the_folder_and_files(tmp_path, monkeypatch):
    monkeypatch.setenv("EDITABLE_HUMANS_SMPLX_DIR", str(tmp_path))
    with pytest.raises(FileNotFoundError) as error:
        SMPLXBody(gender="female")
    message = str(error.value)
    assert str(tmp_path) in message and "SMPLX_FEMALE.npz" in message and "SMPLX_NEUTRAL.npz" in message
    assert message.endswith("in that folder (or set EDITABLE_HUMANS_SMPLX_DIR)")
    with pytest.raises(FileNotFoundError) as error:  # a folder given overrides the variable: no point naming it
        SMPLXBody(tmp_path / "given", gender="female")
    assert str(tmp_path / "given") in str(error.value) and str(error.value).endswith("in that folder")
    np.savez(tmp_path / "SMPLX_MALE.npz", v_template=np.zeros((3, 3)))
    with pytest.raises(ValueError, match="lacks the SMPL-X key"):
        SMPLXBody(gender="male")


def test_unreadable_files_are_refused_naming_the_file(tmp_path, model_dir):
    whole = (model_dir / "SMPLX_NEUTRAL.npz").read_bytes()
    (tmp_path / "SMPLX_NEUTRAL.npz").write_bytes(whole[:len(whole) // 2])  # an interrupted copy
    with pytest.raises(ValueError, match=r"SMPLX_NEUTRAL.npz is not a readable SMPL-X .npz \(File is not a zip "
                                         r"file\); copy or export the file again"):
        SMPLXBody(tmp_path)
    np.save(tmp_path / "SMPLX_MALE.npy", np.zeros(3))
    (tmp_path / "SMPLX_MALE.npy").rename(tmp_path / "SMPLX_MALE.npz")
    with pytest.raises(ValueError, match="SMPLX_MALE.npz is not a readable SMPL-X .npz .*single .npy array"):
        SMPLXBody(tmp_path, gender="male")


@pytest.mark.parametrize("key, change, message", [
    ("weights", lambda a: a[:-5], r"weights must have shape \(360, 55\), got \(355, 55\)"),
    ("f", lambda a: a + 10, r"f must be triangles indexing vertices 0..359, got indices 10..369"),
    ("f", lambda a: a + 0.5, r"f must hold integers, got dtype float64"),
    ("J_regressor", lambda a: a[:, :-5], r"J_regressor must have shape \(55, 360\), got \(55, 355\)"),
    ("shapedirs", lambda a: a[:-1], r"shapedirs must have shape \(360, 3, C\), got \(359, 3, 400\)"),
    ("posedirs", lambda a: a[..., :-9], r"posedirs must have shape \(360, 3, 486\), got \(360, 3, 477\)"),
    ("v_template", lambda a: a[:, :2], r"v_template must have shape \(M, 3\), got \(360, 2\)"),
    ("v_template", lambda a: a * np.nan, r"v_template has NaN or infinite values"),
    ("kintree_table", lambda a: a[:, :52], r"kintree_table must have shape \(2, 55\), got \(2, 52\)"),
])
def test_arrays_of_the_wrong_layout_are_refused_at_load(tmp_path, model_dir, key, change, message):
    arrays = dict(np.load(model_dir / "SMPLX_NEUTRAL.npz"))
    np.savez(tmp_path / "SMPLX_NEUTRAL.npz", **{**arrays, key: change(arrays[key])})
    with pytest.raises(ValueError, match=f"SMPLX_NEUTRAL.npz: {message}; is it an official SMPL-X model file"):
        SMPLXBody(tmp_path)


@pytest.mark.parametrize("options, message", [
    (dict(num_betas=-1), r"num_betas=-1: .*SMPLX_NEUTRAL.npz has 300 shape components; use 0 to 300"),
    (dict(num_betas=301), r"num_betas=301: .* has 300 shape components"),
    (dict(num_expressions=101), r"num_expressions=101: .* has 100 expression components; use 0 to 100"),
    (dict(num_betas=2.5), r"num_betas=2.5: "),
])
def test_component_counts_outside_the_file_are_refused(model_dir, options, message):
    with pytest.raises(ValueError, match=message):
        SMPLXBody(model_dir, **options)
    assert len(SMPLXBody(model_dir, num_betas=300, num_expressions=0).shape_names) == 300


def test_pose_runs_on_the_cpu_in_float64(model_dir):
    body = SMPLXBody(model_dir)
    rest = body.rest()
    rotations = body.rotations(body_pose=0.3 * np.ones(63))
    expected = body.pose(rest, rotations)
    posed = body.pose(rest, rotations[0].float(), torch.zeros(55, 3, dtype=torch.float32))  # one unbatched pose
    assert posed.device.type == "cpu" and posed.dtype == torch.float64
    torch.testing.assert_close(posed, expected, atol=1e-6, rtol=0)
    with pytest.raises(ValueError, match=r"translations must have shape \(1, 55, 3\) for smplx, got \(3, 3\)"):
        body.pose(rest, rotations, np.zeros((3, 3)))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
def test_pose_of_cuda_rotations_comes_back_on_the_cpu(model_dir):
    body = SMPLXBody(model_dir)
    rest = body.rest()
    rotations = body.rotations(body_pose=0.3 * np.ones(63))
    posed = body.pose(rest, rotations.cuda(), torch.zeros(1, 55, 3, device="cuda"))
    assert posed.device.type == "cpu"
    torch.testing.assert_close(posed, body.pose(rest, rotations))
