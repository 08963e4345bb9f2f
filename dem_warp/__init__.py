"""dem_warp: multi-device DEM granular simulation in NVIDIA Warp (Harada's slab method)."""

from .scene import Scene, SceneError, load_scene

__all__ = ["Scene", "SceneError", "load_scene", "Simulation", "StabilityError"]
__version__ = "0.1.0"


def __getattr__(name):
    """Simulation and StabilityError load Warp (configured in _warp.py) on first use, so that
    `import dem_warp` alone, and with it `dem-warp info` and `dem-warp keys`, never does."""
    if name == "Simulation":
        from .simulation import Simulation

        return Simulation
    if name == "StabilityError":
        from .monitor import StabilityError

        return StabilityError
    raise AttributeError(f"module 'dem_warp' has no attribute {name!r}")
