"""Registration of the real Anny body to clothed synthetic scans with known parameters."""
import json
import warnings

import numpy as np
import pytest
import torch

from bench.synthetic_scans import clothed_scan
from core.body import load_body
from core.register import RegisterOptions, Registration, RegistrationError, register, register_iter
from core.scan.registration import load_body_params
from core.scan.io import without_unused_vertices

# glTF-style Y-up: (x, y, z) Z-up -> (x, z, -y)
Z_TO_Y_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])


@pytest.fixture(scope="module")
def body():
    return load_body("anny")


@pytest.fixture(scope="module")
def walking(body):
    return clothed_scan(body, seed=3, pose="walk")


def test_recovers_a_clothed_walking_scan_given_in_millimetres_y_up(body, walking, tmp_path):
    vertices, faces, truth = walking
    scan = 1000.0 * vertices @ Z_TO_Y_UP.T
    original = scan.copy()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = register(scan, faces, body)
    messages = " ".join(str(w.message) for w in caught)
    assert "mm" in messages and "+Y" in messages  # detected, handled, and said so
    assert "over 5 cm from the scan" not in messages  # a full scan, a skirt and a jacket included
    assert result.scan_scale == pytest.approx(0.001)
    np.testing.assert_array_equal(scan, original)
    # The body is registered in the scan's own (Y-up) frame, in metres.
    expected = truth["vertices"] @ Z_TO_Y_UP.T
    error = np.linalg.norm(result.vertices - expected, axis=1).mean()
    joint_error = np.linalg.norm(result.joints - truth["joints"] @ Z_TO_Y_UP.T, axis=1).mean()
    assert error < 0.02, f"mean vertex error {100 * error:.2f} cm"
    assert joint_error < 0.03, f"mean joint error {100 * joint_error:.2f} cm"
    assert result.diagnostics["inside_fraction"] > 0.9
    # The parameter file round-trips to the same posed body through the body's own FK + LBS.
    again = Registration.from_json(result.to_json(body.bone_names), body)
    np.testing.assert_allclose(again.vertices, result.vertices, atol=1e-6)
    # ... and through the dataset loader, root translation included (here about 3 cm).
    params = tmp_path / "body.json"
    params.write_text(json.dumps(result.to_json(body.bone_names)))
    assert np.linalg.norm(result.translations[0]) > 0.01
    np.testing.assert_allclose(load_body_params(params).posed_vertices(body), result.vertices, atol=1e-6)


def _start(body, truth) -> Registration:
    return Registration("anny", truth["shape"], truth["rotations"], np.zeros((len(body.bone_names), 3)),
                        truth["vertices"], truth["joints"])


def test_landmarks_in_scan_units_pull_the_body(body, walking):
    vertices, faces, truth = walking
    # Start 10 cm off the truth; only the landmarks (given in mm, like the scan) and the priors
    # act, so the body can only come back through them, scaled to metres.
    start = _start(body, truth)
    start.translations[0] = [0.1, 0.0, 0.0]
    ids = np.random.default_rng(0).choice(np.unique(body.query_faces()), 40, replace=False)  # all over the body
    landmarks = {i: 1000.0 * truth["vertices"][i] for i in ids}
    options = RegisterOptions(init_pose="params", init_params=start, landmarks=landmarks, fit_shape=False,
                              iterations=(0, 0, 60), w_cover=0.0, w_inside=0.0, w_attach=0.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        result = register(1000.0 * vertices, faces, body, options)
    moved = np.linalg.norm(result.vertices[ids] - truth["vertices"][ids], axis=1)
    error = np.linalg.norm(result.vertices - truth["vertices"], axis=1).mean()
    assert moved.mean() < 0.01 and error < 0.02, f"landmarks {100 * moved.mean():.2f} cm, body {100 * error:.2f} cm off"
    with pytest.raises(ValueError, match="landmark vertex ids"):
        register(vertices, faces, body, RegisterOptions(landmarks={body.vertex_count: (0.0, 0.0, 0.0)}))


def test_the_last_stage_settles_after_a_stage_that_frees_the_same_parameters(body, walking):
    """Without shape the last stage frees the limbs stage's groups: it still starts its own
    optimiser, whose rates settle to 5 % at its end (the decay that makes results host-free)."""
    from core.register import _Fit, _major_bones, _prepare_scan, _Rig, _ShapeModel, _State

    vertices, faces, truth = walking
    rig, shape_model = _Rig(body, _major_bones(body)), _ShapeModel(body)
    start = _start(body, truth)
    shape_model.linearise(np.array([start.shape.get(name, 0.5) for name in body.shape_names]))
    state = _State.from_registration(start, rig, shape_model)
    fit = _Fit(_prepare_scan(vertices, faces, [], np.random.default_rng(0)), rig, RegisterOptions(), None)
    groups = ("global", "trunk", "limbs")
    fit.run(state, shape_model, 10, groups)  # the limbs stage
    fit.run(state, shape_model, 10, groups, stage_steps=10)  # the whole last stage
    rates = [group["lr"] / group["initial_lr"] for group in fit._optimiser.param_groups]
    np.testing.assert_allclose(rates, 0.05, rtol=1e-9)


def test_refuses_a_sphere(body):
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.85)
    with pytest.raises(RegistrationError, match="does not look like a person"):
        register(sphere.vertices, sphere.faces, body)


def _refine(scan_vertices, scan_faces, body, truth, shift=(0.0, 0.0, 0.0), iterations=20):
    """A short pose-only fit (`iterations` steps) from the true parameters (the body moved by
    `shift`): what a scan's preparation does to the fit."""
    start = _start(body, truth)
    # The root's local translation that moves the whole body by `shift`.
    start.translations[0] = body.rest(truth["shape"]).bone_matrices[0][:3, :3].T @ np.asarray(shift)
    options = RegisterOptions(init_pose="params", init_params=start, fit_shape=False, iterations=(0, 0, iterations))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = register(scan_vertices, scan_faces, body, options)
    return result, " ".join(str(w.message) for w in caught)


@pytest.mark.parametrize("offset", [(0.9, 0.0, 0.0), (0.0, 0.6, 0.0), (3.0, 0.0, 0.0)],
                         ids=["side_by_side", "one_behind", "far_apart"])
def test_refuses_two_people(body, walking, offset):
    vertices, faces, _ = walking
    pair = np.concatenate([vertices, vertices + offset])  # the bounding boxes overlap in both
    with pytest.raises(RegistrationError, match="several people"):
        register(pair, np.concatenate([faces, faces + len(vertices)]), body)


def test_a_floater_does_not_make_the_scan_too_large(walking):
    # Raw scans often hold a stray triangle far off: the size check ignores it, as the loader's units check does.
    from core.register import _check_scan

    vertices, faces, _ = walking
    top = vertices[:, 2].max() + 1.0
    floater = np.array([[0.0, 0.0, top], [0.01, 0.0, top], [0.0, 0.01, top]])
    assert np.ptp(np.concatenate([vertices, floater]), axis=0).max() > 2.6  # over PERSON_SIZE's upper end
    with_floater = np.concatenate([faces, [[len(vertices), len(vertices) + 1, len(vertices) + 2]]])
    assert _check_scan(np.concatenate([vertices, floater]), with_floater, "auto", []) == 1.0


def test_a_separate_garment_over_the_body_is_one_person(body, walking):
    # A multi-object file (body + jacket) is merged by load_scan into separate connected pieces:
    # here the scan's trunk and arms again, 2 cm outside, as a shell of its own (42% of the area).
    import trimesh

    vertices, faces, truth = walking
    centres = vertices[faces].mean(1)
    outward = vertices + 0.02 * trimesh.Trimesh(vertices, faces, process=False).vertex_normals
    shell, shell_faces = without_unused_vertices(outward, faces[(centres[:, 2] > -0.35) & (centres[:, 2] < 0.5)])
    result, messages = _refine(np.concatenate([vertices, shell]),
                               np.concatenate([faces, shell_faces + len(vertices)]), body, truth)
    error = np.linalg.norm(result.vertices - truth["vertices"], axis=1).mean()
    assert error < 0.02, f"mean vertex error {100 * error:.2f} cm"
    assert result.diagnostics["inside_fraction"] > 0.9, messages


@pytest.mark.parametrize("soles", [True, False], ids=["closed", "without_soles"])
def test_an_inside_out_scan_is_turned_with_its_faces(body, walking, soles):
    # Without soles (a scan standing on the floor) the scan is open: the diagnostics' signs then come
    # from the faces' pseudonormals, which only turned faces get right.
    vertices, faces, truth = walking
    if not soles:
        vertices, faces = without_unused_vertices(vertices, faces[vertices[faces][:, :, 2].max(1) > vertices[:, 2].min() + 0.01])
    result, messages = _refine(vertices, faces[:, ::-1], body, truth)
    assert "inwards" in messages
    # The diagnostics' winding numbers see the turned faces: the body is inside, no false warning.
    assert result.diagnostics["inside_fraction"] > 0.9 and "pokes out" not in messages, messages
    assert np.linalg.norm(result.vertices - truth["vertices"], axis=1).mean() < 0.02


def test_a_front_only_scan_away_from_the_origin_keeps_its_orientation(body, walking):
    # The front half of the scan (the body faces -Y), 0.5 m behind the origin: an open surface whose
    # signed volume about the origin is negative though every triangle faces outwards.
    vertices, faces, truth = walking
    front, front_faces = without_unused_vertices(vertices, faces[vertices[faces].mean(1)[:, 1] < vertices[:, 1].mean()])
    shift = np.array([0.0, 0.5, 0.0])
    moved, messages = _refine(front + shift, front_faces, body, truth, shift)
    assert "inwards" not in messages and "not closed" in messages
    assert "of the body is over 5 cm from the scan (a partial scan" in messages
    # The fit does not depend on where the origin is: the same as at the origin, moved.
    at_origin, _ = _refine(front, front_faces, body, truth)
    np.testing.assert_allclose(moved.vertices, at_origin.vertices + shift, atol=1e-6)
    # A front-only scan leaves the depth loosely held (~6 cm off after this short fit from the truth).
    error = np.linalg.norm(moved.vertices - (truth["vertices"] + shift), axis=1).mean()
    assert error < 0.1, f"mean vertex error {100 * error:.2f} cm; {messages}"


def test_a_scan_at_utm_coordinates_is_judged_as_at_the_origin(body, walking):
    """A survey scan in UTM coordinates (~500 km east, 5000 km north): the body's signed distances
    to the scan are taken relative to the scan's centre, where libigl's winding-number sign holds
    (uncentred, most of a well-fitted body read as poking out of the closed scan)."""
    vertices, faces, truth = walking
    shift = np.array([5e5, 5e6, 100.0])
    # The true body, not fitted (no iterations): the same body at both places, so the same diagnostics.
    moved, messages = _refine(vertices + shift, faces, body, truth, shift, iterations=0)
    at_origin, _ = _refine(vertices, faces, body, truth, iterations=0)
    assert "pokes out" not in messages, messages
    del moved.diagnostics["seconds"], at_origin.diagnostics["seconds"]
    assert moved.diagnostics == pytest.approx(at_origin.diagnostics, abs=1e-3)


def test_a_scan_in_two_pieces_one_above_the_other_is_one_person(body, walking):
    """A top and trousers exported as objects of their own, or a body cut at the waist by a gap in
    the scan: neither piece's box holds the other's centre, yet they stand on one footprint."""
    vertices, faces, _ = walking
    centres = vertices[faces].mean(1)[:, 2]
    cut = np.percentile(vertices[:, 2], 55)
    upper, upper_faces = without_unused_vertices(vertices, faces[centres > cut])
    lower, lower_faces = without_unused_vertices(vertices, faces[centres <= cut])
    pieces = np.concatenate([lower, upper]), np.concatenate([lower_faces, upper_faces + len(lower)])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # the cut leaves the pieces open
        first = next(register_iter(*pieces, body, RegisterOptions(init_pose="apose")))
    assert first.message.startswith("trying start 1/")  # past the scan's checks
    # Apart by 0.6 m (one behind the other), the same two pieces are two people.
    behind = np.concatenate([lower, upper + [0.0, 0.6, 0.0]]), pieces[1]
    with pytest.raises(RegistrationError, match="2 separate person-sized parts"):
        next(register_iter(*behind, body, RegisterOptions(init_pose="apose")))


def test_refuses_a_scan_of_unknown_units(body, walking):
    vertices, faces, _ = walking
    with pytest.raises(RegistrationError, match="units"):
        register(vertices * 40.0, faces, body)


def test_cancel_midway_leaves_inputs_and_torch_untouched(body, walking):
    vertices, faces, _ = walking
    vertices, faces = vertices.copy(), faces.copy()
    before_v, before_f, threads = vertices.copy(), faces.copy(), torch.get_num_threads()
    steps = register_iter(vertices, faces, body, RegisterOptions(init_pose="apose"))
    progress = [next(steps) for _ in range(3)]
    steps.close()  # what a caller does when the user cancels
    assert [p.step for p in progress] == [1, 2, 3] and progress[0].total > 3
    np.testing.assert_array_equal(vertices, before_v)
    np.testing.assert_array_equal(faces, before_f)
    assert torch.get_num_threads() == threads


def test_register_command_params_imply_the_params_start(body, walking, tmp_path, capsys, caplog):
    import trimesh

    from core.__main__ import main

    vertices, faces, truth = walking
    trimesh.Trimesh(1000.0 * vertices, faces, process=False).export(tmp_path / "scan.obj")  # in millimetres
    start = _start(body, truth)
    (tmp_path / "start.json").write_text(json.dumps(start.to_json(body.bone_names)))
    command = ["register", "--scan", str(tmp_path / "scan.obj"), "--up", "z", "--out", str(tmp_path / "body.obj"),
               "--params", str(tmp_path / "start.json")]

    assert main([*command, "--init-pose", "tpose"]) == 2  # two different starts asked for
    assert "error: --params starts from that file's pose, but --init-pose tpose" in capsys.readouterr().err
    (tmp_path / "landmarks.json").write_text("[1, 2, 3]")
    assert main([*command, "--landmarks", str(tmp_path / "landmarks.json")]) == 2
    assert f"error: --landmarks {tmp_path / 'landmarks.json'}: the file holds a json list" in capsys.readouterr().err
    for point in ('"123"', "[NaN, 0, 0]"):  # three characters, not three numbers; NaN, which json reads
        (tmp_path / "landmarks.json").write_text(f'{{"12": {point}}}')
        assert main([*command, "--landmarks", str(tmp_path / "landmarks.json")]) == 2
        assert "the point of vertex 12 must be a list of 3 finite numbers" in capsys.readouterr().err
    # A parameter file of the right layout with values of the wrong kinds: one error line naming the file.
    for bad, message in (({"pose": []}, '"pose" must be {"bones"'), ({"shape": {"height": "tall"}}, '"shape" must be'),
                         ({"pose": {"bones": {body.bone_names[3]: ["a", 0, 0]}}}, "rotation of bone"),
                         ({"pose": {"bones": {body.bone_names[3]: [float("nan"), 0, 0]}}}, "3 finite numbers")):
        params = start.to_json(body.bone_names)
        params["body"].update(bad)
        (tmp_path / "bad.json").write_text(json.dumps(params))
        assert main([*command[:-1], str(tmp_path / "bad.json")]) == 2
        error = capsys.readouterr().err
        assert error.startswith(f"error: --params {tmp_path / 'bad.json'}: ") and message in error, error
    # ... and its registration record, and files that are not there or not files (a traceback, or no option named).
    for record in (5, {"diagnostics": [1]}):
        params = {**start.to_json(body.bone_names), "registration": record}
        (tmp_path / "bad.json").write_text(json.dumps(params))
        assert main([*command[:-1], str(tmp_path / "bad.json")]) == 2
        assert f'error: --params {tmp_path / "bad.json"}: "registration" must be' in capsys.readouterr().err
    for option, path, message in (("--params", tmp_path / "none.json", "No such file or directory"),
                                  ("--params", tmp_path, "Is a directory"),
                                  ("--landmarks", tmp_path, "Is a directory")):
        argv = [*command[:-1], str(path)] if option == "--params" else [*command, option, str(path)]
        assert main(argv) == 2
        assert capsys.readouterr().err.startswith(f"error: {option} {path}: {message}")
    # --out names the OBJ: another name is refused, not renamed over whatever has the .obj name.
    assert main([*command[:6], str(tmp_path / "body.v1"), *command[7:]]) == 2
    assert f"error: --out {tmp_path / 'body.v1'} must be an .obj path" in capsys.readouterr().err
    assert not (tmp_path / "body.obj").exists()

    assert main(command) == 0  # --init-pose left at auto
    progress = capsys.readouterr().err
    assert "starting from the given parameters" in progress and "trying start" not in progress
    # The loader's note is logged as it reads the file (stderr on the command line), not repeated.
    assert any("looks like it is in mm" in r.getMessage() for r in caplog.records)
    assert "looks like it is in mm" not in progress, progress
    result = json.loads((tmp_path / "body.json").read_text())
    error = np.linalg.norm(Registration.from_json(result, body).vertices - truth["vertices"], axis=1).mean()
    assert error < 0.02, f"mean vertex error {100 * error:.2f} cm"
    # The files are Z up, and say so: a fit or import reads scan and body upright, as registered.
    from core.scan.layouts import scan_record

    assert result["registration"]["up"] == "z"
    # ... in the scan file's units, and say which: metres per scan unit.
    assert result["registration"]["scan_scale"] == pytest.approx(0.001)
    body_obj = trimesh.load(tmp_path / "body.obj", process=False).vertices
    np.testing.assert_allclose(body_obj, 1000.0 * Registration.from_json(result, body).vertices, atol=1e-5)
    for suffix in (".obj", ".json"):
        (tmp_path / f"body{suffix}").rename(tmp_path / f"scan_smpl{suffix}")
    scan, registered = scan_record(tmp_path / "scan.obj").load()
    np.testing.assert_allclose(scan.vertices, vertices, atol=1e-5)
    assert np.linalg.norm(registered.posed_vertices(body) - truth["vertices"], axis=1).mean() < 0.02


def test_the_t_pose_start_turns_the_upper_arms_level_and_leaves_level_ones_alone(body):
    """Registration's T-pose start turns each upper arm out to its side, and an arm already level
    not at all."""
    from core.body.base import RestPose
    from core.register import tpose_rotations

    rest = body.rest({})
    arms = [i for i, name in enumerate(body.bone_names) if name.startswith("upperarm01")]
    turns = tpose_rotations(body, rest)
    level = rest.bone_matrices.copy()
    for i in arms:
        level[i, :3, :3] = rest.bone_matrices[i, :3, :3] @ turns[i]  # the world frame after the turn
        assert abs(level[i, 2, 1]) < 1e-9 and abs(abs(level[i, 0, 1]) - 1.0) < 1e-9  # along +-x
    again = tpose_rotations(body, RestPose(rest.vertices, level, rest.bone_lengths))
    np.testing.assert_allclose(again, np.repeat(np.eye(3)[None], len(body.bone_names), axis=0), atol=1e-12)
