"""The one interface every residual generator implements, and the registry that finds them.

A generator is configured for one log's channels and sample time, then run either online
(``reset`` + ``step`` per sample: `watch`) or in one batch call (``run``: `analyze`); both
must give the same residuals (tests/test_generators.py checks that for every registered one).
Residuals are dimensionless: each is an error divided by its predicted standard deviation,
so healthy data give roughly unit variance before calibration refines it.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Protocol

import numpy as np

from ..model.actuator import ActuatorModel
from .lpv import SENSORS


@dataclass(frozen=True)
class FilterTuning:
    """Process noise of the observers' model (continuous-time spectral densities, SI).

    They stand for what the linearised model does not know: flow-model error in each
    chamber (Pa^2/s), unmodelled force (velocity, (m/s)^2/s) and the spool's response.
    Values from the healthy residuals of the seed rig; a calibration stores the ones it
    was made with.

    q_velocity is kept small: through the friction's slope at v = 0 (F_c / v_eps, 1600 N s/m
    on the seed rig) velocity variance becomes predicted acceleration variance, so 4e-3
    made the acceleration residual ~16x quieter at rest than in motion, and the CUSUMs saw
    a scale that changed with the regime (benchmarks/residual_scale.py). The steps across
    the Coulomb knee, where the linearisation does fail, get their own variance
    (lpv.reversal_variance).
    """

    q_pressure: float = 1e7
    q_position: float = 1e-10
    q_velocity: float = 1e-5
    q_spool: float = 1e-3
    # Isolation fits hypotheses to faulty data that none of them models exactly (a size that
    # ramps, a leak whose flow law is not the orifice's); room for unmodelled force lets the
    # likelihoods rank what each explains instead of punishing a near fit. Measured with
    # `python benchmarks/detection.py --q-velocity-isolation 1e-5` against the default: class
    # right 96 % against 99 % of all detected nominal faults (BENCHMARKS.md).
    q_velocity_isolation: float = 4e-3
    # The model's relative errors (fractions): of the chamber flows (the pressures' predicted
    # change, ekf._flow_noise) and of the predicted acceleration (added to the accelerometer's
    # variance). 0 for a model that is the plant; `calibrate` chooses them on healthy logs by
    # the innovations' likelihood. Only the detection filter uses them (kalman.KalmanResidual).
    flow_error: float = 0.0
    force_error: float = 0.0

    def for_isolation(self) -> "FilterTuning":
        """The tuning of the isolation filters, observer bank and parity residuals."""
        return replace(self, q_velocity=self.q_velocity_isolation)

    def vector(self) -> np.ndarray:
        return np.array([self.q_pressure, self.q_pressure, self.q_position, self.q_velocity, self.q_spool])

    def with_model_error(self) -> np.ndarray:
        """``vector()`` and, after it, the relative errors squared (ekf._relative_errors)."""
        return np.concatenate([self.vector(), [self.flow_error**2, self.force_error**2]])


def measurement_variances(model: ActuatorModel) -> np.ndarray:
    """R: sensor noise plus quantisation (step^2 / 12), in lpv.SENSORS order."""
    s = model.rig.sensors
    return np.array([
        s.position_noise_m**2 + s.position_resolution_m**2 / 12,
        s.pressure_noise_Pa**2 + s.pressure_resolution_Pa**2 / 12,
        s.pressure_noise_Pa**2 + s.pressure_resolution_Pa**2 / 12,
        s.acceleration_noise_m_per_s2**2 + s.acceleration_resolution_m_per_s2**2 / 12,
    ])


@dataclass
class Block:
    """A stretch of one actuator's log, as the generators see it."""

    t: np.ndarray  # (n,) s
    u_open: np.ndarray  # (n,) commanded spool opening, s_cmd(u)
    Y: np.ndarray  # (n, 4) in lpv.SENSORS order, NaN where absent or missing
    mask: np.ndarray  # (n,) True where the model is not trusted
    # (n,) logged supply pressure (Pa abs), the model's supply input where finite; None: the rig's
    supply: np.ndarray | None = None

    @property
    def present(self) -> np.ndarray:
        return np.isfinite(self.Y).any(axis=0)


class ResidualGenerator(Protocol):
    name: str
    residual_names: list[str]

    def reset(self, block: Block) -> None: ...

    def step(self, u_open: float, y: np.ndarray, masked: bool) -> np.ndarray: ...

    def run(self, block: Block) -> np.ndarray: ...


REGISTRY: dict[str, type] = {}


def register(cls):
    """Class decorator: make a generator findable by name (an explicit registry, no subclass scan)."""
    REGISTRY[cls.name] = cls
    return cls


__all__ = ["Block", "FilterTuning", "REGISTRY", "ResidualGenerator", "SENSORS", "measurement_variances", "register"]
