"""The observers' model: the linearised actuator re-linearised at every operating point.

State z = [P_p, P_n, x, x_dot, s] (s: spool opening; the paper's four states plus the
spool lag, which the valve command reaches through). Continuous time, at the current
estimate z_op:  dz/dt ~= f(z_op, u) + A5 (z - z_op),  with A5 from model.linear.jacobian and
    ds/dt = (s_cmd(u) - s) / tau.
Discretised by zero-order hold over one sample (exponential integrator):
    z[k+1|k] = z_op + Phi1 f(z_op, u) dt,   Ad = exp(A5 dt),   Phi1 = sum (A5 dt)^j / (j+1)!
computed by scaling and squaring a Taylor series in scaled units (bar, cm, dm/s), which
keeps |A5 dt| near 1 so that a few squarings suffice: order 8 on M / 2^s with the smallest s
giving |M / 2^s|_inf <= 0.5 (`expm_phi`, the reference form). The filters evaluate the same
polynomials with fewer products and without allocating (`expm_phi_apply`; `expm_phi_apply5`
for the five-state model, whose spool row (0, 0, 0, 0, -dt/tau) it skips; and
`expm_phi_apply_aug` for a model augmented with random-walk states, by block algebra).

Compiled with numba: every observer calls it at every sample.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ..model.actuator import (F_FRICTION, P_COUL, P_COUL_P, P_MASS, P_PATM, P_STRIBECK, P_STROKE, P_TAU, P_VEPS,
                              friction_level, raw_acceleration)
from ..model.linear import jacobian

NZ = 5
# Channel order of the measurement vector everywhere in the engine.
SENSORS = ("position", "pressure_p", "pressure_n", "acceleration")
_SCALE = np.array([1e5, 1e5, 1e-2, 1e-1, 1.0])  # bar, bar, cm, dm/s, opening


@njit(cache=True)
def _matmul(a, b, out):
    n, m, p = a.shape[0], a.shape[1], b.shape[1]
    for i in range(n):
        for j in range(p):
            acc = 0.0
            for k in range(m):
                acc += a[i, k] * b[k, j]
            out[i, j] = acc


@njit(cache=True)
def expm_phi(M, E, Phi):
    """E = exp(M), Phi = phi1(M) = sum M^j/(j+1)! by scaling, Taylor (order 8) and squaring.

    The reference form; the filters use `expm_phi_apply`, the same approximation without
    forming Phi (benchmarks/bench_kernel.py checks the two agree)."""
    n = M.shape[0]
    norm = 0.0
    for i in range(n):
        row = 0.0
        for j in range(n):
            row += abs(M[i, j])
        norm = max(norm, row)
    s = 0
    while norm > 0.5:
        norm *= 0.5
        s += 1
    scale = 0.5**s
    Ms = M * scale
    term = np.eye(n)
    E[:, :] = np.eye(n)
    Phi[:, :] = np.eye(n)
    tmp = np.empty((n, n))
    fact = 1.0
    for j in range(1, 9):
        _matmul(term, Ms, tmp)
        term[:, :] = tmp
        fact *= j
        E += term / fact
        Phi += term / (fact * (j + 1))
    # phi1 is for the scaled step h = dt/2^s; phi1(2M) = phi1(M) (exp(M) + I) / 2.
    for _ in range(s):
        for i in range(n):
            E[i, i] += 1.0
        _matmul(Phi, E, tmp)
        for i in range(n):
            E[i, i] -= 1.0
        Phi[:, :] = tmp * 0.5
        _matmul(E, E, tmp)
        E[:, :] = tmp


# The stop as the readings see it: within this of an end, the contact band (engine.stages.
# END_STOP_MARGIN_M is this one), since a fitted rig's stroke need not match its reading at the stop.
STOP_BAND_M = 1e-3
STOP_AWAY_M_PER_S = 5e-3  # slower than this away from the stop is not leaving it (the update's noise)


@njit(cache=True, inline="always")
def held_at_stop(x, v, a, P):
    """Is the piston held by an end stop: in its contact band, not leaving it, pressed into it by
    the net force (the raw acceleration ``a`` of eq. 12)? Then the stop's reaction cancels that
    force, as model.actuator.derivatives holds a piston in the simulator: x and v do not change,
    the accelerometer reads no acceleration, and the chambers fill and empty at a fixed volume.
    Without it, each prediction moved the piston into the stop (its volume change biasing the
    pressures) and each accelerometer update balanced the forces by moving the pressures: 2 bar
    on the seed rig's own model (BENCHMARKS.md, "rests")."""
    if x > P[P_STROKE] - STOP_BAND_M and v > -STOP_AWAY_M_PER_S and a > 0.0:
        return True
    return x < STOP_BAND_M and v < STOP_AWAY_M_PER_S and a < 0.0


@njit(cache=True, inline="always")
def hold_rows(A4, dfds, f4):
    """The held piston's rows of f and its Jacobian (position, velocity): zero."""
    for r in (2, 3):
        f4[r] = 0.0
        dfds[r] = 0.0
        for j in range(4):
            A4[r, j] = 0.0


@njit(cache=True)
def continuous(z, u_open, P, F, A5, f5, A4, dfds, f4):
    """f(z, u) and its Jacobian A5 at z; u_open is the commanded opening s_cmd(u), NaN if unknown.
    A piston held by a stop (held_at_stop) keeps its position and speed; returns whether it is."""
    jacobian(z[0], z[1], z[2], z[3], z[4], P, F, True, A4, dfds, f4)
    held = held_at_stop(z[2], z[3], f4[3], P)
    if held:
        hold_rows(A4, dfds, f4)
    for i in range(4):
        for j in range(4):
            A5[i, j] = A4[i, j]
        A5[i, 4] = dfds[i]
        A5[4, i] = 0.0
        f5[i] = f4[i]
    if np.isfinite(u_open):
        A5[4, 4] = -1.0 / P[P_TAU]
        f5[4] = (u_open - z[4]) / P[P_TAU]
    else:
        # No command (not logged, or a stuck spool hypothesis): the opening is an unknown,
        # slowly varying input, a random walk the filter estimates from the pressures.
        A5[4, 4] = 0.0
        f5[4] = 0.0
    return held


# Taylor coefficients of exp (1/j!) and phi1 (1/(j+1)!), j = 0..8.
_C = tuple(1.0 / math.factorial(j) for j in range(9))
_D = tuple(1.0 / math.factorial(j + 1) for j in range(9))


@njit(cache=True, inline="always")
def _squarings(M):
    """expm_phi's scaling: the s with |M / 2^s|_inf <= 0.5, and 2^-s (an infinite M, for
    which expm_phi would never stop halving, ends in NaN)."""
    n = M.shape[0]
    norm = 0.0
    for i in range(n):
        row = 0.0
        for j in range(n):
            row += abs(M[i, j])
        norm = max(norm, row)
    s = 0
    while norm > 0.5 and s < 2000:
        norm *= 0.5
        s += 1
    return s, 0.5**s


@njit(cache=True)
def _matvec(a, x, out):
    n, m = a.shape[0], a.shape[1]
    for i in range(n):
        acc = 0.0
        for j in range(m):
            acc += a[i, j] * x[j]
        out[i] = acc


@njit(cache=True, error_model="numpy", fastmath={"contract"})
def expm_phi_apply(M, E, g, X, X2, X3, X4, B, T, gx, g2, g3, g4, b, t):
    """E = exp(M) and g <- phi1(M) g: expm_phi's approximation (Taylor order 8 of M / 2^s,
    then s squarings), without forming phi1 and without allocating.

    The degree-8 polynomials are evaluated by Paterson-Stockmeyer, p(X) = (c0 + c1 X + c2 X^2
    + c3 X^3) + X^4 (c4 + ... + c8 X^4): four matrix products instead of eight, and a short
    dependency chain. phi1 is only needed applied to g: phi1(M) = phi1(X) prod_k (E_k + I)/2
    with E_k = exp(2^k X), all polynomials in X, which commute; so g <- phi1(X) g (products
    with vectors), then g <- (E_k + I) g / 2 at each squaring. The same polynomials as
    expm_phi: the same result up to rounding. X .. T (n x n) and gx .. t (n) are scratch.
    Pure arithmetic (a NaN only propagates): FMA contraction is allowed.
    """
    n = M.shape[0]
    s, scale = _squarings(M)
    for i in range(n):
        for j in range(n):
            X[i, j] = M[i, j] * scale
    _matmul(X, X, X2)
    _matmul(X2, X, X3)
    _matmul(X2, X2, X4)
    # phi1(X) g
    _matvec(X, g, gx)
    _matvec(X2, g, g2)
    _matvec(X3, g, g3)
    _matvec(X4, g, g4)
    for i in range(n):
        b[i] = _D[4] * g[i] + _D[5] * gx[i] + _D[6] * g2[i] + _D[7] * g3[i] + _D[8] * g4[i]
    _matvec(X4, b, t)
    for i in range(n):
        g[i] = t[i] + (_D[0] * g[i] + _D[1] * gx[i] + _D[2] * g2[i] + _D[3] * g3[i])
    # exp(X)
    for i in range(n):
        for j in range(n):
            B[i, j] = _C[5] * X[i, j] + _C[6] * X2[i, j] + _C[7] * X3[i, j] + _C[8] * X4[i, j]
        B[i, i] += _C[4]
    _matmul(X4, B, E)
    for i in range(n):
        for j in range(n):
            E[i, j] += _C[1] * X[i, j] + _C[2] * X2[i, j] + _C[3] * X3[i, j]
        E[i, i] += _C[0]
    for _ in range(s):
        _matvec(E, g, t)
        for i in range(n):
            g[i] = 0.5 * (t[i] + g[i])
        _matmul(E, E, T)
        for i in range(n):
            for j in range(n):
                E[i, j] = T[i, j]


@njit(cache=True, inline="always")
def _bt_mul(a, b, out):
    """out = a b for 5 x 5 matrices whose last row is (0, 0, 0, 0, x): the spool's row.

    b is read into locals first and each row of a before its row of out is written, so out
    may be a or b, and the compiler need not reload b after every store."""
    b00, b01, b02, b03, b04 = b[0, 0], b[0, 1], b[0, 2], b[0, 3], b[0, 4]
    b10, b11, b12, b13, b14 = b[1, 0], b[1, 1], b[1, 2], b[1, 3], b[1, 4]
    b20, b21, b22, b23, b24 = b[2, 0], b[2, 1], b[2, 2], b[2, 3], b[2, 4]
    b30, b31, b32, b33, b34 = b[3, 0], b[3, 1], b[3, 2], b[3, 3], b[3, 4]
    b44 = b[4, 4]
    a44 = a[4, 4]
    for i in range(4):
        a0, a1, a2, a3, a4 = a[i, 0], a[i, 1], a[i, 2], a[i, 3], a[i, 4]
        out[i, 0] = a0 * b00 + a1 * b10 + a2 * b20 + a3 * b30
        out[i, 1] = a0 * b01 + a1 * b11 + a2 * b21 + a3 * b31
        out[i, 2] = a0 * b02 + a1 * b12 + a2 * b22 + a3 * b32
        out[i, 3] = a0 * b03 + a1 * b13 + a2 * b23 + a3 * b33
        out[i, 4] = a0 * b04 + a1 * b14 + a2 * b24 + a3 * b34 + a4 * b44
    for j in range(4):
        out[4, j] = 0.0
    out[4, 4] = a44 * b44


@njit(cache=True, inline="always")
def _bt_matvec(a, x, out):
    """out = a x for a 5 x 5 matrix with the spool's last row; out may be x."""
    x0, x1, x2, x3, x4 = x[0], x[1], x[2], x[3], x[4]
    for i in range(4):
        out[i] = a[i, 0] * x0 + a[i, 1] * x1 + a[i, 2] * x2 + a[i, 3] * x3 + a[i, 4] * x4
    out[4] = a[4, 4] * x4


@njit(cache=True, error_model="numpy", fastmath={"contract"})
def expm_phi_apply5(M, E, g, X, X2, X3, X4, B, gx, g2, g3, g4, b):
    """`expm_phi_apply` for the five-state model (M 5 x 5 with its spool row (0, 0, 0, 0, m44)):
    the same steps with fixed sizes, and products that skip the spool row's zeros. X .. B
    (5 x 5) and gx .. b (5) are scratch. Pure arithmetic (a NaN only propagates): FMA
    contraction is allowed."""
    s, scale = _squarings(M)
    for i in range(5):
        for j in range(5):
            X[i, j] = M[i, j] * scale
    _bt_mul(X, X, X2)
    _bt_mul(X2, X, X3)
    _bt_mul(X2, X2, X4)
    _bt_matvec(X, g, gx)
    _bt_matvec(X2, g, g2)
    _bt_matvec(X3, g, g3)
    _bt_matvec(X4, g, g4)
    for i in range(5):
        b[i] = _D[4] * g[i] + _D[5] * gx[i] + _D[6] * g2[i] + _D[7] * g3[i] + _D[8] * g4[i]
    _bt_matvec(X4, b, b)
    for i in range(5):
        g[i] = b[i] + (_D[0] * g[i] + _D[1] * gx[i] + _D[2] * g2[i] + _D[3] * g3[i])
    for i in range(5):
        for j in range(5):
            B[i, j] = _C[5] * X[i, j] + _C[6] * X2[i, j] + _C[7] * X3[i, j] + _C[8] * X4[i, j]
        B[i, i] += _C[4]
    _bt_mul(X4, B, E)
    for i in range(5):
        for j in range(5):
            E[i, j] += _C[1] * X[i, j] + _C[2] * X2[i, j] + _C[3] * X3[i, j]
        E[i, i] += _C[0]
    for _ in range(s):
        _bt_matvec(E, g, b)
        for i in range(5):
            g[i] = 0.5 * (b[i] + g[i])
        _bt_mul(E, E, E)


@njit(cache=True, error_model="numpy", fastmath={"contract"})
def expm_phi_apply_aug(M, E, g, X, X2, X3, X4, B, u1, u2, u3, u4, b, y, t):
    """`expm_phi_apply` for an augmented M = [[N, G], [0, 0]]: N (5 x 5) the model with its
    spool row, G (5 x m) the hypothesis states' columns, whose own rows are zero (a random walk).

    The same polynomials by block algebra: X^j = [[N^j, N^(j-1) G], [0, 0]], so exp's top right
    is sum_{j>=1} N^(j-1) G / j! (phi1's series to order 7, applied to G), a squaring maps it to
    (E + I) Gamma, and phi1(X) g needs only N and G g_theta: 5 x 5 products and products with
    vectors instead of n x n products. X .. B (n x n, top left used), u1 .. t (n) are scratch."""
    n = M.shape[0]
    s, scale = _squarings(M)
    for i in range(5):
        for j in range(5):
            X[i, j] = M[i, j] * scale
    _bt_mul(X, X, X2)
    _bt_mul(X2, X, X3)
    _bt_mul(X2, X2, X4)
    # phi1(X) g. y = G g_theta; X g = N g + y; X^(j+1) g = N^j X g; (X^j g)_theta = 0 for j >= 1.
    for i in range(5):
        acc = 0.0
        for j in range(5, n):
            acc += M[i, j] * scale * g[j]
        y[i] = acc
    _bt_matvec(X, g, u1)
    for i in range(5):
        u1[i] += y[i]
    _bt_matvec(X, u1, u2)
    _bt_matvec(X2, u1, u3)
    _bt_matvec(X3, u1, u4)
    for i in range(5):
        b[i] = _D[4] * g[i] + _D[5] * u1[i] + _D[6] * u2[i] + _D[7] * u3[i] + _D[8] * u4[i]
        t[i] = _D[4] * y[i]  # X^4 b = N^4 b + N^3 G b_theta, b_theta = D4 g_theta
    _bt_matvec(X3, t, t)
    _bt_matvec(X4, b, b)
    for i in range(5):
        g[i] = b[i] + t[i] + (_D[0] * g[i] + _D[1] * u1[i] + _D[2] * u2[i] + _D[3] * u3[i])
    # (g_theta stays: phi1's constant term is 1 and the rest of its rows is zero.)
    # exp(X): top left as expm_phi_apply5, top right Gamma, then [0, I].
    for i in range(5):
        for j in range(5):
            B[i, j] = _C[5] * X[i, j] + _C[6] * X2[i, j] + _C[7] * X3[i, j] + _C[8] * X4[i, j]
        B[i, i] += _C[4]
    _bt_mul(X4, B, E)
    for i in range(5):
        for j in range(5):
            E[i, j] += _C[1] * X[i, j] + _C[2] * X2[i, j] + _C[3] * X3[i, j]
        E[i, i] += _C[0]
    for c in range(5, n):
        for i in range(5):
            y[i] = M[i, c] * scale
        _bt_matvec(X, y, u1)
        _bt_matvec(X2, y, u2)
        _bt_matvec(X3, y, u3)
        for i in range(5):
            b[i] = _D[4] * y[i] + _D[5] * u1[i] + _D[6] * u2[i] + _D[7] * u3[i]
        _bt_matvec(X4, b, b)
        for i in range(5):
            E[i, c] = b[i] + (_D[0] * y[i] + _D[1] * u1[i] + _D[2] * u2[i] + _D[3] * u3[i])
    for i in range(5, n):
        for j in range(n):
            E[i, j] = 1.0 if i == j else 0.0
    for _ in range(s):
        # g <- (E + I) g / 2 and Gamma <- (E + I) Gamma, with E before its squaring
        _bt_matvec(E, g, b)
        for i in range(5):
            acc = b[i]
            for c in range(5, n):
                acc += E[i, c] * g[c]
            g[i] = 0.5 * (acc + g[i])
        for c in range(5, n):
            for i in range(5):
                y[i] = E[i, c]
            _bt_matvec(E, y, u1)
            for i in range(5):
                E[i, c] = u1[i] + y[i]
        _bt_mul(E, E, E)


@njit(cache=True)
def discretise_ws(A5, f5, dt, scale, Ad, step, M, E, X, X2, X3, X4, B, T, g, gx, g2, g3, g4, b, t):
    """`discretise` on caller-provided scratch: M .. T (n x n), g .. t (n)."""
    n = A5.shape[0]
    for i in range(n):
        for j in range(n):
            M[i, j] = A5[i, j] * scale[j] / scale[i] * dt
        g[i] = f5[i] / scale[i]
    # The model's structure where it holds: the spool row (0, 0, 0, 0, a44), and hypothesis
    # states (if any) that are random walks, rows of zeros. Else the dense form.
    structured = n >= 5
    if structured:
        for j in range(4):
            structured = structured and A5[4, j] == 0.0
        for i in range(5, n):
            for j in range(n):
                structured = structured and A5[i, j] == 0.0
    if structured and n == 5:
        expm_phi_apply5(M, E, g, X, X2, X3, X4, B, gx, g2, g3, g4, b)
    elif structured:
        expm_phi_apply_aug(M, E, g, X, X2, X3, X4, B, gx, g2, g3, g4, b, t, T[0])  # T[0]: one more vector
    else:
        expm_phi_apply(M, E, g, X, X2, X3, X4, B, T, gx, g2, g3, g4, b, t)
    for i in range(n):
        for j in range(n):
            Ad[i, j] = E[i, j] * scale[i] / scale[j]
        step[i] = g[i] * scale[i] * dt


@njit(cache=True)
def discretise(A5, f5, dt, scale, Ad, step):
    """Ad = exp(A dt) and the mean step Phi1 f dt, in SI, computed in scaled units (any size n)."""
    n = A5.shape[0]
    discretise_ws(A5, f5, dt, scale, Ad, step, np.empty((n, n)), np.empty((n, n)), np.empty((n, n)),
                  np.empty((n, n)), np.empty((n, n)), np.empty((n, n)), np.empty((n, n)), np.empty((n, n)),
                  np.empty(n), np.empty(n), np.empty(n), np.empty(n), np.empty(n), np.empty(n), np.empty(n))


@njit(cache=True)
def measure(z, A5, P, F, channel):
    """Predicted measurement of ``channel`` (index into SENSORS) and its row of H (length of z)."""
    h = np.zeros(z.shape[0])
    if channel == 0:
        h[2] = 1.0
        return z[2], h
    if channel == 1:
        h[0] = 1.0
        return z[0], h
    if channel == 2:
        h[1] = 1.0
        return z[1], h
    # Acceleration: the force balance, eq. (12); its row of H is the fourth row of A (eq. 19).
    # Held by a stop, none (the row of A is zero then too: continuous).
    for j in range(A5.shape[1]):
        h[j] = A5[3, j]
    a = raw_acceleration(z[0], z[1], z[2], z[3], P, F)
    return (0.0 if held_at_stop(z[2], z[3], a, P) else a), h


# A step is re-linearised in up to MAX_SUBSTEPS pieces when, linearised once, it moves a
# pressure by more than SUBSTEP_PRESSURE_PA, the piston's speed by more than
# SUBSTEP_VELOCITY_M_PER_S or the spool by more than SUBSTEP_SPOOL: in a fast transient the
# flows and the friction change within the sample and one linearisation misses it. A few
# per cent of a closed-loop log's samples are cut; with it (and the trapezoidal process
# noise of ekf._propagate) the detection benchmark's closest healthy approach to a
# threshold fell from 0.94 to 0.86 (BENCHMARKS.md).
SUBSTEP_PRESSURE_PA = 5e3
SUBSTEP_VELOCITY_M_PER_S = 5e-3
SUBSTEP_SPOOL = 0.02
MAX_SUBSTEPS = 4


@njit(cache=True)
def substeps(dp_p, dp_n, dv, ds):
    """How many pieces a step that changes the state by (dp_p, dp_n, ., dv, ds) is cut into."""
    r = max(abs(dp_p) / SUBSTEP_PRESSURE_PA, abs(dp_n) / SUBSTEP_PRESSURE_PA,
            abs(dv) / SUBSTEP_VELOCITY_M_PER_S, abs(ds) / SUBSTEP_SPOOL)
    if r <= 1.0:
        return 1
    return min(int(math.ceil(r)), MAX_SUBSTEPS)


@njit(cache=True)
def reversal_variance(v0, v1, P, F, dt, p_sum=0.0):
    """Extra velocity variance of a prediction step from v0 to v1 across the Coulomb knee.

    The step linearises the friction phi(v) = (F_c + F_s exp(-(v/v_s)^2)) tanh(v / v_eps) at
    v0 (F_s = 0: plain Coulomb). Where the velocity passes the knee (|v| ~ v_eps, or the
    Stribeck hump |v| ~ v_s) within the step the real friction leaves that line by
    r = |phi(v1) - phi(v0) - phi'(v0) (v1 - v0)|  (<= 2 F_c for plain Coulomb; with the Stribeck
    term about 2 (F_c + F_s), more where the tangent at v0 is on the Stribeck slope),
    for part of the step: a velocity error of up to r dt / m, uniform over that range, hence
    (r dt / m)^2 / 3. Zero on the linear stretches (stuck, or sliding well clear of v = 0).
    ``p_sum`` = P_p + P_n (Pa abs) for the Coulomb level's growth with pressure, held over the step.
    """
    ve = P[P_VEPS]
    t0 = math.tanh(v0 / ve)
    if P[P_STRIBECK] == 0.0 and P[P_COUL_P] == 0.0:  # plain Coulomb: as before, to the bit
        r = P[P_COUL] * F[F_FRICTION] * abs(math.tanh(v1 / ve) - t0 - (1.0 - t0 * t0) * (v1 - v0) / ve)
    else:
        l0, dl0 = friction_level(p_sum, 0.0, v0, P)  # (friction_level takes P_p + P_n as a sum)
        l1, _ = friction_level(p_sum, 0.0, v1, P)
        slope = l0 * (1.0 - t0 * t0) / ve + dl0 * t0  # phi'(v0), product rule
        r = F[F_FRICTION] * abs(l1 * math.tanh(v1 / ve) - l0 * t0 - slope * (v1 - v0))
    e = r * dt / P[P_MASS]
    return e * e / 3.0


@njit(cache=True)
def clamp(z, P):
    """Keep the estimate physical: inside the stroke, pressures above a tenth of atmosphere."""
    if z[2] < 0.0:
        z[2] = 0.0
        z[3] = max(z[3], 0.0)
    elif z[2] > P[P_STROKE]:
        z[2] = P[P_STROKE]
        z[3] = min(z[3], 0.0)
    z[0] = max(z[0], 0.1 * P[P_PATM])
    z[1] = max(z[1], 0.1 * P[P_PATM])
    z[4] = min(max(z[4], -1.0), 1.0)


def scale_vector() -> np.ndarray:
    return _SCALE.copy()
