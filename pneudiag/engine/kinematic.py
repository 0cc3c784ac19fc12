"""The kinematic residual: the position reading against the acceleration reading integrated twice.

No flow, force or friction law enters it, so the model error that makes the Kalman residuals
coloured on a real rig (a valve, air or friction the fitted model does not share) cannot reach
it: what is left is the two sensors' noise, their ADC steps and the accelerometer's own lag.
On four of the benchmark's five independent plants it is white once that lag is known
(innovations' std 0.99-1.00, lag-one correlation -0.01-0.00; benchmarks/kinematic_lag.py), where
the Kalman filter's acceleration residual needs thresholds of 10^4-10^5. A gain, bias, stuck or noisy accelerometer, and a
jump, stuck or noisy position reading, break it; a leak, a valve or a friction fault does not.

Model (a three-state Kalman filter, time-varying gain; the position at sample j):
    x_j+1 = x_j + v_j dt + (a~_j - b_j) dt^2 / 2
    v_j+1 = v_j + (a~_j - b_j) dt                      a~_j: the acceleration reading at j + shift
    b_j+1 = b_j + w_b,  var w_b = Q_BIAS dt            the reading's offset (gravity on a tilted mount)
    y_j   = x_j + e,    var e = position noise^2 + step^2 / 12
with the velocity's process noise the reading's noise (noise^2 + step^2 / 12) through dt.
shift = lag / dt + 1/2: the accelerometer reports the acceleration ``lag`` seconds late (its
anti-alias and sensing bandwidth; two first-order poles at f_c lag 2 / (2 pi f_c)), and a
reading held over a sample stands for its mid-point. The readings of a~_j lie up to ``shift``
samples after j, so the filter runs ``behind`` = ceil(shift) samples behind the stream: the
residual of row k is the position's at k - behind (causal; a 1-4 ms latency at 1 kHz).
Masked samples (end-stop contact, a missing reading) are not tested; across them the velocity's
and position's variances grow, so the filter re-acquires the motion without a burst.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

NAME = "kinematic.position"
SENSORS = ("position", "acceleration")  # the readings it relates: the only faults it can see
Q_BIAS = 1e-2  # (m/s^2)^2 / s: the offset may wander by 0.1 m/s^2 in a second
V0, B0 = 0.1, 1.0  # prior std of the velocity (m/s) and the offset (m/s^2) at a (re)start
V_MASKED = 0.05  # m/s of velocity uncertainty added per sample the filter cannot check
LAGS_S = tuple(0.25e-3 * i for i in range(13))  # 0-3 ms, the accelerometer lags `fit` chooses among
RING = 8  # readings held: behind + 2 at most
# The reading's error per unit of its change over a step, as a standard deviation: a pure delay
# is not the sensor's low-pass where the acceleration changes abruptly (a piston that sticks,
# a breakaway). The healthy training logs barely hold such events, so the likelihood does not
# choose it; on fresh healthy logs (8 x 120 s) kappa 1 brought the largest CUSUM peaks (mean)
# from 12 to 10 on rig f1, from 15 to 9 on f3, from 16 to 10 on f5, and left the variance
# statistics' as they were (benchmarks/kinematic_lag.py, with the lag `fit` chooses).
KAPPA = 1.0


def shift_for(lag_s: float, dt: float) -> float:
    """Samples after j at which the reading stands for the acceleration over [j, j + 1]."""
    return max(lag_s, 0.0) / dt + 0.5


@njit(cache=True)
def kinematic_run(x, a, mask, dt, shift, rx, ra, qb, kappa, st, P, rx_ring, ra_ring, rm_ring, out):
    """The normalised kinematic innovation of each row of (x, a, mask) into ``out`` (NaN where none).

    st = [count, z_x, z_v, z_b, started, sum of ln S]; P (3, 3); the rings the last RING readings:
    the state a stream carries from one chunk to the next. ``kappa``: the reading's error per unit
    of its change over the step (the lag's shape, which a pure delay does not have), as a variance."""
    behind = int(math.ceil(shift - 1e-9))
    for k in range(x.shape[0]):
        c = int(st[0])
        slot = c % RING
        rx_ring[slot] = x[k]
        ra_ring[slot] = a[k]
        rm_ring[slot] = mask[k] or not np.isfinite(x[k]) or not np.isfinite(a[k])
        st[0] = c + 1
        out[k] = np.nan
        j = c - behind  # the sample whose position this row tests
        if j < 0:
            continue
        sj = j % RING
        if st[4] == 0.0:  # not started: from the first usable position reading, at rest
            if not rm_ring[sj]:
                st[1], st[2], st[3], st[4] = rx_ring[sj], 0.0, 0.0, 1.0
                P[:, :] = 0.0
                P[0, 0], P[1, 1], P[2, 2] = rx, V0 * V0, B0 * B0
            continue
        # predict from j - 1 to j with the reading standing for [j - 1, j]
        f = (j - 1) + shift
        i0 = int(math.floor(f))
        fr = f - i0
        s0, s1 = i0 % RING, (i0 + 1) % RING
        good = not rm_ring[s0] and not rm_ring[s1]
        acc = ra_ring[s0] + fr * (ra_ring[s1] - ra_ring[s0]) - st[3] if good else 0.0
        h2 = 0.5 * dt * dt
        st[1] += st[2] * dt + acc * h2
        st[2] += acc * dt
        # P = A P A' + Q, A = [[1, dt, -h2], [0, 1, -dt], [0, 0, 1]]
        p00, p01, p02 = P[0, 0], P[0, 1], P[0, 2]
        p11, p12, p22 = P[1, 1], P[1, 2], P[2, 2]
        n00 = p00 + 2 * dt * p01 - 2 * h2 * p02 + dt * dt * p11 - 2 * dt * h2 * p12 + h2 * h2 * p22
        n01 = p01 - dt * p02 + dt * p11 - dt * dt * p12 - h2 * p12 + h2 * dt * p22
        n02 = p02 + dt * p12 - h2 * p22
        n11 = p11 - 2 * dt * p12 + dt * dt * p22
        n12 = p12 - dt * p22
        n00 += h2 * h2 * ra
        n01 += h2 * dt * ra
        n11 += dt * dt * ra
        if good and kappa > 0.0:  # a pure delay is not the sensor's low-pass where the reading changes fast
            da = kappa * (ra_ring[s1] - ra_ring[s0])
            n00 += h2 * h2 * da * da
            n01 += h2 * dt * da * da
            n11 += dt * dt * da * da
        n22 = p22 + qb * dt
        if not good:  # the motion over this step is not known: let the position re-acquire it
            n11 += V_MASKED * V_MASKED
            n00 += (V_MASKED * dt) ** 2
        if rm_ring[sj]:
            P[0, 0], P[0, 1], P[0, 2], P[1, 1], P[1, 2], P[2, 2] = n00, n01, n02, n11, n12, n22
            P[1, 0], P[2, 0], P[2, 1] = n01, n02, n12
            P[1, 1] += V_MASKED * V_MASKED
            P[0, 0] += (V_MASKED * dt) ** 2
            continue
        S = n00 + rx
        e = rx_ring[sj] - st[1]
        out[k] = e / math.sqrt(S)
        st[5] += math.log(S)
        k0, k1, k2 = n00 / S, n01 / S, n02 / S
        st[1] += k0 * e
        st[2] += k1 * e
        st[3] += k2 * e
        # P = (I - K C) P-, C = [1, 0, 0]
        P[0, 0] = n00 - k0 * n00
        P[0, 1] = n01 - k0 * n01
        P[0, 2] = n02 - k0 * n02
        P[1, 1] = n11 - k1 * n01
        P[1, 2] = n12 - k1 * n02
        P[2, 2] = n22 - k2 * n02
        P[1, 0], P[2, 0], P[2, 1] = P[0, 1], P[0, 2], P[1, 2]


class KinematicResidual:
    """The kinematic residual of one actuator, fed chunk by chunk (needs position and acceleration)."""

    name = NAME

    def __init__(self, sensors, dt: float, kappa: float = KAPPA):
        self.dt = float(dt)
        self.kappa = float(kappa)
        self.shift = shift_for(sensors.acceleration_lag_s, self.dt)
        self.rx = sensors.position_noise_m ** 2 + sensors.position_resolution_m ** 2 / 12.0
        self.ra = sensors.acceleration_noise_m_per_s2 ** 2 + sensors.acceleration_resolution_m_per_s2 ** 2 / 12.0
        # the state a stream carries, in arrays that stay put (engine.fastpath's step holds views of them)
        self.st = np.zeros(6)
        self.P = np.zeros((3, 3))
        self.rx_ring = np.zeros(RING)
        self.ra_ring = np.zeros(RING)
        self.rm_ring = np.ones(RING, dtype=np.bool_)

    def reset(self) -> None:
        """Forget the motion (a new log, a time gap): restart from the next usable position."""
        self.st[:] = 0.0
        self.P[:] = 0.0
        self.rx_ring[:] = 0.0
        self.ra_ring[:] = 0.0
        self.rm_ring[:] = True

    @property
    def constants(self) -> np.ndarray:
        """(dt, shift, rx, ra, Q_BIAS, kappa): what kinematic_run takes besides the state."""
        return np.array([self.dt, self.shift, self.rx, self.ra, Q_BIAS, self.kappa])

    def push(self, x: np.ndarray, a: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """The normalised innovations (n,) of a chunk of position and acceleration readings (SI)."""
        out = np.empty(len(x))
        kinematic_run(np.ascontiguousarray(x, dtype=np.float64), np.ascontiguousarray(a, dtype=np.float64),
                      np.ascontiguousarray(mask, dtype=np.bool_), self.dt, self.shift, self.rx, self.ra, Q_BIAS, self.kappa,
                      self.st, self.P, self.rx_ring, self.ra_ring, self.rm_ring, out)
        return out


def log_likelihood(kin: KinematicResidual, e: np.ndarray) -> float:
    """The Gaussian log-likelihood of a chunk's normalised innovations ``e`` (``kin`` just pushed
    them, from a reset), up to a constant: -1/2 sum(e^2 + ln S)."""
    e = e[np.isfinite(e)]
    return float(-0.5 * (np.sum(e * e) + kin.st[5])) if len(e) else -math.inf
