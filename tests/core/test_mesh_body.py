"""The generic mesh body (core.body.mesh_body) on a four-vertex, two-bone mesh: bad arrays and
bad files are refused with a ValueError naming the problem."""
import numpy as np
import pytest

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
    with pytest.raises(ValueError, match=r"body.npz: its array 'bone_names' does not load .*names saved as a str "
                                         r"array \(np.array\(names, dtype=str\)\)"):
        MeshBody.from_npz(tmp_path / "body.npz")
    np.savez(tmp_path / "body.npz", **ARRAYS)
    (tmp_path / "cut.npz").write_bytes((tmp_path / "body.npz").read_bytes()[:100])
    with pytest.raises(ValueError, match=r"cut.npz is not a readable mesh-body .npz \(.*\); copy or export"):
        MeshBody.from_npz(tmp_path / "cut.npz")
    assert MeshBody.from_npz(tmp_path / "body.npz").bone_names == ["root", "arm"]
