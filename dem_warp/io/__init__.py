"""Run output: the H5MD trajectory, its XDMF index, checkpoints and per-frame observables."""

from .checkpoint import CheckpointError, read_checkpoint, write_checkpoint
from .h5md import TrajectoryWriter, read_frame
from .observables import contact_pairs, contacts, frame_observables, kinetic_energy
from .mesh_xdmf import write_mesh_xdmf
from .xdmf import write_xdmf

__all__ = [
    "CheckpointError",
    "TrajectoryWriter",
    "contact_pairs",
    "contacts",
    "frame_observables",
    "kinetic_energy",
    "read_checkpoint",
    "read_frame",
    "write_checkpoint",
    "write_mesh_xdmf",
    "write_xdmf",
]
