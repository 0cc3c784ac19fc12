"""Where the tasks run: in the report process, in a local process pool, or on a dask cluster.

Every runner yields records as they complete (the caller stores each at once), runs the same
task function (:func:`pneudiag.fleet.tasks.analyse`) and warms numba's cache first, so that
workers load compiled kernels instead of all compiling them at once.
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing as mp
import os
from collections.abc import Callable, Iterator

from ..errors import UsageError
from .config import ReportConfig
from .tasks import FileRecord, Job, analyse, warm_up

_WORKER_ENV = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def _failed(job: Job, config: ReportConfig, why: str) -> FileRecord:
    return FileRecord(job.content_hash, config.config_hash, job.path, job.size, job.mtime, "unreadable", why,
                      rules_hash=config.rules_hash)


def run_inline(jobs: list[Job], config: ReportConfig) -> Iterator[FileRecord]:
    for job in jobs:
        yield analyse(job, config)


def _pool_init() -> None:
    for k, v in _WORKER_ENV.items():
        os.environ.setdefault(k, v)


def run_pool(jobs: list[Job], config: ReportConfig, n: int) -> Iterator[FileRecord]:
    """A local pool of ``n`` processes (spawned: no inherited threads or locks).

    A log that kills its worker process (a crash below Python) breaks the whole pool: the logs
    not yet finished then go to a new pool, and after a second break each goes to a pool of
    its own, so that only the log that crashes is listed as failed and the rest go on."""
    warm_up()
    ctx = mp.get_context("spawn")
    remaining = list(jobs)
    for attempt in range(2):
        done: set[str] = set()
        try:
            yield from _pool_pass(remaining, config, n, ctx, done)
            return
        except cf.process.BrokenProcessPool:
            remaining = [j for j in remaining if j.content_hash not in done]
    for job in remaining:  # one process per log: a crash takes only its own log
        try:
            yield from _pool_pass([job], config, 1, ctx, set())
        except cf.process.BrokenProcessPool:
            yield _failed(job, config, "the worker process crashed while analysing this log")


def _pool_pass(jobs: list[Job], config: ReportConfig, n: int, ctx, done: set[str]) -> Iterator[FileRecord]:
    with cf.ProcessPoolExecutor(max_workers=n, mp_context=ctx, initializer=_pool_init) as pool:
        futures = {pool.submit(analyse, job, config): job for job in jobs}
        try:
            for fut in cf.as_completed(futures):
                job = futures[fut]
                try:
                    rec = fut.result()
                except cf.process.BrokenProcessPool:
                    raise
                except Exception as exc:  # the task itself never raises: pickling, or the worker's environment
                    rec = _failed(job, config, f"worker failed: {type(exc).__name__}: {exc}")
                done.add(job.content_hash)
                yield rec
        except BaseException:
            for f in futures:
                f.cancel()
            raise


def _worker_warm_up() -> str:
    for k, v in _WORKER_ENV.items():
        os.environ.setdefault(k, v)
    return warm_up()


def _read_bytes(path: str) -> bytes:
    with open(path, "rb") as fh:
        return fh.read()


def run_dask(jobs: list[Job], config: ReportConfig, address: str, *, send_data: bool = True, retries: int = 2,
             in_flight_per_worker: int = 2, on_info: Callable[[str], None] | None = None) -> Iterator[FileRecord]:
    """The same task on a dask.distributed cluster at ``address`` (``tcp://HOST:8786``).

    Tasks are keyed by content hash and configuration (a log already being analysed is not
    submitted twice); a task on a worker that is lost is retried (``retries``) on another; at
    most ``in_flight_per_worker`` tasks per worker are outstanding, so the logs' bytes (sent
    with the task unless ``send_data`` is False, for workers that do not share the files)
    do not all sit in memory at once."""
    try:
        from distributed import Client, as_completed
    except ImportError:
        raise UsageError("--scheduler needs dask.distributed: pip install 'pneudiag[dask]'") from None
    try:
        client = Client(address, timeout="10s", set_as_default=False)
    except (OSError, TimeoutError) as exc:
        raise UsageError(f"--scheduler {address}: cannot connect ({exc})") from None
    try:
        info = client.scheduler_info()
        workers = info.get("workers", {})
        if not workers:
            client.wait_for_workers(1, timeout=30)
            workers = client.scheduler_info().get("workers", {})
        threaded = [w for w, d in workers.items() if d.get("nthreads", 1) > 1]
        if threaded and on_info:
            on_info(f"{len(threaded)} worker(s) run more than one thread: start them with --nthreads 1 "
                    "(the engine's kernels hold the interpreter; threads only contend)")
        warm_up()  # here first: on a shared cache folder the workers then only load
        client.run(_worker_warm_up)
        n_workers = max(1, len(workers))
        cfg_future = client.scatter(config, broadcast=True, hash=False)
        pending = iter(jobs)
        by_future = {}
        started = []

        def submit_next() -> bool:
            """Submit the next log that can be read; False when none is left."""
            for job in pending:
                if send_data:
                    try:
                        job = Job(job.path, job.content_hash, job.size, job.mtime, _read_bytes(job.path))
                    except OSError as exc:
                        failed.append(_failed(job, config, f"cannot read: {exc.strerror or exc}"))
                        continue
                fut = client.submit(analyse, job, cfg_future, retries=retries, pure=False,
                                    key=f"pneudiag-analyse-{job.content_hash}-{config.config_hash}")
                by_future[fut.key] = job
                started.append(fut)
                return True
            return False

        failed: list[FileRecord] = []
        for _ in range(in_flight_per_worker * n_workers):
            if not submit_next():
                break
        while failed:
            yield failed.pop()
        if not started:
            return
        seq = as_completed(started, loop=client.loop)
        started.clear()
        for fut in seq:
            job = by_future.pop(fut.key)
            try:
                rec = fut.result()
            except Exception as exc:  # retries exhausted: the worker kept dying on this log
                rec = _failed(job, config, f"worker failed: {type(exc).__name__}: {exc}")
            fut.release()
            yield rec
            if submit_next():
                seq.add(started.pop())
            while failed:
                yield failed.pop()
    finally:
        client.close()
