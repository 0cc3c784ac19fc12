"""End stops as references: a piston resting on a stop reads what it read there when healthy."""

from __future__ import annotations

import numpy as np
import pytest

from pneudiag import sensitivity as S
from pneudiag.analysis import Analyzer
from pneudiag.engine.calibrate import learn_end_stops
from pneudiag.engine.calibration import calibration_for
from pneudiag.engine.pipeline import end_stop_contact, prepare
from pneudiag.engine.rules import load_rules
from pneudiag.engine.stages import CausalMask
from pneudiag.logdata import Log
from pneudiag.model.actuator import ActuatorModel
from pneudiag.model.params import Rig
from pneudiag.sim.simulate import SimConfig, simulate


@pytest.fixture(scope="module")
def square():
    # slow and wide enough to rest on the high stop each period (the seed rig never reaches its low one)
    log, _ = simulate(Rig(), SimConfig(profile="square", duration_s=20.0, seed=7, frequency_hz=0.2, amplitude_v=1.0))
    return log.actuator()


@pytest.fixture(scope="module")
def learnt(square):
    rig = Rig()
    prep = prepare(square, ActuatorModel(rig))
    return learn_end_stops([prep], rig.cylinder.stroke_m, rig.sensors.position_noise_m, rig.sensors.position_resolution_m)


def _rest(act, stroke, after_s, min_s=0.4):
    """Start of the first rest on a stop after ``after_s`` lasting at least ``min_s``."""
    t, c = act.time_s, end_stop_contact(act["position"], stroke, float(np.median(np.diff(act.time_s))))
    edges = np.flatnonzero(np.diff(np.concatenate([[0], c.astype(np.int8), [0]])))
    for a, b in zip(edges[::2], edges[1::2]):
        if t[a] > after_s and t[b - 1] - t[a] >= min_s:
            return float(t[a]), float(t[b - 1])
    raise AssertionError("no rest on a stop")


def test_the_stop_rested_on_is_learnt_tightly(learnt):
    stops, notes = learnt
    stroke = Rig().cylinder.stroke_m
    assert set(stops) == {"high_m", "high_tol_m", "still_m"}
    assert abs(stops["high_m"] - stroke) < 2e-4
    assert 1e-4 <= stops["high_tol_m"] < 1e-3
    assert "low stop: rested on 0 time(s), not learnt" in notes[0] and "high stop reads" in notes[0]


def test_no_rest_no_reference():
    log, _ = simulate(Rig(), SimConfig(profile="track", duration_s=10.0, seed=3, frequency_hz=0.4))
    rig = Rig()
    stops, notes = learn_end_stops([prepare(log.actuator(), ActuatorModel(rig))], rig.cylinder.stroke_m,
                                   rig.sensors.position_noise_m, rig.sensors.position_resolution_m)
    assert stops == {} and "not learnt" in notes[0]


def test_a_reading_off_its_stop_is_not_masked(square, learnt):
    stops, _ = learnt
    rig = Rig()
    stroke = rig.cylinder.stroke_m
    a, b = _rest(square, stroke, 8.0)
    onset = a + 0.1
    biased = S.add_sensor_fault(square, "position", "bias", 1e-3, onset, np.random.default_rng(0))
    t = square.time_s
    dt = float(np.median(np.diff(t)))
    Y = np.column_stack([biased[c] for c in ("position", "pressure_p", "pressure_n", "acceleration")])
    for ends, expect_judged in ((None, False), (stops, True)):
        m = CausalMask(stroke, dt, True, ends)
        m.restart(float(t[0]), after_gap=False)
        mask = m.push(t, biased["position"], np.full(len(t), np.nan), Y)  # no command: the limit-cycle test idle
        # truly resting (not yet leaving the stop, which the last of the contact stretch is)
        rest = (t >= onset + 0.05) & (t <= b) & (np.abs(square["position"] - stops["high_m"]) < 1e-4)
        assert rest.sum() > 100
        assert mask[(t > a + 0.03) & (t < onset)].all()  # resting healthy: masked either way
        assert (~mask[rest]).all() if expect_judged else mask[rest].all()


def test_bias_starting_on_a_stop_is_found(square, learnt):
    stops, _ = learnt
    base = Rig()
    cal = calibration_for(base).to_dict()  # the shipped calibration, plus the learnt stops
    with_stops = base.with_(calibration={**cal, "end_stops": stops})
    without = base.with_(calibration={k: v for k, v in cal.items() if k != "end_stops"})
    a, b = _rest(square, base.cylinder.stroke_m, 8.0)
    onset = a + 0.1
    biased = S.add_sensor_fault(square, "position", "bias", 1e-3, onset, np.random.default_rng(0))
    log = Log(source="x", time_s=biased.time_s, actuators={biased.name: biased})
    found = next(Analyzer(with_stops, load_rules()).analyze_log(log, "x"))
    assert found.faults, "a 1 mm bias that starts on a stop is found once the stop's reading is learnt"
    f = found.faults[0]
    assert onset <= f.detected_s <= onset + 0.1
    assert (f.cls, f.component, f.kind) == ("sensor", "position", "bias")
    assert f.magnitude == pytest.approx(1.0, abs=0.1)  # mm, read off the rests
    assert any("resting on an end stop" in e for e in f.evidence)
    # the healthy log stays healthy with the stops learnt
    healthy = Log(source="h", time_s=square.time_s, actuators={square.name: square})
    assert not next(Analyzer(with_stops, load_rules()).analyze_log(healthy, "h")).faults
    # and without them the rest masks the same bias until the piston leaves the stop
    blind = next(Analyzer(without, load_rules()).analyze_log(log, "x"))
    assert not blind.faults or blind.faults[0].detected_s > b


def test_the_built_in_rig_ships_its_high_stop_and_judges_a_rest_off_it(square):
    """The shipped seed calibration carries the high stop (scripts/calibrate_seed.py --end-stops-only):
    with no rig file, a 3 mm bias that starts while the piston rests there is found at once and named."""
    stops = calibration_for(Rig()).end_stops
    stroke = Rig().cylinder.stroke_m
    assert set(stops) == {"high_m", "high_tol_m", "still_m"} and abs(stops["high_m"] - stroke) < 5e-4
    # its tolerance is wide (the seed logs' slow sine and chirp approaches in the contact band count as
    # rests): a bias must exceed it to be judged on the stop
    assert stops["high_tol_m"] <= 2.5e-3
    a, b = _rest(square, stroke, 8.0)
    onset = a + 0.1
    biased = S.add_sensor_fault(square, "position", "bias", 3e-3, onset, np.random.default_rng(0))
    found = next(Analyzer(Rig(), load_rules()).analyze_log(
        Log(source="x", time_s=biased.time_s, actuators={biased.name: biased}), "x"))
    assert found.faults
    f = found.faults[0]
    assert onset <= f.detected_s <= onset + 0.1 < b
    assert (f.cls, f.component, f.kind) == ("sensor", "position", "bias")
    assert f.magnitude == pytest.approx(3.0, abs=0.3)  # mm


def test_learnt_stops_travel_in_the_rig_file(tmp_path, learnt):
    from pneudiag.engine.calibration import Calibration
    from pneudiag.rigfile import load_rig, save_rig

    stops, _ = learnt
    cal = calibration_for(Rig()).to_dict()
    rig = Rig().with_(calibration={**cal, "end_stops": stops})
    save_rig(rig, tmp_path / "r.toml")
    back = Calibration.from_dict(load_rig(tmp_path / "r.toml").calibration)
    assert back.end_stops == pytest.approx(stops)
    assert Calibration.from_dict(back.to_dict()).end_stops == back.end_stops


def test_the_filter_holds_a_piston_pressed_into_a_stop():
    """As the simulator holds it (model.actuator.derivatives): no motion and no acceleration read while
    the net force presses the piston into the stop; free again once it pulls away."""
    from pneudiag.engine.lpv import continuous, measure
    from pneudiag.model.actuator import HEALTHY

    rig = Rig()
    model = ActuatorModel(rig)
    P, F = model.params, HEALTHY.vector()
    stroke = rig.cylinder.stroke_m
    A5, f5, A4, dfds, f4 = np.empty((5, 5)), np.empty(5), np.empty((4, 4)), np.empty(4), np.empty(4)
    pressed = np.array([6.0e5, 1.1e5, stroke, 0.0, 0.5])  # chamber p full: pushed out, onto the high stop
    continuous(pressed, 0.5, P, F, A5, f5, A4, dfds, f4)
    assert f5[2] == 0.0 and f5[3] == 0.0 and not A5[2:4, :4].any()
    a, h = measure(pressed, A5, P, F, 3)
    assert a == 0.0 and not h.any()
    assert f5[0] != 0.0 or f5[1] != 0.0 or A5[0, 0] != 0.0  # the chambers still fill and empty
    pulled = np.array([1.1e5, 6.0e5, stroke, 0.0, -0.5])  # chamber n full: pulled away from it
    continuous(pulled, -0.5, P, F, A5, f5, A4, dfds, f4)
    assert f5[3] < 0.0 and A5[2, 3] == 1.0
    assert measure(pulled, A5, P, F, 3)[0] < 0.0
    midway = np.array([6.0e5, 1.1e5, 0.5 * stroke, 0.0, 0.5])
    continuous(midway, 0.5, P, F, A5, f5, A4, dfds, f4)
    assert f5[3] > 0.0


def test_resting_on_a_stop_the_filters_pressures_follow_the_readings(square):
    """Before the hold, each accelerometer update at the stop balanced the forces by moving the
    chamber pressures: 2 bar off the readings in the middle of a rest on the seed rig."""
    from pneudiag.engine.pipeline import Diagnoser

    rig = Rig()
    diag = Diagnoser(rig, load_rules(), keep_traces=False)
    prep = prepare(square, diag.model)
    _, _, zs, _, _ = diag.residuals(prep)
    a, b = _rest(square, rig.cylinder.stroke_m, 8.0)
    t = prep.block.t
    mid = (t > a + 0.1) & (t < b - 0.1)
    assert mid.sum() > 300
    for col in (1, 2):
        gap = np.abs(prep.block.Y[mid, col] - zs[mid, col - 1])
        assert np.median(gap) < 5e3 and gap.max() < 30e3  # Pa


def test_a_position_stuck_on_a_stop_is_not_masked_once_the_valve_drives_the_piston_away():
    """stages.AWAY_S: the contact test trusts the position reading, so a reading stuck at a stop's
    value looked like a piston resting there for ever, and everything after it was masked. The
    piston leaves when the square wave drives it away, the reading does not: AWAY_S after that
    command the samples are judged, and the stuck sensor is found."""
    from dataclasses import replace

    from pneudiag.engine.stages import AWAY_OPENING, AWAY_S

    base = Rig()
    stroke = base.cylinder.stroke_m
    # the module's square, driven harder: the valve 40 % open each way (the other one's 20 % is below AWAY_OPENING)
    log0, _ = simulate(base, SimConfig(profile="square", duration_s=20.0, seed=7, frequency_hz=0.2, amplitude_v=2.0))
    square = log0.actuator()
    a, b = _rest(square, stroke, 8.0)
    onset = a + 0.1
    t = square.time_s
    y = np.array(square["position"], dtype=float)
    y[t >= onset] = y[np.searchsorted(t, onset)]  # held at the reading resting on the stop
    stuck = replace(square, signals={**square.signals, "position": y})
    model = ActuatorModel(base)
    u = np.clip((stuck["valve_cmd"] - model.null_v) / model.half_range_v, -1.0, 1.0)
    off = u >= AWAY_OPENING if y[-1] < 0.5 * stroke else u <= -AWAY_OPENING  # what drives it off that stop
    away = np.flatnonzero((t > b - 0.5) & off)[0]
    assert t[away] < b + 0.05  # and the healthy piston leaves within it (b: its rest's end)
    dt = float(np.median(np.diff(t)))
    m = CausalMask(stroke, dt, True, calibration_for(base).end_stops)
    m.restart(float(t[0]), after_gap=False)
    Y = np.column_stack([stuck[c] for c in ("position", "pressure_p", "pressure_n", "acceleration")])
    mask = m.push(t, y, u, Y)
    assert mask[(t > onset) & (t < t[away] + AWAY_S - 0.01)].all()  # on the stop, and not yet held long against the valve
    judged = (t > t[away] + AWAY_S + 0.01) & (t < t[away] + AWAY_S + 0.3)
    assert (~mask[judged]).all()
    log = Log(source="stuck", time_s=t, actuators={stuck.name: stuck})
    res = next(Analyzer(base, load_rules()).analyze_log(log, "stuck"))
    assert res.faults
    f = res.faults[0]
    assert t[away] + AWAY_S <= f.detected_s <= t[away] + AWAY_S + 0.5
    # Its name needs the accelerometer to show that the piston moved while the reading held
    # (isolate.MOVING_SIGMAS: else the reading is a piston resting on the stop, as behind a stuck
    # spool); this rig's gentle 40 % stroke never reaches 5 sigma of its noise in the judged samples,
    # so the sensor is not called stuck here. Foreign rig f5's piston, slamming into its other stop,
    # is (BENCHMARKS.md, "A stop held against the valve is no contact").
