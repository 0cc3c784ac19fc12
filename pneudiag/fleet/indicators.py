"""Health indicators: the size of every parametric fault, fitted on every log, alarm or not.

For each indicator the isolation stage's fault-augmented filter (engine.isolate) is run over
a window of the log with the fault's size as a free state; its estimate and the filter's
posterior standard deviation are the indicator and its uncertainty. A healthy actuator gives
sizes near zero with a small spread; a slowly growing leak gives a series that trends, which
is what fleet reports forecast from.

The window starts at the log's first sample: the filters run ``CONVERGE_S`` with the size
held at zero (the filter's start-up transient, engine.pipeline.WARMUP_S), then the size is
freed and estimated over the next ``window_s`` seconds (default 20 s, which sizes a leak to
~0.002 mm^2 on the seed rig and costs ~0.1 s per indicator). The estimate is the size state's
mean over the last tenth of the window (engine.isolate.fit_candidate).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from ..engine.hypotheses import ESTIMATORS
from ..engine.isolate import fit_candidate, window_for
from ..engine.pipeline import WARMUP_S, Diagnoser, prepare
from ..logdata import ActuatorLog
from ..model.params import Rig

CONVERGE_S = WARMUP_S
DEFAULT_WINDOW_S = 20.0
# Part of the history's configuration hash: raise it when the indicators' fit or their
# confounding test change, so that stored indicators are recomputed even within a version.
REVISION = 2


@dataclass(frozen=True)
class Indicator:
    name: str  # short key: in the history, JSON and --limits files
    label: str  # what a person reads
    rule_id: str  # the rules' fault whose estimator sizes it
    unit: str  # display unit
    display_scale: float  # SI per display unit
    two_sided: bool  # a bias or a null shift alarms either way; a leak only by growing


def _ind(name, label, rule_id, two_sided):
    est = ESTIMATORS[_RULE_ESTIMATOR[rule_id]]
    return Indicator(name, label, rule_id, est.unit, est.display_scale, two_sided)


_RULE_ESTIMATOR = {
    "leakage/chamber_p/external": "plant:leak_p",
    "leakage/chamber_n/external": "plant:leak_n",
    "leakage/piston_seal/internal": "plant:leak_internal",
    "valve/valve/gain_loss": "plant:valve_gain_loss",
    "valve/valve/null_shift": "valve_null_shift",
    "friction/cylinder/increase": "plant:friction_increase",
    "supply/supply/pressure_drop": "plant:supply_drop",
    "sensor/position/bias": "sensor_bias:position",
    "sensor/pressure_p/bias": "sensor_bias:pressure_p",
    "sensor/pressure_n/bias": "sensor_bias:pressure_n",
    "sensor/acceleration/bias": "sensor_bias:acceleration",
}

INDICATORS: tuple[Indicator, ...] = (
    _ind("leak_p", "leak in chamber p", "leakage/chamber_p/external", False),
    _ind("leak_n", "leak in chamber n", "leakage/chamber_n/external", False),
    _ind("leak_piston", "leak across the piston", "leakage/piston_seal/internal", False),
    _ind("valve_gain_loss", "valve gain loss", "valve/valve/gain_loss", False),
    _ind("valve_null_shift", "valve null shift", "valve/valve/null_shift", True),
    _ind("friction_increase", "friction increase", "friction/cylinder/increase", False),
    _ind("supply_drop", "supply pressure drop", "supply/supply/pressure_drop", False),
    _ind("bias_position", "position sensor bias", "sensor/position/bias", True),
    _ind("bias_pressure_p", "pressure p sensor bias", "sensor/pressure_p/bias", True),
    _ind("bias_pressure_n", "pressure n sensor bias", "sensor/pressure_n/bias", True),
    _ind("bias_acceleration", "accelerometer bias", "sensor/acceleration/bias", True),
)
BY_NAME = {i.name: i for i in INDICATORS}


def default_alarm_sizes(rig: Rig) -> dict[str, float]:
    """Alarm size of each indicator, in its display unit: the nominal fault sizes the detector
    is benchmarked at (issue #3, benchmarks/detection.py), which it detects in >= 98 % of logs."""
    leak_mm2 = 0.05 * rig.valve.max_orifice_area_m2 * 1e6  # 5 % of the valve's full opening
    return {
        "leak_p": leak_mm2, "leak_n": leak_mm2, "leak_piston": leak_mm2,
        "valve_gain_loss": 30.0,  # %
        "valve_null_shift": 0.05 * (rig.valve.command_max_V - rig.valve.command_min_V),  # V
        "friction_increase": 100.0,  # %
        "supply_drop": 100.0,  # kPa
        "bias_position": 0.01 * rig.cylinder.stroke_m * 1e3,  # 1 % of the stroke, mm
        "bias_pressure_p": 30.0, "bias_pressure_n": 30.0,  # kPa
        "bias_acceleration": 3.0,  # m/s^2
    }


# Single-fault assumption: each indicator is fitted as the only fault. When a fault is present,
# the fits of the other indicators absorb part of it (a chamber-p leak of 0.08 mm^2 shows as an
# internal leak, a null shift and a 2 mm position bias, each with a log-likelihood gain over
# 1000, though less than the leak's 25 000). An indicator that itself explains the log (a
# penalised log-likelihood gain above CONFOUNDING_GAIN) while another explains it better is
# stored flagged "confounded" and left out of trends; one that explains nothing (gain below it)
# still measures its own fault's size near zero and stays in. Measured on the seed rig's
# simulated 25 s logs (20 s window): a 0.01 mm^2 chamber-p leak gains 583 and drags the internal
# leak (363) and the null shift (324) along; on healthy logs the friction fit alone reached 60,
# 380 and 849 in 3 of 24 logs (model mismatch at the Coulomb knee), with the others below 100.
CONFOUNDING_GAIN = 100.0


@dataclass
class Measurement:
    indicator: str
    value: float  # display unit
    std: float  # display unit, 1 sigma
    gain: float = float("nan")  # penalised log-likelihood gain over the healthy model
    confounded: bool = False  # another indicator explains this log far better (CONFOUNDING_GAIN)


def fit_indicators(diagnoser: Diagnoser, act: ActuatorLog, null_v: float | None,
                   window_s: float = DEFAULT_WINDOW_S) -> tuple[list[Measurement], list[str]]:
    """Every indicator the actuator's channels allow, fitted over the log's first window.

    Returns the measurements and notes (e.g. why an indicator could not be fitted)."""
    dt = float(np.median(np.diff(act.time_s))) if act.n_samples > 1 else 1e-3
    m = min(act.n_samples, int(round((CONVERGE_S + window_s) / dt)) + 1)
    notes: list[str] = []
    if m * dt < CONVERGE_S + 2.0:
        return [], [f"too short for health indicators ({m * dt:.1f} s; they need {CONVERGE_S + 2.0:g} s)"]
    sub = ActuatorLog(act.name, act.time_s[:m], {k: v[:m] for k, v in act.signals.items()})
    model = diagnoser.model
    prep = prepare(sub, model, null_v)
    gen, _x, zs, _innov, _svar = diagnoser.residuals(prep)
    k_on = int(round(CONVERGE_S / prep.dt))
    rules = diagnoser.rules
    settings = dataclasses.replace(rules.settings, pre_onset_s=CONVERGE_S, isolation_window_s=window_s + 1.0)
    wrules = dataclasses.replace(rules, settings=settings)
    tuning = diagnoser.isolation_tuning
    w = window_for(model, prep.block, zs, k_on, k_on, wrules, gen.used, tuning)
    present = set(prep.channels)
    by_id = {r.id: r for r in rules.faults}
    out = []
    for ind in INDICATORS:
        rule = by_id.get(ind.rule_id)
        if rule is None or rule.estimator != _RULE_ESTIMATOR[ind.rule_id]:
            continue  # the rules in use do not size this fault the way the indicator needs
        if not set(rule.detect_needs) <= present:
            continue
        fit = fit_candidate(model, w, rule, wrules, gen.used, tuning)
        if fit is None or fit.theta is None or not math.isfinite(fit.theta):
            notes.append(f"{ind.label}: could not be fitted on this log")
            continue
        std = fit.theta_std if fit.theta_std is not None and math.isfinite(fit.theta_std) else float("nan")
        out.append(Measurement(ind.name, fit.theta / ind.display_scale, std / ind.display_scale, float(fit.score)))
    if out:
        best = max(out, key=lambda m: m.gain if math.isfinite(m.gain) else -math.inf)
        dragged = [m for m in out if m is not best and m.gain > CONFOUNDING_GAIN]
        for m in dragged:
            m.confounded = True
        if dragged:
            notes.append(f"{BY_NAME[best.indicator].label} explains this log best (log-likelihood gain {best.gain:.0f}); "
                         + ", ".join(BY_NAME[m.indicator].label for m in dragged)
                         + " absorb part of it and are left out of their trends")
    return out, notes


def leak_test_measurements(leak_tests) -> list[Measurement]:
    """A pressure-decay test sizes the leak of the chamber it held, when the volume is known."""
    out = []
    for lt in leak_tests:
        if lt.leak_area_mm2 is None or not math.isfinite(lt.leak_area_mm2):
            continue
        name = "leak_p" if lt.chamber.endswith("p") else "leak_n"
        rel = (lt.decay_uncertainty_percent_per_min / lt.decay_percent_per_min
               if lt.decay_uncertainty_percent_per_min and lt.decay_percent_per_min else float("nan"))
        out.append(Measurement(name, float(lt.leak_area_mm2), abs(rel * lt.leak_area_mm2) if math.isfinite(rel) else float("nan")))
    return out
