"""Logs of the independent plant: profiles, injected faults, sensors, ground truth.

    log, truth = simulate_log(rig, LogSpec(profile="track", duration_s=20, seed=3,
                                           faults=(Fault("leakage", "chamber_p", "external", 8.0, 0.1e-6),)))

Profiles (parameters drawn from the log's seed, so logs of one rig differ):
  square      open loop: null +- A, A 20-50 % of the half range, 0.3-1 Hz
  sine        open loop: null + A sin(2 pi f t), A 20-50 % of the half range, 0.2-1 Hz
  track       closed loop: point-to-point moves between random targets in 10-90 % of the stroke,
              dwells 0.8-3 s
  track-sine  closed loop: sine tracking about mid-stroke, 20-40 % of the stroke, 0.2-0.6 Hz (slower where the valve is slow)
Closed-loop logs draw their controller gains within 0.7-1.3 x the rig's tuning. Every log
starts after a 5 s closed-loop hold at its start position (not logged), so it begins at
rest in force balance.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pneudiag.logdata import ActuatorLog, Log

from . import plant
from .rigs import ForeignRig

PROFILES = ("square", "sine", "track", "track-sine")
CLOSED_LOOP = ("track", "track-sine")
WARMUP_S = 5.0  # long enough for the chambers to reach their mean pressures through the valve
SUBSTEPS = 16  # 16 kHz inside 1 kHz logging
SENSOR_CHANNELS = plant.SENSORS

# Units of the truth's magnitude, as CONTRACT §3 states sizes (name, SI per unit).
_UNITS = {"position": ("mm", 1e-3), "pressure_p": ("kPa", 1e3), "pressure_n": ("kPa", 1e3), "acceleration": ("m/s^2", 1.0)}


@dataclass(frozen=True)
class Fault:
    cls: str
    component: str
    kind: str
    onset_s: float
    size_si: float | None = None  # None for stuck faults
    ramp_s: float = 0.0

    def fraction(self, t: np.ndarray) -> np.ndarray:
        if self.ramp_s > 0:
            return np.clip((t - self.onset_s) / self.ramp_s, 0.0, 1.0)
        return (t >= self.onset_s).astype(float)

    def unit(self) -> tuple[str, float] | None:
        if self.size_si is None:
            return None
        if self.cls == "sensor":
            if self.kind in ("gain", "dropout"):
                return "%", 0.01
            name, scale = _UNITS[self.component]
            return (name + "/s", scale) if self.kind == "drift" else (name, scale)
        if self.cls == "leakage":
            return "mm^2", 1e-6
        if self.cls == "supply":
            return "kPa", 1e3
        if self.kind == "null_shift":
            return "V", 1.0
        return "%", 0.01

    def truth(self) -> dict:
        u = self.unit()
        return {"class": self.cls, "component": self.component, "kind": self.kind, "onset_s": self.onset_s,
                "ramp_s": self.ramp_s, "magnitude": None if u is None else round(self.size_si / u[1], 9),
                "unit": None if u is None else u[0], "magnitude_si": self.size_si}

    @property
    def label(self) -> str:
        return f"{self.cls}/{self.component}/{self.kind}"


@dataclass(frozen=True)
class LogSpec:
    profile: str = "track"
    duration_s: float = 20.0
    seed: int = 0
    faults: tuple[Fault, ...] = field(default_factory=tuple)
    rate_hz: float = 1000.0
    start_position: float | None = None  # fraction of the stroke; None: drawn


def nominal_faults(rig: ForeignRig) -> list[tuple[str, str, str, float | None]]:
    """The detection benchmark's fault list at its nominal sizes, scaled to this rig's hardware
    as ``benchmarks/detection.py`` scales them (leaks 5 % of the valve's full opening, null
    shift 5 % of the command range, position bias 1 % of the stroke)."""
    np_ = rig.nameplate
    leak = 0.05 * rig.valve_max_area_m2
    null = 0.05 * (np_.command_max_V - np_.command_min_V)
    pos_bias = 0.01 * np_.stroke_m
    return [
        ("sensor", "position", "bias", pos_bias), ("sensor", "pressure_p", "bias", 30e3),
        ("sensor", "pressure_n", "bias", -30e3), ("sensor", "acceleration", "bias", 3.0),
        ("sensor", "position", "stuck", None), ("sensor", "pressure_p", "stuck", None),
        ("sensor", "pressure_n", "stuck", None), ("sensor", "acceleration", "stuck", None),
        ("sensor", "position", "drift", pos_bias / 5), ("sensor", "pressure_p", "drift", 6e3),
        ("sensor", "pressure_p", "gain", 0.1), ("sensor", "acceleration", "gain", 0.3),
        ("sensor", "pressure_n", "noise", 5e3), ("sensor", "position", "noise", 10 * rig.position_noise_m),
        ("sensor", "pressure_p", "dropout", 0.2), ("sensor", "position", "dropout", 0.2),
        ("valve", "valve", "gain_loss", 0.3), ("valve", "valve", "null_shift", null), ("valve", "valve", "stuck", None),
        ("leakage", "chamber_p", "external", leak), ("leakage", "chamber_n", "external", leak),
        ("leakage", "piston_seal", "internal", leak),
        ("supply", "supply", "pressure_drop", 100e3), ("friction", "cylinder", "increase", 1.0),
    ]


def _drive(rig: ForeignRig, profile: str, t: np.ndarray, rng: np.random.Generator) -> tuple[bool, np.ndarray, dict]:
    np_ = rig.nameplate
    L, half, null = np_.stroke_m, np_.half_range_V, np_.null_V
    if profile == "square":
        a, f = rng.uniform(0.2, 0.5) * half, rng.uniform(0.3, 1.0)
        return False, null + a * np.where(np.sin(2 * np.pi * f * t) >= 0, 1.0, -1.0), {"amplitude_V": a, "frequency_Hz": f}
    if profile == "sine":
        a, f = rng.uniform(0.2, 0.5) * half, rng.uniform(0.2, 1.0)
        return False, null + a * np.sin(2 * np.pi * f * t), {"amplitude_V": a, "frequency_Hz": f}
    if profile == "track-sine":
        a = rng.uniform(0.2, 0.4) * L
        f = min(rng.uniform(0.2, 0.6), 0.35 * rig.full_speed_m_per_s / (2 * np.pi * a))  # within the valve's speed
        return True, 0.5 * L + a * np.sin(2 * np.pi * f * t), {"amplitude_m": a, "frequency_Hz": f}
    if profile == "track":
        ref = np.empty_like(t)
        start = 0.0
        while start <= t[-1]:
            end = start + rng.uniform(0.8, 3.0)
            ref[(t >= start) & (t < end)] = rng.uniform(0.1, 0.9) * L
            start = end
        return True, ref, {}
    if profile == "hold":  # commissioning's step test: the reference at mid-stroke
        return True, np.full_like(t, 0.5 * L), {}
    raise ValueError(f"unknown profile '{profile}' (one of {', '.join(PROFILES)})")


def commission(rig: ForeignRig, max_tries: int = 10) -> ForeignRig:
    """Detune the rig's position loop as a commissioning engineer would: a step from 30 % to
    the middle of the stroke with the gains at the top of the per-log range (1.3 x), and the
    gains lowered by a quarter until the loop does not oscillate: over the last second of
    3 s the piston stays within 2 % of the stroke (stick-slip hunting of a millimetre or
    two is left, as on real rigs) and the command is off its rails."""
    from dataclasses import replace

    np_ = rig.nameplate
    for _ in range(max_tries):
        hot = replace(rig, kp_V_per_m=1.3 * rig.kp_V_per_m, ki_V_per_m_s=1.3 * rig.ki_V_per_m_s,
                      kd_V_s_per_m=1.3 * rig.kd_V_s_per_m)
        log, _, st = simulate_log(hot, LogSpec("hold", 3.0, 0, start_position=0.3), return_states=True, _fixed_gains=True)
        cmd = log.actuator()["valve_cmd"][-1000:]
        railed = np.mean((cmd <= np_.command_min_V + 1e-9) | (cmd >= np_.command_max_V - 1e-9))
        if np.ptp(st[-1000:, plant.X]) < 0.02 * np_.stroke_m and railed < 0.05:
            return rig
        rig = replace(rig, kp_V_per_m=0.75 * rig.kp_V_per_m, ki_V_per_m_s=0.75 * rig.ki_V_per_m_s,
                      kd_V_s_per_m=0.75 * rig.kd_V_s_per_m)
    return rig


def _initial_state(rig: ForeignRig, x0: float) -> np.ndarray:
    """Chambers at the pressures that balance the load with the valve at null (roughly); the
    closed-loop warm-up settles the rest."""
    y = np.zeros(plant.N_STATES)
    ps = rig.regulator_Pa
    pm = 0.5 * (ps + plant.P_ATM)
    pn = pm
    pp = (pn * rig.area_n_m2 + plant.P_ATM * (rig.area_p_m2 - rig.area_n_m2) - rig.load_force_N) / rig.area_p_m2
    pp = min(max(pp, plant.P_ATM + 1e3), ps - 1e3)
    y[plant.X], y[plant.PP], y[plant.PN], y[plant.PTP], y[plant.PTN], y[plant.PS] = x0, pp, pn, pp, pn, ps
    return y


def simulate_log(rig: ForeignRig, spec: LogSpec, *, return_states: bool = False, _fixed_gains: bool = False):
    """A log of ``spec`` on ``rig`` (a pneudiag ``Log``) and its ground truth (JSON-ready)."""
    if spec.profile not in PROFILES + ("hold",):
        raise ValueError(f"unknown profile '{spec.profile}' (one of {', '.join(PROFILES)})")
    rng = np.random.default_rng(np.random.SeedSequence([0xF0E1, rig.seed, spec.seed]))
    np_ = rig.nameplate
    dt = 1.0 / spec.rate_hz
    n_warm = int(round(WARMUP_S / dt))
    n = int(round(spec.duration_s / dt)) + 1
    t = np.arange(n) * dt
    N = n_warm + n
    x0 = (spec.start_position if spec.start_position is not None else rng.uniform(0.2, 0.8)) * np_.stroke_m
    closed_loop, values, drive_info = _drive(rig, spec.profile, t, rng)
    drive = np.concatenate([np.full(n_warm, x0), values])
    closed = np.concatenate([np.ones(n_warm, dtype=np.bool_), np.full(n, closed_loop, dtype=np.bool_)])
    gain_factor = rng.uniform(0.7, 1.3) if closed_loop and not _fixed_gains else 1.0
    pole = float(np.exp(-2 * np.pi * rig.velocity_filter_hz * dt))
    ctrl = np.array([rig.kp_V_per_m * gain_factor, rig.ki_V_per_m_s * gain_factor, rig.kd_V_s_per_m * gain_factor, pole,
                     np_.null_V, np_.command_min_V, np_.command_max_V, rig.null_true_V, np_.half_range_V,
                     0.3 * np_.half_range_V / max(rig.ki_V_per_m_s, 1e-9)])
    # Fault inputs on the whole run (warm-up included, faults only after it).
    tt = np.concatenate([np.full(n_warm, -1.0), t])
    F = np.zeros((N, plant.N_FAULTS))
    F[:, plant.F_GAIN] = 1.0
    F[:, plant.F_FRICTION] = 1.0
    null_shift = np.zeros(N)
    spool_stuck = np.zeros(N, dtype=np.bool_)
    gain = np.ones((plant.N_SENSORS, N))
    offset = np.zeros((plant.N_SENSORS, N))
    noise = rng.standard_normal((plant.N_SENSORS, N)) * rig.noise_std()[:, None]
    stuck = np.zeros((plant.N_SENSORS, N), dtype=np.bool_)
    drop = np.zeros((plant.N_SENSORS, N), dtype=np.bool_)
    for f in spec.faults:
        frac = f.fraction(tt)
        on = tt >= f.onset_s
        if f.cls == "sensor":
            c = SENSOR_CHANNELS.index(f.component)
            if f.kind == "bias":
                offset[c] += f.size_si * frac
            elif f.kind == "drift":
                offset[c] += f.size_si * np.maximum(tt - f.onset_s, 0.0)
            elif f.kind == "gain":
                gain[c] *= 1.0 + f.size_si * frac
            elif f.kind == "stuck":
                stuck[c] |= on
            elif f.kind == "noise":
                noise[c] += f.size_si * frac * rng.standard_normal(N)
            elif f.kind == "dropout":
                drop[c] |= on & (rng.random(N) < f.size_si)
            else:
                raise ValueError(f"unknown sensor fault kind '{f.kind}'")
        elif f.label == "valve/valve/gain_loss":
            F[:, plant.F_GAIN] *= 1.0 - f.size_si * frac
        elif f.label == "valve/valve/null_shift":
            null_shift += f.size_si * frac
        elif f.label == "valve/valve/stuck":
            spool_stuck |= on
        elif f.cls == "leakage":
            col = {"chamber_p": plant.F_LEAK_P, "chamber_n": plant.F_LEAK_N, "piston_seal": plant.F_LEAK_INT}[f.component]
            F[:, col] += plant.C_PER_AREA * f.size_si * frac
        elif f.label == "supply/supply/pressure_drop":
            F[:, plant.F_SUPPLY_DROP] += f.size_si * frac
        elif f.label == "friction/cylinder/increase":
            F[:, plant.F_FRICTION] *= 1.0 + f.size_si * frac
        else:
            raise ValueError(f"fault {f.label} is not simulated by the foreign plant")
    lo, hi, step = rig.sensor_ranges()
    cmd_step = (np_.command_max_V - np_.command_min_V) / 2.0 ** rig.command_bits
    meas, command, states = plant.run(
        _initial_state(rig, x0), rig.vector(), dt, SUBSTEPS, closed, drive, ctrl, null_shift, spool_stuck, F,
        gain, offset, noise, stuck, drop, lo, hi, step, rig.accel_hz, cmd_step)
    meas, command, states = meas[:, n_warm:], command[n_warm:], states[n_warm:]
    signals = {"valve_cmd": command}
    for c, ch in enumerate(SENSOR_CHANNELS):
        signals[ch] = meas[c]
    name = "axis-1"
    metadata = {"rig": rig.name, "actuator": name, "valve_null_V": f"{np_.null_V:g}", "sample_rate_Hz": f"{spec.rate_hz:g}",
                "generator": "benchmarks.foreign", "profile": spec.profile, "seed": str(spec.seed)}
    log = Log(source="<foreign plant>", time_s=t, actuators={name: ActuatorLog(name, t, signals)}, metadata=metadata)
    truth = {"schema": "pneudiag.truth/1", "rig": rig.name, "profile": spec.profile, "closed_loop": closed_loop,
             "seed": spec.seed, "duration_s": float(t[-1]), "sample_rate_Hz": spec.rate_hz, "actuators": [name],
             "faults": [dict(f.truth(), actuator=name) for f in spec.faults], "healthy": not spec.faults,
             "drive": drive_info, "controller_gain_factor": gain_factor}
    if return_states:
        return log, truth, states
    return log, truth
