"""The engine's steps as stages with explicit state, fed chunk by chunk.

`analyze` pushes a whole log (or a file's row batches) and `watch` a stream's micro-batches
through the same stages (engine.monitor), so the chunking never changes a result:

- ``CausalMask``: where the model is not trusted (filter start-up, end-stop contact held
  ``END_STOP_DILATE_S`` after the contact ends, a control loop in a limit cycle, samples with
  no sensor reading). Causal: a sample's mask depends on it and on earlier samples only.
- ``ResidualStage``: the Kalman filter (kalman.KalmanResidual's compiled kernel), continued
  from the state (z, P) the previous chunk ended in, then the Diagnoser's normalisation.
- ``CusumStage``: the CUSUMs of evaluate.cusum_run continued from their state, and the first
  crossing of each statistic since the stage was last re-armed, with its onset (the last
  sample the statistic was zero, as evaluate.first_alarm).
- ``Plausibility``: the running counts behind pipeline.plausibility_notes.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from . import evaluate
from .evaluate import K_MEAN, K_VAR, KINDS, cusum_into
from .lpv import STOP_BAND_M

END_STOP_MARGIN_M = STOP_BAND_M  # closer than this to an end is contact: the model's stops are idealised
END_STOP_DILATE_S = 0.05
# A reading further than this beyond an end of the stroke is no contact but an implausible
# reading (wrong unit, zero or rig, or a sensor fault): it is pointed out, never masked.
BEYOND_STROKE_M = 5e-3
MAX_PISTON_SPEED_M_PER_S = 5.0  # faster than any pneumatic piston: a jump this big is the sensor
# A piston resting on a stop reads the same each time (the stop is rigid; engine.calibrate
# learns each end's reading on the healthy logs). Once in contact this long, a reading off the
# learnt one by more than its tolerance is no contact: a bias, drift or gain of the position
# sensor (or something holding the piston short of its stop), and it is judged, not masked.
END_STOP_SETTLE_S = 0.02
RING_MAX = 256  # the contact test's ring of recent readings (the settling window, up to 12.8 kHz)
# The filter's initial transient, masked: its slowest healthy mode settles within it, and so does a
# piston started from rest that breaks away in stick-slip (foreign rig f1's open-loop sine: the
# position residual biased for 0.4 s after a 0.5 s mask; BENCHMARKS.md, "Held-out thresholds").
WARMUP_S = 1.0
# A control loop in a limit cycle: the valve banging from one limit to the other several times a
# second. Foreign rig f3 under the controller gains one benchmark track log drew held +-10 V at
# ~8 Hz for its first 5.5 s, the position swinging 20 mm; the variance statistics reached 50 x
# their thresholds and the alarm was named a friction increase (BENCHMARKS.md, "Held-out
# thresholds"). There the valve is saturated, the piston slams through its reversals, and what
# the residuals carry is the loop's oscillation, not a component's fault; such stretches are
# masked and reported ("loop oscillation"), as contact with an end stop is. Over a running
# average of OSC_TAU_S: at least OSC_REVERSALS_HZ limit-to-limit reversals a second with the
# commanded opening at a limit (|s| >= OSC_OPENING) at least OSC_SATURATED of the time. A
# closed-loop step that saturates the valve and brakes at the other limit reverses once or twice.
OSC_OPENING = 0.98
OSC_TAU_S = 1.0
OSC_REVERSALS_HZ = 4.0
OSC_SATURATED = 0.25
# A piston does not rest on a stop while the valve drives it away: reading a stop's position
# with the valve commanded at least AWAY_OPENING away from that stop for longer than AWAY_S is
# no contact, and is not masked. The contact test trusts the position reading, so without this a
# position sensor stuck at a stop's reading, or a spool stuck while the piston rests on a stop,
# masked everything after it: foreign rig f5's open-loop square, both nominal faults missed with
# 100 % of the 12 s after the onset masked. On healthy 120 s logs of the five foreign rigs and
# four profiles the piston left within 0.26 s of such a command (f2 square; f3, 10 kg, 0.11 s);
# the two faults held 1.14 s and 0.78 s (benchmarks/stop_away.py; BENCHMARKS.md "A stop held against the valve").
AWAY_OPENING = 0.3
AWAY_S = 0.5


@njit(cache=True)
def _contact_causal(x, stroke, dt, hold, state):
    """End-stop contact of each sample, and the contact held ``hold`` samples after it ends.

    state (13 + RING_MAX,) (``mask_state``): previous reading, previous sample near an end (0/1), whether
    the current stretch near an end began by moving (0/1), samples since the last contact,
    samples in the current contact; then the learnt readings at the ends and their tolerances
    (low, low tolerance, high, high tolerance; NaN where not learnt); the samples seen, the
    number (counted from 0) of the last one found resting off its stop's reading (-1: none);
    the span of readings that counts as resting over the settling window; the ring's position
    and its RING_MAX recent readings. Resting off the stop: in contact past the settling time,
    the readings over it within that span (as engine.calibrate.learn_end_stops saw the rests),
    and off the learnt reading by more than its tolerance. A stretch near an end
    counts as contact only if the position got there by moving, not by jumping (a dropout
    reading zero is no contact), and, where the end's reading is learnt, only while the
    reading stays within its tolerance of it once END_STOP_SETTLE_S into the contact (no hold
    follows such a sample); NaN readings are never near an end.
    """
    contact = np.empty(x.shape[0], dtype=np.bool_)
    held = np.empty(x.shape[0], dtype=np.bool_)
    _contact_causal_into(x, stroke, dt, hold, state, contact, held)
    return contact, held


@njit(cache=True)
def _contact_causal_into(x, stroke, dt, hold, state, contact, held):
    """`_contact_causal` into contact and held (n,) (no allocation)."""
    n = x.shape[0]
    prev, prev_near, moved, since, run = state[0], state[1] > 0.5, state[2] > 0.5, state[3], state[4]
    lim = MAX_PISTON_SPEED_M_PER_S * dt
    settle = min(math.ceil(END_STOP_SETTLE_S / dt), RING_MAX - 1)
    ipos = int(state[12])
    for i in range(n):
        xi = x[i]
        near = (-BEYOND_STROKE_M < xi < END_STOP_MARGIN_M) or (stroke - END_STOP_MARGIN_M < xi < stroke + BEYOND_STROKE_M)
        if near and not prev_near:
            moved = not (abs(xi - prev) > lim)
        c = near and moved
        run = run + 1.0 if c else 0.0
        state[13 + ipos] = xi
        ipos = (ipos + 1) % RING_MAX
        off = False
        if c and run > settle:
            j = 5 if xi < 0.5 * stroke else 7
            if abs(xi - state[j]) > state[j + 1]:  # False where not learnt (NaN)
                # resting, as learn_end_stops saw rests: the last settle + 1 readings within state[11]
                lo_, hi_ = xi, xi
                for k in range(1, settle + 1):
                    v = state[13 + (ipos - 1 - k) % RING_MAX]
                    lo_ = min(lo_, v)
                    hi_ = max(hi_, v)
                off = hi_ - lo_ <= state[11]
        if off:
            c = False
            since = hold + 1.0
            state[10] = state[9] + i
        elif c:
            since = 0.0
        else:
            since += 1.0
        contact[i] = c
        held[i] = since <= hold
        prev, prev_near = xi, near
    state[0], state[1], state[2], state[3], state[4] = prev, 1.0 if prev_near else 0.0, 1.0 if moved else 0.0, since, run
    state[9] += n
    state[12] = ipos


COUNT_KEYS = ("filter start-up", "end-stop contact", "missing samples", "time gap",  # CausalMask.counts
              "loop oscillation")
# mask_state's limit-cycle part: the last limit (-1, 0 none, +1), the running reversal rate and
# saturated share, and the running weight of what has been seen (1 - (1 - a)^k after k samples)
OSC_STATE = 13 + RING_MAX
AWAY_STATE = OSC_STATE + 4  # samples in a row read on a stop with the valve commanded away from it


@njit(cache=True)
def _oscillation_into(u, dt, state, mask, counts):
    """Mask the samples where the loop is in a limit cycle (see OSC_OPENING), from the commanded
    openings u (n,) and the running state[OSC_STATE:OSC_STATE + 4], which it leaves updated; those
    not masked already are counted in counts[4]. The saturated share is divided by its running
    weight, so that in a stream's first second it is the share of what has been seen, not biased
    low (foreign rig f3 seed 91232 banged the valve from its first sample, 28 % of the first
    second at a limit, and alarmed at 1.04 s while the unweighted share was still below its
    bound); the reversal rate is not: it counts reversals, and one early reversal is no rate."""
    a = min(dt / OSC_TAU_S, 1.0)
    side, rate, share, wsum = state[OSC_STATE], state[OSC_STATE + 1], state[OSC_STATE + 2], state[OSC_STATE + 3]
    for i in range(u.shape[0]):
        ui = u[i]
        sat = np.isfinite(ui) and abs(ui) >= OSC_OPENING
        rate *= 1.0 - a
        if sat:
            sd = 1.0 if ui > 0.0 else -1.0
            if side != 0.0 and sd != side:
                rate += a / dt  # the running rate's step (1 / OSC_TAU_S): its mean is the reversals per second
            side = sd
        share += a * ((1.0 if sat else 0.0) - share)
        wsum += a * (1.0 - wsum)
        if rate >= OSC_REVERSALS_HZ and share >= OSC_SATURATED * wsum and not mask[i]:
            counts[4] += 1
            mask[i] = True
    state[OSC_STATE], state[OSC_STATE + 1], state[OSC_STATE + 2], state[OSC_STATE + 3] = side, rate, share, wsum


@njit(cache=True)
def causal_mask(t, x, u, Y, stroke, dt, hold, state, clock, counts):
    """CausalMask.push over a chunk (compiled, so that engine.fastpath calls it from its step).

    x (n,) the position readings, or empty when the log has none; u (n,) the commanded openings
    (NaN where no command is logged); clock (2,): the start of the current filter run and whether
    it follows a time gap (0/1); counts (5,): samples masked for each of COUNT_KEYS, added to. A
    sample is masked in the start-up (t - t_start < WARMUP_S), in end-stop contact and its hold
    (_contact_causal) unless the valve has driven the piston away from that stop for AWAY_S, while
    the loop is in a limit cycle (_oscillation_into), and where no sensor reads (all NaN); each is
    counted under the first of these reasons that applies.
    """
    mask = np.empty(t.shape[0], dtype=np.bool_)
    contact = np.empty(x.shape[0], dtype=np.bool_)
    held = np.empty(x.shape[0], dtype=np.bool_)
    causal_mask_into(t, x, u, Y, stroke, dt, hold, state, clock, counts, mask, contact, held)
    return mask


@njit(cache=True)
def causal_mask_into(t, x, u, Y, stroke, dt, hold, state, clock, counts, mask, contact, held):
    """`causal_mask` into mask (n,), with contact and held (n,; empty when x is) its work arrays
    (engine.fastpath keeps them between pushes: no allocation)."""
    n = t.shape[0]
    n_warm = 0
    for i in range(n):
        w = t[i] - clock[0] < WARMUP_S
        mask[i] = w
        if w:
            n_warm += 1
    restarted = clock[1] > 0.5
    counts[3 if restarted else 0] += n_warm
    if restarted and n_warm < n:
        clock[1] = 0.0
    if x.shape[0] > 0:
        _contact_causal_into(x, stroke, dt, hold, state, contact, held)
        away, limit = state[AWAY_STATE], AWAY_S / dt
        for i in range(n):
            ui = u[i]
            if contact[i] and np.isfinite(ui) and (ui <= -AWAY_OPENING if x[i] > 0.5 * stroke else ui >= AWAY_OPENING):
                away += 1.0
            else:
                away = 0.0
            if held[i] and not mask[i] and not away > limit:  # held against the valve: no contact (AWAY_S)
                counts[1] += 1
                mask[i] = True
        state[AWAY_STATE] = away
    _oscillation_into(u, dt, state, mask, counts)
    for i in range(n):
        gap = True
        for c in range(Y.shape[1]):
            if np.isfinite(Y[i, c]):
                gap = False
                break
        if gap and not mask[i]:
            counts[2] += 1
            mask[i] = True


def mask_state(end_stops: dict | None = None) -> np.ndarray:
    """The contact test's initial state (``_contact_causal``), with the ends' learnt readings
    and tolerances from a calibration's ``end_stops`` (engine.calibrate.learn_end_stops)."""
    e = end_stops or {}
    get = lambda k: float(e.get(k, np.nan))  # noqa: E731
    head = [np.nan, 0.0, 0.0, 1e18, 0.0, get("low_m"), get("low_tol_m"), get("high_m"), get("high_tol_m"), 0.0, -1.0,
            get("still_m"), 0.0]
    return np.concatenate([np.array(head), np.full(RING_MAX, np.nan), np.zeros(5)])  # OSC_STATE, AWAY_STATE: nothing yet


class CausalMask:
    """Where the model is not trusted, sample by sample; counts of why, for the report.

    The state is held in arrays (the contact test's, the clock, the counts) that the compiled
    step of engine.fastpath updates in place: either path continues where the other left off."""

    def __init__(self, stroke: float, dt: float, has_position: bool, end_stops: dict | None = None):
        self.stroke, self.dt, self.has_position = stroke, dt, has_position
        self.hold = max(1, int(END_STOP_DILATE_S / dt))
        self._state = mask_state(end_stops)
        self._clock = np.array([np.nan, 0.0])  # start of the current filter run (log start, or after a gap); restarted
        self._counts = np.zeros(len(COUNT_KEYS), dtype=np.int64)

    @property
    def t_start(self) -> float | None:
        return None if np.isnan(self._clock[0]) else float(self._clock[0])

    @property
    def restarted(self) -> bool:
        """The current warm-up follows a time gap."""
        return bool(self._clock[1] > 0.5)

    @property
    def counts(self) -> dict[str, int]:
        return {k: int(v) for k, v in zip(COUNT_KEYS, self._counts)}

    def restart(self, t0: float, after_gap: bool) -> None:
        self._clock[0], self._clock[1] = t0, 1.0 if after_gap else 0.0

    def push(self, t: np.ndarray, x: np.ndarray | None, u: np.ndarray, Y: np.ndarray) -> np.ndarray:
        """The mask of a chunk: times t, position readings x (None: not logged), commanded openings
        u (NaN: not logged) and the sensors Y (n, 4)."""
        x = np.empty(0) if x is None else np.ascontiguousarray(x, dtype=np.float64)
        return causal_mask(np.ascontiguousarray(t, dtype=np.float64), x, np.ascontiguousarray(u, dtype=np.float64),
                           np.ascontiguousarray(Y, dtype=np.float64), self.stroke, self.dt, self.hold, self._state,
                           self._clock, self._counts)

    def reasons(self, n: int) -> dict[str, float]:
        return {k: v / n for k, v in self.counts.items() if v > 0 and n > 0}


class ResidualStage:
    """The Kalman residuals of one actuator, normalised, continued across chunks."""

    def __init__(self, diagnoser, dt: float, present):
        from .kalman import KalmanResidual

        self.diagnoser = diagnoser
        self.gen = KalmanResidual(diagnoser.model, dt, present, diagnoser.calibration.tuning)
        self.whitener = diagnoser.whitener(self.gen)  # engine.modelerror: the healthy model error taken out
        # engine.kinematic: position against the acceleration integrated twice, where the
        # calibration has it and both readings are logged (columns 0 and 3 of the block's Y)
        self.kin = None
        if diagnoser.calibration.kinematic and present[0] and present[3]:
            from .kinematic import NAME, KinematicResidual

            self.kin = KinematicResidual(diagnoser.rig.sensors, dt)
            self.kin_norm = diagnoser.calibration.norm(NAME)  # its healthy mean and std
            self.names = self.gen.residual_names + [NAME]
        else:
            self.names = list(self.gen.residual_names)
        # engine.opening: the chamber-pressure residuals against the commanded opening, where the
        # calibration has them and both pressures are logged
        self.opening_src = np.zeros(0, dtype=np.int64)
        self.t0 = math.nan  # the filter run's start: set by start() and a restart
        if diagnoser.calibration.opening:
            from . import opening

            src = opening.sources_in(self.gen.residual_names)
            if src:
                self.opening_src = np.array(src, dtype=np.int64)
                self.names = self.names + list(opening.NAMES)
        # engine.balance: the two chamber-pressure residuals summed (the leaks), where the calibration
        # has it and both pressures are logged; after the opening's columns
        self.balance_src = np.zeros(0, dtype=np.int64)
        self.balance_gate = np.zeros(0)  # its draw gate (balance.new_gate, set below), carried from push to push
        if diagnoser.calibration.balance:
            from . import balance

            src = balance.sources_in(self.gen.residual_names)
            if src:
                self.balance_src = np.array(src, dtype=np.int64)
                self.names = self.names + [balance.NAME]
                self.balance_gate = balance.new_gate(diagnoser.model.p_supply, diagnoser.model.b,
                                                     diagnoser.calibration.balance_draw_max)
        self._z: np.ndarray | None = None
        self._P: np.ndarray | None = None

    # The filter's state (z, P) is copied into arrays that stay put once allocated, so that
    # engine.fastpath's compiled step (which holds them) and this stage continue each other.
    @property
    def z(self) -> np.ndarray | None:
        return self._z

    @z.setter
    def z(self, value) -> None:
        if self._z is None or self._z.shape != np.shape(value):
            self._z = np.array(value, dtype=float)
        else:
            self._z[...] = value

    @property
    def P(self) -> np.ndarray | None:
        return self._P

    @P.setter
    def P(self, value) -> None:
        if self._P is None or self._P.shape != np.shape(value):
            self._P = np.array(value, dtype=float)
        else:
            self._P[...] = value

    def start(self, block) -> None:
        """(Re)initialise the filter from the first finite readings of ``block``."""
        from .kalman import initial_state

        self.z, self.P = initial_state(self.diagnoser.model, block)
        self.t0 = float(block.t[0])  # the filter run's start (engine.opening and engine.balance: SETTLE_S)
        self.whitener.reset()
        if self.kin is not None:
            self.kin.reset()

    def push(self, block):
        """Normalised residuals (n, m), prior states (n, 5), raw innovations and their variances."""
        return self.finish(block, self.run_filter(block))

    def run_filter(self, block, restart_from=None):
        """The compiled filter over ``block``, continued from the last chunk's (z, P), or restarted
        from the readings of ``restart_from`` (a time gap). Touches only the filter's state, so a
        Monitor may run it on a thread for the next chunk while ``finish`` works on this one."""
        if restart_from is not None:
            from .kalman import initial_state

            self.z, self.P = initial_state(self.diagnoser.model, restart_from)
        innov, svar, _, _, zs, self.z, self.P = self.gen.run_full(block, self.z, self.P, likelihood=False)
        return innov, svar, zs

    def finish(self, block, filtered, restarted: bool = False):
        """``push``'s normalisation and whitening of ``run_filter``'s output, chunk after chunk in order."""
        innov, svar, zs = filtered
        if restarted:
            # restarted from this block's first readings (run_filter); kept here, not read from the
            # Monitor's CausalMask, whose clock a pipelined Monitor has moved on to later gaps by now
            self.t0 = float(block.t[0])
            self.whitener.reset()
            if self.kin is not None:
                self.kin.reset()
        if self.whitener.any:  # normalised and whitened in one compiled pass (engine.modelerror)
            mean, std = self.diagnoser.norm_arrays(self.gen)
            x = self.whitener.push_raw(innov, svar, self.gen.used, mean, std, zs, block.u_open, block.mask)
        else:
            x = self.diagnoser.normalise(self.gen, innov, svar)
        if self.kin is not None:
            n = self.kin_norm
            k = (self.kin.push(block.Y[:, 0], block.Y[:, 3], block.mask) - n.mean) / n.std
            x = np.column_stack([x, k])
        if len(self.opening_src):
            from .opening import opening_columns

            x = np.column_stack([x, opening_columns(x, self.opening_src, block.u_open, block.t, self.t0)])
        if len(self.balance_src):
            from .balance import balance_column

            x = np.column_stack([x, balance_column(x, self.balance_src, block.t, self.t0, block.u_open, zs,
                                                   self.balance_gate)])
        return x, zs, innov, svar


@njit(cache=True)
def _cusum_block(x, mask, k_mean, k_var, g, h, last_zero, fired, k0, keep, clip):
    """evaluate.cusum_run over every residual column from state g (m, 3); first crossings since re-arm.

    last_zero (m, 3): absolute index of the latest sample each statistic was <= 0 (-1: none
    yet); fired (m, 3): crossed since re-arm. Returns the crossings (m, 3, 2) as absolute
    (onset, alarm) indices (-1 where none in this chunk), the peak ratio g / h (m, 3), and the
    statistics (n, m, 3) when ``keep`` (for plots).
    """
    n, m = x.shape
    cross = np.empty((m, 3, 2), dtype=np.int64)
    peak = np.empty((m, 3))
    stats = np.empty((n if keep else 0, m, 3))
    _cusum_block_into(x, mask, k_mean, k_var, g, h, last_zero, fired, k0, keep, clip, cross, peak, stats,
                      np.empty((n, 3)))
    return cross, peak, stats


@njit(cache=True)
def _cusum_block_into(x, mask, k_mean, k_var, g, h, last_zero, fired, k0, keep, clip, cross, peak, stats, out):
    """`_cusum_block` into cross, peak, stats and the work array out (n, 3) (engine.fastpath
    keeps them between pushes: no allocation)."""
    n, m = x.shape
    cross.fill(-1)
    for j in range(m):
        cusum_into(x[:, j], mask, k_mean, k_var, g[j], clip, out)  # g[j]: a view, left at the last state
        for i in range(3):
            lz = last_zero[j, i]
            hi = h[j, i]
            pk = 0.0
            for k in range(n):
                s = out[k, i]
                if s <= 0.0:
                    lz = k0 + k
                elif s > hi and not fired[j, i]:
                    fired[j, i] = True
                    cross[j, i, 0] = lz + 1
                    cross[j, i, 1] = k0 + k
                if s > pk:
                    pk = s
                if keep:
                    stats[k, j, i] = s
            last_zero[j, i] = lz
            peak[j, i] = pk / hi


class CusumStage:
    """Three CUSUMs per residual (evaluate.cusum_run), their state and their first crossings."""

    def __init__(self, names: list[str], calibration):
        self.names = list(names)
        m = len(self.names)
        self.h = np.array([[calibration.norm(n).threshold(k) for k in KINDS] for n in self.names]).reshape(m, 3)
        self.g = np.zeros((m, 3))
        self.last_zero = np.full((m, 3), -1, dtype=np.int64)
        self.fired = np.zeros((m, 3), dtype=np.bool_)

    def push(self, x: np.ndarray, mask: np.ndarray, k0: int, keep: bool = False):
        """[(residual, kind, onset, alarm)] first crossings in this chunk (absolute indices,
        ordered by alarm then onset), peak ratios (m, 3) and the statistics (n, m, 3) if ``keep``."""
        x = np.ascontiguousarray(x, dtype=np.float64).reshape(len(mask), len(self.names))
        cross, peak, stats = _cusum_block(x, np.ascontiguousarray(mask), K_MEAN, K_VAR, self.g, self.h,
                                          self.last_zero, self.fired, k0, keep, evaluate.CLIP)
        return self.hits(cross), peak, stats

    def hits(self, cross: np.ndarray) -> list[tuple]:
        """_cusum_block's crossings (m, 3, 2) as [(residual, kind, onset, alarm)], ordered by alarm then onset."""
        hits = []
        for j, i in zip(*np.nonzero(cross[:, :, 1] >= 0)):
            hits.append((self.names[j], KINDS[i], int(cross[j, i, 0]), int(cross[j, i, 1])))
        hits.sort(key=lambda d: (d[3], d[2]))
        return hits

    def rearm(self, k: int, latched: np.ndarray | None = None) -> None:
        """Restart every statistic at zero from sample k on; ``latched`` (m, 3) ones never alarm
        again (the latch rule, engine.monitor)."""
        self.g[:] = 0.0
        self.last_zero[:] = k - 1
        self.fired[:] = False if latched is None else latched


@njit(cache=True)
def plausibility_counts(V, present, p_atm, n_fin, n_low, v_max, v_min):
    """Plausibility.push over V (n, 4) in Plausibility.CHANNELS order (columns not ``present``
    skipped): finite readings, those below half an atmosphere, the largest and smallest."""
    half = 0.5 * p_atm
    for j in range(4):
        if not present[j]:
            continue
        for i in range(V.shape[0]):
            v = V[i, j]
            if np.isfinite(v):
                n_fin[j] += 1
                if v < half:
                    n_low[j] += 1
                if v > v_max[j]:
                    v_max[j] = v
                if v < v_min[j]:
                    v_min[j] = v


class Plausibility:
    """Running counts for pipeline.plausibility_notes: readings no healthy rig gives.

    Held in arrays (CHANNELS order) that engine.fastpath's compiled step adds to in place;
    ``n``, ``low``, ``max`` and ``min`` are the dicts of the channels seen."""

    CHANNELS = ("pressure_p", "pressure_n", "supply_pressure", "position")

    def __init__(self):
        self._seen = np.zeros(4, dtype=np.bool_)
        self._n = np.zeros(4, dtype=np.int64)
        self._low = np.zeros(4, dtype=np.int64)
        self._max = np.full(4, -np.inf)
        self._min = np.full(4, np.inf)

    def see(self, channels) -> np.ndarray:
        """Mark the channels a stream has (its counts exist from now on, even at zero); which they are."""
        present = np.array([ch in channels for ch in self.CHANNELS])
        self._seen |= present
        return present

    def push(self, signals: dict[str, np.ndarray], p_atm: float) -> None:
        present = self.see(signals)
        if not present.any():
            return
        n = len(next(signals[ch] for ch, p in zip(self.CHANNELS, present) if p))
        V = np.full((n, 4), np.nan)
        for j, ch in enumerate(self.CHANNELS):
            if present[j]:
                V[:, j] = signals[ch]
        plausibility_counts(V, present, p_atm, self._n, self._low, self._max, self._min)

    @property
    def n(self) -> dict[str, int]:
        return {ch: int(self._n[j]) for j, ch in enumerate(self.CHANNELS) if self._seen[j]}

    @property
    def low(self) -> dict[str, int]:
        return {ch: int(self._low[j]) for j, ch in enumerate(self.CHANNELS) if self._n[j]}

    @property
    def max(self) -> dict[str, float]:
        return {ch: float(self._max[j]) for j, ch in enumerate(self.CHANNELS) if self._n[j]}

    @property
    def min(self) -> dict[str, float]:
        return {ch: float(self._min[j]) for j, ch in enumerate(self.CHANNELS) if self._n[j]}
