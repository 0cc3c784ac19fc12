"""How well `pneudiag fit` recovers a real rig's physics, over noise seeds (tests/test_fit.py's tolerances).

    /work/venv/bin/python benchmarks/fit_real_rig.py --seeds 6             # the REAL rig of tests/test_fit.py
    /work/venv/bin/python benchmarks/fit_real_rig.py --seeds 3 --kp 6e-6   # with Coulomb growing 0.6 N/bar

The rig: tests/test_fit.py's TRUTH with a -24.5 N load, b = 0.3, n = 1.2 and a 5 N Stribeck
breakaway over 30 mm/s; per seed a 30 s 'track' and a 30 s 'chirp' log (seeds 1 + 7 s, 101 + 7 s),
fitted from the built-in rig. Prints the worst error per parameter (absolute for b, n and the
null, else relative) and whether every seed identified it.

Measured (2026-12-15, 6 seeds): b 0.0017, n 0.0059, load 0.07 %, mass 0.52 %, viscous 0.25 %,
Coulomb 0.38 %, F_s 4.5 %, v_s 2.8 %, dead volumes 2.9 % / 1.8 %, valve area 0.09 %, leak 13.6 %.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from pneudiag.fit import IDENTIFIABLE, identify, rig_value  # noqa: E402
from pneudiag.model.params import Rig  # noqa: E402
from pneudiag.sim.simulate import SimConfig, simulate  # noqa: E402
from test_fit import REAL  # noqa: E402

ABSOLUTE = ("valve.null_V", "valve.critical_pressure_ratio", "cylinder.polytropic_index")
KEYS = ("valve.max_orifice_area_m2", "valve.null_V", "valve.null_leak_area_m2", "valve.critical_pressure_ratio",
        "cylinder.polytropic_index", "load.moving_mass_kg", "load.viscous_friction_N_s_per_m",
        "load.coulomb_friction_N", "load.load_force_N", "load.stribeck_friction_N", "load.stribeck_velocity_m_per_s",
        "cylinder.dead_volume_p_m3", "cylinder.dead_volume_n_m3", "load.coulomb_pressure_slope_N_per_Pa")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=6)
    ap.add_argument("--kp", type=float, default=0.0, help="Coulomb's pressure slope of the simulated rig (N/Pa)")
    args = ap.parse_args(argv)
    rig = REAL.with_(load=dataclasses.replace(REAL.load, coulomb_pressure_slope_N_per_Pa=args.kp))
    only = set(IDENTIFIABLE) if args.kp else None  # k_p is fitted on request only
    worst: dict[str, tuple[float, bool]] = {}
    for seed in range(args.seeds):
        logs = [(p, simulate(rig, SimConfig(profile=p, duration_s=30, seed=s + 7 * seed))[0].actuator())
                for p, s in (("track", 1), ("chirp", 101))]
        fit = identify(logs, Rig(), only=only)
        for key in KEYS:
            p, truth = fit.parameter(key), rig_value(rig, key)
            if truth == 0.0 and key not in ABSOLUTE:
                err = abs(p.value)
            else:
                err = abs(p.value - truth) if key in ABSOLUTE else abs(p.value - truth) / abs(truth)
            w, ok = worst.get(key, (0.0, True))
            worst[key] = (max(w, err), ok and p.identified)
        print(f"seed {seed} done", flush=True)
    for key, (err, ok) in worst.items():
        how = "" if key in ABSOLUTE else (" (absolute: the truth is 0)" if rig_value(rig, key) == 0.0 else " (relative)")
        print(f"{key:42s} worst error {err:.4g}{how}  identified every time: {ok}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
