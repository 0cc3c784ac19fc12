"""Friction laws as linear regressions, with the Stribeck velocity by variable projection.

The friction law of the model (model.actuator, eq. 12 with a Stribeck term):
    F_f(v) = b v + (F_c + F_s exp(-(v / v_s)^2)) tanh(v / v_eps)
is linear in (b, F_c, F_s) for a given Stribeck velocity v_s. `fit_regression` solves any
regression y = X theta (+ F_s S(v_s), the Stribeck column, when asked) by least squares
with the errors-in-variables correction (the regressors' own noise variance taken off the
normal equations), finds v_s by variable projection (the residual sum of squares profiled
over a log-spaced grid of v_s, then refined by a bounded scalar search in ln v_s), and gives
the covariance of every parameter, v_s included, by the batch-means sandwich (residuals
correlated over a filter window). The force balance of `pneudiag fit` (fit.identify) and the
friction-law check on real measurements (tests/test_friction_realdata.py) both use it.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize_scalar

STRIBECK_GRID = np.geomspace(1e-3, 0.3, 31)  # m/s: v_s is searched over 1 mm/s .. 0.3 m/s
MIN_EIGEN = 1e-9  # smallest eigenvalue of the scaled normal equations for a solvable fit


@dataclass
class RegressionFit:
    theta: np.ndarray  # the linear parameters, in the order of X's columns (+ F_s last if Stribeck)
    v_s: float | None  # the Stribeck velocity (m/s), None without the Stribeck column
    cov: np.ndarray  # covariance of (theta, v_s)
    residual: np.ndarray  # y - prediction
    solvable: bool  # False: the normal equations are singular once the regressors' noise is removed
    v_s_at_edge: bool = False  # the best v_s lies on the edge of the searched grid

    def stderr(self) -> np.ndarray:
        return np.sqrt(np.maximum(np.diag(self.cov), 0.0))

    @property
    def sse(self) -> float:
        return float(self.residual @ self.residual)


def batch_covariance(J: np.ndarray, e: np.ndarray, blocks: np.ndarray, normal: np.ndarray | None = None) -> np.ndarray:
    """(N)^-1 (sum_b G_b G_b') (N)^-1 with G_b the sum over block b of J_t e_t, N = J'J (or the
    corrected normal matrix): least-squares covariance with residuals correlated within blocks."""
    if J.shape[1] == 0:
        return np.zeros((0, 0))
    inv = np.linalg.pinv(J.T @ J if normal is None else normal)
    g = J * e[:, None]
    nb = int(blocks.max()) + 1 if len(blocks) else 0
    G = np.column_stack([np.bincount(blocks, weights=g[:, j], minlength=nb) for j in range(J.shape[1])])
    return inv @ (G.T @ G) @ inv


def _solve(X: np.ndarray, y: np.ndarray, noise: np.ndarray):
    """Least squares with the regressors' noise taken off: (X'X - diag(noise)) theta = X'y.

    Returns (theta, corrected normal matrix) or (None, None) when it is singular."""
    if X.shape[1] == 0:
        return np.zeros(0), np.zeros((0, 0))
    normal = X.T @ X - np.diag(noise)
    scale = np.sqrt(np.maximum(np.diag(X.T @ X), 1e-300))
    normal_s = normal / np.outer(scale, scale)
    if np.linalg.eigvalsh(normal_s).min() <= MIN_EIGEN:
        return None, None
    return np.linalg.solve(normal_s, (X.T @ y) / scale) / scale, normal


def fit_regression(y: np.ndarray, X: np.ndarray, noise: np.ndarray, blocks: np.ndarray,
                   stribeck: Callable[[float], np.ndarray] | None = None,
                   v_s_grid: np.ndarray = STRIBECK_GRID) -> RegressionFit:
    """Fit y = X theta (+ F_s stribeck(v_s)) as the module docstring says.

    ``noise`` (X's columns) is the summed noise variance of each regressor (errors in
    variables); ``blocks`` the batch-means block of each row; ``stribeck(v_s)`` the Stribeck
    column exp(-(v/v_s)^2) tanh(v/v_eps) at the rows, filtered as the other columns are."""
    if stribeck is None:
        theta, normal = _solve(X, y, noise)
        if theta is None:
            return RegressionFit(np.zeros(X.shape[1]), None, np.zeros((X.shape[1],) * 2), y.copy(), False)
        e = y - X @ theta
        return RegressionFit(theta, None, batch_covariance(X, e, blocks, normal), e, True)
    noise_s = np.append(noise, 0.0)

    def sse(log_vs: float) -> float:
        Xs = np.column_stack([X, stribeck(math.exp(log_vs))])
        theta, _ = _solve(Xs, y, noise_s)
        if theta is None:
            return math.inf
        e = y - Xs @ theta
        return float(e @ e)

    logs = np.log(v_s_grid)
    profile = np.array([sse(lv) for lv in logs])
    if not np.isfinite(profile).any():
        k = X.shape[1] + 2
        return RegressionFit(np.zeros(k - 1), float(v_s_grid[0]), np.zeros((k, k)), y.copy(), False)
    i = int(np.nanargmin(np.where(np.isfinite(profile), profile, np.nan)))
    edge = i in (0, len(logs) - 1)
    lo, hi = logs[max(i - 1, 0)], logs[min(i + 1, len(logs) - 1)]
    best = logs[i]
    if hi > lo:
        res = minimize_scalar(sse, bounds=(lo, hi), method="bounded", options={"xatol": 1e-3})
        if res.fun <= profile[i]:
            best = float(res.x)
    v_s = math.exp(best)
    Xs = np.column_stack([X, stribeck(v_s)])
    theta, normal = _solve(Xs, y, noise_s)
    e = y - Xs @ theta
    # The covariance of (theta, v_s): the Jacobian gains the column F_s d S / d v_s (central
    # difference in ln v_s); the normal matrix is the corrected one, bordered by that column.
    h = 1e-4
    dS = (stribeck(v_s * math.exp(h)) - stribeck(v_s * math.exp(-h))) / (2 * h * v_s)
    J = np.column_stack([Xs, theta[-1] * dS])
    border = J.T @ J
    border[: Xs.shape[1], : Xs.shape[1]] = normal
    cov = batch_covariance(J, e, blocks, border)
    return RegressionFit(theta, v_s, cov, e, True, edge)


def stribeck_column(v: np.ndarray, v_eps: float, v_s: float) -> np.ndarray:
    """exp(-(v / v_s)^2) tanh(v / v_eps): the Stribeck regressor, times F_s the breakaway excess."""
    return np.exp(-((v / v_s) ** 2)) * np.tanh(v / v_eps)


def block_ids(lengths: list[int], block: int) -> np.ndarray:
    """Block index of each row, rows stacked segment after segment, blocks of ``block`` rows."""
    ids, offset = [], 0
    for n in lengths:
        b = np.arange(n) // max(block, 1)
        ids.append(b + offset)
        offset += int(b.max()) + 1 if n else 0
    return np.concatenate(ids) if ids else np.zeros(0, dtype=int)


def r2(y: np.ndarray, e: np.ndarray) -> float:
    """Share of y's variance the model explains (the VAF, as a fraction)."""
    var = float(np.var(y))
    return float(1.0 - np.var(e) / var) if var > 0 else float("nan")


def worst_regions(y: np.ndarray, e: np.ndarray, features: dict[str, tuple[np.ndarray, str, float]],
                  bins: int = 5, min_share: float = 0.02) -> list[dict]:
    """Where a model equation fits worst: for each feature (values, unit, display factor),
    its quantile bins, and the bin with the largest rms residual; sorted worst first.

    Each entry: feature, range (in the display unit), samples, rms residual, its ratio to the
    overall rms and that bin's R^2 (the share of y's variance within the bin it explains)."""
    n = len(e)
    if n == 0:
        return []
    overall = float(np.sqrt(np.mean(e**2)))
    out = []
    for name, (values, unit, factor) in features.items():
        ok = np.isfinite(values)
        if ok.sum() < bins * 10:
            continue
        edges = np.unique(np.quantile(values[ok], np.linspace(0, 1, bins + 1)))
        if len(edges) < 2:
            continue
        which = np.clip(np.searchsorted(edges, values, side="right") - 1, 0, len(edges) - 2)
        worst = None
        for b in range(len(edges) - 1):
            sel = ok & (which == b)
            if sel.sum() < max(10, min_share * n):
                continue
            rms = float(np.sqrt(np.mean(e[sel] ** 2)))
            if worst is None or rms > worst["rms"]:
                worst = {"feature": name, "unit": unit, "range": [float(edges[b] * factor), float(edges[b + 1] * factor)],
                         "samples": int(sel.sum()), "rms": rms, "rms_ratio": rms / overall if overall > 0 else float("nan"),
                         "R2": r2(y[sel], e[sel])}
        if worst is not None:
            out.append(worst)
    return sorted(out, key=lambda d: -d["rms_ratio"])


# --- friction measured on a rig: rod force less the pressure force ----------------------------


@dataclass
class MeasuredFriction:
    """Friction force and velocity of a friction test, at the samples whose window is whole."""

    t: np.ndarray  # s
    velocity: np.ndarray  # m/s, local linear fit of the position over the window
    friction: np.ndarray  # N, rod force - gauge pressure x area, averaged over the same window
    pressure: np.ndarray  # Pa absolute, averaged over the same window
    window_s: float


def local_fit(t: np.ndarray, y: np.ndarray, half_window_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean and slope of y over [t - h, t + h] by least squares on the samples' own times
    (irregular sampling as it is: no resampling), and the number of samples in each window.

    With S_k the window sums of 1, t, t^2, y, t y (from cumulative sums, t centred for rounding):
    slope = (S1 Sty - St Sy) / (S1 Stt - St^2), mean = Sy / S1."""
    tc = t - t[0]
    lo = np.searchsorted(tc, tc - half_window_s, side="left")
    hi = np.searchsorted(tc, tc + half_window_s, side="right")

    def wsum(z):
        c = np.concatenate([[0.0], np.cumsum(z)])
        return c[hi] - c[lo]

    # centre times on each window's own sample to keep the sums well conditioned
    s1 = (hi - lo).astype(float)
    st, stt = wsum(tc), wsum(tc * tc)
    sy, sty = wsum(y), wsum(tc * y)
    den = s1 * stt - st * st
    with np.errstate(invalid="ignore", divide="ignore"):
        slope = np.where(den > 0, (s1 * sty - st * sy) / den, np.nan)
        mean = np.where(s1 > 0, sy / s1, np.nan)
    return mean, slope, hi - lo


def measured_friction(t: np.ndarray, position: np.ndarray, pressure_abs: np.ndarray, rod_force: np.ndarray,
                      bore_m: float, p_atm: float = 101_325.0, half_window_s: float = 0.04,
                      max_gap_s: float = 0.05) -> MeasuredFriction:
    """Friction of a single-chamber cylinder whose rod is driven externally (a friction test):
    F_f = F_rod - (P - P_atm) A, A = pi/4 bore^2 (the force balance, eq. 12, at negligible
    acceleration), and the velocity as the slope of a local linear fit of the position over
    +-half_window_s on the samples' own times; the force and pressure are averaged over the
    same window, so both sides of the friction law see the same filter. Windows that span a
    recording gap longer than max_gap_s or hold fewer than 5 samples are dropped."""
    area = math.pi / 4.0 * bore_m**2
    force = rod_force - (pressure_abs - p_atm) * area
    f_mean, _, count = local_fit(t, force, half_window_s)
    _, v, _ = local_fit(t, position, half_window_s)
    p_mean, _, _ = local_fit(t, pressure_abs, half_window_s)
    gap = np.concatenate([[False], np.diff(t) > max_gap_s])
    near_gap = local_fit(t, gap.astype(float), half_window_s)[0] > 0
    ok = (count >= 5) & ~near_gap & np.isfinite(v) & np.isfinite(f_mean)
    edge = (t - t[0] < half_window_s) | (t[-1] - t < half_window_s)
    ok &= ~edge
    return MeasuredFriction(t[ok], v[ok], f_mean[ok], p_mean[ok], half_window_s)


@dataclass
class FrictionLawFit:
    """A friction law fitted to measured friction (`fit_friction_law`)."""

    terms: dict[str, float]  # coefficient per term (SI: N, N s/m, N/Pa, m/s)
    stderr: dict[str, float]
    rms_N: float
    r2: float
    samples: int


def fit_friction_law(parts: list[MeasuredFriction], v_eps: float, *, pressure: bool = False, stribeck: bool = False,
                     block: int = 20) -> FrictionLawFit:
    """Fit F_f = offset_i + b v + (F_c + k_p (P - P_atm) + F_s exp(-(v/v_s)^2)) tanh(v / v_eps)
    to friction measurements (one offset per measurement: a load cell's zero and the effective
    piston area's error, p dA, differ between runs), by `fit_regression`, the force balance's
    solver. ``pressure`` adds the Coulomb level's growth with gauge pressure k_p (N/Pa),
    ``stribeck`` the breakaway F_s and its velocity v_s."""
    v = np.concatenate([m.velocity for m in parts])
    y = np.concatenate([m.friction for m in parts])
    gauge = np.concatenate([m.pressure for m in parts]) - 101_325.0
    n = len(y)
    sw = np.tanh(v / v_eps)
    offsets = np.zeros((n, len(parts)))
    row = 0
    for j, m in enumerate(parts):
        offsets[row:row + len(m.velocity), j] = 1.0
        row += len(m.velocity)
    cols = [offsets, v[:, None], sw[:, None]]
    names = [f"offset_{j}_N" for j in range(len(parts))] + ["viscous_N_s_per_m", "coulomb_N"]
    if pressure:
        cols.append((gauge * sw)[:, None])
        names.append("coulomb_per_Pa_N_per_Pa")
    X = np.hstack(cols)
    blocks = block_ids([len(m.velocity) for m in parts], block)
    fit = fit_regression(y, X, np.zeros(X.shape[1]), blocks,
                         (lambda vs: stribeck_column(v, v_eps, vs)) if stribeck else None)
    if stribeck:
        names += ["stribeck_N", "stribeck_velocity_m_per_s"]
    values = list(fit.theta) + ([fit.v_s] if stribeck else [])
    se = fit.stderr()
    return FrictionLawFit(dict(zip(names, map(float, values))), dict(zip(names, map(float, se))),
                          float(np.sqrt(fit.sse / n)), r2(y, fit.residual), n)
