"""Registering a scan file, for `python -m core register` and Blender's Import Scan: the scan is
read like every scan (core/scan/io.py: file up axis, units detected), registered in the engine
frame (Z up, metres), and the posed body is written back in the scan file's own convention and
units, so that it overlays the scan like CustomHumans' `*_smpl.obj`; the parameters go beside it
(`BODY.json`, schema in docs/ARCHITECTURE.md, "Registration")."""
from __future__ import annotations

import json
from contextlib import ExitStack
from dataclasses import replace
from pathlib import Path
from typing import Mapping

import numpy as np

from .body.base import BodyModel
from .paths import prepare_output, replaced_when_written
from .progress import Steps
from .register import RegisterOptions, Registration, register_iter
from .scan.layouts import registered_body_path


def _check_outputs(scan: Path, out: Path, option: str) -> None:
    """The body OBJ and its .json must be writable and must not replace the scan or the scan's own
    .json (the generator's and CustomHumans' parameter file)."""
    inputs = {scan.resolve(), scan.with_suffix(".json").resolve()}
    if {out.resolve(), out.with_suffix(".json").resolve()} & inputs:
        raise ValueError(f"{option} {out} would overwrite the scan {scan} or its parameter file "
                         f"{scan.with_suffix('.json')}: write the body beside them, e.g. {option} "
                         f"{registered_body_path(scan)}")
    for path in (out, out.with_suffix(".json")):
        prepare_output(path, option)


def register_file_steps(scan_path: Path, out: Path, body: BodyModel, options: RegisterOptions = RegisterOptions(),
                        units: str = "auto", up: str = "y",
                        landmarks: Mapping[int, tuple[float, float, float]] | None = None,
                        out_option: str = "--out") -> Steps[tuple[Registration, list[str]]]:
    """Read, register and write `out` (+ its .json) as a step generator: returns the Registration
    and the notes on the scan and the result (warnings). `landmarks` are scan points in the file's
    frame and units; `out_option` names `out` in errors. A scan that does not load is refused
    before anything is made; the outputs are checked before the registration's seconds, and both
    are written at once when it ends."""
    from .scan.io import UNIT_SCALE, load_scan, to_engine_frame, z_up_to_y_up

    scan = load_scan(scan_path, units=units, up=up)
    _check_outputs(scan_path, out, out_option)
    scale = UNIT_SCALE[scan.file_units]  # the body is written back in the scan's units
    if landmarks:
        points = to_engine_frame(np.array(list(landmarks.values()), dtype=float).reshape(-1, 3), up, scale)
        options = replace(options, landmarks=dict(zip((int(k) for k in landmarks), points)))
    result = yield from register_iter(scan.vertices, scan.faces, body, replace(options, units="m"))
    result.scan_scale = scale  # register was given metres; the file records metres per unit of the scan file
    vertices = result.vertices / scale
    vertices = z_up_to_y_up(vertices) if up == "y" else vertices
    lines = [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in vertices] + [f"f {a} {b} {c}" for a, b, c in body.faces + 1]
    # The parameters (last) are renamed into place first: alone, they still pose the same body.
    _write_together({out: "\n".join(lines) + "\n",
                     out.with_suffix(".json"): json.dumps(result.to_json(body.bone_names, up), indent=1)})
    return result, scan.notes + result.warnings


def _write_together(files: dict[Path, str]) -> None:
    """Write each file under a temporary name beside it, then rename them all into place: a failed
    or interrupted write (disk full, Ctrl-C) leaves none of them new, never a body OBJ without its
    parameters."""
    with ExitStack() as stack:  # renamed in the reverse order: the last file given first
        temporaries = [stack.enter_context(replaced_when_written(path)) for path in files]
        for temporary, text in zip(temporaries, files.values()):
            temporary.write_text(text)
