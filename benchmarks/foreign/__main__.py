"""Write logs of the independent plant as CSV (CONTRACT §2), with their ground truth.

    python benchmarks/foreign --rig 3 --profile track --duration 60 -o rig3_track.csv
    python benchmarks/foreign --rig 3 --profile square --fault leakage/chamber_p/external@8 -o leak.csv
    python benchmarks/foreign --rig 3 --fault valve/valve/null_shift*0.25@8+2 -o small_null_shift.csv
    python benchmarks/foreign --rig 3 --nameplate

A fault is CLASS/COMPONENT/KIND[*SCALE]@ONSET[+RAMP]: the benchmark's nominal size for
this rig (``foreign.nominal_faults``) times SCALE (default 1), from ONSET seconds,
ramped over RAMP seconds. Next to LOG.csv go LOG.truth.json (the faults, the profile's
parameters) and LOG.rig.json (the nameplate, what a user knows, and the hidden truth).
Fit and analyse them like any log: ``pneudiag fit``, ``pneudiag analyze``.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run as a script: benchmarks/ on the path

from foreign import PROFILES, Fault, LogSpec, make_rig, nominal_faults, simulate_log  # noqa: E402

_FAULT = re.compile(r"^(\w+)/(\w+)/(\w+)(?:\*([0-9.eE+-]+))?@([0-9.eE+-]+)(?:\+([0-9.eE+-]+))?$")


def parse_fault(text: str, rig) -> Fault:
    m = _FAULT.match(text.strip())
    if not m:
        raise SystemExit(f"--fault {text}: expected CLASS/COMPONENT/KIND[*SCALE]@ONSET[+RAMP], "
                         "e.g. leakage/chamber_p/external*0.5@8")
    cls, comp, kind, scale, onset, ramp = m.groups()
    sizes = {(c, o, k): s for c, o, k, s in nominal_faults(rig)}
    if (cls, comp, kind) not in sizes:
        known = ", ".join(f"{c}/{o}/{k}" for c, o, k in sizes)
        raise SystemExit(f"--fault {text}: not simulated; one of {known}")
    size = sizes[(cls, comp, kind)]
    if size is None and scale is not None:
        raise SystemExit(f"--fault {text}: a {kind} fault takes no size")
    return Fault(cls, comp, kind, float(onset), None if size is None else size * float(scale or 1.0), float(ramp or 0.0))


def main() -> None:
    ap = argparse.ArgumentParser(prog="python benchmarks/foreign", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rig", type=int, default=1, help="the rig's seed (the benchmark uses 1..5)")
    ap.add_argument("--profile", choices=PROFILES, default="track")
    ap.add_argument("--duration", type=float, default=20.0, help="seconds")
    ap.add_argument("--seed", type=int, default=0, help="the log's seed (noise, profile parameters)")
    ap.add_argument("--fault", action="append", default=[], help="CLASS/COMPONENT/KIND[*SCALE]@ONSET[+RAMP] (repeatable)")
    ap.add_argument("--nameplate", action="store_true", help="print the rig's nameplate and hidden parameters as JSON")
    ap.add_argument("-o", "--out", type=Path, help="the CSV to write")
    args = ap.parse_args()
    rig = make_rig(args.rig)
    if args.nameplate:
        print(json.dumps({"nameplate": rig.summary()["nameplate"], "hidden": rig.summary()}, indent=1, default=float))
        return
    if args.out is None:
        ap.error("-o/--out is required (or --nameplate)")
    if args.duration <= 0:
        ap.error("--duration must be > 0")
    faults = tuple(parse_fault(f, rig) for f in args.fault)
    for f in faults:
        if f.onset_s > args.duration:
            ap.error(f"--fault {f.label}@{f.onset_s:g}: onset after the end of the log ({args.duration:g} s)")
    from pneudiag.io import write_log

    log, truth = simulate_log(rig, LogSpec(args.profile, args.duration, args.seed, faults))
    write_log(log, args.out)
    stem = args.out.with_suffix("")
    Path(f"{stem}.truth.json").write_text(json.dumps(truth, indent=1, default=float))
    Path(f"{stem}.rig.json").write_text(json.dumps({"nameplate": rig.summary()["nameplate"], "hidden": rig.summary()},
                                                   indent=1, default=float))
    print(f"wrote {args.out} ({len(log.time_s)} samples), {stem}.truth.json, {stem}.rig.json", file=sys.stderr)


if __name__ == "__main__":
    main()
