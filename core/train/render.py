"""Rendering for the 2D adversarial stage (paper Supp. B.2).

Real patches: the scan ray-cast from 4 cameras at 0/90/180/270 degrees on a 2 m circle around the
body's centre, its mean vertex (colour and camera-space normal per pixel), cut into square patches
around the body's joints. Fake patches: the same pixels' rays marched through the implicit surface
of a sampled codebook; the first SDF sign change (refined by a secant step; a gap between two
samples that may hide a thin part is sampled again) is the surface point, whose colour comes
from the RGB decoder and normal from central finite differences of the SDF.
Background pixels are 0 in both.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch


@dataclass(frozen=True)
class Camera:
    """A pinhole camera; pixel (row, col) looks along forward + (col - c) / f right - (row - c) / f up."""

    origin: torch.Tensor  # (3,)
    rotation: torch.Tensor  # (3, 3) rows: right, up, forward (world axes)
    focal: float  # pixels
    resolution: int

    def rays(self, rows: torch.Tensor, cols: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Origins and unit directions (N, 3) through pixel centres."""
        centre = (self.resolution - 1) / 2
        right, up, forward = self.rotation
        directions = forward + (cols.float() - centre)[:, None] / self.focal * right \
            - (rows.float() - centre)[:, None] / self.focal * up
        directions = directions / directions.norm(dim=1, keepdim=True)
        return self.origin.expand_as(directions), directions

    def image_rays(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The rays of every pixel, row by row (resolution^2, 3)."""
        rows, cols = torch.meshgrid(torch.arange(self.resolution), torch.arange(self.resolution), indexing="ij")
        return self.rays(rows.reshape(-1), cols.reshape(-1))

    def project(self, points: torch.Tensor) -> torch.Tensor:
        """(N, 2) pixel (row, col) of world points."""
        local = (points - self.origin) @ self.rotation.T
        centre = (self.resolution - 1) / 2
        return torch.stack([centre - self.focal * local[:, 1] / local[:, 2],
                            centre + self.focal * local[:, 0] / local[:, 2]], dim=1)

    def to_camera(self, vectors: torch.Tensor) -> torch.Tensor:
        return vectors @ self.rotation.T.to(vectors)


def ring_cameras(centre: torch.Tensor, distance: float = 2.0, resolution: int = 256, fov_degrees: float = 60.0,
                 up_axis: str = "z") -> list[Camera]:
    """4 cameras on a horizontal circle around `centre`, looking at it: front, left, back, right
    of a body facing -Y with Z up (Anny), or facing +Z with Y up (SMPL-X, up_axis "y": the same
    ring in that frame)."""
    if up_axis not in ("y", "z"):
        raise ValueError(f"up_axis must be 'y' or 'z', got {up_axis!r}")
    from ..scan.io import z_up_to_y_up

    to_frame = (lambda v: v) if up_axis == "z" else z_up_to_y_up
    focal = resolution / 2 / math.tan(math.radians(fov_degrees) / 2)
    cameras = []
    for angle in (0.0, 90.0, 180.0, 270.0):
        a = math.radians(angle)
        offset = distance * torch.tensor([math.sin(a), -math.cos(a), 0.0])  # 0 deg: in front (-Y)
        forward = -offset / offset.norm()
        up = torch.tensor([0.0, 0.0, 1.0])
        right = torch.linalg.cross(forward, up)
        right = right / right.norm()
        rotation = torch.stack([right, torch.linalg.cross(right, forward), forward])
        cameras.append(Camera((centre + to_frame(offset)).float(), to_frame(rotation).float(), focal, resolution))
    return cameras


@functools.lru_cache(maxsize=1)
def _ray_kernel():
    from ..warp_runtime import KERNEL_OPTIONS, load_warp

    wp = load_warp()

    @wp.kernel(**KERNEL_OPTIONS)
    def cast(mesh: wp.uint64, origins: wp.array(dtype=wp.vec3), directions: wp.array(dtype=wp.vec3),
             t: wp.array(dtype=float), face: wp.array(dtype=int), uv: wp.array(dtype=wp.vec2)):
        i = wp.tid()
        hit = wp.mesh_query_ray(mesh, origins[i], directions[i], 1.0e6)
        if hit.result:
            t[i] = hit.t
            face[i] = hit.face
            uv[i] = wp.vec2(hit.u, hit.v)
        else:
            face[i] = -1

    return wp, cast


def raycast(vertices: np.ndarray, faces: np.ndarray, origins: torch.Tensor, directions: torch.Tensor):
    """First hits of rays on a triangle mesh: (face (N,) int64, -1 for a miss; barycentric (N, 3))."""
    if len(faces) == 0:  # warp's BVH of no faces crashes the process
        raise ValueError("Cannot ray-cast a mesh without faces")
    wp, kernel = _ray_kernel()
    mesh = wp.Mesh(points=wp.array(np.asarray(vertices, np.float32), dtype=wp.vec3),
                   indices=wp.array(np.asarray(faces, np.int32).ravel(), dtype=int))
    count = len(origins)
    t = wp.zeros(count, dtype=float)
    face = wp.zeros(count, dtype=int)
    uv = wp.zeros(count, dtype=wp.vec2)
    wp.launch(kernel, dim=count, inputs=[mesh.id, wp.array(origins.numpy().astype(np.float32), dtype=wp.vec3),
                                         wp.array(directions.numpy().astype(np.float32), dtype=wp.vec3), t, face, uv])
    face_ids = torch.from_numpy(face.numpy().astype(np.int64))
    u, v = torch.from_numpy(uv.numpy()).T
    return face_ids, torch.stack([u, v, 1.0 - u - v], dim=1)  # warp: p = u*v0 + v*v1 + (1-u-v)*v2


REFINE_SAMPLES = 8  # samples added inside a gap between two samples that may hide a thin part


def march(sdf: Callable[[torch.Tensor], torch.Tensor], origins: torch.Tensor, directions: torch.Tensor,
          near: torch.Tensor, far: torch.Tensor, samples: int = 32) -> tuple[torch.Tensor, torch.Tensor]:
    """First outside-to-inside sign change of `sdf` along each ray between near and far (N,):
    (surface points (N, 3), hit mask (N,)). No gradient."""
    if samples < 2:
        raise ValueError(f"march needs 2 or more samples a ray to find a sign change, got {samples}")

    def along(rows: torch.Tensor, depths: torch.Tensor) -> torch.Tensor:
        points = origins[rows, None] + depths[..., None] * directions[rows, None]
        return sdf(points.reshape(-1, 3)).reshape(depths.shape)

    with torch.no_grad():
        every = torch.arange(len(origins), device=origins.device)
        depths = near[:, None] + (far - near)[:, None] * torch.linspace(0.0, 1.0, samples, device=origins.device)[None]
        values = along(every, depths)  # (N, S)
        depth, hit = _first_crossing(depths, values)
        # A part thinner than the spacing (a finger seen edge-on: 3 cm over a 0.9 m span) can lie
        # between two samples outside it, and the ray then ends on what is behind it. As the SDF is
        # about a distance, only where the two values add up to less than the spacing: the first
        # such gap, if no sign change comes before it, is sampled again REFINE_SAMPLES times.
        spacing = ((far - near) / (samples - 1))[:, None]
        outside = values[:, :-1] > 0
        narrow = outside & (values[:, 1:] > 0) & (values[:, :-1] + values[:, 1:] < spacing)
        first = (narrow | outside & (values[:, 1:] <= 0)).float().argmax(dim=1)
        rows = every[narrow[every, first]]
        if len(rows):
            gap = first[rows]
            inner = torch.linspace(0.0, 1.0, REFINE_SAMPLES + 2, device=origins.device)[None]
            fine = depths[rows, gap, None] + (depths[rows, gap + 1] - depths[rows, gap])[:, None] * inner
            fine_values = torch.cat([values[rows, gap, None], along(rows, fine[:, 1:-1]), values[rows, gap + 1, None]],
                                    dim=1)
            fine_depth, fine_hit = _first_crossing(fine, fine_values)
            depth[rows[fine_hit]], hit[rows[fine_hit]] = fine_depth[fine_hit], True
        depth = torch.where(hit, depth, near)  # misses: a finite point, masked out by the caller
        return origins + depth[:, None] * directions, hit


def _first_crossing(depths: torch.Tensor, values: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per row of samples (depths, values (N, S)): the depth of the first outside-to-inside sign
    change, by a secant step between its two samples, and whether there is one."""
    crossing = (values[:, :-1] > 0) & (values[:, 1:] <= 0)
    first = crossing.float().argmax(dim=1)
    rows = torch.arange(len(values), device=values.device)
    v0, v1 = values[rows, first], values[rows, first + 1]
    d0, d1 = depths[rows, first], depths[rows, first + 1]
    return d0 + (d1 - d0) * v0 / (v0 - v1).clamp_min(1e-9), crossing.any(dim=1)


def finite_difference_normals(sdf: Callable[[torch.Tensor], torch.Tensor], points: torch.Tensor, eps: float = 2e-3) -> torch.Tensor:
    """Unit normals from central differences of the SDF (differentiable in the SDF's parameters)."""
    offsets = eps * torch.eye(3, dtype=points.dtype, device=points.device)
    shifted = torch.cat([points[:, None] + offsets, points[:, None] - offsets], dim=1)  # (N, 6, 3)
    values = sdf(shifted.reshape(-1, 3)).reshape(len(points), 2, 3)
    gradient = values[:, 0] - values[:, 1]
    return gradient / gradient.norm(dim=1, keepdim=True).clamp_min(1e-9)


def approximate_joints(vertices: torch.Tensor, skin_indices: np.ndarray, skin_weights: np.ndarray,
                       bones: list[int]) -> torch.Tensor:
    """Joint positions (len(bones), 3) as skin-weighted centroids of the posed vertices."""
    weights = np.zeros((len(vertices), len(bones)))
    for column, bone in enumerate(bones):
        weights[:, column] = (skin_weights * (skin_indices == bone)).sum(axis=1)
    weights = torch.as_tensor(weights, dtype=vertices.dtype)
    return (weights.T @ vertices) / weights.sum(0)[:, None].clamp_min(1e-9)


def patch_pixels(centre: torch.Tensor, size: int, resolution: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Row and column indices (size*size,) of a square patch around a pixel, kept in the image."""
    half = size // 2
    top = int(min(max(round(float(centre[0])) - half, 0), resolution - size))
    left = int(min(max(round(float(centre[1])) - half, 0), resolution - size))
    rows, cols = torch.meshgrid(torch.arange(top, top + size), torch.arange(left, left + size), indexing="ij")
    return rows.reshape(-1), cols.reshape(-1)


def render_mesh_views(vertices: np.ndarray, faces: np.ndarray, colour_at: Callable[[np.ndarray, np.ndarray], np.ndarray],
                      cameras: list[Camera]) -> torch.Tensor:
    """Colour and camera-space normal images of a mesh: (views, 6, R, R), 0 where rays miss.
    colour_at(face ids (N,), barycentrics (N, 3)) -> (N, 3) colours in [0, 1]."""
    vertices = np.asarray(vertices, np.float64)
    face_normals = np.cross(vertices[faces[:, 1]] - vertices[faces[:, 0]], vertices[faces[:, 2]] - vertices[faces[:, 0]])
    face_normals /= np.linalg.norm(face_normals, axis=1, keepdims=True).clip(1e-12)
    images = []
    for camera in cameras:
        size = camera.resolution
        origins, directions = camera.image_rays()
        face, bary = raycast(vertices, faces, origins, directions)
        hit = face >= 0
        image = torch.zeros(size * size, 6)
        hit_faces = face[hit].numpy()
        image[hit, :3] = torch.as_tensor(colour_at(hit_faces, bary[hit].numpy()), dtype=torch.float32)
        image[hit, 3:] = camera.to_camera(torch.as_tensor(face_normals[hit_faces], dtype=torch.float32))
        images.append(image.T.reshape(6, size, size))
    return torch.stack(images)
