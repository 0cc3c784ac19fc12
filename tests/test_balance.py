"""The chambers' balance (engine.balance): the column, its calibration, the rig file, and a leak it
finds on an independent plant that the other tests miss."""

from __future__ import annotations

import math
import tomllib
from dataclasses import replace

import numpy as np
import pytest

from pneudiag.engine import balance
from pneudiag.engine.calibrate import OPENING_FLOOR, calibrate
from pneudiag.engine.calibration import Calibration
from pneudiag.engine.evaluate import CLIP, K_MEAN
from pneudiag.engine.monitor import Monitor
from pneudiag.engine.pipeline import Diagnoser
from pneudiag.engine.rules import load_rules
from pneudiag.model.params import Rig
from pneudiag.rigfile import dump_rig, rig_from_dict
from pneudiag.sim.simulate import SimConfig, simulate

from commissioning import commissioned

RIG = Rig()
PLANT = replace(RIG, valve=replace(RIG.valve, critical_pressure_ratio=0.3, spool_time_constant_s=0.008))


PS = RIG.supply.supply_pressure_Pa


def column(x, src, t, t0, u=None, zs=None, gate=None):
    """balance_column with the valve at its null (no draw) unless told otherwise."""
    n = len(t)
    u = np.zeros(n) if u is None else u
    zs = np.full((n, 5), PS) if zs is None else zs
    return balance.balance_column(x, src, t, t0, u, zs, balance.new_gate(PS, 0.3) if gate is None else gate)


def test_the_column_is_the_scaled_sum_clipped_and_nan_where_a_pressure_is():
    x = np.array([[0.1, 9.0, -0.3], [0.2, 9.0, 0.2], [5.0, 9.0, 5.0], [np.nan, 9.0, 0.1], [-0.05, 9.0, -0.05]])
    z = column(x, [0, 2], np.full(5, 10.0), 0.0)
    c = balance.C_SCALE
    assert c * balance.K_SHIFT == pytest.approx(K_MEAN)  # the mean CUSUM's k is K_SHIFT in units of the sum
    assert z[0] == pytest.approx(c * (0.1 - 0.3) / math.sqrt(2)) and z[1] == pytest.approx(c * 0.4 / math.sqrt(2))
    assert z[2] == pytest.approx(CLIP)  # one wild sample adds at most what any residual's does
    assert np.isnan(z[3])
    # opposite-signed residuals (the valve's and the air's model error) cancel; same-signed add
    assert z[4] == pytest.approx(-c * 0.1 / math.sqrt(2))
    assert column(np.array([[0.3, -0.3]]), [0, 1], np.array([5.0]), 0.0)[0] == 0.0


def test_not_tested_while_the_valve_draws_more_than_the_healthy_logs_did():
    dt = 1e-3
    t = 10.0 + dt * np.arange(6000)  # a log from 10 s: its first SETTLE_S not tested
    u = np.zeros(t.size)
    i0 = 3500
    u[i0:i0 + 100] = 0.5  # a stroke: the valve half open into chamber p
    zs = np.full((t.size, 5), 0.3 * PS)  # chamber p well below the supply: choked, the flow function's full value
    x = np.full((t.size, 2), -0.2)
    # the draw low-passed with DRAW_TAU_S: w = 0.5 (1 - exp(-(t - t_on) / tau)) over the stroke
    w_end = 0.5 * (1 - math.exp(-0.1 / balance.DRAW_TAU_S))  # after its 100 samples
    gate = balance.new_gate(PS, 0.3)  # no limit: everything tested, and the largest w recorded
    assert np.isfinite(column(x, [0, 1], t, 0.0, u, zs, gate)).all()
    assert gate[balance.G_PEAK] == pytest.approx(w_end, rel=1e-9) and gate[balance.G_T] == t[-1]
    assert balance.largest_draw(x, [0, 1], t, u, zs, np.zeros(t.size, bool), PS, 0.3) == pytest.approx(w_end, rel=1e-9)
    # a masked stroke does not widen the healthy envelope
    masked = np.zeros(t.size, bool)
    masked[i0 - 50:i0 + 1000] = True
    assert balance.largest_draw(x, [0, 1], t, u, zs, masked, PS, 0.3) < 0.01
    # limited to half that: untested from where w passes it until it has decayed below it again
    limit = w_end / 2
    gate = balance.new_gate(PS, 0.3, limit)
    z = column(x, [0, 1], t, 10.0, u, zs, gate)
    on = i0 + int(np.ceil(-balance.DRAW_TAU_S * math.log(1 - limit / 0.5) / dt))
    off = i0 + 99 + int(np.ceil(balance.DRAW_TAU_S * math.log(w_end / limit) / dt))
    assert np.isnan(z[:3000]).all() and np.isfinite(z[3001:on - 1]).all()  # the first SETTLE_S, then tested
    assert np.isnan(z[on + 1:off - 1]).all() and np.isfinite(z[off + 1:]).all()
    # counted for the report: past SETTLE_S, and of them those the gate left out
    assert gate[balance.G_N] == 3000 and gate[balance.G_OUT] == np.isnan(z[3000:]).sum() > 0
    assert balance.gated_note(gate) is None  # a short stroke: under GATED_NOTE of the log
    gate[balance.G_OUT] = 0.5 * gate[balance.G_N]
    assert "left out on 50 % of the samples" in balance.gated_note(gate) and f"{100 * limit:.0f} %" in balance.gated_note(gate)
    # carried from push to push: the same column in two pieces
    g2 = balance.new_gate(PS, 0.3, limit)
    two = np.concatenate([column(x[:i0 + 50], [0, 1], t[:i0 + 50], 10.0, u[:i0 + 50], zs[:i0 + 50], g2),
                          column(x[i0 + 50:], [0, 1], t[i0 + 50:], 10.0, u[i0 + 50:], zs[i0 + 50:], g2)])
    np.testing.assert_array_equal(np.isnan(two), np.isnan(z))
    # a chamber at the supply draws nothing however wide the valve (the end stop of an open-loop square)
    assert np.isfinite(column(x, [0, 1], t, 10.0, u, np.full((t.size, 5), PS), balance.new_gate(PS, 0.3, limit))[3001:]).all()
    # the exhausting edge draws no supply air: an opening into chamber n reads chamber n's pressure
    zn = zs.copy()
    zn[:, 1] = PS
    assert np.isfinite(column(x, [0, 1], t, 10.0, -u, zn, balance.new_gate(PS, 0.3, limit))[3001:]).all()
    assert np.isnan(column(x, [0, 1], t, 10.0, -u, zs, balance.new_gate(PS, 0.3, limit))[i0 + 90])
    # no valve command logged: nothing to gate on
    assert np.isfinite(column(x, [0, 1], t, 10.0, np.full(t.size, np.nan), zs, balance.new_gate(PS, 0.3, limit))[3001:]).all()


def test_not_tested_while_a_run_settles():
    t = np.arange(0.0, 6.0, 0.5) + 50.0
    z = column(np.ones((t.size, 2)), [0, 1], t, 50.0)
    settling = t - 50.0 < balance.SETTLE_S
    assert settling.sum() == 6 and np.isnan(z[settling]).all() and np.isfinite(z[~settling]).all()


def test_sources_need_both_chamber_pressures():
    assert balance.sources_in(["kalman.position", "kalman.pressure_p", "kalman.pressure_n"]) == [1, 2]
    assert balance.sources_in(["kalman.pressure_n", "kalman.acceleration"]) == []


@pytest.fixture(scope="module")
def calibrated():
    logs = []
    for i, seed in enumerate((41, 42)):
        log, _ = simulate(PLANT, SimConfig(profile=("track", "square")[i], duration_s=20.0, seed=seed, frequency_hz=0.4))
        logs.append((f"h{seed}", log.actuator(), None))
    with_balance, _ = calibrate(logs, RIG)  # on by default (engine.calibrate.BALANCE_DEFAULT)
    without, _ = calibrate(logs, RIG, balance=False)  # `fit --no-balance-test`
    return logs, with_balance, without


def test_calibration_learns_its_mean_thresholds_and_leaves_its_variance_untested(calibrated):
    logs, cal, without = calibrated
    assert cal.balance and not without.balance and without.opening
    assert balance.NAME in cal.norms and balance.NAME not in without.norms
    diag = Diagnoser(replace(RIG, calibration=cal.to_dict()), load_rules(), keep_traces=True)
    traces = [diag.diagnose_actuator(a, "h").traces for _, a, _ in logs]
    n = cal.norm(balance.NAME)
    assert math.isinf(n.h_var) and math.isinf(n.h_up) and n.error_map is None and (n.mean, n.std) == (0.0, 1.0)
    # at least OPENING_FLOOR x the largest excursion on these healthy logs
    peak = max(float(np.max(tr.statistics[f"{balance.NAME}:down"])) for tr in traces)
    assert peak > 0.0 and math.isfinite(n.h_down) and n.h_down >= OPENING_FLOOR * peak * (1 - 1e-9)
    res = diag.diagnose_actuator(logs[0][1], "h")
    assert res.status == "healthy" and f"{balance.NAME}:down" in res.traces.statistics
    # the draw gate is set beyond the largest draw of these logs: none of their samples is left out by it
    assert math.isfinite(cal.balance_draw_max) and math.isinf(without.balance_draw_max)
    assert all(np.isfinite(tr.residuals[balance.NAME][tr.time_s - tr.time_s[0] >= balance.SETTLE_S]).all() for tr in traces)
    # air gained (up) and the variance are not tested, and not shown
    assert not {f"{balance.NAME}:up", f"{balance.NAME}:var"} & set(res.traces.statistics)


def test_a_log_of_wider_strokes_than_the_healthy_logs_says_the_balance_was_left_out():
    """Calibrated on open-loop squares of 0.6 V (12 % of the valve's half range), the balance is not
    tested on the strokes of a 3.0 V square, which draw more from the supply, and the report says so."""
    logs = [(f"sq{seed}", simulate(PLANT, SimConfig(profile="square", duration_s=20.0, seed=seed, frequency_hz=0.4))[0].actuator(),
             None) for seed in (41, 42)]
    cal, notes = calibrate(logs, RIG)
    assert any(n.startswith("the chambers' balance (the leak test) is tested while the valve draws up to") for n in notes)
    diag = Diagnoser(replace(RIG, calibration=cal.to_dict()), load_rules(), keep_traces=False)
    mon = Monitor(diag, "a", logs[0][1].channels, file="wide")
    act = simulate(PLANT, SimConfig(profile="square", duration_s=20.0, seed=43, frequency_hz=0.4, amplitude_v=3.0))[0].actuator()
    mon.push(act.time_s, act.signals)
    res = mon.close()
    gate = mon.stage.balance_gate
    assert gate[balance.G_PEAK] > cal.balance_draw_max and gate[balance.G_OUT] > balance.GATED_NOTE * gate[balance.G_N]
    assert any(n.startswith("the chambers' balance (the leak test) was left out on") for n in res.notes), res.notes
    again = Monitor(diag, "a", logs[0][1].channels, file="h")
    again.push(logs[1][1].time_s, logs[1][1].signals)
    assert again.stage.balance_gate[balance.G_OUT] == 0 and not any("balance" in n for n in again.close().notes)


def test_it_round_trips_through_the_rig_file_and_an_older_calibration_runs_as_before(calibrated):
    logs, cal, _ = calibrated
    rig = rig_from_dict(tomllib.loads(dump_rig(replace(RIG, calibration=cal.to_dict()))))
    again = Calibration.from_dict(rig.calibration)
    assert again.balance and math.isinf(again.norm(balance.NAME).h_var)
    assert again.norm(balance.NAME).h_down == pytest.approx(cal.norm(balance.NAME).h_down)
    assert 0 < cal.balance_draw_max < 1 and again.balance_draw_max == cal.balance_draw_max
    d = cal.to_dict()
    d.pop("balance_draw_max")  # calibrated before the draw gate: no limit
    assert math.isinf(Calibration.from_dict(d).balance_draw_max) and "balance_draw_max" not in without_gate_dict(d)
    d.pop("balance")  # a rig file calibrated before engine.balance
    old = Diagnoser(replace(RIG, calibration=Calibration.from_dict(d).to_dict()), load_rules(),
                    keep_traces=True).diagnose_actuator(logs[1][1], "h")
    new = Diagnoser(replace(RIG, calibration=cal.to_dict()), load_rules(), keep_traces=True).diagnose_actuator(
        logs[1][1], "h")
    assert not any(k.startswith("balance.") for k in old.traces.statistics)
    assert set(old.traces.residuals) < set(new.traces.residuals)
    for name, r in old.traces.residuals.items():  # the columns before it are untouched
        np.testing.assert_array_equal(new.traces.residuals[name], r, err_msg=name)


def without_gate_dict(d):
    return Calibration.from_dict(d).to_dict()


def _analyse(rig_model, log):
    from pneudiag.analysis import Analyzer

    return list(Analyzer(rig_model, load_rules(), keep_traces=False).analyze_log(log, "t"))[0]


@pytest.fixture(scope="module")
def leak_f2(foreign_f2):
    """conftest's f2 (the balance on, the default) and calibrated with `fit --no-balance-test`, and
    the quick suite's f2 closed-loop sine-tracking log with a nominal chamber-n leak (5 % of the
    valve's full opening) from 8 s."""
    from foreign import Fault, LogSpec, nominal_faults, simulate_log

    plant, fitted, logs = foreign_f2
    size = next(s for c, comp, k, s in nominal_faults(plant) if (c, comp, k) == ("leakage", "chamber_n", "external"))
    log, _ = simulate_log(plant, LogSpec("track-sine", 20.0, 100_364, (Fault("leakage", "chamber_n", "external", 8.0, size),)))
    return commissioned(fitted, logs, balance=False), fitted, log


def test_a_chamber_leak_the_other_tests_miss_is_found_by_the_balance(leak_f2):
    """Missed without the balance (BENCHMARKS.md, "The chambers' balance"); with it, found within a
    second of the onset and named."""
    without, with_balance, log = leak_f2
    res = _analyse(with_balance, log)
    assert res.status == "faulty"
    f = res.faults[0]
    assert (f.cls, f.component, f.kind) == ("leakage", "chamber_n", "external")
    assert 8.0 <= f.detected_s <= 9.0 and f.evidence[0].startswith(f"{balance.NAME} (down)"), (f.detected_s, f.evidence)
    assert _analyse(without, log).status == "healthy"


def test_a_fault_whose_fitted_size_is_not_told_from_zero_does_not_explain_the_alarm(leak_f2, monkeypatch):
    """engine.isolate.SIZE_Z_MIN: a candidate's size state can wander over the window and soak up
    model error; a fitted size within SIZE_Z_MIN standard deviations of zero is no explanation,
    however much likelihood the wandering bought. Every fit the isolation ranks on the leak above
    is checked against the rule, and the rule has to have excluded some."""
    from pneudiag.engine import isolate, pipeline

    _, with_balance, log = leak_f2
    ranked_fits = []
    real_rank = isolate.rank

    def spy(fits, rules):  # the real ranking, its inputs kept
        ranked_fits.extend(fits)
        return real_rank(fits, rules)

    monkeypatch.setattr(pipeline, "rank", spy)
    res = _analyse(with_balance, log)
    assert res.faults and (res.faults[0].component, res.faults[0].kind) == ("chamber_n", "external")
    sized = [f for f in ranked_fits if f.theta is not None and f.theta_std]
    excluded = [f for f in sized if abs(f.theta) < isolate.SIZE_Z_MIN * f.theta_std]
    assert excluded and all(not f.consistent and "standard deviations" in f.evidence[-1] for f in excluded)
    for f in sized:
        if f not in excluded and f.rule.lower <= f.theta <= f.rule.upper:
            assert f.consistent, f.rule.id
    winner = next(f for f in ranked_fits if f.rule.id == "leakage/chamber_n/external")
    assert winner.consistent and winner.theta >= isolate.SIZE_Z_MIN * winner.theta_std
