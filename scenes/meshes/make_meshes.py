"""Writes the meshes the scenes and the scene reference's examples use (run from this folder):
plate.stl, a 0.1 x 0.1 x 0.004 m plate centred on the origin (12 triangles, binary STL)."""

import trimesh

trimesh.creation.box(extents=(0.1, 0.1, 0.004)).export("plate.stl")
