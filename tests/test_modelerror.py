"""Residual evaluation under model error (engine.modelerror, calibrate.choose_model_error): a plant
whose valve is not the model's (ISO 6358 critical ratio 0.3, a slower spool), diagnosed with the
nominal rig, as a real rig is with its fitted one."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from pneudiag.engine.calibrate import calibrate, choose_coulomb_smoothing, choose_model_error, commission
from pneudiag.engine.calibration import Calibration
from pneudiag.engine.generator import FilterTuning
from pneudiag.engine.modelerror import ErrorMap, Whitener, fit_error_map
from pneudiag.engine.pipeline import Diagnoser, prepare
from pneudiag.engine.rules import load_rules
from pneudiag.model.params import Rig
from pneudiag.sim.faultspec import parse_fault
from pneudiag.sim.simulate import SimConfig, simulate

RIG = Rig()
PLANT = replace(RIG, valve=replace(RIG.valve, critical_pressure_ratio=0.3, spool_time_constant_s=0.008))


def _healthy(rig, seeds=(31, 32, 33, 34, 35, 36)):
    """30 s healthy logs, the three profiles in turn: each profile twice, so that the thresholds,
    set on each log seen through maps fitted on the others (calibrate.CROSS_MIN_LOGS), see a profile
    the maps know; with each profile once, the held-out log is a profile the maps never saw, and
    the thresholds are set for that (test_three_profiles_once_set_thresholds_for_an_unseen_one)."""
    logs = []
    for i, seed in enumerate(seeds):
        profile = ("track", "square", "track-sine")[i % 3]
        log, _ = simulate(rig, SimConfig(profile=profile, duration_s=30.0, seed=seed, frequency_hz=0.4))
        logs.append((f"h{seed}", log.actuator(), None))
    return logs


@pytest.fixture(scope="module")
def mismatched():
    logs = _healthy(PLANT)
    with_map, _ = calibrate(logs, RIG)
    plain, _ = calibrate(logs, RIG, error_map=False, model_error=False)
    return logs, with_map, plain


def test_the_likelihood_chooses_a_flow_error_only_where_the_model_is_not_the_plant(mismatched):
    model = Diagnoser(RIG, load_rules(), Calibration(), keep_traces=False).model
    own = choose_model_error(model, [prepare(a, model, None) for _, a, _ in _healthy(RIG, (37,))], FilterTuning())
    _, with_map, _ = mismatched
    assert own.flow_error <= 0.05
    assert with_map.tuning.flow_error >= 0.1


def test_thresholds_under_model_error_shrink_with_the_map(mismatched):
    _, with_map, plain = mismatched
    for name in ("kalman.pressure_p", "kalman.pressure_n"):
        assert with_map.norm(name).error_map is not None and plain.norm(name).error_map is None
        worst = max(with_map.norm(name).threshold(k) for k in ("up", "down", "var"))
        before = max(plain.norm(name).threshold(k) for k in ("up", "down", "var"))
        assert worst < 0.2 * before, (name, worst, before)  # the model error no longer sets them (held out: ~1/9)


def test_a_leak_the_plain_calibration_misses_is_detected_after_its_onset(mismatched):
    _, with_map, plain = mismatched
    log, _ = simulate(PLANT, SimConfig(profile="track", duration_s=16.0, seed=90001, frequency_hz=0.4,
                                       faults=(parse_fault("leakage/chamber_n/external:0.085mm^2@8"),)))
    act = log.actuator()
    mapped = Diagnoser(replace(RIG, calibration=with_map.to_dict()), load_rules(), keep_traces=False)
    res = mapped.diagnose_actuator(act, "leak")
    assert res.status == "faulty"
    f = res.faults[0]
    assert 8.0 <= f.detected_s <= 9.0 and f.cls == "leakage", (f.label, f.detected_s)
    old = Diagnoser(replace(RIG, calibration=plain.to_dict()), load_rules(), keep_traces=False).diagnose_actuator(act, "leak")
    assert old.status == "healthy"  # what issue #7 found: the huge thresholds are blind to it


def test_three_profiles_once_set_thresholds_for_an_unseen_one(mismatched):
    """Three logs of three profiles: each held-out log is a profile its maps never saw, so the
    thresholds are larger than with each profile twice, and the fit says they were held out."""
    logs, with_map, _ = mismatched
    once, notes = calibrate(logs[:3], RIG)
    assert any("held-out residuals" in n and "3 fits" in n for n in notes)
    for name in ("kalman.pressure_p", "kalman.pressure_n"):
        assert once.norm(name).threshold("var") > with_map.norm(name).threshold("var"), name


def test_the_map_round_trips_through_the_rig_file_table(mismatched):
    _, with_map, _ = mismatched
    again = Calibration.from_dict(with_map.to_dict())
    a, b = with_map.norm("kalman.pressure_p").error_map, again.norm("kalman.pressure_p").error_map
    assert np.allclose(a.beta, b.beta) and np.allclose(a.ar, b.ar) and a.sd == b.sd
    assert again.tuning == with_map.tuning
    with pytest.raises(ValueError, match="layout"):
        ErrorMap.from_dict({**a.to_dict(), "beta": [0.0, 1.0]})


def test_whitening_in_chunks_equals_whitening_in_one(mismatched):
    logs, with_map, _ = mismatched
    diag = Diagnoser(replace(RIG, calibration=with_map.to_dict()), load_rules(), keep_traces=False)
    prep = prepare(logs[0][1], diag.model, None)
    gen, r, zs, *_ = Diagnoser(RIG, load_rules(), Calibration(), keep_traces=False).residuals(prep)
    whole = diag.whitener(gen).push(r, zs, prep.block.u_open, prep.block.mask)
    w = diag.whitener(gen)
    parts = [w.push(r[a:b], zs[a:b], prep.block.u_open[a:b], prep.block.mask[a:b])
             for a, b in ((0, 7), (7, 4100), (4100, len(r)))]
    assert np.array_equal(np.concatenate(parts), whole, equal_nan=True)
    assert np.isnan(whole[prep.block.mask]).all()
    ok = ~prep.block.mask
    assert abs(np.nanmean(whole[ok])) < 0.2 and 0.6 < np.nanstd(whole[ok]) < 1.5


def test_the_fused_pass_equals_normalise_then_whiten(mismatched):
    """The stage's one compiled pass (normalise, features, outside count, whitening) gives the
    separate steps' numbers exactly, chunk after chunk."""
    logs, with_map, _ = mismatched
    diag = Diagnoser(replace(RIG, calibration=with_map.to_dict()), load_rules(), keep_traces=False)
    prep = prepare(logs[1][1], diag.model, None)
    stage = diag.residual_stage(prep.dt, prep.block.present)
    stage.start(prep.block)
    innov, svar, zs = stage.run_filter(prep.block)
    steps = diag.whitener(stage.gen)
    expected = steps.push(diag.normalise(stage.gen, innov, svar), zs, prep.block.u_open, prep.block.mask)
    fused = diag.whitener(stage.gen)
    mean, std = diag.norm_arrays(stage.gen)
    got = np.concatenate([fused.push_raw(innov[a:b], svar[a:b], stage.gen.used, mean, std, zs[a:b],
                                         prep.block.u_open[a:b], prep.block.mask[a:b])
                          for a, b in ((0, 5), (5, 9000), (9000, len(innov)))])
    assert np.array_equal(got, expected, equal_nan=True)
    assert (fused.n_judged, fused.n_outside) == (steps.n_judged, steps.n_outside) and fused.n_judged > 0
    assert fused.any and not np.isnan(got[~prep.block.mask]).all()


def test_too_little_data_gives_no_map():
    r = [np.zeros(100)]
    assert fit_error_map(r, [np.zeros((100, 22))], [np.zeros((100, 11))], [np.ones(100, dtype=bool)]) is None


def test_the_friction_knee_is_chosen_narrow_for_a_piston_that_sticks():
    sticky = RIG.with_(load=replace(RIG.load, coulomb_smoothing_m_per_s=0.0005, coulomb_friction_N=20.0))
    logs = _healthy(sticky, (35,))
    start = RIG.with_(load=replace(RIG.load, coulomb_friction_N=20.0))  # the fit's default knee: 5 mm/s
    chosen, v_eps = choose_coulomb_smoothing(start, logs)
    assert v_eps <= 0.001 and chosen.load.coulomb_smoothing_m_per_s == v_eps
    rig, notes = commission(logs, start)
    assert rig.load.coulomb_smoothing_m_per_s == v_eps and rig.calibration["residuals"]
    assert notes[0].startswith(f"friction knee (Coulomb smoothing) {v_eps * 1e3:g} mm/s")
