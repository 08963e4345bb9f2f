"""traj.pvsm: a ParaView state (server-manager XML) that opens traj.xdmf ready to look at.

File > Load State shows the particles as spheres of their own radius (Point Gaussian, "Sphere"
shader, scaled by the radius array with no transfer function, so a sphere of radius r is drawn
with radius r in data units), coloured by |velocity|, inside a wireframe of the domain box, with
the camera on the box and the time steps of the trajectory on the animation toolbar.

The state lists only the proxies and the properties it sets; ParaView gives every other
property its default when it loads it. Proxy and property names are those of ParaView 5.11's
server-manager XML (checked by loading the file with pvpython in tests/test_render.py).
The reader's file name is absolute; a moved run folder loads with the dialog's "Search files
under specified directory" set to the folder of the state file (pvpython: LoadState(...,
data_directory=folder)).
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np

PARAVIEW_VERSION = "5.11.0"  # the state format written (read by 5.11 and later)
IDS = {"reader": 100, "box": 110, "particles": 200, "outline": 210, "lut": 300, "opacity": 301,
       "view": 400, "layout": 500, "timekeeper": 600, "scene": 610}
CLIENT, DATA, ALL = 16, 1, 21  # the `servers` masks ParaView writes for these proxies
VIEW_DIRECTION = (0.55, -1.0, 0.45)  # camera from the front-right, above: x to the right, z up
COOL_TO_WARM = (0.231373, 0.298039, 0.752941, 0.865003, 0.865003, 0.865003, 0.705882, 0.0156863, 0.14902)


def _prop(owner: int, name: str, values=None, proxies=None) -> str:
    """One <Property>: element values (numbers or strings) or references to proxies."""
    items = []
    if values is not None:
        items = [f'<Element index="{i}" value={quoteattr(_text(v))}/>' for i, v in enumerate(values)]
    if proxies is not None:
        items = [f'<Proxy value="{p}"/>' for p in proxies]
    body = "".join(f"\n        {x}" for x in items)
    return (f'      <Property name="{name}" id="{owner}.{name}" number_of_elements="{len(items)}">'
            f"{body}\n      </Property>\n")


def _text(v) -> str:
    if isinstance(v, (float, np.floating)):
        return repr(float(v))
    return str(v)


def _proxy(group: str, kind: str, pid: int, servers: int, props: list[str], extra: str = "") -> str:
    head = f'    <Proxy group="{group}" type="{kind}" id="{pid}" servers="{servers}">\n'
    return f'{head}{"".join(props)}{extra}    </Proxy>\n'


def _collections(items: dict[str, list[tuple[int, str]]]) -> str:
    out = []
    for name, members in items.items():
        out.append(f'    <ProxyCollection name="{name}">\n')
        out += [f'      <Item id="{pid}" name={quoteattr(label)}/>\n' for pid, label in members]
        out.append("    </ProxyCollection>\n")
    return "".join(out)


def state_xml(xdmf_path: str | Path, lower, upper, times, arrays: list[str], max_speed: float) -> str:
    """The state document for the trajectory index `xdmf_path` of a box [lower, upper]."""
    lower, upper = np.asarray(lower, np.float64), np.asarray(upper, np.float64)
    centre, edges = 0.5 * (lower + upper), upper - lower
    diagonal = float(np.linalg.norm(edges))
    direction = np.asarray(VIEW_DIRECTION) / np.linalg.norm(VIEW_DIRECTION)
    # far enough that the box's bounding sphere fits the default 30-degree view angle
    distance = 0.5 * diagonal / math.tan(math.radians(15.0)) * 1.1
    camera = centre + direction * distance
    times = [float(t) for t in times]
    top = max(float(max_speed), 1e-12)  # ParaView needs a non-empty range; it grows it every step
    rgb = [0.0, *COOL_TO_WARM[0:3], 0.5 * top, *COOL_TO_WARM[3:6], top, *COOL_TO_WARM[6:9]]
    i = IDS
    xdmf = str(Path(xdmf_path).resolve())
    status = [x for name in arrays for x in (name, 1)]
    proxies = [
        _proxy("sources", "XdmfReader", i["reader"], DATA, [
            _prop(i["reader"], "FileNames", [xdmf]),
            _prop(i["reader"], "FileNameInfo", [xdmf]),
            _prop(i["reader"], "PointArrayStatus", status),
            _prop(i["reader"], "TimestepValues", times),
        ]),
        _proxy("sources", "CubeSource", i["box"], ALL, [
            _prop(i["box"], "Center", centre),
            _prop(i["box"], "XLength", [edges[0]]),
            _prop(i["box"], "YLength", [edges[1]]),
            _prop(i["box"], "ZLength", [edges[2]]),
        ]),
        _proxy("lookup_tables", "PVLookupTable", i["lut"], ALL, [
            _prop(i["lut"], "RGBPoints", rgb),
            _prop(i["lut"], "ColorSpace", [3]),  # diverging (cool to warm)
            _prop(i["lut"], "VectorMode", [0]),  # magnitude
            _prop(i["lut"], "AutomaticRescaleRangeMode", [1]),  # grow and update every time step
            _prop(i["lut"], "ScalarRangeInitialized", [1]),
            _prop(i["lut"], "ScalarOpacityFunction", proxies=[i["opacity"]]),
        ]),
        _proxy("piecewise_functions", "PiecewiseFunction", i["opacity"], ALL, [
            _prop(i["opacity"], "Points", [0.0, 0.0, 0.5, 0.0, top, 1.0, 0.5, 0.0]),
            _prop(i["opacity"], "ScalarRangeInitialized", [1]),
        ]),
        _proxy("representations", "UnstructuredGridRepresentation", i["particles"], ALL, [
            _prop(i["particles"], "Input", proxies=[i["reader"]]),
            _prop(i["particles"], "Representation", ["Point Gaussian"]),
            _prop(i["particles"], "ShaderPreset", [1]),  # sphere
            _prop(i["particles"], "ScaleByArray", [1]),
            _prop(i["particles"], "SetScaleArray", ["", "", "", "0", "radius"]),
            _prop(i["particles"], "UseScaleFunction", [0]),  # the radius array as it is, in metres
            _prop(i["particles"], "GaussianRadius", [1.0]),
            _prop(i["particles"], "ColorArrayName", ["", "", "", "0", "velocity"]),
            _prop(i["particles"], "LookupTable", proxies=[i["lut"]]),
            _prop(i["particles"], "Visibility", [1]),
        ]),
        _proxy("representations", "GeometryRepresentation", i["outline"], ALL, [
            _prop(i["outline"], "Input", proxies=[i["box"]]),
            _prop(i["outline"], "Representation", ["Outline"]),
            _prop(i["outline"], "Visibility", [1]),
        ]),
        _proxy("views", "RenderView", i["view"], ALL, [
            _prop(i["view"], "Representations", proxies=[i["particles"], i["outline"]]),
            _prop(i["view"], "CameraPosition", camera),
            _prop(i["view"], "CameraFocalPoint", centre),
            _prop(i["view"], "CameraViewUp", [0.0, 0.0, 1.0]),
            _prop(i["view"], "CameraParallelScale", [0.5 * diagonal]),
            _prop(i["view"], "CenterOfRotation", centre),
        ]),
        _proxy("misc", "ViewLayout", i["layout"], 20, [],
               f'      <Layout number_of_elements="1">\n        <Item direction="0" fraction="0.5" '
               f'view="{i["view"]}"/>\n      </Layout>\n'),
        _proxy("misc", "TimeKeeper", i["timekeeper"], CLIENT, [
            _prop(i["timekeeper"], "TimeSources", proxies=[i["reader"]]),
            _prop(i["timekeeper"], "Views", proxies=[i["view"]]),
            _prop(i["timekeeper"], "TimestepValues", times),
            _prop(i["timekeeper"], "Time", times[:1] or [0.0]),
        ]),
        _proxy("animation", "AnimationScene", i["scene"], CLIENT, [
            _prop(i["scene"], "TimeKeeper", proxies=[i["timekeeper"]]),
            _prop(i["scene"], "ViewModules", proxies=[i["view"]]),
            _prop(i["scene"], "PlayMode", [2]),  # snap to time steps: one animation frame per traj frame
            _prop(i["scene"], "StartTime", [times[0] if times else 0.0]),
            _prop(i["scene"], "EndTime", [times[-1] if times else 0.0]),
        ]),
    ]
    collections = _collections({
        "sources": [(i["reader"], "traj.xdmf"), (i["box"], "domain")],
        "representations": [(i["particles"], "particles"), (i["outline"], "domain outline")],
        "lookup_tables": [(i["lut"], "velocity.PVLookupTable")],
        "piecewise_functions": [(i["opacity"], "velocity.PiecewiseFunction")],
        "views": [(i["view"], "RenderView1")],
        "layouts": [(i["layout"], "Layout #1")],
        "timekeeper": [(i["timekeeper"], "TimeKeeper1")],
        "animation": [(i["scene"], "AnimationScene1")],
    })
    return ('<?xml version="1.0"?>\n<ParaView>\n'
            f'  <ServerManagerState version="{PARAVIEW_VERSION}">\n{"".join(proxies)}{collections}'
            "  </ServerManagerState>\n</ParaView>\n")


def write_state(pvsm_path: str | Path, xdmf_path: str | Path, h5) -> None:
    """Write the state for the open traj.h5 `h5` (its current frames) beside its XDMF index."""
    part = h5["particles/all"]
    lower = h5["parameters/domain_lower"][()]
    upper = h5["parameters/domain_upper"][()]
    times = part["position/time"][()]
    arrays = [name for name in ("velocity", "angular_velocity", "radius", "id") if name in part]
    speed = h5["observables/max_speed/value"] if "observables/max_speed" in h5 else None
    max_speed = float(speed[()].max()) if speed is not None and speed.shape[0] else 0.0
    path = Path(pvsm_path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(state_xml(xdmf_path, lower, upper, times, arrays, max_speed))
    os.replace(tmp, path)
