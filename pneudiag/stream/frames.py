"""What a stream's samples look like: the column layout (a CSV header or ``--frame``), and the
decoders of CSV lines, little-endian float64 frames and JSON objects into rows of numbers.

The layout's cells are CSV header cells (CONTRACT.md §2): ``[ACTUATOR.]CHANNEL[UNIT]``,
``time`` first or anywhere, one unit per cell; io.mapping resolves them, so names, units and
their error messages are those of the log readers.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field

import numpy as np

from ..errors import UsageError
from ..io.mapping import ColumnSpec, SourceColumns, resolve_columns, split_label
from ..logdata import DEFAULT_ACTUATOR


@dataclass
class Layout:
    """The columns of a stream, resolved to (actuator, channel, unit)."""

    labels: list[str]
    time: ColumnSpec
    specs: list[ColumnSpec]
    notes: list[str] = field(default_factory=list)
    metadata: dict[str, str] = field(default_factory=dict)

    @classmethod
    def parse(cls, labels: list[str], source: str = "stream", metadata: dict | None = None) -> "Layout":
        metadata = dict(metadata or {})
        labels = [c.strip() for c in labels]
        if not labels or labels == [""]:
            raise UsageError(f"{source}: empty layout: name the columns, e.g. --frame \"time[s],position[m]\"")
        try:
            specs, notes = resolve_columns(SourceColumns(source, labels), metadata.get("actuator") or DEFAULT_ACTUATOR, None)
        except Exception as exc:  # LogError from the readers' rules: a usage error here
            raise UsageError(str(exc)) from None
        return cls(labels, specs[0], specs[1:], notes, metadata)

    @property
    def width(self) -> int:
        return len(self.labels)

    @property
    def actuators(self) -> dict[str, list[str]]:
        out: dict[str, list[str]] = {}
        for s in self.specs:
            out.setdefault(s.actuator, []).append(s.channel)
        return out

    def split(self, rows: np.ndarray) -> tuple[np.ndarray, dict[str, dict[str, np.ndarray]]]:
        """Rows (k, width) in the stream's units -> time (k,) s and per actuator its channels in SI."""
        t = np.asarray(self.time.unit.to_si(rows[:, self.time.index]), dtype=float)
        per: dict[str, dict[str, np.ndarray]] = {}
        for s in self.specs:
            per.setdefault(s.actuator, {})[s.channel] = np.asarray(s.unit.to_si(rows[:, s.index]), dtype=float)
        return t, per

    # -- decoders -------------------------------------------------------------------------------
    def parse_csv_lines(self, lines: list[str], delimiter: str = ",") -> tuple[np.ndarray, list[str]]:
        """Rows of numbers and one message per malformed line (wrong field count, not a number).
        Empty cells are missing samples (NaN); comment lines and blank lines are skipped."""
        rows, bad = [], []
        w = self.width
        for line in lines:
            line = line.strip()
            if not line or line.startswith("#"):
                continue
            cells = line.split(delimiter)
            if len(cells) != w:
                bad.append(f"{len(cells)} fields, the header has {w}: {line[:80]!r}")
                continue
            try:
                rows.append([float(c) if c.strip() else math.nan for c in cells])
            except ValueError:
                bad.append(f"not a number: {line[:80]!r}")
        return (np.array(rows, dtype=float).reshape(-1, w), bad)

    def parse_frames(self, data: bytes) -> tuple[np.ndarray, str | None]:
        """A datagram of whole little-endian float64 frames -> rows, or a message why not."""
        size = 8 * self.width
        if len(data) == 0 or len(data) % size:
            return np.empty((0, self.width)), (f"datagram of {len(data)} bytes is not a whole number of "
                                               f"{self.width}-value float64 frames ({size} bytes each)")
        return np.frombuffer(data, dtype="<f8").reshape(-1, self.width), None

    def parse_json(self, payload: str) -> tuple[np.ndarray, str | None]:
        """A JSON object keyed by channel (labels with or without their [unit]), or a list of them."""
        try:
            doc = json.loads(payload)
        except ValueError as exc:
            return np.empty((0, self.width)), f"not JSON: {exc}"
        items = doc if isinstance(doc, list) else [doc]
        keys = [split_label(lab)[0] for lab in self.labels]
        rows = []
        for obj in items:
            if not isinstance(obj, dict):
                return np.empty((0, self.width)), "a JSON sample must be an object keyed by channel"
            row = []
            for lab, key in zip(self.labels, keys):
                v = obj.get(lab, obj.get(key))
                if v is None:
                    row.append(math.nan)
                elif isinstance(v, (int, float)) and not isinstance(v, bool):
                    row.append(float(v))
                else:
                    return np.empty((0, self.width)), f"{key}: {v!r} is not a number"
            if math.isnan(row[self.time.index]):
                return np.empty((0, self.width)), f"no '{keys[self.time.index]}' in the JSON sample"
            rows.append(row)
        return np.array(rows, dtype=float).reshape(-1, self.width), None


def parse_frame_option(text: str, metadata: dict | None = None) -> Layout:
    """``--frame "time[s],valve_cmd[V],position[m],..."``."""
    return Layout.parse(text.split(","), "--frame", metadata)


class CsvHeaderReader:
    """The head of a CSV stream: ``# key: value`` metadata lines, then the header line."""

    def __init__(self, source: str):
        self.source = source
        self.metadata: dict[str, str] = {}
        self.layout: Layout | None = None
        self.delimiter = ","

    def feed(self, line: str) -> bool:
        """One line of the head; True once the header has been read."""
        s = line.strip()
        if not s:
            return False
        if s.startswith("#"):
            key, sep, value = s[1:].partition(":")
            if sep:
                self.metadata[key.strip()] = value.strip()
            return False
        self.delimiter = ";" if s.count(";") > s.count(",") else ("\t" if "\t" in s and "," not in s else ",")
        self.layout = Layout.parse(s.split(self.delimiter), self.source, self.metadata)
        return True
