"""The chamber-pressure residuals against the commanded opening (engine.opening): the columns, their
calibration, the rig file, and the valve faults they find on an independent plant that the
residuals alone miss."""

from __future__ import annotations

import math
import tomllib
from dataclasses import replace

import numpy as np
import pytest

from pneudiag.engine import opening
from pneudiag.engine.calibrate import OPENING_FLOOR, calibrate
from pneudiag.engine.calibration import Calibration
from pneudiag.engine.pipeline import Diagnoser
from pneudiag.engine.rules import load_rules
from pneudiag.model.params import Rig
from pneudiag.rigfile import dump_rig, rig_from_dict
from pneudiag.sim.simulate import SimConfig, simulate

from commissioning import commissioned

RIG = Rig()
PLANT = replace(RIG, valve=replace(RIG.valve, critical_pressure_ratio=0.3, spool_time_constant_s=0.008))


def test_the_columns_are_the_weighted_likelihood_ratio_and_nan_without_a_command():
    x = np.array([[0.5, 1.0, -2.0], [3.0, -1.0, 0.1], [np.nan, 1.0, 0.6], [1.0, 1.0, 1.0], [1.0, 0.0, -1.0]])
    u = np.array([0.3, -0.6, 0.5, np.nan, 0.1])
    z = opening.opening_columns(x, [0, 2], u, np.full(5, 10.0), 0.0)
    c, t = opening.C_LR, opening.THETA
    assert c == pytest.approx(1.0 / (opening.S_REF * t))
    # |s| >= S_REF: x / (theta s), x clipped at +-X_CLIP
    assert z[0, 0] == pytest.approx(0.5 / (t * 0.3)) and z[0, 1] == pytest.approx(-1.5 / (t * 0.3))
    assert z[1, 0] == pytest.approx(1.5 / (t * -0.6)) and z[1, 1] == pytest.approx(0.1 / (t * -0.6))
    assert np.isnan(z[2, 0]) and z[2, 1] == pytest.approx(0.6 / (t * 0.5))
    assert np.isnan(z[3]).all()  # no command logged: not tested
    # below S_REF the ratio's own weight, s / S_REF^2 / theta: small openings count little
    assert z[4, 0] == pytest.approx(0.1 / (0.09 * t)) and z[4, 1] == pytest.approx(-0.1 / (0.09 * t))


def test_a_full_opening_stroke_weighs_no_more_than_a_typical_opening():
    """The weight psi peaks at S_REF and falls as S_REF / |s|: a long stroke at full opening, where the
    model-error map leaves its largest transient bias, adds no more per sample than |s| = S_REF."""
    s = np.linspace(-1.0, 1.0, 401)
    z = opening.opening_columns(np.ones((s.size, 1)), [0], s, np.full(s.size, 10.0), 0.0)[:, 0]
    peak = opening.C_LR
    assert np.nanmax(np.abs(z)) == pytest.approx(peak)
    assert np.abs(z[np.abs(s) >= 0.999]) == pytest.approx(peak * opening.S_REF)
    assert (np.sign(z[s != 0]) == np.sign(s[s != 0])).all()


def test_not_tested_while_a_run_settles():
    """The first SETTLE_S of a filter run (a cold plant still filling its chambers) is not tested."""
    t = np.arange(0.0, 6.0, 0.5) + 100.0
    z = opening.opening_columns(np.ones((t.size, 1)), [0], np.full(t.size, 0.5), t, 100.0)[:, 0]
    settling = t - 100.0 < opening.SETTLE_S
    assert settling.sum() == 6 and np.isnan(z[settling]).all() and np.isfinite(z[~settling]).all()


def test_sources_need_both_chamber_pressures():
    assert opening.sources_in(["kalman.position", "kalman.pressure_p", "kalman.pressure_n"]) == [1, 2]
    assert opening.sources_in(["kalman.position", "kalman.pressure_p"]) == []


@pytest.fixture(scope="module")
def calibrated():
    logs = []
    for i, seed in enumerate((31, 32)):
        log, _ = simulate(PLANT, SimConfig(profile=("track", "square")[i], duration_s=20.0, seed=seed, frequency_hz=0.4))
        logs.append((f"h{seed}", log.actuator(), None))
    with_opening, _ = calibrate(logs, RIG)  # on by default (engine.calibrate.OPENING_DEFAULT)
    without, _ = calibrate(logs, RIG, opening=False)
    return logs, with_opening, without


def test_calibration_learns_their_mean_thresholds_and_leaves_their_variance_untested(calibrated):
    logs, cal, without = calibrated
    assert cal.opening and not without.opening
    assert set(opening.NAMES) <= set(cal.norms) and not set(opening.NAMES) & set(without.norms)
    diag = Diagnoser(replace(RIG, calibration=cal.to_dict()), load_rules(), keep_traces=True)
    traces = [diag.diagnose_actuator(a, "h").traces for _, a, _ in logs]
    for name in opening.NAMES:
        n = cal.norm(name)
        assert math.isinf(n.h_var) and n.error_map is None and (n.mean, n.std) == (0.0, 1.0)
        for kind in ("up", "down"):  # at least OPENING_FLOOR x the largest excursion on these healthy logs
            peak = max(float(np.max(tr.statistics[f"{name}:{kind}"])) for tr in traces)
            assert peak > 0.0 and n.threshold(kind) >= OPENING_FLOOR * peak * (1 - 1e-9), (name, kind)
    res = diag.diagnose_actuator(logs[0][1], "h")
    assert res.status == "healthy" and "opening.pressure_p:up" in res.traces.statistics
    assert "opening.pressure_p:var" not in res.traces.statistics  # not tested, not shown


def test_they_round_trip_through_the_rig_file(calibrated):
    _, cal, _ = calibrated
    rig = rig_from_dict(tomllib.loads(dump_rig(replace(RIG, calibration=cal.to_dict()))))
    again = Calibration.from_dict(rig.calibration)
    assert again.opening
    for name in opening.NAMES:
        assert math.isinf(again.norm(name).h_var)
        assert again.norm(name).h_up == pytest.approx(cal.norm(name).h_up)


def test_an_older_calibration_without_them_runs_as_before(calibrated):
    logs, cal, without = calibrated
    d = cal.to_dict()
    d.pop("opening")
    old = Calibration.from_dict(d)
    assert not old.opening
    diag = Diagnoser(replace(RIG, calibration=old.to_dict()), load_rules(), keep_traces=True)
    res = diag.diagnose_actuator(logs[1][1], "h")
    assert not any(k.startswith("opening.") for k in res.traces.statistics)
    # ... and the residuals they share are the same with and without them: the kinematic column,
    # which the opening's columns follow, keeps its own healthy mean and std (it once took the last
    # column's, the opening's mean 0 and std 1)
    assert cal.norm("kinematic.position").std != pytest.approx(1.0)
    new = Diagnoser(replace(RIG, calibration=cal.to_dict()), load_rules(), keep_traces=True).diagnose_actuator(
        logs[1][1], "h")
    assert set(res.traces.residuals) < set(new.traces.residuals)
    for name, r in res.traces.residuals.items():
        np.testing.assert_array_equal(new.traces.residuals[name], r, err_msg=name)


@pytest.fixture(scope="module")
def opening_f2(foreign_f2):
    """conftest's f2 and `fit --no-opening-test --no-balance-test`: the residuals' own tests alone."""
    plant, fitted, logs = foreign_f2
    without = commissioned(fitted, logs, opening=False, balance=False)
    assert not without.calibration.get("opening") and not without.calibration.get("balance")
    return plant, fitted, without


def _analyse(rig_model, log):
    from pneudiag.analysis import Analyzer

    return list(Analyzer(rig_model, load_rules(), keep_traces=False).analyze_log(log, "t"))[0]


def test_a_valve_gain_loss_the_residuals_miss_is_found_against_the_opening(opening_f2):
    """The suite's f2 closed-loop sine-tracking log with a 30 % valve gain loss at 8 s: the residuals'
    CUSUMs stay quiet (so they did before engine.opening: BENCHMARKS.md); against the commanded
    opening the loss is found within 0.5 s of its onset and named."""
    from foreign import Fault, LogSpec, simulate_log

    rig, fitted, without = opening_f2
    log, _ = simulate_log(rig, LogSpec("track-sine", 20.0, 96_364, (Fault("valve", "valve", "gain_loss", 8.0, 0.3),)))
    res = _analyse(fitted, log)
    assert res.status == "faulty"
    f = res.faults[0]
    assert (f.cls, f.component, f.kind) == ("valve", "valve", "gain_loss")
    assert 8.0 <= f.detected_s <= 8.5 and f.evidence[0].startswith("opening.pressure_"), (f.detected_s, f.evidence[0])
    assert _analyse(without, log).status == "healthy"


def test_a_healthy_log_of_another_profile_stays_healthy(opening_f2):
    from foreign import LogSpec, simulate_log

    rig, fitted, _ = opening_f2
    log, _ = simulate_log(rig, LogSpec("sine", 60.0, 70_003))
    res = _analyse(fitted, log)
    assert res.status == "healthy" and not res.faults
