"""Peak memory and speed of `pneudiag analyze` on long CSV logs (read in chunks, io.stream_read).

    python benchmarks/memory.py [--samples 1000000 30000000] [--keep DIR]

Builds a healthy CSV of each length by repeating a 60 s stretch of a simulated open-loop
closed-loop sine-tracking log of the seed rig in its periodic steady state (whole periods, so that the
repeats join without a jump), with time running on; then runs
`python -m pneudiag analyze LOG --format json` in a child process and reports its peak RSS
(getrusage of the child) and wall time, with samples/s (rows per second, end to end: the
process start, imports and kernel loading included).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.csv as pa_csv

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pneudiag.model.params import Rig  # noqa: E402
from pneudiag.sim.simulate import SimConfig, simulate  # noqa: E402

PERIOD_S = 2.0  # the drive's period (0.5 Hz)
PROFILE = "track-sine"  # closed loop on a sine reference: periodic, so whole periods join smoothly


def tile_source():
    log, _ = simulate(Rig(), SimConfig(profile=PROFILE, duration_s=72.0, seed=7))
    act = log.actuator()
    k0, k1 = 10_000, 70_000  # 10 s to 70 s: 30 whole periods after the start-up transient
    cols = {"valve_cmd[V]": act["valve_cmd"], "position[m]": act["position"], "pressure_p[Pa]": act["pressure_p"],
            "pressure_n[Pa]": act["pressure_n"], "acceleration[m/s^2]": act["acceleration"]}
    return {k: v[k0:k1] for k, v in cols.items()}, log.metadata


def write_csv(path: Path, n: int) -> None:
    tile, meta = tile_source()
    m = len(next(iter(tile.values())))
    with open(path, "wb") as f:
        f.write(("".join(f"# {k}: {v}\n" for k, v in meta.items() if k in ("rig", "actuator", "valve_null_V"))).encode())
        f.write(("time[s]," + ",".join(tile) + "\n").encode())
        opts = pa_csv.WriteOptions(include_header=False)
        done = 0
        while done < n:
            k = min(m, n - done)
            t = (done + np.arange(k)) * 1e-3
            table = pa.table({"time": np.round(t, 3), **{c: v[:k] for c, v in tile.items()}})
            pa_csv.write_csv(table, f, opts)
            done += k


def run(path: Path) -> dict:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-m", "pneudiag", "analyze", str(path), "--format", "json"], env=env,
                       capture_output=True, text=True)
    wall = time.perf_counter() - t0
    peak_kb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    doc = json.loads(p.stdout)
    r = doc["results"][0]
    return {"wall_s": wall, "peak_rss_mb": peak_kb / 1024, "status": r["status"], "samples": r["samples"],
            "faults": [f["class"] + "/" + f["component"] + "/" + f["kind"] for f in r["faults"]], "exit": p.returncode}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, nargs="+", default=[1_000_000, 30_000_000])
    ap.add_argument("--keep", type=Path, default=None, help="write the CSVs here (default: a temporary folder)")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        folder = a.keep or Path(tmp)
        print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
              f"load {os.getloadavg()[0]:.1f}")
        for n in sorted(a.samples):  # ru_maxrss of the children is a running maximum: smallest first
            path = folder / f"healthy_{n}.csv"
            if not path.exists():  # --keep: a CSV written by an earlier run is used again
                write_csv(path, n)
            size = path.stat().st_size
            r = run(path)
            print(f"| {n:,} samples | {size / 1e9:.2f} GB | peak RSS {r['peak_rss_mb']:.0f} MB | {r['wall_s']:.1f} s | "
                  f"{n / r['wall_s'] / 1e6:.2f} M samples/s | {r['status']} {r['faults']} | exit {r['exit']} |", flush=True)
            if a.keep is None:
                path.unlink()


if __name__ == "__main__":
    main()
