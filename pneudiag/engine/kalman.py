"""Kalman-filter residuals: innovations of the re-linearised model with every available sensor.

``run`` is the compiled batch path (engine.ekf); ``step`` drives filterpy's KalmanFilter
through the same equations sample by sample, so `watch` and `analyze` agree (tested). A
logged supply pressure (Block.supply) is the model's supply input in both, sample by sample.
"""

from __future__ import annotations

import numpy as np

from ..model.actuator import F_SUPPLY_DROP, HEALTHY, P_PS, ActuatorModel
from .ekf import ekf_run_inputs
from .generator import Block, FilterTuning, measurement_variances, register
from .lpv import MAX_SUBSTEPS, NZ, SENSORS, clamp, discretise, measure, reversal_variance, scale_vector, substeps
from .ekf import _model


def initial_state(model: ActuatorModel, block: Block) -> tuple[np.ndarray, np.ndarray]:
    """z0 and P0 from the first finite measurements (pressures and position are measured)."""
    Y = block.Y

    def first(c, default):
        """The first finite reading of channel c, else ``default()``: the centred-valve pressures
        are only solved for (scipy's brentq, and its ~0.3 s import) when a pressure is not logged."""
        col = Y[:, c]
        ok = np.flatnonzero(np.isfinite(col))
        return float(col[ok[0]]) if len(ok) else default()

    s0 = float(block.u_open[0]) if np.isfinite(block.u_open[0]) else 0.0  # no command logged: start centred
    z0 = np.array([first(1, lambda: model.equilibrium_pressures()[0]), first(2, lambda: model.equilibrium_pressures()[1]),
                   first(0, lambda: model.stroke / 2), 0.0, s0])
    P0 = np.diag([
        (5e3 if np.isfinite(Y[:, 1]).any() else 2e5) ** 2,
        (5e3 if np.isfinite(Y[:, 2]).any() else 2e5) ** 2,
        (1e-3 if np.isfinite(Y[:, 0]).any() else model.stroke / 2) ** 2,
        0.05**2,
        0.05**2,
    ])
    return z0, P0


@register
class KalmanResidual:
    """Normalised innovations e_c / sqrt(S_cc) of one filter using the channels in ``used``."""

    name = "kalman"

    def __init__(self, model: ActuatorModel, dt: float, present, tuning: FilterTuning = FilterTuning(),
                 exclude: str | None = None, faults=HEALTHY):
        self.model, self.dt, self.tuning = model, dt, tuning
        self.used = np.array([bool(p) and ch != exclude for ch, p in zip(SENSORS, present)])
        self.q, self.r = tuning.with_model_error(), measurement_variances(model)
        self.F = faults.vector()
        self.scale = scale_vector()
        prefix = self.name if exclude is None else f"bank.no_{exclude}"
        self.residual_names = [f"{prefix}.{ch}" for ch, u in zip(SENSORS, self.used) if u]
        self._kf = None  # filterpy's KalmanFilter once step() is used

    # -- batch ------------------------------------------------------------------------------
    def run_full(self, block: Block, z0: np.ndarray | None = None, P0: np.ndarray | None = None,
                 likelihood: bool = True):
        """Everything the compiled filter returns (innovations, S, NIS, log-likelihood, states,
        final z and P); from (z0, P0) when given, so that a stream continues where its last chunk ended.
        ``likelihood=False``: the log-likelihood is left out (an empty array; ekf.ekf_run_inputs)."""
        if z0 is None:
            z0, P0 = initial_state(self.model, block)
        # The filter keeps tracking through masked stretches (end stops): the mask only keeps
        # them out of the evaluation. Missing samples (NaN) are skipped channel by channel.
        supply = np.empty(0) if block.supply is None else np.ascontiguousarray(block.supply, dtype=float)
        return ekf_run_inputs(block.u_open, supply, block.Y, self.used, np.zeros(len(block.t), dtype=np.bool_),
                              self.model.params, self.F, self.q, self.r, z0, P0, self.dt, self.scale, 0, -1,
                              self.model.half_range_v, likelihood)

    def run(self, block: Block) -> np.ndarray:
        innov, svar, *_ = self.run_full(block)
        return (innov / np.sqrt(svar))[:, self.used]

    # -- online (filterpy) ------------------------------------------------------------------
    def reset(self, block: Block) -> None:
        z0, P0 = initial_state(self.model, block)
        from filterpy.kalman import KalmanFilter  # lazily: filterpy imports scipy.stats (~1 s)

        kf = KalmanFilter(dim_x=NZ, dim_z=int(self.used.sum()))
        kf.x = z0.reshape(-1, 1).copy()
        kf.P = P0.copy()
        q = self.q[:NZ]
        kf.Q = np.diag(q * self.dt)
        self._rel_p, self._rel_a = self.q[NZ], self.q[NZ + 1]  # ekf._relative_errors
        # Q h/2 for a sample predicted in n pieces (h = dt / n), trapezoidal rule (ekf._propagate)
        self._half_q = [None] + [np.diag(0.5 * q * self.dt / n) for n in range(1, MAX_SUBSTEPS + 1)]
        self._kf = kf
        self._scratch = [np.empty((NZ, NZ)), np.empty(NZ), np.empty((4, 4)), np.empty(4), np.empty(4),
                         np.empty((NZ, NZ)), np.empty(NZ)]

    def step(self, u_open: float, y: np.ndarray, masked: bool = False, supply: float = float("nan")) -> np.ndarray:
        """One sample: filterpy's update with the innovations of the re-linearised model, then predict.

        ``masked`` does not stop the filter (see run_full); the evaluation ignores those samples.
        ``supply``: the logged supply pressure (Pa abs) of this sample, the model's supply input
        (NaN: the rig's), as ekf.ekf_run_inputs takes it.
        """
        kf, P, F = self._kf, self.model.params, self.F
        if np.isfinite(supply):  # the measured supply as a drop from the rig's (ekf._supply_into)
            F = F.copy()
            F[F_SUPPLY_DROP] += P[P_PS] - supply
        A, f, A4, dfds, f4, A5, f5 = self._scratch
        z = kf.x[:, 0].copy()
        out = np.full(len(self.residual_names), np.nan)
        _model(z, u_open, P, F, 0, -1, self.model.half_range_v, A, f, A4, dfds, f4, A5, f5)
        rows = [c for c in range(4) if self.used[c] and np.isfinite(y[c])]
        if rows:
            H = np.zeros((len(rows), NZ))
            e = np.zeros(len(rows))
            r = self.r[rows].copy()
            for i, c in enumerate(rows):
                yhat, h = measure(z, A, P, F, c)
                H[i], e[i] = h, y[c] - yhat
                if c == 3:  # the force balance's relative error (ekf._run_nominal)
                    r[i] += self._rel_a * yhat * yhat
            # filterpy forms y - H x; hand it the linearised measurement so that y - H x = e.
            kf.update((e + H @ z).reshape(-1, 1), R=np.diag(r), H=H)
            s_diag = np.diag(kf.S)
            used_idx = [c for c in range(4) if self.used[c]]
            for i, c in enumerate(rows):
                out[used_idx.index(c)] = e[i] / np.sqrt(s_diag[i])
        z = kf.x[:, 0].copy()
        clamp(z, P)
        _model(z, u_open, P, F, 0, -1, self.model.half_range_v, A, f, A4, dfds, f4, A5, f5)
        Ad, step = np.empty((NZ, NZ)), np.empty(NZ)
        discretise(A, f, self.dt, self.scale, Ad, step)
        n_sub = substeps(step[0], step[1], step[3], step[4])  # a fast transient: re-linearised pieces
        h = self.dt / n_sub
        half_q = self._half_q[n_sub]
        for _ in range(n_sub):
            if n_sub > 1:
                _model(z, u_open, P, F, 0, -1, self.model.half_range_v, A, f, A4, dfds, f4, A5, f5)
                discretise(A, f, h, self.scale, Ad, step)
            # filterpy's predict is x = F x + B u: pass the affine step as B u with B = I; the
            # process noise by the trapezoidal rule, Ad (P + Q h/2) Ad' + Q h/2 (ekf._propagate).
            kf.x = z.reshape(-1, 1)
            if self._rel_p:  # the chambers' flow-model error (ekf._flow_noise), with this piece's rates
                half_q = self._half_q[n_sub].copy()
                half_q[0, 0] += 0.5 * self._rel_p * (step[0] / h) ** 2 * h * h
                half_q[1, 1] += 0.5 * self._rel_p * (step[1] / h) ** 2 * h * h
            kf.P = kf.P + half_q
            kf.predict(u=(z + step - Ad @ z).reshape(-1, 1), B=np.eye(NZ), F=Ad, Q=half_q)
            v0 = z[3]
            z = kf.x[:, 0].copy()
            clamp(z, P)
            kf.x = z.reshape(-1, 1)
            kf.P[3, 3] += reversal_variance(v0, z[3], P, F, h, z[0] + z[1])
        return out
