"""Panels' poll and draw through the real context. The bpy module cannot give a panel a real
UILayout headless (wm.call_panel crashes without a display), so draw() runs against a layout
that checks, on Blender's own RNA, every operator it references and every property it shows."""
import importlib
import threading

import bpy
import pytest


class CheckingLayout:
    """Records a draw: operator idnames and (owner, property) pairs must exist in Blender."""

    def __init__(self, record, parent=None):
        self.record = record
        self.parent = parent
        self.enabled = True

    def _child(self, *args, **kwargs):
        return CheckingLayout(self.record, self)

    def _enabled(self) -> bool:
        """As Blender greys a layout out: its own `enabled` and every parent's."""
        return self.enabled and (self.parent is None or self.parent._enabled())

    row = column = box = split = grid_flow = _child

    def panel(self, idname, default_closed=False):
        return CheckingLayout(self.record, self), CheckingLayout(self.record, self)

    def label(self, text="", icon="NONE"):
        self.record["labels"].append(text)

    def separator(self, **kwargs):
        pass

    def progress(self, factor=0.0, type="BAR", text=""):
        self.record["progress"].append((factor, text))

    def prop(self, owner, name, **kwargs):
        assert name in owner.bl_rna.properties, f"{owner!r} has no property {name!r}"
        self.record["props"].append(name)

    def prop_search(self, owner, name, search_owner, search_name, **kwargs):
        self.prop(owner, name)
        self.prop(search_owner, search_name)

    def operator(self, idname, **kwargs):
        module, name = idname.split(".")
        rna = getattr(getattr(bpy.ops, module), name).get_rna_type()  # KeyError: no such operator
        self.record["operators"].append(idname)
        properties = OperatorProperties(rna)
        self.record["buttons"].append((idname, kwargs.get("text"), properties.values))
        if not self._enabled():
            self.record["disabled"].append(idname)
        return properties


class OperatorProperties:
    """Stands for the OperatorProperties a real layout returns: only real properties are set
    (kept in `values`)."""

    def __init__(self, rna):
        object.__setattr__(self, "_rna", rna)
        object.__setattr__(self, "values", {})

    def __setattr__(self, name, value):
        assert name in self._rna.properties, f"operator {self._rna.identifier} has no property {name!r}"
        self.values[name] = value


def draw(panel_class, context=None):
    record = {"labels": [], "props": [], "operators": [], "progress": [], "buttons": [], "disabled": []}
    context = context or bpy.context
    if hasattr(panel_class, "poll"):
        assert panel_class.poll(context) in (True, False)
    panel = type("Drawn", (), {"layout": CheckingLayout(record)})()
    panel_class.draw(panel, context)
    return record


@pytest.fixture
def avatar(scene, checkpoint):
    assert bpy.ops.editable_humans.new_avatar(source="DICTIONARY") == {"FINISHED"}
    return bpy.context.view_layer.objects.active


def test_main_panel_without_and_with_an_avatar(scene, checkpoint, installed):
    empty = draw(bpy.types.EDITABLE_HUMANS_PT_main)
    assert "editable_humans.new_avatar" in empty["operators"] and "Select an avatar to edit it" in empty["labels"]
    bpy.ops.editable_humans.new_avatar(source="DICTIONARY")
    drawn = draw(bpy.types.EDITABLE_HUMANS_PT_main)
    for idname in ("editable_humans.sample", "editable_humans.fit", "editable_humans.swap",
                   "editable_humans.render_views", "editable_humans.refit_texture", "editable_humans.extract",
                   "editable_humans.import_scan", "object.posemode_toggle", "editable_humans.export_surface"):
        assert idname in drawn["operators"]
    assert {"swap_source", "swap_group", "vertex_groups", "quality", "scan_path"} <= set(drawn["props"])
    # The Output panel's Options reach Extract (the grid-edge warning sends the user to Padding there).
    settings = bpy.context.view_layer.objects.active.editable_humans
    settings.quality, settings.padding, settings.voxel_size, settings.texture_size = "FINAL", 0.25, 0.02, 512
    drawn = draw(bpy.types.EDITABLE_HUMANS_PT_main)
    assert {"voxel_size", "padding", "texture_size", "atlas_faces"} <= set(drawn["props"])
    (extract,) = [values for idname, _, values in drawn["buttons"] if idname == "editable_humans.extract"]
    assert extract == {"quality": "FINAL", "voxel_size": pytest.approx(0.02), "padding": pytest.approx(0.25),
                       "texture_size": 512, "atlas_faces": 0}
    assert any("features stored" in label for label in drawn["labels"])


def test_a_deleted_surface_leaves_the_body_offered_back_to_renders(avatar, installed):
    """Extraction hides the body from renders (the surface is rendered); once the surface is
    deleted, the Output panel offers the body back to renders, else F12 shows nothing of it."""
    body = installed.avatars.avatar_of(avatar).body
    assert "hide_render" not in draw(bpy.types.EDITABLE_HUMANS_PT_main)["props"]
    assert bpy.ops.editable_humans.extract(quality="PREVIEW", voxel_size=0.03) == {"FINISHED"}
    assert body.hide_render and "hide_render" not in draw(bpy.types.EDITABLE_HUMANS_PT_main)["props"]
    bpy.data.objects.remove(installed.avatars.avatar_of(avatar).surface)
    assert "hide_render" in draw(bpy.types.EDITABLE_HUMANS_PT_main)["props"]


def test_a_surface_of_features_changed_since_says_so(avatar, installed):
    """A sample (or fit, swap, refit) changes the features, not the surface: the Output panel says
    so until the surface is updated; undoing the sample brings back the features the surface
    shows, and the note goes."""
    stale = "The features changed since this surface: Update Surface"
    name = avatar.name
    assert bpy.ops.editable_humans.extract(quality="PREVIEW", voxel_size=0.03) == {"FINISHED"}
    assert stale not in draw(bpy.types.EDITABLE_HUMANS_PT_main)["labels"]
    bpy.ops.ed.undo_push(message="extracted")  # the bpy module starts its undo system on the first push
    assert bpy.ops.editable_humans.sample("EXEC_DEFAULT", True, geometry=False, texture=True,
                                          seed_texture=3) == {"FINISHED"}
    assert stale in draw(bpy.types.EDITABLE_HUMANS_PT_main)["labels"]
    assert bpy.ops.ed.undo() == {"FINISHED"}
    bpy.context.view_layer.objects.active = bpy.data.objects[name]
    assert stale not in draw(bpy.types.EDITABLE_HUMANS_PT_main)["labels"]
    assert bpy.ops.editable_humans.sample(geometry=True, texture=False, seed_geometry=7) == {"FINISHED"}
    assert stale in draw(bpy.types.EDITABLE_HUMANS_PT_main)["labels"]
    assert bpy.ops.editable_humans.extract(quality="PREVIEW", voxel_size=0.03) == {"FINISHED"}
    assert stale not in draw(bpy.types.EDITABLE_HUMANS_PT_main)["labels"]


def test_a_body_only_avatar_samples_both_kinds_first(scene, checkpoint, installed):
    """Sampling one kind keeps the other, which a Body Only avatar does not have yet: its panel
    offers both at once, then one at a time."""
    assert bpy.ops.editable_humans.add_body() == {"FINISHED"}
    drawn = draw(bpy.types.EDITABLE_HUMANS_PT_main)
    samples = {text: values for idname, text, values in drawn["buttons"] if idname == "editable_humans.sample"}
    assert samples == {"Sample Geometry and Texture": {"geometry": True, "texture": True, "seed_geometry": 0,
                                                       "seed_texture": 0}}
    assert bpy.ops.editable_humans.sample(**samples["Sample Geometry and Texture"]) == {"FINISHED"}
    drawn = draw(bpy.types.EDITABLE_HUMANS_PT_main)
    samples = [values for idname, _, values in drawn["buttons"] if idname == "editable_humans.sample"]
    assert samples == [{"geometry": True, "texture": False, "seed_geometry": 0},
                       {"geometry": False, "texture": True, "seed_texture": 0}]
    assert bpy.ops.editable_humans.sample(**samples[1]) == {"FINISHED"}


def test_swap_is_enabled_for_another_live_avatar_only(avatar, installed):
    """Swap needs a source other than the avatar itself: the button is greyed out until one is
    set, and the Source field does not offer the avatar itself."""
    settings = avatar.editable_humans
    assert "editable_humans.swap" in draw(bpy.types.EDITABLE_HUMANS_PT_main)["disabled"]
    assert bpy.ops.editable_humans.new_avatar(source="DICTIONARY", subject=1) == {"FINISHED"}
    other = bpy.context.view_layer.objects.active
    bpy.context.view_layer.objects.active = avatar
    poll = installed.properties.is_other_armature  # what the Source field offers
    assert poll(settings, other) and not poll(settings, avatar) and not poll(settings, bpy.data.objects["Human 1 Body"])
    settings.swap_group = "region_head"
    settings.swap_source = other
    drawn = draw(bpy.types.EDITABLE_HUMANS_PT_main)
    assert "editable_humans.swap" not in drawn["disabled"]
    (values,) = [v for idname, _, v in drawn["buttons"] if idname == "editable_humans.swap"]
    assert values["source"] == other.name and values["source_library"] == ""
    assert bpy.ops.editable_humans.swap(**values) == {"FINISHED"}
    settings.swap_source = avatar  # Python's assignment skips the poll
    assert "editable_humans.swap" in draw(bpy.types.EDITABLE_HUMANS_PT_main)["disabled"]


def test_features_of_another_model_get_both_kinds_offered(avatar, checkpoint, installed, monkeypatch, tmp_path):
    """One kind alone is refused for features made with another model, and the refusal says to
    make both anew: once that model is loaded, the panel offers both at once."""
    import torch

    from core.checkpoint import load_checkpoint, save_checkpoint

    def samples():
        drawn = draw(bpy.types.EDITABLE_HUMANS_PT_main)
        return [(text, values) for idname, text, values in drawn["buttons"] if idname == "editable_humans.sample"]

    def texts():
        return [text for text, _ in samples()]

    assert texts() == ["", ""]  # one button per kind
    model = load_checkpoint(checkpoint)
    model.sdf_state["lout.bias"] = model.sdf_state["lout.bias"] + torch.tensor(0.01)  # other decoders, same shapes
    monkeypatch.setenv("EDITABLE_HUMANS_CHECKPOINT", str(save_checkpoint(tmp_path / "retrained.safetensors", model)))
    assert texts() == ["", ""]  # the new model not loaded yet: the panel does not load it
    importlib.import_module(f"{installed.__name__}.engine").load()  # what any button does first
    ((text, both),) = samples()
    assert text == "Sample Geometry and Texture" and both["geometry"] and both["texture"]
    assert any("another model" in label for label in draw(bpy.types.EDITABLE_HUMANS_PT_main)["labels"])
    assert bpy.ops.editable_humans.sample(**both) == {"FINISHED"}
    assert texts() == ["", ""]


def test_body_in_edit_mode_panel_and_a_job_result(avatar, installed):
    """Edit Mode on the body (where swaps are selected): the panel draws in full, and writing
    features then (what a long job's apply does when it ends) stores them and leaves the user
    editing."""
    import numpy as np

    avatars, blender_data = installed.avatars, installed.blender_data
    target = avatars.avatar_of(avatar)
    bpy.context.view_layer.objects.active = target.body
    bpy.ops.object.mode_set(mode="EDIT")
    drawn = draw(bpy.types.EDITABLE_HUMANS_PT_main)
    assert {"editable_humans.swap", "editable_humans.extract", "editable_humans.fit"} <= set(drawn["operators"])
    assert any("features stored" in label for label in drawn["labels"])
    geometry = np.random.default_rng(0).normal(size=(len(target.body.data.vertices), 32)).astype(np.float32)
    body_model, model = importlib.import_module(f"{installed.__name__}.engine").load()
    target.write(body_model, model, geometry=geometry)
    assert target.body.mode == "EDIT"
    bpy.ops.object.mode_set(mode="OBJECT")
    np.testing.assert_array_equal(blender_data.read_codebook(target.body, "geometry"), geometry)


def test_new_avatar_and_fit_buttons_pass_the_panel_settings(scene, checkpoint, installed):
    start = bpy.context.scene.editable_humans_new_avatar
    start.subject, start.seed_geometry, start.seed_texture = 1, 5, 7
    empty = draw(bpy.types.EDITABLE_HUMANS_PT_main)
    assert {"subject", "seed_geometry", "seed_texture"} <= set(empty["props"])
    buttons = {text: values for idname, text, values in empty["buttons"] if idname == "editable_humans.new_avatar"}
    assert buttons["From Entry"] == {"source": "DICTIONARY", "subject": 1}
    assert buttons["Random"] == {"source": "SAMPLE", "seed_geometry": 5, "seed_texture": 7}
    assert bpy.ops.editable_humans.new_avatar(**buttons["From Entry"]) == {"FINISHED"}
    assert bpy.context.view_layer.objects.active.editable_humans.subject == 1
    settings = bpy.context.view_layer.objects.active.editable_humans
    settings.fit_steps, settings.fit_geometry, settings.fit_texture, settings.scan_up_axis = 42, False, True, "Z"
    settings.scan_start_pose, settings.samples_mb, settings.points_per_step = "TPOSE", 4.0, 2048  # Options
    settings.scan_units = "IN"
    drawn = draw(bpy.types.EDITABLE_HUMANS_PT_main)
    assert {"scan_up_axis", "scan_units", "scan_start_pose", "fit_steps", "fit_geometry", "fit_texture", "samples_mb",
            "points_per_step"} <= set(drawn["props"])
    (fit,) = [values for idname, _, values in drawn["buttons"] if idname == "editable_humans.fit"]
    assert fit == {"filepath": "", "up_axis": "Z", "units": "IN", "register_start": "TPOSE", "steps": 42,
                   "geometry": False, "texture": True, "samples_mb": pytest.approx(4.0), "points_per_step": 2048}


def test_panels_show_the_running_job_with_cancel(avatar, installed):
    from core.progress import Progress

    long_job = importlib.import_module(installed.__name__ + ".operators.long_job")
    gate = threading.Event()

    def steps():
        yield Progress(3, 4, "fitting")
        gate.wait()
        yield Progress(4, 4, "fitting")

    long_job.ACTIVE_JOB = job = long_job.Job("Fit to Scan", steps()).start()
    try:
        while job.progress is None:
            job.wait(0.01)
        drawn = draw(bpy.types.EDITABLE_HUMANS_PT_main)
        assert drawn["progress"] == [(0.75, "Fit to Scan: [3/4] fitting")]
        assert "editable_humans.cancel_job" in drawn["operators"]
        assert bpy.types.EDITABLE_HUMANS_OT_cancel_job.poll(bpy.context)
        assert bpy.ops.editable_humans.cancel_job() == {"FINISHED"}
        # Its step runs on to its end: shown so, with no second Cancel.
        drawn = draw(bpy.types.EDITABLE_HUMANS_PT_main)
        assert drawn["progress"] == [(0.75, "Fit to Scan: cancelled, ending its current step")]
        assert not bpy.types.EDITABLE_HUMANS_OT_cancel_job.poll(bpy.context)
    finally:
        gate.set()
        job.wait(10)
    assert job.cancelled and draw(bpy.types.EDITABLE_HUMANS_PT_main)["progress"] == []
    long_job.ACTIVE_JOB = None


def test_image_editor_panel_on_a_paint_view(avatar, installed):
    area = bpy.context.screen.areas[0]
    area.type = "IMAGE_EDITOR"
    with bpy.context.temp_override(area=area):
        first = draw(bpy.types.EDITABLE_HUMANS_PT_image_paint, bpy.context)
        assert "Show one of the rendered views to paint it" in first["labels"]
        assert bpy.ops.editable_humans.render_views(resolution=64) == {"FINISHED"}
        area.spaces.active.image = bpy.data.images[f"{avatar.name} Front"]
        avatar.editable_humans.refit_steps, avatar.editable_humans.refit_only_changed = 77, False
        drawn = draw(bpy.types.EDITABLE_HUMANS_PT_image_paint, bpy.context)
    assert drawn["operators"].count("editable_humans.refit_texture") == 2 and "ui_mode" in drawn["props"]
    refits = [values for idname, _, values in drawn["buttons"] if idname == "editable_humans.refit_texture"]
    assert {"refit_steps", "refit_only_changed"} <= set(drawn["props"])
    assert all(v["steps"] == 77 and v["only_changed"] is False for v in refits)
    assert [v["image"] for v in refits] == ["", f"{avatar.name} Front"]
    # A view of another avatar: no refit buttons (they work on the active avatar), a pointer instead.
    assert bpy.ops.editable_humans.new_avatar(source="DICTIONARY", subject=1) == {"FINISHED"}
    with bpy.context.temp_override(area=area):
        other = draw(bpy.types.EDITABLE_HUMANS_PT_image_paint, bpy.context)
    assert "editable_humans.refit_texture" not in other["operators"]
    assert any(f"This view shows '{avatar.name}'" in label for label in other["labels"])
