"""Orifice mass flow, eq. (1)-(5), and the metering edges of a 5/3 proportional valve.

Eq. (1):  m_dot = A_c * P_u / sqrt(R T) * f(P_r),   P_r = P_d / P_u
Eq. (2), written out correctly (the paper's text garbles it; DESIGN.md):
    f = lambda1 * sqrt(P_r^(2/g) - P_r^((g+1)/g))    P_r >  P_crit   (subsonic)
    f = lambda2                                       P_r <= P_crit   (choked)
Eq. (3)-(5): P_crit = (2/(g+1))^(g/(g-1)) = 0.528, lambda1 = 2.645, lambda2 = 0.684.

Two additions, both standard:
- Near P_r = 1 the subsonic branch has an infinite slope (sqrt of 1 - P_r), which makes
  the ODE needlessly stiff and the linearisation singular at zero pressure drop. Above
  ``PR_LAMINAR`` the flow is taken as linear in the drop (laminar), continuous in value.
- A critical ratio other than eq. (3)'s (a measured valve, ISO 6358 ``b``) switches the
  subsonic branch to ISO 6358's ellipse, lambda2 * sqrt(1 - ((P_r - b)/(1 - b))^2),
  which also meets the choked branch at ``b``.

The scalar kernels are compiled with numba: the simulator and the observers call them
per sample, where numpy's per-call overhead on four-element arrays would dominate. Eq. (2)'s
two powers share one exp(log): P_r^(2/g) = P_r^2 / w^2 and P_r^((g+1)/g) = P_r^2 / w with
w = P_r^((g-1)/g).
The array functions below wrap them for analysis code and tests.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .params import GAMMA_AIR, R_AIR_J_PER_KG_K

G = GAMMA_AIR
P_CRIT = (2.0 / (G + 1.0)) ** (G / (G - 1.0))  # eq. (3): 0.5283
LAMBDA1 = math.sqrt(2.0 * G / (G - 1.0))  # eq. (4): 2.6458
LAMBDA2 = math.sqrt(G * (2.0 / (G + 1.0)) ** ((G + 1.0) / (G - 1.0)))  # eq. (5): 0.6847
PR_LAMINAR = 0.995
R_AIR = R_AIR_J_PER_KG_K


# Exponents of eq. (2): P_r^(2/g) = P_r^2 / w^2 and P_r^((g+1)/g) = P_r^2 / w with
# w = P_r^((g-1)/g), so one exp(log) gives both powers and their derivatives.
_A1 = 2.0 / G
_A2 = (G + 1.0) / G
_AW = (G - 1.0) / G


@njit(cache=True)
def _subsonic(pr, b):
    """The subsonic branch f and d f / d P_r, for b < P_r < 1."""
    if abs(b - P_CRIT) < 1e-4:
        # Eq. (2), isentropic nozzle.
        w = math.exp(_AW * math.log(pr))
        iw = 1.0 / w
        pw = pr * iw  # P_r^(a2 - 1)
        pw2 = pw * iw  # P_r^(a1 - 1)
        inner = max(pr * pw2 - pr * pw, 1e-300)
        root = math.sqrt(inner)
        return LAMBDA1 * root, LAMBDA1 * (_A1 * pw2 - _A2 * pw) / (2.0 * root)
    # ISO 6358 with critical ratio b.
    z = (pr - b) / (1.0 - b)
    root = math.sqrt(max(1.0 - z * z, 1e-300))
    return LAMBDA2 * root, -LAMBDA2 * z / ((1.0 - b) * root)


def _laminar_slope_isentropic() -> float:
    """f(PR_LAMINAR) / (1 - PR_LAMINAR) for eq. (2), as _subsonic computes it (a constant)."""
    w = math.exp(_AW * math.log(PR_LAMINAR))
    iw = 1.0 / w
    pw = PR_LAMINAR * iw
    pw2 = pw * iw
    return LAMBDA1 * math.sqrt(max(PR_LAMINAR * pw2 - PR_LAMINAR * pw, 1e-300)) / (1.0 - PR_LAMINAR)


_K_LAM_ISENTROPIC = _laminar_slope_isentropic()


@njit(cache=True)
def flow_fn(pr, b):
    """f(P_r) of eq. (2) with its laminar end, and d f / d P_r. ``pr`` in [0, 1]."""
    if pr <= b:
        return LAMBDA2, 0.0
    if pr < PR_LAMINAR:
        return _subsonic(pr, b)
    if abs(b - P_CRIT) < 1e-4:
        k_lam = _K_LAM_ISENTROPIC
    else:
        f_lam, _ = _subsonic(PR_LAMINAR, b)
        k_lam = f_lam / (1.0 - PR_LAMINAR)  # continuous in value at PR_LAMINAR
    return k_lam * (1.0 - pr), -k_lam


@njit(cache=True, inline="always")
def _orifice_c(c, p_from, p_to, b):
    """`orifice` for an open orifice, given c = area / sqrt(R T) (the caller hoists the sqrt).

    Inlined (numba IR) where it is called: model.linear.jacobian calls it for every flow path."""
    if p_from >= p_to:
        pu = max(p_from, 1e-9)
        pr = min(max(p_to / pu, 0.0), 1.0)
        f, df = flow_fn(pr, b)
        return c * pu * f, c * (f - pr * df), c * df
    pu = max(p_to, 1e-9)
    pr = min(max(p_from / pu, 0.0), 1.0)
    f, df = flow_fn(pr, b)
    return -c * pu * f, -c * df, -c * (f - pr * df)


@njit(cache=True)
def orifice(area, p_from, p_to, temperature, b):
    """Eq. (1): mass flow (kg/s) from ``p_from`` to ``p_to``, negative when reversed,
    and its partial derivatives with respect to ``p_from`` and ``p_to``."""
    if area == 0.0:
        return 0.0, 0.0, 0.0
    return _orifice_c(area / math.sqrt(R_AIR * temperature), p_from, p_to, b)


@njit(cache=True)
def _flow_arrays(pr, b):
    f = np.empty(pr.size)
    df = np.empty(pr.size)
    flat = pr.ravel()
    for i in range(flat.size):
        f[i], df[i] = flow_fn(flat[i], b)
    return f, df


@njit(cache=True)
def _orifice_arrays(area, p1, p2, temperature, b):
    m = np.empty(p1.size)
    d1 = np.empty(p1.size)
    d2 = np.empty(p1.size)
    for i in range(p1.size):
        m[i], d1[i], d2[i] = orifice(area[i], p1[i], p2[i], temperature, b)
    return m, d1, d2


def flow_function_and_slope(pr, b: float = P_CRIT):
    """f(P_r) and d f / d P_r, vectorised over ``pr`` in [0, 1]."""
    pr = np.asarray(pr, dtype=float)
    f, df = _flow_arrays(np.ascontiguousarray(pr).reshape(-1), float(b))
    return f.reshape(pr.shape), df.reshape(pr.shape)


def flow_function(pr, b: float = P_CRIT):
    return flow_function_and_slope(pr, b)[0]


def orifice_flow_partials(area_m2, p_from_pa, p_to_pa, temperature_k, b: float = P_CRIT):
    """Eq. (1) and its partials, vectorised: (m_dot, d m_dot / d p_from, d m_dot / d p_to)."""
    a, p1, p2 = np.broadcast_arrays(*(np.asarray(v, dtype=float) for v in (area_m2, p_from_pa, p_to_pa)))
    shape = a.shape
    out = _orifice_arrays(*(np.ascontiguousarray(v).reshape(-1) for v in (a, p1, p2)), float(temperature_k), float(b))
    return tuple(o.reshape(shape) for o in out)


def orifice_flow(area_m2, p_from_pa, p_to_pa, temperature_k, b: float = P_CRIT):
    return orifice_flow_partials(area_m2, p_from_pa, p_to_pa, temperature_k, b)[0]


@njit(cache=True, inline="always")
def edge_opening(s_dir, lap, exponent):
    """e^k of one metering edge and d(e^k)/d s_dir, e = max((s_dir - lap) / (1 - lap), 0).

    ``s_dir`` is the spool opening in the edge's own direction (+s or -s). The lap (a fraction
    of the half-stroke) moves where the edge starts to open: lap > 0 an overlap (a dead band
    around the null), lap < 0 an underlap (the edge already open at the null); dividing by
    1 - lap keeps e = 1 at full opening, so A_max stays the fully open area. The exponent
    k >= 1 is the non-linear rise of a real spool's flow near the null (round ports, a
    flow-shaping notch): with k = 1.5 the flow at a quarter opening is half of the linear law's.
    At e = 0 exactly the slope is the mean of the one-sided slopes (0 and k e^(k-1) / (1 - lap)),
    which for k = 1 is half the open slope and for k > 1 is 0.
    """
    w = 1.0 / (1.0 - lap)
    e = (s_dir - lap) * w
    if e < 0.0:
        return 0.0, 0.0
    if e == 0.0:
        return 0.0, (0.5 * w if exponent == 1.0 else 0.0)
    if exponent == 1.0:
        return e, w
    ek = math.exp(exponent * math.log(e))  # e^k
    return ek, exponent * ek / e * w  # d(e^k)/ds = k e^(k-1) / (1 - lap)


@njit(cache=True)
def _edge_opening_arrays(s_dir, lap, exponent):
    out = np.empty(s_dir.size)
    for i in range(s_dir.size):
        out[i] = edge_opening(s_dir[i], lap, exponent)[0]
    return out


def edge_opening_array(s_dir, lap: float = 0.0, exponent: float = 1.0) -> np.ndarray:
    """e(s_dir)^k of edge_opening, vectorised (the fit's chamber mass balances)."""
    s_dir = np.asarray(s_dir, dtype=float)
    if lap == 0.0 and exponent == 1.0:
        return np.maximum(s_dir, 0.0)
    return _edge_opening_arrays(np.ascontiguousarray(s_dir).reshape(-1), float(lap), float(exponent)).reshape(s_dir.shape)


@njit(cache=True)
def edge_areas(s, max_area, leak_area, lap=0.0, exponent=1.0):
    """Effective areas of the four metering edges at spool opening ``s`` in [-1, 1].

    Returns (supply->p, p->exhaust, supply->n, n->exhaust); s > 0 opens supply->p and
    n->exhaust (CONTRACT.md §1). Each edge also leaks through the spool's radial clearance,
    which holds the chambers at mid pressure when the valve is centred:
        A_edge = A_max e(+-s)^k + A_leak,   e(s) = max((s - lap) / (1 - lap), 0)   (edge_opening)
    With lap = 0 and k = 1 (the defaults) this is A_max max(+-s, 0) + A_leak, computed the
    same way to the bit (the fast path the per-sample filters take).
    """
    if lap == 0.0 and exponent == 1.0:
        pos = max_area * max(s, 0.0) + leak_area
        neg = max_area * max(-s, 0.0) + leak_area
        return pos, neg, neg, pos
    pos = max_area * edge_opening(s, lap, exponent)[0] + leak_area
    neg = max_area * edge_opening(-s, lap, exponent)[0] + leak_area
    return pos, neg, neg, pos


@njit(cache=True)
def edge_area_slopes(s, max_area, lap=0.0, exponent=1.0):
    """d(edge area)/ds for the four edges; where an edge just opens (for lap = 0: exactly
    s = 0) the one-sided slopes are averaged (edge_opening)."""
    if lap == 0.0 and exponent == 1.0:
        up = max_area if s > 0.0 else (0.0 if s < 0.0 else 0.5 * max_area)
        down = -max_area if s < 0.0 else (0.0 if s > 0.0 else -0.5 * max_area)
        return up, down, down, up
    up = max_area * edge_opening(s, lap, exponent)[1]
    down = -max_area * edge_opening(-s, lap, exponent)[1]  # d/ds of e(-s)^k
    return up, down, down, up


@njit(cache=True)
def edges_and_slopes(s, max_area, leak_area, lap, exponent):
    """edge_areas and edge_area_slopes in one pass (one exp(log) per edge direction)."""
    if lap == 0.0 and exponent == 1.0:
        a = edge_areas(s, max_area, leak_area)
        d = edge_area_slopes(s, max_area)
        return a[0], a[1], a[2], a[3], d[0], d[1], d[2], d[3]
    ep, dp = edge_opening(s, lap, exponent)
    en, dn = edge_opening(-s, lap, exponent)
    pos, neg = max_area * ep + leak_area, max_area * en + leak_area
    up, down = max_area * dp, -max_area * dn
    return pos, neg, neg, pos, up, down, down, up
