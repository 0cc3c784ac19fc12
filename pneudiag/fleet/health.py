"""The fleet's health, from its history: per actuator its timeline, indicators, trends and
forecasts; and the ``pneudiag.health/1`` document (docs/health-schema.md) built from it."""

from __future__ import annotations

import datetime as dt
import math
import tomllib
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .. import __version__
from ..errors import UsageError
from .config import ReportConfig
from .history import History, StoredLog
from .indicators import BY_NAME, INDICATORS, Indicator, default_alarm_sizes
from .tasks import ActuatorRecord
from .trends import ALPHA, DAY_S, INTERVAL, MIN_POINTS, WEEK_S, TimeToAlarm, Trend, fit_trend, time_to_alarm

SCHEMA = "pneudiag.health/1"
DEFAULT_HORIZON_DAYS = 14.0

# worst first
CONDITIONS = ("faulty", "alarm_forecast", "error", "trend", "healthy")
CONDITION_TEXT = {
    "faulty": "faulty", "alarm_forecast": "alarm forecast", "error": "not analysable",
    "trend": "trend", "healthy": "healthy",
}


def load_alarm_sizes(path: str | Path | None) -> dict[str, float]:
    """``--limits FILE``: a TOML table ``[alarm]`` of indicator = size in its display unit."""
    if path is None:
        return {}
    try:
        data = tomllib.loads(Path(path).read_text(encoding="utf-8"))
    except OSError as exc:
        raise UsageError(f"{path}: cannot read: {exc.strerror or exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise UsageError(f"{path}: not valid TOML: {exc}") from None
    unknown = set(data) - {"alarm"}
    if unknown:
        raise UsageError(f"{path}: unknown table(s) {', '.join(sorted(unknown))} (only [alarm])")
    out = {}
    for k, v in data.get("alarm", {}).items():
        if k not in BY_NAME:
            raise UsageError(f"{path}: alarm.{k}: unknown indicator (one of {', '.join(BY_NAME)})")
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not v > 0 or not math.isfinite(v):
            raise UsageError(f"{path}: alarm.{k}: must be a number > 0 (in {BY_NAME[k].unit}), not {v!r}")
        out[k] = float(v)
    return out


@dataclass
class LogEntry:
    log: StoredLog
    rec: ActuatorRecord

    @property
    def time(self) -> float:
        return self.log.time_start if self.log.time_start is not None else self.log.analysed_at


@dataclass
class IndicatorHealth:
    indicator: Indicator
    alarm_size: float
    times: np.ndarray
    values: np.ndarray
    stds: np.ndarray
    files: list[str]
    in_trend: np.ndarray  # bool: the points the trend is fitted on (after the last repair, not confounded)
    confounded: np.ndarray  # bool: another fault explained the log better (indicators.CONFOUNDING_GAIN)
    trend: Trend | None = None
    tta: TimeToAlarm | None = None
    statement: str = ""
    repaired: bool = False  # the actuator has a repair on record: trends start after it

    @property
    def forecast_s(self) -> float | None:
        """Seconds from now's trend reference to the alarm (median), when the trend is significant."""
        if self.trend is None or not self.trend.significant or self.tta is None:
            return None
        return self.tta.median_s


@dataclass
class ActuatorHealth:
    name: str
    rig_name: str
    entries: list[LogEntry]
    repairs: list[float]
    indicators: list[IndicatorHealth] = field(default_factory=list)
    condition: str = "healthy"
    soonest_s: float = math.inf

    @property
    def latest(self) -> LogEntry:
        return self.entries[-1]


def _verdict_json(e: LogEntry) -> dict:
    return {"time": iso(e.time), "time_source": e.log.time_source, "file": e.log.file,
            "content_hash": e.log.content_hash, "status": e.rec.verdict, "mode": e.rec.mode,
            "error": e.rec.error, "faults": e.rec.faults}


def iso(t: float | None) -> str | None:
    if t is None or not math.isfinite(t):
        return None
    return dt.datetime.fromtimestamp(t, dt.timezone.utc).isoformat(timespec="seconds").replace("+00:00", "Z")


def _fmt_value(v: float) -> str:
    if v == 0 or not math.isfinite(v):
        return f"{v:g}"
    return f"{v:.2g}" if abs(v) < 10 else f"{v:.3g}"


def fmt_duration(seconds: float, low: float | None = None, high: float | None = None) -> str:
    """'3 weeks (1–6)', '5 days (2–9)', 'beyond' for infinities."""
    if not math.isfinite(seconds):
        return "not within the forecast"
    unit, size = ("day", DAY_S) if seconds < 3 * WEEK_S else ("week", WEEK_S) if seconds < 26 * WEEK_S else ("month", 30.44 * DAY_S)

    def n(x):
        if not math.isfinite(x):
            return "∞"
        q = x / size
        return f"{q:.1f}".rstrip("0").rstrip(".") if q < 10 else f"{q:.0f}"

    text = f"{n(seconds)} {unit}{'' if n(seconds) == '1' else 's'}"
    if low is not None and high is not None:
        text += f" ({n(low)}–{n(high)})"
    return text


def _statement(ih: IndicatorHealth) -> str:
    ind, tr = ih.indicator, ih.trend
    if tr is None:
        n = int(ih.in_trend.sum())
        conf = int(ih.confounded.sum())
        since = " since the last repair" if ih.repaired else ""
        if conf and n == 0:
            return f"{ind.label}: not tracked, another fault explains every log{since}"
        why = f"{n} usable log{'s' if n != 1 else ''}{since}"
        if conf:
            why += f", {conf} more explained by another fault"
        return f"{ind.label}: no trend yet ({why}; a trend needs {MIN_POINTS})"
    slope = f"{_fmt_value(tr.slope_per_week)} ± {_fmt_value(tr.slope_std_per_week)} {ind.unit} per week"
    if not tr.significant:
        return f"{ind.label}: no significant trend ({slope}, p = {tr.p_value:.2g}, {tr.n} logs)"
    grow = "growing" if tr.slope_per_s > 0 else "falling"
    head = (f"{ind.label} {grow} ≈ {_fmt_value(abs(tr.slope_per_week))} {ind.unit} per week "
            f"(± {_fmt_value(tr.slope_std_per_week)}, p = {tr.p_value:.2g}, {tr.n} logs)")
    t = ih.tta
    if t is None:
        return head + "; moving away from the alarm size"
    if t.already:
        return head + f"; at the alarm size ({_fmt_value(ih.alarm_size)} {ind.unit}) now"
    pct = f"{100 * INTERVAL:.0f} %"
    return head + (f"; reaches the alarm size ({_fmt_value(abs(t.target))} {ind.unit}) in ≈ "
                   f"{fmt_duration(t.median_s, t.low_s, t.high_s)} ({pct} interval)")


def holm(indicators: list[IndicatorHealth], alpha: float = ALPHA) -> None:
    """Holm's step-down test over an actuator's trends: the chance that a healthy actuator shows
    any "significant" trend stays at ``alpha`` (5 %), not 1 - 0.95^11 = 43 % for 11 indicators."""
    tested = sorted((ih for ih in indicators if ih.trend is not None), key=lambda ih: ih.trend.p_value)
    m = len(tested)
    rejecting = True
    for k, ih in enumerate(tested):
        rejecting = rejecting and ih.trend.p_value < alpha / (m - k)
        ih.trend.significant = rejecting


def build(history: History, config: ReportConfig, *, alarm_sizes: dict[str, float] | None = None,
          horizon_days: float = DEFAULT_HORIZON_DAYS, since: float | None = None,
          seen_hashes: set[str] | None = None) -> "FleetHealth":
    """Everything the report shows, from the history's current analyses."""
    logs = history.current_logs(config.config_hash)
    if since is not None:
        logs = [l for l in logs if (l.time_start if l.time_start is not None else l.analysed_at) >= since]
    unreadable = [l for l in logs if l.status == "unreadable" and (seen_hashes is None or l.content_hash in seen_hashes)]
    recs = history.actuator_records([l.id for l in logs if l.status == "ok"])
    by_act: dict[str, list[LogEntry]] = {}
    for l in logs:
        for r in recs.get(l.id, []):
            by_act.setdefault(r.actuator or "(unnamed)", []).append(LogEntry(l, r))
    repairs = history.repairs()
    horizon_s = horizon_days * DAY_S
    actuators = []
    for name, entries in by_act.items():
        entries.sort(key=lambda e: (e.time, e.log.file))
        ah = ActuatorHealth(name, entries[-1].rec.rig_name, entries, repairs.get(name, []))
        sizes = default_alarm_sizes(config.rig_for(name)) | (alarm_sizes or {})
        last_repair = max(ah.repairs) if ah.repairs else -math.inf
        rng = np.random.default_rng(zlib.crc32(name.encode()))  # the same forecast on every run
        for ind in INDICATORS:
            pts = [(e.time, v, s, e.log.file, c) for e in entries for (n, v, s, c) in e.rec.indicators if n == ind.name]
            if not pts:
                continue
            times = np.array([p[0] for p in pts])
            confounded = np.array([p[4] for p in pts], dtype=bool)
            ih = IndicatorHealth(ind, sizes[ind.name], times, np.array([p[1] for p in pts]),
                                 np.array([p[2] for p in pts]), [p[3] for p in pts], (times > last_repair) & ~confounded,
                                 confounded, repaired=bool(ah.repairs))
            m = ih.in_trend
            ih.trend = fit_trend(times[m], ih.values[m], ih.stds[m])
            ah.indicators.append(ih)
        holm(ah.indicators)
        for ih in ah.indicators:
            if ih.trend is not None and ih.trend.significant:
                ih.tta = time_to_alarm(ih.trend, ih.alarm_size, ih.indicator.two_sided, rng)
            ih.statement = _statement(ih)
        soon = [ih.forecast_s for ih in ah.indicators if ih.forecast_s is not None]
        ah.soonest_s = min(soon) if soon else math.inf
        latest = ah.latest.rec.verdict
        if latest == "faulty":
            ah.condition = "faulty"
        elif ah.soonest_s <= horizon_s:
            ah.condition = "alarm_forecast"
        elif latest == "error":
            ah.condition = "error"
        elif math.isfinite(ah.soonest_s):
            ah.condition = "trend"
        actuators.append(ah)
    actuators.sort(key=lambda a: (CONDITIONS.index(a.condition), a.soonest_s, a.name))
    return FleetHealth(config, actuators, unreadable, horizon_days, since, alarm_sizes or {})


@dataclass
class FleetHealth:
    config: ReportConfig
    actuators: list[ActuatorHealth]
    unreadable: list[StoredLog]
    horizon_days: float
    since: float | None
    alarm_overrides: dict[str, float]
    generated: float = field(default_factory=lambda: dt.datetime.now(dt.timezone.utc).timestamp())
    run: dict = field(default_factory=dict)  # what this run did: found, analysed, skipped, ...
    missing: list = field(default_factory=list)  # discover.Missing: PATHs that named nothing readable

    def counts(self) -> dict[str, int]:
        return {c: sum(a.condition == c for a in self.actuators) for c in CONDITIONS}

    def exit_code(self) -> int:
        """CONTRACT §4: 1 if an actuator is faulty or forecast to alarm within the horizon; 3 if
        a log could not be analysed; else 0."""
        if any(a.condition in ("faulty", "alarm_forecast") for a in self.actuators):
            return 1
        if self.unreadable or self.missing or any(a.condition == "error" for a in self.actuators):
            return 3
        return 0

    def to_json(self) -> dict:
        return {
            "schema": SCHEMA,
            "generated": iso(self.generated),
            "pneudiag_version": __version__,
            "rules_hash": self.config.rules_hash,
            "config_hash": self.config.config_hash,
            "horizon_days": self.horizon_days,
            "since": iso(self.since),
            "interval": INTERVAL,
            "run": self.run,
            "counts": self.counts(),
            "actuators": [_actuator_json(a) for a in self.actuators],
            "unreadable": [{"file": l.file, "content_hash": l.content_hash, "reason": l.error} for l in self.unreadable]
            + [{"file": m.path, "content_hash": None, "reason": m.reason} for m in self.missing],
        }


def _actuator_json(a: ActuatorHealth) -> dict:
    latest = a.latest
    return {
        "actuator": a.name, "rig": a.rig_name, "condition": a.condition,
        "status": latest.rec.verdict, "latest": _verdict_json(latest),
        "logs": len(a.entries),
        "repairs": [iso(t) for t in a.repairs],
        "soonest_alarm_days": a.soonest_s / DAY_S if math.isfinite(a.soonest_s) else None,
        "timeline": [_verdict_json(e) for e in a.entries],
        "indicators": [_indicator_json(ih) for ih in a.indicators],
    }


def _indicator_json(ih: IndicatorHealth) -> dict:
    ind, tr, t = ih.indicator, ih.trend, ih.tta
    out = {
        "name": ind.name, "label": ind.label, "unit": ind.unit, "alarm_size": ih.alarm_size,
        "two_sided": ind.two_sided,
        "points": [{"time": iso(tt), "value": float(v), "std": float(s) if math.isfinite(s) else None, "file": f,
                    "in_trend": bool(m), "confounded": bool(c)}
                   for tt, v, s, f, m, c in zip(ih.times, ih.values, ih.stds, ih.files, ih.in_trend, ih.confounded)],
        "trend": None, "time_to_alarm": None, "statement": ih.statement,
    }
    if tr is not None:
        out["trend"] = {"n": tr.n, "significant": tr.significant, "p_value": tr.p_value,
                        "slope_per_week": tr.slope_per_week, "slope_std_per_week": tr.slope_std_per_week,
                        "value_at_latest": tr.intercept, "value_at_latest_std": math.sqrt(max(tr.cov[0, 0], 0.0)),
                        "latest": iso(tr.t_ref), "scatter_scale": tr.birge}
    if t is not None:
        def days(x):
            return x / DAY_S if math.isfinite(x) else None

        def date(x):
            return iso(tr.t_ref + x) if math.isfinite(x) else None

        out["time_to_alarm"] = {
            "target": t.target, "already": t.already, "method": "monte_carlo",
            "median_days": days(t.median_s), "low_days": days(t.low_s), "high_days": days(t.high_s),
            "median_date": date(t.median_s), "low_date": date(t.low_s), "high_date": date(t.high_s),
            "reach_probability": t.reach_probability,
            "delta_method": {"days": days(t.delta_s), "std_days": days(t.delta_std_s)},
        }
    return out
