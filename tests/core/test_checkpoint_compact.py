"""The compact (int8) checkpoint the shipped model uses: 4x smaller, values within 0.5% of each row's range."""
import pytest
import torch
from safetensors import safe_open
from safetensors.torch import save_file

from core.checkpoint import CheckpointError, load_checkpoint, save_checkpoint, Checkpoint
from core.model import Dictionary, rgb_decoder, sdf_decoder
from core.train.pca import fit_pca


def test_compact_round_trip(anny, tmp_path):
    torch.manual_seed(0)
    dictionary = Dictionary.random(3, anny.vertex_count)
    stats = fit_pca(dictionary.geometry, 2)
    bodies = torch.as_tensor(anny.rest().vertices, dtype=torch.float32).expand(3, -1, -1) + torch.randn(3, 1, 3)
    checkpoint = Checkpoint.from_decoders(anny, sdf_decoder(), rgb_decoder(), dictionary,
                                          pca={"geometry_mean": stats.mean, "geometry_basis": stats.basis,
                                               "geometry_std": stats.std}, subject_vertices=bodies)
    full, small = tmp_path / "full.safetensors", tmp_path / "small.safetensors"
    save_checkpoint(full, checkpoint)
    save_checkpoint(small, checkpoint, compact=True)
    assert small.stat().st_size < 0.35 * full.stat().st_size  # the float32 bodies are 0.5 MB of 5
    loaded = load_checkpoint(small, anny)
    for before, after in ((dictionary.geometry, loaded.dictionary.geometry), (stats.basis, loaded.pca["geometry_basis"])):
        row_range = before.abs().amax(dim=-1, keepdim=True)
        assert ((before - after).abs() <= row_range * 0.005 + 1e-7).all()
    assert torch.equal(loaded.pca["geometry_std"], stats.std)  # 1-d tensors stay float32
    assert torch.equal(loaded.subject_vertices, bodies)  # bodies stay float32 (int8 moved vertices by mm)
    for key, value in checkpoint.sdf_state.items():
        assert torch.equal(loaded.sdf_state[key], value)  # decoders stay exact
    # A compact file whose scale does not fit its values (another tool's or a damaged one) is refused.
    with safe_open(str(small), framework="pt") as handle:
        metadata, tensors = handle.metadata(), {key: handle.get_tensor(key) for key in handle.keys()}
    scale = next(key for key in tensors if key.endswith("dictionary.geometry") and key != "dictionary.geometry")
    tensors[scale] = tensors[scale][:, :2].contiguous()
    del metadata["digest"]  # written by another tool: without this engine's digest, so the scales are what fails
    save_file(tensors, str(small), metadata=metadata)
    with pytest.raises(CheckpointError, match="has incomplete or invalid metadata or tensors: RuntimeError"):
        load_checkpoint(small, anny)


def test_compact_keeps_the_sign_of_tiny_rows_and_refuses_what_it_cannot_hold():
    """Scales stay in float16's normal range and values within +-127: rows with a largest value
    below float16's normals (6e-5) used to wrap round in int8 and flip sign."""
    import pytest

    from core.checkpoint import _quantize

    rows = torch.tensor([[8.5e-8, 0.0, -4e-8], [1.04e-6, 5e-7, 0.0], [0.3, -0.1, 0.02]])
    q, scale = _quantize(rows)
    decoded = q.float() * scale.float() / 127
    assert q.abs().max() <= 127 and (torch.sign(decoded) * torch.sign(rows) >= 0).all()  # rounded, never flipped
    assert ((decoded - rows).abs() <= rows.abs().amax(dim=-1, keepdim=True) * 0.005 + 2.0**-14 / 127).all()
    with pytest.raises(ValueError, match="NaN or infinite"):
        _quantize(torch.tensor([[float("nan"), 1.0]]))
    with pytest.raises(ValueError, match="above 65504"):
        _quantize(torch.tensor([[7e4, 1.0]]))


def test_one_config_for_both_decoders(anny):
    import pytest

    from core.model import DecoderConfig

    with pytest.raises(ValueError, match="different configs"):
        Checkpoint.from_decoders(anny, sdf_decoder(), rgb_decoder(DecoderConfig(hidden_dim=64)),
                                 Dictionary.random(1, anny.vertex_count))
