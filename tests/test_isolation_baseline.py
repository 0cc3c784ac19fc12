"""What each isolation candidate gains on healthy logs (engine.isolation_baseline): the arithmetic,
the rig file, what calibration learns on an independent plant, and a fault it then names right."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from pneudiag.analysis import Analyzer
from pneudiag.engine.calibration import Calibration
from pneudiag.engine.isolate import CandidateFit
from pneudiag.engine.isolation_baseline import discount, filter_scored
from pneudiag.engine.rules import load_rules
from pneudiag.rigfile import dump_rig, rig_from_dict

import tomllib


def _rule(rid: str):
    return next(r for r in load_rules().faults if r.id == rid)


def test_discount_takes_the_healthy_gain_over_the_window_and_says_so():
    fit = CandidateFit(_rule("sensor/position/gain"), 1000.0, 0.01, 0.001)
    discount(fit, 0.25, 2000)
    assert fit.score == pytest.approx(500.0)
    assert fit.details["healthy_gain"] == pytest.approx(500.0)
    assert len(fit.evidence) == 1 and "healthy logs" in fit.evidence[0]
    untouched = CandidateFit(_rule("leakage/chamber_p/external"), 1000.0, 1e-7, 1e-8)
    discount(untouched, 0.0, 2000)  # a candidate that gains nothing on healthy logs
    assert untouched.score == 1000.0 and not untouched.evidence
    stuck = CandidateFit(_rule("sensor/position/stuck"), 3.0, decisive=True)
    discount(stuck, 0.5, 2000)  # a signal test that fired is certain: nothing to take
    assert stuck.score == 3.0


def test_only_the_filter_scored_candidates_have_a_baseline():
    kinds = {r.id: filter_scored(r) for r in load_rules().faults}
    assert kinds["sensor/position/gain"] and kinds["leakage/piston_seal/internal"] and kinds["valve/valve/stuck"]
    assert not kinds["sensor/position/stuck"] and not kinds["sensor/pressure_n/noise"]
    assert not kinds["sensor/position/dropout"]


def test_the_rig_file_keeps_the_baseline_and_older_files_have_none(foreign_f2):
    _, fitted, _ = foreign_f2
    cal = Calibration.from_dict(fitted.calibration)
    assert cal.isolation_baseline
    back = Calibration.from_dict(rig_from_dict(tomllib.loads(dump_rig(fitted))).calibration)
    assert back.isolation_baseline == pytest.approx(cal.isolation_baseline)
    older = {k: v for k, v in fitted.calibration.items() if k != "isolation_baseline"}
    assert Calibration.from_dict(older).isolation_baseline == {}


def test_calibration_learns_that_a_position_gain_soaks_up_model_error_and_a_leak_does_not(foreign_f2):
    _, fitted, _ = foreign_f2
    rates = Calibration.from_dict(fitted.calibration).isolation_baseline
    ids = {r.id for r in load_rules().faults if filter_scored(r)}
    assert set(rates) <= ids and "sensor/position/gain" in rates
    assert all(math.isfinite(v) and v >= 0.0 for v in rates.values())
    # The position gain moves the filter's piston, and so the chamber volumes the fit has wrong; a
    # chamber's leak has no such freedom (dev runs on f2: 0.70 against 0.008 per sample).
    assert rates["sensor/position/gain"] > 10.0 * max(rates["leakage/chamber_p/external"], 1e-3)


def _supply_drop_log(plant):
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    from foreign import Fault, LogSpec, nominal_faults, simulate_log

    (size,) = [s for c, comp, k, s in nominal_faults(plant) if (c, comp, k) == ("supply", "supply", "pressure_drop")]
    log, _ = simulate_log(plant, LogSpec("sine", 20.0, 102164, (Fault("supply", "supply", "pressure_drop", 8.0, size),)))
    return log


def test_a_supply_drop_is_named_once_the_healthy_gains_are_not_counted(foreign_f2):
    """The foreign suite's f2 open-loop sine with a nominal supply drop at 8 s: a position gain
    explains more of it than the drop does until what the gain explains on healthy logs is taken off."""
    plant, fitted, _ = foreign_f2
    log = _supply_drop_log(plant)
    (res,) = Analyzer(fitted, load_rules(), keep_traces=False).analyze_log(log, "supply-drop")
    assert res.status == "faulty"
    first = res.faults[0]
    assert (first.cls, first.component, first.kind) == ("supply", "supply", "pressure_drop")
    assert 8.0 <= first.detected_s < 10.0
    assert any("healthy logs" in e for e in first.evidence)
    without = replace(fitted, calibration={k: v for k, v in fitted.calibration.items() if k != "isolation_baseline"})
    (res0,) = Analyzer(without, load_rules(), keep_traces=False).analyze_log(log, "supply-drop")
    assert res0.faults and res0.faults[0].detected_s == pytest.approx(first.detected_s)  # detection is the same
    assert (res0.faults[0].cls, res0.faults[0].component) != ("supply", "supply")
    assert np.isfinite(first.confidence)
