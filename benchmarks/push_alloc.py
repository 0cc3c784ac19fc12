"""What `watch`'s engine allocates per frame: numba's allocation counter over one-row frames.

    python benchmarks/push_alloc.py [--actuators 6] [--seconds 10] [--mapped | --rig fitted.toml]

A Session (the engine behind `watch`) is fed a simulated log (the seed rig's by default) one row at a time,
as a UDP source of one frame per datagram feeds it, after a first block of 1000 rows has started
the monitors and a second row has built the fast path's arena. Reported per frame, best of 3:
the time of Session.feed and the number of arrays numba's runtime allocated (NUMBA_NRT_STATS).
An allocation costs ~50 ns on this machine; the count, unlike the time, does not move with the
machine's load (issue #9; BENCHMARKS.md, "`watch`: the armed step compiled"). The seed rig's
calibration has no model-error map, which a commissioned rig's has: ``--mapped`` calibrates the
seed rig on 3 x 60 s healthy logs of a plant whose valve is not the model's (ISO 6358 b = 0.3, an
8 ms spool), as tests/test_fastpath.py does with less, and streams logs of that plant; ``--rig`` simulates
and monitors a rig file instead. A call from Python into numba counts one
allocation per array argument (the boxing of each numpy array), so a count equal to the arguments
of the calls made is a frame that allocates nothing inside.
"""

from __future__ import annotations

import os

os.environ.setdefault("NUMBA_NRT_STATS", "1")  # before numba is imported: the counter is read at start-up

import argparse  # noqa: E402
import time  # noqa: E402
from dataclasses import replace  # noqa: E402

import numpy as np  # noqa: E402
from numba.core.runtime import rtsys  # noqa: E402

from pneudiag.engine.calibrate import calibrate  # noqa: E402
from pneudiag.engine.rules import load_rules  # noqa: E402
from pneudiag.model.params import Rig  # noqa: E402
from pneudiag.rigfile import load_rig  # noqa: E402
from pneudiag.sim.simulate import SimConfig, simulate  # noqa: E402
from pneudiag.stream.frames import parse_frame_option  # noqa: E402
from pneudiag.stream.session import Session  # noqa: E402

WARM = 1000  # rows of the first push: the monitors start on them


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--actuators", type=int, default=6)
    ap.add_argument("--seconds", type=float, default=10.0, help="length of the simulated log at 1 kHz")
    how = ap.add_mutually_exclusive_group()
    how.add_argument("--mapped", action="store_true", help="the seed rig calibrated with a model-error map")
    how.add_argument("--rig", help="rig file to simulate and monitor (default: the seed rig)")
    args = ap.parse_args()
    rig = plant = load_rig(args.rig) if args.rig else Rig()
    if args.mapped:
        plant = replace(rig, valve=replace(rig.valve, critical_pressure_ratio=0.3, spool_time_constant_s=0.008))
        logs = [(f"h{seed}", simulate(plant, SimConfig(profile=profile, duration_s=60.0, seed=seed,
                                                       frequency_hz=0.4))[0].actuator(), None)
                for profile, seed in (("track", 31), ("square", 32), ("track", 33))]
        cal, _ = calibrate(logs, rig)
        rig = replace(rig, calibration=cal.to_dict())
    log, _ = simulate(plant, SimConfig(profile="track", duration_s=args.seconds, seed=9, actuators=args.actuators))
    labels = ["time[s]"] + [f"{a.name}.{ch}" for a in log.actuators.values() for ch in a.signals]
    layout = parse_frame_option(",".join(labels), {"valve_null_V": log.metadata.get("valve_null_V", "")})
    rows = np.column_stack([log.time_s] + [v for a in log.actuators.values() for v in a.signals.values()])
    frames = [rows[i:i + 1] for i in range(WARM + 1, len(rows))]
    best = None
    for _ in range(3):
        s = Session({None: rig}, load_rules(), "bench")
        s.set_layout(layout)
        s.feed(rows[:WARM], [time.monotonic()])
        s.feed(rows[WARM:WARM + 1], [time.monotonic()])
        a0 = rtsys.get_allocation_stats().alloc
        t0 = time.perf_counter()
        for f in frames:
            s.feed(f, [time.monotonic()])
        wall = (time.perf_counter() - t0) / len(frames)
        allocs = (rtsys.get_allocation_stats().alloc - a0) / len(frames)
        s.close()
        print(f"{wall * 1e6:.1f} us a frame, {allocs:.1f} numba allocations a frame", flush=True)
        best = (wall, allocs) if best is None or wall < best[0] else best
    print(f"{args.actuators} actuators, one-row frames of {len(labels)} values, best of 3: {best[0] * 1e6:.1f} us "
          f"and {best[1]:.1f} numba allocations a frame (load {os.getloadavg()[0]:.1f})")


if __name__ == "__main__":
    main()
