"""The Monitor's cost per push: microseconds per one-sample push of one actuator (`watch` at
one frame per datagram pushes one sample per actuator), with the armed fast path on and off.

    python benchmarks/push_cost.py [--seconds 20] [--size 1]

A healthy closed-loop log of the seed rig (1 kHz, five channels) is pushed ``--size`` samples
at a time into a fresh Monitor after its first second (start-up, kernels loaded); reported:
the mean wall time per push over the rest, best of 3 runs, and whether both runs agree.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pneudiag.engine.monitor import Monitor  # noqa: E402
from pneudiag.engine.pipeline import Diagnoser  # noqa: E402
from pneudiag.engine.rules import load_rules  # noqa: E402
from pneudiag.model.params import Rig  # noqa: E402
from pneudiag.sim.simulate import SimConfig, simulate  # noqa: E402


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


if __name__ == "__main__":
    main()
