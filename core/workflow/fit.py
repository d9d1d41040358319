"""Fit a scan (paper Sec. 3.4, "Model fitting"): decoders frozen, optimise a new geometry and
texture codebook to a registered scan with the 3D losses, GAN-inversion style.

The body and the ground-truth samples are fixed during a fit, so the local coordinates of every
sample (closest face, barycentrics, d, n) are computed once, together with their Jacobian in x.
The normal term compares the scan's normals with d s / d(x_l, n) (one double backward through
the decoder) times that Jacobian: the SDF's spatial gradient with the blended features held
fixed in x, where training also moves them with the barycentrics. Measured on the held-out set
(docs/ARCHITECTURE.md), the full gradient fits worse (Chamfer 1.317/1.210 mm, F 0.9717 against
1.305/1.031 mm, F 0.9761), so the fit keeps this one. Only the codebooks get gradients.
"""
from __future__ import annotations

import copy
from dataclasses import dataclass, replace

import numpy as np
import torch

from ..checks import refuse_out_of_range, refuse_wrong_types
from ..defaults import FIT_POINTS_PER_STEP, FIT_STEPS
from ..model import FieldDecoder
from ..progress import Progress, Steps, relabelled
from ..query import BodyQuery, blend_rows
from ..train.losses import reconstruction_losses, weighted_loss


@dataclass(frozen=True)
class FitOptions:
    """Defaults follow the official fitting (Adam 5e-3 geometry / 1e-2 texture, betas (0.9,
    0.999), start from the dictionary mean); weights the paper's eq. 4 ratios. With Adam and
    separate codebooks only the ratio normal : sdf matters for geometry."""

    steps: int = FIT_STEPS
    points_per_step: int = FIT_POINTS_PER_STEP
    lr_geometry: float = 5e-3
    lr_texture: float = 1e-2
    betas: tuple[float, float] = (0.9, 0.999)
    w_sdf: float = 1e3
    w_normal: float = 10.0  # 0 skips the normal term (and its double backward)
    w_rgb: float = 1e2
    w_reg: float = 0.0
    geometry: bool = True  # optimise the geometry codebook
    texture: bool = True  # optimise the texture codebook
    tolerance: float = 2e-3  # stop when the smoothed loss improves less than this (relative) ...
    patience: int = 40  # ... over this many steps
    min_steps: int = 60
    max_points: int = 200_000  # samples kept (a fixed random subset): local coordinates are found once for these
    seed: int = 0

    def __post_init__(self) -> None:
        refuse_wrong_types(self)
        # patience 0 never stopped a fit: the plateau test's mean of no steps is NaN
        refuse_out_of_range(self, {"steps": self.steps >= 1, "points_per_step": self.points_per_step >= 1,
                                   "patience": self.patience >= 1, "min_steps": self.min_steps >= 0,
                                   "max_points": self.max_points >= 1, "tolerance": self.tolerance >= 0},
                            "steps, points_per_step, patience and max_points >= 1, min_steps >= 0, tolerance >= 0")
        if not (self.geometry or self.texture):
            raise ValueError("FitOptions: nothing to fit (geometry and texture both off)")


@dataclass
class FitSamples:
    """Ground truth around a scan, engine frame: points (N, 3), sdf (N,), rgb (N, 3) in [0, 1]
    (uint8 0..255, as GroundTruth stores it, is divided by 255), normals (N, 3) unit
    (core.groundtruth.GroundTruth converts with `from_ground_truth`)."""

    points: torch.Tensor
    sdf: torch.Tensor
    rgb: torch.Tensor
    normals: torch.Tensor

    def __post_init__(self) -> None:
        n = len(self.points)
        shapes = {"points": (n, 3), "sdf": (n,), "rgb": (n, 3), "normals": (n, 3)}
        for name, shape in shapes.items():
            value = torch.as_tensor(getattr(self, name)).cpu()  # where the fit runs (frozen_decoders)
            if tuple(value.shape) != shape:
                raise ValueError(f"FitSamples.{name} must have shape {shape}, got {tuple(value.shape)}")
            setattr(self, name, value if name == "rgb" else value.float())
        if n == 0:
            raise ValueError("FitSamples: no ground-truth points")
        self.rgb, outside = unit_colours(self.rgb)
        if outside.any():  # 0..255 floats would be chased through the decoder's sigmoid
            raise ValueError(f"FitSamples.rgb must be colours in [0, 1] (or uint8 0..255); {int(outside.sum())} of "
                             f"{n} are not, e.g. {self.rgb[outside][0].tolist()}: divide 0..255 floats by 255")

    @classmethod
    def from_ground_truth(cls, truth) -> "FitSamples":
        return cls(*(torch.from_numpy(np.array(a)) for a in (truth.points, truth.sdf, truth.rgb, truth.normals)))


def unit_colours(colours: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(float32 colours (..., 3) in [0, 1], whether each lies outside): uint8 is divided by 255;
    floats may round 1e-6 past either end; NaN is outside. The ground truth's and the painted
    images' colours."""
    if colours.dtype == torch.uint8:
        return colours.float() / 255.0, torch.zeros(colours.shape[:-1], dtype=torch.bool)
    colours = colours.float()
    return colours, ~((colours >= -1e-6) & (colours <= 1 + 1e-6)).all(dim=-1)


def frozen_decoders(model, device: torch.device | str = "cpu") -> tuple[FieldDecoder, FieldDecoder]:
    """Float32 copies on `device` of the SDF and RGB decoders with no parameter gradients, from
    a Checkpoint, a NeuralAvatar (on any device) or an (sdf, rgb) pair; the caller's modules are
    never touched. The fit runs on the CPU, where its samples and codebooks are."""
    if hasattr(model, "decoders"):
        pair = model.decoders()
    elif hasattr(model, "sdf_decoder"):
        pair = (copy.deepcopy(model.sdf_decoder), copy.deepcopy(model.rgb_decoder))
    else:
        pair = tuple(copy.deepcopy(decoder) for decoder in model)
    for decoder in pair:
        decoder.requires_grad_(False).eval()
    return pair[0].float().to(device), pair[1].float().to(device)


def mean_codebooks(checkpoint) -> tuple[torch.Tensor, torch.Tensor]:
    """The dictionary mean (M, F) of geometry and texture: the official fit's start. The PCA
    mean is that of the whole training dictionary, also when a shipped file keeps few entries."""
    if "geometry_mean" in checkpoint.pca and "texture_mean" in checkpoint.pca:
        return checkpoint.pca["geometry_mean"].float().clone(), checkpoint.pca["texture_mean"].float().clone()
    return checkpoint.dictionary.geometry.float().mean(0), checkpoint.dictionary.texture.float().mean(0)


class FixedLocal:
    """Local coordinates of fixed points on a fixed body, with d(x_l, n)/dx (N, 6, 3)."""

    def __init__(self, query: BodyQuery, points: torch.Tensor, jacobian: bool, chunk: int = 1 << 16):
        parts = {k: [] for k in ("vertex_ids", "bary", "uvd", "n", "jacobian")}
        faces = query.closest_faces(points)
        for lo in range(0, len(points), chunk):
            x = points[lo:lo + chunk].detach().clone().requires_grad_(jacobian)
            with torch.set_grad_enabled(jacobian):
                local = query.local_coords(x, faces[lo:lo + chunk])
                outputs = torch.cat([local.uvd, local.n], dim=1)
                if jacobian:  # each point's outputs depend on its own x only: 6 backward passes
                    rows = [torch.autograd.grad(outputs[:, k].sum(), x, retain_graph=k < 5)[0] for k in range(6)]
                    parts["jacobian"].append(torch.stack(rows, dim=1))
            parts["vertex_ids"].append(local.vertex_ids)
            parts["bary"].append(local.bary.detach())
            parts["uvd"].append(local.uvd.detach())
            parts["n"].append(local.n.detach())
        self.faces = faces
        self.vertex_ids, self.bary, self.uvd, self.n = (torch.cat(parts[k]) for k in ("vertex_ids", "bary", "uvd", "n"))
        self.jacobian = torch.cat(parts["jacobian"]) if jacobian else None

    def __len__(self) -> int:
        return len(self.bary)

    def blend(self, codebook: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
        return blend_rows(codebook, self.vertex_ids[rows], self.bary[rows])

    def sdf_and_grad(self, sdf_net: FieldDecoder, geometry: torch.Tensor, rows: torch.Tensor,
                     with_grad: bool) -> tuple[torch.Tensor, torch.Tensor | None]:
        """The SDF at the sample rows and, when asked, the gradient the normal loss compares with
        the scan's normals (kept in the graph): d s/d(x_l, n) times the stored Jacobian, with the
        blended features held fixed in x (module doc)."""
        uvd, n = (t[rows].requires_grad_(with_grad) for t in (self.uvd, self.n))
        s = sdf_net(self.blend(geometry, rows), uvd, n)[:, 0]
        if not with_grad:
            return s, None
        d_uvd, d_n = torch.autograd.grad(s.sum(), (uvd, n), create_graph=True)
        return s, torch.einsum("nk,nkc->nc", torch.cat([d_uvd, d_n], dim=1), self.jacobian[rows])


def _check_codebooks(geometry, texture, vertex_count: int, feature_dim: int) -> tuple[torch.Tensor, torch.Tensor]:
    out = []
    for name, codebook in (("geometry", geometry), ("texture", texture)):
        codebook = torch.as_tensor(codebook)
        if tuple(codebook.shape) != (vertex_count, feature_dim):
            raise ValueError(f"initial {name} codebook must be ({vertex_count}, {feature_dim}), got {tuple(codebook.shape)}")
        out.append(codebook.detach().float().cpu().clone())  # never the caller's tensor
    return out[0], out[1]


def _plateau(history: list[float], patience: int, tolerance: float) -> bool:
    """True when the mean loss of the last `patience` steps is within `tolerance` (relative) of
    the mean of the `patience` before."""
    if len(history) < 2 * patience:
        return False
    recent, before = np.mean(history[-patience:]), np.mean(history[-2 * patience:-patience])
    return before - recent < tolerance * abs(before)


def refuse_inference_mode(what: str) -> None:
    """Fits optimise with autograd, which torch.inference_mode() turns off for good (torch.no_grad()
    they override for their own steps)."""
    if torch.is_inference_mode_enabled():
        raise RuntimeError(f"{what} optimises with autograd: call it outside torch.inference_mode()")


def fit_steps(model, body_vertices, faces, samples: FitSamples, init: tuple | None = None,
              options: FitOptions = FitOptions()) -> Steps[tuple[torch.Tensor, torch.Tensor]]:
    """Invert a scan into codebooks. model: a Checkpoint (whose dictionary mean is the default
    start), NeuralAvatar or (sdf, rgb) decoders; body_vertices (M, 3) the registered posed body;
    faces its query faces; samples the scan's ground truth; init (geometry, texture) (M, F) or
    None, on any device. Yields Progress per step; returns new (geometry, texture) float32 (M, F)
    CPU tensors (a codebook that is not optimised comes back as its initial value)."""
    if isinstance(samples, dict) or not isinstance(samples, FitSamples):
        samples = FitSamples.from_ground_truth(samples) if hasattr(samples, "normals") else FitSamples(**samples)
    sdf_net, rgb_net = frozen_decoders(model)
    body_vertices = torch.as_tensor(body_vertices).detach().float().cpu()  # an avatar's on CUDA too
    if init is None:
        if not hasattr(model, "dictionary"):
            raise ValueError("fit_steps: give init codebooks, or a Checkpoint whose dictionary mean is the start")
        init = mean_codebooks(model)
    geometry, texture = _check_codebooks(*init, len(body_vertices), sdf_net.config.feature_dim)
    refuse_inference_mode("fit_steps")

    yield Progress(0, options.steps, "finding local coordinates")
    generator = torch.Generator().manual_seed(options.seed)
    if len(samples.points) > options.max_points:
        keep = torch.randperm(len(samples.points), generator=generator)[:options.max_points]
        samples = FitSamples(samples.points[keep], samples.sdf[keep], samples.rgb[keep], samples.normals[keep])
    query = BodyQuery(body_vertices, faces)
    use_normal = options.geometry and options.w_normal > 0
    local = FixedLocal(query, samples.points, jacobian=use_normal)
    params = []
    if options.geometry:
        geometry.requires_grad_(True)
        params.append({"params": [geometry], "lr": options.lr_geometry})
    if options.texture:
        texture.requires_grad_(True)
        params.append({"params": [texture], "lr": options.lr_texture})
    optimizer = torch.optim.Adam(params, betas=options.betas)
    weights = {"sdf": options.w_sdf, "normal": options.w_normal, "rgb": options.w_rgb, "reg": options.w_reg}
    count = min(options.points_per_step, len(local))
    history: list[float] = []
    for step in range(1, options.steps + 1):
        rows = torch.randperm(len(local), generator=generator)[:count]
        optimizer.zero_grad(set_to_none=True)
        terms = {}
        with torch.enable_grad():  # each step, whatever the caller's torch.no_grad() around next()
            if options.geometry:
                s, grad = local.sdf_and_grad(sdf_net, geometry, rows, use_normal)
                terms.update(reconstruction_losses(s, samples.sdf[rows], grad, samples.normals[rows]))
            if options.texture:
                c = rgb_net(local.blend(texture, rows), local.uvd[rows], local.n[rows])
                terms.update(reconstruction_losses(rgb=c, target_rgb=samples.rgb[rows]))
            if options.w_reg > 0:
                terms.update(reconstruction_losses(codebooks=tuple(p["params"][0] for p in params)))
            loss = weighted_loss(terms, weights)
            loss.backward()
        optimizer.step()
        history.append(loss.item())
        values = {"loss": history[-1], **{k: v.item() for k, v in terms.items()}}
        done = step >= options.min_steps and _plateau(history, options.patience, options.tolerance)
        yield Progress(step, options.steps, "converged" if done else "fitting", values)
        if done:
            break
    return geometry.detach(), texture.detach()


def fit_scan_steps(model, body, scan, body_vertices, init: tuple | None = None, options: FitOptions = FitOptions(),
                   budget_bytes: int | None = None) -> Steps[tuple[torch.Tensor, torch.Tensor]]:
    """fit_steps on a loaded Scan (core.scan) with its cached ground truth (core.groundtruth),
    yielding Progress while that is sampled too: as step 0 of the fit, the share sampled in
    values["sampled"], so that the fit's fraction never goes back."""
    from ..groundtruth import DEFAULT_BUDGET, cached_ground_truth_steps

    body_vertices = np.asarray(torch.as_tensor(body_vertices).detach().cpu(), np.float64)  # a CUDA avatar's too
    # The samples and the body are float32, which keeps ~4 um within 50 m of the origin: a scan far
    # from it (a georeferenced photogrammetry export, 5e6 m) is fitted moved by its body's centre
    # rounded to 100 m (the features do not depend on where the body stands); one near it stays as it is.
    offset = np.round(body_vertices.mean(axis=0) / 100.0) * 100.0
    if offset.any():
        scan, body_vertices = replace(scan, vertices=scan.vertices - offset), body_vertices - offset
    # By default training's budget, so scans already used for training hit the same cache entry.
    sampling = cached_ground_truth_steps(scan, body_vertices, body.faces, budget_bytes=budget_bytes or DEFAULT_BUDGET)
    truth = yield from relabelled(sampling, lambda p: Progress(0, options.steps, p.message, {"sampled": p.fraction}))
    return (yield from fit_steps(model, body_vertices, body.query_faces(), FitSamples.from_ground_truth(truth),
                                 init, options))

