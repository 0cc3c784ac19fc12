"""What each fault hypothesis of the isolation gains on healthy data: the model error it soaks up.

Isolation (engine.isolate) scores a candidate fault by the log-likelihood its augmented filter gains
over the healthy model after the onset. Where the model is exact, a wrong candidate gains about
nothing: its size stays near zero and the gain is chi-square noise. On a rig the model describes
only approximately, a candidate's free size also soaks up model error, on healthy data as much as
on faulty: on foreign rig f3 (its dead volumes fitted 57 % large) a position-sensor gain, which
moves the filter's piston and so the chamber volumes, gains 0.6 per post-onset sample on average
over 8 s windows of the healthy training logs (up to 2.0), a chamber-p leak 0.006; and a nominal
chamber-p leak on f3 was named a position gain, score 12 749 against the leak's own fit, 4 334
(dev runs; BENCHMARKS.md, "Isolation against what each candidate gains on healthy logs").

So calibration fits every filter-scored candidate of the rules over pseudo-windows of the healthy
logs, as isolation would after an alarm (a pseudo-onset every PSEUDO_EVERY_S from PSEUDO_FIRST_S,
the window reaching POST_S past it: a detection delay and the rules' isolation window), and keeps
its gain per post-onset sample at the Q quantile of the windows, clipped at zero
(Calibration.isolation_baseline, per rule id). Isolation then takes rate x (post-onset samples)
from each candidate's score: what is left is what the candidate explains beyond what it explains
on this rig's healthy logs. A quantile, not the mean: some windows make a candidate's filter
diverge (gains of -50 per sample and less), which would pull a mean, and so a spread, anywhere.
A real fault's gain grows with its size far beyond these rates (a 1 % position gain over a 0.2 m
stroke is 100 sensor sigmas), so a real fault keeps its lead.

The signal tests (stuck, dropout and noisy sensors) are scored on the signal, not by the model,
and are left as they are. Causal like the isolation itself: the rates are constants of the rig.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from .hypotheses import ESTIMATORS
from .isolate import CandidateFit, fit_candidate, window_for

PSEUDO_FIRST_S = 5.0  # after the filter's start-up and the masks' settling
PSEUDO_EVERY_S = 7.0
POST_S = 8.0  # a pseudo-onset's window: a 2 s detection delay and the default 6 s isolation window
Q = 0.9
SIGNAL_TESTS = ("sensor_stuck", "sensor_dropout", "sensor_noise")


def filter_scored(rule) -> bool:
    """Whether a rule's candidate is scored by a filter's likelihood (and so can soak up model error)."""
    return not ESTIMATORS[rule.estimator].name.startswith(SIGNAL_TESTS)


def healthy_rates(diag, logs, progress: Callable[[str], None] | None = None) -> dict[str, float]:
    """Each filter-scored rule's gain per post-onset sample on the healthy ``logs``, a list of
    (name, Prepared, filter, prior states zs) as calibration has them: the Q quantile over the
    pseudo-windows, clipped at zero; rules never fitted are left out."""
    rules = diag.rules
    gains: dict[str, list[float]] = {}
    for i, (name, prep, gen, zs) in enumerate(logs):
        if progress:
            progress(f"isolation on healthy windows of {name} ({i + 1} of {len(logs)})")
        t, dt = prep.block.t, prep.dt
        n = len(t)
        post = int(round(POST_S / dt))
        wait = max(1, int(round((POST_S - rules.settings.isolation_window_s) / dt)))
        k = int(round(PSEUDO_FIRST_S / dt))
        while k + post <= n:
            k_on = k
            k += int(round(PSEUDO_EVERY_S / dt))
            if prep.block.mask[k_on:k_on + post].mean() > 0.5:  # mostly on a stop or a gap: not a window
                continue
            w = window_for(diag.model, prep.block, zs, k_on, min(n - 1, k_on + wait), rules, gen.used,
                           diag.isolation_tuning)
            n_post = len(w.block.t) - w.k_on
            for rule in rules.faults:
                if not filter_scored(rule) or not set(rule.detect_needs) <= set(prep.channels):
                    continue
                fit = fit_candidate(diag.model, w, rule, rules, gen.used, diag.isolation_tuning)
                if fit is None or not np.isfinite(fit.score):
                    continue
                raw = fit.score + bic_penalty(rule, n_post)  # the gain itself, without the penalty
                gains.setdefault(rule.id, []).append(raw / n_post)
    return {rid: max(float(np.quantile(g, Q)), 0.0) for rid, g in sorted(gains.items())}


def bic_penalty(rule, n_post: int) -> float:
    """fit_candidate's penalty, k / 2 log N (stuck spool: one parameter)."""
    est = ESTIMATORS[rule.estimator]
    return 0.5 * max(est.n_params, 1) * math.log(max(n_post, 2))


def discount(fit: CandidateFit, rate: float, n_post: int) -> None:
    """Take from ``fit``'s score what its candidate gains on the rig's healthy logs over as many
    post-onset samples, and say so in its evidence."""
    if rate <= 0.0 or fit.decisive:
        return
    healthy = rate * n_post
    fit.score -= healthy
    fit.details["healthy_gain"] = healthy
    # right after the likelihood gain it qualifies, before any verdict on the size
    fit.evidence.insert(1, f"of which {healthy:.1f} is what it gains on this rig's healthy logs over as long a window "
                           "(the model error it soaks up, learnt by calibration) and is not counted")
