"""MATLAB ``.mat`` logs (v5/v7, as written by ``save`` or Simulink Real-Time / xPC logging).

Every numeric vector in the file becomes a column labelled by its MATLAB path:
``t``, ``logsout.position``, ``S.signals(2).values``. A 2-D matrix gives one column per
signal, signals along its shorter side (Simulink stores samples × signals), labelled
``values(1)``, ``values(2)``, ... Variables named canonically (``time``, ``position``,
``axis1.position``) are read as SI; anything else is mapped with ``--map``:
``--map time=S.time:s --map position=S.signals.values(1):mm``.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from pneudiag.errors import LogError
from pneudiag.io.mapping import SourceColumns, resolve_columns
from pneudiag.io.read import ReadOptions, SourceTable, default_actuator


def load(path: Path, options: ReadOptions) -> SourceTable:
    name = str(path)
    vectors: dict[str, np.ndarray] = {}
    notes: list[str] = []
    for label, value in _leaves(_loadmat(path)):
        _collect(label, value, vectors, notes)
    src = SourceColumns(name, list(vectors), noun="variable")
    specs, resolve_notes = resolve_columns(src, default_actuator({}, options), options.channel_map)
    values = list(vectors.values())
    columns = [(spec, values[spec.index]) for spec in specs]
    return SourceTable(name, columns, lambda row: f"sample {row + 1}", notes=notes + resolve_notes)


def _loadmat(path: Path) -> dict[str, Any]:
    try:
        import scipy.io  # lazily: only .mat logs need it

        contents = scipy.io.loadmat(path, simplify_cells=True)
    except NotImplementedError:  # how scipy refuses v7.3 files, which are HDF5 inside
        raise LogError(
            str(path), None, "MATLAB v7.3 (HDF5) files are not supported; re-save it in MATLAB with save(FILE, '-v7')"
        ) from None
    except Exception as exc:  # noqa: BLE001 - scipy raises many unrelated types on a corrupt file
        raise LogError(str(path), None, f"not a readable MATLAB .mat file ({type(exc).__name__}: {exc})") from None
    return {key: value for key, value in contents.items() if not key.startswith("__")}


def _leaves(value: Any, label: str = "") -> Iterator[tuple[str, Any]]:
    """(MATLAB path, value) of everything that is not a struct or a cell array."""
    if isinstance(value, dict):
        for key, item in value.items():
            yield from _leaves(item, f"{label}.{key}" if label else key)
    elif isinstance(value, list) or (isinstance(value, np.ndarray) and value.dtype == object):
        for k, item in enumerate(value, start=1):
            yield from _leaves(item, f"{label}({k})")
    else:
        yield label, value


def _collect(label: str, value: Any, vectors: dict[str, np.ndarray], notes: list[str]) -> None:
    array = np.asarray(value)
    if array.dtype.kind not in "biuf" or array.size < 2 or array.ndim > 2:
        notes.append(f"ignored variable '{label}' ({_describe(array)})")
    elif array.ndim == 1:  # loadmat squeezes 1×N and N×1 to this
        vectors[label] = array.astype(float)
    else:
        signals = array if array.shape[0] >= array.shape[1] else array.T
        for k in range(signals.shape[1]):
            vectors[f"{label}({k + 1})"] = signals[:, k].astype(float)


def _describe(array: np.ndarray) -> str:
    if array.dtype.kind in "US":
        return "text"
    if array.dtype.kind not in "biuf":
        return f"not numeric: {array.dtype}"
    if array.size == 0:
        return "empty"
    shape = "×".join(str(n) for n in array.shape) or "1×1"
    return f"{shape}, not a vector"
