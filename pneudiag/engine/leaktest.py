"""Pressure-decay leak tests: recognise them in a log and size the leak.

A leak test, as technicians run one: a chamber is filled, closed, and its pressure
watched. In a log that means a *hold phase* — the longest final stretch in which the valve
command is constant (or not logged) and the piston is still (or its position not logged) —
starting with at least one chamber well above atmosphere. An optional fill phase before it
(valve open, piston running to a stop) is ignored.

Physics of the hold (one chamber of volume V, a leak of equivalent orifice area A to
atmosphere; eq. (1) for the orifice, the chamber's mass balance for the pressure):

    dP/dt = -(k R T / V) * m_dot(A, P, P_atm),   m_dot = A P / sqrt(R T) f(P_atm / P)   (eq. 1-5)

so a decay identifies ``theta = A / V`` (for a given k and T), not A and V apart. With V
known — given, or the rig's chamber volume at the measured position — A = theta V.

The polytropic index k. A real held chamber exchanges heat with its walls: the thermal
time constant of a cylinder chamber of ~100 cm^3 at 7 bar (air mass ~0.8 g, c_v ~ 0.72 J/(g K),
wall area ~0.013 m^2, h ~ 10-20 W/(m^2 K)) is 2-5 s, while a leak test lasts tens of
seconds to minutes and a leak worth reporting empties the chamber over minutes; the air
therefore sits at wall temperature and the decay is isothermal, k = 1 (the default).
Since k and A only appear as the product k A / V, the data cannot tell them apart: k is the
rig's ``cylinder.hold_polytropic_index`` (:func:`hold_polytropic_index`; 1.0 by default, and
1 without a rig), never a property of who wrote the log. It is a key of its own, apart from
``cylinder.polytropic_index`` (the chamber air during strokes, 1.2-1.4 on real rigs):
a stroke lasts a fraction of the thermal time constant, a hold many of them. The simulator
integrates a leak-test profile with the hold's index for the same reason, so simulated and
measured holds are analysed alike.

The fit. The ODE is autonomous in P, so its solution is one *unit decay curve* shifted and
stretched in time: with tau(P) = integral_P^Ptop dp / (k R T m_dot(1 m^2, p, P_atm)),
P(t) = tau^-1(tau(P0) + theta (t - t_d)). The curve is tabulated once per chamber (a log
grid in P - P_atm, where the subsonic and laminar branches of eq. (2) live), and the model
is an interpolation: least_squares fits (theta, P0) for a set of decay onsets t_d >= 0 and
keeps the best. A delayed onset covers chambers still fed by the supply when the log
starts (``Ultimaker_020.csv`` holds 7.67 bar for ~4.5 s, then empties); it is accepted only
when it halves the residual sum of squares. (``Ultimaker_015.csv`` also holds for ~7 s, but
its leak closes as the pressure falls -- its decay rate nearly halves while the flow is still
choked -- so no fixed orifice fits it well, with or without an onset; the notes say so.)

What is reported per chamber (:class:`~pneudiag.engine.result.LeakTest`): start and end
pressure (straight lines through the first and last 2 % of the hold, evaluated at its ends),
the mean decay rate over the whole hold as a technician reads it off a gauge, in Pa/s and in
% of the gauge start pressure per minute (pass/fail against the limit), with its uncertainty;
the fitted A/V, the decay rate the fit gives at its start, R^2; the exponential time constant
of the gauge pressure; with a volume, the orifice area and the leak flow at supply pressure.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..logdata import ActuatorLog, Log
from ..model.params import R_AIR_J_PER_KG_K, Rig, Supply, Valve
from ..model.valve import orifice_flow
from ..units import ATM_PA
from .result import LeakTest

# Pass/fail limit on the mean decay, in % of the gauge start pressure per minute. 1 %/min:
# - it sits well above what a tight chamber shows: the machined aluminium reference of the
#   real data set (realdata/pressure_decay_zillen/Aluminium.csv) loses 0.17 %/min over 2.5 min,
#   in steps of the sensor's 1 mbar resolution (0.014 % of 7 bar); a limit near that would fail
#   sound parts on sensor drift, room-temperature changes and the settling of the fill's heat of
#   compression (1 K on 293 K is 0.34 % of the absolute pressure, 0.4 % of the gauge);
# - it still catches what matters on a servo axis: on the seed rig's chamber p at mid
#   stroke (~127 cm^3, 6 bar gauge) 1 %/min is an equivalent orifice of ~1e-4 mm^2, a hundredth
#   of the 0.01 mm^2 leak the simulator's example injects and well below the valve's null
#   leakage (0.017 mm^2 per edge), i.e. a leak test is far more sensitive than diagnosis
#   in operation, as it should be; gross leaks (a cracked print, a cut seal) decay at tens
#   of %/min and fail by a wide margin.
# Site-specific limits (a volume-scaled Pa/s, a l/min budget) go in ``limit_percent_per_min``.
DEFAULT_LIMIT = 1.0

# Recognition thresholds.
MIN_HOLD_S = 5.0  # a decay shorter than this says little about a slow leak
MIN_HOLD_SAMPLES = 20
STILL_POSITION_M = 0.5e-3  # a piston moving less than this is still (well above sensor noise, below any motion)
COMMAND_TOLERANCE_V = 0.05  # "constant": a held command varies less (a closed loop at rest dithers ~0.1 V and more)
NULL_TOLERANCE_FRACTION = 0.1  # held command within 10 % of the half range of the null: the spool is centred
NULL_TOLERANCE_V = 0.5  # the same when the half range is unknown (an MPYE's 5 V half range)
MIN_GAUGE_PA = 20e3  # "well above atmosphere": 0.2 bar and ...
MIN_GAUGE_NOISE = 20.0  # ... 20 pressure-noise levels
SMOOTH_S = 0.2  # moving-average window for the recognition of stillness and rises
MAX_RISE_FRACTION = 0.05  # without a valve command, the hold must not rise more than this share of its gauge start
MAX_FIT_POINTS = 2000  # longer holds are bin-averaged for the fit (R^2 is computed on every sample)
KNEE_CANDIDATES = 16  # decay onsets tried, from the start to the middle of the hold (then refined)
KNEE_GAIN = 0.5  # a delayed onset must halve the residual sum of squares
MIN_R2 = 0.95  # below this the fit is called poor
SHAPE_MIN_DROP_FRACTION = 0.1  # a decay shorter than this share of the gauge start has no telling shape
SHAPE_MAX_RESIDUAL_FRACTION = 0.01  # a fixed orifice that fits leaves less than this share of the drop (rms)
SHORT_HOLD_S = 20.0  # holds shorter than this get a note
ISOTHERMAL = 1.0

# Leak flows are quoted in l/min of standard air: dry air at 20 degC and 101.325 kPa,
# 1.204 kg/m^3 (the "standard air" of ASHRAE / NTP). ISO 8778's ANR reference (20 degC,
# 100 kPa, 65 % RH) gives 1.185 kg/m^3, i.e. 1.6 % more litres for the same mass flow.
STANDARD_AIR_KG_PER_M3 = 1.204

CHAMBERS = {"pressure_p": "chamber_p", "pressure_n": "chamber_n"}


class NotALeakTest(ValueError):
    """:func:`analyse_leak_test` was given a log that is not a leak test; the message says why."""


@dataclass(frozen=True)
class HoldPhase:
    """Where a log holds: from sample ``start`` to the end, and which chambers were tested."""

    start: int
    chambers: tuple[str, ...]  # channels: "pressure_p", "pressure_n"
    reason: str
    position_m: float | None  # mean position over the hold, when logged
    command_v: float | None


# --------------------------------------------------------------------------------------
# Recognition


def is_leak_test(act: ActuatorLog, *, valve_null_v: float | None = None) -> tuple[bool, str]:
    """Whether ``act`` is a pressure-decay leak test, and a one-line reason.

    ``valve_null_v``, when known, also requires the held command to centre the spool: a valve
    held open against an end stop feeds the chamber, it does not close it.
    """
    hold = find_hold(act, valve_null_v=valve_null_v)
    if isinstance(hold, str):
        return False, hold
    return True, hold.reason


def find_hold(act: ActuatorLog, *, valve_null_v: float | None = None,
              null_tolerance_v: float = NULL_TOLERANCE_V) -> HoldPhase | str:
    """The hold phase of a leak test, or why there is none."""
    t = np.asarray(act.time_s, dtype=float)
    n = len(t)
    chambers = [c for c in CHAMBERS if act.has(c)]
    if not chambers:
        return "not a leak test: no chamber pressure logged"
    if n < MIN_HOLD_SAMPLES:
        return f"not a leak test: {n} samples (a hold needs at least {MIN_HOLD_SAMPLES})"
    dt = float(np.median(np.diff(t)))
    w = max(1, int(round(SMOOTH_S / dt)))
    start, evidence = 0, []

    x = _filled(t, act["position"]) if act.has("position") else None
    if x is not None:
        xs = _smooth(x, w)
        tol = max(STILL_POSITION_M, 6.0 * _noise(x) / math.sqrt(w))
        i = _still_suffix(xs, tol)
        if not _long_enough(t, i):
            return (f"not a leak test: the piston moves (travel {np.ptp(xs) * 1e3:.1f} mm; still only over the "
                    f"last {t[-1] - t[i]:.2f} s, a hold needs {MIN_HOLD_S:g} s)")
        start = max(start, i)
    u = _filled(t, act["valve_cmd"]) if act.has("valve_cmd") else None
    if u is not None:
        i = _still_suffix(u, COMMAND_TOLERANCE_V)
        if not _long_enough(t, i):
            return (f"not a leak test: the valve command varies (constant within {COMMAND_TOLERANCE_V:g} V only "
                    f"over the last {t[-1] - t[i]:.2f} s, a hold needs {MIN_HOLD_S:g} s)")
        start = max(start, i)

    pressures = {c: _filled(t, act[c]) for c in chambers}
    if u is None:
        # No command to say when the valve closed: a fill still running shows as a rise, and the
        # hold starts at its peak -- the first time the pressure comes within noise of the peak, so
        # that noise on a flat hold does not move the start.
        top = max(pressures, key=lambda c: np.nanmax(pressures[c][start:]))
        ps = _smooth(pressures[top][start:], w)
        peak = float(np.max(ps))
        tol = max(5 * _noise(pressures[top][start:]) / math.sqrt(w), 0.005 * max(peak - ATM_PA, 0.0))
        if peak - ps[0] > 2 * tol:
            start += int(np.argmax(ps >= peak - tol))
        if not _long_enough(t, start):
            return f"not a leak test: the pressure peaks {t[-1] - t[start]:.2f} s before the end (a hold needs {MIN_HOLD_S:g} s)"

    if not _long_enough(t, start):  # both stillness conditions hold, each long enough, but not together
        return f"not a leak test: valve held and piston still together only over the last {t[-1] - t[start]:.2f} s"
    duration = t[-1] - t[start]

    command = float(np.median(u[start:])) if u is not None else None
    if command is not None and valve_null_v is not None and abs(command - valve_null_v) > null_tolerance_v:
        return (f"not a leak test: the valve is held at {command:.2f} V, off its null {valve_null_v:g} V: "
                "it feeds or exhausts the chambers instead of closing them")

    tested, low, rising = [], [], []
    for c in chambers:
        p = pressures[c][start:]
        head = p[: max(3, min(len(p) // 20, w))]
        gauge = float(np.mean(head)) - ATM_PA
        sigma = _noise(p)
        if gauge >= MIN_GAUGE_PA and gauge >= MIN_GAUGE_NOISE * sigma:
            if u is None:  # nothing says the valve is closed: the pressure must not rise again
                rise = _max_rise(_smooth(p, w))
                if rise > max(10 * sigma / math.sqrt(w), MAX_RISE_FRACTION * gauge):
                    rising.append(f"{CHAMBERS[c][-1]} rises by {rise / 1e5:.3f} bar during the hold")
                    continue
            tested.append(c)
        else:
            low.append(f"{CHAMBERS[c][-1]} at {gauge / 1e5:.3f} bar(g)")
    if not tested:
        if rising:
            return f"not a leak test: no chamber holds its pressure ({'; '.join(rising + low)})"
        return f"not a leak test: no chamber well above atmosphere at the start of the hold ({'; '.join(low)})"

    if x is not None:
        xm = float(np.mean(x[start:]))
        evidence.append(f"piston still at {xm * 1e3:.1f} mm (within {np.ptp(_smooth(x, w)[start:]) * 1e3:.2f} mm)")
    else:
        xm = None
        evidence.append("no position logged")
    evidence.append(f"valve held at {command:.2f} V" if command is not None else "no valve command logged")
    starts = ", ".join(f"{CHAMBERS[c][-1]} at {(np.mean(pressures[c][start:start + max(3, w)]) - ATM_PA) / 1e5:.2f} bar(g)"
                       for c in tested)
    untested = f"; not tested: {', '.join(rising + low)}" if rising or low else ""
    reason = f"leak test: {'; '.join(evidence)}; hold from {t[start]:.2f} s for {duration:.1f} s; {starts}{untested}"
    return HoldPhase(start, tuple(tested), reason, xm, command)


def _long_enough(t: np.ndarray, i: int) -> bool:
    return t[-1] - t[i] >= MIN_HOLD_S and len(t) - i >= MIN_HOLD_SAMPLES


def _filled(t: np.ndarray, y: np.ndarray) -> np.ndarray:
    """``y`` with NaN cells (gaps) linearly bridged, for recognition only."""
    y = np.asarray(y, dtype=float)
    bad = ~np.isfinite(y)
    if not bad.any():
        return y
    if bad.all():
        return np.zeros_like(y)
    out = y.copy()
    out[bad] = np.interp(t[bad], t[~bad], y[~bad])
    return out


def _smooth(y: np.ndarray, w: int) -> np.ndarray:
    """Centred moving average over ``w`` samples, the window shrinking at the ends."""
    if w <= 1:
        return np.asarray(y, dtype=float)
    n, h = len(y), w // 2
    c = np.concatenate(([0.0], np.cumsum(y)))
    i = np.arange(n)
    lo, hi = np.maximum(i - h, 0), np.minimum(i + h + 1, n)
    return (c[hi] - c[lo]) / (hi - lo)


def _noise(y: np.ndarray) -> float:
    """White-noise level of ``y`` from its second differences (blind to slow trends): robust MAD, else std."""
    y = np.asarray(y, dtype=float)
    y = y[np.isfinite(y)]
    if len(y) < 4:
        return 0.0
    d2 = y[2:] - 2.0 * y[1:-1] + y[:-2]  # var(d2) = 6 sigma^2 for white noise
    mad = float(np.median(np.abs(d2 - np.median(d2))))
    return (1.4826 * mad if mad > 0 else float(np.std(d2))) / math.sqrt(6.0)


def _still_suffix(y: np.ndarray, tol: float) -> int:
    """First index i such that y[i:] spans at most ``tol`` (the longest still final stretch)."""
    hi = np.maximum.accumulate(y[::-1])[::-1]
    lo = np.minimum.accumulate(y[::-1])[::-1]
    ok = (hi - lo) <= tol  # monotone: once true, true to the end
    return int(np.argmax(ok)) if ok.any() else len(y) - 1


def _max_rise(y: np.ndarray) -> float:
    """Largest rise of ``y`` above its running minimum."""
    return float(np.max(y - np.minimum.accumulate(y)))


# --------------------------------------------------------------------------------------
# Analysis


def hold_polytropic_index(rig: Rig | None) -> float:
    """k for the decay model: the rig's hold_polytropic_index (isothermal without a rig)."""
    return ISOTHERMAL if rig is None else float(rig.cylinder.hold_polytropic_index)


def analyse_log(log: Log, rig: Rig | None = None, **options) -> dict[str, list[LeakTest]]:
    """:func:`analyse_leak_test` on every actuator of ``log`` that holds a leak test, with k
    from the rig and the valve null from the log (``options`` override them)."""
    options.setdefault("polytropic_index", hold_polytropic_index(rig))
    if rig is None and log.valve_null_v is not None:
        options.setdefault("valve_null_v", log.valve_null_v)
    out = {}
    for name, act in log.actuators.items():
        try:
            out[name] = analyse_leak_test(act, rig, **options)
        except NotALeakTest:
            continue
    return out


def analyse_leak_test(act: ActuatorLog, rig: Rig | None, *, limit_percent_per_min: float = DEFAULT_LIMIT,
                      volume_m3: float | dict[str, float] | None = None, polytropic_index: float | None = None,
                      temperature_K: float | None = None, valve_null_v: float | None = None) -> list[LeakTest]:
    """One :class:`LeakTest` per chamber that the hold phase tests.

    ``volume_m3``: the chamber volume (one number for every tested chamber, or a dict keyed
    ``"chamber_p"``/``"chamber_n"``); without it the rig's chamber volume at the measured
    position is used, when the rig is given and the position logged. ``polytropic_index``
    defaults to isothermal (module docstring). ``temperature_K`` defaults to the rig's, else
    20 degC. Raises :class:`NotALeakTest` when the log holds no leak test.
    """
    if not limit_percent_per_min > 0:
        raise ValueError(f"limit_percent_per_min must be > 0, got {limit_percent_per_min}")
    null_v = valve_null_v if valve_null_v is not None else (rig.valve.null_V if rig is not None else None)
    null_tol = NULL_TOLERANCE_FRACTION * rig.valve.half_range_V if rig is not None else NULL_TOLERANCE_V
    hold = find_hold(act, valve_null_v=null_v, null_tolerance_v=null_tol)
    if isinstance(hold, str):
        raise NotALeakTest(hold)
    k = ISOTHERMAL if polytropic_index is None else float(polytropic_index)
    supply = rig.supply if rig is not None else Supply()
    temp = float(temperature_K) if temperature_K is not None else supply.temperature_K
    p_atm = supply.atmosphere_Pa if rig is not None else ATM_PA
    b = rig.valve.critical_pressure_ratio if rig is not None else Valve().critical_pressure_ratio
    supply_pa = None
    if act.has("supply_pressure"):
        sp = np.asarray(act["supply_pressure"][hold.start:], dtype=float)
        supply_pa = float(np.nanmean(sp)) if np.isfinite(sp).any() else None
    if supply_pa is None and rig is not None:
        supply_pa = rig.supply.supply_pressure_Pa
    tests = []
    for channel in hold.chambers:
        chamber = CHAMBERS[channel]
        volume, source = _volume(chamber, hold, rig, volume_m3)
        tests.append(_analyse_chamber(act, channel, hold, limit_percent_per_min, volume, source, k, temp, p_atm, b,
                                      supply_pa))
    return tests


def _volume(chamber: str, hold: HoldPhase, rig: Rig | None, given) -> tuple[float | None, str | None]:
    if isinstance(given, dict):
        given = given.get(chamber)
    if given is not None:
        if not given > 0:
            raise ValueError(f"volume_m3 must be > 0, got {given}")
        return float(given), "given"
    if rig is None or hold.position_m is None:
        return None, None
    c = rig.cylinder
    x = min(max(hold.position_m, 0.0), c.stroke_m)
    if chamber == "chamber_p":
        return c.dead_volume_p_m3 + c.area_p_m2 * x, f"rig '{rig.name}': chamber p at {x * 1e3:.1f} mm"
    return c.dead_volume_n_m3 + c.area_n_m2 * (c.stroke_m - x), f"rig '{rig.name}': chamber n at {x * 1e3:.1f} mm"


@dataclass
class _Fit:
    theta: float  # A / V, 1/m
    p0: float  # pressure at the decay onset, Pa
    onset: float  # decay onset t_d, s from the start of the hold
    sse: float


class _UnitDecay:
    """The unit decay curve tau(P) of dP/dtau = -k R T m_dot(1 m^2, P, P_atm) (eq. 1), tau = theta t."""

    def __init__(self, p_top: float, p_atm: float, temp: float, k: float, b: float):
        self.p_atm = p_atm
        self._k_rt, self._temp, self._b = k * R_AIR_J_PER_KG_K * temp, temp, b
        top = max(p_top - p_atm, 10.0)
        u = np.linspace(math.log(top), 0.0, 4000)  # ln(P - P_atm) from the top down to 1 Pa above atmosphere
        p = p_atm + np.exp(u)
        self.p = p  # descending
        self.c = self.c_of(p)  # -dP/dtau, Pa per (s/m)
        from scipy.integrate import cumulative_trapezoid  # lazily: scipy.integrate costs ~0.4 s to import

        self.tau = cumulative_trapezoid(-np.exp(u) / self.c, u, initial=0.0)  # ascending; dtau = -dP / c

    def c_of(self, q) -> np.ndarray:
        """-dP/dt per unit theta: k R T m_dot(A = 1 m^2, P -> P_atm), eq. (1)."""
        return self._k_rt * orifice_flow(1.0, np.atleast_1d(np.asarray(q, dtype=float)), self.p_atm, self._temp, self._b)

    def tau_at(self, p0: float) -> float:
        return float(np.interp(p0, self.p[::-1], self.tau[::-1]))

    def pressure(self, t: np.ndarray, theta: float, p0: float, onset: float, jac: bool = False):
        """P(t): P0 until ``onset``, then the decay through an orifice A = theta V; with ``jac``
        also dP/dtheta and dP/dP0 (from dP/dtau = -c(P): dP/dtheta = -c(P) s, dP/dP0 = c(P)/c(P0))."""
        s = np.maximum(t - onset, 0.0)
        if p0 <= self.p[-1]:
            flat = np.full(t.shape, p0)
            return (flat, np.zeros_like(flat), np.ones_like(flat)) if jac else flat
        tau = self.tau_at(p0) + theta * s
        pt = np.interp(tau, self.tau, self.p)
        if not jac:
            return pt
        ct = np.interp(tau, self.tau, self.c)
        c0 = float(self.c_of(p0)[0])
        return pt, -ct * s, ct / c0


def _bin(t: np.ndarray, p: np.ndarray, n_max: int) -> tuple[np.ndarray, np.ndarray]:
    if len(t) <= n_max:
        return t, p
    edges = np.linspace(0, len(t), n_max + 1).astype(int)
    counts = np.diff(edges)
    tb = np.add.reduceat(t, edges[:-1]) / counts
    pb = np.add.reduceat(p, edges[:-1]) / counts
    return tb, pb


class _OrificeFit:
    """Least-squares fit of the unit decay curve to one chamber's hold, for a given decay onset."""

    def __init__(self, t: np.ndarray, p: np.ndarray, curve: _UnitDecay, sigma: float, p_top: float):
        self.tb, self.pb = _bin(t, p, MAX_FIT_POINTS)
        self.curve, self.p_top = curve, p_top
        m = max(3, len(self.pb) // 50)
        self.p_first = float(np.mean(self.pb[:m]))
        self.scale = max(sigma, 1e-6 * (self.p_first - curve.p_atm), 1.0)
        self.drop = self.p_first - float(np.mean(self.pb[-m:]))
        c0 = float(curve.c_of(self.p_first)[0])
        self.theta_ref = max(self.drop, 3.0 * self.scale) / max(t[-1], 1e-9) / max(c0, 1e-30)
        self.cache: dict[float, _Fit] = {}

    def at(self, onset: float) -> _Fit:
        onset = float(onset)
        if onset in self.cache:
            return self.cache[onset]
        tb, pb, sc, tr = self.tb, self.pb, self.scale, self.theta_ref

        def residuals(q):
            return (self.curve.pressure(tb, q[0] * tr, self.p_first + q[1] * sc, onset) - pb) / sc

        def jacobian(q):
            _, d_theta, d_p0 = self.curve.pressure(tb, q[0] * tr, self.p_first + q[1] * sc, onset, jac=True)
            return np.column_stack((d_theta * tr / sc, d_p0))

        head = pb[tb <= onset] if onset > 0 else pb[:1]
        q1 = (float(np.mean(head)) - self.p_first) / sc
        lo = [0.0, (self.curve.p[-1] - self.p_first) / sc]
        hi = [np.inf, (self.p_top - self.p_first) / sc]
        best = None
        # From the decay's own scale, a tenth and ten times it; delayed onsets start from the plain fit.
        starts = (1.0, 0.1, 10.0) if not self.cache else (self.cache[0.0].theta / tr,)
        for q0 in starts:
            from scipy.optimize import least_squares  # lazily: ~0.5 s to import

            r = least_squares(residuals, [q0, min(max(q1, lo[1]), hi[1])], jac=jacobian, bounds=(lo, hi), method="trf")
            if best is None or r.cost < best.cost:
                best = r
            if self.drop <= 3.0 * sc or best.cost <= 0.6 * len(pb):  # fits to the noise (or no decay): done
                break
        fit = _Fit(float(best.x[0] * tr), float(self.p_first + best.x[1] * sc), onset, float(2.0 * best.cost * sc**2))
        self.cache[onset] = fit
        return fit

    def best(self) -> tuple[_Fit, _Fit]:
        """The fit with the decay from the start, and the best over delayed onsets (grid, then refined)."""
        from scipy.optimize import minimize_scalar  # lazily: ~0.5 s to import

        plain = self.at(0.0)
        grid = np.linspace(0.0, 0.5 * self.tb[-1], KNEE_CANDIDATES)
        fits = [plain] + [self.at(o) for o in grid[1:]]
        i = int(np.argmin([f.sse for f in fits]))
        best = fits[i]
        if i > 0:
            step = grid[1] - grid[0]
            r = minimize_scalar(lambda o: self.at(o).sse, bounds=(max(grid[i] - step, 0.0), grid[i] + step),
                                method="bounded", options={"xatol": max(step / 100, 1e-3)})
            cand = self.at(float(r.x))
            best = cand if cand.sse < best.sse else best
        return plain, best


def _fit_exponential(t: np.ndarray, gauge: np.ndarray, onset: float, scale: float) -> float | None:
    """Rate lambda of gauge = G0 exp(-lambda (t - t_d)) after the onset; None if it does not decay."""
    tb, gb = _bin(t, gauge, MAX_FIT_POINTS)
    g0 = float(np.mean(gb[: max(3, len(gb) // 50)]))
    if g0 <= 0:
        return None
    lam_ref = max(g0 - float(np.mean(gb[-max(3, len(gb) // 50):])), scale) / g0 / max(t[-1], 1e-9)

    def residuals(q):
        return (g0 * (1 + q[1] * scale / g0) * np.exp(-q[0] * lam_ref * np.maximum(tb - onset, 0.0)) - gb) / scale

    from scipy.optimize import least_squares  # lazily: ~0.5 s to import

    r = least_squares(residuals, [1.0, 0.0], bounds=([0.0, -np.inf], [np.inf, np.inf]), method="trf")
    lam = float(r.x[0] * lam_ref)
    return lam if lam > 0 else None


def _endpoints(t: np.ndarray, p: np.ndarray) -> tuple[float, float, float]:
    """Start and end pressure and the 1-sigma uncertainty of their difference: straight lines
    through the first and last 2 % of the hold (>= 10 samples), evaluated at its ends, so noise
    averages out and a trend does not bias them. The lines' residuals give the uncertainty,
    inflated for their correlation (lag-1 autocorrelation -> effective sample count)."""
    m = min(max(10, len(t) // 50), max(2, len(t) // 4))

    def at(ts, ps, where):
        if np.ptp(ts) <= 0 or len(ts) < 3:
            return float(np.mean(ps)), float(np.std(ps))
        x = ts - where
        coef = np.polyfit(x, ps, 1)
        r = ps - np.polyval(coef, x)
        rr = float(np.dot(r, r))
        rho = min(max(float(np.dot(r[1:], r[:-1])) / rr, 0.0), 0.99) if rr > 0 else 0.0
        sxx = float(np.sum((x - x.mean()) ** 2))
        var = rr / max(len(r) - 2, 1) * (1.0 / len(x) + x.mean() ** 2 / sxx)  # variance of the intercept at ``where``
        return float(coef[1]), math.sqrt(var * (1 + rho) / (1 - rho))

    (p0, s0), (p1, s1) = at(t[:m], p[:m], t[0]), at(t[-m:], p[-m:], t[-1])
    return p0, p1, math.hypot(s0, s1)


def _analyse_chamber(act, channel, hold, limit, volume, volume_source, k, temp, p_atm, b, supply_pa) -> LeakTest:
    chamber = CHAMBERS[channel]
    t_all = np.asarray(act.time_s, dtype=float)[hold.start:]
    p_all = np.asarray(act[channel], dtype=float)[hold.start:]
    ok = np.isfinite(p_all)
    t0 = float(t_all[0])
    t, p = t_all[ok] - t0, p_all[ok]
    notes: list[str] = []
    if (~ok).any():
        notes.append(f"{int((~ok).sum())} missing samples skipped")
    sigma = _noise(p)
    duration = float(t[-1] - t[0])
    p_start, p_end, sigma_drop = _endpoints(t, p)
    gauge_start = p_start - p_atm
    rate = (p_start - p_end) / duration  # Pa/s, positive when the pressure falls
    sigma_rate = sigma_drop / duration
    sigma_percent = sigma_rate * 60.0 / gauge_start * 100.0
    percent = rate * 60.0 / gauge_start * 100.0

    p_top = p_atm + 1.5 * (max(float(np.max(p)), p_start) - p_atm) + 10 * sigma
    curve = _UnitDecay(p_top, p_atm, temp, k, b)
    plain, fit = _OrificeFit(t, p, curve, sigma, p_top).best()
    if not fit.sse < KNEE_GAIN * plain.sse:
        fit = plain
    model = curve.pressure(t, fit.theta, fit.p0, fit.onset)
    resid = p - model
    sst = float(np.sum((p - p.mean()) ** 2))
    r2 = 1.0 - float(np.sum(resid**2)) / sst if sst > 0 else 0.0
    # The decay's shape says something only when it spans a good part of the pressure range (a drop
    # of a few mbar is straight whatever leaks); then a fixed orifice should leave no more than the
    # sensor's noise and at most 1 % of the drop.
    drop = p_start - p_end
    shaped = drop > SHAPE_MIN_DROP_FRACTION * gauge_start
    misfit = shaped and float(np.std(resid)) > max(2.0 * sigma, SHAPE_MAX_RESIDUAL_FRACTION * drop)
    significant = rate > 3.0 * sigma_rate and fit.theta > 0
    initial = fit.theta * float(curve.c_of(fit.p0)[0]) * 60.0 / (fit.p0 - p_atm) * 100.0 if fit.p0 > p_atm else None

    lam = _fit_exponential(t, p - p_atm, fit.onset, max(sigma, 1.0)) if significant else None
    time_constant = 1.0 / lam if lam else None

    area_mm2 = flow = None
    if volume is not None:
        area_m2 = fit.theta * volume
        area_mm2 = area_m2 * 1e6
    reference = supply_pa if supply_pa is not None else p_start
    if volume is not None:
        m_dot = float(orifice_flow(area_m2, reference, p_atm, temp, b))  # eq. (1), kg/s
        flow = m_dot / STANDARD_AIR_KG_PER_M3 * 1e3 * 60.0  # l/min of standard air (see STANDARD_AIR_KG_PER_M3)
        if supply_pa is None:
            notes.append(f"no supply pressure known: leak flow quoted at the start pressure {(p_start - p_atm) / 1e5:.2f} bar(g)")
    else:
        notes.append("chamber volume unknown: leak given as A/V only (pass volume_m3 for the orifice area"
                     + (", or log the position)" if hold.position_m is None else ")"))

    passed = percent <= limit
    if rate < -3.0 * sigma_rate:
        notes.append(f"pressure rises by {(p_end - p_start) / 1e3:.2f} kPa over the hold: air flows in (a valve passing "
                     "supply air, or the gas warming after an expansion), the test is inconclusive")
    elif not significant:
        notes.append(f"no measurable decay (below 3 sigma = {3 * sigma_percent:.3g} %/min)")
    if duration < SHORT_HOLD_S:
        notes.append(f"short hold ({duration:.1f} s): a slow leak and the thermal settling after a fill are hard to "
                     f"tell apart in less than {SHORT_HOLD_S:g} s")
    if 3.0 * sigma_percent > 0.5 * limit:
        notes.append(f"noisy: the decay rate is known to +-{sigma_percent:.3g} %/min (1 sigma), "
                     f"comparable with the limit {limit:g} %/min")
    if fit.onset > 0:
        notes.append(f"the decay starts {fit.onset:.1f} s into the hold (at {t0 + fit.onset:.1f} s): the chamber was "
                     "still connected (supply or a valve) before")
    if significant and misfit:
        notes.append(f"the decay does not follow a fixed orifice (R^2 {r2:.3f}, residuals "
                     f"{np.std(resid) / drop:.1%} of the drop): the leak may change with pressure "
                     "(a crack or a seal lip that closes as the pressure falls), the gas may cool in a fast decay, "
                     "or the sensor may be offset")
    elif significant and r2 < MIN_R2 and not shaped:
        notes.append(f"fit R^2 {r2:.3f} is low because the decay ({drop / 1e3:.3g} kPa) is small against the sensor's "
                     f"noise and wander ({np.std(resid) / 1e3:.2g} kPa rms); A/V rests on the mean slope")
    if p_end - p_atm < 0.1 * gauge_start:
        notes.append(f"the chamber emptied ({(p_end - p_atm) / 1e5:.3f} bar(g) at the end): the mean rate understates "
                     f"the leak; the decay at its start was {initial:.3g} %/min" if initial is not None else
                     "the chamber emptied")
    if k != ISOTHERMAL:
        notes.append(f"decay modelled with polytropic index {k:g} (isothermal would give a {k:g} x larger area)")

    def f(v):
        return None if v is None or not math.isfinite(v) else float(v)

    return LeakTest(
        chamber=chamber, start_pressure_Pa=float(p_start), end_pressure_Pa=float(p_end), duration_s=duration,
        decay_rate_Pa_per_s=float(rate), decay_percent_per_min=float(percent), time_constant_s=f(time_constant),
        leak_area_mm2=f(area_mm2), leak_flow_at_supply_l_per_min=f(flow), volume_m3=f(volume),
        limit_percent_per_min=float(limit), passed=bool(passed), fit_r2=float(r2), notes=notes,
        start_s=t0, end_s=float(t_all[-1]), samples=int(len(t)), area_per_volume_per_m=float(fit.theta),
        initial_decay_percent_per_min=f(initial), decay_uncertainty_percent_per_min=f(sigma_percent),
        decay_onset_s=(t0 + fit.onset) if fit.onset > 0 else None, pressure_noise_Pa=float(sigma),
        polytropic_index=k, temperature_K=temp, leak_flow_reference_pressure_Pa=f(reference) if volume else None,
        volume_source=volume_source,
    )
