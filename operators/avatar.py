"""Start avatars and sample their features: a dictionary entry or a random PCA sample (paper
Sec. 3.2), geometry and texture drawn independently."""
from __future__ import annotations

import bpy

from ..core.body.anny_phenotypes import ANNY_PHENOTYPES
from .base import HardenedOperator, UserError


class EDITABLE_HUMANS_OT_new_avatar(HardenedOperator):
    """Add an avatar (armature + body with a feature codebook) from a trained dictionary entry or a random sample"""

    bl_idname = "editable_humans.new_avatar"
    bl_label = "New Avatar"

    source: bpy.props.EnumProperty(name="Start from", items=[
        ("DICTIONARY", "Dictionary Entry", "A trained subject of the model"),
        ("SAMPLE", "Random Sample", "Geometry and texture sampled from the model's PCA statistics"),
    ])
    subject: bpy.props.IntProperty(name="Entry", min=0, description="Dictionary entry")
    seed_geometry: bpy.props.IntProperty(name="Geometry seed", min=0)
    seed_texture: bpy.props.IntProperty(name="Texture seed", min=0)

    def run(self, context):
        from .. import avatars, engine
        from ..core.workflow.edit import sample_codebooks

        body, model = engine.load()
        if self.source == "DICTIONARY":
            entries = model.dictionary.subjects
            if self.subject >= entries:
                raise UserError(f"The model has {entries} dictionary entries (0..{entries - 1}), not {self.subject}")
            geometry, texture = model.dictionary.geometry[self.subject], model.dictionary.texture[self.subject]
            name = f"Human {self.subject}"
        else:
            geometry, texture = sample_codebooks(model, self.seed_geometry, self.seed_texture)
            name = f"Human g{self.seed_geometry} t{self.seed_texture}"
        shape = {}
        if body.kind == "anny":
            settings = context.scene.editable_humans_new_body
            shape = {key: getattr(settings, key) for key in ANNY_PHENOTYPES}
        avatar = avatars.create(context, body, shape, name)
        avatar.write(body, model, geometry.numpy(), texture.numpy())
        settings = avatar.armature.editable_humans
        settings.subject, settings.seed_geometry, settings.seed_texture = self.subject, self.seed_geometry, self.seed_texture
        self.report({"INFO"}, f"Added avatar '{avatar.armature.name}'")
        return {"FINISHED"}


class EDITABLE_HUMANS_OT_sample(HardenedOperator):
    """Replace the active avatar's geometry and/or texture with a random sample of the model"""

    bl_idname = "editable_humans.sample"
    bl_label = "Sample Features"

    geometry: bpy.props.BoolProperty(name="Geometry", default=True)
    texture: bpy.props.BoolProperty(name="Texture", default=False)
    seed_geometry: bpy.props.IntProperty(name="Geometry seed", min=0)
    seed_texture: bpy.props.IntProperty(name="Texture seed", min=0)

    def run(self, context):
        from .. import avatars, engine
        from ..core.workflow.edit import sample_codebooks

        if not (self.geometry or self.texture):
            raise UserError("Nothing to sample: turn on Geometry and/or Texture")
        avatar = avatars.active(context)
        body, model = engine.load(avatar)
        if not (self.geometry and self.texture):
            avatar.codebooks(body, model)  # the kind not sampled is kept: it must be there
        geometry, texture = sample_codebooks(model, self.seed_geometry, self.seed_texture)
        avatar.write(body, model, geometry.numpy() if self.geometry else None,
                     texture.numpy() if self.texture else None)
        settings = avatar.armature.editable_humans  # the seeds used (the redo panel may have changed them)
        if self.geometry:
            settings.seed_geometry = self.seed_geometry
        if self.texture:
            settings.seed_texture = self.seed_texture
        self.report({"INFO"}, f"Sampled {' and '.join(k for k in ('geometry', 'texture') if getattr(self, k))} "
                              f"for '{avatar.armature.name}'")
        return {"FINISHED"}
