"""One stream being watched: its layout, one Monitor per actuator (each with its own rig),
and the counts a dashboard and the summary show (samples, malformed, dropped, lag, latency).
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from ..engine.fastpath import DONE, GO_ARMED, GO_LATCHED, GO_NOT, INPUTS, NOT_HANDLED, Arena, frame_buffer, frame_step
from ..engine.monitor import ARMED, LATCHED, Monitor
from ..engine.pipeline import Diagnoser
from ..engine.result import ActuatorResult
from ..model.params import Rig
from .frames import Layout

SHOWN_MALFORMED = 3  # the first few malformed inputs are shown; all are counted
LATENCY_KEEP = 100_000  # the latest decision latencies kept for percentiles


@dataclass
class Counters:
    rows: int = 0
    malformed: int = 0
    dropped: int = 0  # samples lost because processing fell behind (the queue was full)
    malformed_shown: list[str] = field(default_factory=list)
    started: float = field(default_factory=time.monotonic)
    last_arrival: float | None = None
    lag_s: float = 0.0  # arrival to processing of the latest batch
    latencies: deque = field(default_factory=lambda: deque(maxlen=LATENCY_KEEP))


class Session:
    """Turns rows of a stream into events, one Monitor per actuator of the layout."""

    def __init__(self, rigs: dict[str | None, Rig], rules, source: str, keep_traces: bool = False, fast: bool = True):
        self.rigs, self.rules, self.source = rigs, rules, source
        self.layout: Layout | None = None
        self.monitors: dict[str, Monitor] = {}
        self.count = Counters()
        self.keep_traces = keep_traces
        self.fast = fast  # engine.fastpath: the armed step compiled, a frame of every actuator in one call
        self._frame: FrameFeed | None = None
        self._diagnosers: dict[int, Diagnoser] = {}
        for rig in rigs.values():
            if id(rig) not in self._diagnosers:
                self._diagnosers[id(rig)] = Diagnoser(rig, rules, keep_traces=keep_traces)

    def warm_up(self) -> None:
        """Load the compiled kernels before the source starts (engine.monitor.warm_up)."""
        from ..engine.monitor import warm_up

        warm_up(next(iter(self._diagnosers.values())))
        self.count.started = time.monotonic()  # a stale stream is counted from here

    def rig_for(self, actuator: str) -> Rig:
        return self.rigs.get(actuator) or self.rigs.get(None) or Rig()

    def set_layout(self, layout: Layout) -> None:
        """The stream's columns (a header, or --frame); a header repeated after a rotation is accepted
        when it names the same columns."""
        if self.layout is not None:
            if layout.labels != self.layout.labels:
                self.malformed(f"a new header with other columns ({','.join(layout.labels)[:80]}) ignored")
            return
        self.layout = layout
        unknown = set(self.rigs) - {None} - set(layout.actuators)
        if unknown:
            from ..errors import UsageError

            raise UsageError(f"--rig names actuator(s) {', '.join(sorted(unknown))} that the stream does not have "
                             f"(it has {', '.join(layout.actuators)})")
        null = layout.metadata.get("valve_null_V")
        for name, channels in layout.actuators.items():
            rig = self.rig_for(name)
            key = id(rig)
            if key not in self._diagnosers:
                self._diagnosers[key] = Diagnoser(rig, self.rules, keep_traces=self.keep_traces)
            self.monitors[name] = Monitor(self._diagnosers[key], name, channels, file=self.source,
                                          null_v=float(null) if null not in (None, "") else None,
                                          metadata=layout.metadata, keep_traces=self.keep_traces, fast=self.fast)

    def malformed(self, message: str, n: int = 1) -> None:
        self.count.malformed += n
        if len(self.count.malformed_shown) < SHOWN_MALFORMED:
            self.count.malformed_shown.append(message)

    def feed(self, rows: np.ndarray, arrivals: list[float] | None = None) -> list[dict]:
        """Rows (k, width) in the layout's units; returns the events every actuator raised."""
        if not len(rows):
            return []
        self.count.rows += len(rows)
        events = self._feed_frame(rows)
        if events is None:
            t, per = self.layout.split(rows)
            events = []
            for name, mon in self.monitors.items():
                events += mon.push(t, per.get(name, {}))
        now = time.monotonic()
        if arrivals:
            self.count.lag_s = now - arrivals[0]
            self.count.latencies.extend(now - a for a in arrivals)
        return events

    def _feed_frame(self, rows: np.ndarray) -> list[dict] | None:
        """A short block of rows (a datagram's frames) for every actuator in one compiled call
        (FrameFeed), once every monitor has started; None: feed them one by one."""
        if self._frame is None:
            if not self.monitors or any(m._fast is None for m in self.monitors.values()):
                return None
            self._frame = FrameFeed(self.layout, self.monitors)
        if len(rows) > self._frame.max_n:
            self._frame.dirty = True
            return None
        return self._frame.feed(rows)

    def close(self) -> tuple[list[ActuatorResult], list[dict]]:
        results, events = [], []
        for mon in self.monitors.values():
            results.append(mon.close())
            events += mon.closing_events
        return results, events

    def latency_ms(self) -> dict:
        if not self.count.latencies:
            return {}
        a = np.array(self.count.latencies) * 1e3
        return {"p50": round(float(np.percentile(a, 50)), 3), "p99": round(float(np.percentile(a, 99)), 3),
                "max": round(float(a.max()), 3)}

    def summary(self, results: list[ActuatorResult], interrupted: bool) -> dict:
        c = self.count
        return {"event": "summary", "source": self.source, "interrupted": interrupted,
                "samples": c.rows, "malformed": c.malformed, "dropped": c.dropped,
                "out_of_order": sum(m.out_of_order for m in self.monitors.values()),
                "gaps": sum(m.n_gaps for m in self.monitors.values()),
                "latency_ms": self.latency_ms(),
                "results": [r.to_json() for r in results]}


class FrameFeed:
    """Every actuator of a stream fed a block of rows in one call of engine.fastpath.frame_step:
    the rows converted to SI at once (si = value * scale + offset, units.Unit, per column), the
    monitors' states in one arena. A monitor the step cannot decide for (not armed, a gap, out of
    order) gets its columns through Monitor's own path, in the monitors' order as Session.feed."""

    def __init__(self, layout: Layout, monitors: dict[str, Monitor]):
        self.monitors = list(monitors.values())
        self.arena = Arena([m._fast for m in self.monitors])
        self.max_n = min(m._fast.max_n for m in self.monitors)
        w = layout.width
        self.scale, self.offset = np.ones(w), np.zeros(w)
        for s in [layout.time] + layout.specs:
            self.scale[s.index], self.offset[s.index] = s.unit.scale, s.unit.offset
        self.t_col = layout.time.index
        self.names = []  # per monitor: (channel, column) of its channels
        cols = []
        for name, mon in monitors.items():
            chans = {s.channel: s.index for s in layout.specs if s.actuator == name}
            self.names.append(list(chans.items()))
            cols.append([chans.get(ch, -1) for ch in INPUTS])
        self.cols = np.array(cols, dtype=np.int64).reshape(len(self.monitors), len(INPUTS))
        self.go = np.zeros(len(self.monitors), dtype=np.int8)  # what the compiled step may do (fastpath.GO_*)
        self.dirty = True  # go must be read again from the monitors' states
        self.codes = np.zeros(len(self.monitors), dtype=np.int64)
        self.buf = frame_buffer(self.max_n, w)
        self.supply = [m.supply_drop is not None for m in self.monitors]
        self.any_supply = any(self.supply)

    def feed(self, rows: np.ndarray) -> list[dict]:
        go = self.go
        if self.dirty:  # a monitor's state changes only on the stages' path
            for i, m in enumerate(self.monitors):
                go[i] = GO_ARMED if m.state == ARMED else GO_LATCHED if m.state == LATCHED else GO_NOT
            self.dirty = False
        a = self.arena
        rows = np.ascontiguousarray(rows, dtype=np.float64)  # the types warm_up compiled for
        left = frame_step(rows, self.scale, self.offset, self.t_col, self.cols, a.Fb, a.Ib, a.Bb, a.table, go, self.codes,
                          self.buf)
        if not left and not self.any_supply:
            return []  # every monitor decided, nothing crossed
        si = rows * self.scale + self.offset
        t = np.ascontiguousarray(si[:, self.t_col])
        events = []
        for i, m in enumerate(self.monitors):
            code = int(self.codes[i])
            if code == NOT_HANDLED:
                events += m._push(t, {ch: si[:, j].copy() for ch, j in self.names[i]})
            elif code != DONE or self.supply[i]:
                c = self.cols[i, 5]
                events += m._fast.after(code, t, si[:, c] if c >= 0 else None)
            if code != DONE:
                self.dirty = True
        return events
