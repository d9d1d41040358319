"""One workflow step per command, headless, on a .blend (the steps examples/demo.py chains):

    python examples/steps.py fit     --scan SCAN.obj [--steps 300]        --save avatar.blend
    python examples/steps.py new     --entry 1 | --seeds G T               --blend B --save B
    python examples/steps.py swap    --target A --source S --group region_upper_body [--feather 2] --blend B --save B
    python examples/steps.py paint   --avatar A [--resolution 512]          --blend B --save B   # render views
    python examples/steps.py refit   --avatar A [--everywhere]              --blend B --save B   # after painting
    python examples/steps.py extract --avatar A [--final] [--glb out.glb]  --blend B --save B

Common: --extension-dir (the built zip, default dist), --checkpoint (default: the shipped model).
Painting itself happens in Blender's Image Editor on the images `paint` made, saved in the .blend.
"""
from __future__ import annotations

import argparse
import atexit
import os
import shutil
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from demo import install_extension, use_engine_cache  # noqa: E402 (the folder just added; it adds the root)
from core.cli_types import at_least  # noqa: E402


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("step", choices=["fit", "new", "swap", "paint", "refit", "extract"])
    parser.add_argument("--extension-dir", type=Path, default=Path("dist"))
    parser.add_argument("--checkpoint", type=Path, help="model checkpoint (default: the shipped one)")
    parser.add_argument("--blend", type=Path, help=".blend to open first")
    parser.add_argument("--save", type=Path, required=True, help=".blend to write")
    parser.add_argument("--scan", type=Path)
    parser.add_argument("--steps", type=at_least(1), default=300)
    parser.add_argument("--entry", type=at_least(0), default=0)
    parser.add_argument("--seeds", type=at_least(0), nargs=2, metavar=("GEOMETRY", "TEXTURE"))
    parser.add_argument("--avatar", "--target", dest="avatar", help="armature name of the avatar to work on")
    parser.add_argument("--source", help="swap: armature name of the avatar to copy from")
    parser.add_argument("--group", default="region_upper_body")
    parser.add_argument("--feather", type=at_least(0), default=0)
    parser.add_argument("--resolution", type=at_least(64), default=512)
    parser.add_argument("--final", action="store_true")
    parser.add_argument("--glb", type=Path)
    parser.add_argument("--everywhere", action="store_true", help="refit: to the whole views, not only painted areas")
    args = parser.parse_args(sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else None)
    if args.step == "fit" and args.scan is None:
        parser.error("fit needs --scan SCAN (a scan, registered first when it has no registered body beside it)")
    if args.step == "swap" and args.source is None:
        parser.error("swap needs --source S (the armature name of the avatar to copy from)")
    if not args.save.resolve().parent.is_dir():
        parser.error(f"--save {args.save}: the folder {args.save.resolve().parent} does not exist")
    return args


def main() -> int:
    args = parse_args()
    try:
        return run(args)
    except RuntimeError as error:
        if not str(error).startswith("Error:"):  # else an operator's report, which Blender has printed already
            print(f"error: {error}", file=sys.stderr)
        return 2
    except (ValueError, KeyError) as error:  # a bad name: one line
        print(f"error: {error}", file=sys.stderr)
        return 2


def run(args: argparse.Namespace) -> int:
    if "BLENDER_USER_RESOURCES" not in os.environ:  # a throw-away Blender set-up, removed at exit
        os.environ["BLENDER_USER_RESOURCES"] = tempfile.mkdtemp(prefix="editable_humans_blender_")
        atexit.register(shutil.rmtree, os.environ["BLENDER_USER_RESOURCES"], ignore_errors=True)
    use_engine_cache()
    import bpy

    package = install_extension(args.extension_dir.resolve())
    if args.checkpoint:
        bpy.context.preferences.addons[package.__name__].preferences.checkpoint = str(args.checkpoint.resolve())
    if args.blend:
        bpy.ops.wm.open_mainfile(filepath=str(args.blend.resolve()))
    else:
        bpy.ops.wm.read_homefile(use_empty=True)
    if args.avatar:
        if args.avatar not in bpy.data.objects:
            raise ValueError(f"no object '{args.avatar}' in the .blend: pass an avatar's armature name (--avatar)")
        bpy.context.view_layer.objects.active = bpy.data.objects[args.avatar]
    ops = bpy.ops.editable_humans
    if args.step == "fit":
        ops.import_scan(filepath=str(args.scan.resolve()), steps=args.steps)
    elif args.step == "new":
        ops.new_avatar(**(dict(source="SAMPLE", seed_geometry=args.seeds[0], seed_texture=args.seeds[1])
                          if args.seeds else dict(source="DICTIONARY", subject=args.entry)))
    elif args.step == "swap":
        ops.swap(source=args.source, vertex_group=args.group, feather=args.feather)
    elif args.step == "paint":
        ops.render_views(resolution=args.resolution)
    elif args.step == "refit":
        try:
            ops.refit_texture(only_changed=not args.everywhere)
        except RuntimeError as error:
            if "Only painted areas" in str(error):  # the report names the panel's option; here it is a flag
                print("error: here, refit to the views as they are with --everywhere", file=sys.stderr)
            raise
    else:
        ops.extract(quality="FINAL" if args.final else "PREVIEW")
        if args.glb:
            ops.export_surface(filepath=str(args.glb.resolve()), file_format="GLB")
    print(f"active avatar: {bpy.context.view_layer.objects.active.name}")
    bpy.ops.wm.save_as_mainfile(filepath=str(args.save.resolve()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
