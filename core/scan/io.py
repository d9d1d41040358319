"""Textured scans in and out: OBJ+MTL+image, PLY with vertex colours, GLB/glTF.

Inside the engine a scan is Z-up, in metres (Blender's and Anny's convention; with an SMPL-X
body, `core.scan.layouts` keeps SMPL-X's own Y-up frame instead). Research data
(CustomHumans, THuman2.0, glTF by its spec) is Y-up; `load_scan` converts at this boundary only,
and detects millimetres/centimetres from the scan's size. Every conversion, repair or fallback is
logged as a warning and kept in `Scan.notes`, so nothing changes silently.
"""
from __future__ import annotations

import hashlib
import io
import itertools
import logging
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..paths import write_together
from ..trimesh_loader import load_trimesh

log = logging.getLogger(__name__)

SCAN_SUFFIXES = (".obj", ".ply", ".glb", ".gltf")
GREY = 0.5
UNIT_SCALE = {"m": 1.0, "cm": 0.01, "mm": 0.001, "in": 0.0254}
# Inches are never detected: a person's size in inches is one in centimetres too (67 in, 67 cm).
UNIT_NAMES = ", ".join(repr(name) for name in list(UNIT_SCALE)[:-1]) + f" or {list(UNIT_SCALE)[-1]!r}"  # for messages
INCH_LIKE_CM = (47.0, 118.0)  # cm extents that are also a 1.2-3 m person in inches


@dataclass
class Scan:
    vertices: np.ndarray  # (V, 3) float64, engine frame (Z up; an SMPL-X body's Y up), metres
    faces: np.ndarray  # (F, 3) int64, counter-clockwise seen from outside
    face_uvs: np.ndarray | None = None  # (F, 3, 2) per-corner UVs, OBJ convention (v = 0 at the image bottom)
    texture: np.ndarray | None = None  # (H, W, 3) uint8, row 0 at the top
    vertex_colors: np.ndarray | None = None  # (V, 3) float32 in [0, 1]
    source: Path | None = None
    notes: list[str] = field(default_factory=list)
    file_units: str = "m"  # the units of the file it was loaded from (given or detected)

    @property
    def has_texture(self) -> bool:
        return self.texture is not None and self.face_uvs is not None

    def face_areas(self) -> np.ndarray:
        corners = self.vertices[self.faces]
        return 0.5 * np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]), axis=1)

    def vertex_normals(self) -> np.ndarray:
        """Area-weighted vertex normals."""
        corners = self.vertices[self.faces]
        weighted = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
        normals = np.zeros_like(self.vertices)
        for k in range(3):
            np.add.at(normals, self.faces[:, k], weighted)
        return normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-20)

    def colors_at(self, face: np.ndarray, bary: np.ndarray) -> np.ndarray:
        """(N, 3) colours in [0, 1] at surface points given by face and barycentrics: bilinear
        texture lookup, else interpolated vertex colours, else grey."""
        if self.has_texture:
            uv = np.einsum("nk,nkc->nc", bary, self.face_uvs[face])
            return bilinear(self.texture, uv)
        if self.vertex_colors is not None:
            return np.einsum("nk,nkc->nc", bary, self.vertex_colors[self.faces[face]]).astype(np.float32)
        return np.full((len(face), 3), GREY, dtype=np.float32)

    def content_hash(self) -> str:
        """Identifies geometry and colours, whatever file format they came from."""
        digest = hashlib.sha256()
        for array in (self.vertices, self.faces, self.face_uvs, self.texture, self.vertex_colors):
            if array is not None:
                digest.update(str(array.shape).encode())
                digest.update(np.ascontiguousarray(array).tobytes())
        return digest.hexdigest()[:20]


def bilinear(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear lookup (N, 3) float32 in [0, 1] at a Scan's atlas coordinates, which lie in
    [0, 1] (tiles were folded in at loading; u = 1 is the right edge, not the left one again).
    Only the texels read are converted, not the whole (possibly 8K) image."""
    height, width = image.shape[:2]
    uv = np.clip(uv, 0.0, 1.0)
    x = uv[:, 0] * width - 0.5
    y = (1.0 - uv[:, 1]) * height - 0.5
    x0, y0 = np.floor(x), np.floor(y)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    x0 = x0.astype(np.int64)
    y0 = y0.astype(np.int64)
    xs = np.clip([x0, x0 + 1], 0, width - 1)
    ys = np.clip([y0, y0 + 1], 0, height - 1)

    def texels(rows, cols):
        return image[rows, cols].astype(np.float32) / 255.0

    top = texels(ys[0], xs[0]) * (1 - fx) + texels(ys[0], xs[1]) * fx
    bottom = texels(ys[1], xs[0]) * (1 - fx) + texels(ys[1], xs[1]) * fx
    return (top * (1 - fy) + bottom * fy).astype(np.float32)


# ----------------------------------------------------------------------------- conventions

def y_up_to_z_up(points: np.ndarray) -> np.ndarray:
    """Blender's OBJ/glTF import: file (x, y, z) -> engine (x, -z, y)."""
    return np.stack([points[..., 0], -points[..., 2], points[..., 1]], axis=-1)


def z_up_to_y_up(points):
    """engine (x, y, z) -> file (x, z, -y), the inverse; numpy arrays or torch tensors."""
    turned = points[..., [0, 2, 1]]  # a copy in both
    turned[..., 2] = -turned[..., 2]
    return turned


def robust_box(vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(3,) lower and upper corners of the middle 98% of the vertices along each axis: a few
    stray vertices (floaters, scanner noise far away) do not count, a person's box barely changes."""
    low, high = np.percentile(vertices, [1.0, 99.0], axis=0)
    return low, high


def robust_extents(vertices: np.ndarray) -> np.ndarray:
    """(3,) extents of robust_box."""
    low, high = robust_box(vertices)
    return high - low


def _units_of_size(extent: float) -> str | None:
    """The units in which a person is this large (largest extent), if any."""
    for units, low, high in (("m", 0.2, 3.0), ("cm", 30.0, 300.0), ("mm", 300.0, 3000.0)):
        if low <= extent <= high:
            return units
    return None


def inches_hint(units: str, extent: float) -> str:
    """For a note on detected units: the size of a child in cm is an adult's in inches."""
    if units == "cm" and INCH_LIKE_CM[0] <= extent <= INCH_LIKE_CM[1]:
        return f" (a {extent / 100:.2f} m person; if the file is in inches, pass units='in')"
    return ""


def detect_units(vertices: np.ndarray, name: str, faces: np.ndarray | None = None) -> str:
    """Metres, centimetres or millimetres from the largest (robust) extent of a human-sized scan.
    With the faces, a scan of several person-sized pieces that is not one person's size in their
    units is refused as several people, not as unknown or other units (two people in cm, 3.5 m
    apart, are 400 across: a person's size in mm). Vertices no face uses do not count."""
    extent = float(robust_extents(vertices if faces is None else vertices[np.unique(faces)]).max())
    units = _units_of_size(extent)
    if faces is not None and units != "m":  # within a person's size in m, every piece is in m or none
        sizes = [float(np.ptp(piece, axis=0).max()) for piece in large_pieces(vertices, faces)]
        piece_units = {_units_of_size(size) for size in sizes}
        if len(sizes) >= 2 and len(piece_units) == 1 and None not in piece_units and piece_units != {units}:
            raise ValueError(f"{name}: {len(sizes)} separate pieces, each the size of a person "
                             f"({', '.join(f'{size:.3g}' for size in sizes)} {piece_units.pop()}), "
                             f"{extent:g} across together: it looks like several people; crop the scan to one "
                             f"person (or pass units={UNIT_NAMES} if it is one)")
    if units is not None:
        return units
    raise ValueError(
        f"{name}: cannot tell the units of a scan whose largest extent is {extent:g}; "
        f"a person is 0.2-3 m (or 30-300 cm, 300-3000 mm). Pass units={UNIT_NAMES}."
    )


def face_pieces(faces: np.ndarray, vertex_count: int) -> np.ndarray:
    """The connected piece of each face (F,), a label: faces that share a vertex share a piece."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    graph = coo_matrix((np.ones(faces.size), (faces.ravel(), np.roll(faces, 1, axis=1).ravel())),
                       shape=(vertex_count, vertex_count))
    return connected_components(graph, directed=False)[1][faces[:, 0]]


def largest_piece_faces(faces: np.ndarray, vertex_count: int) -> np.ndarray:
    """The faces of the connected piece with the most faces."""
    face_label = face_pieces(faces, vertex_count)
    return faces[face_label == np.bincount(face_label).argmax()]


def _pieces(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The connected piece of each face (F,) and each piece's area."""
    face_label = face_pieces(faces, len(vertices))
    corners = vertices[faces]
    area = 0.5 * np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]), axis=1)
    return face_label, np.bincount(face_label, weights=area)


def large_pieces(vertices: np.ndarray, faces: np.ndarray, share: float = 0.15) -> list[np.ndarray]:
    """The vertices of each connected piece of the mesh that holds more than `share` of its area."""
    face_label, piece_area = _pieces(vertices, faces)
    return [vertices[np.unique(faces[face_label == label])]
            for label in np.flatnonzero(piece_area > share * piece_area.sum())]


def check_up(up: str) -> None:
    if up not in ("y", "z"):
        raise ValueError(f"up must be 'y' (research data, glTF) or 'z' (Blender, Anny), not {up!r}")


def to_engine_frame(points: np.ndarray, up: str, scale: float) -> np.ndarray:
    check_up(up)
    points = np.asarray(points, dtype=np.float64) * scale
    return y_up_to_z_up(points) if up == "y" else points


def _warn(notes: list[str], message: str) -> None:
    log.warning(message)
    notes.append(message)


# ----------------------------------------------------------------------------- loading

def check_scan_file(path: Path) -> None:
    """Refuse a path that is not an existing file in one of the scan formats."""
    if path.is_dir():
        raise IsADirectoryError(f"{path} is a folder: give a scan file (one of {list(SCAN_SUFFIXES)})")
    if not path.is_file():
        raise FileNotFoundError(f"Scan file not found: {path}")
    if path.suffix.lower() not in SCAN_SUFFIXES:
        raise ValueError(f"{path}: unsupported scan format; use one of {list(SCAN_SUFFIXES)}")


_RELATIVE_INDEX = re.compile(rb"^f[ \t][^\n]*?(?<![^\s/])-\d", re.MULTILINE)
_FACE_WITH_MINUS = re.compile(rb"^f[ \t][^\n-]*-", re.MULTILINE)  # no backtracking: half the time on 200 MB


def _obj_with_absolute_indices(data: bytes) -> bytes:
    """The OBJ text with its relative face indices (negative: counted back from the latest
    v / vt / vn line, which OBJ allows) made absolute; the text itself if it has none. trimesh
    reads a negative index as one into the last vertices of the whole file, scrambling such faces."""
    if not any(_RELATIVE_INDEX.match(data, line.start()) for line in _FACE_WITH_MINUS.finditer(data)):
        return data
    counts = {b"v": 0, b"vt": 0, b"vn": 0}
    lines = data.split(b"\n")
    for number, line in enumerate(lines):
        words = line.split()
        if not words:
            continue
        if words[0] in counts:
            counts[words[0]] += 1
        elif words[0] == b"f":
            corners = []
            for corner in words[1:]:
                parts = corner.split(b"/")
                for k, (part, kind) in enumerate(zip(parts, (b"v", b"vt", b"vn"))):
                    if part.startswith(b"-"):
                        parts[k] = str(counts[kind] + 1 + int(part)).encode()
                corners.append(b"/".join(parts))
            lines[number] = b"f " + b" ".join(corners)
    return b"\n".join(lines)


# Float colours above this are on a 0-255 scale (a 0-1 file's rounding gives 1.0004 at most).
UNIT_COLOUR_MAX = 2.0
_OBJ_COLOUR = re.compile(rb"(?m)^v[ \t]+\S+[ \t]+\S+[ \t]+\S+[ \t]+(\S+)[ \t]+(\S+)[ \t]+(\S+)")


def _obj_colours_in_unit_range(data: bytes) -> tuple[bytes, bool]:
    """The OBJ text with `v x y z r g b` colours written 0-255 divided by 255 (trimesh clips them to
    1: white), judged on the first MiB (above 2 is 0-255: a 0-1 file's stray 1.0004 is not); and
    whether it did."""
    sample = _OBJ_COLOUR.findall(data[:1 << 20])
    try:
        if not sample or max(float(value) for row in sample for value in row) <= UNIT_COLOUR_MAX:
            return data, False
    except ValueError:  # not numbers: trimesh's error names the file
        return data, False
    lines = data.split(b"\n")
    for number, line in enumerate(lines):
        words = line.split()
        if len(words) >= 7 and words[0] == b"v":
            lines[number] = b" ".join(words[:4] + [f"{float(w) / 255:.6f}".encode() for w in words[4:7]])
    return b"\n".join(lines), True


def _ply_colours_in_unit_range(mesh) -> bool:
    """Float `red green blue` vertex properties written 0-255 (trimesh multiplies float colours by
    255 and clips them: white) divided by 255 into the mesh's colours, by the OBJ rule (above 2 is
    0-255); whether it did."""
    trimesh = load_trimesh()

    raw = getattr(mesh, "metadata", {}).get("_ply_raw", {}).get("vertex", {}).get("data", {})
    names = raw.dtype.names or () if isinstance(raw, np.ndarray) else raw  # binary: a structured array
    channels = [raw[name] if name in names else None for name in ("red", "green", "blue")]
    if any(c is None or c.dtype.kind != "f" for c in channels) or \
            max(float(c.max()) for c in channels) <= UNIT_COLOUR_MAX:
        return False
    colours = np.concatenate([np.asarray(c, np.float64).reshape(-1, 1) for c in channels], axis=1) / 255
    mesh.visual = trimesh.visual.ColorVisuals(mesh, vertex_colors=np.round(colours.clip(0, 1) * 255).astype(np.uint8))
    return True


def load_scan(path: str | Path, units: str = "auto", up: str = "y", keep_axes: bool = False) -> Scan:
    """A textured scan from OBJ(+MTL+image), PLY (vertex colours) or GLB/glTF.

    units: "auto" (detected from size, converted with a warning: m, cm or mm), "m", "cm", "mm" or "in".
    up: the file's up axis, "y" (CustomHumans, THuman2.0, glTF) or "z" (Blender-native data).
    keep_axes: leave the file's axes as they are (an SMPL-X engine frame is Y up like its files)."""
    trimesh = load_trimesh()

    path = Path(path)
    check_scan_file(path)
    notes: list[str] = []
    try:
        # maintain_order would keep one UV per position and break UV seams; _weld restores sharing.
        if path.suffix.lower() == ".obj":  # read once: its text is checked for relative indices first
            text, scaled = _obj_colours_in_unit_range(_obj_with_absolute_indices(path.read_bytes()))
            loaded = trimesh.load(io.BytesIO(text), file_type="obj", process=False, resolver=_mtl_resolver(str(path)))
        else:
            loaded = trimesh.load(str(path), process=False)
            scaled = path.suffix.lower() == ".ply" and _ply_colours_in_unit_range(loaded)
    except Exception as error:  # trimesh raises many types on broken files
        raise ValueError(f"{path}: could not be read as a mesh ({error})") from error
    if scaled:
        _warn(notes, f"{path}: its vertex colours are on a 0-255 scale; divided by 255")
    for geometry in loaded.geometry.values() if isinstance(loaded, trimesh.Scene) else [loaded]:
        _colours_as_visual(geometry, linear=path.suffix.lower() in (".glb", ".gltf"))
    meshes = _placed_meshes(loaded, path)
    if not meshes:
        raise ValueError(f"{path}: the file holds no triangles (empty or point-cloud only): export a "
                         f"triangle mesh, or reconstruct a surface first")
    vertices, faces, uvs, texture, colors = _merge(meshes, path, notes)
    # Only those a triangle uses: depth cameras' organised point grids hold NaN for pixels without
    # depth, which no triangle uses and which clean_scan drops.
    bad = int((~np.isfinite(vertices[np.unique(faces)]).all(axis=1)).sum())
    if bad:
        raise ValueError(f"{path}: {bad} vertices of its triangles are NaN or infinite; repair the file before use")
    # Repairs first, in the file's units: vertices no triangle uses must not count for the units.
    scan = clean_scan(Scan(vertices, faces, uvs, texture, colors, path, notes))
    if units == "auto":
        units = detect_units(scan.vertices, str(path), scan.faces)
        if units != "m":
            across = float(robust_extents(scan.vertices).max())
            _warn(notes, f"{path}: scan looks like it is in {units} (largest extent {across:g}); converted to metres"
                  + inches_hint(units, across))
    if units not in UNIT_SCALE:
        raise ValueError(f"units must be 'auto', {UNIT_NAMES}, not {units!r}")
    scan.vertices = to_engine_frame(scan.vertices, "z" if keep_axes else up, UNIT_SCALE[units])
    scan.file_units = units
    extent = robust_extents(scan.vertices)
    height = extent[1] if keep_axes and up == "y" else extent[2]
    if height < 0.5 * extent.max():  # a standing person read with the wrong up axis lies down
        other = "z" if up == "y" else "y"
        _warn(notes, f"{path}: read {up.upper()} up, the scan lies on its side (height {height:.2f} m of a "
                     f"{extent.max():.2f} m extent): if the file is {other.upper()} up, read it with up='{other}' "
                     f"(--up {other}; for evaluate's --pred, --pred-up {other})")
    return scan


def _colours_as_visual(mesh, linear: bool) -> None:
    """glTF's vertex colours (COLOR_0) and base colours are linear, by its spec, where this
    project's colours, like PLY's and OBJ's, are sRGB (Blender's glTF exports of vertex colours read
    too dark before): with `linear`, vertex colours become sRGB. Beside a material without texture
    coordinates (Blender's export of a vertex-coloured surface) they sit in the visual's attributes,
    which `_merge` does not read: they become the mesh's colour visual, multiplied by the
    material's base colour (glTF's rule, in linear values)."""
    trimesh = load_trimesh()

    visual = getattr(mesh, "visual", None)
    if visual is not None and visual.kind == "vertex" and linear:
        mesh.visual = trimesh.visual.ColorVisuals(mesh, vertex_colors=_srgb_bytes(_unit_colours(visual.vertex_colors)))
        return
    if visual is None or visual.kind != "texture" or getattr(visual, "uv", None) is not None:
        return
    colours = visual.vertex_attributes.get("color") if hasattr(visual, "vertex_attributes") else None
    if colours is None or len(colours) != len(mesh.vertices):
        return
    colours = _unit_colours(colours) * _base_colour(visual.material, 1.0, linear=True)
    mesh.visual = trimesh.visual.ColorVisuals(mesh, vertex_colors=_srgb_bytes(colours))


def _srgb_bytes(linear_colours: np.ndarray) -> np.ndarray:
    return np.round(linear_to_srgb(linear_colours) * 255).astype(np.uint8)


def srgb_to_linear(values) -> np.ndarray:
    """sRGB values in [0, 1] as linear ones (IEC 61966-2-1)."""
    v = np.clip(np.asarray(values, np.float64), 0.0, 1.0)
    return np.where(v <= 0.04045, v / 12.92, ((v + 0.055) / 1.055) ** 2.4)


def linear_to_srgb(values) -> np.ndarray:
    """Linear values in [0, 1] as sRGB ones."""
    v = np.clip(np.asarray(values, np.float64), 0.0, 1.0)
    return np.where(v <= 0.0031308, v * 12.92, 1.055 * v ** (1 / 2.4) - 0.055)


def _base_colour(material, default=None, linear: bool = False):
    """(3,) RGB in [0, 1] of a glTF material's baseColorFactor (linear in the file), in sRGB unless
    `linear`, default where it sets none (OBJ's materials have none here: their Kd is mostly a
    placeholder such as 0.8 beside the texture). A texture times the sRGB factor is glTF's linear
    product to within the sRGB curve's departure from a power law."""
    factor = getattr(material, "baseColorFactor", None)
    if factor is None:
        return default
    colour = _unit_colours(np.asarray(factor)[None])[0]
    return colour if linear else linear_to_srgb(colour).astype(np.float32)


def _unit_colours(values) -> np.ndarray:
    """(V, 3) float32 colours in [0, 1], by type the way trimesh reads them: unsigned integers are
    normalized by their type's maximum (glTF's uint8 and uint16 COLOR_0; a near-black uint8 colour
    is no 0-1 white), floats are 0-1 (glTF's float COLOR_0, OBJ's "v x y z r g b")."""
    values = np.asarray(values)[:, :3]
    if values.dtype.kind in "ui":
        top = np.iinfo(values.dtype).max if values.dtype.kind == "u" else 255  # signed: plain 0-255 numbers
        return (values.astype(np.float32) / top).clip(0.0, 1.0)
    return values.astype(np.float32).clip(0.0, 1.0)


def _placed_meshes(loaded, path: Path) -> list[tuple[np.ndarray, np.ndarray, object]]:
    """(vertices, faces, mesh) of every placed triangle mesh, in the file's frame. Scene.dump would
    copy each mesh with its material and image (20 parts of one 4K texture: 20 decoded copies);
    here the visuals stay the scene's own, so parts that share a texture share one image object."""
    trimesh = load_trimesh()

    if isinstance(loaded, trimesh.Scene):
        nodes = [loaded.graph[node] for node in loaded.graph.nodes_geometry]
        nodes = [(transform, loaded.geometry[name]) for transform, name in nodes]
    else:
        nodes = [(np.eye(4), loaded)]
    placed = []
    for transform, mesh in nodes:
        if isinstance(mesh, trimesh.Trimesh) and len(mesh.faces):  # not point clouds or lines
            faces = np.asarray(mesh.faces, np.int64)
            _check_indices(faces, len(mesh.vertices), str(path))  # before the pieces are welded by index
            if np.linalg.det(transform[:3, :3]) < 0:  # a mirroring placement turns the winding
                faces = faces[:, ::-1]
            placed.append((trimesh.transform_points(np.asarray(mesh.vertices, np.float64), transform), faces, mesh))
    return placed


def _merge(meshes, path: Path, notes: list[str]):
    """One welded mesh from the placed pieces; their textures are packed into one atlas."""
    parts = []
    for vertices, faces, mesh in meshes:
        visual = mesh.visual
        uv = getattr(visual, "uv", None) if visual.kind == "texture" else None
        image = None
        material = getattr(visual, "material", None) if visual.kind == "texture" else None
        if uv is not None:
            image = getattr(material, "image", None) or getattr(material, "baseColorTexture", None)
            if _is_trimesh_stand_in(image):  # UVs but no image in the file (or no material library)
                image = None
        colors = None
        if visual.kind in ("vertex", "face"):  # per-face colours (some PLYs) averaged onto the vertices by trimesh
            colors = _unit_colours(visual.vertex_colors)
            if visual.kind == "face":
                _warn(notes, f"{path}: its colours are per face; they are averaged onto the vertices, which "
                             f"blurs them along the face edges")
        elif "color" in mesh.vertex_attributes:  # OBJ "v x y z r g b" beside UVs (the texture may be missing)
            colors = _unit_colours(mesh.vertex_attributes["color"])
        parts.append((vertices, faces, None if uv is None else np.asarray(uv, dtype=np.float64), image, colors,
                      _base_colour(material)))
    textured = [p for p in parts if p[3] is not None]
    fallback = ("vertex colours" if any(p[4] is not None for p in parts) else
                "material colours" if any(p[5] is not None for p in parts) else "grey")
    named = _referenced_textures(path) if not textured else []  # reads the OBJ again: only to explain
    if not textured and any(p[2] is not None for p in parts):
        _warn(notes, f"{path}: texture {named or '(the file names none)'} not found or unreadable (put the image "
                     f"beside the file, with the name its material gives, forward slashes); colours fall back to "
                     f"{fallback}")
    elif not textured and named and any(Path(path.parent, n).is_file() for n in named):
        # trimesh keeps an OBJ's UVs only when every face has them
        _warn(notes, f"{path}: its texture {named} is not used, since not every face has UVs (each face needs "
                     f"'f v/vt ...' indices); colours fall back to {fallback}")
    tints = {tuple(p[5].astype(np.float64).round(3).tolist()) for p in textured if p[5] is not None}
    tints = sorted(tints - {(1.0, 1.0, 1.0)})
    if tints:  # as glTF asks; trimesh's default material writes 0.4 (this project's own exports did before)
        _warn(notes, f"{path}: the material's base colour {', '.join(map(str, tints))} multiplies its texture")
    grey = sum(p[3] is None and p[4] is None and p[5] is None for p in parts)
    if textured and grey:
        missing = [n for n in _referenced_textures(path) if not Path(path.parent, n).is_file()]
        _warn(notes, f"{path}: {grey} untextured part(s) are painted grey" + (
            f" (texture {missing} not found: put the image beside the file, with the name its material gives)"
            if missing else ""))
    # One atlas block per distinct image and material colour, baked in; beside textured parts, a
    # vertex-coloured part gets a block with one texel per face, and the other untextured parts
    # one flat block per colour.
    blocks, block_of, part_blocks = [], {}, []
    # Images by content: trimesh decodes a file once per material naming it (4 materials on one
    # image made 4 blocks; on a 4K texture, hundreds of MB).
    decoded = {id(p[3]): _decoded(p[3], path) for p in textured}
    digests = {key: (hashlib.sha1(pixels.tobytes()).hexdigest(), pixels.shape) for key, pixels in decoded.items()}
    for index, (_, faces, _, image, colors, factor) in enumerate(parts):
        colour = None if factor is None else tuple(factor.tolist())
        key = ((digests[id(image)], colour) if image is not None else None if not textured else
               ("faces", index) if colors is not None else ("flat", colour))
        if key is not None and key not in block_of:
            block_of[key] = len(blocks)
            if image is not None:
                block = decoded[id(image)]
                if colour is not None and colour != (1.0, 1.0, 1.0):
                    block = np.round(block * factor).astype(np.uint8)
            elif colors is not None:
                block = _face_colour_block(colors[faces].mean(axis=1) * (1.0 if factor is None else factor))
            else:
                block = np.full((4, 4, 3), np.round(np.asarray(colour or (GREY,) * 3) * 255), np.uint8)
            blocks.append(block)
        part_blocks.append(block_of.get(key))
    atlas, corners = _atlas(blocks) if blocks else (None, [])
    all_v, all_f, all_uv, all_c = [], [], [], []
    count = 0
    for (vertices, faces, uv, image, colors, factor), block in zip(parts, part_blocks):
        corner_uv = np.zeros((len(faces), 3, 2))
        if block is not None:
            if image is not None:
                corner = _into_unit_tile(uv[faces])
            elif colors is not None:
                corner = np.repeat(_face_texel_centres(len(faces), blocks[block].shape[1])[:, None], 3, axis=1)
            else:
                corner = np.full((len(faces), 3, 2), 0.5)  # the middle of its flat block
            (row, column), (h, w) = corners[block], blocks[block].shape[:2]
            u = (column + corner[..., 0] * w) / atlas.shape[1]
            v = 1.0 - (row + (1.0 - corner[..., 1]) * h) / atlas.shape[0]
            corner_uv = np.stack([u, v], axis=-1)
        all_v.append(vertices)
        all_f.append(faces + count)
        all_uv.append(corner_uv)
        if colors is None:  # untextured parts: the material's colour, else grey; COLOR_0 times it
            colors = np.full((len(vertices), 3), GREY if factor is None else factor, np.float32)
        elif factor is not None:
            colors = colors * factor
        all_c.append(colors.astype(np.float32))
        count += len(vertices)
    vertices = np.concatenate(all_v)
    faces = np.concatenate(all_f)
    has_colors = any(p[4] is not None or p[5] is not None for p in parts)
    welded, faces = _weld(vertices, faces)
    colors = None
    if atlas is None and has_colors:
        colors = np.zeros((len(welded), 3), np.float32)
        colors[faces.ravel()] = np.concatenate(all_c)[np.concatenate(all_f).ravel()]
    if atlas is None and not has_colors and not any("fall back" in n for n in notes):
        _warn(notes, f"{path}: no texture and no vertex colours; colours are grey")
    return welded, faces, (np.concatenate(all_uv).astype(np.float32) if atlas is not None else None), atlas, colors


UV_NOISE = 1e-4  # of the texture's side: exported atlases put corners that far outside [0, 1]


def _into_unit_tile(corner_uvs: np.ndarray) -> np.ndarray:
    """Tiled UVs (F, 3, 2) brought into [0, 1] a whole face at a time: a per-corner wrap would tear
    a face touching u or v = 1 across the texture. A face inside [0, 1] up to UV_NOISE stays (one
    lying on u = 1 is on the right edge, not the left; one at u = -1e-7 on the left edge, where a
    shift by its floor put it on the right one)."""
    low, high = corner_uvs.min(axis=1, keepdims=True), corner_uvs.max(axis=1, keepdims=True)
    inside = (low >= -UV_NOISE) & (high <= 1 + UV_NOISE)
    return np.clip(corner_uvs - np.where(inside, 0.0, np.floor(low + UV_NOISE)), 0.0, 1.0)


def _face_colour_block(face_colours: np.ndarray) -> np.ndarray:
    """A near-square uint8 image with one texel per face (row-major), colours in [0, 1]."""
    width = int(np.ceil(np.sqrt(len(face_colours))))
    block = np.zeros((int(np.ceil(len(face_colours) / width)) * width, 3), np.uint8)
    block[: len(face_colours)] = np.round(np.clip(face_colours, 0.0, 1.0) * 255)
    return block.reshape(-1, width, 3)


def _face_texel_centres(count: int, width: int) -> np.ndarray:
    """(count, 2) UVs in [0, 1] of the centres of _face_colour_block's texels (v up)."""
    height = int(np.ceil(count / width))
    row, column = np.divmod(np.arange(count), width)
    return np.stack([(column + 0.5) / width, 1.0 - (row + 0.5) / height], axis=1)


def _decoded(image, path: Path) -> np.ndarray:
    try:  # PIL decodes lazily: a truncated or corrupt image fails here, not at loading
        if image.mode.startswith("I"):  # 16-bit grey (I;16, or I holding it): PIL's convert clips it to white
            values = np.asarray(image, np.float64)
            scale = 257.0 if image.mode.startswith("I;16") or values.max() > 255 else 1.0  # an I image of 0-255 as is
            grey = np.round(np.clip(values / scale, 0, 255)).astype(np.uint8)
            return np.repeat(grey[..., None], 3, axis=2)
        return np.array(image.convert("RGB"))  # writable (numpy's view of a PIL image is not)
    except (OSError, ValueError) as error:
        raise ValueError(f"{path}: its texture {_referenced_textures(path) or '(embedded)'} cannot be decoded "
                         f"({error}): replace it with an intact copy, or re-export the scan") from error


def _atlas(blocks: list[np.ndarray]) -> tuple[np.ndarray, list[tuple[int, int]]]:
    """One image holding every block, and each block's top-left (row, column) in it. One block is
    the atlas itself; several are shelf-packed (tallest first) at the shelf width that keeps the
    longer side shortest, each with a one-texel border copied from its edge, so that bilinear
    lookups inside a block never blend in its neighbours (as a lone image's clamped edge)."""
    if len(blocks) == 1:
        return blocks[0], [(0, 0)]
    sizes = [(b.shape[0] + 2, b.shape[1] + 2) for b in blocks]
    order = sorted(range(len(sizes)), key=lambda i: -sizes[i][0])
    widest = max(w for _, w in sizes)
    best = None
    for limit in sorted({widest, *itertools.accumulate(sizes[i][1] for i in order)}):  # shelf widths
        x = y = shelf = width = 0
        corners = [(0, 0)] * len(sizes)
        for i in order:
            h, w = sizes[i]
            if x + w > limit:  # the next shelf
                x, y, shelf = 0, y + shelf, 0
            corners[i] = (y, x)
            x, shelf, width = x + w, max(shelf, h), max(width, x + w)
        height = y + shelf
        if best is None or (max(height, width), height * width) < best[0]:
            best = ((max(height, width), height * width), height, width, corners)
    _, height, width, corners = best
    atlas = np.zeros((height, width, 3), np.uint8)
    for block, (row, column) in zip(blocks, corners):
        atlas[row: row + block.shape[0] + 2, column: column + block.shape[1] + 2] = np.pad(
            block, ((1, 1), (1, 1), (0, 0)), mode="edge")
    return atlas, [(row + 1, column + 1) for row, column in corners]


def _mtl_resolver(path: str):
    """trimesh's file resolver, serving material libraries without texture options: it took
    `map_Kd -s 1 1 1 tex/skin.png` for an image named '-s 1 1 1 tex/skin.png'."""
    trimesh = load_trimesh()

    class Resolver(trimesh.resolvers.FilePathResolver):
        def get(self, name):
            data = super().get(name)
            if not str(name).lower().endswith(".mtl"):
                return data
            text = data.decode("utf-8", errors="replace")
            return re.sub(r"(?m)^(\s*map_\w+\s+)(.+)$", lambda m: m.group(1) + _map_file(m.group(2)), text).encode()

    return Resolver(path)


# MTL texture options and how many values each takes (-o, -s, -t: 1 to 3 numbers).
MAP_OPTIONS = {"-blendu": 1, "-blendv": 1, "-cc": 1, "-clamp": 1, "-bm": 1, "-boost": 1, "-texres": 1,
               "-imfchan": 1, "-type": 1, "-mm": 2, "-o": 3, "-s": 3, "-t": 3}


def _map_file(rest: str) -> str:
    """The image name of a map_ line after its options (spaces inside the name kept)."""
    rest = rest.strip()
    spans = [m.span() for m in re.finditer(r"\S+", rest)]
    tokens = [rest[a:b] for a, b in spans]
    i = 0
    while i < len(tokens) - 1 and tokens[i] in MAP_OPTIONS:
        taken, i = MAP_OPTIONS[tokens[i]], i + 1
        for _ in range(taken):
            if i < len(tokens) - 1 and (taken != 3 or _is_number(tokens[i])):
                i += 1
    return rest[spans[i][0]:] if spans else rest


def _is_number(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


def _referenced_textures(path: Path) -> list[str]:
    """Image names an OBJ's material library asks for, or the library's own name where it is
    missing (to name a missing texture)."""
    if path.suffix.lower() != ".obj":
        return []
    names = []
    try:
        for line in path.read_text(errors="replace").splitlines():
            if line.startswith("mtllib"):
                mtl = path.parent / line.split(maxsplit=1)[1].strip()
                if mtl.is_file():
                    names += [_map_file(n) for n in re.findall(r"map_Kd\s+(.+)", mtl.read_text(errors="replace"))]
                else:
                    names.append(f"{mtl.name} (the material library)")
    except OSError:
        return []
    return names


def _is_trimesh_stand_in(image) -> bool:
    """Whether `image` is the 2x2 grey (100, 100, 100) image trimesh gives UVs without a texture."""
    if image is None or getattr(image, "size", None) != (2, 2):
        return False
    return bool((np.asarray(image.convert("RGBA")) == (100, 100, 100, 255)).all())


def weld_indices(vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact duplicate positions merged (loaders and UV atlases split vertices at seams), in the
    order of first appearance: (the vertex kept for each merged one (K,), each vertex's merged
    id (V,))."""
    _, first, inverse = np.unique(vertices, axis=0, return_index=True, return_inverse=True)
    order = np.argsort(first)
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    return first[order], rank[inverse.ravel()]


def _weld(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    kept, merged = weld_indices(vertices)
    return vertices[kept], merged[faces]


def used_vertices(faces: np.ndarray, vertex_count: int) -> tuple[np.ndarray, np.ndarray]:
    """The ids of the vertices some face uses, in order, and the faces renumbered to index them."""
    used = np.unique(faces)
    remap = np.full(vertex_count, -1, np.int64)
    remap[used] = np.arange(len(used))
    return used, remap[faces]


def edge_face_counts(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The mesh's distinct edges (E, 2), each as (low, high) vertex ids, and how many faces share
    each: 2 everywhere on a closed manifold surface."""
    edges = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1).astype(np.int64)
    # One int64 key an edge: a 1-D unique is ~10x faster than unique(axis=0), in the same order.
    span = int(edges.max(initial=0)) + 1
    keys, counts = np.unique(edges[:, 0] * span + edges[:, 1], return_counts=True)
    return np.stack([keys // span, keys % span], axis=1), counts


def without_fins(faces: np.ndarray) -> np.ndarray:
    """The faces without those that occur twice (the same corners, either way round): decimation
    leaves such fins, which bound nothing and whose vertex normals cancel, so both copies go."""
    _, inverse, counts = np.unique(np.sort(faces, axis=1), axis=0, return_inverse=True, return_counts=True)
    return faces[counts[inverse.ravel()] == 1]


def without_unused_vertices(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The vertices some face uses, renumbered in order."""
    used, faces = used_vertices(faces, len(vertices))
    return vertices[used], faces


def _faces_against_their_neighbours(faces: np.ndarray, areas: np.ndarray) -> np.ndarray:
    """(F,) True for the triangles to turn so that every edge two triangles share runs opposite
    ways in them (consistent winding): in each connected patch, the side with less area turns.
    Edges of three or more triangles do not count; where the winding cannot be made consistent
    (a Moebius-like patch), some edges stay mismatched."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import breadth_first_order, connected_components

    corners = np.stack([faces, np.roll(faces, -1, axis=1)], axis=2).reshape(-1, 2)  # (3F, 2) directed edges
    low, high = corners.min(axis=1), corners.max(axis=1)
    forward = corners[:, 0] < corners[:, 1]
    order = np.lexsort((high, low))
    key = low[order] * (int(faces.max()) + 1) + high[order]
    start = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
    size = np.diff(np.r_[start, len(key)])
    pair = start[size == 2]  # manifold edges: the two directed copies at order[pair], order[pair + 1]
    first, second = order[pair], order[pair + 1]
    same_way = forward[first] == forward[second]  # consistent winding runs a shared edge both ways
    if not same_way.any():
        return np.zeros(len(faces), bool)
    f, g = first // 3, second // 3
    count = len(faces)
    once = np.unique(np.minimum(f, g) * count + np.maximum(f, g), return_index=True)[1]  # a duplicate triangle shares 3
    f, g, same_way = f[once], g[once], same_way[once]
    # Face graph with 1 + (whether the two must differ) on each shared edge, and a root node that
    # joins every patch, so that one breadth-first walk reaches all of them.
    patches = connected_components(coo_matrix((np.ones(len(f)), (f, g)), shape=(count, count)), directed=False)[1]
    first_of_patch = np.unique(patches, return_index=True)[1]
    rows = np.r_[f, g, np.full(len(first_of_patch), count)]
    cols = np.r_[g, f, first_of_patch]
    data = np.r_[same_way, same_way, np.zeros(len(first_of_patch), bool)] + 1.0
    graph = coo_matrix((data, (rows, cols)), shape=(count + 1, count + 1)).tocsr()
    _, parent = breadth_first_order(graph, count, directed=False, return_predecessors=True)
    parent = parent[:count]
    differs = (np.asarray(graph[np.arange(count), parent]).ravel() == 2)  # from its parent in the walk
    # Turned relative to the patch's first face: the parity of the path to the root, by pointer doubling.
    while (parent != count).any():
        up = parent != count
        differs[up] ^= differs[parent[up]]
        parent[up] = parent[parent[up]]
    side_area = np.bincount(patches * 2 + differs, weights=areas, minlength=2 * (patches.max() + 1)).reshape(-1, 2)
    minority = side_area[:, 1] > side_area[:, 0]  # per patch: True if the first face's side is the smaller
    return differs != minority[patches]


def signed_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    """The volume a closed triangle mesh encloses: > 0 when its triangles face outwards."""
    corners = vertices[faces]
    return float(np.einsum("ij,ij->i", corners[:, 0], np.cross(corners[:, 1], corners[:, 2])).sum() / 6.0)


def _inward_pieces(vertices: np.ndarray, faces: np.ndarray) -> tuple[bool, np.ndarray]:
    """Whether the mesh faces inwards as a whole, which would make every sign wrong (the winding
    number is -1 inside), and the faces (F,) of the other pieces that face against it.
    The whole is judged on the largest piece: closed, its volume's sign says it (a slim body in a
    T-pose fills under 5 % of its box); open or partial, the volume says less, so only a clearly
    negative one counts, about the piece's own centre (where the origin is does not matter), and
    floaters neither vote nor widen its box. Any other closed piece whose volume has the other sign
    (a shoe or hair mesh exported mirrored on its own) faces against it, unless it lies inside the
    rest (a cavity faces inwards by right)."""
    face_label, piece_area = _pieces(vertices, faces)
    pieces = len(piece_area)
    vertex_label = np.full(len(vertices), -1)
    vertex_label[faces] = face_label[:, None]  # a vertex's faces all lie in its piece
    used = vertex_label >= 0
    sums = [np.bincount(vertex_label[used], weights=vertices[used, k], minlength=pieces) for k in range(3)]
    centre = np.stack(sums, axis=1) / np.bincount(vertex_label[used], minlength=pieces)[:, None]  # of its vertices
    local = vertices[faces] - centre[face_label][:, None]
    volume = np.bincount(face_label, weights=np.einsum("ij,ij->i", local[:, 0], np.cross(local[:, 1], local[:, 2])))
    volume /= 6.0
    edges, face_counts = edge_face_counts(faces)
    closed = np.ones(pieces, bool)
    closed[vertex_label[edges[face_counts != 2, 0]]] = False  # a border or a fin opens its piece
    largest = int(np.argmax(piece_area))
    box = float(np.prod(np.ptp(vertices[vertex_label == largest], axis=0)))
    whole = bool(box > 0 and volume[largest] < (0.0 if closed[largest] else -0.02 * box))
    facing = -1.0 if whole else 1.0  # the sign of an outward volume once the whole is turned
    # flat closed pieces (two sheets back to back) enclose nothing whichever way they face
    against = closed & (volume * facing < -1e-6 * piece_area ** 1.5)
    against[largest] = False
    others = np.flatnonzero(against)
    if len(others):  # a cavity inside the rest (as the rest will face) stays as it is
        import igl

        rest = faces[~against[face_label]]
        by_piece = np.argsort(face_label, kind="stable")
        sample = faces[by_piece[np.searchsorted(face_label[by_piece], others)], 0]  # a vertex of each
        centre = vertices[sample].mean(axis=0)  # far from the origin the winding number loses its sign
        winding = igl.fast_winding_number(np.asarray(vertices - centre, np.float64),
                                          np.ascontiguousarray(rest[:, ::-1] if whole else rest, np.int64),
                                          np.asarray(vertices[sample] - centre, np.float64))
        against[others[winding > 0.5]] = False
    return whole, against[face_label]


def _check_indices(faces: np.ndarray, vertex_count: int, name: str) -> None:
    if faces.min() < 0 or faces.max() >= vertex_count:
        raise ValueError(f"{name}: face indices point outside the {vertex_count} vertices: "
                         f"re-export or repair the mesh")


def clean_scan(scan: Scan) -> Scan:
    """Refuse empty meshes and bad indices; drop degenerate triangles and the vertices no triangle
    uses, and turn an inside-out scan (inward triangles, as after a mirrored export) outwards, with
    a warning. Frame and units do not matter (the inside-out test is rotation- and scale-free)."""
    name = str(scan.source) if scan.source else "scan"
    if len(scan.faces) == 0 or len(scan.vertices) < 3:
        raise ValueError(f"{name}: the mesh is empty ({len(scan.vertices)} vertices, {len(scan.faces)} faces): "
                         f"re-export or repair the mesh")
    _check_indices(scan.faces, len(scan.vertices), name)
    # Degenerate: below a trillionth of the squared extent of the used vertices, whatever the units.
    extent = float(np.ptp(scan.vertices[np.unique(scan.faces)], axis=0).max())
    bad = (scan.face_areas() <= 1e-12 * extent ** 2) | (scan.faces[:, 0] == scan.faces[:, 1]) \
        | (scan.faces[:, 1] == scan.faces[:, 2]) | (scan.faces[:, 0] == scan.faces[:, 2])
    if bad.all():
        raise ValueError(f"{name}: all {len(bad)} triangles are degenerate (zero area): "
                         f"re-export or repair the mesh")
    if bad.any():
        _warn(scan.notes, f"{name}: dropped {int(bad.sum())} degenerate (zero-area) triangles")
        scan.faces = scan.faces[~bad]
        if scan.face_uvs is not None:
            scan.face_uvs = scan.face_uvs[~bad]
    used, faces = used_vertices(scan.faces, len(scan.vertices))
    if len(used) < len(scan.vertices):  # PLY and glTF keep them (OBJ loading drops them); colours go with them
        _warn(scan.notes, f"{name}: dropped {len(scan.vertices) - len(used)} vertices that no triangle uses")
        scan.faces, scan.vertices = faces, scan.vertices[used]
        if scan.vertex_colors is not None:
            scan.vertex_colors = scan.vertex_colors[used]
    flipped = _faces_against_their_neighbours(scan.faces, scan.face_areas())
    if flipped.any():
        _warn(scan.notes, f"{name}: {int(flipped.sum())} triangles faced the other way from their neighbours "
                          f"(mixed winding); turned to match them")
        _turn_faces(scan, flipped)
    whole, against = _inward_pieces(scan.vertices, scan.faces)
    if whole:
        _warn(scan.notes, f"{name}: the triangles face inwards (the mesh is inside out); turned to face outwards"
              + (f", but for {int(against.sum())} triangles of separate closed pieces that faced outwards already"
                 if against.any() else ""))
    elif against.any():
        _warn(scan.notes, f"{name}: {int(against.sum())} triangles of separate closed pieces faced inwards (those "
                          f"pieces inside out); turned to face outwards")
    if whole or against.any():
        _turn_faces(scan, against ^ whole)
    return scan


def _turn_faces(scan: Scan, turn: np.ndarray) -> None:
    """Reverse the corner order of the faces in `turn` (F,) bool, and of their UVs, in new arrays
    (the caller's stay as they were)."""
    scan.faces = scan.faces.copy()
    scan.faces[turn] = scan.faces[turn, ::-1]
    if scan.face_uvs is not None:
        scan.face_uvs = scan.face_uvs.copy()
        scan.face_uvs[turn] = scan.face_uvs[turn, ::-1]


# ----------------------------------------------------------------------------- writing

OBJ_DECIMALS = 6  # of the positions an OBJ holds: 1 um in metres

def body_obj_text(vertices: np.ndarray, faces: np.ndarray) -> str:
    """An untextured OBJ of a registered body, vertices as given (the file's frame and units)."""
    d = OBJ_DECIMALS
    lines = [f"v {x:.{d}f} {y:.{d}f} {z:.{d}f}" for x, y, z in vertices] + [f"f {a} {b} {c}" for a, b, c in faces + 1]
    return "\n".join(lines) + "\n"


def save_scan(scan: Scan, path: str | Path, up: str = "y") -> list[Path]:
    """Write .obj (+ .mtl + .png beside it), .ply (vertex colours) or .glb; returns the files.
    All of them are written together (paths.write_together): a failed write leaves the old ones."""
    check_up(up)
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".obj", ".ply", ".glb"):
        raise ValueError(f"Cannot write '{suffix}'; use .obj, .ply or .glb")
    if suffix == ".glb" and not scan.has_texture:
        raise ValueError("GLB export needs a textured scan: save this one as .ply (vertex colours) or .obj")
    vertices = z_up_to_y_up(scan.vertices) if up == "y" else scan.vertices
    files = _obj_files(scan, vertices, path) if suffix == ".obj" else {path: _trimesh_bytes(scan, vertices, suffix)}
    path.parent.mkdir(parents=True, exist_ok=True)
    write_together(files)
    return list(files)


def _trimesh_bytes(scan: Scan, vertices: np.ndarray, suffix: str) -> bytes:
    trimesh = load_trimesh()

    if suffix == ".ply":
        mesh = trimesh.Trimesh(vertices, scan.faces, process=False,
                               vertex_colors=np.round(vertex_colours(scan) * 255).astype(np.uint8))
        return mesh.export(file_type="ply")
    from PIL import Image

    # glTF has per-vertex UVs: one vertex per face corner.
    corner_vertices = vertices[scan.faces].reshape(-1, 3)
    # White base colour: trimesh's default material writes baseColorFactor 0.4, which glTF
    # readers (Blender, load_scan) multiply into the texture.
    material = trimesh.visual.material.PBRMaterial(baseColorTexture=Image.fromarray(scan.texture),
                                                   baseColorFactor=[255, 255, 255, 255])
    visual = trimesh.visual.TextureVisuals(uv=scan.face_uvs.reshape(-1, 2), material=material)
    mesh = trimesh.Trimesh(corner_vertices, np.arange(len(corner_vertices)).reshape(-1, 3),
                           visual=visual, process=False)
    return mesh.export(file_type="glb")


def vertex_colours(scan: Scan) -> np.ndarray:
    """(V, 3) colours per vertex (texture sampled at each vertex's first corner)."""
    if scan.vertex_colors is not None:
        return scan.vertex_colors
    if not scan.has_texture:
        return np.full((len(scan.vertices), 3), GREY, np.float32)
    uv = np.zeros((len(scan.vertices), 2))
    uv[scan.faces.ravel()] = scan.face_uvs.reshape(-1, 2)
    return bilinear(scan.texture, uv)


def _obj_files(scan: Scan, vertices: np.ndarray, path: Path) -> dict[Path, str | bytes]:
    """The .obj's text and, for a textured scan, its .mtl and .png."""
    from PIL import Image

    files: dict[Path, str | bytes] = {}
    lines = []
    stem = path.stem
    if scan.has_texture:
        lines += [f"mtllib {stem}.mtl", "usemtl material0"]
    d = OBJ_DECIMALS
    if scan.vertex_colors is not None and not scan.has_texture:  # "v x y z r g b", as loaders read it
        lines.append("\n".join(f"v {x:.{d}f} {y:.{d}f} {z:.{d}f} {r:.4f} {g:.4f} {b:.4f}"
                               for (x, y, z), (r, g, b) in zip(vertices, scan.vertex_colors[:, :3])))
    else:
        lines.append("\n".join(f"v {x:.{d}f} {y:.{d}f} {z:.{d}f}" for x, y, z in vertices))
    f = scan.faces + 1
    if scan.has_texture:
        lines.append("\n".join(f"vt {u:.6f} {v:.6f}" for u, v in scan.face_uvs.reshape(-1, 2)))
        t = np.arange(1, 3 * len(f) + 1).reshape(-1, 3)
        lines.append("\n".join(f"f {a}/{ta} {b}/{tb} {c}/{tc}" for (a, b, c), (ta, tb, tc) in zip(f, t)))
        files[path.with_suffix(".mtl")] = f"newmtl material0\nKa 1 1 1\nKd 1 1 1\nKs 0 0 0\nmap_Kd {stem}.png\n"
        png = io.BytesIO()
        Image.fromarray(scan.texture).save(png, format="PNG", compress_level=1)  # 6x faster than the default, ~1.4x bigger
        files[path.with_suffix(".png")] = png.getvalue()
    else:
        lines.append("\n".join(f"f {a} {b} {c}" for a, b, c in f))
    files[path] = "\n".join(lines) + "\n"
    return files
