"""The hybrid representation: per-vertex codebooks on an LBS body + two shared decoders.

SDF Phi(f_s, x_l, n) -> s and RGB Psi(f_c, x_l, n) -> c (paper Sec. 3.1). The decoder layout
follows the official release so its weights load unchanged (docs/ARCHITECTURE.md, "Decoders"):
input [PE(x_l), f] -> 4 ReLU layers of 128 with n (3) appended to the hidden state before layer 2
-> linear output (SDF) or sigmoid (RGB). PE(x) = [x, sin(x * bands), cos(x * bands)] with the
bands 2^0..2^(K-1), laid out band by band.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import get_type_hints

import numpy as np
import torch
from torch import nn

from .checks import describe_type, fits_type
from .query import BodyQuery, LocalCoords, blend

DEFAULT_MEMORY_BUDGET = 512 * 2**20  # bytes of activations per chunk during inference
# Bytes per point of one chunk at the official width (128) in float32: local coordinates, the
# decoder inputs and hidden states of both decoders and, for sdf_and_grad, autograd's copies of
# them (3.1 KB measured for sdf_and_grad). They grow with the hidden width and the element size.
_BYTES_PER_POINT = 4096


def _bytes_per_point(config: "DecoderConfig", dtype: torch.dtype) -> int:
    element = torch.empty((), dtype=dtype).element_size()
    return int(_BYTES_PER_POINT * max(1.0, config.hidden_dim / 128) * element / 4)
# On the CPU a chunk's local coordinates are decoded this many points at a time: a hidden state
# is then 8 MB, below glibc's 32 MB mmap ceiling, so the allocator reuses freed blocks instead of
# mapping fresh memory for every layer, whose page faults took half the decoding time here
# (700k points: 466k page faults without blocks, 24 with them; ARCHITECTURE.md).
_CPU_DECODE_BLOCK = 16384


def _decode_block(x: torch.Tensor) -> int:
    """Points decoded at a time: _CPU_DECODE_BLOCK on the CPU, all of them on a GPU."""
    return _CPU_DECODE_BLOCK if x.device.type == "cpu" else max(1, len(x))


@dataclass(frozen=True)
class DecoderConfig:
    """Decoder and codebook hyper-parameters; the defaults are the official release's."""

    feature_dim: int = 32  # F, per codebook (geometry and texture each)
    hidden_dim: int = 128
    num_layers: int = 4
    direction_layer: int = 2  # n joins the hidden state at the input of this layer
    sdf_frequencies: int = 5
    rgb_frequencies: int = 10
    codebook_std: float = 0.1  # codebooks start as N(0, std^2)

    def __post_init__(self) -> None:
        for name, kind in get_type_hints(type(self)).items():  # a checkpoint's json may hold 128.0 or "128"
            if not fits_type(getattr(self, name), kind):
                raise ValueError(f"DecoderConfig.{name} must be {describe_type(kind)}, got {getattr(self, name)!r}")
        for name in ("feature_dim", "hidden_dim", "num_layers"):
            if getattr(self, name) < 1:
                raise ValueError(f"DecoderConfig.{name} must be >= 1, got {getattr(self, name)}")
        if not 0 < self.direction_layer < self.num_layers:
            raise ValueError(
                f"DecoderConfig.direction_layer must be in 1..{self.num_layers - 1}, got {self.direction_layer}"
            )
        # written so that NaN fails too (a config's JSON may hold NaN, which json.loads reads)
        if self.sdf_frequencies < 0 or self.rgb_frequencies < 0 or not 0 <= self.codebook_std < math.inf:
            raise ValueError(f"DecoderConfig frequencies must be >= 0 and codebook_std a finite number >= 0: {self}")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> "DecoderConfig":
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"Unknown decoder config field(s) {unknown}; known: {sorted(known)}")
        return cls(**data)


class PositionalEncoding(nn.Module):
    """[x, sin(x * b_k) for each band k, cos(x * b_k) for each band k], b_k = 2^k, k < K."""

    def __init__(self, frequencies: int, input_dim: int = 3):
        super().__init__()
        self.input_dim = input_dim
        # A buffer so that checkpoints carry it (the official key is `embedder.bands`).
        self.register_buffer("bands", 2.0 ** torch.linspace(0.0, frequencies - 1, frequencies))

    @property
    def out_dim(self) -> int:
        return self.input_dim * (1 + 2 * len(self.bands))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        wound = (x[:, None, :] * self.bands.to(x.dtype)[None, :, None]).flatten(1)
        return torch.cat([x, torch.sin(wound), torch.cos(wound)], dim=-1)


class FieldDecoder(nn.Module):
    """One decoder: (features (N, F), x_l (N, 3), n (N, 3)) -> (N, out_dim)."""

    def __init__(self, out_dim: int, frequencies: int, config: DecoderConfig = DecoderConfig(), sigmoid: bool = False):
        super().__init__()
        self.config = config
        self.sigmoid = sigmoid
        self.embedder = PositionalEncoding(frequencies)
        self.input_dim = self.embedder.out_dim + config.feature_dim
        hidden = config.hidden_dim
        widths = [self.input_dim] + [hidden + (3 if i == config.direction_layer else 0) for i in range(1, config.num_layers)]
        self.layers = nn.ModuleList(nn.Linear(width, hidden) for width in widths)
        self.lout = nn.Linear(hidden, out_dim)

    def forward(self, features: torch.Tensor, x_l: torch.Tensor, n: torch.Tensor) -> torch.Tensor:
        lead = features.shape[:-1]
        parts = [self.embedder(x_l.reshape(-1, 3)), features.reshape(-1, features.shape[-1])]
        for i, layer in enumerate(self.layers):
            if i == self.config.direction_layer:
                parts.append(n.reshape(-1, 3))
            # in place: the matmul's backward needs its inputs, not its output
            parts = [torch.relu_(_linear_of_concat(layer, parts))]
        out = self.lout(parts[0]).reshape(*lead, self.lout.out_features)
        return torch.sigmoid(out) if self.sigmoid else out


def _linear_of_concat(layer: nn.Linear, parts: list[torch.Tensor]) -> torch.Tensor:
    """layer(torch.cat(parts, -1)) as one matmul per part into one output: the concatenation
    (the input encoding with the features, the hidden state with n) is never copied. About
    1.45x faster decoding on this CPU."""
    widths = [part.shape[1] for part in parts]
    if sum(widths) != layer.in_features:  # a narrower input would meet a slice of the weights without an error
        raise ValueError(f"decoder layer takes {layer.in_features} inputs, got parts of {widths}: features must be "
                         f"(N, feature_dim) of the decoder's config")
    out, start = None, 0
    for part in parts:
        weight = layer.weight[:, start:start + part.shape[1]].t()
        out = torch.addmm(layer.bias, part, weight) if out is None else out.addmm_(part, weight)
        start += part.shape[1]
    return out


def sdf_decoder(config: DecoderConfig = DecoderConfig()) -> FieldDecoder:
    return FieldDecoder(1, config.sdf_frequencies, config)


def rgb_decoder(config: DecoderConfig = DecoderConfig()) -> FieldDecoder:
    return FieldDecoder(3, config.rgb_frequencies, config, sigmoid=True)


@dataclass
class Dictionary:
    """The codebooks of N subjects on one body topology: geometry and texture (N, M, F)."""

    geometry: torch.Tensor
    texture: torch.Tensor

    def __post_init__(self) -> None:
        if self.geometry.dim() != 3 or self.geometry.shape != self.texture.shape:
            raise ValueError(
                f"geometry and texture codebooks must both be (N, M, F); got {tuple(self.geometry.shape)} "
                f"and {tuple(self.texture.shape)}"
            )

    @property
    def subjects(self) -> int:
        return int(self.geometry.shape[0])

    @property
    def vertex_count(self) -> int:
        return int(self.geometry.shape[1])

    @classmethod
    def random(cls, subjects: int, vertex_count: int, config: DecoderConfig = DecoderConfig(),
               generator: torch.Generator | None = None) -> "Dictionary":
        def draw() -> torch.Tensor:
            return config.codebook_std * torch.randn(subjects, vertex_count, config.feature_dim, generator=generator)

        return cls(draw(), draw())


# The coarsest coordinate step an avatar's body may have (its dtype's eps times its farthest
# coordinate): the fit's samples need ~1e-5 m (a surface within a tenth of a millimetre).
MAX_COORDINATE_STEP = 1e-4


class NeuralAvatar(nn.Module):
    """One subject: a posed body mesh + its two codebooks (M, F) + the shared decoders.

    `sdf`, `rgb` and `sdf_and_grad` are inference: chunked to `memory_budget` bytes, no autograd
    graph kept. Training and fitting call `local` and `decode`, which are differentiable.
    `.to(device, dtype)` moves everything; the BVH is rebuilt on first use after a move.
    """

    def __init__(
        self,
        body_vertices: torch.Tensor,
        faces: np.ndarray | torch.Tensor,
        geometry_codebook: torch.Tensor,
        texture_codebook: torch.Tensor,
        sdf_decoder: FieldDecoder,
        rgb_decoder: FieldDecoder,
        memory_budget: int = DEFAULT_MEMORY_BUDGET,
        backend: str = "auto",
    ):
        super().__init__()
        body_vertices = torch.as_tensor(body_vertices)
        if body_vertices.dim() != 2 or body_vertices.shape[-1] != 3:  # e.g. BodyModel.pose's (B, M, 3)
            raise ValueError(f"body_vertices must be one posed body (M, 3), got {tuple(body_vertices.shape)}"
                             + (": pass one of the batch, e.g. posed[0]" if body_vertices.dim() == 3 else ""))
        count = len(body_vertices)
        geometry_codebook, texture_codebook = torch.as_tensor(geometry_codebook), torch.as_tensor(texture_codebook)
        for name, codebook, decoder in (("geometry", geometry_codebook, sdf_decoder), ("texture", texture_codebook, rgb_decoder)):
            width = decoder.config.feature_dim
            if tuple(codebook.shape) != (count, width):
                raise ValueError(
                    f"{name} codebook must be ({count}, {width}) for a {count}-vertex body and "
                    f"{width}-feature decoder, got {tuple(codebook.shape)}"
                )
        dtypes = {codebook.dtype for codebook in (geometry_codebook, texture_codebook)}
        dtypes |= {parameter.dtype for decoder in (sdf_decoder, rgb_decoder) for parameter in decoder.parameters()}
        if len(dtypes) > 1:
            raise ValueError(f"codebooks and decoders must share one dtype, got {sorted(map(str, dtypes))}: convert "
                             f"them first (e.g. .float()), or move the avatar as a whole with .to(dtype)")
        # One dtype for everything: the BVH, local coordinates and decoders (`.to(dtype)` keeps it).
        self.register_buffer("body_vertices", body_vertices.to(geometry_codebook.dtype).clone())
        farthest = float(self.body_vertices.abs().max()) if count else 0.0
        step = torch.finfo(self.body_vertices.dtype).eps * farthest  # float32: 0.1 mm from 840 m on
        if step > MAX_COORDINATE_STEP:
            raise ValueError(f"the body lies {farthest:.3g} m from the origin, where {self.body_vertices.dtype} "
                             f"coordinates are {step * 1e3:.2g} mm apart: closest points and surfaces would come out in "
                             f"steps that size. Subtract the body's centre from it and from the query points, and add it "
                             f"back to what comes out (the fit does so itself)")
        self.register_buffer("faces", torch.as_tensor(faces, dtype=torch.int64).clone())
        self.geometry_codebook = nn.Parameter(geometry_codebook.clone())
        self.texture_codebook = nn.Parameter(texture_codebook.clone())
        self.sdf_decoder = sdf_decoder
        self.rgb_decoder = rgb_decoder
        if isinstance(memory_budget, bool) or not isinstance(memory_budget, (int, float)) or \
                not 0 < memory_budget < math.inf:
            raise ValueError(f"memory_budget must be a positive number of bytes, got {memory_budget!r}")
        self.memory_budget = int(memory_budget)
        self.backend = backend
        self._query: BodyQuery | None = None
        self._query_built_on: torch.Tensor | None = None  # a copy of body_vertices when the BVH was built

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_query"] = None  # the BVH holds native handles; copies rebuild it
        return state

    @property
    def query(self) -> BodyQuery:
        vertices = self.body_vertices
        # Compared by value: writes through .data or a numpy view change neither the tensor nor its
        # version counter, and the old tree would then serve the new vertices (~20 us for Anny).
        built_on = self._query_built_on
        if self._query is None or self._query.vertices is not vertices or not torch.equal(built_on, vertices):
            self._query = BodyQuery(vertices, self.faces, backend=self.backend)
            self._query_built_on = vertices.detach().clone()
        return self._query

    def local(self, x: torch.Tensor, face_ids: torch.Tensor | None = None) -> LocalCoords:
        return self.query.local_coords(x.to(self.body_vertices.dtype), face_ids)

    def decode(self, local: LocalCoords, fields: tuple[str, ...] = ("sdf", "rgb")) -> dict[str, torch.Tensor]:
        """Differentiable decoding: {"sdf": (N,), "rgb": (N, 3)} for the requested fields."""
        x_l, n = local.uvd, local.n
        out = {}
        if "sdf" in fields:
            out["sdf"] = self.sdf_decoder(blend(self.geometry_codebook, local), x_l, n)[:, 0]
        if "rgb" in fields:
            out["rgb"] = self.rgb_decoder(blend(self.texture_codebook, local), x_l, n)
        return out

    def sdf(self, x: torch.Tensor) -> torch.Tensor:
        """Signed distance (N,) of the avatar's surface at points x (N, 3)."""
        return self._chunked(x, lambda part: self._decoded(part, ("sdf",))[:, 0])

    def rgb(self, x: torch.Tensor) -> torch.Tensor:
        """Colour (N, 3) in [0, 1] at points x (N, 3)."""
        return self._chunked(x, lambda part: self._decoded(part, ("rgb",)))

    def sdf_and_rgb(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Both fields from one closest-point query: signed distance (N,), colour (N, 3)."""
        both = self._chunked(x, lambda part: self._decoded(part, ("sdf", "rgb")))
        return both[:, 0], both[:, 1:]

    def _decoded(self, x: torch.Tensor, fields: tuple[str, ...]) -> torch.Tensor:
        """The fields at points x side by side (sdf one column, rgb three), from one closest-point query."""
        local = self.local(x)
        block = _decode_block(x)
        parts = []
        for lo in range(0, max(1, len(x)), block):
            out = self.decode(local.rows(lo, lo + block), fields)
            parts.append(torch.cat([out[name] if out[name].dim() == 2 else out[name][:, None] for name in fields], dim=1))
        return torch.cat(parts)

    def sdf_and_grad(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Signed distance (N,) and its gradient in x (N, 3), e.g. for normals."""
        if torch.is_inference_mode_enabled():
            raise RuntimeError("sdf_and_grad needs autograd: call it outside torch.inference_mode() "
                               "(it keeps no graph itself)")

        def one(part: torch.Tensor) -> torch.Tensor:
            with torch.enable_grad():
                part = part.detach().requires_grad_(True)
                value = self.decode(self.local(part), ("sdf",))["sdf"]
                (grad,) = torch.autograd.grad(value.sum(), part)
            return torch.cat([value.detach()[:, None], grad], dim=1)

        def in_blocks(chunk: torch.Tensor) -> torch.Tensor:  # the query too: its torch path keeps a graph
            return torch.cat([one(part) for part in chunk.split(_decode_block(chunk))])

        both = self._chunked(x, in_blocks)
        return both[:, 0], both[:, 1:]

    def _chunked(self, x: torch.Tensor, evaluate) -> torch.Tensor:
        x = torch.as_tensor(x)
        if x.dim() != 2 or x.shape[1] != 3:
            raise ValueError(f"query points must have shape (N, 3), got {tuple(x.shape)}")
        x = x.to(device=self.body_vertices.device, dtype=self.body_vertices.dtype)
        chunk = max(1024, self.memory_budget // _bytes_per_point(self.sdf_decoder.config, self.body_vertices.dtype))
        with torch.no_grad():
            return torch.cat([evaluate(part) for part in x.split(chunk)]) if len(x) else evaluate(x)
