"""The loop of `pneudiag watch`: drain the source's queue in micro-batches into the session.

Subclasses (the CLI) say what to do with events and messages; the loop itself ends at the
source's end, after ``exit_after_idle`` seconds without data, or on KeyboardInterrupt (Ctrl-C,
and SIGTERM as the CLI maps it), and in every case closes the monitors (a pending alarm is
isolated over its clipped window) so that the summary and the report see everything.
"""

from __future__ import annotations

import queue
import time

import numpy as np


BEHIND_S = 1.0  # a batch that waited longer than this: processing is behind the stream


class Runner:
    DRAIN = 2000  # queue items taken per micro-batch at most

    def __init__(self, session, sink, src, stale_after: float = 5.0, exit_after_idle: float | None = None):
        self.session, self.sink, self.src = session, sink, src
        self.stale_after, self.exit_after_idle = stale_after, exit_after_idle
        self.results = []
        self.end_error = None
        self.stale_said = False
        self.behind_said = False

    # -- what subclasses override ---------------------------------------------------------------
    def emit(self, ev: dict) -> None:
        pass

    def message(self, text: str) -> None:
        pass

    def started(self) -> None:
        pass

    def tick(self) -> None:
        pass

    def finished(self, results, interrupted: bool) -> None:
        pass

    # -- the loop -------------------------------------------------------------------------------
    def run(self) -> bool:
        """Until the stream ends; True if it was interrupted."""
        interrupted = False
        self.src.start()
        self.started()
        try:
            self._loop()
        except KeyboardInterrupt:
            interrupted = True
        finally:
            self.src.stop.set()
        results, events = self.session.close()
        for ev in events:
            self.emit(ev)
        self.results = results
        self.session.count.dropped = self.sink.dropped
        self.finished(results, interrupted)
        self.src.close()
        return interrupted

    def _loop(self) -> None:
        q = self.sink.q
        c = self.session.count
        while True:
            try:
                items = [q.get(timeout=0.1)]
            except queue.Empty:
                items = []
            while items and len(items) < self.DRAIN and q.qsize():  # (an empty queue's get_nowait raises: slower)
                try:
                    items.append(q.get_nowait())
                except queue.Empty:
                    break
            rows, arrivals = [], []
            done = False
            for kind, payload, at in items:
                if kind == "rows":
                    rows.append(payload)
                    arrivals.append(at)
                    continue
                self._feed(rows, arrivals)
                rows, arrivals = [], []
                if kind == "header":
                    self.session.set_layout(payload)
                    for n in payload.notes:
                        self.message(n)
                elif kind == "malformed":
                    msg, n = payload
                    if c.malformed < 3:
                        self.message(f"malformed input skipped: {msg}")
                    self.session.malformed(msg, n)
                elif kind == "info":
                    self.message(payload)
                elif kind == "end":
                    if payload:
                        self.end_error = payload
                    done = True
                    break
            self._feed(rows, arrivals)
            c.dropped = self.sink.dropped
            idle = time.monotonic() - (c.last_arrival if c.last_arrival is not None else c.started)
            if idle > self.stale_after and not self.stale_said:
                self.stale_said = True
                self.emit({"event": "stale", "t": None, "seconds_without_data": round(idle, 1)})
                self.message(f"stale stream: no data for {idle:.0f} s")
            # idle means nothing waiting either: a long isolation can hold the loop past the idle time
            # while the source's last rows sit in the queue (they arrived in time and are processed)
            if (self.exit_after_idle is not None and c.last_arrival is not None and idle > self.exit_after_idle
                    and not q.qsize()):
                done = True
            self.tick()
            if done:
                return

    def _feed(self, rows, arrivals) -> None:
        if not rows:
            return
        if self.session.layout is None:
            self.session.malformed("rows before the header", sum(len(r) for r in rows))
            return
        self.session.count.last_arrival = arrivals[-1]
        self.stale_said = False
        block = rows[0] if len(rows) == 1 else np.concatenate(rows)
        for ev in self.session.feed(block, arrivals):
            self.emit(ev)
        lag, c = self.session.count.lag_s, self.session.count
        if lag > BEHIND_S and not self.behind_said:
            self.behind_said = True
            self.emit({"event": "behind", "t": None, "lag_s": round(lag, 3), "dropped": self.sink.dropped})
            self.message(f"processing is {lag:.1f} s behind the stream ({self.sink.dropped} samples dropped so far)")
        elif lag < BEHIND_S / 2 and self.behind_said:
            self.behind_said = False
            self.message(f"caught up with the stream (dropped {self.sink.dropped} samples; {c.rows:,} processed)")


class Collecting(Runner):
    """A runner that keeps its events and messages (tests, benchmarks, embedding)."""

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.events: list[dict] = []
        self.messages: list[str] = []

    def emit(self, ev: dict) -> None:
        self.events.append(ev)

    def message(self, text: str) -> None:
        self.messages.append(text)
