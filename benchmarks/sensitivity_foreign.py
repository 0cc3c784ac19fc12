"""`fit --sensitivity` on the independent plants, against what the detection suite measured.

    python benchmarks/sensitivity_foreign.py [--rigs 5] [--workers 2] [--compare DIR/detection.json]

Per foreign rig (benchmarks/foreign, seeds 1..--rigs): commissioned as the detection suite does
it (``detection_foreign.fit_foreign``: the nameplate, `identify` and `calibrate` on 3 min of
healthy logs), then ``pneudiag.sensitivity.sensor_sensitivity`` on those same training logs, as
`pneudiag fit --sensitivity` runs it: the smallest bias, drift, gain and noise of each sensor
found in every log, relative to the benchmark's nominal sizes. With ``--compare``, the
prediction "found at the nominal size" (smallest <= 1 x) is set against the suite's nominal
sensor-fault logs of a `detection.py --suite foreign` run (its rows: simulated plants with the
fault inside, the position loop closed where the profile is): how often the sensitivity that
a user reads off their own logs says what the suite found.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from multiprocessing import Pool
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from detection_foreign import HEALTHY_ORDER, TRAIN_LOG_S, fit_foreign  # noqa: E402
from foreign import LogSpec, benchmark_rigs, simulate_log  # noqa: E402

from pneudiag.sensitivity import sensor_sensitivity  # noqa: E402


def one_rig(item):
    name, rig, minutes = item
    t0 = time.time()
    fitted, info = fit_foreign(rig, minutes)
    n_logs = info["train_logs"]
    logs = []
    for i in range(n_logs):  # the training logs fit_foreign used (the same seeds)
        log, _ = simulate_log(rig, LogSpec(HEALTHY_ORDER[i % 4], TRAIN_LOG_S, seed=50_000 + i))
        logs.append((f"train{i}-{HEALTHY_ORDER[i % 4]}", log.actuator(), rig.nameplate.null_V))
    t1 = time.time()
    rows, notes = sensor_sensitivity(fitted, logs)
    return {"rig": name, "commission_s": t1 - t0, "sensitivity_s": time.time() - t1, "notes": notes,
            "faults": [r.to_dict() for r in rows]}


def suite_outcomes(path: Path) -> dict:
    """(rig, fault) -> [detected?] over the suite's nominal-size runs of that sensor fault."""
    doc = json.loads(path.read_text())
    rows = doc["foreign"]["rows"] if "foreign" in doc else doc["rows"]
    out: dict = {}
    for r in rows:
        if r.get("kind") != "fault@1" or not str(r.get("truth", "")).startswith("sensor/"):
            continue
        det = r.get("detected_s") is not None and r["detected_s"] >= r["onset_s"]
        out.setdefault((r["rig"], r["truth"]), []).append(det)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rigs", type=int, default=5)
    ap.add_argument("--train-minutes", type=float, default=3.0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--compare", type=Path, help="a detection.json of `detection.py --suite foreign`")
    ap.add_argument("--out", type=Path, help="write the results as JSON here")
    ap.add_argument("--from-json", type=Path, help="render (and --compare) the results saved by --out, without running")
    args = ap.parse_args()
    if args.from_json:
        results = json.loads(args.from_json.read_text())
        elapsed = None
    else:
        rigs = benchmark_rigs(tuple(range(1, args.rigs + 1)))
        items = [(n, r, args.train_minutes) for n, r in rigs.items()]
        t0 = time.time()
        with Pool(min(args.workers, len(items))) as pool:
            results = pool.map(one_rig, items)
        elapsed = time.time() - t0
    if args.out:
        args.out.write_text(json.dumps(results, indent=1))
    faults = [f["fault"] for f in results[0]["faults"]]
    comm = ", ".join(f"{r['commission_s']:.0f}" for r in results)
    sens = ", ".join(f"{r['sensitivity_s']:.0f}" for r in results)
    took = f"{elapsed:.0f} s" if elapsed is not None else f"saved results ({args.from_json})"
    print(f"`python benchmarks/sensitivity_foreign.py --rigs {len(results)}`: {took} "
          f"(per rig: commissioning {comm} s; sensitivity {sens} s)\n")
    print("Smallest size found in every training log, x the benchmark's nominal size (`>8`: not up to 8 x); "
          "in brackets the median delay [s]; `*` where the report named the channel at that size:\n")
    print("| fault | " + " | ".join(r["rig"] for r in results) + " |")
    print("|---|" + "---|" * len(results))
    by = {r["rig"]: {f["fault"]: f for f in r["faults"]} for r in results}
    for fault in faults:
        cells = []
        for r in results:
            f = by[r["rig"]].get(fault)
            if f is None or f["smallest"] is None:
                cells.append(">8" if f is not None else "-")
                continue
            star = "*" if f["named_channel"] == 1.0 else ""
            cells.append(f"{f['smallest_x_reference']:g}{star} ({f['median_delay_s']:.3g})")
        print(f"| {fault} | " + " | ".join(cells) + " |")
    for r in results:
        for n in r["notes"]:
            print(f"- {r['rig']}: {n}")
    if args.compare:
        seen = suite_outcomes(args.compare)
        agree = total = 0
        lines = []
        for r in results:
            for f in r["faults"]:
                runs = seen.get((r["rig"], f["fault"]))
                if not runs:
                    continue
                predicted = f["smallest"] is not None and f["smallest_x_reference"] <= 1.0
                for det in runs:
                    total += 1
                    agree += det == predicted
                    if det != predicted:
                        lines.append(f"- {r['rig']} {f['fault']}: predicted {'found' if predicted else 'missed'} at nominal, "
                                     f"the suite {'detected' if det else 'missed'} it")
        print(f"\nAgainst the suite's nominal sensor-fault runs ({args.compare}): the prediction held in "
              f"{agree} of {total} runs")
        print("\n".join(lines))


if __name__ == "__main__":
    main()
