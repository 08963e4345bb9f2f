"""traj.xdmf: an XDMF 3 temporal collection over traj.h5, so ParaView opens the trajectory.

One Grid per frame: Polyvertex topology, XYZ geometry and the velocity / radius / id attributes
(plus angular_velocity and material when present), each a HyperSlab DataItem selecting that frame's rows
of the /particles/all/<element>/value dataset (with a varying particle count, only the
frame's first observables/particle_count rows: its particles; a frame without particles has an
empty inline geometry). The file is rewritten (to a temporary name,
then renamed) after every frame, so it always describes exactly the frames traj.h5 holds; so is
the ParaView state beside it (traj.pvsm, paraview.py) that shows them.
"""

from __future__ import annotations

import os
from pathlib import Path
from xml.sax.saxutils import quoteattr

import h5py

from .paraview import write_state

NUMBER_TYPES = {"f": "Float", "i": "Int", "u": "UInt"}


def _hyperslab(h5name: str, dataset: h5py.Dataset, frame: int, n: int, indent: str) -> str:
    """Rows [0, n) of frame `frame` of `dataset`."""
    frames, _, *rest = dataset.shape
    trailing = " ".join(str(x) for x in rest)
    one = f"{n} {trailing}".strip()
    full = " ".join(str(x) for x in dataset.shape)
    start = " ".join(["0"] * len(dataset.shape))
    start = f"{frame}" + start[1:]
    stride = " ".join(["1"] * len(dataset.shape))
    count = f"1 {one}"
    kind = NUMBER_TYPES[dataset.dtype.kind]
    return (
        f'{indent}<DataItem ItemType="HyperSlab" Dimensions="{one}" Type="HyperSlab">\n'
        f'{indent}  <DataItem Dimensions="3 {len(dataset.shape)}" Format="XML">{start} {stride} {count}</DataItem>\n'
        f'{indent}  <DataItem Dimensions="{full}" NumberType="{kind}" Precision="{dataset.dtype.itemsize}" '
        f'Format="HDF">{h5name}:{dataset.name}</DataItem>\n'
        f"{indent}</DataItem>\n"
    )


def write_xdmf(xdmf_path: str | Path, h5: h5py.File, h5name: str = "traj.h5"):
    """Describe every frame of the open traj.h5 `h5` (its current shapes) in xdmf_path, and
    write the ParaView state over it (xdmf_path with the suffix .pvsm)."""
    part = h5["particles/all"]
    position = part["position/value"]
    times = part["position/time"][()]
    frames = position.shape[0]
    counts = (h5["observables/particle_count/value"][()] if "observables/particle_count" in h5
              else [position.shape[1]] * frames)
    attrs = [name for name in ("velocity", "angular_velocity", "radius", "id", "material") if name in part]
    out = ['<?xml version="1.0" ?>\n', '<Xdmf Version="3.0">\n', "  <Domain>\n",
           '    <Grid Name="trajectory" GridType="Collection" CollectionType="Temporal">\n']
    for k in range(frames):
        n = int(counts[k])
        out.append(f'      <Grid Name="frame_{k}" GridType="Uniform">\n')
        out.append(f'        <Time Value="{float(times[k])!r}"/>\n')
        out.append(f'        <Topology TopologyType="Polyvertex" NumberOfElements="{n}" NodesPerElement="1"/>\n')
        out.append('        <Geometry GeometryType="XYZ">\n')
        if not n:  # no particles yet (a pour's first frame): an empty inline item, which ParaView
            # reads quietly (an empty hyperslab makes it print allocation errors)
            out.append('          <DataItem Dimensions="0 3" NumberType="Float" Precision="8" Format="XML"></DataItem>\n')
            out.append("        </Geometry>\n      </Grid>\n")
            continue
        out.append(_hyperslab(h5name, position, k, n, "          "))
        out.append("        </Geometry>\n")
        for name in attrs:
            d = part[name]["value"]
            kind = "Vector" if d.ndim == 3 else "Scalar"
            out.append(f'        <Attribute Name={quoteattr(name)} AttributeType="{kind}" Center="Node">\n')
            out.append(_hyperslab(h5name, d, k, n, "          "))
            out.append("        </Attribute>\n")
        out.append("      </Grid>\n")
    out += ["    </Grid>\n", "  </Domain>\n", "</Xdmf>\n"]
    path = Path(xdmf_path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("".join(out))
    os.replace(tmp, path)
    write_state(path.with_suffix(".pvsm"), path, h5)
