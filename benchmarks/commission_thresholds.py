"""The thresholds commissioning gives each statistic on the independent plants (issue #7).

    python benchmarks/commission_thresholds.py [--rigs 1 2 3 4 5] [--train-minutes 3]

Each rig of benchmarks/foreign is commissioned as `benchmarks/detection.py --suite foreign` does
(detection_foreign.fit_foreign: the nameplate, `identify`, then `commission` on 6 x 30 s healthy
logs), and the calibrated thresholds of every residual are printed (upward and downward mean
CUSUM, variance CUSUM), with the friction knee and the notes' first line. A threshold's size is
how far the healthy training logs pushed that statistic, extrapolated to one false alarm per
100 h: an engine change that makes healthy residuals burstier shows here first, in a minute a
rig, before a detection run.

pneudiag is imported as installed (or from PYTHONPATH), so a branch is measured with its own code:
    git worktree add /tmp/k karnopp && PYTHONPATH=/tmp/k python benchmarks/commission_thresholds.py --rigs 5
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))  # benchmarks/ (not the repository: see above)

from detection_foreign import fit_foreign  # noqa: E402
from foreign.rigs import make_rig  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rigs", type=int, nargs="+", default=[1, 2, 3, 4, 5], help="the rigs' seeds")
    ap.add_argument("--train-minutes", type=float, default=3.0)
    args = ap.parse_args()
    for seed in args.rigs:
        rig = make_rig(seed)
        t0 = time.time()
        fitted, info = fit_foreign(rig, args.train_minutes)
        if fitted is None:
            print(f"{rig.name}: commissioning failed: {info.get('calibration') or info.get('fit')}")
            continue
        notes = info.get("calibration_notes") or [""]
        print(f"{rig.name} ({time.time() - t0:.0f} s): {notes[0]}")
        print(f"  {'residual':28s} {'up':>10s} {'down':>10s} {'var':>10s}")
        for name, norm in sorted(fitted.calibration["residuals"].items()):
            print(f"  {name:28s} {norm['h_up']:10.1f} {norm['h_down']:10.1f} {norm['h_var']:10.1f}")


if __name__ == "__main__":
    main()
