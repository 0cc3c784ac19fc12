"""The armed Monitor's step in one compiled call (issue #9: `watch` at one frame per datagram).

Why: `watch` pushes one sample per actuator per datagram. Through engine.monitor's stages a push
costs ~300 us of Python (dicts, the stages' bookkeeping, the dispatch of five kernels) around
~10 us of compiled work; six actuators at 1 kHz pay it 6000 times a second. In the common case
(the monitor started and armed, no alarm in progress, the samples in order, no time gap, no
traces kept) every stage's step is a kernel that already exists, so one numba function runs them
all in order on the stages' own state arrays (updated in place, which is what keeps the two paths
interchangeable at any push):

    engine_arrays           u = clip((valve_cmd - null) / half_range, -1, 1), Y in lpv.SENSORS order
    CausalMask.push         stages.causal_mask (start-up, end-stop contact and its hold, missing)
    Plausibility.push       stages.plausibility_counts
    ResidualStage           ekf.ekf_run_inputs from (z, P), then modelerror.normalise_whiten (a
                            calibration with a model-error map) or Diagnoser.normalise's
                            x = (e / sqrt(S) - mean) / std
    History.append          the ring buffer's rows (end + i) mod cap
    Monitor._cusum          stages._cusum_block, the peak ratios since the last snapshot

Whenever it cannot decide alone it says so and the Python path takes over from the same state:
before touching anything, if a sample is out of order or starts a time gap (code NOT_HANDLED);
after the step, if a statistic crossed its threshold (code CROSSED): the Monitor then opens the
episode from the crossings this step found (Monitor._evaluate), as its own CUSUM call would have.
The results are the same number for number (tests/test_fastpath.py).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .ekf import ekf_run_inputs
from .evaluate import K_MEAN, K_VAR
from .modelerror import normalise_whiten
from .stages import _cusum_block, causal_mask, plausibility_counts

NOT_HANDLED, DONE, CROSSED = -1, 0, 1
MAX_PUSH = 256  # samples: a longer push (a replay's batch) goes through the stages, which split it into pieces
# the columns the step reads, in this order (-1: the monitor has no such channel)
INPUTS = ("valve_cmd", "position", "pressure_p", "pressure_n", "acceleration", "supply_pressure")
C_NULL, C_HALF, C_PATM, C_STROKE, C_DT, C_HOLD, C_GAP, C_KMEAN, C_KVAR = range(9)


@njit(cache=True, nogil=True)
def armed_step(t, R, cols, const, used, cols_used, params, F, q, r, scale,
               whiten_on, active, mean, std, beta, gamma, ar, sd, lo, hi, h,
               mstate, clock, mcounts, pl_n, pl_low, pl_max, pl_min,
               z, P, whist, wcounts,
               ht, hu, hY, hmask, hzs, hsupply, hend,
               g, last_zero, fired, peak, k0, t_prev):
    """One armed push of samples t (n,) with readings R[:, cols[c]] (SI) for each of INPUTS.

    Returns (code, x (n, m) the normalised residuals, mask (n,), the CUSUMs' crossings (m, 3, 2)).
    NOT_HANDLED leaves every state array as it was."""
    n = t.shape[0]
    m = cols_used.shape[0]
    empty_x = np.empty((0, m))
    empty_mask = np.empty(0, dtype=np.bool_)
    empty_cross = np.empty((0, 3, 2), dtype=np.int64)
    # Monitor.push / _process: in order (NaN compares False) and no interval longer than GAP_FACTOR dt
    prev = t_prev
    for i in range(n):
        if not (t[i] > prev) or t[i] - prev > const[C_GAP]:
            return NOT_HANDLED, empty_x, empty_mask, empty_cross
        prev = t[i]
    # engine_arrays: the commanded opening and the sensors, NaN where absent
    u = np.empty(n)
    Y = np.full((n, 4), np.nan)
    for i in range(n):
        if cols[0] >= 0:
            v = (R[i, cols[0]] - const[C_NULL]) / const[C_HALF]
            u[i] = v if math.isnan(v) else min(max(v, -1.0), 1.0)  # np.clip
        else:
            u[i] = np.nan  # unknown input: the filter estimates the opening
        for c in range(4):
            if cols[1 + c] >= 0:
                Y[i, c] = R[i, cols[1 + c]]
    has_supply = cols[5] >= 0
    supply = np.empty(n if has_supply else 0)
    if has_supply:
        for i in range(n):
            supply[i] = R[i, cols[5]]
    x_pos = np.empty(n if cols[1] >= 0 else 0)
    for i in range(x_pos.shape[0]):
        x_pos[i] = R[i, cols[1]]
    mask = causal_mask(t, x_pos, Y, const[C_STROKE], const[C_DT], int(const[C_HOLD]), mstate, clock, mcounts)
    # Plausibility.CHANNELS: pressure_p, pressure_n, supply_pressure, position
    pcols = (cols[2], cols[3], cols[5], cols[1])
    V = np.full((n, 4), np.nan)
    present = np.zeros(4, dtype=np.bool_)
    for j in range(4):
        if pcols[j] >= 0:
            present[j] = True
            for i in range(n):
                V[i, j] = R[i, pcols[j]]
    plausibility_counts(V, present, const[C_PATM], pl_n, pl_low, pl_max, pl_min)
    # ResidualStage.run_filter: the filter tracks through masked samples (KalmanResidual.run_full)
    innov, svar, _, _, zs, z1, P1 = ekf_run_inputs(u, supply, Y, used, np.zeros(n, dtype=np.bool_), params, F, q, r,
                                                   z, P, const[C_DT], scale, 0, -1, const[C_HALF])
    z[:] = z1
    P[:, :] = P1
    # ResidualStage.finish
    if whiten_on:
        x = normalise_whiten(innov, svar, cols_used, mean, std, zs, u, params, F, const[C_STROKE], mask, active, beta,
                             gamma, ar, sd, lo, hi, whist, wcounts)
    else:  # Diagnoser.normalise: the same operations in the same order
        x = np.empty((n, m))
        for i in range(n):
            for j in range(m):
                c = cols_used[j]
                x[i, j] = (innov[i, c] / np.sqrt(svar[i, c]) - mean[j]) / std[j]
    # History.append
    cap = ht.shape[0]
    e = hend[0]
    for i in range(n):
        k = (e + i) % cap
        ht[k] = t[i]
        hu[k] = u[i]
        hmask[k] = mask[i]
        for c in range(4):
            hY[k, c] = Y[i, c]
        for c in range(hzs.shape[1]):
            hzs[k, c] = zs[i, c]
        if hsupply.shape[0] > 0:
            hsupply[k] = supply[i]
    hend[0] = e + n
    # Monitor._cusum, armed: the CUSUMs from their state, first crossings since the re-arm
    cross, pk, _ = _cusum_block(x, mask, const[C_KMEAN], const[C_KVAR], g, h, last_zero, fired, k0, False)
    crossed = False
    for j in range(cross.shape[0]):
        for i in range(3):
            a, b = peak[j, i], pk[j, i]
            peak[j, i] = np.nan if (math.isnan(a) or math.isnan(b)) else max(a, b)  # np.maximum
            if cross[j, i, 1] >= 0:
                crossed = True
    return (CROSSED if crossed else DONE), x, mask, cross


class FastPath:
    """The arrays of one started Monitor that armed_step reads and updates (module docstring)."""

    def __init__(self, mon):
        stage, model, diag = mon.stage, mon.model, mon.diag
        gen, wh, cus, hist, msk, pl = stage.gen, stage.whitener, mon.cusum, mon.hist, mon.masker, mon.plaus
        self.mon = mon
        self.channels = list(mon.signal_channels)
        self.cols = np.array([self.channels.index(ch) if ch in self.channels else -1 for ch in INPUTS], dtype=np.int64)
        self.max_n = min(MAX_PUSH, max(1, mon.cap // 4))  # Monitor._process's piece
        from .monitor import GAP_FACTOR

        const = np.zeros(9)
        const[C_NULL], const[C_HALF], const[C_PATM], const[C_STROKE] = mon.null, model.half_range_v, model.p_atm, model.stroke
        const[C_DT], const[C_HOLD], const[C_GAP] = mon.dt, msk.hold, GAP_FACTOR * mon.dt
        const[C_KMEAN], const[C_KVAR] = K_MEAN, K_VAR
        mean, std = diag.norm_arrays(gen)
        supply = hist.supply if hist.supply is not None else np.empty(0)
        self._head = (const, gen.used, np.flatnonzero(gen.used), model.params, gen.F, gen.q, gen.r, gen.scale,
                      wh.any, np.array(wh.active, dtype=np.bool_), np.ascontiguousarray(mean, dtype=float),
                      np.ascontiguousarray(std, dtype=float), wh.beta, wh.gamma, wh.ar, wh.sd, wh.lo, wh.hi, cus.h,
                      msk._state, msk._clock, msk._counts, pl._n, pl._low, pl._max, pl._min)
        self._wh = wh
        self._hist = (hist.t, hist.u, hist.Y, hist.mask, hist.zs, supply, hist._end)
        self._cus = (cus.g, cus.last_zero, cus.fired, mon._peak)
        self._stage = stage
        self.handled = 0  # pushes this step decided (a count for tests and benchmarks)

    def rows(self, t: np.ndarray, R: np.ndarray, cols: np.ndarray):
        """armed_step on rows R whose column cols[c] holds INPUTS[c] (-1: none); None if not handled."""
        mon, st = self.mon, self._stage
        code, x, mask, cross = armed_step(t, R, cols, *self._head, st.z, st.P, self._wh.hist, self._wh.counts,
                                          *self._hist, *self._cus, mon.n, mon.last_processed_t)
        if code == NOT_HANDLED:
            return None
        self.handled += 1
        k0 = mon.n
        n = len(t)
        mon.t_last = mon.last_processed_t = mon.t_end = float(t[-1])
        mon.n = k0 + n
        if mon.supply_drop is not None:
            mon.supply_drop.push(t, np.ascontiguousarray(R[:, cols[5]], dtype=float))
        if code == DONE:
            return []
        return mon._evaluate(x, mask, k0, armed=mon.cusum.hits(cross))

    def push(self, t, signals: dict):
        """armed_step on Monitor.push's arguments; None if not handled (nothing changed then)."""
        t = np.asarray(t, dtype=float)
        n = len(t)
        if not n or n > self.max_n:
            return None
        R = np.empty((n, len(self.channels)))
        for j, ch in enumerate(self.channels):
            v = signals.get(ch)
            R[:, j] = np.nan if v is None else v  # a channel missing from a chunk reads NaN there
        return self.rows(t, R, self.cols)
