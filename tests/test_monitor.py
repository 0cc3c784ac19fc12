"""The streaming engine (engine.monitor): the result never depends on how a log is cut into
chunks; causal masks, time gaps, out-of-order samples, the latch rule; the compiled filter
continued chunk by chunk agrees with filterpy's step (the oracle)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pneudiag.engine.monitor import Monitor
from pneudiag.engine.pipeline import Diagnoser, prepare
from pneudiag.engine.rules import load_rules
from pneudiag.engine.stages import CausalMask
from pneudiag.model.params import Rig
from pneudiag.sim.faultspec import parse_fault
from pneudiag.sim.simulate import SimConfig, simulate

from holes import with_holes


@pytest.fixture(scope="module")
def diagnoser():
    return Diagnoser(Rig(), load_rules(), keep_traces=False)


def _log(fault: str | None, profile="square", duration=10.0, seed=3, **kw):
    faults = (parse_fault(fault),) if fault else ()
    log, _ = simulate(Rig(), SimConfig(profile=profile, duration_s=duration, seed=seed, faults=faults, **kw))
    act = log.actuator()
    return act.name, act.channels, act.time_s.copy(), {k: v.copy() for k, v in act.signals.items()}


@pytest.fixture(scope="module")
def faulty_log_with_gap():
    """A leak at 6 s; a 50-sample hole in time at 2 s, a missing pressure stretch, a missing row."""
    return with_holes(_log("leakage/chamber_p/external:0.085mm^2@6"))


@pytest.fixture(scope="module")
def end_stop_log():
    """Open-loop square wave strong enough to drive the piston into both end stops."""
    return _log(None, profile="square", duration=8.0, seed=5, amplitude_v=2.5, frequency_hz=0.25)


def _run(diagnoser, log, sizes, pipelined=False):
    name, channels, t, sig = log
    m = Monitor(diagnoser, name, channels, file="x", pipelined=pipelined)
    events, a, i = [], 0, 0
    while a < len(t):
        b = a + sizes[i % len(sizes)]
        events += m.push(t[a:b], {k: v[a:b] for k, v in sig.items()})
        a, i = b, i + 1
    res = m.close()
    return events + m.closing_events, res.to_json()


@pytest.mark.parametrize("size", [1, 7, 4096])
def test_chunk_size_never_changes_the_events_or_the_result(diagnoser, faulty_log_with_gap, end_stop_log, size):
    for log in (faulty_log_with_gap, end_stop_log):
        whole = _run(diagnoser, log, [len(log[2])])
        assert _run(diagnoser, log, [size]) == whole


@pytest.mark.parametrize("size", [7, 4096])
def test_the_pipelined_filter_gives_the_same_events_and_result(diagnoser, faulty_log_with_gap, end_stop_log, size):
    """analyze runs the filter over the next piece on a thread while it evaluates this one: the
    events (in the samples' order: the gap, the detection, the alarm) and the result are the same."""
    for log in (faulty_log_with_gap, end_stop_log):
        plain = _run(diagnoser, log, [size])
        piped = _run(diagnoser, log, [size], pipelined=True)
        assert piped == plain
    events, _ = _run(diagnoser, faulty_log_with_gap, [size], pipelined=True)
    assert [e["event"] for e in events] == ["gap", "detection", "alarm"]


def test_the_faulty_log_is_diagnosed_with_its_gap_reported(diagnoser, faulty_log_with_gap, end_stop_log):
    events, res = _run(diagnoser, faulty_log_with_gap, [len(faulty_log_with_gap[2])])
    kinds = [e["event"] for e in events]
    assert kinds == ["gap", "detection", "alarm"]
    gap, det, alarm = events
    assert gap["from_s"] == pytest.approx(1.999) and gap["to_s"] == pytest.approx(2.050)
    assert 6.0 <= det["t"] <= 6.5
    assert (alarm["class"], alarm["component"], alarm["kind"]) == ("leakage", "chamber_p", "external")
    assert alarm["t"] == det["t"] == alarm["detected_s"]
    assert res["status"] == "faulty" and "time gap" in res["masked_reasons"]
    assert any("restarted after 1 time gap" in n for n in res["notes"])
    # the end-stop log does touch the stops (so the property test covers contact) and stays healthy
    events, res = _run(diagnoser, end_stop_log, [len(end_stop_log[2])])
    assert res["masked_reasons"].get("end-stop contact", 0) > 0.05
    assert res["status"] == "healthy", events


@settings(max_examples=4, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.lists(st.integers(1, 3000), min_size=1, max_size=6))
def test_any_chunking_gives_the_whole_log_result(diagnoser, faulty_log_with_gap, sizes):
    assert _run(diagnoser, faulty_log_with_gap, sizes) == _run(diagnoser, faulty_log_with_gap, [len(faulty_log_with_gap[2])])


def test_the_end_stop_mask_is_causal_and_held_after_contact():
    dt = 1e-3
    x = np.concatenate([np.linspace(0.05, 0.0, 50), np.zeros(100), np.linspace(0.0, 0.1, 100)])
    Y = np.full((len(x), 4), 1.0)
    t = np.arange(len(x)) * dt
    m = CausalMask(0.2, dt, True)
    m.restart(-10.0, after_gap=False)  # start-up long past
    u = np.full(len(x), np.nan)  # no command: the limit-cycle test stays idle
    whole = m.push(t, x, u, Y)
    near = np.flatnonzero(x < 1e-3)
    assert not whole[: near[0]].any()  # nothing before the contact: the mask never looks ahead
    assert whole[near[0]: near[-1] + 51].all() and not whole[near[-1] + 52:].any()
    m2 = CausalMask(0.2, dt, True)
    m2.restart(-10.0, after_gap=False)
    pieces = np.concatenate([m2.push(t[a:a + 13], x[a:a + 13], u[a:a + 13], Y[a:a + 13]) for a in range(0, len(x), 13)])
    assert (pieces == whole).all()


def test_a_loop_in_a_limit_cycle_is_masked_and_counted_but_a_braked_step_is_not():
    dt = 1e-3
    t = np.arange(8000) * dt
    # 0-3 s: the valve banging limit to limit at 8 Hz (16 reversals a second); 3-5 s: tracking
    # within the valve's range; at 5 s a step that saturates one way for 0.3 s and brakes at the
    # other limit for 0.1 s, then tracking again
    u = 0.3 * np.sin(2 * np.pi * 0.5 * t)
    cycle = t < 3.0
    u[cycle] = np.where(np.sin(2 * np.pi * 8.0 * t[cycle]) >= 0, 1.0, -1.0)
    u[(t >= 5.0) & (t < 5.3)] = 1.0
    u[(t >= 5.3) & (t < 5.4)] = -1.0
    x = np.full(len(t), 0.1)  # mid-stroke: no contact
    Y = np.full((len(t), 4), 1.0)
    m = CausalMask(0.2, dt, True)
    m.restart(-10.0, after_gap=False)
    mask = m.push(t, x, u, Y)
    on = np.flatnonzero(mask)
    assert 0.2 < t[on[0]] < 0.6  # a few reversals in: causal, so not from the first sample
    assert mask[(t > 0.6) & (t < 3.0)].all()
    assert 3.0 < t[on[-1]] < 4.5  # released as the running rate decays after the cycle ends
    assert not mask[t >= 4.5].any()  # one saturated step braked at the other limit is no limit cycle
    assert m.counts["loop oscillation"] == len(on) and m.reasons(len(t))["loop oscillation"] > 0.3
    m2 = CausalMask(0.2, dt, True)
    m2.restart(-10.0, after_gap=False)
    pieces = np.concatenate([m2.push(t[a:a + 77], x[a:a + 77], u[a:a + 77], Y[a:a + 77]) for a in range(0, len(t), 77)])
    assert (pieces == mask).all()


def test_out_of_order_and_repeated_samples_are_dropped_and_counted(diagnoser):
    name, channels, t, sig = _log(None, duration=3.0)
    m = Monitor(diagnoser, name, channels)
    m.push(t[:1500], {k: v[:1500] for k, v in sig.items()})
    m.push(t[1400:1500], {k: v[1400:1500] for k, v in sig.items()})  # replayed: all 100 dropped
    m.push(t[1500:], {k: v[1500:] for k, v in sig.items()})
    res = m.close()
    assert m.out_of_order == 100 and res.samples == len(t)
    assert any("100 samples dropped" in n for n in res.notes)


def test_a_second_different_fault_later_is_reported(diagnoser):
    # A leak at 5 s, then the position sensor sticks at 25 s: the statistics the leak moved
    # are latched, the others re-armed, and the stuck sensor is reported as a second alarm.
    faults = (parse_fault("leakage/chamber_p/external:0.085mm^2@5"), parse_fault("sensor/position/stuck@25"))
    log, _ = simulate(Rig(), SimConfig(profile="track", duration_s=34.0, seed=3, faults=faults))
    act = log.actuator()
    m = Monitor(diagnoser, act.name, act.channels)
    events = m.push(act.time_s, act.signals)
    res = m.close()
    alarms = [e for e in events + m.closing_events if e["event"] == "alarm"]
    labels = [f"{e['class']}/{e['component']}/{e['kind']}" for e in alarms]
    assert labels[0] == "leakage/chamber_p/external" and 5.0 <= alarms[0]["t"] <= 5.5
    assert "sensor/position/stuck" in labels
    stuck = alarms[labels.index("sensor/position/stuck")]
    assert stuck["t"] >= 25.0
    assert [f.label for f in res.faults] == labels


def test_the_filter_continued_chunk_by_chunk_matches_filterpy_step(diagnoser):
    """The compiled kernel fed micro-batches from its last state against the filterpy oracle."""
    from pneudiag.logdata import ActuatorLog

    name, channels, t, sig = _log("valve/valve/null_shift:0.5V@1", duration=1.5)
    prep = prepare(ActuatorLog(name, t, sig), diagnoser.model)
    stage = diagnoser.residual_stage(prep.dt, prep.block.present)
    stage.start(prep.block)
    b = prep.block
    chunks = []
    for a in range(0, len(t), 37):
        from pneudiag.engine.generator import Block

        x, *_ = stage.push(Block(b.t[a:a + 37], b.u_open[a:a + 37], b.Y[a:a + 37], b.mask[a:a + 37]))
        chunks.append(x)
    x = np.concatenate(chunks)
    gen = stage.gen
    gen.reset(b)
    ref = np.array([gen.step(b.u_open[k], b.Y[k], bool(b.mask[k])) for k in range(len(t))])
    raw = np.column_stack([(ref[:, j] - diagnoser.calibration.norm(n).mean) / diagnoser.calibration.norm(n).std
                           for j, n in enumerate(gen.residual_names)])
    assert np.allclose(x, raw, rtol=1e-6, atol=1e-6)


def test_a_limit_cycle_is_reported_not_judged(diagnoser):
    # the valve driven limit to limit at 8 Hz for the whole log: a loop hunting in a limit cycle,
    # so nothing past the start-up is judged, and the log has no verdict (an error that says why)
    name, channels, t, sig = _log(None, profile="square", duration=4.0, seed=2, amplitude_v=5.0, frequency_hz=8.0)
    m = Monitor(diagnoser, name, channels, file="x")
    m.push(t, sig)
    res = m.close()
    assert res.masked_reasons["loop oscillation"] > 0.5
    assert any("control loop oscillated" in n and "limit cycle" in n for n in res.notes)
    assert res.status == "error" and not res.faults and "loop oscillation" in res.error
