"""Edits an artist makes to a body mesh that the extension must notice."""


def delete_first_vertex(mesh) -> None:
    """Delete vertex 0 of a Mesh datablock (Object Mode), with the faces around it."""
    import bmesh

    edited = bmesh.new()
    edited.from_mesh(mesh)
    edited.verts.ensure_lookup_table()
    bmesh.ops.delete(edited, geom=[edited.verts[0]], context="VERTS")
    edited.to_mesh(mesh)
    edited.free()
