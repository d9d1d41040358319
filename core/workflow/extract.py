"""Extract the avatar's surface as a textured mesh (paper Sec. 3.4, Supp. B.5): marching cubes of
the SDF around the posed body, coloured by the RGB decoder, UV-atlased and baked.

Narrow band, coarse to fine: the grid has (n - 1) divisible by 2^levels on each axis. The
coarsest lattice (every 2^levels-th point) is evaluated in full. Each finer level predicts its
points by trilinear interpolation of the level above and evaluates only those whose prediction
is within 2 `band` cell sizes of zero; then, until nothing changes (at most `max_closure` passes
a level), every cell whose corners change sign but are not all evaluated gets its corners
evaluated (the surface moved off the prediction): one pass over the level's grid finds them,
after it only cells touching the points just evaluated are looked at.
Far points keep their interpolated value, which has the sign of the evaluated points around them.
Marching cubes then runs on the full volume. About 1-3% of the dense grid reaches the MLP.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Iterator

import numpy as np
import torch

from ..checks import refuse_out_of_range, refuse_wrong_types
from ..decimation import AGGRESSIVENESS, closed_decimation, decimated
from ..defaults import EXTRACT_PADDING
from ..paths import write_together
from ..trimesh_loader import load_trimesh
from ..progress import Progress, Steps, relabelled
from ..scan.io import largest_piece_faces, without_unused_vertices

DENSE_EQUIVALENT = 300  # default grid: as many points as 300^3, isotropic, over the body + the default padding


@dataclass
class TexturedMesh:
    """vertices (V, 3) float32 metres, in the body frame (Z up; SMPL-X's Y up); faces (F, 3) int32 counter-clockwise from outside;
    normals (V, 3) float32 unit outward; vertex_colors (V, 3) float32 in [0, 1]; uv (V, 2) float32
    (OBJ/Blender convention: v = 0 at the image's bottom) and texture (H, W, 3) uint8 (row 0 at
    the top), both None without an atlas. Vertices on UV seams are split, so V counts copies.
    capped_at_border: the surface reached the grid's border and was closed flat there (more
    padding gives the rest of it)."""

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray
    vertex_colors: np.ndarray
    uv: np.ndarray | None = None
    texture: np.ndarray | None = None
    capped_at_border: bool = False

    @property
    def has_texture(self) -> bool:
        return self.uv is not None and self.texture is not None


@dataclass(frozen=True)
class Grid:
    """A regular lattice: low corner (3,), spacing (3,), counts (3,) of points per axis."""

    low: np.ndarray
    spacing: np.ndarray
    counts: tuple[int, int, int]

    @property
    def size(self) -> int:
        return int(np.prod(self.counts))

    def points(self, index: np.ndarray) -> np.ndarray:
        """World points (N, 3) of integer lattice indices (N, 3)."""
        return self.low + index * self.spacing


MAX_TEXTURE_SIZE = 8192  # the Blender operator's maximum too
MIN_ATLAS_FACES = 100  # the fewest faces `atlas_faces` may ask for (the Blender operator's too)
MAX_GRID_POINTS = 2.5e8  # ~1 GB per float32 volume, 9x the default 300^3 (a ~2 mm voxel over a body)
# Coarse-to-fine levels whose smallest grid, (2^levels + 1)^3 points, stays within MAX_GRID_POINTS
MAX_LEVELS = int(math.log2(math.floor(MAX_GRID_POINTS ** (1 / 3)) - 1))


def make_grid(body_vertices, resolution=None, voxel_size: float | None = None, padding: float = EXTRACT_PADDING,
              levels: int = 0) -> Grid:
    """The grid over the body's bounds grown by `padding`: `resolution` points per axis (an int
    or 3 ints), or a cubic `voxel_size` in metres, or by default isotropic voxels giving as many
    points as 300^3 over the bounds grown by at most the default padding (more padding widens the
    grid, not its voxels, up to the finest the grid's cap allows: at 1 m they were 10.6 mm,
    coarser than a Preview). Counts are rounded up to 1 + a multiple of 2^levels: a resolution
    then spreads over the same bounds (finer), a voxel size grows the bounds. Grids above
    MAX_GRID_POINTS are refused before any work."""
    vertices = np.asarray(body_vertices, np.float64)
    low, high = vertices.min(0) - padding, vertices.max(0) + padding
    extent = high - low
    if resolution is not None and voxel_size is not None:
        raise ValueError("give resolution or voxel_size, not both")
    if not 0 <= levels <= MAX_LEVELS:  # a coarser start would need a grid over the limit however large the voxel
        raise ValueError(f"levels must be 0 to {MAX_LEVELS}, got {levels}")
    step = 2 ** levels
    if resolution is not None:
        given = np.asarray(resolution)
        if given.shape not in ((), (3,)) or given.dtype.kind not in "iu" or (given < 2).any():
            raise ValueError(f"resolution must be an integer >= 2, or 3 of them (points per axis), got {resolution!r}")
        # Rounded up to the coarse-to-fine step first, then spread over the bounds: finer, not wider.
        counts = (np.ceil((np.broadcast_to(given, (3,)) - 1) / step).astype(np.int64) * step) + 1
        spacing = extent / (counts - 1)
    else:
        if voxel_size is None:  # the finest the grid's cap allows where a padding near 1 m would pass it
            bounds = extent - 2 * max(0.0, padding - EXTRACT_PADDING)
            voxel_size = float(np.cbrt(np.prod(bounds) / DENSE_EQUIVALENT ** 3))
            if np.prod(_voxel_counts(extent, voxel_size, step).astype(np.float64)) > MAX_GRID_POINTS:
                voxel_size = _finest_voxel(extent, step)
        if not 0 < voxel_size < np.inf:
            raise ValueError(f"voxel_size must be a positive length in metres, got {voxel_size}")
        if voxel_size > extent.min() / 2:  # no grid point would fall inside the body: no surface
            raise ValueError(f"voxel_size {voxel_size:g} m is more than half the padded body's thinnest side "
                             f"({extent.min():.2f} m): nothing of the body would show. Voxel sizes are in metres "
                             "(1 cm is 0.01); leave it unset for the default (as many points as 300^3 over the "
                             "bounds: about 4 mm on a person)")
        spacing = np.full(3, float(voxel_size))
        counts = _voxel_counts(extent, float(voxel_size), step)
    if np.prod(counts.astype(np.float64)) > MAX_GRID_POINTS:  # before any work: the volume alone is 4 bytes a point
        raise ValueError(f"a grid of {counts[0]}x{counts[1]}x{counts[2]} points ({np.prod(counts.astype(np.float64)):.2g}) "
                         f"is more than this machine should hold ({MAX_GRID_POINTS:.2g} points): use a voxel size of "
                         f"at least {_finest_voxel(extent, step) * 1000:.1f} mm, or fewer points per axis")
    centre = (low + high) / 2
    return Grid(centre - (counts - 1) * spacing / 2, spacing, tuple(int(c) for c in counts))


def _voxel_counts(extent: np.ndarray, voxel_size: float, step: int) -> np.ndarray:
    """Points per axis for a cubic voxel: the bounds covered, then 1 + a multiple of step."""
    counts = np.ceil(extent / voxel_size).astype(np.int64) + 1
    return (np.ceil((counts - 1) / step).astype(np.int64) * step) + 1


def _finest_voxel(extent: np.ndarray, step: int) -> float:
    """The finest voxel, in whole tenths of a millimetre, whose grid (rounded as _voxel_counts
    rounds) stays within MAX_GRID_POINTS: the size the refusal suggests is then accepted."""
    tenths = math.ceil(np.cbrt(np.prod(extent) / MAX_GRID_POINTS) * 1e4)  # without the rounding: a lower bound
    while np.prod(_voxel_counts(extent, tenths / 1e4, step).astype(np.float64)) > MAX_GRID_POINTS:
        tenths += 1
    return tenths / 1e4  # as the typed size: 15 / 1e4 is the float 0.0015


# Points per sdf call on a grid: a call's lattice indices (int64) and points (float64, then float32)
# take ~60 bytes a point, 15 times the float32 volume (a whole 2.5e8-point grid at once ran out of
# memory); 2M points (~120 MB) keep a default extraction's band levels in one call each, whose
# queries run faster in bulk (2^18-point calls made its SDF stage ~15 % slower).
SDF_CHUNK = 1 << 21


def _lattice_index(flat: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    """Lattice indices (N, 3) of C-order flat indices (N,) in an array of `shape`."""
    return np.stack(np.unravel_index(flat, shape), axis=1)


def _upsample(values: np.ndarray) -> np.ndarray:
    """Trilinear x2 refinement of a lattice: (n) -> (2n - 1) per axis."""
    for axis in range(3):
        shape = list(values.shape)
        shape[axis] = 2 * shape[axis] - 1
        out = np.empty(shape, values.dtype)
        take = lambda s: tuple(s if a == axis else slice(None) for a in range(3))
        out[take(slice(0, None, 2))] = values
        out[take(slice(1, None, 2))] = 0.5 * (values[take(slice(0, -1))] + values[take(slice(1, None))])
        values = out
    return values


def _crossing_cells(values: np.ndarray) -> np.ndarray:
    """(n-1)^3 bool: cells whose 8 corners do not all have the same sign."""
    inside = values < 0
    corners = [inside[i:i + inside.shape[0] - 1, j:j + inside.shape[1] - 1, k:k + inside.shape[2] - 1]
               for i in (0, 1) for j in (0, 1) for k in (0, 1)]
    anyin, allin = corners[0].copy(), corners[0].copy()
    for c in corners[1:]:
        anyin |= c
        allin &= c
    return anyin & ~allin


_CORNERS = np.array([(i, j, k) for i in (0, 1) for j in (0, 1) for k in (0, 1)])  # a cell's corners from its low one


def _flat_offsets(offsets: np.ndarray, shape: tuple[int, int, int]) -> np.ndarray:
    """Lattice offsets (K, 3) as offsets of C-order flat indices in an array of `shape`."""
    return offsets @ np.array([shape[1] * shape[2], shape[2], 1])


def _cell_corners(cells: np.ndarray, shape: tuple[int, int, int]) -> np.ndarray:
    """Flat indices of the lattice points that are corners of the flagged cells ((n-1)^3 bool)."""
    out = np.zeros(shape, bool)
    nx, ny, nz = cells.shape
    for i, j, k in _CORNERS:
        out[i:i + nx, j:j + ny, k:k + nz] |= cells
    return np.flatnonzero(out)


def _unique(flat: np.ndarray, size: int) -> np.ndarray:
    """The distinct flat indices, sorted (through a mask: cheaper than sorting millions)."""
    mask = np.zeros(size, bool)
    mask[flat] = True
    return np.flatnonzero(mask)


def _corners_of_crossing_cells_near(points: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Flat indices of the corners of the cells that touch one of the flat `points` and cross
    zero: where a change of the values at `points` can have made new crossing cells."""
    shape = values.shape
    coords = np.unravel_index(points, shape)
    # A cell with low corner p - o exists when 0 <= p - o <= n - 2 on every axis.
    fits = [np.stack([c <= n - 2, c >= 1], axis=1) for c, n in zip(coords, shape)]
    valid = fits[0][:, _CORNERS[:, 0]] & fits[1][:, _CORNERS[:, 1]] & fits[2][:, _CORNERS[:, 2]]
    offsets = _flat_offsets(_CORNERS, shape)
    cells = _unique((points[:, None] - offsets)[valid], values.size)
    corners = cells[:, None] + offsets
    inside = values.reshape(-1)[corners] < 0
    return corners[inside.any(1) & ~inside.all(1)].reshape(-1)


def narrow_band_sdf(sdf, grid: Grid, levels: int = 4, band: float = 1.0, coarse_band: float = 2.0,
                    max_closure: int = 8, chunk: int = SDF_CHUNK) -> Steps[tuple[np.ndarray, int]]:
    """The SDF on `grid` ((n-1) divisible by 2^levels) evaluated coarse to fine (module doc).
    sdf(points (N, 3) float32 ndarray) -> (N,) ndarray, called with at most `chunk` points.
    Returns (volume float32, points evaluated)."""
    step = 2 ** levels
    if any((c - 1) % step for c in grid.counts):
        raise ValueError(f"grid counts {grid.counts} need (n - 1) divisible by {step}; use make_grid(levels={levels})")
    evaluated = 0

    def run(values: np.ndarray, known: np.ndarray, flat: np.ndarray, stride: int) -> None:
        nonlocal evaluated
        for lo in range(0, len(flat), chunk):
            part = flat[lo:lo + chunk]
            values.reshape(-1)[part] = sdf(grid.points(_lattice_index(part, values.shape) * stride).astype(np.float32))
        known.reshape(-1)[flat] = True
        evaluated += len(flat)

    coarse_shape = tuple((c - 1) // step + 1 for c in grid.counts)
    values = np.zeros(coarse_shape, np.float32)
    known = np.zeros(coarse_shape, bool)
    # The coarsest lattice a chunk of flat indices at a time: with levels=0 it is the whole grid,
    # whose flat indices alone would be 8 bytes a point.
    for lo in range(0, values.size, chunk):
        run(values, known, np.arange(lo, min(lo + chunk, values.size)), step)
    for level in range(levels - 1, -1, -1):
        stride = 2 ** level
        yield Progress(levels - level, levels + 1, f"narrow band: level {level}", {"evaluated": float(evaluated)})
        values = _upsample(values)
        parent_known = known
        known = np.zeros(values.shape, bool)
        known[::2, ::2, ::2] = parent_known
        cell = float(grid.spacing.max() * stride)
        width = band if level == 0 else coarse_band
        run(values, known, np.flatnonzero((np.abs(values) < width * 2 * cell) & ~known), stride)
        # Cells crossing zero with predicted corners: evaluate those corners, until none is left
        # or max_closure passes have run.
        # One pass over the grid; after it, new such cells can only touch the points just evaluated.
        candidates = _cell_corners(_crossing_cells(values), values.shape)
        for _ in range(max_closure):
            missing = _unique(candidates[~known.reshape(-1)[candidates]], values.size)
            if not len(missing):
                break
            run(values, known, missing, stride)
            candidates = _corners_of_crossing_cells_near(missing, values)
    return values, evaluated


def dense_sdf(sdf, grid: Grid, chunk: int = SDF_CHUNK) -> np.ndarray:
    """The SDF at every grid point (the reference narrow_band_sdf is measured against), C order,
    `chunk` points per sdf call; the lattice indices too are built a chunk at a time."""
    out = np.empty(grid.size, np.float32)
    for lo in range(0, grid.size, chunk):
        index = _lattice_index(np.arange(lo, min(lo + chunk, grid.size)), grid.counts)
        out[lo:lo + chunk] = sdf(grid.points(index).astype(np.float32))
    return out.reshape(grid.counts)


def avatar_sdf(avatar):
    """numpy in, numpy out SDF of a NeuralAvatar, float32 (what the grid code calls)."""
    dtype = avatar.body_vertices.dtype

    def sdf(points: np.ndarray) -> np.ndarray:
        return avatar.sdf(torch.from_numpy(points).to(dtype)).float().cpu().numpy()

    return sdf


def marching_cubes(volume: np.ndarray, grid: Grid) -> tuple[np.ndarray, np.ndarray, bool]:
    """Zero level set of `volume` as (vertices (V, 3) float64 world, faces (F, 3) int64, capped),
    triangles counter-clockwise seen from outside (positive side). Where the inside reaches the
    grid's border the volume gets a frame of outside values, so the mesh is closed there (an open
    one has no inside for the orientation, the atlas or a 3D printer); `capped` says it was."""
    from skimage.measure import marching_cubes as skimage_mc

    if not (volume.min() < 0 < volume.max()):
        raise ValueError("the SDF does not cross zero inside the grid: no surface to extract "
                         "(is the codebook trained, the body inside the grid?)")
    capped = any((np.moveaxis(volume, axis, 0)[end] < 0).any() for axis in range(3) for end in (0, -1))
    low = grid.low
    if capped:
        volume, low = np.pad(volume, 1, constant_values=float(grid.spacing.max())), low - grid.spacing
    vertices, faces, _, _ = skimage_mc(volume, 0.0, spacing=tuple(grid.spacing), allow_degenerate=False)
    return vertices + low, faces.astype(np.int64), capped  # skimage winds them outward for sdf < 0 inside


def largest_component(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The largest connected piece (drops floaters), vertices renumbered."""
    return without_unused_vertices(vertices, largest_piece_faces(faces, len(vertices)))


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals (follow the winding)."""
    corners = vertices[faces]
    weighted = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    normals = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(normals, faces[:, k], weighted)
    return normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-20)


def project_to_surface(avatar, vertices: np.ndarray, iterations: int = 1) -> np.ndarray:
    """Newton steps x <- x - s(x) grad s / |grad s|^2 onto the zero level (after subdivision).
    A signed distance has |grad s| ~ 1; where a learned one's gradient nearly vanishes, |grad s|
    counts as 0.5 at least, so no step is longer than 2 |s(x)|."""
    x = torch.from_numpy(np.asarray(vertices, np.float64))
    for _ in range(iterations):
        value, grad = avatar.sdf_and_grad(x.to(avatar.body_vertices.dtype))
        value, grad = value.double().cpu(), grad.double().cpu()
        x = x - (value / grad.square().sum(1).clamp_min(0.25))[:, None] * grad
    return x.cpu().numpy()


def _orient_outward(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Flip all faces if the mesh's signed volume is negative (a consistently wound closed mesh)."""
    from ..scan.io import signed_volume

    return faces if signed_volume(vertices, faces) >= 0 else faces[:, ::-1].copy()


def decimate(vertices: np.ndarray, faces: np.ndarray, target_faces: int, keep_radius: float,
             largest_piece: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Quadric decimation to about `target_faces`, closed where the surface is: one try, then the
    faces within keep_radius of the edges it folded kept as they are (every extraction's fingers
    came out with 12-35 edges of 1, 3 or 4 faces); an open surface in, one plain decimation. Every
    piece stays without `largest_piece`."""
    if len(faces) <= target_faces:
        return vertices, faces
    reduced = closed_decimation(vertices, faces, target_faces, keep_radius, AGGRESSIVENESS[:1], largest_piece)
    return reduced if reduced is not None else decimated(vertices, faces, target_faces, largest_piece=largest_piece)


def atlas(vertices: np.ndarray, faces: np.ndarray, texture_size: int, padding: int = 2):
    """xatlas charts packed into a texture_size^2 image: (vmapping (V',), faces (F, 3), uv (V', 2))."""
    import xatlas

    pack = xatlas.PackOptions()
    pack.resolution = texture_size
    pack.padding = padding
    pack.bilinear = True
    # Capping a chart's boundary at 1 m halves xatlas's time on extracted bodies (large charts are
    # slow to grow and parameterise) for ~11 % fewer texels per m^2 (ARCHITECTURE.md).
    chart = xatlas.ChartOptions()
    chart.max_boundary_length = 1.0
    charts = xatlas.Atlas()
    charts.add_mesh(vertices.astype(np.float32), faces.astype(np.uint32))
    charts.generate(chart, pack)
    vmapping, indices, uvs = charts[0]
    return vmapping.astype(np.int64), indices.astype(np.int64), uvs.astype(np.float32)


RASTER_BLOCK = 1 << 21  # candidate texels per block of faces (an 8192^2 atlas at once peaked at 11.9 GB, in blocks 0.87)


def rasterize_uv(uv: np.ndarray, faces: np.ndarray, size: int, block: int = RASTER_BLOCK
                 ) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """Texels (centres) covered by UV triangles, in blocks of faces whose bounding boxes hold
    about `block` texels: (texel rows, cols, face ids, barycentrics (N, 3)) per block. A texel on
    the edge of two triangles goes to the lower face id. UVs in [0, 1], v up; row 0 is the
    image's top."""
    x = (uv[:, 0].astype(np.float64) * size - 0.5)[faces]  # (F, 3) texel coordinates of the corners
    y = ((1.0 - uv[:, 1].astype(np.float64)) * size - 0.5)[faces]
    low_x, low_y = (np.clip(np.floor(c.min(1)), 0, size - 1).astype(np.int64) for c in (x, y))
    width = np.clip(np.ceil(x.max(1)), 0, size - 1).astype(np.int64) - low_x + 1
    height = np.clip(np.ceil(y.max(1)), 0, size - 1).astype(np.int64) - low_y + 1
    # Barycentrics 1 and 2 are affine in the texel's (x, y): w = a x + b y + c, per face.
    ex1, ey1, ex2, ey2 = x[:, 1] - x[:, 0], y[:, 1] - y[:, 0], x[:, 2] - x[:, 0], y[:, 2] - y[:, 0]
    den = ex1 * ey2 - ex2 * ey1
    den = np.where(np.abs(den) < 1e-12, 1e-12, den)
    a1, b1, a2, b2 = ey2 / den, -ex2 / den, -ey1 / den, ex1 / den
    affine = np.stack([a1, b1, -(a1 * x[:, 0] + b1 * y[:, 0]), a2, b2, -(a2 * x[:, 0] + b2 * y[:, 0])], axis=1)
    count = width * height
    ends = np.cumsum(count)
    taken = np.zeros(size * size, bool)  # by the blocks before
    start = 0
    while start < len(faces):
        before = ends[start - 1] if start else 0
        stop = max(start + 1, int(np.searchsorted(ends, before + block, side="right")))
        face = np.repeat(np.arange(start, stop), count[start:stop])
        offset = np.arange(ends[stop - 1] - before) - np.repeat(ends[start:stop] - count[start:stop] - before,
                                                                count[start:stop])
        cols = low_x[face] + offset % width[face]
        rows = low_y[face] + offset // width[face]
        coefficients = affine[face]
        w1 = coefficients[:, 0] * cols + coefficients[:, 1] * rows + coefficients[:, 2]
        w2 = coefficients[:, 3] * cols + coefficients[:, 4] * rows + coefficients[:, 5]
        inside = np.flatnonzero((w1 >= -1e-6) & (w2 >= -1e-6) & (w1 + w2 <= 1 + 1e-6))
        key, first = np.unique(rows[inside] * size + cols[inside], return_index=True)
        fresh = ~taken[key]
        taken[key] = True
        pick = inside[first[fresh]]
        bary = np.clip(np.stack([1 - w1[pick] - w2[pick], w1[pick], w2[pick]], axis=1), 0, 1)
        yield rows[pick], cols[pick], face[pick], bary / bary.sum(1, keepdims=True)
        start = stop


def dilate_texture(image: np.ndarray, filled: np.ndarray, rings: int) -> np.ndarray:
    """Seam padding: grow the filled texels outward by `rings` texels (mean of filled
    neighbours), so bilinear/mip-mapped lookups at chart borders do not see the background.
    Works on a one-texel frame that is never filled, so neighbours need no bounds checks."""
    height, width = filled.shape
    # The padded image is the one copy (a float32 image needs no other): 0.8 GB at 8192 px.
    image = np.pad(image.astype(np.float32, copy=False), ((1, 1), (1, 1), (0, 0)))
    filled = np.pad(filled, 1)
    flat_image, flat_filled = image.reshape(-1, image.shape[2]), filled.reshape(-1)
    shifts = [(dy, dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1) if dy or dx]
    offsets = np.array([dy * (width + 2) + dx for dy, dx in shifts])
    for _ in range(rings):
        near = np.zeros_like(filled)
        for dy, dx in shifts:
            near[1:-1, 1:-1] |= filled[1 + dy:height + 1 + dy, 1 + dx:width + 1 + dx]
        grow = np.flatnonzero(near & ~filled)
        if not len(grow):
            break
        neighbours = grow[:, None] + offsets
        weight = flat_filled[neighbours]
        total = (flat_image[neighbours] * weight[..., None]).sum(1)
        flat_image[grow] = total / weight.sum(1, keepdims=True)
        flat_filled[grow] = True
    return image[1:-1, 1:-1]


@dataclass(frozen=True)
class ExtractOptions:
    resolution: int | tuple[int, int, int] | None = None  # points per axis ...
    voxel_size: float | None = None  # ... or metres per voxel; neither: 300^3-equivalent
    padding: float = EXTRACT_PADDING
    levels: int = 4  # coarse-to-fine levels (coarsest spacing 2^levels voxels)
    band: float = 1.0  # finest level: evaluate where |prediction| < band * 2 voxels
    dense: bool = False  # evaluate every grid point (reference/benchmark)
    subdivide: bool = False  # one midpoint subdivision, vertices projected back onto the surface
    largest_component: bool = True
    atlas: bool = True  # UV atlas + baked texture
    texture_size: int = 1024
    atlas_faces: int = 20_000  # decimate to about this many before atlasing: xatlas took 77 s on 60k here
    seam_padding: int = 4  # texels grown around each chart

    def __post_init__(self):
        refuse_wrong_types(self)
        # texture_size: the bake holds float RGB arrays of texture_size^2 texels, 0.8 GB each at 8192
        refuse_out_of_range(self, {"levels": 0 <= self.levels <= MAX_LEVELS, "padding": self.padding >= 0,
                                   "band": self.band > 0,
                                   "texture_size": 16 <= self.texture_size <= MAX_TEXTURE_SIZE,
                                   "atlas_faces": self.atlas_faces >= MIN_ATLAS_FACES, "seam_padding": self.seam_padding >= 0},
                            f"levels 0 to {MAX_LEVELS}, padding >= 0 m, band > 0, texture_size 16 to "
                            f"{MAX_TEXTURE_SIZE} px, "
                            f"atlas_faces >= {MIN_ATLAS_FACES}, seam_padding >= 0 texels")
        if self.subdivide and self.atlas:
            raise ValueError("subdivide=True has no effect with atlas=True (the mesh is decimated to atlas_faces "
                             "before the UV atlas; the baked texture holds the detail): use atlas=False for a "
                             "subdivided vertex-coloured mesh")


def extract_steps(avatar, options: ExtractOptions = ExtractOptions(), **overrides) -> Steps[TexturedMesh]:
    """The avatar's surface in its current pose as a TexturedMesh (module doc). Options as an
    ExtractOptions or keywords (resolution=..., voxel_size=..., ...). Yields Progress per stage;
    the avatar is only read."""
    options = replace(options, **overrides)
    timings: dict[str, float] = {}
    clock = time.perf_counter()

    def lap(name: str) -> None:
        nonlocal clock
        now = time.perf_counter()
        timings[name] = now - clock
        clock = now

    total = options.levels + 6
    # The same grid with or without the band, so that dense is its exact reference.
    grid = make_grid(avatar.body_vertices.detach().cpu().numpy(), options.resolution, options.voxel_size,
                     options.padding, options.levels)
    sdf = avatar_sdf(avatar)
    yield Progress(0, total, f"grid {grid.counts[0]}x{grid.counts[1]}x{grid.counts[2]}")
    if options.dense:
        volume, evaluated = dense_sdf(sdf, grid), grid.size
    else:
        # Its levels are this extraction's steps 1..levels, reported against the extraction's total.
        volume, evaluated = yield from relabelled(narrow_band_sdf(sdf, grid, options.levels, options.band),
                                                  lambda progress: replace(progress, total=total))
    lap("sdf")
    yield Progress(options.levels + 1, total, "marching cubes", {"evaluated_fraction": evaluated / grid.size})
    vertices, faces, capped = marching_cubes(volume, grid)
    del volume
    if options.largest_component:
        vertices, faces = largest_component(vertices, faces)
    faces = _orient_outward(vertices, faces)
    lap("marching_cubes")
    if options.subdivide:
        yield Progress(options.levels + 2, total, "subdividing")
        trimesh = load_trimesh()

        vertices, faces = trimesh.remesh.subdivide(vertices, faces)
        vertices = project_to_surface(avatar, vertices)
        lap("subdivide")
    uv = texture = None
    if options.atlas:
        yield Progress(options.levels + 3, total, "UV atlas")
        vertices, faces = decimate(vertices, faces, options.atlas_faces, 2 * float(grid.spacing.max()),
                                   options.largest_component)
        normals = vertex_normals(vertices, faces)  # before the atlas splits the seams: smooth across them
        vmapping, faces, uv = atlas(vertices, faces, options.texture_size)
        vertices, normals = vertices[vmapping], normals[vmapping]
        lap("atlas")
        yield Progress(options.levels + 4, total, "baking texture")
        texture = bake_texture(avatar, vertices, faces, uv, options.texture_size, options.seam_padding)
        lap("bake")
    yield Progress(options.levels + 5, total, "vertex colours")
    colors = avatar.rgb(torch.from_numpy(vertices).to(avatar.body_vertices.dtype)).float().cpu().numpy()
    if uv is None:
        normals = vertex_normals(vertices, faces)
    lap("vertex_colors")
    yield Progress(total, total, "done", {"evaluated_fraction": evaluated / grid.size, "capped_at_border": capped,
                                          **timings})
    return TexturedMesh(vertices.astype(np.float32), faces.astype(np.int32), normals.astype(np.float32),
                        colors.astype(np.float32), uv, texture, capped)


def bake_texture(avatar, vertices: np.ndarray, faces: np.ndarray, uv: np.ndarray, size: int, seam_padding: int) -> np.ndarray:
    """(size, size, 3) uint8: the RGB field at each covered texel's 3D point, seams padded."""
    image = np.zeros((size, size, 3), np.float32)
    filled = np.zeros((size, size), bool)
    covered = np.zeros(len(faces), bool)

    def rgb(points: np.ndarray) -> np.ndarray:
        return avatar.rgb(torch.from_numpy(points).to(avatar.body_vertices.dtype)).float().cpu().numpy()

    for rows, cols, face, bary in rasterize_uv(uv, faces, size):
        image[rows, cols] = rgb(np.einsum("nk,nkc->nc", bary, vertices[faces[face]]))
        filled[rows, cols] = True
        covered[face] = True
    # A chart thinner than a texel covers no texel centre, and padding may not reach it: the
    # texel under each such face's UV centroid, where free, takes the colour at its 3D centroid
    # (it read the black background).
    thin = np.flatnonzero(~covered)
    centre = uv[faces[thin]].astype(np.float64).mean(axis=1)
    rows = np.clip(np.floor((1.0 - centre[:, 1]) * size), 0, size - 1).astype(np.int64)
    cols = np.clip(np.floor(centre[:, 0] * size), 0, size - 1).astype(np.int64)
    free = ~filled[rows, cols]
    if free.any():
        image[rows[free], cols[free]] = rgb(vertices[faces[thin[free]]].mean(axis=1))
        filled[rows[free], cols[free]] = True
    return _to_uint8(dilate_texture(image, filled, seam_padding))


def _to_uint8(image: np.ndarray) -> np.ndarray:
    """Floats in [0, 1] (clipped) as rounded uint8, computed in `image` itself: each full-size
    float temporary would be 0.8 GB at 8192 px."""
    np.clip(image, 0, 1, out=image)
    image *= 255
    return np.round(image, out=image).astype(np.uint8)


def _textured_obj(path: Path, vertices, normals, uv, faces, texture) -> dict[str, bytes]:
    """<stem>.png, .mtl and the .obj (last: it names the others) with each position written once and
    the UVs indexed on their own, so importers (Blender's too) give one connected surface with UV
    seams; trimesh's writer repeats a position for each of its UVs, which cut it at every seam."""
    import io

    from PIL import Image

    from ..scan.io import weld_indices

    name = path.stem
    kept, merged = weld_indices(vertices)  # the seam copies share a position and a normal
    image = io.BytesIO()
    Image.fromarray(texture).save(image, format="PNG")
    material = f"newmtl {name}\nKa 1 1 1\nKd 1 1 1\nKs 0 0 0\nmap_Kd {name}.png\n"
    corners = np.stack([merged[faces] + 1, faces + 1], axis=2)  # (F, 3, 2): position/normal and UV ids
    lines = [f"mtllib {name}.mtl", f"usemtl {name}"]
    lines += [f"v {x:.7f} {y:.7f} {z:.7f}" for x, y, z in vertices[kept]]
    lines += [f"vt {u:.7f} {v:.7f}" for u, v in uv]
    lines += [f"vn {x:.6f} {y:.6f} {z:.6f}" for x, y, z in normals[kept]]
    lines += ["f " + " ".join(f"{p}/{t}/{p}" for p, t in face) for face in corners.tolist()]
    return {f"{name}.png": image.getvalue(), f"{name}.mtl": material.encode(),
            path.name: ("\n".join(lines) + "\n").encode()}


def _trimesh_files(path: Path, mesh: TexturedMesh, vertices, normals) -> dict[str, bytes]:
    """The file (named as `path`) trimesh writes for a PLY, a GLB/glTF or an OBJ with vertex
    colours, of the mesh's vertices and normals in the file's frame."""
    trimesh = load_trimesh()
    from PIL import Image

    from ..scan.io import srgb_to_linear, weld_indices

    suffix, faces = path.suffix.lower(), mesh.faces
    # glTF's vertex colours are linear by its spec (viewers showed sRGB ones washed out); PLY's are sRGB.
    linear = suffix in (".glb", ".gltf")
    colors = np.round((srgb_to_linear(mesh.vertex_colors) if linear else np.clip(mesh.vertex_colors, 0, 1)) * 255)
    colors = colors.astype(np.uint8)
    if mesh.has_texture and suffix != ".ply":
        # A white base colour (trimesh's default 0.4 multiplied the texture) and no metal: a
        # SimpleMaterial reached glTF without metallicFactor, whose default 1.0 shows skin as metal.
        material = trimesh.visual.material.PBRMaterial(name=path.stem, baseColorTexture=Image.fromarray(mesh.texture),
                                                       baseColorFactor=[255, 255, 255, 255], metallicFactor=0.0,
                                                       roughnessFactor=1.0)
        visual = trimesh.visual.TextureVisuals(uv=mesh.uv, material=material)
    else:
        visual = trimesh.visual.ColorVisuals(vertex_colors=colors)
    if suffix == ".ply" and mesh.uv is not None:
        # No UVs in the file: the copies of a seam vertex (same position, normal and colour
        # but for the bake) are one vertex again, so the surface is not cut at every seam.
        kept, merged = weld_indices(vertices)
        vertices, normals, faces = vertices[kept], normals[kept], merged[faces]
        visual = trimesh.visual.ColorVisuals(vertex_colors=colors[kept])
    out = trimesh.Trimesh(vertices, faces, vertex_normals=normals, visual=visual, process=False)
    if suffix == ".obj":  # vertex colours: one per position, no seams
        return {path.name: trimesh.exchange.obj.export_obj(out).encode()}
    if suffix == ".gltf":  # buffers inside the file: trimesh's gltf_buffer_0.bin was shared by every export
        return {path.name: out.export(file_type="gltf", embed_buffers=True)["model.gltf"]}
    return {path.name: out.export(file_type=suffix[1:])}


def export_mesh(mesh: TexturedMesh, path: str | Path, up: str = "y", frame_up: str = "z") -> Path:
    """Write OBJ (+MTL+PNG), PLY (vertex colours) or GLB/glTF. Textured formats get the baked
    image when there is one, else vertex colours. up: the file's up axis, "y" (as glTF requires
    and scans, Blender's importers and `evaluate --pred` expect) or "z"; frame_up: the mesh's
    own, the body model's `up_axis` ("z" for Anny, "y" for SMPL-X)."""
    from ..scan.io import y_up_to_z_up, z_up_to_y_up

    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".obj", ".ply", ".glb", ".gltf"):
        raise ValueError(f"Cannot export '{suffix}': use .obj, .ply, .glb or .gltf")
    if up not in ("y", "z") or frame_up not in ("y", "z"):
        raise ValueError(f"export_mesh: up and frame_up must be 'y' or 'z', not {up!r}, {frame_up!r}")
    turn = (lambda v: v) if up == frame_up else z_up_to_y_up if up == "y" else y_up_to_z_up
    vertices, normals = turn(mesh.vertices), turn(mesh.normals)
    if suffix == ".obj" and mesh.has_texture:
        files = _textured_obj(path, vertices, normals, mesh.uv, mesh.faces, mesh.texture)
    else:
        files = _trimesh_files(path, mesh, vertices, normals)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_together({path.with_name(name): data for name, data in files.items()})  # a failed write leaves the old files
    return path
