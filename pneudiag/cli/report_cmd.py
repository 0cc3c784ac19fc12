"""`pneudiag report`: scheduled fleet health reports with a history, trends and time to alarm."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Optional

import typer

from ..engine.leaktest import DEFAULT_LIMIT
from ..engine.rules import load_rules
from ..errors import UsageError
from .app import app, guarded
from .common import (DECIMAL_OPTION, DELIMITER_OPTION, MAP_OPTION, NO_HEADER_OPTION, THOUSANDS_OPTION, TOLERANCE_OPTION,
                     err_console, read_options, rig_from_option)


def _default_jobs() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:
        return max(1, os.cpu_count() or 1)


def _parse_date(text: str, option: str) -> float:
    from ..fleet.tasks import parse_time

    try:
        return parse_time(text)[0]
    except ValueError:
        raise UsageError(f"{option} {text!r}: not an ISO 8601 date or time (e.g. 2026-12-01 or 2026-12-01T06:00Z)") from None


def _rigs(items: list[str]):
    """--rig FILE (the default rig) and --rig ACTUATOR=FILE (that actuator's rig)."""
    default, per = None, {}
    for item in items or []:
        if "=" in item and not Path(item).exists():
            name, path = item.split("=", 1)
            if not name or not path:
                raise UsageError(f"--rig {item!r}: use FILE or ACTUATOR=FILE")
            if name in per:
                raise UsageError(f"--rig: two rigs for actuator {name}")
            per[name] = rig_from_option(Path(path))
        else:
            if default is not None:
                raise UsageError("--rig FILE given twice: one default rig, others as ACTUATOR=FILE")
            default = rig_from_option(Path(item))
    return default or rig_from_option(None), per


class _Bar:
    """Progress on a terminal; nothing when standard error is not one (cron, systemd)."""

    def __init__(self):
        self.bar = None
        self.task = None

    def __enter__(self):
        if err_console.is_terminal:
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

            self.bar = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                                TextColumn("eta"), TimeRemainingColumn(), console=err_console, transient=True)
            self.bar.__enter__()
        return self

    def __exit__(self, *exc):
        if self.bar is not None:
            self.bar.__exit__(*exc)

    def start(self, total: int) -> None:
        if self.bar is not None and total:
            self.task = self.bar.add_task("analysing", total=total)

    def advance(self, rec) -> None:
        if rec.status != "ok":
            err_console.print(f"pneudiag: {rec.path}: {rec.error}", markup=False, highlight=False, soft_wrap=True)
        if self.bar is not None and self.task is not None:
            self.bar.update(self.task, advance=1, description=f"analysing {Path(rec.path).name}")

    def info(self, message: str) -> None:
        err_console.print(f"pneudiag: {message}", markup=False, highlight=False, soft_wrap=True)


@app.command(
    "report",
    help=(
        "Fleet health report: analyse the new logs under PATH (folders recursively, globs), keep every "
        "result in a history database, fit each actuator's health indicators (leak areas, valve gain and "
        "null, friction, sensor biases) on every log, trend them and forecast when each reaches its alarm "
        "size. Writes health.html, health.md and health.json (pneudiag.health/1) into --out. Logs already "
        "analysed with the same rig, rules and version are skipped, whatever they are called.\n\n"
        "Exit 0: all healthy; 1: an actuator is faulty or forecast to alarm within --horizon; 3: no fault, "
        "but some log could not be analysed. A second run on the same history while one runs says so "
        "and exits 0.\n\n"
        "Examples:\n\n"
        "  pneudiag report /data/rig-logs/ --out /var/lib/pneudiag/report\n\n"
        "  pneudiag report 'logs/**/*.parquet' --rig fitted.toml --rig axis-3=axis3.toml --jobs 4\n\n"
        "  pneudiag report logs/ --scheduler tcp://10.0.0.5:8786\n\n"
        "  pneudiag report --repaired axis-3 --at 2026-12-01 --out /var/lib/pneudiag/report"
    ),
)
@guarded
def report_command(
    paths: Optional[list[str]] = typer.Argument(None, metavar="PATH...", help="Log files, folders or quoted glob patterns."),
    rig: Optional[list[str]] = typer.Option(None, "--rig", help="Rig file for every actuator (FILE) or for one (ACTUATOR=FILE). Repeatable."),
    rules: Optional[Path] = typer.Option(None, "--rules", help="Fault signature rules (TOML). Default: the shipped rules.", dir_okay=False),
    out: Path = typer.Option(Path("pneudiag-report"), "--out", help="Folder for health.html, health.md, health.json.", file_okay=False),
    history: Optional[Path] = typer.Option(None, "--history", help="History database (SQLite). Default: OUT/history.sqlite.", dir_okay=False),
    since: Optional[str] = typer.Option(None, "--since", help="Only logs recorded since DATE (ISO 8601)."),
    jobs: int = typer.Option(_default_jobs(), "--jobs", "-j", help="Local worker processes (default: the CPUs available)."),
    scheduler: Optional[str] = typer.Option(None, "--scheduler", help="Run on a dask.distributed cluster: tcp://HOST:8786."),
    shared_files: bool = typer.Option(False, "--shared-files", help="Dask: workers read the logs by path (a shared file system) instead of receiving their bytes."),
    horizon: float = typer.Option(14.0, "--horizon", help="Exit 1 when an indicator is forecast to reach its alarm size within this many days."),
    limits: Optional[Path] = typer.Option(None, "--limits", help="Alarm sizes: TOML \\[alarm] indicator = size (display unit). Default: the benchmarked nominal fault sizes.", dir_okay=False),
    repaired: Optional[str] = typer.Option(None, "--repaired", metavar="ACTUATOR", help="Record a repair of ACTUATOR (trends restart after it)."),
    at: Optional[str] = typer.Option(None, "--at", help="With --repaired: when (ISO 8601; default now)."),
    note: Optional[str] = typer.Option(None, "--note", help="With --repaired: what was done."),
    window: float = typer.Option(20.0, "--indicator-window", help="Seconds of each log the health indicators are fitted on."),
    leak_limit: float = typer.Option(DEFAULT_LIMIT, "--leak-limit", help="Leak tests: allowed decay in % of the gauge start pressure per minute."),
    no_figures: bool = typer.Option(False, "--no-figures", help="HTML without plots."),
    map_: Optional[list[str]] = MAP_OPTION,
    delimiter: Optional[str] = DELIMITER_OPTION,
    decimal: Optional[str] = DECIMAL_OPTION,
    thousands: Optional[str] = THOUSANDS_OPTION,
    no_header: bool = NO_HEADER_OPTION,
    sample_tolerance: Optional[float] = TOLERANCE_OPTION,
) -> int:
    import datetime as dt

    from ..fleet.config import ReportConfig
    from ..fleet.health import load_alarm_sizes
    from ..fleet.history import History
    from ..fleet.lock import Busy, RunLock
    from ..fleet.render import write_report
    from ..fleet.run import RunOptions, run_report

    if jobs < 1:
        raise UsageError("--jobs must be >= 1")
    if horizon < 0 or window <= 0 or leak_limit <= 0:
        raise UsageError("--horizon must be >= 0, --indicator-window and --leak-limit > 0")
    if at is not None and repaired is None:
        raise UsageError("--at goes with --repaired ACTUATOR")
    if scheduler is not None and not scheduler.startswith(("tcp://", "tls://", "inproc://", "ucx://")):
        raise UsageError(f"--scheduler {scheduler}: give the scheduler's address, e.g. tcp://HOST:8786")
    if not paths and repaired is None:
        raise UsageError("give PATH... (log files, folders or globs), or --repaired ACTUATOR")
    history_path = history or out / "history.sqlite"
    since_t = _parse_date(since, "--since") if since else None
    try:
        with RunLock(history_path), History(history_path) as hist:
            if repaired is not None:
                t = _parse_date(at, "--at") if at else dt.datetime.now(dt.timezone.utc).timestamp()
                hist.add_repair(repaired, t, note)
                err_console.print(f"recorded a repair of {repaired} at {dt.datetime.fromtimestamp(t, dt.timezone.utc):%Y-%m-%d %H:%M} UTC "
                                  f"in {history_path}", markup=False, highlight=False)
                if not paths:
                    return 0
            default_rig, per_rig = _rigs(rig)
            config = ReportConfig(default_rig, per_rig, load_rules(rules),
                                  read_options(map_, delimiter, thousands, no_header, sample_tolerance, decimal),
                                  leak_limit, window)
            options = RunOptions(jobs=jobs, scheduler=scheduler, since=since_t, horizon_days=horizon,
                                 alarm_sizes=load_alarm_sizes(limits), send_data=not shared_files)
            with _Bar() as bar:
                health = run_report(list(paths), hist, config, options, bar)
            for m in health.missing:
                err_console.print(f"pneudiag: {m.path}: {m.reason}", markup=False, highlight=False, soft_wrap=True)
            written, changed = write_report(health, out, figures=not no_figures)
    except Busy as exc:
        err_console.print(f"pneudiag: {exc}; not starting a second one", markup=False, highlight=False, soft_wrap=True)
        return 0
    c, r = health.counts(), health.run
    err_console.print(
        f"{len(health.actuators)} actuator{'s' if len(health.actuators) != 1 else ''}: " + ", ".join(f"{n} {k.replace('_', ' ')}" for k, n in c.items() if n)
        + f"; {r['analysed']} logs analysed, {r['already_analysed']} already in the history; "
        + ("wrote " + ", ".join(str(p) for p in written) if changed else f"nothing new: {out} is up to date"),
        markup=False, highlight=False, soft_wrap=True)
    return health.exit_code()
