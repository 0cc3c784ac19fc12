"""Figures of a fleet report, as PNG bytes: an actuator's health timeline, and each of its
indicators over time with its trend, forecast band and alarm size.

matplotlib's object API (Figure + Agg canvas), no pyplot state, as pneudiag.report.figures.
"""

from __future__ import annotations

import datetime as dt
import math

import numpy as np
from matplotlib import rc_context
from matplotlib.dates import AutoDateLocator, ConciseDateFormatter
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

from ..report.figures import _RC, DPI, _png
from .health import ActuatorHealth, IndicatorHealth
from .trends import DAY_S, INTERVAL

VERDICT_STYLE = {"healthy": ("o", "#1e7d32"), "faulty": ("X", "#b3261e"), "error": ("^", "#c78a00")}
TREND_COLOUR = "#1f3b73"
ALARM_COLOUR = "#b3261e"
FORECAST_COLOUR = "#e07b00"
Z90 = 1.6448536269514722  # two-sided 90 % band of the trend line (normal)


def _dates(ts) -> list[dt.datetime]:
    return [dt.datetime.fromtimestamp(float(t), dt.timezone.utc) for t in np.atleast_1d(ts)]


def _date_axis(ax) -> None:
    loc = AutoDateLocator(minticks=3, maxticks=7)
    ax.xaxis.set_major_locator(loc)
    ax.xaxis.set_major_formatter(ConciseDateFormatter(loc, show_offset=False))


def timeline_figure(a: ActuatorHealth, horizon_days: float) -> bytes:
    """One row: each log's verdict at its time; repairs as dashed lines; the horizon shaded."""
    with rc_context(_RC):
        fig = Figure(figsize=(9.0, 1.25), dpi=DPI)
        ax = fig.add_subplot(111)
        times = np.array([e.time for e in a.entries])
        for verdict, (marker, colour) in VERDICT_STYLE.items():
            sel = np.array([e.rec.verdict == verdict for e in a.entries])
            if sel.any():
                ax.scatter(_dates(times[sel]), np.zeros(sel.sum()), marker=marker, s=36, color=colour,
                           label=f"{verdict} ({sel.sum()})", zorder=3, linewidths=0)
        for r in a.repairs:
            ax.axvline(_dates(r)[0], color="0.3", ls="--", lw=1.0)
        end = max(times.max(), max(a.repairs, default=-math.inf))
        ax.axvspan(_dates(end)[0], _dates(end + horizon_days * DAY_S)[0], color="0.93", zorder=0)
        span = max(times.max() - times.min(), DAY_S)
        ax.set_xlim(_dates(min(times.min(), min(a.repairs, default=math.inf)) - 0.03 * span)[0],
                    _dates(end + horizon_days * DAY_S)[0])
        ax.set_yticks([])
        ax.set_ylim(-1, 1)
        ax.grid(axis="y", visible=False)
        ax.spines["left"].set_visible(False)
        _date_axis(ax)
        handles, labels = ax.get_legend_handles_labels()
        if a.repairs:
            handles.append(Line2D([], [], color="0.3", ls="--", lw=1.0))
            labels.append("repair")
        handles.append(Line2D([], [], color="0.93", lw=8))
        labels.append(f"next {horizon_days:g} days")
        ax.legend(handles, labels, loc="upper left", ncols=len(labels), frameon=False, bbox_to_anchor=(0, 1.55),
                  handletextpad=0.3, columnspacing=1.2)
        fig.subplots_adjust(left=0.02, right=0.98, top=0.62, bottom=0.3)
        return _png(fig)


def _panel(ax, ih: IndicatorHealth, horizon_days: float, repairs) -> None:
    ind = ih.indicator
    t, y, s = ih.times, ih.values, np.where(np.isfinite(ih.stds), ih.stds, 0.0)
    used = ih.in_trend
    ax.errorbar(_dates(t[used]), y[used], yerr=s[used], fmt="o", ms=3.5, color=TREND_COLOUR, ecolor="0.55",
                elinewidth=0.8, capsize=1.5, zorder=3)
    if (~used).any():
        ax.errorbar(_dates(t[~used]), y[~used], yerr=s[~used], fmt="o", ms=3.5, mfc="none", color="0.6",
                    elinewidth=0.6, capsize=1.5, zorder=2)
    tr, tta = ih.trend, ih.tta
    t_end = t.max() + horizon_days * DAY_S
    show_alarm = bool(np.nanmax(np.abs(y)) > 0.25 * ih.alarm_size)
    if tr is not None:
        t_fit = np.linspace(t[used].min(), tr.t_ref, 30)
        v, _ = tr.value_at(t_fit)
        ax.plot(_dates(t_fit), v, color=TREND_COLOUR if tr.significant else "0.5", lw=1.2,
                ls="-" if tr.significant else ":")
        if tr.significant:
            if tta is not None and math.isfinite(tta.high_s):
                t_end = max(t_end, tr.t_ref + 1.15 * tta.high_s)
            elif tta is not None and math.isfinite(tta.median_s):
                t_end = max(t_end, tr.t_ref + 1.5 * tta.median_s)
            t_fc = np.linspace(tr.t_ref, t_end, 60)
            v, sd = tr.value_at(t_fc)
            ax.plot(_dates(t_fc), v, color=FORECAST_COLOUR, lw=1.2, ls="--")
            ax.fill_between(_dates(t_fc), v - Z90 * sd, v + Z90 * sd, color=FORECAST_COLOUR, alpha=0.18, lw=0)
            if tta is not None:
                show_alarm = True
                if not tta.already:
                    hi = tta.high_s if math.isfinite(tta.high_s) else t_end - tr.t_ref
                    ax.axvspan(_dates(tr.t_ref + tta.low_s)[0], _dates(tr.t_ref + hi)[0], color=ALARM_COLOUR,
                               alpha=0.08, lw=0)
                    if math.isfinite(tta.median_s):
                        ax.axvline(_dates(tr.t_ref + tta.median_s)[0], color=ALARM_COLOUR, lw=0.9, ls=":")
    if show_alarm:
        for sign in ((1, -1) if ind.two_sided else (1,)):
            ax.axhline(sign * ih.alarm_size, color=ALARM_COLOUR, lw=1.0, ls="--")
    for r in repairs:
        ax.axvline(_dates(r)[0], color="0.3", ls="--", lw=0.8)
    ax.set_title(f"{ind.label} [{ind.unit.replace('^2', '²')}]" + ("" if show_alarm else f"  · alarm at {ih.alarm_size:.3g}"), fontsize=8.5)
    _date_axis(ax)
    ax.set_xlim(_dates(t.min() - 0.02 * max(t_end - t.min(), DAY_S))[0], _dates(t_end)[0])


def indicators_figure(a: ActuatorHealth, horizon_days: float, ncols: int = 3) -> bytes | None:
    """Small multiples, one per indicator; indicators with a significant trend first."""
    inds = sorted(a.indicators, key=lambda ih: (not (ih.trend is not None and ih.trend.significant), 0))
    if not inds:
        return None
    nrows = math.ceil(len(inds) / ncols)
    with rc_context(_RC):
        height = 2.0 * nrows + 0.75
        fig = Figure(figsize=(9.0, height), dpi=DPI)
        axes = fig.subplots(nrows, ncols, squeeze=False)
        for ax, ih in zip(axes.ravel(), inds):
            _panel(ax, ih, horizon_days, a.repairs)
        for ax in axes.ravel()[len(inds):]:
            ax.set_visible(False)
        handles = [Line2D([], [], marker="o", ls="", color=TREND_COLOUR, ms=4),
                   Line2D([], [], marker="o", ls="", mfc="none", color="0.6", ms=4),
                   Line2D([], [], color=TREND_COLOUR, lw=1.2), Line2D([], [], color=FORECAST_COLOUR, lw=1.2, ls="--"),
                   Line2D([], [], color=ALARM_COLOUR, lw=1.0, ls="--")]
        labels = ["per log (±1σ)", "not in the trend (before a repair, or another fault explained the log)",
                  "trend (weighted LSQ)", f"forecast, {100 * INTERVAL:.0f} % band", "alarm size"]
        fig.legend(handles, labels, loc="upper left", ncols=3, frameon=False, bbox_to_anchor=(0.01, 1.0))
        fig.subplots_adjust(left=0.07, right=0.99, top=1 - 0.8 / height, bottom=0.3 / height,
                            hspace=0.6, wspace=0.28)
        return _png(fig)
