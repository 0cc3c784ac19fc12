"""Windowed means of the whitened residuals on several time scales: how far healthy logs and slow
faults take them (issue #7 item 3; the measurement behind "Windowed means ... not adopted" in
BENCHMARKS.md).

    python benchmarks/block_means.py [--rigs 1 3 5] [--healthy 8]

Per rig of benchmarks/foreign: commissioned as the detection suite does (fit and calibrate on
3 min of healthy logs); the whitened residual x that the CUSUMs see, averaged over consecutive
runs of 100 and 1000 unmasked samples (0.1 s, 1 s), normalised by the block means' standard
deviation on the training logs; one-sided CUSUMs (k = 0.5) of those block means, with thresholds
at 2 x the largest training peak (at least 14, a white residual's value for one alarm in 1200 h of
blocks). Prints, per rig, the largest ratio statistic / threshold on fresh healthy logs and on one
nominal fault log of every kind (the quick suite's seeds), and when it first crossed.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from detection_foreign import HEALTHY_ORDER, TRAIN_LOG_S, fit_foreign  # noqa: E402
from foreign import PROFILES, Fault, LogSpec, nominal_faults, simulate_log  # noqa: E402
from foreign.rigs import make_rig  # noqa: E402

from pneudiag.engine.pipeline import Diagnoser, prepare  # noqa: E402
from pneudiag.engine.rules import load_rules  # noqa: E402

SCALES = (100, 1000)
K = 0.5
FLOOR, MIN_H = 2.0, 14.0


def whitened(fitted, log):
    diag = Diagnoser(fitted, load_rules(), keep_traces=False)
    prep = prepare(log.actuator(), diag.model, fitted.valve.null_V)
    stage = diag.residual_stage(prep.dt, prep.block.present)
    stage.start(prep.block)
    m = len(stage.gen.residual_names)  # the Kalman residuals (the kinematic one has its own section)
    x = np.ascontiguousarray(stage.push(prep.block)[0][:, :m])
    return stage.gen.residual_names, x, prep.block.mask, prep.block.t


def block_means(x, mask, t, w):
    """Means over consecutive runs of w unmasked samples, and the time of each block's last sample."""
    idx = np.flatnonzero(~mask & np.all(np.isfinite(x), 1))
    n = len(idx) // w
    if n == 0:
        return np.zeros((0, x.shape[1])), np.zeros(0)
    sel = idx[: n * w].reshape(n, w)
    return x[sel].mean(1), t[sel[:, -1]]


def cusums(z):
    up, down = np.zeros_like(z), np.zeros_like(z)
    a, b = np.zeros(z.shape[1]), np.zeros(z.shape[1])
    for i in range(len(z)):
        a, b = np.maximum(0, a + z[i] - K), np.maximum(0, b - z[i] - K)
        up[i], down[i] = a, b
    return np.concatenate([up, down], 1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rigs", type=int, nargs="+", default=[1, 3, 5])
    ap.add_argument("--healthy", type=int, default=8, help="fresh healthy 120 s logs per rig")
    args = ap.parse_args()
    for seed in args.rigs:
        rig = make_rig(seed)
        fitted, _ = fit_foreign(rig, 3.0)
        train = [whitened(fitted, simulate_log(rig, LogSpec(HEALTHY_ORDER[i % 4], TRAIN_LOG_S, seed=50_000 + i))[0])
                 for i in range(6)]
        names = train[0][0]
        sig, h = {}, {}
        for w in SCALES:
            sig[w] = np.concatenate([block_means(x, m, t, w)[0] for _, x, m, t in train]).std(0)
            peaks = [cusums(block_means(x, m, t, w)[0] / sig[w]).max(0) for _, x, m, t in train]
            h[w] = np.maximum(FLOOR * np.max(peaks, 0), MIN_H)

        def worst(log):
            _, x, m, t = whitened(fitted, log)
            ratio, first = 0.0, None
            for w in SCALES:
                bm, tb = block_means(x, m, t, w)
                if not len(bm):
                    continue
                g = cusums(bm / sig[w]) / h[w]
                ratio = max(ratio, float(g.max()))
                hit = np.flatnonzero((g > 1).any(1))
                if len(hit) and (first is None or tb[hit[0]] < first):
                    first = float(tb[hit[0]])
            return ratio, first

        r = seed - 1
        for i in range(args.healthy):
            profile = HEALTHY_ORDER[(i + r) % 4]
            ratio, first = worst(simulate_log(rig, LogSpec(profile, 120.0, 70_000 + i))[0])
            print(f"{rig.name} healthy {profile:10s} {ratio:6.2f}  first crossing {first}", flush=True)
        pair = (("track", "square"), ("track-sine", "sine"))[r % 2]
        for j, (cls, comp, kind, size) in enumerate(nominal_faults(rig)):
            profile = pair[j % 2]
            spec = LogSpec(profile, 20.0, 80_000 + 1000 * j + 100 * PROFILES.index(profile) + 64,
                           (Fault(cls, comp, kind, 8.0, size),))
            ratio, first = worst(simulate_log(rig, spec)[0])
            print(f"{rig.name} {cls}/{comp}/{kind:12s} {profile:10s} {ratio:8.2f}  first crossing {first} (onset 8 s)",
                  flush=True)


if __name__ == "__main__":
    main()
