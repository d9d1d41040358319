"""Fixtures for the workflow tests: a model (the shipped one when present, else a stand-in
trained here for a few steps on the synthetic fixture's first scan), the held-out second scan
(another pose of that subject, never trained on when the stand-in is used), and an avatar."""
from pathlib import Path

import numpy as np
import pytest
import torch

SHIPPED = Path(__file__).resolve().parents[2] / "models" / "default.safetensors"


@pytest.fixture(scope="session")
def workflow_model(synth_dir, anny, tmp_path_factory):
    from core.checkpoint import load_checkpoint
    from core.progress import run_steps
    from core.train.config import TrainConfig
    from core.train.data import load_training_scans
    from core.train.trainer import Trainer

    if SHIPPED.is_file():
        return load_checkpoint(SHIPPED, anny), True
    first = tmp_path_factory.mktemp("first_scan")
    (first / "0000").mkdir()
    for path in (synth_dir / "0000").glob("mesh-f00000*"):
        (first / "0000" / path.name).symlink_to(path)
    scans = run_steps(load_training_scans(first, anny, budget_mb=4))
    config = TrainConfig(preset="paper", w_sdf=1e3, w_normal=10.0, w_rgb=1e2, w_reg=1e-3, lr_codebook=3e-3,
                         betas=(0.0, 0.99), batch_size=1, points_per_scan=2048, adversarial_from_epoch=None,
                         checkpoint_every=10**9)
    trainer = Trainer(scans, anny, config, tmp_path_factory.mktemp("standin"))
    for _ in trainer.run(60):
        pass
    return trainer.checkpoint(), False


@pytest.fixture(scope="session")
def held_out(synth_records, anny):
    scan, registered = synth_records[1].load()
    return scan, np.asarray(registered.posed_vertices(anny))


@pytest.fixture(scope="session")
def avatar(workflow_model, anny):
    checkpoint, _ = workflow_model
    return checkpoint.avatar(0, checkpoint.subject_vertices[0].float(), anny.query_faces())


def perturbed(codebook: torch.Tensor, seed: int, scale: float = 0.3) -> torch.Tensor:
    """Another codebook of the same shape (a different 'avatar')."""
    return codebook + scale * torch.randn(codebook.shape, generator=torch.Generator().manual_seed(seed))
