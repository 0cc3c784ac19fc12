"""An independent servo-pneumatic plant for benchmarking pneudiag against model error.

Not built on ``pneudiag.model`` or ``pneudiag.sim`` (tests/test_foreign_plant.py checks its
imports): ``plant`` (the compiled physics), ``rigs`` (randomised rigs and their nameplates),
``generate`` (profiles, faults, logs and ground truth), ``suite`` (the detection benchmark's
foreign suite, run by ``benchmarks/detection.py --suite foreign``).
"""

from .generate import PROFILES, Fault, LogSpec, nominal_faults, simulate_log
from .rigs import ForeignRig, Nameplate, benchmark_rigs, make_rig

__all__ = ["PROFILES", "Fault", "ForeignRig", "LogSpec", "Nameplate", "benchmark_rigs", "make_rig", "nominal_faults", "simulate_log"]
