"""Calibrate detection on healthy logs: residual normalisation and CUSUM thresholds.

For each residual the healthy mean and standard deviation are learnt (over the samples
the model is trusted on), then every CUSUM of the normalised residual is run over all the
healthy data and its threshold set for the asked mean time between false alarms
(engine.evaluate.calibrate_threshold), the budget shared among the statistics so that the
actuator as a whole meets it. The operating hours are the unmasked time.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable

import numpy as np

from ..logdata import ActuatorLog
from ..model.params import Rig
from .calibration import Calibration
from .evaluate import DEFAULT_FALSE_ALARM_HOURS, K_MEAN, K_VAR, KINDS, ChannelNorm, calibrate_threshold, cusum_run, excursion_peaks
from .generator import FilterTuning
from .pipeline import Diagnoser, prepare
from .rules import load_rules

MIN_HOURS_WARNING = 0.5


def calibrate(logs: Iterable[tuple[str, ActuatorLog, float | None]], rig: Rig, *,
              false_alarm_hours: float = DEFAULT_FALSE_ALARM_HOURS, tuning: FilterTuning | None = None,
              source: str = "pneudiag fit", progress: Callable[[str], None] | None = None) -> tuple[Calibration, list[str]]:
    """A calibration from healthy ``logs`` (name, actuator log, valve null or None), and notes."""
    base = Calibration(tuning=tuning or FilterTuning(), false_alarm_hours=false_alarm_hours, source=source)
    diag = Diagnoser(rig, load_rules(), base, keep_traces=False)
    raw: dict[str, list[np.ndarray]] = {}
    seconds = 0.0
    per_log = []
    for name, act, null_v in logs:
        if progress:
            progress(name)
        prep = prepare(act, diag.model, null_v)
        gen, x, *_ = diag.residuals(prep)  # normalised by the uncalibrated defaults: mean 0, std 1
        per_log.append((gen.residual_names, x, prep.block.mask))
        for j, rname in enumerate(gen.residual_names):
            raw.setdefault(rname, []).append(x[~prep.block.mask, j])
        seconds += float((~prep.block.mask).sum()) * prep.dt
    notes = []
    if not per_log:
        return base, ["no healthy data to calibrate on"]
    norms = {}
    for rname, chunks in raw.items():
        values = np.concatenate(chunks)
        values = values[np.isfinite(values)]
        norms[rname] = ChannelNorm(mean=float(np.mean(values)), std=float(np.std(values)) or 1.0)
    hours = seconds / 3600.0
    peaks: dict[tuple[str, str], list[np.ndarray]] = {}
    for rnames, x, mask in per_log:
        for j, rname in enumerate(rnames):
            n = norms[rname]
            g, _ = cusum_run((x[:, j] - n.mean) / n.std, mask, K_MEAN, K_VAR, np.zeros(3))
            for i, kind in enumerate(KINDS):
                peaks.setdefault((rname, kind), []).append(excursion_peaks(g[:, i]))
    # The budget is the actuator's: any of its statistics may raise the one false alarm per
    # false_alarm_hours, so each gets 1 / len(peaks) of it (Bonferroni; they are correlated,
    # which only makes it conservative).
    per_statistic_hours = false_alarm_hours * len(peaks)
    for (rname, kind), chunks in peaks.items():
        h = calibrate_threshold(np.concatenate(chunks), hours, per_statistic_hours)
        setattr(norms[rname], f"h_{kind}", h)
    if hours < MIN_HOURS_WARNING:
        notes.append(f"only {hours * 60:.0f} min of healthy operation: thresholds for one false alarm per "
                     f"{false_alarm_hours:g} h are extrapolated far; more healthy logs make them firmer")
    cal = Calibration(norms, base.tuning, false_alarm_hours, hours, source)
    return cal, notes
