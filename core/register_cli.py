"""`python -m core register --scan S --out BODY.obj`: register the body model to a raw scan.

The scan is read like every scan (core/scan/io.py: file up axis, units detected), registered in
the engine frame (Z up, metres), and the posed body is written back in the scan file's own
convention and units, so that it overlays the scan like CustomHumans' `*_smpl.obj`; the
parameters go beside it (`BODY.json`, schema in docs/ARCHITECTURE.md, "Registration")."""
from __future__ import annotations

import json
import sys
import warnings
from contextlib import ExitStack
from pathlib import Path

from .paths import replaced_when_written


def add_arguments(parser) -> None:
    parser.add_argument("--scan", required=True, help="scan mesh (OBJ, PLY, GLB/glTF)")
    parser.add_argument("--out", required=True, help="registered body OBJ to write (its .json goes beside it)")
    parser.add_argument("--init-pose", default="auto", choices=("auto", "apose", "tpose", "params"),
                        help="start pose: try A and T (auto, the default), one of them, or the --params file")
    parser.add_argument("--params", help="Anny parameter json to start from (implies --init-pose params)")
    parser.add_argument("--landmarks", help='json {"body vertex id": [x, y, z]} in the scan file\'s frame and units')
    parser.add_argument("--units", default="auto", choices=("auto", "m", "cm", "mm"))
    parser.add_argument("--up", default="y", choices=("y", "z"), help="the scan file's up axis (y: research data, glTF)")
    parser.add_argument("--no-shape", action="store_true", help="fit pose only, keep the mean shape")
    parser.add_argument("--body", default="anny", help="body model kind")


def run(args) -> int:
    import numpy as np

    from .body import load_body
    from .register import RegisterOptions, Registration, register
    from .paths import prepare_output
    from .scan.io import UNIT_SCALE, load_scan, to_engine_frame, z_up_to_y_up

    # Bad input raises ValueError / OSError: `python -m core` prints it as `error: ...` (exit 2).
    init_pose = "params" if args.params and args.init_pose == "auto" else args.init_pose
    if init_pose == "params" and not args.params:
        raise ValueError("--init-pose params needs --params FILE")
    if args.params and init_pose != "params":
        raise ValueError(f"--params starts from that file's pose, but --init-pose {init_pose} asks for another "
                         f"start: drop one of the two")
    out = Path(args.out).with_suffix(".obj")
    _refuse_overwriting_the_scan(Path(args.scan), out)
    body = load_body(args.body)
    scan = load_scan(args.scan, units=args.units, up=args.up)  # refuses a missing or broken file first
    scale = UNIT_SCALE[scan.file_units]  # the body is written back in the scan's units
    init = None
    if args.params:
        try:
            init = Registration.from_json(json.loads(Path(args.params).read_text()), body)
        except ValueError as error:  # not json (json.JSONDecodeError is a ValueError) or not a parameter file
            raise ValueError(f"--params {args.params}: {error}") from error
    landmarks = None
    if args.landmarks:
        try:
            raw = json.loads(Path(args.landmarks).read_text())
            if not isinstance(raw, dict):
                raise ValueError(f"the file holds a json {type(raw).__name__}, not an object")
            points = to_engine_frame(np.array(list(raw.values()), dtype=float).reshape(-1, 3), args.up, scale)
            landmarks = dict(zip((int(k) for k in raw), points))
        except ValueError as error:  # not json, not an object, or not vertex id -> 3 numbers
            raise ValueError(f'--landmarks {args.landmarks}: {error}; expected json {{"body vertex id": [x, y, z]}}') \
                from error
    for path in (out, out.with_suffix(".json")):  # before the registration's minutes
        prepare_output(path, "--out")
    options = RegisterOptions(init_pose=init_pose, init_params=init, landmarks=landmarks,
                              units="m", fit_shape=not args.no_shape)
    with warnings.catch_warnings():  # printed once below, from result.warnings
        warnings.simplefilter("ignore", UserWarning)
        result = register(scan.vertices, scan.faces, body, options,
                          report=lambda p: print(p, file=sys.stderr, flush=True))
    result.scan_scale = scale  # register was given metres; the file records metres per unit of the scan file
    vertices = result.vertices / scale
    vertices = z_up_to_y_up(vertices) if args.up == "y" else vertices
    lines = [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in vertices] + [f"f {a} {b} {c}" for a, b, c in body.faces + 1]
    # The parameters (last) are renamed into place first: alone, they still pose the same body.
    _write_together({out: "\n".join(lines) + "\n",
                     out.with_suffix(".json"): json.dumps(result.to_json(body.bone_names, args.up), indent=1)})
    for note in scan.notes + result.warnings:
        print(f"warning: {note}", file=sys.stderr)
    d = result.diagnostics
    print(f"registered {args.scan} -> {out} in {d['seconds']:.1f} s: mean scan-to-body "
          f"{100 * d['mean_scan_to_body_m']:.2f} cm, {100 * d['inside_fraction']:.1f}% of the body inside")
    return 0


def _refuse_overwriting_the_scan(scan: Path, out: Path) -> None:
    """The body OBJ and its .json must not replace the scan or the scan's own .json (the generator's
    and CustomHumans' parameter file): `--out` named like the scan would destroy both."""
    inputs = {scan.resolve(), scan.with_suffix(".json").resolve()}
    if {out.resolve(), out.with_suffix(".json").resolve()} & inputs:
        raise ValueError(f"--out {out} would overwrite the scan {scan} or its parameter file "
                         f"{scan.with_suffix('.json')}: write the body beside them, e.g. --out "
                         f"{scan.with_name(scan.stem + '_smpl.obj')}")


def _write_together(files: dict[Path, str]) -> None:
    """Write each file under a temporary name beside it, then rename them all into place: a failed
    or interrupted write (disk full, Ctrl-C) leaves none of them new, never a body OBJ without its
    parameters."""
    with ExitStack() as stack:  # renamed in the reverse order: the last file given first
        temporaries = [stack.enter_context(replaced_when_written(path)) for path in files]
        for temporary, text in zip(temporaries, files.values()):
            temporary.write_text(text)
