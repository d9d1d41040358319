"""`python -m core register --scan S --out BODY.obj`: register the body model to a raw scan and
write the posed body to --out, its parameters beside it (core/register_files.py)."""
from __future__ import annotations

import json
import sys
import warnings
from pathlib import Path


def add_arguments(parser) -> None:
    from .scan.io import UNIT_SCALE

    parser.add_argument("--scan", required=True, help="scan mesh (OBJ, PLY, GLB/glTF)")
    parser.add_argument("--out", required=True, help="registered body OBJ to write (its .json goes beside it)")
    parser.add_argument("--init-pose", default="auto", choices=("auto", "apose", "tpose", "params"),
                        help="start pose: try A and T (auto, the default), one of them, or the --params file")
    parser.add_argument("--params", help="Anny parameter json to start from (implies --init-pose params)")
    parser.add_argument("--landmarks", help='json {"body vertex id": [x, y, z]} in the scan file\'s frame and units')
    parser.add_argument("--units", default="auto", choices=("auto", *UNIT_SCALE),
                        help="the scan file's units (default: m, cm or mm detected by size; inches only when given)")
    parser.add_argument("--up", default="y", choices=("y", "z"), help="the scan file's up axis (y: research data, glTF)")
    parser.add_argument("--no-shape", action="store_true", help="fit pose only, keep the mean shape")


def run(args) -> int:
    from .scan.io import check_scan_file, load_scan

    # Bad input raises ValueError / OSError: `python -m core` prints it as `error: ...` (exit 2).
    init_pose = "params" if args.params and args.init_pose == "auto" else args.init_pose
    if init_pose == "params" and not args.params:
        raise ValueError("--init-pose params needs --params FILE")
    if args.params and init_pose != "params":
        raise ValueError(f"--params starts from that file's pose, but --init-pose {init_pose} asks for another "
                         f"start: drop one of the two")
    scan_path, out = Path(args.scan), Path(args.out)
    if out.suffix.lower() != ".obj":  # renaming it would write over whatever has that name
        raise ValueError(f"--out {out} must be an .obj path (the body mesh; its .json goes beside it), e.g. "
                         f"--out {out.with_suffix('.obj')}")
    check_scan_file(scan_path)
    # After the checks above, which need no torch (~2 s to import): a mistyped path is refused at once.
    from .body import load_body
    from .paths import output_folder
    from .progress import run_steps
    from .register import RegisterOptions, Registration, finite_point
    from .register_files import check_outputs, register_scan_steps, write_registration

    body = load_body("anny")  # registration knows Anny's major bones and shape only
    init = None
    if args.params:
        try:
            init = Registration.from_json(json.loads(Path(args.params).read_text()), body)
        except (OSError, ValueError) as error:  # missing, a folder, not json (a ValueError), not a parameter file
            raise ValueError(f"--params {args.params}: {getattr(error, 'strerror', None) or error}") from error
    landmarks = None
    if args.landmarks:
        try:
            raw = json.loads(Path(args.landmarks).read_text())
            if not isinstance(raw, dict):
                raise ValueError(f"the file holds a json {type(raw).__name__}, not an object")
            landmarks = {int(k): tuple(finite_point(v, f"the point of vertex {k}")) for k, v in raw.items()}
        except (OSError, TypeError, ValueError) as error:  # missing, not json, not vertex id -> 3 numbers
            raise ValueError(f'--landmarks {args.landmarks}: {getattr(error, "strerror", None) or error}; expected json '
                             f'{{"body vertex id": [x, y, z]}}') from error
    scan = load_scan(scan_path, units=args.units, up=args.up)
    options = RegisterOptions(init_pose=init_pose, init_params=init, fit_shape=not args.no_shape)
    # folders made for --out go again if the registration fails or is interrupted
    with output_folder(out, "--out", folder=False), warnings.catch_warnings():  # printed once below, from the notes
        check_outputs(scan_path, out, "--out")  # before the registration's minute, after a scan that loads
        warnings.simplefilter("ignore", UserWarning)
        result, notes = run_steps(register_scan_steps(scan, body, options, args.up, landmarks),
                                  lambda p: print(p, file=sys.stderr, flush=True))
        write_registration(out, result, body, args.up)
    for note in notes:
        if note not in scan.notes:  # the scan loader's notes were logged as it read the file
            print(f"warning: {note}", file=sys.stderr)
    d = result.diagnostics
    print(f"registered {args.scan} -> {out} in {d['seconds']:.1f} s: mean scan-to-body "
          f"{100 * d['mean_scan_to_body_m']:.2f} cm, {100 * d['inside_fraction']:.1f}% of the body inside")
    return 0
