"""The command line: parse, call the library, render, exit.

Every command body runs under :func:`app.guarded`, the one place that maps exceptions to
exit codes (CONTRACT.md §4); ``--debug`` shows tracebacks, otherwise a failure is one line
on standard error. Usage errors are typer's own (exit 2).
"""

from __future__ import annotations

import os

# One BLAS thread unless the user says otherwise: the engine's matrices are 5 to ~50 wide, so
# BLAS threads only contend, and on a busy two-core machine the parity residuals ran ~30 %
# slower with them (`pneudiag analyze sample_logs/` under one busy core: 6.1-6.9 s against
# 4.4-4.8 s; BENCHMARKS.md, "BLAS threads"). Set before numpy is first imported, below.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

from .app import app  # noqa: E402

# Importing the command modules registers them on ``app``.
from . import fit_cmd, analyze_cmd, watch_cmd, report_cmd, simulate_cmd, validate_cmd  # noqa: E402,F401  (CONTRACT §4 order)


def main() -> None:
    app(prog_name="pneudiag")


__all__ = ["app", "main"]
