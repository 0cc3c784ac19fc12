"""The detection benchmark's foreign suite: pneudiag on plants it was not written from.

    python benchmarks/detection.py --suite foreign [--quick] [--workers 2] [--healthy-hours 10]

Run through ``benchmarks/detection.py`` (which holds the scoring, shared with the own-model
suite). Per randomised rig of ``benchmarks/foreign`` (seeds 1..--foreign-rigs):
  1. commissioning, as a user would: the built-in rig with only the nameplate filled in
     (bore, rod, stroke, supply, valve command range and null), `identify` (the library of
     `pneudiag fit`) and `calibrate` on --train-minutes (3) of healthy logs of mixed
     profiles; a fit that fails is reported (its error, and the rig is then calibrated on
     the nameplate start, as a user left without a fit would run), never a crash;
  2. healthy test logs (fresh seeds, all four profiles) for the false alarms;
  3. faulty logs: every kind of ``foreign.nominal_faults`` at its nominal size in closed
     and in open loop (track + square on odd rigs, track-sine + sine on even ones), and at
     1/2, 1/4, 1/8 of it on one of the two, alternating; abrupt at 8 s of 20 s.
     --quick: nominal sizes on one profile per fault (alternating), 20 min of healthy logs.
Each log is analysed with the fitted rig (``pneudiag.analysis.Analyzer``, as `analyze`).
"""

from __future__ import annotations

import math
import sys
import time
import traceback
from dataclasses import replace

import numpy as np

from detection import analyse_log, command_line, indices, machine, run_tasks, tables_markdown
from foreign import PROFILES, Fault, LogSpec, benchmark_rigs, nominal_faults, simulate_log
from pneudiag.engine.calibrate import commission
from pneudiag.errors import PneudiagError
from pneudiag.fit.identify import identify
from pneudiag.model.params import Rig

FAULT_LOG_S = 20.0
ONSET_S = 8.0
HEALTHY_LOG_S = 300.0
QUICK_HEALTHY_LOG_S = 120.0
TRAIN_LOG_S = 30.0
SCALES = (1.0, 0.5, 0.25, 0.125)
HEALTHY_ORDER = ("track", "square", "track-sine", "sine")  # closed and open loop alternating
TUNING = None  # the detection filter's tuning for commissioning (detection.py --model-error); None: calibrate's choice


def user_start(nameplate) -> Rig:
    """What a user writes down before fitting: the nameplate; the rest from the built-in rig."""
    base = Rig()
    cyl = replace(base.cylinder, bore_diameter_m=nameplate.bore_m, rod_diameter_m=nameplate.rod_m, stroke_m=nameplate.stroke_m)
    valve = replace(base.valve, null_V=nameplate.null_V, command_min_V=nameplate.command_min_V,
                    command_max_V=nameplate.command_max_V)
    supply = replace(base.supply, supply_pressure_Pa=base.supply.atmosphere_Pa + nameplate.supply_gauge_Pa)
    return replace(base, name="start", cylinder=cyl, valve=valve, supply=supply)


def thresholds_summary(calibration: dict) -> dict:
    """The magnitude of a calibration's CUSUM thresholds (h_up, h_down, h_var over residuals)."""
    res = calibration.get("residuals", {})
    hs = {f"{name}:{k}": float(v[f"h_{k}"]) for name, v in res.items() for k in ("up", "down", "var")
          if f"h_{k}" in v and math.isfinite(float(v[f"h_{k}"]))}  # inf: not tested (engine.opening's variance)
    if not hs:
        return {"n": 0}
    vals = np.array(list(hs.values()))
    top = max(hs, key=hs.get)
    tuning = calibration.get("tuning", {})
    return {"n": len(hs), "median": float(np.median(vals)), "max": float(vals.max()), "max_at": top,
            "min": float(vals.min()), "healthy_hours": calibration.get("healthy_hours"),
            "flow_error": tuning.get("flow_error"), "force_error": tuning.get("force_error")}


def fit_foreign(rig, train_minutes: float) -> tuple[Rig | None, dict]:
    """Commission ``rig`` as a user would; returns (fitted rig or None, what happened)."""
    n_logs = max(1, int(round(train_minutes * 60 / TRAIN_LOG_S)))
    logs = []
    for i in range(n_logs):
        log, _ = simulate_log(rig, LogSpec(HEALTHY_ORDER[i % 4], TRAIN_LOG_S, seed=50_000 + i))
        logs.append((f"train{i}", log.actuator()))
    start = user_start(rig.nameplate)
    info = {"nameplate": {k: getattr(rig.nameplate, k) for k in rig.nameplate.__dataclass_fields__},
            "true": rig.summary(), "train_logs": n_logs, "train_s": n_logs * TRAIN_LOG_S}
    tube_v = math.pi / 4 * rig.tube_diameter_m ** 2 * rig.tube_length_m
    # The plant's values in the built-in model's terms, where it has them (for true -> fitted).
    info["true_in_model_terms"] = {
        "load.moving_mass_kg": rig.moving_mass_kg, "load.viscous_friction_N_s_per_m": rig.viscous_N_s_per_m,
        "load.coulomb_friction_N": rig.coulomb_N, "cylinder.dead_volume_p_m3": rig.dead_volume_p_m3 + tube_v,
        "cylinder.dead_volume_n_m3": rig.dead_volume_n_m3 + tube_v, "valve.max_orifice_area_m2": rig.valve_max_area_m2,
        "valve.null_V": rig.null_true_V, "valve.lap": rig.valve_lap, "valve.flow_exponent": rig.valve_exponent,
        "supply.supply_pressure_Pa": rig.regulator_Pa}
    fitted = start
    try:
        fit = identify(logs, start, skip_unusable=True)
        fitted = fit.rig
        info["fit"] = "ok"
        info["parameters"] = {p.key: {"fitted": p.value, "identified": p.identified, "reason": p.reason} for p in fit.parameters}
        info["rejected_logs"] = fit.rejected
        info["fit_notes"] = fit.notes
    except PneudiagError as exc:
        info["fit"] = f"failed: {exc}"
    except Exception as exc:  # a crash of the fit is a finding of the benchmark, not the end of it
        info["fit"] = f"crashed: {type(exc).__name__}: {exc}"
        info["fit_traceback"] = traceback.format_exc(limit=4)
    try:
        fitted, notes = commission([(n, a, rig.nameplate.null_V) for n, a in logs], fitted, source="benchmark fit",
                                   tuning=TUNING)
        info["calibration_notes"] = notes
        info["thresholds"] = thresholds_summary(fitted.calibration)
        return replace(fitted, name=f"fitted-{rig.name}"), info
    except Exception as exc:
        info["calibration"] = f"failed: {type(exc).__name__}: {exc}"
        return None, info


def _run(task) -> dict:
    kind, rig, fitted, spec = task
    log, _ = simulate_log(rig, spec)
    f = spec.faults[0] if spec.faults else None
    truth = None if f is None else (f.label, f.size_si, f.onset_s)
    try:
        return analyse_log(kind, rig.name, fitted, log, spec.profile, spec.seed, truth)
    except Exception as exc:  # the analyser crashing on a log is recorded as an error row
        row = {"kind": kind, "rig": rig.name, "profile": spec.profile, "seed": spec.seed, "status": "error",
               "duration_s": float(log.duration_s), "masked": 0.0, "analysis_s": 0.0,
               "error": f"crashed: {type(exc).__name__}: {exc}"}
        if truth:
            row.update(truth=truth[0], size_si=truth[1], onset_s=truth[2])
        return row


def build_tasks(args, the_rigs: dict, fitted: dict) -> list:
    tasks = []
    usable = [n for n in the_rigs if fitted.get(n) is not None]
    if not usable:
        return tasks
    log_s = QUICK_HEALTHY_LOG_S if args.quick else HEALTHY_LOG_S
    n_healthy = max(1, int(math.ceil(args.healthy_hours * 3600 / log_s / len(usable))))
    for r, name in enumerate(usable):
        rig = the_rigs[name]
        for i in range(n_healthy):
            tasks.append(("healthy", rig, fitted[name], LogSpec(HEALTHY_ORDER[(i + r) % 4], log_s, 70_000 + i)))
        scales = (1.0,) if args.quick else tuple(getattr(args, "sizes", None) or SCALES)
        # Closed loop (track, track-sine) and open loop (square, sine) for every fault; the
        # pair of profiles alternates over rigs, so the suite covers all four.
        pair = (("track", "square"), ("track-sine", "sine"))[r % 2]
        for j, (cls, comp, kind, size) in enumerate(nominal_faults(rig)):
            for k, scale in enumerate(scales):
                if size is None and scale != 1.0:
                    continue
                if args.quick or scale != 1.0 or getattr(args, "fault_profiles", 2) == 1:
                    # one profile, open and closed loop alternating over faults, sizes and rigs
                    profiles = (pair[(j + k) % 2],)
                else:
                    profiles = pair
                for profile in profiles:
                    seed = 80_000 + 1000 * j + 100 * PROFILES.index(profile) + int(64 * scale)
                    fault = Fault(cls, comp, kind, ONSET_S, None if size is None else size * scale)
                    tasks.append((f"fault@{scale:g}", rig, fitted[name], LogSpec(profile, FAULT_LOG_S, seed, (fault,))))
    return tasks


def markdown(ix: dict, fits: dict, args, elapsed: float) -> str:
    lines = [f"Command: `{command_line(args)}`; {elapsed / 60:.0f} min on {machine()}.", "",
             "Rigs (nameplate; what the fit and calibration gave):", "",
             "| rig | bore × stroke [mm] | mass [kg] | incline [°] | supply [bar g] | command [V] | fit | thresholds median / max (at) | healthy alarms |",
             "|---|---|---|---|---|---|---|---|---|"]
    for name, info in fits.items():
        npl, tr = info["nameplate"], info["true"]
        th = info.get("thresholds", {})
        ths = "–" if not th.get("n") else f"{th['median']:.3g} / {th['max']:.3g} ({th['max_at']})"
        fit = info.get("fit", "?")
        if fit == "ok":
            refused = [k.split(".")[1] for k, v in info.get("parameters", {}).items() if not v["identified"]]
            fit = "ok" + (f", kept {', '.join(refused)}" if refused else "")
        if "calibration" in info:
            fit += f"; calibration {info['calibration']}"
        ha = ix.get("per_rig_healthy", {}).get(name)
        ha_s = "–" if ha is None else f"{ha['alarms']} of {ha['logs']}"
        lines.append(f"| {name} | {npl['bore_m'] * 1e3:.0f} × {npl['stroke_m'] * 1e3:.0f} | {tr['moving_mass_kg']:.1f} | "
                     f"{tr['incline_deg']:.0f} | {npl['supply_gauge_Pa'] / 1e5:g} | {npl['command_min_V']:g}..{npl['command_max_V']:g} "
                     f"(null {npl['null_V']:g}) | {fit.replace('|', '/')} | {ths} | {ha_s} |")
    lines += ["", "Fitted against the plant's values where the built-in model has an equivalent (true → fitted; "
              "the plant's load force, Stribeck and static friction, tube lag and polytropic exponent have none):", ""]
    for name, info in fits.items():
        true, par = info.get("true_in_model_terms", {}), info.get("parameters", {})
        items = ", ".join(f"{k.split('.')[1]} {true[k]:.3g}→{par[k]['fitted']:.3g}{'' if par[k]['identified'] else ' (kept)'}"
                          for k in true if k in par)
        lines.append(f"- {name}: {items or info.get('fit', '?')}")
    lines.append("")
    lines += tables_markdown(ix)
    return "\n".join(lines) + "\n"


def foreign_suite(args) -> tuple[dict, str]:
    """Fit, generate, analyse and score the foreign suite: (saved document, markdown)."""
    t0 = time.time()
    the_rigs = benchmark_rigs(tuple(range(1, args.foreign_rigs + 1)))
    fitted, fits = {}, {}
    for name, rig in the_rigs.items():
        print(f"foreign: commissioning rig {name} ({rig.nameplate.bore_m * 1e3:.0f} mm bore, "
              f"{rig.nameplate.stroke_m * 1e3:.0f} mm stroke)", file=sys.stderr)
        fitted[name], fits[name] = fit_foreign(rig, args.train_minutes)
        print(f"  fit: {fits[name].get('fit')}; thresholds {fits[name].get('thresholds', {})}", file=sys.stderr)
    tasks = build_tasks(args, the_rigs, fitted)
    print(f"foreign: {len(tasks)} logs to simulate and analyse", file=sys.stderr)
    rows = run_tasks(_run, tasks, args.workers, t0, "foreign ")
    ix = indices(rows)
    elapsed = time.time() - t0
    return {"indices": ix, "fits": fits, "rows": rows, "elapsed_s": elapsed}, markdown(ix, fits, args, elapsed)
