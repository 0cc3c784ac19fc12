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

from ..logdata import ActuatorLog, Log
from ..model.actuator import ActuatorModel
from ..model.params import Rig
from .calibration import Calibration, calibration_for
from .evaluate import KINDS
from .generator import Block
from .isolate import ESTIMATORS, describe_size, fit_candidate, rank, window_for
from .isolation_baseline import discount
from .bank import QUIET, RATIO, SEPARATION, ObserverBank, quiet_one
from .kalman import KalmanResidual
from .kinematic import NAME as KINEMATIC
from .kinematic import SENSORS as KINEMATIC_SENSORS
from .parity import ParityResidual
from .lpv import SENSORS
from .modelerror import Whitener
from .result import ActuatorResult, Alternative, Finding
from .rules import Rules
from .stages import (BEYOND_STROKE_M, END_STOP_DILATE_S, END_STOP_MARGIN_M, MAX_PISTON_SPEED_M_PER_S, WARMUP_S,  # noqa: F401
                     CausalMask,
                     CusumStage, Plausibility, ResidualStage)

MISMATCH_S = 1.0  # an alarm this soon after the start-up may be the rig, not a fault


def end_stop_contact(x: np.ndarray, stroke: float, dt: float) -> np.ndarray:
    """Samples where the piston sits at an end stop (engine.stages' causal test over a whole
    array, without the hold after contact): a stretch near an end counts only if the position
    got there by moving, not by jumping (a dropout reading zero is no contact), and a reading
    beyond the stroke by more than BEYOND_STROKE_M is implausible, not contact."""
    from .stages import _contact_causal, mask_state

    contact, _ = _contact_causal(np.ascontiguousarray(x, dtype=np.float64), stroke, dt, 1, mask_state())
    return contact


@dataclass
class Prepared:
    block: Block
    dt: float
    channels: list[str]
    mask_reasons: dict[str, float]
    null_v: float


def engine_arrays(signals, n: int, model: ActuatorModel, null: float) -> tuple[np.ndarray, np.ndarray]:
    """The commanded spool opening (n,) and the sensors (n, 4) in lpv.SENSORS order, NaN where absent."""
    Y = np.full((n, 4), np.nan)
    for c, ch in enumerate(SENSORS):
        if ch in signals:
            Y[:, c] = signals[ch]
    if "valve_cmd" in signals:
        u_open = np.clip((signals["valve_cmd"] - null) / model.half_range_v, -1.0, 1.0)
    else:
        u_open = np.full(n, np.nan)  # unknown input: the filter estimates the opening
    return u_open, Y


def supply_input(signals) -> np.ndarray | None:
    """A logged supply pressure, the model's per-sample supply input (engine.supply), or None."""
    return np.asarray(signals["supply_pressure"], float) if "supply_pressure" in signals else None


def prepare(act: ActuatorLog, model: ActuatorModel, null_v: float | None = None,
            end_stops: dict | None = None) -> Prepared:
    """SI arrays in the engine's layout, the commanded spool opening, and where to trust the model
    (the causal mask of engine.stages, as `watch` and `analyze` compute it; ``end_stops``: the
    calibration's learnt end-stop readings)."""
    t = act.time_s
    n = len(t)
    dt = float(np.median(np.diff(t))) if n > 1 else 1e-3
    null = model.null_v if null_v is None else null_v
    u_open, Y = engine_arrays(act.signals, n, model, null)
    masker = CausalMask(model.stroke, dt, act.has("position"), end_stops)
    masker.restart(float(t[0]) if n else 0.0, after_gap=False)
    mask = masker.push(t, act["position"] if act.has("position") else None, u_open, Y)
    channels = [ch for ch in ("valve_cmd",) + SENSORS if act.has(ch)]
    return Prepared(Block(t, u_open, Y, mask, supply_input(act.signals)), dt, channels, masker.reasons(n), null)


def plausibility_notes(act: ActuatorLog, model: ActuatorModel) -> list[str]:
    """Readings no healthy rig gives: usually a wrong unit or map, said before anything is judged."""
    counts = Plausibility()
    counts.push(act.signals, model.p_atm)
    return plausibility_from(counts, model)


def plausibility_from(c: Plausibility, model: ActuatorModel) -> list[str]:
    """plausibility_notes from running counts (engine.stages.Plausibility)."""
    notes = []
    for ch in ("pressure_p", "pressure_n", "supply_pressure"):
        if ch not in c.n:
            continue
        low = c.low.get(ch, 0) / c.n[ch] if c.n[ch] else 0.0
        if low > 0.01:
            notes.append(f"{ch} reads below half an atmosphere (absolute) on {100 * low:.0f} % of the samples: pressures "
                         "are absolute in pneudiag; a gauge sensor needs a gauge unit (barg, kPag, psig) in the header or --map")
        if c.n[ch] and c.max[ch] > 1.5 * model.p_supply:
            notes.append(f"{ch} reaches {c.max[ch] / 1e3:.0f} kPa, far above the rig's supply ({model.p_supply / 1e3:.0f} kPa): "
                         "wrong unit, or wrong rig (--rig)?")
    if c.n.get("position"):
        lo, hi = c.min["position"], c.max["position"]
        if lo < -BEYOND_STROKE_M or hi > model.stroke + BEYOND_STROKE_M:
            notes.append(f"position spans {lo * 1e3:.1f} to {hi * 1e3:.1f} mm, outside the rig's stroke "
                         f"(0 to {model.stroke * 1e3:.0f} mm): wrong unit, zero, or rig (--rig)?")
    return notes


def nothing_evaluated(channels, samples: int, masked_reasons: dict[str, float]) -> str | None:
    """Why no residual could be judged on this log, or None. A log where nothing was compared
    with the model has no verdict: calling it healthy would claim what was never checked."""
    sensors = [ch for ch in channels if ch in SENSORS]
    if not sensors:
        return ("nothing was evaluated: the log has no sensor channel to compare with the model (needs position, "
                "pressure_p, pressure_n or acceleration; found " + (", ".join(channels) or "none") + ")")
    if samples and sum(masked_reasons.values()) >= 1.0 - 0.5 / samples:
        why = ", ".join(f"{k} {100 * v:.0f} %" for k, v in sorted(masked_reasons.items(), key=lambda kv: -kv[1]))
        return f"nothing was evaluated: every sample is masked ({why})"
    return None


def kinematic_suspects(bank_rise: dict[str, float]) -> tuple[str, ...]:
    """Which of the kinematic residual's two sensors to fit faults of, from the observer bank's
    rises: the one whose blind observer stays quiet while the other's responds (a position and an
    accelerometer gain break the kinematic relation alike, so the relation cannot tell them apart;
    the bank's other sensors can). Both when the bank does not tell."""
    pos, acc = bank_rise.get("position", np.nan), bank_rise.get("acceleration", np.nan)
    if not (np.isfinite(pos) and np.isfinite(acc)):
        return KINEMATIC_SENSORS
    if acc < KINEMATIC_QUIET * pos and pos - acc > KINEMATIC_APART:
        return ("acceleration",)
    if pos < KINEMATIC_QUIET * acc and acc - pos > KINEMATIC_APART:
        return ("position",)
    return KINEMATIC_SENSORS


KINEMATIC_QUIET, KINEMATIC_APART = 0.25, 0.2  # the quiet observer's rise below 1/4 of the other's, and 0.2 apart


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
    def normalise(self, gen: KalmanResidual, innov: np.ndarray, svar: np.ndarray) -> np.ndarray:
        """Normalised residuals (n, m) from a chunk of raw innovations and their variances."""
        raw = (innov / np.sqrt(svar))[:, gen.used]
        mean, std = self._norm_arrays(tuple(gen.residual_names))
        return (raw - mean) / std

    def norm_arrays(self, gen: KalmanResidual) -> tuple[np.ndarray, np.ndarray]:
        """The healthy mean and standard deviation of each of the filter's residuals."""
        return self._norm_arrays(tuple(gen.residual_names))

    def _norm_arrays(self, names: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
        """Each residual's healthy mean and standard deviation (calibration), as arrays; cached."""
        cache = self.__dict__.setdefault("_norm_cache", {})
        if names not in cache:
            cache[names] = (np.array([self.calibration.norm(n).mean for n in names]),
                            np.array([self.calibration.norm(n).std for n in names]))
        return cache[names]

    def whitener(self, gen: KalmanResidual) -> Whitener:
        """The calibration's model-error maps of the filter's channels (engine.modelerror)."""
        return Whitener(self.model, [self.calibration.norm(n).error_map for n in gen.residual_names], gen.F)

    def residual_stage(self, dt: float, present) -> ResidualStage:
        """The residuals as a stage fed chunk by chunk (engine.stages); `residuals` is one chunk of it."""
        return ResidualStage(self, dt, present)

    def residuals(self, prep: Prepared):
        """Normalised Kalman residuals (n, m), their names, and the filter's outputs."""
        stage = self.residual_stage(prep.dt, prep.block.present)
        stage.start(prep.block)
        x, zs, innov, svar = stage.push(prep.block)
        return stage.gen, x, zs, innov, svar

    def cusum_stage(self, names) -> CusumStage:
        return CusumStage(names, self.calibration)

    def detect(self, names, x, mask):
        """CUSUMs of every residual; the earliest alarm, and the statistics for plots."""
        hits, _, g = self.cusum_stage(names).push(x, mask, 0, keep=True)
        stats = {f"{name}:{kind}": g[:, j, i] for j, name in enumerate(names) for i, kind in enumerate(KINDS)}
        return [Detection(*h) for h in hits], stats

    # -- the whole diagnosis --------------------------------------------------------------------
    def diagnose_actuator(self, act: ActuatorLog, file: str, null_v: float | None = None,
                          metadata: dict | None = None) -> ActuatorResult:
        """The whole log through the streaming engine in one chunk (engine.monitor), as `watch` runs it."""
        from .monitor import Monitor

        mon = Monitor(self, act.name, act.channels, file=file, null_v=null_v, metadata=metadata,
                      keep_traces=self.keep_traces, pipelined=True)
        mon.push(act.time_s, act.signals)
        return mon.close()

    def mismatch_message(self, first: Detection, t: np.ndarray, t0: float, channels) -> tuple[str, bool]:
        """What to say when no fault of the rules explains an alarm, and whether it came right after the start."""
        from_start = t[first.onset] - t0 < WARMUP_S + MISMATCH_S
        where = "from the start of the log" if from_start else f"at t = {t[first.onset]:.2f} s"
        msg = (f"the model does not explain this log: the residuals ({first.residual}) leave their healthy "
               f"range {where} and no fault of the rules explains them; "
               + (("the rig does not describe this machine, and without a logged valve command `pneudiag fit` "
                   "cannot identify it" if "valve_cmd" not in channels else
                   "the rig does not describe this machine: run `pneudiag fit` on its healthy logs")
                  if from_start or not self.calibration.calibrated else "a fault outside the rules, or the rig model does not hold here"))
        return msg, from_start

    def coverage(self, res: ActuatorResult, channels: list[str]) -> None:
        self._coverage(res, channels)

    def _isolate(self, prep: Prepared, gen: KalmanResidual, zs, first: Detection, alarms) -> Finding | None:
        """The best-explaining fault and its evidence; None when no fault of the rules explains the alarm.
        Where, between the onset and the alarm, the piston rested on a stop while the position read
        off that stop's learnt reading (engine.stages), the stop being rigid, the fault is the
        position sensor's, and only its faults are fitted."""
        off_stop = self._rested_off_stop(prep, first)
        t = prep.block.t
        w = window_for(self.model, prep.block, zs, first.onset, first.alarm, self.rules, gen.used, self.isolation_tuning)
        present = set(prep.channels)
        # No flow, force or friction law enters the kinematic residual (engine.kinematic): where it
        # crossed, the fault is the position or the acceleration sensor's.
        kinematic = any(d.residual == KINEMATIC for d in [first, *alarms])
        bank_scores = None
        suspects = KINEMATIC_SENSORS
        if kinematic:  # which of the two: the observer blind to the faulty one stays quiet (engine.bank)
            bank_scores = self._bank_scores(prep, w)
            suspects = kinematic_suspects(bank_scores)
        if off_stop:
            kinematic, suspects = True, ("position",)
        ranked = []
        for only_kinematic in ((True, False) if kinematic else (False,)):
            fits = []
            for rule in self.rules.faults:
                if not set(rule.detect_needs) <= present:
                    continue
                if only_kinematic and not (rule.cls == "sensor" and rule.component in suspects):
                    continue
                fit = fit_candidate(self.model, w, rule, self.rules, gen.used, self.isolation_tuning)
                if fit is not None:
                    discount(fit, self.calibration.isolation_baseline.get(rule.id, 0.0), len(w.block.t) - w.k_on)
                    fits.append(fit)
            ranked = rank(fits, self.rules)
            if ranked:
                kinematic = only_kinematic
                break
        near = sorted({d.residual + ":" + d.kind for d in alarms if d.alarm - first.alarm < int(0.5 / prep.dt)})
        if not ranked:
            return None
        best = ranked[0]
        magnitude, unit, details = describe_size(best, self.model)
        if off_stop and kinematic and best.rule.cls == "sensor" and best.rule.kind in ("bias", "drift"):
            size = self._off_stop_size(w, best.rule.kind)
            if size is not None:  # read off the rests, where the truth is the stop; the filter's fit is poor there
                magnitude = size / ESTIMATORS[best.rule.estimator].display_scale
                details["size_from"] = "the readings resting on the stop against the stop's learnt reading"
        alts = [Alternative(f.rule.cls, f.rule.component, f.rule.kind, f.confidence) for f in ranked[1:]
                if f.confidence >= self.rules.settings.alternative_min_confidence]
        evidence = [f"{first.residual} ({first.kind}) crossed its threshold at t = {t[first.alarm]:.3f} s; "
                    f"its CUSUM left zero at t = {t[first.onset]:.3f} s"]
        if off_stop and kinematic:
            evidence.append("resting on an end stop, the position read off what it reads there when healthy (learnt "
                            "by calibration): the stop is rigid, so the position sensor is at fault")
        elif kinematic:
            evidence.append("the kinematic residual (the position reading against the acceleration reading integrated "
                            "twice, which no flow or force law enters) is out of range: a fault of one of those two sensors")
        if best.rule.explain:
            evidence.append(best.rule.explain)
        evidence += best.evidence
        for c in self.rules.confusable_with(best.rule.id):
            if any(a.cls + "/" + a.component + "/" + a.kind in c.faults for a in alts):
                evidence.append(c.tell_apart)
        details.update(best.details)
        details["score"] = best.score
        evidence += self._structured_evidence(prep, w, details, bank_scores)
        return Finding(best.rule.cls, best.rule.component, best.rule.kind, float(t[first.onset]), float(t[first.alarm]),
                       magnitude, unit, best.confidence, alts, evidence, details, near)

    def _rested_off_stop(self, prep: Prepared, first: Detection) -> bool:
        """The causal contact test (engine.stages) over the window up to the alarm, from a fresh
        state at the window's start (seconds before the onset: settled by then): did a sample
        between the onset and the alarm rest off its stop's learnt reading? From the window's
        readings alone, so the answer does not depend on how a stream was chunked."""
        from .stages import _contact_causal_into, mask_state

        es = self.calibration.end_stops
        if not es or not prep.block.present[0]:
            return False
        x = np.ascontiguousarray(prep.block.Y[:first.alarm + 1, 0], dtype=np.float64)
        state = mask_state(es)
        work = np.empty(len(x), dtype=np.bool_), np.empty(len(x), dtype=np.bool_)
        _contact_causal_into(x, self.model.stroke, prep.dt, max(1, int(END_STOP_DILATE_S / prep.dt)), state, *work)
        return state[10] >= first.onset  # the number of the last such sample, counted from the window's start

    def _off_stop_size(self, w, kind: str) -> float | None:
        """A position bias (m) or drift (m/s) from the window's readings resting off a learnt stop
        since the onset: their median deviation, or its slope over time."""
        es = self.calibration.end_stops
        b = w.block
        if not b.present[0]:
            return None
        x, t = b.Y[w.k_on:, 0], b.t[w.k_on:]
        dev, when = [], []
        for end, near in (("low", x < 0.5 * self.model.stroke), ("high", x >= 0.5 * self.model.stroke)):
            if f"{end}_m" not in es:
                continue
            d = x - es[f"{end}_m"]
            # within the contact band of that end (engine.stages), off its reading
            band = near & (np.abs(d) < END_STOP_MARGIN_M + BEYOND_STROKE_M) & (np.abs(d) > es[f"{end}_tol_m"]) & ~b.mask[w.k_on:]
            dev.append(d[band])
            when.append(t[band])
        if not dev or sum(len(v) for v in dev) < 10:
            return None
        d, tt = np.concatenate(dev), np.concatenate(when)
        if kind == "bias":
            return float(np.median(d))
        return float(np.polyfit(tt - tt[0], d, 1)[0]) if np.ptp(tt) > 0.05 else None

    def _bank_scores(self, prep: Prepared, w) -> dict[str, float]:
        """The rise of each observer of the bank (each blind to one sensor) over the isolation window."""
        bank = ObserverBank(self.model, prep.dt, w.block.present, self.isolation_tuning)
        return bank.isolation_scores(bank.run(w.block), w.k_on)

    def _structured_evidence(self, prep: Prepared, w, details: dict, bank_scores: dict | None = None) -> list[str]:
        """What the observer bank and the structured parity residuals say over the isolation window.

        Reported as evidence beside the hypothesis fits (which decide): a person can check
        that the sensor or group they point at agrees with the verdict.
        """
        out = []
        scores = self._bank_scores(prep, w) if bank_scores is None else bank_scores
        sensor = quiet_one(scores, QUIET, SEPARATION, RATIO)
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
