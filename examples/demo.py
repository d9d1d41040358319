"""The full artist's workflow, headless through the bpy module, on the embedded defaults:

1. generated scans (`python -m core synth`) and the shipped model (models/default.safetensors; when
   it is absent a tiny stand-in is trained on the generated scans, announced loudly);
2. import a scan with its registered body and fit an avatar to it;
3. copy the upper body of a second avatar (a dictionary entry) into it;
4. render paint views, paint a logo on the front view programmatically, refit the texture;
5. pose an arm and a leg; 6. extract the final textured surface (UV atlas + baked image).

Writes under --out: demo.blend, avatar.glb, and a Workbench render after each step (00_scan.png,
01_fitted.png, 02_swapped.png, 03_painted.png, 04_posed_final.png: each step's before/after is
a consecutive pair). Every avatar edit is one `bpy.ops.editable_humans.*` call, as in a script run
with `blender --background --python` (posing sets pose bones directly, as an artist does).

    .venv/bin/python scripts/build_extension.py --out dist
    .venv/bin/python examples/demo.py --extension-dir dist --out out
"""
from __future__ import annotations

import argparse
import math
import os
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # the engine's core, for the scans and the shared argument types
from core.cli_types import at_least  # noqa: E402
SYNTH_ARGS = ["--subjects", "2", "--poses", "1", "--seed", "3", "--faces", "20000", "--texture", "1024",
              "--spacing", "0.008"]
STANDIN = ["--steps", "40", "--batch-size", "2", "--points-per-scan", "2048", "--adversarial-from-epoch", "-1",
           "--budget-mb", "1"]
PREVIEW = dict(quality="PREVIEW", voxel_size=0.012)  # quick surfaces for the step renders


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--extension-dir", type=Path, default=Path("dist"), help="folder with the built zip")
    parser.add_argument("--out", type=Path, default=Path("out"), help="output folder")
    parser.add_argument("--fit-steps", type=at_least(1), default=60, help="fit optimisation steps (engine default 300)")
    # Under `blender --background --python demo.py -- ARGS` the script's own arguments follow "--".
    args = parser.parse_args(sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else None)
    try:
        args.out.resolve().mkdir(parents=True, exist_ok=True)
    except OSError as error:
        parser.error(f"--out {args.out}: {error.strerror or error}")
    return args


def say(message: str) -> None:
    print(f"[demo {time.perf_counter() - START:5.0f} s] {message}", flush=True)


def core_command(*args: str) -> None:
    subprocess.run([sys.executable, "-m", "core", *args], cwd=ROOT, check=True)


def use_engine_cache() -> None:
    """Anny's model data from the engine's user cache for the generator's subprocesses and the
    installed extension alike (else the extension builds it, ~20 s and ~800 MB, again in its
    user folder)."""
    from core.paths import cache_root

    os.environ.setdefault("ANNY_CACHE_DIR", str(cache_root() / "anny"))


def install_extension(extension_dir: Path):
    import bpy

    # This checkout's version (an older zip left in the folder would sort after it as text: 0.1.9 > 0.1.10).
    version = tomllib.loads((ROOT / "blender_manifest.toml").read_text())["version"]
    zips = [extension_dir / f"editable_humans-{version}.zip",
            *sorted(extension_dir.glob(f"editable_humans-{version}-*.zip"))]  # --with-wheels: per platform
    zips = [z for z in zips if z.is_file()]
    if not zips:
        sys.exit(f"No editable_humans-{version}*.zip in {extension_dir}: run scripts/build_extension.py first")
    result = bpy.ops.extensions.package_install_files(filepath=str(zips[0]), repo="user_default",
                                                      enable_on_install=True)
    if result != {"FINISHED"}:
        sys.exit(f"Installing {zips[0]} failed: {result}")
    import importlib

    return importlib.import_module("bl_ext.user_default.editable_humans")


def model_path(package, scans: Path, out: Path) -> Path:
    shipped = Path(package.__file__).parent / "models" / "default.safetensors"
    if shipped.is_file():
        say(f"model: the shipped {shipped}")
        return shipped
    standin = out / "standin" / "model.safetensors"
    if not standin.is_file():
        print("\n" + "!" * 88 + "\n!! models/default.safetensors is not in this build: training a TINY STAND-IN model\n"
              "!! (40 steps on the 2 generated scans). Results only show that the workflow runs.\n" + "!" * 88,
              flush=True)
        core_command("train", "--data", str(scans), "--out", str(standin.parent), *STANDIN)
    say(f"model: STAND-IN {standin} (not the shipped model)")
    return standin


def setup_render(scene, height: float) -> None:
    """Front camera (-Y looks at +Y), Workbench with textures or vertex colours."""
    import bpy

    camera = bpy.data.objects.new("Demo Camera", bpy.data.cameras.new("Demo Camera"))
    scene.collection.objects.link(camera)
    camera.location = (0.0, -4.2, height * 0.5)
    camera.rotation_euler = (math.radians(90), 0.0, 0.0)
    camera.data.lens = 50
    scene.camera = camera
    scene.render.engine = "BLENDER_WORKBENCH"
    scene.display.shading.light = "STUDIO"
    scene.render.resolution_x, scene.render.resolution_y = 600, 800
    scene.view_settings.view_transform = "Standard"  # the decoder's colours are sRGB values


def render(scene, out: Path, name: str, colour: str) -> None:
    import bpy

    scene.display.shading.color_type = colour
    scene.render.filepath = str(out / f"{name}.png")
    bpy.ops.render.render(write_still=True)
    say(f"render: {scene.render.filepath}")


def paint_logo(package, image) -> None:
    """A red ring with a yellow bar on the chest of the front view: pixels of the rendered image."""
    data = package.blender_data
    pixels = data.image_to_array(image)
    points = data.image_to_array(image["editable_humans_points"])
    mask = points[..., 3] > 0.5
    rows, cols = np.nonzero(mask)
    top, bottom = rows.min(), rows.max()
    centre_row = int(top + 0.27 * (bottom - top))  # chest height
    centre_col = int(np.median(cols[np.abs(rows - centre_row) < 3]))
    radius = 0.05 * (bottom - top)
    yy, xx = np.mgrid[:mask.shape[0], :mask.shape[1]]
    distance = np.hypot(yy - centre_row, xx - centre_col)
    ring = (np.abs(distance - radius) < radius * 0.25) & mask
    bar = (np.abs(yy - centre_row) < radius * 0.2) & (np.abs(xx - centre_col) < radius * 0.7) & mask
    pixels[ring, :3] = (0.85, 0.05, 0.05)
    pixels[bar, :3] = (1.0, 0.85, 0.0)
    image.pixels.foreach_set(np.ascontiguousarray(pixels[::-1]).ravel())


def main() -> int:
    args = parse_args()
    out = args.out.resolve()
    # Blender's user folders inside out/ (even when the variable is set), so the demo never
    # touches a real Blender set-up.
    os.environ["BLENDER_USER_RESOURCES"] = str(out / "blender_user")
    use_engine_cache()
    import bpy

    package = install_extension(args.extension_dir.resolve())
    ops = bpy.ops.editable_humans
    scans = out / "scans"
    if not (scans / "0001" / "mesh-f00000_smpl.obj").is_file():
        say("generating 2 clothed scans with registered bodies (python -m core synth)")
        core_command("synth", "--out", str(scans), *SYNTH_ARGS)
    checkpoint = model_path(package, scans, out)
    bpy.context.preferences.addons[package.__name__].preferences.checkpoint = str(checkpoint)

    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    scan_file = scans / "0000" / "mesh-f00000.obj"
    say(f"1. import {scan_file.name} with its registered body and fit ({args.fit_steps} steps)")
    ops.import_scan(filepath=str(scan_file), steps=args.fit_steps, samples_mb=8.0, points_per_step=8192)
    avatar = package.avatars.avatar_of(bpy.context.view_layer.objects.active)
    name = avatar.armature.name
    height = float(np.ptp(avatar.posed_body(bpy.context)[:, 2]))
    setup_render(scene, height)
    (reference,) = [o for o in avatar.armature.children if o.editable_humans.role == "SCAN"]
    avatar.body.hide_render, reference.hide_render = True, False
    render(scene, out, "00_scan", "TEXTURE")
    reference.hide_render = True

    def preview(step: str) -> None:
        bpy.context.view_layer.objects.active = bpy.data.objects[name]
        ops.extract(**PREVIEW)
        render(scene, out, step, "VERTEX")

    preview("01_fitted")

    say("2. second avatar (dictionary entry 1), its upper body copied into the fitted one")
    ops.new_avatar(source="DICTIONARY", subject=1)
    donor = bpy.context.view_layer.objects.active
    donor.location.x += 1.2
    donor.hide_set(True)
    for child in donor.children:
        child.hide_set(True)
        child.hide_render = True
    bpy.context.view_layer.objects.active = bpy.data.objects[name]
    ops.swap(source=donor.name, vertex_group="region_upper_body", feather=2)
    preview("02_swapped")

    say("3. paint views, a logo painted on the front view, texture refit")
    ops.render_views(resolution=256)
    front = bpy.data.images[f"{name} Front"]
    paint_logo(package, front)
    ops.refit_texture(steps=80)
    preview("03_painted")

    say("4. a new pose (left arm raised, right knee up), final textured extraction")
    armature = bpy.data.objects[name]
    for bone, euler in (("upperarm01.L", (0.0, 0.0, math.radians(60))), ("lowerarm01.L", (math.radians(40), 0, 0)),
                        ("upperleg01.R", (math.radians(50), 0.0, 0.0)), ("lowerleg01.R", (math.radians(-60), 0, 0))):
        armature.pose.bones[bone].rotation_mode = "XYZ"
        armature.pose.bones[bone].rotation_euler = euler
    bpy.context.view_layer.objects.active = armature
    ops.extract(quality="FINAL")
    render(scene, out, "04_posed_final", "TEXTURE")

    ops.export_surface(filepath=str(out / "avatar.glb"), file_format="GLB")  # the surface alone, as posed
    bpy.ops.wm.save_as_mainfile(filepath=str(out / "demo.blend"))
    say(f"glb: {out / 'avatar.glb'}")
    say(f"blend: {out / 'demo.blend'}")
    return 0


START = time.perf_counter()
if __name__ == "__main__":
    sys.exit(main())
