"""Which of the independent plant's physics costs pneudiag its accuracy: one part made ideal at a time.

    python benchmarks/ablation_foreign.py [--rigs 1 2 5] [--variants base tube supply ...] [--out FILE]

Per rig of ``benchmarks/foreign`` and per variant (the plant with some part of its physics
replaced by the ideal the model assumes), commission as the detection benchmark does (fit and
calibrate on 3 min of healthy logs: ``detection_foreign.fit_foreign``), then analyse fresh
healthy logs (one 120 s log of each profile) and a few nominal faults the foreign suite misses.
Reported per (rig, variant): the flow and force error the calibration chose, the median
threshold, how close the healthy logs came to an alarm (largest statistic / threshold), and
what was detected of the faults. A part whose removal lowers the chosen flow error and the
healthy peaks is model error worth modelling.

Variants: parts joined by '+' (``tube+supply``), ``all`` (every part), ``all-X`` (every part but X):
  base      the plant as the benchmark has it
  tube      no tube resistance between valve and chamber (its volume joins the chamber's)
  supply    no supply droop (the valve sees the regulator's pressure whatever the flow)
  dynamics  a fast spool (1 kHz) and accelerometer (5 kHz)
  friction  no Stribeck breakaway or pressure-dependent seal friction (Coulomb + viscous only)
  leak      no clearance leakage at the valve's edges and no healthy seal bypass
  sensors   20-bit ADCs on every channel and the command (no quantisation to speak of)
  valve     a linear, zero-lap metering edge (flow exponent 1)
  poly      isothermal chambers (polytropic exponent 1.0)
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

ROOT = Path(__file__).resolve().parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT.parent))

from detection import analyse_log, machine  # noqa: E402
from detection_foreign import HEALTHY_ORDER, fit_foreign  # noqa: E402
from foreign import Fault, LogSpec, make_rig, nominal_faults, simulate_log  # noqa: E402

PARTS = ("tube", "supply", "dynamics", "friction", "leak", "sensors", "valve", "poly")
FAULTS = ("leakage/chamber_p/external", "leakage/piston_seal/internal", "valve/valve/gain_loss", "sensor/position/bias")


def parts_of(name: str) -> tuple[str, ...]:
    if name == "base":
        return ()
    if name.startswith("all"):
        drop = [p for p in name[3:].split("-") if p]
        parts = tuple(p for p in PARTS if p not in drop)
    else:
        drop, parts = [], tuple(name.split("+"))
    bad = [p for p in (*parts, *drop) if p not in PARTS]
    if bad:
        raise SystemExit(f"unknown part {bad[0]!r} (one of {', '.join(PARTS)}, base, all, all-PART)")
    return parts


def variant(rig, name: str):
    parts = parts_of(name)
    out = replace(rig, idealised=tuple(p for p in parts if p in ("tube", "supply")))
    if "dynamics" in parts:
        out = replace(out, spool_hz=1000.0, spool_damping=0.7, accel_hz=5000.0)
    if "friction" in parts:
        out = replace(out, static_N=rig.coulomb_N, friction_per_Pa=0.0)
    if "leak" in parts:
        out = replace(out, valve_clearance_C=0.0, seal_leak_C=0.0)
    if "sensors" in parts:
        out = replace(out, position_bits=20, pressure_bits=20, accel_bits=20, command_bits=20)
    if "valve" in parts:
        out = replace(out, valve_lap=0.0, valve_exponent=1.0)
    if "poly" in parts:
        out = replace(out, polytropic=1.0)
    return out


def run_one(seed: int, name: str) -> dict:
    rig = variant(make_rig(seed), name)
    t0 = time.perf_counter()
    fitted, info = fit_foreign(rig, 3.0)
    row = {"rig": rig.name, "variant": name, "fit": info.get("fit"), "thresholds": info.get("thresholds"),
           "fit_s": round(time.perf_counter() - t0, 1)}
    if fitted is None:
        row["error"] = info.get("calibration")
        return row
    tuning = fitted.calibration.get("tuning", {})
    row["flow_error"], row["force_error"] = tuning.get("flow_error"), tuning.get("force_error")
    peaks = []
    for i, profile in enumerate(HEALTHY_ORDER):
        log, _ = simulate_log(rig, LogSpec(profile, 120.0, 70_000 + i))
        r = analyse_log("healthy", rig.name, fitted, log, profile, 70_000 + i, None)
        peaks.append({"profile": profile, "status": r["status"], "peak_ratio": r.get("peak_ratio"),
                      "peak_statistic": r.get("peak_statistic"), "found": r.get("found")})
    row["healthy"] = peaks
    faults = []
    for j, (cls, comp, kind, size) in enumerate(nominal_faults(rig)):
        label = f"{cls}/{comp}/{kind}"
        if label not in FAULTS:
            continue
        for profile in ("track", "square"):
            fault = Fault(cls, comp, kind, 8.0, size)
            log, _ = simulate_log(rig, LogSpec(profile, 20.0, 80_000 + 1000 * j, (fault,)))
            r = analyse_log("fault", rig.name, fitted, log, profile, 0, (label, size, 8.0))
            faults.append({"truth": label, "profile": profile, "found": r.get("found"),
                           "delay_s": None if "detected_s" not in r else round(r["detected_s"] - 8.0, 3)})
    row["faults"] = faults
    row["total_s"] = round(time.perf_counter() - t0, 1)
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rigs", type=int, nargs="+", default=[1, 2, 5])
    ap.add_argument("--variants", nargs="+", default=["base", "all", "tube", "supply", "dynamics", "friction"])
    ap.add_argument("--out", default="ablation_foreign.jsonl", help="one JSON line per (rig, variant), appended as each ends")
    args = ap.parse_args()
    print(f"# {machine()}", flush=True)
    with open(args.out, "a") as f:
        for name in args.variants:
            for seed in args.rigs:
                row = run_one(seed, name)
                f.write(json.dumps(row) + "\n")
                f.flush()
                h = row.get("healthy", [])
                worst = max((p["peak_ratio"] or 0.0 for p in h), default=float("nan"))
                det = sum(1 for x in row.get("faults", []) if x["found"] and x["delay_s"] is not None and x["delay_s"] >= 0)
                print(f"f{seed} {name:>10}: flow_error {row.get('flow_error')} force_error {row.get('force_error')} "
                      f"median h {row.get('thresholds', {}).get('median', float('nan')):.3g} healthy peak {worst:.2f} "
                      f"alarmed {sum(p['status'] != 'healthy' for p in h)}/{len(h)} faults {det}/{len(row.get('faults', []))} "
                      f"({row.get('total_s')} s)", flush=True)


if __name__ == "__main__":
    main()
