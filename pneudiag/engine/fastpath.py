"""The armed Monitor's step in one compiled call (issue #9: `watch` at one frame per datagram).

Why: `watch` pushes one sample per actuator per datagram. Through engine.monitor's stages a push
costs ~300 us of Python (dicts, the stages' bookkeeping, the dispatch of five kernels) around
~10 us of compiled work; six actuators at 1 kHz pay it 6000 times a second. In the common case
(the monitor started and armed, no alarm in progress, the samples in order, no time gap, no
traces kept) every stage's step is a kernel that already exists, so one numba function runs them
all in order on the stages' own state arrays (updated in place, which is what keeps the two paths
interchangeable at any push):

    engine_arrays           u = clip((valve_cmd - null) / half_range, -1, 1), Y in lpv.SENSORS order
    CausalMask.push         stages.causal_mask_into (start-up, end-stop contact and its hold, limit cycle,
                            missing)
    Plausibility.push       stages.plausibility_counts
    ResidualStage           ekf.ekf_run_into from (z, P), then modelerror.normalise_whiten_into (a
                            calibration with a model-error map) or Diagnoser.normalise's
                            x = (e / sqrt(S) - mean) / std
    History.append          the ring buffer's rows (end + i) mod cap
    Monitor._cusum          stages._cusum_block_into, the peak ratios since the last snapshot

A latched monitor (every statistic latched, or the model mismatch) runs the same step without
the CUSUMs, as the stages do. Whenever it cannot decide alone it says so and the Python path
takes over from the same state:
before touching anything, if a sample is out of order or starts a time gap (code NOT_HANDLED);
after the step, if a statistic crossed its threshold (code CROSSED): the Monitor then opens the
episode from the crossings this step found (Monitor._evaluate), as its own CUSUM call would have.
The results are the same number for number (tests/test_fastpath.py). The kernels' work arrays
persist in the arena too (work_sizes), so a push allocates nothing.

Calling numba costs ~0.1 us per argument, and the step reads ~45 arrays: so the state of a
monitor (and of all the monitors of a `watch` session: ``Arena``) lives in three flat buffers
(float64, int64, bool), and the stages' attributes are views into them. ``frame_step`` then
takes a frame's rows and every monitor's table of offsets in one call of ten arguments.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .ekf import NOMINAL_WORK, ekf_run_into
from .kinematic import NAME as KIN_NAME
from .kinematic import kinematic_run
from . import evaluate
from .evaluate import K_MEAN, K_VAR
from .modelerror import WHITEN_WORK, normalise_whiten_into
from .balance import balance_into
from .opening import opening_into
from .monitor import ARMED, GAP_FACTOR
from .stages import _cusum_block_into, causal_mask_into, plausibility_counts
from .workarrays import layout_size, take, take2

NOT_HANDLED, DONE, CROSSED = -1, 0, 1
GO_NOT, GO_ARMED, GO_LATCHED = 0, 1, 2  # frame_step's go: what each monitor's state lets the step do
MAX_PUSH = 256  # samples: a longer push (a replay's batch) goes through the stages, which split it into pieces
# the columns the step reads, in this order (-1: the monitor has no such channel)
INPUTS = ("valve_cmd", "position", "pressure_p", "pressure_n", "acceleration", "supply_pressure")
C_NULL, C_HALF, C_PATM, C_STROKE, C_DT, C_HOLD, C_GAP, C_KMEAN, C_KVAR, C_WHITEN, C_CLIP = range(11)

# The slots of one monitor in the arena's buffers, in order; a monitor's row of the table holds
# each slot's (offset, length), then the dimensions D_*.
F_SLOTS = ("const", "params", "F", "q", "r", "scale", "mean", "std", "beta", "gamma", "ar", "sd", "lo", "hi", "h",
           "mstate", "clock", "pl_max", "pl_min", "z", "P", "whist", "ht", "hu", "hY", "hzs", "hsupply", "g", "peak",
           "times", "xout", "kconst", "kst", "kP", "kxr", "kar", "bgate", "work")
I_SLOTS = ("cols_used", "mcounts", "pl_n", "pl_low", "wcounts", "hend", "last_zero", "count", "crossout", "handled",
           "osrc", "bsrc")
B_SLOTS = ("used", "active", "hmask", "fired", "maskout", "krm", "bwork")
(FS_CONST, FS_PARAMS, FS_F, FS_Q, FS_R, FS_SCALE, FS_MEAN, FS_STD, FS_BETA, FS_GAMMA, FS_AR, FS_SD, FS_LO, FS_HI, FS_H,
 FS_MSTATE, FS_CLOCK, FS_PLMAX, FS_PLMIN, FS_Z, FS_P, FS_WHIST, FS_HT, FS_HU, FS_HY, FS_HZS, FS_HSUPPLY, FS_G, FS_PEAK,
 FS_TIMES, FS_XOUT, FS_KCONST, FS_KST, FS_KP, FS_KXR, FS_KAR, FS_BGATE, FS_WORK) = range(len(F_SLOTS))
(IS_COLSUSED, IS_MCOUNTS, IS_PLN, IS_PLLOW, IS_WCOUNTS, IS_HEND, IS_LASTZERO, IS_COUNT, IS_CROSSOUT,
 IS_HANDLED, IS_OSRC, IS_BSRC) = range(len(F_SLOTS), len(F_SLOTS) + len(I_SLOTS))
BS_USED, BS_ACTIVE, BS_HMASK, BS_FIRED, BS_MASKOUT, BS_KRM, BS_BWORK = range(len(F_SLOTS) + len(I_SLOTS),
                                                                            len(F_SLOTS) + len(I_SLOTS) + len(B_SLOTS))
RING = ("ht", "hu", "hY", "hzs", "hsupply", "hmask")  # History's rows, (cap, ...)
N_SLOTS = len(F_SLOTS) + len(I_SLOTS) + len(B_SLOTS)
D_M, D_P, D_CAP, D_NZ, D_MAXN, D_MK = (2 * N_SLOTS + i for i in range(6))  # D_M: the Kalman residuals; D_MK: all
ROW = 2 * N_SLOTS + 6


@njit(cache=True, inline="always")
def _slot(buf, row, s):
    o = row[2 * s]
    return buf[o: o + row[2 * s + 1]]


def work_layout(max_n: int, n_used: int, m: int, nz: int, n_faults: int) -> tuple[tuple[int, ...], ...]:
    """The shapes of armed_step's float work arrays, in the order it takes them, for pushes of up
    to max_n samples (n_used Kalman residuals, m residuals in all, nz filter states, n_faults
    plant faults): u, Y, supply, x_pos, V, innov, svar, nis, zs, x, cus, kx, ka, kin, xk, the
    filter's work, pk, the whitening's scratch."""
    N = max_n
    return ((N,), (N, 4), (N,), (N,), (N, 4), (N, 4), (N, 4), (N,), (N, nz), (N, n_used), (N, 3), (N,), (N,), (N,),
            (N, m), (NOMINAL_WORK + n_faults,), (m, 3), (WHITEN_WORK,))


def work_sizes(max_n: int, n_used: int, m: int, nz: int, n_faults: int) -> tuple[int, int]:
    """The floats (work_layout) and booleans of armed_step's work arrays (no step allocates: a
    one-sample push spent ~3 us of its ~6 us allocating ~57 small arrays, BENCHMARKS.md)."""
    return layout_size(work_layout(max_n, n_used, m, nz, n_faults)), 4 * max_n + 4


def frame_buffer(max_n: int, width: int) -> np.ndarray:
    """frame_step's buffer for frames of up to max_n rows of ``width`` columns."""
    return np.empty(max_n * (width + 1))


@njit(cache=True, nogil=True)
def armed_step(t, R, cols, const, used, cols_used, params, F, q, r, scale, active, mean, std, beta, gamma, ar, sd,
               lo, hi, h, mstate, clock, mcounts, pl_n, pl_low, pl_max, pl_min, z, P, whist, wcounts, ht, hu, hY, hmask, hzs,
               hsupply, hend, g, last_zero, fired, peak, times, count, xout, maskout, crossout, kconst, kst, kP, kxr, kar,
               krm, osrc, bsrc, bgate, work, bwork, judge):
    """One armed push of samples t (n,) with readings R[:, cols[c]] (SI) for each of INPUTS;
    with ``judge`` False, a latched monitor's (the filter, mask and ring buffer go on, the
    CUSUMs are not run: Monitor._evaluate does nothing when latched).

    times (3,): the monitor's last accepted, last processed and end times; count (1,): its
    samples. Returns the code; the normalised residuals, the mask and the CUSUMs' crossings
    (m, 3, 2) are left in xout, maskout and crossout (read after CROSSED). NOT_HANDLED leaves
    every state array as it was. kconst (8,): the kinematic residual's constants (KinematicResidual.
    constants, then its healthy mean and std), empty where the monitor has none; kst, kP, kxr, kar,
    krm its state (engine.kinematic). osrc: the columns of x the pressures against the opening are
    built on (engine.opening; empty where the monitor has none); bsrc: those the chambers' balance
    is (engine.balance; empty where it has none). work, bwork: the step's work
    arrays (work_sizes), bwork's first xout.shape[0] entries all False (the filter's mask: it
    tracks through masked samples)."""
    n = t.shape[0]
    m_kin = cols_used.shape[0] + (1 if kconst.shape[0] > 0 else 0)
    m = m_kin + osrc.shape[0] + (1 if bsrc.shape[0] > 0 else 0)
    # Monitor.push / _process: in order (NaN compares False) and no interval longer than GAP_FACTOR dt
    prev = times[1]
    if n == 0 or n > xout.shape[0] or not (times[0] == prev):
        return NOT_HANDLED
    for i in range(n):
        if not (t[i] > prev) or t[i] - prev > const[C_GAP]:
            return NOT_HANDLED
        prev = t[i]
    # the work arrays, in work_layout's order, each the first n rows of its max_n
    N, nz, nu = xout.shape[0], z.shape[0], cols_used.shape[0]
    u, o = take(work, 0, N)
    Y, o = take2(work, o, N, 4)
    supply, o = take(work, o, N)
    x_pos, o = take(work, o, N)
    V, o = take2(work, o, N, 4)
    innov, o = take2(work, o, N, 4)
    svar, o = take2(work, o, N, 4)
    nis, o = take(work, o, N)
    zs, o = take2(work, o, N, nz)
    x, o = take2(work, o, N, nu)
    cus, o = take2(work, o, N, 3)
    kx, o = take(work, o, N)  # the position and acceleration, contiguous as kinematic_run reads them
    ka, o = take(work, o, N)
    kin, o = take(work, o, N)
    xk, o = take2(work, o, N, m)
    ekfw, o = take(work, o, NOMINAL_WORK + F.shape[0])
    pk, o = take2(work, o, m, 3)
    wwork, o = take(work, o, WHITEN_WORK)
    u, Y, x_pos, V, innov, svar, nis, zs = u[:n], Y[:n], x_pos[:n], V[:n], innov[:n], svar[:n], nis[:n], zs[:n]
    x, cus, kx, ka, kin, xk = x[:n], cus[:n], kx[:n], ka[:n], kin[:n], xk[:n]
    nomask = bwork[:n]
    mask, contact, held, present = bwork[N: N + n], bwork[2 * N: 2 * N + n], bwork[3 * N: 3 * N + n], bwork[4 * N:]
    # engine_arrays: the commanded opening and the sensors, NaN where absent
    for i in range(n):
        if cols[0] >= 0:
            v = (R[i, cols[0]] - const[C_NULL]) / const[C_HALF]
            u[i] = v if math.isnan(v) else min(max(v, -1.0), 1.0)  # np.clip
        else:
            u[i] = np.nan  # unknown input: the filter estimates the opening
        for c in range(4):
            Y[i, c] = R[i, cols[1 + c]] if cols[1 + c] >= 0 else np.nan
    has_supply = cols[5] >= 0
    supply = supply[:n if has_supply else 0]
    for i in range(supply.shape[0]):
        supply[i] = R[i, cols[5]]
    x_pos = x_pos[:n if cols[1] >= 0 else 0]
    for i in range(x_pos.shape[0]):
        x_pos[i] = R[i, cols[1]]
    contact, held = contact[:x_pos.shape[0]], held[:x_pos.shape[0]]
    causal_mask_into(t, x_pos, u, Y, const[C_STROKE], const[C_DT], int(const[C_HOLD]), mstate, clock, mcounts, mask,
                     contact, held)
    # Plausibility.CHANNELS: pressure_p, pressure_n, supply_pressure, position
    pcols = (cols[2], cols[3], cols[5], cols[1])
    for j in range(4):
        present[j] = pcols[j] >= 0
        for i in range(n):
            V[i, j] = R[i, pcols[j]] if pcols[j] >= 0 else np.nan
    plausibility_counts(V, present, const[C_PATM], pl_n, pl_low, pl_max, pl_min)
    # ResidualStage.run_filter: the filter tracks through masked samples (KalmanResidual.run_full),
    # from (z, P) in place; no log-likelihood (the stages never read it)
    ekf_run_into(u, supply, Y, used, nomask, params, F, q, r, z, P, const[C_DT], scale, 0, -1, const[C_HALF],
                 innov, svar, nis, nis[:0], zs, ekfw)
    # ResidualStage.finish
    if const[C_WHITEN] > 0.5:
        normalise_whiten_into(innov, svar, cols_used, mean, std, zs, u, params, F, const[C_STROKE], mask, active, beta,
                              gamma, ar, sd, lo, hi, whist, wcounts, x, wwork)
    else:  # Diagnoser.normalise: the same operations in the same order
        for i in range(n):
            for j in range(cols_used.shape[0]):
                c = cols_used[j]
                x[i, j] = (innov[i, c] / np.sqrt(svar[i, c]) - mean[j]) / std[j]
    if kconst.shape[0] > 0:  # ResidualStage.finish's kinematic column
        for i in range(n):
            kx[i] = Y[i, 0]
            ka[i] = Y[i, 3]
        kinematic_run(kx, ka, mask, kconst[0], kconst[1], kconst[2], kconst[3], kconst[4], kconst[5], kst, kP, kxr,
                      kar, krm, kin)
        for i in range(n):
            for j in range(m_kin - 1):
                xk[i, j] = x[i, j]
            xk[i, m_kin - 1] = (kin[i] - kconst[6]) / kconst[7]
    elif osrc.shape[0] > 0 or bsrc.shape[0] > 0:
        for i in range(n):
            for j in range(m_kin):
                xk[i, j] = x[i, j]
    if osrc.shape[0] > 0:  # ResidualStage.finish's columns against the opening, after those
        opening_into(xk, osrc, u, t, clock[0], xk, m_kin)  # clock[0]: the filter run's start
    if bsrc.shape[0] > 0:  # and the chambers' balance, last
        balance_into(xk, bsrc, t, clock[0], u, zs, bgate, xk, m - 1)
    if m > cols_used.shape[0]:
        x = xk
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
    # Monitor._finish_piece's counters
    k0 = count[0]
    count[0] = k0 + n
    times[0] = times[1] = times[2] = t[n - 1]
    if not judge:
        return DONE
    # Monitor._cusum, armed: the CUSUMs from their state, first crossings since the re-arm
    _cusum_block_into(x, mask, const[C_KMEAN], const[C_KVAR], g, h, last_zero, fired, k0, False, const[C_CLIP],
                      crossout, pk, cus[:0].reshape((0, m, 3)), cus)
    crossed = False
    for j in range(m):
        for i in range(3):
            a, b = peak[j, i], pk[j, i]
            peak[j, i] = np.nan if (math.isnan(a) or math.isnan(b)) else max(a, b)  # np.maximum
            if crossout[j, i, 1] >= 0:
                crossed = True
    for i in range(n):
        maskout[i] = mask[i]
        for j in range(m):
            xout[i, j] = x[i, j]
    return CROSSED if crossed else DONE


@njit(cache=True, nogil=True)
def _monitor_step(t, R, cols, Fb, Ib, Bb, row, judge):
    """armed_step on the views of one monitor's slots (its row of the arena's table)."""
    m, p, cap, nz, maxn, mk = row[D_M], row[D_P], row[D_CAP], row[D_NZ], row[D_MAXN], row[D_MK]
    code = armed_step(
        t, R, cols, _slot(Fb, row, FS_CONST), _slot(Bb, row, BS_USED), _slot(Ib, row, IS_COLSUSED),
        _slot(Fb, row, FS_PARAMS), _slot(Fb, row, FS_F), _slot(Fb, row, FS_Q), _slot(Fb, row, FS_R),
        _slot(Fb, row, FS_SCALE), _slot(Bb, row, BS_ACTIVE), _slot(Fb, row, FS_MEAN), _slot(Fb, row, FS_STD),
        _slot(Fb, row, FS_BETA).reshape((m, -1)), _slot(Fb, row, FS_GAMMA).reshape((m, -1)),
        _slot(Fb, row, FS_AR).reshape((m, p)), _slot(Fb, row, FS_SD), _slot(Fb, row, FS_LO), _slot(Fb, row, FS_HI),
        _slot(Fb, row, FS_H).reshape((mk, 3)), _slot(Fb, row, FS_MSTATE), _slot(Fb, row, FS_CLOCK),
        _slot(Ib, row, IS_MCOUNTS), _slot(Ib, row, IS_PLN), _slot(Ib, row, IS_PLLOW), _slot(Fb, row, FS_PLMAX),
        _slot(Fb, row, FS_PLMIN), _slot(Fb, row, FS_Z), _slot(Fb, row, FS_P).reshape((nz, nz)),
        _slot(Fb, row, FS_WHIST).reshape((m, p)), _slot(Ib, row, IS_WCOUNTS), _slot(Fb, row, FS_HT),
        _slot(Fb, row, FS_HU), _slot(Fb, row, FS_HY).reshape((cap, 4)), _slot(Bb, row, BS_HMASK),
        _slot(Fb, row, FS_HZS).reshape((cap, nz)), _slot(Fb, row, FS_HSUPPLY), _slot(Ib, row, IS_HEND),
        _slot(Fb, row, FS_G).reshape((mk, 3)), _slot(Ib, row, IS_LASTZERO).reshape((mk, 3)),
        _slot(Bb, row, BS_FIRED).reshape((mk, 3)), _slot(Fb, row, FS_PEAK).reshape((mk, 3)), _slot(Fb, row, FS_TIMES),
        _slot(Ib, row, IS_COUNT), _slot(Fb, row, FS_XOUT).reshape((maxn, mk)), _slot(Bb, row, BS_MASKOUT),
        _slot(Ib, row, IS_CROSSOUT).reshape((mk, 3, 2)), _slot(Fb, row, FS_KCONST), _slot(Fb, row, FS_KST),
        _slot(Fb, row, FS_KP).reshape((3, 3)), _slot(Fb, row, FS_KXR), _slot(Fb, row, FS_KAR), _slot(Bb, row, BS_KRM),
        _slot(Ib, row, IS_OSRC), _slot(Ib, row, IS_BSRC), _slot(Fb, row, FS_BGATE), _slot(Fb, row, FS_WORK), _slot(Bb, row, BS_BWORK), judge)
    if code != NOT_HANDLED:
        _slot(Ib, row, IS_HANDLED)[0] += 1
    return code


@njit(cache=True, nogil=True)
def frame_step(rows, scale, offset, t_col, cols, Fb, Ib, Bb, table, go, codes, buf):
    """One frame for every monitor i with go[i] (GO_ARMED, GO_LATCHED; GO_NOT: not run): rows
    (n, width) in the stream's units, converted to SI as units.Unit.to_si does (si = value *
    scale + offset, per column; the time in column t_col); monitor i reads its columns cols[i]
    (6,), its slots table[i]; codes[i] its outcome (NOT_HANDLED where not run). Returns how many
    monitors were not DONE (0: nothing to do after). buf (frame_buffer's size): the SI rows and
    times, so that a frame allocates nothing; a longer frame than it holds gets arrays of its own."""
    n, w = rows.shape
    if n * (w + 1) <= buf.shape[0]:
        si = buf[:n * w].reshape((n, w))
        t = buf[n * w:n * (w + 1)]
    else:
        si = np.empty((n, w))
        t = np.empty(n)
    for i in range(n):
        for j in range(w):
            si[i, j] = rows[i, j] * scale[j] + offset[j]
        t[i] = si[i, t_col]
    left = 0
    for i in range(table.shape[0]):
        codes[i] = _monitor_step(t, si, cols[i], Fb, Ib, Bb, table[i], go[i] == GO_ARMED) if go[i] else NOT_HANDLED
        if codes[i] != DONE:
            left += 1
    return left


class FastPath:
    """One started Monitor's part of an arena: which of its attributes armed_step reads and
    updates (module docstring), and the step for one of its pushes."""

    def __init__(self, mon):
        stage, model, diag = mon.stage, mon.model, mon.diag
        gen, wh, cus, hist, msk, pl = stage.gen, stage.whitener, mon.cusum, mon.hist, mon.masker, mon.plaus
        self.mon = mon
        self.channels = list(mon.signal_channels)
        self.cols = np.array([self.channels.index(ch) if ch in self.channels else -1 for ch in INPUTS], dtype=np.int64)
        self.max_n = min(MAX_PUSH, max(1, mon.cap // 4))  # Monitor._process's piece
        const = np.zeros(11)
        const[C_NULL], const[C_HALF] = mon.null, model.half_range_v
        const[C_PATM], const[C_STROKE] = model.p_atm, model.stroke
        const[C_DT], const[C_HOLD], const[C_GAP] = mon.dt, msk.hold, GAP_FACTOR * mon.dt
        const[C_KMEAN], const[C_KVAR], const[C_WHITEN] = K_MEAN, K_VAR, 1.0 if wh.any else 0.0
        const[C_CLIP] = evaluate.CLIP  # read when the arena is made, as the stages read it per push
        mean, std = diag.norm_arrays(gen)
        m, p = len(mon.names), wh.ar.shape[1]
        self.dims = (len(gen.residual_names), p, hist.cap, len(stage.z), self.max_n, m)
        work = work_sizes(self.max_n, int(np.count_nonzero(gen.used)), m, len(stage.z), len(gen.F))
        kin = stage.kin
        if kin is not None:
            kn = diag.calibration.norm(KIN_NAME)  # by name: the opening's columns come after it
            kconst = np.concatenate([kin.constants, [kn.mean, kn.std]])
            kstate = {"kst": (kin, "st"), "kP": (kin, "P"), "kxr": (kin, "rx_ring"), "kar": (kin, "ra_ring")}
        else:
            from .kinematic import RING as KRING

            kconst = np.empty(0)
            kstate = {"kst": np.zeros(6), "kP": np.zeros((3, 3)), "kxr": np.zeros(KRING), "kar": np.zeros(KRING)}
        # (slot, the object and attribute it comes from and goes back to as a view, or a constant)
        self.f = {"const": const, "params": model.params, "F": gen.F, "q": gen.q, "r": gen.r, "scale": gen.scale,
                  "mean": mean, "std": std, "beta": wh.beta, "gamma": wh.gamma, "ar": wh.ar, "sd": wh.sd, "lo": wh.lo,
                  "hi": wh.hi, "h": cus.h, "mstate": (msk, "_state"), "clock": (msk, "_clock"), "pl_max": (pl, "_max"),
                  "pl_min": (pl, "_min"), "z": (stage, "_z"), "P": (stage, "_P"), "whist": (wh, "hist"),
                  "ht": (hist, "t"), "hu": (hist, "u"), "hY": (hist, "Y"), "hzs": (hist, "zs"),
                  "hsupply": (hist, "supply") if hist.supply is not None else np.empty(0), "g": (cus, "g"),
                  "peak": (mon, "_peak"), "times": (mon, "_times"), "xout": np.zeros((self.max_n, m)),
                  "kconst": kconst, **kstate, "bgate": (stage, "balance_gate"), "work": np.zeros(work[0])}
        self.i = {"cols_used": np.flatnonzero(gen.used), "mcounts": (msk, "_counts"), "pl_n": (pl, "_n"),
                  "pl_low": (pl, "_low"), "wcounts": (wh, "counts"), "hend": (hist, "_end"),
                  "last_zero": (cus, "last_zero"), "count": (mon, "_count"), "crossout": np.zeros((m, 3, 2), np.int64),
                  "handled": np.zeros(1, np.int64), "osrc": np.array(stage.opening_src, dtype=np.int64),
                  "bsrc": np.array(stage.balance_src, dtype=np.int64)}
        self.b = {"used": gen.used, "active": np.array(wh.active, dtype=np.bool_), "hmask": (hist, "mask"),
                  "fired": (cus, "fired"), "maskout": np.zeros(self.max_n, np.bool_),
                  "krm": (kin, "rm_ring") if kin is not None else np.ones(kstate["kxr"].size, np.bool_),
                  "bwork": np.zeros(work[1], np.bool_)}
        # The arena is made at the first push (a session makes one for all its monitors instead:
        # copying a 60 s ring buffer twice would hold up the frame on which the monitors start).
        self.arena: Arena | None = None

    def _bind(self, arena, index: int) -> None:
        self.arena, self.index = arena, index
        self._view = {s: arena.view(index, s) for s in ("xout", "maskout", "crossout", "handled")}

    @property
    def handled(self) -> int:
        """Pushes this step decided (for tests and benchmarks)."""
        return int(self._view["handled"][0]) if self.arena is not None else int(self.i["handled"][0])

    def after(self, code: int, t, supply) -> list[dict] | None:
        """What the Monitor does after armed_step returned ``code`` for samples t."""
        if code == NOT_HANDLED:
            return None
        mon = self.mon
        if mon.supply_drop is not None:
            mon.supply_drop.push(t, np.ascontiguousarray(supply, dtype=float))
        if code == DONE:
            return []
        n = len(t)
        x = self._view["xout"].reshape(self.max_n, -1)[:n].copy()
        mask = self._view["maskout"][:n].copy()
        cross = self._view["crossout"].reshape(-1, 3, 2).copy()
        return mon._evaluate(x, mask, mon.n - n, armed=mon.cusum.hits(cross))

    def rows(self, t: np.ndarray, R: np.ndarray, cols: np.ndarray):
        """armed_step on rows R whose column cols[c] holds INPUTS[c] (-1: none); None if not handled."""
        a = self.arena if self.arena is not None else Arena([self])
        code = _monitor_step(t, R, cols, a.Fb, a.Ib, a.Bb, a.table[self.index], self.mon.state == ARMED)
        return self.after(code, t, R[:, cols[5]] if cols[5] >= 0 else None)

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


class Arena:
    """The flat buffers holding the state of some monitors (each a FastPath): every state array
    is copied in and its owner's attribute rebound to the view (the stages only ever update
    their arrays in place, so they and armed_step then work on the same numbers)."""

    def __init__(self, paths: list[FastPath]):
        self.paths = paths
        rows, sizes = [], [0, 0, 0]
        for fp in paths:
            row = np.zeros(ROW, dtype=np.int64)
            for k, (slots, items) in enumerate(((F_SLOTS, fp.f), (I_SLOTS, fp.i), (B_SLOTS, fp.b))):
                base = {0: 0, 1: len(F_SLOTS), 2: len(F_SLOTS) + len(I_SLOTS)}[k]
                for j, name in enumerate(slots):
                    arr = self._array(items[name])
                    row[2 * (base + j)], row[2 * (base + j) + 1] = sizes[k], arr.size
                    sizes[k] += arr.size
            row[D_M:] = fp.dims
            rows.append(row)
        self.table = np.array(rows, dtype=np.int64).reshape(len(paths), ROW)
        # every slot is filled below (np.empty: no zeroing of the ring buffers before they are copied in)
        self.Fb, self.Ib, self.Bb = np.empty(sizes[0]), np.empty(sizes[1], np.int64), np.empty(sizes[2], np.bool_)
        self._base = (0, len(F_SLOTS), len(F_SLOTS) + len(I_SLOTS))
        for index, fp in enumerate(paths):
            for k, (slots, items) in enumerate(((F_SLOTS, fp.f), (I_SLOTS, fp.i), (B_SLOTS, fp.b))):
                for name in slots:
                    item = items[name]
                    arr = self._array(item)
                    view = self.view(index, name).reshape(arr.shape)
                    if name in RING:  # only the rows written so far: the ring buffer is read nowhere else
                        k = min(fp.mon.hist.end, arr.shape[0])
                        view[:k] = arr[:k]
                    else:
                        view[...] = arr
                    if isinstance(item, tuple):
                        setattr(item[0], item[1], view)
                    else:
                        items[name] = view
            fp._bind(self, index)

    @staticmethod
    def _array(item) -> np.ndarray:
        return getattr(item[0], item[1]) if isinstance(item, tuple) else np.asarray(item)

    def view(self, index: int, name: str) -> np.ndarray:
        for k, (slots, buf) in enumerate(((F_SLOTS, self.Fb), (I_SLOTS, self.Ib), (B_SLOTS, self.Bb))):
            if name in slots:
                s = self._base[k] + slots.index(name)
                o, n = self.table[index, 2 * s], self.table[index, 2 * s + 1]
                return buf[o: o + n]
        raise KeyError(name)
