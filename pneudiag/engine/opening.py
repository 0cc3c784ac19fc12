"""The chamber-pressure residuals against the commanded valve opening: the valve's and the supply's faults.

A valve that lost gain, stuck, or whose null moved, and a supply that dropped, change the flow
the valve delivers for a given opening: the chamber-pressure residual then follows the opening,
    r_c,k ~ theta s_k (eq. 13-14: the mass flow is linear in the opening about the operating point),
with theta a fraction of a standard deviation (a nominal gain loss or supply drop moves the
whitened residual x by 0.1-0.3 sigma). That is the size of the healthy residual's own slow wander on
a fresh log, so the mean CUSUMs on x do not see it. But the model-error map (engine.modelerror)
has taken out whatever of the healthy residual follows the opening, so on a healthy log x carries
little of s; a fault that acts through the valve brings a correlation with it that the healthy
model error does not have. The test is the CUSUM of the product (a matched filter for theta s):

    z_k = SCALE clip(x_k s_k / S_REF, -Z_CLIP, Z_CLIP)

fed to the mean CUSUMs like any residual (k = 0.5 on z is k = 0.5 / SCALE = 0.2 on x s / S_REF:
tuned for theta s / S_REF ~ 0.4). Its variance statistic would only repeat the pressure
residual's, so calibration leaves its threshold infinite. Causal and stateless per sample.
Off unless the calibration asks for it (engine.calibrate.OPENING_DEFAULT: a single fast stroke at
full opening can still carry it over its threshold).

Measured before it was built (dev runs on the independent rigs f1 and f4, one open- and one
closed-loop log per fault; BENCHMARKS.md "The residuals against the opening"): against the largest
value the statistic took on 12 fresh healthy logs of all four profiles, the larger of the two
chambers' reached 8-76 x for a nominal valve gain loss, 2.6-380 x for a stuck spool, 8-32 x for a
supply drop and 6-12 x for a null shift; 0.2-4 x for the leaks, whose flow does not follow the
opening.
"""

from __future__ import annotations

import numpy as np
from numba import njit

SOURCES = ("kalman.pressure_p", "kalman.pressure_n")
NAMES = ("opening.pressure_p", "opening.pressure_n")
S_REF = 0.3  # a typical opening (a fraction of the half range)
Z_CLIP = 1.5  # one wild product counts at most this much (Huber-style, as evaluate.CLIP)
SCALE = 2.5  # so that evaluate.K_MEAN = 0.5 on z is 0.2 on x s / S_REF


@njit(cache=True)
def opening_into(x, src, u, out, col0):
    """out[:, col0 + j] = z of the residual column src[j] of x (n, m) against the opening u (n,).

    NaN where the residual or the opening is (a log without the valve command is not tested)."""
    for i in range(x.shape[0]):
        for j in range(src.shape[0]):
            v = x[i, src[j]] * u[i] / S_REF
            out[i, col0 + j] = SCALE * min(max(v, -Z_CLIP), Z_CLIP) if np.isfinite(v) else np.nan


def opening_columns(x: np.ndarray, src: np.ndarray, u: np.ndarray) -> np.ndarray:
    """The z columns (n, len(src)) of x's residual columns ``src`` against the opening u."""
    out = np.empty((x.shape[0], len(src)))
    opening_into(np.ascontiguousarray(x, dtype=np.float64), np.asarray(src, dtype=np.int64),
                 np.ascontiguousarray(u, dtype=np.float64), out, 0)
    return out


def sources_in(residual_names: list[str]) -> list[int]:
    """The columns of ``residual_names`` the opening test is built on, when all of them are there."""
    if all(s in residual_names for s in SOURCES):
        return [residual_names.index(s) for s in SOURCES]
    return []
