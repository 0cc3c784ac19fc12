"""What a fleet report analyses with: rigs (one default, others per actuator), rules, reader
options; and the hashes that say whether a stored analysis was made with the same ones."""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass, field

from .. import __version__
from ..engine.leaktest import DEFAULT_LIMIT
from ..engine.rules import Rules
from ..io import ReadOptions
from ..model.params import Rig
from .indicators import DEFAULT_WINDOW_S, REVISION


def _digest(obj) -> str:
    text = json.dumps(obj, sort_keys=True, default=repr, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def rig_hash(rig: Rig) -> str:
    """Of the rig's content (physics and calibration), not of its file: the built-in rig has one too."""
    return _digest(dataclasses.asdict(rig))


def rules_hash(rules: Rules) -> str:
    d = dataclasses.asdict(rules)
    d.pop("source", None)  # where the rules came from does not change what they say
    return _digest(d)


@dataclass(frozen=True)
class ReportConfig:
    rig: Rig = field(default_factory=Rig)
    rigs: dict[str, Rig] = field(default_factory=dict)  # actuator name -> rig, from --rig ACTUATOR=FILE
    rules: Rules | None = None
    read_options: ReadOptions | None = None
    leak_limit_percent_per_min: float = DEFAULT_LIMIT
    indicator_window_s: float = DEFAULT_WINDOW_S

    def rig_for(self, actuator: str | None) -> Rig:
        return self.rigs.get(actuator, self.rig) if actuator is not None else self.rig

    @property
    def rules_hash(self) -> str:
        return rules_hash(self.rules)

    @property
    def config_hash(self) -> str:
        """Everything that changes an analysis: pneudiag's version (and the indicators' revision),
        rigs, rules, reader options, the leak-test limit and the indicators' window."""
        return _digest({
            "version": __version__,
            "indicators": REVISION,
            "rig": rig_hash(self.rig),
            "rigs": {k: rig_hash(v) for k, v in sorted(self.rigs.items())},
            "rules": self.rules_hash,
            "read": dataclasses.asdict(self.read_options) if self.read_options is not None else None,
            "leak_limit": self.leak_limit_percent_per_min,
            "window": self.indicator_window_s,
        })
