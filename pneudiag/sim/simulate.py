"""Run the nonlinear model with injected faults and write what the rig's sensors would log."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from ..errors import UsageError
from ..logdata import ActuatorLog, Log
from ..model.actuator import F_FRICTION, F_GAIN, F_LEAK_INT, F_LEAK_N, F_LEAK_P, F_SUPPLY_DROP, HEALTHY, ActuatorModel
from ..model.params import Rig
from . import kernel
from .faultspec import FaultSpec
from .profiles import CLOSED_LOOP, LEAK_TEST_FILL_S, PROFILES, make_drive

DEFAULT_CHANNELS = ("valve_cmd", "position", "pressure_p", "pressure_n", "acceleration")
SIMULATED_CHANNELS = DEFAULT_CHANNELS + ("supply_pressure",)
WARMUP_S = 1.5  # closed-loop hold at the start position, so a log starts from rest in force balance

# Position loop of the simulated controller (see kernel.run): a P controller with velocity feedback.
KP_V_PER_M = 150.0
KV_V_S_PER_M = 4.0
VELOCITY_FILTER_HZ = 40.0


@dataclass(frozen=True)
class SimConfig:
    profile: str = "square"
    duration_s: float = 10.0
    rate_hz: float = 1000.0
    amplitude_v: float = 0.6
    frequency_hz: float = 0.5
    span: float = 0.8
    actuators: int = 1
    seed: int = 0
    start_position: float = 0.5  # fraction of the stroke
    faults: tuple[FaultSpec, ...] = field(default_factory=tuple)
    channels: tuple[str, ...] = DEFAULT_CHANNELS

    def actuator_names(self) -> list[str]:
        return [f"axis-{i + 1}" for i in range(self.actuators)]

    def check(self) -> None:
        if self.profile not in PROFILES:
            raise UsageError(f"unknown profile '{self.profile}' (one of {', '.join(PROFILES)})")
        if self.duration_s <= 0 or self.rate_hz <= 0:
            raise UsageError("--duration and --rate must be > 0")
        if not 1 <= self.actuators <= 64:
            raise UsageError("--actuators must be between 1 and 64")
        if not 0 < self.span <= 1:
            raise UsageError("--span is a fraction of the stroke, between 0 and 1")
        unknown = set(self.channels) - set(SIMULATED_CHANNELS)
        if unknown:
            raise UsageError(f"cannot simulate channel(s) {', '.join(sorted(unknown))} (choose from {', '.join(SIMULATED_CHANNELS)})")
        names = self.actuator_names()
        for f in self.faults:
            if f.actuator is not None and f.actuator not in names:
                raise UsageError(f"--fault {f.label()}: no actuator '{f.actuator}' (have {', '.join(names)})")
            if f.cls == "sensor" and f.component not in self.channels:
                raise UsageError(f"--fault {f.label()}: the log has no {f.component} channel (add it with --channels)")
            if f.onset_s > self.duration_s:
                raise UsageError(f"--fault {f.label()}: onset after the end of the log ({self.duration_s:g} s)")


@dataclass
class _Inputs:
    """Per-sample fault arrays for one actuator, in the kernel's layout."""

    null_shift: np.ndarray
    spool_stuck: np.ndarray
    plant: np.ndarray  # (n, 6)
    gain: np.ndarray  # (5, n)
    offset: np.ndarray
    noise: np.ndarray
    stuck: np.ndarray
    drop: np.ndarray


def _sensor_noise_std(rig: Rig) -> np.ndarray:
    s = rig.sensors
    return np.array([s.position_noise_m, s.pressure_noise_Pa, s.pressure_noise_Pa,
                     s.acceleration_noise_m_per_s2, s.pressure_noise_Pa])


def _sensor_resolution(rig: Rig) -> np.ndarray:
    s = rig.sensors
    return np.array([s.position_resolution_m, s.pressure_resolution_Pa, s.pressure_resolution_Pa,
                     s.acceleration_resolution_m_per_s2, s.pressure_resolution_Pa])


def _build_inputs(rig: Rig, t: np.ndarray, faults: list[FaultSpec], rng: np.random.Generator) -> _Inputs:
    n = len(t)
    inputs = _Inputs(
        null_shift=np.zeros(n), spool_stuck=np.zeros(n, dtype=bool), plant=np.tile(HEALTHY.vector(), (n, 1)),
        gain=np.ones((5, n)), offset=np.zeros((5, n)),
        noise=rng.standard_normal((5, n)) * _sensor_noise_std(rig)[:, None],
        stuck=np.zeros((5, n), dtype=bool), drop=np.zeros((5, n), dtype=bool),
    )
    for f in faults:
        frac = f.fraction(t)
        on = t >= f.onset_s
        if f.cls == "sensor":
            c = kernel.SENSOR_ORDER.index(f.component)
            if f.kind == "bias":
                inputs.offset[c] += f.size_si * frac
            elif f.kind == "drift":
                inputs.offset[c] += f.size_si * np.maximum(t - f.onset_s, 0.0)
            elif f.kind == "gain":
                inputs.gain[c] *= 1.0 + f.size_si * frac
            elif f.kind == "stuck":
                inputs.stuck[c] |= on
            elif f.kind == "noise":
                inputs.noise[c] += f.size_si * frac * rng.standard_normal(n)
            elif f.kind == "dropout":
                inputs.drop[c] |= on & (rng.random(n) < f.size_si)
        elif f.cls == "valve":
            if f.kind == "gain_loss":
                inputs.plant[:, F_GAIN] *= 1.0 - f.size_si * frac
            elif f.kind == "null_shift":
                inputs.null_shift += f.size_si * frac
            elif f.kind == "stuck":
                inputs.spool_stuck |= on
        elif f.cls == "leakage":
            col = {"chamber_p": F_LEAK_P, "chamber_n": F_LEAK_N, "piston_seal": F_LEAK_INT}[f.component]
            inputs.plant[:, col] += f.size_si * frac
        elif f.cls == "supply":
            inputs.plant[:, F_SUPPLY_DROP] += f.size_si * frac
        elif f.cls == "friction":
            inputs.plant[:, F_FRICTION] *= 1.0 + f.size_si * frac
    return inputs


def _healthy_inputs(rig: Rig, n: int) -> _Inputs:
    return _build_inputs(rig, np.zeros(n) - 1.0, [], np.random.default_rng(0)) if n else None


def _controller(model: ActuatorModel, dt: float) -> np.ndarray:
    pole = float(np.exp(-2 * np.pi * VELOCITY_FILTER_HZ * dt))
    return np.array([KP_V_PER_M, KV_V_S_PER_M, pole, model.null_v, model.command_min_v, model.command_max_v, model.half_range_v])


def _settle(model: ActuatorModel, x0: float, dt: float, substeps: int) -> np.ndarray:
    """State after holding ``x0`` in closed loop for WARMUP_S with noiseless sensors."""
    n = int(round(WARMUP_S / dt))
    pp, pn = model.equilibrium_pressures()
    y0 = np.array([pp, pn, x0, 0.0, 0.0])
    quiet = _healthy_inputs(model.rig, n)
    quiet.noise[:] = 0.0
    _, states, _, _ = kernel.run(
        y0, model.params, dt, substeps, True, np.full(n, x0), _controller(model, dt), quiet.null_shift,
        quiet.spool_stuck, quiet.plant, quiet.gain, quiet.offset, quiet.noise, quiet.stuck, quiet.drop,
        np.zeros(5))
    y = states[-1].copy()
    y[3] = 0.0
    return y


def simulate(rig: Rig, cfg: SimConfig) -> tuple[Log, dict]:
    """A log of ``cfg`` on ``rig`` and its ground truth (JSON-ready dict)."""
    cfg.check()
    if cfg.profile == "leak-test":
        # A hold outlasts the chambers' thermal time constant many times over: its air follows
        # the rig's hold index (isothermal by default), as engine.leaktest analyses it.
        rig = rig.with_(cylinder=dataclasses.replace(rig.cylinder, polytropic_index=rig.cylinder.hold_polytropic_index))
    model = ActuatorModel(rig)
    dt = 1.0 / cfg.rate_hz
    n = int(round(cfg.duration_s * cfg.rate_hz)) + 1
    t = np.arange(n) * dt
    substeps = model.substeps(dt)
    names = cfg.actuator_names()
    streams = np.random.SeedSequence(cfg.seed).spawn(len(names))
    y_start = _settle(model, cfg.start_position * rig.cylinder.stroke_m, dt, substeps)
    actuators, truth_faults = {}, []
    for i, (name, seq) in enumerate(zip(names, streams)):
        rng = np.random.default_rng(seq)
        mine = [f for f in cfg.faults if (f.actuator or names[0]) == name]
        drive = make_drive(cfg.profile, t, null_v=rig.valve.null_V, stroke_m=rig.cylinder.stroke_m,
                           amplitude_v=rig.valve.half_range_V if cfg.profile == "leak-test" else cfg.amplitude_v, frequency_hz=cfg.frequency_hz, span=cfg.span,
                           phase=i / len(names), rng=rng)
        inp = _build_inputs(rig, t, mine, rng)
        if cfg.profile == "leak-test":
            inp.plant[t >= LEAK_TEST_FILL_S, F_GAIN] = 0.0  # ports blocked: the valve passes nothing
        meas, _states, _acc, command = kernel.run(
            y_start, model.params, dt, substeps, drive.closed_loop, drive.values, _controller(model, dt),
            inp.null_shift, inp.spool_stuck, inp.plant, inp.gain, inp.offset, inp.noise, inp.stuck, inp.drop,
            _sensor_resolution(rig))
        signals = {"valve_cmd": command}
        for c, channel in enumerate(kernel.SENSOR_ORDER):
            if channel in cfg.channels:
                signals[channel] = meas[c]
        signals = {ch: signals[ch] for ch in cfg.channels if ch in signals}
        actuators[name] = ActuatorLog(name, t, signals)
        truth_faults += [dict(f.truth(), actuator=name) for f in mine]
    metadata = {"rig": rig.name, "valve_null_V": f"{rig.valve.null_V:g}", "sample_rate_Hz": f"{cfg.rate_hz:g}",
                "generator": "pneudiag simulate", "profile": cfg.profile, "seed": str(cfg.seed)}
    if len(names) == 1:
        metadata["actuator"] = names[0]
    log = Log(source="<simulated>", time_s=t, actuators=actuators, metadata=metadata)
    truth = {
        "schema": "pneudiag.truth/1", "rig": rig.name, "profile": cfg.profile,
        "closed_loop": cfg.profile in CLOSED_LOOP, "seed": cfg.seed, "duration_s": float(t[-1]),
        "sample_rate_Hz": cfg.rate_hz, "actuators": names, "faults": truth_faults,
        "healthy": not truth_faults,
    }
    return log, truth
