"""The nonlinear actuator model: chambers, eq. (6)-(11), and force balance, eq. (12).

State, in the paper's order plus the spool: ``[P_p, P_n, x, x_dot, s]`` (Pa, Pa, m, m/s,
spool opening in [-1, 1]).

Chamber pressure, eq. (9) solved for dP/dt with V_p = V_p0 + A_p x, V_n = V_n0 + A_n (L - x),
and the polytropic exponent n (``cylinder.polytropic_index``) in place of gamma: the paper's
adiabatic chamber is n = gamma = 1.4; heat exchange with the walls lowers it towards 1:
    dP_p/dt = n R T / V_p * m_dot_p - n P_p A_p x_dot / V_p
    dP_n/dt = n R T / V_n * m_dot_n + n P_n A_n x_dot / V_n
Force balance, eq. (12), with unequal areas, the rod's side open to atmosphere, an external
load F_L + k_L x (positive extending: gravity on a vertical axis, a spring), viscous and
(smoothed) Coulomb friction with an optional Stribeck breakaway F_s and growth with pressure k_p:
    M x_ddot = P_p A_p - P_n A_n - P_atm (A_p - A_n) + F_L + k_L x
               - b x_dot - (F_c + k_p (P_p + P_n - 2 P_atm) + F_s exp(-(x_dot / v_s)^2)) tanh(x_dot / v_eps)
Spool: first-order lag, ds/dt = (s_cmd - s) / tau.
End stops at x = 0 and x = L are hard: the piston stops there (a plastic impact).

The per-sample kernels are numba-compiled scalar code on a packed parameter vector
(``ActuatorModel.params``) and fault vector (``PlantFaults.vector()``); the class wraps
them for array use.
"""

from __future__ import annotations

import math
from dataclasses import astuple, dataclass

import numpy as np
from numba import njit

from .params import R_AIR_J_PER_KG_K, Rig
from .valve import edge_areas, orifice

N_STATES = 5
PP, PN, X, V, S = range(N_STATES)

# Packed parameter vector, for the compiled kernels.
# Fields 16-21 (polytropic index, load, Stribeck, Coulomb's pressure slope) and 22-23 (the valve
# edges' lap and flow exponent) were appended, so older indices hold.
(P_AREA_P, P_AREA_N, P_STROKE, P_V0P, P_V0N, P_MASS, P_VISC, P_COUL, P_VEPS, P_AMAX, P_ALEAK,
 P_B, P_TAU, P_PS, P_PATM, P_TEMP, P_POLY, P_LOAD, P_LOAD_SLOPE, P_STRIBECK, P_VSTRIBECK, P_COUL_P,
 P_LAP, P_EXPO) = range(24)
N_PARAMS = 24
# Packed plant-fault vector (PlantFaults field order).
F_GAIN, F_LEAK_P, F_LEAK_N, F_LEAK_INT, F_SUPPLY_DROP, F_FRICTION = range(6)


@dataclass
class PlantFaults:
    """Faults of the plant itself, as modifiers of the healthy model.

    Sensor faults act on the measurements, and null shift / stuck spool on the spool
    command; both live in the simulator, not here.
    """

    valve_gain: float = 1.0  # factor on the metering edges' area (gain loss 30 % -> 0.7)
    leak_p_area_m2: float = 0.0  # chamber p to atmosphere
    leak_n_area_m2: float = 0.0  # chamber n to atmosphere
    leak_internal_area_m2: float = 0.0  # across the piston seal, p <-> n
    supply_drop_Pa: float = 0.0
    friction_factor: float = 1.0

    def vector(self) -> np.ndarray:
        return np.array(astuple(self), dtype=float)


HEALTHY = PlantFaults()


@njit(cache=True)
def chamber_flows(pp, pn, s, P, F):
    """Net mass flow into chambers p and n (kg/s): eq. (1) on each of the seven paths."""
    a_sp, a_pe, a_sn, a_ne = edge_areas(s, P[P_AMAX], P[P_ALEAK], P[P_LAP], P[P_EXPO])
    g, T, b, pa = F[F_GAIN], P[P_TEMP], P[P_B], P[P_PATM]
    ps = P[P_PS] - F[F_SUPPLY_DROP]
    m_int = orifice(F[F_LEAK_INT], pp, pn, T, b)[0]  # leaks: sharp-edged holes, the valve's b
    m_p = orifice(g * a_sp, ps, pp, T, b)[0] - orifice(g * a_pe, pp, pa, T, b)[0] - orifice(F[F_LEAK_P], pp, pa, T, b)[0] - m_int
    m_n = orifice(g * a_sn, ps, pn, T, b)[0] - orifice(g * a_ne, pn, pa, T, b)[0] - orifice(F[F_LEAK_N], pn, pa, T, b)[0] + m_int
    return m_p, m_n


@njit(cache=True, inline="always")
def stribeck_level(v, P):
    """The friction level that the tanh switches: F_c + F_s exp(-(v / v_s)^2), and its slope in v.

    F_s = 0 (the default) skips the exponential: the plain Coulomb law, to the bit."""
    fs = P[P_STRIBECK]
    if fs == 0.0:
        return P[P_COUL], 0.0
    r = v / P[P_VSTRIBECK]
    es = math.exp(-r * r)  # Stribeck curve: the breakaway decays with speed
    return P[P_COUL] + fs * es, -2.0 * fs * es * r / P[P_VSTRIBECK]  # d/dv of F_s exp(-(v/v_s)^2)


@njit(cache=True, inline="always")
def friction_level(pp, pn, v, P):
    """F_c + k_p (P_p + P_n - 2 P_atm) + F_s exp(-(v / v_s)^2): the level the tanh switches, and
    its slope in v (the pressure part's slope in either pressure is k_p)."""
    level, dlevel = stribeck_level(v, P)
    kp = P[P_COUL_P]
    if kp != 0.0:  # 0 (the default) adds nothing, to the bit
        level += kp * (pp + pn - 2.0 * P[P_PATM])  # seals pressed by both chambers' gauge pressure
    return level, dlevel


@njit(cache=True, inline="always")
def load_force(x, P):
    """External force on the rod (N, positive extending): F_L + k_L x."""
    return P[P_LOAD] + P[P_LOAD_SLOPE] * x


@njit(cache=True)
def raw_acceleration(pp, pn, x, v, P, F):
    """Eq. (12) with the load and Stribeck friction solved for x_ddot, before the end stops."""
    force = pp * P[P_AREA_P] - pn * P[P_AREA_N] - P[P_PATM] * (P[P_AREA_P] - P[P_AREA_N])  # pneumatic
    level, _ = friction_level(pp, pn, v, P)
    friction = F[F_FRICTION] * (P[P_VISC] * v + level * math.tanh(v / P[P_VEPS]))
    return (force + load_force(x, P) - friction) / P[P_MASS]


@njit(cache=True)
def derivatives(y, s_cmd, frozen, P, F, out):
    """d(state)/dt into ``out`` for state ``y`` = [P_p, P_n, x, x_dot, s]."""
    pp, pn, x, v, s = y[0], y[1], y[2], y[3], y[4]
    # In contact with an end stop the stop takes any motion into it, inside a Runge-Kutta
    # step too: otherwise the stages see a virtual motion into the stop whose volume change
    # (n P A v / V) biases the held chamber pressures by tens of kPa.
    at_stop = (x >= P[P_STROKE] and v >= 0.0) or (x <= 0.0 and v <= 0.0)
    if at_stop:
        v = 0.0
    vp = P[P_V0P] + P[P_AREA_P] * x
    vn = P[P_V0N] + P[P_AREA_N] * (P[P_STROKE] - x)
    m_p, m_n = chamber_flows(pp, pn, s, P, F)
    poly = P[P_POLY]  # polytropic n in place of gamma
    grt = poly * R_AIR_J_PER_KG_K * P[P_TEMP]
    out[0] = grt / vp * m_p - poly * pp * P[P_AREA_P] * v / vp  # eq. (10)
    out[1] = grt / vn * m_n + poly * pn * P[P_AREA_N] * v / vn  # eq. (11), dV_n/dt = -A_n x_dot
    out[2] = v
    a = raw_acceleration(pp, pn, x, v, P, F)  # eq. (12)
    if at_stop:  # held there unless the net force pulls the piston away
        a = min(a, 0.0) if x > 0.0 else max(a, 0.0)
    out[3] = a
    out[4] = 0.0 if frozen else (s_cmd - s) / P[P_TAU]


@njit(cache=True)
def end_stops(y, P):
    """Hard end stops: a piston driven past 0 or L stops there. Pressures stay positive."""
    if y[2] <= 0.0:
        y[2] = 0.0
        y[3] = max(y[3], 0.0)
    elif y[2] >= P[P_STROKE]:
        y[2] = P[P_STROKE]
        y[3] = min(y[3], 0.0)
    y[0] = max(y[0], 1.0)
    y[1] = max(y[1], 1.0)


@njit(cache=True)
def rk4_step(y, s_cmd, frozen, dt, P, F, work):
    """One classical Runge-Kutta step of ``y`` in place, then the end stops. ``work`` is (5, 5) scratch."""
    k1, k2, k3, k4, tmp = work[0], work[1], work[2], work[3], work[4]
    derivatives(y, s_cmd, frozen, P, F, k1)
    for i in range(5):
        tmp[i] = y[i] + 0.5 * dt * k1[i]
    derivatives(tmp, s_cmd, frozen, P, F, k2)
    for i in range(5):
        tmp[i] = y[i] + 0.5 * dt * k2[i]
    derivatives(tmp, s_cmd, frozen, P, F, k3)
    for i in range(5):
        tmp[i] = y[i] + dt * k3[i]
    derivatives(tmp, s_cmd, frozen, P, F, k4)
    for i in range(5):
        y[i] += dt / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
    end_stops(y, P)


@njit(cache=True)
def measured_acceleration(y, P, F):
    """Acceleration as an accelerometer on the rod sees it: zero while held against a stop."""
    a = raw_acceleration(y[0], y[1], y[2], y[3], P, F)
    if y[2] <= 0.0 and a < 0.0 and y[3] <= 0.0:
        return 0.0
    if y[2] >= P[P_STROKE] and a > 0.0 and y[3] >= 0.0:
        return 0.0
    return a


@njit(cache=True)
def integrate_open_loop(y0, s_cmd, dt, substeps, P, F_seq, frozen_seq):
    """States at each sample for a given spool-command sequence (used by `validate`).

    ``F_seq`` is (n, 6) plant faults per sample, ``frozen_seq`` (n,) stuck-spool flags.
    Returns (n, 5) states and (n,) accelerations; row k is the state at sample k.
    """
    n = s_cmd.shape[0]
    out = np.empty((n, 5))
    acc = np.empty(n)
    y = y0.copy()
    work = np.empty((5, 5))
    h = dt / substeps
    for k in range(n):
        out[k] = y
        acc[k] = measured_acceleration(y, P, F_seq[k])
        for _ in range(substeps):
            rk4_step(y, s_cmd[k], frozen_seq[k], h, P, F_seq[k], work)
    return out, acc


class ActuatorModel:
    """One rig's constants, packed for the kernels, with array-friendly wrappers."""

    def __init__(self, rig: Rig):
        c, ld, vl, sp = rig.cylinder, rig.load, rig.valve, rig.supply
        self.rig = rig
        self.area_p, self.area_n, self.stroke = c.area_p_m2, c.area_n_m2, c.stroke_m
        self.v0_p, self.v0_n = c.dead_volume_p_m3, c.dead_volume_n_m3
        self.mass, self.viscous, self.coulomb = ld.moving_mass_kg, ld.viscous_friction_N_s_per_m, ld.coulomb_friction_N
        self.v_eps = ld.coulomb_smoothing_m_per_s
        self.stribeck, self.v_stribeck = ld.stribeck_friction_N, ld.stribeck_velocity_m_per_s
        self.load, self.load_slope = ld.load_force_N, ld.load_force_slope_N_per_m
        self.coulomb_p = ld.coulomb_pressure_slope_N_per_Pa
        self.poly = c.polytropic_index
        self.grt = self.poly * R_AIR_J_PER_KG_K * sp.temperature_K  # n R T of eq. (10)-(11)
        self.max_area, self.leak_area = vl.max_orifice_area_m2, vl.null_leak_area_m2
        self.lap, self.flow_exponent = vl.lap, vl.flow_exponent  # the edges' characteristic (valve.edge_opening)
        self.b, self.tau = vl.critical_pressure_ratio, vl.spool_time_constant_s
        self.null_v, self.half_range_v = vl.null_V, vl.half_range_V
        self.command_min_v, self.command_max_v = vl.command_min_V, vl.command_max_V
        self.p_supply, self.p_atm, self.temp = sp.supply_pressure_Pa, sp.atmosphere_Pa, sp.temperature_K
        self.rt = R_AIR_J_PER_KG_K * sp.temperature_K
        self.params = np.array([
            self.area_p, self.area_n, self.stroke, self.v0_p, self.v0_n, self.mass, self.viscous,
            self.coulomb, self.v_eps, self.max_area, self.leak_area, self.b, self.tau,
            self.p_supply, self.p_atm, self.temp, self.poly, self.load, self.load_slope, self.stribeck,
            self.v_stribeck, self.coulomb_p, self.lap, self.flow_exponent,
        ])

    def volumes(self, x):
        """Chamber volumes (V_p, V_n) at position x, dead volumes included."""
        return self.v0_p + self.area_p * x, self.v0_n + self.area_n * (self.stroke - x)

    def piston_force(self, pp, pn):
        """Net pneumatic force on the piston (N), positive extending."""
        return pp * self.area_p - pn * self.area_n - self.p_atm * (self.area_p - self.area_n)

    def friction(self, v, factor=1.0, pp=None, pn=None):
        """Viscous, Coulomb and Stribeck friction (N) at velocity v, eq. (12); with the chamber
        pressures (pp, pn, Pa abs) the Coulomb level's growth with pressure too."""
        v = np.asarray(v, float)
        level = self.coulomb + self.stribeck * np.exp(-((v / self.v_stribeck) ** 2))
        if pp is not None and pn is not None:
            level = level + self.coulomb_p * (np.asarray(pp, float) + np.asarray(pn, float) - 2.0 * self.p_atm)
        return factor * (self.viscous * v + level * np.tanh(v / self.v_eps))

    def external_force(self, x):
        """The load on the rod (N, positive extending) at position x: F_L + k_L x."""
        return self.load + self.load_slope * np.asarray(x, float)

    def opening_command(self, command_v, null_shift_v=0.0):
        """Spool opening the valve electronics ask for at ``command_v`` (the input of eq. 15)."""
        return np.clip((np.asarray(command_v, float) - self.null_v - null_shift_v) / self.half_range_v, -1.0, 1.0)

    def derivatives(self, state, opening_cmd, faults: PlantFaults = HEALTHY, spool_frozen=False):
        """d(state)/dt of one state vector [P_p, P_n, x, x_dot, s]."""
        out = np.empty(5)
        derivatives(np.asarray(state, float), float(opening_cmd), bool(spool_frozen), self.params, faults.vector(), out)
        return out

    def flows(self, pp, pn, opening, faults: PlantFaults = HEALTHY):
        return chamber_flows(float(pp), float(pn), float(opening), self.params, faults.vector())

    def equilibrium_pressures(self, opening: float = 0.0):
        """Chamber pressures with the piston at rest and the spool held at ``opening``
        (each chamber's net flow zero): with the valve centred, where the underlap settles them."""
        from scipy.optimize import brentq

        def net(p, idx):
            return self.flows(p, p, opening)[idx]

        lo, hi = self.p_atm * 1.0001, self.p_supply * 0.9999
        out = []
        for idx in (0, 1):
            out.append(brentq(net, lo, hi, args=(idx,)) if net(lo, idx) * net(hi, idx) < 0 else self.p_atm)
        return tuple(out)

    def substeps(self, dt: float) -> int:
        """Integrator substeps per sample, keeping RK4 well inside its stability region.

        The stiffest modes are the spool lag (1/tau), Coulomb friction's smoothing
        ((F_c + F_s) / (v_eps M)) and a small chamber behind the laminar orifice region.
        """
        h = min(self.tau / 2.0, self.v_eps * self.mass / max(self.coulomb + self.stribeck, 1e-9) / 2.0, 5e-4)
        return max(1, int(math.ceil(dt / h - 1e-9)))
