"""Isolation and sizing: which fault explains the residuals best, and how big it is.

After an alarm, every fault the rules list (and the channels allow) is fitted over a window
around it:
- parametric faults (leaks, valve gain loss and null shift, supply drop, friction, sensor
  bias / drift / gain): the filter is augmented with the fault's size (engine.ekf), which it
  estimates; the hypothesis is scored by the gain in log-likelihood of the data over the
  healthy filter on the same window, less a BIC penalty of k/2 log N for its k parameters;
- a stuck spool: the same filter with the valve command ignored (the opening a free state);
- stuck sensors, dropouts and noisy sensors: direct tests on the signal (a stuck sensor
  repeats one value, a dropout reads zero or the impossible, a noisy one widens its own
  residual only), scored as the likelihood gain of the variance they explain.
Scores become confidences through the rules' priors and signature agreement (a softmax of
the penalised log-likelihoods): where two candidates fit about as well, both are reported
(``alternatives``), which is what DESIGN.md predicts for a chamber leak against the edge of
the valve feeding it, and for a null shift against an internal leak.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..model.actuator import ActuatorModel
from ..model.valve import orifice_flow
from .ekf import HYP_NONE, ekf_run_inputs
from .generator import Block, FilterTuning, measurement_variances
from .hypotheses import ESTIMATORS, Estimator
from .lpv import NZ, SENSORS, STOP_BAND_M, scale_vector
from .rules import FaultRule, Rules

AIR_DENSITY_ANR = 1.185  # kg/m^3 at 20 degC, 1 atm, 65 % RH (ISO 8778 ANR), for l/min (ANR)
_P0_WINDOW = np.array([2e3, 2e3, 1e-4, 0.01, 0.02]) ** 2
STUCK_SEARCH_S = 1.0  # a stuck reading's run may start this long after the estimated onset
# A parametric fault is an explanation only if its fitted size is told from zero: |theta| at least
# SIZE_Z_MIN of its standard deviation at the window's end. The augmented filter's size state can
# also wander over the window and soak up model error, and its likelihood gain then says nothing
# about a fault: on foreign rig f3 a nominal chamber-n leak was named a position gain of -0.05 %
# (0.3 sd from zero), with a larger gain than the leak's own fit (66 sd from zero; dev run).
SIZE_Z_MIN = 2.0
# The piston moved while a reading held: at least MOVING_SAMPLES acceleration readings beyond
# MOVING_SIGMAS of the accelerometer's noise from their median (at rest noise alone puts one sample
# in ~2 million there; foreign rig f5's piston slamming into its other stop put 18 of a 1928-sample
# run there). A gentle stroke may stay below it (the seed rig's 40 % open square peaks at 4 sigma):
# then nothing proves the piston moved, and a reading held on a stop is not called stuck.
MOVING_SIGMAS = 5.0
MOVING_SAMPLES = 5


@dataclass
class CandidateFit:
    rule: FaultRule
    score: float  # penalised log-likelihood gain over the healthy model
    theta: float | None = None  # estimated size, SI (drift: rate per second)
    theta_std: float | None = None
    consistent: bool = True
    signature_factor: float = 1.0
    evidence: list[str] = field(default_factory=list)
    details: dict = field(default_factory=dict)
    confidence: float = 0.0
    decisive: bool = False  # a signal test that fired: a stuck value or a dropout is certain


@dataclass
class Window:
    block: Block
    k_on: int  # onset, relative to the window
    z0: np.ndarray
    nominal_ll: float
    nominal_innov: np.ndarray
    nominal_svar: np.ndarray
    baseline: np.ndarray | None = None  # (m, 4) healthy readings before the onset, masked ones left out


def _run(model: ActuatorModel, w: Window, used, tuning: FilterTuning, est: Estimator | None, u_open=None,
         spool_var0: float | None = None):
    """One filter over the window: the healthy model, or the model with a fault's size as a state.

    Every filter starts ``pre_onset_s`` before the onset, so that all of them have converged
    when the fault appears; the fault's size is held at zero until the onset and then set
    free with a wide prior (10 typical sizes), i.e. the fault switches on at the onset. An
    abrupt fault is then learnt as a size, and the healthy model pays for the jump in full.
    """
    b = w.block
    n_aug = est.n_params if est is not None and est.hyp_kind is not None else 0
    z0 = np.concatenate([w.z0, np.zeros(n_aug)])
    scale = np.concatenate([scale_vector(), np.full(n_aug, est.theta_scale if n_aug else 1.0)])
    p0 = np.concatenate([_P0_WINDOW, np.zeros(n_aug)])
    prior = np.full(n_aug, (10 * est.theta_scale) ** 2 if n_aug else 0.0)
    if spool_var0 is not None:
        p0[4] = spool_var0
    # A fault's size is a constant (or a slow ramp): a slow random walk, 2 % of its typical
    # size per sqrt(s), so that it cannot wander to absorb what another fault explains better.
    # After the states' densities, the model's relative errors (ekf._relative_errors): every
    # hypothesis filter carries the same model error as the detection filter, so that a fault
    # is not chosen for explaining what the model gets wrong in a fast stroke.
    q = np.concatenate([tuning.vector(), np.full(n_aug, (0.02 * est.theta_scale) ** 2 if n_aug else 0.0),
                        [tuning.flow_error**2, tuning.force_error**2]])
    aug = slice(NZ, NZ + n_aug)
    if n_aug == 2:  # drift: b is driven by d; only d wanders
        q[NZ] = (est.theta_scale * 1e-3) ** 2
        prior[0] = (est.theta_scale * 0.1) ** 2
    kind = est.hyp_kind if n_aug else HYP_NONE
    index = est.hyp_index if n_aug else -1
    u = b.u_open if u_open is None else u_open
    dt = float(np.median(np.diff(b.t)))
    R = measurement_variances(model)
    F0 = np.array([1.0, 0, 0, 0, 0, 1.0])

    def seg(lo, hi, z, P, qq):
        none = np.zeros(hi - lo, dtype=np.bool_)  # the filter runs through masks; scoring skips them
        supply = np.empty(0) if b.supply is None else np.ascontiguousarray(b.supply[lo:hi], dtype=float)
        return ekf_run_inputs(u[lo:hi], supply, b.Y[lo:hi], used, none, model.params, F0, qq, R, z, P, dt, scale, kind,
                              index, model.half_range_v)

    if n_aug == 0 or w.k_on == 0:
        P = np.diag(p0 + np.concatenate([np.zeros(NZ), prior]))
        return seg(0, len(b.t), z0, P, q)
    # The size is held at zero before the onset and freed around it. A CUSUM's change-point
    # estimate is good to a few samples, and an abrupt fault must find its size free at its
    # first sample: over +-ONSET_SLACK_S the size may jump (a large random walk, a prior's
    # worth of variance over the stretch), then it wanders slowly (q).
    frozen = q.copy()
    frozen[aug] = 0.0
    slack = max(1, int(ONSET_SLACK_S / dt))
    k_free, k_set = max(1, w.k_on - slack), min(len(b.t) - 1, w.k_on + slack)
    loose = q.copy()
    loose[aug] = prior / (dt * (k_set - k_free))
    first = seg(0, k_free, z0, np.diag(p0), frozen)
    z1, P1 = first[5], first[6].copy()
    P1[NZ:, :] = 0.0
    P1[:, NZ:] = 0.0
    P1[NZ:, NZ:] = np.diag(prior) / (k_set - k_free)
    middle = seg(k_free, k_set, z1, P1, loose)
    second = seg(k_set, len(b.t), middle[5], middle[6], q)
    first = tuple(np.concatenate([a, c]) for a, c in zip(first[:5], middle[:5])) + middle[5:]
    joined = tuple(np.concatenate([a, c]) for a, c in zip(first[:5], second[:5]))
    return joined + (second[5], second[6])


ONSET_SLACK_S = 0.01
BASELINE_S = 5.0  # healthy data before the onset that signal tests compare with
BURN_IN_S = 0.0  # scored from the onset: an abrupt sensor fault shows most at its first sample


def _post_onset(loglik: np.ndarray, w: Window) -> float:
    """Log-likelihood after the hypothesis filters' burn-in, over the samples the model is trusted on."""
    k = w.k_on + int(BURN_IN_S / float(np.median(np.diff(w.block.t))))
    return float(loglik[k:][~w.block.mask[k:]].sum())


def window_for(model: ActuatorModel, block: Block, zs: np.ndarray, k_on: int, k_det: int, rules: Rules,
               used, tuning: FilterTuning) -> Window:
    dt = float(np.median(np.diff(block.t)))
    w0 = max(0, k_on - int(rules.settings.pre_onset_s / dt))
    w1 = min(len(block.t), k_det + int(rules.settings.isolation_window_s / dt))
    sub = Block(block.t[w0:w1], block.u_open[w0:w1], block.Y[w0:w1], block.mask[w0:w1],
                None if block.supply is None else block.supply[w0:w1])
    w = Window(sub, k_on - w0, zs[w0].copy(), 0.0, np.empty(0), np.empty(0))
    innov, svar, _, ll, *_ = _run(model, w, used, tuning, None)
    w.nominal_ll = _post_onset(ll, w)
    innov[sub.mask] = np.nan  # signatures and signal tests look only where the model is trusted
    b0 = max(0, k_on - int(BASELINE_S / dt))
    w.baseline = block.Y[b0:k_on][~block.mask[b0:k_on]]
    w.nominal_innov, w.nominal_svar = innov, svar
    return w


def _signature(rule: FaultRule, w: Window, rules: Rules) -> tuple[float, list[str]]:
    """Agreement of the post-onset innovation means with the rule's expected signs."""
    e = w.nominal_innov[w.k_on:] / np.sqrt(w.nominal_svar[w.k_on:])
    factor, notes = 1.0, []
    thr = rules.settings.signature_threshold
    for name, want in rule.signature:
        c = SENSORS.index(name.split(".")[1])
        col = e[:, c]
        if not np.isfinite(col).any():
            continue
        m = float(np.nanmean(col))
        seen = "+" if m > thr else "-" if m < -thr else "0"
        ok = want == "any" or seen == want or (want == "+-" and seen != "0")
        if not ok:
            factor *= rules.settings.signature_penalty
        notes.append(f"{name} mean {m:+.2f} (expected {want})")
    return factor, notes


def _zeros_between_far_readings(y: np.ndarray, level: float) -> tuple[np.ndarray, np.ndarray]:
    """Zero readings whose nearest non-zero readings on both sides exceed ``level`` in size,
    and the samples at such a level (those zeros, and the readings beyond ``level``)."""
    n = len(y)
    fin = np.isfinite(y)
    nonzero = fin & (y != 0.0)
    i = np.arange(n)
    prev = np.maximum.accumulate(np.where(nonzero, i, -1))
    nxt = np.minimum.accumulate(np.where(nonzero, i, n)[::-1])[::-1]
    vals = np.where(nonzero, np.abs(y), 0.0)
    far_prev = np.where(prev >= 0, vals[np.clip(prev, 0, n - 1)], 0.0) > level
    far_next = np.where(nxt < n, vals[np.clip(nxt, 0, n - 1)], 0.0) > level
    zeros = fin & (y == 0.0) & far_prev & far_next
    return zeros, zeros | (nonzero & (vals > level))


def _moving(w: Window, post: np.ndarray, a: int, run: int, model: ActuatorModel) -> bool:
    """Whether the acceleration readings over the run [a, a + run) of post's finite samples say the
    piston moved (MOVING_SIGMAS, MOVING_SAMPLES). True where the acceleration is not logged (nothing tells)."""
    acc = w.block.Y[w.k_on:, 3][np.isfinite(post)][a:a + run]
    acc = acc[np.isfinite(acc)]
    if len(acc) < MOVING_SAMPLES:
        return True
    level = MOVING_SIGMAS * math.sqrt(measurement_variances(model)[3])
    return int(np.count_nonzero(np.abs(acc - np.median(acc)) > level)) >= MOVING_SAMPLES


def _signal_test(est: Estimator, rule: FaultRule, w: Window, model: ActuatorModel) -> CandidateFit | None:
    c = est.hyp_index
    y = w.block.Y[:, c].copy()
    y[w.block.mask] = np.nan  # a piston resting on an end stop reads constant, honestly
    if not np.isfinite(y).any():
        return None
    post = y[w.k_on:]
    test = est.name.split(":")[0]
    if test == "sensor_stuck":
        fin = post[np.isfinite(post)]
        if len(fin) < 20:
            return None
        # The longest run of one repeated value that starts within STUCK_SEARCH_S of the onset,
        # while the model expects change. Not only from the onset itself: a CUSUM's change-point
        # estimate is the last time it was at zero, which may be a few hundred ms early when the
        # statistic wandered before the fault.
        edges = np.concatenate([[0], np.flatnonzero(np.diff(fin) != 0) + 1, [len(fin)]])
        lengths = np.diff(edges)
        dt = float(np.median(np.diff(w.block.t))) if len(w.block.t) > 1 else 1e-3
        starts = edges[:-1] < max(1, int(STUCK_SEARCH_S / dt))
        best = int(np.argmax(np.where(starts, lengths, 0)))
        a, run = int(edges[best]), int(lengths[best])
        z = w.nominal_innov[w.k_on:, c] / np.sqrt(w.nominal_svar[w.k_on:, c])
        z = z[np.isfinite(post)][a:a + run]
        surprise = float(np.nanmean(np.abs(z))) if np.isfinite(z).any() else 0.0
        fin = fin[a:]
        if c == 0 and not STOP_BAND_M <= fin[0] <= model.stroke - STOP_BAND_M and not _moving(w, post, a, run, model):
            # One reading on a stop while the accelerometer says the piston is still: a piston resting
            # there (held against the valve by a stuck spool, which stages.AWAY_S judges), no stuck sensor.
            return None
        # A noisy sensor (noise >= its quantum) repeating one value 200 times is no accident.
        if run >= 50 and run >= 0.5 * len(fin) and (surprise > 1.0 or run >= 200):
            return CandidateFit(rule, float(run), None, None, True, 1.0, decisive=True, evidence=
                                [f"{SENSORS[c]} repeats {fin[0]:.6g} (SI) for {run} samples while the model expects change "
                                 f"(mean |residual| {surprise:.1f} sigma)"],
                                details={"stuck_value_si": float(fin[0])})
        return None
    if test == "sensor_dropout":
        fin = np.isfinite(post)
        if not fin.any():
            return None
        # A dropout reads zero (or, for a pressure, an impossible vacuum) where the model and
        # the other sensors say otherwise: a quantised accelerometer may read 0.0 honestly.
        z = w.nominal_innov[w.k_on:, c] / np.sqrt(w.nominal_svar[w.k_on:, c])
        before = w.baseline[:, c] if w.baseline is not None and len(w.baseline) else np.zeros(0)
        before = before[np.isfinite(before)]
        if len(before) < 100:
            return None  # a dropout is a change: without healthy readings before it, it may be the unit or map
        if c in (1, 2):
            impossible = fin & (post < 0.2 * model.p_atm)
            share = float(impossible.sum() / fin.sum())
            plausible = share > 0.02 and impossible.sum() >= 5 and float(np.mean(before < 0.2 * model.p_atm)) < 0.01
        elif c == 3:
            # An accelerometer at rest reads zero honestly, and a fault that stops the piston (a
            # stuck spool) makes it rest: a dropout's zeros break off readings far from zero and
            # return to them. Rates are over the samples whose level is far from zero.
            level = 5.0 * math.sqrt(measurement_variances(model)[3])
            impossible, eligible = _zeros_between_far_readings(post, level)
            base_zero, base_eligible = _zeros_between_far_readings(before, level)
            base_share = float(base_zero.sum() / max(base_eligible.sum(), 1))
            share = float(impossible.sum() / max(eligible.sum(), 1))
            plausible = share > 0.02 and impossible.sum() >= 5 and share > 2.0 * base_share + 0.02
            share = max(share - base_share, 0.0)
        else:
            # Zero is an honest reading of a quantised sensor near zero: a dropout is zeros far
            # more often than before the onset, where the model disagrees with them.
            base_share = float(np.mean(before == 0.0)) if len(before) else 0.0
            # a position of exactly zero away from the stop is also far from the model; zeros among
            # readings within the low stop's band are the stop's (a piston resting on it, which
            # stages.AWAY_S judges when the valve drives it away: a stuck spool), not a dropout's,
            # which break off readings beyond it
            # (the window's ends count as far readings: a dropout may run into either)
            far = (_zeros_between_far_readings(np.concatenate([[1e9], post, [1e9]]), STOP_BAND_M)[0][1:-1]
                   if c == 0 else post == 0.0)
            impossible = fin & (post == 0.0) & far & (np.abs(np.nan_to_num(z)) > 3.0)
            share = float(impossible.sum() / fin.sum())
            plausible = share > 0.02 and impossible.sum() >= 5 and share > 2.0 * base_share + 0.02
            share = max(share - base_share, 0.0)
        if plausible:
            return CandidateFit(rule, share, share, None, True, 1.0, decisive=True, evidence=
                                [f"{SENSORS[c]} reads {'zero' if c in (0, 3) else 'an impossible pressure'} "
                                 f"on {100 * share:.0f} % of the samples after the onset, against the model"])
        return None
    if test == "sensor_noise":
        # Noise is fast: it shows in the second differences of the signal itself, which the
        # motion (smooth), model errors (slow) and biases (one step) hardly touch; white noise
        # of variance s^2 gives 6 s^2 there. Robust spreads (MAD), so a dropout does not count.
        def spread(v):
            d = np.diff(v[np.isfinite(v)], n=2)
            return (1.4826 * float(np.median(np.abs(d - np.median(d))))) ** 2 if len(d) > 20 else float("nan")

        if w.baseline is None or len(w.baseline) < 50:
            return None
        ratios = {j: spread(np.where(w.block.mask[w.k_on:], np.nan, w.block.Y[w.k_on:, j])) / max(spread(w.baseline[:, j]), 1e-30)
                  for j in range(4) if np.isfinite(w.block.Y[:, j]).any()}
        ratio = ratios.get(c, float("nan"))
        others = [r for j, r in ratios.items() if j != c and np.isfinite(r)]
        # In closed loop a noisy position sensor makes the command, and so the pressures, noisier
        # too, but far less: the faulty sensor is the one whose spread grew most, by a margin.
        if not np.isfinite(ratio) or ratio < 2.0 or (others and max(others) > ratio / 3.0):
            return None
        n = int(np.isfinite(post).sum())
        gain = 0.5 * n * (ratio - 1.0 - math.log(ratio)) - 0.5 * math.log(max(n, 2))
        extra = math.sqrt(max(spread(post) - spread(w.baseline[:, c]), 0.0) / 6.0)
        return CandidateFit(rule, gain, extra, None, True, 1.0,
                            [f"the {SENSORS[c]} signal's sample-to-sample noise is {math.sqrt(ratio):.1f}x its level before "
                             "the onset; the other sensors' are not"], {})
    return None


def fit_candidate(model: ActuatorModel, w: Window, rule: FaultRule, rules: Rules, used,
                  tuning: FilterTuning) -> CandidateFit | None:
    est = ESTIMATORS[rule.estimator]
    n = len(w.block.t) - w.k_on
    if est.name.startswith(("sensor_stuck", "sensor_dropout", "sensor_noise")):
        fit = _signal_test(est, rule, w, model)
    elif est.name == "valve_stuck":
        # Stuck: the command no longer reaches the spool, which holds one (unknown) opening.
        u = w.block.u_open.copy()
        u[:] = np.nan
        held = FilterTuning(tuning.q_pressure, tuning.q_position, tuning.q_velocity, 1e-9)
        ll = _run(model, w, used, held, None, u, spool_var0=0.3**2)[3]
        gain = _post_onset(ll, w) - w.nominal_ll - 0.5 * math.log(max(n, 2))
        fit = CandidateFit(rule, gain, None, None, True, 1.0, ["the pressures follow a fixed spool opening better than the command"])
    else:
        if est.hyp_kind is not None and est.hyp_index >= 0 and est.name.startswith("sensor") and not used[est.hyp_index]:
            return None
        _, _, _, ll, zs, z_end, P_end = _run(model, w, used, tuning, est)
        gain = _post_onset(ll, w) - w.nominal_ll - 0.5 * est.n_params * math.log(max(n, 2))
        col = NZ + (1 if est.n_params == 2 else 0)  # drift: the rate is the second state
        tail = zs[-max(10, len(zs) // 10):, col]
        theta = float(np.mean(tail))
        theta_std = float(math.sqrt(max(P_end[col, col], 0.0)))
        within = rule.lower <= theta <= rule.upper
        told = not theta_std > 0.0 or abs(theta) >= SIZE_Z_MIN * theta_std
        fit = CandidateFit(rule, gain, theta, theta_std, within and told, 1.0,
                           [f"fitting it raises the log-likelihood by {gain:.1f} over the healthy model"], {})
        if not within:
            fit.evidence.append(f"but its size {theta:.3g} (SI) is outside [{rule.lower:g}, {rule.upper:g}]")
        elif not told:
            fit.evidence.append(f"but its size {theta:.3g} (SI) is within {SIZE_Z_MIN:g} standard deviations "
                                f"({theta_std:.3g}) of none")
    if fit is None:
        return None
    fit.signature_factor, notes = _signature(rule, w, rules)
    fit.details["signature"] = notes
    return fit


def rank(fits: list[CandidateFit], rules: Rules) -> list[CandidateFit]:
    """Confidences from scores, priors and signature agreement; best first."""
    live = [f for f in fits if f.consistent and np.isfinite(f.score)]
    if any(f.decisive for f in live):
        live = [f for f in live if f.decisive]
        weights = np.array([f.rule.prior * (1.0 + f.score) ** 2 for f in live])
    elif live:
        best = max(f.score for f in live)
        # The residuals are not the independent Gaussians the likelihood assumes (model error
        # is coloured), so raw likelihood ratios are overconfident by orders of magnitude;
        # tempering by a share of the evidence keeps candidates that fit nearly as well alive.
        temper = max(1.0, rules.settings.likelihood_temper * abs(best))
        weights = np.array([f.rule.prior * f.signature_factor * math.exp(min((f.score - best) / temper, 0.0))
                            for f in live])
    if not live:
        return []
    weights /= weights.sum()
    for f, wgt in zip(live, weights):
        f.confidence = float(wgt)
    return sorted(live, key=lambda f: -f.confidence)


def describe_size(fit: CandidateFit, model: ActuatorModel) -> tuple[float | None, str | None, dict]:
    """The size in the unit a person reads, and extra details (a leak's flow at supply)."""
    est = ESTIMATORS[fit.rule.estimator]
    if fit.theta is None:
        return None, est.unit, {}
    value = fit.theta / est.display_scale
    details = {}
    if est.name.startswith("plant:leak"):
        area = max(fit.theta, 0.0)
        m = float(orifice_flow(area, model.p_supply, model.p_atm, model.temp))
        details["equivalent_orifice_mm2"] = area * 1e6
        details["leak_flow_at_supply_l_per_min_anr"] = m / AIR_DENSITY_ANR * 60_000.0
        details["share_of_valve_opening_percent"] = 100.0 * area / model.max_area
    if fit.theta_std is not None:
        details["size_std"] = fit.theta_std / est.display_scale
    return value, est.unit, details
