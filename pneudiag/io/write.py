"""Writing a Log as CSV or Parquet, atomically, in the layout the readers accept.

Single-actuator logs get unprefixed columns and an ``actuator`` metadata line; several
actuators get prefixed columns (``axis-3.position[mm]``). CSV numbers are rounded to a
fixed resolution per quantity (below any sensor's noise) so that files stay compact;
Parquet keeps full float64.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pneudiag import units as units_mod
from pneudiag.atomic import atomic_path
from pneudiag.errors import UsageError
from pneudiag.logdata import Log

KNOWN_KEYS = ("rig", "actuator", "valve_null_V", "sample_rate_Hz")  # written first, in this order
# CSV resolution in SI per quantity: 0.01 mV, 0.0001 mm, 1 Pa, 0.1 mm/s^2, 0.001 mm/s.
_RESOLUTION_SI = {"voltage": 1e-5, "length": 1e-7, "pressure": 1.0, "acceleration": 1e-4, "velocity": 1e-6}
# Time to a thousandth of the sampling interval: keeps the jitter and keeps time increasing.
_TIME_RESOLUTION = 1e-3
_FORBIDDEN_IN_NAMES = set(',;\t[]"\n\r')  # would break the header's cells or its name[unit] syntax


@dataclass(frozen=True)
class _OutColumn:
    label: str
    values: np.ndarray  # in the column's unit
    decimals: int  # kept in CSV


def write_log(log: Log, path: str | Path, units: dict[str, str] | None = None) -> None:
    """Write ``log`` to ``path`` (.csv/.txt or .parquet/.pq) in ``units`` (default DISPLAY_UNITS)."""
    path = Path(path)
    write = _writer(path)
    columns = _columns(log, _units(units or {}))
    write(path, _metadata(log), columns)


def _writer(path: Path) -> Callable[[Path, dict[str, str], list[_OutColumn]], None]:
    suffix = path.suffix.lower()
    if suffix in (".csv", ".txt"):
        return _write_csv
    if suffix in (".parquet", ".pq"):
        return _write_parquet
    raise UsageError(f"{path}: cannot write '{suffix}' logs; use .csv or .parquet")


def _units(overrides: dict[str, str]) -> dict[str, units_mod.Unit]:
    chosen = {**units_mod.DISPLAY_UNITS, **overrides}
    resolved = {}
    for channel, name in chosen.items():
        if channel not in units_mod.CHANNELS:
            raise UsageError(f"unknown channel '{channel}' in units; channels: {', '.join(units_mod.CHANNELS)}")
        try:
            resolved[channel] = units_mod.unit_for(channel, name)
        except (KeyError, ValueError):
            accepted = ", ".join(units_mod.accepted_units(channel))
            raise UsageError(f"unit '{name}' cannot be used for {channel}; accepted: {accepted}") from None
    return resolved


def _columns(log: Log, units: dict[str, units_mod.Unit]) -> list[_OutColumn]:
    """time, then each actuator's channels in canonical order."""
    time_unit = units["time"]
    columns = [_OutColumn(f"time[{time_unit.name}]", time_unit.from_si(log.time_s), _time_decimals(log, time_unit))]
    several = len(log.actuators) > 1
    for actuator in log.actuators.values():
        unknown = [name for name in actuator.signals if name not in units_mod.CHANNELS or name == "time"]
        if unknown:
            raise UsageError(f"actuator '{actuator.name}': cannot write channel(s) {', '.join(unknown)}")
        if several:
            _check_name(actuator.name)
        prefix = f"{actuator.name}." if several else ""
        for channel in units_mod.CHANNELS:
            if actuator.has(channel):
                unit = units[channel]
                decimals = _decimals(unit, _RESOLUTION_SI[unit.quantity])
                columns.append(_OutColumn(f"{prefix}{channel}[{unit.name}]", unit.from_si(actuator[channel]), decimals))
    return columns


def _check_name(name: str) -> None:
    if not name or _FORBIDDEN_IN_NAMES & set(name):
        raise UsageError(f"actuator name '{name}' cannot prefix a column; avoid , ; tab [ ] quotes and line breaks")


def _decimals(unit: units_mod.Unit, resolution_si: float) -> int:
    return max(0, math.ceil(math.log10(unit.scale / resolution_si) - 1e-9))


def _time_decimals(log: Log, unit: units_mod.Unit) -> int:
    dt = np.diff(log.time_s)
    median = float(np.median(dt)) if len(dt) else math.nan
    resolution = median * _TIME_RESOLUTION if math.isfinite(median) and median > 0 else 1e-6
    return _decimals(unit, resolution)


def _metadata(log: Log) -> dict[str, str]:
    metadata = dict(log.metadata)
    if len(log.actuators) == 1:
        metadata["actuator"] = next(iter(log.actuators))
    rate = log.sample_rate_hz
    if metadata.get("sample_rate_Hz") in (None, "") and math.isfinite(rate):
        metadata["sample_rate_Hz"] = f"{rate:.6g}"
    for key in metadata:
        if not key.strip() or ":" in key or "\n" in key or "\r" in key:
            raise UsageError(f"metadata key {key!r} cannot be written: it must be non-empty, without ':' or line breaks")
    ordered = {key: metadata[key] for key in KNOWN_KEYS if key in metadata}
    ordered.update(metadata)
    # A value is free text, but a line break would end its metadata line early.
    return {key: str(value).replace("\r", " ").replace("\n", " ").strip() for key, value in ordered.items()}


# pyarrow (and the pandas it loads) are imported by the writers only: ~0.6 s of every command's
# start-up otherwise, `analyze` of a plain CSV included, which reads without them (io.fast_csv).
def _write_csv(path: Path, metadata: dict[str, str], columns: list[_OutColumn]) -> None:
    import pyarrow as pa
    import pyarrow.csv as pa_csv

    head = "".join(f"# {key}: {value}\n" for key, value in metadata.items())
    head += ",".join(column.label for column in columns) + "\n"
    # Rounded floats print in their shortest form (100.5, not 100.5000); NaN becomes null, an empty cell.
    table = pa.table(
        {str(i): pa.array(np.round(c.values, c.decimals), from_pandas=True) for i, c in enumerate(columns)}
    )
    with atomic_path(path) as tmp, open(tmp, "wb") as out:
        out.write(head.encode("utf-8"))
        pa_csv.write_csv(table, out, pa_csv.WriteOptions(include_header=False))


def _write_parquet(path: Path, metadata: dict[str, str], columns: list[_OutColumn]) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    from pneudiag.io.parquet_log import METADATA_KEY

    table = pa.table({c.label: pa.array(c.values, type=pa.float64()) for c in columns})
    table = table.replace_schema_metadata({METADATA_KEY: json.dumps(metadata).encode("utf-8")})
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp)
