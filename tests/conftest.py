"""Shared fixtures. Importing softfinger_env first selects headless EGL before MuJoCo loads."""

from __future__ import annotations

import os

if os.environ.get("PYTEST_XDIST_WORKER"):
    # One test process per core (pyproject's addopts): torch's default of a thread per
    # core in each of them (and in the scripts they start) oversubscribes the cores, and
    # its spinning threads then slow a forward pass many times over. Set before torch loads.
    os.environ.setdefault("OMP_NUM_THREADS", "1")

import softfinger_env  # noqa: F401  (must precede any mujoco import)
import numpy as np
import pytest

from softfinger_env import FingerSim


@pytest.fixture(scope="module")
def sim():
    s = FingerSim()
    s.reset(seed=0)
    yield s
    s.close()


def settle(sim: FingerSim, pressure_kpa, seconds: float = 1.5) -> None:
    """Command `pressure_kpa` from rest and wait for the finger to come to rest."""
    sim.reset(seed=0)
    sim.set_pressure_command(np.asarray(pressure_kpa, dtype=float))
    sim.advance(seconds)
