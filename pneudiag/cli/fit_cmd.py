"""`pneudiag fit`: identify a rig's parameters (and detection thresholds) from healthy logs."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Optional

import typer
from rich.table import Table

from ..errors import EXIT_INPUT_ERROR, EXIT_USAGE, LogError, UsageError
from .app import app, guarded
from .common import (DELIMITER_OPTION, MAP_OPTION, NO_HEADER_OPTION, THOUSANDS_OPTION, TOLERANCE_OPTION,
                     console, err_console, read_options, rig_from_option)

# Display units for the table: SI unit -> (shown unit, factor from SI).
_SHOWN = {"m^2": ("mm^2", 1e6), "m^3": ("cm^3", 1e6), "m": ("um", 1e6), "Pa": ("kPa", 1e-3), "kg/s/V": ("g/s/V", 1e3),
          "m/s": ("mm/s", 1e3), "m^3/(s Pa)": ("l/(s bar)", 1e8)}


def _parse_only(only: Optional[str]) -> Optional[set[str]]:
    from ..fit import IDENTIFIABLE

    if only is None:
        return None
    keys = {k.strip() for k in only.split(",") if k.strip()}
    unknown = sorted(keys - set(IDENTIFIABLE))
    if unknown or not keys:
        raise UsageError(f"--only {only}: unknown parameter(s) {', '.join(unknown) or '(none given)'}; "
                         f"choose from {', '.join(IDENTIFIABLE)}")
    return keys


# A log's declared null this far from the fitted one (and beyond 3 standard errors) gets a note:
# 0.2 % of the half range, a tenth of the benchmarks' nominal null shift
DECLARED_NULL_NOTE = 0.002


def declared_null_notes(pairs, result) -> list[str]:
    """Notes for the logs whose metadata declares a valve null the fit contradicts.

    `analyze` diagnoses a log by the null it declares (valve_null_V, CONTRACT §2), over the rig's:
    a logger that writes the nameplate's null on a valve whose null sits elsewhere would have every
    log of it diagnosed as a null shift by that difference, healthy or not."""
    fitted = result.rig.valve.null_V
    p = result.parameter("valve.null_V")
    se = p.stderr if p.identified and p.stderr is not None else 0.0
    limit = max(3.0 * se, DECLARED_NULL_NOTE * result.rig.valve.half_range_V)
    declared: dict[float, list[str]] = {}
    for name, _, meta_null in pairs:
        if name in result.logs_used and meta_null is not None and abs(meta_null - fitted) > limit:
            declared.setdefault(meta_null, []).append(name)
    return [f"{', '.join(names)}: the metadata declares valve_null_V {null:g} V, and analyze diagnoses a log by its "
            f"declared null; the fit found {fitted:.4g} V, so a log that declares {null:g} V is diagnosed with a null "
            f"shift of {fitted - null:+.3g} V: correct the key, or drop it (the rig's fitted null is then used)"
            for null, names in declared.items()]


def add_calibration(rig, logs, notes: list[str], false_alarm_hours: float = 100.0, opening: bool | None = None,
                    balance: bool | None = None):
    """Detection thresholds learnt on the same healthy logs, written into ``rig.calibration``.

    ``logs`` are (name, ActuatorLog, valve null from the log's metadata or None) triples.
    ``opening``: test the pressure residuals against the commanded opening (engine.opening);
    None: engine.calibrate.OPENING_DEFAULT. ``balance``: test the two pressure residuals' sum, for
    the leaks (engine.balance); None: engine.calibrate.BALANCE_DEFAULT.
    """
    from ..engine.calibrate import commission
    from ..engine.calibration import Calibration

    with err_console.status("calibrating detection thresholds on the healthy logs") as status:
        # The fitted rig has the identified null; the logs' metadata null is not used here.
        rig, cal_notes = commission([(name, act, None) for name, act, _ in logs], rig, source="pneudiag fit",
                                    false_alarm_hours=false_alarm_hours, opening=opening, balance=balance,
                                    progress=lambda msg: status.update(f"calibrating detection thresholds: {msg}"))
    cal = Calibration.from_dict(rig.calibration)
    notes.append(f"detection thresholds calibrated on {cal.healthy_hours * 60:.0f} min of healthy operation for one "
                 f"false alarm per {false_alarm_hours:g} h")
    notes.extend(cal_notes)
    return rig


def _shown(value: float | None, unit: str, digits: int = 4) -> str:
    if value is None or not math.isfinite(value):
        return "-"
    return f"{value * _SHOWN.get(unit, (unit, 1.0))[1]:.{digits}g}"


def _method(key: str) -> str:
    """Short tag of how a parameter is determined (the full sentence is in the JSON and below)."""
    if key.startswith("load."):
        return "force balance, eq. 12"
    if key.startswith("sensors."):
        return "signal noise"
    if key.startswith("supply."):
        return "measured"
    if key.endswith("gain_kg_per_s_per_V"):
        return "from the area, eq. 15"
    if key.endswith("sonic_conductance_m3_per_s_Pa"):
        return "from the area, ISO 6358"
    return "mass balances, eq. 10-11"


def _render_text(result, output: Path) -> None:
    table = Table(title=f"pneudiag fit: {len(result.logs_used)} log(s) -> {output}", title_justify="left")
    for col, just in (("parameter", "left"), ("start", "right"), ("fitted", "right"), ("± stderr", "right"),
                      ("unit", "left"), ("status", "left")):
        table.add_column(col, justify=just, no_wrap=True)
    from ..fit.identify import NOT_REQUESTED

    refused = []
    for p in result.parameters:
        unit = _SHOWN.get(p.unit, (p.unit, 1.0))[0]
        if p.identified:
            table.add_row(p.key, _shown(p.start, p.unit), _shown(p.value, p.unit), _shown(p.stderr, p.unit, 2), unit,
                          "[green]identified[/green]")
        elif p.reason.startswith(NOT_REQUESTED):
            table.add_row(p.key, _shown(p.start, p.unit), "-", "", unit, "kept (not asked)")
        else:
            refused.append(p)
            table.add_row(p.key, _shown(p.start, p.unit), "-", "", unit, f"[yellow]refused[/yellow] [{len(refused)}]")
    console.print(table)
    for i, p in enumerate(refused, 1):
        console.print(f"[{i}] {p.key} refused, start value kept: {p.reason}", markup=False, highlight=False)
    methods = sorted({_method(p.key) for p in result.parameters if p.identified})
    if methods:
        console.print("identified from: " + "; ".join(methods), markup=False, highlight=False)
    q = result.quality
    if "force_balance_R2" in q:
        console.print(f"fit quality: force balance (eq. 12) R² {q['force_balance_R2']:.4f}, rms {q['force_balance_rms_N']:.3g} N "
                      f"over {q['force_balance_samples']} samples in motion", markup=False, highlight=False)
    for c, eq in (("p", "10"), ("n", "11")):
        if f"mass_balance_{c}_R2" in q:
            console.print(f"fit quality: chamber {c} (eq. {eq}) R² {q[f'mass_balance_{c}_R2']:.4f} of dP/dt, rms "
                          f"{q[f'mass_balance_{c}_rms_Pa_per_s'] / 1e3:.3g} kPa/s", markup=False, highlight=False)
    _render_regions(q)
    for note in result.notes:
        console.print(f"note: {note}", markup=False, highlight=False)


def _render_regions(q: dict) -> None:
    """Per equation, the operating regions (quantile bins of speed, position, spool opening,
    pressure ratio, ...) where the residual is largest."""
    rows = []
    for eq, label, scale, unit in (("force_balance", "force balance", 1.0, "N"), ("mass_balance_p", "chamber p", 1e-3, "kPa/s"),
                                   ("mass_balance_n", "chamber n", 1e-3, "kPa/s")):
        for w in (q.get(f"{eq}_worst_regions") or [])[:3]:
            rows.append((label, w, scale, unit))
    if not rows:
        return
    table = Table(title="where the model fits worst (quantile bins, worst first per equation)", title_justify="left")
    for col, just in (("equation", "left"), ("where", "left"), ("samples", "right"), ("rms", "right"),
                      ("x overall", "right"), ("R² there", "right")):
        table.add_column(col, justify=just, no_wrap=True)
    for label, w, scale, unit in rows:
        lo, hi = w["range"]
        table.add_row(label, f"{w['feature']} {lo:.3g}..{hi:.3g} {w['unit']}", str(w["samples"]),
                      f"{w['rms'] * scale:.3g} {unit}", f"{w['rms_ratio']:.2f}", f"{w['R2']:.3f}")
    console.print(table)


def _parse_sensitivity_channels(text: Optional[str], sensitivity: bool) -> tuple[str, ...]:
    from ..sensitivity import CHANNELS

    if text is None:
        return CHANNELS
    if not sensitivity:
        raise UsageError("--sensitivity-channels needs --sensitivity")
    chans = tuple(c.strip() for c in text.split(",") if c.strip())
    bad = [c for c in chans if c not in CHANNELS]
    if bad or not chans:
        raise UsageError(f"--sensitivity-channels {text}: unknown channel(s) {', '.join(bad) or '(none given)'}; "
                         f"choose from {', '.join(CHANNELS)}")
    return chans


def measure_sensitivity(rig, logs, channels):
    """pneudiag.sensitivity on the fit's healthy logs, with a progress line per fault."""
    from ..sensitivity import KINDS, sensor_sensitivity

    with err_console.status("sensitivity: adding sensor faults to the healthy logs") as status:
        total = len(channels) * len(KINDS)
        done = [0]

        def progress(fault: str) -> None:
            done[0] += 1
            status.update(f"sensitivity: {fault} ({done[0]} of at most {total})")

        return sensor_sensitivity(rig, [(n, a, null) for n, a, null in logs], channels=channels, progress=progress)


def _render_sensitivity(rows, notes) -> None:
    from ..sensitivity import MAX_FACTOR

    table = Table(title="sensitivity: the smallest sensor faults found in every log (added to these healthy logs)",
                  title_justify="left")
    for col, just in (("sensor fault", "left"), ("smallest", "right"), ("x nominal", "right"), ("delay", "right"),
                      ("the report names", "left")):
        table.add_column(col, justify=just, no_wrap=col != "the report names")
    for r in rows:
        d = r.to_dict()
        label = d["fault"].removeprefix("sensor/").replace("/", " ")
        if d["smallest"] is None:
            table.add_row(label, f"> {MAX_FACTOR * d['reference']:.3g} {d['unit']}", f"> {MAX_FACTOR:g}", "-", "-")
            continue
        if d["named_kind"] == 1.0:
            named = "channel, kind"
        elif d["named_channel"] == 1.0:
            named = "channel"
        elif d["channel_named_from"] is not None:
            named = f"channel from {d['channel_named_from']:.3g} {d['unit']}"
        else:
            named = "another fault"
        table.add_row(label, f"{d['smallest']:.3g} {d['unit']}", f"{d['smallest_x_reference']:g}",
                      f"{d['median_delay_s']:.3g} s", named)
    console.print(table)
    console.print("x nominal: against the detection benchmark's sizes (position bias 1 % of the stroke, 30 kPa, 3 m/s^2, "
                  "...); delay: median from the onset; plant faults (leaks, valve, supply, friction) cannot be added "
                  "to a measurement and are not sized here", markup=False, highlight=False)
    for r in rows:
        if r.missed_at_reference:
            console.print(f"note: sensitivity: {r.fault} at its nominal size missed in {', '.join(r.missed_at_reference)}",
                          markup=False, highlight=False)
    for note in notes:
        console.print(f"note: sensitivity: {note}", markup=False, highlight=False)


def _render_json(result, output: Path, skipped: list[tuple[str, str]], sens=None) -> None:
    doc = {
        "schema": "pneudiag.fit/1", "rig_file": str(output), "logs_used": result.logs_used,
        "logs_skipped": [{"file": n, "error": r} for n, r in skipped],
        "parameters": [dict(key=p.key, unit=p.unit, start=p.start, value=p.value, stderr=p.stderr,
                            identified=p.identified, reason=p.reason) for p in result.parameters],
        "quality": result.quality, "notes": result.notes,
    }
    if sens is not None:
        doc["sensitivity"] = {"faults": [r.to_dict() for r in sens[0]], "notes": sens[1]}
    console.print_json(json.dumps(_finite_or_null(doc)))


def _finite_or_null(obj):
    """JSON has no NaN or infinity: they become null."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite_or_null(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite_or_null(v) for v in obj]
    return obj


@app.command(
    "fit",
    help=(
        "Identify the rig's parameters (and detection thresholds) from healthy logs; write a rig file.\n\n"
        "Identified: the valve's gain (K of eq. 15), null, underlap leak and ISO 6358 critical ratio b, the chambers' "
        "polytropic index and dead volumes, viscous, Coulomb (and its growth with pressure) and Stribeck friction, the "
        "moving mass, a constant load "
        "(and its position slope), the sensors' noise levels and ADC steps, the accelerometer's lag (and the supply "
        "pressure if logged). "
        "Per equation (force balance, both chambers' mass balances) it says how much of the data the model explains "
        "(R², VAF) and where it fits worst. "
        "A parameter the logs do not excite is refused and kept from the start rig, with the reason. "
        "Then detection thresholds are calibrated on the same logs, for one false alarm per --false-alarm-hours of "
        "operation.\n\n"
        "Use logs with motion over most of the stroke in both directions, the valve opened well off "
        "its null, and some dwells at rest (closed-loop point-to-point moves, a chirp).\n\n"
        "Exit 0: written from every log; 3: written, but some log could not be used; 2: nothing usable.\n\n"
        "Examples:\n\n"
        "  pneudiag fit healthy_track.csv healthy_chirp.csv -o myrig.toml\n\n"
        "  pneudiag fit run.csv -o myrig.toml --rig datasheet.toml --only valve.null_V,load.moving_mass_kg\n\n"
        "  pneudiag fit shift1.parquet shift2.parquet -o myrig.toml --false-alarm-hours 1000\n\n"
        "  pneudiag fit healthy_*.csv -o myrig.toml --sensitivity     # and the smallest sensor faults it finds"
    ),
)
@guarded
def fit_command(
    logs: list[Path] = typer.Argument(..., metavar="HEALTHY_LOG...", help="Healthy logs (.csv, .parquet, .mat).",
                                      dir_okay=False),
    output: Path = typer.Option(..., "-o", "--output", help="Rig file to write (.toml).", dir_okay=False),
    rig: Optional[Path] = typer.Option(None, "--rig", dir_okay=False,
                                       help="Start rig (TOML): known values and the starting point. Default: the built-in seed rig."),
    only: Optional[str] = typer.Option(None, "--only", help="Identify only these parameters (comma-separated keys, "
                                       "e.g. valve.null_V,load.moving_mass_kg); the others are kept."),
    actuator: Optional[str] = typer.Option(None, "--actuator", help="Actuator of multi-actuator logs (default: all, "
                                           "pooled into one rig)."),
    no_calibrate: bool = typer.Option(False, "--no-calibrate", help="Identify the parameters only; write no detection thresholds."),
    false_alarm_hours: float = typer.Option(100.0, "--false-alarm-hours", min=0.01,
                                            help="Hours of operation per false alarm the thresholds are calibrated for "
                                            "(one actuator, all its tests together)."),
    opening_test: Optional[bool] = typer.Option(
        None, "--opening-test/--no-opening-test",
        help="Test the chamber-pressure residuals against the commanded valve opening: finds most of the valve and "
        "supply faults the plain residual tests miss. Default: on; --no-opening-test leaves it out of the "
        "calibration (BENCHMARKS.md, 'The test against the opening on by default')."),
    balance_test: Optional[bool] = typer.Option(
        None, "--balance-test/--no-balance-test",
        help="Test the sum of the two chamber-pressure residuals, the air the cylinder loses or gains: finds "
        "leaks the plain residual tests miss, since the valve's and the air's model error moves the two chambers "
        "the opposite way. Tested only within the supply draws of the healthy logs: a supply that droops under "
        "flow (which the model leaves out) holds the sum at a leak's size on wider strokes. Default: on; "
        "--no-balance-test leaves it out (BENCHMARKS.md, 'The chambers' balance within the healthy logs' draws')."),
    fmt: str = typer.Option("text", "--format", help="text or json."),
    sensitivity: bool = typer.Option(False, "--sensitivity",
                                     help="Then measure the smallest sensor faults (bias, drift, gain, noise of each "
                                     "channel) the calibrated thresholds find, by adding them to the healthy logs "
                                     "(a few minutes)."),
    sensitivity_channels: Optional[str] = typer.Option(None, "--sensitivity-channels",
                                                       help="Only these channels for --sensitivity (comma-separated: "
                                                       "position, pressure_p, pressure_n, acceleration)."),
    map_: Optional[list[str]] = MAP_OPTION,
    delimiter: Optional[str] = DELIMITER_OPTION,
    thousands: Optional[str] = THOUSANDS_OPTION,
    no_header: bool = NO_HEADER_OPTION,
    sample_tolerance: Optional[float] = TOLERANCE_OPTION,
) -> int:
    from ..fit import ExcitationError, identify
    from ..io import read_log
    from ..rigfile import save_rig

    if fmt not in ("text", "json"):
        raise UsageError(f"--format {fmt}: use text or json")
    if sensitivity and no_calibrate:
        raise UsageError("--sensitivity measures the calibrated thresholds: it cannot go with --no-calibrate")
    sens_channels = _parse_sensitivity_channels(sensitivity_channels, sensitivity)
    if output.suffix.lower() != ".toml":
        raise UsageError(f"{output}: a rig file is TOML; name it .toml")
    keys = _parse_only(only)
    start = rig_from_option(rig)
    options = read_options(map_, delimiter, thousands, no_header, sample_tolerance)

    skipped: list[tuple[str, str]] = []
    pairs = []  # (name, ActuatorLog, metadata null)
    for path in logs:
        try:
            log = read_log(path, options)
        except LogError as exc:
            skipped.append((str(path), exc.problem if exc.where is None else f"{exc.where}: {exc.problem}"))
            err_console.print(f"pneudiag: skipped {exc}", markup=False, highlight=False, soft_wrap=True)
            continue
        names = list(log.actuators) if actuator is None else [actuator]
        if actuator is not None and actuator not in log.actuators:
            reason = f"no actuator '{actuator}' (have {', '.join(log.actuators)})"
            skipped.append((str(path), reason))
            err_console.print(f"pneudiag: skipped {path}: {reason}", markup=False, highlight=False, soft_wrap=True)
            continue
        for name in names:
            label = str(path) if len(log.actuators) == 1 else f"{path}:{name}"
            pairs.append((label, log.actuators[name], log.valve_null_v))
    if not pairs:
        err_console.print(f"pneudiag: error: no log could be read; {output} not written", markup=False, highlight=False)
        return EXIT_USAGE
    try:
        with err_console.status(f"identifying the rig from {len(pairs)} log(s)"):
            result = identify([(n, a) for n, a, _ in pairs], start, only=keys, skip_unusable=True)
    except ExcitationError as exc:
        err_console.print(f"pneudiag: error: {exc}; {output} not written", markup=False, highlight=False, soft_wrap=True)
        return EXIT_USAGE
    for name, reason in result.rejected:
        skipped.append((name, reason))
        err_console.print(f"pneudiag: skipped {name}: {reason}", markup=False, highlight=False, soft_wrap=True)
    result.notes.extend(declared_null_notes(pairs, result))

    fitted_rig = result.rig
    if rig is None:  # a new rig: named after its file
        fitted_rig = fitted_rig.with_(name=output.stem)
    fitted_rig = fitted_rig.with_(description=(f"{start.description} — parameters identified by pneudiag fit from "
                                               f"{', '.join(Path(n).name for n in result.logs_used)}").strip(" —"))
    if not no_calibrate:
        used = [p for p in pairs if p[0] in result.logs_used]
        fitted_rig = add_calibration(fitted_rig, used, result.notes, false_alarm_hours, opening_test,
                                     balance_test)
    result.rig = fitted_rig
    save_rig(fitted_rig, output)
    sens = None
    if sensitivity:
        used = [p for p in pairs if p[0] in result.logs_used]
        sens = measure_sensitivity(fitted_rig, used, sens_channels)
    if fmt == "json":
        _render_json(result, output, skipped, sens)
    else:
        _render_text(result, output)
        if sens is not None:
            _render_sensitivity(*sens)
    err_console.print(f"wrote {output} (rig '{fitted_rig.name}')", markup=False, highlight=False)
    return EXIT_INPUT_ERROR if skipped else 0
