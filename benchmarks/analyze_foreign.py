"""`analyze` end to end from CSV on a healthy log of an independent plant (issue #9's target).

    python benchmarks/analyze_foreign.py [--rig 3] [--minutes 10] [--files 4] [--work DIR]

1. Writes, with benchmarks/foreign, 3 min of healthy logs of the rig (six 30 s logs: moves,
   sine tracking, open-loop square and sine) and one healthy closed-loop log of --minutes.
2. Commissions the rig as a user does: `pneudiag fit` from the nameplate on the 3 min.
3. Times `Analyzer.analyze_file` on the long log in this process (kernels compiled by a first
   run; best of 3): samples/s of reading, diagnosis and report, with the start-up left out.
4. Times `pneudiag analyze` as a command on --files copies of the long log, with --jobs 1
   and with the default (one process per core): wall time, process start and imports included.
Prints the figures as Markdown rows for BENCHMARKS.md, with the load average.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

TRAIN = (("track", 1), ("track", 2), ("track-sine", 3), ("square", 4), ("sine", 5), ("track-sine", 6))


def _env() -> dict:
    return dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))


def _foreign(rig: int, profile: str, seconds: float, seed: int, out: Path) -> None:
    subprocess.run([sys.executable, str(ROOT / "benchmarks" / "foreign"), "--rig", str(rig), "--profile", profile,
                    "--duration", str(seconds), "--seed", str(seed), "-o", str(out)], env=_env(), check=True,
                   capture_output=True)


def _start_rig(rig: int, work: Path) -> Path:
    plate = json.loads(subprocess.run([sys.executable, str(ROOT / "benchmarks" / "foreign"), "--rig", str(rig),
                                       "--nameplate"], env=_env(), check=True, capture_output=True,
                                      text=True).stdout)["nameplate"]
    path = work / "start.toml"
    path.write_text(
        f"[cylinder]\nbore_diameter_m = {plate['bore_m']}\nrod_diameter_m = {plate['rod_m']}\n"
        f"stroke_m = {plate['stroke_m']}\n\n[valve]\nnull_V = {plate['null_V']}\n"
        f"command_min_V = {plate['command_min_V']}\ncommand_max_V = {plate['command_max_V']}\n\n"
        f"[supply]\nsupply_pressure_Pa = {plate['supply_gauge_Pa'] + 101325.0}\n")
    return path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rig", type=int, default=3)
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--files", type=int, default=4)
    ap.add_argument("--work", type=Path)
    args = ap.parse_args()
    work = args.work or Path(tempfile.mkdtemp(prefix="pneudiag-analyze-foreign-"))
    work.mkdir(parents=True, exist_ok=True)
    rig_file = work / f"f{args.rig}.toml"
    long_log = work / "long.csv"
    if not rig_file.exists():
        train = []
        for profile, seed in TRAIN:
            p = work / f"train_{profile}_{seed}.csv"
            _foreign(args.rig, profile, 30.0, seed, p)
            train.append(str(p))
        subprocess.run([sys.executable, "-m", "pneudiag", "fit", *train, "--rig", str(_start_rig(args.rig, work)),
                        "-o", str(rig_file)], env=_env(), check=True, capture_output=True)
    if not long_log.exists():
        _foreign(args.rig, "track", 60.0 * args.minutes, 99, long_log)

    from pneudiag.analysis import Analyzer
    from pneudiag.engine.rules import load_rules
    from pneudiag.rigfile import load_rig

    analyzer = Analyzer(load_rig(rig_file), load_rules(None), keep_traces=False)
    (res,) = analyzer.analyze_file(long_log)  # compiles or loads the kernels
    best = float("inf")
    for _ in range(3):
        t0 = time.perf_counter()
        (res,) = analyzer.analyze_file(long_log)
        best = min(best, time.perf_counter() - t0)
    rate = res.samples / best
    copies = []
    for k in range(args.files):
        c = work / f"copy{k}.csv"
        if not c.exists():
            shutil.copy(long_log, c)
        copies.append(str(c))
    walls = {}
    for label, extra in (("--jobs 1", ["--jobs", "1"]), ("default", [])):
        t0 = time.perf_counter()
        run = subprocess.run([sys.executable, "-m", "pneudiag", "analyze", *copies, "--rig", str(rig_file), "--format",
                              "json", *extra], env=_env(), capture_output=True, text=True)
        walls[label] = (time.perf_counter() - t0, run.returncode)
    n_all = res.samples * args.files
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, load {os.getloadavg()[0]:.1f}; rig f{args.rig}, "
          f"{res.samples:,} samples ({long_log.stat().st_size / 1e6:.0f} MB CSV), verdict {res.status}")
    print(f"| in-process, one file (best of 3) | {best:.2f} s | **{rate / 1e6:.2f} M samples/s** |")
    for label, (wall, code) in walls.items():
        print(f"| `pneudiag analyze` {args.files} files, {label} (exit {code}) | {wall:.1f} s | "
              f"{n_all / wall / 1e6:.2f} M samples/s end to end |")


if __name__ == "__main__":
    main()
