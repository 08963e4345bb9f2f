"""Writes the meshes the scenes and the scene reference's examples use (binary STL, in metres,
centred on the origin; run from this folder: `python make_meshes.py`, needs trimesh):

- plate.stl: a 0.1 x 0.1 x 0.004 m plate (12 triangles), the reference's examples.
- silo_floor.stl: silo.toml's floor, a washer 4 mm thick of outer radius 40 mm with the circular
  orifice of diameter 30 mm (6 grain diameters) at its centre (64 sections).
- silo_wall.stl: silo.toml's wall, a tube of inner radius 40 mm, 2 mm thick, 0.2 m high.
- silo_gate.stl: the plate under the orifice that slides away to open it (0.1 x 0.1 x 0.002 m).
- drum.stl: drum.toml's drum, a tube of inner radius 50 mm, 3 mm thick, 40 mm long (axis z; the
  scene turns it to y), 128 sections.
"""

import trimesh

trimesh.creation.box(extents=(0.1, 0.1, 0.004)).export("plate.stl")
trimesh.creation.annulus(r_min=0.015, r_max=0.04, height=0.004, sections=64).export("silo_floor.stl")
trimesh.creation.annulus(r_min=0.04, r_max=0.042, height=0.2, sections=64).export("silo_wall.stl")
trimesh.creation.box(extents=(0.1, 0.1, 0.002)).export("silo_gate.stl")
trimesh.creation.annulus(r_min=0.05, r_max=0.053, height=0.04, sections=128).export("drum.stl")
