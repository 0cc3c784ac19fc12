"""Make the built-in rig's shipped calibration (pneudiag/data/seed_calibration.toml).

Simulated healthy operation of the seed rig over every profile and many seeds, calibrated
for one false alarm per 100 h. Seeds 1000-1199 are used here; benchmarks use other seeds.

    python scripts/calibrate_seed.py [--minutes 90]
    python scripts/calibrate_seed.py --end-stops-only     # add the end stops, keep everything else

``--end-stops-only`` learns the end stops (engine.calibrate.learn_end_stops) from the same
healthy logs and adds them to the shipped file, its thresholds, tuning and residuals as they
are: the references a resting piston's position reading is checked against, without
re-deriving the rest (which a full run does, and which changes the seed rig's detection).
"""

from __future__ import annotations

import argparse
import sys
import time

import tomllib

import tomli_w

from pneudiag import atomic
from pneudiag.engine.calibrate import calibrate, learn_end_stops
from pneudiag.engine.calibration import Calibration
from pneudiag.engine.pipeline import prepare
from pneudiag.model.actuator import ActuatorModel
from pneudiag.model.params import Rig
from pneudiag.sim.simulate import SimConfig, simulate

PROFILES = ("track", "track", "track-sine", "square", "sine", "chirp")


def healthy_logs(rig: Rig, minutes: float, length_s: float = 120.0):
    n = max(1, int(minutes * 60 / length_s))
    for i in range(n):
        profile = PROFILES[i % len(PROFILES)]
        freq = {"track": 0.4, "track-sine": 0.3}.get(profile, 0.5)
        log, _ = simulate(rig, SimConfig(profile=profile, duration_s=length_s, seed=1000 + i, frequency_hz=freq,
                                         start_position=0.3 + 0.4 * ((i * 7) % 10) / 10))
        yield f"{profile}-seed{1000 + i}", log.actuator(), None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--minutes", type=float, default=90.0)
    ap.add_argument("-o", default="pneudiag/data/seed_calibration.toml")
    ap.add_argument("--end-stops-only", action="store_true",
                    help="add the end stops learnt from the same logs to the existing file, nothing else changed")
    args = ap.parse_args()
    t0 = time.time()
    rig = Rig()
    if args.end_stops_only:
        with open(args.o, "rb") as f:
            cal = Calibration.from_dict(tomllib.load(f))
        model = ActuatorModel(rig)
        preps = [prepare(act, model, null_v) for _, act, null_v in healthy_logs(rig, args.minutes)]
        cal.end_stops, notes = learn_end_stops(preps, model.stroke, rig.sensors.position_noise_m,
                                               rig.sensors.position_resolution_m)
    else:
        cal, notes = calibrate(healthy_logs(rig, args.minutes), rig, source="scripts/calibrate_seed.py (simulated seed rig)",
                               progress=lambda name: print(name, file=sys.stderr))
    header = (f"# Detection calibration of the built-in seed rig: {cal.healthy_hours * 60:.0f} min of simulated healthy\n"
              f"# operation, thresholds for one false alarm per {cal.false_alarm_hours:g} h. Made by {__doc__.split(chr(10))[0]}\n"
              "# Regenerate: python scripts/calibrate_seed.py\n"
              + ("# End stops added by: python scripts/calibrate_seed.py --end-stops-only\n" if args.end_stops_only else ""))
    atomic.write_text(args.o, header + tomli_w.dumps(cal.to_dict()))
    print(f"wrote {args.o} in {time.time() - t0:.0f} s; notes: {notes}", file=sys.stderr)


if __name__ == "__main__":
    main()
