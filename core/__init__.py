"""Editable Humans engine: numpy/torch in, numpy/torch out. Never imports bpy."""
