"""One stream being watched: its layout, one Monitor per actuator (each with its own rig),
and the counts a dashboard and the summary show (samples, malformed, dropped, lag, latency).
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from ..engine.monitor import Monitor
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

    def __init__(self, rigs: dict[str | None, Rig], rules, source: str, keep_traces: bool = False):
        self.rigs, self.rules, self.source = rigs, rules, source
        self.layout: Layout | None = None
        self.monitors: dict[str, Monitor] = {}
        self.count = Counters()
        self.keep_traces = keep_traces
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
                                          metadata=layout.metadata, keep_traces=self.keep_traces)

    def malformed(self, message: str, n: int = 1) -> None:
        self.count.malformed += n
        if len(self.count.malformed_shown) < SHOWN_MALFORMED:
            self.count.malformed_shown.append(message)

    def feed(self, rows: np.ndarray, arrivals: list[float] | None = None) -> list[dict]:
        """Rows (k, width) in the layout's units; returns the events every actuator raised."""
        if not len(rows):
            return []
        self.count.rows += len(rows)
        t, per = self.layout.split(rows)
        events = []
        for name, mon in self.monitors.items():
            events += mon.push(t, per.get(name, {}))
        now = time.monotonic()
        if arrivals:
            self.count.lag_s = now - arrivals[0]
            self.count.latencies.extend(now - a for a in arrivals)
        return events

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
