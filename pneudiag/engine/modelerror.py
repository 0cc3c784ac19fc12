"""What the fitted model still gets wrong on healthy data, learnt there and taken out before testing.

A real rig's valve, air and friction never follow the model exactly, so the Kalman filter's
normalised innovations r = e / sqrt(S) keep a systematic, operating-point dependent part
(the flow law's error is largest in fast strokes near full opening, the friction law's at
reversals), a scale that changes with the regime, and colour. A CUSUM integrates all three;
calibrated on healthy data its thresholds become huge and it goes blind (issue #7: 1e4-1e5
on an independent plant). Per residual channel, learnt on healthy data only:

    m(phi)   = beta' M(phi)                    the systematic part (least squares)
    v(phi)   = gamma' V(phi),  gamma >= 0       its variance about it (non-negative least squares
                                                on the squared deviations: heteroscedastic)
    x_k      = (r_k - m(phi_k)) / sqrt(v(phi_k))
    w_k      = (x_k - sum_i a_i x_{k-i}) / sd   AR(p) whitening (least squares on healthy x)

The operating point phi_k is the filter's PRIOR at k (before the measurement at k is used)
and the model's derivative there, f(z_k^-, u_k): causal, and not moved by the innovation a
fault makes at k. Features are clipped to the range they had in training: the map is not
extrapolated to operating points it never saw (and ``coverage`` says how much of a log was
outside it). Faults are not in the training data, so the map cannot learn them away: a leak
or a bias moves r off m(phi), and the test sees it at full size.

Everything runs in compiled loops; the AR history (m, p) is the state a stream carries.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from ..model.actuator import P_PATM, P_PS, derivatives
from .lpv import NZ

N_MEAN, N_VAR = 22, 11
DEFAULT_ORDER = 8
VAR_FLOOR = 1e-2  # the map never scales a residual up by more than 10
RIDGE = 1e-6  # relative: keeps the least squares well posed on a log that leaves a feature still
NEAR_END_M = 5e-3


@njit(cache=True)
def features(zs, u_open, P, F, stroke, Mf, Vf):
    """Mean features Mf (n, N_MEAN) and variance features Vf (n, N_VAR) at each prior z_k^-.

    Mean: the flow law's error on each metering edge, as the edge's opening times a quadratic
    in its pressure ratio (supply -> p: s+ and Pp/Ps; p -> exhaust: s- and Pa/Pp; likewise for
    n with the opposite opening): what an ISO 6358 valve with another critical ratio, or a
    flow gain that is not linear in the opening, leaves; the chambers' rates of change (air
    between isothermal and adiabatic, heat transfer); speed, Coulomb and Stribeck-shaped
    terms (friction); the pressure difference (leakage across the spool); position and
    end-stop proximity (dead volumes, cushioning); the spool's lag behind its command.
    Variance: the squared rates of change, opening, speed, end-stop proximity, spool lag, and
    the speeds near sticking, where a friction law's knee (Coulomb, Stribeck) is least certain.
    f = (dPp/dt, dPn/dt, dx/dt, dv/dt, ds/dt) is the model's at the prior (actuator.derivatives);
    scales: 1 MPa/s, 10 m/s^2, 0.1 m/s, so that a fast stroke's features are O(1)."""
    n = zs.shape[0]
    f5 = np.empty(NZ)
    z = np.empty(NZ)
    for k in range(n):
        for i in range(NZ):
            z[i] = zs[k, i]
        _feature_row(z, u_open[k], P, F, stroke, f5, Mf[k], Vf[k])


@njit(cache=True, inline="always")
def _feature_row(z, u, P, F, stroke, f5, Mf, Vf):
    """`features` at one prior z (NZ,) and opening command u, into the rows Mf (N_MEAN,), Vf (N_VAR,)."""
    ps, pa = P[P_PS], P[P_PATM]
    derivatives(z, u, False, P, F, f5)  # eq. (10)-(12) without the Jacobian the filter needs
    s, v = z[4], z[3]
    pp, pn = max(z[0], 1.0), max(z[1], 1.0)
    dpp, dpn, acc = f5[0] * 1e-6, f5[1] * 1e-6, f5[3] * 0.1
    du = (u - s) if np.isfinite(u) else 0.0  # the spool's lag behind its command
    d_end = min(z[2], stroke - z[2])
    near = math.exp(-max(d_end, 0.0) / NEAR_END_M)
    sp, sm = max(s, 0.0), max(-s, 0.0)
    r1, r2, r3, r4 = min(pp / ps, 1.0), min(pa / pp, 1.0), min(pn / ps, 1.0), min(pa / pn, 1.0)
    Mf[0] = 1.0
    Mf[1] = sp
    Mf[2] = sp * r1
    Mf[3] = sp * r1 * r1
    Mf[4] = sm
    Mf[5] = sm * r2
    Mf[6] = sm * r2 * r2
    Mf[7] = sm * r3
    Mf[8] = sm * r3 * r3
    Mf[9] = sp * r4
    Mf[10] = sp * r4 * r4
    Mf[11] = dpp
    Mf[12] = dpn
    Mf[13] = 10.0 * v
    Mf[14] = math.tanh(v / 0.005)
    Mf[15] = math.copysign(math.exp(-abs(v) / 0.02), v)
    Mf[16] = acc
    Mf[17] = (z[0] - z[1]) * 1e-5
    Mf[18] = (z[0] + z[1]) * 1e-5
    Mf[19] = z[2] / stroke - 0.5
    Mf[20] = near
    Mf[21] = du
    Vf[0] = 1.0
    Vf[1] = dpp * dpp
    Vf[2] = dpn * dpn
    Vf[3] = acc * acc
    Vf[4] = abs(s)
    Vf[5] = s * s
    Vf[6] = 100.0 * v * v
    Vf[7] = near
    Vf[8] = du * du
    Vf[9] = math.exp(-abs(v) / 0.01)  # near sticking: the friction law's knee
    Vf[10] = math.exp(-abs(v) / 0.05) * abs(s)  # breakaway under a driven spool


@njit(cache=True)
def whiten(r, Mf, Vf, mask, beta, gamma, ar, sd, lo, hi, hist):
    """w (n, m) from normalised innovations r (n, m); hist (m, p) is the AR state, updated.

    Masked or missing samples give NaN and restart the AR history (what follows a masked
    stretch is not predicted from before it)."""
    n, m = r.shape
    w = np.full((n, m), np.nan)
    mc, vc = np.empty(Mf.shape[1]), np.empty(Vf.shape[1])
    for k in range(n):
        _clip_row(Mf[k], Vf[k], lo, hi, mc, vc)
        for j in range(m):
            w[k, j] = _whiten_sample(j, r[k, j], mask[k], mc, vc, beta, gamma, ar, sd, hist)
    return w


@njit(cache=True, inline="always")
def _clip_row(Mf, Vf, lo, hi, mc, vc):
    """The feature rows clipped to the training range (the map is not extrapolated)."""
    nm = Mf.shape[0]
    for i in range(nm):
        mc[i] = min(max(Mf[i], lo[i]), hi[i])
    for i in range(Vf.shape[0]):
        vc[i] = min(max(Vf[i], lo[nm + i]), hi[nm + i])


@njit(cache=True, inline="always")
def _whiten_sample(j, rk, masked, mc, vc, beta, gamma, ar, sd, hist):
    """`whiten` of channel j's residual rk at one sample with clipped feature rows mc, vc (NaN if masked)."""
    mu = 0.0
    for i in range(mc.shape[0]):
        mu += beta[j, i] * mc[i]
    var = 0.0
    for i in range(vc.shape[0]):
        var += gamma[j, i] * vc[i]
    return _whiten_mapped(j, rk, masked, mu, var, ar, sd, hist)


@njit(cache=True, inline="always")
def _whiten_mapped(j, rk, masked, mu, var, ar, sd, hist):
    """`_whiten_sample` with the map's mean mu and variance var of this sample already formed."""
    p = ar.shape[1]
    if masked or not np.isfinite(rk):
        for i in range(p):
            hist[j, i] = 0.0
        return np.nan
    x = (rk - mu) / math.sqrt(max(var, VAR_FLOOR))
    pred = 0.0
    for i in range(p):
        pred += ar[j, i] * hist[j, i]
    for i in range(p - 1, 0, -1):
        hist[j, i] = hist[j, i - 1]
    if p:
        hist[j, 0] = x
    return (x - pred) / sd[j]


@njit(cache=True)
def count_outside(Mf, Vf, mask, lo, hi):
    """(unmasked samples, those with a feature beyond the training range by more than 5 % of it)."""
    judged = outside = 0
    for k in range(Mf.shape[0]):
        if mask[k]:
            continue
        judged += 1
        if _outside(Mf[k], Vf[k], lo, hi):
            outside += 1
    return judged, outside


@njit(cache=True, inline="always")
def _outside(Mf, Vf, lo, hi):
    nm = Mf.shape[0]
    for i in range(nm + Vf.shape[0]):
        f = Mf[i] if i < nm else Vf[i - nm]
        margin = 0.05 * max(hi[i] - lo[i], 1e-9)
        if f < lo[i] - margin or f > hi[i] + margin:
            return True
    return False


MAX_CHANNELS = 4  # a filter's residual channels: at most the four sensors (lpv.SENSORS)
# normalise_whiten_into's scratch: the prior and the model's derivative (NZ each), the feature
# rows and their clipped copies (N_MEAN + N_VAR each), the training range widened by _outside's
# margin (2 (N_MEAN + N_VAR)), and each channel's map mean and variance (2 MAX_CHANNELS)
WHITEN_WORK = 2 * NZ + 4 * (N_MEAN + N_VAR) + 2 * MAX_CHANNELS


@njit(cache=True, nogil=True)
def normalise_whiten(innov, svar, cols, mean, std, zs, u_open, P, F, stroke, mask, active, beta, gamma, ar, sd, lo,
                     hi, hist, counts):
    """Diagnoser.normalise, features, count_outside and whiten in one pass, without the (n, 33)
    feature arrays: x (n, m) of the raw innovations' used columns ``cols``, normalised by the
    calibration's mean and std, and for the ``active`` channels (those with a map) whitened.
    counts (2,): judged and outside samples, added to. The same arithmetic as the separate steps."""
    x = np.empty((innov.shape[0], cols.shape[0]))
    normalise_whiten_into(innov, svar, cols, mean, std, zs, u_open, P, F, stroke, mask, active, beta, gamma, ar, sd,
                          lo, hi, hist, counts, x, np.empty(WHITEN_WORK))
    return x


@njit(cache=True, nogil=True)
def normalise_whiten_into(innov, svar, cols, mean, std, zs, u_open, P, F, stroke, mask, active, beta, gamma, ar, sd,
                          lo, hi, hist, counts, x, work):
    """`normalise_whiten` into x (n, m), with work (WHITEN_WORK,) as its scratch: allocates
    nothing (engine.fastpath's one-sample push)."""
    n = innov.shape[0]
    m = cols.shape[0]
    nf = N_MEAN + N_VAR
    f5, z = work[:NZ], work[NZ:2 * NZ]
    o = 2 * NZ
    mf, vf = work[o:o + N_MEAN], work[o + N_MEAN:o + nf]
    o += nf
    mc, vc = work[o:o + N_MEAN], work[o + N_MEAN:o + nf]
    o += nf
    lo_m, hi_m = work[o:o + nf], work[o + nf:o + 2 * nf]
    o += 2 * nf
    mu, var = work[o:o + MAX_CHANNELS], work[o + MAX_CHANNELS:o + 2 * MAX_CHANNELS]
    for i in range(nf):  # _outside's bounds, once per call: the same values, so the same verdicts
        margin = 0.05 * max(hi[i] - lo[i], 1e-9)
        lo_m[i], hi_m[i] = lo[i] - margin, hi[i] + margin
    for k in range(n):
        for j in range(m):
            c = cols[j]
            x[k, j] = (innov[k, c] / math.sqrt(svar[k, c]) - mean[j]) / std[j]
        for i in range(NZ):
            z[i] = zs[k, i]
        _feature_row(z, u_open[k], P, F, stroke, f5, mf, vf)
        if not mask[k]:
            counts[0] += 1
            if _outside_bounds(mf, vf, lo_m, hi_m):
                counts[1] += 1
        _clip_row(mf, vf, lo, hi, mc, vc)
        _map_rows(m, mc, vc, beta, gamma, mu, var)
        for j in range(m):
            if active[j]:
                x[k, j] = _whiten_mapped(j, x[k, j], mask[k], mu[j], var[j], ar, sd, hist)


@njit(cache=True, inline="always")
def _outside_bounds(Mf, Vf, lo_m, hi_m):
    """`_outside` with the margins already applied to the bounds (lo - margin, hi + margin)."""
    nm = Mf.shape[0]
    for i in range(nm + Vf.shape[0]):
        f = Mf[i] if i < nm else Vf[i - nm]
        if f < lo_m[i] or f > hi_m[i]:
            return True
    return False


@njit(cache=True, inline="always")
def _dots4(m, W, c, out):
    """out[j] = W[j] . c for the m (<= MAX_CHANNELS) rows of W, each sum in index order (as
    _whiten_sample's), the rows' sums interleaved: four independent chains of additions instead of
    one after the other, which were latency-bound."""
    s0, s1, s2, s3 = 0.0, 0.0, 0.0, 0.0
    for i in range(c.shape[0]):
        a = c[i]
        if m > 0:
            s0 += W[0, i] * a
        if m > 1:
            s1 += W[1, i] * a
        if m > 2:
            s2 += W[2, i] * a
        if m > 3:
            s3 += W[3, i] * a
    out[0], out[1], out[2], out[3] = s0, s1, s2, s3


@njit(cache=True, inline="always")
def _map_rows(m, mc, vc, beta, gamma, mu, var):
    """mu[j] = beta[j] . mc and var[j] = gamma[j] . vc for the m channels, the same arithmetic as
    _whiten_sample's (the fused pass 550-580 to 415-430 ns a sample with the bounds of
    _outside_bounds)."""
    _dots4(m, beta, mc, mu)
    _dots4(m, gamma, vc, var)


@dataclass
class ErrorMap:
    """One residual channel's learnt systematic part, scale map and whitening filter."""

    beta: np.ndarray  # (N_MEAN,)
    gamma: np.ndarray  # (N_VAR,) >= 0
    ar: np.ndarray  # (p,)
    sd: float
    lo: np.ndarray  # (N_MEAN + N_VAR,) feature range seen in training
    hi: np.ndarray
    explained: float = 0.0  # share of the residual's variance the mean map explains on healthy data

    def to_dict(self) -> dict:
        return {"beta": [float(v) for v in self.beta], "gamma": [float(v) for v in self.gamma],
                "ar": [float(v) for v in self.ar], "sd": float(self.sd), "lo": [float(v) for v in self.lo],
                "hi": [float(v) for v in self.hi], "explained": float(self.explained)}

    @classmethod
    def from_dict(cls, d: dict) -> "ErrorMap":
        arr = {k: np.asarray(d[k], dtype=float) for k in ("beta", "gamma", "ar", "lo", "hi")}
        if arr["beta"].shape != (N_MEAN,) or arr["gamma"].shape != (N_VAR,) or arr["lo"].shape != (N_MEAN + N_VAR,):
            raise ValueError("model-error map of another layout (refit with this version of pneudiag)")
        return cls(arr["beta"], arr["gamma"], arr["ar"], float(d["sd"]), arr["lo"], arr["hi"], float(d.get("explained", 0.0)))


def fit_error_map(r: list[np.ndarray], Mf: list[np.ndarray], Vf: list[np.ndarray], ok: list[np.ndarray],
                  order: int = DEFAULT_ORDER) -> ErrorMap | None:
    """Learn one channel's map from healthy chunks (r (n,), features, ok: samples to learn from)."""
    R = np.concatenate([a[o] for a, o in zip(r, ok)])
    if len(R) < 50 * (N_MEAN + N_VAR + order):
        return None  # too little healthy data to learn a map from
    MM = np.concatenate([a[o] for a, o in zip(Mf, ok)])
    VV = np.concatenate([a[o] for a, o in zip(Vf, ok)])
    feats = np.hstack([MM, VV])
    lo, hi = feats.min(axis=0), feats.max(axis=0)
    # mean map: ridge least squares (the penalty relative to each feature's energy)
    G = MM.T @ MM
    G[np.diag_indices_from(G)] += RIDGE * np.maximum(np.diag(G), 1e-12)
    beta = np.linalg.solve(G, MM.T @ R)
    e = R - MM @ beta
    explained = float(1.0 - e.var() / R.var()) if R.var() > 0 else 0.0
    # variance map: non-negative least squares of e^2 on V (rows scaled by a robust weight,
    # so that a few wild samples of a transient do not set the whole map)
    e2 = e * e
    wgt = 1.0 / np.sqrt(1.0 + e2 / (9.0 * max(float(np.median(e2)), 1e-12)))
    from scipy.optimize import nnls  # lazily: only the calibration fits the map

    gamma, _ = nnls(VV * wgt[:, None], e2 * wgt, maxiter=50 * N_VAR)
    if not np.any(gamma > 0):
        gamma[0] = max(float(np.mean(e2)), VAR_FLOOR)
    # whitening: AR(order) on the scaled deviations, each chunk's history restarted at a masked sample
    beta2, gamma2 = beta[None, :], gamma[None, :]
    x_chunks = []
    for a, m_, v_, o in zip(r, Mf, Vf, ok):
        x = whiten(a[:, None].astype(float), m_, v_, ~o, beta2, gamma2, np.zeros((1, 0)), np.ones(1), lo, hi,
                   np.zeros((1, 0)))[:, 0]
        x_chunks.append(x)
    ar = np.zeros(order)
    if order:
        X, Y = [], []
        for x in x_chunks:
            lag = np.column_stack([x[order - i - 1: len(x) - i - 1] for i in range(order)])
            y = x[order:]
            good = np.isfinite(y) & np.isfinite(lag).all(axis=1)
            X.append(lag[good])
            Y.append(y[good])
        X, Y = np.concatenate(X), np.concatenate(Y)
        if len(Y) > 10 * order:
            ar = np.linalg.lstsq(X, Y, rcond=None)[0]
    # the whitened residual's scale, measured the way it will be computed
    w = np.concatenate([whiten(a[:, None].astype(float), m_, v_, ~o, beta2, gamma2, ar[None, :], np.ones(1), lo, hi,
                               np.zeros((1, order)))[:, 0] for a, m_, v_, o in zip(r, Mf, Vf, ok)])
    sd = float(np.nanstd(w)) or 1.0
    return ErrorMap(beta, gamma, ar, sd, lo, hi, explained)


class Whitener:
    """Every residual channel of one filter through its map, continued across chunks."""

    def __init__(self, model, maps: list[ErrorMap | None], fault_vector: np.ndarray):
        self.model, self.F = model, fault_vector
        self.active = [mp is not None for mp in maps]
        m = len(maps)
        p = max([len(mp.ar) for mp in maps if mp is not None], default=0)
        self.beta = np.zeros((m, N_MEAN))
        self.gamma = np.zeros((m, N_VAR))
        self.gamma[:, 0] = 1.0
        self.ar = np.zeros((m, p))
        self.sd = np.ones(m)
        self.lo = np.full(N_MEAN + N_VAR, -np.inf)
        self.hi = np.full(N_MEAN + N_VAR, np.inf)
        los, his = [], []
        for j, mp in enumerate(maps):
            if mp is None:
                continue
            self.beta[j], self.gamma[j], self.sd[j] = mp.beta, mp.gamma, mp.sd
            self.ar[j, : len(mp.ar)] = mp.ar
            los.append(mp.lo)
            his.append(mp.hi)
        if los:  # one filter, one operating point: the channels share the training range
            self.lo, self.hi = np.min(los, axis=0), np.max(his, axis=0)
        self.hist = np.zeros((m, p))
        # unmasked samples seen, and how many lay outside the training range: an array that the
        # compiled passes (normalise_whiten, engine.fastpath) add to in place
        self.counts = np.zeros(2, dtype=np.int64)

    @property
    def n_judged(self) -> int:
        return int(self.counts[0])

    @property
    def n_outside(self) -> int:
        return int(self.counts[1])

    @property
    def any(self) -> bool:
        return any(self.active)

    def reset(self) -> None:
        self.hist[:] = 0.0

    def features(self, zs: np.ndarray, u_open: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        n = zs.shape[0]
        Mf, Vf = np.empty((n, N_MEAN)), np.empty((n, N_VAR))
        features(np.ascontiguousarray(zs[:, :NZ]), np.ascontiguousarray(u_open, dtype=float), self.model.params, self.F,
                 self.model.stroke, Mf, Vf)
        return Mf, Vf

    def push(self, r: np.ndarray, zs: np.ndarray, u_open: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """Whitened residuals for the channels with a map; the others are returned as given."""
        Mf, Vf = self.features(zs, u_open)
        self._count_outside(Mf, Vf, mask)
        w = whiten(np.ascontiguousarray(r, dtype=float), Mf, Vf, np.ascontiguousarray(mask), self.beta, self.gamma,
                   self.ar, self.sd, self.lo, self.hi, self.hist)
        out = r.copy()
        for j, a in enumerate(self.active):
            if a:
                out[:, j] = w[:, j]
        return out

    def push_raw(self, innov: np.ndarray, svar: np.ndarray, used: np.ndarray, mean: np.ndarray, std: np.ndarray,
                 zs: np.ndarray, u_open: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """``push`` of the normalised innovations of the ``used`` channels (calibration mean and
        std), computed from the raw innovations and their variances in the same compiled pass."""
        x = normalise_whiten(innov, svar, np.flatnonzero(used), np.ascontiguousarray(mean, dtype=float),
                             np.ascontiguousarray(std, dtype=float), zs, np.ascontiguousarray(u_open, dtype=float),
                             self.model.params, self.F, self.model.stroke, np.ascontiguousarray(mask),
                             np.array(self.active, dtype=np.bool_), self.beta, self.gamma, self.ar, self.sd, self.lo,
                             self.hi, self.hist, self.counts)
        return x

    def _count_outside(self, Mf: np.ndarray, Vf: np.ndarray, mask: np.ndarray) -> None:
        judged, outside = count_outside(Mf, Vf, np.ascontiguousarray(mask), self.lo, self.hi)
        self.counts[0] += judged
        self.counts[1] += outside

    @property
    def outside_fraction(self) -> float:
        """Share of the unmasked samples so far whose operating point lay outside the training range."""
        return self.n_outside / self.n_judged if self.n_judged else 0.0
