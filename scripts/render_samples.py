"""Render random PCA samples of one or more checkpoints side by side (one row per checkpoint) as
a PNG: each sample's surface is extracted on the default Anny body and rendered with Blender's
Workbench engine in its vertex colours, front view.

    python scripts/render_samples.py --out docs/model_card/samples.png \
        --checkpoint "3D only=runs/no_adv/model.safetensors" --checkpoint "+ adversarial=runs/adv/model.safetensors"
"""
from __future__ import annotations

import argparse
import math
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def render_mesh(vertices: np.ndarray, faces: np.ndarray, colours: np.ndarray, path: Path, size: int,
                light: str = "STUDIO") -> None:
    """Workbench render of a mesh in its vertex colours (sRGB values in [0, 1]), from the front."""
    import bpy

    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    mesh = bpy.data.meshes.new("sample")
    mesh.from_pydata(vertices.tolist(), [], faces.tolist())
    attribute = mesh.color_attributes.new("colour", "FLOAT_COLOR", "POINT")
    rgba = np.concatenate([colours, np.ones((len(colours), 1))], axis=1).astype(np.float32)
    attribute.data.foreach_set("color_srgb", rgba.ravel())  # the decoder's colours are sRGB values
    mesh.shade_smooth()
    scene.collection.objects.link(bpy.data.objects.new("sample", mesh))
    camera = bpy.data.objects.new("camera", bpy.data.cameras.new("camera"))
    scene.collection.objects.link(camera)
    centre = (vertices.min(0) + vertices.max(0)) / 2
    camera.location = (centre[0], centre[1] - 3.2, centre[2])
    camera.rotation_euler = (math.radians(90), 0, 0)
    camera.data.lens = 55
    scene.camera = camera
    scene.render.engine = "BLENDER_WORKBENCH"
    scene.view_settings.view_transform = "Standard"  # the colours as they are, not AgX's tone curve
    scene.world = bpy.data.worlds.new("white")
    scene.world.color = (1.0, 1.0, 1.0)
    scene.display.shading.light = light
    scene.display.shading.color_type = "VERTEX"
    scene.render.resolution_x = size
    scene.render.resolution_y = int(size * 1.5)
    scene.render.filepath = str(path)
    bpy.ops.render.render(write_still=True)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", action="append", required=True, help="LABEL=PATH, one row each")
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3, 4])
    parser.add_argument("--voxel-size", type=float, default=0.008, help="extraction voxel (m)")
    parser.add_argument("--size", type=int, default=256, help="width of each render in pixels")
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args()
    if any("=" not in entry for entry in args.checkpoint):
        parser.error("--checkpoint takes LABEL=PATH, e.g. --checkpoint 'shipped=models/default.safetensors'")
    if args.size < 32 or args.voxel_size <= 0:
        parser.error(f"--size must be >= 32 and --voxel-size > 0, got {args.size} and {args.voxel_size}")
    import torch
    from PIL import Image, ImageDraw

    from core.body import load_body
    from core.checkpoint import load_checkpoint
    from core.progress import run_steps
    from core.workflow.edit import sample_codebooks
    from core.workflow.extract import extract_steps
    from core.model import NeuralAvatar

    body = load_body("anny")
    rest = torch.as_tensor(body.rest().vertices, dtype=torch.float32)
    rows = []
    with tempfile.TemporaryDirectory() as scratch:
        for entry in args.checkpoint:
            label, _, path = entry.partition("=")
            checkpoint = load_checkpoint(path, body)
            sdf, rgb = checkpoint.decoders()
            tiles = []
            for seed in args.seeds:
                geometry, texture = sample_codebooks(checkpoint, seed, seed + 1000)
                avatar = NeuralAvatar(rest, body.query_faces(), geometry, texture, sdf, rgb)
                mesh = run_steps(extract_steps(avatar, voxel_size=args.voxel_size, atlas=False))
                tile = Path(scratch) / f"{len(rows)}_{seed}.png"
                render_mesh(mesh.vertices, mesh.faces, mesh.vertex_colors, tile, args.size)
                tiles.append(Image.open(tile).convert("RGB"))
            rows.append((label, tiles))
    width, height = rows[0][1][0].size
    sheet = Image.new("RGB", (width * len(args.seeds), (height + 24) * len(rows)), "white")
    draw = ImageDraw.Draw(sheet)
    for r, (label, tiles) in enumerate(rows):
        draw.text((6, r * (height + 24) + 4), f"{label}: PCA samples, seeds {args.seeds}", fill="black")
        for c, tile in enumerate(tiles):
            sheet.paste(tile, (c * width, r * (height + 24) + 24))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    sheet.save(args.out)
    print(args.out)
    return 0


if __name__ == "__main__":
    try:
        raise SystemExit(main())
    except (ValueError, OSError) as error:  # a checkpoint that cannot be read or has no PCA statistics
        raise SystemExit(f"error: {error}")
