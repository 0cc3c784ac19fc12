"""Analyse log files: read, recognise leak tests, diagnose every actuator; never stop on one bad file.

The library side of `pneudiag analyze`; the CLI only loops, shows progress and renders.
"""

from __future__ import annotations

import traceback
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

from .engine.leaktest import DEFAULT_LIMIT, analyse_leak_test, hold_polytropic_index, is_leak_test
from .engine.pipeline import Diagnoser
from .engine.result import ActuatorResult, Finding, error_result
from .engine.rules import Rules
from .errors import LogError, PneudiagError
from .io import ReadOptions, read_log
from .logdata import Log
from .model.params import Rig

LOG_SUFFIXES = (".csv", ".txt", ".tsv", ".parquet", ".pq", ".mat")


def internal_error_result(file: str, actuator: str | None, exc: Exception, debug: bool) -> ActuatorResult:
    """An unexpected exception as one input's error (CONTRACT §4: it never stops the others);
    the traceback is kept in ``details`` only when debugging."""
    res = error_result(file, f"internal error: {type(exc).__name__}: {exc}"
                       + ("" if debug else " (run with --debug for the traceback)"), actuator)
    if debug:
        res.notes.append("traceback:\n" + "".join(traceback.format_exception(exc)))
    return res


def expand_inputs(paths: Iterable[str | Path]) -> list[Path]:
    """Files as given, and the logs inside any folder (recursively, sorted); ground-truth JSON is not a log."""
    out: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            out += sorted(f for f in p.rglob("*") if f.is_file() and f.suffix.lower() in LOG_SUFFIXES)
        else:
            out.append(p)
    return out


@dataclass
class Analyzer:
    rig: Rig
    rules: Rules
    read_options: ReadOptions | None = None
    leak_limit_percent_per_min: float = DEFAULT_LIMIT
    keep_traces: bool = True
    debug: bool = False  # keep the traceback of an internal error in the result (CLI --debug)

    def __post_init__(self):
        self.diagnoser = Diagnoser(self.rig, self.rules, keep_traces=self.keep_traces)

    def analyze_file(self, path: Path, progress: Callable[[int, int], None] | None = None) -> list[ActuatorResult]:
        """Every actuator of one file; a file that cannot be read gives one error result.
        A large CSV or Parquet file is read in chunks (io.stream_read); ``progress(done, total)``
        is then called after each."""
        from .io.stream_read import streamable

        try:
            if streamable(Path(path), self.read_options):
                return self._analyze_chunked(Path(path), progress)
            log = read_log(path, self.read_options)
        except PneudiagError as exc:
            return [error_result(str(path), str(exc).removeprefix(f"{path}: "))]
        except OSError as exc:
            return [error_result(str(path), f"cannot read: {exc.strerror or exc}")]
        except Exception as exc:  # a reader bug must not stop the batch either
            return [internal_error_result(str(path), None, exc, self.debug)]
        return list(self.analyze_log(log, str(path)))

    def _analyze_chunked(self, path: Path, progress) -> list[ActuatorResult]:
        """The streaming engine over the file's chunks: memory bounded whatever the log's length."""
        from .engine.monitor import Monitor
        from .io.stream_read import STREAM_MIN_BYTES, open_chunked

        cl = open_chunked(path, self.read_options)
        null = cl.metadata.get("valve_null_V")
        monitors = {name: Monitor(self.diagnoser, name, channels, file=str(path), metadata=cl.metadata,
                                  null_v=float(null) if null not in (None, "") else None, pipelined=True)
                    for name, channels in cl.actuators.items()}
        failed: dict[str, ActuatorResult] = {}  # an internal error stops that actuator only
        try:
            for t, per, done in cl.chunks():
                for name, mon in monitors.items():
                    if name in failed:
                        continue
                    try:
                        mon.push(t, per.get(name, {}))
                    except Exception as exc:
                        failed[name] = internal_error_result(str(path), name, exc, self.debug)
                        mon.shutdown()
                if progress:
                    progress(done, cl.total_bytes)
        except BaseException:  # a bad chunk: the file's error (analyze_file); no filter thread left behind
            for mon in monitors.values():
                mon.shutdown()
            raise
        out = []
        for name, mon in monitors.items():
            if name in failed:
                out.append(failed[name])
                continue
            try:
                res = mon.close()
            except Exception as exc:
                out.append(internal_error_result(str(path), name, exc, self.debug))
                continue
            if res.samples < 20:
                out.append(error_result(str(path), f"too short to analyse ({res.samples} samples)", name))
                continue
            res.notes += cl.notes + [f"read in chunks (a log over {STREAM_MIN_BYTES >> 20} MiB): not checked for a "
                                     "leak test, and time gaps restart the filter"]
            out.append(res)
        return out

    def analyze_log(self, log: Log, file: str) -> Iterator[ActuatorResult]:
        for act in log.actuators.values():
            try:
                yield self._actuator(log, act, file)
            except LogError as exc:
                yield error_result(file, exc.problem if exc.where is None else f"{exc.where}: {exc.problem}", act.name)
            except PneudiagError as exc:
                yield error_result(file, str(exc), act.name)
            except Exception as exc:  # a bug, not bad input: this actuator's error, the others go on
                yield internal_error_result(file, act.name, exc, self.debug)

    def _actuator(self, log: Log, act, file: str) -> ActuatorResult:
        if act.n_samples < 20:
            raise LogError(file, None, f"too short to analyse ({act.n_samples} samples)")
        leak, why = is_leak_test(act, valve_null_v=log.valve_null_v if log.valve_null_v is not None else self.rig.valve.null_V)
        if leak:
            return self._leak_test(log, act, file, why)
        res = self.diagnoser.diagnose_actuator(act, file, log.valve_null_v, log.metadata)
        res.notes += [n for n in log.notes]
        res.notes += [f"gap in {g.channel}: {g.samples} samples missing at {g.start_s:.3f}-{g.end_s:.3f} s (not interpolated)"
                      for g in log.gaps if g.actuator == act.name or g.channel == "time"]
        return res

    def _leak_test(self, log: Log, act, file: str, why: str) -> ActuatorResult:
        tests = analyse_leak_test(act, self.rig, limit_percent_per_min=self.leak_limit_percent_per_min,
                                  polytropic_index=hold_polytropic_index(self.rig), valve_null_v=log.valve_null_v)
        res = ActuatorResult(file=file, actuator=act.name, status="healthy", mode="leak_test",
                             channels=act.channels, duration_s=float(act.time_s[-1] - act.time_s[0]),
                             samples=act.n_samples, metadata=dict(log.metadata), leak_tests=tests,
                             generators=["leak_test"], notes=[f"recognised as a pressure-decay leak test: {why}"] + log.notes)
        for lt in tests:
            if lt.passed:
                continue
            chamber = "chamber_p" if lt.chamber.endswith("p") else "chamber_n"
            evidence = [f"the held pressure fell from {lt.start_pressure_Pa / 1e3:.1f} to {lt.end_pressure_Pa / 1e3:.1f} kPa "
                        f"(abs) in {lt.duration_s:.0f} s: {lt.decay_percent_per_min:.3g} %/min of the gauge pressure, "
                        f"limit {lt.limit_percent_per_min:g} %/min"]
            if lt.leak_area_mm2 is None:
                evidence.append("no chamber volume is known for this log, so the leak is sized as decay rate, not as an orifice")
            res.faults.append(Finding(
                "leakage", chamber, "external", lt.decay_onset_s if lt.decay_onset_s is not None else (lt.start_s or 0.0),
                lt.end_s if lt.end_s is not None else res.duration_s,
                lt.leak_area_mm2, "mm^2" if lt.leak_area_mm2 is not None else None,
                float(max(0.5, min(0.99, lt.fit_r2))) if lt.fit_r2 == lt.fit_r2 else 0.5,
                evidence=evidence + list(lt.notes),
                details={"decay_percent_per_min": lt.decay_percent_per_min,
                         "leak_flow_at_supply_l_per_min": lt.leak_flow_at_supply_l_per_min,
                         "area_per_volume_per_m": lt.area_per_volume_per_m},
            ))
        if res.faults:
            res.status = "faulty"
        return res
