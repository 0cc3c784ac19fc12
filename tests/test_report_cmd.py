"""`pneudiag report` end to end: a small fleet of simulated weekly logs, the history across
runs, repairs, the lock, bad logs, and the same report from a real dask cluster on loopback."""

from __future__ import annotations

import datetime as dt
import json
import os
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from typer.testing import CliRunner

from pneudiag.cli import app
from pneudiag.engine.rules import load_rules
from pneudiag.fleet.config import ReportConfig
from pneudiag.fleet.history import History
from pneudiag.fleet.lock import RunLock
from pneudiag.fleet.run import Progress, RunOptions, run_report
from pneudiag.io import write_log
from pneudiag.model.params import Rig
from pneudiag.sim.faultspec import parse_fault
from pneudiag.sim.simulate import SimConfig, simulate

ROOT = Path(__file__).resolve().parents[1]
runner = CliRunner()
T0 = dt.datetime(2026, 10, 1, 6, 0, tzinfo=dt.timezone.utc)
FAST = ["--indicator-window", "3", "--no-figures"]  # figures are drawn in one test only


def _write(folder: Path, name: str, actuator: str, week: int, leak_mm2: float | None, seed: int) -> Path:
    faults = (parse_fault(f"leakage/chamber_p/external:{leak_mm2}mm^2@0"),) if leak_mm2 else ()
    log, _ = simulate(Rig(), SimConfig(profile="track", duration_s=4.0, seed=seed, faults=faults))
    act = log.actuators.pop("axis-1")
    act.name = actuator
    log.actuators[actuator] = act
    log.metadata.update(actuator=actuator, start_time=(T0 + dt.timedelta(weeks=week)).isoformat())
    path = folder / name
    log.source = str(path)
    write_log(log, path)
    return path


@pytest.fixture(scope="module")
def fleet(tmp_path_factory) -> Path:
    """axis-1: a chamber-p leak growing 0.02 mm^2 a week over 4 weeks; axis-2: healthy; one corrupt file."""
    d = tmp_path_factory.mktemp("fleet")
    for w in range(4):
        _write(d, f"axis-1_w{w}.csv", "axis-1", w, 0.01 + 0.02 * w, seed=10 + w)
    (d / "sub").mkdir()
    for w in range(3):
        _write(d / "sub" if w == 2 else d, f"axis-2_w{w}.csv", "axis-2", w, None, seed=20 + w)
    (d / "broken.csv").write_text("time[s],position[mm]\n0,1\nabc,2\n")
    return d


def _report(args):
    return runner.invoke(app, ["report", *map(str, args)], catch_exceptions=False)


def _load(out: Path) -> dict:
    return json.loads((out / "health.json").read_text())


def _comparable(doc: dict) -> dict:
    return {k: v for k, v in doc.items() if k not in ("generated", "run", "state", "figures")}


@pytest.fixture(scope="module")
def local_run(fleet, tmp_path_factory):
    out = tmp_path_factory.mktemp("local")
    res = _report([fleet, "--out", out, "--jobs", "1", *FAST])
    return res, out


def test_report_finds_ranks_trends_and_lists_bad_logs(local_run, fleet):
    res, out = local_run
    assert res.exit_code == 1, res.output  # axis-1 is faulty and forecast to alarm
    doc = _load(out)
    assert doc["schema"] == "pneudiag.health/1"
    assert doc["run"]["found"] == 8 and doc["run"]["analysed"] == 8
    a1, a2 = doc["actuators"]  # worst first
    assert a1["actuator"] == "axis-1" and a1["condition"] == "faulty" and a1["status"] == "faulty"
    assert a2["actuator"] == "axis-2" and a2["condition"] == "healthy" and a2["logs"] == 3  # one log in sub/
    assert [e["time"] for e in a1["timeline"]] == [f"2026-10-{d:02d}T06:00:00Z" for d in (1, 8, 15, 22)]
    assert {e["time_source"] for e in a1["timeline"]} == {"metadata"}
    leak = next(i for i in a1["indicators"] if i["name"] == "leak_p")
    assert [round(p["value"], 2) for p in leak["points"]] == [0.01, 0.03, 0.05, 0.07]
    assert leak["trend"]["significant"] and leak["trend"]["slope_per_week"] == pytest.approx(0.02, rel=0.1)
    tta = leak["time_to_alarm"]
    # 0.07 mm^2 at the last log, 0.02 a week, alarm at 0.085: ~0.75 weeks after it
    assert tta["low_days"] < 0.75 * 7 < tta["high_days"] and tta["median_days"] == pytest.approx(5.25, rel=0.25)
    assert tta["delta_method"]["days"] == pytest.approx(tta["median_days"], rel=0.1)
    assert "reaches the alarm size" in leak["statement"]
    leak2 = next(i for i in a2["indicators"] if i["name"] == "leak_p")
    assert leak2["trend"] is not None and not leak2["trend"]["significant"]
    assert leak2["time_to_alarm"] is None and "no significant trend" in leak2["statement"]
    (bad,) = doc["unreadable"]
    assert bad["file"].endswith("broken.csv") and "not a number" in bad["reason"]
    assert "broken.csv" in res.output  # said on standard error too
    md = (out / "health.md").read_text()
    assert "| axis-1 | **faulty** |" in md and "broken.csv" in md
    assert "history.sqlite" in os.listdir(out)


def test_rerun_skips_known_content_whatever_it_is_called(local_run, fleet, tmp_path):
    out = tmp_path / "out"
    shutil.copytree(local_run[1], out)
    renamed = tmp_path / "logs"
    shutil.copytree(fleet, renamed)
    (renamed / "axis-1_w0.csv").rename(renamed / "renamed.csv")
    res = _report([renamed, "--out", out, "--jobs", "1", *FAST])
    assert res.exit_code == 1
    assert "0 logs analysed, 8 already in the history" in res.output
    doc = _load(out)
    files = [e["file"] for a in doc["actuators"] for e in a["timeline"]]
    assert len(files) == 7 and str(renamed / "renamed.csv") in files  # shown under the name last seen
    res = _report([renamed, "--out", out, "--jobs", "1", *FAST])
    assert "is up to date" in res.output  # nothing new, the report says the same: not redrawn


def test_an_interrupted_run_keeps_what_it_finished(fleet, tmp_path):
    folder = tmp_path / "logs"
    folder.mkdir()
    for f in ("axis-2_w0.csv", "axis-2_w1.csv", "broken.csv", "axis-1_w3.csv"):
        shutil.copy(fleet / f, folder / f)
    cfg = ReportConfig(Rig(), {}, load_rules(None), indicator_window_s=3.0)

    class StopAfterTwo(Progress):
        n = 0

        def advance(self, rec):
            self.n += 1
            if self.n == 2:
                raise KeyboardInterrupt

    with History(tmp_path / "h.sqlite") as h:
        with pytest.raises(KeyboardInterrupt):
            run_report([str(folder)], h, cfg, RunOptions(jobs=1), StopAfterTwo())
        assert len(h.known(cfg.config_hash)) == 2
        health = run_report([str(folder)], h, cfg, RunOptions(jobs=1))
        assert health.run["already_analysed"] == 2 and health.run["analysed"] == 2
        assert len(h.known(cfg.config_hash)) == 4


def test_a_repair_restarts_the_trend(local_run, fleet, tmp_path):
    out = tmp_path / "out"
    shutil.copytree(local_run[1], out)  # the logs are in its history already
    res = _report(["--repaired", "axis-1", "--at", "2026-10-10", "--note", "new seal", "--out", out])
    assert res.exit_code == 0 and "recorded a repair of axis-1 at 2026-10-10" in res.output
    res = _report([fleet, "--out", out, "--jobs", "1", *FAST])
    assert "0 logs analysed" in res.output
    a1 = next(a for a in _load(out)["actuators"] if a["actuator"] == "axis-1")
    assert a1["repairs"] == ["2026-10-10T00:00:00Z"]
    leak = next(i for i in a1["indicators"] if i["name"] == "leak_p")
    assert [p["in_trend"] for p in leak["points"]] == [False, False, True, True]
    assert leak["trend"] is None and "no trend yet (2 usable logs since the last repair" in leak["statement"]


def test_second_run_on_a_locked_history_says_so_and_exits_cleanly(fleet, tmp_path):
    out = tmp_path / "out"
    with RunLock(out / "history.sqlite"):
        res = _report([fleet, "--out", out, *FAST])
    assert res.exit_code == 0
    assert "another pneudiag report is running on this history" in res.output
    assert not (out / "health.json").exists()


def test_exit_codes_healthy_and_unreadable(fleet, tmp_path):
    healthy = tmp_path / "healthy"
    healthy.mkdir()
    for f in ("axis-2_w0.csv", "axis-2_w1.csv"):
        shutil.copy(fleet / f, healthy / f)
    res = _report([healthy, "--out", tmp_path / "o1", "--history", tmp_path / "h.sqlite", *FAST])
    assert res.exit_code == 0, res.output
    shutil.copy(fleet / "broken.csv", healthy / "broken.csv")
    res = _report([healthy, "--out", tmp_path / "o1", "--history", tmp_path / "h.sqlite", *FAST])
    assert res.exit_code == 3
    res = _report([str(healthy / "*.parquet"), "--out", tmp_path / "o2", *FAST])
    assert res.exit_code == 3 and "the pattern matches no file" in res.output


def test_usage_errors(tmp_path):
    assert _report(["--out", tmp_path]).exit_code == 2
    res = _report([tmp_path, "--since", "yesterday", "--out", tmp_path])
    assert res.exit_code == 2 and "--since 'yesterday': not an ISO 8601" in res.output
    res = _report([tmp_path, "--rig", "axis-1=/no/such.toml", "--out", tmp_path])
    assert res.exit_code == 2 and "/no/such.toml" in res.output


def test_html_page_is_self_contained_with_figures(local_run, fleet, tmp_path):
    out = tmp_path / "out"
    shutil.copytree(local_run[1], out)
    res = _report([fleet, "--out", out, "--jobs", "1", "--indicator-window", "3"])
    assert res.exit_code == 1 and "0 logs analysed" in res.output
    html = (out / "health.html").read_text()
    assert html.count("<img") == 4 and html.count('src="data:image/png;base64,') == 4  # 2 actuators x 2 figures
    assert "http://" not in html and "https://" not in html and "<script" not in html
    assert "leak in chamber p growing" in html and "FAULTY" in html


def test_local_process_pool_gives_the_same_report(local_run, fleet, tmp_path):
    out = tmp_path / "out"
    res = _report([fleet, "--out", out, "--jobs", "2", *FAST])
    assert res.exit_code == 1, res.output
    doc = _load(out)
    assert doc["run"]["runner"] == "local, 2 processes" and doc["run"]["analysed"] == 8
    assert _comparable(doc) == _comparable(_load(local_run[1]))


# ----------------------------------------------------------------------------- dask, for real

def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_for_port(port: int, proc, timeout: float = 60.0) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if proc.poll() is not None:
            raise RuntimeError(f"dask scheduler exited with {proc.returncode}")
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.2)
    raise TimeoutError(f"no scheduler on port {port}")


@pytest.fixture(scope="module")
def dask_cluster(tmp_path_factory):
    pytest.importorskip("distributed")
    port = _free_port()
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    logs = tmp_path_factory.mktemp("dask")
    dask_cli = [sys.executable, "-m", "distributed.cli.dask_scheduler"]
    sched = subprocess.Popen(dask_cli + ["--host", "127.0.0.1", "--port", str(port), "--no-dashboard"],
                             stdout=open(logs / "scheduler.log", "w"), stderr=subprocess.STDOUT, env=env)
    workers = []
    try:
        _wait_for_port(port, sched)
        for i in range(2):
            workers.append(subprocess.Popen(
                [sys.executable, "-m", "distributed.cli.dask_worker", f"tcp://127.0.0.1:{port}", "--nthreads", "1",
                 "--host", "127.0.0.1", "--no-dashboard", "--name", f"w{i}"],
                stdout=open(logs / f"worker{i}.log", "w"), stderr=subprocess.STDOUT, env=env))
        yield f"tcp://127.0.0.1:{port}", workers
    finally:
        for p in workers + [sched]:
            p.terminate()
        for p in workers + [sched]:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()


def test_dask_cluster_gives_the_same_report_as_local(dask_cluster, local_run, fleet, tmp_path):
    address, _ = dask_cluster
    _, local_out = local_run
    out = tmp_path / "out"
    res = _report([fleet, "--out", out, "--scheduler", address, *FAST])
    assert res.exit_code == 1, res.output
    doc = _load(out)
    assert doc["run"]["runner"] == f"dask {address}" and doc["run"]["analysed"] == 8
    assert _comparable(doc) == _comparable(_load(local_out))
    # and its history skips them next time, as a local one does
    res = _report([fleet, "--out", out, "--scheduler", address, *FAST])
    assert "0 logs analysed, 8 already in the history" in res.output


def test_a_lost_workers_tasks_are_retried(dask_cluster, fleet, tmp_path):
    """Kill a worker (SIGKILL) as the first result arrives: the other one finishes every log.
    Runs last: it leaves the cluster with one worker."""
    address, workers = dask_cluster
    cfg = ReportConfig(Rig(), {}, load_rules(None), indicator_window_s=3.0)

    class KillOne(Progress):
        killed = False

        def advance(self, rec):
            if not self.killed:
                workers[0].kill()
                self.killed = True

    with History(tmp_path / "h.sqlite") as h:
        health = run_report([str(fleet)], h, cfg, RunOptions(scheduler=address), KillOne())
        assert workers[0].wait(timeout=10) != 0
        assert health.run["analysed"] == 8 and len(h.known(cfg.config_hash)) == 8
        assert not any("worker failed" in (l.error or "") for l in h.current_logs(cfg.config_hash))


def test_since_limits_the_report_to_recent_logs(local_run, fleet, tmp_path):
    out = tmp_path / "out"
    shutil.copytree(local_run[1], out)
    res = _report([fleet, "--out", out, "--since", "2026-10-10", *FAST])
    doc = _load(out)
    a1 = next(a for a in doc["actuators"] if a["actuator"] == "axis-1")
    assert [e["time"][:10] for e in a1["timeline"]] == ["2026-10-15", "2026-10-22"]
    assert doc["since"] == "2026-10-10T00:00:00Z" and res.exit_code == 1
