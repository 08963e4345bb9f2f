"""meshes.xdmf: the mesh walls of a run for ParaView, beside traj.xdmf (open both).

One temporal collection over traj.h5's /meshes group: per frame a Triangle topology on
/meshes/triangles, the frame's vertices (/meshes/points/value, a HyperSlab, for moving meshes;
the one /meshes/points dataset for static ones) and the cell attribute "mesh" (which mesh a
triangle belongs to, in domain.meshes order). Rewritten with traj.xdmf after every frame.
"""

from __future__ import annotations

import os
from pathlib import Path

import h5py

from .xdmf import _hyperslab


def write_mesh_xdmf(xdmf_path: str | Path, h5: h5py.File, h5name: str = "traj.h5"):
    g = h5["meshes"]
    tri, mesh = g["triangles"], g["mesh"]
    times = h5["particles/all/position/time"][()]
    moving = isinstance(g["points"], h5py.Group)
    n_vertices = (g["points/value"] if moving else g["points"]).shape[-2]
    out = ['<?xml version="1.0" ?>\n', '<Xdmf Version="3.0">\n', "  <Domain>\n",
           '    <Grid Name="meshes" GridType="Collection" CollectionType="Temporal">\n']
    for k in range(len(times)):
        out.append(f'      <Grid Name="meshes_{k}" GridType="Uniform">\n')
        out.append(f'        <Time Value="{float(times[k])!r}"/>\n')
        out.append(f'        <Topology TopologyType="Triangle" NumberOfElements="{tri.shape[0]}">\n')
        out.append(f'          <DataItem Dimensions="{tri.shape[0]} 3" NumberType="Int" Precision="4" '
                   f'Format="HDF">{h5name}:{tri.name}</DataItem>\n')
        out.append("        </Topology>\n")
        out.append('        <Geometry GeometryType="XYZ">\n')
        if moving:
            out.append(_hyperslab(h5name, g["points/value"], k, n_vertices, "          "))
        else:
            out.append(f'          <DataItem Dimensions="{n_vertices} 3" NumberType="Float" Precision="8" '
                       f'Format="HDF">{h5name}:{g["points"].name}</DataItem>\n')
        out.append("        </Geometry>\n")
        out.append('        <Attribute Name="mesh" AttributeType="Scalar" Center="Cell">\n')
        out.append(f'          <DataItem Dimensions="{mesh.shape[0]}" NumberType="Int" Precision="4" '
                   f'Format="HDF">{h5name}:{mesh.name}</DataItem>\n')
        out.append("        </Attribute>\n")
        out.append("      </Grid>\n")
    out += ["    </Grid>\n", "  </Domain>\n", "</Xdmf>\n"]
    path = Path(xdmf_path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("".join(out))
    os.replace(tmp, path)
