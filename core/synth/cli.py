"""`python -m core synth --out DIR --subjects N --poses P --seed S`: a synthetic dataset in the
CustomHumans layout (see core.synth.generate.write_dataset)."""
from __future__ import annotations

import logging
import time


def add_arguments(parser) -> None:
    parser.add_argument("--out", required=True, help="output folder (created)")
    parser.add_argument("--subjects", type=int, default=2, help="number of subjects (outfits)")
    parser.add_argument("--poses", type=int, default=3, help="poses per subject (the first is the A-pose)")
    parser.add_argument("--seed", type=int, default=0, help="same seed, same files")
    parser.add_argument("--faces", type=int, default=40_000, help="target triangle count per scan")
    parser.add_argument("--texture", type=int, default=2048,
                        help="texture size in pixels (grown, with a warning, for a scan whose decimation kept every face)")
    parser.add_argument("--spacing", type=float, default=0.006, help="marching-cubes grid spacing (m)")


def run(args) -> int:
    from . import write_dataset

    if args.subjects < 1 or args.poses < 1:
        raise ValueError("--subjects and --poses must be at least 1")
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    start = time.perf_counter()
    files = write_dataset(args.out, args.subjects, args.poses, args.seed, target_faces=args.faces,
                          texture_size=args.texture, spacing=args.spacing)
    print(f"wrote {args.subjects * args.poses} scans ({len(files)} files) to {args.out} "
          f"in {time.perf_counter() - start:.1f} s")
    return 0
