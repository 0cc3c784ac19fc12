"""Fleet reports' pieces: trends and time to alarm, the history, log times, indicators, limits."""

from __future__ import annotations

import datetime as dt

import numpy as np
import pytest

from pneudiag.engine.rules import load_rules
from pneudiag.errors import UsageError
from pneudiag.fleet.config import ReportConfig
from pneudiag.fleet.health import load_alarm_sizes
from pneudiag.fleet.history import History
from pneudiag.fleet.indicators import fit_indicators
from pneudiag.fleet.lock import Busy, RunLock
from pneudiag.fleet.tasks import ActuatorRecord, FileRecord, log_time
from pneudiag.fleet.trends import DAY_S, WEEK_S, fit_trend, time_to_alarm
from pneudiag.logdata import ActuatorLog, Log
from pneudiag.engine.pipeline import Diagnoser
from pneudiag.sim.faultspec import parse_fault
from pneudiag.sim.simulate import SimConfig, simulate

T0 = dt.datetime(2026, 10, 1, tzinfo=dt.timezone.utc).timestamp()


# ------------------------------------------------------------------------------------ trends

def test_growing_series_gives_a_significant_slope_and_a_crossing_interval_around_the_truth():
    rng = np.random.default_rng(3)
    t = T0 + np.arange(8) * WEEK_S
    slope, sigma = 0.01 / WEEK_S, 0.002  # 0.01 mm^2 per week, 0.002 mm^2 per log
    y = 0.01 + slope * (t - T0) + rng.normal(0, sigma, len(t))
    tr = fit_trend(t, y, np.full(len(t), sigma))
    assert tr.significant and tr.p_value < 1e-4
    assert tr.slope_per_week == pytest.approx(0.01, abs=3 * tr.slope_std_per_week)
    tta = time_to_alarm(tr, 0.1, two_sided=False, rng=np.random.default_rng(0))
    truth = T0 + (0.1 - 0.01) / slope  # when the true line reaches 0.1
    assert tr.t_ref + tta.low_s <= truth <= tr.t_ref + tta.high_s
    assert tta.low_s < tta.median_s < tta.high_s
    # well-determined slope: the delta method and the Monte Carlo median agree closely
    assert tta.delta_s == pytest.approx(tta.median_s, rel=0.05)
    assert tta.reach_probability == 1.0


def test_flat_series_has_no_significant_trend():
    rng = np.random.default_rng(5)
    t = T0 + np.arange(10) * WEEK_S
    y = rng.normal(0.0, 0.002, len(t))
    tr = fit_trend(t, y, np.full(len(t), 0.002))
    assert not tr.significant and tr.p_value > 0.05


def test_scatter_beyond_the_stated_sigma_widens_the_slope_uncertainty():
    rng = np.random.default_rng(1)
    t = T0 + np.arange(12) * WEEK_S
    y = 1e-3 * np.arange(12) + rng.normal(0, 0.05, 12)  # scatter 50x the stated sigma
    tr = fit_trend(t, y, np.full(12, 1e-3))
    assert tr.birge > 10
    assert not tr.significant  # the stated sigma alone would make this slope "significant"


def test_two_sided_indicator_heads_for_the_negative_alarm_and_a_receding_one_gets_no_date():
    t = T0 + np.arange(6) * WEEK_S
    y = -0.1 * np.arange(6) + np.array([0.01, -0.01, 0.0, 0.01, -0.01, 0.0])
    tr = fit_trend(t, y, np.full(6, 0.01))
    tta = time_to_alarm(tr, 1.0, two_sided=True)
    assert tta.target == -1.0 and tta.median_s / WEEK_S == pytest.approx(5.0, rel=0.1)
    assert time_to_alarm(tr, 1.0, two_sided=False) is None  # a leak that shrinks never reaches its alarm


def test_indicator_already_past_its_alarm_size():
    t = T0 + np.arange(4) * DAY_S
    tr = fit_trend(t, np.array([0.9, 1.0, 1.1, 1.2]), np.full(4, 0.01))
    tta = time_to_alarm(tr, 1.0, two_sided=False)
    assert tta.already and tta.median_s == 0.0


def test_too_few_points_give_no_trend():
    assert fit_trend(np.array([T0, T0 + 1]), np.array([0.0, 1.0]), np.array([0.1, 0.1])) is None


# ------------------------------------------------------------------------------------ history

def _record(h, cfg="c1", verdict="healthy", value=0.01):
    return FileRecord(h, cfg, f"/logs/{h}.csv", 10, T0, "ok", None, T0, T0 + 5, "metadata", "0.1.0", "r",
                      [ActuatorRecord("axis-1", "seed", "rh", verdict, None, "operation", [],
                                      [("leak_p", value, 0.001, False)], [])])


def test_history_keys_by_content_and_configuration(tmp_path):
    with History(tmp_path / "h.sqlite") as h:
        h.store(_record("aaa"))
        h.store(_record("bbb", verdict="faulty"))
        assert h.known("c1") == {"aaa", "bbb"}
        assert h.known("c2") == set()  # another rig, rules or version: analysed again
        h.store(_record("aaa", cfg="c2", value=0.02))
        logs = h.current_logs("c2")
        assert sorted((l.content_hash, l.config_hash) for l in logs) == [("aaa", "c2"), ("bbb", "c1")]
        recs = h.actuator_records([l.id for l in logs])
        by_hash = {l.content_hash: recs[l.id][0] for l in logs}
        assert by_hash["aaa"].indicators == [("leak_p", 0.02, 0.001, False)]
        assert by_hash["bbb"].verdict == "faulty"
        h.add_repair("axis-1", T0 + 3 * DAY_S)
        assert h.repairs() == {"axis-1": [T0 + 3 * DAY_S]}
    # WAL mode, and it persists
    with History(tmp_path / "h.sqlite") as h:
        assert h.db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
        assert h.known("c1") == {"aaa", "bbb"}


def test_history_refuses_a_file_that_is_not_one(tmp_path):
    bad = tmp_path / "h.sqlite"
    bad.write_text("not a database, just text " * 100)
    with pytest.raises(UsageError, match="not a pneudiag history"):
        History(bad)


def test_run_lock_is_exclusive(tmp_path):
    with RunLock(tmp_path / "h.sqlite"):
        with pytest.raises(Busy, match="another pneudiag report is running"):
            with RunLock(tmp_path / "h.sqlite"):
                pass
    with RunLock(tmp_path / "h.sqlite"):  # released
        pass


# ------------------------------------------------------------------------------------ log time

def _log(t, metadata):
    return Log("x", t, {"a": ActuatorLog("a", t, {})}, metadata)


def test_log_time_from_metadata_then_absolute_column_then_mtime():
    t = np.arange(0, 5.001, 0.001)
    start, end, src, notes = log_time(_log(t, {"start_time": "2026-11-03T06:00:00+01:00"}), 0.0)
    assert src == "metadata" and start == dt.datetime(2026, 11, 3, 5, 0, tzinfo=dt.timezone.utc).timestamp()
    assert end == pytest.approx(start + 5.0) and not notes
    _, _, _, notes = log_time(_log(t, {"start_time": "2026-11-03 06:00"}), 0.0)
    assert "no time zone" in notes[0]
    start, _, src, _ = log_time(_log(1.79e9 + t, {}), 0.0)
    assert src == "time_column" and start == 1.79e9
    start, end, src, _ = log_time(_log(t, {"start_time": "last tuesday"}), 1.7e9)
    assert src == "mtime" and end == 1.7e9 and start == pytest.approx(1.7e9 - 5.0)


# ------------------------------------------------------------------------------------ indicators

@pytest.fixture(scope="module")
def diagnoser():
    from pneudiag.model.params import Rig

    return Diagnoser(Rig(), load_rules(None), keep_traces=False)


def _indicators(diagnoser, faults=(), seed=0):
    log, _ = simulate(diagnoser.rig, SimConfig(profile="track", duration_s=6.0, seed=seed, faults=faults))
    act = next(iter(log.actuators.values()))
    ms, notes = fit_indicators(diagnoser, act, log.valve_null_v, window_s=5.0)
    return {m.indicator: m for m in ms}, notes


def test_indicators_size_a_chamber_leak_and_flag_the_others(diagnoser):
    ms, notes = _indicators(diagnoser, (parse_fault("leakage/chamber_p/external:0.05mm^2@0"),))
    leak = ms["leak_p"]
    assert leak.value == pytest.approx(0.05, abs=0.005) and 0 < leak.std < 0.01
    assert not leak.confounded
    # the fits that absorb part of the leak are left out of trends; those that explain nothing stay
    assert ms["leak_piston"].confounded and ms["valve_null_shift"].confounded
    assert not ms["leak_n"].confounded and abs(ms["leak_n"].value) < 0.005
    assert "leak in chamber p explains this log best" in notes[0]


def test_indicators_of_a_healthy_log_are_near_zero(diagnoser):
    ms, _ = _indicators(diagnoser, seed=4)
    assert {"leak_p", "leak_n", "leak_piston", "valve_gain_loss", "valve_null_shift", "friction_increase",
            "bias_position", "bias_pressure_p", "bias_pressure_n", "bias_acceleration"} <= set(ms)
    assert not any(m.confounded for m in ms.values())
    assert abs(ms["leak_p"].value) < 0.005 and abs(ms["leak_n"].value) < 0.005
    assert abs(ms["bias_pressure_p"].value) < 1.0  # kPa


def test_indicators_need_a_long_enough_log(diagnoser):
    log, _ = simulate(diagnoser.rig, SimConfig(profile="track", duration_s=1.0))
    ms, notes = fit_indicators(diagnoser, next(iter(log.actuators.values())), None)
    assert ms == [] and "too short" in notes[0]


# ------------------------------------------------------------------------------------ limits

def test_limits_file(tmp_path):
    p = tmp_path / "limits.toml"
    p.write_text("[alarm]\nleak_p = 0.05\nbias_position = 1\n")
    assert load_alarm_sizes(p) == {"leak_p": 0.05, "bias_position": 1.0}
    p.write_text("[alarm]\nleak_q = 0.05\n")
    with pytest.raises(UsageError, match="alarm.leak_q: unknown indicator"):
        load_alarm_sizes(p)
    p.write_text("[alarm]\nleak_p = -1\n")
    with pytest.raises(UsageError, match="must be a number > 0"):
        load_alarm_sizes(p)


def test_configuration_hash_changes_with_rig_and_rules_not_with_rules_path(tmp_path):
    from pneudiag.engine.rules import default_rules_path
    from pneudiag.model.params import Load, Rig

    base = ReportConfig(Rig(), {}, load_rules(None))
    copy = tmp_path / "rules.toml"
    copy.write_text(default_rules_path().read_text())
    assert ReportConfig(Rig(), {}, load_rules(copy)).config_hash == base.config_hash
    heavier = Rig().with_(load=Load(moving_mass_kg=2.0))
    assert ReportConfig(heavier, {}, load_rules(None)).config_hash != base.config_hash
    assert ReportConfig(Rig(), {"axis-3": heavier}, load_rules(None)).config_hash != base.config_hash


def test_task_uses_the_actuators_own_rig_and_never_raises_on_a_bad_file(tmp_path):
    from pneudiag.fleet.tasks import Job, analyse
    from pneudiag.io import write_log
    from pneudiag.model.params import Rig

    log, _ = simulate(Rig(), SimConfig(profile="track", duration_s=4.0, actuators=2, seed=2))
    path = tmp_path / "two.csv"
    write_log(log, path)
    cfg = ReportConfig(Rig(), {"axis-2": Rig(name="other")}, load_rules(None), indicator_window_s=3.0)
    rec = analyse(Job(str(path), "h", path.stat().st_size, path.stat().st_mtime), cfg)
    assert rec.status == "ok" and rec.time_source == "mtime"
    assert [(a.actuator, a.rig_name) for a in rec.actuators] == [("axis-1", "seed"), ("axis-2", "other")]
    assert all(a.indicators for a in rec.actuators)
    bad = tmp_path / "bad.parquet"
    bad.write_bytes(b"PAR1 this is not parquet")
    rec = analyse(Job(str(bad), "b", 10, 0.0), cfg)
    assert rec.status == "unreadable" and rec.error and not rec.actuators
    rec = analyse(Job(str(tmp_path / "gone.csv"), "g", 10, 0.0, data=b"time[s],position[mm]\n0,1\nx,2\n"), cfg)
    # bytes sent to a remote worker: the message names the row, not the worker's temporary copy
    assert rec.status == "unreadable" and "not a number" in rec.error and "pneudiag-" not in rec.error


def test_a_leak_test_log_sizes_the_leak_indicator():
    from pathlib import Path

    from pneudiag.fleet.tasks import Job, analyse

    p = Path(__file__).resolve().parents[1] / "sample_logs" / "leak_test_chamber_p.csv"  # truth: 0.005 mm^2
    rec = analyse(Job(str(p), "lt", p.stat().st_size, p.stat().st_mtime), ReportConfig(rules=load_rules(None)))
    (a,) = rec.actuators
    assert a.mode == "leak_test" and a.verdict == "faulty"
    ((name, value, std, confounded),) = a.indicators
    assert name == "leak_p" and value == pytest.approx(0.005, rel=0.05) and 0 < std < 0.001 and not confounded


def _crash_on_marked(job, config):
    """A task that kills its process (as a crash below Python would) on one log."""
    import os

    from pneudiag.fleet.tasks import FileRecord

    if job.path.endswith("crash.csv"):
        os._exit(70)
    return FileRecord(job.content_hash, config.config_hash, job.path, job.size, job.mtime, "ok")


def test_a_log_that_kills_its_worker_process_does_not_stop_the_pool(monkeypatch):
    from pneudiag.fleet import runners
    from pneudiag.fleet.tasks import Job

    monkeypatch.setattr(runners, "analyse", _crash_on_marked)  # the pool pickles it by reference
    monkeypatch.setattr(runners, "warm_up", lambda: "")
    jobs = [Job(f"/logs/{n}.csv", n, 1, 0.0) for n in ("a", "b", "crash", "c", "d")]
    recs = {r.content_hash: r for r in runners.run_pool(jobs, ReportConfig(rules=load_rules(None)), 2)}
    assert set(recs) == {"a", "b", "crash", "c", "d"}
    assert recs["crash"].status == "unreadable" and "crashed" in recs["crash"].error
    assert all(recs[k].status == "ok" for k in "abcd")
