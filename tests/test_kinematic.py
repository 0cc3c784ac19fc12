"""The kinematic residual (engine.kinematic): position against the acceleration integrated twice.

It is white on healthy logs, blind to plant faults (a leak moves no reading it relates), it sees
the accelerometer's and the position sensor's faults, `fit` finds the accelerometer's lag, it
does not depend on how a log is cut into chunks, and an alarm of it is isolated to one of its
two sensors."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from pneudiag.engine.calibrate import calibrate, choose_acceleration_lag
from pneudiag.engine.evaluate import min_threshold
from pneudiag.engine.kinematic import NAME, KinematicResidual
from pneudiag.engine.monitor import Monitor
from pneudiag.engine.pipeline import Diagnoser, prepare
from pneudiag.engine.rules import load_rules
from pneudiag.logdata import ActuatorLog
from pneudiag.model.actuator import ActuatorModel
from pneudiag.model.params import Rig
from pneudiag.sim.faultspec import parse_fault
from pneudiag.sim.simulate import SimConfig, simulate

PROFILES = ("square", "sine", "track", "track-sine")


def _act(profile: str, seed: int, duration: float = 20.0, fault: str | None = None) -> ActuatorLog:
    faults = (parse_fault(fault),) if fault else ()
    log, _ = simulate(Rig(), SimConfig(profile=profile, duration_s=duration, seed=seed, faults=faults))
    return log.actuator()


def _delayed(act: ActuatorLog, samples: int) -> ActuatorLog:
    """The log as an accelerometer that reports ``samples`` late would have written it."""
    sig = dict(act.signals)
    a = sig["acceleration"]
    sig["acceleration"] = np.concatenate([np.full(samples, a[0]), a[:-samples]])
    return ActuatorLog(act.name, act.time_s, sig)


def _innovations(rig: Rig, act: ActuatorLog, chunks=None) -> np.ndarray:
    prep = prepare(act, ActuatorModel(rig))
    b = prep.block
    kin = KinematicResidual(rig.sensors, prep.dt)
    if chunks is None:
        return kin.push(b.Y[:, 0], b.Y[:, 3], b.mask)
    out, a, i = [], 0, 0
    while a < len(b.t):
        e = a + chunks[i % len(chunks)]
        out.append(kin.push(b.Y[a:e, 0], b.Y[a:e, 3], b.mask[a:e]))
        a, i = e, i + 1
    return np.concatenate(out)


@pytest.fixture(scope="module")
def healthy():
    return [(f"h{i}", _act(p, 300 + i), None) for i, p in enumerate(PROFILES)]


@pytest.fixture(scope="module")
def calibrated(healthy):
    rig, lag = choose_acceleration_lag(Rig(), healthy)
    cal, _ = calibrate(healthy, rig)
    return rig.with_(calibration=cal.to_dict()), lag


def test_white_on_healthy_logs():
    e = _innovations(Rig(), _act("track", 11, 30.0))
    e = e[np.isfinite(e)]
    assert len(e) > 25_000
    assert 0.9 < np.std(e) < 1.15
    assert abs(np.corrcoef(e[1:], e[:-1])[0, 1]) < 0.1


def test_fit_finds_the_accelerometer_lag(healthy):
    # pneudiag's simulator samples the acceleration without lag; one that reports 2 samples late
    rig, lag = choose_acceleration_lag(Rig(), healthy)
    assert lag == 0.0
    late = [(n, _delayed(a, 2), v) for n, a, v in healthy]
    rig2, lag2 = choose_acceleration_lag(Rig(), late)
    assert lag2 == pytest.approx(2e-3, abs=0.25e-3)
    assert rig2.sensors.acceleration_lag_s == lag2
    # ... and with it the residual is white again; with no lag it is not
    act = _delayed(_act("track", 12, 30.0), 2)
    right, wrong = _innovations(rig2, act), _innovations(Rig(), act)
    right, wrong = right[np.isfinite(right)], wrong[np.isfinite(wrong)]
    assert np.std(right) < 1.15 < np.std(wrong)


def test_no_log_with_both_readings_leaves_the_rig_alone(healthy):
    no_acc = [(n, ActuatorLog(a.name, a.time_s, {k: v for k, v in a.signals.items() if k != "acceleration"}), v)
              for n, a, v in healthy]
    rig, lag = choose_acceleration_lag(Rig(), no_acc)
    assert lag is None and rig == Rig()


def test_chunks_give_the_same_innovations():
    rig = Rig().with_(sensors=replace(Rig().sensors, acceleration_lag_s=1.25e-3))
    act = _act("square", 13, 10.0)
    sig = dict(act.signals)
    sig["position"] = sig["position"].copy()
    sig["position"][4000:4020] = np.nan  # a missing stretch: the filter skips and re-acquires
    act = ActuatorLog(act.name, act.time_s, sig)
    whole = _innovations(rig, act)
    for chunks in ([1], [7], [4096], [3, 500, 1]):
        np.testing.assert_array_equal(_innovations(rig, act, chunks), whole)
    assert np.isfinite(whole[4100:]).mean() > 0.9  # it came back after the hole


def test_calibration_learns_it(calibrated):
    rig, _ = calibrated
    assert rig.calibration["kinematic"] is True
    n = rig.calibration["residuals"][NAME]
    assert abs(n["mean"]) < 0.05 and 0.9 < n["std"] < 1.1
    # white: thresholds near a white residual's (the variance's at its floor, what 4 clipped
    # samples add), not the 10^2-10^4 of model error
    assert 10 < n["h_up"] < 40 and 10 < n["h_down"] < 40 and min_threshold("var") <= n["h_var"] < 200


def _peak(res, kind=None) -> float:
    tr = res.traces
    return max(float(np.max(tr.statistics[f"{NAME}:{k}"])) / tr.thresholds[f"{NAME}:{k}"] for k in ("up", "down", "var"))


@pytest.mark.parametrize("fault, component, kind", [
    ("sensor/acceleration/gain:30%@5", "acceleration", "gain"),
    ("sensor/acceleration/bias:3m/s^2@5", "acceleration", "bias"),
    ("sensor/position/bias:1mm@5", "position", "bias"),
])
def test_sensor_faults_cross_it_and_are_isolated_to_its_sensors(calibrated, fault, component, kind):
    rig, _ = calibrated
    diag = Diagnoser(rig, load_rules(), keep_traces=True)
    res = diag.diagnose_actuator(_act("track", 7, 12.0, fault), "x")
    assert res.status == "faulty" and res.generators[:2] == ["kalman", "kinematic"]
    f = res.faults[0]
    assert (f.cls, f.component, f.kind) == ("sensor", component, kind)
    assert 5.0 <= f.detected_s < 6.5
    assert _peak(res) > 3.0


@pytest.mark.parametrize("fault", [None, "leakage/chamber_p/external:0.085mm^2@5", "valve/valve/gain_loss:30%@5"])
def test_plant_faults_do_not_move_it(calibrated, fault):
    rig, _ = calibrated
    diag = Diagnoser(rig, load_rules(), keep_traces=True)
    res = diag.diagnose_actuator(_act("track", 7, 12.0, fault), "x")
    assert _peak(res) < 0.8
    if fault:
        assert res.faults and res.faults[0].cls != "sensor"
        assert not any("kinematic residual" in e for e in res.faults[0].evidence)


def test_streamed_in_chunks_the_events_are_the_same(calibrated):
    rig, _ = calibrated
    diag = Diagnoser(rig, load_rules(), keep_traces=False)
    act = _act("square", 8, 12.0, "sensor/acceleration/bias:3m/s^2@5")

    def run(size):
        m = Monitor(diag, act.name, act.channels, file="x")
        events = []
        for a in range(0, act.n_samples, size):
            events += m.push(act.time_s[a:a + size], {k: v[a:a + size] for k, v in act.signals.items()})
        m.close()
        return [(e["event"], e["t"], e.get("class"), e.get("component"), e.get("kind")) for e in events]

    whole = run(act.n_samples)
    assert any(e[0] == "alarm" and e[3] == "acceleration" for e in whole)
    assert run(7) == whole and run(1000) == whole


def test_the_observer_bank_tells_its_two_sensors_apart():
    from pneudiag.engine.pipeline import kinematic_suspects

    # the observer blind to the faulty sensor stays quiet while the other responds
    assert kinematic_suspects({"position": 0.5, "pressure_p": 0.35, "acceleration": 0.03}) == ("acceleration",)
    assert kinematic_suspects({"position": -0.8, "pressure_p": 1.2, "acceleration": 0.7}) == ("position",)
    # both respond alike, or one is not logged: both stay suspects
    assert kinematic_suspects({"position": 0.5, "acceleration": 0.4}) == ("position", "acceleration")
    assert kinematic_suspects({"position": 0.5}) == ("position", "acceleration")
