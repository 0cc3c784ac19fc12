"""What held-out thresholds cost the calibration (`pneudiag fit`'s last step; issue #7).

    python benchmarks/calibrate_cost.py [--logs 6] [--seconds 120]

Simulates --logs healthy logs of --seconds with the built-in rig (the three profiles in turn;
the cost does not depend on whose plant it is), then times ``engine.calibrate.calibrate`` on
them twice: with the thresholds set in-sample (CROSS_MIN_LOGS raised past the log count) and
held out (the default: each log seen through maps fitted on the others). A first call loads the
compiled kernels, so neither timing pays for them. Prints CPU and wall seconds of each.
"""

from __future__ import annotations

import argparse
import time

from pneudiag.engine import calibrate as cal
from pneudiag.model.params import Rig
from pneudiag.sim.simulate import SimConfig, simulate

PROFILES = ("track", "square", "track-sine")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--logs", type=int, default=6)
    ap.add_argument("--seconds", type=float, default=120.0)
    args = ap.parse_args()
    if args.logs < cal.CROSS_MIN_LOGS:
        ap.error(f"--logs: at least {cal.CROSS_MIN_LOGS} (fewer are always calibrated in-sample)")
    rig = Rig()
    logs = []
    for i in range(args.logs):
        log, _ = simulate(rig, SimConfig(profile=PROFILES[i % 3], duration_s=args.seconds, seed=500 + i))
        logs.append((f"h{i}", log.actuator(), None))
    cal.calibrate(logs[:1], rig)  # loads the compiled kernels
    default = cal.CROSS_MIN_LOGS
    for label, min_logs in (("in-sample", args.logs + 1), ("held out", default)):
        cal.CROSS_MIN_LOGS = min_logs
        t0, c0 = time.perf_counter(), time.process_time()
        _, notes = cal.calibrate(logs, rig)
        print(f"{label:9s}  cpu {time.process_time() - c0:6.1f} s  wall {time.perf_counter() - t0:6.1f} s"
              f"  ({args.logs} logs of {args.seconds:g} s)", flush=True)
    cal.CROSS_MIN_LOGS = default


if __name__ == "__main__":
    main()
