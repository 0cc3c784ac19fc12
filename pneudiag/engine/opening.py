"""The chamber-pressure residuals against the commanded valve opening: the valve's and the supply's faults.

A valve that lost gain, stuck, or whose null moved, and a supply that dropped, change the flow
the valve delivers for a given opening: the chamber-pressure residual then follows the opening,
    r_c,k ~ theta s_k (eq. 13-14: the mass flow is linear in the opening about the operating point),
with theta a fraction of a standard deviation (a nominal gain loss or supply drop moves the
whitened residual x by 0.1-0.3 sigma). That is the size of the healthy residual's own slow wander on
a fresh log, so the mean CUSUMs on x do not see it. But the model-error map (engine.modelerror)
has taken out whatever of the healthy residual follows the opening, so on a healthy log x carries
little of s; a fault that acts through the valve brings a correlation with it that the healthy
model error does not have. The test is a CUSUM of the likelihood ratio of that shift: for
x_k ~ N(theta s_k, 1) against N(0, 1) a sample adds
    L_k = theta_1 s_k x_k - theta_1^2 s_k^2 / 2,
whose penalty grows with s^2: a healthy bias b during a stroke at full opening (|s| = 1) only
accumulates if b > theta_1 / 2. Weighted by 1 / max(|s|, S_REF)^2 (the CUSUM's k is one constant
for every residual) and with x Huber-clipped at X_CLIP, that is

    z_k = C_LR clip(x_k, -X_CLIP, X_CLIP) psi(s_k),   psi(s) = S_REF s / max(|s|, S_REF)^2,

fed to the mean CUSUMs with k = 0.5 (C_LR = 1 / (S_REF THETA) makes k the penalty at |s| >= S_REF):
every sample at |s| >= S_REF adds C_LR S_REF theta - k on average for a shift theta s, and below
S_REF the penalty is larger than the ratio's (small openings tell little). psi is largest at
|s| = S_REF and falls as S_REF / |s| beyond, so a long stroke at full opening, where the
model-error map leaves its largest transient bias, weighs no more than any other opening. Its
variance statistic would only repeat the pressure residual's, so calibration leaves its
threshold infinite. Causal: each sample alone, given when its filter run started (SETTLE_S).

The first form, 2.5 clip(x s / 0.3, +-1.5) with the same k, weighed a sample by s: at full
opening it was a sign test whose penalty did not grow with s, and one fast stroke of a healthy
10 min log carried it over its threshold (BENCHMARKS.md "The residuals against the opening").
On by default since THETA is 1.6 (engine.calibrate.OPENING_DEFAULT; `fit --no-opening-test`
leaves it out).

Measured for the first form before it was built (dev runs on the independent rigs f1 and f4, one
open- and one closed-loop log per fault; BENCHMARKS.md "The residuals against the opening"): against the largest
value the statistic took on 12 fresh healthy logs of all four profiles, the larger of the two
chambers' reached 8-76 x for a nominal valve gain loss, 2.6-380 x for a stuck spool, 8-32 x for a
supply drop and 6-12 x for a null shift; 0.2-4 x for the leaks, whose flow does not follow the
opening. The form here was chosen on the quick foreign suite and 10 min healthy logs
(BENCHMARKS.md "The pressures against the opening as a likelihood ratio").
"""

from __future__ import annotations

import numpy as np
from numba import njit

SOURCES = ("kalman.pressure_p", "kalman.pressure_n")
NAMES = ("opening.pressure_p", "opening.pressure_n")
S_REF = 0.3  # a typical opening (a fraction of the half range): psi's peak
# The shift tuned for, in sigma per unit opening (0.48 sigma at S_REF); shifts from THETA / 2 accumulate.
# 1.2 accumulated the model's own error of foreign rig f1's open-loop strokes at s = -0.27 (x of
# +0.25 to +0.3 over each downward stroke, a valve-gain error no map feature took out) over a 10 min
# healthy log to 1.06 x its threshold; 1.6 held it to 0.63 x, and two sets of 10 min logs and the
# quick suite to none, with the same 108 of 120 detections; 2.0 lost 6 of them (BENCHMARKS.md, "The
# test against the opening on by default").
THETA = 1.6
C_LR = 2 * 0.5 / (S_REF * THETA)  # so that evaluate.K_MEAN = 0.5 is the ratio's penalty at |s| >= S_REF
X_CLIP = 1.5  # one wild residual counts at most this much (Huber-style, as evaluate.CLIP)
# Not tested in the first SETTLE_S of a filter run (the log's start, or after a time gap): the
# start-up mask (engine.stages.WARMUP_S) covers the filter's own transient, but a plant started
# cold is still filling its chambers for seconds (on foreign rig f3 the mean chamber pressure rose
# from 5.2 to 6.4 bar over the first 2 s of an open-loop log, a dev-run trace) and its residuals
# carry a bias of a few tenths of a sigma while it does; a test that integrates tenths of a sigma
# would take it for a valve fault.
SETTLE_S = 3.0


@njit(cache=True)
def opening_into(x, src, u, t, t0, out, col0):
    """out[:, col0 + j] = z of the residual column src[j] of x (n, m) against the opening u (n,),
    at the times t (n,) of a filter run started at t0.

    NaN where the residual or the opening is (a log without the valve command is not tested), and
    in the run's first SETTLE_S."""
    for i in range(x.shape[0]):
        if not (t[i] - t0 >= SETTLE_S):
            for j in range(src.shape[0]):
                out[i, col0 + j] = np.nan
            continue
        psi = S_REF * u[i] / max(abs(u[i]), S_REF) ** 2
        for j in range(src.shape[0]):
            v = x[i, src[j]]
            out[i, col0 + j] = C_LR * min(max(v, -X_CLIP), X_CLIP) * psi if np.isfinite(v * psi) else np.nan


def opening_columns(x: np.ndarray, src: np.ndarray, u: np.ndarray, t: np.ndarray, t0: float) -> np.ndarray:
    """The z columns (n, len(src)) of x's residual columns ``src`` against the opening u, at the
    times t of a filter run started at t0."""
    out = np.empty((x.shape[0], len(src)))
    opening_into(np.ascontiguousarray(x, dtype=np.float64), np.asarray(src, dtype=np.int64),
                 np.ascontiguousarray(u, dtype=np.float64), np.ascontiguousarray(t, dtype=np.float64), float(t0),
                 out, 0)
    return out


def sources_in(residual_names: list[str]) -> list[int]:
    """The columns of ``residual_names`` the opening test is built on, when all of them are there."""
    if all(s in residual_names for s in SOURCES):
        return [residual_names.index(s) for s in SOURCES]
    return []
