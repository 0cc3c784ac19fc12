"""Units accepted in log headers (CONTRACT.md §2) and their conversion to SI.

A unit converts as ``si = value * scale + offset``. Gauge pressure units add one
standard atmosphere (101 325 Pa) so that every pressure inside pneudiag is absolute.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

ATM_PA = 101_325.0


@dataclass(frozen=True)
class Unit:
    name: str
    quantity: str  # "time", "voltage", "length", "pressure", "acceleration", "velocity"
    scale: float
    offset: float = 0.0

    def to_si(self, values):
        return np.asarray(values, dtype=float) * self.scale + self.offset

    def from_si(self, values):
        return (np.asarray(values, dtype=float) - self.offset) / self.scale


_PSI = 6894.757293168
UNITS: dict[str, Unit] = {
    u.name: u
    for u in [
        Unit("s", "time", 1.0),
        Unit("ms", "time", 1e-3),
        Unit("V", "voltage", 1.0),
        Unit("mV", "voltage", 1e-3),
        Unit("m", "length", 1.0),
        Unit("mm", "length", 1e-3),
        Unit("Pa", "pressure", 1.0),
        Unit("kPa", "pressure", 1e3),
        Unit("bar", "pressure", 1e5),
        Unit("MPa", "pressure", 1e6),
        Unit("psi", "pressure", _PSI),
        Unit("kPag", "pressure", 1e3, ATM_PA),
        Unit("barg", "pressure", 1e5, ATM_PA),
        Unit("psig", "pressure", _PSI, ATM_PA),
        Unit("m/s^2", "acceleration", 1.0),
        Unit("g", "acceleration", 9.80665),
        Unit("m/s", "velocity", 1.0),
        Unit("mm/s", "velocity", 1e-3),
        Unit("N", "force", 1.0),
        Unit("kN", "force", 1e3),
    ]
}

# Canonical channels, the quantity each carries, and its SI unit.
CHANNELS: dict[str, tuple[str, str]] = {
    "time": ("time", "s"),
    "valve_cmd": ("voltage", "V"),
    "position": ("length", "m"),
    "pressure_p": ("pressure", "Pa"),
    "pressure_n": ("pressure", "Pa"),
    "supply_pressure": ("pressure", "Pa"),
    "acceleration": ("acceleration", "m/s^2"),
    "velocity": ("velocity", "m/s"),
    # A load cell on the rod (friction tests, a driven rod): read and plotted, not modelled.
    "rod_force": ("force", "N"),
}

# The unit each channel is written in by `pneudiag simulate` (readable, like the contract's example).
DISPLAY_UNITS: dict[str, str] = {
    "time": "s",
    "valve_cmd": "V",
    "position": "mm",
    "pressure_p": "kPa",
    "pressure_n": "kPa",
    "supply_pressure": "kPa",
    "acceleration": "m/s^2",
    "velocity": "mm/s",
    "rod_force": "N",
}


def unit_for(channel: str, unit_name: str | None) -> Unit:
    """The unit of ``channel`` named ``unit_name`` (None: SI). Raises KeyError/ValueError."""
    quantity, si = CHANNELS[channel]
    unit = UNITS[si if unit_name in (None, "") else unit_name]
    if unit.quantity != quantity:
        raise ValueError(f"unit '{unit.name}' is a {unit.quantity}, but {channel} is a {quantity}")
    return unit


def accepted_units(channel: str) -> list[str]:
    quantity = CHANNELS[channel][0]
    return [u.name for u in UNITS.values() if u.quantity == quantity]
