"""Every conversion between Blender data and numpy arrays lives here (the engine in core/ never
sees bpy). Coordinates are the armature's own space: the body mesh is parented to the armature
with an identity transform, so armature space == the body model's space (Z up, metres)."""
from __future__ import annotations

import bpy
import numpy as np
from mathutils import Matrix

REGION_PREFIX = "region_"  # region vertex groups; bone groups carry the bare bone name
MADE_HERE = "editable_humans_made"  # on the materials and images the add-on creates (and may remove)


def new_objects_collection(context) -> bpy.types.Collection:
    """Where new objects go, as Blender's Add menu puts them: the active collection, or the
    scene's own when that one is linked from a library or an override of one (no object can be
    added to those)."""
    collection = context.collection
    if collection.library is not None or collection.override_library is not None:
        return context.scene.collection
    return collection


def new_armature(
    context, name: str, bone_names, bone_parents, bone_matrices: np.ndarray, bone_lengths: np.ndarray
) -> bpy.types.Object:
    """An Armature object whose bones' rest matrices are exactly `bone_matrices` (armature space),
    in the collection new objects go to."""
    data = bpy.data.armatures.new(name)
    armature = bpy.data.objects.new(name, data)
    new_objects_collection(context).objects.link(armature)
    previous_active = context.view_layer.objects.active
    context.view_layer.objects.active = armature
    bpy.ops.object.mode_set(mode="EDIT")
    try:
        edit_bones = []
        for bone_name, matrix, length in zip(bone_names, bone_matrices, bone_lengths):
            bone = data.edit_bones.new(bone_name)
            bone.head = (0.0, 0.0, 0.0)
            bone.tail = (0.0, float(length), 0.0)
            bone.matrix = Matrix(matrix.tolist())  # keeps the length, sets head, axis and roll
            edit_bones.append(bone)
        for bone, parent in zip(edit_bones, bone_parents):
            if parent >= 0:
                bone.parent = edit_bones[parent]
    finally:
        bpy.ops.object.mode_set(mode="OBJECT")
        context.view_layer.objects.active = previous_active
    data.display_type = "STICK"
    return armature


def new_mesh(name: str, vertices: np.ndarray, faces: np.ndarray, uv: np.ndarray | None = None,
             colors: np.ndarray | None = None) -> bpy.types.Mesh:
    """A triangle mesh; uv per vertex (V, 2) or per corner (F, 3, 2) (v = 0 at the image's
    bottom, Blender's convention), colors (V, 3) in [0, 1] as the point colour attribute "Col"."""
    faces = np.asarray(faces, dtype=np.int32)
    mesh = bpy.data.meshes.new(name)
    try:  # a mesh half built is removed, not left in the file
        mesh.vertices.add(len(vertices))
        mesh.vertices.foreach_set("co", np.asarray(vertices, dtype=np.float32).ravel())
        mesh.loops.add(faces.size)
        mesh.loops.foreach_set("vertex_index", faces.ravel())
        mesh.polygons.add(len(faces))
        mesh.polygons.foreach_set("loop_start", np.arange(0, faces.size, 3, dtype=np.int32))
        mesh.update(calc_edges=True)
        if uv is not None:
            uv = np.asarray(uv, np.float32)
            corners = uv[faces] if uv.ndim == 2 else uv  # loops follow the faces' corners
            mesh.uv_layers.new(name="UVMap").uv.foreach_set("vector", corners.reshape(-1))
        if colors is not None:
            rgba = np.concatenate([np.asarray(colors, np.float32), np.ones((len(colors), 1), np.float32)], axis=1)
            attribute = mesh.color_attributes.new("Col", "BYTE_COLOR", "POINT")
            attribute.data.foreach_set("color_srgb", rgba.ravel())  # the decoder's colours are sRGB values
            mesh.color_attributes.active_color = attribute
        # Last: validate drops what Blender refuses (a duplicated triangle in a scan) with its UVs
        # and colours; before them it left fewer corners than the arrays have.
        mesh.validate()
        mesh.shade_smooth()
    except BaseException:
        bpy.data.meshes.remove(mesh)
        raise
    return mesh


def add_armature_modifier(obj, armature) -> None:
    """Parent `obj` to `armature` (identity, so armature space is the object's space) and deform
    it by its vertex groups: one Armature modifier. Run again on an object moved or re-rigged
    since, it puts it back the same way, keeping the first Armature modifier's place among the
    user's other modifiers (a smooth after the pose stays after it)."""
    obj.parent = armature
    obj.matrix_parent_inverse.identity()
    obj.matrix_basis.identity()
    skinning = [m for m in obj.modifiers if m.type == "ARMATURE"]
    for extra in skinning[1:]:
        obj.modifiers.remove(extra)
    modifier = skinning[0] if skinning else obj.modifiers.new("Armature", "ARMATURE")
    modifier.object = armature
    modifier.show_viewport = modifier.show_render = True
    modifier.use_vertex_groups = True
    modifier.use_bone_envelopes = False
    modifier.vertex_group = ""
    modifier.use_deform_preserve_volume = modifier.use_multi_modifier = False


def link_beside(obj, beside) -> None:
    """Put a new part of an avatar in a collection of `beside` (the active collection may be
    another one by now, e.g. after a job ran): one in the active scene (an avatar linked into
    two scenes is in a collection of each), else that scene's own."""
    scene = bpy.context.scene
    in_scene = {scene.collection, *scene.collection.children_recursive}
    collection = next((c for c in beside.users_collection if c in in_scene), scene.collection)
    collection.objects.link(obj)


def new_body_mesh(name: str, vertices: np.ndarray, faces: np.ndarray, armature) -> bpy.types.Object:
    """A mesh child of `armature`, deformed by it through an Armature modifier, beside it."""
    body = bpy.data.objects.new(name, new_mesh(name, vertices, faces))
    link_beside(body, armature)
    add_armature_modifier(body, armature)
    return body


def set_skin_weights(body, bone_names, skin_indices: np.ndarray, skin_weights: np.ndarray) -> None:
    """One vertex group per bone holding its skinning weights (V, K) sparse slots; vertices with
    equal weights go in one call (quantised weights make this fast for big meshes)."""
    for bone, bone_name in enumerate(bone_names):
        group = body.vertex_groups.get(bone_name) or body.vertex_groups.new(name=bone_name)
        rows, slots = np.nonzero((skin_indices == bone) & (skin_weights > 0))
        if not len(rows):
            continue
        values, which = np.unique(skin_weights[rows, slots], return_inverse=True)
        order = np.argsort(which, kind="stable")
        for value, members in zip(values.tolist(), np.split(rows[order], np.cumsum(np.bincount(which))[:-1])):
            group.add(members.tolist(), value, "REPLACE")


def set_region_groups(body, regions: dict[str, np.ndarray]) -> None:
    """One vertex group (weight 1) per named region."""
    for region, vertices in regions.items():
        body.vertex_groups.new(name=REGION_PREFIX + region).add(vertices.tolist(), 1.0, "REPLACE")


def _sync_edit_mesh(body) -> None:
    """Selections and group assignments made in Edit Mode reach the mesh data only on sync."""
    if body.mode == "EDIT":
        body.update_from_editmode()


def vertex_group_members(body, group_name: str) -> np.ndarray:
    """Indices of the vertices in a vertex group with a weight above zero."""
    group = body.vertex_groups.get(group_name)
    if group is None:
        raise KeyError(f"'{body.name}' has no vertex group '{group_name}'")
    index = group.index
    _sync_edit_mesh(body)
    return np.array(
        [v.index for v in body.data.vertices if any(g.group == index and g.weight > 0 for g in v.groups)],
        dtype=np.int64,
    )


def selected_vertices(body) -> np.ndarray:
    """Indices of the body's selected vertices (Edit Mode selection included)."""
    _sync_edit_mesh(body)
    selected = np.zeros(len(body.data.vertices), dtype=bool)
    body.data.vertices.foreach_get("select", selected)
    return np.flatnonzero(selected)


def pose_bones(armature, bone_names) -> list:
    """The armature's pose bones of the body model's bone names, in order; a bone renamed or
    deleted is refused by name (the body model poses its bones by name)."""
    missing = [name for name in bone_names if name not in armature.pose.bones]
    if missing:
        more = f" (and {len(missing) - 1} more)" if len(missing) > 1 else ""
        raise ValueError(f"'{armature.name}' has no bone '{missing[0]}'{more}: the body model poses its bones by "
                         f"these names, so rename it back (Outliner or the Bone properties), or undo its deletion")
    return [armature.pose.bones[name] for name in bone_names]


def set_bone_poses(armature, bone_names, rotations: np.ndarray, root_translation=(0.0, 0.0, 0.0)) -> None:
    """Pose bones' rotations (J, 3, 3) in their rest frames (`matrix_basis`, BodyModel.pose's
    convention); the root bone (the first) takes `root_translation` in its rest frame, as
    BodyModel.pose does, the other bones' translations are cleared."""
    for j, (bone, rotation) in enumerate(zip(pose_bones(armature, bone_names), np.asarray(rotations, np.float64))):
        basis = np.eye(4)
        basis[:3, :3] = rotation
        if j == 0:
            basis[:3, 3] = root_translation
        bone.matrix_basis = Matrix(basis.tolist())


def skinning_transforms(armature, bone_names) -> np.ndarray:
    """(J, 4, 4) each bone's current posed @ inverse(rest) matrix in armature space: what the
    Armature modifier applies to the vertices of its group."""
    out = np.empty((len(bone_names), 4, 4))
    for j, bone in enumerate(pose_bones(armature, bone_names)):
        out[j] = np.array(bone.matrix @ bone.bone.matrix_local.inverted())
    return out


def evaluated_vertices(body, depsgraph) -> np.ndarray:
    """The body's vertices after its modifiers (the armature pose), in its own space, (M, 3)."""
    evaluated = body.evaluated_get(depsgraph)
    mesh = evaluated.to_mesh()
    try:
        coords = np.empty(len(mesh.vertices) * 3, dtype=np.float32)
        mesh.vertices.foreach_get("co", coords)
    finally:
        evaluated.to_mesh_clear()
    return coords.reshape(-1, 3).astype(np.float64)


# The codebook lives on the body mesh as point attributes, 16 floats per FLOAT4X4 attribute, so it
# is saved in the .blend, copied with the object and covered by undo.
CODEBOOK_PREFIX = "editable_humans_"
FLOATS_PER_ATTRIBUTE = 16


# Which decoders the features were made with (Checkpoint.decoder_fingerprint) is the name of a
# boolean point attribute beside them: Edit Mode's undo restores a mesh's attributes, names too,
# but not the mesh's or the object's properties, so the record goes back with the features.
MODEL_STAMP_PREFIX = f"{CODEBOOK_PREFIX}model_"


def write_model_stamp(body, fingerprint: str) -> None:
    """Record that the body's features were made with the decoders of this fingerprint."""
    _write_stamp(body, MODEL_STAMP_PREFIX, fingerprint)


def read_model_stamp(body) -> str:
    """The fingerprint of the decoders the body's features were made with; "" when unrecorded
    (Object Mode: in Edit Mode the mesh's attributes are the ones from before it)."""
    return _read_stamp(body, MODEL_STAMP_PREFIX)


# A digest of the features themselves, stamped the same way, so the panel can tell a surface
# extracted from other features (before a sample, fit, swap or refit) without reading them.
FEATURES_STAMP_PREFIX = f"{CODEBOOK_PREFIX}features_"
SURFACE_FEATURES = f"{CODEBOOK_PREFIX}extracted_from"  # the surface mesh's record of the features it shows


def features_digest(geometry: np.ndarray, texture: np.ndarray) -> str:
    import hashlib

    digest = hashlib.sha256()
    for codebook in (geometry, texture):
        digest.update(np.ascontiguousarray(codebook, dtype=np.float32).tobytes())
    return digest.hexdigest()[:16]


def write_features_stamp(body, geometry: np.ndarray, texture: np.ndarray) -> None:
    _write_stamp(body, FEATURES_STAMP_PREFIX, features_digest(geometry, texture))


def read_features_stamp(body) -> str:
    """The digest of the body's features when they were last written ("" for older files)."""
    return _read_stamp(body, FEATURES_STAMP_PREFIX)


def _write_stamp(body, prefix: str, value: str) -> None:
    attributes = body.data.attributes
    name = prefix + value
    for other in [a.name for a in attributes if a.name.startswith(prefix) and a.name != name]:
        attributes.remove(attributes[other])
    if attributes.get(name) is None:
        attributes.new(name, "BOOLEAN", "POINT")


def _read_stamp(body, prefix: str) -> str:
    names = [a.name for a in body.data.attributes if a.name.startswith(prefix)]
    return names[0][len(prefix):] if names else ""


def codebook_attribute_names(kind: str, features: int) -> list[str]:
    if features % FLOATS_PER_ATTRIBUTE:
        raise ValueError(f"codebook feature count {features} is not a multiple of {FLOATS_PER_ATTRIBUTE}")
    return [f"{CODEBOOK_PREFIX}{kind}_{i}" for i in range(features // FLOATS_PER_ATTRIBUTE)]


def check_topology(body, expected_vertices: int, expected_faces: np.ndarray) -> None:
    """Refuse a body mesh whose vertices or triangles are not the body model's (the codebook rows
    pair with the body model's vertices by index)."""
    count = len(body.data.vertices)
    if count != expected_vertices:
        raise ValueError(
            f"'{body.name}' has {count} vertices but its body model has {expected_vertices}: the avatar only "
            f"works on the unedited body mesh. Undo the mesh edit, or add a new avatar"
        )
    corners = np.empty(len(body.data.loops), dtype=np.int64)
    body.data.loops.foreach_get("vertex_index", corners)
    if corners.shape != (expected_faces.size,) or not np.array_equal(corners, expected_faces.ravel()):
        raise ValueError(
            f"'{body.name}' has the body model's vertex count but not its triangles (vertices sorted or faces "
            f"edited?): the avatar only works on the unedited body mesh. Undo the mesh edit, or add a new avatar"
        )


def write_codebook(body, kind: str, codebook: np.ndarray) -> None:
    """Store a (M, F) codebook ('geometry' or 'texture') on the body mesh, one row per vertex."""
    # Only the mesh is at hand here, not the body model, so a mismatch can be either side's fault.
    vertices = len(body.data.vertices)
    if len(codebook) != vertices:
        raise ValueError(f"the {kind} codebook has {len(codebook)} rows but '{body.name}' has {vertices} vertices: "
                         f"undo any edit of the mesh, or load a checkpoint made for this body model")
    attributes = body.data.attributes
    names = codebook_attribute_names(kind, codebook.shape[1])
    for name in [a.name for a in attributes if a.name.startswith(f"{CODEBOOK_PREFIX}{kind}_") and a.name not in names]:
        attributes.remove(attributes[name])  # a codebook of another width
    for i, name in enumerate(names):
        attribute = attributes.get(name) or attributes.new(name, "FLOAT4X4", "POINT")
        block = codebook[:, i * FLOATS_PER_ATTRIBUTE:(i + 1) * FLOATS_PER_ATTRIBUTE]
        attribute.data.foreach_set("value", np.ascontiguousarray(block, dtype=np.float32).ravel())
    body.data.update()


def _codebook_names(body, kind: str) -> list[str]:
    prefix = f"{CODEBOOK_PREFIX}{kind}_"
    return sorted((a.name for a in body.data.attributes if a.name.startswith(prefix)), key=lambda n: int(n[len(prefix):]))


def has_codebook(body, kind: str) -> bool:
    """Whether the body mesh stores a codebook of this kind (readable in Edit Mode too, where
    the attributes' values are not)."""
    return bool(_codebook_names(body, kind))


def read_codebook(body, kind: str) -> np.ndarray | None:
    """The (M, F) codebook of this kind stored on the body mesh, or None when it has none
    (Object Mode: in Edit Mode the mesh's attribute values are not readable)."""
    names = _codebook_names(body, kind)
    if not names:
        return None
    count = len(body.data.vertices)
    blocks = []
    for name in names:
        values = np.empty(count * FLOATS_PER_ATTRIBUTE, dtype=np.float32)
        body.data.attributes[name].data.foreach_get("value", values)
        blocks.append(values.reshape(count, FLOATS_PER_ATTRIBUTE))
    return np.concatenate(blocks, axis=1)


# Images: arrays are (H, W, C) with row 0 at the top (the engine's convention); Blender stores
# pixels bottom row first, RGBA.
def image_from_array(name: str, pixels: np.ndarray, float_buffer: bool = False,
                     fake_user: bool = False) -> bpy.types.Image:
    """A new packed image (saved inside the .blend) from (H, W, 3|4) values in [0, 1] or uint8
    0-255 (colour images: sRGB values in a byte image) or any floats (float_buffer, linear, not
    colour). `fake_user` keeps an image no material uses (paint views) in the saved file."""
    pixels = np.asarray(pixels)
    # uint8 scaled in float32 (a float64 copy of an 8192^2 texture alone is 1.6 GB)
    pixels = pixels.astype(np.float32) / 255 if pixels.dtype == np.uint8 else pixels.astype(np.float32, copy=False)
    height, width, channels = pixels.shape
    if channels == 3:
        pixels = np.concatenate([pixels, np.ones((height, width, 1), np.float32)], axis=2)
    image = bpy.data.images.new(name, width, height, alpha=True, float_buffer=float_buffer)
    if float_buffer:
        image.colorspace_settings.is_data = True  # positions, not colours: no view transform
    set_image_pixels(image, pixels)
    image.use_fake_user = fake_user
    image[MADE_HERE] = True
    image.pack()
    return image


def pack_pixels(image) -> None:
    """Keep an image's pixel buffer as its packed copy in the .blend. `pack()` packs the buffer of
    an image with changes, but re-reads the file of one without: an image made here has none, so
    its packed copy was dropped (a view an undo had left with paint in a clean buffer)."""
    if not image.is_dirty:
        set_image_pixels(image, image_to_array(image))  # the same pixels, now a change to pack
    image.pack()


def image_to_array(image) -> np.ndarray:
    """(H, W, 4) float32 pixels, row 0 at the top."""
    width, height = image.size
    if width == 0 or height == 0:
        raise ValueError(f"image '{image.name}' has no pixels (missing file?)")
    values = np.empty(width * height * 4, dtype=np.float32)
    image.pixels.foreach_get(values)
    return values.reshape(height, width, 4)[::-1].copy()


def set_image_pixels(image, pixels: np.ndarray) -> None:
    """Replace an image's pixels with (H, W, 4) values, row 0 at the top (image_to_array's inverse)."""
    image.pixels.foreach_set(np.ascontiguousarray(np.asarray(pixels, np.float32)[::-1]).ravel())


def camera_in_space(camera, space, render, resolution: int) -> tuple[np.ndarray, np.ndarray, float]:
    """A Blender camera as the engine's pinhole camera in the local space of `space` (the
    armature): origin (3,), rotation (3, 3) rows right/up/forward, focal length in pixels of a
    square `resolution` image that spans the longer side of the camera's frame for the scene's
    `render` settings (the frame centred in it). The frame follows data.sensor_fit as Blender
    does: HORIZONTAL fits the sensor width to the frame's width, VERTICAL the sensor height to its
    height, AUTO the sensor width to the longer side."""
    if camera.type != "CAMERA":  # any object can be the scene camera (Ctrl+Numpad0)
        raise ValueError(f"the scene camera '{camera.name}' is not a camera (its type is {camera.type.title()}): make "
                         f"a camera the active one (select it, Ctrl+Numpad0) for paint views")
    placed = np.array(camera.matrix_world)
    placed[:3, :3] /= np.linalg.norm(placed[:3, :3], axis=0)  # Blender renders through a scaled camera unscaled
    matrix = np.linalg.inv(np.array(space.matrix_world)) @ placed
    axes = matrix[:3, :3] / np.linalg.norm(matrix[:3, :3], axis=0)
    if np.abs(axes.T @ axes - np.eye(3)).max() > 1e-5:  # the engine's pinhole camera needs square axes
        raise ValueError(f"'{space.name}' is scaled unevenly (scale {tuple(round(v, 4) for v in space.scale)}) or "
                         f"sheared by a parent, so the camera seen from the avatar is no pinhole camera: give it the "
                         f"same scale on every axis for Active Camera views (or render Front/Back/Sides)")
    rotation = np.stack([axes[:, 0], axes[:, 1], -axes[:, 2]])  # Blender cameras look down -Z
    data = camera.data
    if data.type != "PERSP":
        raise ValueError(f"camera '{camera.name}' is {data.type.lower()}: paint views need a perspective camera")
    if data.shift_x or data.shift_y:  # the engine's pinhole camera looks through the image centre
        raise ValueError(f"camera '{camera.name}' has a lens shift ({data.shift_x:g}, {data.shift_y:g}): set Shift X "
                         f"and Y to 0 for paint views")
    width = render.resolution_x * render.pixel_aspect_x  # the frame's shape, in square units
    height = render.resolution_y * render.pixel_aspect_y
    if data.sensor_fit == "HORIZONTAL":
        sensor, fitted_side = data.sensor_width, width
    elif data.sensor_fit == "VERTICAL":
        sensor, fitted_side = data.sensor_height, height
    else:  # AUTO
        sensor, fitted_side = data.sensor_width, max(width, height)
    focal = data.lens / sensor * fitted_side / max(width, height) * resolution
    return matrix[:3, 3], rotation, float(focal)


def surface_material(name: str, image=None) -> bpy.types.Material:
    """A Principled material coloured by `image` through the UV map, or by the "Col" colour
    attribute (vertex colours) without one; both export through glTF."""
    material = bpy.data.materials.new(name)
    material[MADE_HERE] = True
    if material.node_tree is None:  # Blender < 5 makes materials without nodes
        material.use_nodes = True
    nodes, links = material.node_tree.nodes, material.node_tree.links
    shader = nodes.get("Principled BSDF")
    shader.inputs["Roughness"].default_value = 0.8
    if image is not None:
        source = nodes.new("ShaderNodeTexImage")
        source.image = image
    else:
        source = nodes.new("ShaderNodeVertexColor")
        source.layer_name = "Col"
    source.location = (-400, 200)
    links.new(source.outputs["Color"], shader.inputs["Base Color"])
    return material
