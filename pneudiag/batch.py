"""`pneudiag analyze` over many files on several processes.

The filter over one log is sequential (each sample's prior comes from the last), so a single
log runs on one core; several logs run side by side. Each worker process builds its own
:class:`~pneudiag.analysis.Analyzer` once from the same settings, and the results come back in
the files' order, so the report is the same whatever the number of processes.

A worker process costs its start-up (the interpreter importing numpy, scipy, numba and the
engine, ~2-3 s): for a small batch the files are analysed in the calling process instead
(:func:`worth_processes`).
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing as mp
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from .analysis import Analyzer
from .engine.result import ActuatorResult, error_result

# Below this many bytes of logs in all, a second process does not pay for its start-up: at
# ~0.3-0.5 M samples/s a CSV of 16 MiB (~250 000 samples of five channels) takes about 0.5-1 s.
PARALLEL_MIN_BYTES = 16 << 20
_WORKER_ENV = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def available_cores() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def worth_processes(files: list[Path], jobs: int | None) -> int:
    """How many processes to use: ``jobs`` if given (>= 1), else as many as there are cores
    (at most one per file) once the batch is large enough to pay for their start-up."""
    if jobs:
        return max(1, min(jobs, len(files)))
    if len(files) < 2:
        return 1
    total = 0
    for f in files:
        try:
            total += f.stat().st_size
        except OSError:
            pass
    return min(available_cores(), len(files)) if total >= PARALLEL_MIN_BYTES else 1


@dataclass(frozen=True)
class AnalyzerSettings:
    """What a worker needs to build the same Analyzer as the calling process (all picklable)."""

    rig: object
    rules: object
    read_options: object
    leak_limit: float
    keep_traces: bool
    debug: bool

    def build(self) -> Analyzer:
        return Analyzer(self.rig, self.rules, self.read_options, self.leak_limit, keep_traces=self.keep_traces,
                        debug=self.debug)


_worker_analyzer: Analyzer | None = None


def _worker_init(settings: AnalyzerSettings) -> None:
    global _worker_analyzer
    for k, v in _WORKER_ENV.items():
        os.environ.setdefault(k, v)
    _worker_analyzer = settings.build()


def _worker_analyze(path: str) -> list[ActuatorResult]:
    assert _worker_analyzer is not None
    return _worker_analyzer.analyze_file(Path(path))


def analyze_files(files: list[Path], settings: AnalyzerSettings, processes: int,
                  on_file_done: Callable[[Path], None] | None = None,
                  progress: Callable[[int, int], None] | None = None) -> list[ActuatorResult]:
    """Every file's results, in the files' order. ``processes`` 1 runs in this process (with
    ``progress`` inside a large file); more runs a spawned pool. A file whose worker dies
    (a crash below Python) is that file's error; the others are retried in a fresh pool."""
    if processes <= 1:
        analyzer = settings.build()
        out: list[ActuatorResult] = []
        for path in files:
            out += analyzer.analyze_file(path, progress)
            if on_file_done:
                on_file_done(path)
        return out
    done: dict[int, list[ActuatorResult]] = {}
    pending = list(range(len(files)))
    ctx = mp.get_context("spawn")  # no inherited threads or locks
    for attempt in range(3):
        size = processes if attempt < 2 else 1
        batches = [pending] if size > 1 else [[i] for i in pending]
        for batch in batches:
            try:
                _pool_pass(files, batch, settings, size, ctx, done, on_file_done)
            except cf.process.BrokenProcessPool:
                if attempt == 2:
                    for i in batch:
                        done.setdefault(i, [error_result(str(files[i]), "the worker process crashed while analysing "
                                                                         "this file")])
        pending = [i for i in pending if i not in done]
        if not pending:
            break
    return [r for i in range(len(files)) for r in done.get(i, [])]


def _pool_pass(files, indices, settings, size, ctx, done, on_file_done) -> None:
    with cf.ProcessPoolExecutor(max_workers=size, mp_context=ctx, initializer=_worker_init,
                                initargs=(settings,)) as pool:
        futures = {pool.submit(_worker_analyze, str(files[i])): i for i in indices}
        try:
            for fut in cf.as_completed(futures):
                i = futures[fut]
                try:
                    done[i] = fut.result()
                except cf.process.BrokenProcessPool:
                    raise
                except Exception as exc:  # pickling, or the worker's environment: not the log's fault
                    done[i] = [error_result(str(files[i]), f"worker failed: {type(exc).__name__}: {exc}")]
                if on_file_done:
                    on_file_done(files[i])
        except BaseException:
            for f in futures:
                f.cancel()
            raise
