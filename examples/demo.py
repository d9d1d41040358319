"""Headless demo through the bpy module: install and enable the built extension, add the default
Anny body, pose one arm, save a .blend and a Workbench render under --out, print their paths.

    .venv/bin/python scripts/build_extension.py --out dist
    .venv/bin/python examples/demo.py --extension-dir dist --out out
"""
from __future__ import annotations

import argparse
import math
import os
import sys
from pathlib import Path


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--extension-dir", type=Path, default=Path("dist"), help="folder with the built zip")
    parser.add_argument("--out", type=Path, default=Path("out"), help="output folder")
    return parser.parse_args()


def install_extension(extension_dir: Path) -> None:
    import bpy

    zips = sorted(extension_dir.glob("editable_humans-*.zip"))
    if not zips:
        sys.exit(f"No editable_humans-*.zip in {extension_dir}: run scripts/build_extension.py first")
    result = bpy.ops.extensions.package_install_files(filepath=str(zips[-1]), repo="user_default",
                                                      enable_on_install=True)
    if result != {"FINISHED"}:
        sys.exit(f"Installing {zips[-1]} failed: {result}")


def frame_camera(scene, target_height: float) -> None:
    """A camera in front of the body (-Y looks at +Y) and a sun, for the Workbench render."""
    import bpy

    camera = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
    scene.collection.objects.link(camera)
    camera.location = (0.0, -3.4, target_height * 0.52)
    camera.rotation_euler = (math.radians(90), 0.0, 0.0)
    camera.data.lens = 50
    scene.camera = camera
    scene.render.engine = "BLENDER_WORKBENCH"
    scene.display.shading.light = "STUDIO"
    scene.display.shading.color_type = "SINGLE"
    scene.render.resolution_x, scene.render.resolution_y = 768, 1024
    scene.render.film_transparent = False


def main() -> int:
    args = parse_args()
    out = args.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    # Keep Blender's user folders inside out/ so the demo never touches a real Blender set-up.
    os.environ.setdefault("BLENDER_USER_RESOURCES", str(out / "blender_user"))
    import bpy

    install_extension(args.extension_dir.resolve())
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    print("Adding the Anny body (the first run builds Anny's cache, about a minute)...", flush=True)
    bpy.ops.editable_humans.add_body(height=0.6, weight=0.55)
    armature = bpy.context.view_layer.objects.active
    body = armature.children[0]

    # Raise the left arm sideways and bend its elbow.
    bones = armature.pose.bones
    for name, euler in (("upperarm01.L", (0.0, 0.0, math.radians(70))), ("lowerarm01.L", (math.radians(45), 0.0, 0.0))):
        bones[name].rotation_mode = "XYZ"
        bones[name].rotation_euler = euler
    height = max((body.matrix_world @ v.co).z for v in body.data.vertices)
    frame_camera(scene, height)

    blend_path, png_path = out / "demo.blend", out / "demo.png"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend_path))
    scene.render.filepath = str(png_path)
    bpy.ops.render.render(write_still=True)
    print(f"blend: {blend_path}")
    print(f"render: {png_path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
