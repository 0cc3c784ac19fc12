"""Detection quality on simulated suites that pneudiag was not tuned on.

    python benchmarks/detection.py [--suite foreign|own|both] [--quick] [--workers 2]
                                   [--healthy-hours 10] [--out DIR] [--q-velocity-isolation Q]
    python benchmarks/detection.py --suite foreign --quick     # a change judged in minutes

Two suites, scored by the same code (``indices``), the foreign one first:
  foreign  plants of ``benchmarks/foreign``, written independently of pneudiag's model, so
           the figures include model error (``detection_foreign.py`` says how it is run);
  own      the rigs below, simulated with pneudiag's own model (no model error).

Own suite: for each of three rigs that differ in bore, stroke, moving mass, supply and valve size:
  1. healthy training logs (their own seeds) are fitted as a user would: `identify` (the
     library of `pneudiag fit`) from the built-in rig with the nameplate geometry and the
     supply filled in (what a user knows), then `calibrate` on the same logs;
  2. healthy test logs with fresh seeds, open and closed loop, for the false-alarm figure;
  3. faulty logs with fresh seeds: every fault kind of CONTRACT §3 that the simulator and
     the default rules cover, at its nominal size (the targets of issue #3) and at 1/2,
     1/4 and 1/8 of it for the smallest detectable size, abrupt, open and closed loop.
Each log is analysed with the fitted rig (`pneudiag.analysis.Analyzer`, as `analyze`).

Indices (after the DAMADICS actuator benchmark): detection rate (a run is detected when an
alarm is raised at or after the onset), false detection (an alarm before the onset, or on a
healthy log; healthy alarms are also counted per hour, and how close each rig's healthy logs
came to an alarm: the largest statistic / threshold), detection time (alarm - onset),
isolation rates (class, component, kind right among detected faults) and a confusion
matrix of the reported labels. Results: DIR/detection.json and DIR/detection.md (the
tables copied into BENCHMARKS.md).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from collections import defaultdict
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from pathlib import Path

import numpy as np

from pneudiag.analysis import Analyzer
from pneudiag.engine.calibrate import commission
from pneudiag.engine.generator import FilterTuning
from pneudiag.engine.rules import load_rules
from pneudiag.fit.identify import identify
from pneudiag.model.params import Cylinder, Load, Rig, Supply, Valve
from pneudiag.sim.faultspec import FaultSpec
from pneudiag.sim.simulate import SimConfig, simulate

RATE_HZ = 1000.0
FAULT_LOG_S = 20.0
ONSET_S = 8.0
HEALTHY_LOG_S = 300.0
PROFILES = ("track", "track-sine", "square")


def rigs() -> dict[str, Rig]:
    """The seed rig and two others: a larger, slower axis and a small, fast one."""
    seed = Rig()
    large = Rig(
        name="large", description="50 mm bore, 300 mm stroke, 4 kg, 7 bar, MPYE-5-1/8 LF class valve",
        cylinder=Cylinder(bore_diameter_m=0.05, rod_diameter_m=0.02, stroke_m=0.3, dead_volume_p_m3=2.0e-5,
                          dead_volume_n_m3=2.4e-5),
        load=Load(moving_mass_kg=4.0, viscous_friction_N_s_per_m=90.0, coulomb_friction_N=15.0),
        valve=Valve(max_orifice_area_m2=4.0e-6, null_leak_area_m2=4.0e-8),
        supply=Supply(supply_pressure_Pa=801_325.0),
    )
    small = Rig(
        name="small", description="25 mm bore, 100 mm stroke, 0.6 kg, 5 bar, small valve",
        cylinder=Cylinder(bore_diameter_m=0.025, rod_diameter_m=0.01, stroke_m=0.1, dead_volume_p_m3=5e-6,
                          dead_volume_n_m3=6e-6),
        load=Load(moving_mass_kg=0.6, viscous_friction_N_s_per_m=20.0, coulomb_friction_N=4.0),
        valve=Valve(max_orifice_area_m2=1.0e-6, null_leak_area_m2=1.0e-8),
        supply=Supply(supply_pressure_Pa=601_325.0),
    )
    return {"seed": seed, "large": large, "small": small}


def nominal_faults(rig: Rig) -> list[tuple[str, str, str, float | None]]:
    """(class, component, kind, nominal size in SI) — issue #3's nominal sizes where it names one."""
    leak = 0.05 * rig.valve.max_orifice_area_m2  # 5 % of the valve's full opening
    null = 0.05 * (rig.valve.command_max_V - rig.valve.command_min_V)  # 5 % of the command range
    pos_bias = 0.01 * rig.cylinder.stroke_m  # 1 % of the stroke
    out = [
        ("sensor", "position", "bias", pos_bias), ("sensor", "pressure_p", "bias", 30e3),
        ("sensor", "pressure_n", "bias", -30e3), ("sensor", "acceleration", "bias", 3.0),
        ("sensor", "position", "stuck", None), ("sensor", "pressure_p", "stuck", None),
        ("sensor", "pressure_n", "stuck", None), ("sensor", "acceleration", "stuck", None),
        ("sensor", "position", "drift", pos_bias / 5), ("sensor", "pressure_p", "drift", 6e3),
        ("sensor", "pressure_p", "gain", 0.1), ("sensor", "acceleration", "gain", 0.3),
        ("sensor", "pressure_n", "noise", 5e3), ("sensor", "position", "noise", 10 * rig.sensors.position_noise_m),
        ("sensor", "pressure_p", "dropout", 0.2), ("sensor", "position", "dropout", 0.2),
        ("valve", "valve", "gain_loss", 0.3), ("valve", "valve", "null_shift", null), ("valve", "valve", "stuck", None),
        ("leakage", "chamber_p", "external", leak), ("leakage", "chamber_n", "external", leak),
        ("leakage", "piston_seal", "internal", leak),
        ("supply", "supply", "pressure_drop", 100e3), ("friction", "cylinder", "increase", 1.0),
    ]
    return out


def healthy_config(i: int, length_s: float, seed: int) -> SimConfig:
    profile = PROFILES[i % len(PROFILES)]
    return SimConfig(profile=profile, duration_s=length_s, rate_hz=RATE_HZ, seed=seed,
                     frequency_hz={"track": 0.4, "track-sine": 0.3}.get(profile, 0.5),
                     start_position=0.3 + 0.4 * ((i * 7) % 10) / 10)


def user_start(true_rig: Rig) -> Rig:
    """What a user writes down before fitting: the nameplate (bore, rod, stroke) and the
    supply they set; everything else (valve, friction, mass, dead volumes, noise) from the
    built-in rig, for `fit` to identify."""
    base = Rig()
    c = true_rig.cylinder
    cyl = replace(base.cylinder, bore_diameter_m=c.bore_diameter_m, rod_diameter_m=c.rod_diameter_m, stroke_m=c.stroke_m)
    return replace(base, name=f"start-{true_rig.name}", cylinder=cyl, supply=true_rig.supply)


def fit_rig(true_rig: Rig, n_logs: int, length_s: float, tuning: FilterTuning | None = None) -> tuple[Rig, dict]:
    """What a user does: fit the built-in rig to healthy logs of their machine, then calibrate."""
    logs = []
    for i in range(n_logs):
        log, _ = simulate(true_rig, healthy_config(i, length_s, seed=50_000 + 100 * i))
        logs.append((f"train{i}", log.actuator()))
    fit = identify(logs, user_start(true_rig), skip_unusable=True)
    fitted, _ = commission([(n, a, None) for n, a in logs], fit.rig, source="benchmark fit", tuning=tuning)
    fitted = replace(fitted, name=f"fitted-{true_rig.name}")
    summary = {p.key: {"true": _rig_value(true_rig, p.key), "fitted": p.value, "identified": p.identified}
               for p in fit.parameters}
    return fitted, summary


def _rig_value(rig: Rig, key: str):
    section, field = key.split(".")
    return getattr(getattr(rig, section), field, float("nan"))  # derived rows (K) are not rig fields


def _run(task):
    """Simulate one log and analyse it; returns the facts the indices need."""
    kind, rig_name, true_rig, fitted, cfg, fault = task
    log, _ = simulate(true_rig, cfg)
    truth = None if fault is None else (f"{fault.cls}/{fault.component}/{fault.kind}", fault.size_si, fault.onset_s)
    return analyse_log(kind, rig_name, fitted, log, cfg.profile, cfg.seed, truth)


def analyse_log(kind: str, rig_name: str, fitted: Rig, log, profile: str, seed: int,
                truth: tuple[str, float | None, float] | None) -> dict:
    """Analyse one simulated log with the fitted rig, as `analyze` does; the facts the indices
    need. ``truth``: (class/component/kind, size in SI, onset s) of the injected fault, or None."""
    analyzer = Analyzer(fitted, load_rules(), keep_traces=kind == "healthy")
    t0 = time.perf_counter()
    res = list(analyzer.analyze_log(log, "bench"))[0]
    elapsed = time.perf_counter() - t0
    out = {"kind": kind, "rig": rig_name, "profile": profile, "seed": seed, "status": res.status,
           "duration_s": res.duration_s, "masked": res.masked_fraction, "analysis_s": elapsed, "error": res.error}
    if res.traces is not None:
        # How close the healthy log came to an alarm: the largest statistic / threshold.
        tr = res.traces
        ratio, stat = max((float(np.max(v)) / tr.thresholds[k], k) for k, v in tr.statistics.items())
        out.update(peak_ratio=ratio, peak_statistic=stat)
    if truth is not None:
        out.update(truth=truth[0], size_si=truth[1], onset_s=truth[2])
    if res.faults:
        f = res.faults[0]
        out.update(found=f"{f.cls}/{f.component}/{f.kind}", detected_s=f.detected_s, onset_est_s=f.onset_s,
                   magnitude=f.magnitude, unit=f.unit, confidence=f.confidence,
                   alternatives=[f"{a.cls}/{a.component}/{a.kind}" for a in f.alternatives])
    return out


def build_tasks(args, fitted: dict[str, Rig]) -> list:
    tasks = []
    all_rigs = rigs()
    n_healthy = max(1, int(round(args.healthy_hours * 3600 / HEALTHY_LOG_S / len(all_rigs))))
    for r, (name, rig) in enumerate(all_rigs.items()):
        for i in range(n_healthy):
            tasks.append(("healthy", name, rig, fitted[name], healthy_config(i, HEALTHY_LOG_S, 70_000 + 1000 * r + i), None))
        scales = (1.0,) if args.quick else (1.0, 0.5, 0.25, 0.125)
        seeds = 1 if args.quick else 2
        for cls, comp, kind, size in nominal_faults(rig):
            for scale in scales:
                if size is None and scale != 1.0:
                    continue
                for p, profile in enumerate(PROFILES if scale == 1.0 else ("track",)):
                    for s in range(seeds):
                        seed = 80_000 + 10_000 * r + 100 * p + s + int(1000 * scale)
                        fault = FaultSpec(cls, comp, kind, ONSET_S, None if size is None else size * scale)
                        cfg = SimConfig(profile=profile, duration_s=FAULT_LOG_S, rate_hz=RATE_HZ, seed=seed, faults=(fault,),
                                        frequency_hz={"track": 0.4, "track-sine": 0.3}.get(profile, 0.5))
                        tasks.append((f"fault@{scale:g}", name, rig, fitted[name], cfg, fault))
    return tasks


# The faults issue #3 sets its detection target on (>= 98 % at nominal size, median delay < 0.5 s).
TARGET_FAULTS = {
    "sensor/position/bias", "sensor/pressure_p/bias", "sensor/pressure_n/bias", "sensor/acceleration/bias",
    "valve/valve/gain_loss", "valve/valve/null_shift", "leakage/chamber_p/external", "leakage/chamber_n/external",
    "leakage/piston_seal/internal", "sensor/position/stuck", "sensor/pressure_p/stuck", "sensor/pressure_n/stuck",
    "sensor/acceleration/stuck", "valve/valve/stuck",
}


def _subset(rows: list[dict]) -> dict:
    det = [r for r in rows if "detected_s" in r and r["detected_s"] >= r["onset_s"]]
    return {"runs": len(rows), "detected": len(det), "detection_rate": len(det) / len(rows) if rows else None,
            "median_delay_s": float(np.median([r["detected_s"] - r["onset_s"] for r in det])) if det else None,
            "class_rate": (sum(r["found"].split("/")[0] == r["truth"].split("/")[0] for r in det) / len(det)) if det else None,
            "component_rate": (sum(r["found"].split("/")[:2] == r["truth"].split("/")[:2] for r in det) / len(det)) if det else None}


def indices(rows: list[dict]) -> dict:
    healthy = [r for r in rows if r["kind"] == "healthy"]
    hours = sum(r["duration_s"] * (1 - r["masked"]) for r in healthy) / 3600
    false_alarms = sum(r["status"] == "faulty" for r in healthy)
    # The part of a faulty log before its onset is healthy operation too; an alarm there is a false one.
    faulty = [r for r in rows if r["kind"].startswith("fault")]
    pre_onset_hours = sum(min(r["onset_s"], r["duration_s"]) for r in faulty) / 3600
    early_alarms = sum("detected_s" in r and r["detected_s"] < r["onset_s"] for r in faulty)
    per_kind = defaultdict(list)
    for r in rows:
        if r["kind"].startswith("fault"):
            per_kind[(r["truth"], float(r["kind"].split("@")[1]))].append(r)
    table = {}
    for (truth, scale), runs in sorted(per_kind.items()):
        det = [r for r in runs if "detected_s" in r and r["detected_s"] >= r["onset_s"]]
        early = [r for r in runs if "detected_s" in r and r["detected_s"] < r["onset_s"]]
        delays = [r["detected_s"] - r["onset_s"] for r in det]
        cls_ok = [r for r in det if r["found"].split("/")[0] == truth.split("/")[0]]
        comp_ok = [r for r in det if r["found"].split("/")[:2] == truth.split("/")[:2]]
        kind_ok = [r for r in det if r["found"] == truth]
        table[f"{truth}@{scale:g}"] = {
            "truth": truth, "scale": scale, "runs": len(runs), "detected": len(det), "early_alarm": len(early),
            "detection_rate": len(det) / len(runs), "median_delay_s": float(np.median(delays)) if delays else None,
            "class_rate": len(cls_ok) / len(det) if det else None, "component_rate": len(comp_ok) / len(det) if det else None,
            "kind_rate": len(kind_ok) / len(det) if det else None,
            "in_alternatives_rate": (sum(r["found"] == truth or truth in r.get("alternatives", []) for r in det) / len(det)) if det else None,
        }
    nominal = [r for r in rows if r["kind"] == "fault@1"]
    det_nom = [r for r in nominal if "detected_s" in r and r["detected_s"] >= r["onset_s"]]
    confusion = defaultdict(lambda: defaultdict(int))
    for r in nominal:
        confusion[r["truth"]][r.get("found", "not detected") if r in det_nom else ("early alarm" if "detected_s" in r else "not detected")] += 1
    smallest = {}
    for truth in {r["truth"] for r in rows if "truth" in r}:
        ok = [v["scale"] for v in table.values() if v["truth"] == truth and v["detection_rate"] >= 0.9]
        smallest[truth] = min(ok) if ok else None
    closest = {}
    for r in healthy:
        if "peak_ratio" in r and r["peak_ratio"] > closest.get(r["rig"], {}).get("ratio", -1.0):
            closest[r["rig"]] = {"ratio": r["peak_ratio"], "statistic": r["peak_statistic"], "seed": r["seed"]}
    return {
        "target_faults": _subset([r for r in nominal if r["truth"] in TARGET_FAULTS]),
        "healthy_closest_approach": closest,
        "healthy_hours": hours, "healthy_logs": len(healthy), "healthy_false_alarms": false_alarms,
        "false_alarms_per_100h": false_alarms / hours * 100 if hours else None,
        "healthy_alarm_fraction": false_alarms / len(healthy) if healthy else None,
        "pre_onset_hours": pre_onset_hours, "early_alarms": early_alarms,
        "false_alarms_per_hour_all": ((false_alarms + early_alarms) / (hours + pre_onset_hours)
                                      if hours + pre_onset_hours else None),
        "analysis_errors": sum(r["status"] == "error" for r in rows),
        "per_rig_healthy": {rig: {"logs": sum(r["rig"] == rig for r in healthy),
                                  "alarms": sum(r["rig"] == rig and r["status"] == "faulty" for r in healthy)}
                            for rig in sorted({r["rig"] for r in healthy})},
        "nominal_detection_rate": len(det_nom) / len(nominal) if nominal else None,
        "nominal_median_delay_s": float(np.median([r["detected_s"] - r["onset_s"] for r in det_nom])) if det_nom else None,
        "nominal_class_rate": (sum(r["found"].split("/")[0] == r["truth"].split("/")[0] for r in det_nom) / len(det_nom)) if det_nom else None,
        "nominal_component_rate": (sum(r["found"].split("/")[:2] == r["truth"].split("/")[:2] for r in det_nom) / len(det_nom)) if det_nom else None,
        "nominal_kind_rate": (sum(r["found"] == r["truth"] for r in det_nom) / len(det_nom)) if det_nom else None,
        "per_kind": table, "confusion": {k: dict(v) for k, v in confusion.items()},
        "smallest_detectable_scale": smallest,
    }


def machine() -> str:
    cpu = next((line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo") if line.startswith("model name")), "?")
    return f"{os.cpu_count()} cores ({cpu}), Python {platform.python_version()}"


def command_line(args) -> str:
    iso = f" --q-velocity-isolation {args.q_velocity_isolation:g}" if getattr(args, "q_velocity_isolation", None) else ""
    suite = f" --suite {args.suite}" if getattr(args, "suite", None) else ""
    if getattr(args, "sizes", None):
        suite += " --sizes " + ",".join(f"{x:g}" for x in args.sizes)
    if getattr(args, "fault_profiles", 2) != 2:
        suite += f" --fault-profiles {args.fault_profiles}"
    if getattr(args, "cusum_clip", None) is not None:
        suite += f" --cusum-clip {args.cusum_clip:g}"
    if getattr(args, "max_tail_shape", None) is not None:
        suite += f" --max-tail-shape {args.max_tail_shape:g}"
    if getattr(args, "model_error", None) is not None:
        suite += " --model-error " + ",".join(f"{v:g}" for v in args.model_error)
    if getattr(args, "opening", None) is not None:
        suite += " --opening" if args.opening else " --no-opening"
    if getattr(args, "balance", None) is not None:
        suite += " --balance" if args.balance else " --no-balance"
    return (f"python benchmarks/detection.py{suite}{' --quick' if args.quick else ''} --workers {args.workers} "
            f"--healthy-hours {args.healthy_hours:g}{iso}")


def _pct(v) -> str:
    return "–" if v is None else f"{100 * v:.0f} %"


def tables_markdown(ix: dict) -> list[str]:
    """The indices as the lines and tables BENCHMARKS.md shows (shared by both suites)."""
    pct = _pct
    tf = ix["target_faults"]
    lines = [f"- healthy: {ix['healthy_hours']:.1f} h of operation (unmasked) in {ix['healthy_logs']} logs, "
             f"**{ix['healthy_false_alarms']} false alarms** ({ix['false_alarms_per_100h'] or 0:.2f} per 100 h"
             + (f", on {pct(ix['healthy_alarm_fraction'])} of the healthy logs" if ix.get("healthy_alarm_fraction") is not None else "")
             + "); closest approach of a healthy statistic to its threshold, per rig: "
             + (", ".join(f"{rig} {c['ratio']:.2f} ({c['statistic']}, seed {c['seed']})"
                          for rig, c in ix.get("healthy_closest_approach", {}).items()) or "not recorded")]
    if "pre_onset_hours" in ix:
        all_rate = ix["false_alarms_per_hour_all"]
        lines.append(f"- with the {ix['pre_onset_hours']:.1f} h before the onsets of the faulty logs: {ix['early_alarms']} early "
                     f"alarms; all false alarms {'–' if all_rate is None else f'{all_rate:.2f}'} per hour of healthy operation"
                     + (f"; {ix['analysis_errors']} logs could not be analysed" if ix.get("analysis_errors") else ""))
    lines += [
        f"- nominal faults: detected **{pct(ix['nominal_detection_rate'])}**, median delay "
        f"**{ix['nominal_median_delay_s'] if ix['nominal_median_delay_s'] is None else round(ix['nominal_median_delay_s'], 3)} s**; "
        f"of the detected: class right {pct(ix['nominal_class_rate'])}, component right "
        f"{pct(ix['nominal_component_rate'])}, kind right {pct(ix['nominal_kind_rate'])}",
        f"- the faults issue #3 names (biases, gain loss, null shift, leaks, stuck sensors and spool), nominal size: "
        f"detected **{pct(tf['detection_rate'])}** of {tf['runs']}, median delay "
        f"**{'–' if tf['median_delay_s'] is None else format(tf['median_delay_s'], '.3f')} s**; class right {pct(tf['class_rate'])}, "
        f"component right {pct(tf['component_rate'])}", "",
        "| fault | size × nominal | runs | detected | early alarm | median delay [s] | class | component | kind | truth in alternatives |",
        "|---|---|---|---|---|---|---|---|---|---|"]
    for key, v in ix["per_kind"].items():
        d = "–" if v["median_delay_s"] is None else f"{v['median_delay_s']:.3f}"
        lines.append(f"| {v['truth']} | {v['scale']:g} | {v['runs']} | {pct(v['detection_rate'])} | {v['early_alarm']} | {d} | "
                     f"{pct(v['class_rate'])} | {pct(v['component_rate'])} | {pct(v['kind_rate'])} | {pct(v['in_alternatives_rate'])} |")
    lines += ["", "Smallest size (× nominal) detected in ≥ 90 % of runs:", ""]
    for truth, s in sorted(ix["smallest_detectable_scale"].items()):
        lines.append(f"- {truth}: {'not reached at nominal' if s is None else f'{s:g} × nominal'}")
    lines += ["", "Confusion matrix, nominal size (rows: injected; columns: reported):", ""]
    cols = sorted({c for row in ix["confusion"].values() for c in row})
    lines.append("| injected \\ reported | " + " | ".join(cols) + " |")
    lines.append("|---|" + "---|" * len(cols))
    for truth, row in sorted(ix["confusion"].items()):
        lines.append(f"| {truth} | " + " | ".join(str(row.get(c, "")) for c in cols) + " |")
    return lines


def markdown(ix: dict, fits: dict, args, elapsed: float) -> str:
    lines = [f"Command: `{command_line(args)}`; {elapsed / 60:.0f} min on {machine()}.", ""]
    lines += tables_markdown(ix)
    lines += ["", "Fitted parameters (true → fitted) per rig:", ""]
    for rig, params in fits.items():
        items = ", ".join(f"{k.split('.')[1]} {v['true']:.3g}→{v['fitted']:.3g}{'' if v['identified'] else ' (kept)'}"
                          for k, v in params.items())
        lines.append(f"- {rig}: {items}")
    return "\n".join(lines) + "\n"


def run_tasks(fn, tasks: list, workers: int, t0: float, label: str = "") -> list[dict]:
    """``fn`` over ``tasks`` in a process pool, with progress on standard error."""
    rows = []
    with ProcessPoolExecutor(max_workers=workers) as pool:
        for i, row in enumerate(pool.map(fn, tasks, chunksize=4)):
            rows.append(row)
            if i % 50 == 0:
                print(f"  {label}{i}/{len(tasks)} ({time.time() - t0:.0f} s)", file=sys.stderr)
    return rows


def own_suite(args) -> tuple[dict, str]:
    """The suite simulated with pneudiag's own model: (saved document, markdown)."""
    t0 = time.time()
    tuning = None if args.q_velocity_isolation is None else FilterTuning(q_velocity_isolation=args.q_velocity_isolation)
    fitted, fits = {}, {}
    for name, rig in rigs().items():
        print(f"fitting rig {name}", file=sys.stderr)
        fitted[name], fits[name] = fit_rig(rig, args.train_logs, 120.0, tuning)
    tasks = build_tasks(args, fitted)
    print(f"{len(tasks)} logs to simulate and analyse", file=sys.stderr)
    rows = run_tasks(_run, tasks, args.workers, t0, "own ")
    ix = indices(rows)
    elapsed = time.time() - t0
    return {"indices": ix, "fits": fits, "rows": rows, "elapsed_s": elapsed}, markdown(ix, fits, args, elapsed)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--suite", choices=("foreign", "own", "both"), default="both",
                    help="foreign: the independent plant (benchmarks/foreign); own: pneudiag's own model; both (default)")
    ap.add_argument("--quick", action="store_true", help="nominal sizes, one seed, few profiles: a smoke run of a few minutes")
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--healthy-hours", type=float, default=None,
                    help="hours of healthy test logs per suite (default 10; 20 min with --quick)")
    ap.add_argument("--train-logs", type=int, default=15, help="own suite: healthy 120 s logs per rig for fit (30 min)")
    ap.add_argument("--train-minutes", type=float, default=3.0, help="foreign suite: minutes of healthy logs per rig for fit")
    ap.add_argument("--foreign-rigs", type=int, default=5, help="foreign suite: how many randomised rigs (seeds 1..N)")
    ap.add_argument("--sizes", type=lambda v: tuple(float(x) for x in v.split(",")), default=None,
                    help="foreign suite: fault sizes x nominal, comma-separated (default 1,0.5,0.25,0.125)")
    ap.add_argument("--fault-profiles", type=int, choices=(1, 2), default=2,
                    help="foreign suite: nominal faults on both loop types (2) or one profile, alternating (1)")
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results"))
    ap.add_argument("--q-velocity-isolation", type=float,
                    help="velocity process noise of the isolation filters, (m/s)^2/s (default: FilterTuning's); "
                    "1e-5, detection's value, shows what the separate value buys")
    ap.add_argument("--cusum-clip", type=float,
                    help="the CUSUMs' clip of each normalised sample (default: engine.evaluate.CLIP), for "
                    "comparing it by measurement; set before the pool forks, so the workers share it")
    ap.add_argument("--max-tail-shape", type=float,
                    help="the cap on the thresholds' generalised Pareto shape (default: engine.evaluate.MAX_TAIL_SHAPE), "
                    "likewise for comparing it by measurement")
    ap.add_argument("--model-error", type=lambda v: tuple(float(x) for x in v.split(",")), metavar="FLOW,FORCE",
                    help="foreign suite: hold the detection filter's relative flow and force errors at these "
                    "(non-zero) values instead of choosing them by likelihood on the commissioning logs")
    ap.add_argument("--opening", action=argparse.BooleanOptionalAction, default=None,
                    help="calibrate the pressure residuals' test against the commanded opening, or not "
                    "(engine.opening; default: engine.calibrate.OPENING_DEFAULT, on)")
    ap.add_argument("--balance", action=argparse.BooleanOptionalAction, default=None,
                    help="calibrate the test of the chambers' balance, or not (engine.balance; default: "
                    "engine.calibrate.BALANCE_DEFAULT, on)")
    ap.add_argument("--from-json", type=Path, help="re-render DIR/detection.md from a saved detection.json")
    args = ap.parse_args()
    from pneudiag.engine import evaluate

    if args.cusum_clip is not None:
        evaluate.CLIP = args.cusum_clip
    if args.max_tail_shape is not None:
        evaluate.MAX_TAIL_SHAPE = args.max_tail_shape
    if args.opening is not None:
        from pneudiag.engine import calibrate

        calibrate.OPENING_DEFAULT = args.opening
    if args.balance is not None:
        from pneudiag.engine import calibrate

        calibrate.BALANCE_DEFAULT = args.balance
    if args.model_error is not None:
        import detection_foreign

        flow, force = args.model_error
        detection_foreign.TUNING = FilterTuning(flow_error=flow, force_error=force)
    if args.healthy_hours is None:
        args.healthy_hours = 1 / 3 if args.quick else 10.0
    if args.from_json:
        saved = json.loads(args.from_json.read_text())
        suites = saved if "indices" not in saved else {"own": saved}
        for name, doc in suites.items():
            if name == "foreign":
                import detection_foreign
                print(detection_foreign.markdown(indices(doc["rows"]), doc["fits"], args, doc.get("elapsed_s", float("nan"))))
            else:
                print(markdown(indices(doc["rows"]), doc["fits"], args, doc.get("elapsed_s", float("nan"))))
        return
    docs, parts = {}, []
    args.out.mkdir(parents=True, exist_ok=True)

    def save():  # after each suite, so a long run keeps what it has measured
        (args.out / "detection.json").write_text(json.dumps(docs, indent=1, default=float))
        (args.out / "detection.md").write_text("\n".join(parts))

    if args.suite in ("foreign", "both"):
        import detection_foreign  # benchmarks/ is on the path when this script runs
        docs["foreign"], md = detection_foreign.foreign_suite(args)
        parts.append("## Independent plants (benchmarks/foreign)\n\n" + md)
        save()
    if args.suite in ("own", "both"):
        docs["own"], md = own_suite(args)
        parts.append("## pneudiag's own model\n\n" + md)
        save()
    print("\n".join(parts))


if __name__ == "__main__":
    main()
