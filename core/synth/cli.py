"""`python -m core synth --out DIR --subjects N --poses P --seed S`: a synthetic dataset in the
CustomHumans layout (see core.synth.generate.write_dataset)."""
from __future__ import annotations

import logging
import shutil
import time
from pathlib import Path

from .generate import SUBJECTS_PER_SEED

MIN_FACES = 1000  # fewer cannot hold a person's shape (decimating to a handful fails outright)
# Coarser grids lose the hands and leave the body outside the scan: of subject 3000's skin 1 % is
# outside at 0.01 m, 17 % (31 % of the hands) at 0.02 m; at 0.3 m the "person" is 24 faces.
MAX_SPACING = 0.01
# Memory grows as 1 / spacing^3: 0.003 m took 3.2 GB and 37 s a scan here (2026-12-25, /usr/bin/time);
# the scan is decimated to --faces afterwards, so a finer grid adds little.
MIN_SPACING = 0.003
MAX_TEXTURE = 8192  # a 3-byte texel image of 8192^2 is 200 MB; 4x that per doubling


def add_arguments(parser) -> None:
    parser.add_argument("--out", required=True, help="output folder (created; must be new or empty)")
    parser.add_argument("--subjects", type=int, default=2,
                        help=f"number of subjects (outfits), at most {SUBJECTS_PER_SEED}")
    parser.add_argument("--poses", type=int, default=3, help="poses per subject (the first is the A-pose)")
    parser.add_argument("--seed", type=int, default=0,
                        help="same seed, same files; 0 or more (datasets of different seeds share no subject)")
    parser.add_argument("--faces", type=int, default=40_000, help="target triangle count per scan (at least 1000)")
    parser.add_argument("--texture", type=int, default=2048,
                        help="texture size in pixels; grown, with a warning, to the 4 px a face the atlas needs "
                             "(4 * ceil(sqrt(faces)): 800 for 40,000 faces)")
    parser.add_argument("--spacing", type=float, default=0.006,
                        help=f"marching-cubes grid spacing (m), {MIN_SPACING} to {MAX_SPACING}: a coarser grid loses "
                             f"the hands and leaves parts of the body outside the scan, a finer one needs GBs")


def run(args) -> int:
    from ..paths import output_folder
    from . import write_dataset

    if args.subjects < 1 or args.poses < 1:
        raise ValueError("--subjects and --poses must be at least 1")
    if args.subjects > SUBJECTS_PER_SEED:  # subject 1000 of seed S would be subject 0 of seed S + 1
        raise ValueError(f"--subjects must be at most {SUBJECTS_PER_SEED}, not {args.subjects}: more would repeat "
                         f"the subjects of --seed {args.seed + 1} (a held-out set made with it would leak into "
                         f"this one); make several datasets with different seeds instead")
    if args.seed < 0:  # numpy's own refusal did not say which option
        raise ValueError(f"--seed must be 0 or more, not {args.seed}")
    if args.faces < MIN_FACES:
        raise ValueError(f"--faces must be at least {MIN_FACES} triangles per scan, not {args.faces} (default 40000)")
    if not 1 <= args.texture <= MAX_TEXTURE:  # 1,000,000 ran out of memory after the first scan's meshing
        raise ValueError(f"--texture must be a size of 1 to {MAX_TEXTURE} pixels, not {args.texture} (default 2048)")
    if not args.spacing > 0:  # also refuses nan
        raise ValueError(f"--spacing must be a positive grid spacing in metres, not {args.spacing:g} (default 0.006)")
    if args.spacing < MIN_SPACING:
        raise ValueError(f"--spacing must be at least {MIN_SPACING} m, not {args.spacing:g}: memory grows as "
                         f"1 / spacing^3 ({MIN_SPACING} takes about 3 GB) and the scan is decimated to --faces anyway "
                         f"(default 0.006)")
    if args.spacing > MAX_SPACING:
        raise ValueError(f"--spacing must be at most {MAX_SPACING} m, not {args.spacing:g}: a coarser grid loses the "
                         f"hands and leaves parts of the body outside the scan (default 0.006)")
    out = Path(args.out)
    if out.is_dir() and any(out.iterdir()):  # old subject folders would stay, unlisted in synth.json, and be trained on
        raise ValueError(f"--out {out} is not empty: synth writes a whole new dataset; give a new or empty "
                         f"folder, or delete this one first")
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    start = time.perf_counter()
    with output_folder(out, "--out"):  # a folder it made goes again if the run fails
        try:
            files = write_dataset(out, args.subjects, args.poses, args.seed, target_faces=args.faces,
                                  texture_size=args.texture, spacing=args.spacing)
        except BaseException:
            # The folder was empty: a failed or interrupted run leaves it so, and running again is not refused.
            for child in out.iterdir():
                shutil.rmtree(child) if child.is_dir() else child.unlink()
            raise
    print(f"wrote {args.subjects * args.poses} scans ({len(files)} files) to {args.out} "
          f"in {time.perf_counter() - start:.1f} s")
    return 0
