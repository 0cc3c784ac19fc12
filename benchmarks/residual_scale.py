"""How the accelerometer residual's scale depends on the piston's speed (the filter's regime).

    python benchmarks/residual_scale.py [--minutes 20] [--q-velocity 1e-5]

Healthy closed-loop logs of the built-in seed rig (fresh seeds), the Kalman residuals of
`analyze` with the given velocity process noise, and the standard deviation of the
normalised acceleration innovation e / sqrt(S) in bins of the filter's |velocity|. A
filter whose S is right gives about 1 in every bin; one that predicts too much variance at
rest gives far less there, and a CUSUM watching it sees a scale that changes with the regime.
"""

from __future__ import annotations

import argparse

import numpy as np

from pneudiag.engine.calibration import Calibration
from pneudiag.engine.generator import FilterTuning
from pneudiag.engine.pipeline import Diagnoser, prepare
from pneudiag.engine.rules import load_rules
from pneudiag.model.params import Rig
from pneudiag.sim.simulate import SimConfig, simulate

BINS_M_PER_S = (0.0, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 5.0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--minutes", type=float, default=20.0)
    ap.add_argument("--q-velocity", type=float, default=FilterTuning().q_velocity)
    args = ap.parse_args()
    rig = Rig()
    diag = Diagnoser(rig, load_rules(), Calibration(tuning=FilterTuning(q_velocity=args.q_velocity)), keep_traces=False)
    v_all, r_all = [], []
    for i in range(max(1, int(args.minutes / 2))):
        profile = ("track", "track-sine")[i % 2]
        log, _ = simulate(rig, SimConfig(profile=profile, duration_s=120.0, seed=90_000 + i,
                                         frequency_hz={"track": 0.4, "track-sine": 0.3}[profile]))
        prep = prepare(log.actuator(), diag.model)
        gen, _, zs, innov, svar = diag.residuals(prep)
        ok = ~prep.block.mask & np.isfinite(innov[:, 3])
        v_all.append(np.abs(zs[ok, 3]))
        r_all.append(innov[ok, 3] / np.sqrt(svar[ok, 3]))
    v, r = np.concatenate(v_all), np.concatenate(r_all)
    print(f"q_velocity = {args.q_velocity:g} (m/s)^2/s, {len(v) / 60e3:.0f} min of healthy closed-loop logs (seed rig)")
    print("| filter's speed |v| [m/s] | share of samples | std of e/sqrt(S), acceleration |")
    print("|---|---|---|")
    for lo, hi in zip(BINS_M_PER_S[:-1], BINS_M_PER_S[1:]):
        sel = (v >= lo) & (v < hi)
        if sel.any():
            print(f"| {lo:g}–{hi:g} | {sel.mean():.3f} | {r[sel].std():.2f} |")


if __name__ == "__main__":
    main()
