"""Decoders, positional encoding and NeuralAvatar on the real Anny body: locality of the codebook,
gradients, chunking, dtype moves."""
import copy

import numpy as np
import pytest
import torch

from core.body import load_body
from core.model import DecoderConfig, Dictionary, NeuralAvatar, PositionalEncoding, rgb_decoder, sdf_decoder


@pytest.fixture(scope="module")
def avatar():
    torch.manual_seed(0)
    body = load_body("anny")
    vertices = torch.as_tensor(body.rest().vertices, dtype=torch.float32)
    books = Dictionary.random(2, body.vertex_count, generator=torch.Generator().manual_seed(1))
    model = NeuralAvatar(vertices, body.query_faces(), books.geometry[0], books.texture[0], sdf_decoder(), rgb_decoder())
    return body, model


def points_near(vertices, count, seed=0):
    rng = np.random.default_rng(seed)
    v = vertices.detach().cpu().numpy()
    return torch.tensor(v[rng.integers(0, len(v), count)] + rng.normal(0, 0.02, (count, 3)), dtype=torch.float32)


def test_positional_encoding_layout():
    x = torch.tensor([[0.1, -0.2, 0.3]])
    encoded = PositionalEncoding(2)(x)
    expected = [0.1, -0.2, 0.3]
    expected += [np.sin(v * f) for f in (1, 2) for v in (0.1, -0.2, 0.3)]
    expected += [np.cos(v * f) for f in (1, 2) for v in (0.1, -0.2, 0.3)]
    np.testing.assert_allclose(encoded[0].numpy(), expected, rtol=1e-6)


def test_official_layer_shapes():
    sdf, rgb = sdf_decoder(), rgb_decoder()
    shapes = {k: tuple(v.shape) for k, v in sdf.state_dict().items()}
    assert shapes["embedder.bands"] == (5,) and shapes["layers.0.weight"] == (128, 3 + 30 + 32)
    assert shapes["layers.2.weight"] == (128, 131) and shapes["lout.weight"] == (1, 128)
    assert tuple(rgb.state_dict()["layers.0.weight"].shape) == (128, 3 + 60 + 32)
    assert tuple(rgb.state_dict()["lout.weight"].shape) == (3, 128)
    with pytest.raises(ValueError, match="Unknown decoder config"):
        DecoderConfig.from_dict({"hidden": 64})
    with pytest.raises(ValueError, match="direction_layer"):
        DecoderConfig(direction_layer=4)


def test_codebook_std_matches_config():
    books = Dictionary.random(3, 5000, DecoderConfig(codebook_std=0.1), generator=torch.Generator().manual_seed(0))
    assert books.geometry.shape == (3, 5000, 32)
    assert abs(books.geometry.std().item() - 0.1) < 0.002 and abs(books.texture.mean().item()) < 0.002


def test_locality(avatar):
    """Changing the rows of vertex set A (the left hand) changes sdf/rgb exactly at the points
    whose closest face touches A, and leaves every other point bit-identical."""
    body, model = avatar
    hand = body.regions["hands"]
    hand = hand[model.body_vertices[hand, 0] > 0]
    x = torch.cat([points_near(model.body_vertices[hand], 3000), points_near(model.body_vertices, 3000, seed=1)])
    local = model.local(x)
    weight_on_a = (local.bary * torch.as_tensor(np.isin(local.vertex_ids.numpy(), hand))).sum(1)
    touches = torch.as_tensor(np.isin(local.vertex_ids.numpy(), hand).any(1))
    before_sdf, before_rgb = model.sdf(x), model.rgb(x)
    with torch.no_grad():
        model.geometry_codebook[hand] += 0.5
        model.texture_codebook[hand] -= 0.5
    try:
        after_sdf, after_rgb = model.sdf(x), model.rgb(x)
    finally:
        with torch.no_grad():
            model.geometry_codebook[hand] -= 0.5
            model.texture_codebook[hand] += 0.5
    assert touches.sum() > 500 and (~touches).sum() > 500
    assert torch.equal(after_sdf[~touches], before_sdf[~touches])
    assert torch.equal(after_rgb[~touches], before_rgb[~touches])
    moved = weight_on_a > 1e-3
    assert (after_sdf[moved] != before_sdf[moved]).all()
    assert (after_rgb[moved] != before_rgb[moved]).any(dim=1).all()


def test_sdf_and_grad_and_chunking(avatar):
    _, model = avatar
    x = points_near(model.body_vertices, 500, seed=2).double()
    model64 = copy.deepcopy(model).double()
    assert model64.query.vertices.dtype == torch.float64  # the BVH follows the move
    value, grad = model64.sdf_and_grad(x)
    assert torch.allclose(value, model64.sdf(x))
    eps, dx = 1e-8, torch.tensor([1e-8, 0, 0], dtype=torch.float64)  # small: many ReLU kinks nearby
    central = (model64.sdf(x + dx) - model64.sdf(x - dx)) / (2 * eps)
    # finite differences agree wherever the closest face does not change within eps
    faces = model64.local(x).face
    same = (model64.local(x + dx).face == faces) & (model64.local(x - dx).face == faces)
    assert same.float().mean() > 0.9
    close = torch.isclose(central, grad[:, 0], rtol=1e-3, atol=1e-3)
    assert close[same].float().mean() > 0.99  # the odd point sits on a ReLU kink or region border
    # a tiny memory budget splits into many chunks (of the 1024-point floor) with the same values
    many = points_near(model.body_vertices, 3000, seed=5).double()
    whole = model64.sdf(many)
    model64.memory_budget = 1
    assert torch.allclose(model64.sdf(many), whole) and model64.rgb(torch.zeros(0, 3)).shape == (0, 3)
    # float32 and float64 agree to float32 precision where they pick the same face (at exact
    # ties the face, so the per-face (u, v), may differ)
    agree = model.local(x.float()).face == faces
    assert agree.float().mean() > 0.9
    assert (model.sdf(x.float()).double() - value)[agree].abs().max() < 1e-4
    rgb = model.rgb(x.float())
    assert rgb.shape == (500, 3) and ((rgb > 0) & (rgb < 1)).all()
    both = model.sdf_and_rgb(x.float())
    assert torch.equal(both[0], model.sdf(x.float())) and torch.equal(both[1], rgb)


def test_bad_codebook_shape_is_refused(avatar):
    body, model = avatar
    with pytest.raises(ValueError, match="geometry codebook"):
        NeuralAvatar(model.body_vertices, model.faces, torch.zeros(10, 32), model.texture_codebook,
                     model.sdf_decoder, model.rgb_decoder)


def test_features_of_another_width_are_refused_by_the_decoder():
    """Narrower features would meet a slice of the first layer's weights without an error."""
    decoder = sdf_decoder()
    x_l, n = torch.zeros(4, 3), torch.zeros(4, 3)
    assert decoder(torch.zeros(4, 32), x_l, n).shape == (4, 1)
    for width in (16, 40):
        with pytest.raises(ValueError, match=rf"decoder layer takes 65 inputs, got parts of \[33, {width}\]"):
            decoder(torch.zeros(4, width), x_l, n)


def test_a_decoder_takes_inputs_with_leading_dimensions_as_the_flat_rows():
    decoder = sdf_decoder()
    generator = torch.Generator().manual_seed(0)
    features, x_l, n = (torch.randn(2, 5, width, generator=generator) for width in (32, 3, 3))
    flat = decoder(features.reshape(10, 32), x_l.reshape(10, 3), n.reshape(10, 3))
    assert torch.equal(decoder(features, x_l, n), flat.reshape(2, 5, 1))


def test_numpy_codebooks_are_taken_and_a_batch_of_bodies_is_refused(avatar):
    _, model = avatar
    geometry, texture = model.geometry_codebook.detach().numpy(), model.texture_codebook.detach().numpy()
    from_numpy = NeuralAvatar(model.body_vertices, model.faces, geometry, texture, model.sdf_decoder, model.rgb_decoder)
    x = points_near(model.body_vertices, 200, seed=3)
    assert torch.equal(from_numpy.sdf(x), model.sdf(x))
    with pytest.raises(ValueError, match=r"body_vertices must be one posed body \(M, 3\), got \(1, \d+, 3\): pass one "
                                         r"of the batch, e.g. posed\[0\]"):
        NeuralAvatar(model.body_vertices[None], model.faces, geometry, texture, model.sdf_decoder, model.rgb_decoder)


def test_a_nan_codebook_std_is_refused():
    with pytest.raises(ValueError, match="codebook_std a finite number >= 0"):
        DecoderConfig(codebook_std=float("nan"))


def test_codebooks_of_another_dtype_are_refused(avatar):
    _, model = avatar
    with pytest.raises(ValueError, match=r"one dtype, got \['torch.float32', 'torch.float64'\]"):
        NeuralAvatar(model.body_vertices, model.faces, model.geometry_codebook.double(), model.texture_codebook,
                     model.sdf_decoder, model.rgb_decoder)


def test_a_float32_body_far_from_the_origin_is_refused(avatar):
    """A georeferenced body (5e6 m) in float32 has 0.5 m between coordinates: refused, with the way
    out. 100 m from the origin its signed distances are the ones at the origin, moved."""
    _, model = avatar
    parts = model.faces, model.geometry_codebook.detach(), model.texture_codebook.detach(), model.sdf_decoder, model.rgb_decoder
    far = model.body_vertices.double() + torch.tensor([5e5, 5e6, 100.0], dtype=torch.float64)
    with pytest.raises(ValueError, match=r"the body lies 5e\+06 m from the origin, where torch.float32 coordinates are "
                                         r"6e\+02 mm apart: .* Subtract the body's centre"):
        NeuralAvatar(far, *parts)
    shift = torch.tensor([100.0, -100.0, 0.0])
    moved = NeuralAvatar(model.body_vertices + shift, *parts)
    x = points_near(model.body_vertices, 2000, seed=4)
    with torch.no_grad():
        assert torch.allclose(moved.local(x + shift).d, model.local(x).d, atol=2e-5)


def test_the_bvh_follows_body_vertices_changed_in_place(avatar):
    _, model = avatar
    moved = copy.deepcopy(model)
    x = points_near(model.body_vertices, 200, seed=6)
    before = moved.sdf(x)  # builds the BVH
    with torch.no_grad():
        moved.body_vertices += torch.tensor([0.0, 0.0, 0.05])  # the body lifted 5 cm, same tensor
    lifted = moved.sdf(x)
    shifted = copy.deepcopy(moved)  # a copy builds its BVH afresh: the reference
    assert torch.equal(lifted, shifted.sdf(x)) and not torch.allclose(lifted, before)
    # Writes that leave the tensor's version counter as it was: through .data and a numpy view.
    for write in (lambda v: v.data.add_(torch.tensor([0.0, 0.0, 0.05])), lambda v: v.numpy().__iadd__([0.0, 0.0, 0.05])):
        write(moved.body_vertices)
        assert torch.equal(moved.sdf(x), copy.deepcopy(moved).sdf(x))


def test_a_memory_budget_that_is_no_byte_count_is_refused(avatar):
    _, model = avatar
    parts = (model.body_vertices, model.faces, model.geometry_codebook.detach(), model.texture_codebook.detach(),
             model.sdf_decoder, model.rgb_decoder)
    x = points_near(model.body_vertices, 100, seed=7)
    assert torch.equal(NeuralAvatar(*parts, memory_budget=1e8).sdf(x), model.sdf(x))  # 100 MB written as a float
    for bad in (None, "64MB", 0, -5, float("nan"), True):
        with pytest.raises(ValueError, match="memory_budget must be a positive number of bytes"):
            NeuralAvatar(*parts, memory_budget=bad)


def test_half_precision_and_inference_mode_are_refused_clearly(avatar):
    body, model = avatar
    x = model.body_vertices[:10].float() + 0.01
    with pytest.raises(ValueError, match="float32 or float64"):
        copy.deepcopy(model).half().sdf(x)
    with torch.inference_mode(), pytest.raises(RuntimeError, match="outside torch.inference_mode"):
        model.sdf_and_grad(x)


def test_inference_decodes_in_blocks_with_the_same_values(avatar):
    from core.model import _CPU_DECODE_BLOCK

    _, model = avatar
    x = points_near(model.body_vertices, 2 * _CPU_DECODE_BLOCK + 777, seed=3)
    with torch.no_grad():
        whole = model.decode(model.local(x))  # one decode of every point, no blocks
    sdf, rgb = model.sdf_and_rgb(x)
    assert torch.allclose(sdf, whole["sdf"], atol=1e-6) and torch.allclose(rgb, whole["rgb"], atol=1e-6)
    assert torch.allclose(model.sdf(x), whole["sdf"], atol=1e-6) and torch.allclose(model.rgb(x), whole["rgb"], atol=1e-6)
    # the last, partial block lands at the end, in order
    assert torch.allclose(model.sdf(x[-777:]), whole["sdf"][-777:], atol=1e-6)
    # sdf_and_grad too: against one autograd pass over every point
    x_grad = x.clone().requires_grad_(True)
    value = model.decode(model.local(x_grad), ("sdf",))["sdf"]
    (grad_whole,) = torch.autograd.grad(value.sum(), x_grad)
    sdf_blocks, grad_blocks = model.sdf_and_grad(x)
    assert torch.allclose(sdf_blocks, value.detach(), atol=1e-6)
    assert torch.allclose(grad_blocks, grad_whole, atol=1e-5)
