"""The command line as a user meets it: commands, exit codes (CONTRACT §4), JSON (§5), errors."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from pneudiag.cli import app
from pneudiag.io import read_log

runner = CliRunner()
ROOT = Path(__file__).resolve().parents[1]
SAMPLES = ROOT / "sample_logs"


def run(*args):
    return runner.invoke(app, [str(a) for a in args])


def test_help_lists_every_contract_command():
    out = run("--help").output
    for cmd in ("fit", "analyze", "watch", "report", "simulate", "validate"):
        assert cmd in out


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    d = tmp_path_factory.mktemp("logs")
    assert run("simulate", "-o", d / "healthy.csv", "--profile", "track", "--duration", "8", "--seed", "3").exit_code == 0
    assert run("simulate", "-o", d / "leak.csv", "--profile", "track", "--duration", "8", "--seed", "4",
               "--fault", "leakage/chamber_p/external:0.085mm^2@4").exit_code == 0
    (d / "broken.csv").write_text("# rig: x\ntime[s],position[mm]\n0,1\n0.001,abc\n")
    return d


def test_simulate_with_no_options_writes_the_papers_square_wave(tmp_path):
    r = run("simulate", "-o", tmp_path / "sq.csv")
    assert r.exit_code == 0, r.output
    log = read_log(tmp_path / "sq.csv")
    cmd = log.actuator()["valve_cmd"]
    assert sorted(set(cmd.round(3))) == [4.4, 5.6]  # 0.6 V about the 5 V null
    assert log.duration_s == pytest.approx(10.0)
    truth = json.loads((tmp_path / "sq.truth.json").read_text())
    assert truth["profile"] == "square" and truth["faults"] == [] and truth["healthy"]


def test_simulate_bad_fault_is_a_usage_error(tmp_path):
    r = run("simulate", "-o", tmp_path / "x.csv", "--fault", "leak@3")
    assert r.exit_code == 2 and "expected [ACTUATOR.]CLASS/COMPONENT/KIND" in r.output
    assert "Traceback" not in r.output


def test_analyze_exit_codes(logs):
    assert run("analyze", logs / "healthy.csv").exit_code == 0
    assert run("analyze", logs / "leak.csv").exit_code == 1
    assert run("analyze", logs / "broken.csv").exit_code == 3
    assert run("analyze", logs / "broken.csv", logs / "leak.csv").exit_code == 1
    assert run("analyze", logs / "healthy.csv", "--format", "yaml").exit_code == 2
    assert run("analyze", logs / "healthy.csv", "--rig", logs / "nope.toml").exit_code == 2


def test_analyze_json_follows_the_contract(logs):
    r = run("analyze", logs / "leak.csv", logs / "broken.csv", logs / "healthy.csv", "--format", "json")
    doc = json.loads(r.stdout)
    assert doc["schema"] == "pneudiag.report/1"
    by_file = {Path(x["file"]).name: x for x in doc["results"]}
    leak = by_file["leak.csv"]
    assert leak["status"] == "faulty" and leak["error"] is None and leak["actuator"] == "axis-1"
    f = leak["faults"][0]
    assert (f["class"], f["component"], f["kind"], f["unit"]) == ("leakage", "chamber_p", "external", "mm^2")
    assert 4.0 <= f["detected_s"] <= 5.0 and f["onset_s"] <= f["detected_s"]
    assert f["magnitude"] == pytest.approx(0.085, rel=0.15) and 0 < f["confidence"] <= 1
    assert isinstance(f["alternatives"], list)
    broken = by_file["broken.csv"]
    assert broken["status"] == "error" and broken["faults"] == []
    assert "line 4" in broken["error"] and "abc" in broken["error"]
    assert by_file["healthy.csv"]["status"] == "healthy" and by_file["healthy.csv"]["faults"] == []


def test_analyze_writes_reports_atomically_in_each_format(logs, tmp_path):
    for fmt, needle in (("html", "data:image/png;base64,"), ("md", "| "), ("json", '"schema"'), ("text", "FAULTY")):
        out = tmp_path / f"report.{fmt}"
        r = run("analyze", logs / "leak.csv", "--format", fmt, "--out", out)
        assert r.exit_code == 1, r.output
        assert needle in out.read_text()
    assert not list(tmp_path.glob(".*.tmp"))


def test_a_bad_file_gets_one_line_and_no_traceback(logs):
    r = run("analyze", logs / "broken.csv")
    assert "Traceback" not in r.output
    assert "broken.csv" in r.output and "line 4" in r.output and "not a number" in r.output


def test_validate_prints_fits_and_writes_the_figure(tmp_path):
    run("simulate", "-o", tmp_path / "sq.csv", "--duration", "4")
    r = run("validate", tmp_path / "sq.csv", "--plot", tmp_path / "fig.png")
    assert r.exit_code == 0, r.output
    for ch in ("position", "pressure_p", "pressure_n"):
        assert ch in r.output
    assert (tmp_path / "fig.png").read_bytes()[:4] == b"\x89PNG"
    r = run("validate", tmp_path / "sq.csv", "--format", "json", "--no-plot")
    doc = json.loads(r.stdout)
    fits = {c["channel"]: c for c in doc["results"][0]["channels"]}
    assert fits["position"]["vaf_nonlinear"] > 99.0  # the nonlinear model tracks its own simulation


def test_rules_check(tmp_path):
    assert run("rules", "check", ROOT / "rules" / "default.toml").exit_code == 0
    bad = tmp_path / "bad.toml"
    bad.write_text((ROOT / "rules" / "default.toml").read_text().replace('estimator = "plant:leak_p"', 'estimator = "magic"'))
    r = run("rules", "check", bad)
    assert r.exit_code == 2 and "bad.toml" in r.output and "unknown estimator 'magic'" in r.output


def test_sample_logs_are_diagnosed_as_their_ground_truth():
    """The README's first command: every bundled log's verdict matches its truth file."""
    r = run("analyze", SAMPLES, "--format", "json")
    assert r.exit_code == 1
    doc = json.loads(r.stdout)
    for res in doc["results"]:
        truth = json.loads(Path(res["file"]).with_name(Path(res["file"]).stem + ".truth.json").read_text())
        mine = [f for f in truth["faults"] if f["actuator"] == res["actuator"]]
        if not mine:
            assert res["status"] == "healthy", (res["file"], res["actuator"], res["faults"])
            continue
        assert res["status"] == "faulty", res["file"]
        got = res["faults"][0]
        want = mine[0]
        assert (got["class"], got["component"], got["kind"]) == (want["class"], want["component"], want["kind"]), res["file"]
        assert got["detected_s"] >= want["onset_s"]


REALDATA = next((p for p in (ROOT.parent / "shared" / "realdata", Path("/work/shared/realdata")) if p.is_dir()), None)


@pytest.mark.skipif(REALDATA is None, reason="shared/realdata not present")
def test_real_festo_log_with_two_channels_gets_an_honest_report():
    mat = REALDATA / "festo_cylinder_wbident" / "data.mat"
    r = run("analyze", mat, "--format", "json", "--map", "time=t:s", "--map", "position=desl:mm", "--map", "pressure_p=press:bar")
    res = json.loads(r.stdout)["results"][0]
    assert res["channels"] == ["position", "pressure_p"]
    assert any("without valve_cmd" in line for line in res["cannot_detect"])
    assert any("below half an atmosphere" in n for n in res["notes"])  # 'bar' here is not absolute
    # Not a fault: the built-in rig is not this machine, and the report says so.
    assert res["status"] == "error" and "does not describe this machine" in res["error"]
    assert r.exit_code == 3


@pytest.mark.skipif(REALDATA is None, reason="shared/realdata not present")
def test_real_pressure_decay_tests_rank_the_aluminium_chamber_tightest():
    r = run("analyze", REALDATA / "pressure_decay_zillen", "--format", "json", "--delimiter", ";", "--no-header",
            "--thousands", ".", "--map", "time=col0:ms", "--map", "pressure_p=col2:barg")
    res = {Path(x["file"]).stem: x for x in json.loads(r.stdout)["results"]}
    assert all(x["mode"] == "leak_test" for x in res.values())
    decay = {k: x["leak_test"]["decay_percent_per_min"] for k, x in res.items()}
    assert min(decay, key=decay.get) == "Aluminium"
    assert res["Aluminium"]["status"] == "healthy"
    assert res["Ultimaker_015"]["status"] == res["Ultimaker_020"]["status"] == "faulty"
    assert r.exit_code == 1


def test_an_internal_error_in_one_actuator_is_its_error_and_the_others_go_on(monkeypatch, tmp_path):
    from pneudiag.engine import pipeline

    real = pipeline.Diagnoser.diagnose_actuator

    def flaky(self, act, *a, **k):
        if act.name == "axis-2":
            raise ZeroDivisionError("boom")
        return real(self, act, *a, **k)

    monkeypatch.setattr(pipeline.Diagnoser, "diagnose_actuator", flaky)
    path = tmp_path / "two.csv"
    src = read_log(SAMPLES / "healthy_square.csv").actuator()
    cols = ["time[s]"] + [f"{a}.{ch}" for a in ("axis-1", "axis-2") for ch in src.channels]
    rows = [",".join(cols)]
    for i in range(src.n_samples):
        rows.append(",".join([f"{src.time_s[i]:.4f}"] + [repr(float(src[ch][i])) for _ in range(2) for ch in src.channels]))
    path.write_text("\n".join(rows) + "\n")
    r = run("analyze", path, "--format", "json")
    assert r.exit_code == 3, r.output  # no fault, one actuator could not be analysed
    doc = json.loads(r.stdout)
    by_act = {x["actuator"]: x for x in doc["results"]}
    assert by_act["axis-1"]["status"] == "healthy"
    assert by_act["axis-2"]["status"] == "error"
    assert by_act["axis-2"]["error"].startswith("internal error: ZeroDivisionError: boom")
    assert "Traceback" not in r.output
    dbg = run("--debug", "analyze", path, "--format", "json")
    assert dbg.exit_code == 3 and "Traceback" in dbg.output and "flaky" in dbg.output


def test_analyze_on_two_processes_reports_the_same_as_one(logs):
    """--jobs 2 spreads the files over two processes; the report (order included) is the same,
    and a file that cannot be read is still its own error entry."""
    one = run("analyze", logs, "--format", "json", "--jobs", "1")
    two = run("analyze", logs, "--format", "json", "--jobs", "2")
    assert one.exit_code == two.exit_code == 1, two.output
    a, b = json.loads(one.stdout), json.loads(two.stdout)
    assert a == b
    by_file = {Path(r["file"]).name: r for r in b["results"]}
    assert by_file["leak.csv"]["status"] == "faulty"
    assert by_file["leak.csv"]["faults"][0]["component"] == "chamber_p"
    assert by_file["broken.csv"]["status"] == "error" and by_file["healthy.csv"]["status"] == "healthy"


def test_analyze_uses_processes_only_when_the_batch_pays_for_them(tmp_path, monkeypatch):
    from pneudiag import batch

    small = [tmp_path / f"{i}.csv" for i in range(3)]
    for f in small:
        f.write_bytes(b"x" * 1000)
    monkeypatch.setattr(batch, "available_cores", lambda: 2)
    assert batch.worth_processes(small, None) == 1  # 3 kB: start-up would dominate
    assert batch.worth_processes(small[:1], 4) == 1  # never more processes than files
    assert batch.worth_processes(small, 2) == 2
    monkeypatch.setattr(batch, "PARALLEL_MIN_BYTES", 2000)
    assert batch.worth_processes(small, None) == 2  # one per core


class _CrashOn:
    """Analyzer settings whose worker-side analyzer dies (no Python exception: the process ends)
    on a file named crash*.csv, as a crash below Python would."""

    def __init__(self, settings):
        self.settings = settings

    def build(self):
        analyzer = self.settings.build()
        plain = analyzer.analyze_file

        def analyze_file(path, progress=None):
            import multiprocessing
            import os

            if Path(path).name.startswith("crash") and multiprocessing.parent_process() is not None:
                os._exit(7)
            return plain(path, progress)

        analyzer.analyze_file = analyze_file
        return analyzer


def test_the_workers_path_gives_the_inline_results_and_a_crash_costs_only_its_file(logs, tmp_path):
    import shutil

    from pneudiag.batch import AnalyzerSettings, analyze_files
    from pneudiag.engine.rules import load_rules
    from pneudiag.model.params import Rig

    files = [logs / "healthy.csv", logs / "leak.csv", logs / "broken.csv"]
    settings = AnalyzerSettings(Rig(), load_rules(None), None, 2.0, False, False)
    inline = analyze_files(files, settings, 1)
    by_workers = analyze_files(files, settings, 2, calling_process_works=False)
    assert [r.to_json() for r in by_workers] == [r.to_json() for r in inline]
    assert [r.status for r in inline] == ["healthy", "faulty", "error"]
    crash = tmp_path / "crash.csv"
    shutil.copy(logs / "healthy.csv", crash)
    done = []
    out = analyze_files([crash] + files, _CrashOn(settings), 2, done.append, calling_process_works=False)
    assert out[0].status == "error" and "crashed" in out[0].error and out[0].file == str(crash)
    assert [r.to_json() for r in out[1:]] == [r.to_json() for r in inline]  # the rest, by this process
    assert sorted(map(str, done)) == sorted(map(str, [crash] + files))
