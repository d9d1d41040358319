"""Import the official editable-humans release's `.pth` checkpoints (MIT; SMPL-X topology).

The file holds `['sdf']` and `['rgb']` state dicts, each with `dictionary.feature_codebooks`
(N, 10475, F), `embedder.bands` (K,), `decoder.layers.{i}.weight/bias` and
`decoder.lout.weight/bias`. The layer shapes determine the config; our FieldDecoder uses the
same layout under `embedder.*`, `layers.*`, `lout.*`. The subjects' posed SMPL-X meshes are not
in the file (the release keeps them apart); pass them as `subject_vertices` to keep them.
`python -m core import-official PTH --out FILE.safetensors [--smplx-dir D] [--gender G]` writes
the imported checkpoint (without subject meshes), with PCA statistics of its dictionary for
sampling (16 components each, as the official config; the file holds none).
"""
from __future__ import annotations

import os
from pathlib import Path

import torch

from .body.smplx_body import add_smplx_arguments, smplx_from_arguments
from .checkpoint import BodyIdentity, Checkpoint, CheckpointError
from .model import DecoderConfig, Dictionary
from .train.pca import pca_entries

OFFICIAL_PCA_DIMS = 16  # shape_pca_dim and color_pca_dim of the official config


def _decoder_shape(state: dict, name: str, source: Path) -> dict:
    """Config facts read from one official state dict."""
    required = ("dictionary.feature_codebooks", "embedder.bands", "decoder.lout.weight", "decoder.layers.0.weight")
    if not isinstance(state, dict):
        raise CheckpointError(f"{source}['{name}'] is a {type(state).__name__}, not a state dict; is this an official "
                              f"editable-humans checkpoint?")
    missing = [key for key in required if key not in state]
    if missing:
        raise CheckpointError(f"{source}['{name}'] lacks {missing}; is this an official editable-humans checkpoint?")
    read = [key for key in state if key.startswith(("dictionary.", "embedder.", "decoder."))]
    tensors = [key for key in read if not isinstance(state[key], torch.Tensor)]
    if tensors:
        raise CheckpointError(f"{source}['{name}']: {tensors} are not tensors; is this an official editable-humans "
                              f"checkpoint?")
    # Dimensions the shape reading below relies on: codebooks (N, M, F), bands (K,), weights (out, in).
    dims = {key: 2 if key.endswith(".weight") else 1 for key in read if key.startswith("decoder.")}
    dims.update({"dictionary.feature_codebooks": 3, "embedder.bands": 1})
    wrong = [f"{key} {tuple(state[key].shape)}" for key, dim in dims.items() if state[key].dim() != dim]
    if wrong:
        raise CheckpointError(f"{source}['{name}']: {wrong} have the wrong number of dimensions (codebooks 3, bands "
                              f"1, weights 2, biases 1); is this an official editable-humans checkpoint?")
    bands = state["embedder.bands"].double()
    expected = 2.0 ** torch.linspace(0.0, len(bands) - 1, len(bands), dtype=torch.float64)
    if not torch.allclose(bands, expected):
        raise CheckpointError(f"{source}['{name}'] has bands {bands.tolist()}, not the log-spaced 2^0..2^(K-1)")
    layers = []
    while f"decoder.layers.{len(layers)}.weight" in state:
        layers.append(state[f"decoder.layers.{len(layers)}.weight"])
    hidden = layers[0].shape[0]
    widened = [i for i, w in enumerate(layers) if i > 0 and w.shape[1] == hidden + 3]
    if len(widened) != 1:
        raise CheckpointError(f"{source}['{name}']: expected one layer taking hidden + 3 (the direction n), found {widened}")
    features = state["dictionary.feature_codebooks"].shape[-1]
    if layers[0].shape[1] != 3 * (1 + 2 * len(bands)) + features:
        raise CheckpointError(f"{source}['{name}']: first layer takes {layers[0].shape[1]} inputs, not PE + features")
    return {"feature_dim": features, "hidden_dim": hidden, "num_layers": len(layers),
            "direction_layer": widened[0], "frequencies": len(bands)}


def check_official_path(path: Path) -> None:
    if path.is_dir():
        raise CheckpointError(f"{path} is a folder: give the official checkpoint file (.pth)")
    if not path.is_file():
        raise CheckpointError(f"No official checkpoint at {path}")


def import_official(path: str | os.PathLike, body, subject_vertices: torch.Tensor | None = None) -> Checkpoint:
    """A Checkpoint from an official `.pth`, bound to `body` (an SMPL-X body: same vertex count)."""
    path = Path(path)
    check_official_path(path)
    try:
        raw = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # torch raises many types for bad pickles / zip archives
        raise CheckpointError(f"{path} could not be read as a torch checkpoint ({error}); it may be truncated or corrupt") from error
    if not isinstance(raw, dict) or "sdf" not in raw or "rgb" not in raw:
        raise CheckpointError(f"{path} has no ['sdf'] and ['rgb'] state dicts; not an official editable-humans checkpoint")
    shapes = {name: _decoder_shape(raw[name], name, path) for name in ("sdf", "rgb")}
    common = ("feature_dim", "hidden_dim", "num_layers", "direction_layer")
    if any(shapes["sdf"][key] != shapes["rgb"][key] for key in common):
        raise CheckpointError(f"{path}: the SDF and RGB decoders differ in shape: {shapes}")
    config = DecoderConfig(
        **{key: shapes["sdf"][key] for key in common},
        sdf_frequencies=shapes["sdf"]["frequencies"],
        rgb_frequencies=shapes["rgb"]["frequencies"],
    )
    states = {}
    for name in ("sdf", "rgb"):
        states[name] = {
            key.removeprefix("decoder."): value.float()
            for key, value in raw[name].items()
            if key.startswith(("decoder.", "embedder."))
        }
    try:
        dictionary = Dictionary(raw["sdf"]["dictionary.feature_codebooks"].float(),
                                raw["rgb"]["dictionary.feature_codebooks"].float())
    except ValueError as error:  # the sdf and rgb codebooks differ in subjects or vertices
        raise CheckpointError(f"{path}: its ['sdf'] and ['rgb'] dictionary.feature_codebooks do not match ({error}); "
                              f"the release stores one pair per subject: the file is damaged or not an official "
                              f"checkpoint") from error
    if dictionary.vertex_count != body.vertex_count:
        raise CheckpointError(
            f"{path} has codebooks for {dictionary.vertex_count} vertices (SMPL-X topology) but the body is "
            f"{BodyIdentity.of(body).describe()}; import it with the SMPL-X body (load_body('smplx'))"
        )
    checkpoint = Checkpoint(config, BodyIdentity.of(body), states["sdf"], states["rgb"], dictionary,
                            subject_vertices=subject_vertices)
    problem = checkpoint.inconsistency()  # e.g. the weights against the derived config, the subject meshes given
    if problem:
        raise CheckpointError(f"Cannot import {path}: {problem}")
    # The release samples avatars by PCA over its dictionary, as training here does; the file holds no
    # statistics, so they are computed from its codebooks with the official dimensions (after the
    # checks: the SVD of NaN codebooks fails with a bare LinAlgError).
    checkpoint.pca = pca_entries(dictionary.geometry, dictionary.texture, OFFICIAL_PCA_DIMS, OFFICIAL_PCA_DIMS)
    return checkpoint


def add_arguments(parser) -> None:
    parser.add_argument("pth", type=Path, help="the release's .pth checkpoint (['sdf'] and ['rgb'] state dicts)")
    parser.add_argument("--out", type=Path, required=True, help="Editable Humans checkpoint to write (.safetensors)")
    add_smplx_arguments(parser)


def run(args) -> int:
    from .checkpoint import save_checkpoint

    if args.out.suffix != ".safetensors":
        raise ValueError(f"--out {args.out}: an Editable Humans checkpoint is a .safetensors file")
    check_official_path(args.pth)  # before the SMPL-X files, whose absence would be named instead
    body = smplx_from_arguments(args)
    checkpoint = import_official(args.pth, body)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    path = save_checkpoint(args.out, checkpoint)
    print(f"imported {args.pth} -> {path}: {checkpoint.dictionary.subjects} subjects, bound to "
          f"{checkpoint.body.describe()}")
    return 0
