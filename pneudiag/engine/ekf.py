"""The Kalman filter on the re-linearised model (engine.lpv), compiled for the batch path.

Per sample k, with prior z-, P-:
  update   e = y - h(z-),  S = H P- H' + R,  K = P- H' S^-1,  z+ = z- + K e,
           P+ = (I - K H) P-   (for the optimal gain equal to filterpy's Joseph form)
  predict  z-[k+1] = z+ + Phi1 f(z+, u[k]) dt,   P-[k+1] = Ad (P+ + Q dt/2) Ad' + Q dt/2
           (+ the Coulomb knee's variance, lpv.reversal_variance); a fast transient is
           predicted in up to lpv.MAX_SUBSTEPS re-linearised pieces (lpv.substeps)
R is diagonal, so the update is done one channel at a time: the same posterior as the
matrix form, and the normalised innovation squared and the log-likelihood fall out of the
whitened sequential innovations. The innovation e itself is the matrix form's, from the
prior. `engine.kalman.KalmanResidual.step` runs the same filter through filterpy.

Fault hypotheses (for isolation and sizing) augment the state with the fault's size theta,
a slow random walk, so the same filter estimates it (``HYP_*`` below):
  plant      theta enters f through the plant-fault vector (leak areas, gain loss, supply
             drop, friction increase); its column of A by a finite difference
  null       the valve's null moves by theta: s_cmd = s_cmd(u) - theta / half_range
  bias       y_c = h_c(z) + theta;  drift: y_c = h_c(z) + b, db/dt = d (two states)
  gain       y_c = (1 + theta) h_c(z)

The compiled loop allocates nothing per sample. At the prior only H is needed: unit rows for
position and pressures, and for the acceleration the force balance's row of the Jacobian,
computed alone (the flows' Jacobian is only needed once per sample, at the posterior, for the
prediction). The nominal filter (five states, no hypothesis: what `analyze` runs over a whole
log) has its own loop with fixed sizes; any other size goes through the general one. Both
agree with the straightforward form to rounding (benchmarks/bench_kernel.py --check).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ..model.actuator import (F_FRICTION, F_GAIN, F_SUPPLY_DROP, P_AREA_N, P_AREA_P, P_LOAD_SLOPE, P_MASS, P_PS, P_TAU,
                              P_VISC)
from ..model.linear import force_balance, jacobian
from .lpv import (NZ, _matmul, clamp, continuous, discretise_ws, expm_phi_apply5, held_at_stop, hold_rows,
                  reversal_variance, substeps)
from .workarrays import layout_size, take, take2

HYP_NONE, HYP_PLANT, HYP_NULL, HYP_BIAS, HYP_DRIFT, HYP_GAIN = range(6)
_LOG_2PI = math.log(2.0 * math.pi)


@njit(cache=True)
def _faults_into(F0, hyp_kind, hyp_index, theta, F):
    """The plant-fault vector in force under hypothesis size theta, into F (no allocation)."""
    for i in range(F0.shape[0]):
        F[i] = F0[i]
    if hyp_kind == HYP_PLANT:
        if hyp_index == F_GAIN:
            F[F_GAIN] = F0[F_GAIN] * (1.0 - theta)  # theta: gain loss as a fraction
        elif hyp_index == F_FRICTION:
            F[F_FRICTION] = F0[F_FRICTION] * (1.0 + theta)  # theta: relative increase
        else:
            F[hyp_index] = F0[hyp_index] + theta  # leak areas (m^2), supply drop (Pa)


@njit(cache=True)
def _eps(hyp_index, theta):
    if hyp_index == F_GAIN or hyp_index == F_FRICTION:
        return 1e-4
    if hyp_index == 4:  # supply drop, Pa
        return 10.0
    return 1e-10 + 1e-4 * abs(theta)  # areas, m^2


@njit(cache=True)
def _model_into(z, u_open, P, F0, hyp_kind, hyp_index, half_range, A, f, F, Fp, A4, dfds, f4, A5, f5):
    """Augmented f(z, u) and its Jacobian A (n x n), the plant faults in force into F.

    Fp, A4, dfds, f4, A5, f5 are scratch."""
    n = z.shape[0]
    theta = z[NZ] if n > NZ else 0.0
    _faults_into(F0, hyp_kind, hyp_index, theta, F)
    u_eff = u_open - theta / half_range if hyp_kind == HYP_NULL else u_open
    held = continuous(z, u_eff, P, F, A5, f5, A4, dfds, f4)
    for i in range(n):
        for j in range(n):
            A[i, j] = A5[i, j] if i < NZ and j < NZ else 0.0
        f[i] = f5[i] if i < NZ else 0.0
    if hyp_kind == HYP_PLANT:
        eps = _eps(hyp_index, theta)
        _faults_into(F0, hyp_kind, hyp_index, theta + eps, Fp)
        jacobian(z[0], z[1], z[2], z[3], z[4], P, Fp, True, A4, dfds, f4)  # f only
        if held:  # by a stop (continuous): the fault moves it no more
            hold_rows(A4, dfds, f4)
        for i in range(4):
            A[i, NZ] = (f4[i] - f[i]) / eps
        # ds/dt does not depend on the plant faults: A[4, NZ] stays 0.
    elif hyp_kind == HYP_NULL:
        A[4, NZ] = -1.0 / (P[P_TAU] * half_range)
    elif hyp_kind == HYP_DRIFT:
        A[NZ, NZ + 1] = 1.0  # db/dt = d
        f[NZ] = z[NZ + 1]


@njit(cache=True)
def _model(z, u_open, P, F0, hyp_kind, hyp_index, half_range, A, f, A4, dfds, f4, A5, f5):
    """Augmented f(z, u) and its Jacobian A (n x n); returns the plant-fault vector in force.

    A4, dfds, f4, A5, f5 are scratch (the per-sample step path passes them)."""
    F = np.empty(F0.shape[0])
    _model_into(z, u_open, P, F0, hyp_kind, hyp_index, half_range, A, f, F, np.empty(F0.shape[0]), A4, dfds, f4,
                A5, f5)
    return F


@njit(cache=True)
def _accel_row(z, P, F, F0, hyp_kind, hyp_index, Fp, H, row):
    """Predicted acceleration, and its row of H into H[row]: the fourth row of the augmented A
    (lpv.measure), the force balance's row of model.linear.jacobian computed alone (no flows)."""
    n = z.shape[0]
    v = z[3]
    yhat, dcoul, dfp = force_balance(z[0], z[1], z[2], v, P, F)
    if held_at_stop(z[2], v, yhat, P):  # the stop's reaction: no acceleration, whatever the pressures
        for j in range(n):
            H[row, j] = 0.0
        return 0.0
    damping = P[P_VISC]
    damping += dcoul  # the Coulomb-Stribeck term's slope
    damping *= F[F_FRICTION]
    im = 1.0 / P[P_MASS]
    H[row, 0] = (P[P_AREA_P] - F[F_FRICTION] * dfp) * im  # the seal friction's growth with pressure
    H[row, 1] = (-P[P_AREA_N] - F[F_FRICTION] * dfp) * im
    H[row, 2] = P[P_LOAD_SLOPE] * im  # the load's position slope k_L / M
    H[row, 3] = -damping * im
    H[row, 4] = 0.0
    for j in range(NZ, n):
        H[row, j] = 0.0
    if hyp_kind == HYP_PLANT and hyp_index == F_FRICTION:  # the only plant fault in the force balance
        theta = z[NZ]
        eps = _eps(hyp_index, theta)
        _faults_into(F0, hyp_kind, hyp_index, theta + eps, Fp)
        H[row, NZ] = (force_balance(z[0], z[1], z[2], v, P, Fp)[0] - yhat) / eps
    return yhat


@njit(cache=True)
def _measure_into(z, P, F, F0, c, hyp_kind, hyp_index, Fp, H):
    """Predicted measurement of channel c under the hypothesis, its row of H into H[c]."""
    n = z.shape[0]
    if c == 3:
        yhat = _accel_row(z, P, F, F0, hyp_kind, hyp_index, Fp, H, c)
    else:
        for j in range(n):
            H[c, j] = 0.0
        j0 = 2 if c == 0 else c - 1  # position, pressure_p, pressure_n
        H[c, j0] = 1.0
        yhat = z[j0]
    if c == hyp_index and (hyp_kind == HYP_BIAS or hyp_kind == HYP_DRIFT):
        yhat += z[NZ]
        H[c, NZ] = 1.0
    elif c == hyp_index and hyp_kind == HYP_GAIN:
        g = 1.0 + z[NZ]
        for j in range(NZ):
            H[c, j] *= g
        H[c, NZ] = yhat
        yhat *= g
    return yhat


@njit(cache=True)
def _sequential_update(k, z, zp, Pk, hs, hidx, hcnt, innov, r, nis, loglik, ph, nz):
    """The update at sample k, one channel at a time (R is diagonal), for the innovations set.
    Row c of H is hs[c], its nonzero entries hidx[c, :hcnt[c]] (products with its zeros skipped)."""
    for c in range(4):
        if np.isnan(innov[k, c]):
            continue
        s = r[c]
        for i in range(nz):
            acc = 0.0
            for jj in range(hcnt[c]):
                j = hidx[c, jj]
                acc += Pk[i, j] * hs[c, j]
            ph[i] = acc
        e = innov[k, c]
        for ii in range(hcnt[c]):
            i = hidx[c, ii]
            s += hs[c, i] * ph[i]
            e -= hs[c, i] * (z[i] - zp[i])  # linear H about the prior, as the matrix form
        nis[k] += e * e / s
        loglik[k] -= 0.5 * (_LOG_2PI + math.log(s) + e * e / s)
        # P - K h' P with K = P h / s (the Joseph form reduces to this for the optimal gain)
        inv = 1.0 / s
        for i in range(nz):
            z[i] += ph[i] * inv * e
        for i in range(nz):
            ki = ph[i] * inv
            for j in range(i, nz):
                Pk[i, j] -= ki * ph[j]
                Pk[j, i] = Pk[i, j]


@njit(cache=True, inline="always")
def _relative_errors(q, nz):
    """The model's relative errors, carried in q after the states' spectral densities (absent: 0):
    of the chamber flows (eps_p^2) and of the force balance (eps_a^2)."""
    if q.shape[0] >= nz + 2:
        return q[nz], q[nz + 1]
    return 0.0, 0.0


@njit(cache=True, inline="always")
def _flow_noise(q, rel_p, dpp, dpn, h, qk, nz):
    """qk = q with the chambers' flow-model error, a fraction eps_p of the predicted change of
    each pressure over the step h: variance eps_p^2 (dP/dt h)^2, i.e. a density eps_p^2 (dP/dt)^2 h.
    The flow law of a real valve is never the model's (ISO 6358 critical ratio, lap, flow gain
    over the opening): its error scales with the flow, so the filter trusts its prediction less
    in a fast stroke than at rest, and its innovations keep one scale across regimes."""
    for i in range(nz):
        qk[i] = q[i]
    qk[0] += rel_p * dpp * dpp * h
    qk[1] += rel_p * dpn * dpn * h


@njit(cache=True)
def _propagate(Pk, Ad, q, dt, tmp, nz):
    """P = Ad (P + Q dt/2) Ad' + Q dt/2 (P symmetric): the trapezoidal rule for the process
    noise a sample adds. The plain Ad P Ad' + Q dt adds it all at the end of the step, which
    overstates the variance of a mode faster than the sample (the stuck piston's velocity)."""
    for i in range(nz):
        Pk[i, i] += 0.5 * q[i] * dt
    _matmul(Ad, Pk, tmp)
    for i in range(nz):
        for j in range(i, nz):
            acc = 0.0
            for m in range(nz):
                acc += tmp[i, m] * Ad[j, m]
            Pk[i, j] = acc
            Pk[j, i] = acc
        Pk[i, i] += 0.5 * q[i] * dt


@njit(cache=True)
def _run_general(u_open, supply, Y, used, mask, P, F0_rig, q, r, dt, scale, hyp_kind, hyp_index, half_range,
                 innov, svar, nis, loglik, zs, z, Pk):
    """Any state size and hypothesis: the filter loop with every buffer allocated once."""
    n = Y.shape[0]
    nz = z.shape[0]
    F0 = F0_rig.copy()  # this sample's plant-fault vector: the measured supply enters as a drop
    A = np.empty((nz, nz))
    f = np.empty(nz)
    F = np.empty(F0.shape[0])
    Fp = np.empty(F0.shape[0])
    A4 = np.empty((4, 4))
    dfds = np.empty(4)
    f4 = np.empty(4)
    A5 = np.empty((NZ, NZ))
    f5 = np.empty(NZ)
    Ad = np.empty((nz, nz))
    step = np.empty(nz)
    zp = np.empty(nz)
    hs = np.zeros((4, nz))
    hidx = np.zeros((4, nz), dtype=np.int64)
    hcnt = np.zeros(4, dtype=np.int64)
    ph = np.empty(nz)
    tmp = np.empty((nz, nz))
    M = np.empty((nz, nz))
    E = np.empty((nz, nz))
    X, X2, X3, X4, B = np.empty((nz, nz)), np.empty((nz, nz)), np.empty((nz, nz)), np.empty((nz, nz)), np.empty((nz, nz))
    g, gx, g2, g3, g4, b, t = (np.empty(nz), np.empty(nz), np.empty(nz), np.empty(nz), np.empty(nz), np.empty(nz),
                               np.empty(nz))
    rel_p, rel_a = _relative_errors(q, nz)
    qk = np.empty(nz)
    rk = r.copy()
    for k in range(n):
        _supply_into(F0_rig, supply, k, P, F0)
        for i in range(nz):
            zs[k, i] = z[i]
        if not mask[k]:
            # H at the prior: unit rows, and the force balance's row for the acceleration
            # (the flows' Jacobian is not needed there).
            theta = z[NZ] if nz > NZ else 0.0
            _faults_into(F0, hyp_kind, hyp_index, theta, F)
            for i in range(nz):
                zp[i] = z[i]
            for c in range(4):
                if not used[c] or not np.isfinite(Y[k, c]):
                    continue
                yhat = _measure_into(zp, P, F, F0, c, hyp_kind, hyp_index, Fp, hs)
                innov[k, c] = Y[k, c] - yhat
                if c == 3:
                    rk[3] = r[3] + rel_a * yhat * yhat
                m = 0
                for j in range(nz):
                    if hs[c, j] != 0.0:
                        hidx[c, m] = j
                        m += 1
                hcnt[c] = m
                s_ii = rk[c]
                for ii in range(m):
                    i = hidx[c, ii]
                    acc = 0.0
                    for jj in range(m):
                        acc += Pk[i, hidx[c, jj]] * hs[c, hidx[c, jj]]
                    s_ii += hs[c, i] * acc
                svar[k, c] = s_ii
            _sequential_update(k, z, zp, Pk, hs, hidx, hcnt, innov, rk, nis, loglik, ph, nz)
        clamp(z, P)
        _model_into(z, u_open[k], P, F0, hyp_kind, hyp_index, half_range, A, f, F, Fp, A4, dfds, f4, A5, f5)
        discretise_ws(A, f, dt, scale, Ad, step, M, E, X, X2, X3, X4, B, tmp, g, gx, g2, g3, g4, b, t)
        n_sub = substeps(step[0], step[1], step[3], step[4])
        h = dt / n_sub
        for sub in range(n_sub):
            if n_sub > 1:  # re-linearised over each piece (the probe was over the whole sample)
                _model_into(z, u_open[k], P, F0, hyp_kind, hyp_index, half_range, A, f, F, Fp, A4, dfds, f4, A5, f5)
                discretise_ws(A, f, h, scale, Ad, step, M, E, X, X2, X3, X4, B, tmp, g, gx, g2, g3, g4, b, t)
            v0 = z[3]
            for i in range(nz):
                z[i] += step[i]
            clamp(z, P)
            _flow_noise(q, rel_p, step[0] / h, step[1] / h, h, qk, nz)
            _propagate(Pk, Ad, qk, h, tmp, nz)
            Pk[3, 3] += reversal_variance(v0, z[3], P, F, h, z[0] + z[1])


# The work arrays _run_nominal takes from W, in its order (the plant-fault vector's copy aside):
# A4, dfds, f4, Ad, zp, H1, ph; tmp, M, E, X, X2, X3, X4, B; g, gx, g2, g3, g4, b; R, Ri; qk
NOMINAL_LAYOUT = (((4, 4), (4,), (4,), (NZ, NZ), (NZ,), (1, NZ), (NZ,)) + ((NZ, NZ),) * 8 + ((NZ,),) * 6
                  + ((NZ, NZ),) * 2 + ((NZ,),))
NOMINAL_WORK = layout_size(NOMINAL_LAYOUT)


@njit(cache=True, error_model="numpy", fastmath={"contract"})
def _run_nominal(u_open, supply, Y, used, mask, P, F0_rig, q, r, dt, scale, innov, svar, nis, loglik, zs, z, Pk, W):
    """The five-state filter without a hypothesis: `_run_general`'s steps with fixed sizes,
    H's unit rows as indices, lpv.continuous and lpv.discretise written out around the
    Jacobian and expm_phi_apply5 (the unit ratios s_j / s_i precomputed).

    Arithmetic flags: FMA contraction, and the numpy error model (a division by zero gives
    inf/NaN instead of raising, as nowhere here divides by a zero a valid rig can produce);
    neither changes how NaN (a missing sample) propagates or is tested.

    W (NOMINAL_WORK + len(F0_rig),): the loop's work arrays, all taken from it (a streaming
    caller keeps one between calls: engine.fastpath's one-sample push would otherwise spend
    more time allocating them than filtering)."""
    n = Y.shape[0]
    has_supply = supply.shape[0] > 0
    want_loglik = loglik.shape[0] > 0
    A4, o = take2(W, 0, 4, 4)
    dfds, o = take(W, o, 4)
    f4, o = take(W, o, 4)
    Ad, o = take2(W, o, NZ, NZ)
    zp, o = take(W, o, NZ)
    H1, o = take2(W, o, 1, NZ)  # the acceleration's row of H
    H1[0, :] = 0.0
    hacc = H1[0]
    ph, o = take(W, o, NZ)
    tmp, o = take2(W, o, NZ, NZ)
    M, o = take2(W, o, NZ, NZ)
    E, o = take2(W, o, NZ, NZ)
    X, o = take2(W, o, NZ, NZ)
    X2, o = take2(W, o, NZ, NZ)
    X3, o = take2(W, o, NZ, NZ)
    X4, o = take2(W, o, NZ, NZ)
    B, o = take2(W, o, NZ, NZ)
    g, o = take(W, o, NZ)
    gx, o = take(W, o, NZ)
    g2, o = take(W, o, NZ)
    g3, o = take(W, o, NZ)
    g4, o = take(W, o, NZ)
    b, o = take(W, o, NZ)
    # M = A dt in scaled units, and back: M_ij = A_ij dt s_j / s_i
    R, o = take2(W, o, NZ, NZ)
    Ri, o = take2(W, o, NZ, NZ)
    qk, o = take(W, o, NZ)
    # this sample's plant-fault vector: the measured supply enters as a drop (else the rig's, untouched)
    F0 = F0_rig
    if has_supply:
        F0, o = take(W, o, F0_rig.shape[0])
        F0[:] = F0_rig
    for i in range(NZ):
        for j in range(NZ):
            R[i, j] = scale[j] / scale[i] * dt
            Ri[i, j] = scale[i] / scale[j]
    unit = (2, 0, 1)  # the state each of position, pressure_p, pressure_n measures
    rel_p, rel_a = _relative_errors(q, NZ)
    ra = r[3]
    for k in range(n):
        if has_supply:
            _supply_into(F0_rig, supply, k, P, F0)
        for i in range(NZ):
            zs[k, i] = z[i]
        if not mask[k]:
            for i in range(NZ):
                zp[i] = z[i]
            # Prior: innovations and S_ii of the matrix form.
            for c in range(4):
                if not used[c] or not np.isfinite(Y[k, c]):
                    continue
                if c < 3:
                    j0 = unit[c]
                    innov[k, c] = Y[k, c] - zp[j0]
                    svar[k, c] = r[c] + Pk[j0, j0]
                else:
                    yhat = _accel_row(zp, P, F0, F0, HYP_NONE, -1, F0, H1, 0)
                    innov[k, c] = Y[k, c] - yhat
                    ra = r[3] + rel_a * yhat * yhat
                    s_ii = ra
                    for i in range(NZ):
                        acc = 0.0
                        for j in range(NZ):
                            acc += Pk[i, j] * hacc[j]
                        s_ii += hacc[i] * acc
                    svar[k, c] = s_ii
            # Sequential update.
            for c in range(4):
                if np.isnan(innov[k, c]):
                    continue
                e = innov[k, c]
                if c < 3:
                    j0 = unit[c]
                    for i in range(NZ):
                        ph[i] = Pk[i, j0]
                    s = r[c] + ph[j0]
                    e -= z[j0] - zp[j0]
                else:
                    s = ra
                    for i in range(NZ):
                        acc = 0.0
                        for j in range(NZ):
                            acc += Pk[i, j] * hacc[j]
                        ph[i] = acc
                        s += hacc[i] * acc
                    for i in range(NZ):
                        e -= hacc[i] * (z[i] - zp[i])
                inv = 1.0 / s
                e2s = e * e * inv
                nis[k] += e2s
                if want_loglik:  # four logarithms a sample, for the callers that rank by likelihood
                    loglik[k] -= 0.5 * (_LOG_2PI + math.log(s) + e2s)
                for i in range(NZ):
                    z[i] += ph[i] * inv * e
                for i in range(NZ):
                    ki = ph[i] * inv
                    for j in range(i, NZ):
                        Pk[i, j] -= ki * ph[j]
                        Pk[j, i] = Pk[i, j]
        clamp(z, P)
        # Predict: re-linearise at the posterior, discretise, propagate; a fast transient in
        # up to MAX_SUBSTEPS re-linearised pieces (lpv.substeps).
        _step5(z, u_open[k], P, F0, R, 1.0, scale, A4, dfds, f4, M, E, g, X, X2, X3, X4, B, gx, g2, g3, g4, b, True)
        n_sub = substeps(g[0] * scale[0] * dt, g[1] * scale[1] * dt, g[3] * scale[3] * dt, g[4] * scale[4] * dt)
        h = dt / n_sub
        for sub in range(n_sub):
            if n_sub > 1:  # the first piece starts where the probe was linearised: its Jacobian holds
                _step5(z, u_open[k], P, F0, R, 1.0 / n_sub, scale, A4, dfds, f4, M, E, g, X, X2, X3, X4, B, gx, g2,
                       g3, g4, b, sub > 0)
            v0 = z[3]
            for i in range(NZ):
                z[i] += g[i] * scale[i] * h
            clamp(z, P)
            for i in range(NZ):
                for j in range(NZ):
                    Ad[i, j] = E[i, j] * Ri[i, j]
            _flow_noise(q, rel_p, g[0] * scale[0], g[1] * scale[1], h, qk, NZ)
            _propagate5(Pk, Ad, qk, h, tmp)
            Pk[3, 3] += reversal_variance(v0, z[3], P, F0, h, z[0] + z[1])


@njit(cache=True, error_model="numpy", fastmath={"contract"}, inline="always")
def _step5(z, u, P, F0, R, frac, scale, A4, dfds, f4, M, E, g, X, X2, X3, X4, B, gx, g2, g3, g4, b, relinearise):
    """The five-state model linearised at z over frac * dt: E = exp(M), and g the scaled mean
    step per unit time (z += g * scale * frac * dt). lpv.continuous and lpv.discretise written
    out: M = A dt and g = f in scaled units straight from the Jacobian (R holds s_j / s_i dt).
    Without ``relinearise`` the Jacobian already in A4, dfds, f4 (of this z) is used."""
    if relinearise:
        jacobian(z[0], z[1], z[2], z[3], z[4], P, F0, True, A4, dfds, f4)
        if held_at_stop(z[2], z[3], f4[3], P):  # lpv.continuous
            hold_rows(A4, dfds, f4)
    for i in range(4):
        for j in range(4):
            M[i, j] = A4[i, j] * R[i, j] * frac
        M[i, 4] = dfds[i] * R[i, 4] * frac
        M[4, i] = 0.0
        g[i] = f4[i] / scale[i]
    if np.isfinite(u):
        M[4, 4] = -1.0 / P[P_TAU] * R[4, 4] * frac
        g[4] = (u - z[4]) / P[P_TAU] / scale[4]
    else:  # no command: the opening is a random walk (lpv.continuous)
        M[4, 4] = 0.0
        g[4] = 0.0
    expm_phi_apply5(M, E, g, X, X2, X3, X4, B, gx, g2, g3, g4, b)


@njit(cache=True, error_model="numpy", fastmath={"contract"})
def _propagate5(Pk, Ad, q, dt, tmp):
    """`_propagate` for five states: Ad's spool row is (0, 0, 0, 0, a44), and the symmetric P
    is read into locals once (the stores to tmp and P then cannot make the compiler reload it)."""
    p00, p01, p02, p03, p04 = Pk[0, 0] + 0.5 * q[0] * dt, Pk[0, 1], Pk[0, 2], Pk[0, 3], Pk[0, 4]
    p11, p12, p13, p14 = Pk[1, 1] + 0.5 * q[1] * dt, Pk[1, 2], Pk[1, 3], Pk[1, 4]
    p22, p23, p24 = Pk[2, 2] + 0.5 * q[2] * dt, Pk[2, 3], Pk[2, 4]
    p33, p34 = Pk[3, 3] + 0.5 * q[3] * dt, Pk[3, 4]
    p44 = Pk[4, 4] + 0.5 * q[4] * dt
    for i in range(4):  # tmp = Ad P, rows 0..3 (row 4 is a44 P[4])
        a0, a1, a2, a3, a4 = Ad[i, 0], Ad[i, 1], Ad[i, 2], Ad[i, 3], Ad[i, 4]
        tmp[i, 0] = a0 * p00 + a1 * p01 + a2 * p02 + a3 * p03 + a4 * p04
        tmp[i, 1] = a0 * p01 + a1 * p11 + a2 * p12 + a3 * p13 + a4 * p14
        tmp[i, 2] = a0 * p02 + a1 * p12 + a2 * p22 + a3 * p23 + a4 * p24
        tmp[i, 3] = a0 * p03 + a1 * p13 + a2 * p23 + a3 * p33 + a4 * p34
        tmp[i, 4] = a0 * p04 + a1 * p14 + a2 * p24 + a3 * p34 + a4 * p44
    a44 = Ad[4, 4]
    for i in range(4):  # P = tmp Ad', upper triangle mirrored
        t0, t1, t2, t3, t4 = tmp[i, 0], tmp[i, 1], tmp[i, 2], tmp[i, 3], tmp[i, 4]
        for j in range(i, 4):
            acc = t0 * Ad[j, 0] + t1 * Ad[j, 1] + t2 * Ad[j, 2] + t3 * Ad[j, 3] + t4 * Ad[j, 4]
            Pk[i, j] = acc
            Pk[j, i] = acc
        acc = t4 * a44
        Pk[i, 4] = acc
        Pk[4, i] = acc
    Pk[4, 4] = a44 * p44 * a44
    for i in range(NZ):
        Pk[i, i] += 0.5 * q[i] * dt


@njit(cache=True, inline="always")
def _supply_into(F0_rig, supply, k, P, F0):
    """F0 for sample k: the rig's plant faults, and a logged supply pressure as the model's
    supply input (a drop of P_s(rig) - P_s(measured) in eq. 1's upstream pressure, where the
    flows use P[P_PS] - F[F_SUPPLY_DROP]); the rig's supply where none is logged (NaN)."""
    F0[F_SUPPLY_DROP] = F0_rig[F_SUPPLY_DROP]
    if supply.shape[0] > 0:
        ps = supply[k]
        if np.isfinite(ps):
            F0[F_SUPPLY_DROP] = F0_rig[F_SUPPLY_DROP] + P[P_PS] - ps


@njit(cache=True)
def ekf_run(u_open, Y, used, mask, P, F0, q, r, z0, P0, dt, scale, hyp_kind=0, hyp_index=-1, half_range=5.0):
    """`ekf_run_inputs` with the rig's supply pressure throughout (no supply input)."""
    return ekf_run_inputs(u_open, np.empty(0), Y, used, mask, P, F0, q, r, z0, P0, dt, scale, hyp_kind, hyp_index,
                          half_range)


@njit(cache=True, nogil=True)  # no interpreter lock: a file's next chunk is parsed meanwhile (io.stream_read)
def ekf_run_inputs(u_open, supply, Y, used, mask, P, F0, q, r, z0, P0, dt, scale, hyp_kind=0, hyp_index=-1,
                   half_range=5.0, likelihood=True):
    """Run the filter over a block. Y is (n, 4) in lpv.SENSORS order, NaN where missing;
    ``supply`` (n,) the logged supply pressure (Pa abs) as a per-sample input, NaN where
    missing, or empty for the rig's (`ekf_run`).

    ``used`` (4,) selects the channels the filter may use; ``mask`` (n,) skips updates
    (end stops, gaps). ``z0``/``P0`` carry any hypothesis states after the five model
    states. Returns innovations (n, 4) and their variances S_ii (n, 4) (NaN where a channel
    was not used), the NIS (n,), the log-likelihood of each sample (n,), the prior state
    estimates (n, len(z0)), and the final (z, P) so that a stream can continue from it.
    ``likelihood=False``: the nominal filter leaves the log-likelihood out (it returns an empty
    array): the residual stages never read it, and its logarithms are a few per cent of the loop.
    """
    n = Y.shape[0]
    nz = z0.shape[0]
    nominal = nz == NZ and hyp_kind == HYP_NONE
    innov = np.empty((n, 4))
    svar = np.empty((n, 4))
    nis = np.empty(n)
    loglik = np.empty(n if likelihood or not nominal else 0)
    zs = np.empty((n, nz))
    z = z0.copy()
    Pk = P0.copy()
    W = np.empty(NOMINAL_WORK + F0.shape[0] if nominal else 0)
    ekf_run_into(u_open, supply, Y, used, mask, P, F0, q, r, z, Pk, dt, scale, hyp_kind, hyp_index, half_range,
                 innov, svar, nis, loglik, zs, W)
    return innov, svar, nis, loglik, zs, z, Pk


@njit(cache=True, nogil=True)
def ekf_run_into(u_open, supply, Y, used, mask, P, F0, q, r, z, Pk, dt, scale, hyp_kind, hyp_index, half_range,
                 innov, svar, nis, loglik, zs, W):
    """`ekf_run_inputs` into arrays the caller keeps (engine.fastpath: none allocated per push):
    (z, Pk) advanced in place; innov, svar (n, 4), nis (n,), loglik (n,) or (0,) for none, and
    zs (n, len(z)) written; W the nominal filter's work (NOMINAL_WORK + len(F0); any other
    filter allocates its own)."""
    innov.fill(np.nan)
    svar.fill(np.nan)
    nis.fill(0.0)
    loglik.fill(0.0)
    if z.shape[0] == NZ and hyp_kind == HYP_NONE:
        _run_nominal(u_open, supply, Y, used, mask, P, F0, q, r, dt, scale, innov, svar, nis, loglik, zs, z, Pk, W)
    else:
        _run_general(u_open, supply, Y, used, mask, P, F0, q, r, dt, scale, hyp_kind, hyp_index, half_range,
                     innov, svar, nis, loglik, zs, z, Pk)
