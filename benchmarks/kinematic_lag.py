"""The kinematic residual on the independent plants: how white it is for each accelerometer lag,
the lag `fit` chooses against the plant's, and what kappa does on fresh healthy logs (issue #7;
BENCHMARKS.md, "The kinematic residual").

    python benchmarks/kinematic_lag.py [--rigs 1 2 3 4 5] [--fresh 4]

Per rig of benchmarks/foreign, with the sensors' noise and ADC steps the plant has (what `fit`
identifies; no fit is run here): the kinematic residual (engine.kinematic) of 6 x 30 s healthy
training logs (the suite's commissioning seeds) for each lag of LAGS_S: the innovations' std and
lag-one correlation, and the largest CUSUM peak (k = 0.5, up/down and variance), with kappa 0
(the lag's own effect); the lag the likelihood chooses (calibrate.choose_acceleration_lag's rule), against the plant's accelerometer,
two first-order poles at f_c: 2 / (2 pi f_c). Then, with that lag, the largest peaks on --fresh
120 s healthy logs (fresh seeds) for kappa 0 and the default KAPPA, each normalised by the
training logs' std.
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from detection_foreign import HEALTHY_ORDER, TRAIN_LOG_S, user_start  # noqa: E402
from foreign import LogSpec, simulate_log  # noqa: E402
from foreign.rigs import make_rig  # noqa: E402

from pneudiag.engine.evaluate import K_MEAN, K_VAR, cusum_run  # noqa: E402
from pneudiag.engine.kinematic import KAPPA, LAGS_S, KinematicResidual, log_likelihood  # noqa: E402
from pneudiag.engine.pipeline import prepare  # noqa: E402
from pneudiag.model.actuator import ActuatorModel  # noqa: E402


def blocks(rig, start, specs):
    model = ActuatorModel(start)
    return [prepare(simulate_log(rig, spec)[0].actuator(), model, rig.nameplate.null_V).block for spec in specs]


def run(sensors, b, kappa):
    kin = KinematicResidual(sensors, float(np.median(np.diff(b.t))), kappa)
    e = kin.push(b.Y[:, 0], b.Y[:, 3], b.mask)
    return e, log_likelihood(kin, e)


def peaks(e, mask, mean, std):
    g, _ = cusum_run((e - mean) / std, mask, K_MEAN, K_VAR, np.zeros(3))
    return g.max(0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rigs", type=int, nargs="+", default=[1, 2, 3, 4, 5])
    ap.add_argument("--fresh", type=int, default=4, help="fresh healthy 120 s logs per rig")
    args = ap.parse_args()
    print("| rig | accelerometer f_c [Hz] | 2 / (2 pi f_c) [ms] | lag chosen [ms] | training logs, kappa 0: std, lag-1 corr., peaks (mean / var), lag 0 | the same, lag chosen | fresh logs' largest peaks (mean / var): kappa 0 | kappa %g |" % KAPPA)
    print("|---|---|---|---|---|---|---|---|")
    for seed in args.rigs:
        rig = make_rig(seed)
        start = user_start(rig.nameplate)
        _, _, step = rig.sensor_ranges()
        noise = rig.noise_std()
        sensors = replace(start.sensors, position_noise_m=noise[0], position_resolution_m=step[0],
                          acceleration_noise_m_per_s2=noise[3], acceleration_resolution_m_per_s2=step[3])
        train = blocks(rig, start, [LogSpec(HEALTHY_ORDER[i % 4], TRAIN_LOG_S, seed=50_000 + i) for i in range(6)])
        stats, ll = {}, {}
        for lag in LAGS_S:
            s = replace(sensors, acceleration_lag_s=lag)
            ll[lag] = sum(run(s, b, KAPPA)[1] for b in train)  # what fit maximises
            res = [run(s, b, 0.0) for b in train]  # the lag's own effect, without kappa's variance
            e = np.concatenate([r[0][np.isfinite(r[0])] for r in res])
            mean, std = float(e.mean()), float(e.std())
            pk = np.max([peaks(r[0], b.mask, mean, std) for r, b in zip(res, train)], 0)
            stats[lag] = (None, std, float(np.corrcoef(e[1:], e[:-1])[0, 1]), pk, mean)
        chosen = max(ll, key=ll.get)

        def row(lag):
            _, std, rho, pk, _ = stats[lag]
            return f"{std:.2f}, {rho:+.2f}, {max(pk[0], pk[1]):.0f} / {pk[2]:.0f}"

        s = replace(sensors, acceleration_lag_s=chosen)
        fresh = blocks(rig, start, [LogSpec(HEALTHY_ORDER[(i + seed - 1) % 4], 120.0, 70_000 + i)
                                    for i in range(args.fresh)])
        out = []
        for kappa in (0.0, KAPPA):
            res = [run(s, b, kappa) for b in train]
            e = np.concatenate([r[0][np.isfinite(r[0])] for r in res])
            pk = np.max([peaks(run(s, b, kappa)[0], b.mask, e.mean(), e.std()) for b in fresh], 0)
            out.append(f"{max(pk[0], pk[1]):.0f} / {pk[2]:.0f}")
        print(f"| f{seed} | {rig.accel_hz:.0f} | {2e3 / (2 * math.pi * rig.accel_hz):.2f} | {chosen * 1e3:.2f} | "
              f"{row(0.0)} | {row(chosen)} | {out[0]} | {out[1]} |", flush=True)


if __name__ == "__main__":
    main()
