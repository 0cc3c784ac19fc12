"""Shared fixtures: the seed rig and its model, and an independent plant commissioned as the
detection suite does it."""

from __future__ import annotations

import sys
from pathlib import Path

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


@pytest.fixture(scope="session")
def foreign_f2():
    """An independent plant (benchmarks/foreign, rig f2: 20 mm bore), commissioned as the detection
    suite does it: nameplate, `identify` and calibration on 3 min of healthy logs of mixed profiles.
    Returns the plant, the fitted rig (the default calibration: the test against the opening on,
    the chambers' balance on), and the training logs (name, actuator log, null) to calibrate
    variants on."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    from detection_foreign import HEALTHY_ORDER, TRAIN_LOG_S, fit_foreign
    from foreign import LogSpec, benchmark_rigs, simulate_log

    plant = benchmark_rigs((2,))["f2"]
    fitted, info = fit_foreign(plant, 3.0)
    assert info["fit"] == "ok" and fitted.calibration.get("opening") and fitted.calibration.get("balance")
    logs = [(f"train{i}", simulate_log(plant, LogSpec(HEALTHY_ORDER[i % 4], TRAIN_LOG_S, seed=50_000 + i))[0].actuator(),
             plant.nameplate.null_V) for i in range(info["train_logs"])]
    return plant, fitted, logs

