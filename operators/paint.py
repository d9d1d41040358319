"""Paint and refit (paper Sec. 3.4, "Personalized texture drawing"): render views of the avatar
into Blender images, keeping each pixel's surface point in a companion float image; after the
artist paints on them (Image Editor, Texture Paint), refit only the texture features to the paint."""
from __future__ import annotations

import bpy
import numpy as np

from ..core.defaults import REFIT_STEPS
from .base import UserError
from .long_job import LongJobOperator

RING_VIEW_NAMES = ("Front", "Left", "Back", "Right")  # core's ring cameras at 0/90/180/270 degrees
REFIT_WARNING_ERROR = 0.08  # mean colour error (0-1) on the painted pixels above which a refit warns
# Custom properties of a paint-view image: its avatar's body, companion images (the surface
# point and mask of each pixel; the view as rendered, which painting and refits leave alone), the
# fingerprint of the surface it shows, with the digest of its geometry features and the posed
# body's vertices (float32) beside it, its camera (origin 3, rotation 9, focal), view number,
# label (Front, ..., or the camera's name) and, once a refit used it, the digests of the texture
# that refit wrote and of the view's pixels it read (refitted_digest).
BODY, POINTS, RENDERED, FINGERPRINT, GEOMETRY, POSE, CAMERA, VIEW, LABEL, REFITTED = (
    f"editable_humans_{k}" for k in ("body", "points", "rendered", "fingerprint", "geometry", "pose", "camera",
                                     "view", "label", "refitted"))
# Metres a body vertex may move and still show the pose a view was rendered in: Blender's Armature
# modifier poses the body of a turned and scaled armature ~6e-8 m off, not bit for bit.
POSE_TOLERANCE = 1e-5


def view_images(body) -> list:
    """The paint-view images rendered from this body, in view order."""
    return sorted((i for i in bpy.data.images if i.get(BODY) == body and FINGERPRINT in i), key=lambda i: i[VIEW])


def surface_now(neural) -> tuple[str, str, np.ndarray]:
    """What shows_surface compares a view with: the avatar's fingerprint, its geometry features'
    digest and its posed body's vertices (float32)."""
    from ..core.workflow.refit import avatar_fingerprint, geometry_fingerprint

    return avatar_fingerprint(neural), geometry_fingerprint(neural), neural.body_vertices.detach().cpu().float().numpy()


def shows_surface(image, now: tuple[str, str, np.ndarray]) -> bool:
    """Whether a view was rendered from the surface `now` (surface_now): the same geometry features
    and every body vertex within POSE_TOLERANCE; a view rendered before 2026-12-25 has only the
    fingerprint, compared exactly."""
    fingerprint, geometry, vertices = now
    if POSE not in image:
        return image[FINGERPRINT] == fingerprint
    pose = np.asarray(image[POSE], np.float32).reshape(-1, 3)
    return (image.get(GEOMETRY) == geometry and pose.shape == vertices.shape
            and float(np.abs(pose - vertices).max()) <= POSE_TOLERANCE)


def remove_view(image) -> None:
    for companion in (image.get(POINTS), image.get(RENDERED)):
        if companion is not None:
            bpy.data.images.remove(companion)
    bpy.data.images.remove(image)


def view_paint(image) -> tuple[np.ndarray, np.ndarray]:
    """A readable view's colours (H, W, 3), its pixels laid over its Rendered companion by their
    alpha (an erased, transparent pixel shows the render), and its paint (H, W): where those
    differ from the render."""
    from .. import blender_data
    from ..core.workflow.refit import RefitOptions

    pixels, rendered = blender_data.image_to_array(image), blender_data.image_to_array(image[RENDERED])[..., :3]
    alpha = pixels[..., 3:]
    colours = pixels[..., :3] * alpha + rendered * (1.0 - alpha)  # Blender's byte images keep straight alpha
    return colours, np.abs(colours - rendered).max(-1) > RefitOptions().change_threshold


def refitted_digest(texture: np.ndarray, pixels: np.ndarray) -> str:
    """What a refit records on a view it used: the texture codebook it wrote and the view's
    pixels it read. Both are Blender data that undo restores (the image's pixel buffer is not),
    so an undone refit, a texture changed since, or strokes added since all leave the paint new."""
    import hashlib

    return ":".join(hashlib.sha1(np.ascontiguousarray(a, np.float32).tobytes()).hexdigest()[:16]
                    for a in (texture, pixels))


def unreadable(image) -> str | None:
    """Why a view's paint cannot be compared with its render (so neither refitted nor known to
    be absent), or None."""
    rendered, points = image.get(RENDERED), image.get(POINTS)
    if rendered is None or points is None:
        return "its companion images ('... Points', '... Rendered') were deleted"
    if not all(image.size) or not all(rendered.size) or not all(points.size):
        return "it or a companion image has no pixels (a file it was unpacked to is missing)"
    if tuple(rendered.size) != tuple(image.size):
        return "it was resized after rendering"
    if image.is_float:  # a 16-bit PNG, a TIFF or an EXR loaded into it: Blender keeps those pixels linear
        return "it holds float pixels (a 16-bit or EXR file was loaded into it), which Blender keeps linear"
    return None


def has_paint(image, texture: np.ndarray) -> bool:
    """Whether a view holds paint on the body that is not in the avatar's `texture` codebook
    (M, F) yet: no refit used these pixels to write this texture. An unreadable view counts as
    painted: nothing may replace it unasked."""
    from .. import blender_data

    if unreadable(image):
        return True
    colours, paint = view_paint(image)
    if not paint[blender_data.image_to_array(image[POINTS])[..., 3] > 0.5].any():  # none on the body
        return False
    return image.get(REFITTED) != refitted_digest(texture, colours)


def _differs_from_render(image) -> bool:
    return unreadable(image) is not None or bool(view_paint(image)[1].any())


@bpy.app.handlers.persistent
def before_save(*_) -> None:
    """Before a save: the views of a deleted avatar (its body in no collection, or removed) go
    with their companions, since their fake users and their pointer to the body would keep the
    whole avatar, unseen, in the file; then the body (its mesh is written while an object uses
    it). Likewise a Swap source pointing at a deleted avatar would keep its armature. Paint lives
    in the image buffer, and the packed copy the .blend keeps is the render (or, for a surface's
    texture, the bake) until packed again."""
    from .. import blender_data

    for image in [i for i in bpy.data.images if FINGERPRINT in i]:
        body = image.get(BODY)
        if image.library is not None:  # linked from a library, with its body: not this file's to remove or pack
            continue
        if body is None or not body.users_collection:
            remove_view(image)
            if body is not None and body.users == 0:  # its last view
                bpy.data.objects.remove(body)
        elif all(image.size) and (image.is_dirty or _differs_from_render(image)):  # size 0: no pixels to keep
            # An undone refit restores the packed copy it replaced (the render) but not the pixel
            # buffer, which still holds the paint and is not dirty: packed too, or lost on reopening.
            blender_data.pack_pixels(image)
    for image in bpy.data.images:  # a baked surface texture painted on (Texture Paint): its packed copy is the bake
        if blender_data.MADE_HERE in image and FINGERPRINT not in image and image.is_dirty and all(image.size):
            blender_data.pack_pixels(image)
    deleted = set()
    for obj in bpy.data.objects:
        source = obj.editable_humans.swap_source
        # A linked object is in no local collection when only a pointer links it: not deleted.
        if source is not None and not source.users_collection and obj.library is None and source.library is None:
            obj.editable_humans.swap_source = None
            deleted.add(source)
    for source in deleted:
        if source.users == 0:  # else Blender writes its armature data, which this object held
            bpy.data.objects.remove(source)


def engine_avatar(context, avatar):
    """(body model, checkpoint, NeuralAvatar) of an avatar in its current pose."""
    from .. import engine

    body, model = engine.load(avatar)
    return body, model, engine.neural_avatar(model, body, avatar.posed_body(context), *avatar.codebooks(body, model))


class EDITABLE_HUMANS_OT_render_views(LongJobOperator):
    """Render the active avatar into images to paint on (front/back/sides or the active camera)"""

    bl_idname = "editable_humans.render_views"
    bl_label = "Render Paint Views"

    views: bpy.props.EnumProperty(name="Views", items=[
        ("RING", "Front/Back/Sides", "Four cameras around the body"),
        ("CAMERA", "Active Camera", "The scene's active camera"),
    ])
    resolution: bpy.props.IntProperty(name="Resolution", default=512, min=64, max=4096)

    def prepare(self, context):
        import torch

        from .. import avatars, blender_data
        from ..core.train.render import Camera
        from ..core.workflow.refit import render_paint_views_steps

        avatar = avatars.active(context, changes=False)  # the views are new images
        body, _, neural = engine_avatar(context, avatar)
        cameras, names = None, RING_VIEW_NAMES
        if self.views == "CAMERA":
            camera = context.scene.camera
            if camera is None:
                raise UserError("The scene has no active camera: add one (or render Front/Back/Sides)")
            origin, rotation, focal = blender_data.camera_in_space(camera, avatar.armature, context.scene.render,
                                                                   self.resolution)
            cameras = [Camera(torch.tensor(origin, dtype=torch.float32), torch.tensor(rotation, dtype=torch.float32),
                              focal, self.resolution)]
            names = (camera.name,)
        key = avatars.job_key(avatar)

        def refuse_unrefitted_paint(avatar) -> None:
            """A render replaces the views of the same names; paint not refitted yet is not thrown
            away (checked again when the render ends: the user may paint while it runs)."""
            replaced = [i for i in view_images(avatar.body) if i.get(LABEL, names[0]) in names]
            odd = [f"'{i.name}' ({why})" for i in replaced if (why := unreadable(i))]
            if odd:
                its, it = ("their", "them") if len(odd) > 1 else ("its", "it")
                raise UserError(f"{', '.join(odd)}: {its} paint can be neither refitted nor kept, so the render does "
                                f"not replace {it}: delete {it} (Outliner > Blender File > Images), then render again")
            painted = [i for i in replaced if has_paint(i, texture)]
            if painted:
                other_pose = not all(shows_surface(i, rendered_from) for i in painted)
                refit = ("put the avatar back in the pose and geometry they were rendered in and Refit Texture"
                         if other_pose else "Refit Texture first")
                raise UserError(f"{', '.join(i.name for i in painted)} hold paint not refitted yet: {refit}, or "
                                f"delete those images (Outliner > Blender File > Images) to drop the paint, then "
                                f"render again")

        texture = neural.texture_codebook.detach().cpu().numpy()  # as stored on the body (float32)
        rendered_from = surface_now(neural)
        refuse_unrefitted_paint(avatar)

        def apply(context, views):
            avatar = avatars.refind(key, changes=False)
            name = avatar.armature.name
            refuse_unrefitted_paint(avatar)
            empty = [label for label, mask in zip(names, views.mask) if not mask.any()]
            if empty:
                raise UserError(f"The {', '.join(empty)} view shows nothing of '{name}': aim the camera at the avatar")
            for old in view_images(avatar.body):
                if old.get(LABEL, names[0]) in names:
                    remove_view(old)
            images = []
            for k, (label, camera) in enumerate(zip(names, views.cameras)):
                image = blender_data.image_from_array(f"{name} {label}", views.images[k], fake_user=True)
                points = np.concatenate([views.points[k], views.mask[k][..., None]], axis=2)
                # The companions live as long as their view points at them (no fake user: a view
                # deleted by hand takes them along at the next save).
                image[POINTS] = blender_data.image_from_array(f"{name} {label} Points", points, float_buffer=True)
                image[RENDERED] = blender_data.image_from_array(f"{name} {label} Rendered", views.images[k])
                image[BODY], image[FINGERPRINT], image[VIEW], image[LABEL] = avatar.body, views.fingerprint, k, label
                image[GEOMETRY], image[POSE] = rendered_from[1], rendered_from[2].ravel()
                image[CAMERA] = [*camera.origin.tolist(), *camera.rotation.reshape(-1).tolist(), camera.focal]
                images.append(image)
            for area in context.screen.areas if context.screen else ():
                if area.type == "IMAGE_EDITOR":
                    area.spaces.active.image = images[0]
            self.report({"INFO"}, f"Rendered {len(images)} paint view(s) of '{name}': paint on them, then Refit Texture")

        return render_paint_views_steps(neural, cameras, self.resolution, up_axis=body.up_axis), apply


class EDITABLE_HUMANS_OT_refit_texture(LongJobOperator):
    """Refit the active avatar's texture features to its painted views (geometry is not touched)"""

    bl_idname = "editable_humans.refit_texture"
    bl_label = "Refit Texture"

    image: bpy.props.StringProperty(name="Image", description="A painted view; empty: all views of the active avatar")
    steps: bpy.props.IntProperty(name="Steps", default=REFIT_STEPS, min=1, max=5000)
    only_changed: bpy.props.BoolProperty(name="Only painted areas", default=True,
                                         description="Free only the features under painted pixels")

    def prepare(self, context):
        import torch

        from .. import avatars, blender_data
        from ..core.progress import Progress
        from ..core.train.render import Camera
        from ..core.workflow.refit import PaintViews, RefitOptions, refit_texture_steps

        avatar = avatars.active(context)
        body_model, model, neural = engine_avatar(context, avatar)
        now = surface_now(neural)
        fingerprint = now[0]
        if self.image:
            chosen = bpy.data.images.get(self.image)
            if chosen is None or FINGERPRINT not in chosen:
                raise UserError(f"Image '{self.image}' was not made by Render Paint Views: render the avatar's views "
                                f"(Humans > Paint) and paint on those")
            if chosen[BODY] != avatar.body:
                raise UserError(f"Image '{self.image}' shows another avatar: make '{avatar.armature.name}' active or "
                                f"paint on its own views")
            batch = [chosen] if shows_surface(chosen, now) else []
        else:
            batch = [i for i in view_images(avatar.body) if shows_surface(i, now)]
        if not batch:
            older = [i.name for i in ([chosen] if self.image else view_images(avatar.body))]
            if older:
                raise UserError(f"{', '.join(older)} show '{avatar.armature.name}' in another pose or geometry: put "
                                f"the avatar back as it was when they were rendered (undo the pose or geometry change) "
                                f"to refit their paint, or render new views (Render Paint Views; delete views that "
                                f"hold paint first, Outliner > Blender File > Images)")
            raise UserError(f"'{avatar.armature.name}' has no paint views: Render Paint Views, paint, then refit")
        for image in batch:  # before the sizes: a resized view is named as such
            if why := unreadable(image):
                raise UserError(f"Image '{image.name}' cannot be refitted: {why}. Delete it "
                                f"(Outliner > Blender File > Images) and render the views again")
            if image.colorspace_settings.name != "sRGB":  # the pixels would be read as other colours
                # Changing it back reloads the image from its packed copy: the paint is packed first.
                blender_data.pack_pixels(image)
                raise UserError(f"Image '{image.name}' is in the {image.colorspace_settings.name} colour space: set "
                                f"it back to sRGB (Image Editor sidebar, Image > Color Space)")
        sizes = {image.name: image.size[0] for image in batch}
        if len(set(sizes.values())) > 1:  # one refit compares every view pixel for pixel: one image size
            listed = ", ".join(f"{n} {size}px" for n, size in sizes.items())
            raise UserError(f"The paint views of '{avatar.armature.name}' have different resolutions ({listed}): refit "
                            f"them one at a time (Refit Texture (This View)), or render them at one Resolution")
        edited, points, painted = [], [], []
        for image in batch:
            # The paint: what differs from the view as rendered. With Only painted areas the refit
            # keeps the avatar's colours of now elsewhere (a texture sampled or swapped meanwhile
            # stays); off, the views as they are are the targets everywhere.
            colours, paint = view_paint(image)
            painted.append(paint)
            edited.append(colours)
            points.append(blender_data.image_to_array(image[POINTS]))
        edited, points, painted = np.stack(edited), np.stack(points), np.stack(painted)
        mask = points[..., 3] > 0.5
        cameras = [Camera(torch.tensor(i[CAMERA][:3]), torch.tensor(i[CAMERA][3:12]).reshape(3, 3), i[CAMERA][12],
                          i.size[0]) for i in batch]
        options, only_changed, key = RefitOptions(steps=self.steps), self.only_changed, avatars.job_key(avatar)

        def steps():
            yield Progress(0, options.steps, "colours of the rendered views")
            surface = np.ascontiguousarray(points[..., :3])
            current = np.zeros_like(edited)  # the views in the avatar's colours of now
            current[mask] = neural.rgb(torch.from_numpy(surface[mask])).float().cpu().numpy()
            views = PaintViews(current, mask, surface, cameras, fingerprint)
            targets = np.where(painted[..., None], edited, current) if only_changed else edited
            refit = refit_texture_steps(neural, views, targets, only_changed, options)
            error = None
            while True:  # as `yield from`, keeping the last step's paint error for the report
                try:
                    progress = next(refit)
                except StopIteration as stop:
                    return stop.value, error
                error = progress.values.get("paint_error", error)
                yield progress

        used = {image.name: colours for image, colours in zip(batch, edited)}

        def apply(context, result):
            texture, error = result
            texture = texture.cpu().numpy()
            avatar = avatars.refind(key)
            name = avatar.armature.name
            avatar.write(body_model, model, texture=texture)  # vertices deleted or sorted while the job ran: refused
            for image_name, colours in used.items():  # the paint refitted: kept in the .blend, no longer new
                image = bpy.data.images.get(image_name)
                if image is not None:
                    image[REFITTED] = refitted_digest(texture, colours)  # the pixels as read: later strokes stay new
                    blender_data.pack_pixels(image)
            if error > REFIT_WARNING_ERROR:
                self.report({"WARNING"}, f"Refitted the texture of '{name}', but the paint comes back {error:.2f} off on "
                                         f"average (colours 0-1): more Steps may help; some colours (saturated hues) "
                                         f"are out of the model's reach")
            else:
                self.report({"INFO"}, f"Refitted the texture of '{name}' to {len(batch)} painted view(s) (paint "
                                      f"matched to {error:.3f} on average)")

        return steps(), apply
