"""Fleet report benchmarks (issue #8): speed on many 60 s logs, and the weekly-leak forecast.

    python benchmarks/report.py speed --logs 30        # --jobs 1, --jobs 2, a 2-worker dask cluster, rerun
    python benchmarks/report.py forecast --seeds 3     # 8 weekly logs, a growing leak and a healthy actuator
    python benchmarks/report.py forecast --seeds 5 --first-seed 3   # more seeds

speed: ``--distinct`` logs (default 10) of 60 s at 1 kHz are simulated (closed-loop moves,
healthy, or with a small chamber leak every third one) and copied to ``--logs`` files whose
``start_time`` and actuator differ, so each file has its own content hash and is analysed in
full (the cost of a log does not depend on whether another one looks alike). Each runner gets
a fresh history; wall time, CPU time and the largest process's peak RSS are measured around
the `pneudiag report` subprocess (dask: the workers' CPU is theirs, not the report's). The
rerun is the same command again with nothing new. Then 1000 files are listed and hashed, once
cold and once through the history's stat cache: the per-file part of a rerun at 1000 logs.

forecast: per seed, eight weekly logs (25 s) of axis-1 with a chamber-p leak of 0.01 mm^2
growing 0.01 mm^2 a week (0.01 ... 0.08) and of a healthy axis-2. The leak reaches the alarm
size (0.085 mm^2, 5 % of the valve's opening) 3.5 days after the last log. Checked: the
forecast's 90 % interval contains that date; axis-2 shows no significant trend.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import resource
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

T0 = dt.datetime(2026, 10, 1, 6, 0, tzinfo=dt.timezone.utc)


def _env():
    return dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))


def simulate_logs(folder: Path, distinct: int, duration: float) -> list[Path]:
    from pneudiag.io import write_log
    from pneudiag.model.params import Rig
    from pneudiag.sim.faultspec import parse_fault
    from pneudiag.sim.simulate import SimConfig, simulate

    folder.mkdir(parents=True, exist_ok=True)
    out = []
    for i in range(distinct):
        faults = (parse_fault(f"leakage/chamber_p/external:{0.005 * (1 + i // 3)}mm^2@0"),) if i % 3 == 2 else ()
        log, _ = simulate(Rig(), SimConfig(profile="track", duration_s=duration, seed=1000 + i, faults=faults))
        p = folder / f"base{i}.csv"
        log.source = str(p)
        write_log(log, p)
        out.append(p)
    return out


def fan_out(bases: list[Path], folder: Path, n: int, actuators: int = 10) -> None:
    """``n`` files: the base logs with their own start_time and actuator (own content hash)."""
    folder.mkdir(parents=True, exist_ok=True)
    texts = [b.read_text() for b in bases]
    for k in range(n):
        text = texts[k % len(texts)]
        head, body = text.split("time[s]", 1)
        lines = [l for l in head.splitlines() if not l.startswith(("# start_time", "# actuator"))]
        when = T0 + dt.timedelta(days=k // actuators)
        lines += [f"# actuator: axis-{k % actuators + 1}", f"# start_time: {when.isoformat()}"]
        (folder / f"log{k:04d}.csv").write_text("\n".join(lines) + "\ntime[s]" + body)


def timed(cmd: list[str]) -> dict:
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t = time.perf_counter()
    res = subprocess.run(cmd, env=_env(), capture_output=True, text=True)
    wall = time.perf_counter() - t
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return {"wall_s": round(wall, 2), "cpu_s": round(after.ru_utime + after.ru_stime - before.ru_utime - before.ru_stime, 2),
            "peak_rss_mb_max_child": round(after.ru_maxrss / 1024, 1), "exit": res.returncode,
            "summary": res.stderr.strip().splitlines()[-1] if res.stderr.strip() else ""}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_cluster(workers: int):
    port = _free_port()
    sched = subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_scheduler", "--host", "127.0.0.1", "--port",
                              str(port), "--no-dashboard"], env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    for _ in range(300):
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                break
        time.sleep(0.2)
    procs = [subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_worker", f"tcp://127.0.0.1:{port}", "--nthreads",
                               "1", "--host", "127.0.0.1", "--no-dashboard"], env=_env(), stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL) for _ in range(workers)]
    from distributed import Client

    with Client(f"tcp://127.0.0.1:{port}", timeout="60s") as c:
        c.wait_for_workers(workers, timeout=120)
    return f"tcp://127.0.0.1:{port}", [sched] + procs


def stop(procs) -> None:
    for p in procs[::-1]:
        p.terminate()
    for p in procs:
        try:
            p.wait(timeout=30)
        except subprocess.TimeoutExpired:
            p.kill()


def speed(args) -> dict:
    work = Path(args.work or tempfile.mkdtemp(prefix="pneudiag-bench-"))
    logs = work / "logs"
    bases = sorted((work / "bases").glob("base*.csv"))
    if not (args.reuse and len(bases) == args.distinct and len(list(logs.glob("log*.csv"))) == args.logs):
        bases = simulate_logs(work / "bases", args.distinct, args.duration)
        shutil.rmtree(logs, ignore_errors=True)
        fan_out(bases, logs, args.logs)
    base_cmd = [sys.executable, "-m", "pneudiag", "report", str(logs)]
    out = {"logs": args.logs, "duration_s": args.duration, "distinct_simulated": args.distinct, "cpus": os.cpu_count(),
           "load_average_at_start": os.getloadavg()}
    runners = set(args.runners.split(","))
    for name, extra in (("jobs1", ["--jobs", "1"]), ("jobs2", ["--jobs", "2"])):
        if name not in runners:
            continue
        d = work / name
        shutil.rmtree(d, ignore_errors=True)
        out[name] = timed(base_cmd + ["--out", str(d)] + extra)
        print(name, out[name], flush=True)
        if name == "jobs1":
            out["rerun_nothing_new"] = timed(base_cmd + ["--out", str(d)] + extra)
            print("rerun", out["rerun_nothing_new"], flush=True)
    if not args.no_dask and "dask" in runners:
        address, procs = start_cluster(2)
        try:
            d = work / "dask2"
            shutil.rmtree(d, ignore_errors=True)
            out["dask2"] = timed(base_cmd + ["--out", str(d), "--scheduler", address])
            print("dask2", out["dask2"], flush=True)
        finally:
            stop(procs)
        local = "jobs1" if (work / "jobs1" / "health.json").exists() else "jobs2"
        a, b = (json.loads((work / n / "health.json").read_text()) for n in (local, "dask2"))
        keep = lambda doc: {k: v for k, v in doc.items() if k not in ("generated", "run", "state", "figures")}
        out["dask_report_equals_local"] = keep(a) == keep(b)
    if "hash" in runners:
        out["hash_1000_files"] = hashing_1000(bases, work)
    return out


def hashing_1000(bases: list[Path], work: Path) -> dict:
    from pneudiag.fleet.discover import content_hash, find_logs
    from pneudiag.fleet.history import History

    folder = work / "logs1000"
    shutil.rmtree(folder, ignore_errors=True)
    fan_out(bases, folder, 1000)
    hist = History(work / "hash.sqlite")
    t = time.perf_counter()
    found, _ = find_logs([str(folder)])
    rows = [(f.path, f.size, f.mtime_ns, content_hash(f.path)) for f in found]
    hist.remember_hashes(rows)
    cold = time.perf_counter() - t
    t = time.perf_counter()
    found, _ = find_logs([str(folder)])
    hits = sum(hist.cached_hash(f.path, f.size, f.mtime_ns) is not None for f in found)
    warm = time.perf_counter() - t
    hist.close()
    return {"files": len(found), "gb": round(sum(f.size for f in found) / 1e9, 2), "first_hash_s": round(cold, 2),
            "rerun_stat_cache_s": round(warm, 3), "cache_hits": hits}


def forecast(args) -> dict:
    from pneudiag.engine.rules import load_rules
    from pneudiag.fleet.config import ReportConfig
    from pneudiag.fleet.history import History
    from pneudiag.fleet.run import RunOptions, run_report
    from pneudiag.io import write_log
    from pneudiag.model.params import Rig
    from pneudiag.report import json_safe
    from pneudiag.sim.faultspec import parse_fault
    from pneudiag.sim.simulate import SimConfig, simulate

    work = Path(args.work or tempfile.mkdtemp(prefix="pneudiag-forecast-"))
    rows = []
    for seed in range(args.first_seed, args.first_seed + args.seeds):
        folder = work / f"seed{seed}"
        shutil.rmtree(folder, ignore_errors=True)
        folder.mkdir(parents=True)
        for w in range(8):
            for name, size in (("axis-1", 0.01 + 0.01 * w), ("axis-2", None)):
                faults = (parse_fault(f"leakage/chamber_p/external:{size}mm^2@0"),) if size else ()
                log, _ = simulate(Rig(), SimConfig(profile="track", duration_s=args.duration,
                                                   seed=10_000 * seed + 10 * w + (name == "axis-2"), faults=faults))
                act = log.actuators.pop("axis-1")
                act.name = name
                log.actuators[name] = act
                log.metadata.update(actuator=name, start_time=(T0 + dt.timedelta(weeks=w)).isoformat())
                write_log(log, folder / f"{name}_w{w}.csv")
        cfg = ReportConfig(Rig(), {}, load_rules(None))
        with History(folder / "history.sqlite") as h:
            health = run_report([str(folder)], h, cfg, RunOptions(jobs=args.jobs))
        doc = json_safe(health.to_json())
        a = {x["actuator"]: x for x in doc["actuators"]}
        leak = next(i for i in a["axis-1"]["indicators"] if i["name"] == "leak_p")
        tta = leak["time_to_alarm"] or {}
        true_days = 3.5  # 0.085 mm^2 at week 7.5; the last log is week 7
        healthy_sig = [i["name"] for i in a["axis-2"]["indicators"] if i["trend"] and i["trend"]["significant"]]
        rows.append({
            "seed": seed, "statement": leak["statement"], "slope_per_week": leak["trend"]["slope_per_week"],
            "median_days": tta.get("median_days"), "low_days": tta.get("low_days"), "high_days": tta.get("high_days"),
            "delta_days": (tta.get("delta_method") or {}).get("days"),
            "delta_std_days": (tta.get("delta_method") or {}).get("std_days"),
            "interval_contains_truth": bool(tta) and tta["low_days"] <= true_days <= tta["high_days"],
            "healthy_significant_trends": healthy_sig,
            "healthy_statement_leak_p": next(i["statement"] for i in a["axis-2"]["indicators"] if i["name"] == "leak_p"),
        })
        print(json.dumps(rows[-1]), flush=True)
    return {"seeds": args.seeds, "duration_s": args.duration, "true_days_after_last_log": 3.5, "runs": rows,
            "covered": sum(r["interval_contains_truth"] for r in rows),
            "healthy_without_trend": sum(not r["healthy_significant_trends"] for r in rows)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="what", required=True)
    s = sub.add_parser("speed")
    s.add_argument("--logs", type=int, default=30)
    s.add_argument("--distinct", type=int, default=10)
    s.add_argument("--duration", type=float, default=60.0)
    s.add_argument("--no-dask", action="store_true")
    s.add_argument("--runners", default="jobs1,jobs2,dask,hash",
                   help="which to run, of jobs1 (with the rerun), jobs2, dask, hash (default: all)")
    s.add_argument("--reuse", action="store_true", help="keep the logs already fanned out in --work")
    s.add_argument("--work")
    f = sub.add_parser("forecast")
    f.add_argument("--seeds", type=int, default=3)
    f.add_argument("--first-seed", type=int, default=0)
    f.add_argument("--duration", type=float, default=25.0)
    f.add_argument("--jobs", type=int, default=2)
    f.add_argument("--work")
    for p in (s, f):
        p.add_argument("--json", help="write the results here")
    args = ap.parse_args()
    res = speed(args) if args.what == "speed" else forecast(args)
    print(json.dumps(res, indent=2))
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2) + "\n")


if __name__ == "__main__":
    main()
