"""Signal conditioning for identification: Savitzky-Golay smoothing and derivatives,
masks of the samples a model equation may use, the spool lag, and sensor-noise estimates.

Pure numpy/scipy on SI arrays. The same zero-phase SG filter is applied to both sides of
every regression equation (the SG derivative of a signal is the SG-smoothed derivative),
so the filter drops out of the equation instead of biasing it.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.ndimage import binary_dilation, convolve1d
from scipy.signal import lfilter, savgol_coeffs

END_STOP_MARGIN_M = 5e-4  # samples this close to an end stop are not used (impacts, the stop's force)
NOISE_WINDOW = 9  # samples: short, so a smooth signal passes and only the noise is left over
NOISE_ORDER = 3
NOISE_BLOCKS = 10  # the noise estimate's standard error comes from its spread over this many blocks


def odd_window(seconds: float, dt: float, minimum: int = 5) -> int:
    """An odd number of samples spanning about ``seconds``."""
    n = max(minimum, int(round(seconds / dt)))
    return n if n % 2 else n + 1


class Smoother:
    """One SG filter (window, polynomial order, sample interval): smoothing and derivatives.

    NaN samples are zero-filled before filtering; :meth:`invalid` says which outputs saw a
    NaN or the log's edges, and the caller masks them.
    """

    def __init__(self, window: int, order: int, dt: float):
        self.window, self.order, self.dt = window, min(order, window - 2), dt
        self._taps = {d: savgol_coeffs(window, self.order, deriv=d, delta=dt) for d in range(3)}

    def __call__(self, y: np.ndarray, deriv: int = 0) -> np.ndarray:
        z = np.where(np.isfinite(y), y, 0.0)
        return convolve1d(z, self._taps[deriv], mode="nearest")

    def at(self, y: np.ndarray, idx: np.ndarray, deriv: int = 0) -> np.ndarray:
        """The filter's output at samples ``idx`` (a whole-signal convolution is faster than a gather)."""
        return self(y, deriv)[idx]

    def noise_gain(self, deriv: int) -> float:
        """Standard deviation of the output per unit white-noise standard deviation."""
        return float(np.sqrt(np.sum(self._taps[deriv] ** 2)))

    def invalid(self, bad: np.ndarray) -> np.ndarray:
        """Samples whose filter window touches a bad sample or runs off either end of the log."""
        half = self.window // 2
        out = bad.copy()
        out[:half] = True
        out[len(out) - half:] = True
        if bad.any():
            out |= binary_dilation(bad, structure=np.ones(self.window, dtype=bool))
        return out


def dilate(mask: np.ndarray, window: int) -> np.ndarray:
    return binary_dilation(mask, structure=np.ones(window, dtype=bool)) if mask.any() else mask


def spool_opening(command_v: np.ndarray, null_v: float, half_range_v: float, tau_s: float, dt: float) -> np.ndarray:
    """Spool opening at each sample: the clipped opening command (eq. 15's input) through the
    spool's first-order lag, held over each sample as the simulator and a real-time target do:
    s[k+1] = a s[k] + (1 - a) s_cmd[k], a = exp(-dt / tau)."""
    s_cmd = np.clip((command_v - null_v) / half_range_v, -1.0, 1.0)
    if tau_s <= 0:
        return s_cmd
    a = math.exp(-dt / tau_s)
    out = np.empty_like(s_cmd)
    out[0] = s_cmd[0]
    out[1:] = lfilter([1.0 - a], [1.0, -a], s_cmd[:-1], zi=[a * s_cmd[0]])[0]
    return out


LATTICE_MIN_VALUES = 10  # distinct readings needed to tell an ADC's step
LATTICE_TOLERANCE = 0.02  # a reading within 2 % of a step of the lattice lies on it
LATTICE_SHARE = 0.98  # and this share of the distinct readings must


def quantisation_step(y: np.ndarray) -> float | None:
    """The ADC step of a logged channel, or None when its readings lie on no lattice.

    A converter of step q reports lo + k q: the distinct readings differ by whole multiples of
    q, the smallest difference (two neighbouring codes the noise visits) is q itself. Readings
    a float rounding apart (a unit conversion on the way to the log) count as one. A
    continuous channel (floats, a filtered or resampled signal) has distinct readings at no
    common step, and gets None. The step matters beyond the noise level: the filter's
    measurement variance is noise^2 + q^2 / 12, and a piston at rest whose reading toggles
    between two codes is a residual of up to q / 2 that a noise-only variance takes for a fault
    (a 12-bit position sensor on a 320 mm stroke: q = 0.08 mm, 3-15 x the noise)."""
    z = np.asarray(y, dtype=float)
    z = z[np.isfinite(z)]
    if not len(z):
        return None
    u = np.unique(z)
    scale = max(float(np.max(np.abs(u))), 1e-300)
    keep = np.concatenate([[True], np.diff(u) > 1e-9 * scale])  # merge float-rounding neighbours
    u = u[keep]
    if len(u) < LATTICE_MIN_VALUES:
        return None
    q = float(np.min(np.diff(u)))
    k = (u - u[0]) / q
    on = np.abs(k - np.round(k)) < LATTICE_TOLERANCE
    if on.mean() < LATTICE_SHARE or float(np.max(k)) > 1e7:  # 1e7 codes: no converter, a float's last digits
        return None
    return q


def noise_std(y: np.ndarray, resolution: float = 0.0) -> tuple[float, float, int]:
    """White measurement noise of a signal: (std, its standard error, samples used).

    The residual of a short SG fit (NOISE_WINDOW samples) keeps the noise and almost none of
    a smooth signal. An SG smoother is a projection, so white noise of variance s^2 leaves a
    residual of variance s^2 (1 - h0), h0 the filter's centre tap. The spread is taken
    robustly (1.4826 x median absolute deviation), so transients (impacts, friction
    reversals, a controller's bursts) do not count as noise. Quantisation adds
    resolution^2 / 12, which is taken off. The standard error is the spread of the estimate
    over NOISE_BLOCKS blocks of the log, so slow changes of the noise show in it.
    """
    z = y[np.isfinite(y)]
    if len(z) < NOISE_BLOCKS * 20 * NOISE_WINDOW:
        return float("nan"), float("nan"), len(z)
    taps = savgol_coeffs(NOISE_WINDOW, NOISE_ORDER)
    res = (z - convolve1d(z, taps, mode="nearest"))[NOISE_WINDOW:-NOISE_WINDOW]
    corr = math.sqrt(1.0 - taps[NOISE_WINDOW // 2])
    quant = resolution**2 / 12.0 if resolution > 0 else 0.0

    def estimate(r):
        spread = 1.4826 * np.median(np.abs(r - np.median(r))) / corr
        return math.sqrt(max(spread**2 - quant, 0.0))

    blocks = [estimate(b) for b in np.array_split(res, NOISE_BLOCKS)]
    return estimate(res), float(np.std(blocks, ddof=1) / math.sqrt(NOISE_BLOCKS)), len(z)
