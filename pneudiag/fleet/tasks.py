"""The one task of a fleet report: analyse one log file into a record for the history.

The same function runs in the report process (``--jobs 1``), in a local process pool and on
a dask.distributed worker, so all three give the same records. It never raises for a bad
log: an unreadable or unanalysable file becomes a record with its reason.
"""

from __future__ import annotations

import datetime as dt
import math
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .. import __version__
from ..analysis import Analyzer
from ..errors import PneudiagError
from ..logdata import Log
from .config import ReportConfig, rig_hash
from .indicators import fit_indicators, leak_test_measurements

# A time column this large is absolute: Unix seconds (1973 onwards), not time since the start.
ABSOLUTE_TIME_MIN_S = 1e8


@dataclass(frozen=True)
class Job:
    path: str
    content_hash: str
    size: int
    mtime: float  # Unix s
    data: bytes | None = None  # the file's bytes, for workers that do not share the file system

    @property
    def key(self) -> str:
        return self.content_hash


@dataclass
class ActuatorRecord:
    actuator: str | None
    rig_name: str
    rig_hash: str
    verdict: str  # healthy | faulty | error
    error: str | None = None
    mode: str = "operation"
    faults: list[dict] = field(default_factory=list)  # Finding.to_json()
    indicators: list[tuple[str, float, float, bool]] = field(default_factory=list)  # (name, value, std, confounded), display units
    notes: list[str] = field(default_factory=list)


@dataclass
class FileRecord:
    content_hash: str
    config_hash: str
    path: str
    size: int
    mtime: float
    status: str  # ok | unreadable
    error: str | None = None
    time_start: float | None = None  # Unix s
    time_end: float | None = None
    time_source: str = "mtime"  # metadata | time_column | mtime
    version: str = __version__
    rules_hash: str = ""
    actuators: list[ActuatorRecord] = field(default_factory=list)


_ANALYZERS: dict[tuple[str, str], Analyzer] = {}  # per worker process: built once per configuration and rig


def _analyzer(config: ReportConfig, actuator: str | None) -> Analyzer:
    rig = config.rig_for(actuator)
    key = (config.config_hash, rig_hash(rig))
    if key not in _ANALYZERS:
        if len(_ANALYZERS) > 16:
            _ANALYZERS.clear()
        _ANALYZERS[key] = Analyzer(rig, config.rules, config.read_options, config.leak_limit_percent_per_min,
                                   keep_traces=False)
    return _ANALYZERS[key]


def parse_time(text: str) -> tuple[float, bool]:
    """ISO 8601 to Unix seconds; and whether the text named its time zone (else UTC is assumed)."""
    t = dt.datetime.fromisoformat(text.strip())
    aware = t.tzinfo is not None
    if not aware:
        t = t.replace(tzinfo=dt.timezone.utc)
    return t.timestamp(), aware


def log_time(log: Log, mtime: float) -> tuple[float, float, str, list[str]]:
    """When the log was recorded: metadata ``start_time``, else an absolute time column, else the
    file's modification time (taken as the log's end). Returns start, end, source, notes."""
    duration = log.duration_s
    notes = []
    text = log.metadata.get("start_time")
    if text:
        try:
            start, aware = parse_time(text)
            if not aware:
                notes.append(f"start_time {text} has no time zone: read as UTC")
            return start, start + duration, "metadata", notes
        except ValueError:
            notes.append(f"start_time {text!r} is not an ISO 8601 time: ignored")
    t = log.time_s
    if len(t) and float(t[0]) > ABSOLUTE_TIME_MIN_S:
        return float(t[0]), float(t[-1]), "time_column", notes
    return mtime - duration, mtime, "mtime", notes


def _read(job: Job, config: ReportConfig) -> Log:
    from ..io import read_log

    if job.data is None:
        return read_log(job.path, config.read_options)
    # A remote worker: the bytes travel with the task; read them under the file's own name so
    # that the format is recognised and messages name the original file.
    with tempfile.TemporaryDirectory(prefix="pneudiag-") as tmp:
        local = Path(tmp) / Path(job.path).name
        local.write_bytes(job.data)
        try:
            log = read_log(local, config.read_options)
        except PneudiagError as exc:
            raise _renamed(exc, str(local), job.path) from None
        log.source = job.path
        return log


def _renamed(exc: PneudiagError, tmp: str, original: str) -> PneudiagError:
    out = PneudiagError(str(exc).replace(tmp, original))
    out.exit_code = exc.exit_code
    return out


def _reason(exc: BaseException, path: str) -> str:
    if isinstance(exc, OSError):
        return f"cannot read: {exc.strerror or exc}"
    return str(exc).removeprefix(f"{path}: ")


def analyse(job: Job, config: ReportConfig) -> FileRecord:
    """Read one log, diagnose each actuator with its rig, fit its health indicators."""
    rec = FileRecord(job.content_hash, config.config_hash, job.path, job.size, job.mtime, "ok",
                     rules_hash=config.rules_hash)
    try:
        log = _read(job, config)
    except (PneudiagError, OSError) as exc:
        rec.status, rec.error = "unreadable", _reason(exc, job.path)
        return rec
    except Exception as exc:  # a reader bug must not stop the batch; the record says what happened
        rec.status, rec.error = "unreadable", f"internal error while reading: {type(exc).__name__}: {exc}"
        return rec
    rec.time_start, rec.time_end, rec.time_source, time_notes = log_time(log, job.mtime)
    for name, act in log.actuators.items():
        rig = config.rig_for(name)
        ar = ActuatorRecord(name, rig.name, rig_hash(rig), "error", notes=list(time_notes))
        rec.actuators.append(ar)
        try:
            analyzer = _analyzer(config, name)
            one = Log(log.source, log.time_s, {name: act}, log.metadata, log.gaps, log.notes)
            results = list(analyzer.analyze_log(one, job.path))
            res = results[0]
            ar.verdict, ar.error, ar.mode = res.status, res.error, res.mode
            ar.faults = [f.to_json() for f in res.faults] if res.status == "faulty" else []
            ar.notes += res.notes
            if res.mode == "leak_test":
                ms = leak_test_measurements(res.leak_tests)
            elif act.n_samples >= 20:
                ms, notes = fit_indicators(analyzer.diagnoser, act, log.valve_null_v, config.indicator_window_s)
                ar.notes += notes
            else:
                ms = []
            ar.indicators = [(m.indicator, float(m.value), float(m.std), bool(m.confounded)) for m in ms
                             if math.isfinite(m.value)]
        except PneudiagError as exc:
            ar.verdict, ar.error = "error", str(exc)
        except (FloatingPointError, np.linalg.LinAlgError, ValueError) as exc:
            ar.verdict, ar.error = "error", f"analysis failed: {type(exc).__name__}: {exc}"
        except Exception as exc:  # an engine bug on one actuator: recorded, the batch goes on
            ar.verdict, ar.error = "error", f"internal error: {type(exc).__name__}: {exc}"
    if not rec.actuators:
        rec.status, rec.error = "unreadable", "no actuator in the log"
    return rec


def warm_up() -> str:
    """Compile (or load from numba's cache) every kernel a task runs, on a short simulated log.

    Run once in the report process before any worker starts, so that workers load compiled
    code from the cache instead of all compiling at once; then once per worker."""
    from ..engine.rules import load_rules
    from ..model.params import Rig
    from ..sim.simulate import SimConfig, simulate

    rig = Rig()
    log, _ = simulate(rig, SimConfig(profile="track", duration_s=4.0, seed=1))
    analyzer = Analyzer(rig, load_rules(None), keep_traces=False)
    act = next(iter(log.actuators.values()))
    list(analyzer.analyze_log(log, "<warm-up>"))
    fit_indicators(analyzer.diagnoser, act, log.valve_null_v, 3.0)
    return os.environ.get("NUMBA_CACHE_DIR", "")
