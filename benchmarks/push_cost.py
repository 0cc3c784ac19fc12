"""The engine's cost per push, with the armed fast path (engine.fastpath) on and off.

    python benchmarks/push_cost.py [--seconds 20] [--size 1]

1. One Monitor: a healthy closed-loop log of the seed rig (1 kHz, five channels) pushed
   ``--size`` samples at a time (`watch` at one frame per datagram pushes one sample per
   actuator) after its first second (start-up, kernels loaded): microseconds per push.
2. A session of six actuators (a simulated six-axis platform, healthy): Session.feed of one
   ``--size``-row frame at a time, as `watch` feeds a datagram (no source, queue or thread):
   microseconds per frame.
Each is the mean over the log, best of 3 runs; and whether both paths gave the same results.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pneudiag.engine.monitor import Monitor  # noqa: E402
from pneudiag.engine.pipeline import Diagnoser  # noqa: E402
from pneudiag.engine.rules import load_rules  # noqa: E402
from pneudiag.model.params import Rig  # noqa: E402
from pneudiag.sim.simulate import SimConfig, simulate  # noqa: E402
from pneudiag.stream.frames import parse_frame_option  # noqa: E402
from pneudiag.stream.session import Session  # noqa: E402


def run(diag, act, size: int, fast: bool):
    t, sig = act.time_s, act.signals
    kw = {"fast": fast} if "fast" in Monitor.__init__.__code__.co_varnames else {}
    m = Monitor(diag, act.name, act.channels, **kw)
    k = 1000
    m.push(t[:k], {c: v[:k] for c, v in sig.items()})
    rows = [(t[a:a + size], {c: v[a:a + size] for c, v in sig.items()}) for a in range(k, len(t), size)]
    t0 = time.perf_counter()
    for tt, ss in rows:
        m.push(tt, ss)
    wall = time.perf_counter() - t0
    return wall / len(rows), m.close().to_json()


def session_run(log, size: int, fast: bool):
    labels = ["time[s]"] + [f"{a.name}.{ch}" for a in log.actuators.values() for ch in a.signals]
    layout = parse_frame_option(",".join(labels), {"valve_null_V": log.metadata.get("valve_null_V", "")})
    rows = np.column_stack([log.time_s] + [v for a in log.actuators.values() for v in a.signals.values()])
    kw = {"fast": fast} if "fast" in Session.__init__.__code__.co_varnames else {}
    s = Session({None: Rig()}, load_rules(), "bench", **kw)
    s.set_layout(layout)
    k = 1000
    s.feed(rows[:k], [time.monotonic()])
    blocks = [rows[a:a + size] for a in range(k, len(rows), size)]
    t0 = time.perf_counter()
    for b in blocks:
        s.feed(b, [time.monotonic()])
    wall = time.perf_counter() - t0
    results, _ = s.close()
    return wall / len(blocks), [r.to_json() for r in results]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--size", type=int, default=1)
    a = ap.parse_args()
    log, _ = simulate(Rig(), SimConfig(profile="track", duration_s=a.seconds, seed=5))
    act = log.actuator()
    diag = Diagnoser(Rig(), load_rules(), keep_traces=False)
    run(diag, act, a.size, True)  # kernels loaded / compiled
    print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    res = {}
    for fast in (False, True):
        best, out = min(run(diag, act, a.size, fast) for _ in range(3))
        res[fast] = out
        print(f"fast path {'on ' if fast else 'off'}: {best * 1e6:.1f} us per push of {a.size} sample(s)", flush=True)
    print("results equal:", res[False] == res[True])
    six, _ = simulate(Rig(), SimConfig(profile="track", duration_s=a.seconds, seed=9, actuators=6))
    session_run(six, a.size, True)
    for fast in (False, True):
        best, out = min(session_run(six, a.size, fast) for _ in range(3))
        res[fast] = out
        print(f"six actuators, fast path {'on ' if fast else 'off'}: {best * 1e6:.1f} us per frame of {a.size} row(s)",
              flush=True)
    print("results equal:", res[False] == res[True])
    print(f"load average {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
