"""Parquet logs: ``name[unit]`` columns as in CSV, metadata as JSON in the file's key-value metadata."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from pneudiag.errors import LogError
from pneudiag.io.mapping import ColumnSpec, SourceColumns, resolve_columns
from pneudiag.io.read import ReadOptions, SourceTable, default_actuator, to_numeric

METADATA_KEY = b"pneudiag.metadata"


def load(path: Path, options: ReadOptions) -> SourceTable:
    name = str(path)
    table = _read_table(path)
    metadata = _metadata(name, table.schema.metadata or {})
    src = SourceColumns(name, list(table.column_names))
    specs, notes = resolve_columns(src, default_actuator(metadata, options), options.channel_map)
    columns = [(spec, _values(name, table.column(spec.index), spec)) for spec in specs]
    return SourceTable(name, columns, lambda row: f"row {row + 1}", metadata, notes=notes)


def _read_table(path: Path) -> pa.Table:
    try:
        return pq.read_table(path)
    except (pa.ArrowException, OSError) as exc:
        raise LogError(str(path), None, f"not a readable Parquet file ({exc})") from None


def _metadata(path: str, schema_metadata: dict[bytes, bytes]) -> dict[str, str]:
    raw = schema_metadata.get(METADATA_KEY)
    if raw is None:
        return {}
    try:
        parsed = json.loads(raw)
    except (ValueError, UnicodeDecodeError):
        parsed = None
    if not isinstance(parsed, dict):
        raise LogError(path, "metadata", f"'{METADATA_KEY.decode()}' is not a JSON object")
    return {str(key): "" if value is None else str(value) for key, value in parsed.items()}


def _values(path: str, column: pa.ChunkedArray, spec: ColumnSpec) -> np.ndarray:
    import pandas as pd  # lazily: io.stream_read takes only _metadata from this module

    series = column.to_pandas()
    if pd.api.types.is_numeric_dtype(series):
        return series.to_numpy(dtype=float, na_value=np.nan)
    if not pd.api.types.is_string_dtype(series):
        raise LogError(path, spec.where, f"holds {column.type} values, not numbers")
    values, bad = to_numeric(series)
    if bad is not None:
        raise LogError(path, f"row {bad + 1}, {spec.column}", f"not a number: '{series.iloc[bad]}'")
    return values
