"""The chamber pressures' residuals while the piston rests on an end stop: what a plant fault moves there.

    python benchmarks/rest_pressures.py [--rigs 5] [--seeds 4] [--workers 2] [--out F]

Today every residual is masked while the piston touches a stop (the model has no stop force).
But resting on a stop is the one state where the mechanics drop out of the pressure equations:
v = 0, so eq. (10)-(11) reduce to the valve's flow balance and the leaks. This measures whether
that is where slow plant faults stand out from the model's error, before any detector is built.

Per foreign rig (benchmarks/foreign, seeds 1..--rigs), commissioned as the detection suite does
(``detection_foreign.fit_foreign``: nameplate, `identify` and `calibrate` on 3 min of healthy
logs). The Kalman filter's normalised pressure innovations r = e / sqrt(S) (before the
model-error map and the whitening) are averaged over segments:
  rest  each stretch of at least 0.3 s in the end-stop contact band (engine.pipeline.
        end_stop_contact), from 50 ms after it starts: masked today;
  free  consecutive 0.5 s blocks of the samples the detectors see (not masked).
Healthy reference: every segment of ``--seeds`` healthy 20 s logs of each of the four profiles
(fresh seeds), from 1 s on; per chamber and segment kind its median and its spread (1.4826 x the
median absolute deviation). A segment's score is |mean - median| / spread, and the healthy
logs' largest score is the level a segment test would need to stay silent on them. Each nominal
plant fault (at 8 s, on both profiles the suite runs for that rig, 2 seeds) is scored by its
largest segment score from 9 s on, over the two chambers, against that level.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from multiprocessing import Pool
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from detection_foreign import fit_foreign  # noqa: E402
from foreign import Fault, LogSpec, benchmark_rigs, nominal_faults, simulate_log  # noqa: E402

from pneudiag.engine.pipeline import Diagnoser, end_stop_contact, prepare  # noqa: E402
from pneudiag.engine.rules import load_rules  # noqa: E402

FROM_S = 9.0  # a fault at 8 s has had a second
PLANT = ("leakage", "supply", "valve")
PROFILES = ("track", "square", "track-sine", "sine")
REST_MIN_S, SETTLE_S, BLOCK_S = 0.3, 0.05, 0.5
CHANNELS = ((1, "pressure_p"), (2, "pressure_n"))


def _segments(fitted, rig, profile: str, seed: int, fault, from_s: float) -> dict:
    """Per segment kind and chamber, the segments' mean normalised innovation (from ``from_s`` on)."""
    log, _ = simulate_log(rig, LogSpec(profile, 20.0, seed, (fault,) if fault else ()))
    act = log.actuator()
    diag = Diagnoser(fitted, load_rules(), keep_traces=False)
    prep = prepare(act, diag.model, rig.nameplate.null_V, diag.calibration.end_stops or None)
    _, _, _, innov, svar = diag.residuals(prep)
    t, dt = prep.block.t, prep.dt
    late = t >= from_s
    contact = late & end_stop_contact(act["position"], fitted.cylinder.stroke_m, dt)
    spans = {"rest": [], "free": []}
    edges = np.flatnonzero(np.diff(np.concatenate([[0], contact.astype(np.int8), [0]])))
    for a, b in zip(edges[::2], edges[1::2]):
        if (b - a) * dt >= REST_MIN_S:
            spans["rest"].append(np.arange(a + int(SETTLE_S / dt), b))
    free = np.flatnonzero(late & ~prep.block.mask)
    n_block = int(BLOCK_S / dt)
    for k in range(0, len(free) - n_block + 1, n_block):
        spans["free"].append(free[k:k + n_block])
    out = {"resting": float(contact.sum() / max(late.sum(), 1))}
    for col, ch in CHANNELS:
        r = innov[:, col] / np.sqrt(svar[:, col])
        for kind, idx in spans.items():
            out[f"{kind}.{ch}"] = [float(np.nanmean(r[i])) for i in idx if np.isfinite(r[i]).sum() > 10]
    return out


def one_rig(item) -> dict:
    name, rig, r_index, seeds = item
    t0 = time.time()
    fitted, info = fit_foreign(rig, 3.0)
    healthy = [_segments(fitted, rig, p, 90_000 + 10 * k + s, None, 1.0) for k, p in enumerate(PROFILES)
               for s in range(seeds)]
    ref, level = {}, {}
    for kind in ("rest", "free"):
        for _, ch in CHANNELS:
            key = f"{kind}.{ch}"
            vals = np.array([v for h in healthy for v in h[key]])
            if len(vals) < 5:
                continue
            med = float(np.median(vals))
            spread = max(1.4826 * float(np.median(np.abs(vals - med))), 1e-3)
            ref[key] = (med, spread, len(vals))
            level[key] = float(np.max(np.abs(vals - med)) / spread)
    pair = (("track", "square"), ("track-sine", "sine"))[r_index % 2]  # as detection_foreign's suite
    rows = []
    for profile in pair:
        for cls, comp, kind, size in nominal_faults(rig):
            if cls not in PLANT:
                continue
            for s in range(2):
                seg = _segments(fitted, rig, profile, 91_000 + s, Fault(cls, comp, kind, 8.0, size), FROM_S)
                row = {"profile": profile, "fault": f"{cls}/{comp}/{kind}", "seed": s, "resting": seg["resting"]}
                for k in ("rest", "free"):
                    scores = [abs(v - ref[f"{k}.{ch}"][0]) / ref[f"{k}.{ch}"][1] / level[f"{k}.{ch}"]
                              for _, ch in CHANNELS if f"{k}.{ch}" in ref for v in seg[f"{k}.{ch}"]]
                    row[k] = max(scores) if scores else None  # > 1: beyond every healthy segment
                rows.append(row)
    return {"rig": name, "seconds": time.time() - t0, "reference": ref, "healthy_level": level,
            "healthy_resting": float(np.mean([h["resting"] for h in healthy])), "rows": rows}


def render(results: list[dict]) -> str:
    lines = ["largest segment score after the onset / the healthy logs' largest (> 1: beyond every healthy segment)"]
    tally = {"rest": [0, 0], "free": [0, 0], "either": [0, 0]}
    for res in results:
        lv = ", ".join(f"{k} {v:.1f} ({res['reference'][k][2]} segments)" for k, v in res["healthy_level"].items())
        lines.append(f"{res['rig']}: healthy resting {res['healthy_resting']:.2f} of the time; healthy levels (in spreads): {lv}")
        for r in res["rows"]:
            f = lambda v: "  -  " if v is None else f"{v:5.2f}"  # noqa: E731
            lines.append(f"  {r['profile']:10s} {r['fault']:30s} seed {r['seed']} resting {r['resting']:.2f}: "
                         f"rest {f(r['rest'])}  free {f(r['free'])}")
            for k in ("rest", "free"):
                tally[k][1] += 1
                tally[k][0] += bool(r[k] is not None and r[k] > 1)
            tally["either"][1] += 1
            tally["either"][0] += bool(any(r[k] is not None and r[k] > 1 for k in ("rest", "free")))
    lines.append("beyond every healthy segment: " + ", ".join(f"{k} {a} of {n}" for k, (a, n) in tally.items()))
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rigs", type=int, default=5)
    ap.add_argument("--seeds", type=int, default=4, help="healthy logs per rig and profile")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", type=Path, help="write the results as JSON here")
    args = ap.parse_args()
    rigs = benchmark_rigs(tuple(range(1, args.rigs + 1)))
    items = [(n, r, i, args.seeds) for i, (n, r) in enumerate(rigs.items())]
    t0 = time.time()
    with Pool(min(args.workers, len(items))) as pool:
        results = pool.map(one_rig, items)
    if args.out:
        args.out.write_text(json.dumps(results, indent=1))
    print(render(results))
    print(f"{time.time() - t0:.0f} s")


if __name__ == "__main__":
    main()
