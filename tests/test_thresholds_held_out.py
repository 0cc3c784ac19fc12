"""Thresholds set on held-out residuals, of one order up and down (engine.calibrate CROSS_*, SIGN_FLOOR).

On the independent plant's rig f5 (20 mm bore, 100 mm stroke, vertical), commissioned as the
detection suite does it (nameplate, `identify`, calibration on 3 min of healthy logs), the
in-sample calibration gave the chamber-n residual an upward threshold of 36 against 706 for the
downward one: in training that residual's upward CUSUM never left zero for long. A dwell near the
top of the stroke, which the training had visited only briefly, leaves it at about +1 sigma for
seconds, and five of the quick suite's 120 s healthy logs alarmed there (BENCHMARKS.md,
"Held-out thresholds")."""

from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path

import pytest

from pneudiag.engine import calibrate as calibrate_mod
from pneudiag.engine.rules import load_rules

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))


@pytest.fixture(scope="module")
def foreign_f5():
    from detection_foreign import HEALTHY_ORDER, TRAIN_LOG_S, fit_foreign
    from foreign import LogSpec, benchmark_rigs, simulate_log

    rig = benchmark_rigs((5,))["f5"]
    fitted, info = fit_foreign(rig, 3.0)
    assert info["fit"] == "ok"
    logs = [(f"train{i}", simulate_log(rig, LogSpec(HEALTHY_ORDER[i % 4], TRAIN_LOG_S, seed=50_000 + i))[0].actuator(),
             rig.nameplate.null_V) for i in range(info["train_logs"])]
    # the 120 s healthy closed-loop log of the quick suite that alarmed at 66.5 s before
    dwell, _ = simulate_log(rig, LogSpec("track", 120.0, 70_048))
    with pytest.MonkeyPatch.context() as mp:  # the calibration before: in-sample, no floor across signs
        mp.setattr(calibrate_mod, "SIGN_FLOOR", 0.0)
        mp.setattr(calibrate_mod, "CROSS_MIN_LOGS", 10**6)
        before, notes_before = calibrate_mod.commission(logs, replace(fitted, calibration={}))
    assert not any("held-out" in n for n in notes_before)
    return fitted, info, before, dwell


def _analyse(rig_model, log):
    from pneudiag.analysis import Analyzer

    return list(Analyzer(rig_model, load_rules(), keep_traces=False).analyze_log(log, "t"))[0]


def test_mapped_residuals_have_up_and_down_thresholds_of_one_order(foreign_f5):
    fitted, _, before, _ = foreign_f5
    res = fitted.calibration["residuals"]
    mapped = [n for n, v in res.items() if v.get("error_map")]
    assert {"kalman.pressure_p", "kalman.pressure_n", "kalman.position"} <= set(mapped)
    for name in mapped:
        up, down = res[name]["h_up"], res[name]["h_down"]
        assert up >= calibrate_mod.SIGN_FLOOR * down - 1e-9 and down >= calibrate_mod.SIGN_FLOOR * up - 1e-9, (name, up, down)
    old = before.calibration["residuals"]["kalman.pressure_n"]
    assert old["h_up"] < 0.2 * old["h_down"]  # what the floor mends


def test_thresholds_are_set_on_held_out_residuals(foreign_f5):
    fitted, info, before, _ = foreign_f5
    assert any("held-out residuals" in n and "6 fits" in n for n in info["calibration_notes"])
    new, old = fitted.calibration["residuals"], before.calibration["residuals"]
    # the maps are the same (fitted on all the logs); only the residuals the thresholds see differ
    assert new["kalman.pressure_p"]["error_map"]["beta"] == old["kalman.pressure_p"]["error_map"]["beta"]
    # a map explains its own training log better than a held-out one: the held-out variance statistics
    # (which the sign floor does not touch) come out higher for the pressures and the position
    for name in ("kalman.pressure_p", "kalman.pressure_n", "kalman.position"):
        assert new[name]["h_var"] >= old[name]["h_var"], (name, new[name]["h_var"], old[name]["h_var"])
    assert new["kalman.position"]["h_var"] > 1.1 * old["kalman.position"]["h_var"]


def test_a_dwell_near_the_top_of_the_stroke_is_not_an_alarm(foreign_f5):
    fitted, _, before, dwell = foreign_f5
    res = _analyse(fitted, dwell)
    assert res.status == "healthy" and not res.faults, [(f.label, f.detected_s) for f in res.faults]
    old = _analyse(before, dwell)
    assert old.status == "faulty"
    f = old.faults[0]
    assert 60.0 < f.detected_s < 70.0 and f.evidence[0].startswith("kalman.pressure_n"), (f.label, f.detected_s, f.evidence)
