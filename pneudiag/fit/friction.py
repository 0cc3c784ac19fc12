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
