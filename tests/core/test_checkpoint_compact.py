"""The compact (int8) checkpoint the shipped model uses: 4x smaller, values within 0.5% of each row's range."""
import torch

from core.checkpoint import load_checkpoint, save_checkpoint, Checkpoint
from core.model import Dictionary, rgb_decoder, sdf_decoder
from core.train.pca import fit_pca


def test_compact_round_trip(anny, tmp_path):
    torch.manual_seed(0)
    dictionary = Dictionary.random(3, anny.vertex_count)
    stats = fit_pca(dictionary.geometry, 2)
    checkpoint = Checkpoint.from_decoders(anny, sdf_decoder(), rgb_decoder(), dictionary,
                                          pca={"geometry_mean": stats.mean, "geometry_basis": stats.basis,
                                               "geometry_std": stats.std})
    full, small = tmp_path / "full.safetensors", tmp_path / "small.safetensors"
    save_checkpoint(full, checkpoint)
    save_checkpoint(small, checkpoint, compact=True)
    assert small.stat().st_size < 0.3 * full.stat().st_size
    loaded = load_checkpoint(small, anny)
    for before, after in ((dictionary.geometry, loaded.dictionary.geometry), (stats.basis, loaded.pca["geometry_basis"])):
        row_range = before.abs().amax(dim=-1, keepdim=True)
        assert ((before - after).abs() <= row_range * 0.005 + 1e-7).all()
    assert torch.equal(loaded.pca["geometry_std"], stats.std)  # 1-d tensors stay float32
    for key, value in checkpoint.sdf_state.items():
        assert torch.equal(loaded.sdf_state[key], value)  # decoders stay exact
