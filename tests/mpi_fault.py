"""Run under mpirun by test_mpi.py: rank FAULT_RANK fails at step 5 ("raise" or "die")."""

import os
import sys

sys.path.insert(0, os.path.dirname(__file__))

import dem_warp as dw  # noqa: E402
from conftest import dam_break  # noqa: E402
from dem_warp import mpi  # noqa: E402


def main():
    how = sys.argv[1]
    transport = mpi.start(1, timeout=10.0)
    sim = dw.Simulation(dam_break(1), devices=1, transport=transport)
    for step in range(200):
        if step == 5 and transport.rank == 1:
            if how == "die":
                os._exit(7)
            raise RuntimeError("injected failure")
        sim.step(1)
    return 0


mpi.guard(main)
