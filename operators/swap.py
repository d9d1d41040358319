"""Swap features between avatars (paper Sec. 3.4, "Local editing"): copy the geometry and/or
texture rows of selected body vertices (Edit Mode) or a vertex group from a source avatar."""
from __future__ import annotations

import bpy

from .base import HardenedOperator, UserError


class EDITABLE_HUMANS_OT_swap(HardenedOperator):
    """Copy features from the source avatar into the active one, on the selected body vertices or a vertex group"""

    bl_idname = "editable_humans.swap"
    bl_label = "Swap Features"

    source: bpy.props.StringProperty(name="Source", description="Armature of the avatar to copy from")
    source_library: bpy.props.StringProperty(
        name="Source library", description="File path of the library the source is linked from, as Blender shows "
                                           "it; empty: the local avatar of that name (a library override is local), "
                                           "else the one linked avatar of it")
    vertex_group: bpy.props.StringProperty(name="Vertex group", description="Empty: the Edit Mode selection")
    geometry: bpy.props.BoolProperty(name="Geometry", default=True)
    texture: bpy.props.BoolProperty(name="Texture", default=True)
    feather: bpy.props.IntProperty(name="Feather", min=0, max=20, description="Rings of vertices blended at the seam")

    def run(self, context):
        from .. import avatars, blender_data, engine
        from ..core.workflow.edit import swap

        if not (self.geometry or self.texture):
            raise UserError("Nothing to swap: turn on Geometry and/or Texture")
        target = avatars.active(context)
        # Names are unique per file: a local object and linked ones may share one.
        source = bpy.data.objects.get((self.source, self.source_library or None))
        if source is None and not self.source_library:
            linked = [obj for obj in bpy.data.objects if obj.name == self.source and obj.library is not None]
            if len(linked) > 1:
                raise UserError(f"{len(linked)} linked objects are named '{self.source}' (from "
                                f"{', '.join(o.library.filepath for o in linked)}): set the source library too")
            source = linked[0] if linked else None
        source = avatars.avatar_of(source)
        if source is None:
            raise UserError(f"No source avatar '{self.source}': pick the avatar to copy from in Humans > Edit")
        if source.armature == target.armature:
            raise UserError("The source is the active avatar itself: pick another avatar to copy from")
        body, model = engine.load(target)
        if source.kind != target.kind or len(source.body.data.vertices) != len(target.body.data.vertices):
            raise UserError(f"'{source.armature.name}' ({source.kind}, {len(source.body.data.vertices)} vertices) "
                            f"and '{target.armature.name}' ({target.kind}, {len(target.body.data.vertices)} vertices) "
                            f"have different body topologies: features only swap between avatars of one body model")
        if self.vertex_group:
            if self.vertex_group not in target.body.vertex_groups:
                regions = [g.name for g in target.body.vertex_groups if g.name.startswith(blender_data.REGION_PREFIX)]
                listed = ", ".join(regions[:4]) + (", ..." if len(regions) > 4 else "")
                raise UserError(f"'{target.body.name}' has no vertex group '{self.vertex_group}': pick one in "
                                f"Humans > Edit > Group (regions: {listed or 'none'}), or leave it empty for the "
                                f"Edit Mode selection")
            vertices = blender_data.vertex_group_members(target.body, self.vertex_group)
            where = f"vertex group '{self.vertex_group}'"
        else:
            # Outside Edit Mode the mesh keeps the selection of whenever it was last edited (a new
            # body's is all of it), which the user does not see: one click would swap the whole avatar.
            if target.body.mode != "EDIT":
                raise UserError(f"No vertex group given and '{target.body.name}' is not in Edit Mode: select the "
                                f"body vertices to swap in Edit Mode (Tab on '{target.body.name}'), or pick a Group "
                                f"(Humans > Edit)")
            vertices = blender_data.selected_vertices(target.body)
            where = "the selected vertices"
        if not len(vertices):
            raise UserError(f"No vertices to swap: {where} of '{target.body.name}' is empty (select body "
                            f"vertices in Edit Mode, or choose a vertex group)")
        geometry, texture = swap(*target.codebooks(body, model), *source.codebooks(body, model), vertices,
                                 geometry=self.geometry, texture=self.texture, feather_rings=self.feather,
                                 faces=body.faces)
        target.write(body, model, geometry if self.geometry else None, texture if self.texture else None)
        self.report({"INFO"}, f"Copied {' and '.join(k for k in ('geometry', 'texture') if getattr(self, k))} of "
                              f"{len(vertices)} vertices from '{source.armature.name}'")
        return {"FINISHED"}
