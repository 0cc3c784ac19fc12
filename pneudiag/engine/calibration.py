"""Detection calibration: how each residual looks on healthy data, and the thresholds.

Stored in the rig file's ``[calibration]`` table by `pneudiag fit`; the built-in rig ships
one made from simulated healthy hours (scripts/calibrate_seed.py).
"""

from __future__ import annotations

import math

import tomllib
from dataclasses import dataclass, field
from importlib import resources

from ..model.params import Rig
from .evaluate import DEFAULT_FALSE_ALARM_HOURS, ChannelNorm
from .generator import FilterTuning

SCHEMA = "pneudiag.calibration/1"


@dataclass
class Calibration:
    norms: dict[str, ChannelNorm] = field(default_factory=dict)
    tuning: FilterTuning = field(default_factory=FilterTuning)
    false_alarm_hours: float = DEFAULT_FALSE_ALARM_HOURS
    healthy_hours: float = 0.0
    source: str = "uncalibrated defaults"
    # The kinematic residual (engine.kinematic) is tested: set by `calibrate`, which learns its norm.
    kinematic: bool = False
    # Each end stop's position reading while the piston rests on it, and its tolerance
    # (engine.calibrate.learn_end_stops): low_m, low_tol_m, high_m, high_tol_m, where learnt.
    end_stops: dict = field(default_factory=dict)
    # The pressure residuals against the commanded opening (engine.opening) are tested: set by `calibrate`.
    opening: bool = False
    # The two chamber-pressure residuals summed (engine.balance) are tested: set by `calibrate`,
    # with the largest supply draw of the healthy logs, beyond which it is not (inf: no limit).
    balance: bool = False
    balance_draw_max: float = math.inf
    # What each isolation candidate (by rule id) gains per post-onset sample on the healthy logs: the
    # model error it soaks up, which isolation does not count (engine.isolation_baseline).
    isolation_baseline: dict[str, float] = field(default_factory=dict)

    @property
    def calibrated(self) -> bool:
        return bool(self.norms)

    def norm(self, residual: str) -> ChannelNorm:
        return self.norms.get(residual, ChannelNorm())

    def to_dict(self) -> dict:
        t = self.tuning
        return {
            "schema": SCHEMA, "source": self.source, "false_alarm_hours": self.false_alarm_hours,
            "healthy_hours": self.healthy_hours,
            "tuning": {"q_pressure": t.q_pressure, "q_position": t.q_position, "q_velocity": t.q_velocity, "q_spool": t.q_spool,
                       "q_velocity_isolation": t.q_velocity_isolation, "flow_error": t.flow_error,
                       "force_error": t.force_error},
            "residuals": {name: n.to_dict() for name, n in sorted(self.norms.items())},
            **({"kinematic": True} if self.kinematic else {}),
            **({"opening": True} if self.opening else {}),
            **({"balance": True} if self.balance else {}),
            **({"balance_draw_max": self.balance_draw_max} if self.balance and math.isfinite(self.balance_draw_max) else {}),
            **({"end_stops": dict(self.end_stops)} if self.end_stops else {}),
            **({"isolation_baseline": dict(self.isolation_baseline)} if self.isolation_baseline else {}),
        }

    @classmethod
    def from_dict(cls, d: dict) -> "Calibration":
        tuning = FilterTuning(**{k: float(v) for k, v in d.get("tuning", {}).items()})
        norms = {name: ChannelNorm.from_dict(v) for name, v in d.get("residuals", {}).items()}
        return cls(norms, tuning, float(d.get("false_alarm_hours", DEFAULT_FALSE_ALARM_HOURS)),
                   float(d.get("healthy_hours", 0.0)), str(d.get("source", "rig file")), bool(d.get("kinematic", False)),
                   {k: float(v) for k, v in d.get("end_stops", {}).items()}, bool(d.get("opening", False)),
                   bool(d.get("balance", False)), float(d.get("balance_draw_max", math.inf)),
                   {k: float(v) for k, v in d.get("isolation_baseline", {}).items()})


def _is_builtin(rig: Rig) -> bool:
    base = Rig()
    return all(getattr(rig, s) == getattr(base, s) for s in ("cylinder", "load", "valve", "supply", "sensors"))


def calibration_for(rig: Rig) -> Calibration:
    """The rig's own calibration; the shipped one for the built-in rig; else uncalibrated defaults."""
    if rig.calibration:
        return Calibration.from_dict(rig.calibration)
    if _is_builtin(rig):
        path = resources.files("pneudiag.data").joinpath("seed_calibration.toml")
        if path.is_file():
            return Calibration.from_dict(tomllib.loads(path.read_text(encoding="utf-8")))
    return Calibration()
