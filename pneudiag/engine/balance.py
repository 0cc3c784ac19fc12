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

Off by default (engine.calibrate.BALANCE_DEFAULT; `fit --balance-test` calibrates it). The model
has no supply droop: a supply line that sags under the valve's draw fills the filling chamber
more slowly than the model says while the exhausting one empties as predicted, which is air lost
to the balance. On foreign rig f5's 10 min open-loop square log of the second long-log set (a
wider square than its training square) that held c at -0.14 for the whole log, a nominal leak's
size, and the test crossed its threshold 12.8 x; simulated again with the plant's supply line
ideal, c is +0.06 and the test stays at 0.12 of its threshold (dev runs; BENCHMARKS.md, "The
chambers' balance").
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .evaluate import CLIP, K_MEAN
from .opening import SETTLE_S

SOURCES = ("kalman.pressure_p", "kalman.pressure_n")
NAME = "balance.chambers"
TESTED = ("down",)  # the air lost; calibration leaves the other statistics' thresholds infinite
# The CUSUM's reference in units of c: a shift of c beyond K_SHIFT accumulates. 0.1: nominal external
# leaks hold c at -0.1 to -0.4, the healthy 5 min logs' one-second means of c stay above -0.19 (see above).
K_SHIFT = 0.1
C_SCALE = K_MEAN / K_SHIFT
X_CLIP = CLIP / C_SCALE  # one sample adds at most evaluate.CLIP, as any other residual
_ROOT2 = math.sqrt(2.0)


@njit(cache=True)
def balance_into(x, src, t, t0, out, col):
    """out[:, col] = z of the sum of x's residual columns src[0] and src[1] (n, m), at the times t
    of a filter run started at t0: NaN where either residual is, and in the run's first SETTLE_S."""
    for i in range(x.shape[0]):
        c = (x[i, src[0]] + x[i, src[1]]) / _ROOT2
        if not (t[i] - t0 >= SETTLE_S) or not np.isfinite(c):
            out[i, col] = np.nan
        else:
            out[i, col] = C_SCALE * min(max(c, -X_CLIP), X_CLIP)


def balance_column(x: np.ndarray, src, t: np.ndarray, t0: float) -> np.ndarray:
    """The z column (n,) of the sum of x's residual columns ``src`` (pressure_p, pressure_n), at the
    times t of a filter run started at t0."""
    out = np.empty((x.shape[0], 1))
    balance_into(np.ascontiguousarray(x, dtype=np.float64), np.asarray(src, dtype=np.int64),
                 np.ascontiguousarray(t, dtype=np.float64), float(t0), out, 0)
    return out[:, 0]


def sources_in(residual_names: list[str]) -> list[int]:
    """The columns of ``residual_names`` the balance is built on, when both pressures are there."""
    if all(s in residual_names for s in SOURCES):
        return [residual_names.index(s) for s in SOURCES]
    return []
