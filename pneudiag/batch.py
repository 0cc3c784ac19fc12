"""`pneudiag analyze` over many files on several processes.

The filter over one log is sequential (each sample's prior comes from the last), so a single
log runs on one core; several logs run side by side. The calling process analyses files from
the start, and ``processes - 1`` worker processes join in as soon as they have started (a
spawned interpreter importing numpy, scipy, numba and the engine takes ~2-3 s, on a core that
is otherwise idle): each takes the next file when it is free. So a batch is never held up by
a worker's start-up, and results come back in the files' order, so the report is the same
whatever the number of processes.

A worker that dies (a crash below Python) costs only the file it held: that file gets an
error entry and the calling process goes on with the rest.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import queue
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from .analysis import Analyzer
from .engine.result import ActuatorResult, error_result

# Below this many bytes of logs in all, a worker would rarely be up before the calling process
# has finished (~3 s of start-up against ~0.3-0.5 M samples/s, ~20 MB of CSV a second).
PARALLEL_MIN_BYTES = 4 << 20
_WORKER_ENV = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def available_cores() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def worth_processes(files: list[Path], jobs: int | None) -> int:
    """How many processes to use: ``jobs`` if given (>= 1), else as many as there are cores
    (at most one per file) once the batch is large enough for a worker to be up in time."""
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


def _worker_main(settings: AnalyzerSettings, me: int, tasks, results) -> None:
    """Worker ``me``: say it is ready, then analyse the (index, path) tasks of its own queue until told to stop."""
    for k, v in _WORKER_ENV.items():
        os.environ.setdefault(k, v)
    analyzer = settings.build()
    results.put(("ready", me, None))
    while True:
        task = tasks.get()
        if task is None:
            return
        i, path = task
        try:
            out = analyzer.analyze_file(Path(path))
        except BaseException as exc:  # analyze_file catches the log's own errors; this is the worker's
            out = [error_result(path, f"worker failed: {type(exc).__name__}: {exc}")]
        results.put(("done", me, (i, out)))


class _Shared:
    """The files not yet taken and the results, shared by the calling process's loop and the
    thread that feeds the workers."""

    def __init__(self, files: list[Path], on_file_done):
        self.files, self.on_file_done = files, on_file_done
        self.lock = threading.Lock()
        self.next = 0
        self.results: dict[int, list[ActuatorResult]] = {}
        self.held: dict[int, int] = {}  # worker -> index of the file it is analysing
        self.all_done = threading.Event()

    def take(self) -> int | None:
        with self.lock:
            if self.next >= len(self.files):
                return None
            self.next += 1
            return self.next - 1

    def store(self, i: int, out: list[ActuatorResult]) -> None:
        with self.lock:
            self.results[i] = out
            finished = len(self.results) == len(self.files)
        if self.on_file_done:
            self.on_file_done(self.files[i])
        if finished:
            self.all_done.set()


def analyze_files(files: list[Path], settings: AnalyzerSettings, processes: int,
                  on_file_done: Callable[[Path], None] | None = None,
                  progress: Callable[[int, int], None] | None = None, *,
                  calling_process_works: bool = True) -> list[ActuatorResult]:
    """Every file's results, in the files' order, on this process and ``processes - 1`` workers.
    ``progress`` is called inside a large file when this process analyses it. Without
    ``calling_process_works`` this process only takes what the workers leave (all of them gone):
    for tests of the workers' path."""
    shared = _Shared(files, on_file_done)
    workers: list = []
    feeder = None
    if processes > 1 and len(files) > 1:
        ctx = mp.get_context("spawn")  # no inherited threads or locks
        tasks, results = [ctx.Queue() for _ in range(processes - 1)], ctx.Queue()
        workers = [ctx.Process(target=_worker_main, args=(settings, k, tasks[k], results), daemon=True,
                               name="pneudiag-analyze") for k in range(processes - 1)]
        for w in workers:
            w.start()
        feeder = threading.Thread(target=_feed, args=(shared, workers, tasks, results), daemon=True,
                                  name="pneudiag-feed-workers")
        feeder.start()
    try:
        if not calling_process_works and feeder is not None:
            while not shared.all_done.wait(0.2) and feeder.is_alive():
                pass
        analyzer = settings.build()
        while (i := shared.take()) is not None:
            shared.store(i, analyzer.analyze_file(files[i], progress))
        while not shared.all_done.wait(0.5):  # the files the workers hold
            if not feeder.is_alive():  # cannot happen but by a bug: never wait for ever
                break
    finally:
        shared.next = len(files)  # nothing more to hand out, whatever happened here
        for w in workers:  # a worker still starting up is not waited for
            if w.is_alive():
                w.terminate()
        for w in workers:
            w.join(timeout=5)
        if feeder is not None:
            feeder.join(timeout=5)
    return [r for i in range(len(files))
            for r in shared.results.get(i, [error_result(str(files[i]), "not analysed: the batch was interrupted")])]


def _feed(shared: _Shared, workers, tasks, results) -> None:
    """Hand each ready or finished worker the next file; a dead worker's file becomes its error."""
    alive = dict(enumerate(workers))
    while alive and not shared.all_done.is_set():
        try:
            kind, k, payload = results.get(timeout=0.2)
        except queue.Empty:
            for k, w in list(alive.items()):
                if not w.is_alive():
                    del alive[k]
                    i = shared.held.pop(k, None)
                    if i is not None:
                        shared.store(i, [error_result(str(shared.files[i]),
                                                      "the worker process crashed while analysing this file")])
            continue
        except (EOFError, OSError):  # the queue went away: the batch is ending
            return
        if kind == "done":
            i, out = payload
            shared.held.pop(k, None)
            shared.store(i, out)
        i = shared.take()
        if i is None:
            tasks[k].put(None)
            alive.pop(k, None)
            continue
        shared.held[k] = i
        tasks[k].put((i, str(shared.files[i])))
