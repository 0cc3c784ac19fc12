"""Reading a log of any format into a :class:`~pneudiag.logdata.Log`.

Each format module loads its file into a :class:`SourceTable` (resolved columns, still in
the file's units, plus metadata); :func:`build_log` then does everything that does not
depend on the format: SI conversion, the checks on time and sampling, gaps and notes.

Sampling rules (``ReadOptions.sample_tolerance`` and ``gap_factor``):

- ``dt`` is the interval between consecutive samples and ``m`` its median.
- An interval longer than ``gap_factor * m`` (default 1.5 m, i.e. at least one sample slot
  was skipped) is a hole in the recording. It is reported as a :class:`Gap` on channel
  ``time`` for every actuator, with ``start_s``/``end_s`` the samples either side of it.
- Every other interval must lie within ``sample_tolerance * m`` of ``m`` (default 5 %,
  which normal logger jitter meets); otherwise the log is irregularly sampled and is
  refused, because the analyzers assume a fixed rate.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from pneudiag.errors import LogError, UsageError
from pneudiag.io.mapping import ChannelMap, ColumnSpec
from pneudiag.logdata import DEFAULT_ACTUATOR, ActuatorLog, Gap, Log
from pneudiag.units import CHANNELS

if TYPE_CHECKING:
    import pandas as pd

# The channels of the contract's example log; when one is absent the log says so.
EXPECTED_CHANNELS = ("valve_cmd", "position", "pressure_p", "pressure_n", "acceleration")
NUMERIC_METADATA = ("valve_null_V", "sample_rate_Hz")
_CANONICAL_ORDER = {name: rank for rank, name in enumerate(CHANNELS)}


@dataclass(frozen=True)
class ReadOptions:
    """How to read a log. Every field is optional; the defaults read pneudiag's own logs.

    channel_map: ``--map`` items (see :mod:`pneudiag.io.mapping`).
    delimiter: CSV field separator; None picks ',', ';' or tab from the first line.
    decimal, thousands: CSV number format. If both are the same character the last one
        in a cell is the decimal mark and earlier ones group digits, as some loggers
        write: ``151.203.000`` is 151203.000.
    header: False for a CSV without a header line; its columns are then col0, col1, ...
    sample_tolerance: accepted deviation of a sampling interval from the median, as a
        fraction of the median (module docstring).
    gap_factor: an interval longer than this many median intervals is a recording gap.
    actuator: name for unprefixed channels, overriding the ``actuator`` metadata.
    """

    channel_map: ChannelMap | None = None
    delimiter: str | None = None
    decimal: str = "."
    thousands: str | None = None
    header: bool = True
    sample_tolerance: float = 0.05
    gap_factor: float = 1.5
    actuator: str | None = None

    def __post_init__(self) -> None:
        for name in ("delimiter", "decimal", "thousands"):
            value = getattr(self, name)
            if value is not None and len(value) != 1:
                raise UsageError(f"{name} must be a single character, got {value!r}")
        if self.delimiter is not None and self.delimiter in (self.decimal, self.thousands):
            raise UsageError(f"delimiter {self.delimiter!r} cannot also be the decimal or thousands mark")
        if not self.sample_tolerance >= 0:
            raise UsageError(f"sample tolerance must be >= 0, got {self.sample_tolerance}")
        if not self.gap_factor > 1:
            raise UsageError(f"gap factor must be > 1, got {self.gap_factor}")


@dataclass
class SourceTable:
    """A loaded file: resolved columns (time first) with values in the file's units."""

    path: str
    columns: list[tuple[ColumnSpec, np.ndarray]]
    row_where: Callable[[int], str]  # 0-based row -> "line 12" / "row 12"
    metadata: dict[str, str] = field(default_factory=dict)
    metadata_where: dict[str, str] = field(default_factory=dict)  # key -> "line 3"
    notes: list[str] = field(default_factory=list)


def read_log(path: str | Path, options: ReadOptions | None = None) -> Log:
    """Read a log, choosing the format by suffix (.csv/.txt/.tsv, .parquet/.pq, .mat)."""
    path = Path(path)
    options = options or ReadOptions()
    load = _loader(path)
    if not path.is_file():
        raise LogError(str(path), None, "no such file" if not path.exists() else "not a file")
    return build_log(load(path, options), options)


def _loader(path: Path) -> Callable[[Path, ReadOptions], SourceTable]:
    # Imported on demand so reading a CSV does not pay for importing scipy and pyarrow.
    suffix = path.suffix.lower()
    if suffix in (".csv", ".txt", ".tsv"):
        from pneudiag.io import csv_log

        return csv_log.load
    if suffix in (".parquet", ".pq"):
        from pneudiag.io import parquet_log

        return parquet_log.load
    if suffix == ".mat":
        from pneudiag.io import mat_log

        return mat_log.load
    raise LogError(str(path), None, f"unknown log format '{suffix}'; expected .csv, .txt, .tsv, .parquet, .pq or .mat")


def default_actuator(metadata: dict[str, str], options: ReadOptions) -> str:
    """The actuator that unprefixed channels belong to."""
    return options.actuator or metadata.get("actuator") or DEFAULT_ACTUATOR


def to_numeric(values: pd.Series) -> tuple[np.ndarray, int | None]:
    """Float values (NaN where empty) and the position of the first unparseable cell, if any."""
    import pandas as pd  # lazily: a plain CSV read in chunks (io.stream_read, io.fast_csv) needs no pandas

    numbers = pd.to_numeric(values, errors="coerce")
    bad = np.flatnonzero(numbers.isna().to_numpy() & values.notna().to_numpy())
    return numbers.to_numpy(dtype=float, na_value=np.nan), (int(bad[0]) if len(bad) else None)


def build_log(table: SourceTable, options: ReadOptions) -> Log:
    """Check a loaded table and turn it into a Log in SI (the path every format shares)."""
    _check_metadata(table)
    _check_lengths(table)
    (time_spec, time_raw), *signals = table.columns
    time_s = _checked_time(table, time_spec, time_raw)
    median_dt, holes = _check_sampling(table, time_s, options)
    actuators = _actuators(table, time_s, signals, options)
    gaps = _time_gaps(actuators, time_s, holes, median_dt) + _missing_runs(actuators, time_s)
    gaps.sort(key=lambda gap: (gap.start_s, gap.actuator, gap.channel))
    notes = [*table.notes, *_channel_notes(actuators)]
    notes += _hole_note(time_s, holes, median_dt, options) + _rate_note(table, median_dt, options)
    return Log(table.path, time_s, actuators, dict(table.metadata), gaps, notes)


def _check_metadata(table: SourceTable) -> None:
    for key in NUMERIC_METADATA:
        value = table.metadata.get(key)
        if value in (None, ""):
            continue
        try:
            number = float(value)
        except ValueError:
            number = math.nan
        if not math.isfinite(number):
            where = table.metadata_where.get(key, "metadata")
            raise LogError(table.path, where, f"{key} '{value}' is not a number")


def _check_lengths(table: SourceTable) -> None:
    # Only .mat variables can differ in length; CSV and Parquet columns cannot.
    first, first_values = table.columns[0]
    for spec, values in table.columns[1:]:
        if len(values) != len(first_values):
            raise LogError(
                table.path, None, f"{first.where} has {len(first_values)} samples but {spec.where} has {len(values)}"
            )


def _checked_time(table: SourceTable, spec: ColumnSpec, raw: np.ndarray) -> np.ndarray:
    if len(raw) < 2:
        raise LogError(table.path, None, f"only {len(raw)} sample(s); a log needs at least 2")
    not_finite = np.flatnonzero(~np.isfinite(raw))
    if len(not_finite):
        row = int(not_finite[0])
        problem = "time is empty" if np.isnan(raw[row]) else f"time {raw[row]} is not a finite number"
        raise LogError(table.path, _cell(table, row, spec), problem)
    time_s = spec.unit.to_si(raw)
    backwards = np.flatnonzero(np.diff(time_s) <= 0)
    if len(backwards):
        row = int(backwards[0])
        unit = spec.unit.name
        problem = (
            f"time not strictly increasing: {raw[row]:.10g} {unit} at {table.row_where(row)}, "
            f"then {raw[row + 1]:.10g} {unit}"
        )
        raise LogError(table.path, table.row_where(row + 1), problem)
    return time_s


def _cell(table: SourceTable, row: int, spec: ColumnSpec) -> str:
    return f"{table.row_where(row)}, {spec.column}"


def _check_sampling(table: SourceTable, time_s: np.ndarray, options: ReadOptions) -> tuple[float, np.ndarray]:
    """The median interval and the indices of intervals that are recording gaps."""
    dt = np.diff(time_s)
    median = float(np.median(dt))
    is_hole = dt > options.gap_factor * median
    deviation = np.where(is_hole, 0.0, np.abs(dt - median) / median)
    worst = int(np.argmax(deviation))
    if deviation[worst] > options.sample_tolerance:
        regular = dt[~is_hole]
        scale, unit = _duration_unit(median)
        problem = (
            f"irregular sampling: intervals {regular.min() * scale:.4g}–{regular.max() * scale:.4g} {unit} "
            f"around a median of {median * scale:.4g} {unit} (max deviation {deviation[worst]:.1%}), "
            f"tolerance {options.sample_tolerance:.1%}; pass a larger --sample-tolerance"
        )
        raise LogError(table.path, table.row_where(worst + 1), problem)
    return median, np.flatnonzero(is_hole)


def _duration_unit(seconds: float) -> tuple[float, str]:
    if seconds >= 1:
        return 1.0, "s"
    if seconds >= 1e-3:
        return 1e3, "ms"
    return 1e6, "us"


def _format_duration(seconds: float) -> str:
    scale, unit = _duration_unit(seconds)
    return f"{seconds * scale:.4g} {unit}"


def _actuators(
    table: SourceTable, time_s: np.ndarray, signals: list[tuple[ColumnSpec, np.ndarray]], options: ReadOptions
) -> dict[str, ActuatorLog]:
    """One ActuatorLog per actuator, in order of appearance, channels in canonical order."""
    per_actuator: dict[str, dict[str, np.ndarray]] = {}
    for spec, _ in sorted(signals, key=lambda column: column[0].index):
        per_actuator.setdefault(spec.actuator, {})
    for spec, raw in sorted(signals, key=lambda column: _CANONICAL_ORDER[column[0].channel]):
        per_actuator[spec.actuator][spec.channel] = _finite_si(table, spec, raw)
    if not per_actuator:
        # Only time: keep one empty actuator so that consumers always find one.
        per_actuator[default_actuator(table.metadata, options)] = {}
    return {name: ActuatorLog(name, time_s, channels) for name, channels in per_actuator.items()}


def _finite_si(table: SourceTable, spec: ColumnSpec, raw: np.ndarray) -> np.ndarray:
    """SI values; an infinite one (a cell 'inf', or one too large to convert) is refused."""
    values = spec.unit.to_si(raw)
    infinite = np.flatnonzero(np.isinf(values))
    if len(infinite):
        row = int(infinite[0])
        raise LogError(table.path, _cell(table, row, spec), f"{raw[row]:.10g} {spec.unit.name} is not a finite number")
    return values


def _missing_runs(actuators: dict[str, ActuatorLog], time_s: np.ndarray) -> list[Gap]:
    gaps = []
    for actuator in actuators.values():
        for channel, values in actuator.signals.items():
            for start, end in _nan_runs(values):
                gaps.append(Gap(actuator.name, channel, float(time_s[start]), float(time_s[end]), end - start + 1))
    return gaps


def _nan_runs(values: np.ndarray) -> list[tuple[int, int]]:
    """(first, last) index of each run of NaN, both inclusive."""
    edges = np.diff(np.concatenate(([0], np.isnan(values).view(np.int8), [0])))
    starts, stops = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1) - 1
    return list(zip(starts.tolist(), stops.tolist()))


def _time_gaps(actuators: dict[str, ActuatorLog], time_s: np.ndarray, holes: np.ndarray, median: float) -> list[Gap]:
    # A hole in time affects every actuator, so each gets its own Gap for per-actuator reports.
    gaps = []
    for i in holes.tolist():
        lost = max(1, round((time_s[i + 1] - time_s[i]) / median) - 1)
        gaps += [Gap(name, "time", float(time_s[i]), float(time_s[i + 1]), lost) for name in actuators]
    return gaps


def _channel_notes(actuators: dict[str, ActuatorLog]) -> list[str]:
    notes = []
    for actuator in actuators.values():
        missing = [name for name in EXPECTED_CHANNELS if not actuator.has(name)]
        if missing:
            present = ", ".join(actuator.channels) or "none"
            prefix = f"actuator '{actuator.name}': " if len(actuators) > 1 else ""
            notes.append(f"{prefix}channels present: {present}; missing: {', '.join(missing)}")
    return notes


def _hole_note(time_s: np.ndarray, holes: np.ndarray, median: float, options: ReadOptions) -> list[str]:
    if not len(holes):
        return []
    dt = time_s[holes + 1] - time_s[holes]
    longest = int(np.argmax(dt))
    return [
        f"time: {len(holes)} recording gap(s) longer than {options.gap_factor:g}× the median interval "
        f"{_format_duration(median)}; the longest {_format_duration(float(dt[longest]))} "
        f"at {time_s[holes[longest]]:.6g} s"
    ]


def _rate_note(table: SourceTable, median_dt: float, options: ReadOptions) -> list[str]:
    stated = table.metadata.get("sample_rate_Hz")
    if stated in (None, ""):
        return []
    measured = 1.0 / median_dt
    if abs(float(stated) - measured) <= options.sample_tolerance * measured:
        return []
    return [f"metadata sample_rate_Hz {stated} disagrees with the time column ({measured:.6g} Hz); the time column is used"]
