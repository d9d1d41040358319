"""Checkpoint round trip, refusals, corrupt files, and the official `.pth` import against the
official forward pass written out from the paper/config facts."""
import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import igl
import numpy as np
import pytest
import torch

from core.body import load_body
from core.checkpoint import Checkpoint, CheckpointError, load_checkpoint, save_checkpoint
from core.model import DecoderConfig, Dictionary, rgb_decoder, sdf_decoder
from core.official import import_official
from core.train.pca import fit_pca
from tests.core.synthetic_smplx import write_synthetic_smplx

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def anny_checkpoint():
    torch.manual_seed(0)
    body = load_body("anny")
    books = Dictionary.random(3, body.vertex_count)
    stats = fit_pca(books.geometry, 2)
    pca = {"geometry_mean": stats.mean, "geometry_basis": stats.basis, "geometry_std": stats.std}
    return body, Checkpoint.from_decoders(body, sdf_decoder(), rgb_decoder(), books, pca=pca)


def test_decoder_fingerprint_follows_the_decoders_only(tmp_path, anny_checkpoint):
    from dataclasses import replace

    body, checkpoint = anny_checkpoint
    full = load_checkpoint(save_checkpoint(tmp_path / "full.safetensors", checkpoint), body=body)
    compact = load_checkpoint(save_checkpoint(tmp_path / "compact.safetensors", checkpoint, compact=True), body=body)
    assert full.decoder_fingerprint == compact.decoder_fingerprint == checkpoint.decoder_fingerprint
    other_books = replace(checkpoint, dictionary=Dictionary.random(2, body.vertex_count))
    assert other_books.decoder_fingerprint == checkpoint.decoder_fingerprint  # codebooks stay compatible
    state = dict(checkpoint.rgb_state, **{"lout.bias": checkpoint.rgb_state["lout.bias"] + 1e-6})
    assert replace(checkpoint, rgb_state=state).decoder_fingerprint != checkpoint.decoder_fingerprint


def test_round_trip(tmp_path, anny_checkpoint):
    body, checkpoint = anny_checkpoint
    path = save_checkpoint(tmp_path / "model.safetensors", checkpoint)
    loaded = load_checkpoint(path, body=body)
    assert loaded.config == checkpoint.config and loaded.body == checkpoint.body
    assert torch.equal(loaded.dictionary.geometry, checkpoint.dictionary.geometry)
    assert torch.equal(loaded.pca["geometry_basis"], checkpoint.pca["geometry_basis"])
    vertices = torch.as_tensor(body.rest().vertices, dtype=torch.float32)
    x = vertices[::50] + 0.01
    before = checkpoint.avatar(2, vertices, body.query_faces())
    after = loaded.avatar(2, vertices, body.query_faces())
    assert torch.equal(before.sdf(x), after.sdf(x)) and torch.equal(before.rgb(x), after.rgb(x))
    # Subject bodies given as numpy (what RestPose holds) are taken as tensors.
    bodies = np.stack([body.rest().vertices.astype(np.float32)] * checkpoint.dictionary.subjects)
    with_bodies = dataclasses.replace(checkpoint, subject_vertices=bodies)
    reloaded = load_checkpoint(save_checkpoint(tmp_path / "bodies.safetensors", with_bodies), body=body)
    np.testing.assert_array_equal(reloaded.subject_vertices.numpy(), bodies)
    with pytest.raises(IndexError, match="3 subjects"):
        loaded.avatar(3, vertices, body.query_faces())


def torus_body():
    """An 80-vertex mesh body: small enough for checkpoints built per test."""
    from core.body.mesh_body import MeshBody
    from tests.core.synthetic_smplx import torus

    vertices, faces = torus(8, 10)
    return MeshBody(vertices, faces, np.ones((len(vertices), 1)), ["root"], [-1], np.eye(4)[None])


@pytest.mark.parametrize("parts, problem", [
    ({"dictionary": Dictionary.random(2, 50)}, "the codebooks have 50 rows (vertices) but the body identity says 80 vertices"),
    ({"dictionary": Dictionary(torch.zeros(2, 80, 16), torch.zeros(2, 80, 16))},
     "the codebooks are 16 features wide but the decoder config's feature_dim is 32"),
    ({"subject_vertices": torch.zeros(3, 80, 3)}, "subject_vertices has shape (3, 80, 3), expected (2, 80, 3)"),
    ({"pca": {"geometry_mean": torch.zeros(5)}}, "pca.geometry_mean has shape (5,), expected (80, 32)"),
    ({"dictionary": Dictionary(torch.zeros(2, 80, 32, dtype=torch.int32), torch.zeros(2, 80, 32))},
     "dictionary.geometry (torch.int32) hold integers, not features or weights"),
    # weights of another config (e.g. a config replaced after training), and none at all
    ({"config": DecoderConfig(hidden_dim=16)}, "the sdf decoder weights do not fit the decoder config "
     "(layers.0.weight (128, 65) instead of (16, 65), layers.0.bias (128,) instead of (16,), layers.1.weight (128, 128) "
     "instead of (16, 16))"),
    ({"rgb_state": {}}, "the rgb decoder weights do not fit the decoder config (no embedder.bands, layers.0.bias, "
     "layers.0.weight and 8 more)"),
    ({"pca": {"geometry_mean": torch.zeros(80, 32), "geometry_std": torch.ones(2)}},
     "pca.geometry has mean, std but not basis"),
    ({"pca": {"geometry_mean": torch.zeros(80, 32), "geometry_basis": torch.zeros(2, 80, 32), "geometry_std": torch.ones(3)}},
     "pca.geometry_basis has shape (2, 80, 32) and pca.geometry_std (3,), expected (D, 80, 32) and (D,)"),
    ({"dictionary": Dictionary(torch.zeros(2, 80, 32), torch.full((2, 80, 32), float("nan")))},
     "dictionary.texture hold NaN or infinite values"),
])
def test_parts_that_disagree_are_refused_before_saving_and_on_loading(tmp_path, monkeypatch, parts, problem):
    good = Checkpoint.from_decoders(torus_body(), sdf_decoder(), rgb_decoder(), Dictionary.random(2, 80))
    bad = dataclasses.replace(good, **parts)
    path = tmp_path / "bad.safetensors"
    with pytest.raises(CheckpointError) as error:
        save_checkpoint(path, bad)
    assert str(error.value).startswith(f"Cannot save the checkpoint {path}: {problem}; nothing was written")
    assert not path.exists()
    # The same file written by a tool that does not check: loading names the file and the problem.
    monkeypatch.setattr(Checkpoint, "inconsistency", lambda self: None)
    save_checkpoint(path, bad)
    monkeypatch.undo()
    with pytest.raises(CheckpointError) as error:
        load_checkpoint(path)
    assert str(error.value).startswith(f"{path} is inconsistent: {problem}; it was written by another tool or is damaged")


def test_a_body_identity_with_a_string_count_is_refused_naming_the_field(tmp_path):
    from safetensors import safe_open
    from safetensors.torch import save_file

    checkpoint = Checkpoint.from_decoders(torus_body(), sdf_decoder(), rgb_decoder(), Dictionary.random(2, 80))
    path = save_checkpoint(tmp_path / "model.safetensors", checkpoint)
    with safe_open(str(path), framework="pt") as handle:
        metadata, tensors = handle.metadata(), {key: handle.get_tensor(key) for key in handle.keys()}
    metadata["body"] = metadata["body"].replace('"vertex_count": 80', '"vertex_count": "80"')
    save_file(tensors, str(path), metadata=metadata)
    with pytest.raises(CheckpointError, match="is inconsistent: the body identity's vertex_count is '80' \\(str\\), not int"):
        load_checkpoint(path)
    # A config of another tool's types: refused on loading, not in torch when the decoders are built.
    for field, value, message in (("hidden_dim", 128.0, "DecoderConfig.hidden_dim must be an integer, got 128.0"),
                                  ("codebook_std", "0.1", "DecoderConfig.codebook_std must be a number, got '0.1'")):
        config = json.loads(metadata["config"])
        save_file(tensors, str(path), metadata={**metadata, "config": json.dumps({**config, field: value})})
        with pytest.raises(CheckpointError, match=message):
            load_checkpoint(path)


def test_a_loaded_model_decodes_in_float32_whatever_the_default_dtype(tmp_path, anny_checkpoint):
    """A script may set torch's default dtype to float64: the decoders still match the stored
    float32 codebooks, and one tensor used for both codebooks saves."""
    body, checkpoint = anny_checkpoint
    shared = dataclasses.replace(checkpoint, dictionary=Dictionary(checkpoint.dictionary.geometry,
                                                                   checkpoint.dictionary.geometry), pca={})
    loaded = load_checkpoint(save_checkpoint(tmp_path / "shared.safetensors", shared), body=body)
    assert torch.equal(loaded.dictionary.texture, checkpoint.dictionary.geometry)
    vertices = torch.as_tensor(body.rest().vertices, dtype=torch.float32)
    expected = loaded.avatar(1, vertices, body.query_faces()).sdf(vertices[::50] + 0.01)
    saved = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    try:
        sdf = loaded.avatar(1, vertices, body.query_faces()).sdf(vertices[::50] + 0.01)
    finally:
        torch.set_default_dtype(saved)
    assert sdf.dtype == torch.float32 and torch.equal(sdf, expected)


def test_other_topology_is_refused(tmp_path, anny_checkpoint):
    _, checkpoint = anny_checkpoint
    path = save_checkpoint(tmp_path / "model.safetensors", checkpoint)
    smplx = load_body("smplx", folder=str(write_synthetic_smplx(tmp_path / "SMPLX_NEUTRAL.npz").parent))
    with pytest.raises(CheckpointError) as error:
        load_checkpoint(path, body=smplx)
    assert "anny (13718 vertices, 27420 faces" in str(error.value) and "smplx (360 vertices, 720 faces" in str(error.value)


def test_corrupt_files_are_refused_clearly(tmp_path, anny_checkpoint):
    _, checkpoint = anny_checkpoint
    path = save_checkpoint(tmp_path / "model.safetensors", checkpoint)
    data = path.read_bytes()
    (tmp_path / "cut.safetensors").write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="truncated or corrupt"):
        load_checkpoint(tmp_path / "cut.safetensors")
    (tmp_path / "noise.safetensors").write_bytes(b"\x13\x00\x00\x00\x00\x00\x00\x00{not json at all}")
    with pytest.raises(CheckpointError, match="truncated or corrupt"):
        load_checkpoint(tmp_path / "noise.safetensors")
    with pytest.raises(CheckpointError, match="No checkpoint"):
        load_checkpoint(tmp_path / "missing.safetensors")
    from safetensors.torch import save_file

    save_file({"x": torch.zeros(1)}, str(tmp_path / "other.safetensors"), metadata={"format": "something"})
    with pytest.raises(CheckpointError, match="not an Editable Humans checkpoint .*import-official"):
        load_checkpoint(tmp_path / "other.safetensors")
    save_file({"x": torch.zeros(1)}, str(tmp_path / "v9.safetensors"),
              metadata={"format": "editable-humans-checkpoint", "version": "9"})
    with pytest.raises(CheckpointError, match="version 9.* reads only version 1: update Editable Humans, or train "
                                              "the model again"):
        load_checkpoint(tmp_path / "v9.safetensors")


def test_saving_and_loading_draw_nothing_from_torch_s_generator(tmp_path, anny_checkpoint):
    """A seeded script goes on with the same random numbers after a save, load or decoders()."""
    _, checkpoint = anny_checkpoint
    torch.manual_seed(5)
    expected = torch.rand(4)
    torch.manual_seed(5)
    loaded = load_checkpoint(save_checkpoint(tmp_path / "model.safetensors", checkpoint))
    sdf, _ = loaded.decoders()
    assert torch.equal(torch.rand(4), expected)
    assert all(torch.equal(value, checkpoint.sdf_state[key]) for key, value in sdf.state_dict().items())


def test_a_byte_damaged_inside_the_data_is_refused_by_the_digest(tmp_path, anny_checkpoint):
    from safetensors import safe_open
    from safetensors.torch import save_file

    body, checkpoint = anny_checkpoint
    path = save_checkpoint(tmp_path / "model.safetensors", checkpoint)
    data = bytearray(path.read_bytes())
    data[-3] ^= 0x40  # a bit of the last tensor's data: the header still reads
    damaged = tmp_path / "damaged.safetensors"
    damaged.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="damaged.safetensors is damaged: its data does not match the digest"):
        load_checkpoint(damaged)
    # A file saved before the digest existed (the shipped model is one) loads unchecked.
    with safe_open(str(path), framework="pt") as handle:
        metadata, tensors = handle.metadata(), {key: handle.get_tensor(key) for key in handle.keys()}
    del metadata["digest"]
    save_file(tensors, str(tmp_path / "older.safetensors"), metadata=metadata)
    older = load_checkpoint(tmp_path / "older.safetensors", body=body)
    assert torch.equal(older.dictionary.texture, checkpoint.dictionary.texture)


def test_a_failed_save_is_an_os_error_naming_the_path_and_leaves_nothing(tmp_path, anny_checkpoint, monkeypatch):
    _, checkpoint = anny_checkpoint
    folder = tmp_path / "models"
    folder.mkdir()
    with pytest.raises(IsADirectoryError, match=f"{folder} is a folder; give a file name such as"):
        save_checkpoint(folder, checkpoint)
    missing = tmp_path / "nowhere" / "model.safetensors"
    with pytest.raises(OSError, match=f"Cannot write the checkpoint {missing} .*check that its folder exists"):
        save_checkpoint(missing, checkpoint)

    def full_disk(source, target):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "replace", full_disk)
    with pytest.raises(OSError, match="No space left"):
        save_checkpoint(folder / "model.safetensors", checkpoint)
    assert list(tmp_path.rglob("*")) == [folder]


def test_a_saved_checkpoint_has_the_mode_the_umask_gives(tmp_path, anny_checkpoint):
    _, checkpoint = anny_checkpoint
    for umask in (0o022, 0o002, 0o077):
        previous = os.umask(umask)
        try:
            path = save_checkpoint(tmp_path / "model.safetensors", checkpoint)
        finally:
            os.umask(previous)
        assert path.stat().st_mode & 0o777 == 0o666 & ~umask, oct(umask)


def test_export_model_refuses_its_source_and_a_folder_in_one_line(tmp_path, anny_checkpoint):
    _, checkpoint = anny_checkpoint
    source = save_checkpoint(tmp_path / "model.safetensors", checkpoint)
    original = source.read_bytes()
    folder = tmp_path / "shipped"
    folder.mkdir()

    def export(target):
        return subprocess.run([sys.executable, str(ROOT / "scripts" / "export_model.py"), str(source), str(target)],
                              capture_output=True, text=True)

    same = export(tmp_path / "." / "model.safetensors")
    assert same.returncode == 2 and "is the source file" in same.stderr, same.stderr
    assert source.read_bytes() == original
    into_folder = export(folder)
    assert into_folder.returncode != 0 and "Traceback" not in into_folder.stderr, into_folder.stderr
    assert into_folder.stderr.strip().splitlines() == [f"error: Cannot save the checkpoint: {folder} is a folder; "
                                                       f"give a file name such as {folder / 'model.safetensors'}"]
    assert list(folder.iterdir()) == []
    shipped = export(folder / "default.safetensors")
    assert shipped.returncode == 0, shipped.stderr
    assert load_checkpoint(folder / "default.safetensors").dictionary.subjects == 3


def test_export_model_keeps_the_first_entries_and_every_subject_s_statistics(tmp_path, anny_checkpoint):
    body, checkpoint = anny_checkpoint
    source = save_checkpoint(tmp_path / "model.safetensors", checkpoint)
    script = [sys.executable, str(ROOT / "scripts" / "export_model.py")]
    done = subprocess.run([*script, str(source), str(tmp_path / "two.safetensors"), "--entries", "2"],
                          capture_output=True, text=True)
    assert done.returncode == 0 and done.stdout.startswith(f"{tmp_path / 'two.safetensors'}: 2 of 3 entries"), done
    two = load_checkpoint(tmp_path / "two.safetensors", body=body)
    assert two.dictionary.subjects == 2 and two.decoder_fingerprint == checkpoint.decoder_fingerprint
    step = checkpoint.dictionary.geometry[:2].abs().amax(dim=-1, keepdim=True) / 127  # int8, a scale per row
    assert ((two.dictionary.geometry - checkpoint.dictionary.geometry[:2]).abs() <= step).all()
    assert torch.allclose(two.pca["geometry_std"], checkpoint.pca["geometry_std"])  # of all 3 subjects, kept float
    without = save_checkpoint(tmp_path / "no_pca.safetensors", dataclasses.replace(checkpoint, pca={}))
    refused = subprocess.run([*script, str(without), str(tmp_path / "x.safetensors")], capture_output=True, text=True)
    assert refused.returncode == 1 and refused.stderr.strip() == (f"error: {without} has no PCA statistics (trained on "
                                                                  f"< 2 subjects): sampling would not work")
    assert not (tmp_path / "x.safetensors").exists()


def official_state(generator, subjects, vertices, frequencies, out):
    """One of the release's state dicts, with its key names and shapes."""
    pe = 3 * (1 + 2 * frequencies)
    shapes = {"decoder.layers.0": (128, pe + 32), "decoder.layers.1": (128, 128), "decoder.layers.2": (128, 131),
              "decoder.layers.3": (128, 128), "decoder.lout": (out, 128)}
    state = {"dictionary.feature_codebooks": 0.1 * torch.randn(subjects, vertices, 32, generator=generator),
             "embedder.bands": 2.0 ** torch.linspace(0, frequencies - 1, frequencies)}
    for name, shape in shapes.items():
        state[f"{name}.weight"] = torch.randn(*shape, generator=generator) / shape[1] ** 0.5
        state[f"{name}.bias"] = 0.1 * torch.randn(shape[0], generator=generator)
    return state


def official_forward(state, x, vertices, faces, sigmoid):
    """Sec. 3.1 + the release's config, in float64: closest point (libigl), x_l = (w1, w2, d) with
    d < 0 inside (winding number), n = normalize(x_c - x), PE [x, sin(x b), cos(x b)] band-major,
    input [PE(x_l), f], n appended before layer 2, ReLU, linear or sigmoid output."""
    sq, face, closest = igl.point_mesh_squared_distance(x, vertices, faces)
    tri = vertices[faces[face]]
    bary = igl.barycentric_coordinates(closest, tri[:, 0].copy(), tri[:, 1].copy(), tri[:, 2].copy())
    inside = igl.winding_number(vertices, faces, x) > 0.5
    d = np.where(inside, -1, 1) * np.sqrt(sq)
    n = (closest - x) / np.maximum(np.linalg.norm(closest - x, axis=1, keepdims=True), 1e-6)
    book = state["dictionary.feature_codebooks"][1].double().numpy()
    features = np.einsum("nk,nkf->nf", bary, book[faces[face]])
    x_l = np.concatenate([bary[:, 1:], d[:, None]], axis=1)
    bands = state["embedder.bands"].double().numpy()
    wound = (x_l[:, None, :] * bands[None, :, None]).reshape(len(x), -1)
    h = np.concatenate([x_l, np.sin(wound), np.cos(wound), features], axis=1)
    for i in range(4):
        if i == 2:
            h = np.concatenate([h, n], axis=1)
        w, b = (state[f"decoder.layers.{i}.{k}"].double().numpy() for k in ("weight", "bias"))
        h = np.maximum(h @ w.T + b, 0)
    out = h @ state["decoder.lout.weight"].double().numpy().T + state["decoder.lout.bias"].double().numpy()
    return (1 / (1 + np.exp(-out)) if sigmoid else out), bary, face


def test_official_import_reproduces_the_official_forward_pass(tmp_path):
    # The official topology: 10,475 SMPL-X vertices (a 25 x 419 torus with the SMPL-X key layout).
    folder = write_synthetic_smplx(tmp_path / "SMPLX_NEUTRAL.npz", rings=25, segments=419, components=20).parent
    body = load_body("smplx", folder=str(folder))
    assert body.vertex_count == 10475
    generator = torch.Generator().manual_seed(3)
    raw = {"sdf": official_state(generator, 2, 10475, 5, 1), "rgb": official_state(generator, 2, 10475, 10, 3)}
    torch.save(raw, tmp_path / "official.pth")
    checkpoint = import_official(tmp_path / "official.pth", body)
    assert checkpoint.config == DecoderConfig() and checkpoint.dictionary.subjects == 2
    # Random avatars from the import's PCA: of two subjects, on the line through their codebooks.
    from core.workflow.edit import sample_codebooks

    geometry, texture = sample_codebooks(checkpoint, 4, 5)
    for sampled, books in ((geometry, checkpoint.dictionary.geometry), (texture, checkpoint.dictionary.texture)):
        along = books[1] - books[0]
        offset = sampled - books.mean(0)
        assert offset.norm() > 0.1 * along.norm()  # not the mean itself
        share = (offset * along).sum() / along.square().sum()
        torch.testing.assert_close(offset, share * along, atol=1e-3, rtol=0)  # entries ~0.1: float32 SVD
    # ... survives our own format, then predicts like the release for subject 1.
    checkpoint = load_checkpoint(save_checkpoint(tmp_path / "imported.safetensors", checkpoint), body=body)
    vertices = body.rest().vertices
    avatar = checkpoint.avatar(1, torch.as_tensor(vertices), body.query_faces()).double()
    rng = np.random.default_rng(0)
    x = vertices[rng.integers(0, len(vertices), 2000)] + rng.normal(0, 0.02, (2000, 3))
    sdf_ref, bary, face = official_forward(raw["sdf"], x, vertices, body.faces, sigmoid=False)
    rgb_ref, _, _ = official_forward(raw["rgb"], x, vertices, body.faces, sigmoid=True)
    # Same face, or a tie broken differently: compare where the closest point is inside a face.
    clear = (bary > 1e-4).all(1) & (avatar.local(torch.as_tensor(x)).face.numpy() == face)
    assert clear.mean() > 0.5
    np.testing.assert_allclose(avatar.sdf(torch.as_tensor(x)).numpy()[clear], sdf_ref[clear, 0], atol=1e-5)
    np.testing.assert_allclose(avatar.rgb(torch.as_tensor(x)).numpy()[clear], rgb_ref[clear], atol=1e-5)
    assert np.abs(sdf_ref).std() > 0.05  # not a trivially flat field

    # Wrong files are refused with the reason.
    torch.save({"sdf": raw["sdf"]}, tmp_path / "half.pth")
    with pytest.raises(CheckpointError, match=r"no \['sdf'\] and \['rgb'\]"):
        import_official(tmp_path / "half.pth", body)
    with pytest.raises(CheckpointError, match="10475 vertices"):
        import_official(tmp_path / "official.pth", load_body("anny"))
    torch.save({"sdf": raw["sdf"], "rgb": official_state(generator, 3, 10475, 10, 3)}, tmp_path / "uneven.pth")
    with pytest.raises(CheckpointError) as error:
        import_official(tmp_path / "uneven.pth", body)
    assert str(error.value).startswith(f"{tmp_path / 'uneven.pth'}: its ['sdf'] and ['rgb'] dictionary.feature_codebooks "
                                       f"do not match (geometry and texture codebooks must both be (N, M, F); got "
                                       f"(2, 10475, 32) and (3, 10475, 32))")
    with pytest.raises(CheckpointError, match=r"Cannot import .*official.pth: subject_vertices has shape \(3, 10475, 3\), "
                                              r"expected \(2, 10475, 3\)"):
        import_official(tmp_path / "official.pth", body, subject_vertices=torch.zeros(3, 10475, 3))
    broken = {"sdf": raw["sdf"], "rgb": dict(raw["rgb"])}
    broken["rgb"]["dictionary.feature_codebooks"] = raw["rgb"]["dictionary.feature_codebooks"].clone()
    broken["rgb"]["dictionary.feature_codebooks"][1, 7, 3] = float("nan")
    torch.save(broken, tmp_path / "nan.pth")  # named before its PCA is computed (an SVD of NaN fails)
    with pytest.raises(CheckpointError, match=r"Cannot import .*nan.pth: dictionary.texture hold NaN or infinite"):
        import_official(tmp_path / "nan.pth", body)
    (tmp_path / "cut.pth").write_bytes((tmp_path / "official.pth").read_bytes()[:5000])
    with pytest.raises(CheckpointError, match="truncated or corrupt"):
        import_official(tmp_path / "cut.pth", body)


def test_info_command(tmp_path, anny_checkpoint, capsys):
    from core.__main__ import main

    _, checkpoint = anny_checkpoint
    path = save_checkpoint(tmp_path / "model.safetensors", checkpoint)
    assert main(["info", "--checkpoint", str(path)]) == 0
    out = capsys.readouterr().out
    assert "anny (13718 vertices, 27420 faces" in out and "3 subjects x 13718 vertices x 32 features" in out
    assert '"sdf_frequencies": 5' in out and "geometry_basis" in out
    assert main(["info"]) == 0
    assert "26692 faces in closest-point queries" in capsys.readouterr().out


def test_info_offers_what_each_body_kind_needs(tmp_path, monkeypatch, capsys):
    from core.__main__ import main

    body = torus_body()
    npz = tmp_path / "torus.npz"
    np.savez(npz, vertices=body.rest().vertices, faces=body.faces, weights=np.ones((80, 1)), bone_names=np.array(["root"]),
             bone_parents=np.array([-1]), bone_matrices=np.eye(4)[None])
    config = DecoderConfig(feature_dim=16)
    narrow = Checkpoint.from_decoders(body, sdf_decoder(config), rgb_decoder(config), Dictionary.random(2, 80, config))
    path = save_checkpoint(tmp_path / "narrow.safetensors", narrow)
    assert main(["info", "--checkpoint", str(path), "--body", "mesh", "--mesh-npz", str(npz)]) == 0
    out = capsys.readouterr().out
    assert "body: mesh (80 vertices, 160 faces" in out and "(matches the given body)" in out
    assert "2 subjects x 80 vertices x 16 features" in out
    folder = write_synthetic_smplx(tmp_path / "SMPLX_NEUTRAL.npz").parent
    assert main(["info", "--body", "smplx", "--smplx-dir", str(folder), "--gender", "neutral"]) == 0
    assert "body: smplx (360 vertices, 720 faces" in capsys.readouterr().out
    # Codebooks narrower than the config's feature_dim: refused at load, naming the file and both widths.
    monkeypatch.setattr(Checkpoint, "inconsistency", lambda self: None)
    wide = save_checkpoint(tmp_path / "wide.safetensors", dataclasses.replace(narrow, config=DecoderConfig()))
    monkeypatch.undo()
    for argv, message in ((["--body", "mesh"], "error: --body mesh needs --mesh-npz FILE: the mesh body's .npz, with "
                                                "the arrays vertices, faces, weights"),
                          (["--mesh-npz", str(npz)], f"error: --mesh-npz {npz} is the mesh body's file: add --body mesh"),
                          (["--body", "mesh", "--mesh-npz", str(npz), "--gender", "female"],
                           "error: --gender female is for the SMPL-X body: add --body smplx"),
                          (["--checkpoint", str(wide)], f"error: {wide} is inconsistent: the codebooks are 16 features "
                                                        f"wide but the decoder config's feature_dim is 32")):
        assert main(["info", *argv]) == 2, argv
        captured = capsys.readouterr()
        assert captured.err.startswith(message) and not captured.out, (argv, captured)
    with pytest.raises(SystemExit):
        main(["info", "--body", "cube"])
    assert "invalid choice: 'cube' (choose from 'anny', 'smplx', 'mesh')" in capsys.readouterr().err


def test_import_official_command_writes_a_checkpoint_that_predicts_like_the_import(tmp_path, capsys):
    from core.__main__ import main

    folder = write_synthetic_smplx(tmp_path / "SMPLX_NEUTRAL.npz", rings=25, segments=419, components=20).parent
    body = load_body("smplx", folder=str(folder))
    generator = torch.Generator().manual_seed(3)
    torch.save({"sdf": official_state(generator, 2, 10475, 5, 1), "rgb": official_state(generator, 2, 10475, 10, 3)},
               tmp_path / "official.pth")
    out = tmp_path / "models" / "imported.safetensors"
    assert main(["import-official", str(tmp_path / "official.pth"), "--out", str(out), "--smplx-dir", str(folder)]) == 0
    assert f"-> {out}: 2 subjects, bound to smplx (10475 vertices" in capsys.readouterr().out
    written, imported = load_checkpoint(out, body=body), import_official(tmp_path / "official.pth", body)
    assert written.config == imported.config and written.body == imported.body
    vertices = torch.as_tensor(body.rest().vertices, dtype=torch.float32)
    x = vertices[::40] + 0.01 * torch.randn(len(vertices[::40]), 3, generator=generator)
    for subject in (0, 1):
        ours, theirs = written.avatar(subject, vertices, body.query_faces()), imported.avatar(subject, vertices, body.query_faces())
        assert torch.equal(ours.sdf(x), theirs.sdf(x)) and torch.equal(ours.rgb(x), theirs.rgb(x))
    assert ours.sdf(x).std() > 0.05  # not a trivially flat field

    # Bad input: one error line each, exit 2, nothing written.
    for argv, message in (([str(tmp_path / "official.pth"), "--out", str(tmp_path / "x.pth")], "is a .safetensors file"),
                          ([str(tmp_path / "missing.pth"), "--out", str(tmp_path / "x.safetensors"), "--smplx-dir",
                            str(folder)], "No official checkpoint at"),
                          ([str(tmp_path / "official.pth"), "--out", str(tmp_path / "x.safetensors"), "--smplx-dir",
                            str(tmp_path / "nowhere")], "SMPL-X model file not found")):
        assert main(["import-official", *argv]) == 2
        error = capsys.readouterr().err
        assert error.startswith("error: ") and message in error, (argv, error)
    assert not (tmp_path / "x.safetensors").exists() and not (tmp_path / "x.pth").exists()
    state = torch.load(tmp_path / "official.pth")
    state["sdf"]["embedder.bands"] = "2, 4, 8"  # a hand-made file
    torch.save(state, tmp_path / "strings.pth")
    with pytest.raises(CheckpointError, match=r"\['sdf'\]: \['embedder.bands'\] are not tensors"):
        import_official(tmp_path / "strings.pth", body)
    # Any layer, not only the ones the config is read from; and shapes without their dimensions.
    for key, value, message in (("decoder.layers.1.weight", "x", r"\['decoder.layers.1.weight'\] are not tensors"),
                                ("embedder.bands", torch.tensor(2.0), r"\['embedder.bands \(\)'\] have the wrong number"),
                                ("decoder.layers.0.weight", torch.zeros(128), r"\['decoder.layers.0.weight \(128,\)'\] "
                                                                              r"have the wrong number of dimensions")):
        state = torch.load(tmp_path / "official.pth")
        state["rgb"][key] = value
        torch.save(state, tmp_path / "odd.pth")
        with pytest.raises(CheckpointError, match=r"odd.pth\['rgb'\]: " + message):
            import_official(tmp_path / "odd.pth", body)
        assert main(["import-official", str(tmp_path / "odd.pth"), "--out", str(tmp_path / "x.safetensors"),
                     "--smplx-dir", str(folder)]) == 2
        assert capsys.readouterr().err.startswith("error: ")


def test_an_official_pth_given_as_a_checkpoint_points_at_import_official(tmp_path):
    torch.save({"sdf": {}, "rgb": {}}, tmp_path / "official.pth")
    with pytest.raises(CheckpointError, match="converts with `python -m core import-official PTH"):
        load_checkpoint(tmp_path / "official.pth")
