"""One engine behind `analyze` (and `watch`): prepare, detect, isolate, size, explain.

    log -> Block (SI arrays, masks) -> Kalman residuals -> normalisation -> CUSUMs
        -> first alarm (onset, detection time) -> isolation window -> candidate fits
        -> Finding (class, component, kind, size, confidence, alternatives, evidence)

Single-fault assumption: the first alarm of an actuator is isolated and reported; the
alarm stays in the report even if the filter re-converges afterwards.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import binary_dilation

from ..logdata import ActuatorLog, Log
from ..model.actuator import ActuatorModel
from ..model.params import Rig
from .calibration import Calibration, calibration_for
from .evaluate import K_MEAN, K_VAR, KINDS, cusum_run, first_alarm
from .generator import Block
from .isolate import describe_size, fit_candidate, rank, window_for
from .bank import ObserverBank
from .kalman import KalmanResidual
from .supply import supply_drop
from .parity import ParityResidual
from .lpv import SENSORS
from .result import ActuatorResult, Alternative, Finding, Traces
from .rules import Rules

END_STOP_MARGIN_M = 1e-3  # closer than this to an end is contact: the model's stops are idealised
END_STOP_DILATE_S = 0.05
MISMATCH_S = 1.0  # an alarm this soon after the start-up may be the rig, not a fault
WARMUP_S = 0.5  # the filter's initial transient (its slowest healthy mode settles within it)


MAX_PISTON_SPEED_M_PER_S = 5.0  # faster than any pneumatic piston: a jump this big is the sensor


def end_stop_contact(x: np.ndarray, stroke: float, dt: float) -> np.ndarray:
    """Samples where the piston sits at an end stop. A stretch near an end counts only if the
    position got there by moving, not by jumping (a dropout reading zero is no contact)."""
    near = (x < END_STOP_MARGIN_M) | (x > stroke - END_STOP_MARGIN_M)
    if not near.any():
        return near
    edges = np.diff(np.concatenate([[0], near.astype(np.int8), [0]]))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    jump = np.abs(np.diff(x, prepend=x[0])) > MAX_PISTON_SPEED_M_PER_S * dt
    contact = np.zeros_like(near)
    for a, b in zip(starts, ends):
        if not jump[a]:
            contact[a:b] = True
    return contact


@dataclass
class Prepared:
    block: Block
    dt: float
    channels: list[str]
    mask_reasons: dict[str, float]
    null_v: float


def prepare(act: ActuatorLog, model: ActuatorModel, null_v: float | None = None) -> Prepared:
    """SI arrays in the engine's layout, the commanded spool opening, and where to trust the model."""
    t = act.time_s
    n = len(t)
    dt = float(np.median(np.diff(t))) if n > 1 else 1e-3
    Y = np.full((n, 4), np.nan)
    for c, ch in enumerate(SENSORS):
        if act.has(ch):
            Y[:, c] = act[ch]
    null = model.null_v if null_v is None else null_v
    if act.has("valve_cmd"):
        u_open = np.clip((act["valve_cmd"] - null) / model.half_range_v, -1.0, 1.0)
    else:
        u_open = np.full(n, np.nan)  # unknown input: the filter estimates the opening
    reasons = {}
    mask = np.zeros(n, dtype=bool)
    warm = t - t[0] < WARMUP_S
    mask |= warm
    reasons["filter start-up"] = float(warm.mean())
    if act.has("position"):
        contact = binary_dilation(end_stop_contact(act["position"], model.stroke, dt),
                                  iterations=max(1, int(END_STOP_DILATE_S / dt)))
        reasons["end-stop contact"] = float((contact & ~mask).mean())
        mask |= contact
    gap = ~np.isfinite(Y).any(axis=1) if np.isfinite(Y).any() else np.zeros(n, dtype=bool)
    reasons["missing samples"] = float((gap & ~mask).mean())
    mask |= gap
    channels = [ch for ch in ("valve_cmd",) + SENSORS if act.has(ch)]
    supply = np.asarray(act["supply_pressure"], float) if act.has("supply_pressure") else None  # a per-sample input
    return Prepared(Block(t, u_open, Y, mask, supply), dt, channels, {k: v for k, v in reasons.items() if v > 0}, null)


def plausibility_notes(act: ActuatorLog, model: ActuatorModel) -> list[str]:
    """Readings no healthy rig gives: usually a wrong unit or map, said before anything is judged."""
    notes = []
    for ch in ("pressure_p", "pressure_n", "supply_pressure"):
        if not act.has(ch):
            continue
        p = act[ch][np.isfinite(act[ch])]
        low = float(np.mean(p < 0.5 * model.p_atm)) if len(p) else 0.0
        if low > 0.01:
            notes.append(f"{ch} reads below half an atmosphere (absolute) on {100 * low:.0f} % of the samples: pressures "
                         "are absolute in pneudiag; a gauge sensor needs a gauge unit (barg, kPag, psig) in the header or --map")
        if len(p) and float(np.max(p)) > 1.5 * model.p_supply:
            notes.append(f"{ch} reaches {np.max(p) / 1e3:.0f} kPa, far above the rig's supply ({model.p_supply / 1e3:.0f} kPa): "
                         "wrong unit, or wrong rig (--rig)?")
    if act.has("position"):
        x = act["position"][np.isfinite(act["position"])]
        if len(x) and (x.min() < -5e-3 or x.max() > model.stroke + 5e-3):
            notes.append(f"position spans {x.min() * 1e3:.1f} to {x.max() * 1e3:.1f} mm, outside the rig's stroke "
                         f"(0 to {model.stroke * 1e3:.0f} mm): wrong unit, zero, or rig (--rig)?")
    return notes


@dataclass
class Detection:
    residual: str
    kind: str
    onset: int
    alarm: int


class Diagnoser:
    """Diagnoses actuators of logs against one rig, rules set and calibration."""

    def __init__(self, rig: Rig, rules: Rules, calibration: Calibration | None = None, keep_traces: bool = True):
        self.rig, self.rules = rig, rules
        self.model = ActuatorModel(rig)
        self.calibration = calibration or calibration_for(rig)
        self.isolation_tuning = self.calibration.tuning.for_isolation()
        self.keep_traces = keep_traces

    # -- detection ------------------------------------------------------------------------------
    def residuals(self, prep: Prepared):
        """Normalised Kalman residuals (n, m), their names, and the filter's outputs."""
        gen = KalmanResidual(self.model, prep.dt, prep.block.present, self.calibration.tuning)
        innov, svar, nis, ll, zs, _, _ = gen.run_full(prep.block)
        raw = (innov / np.sqrt(svar))[:, gen.used]
        x = np.empty_like(raw)
        for j, name in enumerate(gen.residual_names):
            norm = self.calibration.norm(name)
            x[:, j] = (raw[:, j] - norm.mean) / norm.std
        return gen, x, zs, innov, svar

    def detect(self, names, x, mask):
        """CUSUMs of every residual; the earliest alarm, and the statistics for plots."""
        stats, alarms = {}, []
        for j, name in enumerate(names):
            g, _ = cusum_run(x[:, j], mask, K_MEAN, K_VAR, np.zeros(3))
            norm = self.calibration.norm(name)
            for i, kind in enumerate(KINDS):
                stats[f"{name}:{kind}"] = g[:, i]
                hit = first_alarm(g[:, i], norm.threshold(kind))
                if hit:
                    alarms.append(Detection(name, kind, hit[0], hit[1]))
        alarms.sort(key=lambda d: (d.alarm, d.onset))
        return alarms, stats

    # -- the whole diagnosis --------------------------------------------------------------------
    def diagnose_actuator(self, act: ActuatorLog, file: str, null_v: float | None = None,
                          metadata: dict | None = None) -> ActuatorResult:
        prep = prepare(act, self.model, null_v)
        res = ActuatorResult(file=file, actuator=act.name, status="healthy", channels=prep.channels,
                             duration_s=float(act.time_s[-1] - act.time_s[0]) if act.n_samples else 0.0,
                             samples=act.n_samples, masked_fraction=float(prep.block.mask.mean()),
                             masked_reasons=prep.mask_reasons, metadata=dict(metadata or {}))
        self._coverage(res, prep.channels)
        res.notes += plausibility_notes(act, self.model)
        if act.has("velocity"):
            res.notes.append("the velocity channel is read but not used: the observers estimate the velocity from "
                             "position, pressures and acceleration")
        if not self.calibration.calibrated:
            res.notes.append("thresholds are not calibrated for this rig: run `pneudiag fit` on healthy logs "
                             "(defaults are conservative and may miss small faults)")
        gen, x, zs, innov, svar = self.residuals(prep)
        res.generators = [gen.name]
        alarms, stats = self.detect(gen.residual_names, x, prep.block.mask)
        if prep.block.supply is not None:  # the logged supply is the model's input: a drop is read off it
            res.cannot_detect.append("sensor/supply_pressure/* (bias, drift, gain, stuck, noise, dropout): the logged supply "
                                     "is the model's input; a fault of its sensor reads as a change of the supply")
            drop = supply_drop(prep.block.t, prep.block.supply, self.model.p_supply, self.model.p_atm,
                               self.rig.sensors.pressure_noise_Pa)
            if drop is not None:
                res.status = "faulty"
                res.faults.append(drop)
        if self.keep_traces:
            res.traces = Traces(prep.block.t, {ch: act[ch] for ch in prep.channels},
                                {n: x[:, j] for j, n in enumerate(gen.residual_names)}, stats,
                                {k: self.calibration.norm(k.split(":")[0]).threshold(k.split(":")[1]) for k in stats},
                                prep.block.mask)
        if not alarms:
            return res
        first = alarms[0]
        finding = self._isolate(prep, gen, zs, first, alarms)
        res.generators = [gen.name, ObserverBank.name, ParityResidual.name]
        t = prep.block.t
        from_start = t[first.onset] - t[0] < WARMUP_S + MISMATCH_S
        if finding is None:
            # Not a fault of the vocabulary: say what happened instead of inventing one.
            res.status = "error"
            where = "from the start of the log" if from_start else f"at t = {t[first.onset]:.2f} s"
            res.error = (f"the model does not explain this log: the residuals ({first.residual}) leave their healthy "
                         f"range {where} and no fault of the rules explains them; "
                         + (("the rig does not describe this machine, and without a logged valve command `pneudiag fit` "
                             "cannot identify it" if "valve_cmd" not in prep.channels else
                             "the rig does not describe this machine: run `pneudiag fit` on its healthy logs")
                            if from_start or not self.calibration.calibrated else "a fault outside the rules, or the rig model does not hold here"))
            return res
        if from_start:
            finding.evidence.append("the residuals are out of range from the start of the log: a fault present before "
                                    "the log began, or a rig file that does not describe this machine")
        res.status = "faulty"
        res.faults.append(finding)  # after a measured supply drop, if any
        return res

    def _isolate(self, prep: Prepared, gen: KalmanResidual, zs, first: Detection, alarms) -> Finding | None:
        """The best-explaining fault and its evidence; None when no fault of the rules explains the alarm."""
        t = prep.block.t
        w = window_for(self.model, prep.block, zs, first.onset, first.alarm, self.rules, gen.used, self.isolation_tuning)
        present = set(prep.channels)
        fits = []
        for rule in self.rules.faults:
            if not set(rule.detect_needs) <= present:
                continue
            fit = fit_candidate(self.model, w, rule, self.rules, gen.used, self.isolation_tuning)
            if fit is not None:
                fits.append(fit)
        ranked = rank(fits, self.rules)
        near = sorted({d.residual + ":" + d.kind for d in alarms if d.alarm - first.alarm < int(0.5 / prep.dt)})
        if not ranked:
            return None
        best = ranked[0]
        magnitude, unit, details = describe_size(best, self.model)
        alts = [Alternative(f.rule.cls, f.rule.component, f.rule.kind, f.confidence) for f in ranked[1:]
                if f.confidence >= self.rules.settings.alternative_min_confidence]
        evidence = [f"{first.residual} ({first.kind}) crossed its threshold at t = {t[first.alarm]:.3f} s; "
                    f"its CUSUM left zero at t = {t[first.onset]:.3f} s"]
        if best.rule.explain:
            evidence.append(best.rule.explain)
        evidence += best.evidence
        for c in self.rules.confusable_with(best.rule.id):
            if any(a.cls + "/" + a.component + "/" + a.kind in c.faults for a in alts):
                evidence.append(c.tell_apart)
        details.update(best.details)
        details["score"] = best.score
        evidence += self._structured_evidence(prep, w, details)
        return Finding(best.rule.cls, best.rule.component, best.rule.kind, float(t[first.onset]), float(t[first.alarm]),
                       magnitude, unit, best.confidence, alts, evidence, details, near)

    def _structured_evidence(self, prep: Prepared, w, details: dict) -> list[str]:
        """What the observer bank and the structured parity residuals say over the isolation window.

        Reported as evidence beside the hypothesis fits (which decide): a person can check
        that the sensor or group they point at agrees with the verdict.
        """
        out = []
        bank = ObserverBank(self.model, prep.dt, w.block.present, self.isolation_tuning)
        sensor, scores = bank.isolate_sensor(bank.run(w.block), w.k_on)
        details["bank_rise"] = {k: round(float(v), 3) for k, v in scores.items() if np.isfinite(v)}
        if sensor:
            out.append(f"observer bank: only the observer blind to {sensor} stays quiet, which points at the {sensor} sensor")
        elif scores and max(v for v in scores.values() if np.isfinite(v)) > 0.4:
            out.append("observer bank: every observer responds alike, as for a fault of the plant rather than of one sensor")
        parity = ParityResidual(self.model, prep.dt, w.block.present, self.isolation_tuning)
        group, pscores = parity.isolate(parity.run(w.block), w.k_on)
        details["parity_rise"] = {k: round(float(v), 3) for k, v in pscores.items() if np.isfinite(v)}
        if group:
            out.append(f"parity space: only the structured residual insensitive to {group} stays quiet")
        return out

    def _coverage(self, res: ActuatorResult, channels: list[str]) -> None:
        """What the rules cannot detect, or tell apart, with these channels; grouped by what is missing."""
        present = set(channels)
        undetectable: dict[tuple[str, ...], list[str]] = {}
        unisolable: dict[tuple[str, ...], list[str]] = {}
        for rule in self.rules.faults:
            missing = tuple(sorted(set(rule.detect_needs) - present))
            if missing:
                undetectable.setdefault(missing, []).append(rule.id)
            elif set(rule.isolate_needs) - present:
                unisolable.setdefault(tuple(sorted(set(rule.isolate_needs) - present)), []).append(rule.id)
        res.cannot_detect = [f"without {' and '.join(m)}: {', '.join(ids)}" for m, ids in sorted(undetectable.items())]
        res.cannot_isolate = list(unisolable.values())

    def diagnose(self, log: Log, file: str) -> list[ActuatorResult]:
        return [self.diagnose_actuator(act, file, log.valve_null_v, log.metadata) for act in log.actuators.values()]
