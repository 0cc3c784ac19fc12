"""Live diagnosis of one actuator in bounded memory: ``push(t, signals) -> events``, ``close() -> result``.

The one engine behind `analyze` (a whole log, or a file's row batches, pushed through it) and
`watch` (a stream's micro-batches). It holds the state of every stage (engine.stages: the
causal mask, the Kalman filter, the CUSUMs) and a ring buffer of the last ``lookback_s``
seconds that onset estimation and isolation look back into; the result never depends on how
the samples were cut into chunks (tests/test_monitor.py).

Start-up. The sample time ``dt`` and the filter's initial state are taken from the first
``WARMUP_S`` of samples (the stretch the start-up mask hides anyway): the samples are held
until that much has arrived, then processed.

Time. A sample whose time is not after the last accepted one is dropped and counted
(out of order). An interval longer than ``GAP_FACTOR`` x dt is a time gap: the filter is
restarted from the next sample's readings and its start-up masked again; the CUSUMs hold.

Speed. Once started, a push the monitor can decide alone (armed or latched, in order, no time
gap, at most a few hundred samples: `watch`'s one frame per datagram) runs all the stages in one
compiled call on their own state (engine.fastpath); anything else goes through the stages below,
which continue from the same state. Either way the result is the same (tests/test_fastpath.py).

Alarms, the latch and re-arm rule (the same in both modes):
1. armed: the first statistic to cross its threshold raises a *detection* (event
   ``detection``, at once). Every other statistic crossing within ``NEAR_S`` of it is noted.
2. isolating: when the isolation window (``rules.settings.isolation_window_s`` after the
   detection) has filled, or at ``close()`` with the window clipped, the candidate faults are
   fitted over it (Diagnoser._isolate).
3. latch: the statistics that crossed in this episode are latched: they never alarm again in
   this run (the fault found persists, and the healthy model's residuals stay off while it
   does). Every other statistic is re-armed, restarted at zero at the window's end.
4. A fault not reported yet for this actuator becomes an ``alarm`` event and a finding; the
   same fault again (a persisting fault that reached another statistic) is counted as a
   repeat, not reported again. So a second, different fault later on is reported when it
   moves a statistic the first did not, and an actuator is isolated at most once per
   statistic (bounded work however long a fault persists).
5. No fault of the rules explains the *first* alarm: the verdict is the model mismatch
   (status ``error``, as `analyze` reports it) and the monitor latches every statistic: the
   model does not describe this machine, so later alarms would say nothing new. A later
   unexplained alarm after a fault was found is counted (``unexplained``).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from .generator import Block
from .lpv import SENSORS
from .result import ActuatorResult, Finding, Traces
from .stages import WARMUP_S
from .supply import SupplyDrop

GAP_FACTOR = 1.5  # as io.read's default: an interval this many dt long skipped at least one sample
NEAR_S = 0.5  # crossings this soon after the first are reported with it (Finding.residuals)
LOOKBACK_S = 60.0
PIPELINE_DEPTH = 2  # Monitor(pipelined=True): pieces the filter thread may be ahead of the evaluation
OUTSIDE_NOTE = 0.05  # say so when more of a log than this lies outside the calibrated operating range
MAX_GAPS_KEPT = 100
BASELINE_S = 5.0  # isolate.BASELINE_S: healthy readings before the onset for the signal tests

ARMED, ISOLATING, LATCHED = "armed", "isolating", "latched"


class History:
    """Ring buffer of the last ``cap`` samples (t, u_open, Y, mask, prior states), absolute indices."""

    def __init__(self, cap: int, nz: int, has_supply: bool = False):
        self.cap = cap
        self.supply = np.full(cap, np.nan) if has_supply else None  # the logged supply, the model's input
        self.t = np.empty(cap)
        self.u = np.empty(cap)
        self.Y = np.empty((cap, 4))
        self.mask = np.empty(cap, dtype=bool)
        self.zs = np.empty((cap, nz))
        self._end = np.zeros(1, dtype=np.int64)  # an array: engine.fastpath's step appends in place

    @property
    def end(self) -> int:
        """Absolute index one past the newest sample."""
        return int(self._end[0])

    @end.setter
    def end(self, value: int) -> None:
        self._end[0] = value

    @property
    def oldest(self) -> int:
        return max(0, self.end - self.cap)

    def append(self, t, u, Y, mask, zs, supply=None) -> None:
        n = len(t)
        assert n <= self.cap
        # At most two contiguous stretches of the ring (before and after its wrap): slice copies,
        # not an index array per sample (a tenth of the cost on analyze's 15 000-sample pieces).
        a = self.end % self.cap
        first = min(n, self.cap - a)
        for lo, hi, src in ((a, a + first, slice(0, first)), (0, n - first, slice(first, n))):
            if hi <= lo:
                continue
            self.t[lo:hi], self.u[lo:hi], self.Y[lo:hi], self.mask[lo:hi], self.zs[lo:hi] = (
                t[src], u[src], Y[src], mask[src], zs[src])
            if self.supply is not None:
                self.supply[lo:hi] = supply if np.ndim(supply) == 0 else np.asarray(supply)[src]
        self.end += n

    def slice(self, a: int, b: int):
        a = max(a, self.oldest)
        idx = np.arange(a, b) % self.cap
        supply = None if self.supply is None else self.supply[idx]
        return a, Block(self.t[idx], self.u[idx], self.Y[idx], self.mask[idx], supply), self.zs[idx]


@dataclass
class Episode:
    """One alarm: its first crossing (residual, kind, onset, alarm index) and those near it."""

    first: tuple
    hits: list = field(default_factory=list)
    due: int = 0  # absolute index at which the isolation window is full


class Monitor:
    """Diagnoses one actuator's samples as they come (module docstring)."""

    def __init__(self, diagnoser, actuator: str, channels, *, file: str = "<stream>", null_v: float | None = None,
                 metadata: dict | None = None, keep_traces: bool = False, lookback_s: float = LOOKBACK_S,
                 pipelined: bool = False, fast: bool = True):
        from .pipeline import Plausibility

        self.diag, self.model = diagnoser, diagnoser.model
        self.actuator, self.file = actuator, file
        self.signal_channels = [ch for ch in channels if ch != "time"]
        self.channels = [ch for ch in ("valve_cmd",) + SENSORS if ch in self.signal_channels]
        self.null = self.model.null_v if null_v is None else null_v
        self.metadata = dict(metadata or {})
        self.keep_traces = keep_traces
        self.lookback_s = lookback_s
        self.present = np.array([ch in self.signal_channels for ch in SENSORS])
        self.plaus = Plausibility()
        # A logged supply is the model's input, and a drop of it is read off the channel (engine.supply).
        self.has_supply = "supply_pressure" in self.signal_channels
        self.supply_drop = (SupplyDrop(self.model.p_supply, self.model.p_atm, diagnoser.rig.sensors.pressure_noise_Pa)
                            if self.has_supply else None)
        self._pending: list[tuple[np.ndarray, dict]] = []  # held until WARMUP_S has arrived
        self.started = False
        self.dt = float("nan")
        # n: samples accepted and processed; the times of the last accepted sample, of the last
        # processed one, and of the end: arrays, which engine.fastpath's compiled step updates
        self._count = np.zeros(1, dtype=np.int64)
        self._times = np.array([-np.inf, np.nan, np.nan])
        self.t_first: float | None = None
        self.out_of_order = 0
        self.gaps: list[tuple[float, float]] = []  # the first MAX_GAPS_KEPT
        self.n_gaps = 0
        self.state = ARMED
        self.episode: Episode | None = None
        self.repeats = 0
        self.findings: list[Finding] = []
        self.detections = 0
        self.unexplained = 0
        self.error: str | None = None
        self.isolated = False
        self._traces: list = []
        self.notes: list[str] = []
        # Pipelined (analyze): the compiled filter over the newest pieces runs on a thread (it holds
        # no interpreter lock) while this thread evaluates the pieces before them (PIPELINE_DEPTH
        # behind); the events of a push then come with a later push or at close(). Not for watch,
        # whose decisions must not wait.
        self._pool = None
        if pipelined:
            from concurrent.futures import ThreadPoolExecutor

            self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix=f"pneudiag-filter-{actuator}")
        self._inflight: deque = deque()  # pieces submitted to the filter, not yet evaluated, oldest first
        # The armed (or latched) step in one compiled call (engine.fastpath), once started; not
        # with traces (kept per piece by the stages) nor pipelined (analyze's whole-log pushes
        # gain nothing from it).
        self.fast = fast and not keep_traces and not pipelined
        self._fast = None

    @property
    def n(self) -> int:
        return int(self._count[0])

    @n.setter
    def n(self, value: int) -> None:
        self._count[0] = value

    @property
    def t_last(self) -> float:
        return float(self._times[0])

    @t_last.setter
    def t_last(self, value: float) -> None:
        self._times[0] = value

    @property
    def last_processed_t(self) -> float:
        return float(self._times[1])

    @last_processed_t.setter
    def last_processed_t(self, value: float) -> None:
        self._times[1] = value

    @property
    def t_end(self) -> float:
        return float(self._times[2])

    @t_end.setter
    def t_end(self, value: float) -> None:
        self._times[2] = value

    # -- input ------------------------------------------------------------------------------
    def push(self, t, signals: dict) -> list[dict]:
        """Samples (t (n,) in s, each channel (n,) in SI); returns the events they raised."""
        if self._fast is not None and self.state != ISOLATING:  # armed or latched (engine.fastpath)
            events = self._fast.push(t, signals)
            if events is not None:
                return events
        return self._push(t, signals)

    def push_rows(self, t, R: np.ndarray, cols: np.ndarray, names: list[str]) -> list[dict]:
        """``push`` of rows R (n, k) in SI whose columns are the channels ``names``; ``cols`` (6,)
        the column of each of engine.fastpath.INPUTS (-1: none). A stream's frame, without a dict."""
        if self._fast is not None and self.state != ISOLATING and 0 < len(t) <= self._fast.max_n:
            events = self._fast.rows(t, R, cols)
            if events is not None:
                return events
        return self._push(t, {ch: R[:, j] for j, ch in enumerate(names)})

    def _push(self, t, signals: dict) -> list[dict]:
        t = np.asarray(t, dtype=float)
        if not len(t):
            return []
        in_order = t[0] > self.t_last and (len(t) == 1 or bool((t[1:] > t[:-1]).all()))  # NaN compares False
        if not in_order:
            keep = np.isfinite(t)
            run = np.maximum.accumulate(np.concatenate([[self.t_last], np.where(keep, t, -np.inf)]))
            keep &= t > run[:-1]
        if not in_order and not keep.all():
            self.out_of_order += int((~keep).sum())
            t = t[keep]
            signals = {k: np.asarray(v, dtype=float)[keep] for k, v in signals.items()}
        if not len(t):
            return []
        self.t_last = float(t[-1])
        sig = {ch: np.asarray(signals[ch], dtype=float) for ch in self.signal_channels if ch in signals}
        for ch in self.signal_channels:  # a channel missing from a chunk reads NaN there
            sig.setdefault(ch, np.full(len(t), np.nan))
        if self.t_first is None:
            self.t_first = float(t[0])
        if not self.started:
            self._pending.append((t, sig))
            if t[-1] - self.t_first < WARMUP_S:
                return []
            return self._start()
        return self._process(t, sig)

    def _start(self, at_close: bool = False) -> list[dict]:
        from .pipeline import engine_arrays
        from .stages import CausalMask

        t = np.concatenate([p[0] for p in self._pending])
        sig = {ch: np.concatenate([p[1][ch] for p in self._pending]) for ch in self.signal_channels}
        self._pending = []
        if len(t) < 2:
            return []
        j = int(np.searchsorted(t - t[0], WARMUP_S, side="left"))
        j = min(max(j, 1), len(t) - 1)
        self.dt = float(np.median(np.diff(t[: j + 1])))
        self.started = True
        self.stage = self.diag.residual_stage(self.dt, self.present)
        self.names = self.stage.names
        self.cusum = self.diag.cusum_stage(self.names)
        self.masker = CausalMask(self.model.stroke, self.dt, "position" in sig, self.diag.calibration.end_stops)
        self.masker.restart(float(t[0]), after_gap=False)
        u, Y = engine_arrays({k: v[: j + 1] for k, v in sig.items()}, j + 1, self.model, self.null)
        self.stage.start(Block(t[: j + 1], u, Y, np.zeros(j + 1, dtype=bool)))
        self.cap = int(self.lookback_s / self.dt) + 1
        self.hist = History(self.cap, len(self.stage.z), self.has_supply)
        self.iso_n = int(self.diag.rules.settings.isolation_window_s / self.dt)
        self.near_n = int(NEAR_S / self.dt)
        self.back_n = max(int(self.diag.rules.settings.pre_onset_s / self.dt), int(BASELINE_S / self.dt))
        self.last_processed_t = float(t[0]) - self.dt
        self._peak = np.zeros((len(self.names), 3))  # g / h since the last snapshot
        self.latched = np.zeros((len(self.names), 3), dtype=bool)
        events = self._process(t, sig)
        if self.fast:
            from .fastpath import FastPath

            self._fast = FastPath(self)
        return events

    def _process(self, t, sig) -> list[dict]:
        events = []
        step = max(1, self.cap // 4)  # the ring buffer always holds what an isolation looks back into
        # Split at time gaps, then into pieces the ring buffer holds.
        if len(t) == 1:
            holes = [0] if t[0] - self.last_processed_t > GAP_FACTOR * self.dt else []
        else:
            holes = np.flatnonzero(np.diff(np.concatenate([[self.last_processed_t], t])) > GAP_FACTOR * self.dt).tolist()
        bounds = sorted(set([0, len(t)] + holes))
        for a, b in zip(bounds[:-1], bounds[1:]):
            if a in holes:
                events += self._drain()  # events keep the samples' order
                events.append(self._restart(float(t[a - 1]) if a else self.last_processed_t, float(t[a])))
            for c in range(a, b, step):
                d = min(b, c + step)
                events += self._piece(t[c:d], {k: v[c:d] for k, v in sig.items()})
        self.last_processed_t = float(t[-1])
        return events

    def _restart(self, t_before: float, t0: float) -> dict:
        """A time gap: the filter starts again from the next readings (module docstring)."""
        self.n_gaps += 1
        if len(self.gaps) < MAX_GAPS_KEPT:  # bounded over days of streaming
            self.gaps.append((t_before, t0))
        self._restart_pending = True
        self.masker.restart(t0, after_gap=True)
        return {"event": "gap", "t": t0, "actuator": self.actuator, "from_s": t_before, "to_s": t0}

    def _piece(self, t, sig) -> list[dict]:
        from .pipeline import engine_arrays

        n = len(t)
        u, Y = engine_arrays(sig, n, self.model, self.null)
        restart = getattr(self, "_restart_pending", False)
        self._restart_pending = False
        mask = self.masker.push(t, sig.get("position"), u, Y)
        self.plaus.push(sig, self.model.p_atm)
        supply = sig.get("supply_pressure") if self.has_supply else None
        block = Block(t, u, Y, mask, supply)
        first = Block(t[:1], u[:1], Y[:1], np.zeros(1, dtype=bool)) if restart else None
        if self._pool is None:
            return self._finish_piece(t, sig, block, self.stage.run_filter(block, first), restart)
        self._inflight.append((t, sig, block, self._pool.submit(self.stage.run_filter, block, first), restart))
        # Evaluate the oldest pieces while the filter runs over the newer ones. PIPELINE_DEPTH pieces
        # stay queued for the filter: with one, the filter thread idled whenever evaluating a piece
        # took longer than filtering the next (a chunk is cut into pieces of unequal size).
        events = []
        while len(self._inflight) > PIPELINE_DEPTH:
            events += self._drain_one()
        return events

    def _drain_one(self) -> list[dict]:
        t, sig, block, job, restart = self._inflight.popleft()
        return self._finish_piece(t, sig, block, job.result(), restart)

    def _drain(self) -> list[dict]:
        """Evaluate every piece whose filter is running or done (pipelined), oldest first."""
        events = []
        while self._inflight:
            events += self._drain_one()
        return events

    def _finish_piece(self, t, sig, block, filtered, restart) -> list[dict]:
        n = len(t)
        u, mask, supply = block.u_open, block.mask, block.supply
        x, zs, _, _ = self.stage.finish(block, filtered, restart)
        if self.supply_drop is not None:
            self.supply_drop.push(t, supply)
        k0 = self.n
        self.hist.append(t, u, block.Y, mask, zs, supply)
        self.n += n
        self.t_end = float(t[-1])
        if self.keep_traces:
            self._traces.append([k0, t, sig, x, mask, None])
        return self._evaluate(x, mask, k0)

    # -- detection and the latch rule ------------------------------------------------------
    def _cusum(self, x, mask, a, pos, end):
        hits, peak, stats = self.cusum.push(x[pos:end], mask[pos:end], a, keep=self.keep_traces)
        np.maximum(self._peak, peak, out=self._peak)
        if self.keep_traces:
            self._traces.append([a, None, None, None, None, stats])
        return hits

    def _evaluate(self, x, mask, k0, armed: list | None = None) -> list[dict]:
        """The latch rule over a piece. ``armed``: the crossings the armed CUSUMs already found over
        the whole piece (engine.fastpath ran them, in the ARMED state, from the piece's start)."""
        events = []
        n = len(mask)
        pos = 0
        while pos < n:
            a = k0 + pos
            if self.state == ARMED:
                if armed is not None:
                    hits, armed = armed, None
                else:
                    hits = self._cusum(x, mask, a, pos, n)
                if not hits:
                    break
                first = hits[0]
                self.detections += 1
                self.episode = Episode(first, [h for h in hits if h[3] - first[3] < self.near_n], first[3] + self.iso_n)
                self.state = ISOLATING
                events.append({"event": "detection", "t": self._time(first[3]), "actuator": self.actuator,
                               "residual": first[0], "kind": first[1], "onset_s": self._time(first[2])})
                if self.episode.due > k0 + n:
                    break
                pos = self.episode.due - k0
                events += self._isolate()
            elif self.state == ISOLATING:
                end = min(n, self.episode.due - k0)
                hits = self._cusum(x, mask, a, pos, end)
                first = self.episode.first
                self.episode.hits += [h for h in hits if h[3] - first[3] < self.near_n]
                pos = end
                if k0 + pos == self.episode.due:
                    events += self._isolate()
            else:  # LATCHED
                break
        return events

    def _time(self, k: int) -> float:
        if k >= self.hist.oldest:
            return float(self.hist.t[k % self.cap])
        return float("nan")

    def _isolate(self, at_close: bool = False) -> list[dict]:
        """Fit the candidate faults over the (possibly clipped) window and apply the latch rule."""
        from .pipeline import Detection, Prepared

        ep = self.episode
        self.episode = None
        self.isolated = True
        end = min(ep.due, self.hist.end)
        name, kind, onset, alarm = ep.first
        lo, block, zs = self.hist.slice(onset - self.back_n, end)
        rel = lambda h: Detection(h[0], h[1], max(h[2] - lo, 0), h[3] - lo)  # noqa: E731
        first = rel(ep.first)
        prep = Prepared(block, self.dt, self.channels, {}, self.null)
        if len(block.t) - first.onset < 2:  # the stream ended right at the onset: nothing to fit yet
            finding = None
        else:
            try:
                finding = self.diag._isolate(prep, self.stage.gen, zs, first, [rel(h) for h in ep.hits])
            except (ValueError, FloatingPointError, np.linalg.LinAlgError) as exc:
                # A degenerate window (a few samples, all masked) must not stop a stream that runs for days.
                self.notes.append(f"the alarm at t = {float(block.t[first.alarm]):.3f} s could not be isolated: {exc}")
                finding = None
        latch = np.zeros_like(self.latched)
        for h in ep.hits + [ep.first]:
            latch[self.names.index(h[0]), ("up", "down", "var").index(h[1])] = True
        self.latched |= latch
        events = []
        if finding is None and not self.findings and self.error is None:
            self.error, _ = self.diag.mismatch_message(first, block.t, self.t_first, self.channels)
            self.state = LATCHED
            return [{"event": "mismatch", "t": float(block.t[first.alarm]), "actuator": self.actuator, "message": self.error}]
        self._rearm(end)
        if finding is None:
            self.unexplained += 1
            return events
        key = (finding.cls, finding.component, finding.kind)
        if any((f.cls, f.component, f.kind) == key for f in self.findings):
            self.repeats += 1
            return events
        if not self.findings and self.detections == 1:
            _, from_start = self.diag.mismatch_message(first, block.t, self.t_first, self.channels)
            if from_start:
                finding.evidence.append("the residuals are out of range from the start of the log: a fault present before "
                                        "the log began, or a rig file that does not describe this machine")
        self.findings.append(finding)
        events.append({"event": "alarm", "t": finding.detected_s, "actuator": self.actuator, "file": self.file,
                       **finding.to_json()})
        return events

    def _rearm(self, end: int) -> None:
        if self.latched.all():
            self.state = LATCHED
            return
        self.cusum.rearm(end, self.latched)
        self.state = ARMED

    # -- the end ----------------------------------------------------------------------------
    def snapshot(self) -> dict:
        """What a dashboard shows; the peak ratios are those since the last snapshot."""
        peak = {}
        if self.started:
            peak = {f"{n}:{k}": float(self._peak[j, i]) for j, n in enumerate(self.names)
                    for i, k in enumerate(("up", "down", "var"))}
            self._peak[:] = 0.0
        f = self.findings[-1] if self.findings else None
        return {"actuator": self.actuator, "state": self.state, "samples": self.n, "t": self.t_last,
                "finding": f, "error": self.error, "peak": peak, "out_of_order": self.out_of_order,
                "gaps": self.n_gaps, "detections": self.detections}

    def close(self) -> ActuatorResult:
        """Finish: isolate a pending alarm over its clipped window, and the actuator's result.
        The events this raises (a pending alarm's) are left in ``closing_events``."""
        self.closing_events = []
        if not self.started and self._pending:
            self.closing_events += self._start(at_close=True)
        self.closing_events += self._drain()
        self.shutdown()
        if self.started and self.state == ISOLATING:
            self.closing_events += self._isolate(at_close=True)
        n = self.n
        res = ActuatorResult(file=self.file, actuator=self.actuator, status="healthy", channels=self.channels,
                             duration_s=(self.t_end - self.t_first) if n else 0.0, samples=n,
                             metadata=self.metadata)
        if self.started:
            res.masked_fraction = float(sum(self.masker.counts.values())) / n if n else 0.0
            res.masked_reasons = self.masker.reasons(n)
        self.diag.coverage(res, self.channels)
        from .pipeline import plausibility_from

        res.notes += plausibility_from(self.plaus, self.model)
        if not self.diag.calibration.calibrated:
            res.notes.append("thresholds are not calibrated for this rig: run `pneudiag fit` on healthy logs "
                             "(defaults are conservative and may miss small faults)")
        if self.started and self.stage.whitener.any and self.stage.whitener.outside_fraction > OUTSIDE_NOTE:
            res.notes.append(f"{100 * self.stage.whitener.outside_fraction:.0f} % of the judged samples lie outside the "
                             "operating range the thresholds were calibrated on (speeds, openings, pressures, rates): there "
                             "the model-error map is held at its edge; calibrating on healthy logs of this kind of run "
                             "(`pneudiag fit`) makes the verdict firmer")
        res.notes += self.notes
        if self.started and len(self.stage.balance_src):
            from .balance import gated_note

            if note := gated_note(self.stage.balance_gate):
                res.notes.append(note)
        if self.started and (n_osc := self.masker.counts.get("loop oscillation", 0)):
            res.notes.append(f"the control loop oscillated for {n_osc * self.dt:.1f} s in all: the valve banged from one limit "
                             "to the other several times a second (a limit cycle); those samples were not judged. A loop "
                             "that hunts: check the controller's gains, and the friction if it is new")
        if "velocity" in self.signal_channels:
            res.notes.append("the velocity channel is read but not used: the observers estimate the velocity from "
                             "position, pressures and acceleration")
        if self.has_supply:
            res.cannot_detect.append("sensor/supply_pressure/* (bias, drift, gain, stuck, noise, dropout): the logged supply "
                                     "is the model's input; a fault of its sensor reads as a change of the supply")
        if self.out_of_order:
            res.notes.append(f"{self.out_of_order} samples dropped: their time was not after the sample before")
        if self.gaps:
            res.notes.append(f"the filter restarted after {self.n_gaps} time gap(s), the first at "
                             f"{self.gaps[0][0]:.3f}-{self.gaps[0][1]:.3f} s")
        if self.started:
            res.generators = [self.stage.gen.name] + (["kinematic"] if self.stage.kin is not None else [])
            if self.isolated:
                from .bank import ObserverBank
                from .parity import ParityResidual

                res.generators += [ObserverBank.name, ParityResidual.name]
        if self.keep_traces and self.started:
            res.traces = self._build_traces()
        from .pipeline import nothing_evaluated

        if self.error is not None:
            res.status, res.error = "error", self.error
        elif not self.findings and (why := nothing_evaluated(self.channels, n, res.masked_reasons)) is not None:
            res.status, res.error = "error", why
        elif self.findings:
            res.status, res.faults = "faulty", list(self.findings)
        drop = self.supply_drop.close() if self.supply_drop is not None else None
        if drop is not None and res.status != "error":  # a measured supply drop, first
            res.status, res.faults = "faulty", [drop] + res.faults
        return res

    def shutdown(self) -> None:
        """Stop the pipelined filter's thread (close() does; a caller giving up on a monitor should)."""
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None

    def _build_traces(self) -> Traces:
        rows = [r for r in self._traces if r[1] is not None]
        t = np.concatenate([r[1] for r in rows])
        sig = {ch: np.concatenate([r[2][ch] for r in rows]) for ch in self.channels}
        x = np.concatenate([r[3] for r in rows])
        mask = np.concatenate([r[4] for r in rows])
        g = np.zeros((len(t), len(self.names), 3))
        for r in self._traces:
            if r[5] is not None:
                g[r[0]: r[0] + len(r[5])] = r[5]  # a stretch run again after a re-arm overwrites
        thr = lambda nm, k: self.diag.calibration.norm(nm).threshold(k)  # noqa: E731
        # an infinite threshold is a statistic not tested (engine.opening's variance): not shown
        stats = {f"{nm}:{k}": g[:, j, i] for j, nm in enumerate(self.names) for i, k in enumerate(("up", "down", "var"))
                 if math.isfinite(thr(nm, k))}
        thresholds = {key: thr(*key.split(":")) for key in stats}
        return Traces(t, sig, {nm: x[:, j] for j, nm in enumerate(self.names)}, stats, thresholds, mask)


def warm_up(diagnoser) -> None:
    """Load the compiled kernels (numba's cache) before a stream starts, so that the first
    samples of a live source are not held up (a UDP socket would drop them meanwhile)."""
    model = diagnoser.model
    n = int(2 * WARMUP_S / 1e-3)
    t = np.arange(n) * 1e-3
    p = model.equilibrium_pressures()
    sig = {"valve_cmd": np.full(n, model.null_v), "position": np.full(n, model.stroke / 2),
           "pressure_p": np.full(n, p[0]), "pressure_n": np.full(n, p[1]), "acceleration": np.zeros(n)}
    m = Monitor(diagnoser, "warm-up", list(sig))
    m.push(t[:10], {k: v[:10] for k, v in sig.items()})
    m.push(t[10:-2], {k: v[10:-2] for k, v in sig.items()})
    m.push(t[-2:-1], {k: v[-2:-1] for k, v in sig.items()})  # the armed step (engine.fastpath)
    if m._fast is not None:  # and a stream's frame of every actuator (stream.session.FrameFeed)
        from .fastpath import INPUTS, Arena, frame_buffer, frame_step

        a = m._fast.arena if m._fast.arena is not None else Arena([m._fast])
        rows = np.column_stack([t[-1:]] + [v[-1:] for v in sig.values()])
        cols = np.array([[1 + m._fast.channels.index(ch) if ch in m._fast.channels else -1 for ch in INPUTS]])
        ro = rows.copy()
        ro.flags.writeable = False  # a datagram's frames: numpy.frombuffer's read-only rows
        for r in (rows, ro):
            frame_step(r, np.ones(rows.shape[1]), np.zeros(rows.shape[1]), 0, cols, a.Fb, a.Ib, a.Bb, a.table,
                       np.zeros(1, dtype=np.int8), np.zeros(1, dtype=np.int64), frame_buffer(1, rows.shape[1]))
    m.close()
