"""Residual evaluation: normalisation learnt from healthy data, CUSUM tests, thresholds
calibrated for a stated mean time between false alarms.

Each residual channel r (an innovation divided by its predicted standard deviation) is
normalised by the mean and standard deviation it had on healthy logs, x = (r - mu) / sigma,
and watched by three one-sided CUSUMs (Page 1954):
    up    g+ = max(0, g+ + x - k)            a positive mean shift
    down  g- = max(0, g- - x - k)            a negative mean shift
    var   gv = max(0, gv + x^2 - 1 - k_v)    a variance increase (a gain loss or a noisy
                                             sensor moves no mean, it widens the residual)
(each sample first clipped to +-6, a Huber-style guard against single outliers).
An alarm is raised when a statistic crosses its threshold h; the onset is estimated as the
last sample at which that statistic was zero (the CUSUM's change-point estimate).

Thresholds. At 1 kHz one false alarm per 100 h is one in 3.6e8 samples, far beyond what
textbook settings give, and real residuals are coloured, so i.i.d. formulas do not hold.
``calibrate_threshold`` therefore works on the healthy data (peaks over threshold, Coles
2001, ch. 4): it collects the peak of every excursion of a statistic above zero, fits a
generalised Pareto tail to the largest peaks and extrapolates it to the rate asked for.
The shape is kept in [0, 0.5]: never a lighter tail than the exponential (the tail of an
i.i.d. CUSUM's peaks), heavier where the data say so (a residual whose model error comes
in bursts, such as fast transients, has a heavy tail, and an exponential fitted to it
puts the threshold too low). The threshold never goes below 1.25 x the largest peak
seen on healthy data, nor below what MIN_ALARM_SAMPLES clipped samples add (``min_threshold``):
a healthy residual's rare bursts (a command step the spool's lag smears, a piston that
sticks) last a few samples, and a burst one sample longer than 3 min of training held must not
alarm; an abrupt fault lasts, and pays at most those few samples of delay.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from .modelerror import ErrorMap

K_MEAN = 0.5  # detects a mean shift of ~1 sigma fastest
K_VAR = 1.5  # detects a variance ratio of ~2.5 and more
CLIP = 6.0  # cusum_run's clip: the most one sample adds is CLIP - k (mean), CLIP^2 - 1 - k_v (variance)
KINDS = ("up", "down", "var")
DEFAULT_FALSE_ALARM_HOURS = 100.0
MIN_THRESHOLD = 8.0
# No alarm from fewer wild samples than this. On the foreign plants (benchmarks/foreign) the
# thresholds that 3 min of healthy logs gave were as low as 2.1 clipped samples (rig f3's
# pressure variance statistics, set at a command step's 2-sample burst) and 3.0 (f1's kinematic
# residual); fresh healthy logs took both past them with bursts of 3 (BENCHMARKS.md).
MIN_ALARM_SAMPLES = 4


@njit(cache=True)
def cusum_run(x, mask, k_mean, k_var, g0, clip=CLIP):
    """Three CUSUMs over x (n,); masked or NaN samples hold the statistics. Returns (n, 3) and the last state.

    Each sample is clipped to +-clip first, so that one outlier of a healthy residual (a fast
    transient the model gets slightly wrong) adds at most clip - k; an abrupt fault, tens of
    sigma and lasting, still crosses a threshold within a few samples.
    """
    out = np.empty((x.shape[0], 3))
    g = np.empty(3)
    g[0], g[1], g[2] = g0[0], g0[1], g0[2]
    cusum_into(x, mask, k_mean, k_var, g, clip, out)
    return out, g


@njit(cache=True)
def cusum_into(x, mask, k_mean, k_var, g, clip, out):
    """`cusum_run` into out (n, 3) from state g (3,), which it leaves at the last state (no allocation)."""
    gp, gm, gv = g[0], g[1], g[2]
    for i in range(x.shape[0]):
        xi = min(max(x[i], -clip), clip)  # Huber-style: one wild sample cannot raise an alarm alone
        if not mask[i] and np.isfinite(x[i]):
            gp = max(0.0, gp + xi - k_mean)
            gm = max(0.0, gm - xi - k_mean)
            gv = max(0.0, gv + xi * xi - 1.0 - k_var)
        out[i, 0] = gp
        out[i, 1] = gm
        out[i, 2] = gv
    g[0], g[1], g[2] = gp, gm, gv


@dataclass
class ChannelNorm:
    """How one residual channel looked on healthy data, and its thresholds.

    With an ``error_map`` (engine.modelerror) the channel's systematic model error, its scale
    and its colour are taken out before the CUSUMs; mean and std then stay 0 and 1."""

    mean: float = 0.0
    std: float = 1.0
    h_up: float = 25.0
    h_down: float = 25.0
    h_var: float = 60.0
    error_map: ErrorMap | None = None

    def threshold(self, kind: str) -> float:
        return {"up": self.h_up, "down": self.h_down, "var": self.h_var}[kind]

    def to_dict(self) -> dict:
        d = {"mean": self.mean, "std": self.std, "h_up": self.h_up, "h_down": self.h_down, "h_var": self.h_var}
        if self.error_map is not None:
            d["error_map"] = self.error_map.to_dict()
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "ChannelNorm":
        emap = ErrorMap.from_dict(d["error_map"]) if "error_map" in d else None
        return cls(**{k: float(d[k]) for k in ("mean", "std", "h_up", "h_down", "h_var") if k in d}, error_map=emap)


def excursion_peaks(stat: np.ndarray) -> np.ndarray:
    """The peak of each excursion of a CUSUM statistic above zero."""
    pos = stat > 0
    if not pos.any():
        return np.zeros(0)
    edges = np.diff(np.concatenate([[0], pos.astype(np.int8), [0]]))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    return np.maximum.reduceat(stat, starts)[: len(ends)] if len(starts) else np.zeros(0)


MAX_TAIL_SHAPE = 0.5
TAIL_FRACTION = 0.05  # the share of the largest excursion peaks the tail is fitted to
TAIL_MIN = 50


def tail_fit(exceedances: np.ndarray, max_shape: float = MAX_TAIL_SHAPE) -> tuple[float, float]:
    """(shape xi, scale sigma) of a generalised Pareto fit to exceedances, xi in [0, max_shape]."""
    from scipy import stats  # here: scipy.stats costs ~0.5 s to import and only calibration needs it

    mean = max(float(np.mean(exceedances)), 1e-3)
    if len(exceedances) < 10 or float(np.ptp(exceedances)) <= 0.0 or max_shape <= 0.0:
        return 0.0, mean  # too few to tell a shape: exponential
    xi, _, sigma = stats.genpareto.fit(exceedances, floc=0.0)
    if not np.isfinite(xi) or xi <= 0.0:
        return 0.0, mean  # exponential: its maximum-likelihood scale is the mean
    if xi > max_shape:
        _, _, sigma = stats.genpareto.fit(exceedances, f0=max_shape, floc=0.0)
        xi = max_shape
    return float(xi), max(float(sigma), 1e-3)


def min_threshold(kind: str) -> float:
    """The lowest threshold of a statistic of ``kind``: what MIN_ALARM_SAMPLES samples clipped at
    +-CLIP add to it (CLIP - k a mean CUSUM, CLIP^2 - 1 - k_v the variance CUSUM)."""
    per_sample = CLIP * CLIP - 1.0 - K_VAR if kind == "var" else CLIP - K_MEAN
    return max(MIN_ALARM_SAMPLES * per_sample, MIN_THRESHOLD)


def calibrate_threshold(peaks: np.ndarray, hours: float, false_alarm_hours: float = DEFAULT_FALSE_ALARM_HOURS,
                        max_shape: float = MAX_TAIL_SHAPE, floor: float = 1.25, kind: str = "up") -> float:
    """The threshold giving one false alarm per ``false_alarm_hours`` for a statistic of ``kind``
    (see the module docstring)."""
    if hours <= 0 or len(peaks) == 0:
        return min_threshold(kind)
    peaks = np.sort(peaks)
    n_tail = min(max(TAIL_MIN, int(TAIL_FRACTION * len(peaks))), len(peaks))
    tail = peaks[-n_tail:]
    u = float(tail[0])
    xi, sigma = tail_fit(tail[1:] - u, max_shape)
    # return level: the u + x passed once per false_alarm_hours, given n_tail / hours pass u
    ratio = max(n_tail / hours * false_alarm_hours, 1.0)
    h = u + (sigma * math.log(ratio) if xi == 0.0 else sigma / xi * (ratio**xi - 1.0))
    return float(max(h, floor * peaks[-1], min_threshold(kind)))


def first_alarm(stat: np.ndarray, h: float) -> tuple[int, int] | None:
    """(onset index, alarm index) of the first crossing of h, or None."""
    above = np.flatnonzero(stat > h)
    if not len(above):
        return None
    k = int(above[0])
    zeros = np.flatnonzero(stat[: k + 1] <= 0.0)
    onset = int(zeros[-1]) + 1 if len(zeros) else 0
    return onset, k
