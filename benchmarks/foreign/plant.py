"""An independent servo-pneumatic plant: valve, tubes, cylinder, load, supply, sensors.

Written from textbook physics, separately from ``pneudiag.model`` / ``pneudiag.sim`` (it
imports neither, and shares none of their equations' code), so that a benchmark run on it
measures pneudiag's model error as a real rig would show it.

State (``N_STATES``), integrated by classical RK4 at ``substeps`` per log sample:
  x, v            piston position from the retracted stop [m], velocity [m/s]
  p_p, p_n        cylinder chamber pressures (cap end p, rod end n), absolute [Pa]
  p_tp, p_tn      valve-port/tube pressures: a tube volume and resistance between each valve
                  port and its chamber (the tube lag)
  p_s             supply pressure at the valve, fed from the regulator through a line
                  resistance into a line volume (supply droop under flow)
  s, s_dot        spool position (-1..1 of full opening) and its velocity

Flow through every restriction (metering edges, tubes, leaks, supply line) by ISO 6358:
    m_dot = C p_up rho_0 phi(p_dn / p_up),   phi = 1                                 r <= b
                                             phi = sqrt(1 - ((r - b) / (1 - b))^2)   b < r
  with C the sonic conductance [m^3/(s Pa)], b the critical pressure ratio, rho_0 = 1.185
  kg/m^3 (ANR, ISO 8778); above r = 0.999 the flow is taken linear in the pressure drop
  (ISO 6358's laminar end; also keeps dm/dp finite for the integrator). An equivalent
  orifice area S (a leak's size) maps to C = C_PER_AREA * S (1.99e-3 m^3/(s Pa) per m^2,
  the rule of thumb C [l/(s bar)] = S [mm^2] / 5: choked flow through S at rho_0, T_0).

Metering edges: edge opening e = (+-s - lap) / (1 - lap) with lap > 0 an overlap (dead
band), lap < 0 an underlap (flow at null); C_edge = gain * C_max * max(e, 0)^k + C_clear
(k >= 1: the flow's non-linear rise near the null; C_clear the clearance leakage).

Chambers, polytropic with exponent n (1.0 isothermal .. 1.4 adiabatic), T_0 for inflow:
    dp/dt = n / V (R T_0 m_dot_net - p dV/dt)

Mechanics: M a = p_p A_p - p_n A_n - p_atm (A_p - A_n) + F_load + F_stop - F_friction,
  F_load a constant external force (gravity on an inclined axis), F_stop a stiff, critically
  damped one-sided contact at each end stop (inelastic), and friction after Karnopp: stuck
  while |v| < v_stick and the applied force is below breakaway F_s; sliding with
  F = sign(v) (F_c + (F_s - F_c) exp(-(v / v_s)^2)) + b v (Stribeck), F_c and F_s rising
  with the chamber pressures (seal squeeze).

Spool: second order, s'' = w_n^2 (u - s) - 2 zeta w_n s', held inside its travel (-1..1);
  u the normalised command (command - null) / half range, saturated at +-1.

Accelerometer: the kinematic acceleration (the velocity's change over each substep) through
two first-order low-passes at its bandwidth, updated every substep. Every sensor: gain, offset, noise, clipping to its range
and ADC quantisation, sampled and held at the log rate.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

RHO_ANR = 1.185  # kg/m^3 at 100 kPa, 20 degC (ISO 8778)
R_AIR = 287.05
T_REF = 293.15
P_ATM = 101_325.0
C_PER_AREA = 0.6847 / (math.sqrt(R_AIR * T_REF) * RHO_ANR)  # sonic conductance per m^2 of orifice area

N_STATES = 9
X, V, PP, PN, PTP, PTN, PS, S, SD = range(N_STATES)

# Parameter vector (``Plant.vector``) layout.
(I_AP, I_AN, I_L, I_VDP, I_VDN, I_VTP, I_VTN, I_CTUBE, I_BTUBE, I_M, I_FLOAD,
 I_FC, I_FS, I_VS, I_BV, I_KFP, I_VSTICK, I_KSTOP, I_CSTOP, I_NPOLY, I_T,
 I_CMAX, I_B, I_LAP, I_EXPO, I_CCLEAR, I_WN, I_ZETA, I_PREG, I_CSUP, I_VSUP, I_CINT0, N_PARAMS) = range(33)

# Plant faults, per sample (``F`` rows): valve gain factor, leak conductances (p, n, seal),
# regulator pressure drop [Pa], friction factor.
F_GAIN, F_LEAK_P, F_LEAK_N, F_LEAK_INT, F_SUPPLY_DROP, F_FRICTION, N_FAULTS = range(7)

N_SENSORS = 4
SENSORS = ("position", "pressure_p", "pressure_n", "acceleration")


@njit(cache=True, inline="always")
def iso_flow(c, b, p_up, p_dn):
    """Mass flow from p_up to p_dn (negative when p_dn > p_up), ISO 6358."""
    sign = 1.0
    if p_dn > p_up:
        p_up, p_dn = p_dn, p_up
        sign = -1.0
    if c <= 0.0 or p_up <= 0.0:
        return 0.0
    r = p_dn / p_up
    r_lam = 0.999
    if r <= b:
        phi = 1.0
    elif r < r_lam:
        z = (r - b) / (1.0 - b)
        phi = math.sqrt(1.0 - z * z)
    else:
        z = (r_lam - b) / (1.0 - b)
        phi = math.sqrt(1.0 - z * z) * (1.0 - r) / (1.0 - r_lam)
    return sign * c * p_up * RHO_ANR * phi


@njit(cache=True, inline="always")
def edge_conductance(s_dir, gain, P):
    lap = P[I_LAP]
    e = (s_dir - lap) / (1.0 - lap)
    open_ = e ** P[I_EXPO] if e > 0.0 else 0.0
    return gain * P[I_CMAX] * open_ + P[I_CCLEAR]


@njit(cache=True)
def applied_force(y, P):
    """Pressure, load and end-stop forces on the piston [N]."""
    x, v = y[X], y[V]
    f = y[PP] * P[I_AP] - y[PN] * P[I_AN] - P_ATM * (P[I_AP] - P[I_AN]) + P[I_FLOAD]
    if x < 0.0:
        f += max(0.0, -P[I_KSTOP] * x - P[I_CSTOP] * v)
    elif x > P[I_L]:
        f -= max(0.0, P[I_KSTOP] * (x - P[I_L]) + P[I_CSTOP] * v)
    return f


@njit(cache=True)
def derivs(y, u, stuck, P, F, h, out):
    """dy/dt for normalised spool command ``u``; ``stuck``: the spool is frozen."""
    x, v = y[X], y[V]
    pp, pn, ptp, ptn, ps = y[PP], y[PN], y[PTP], y[PTN], y[PS]
    s = y[S]
    b = P[I_B]
    g = F[F_GAIN]
    # valve: supply->port p (s > 0), port p->exhaust (s < 0), supply->port n (s < 0), port n->exhaust (s > 0)
    m_pa = iso_flow(edge_conductance(s, g, P), b, ps, ptp)
    m_ar = iso_flow(edge_conductance(-s, g, P), b, ptp, P_ATM)
    m_pb = iso_flow(edge_conductance(-s, g, P), b, ps, ptn)
    m_br = iso_flow(edge_conductance(s, g, P), b, ptn, P_ATM)
    if P[I_CTUBE] > 0.0:
        m_tp = iso_flow(P[I_CTUBE], P[I_BTUBE], ptp, pp)
        m_tn = iso_flow(P[I_CTUBE], P[I_BTUBE], ptn, pn)
    else:  # no tube (an idealised rig, benchmarks/ablation_foreign.py): the valve port is the chamber
        m_tp = m_pa - m_ar
        m_tn = m_pb - m_br
    m_lp = iso_flow(F[F_LEAK_P], b, pp, P_ATM)
    m_ln = iso_flow(F[F_LEAK_N], b, pn, P_ATM)
    m_int = iso_flow(P[I_CINT0] + F[F_LEAK_INT], b, pp, pn)
    m_sup = iso_flow(P[I_CSUP], b, P[I_PREG] - F[F_SUPPLY_DROP], ps)
    n = P[I_NPOLY]
    rt = R_AIR * P[I_T]
    vp = P[I_VDP] + P[I_AP] * min(max(x, 0.0), P[I_L])
    vn = P[I_VDN] + P[I_AN] * (P[I_L] - min(max(x, 0.0), P[I_L]))
    out[PP] = n / vp * (rt * (m_tp - m_lp - m_int) - pp * P[I_AP] * v)
    out[PN] = n / vn * (rt * (m_tn - m_ln + m_int) + pn * P[I_AN] * v)
    if P[I_CTUBE] > 0.0:
        out[PTP] = n * rt / P[I_VTP] * (m_pa - m_ar - m_tp)
        out[PTN] = n * rt / P[I_VTN] * (m_pb - m_br - m_tn)
    else:  # port and chamber pressure start equal and stay so
        out[PTP] = out[PP]
        out[PTN] = out[PN]
    out[PS] = n * rt / P[I_VSUP] * (m_sup - m_pa - m_pb)
    # friction (Karnopp stick band, Stribeck when sliding); seals squeeze harder with pressure
    fr = F[F_FRICTION]
    squeeze = P[I_KFP] * max(0.0, pp + pn - 2.0 * P_ATM)
    fc = fr * (P[I_FC] + squeeze)
    fs = fr * (P[I_FS] + squeeze)
    fa = applied_force(y, P)
    if abs(v) < P[I_VSTICK]:
        if abs(fa) <= fs:
            acc = -v / (2.0 * h)  # stuck: the band's residual velocity dies within a few substeps
        else:
            acc = (fa - math.copysign(fs, fa)) / P[I_M]  # breakaway
    else:
        ff = math.copysign(fc + (fs - fc) * math.exp(-(v / P[I_VS]) ** 2), v) + fr * P[I_BV] * v
        acc = (fa - ff) / P[I_M]
    out[X] = v
    out[V] = acc
    if stuck:
        out[S] = 0.0
        out[SD] = 0.0
    else:
        wn = P[I_WN]
        out[S] = y[SD]
        out[SD] = wn * wn * (u - s) - 2.0 * P[I_ZETA] * wn * y[SD]
    return acc


@njit(cache=True)
def rk4(y, u, stuck, P, F, h, k):
    """One RK4 step in place; returns the acceleration at the step's start. ``k``: (5, N) work."""
    a0 = derivs(y, u, stuck, P, F, h, k[0])
    for i in range(N_STATES):
        k[4, i] = y[i] + 0.5 * h * k[0, i]
    derivs(k[4], u, stuck, P, F, h, k[1])
    for i in range(N_STATES):
        k[4, i] = y[i] + 0.5 * h * k[1, i]
    derivs(k[4], u, stuck, P, F, h, k[2])
    for i in range(N_STATES):
        k[4, i] = y[i] + h * k[2, i]
    derivs(k[4], u, stuck, P, F, h, k[3])
    for i in range(N_STATES):
        y[i] += h / 6.0 * (k[0, i] + 2.0 * k[1, i] + 2.0 * k[2, i] + k[3, i])
    if y[S] > 1.0:  # spool on its mechanical stop
        y[S] = 1.0
        y[SD] = min(y[SD], 0.0)
    elif y[S] < -1.0:
        y[S] = -1.0
        y[SD] = max(y[SD], 0.0)
    for i in (PP, PN, PTP, PTN, PS):
        y[i] = max(y[i], 1e3)
    return a0


@njit(cache=True)
def _adc(value, lo, hi, step):
    value = min(max(value, lo), hi)
    return value if step <= 0.0 else lo + step * np.round((value - lo) / step)


@njit(cache=True)
def run(y0, P, dt, substeps, closed, drive, ctrl, null_shift, spool_stuck, F_seq,
        s_gain, s_offset, s_noise, s_stuck, s_drop, s_lo, s_hi, s_step, accel_fc, cmd_step):
    """Simulate n samples of the log rate.

    ``closed[k]``: closed loop at sample k (``drive`` the position reference, m) else open
    loop (``drive`` the command, V). ``ctrl`` = [kp V/m, ki V/(m s), kd V s/m, velocity filter
    pole, command null (the nameplate's), u_min, u_max, true electronic null, half range,
    integral limit V]. Sensor arrays (4, n) in SENSORS order; ``s_lo``/``s_hi``/``s_step`` each
    sensor's range and ADC step. Returns measured (4, n), commands (n,), true states (n, N).
    """
    n = drive.shape[0]
    meas = np.empty((N_SENSORS, n))
    states = np.empty((n, N_STATES))
    command = np.empty(n)
    held = np.zeros(N_SENSORS)
    truth = np.zeros(N_SENSORS)
    y = y0.copy()
    k = np.empty((5, N_STATES))
    kp, ki, kd, pole, u_null, u_min, u_max, null_true, half, i_lim = (
        ctrl[0], ctrl[1], ctrl[2], ctrl[3], ctrl[4], ctrl[5], ctrl[6], ctrl[7], ctrl[8], ctrl[9])
    h = dt / substeps
    alpha = 1.0 - math.exp(-2.0 * math.pi * accel_fc * h)
    a1 = 0.0
    a2 = 0.0
    v_m = 0.0
    integ = 0.0
    x_prev = y[X]
    for j in range(n):
        F = F_seq[j]
        states[j] = y
        truth[0], truth[1], truth[2], truth[3] = y[X], y[PP], y[PN], a2
        for c in range(N_SENSORS):
            if s_drop[c, j]:
                value = 0.0
            elif s_stuck[c, j]:
                if j == 0 or not s_stuck[c, j - 1]:
                    held[c] = meas[c, j - 1] if j > 0 else _adc(truth[c], s_lo[c], s_hi[c], s_step[c])
                value = held[c]
            else:
                value = _adc(s_gain[c, j] * truth[c] + s_offset[c, j] + s_noise[c, j], s_lo[c], s_hi[c], s_step[c])
            meas[c, j] = value
        if closed[j]:
            x_m = meas[0, j]
            v_m = pole * v_m + (1.0 - pole) * (x_m - x_prev) / dt
            e = drive[j] - x_m
            u = u_null + kp * e + ki * integ - kd * v_m
            if u_min < u < u_max:  # anti-windup: integrate only off the rails
                integ = min(max(integ + e * dt, -i_lim), i_lim)
        else:
            x_m = meas[0, j]
            u = drive[j]
        x_prev = x_m
        u = min(max(u, u_min), u_max)
        if cmd_step > 0.0:
            u = cmd_step * np.round(u / cmd_step)
        command[j] = u
        un = min(max((u - null_true - null_shift[j]) / half, -1.0), 1.0)
        for _ in range(substeps):
            v0 = y[V]
            rk4(y, un, spool_stuck[j], P, F, h, k)
            # What the accelerometer senses is the velocity's change over the substep. Not the
            # RK4 first stage's derivative: at the edge of the Karnopp stick band that stage
            # chatters (sliding friction's full deceleration) while the velocity holds still,
            # and a stuck piston read -3.5 m/s^2 for 17 ms (rig f1, a healthy log).
            acc = (y[V] - v0) / h
            a1 += alpha * (acc - a1)
            a2 += alpha * (a1 - a2)
    return meas, command, states
