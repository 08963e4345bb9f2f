"""dem_warp: multi-device DEM granular simulation in NVIDIA Warp (Harada's slab method)."""

import warp as _wp

_wp.config.log_level = _wp.LOG_WARNING  # no per-module compile/load lines
_wp.config.enable_backward = False

from .monitor import StabilityError
from .scene import Scene, SceneError, load_scene
from .simulation import Simulation

__all__ = ["Scene", "SceneError", "load_scene", "Simulation", "StabilityError"]
__version__ = "0.1.0"
