"""`pneudiag watch SOURCE`: live diagnosis of one actuator or a six-axis platform.

The source's thread fills a bounded queue (pneudiag.stream.sources); this thread drains it in
micro-batches into one Monitor per actuator (engine.monitor, the engine `analyze` runs), and
prints events (``--format jsonl``) or a live dashboard (on a terminal). The stream ends at the
source's end (standard input closed), after ``--exit-after-idle`` seconds without data, on
Ctrl-C or on SIGTERM (exit 130); the summary and the ``--report`` are written in every case.
"""

from __future__ import annotations

import json
import signal
import sys
from io import StringIO
from pathlib import Path
from typing import Optional

import typer

from .. import atomic
from ..engine.rules import load_rules
from ..errors import EXIT_INTERRUPTED, UsageError
from ..report import json_safe, render_html, render_json, render_markdown, render_text
from .analyze_cmd import exit_code
from .app import app, guarded
from ..stream.runner import Runner
from .common import console, err_console

WATCH_FORMATS = ("text", "jsonl")


def parse_rigs(items: Optional[list[str]]):
    """``--rig a.toml`` (every actuator) and ``--rig axis-1=a1.toml`` (one), repeatable."""
    from ..rigfile import load_rig

    rigs = {}
    for item in items or []:
        name, sep, path = item.partition("=")
        if not sep:
            name, path = None, item
        elif not name or not path:
            raise UsageError(f"--rig {item}: use PATH or ACTUATOR=PATH")
        if name in rigs:
            raise UsageError(f"--rig given twice for {name or 'all actuators'}")
        rigs[name] = load_rig(Path(path))
    if None not in rigs:
        rigs[None] = load_rig(None)
    return rigs


def write_report(path: Path, results, rig_name: str | None) -> None:
    """The analyze-style report of everything seen, its format from the suffix, written atomically."""
    suffix = path.suffix.lower()
    if suffix == ".json":
        doc = render_json(results, rig_name=rig_name)
    elif suffix in (".md", ".markdown"):
        doc = render_markdown(results, rig_name=rig_name)
    elif suffix in (".html", ".htm"):
        doc = render_html(results, rig_name=rig_name, figures=False)
    else:
        from rich.console import Console

        buf = StringIO()
        render_text(results, Console(file=buf, force_terminal=False, width=100), rig_name=rig_name)
        doc = buf.getvalue()
    atomic.write_text(path, doc if doc.endswith("\n") else doc + "\n")


class _Terminate(KeyboardInterrupt):
    """SIGTERM, handled as Ctrl-C: the summary and the report are written, exit 130."""


def _on_sigterm(signum, frame):
    raise _Terminate()


@app.command(
    "watch",
    help=(
        "Diagnose a live stream: one actuator or several (a six-axis platform), each against its rig. "
        "SOURCE is - (CSV on standard input, header first; the default), file:PATH (a growing log, "
        "followed through rotation), udp://HOST:PORT (little-endian float64 frames laid out by --frame), "
        "tcp://HOST:PORT (CSV lines; --listen to accept senders), mqtt://HOST:PORT/TOPIC (CSV rows in "
        "--frame order or JSON objects) or opc.tcp://HOST:PORT/NODE,... (array-valued nodes). "
        "Exit 0: no fault; 1: faults; 130: interrupted (Ctrl-C, SIGTERM; report still written).\n\n"
        "Examples:\n\n"
        "  pneudiag simulate -o run.csv && pneudiag watch < run.csv --format jsonl\n\n"
        "  pneudiag watch file:/var/log/rig/axis1.csv --rig rig.toml\n\n"
        "  pneudiag watch udp://127.0.0.1:9000 --frame \"time\\[s],valve_cmd\\[V],position\\[m],pressure_p\\[Pa],"
        "pressure_n\\[Pa],acceleration\\[m/s^2]\"\n\n"
        "  pneudiag watch tcp://127.0.0.1:9100 --listen --report watch.json\n\n"
        "  pneudiag watch mqtt://127.0.0.1:1883/rig/samples --frame \"time\\[s],position\\[m]\" --publish-alarms rig/alarms"
    ),
)
@guarded
def watch_command(
    source: str = typer.Argument("-", metavar="[SOURCE]", help="-, file:PATH, udp://, tcp://, mqtt://, opc.tcp://"),
    rig: Optional[list[str]] = typer.Option(None, "--rig", help="Rig file for every actuator (PATH) or one (ACTUATOR=PATH). Repeatable."),
    rules: Optional[Path] = typer.Option(None, "--rules", help="Fault signature rules (TOML).", dir_okay=False),
    fmt: str = typer.Option("text", "--format", help="text (a live dashboard on a terminal) or jsonl."),
    frame: Optional[str] = typer.Option(None, "--frame", help="Layout of headerless sources: header cells, e.g. "
                                        "\"time\\[s],axis-1.position\\[m],...\"."),
    report: Optional[Path] = typer.Option(None, "--report", help="Write the analyze-style report here at the end "
                                          "(.json, .md, .html, else text), atomically.", dir_okay=False),
    stale_after: float = typer.Option(5.0, "--stale-after", help="Warn when no data came for this many seconds."),
    exit_after_idle: Optional[float] = typer.Option(None, "--exit-after-idle",
                                                    help="End the stream when no data came for this many seconds after the first."),
    bind: Optional[str] = typer.Option(None, "--bind", help="Address listeners bind to (default 127.0.0.1)."),
    listen: bool = typer.Option(False, "--listen", help="tcp://: accept senders instead of connecting to one."),
    qos: int = typer.Option(0, "--qos", help="mqtt://: subscription and alarm QoS, 0 or 1."),
    publish_alarms: Optional[str] = typer.Option(None, "--publish-alarms", help="mqtt://: publish each alarm event to this topic."),
    meta: Optional[list[str]] = typer.Option(None, "--meta", help="Metadata of a headerless source, KEY=VALUE "
                                             "(e.g. valve_null_V=5.0, actuator=axis-1). Repeatable."),
) -> int:
    from ..stream.frames import parse_frame_option
    from ..stream.session import Session
    from ..stream.sources import Sink, open_source, parse_source

    if fmt not in WATCH_FORMATS:
        raise UsageError(f"--format {fmt}: use text or jsonl")
    if qos not in (0, 1):
        raise UsageError("--qos must be 0 or 1")
    if stale_after <= 0:
        raise UsageError("--stale-after must be > 0")
    spec = parse_source(source)
    if publish_alarms and spec.kind != "mqtt":
        raise UsageError("--publish-alarms needs an mqtt:// source (the alarms go back to its broker)")
    if listen and spec.kind != "tcp":
        raise UsageError("--listen is for tcp:// sources")
    metadata = {}
    for item in meta or []:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise UsageError(f"--meta {item}: use KEY=VALUE")
        metadata[key.strip()] = value.strip()
    layout = parse_frame_option(frame, metadata) if frame else None
    rigs = parse_rigs(rig)
    session = Session(rigs, load_rules(rules), source)
    session.warm_up()
    sink = Sink()
    src = open_source(spec, sink, layout, listen=listen, bind=bind, qos=qos)
    runner = _CliRunner(session, sink, src, fmt, stale_after, exit_after_idle, publish_alarms, qos)
    old = signal.signal(signal.SIGTERM, _on_sigterm)
    # Ctrl-C (SIGINT) ends the watch with its summary and report even when the process inherited
    # SIGINT ignored, as a shell without job control starts a background command (`cmd &` in a
    # script, nohup): Python then installs no KeyboardInterrupt handler of its own.
    old_int = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        interrupted = runner.run()
    finally:
        signal.signal(signal.SIGTERM, old)
        signal.signal(signal.SIGINT, old_int)
    results, rig_name = runner.results, (rigs[None].name if len(rigs) == 1 else None)
    if report:
        write_report(report, results, rig_name)
        err_console.print(f"wrote {report}", markup=False, highlight=False)
    if runner.end_error:
        err_console.print(f"pneudiag: error: {runner.end_error}", markup=False, highlight=False, soft_wrap=True)
        if not session.count.rows:
            return 3
    return EXIT_INTERRUPTED if interrupted else exit_code(results)


class _CliRunner(Runner):
    """The loop with the command's output: jsonl lines, plain lines, or the live dashboard."""

    def __init__(self, session, sink, src, fmt, stale_after, exit_after_idle, publish_alarms, qos):
        super().__init__(session, sink, src, stale_after, exit_after_idle)
        self.fmt, self.publish_alarms, self.qos = fmt, publish_alarms, qos
        self.notes: list[str] = []
        self.dashboard = None
        self.live = None
        if fmt == "text" and console.is_terminal:
            from rich.live import Live

            from ..stream.dashboard import Dashboard

            self.dashboard = Dashboard(session.source, stale_after)
            self.live = Live(console=console, auto_refresh=False, transient=False)

    def emit(self, ev: dict) -> None:
        if self.publish_alarms and ev["event"] == "alarm":
            self.src.publish(self.publish_alarms, json.dumps(json_safe(ev)), self.qos)
        if self.fmt == "jsonl":
            sys.stdout.write(json.dumps(json_safe(ev)) + "\n")
            sys.stdout.flush()
            return
        line = _event_line(ev)
        if line is None:
            return
        if self.live is not None:
            self.notes.append(line)
        else:
            console.print(line, markup=False, highlight=False, soft_wrap=True)
            console.file.flush()

    def message(self, text: str) -> None:
        if self.live is not None:
            self.notes.append(text)
        else:
            err_console.print(f"pneudiag watch: {text}", markup=False, highlight=False, soft_wrap=True)

    def started(self) -> None:
        if self.live is not None:
            self.live.start()

    def tick(self) -> None:
        if self.live is not None and self.dashboard.due():
            self.live.update(self.dashboard.render(self.session, self.notes), refresh=True)

    def finished(self, results, interrupted: bool) -> None:
        if self.fmt == "jsonl":
            self.emit(self.session.summary(results, interrupted))
        elif self.live is None:
            from ..report.text import summary_line

            console.print(summary_line(results), markup=False, highlight=False)
        if self.live is not None:
            self.live.update(self.dashboard.render(self.session, self.notes), refresh=True)
            self.live.stop()


def _event_line(ev: dict) -> str | None:
    kind = ev["event"]
    if kind == "alarm":
        size = f" {ev['magnitude']:g} {ev['unit'] or ''}".rstrip() if ev.get("magnitude") is not None else ""
        return (f"ALARM {ev['actuator']} t={ev['t']:.3f} s: {ev['class']}/{ev['component']}/{ev['kind']}{size} "
                f"(confidence {ev['confidence']:.2f}, onset {ev['onset_s']:.3f} s)")
    if kind == "mismatch":
        return f"MODEL MISMATCH {ev['actuator']} t={ev['t']:.3f} s: {ev['message']}"
    if kind == "detection":
        return f"detection {ev['actuator']} t={ev['t']:.3f} s on {ev['residual']} ({ev['kind']}); isolating"
    if kind == "gap":
        return f"time gap {ev['actuator']} {ev['from_s']:.3f}-{ev['to_s']:.3f} s: filter restarted"
    return None
