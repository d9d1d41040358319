"""Training hyper-parameters: the paper's and the official release's, as named presets.

Loss weights are separate multipliers of each term: L = w_sdf L1(s) + w_normal |1 - n.grad s|
+ w_rgb L1(c) + w_reg mean(C^2) [- adversarial terms]. The paper writes the normal term inside
L_sdf (lambda_sdf * lambda_n = 1e3 * 1e-2 = 10), which is the weight given here.
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import get_type_hints

from ..checks import describe_type, fits_type

# The options `python -m core train` also takes as flags (batch_size: --batch-size); the others
# come from --config only. Error messages say which to fix.
FLAG_OPTIONS = ("epochs", "seed", "points_per_scan", "batch_size", "lr_decay_from_step", "lr_half_life_steps",
                "adversarial_from_epoch")
# The smallest value of the counts (checkpoint_every 0 would be a modulo by zero; None is allowed),
# the PCA sizes and the render, and of the loss weights (NaN fails every bound).
_MINIMUM = {"batch_size": 1, "points_per_scan": 1, "epochs": 0, "lr_half_life_steps": 1, "lr_decay_from_step": 0,
            "patches_per_step": 1, "adversarial_every": 1, "regularize_every": 1, "log_every": 1,
            "checkpoint_every": 1, "pca_geometry": 1, "pca_texture": 1, "render_resolution": 32,
            **dict.fromkeys(("w_sdf", "w_normal", "w_rgb", "w_reg", "w_adversarial", "r1_gamma", "w_path",
                             "lr_decoder", "lr_codebook", "lr_discriminator"), 0.0)}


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
    betas: tuple[float, float] = (0.5, 0.999)  # Adam's, each in [0, 1)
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
    # 2D adversarial stage (None or negative: off, stored as None)
    adversarial_from_epoch: int | None = 10
    w_adversarial: float = 1.0
    r1_gamma: float = 10.0
    w_path: float = 2.0
    patch_size: int = 32  # pixels per side of the rendered patches, at most render_resolution
    patches_per_step: int = 2
    adversarial_every: int = 4  # steps between adversarial updates (rendering is the costly part)
    regularize_every: int = 4  # lazy R1 and path-length terms (StyleGAN2), scaled up to match
    render_resolution: int = 256  # of the 4 full-body views the real patches are cut from
    # bookkeeping
    seed: int = 0
    log_every: int = 10
    checkpoint_every: int = 200  # steps

    def __post_init__(self) -> None:
        for name, kind in get_type_hints(type(self)).items():
            value = getattr(self, name)
            if not fits_type(value, kind):
                raise ValueError(f"{name} must be {describe_type(kind)}, got {value!r} {_source(name)}")
        if self.adversarial_from_epoch is not None and self.adversarial_from_epoch < 0:
            object.__setattr__(self, "adversarial_from_epoch", None)  # as --help says of -1
        for name, low in _MINIMUM.items():
            value = getattr(self, name)
            if value is not None and not value >= low:
                raise ValueError(f"{name} must be >= {low}, got {value} {_source(name)}")
            if value == float("inf"):  # JSON's Infinity: an infinite rate or weight trains NaN weights
                raise ValueError(f"{name} must be finite, got {value} {_source(name)}")
        if not 0 <= self.seed < 2 ** 63:  # torch's generators take 64 bits: 2^64 failed after the scans loaded
            raise ValueError(f"seed must be 0 to 2^63 - 1, got {self.seed} {_source('seed')}")
        if self.patch_size < 8 or self.patch_size & (self.patch_size - 1):
            raise ValueError(f"patch_size must be a power of two >= 8, got {self.patch_size} {_source('patch_size')}")
        if self.patch_size > self.render_resolution:
            raise ValueError(f"patch_size {self.patch_size} is larger than render_resolution {self.render_resolution}, "
                             f"the views the real patches are cut from: lower patch_size or raise render_resolution "
                             f"{_source('patch_size')}")
        if not all(0 <= beta < 1 for beta in self.betas):
            raise ValueError(f"betas must be two numbers in [0, 1), got {list(self.betas)} {_source('betas')}")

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
        if isinstance(data.get("betas"), list):  # JSON has no tuples
            data = {**data, "betas": tuple(data["betas"])}
        return cls(**data)


def _source(name: str) -> str:
    flag = f"--{name.replace('_', '-')} or " if name in FLAG_OPTIONS else ""
    return f"(set by {flag}--config)"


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


def _check_preset(preset) -> None:
    if preset is not None and (not isinstance(preset, str) or preset not in PRESETS):
        raise ValueError(f"Unknown training preset '{preset}'; available: {sorted(PRESETS)}")


def load_config(path: str | Path | None = None, preset: str | None = None, resumed: dict | None = None,
                **overrides) -> TrainConfig:
    """A preset, updated by a JSON file of options, then overrides (every one given is applied,
    None included: adversarial_from_epoch=None is off). The preset: `preset` if given (as
    --preset beats the file, like every option on the command line), else the file's "preset",
    else DEFAULT_PRESET. `resumed`: the options a resumed run was saved with, which take the
    preset's place unless a preset is chosen (--preset, or the file's)."""
    data: dict = {}
    if path is not None:
        try:
            data = json.loads(Path(path).read_text())
        except (OSError, json.JSONDecodeError) as error:
            raise ValueError(f"Cannot read training config {path}: {error}") from error
        if not isinstance(data, dict):
            raise ValueError(f'Training config {path} must hold a JSON object of options such as {{"batch_size": 4}}, '
                             f"not {json.dumps(data)[:40]}")
        file_preset = data.pop("preset", None)
        _check_preset(file_preset)
        preset = file_preset if preset is None else preset
    if preset is None and resumed is not None:
        known = {f.name for f in fields(TrainConfig)}  # an older run may hold options since removed
        base = {name: value for name, value in resumed.items() if name in known}
        preset = base.get("preset", DEFAULT_PRESET)
    else:
        preset = DEFAULT_PRESET if preset is None else preset
        base = PRESETS[preset].to_dict()
    _check_preset(preset)
    # A half-life set anew (a flag, or a file's value other than the preset's or run's: a full dump
    # of the options repeats it) without a decay start would change nothing.
    before = base.get("lr_half_life_steps")
    half_life_set = "lr_half_life_steps" in overrides or data.get("lr_half_life_steps", before) != before
    base.update(data)
    base.update(overrides)
    config = replace(TrainConfig.from_dict(base), preset=preset)
    if half_life_set and config.lr_decay_from_step is None:
        raise ValueError(f"lr_half_life_steps {config.lr_half_life_steps} {_source('lr_half_life_steps')} does nothing "
                         f"without lr_decay_from_step (--lr-decay-from-step, the step the halving starts after): the "
                         f"learning rates would stay constant; set it, or drop lr_half_life_steps")
    return config
