"""What the model-error map costs the diagnosis (engine.modelerror).

    python benchmarks/map_cost.py [--minutes 5]

The built-in rig is calibrated twice on the same 90 s of healthy simulated logs: plain
(normalised innovations, no model error: error_map=False, model_error=False) and as `pneudiag
fit` calibrates (relative flow/force errors, the map and its whitening). A fresh healthy
closed-loop log of --minutes is then diagnosed with each (Diagnoser.diagnose_actuator, the
kernels compiled by a first run), best of 3; samples per second of the diagnosis alone.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

from pneudiag.engine.calibrate import calibrate
from pneudiag.engine.pipeline import Diagnoser
from pneudiag.engine.rules import load_rules
from pneudiag.model.params import Rig
from pneudiag.sim.simulate import SimConfig, simulate


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--minutes", type=float, default=5.0)
    args = ap.parse_args()
    rig = Rig()
    logs = [(f"h{s}", simulate(rig, SimConfig(profile=p, duration_s=30.0, seed=s))[0].actuator(), None)
            for s, p in ((1, "track"), (2, "square"), (3, "track-sine"))]
    act = simulate(rig, SimConfig(profile="track", duration_s=60.0 * args.minutes, seed=5))[0].actuator()
    for label, kw in (("plain calibration", dict(error_map=False, model_error=False)),
                      ("model error and map (as pneudiag fit)", {})):
        cal, _ = calibrate(logs, rig, **kw)
        diag = Diagnoser(replace(rig, calibration=cal.to_dict()), load_rules(), keep_traces=False)
        diag.diagnose_actuator(act, "warm-up")
        best = float("inf")
        for _ in range(3):
            t0 = time.perf_counter()
            diag.diagnose_actuator(act, "timed")
            best = min(best, time.perf_counter() - t0)
        print(f"| {label} | {act.n_samples / best:,.0f} samples/s |")


if __name__ == "__main__":
    main()
