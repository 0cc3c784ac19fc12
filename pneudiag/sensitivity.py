"""How small a sensor fault a calibrated rig finds: faults added to its own healthy logs.

A sensor fault changes what one channel reads, nothing else, so adding it to a healthy log's
channel gives the log the machine would have written with that fault. That is exact for a
sensor outside the position loop. For the position reading inside the loop the controller
would also follow the faulty reading and move the piston; the residuals see reading minus
truth either way, so the figure holds while the fault is small against the motion. No model
is involved: the figures are measured on the rig's own data, with all of the model error it
carries, through the same `Analyzer` as `analyze`. Plant faults (leaks, the valve, the
supply, friction) cannot be added to a measurement without a model, so they are not sized
here (benchmarks/detection.py sizes them on simulated plants).

The search, per fault: sizes on a ladder of factors of 2 around a reference size (the
detection benchmark's nominal one, scaled to the rig: a position bias of 1 % of the stroke,
30 kPa on a pressure, ...), from the reference down while every log finds the fault, or up
while some log misses it, up to ``MAX_FACTOR`` times the reference. A log finds it when its
first alarm comes at or after the onset (the fault starts at ``ONSET_FRACTION`` of the log,
or later if the start-up and the isolation's healthy baseline need it). What is reported:
the smallest size found in every log, the median delay there, and how often the report
named the channel (and the kind). A log that alarms without any fault says nothing about
sensitivity and is left out (with a note).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Callable, Iterable

import numpy as np

from .analysis import Analyzer
from .engine.rules import load_rules
from .faults import size_unit
from .logdata import ActuatorLog, Log
from .model.params import Rig

CHANNELS = ("position", "pressure_p", "pressure_n", "acceleration")
KINDS = ("bias", "drift", "gain", "noise")
ONSET_FRACTION = 0.4
MIN_BEFORE_S = 6.0  # start-up (0.5 s) and the isolation's healthy baseline before an onset (5 s)
MIN_AFTER_S = 3.0  # a log needs this much after the onset to show a slow fault
MAX_AFTER_S = 20.0  # and is cut this long after it (the cost of a search)
MIN_FACTOR, MAX_FACTOR = 2.0 ** -6, 8.0
MAX_LOGS = 3
NAMED_LOGS = 1  # logs the full report (isolation: ~5 s a log) is read from at the smallest size
NAMED_STEPS = 2
CHUNK_S = 0.5


def reference_size(rig: Rig, channel: str, kind: str) -> float:
    """The ladder's start: the detection benchmark's nominal size for this rig (SI)."""
    stroke = rig.cylinder.stroke_m
    if kind == "gain":
        return 0.3 if channel == "acceleration" else 0.1  # +30 % / +10 % reads that much high
    table = {
        "position": {"bias": 0.01 * stroke, "drift": 0.002 * stroke, "noise": 10.0 * rig.sensors.position_noise_m},
        "pressure_p": {"bias": 30e3, "drift": 6e3, "noise": 5e3},
        "pressure_n": {"bias": 30e3, "drift": 6e3, "noise": 5e3},
        "acceleration": {"bias": 3.0, "drift": 0.3, "noise": 0.5},
    }
    return table[channel][kind]


def add_sensor_fault(act: ActuatorLog, channel: str, kind: str, size_si: float, onset_s: float,
                     rng: np.random.Generator) -> ActuatorLog:
    """The actuator's channels with one sensor fault from ``onset_s`` on (as the simulator
    applies it: a bias adds, a drift adds size * (t - onset), a gain scales the reading, noise
    adds a normal deviate of that standard deviation)."""
    t = act.time_s
    y = np.array(act[channel], dtype=float)
    on = t >= onset_s
    if kind == "bias":
        y[on] += size_si
    elif kind == "drift":
        y[on] += size_si * (t[on] - onset_s)
    elif kind == "gain":
        y[on] *= 1.0 + size_si
    elif kind == "noise":
        y[on] += size_si * rng.standard_normal(int(on.sum()))
    else:
        raise ValueError(f"sensor fault kind {kind!r} is not sized here")
    return replace(act, signals={**act.signals, channel: y})


@dataclass
class Sensitivity:
    """One sensor fault's smallest size found in every log tried (None: not up to MAX_FACTOR x)."""

    fault: str  # sensor/CHANNEL/KIND
    reference_si: float
    smallest_si: float | None
    unit: str
    scale: float  # SI per display unit
    logs: int  # logs the size was found in (all of those tried)
    median_delay_s: float | None = None
    named_logs: int = 0  # logs whose full report was read at that size (NAMED_LOGS)
    named_channel: float | None = None  # share of those whose report named the channel
    named_kind: float | None = None  # ... and the kind
    named_from_si: float | None = None  # the smallest size tried at which every named log named the channel
    missed_at_reference: list[str] = field(default_factory=list)  # logs that missed it at the reference size
    tried: list[tuple[float, bool]] = field(default_factory=list)  # (size SI, found in every log)

    def to_dict(self) -> dict:
        def num(v, d=6):
            return None if v is None or not math.isfinite(v) else round(float(v), d)
        return {
            "fault": self.fault, "unit": self.unit,
            "smallest": num(None if self.smallest_si is None else self.smallest_si / self.scale),
            "reference": num(self.reference_si / self.scale),
            "smallest_x_reference": num(None if self.smallest_si is None else self.smallest_si / self.reference_si),
            "median_delay_s": num(self.median_delay_s, 4), "named_channel": num(self.named_channel, 3),
            "named_kind": num(self.named_kind, 3), "logs": self.logs, "named_logs": self.named_logs,
            "channel_named_from": num(None if self.named_from_si is None else self.named_from_si / self.scale),
            "missed_at_reference": self.missed_at_reference,
        }


@dataclass
class _Case:
    name: str
    act: ActuatorLog
    onset_s: float
    null_v: float | None  # the log's declared valve null (metadata), as `analyze` reads it
    dt: float  # the median sample interval


def _cases(logs: Iterable[tuple[str, ActuatorLog, float | None]], max_logs: int) -> tuple[list[_Case], list[str]]:
    """The logs long enough for an onset with MIN_BEFORE_S before it and MIN_AFTER_S after,
    longest first, each cut MAX_AFTER_S after its onset."""
    cases, notes = [], []
    for name, act, null_v in logs:
        t = act.time_s
        if len(t) < 2:
            continue
        dur = float(t[-1] - t[0])
        onset = float(t[0]) + max(ONSET_FRACTION * dur, MIN_BEFORE_S)
        if float(t[-1]) - onset < MIN_AFTER_S:
            notes.append(f"{name}: too short for a fault with {MIN_BEFORE_S:g} s before and {MIN_AFTER_S:g} s after it")
            continue
        keep = t <= onset + MAX_AFTER_S
        cut = replace(act, time_s=t[keep], signals={k: v[keep] for k, v in act.signals.items()})
        cases.append(_Case(name, cut, onset, null_v, float(np.median(np.diff(cut.time_s)))))
    cases.sort(key=lambda c: -c.act.n_samples)
    return cases[:max_logs], notes


def _analyse(analyzer: Analyzer, act: ActuatorLog, case: _Case):
    """The whole report, as `analyze` gives it (isolation included)."""
    meta = {} if case.null_v is None else {"valve_null_V": repr(float(case.null_v))}
    log = Log(source=case.name, time_s=act.time_s, actuators={act.name: act}, metadata=meta)
    return next(iter(analyzer.analyze_log(log, case.name)))


def _first_detection(analyzer: Analyzer, act: ActuatorLog, case: _Case) -> float | None:
    """The time of the first alarm, or None: the log pushed through the engine in pieces of
    CHUNK_S, stopping at the first detection, before its isolation (which costs most of an
    alarmed log's analysis). The engine's events do not depend on the pieces (tests/test_monitor.py)."""
    from .engine.monitor import Monitor

    mon = Monitor(analyzer.diagnoser, act.name, act.channels, file=case.name, null_v=case.null_v)
    t = act.time_s
    step = max(1, int(round(CHUNK_S / case.dt)))
    for lo in range(0, len(t), step):
        for ev in mon.push(t[lo:lo + step], {k: v[lo:lo + step] for k, v in act.signals.items()}):
            if ev["event"] == "detection":
                return float(ev["t"])
    return None


def sensor_sensitivity(rig: Rig, logs: Iterable[tuple[str, ActuatorLog, float | None]], *, channels: Iterable[str] = CHANNELS,
                       kinds: Iterable[str] = KINDS, max_logs: int = MAX_LOGS, seed: int = 0,
                       progress: Callable[[str], None] | None = None) -> tuple[list[Sensitivity], list[str]]:
    """The smallest sensor faults ``rig`` (calibrated) finds in ``logs`` (name, ActuatorLog,
    the valve null its metadata declares or None): one Sensitivity per channel present and
    kind, and notes on logs left out."""
    from .engine.calibration import calibration_for

    if not calibration_for(rig).calibrated:
        raise ValueError("the rig has no calibration: sensitivity is that of calibrated thresholds (pneudiag fit)")
    analyzer = Analyzer(rig, load_rules(), keep_traces=False)
    cases, notes = _cases(logs, max_logs)
    clean = []
    for c in cases:  # a log that alarms with no fault added says nothing about sensitivity
        t_alarm = _first_detection(analyzer, c.act, c)
        if t_alarm is not None:
            notes.append(f"{c.name}: left out: it alarms without a fault added (at {t_alarm:.3f} s)")
        else:
            clean.append(c)
    out: list[Sensitivity] = []
    if not clean:
        notes.append("no healthy log to add faults to: sensitivity not measured")
        return out, notes
    unknown = sorted(set(channels) - set(CHANNELS))
    if unknown:
        raise ValueError(f"no sensor channel {', '.join(unknown)} (one of {', '.join(CHANNELS)})")
    present = [ch for ch in CHANNELS if ch in set(channels) and all(c.act.has(ch) for c in clean)]
    for ch in present:
        for kind in kinds:
            if progress is not None:
                progress(f"sensor/{ch}/{kind}")
            out.append(_search(analyzer, rig, clean, ch, kind, seed))
    return out, notes


def _found(analyzer: Analyzer, cases: list[_Case], ch: str, kind: str, size: float, seed: int,
           missed: list[str] | None = None) -> list[float] | None:
    """The delays after the onset in each log with the fault added, or None if a log misses it
    (with ``missed``, every log is tried and those that miss are listed there)."""
    delays = []
    for i, c in enumerate(cases):
        t_alarm = _first_detection(analyzer, _faulty(c, ch, kind, size, seed, i), c)
        if t_alarm is None or t_alarm < c.onset_s - 0.5 * c.dt:
            if missed is None:
                return None  # one miss decides: the size is not found in every log
            missed.append(c.name)
            continue
        delays.append(t_alarm - c.onset_s)
    return None if missed else delays


def _faulty(c: _Case, ch: str, kind: str, size: float, seed: int, i: int) -> ActuatorLog:
    rng = np.random.default_rng([seed, i, CHANNELS.index(ch), KINDS.index(kind)])
    return add_sensor_fault(c.act, ch, kind, size, c.onset_s, rng)


def _search(analyzer: Analyzer, rig: Rig, cases: list[_Case], ch: str, kind: str, seed: int) -> Sensitivity:
    ref = reference_size(rig, ch, kind)
    unit = size_unit("sensor", ch, kind)
    s = Sensitivity(f"sensor/{ch}/{kind}", ref, None, unit.name, unit.scale, 0)

    def trial(factor):
        delays = _found(analyzer, cases, ch, kind, ref * factor, seed, s.missed_at_reference if factor == 1.0 else None)
        s.tried.append((ref * factor, delays is not None))
        return delays

    best = None
    factor = 1.0
    delays = trial(factor)
    if delays is not None:
        best = (factor, delays)
        while factor / 2 >= MIN_FACTOR:
            delays = trial(factor / 2)
            if delays is None:
                break
            factor /= 2
            best = (factor, delays)
    else:
        while factor * 2 <= MAX_FACTOR:
            factor *= 2
            delays = trial(factor)
            if delays is not None:
                best = (factor, delays)
                break
    if best is None:
        return s
    factor, delays = best
    s.smallest_si, s.logs, s.median_delay_s = ref * factor, len(cases), float(np.median(delays))
    # What the report names: the whole analysis, isolation included (most of an alarmed log's
    # cost), on the longest NAMED_LOGS logs; at the smallest size found, and if the channel is
    # not named there, at up to NAMED_STEPS doublings of it (a fault just past its threshold
    # carries the least evidence of what it is).
    named = cases[:NAMED_LOGS]
    s.named_logs = len(named)
    size = s.smallest_si
    for step in range(NAMED_STEPS + 1):
        chan = kinds = 0
        for i, c in enumerate(named):
            res = _analyse(analyzer, _faulty(c, ch, kind, size, seed, i), c)
            hit = next((f for f in res.faults if f.detected_s >= c.onset_s - 1e-9), None)
            if hit is not None and hit.cls == "sensor" and hit.component == ch:
                chan += 1
                kinds += hit.kind == kind
        if step == 0:
            s.named_channel, s.named_kind = chan / len(named), kinds / len(named)
        if chan == len(named):
            s.named_from_si = size
            break
        size *= 2.0
        if size > ref * MAX_FACTOR:
            break
    return s
