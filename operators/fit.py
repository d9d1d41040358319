"""Fit a registered scan (paper Sec. 3.4): decoders frozen, a new geometry and texture codebook
inverted from the scan. Import creates a new avatar in the registered shape and pose; Fit refits
the active avatar."""
from __future__ import annotations

import os
from pathlib import Path

import bpy
import numpy as np
from bpy_extras.io_utils import ImportHelper

from ..core.defaults import FIT_STEPS
from ..properties import (BLEND_RELATIVE, REGISTER_START_HELP, REGISTER_STARTS, SCAN_UNITS, SCAN_UNITS_HELP,
                          SCAN_UP_AXES, SCAN_UP_AXIS_HELP, FitSampling)
from .base import UserError
from .long_job import LongJobOperator

SCAN_FILTER = "*.obj;*.ply;*.glb;*.gltf"
# The registration of the last fit that registered a scan and did not save it (the fit was
# cancelled or failed after the registration), for the next fit of the same scan file with the
# same settings in this session: registering takes ~30-60 s. Dropped once a fit saves one.
_unsaved_registration: dict[tuple, tuple] = {}


def scan_record(path: Path):
    """(the scan's record, None) with its registered body found beside it, or (None, the error)
    for a scan without one: quick, so a wrong pick is refused at once; the files are read in the
    job (a scan of a million faces takes seconds)."""
    from ..core.scan.layouts import UnregisteredScanError, scan_record

    try:
        return scan_record(path), None
    except FileNotFoundError as error:  # the user's pick, not a bug: reported without a traceback
        raise UserError(str(error)) from error
    except UnregisteredScanError as error:
        return None, error


class FitOperator(FitSampling, LongJobOperator):
    """Shared by Import Scan and Fit: options, the job, and applying the codebooks."""

    steps: bpy.props.IntProperty(name="Steps", default=FIT_STEPS, min=1, max=5000, description="Optimisation budget")
    geometry: bpy.props.BoolProperty(name="Geometry", default=True, description="Fit the geometry features")
    texture: bpy.props.BoolProperty(name="Texture", default=True, description="Fit the texture features")
    register_scan: bpy.props.BoolProperty(
        name="Register if needed", default=True,
        description="A scan with no registered body beside it is registered first (under a minute); when the "
                    "fit ends the body is saved beside the scan as <name>_smpl.obj and .json, as `python -m core "
                    "register` writes them, and the next fit of the scan reads it")
    up_axis: bpy.props.EnumProperty(name="Scan up axis", default="Y", items=SCAN_UP_AXES,
                                    description=SCAN_UP_AXIS_HELP)
    units: bpy.props.EnumProperty(name="Scan units", default="AUTO", items=SCAN_UNITS, description=SCAN_UNITS_HELP)
    register_start: bpy.props.EnumProperty(name="Start pose", default="AUTO", items=REGISTER_STARTS,
                                           description=REGISTER_START_HELP)
    use_modal: bpy.props.BoolProperty(options={"HIDDEN", "SKIP_SAVE"})  # set by invoke: go modal after the browser

    def fit_job(self, model, body, scan_path: Path, init, placement=None):
        """The job: read the scan and its registered body, or register it when it has none (and
        `register_scan` is on); refuse a body that does not sit in the scan (and what
        `placement(registered, its posed vertices)` refuses), then fit. Returns (codebooks, scan,
        placement's answer, the new registration for `save_registration`, or None when the scan
        had one)."""
        from ..core.progress import Progress, relabelled
        from ..core.register import MAJOR_BONES, RegisterOptions
        from ..core.register_files import register_scan_steps, registered_body
        from ..core.scan.io import load_scan
        from ..core.scan.layouts import registered_body_path
        from ..core.scan.registration import check_registration
        from ..core.workflow.fit import FitOptions, fit_scan_steps

        if not (self.geometry or self.texture):
            raise UserError("Nothing to fit: turn on Geometry and/or Texture")
        record, unregistered = scan_record(scan_path)
        if unregistered is not None:
            real_path = scan_path.resolve()
            out = registered_body_path(real_path)  # where scan_record looks: beside the real file
            if body.kind not in MAJOR_BONES:
                raise UserError(f"{scan_path} has no registered body: registering (in Blender or with `python -m "
                                f"core register`) works for the {', '.join(MAJOR_BONES)} body only, not "
                                f"{body.kind}; register it with your own tool into {out.name} beside the scan")
            if not self.register_scan:
                raise UserError(f"{unregistered}; or turn on 'Register if needed'")
            if not os.access(out.parent, os.W_OK | os.X_OK):  # found now, not after the registration's minute
                raise UserError(f"{scan_path.name} has no registered body, and registering saves it beside the scan, "
                                f"in {out.parent}, which is not writable: copy the scan (with its texture) into a "
                                f"writable folder")
        options = FitOptions(steps=self.steps, points_per_step=self.points_per_step, geometry=self.geometry,
                             texture=self.texture)
        budget = int(self.samples_mb * 2**20)
        # Read here: the worker never touches bpy, this operator's properties included.
        registering, up, units = (RegisterOptions(init_pose=self.register_start.lower()), self.up_axis.lower(),
                                  self.units.lower())

        # A registration takes the first half of the bar, counted in as many units as the fit's steps.
        head = options.steps if record is None else 0
        total = head + options.steps

        def steps():
            new = None
            yield Progress(0, total, f"Reading {scan_path.name}")
            if record is None:
                scan = load_scan(scan_path, units=units, up=up)
                file = real_path.stat()
                key = (str(real_path), file.st_mtime_ns, file.st_size, up, units, registering.init_pose, body.kind)
                if key in _unsaved_registration:
                    yield Progress(head, total, f"Registering {scan_path.name}: taken from the unsaved "
                                                f"registration of its last fit")
                    registration, warnings = _unsaved_registration[key]
                else:
                    registration, warnings = yield from relabelled(
                        register_scan_steps(scan, body, registering, up),
                        lambda p: Progress(int(p.fraction * head), total, f"Registering {scan_path.name}: {p.message}",
                                           {"registered": p.fraction}))
                    _unsaved_registration.clear()
                    _unsaved_registration[key] = registration, warnings
                registered = registered_body(registration, body, up, out)
                new = (out, registration, up, warnings)
                advice = (f"registering it did not place the body in the scan: try the other Scan up axis or "
                          f"another Start pose (nothing was written){''.join(f'; {w}' for w in warnings)}")
            else:
                scan, registered = record.load(units=units, up=up)  # the Scan up axis, unless the files record theirs
                advice = None
            vertices = registered.posed_vertices(body)
            loaded_notes = len(scan.notes)
            check_registration(scan, vertices, scan_path.name, advice)
            if new is not None:  # its warnings are reported in place of the scan's notes: the check's too
                new = (*new[:3], [*new[3], *scan.notes[loaded_notes:]])
            placed = placement(registered, vertices) if placement is not None else None  # refused before the fit
            fit = fit_scan_steps(model, body, scan, vertices, init, options, budget_bytes=budget)
            codebooks = yield from relabelled(fit, lambda p: Progress(head + p.step, total, p.message, p.values))
            return codebooks, scan, placed, new

        return steps()

    def save_registration(self, body, new) -> None:
        """Write a registration made by the job beside its scan, in `apply` before any Blender data
        changes (a failed write changes nothing), so the next fit of the scan reads it instead of
        registering again."""
        from ..core.register_files import write_registration

        if new is None:
            return
        out, registration, up, warnings = new
        write_registration(out, registration, body, up)
        _unsaved_registration.clear()  # the next fit reads the files
        self.report({"INFO"}, f"Registered the scan (mean scan-to-body "
                              f"{100 * registration.diagnostics['mean_scan_to_body_m']:.2f} cm): wrote {out.name} and "
                              f"{out.with_suffix('.json').name} beside it (delete them to register it again)")
        for warning in warnings:
            self.report({"WARNING"}, warning)

    def report_scan_notes(self, scan, new) -> None:
        """What reading the scan noticed (a texture not found, units converted, faces dropped),
        as warnings in Blender; a new registration's warnings hold them already."""
        for note in scan.notes if new is None else ():
            self.report({"WARNING"}, note)

    def execute(self, context):
        if self.use_modal and not bpy.app.background:
            return self.start_modal(context)
        return super().execute(context)


def keep_scan_path(settings, path: Path) -> None:
    """The avatar's Scan: relative to the saved .blend ("//scans/x.obj"), so that the project
    folder can move (absolute before the first save, or on another drive), and absolute beside it
    (scan_path_absolute), for a .blend saved into another folder."""
    settings.scan_path = settings.scan_path_absolute = str(path)
    if bpy.data.filepath:
        try:
            settings.scan_path = bpy.path.relpath(str(path))
        except ValueError:  # another drive (Windows)
            pass


def avatar_scan(settings, given: str) -> Path:
    """The scan file a Fit of `given` (empty: the avatar's Scan) reads: the Scan where it is, else
    where it was when the fit set it, if the .blend moved away from it."""
    path = Path(bpy.path.abspath(given or settings.scan_path))
    kept = Path(settings.scan_path_absolute) if settings.scan_path_absolute else None
    if given in ("", settings.scan_path) and not path.exists() and kept is not None and kept.is_file():
        return kept
    return path


class EDITABLE_HUMANS_OT_import_scan(FitOperator, ImportHelper):
    """Import a scan with its registered body and fit a new avatar to it"""

    bl_idname = "editable_humans.import_scan"
    bl_label = "Import Scan and Fit"

    filter_glob: bpy.props.StringProperty(default=SCAN_FILTER, options={"HIDDEN"})

    def invoke(self, context, event):
        self.use_modal = True
        return ImportHelper.invoke(self, context, event)

    def prepare(self, context):
        from .. import avatars, blender_data, engine
        from ..core.synth.poses import axis_angle_to_rotations

        if not self.filepath:  # Path("") would be the working folder, "not found" a riddle
            raise UserError("No scan file chosen: pick an OBJ, PLY, GLB or glTF scan to import and fit")
        body, model = engine.load()
        path = Path(bpy.path.abspath(self.filepath))

        def placement(registered, vertices):
            """From the registration, checked: the avatar's shape, its pose (None: none), the body
            those parameters pose (M, 3) and the offset (3,) of the registered body mesh from it."""
            params = registered.params if registered.kind == body.kind else {}
            shape = body.check_shape(params.get("shape", {}))
            pose = params.get("pose")
            if pose is None:
                return shape, None, None, np.zeros(3)
            # Registrations write a root translation (the root bone is the first); the generator's
            # bodies stand at the origin.
            rotations = axis_angle_to_rotations(body, pose.get("bones", {}))
            translations = np.zeros((len(body.bone_names), 3))
            translations[0] = pose.get("root_translation", (0.0, 0.0, 0.0))
            posed = body.pose(body.rest(shape or None), rotations, translations)[0].numpy()
            # A body mesh away from where its parameters put it (a scan far from the origin with
            # the generator's json, which places the body at it): the scan reference moves with it.
            return shape, (rotations, translations[0]), posed, (vertices - posed).mean(0)

        steps = self.fit_job(model, body, path, None, placement)

        def apply(context, result):
            from ..core.scan.io import GREY

            (geometry, texture), scan, (shape, pose, posed, offset), new = result
            # The scan's mesh first: made from the file's data, it is what can still fail, before anything changed.
            colours = None  # a texture, else its colours, else grey as the fit took it (the material reads colours)
            if not scan.has_texture:
                colours = scan.vertex_colors if scan.vertex_colors is not None else np.full((len(scan.vertices), 3), GREY)
            scan_mesh = blender_data.new_mesh(f"{path.stem} Scan", scan.vertices - offset, scan.faces, scan.face_uvs,
                                              colours)
            try:
                self.save_registration(body, new)
            except Exception:
                bpy.data.meshes.remove(scan_mesh)  # nothing left behind
                raise
            avatar = avatars.create(context, body, shape, path.stem, keep_mode=True)
            self.report_scan_notes(scan, new)
            if pose is not None:
                blender_data.set_bone_poses(avatar.armature, body.bone_names, *pose)
                avatars.stand_on_cursor(context, avatar.armature, posed)  # as posed, not in the rest pose
            else:
                self.report({"WARNING"}, f"{path.name}: the registration has no {body.kind} pose parameters; the "
                                         f"avatar stands in the rest pose with the default shape")
            avatar.write(body, model, geometry.numpy(), texture.numpy())
            keep_scan_path(avatar.armature.editable_humans, path)
            avatar.armature.editable_humans.imported_scan = str(path)
            reference = bpy.data.objects.new(f"{path.stem} Scan", scan_mesh)
            image = blender_data.image_from_array(f"{path.stem} Scan", scan.texture) if scan.has_texture else None
            reference.data.materials.append(blender_data.surface_material(f"{path.stem} Scan", image))
            blender_data.link_beside(reference, avatar.armature)
            reference.parent = avatar.armature
            reference.editable_humans.role = "SCAN"
            reference.hide_render = True
            self.report({"INFO"}, f"Fitted '{avatar.armature.name}' to {path.name}")

        return steps, apply


class EDITABLE_HUMANS_OT_fit(FitOperator):
    """Fit the active avatar's features to a scan (its own scan when no file is given)"""

    bl_idname = "editable_humans.fit"
    bl_label = "Fit to Scan"

    filepath: bpy.props.StringProperty(name="Scan", subtype="FILE_PATH", options=BLEND_RELATIVE,
                                       description="Scan to fit; empty: the avatar's scan")

    def prepare(self, context):
        from .. import avatars, engine

        avatar = avatars.active(context)
        body, model = engine.load(avatar)
        if not (self.filepath or avatar.armature.editable_humans.scan_path):
            raise UserError(f"'{avatar.armature.name}' has no scan: pick a scan file to fit")
        # Fitting one kind keeps the other: start from the avatar's; both start from the model's mean.
        init = None if (self.geometry and self.texture) else avatar.codebooks(body, model)
        path = avatar_scan(avatar.armature.editable_humans, self.filepath)
        own_scan = avatar.armature.editable_humans.imported_scan
        other_scan = not own_scan or Path(bpy.path.abspath(own_scan)).resolve() != path.resolve()
        steps = self.fit_job(model, body, path, init)
        key = avatars.job_key(avatar)

        def apply(context, result):
            (geometry, texture), scan, _, new = result
            avatar = avatars.refind(key)  # refused before the registration is saved
            with avatars.out_of_edit_mode(avatar.body):  # vertices deleted while the job ran: refused here too
                avatar.check_topology(body)
            self.save_registration(body, new)
            self.report_scan_notes(scan, new)
            avatar.write(body, model, geometry.numpy() if self.geometry else None,
                         texture.numpy() if self.texture else None)
            keep_scan_path(avatar.armature.editable_humans, path)
            self.report({"INFO"}, f"Fitted '{avatar.armature.name}' to {path.name}")
            if other_scan or new is not None:  # fitted on that scan's registered body, not on this avatar's
                self.report({"WARNING"}, f"'{avatar.armature.name}' keeps its own shape and pose, so it now wears "
                                         f"what {path.name} wears on its own body; Import Scan and Fit makes an "
                                         f"avatar in the scan's shape and pose")

        return steps, apply
