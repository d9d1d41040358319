"""Checkpoints: one safetensors file per trained model (format in docs/ARCHITECTURE.md).

Tensors: `sdf.<key>` / `rgb.<key>` (decoder state dicts), `dictionary.geometry` and
`dictionary.texture` (N, M, F), optional `pca.<name>` and `subject_vertices` (N, M, 3).
Metadata (strings): format, version, config (JSON DecoderConfig), body (JSON BodyIdentity),
int8 (JSON list of the compact tensors), digest (sha256 of the stored tensors, checked on load).
Codebooks only mean something on the topology they were trained on, so the body identity is
checked on load. The parts' shapes and values are checked on save and on load (Checkpoint.inconsistency).
"""
from __future__ import annotations

import functools
import hashlib
import json
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch

from .model import DecoderConfig, Dictionary, FieldDecoder, NeuralAvatar, rgb_decoder, sdf_decoder
from .paths import replaced_when_written

FORMAT = "editable-humans-checkpoint"
VERSION = 1
OFFICIAL_IMPORT_HINT = ("an official editable-humans .pth converts with "
                        "`python -m core import-official PTH --out FILE.safetensors`")


class CheckpointError(ValueError):
    """A checkpoint that cannot be read or does not fit the body it is used with."""


@dataclass(frozen=True)
class BodyIdentity:
    """What a codebook is bound to: the body kind and its mesh connectivity."""

    kind: str
    vertex_count: int
    face_count: int
    topology_hash: str

    @classmethod
    def of(cls, body) -> "BodyIdentity":
        return cls(body.kind, body.vertex_count, body.face_count, body.topology_hash())

    def describe(self) -> str:
        return f"{self.kind} ({self.vertex_count} vertices, {self.face_count} faces, topology {self.topology_hash})"

    def problem(self) -> str | None:
        """A field of another type than declared above (a file written by another tool), else None."""
        for name, expected in (("kind", str), ("vertex_count", int), ("face_count", int), ("topology_hash", str)):
            value = getattr(self, name)
            if not isinstance(value, expected) or isinstance(value, bool):
                return f"the body identity's {name} is {value!r} ({type(value).__name__}), not {expected.__name__}"
        return None

    def check(self, body, source: str) -> None:
        theirs = BodyIdentity.of(body)
        if (theirs.vertex_count, theirs.face_count, theirs.topology_hash) != (
            self.vertex_count, self.face_count, self.topology_hash
        ):
            raise CheckpointError(
                f"{source} was made for body {self.describe()} but the body given is {theirs.describe()}; "
                f"load it with the body it was trained on"
            )


@dataclass
class Checkpoint:
    config: DecoderConfig
    body: BodyIdentity
    sdf_state: dict[str, torch.Tensor]
    rgb_state: dict[str, torch.Tensor]
    dictionary: Dictionary
    pca: dict[str, torch.Tensor] = field(default_factory=dict)
    subject_vertices: torch.Tensor | None = None  # (N, M, 3) each subject's posed body, when known

    def __post_init__(self):
        # numpy arrays (what RestPose holds and .numpy() gives) are taken as tensors
        if self.subject_vertices is not None:
            self.subject_vertices = torch.as_tensor(self.subject_vertices)
        self.pca = {name: torch.as_tensor(value) for name, value in self.pca.items()}

    @classmethod
    def from_decoders(cls, body, sdf: FieldDecoder, rgb: FieldDecoder, dictionary: Dictionary, **extra) -> "Checkpoint":
        """One config is stored for both decoders, so they must share it."""
        if sdf.config != rgb.config:
            raise ValueError(f"the SDF and RGB decoders have different configs ({sdf.config} and {rgb.config}): "
                             f"a checkpoint stores one; build both from the same DecoderConfig")
        return cls(sdf.config, BodyIdentity.of(body), sdf.state_dict(), rgb.state_dict(), dictionary, **extra)

    def inconsistency(self) -> str | None:
        """How the parts disagree (body identity, codebooks, config, subject bodies, PCA statistics,
        decoder weights) or what they hold that no model can (integers, NaN), else None. Save and
        load both ask, so no file is written that loading would refuse."""
        identity = self.body
        if (problem := identity.problem()) is not None:
            return problem
        subjects, vertices = self.dictionary.subjects, identity.vertex_count
        width = self.dictionary.geometry.shape[-1]
        tensors = {"dictionary.geometry": self.dictionary.geometry, "dictionary.texture": self.dictionary.texture,
                   **{f"sdf.{k}": v for k, v in self.sdf_state.items()}, **{f"rgb.{k}": v for k, v in self.rgb_state.items()},
                   **{f"pca.{k}": v for k, v in self.pca.items()}}
        if self.subject_vertices is not None:
            tensors["subject_vertices"] = self.subject_vertices
        integers = [f"{key} ({value.dtype})" for key, value in tensors.items() if not value.is_floating_point()]
        if integers:
            return f"{', '.join(integers[:3])} hold integers, not features or weights"
        if self.dictionary.vertex_count != vertices:
            return (f"the codebooks have {self.dictionary.vertex_count} rows (vertices) but the body identity says "
                    f"{vertices} vertices")
        if width != self.config.feature_dim:
            return f"the codebooks are {width} features wide but the decoder config's feature_dim is {self.config.feature_dim}"
        bodies = self.subject_vertices
        if bodies is not None and tuple(bodies.shape) != (subjects, vertices, 3):
            return f"subject_vertices has shape {tuple(bodies.shape)}, expected ({subjects}, {vertices}, 3)"
        for kind in ("geometry", "texture"):
            names = ("mean", "basis", "std")
            given = [name for name in names if f"{kind}_{name}" in self.pca]
            if not given:
                continue
            mean, basis, std = (self.pca.get(f"{kind}_{name}") for name in names)
            if mean is not None and tuple(mean.shape) != (vertices, width):
                return f"pca.{kind}_mean has shape {tuple(mean.shape)}, expected ({vertices}, {width})"
            if len(given) < 3:  # sampling needs all three
                return f"pca.{kind} has {', '.join(given)} but not {', '.join(n for n in names if n not in given)}"
            if basis.dim() != 3 or tuple(basis.shape[1:]) != (vertices, width) or tuple(std.shape) != basis.shape[:1]:
                return (f"pca.{kind}_basis has shape {tuple(basis.shape)} and pca.{kind}_std {tuple(std.shape)}, "
                        f"expected (D, {vertices}, {width}) and (D,)")
        for name, make, state in (("sdf", sdf_decoder, self.sdf_state), ("rgb", rgb_decoder, self.rgb_state)):
            if (problem := _state_mismatch(state, _empty_decoder(make, self.config).state_dict())) is not None:
                return f"the {name} decoder weights do not fit the decoder config ({problem})"
        not_finite = [key for key, value in tensors.items() if not _all_finite(value)]
        if not_finite:  # a diverged training, or a file damaged inside its data
            return f"{', '.join(not_finite[:3])} hold NaN or infinite values"
        return None

    @functools.cached_property
    def decoder_fingerprint(self) -> str:
        """Identifies the decoders (config and weights): a codebook means something only to the
        decoders it was made with. The same for a compact and a full save of one model."""
        digest = hashlib.sha256(json.dumps(self.config.to_dict(), sort_keys=True).encode())
        for state in (self.sdf_state, self.rgb_state):
            for key in sorted(state):
                digest.update(key.encode())
                digest.update(state[key].detach().cpu().float().contiguous().numpy().tobytes())
        return digest.hexdigest()[:16]

    def decoders(self) -> tuple[FieldDecoder, FieldDecoder]:
        """Fresh SDF and RGB decoders with the stored weights."""
        decoders = []
        for name, make, state in (("sdf", sdf_decoder, self.sdf_state), ("rgb", rgb_decoder, self.rgb_state)):
            decoder = _empty_decoder(make, self.config)
            if (problem := _state_mismatch(state, decoder.state_dict())) is not None:
                raise CheckpointError(f"The {name} decoder weights do not fit the decoder config {self.config}: {problem}")
            # every weight comes from the state; in its dtype (float32 in files), not torch's default,
            # which a script may have changed
            decoder.to_empty(device="cpu").to(next(iter(state.values())).dtype).load_state_dict(state)
            decoders.append(decoder)
        return decoders[0], decoders[1]

    def avatar(self, subject: int, body_vertices: torch.Tensor, faces, **options) -> NeuralAvatar:
        """Subject `subject` of the dictionary on a posed body (vertices (M, 3), query faces)."""
        if not 0 <= subject < self.dictionary.subjects:
            raise IndexError(f"subject {subject} is not in the dictionary of {self.dictionary.subjects} subjects")
        sdf, rgb = self.decoders()
        return NeuralAvatar(
            body_vertices, faces, self.dictionary.geometry[subject], self.dictionary.texture[subject], sdf, rgb, **options
        )


def _empty_decoder(make, config: DecoderConfig) -> FieldDecoder:
    """A decoder without storage (torch's meta device): its keys and shapes, and no draws from
    torch's random generator, which a caller's seeded script goes on using after a save or load."""
    with torch.device("meta"):
        return make(config)


def _all_finite(tensor: torch.Tensor) -> bool:
    """No NaN or infinity: the least and largest value carry any (15x faster than isfinite().all(),
    which a large dictionary felt on every save and load)."""
    return tensor.numel() == 0 or bool(torch.isfinite(torch.stack(torch.aminmax(tensor))).all())


def _state_mismatch(state: dict[str, torch.Tensor], expected: dict[str, torch.Tensor]) -> str | None:
    """How a decoder state dict differs in keys or shapes from a decoder's own, else None (one
    line, where load_state_dict's error lists every key)."""
    missing, unexpected = sorted(set(expected) - set(state)), sorted(set(state) - set(expected))
    wrong = [f"{key} {tuple(state[key].shape)} instead of {tuple(value.shape)}" for key, value in expected.items()
             if key in state and state[key].shape != value.shape]
    parts = [(f"no {', '.join(missing[:3])}" + (f" and {len(missing) - 3} more" if len(missing) > 3 else "")) if missing else "",
             f"unexpected {', '.join(unexpected[:3])}" if unexpected else "", ", ".join(wrong[:3])]
    return "; ".join(part for part in parts if part) or None


def _digest(tensors: dict[str, torch.Tensor]) -> str:
    """sha256 of the tensors as stored (names, dtypes, shapes, bytes): safetensors checks its
    header, not the data, so a flipped or overwritten byte would load as a wrong weight."""
    digest = hashlib.sha256()
    for key in sorted(tensors):
        value = tensors[key].contiguous()
        digest.update(f"{key} {value.dtype} {tuple(value.shape)};".encode())
        digest.update(value.reshape(-1).view(torch.uint8).numpy())
    return digest.hexdigest()


# compact=True stores the large float tensors as int8 with one float16 scale per row (last axis):
# 4x smaller than float32, ~0.4% of each row's largest value as error. The shipped model uses it.
# Subject bodies stay float32: a vertex's scale is its largest coordinate, so int8 moved vertices
# by up to 4 mm, which folded thin faces (the nose) and flipped the SDF's sign far in front.
_COMPACT_PREFIXES = ("dictionary.", "pca.")
_SCALE = "int8_scale."


def _quantize(tensor: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    if not torch.isfinite(tensor).all():
        raise ValueError("compact save: a tensor holds NaN or infinite values; save it without compact=True "
                         "to keep them, or fix the model")
    # Scales stay in float16's normal range (below it they round coarsely, above it to inf), and
    # the rounded values within +-127, so nothing wraps round in int8.
    largest = tensor.abs().amax(dim=-1, keepdim=True)
    scale = largest.clamp(2.0**-14, 65504.0).to(torch.float16)
    if (largest > 65504.0).any():
        raise ValueError("compact save: values above 65504 do not fit its float16 scales; save without compact=True")
    return torch.round(tensor / scale.float() * 127).clamp(-127, 127).to(torch.int8), scale


def save_checkpoint(path: str | os.PathLike, checkpoint: Checkpoint, compact: bool = False) -> Path:
    """Write atomically (a partial file never replaces a good one); `compact` quantises the
    dictionaries and PCA statistics to int8."""
    from safetensors.torch import save

    path = Path(path)
    if path.is_dir():
        raise IsADirectoryError(f"Cannot save the checkpoint: {path} is a folder; give a file name such as "
                                f"{path / 'model.safetensors'}")
    problem = checkpoint.inconsistency()
    if problem:
        raise CheckpointError(f"Cannot save the checkpoint {path}: {problem}; nothing was written: build it from "
                              f"codebooks, config and subject bodies made for one body")
    tensors = {f"sdf.{k}": v for k, v in checkpoint.sdf_state.items()}
    tensors.update({f"rgb.{k}": v for k, v in checkpoint.rgb_state.items()})
    tensors["dictionary.geometry"] = checkpoint.dictionary.geometry
    tensors["dictionary.texture"] = checkpoint.dictionary.texture
    tensors.update({f"pca.{k}": v for k, v in checkpoint.pca.items()})
    if checkpoint.subject_vertices is not None:
        tensors["subject_vertices"] = checkpoint.subject_vertices
    tensors = {k: v.detach().cpu().float().contiguous() if v.is_floating_point() else v.detach().cpu().contiguous()
               for k, v in tensors.items()}
    storages = set()
    for key, value in tensors.items():  # safetensors refuses tensors that share memory (Dictionary(g, g))
        if value.untyped_storage().data_ptr() in storages:
            tensors[key] = value.clone()
        storages.add(value.untyped_storage().data_ptr())
    quantized = []
    if compact:
        for key in [k for k in tensors if k.startswith(_COMPACT_PREFIXES) and tensors[k].dim() >= 2]:
            tensors[key], tensors[_SCALE + key] = _quantize(tensors[key])
            quantized.append(key)
    metadata = {
        "format": FORMAT,
        "version": str(VERSION),
        "config": json.dumps(checkpoint.config.to_dict()),
        "body": json.dumps(asdict(checkpoint.body)),
        "int8": json.dumps(quantized),
        "digest": _digest(tensors),
    }
    # Bytes written through open(), so the file gets the umask's mode (save_file writes a 0600 file,
    # and reading the umask means setting it, which races with other threads).
    data = save(tensors, metadata=metadata)
    try:
        with replaced_when_written(path) as partial:
            partial.write_bytes(data)
    except OSError as error:
        raise OSError(f"Cannot write the checkpoint {path} ({error.strerror or error}): check that its folder "
                      f"exists, is writable and has room") from error
    return path


def load_checkpoint(path: str | os.PathLike, body=None) -> Checkpoint:
    """Read a checkpoint; with `body`, refuse it unless it was made for that body's topology."""
    from safetensors import safe_open

    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"No checkpoint at {path}")
    try:
        with safe_open(str(path), framework="pt") as handle:
            metadata = handle.metadata() or {}
            tensors = {key: handle.get_tensor(key) for key in handle.keys()}
    except Exception as error:  # safetensors raises its own error types for bad headers/data
        raise CheckpointError(
            f"{path} is not a readable checkpoint ({error}); it may be truncated or corrupt: save or copy it again "
            f"({OFFICIAL_IMPORT_HINT})"
        ) from error
    if metadata.get("format") != FORMAT:
        raise CheckpointError(f"{path} is a safetensors file but not an Editable Humans checkpoint "
                              f"(no '{FORMAT}' tag): {OFFICIAL_IMPORT_HINT}")
    version = metadata.get("version")
    if version is None:
        raise CheckpointError(f"{path} has no checkpoint version in its metadata: the file is malformed; save or "
                              f"copy it again")
    if version != str(VERSION):
        raise CheckpointError(f"{path} has checkpoint version {version}; this engine reads only version {VERSION}: "
                              f"update Editable Humans, or train the model again with this one (python -m core train)")
    if "digest" in metadata and metadata["digest"] != _digest(tensors):  # files saved before the digest have none
        raise CheckpointError(f"{path} is damaged: its data does not match the digest saved with it (a partial copy, a "
                              f"disk error or an edit by another tool): copy or save it again")
    try:
        for key in json.loads(metadata.get("int8", "[]")):
            tensors[key] = tensors[key].float() * tensors.pop(_SCALE + key).float() / 127
        config = DecoderConfig.from_dict(json.loads(metadata["config"]))
        identity = BodyIdentity(**json.loads(metadata["body"]))
        dictionary = Dictionary(tensors.pop("dictionary.geometry"), tensors.pop("dictionary.texture"))
    except (KeyError, TypeError, ValueError, RuntimeError) as error:  # RuntimeError: a scale of the wrong shape
        raise CheckpointError(f"{path} has incomplete or invalid metadata or tensors: {error!r}") from error

    def take(prefix: str) -> dict[str, torch.Tensor]:
        return {k[len(prefix):]: tensors.pop(k) for k in list(tensors) if k.startswith(prefix)}

    checkpoint = Checkpoint(
        config, identity, take("sdf."), take("rgb."), dictionary, take("pca."), tensors.pop("subject_vertices", None)
    )
    if tensors:
        raise CheckpointError(f"{path} has unexpected tensors {sorted(tensors)}")
    problem = checkpoint.inconsistency()
    if problem:
        raise CheckpointError(f"{path} is inconsistent: {problem}; it was written by another tool or is damaged: "
                              f"use a good copy, or write it again with this engine (train or import-official)")
    if body is not None:
        identity.check(body, str(path))
    return checkpoint
