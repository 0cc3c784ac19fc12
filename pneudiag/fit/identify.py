"""Identify a rig's unknown parameters from healthy logs (`pneudiag fit`).

Equation-error identification on the model of eq. (1)-(12), one equation at a time, each
written so that the parameters enter as simply as possible and the noisy measured
quantity stands on one side only.

Force balance, eq. (12) with the load and Stribeck friction, linear in (M, b, F_c, F_L, k_L, F_s)
given measured pressures, velocity and acceleration, and the Stribeck velocity v_s:
    A_p P_p - A_n P_n - P_atm (A_p - A_n) = M x_ddot + b x_dot + F_c tanh(x_dot / v_eps)
                                            + F_s exp(-(x_dot/v_s)^2) tanh(x_dot / v_eps) - F_L - k_L x
  The load F_L is a constant offset of the balance: it separates from Coulomb friction (odd in
  the velocity) given motion both ways, from the mass given accelerations of both signs. v_s by
  variable projection (fit.friction.fit_regression: the residual profiled over v_s). A load or
  slope whose estimate is not distinguishable from zero is refused and kept (0 by default);
  F_s is refused with a note where the motion used (faster than 3 v_eps) is too fast to show it.
  x_ddot from the accelerometer (else the SG second derivative of position), x_dot the SG
  derivative of position, every term through the same SG filter. Only samples in motion
  over a whole filter window (|x_dot| > 3 v_eps, and well above the velocity's noise) are
  used: at rest the Coulomb term is a stiction band, an inequality. Linear least squares
  with the errors-in-variables correction: the regressors' own noise variance (known from
  the signals' noise levels) is taken off the normal equations, else b and M come out a
  few % low.

Chamber mass balances, eq. (10)-(11), solved for the pressure rate (the measured quantity):
    dP_p/dt = g R T m_dot_p / V_p - g P_p A_p x_dot / V_p,   V_p = V_p0 + A_p x
    dP_n/dt = g R T m_dot_n / V_n + g P_n A_n x_dot / V_n,   V_n = V_n0 + A_n (L - x)
  with m_dot from eq. (1) on the valve's four metering edges (model.valve.edge_areas):
    m_dot_p = A_max [s+ q(P_s->P_p) - s- q(P_p->P_atm)] + A_leak [q(P_s->P_p) - q(P_p->P_atm)]
  (q: eq. 1 per unit area, s+/- the edges' openings e(+-s)^k with e(s) = max((s - lap)/(1 - lap), 0),
  model.valve.edge_opening -- for lap 0, k 1 the positive and negative parts of the spool
  opening s; mirrored for chamber n), g the polytropic index n (in place of gamma) and q at the
  valve's ISO 6358 critical ratio b. Linear in (A_max, A_leak), nonlinear in (V_p0, V_n0), in the
  null, the lap and the flow exponent k (through s+/-) and in b (through q); the whole predicted
  rate is proportional to n, which is separate from the areas through the motion term
  n P A x_dot / V. The velocity's noise in that term biases n low as it biases the dead volumes
  high: both are corrected (noise_bias). Start, staged: variable projection over the null, a grid
  search with (A_max, A_leak) by linear least squares at each point (the linear edge); then over a
  (lap, k) grid at that null, and the null's fine grid again at the best (lap, k): the null moves
  both edges' opening points the same way, the lap moves them apart, so they separate, but a
  joint descent from (0, 1) can stall in the valley lap and A_leak make near the null (an
  underlap passes flow at the null as the clearance leak does). Then nonlinear least squares
  (``scipy.optimize.least_squares``, analytic Jacobian, the null, lap and k by central
  difference) over all of them. Points that matter, each measured on simulated logs:
  - The flow term is a nonlinear function of pressure, position and spool opening; it is
    evaluated at the sampled values and then smoothed, like the SG derivative it is
    compared with. Evaluating it at smoothed values filters twice (-3 % on the dead
    volumes, +13 % on the leak, on a noise-free closed-loop log).
  - Writing the balance the other way round, V dP/dt (...) = m_dot, puts the noisy pressure
    derivative into a regressor times the whole chamber volume, which biases the dead
    volume by about -A x: negative dead volumes on open-loop logs.
  - The velocity's noise sits in the motion term and in the dead volume's Jacobian
    column alike; bias-compensated least squares (J' r = E[J' r], _MassBalance.noise_bias)
    removes the +10..+22 % it otherwise puts on the dead volumes of open-loop logs.
  - The spool lags its command by tau (the rig's spool_time_constant_s, held): the opening
    is the command through that first-order lag, sampled as a real-time target holds it.
  - Samples within 0.5 mm of an end stop, with the command on a rail of its range, near a
    NaN or a recording gap, and every sample whose filter window sees one, are left out.

Standard errors: the least-squares Jacobian with a batch-means (HAC) estimate of the
residuals' covariance, which holds for correlated and unequal residuals. They reflect
the noise, not model error: on simulated logs the errors are mostly within 2 standard
errors; the underlap leak is the weakest parameter. A parameter is refused
(``identified=False``, the start value kept, the reason said) when the logs do not excite
it: too few samples of the kind it needs (motion for friction and mass, the valve off its
null for the gain, lap and exponent), a relative standard error above 30 %, a null standard
error above 0.05 V, a lap's above 0.01 (of the half-stroke), an exponent's above 0.1, or a fit
that ran into a bound. Refused parameters are then held at their start
values and the rest fitted again, so the written rig is one consistent fit.

Sensor resolution: each channel's ADC step, read off the lattice its readings lie on
(fit.signals.quantisation_step); the filter's measurement variance is noise^2 + step^2 / 12.
Sensor noise: the robust spread of each signal's high-frequency residual, that quantisation
taken off (fit.signals).

How well the model holds: per equation, R^2 (= VAF as a fraction) of the measured quantity
(net pneumatic force, each chamber's pressure rate) and the operating regions where it fits
worst: quantile bins of velocity, position and acceleration (force balance), spool opening,
pressure ratio P / P_s, position and velocity (mass balances), worst bin first
(fit.friction.worst_regions). A bin worse than WORST_REGION_NOTE x the equation's rms gets a
note. Into FitResult.quality, the printed output and the rig file's [fit] table.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares

from ..errors import EXIT_INPUT_ERROR, PneudiagError, UsageError
from ..logdata import ActuatorLog
from ..model.actuator import ActuatorModel
from ..model.params import GAMMA_AIR, R_AIR_J_PER_KG_K, Rig
from ..model.valve import P_CRIT
from ..model.valve import edge_opening_array, orifice_flow
from .friction import fit_regression, r2, stribeck_column, worst_regions
from .signals import END_STOP_MARGIN_M, Smoother, dilate, noise_std, odd_window, quantisation_step, spool_opening

# --- the parameters -------------------------------------------------------------------------

FORCE_KEYS = ("load.moving_mass_kg", "load.viscous_friction_N_s_per_m", "load.coulomb_friction_N",
              "load.load_force_N", "load.load_force_slope_N_per_m", "load.stribeck_friction_N",
              "load.stribeck_velocity_m_per_s", "load.coulomb_pressure_slope_N_per_Pa")
# Identified only when asked for (``only``), with why. Coulomb's growth with pressure: in a
# double-acting cylinder the chambers' summed gauge pressure changes little in motion, so
# k_p (P_p + P_n - 2 P_atm) is nearly collinear with F_c; on simulated logs of a rig with
# k_p = 0.6 N/bar three seeds gave -32, -14 and +18 % (F_c +11, +5, -6 %), far outside the
# standard errors, which do not see the valley. A single-chamber friction test pins it well
# (tests/test_friction_realdata.py).
ON_REQUEST = {"load.coulomb_pressure_slope_N_per_Pa": (
    "nearly collinear with Coulomb friction in a double-acting cylinder; estimates spread by ~30 %")}
# Keys solved linearly -> their column of _Force.regressors (F_s and v_s are handled apart).
LINEAR_FORCE_COLUMNS = {0: 0, 1: 1, 2: 2, 3: 3, 4: 4, 7: 5}
SIGNED_KEYS = ("load.load_force_N", "load.load_force_slope_N_per_m")  # may be negative or zero
MASS_KEYS = ("cylinder.dead_volume_p_m3", "cylinder.dead_volume_n_m3", "valve.max_orifice_area_m2",
             "valve.null_leak_area_m2", "valve.null_V", "valve.critical_pressure_ratio", "cylinder.polytropic_index",
             "valve.lap", "valve.flow_exponent")
NOISE_KEYS = ("sensors.position_noise_m", "sensors.pressure_noise_Pa", "sensors.acceleration_noise_m_per_s2")
RESOLUTION_KEYS = ("sensors.position_resolution_m", "sensors.pressure_resolution_Pa",
                   "sensors.acceleration_resolution_m_per_s2")
SUPPLY_KEY = "supply.supply_pressure_Pa"
NOT_REQUESTED = "not requested"
GAIN_KEY = "valve.gain_kg_per_s_per_V"  # K of eq. (15): derived from max_orifice_area_m2, not a rig field
IDENTIFIABLE = MASS_KEYS[2:4] + MASS_KEYS[4:] + FORCE_KEYS + MASS_KEYS[:2] + RESOLUTION_KEYS + NOISE_KEYS + (SUPPLY_KEY,)
# Derived rows of the result (not rig fields of their own): the ISO 6358 sonic conductance.
CONDUCTANCE_KEY = "valve.sonic_conductance_m3_per_s_Pa"
UNITS = {
    "valve.max_orifice_area_m2": "m^2", GAIN_KEY: "kg/s/V", "valve.null_V": "V", "valve.null_leak_area_m2": "m^2",
    "load.moving_mass_kg": "kg", "load.viscous_friction_N_s_per_m": "N s/m", "load.coulomb_friction_N": "N",
    "load.load_force_N": "N", "load.load_force_slope_N_per_m": "N/m", "load.stribeck_friction_N": "N",
    "load.stribeck_velocity_m_per_s": "m/s", "valve.critical_pressure_ratio": "1", "cylinder.polytropic_index": "1",
    "load.coulomb_pressure_slope_N_per_Pa": "N/Pa", "valve.lap": "1", "valve.flow_exponent": "1",
    CONDUCTANCE_KEY: "m^3/(s Pa)",
    "cylinder.dead_volume_p_m3": "m^3", "cylinder.dead_volume_n_m3": "m^3",
    "sensors.position_noise_m": "m", "sensors.pressure_noise_Pa": "Pa", "sensors.acceleration_noise_m_per_s2": "m/s^2",
    "sensors.position_resolution_m": "m", "sensors.pressure_resolution_Pa": "Pa",
    "sensors.acceleration_resolution_m_per_s2": "m/s^2",
    SUPPLY_KEY: "Pa",
}

# --- settings (see the module docstring) ---------------------------------------------------

FORCE_WINDOW_S = 0.031  # SG window of the force balance with an accelerometer
FORCE_WINDOW_NO_ACC_S = 0.051  # ... and without one (x_ddot from position needs more smoothing)
MASS_WINDOW_S = 0.031  # SG window of the chamber equations
MASS_DECIMATE = 3  # every 3rd usable sample of the chamber equations (see _MassBalance)
SG_ORDER = 3
SG_ORDER_NO_ACC = 5
MOTION_V_EPS = 3.0  # force-balance samples need |x_dot| > 3 v_eps (tanh > 0.995) ...
MOTION_NOISE = 5.0  # ... and > 5 standard deviations of the velocity estimate's noise
MIN_SAMPLES_S = 0.5  # an equation needs at least this much usable data ...
MIN_SAMPLES = 200  # ... and at least this many samples
VALVE_ACTIVE_OPENING = 0.05  # the valve counts as off its null beyond 5 % of its opening
VALVE_ACTIVE_SHARE = 0.02  # and the gain needs 2 % of the samples there
RAIL_TOLERANCE_V = 1e-3
NULL_SEARCH_V = 1.0  # the null is searched within +-1 V of the start rig's
NULL_GRID_V = 0.02  # the fine grid; the coarse one is 5 times wider
MAX_REL_STDERR = 0.30
MAX_NULL_STDERR_V = 0.05
MAX_B_STDERR = 0.05  # the valve's critical ratio b (absolute)
MAX_POLY_STDERR = 0.05  # the polytropic index (absolute)
POLY_RANGE = (1.0, GAMMA_AIR)  # isothermal .. adiabatic (the rig file's limits)
POLY_FIT_RANGE = (0.8, 1.7)  # the fit's bounds: wider, so that a limit is not a bound
MAX_LAP_STDERR = 0.01  # the edges' lap (absolute, a fraction of the half-stroke: 1 %)
MAX_EXPONENT_STDERR = 0.1  # the edges' flow exponent (absolute)
LAP_FIT_RANGE = (-0.3, 0.3)  # inside the rig file's (-0.5, 0.5)
EXPONENT_RANGE = (1.0, 3.0)  # the rig file's limits
EXPONENT_FIT_RANGE = (0.8, 3.2)  # the fit's bounds: wider, so that k = 1 (a linear valve) is not a bound
# The (lap, k) grid of the start (variable projection, _MassBalance.edge_start): a few % of lap
# either way, k from linear to the steep end of real spools; then a finer lap grid at the best k.
LAP_GRID = tuple(np.round(np.arange(-0.08, 0.1001, 0.02), 4))
EXPONENT_GRID = (1.0, 1.2, 1.4, 1.7, 2.0)
LAP_FINE_STEP = 0.005
POOR_R2 = 0.5
WORST_REGION_NOTE = 1.35  # a region whose rms residual is 1.35 x the equation's overall gets a note
# (a good fit's worst quantile bin: 1.05-1.2 x on simulated logs; b and n held wrong: 1.42 x)  # an equation that explains less than this gets a note
HAC_BLOCK_WINDOWS = 8  # batch-means blocks of 8 filter windows
EDGE_STEPS = {7: 2e-3, 8: 1e-2}  # central-difference steps of the lap and the flow exponent
# Mass-balance parameters (MASS_KEYS index) refused on an absolute standard error: (limit, its unit's words).
_ABS_STDERR = {5: (MAX_B_STDERR, ""), 6: (MAX_POLY_STDERR, ""), 7: (MAX_LAP_STDERR, " of the half-stroke"),
               8: (MAX_EXPONENT_STDERR, "")}
# ... and with physical limits: an estimate more than 2 standard errors outside is refused with why,
# one within them is set to the limit.
_LIMITS = {6: (POLY_RANGE, " (isothermal..adiabatic): the mass balance lacks something (heat transfer, a held "
                           "volume or the supply)"),
           8: (EXPONENT_RANGE, ": the valve's flow over its opening does not follow the edge law")}


class ExcitationError(PneudiagError):
    """A log from which none of the requested parameters can be identified.

    Exit code 3 (CONTRACT §4: an input that could not be analysed), as for an unreadable
    log: the data, not the user's arguments, is what is wrong. ``pneudiag fit`` reports
    such a log in one line and fits from the others; with none left it exits 2.
    """

    exit_code = EXIT_INPUT_ERROR

    def __init__(self, log: str, parameters: list[str], problem: str):
        self.log, self.parameters, self.problem = log, list(parameters), problem
        super().__init__(f"{log}: {problem}")


@dataclass
class ParameterFit:
    key: str  # "section.field" of the rig, e.g. "valve.max_orifice_area_m2"
    unit: str
    start: float
    value: float  # the fitted value if identified, else the start value
    stderr: float | None
    identified: bool
    reason: str  # how it was determined, or why it was refused


@dataclass
class FitResult:
    rig: Rig
    parameters: list[ParameterFit]
    logs_used: list[str]
    notes: list[str]
    quality: dict
    rejected: list[tuple[str, str]] = field(default_factory=list)  # (log, one-line reason) of logs left out

    def parameter(self, key: str) -> ParameterFit:
        for p in self.parameters:
            if p.key == key:
                return p
        raise KeyError(key)


def rig_value(rig: Rig, key: str) -> float:
    section, name = key.split(".", 1)
    return float(getattr(getattr(rig, section), name))


def with_values(rig: Rig, values: dict[str, float]) -> Rig:
    """``rig`` with ``{"section.field": value}`` replaced."""
    by_section: dict[str, dict[str, float]] = {}
    for key, value in values.items():
        section, name = key.split(".", 1)
        by_section.setdefault(section, {})[name] = float(value)
    return rig.with_(**{s: dataclasses.replace(getattr(rig, s), **kv) for s, kv in by_section.items()})


# --- per-log preparation --------------------------------------------------------------------


@dataclass
class _Force:
    target: np.ndarray  # net pneumatic force (N), smoothed
    regressors: np.ndarray  # (n, 6): x_ddot, x_dot, smoothed tanh(x_dot / v_eps), -1 (load), -x (its slope),
    #                        smoothed (P_p + P_n - 2 P_atm) tanh(x_dot / v_eps) (Coulomb's growth with pressure)
    rows: np.ndarray  # usable samples
    window: int
    noise_var: np.ndarray  # (6,) variance of each regressor's noise per sample (errors in variables)
    v: np.ndarray  # SG velocity (before smoothing again), for the Stribeck column
    smoother: Smoother
    v_eps: float

    def stribeck(self, v_s: float) -> np.ndarray:
        """The Stribeck column at the usable rows, smoothed like the Coulomb column."""
        return self.smoother(stribeck_column(self.v, self.v_eps, v_s))[self.rows]


@dataclass
class _Chamber:
    name: str  # "p" or "n"
    rate: np.ndarray  # measured dP/dt (Pa/s), SG derivative
    pressure: np.ndarray  # smoothed
    q_in: np.ndarray  # eq. (1) per unit area at the sampled pressures: supply -> chamber (start rig's b)
    q_out: np.ndarray  # chamber -> exhaust
    rows: np.ndarray
    p_sampled: np.ndarray  # the sampled pressure (NaN filled), for q at another critical ratio b
    supply: np.ndarray | float  # the supply pressure (logged, or the rig's)

    def flows(self, b: float, b0: float, p_atm: float, temp: float) -> tuple[np.ndarray, np.ndarray]:
        """q_in, q_out (eq. 1 per unit area) with the valve's critical ratio b (ISO 6358)."""
        if b == b0:
            return self.q_in, self.q_out
        return (orifice_flow(1.0, self.supply, self.p_sampled, temp, b),
                orifice_flow(1.0, self.p_sampled, p_atm, temp, b))


@dataclass
class _Mass:
    dt: float
    smoother: Smoother
    command: np.ndarray
    x_raw: np.ndarray  # sampled position (for the flow term, smoothed after the nonlinearity)
    x: np.ndarray  # smoothed
    v: np.ndarray  # SG derivative
    velocity_noise_var: float  # variance of v's noise (from the position noise), for the EIV correction
    chambers: list[_Chamber]


@dataclass
class _Log:
    name: str
    n: int
    dt: float
    force: _Force | None
    mass: _Mass | None
    excited: dict[str, str]  # what this log excites -> a note
    dull: dict[str, str]  # what it does not excite -> why


def _finite(act: ActuatorLog, *channels: str) -> np.ndarray:
    ok = np.ones(act.n_samples, dtype=bool)
    for ch in channels:
        ok &= np.isfinite(act[ch])
    return ok


def _filled(y: np.ndarray, default: float) -> np.ndarray:
    """NaN cells replaced by the last valid value before them (``default`` before the first):
    the spool-lag filter must not carry a NaN forward. The samples are masked anyway."""
    ok = np.isfinite(y)
    if ok.all():
        return y
    idx = np.where(ok, np.arange(len(y)), -1)
    np.maximum.accumulate(idx, out=idx)
    return np.where(idx >= 0, y[np.maximum(idx, 0)], default)


def _total_noise(act: ActuatorLog, channel: str) -> float:
    """Standard deviation of a channel's sample-to-sample noise, quantisation included (0 if unknown)."""
    if not act.has(channel):
        return 0.0
    sd = noise_std(np.asarray(act[channel], float))[0]
    return sd if math.isfinite(sd) else 0.0


def _prepare(name: str, act: ActuatorLog, model: ActuatorModel) -> _Log:
    """Filtered signals, usable samples and what the log excites, for both equations."""
    t = np.asarray(act.time_s, float)
    n = len(t)
    dt = float(np.median(np.diff(t))) if n > 1 else float("nan")
    excited: dict[str, str] = {}
    dull: dict[str, str] = {}
    if not (n > 1 and dt > 0 and math.isfinite(dt)):
        return _Log(name, n, dt, None, None, excited, {"motion": "fewer than two samples", "valve": "fewer than two samples"})
    has = act.has
    need = max(MIN_SAMPLES, int(MIN_SAMPLES_S / dt))
    # The filters assume a fixed rate: the samples either side of a recording gap are bad.
    gap = np.zeros(n, dtype=bool)
    jumps = np.flatnonzero(np.diff(t) > 1.5 * dt)
    gap[jumps] = gap[jumps + 1] = True
    sx = _total_noise(act, "position")
    force = mass = None
    if has("position"):
        x = np.asarray(act["position"], float)
        interior = (x > END_STOP_MARGIN_M) & (x < model.stroke - END_STOP_MARGIN_M) & ~gap
        x_filled = _filled(x, 0.0)

    # Force balance, eq. (12).
    if has("position") and has("pressure_p") and has("pressure_n"):
        with_acc = has("acceleration")
        w = odd_window(FORCE_WINDOW_S if with_acc else FORCE_WINDOW_NO_ACC_S, dt)
        sm = Smoother(w, SG_ORDER if with_acc else SG_ORDER_NO_ACC, dt)
        v = sm(x, 1)
        acc = sm(act["acceleration"]) if with_acc else sm(x, 2)
        coul = sm(np.tanh(v / model.v_eps))
        target = sm(model.piston_force(act["pressure_p"], act["pressure_n"]))
        chans = ("position", "pressure_p", "pressure_n") + (("acceleration",) if with_acc else ())
        ok = ~sm.invalid(~(_finite(act, *chans) & interior))
        v_min = max(MOTION_V_EPS * model.v_eps, MOTION_NOISE * sx * sm.noise_gain(1))
        # In motion over the whole filter window, so that the smoothed tanh is the tanh of the smoothed velocity.
        rows = ok & ~dilate(np.abs(v) <= v_min, w)
        # The regressors' own noise (position noise through the derivative filters, the
        # accelerometer's through the smoother) would bias M and b towards zero by
        # var(noise) / var(regressor): a few % for b at slow speeds. Its variance follows
        # from the signals' noise levels and is taken off the normal equations (_fit_force).
        var_acc = (_total_noise(act, "acceleration") * sm.noise_gain(0)) ** 2 if with_acc else (sx * sm.noise_gain(2)) ** 2
        sp = _total_noise(act, "pressure_p") ** 2 + _total_noise(act, "pressure_n") ** 2
        noise_var = np.array([var_acc, (sx * sm.noise_gain(1)) ** 2, 0.0, 0.0, (sx * sm.noise_gain(0)) ** 2,
                              sp * sm.noise_gain(0) ** 2])
        # eq. (12) with the load: pneumatic force = M x_ddot + friction - (F_L + k_L x)
        load_cols = np.column_stack([-np.ones(n), -sm(x)])
        gauge_sum = np.asarray(act["pressure_p"], float) + np.asarray(act["pressure_n"], float) - 2.0 * model.p_atm
        coul_p = sm(gauge_sum * np.tanh(v / model.v_eps))  # the Coulomb level's pressure part, smoothed likewise
        force = _Force(target, np.column_stack([acc, v, coul, load_cols, coul_p]), rows, w, noise_var, v, sm,
                       model.v_eps)
        moving = int(rows.sum())
        if moving >= need:
            excited["motion"] = f"{moving * dt:.1f} s in motion"
        else:
            span = float(np.nanmax(x) - np.nanmin(x)) if np.isfinite(x).any() else 0.0
            if span < 1e-3:
                dull["motion"] = f"the piston does not move (position range {span * 1e3:.2f} mm)"
            else:
                dull["motion"] = (f"the piston hardly moves (range {span * 1e3:.1f} mm, {moving * dt:.2f} s faster than "
                                  f"{v_min * 1e3:.0f} mm/s away from the end stops; {need * dt:.1f} s needed)")
    else:
        missing = [c for c in ("position", "pressure_p", "pressure_n") if not has(c)]
        dull["motion"] = f"no {' or '.join(missing)} channel"

    # Chamber mass balances, eq. (10)-(11).
    present = [c for c in ("p", "n") if has(f"pressure_{c}")]
    if has("valve_cmd") and has("position") and present:
        w = odd_window(MASS_WINDOW_S, dt)
        sm = Smoother(w, SG_ORDER, dt)
        u = np.asarray(act["valve_cmd"], float)
        rail = (u <= model.command_min_v + RAIL_TOLERANCE_V) | (u >= model.command_max_v - RAIL_TOLERANCE_V)
        base = _finite(act, "valve_cmd", "position") & interior & ~rail
        if has("supply_pressure"):  # the measured supply, where logged
            base &= np.isfinite(act["supply_pressure"])
            supply = _filled(np.asarray(act["supply_pressure"], float), model.p_supply)
        else:
            supply = model.p_supply
        chambers = []
        rate_rms = 0.0
        for c in present:
            p_raw = np.asarray(act[f"pressure_{c}"], float)
            p_filled = _filled(p_raw, model.p_atm)
            rows = ~sm.invalid(~(base & np.isfinite(p_raw)))
            rate = sm(p_raw, 1)
            q_in = orifice_flow(1.0, supply, p_filled, model.temp, model.b)  # eq. (1), supply -> chamber
            q_out = orifice_flow(1.0, p_filled, model.p_atm, model.temp, model.b)  # chamber -> exhaust
            chambers.append(_Chamber(c, rate, sm(p_raw), q_in, q_out, rows, p_filled, supply))
            if rows.any():
                rate_rms = max(rate_rms, float(np.sqrt(np.mean(rate[rows] ** 2))))
        u_ok = u[np.isfinite(u)]
        spread = float(np.percentile(u_ok, 99) - np.percentile(u_ok, 1)) if len(u_ok) else 0.0
        sigma_rate = max(_total_noise(act, f"pressure_{c}") for c in present) * sm.noise_gain(1)
        usable = max(int(ch.rows.sum()) for ch in chambers)
        if usable < need:
            dull["valve"] = f"only {usable * dt:.2f} s away from the end stops and the command's rails"
        elif spread < VALVE_ACTIVE_OPENING * model.half_range_v and rate_rms < 5 * sigma_rate:
            dull["valve"] = (f"the valve command stays at {np.median(u_ok):.3f} V (spread {spread * 1e3:.0f} mV) "
                             "and the chamber pressures are steady")
        else:
            excited["valve"] = f"{usable * dt:.1f} s of chamber flow data"
        var_v = (sx * sm.noise_gain(1)) ** 2
        mass = _Mass(dt, sm, _filled(u, model.null_v), x_filled, sm(x), sm(x, 1), var_v, chambers)
    else:
        missing = [c for c in ("valve_cmd", "position") if not has(c)] + ([] if present else ["pressure_p/pressure_n"])
        dull["valve"] = f"no {' or '.join(missing)} channel"
    return _Log(name, n, dt, force, mass, excited, dull)


# --- statistics -----------------------------------------------------------------------------


def _sandwich(J: np.ndarray, e: np.ndarray, block_ids: np.ndarray) -> np.ndarray:
    """Covariance of least-squares parameters with correlated residuals (batch means):
    (J'J)^-1 (sum_b G_b G_b') (J'J)^-1, G_b = sum over block b of J_t e_t."""
    if J.shape[1] == 0:
        return np.zeros((0, 0))
    inv = np.linalg.pinv(J.T @ J)
    g = J * e[:, None]
    nb = int(block_ids.max()) + 1 if len(block_ids) else 0
    G = np.column_stack([np.bincount(block_ids, weights=g[:, j], minlength=nb) for j in range(J.shape[1])])
    return inv @ (G.T @ G) @ inv


def _block_ids(lengths: list[int], block: int) -> np.ndarray:
    """Block index of each row, rows stacked segment after segment, blocks of ``block`` rows."""
    ids, offset = [], 0
    for n in lengths:
        b = np.arange(n) // block
        ids.append(b + offset)
        offset += int(b.max()) + 1 if n else 0
    return np.concatenate(ids) if ids else np.zeros(0, dtype=int)


def _r2(y: np.ndarray, e: np.ndarray) -> float:
    var = float(np.var(y))
    return float(1.0 - np.var(e) / var) if var > 0 else float("nan")


# --- force balance, eq. (12) ----------------------------------------------------------------


def _fit_force(logs: list[_Log], start: Rig, free: list[str], out: dict, quality: dict, notes: list[str]) -> None:
    """Eq. (12) with the load and Stribeck friction, by fit.friction.fit_regression:
    pneumatic force = M x_ddot + b x_dot + F_c tanh(x_dot/v_eps) + F_s S(x_dot; v_s) - F_L - k_L x,
    linear in (M, b, F_c, F_L, k_L, F_s); v_s by variable projection. The load F_L is a
    constant offset of the balance: it separates from Coulomb friction (an odd function of
    the velocity) given motion in both directions."""
    usable = [lg for lg in logs if lg.force is not None and "motion" in lg.excited]
    if not free:
        return
    if not usable:
        reasons = "; ".join(f"{lg.name}: {lg.dull.get('motion', 'no force-balance data')}" for lg in logs)
        for key in free:
            out[key] = (None, None, f"not excited: {reasons}")
        return
    theta_start = np.array([rig_value(start, k) for k in FORCE_KEYS])
    X = np.vstack([lg.force.regressors[lg.force.rows] for lg in usable])  # LINEAR_FORCE_COLUMNS
    y = np.concatenate([lg.force.target[lg.force.rows] for lg in usable])
    lengths = [int(lg.force.rows.sum()) for lg in usable]
    noise = sum(n * lg.force.noise_var for n, lg in zip(lengths, usable))  # sum over rows of E[noise^2]
    blocks = _block_ids(lengths, HAC_BLOCK_WINDOWS * usable[0].force.window)
    v_all = np.concatenate([lg.force.v[lg.force.rows] for lg in usable])

    def stribeck(v_s: float) -> np.ndarray:
        return np.concatenate([lg.force.stribeck(v_s) for lg in usable])

    refused: dict[str, str] = {}
    theta = theta_start.copy()
    cov_of: dict[int, float] = {}
    for _ in range(len(FORCE_KEYS) + 1):
        free_now = [i for i, k in enumerate(FORCE_KEYS) if k in free and k not in refused]
        lin = [i for i in free_now if i in LINEAR_FORCE_COLUMNS]
        fs_free, vs_free = 5 in free_now, 6 in free_now and 5 in free_now
        theta = theta_start.copy()
        # Held parameters move to the right-hand side (the Stribeck term at its start values).
        held = [i for i in LINEAR_FORCE_COLUMNS if i not in lin]
        rhs = y - X[:, [LINEAR_FORCE_COLUMNS[i] for i in held]] @ theta_start[held]
        if not fs_free and theta_start[5] != 0.0:
            rhs = rhs - theta_start[5] * stribeck(theta_start[6])
        cols = X[:, [LINEAR_FORCE_COLUMNS[i] for i in lin]]
        col_noise = noise[[LINEAR_FORCE_COLUMNS[i] for i in lin]]
        if fs_free and not vs_free:  # F_s alone: an ordinary column at the held v_s
            cols = np.column_stack([cols, stribeck(theta_start[6])])
            col_noise = np.append(col_noise, 0.0)
        fit = fit_regression(rhs, cols, col_noise, blocks, stribeck if vs_free else None)
        order = lin + ([5] if fs_free else []) + ([6] if vs_free else [])
        newly = {}
        if not fit.solvable and 7 in order:  # the weakest first: Coulomb's pressure part
            newly[FORCE_KEYS[7]] = "not separable from Coulomb friction: " + _force_hint(FORCE_KEYS[7], X, v_all, theta)
        elif not fit.solvable:
            for i in order:
                newly[FORCE_KEYS[i]] = "the regressors are buried in their own noise: " + _force_hint(FORCE_KEYS[i], X, v_all, theta)
        else:
            values = list(fit.theta) + ([fit.v_s] if vs_free else [])
            se_all = fit.stderr()
            cov_of = {}
            for j, i in enumerate(order):
                theta[i] = values[j]
                cov_of[i] = float(se_all[j])
            for i in order:
                key, value, se = FORCE_KEYS[i], theta[i], cov_of[i]
                if key in SIGNED_KEYS:
                    if se > MAX_REL_STDERR * abs(value):
                        newly[key] = (f"{value:.3g} ± {se:.2g} {UNITS[key]}: not distinguishable from "
                                      f"{'zero' if abs(value) < 2 * se else 'its noise'} "
                                      f"(relative standard error > {MAX_REL_STDERR:.0%}): " + _force_hint(key, X, v_all, theta))
                elif i == 6 and fit.v_s_at_edge:
                    newly[key] = (f"the best v_s lies at the edge of the searched range ({value * 1e3:.3g} mm/s): "
                                  + _force_hint(key, X, v_all, theta))
                elif value <= 0:
                    newly[key] = f"came out {value:.3g} (not physical): " + _force_hint(key, X, v_all, theta)
                elif se > MAX_REL_STDERR * abs(value):
                    newly[key] = (f"relative standard error {se / value:.0%} > {MAX_REL_STDERR:.0%}: "
                                  + _force_hint(key, X, v_all, theta))
            if FORCE_KEYS[5] in newly and 6 in order:  # no breakaway: its velocity means nothing either
                newly[FORCE_KEYS[6]] = "no Stribeck breakaway identified (see load.stribeck_friction_N)"
            fit_e = fit.residual
        if not newly:
            break
        refused.update(newly)
    e = fit_e if fit.solvable else y - X[:, list(LINEAR_FORCE_COLUMNS.values())] @ theta_start[list(LINEAR_FORCE_COLUMNS)]
    for i in order:
        if FORCE_KEYS[i] in refused or not fit.solvable:
            continue
        out[FORCE_KEYS[i]] = (theta[i], cov_of[i], f"force balance (eq. 12), {len(y)} samples in motion from "
                              f"{len(usable)} log(s)" + (" (v_s by variable projection)" if i == 6 else ""))
    for key, why in refused.items():
        out[key] = (None, None, why)
    if FORCE_KEYS[5] in refused and FORCE_KEYS[5] in free:
        v_min = float(np.min(np.abs(v_all))) if len(v_all) else float("nan")
        notes.append(f"Stribeck friction not identified: the force balance uses motion faster than {v_min * 1e3:.0f} mm/s "
                     "(clear of the Coulomb knee); a breakaway that decays within that speed does not show in it "
                     "(slow constant-speed strokes excite it)")
    quality["force_balance_R2"] = r2(y, e)
    quality["force_balance_VAF_percent"] = 100.0 * max(r2(y, e), 0.0)
    quality["force_balance_rms_N"] = float(np.sqrt(np.mean(e**2)))
    quality["force_balance_samples"] = int(len(y))
    quality["force_balance_worst_regions"] = worst_regions(y, e, {
        "velocity": (v_all, "mm/s", 1e3), "position": (-X[:, 4], "mm", 1e3), "acceleration": (X[:, 0], "m/s^2", 1.0)})


def _force_hint(key: str, X: np.ndarray, v: np.ndarray, theta: np.ndarray) -> str:
    if key == "load.moving_mass_kg":
        return f"the accelerations in motion (rms {np.sqrt(np.mean(X[:, 0] ** 2)):.2g} m/s^2) are too small to weigh the mass"
    if key == "load.viscous_friction_N_s_per_m":
        va = np.abs(v)
        return (f"the speeds in motion ({np.percentile(va, 5) * 1e3:.0f}-{np.percentile(va, 95) * 1e3:.0f} mm/s) "
                "do not separate viscous from Coulomb friction")
    if key == "load.load_force_N":
        return ("a constant load shows as the offset between the force needed to extend and to retract; "
                "the logs do not separate it from friction (motion in both directions helps), or the rig has none")
    if key == "load.load_force_slope_N_per_m":
        x = -X[:, 4]
        return (f"the position range in motion ({(x.max() - x.min()) * 1e3:.0f} mm) does not pin down a position-dependent "
                "load (a spring), or the rig has none")
    if key == "load.coulomb_pressure_slope_N_per_Pa":
        return ("the chambers' summed gauge pressure in motion varies too little to tell a pressure-dependent "
                "Coulomb level from a constant one, or the seals' friction does not grow with pressure")
    if key in ("load.stribeck_friction_N", "load.stribeck_velocity_m_per_s"):
        va = np.abs(v)
        return (f"the motion used is faster than {va.min() * 1e3:.0f} mm/s (5 % of it below "
                f"{np.percentile(va, 5) * 1e3:.0f} mm/s): a breakaway above Coulomb that decays by then is not excited")
    return "the logs do not separate Coulomb from viscous friction (more slow motion in both directions helps)"


# --- chamber mass balances, eq. (10)-(11) ---------------------------------------------------


class _MassBalance:
    """Predicted pressure rates of every chamber of every log for parameters
    theta = (V_p0, V_n0, A_max, A_leak, null, b, n, lap, k) (MASS_KEYS' order), and the Jacobian."""

    def __init__(self, logs: list[_Log], model: ActuatorModel):
        self.logs = [lg for lg in logs if lg.mass is not None and "valve" in lg.excited]
        self.model = model
        self.rt = R_AIR_J_PER_KG_K * model.temp  # R T; times the polytropic n (theta[6]) in eq. (10)-(11)
        self.cmin, self.cmax = model.command_min_v, model.command_max_v
        # Rows: every MASS_DECIMATE-th usable sample. The filtered signals are correlated over a
        # window, so the rows left out carry almost no further information, and the fit is faster.
        self.segments = [(lg, ch, np.flatnonzero(ch.rows & (np.arange(lg.n) % MASS_DECIMATE == 0)))
                         for lg in self.logs for ch in lg.mass.chambers]
        self.y = np.concatenate([ch.rate[idx] for _, ch, idx in self.segments])
        self._cache: dict = {}
        self._qcache: dict = {}

    def _flows(self, ch: _Chamber, b: float):
        """q_in, q_out at critical ratio b (cached: the fit asks for the same b many times)."""
        key = (id(ch), float(b))
        if key not in self._qcache:
            if len(self._qcache) > 16:
                self._qcache.clear()
            self._qcache[key] = ch.flows(float(b), self.model.b, self.model.p_atm, self.model.temp)
        return self._qcache[key]

    def half_range(self, null):
        return min(self.cmax - null, null - self.cmin)

    def _opening(self, m: _Mass, null: float, lap: float = 0.0, k: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
        """The two edge directions' openings e(+s)^k and e(-s)^k (model.valve.edge_opening; for
        lap = 0, k = 1 the positive and negative parts of s) at ``null`` (cached: the search and
        the Jacobian ask for the same few nulls, laps and exponents over and over)."""
        cache = self._cache.setdefault(id(m), {})
        key = (null, lap, k)
        if key not in cache:
            if len(cache) > 24:
                cache.clear()
            s = spool_opening(m.command, null, self.half_range(null), self.model.tau, m.dt)
            cache[key] = (edge_opening_array(s, lap, k), edge_opening_array(-s, lap, k))
        return cache[key]

    def _pieces(self, m: _Mass, ch: _Chamber, theta, null):
        """One chamber's per-sample flow term (to be smoothed) and its parts, and its motion term.

        The flow term g R T m_dot / V is a nonlinear function of the sampled pressure,
        position and spool opening; it is evaluated sample by sample and then smoothed
        once, like the measured pressure rate it is compared with. The motion term
        g P A x_dot / V already contains the smoothed velocity (the SG derivative), so
        it is evaluated from smoothed signals and not smoothed again.
        """
        mdl = self.model
        s_pos, s_neg = self._opening(m, null, float(theta[7]), float(theta[8]))  # e(+-s)^k
        q_in, q_out = self._flows(ch, theta[5])
        poly = theta[6]  # polytropic n in place of gamma
        if ch.name == "p":  # edges supply->p opens with s > 0, p->exhaust with s < 0
            vol_raw = theta[0] + mdl.area_p * m.x_raw
            vol = theta[0] + mdl.area_p * m.x
            motion = -poly * ch.pressure * mdl.area_p * m.v / vol  # eq. (10)
            phi = s_pos * q_in - s_neg * q_out
        else:
            vol_raw = theta[1] + mdl.area_n * (mdl.stroke - m.x_raw)
            vol = theta[1] + mdl.area_n * (mdl.stroke - m.x)
            motion = poly * ch.pressure * mdl.area_n * m.v / vol  # eq. (11), dV_n/dt = -A_n x_dot
            phi = s_neg * q_in - s_pos * q_out
        psi = q_in - q_out  # the underlap leak of both edges
        flow = poly * self.rt * (theta[2] * phi + theta[3] * psi) / vol_raw  # n R T m_dot / V
        return flow, phi, psi, vol_raw, motion, vol

    def predict(self, theta) -> np.ndarray:
        out = []
        for lg, ch, rows in self.segments:
            flow, _, _, _, motion, _ = self._pieces(lg.mass, ch, theta, theta[4])
            out.append(lg.mass.smoother.at(flow, rows) + motion[rows])
        return np.concatenate(out)

    def jacobian(self, theta, idx) -> np.ndarray:
        """d(predicted rate)/d theta[idx] (analytic; the null by central difference)."""
        cols = {i: [] for i in idx}
        h = 1e-4
        for lg, ch, rows in self.segments:
            m, sm = lg.mass, lg.mass.smoother
            flow, phi, psi, vol_raw, motion, vol = self._pieces(m, ch, theta, theta[4])
            for i in idx:
                if i in (0, 1):
                    if (i == 0) == (ch.name == "p"):
                        col = sm.at(-flow / vol_raw, rows) - (motion / vol)[rows]
                    else:
                        col = np.zeros(len(rows))
                elif i in (2, 3):
                    col = sm.at(theta[6] * self.rt * (phi if i == 2 else psi) / vol_raw, rows)
                elif i == 5:  # b: central difference of the flow term (both sides on the ISO 6358 ellipse)
                    hb = 2e-3
                    up = self._pieces(m, ch, _with(theta, 5, theta[5] + hb), theta[4])[0]
                    dn = self._pieces(m, ch, _with(theta, 5, theta[5] - hb), theta[4])[0]
                    col = sm.at((up - dn) / (2 * hb), rows)
                elif i == 6:  # n: the whole predicted rate is proportional to it
                    col = (sm.at(flow, rows) + motion[rows]) / theta[6]
                elif i in (7, 8):  # lap, k: central difference of the flow term, as for the null
                    hi_ = EDGE_STEPS[i]
                    up = self._pieces(m, ch, _with(theta, i, theta[i] + hi_), theta[4])[0]
                    dn = self._pieces(m, ch, _with(theta, i, theta[i] - hi_), theta[4])[0]
                    col = sm.at((up - dn) / (2 * hi_), rows)
                else:
                    up = self._pieces(m, ch, theta, theta[4] + h)[0]
                    dn = self._pieces(m, ch, theta, theta[4] - h)[0]
                    col = sm.at((up - dn) / (2 * h), rows)
                cols[i].append(col)
        return np.column_stack([np.concatenate(cols[i]) for i in idx]) if idx else np.zeros((len(self.y), 0))

    def noise_bias(self, theta, idx) -> np.ndarray:
        """E[J' r] that the velocity's noise alone produces (errors in variables).

        The motion term g P A x_dot / V carries the noise nu of the SG velocity; so do the
        residual (-/+ g P A nu / V) and the dead volume's Jacobian column (+/- g P A nu / V^2).
        Their product does not average out: sum_t (g P_t A)^2 var(nu) / V_t^3 per chamber.
        Least squares sets J' r = 0 and so biases the dead volumes; the corrected estimate
        solves J' r = E[J' r] instead (see _fit_mass). The polytropic index's column (the
        predicted rate / n) holds the same noise, -/+ P A nu / V, against the residual's +/- n P A nu / V:
        E[J_n' r] = -sum_t n (P_t A / V_t)^2 var(nu), which biases n low (by ~5 % on the test rig's logs)."""
        out = np.zeros(len(idx))
        mdl = self.model
        for lg, ch, rows in self.segments:
            m = lg.mass
            i = 0 if ch.name == "p" else 1
            if i not in idx and 6 not in idx:
                continue
            area = mdl.area_p if ch.name == "p" else mdl.area_n
            vol = theta[0] + area * m.x[rows] if i == 0 else theta[1] + area * (mdl.stroke - m.x[rows])
            pa2 = (ch.pressure[rows] * area) ** 2 * m.velocity_noise_var  # (P A)^2 var(nu)
            if i in idx:
                out[idx.index(i)] += float(np.sum(theta[6] ** 2 * pa2 / vol**3))
            if 6 in idx:
                out[idx.index(6)] -= float(np.sum(theta[6] * pa2 / vol**2))
        return out

    def features(self, c: str, theta) -> dict:
        """Operating-point features of chamber c's rows, for the worst-region table: spool
        opening, pressure ratio P / P_s (the flow function's argument when filling), position, speed."""
        parts = {"spool opening": [], "pressure ratio P/P_s": [], "position": [], "velocity": []}
        for lg, ch, rows in self.segments:
            if ch.name != c:
                continue
            m = lg.mass
            s_open = spool_opening(m.command, theta[4], self.half_range(theta[4]), self.model.tau, m.dt)
            supply = ch.supply if np.ndim(ch.supply) else np.full(lg.n, ch.supply)
            parts["spool opening"].append(s_open[rows])
            parts["pressure ratio P/P_s"].append((ch.pressure / supply)[rows])
            parts["position"].append(m.x[rows])
            parts["velocity"].append(m.v[rows])
        units = {"spool opening": ("1", 1.0), "pressure ratio P/P_s": ("1", 1.0), "position": ("mm", 1e3),
                 "velocity": ("mm/s", 1e3)}
        return {k: (np.concatenate(v), *units[k]) for k, v in parts.items() if v}

    def valve_share(self, null) -> float:
        """Share of the used samples with the valve beyond VALVE_ACTIVE_OPENING off its null."""
        active = total = 0
        for lg, ch, idx in self.segments:
            s = spool_opening(lg.mass.command, null, self.half_range(null), self.model.tau, lg.mass.dt)[idx]
            active += int((np.abs(s) > VALVE_ACTIVE_OPENING).sum())
            total += len(s)
        return active / total if total else 0.0

    def block_ids(self) -> np.ndarray:
        w = self.logs[0].mass.smoother.window
        return _block_ids([len(idx) for _, _, idx in self.segments], max(1, HAC_BLOCK_WINDOWS * w // MASS_DECIMATE))

    def projected_sse(self, theta, free_area) -> float:
        """Residual sum of squares at ``theta`` with the areas in ``free_area`` (indices 2, 3)
        solved by linear least squares (non-negative), the rest held: the variable projection
        of the start searches."""
        cols, fixed = [], []
        for lg, ch, rows in self.segments:
            m, sm = lg.mass, lg.mass.smoother
            _, phi, psi, vol_raw, motion, _ = self._pieces(m, ch, theta, theta[4])
            held = sum(theta[i] * r for i, r in ((2, phi), (3, psi)) if i not in free_area)
            grt = theta[6] * self.rt
            fixed.append(sm.at(grt * held / vol_raw, rows) + motion[rows])
            cols.append([sm.at(grt * (phi if i == 2 else psi) / vol_raw, rows) for i in free_area])
        rhs = self.y - np.concatenate(fixed)
        if not free_area:
            return float(rhs @ rhs)
        J = np.column_stack([np.concatenate([c[j] for c in cols]) for j in range(len(free_area))])
        scale = np.maximum(np.abs(J).max(axis=0), 1e-300)
        coef = np.maximum(np.linalg.lstsq(J / scale, rhs, rcond=None)[0] / scale, 0.0)
        e = rhs - J @ coef
        return float(e @ e)

    def null_start(self, theta, free_area, coarse_grid: bool = True) -> tuple[float, bool]:
        """Variable projection for the start: for each null on a grid, (A_max, A_leak) by
        linear least squares with the volumes (and the edges' lap and exponent) held, and the
        null of the smallest residual; a coarse grid over +-NULL_SEARCH_V, then a fine one
        around its best point (the fine one alone around theta's null without ``coarse_grid``).
        Returns the null and whether it lies on the edge of the searched range."""
        lo = max(self.cmin + 0.05 * (self.cmax - self.cmin), theta[4] - NULL_SEARCH_V)
        hi = min(self.cmax - 0.05 * (self.cmax - self.cmin), theta[4] + NULL_SEARCH_V)

        def sse(null):
            return self.projected_sse(_with(theta, 4, null), free_area)

        best = float(theta[4])
        if coarse_grid:
            coarse = np.arange(lo, hi + 1e-9, 5 * NULL_GRID_V)
            best = float(coarse[int(np.argmin([sse(u) for u in coarse]))])
        fine = np.arange(max(lo, best - 5 * NULL_GRID_V), min(hi, best + 5 * NULL_GRID_V) + 1e-9, NULL_GRID_V)
        best = float(fine[int(np.argmin([sse(u) for u in fine]))])
        self._cache.clear()
        return best, (best - lo < NULL_GRID_V / 2 or hi - best < NULL_GRID_V / 2)

    def edge_start(self, theta, free_area, free_edge) -> tuple[float, float]:
        """Variable projection over the edges' lap and flow exponent (``free_edge``: indices 7,
        8) at theta's null: a grid (LAP_GRID x EXPONENT_GRID), (A_max, A_leak) solved at each
        point; then a finer lap grid at the best exponent. A lap moves the two edges' opening
        points apart (the null moves them together) and the exponent bends the flow over the
        opening (the area scales it), so the grid starts the joint fit off the valleys those
        pairs make. Returns (lap, k)."""
        laps = LAP_GRID if 7 in free_edge else (float(theta[7]),)
        ks = EXPONENT_GRID if 8 in free_edge else (float(theta[8]),)
        grid = [(lap, k) for k in ks for lap in laps]
        sse = [self.projected_sse(_with(_with(theta, 7, lap), 8, k), free_area) for lap, k in grid]
        lap, k = grid[int(np.argmin(sse))]
        if 7 in free_edge:
            fine = np.round(np.arange(lap - 3 * LAP_FINE_STEP, lap + 3.01 * LAP_FINE_STEP, LAP_FINE_STEP), 5)
            fine = [float(v) for v in fine if LAP_FIT_RANGE[0] < v < LAP_FIT_RANGE[1]]
            sse_f = [self.projected_sse(_with(_with(theta, 7, v), 8, k), free_area) for v in fine]
            lap = fine[int(np.argmin(sse_f))]
        self._cache.clear()
        return float(lap), float(k)


def _with(theta: np.ndarray, i: int, value: float) -> np.ndarray:
    th = theta.copy()
    th[i] = value
    return th


def _fit_mass(logs: list[_Log], start: Rig, model: ActuatorModel, free: list[str], out: dict, quality: dict,
              notes: list[str]) -> None:
    if not free:
        return
    mb = _MassBalance(logs, model)
    if not mb.logs:
        reasons = "; ".join(f"{lg.name}: {lg.dull.get('valve', 'no chamber-flow data')}" for lg in logs)
        for key in free:
            out[key] = (None, None, f"not excited: {reasons}")
        return
    theta_start = np.array([rig_value(start, k) for k in MASS_KEYS])
    present = {ch.name for _, ch, _ in mb.segments}
    refused: dict[str, str] = {}
    for i, c in ((0, "p"), (1, "n")):
        if MASS_KEYS[i] in free and c not in present:
            refused[MASS_KEYS[i]] = f"no pressure_{c} channel in the usable logs"
    theta = theta_start.copy()
    # b on ISO 6358's range; n a little beyond isothermal..adiabatic, so that an estimate at a
    # physical limit is seen with its spread instead of stopping on a bound (clipped below).
    lower = np.array([0.0, 0.0, 1e-12, 0.0, model.command_min_v, 0.02, POLY_FIT_RANGE[0], LAP_FIT_RANGE[0],
                      EXPONENT_FIT_RANGE[0]])
    upper = np.array([1e-2, 1e-2, 1e-3, 1e-4, model.command_max_v, 0.98, POLY_FIT_RANGE[1], LAP_FIT_RANGE[1],
                      EXPONENT_FIT_RANGE[1]])
    scale = np.array([max(theta_start[0], 1e-6), max(theta_start[1], 1e-6), max(theta_start[2], 1e-7),
                      max(theta_start[3], 1e-9), 0.1, 0.05, 0.05, 0.01, 0.1])
    b_start = theta_start[5]
    if MASS_KEYS[5] in free and abs(theta_start[5] - P_CRIT) < 1e-3:
        # Eq. (2)'s isentropic nozzle is the model at exactly b = 0.528; a fitted b is ISO 6358's
        # ellipse, which at b = 0.5 lies within 3 % of eq. (2): start there.
        theta_start[5] = 0.5
    blocks = mb.block_ids()
    cov, idx, e = np.zeros((0, 0)), [], mb.y - mb.predict(theta)
    for _ in range(len(MASS_KEYS) + 1):
        idx = [i for i, k in enumerate(MASS_KEYS) if k in free and k not in refused]
        if MASS_KEYS[5] in refused:
            theta_start[5] = b_start  # held: the start rig's valve
        theta = theta_start.copy()
        if not idx:
            cov = np.zeros((0, 0))
            break
        edge = False
        free_area = [i for i in (2, 3) if i in idx]
        if 4 in idx:
            theta[4], edge = mb.null_start(theta, free_area)
        free_edge = [i for i in (7, 8) if i in idx]
        if free_edge:  # staged: the null at the linear edge, then lap and k, then the null again
            theta[7], theta[8] = mb.edge_start(theta, free_area, free_edge)
            if 4 in idx:
                theta[4], edge = mb.null_start(theta, free_area, coarse_grid=False)
        lo = np.array([lower[i] for i in idx])
        hi = np.array([upper[i] for i in idx])
        if 4 in idx:
            lo[idx.index(4)] = max(lower[4], theta[4] - 0.5)
            hi[idx.index(4)] = min(upper[4], theta[4] + 0.5)
        x0 = np.clip(theta[idx], lo + 1e-3 * (hi - lo), hi - 1e-3 * (hi - lo))

        def fun(p):
            th = theta.copy()
            th[idx] = p
            return mb.y - mb.predict(th)

        def jac(p):
            th = theta.copy()
            th[idx] = p
            return -mb.jacobian(th, idx)

        sol = least_squares(fun, x0, jac=jac, bounds=(lo, hi), x_scale=scale[idx], method="trf", max_nfev=60)
        theta[idx] = sol.x
        J = mb.jacobian(theta, idx)
        for _ in range(3):  # bias-compensated least squares: Gauss-Newton steps towards J' r = E[J' r]
            bias = mb.noise_bias(theta, idx)
            if not bias.any():
                break
            r = mb.y - mb.predict(theta)
            JtJ = J.T @ J
            norm = np.sqrt(np.maximum(np.diag(JtJ), 1e-300))
            step = np.linalg.lstsq(JtJ / np.outer(norm, norm), (J.T @ r - bias) / norm, rcond=None)[0] / norm
            theta[idx] = np.clip(theta[idx] + step, lo, hi)
            J = mb.jacobian(theta, idx)
        e = mb.y - mb.predict(theta)
        cov = _sandwich(J, e, blocks)
        newly = {}
        share = mb.valve_share(theta[4])
        for j, i in enumerate(idx):
            key, value = MASS_KEYS[i], theta[i]
            se = math.sqrt(max(cov[j, j], 0.0))
            at_bound = value <= lo[j] + 1e-3 * scale[i] or value >= hi[j] - 1e-3 * scale[i]
            if i in (2, 7, 8) and share < VALVE_ACTIVE_SHARE:
                newly[key] = (f"the valve never leaves its null: {share:.1%} of the usable samples open it "
                              f"beyond {VALVE_ACTIVE_OPENING:.0%}")
            elif i == 4:
                if edge or at_bound:
                    newly[key] = f"the best null lies at the edge of the searched range ({value:.3f} V)"
                elif se > MAX_NULL_STDERR_V:
                    newly[key] = f"standard error {se:.3f} V > {MAX_NULL_STDERR_V} V"
            elif at_bound:
                newly[key] = (f"the fit ran into its bound ({_bound_text(value, lo[j], hi[j])}): "
                              "the logs do not pin it down" + _mass_hint(i))
            elif i in _ABS_STDERR and se > _ABS_STDERR[i][0]:
                newly[key] = f"standard error {se:.3f} > {_ABS_STDERR[i][0]}{_ABS_STDERR[i][1]}" + _mass_hint(i)
            elif i in _LIMITS and not _LIMITS[i][0][0] - 2 * se <= value <= _LIMITS[i][0][1] + 2 * se:
                (a, b), why = _LIMITS[i]
                newly[key] = f"came out {value:.3f} ± {se:.3f}, outside {a}..{b}{why}"
            elif i in (7, 8):
                pass  # absolute limits only: a lap or exponent near zero has no useful relative error
            elif se > MAX_REL_STDERR * abs(value):
                newly[key] = f"relative standard error {se / abs(value):.0%} > {MAX_REL_STDERR:.0%}" + _mass_hint(i)
        if not newly:
            break
        refused.update(newly)
    used = sum(len(lg.mass.chambers) for lg in mb.logs)
    for j, i in enumerate(idx):
        how = (f"chamber mass balances (eq. 10-11), {len(mb.y)} samples of {used} chamber(s) "
               f"from {len(mb.logs)} log(s)")
        value = theta[i]
        if i in _LIMITS and not _LIMITS[i][0][0] <= value <= _LIMITS[i][0][1]:  # within 2 standard errors of a limit
            how += f"; fitted {value:.3f}, within its spread of the physical limit, set to it"
            value = min(max(value, _LIMITS[i][0][0]), _LIMITS[i][0][1])
        if i in (7, 8):
            how += "; edge area A_max max((+-s - lap) / (1 - lap), 0)^k + A_leak"
        if i == 5:
            how += "; ISO 6358 subsonic ellipse with this b"
        out[MASS_KEYS[i]] = (value, math.sqrt(max(cov[j, j], 0.0)), how)
    for key, why in refused.items():
        out[key] = (None, None, why)
    # Quality per chamber, at the final parameters.
    pred = mb.predict(theta)
    start_i = 0
    per = {}
    for _, ch, rows in mb.segments:
        k = len(rows)
        per.setdefault(ch.name, []).append((mb.y[start_i:start_i + k], pred[start_i:start_i + k]))
        start_i += k
    for c, parts in per.items():
        yy = np.concatenate([p[0] for p in parts])
        pp = np.concatenate([p[1] for p in parts])
        quality[f"mass_balance_{c}_R2"] = _r2(yy, yy - pp)
        quality[f"mass_balance_{c}_VAF_percent"] = 100.0 * max(_r2(yy, yy - pp), 0.0)
        quality[f"mass_balance_{c}_rms_Pa_per_s"] = float(np.sqrt(np.mean((yy - pp) ** 2)))
        quality[f"mass_balance_{c}_worst_regions"] = worst_regions(yy, yy - pp, mb.features(c, theta))
    quality["mass_balance_samples"] = int(len(mb.y))


def _mass_hint(i: int) -> str:
    return {
        5: (" (the valve's critical ratio shows in how the flow saturates with the pressure ratio: it needs the "
            "valve well open at both choked and near-balanced pressure ratios)"),
        6: " (the polytropic index shows in the pressure change that motion causes with the valve near its null)",
        0: " (the pressure transients of chamber p are too small for its dead volume to show)",
        1: " (the pressure transients of chamber n are too small for its dead volume to show)",
        2: " (the valve is not opened enough)",
        3: " (too little time near the valve's null, e.g. dwells at rest, for the underlap leak to show)",
        7: (" (the lap shows where each edge starts to pass flow: it needs slow passes of the command through "
            "the null, small openings both ways)"),
        8: " (the flow exponent shows in how the flow grows over the opening: it needs partial openings, not only full ones)",
    }.get(i, "")


def _bound_text(value: float, lo: float, hi: float) -> str:
    return ("0" if lo == 0 else f"{lo:.3g}") if value - lo <= hi - value else f"{hi:.3g}"


# --- sensor noise and supply ----------------------------------------------------------------


_RESOLUTION_CHANNELS = {"sensors.position_resolution_m": ("position",),
                        "sensors.pressure_resolution_Pa": ("pressure_p", "pressure_n"),
                        "sensors.acceleration_resolution_m_per_s2": ("acceleration",)}


def _fit_resolution(acts: list[tuple[str, ActuatorLog]], free: list[str], out: dict) -> None:
    """Each channel's ADC step (fit.signals.quantisation_step), the median over its signals."""
    for key in free:
        channels = _RESOLUTION_CHANNELS[key]
        steps, continuous = [], 0
        for _, act in acts:
            for ch in channels:
                if act.has(ch):
                    q = quantisation_step(np.asarray(act[ch], float))
                    if q is None:
                        continuous += 1
                    else:
                        steps.append(q)
        if not steps:
            why = (f"the {' and '.join(channels)} readings lie on no common step (a continuous or resampled signal)"
                   if continuous else f"no {' or '.join(channels)} channel")
            out[key] = (None, None, why + ": start value kept")
            continue
        q = float(np.median(steps))
        spread = float(np.max(np.abs(np.asarray(steps) / q - 1.0)))
        out[key] = (q, None, f"the step of the readings' lattice (ADC), {len(steps)} signal(s)"
                    + (f", which differ by up to {100 * spread:.0f} %" if spread > 0.01 else ""))


def _fit_noise(acts: list[tuple[str, ActuatorLog]], start: Rig, free: list[str], out: dict) -> None:
    s = start.sensors
    if any(k in out and out[k][0] is not None for k in RESOLUTION_KEYS):  # the quantisation just found
        s = dataclasses.replace(s, **{k.split(".", 1)[1]: out[k][0] for k in RESOLUTION_KEYS
                                      if k in out and out[k][0] is not None})
    spec = {
        "sensors.position_noise_m": (("position",), s.position_resolution_m),
        "sensors.pressure_noise_Pa": (("pressure_p", "pressure_n"), s.pressure_resolution_Pa),
        "sensors.acceleration_noise_m_per_s2": (("acceleration",), s.acceleration_resolution_m_per_s2),
    }
    for key in free:
        channels, res = spec[key]
        parts = []
        for name, act in acts:
            for ch in channels:
                if act.has(ch):
                    sd, se, n = noise_std(np.asarray(act[ch], float), res)
                    if math.isfinite(sd):
                        parts.append((sd, se, n))
        if not parts:
            out[key] = (None, None, f"no {' or '.join(channels)} channel with enough samples")
            continue
        n_tot = sum(n for _, _, n in parts)
        value = math.sqrt(sum(n * sd**2 for sd, _, n in parts) / n_tot)
        se = math.sqrt(sum((n / n_tot * se_i) ** 2 for _, se_i, n in parts))
        how = (f"high-frequency residual (9-sample SG) of {len(parts)} signal(s), {n_tot} samples; "
               f"quantisation ({res:g}) taken off")
        if value == 0.0:
            how = f"below the resolution ({res:g}): the signal shows quantisation only"
        out[key] = (value, se, how)


def _fit_supply(acts: list[tuple[str, ActuatorLog]], out: dict) -> None:
    vals = [np.asarray(a["supply_pressure"], float) for _, a in acts if a.has("supply_pressure")]
    vals = [v[np.isfinite(v)] for v in vals]
    vals = [v for v in vals if len(v)]
    if not vals:
        out[SUPPLY_KEY] = (None, None, "no supply_pressure channel: the start rig's value is used")
        return
    allv = np.concatenate(vals)
    blocks = np.array_split(allv, 10)
    se = float(np.std([np.median(b) for b in blocks], ddof=1) / math.sqrt(10)) if len(allv) >= 10 else None
    out[SUPPLY_KEY] = (float(np.median(allv)), se, f"median of the supply_pressure channel ({len(allv)} samples)")


# --- the entry point ------------------------------------------------------------------------


def identify(logs: list[tuple[str, ActuatorLog]], start: Rig, *, only: set[str] | None = None,
             skip_unusable: bool = False) -> FitResult:
    """Identify ``start``'s unknown parameters from healthy ``logs`` ((name, actuator log) pairs).

    ``only``: the keys to identify (``IDENTIFIABLE``); the others keep their start values.
    A log that excites none of the requested physical parameters raises ExcitationError
    naming it; with ``skip_unusable`` it is left out instead (``FitResult.rejected``) and
    ExcitationError is raised only when no log is left. Noise levels are taken from the
    logs that are used; a log useful for noise alone counts only when nothing but noise
    levels is requested.
    """
    if not logs:
        raise UsageError("no logs to fit")
    if only is not None:
        unknown = sorted(set(only) - set(IDENTIFIABLE))
        if unknown:
            raise UsageError(f"cannot identify {', '.join(unknown)}; identifiable: {', '.join(IDENTIFIABLE)}")
    wanted = [k for k in IDENTIFIABLE if (only is None and k not in ON_REQUEST) or (only is not None and k in only)]
    physical = [k for k in wanted if k in FORCE_KEYS + MASS_KEYS]
    model = ActuatorModel(start)
    prepared, rejected = [], []
    for name, act in logs:
        lg = _prepare(name, act, model)
        helps = (any(k in FORCE_KEYS for k in physical) and "motion" in lg.excited) or \
                (any(k in MASS_KEYS for k in physical) and "valve" in lg.excited)
        if not physical:  # only noise levels (or the supply) asked for
            helps = True
        if not helps:
            needs = []
            if any(k in FORCE_KEYS for k in physical):
                needs.append(f"{lg.dull.get('motion', 'no motion')} (friction, moving mass)")
            if any(k in MASS_KEYS for k in physical):
                needs.append(f"{lg.dull.get('valve', 'no flow')} (valve gain, null, leak, dead volumes)")
            err = ExcitationError(name, physical, "nothing to identify: " + "; ".join(needs))
            if not skip_unusable:
                raise err
            rejected.append((name, err.problem))
            continue
        prepared.append((lg, act))
    if not prepared:
        if len(rejected) == 1:
            raise ExcitationError(rejected[0][0], physical, rejected[0][1])
        raise ExcitationError(", ".join(n for n, _ in rejected), physical,
                              "no log excites the parameters: " + "; ".join(f"{n}: {r}" for n, r in rejected))
    used_logs = [lg for lg, _ in prepared]
    used_acts = [(lg.name, act) for lg, act in prepared]
    out: dict[str, tuple] = {}
    quality: dict = {}
    notes: list[str] = []
    _fit_force(used_logs, start, [k for k in wanted if k in FORCE_KEYS], out, quality, notes)
    _fit_mass(used_logs, start, model, [k for k in wanted if k in MASS_KEYS], out, quality, notes)
    _fit_resolution(used_acts, [k for k in wanted if k in RESOLUTION_KEYS], out)
    _fit_noise(used_acts, start, [k for k in wanted if k in NOISE_KEYS], out)
    if SUPPLY_KEY in wanted:
        _fit_supply(used_acts, out)

    values = {k: v for k, (v, _, _) in out.items() if v is not None}
    rig = with_values(start, values)
    if rig.valve.null_leak_area_m2 >= rig.valve.max_orifice_area_m2:  # the rig file would refuse it
        values.pop("valve.null_leak_area_m2", None)
        out["valve.null_leak_area_m2"] = (None, None, "fitted at or above the full opening: not physical, kept")
        rig = with_values(start, values)
    params = []
    for key in IDENTIFIABLE:
        s0 = rig_value(start, key)
        if key not in out:
            if key == SUPPLY_KEY and key not in wanted:
                continue
            why = ON_REQUEST.get(key, "") if only is None else ""
            params.append(ParameterFit(key, UNITS[key], s0, s0, None, False,
                                       NOT_REQUESTED + (f" by default ({why}; ask with only=...)" if why else " (only=...)")
                                       + ": start value kept"))
            continue
        v, se, why = out[key]
        if v is None:
            params.append(ParameterFit(key, UNITS[key], s0, s0, None, False, why))
        else:
            params.append(ParameterFit(key, UNITS[key], s0, float(v), None if se is None else float(se), True, why))
        if key == "valve.max_orifice_area_m2":
            area_row = params[-1]
            params.append(_gain_row(start, rig, area_row))
            params.append(_conductance_row(area_row))
    for lg in used_logs:
        lacking = [f"{what}: {why}" for what, why in lg.dull.items()]
        if lacking:
            notes.append(f"{lg.name}: used partly ({'; '.join(lacking)})")
    for label, key in (("the force balance (eq. 12)", "force_balance_R2"), ("chamber p's mass balance (eq. 10)", "mass_balance_p_R2"),
                       ("chamber n's mass balance (eq. 11)", "mass_balance_n_R2")):
        r2 = quality.get(key)
        if r2 is not None and math.isfinite(r2) and r2 < POOR_R2:
            notes.append(f"{label} explains only {max(r2, 0.0):.0%} of its variance: a held parameter, the "
                         "supply or temperature may be off, or the rig does something the model lacks")
    notes.append(f"spool lag held at {start.valve.spool_time_constant_s * 1e3:g} ms, Coulomb smoothing at "
                 f"{start.load.coulomb_smoothing_m_per_s * 1e3:g} mm/s for the identification (`pneudiag fit` then "
                 f"chooses it for detection), supply at {rig.supply.supply_pressure_Pa / 1e3:.0f} kPa, temperature at "
                 f"{start.supply.temperature_K:g} K")
    for eq, label, what in _EQUATIONS:
        regions = quality.get(f"{eq}_worst_regions") or []
        if regions and regions[0]["rms_ratio"] > WORST_REGION_NOTE:
            w = regions[0]
            notes.append(f"{label} fits worst where {w['feature']} is {w['range'][0]:.3g}..{w['range'][1]:.3g} "
                         f"{w['unit']}: rms {w['rms']:.3g} {what}, {w['rms_ratio']:.1f} x its overall rms")
    rig = rig.with_(fit=fit_report(quality))
    return FitResult(rig=rig, parameters=params, logs_used=[lg.name for lg in used_logs], notes=notes,
                     quality=quality, rejected=rejected)


_EQUATIONS = (("force_balance", "the force balance (eq. 12)", "N"),
              ("mass_balance_p", "chamber p's mass balance (eq. 10)", "Pa/s"),
              ("mass_balance_n", "chamber n's mass balance (eq. 11)", "Pa/s"))


def fit_report(quality: dict) -> dict:
    """The rig file's [fit] table: per model equation, the share of the healthy data's variance
    it explains (R^2 and VAF), its rms residual and the operating regions where it fits worst."""
    eqs = {}
    for eq, label, unit in _EQUATIONS:
        if f"{eq}_R2" not in quality:
            continue
        rms_key = f"{eq}_rms_N" if eq == "force_balance" else f"{eq}_rms_Pa_per_s"
        eqs[eq] = {"equation": label, "R2": quality[f"{eq}_R2"], "VAF_percent": quality[f"{eq}_VAF_percent"],
                   "rms": quality[rms_key], "unit": unit,
                   "samples": quality.get(f"{eq}_samples", quality.get("mass_balance_samples", 0)),
                   "worst_regions": [dict(w) for w in quality.get(f"{eq}_worst_regions", [])]}
    return {"equations": eqs} if eqs else {}


def _gain_row(start: Rig, rig: Rig, area: ParameterFit) -> ParameterFit:
    """K of eq. (15) at the null (kg/s/V), derived from the fitted edge area."""
    from ..rigfile import valve_gain_at_null

    k0, k = valve_gain_at_null(start), valve_gain_at_null(rig)
    se = None if area.stderr is None or not area.value else k * area.stderr / area.value
    why = "K of eq. (15) at the null, from valve.max_orifice_area_m2" + ("" if area.identified else " (kept)")
    return ParameterFit(GAIN_KEY, UNITS[GAIN_KEY], k0, k, se, area.identified, why)


def _conductance_row(area: ParameterFit) -> ParameterFit:
    """ISO 6358 sonic conductance C of a fully open edge, from the fitted area (rigfile's conversion)."""
    from ..rigfile import sonic_conductance

    c0, c = sonic_conductance(area.start), sonic_conductance(area.value)
    se = None if area.stderr is None else sonic_conductance(area.stderr)
    why = "ISO 6358 C of a fully open edge, from valve.max_orifice_area_m2" + ("" if area.identified else " (kept)")
    return ParameterFit(CONDUCTANCE_KEY, UNITS[CONDUCTANCE_KEY], c0, c, se, area.identified, why)
