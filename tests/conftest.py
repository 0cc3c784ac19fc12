"""Shared fixtures: the seed rig and its model."""

from __future__ import annotations

import pytest

from pneudiag.model.actuator import ActuatorModel
from pneudiag.model.params import Rig


@pytest.fixture(scope="session")
def rig() -> Rig:
    return Rig()


@pytest.fixture(scope="session")
def model(rig) -> ActuatorModel:
    return ActuatorModel(rig)


@pytest.fixture
def reap():
    """Processes a test starts (``reap(popen)``), killed by their pid when it ends, passed or
    failed: a test that times out waiting for one must not leave it running."""
    procs = []
    yield procs.append
    for p in procs:
        if p.poll() is None:
            p.kill()
            p.wait(timeout=10)
