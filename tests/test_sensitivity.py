"""Sensitivity: the smallest sensor faults a calibrated rig finds, added to its healthy logs."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from pneudiag import sensitivity as S
from pneudiag.analysis import Analyzer
from pneudiag.engine.rules import load_rules
from pneudiag.io.write import write_log
from pneudiag.model.params import Rig
from pneudiag.sim.faultspec import FaultSpec
from pneudiag.sim.simulate import SimConfig, simulate


def _log(seed: int, faults=(), profile="track", duration=16.0):
    log, _ = simulate(Rig(), SimConfig(profile=profile, duration_s=duration, seed=seed, faults=tuple(faults),
                                       frequency_hz=0.4))
    return log


@pytest.mark.parametrize("kind,size", [("bias", 20e3), ("drift", 2e3), ("gain", 0.05)])
def test_added_fault_reads_as_the_simulator_writes_it(kind, size):
    """The fault added to a healthy log is the log the simulator writes with that fault (up to the
    ADC step, which the simulator applies after the fault), and no other channel changes."""
    healthy = _log(3).actuator()
    faulty = _log(3, [FaultSpec("sensor", "pressure_p", kind, 9.0, size)]).actuator()
    added = S.add_sensor_fault(healthy, "pressure_p", kind, size, 9.0, np.random.default_rng(0))
    step, noise = Rig().sensors.pressure_resolution_Pa, Rig().sensors.pressure_noise_Pa
    # the simulator scales the true pressure and then adds the noise; a gain here scales the reading, noise included
    tol = step * 1.01 + (size * (6.0 * noise + step) if kind == "gain" else 0.0)
    assert np.max(np.abs(added["pressure_p"] - faulty["pressure_p"])) <= tol
    on = healthy.time_s >= 9.0
    assert np.max(np.abs(added["pressure_p"][on] - healthy["pressure_p"][on])) > 0.5 * step
    np.testing.assert_array_equal(added["pressure_p"][~on], healthy["pressure_p"][~on])
    for ch in ("position", "pressure_n", "acceleration", "valve_cmd"):
        np.testing.assert_array_equal(added[ch], healthy[ch])


def test_smallest_pressure_bias_is_found_and_half_of_it_is_not():
    rig = Rig()  # the built-in rig and its shipped calibration
    logs = [(f"h{s}", _log(s).actuator(), None) for s in (11, 12)]
    rows, notes = S.sensor_sensitivity(rig, logs, channels=("pressure_p",), kinds=("bias",))
    assert notes == []
    (r,) = rows
    assert r.fault == "sensor/pressure_p/bias" and r.logs == 2
    assert r.smallest_si is not None and r.smallest_si <= 30e3  # the seed rig finds the benchmark's nominal bias
    assert 0.0 <= r.median_delay_s < 0.5
    # the ladder: found at the smallest size, and not at half of it (unless the ladder ended there)
    tried = dict(r.tried)
    assert tried[r.smallest_si] is True
    if r.smallest_si / 2 >= S.MIN_FACTOR * r.reference_si:
        assert tried[r.smallest_si / 2] is False
    # checked apart from the search: `analyze` on each log with the fault at that size alarms after the onset
    analyzer = Analyzer(rig, load_rules(), keep_traces=False)
    cases, _ = S._cases(logs, S.MAX_LOGS)
    for i, c in enumerate(cases):
        res = S._analyse(analyzer, S._faulty(c, "pressure_p", "bias", r.smallest_si, 0, i), c)
        assert res.faults and res.faults[0].detected_s >= c.onset_s
    # and the report's naming is recorded at that size
    assert r.named_logs == 1 and r.named_channel in (0.0, 1.0)
    d = r.to_dict()
    assert d["unit"] == "kPa" and d["smallest"] == pytest.approx(r.smallest_si / 1e3)


def test_a_log_that_alarms_by_itself_is_left_out():
    rig = Rig()
    bad = S.add_sensor_fault(_log(21).actuator(), "pressure_n", "bias", 200e3, 0.0, np.random.default_rng(0))
    rows, notes = S.sensor_sensitivity(rig, [("bad", bad, None)], channels=("pressure_p",), kinds=("bias",))
    assert rows == []
    assert any(n.startswith("bad: left out: it alarms without a fault added") for n in notes)
    assert notes[-1].startswith("no healthy log")


def test_uncalibrated_rig_and_unknown_channel_are_refused():
    log = _log(5).actuator()
    with pytest.raises(ValueError, match="no calibration"):
        S.sensor_sensitivity(Rig().with_(load=replace(Rig().load, moving_mass_kg=3.0)), [("a", log, None)])
    with pytest.raises(ValueError, match="no sensor channel"):
        S.sensor_sensitivity(Rig(), [("a", log, None)], channels=("valve_cmd",))


def test_fit_cli_sensitivity(tmp_path):
    from typer.testing import CliRunner

    from pneudiag.cli import app

    paths = []
    for s in (31, 32):
        p = tmp_path / f"h{s}.csv"
        write_log(_log(s, duration=20.0), p)
        paths.append(str(p))
    runner = CliRunner()
    res = runner.invoke(app, ["fit", *paths, "-o", str(tmp_path / "r.toml"), "--no-calibrate", "--sensitivity"])
    assert res.exit_code == 2 and "--no-calibrate" in res.output
    res = runner.invoke(app, ["fit", *paths, "-o", str(tmp_path / "r.toml"), "--sensitivity-channels", "pressure_p"])
    assert res.exit_code == 2 and "needs --sensitivity" in res.output
    res = runner.invoke(app, ["fit", *paths, "-o", str(tmp_path / "r.toml"), "--sensitivity",
                              "--sensitivity-channels", "pressure_p", "--format", "json"])
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout[res.stdout.index("{"):])
    faults = {f["fault"]: f for f in doc["sensitivity"]["faults"]}
    assert set(faults) == {f"sensor/pressure_p/{k}" for k in S.KINDS}
    bias = faults["sensor/pressure_p/bias"]
    assert bias["unit"] == "kPa" and bias["smallest"] is not None and bias["logs"] == 2
    assert bias["smallest_x_reference"] == pytest.approx(bias["smallest"] / 30.0, rel=1e-3)
