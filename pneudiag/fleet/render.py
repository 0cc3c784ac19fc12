"""A fleet's health as files: ``health.html`` (self-contained: inline CSS, figures as base64
PNG), ``health.md`` and ``health.json`` (``pneudiag.health/1``), each written atomically."""

from __future__ import annotations

import base64
import hashlib
import json
from collections import Counter
from html import escape
from pathlib import Path

from .. import __version__, atomic
from ..engine.result import Alternative, Finding
from ..report import json_safe
from ..report.html import _CSS, _fault
from .health import CONDITION_TEXT, ActuatorHealth, FleetHealth, LogEntry, fmt_duration, iso

CONDITION_CLASS = {"faulty": "faulty", "alarm_forecast": "faulty", "error": "error", "trend": "error",
                   "healthy": "healthy"}
TIME_SOURCE_TEXT = {"metadata": "the log's start_time", "time_column": "its absolute time column",
                    "mtime": "the file's modification time"}


def esc(s) -> str:
    return escape(str(s), quote=True)


def finding_from_json(d: dict) -> Finding:
    return Finding(d["class"], d["component"], d["kind"], d.get("onset_s") or float("nan"),
                   d.get("detected_s") or float("nan"), d.get("magnitude"), d.get("unit"), d.get("confidence") or 0.0,
                   [Alternative(a["class"], a["component"], a["kind"], a["confidence"]) for a in d.get("alternatives", [])],
                   list(d.get("evidence", [])), dict(d.get("details", {})), list(d.get("residuals", [])))


def _when(t: float | None) -> str:
    s = iso(t)
    return s.replace("T", " ").replace("Z", " UTC") if s else "—"


def _fault_label(f: dict) -> str:
    size = f.get("magnitude")
    unit = f.get("unit") or ""
    return f"{f['class']}/{f['component']}/{f['kind']}" + (f" ({size:.3g} {unit})" if isinstance(size, (int, float)) else "")


def _forecast_text(a: ActuatorHealth) -> str | None:
    forecast = [ih for ih in a.indicators if ih.forecast_s is not None]
    if not forecast:
        return None
    ih = min(forecast, key=lambda i: i.forecast_s)
    t = ih.tta
    if t.already:
        return f"{ih.indicator.label} at its alarm size now"
    return f"{ih.indicator.label} reaches its alarm size in ≈ {fmt_duration(t.median_s, t.low_s, t.high_s)}"


def _headline(a: ActuatorHealth) -> str:
    """The line that says why the actuator is where it is in the list."""
    latest = a.latest
    forecast = _forecast_text(a)
    if a.condition == "faulty":
        return "latest log: " + "; ".join(_fault_label(f) for f in latest.rec.faults) + (f"; {forecast}" if forecast else "")
    if a.condition == "error":
        return f"latest log not analysable: {latest.rec.error}" + (f"; {forecast}" if forecast else "")
    if forecast:
        return forecast
    trends = [ih for ih in a.indicators if ih.trend is not None and ih.trend.significant]
    if trends:
        return f"{len(trends)} significant trend{'s' if len(trends) > 1 else ''}, none heading for an alarm"
    return "no significant trend"


# ------------------------------------------------------------------------------------------ HTML

_FLEET_CSS = """
.cond { display:inline-block; padding: 2px 8px; border-radius: 4px; font-size: 12px; font-weight: 700; }
.cond.faulty, .cond.alarm_forecast { background: var(--bad-bg); color: var(--bad); }
.cond.error, .cond.trend { background: var(--warn-bg); color: var(--warn); }
.cond.healthy { background: var(--ok-bg); color: var(--ok); }
ul.statements { margin: 6px 0; padding-left: 20px; } ul.statements li { margin: 3px 0; }
ul.statements li.sig { font-weight: 600; }
td.when { white-space: nowrap; font-variant-numeric: tabular-nums; }
"""


def _png_tag(png: bytes | None, alt: str, caption: str) -> str:
    if not png:
        return ""
    b64 = base64.b64encode(png).decode()
    return f'<figure><img alt="{esc(alt)}" src="data:image/png;base64,{b64}"><figcaption>{esc(caption)}</figcaption></figure>'


def _cond(c: str) -> str:
    return f'<span class="cond {esc(c)}">{esc(CONDITION_TEXT[c].upper())}</span>'


def _statements(a: ActuatorHealth) -> str:
    items = []
    for ih in sorted(a.indicators, key=lambda i: not (i.trend is not None and i.trend.significant)):
        sig = ih.trend is not None and ih.trend.significant
        excl = int((~ih.in_trend).sum())
        extra = f' <span class="small">({excl} of {len(ih.times)} logs left out)</span>' if excl else ""
        items.append(f'<li class="{"sig" if sig else ""}">{esc(ih.statement)}{extra}</li>')
    return '<ul class="statements">' + "".join(items) + "</ul>" if items else '<p class="small">no health indicators</p>'


def _logs_table(entries: list[LogEntry], title: str) -> str:
    rows = []
    for e in entries:
        what = (esc(e.rec.error) if e.rec.verdict == "error" else
                "; ".join(esc(_fault_label(f)) for f in e.rec.faults) or "—")
        rows.append(f'<tr><td class="when">{esc(_when(e.time))}</td><td class="file">{esc(e.log.file)}</td>'
                    f'<td><span class="badge {esc(e.rec.verdict)}">{esc(e.rec.verdict.upper())}</span></td><td>{what}</td></tr>')
    return (f"<h3>{esc(title)}</h3><table><thead><tr><th>time</th><th>file</th><th>verdict</th><th>what</th></tr></thead>"
            "<tbody>" + "".join(rows) + "</tbody></table>")


def _actuator_html(i: int, a: ActuatorHealth, horizon_days: float, figures: bool) -> str:
    if figures:
        from .figures import indicators_figure, timeline_figure  # matplotlib: only when drawing
    latest = a.latest
    out = [f'<section class="result {CONDITION_CLASS[a.condition]}" id="a{i}">',
           f'<h2>{_cond(a.condition)} <span>{esc(a.name)}</span> <span class="act">rig {esc(a.rig_name)} · '
           f'{len(a.entries)} log{"s" if len(a.entries) != 1 else ""}</span></h2>',
           f'<p class="small">{esc(_headline(a))}</p>',
           f'<p class="small">latest log {esc(latest.log.file)} at {esc(_when(latest.time))} '
           f'(from {esc(TIME_SOURCE_TEXT.get(latest.log.time_source, latest.log.time_source))})'
           + (f"; repaired {', '.join(esc(_when(r)) for r in a.repairs)}" if a.repairs else "") + "</p>"]
    if latest.rec.verdict == "faulty":
        out.append("<h3>faults in the latest log</h3>")
        out += [_fault(k + 1, finding_from_json(f)) for k, f in enumerate(latest.rec.faults)]
    elif latest.rec.verdict == "error":
        out.append(f'<div class="errbox">{esc(latest.rec.error)}</div>')
    if figures:
        out.append(_png_tag(timeline_figure(a, horizon_days), f"health timeline of {a.name}",
                            "Health timeline: each log's verdict at its time; dashed lines are repairs; "
                            f"the shaded end is the next {horizon_days:g} days."))
    out.append("<h3>health indicators</h3>")
    out.append(_statements(a))
    if figures:
        out.append(_png_tag(indicators_figure(a, horizon_days), f"health indicators of {a.name}",
                            "Each indicator per log with its 1σ uncertainty; the weighted least-squares trend since the "
                            "last repair; where the trend is significant, its forecast with a 90 % band, the alarm size "
                            "(dashed red) and the time-to-alarm interval (shaded red, dotted: median)."))
    faulty = [e for e in a.entries if e.rec.verdict == "faulty"]
    if faulty and faulty != [latest]:
        out.append(_logs_table(faulty[::-1][:20], f"logs with faults ({len(faulty)}, latest first)"))
    errors = [e for e in a.entries if e.rec.verdict == "error"]
    if errors:
        out.append(_logs_table(errors[::-1], f"logs that could not be analysed ({len(errors)})"))
    out.append("</section>")
    return "".join(out)


def render_html(h: FleetHealth, *, figures: bool = True, title: str = "pneudiag fleet health") -> str:
    counts = h.counts()
    nlogs = sum(len(a.entries) for a in h.actuators)
    rows = []
    for i, a in enumerate(h.actuators):
        rows.append(f'<tr><td><a href="#a{i}">{esc(a.name)}</a></td><td>{_cond(a.condition)}</td>'
                    f'<td class="when">{esc(_when(a.latest.time))}</td><td>{esc(_headline(a))}</td>'
                    f'<td class="num">{len(a.entries)}</td></tr>')
    sources = Counter(e.log.time_source for a in h.actuators for e in a.entries)
    unreadable = [(l.file, l.error) for l in h.unreadable] + [(m.path, m.reason) for m in h.missing]
    body = [f"<h1>{esc(title)}</h1>",
            f'<p class="sub">{len(h.actuators)} actuator{"s" if len(h.actuators) != 1 else ""} · {nlogs} logs · '
            f"generated {esc(_when(h.generated))} · alarm horizon {h.horizon_days:g} days"
            + (f" · logs since {esc(_when(h.since))}" if h.since is not None else "") + "</p>",
            '<div class="counts">' + "".join(f'<span class="count">{_cond(c)} {n}</span>' for c, n in counts.items() if n)
            + "</div>",
            '<table class="overview"><thead><tr><th>actuator</th><th>condition</th><th>latest log</th><th>why</th>'
            '<th class="num">logs</th></tr></thead><tbody>' + "".join(rows) + "</tbody></table>"]
    if unreadable:
        body.append(f'<section class="result error"><h2>{_cond("error")} logs that could not be read ({len(unreadable)})</h2>'
                    "<table><thead><tr><th>file</th><th>reason</th></tr></thead><tbody>"
                    + "".join(f'<tr><td class="file">{esc(f)}</td><td>{esc(r)}</td></tr>' for f, r in unreadable)
                    + "</tbody></table></section>")
    body += [_actuator_html(i, a, h.horizon_days, figures) for i, a in enumerate(h.actuators)]
    run = h.run
    body.append("<footer>" + esc(
        f"pneudiag {__version__} · this run: {run.get('found', 0)} files found, {run.get('analysed', 0)} analysed, "
        f"{run.get('already_analysed', 0)} already in the history ({run.get('runner', '')}, {run.get('analysis_s', 0)} s) · "
        "log times from " + ", ".join(f"{TIME_SOURCE_TEXT.get(k, k)} ({n})" for k, n in sources.items())
        + f" · configuration {h.config.config_hash}") + "</footer>")
    return (f'<!DOCTYPE html><html lang="en"><head><meta charset="utf-8"><meta name="viewport" '
            f'content="width=device-width, initial-scale=1"><title>{esc(title)}</title>'
            f"<style>{_CSS}{_FLEET_CSS}</style></head><body><main>" + "".join(body) + "</main></body></html>\n")


# -------------------------------------------------------------------------------------- Markdown

def _md(s) -> str:
    return str(s).replace("|", "\\|").replace("\n", " ")


def render_markdown(h: FleetHealth) -> str:
    counts = h.counts()
    out = ["# pneudiag fleet health", "",
           f"Generated {_when(h.generated)} · {len(h.actuators)} actuators · alarm horizon {h.horizon_days:g} days · "
           + ", ".join(f"{CONDITION_TEXT[c]}: {n}" for c, n in counts.items() if n), "",
           "| actuator | condition | latest log | why | logs |", "|---|---|---|---|---:|"]
    for a in h.actuators:
        out.append(f"| {_md(a.name)} | **{CONDITION_TEXT[a.condition]}** | {_when(a.latest.time)} | {_md(_headline(a))} | {len(a.entries)} |")
    unreadable = [(l.file, l.error) for l in h.unreadable] + [(m.path, m.reason) for m in h.missing]
    if unreadable:
        out += ["", f"## Logs that could not be read ({len(unreadable)})", ""]
        out += [f"- `{_md(f)}`: {_md(r)}" for f, r in unreadable]
    for a in h.actuators:
        out += ["", f"## {a.name} — {CONDITION_TEXT[a.condition]}", "",
                f"Rig {a.rig_name}; {len(a.entries)} logs; latest `{a.latest.log.file}` at {_when(a.latest.time)}"
                + (f"; repaired {', '.join(_when(r) for r in a.repairs)}" if a.repairs else "") + ".", ""]
        if a.latest.rec.verdict == "faulty":
            for f in a.latest.rec.faults:
                out.append(f"- **{_fault_label(f)}**, confidence {100 * (f.get('confidence') or 0):.0f} %")
                out += [f"  - {_md(e)}" for e in f.get("evidence", [])]
            out.append("")
        elif a.latest.rec.verdict == "error":
            out += [f"Latest log not analysable: {_md(a.latest.rec.error)}", ""]
        out += [f"- {_md(ih.statement)}" for ih in a.indicators]
        errors = [e for e in a.entries if e.rec.verdict == "error"]
        if errors:
            out += ["", "Logs that could not be analysed:", ""]
            out += [f"- `{_md(e.log.file)}` ({_when(e.time)}): {_md(e.rec.error)}" for e in errors]
    run = h.run
    out += ["", f"_pneudiag {__version__}; this run found {run.get('found', 0)} files, analysed {run.get('analysed', 0)}, "
                f"{run.get('already_analysed', 0)} already in the history._", ""]
    return "\n".join(out)


def render_json(h: FleetHealth, doc: dict | None = None) -> str:
    return json.dumps(json_safe(doc if doc is not None else h.to_json()), indent=2, allow_nan=False) + "\n"


def content_state(doc: dict) -> str:
    """A hash of what the report says, leaving out when it was made and what this run did."""
    same = {k: v for k, v in doc.items() if k not in ("generated", "run", "state")}
    return hashlib.sha256(json.dumps(json_safe(same), sort_keys=True).encode()).hexdigest()[:16]


def write_report(h: FleetHealth, out_dir: str | Path, *, figures: bool = True, force: bool = False) -> tuple[list[Path], bool]:
    """health.html, health.md and health.json in ``out_dir``, each atomically.

    When the report in ``out_dir`` already says the same (nothing new in the history, same
    options), the files are left as they are: drawing the figures is most of a rerun's time.
    Returns the paths and whether they were (re)written."""
    out_dir = Path(out_dir)
    doc = h.to_json()
    doc["state"] = content_state(doc)
    paths = [out_dir / n for n in ("health.json", "health.md", "health.html")]
    if not force and all(p.exists() for p in paths):
        try:
            old = json.loads(paths[0].read_text(encoding="utf-8"))
            if old.get("state") == doc["state"] and old.get("figures", True) == figures:
                return paths, False
        except (OSError, ValueError):
            pass
    doc["figures"] = figures
    atomic.write_text(paths[1], render_markdown(h))
    atomic.write_text(paths[2], render_html(h, figures=figures))
    atomic.write_text(paths[0], render_json(h, doc))  # last: its state vouches for the other two
    return paths, True
