"""CSV logs (CONTRACT.md §2): ``# key: value`` metadata, a ``name[unit]`` header, numbers.

The few lines before the data are parsed in Python; the data go to pandas' C parser in
one call, because logs run to millions of rows. Checks that pandas cannot do (rows with
too few fields, the line of a bad cell) are done on the raw bytes with numpy, and only
the slow, precise searches run when a cheap check has already found a problem.
"""

from __future__ import annotations

import csv
import io
import re
import warnings
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from pneudiag.errors import LogError
from pneudiag.io.mapping import ColumnSpec, SourceColumns, resolve_columns
from pneudiag.io.read import ReadOptions, SourceTable, default_actuator, to_numeric

if TYPE_CHECKING:
    import pandas as pd

_DELIMITERS = (",", ";", "\t")


@dataclass
class _Head:
    """What precedes the data: metadata, column labels and where the data begin."""

    labels: list[str]
    delimiter: str
    body_start: int  # byte offset of the first data line
    body_line: int  # its 1-based line number
    header_line: int | None  # None for a headerless file
    metadata: dict[str, str] = field(default_factory=dict)
    metadata_where: dict[str, str] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)


class _Rows:
    """Maps a data row to its line in the file, around blank lines that were dropped."""

    def __init__(self, first_line: int, n_lines: int, blank: np.ndarray):
        self.first_line = first_line
        self.kept = np.delete(np.arange(n_lines), blank) if len(blank) else None

    def where(self, row: int) -> str:
        offset = row if self.kept is None else int(self.kept[row])
        return f"line {self.first_line + offset}"


def load(path: Path, options: ReadOptions) -> SourceTable:
    name = str(path)
    data = _read_bytes(path)
    head = _read_head(name, data, options)
    src = SourceColumns(name, head.labels, header_line=head.header_line, headerless=not options.header)
    specs, notes = resolve_columns(src, default_actuator(head.metadata, options), options.channel_map)
    body = data[head.body_start : _end_of_rows(data)]
    if not body:  # only possible after a header: without one the first row starts the body
        raise LogError(name, f"line {head.header_line}", "no data rows after the header")
    values, rows = _read_body(src, body, head, specs, options)
    columns = [(spec, values[spec.index]) for spec in specs]
    return SourceTable(name, columns, rows.where, head.metadata, head.metadata_where, head.notes + notes)


def _end_of_rows(data: bytes) -> int:
    """End offset without trailing line breaks, which would be blank rows costing a scan to drop."""
    end = len(data)
    while end and data[end - 1] in b"\r\n":
        end -= 1
    return end


def _read_bytes(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except OSError as exc:
        raise LogError(str(path), None, f"cannot read: {exc.strerror or exc}") from None


def _lines(data: bytes) -> Iterator[tuple[int, int, int]]:
    """(line number, start, end) of each line, lazily: callers stop after the first few."""
    start, number = 0, 1
    while start < len(data):
        end = data.find(b"\n", start)
        end = len(data) if end < 0 else end
        yield number, start, end
        start, number = end + 1, number + 1


def _decode(raw: bytes) -> str:
    try:
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError:
        # Header cells from older Windows tools are often Latin-1 ("°C", "µm").
        return raw.decode("latin-1")


def _read_head(path: str, data: bytes, options: ReadOptions) -> _Head:
    if not data or data.isspace():
        raise LogError(path, None, "empty file")
    metadata: dict[str, str] = {}
    metadata_where: dict[str, str] = {}
    notes: list[str] = []
    for number, start, end in _lines(data):
        text = _decode(data[start:end]).strip()
        if text.startswith("#"):
            _add_metadata(text, number, metadata, metadata_where, notes)
        elif text:
            head = _first_row(path, text, number, start, end, options)
            head.metadata, head.metadata_where, head.notes = metadata, metadata_where, notes
            return head
    raise LogError(path, None, "no header line after the metadata" if options.header else "no data rows")


def _add_metadata(
    text: str, number: int, metadata: dict[str, str], metadata_where: dict[str, str], notes: list[str]
) -> None:
    key, colon, value = text.lstrip("#").partition(":")
    key = key.strip()
    if not colon or not key:
        return  # a free comment, not metadata
    if key in metadata:
        notes.append(f"line {number}: metadata '{key}' repeated; the later value is used")
    metadata[key] = value.strip()
    metadata_where[key] = f"line {number}"


def _first_row(path: str, text: str, number: int, start: int, end: int, options: ReadOptions) -> _Head:
    delimiter = _delimiter(text, options)
    cells = [cell.strip().strip('"').strip() for cell in text.split(delimiter)]
    if not options.header:
        labels = [f"col{i}" for i in range(len(cells))]
        return _Head(labels, delimiter, start, number, None)
    if _looks_like_data(cells, options):
        shown = ", ".join(f"'{cell}'" for cell in cells[:4])
        raise LogError(
            path,
            f"line {number}",
            f"expected a header of name[unit] cells but found numbers ({shown}); for a file without a "
            f"header pass header=False (--no-header) and map its columns col0, col1, ... with --map, "
            f"e.g. --map time=col0:s",
        )
    return _Head(cells, delimiter, end + 1, number + 1, number)


def _delimiter(text: str, options: ReadOptions) -> str:
    if options.delimiter:
        return options.delimiter
    # A decimal or thousands comma is not a separator; "1,5;2,5" is two cells.
    candidates = [d for d in _DELIMITERS if d not in (options.decimal, options.thousands)]
    return max(candidates, key=text.count)


def _looks_like_data(cells: list[str], options: ReadOptions) -> bool:
    filled = [cell for cell in cells if cell]
    return bool(filled) and all(_is_number(cell, options) for cell in filled)


def _is_number(cell: str, options: ReadOptions) -> bool:
    text = cell.replace(options.thousands, "") if options.thousands else cell
    try:
        float(text.replace(options.decimal, "."))
    except ValueError:
        return False
    return True


def _read_body(
    src: SourceColumns, body: bytes, head: _Head, specs: list[ColumnSpec], options: ReadOptions
) -> tuple[dict[int, np.ndarray], _Rows]:
    used = sorted({spec.index for spec in specs})
    frame, numeric = _parse_numbers_or_text(src.path, body, head, used, options)
    rows = _check_rows(src.path, body, head, frame, specs[0].index)
    if rows.kept is not None:
        frame = frame.iloc[rows.kept]
    if numeric:
        return {i: frame[i].to_numpy() for i in used}, rows
    return _numbers_from_text(src, frame, used, rows, options), rows


def _parse_numbers_or_text(
    path: str, body: bytes, head: _Head, used: list[int], options: ReadOptions
) -> tuple[pd.DataFrame, bool]:
    """The data, parsed as numbers when pandas can (fast) and as text otherwise."""
    # The same mark for thousands and decimal is beyond pandas' parser: only the text path reads it.
    if options.thousands is None or options.thousands != options.decimal:
        try:
            return _parse(path, body, head, used, options, as_text=False), True
        except ValueError:
            pass  # a cell that is not a number: the text path finds and names it
    return _parse(path, body, head, used, options, as_text=True), False


def _parse(
    path: str, body: bytes, head: _Head, used: list[int], options: ReadOptions, as_text: bool
) -> pd.DataFrame:
    """All columns, unused ones as text (so pandas still rejects rows with extra fields)."""
    import pandas as pd  # lazily: io.stream_read takes only the head parser from this module

    ncols = len(head.labels)
    dtype = {i: (str if as_text or i not in used else np.float64) for i in range(ncols)}
    numbers = {} if as_text else {"decimal": options.decimal, "thousands": options.thousands}
    try:
        with warnings.catch_warnings():
            # pandas only warns when the first row has extra fields; _check_rows refuses that row.
            warnings.simplefilter("ignore", pd.errors.ParserWarning)
            return pd.read_csv(
                io.BytesIO(body),
                sep=head.delimiter,
                header=None,
                names=list(range(ncols)),
                index_col=False,
                dtype=dtype,
                quoting=csv.QUOTE_NONE,  # logs hold numbers; a quote is a bad cell, not a field wrapper
                skip_blank_lines=False,  # keeps row i on line body_line + i
                skipinitialspace=True,
                encoding_errors="replace",
                engine="c",
                **numbers,
            )
    except pd.errors.ParserError as exc:
        raise _ragged(path, body, head) or LogError(path, None, f"cannot parse the rows: {exc}") from None


def _check_rows(path: str, body: bytes, head: _Head, frame: pd.DataFrame, time_index: int) -> _Rows:
    """Drop blank lines and refuse rows with too few fields (pandas fills those with NaN)."""
    candidates = np.flatnonzero(frame[time_index].isna().to_numpy())  # a blank line has no time
    blank = np.empty(0, dtype=int)
    if len(candidates):
        starts, lengths = _line_extents(body)
        if len(starts) == len(frame):
            blank = candidates[lengths[candidates] == 0]
    delimiter = head.delimiter.encode()
    first = next(body[start:end] for _, start, end in _lines(body) if body[start:end].strip(b"\r"))
    expected = (len(frame) - len(blank)) * (len(head.labels) - 1)
    # pandas refuses rows with extra fields except the first, so once that one is checked a
    # delimiter count that adds up means no row is short either.
    if first.count(delimiter) != len(head.labels) - 1 or body.count(delimiter) != expected:
        raise _ragged(path, body, head) or LogError(path, None, "rows have different numbers of fields")
    return _Rows(head.body_line, len(frame), blank)


def _line_extents(body: bytes) -> tuple[np.ndarray, np.ndarray]:
    """Start offset and length (without the line ending) of every line of ``body``."""
    buf = np.frombuffer(body, dtype=np.uint8)
    newlines = np.flatnonzero(buf == ord("\n"))
    starts = np.concatenate(([0], newlines + 1))
    ends = np.concatenate((newlines, [len(buf)]))
    carriage = (ends > starts) & (buf[np.maximum(ends - 1, 0)] == ord("\r"))
    return starts, ends - starts - carriage


def _ragged(path: str, body: bytes, head: _Head) -> LogError | None:
    """The error for the first row whose field count differs from the header's, if any."""
    starts, lengths = _line_extents(body)
    delimiters = np.flatnonzero(np.frombuffer(body, dtype=np.uint8) == ord(head.delimiter))
    counts = np.searchsorted(delimiters, starts + lengths) - np.searchsorted(delimiters, starts) + 1
    expected = len(head.labels)
    bad = np.flatnonzero((lengths > 0) & (counts != expected))
    if not len(bad):
        return None
    line = int(bad[0])
    reference = "the header" if head.header_line is not None else "the first row"
    return LogError(
        path, f"line {head.body_line + line}", f"ragged row: {_fields(counts[line])}, expected {expected} like {reference}"
    )


def _fields(n: int) -> str:
    return f"{n} field" if n == 1 else f"{n} fields"


def _numbers_from_text(
    src: SourceColumns, frame: pd.DataFrame, used: list[int], rows: _Rows, options: ReadOptions
) -> dict[int, np.ndarray]:
    values: dict[int, np.ndarray] = {}
    first_bad: tuple[int, int] | None = None
    for i in used:
        values[i], bad = to_numeric(_normalise(frame[i], options))
        if bad is not None and (first_bad is None or bad < first_bad[0]):
            first_bad = (bad, i)
    if first_bad is not None:
        row, i = first_bad
        cell = str(frame[i].iloc[row])
        raise LogError(src.path, f"{rows.where(row)}, {src.column(i)}", f"not a number: '{cell}'{_hint(cell, options)}")
    return values


def _normalise(text: pd.Series, options: ReadOptions) -> pd.Series:
    """Cells rewritten with '.' as the only decimal mark and no digit grouping."""
    clean = text.str.strip()
    mark, decimal = options.thousands, options.decimal
    if mark and mark == decimal:
        clean = clean.str.replace(f"{re.escape(mark)}(?=.*{re.escape(mark)})", "", regex=True)
    elif mark:
        clean = clean.str.replace(mark, "", regex=False)
    if decimal != ".":
        clean = clean.str.replace(decimal, ".", regex=False)
    return clean


def _hint(cell: str, options: ReadOptions) -> str:
    if options.decimal == "." and re.fullmatch(r"[+-]?\d+,\d+", cell.strip()):
        return "; if the file writes decimal commas, pass decimal=',' (--decimal ,)"
    return ""
