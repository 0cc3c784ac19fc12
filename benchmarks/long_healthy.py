"""False alarms on long healthy logs of the independent plants, commissioned as a user does (issue #7).

    python benchmarks/long_healthy.py [--rigs 1,2,3,4,5] [--minutes 10] [--profiles track,square]
                                      [--work DIR] [--fit-args=--opening-test] [--seed-shift N] [--peaks]

The detection suite (benchmarks/detection.py) judges false alarms on 300 s logs. A long log
meets more of a rig's operating points (dwells at every position, strokes at full opening) than
3 min of commissioning can show, so a threshold that holds over a suite's logs can still be
crossed once in 10 min. For each rig:

1. writes, with benchmarks/foreign, the 3 min of healthy logs benchmarks/analyze_foreign.py uses
   (six 30 s logs: moves, sine tracking, open-loop square and sine) and fits the rig with
   `pneudiag fit` on them (``--fit-args`` passed on);
2. writes one healthy log of --minutes per profile (seeds 99, 98, ...: none of them trained on;
   ``--seed-shift N`` takes seeds N lower, a fresh set), and analyses each with `pneudiag analyze
   --format json`, as a user would;
3. prints per log its verdict, the first alarm (kind, time, the statistics that crossed) and the
   hours of healthy operation judged, and the false alarms in all; with ``--peaks`` also each
   log's closest approach to a threshold (the largest statistic / threshold, analysed again in
   this process with traces), of all statistics, of those against the opening and of the
   chambers' balance.

The work directory keeps the logs and the fitted rigs: a second run with the same --work reuses
them (delete the rig file to refit).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # --peaks analyses in this process: this checkout's pneudiag
sys.path.insert(0, str(ROOT / "benchmarks"))

from analyze_foreign import TRAIN, _env, _foreign, _start_rig  # noqa: E402

SEEDS = {"track": 99, "square": 98, "track-sine": 97, "sine": 96}


def _fit(rig: int, work: Path, fit_args: list[str]) -> Path:
    rig_file = work / f"f{rig}.toml"
    if rig_file.exists():
        return rig_file
    train = []
    for profile, seed in TRAIN:
        p = work / f"train_{profile}_{seed}.csv"
        if not p.exists():
            _foreign(rig, profile, 30.0, seed, p)
        train.append(str(p))
    run = subprocess.run([sys.executable, "-m", "pneudiag", "fit", *train, "--rig", str(_start_rig(rig, work)),
                          "-o", str(rig_file), *fit_args], env=_env(), capture_output=True, text=True)
    if run.returncode != 0 or not rig_file.exists():
        raise SystemExit(f"long_healthy: pneudiag fit of rig f{rig} failed (exit {run.returncode}): "
                         f"{(run.stderr.strip().splitlines() or [''])[-1]}")
    return rig_file


def _peaks(log: Path, rig_file: Path) -> str:
    """'ratio statistic' of the largest statistic / threshold over the log, of all and of the
    tests against the opening (engine.opening) and of the chambers' balance (engine.balance), from
    the engine's traces."""
    import numpy as np

    from pneudiag.analysis import Analyzer
    from pneudiag.engine.rules import load_rules
    from pneudiag.io import ReadOptions, read_log
    from pneudiag.rigfile import load_rig

    (res,) = Analyzer(load_rig(rig_file), load_rules(), keep_traces=True).analyze_log(read_log(log, ReadOptions()), "p")
    tr = res.traces
    ratios = sorted(((float(np.nanmax(v)) / tr.thresholds[k], k) for k, v in tr.statistics.items()
                     if np.isfinite(tr.thresholds[k])), reverse=True)
    top = ratios[0]
    op = next((r for r in ratios if r[1].startswith("opening.")), None)
    bal = next((r for r in ratios if r[1].startswith("balance.")), None)
    return (f"{top[0]:.2f} {top[1]} | " + (f"{op[0]:.2f} {op[1]}" if op else "") + " | "
            + (f"{bal[0]:.2f} {bal[1]}" if bal else ""))


def _analyze(log: Path, rig_file: Path) -> dict:
    run = subprocess.run([sys.executable, "-m", "pneudiag", "analyze", str(log), "--rig", str(rig_file),
                          "--format", "json"], env=_env(), capture_output=True, text=True)
    if run.returncode not in (0, 1):
        raise SystemExit(f"long_healthy: pneudiag analyze {log}: exit {run.returncode}: {run.stderr.strip()[-500:]}")
    (res,) = json.loads(run.stdout)["results"]
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rigs", default="1,2,3,4,5")
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--profiles", default="track,square", help=f"of {', '.join(SEEDS)}")
    ap.add_argument("--work", type=Path)
    ap.add_argument("--seed-shift", type=int, default=0, help="draw the long logs from seeds this much lower "
                    "(a second, fresh set of logs to check a choice made on the first)")
    ap.add_argument("--peaks", action="store_true", help="also print each log's closest approach to a threshold")
    ap.add_argument("--fit-args", default="", help="extra arguments for `pneudiag fit`, as one string "
                    "(--fit-args=--opening-test)")
    args = ap.parse_args()
    profiles = [p for p in args.profiles.split(",") if p]
    unknown = [p for p in profiles if p not in SEEDS]
    if unknown:
        ap.error(f"--profiles: unknown {', '.join(unknown)} (use {', '.join(SEEDS)})")
    work = args.work or Path(tempfile.mkdtemp(prefix="pneudiag-long-healthy-"))
    t0 = time.perf_counter()
    hours, alarms = 0.0, 0
    extra = " closest approach | of the tests against the opening | of the chambers' balance |" if args.peaks else ""
    print("| rig | profile | verdict | first alarm | at | statistics |" + extra)
    print("|---|---|---|---|---|---|" + ("---|---|---|" if args.peaks else ""))
    for rig in (int(r) for r in args.rigs.split(",")):
        w = work / f"r{rig}"
        w.mkdir(parents=True, exist_ok=True)
        rig_file = _fit(rig, w, args.fit_args.split())
        for profile in profiles:
            seed = SEEDS[profile] - args.seed_shift
            log = w / (f"long_{profile}.csv" if not args.seed_shift else f"long_{profile}_{seed}.csv")
            if not log.exists():
                _foreign(rig, profile, 60.0 * args.minutes, seed, log)
            res = _analyze(log, rig_file)
            hours += res["duration_s"] / 3600.0
            faults = res.get("faults") or []
            peaks = f" {_peaks(log, rig_file)} |" if args.peaks else ""
            if faults:
                alarms += 1
                f = faults[0]
                print(f"| f{rig} | {profile} | {res['status']} | {f['class']}/{f['component']}/{f['kind']} | "
                      f"{f['detected_s']:.3f} s | {', '.join(f.get('residuals', []))} |{peaks}", flush=True)
            else:
                print(f"| f{rig} | {profile} | {res['status']} | | | |{peaks}", flush=True)
    print(f"\n{alarms} false alarm(s) in {hours:.2f} h of healthy logs ({time.perf_counter() - t0:.0f} s; "
          f"{platform.machine()}, {os.cpu_count()} cores, load {os.getloadavg()[0]:.1f}; work dir {work})")


if __name__ == "__main__":
    main()
