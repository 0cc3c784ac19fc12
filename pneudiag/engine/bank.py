"""Observer bank: the generalised observer scheme (GOS), one Kalman filter blind to each sensor.

For every sensor j of lpv.SENSORS present in the block, observer "no_j" is the Kalman
filter of engine.kalman (the re-linearised model) using every present sensor but j. A fault
of sensor j then corrupts every observer except "no_j": the observer that stays quiet names
the sensor. A plant fault (a leak, a valve gain loss) breaks the model itself, so every
observer responds, and no single one stays quiet.

Residual of observer j (one per observer, ``bank.no_<sensor>``):

    nis_k   = e_k' S_k^-1 e_k / m_k           NIS per used channel (m_k channels updated at k)
    g_k     = a g_{k-1} + (1 - a) nis_k,  a = exp(-dt / TAU_S),  g_0 = 1
    r_k     = ln g_k

Why not the per-sample ``nis_k - 1``: under H0 it is a scaled chi-square with m dof,
skewed and heavy-tailed (one sample in a hundred is above 3.8 for m = 3), and under a fault
it grows with the square of the fault (a 30 kPa pressure bias gives nis ~ 350), so one
spike dominates any threshold or average. The short exponential average (TAU_S = 20 ms,
~40 samples' worth of chi-square dof) makes g nearly Gaussian, and the log turns the
power ratio into an additive, scale-free quantity: 0 where the innovations have the
power the filter predicts, ln 4 = 1.4 where they have four times that, whichever the
observer and however many sensors it uses. That is what ``isolate_sensor`` compares across
observers. On the seed rig the filters' predicted innovation variance is conservative for
the accelerometer (its normalised innovation has std ~0.15), so healthy r sits near
ln(0.65) = -0.4 with a std of ~0.15; calibration's ChannelNorm (mean, std) takes the
residual to unit scale before the CUSUMs, as for every generator.

Masked samples (and samples where no used channel is finite) give NaN and hold g (the
filters themselves keep tracking through masks, see KalmanResidual.run_full).
``run`` uses each filter's compiled batch path (KalmanResidual.run_full, its NIS);
``reset``/``step`` drive each filter's filterpy path (KalmanResidual.step) and take the NIS
from filterpy's own innovation and S^-1: the two agree to rounding (tests/test_generators.py).
"""

from __future__ import annotations

import math

import numpy as np

from ..model.actuator import ActuatorModel
from .generator import Block, FilterTuning, register
from .kalman import KalmanResidual
from .lpv import SENSORS

TAU_S = 0.02  # averaging time constant of the per-observer NIS
# isolate_sensor: the quietest observer names the sensor if its log power rose by less than
# QUIET after the onset (x1.35 in innovation power), every other observer's rose by at least
# SEPARATION more, and the quiet one's rise is at most RATIO of every other's. A sensor fault
# leaves its blind observer at its healthy level (rises <= 0.2 over 0.5 s on simulated logs)
# while the rest rise by >= 0.6; a pressure bias disturbs the observer blind to the *other*
# pressure only weakly (~0.7: it explains the bias by a shifted pressure of its own), hence a
# separation rule rather than a fixed "responds" level. Plant faults move every observer, the
# one blind to position least (a slow leak looks like a slow motion without the position
# sensor): its rise stays a sizeable fraction of the others', which RATIO catches.
QUIET = 0.3
SEPARATION = 0.4
RATIO = 0.25
POST_WINDOW_S = 0.5  # how much of the post-onset stretch isolate_sensor looks at
PRE_WINDOW_S = 2.0  # and of the pre-onset stretch for the baseline


@register
class ObserverBank:
    """One Kalman filter blind to each present sensor; residual = log of its averaged NIS per channel."""

    name = "bank"

    def __init__(self, model: ActuatorModel, dt: float, present, tuning: FilterTuning = FilterTuning(),
                 tau_s: float = TAU_S):
        self.model, self.dt, self.tuning = model, dt, tuning
        present = np.asarray(present, dtype=bool)
        self.present = present
        # An observer blind to j needs at least one other sensor; with a single sensor there is no bank.
        self.sensors = [ch for ch, p in zip(SENSORS, present) if p and present.sum() >= 2]
        self.observers = [KalmanResidual(model, dt, present, tuning, exclude=ch) for ch in self.sensors]
        self.residual_names = [f"{self.name}.no_{ch}" for ch in self.sensors]
        self.a = math.exp(-dt / tau_s)
        self._g = np.ones(len(self.sensors))

    # -- batch --------------------------------------------------------------------------------
    def nis_per_channel(self, block: Block) -> np.ndarray:
        """(n, k) NIS / m_k of each observer from its compiled filter; NaN where it made no update."""
        out = np.full((len(block.t), len(self.observers)), np.nan)
        for j, obs in enumerate(self.observers):
            innov, _svar, nis, *_ = obs.run_full(block)
            m = np.isfinite(innov[:, obs.used]).sum(axis=1)
            ok = (m > 0) & ~block.mask
            out[ok, j] = nis[ok] / m[ok]
        return out

    def run(self, block: Block) -> np.ndarray:
        from scipy.signal import lfilter  # lazily: scipy.signal (with scipy.stats) costs ~1 s to import

        nisr = self.nis_per_channel(block)
        out = np.full_like(nisr, np.nan)
        for j in range(nisr.shape[1]):
            ok = np.isfinite(nisr[:, j])
            if not ok.any():
                continue
            # The average only advances where there is an update: filter the compressed sequence.
            g, _ = lfilter([1.0 - self.a], [1.0, -self.a], nisr[ok, j], zi=[self.a * 1.0])
            out[ok, j] = np.log(g)
        return out

    # -- online ----------------------------------------------------------------------------------
    def reset(self, block: Block) -> None:
        for obs in self.observers:
            obs.reset(block)
        self._g = np.ones(len(self.observers))

    def step(self, u_open: float, y: np.ndarray, masked: bool = False, supply: float = float("nan")) -> np.ndarray:
        out = np.full(len(self.observers), np.nan)
        y = np.asarray(y, dtype=float)
        for j, obs in enumerate(self.observers):
            obs.step(u_open, y, masked, supply)
            rows = obs.used & np.isfinite(y)
            if masked or not rows.any():
                continue
            kf = obs._kf
            nis = float((kf.y.T @ kf.SI @ kf.y).item())  # filterpy's innovation and S^-1 of this update
            self._g[j] = self.a * self._g[j] + (1.0 - self.a) * nis / int(rows.sum())
            out[j] = math.log(self._g[j])
        return out

    # -- isolation ---------------------------------------------------------------------------------
    def isolation_scores(self, residuals: np.ndarray, onset_index: int, post_window_s: float = POST_WINDOW_S,
                         pre_window_s: float = PRE_WINDOW_S) -> dict[str, float]:
        """Rise of each observer's residual after ``onset_index`` (log power ratio): see ``rise_scores``."""
        return rise_scores(residuals, self.sensors, onset_index, self.dt, post_window_s, pre_window_s)

    def isolate_sensor(self, residuals: np.ndarray, onset_index: int, post_window_s: float = POST_WINDOW_S,
                       quiet: float = QUIET, separation: float = SEPARATION,
                       ratio: float = RATIO) -> tuple[str | None, dict[str, float]]:
        """The sensor whose blind observer stays quiet while every other observer responds.

        ``onset_index``: where the fault began, best the detected change point (a stuck sensor
        or an accelerometer bias at rest shows only once the piston moves). Returns (sensor,
        scores), scores the rise of each observer (``rise_scores``); sensor is None when all
        observers respond alike (a plant fault), when none responds, or when the quietest is
        not clearly apart from the rest (``quiet_one``).
        """
        scores = self.isolation_scores(residuals, onset_index, post_window_s)
        return quiet_one(scores, quiet, separation, ratio), scores


def rise_scores(residuals: np.ndarray, keys, onset_index: int, dt: float, post_window_s: float = POST_WINDOW_S,
                pre_window_s: float = PRE_WINDOW_S) -> dict[str, float]:
    """Per column of ``residuals`` (named by ``keys``): mean over the ``post_window_s`` from
    ``onset_index`` minus the median over the ``pre_window_s`` before it (its own healthy level).
    For log-power residuals (bank, parity) the rise is ln of the post/pre power ratio."""
    n_post = max(1, int(round(post_window_s / dt)))
    n_pre = max(1, int(round(pre_window_s / dt)))
    pre = residuals[max(0, onset_index - n_pre):onset_index]
    post = residuals[onset_index:onset_index + n_post]
    scores = {}
    for j, key in enumerate(keys):
        p = post[:, j][np.isfinite(post[:, j])]
        b = pre[:, j][np.isfinite(pre[:, j])] if len(pre) else np.empty(0)
        base = float(np.median(b)) if len(b) else 0.0
        scores[key] = float(np.mean(p)) - base if len(p) else float("nan")
    return scores


def quiet_one(scores: dict[str, float], quiet: float, separation: float, ratio: float = 1.0) -> str | None:
    """The key whose score is below ``quiet`` while every other is at least ``separation`` above
    it and (if it rose at all) at least 1/``ratio`` times it; else None."""
    finite = {k: v for k, v in scores.items() if math.isfinite(v)}
    if len(finite) < 2:
        return None
    order = sorted(finite, key=finite.get)
    low = finite[order[0]]
    others = [finite[k] for k in order[1:]]
    if low < quiet and min(others) >= low + separation and (low <= 0 or low <= ratio * min(others)):
        return order[0]
    return None


def first_rise(residuals: np.ndarray, from_index: int, dt: float, rise: float = 1.0,
               pre_window_s: float = PRE_WINDOW_S) -> int | None:
    """First sample at or after ``from_index`` where some residual is ``rise`` above its median
    over the ``pre_window_s`` before ``from_index``: a crude change-point for isolation studies
    (the pipeline's CUSUM onset is the real one)."""
    n_pre = max(1, int(round(pre_window_s / dt)))
    pre = residuals[max(0, from_index - n_pre):from_index]
    base = np.nanmedian(pre, axis=0) if len(pre) else np.zeros(residuals.shape[1])
    with np.errstate(invalid="ignore"):
        hit = np.flatnonzero(np.nanmax(residuals[from_index:] - base, axis=1) > rise)
    return int(from_index + hit[0]) if len(hit) else None
