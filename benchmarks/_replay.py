"""Shared by the sender scripts: a log's rows in SI (time first), its --frame, paced sending."""

from __future__ import annotations

import time

import numpy as np

from pneudiag.io import read_log


def load_frames(path: str):
    """(labels for --frame, rows (n, width) in SI, metadata) of any log pneudiag reads."""
    log = read_log(path)
    labels = ["time[s]"]
    cols = [log.time_s]
    single = len(log.actuators) == 1
    for a in log.actuators.values():
        for ch, v in a.signals.items():
            labels.append(ch if single else f"{a.name}.{ch}")
            cols.append(v)
    return labels, np.column_stack(cols), log.metadata


def paced(rows: np.ndarray, rate: float, per_send: int):
    """Yield blocks of ``per_send`` rows, ``rate`` rows a second (0: as fast as possible)."""
    start = time.perf_counter()
    for a in range(0, len(rows), per_send):
        if rate > 0:
            due = start + a / rate
            delay = due - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
        yield rows[a:a + per_send]


def csv_lines(block: np.ndarray) -> str:
    return "".join(",".join("" if not np.isfinite(x) else repr(float(x)) for x in row) + "\n" for row in block)
