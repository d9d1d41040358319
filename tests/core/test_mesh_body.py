"""The generic mesh body (core.body.mesh_body): built from Anny's own arrays it poses as Anny; on
a four-vertex, two-bone mesh, bad arrays and bad files are refused with a ValueError naming the
problem."""
import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from core.body import load_body
from core.body.mesh_body import MeshBody

ARRAYS = dict(
    vertices=np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1.0]]),
    faces=np.array([[0, 1, 2], [0, 1, 3], [0, 2, 3], [1, 2, 3]]),
    weights=np.array([[1, 0], [1, 0], [0, 1], [0.5, 0.5]]),
    bone_names=np.array(["root", "arm"]),
    bone_parents=np.array([-1, 0]),
    bone_matrices=np.stack([np.eye(4), np.eye(4)]),
)


def test_unreadable_files_are_refused_naming_the_file(tmp_path):
    np.savez(tmp_path / "body.npz", **{**ARRAYS, "bone_names": np.array(["root", "arm"], dtype=object)})
    with pytest.raises(ValueError, match=r"body.npz: its array 'bone_names' holds Python objects, which are not "
                                         r"loaded; export the file again with plain arrays \(names as "
                                         r"np.array\(names, dtype=str\)"):
        MeshBody.from_npz(tmp_path / "body.npz")
    np.savez(tmp_path / "body.npz", **ARRAYS)
    # One array's bytes damaged, the file list intact: that array fails its checksum.
    import struct
    import zipfile

    data = bytearray((tmp_path / "body.npz").read_bytes())
    with zipfile.ZipFile(tmp_path / "body.npz") as archive:
        member = archive.getinfo("weights.npy")
    name_length, extra_length = struct.unpack("<HH", data[member.header_offset + 26:member.header_offset + 30])
    data[member.header_offset + 30 + name_length + extra_length + member.file_size - 1] ^= 0xFF
    (tmp_path / "damaged.npz").write_bytes(bytes(data))
    with pytest.raises(ValueError, match=r"damaged.npz: its array 'weights' does not load \(Bad CRC-32.*\); the "
                                         r"file is damaged: copy or export it again"):
        MeshBody.from_npz(tmp_path / "damaged.npz")
    (tmp_path / "cut.npz").write_bytes((tmp_path / "body.npz").read_bytes()[:100])
    with pytest.raises(ValueError, match=r"cut.npz is not a readable mesh-body .npz \(.*\); copy or export"):
        MeshBody.from_npz(tmp_path / "cut.npz")
    assert MeshBody.from_npz(tmp_path / "body.npz").bone_names == ["root", "arm"]
    np.savez(tmp_path / "bytes.npz", **{**ARRAYS, "bone_names": np.array([b"root", b"arm"])})
    assert MeshBody.from_npz(tmp_path / "bytes.npz").bone_names == ["root", "arm"]


@pytest.mark.parametrize("change, message", [
    (dict(faces=np.zeros((0, 3), int)), r"faces must be triangles indexing vertices 0..3, got none"),
    (dict(faces=ARRAYS["faces"] + 0.7), r"faces must hold integers, got dtype float64"),
    (dict(vertices=np.where(np.eye(4, 3) == 1, np.nan, ARRAYS["vertices"])), r"vertices has NaN or infinite values"),
    (dict(bone_matrices=np.stack([np.eye(4), np.diag([1.0, 0, 1, 1])])),
     r"bone_matrices must be rigid rest frames \(a rotation, no scale, shear or mirror, and a position; last row 0 0 "
     r"0 1\); those of bone\(s\) \['arm'\] are not: apply the scale"),
    # Scaled or mirrored frames posed the skin stretched or turned the wrong way.
    (dict(bone_matrices=np.stack([np.eye(4), np.diag([2.0, 1, 1, 1])])), r"rigid rest frames .* \['arm'\] are not"),
    (dict(bone_matrices=np.stack([np.diag([-1.0, 1, 1, 1]), np.eye(4)])), r"rigid rest frames .* \['root'\] are not"),
    (dict(faces=ARRAYS["faces"][:, ::-1]), r"faces are wound inward \(the mesh encloses -0.167 m\^3, a negative "
                                           r"volume\): flip them"),
    (dict(bone_parents=np.array([1, -1])), r"bone_parents must give, for each bone, -1 or the index of an earlier "
                                           r"bone; bone 0 has parent 1: order the bones parents first"),
    (dict(bone_matrices=np.zeros((2, 4, 4))), r"those of bone\(s\) \['root', 'arm'\] are not"),
    (dict(bone_names=["root", "root"]), r"bone_names must be distinct; \['root'\] appear more than once"),
    (dict(bone_names="ra"), r"bone_names must be a sequence of names, one per bone, got 'ra'"),
    (dict(bone_parts=["torso"]), r"bone_parts must give each of the 2 bones one of \['head', .*\]; got 1 entries$"),
    (dict(bone_parts=["torso", "arm"]), r"got 2 entries, unknown \['arm'\]"),
])
def test_bad_arrays_are_refused(change, message):
    with pytest.raises(ValueError, match=message):
        MeshBody(**{**ARRAYS, **change})


def test_the_body_keeps_its_own_arrays():
    """A caller reusing its buffers moves neither the body nor its topology hash."""
    vertices, faces, matrices = ARRAYS["vertices"].copy(), ARRAYS["faces"].astype(np.int64), ARRAYS["bone_matrices"].copy()
    body = MeshBody(**{**ARRAYS, "vertices": vertices, "faces": faces, "bone_matrices": matrices})
    rest, topology = body.rest().vertices.copy(), body.topology_hash()
    vertices += 5.0
    faces[:] = faces[:, ::-1].copy()
    matrices[:, :3, 3] = 1.0
    assert np.array_equal(body.rest().vertices, rest) and body.topology_hash() == topology


def test_bad_arrays_in_a_file_name_it(tmp_path):
    np.savez(tmp_path / "body.npz", **{**ARRAYS, "bone_parts": np.array(["torso", "arm"])})
    with pytest.raises(ValueError, match=r"body.npz: bone_parts must give each of the 2 bones"):
        MeshBody.from_npz(tmp_path / "body.npz")
    np.savez(tmp_path / "body.npz", **{**ARRAYS, "bone_parts": np.array(["torso", "arms"])})
    regions = MeshBody.from_npz(tmp_path / "body.npz").regions
    assert regions["torso"].tolist() == [0, 1, 3] and regions["arms"].tolist() == [2]


def test_a_rewritten_body_file_loads_anew(tmp_path):
    np.savez(tmp_path / "body.npz", **ARRAYS)
    first = load_body("mesh", path=str(tmp_path / "body.npz"))
    assert load_body("mesh", path=str(tmp_path / "body.npz")) is first
    np.savez(tmp_path / "body.npz", **{**ARRAYS, "vertices": ARRAYS["vertices"] * 2})
    np.testing.assert_allclose(load_body("mesh", path=str(tmp_path / "body.npz")).rest().vertices,
                               ARRAYS["vertices"] * 2)


def test_load_body_without_a_path_names_what_to_pass(tmp_path):
    with pytest.raises(ValueError, match=r"load_body\('mesh'\) takes path= only, the .npz body file: arrays vertices, "
                                         r"faces, weights, bone_names, bone_parents, bone_matrices \(\+ optional "
                                         r"bone_parts\), as MeshBody takes them; got \[\]"):
        load_body("mesh")
    with pytest.raises(ValueError, match=r"takes path= only.*got \['gender', 'path'\]"):  # not silently ignored
        load_body("mesh", path=tmp_path / "body.npz", gender="female")


def test_a_mesh_body_from_anny_s_arrays_poses_as_anny(tmp_path):
    anny = load_body("anny")
    rest = anny.rest()
    arrays = dict(vertices=rest.vertices, faces=anny.faces, weights=anny.dense_skin_weights(),
                  bone_names=np.array(anny.bone_names), bone_parents=anny.bone_parents, bone_matrices=rest.bone_matrices)
    np.savez(tmp_path / "body.npz", **arrays)
    body = load_body("mesh", path=str(tmp_path / "body.npz"))
    assert body.topology_hash() == anny.topology_hash()
    rotations = torch.eye(3, dtype=torch.float64).repeat(1, len(anny.bone_names), 1, 1)
    rotations[0, 5] = torch.as_tensor(Rotation.from_rotvec([0.3, 0.2, 0.1]).as_matrix())
    np.testing.assert_allclose(body.pose(body.rest(), rotations).numpy(), anny.pose(rest, rotations).numpy(), atol=1e-9)
    assert set(body.regions) == set(anny.bone_names)
    with pytest.raises(ValueError, match=r"weights must have shape \(13718, 104\), got \(13718, 3\)"):
        MeshBody(**{**arrays, "weights": arrays["weights"][:, :3]})
    with pytest.raises(ValueError, match="Unknown"):
        body.rest({"height": 0.5})


def test_shape_parameters_must_be_a_mapping():
    """An array of betas gave numpy's "truth value of an array is ambiguous"."""
    body = MeshBody(**ARRAYS)
    with pytest.raises(ValueError, match="a mesh body has no shape parameters, got ndarray"):
        body.rest(np.zeros(10))
