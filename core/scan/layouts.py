"""Dataset folder layouts: CustomHumans (also what `python -m core synth` writes) and THuman2.0.

CustomHumans:  <root>/<subject>/mesh-fXXXXX.{obj,mtl,png,json} with the registered body as
               mesh-fXXXXX_smpl.obj beside it, or in <root>/../smplx/<subject>/ (the release's split).
THuman2.0:     <root>/<subject>/<subject>.obj (+ material0.mtl/jpeg), fits in <root>/<subject>/ or
               <fits>/<subject>/ as mesh_smplx.obj and/or smplx_param.{pkl,json,npz}.
Both are Y-up; units are detected per scan and the body gets the same conversion.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from ..scan.io import Scan, UNIT_SCALE, detect_units, load_scan
from ..scan.registration import RegisteredBody, load_body_mesh, load_body_params


@dataclass
class ScanRecord:
    subject: str
    frame: str
    scan_path: Path
    body_mesh: Path | None
    body_params: Path | None

    def load(self, units: str = "auto") -> tuple[Scan, RegisteredBody | None]:
        """The scan (engine frame) and its registered body, converted the same way."""
        scan = load_scan(self.scan_path, units=units, up="y")
        body = None
        if self.body_mesh is not None:
            raw = load_body_mesh(self.body_mesh, scale=1.0, up="z")  # raw file coordinates
            scale = UNIT_SCALE[units if units != "auto" else detect_units(raw.vertices, self.body_mesh.name)]
            body = load_body_mesh(self.body_mesh, scale=scale, up="y")
        if self.body_params is not None:
            params = load_body_params(self.body_params)
            if body is None:
                body = params
            else:
                body.params = params.params
        return scan, body


class CustomHumans:
    def __init__(self, root: str | Path):
        self.root = Path(root)
        if not self.root.is_dir():
            raise FileNotFoundError(f"CustomHumans root not found: {self.root}")

    def records(self) -> Iterator[ScanRecord]:
        for folder in sorted(p for p in self.root.iterdir() if p.is_dir()):
            for mesh in sorted(folder.glob("mesh-f*.obj")):
                if mesh.stem.endswith("_smpl"):
                    continue
                candidates = [folder / f"{mesh.stem}_smpl.obj",
                              self.root.parent / "smplx" / folder.name / f"{mesh.stem}_smpl.obj"]
                body = next((c for c in candidates if c.is_file()), None)
                params = mesh.with_suffix(".json")
                yield ScanRecord(folder.name, mesh.stem, mesh, body, params if params.is_file() else None)

    def __len__(self) -> int:
        return sum(1 for _ in self.records())


class THuman2:
    def __init__(self, root: str | Path, fits: str | Path | None = None):
        self.root = Path(root)
        self.fits = Path(fits) if fits else None
        if not self.root.is_dir():
            raise FileNotFoundError(f"THuman2.0 root not found: {self.root}")

    def records(self) -> Iterator[ScanRecord]:
        for folder in sorted(p for p in self.root.iterdir() if p.is_dir()):
            mesh = folder / f"{folder.name}.obj"
            if not mesh.is_file():
                continue
            fit_dirs = [folder] + ([self.fits / folder.name] if self.fits else [])
            body = next((d / "mesh_smplx.obj" for d in fit_dirs if (d / "mesh_smplx.obj").is_file()), None)
            params = next((d / f"smplx_param{s}" for d in fit_dirs for s in (".json", ".npz", ".pkl")
                           if (d / f"smplx_param{s}").is_file()), None)
            yield ScanRecord(folder.name, folder.name, mesh, body, params)

    def __len__(self) -> int:
        return sum(1 for _ in self.records())


def open_dataset(root: str | Path, fits: str | Path | None = None):
    """The layout under root, detected: CustomHumans (mesh-f*.obj) or THuman2.0 (<id>/<id>.obj)."""
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"Dataset folder not found: {root}")
    folders = [p for p in sorted(root.iterdir()) if p.is_dir()]
    if any(next(p.glob("mesh-f*.obj"), None) for p in folders):
        return CustomHumans(root)
    if any((p / f"{p.name}.obj").is_file() for p in folders):
        return THuman2(root, fits)
    raise ValueError(
        f"{root}: no CustomHumans (<subject>/mesh-fXXXXX.obj) or THuman2.0 (<id>/<id>.obj) scans found"
    )
