"""Calibrate detection on healthy logs: residual normalisation and CUSUM thresholds.

For each residual the healthy mean and standard deviation (or its model-error map) are learnt
(over the samples the model is trusted on), then every CUSUM of the normalised residual is run
over all the healthy data, each log seen through maps fitted without it (CROSS_MIN_LOGS), and its
threshold set for the asked mean time between false alarms (engine.evaluate.calibrate_threshold),
the budget shared among the statistics so that the actuator as a whole meets it. The operating
hours are the unmasked time.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from dataclasses import replace

import numpy as np

from ..logdata import ActuatorLog
from ..model.actuator import ActuatorModel
from ..model.params import Rig
from . import evaluate
from .calibration import Calibration
from .evaluate import (DEFAULT_FALSE_ALARM_HOURS, K_MEAN, K_VAR, KINDS, ChannelNorm, calibrate_threshold,
                       cusum_run, excursion_peaks)
from .balance import NAME as BALANCE
from .balance import SOURCES as BALANCE_SOURCES
from .balance import TESTED as BALANCE_TESTED
from .balance import DRAW_MARGIN, balance_column, largest_draw, new_gate
from .generator import FilterTuning
from .isolation_baseline import healthy_rates
from .kalman import KalmanResidual
from .kinematic import NAME as KINEMATIC
from .modelerror import DEFAULT_ORDER, ErrorMap, Whitener, fit_error_map
from .opening import NAMES as OPENING
from .opening import SOURCES as OPENING_SOURCES
from .opening import opening_columns
from .pipeline import Diagnoser, prepare
from .rules import load_rules

MIN_HOURS_WARNING = 0.5
SLOW = (*OPENING, BALANCE)  # the statistics built from the whitened pressure residuals, already scaled
MAPPED_FLOOR = 2.0
# The pressures against the opening (engine.opening) are slow statistics: long excursions, few in
# a few minutes, and a fresh log of another length and profile goes further (on the foreign rig
# f3, 120 s closed-loop logs took the first form to 1.1-1.7 x the largest of the 3 min of training; dev
# runs). So their tail is taken as exponential (calibrate's shape_for) and their threshold is at
# least 3 x the largest healthy excursion (BENCHMARKS.md, "The residuals against the opening").
OPENING_FLOOR = 3.0
# On unless asked not to (calibrate's ``opening``, `fit --no-opening-test`, benchmarks/detection.py
# --no-opening). It finds most of the valve and supply faults the plain tests miss (quick foreign
# suite 93 -> 109 of 120 nominal faults). It was off while it raised a false alarm on the 10 min
# open-loop log of foreign rig f1, at 95 s and, with held-out thresholds, at 98 s; with its tuned
# shift engine.opening.THETA at 1.6 it raised none on that set, on a second set of fresh 10 min logs
# and on the quick suite (benchmarks/long_healthy.py [--seed-shift 10]; BENCHMARKS.md "The test
# against the opening on by default").
OPENING_DEFAULT = True
# The chambers' balance (engine.balance), for the leaks: a slow statistic like the opening's, with
# the same exponential tail and floor (SLOW, below), tested within the supply draws of the healthy
# logs (its draw gate). On by default (`fit --no-balance-test` leaves it out): it finds 3 more of the
# quick foreign suite's 120 nominal faults with no false alarm there or on the long logs of both
# sets; without the gate a supply's droop on strokes wider than the training's crossed its threshold
# 12.8 x on one long log (BENCHMARKS.md, "The chambers' balance within the healthy logs' draws").
BALANCE_DEFAULT = True
# Thresholds are set on held-out residuals: with CROSS_MIN_LOGS healthy logs or more, each log is seen
# through maps fitted on the others (at most CROSS_FOLDS fits, logs grouped round-robin), as a fresh
# log of another profile will be seen. A map fitted on a log explains that log's model error better
# than a new one's: in-sample, 3 min of training on foreign rig f1 gave thresholds of 22-57, and 10 min
# healthy logs then crossed them at dwells (benchmarks/long_healthy.py). The held-out residuals
# already carry the map's error on unseen data, so their floor is CROSS_FLOOR, not MAPPED_FLOOR
# (BENCHMARKS.md, "Held-out thresholds").
CROSS_MIN_LOGS = 3
CROSS_FOLDS = 6
CROSS_FLOOR = 1.25
# A mapped residual's sign at an operating point the training did not show is not known: its two
# mean statistics get thresholds of one order, each at least SIGN_FLOOR x the other. On foreign rig
# f5 the chamber-n residual's upward threshold had come out at 36 against 706 downward, and five
# healthy 120 s logs of the quick suite alarmed at dwells near the top of the stroke (BENCHMARKS.md).
SIGN_FLOOR = 0.5
# The end stops' readings (engine.stages.END_STOP_SETTLE_S): learnt from the samples resting on
# a stop (in contact past the settling time, the readings over it within 6 noise sigma and two
# ADC steps), for an end the logs rest on at least END_STOP_MIN_RESTS times and
# END_STOP_MIN_S in all. Tolerance: twice the largest deviation seen there, at least
# END_STOP_TOL_FLOOR_M. `fit`'s note prints each end's tolerance; on the five independent plants
# (3 min of logs each; a dev run, BENCHMARKS.md) the rests lay within 0.14-0.18 mm of their
# median (5-6 sigma of the position noise), so a bias from ~0.3 mm that starts on a stop shows.
END_STOP_MIN_RESTS = 3
END_STOP_MIN_S = 0.2
END_STOP_TOL_FLOOR_M = 1e-4


def learn_end_stops(preps, stroke: float, noise_m: float, resolution_m: float) -> tuple[dict, list[str]]:
    """Each end's reading while resting on it and its tolerance, from prepared healthy logs
    (``Calibration.end_stops``), and a note of what was learnt."""
    from .pipeline import end_stop_contact
    from .stages import END_STOP_SETTLE_S, RING_MAX

    still = 6.0 * noise_m + 2.0 * resolution_m
    rests: dict[str, list[np.ndarray]] = {"low": [], "high": []}
    count = {"low": 0, "high": 0}
    seconds = {"low": 0.0, "high": 0.0}
    for prep in preps:
        if not prep.block.present[0]:
            continue
        x = prep.block.Y[:, 0]
        n_set = min(int(np.ceil(END_STOP_SETTLE_S / prep.dt)), RING_MAX - 1)  # as the causal test (engine.stages)
        contact = end_stop_contact(x, stroke, prep.dt)
        # stretches of contact; within each, the samples past the settling time whose last
        # n_set readings span no more than the noise allows
        edges = np.flatnonzero(np.diff(np.concatenate([[0], contact.astype(np.int8), [0]])))
        for a, b in zip(edges[::2], edges[1::2]):
            if b - a <= n_set:
                continue
            seg = x[a:b]
            win = np.lib.stride_tricks.sliding_window_view(seg, n_set + 1)
            ok = (win.max(axis=1) - win.min(axis=1)) <= still
            vals = seg[n_set:][ok]
            if len(vals) == 0:
                continue
            end = "low" if float(np.median(vals)) < 0.5 * stroke else "high"
            rests[end].append(vals)
            count[end] += 1
            seconds[end] += len(vals) * prep.dt
    out, said = {}, []
    for end in ("low", "high"):
        if count[end] < END_STOP_MIN_RESTS or seconds[end] < END_STOP_MIN_S:
            said.append(f"{end} stop: rested on {count[end]} time(s), not learnt")
            continue
        v = np.concatenate(rests[end])
        ref = float(np.median(v))
        tol = max(2.0 * float(np.max(np.abs(v - ref))), END_STOP_TOL_FLOOR_M)
        out[f"{end}_m"], out[f"{end}_tol_m"] = ref, tol
        out["still_m"] = still  # what counts as resting (engine.stages applies the same test)
        said.append(f"{end} stop reads {ref * 1e3:.3f} mm (+-{tol * 1e3:.2f} mm; {count[end]} rests)")
    return out, [("end stops (a reading off its stop's while resting there is judged, not masked): " + "; ".join(said))]


def floor_for(rname: str, norm: ChannelNorm, held_out: bool = False) -> float:
    """The least threshold, as a multiple of the largest healthy excursion seen in training
    (``held_out``: the excursions of residuals seen through maps not fitted on them, CROSS_FLOOR).

    A mapped residual's tail is the rare fast transients the map leaves, few in a few minutes of
    training; the kinematic residual's, the abrupt stops and breakaways of a sticking piston, where
    the accelerometer's low-pass is not the pure delay the filter assumes (engine.kinematic): both
    never below MAPPED_FLOOR x the largest seen. On rig f1 a fresh closed-loop healthy log took the
    kinematic residual to 0.93 x a threshold set at 1.25 x (BENCHMARKS.md, "The kinematic residual";
    measured before the benchmark plant's accelerometer artefact was fixed, which made part of it).
    The pressures against the opening and the chambers' balance: OPENING_FLOOR. Every threshold is
    also at least evaluate.min_threshold (4 clipped samples)."""
    if rname in SLOW:
        return OPENING_FLOOR
    if held_out and norm.error_map is not None:
        return CROSS_FLOOR
    return MAPPED_FLOOR if norm.error_map is not None or rname == KINEMATIC else 1.25


def threshold_firmness(peaks, x_logs, hours: float, per_statistic_hours: float, norms, shape_for,
                       held_out: bool = False) -> str | None:
    """How firm the thresholds are: each recalibrated on either half of the healthy logs (the
    even and the odd ones, or each log's two halves when there is one); the largest relative
    change says what the data pin down, and which statistic it is."""
    n_logs = len(x_logs)
    halves: list[dict] = [{}, {}]
    for (rname, kind), chunks in peaks.items():
        for i, c in enumerate(chunks):
            if n_logs >= 2:
                halves[i % 2].setdefault((rname, kind), []).append(c)
            else:
                mid = len(c) // 2
                halves[0].setdefault((rname, kind), []).append(c[:mid])
                halves[1].setdefault((rname, kind), []).append(c[mid:])
    worst, where = 0.0, None
    for half in halves:
        for (rname, kind), chunks in half.items():
            pk = np.concatenate(chunks)
            if not len(pk):
                continue
            h_half = calibrate_threshold(pk, hours / 2, per_statistic_hours, max_shape=shape_for(rname),
                                         floor=floor_for(rname, norms[rname], held_out), kind=kind)
            h = norms[rname].threshold(kind)
            change = abs(h_half - h) / h
            if change > worst:
                worst, where = change, f"{rname}:{kind}"
    if where is None:
        return None
    verdict = "firm" if worst < 0.2 else ("fair" if worst < 0.5 else "loose: more healthy logs, over the profiles the rig runs, would move them")
    return (f"threshold firmness: recalibrated on either half of the healthy logs, the thresholds move by at most "
            f"{100 * worst:.0f} % ({where}): {verdict}")


COULOMB_SMOOTHINGS_M_PER_S = (0.0005, 0.001, 0.002, 0.005)


def choose_coulomb_smoothing(rig: Rig, logs: Iterable[tuple[str, ActuatorLog, float | None]],
                             tuning: FilterTuning | None = None) -> tuple[Rig, float]:
    """The rig with the Coulomb smoothing speed v_eps (friction = F_c tanh(v / v_eps)) that makes
    the healthy logs most likely to the detection filter, and that speed.

    A real piston sticks: held by static friction it does not move while the chambers' forces
    differ. The smoothed law can hold a force difference dF < F_c only by moving at
    v_eps atanh(dF / F_c), so with a wide knee the filter invents a creeping velocity at every
    dwell, and through the chambers' compression terms a pressure error that lasts the whole
    dwell (a healthy false alarm on an independent plant; benchmarks/detection.py --suite
    foreign). A narrow knee holds the piston; too narrow, and the linearisation misses the
    reversals. The likelihood decides, over COULOMB_SMOOTHINGS_M_PER_S."""
    logs = list(logs)
    best = None
    for v_eps in COULOMB_SMOOTHINGS_M_PER_S:
        cand = rig.with_(load=replace(rig.load, coulomb_smoothing_m_per_s=v_eps))
        model = ActuatorModel(cand)
        ll = 0.0
        for _, act, null_v in logs:
            prep = prepare(act, model, null_v)
            gen = KalmanResidual(model, prep.dt, prep.block.present, tuning or FilterTuning())
            ll += float(np.sum(gen.run_full(prep.block)[3][~prep.block.mask]))
        if best is None or ll > best[0]:
            best = (ll, cand, v_eps)
    return best[1], best[2]


def choose_acceleration_lag(rig: Rig, logs: Iterable[tuple[str, ActuatorLog, float | None]]) -> tuple[Rig, float | None]:
    """The rig with the accelerometer lag (sensors.acceleration_lag_s) that makes the kinematic
    residual of the healthy logs most likely, and that lag; None where no log has both position
    and acceleration. An accelerometer reports late by its bandwidth (two poles at 300 Hz: 1 ms),
    and at 1 kHz a millisecond of lag leaves the double integral a position error proportional to
    the speed: on the independent plant f1 the kinematic residual's lag-one correlation went from
    0.38 with no lag to -0.01 with the lag chosen (benchmarks/kinematic_lag.py)."""
    from .kinematic import LAGS_S, KinematicResidual, log_likelihood

    model = ActuatorModel(rig)
    blocks = []
    for _, act, null_v in logs:
        prep = prepare(act, model, null_v)
        if prep.block.present[0] and prep.block.present[3]:
            blocks.append(prep)
    if not blocks:
        return rig, None
    best = None
    for lag in LAGS_S:
        sensors = replace(rig.sensors, acceleration_lag_s=lag)
        ll = 0.0
        for prep in blocks:
            kin = KinematicResidual(sensors, prep.dt)
            ll += log_likelihood(kin, kin.push(prep.block.Y[:, 0], prep.block.Y[:, 3], prep.block.mask))
        if best is None or ll > best[0]:
            best = (ll, lag)
    return rig.with_(sensors=replace(rig.sensors, acceleration_lag_s=best[1])), best[1]


# The grids stop at 10 % (flow) and 5 % (force). On independent plants the likelihood climbs to
# the top of any grid (0.5: a few fast transients dominate a Gaussian likelihood), and a relative
# flow error that large is the size of the faults it then hides: a 30 % valve gain loss, a leak's
# flow. Held at 0.1 / 0.05 the foreign suite had no false alarm in 1.7 h of healthy logs against 5
# at 0.5 / 0.1-0.3, 1 early alarm of 120 against 3, class / component right 100 / 96 % against
# 94 / 91 %, and detected 69 % against 72 % (BENCHMARKS.md, "The ADC step, the CUSUM clip and the
# tail's shape"). With the capped grid (every foreign rig chose the caps): 74 % detected against 72 %,
# no healthy log alarmed against 1 of 10, 2 early alarms against 3, class / component 99 / 96 %.
# pneudiag's own plants choose 0 / 0, below both caps (benchmarks/model_error_choice.py).
FLOW_ERRORS = (0.0, 0.05, 0.1)
FORCE_ERRORS = (0.0, 0.05)


def choose_model_error(model, preps, tuning: FilterTuning) -> FilterTuning:
    """The relative flow and force errors (FilterTuning.flow_error, force_error) that make the
    healthy logs most likely: the summed log-likelihood of the detection filter's innovations
    (maximum likelihood of the noise model, the textbook way to tune a Kalman filter's
    noise), over a grid, one coordinate at a time. Given ones (non-zero) are kept."""
    if tuning.flow_error or tuning.force_error:
        return tuning

    def loglik(t: FilterTuning) -> float:
        total = 0.0
        for prep in preps:
            gen = KalmanResidual(model, prep.dt, prep.block.present, t)
            ll = gen.run_full(prep.block)[3]
            total += float(np.sum(ll[~prep.block.mask]))
        return total

    best, best_ll = tuning, loglik(tuning)
    for _ in range(2):
        for field, grid in (("flow_error", FLOW_ERRORS), ("force_error", FORCE_ERRORS)):
            for value in grid:
                cand = replace(best, **{field: value})
                if cand == best:
                    continue
                ll = loglik(cand)
                if ll > best_ll:
                    best, best_ll = cand, ll
    return best


def _detection_view(model, gen, rnames, r, zs, u, mask, t, norms, draw_max: float = math.inf) -> np.ndarray:
    """One healthy log's residuals as detection sees them under ``norms``: normalised, through the
    error maps and whitened, and the pressures against the opening and the chambers' balance built
    from them (the balance's draw gate at ``draw_max``)."""
    x = np.empty_like(r)
    for j, rname in enumerate(rnames):
        n = norms[rname]
        x[:, j] = (r[:, j] - n.mean) / n.std
    m = len(gen.residual_names)
    w = Whitener(model, [norms[n].error_map for n in gen.residual_names], gen.F)
    if w.any:
        x[:, :m] = w.push(np.ascontiguousarray(x[:, :m]), zs, u, mask)
    for name, source in zip(OPENING, OPENING_SOURCES):
        if name in rnames:
            x[:, rnames.index(name)] = opening_columns(x, [rnames.index(source)], u, t, t[0])[:, 0]  # one run a log
    if BALANCE in rnames:
        x[:, rnames.index(BALANCE)] = balance_column(x, [rnames.index(s) for s in BALANCE_SOURCES], t, t[0], u, zs,
                                                     new_gate(model.p_supply, model.b, draw_max))
    return x


def _folds(n_logs: int) -> list[list[int]]:
    """The held-out groups of logs: round-robin into at most CROSS_FOLDS groups."""
    k = min(n_logs, CROSS_FOLDS)
    return [list(range(i, n_logs, k)) for i in range(k)]


def _held_out_view(model, per_log, feats, norms, maps, ar_order, fold: list[int], draw_max: float = math.inf) -> list:
    """The logs of ``fold`` as detection sees them through error maps fitted on the other logs
    (a channel whose map cannot be fitted without them keeps the map fitted on all)."""
    held = dict(norms)
    for rname in maps:
        rows = [(r[:, rnames.index(rname)], f, mask) for j, ((gen, rnames, r, _zs, _u, mask, _t), f) in
                enumerate(zip(per_log, feats)) if j not in fold and rname in gen.residual_names]
        emap = fit_error_map([a for a, _, _ in rows], [f[0] for _, f, _ in rows], [f[1] for _, f, _ in rows],
                             [~m & np.isfinite(a) for a, _, m in rows], ar_order) if rows else None
        if emap is not None:
            held[rname] = ChannelNorm(error_map=emap)
    return [(per_log[i][1], _detection_view(model, *per_log[i], held, draw_max), per_log[i][5]) for i in fold]


def calibrate(logs: Iterable[tuple[str, ActuatorLog, float | None]], rig: Rig, *,
              false_alarm_hours: float = DEFAULT_FALSE_ALARM_HOURS, tuning: FilterTuning | None = None,
              source: str = "pneudiag fit", progress: Callable[[str], None] | None = None,
              error_map: bool = True, ar_order: int = DEFAULT_ORDER,
              max_tail_shape: float | None = None, model_error: bool = True,
              opening: bool | None = None, balance: bool | None = None,
              isolation_baseline: bool = True) -> tuple[Calibration, list[str]]:
    """A calibration from healthy ``logs`` (name, actuator log, valve null or None), and notes.

    ``model_error``: choose the detection filter's relative flow and force errors on these logs
    (``choose_model_error``) unless ``tuning`` is given with them set.

    ``opening``: test the pressure residuals against the commanded opening too (engine.opening);
    None: OPENING_DEFAULT (on: the note there says why). ``balance``: test the sum of the two
    pressure residuals (engine.balance); None: BALANCE_DEFAULT. ``isolation_baseline``: learn what each
    isolation candidate gains on these logs, which isolation then does not count (engine.isolation_baseline).

    ``error_map``: learn each residual's systematic model error, scale and colour on these logs
    and take them out before the CUSUMs (engine.modelerror); ``ar_order`` is the whitening
    filter's order. ``max_tail_shape`` caps the generalised Pareto shape of the threshold
    extrapolation (engine.evaluate; default MAX_TAIL_SHAPE). A mapped residual is close to white,
    but its tail is the rare fast transients the map leaves, and a few minutes of training see
    few of them: its threshold is at least CROSS_FLOOR x the largest held-out excursion (with
    CROSS_MIN_LOGS logs or more), else MAPPED_FLOOR x the largest in-sample one, and its up and
    down thresholds are within 1 / SIGN_FLOOR of each other.
    Measured on the foreign suite (BENCHMARKS.md): an exponential tail without that floor gave
    thresholds of 17-100 and healthy alarms on 4 of 10 logs."""
    logs = list(logs)
    tuning = tuning or FilterTuning()
    model = ActuatorModel(rig)
    preps = [prepare(act, model, null_v) for _, act, null_v in logs]  # once: the tuning does not change them
    end_stops, stop_notes = learn_end_stops(preps, model.stroke, rig.sensors.position_noise_m,
                                            rig.sensors.position_resolution_m)
    if end_stops:  # the masks detection will use
        preps = [prepare(act, model, null_v, end_stops) for _, act, null_v in logs]
    if model_error:
        tuning = choose_model_error(model, preps, tuning)
    # the kinematic residual (engine.kinematic) and the pressures against the opening (engine.opening)
    # are learnt with the others where their readings are logged
    base = Calibration(tuning=tuning, false_alarm_hours=false_alarm_hours, source=source, kinematic=True,
                       opening=OPENING_DEFAULT if opening is None else opening,
                       balance=BALANCE_DEFAULT if balance is None else balance)
    diag = Diagnoser(rig, load_rules(), base, keep_traces=False)
    per_log = []  # (filter, residual names, raw residuals, prior states, commanded opening, mask, times)
    seconds = 0.0
    say = progress or (lambda _msg: None)
    for i, ((name, _, _), prep) in enumerate(zip(logs, preps)):
        say(f"residuals of {name} ({i + 1} of {len(logs)})")
        stage = diag.residual_stage(prep.dt, prep.block.present)
        stage.start(prep.block)
        r, zs, _, _ = stage.push(prep.block)  # normalised by the uncalibrated defaults: mean 0, std 1
        per_log.append((stage.gen, stage.names, r, zs, prep.block.u_open, prep.block.mask, prep.block.t))
        seconds += float((~prep.block.mask).sum()) * prep.dt
    if not per_log:
        return base, ["no healthy data to calibrate on"]
    notes = []
    names = sorted({n for _, rnames, *_ in per_log for n in rnames})
    maps: dict[str, ErrorMap] = {}
    if error_map:  # the Kalman residuals' model error; the kinematic residual has no model to be wrong
        say("model-error maps")
        feats = [Whitener(diag.model, [None] * len(gen.residual_names), gen.F).features(zs, u)
                 for gen, _, r, zs, u, mask, _ in per_log]
        for rname in names:
            rows = [(r[:, rnames.index(rname)], f, mask) for (gen, rnames, r, zs, u, mask, _), f in zip(per_log, feats)
                    if rname in gen.residual_names]
            if not rows:
                continue
            emap = fit_error_map([a for a, _, _ in rows], [f[0] for _, f, _ in rows], [f[1] for _, f, _ in rows],
                                 [~m & np.isfinite(a) for a, _, m in rows], ar_order)
            if emap is not None:
                maps[rname] = emap
    # the residuals as detection will see them: through the maps, else normalised by mean and std
    norms: dict[str, ChannelNorm] = {}
    for rname in names:
        if rname in maps:
            norms[rname] = ChannelNorm(error_map=maps[rname])
            continue
        if rname in SLOW:  # built from the pressure residuals as detection sees them (below), already scaled
            norms[rname] = ChannelNorm()
            continue
        values = np.concatenate([r[~mask, rnames.index(rname)] for gen, rnames, r, zs, u, mask, _ in per_log
                                 if rname in rnames])
        values = values[np.isfinite(values)]
        norms[rname] = ChannelNorm(mean=float(np.mean(values)), std=float(np.std(values)) or 1.0)
    # the balance is tested within the supply draws these logs made (engine.balance)
    draw_max = math.inf
    if BALANCE in names:
        draw_max = DRAW_MARGIN * max((largest_draw(r, [rnames.index(c) for c in BALANCE_SOURCES], t, u, zs, mask, diag.model.p_supply,
                                     diag.model.b) for gen, rnames, r, zs, u, mask, t in per_log if BALANCE in rnames),
                       default=math.inf)
    # the healthy residuals the thresholds are set on (CROSS_MIN_LOGS): held out, else in-sample
    held_out = bool(maps) and len(per_log) >= CROSS_MIN_LOGS
    if held_out:
        x_cal = []
        folds = _folds(len(per_log))
        for i, fold in enumerate(folds):  # the costly part: one set of maps fitted per fold
            say(f"held-out maps {i + 1} of {len(folds)}")
            x_cal += _held_out_view(diag.model, per_log, feats, norms, maps, ar_order, fold, draw_max)
    else:
        x_cal = [(rnames, _detection_view(diag.model, gen, rnames, r, zs, u, mask, t, norms, draw_max), mask)
                 for gen, rnames, r, zs, u, mask, t in per_log]
    say("thresholds")
    hours = seconds / 3600.0
    peaks: dict[tuple[str, str], list[np.ndarray]] = {}
    for rnames, x, mask in x_cal:
        for j, rname in enumerate(rnames):
            g, _ = cusum_run(x[:, j], mask, K_MEAN, K_VAR, np.zeros(3), evaluate.CLIP)
            for i, kind in enumerate(KINDS):
                if kind == "var" and rname in SLOW:  # it would repeat the pressure residuals' (engine.opening)
                    continue
                if rname == BALANCE and kind not in BALANCE_TESTED:  # air gained is no leak (engine.balance)
                    continue
                peaks.setdefault((rname, kind), []).append(excursion_peaks(g[:, i]))
    # The budget is the actuator's: any of its statistics may raise the one false alarm per
    # false_alarm_hours, so each gets 1 / len(peaks) of it (Bonferroni; they are correlated,
    # which only makes it conservative).
    per_statistic_hours = false_alarm_hours * len(peaks)

    def shape_for(rname: str) -> float:
        if rname in SLOW:
            # A CUSUM of increments with a negative drift has excursion maxima with an exponential
            # tail (Cramer-Lundberg); the slow statistics against the opening have few, long
            # excursions in a few minutes, to which a fitted shape is noise.
            return 0.0
        return evaluate.MAX_TAIL_SHAPE if max_tail_shape is None else max_tail_shape

    for (rname, kind), chunks in peaks.items():
        h = calibrate_threshold(np.concatenate(chunks), hours, per_statistic_hours, max_shape=shape_for(rname),
                                floor=floor_for(rname, norms[rname], held_out), kind=kind)
        setattr(norms[rname], f"h_{kind}", h)
    firmness = threshold_firmness(peaks, x_cal, hours, per_statistic_hours, norms, shape_for, held_out)
    for rname, n in norms.items():
        if n.error_map is not None and rname not in SLOW:
            n.h_up, n.h_down = max(n.h_up, SIGN_FLOOR * n.h_down), max(n.h_down, SIGN_FLOOR * n.h_up)
    for rname in SLOW:
        if rname in norms:
            norms[rname].h_var = math.inf  # not tested
    if BALANCE in norms:
        for kind in set(KINDS) - set(BALANCE_TESTED):
            setattr(norms[BALANCE], f"h_{kind}", math.inf)
    if firmness is not None:
        notes.append(firmness)
    if held_out:
        k = min(len(per_log), CROSS_FOLDS)
        without = "it" if k == len(per_log) else f"its group (the logs dealt into {k} groups)"
        notes.append(f"thresholds set on held-out residuals: each of the {len(per_log)} healthy logs seen through "
                     f"model-error maps fitted without {without} ({k} fits)")
    if hours < MIN_HOURS_WARNING:
        notes.append(f"only {hours * 60:.0f} min of healthy operation: thresholds for one false alarm per "
                     f"{false_alarm_hours:g} h extrapolate {false_alarm_hours / hours:.0f} x beyond what was seen; "
                     f"{MIN_HOURS_WARNING * 60:.0f} min or more of healthy logs, over the profiles the rig runs, make them firmer")
    rates = {}
    if isolation_baseline:
        rates = healthy_rates(diag, [(name, prep, gen, zs) for (name, _, _), prep, (gen, _, _, zs, *_)
                                     in zip(logs, preps, per_log)], say)
    cal = Calibration(norms, base.tuning, false_alarm_hours, hours, source, kinematic=KINEMATIC in norms,
                      end_stops=end_stops, opening=any(n in norms for n in OPENING), balance=BALANCE in norms,
                      balance_draw_max=draw_max if BALANCE in norms else math.inf, isolation_baseline=rates)
    if rates:
        top = max(rates, key=rates.get)
        notes.append(f"isolation: what each candidate fault gains on these healthy logs (model error it soaks up) is "
                     f"not counted after an alarm; the most, {top}, {rates[top]:.3g} of log-likelihood a sample")
    if BALANCE in norms and math.isfinite(draw_max):
        notes.append(f"the chambers' balance (the leak test) is tested while the valve draws up to {100 * draw_max:.0f} % of "
                     f"its full-open flow from the supply, {DRAW_MARGIN:g} x the largest draw of these logs: a supply droops "
                     "on wider strokes, which the model leaves out; healthy logs of the widest strokes the rig makes "
                     "extend it")
    notes.extend(stop_notes)
    return cal, notes


def commission(logs: Iterable[tuple[str, ActuatorLog, float | None]], rig: Rig, **calibrate_kw) -> tuple[Rig, list[str]]:
    """What `pneudiag fit` does after identifying the rig: choose the friction knee
    (choose_coulomb_smoothing), then calibrate detection on the same healthy logs. Returns the
    rig with its calibration, and the notes."""
    logs = list(logs)
    say = calibrate_kw.get("progress") or (lambda _msg: None)
    say("the friction knee")
    rig, v_eps = choose_coulomb_smoothing(rig, logs, calibrate_kw.get("tuning"))
    say("the accelerometer's lag")
    rig, lag = choose_acceleration_lag(rig, logs)
    cal, notes = calibrate(logs, rig, **calibrate_kw)
    t = cal.tuning
    notes.insert(0, f"friction knee (Coulomb smoothing) {v_eps * 1e3:g} mm/s; the model's relative errors, flow "
                    f"{100 * t.flow_error:g} % and force {100 * t.force_error:g} %, chosen on the healthy logs by "
                    "the detection filter's likelihood")
    if lag is not None:
        notes.insert(1, f"accelerometer lag {lag * 1e3:g} ms, chosen on the healthy logs by the kinematic residual's "
                        "likelihood (position against the acceleration integrated twice)")
    return rig.with_(calibration=cal.to_dict()), notes
