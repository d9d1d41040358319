"""Avatars as Blender objects (docs/ARCHITECTURE.md, "Blender data model"): an armature (the root, holding the avatar's panel
settings) with a child body mesh that carries the codebooks as point attributes, and an optional
child surface mesh (the extracted, textured result). All state lives on these objects."""
from __future__ import annotations

import math
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass

import bpy
import numpy as np

from . import blender_data
from .operators.base import UserError


@dataclass
class Avatar:
    armature: bpy.types.Object
    body: bpy.types.Object
    surface: bpy.types.Object | None

    @property
    def kind(self) -> str:
        return self.body.editable_humans.body_kind

    def check_topology(self, body_model) -> None:
        """Refuse a body mesh that no longer has the body model's vertices (edited in Edit Mode)."""
        try:
            blender_data.check_topology(self.body, body_model.vertex_count, body_model.faces)
        except ValueError as error:
            raise UserError(str(error)) from error

    def codebooks(self, body_model, model) -> tuple[np.ndarray, np.ndarray]:
        """(geometry, texture) (M, F) stored on the body mesh, refused unless they were made with
        `model`'s decoders (another model's features decode to garbage)."""
        with out_of_edit_mode(self.body):  # also stores Edit Mode changes, which check_topology sees
            made_with = blender_data.read_model_stamp(self.body)
            if made_with and made_with != model.decoder_fingerprint:
                raise UserError(f"'{self.armature.name}' was made with another model (decoders {made_with}) than "
                                f"the one loaded ({model.decoder_fingerprint}): switch the Model checkpoint preference "
                                f"back to it, or fit or sample both Geometry and Texture anew with this one")
            self.check_topology(body_model)
            geometry = blender_data.read_codebook(self.body, "geometry")
            texture = blender_data.read_codebook(self.body, "texture")
        if geometry is None or texture is None:
            raise UserError(f"'{self.armature.name}' has no features yet: sample or fit both Geometry and Texture "
                            f"first, or start from a dictionary entry or a random sample (New Avatar)")
        return geometry, texture

    def write(self, body_model, model, geometry=None, texture=None) -> None:
        """Store new codebooks made with `model`'s decoders (either may be None: unchanged, read
        through `codebooks` with the same model), in Edit Mode too, refused unless the body mesh
        still has `body_model`'s topology."""
        with out_of_edit_mode(self.body):
            self.check_topology(body_model)  # after Edit Mode's changes (a sort, a delete) are stored
            for kind, codebook in (("geometry", geometry), ("texture", texture)):
                if codebook is not None:
                    blender_data.write_codebook(self.body, kind, np.asarray(codebook, np.float32))
            blender_data.write_model_stamp(self.body, model.decoder_fingerprint)  # once written (a refused write changes nothing)
            stored = [blender_data.read_codebook(self.body, kind) if codebook is None else codebook
                      for kind, codebook in (("geometry", geometry), ("texture", texture))]  # the ones just written
            if all(codebook is not None for codebook in stored):
                blender_data.write_features_stamp(self.body, *stored)

    def posed_body(self, context) -> np.ndarray:
        """The body's vertices in the armature's current pose, armature space (M, 3), as Blender
        evaluates them: refused when that is not the posed body itself."""
        skinning = [m for m in self.body.modifiers if m.type == "ARMATURE" and m.object == self.armature]
        depsgraph = context.evaluated_depsgraph_get()
        # Hidden (H) objects are still evaluated (in depsgraph.ids, though not in depsgraph.objects,
        # which lists visible ones); ones disabled in viewports, or in a collection that is, are not.
        evaluated = any(isinstance(data, bpy.types.Object) and data.original == self.body for data in depsgraph.ids)
        if not evaluated or not skinning or not skinning[0].show_viewport:
            raise UserError(f"'{self.body.name}' is not posed in the viewport (the object or a collection it is in "
                            f"is disabled in viewports, or its Armature modifier is off or gone), so the engine "
                            f"would see the rest pose: enable the object and its collections (Outliner, monitor "
                            f"icon) and its Armature modifier on '{self.armature.name}', then run this again")
        others = [m.name for m in self.body.modifiers if m.show_viewport and m not in skinning]
        if others:
            raise UserError(f"'{self.body.name}' has other modifiers on ({', '.join(others)}): the engine needs the "
                            f"posed body itself. Turn them off in the viewport or remove them (the surface is "
                            f"the mesh to refine)")
        # The body's Edit Mode evaluates without the Armature modifier, the armature's at its rest pose.
        with out_of_edit_mode(self.body), out_of_edit_mode(self.armature):
            vertices = blender_data.evaluated_vertices(self.body, context.evaluated_depsgraph_get())
        # In armature space, where the engine, the bones and the surface work: a body moved off its
        # armature (G in the viewport) is taken where it is seen. From its own matrices, not the
        # world ones: inverting a rotated armature's float32 world matrix came ~6e-8 off identity,
        # which moved every vertex and so refused the paint views as "another pose".
        relative = np.array(self.body.matrix_parent_inverse, np.float64) @ np.array(self.body.matrix_basis)
        if self.body.constraints:  # they place it in the world: take where it is seen
            relative = np.array(self.armature.matrix_world.inverted() @ self.body.matrix_world)
        if not np.allclose(relative, np.eye(4), atol=1e-9):
            vertices = vertices @ relative[:3, :3].T + relative[:3, 3]
        return vertices


def out_of_edit_mode(obj):
    """Object Mode for obj during the block, then its Edit Mode again if it was in it: in Edit
    Mode the mesh's attributes cannot be read or written (leaving it would write old ones back).
    The one way the add-on leaves Edit Mode, so that the user stays in it (selecting swaps) through
    every operator and through a long job that ends meanwhile."""
    return in_object_mode(obj) if obj.mode == "EDIT" else nullcontext()


@contextmanager
def in_object_mode(obj):
    """Object Mode during the block, left from obj's mode (Edit, Sculpt, a paint mode; for all
    objects in it at once), then that mode again for the same objects, with the selection and
    active object from before."""
    if obj.mode == "OBJECT":
        yield
        return
    layer = bpy.context.view_layer
    if not any(other == obj for other in layer.objects):  # mode_set would fail with Blender's own error
        raise UserError(f"'{obj.name}' is in {obj.mode.replace('_', ' ').title()} Mode in another scene or view "
                        f"layer: switch back to it (or leave that mode there), then run this again")
    previous, mode = layer.objects.active, obj.mode
    in_mode = [o for o in layer.objects if o.mode == mode]
    selected = [o for o in layer.objects if o.select_get()]
    layer.objects.active = obj
    bpy.ops.object.mode_set(mode="OBJECT")
    try:
        yield
    finally:
        # The mode comes back for the active and selected objects: select those that were in it,
        # then put the selection back.
        for other in layer.objects:
            other.select_set(other in in_mode)
        layer.objects.active = obj
        bpy.ops.object.mode_set(mode=mode)
        for other in layer.objects:
            other.select_set(other in selected)
        layer.objects.active = previous


def avatar_of(obj) -> Avatar | None:
    """The avatar an object belongs to (its armature, body, surface or scan), or None."""
    if obj is None:
        return None
    role = obj.editable_humans.role
    armature = obj if role == "ARMATURE" else obj.parent if role in {"BODY", "SURFACE", "SCAN"} else None
    if armature is None or armature.editable_humans.role != "ARMATURE" or not armature.users_collection:
        return None
    children = {}
    # A part deleted with X but pointed at (a paint view points at its body) stays a child, in no
    # collection, until the file is saved: it is gone for the user.
    for child in sorted((c for c in armature.children if c.users_collection), key=lambda c: c.name):
        children.setdefault(child.editable_humans.role, child)
    if role in {"BODY", "SURFACE"}:
        children[role] = obj  # of a copy still parented beside the original (which `active` refuses)
    if "BODY" not in children:
        return None
    return Avatar(armature, children["BODY"], children.get("SURFACE"))


def active(context, changes: bool = True, edits_mesh: bool = True) -> Avatar:
    """The active object's avatar (its reads and writes leave Edit Mode only while they run);
    `changes`: the operator will change it, so it must not be linked from another file;
    `edits_mesh`: that change writes the body's mesh (its features), so the mesh must be its own."""
    avatar = avatar_of(context.active_object)
    if avatar is None:
        obj = context.active_object
        role = obj.editable_humans.role if obj is not None else ""
        armature = obj if role == "ARMATURE" else obj.parent if role in {"SURFACE", "SCAN"} else None
        if armature is not None and armature.editable_humans.role == "ARMATURE" and armature.users_collection:
            raise UserError(f"'{armature.name}' has no body any more (it was deleted or unparented): undo that "
                            f"(Ctrl+Z), or start again with Humans > New Avatar")
        raise UserError("No active avatar: select an avatar's armature, body or surface (or add one with "
                        "Humans > New Avatar)")
    return _usable(avatar, changes, edits_mesh)


def job_key(avatar: Avatar) -> tuple[int, str]:
    """What a long job re-finds its avatar by when it ends (`refind`): the armature's session_uid,
    which stays through undo, redo and renames and is never another object's in this session (a
    name could pass to another avatar while the job ran), and its name for messages."""
    return avatar.armature.session_uid, avatar.armature.name


def refind(key: tuple[int, str], changes: bool = True, edits_mesh: bool = True) -> Avatar:
    """The avatar of `job_key` when a job ends (Python references to Blender objects do not
    survive undo steps taken meanwhile), checked again as `active` checks it: a copy, a linked
    duplicate or a library override made while the job ran is refused too."""
    armature = next((obj for obj in bpy.data.objects if obj.session_uid == key[0]), None)
    avatar = avatar_of(armature)
    if avatar is None:
        raise UserError(f"The avatar '{key[1]}' was deleted while the job ran (or another file was opened): "
                        f"nothing was changed")
    return _usable(avatar, changes, edits_mesh)


def _usable(avatar: Avatar, changes: bool, edits_mesh: bool = True) -> Avatar:
    """`avatar`, refused where it has two bodies or surfaces, or (`changes`) is linked data or
    (and `edits_mesh`) shares its body's mesh."""
    for role in ("BODY", "SURFACE"):
        same = [child.name for child in avatar.armature.children if child.editable_humans.role == role]
        if len(same) > 1:
            raise UserError(f"'{avatar.armature.name}' has {len(same)} {role.lower()} meshes ({', '.join(same)}): a "
                            f"copy (Shift+D) is still parented to it. Delete the copy or clear its parent "
                            f"(Alt+P > Clear Parent), then run this again")
    # Linked data cannot change; nor can a library override's mesh attributes (writes do nothing,
    # so a change would report success and keep nothing).
    foreign = [data for data in (avatar.armature, avatar.body, avatar.body.data)
               if data.library is not None or data.override_library is not None]
    if changes and foreign:
        what = (f"'{avatar.armature.name}'" if foreign[0] == avatar.armature else
                f"'{foreign[0].name}', the {'body mesh' if foreign[0] == avatar.body.data else 'body'} of "
                f"'{avatar.armature.name}',")
        where = (f"linked from {foreign[0].library.filepath}" if foreign[0].library is not None else
                 "a library override of linked data")
        raise UserError(f"{what} is {where}, so it cannot change here: make it local "
                        f"with its mesh (select the armature and body, Object > Relations > Make Local > Selected "
                        f"Objects and Data)")
    # The features live on the mesh: a shared one edits every user's avatar. Only objects in a
    # scene count: a deleted one kept by a paint view, or a library's hidden original, is none.
    sharing = sum(obj.data == avatar.body.data and obj != avatar.body and obj.library is None
                  and bool(obj.users_collection) for obj in bpy.data.objects)
    if changes and edits_mesh and sharing > 0:
        raise UserError(f"'{avatar.body.name}' shares its mesh with {sharing} other object(s) (a linked duplicate, "
                        f"Alt+D), so a change here would change those avatars too: select the body and use Object > "
                        f"Relations > Make Single User > Object & Data, then run this again")
    return avatar


def stand_on_cursor(context, armature, vertices: np.ndarray) -> None:
    """Move a new, unscaled armature so that its body's vertices (M, 3), armature space, as posed,
    stand on the floor at the 3D cursor: the lowest one at the cursor's height, the middle of
    their footprint over it."""
    world = vertices @ np.array(armature.rotation_euler.to_matrix()).T
    low, high = world.min(0), world.max(0)
    armature.location = np.array(context.scene.cursor.location) - [(low[0] + high[0]) / 2, (low[1] + high[1]) / 2,
                                                                   low[2]]


def create(context, body_model, shape: dict, name: str = "Human", keep_mode: bool = False) -> Avatar:
    """New armature + skinned body mesh at the 3D cursor, standing on the floor, made the
    selection and the active object in Object Mode, as Blender's Add menu does. `keep_mode`: made
    when a job ends (Import Scan), while the user may be editing or posing: a mode other than
    Object Mode then stays, with the user's selection and active object."""
    active = context.view_layer.objects.active
    busy = keep_mode and active is not None and active.mode != "OBJECT"
    if not busy and context.mode != "OBJECT":
        bpy.ops.object.mode_set(mode="OBJECT")
    with in_object_mode(active) if busy else nullcontext():  # adding objects needs Object Mode
        rest = body_model.rest(shape or None)
        armature = blender_data.new_armature(
            context, name, body_model.bone_names, body_model.bone_parents, rest.bone_matrices, rest.bone_lengths)
        body = blender_data.new_body_mesh(f"{name} Body", rest.vertices, body_model.faces, armature)
        blender_data.set_skin_weights(body, body_model.bone_names, body_model.skin_indices, body_model.skin_weights)
        blender_data.set_region_groups(body, body_model.regions)
        # Stand on the floor at the 3D cursor. A Y-up body frame (SMPL-X) turns upright: +90
        # degrees about X, Blender's own Y-up import mapping; the avatar's objects keep the body
        # frame in armature space, which the engine works in.
        if body_model.up_axis == "y":
            armature.rotation_euler = (math.pi / 2, 0.0, 0.0)
        stand_on_cursor(context, armature, rest.vertices)
        for obj, role in ((armature, "ARMATURE"), (body, "BODY")):
            obj.editable_humans.role = role
            obj.editable_humans.body_kind = body_model.kind
            for key, value in (shape or {}).items():
                if hasattr(obj.editable_humans.shape, key):  # Anny phenotypes (SMPL-X betas are not shown)
                    setattr(obj.editable_humans.shape, key, value)
    if not busy:
        for obj in context.view_layer.objects:
            obj.select_set(False)
        armature.select_set(True)
        context.view_layer.objects.active = armature
    return Avatar(armature, body, None)

