"""One fleet report run: find the logs, analyse the new ones, store each result as it comes,
then build the fleet's health from the whole history."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

from .config import ReportConfig
from .discover import Missing, content_hash, find_logs
from .health import FleetHealth, build
from .history import History
from .runners import run_dask, run_inline, run_pool
from .tasks import FileRecord, Job


@dataclass
class RunOptions:
    jobs: int = 1
    scheduler: str | None = None
    since: float | None = None
    horizon_days: float = 14.0
    alarm_sizes: dict[str, float] = field(default_factory=dict)
    send_data: bool = True  # dask: send each log's bytes with its task (no shared file system needed)


class Progress:
    """What a run reports while it works; the CLI draws a bar from it, tests ignore it."""

    def start(self, total: int) -> None: ...

    def advance(self, rec: FileRecord) -> None: ...

    def info(self, message: str) -> None: ...


def plan(paths: list[str], history: History, config: ReportConfig, since: float | None):
    """Jobs for the logs not yet analysed with this configuration; and what the run found."""
    found, missing = find_logs(paths)
    skipped_old = 0
    if since is not None:
        # A log is written after it starts, so one last modified before --since started before it too.
        keep = [f for f in found if f.mtime >= since]
        skipped_old = len(found) - len(keep)
        found = keep
    jobs, new_hashes, seen = [], [], {}
    for f in found:
        h = history.cached_hash(f.path, f.size, f.mtime_ns)
        if h is None:
            try:
                h = content_hash(f.path)
            except OSError as exc:
                missing.append(Missing(f.path, f"cannot read: {exc.strerror or exc}"))
                continue
            new_hashes.append((f.path, f.size, f.mtime_ns, h))
        if h in seen:
            continue  # the same content under another name: analysed once
        seen[h] = f.path
        jobs.append(Job(f.path, h, f.size, f.mtime))
    if new_hashes:
        history.remember_hashes(new_hashes)
    history.rename(seen)
    known = history.known(config.config_hash)
    todo = [j for j in jobs if j.content_hash not in known]
    stats = {"found": len(found) + skipped_old, "distinct": len(jobs), "already_analysed": len(jobs) - len(todo),
             "skipped_before_since": skipped_old, "to_analyse": len(todo)}
    return todo, set(seen), missing, stats


def run_report(paths: list[str], history: History, config: ReportConfig, options: RunOptions,
               progress: Progress | None = None) -> FleetHealth:
    progress = progress or Progress()
    t0 = time.perf_counter()
    todo, seen, missing, stats = plan(paths, history, config, options.since)
    progress.start(len(todo))
    if options.scheduler:
        records = run_dask(todo, config, options.scheduler, send_data=options.send_data, on_info=progress.info)
    elif options.jobs > 1 and len(todo) > 1:
        records = run_pool(todo, config, min(options.jobs, len(todo)))
    else:
        records = run_inline(todo, config)
    analysed = errors = 0
    for rec in records:
        history.store(rec)  # at once: an interrupted run keeps what it finished
        analysed += 1
        errors += rec.status != "ok" or any(a.verdict == "error" for a in rec.actuators)
        progress.advance(rec)
    stats.update(analysed=analysed, analysis_s=round(time.perf_counter() - t0, 3),
                 runner=("dask " + options.scheduler) if options.scheduler else
                 f"local, {options.jobs} process{'es' if options.jobs > 1 else ''}")
    health = build(history, config, alarm_sizes=options.alarm_sizes, horizon_days=options.horizon_days,
                   since=options.since, seen_hashes=seen)
    health.missing = missing
    health.run = stats
    return health
