"""Training hyper-parameters: the paper's and the official release's, as named presets.

Loss weights are separate multipliers of each term: L = w_sdf L1(s) + w_normal |1 - n.grad s|
+ w_rgb L1(c) + w_reg mean(C^2) [- adversarial terms]. The paper writes the normal term inside
L_sdf (lambda_sdf * lambda_n = 1e3 * 1e-2 = 10), which is the weight given here.
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path


@dataclass(frozen=True)
class TrainConfig:
    preset: str = "official"
    # 3D losses
    w_sdf: float = 100.0
    w_normal: float = 10.0
    w_rgb: float = 10.0
    w_reg: float = 1.0
    # optimisation
    lr_decoder: float = 1e-3
    lr_codebook: float = 5e-4
    lr_discriminator: float = 1e-3
    betas: tuple[float, float] = (0.5, 0.999)
    # Learning-rate decay (None: constant rates, as the official release trains): from this step
    # on every rate halves each lr_half_life_steps. It is a function of the step, so a resumed
    # run follows it whatever rate its saved optimiser held.
    lr_decay_from_step: int | None = None
    lr_half_life_steps: int = 500
    batch_size: int = 4  # scans per step (global, over all ranks)
    points_per_scan: int = 20480
    epochs: int = 100
    # PCA codebook sampling
    pca_geometry: int = 16
    pca_texture: int = 16
    # 2D adversarial stage (None: off)
    adversarial_from_epoch: int | None = 10
    w_adversarial: float = 1.0
    r1_gamma: float = 10.0
    w_path: float = 2.0
    patch_size: int = 32  # pixels per side of the rendered patches
    patches_per_step: int = 2
    adversarial_every: int = 4  # steps between adversarial updates (rendering is the costly part)
    regularize_every: int = 4  # lazy R1 and path-length terms (StyleGAN2), scaled up to match
    render_resolution: int = 256  # of the 4 full-body views the real patches are cut from
    # bookkeeping
    seed: int = 0
    log_every: int = 10
    checkpoint_every: int = 200  # steps

    def __post_init__(self) -> None:
        if self.batch_size < 1 or self.points_per_scan < 1 or self.epochs < 0:
            raise ValueError(f"batch_size, points_per_scan must be >= 1 and epochs >= 0: {self}")
        if self.lr_half_life_steps < 1 or (self.lr_decay_from_step or 0) < 0:
            raise ValueError(f"lr_half_life_steps must be >= 1 and lr_decay_from_step >= 0: {self}")
        counts = ("patches_per_step", "adversarial_every", "regularize_every", "log_every", "checkpoint_every")
        if any(getattr(self, name) < 1 for name in counts):
            raise ValueError(f"{', '.join(counts)} must be >= 1: {self}")
        if self.patch_size < 8 or self.patch_size & (self.patch_size - 1):
            raise ValueError(f"patch_size must be a power of two >= 8, got {self.patch_size}")

    def lr_scale(self, step: int) -> float:
        """The factor on every base learning rate at `step`."""
        if self.lr_decay_from_step is None or step <= self.lr_decay_from_step:
            return 1.0
        return 0.5 ** ((step - self.lr_decay_from_step) / self.lr_half_life_steps)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> "TrainConfig":
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"Unknown training option(s) {unknown}; known: {sorted(known)}")
        if "betas" in data:
            data = {**data, "betas": tuple(data["betas"])}
        return cls(**data)


PRESETS = {
    # The official release's configuration values (weights, rates, batch, PCA, 2D stage); the
    # loss formulas differ in places (docs/ARCHITECTURE.md, Training).
    "official": TrainConfig(),
    # The paper's Supp. B.4: lambda_sdf 1e3, lambda_rgb 1e2, lambda_n 1e-2 (inside L_sdf),
    # lambda_reg 1e-3, lambda_path 2, R1 gamma 10, Adam lr 1e-3 betas (0, 0.99), batch 8, PCA 16/8.
    "paper": TrainConfig(
        preset="paper", w_sdf=1e3, w_normal=10.0, w_rgb=1e2, w_reg=1e-3, lr_decoder=1e-3,
        lr_codebook=1e-3, lr_discriminator=1e-3, betas=(0.0, 0.99), batch_size=8, pca_geometry=16,
        pca_texture=8,
    ),
}
DEFAULT_PRESET = "official"


def load_config(path: str | Path | None = None, preset: str = DEFAULT_PRESET, **overrides) -> TrainConfig:
    """A preset, updated by a JSON file of options (which may name its own "preset"), then
    overrides (every one given is applied, None included: adversarial_from_epoch=None is off)."""
    data: dict = {}
    if path is not None:
        try:
            data = json.loads(Path(path).read_text())
        except (OSError, json.JSONDecodeError) as error:
            raise ValueError(f"Cannot read training config {path}: {error}") from error
        preset = data.pop("preset", preset)
    if preset not in PRESETS:
        raise ValueError(f"Unknown training preset '{preset}'; available: {sorted(PRESETS)}")
    base = PRESETS[preset].to_dict()
    base.update(data)
    base.update(overrides)
    return replace(TrainConfig.from_dict(base), preset=preset)
