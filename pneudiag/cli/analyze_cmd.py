"""`pneudiag analyze`: detect, isolate and size faults in log files; `pneudiag rules check`."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Optional

import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from .. import atomic
from ..analysis import expand_inputs
from ..batch import AnalyzerSettings, analyze_files, worth_processes
from ..engine.leaktest import DEFAULT_LIMIT
from ..engine.rules import load_rules
from ..errors import EXIT_FAULT, EXIT_INPUT_ERROR, EXIT_OK, UsageError
from ..report import render_html, render_json, render_markdown, render_text
from .app import app, guarded, state
from .common import (DECIMAL_OPTION, DELIMITER_OPTION, MAP_OPTION, NO_HEADER_OPTION, RIG_OPTION, THOUSANDS_OPTION,
                     TOLERANCE_OPTION, console, err_console, read_options, rig_from_option)

FORMATS = ("text", "json", "md", "html")


def exit_code(results) -> int:
    """CONTRACT §4: 1 if any fault, else 3 if any input could not be analysed, else 0."""
    if any(r.status == "faulty" for r in results):
        return EXIT_FAULT
    if any(r.status == "error" for r in results):
        return EXIT_INPUT_ERROR
    return EXIT_OK


@app.command(
    "analyze",
    help=(
        "Detect, isolate and size sensor, valve and leakage faults in logs. Folders are searched "
        "for .csv, .parquet and .mat logs. A file that cannot be read gets an error entry; the "
        "others are analysed. Exit 0: no fault; 1: faults found; 3: no fault, but some input could "
        "not be analysed.\n\n"
        "Examples:\n\n"
        "  pneudiag analyze sample_logs/\n\n"
        "  pneudiag analyze run1.csv run2.parquet --rig myrig.toml --format json --out report.json\n\n"
        "  pneudiag analyze logs/ --format html --out health.html\n\n"
        "  pneudiag analyze logs/ --jobs 2\n\n"
        "  pneudiag analyze data.mat --map time=t:s --map position=desl:mm --map pressure_p=press:bar"
    ),
)
@guarded
def analyze_command(
    logs: list[Path] = typer.Argument(..., metavar="LOG...", help="Log files or folders."),
    rig: Optional[Path] = RIG_OPTION,
    rules: Optional[Path] = typer.Option(None, "--rules", help="Fault signature rules (TOML). Default: the shipped rules.",
                                         dir_okay=False),
    fmt: str = typer.Option("text", "--format", help="text, json, md or html."),
    out: Optional[Path] = typer.Option(None, "--out", help="Write the report here (atomically) instead of standard output.",
                                       dir_okay=False),
    leak_limit: float = typer.Option(DEFAULT_LIMIT, "--leak-limit",
                                     help="Leak tests: allowed decay in % of the gauge start pressure per minute."),
    no_figures: bool = typer.Option(False, "--no-figures", help="HTML: leave out the plots (faster for many files)."),
    map_: Optional[list[str]] = MAP_OPTION,
    delimiter: Optional[str] = DELIMITER_OPTION,
    decimal: Optional[str] = DECIMAL_OPTION,
    thousands: Optional[str] = THOUSANDS_OPTION,
    no_header: bool = NO_HEADER_OPTION,
    sample_tolerance: Optional[float] = TOLERANCE_OPTION,
    jobs: Optional[int] = typer.Option(None, "--jobs", "-j", min=1,
                                       help="Processes for several files (one log runs on one core; this process works "
                                            "too, the others join as they start). Default: one per core once the logs "
                                            "total 4 MiB or more, else this process alone."),
) -> int:
    if fmt not in FORMATS:
        raise UsageError(f"--format {fmt}: use one of {', '.join(FORMATS)}")
    if leak_limit <= 0:
        raise UsageError("--leak-limit must be > 0")
    the_rig = rig_from_option(rig)
    the_rules = load_rules(rules)
    files = expand_inputs(logs)
    if not files:
        raise UsageError("no log files found in " + ", ".join(map(str, logs)))
    settings = AnalyzerSettings(the_rig, the_rules,
                                read_options(map_, delimiter, thousands, no_header, sample_tolerance, decimal),
                                leak_limit, keep_traces=(fmt == "html" and not no_figures), debug=state.debug)
    processes = worth_processes(files, jobs)
    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                  console=err_console, transient=True, disable=not err_console.is_terminal) as bar:
        label = "analysing" if processes == 1 else f"analysing on {processes} processes"
        task = bar.add_task(label, total=len(files), visible=len(files) > 1)
        inside = bar.add_task("", total=1, visible=False)  # a large file read in chunks: its own bar

        def progress(done: int, total: int) -> None:
            bar.update(inside, completed=done, total=total, visible=True)

        def file_done(path: Path) -> None:
            bar.update(inside, visible=False)
            bar.update(task, description=f"{label}: {path.name} done")
            bar.advance(task)

        results = analyze_files(files, settings, processes, file_done, progress)
    for r in results:
        if r.status == "error":
            err_console.print(f"pneudiag: {r.file}: {r.error}", markup=False, highlight=False, soft_wrap=True)
            for note in r.notes:
                if note.startswith("traceback:"):
                    err_console.print(note, markup=False, highlight=False, soft_wrap=True)
    if fmt == "text":
        if out:
            from io import StringIO

            from rich.console import Console

            buf = StringIO()
            render_text(results, Console(file=buf, force_terminal=False, width=100), rig_name=the_rig.name)
            atomic.write_text(out, buf.getvalue())
        else:
            render_text(results, console, rig_name=the_rig.name)
    else:
        text = {"json": render_json, "md": render_markdown}.get(fmt)
        doc = text(results, rig_name=the_rig.name) if text else render_html(results, rig_name=the_rig.name,
                                                                            figures=not no_figures)
        if out:
            atomic.write_text(out, doc if doc.endswith("\n") else doc + "\n")
        else:
            sys.stdout.write(doc if doc.endswith("\n") else doc + "\n")
    if out:
        err_console.print(f"wrote {out}", markup=False, highlight=False)
    return exit_code(results)


rules_app = typer.Typer(help="Fault signature rules.", no_args_is_help=True)
app.add_typer(rules_app, name="rules")


@rules_app.command("check", help="Validate a rules file and say what is wrong.\n\nExample:\n\n  pneudiag rules check rules/default.toml")
@guarded
def rules_check(path: Path = typer.Argument(..., metavar="FILE", dir_okay=False)) -> int:
    r = load_rules(path)
    console.print(f"{path}: ok — {len(r.faults)} faults, {len(r.confusable)} confusable groups", markup=False, highlight=False)
    return 0
