"""`dem-warp render` pictures and the ParaView state, measured on the images and files they make.

The run folders here are written with TrajectoryWriter + write_xdmf from hand-made frames (no
engine), so every expected size follows from the geometry placed in them.
"""

import shutil
import subprocess
import xml.etree.ElementTree as ET

import numpy as np
import pytest

pytest.importorskip("matplotlib")
from PIL import Image  # noqa: E402  (matplotlib depends on Pillow)

from dem_warp.cli import main  # noqa: E402
from dem_warp.io import TrajectoryWriter, write_xdmf  # noqa: E402
from dem_warp.report import _Canvas, parse_frames, parse_slice, render  # noqa: E402
from dem_warp.scene import Scene  # noqa: E402

BIG, SMALL = 0.04, 0.02
LOWER, UPPER = np.array([0.0, 0.0, 0.0]), np.array([0.4, 0.1, 0.3])
AT_REST = (68, 1, 84)  # viridis at the bottom of the range: every sphere here is at rest


def make_run(folder, frames=1, moving=False):
    """A lone big sphere at x = 0.1 and a small one at x = 0.3, both on y = z = mid-box."""
    scene = Scene.from_dict({
        "domain": {"lower": LOWER.tolist(), "upper": UPPER.tolist()},
        "material": {"model": "hooke", "density": 2000, "stiffness": 1000},
        "particles": [{"kind": "list", "radius": [BIG, SMALL],
                       "positions": [[0.1, 0.05, 0.15], [0.3, 0.05, 0.15]]}],
    })
    folder.mkdir(parents=True, exist_ok=True)
    w = TrajectoryWriter(folder / "traj.h5", scene, n_devices=1, rotation=False, version="test")
    for k in range(frames):
        x = np.array([[0.1, 0.05, 0.15], [0.3, 0.05, 0.15]])
        if moving:
            x[:, 2] += 0.02 * k  # both rise 2 cm a frame
        frame = {"id": np.arange(2, dtype=np.int32), "position": x, "radius": np.array([BIG, SMALL], np.float32),
                 "velocity": np.zeros((2, 3), np.float32)}
        w.write_frame(10 * k, 0.1 * k, frame, [2], {"max_overlap_ratio": 0.0})
        write_xdmf(folder / "traj.xdmf", w.file)
    w.close()
    return folder


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    return make_run(tmp_path_factory.mktemp("render") / "lone", frames=3, moving=True)


def pane_box(image: np.ndarray):
    """(first row, last row, first column, last column) of the grey pane behind the particles."""
    r, g, b = image[..., 0], image[..., 1], image[..., 2]
    light = (r == g) & (g == b) & (r > 200) & (r < 255)
    pane = np.bincount(image[..., 0][light]).argmax()  # each axis's pane has its own light grey
    grey = (image == pane).all(axis=-1)
    rows, cols = np.nonzero(grey.sum(axis=1) > 20)[0], np.nonzero(grey.sum(axis=0) > 20)[0]
    return rows[0], rows[-1], cols[0], cols[-1]


def sphere_pixels(image: np.ndarray) -> np.ndarray:
    """Mask of the pixels inside the pane drawn in the at-rest colour (within antialiasing's
    blend); the colour bar, outside the pane, has that colour too."""
    mask = np.all(np.abs(image.astype(int) - AT_REST) <= 6, axis=-1)
    r0, r1, c0, c1 = pane_box(image)
    inside = np.zeros_like(mask)
    inside[r0:r1 + 1, c0:c1 + 1] = True
    return mask & inside


def blobs_by_half(mask: np.ndarray, split_col: int):
    """(pixel count, bounding-box width) of the sphere pixels left and right of split_col."""
    out = []
    for part in (mask[:, :split_col], mask[:, split_col:]):
        cols = np.nonzero(part.any(axis=0))[0]
        out.append((int(part.sum()), int(cols[-1] - cols[0] + 1) if len(cols) else 0))
    return out


def test_marker_size_is_the_radius_in_data_units(run, tmp_path):
    """Face-on (a slice along y holding both spheres): the big sphere's disc has 4x the small
    one's pixel area (radius ratio 2), and its width is 2 r / Lx of the box face's width, the
    face being the light grey pane behind them. Tolerance 6 %: a disc edge blends over ~1 pixel of a
    ~40 pixel diameter (area ~2 / 20 per side), and the pane's border lines take a pixel or two."""
    out = render(run, 0, tmp_path / "face.png", cut="y=0.0:0.1")
    image = np.asarray(Image.open(out).convert("RGB"))
    mask = sphere_pixels(image)
    _, _, c0, c1 = pane_box(image)
    face_px = c1 - c0 + 1
    middle = (c0 + c1) // 2  # x = 0.2: between the spheres
    (big_area, big_width), (small_area, small_width) = blobs_by_half(mask, middle)
    assert small_area > 100  # both spheres are there, the small one over ~12 pixels across
    assert big_area / small_area == pytest.approx((BIG / SMALL) ** 2, rel=0.06)
    assert big_width / face_px == pytest.approx(2 * BIG / (UPPER[0] - LOWER[0]), rel=0.06)
    assert small_width / face_px == pytest.approx(2 * SMALL / (UPPER[0] - LOWER[0]), rel=0.1)  # fewer pixels


def test_slice_keeps_only_spheres_reaching_into_it(run, tmp_path):
    """x in [0.25, 0.4] reaches the small sphere (centre 0.3) only; x in [0.13, 0.2] reaches the
    big one (its surface at 0.14) only: the other sphere leaves no pixel."""
    split = None
    for cut, keeps_big in (("x=0.25:0.4", False), ("x=0.13:0.2", True)):
        image = np.asarray(Image.open(render(run, 0, tmp_path / "cut.png", cut=cut)).convert("RGB"))
        mask = sphere_pixels(image)
        assert mask.sum() > 50
        rows, cols = np.nonzero(mask)
        width = cols.max() - cols.min() + 1
        if split is None:
            split = width
        else:  # looking down x, each sphere is a disc of its own diameter: 2x the other
            ratio = width / split if keeps_big else split / width
            assert ratio == pytest.approx(BIG / SMALL, rel=0.1)  # ~1 pixel of ~20


def test_slice_and_frames_parse_errors():
    assert parse_slice("y=0.01:0.012") == (1, 0.01, 0.012)
    assert parse_slice(" Z=-1:2") == (2, -1.0, 2.0)
    for bad in ("y=0.2:0.1", "w=0:1", "y0:1", "y=0:", "xy=0:1", "y=a:b"):
        with pytest.raises(ValueError, match="--slice .*AXIS=LO:HI"):
            parse_slice(bad)
    assert parse_frames(":", 4) == [0, 1, 2, 3]
    assert parse_frames("1::2", 5) == [1, 3]
    assert parse_frames("-2:", 5) == [3, 4]
    with pytest.raises(ValueError, match="selects no frame of the 3"):
        parse_frames("5:9", 3)
    for bad in ("3", "a:b", "0:4:0", "0:1:2:3"):
        with pytest.raises(ValueError, match="--frames"):
            parse_frames(bad, 3)


def texts_as_drawn(fig):
    """(text, pixel extent) of every text the figure draws, taken inside the renderer's
    draw_text: 3D axes lay tick labels out only while drawing."""
    renderer = fig.canvas.get_renderer()
    seen, draw_text = [], renderer.draw_text

    def record(gc, x, y, s, prop, angle, ismath=False, mtext=None):
        if mtext is not None and s:
            seen.append((s, mtext.get_window_extent(renderer)))
        return draw_text(gc, x, y, s, prop, angle, ismath=ismath, mtext=mtext)

    renderer.draw_text = record
    fig.canvas.draw()
    del renderer.draw_text
    return seen


@pytest.mark.parametrize("upper, cut", [
    ((0.4, 0.03, 0.2), None),  # dam_break's box
    ((0.1, 0.022, 0.26), None),  # hopper's
    ((0.5, 0.02, 0.3), None), ((0.02, 0.5, 0.3), None), ((0.5, 0.4, 0.01), None),  # 1/25 thin along x, y, z
    ((0.3, 0.3, 0.3), None),
    ((0.4, 0.03, 0.2), (1, 0.01, 0.02)),  # a slice, seen face-on
])
def test_tick_labels_do_not_collide(upper, cut):
    """On thin boxes, a cube and a face-on slice, no two texts of the figure (tick labels, axis
    labels, title, colour bar) overlap on screen, and every axis not seen end-on keeps a
    labelled tick or says its range in its label."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    canvas = _Canvas(plt, np.zeros(3), np.array(upper), cut, 1.0)
    try:
        texts = texts_as_drawn(canvas.fig)
        for i, (a, box_a) in enumerate(texts):
            for b, box_b in texts[i + 1:]:
                assert not box_a.overlaps(box_b), (upper, a, b)
        for k, axis in enumerate((canvas.ax.xaxis, canvas.ax.yaxis, canvas.ax.zaxis)):
            if cut is None or k != cut[0]:
                assert len(axis.get_majorticklocs()) or " to " in axis.get_label_text(), (upper, k)
    finally:
        plt.close(canvas.fig)


def test_frames_animation_gif(run, tmp_path):
    """--frames writes one GIF frame per selected frame, of the figure's size, and the spheres
    move between frames as the trajectory does."""
    out = tmp_path / "anim.gif"
    assert main(["render", str(run), "--frames", "0:3", "-o", str(out), "--fps", "5"]) == 0
    with Image.open(out) as gif:
        assert gif.n_frames == 3 and gif.size == (700, 600)
        tops = []
        for k in range(gif.n_frames):
            gif.seek(k)
            rows = np.nonzero(sphere_pixels(np.asarray(gif.convert("RGB"))).any(axis=1))[0]
            tops.append(rows.min())
        assert tops[0] > tops[1] > tops[2]  # rising on screen (image rows count downwards)
    assert main(["render", str(run), "--frames", "0:3", "-o", str(tmp_path / "anim.avi")]) == 2


def test_paraview_state_refers_to_the_run(run):
    """traj.pvsm is well-formed XML; its reader opens this run's traj.xdmf; the arrays it scales
    and colours by are attributes of that XDMF; its time steps are the trajectory's."""
    import h5py

    root = ET.parse(run / "traj.pvsm").getroot()
    state = root.find("ServerManagerState")
    proxies = {p.get("id"): p for p in state.findall("Proxy")}

    def prop(proxy, name):
        el = proxy.find(f"Property[@name='{name}']")
        assert el is not None, name
        return [e.get("value") for e in el.findall("Element")] or [p.get("value") for p in el.findall("Proxy")]

    reader = next(p for p in proxies.values() if p.get("group") == "sources" and "Xdmf" in p.get("type"))
    xdmf = prop(reader, "FileNames")[0]
    assert xdmf == str((run / "traj.xdmf").resolve())
    xdmf_arrays = {a.get("Name") for a in ET.parse(xdmf).getroot().iter("Attribute")}
    particles = next(p for p in proxies.values() if p.get("group") == "representations"
                     and prop(p, "Input") == [reader.get("id")])
    assert prop(particles, "Representation") == ["Point Gaussian"]
    assert prop(particles, "SetScaleArray")[-1] == "radius" and prop(particles, "UseScaleFunction") == ["0"]
    assert prop(particles, "ColorArrayName")[-1] == "velocity"
    assert {"radius", "velocity"} <= xdmf_arrays
    view = next(p for p in proxies.values() if p.get("group") == "views")
    assert particles.get("id") in prop(view, "Representations")
    with h5py.File(run / "traj.h5", "r") as f:
        times = f["particles/all/position/time"][()]
    np.testing.assert_array_equal(np.array(prop(reader, "TimestepValues"), float), times)
    collected = {item.get("id") for c in state.findall("ProxyCollection") for item in c.findall("Item")}
    assert collected == set(proxies)  # every proxy is registered, none is missing


PVPYTHON = shutil.which("pvpython")
LOAD = """
import sys
from paraview.simple import LoadState, FindSource, GetRenderViews, GetDisplayProperties, GetAnimationScene
LoadState(sys.argv[1], data_directory=sys.argv[2])
src = FindSource("traj.xdmf")
d = GetDisplayProperties(src, GetRenderViews()[0])
src.UpdatePipeline(src.TimestepValues[-1])
values = [d.Representation, d.SetScaleArray[1], d.UseScaleFunction, d.ColorArrayName[1],
          len(GetAnimationScene().TimeKeeper.TimestepValues), src.GetDataInformation().GetNumberOfPoints()]
print("RESULT", "|".join(str(v).strip("'") for v in values))
"""


@pytest.mark.skipif(PVPYTHON is None, reason="ParaView's pvpython is not installed")
def test_paraview_loads_the_state_from_a_moved_folder(run, tmp_path):
    """ParaView itself loads the state of a run folder copied elsewhere (its files found under
    the state's directory) and reads every frame of both spheres from it."""
    moved = tmp_path / "moved"
    shutil.copytree(run, moved)
    (tmp_path / "load.py").write_text(LOAD)
    proc = subprocess.run([PVPYTHON, "--force-offscreen-rendering", str(tmp_path / "load.py"),
                           str(moved / "traj.pvsm"), str(moved)], capture_output=True, text=True, timeout=120)
    line = next((x for x in proc.stdout.splitlines() if x.startswith("RESULT")), None)
    assert line is not None, proc.stdout + proc.stderr
    assert line.split(" ", 1)[1].split("|") == ["Point Gaussian", "radius", "0", "velocity", "3", "2"]
