"""The relative flow and force errors the likelihood chooses on pneudiag's own plants.

    python benchmarks/model_error_choice.py [--logs 6] [--seconds 30]

Each rig of the own-model suite (benchmarks/detection.py) is fitted and commissioned on healthy
logs simulated with pneudiag's own model, as the suite does; printed: the flow and force error
`calibrate.choose_model_error` chose. On a plant the model describes exactly they should be 0,
below the grid's caps (engine.calibrate.FLOW_ERRORS, FORCE_ERRORS), so the caps cannot change
the own-model suite; the foreign suite's rigs print theirs in `detection.py --suite foreign`.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from detection import fit_rig, rigs  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--logs", type=int, default=6, help="healthy logs per rig")
    ap.add_argument("--seconds", type=float, default=30.0, help="length of each")
    args = ap.parse_args()
    for name, rig in rigs().items():
        fitted, _ = fit_rig(rig, args.logs, args.seconds)
        t = fitted.calibration["tuning"]
        print(f"{name}: flow error {t.get('flow_error'):g}, force error {t.get('force_error'):g}", flush=True)


if __name__ == "__main__":
    main()
