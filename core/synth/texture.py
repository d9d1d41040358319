"""UV atlas and procedural painting for generated scans.

The atlas gives every triangle its own square cell (a right triangle inside it, 1 px margin), so
building it is instant and deterministic; xatlas takes ~10 s on 40k faces here. Texels of the
whole cell are painted (outside the triangle by extrapolated barycentrics), so bilinear lookups
near an edge never read a neighbour's colour. Colours come from pattern functions of rest-pose
body coordinates: a printed stripe stays on the same piece of cloth in every pose.
"""
from __future__ import annotations

import functools

import numpy as np

from ..synth.outfit import Garment, Landmarks

MARGIN = 1.0  # pixels between a triangle and its cell border


MIN_CELL = 4  # pixels per face cell


def texture_size_for(face_count: int) -> int:
    """The smallest texture whose atlas has a MIN_CELL-pixel cell for every face."""
    return MIN_CELL * int(np.ceil(np.sqrt(face_count)))


def atlas(face_count: int, resolution: int) -> tuple[np.ndarray, int]:
    """Per-corner UVs (F, 3, 2) in OBJ convention (v up) and the cell size in pixels."""
    cols = int(np.ceil(np.sqrt(face_count)))
    cell = resolution // cols
    if cell < MIN_CELL:
        raise ValueError(f"A {resolution} px texture is too small for {face_count} faces; use >= "
                         f"{texture_size_for(face_count)} px")
    index = np.arange(face_count)
    origin = np.stack([index % cols, index // cols], axis=1) * cell  # (F, 2) pixel x, y
    corners = np.array([[MARGIN, MARGIN], [cell - MARGIN, MARGIN], [MARGIN, cell - MARGIN]])
    pixels = origin[:, None, :] + corners[None]
    uv = np.empty_like(pixels, dtype=np.float64)
    uv[..., 0] = pixels[..., 0] / resolution
    uv[..., 1] = 1.0 - pixels[..., 1] / resolution
    return uv, cell


@functools.lru_cache(maxsize=8)
def _cell_barycentrics(cell: int) -> np.ndarray:
    """(cell*cell, 3) barycentrics of each texel centre of a cell w.r.t. the cell's triangle."""
    j, i = np.meshgrid(np.arange(cell) + 0.5, np.arange(cell) + 0.5)
    size = cell - 2 * MARGIN
    b1 = (j.ravel() - MARGIN) / size
    b2 = (i.ravel() - MARGIN) / size
    return np.stack([1.0 - b1 - b2, b1, b2], axis=1)


@functools.lru_cache(maxsize=16)
def _text_bitmap(text: str) -> np.ndarray:
    from PIL import Image, ImageDraw, ImageFont

    font = ImageFont.load_default(size=48)
    left, top, right, bottom = font.getbbox(text)
    image = Image.new("L", (right - left + 8, bottom - top + 8), 0)
    ImageDraw.Draw(image).text((4 - left, 4 - top), text, fill=255, font=font)
    return np.asarray(image, dtype=np.float64) / 255.0


def garment_colour(garment: Garment, p: np.ndarray, marks: Landmarks, rng: np.random.Generator) -> np.ndarray:
    """(N, 3) colours of a garment at rest-frame points p (N, 3)."""
    base, accent = garment.colours
    x, y, z = p.T
    pattern = garment.pattern
    weight = np.zeros(len(p))
    if pattern == "stripes":
        weight = (np.sin(2 * np.pi * z / 0.05 + garment.params["phases"][0]) > 0.3).astype(float)
    elif pattern == "checks":
        around = np.arctan2(x, -y) * 0.12  # ~arc length round the body
        weight = ((np.floor(z / 0.04) + np.floor(around / 0.04)) % 2).astype(float)
    elif pattern == "print":
        bitmap = _text_bitmap(garment.params.get("text", "EDIT"))
        width = 0.16
        height = width * bitmap.shape[0] / bitmap.shape[1]
        centre_z = marks.neck_z - 0.17
        u = (x / width + 0.5) * (bitmap.shape[1] - 1)
        v = ((centre_z + height / 2 - z) / height) * (bitmap.shape[0] - 1)
        inside = (u >= 0) & (u <= bitmap.shape[1] - 1) & (v >= 0) & (v <= bitmap.shape[0] - 1) & (y < 0)
        weight[inside] = bitmap[v[inside].round().astype(int), u[inside].round().astype(int)]
    elif pattern == "hair":  # fine strands running down the head
        weight = 0.5 + 0.5 * np.sin(np.arctan2(x, y) * 180 + np.sin(z * 40) * 2)
    colour = base[None] * (1 - weight[:, None]) + accent[None] * weight[:, None]
    grain = 1.0 + 0.04 * rng.standard_normal(len(p))  # weave / skin grain as a scanner sees it
    shade = 1.0 + 0.05 * np.sin(x * 31 + y * 17) * np.sin(z * 23)
    return np.clip(colour * (grain * shade)[:, None], 0.0, 1.0)


def paint(garments: list[Garment], marks: Landmarks, corner_layer: np.ndarray, corner_coords: np.ndarray,
          cell: int, resolution: int, seed: int) -> np.ndarray:
    """The texture image (resolution, resolution, 3) uint8 for per-face cells.

    corner_layer (F, 3) garment index at each face corner, corner_coords (F, 3, 3) their
    rest-frame pattern coordinates."""
    rng = np.random.default_rng(seed)
    faces = len(corner_layer)
    bary = _cell_barycentrics(cell)  # (T, 3)
    nearest = bary.argmax(axis=1)  # each texel takes the garment of its nearest corner
    texels = np.empty((faces, cell * cell, 3), dtype=np.float32)
    for start in range(0, faces, 4096):
        stop = min(start + 4096, faces)
        coords = np.einsum("tk,fkc->ftc", bary, corner_coords[start:stop])
        layer = corner_layer[start:stop][:, nearest]
        block = np.empty(coords.shape, dtype=np.float32)
        for index, garment in enumerate(garments):
            hit = layer == index
            if hit.any():
                block[hit] = garment_colour(garment, coords[hit], marks, rng)
        texels[start:stop] = block
    cols = int(np.ceil(np.sqrt(faces)))
    rows = int(np.ceil(faces / cols))
    padded = np.zeros((rows * cols, cell * cell, 3), dtype=np.float32)
    padded[:faces] = texels
    image = padded.reshape(rows, cols, cell, cell, 3).transpose(0, 2, 1, 3, 4).reshape(rows * cell, cols * cell, 3)
    out = np.zeros((resolution, resolution, 3), dtype=np.uint8)
    out[: image.shape[0], : image.shape[1]] = np.round(image * 255).astype(np.uint8)
    return out
