"""The chambers' air balance: the two chamber-pressure residuals summed, for the leaks.

A leak takes air out of the cylinder (to atmosphere, eq. 1 through the leak's orifice) or moves
it from one chamber to the other past the piston seal; in either case the chamber it leaves
fills more slowly, or empties faster, than the valve's flow and the volume change explain:
its pressure residual sits below zero for as long as the leak flows. At nominal size that is
-0.1 to -0.4 sigma of the whitened residual x (foreign rigs f1-f4, dev runs), the size of the
healthy residual's own slow wander on a fresh log, which is why the mean CUSUMs on x_p and x_n
alone (k = 0.5) do not accumulate it.

The healthy wander, though, is mostly the valve's and the air's model error, and those move the
two chambers the opposite way: the valve's metering edges fill one chamber while they exhaust
the other (eq. 13-14: one spool opening sets both flows), and the piston's stroke compresses
one chamber by the volume it gives the other (eq. 10-11). A valve that delivers 10 % less flow
than the model during a stroke leaves x_p at +0.2 and x_n at -0.2 (rig f1's open-loop strokes);
the sum cancels it. Measured on the whitened residuals (dev runs, 5 min healthy logs of the four
profiles, one-second means): x_p and x_n wander by +-0.1 to +-0.2 each, anti-correlated, while
their sum c = (x_p + x_n) / sqrt(2) stays within +-0.02 on rig f2 and within -0.19 / +0.10 on
f3; after a nominal external leak c sits at -0.1 to -0.4 for as long as the leak flows, and an
internal leak, whose flow the two chambers' volumes and pressures weigh differently, at -0.05
to -0.15. The mass-balance part of the model error (air the model loses or gains in both
chambers at once: a supply that droops under flow, the heat exchanged over a long dwell) is what
is left for the test to be calibrated against.

The test is a mean CUSUM on c, with the reference K_SHIFT: every sample adds -c - K_SHIFT, the air
lost ("down"), which in the engine's common form (the mean CUSUMs of evaluate with k = K_MEAN =
0.5) is

    z_k = C_SCALE clip(c_k, -X_CLIP, X_CLIP),   C_SCALE = K_MEAN / K_SHIFT,

clipped so that one wild sample adds at most evaluate.CLIP. Only the air lost is tested (TESTED):
no leak adds air to both chambers, and the healthy model error does, at times. On the 10 min
healthy logs of benchmarks/long_healthy.py the "up" statistic, calibrated as the other, came
within 0.5-0.9 of its threshold on four logs and crossed it on one (f5 track of the second set,
1.80 x at 32.9 s, where "down" peaked at 0.47; BENCHMARKS.md, "The chambers' balance"). Its
variance statistic would repeat the pressure residuals', so calibration leaves that threshold
infinite too, as for engine.opening. Causal:
each sample alone, given when its filter run started (SETTLE_S, as engine.opening: a cold plant is
still filling its chambers for seconds, a bias of both chambers at once).

The model has no supply droop: a supply line that sags under the valve's draw fills the filling
chamber more slowly than the model says while the exhausting one empties as predicted, which is
air lost to the balance. On foreign rig f5's 10 min open-loop square log of the second long-log set
(a wider square than its training square) that held c at -0.14 for the whole log, a nominal leak's
size, and the test crossed its threshold 12.8 x; simulated again with the plant's supply line
ideal, c is +0.06 and the test stays at 0.12 of its threshold (dev runs; BENCHMARKS.md, "The
chambers' balance"). A droop model identified with the valve (branch `line`) found a line of 6.3 x
the valve's opening on f5's training logs, against the plant's 2.3 x: 3 min of commissioning do
not pin the droop down. So the test is left out where the valve draws more from the supply than
it did on the healthy logs (the draw gate below): within those draws the droop's share of c is in
the threshold. With it, that log's balance stays at 0.00 of its threshold and both long-log sets
and the quick suite hold with no false alarm (BENCHMARKS.md, "The chambers' balance within the
healthy logs' draws").
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ..model.valve import flow_fn
from .evaluate import CLIP, K_MEAN
from .opening import SETTLE_S

SOURCES = ("kalman.pressure_p", "kalman.pressure_n")
NAME = "balance.chambers"
TESTED = ("down",)  # the air lost; calibration leaves the other statistics' thresholds infinite
# The CUSUM's reference in units of c: a shift of c beyond K_SHIFT accumulates. Nominal external leaks
# hold c at -0.1 to -0.4, the healthy 5 min logs' one-second means of c stay above -0.19 (see above).
# 0.07 rather than 0.1: a leak that holds c at only -0.05 to -0.1 (f2 track-sine's and f3 track's chamber-p
# leaks) then accumulates, and the foreign suite, both long-log sets and the own-model suite kept their zero
# false alarms (BENCHMARKS.md, "The chambers' balance within the healthy logs' draws").
K_SHIFT = 0.07
C_SCALE = K_MEAN / K_SHIFT
X_CLIP = CLIP / C_SCALE  # one sample adds at most evaluate.CLIP, as any other residual
_ROOT2 = math.sqrt(2.0)


# Not tested while the valve draws more air from the supply than it did on the healthy logs the
# thresholds were set on: a supply line sags under the draw (the model has no supply droop), and
# the chamber being filled then gets less air than the model says, which the balance takes for air
# lost. Commissioning logs cannot show every stroke a rig will make; within the draws they showed,
# the droop's share of c is in the threshold. The draw d is the supply edges' flow as a fraction of
# the valve's full-open choked flow, at the filter's prior pressures,
#     d = max(s, 0) f(P_p / P_s) + max(-s, 0) f(P_n / P_s)     (f: eq. 2's flow function over its choked value),
# low-passed as the supply's own pressure follows it (a line into a volume: first order),
#     w_k = w_{k-1} + (1 - exp(-(t_k - t_{k-1}) / DRAW_TAU_S)) (d_k - w_{k-1}),
# and a sample is tested while w_k <= DRAW_MARGIN x the healthy logs' largest w (Calibration.
# balance_draw_max; the margin also keeps the healthy logs' own largest draw clear of the edge). A
# leak loses air whatever the valve does, and in closed loop the controller refills it with a draw
# of a few % of the valve's.
DRAW_MARGIN = 1.1
DRAW_TAU_S = 0.3  # the supply's recovery after a draw (the foreign rigs' supply volumes refill in 0.05-0.3 s)
G_PS, G_B, G_W, G_T, G_MAX, G_PEAK, G_N, G_OUT = range(8)  # the gate's array (new_gate)
GATED_NOTE = 0.2  # a report says so when the gate left out more than this share of the balance's samples


def new_gate(p_supply: float, b: float, draw_max: float = math.inf) -> np.ndarray:
    """The draw gate's state for a rig's supply (Pa abs), valve critical ratio b and largest healthy
    draw: the supply, b, the low-passed draw w and its time, draw_max, the largest w seen, and the
    samples past SETTLE_S with both residuals and those of them the gate left out."""
    return np.array([p_supply, b, 0.0, -np.inf, draw_max, 0.0, 0.0, 0.0])


@njit(cache=True)
def balance_into(x, src, t, t0, u, zs, gate, out, col):
    """out[:, col] = z of the sum of x's residual columns src[0] and src[1] (n, m), at the times t
    of a filter run started at t0, with the openings u (n,) and the filter's prior states zs (n, >= 2):
    NaN where either residual is, in the run's first SETTLE_S, and while the low-passed draw is
    above the gate's draw_max (gate: new_gate's array, carried from push to push)."""
    ps, b = gate[G_PS], gate[G_B]
    ch = flow_fn(b, b)[0]  # the choked value
    for i in range(x.shape[0]):
        s = u[i]
        d = 0.0
        if np.isfinite(s):
            if s > 0.0:
                d = s * flow_fn(min(max(zs[i, 0] / ps, 0.0), 1.0), b)[0] / ch
            elif s < 0.0:
                d = -s * flow_fn(min(max(zs[i, 1] / ps, 0.0), 1.0), b)[0] / ch
        if t[i] > gate[G_T]:
            gate[G_W] += (1.0 - math.exp(-(t[i] - gate[G_T]) / DRAW_TAU_S)) * (d - gate[G_W])
            gate[G_T] = t[i]
        c = (x[i, src[0]] + x[i, src[1]]) / _ROOT2
        if not (t[i] - t0 >= SETTLE_S) or not np.isfinite(c):
            out[i, col] = np.nan
            continue
        gate[G_PEAK] = max(gate[G_PEAK], gate[G_W])
        gate[G_N] += 1.0
        if gate[G_W] > gate[G_MAX]:
            gate[G_OUT] += 1.0
            out[i, col] = np.nan
        else:
            out[i, col] = C_SCALE * min(max(c, -X_CLIP), X_CLIP)


def balance_column(x: np.ndarray, src, t: np.ndarray, t0: float, u: np.ndarray, zs: np.ndarray,
                   gate: np.ndarray) -> np.ndarray:
    """The z column (n,) of the sum of x's residual columns ``src`` (pressure_p, pressure_n), at the
    times t of a filter run started at t0, with the openings u and prior states zs (balance_into)."""
    out = np.empty((x.shape[0], 1))
    balance_into(np.ascontiguousarray(x, dtype=np.float64), np.asarray(src, dtype=np.int64),
                 np.ascontiguousarray(t, dtype=np.float64), float(t0), np.ascontiguousarray(u, dtype=np.float64),
                 np.ascontiguousarray(zs, dtype=np.float64), gate, out, 0)
    return out[:, 0]


def largest_draw(x: np.ndarray, src, t: np.ndarray, u: np.ndarray, zs: np.ndarray, mask: np.ndarray,
                 p_supply: float, b: float) -> float:
    """The largest low-passed draw w over a healthy log's tested samples (unmasked, with both
    residuals, after SETTLE_S); calibration sets Calibration.balance_draw_max DRAW_MARGIN x beyond it."""
    gate = new_gate(p_supply, b)
    xm = np.array(x, dtype=np.float64)
    xm[mask] = np.nan  # masked samples are not tested, and do not widen the envelope
    balance_column(xm, src, t, float(t[0]), u, zs, gate)
    return float(gate[G_PEAK])


def gated_note(gate: np.ndarray) -> str | None:
    """The report's note when the draw gate left out more than GATED_NOTE of the balance's samples
    (none for a stage without the balance, whose gate is empty)."""
    if gate.shape[0] <= G_OUT or gate[G_N] <= 0 or gate[G_OUT] <= GATED_NOTE * gate[G_N]:
        return None
    return (f"the chambers' balance (the leak test) was left out on {100 * gate[G_OUT] / gate[G_N]:.0f} % of the "
            f"samples: the valve drew more air from the supply than on the healthy logs the rig was calibrated on (up to "
            f"{100 * gate[G_MAX]:.0f} % of its full-open flow), where the supply's droop would read as a leak; healthy "
            "logs of such strokes in `pneudiag fit` extend it")


def sources_in(residual_names: list[str]) -> list[int]:
    """The columns of ``residual_names`` the balance is built on, when both pressures are there."""
    if all(s in residual_names for s in SOURCES):
        return [residual_names.index(s) for s in SOURCES]
    return []
