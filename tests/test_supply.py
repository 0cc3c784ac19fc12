"""A logged supply pressure: a supply drop read off the channel (engine.supply), causally,
and the coverage the diagnosis states for the supply sensor."""

from __future__ import annotations

import numpy as np
import pytest

from pneudiag.engine.pipeline import Diagnoser
from pneudiag.engine.rules import load_rules
from pneudiag.engine.supply import DROP_FRACTION, supply_drop
from pneudiag.model.params import Rig
from pneudiag.sim.faultspec import parse_fault
from pneudiag.sim.simulate import DEFAULT_CHANNELS, SimConfig, simulate

RIG = Rig()
CHANNELS = DEFAULT_CHANNELS + ("supply_pressure",)


def _log(faults=(), seed=4, duration=8.0):
    cfg = SimConfig(profile="track", duration_s=duration, seed=seed, channels=CHANNELS,
                    faults=tuple(parse_fault(f) for f in faults))
    return simulate(RIG, cfg)[0]


def test_a_supply_drop_is_read_off_the_channel_with_its_onset_and_size():
    act = _log(("supply/supply/pressure_drop:100kPa@4",)).actuator()
    f = supply_drop(act.time_s, act["supply_pressure"], RIG.supply.supply_pressure_Pa, RIG.supply.atmosphere_Pa,
                    RIG.sensors.pressure_noise_Pa)
    assert f is not None and f.label == "supply/supply/pressure_drop"
    assert f.onset_s == pytest.approx(4.0, abs=0.01) and 4.0 <= f.detected_s < 4.02
    assert f.magnitude == pytest.approx(100.0, rel=0.02) and f.unit == "kPa"


def test_no_drop_on_a_healthy_supply_and_none_below_the_reporting_size():
    act = _log().actuator()
    args = (RIG.supply.supply_pressure_Pa, RIG.supply.atmosphere_Pa, RIG.sensors.pressure_noise_Pa)
    assert supply_drop(act.time_s, act["supply_pressure"], *args) is None
    small = 0.5 * DROP_FRACTION * (RIG.supply.supply_pressure_Pa - RIG.supply.atmosphere_Pa)
    assert supply_drop(act.time_s, act["supply_pressure"] - small, *args) is None


def test_the_detector_is_causal():
    # The alarm and onset of a prefix equal those of the whole log: no sample after the alarm
    # is used to raise it.
    act = _log(("supply/supply/pressure_drop:100kPa@4",)).actuator()
    args = (RIG.supply.supply_pressure_Pa, RIG.supply.atmosphere_Pa, RIG.sensors.pressure_noise_Pa)
    whole = supply_drop(act.time_s, act["supply_pressure"], *args)
    k = int(np.searchsorted(act.time_s, whole.detected_s)) + 1
    part = supply_drop(act.time_s[:k], act["supply_pressure"][:k], *args)
    assert (part.onset_s, part.detected_s) == (whole.onset_s, whole.detected_s)


def test_diagnosis_reports_the_measured_drop_and_says_what_it_cannot_detect():
    diag = Diagnoser(RIG, load_rules(None))
    res = diag.diagnose_actuator(_log(("supply/supply/pressure_drop:100kPa@4",)).actuator(), "drop.csv")
    assert res.status == "faulty"
    assert [f.label for f in res.faults][0] == "supply/supply/pressure_drop"
    assert any(line.startswith("sensor/supply_pressure/*") for line in res.cannot_detect)
    healthy = diag.diagnose_actuator(_log().actuator(), "ok.csv")
    assert healthy.status == "healthy" and not healthy.faults


def test_a_logged_velocity_is_said_to_be_unused():
    from pneudiag.logdata import ActuatorLog

    act = _log(duration=3.0).actuator()
    with_v = ActuatorLog(act.name, act.time_s, dict(act.signals, velocity=np.gradient(act["position"], act.time_s)))
    res = Diagnoser(RIG, load_rules(None)).diagnose_actuator(with_v, "v.csv")
    assert any(n.startswith("the velocity channel is read but not used") for n in res.notes)
