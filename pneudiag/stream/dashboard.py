"""The live dashboard of `pneudiag watch` on a terminal: rendered from snapshots of the
monitors (never from their live state), at most ``MAX_REFRESH_HZ`` times a second."""

from __future__ import annotations

import time

from rich.console import Group
from rich.table import Table
from rich.text import Text

MAX_REFRESH_HZ = 10.0


def _state(snap: dict) -> Text:
    if snap["error"]:
        return Text("model mismatch", style="bold yellow")
    f = snap["finding"]
    if f is not None:
        size = f"{f.magnitude:.3g} {f.unit or ''}".strip() if f.magnitude is not None else ""
        return Text(f"ALARM {f.cls}/{f.component}/{f.kind} {size}", style="bold red")
    if snap["state"] == "isolating":
        return Text("alarm: isolating...", style="bold red")
    if snap["samples"] == 0:
        return Text("waiting", style="dim")
    return Text("healthy", style="green")


class Dashboard:
    """Builds the dashboard from snapshots; keeps the previous one to give rates."""

    def __init__(self, source: str, stale_after: float):
        self.source, self.stale_after = source, stale_after
        self._prev: dict[str, tuple[float, int]] = {}
        self._last = 0.0

    def due(self) -> bool:
        now = time.monotonic()
        if now - self._last >= 1.0 / MAX_REFRESH_HZ:
            self._last = now
            return True
        return False

    def render(self, session, notes: list[str]):
        now = time.monotonic()
        c = session.count
        table = Table(title=f"pneudiag watch {self.source}", expand=False)
        for col in ("actuator", "state", "t [s]", "samples/s", "worst statistic (peak / threshold)", "dropped", "out of order"):
            table.add_column(col)
        for name, mon in session.monitors.items():
            snap = mon.snapshot()
            t0, n0 = self._prev.get(name, (now, snap["samples"]))
            rate = (snap["samples"] - n0) / (now - t0) if now > t0 else 0.0
            self._prev[name] = (now, snap["samples"])
            worst = max(snap["peak"].items(), key=lambda kv: kv[1]) if snap["peak"] else None
            worst_text = Text(f"{worst[0]} {worst[1]:.2f}", style="red" if worst[1] >= 1 else "yellow" if worst[1] > 0.5 else "")\
                if worst else Text("-")
            table.add_row(name, _state(snap), f"{snap['t']:.3f}" if snap["samples"] else "-", f"{rate:,.0f}",
                          worst_text, str(c.dropped), str(snap["out_of_order"]))
        lines = [Text(f"lag {c.lag_s * 1e3:.1f} ms   malformed {c.malformed}   dropped {c.dropped}   "
                      f"samples {c.rows:,}")]
        if c.lag_s > 1.0:
            lines.append(Text(f"processing is {c.lag_s:.1f} s behind the stream", style="bold yellow"))
        if c.last_arrival is not None and now - c.last_arrival > self.stale_after:
            lines.append(Text(f"STALE: no data for {now - c.last_arrival:.0f} s", style="bold yellow"))
        elif c.last_arrival is None:
            lines.append(Text("waiting for data", style="dim"))
        for m in c.malformed_shown:
            lines.append(Text(f"malformed: {m}", style="yellow"))
        for n in notes[-3:]:
            lines.append(Text(n, style="dim"))
        return Group(table, *lines)
