"""Dataset folder layouts: CustomHumans (also what `python -m core synth` writes) and THuman2.0.

CustomHumans:  <root>/<subject>/mesh-fXXXXX.{obj,mtl,png,json} with the registered body as
               mesh-fXXXXX_smpl.obj beside it, or in <root>/../smplx/<subject>/ (the release's split);
               its parameters in mesh-fXXXXX_smpl.json beside it (`python -m core register`) or
               mesh-fXXXXX.json (the generator).
THuman2.0:     <root>/<subject>/<subject>.obj (+ material0.mtl/jpeg), fits in <root>/<subject>/ or
               <fits>/<subject>/ as mesh_smplx.obj and/or smplx_param.{pkl,json,npz}.
Both are Y-up; units are detected per scan and the body gets the same conversion.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import Iterator

from ..scan.io import Scan, UNIT_SCALE, check_scan_file, load_scan, to_engine_frame
from ..scan.registration import RegisteredBody, json_holds_body_params, load_body_mesh, load_body_params


@dataclass
class ScanRecord:
    subject: str
    frame: str
    scan_path: Path
    body_mesh: Path | None
    body_params: Path | None

    @property
    def name(self) -> str:
        """subject/frame, as training and evaluation name the scan."""
        return f"{self.subject}/{self.frame}"

    def load(self, units: str = "auto", up: str = "y") -> tuple[Scan, RegisteredBody | None]:
        """The scan (engine frame) and its registered body, converted the same way. The files are
        `up` up unless the registration records its axis (`python -m core register --up z`), and
        in `units` (auto: the ones the registration records, else told by size). With
        an SMPL-X body the engine frame is SMPL-X's own, Y up like the files: its decoders (the
        official ones) take directions in that frame, so those files keep their axes."""
        params = load_body_params(self.body_params) if self.body_params is not None else None
        up = params.file_up if params is not None and params.file_up is not None else up
        if units == "auto" and params is not None and params.file_units is not None:
            units = params.file_units  # inches are never told by size
        raw = load_body_mesh(self.body_mesh, scale=1.0, up="z") if self.body_mesh is not None else None  # file coordinates
        kind = raw.kind if raw is not None else params.kind if params is not None else None
        smplx = kind == "smplx"
        if smplx and up != "y":
            raise ValueError(f"{self.scan_path.name}: SMPL-X registrations are read in SMPL-X's Y-up frame; "
                             f"save the scan and body Y up")
        scan = load_scan(self.scan_path, units=units, up=up, keep_axes=smplx)  # SMPL-X: the file frame is the engine's
        body = None
        if raw is not None:
            # The scan's units (given or detected): the body is registered in them.
            body = replace(raw, vertices=to_engine_frame(raw.vertices, "z" if smplx else up, UNIT_SCALE[scan.file_units]))
        if params is not None:
            if body is None:
                body = params
            else:
                body.params = params.params
        return scan, body


def registered_body_path(scan_path: Path) -> Path:
    """Where a scan's registered body goes and is looked for first: `<stem>_smpl.obj` beside it."""
    return scan_path.with_name(scan_path.stem + "_smpl.obj")


def custom_humans_body_files(scan_path: Path, split_root: Path) -> tuple[Path | None, Path | None]:
    """(body mesh, body parameters) of a scan in the CustomHumans layout (and `register`'s files in
    any layout), None where missing:
    <stem>_smpl.obj beside the scan or in <split_root>/smplx/<subject>/; the parameters written
    with that mesh (<stem>_smpl.json, by `python -m core register`), else <stem>.json (the generator)
    when it holds body parameters (another tool may keep its own <stem>.json there)."""
    stem, subject = scan_path.stem, scan_path.parent.name
    meshes = [registered_body_path(scan_path), split_root / "smplx" / subject / f"{stem}_smpl.obj"]
    body = next((m for m in meshes if m.is_file()), None)
    beside = scan_path.with_suffix(".json")
    params = [body.with_suffix(".json")] if body and body.with_suffix(".json").is_file() else []
    params += [beside] if beside.is_file() and json_holds_body_params(beside) else []
    return body, next(iter(params), None)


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
                yield ScanRecord(folder.name, mesh.stem, mesh, *custom_humans_body_files(mesh, self.root.parent))

    def __len__(self) -> int:
        return sum(1 for _ in self.records())


def thuman2_body_files(fit_dirs: list[Path]) -> tuple[Path | None, Path | None]:
    """(mesh_smplx.obj, smplx_param.{json,npz,pkl}) in the first of fit_dirs holding each, None where missing."""
    body = next((d / "mesh_smplx.obj" for d in fit_dirs if (d / "mesh_smplx.obj").is_file()), None)
    params = next((d / f"smplx_param{s}" for d in fit_dirs for s in (".json", ".npz", ".pkl")
                   if (d / f"smplx_param{s}").is_file()), None)
    return body, params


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
            # This project's registration (`python -m core register`) first, as scan_record does.
            body, params = custom_humans_body_files(mesh, self.root.parent)
            if body is None and params is None:
                body, params = thuman2_body_files([folder] + ([self.fits / folder.name] if self.fits else []))
            yield ScanRecord(folder.name, folder.name, mesh, body, params)

    def __len__(self) -> int:
        return sum(1 for _ in self.records())


def open_dataset(root: str | Path, fits: str | Path | None = None):
    """The layout under root, detected: CustomHumans (mesh-f*.obj) or THuman2.0 (<id>/<id>.obj)."""
    root = Path(root)
    if root.is_file():
        raise NotADirectoryError(f"{root} is a file: give the dataset folder (the one holding a folder per scan or "
                                 f"subject)")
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


def scan_record(path: str | Path) -> ScanRecord:
    """The record of one scan file in any scan format, its registered body found beside it: the
    CustomHumans files (<stem>_smpl.obj / .json, also in the release's ../../smplx/<subject>/), or for
    <id>/<id>.* the THuman2.0 ones (mesh_smplx.obj, smplx_param.*)."""
    path = Path(path).resolve()
    check_scan_file(path)
    if path.stem.endswith("_smpl"):  # the file browser shows both; fitting the body to itself is no fit
        raise ValueError(f"{path.name} is a registered body, not a scan: pick the scan beside it "
                         f"({path.stem[:-len('_smpl')]}.*)")
    folder = path.parent
    body, params = custom_humans_body_files(path, folder.parent.parent)
    if body is None and params is None and path.stem == folder.name:
        body, params = thuman2_body_files([folder])
    if body is None and params is None:
        raise unregistered_scan_error(
            path, f"it looks for {path.stem}_smpl.obj (and its .json) or {path.stem}.json beside the scan "
                  f"(CustomHumans layout), or mesh_smplx.obj / smplx_param.* beside <id>/<id>{path.suffix} (THuman2.0)")
    return ScanRecord(folder.name, path.stem, path, body, params)


class UnregisteredScanError(ValueError):
    """A scan with no registered body found beside it (Import Scan can register it then)."""


def unregistered_scans_error(scan_paths: list[Path]) -> UnregisteredScanError:
    """unregistered_scan_error for the first of several scans, counting the others."""
    more = f"{len(scan_paths) - 1} more scan(s) lack one too" if len(scan_paths) > 1 else ""
    return unregistered_scan_error(scan_paths[0], more)


def unregistered_scan_error(scan_path: Path, detail: str = "") -> UnregisteredScanError:
    """The error for a scan without a registered body, with the command that makes one."""
    return UnregisteredScanError(f"{scan_path} has no registered body: register it first (python -m core register "
                                 f"--scan {scan_path} --out {registered_body_path(scan_path)})"
                                 + (f"; {detail}" if detail else ""))
