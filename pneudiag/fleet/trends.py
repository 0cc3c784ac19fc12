"""Trends of a health indicator and the time until it reaches its alarm size.

Trend: weighted least squares of y_i = a + b (t_i - t_ref), weights 1/sigma_i^2 (sigma_i the
indicator's standard deviation on log i), t_ref the latest log. The filters' sigma_i count
only the noise within one log; log-to-log scatter (operating conditions, temperature) is
usually larger, so the parameter covariance (X' W X)^-1 is scaled by the reduced chi-square
when it exceeds 1 (Birge ratio). The slope is significant when its two-sided t test against
zero (n - 2 degrees of freedom) gives p < ``alpha`` (0.05); otherwise no date is given. Across
one actuator's indicators the fleet report applies Holm's correction (health.holm), so that
a healthy actuator shows a spurious trend in 5 % of reports, not in 43 %.

Time to alarm: the trend line reaches the alarm size L at t* = t_ref + (L - a) / b. Its
interval comes from Monte Carlo over (a, b) drawn from the fitted multivariate t distribution
(n - 2 dof): draws whose slope points away from L never reach it and count as +inf, so the
upper bound can be "not within the forecast". The delta method (var t* = g' C g with
g = (-1/b, -(L - a)/b^2)) is computed beside it as a check; the two agree when the slope is
well determined and differ when b is near zero, where t* is far from normal.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import stats

ALPHA = 0.05
INTERVAL = 0.90  # the time-to-alarm interval: 5th to 95th percentile
MC_DRAWS = 20000
MIN_POINTS = 3
DAY_S = 86400.0
WEEK_S = 7 * DAY_S
SIGMA_FLOOR_REL = 1e-3  # a zero or missing sigma: this share of the series' spread (or of its size)


@dataclass
class Trend:
    n: int
    t_ref: float  # Unix s: the latest point
    intercept: float  # value at t_ref (display unit)
    slope_per_s: float
    cov: np.ndarray  # (2, 2) of (intercept, slope_per_s), Birge-scaled
    p_value: float
    significant: bool
    birge: float  # sqrt(reduced chi-square), >= 1 once applied
    dof: int

    @property
    def slope_per_week(self) -> float:
        return self.slope_per_s * WEEK_S

    @property
    def slope_std_per_week(self) -> float:
        return math.sqrt(max(self.cov[1, 1], 0.0)) * WEEK_S

    def value_at(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Trend value and its standard deviation at times ``t``."""
        x = np.asarray(t, dtype=float) - self.t_ref
        v = self.intercept + self.slope_per_s * x
        var = self.cov[0, 0] + 2 * x * self.cov[0, 1] + x * x * self.cov[1, 1]
        return v, np.sqrt(np.maximum(var, 0.0))


def fit_trend(t: np.ndarray, y: np.ndarray, sigma: np.ndarray, alpha: float = ALPHA) -> Trend | None:
    """Weighted least-squares line; None with fewer than MIN_POINTS points or a single time."""
    t, y, sigma = (np.asarray(a, dtype=float) for a in (t, y, sigma))
    ok = np.isfinite(t) & np.isfinite(y)
    t, y, sigma = t[ok], y[ok], sigma[ok]
    n = len(t)
    if n < MIN_POINTS or np.ptp(t) <= 0:
        return None
    floor = SIGMA_FLOOR_REL * max(float(np.std(y)), float(np.max(np.abs(y))), 1e-12)
    sigma = np.where(np.isfinite(sigma) & (sigma > 0), sigma, np.nan)
    if np.isnan(sigma).all():
        sigma = np.full(n, 1.0)  # no stated uncertainty: ordinary least squares, scaled by the scatter
    else:
        sigma = np.where(np.isnan(sigma), np.nanmax(sigma), sigma)
    sigma = np.maximum(sigma, floor)
    t_ref = float(t.max())
    X = np.column_stack([np.ones(n), t - t_ref])
    w = 1.0 / sigma**2
    XtW = X.T * w
    cov = np.linalg.inv(XtW @ X)
    beta = cov @ (XtW @ y)
    resid = y - X @ beta
    dof = n - 2
    chi2 = float(np.sum(w * resid**2))
    red = chi2 / dof if dof > 0 else 1.0
    birge = math.sqrt(max(red, 1.0))
    cov = cov * max(red, 1.0)
    se = math.sqrt(max(cov[1, 1], 0.0))
    if se == 0.0:
        p = 0.0 if beta[1] != 0 else 1.0
    else:
        p = float(2 * stats.t.sf(abs(beta[1]) / se, dof)) if dof > 0 else 1.0
    return Trend(n, t_ref, float(beta[0]), float(beta[1]), cov, p, p < alpha, birge, dof)


@dataclass
class TimeToAlarm:
    target: float  # the alarm size the trend is heading for (signed for two-sided indicators)
    already: bool  # the trend is at or beyond the alarm size now
    median_s: float  # from t_ref; inf when the median draw never reaches the alarm size
    low_s: float
    high_s: float  # inf: not reached within the forecast
    delta_s: float  # delta method: point estimate
    delta_std_s: float
    reach_probability: float  # share of draws whose line reaches the alarm size at all


def time_to_alarm(trend: Trend, alarm: float, two_sided: bool, rng: np.random.Generator | None = None,
                  draws: int = MC_DRAWS, interval: float = INTERVAL) -> TimeToAlarm | None:
    """When the trend reaches ``alarm`` (positive); None when the trend heads away from it.

    A one-sided indicator (a leak, a gain loss) alarms at +alarm; a two-sided one (a bias)
    at whichever of +-alarm its slope heads for."""
    a, b = trend.intercept, trend.slope_per_s
    target = alarm if (not two_sided or b >= 0) else -alarm
    direction = 1.0 if target > 0 else -1.0
    if direction * a >= abs(target):
        return TimeToAlarm(target, True, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0)
    if direction * b <= 0:
        return None
    rng = rng or np.random.default_rng(0)
    # multivariate t with dof degrees of freedom: normal draws over sqrt(chi2/dof)
    z = rng.multivariate_normal([a, b], trend.cov, size=draws, method="cholesky")
    if trend.dof > 0:
        z = np.array([a, b]) + (z - np.array([a, b])) / np.sqrt(rng.chisquare(trend.dof, size=draws) / trend.dof)[:, None]
    aa, bb = z[:, 0], z[:, 1]
    reach = direction * bb > 0
    tt = np.full(draws, np.inf)
    tt[reach] = (target - aa[reach]) / bb[reach]
    tt = np.maximum(tt, 0.0)  # a draw already past the alarm size: reached now
    lo_q, hi_q = (1 - interval) / 2, 1 - (1 - interval) / 2
    med, lo, hi = (float(np.quantile(tt, q, method="inverted_cdf")) for q in (0.5, lo_q, hi_q))
    t_delta = (target - a) / b
    g = np.array([-1.0 / b, -(target - a) / b**2])
    sd = float(math.sqrt(max(g @ trend.cov @ g, 0.0)))
    return TimeToAlarm(target, False, med, lo, hi, float(t_delta), sd, float(reach.mean()))
