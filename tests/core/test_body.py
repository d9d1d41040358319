"""The Anny body behind the BodyModel interface, on the real Anny model."""
import os
from pathlib import Path

import numpy as np
import pytest
import torch

from core.body import COARSE_REGIONS, FINE_PARTS, load_body


@pytest.fixture(scope="module")
def body():
    return load_body("anny")


def test_anny_topology(body):
    assert body.vertex_count == 13718
    assert body.face_count == 27420
    assert len(body.bone_names) == 104
    assert body.faces.max() == body.vertex_count - 1
    np.testing.assert_allclose(body.skin_weights.sum(1), 1.0, atol=1e-9)


def test_anny_triangles_do_not_depend_on_rounding(body):
    """Every machine splits the quads the same way: the shipped model's topology hash was refused
    on one whose rounding split 14 eyeball quads the other way."""
    from core.body.anny_body import _anny_model, _anny_quads, _split_quads_canonically

    model = _anny_model()
    faces = model.faces.cpu().numpy().astype(np.int64)
    template = model.template_vertices.detach().cpu().numpy()
    assert np.array_equal(_split_quads_canonically(faces, template), body.faces)
    quads = _anny_quads(faces)
    assert np.array_equal(np.sort(_anny_quads(body.faces), 1), np.sort(quads, 1))  # anny's quads, split
    # A few ulps of noise in the template flip a plain comparison of the diagonals (anny's rule)
    # on some quads, and leave the split alone.
    noisy = template * (1 + np.random.default_rng(0).uniform(-4e-16, 4e-16, template.shape))

    def shorter_ac(vertices):
        a, b, c, d = (vertices[quads[:, i]] for i in range(4))
        return np.linalg.norm(a - c, axis=1) < np.linalg.norm(b - d, axis=1)

    assert (shorter_ac(noisy) != shorter_ac(template)).any()
    assert np.array_equal(_split_quads_canonically(faces, noisy), body.faces)
    import json

    from safetensors import safe_open

    with safe_open(Path(__file__).resolve().parents[2] / "models" / "default.safetensors", "pt") as shipped:
        assert body.topology_hash() == json.loads(shipped.metadata()["body"])["topology_hash"]  # the model loads


def test_targets_are_read_as_anny_reads_them(tmp_path):
    """read_target, which stands in for anny's reader during its first build (~150 s -> ~20 s),
    gives anny's tensors bit for bit: a full target, an empty one, one listing a vertex twice."""
    import gzip

    import anny.models.full_model as anny_build
    import roma
    from anny.paths import get_anny_root_dir

    from core.body.anny_body import _anny_model, read_target

    _anny_model()
    assert anny_build.load_blend_shape is not read_target  # anny's own again after the build
    to_metres = roma.Linear(0.1 * roma.euler_to_rotmat("X", [90], degrees=True, dtype=torch.float32))[None]
    macro = Path(get_anny_root_dir()) / "data/mpfb2/targets/macrodetails"
    twice = tmp_path / "twice.target.gz"
    with gzip.open(twice, "wt") as file:
        file.write("3 .5 -1.25 2\n7 1e-3 0 -.75\n3 -2 4.5 .125\n")
    count = 20_000  # above the ids of MakeHuman's base mesh (19,158 vertices, helpers included)
    for target in (macro / "african-female-baby.target.gz",
                   macro / "universal-female-baby-averagemuscle-averageweight.target.gz", twice):
        theirs = anny_build.load_blend_shape(target, count, to_metres, torch.float32)
        ours = read_target(target, count, to_metres, torch.float32)
        assert ours.dtype == theirs.dtype and torch.equal(ours, theirs), target
    last_line = to_metres.apply(torch.tensor([[-2, 4.5, .125]]))[0]
    assert torch.equal(read_target(twice, 10, to_metres, torch.float32)[3], last_line)
    bad = tmp_path / "bad.target.gz"
    with gzip.open(bad, "wt") as file:
        file.write("3 .5 -1.25\n")
    with pytest.raises(ValueError, match="bad.target.gz: not lines of a vertex id below 10 and three offsets"):
        read_target(bad, 10, to_metres, torch.float32)


def test_regions_partition_and_cover(body):
    fine = [body.regions[p] for p in FINE_PARTS]
    assert all(len(r) > 0 for r in fine)
    everything = np.concatenate(fine)
    assert len(everything) == body.vertex_count == len(np.unique(everything))
    upper, lower = body.regions["upper_body"], body.regions["lower_body"]
    assert len(np.intersect1d(upper, lower)) == 0
    assert len(upper) + len(lower) == body.vertex_count
    for name, parts in COARSE_REGIONS.items():
        assert len(body.regions[name]) == sum(len(body.regions[p]) for p in parts)
    rest = body.rest()
    # Heads are above feet, hands are lateral: the segmentation follows the anatomy.
    z = rest.vertices[:, 2]
    assert z[body.regions["head"]].mean() > z[body.regions["torso"]].mean() > z[body.regions["feet"]].mean()
    assert np.abs(rest.vertices[body.regions["hands"], 0]).mean() > np.abs(rest.vertices[body.regions["torso"], 0]).mean()


def test_core_lbs_matches_anny_own_skinning(body):
    from core.body.anny_body import _anny_model

    rest = body.rest({"weight": 0.8, "height": 0.3})
    joints = len(body.bone_names)
    generator = torch.Generator().manual_seed(0)
    axis_angle = 0.3 * torch.randn(1, joints, 3, generator=generator, dtype=torch.float64)
    rotations = torch.linalg.matrix_exp(torch.cross(  # rotation matrices from axis-angle
        axis_angle[..., None, :].expand(1, joints, 3, 3), torch.eye(3, dtype=torch.float64).expand(1, joints, 3, 3), dim=-1))
    translations = torch.zeros(1, joints, 3, dtype=torch.float64)
    translations[0, 0] = torch.tensor([0.1, -0.2, 0.3])
    ours = body.pose(rest, rotations, translations)
    local = torch.eye(4, dtype=torch.float64).repeat(1, joints, 1, 1)
    local[..., :3, :3] = rotations
    local[..., :3, 3] = translations
    world = body.posed_bone_matrices(rest, local)
    with torch.no_grad():
        theirs = _anny_model()(pose_parameters=world, phenotype_kwargs={"weight": 0.8, "height": 0.3},
                               pose_parameterization="world")["vertices"]
    assert (ours - theirs).abs().max().item() < 1e-9
    assert (ours[0] - torch.as_tensor(rest.vertices)).norm(dim=1).max() > 0.1  # it did move


def test_identity_pose_is_rest_and_bad_shape_is_refused(body):
    rest = body.rest()
    np.testing.assert_allclose(body.pose(rest)[0].numpy(), rest.vertices, atol=1e-12)
    with pytest.raises(ValueError, match="outside"):
        body.rest({"height": 1.5})
    with pytest.raises(ValueError, match=r"'height'=nan is outside \[0.0, 1.0\]"):
        body.rest({"height": float("nan")})
    with pytest.raises(ValueError, match=r"anny shape parameter 'height'='tall' is not a number; use a value in "
                                         r"\[0.0, 1.0\]"):
        body.check_shape({"height": "tall"})
    assert body.check_shape({"height": np.float32(0.25), "weight": 1}) == {"height": 0.25, "weight": 1.0}
    with pytest.raises(ValueError, match="Unknown"):
        body.rest({"hieght": 0.5})
    assert body.rest({"height": 1.0}).vertices[:, 2].ptp() > rest.vertices[:, 2].ptp() + 0.1


def test_translations_alone_pose_a_batch(body):
    """rotations=None means rest rotations, as many as the translations ask for; translations of
    another batch layout are refused, not reshaped."""
    rest, joints = body.rest(), len(body.bone_names)
    translations = torch.zeros(3, joints, 3, dtype=torch.float64)
    translations[:, 0] = torch.tensor([[0.0, 0.0, 0.1], [0.2, 0.0, 0.0], [0.0, -0.3, 0.0]])
    posed = body.pose(rest, None, translations)
    identity = torch.eye(3, dtype=torch.float64).expand(3, joints, 3, 3)
    torch.testing.assert_close(posed, body.pose(rest, identity, translations), rtol=0, atol=0)
    lift = torch.tensor([0.2, 0.0, -0.1], dtype=torch.float64)
    torch.testing.assert_close(posed[1] - posed[0], lift.expand_as(posed[0]))
    with pytest.raises(ValueError, match=r"translations must have shape \(4, 104, 3\) for anny, got \(2, 2, 104, 3\)"):
        body.pose(rest, identity[:1].expand(4, joints, 3, 3), torch.zeros(2, 2, joints, 3))


def test_warp_init_drops_only_the_missing_driver_line(capfd):
    """warp's native init writes to file descriptor 2; its missing-driver line is dropped (the
    engine picks its device from torch), anything else it writes is passed on."""
    import subprocess
    import sys

    from core.warp_runtime import _without_driver_warning

    def init():
        os.write(2, b"Warp CUDA warning: Could not find or load the NVIDIA CUDA driver. GPU execution will not be "
                    b"available.\nWarp error: something else\n")

    _without_driver_warning(init)
    assert capfd.readouterr().err == "Warp error: something else\n"
    # The whole CLI on this machine (no NVIDIA driver: warp printed the line once per process).
    done = subprocess.run([sys.executable, "-m", "core", "info"], cwd=Path(__file__).resolve().parents[2],
                          capture_output=True, text=True)
    assert done.returncode == 0 and "CUDA driver" not in done.stderr, done.stderr
