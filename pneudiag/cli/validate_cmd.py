"""`pneudiag validate`: the models against a measurement, as in the paper's Figure 4."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer
from rich.table import Table

from ..errors import UsageError
from .app import app, guarded
from .common import (DELIMITER_OPTION, MAP_OPTION, NO_HEADER_OPTION, RIG_OPTION, THOUSANDS_OPTION, TOLERANCE_OPTION,
                     console, err_console, read_options, rig_from_option)


@app.command(
    "validate",
    help=(
        "Drive the nonlinear and the linearised model with the log's valve command from the log's "
        "initial state, and compare both with the measured position and pressures (NRMSE, VAF), "
        "with a plot in the manner of the paper's Figure 4.\n\n"
        "Examples:\n\n"
        "  pneudiag validate sample_logs/healthy_square.csv\n\n"
        "  pneudiag validate run.csv --rig myrig.toml --plot run_fig4.svg\n\n"
        "  pneudiag validate platform.csv --actuator axis-3 --format json"
    ),
)
@guarded
def validate_command(
    log_path: Path = typer.Argument(..., metavar="LOG", help="Log file (.csv, .parquet, .mat).", dir_okay=False),
    rig: Optional[Path] = RIG_OPTION,
    plot: Optional[Path] = typer.Option(None, "--plot", help="Figure to write (.png or .svg). Default: LOG-NAME.validate.png in the current folder."),
    no_plot: bool = typer.Option(False, "--no-plot", help="Write no figure."),
    actuator: Optional[str] = typer.Option(None, "--actuator", help="Actuator of a multi-actuator log (default: every one)."),
    fmt: str = typer.Option("text", "--format", help="text or json."),
    map_: Optional[list[str]] = MAP_OPTION,
    delimiter: Optional[str] = DELIMITER_OPTION,
    thousands: Optional[str] = THOUSANDS_OPTION,
    no_header: bool = NO_HEADER_OPTION,
    sample_tolerance: Optional[float] = TOLERANCE_OPTION,
) -> int:
    from ..io import read_log
    from ..plots import plot_validation  # matplotlib: only for this command
    from ..validate import validate

    if fmt not in ("text", "json"):
        raise UsageError(f"--format {fmt}: use text or json")
    the_rig = rig_from_option(rig)
    log = read_log(log_path, read_options(map_, delimiter, thousands, no_header, sample_tolerance))
    names = list(log.actuators) if actuator is None else [actuator]
    for name in names:
        if name not in log.actuators:
            raise UsageError(f"{log_path}: no actuator '{name}' (have {', '.join(log.actuators)})")
    results = []
    for name in names:
        v = validate(log.actuators[name], the_rig, str(log_path), log.valve_null_v)
        results.append(v)
        if not no_plot:
            suffix = f".{name}" if len(names) > 1 else ""
            target = plot or Path(f"{log_path.stem}{suffix}.validate.png")
            if plot and len(names) > 1:
                target = plot.with_name(f"{plot.stem}{suffix}{plot.suffix}")
            plot_validation(v, target, f"{log_path.name} — {name}: measured vs models (rig {the_rig.name})")
            err_console.print(f"wrote {target}", markup=False, highlight=False)
    if fmt == "json":
        console.print_json(json.dumps({
            "schema": "pneudiag.validation/1", "file": str(log_path), "rig": the_rig.name,
            "results": [{"actuator": v.actuator, "channels": [f.__dict__ for f in v.fits], "notes": v.notes} for v in results],
        }))
        return 0
    for v in results:
        table = Table(title=f"{log_path.name} — {v.actuator} — model against measurement", title_justify="left")
        table.add_column("channel")
        table.add_column("NRMSE nonlinear", justify="right")
        table.add_column("VAF nonlinear", justify="right")
        table.add_column("NRMSE linear", justify="right")
        table.add_column("VAF linear", justify="right")
        for f in v.fits:
            table.add_row(f.channel, f"{f.nrmse_nonlinear:.3f}", f"{f.vaf_nonlinear:.1f} %", f"{f.nrmse_linear:.3f}", f"{f.vaf_linear:.1f} %")
        console.print(table)
        p = v.operating_point
        console.print(f"linearised at x = {p.position_m * 1e3:.1f} mm, p_p = {p.pressure_p_Pa / 1e3:.0f} kPa, "
                      f"p_n = {p.pressure_n_Pa / 1e3:.0f} kPa, command {p.command_V:.2f} V (the valve null). "
                      "NRMSE: RMS error / measured range; VAF: variance accounted for.", markup=False, highlight=False)
        for note in v.notes:
            console.print(f"note: {note}", markup=False, highlight=False)
    return 0
