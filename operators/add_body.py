"""Add the default open body (Anny) as an armature with a skinned child mesh."""
from __future__ import annotations

from ..core.body.anny_phenotypes import ANNY_PHENOTYPES
from ..properties import phenotype_properties
from .base import HardenedOperator, UserError


class EDITABLE_HUMANS_OT_add_body(HardenedOperator):
    """Add a rigged human body (Anny) with skin-weight and region vertex groups"""

    bl_idname = "editable_humans.add_body"
    bl_label = "Add Body"
    __annotations__ = phenotype_properties()

    def run(self, context):
        from .. import avatars, engine

        if context.scene is None:
            raise UserError("No scene to add the body to: open or create a scene first")
        body_model = engine.body_model("anny")  # the preferences' cache folder and threads
        avatars.create(context, body_model, {name: getattr(self, name) for name in ANNY_PHENOTYPES})
        self.report({"INFO"}, f"Added {body_model.kind} body: {body_model.vertex_count} vertices, "
                              f"{len(body_model.bone_names)} bones")
        return {"FINISHED"}
