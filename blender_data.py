"""Every conversion between Blender data and numpy arrays lives here (the engine in core/ never
sees bpy). Coordinates are the armature's own space: the body mesh is parented to the armature
with an identity transform, so armature space == the body model's space (Z up, metres)."""
from __future__ import annotations

import bpy
import numpy as np
from mathutils import Matrix

REGION_PREFIX = "region_"  # region vertex groups; bone groups carry the bare bone name


def new_armature(
    context, name: str, bone_names, bone_parents, bone_matrices: np.ndarray, bone_lengths: np.ndarray
) -> bpy.types.Object:
    """An Armature object whose bones' rest matrices are exactly `bone_matrices` (armature space)."""
    data = bpy.data.armatures.new(name)
    armature = bpy.data.objects.new(name, data)
    context.collection.objects.link(armature)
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


def new_body_mesh(context, name: str, vertices: np.ndarray, faces: np.ndarray, armature) -> bpy.types.Object:
    """A mesh child of `armature`, deformed by it through an Armature modifier."""
    mesh = bpy.data.meshes.new(name)
    mesh.vertices.add(len(vertices))
    mesh.vertices.foreach_set("co", np.asarray(vertices, dtype=np.float32).ravel())
    mesh.loops.add(faces.size)
    mesh.loops.foreach_set("vertex_index", np.asarray(faces, dtype=np.int32).ravel())
    mesh.polygons.add(len(faces))
    mesh.polygons.foreach_set("loop_start", np.arange(0, faces.size, 3, dtype=np.int32))
    mesh.update(calc_edges=True)
    mesh.validate()
    mesh.shade_smooth()
    body = bpy.data.objects.new(name, mesh)
    context.collection.objects.link(body)
    body.parent = armature
    modifier = body.modifiers.new("Armature", "ARMATURE")
    modifier.object = armature
    modifier.use_vertex_groups = True
    modifier.use_bone_envelopes = False
    return body


def set_skin_weights(body, bone_names, skin_indices: np.ndarray, skin_weights: np.ndarray) -> None:
    """One vertex group per bone holding its skinning weights."""
    for bone, bone_name in enumerate(bone_names):
        group = body.vertex_groups.new(name=bone_name)
        rows, slots = np.nonzero((skin_indices == bone) & (skin_weights > 0))
        for vertex, weight in zip(rows.tolist(), skin_weights[rows, slots].tolist()):
            group.add([vertex], weight, "REPLACE")


def set_region_groups(body, regions: dict[str, np.ndarray]) -> None:
    """One vertex group (weight 1) per named region."""
    for region, vertices in regions.items():
        body.vertex_groups.new(name=REGION_PREFIX + region).add(vertices.tolist(), 1.0, "REPLACE")


def vertex_group_members(body, group_name: str) -> np.ndarray:
    """Indices of the vertices in a vertex group with a weight above zero."""
    group = body.vertex_groups.get(group_name)
    if group is None:
        raise KeyError(f"'{body.name}' has no vertex group '{group_name}'")
    index = group.index
    return np.array(
        [v.index for v in body.data.vertices if any(g.group == index and g.weight > 0 for g in v.groups)],
        dtype=np.int64,
    )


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


def local_bone_poses(armature, bone_names) -> tuple[np.ndarray, np.ndarray]:
    """Each pose bone's rotation (J, 3, 3) and translation (J, 3) in its rest frame
    (`PoseBone.matrix_basis`), in the body model's bone order."""
    rotations = np.empty((len(bone_names), 3, 3))
    translations = np.empty((len(bone_names), 3))
    for j, name in enumerate(bone_names):
        basis = np.array(armature.pose.bones[name].matrix_basis)
        rotations[j] = basis[:3, :3]
        translations[j] = basis[:3, 3]
    return rotations, translations


# The codebook lives on the body mesh as point attributes, 16 floats per FLOAT4X4 attribute, so it
# is saved in the .blend, copied with the object and covered by undo.
CODEBOOK_PREFIX = "editable_humans_"
FLOATS_PER_ATTRIBUTE = 16


def codebook_attribute_names(kind: str, features: int) -> list[str]:
    if features % FLOATS_PER_ATTRIBUTE:
        raise ValueError(f"codebook feature count {features} is not a multiple of {FLOATS_PER_ATTRIBUTE}")
    return [f"{CODEBOOK_PREFIX}{kind}_{i}" for i in range(features // FLOATS_PER_ATTRIBUTE)]


def check_vertex_count(body, expected: int) -> None:
    count = len(body.data.vertices)
    if count != expected:
        raise ValueError(
            f"'{body.name}' has {count} vertices but its body model has {expected}: the avatar only "
            f"works on the unedited body mesh. Undo the mesh edit, or add a new avatar"
        )


def write_codebook(body, kind: str, codebook: np.ndarray) -> None:
    """Store a (M, F) codebook ('geometry' or 'texture') on the body mesh."""
    check_vertex_count(body, len(codebook))
    attributes = body.data.attributes
    names = codebook_attribute_names(kind, codebook.shape[1])
    for name in [a.name for a in attributes if a.name.startswith(f"{CODEBOOK_PREFIX}{kind}_") and a.name not in names]:
        attributes.remove(attributes[name])  # a codebook of another width
    for i, name in enumerate(names):
        attribute = attributes.get(name) or attributes.new(name, "FLOAT4X4", "POINT")
        block = codebook[:, i * FLOATS_PER_ATTRIBUTE:(i + 1) * FLOATS_PER_ATTRIBUTE]
        attribute.data.foreach_set("value", np.ascontiguousarray(block, dtype=np.float32).ravel())
    body.data.update()


def read_codebook(body, kind: str) -> np.ndarray | None:
    """The (M, F) codebook of this kind stored on the body mesh, or None when it has none."""
    prefix = f"{CODEBOOK_PREFIX}{kind}_"
    names = sorted((a.name for a in body.data.attributes if a.name.startswith(prefix)),
                   key=lambda n: int(n[len(prefix):]))
    if not names:
        return None
    count = len(body.data.vertices)
    blocks = []
    for name in names:
        values = np.empty(count * FLOATS_PER_ATTRIBUTE, dtype=np.float32)
        body.data.attributes[name].data.foreach_get("value", values)
        blocks.append(values.reshape(count, FLOATS_PER_ATTRIBUTE))
    return np.concatenate(blocks, axis=1)
