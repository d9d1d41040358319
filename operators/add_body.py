"""Add the default open body (Anny) as an armature with a skinned child mesh."""
from __future__ import annotations

import bpy
import numpy as np

from ..core.body.anny_phenotypes import ANNY_PHENOTYPES
from ..properties import phenotype_properties
from .base import HardenedOperator, UserError


class EDITABLE_HUMANS_OT_add_body(HardenedOperator):
    """Add a rigged human body (Anny) with skin-weight and region vertex groups"""

    bl_idname = "editable_humans.add_body"
    bl_label = "Add Body"
    __annotations__ = phenotype_properties()

    def run(self, context):
        from .. import blender_data
        from ..core.body import load_body

        if context.scene is None:
            raise UserError("No scene to add the body to: open or create a scene first")
        if context.mode != "OBJECT":
            bpy.ops.object.mode_set(mode="OBJECT")  # adding objects needs Object Mode
        body_model = load_body("anny")
        shape = {name: getattr(self, name) for name in ANNY_PHENOTYPES}
        rest = body_model.rest(shape)

        armature = blender_data.new_armature(
            context, "Human", body_model.bone_names, body_model.bone_parents,
            rest.bone_matrices, rest.bone_lengths,
        )
        body = blender_data.new_body_mesh(context, "Human Body", rest.vertices, body_model.faces, armature)
        blender_data.set_skin_weights(body, body_model.bone_names, body_model.skin_indices, body_model.skin_weights)
        blender_data.set_region_groups(body, body_model.regions)

        # Stand on the floor at the 3D cursor: the body model's origin is at the pelvis.
        armature.location = context.scene.cursor.location
        armature.location.z -= float(np.min(rest.vertices[:, 2]))
        for obj, role in ((armature, "ARMATURE"), (body, "BODY")):
            obj.editable_humans.role = role
            obj.editable_humans.body_kind = body_model.kind
            for name, value in shape.items():
                setattr(obj.editable_humans.shape, name, value)

        for obj in context.view_layer.objects:
            obj.select_set(False)
        armature.select_set(True)
        context.view_layer.objects.active = armature
        self.report({"INFO"}, f"Added {body_model.kind} body: {body_model.vertex_count} vertices, "
                              f"{len(body_model.bone_names)} bones")
        return {"FINISHED"}
