"""Paint views and texture refit (paper Sec. 3.4, "Personalized texture drawing", eq. 5).

Rendering: rays first hit a coarse proxy mesh of the avatar (narrow-band marching cubes), then a
few secant steps on the SDF in a bracket around that hit put each pixel's point on the neural
surface itself; its colour is the RGB decoder's. A pixel keeps its 3D point, so a painted image
becomes (point, colour) pairs. Refit optimises only the texture codebook with the L1 colour loss
at those points; the geometry codebook is not an input to the optimisation, so it stays
bit-identical.

only_changed=True refits locally: the free rows are the vertices of the body faces under changed
pixels, and the loss covers every painted-view pixel that reaches a free row (unchanged pixels
hold their rendered colour, or the avatar's colour of now where its texture changed since the
render), so the paint does not bleed and all other rows stay bit-identical.
"""
from __future__ import annotations

import hashlib
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from ..checks import refuse_out_of_range, refuse_wrong_types
from ..defaults import REFIT_STEPS
from ..progress import Progress, Steps, run_steps
from ..query import BodyQuery
from ..train.render import Camera, raycast, ring_cameras
from .extract import avatar_sdf, largest_component, make_grid, marching_cubes, narrow_band_sdf
from .fit import FixedLocal, _plateau, frozen_decoders, refuse_inference_mode, unit_colours


def avatar_fingerprint(avatar) -> str:
    """Identifies the surface views were rendered from: body vertices and geometry codebook."""
    return _fingerprint(avatar.body_vertices, avatar.geometry_codebook)


def geometry_fingerprint(avatar) -> str:
    """Identifies the geometry codebook alone (the body is compared with a tolerance in Blender)."""
    return _fingerprint(avatar.geometry_codebook)


def texture_fingerprint(avatar) -> str:
    """Identifies the colours views were rendered with: the texture codebook."""
    return _fingerprint(avatar.texture_codebook)


def _fingerprint(*tensors: torch.Tensor) -> str:
    digest = hashlib.sha256()
    for tensor in tensors:
        digest.update(tensor.detach().cpu().float().contiguous().numpy().tobytes())
    return digest.hexdigest()[:20]


@dataclass
class PaintViews:
    """Rendered views of an avatar. images (V, R, R, 3) float32 in [0, 1], row 0 at the top,
    0 off the surface; mask (V, R, R) bool, pixel hits the surface; points (V, R, R, 3) float32
    the surface point under each hit pixel; cameras one per view; fingerprint of the avatar's
    surface and texture_fingerprint of the colours in images ("": the avatar's of now)."""

    images: np.ndarray
    mask: np.ndarray
    points: np.ndarray
    cameras: list[Camera]
    fingerprint: str = ""
    timings: dict[str, float] = field(default_factory=dict)
    texture_fingerprint: str = ""

    @property
    def resolution(self) -> int:
        return int(self.images.shape[1])


def _refine_hits(sdf, origins: torch.Tensor, directions: torch.Tensor, depth: torch.Tensor, bracket: float,
                 iterations: int = 3) -> torch.Tensor:
    """Depths of the SDF's zero near `depth` along each ray: regula falsi (Illinois) in
    [depth - bracket, depth + bracket]; rays without a sign change there keep `depth`."""
    a, b = depth - bracket, depth + bracket
    fa = sdf(origins + a[:, None] * directions)
    fb = sdf(origins + b[:, None] * directions)
    ok = (fa > 0) & (fb <= 0)
    for _ in range(iterations):
        t = b - fb * (b - a) / (fb - fa).where(ok, torch.ones_like(fa))
        t = torch.where(ok, t, depth)
        ft = sdf(origins + t[:, None] * directions)
        left = ft > 0  # zero between t and b
        a, fa = torch.where(left, t, a), torch.where(left, ft, fa * torch.where(left, 1.0, 0.5))
        b, fb = torch.where(left, b, t), torch.where(left, fb * 0.5, ft)
    t = b - fb * (b - a) / (fb - fa).where(ok, torch.ones_like(fa))
    return torch.where(ok, t, depth)


def render_paint_views_steps(avatar, cameras: list[Camera] | None = None, resolution: int = 1024,
                             proxy_voxel: float = 0.008, up_axis: str = "z") -> Steps[PaintViews]:
    """Colour, hit mask and surface point per pixel, for `cameras` (default: the 4 ring cameras
    at 0/90/180/270 degrees on a 2 m circle around the body, `resolution`^2 pixels, around the
    body frame's `up_axis`: BodyModel.up_axis). Yields Progress once for the proxy mesh and once
    per view."""
    started = time.perf_counter()
    vertices = avatar.body_vertices.detach().cpu().float()
    if cameras is None:
        cameras = ring_cameras(vertices.mean(0), resolution=resolution, up_axis=up_axis)
    if not cameras:
        raise ValueError("render_paint_views: no cameras given: pass at least one (or None for the ring cameras)")
    resolutions = sorted({c.resolution for c in cameras})
    if len(resolutions) != 1:
        raise ValueError(f"all paint cameras must have the same resolution, got {resolutions}: "
                         f"give every camera one resolution")
    if resolutions[0] < 1:
        raise ValueError(f"render_paint_views: the resolution must be at least 1 pixel, got {resolutions[0]}")
    total = len(cameras) + 1
    yield Progress(0, total, "proxy surface for the paint views")
    sdf_np = avatar_sdf(avatar)
    grid = make_grid(vertices.numpy(), voxel_size=proxy_voxel, levels=3)
    volume, _ = run_steps(narrow_band_sdf(sdf_np, grid, levels=3))
    proxy_v, proxy_f, _ = marching_cubes(volume, grid)
    proxy_v, proxy_f = largest_component(proxy_v, proxy_f)
    timings = {"proxy": time.perf_counter() - started}
    sdf = lambda x: torch.from_numpy(sdf_np(x.numpy().astype(np.float32)))
    images, masks, points = [], [], []
    for k, camera in enumerate(cameras):
        yield Progress(k + 1, total, f"rendering paint view {k + 1}/{len(cameras)}")
        size = camera.resolution
        origins, directions = camera.image_rays()
        face, bary = raycast(proxy_v, proxy_f, origins, directions)
        hit = face >= 0
        first = torch.from_numpy(np.einsum("nk,nkc->nc", bary[hit].numpy(), proxy_v[proxy_f[face[hit].numpy()]])).float()
        o, d = origins[hit], directions[hit]
        depth = _refine_hits(sdf, o, d, ((first - o) * d).sum(1), bracket=1.5 * proxy_voxel)
        surface = o + depth[:, None] * d
        image = np.zeros((size * size, 3), np.float32)
        where = np.zeros((size * size, 3), np.float32)
        image[hit.numpy()] = avatar.rgb(surface.to(avatar.body_vertices.dtype)).float().cpu().numpy()
        where[hit.numpy()] = surface.cpu().numpy()
        images.append(image.reshape(size, size, 3))
        masks.append(hit.numpy().reshape(size, size))
        points.append(where.reshape(size, size, 3))
    timings["total"] = time.perf_counter() - started
    return PaintViews(np.stack(images), np.stack(masks), np.stack(points), list(cameras), avatar_fingerprint(avatar), timings,
                      texture_fingerprint(avatar))


def render_paint_views(avatar, cameras: list[Camera] | None = None, resolution: int = 1024,
                       proxy_voxel: float = 0.008, up_axis: str = "z") -> PaintViews:
    """render_paint_views_steps run to its end."""
    return run_steps(render_paint_views_steps(avatar, cameras, resolution, proxy_voxel, up_axis))


@dataclass(frozen=True)
class RefitOptions:
    """Official 2D fit: Adam lr 5e-3, betas (0.9, 0.999), L1 colour."""

    steps: int = REFIT_STEPS
    pixels_per_step: int = 16384
    lr: float = 5e-3
    betas: tuple[float, float] = (0.9, 0.999)
    change_threshold: float = 1.5 / 255  # a pixel counts as painted when a channel moved more than this
    tolerance: float = 2e-3
    patience: int = 30
    min_steps: int = 40
    seed: int = 0

    def __post_init__(self) -> None:
        refuse_wrong_types(self)
        refuse_out_of_range(self, {"steps": self.steps >= 1, "pixels_per_step": self.pixels_per_step >= 1,
                                   "patience": self.patience >= 1, "min_steps": self.min_steps >= 0,
                                   "tolerance": self.tolerance >= 0},
                            "steps, pixels_per_step and patience >= 1, min_steps >= 0, tolerance >= 0")


def _edited(views: PaintViews, edited_images) -> np.ndarray:
    edited = np.asarray(edited_images)
    if edited.ndim == 3:
        edited = edited[None]
    if edited.ndim != 4 or edited.shape[:3] != views.images.shape[:3] or edited.shape[3] not in (3, 4):
        raise ValueError(f"edited images must be {views.images.shape[:3]} x 3 (or 4) channels like the rendered "
                         f"views, got {edited.shape}: paint on the images render_paint_views made")
    edited, outside = unit_colours(torch.from_numpy(np.array(edited[..., :3])))  # a copy: never the caller's buffer
    if outside.any():
        raise ValueError("edited images must hold colours in [0, 1] (float) or 0..255 (uint8)")
    return edited.numpy()


def refit_texture_steps(avatar, views: PaintViews, edited_images, only_changed: bool = True,
                        options: RefitOptions = RefitOptions()) -> Steps[torch.Tensor]:
    """Refit the avatar's texture codebook to painted views (module doc). edited_images
    (V, R, R, 3|4) float in [0, 1] or uint8, same layout as views.images. Returns the new
    texture codebook (M, F) in the avatar's dtype (the refit itself runs in float32); the avatar
    is not modified."""
    if views.fingerprint != avatar_fingerprint(avatar):
        raise ValueError("these views were rendered from a different avatar, pose or geometry: render the "
                         "views again (Render Paint Views; render_paint_views in scripts) and paint on those")
    refuse_inference_mode("refit_texture_steps")
    if not views.mask.any():
        raise ValueError("the views see none of the avatar (no pixel hits its surface): aim the cameras at it and "
                         "render the views again")
    edited = _edited(views, edited_images)
    changed = views.mask & (np.abs(edited - views.images).max(-1) > options.change_threshold)
    if only_changed and not changed.any():
        raise ValueError("the edited images do not differ from the rendered views on the avatar: nothing to refit. "
                         "Paint on a view first (Image Editor, Mode: Paint), or turn off 'Only painted areas' "
                         "(only_changed=False) to refit to the views as they are")
    device = avatar.body_vertices.device  # every tensor below lives with the avatar (CPU or GPU)
    points = torch.from_numpy(np.asarray(views.points[views.mask], np.float32)).to(device)  # as the decoders
    targets = torch.from_numpy(edited[views.mask]).to(device)
    if only_changed and views.texture_fingerprint not in ("", texture_fingerprint(avatar)):
        # The texture changed since the render (a refit, swap or sample): the unpainted pixels hold
        # the avatar's colours of now, as in the Blender operator, or the refit would pull the
        # rows it frees back toward the colours of the render.
        yield Progress(0, options.steps, "colours of the views now")
        with torch.no_grad():
            now = avatar.rgb(points.to(avatar.body_vertices.dtype)).float()
        targets = torch.where(torch.from_numpy(changed[views.mask]).to(device)[:, None], targets, now)
    _, rgb_net = frozen_decoders(avatar, device)
    local = FixedLocal(BodyQuery(avatar.body_vertices.detach().float(), avatar.faces), points, jacobian=False)
    texture = avatar.texture_codebook.detach().float().clone()
    if only_changed:
        free = local.vertex_ids[torch.from_numpy(changed[views.mask]).to(device)].unique()
        rows_in_use = torch.nonzero(torch.isin(local.vertex_ids, free).any(1))[:, 0]
    else:
        free = local.vertex_ids.unique()
        rows_in_use = torch.arange(len(local), device=device)
    variable = texture[free].clone().requires_grad_(True)
    optimizer = torch.optim.Adam([variable], lr=options.lr, betas=options.betas)
    generator = torch.Generator().manual_seed(options.seed)  # on the CPU: the same pixels on every device
    count = min(options.pixels_per_step, len(rows_in_use))
    history: list[float] = []
    for step in range(1, options.steps + 1):
        rows = rows_in_use[torch.randperm(len(rows_in_use), generator=generator)[:count].to(device)]
        optimizer.zero_grad(set_to_none=True)
        with torch.enable_grad():  # each step, whatever the caller's torch.no_grad() around next()
            codebook = texture.index_put((free,), variable)  # only the free rows carry gradients
            colour = rgb_net(local.blend(codebook, rows), local.uvd[rows], local.n[rows])
            loss = (colour - targets[rows]).abs().mean()
            loss.backward()
        optimizer.step()
        history.append(loss.item())
        done = step >= options.min_steps and _plateau(history, options.patience, options.tolerance)
        yield Progress(step, options.steps, "converged" if done else "refitting texture",
                       {"rgb": history[-1], "pixels": float(len(rows_in_use)), "rows": float(len(free))})
        if done:
            break
    refitted = texture.index_put((free,), variable.detach())
    # How close the paint comes back (the decoder cannot reach every colour: saturated hues come
    # back duller), over the painted pixels, or every pixel when none was painted.
    checked = torch.nonzero(torch.from_numpy(changed[views.mask]).to(device))[:, 0] if changed.any() \
        else torch.arange(len(local), device=device)
    with torch.no_grad():
        colour = rgb_net(local.blend(refitted, checked), local.uvd[checked], local.n[checked])
    yield Progress(step, options.steps, "paint matched",
                   {"paint_error": (colour - targets[checked]).abs().mean().item()})
    # in the avatar's dtype, the rows not refitted as they were (float64 ones too)
    return avatar.texture_codebook.detach().index_put((free,), variable.detach().to(avatar.texture_codebook.dtype))
