"""The armed Monitor's compiled step (engine.fastpath) decides as the stages do: the same logs
pushed sample by sample with the fast path on and off give the same events (times, class,
component, kind), the same ActuatorResult and the same mask counts and plausibility notes,
number for number; on logs with faults, time gaps, missing readings, out-of-order samples,
end-stop contact, a logged supply, and with a calibration that has a model-error map (and the
pressure residuals against the opening, engine.opening)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from pneudiag.engine import balance

from pneudiag.engine.calibrate import calibrate
from pneudiag.engine.fastpath import INPUTS
from pneudiag.engine.monitor import Monitor
from pneudiag.engine.pipeline import Diagnoser, plausibility_from
from pneudiag.engine.rules import load_rules
from pneudiag.model.params import Rig
from pneudiag.sim.faultspec import parse_fault
from pneudiag.sim.simulate import DEFAULT_CHANNELS, SimConfig, simulate

from holes import with_holes

RIG = Rig()
PLANT = replace(RIG, valve=replace(RIG.valve, critical_pressure_ratio=0.3, spool_time_constant_s=0.008))


@pytest.fixture(scope="module")
def diagnoser():
    return Diagnoser(RIG, load_rules(), keep_traces=False)


def _log(rig, faults=(), profile="track", duration=10.0, seed=3, **kw):
    log, _ = simulate(rig, SimConfig(profile=profile, duration_s=duration, seed=seed,
                                     faults=tuple(parse_fault(f) for f in faults), **kw))
    act = log.actuator()
    return act.name, act.channels, act.time_s.copy(), {k: v.copy() for k, v in act.signals.items()}


def _holes(log):
    """A 50-sample hole in time (a gap), a missing pressure stretch, missing rows, a repeated stretch."""
    name, channels, t, sig = with_holes(log)
    order = np.r_[np.arange(4200), np.arange(4150, 4200), np.arange(4200, len(t))]  # 50 samples again: out of order
    return name, channels, t[order], {k: v[order] for k, v in sig.items()}


@pytest.fixture(scope="module")
def leak_with_holes():
    return _holes(_log(RIG, ("leakage/chamber_p/external:0.085mm^2@6",), profile="square"))


@pytest.fixture(scope="module")
def end_stops():
    """Open-loop square wave strong enough to drive the piston into both end stops."""
    return _log(RIG, profile="square", duration=8.0, seed=5, amplitude_v=2.5, frequency_hz=0.25)


@pytest.fixture(scope="module")
def two_faults():
    """A leak at 5 s, then the position sensor sticks at 25 s: a detection, the latch, a re-arm, a second alarm."""
    return _log(RIG, ("leakage/chamber_p/external:0.085mm^2@5", "sensor/position/stuck@25"), duration=34.0)


def _run(diagnoser, log, sizes, fast):
    name, channels, t, sig = log
    m = Monitor(diagnoser, name, channels, file="x", fast=fast)
    events, a, i, pushes = [], 0, 0, 0
    while a < len(t):
        b = a + sizes[i % len(sizes)]
        events += m.push(t[a:b], {k: v[a:b] for k, v in sig.items()})
        a, i, pushes = b, i + 1, pushes + 1
    res = m.close()
    handled = m._fast.handled if m._fast is not None else 0
    state = {"mask": m.masker.counts, "plaus": plausibility_from(m.plaus, m.model),
             "plaus_n": m.plaus.n, "plaus_max": m.plaus.max, "plaus_min": m.plaus.min,
             "judged": (m.stage.whitener.n_judged, m.stage.whitener.n_outside),
             "n": m.n, "hist_end": m.hist.end, "out_of_order": m.out_of_order, "gaps": m.n_gaps,
             "kinematic": None if m.stage.kin is None else (m.stage.kin.st.tolist(), m.stage.kin.P.tolist()),
             "balance_gate": m.stage.balance_gate.tolist()}
    return events + m.closing_events, res.to_json(), state, handled / pushes


def _same(diagnoser, log, sizes=(1,), min_share=0.4):
    """Both paths on one log; the fast one must have decided a good share of the pushes (else it tests
    nothing; the first engine.stages.WARMUP_S, and as much after a time gap, go through the stages)."""
    ev_slow, res_slow, st_slow, _ = _run(diagnoser, log, list(sizes), fast=False)
    ev_fast, res_fast, st_fast, share = _run(diagnoser, log, list(sizes), fast=True)
    assert ev_fast == ev_slow
    assert res_fast == res_slow
    assert st_fast == st_slow
    assert share > min_share, share
    return ev_fast, res_fast, st_fast


def _alarms(events):
    return [(e["class"], e["component"], e["kind"]) for e in events if e["event"] == "alarm"]


def test_a_leak_with_a_gap_missing_readings_and_replayed_samples(diagnoser, leak_with_holes):
    events, res, state = _same(diagnoser, leak_with_holes)
    assert [e["event"] for e in events] == ["gap", "detection", "alarm"]
    assert _alarms(events) == [("leakage", "chamber_p", "external")]
    det = events[1]
    assert 6.0 <= det["t"] <= 6.5 and det["t"] == events[2]["t"]
    assert state["out_of_order"] == 50 and state["gaps"] == 1
    assert state["mask"]["time gap"] > 0 and state["mask"]["missing samples"] == 5
    assert res["status"] == "faulty"


@pytest.mark.parametrize("sizes", [(1, 1, 3, 1, 250, 1, 7), (2,)])
def test_mixed_push_sizes_hand_over_between_the_paths(diagnoser, leak_with_holes, sizes):
    """Pushes longer than the fast path takes go through the stages: the state passes both ways."""
    events, _, _ = _same(diagnoser, leak_with_holes, sizes)
    assert _alarms(events) == [("leakage", "chamber_p", "external")]


def test_end_stop_contact_is_masked_alike(diagnoser, end_stops):
    events, res, state = _same(diagnoser, end_stops)
    assert state["mask"]["end-stop contact"] > 0.05 * state["n"]
    assert res["status"] == "healthy", events


def test_the_latch_and_re_arm_of_a_second_fault(diagnoser, two_faults):
    # after the leak is found, the statistics it keeps moving cross one after another: each
    # opens an isolation window (the stages' path) before the repeat is latched
    events, res, _ = _same(diagnoser, two_faults, min_share=0.2)
    labels = [f"{c}/{p}/{k}" for c, p, k in _alarms(events)]
    assert labels[0] == "leakage/chamber_p/external" and "sensor/position/stuck" in labels
    stuck = [e for e in events if e["event"] == "alarm"][labels.index("sensor/position/stuck")]
    assert stuck["t"] >= 25.0
    assert [f["class"] + "/" + f["component"] + "/" + f["kind"] for f in res["faults"]] == labels


def test_a_logged_supply_and_its_drop(diagnoser):
    log = _log(RIG, ("supply/supply/pressure_drop:100kPa@4",), duration=8.0, seed=4,
               channels=DEFAULT_CHANNELS + ("supply_pressure",))
    events, res, state = _same(diagnoser, log)
    assert "supply_pressure" in state["plaus_n"]
    assert res["status"] == "faulty" and res["faults"][0]["class"] == "supply"
    assert 4.0 <= res["faults"][0]["detected_s"] < 4.02


def _without(log, drop):
    name, channels, t, sig = log
    return name, [c for c in channels if c not in drop], t, {k: v for k, v in sig.items() if k not in drop}


def test_absent_channels_read_nan_alike(diagnoser):
    """No acceleration: the leak is found. No valve command either: the filter estimates the
    opening, and the seed rig's healthy model does not explain the log (a mismatch, then latched)."""
    log = _log(RIG, ("leakage/chamber_p/external:0.085mm^2@6",), duration=9.0)
    events, _, _ = _same(diagnoser, _without(log, ("acceleration",)))
    assert _alarms(events) == [("leakage", "chamber_p", "external")] and 6.0 <= events[-1]["t"] <= 6.5
    # armed 0.5-1.8 s, isolating 1.8-7.8 s (the 6 s window), then latched: the step goes on
    # without the CUSUMs, as the stages do (armed alone would be a share of 0.15)
    events, res, _ = _same(diagnoser, _without(log, ("valve_cmd", "acceleration")), min_share=0.2)
    assert [e["event"] for e in events] == ["detection", "mismatch"] and res["status"] == "error"


@pytest.fixture(scope="module", params=[False, True, "gated"], ids=["no-balance", "balance", "balance-gated"])
def mapped(request):
    """A calibration with the model-error map, fitted on healthy logs of a plant whose valve is not the model's;
    the same with the chambers' balance (engine.balance, on by default), the step's last column; and with its
    draw gate at 5 % of the valve's flow, so that the strokes of the logs compared are left out of it."""
    logs = []
    for i, seed in enumerate((31, 32)):
        log, _ = simulate(PLANT, SimConfig(profile=("track", "square")[i], duration_s=20.0, seed=seed, frequency_hz=0.4))
        logs.append((f"h{seed}", log.actuator(), None))
    cal, _ = calibrate(logs, RIG, opening=True, balance=bool(request.param))
    assert any(cal.norm(n).error_map is not None for n in ("kalman.pressure_p", "kalman.pressure_n"))
    assert cal.opening  # and the pressures against the opening (engine.opening), which the step computes too
    assert cal.balance == bool(request.param)
    if request.param == "gated":
        cal = replace(cal, balance_draw_max=0.05)
    return Diagnoser(replace(RIG, calibration=cal.to_dict()), load_rules(), keep_traces=False)


def test_the_model_error_map_path_whitens_alike(mapped):
    log = _holes(_log(PLANT, ("leakage/chamber_n/external:0.085mm^2@8",), duration=14.0, seed=90001, frequency_hz=0.4))
    events, res, state = _same(mapped, log)
    assert state["judged"][0] > 0  # the map's pass ran and counted the judged samples
    gate = state["balance_gate"]
    if len(gate) > balance.G_OUT:  # the balance's gate went on alike; at 5 % it left most of the log out
        assert gate[balance.G_N] > 0 and (gate[balance.G_MAX] > 0.1 or gate[balance.G_OUT] > 0.5 * gate[balance.G_N])
    alarms = [e for e in events if e["event"] == "alarm"]
    assert alarms and alarms[0]["class"] == "leakage" and 8.0 <= alarms[0]["t"] <= 9.0, alarms


@pytest.fixture(scope="module")
def kinematic():
    """A calibration with the kinematic residual (engine.kinematic), on healthy logs of every profile."""
    logs = []
    for i, profile in enumerate(("square", "sine", "track", "track-sine")):
        log, _ = simulate(RIG, SimConfig(profile=profile, duration_s=15.0, seed=40 + i))
        logs.append((f"h{i}", log.actuator(), None))
    cal, _ = calibrate(logs, RIG, opening=True)
    assert cal.kinematic and "kinematic.position" in cal.norms and cal.opening
    return Diagnoser(replace(RIG, calibration=cal.to_dict()), load_rules(), keep_traces=False)


def test_the_kinematic_residual_alike(kinematic):
    """The step runs the kinematic residual too: its alarm on an accelerometer fault, after a gap,
    missing readings and replayed samples, is the stages', and so is its state."""
    log = _holes(_log(RIG, ("sensor/acceleration/bias:3m/s^2@7",), duration=11.0, seed=90002))
    events, res, state = _same(kinematic, log, (1, 1, 5, 1, 2))
    assert state["kinematic"] is not None and state["kinematic"][0][0] > 0
    det = [e for e in events if e["event"] == "detection"]
    assert det and 7.0 <= det[0]["t"] <= 7.2, det
    assert _alarms(events)[0] == ("sensor", "acceleration", "bias")


def test_push_rows_is_push(diagnoser, leak_with_holes):
    """A stream's frames (rows and column indices, no dict) give what push gives."""
    name, channels, t, sig = leak_with_holes
    names = [c for c in channels if c != "time"]
    R = np.column_stack([sig[c] for c in names])
    cols = np.array([names.index(c) if c in names else -1 for c in INPUTS], dtype=np.int64)
    m = Monitor(diagnoser, name, channels, file="x")
    events = []
    for k in range(len(t)):
        events += m.push_rows(t[k:k + 1], R[k:k + 1], cols, names)
    res = m.close()
    ev, res_ref, _, _ = _run(diagnoser, leak_with_holes, [1], fast=False)
    assert events + m.closing_events == ev and res.to_json() == res_ref


UNITS = {"time": "ms", "position": "mm", "pressure_p": "barg", "pressure_n": "kPa", "acceleration": "g", "valve_cmd": "mV"}


def _session_run(log, fast, sizes, units=False):
    """A stream of several actuators fed ``sizes`` rows at a time (a datagram's frames); with
    ``units``, in the units of UNITS (the frame's conversion to SI: scale and offset)."""
    from pneudiag.stream.frames import parse_frame_option
    from pneudiag.stream.session import Session
    from pneudiag.units import UNITS as ALL_UNITS, unit_for

    def unit(ch):
        return UNITS[ch] if units else ("s" if ch == "time" else None)

    labels = [f"time[{unit('time')}]"] + [f"{a.name}.{ch}" + (f"[{unit(ch)}]" if unit(ch) else "")
                                          for a in log.actuators.values() for ch in a.signals]
    layout = parse_frame_option(",".join(labels), {"valve_null_V": log.metadata.get("valve_null_V", "")})
    cols = [(log.time_s, "time")] + [(v, ch) for a in log.actuators.values() for ch, v in a.signals.items()]
    rows = np.column_stack([(ALL_UNITS[unit(ch)] if ch == "time" else unit_for(ch, unit(ch))).from_si(v)
                            if unit(ch) else v for v, ch in cols])
    keep = np.ones(len(rows), bool)
    keep[3000:3040] = False  # a gap in every actuator
    rows = rows[keep]
    rows[4000:4003, 2] = np.nan  # a missing position of the first actuator
    session = Session({None: RIG}, load_rules(), "test", fast=fast)
    session.set_layout(layout)
    events, a, i, small = [], 0, 0, 0
    while a < len(rows):
        b = a + sizes[i % len(sizes)]
        events += session.feed(rows[a:b])
        a, i, small = b, i + 1, small + (b - a <= 256)
    results, closing = session.close()
    return events + closing, [r.to_json() for r in results], session, small


def test_a_stream_frame_of_every_actuator_in_one_call():
    """Session.feed of one frame at a time (one compiled call for all actuators) against the stages."""
    log, _ = simulate(RIG, SimConfig(profile="track", duration_s=9.0, seed=9, actuators=3,
                                     faults=(parse_fault("leakage/chamber_p/external:0.085mm^2@6"),)))
    for sizes in ([1], [1, 2, 1, 300, 1, 5]):
        ev_slow, res_slow, _, _ = _session_run(log, False, sizes)
        ev_fast, res_fast, session, small = _session_run(log, True, sizes)
        assert ev_fast == ev_slow and res_fast == res_slow
        assert session._frame is not None
        # armed until the leak's alarm at 6 s of 9 s; isolating and partly latched after it
        assert min(m._fast.handled for m in session.monitors.values()) > 0.4 * small
    ev_slow, res_slow, _, _ = _session_run(log, False, [1], units=True)
    ev_units, res_units, _, _ = _session_run(log, True, [1], units=True)
    assert ev_units == ev_slow and res_units == res_slow
    assert [(e["event"], e["actuator"]) for e in ev_units] == [(e["event"], e["actuator"]) for e in ev_fast]
    assert [e["event"] for e in ev_fast].count("gap") == 3
    alarms = [e for e in ev_fast if e["event"] == "alarm"]
    assert alarms and all(6.0 <= e["t"] <= 6.6 for e in alarms)
    assert {(e["class"], e["component"], e["kind"]) for e in alarms} == {("leakage", "chamber_p", "external")}


def test_the_nominal_filter_takes_exactly_its_layout_from_the_work_buffer():
    # NOMINAL_WORK is the size of NOMINAL_LAYOUT, the arrays _run_nominal takes in order: a buffer of
    # exactly that runs the filter as the allocating call does, and one float short raises instead of
    # reading past its end.
    from pneudiag.engine.ekf import NOMINAL_LAYOUT, NOMINAL_WORK, ekf_run_inputs, ekf_run_into
    from pneudiag.engine.generator import FilterTuning
    from pneudiag.engine.kalman import KalmanResidual
    from pneudiag.engine.pipeline import prepare
    from pneudiag.engine.workarrays import layout_size
    from pneudiag.model.actuator import ActuatorModel

    assert NOMINAL_WORK == layout_size(NOMINAL_LAYOUT) == 349
    log, _ = simulate(Rig(), SimConfig(profile="track", duration_s=1.0, seed=5))
    model = ActuatorModel(Rig())
    prep = prepare(log.actuator(), model)
    gen = KalmanResidual(model, prep.dt, prep.block.present, FilterTuning())
    b = prep.block
    n = len(b.t)
    nomask = np.zeros(n, dtype=np.bool_)
    z0, P0 = gen.run_full(b)[-2:]  # any state: both runs below start from it
    ref = ekf_run_inputs(b.u_open, np.empty(0), b.Y, gen.used, nomask, model.params, gen.F, gen.q, gen.r, z0.copy(),
                         P0.copy(), gen.dt, gen.scale, 0, -1, model.half_range_v, False)
    # (without a logged supply the plant-fault vector's copy is not taken)
    for size, ok in ((NOMINAL_WORK + gen.F.shape[0], True), (NOMINAL_WORK, True), (NOMINAL_WORK - 1, False)):
        z, P = z0.copy(), P0.copy()
        innov, svar, nis, zs = np.empty((n, 4)), np.empty((n, 4)), np.empty(n), np.empty((n, 5))
        W = np.empty(size)
        run = lambda: ekf_run_into(b.u_open, np.empty(0), b.Y, gen.used, nomask, model.params, gen.F, gen.q, gen.r,  # noqa: E731
                                   z, P, gen.dt, gen.scale, 0, -1, model.half_range_v, innov, svar, nis, np.empty(0), zs, W)
        if ok:
            run()
            np.testing.assert_array_equal(innov, ref[0])
            np.testing.assert_array_equal(z, ref[-2])
        else:
            with pytest.raises(ValueError, match="work buffer too short"):
                run()
