"""The linearised model, eq. (13)-(20), at any operating point, and its discretisation.

State (the paper's order): dx = [dP_p, dP_n, dx, dx_dot]; input: du, the valve command in V.
The paper linearises at rest at the valve null with equal areas, adiabatic air (g = gamma;
here g is the polytropic index n) and no load, which gives eq. (20):

    A = [[0, 0, 0, -g A P_p0/V_p0],          B = [[ K g R T / V_p0],
         [0, 0, 0,  g A P_n0/V_n0],               [-K g R T / V_n0],
         [0, 0, 0,  1            ],               [ 0             ],
         [A/M, -A/M, 0, -F_f/M   ]]               [ 0             ]]

Here the same derivation is carried out without those restrictions: unequal areas
(A_p, A_n), the valve's flow-pressure coefficients d m_dot/d P (which the paper drops,
eq. 15), the volume terms that appear when the piston moves (x_dot0 != 0), a load's
position slope k_L / M in A[3, 2], the Stribeck term's slope in the damping, and the valve
gain K = d m_dot / d u taken from the flow function at the operating point instead of a
datasheet constant. At the paper's point (x_dot0 = 0, valve centred, no underlap leak)
every extra term vanishes and eq. (20) is recovered exactly; `tests/test_linear.py` checks
that and checks the whole Jacobian against finite differences of the nonlinear model.

The spool lag is not a state of the linear model: the spool is taken to follow its
command (its ~3 ms lag is a few samples at 1 kHz), as in the paper.
"""

from __future__ import annotations

from dataclasses import dataclass

import math

import numpy as np
from numba import njit
from scipy.linalg import expm

from .actuator import (F_FRICTION, F_GAIN, F_LEAK_INT, F_LEAK_N, F_LEAK_P, F_SUPPLY_DROP, HEALTHY, P_AMAX, P_ALEAK,
                       P_AREA_N, P_AREA_P, P_B, P_LOAD, P_LOAD_SLOPE, P_MASS, P_PATM, P_POLY, P_PS, P_STROKE, P_TEMP,
                       P_COUL_P, P_EXPO, P_LAP, P_V0N, P_V0P, P_VEPS, P_VISC, ActuatorModel, PlantFaults, friction_level)
from .params import R_AIR_J_PER_KG_K
from .valve import _orifice_c, edges_and_slopes

STATE_NAMES = ("pressure_p", "pressure_n", "position", "velocity")


@dataclass(frozen=True)
class OperatingPoint:
    pressure_p_Pa: float
    pressure_n_Pa: float
    position_m: float
    velocity_m_per_s: float = 0.0
    command_V: float | None = None  # None: the valve null


@dataclass(frozen=True)
class LinearModel:
    """Continuous-time dx/dt = A dx + B du + f0 about ``point`` (f0 = 0 at an equilibrium)."""

    A: np.ndarray
    B: np.ndarray
    f0: np.ndarray
    point: OperatingPoint
    valve_gain_p: float  # K of eq. (15) for chamber p, kg/s/V
    valve_gain_n: float  # and for chamber n (equal in magnitude only in the paper's special case)


@njit(cache=True)
def force_balance(pp, pn, x, v, P, F):
    """Eq. (12) solved for x_ddot (actuator.raw_acceleration), the slope of the Coulomb-Stribeck
    term d/dv [(F_c + k_p (P_p + P_n - 2 P_atm) + F_s e^-(v/v_s)^2) tanh(v / v_eps)] (N s/m) and
    its slope in either chamber pressure, k_p tanh(v / v_eps) (N/Pa); the tanh and sech^2 from
    one exponential instead of a tanh and a cosh.

    (1 - e) / (1 + e) with e = exp(-2 |v| / v_eps) is tanh to a few ulps in absolute terms,
    which is what the force sum sees."""
    xv = v / P[P_VEPS]
    e = math.exp(-2.0 * abs(xv))
    th = (1.0 - e) / (1.0 + e)
    if xv < 0.0:
        th = -th
    sech2 = 4.0 * e / ((1.0 + e) * (1.0 + e))
    level, dlevel = friction_level(pp, pn, v, P)  # F_c + k_p (P_p + P_n - 2 P_atm) + F_s exp(-(v/v_s)^2)
    force = pp * P[P_AREA_P] - pn * P[P_AREA_N] - P[P_PATM] * (P[P_AREA_P] - P[P_AREA_N])
    friction = F[F_FRICTION] * (P[P_VISC] * v + level * th)
    acc = (force + P[P_LOAD] + P[P_LOAD_SLOPE] * x - friction) / P[P_MASS]  # the load F_L + k_L x
    # product rule on level * tanh; and d(friction)/dP_p = d/dP_n = k_p tanh (before the fault factor)
    return acc, level / P[P_VEPS] * sech2 + dlevel * th, P[P_COUL_P] * th


@njit(cache=True)
def jacobian(pp, pn, x, v, s, P, F, smooth_coulomb, A, dfds, f0):
    """The analytic Jacobian of the nonlinear model (spool static) at state (pp, pn, x, v), spool s.

    Fills ``A`` (4x4, d f / d state), ``dfds`` (4, d f / d s) and ``f0`` (4, f itself).
    Compiled: the observers re-linearise at every sample. Eq. numbers as in the paper.
    """
    g = P[P_POLY]  # polytropic n in place of gamma in eq. (10)-(11)
    T, b, pa = P[P_TEMP], P[P_B], P[P_PATM]
    ps = P[P_PS] - F[F_SUPPLY_DROP]
    gain = F[F_GAIN]
    # The edges' areas and their slopes in s (valve.edge_opening: lap and flow exponent).
    a_sp, a_pe, a_sn, a_ne, d_sp, d_pe, d_sn, d_ne = edges_and_slopes(s, P[P_AMAX], P[P_ALEAK], P[P_LAP], P[P_EXPO])
    # Flow per unit area on each metering edge, so area slopes give d m_dot / d s directly
    # (orifice(1.0, ...) and orifice(area, ...), with 1 / sqrt(R T) computed once).
    c1 = 1.0 / math.sqrt(R_AIR_J_PER_KG_K * T)
    q_sp, _, dq_sp = _orifice_c(c1, ps, pp, b)  # supply -> p
    q_pe, dq_pe, _ = _orifice_c(c1, pp, pa, b)  # p -> exhaust
    q_sn, _, dq_sn = _orifice_c(c1, ps, pn, b)  # supply -> n
    q_ne, dq_ne, _ = _orifice_c(c1, pn, pa, b)  # n -> exhaust
    m_lp = dlp = m_ln = dln = m_i = dmi_dpp = dmi_dpn = 0.0  # leaks: closed unless a fault opens them
    if F[F_LEAK_P] != 0.0:
        m_lp, dlp, _ = _orifice_c(F[F_LEAK_P] * c1, pp, pa, b)
    if F[F_LEAK_N] != 0.0:
        m_ln, dln, _ = _orifice_c(F[F_LEAK_N] * c1, pn, pa, b)
    if F[F_LEAK_INT] != 0.0:
        m_i, dmi_dpp, dmi_dpn = _orifice_c(F[F_LEAK_INT] * c1, pp, pn, b)
    m_p = gain * (a_sp * q_sp - a_pe * q_pe) - m_lp - m_i
    m_n = gain * (a_sn * q_sn - a_ne * q_ne) - m_ln + m_i
    dmp_dpp = gain * (a_sp * dq_sp - a_pe * dq_pe) - dlp - dmi_dpp
    dmp_dpn = -dmi_dpn
    dmn_dpn = gain * (a_sn * dq_sn - a_ne * dq_ne) - dln + dmi_dpn
    dmn_dpp = dmi_dpp
    ap, an = P[P_AREA_P], P[P_AREA_N]
    ivp = 1.0 / (P[P_V0P] + ap * x)  # 1 / V_p
    ivn = 1.0 / (P[P_V0N] + an * (P[P_STROKE] - x))  # 1 / V_n
    im = 1.0 / P[P_MASS]
    grt = g * R_AIR_J_PER_KG_K * T
    gp = grt * ivp
    gn = grt * ivn
    gapv = g * ap * ivp
    ganv = g * an * ivn
    dpp = gp * m_p - gapv * pp * v  # eq. (10)
    dpn = gn * m_n + ganv * pn * v  # eq. (11)
    acc, dcoul, dfp = force_balance(pp, pn, x, v, P, F)  # eq. (12)
    damping = P[P_VISC]
    if smooth_coulomb:
        damping += dcoul  # the smoothed Coulomb-Stribeck term's slope
    damping *= F[F_FRICTION]
    A[0, 0] = gp * dmp_dpp - gapv * v  # eq. (17) plus flow-pressure and moving terms
    A[0, 1] = gp * dmp_dpn
    A[0, 2] = -dpp * ap * ivp  # both terms of dP_p/dt scale with 1/V_p, dV_p/dx = A_p
    A[0, 3] = -gapv * pp  # eq. (17): -g A P_p0 / V_p0
    A[1, 0] = gn * dmn_dpp
    A[1, 1] = gn * dmn_dpn + ganv * v
    A[1, 2] = dpn * an * ivn  # dV_n/dx = -A_n
    A[1, 3] = ganv * pn  # eq. (18): +g A P_n0 / V_n0
    A[2, 0] = 0.0
    A[2, 1] = 0.0
    A[2, 2] = 0.0
    A[2, 3] = 1.0
    A[3, 0] = (ap - F[F_FRICTION] * dfp) * im  # eq. (19), less the seal friction's growth with P_p
    A[3, 1] = (-an - F[F_FRICTION] * dfp) * im  # ... and with P_n
    A[3, 2] = P[P_LOAD_SLOPE] * im  # d(F_L + k_L x)/dx / M
    A[3, 3] = -damping * im
    dfds[0] = gp * gain * (d_sp * q_sp - d_pe * q_pe)  # eq. (17): K g R T / V_p, K per unit opening
    dfds[1] = gn * gain * (d_sn * q_sn - d_ne * q_ne)  # eq. (18)
    dfds[2] = 0.0
    dfds[3] = 0.0
    f0[0] = dpp
    f0[1] = dpn
    f0[2] = v
    f0[3] = acc


def linearise(model: ActuatorModel, point: OperatingPoint, coulomb: str = "smooth",
              faults: PlantFaults = HEALTHY) -> LinearModel:
    """Analytic linearisation at ``point``: eq. (13)-(19) without the paper's restrictions.

    ``coulomb``: "smooth" differentiates the tanh-smoothed Coulomb term (what the nonlinear
    model integrates); "ignore" keeps only viscous friction, the paper's F_f.
    """
    u = model.null_v if point.command_V is None else point.command_V
    s = float(model.opening_command(u))
    ds_du = 1.0 / model.half_range_v if abs((u - model.null_v) / model.half_range_v) < 1.0 else 0.0
    A, dfds, f0 = np.zeros((4, 4)), np.zeros(4), np.zeros(4)
    jacobian(float(point.pressure_p_Pa), float(point.pressure_n_Pa), float(point.position_m),
             float(point.velocity_m_per_s), s, model.params, faults.vector(), coulomb == "smooth", A, dfds, f0)
    B = (dfds * ds_du).reshape(4, 1)
    # K of eq. (15): d m_dot / d u per chamber, recovered from B = K n R T / V.
    vp, vn = model.volumes(point.position_m)
    grt = model.grt
    return LinearModel(A=A, B=B, f0=f0, point=point, valve_gain_p=float(B[0, 0] * vp / grt),
                       valve_gain_n=float(B[1, 0] * vn / grt))


def output_matrices(lin: LinearModel, channels) -> tuple[np.ndarray, np.ndarray]:
    """C and D for the measured ``channels`` (eq. 20 measures velocity only; rigs measure more).

    position, pressure_p, pressure_n and velocity select a state; acceleration is the
    fourth row of A and B (the force balance), so it needs no state of its own.
    """
    rows_c, rows_d = [], []
    for ch in channels:
        if ch == "acceleration":
            rows_c.append(lin.A[3].copy())
            rows_d.append(lin.B[3].copy())
        else:
            row = np.zeros(4)
            row[STATE_NAMES.index(ch)] = 1.0
            rows_c.append(row)
            rows_d.append(np.zeros(lin.B.shape[1]))
    return np.array(rows_c).reshape(-1, 4), np.array(rows_d).reshape(-1, lin.B.shape[1])


def discretise(A: np.ndarray, B: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Zero-order-hold discretisation: expm of the block matrix [[A, B], [0, 0]] * dt."""
    n, m = B.shape
    block = np.zeros((n + m, n + m))
    block[:n, :n], block[:n, n:] = A, B
    e = expm(block * dt)
    return e[:n, :n], e[:n, n:]


def discretise_affine(lin: LinearModel, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """ZOH of dx/dt = A dx + B du + f0: returns (Ad, Bd, fd) with x[k+1] = Ad x + Bd u + fd."""
    Bf = np.hstack([lin.B, lin.f0.reshape(-1, 1)])
    Ad, Bd_all = discretise(lin.A, Bf, dt)
    return Ad, Bd_all[:, : lin.B.shape[1]], Bd_all[:, -1]
