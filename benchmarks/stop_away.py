"""How long a healthy piston stays on an end stop after the valve is commanded away from it (the
margin of engine/stages.py AWAY_S), against the two faults that hold it there.

    python benchmarks/stop_away.py [--seconds 120] [--opening 0.3]

For each foreign rig (benchmarks/foreign, f1-f5), four profiles and two seeds of healthy logs: the
longest run of samples the end-stop contact test (engine.stages._contact_causal, as the causal mask
runs it) calls contact while the commanded opening is at least --opening away from that stop (also
at 0.1, for comparison). Then rig f5's open-loop square with a nominal stuck position sensor and a
nominal stuck spool (the detection suite's seeds), onset at 8 s of 20 s. The opening is the command
against the nameplate's null and range, as a user's rig file would have it.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from foreign import Fault, LogSpec, benchmark_rigs, nominal_faults, simulate_log  # noqa: E402
from pneudiag.engine.stages import _contact_causal, mask_state  # noqa: E402


def longest_held(log, plate, opening: float) -> float:
    """Seconds of the longest run of contact with the valve commanded ``opening`` away from the stop."""
    act = log.actuator()
    t = act.time_s
    dt = float(np.median(np.diff(t)))
    x = np.ascontiguousarray(act["position"], dtype=np.float64)
    u = (act["valve_cmd"] - plate.null_V) / (0.5 * (plate.command_max_V - plate.command_min_V))
    contact, _ = _contact_causal(x, plate.stroke_m, dt, 1, mask_state())
    high = x > 0.5 * plate.stroke_m
    away = contact & ((high & (u <= -opening)) | (~high & (u >= opening)))
    best = run = 0
    for a in away:
        run = run + 1 if a else 0
        best = max(best, run)
    return best * dt


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=120.0)
    ap.add_argument("--opening", type=float, default=0.3)
    args = ap.parse_args()
    rigs = benchmark_rigs((1, 2, 3, 4, 5))
    print(f"| rig | profile:seed held [s] at {args.opening:g} / at 0.1 |")
    print("|---|---|")
    for name, plant in rigs.items():
        cells = []
        for profile in ("square", "sine", "track", "track-sine"):
            for seed in (70001, 70002):
                log, _ = simulate_log(plant, LogSpec(profile, args.seconds, seed))
                cells.append(f"{profile}:{seed} {longest_held(log, plant.nameplate, args.opening):.3f} / "
                             f"{longest_held(log, plant.nameplate, 0.1):.3f}")
        print(f"| {name} | {'; '.join(cells)} |", flush=True)
    plant = rigs["f5"]
    for label, seed in (("sensor/position/stuck", 84064), ("valve/valve/stuck", 98064)):
        faults = tuple(Fault(c, comp, k, 8.0, size) for c, comp, k, size in nominal_faults(plant)
                       if f"{c}/{comp}/{k}" == label)
        log, _ = simulate_log(plant, LogSpec("square", 20.0, seed, faults))
        print(f"f5 square {label} (seed {seed}): held {longest_held(log, plant.nameplate, args.opening):.3f} s")


if __name__ == "__main__":
    main()
