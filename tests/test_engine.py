"""The diagnosis engine: golden seeded scenarios (what was detected, when, as what, how big),
healthy logs, missing channels, evaluation and calibration pieces."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pneudiag.engine.calibrate import calibrate
from pneudiag.engine.evaluate import calibrate_threshold, cusum_run, excursion_peaks, first_alarm
from pneudiag.engine.pipeline import Diagnoser, end_stop_contact
from pneudiag.engine.rules import load_rules
from pneudiag.logdata import ActuatorLog
from pneudiag.model.params import Rig
from pneudiag.sim.faultspec import parse_fault
from pneudiag.sim.simulate import SimConfig, simulate

ONSET = 5.0


@pytest.fixture(scope="module")
def diagnoser():
    return Diagnoser(Rig(), load_rules(), keep_traces=False)


def _diagnose(diagnoser, fault: str | None, profile="track", seed=11, duration=12.0, channels=None):
    faults = (parse_fault(fault),) if fault else ()
    cfg = SimConfig(profile=profile, duration_s=duration, seed=seed, faults=faults,
                    **({"channels": channels} if channels else {}))
    log, truth = simulate(Rig(), cfg)
    return diagnoser.diagnose_actuator(log.actuator(), "test", None, log.metadata), truth


# (fault, expected label, size in the report's unit or None, allowed relative size error)
GOLDEN = [
    (f"leakage/chamber_p/external:0.085mm^2@{ONSET}", "leakage/chamber_p/external", 0.085, 0.15),
    (f"leakage/chamber_n/external:0.085mm^2@{ONSET}", "leakage/chamber_n/external", 0.085, 0.15),
    (f"leakage/piston_seal/internal:0.085mm^2@{ONSET}", "leakage/piston_seal/internal", 0.085, 0.2),
    (f"valve/valve/gain_loss:30%@{ONSET}", "valve/valve/gain_loss", 30.0, 0.15),
    (f"valve/valve/null_shift:0.5V@{ONSET}", "valve/valve/null_shift", 0.5, 0.15),
    (f"valve/valve/stuck@{ONSET}", "valve/valve/stuck", None, None),
    (f"supply/supply/pressure_drop:100kPa@{ONSET}", "supply/supply/pressure_drop", 100.0, 0.15),
    (f"sensor/acceleration/bias:3m/s^2@{ONSET}", "sensor/acceleration/bias", 3.0, 0.15),
    (f"sensor/position/stuck@{ONSET}", "sensor/position/stuck", None, None),
    (f"sensor/pressure_n/dropout:50%@{ONSET}", "sensor/pressure_n/dropout", 50.0, 0.15),
    (f"sensor/pressure_p/noise:5kPa@{ONSET}", "sensor/pressure_p/noise", 5.0, 0.2),
]


@pytest.mark.parametrize("fault,label,size,tol", GOLDEN, ids=[g[1] for g in GOLDEN])
def test_golden_fault_is_detected_isolated_and_sized(diagnoser, fault, label, size, tol):
    res, _ = _diagnose(diagnoser, fault)
    assert res.status == "faulty"
    f = res.faults[0]
    assert f.label == label, (f.label, f.alternatives)
    assert ONSET <= f.detected_s <= ONSET + 1.0, f.detected_s  # abrupt faults: detected within 1 s
    assert abs(f.onset_s - ONSET) <= 0.6, f.onset_s
    if size is not None:
        assert f.magnitude == pytest.approx(size, rel=tol)
    assert 0.0 < f.confidence <= 1.0
    assert f.evidence, "a finding must say why"


def test_pressure_bias_is_a_pressure_p_sensor_fault_with_bias_among_the_candidates(diagnoser):
    # A 30 kPa offset on a ~550 kPa signal is hard to tell from a 5.5 % gain error when the
    # pressure varies little: both must be offered, the sensor and class must be right.
    res, _ = _diagnose(diagnoser, f"sensor/pressure_p/bias:30kPa@{ONSET}")
    f = res.faults[0]
    assert (f.cls, f.component) == ("sensor", "pressure_p")
    kinds = {f.kind} | {a.kind for a in f.alternatives if a.component == "pressure_p"}
    assert "bias" in kinds
    if f.kind == "bias":
        assert f.magnitude == pytest.approx(30.0, rel=0.15)


def test_a_stuck_spool_that_stops_the_piston_is_not_an_accelerometer_dropout(diagnoser):
    # In sine tracking a spool stuck near the null stops the piston: the accelerometer then
    # reads honest zeros among its noise, which once made this an accelerometer dropout.
    res, _ = _diagnose(diagnoser, f"valve/valve/stuck@{ONSET}", profile="track-sine", seed=2, duration=14.0)
    assert res.faults[0].label == "valve/valve/stuck", (res.faults[0].label, res.faults[0].alternatives)


@pytest.mark.parametrize("profile", ["track", "track-sine"])
def test_an_accelerometer_dropout_is_named_and_sized_in_motion_and_at_rest(diagnoser, profile):
    # Point-to-point moves rest most of the time, where a dropout's zero is the true value:
    # the dropout rate is measured on the samples far from zero.
    res, _ = _diagnose(diagnoser, f"sensor/acceleration/dropout:20%@{ONSET}", profile=profile, seed=2, duration=14.0)
    f = res.faults[0]
    assert f.label == "sensor/acceleration/dropout", (f.label, f.alternatives)
    assert f.magnitude == pytest.approx(20.0, abs=5.0)
    assert ONSET <= f.detected_s <= ONSET + 1.0


@pytest.mark.parametrize("profile,seed", [("track", 21), ("track-sine", 22), ("square", 23), ("chirp", 24)])
def test_healthy_logs_raise_no_alarm(diagnoser, profile, seed):
    res, _ = _diagnose(diagnoser, None, profile=profile, seed=seed, duration=20.0)
    assert res.status == "healthy", [f.label for f in res.faults]
    assert res.faults == []


def test_alarm_before_the_onset_never_happens_and_onset_is_estimated(diagnoser):
    res, _ = _diagnose(diagnoser, "leakage/chamber_p/external:0.085mm^2@7", seed=31, duration=14.0)
    f = res.faults[0]
    assert f.detected_s >= 7.0 and f.onset_s == pytest.approx(7.0, abs=0.6)


def test_missing_channel_runs_and_says_what_it_cannot_do(diagnoser):
    res, _ = _diagnose(diagnoser, f"leakage/chamber_p/external:0.085mm^2@{ONSET}",
                       channels=("valve_cmd", "position", "pressure_p", "acceleration"))
    assert "pressure_n" not in res.channels
    assert any("without pressure_n" in line and "leakage/chamber_n/external" in line for line in res.cannot_detect)
    assert res.status == "faulty" and res.faults[0].component == "chamber_p"


def test_without_a_command_no_valve_fault_can_be_detected(diagnoser):
    res, _ = _diagnose(diagnoser, None, channels=("position", "pressure_p", "pressure_n", "acceleration"))
    assert any(line.startswith("without valve_cmd") and "valve/valve/gain_loss" in line for line in res.cannot_detect)


def test_end_stop_contact_is_masked_but_a_dropout_to_zero_is_not():
    dt = 1e-3
    x = np.concatenate([np.linspace(0.05, 0.0, 50), np.zeros(100), np.full(100, 0.1)])
    assert end_stop_contact(x, 0.2, dt)[50:150].all()
    jump = np.full(300, 0.1)
    jump[120:130] = 0.0  # a sensor dropping out reads zero from mid stroke
    assert not end_stop_contact(jump, 0.2, dt).any()


def test_cusum_matches_a_plain_reference():
    rng = np.random.default_rng(0)
    x = rng.standard_normal(500) + np.r_[np.zeros(250), np.full(250, 1.5)]
    x[50] = 40.0  # an outlier: clipped
    mask = np.zeros(500, bool)
    mask[100:110] = True
    g, last = cusum_run(x, mask, 0.5, 1.5, np.zeros(3))
    gp = gm = gv = 0.0
    for i in range(500):
        xi = min(max(x[i], -6.0), 6.0)
        if not mask[i]:
            gp, gm, gv = max(0, gp + xi - 0.5), max(0, gm - xi - 0.5), max(0, gv + xi ** 2 - 2.5)
        assert np.allclose(g[i], [gp, gm, gv])
    onset, alarm = first_alarm(g[:, 0], 15.0)  # the clipped outlier (5.5) stays below it
    assert 240 <= onset <= 262 and alarm > onset


def test_threshold_extrapolation_matches_an_exponential_tail():
    # One hour of excursion peaks with an exponential tail of scale 2, 10 000 of them: the level
    # exceeded once per 100 h is where 10 000 * 100 * P(peak > h) = 1, h = 2 ln(1e6) = 27.6,
    # well beyond the largest peak seen (~2 ln 1e4 = 18.4): an extrapolation, not a maximum.
    rng = np.random.default_rng(1)
    peaks = rng.exponential(2.0, 10_000)
    h = calibrate_threshold(peaks, hours=1.0, false_alarm_hours=100.0)
    assert h == pytest.approx(2.0 * math.log(1e6), rel=0.08)
    assert h > peaks.max()
    assert calibrate_threshold(peaks, 1.0, 1.0) < h  # a looser target gives a lower threshold
    # Never below 1.25 x the largest healthy peak, however much data there is.
    assert calibrate_threshold(peaks, 1000.0, 0.001) >= 1.25 * peaks.max()
    assert len(excursion_peaks(np.array([0, 1, 2, 0, 0, 3, 0.0]))) == 2


def test_no_threshold_lets_a_burst_of_three_wild_samples_alarm():
    # 3 min of training may hold only 1-2-sample bursts (a command step's spool lag): the
    # threshold is still what 4 clipped samples add, so a 3-sample burst of a fresh healthy log
    # does not alarm, while an abrupt fault that lasts crosses on its 5th sample.
    from pneudiag.engine.evaluate import CLIP, K_MEAN, K_VAR, MIN_ALARM_SAMPLES, min_threshold

    small = np.array([0.5, 1.0, 2.0, 3.0])
    h_up = calibrate_threshold(small, hours=1.0, kind="up")
    h_var = calibrate_threshold(small, hours=1.0, kind="var")
    assert h_up == pytest.approx(MIN_ALARM_SAMPLES * (CLIP - K_MEAN)) == min_threshold("down")
    assert h_var == pytest.approx(MIN_ALARM_SAMPLES * (CLIP**2 - 1 - K_VAR))
    assert calibrate_threshold(np.zeros(0), hours=0.0, kind="var") == h_var
    x = np.zeros(200)
    x[50:53] = 40.0  # a 3-sample burst, each clipped to CLIP
    g, _ = cusum_run(x, np.zeros(200, dtype=bool), K_MEAN, K_VAR, np.zeros(3))
    assert g[:, 0].max() < h_up and g[:, 2].max() < h_var
    x[120:] = 40.0  # a fault that lasts
    g, _ = cusum_run(x, np.zeros(200, dtype=bool), K_MEAN, K_VAR, np.zeros(3))
    assert first_alarm(g[:, 0], h_up)[1] == 120 + MIN_ALARM_SAMPLES
    assert first_alarm(g[:, 2], h_var)[1] == 120 + MIN_ALARM_SAMPLES


def test_a_heavy_tail_is_fitted_and_raises_the_threshold_above_the_exponential_one():
    # Generalised Pareto peaks (shape 0.3, scale 2): the fitted shape comes back, and the
    # threshold is the GPD return level, far above what an exponential tail would give.
    from scipy import stats

    from pneudiag.engine.evaluate import tail_fit

    rng = np.random.default_rng(2)
    peaks = stats.genpareto.rvs(0.3, scale=2.0, size=20_000, random_state=rng)
    tail = np.sort(peaks)[-1000:]
    xi, sigma = tail_fit(tail[1:] - tail[0])
    assert xi == pytest.approx(0.3, abs=0.1)
    h = calibrate_threshold(peaks, hours=1.0, false_alarm_hours=100.0)
    exact = stats.genpareto.isf(1.0 / (20_000 * 100), 0.3, scale=2.0)  # passed once per 100 h
    assert h == pytest.approx(exact, rel=0.35)
    assert h > 2.0 * 2.0 * math.log(20_000 * 100)  # the exponential of the same scale: 58
    # Lighter-than-exponential tails are not trusted: the shape is never below 0.
    assert tail_fit(rng.uniform(0.0, 1.0, 500))[0] == 0.0
    assert tail_fit(np.full(30, 2.0)) == (0.0, 2.0)  # no spread: exponential of that mean


def test_calibration_on_healthy_logs_gives_unit_scales_and_thresholds():
    rig = Rig()
    logs = []
    for seed in (41, 42):
        log, _ = simulate(rig, SimConfig(profile="track", duration_s=30.0, seed=seed))
        logs.append((f"h{seed}", log.actuator(), None))
    cal, notes = calibrate(logs, rig)
    assert set(cal.norms) == {"kalman.position", "kalman.pressure_p", "kalman.pressure_n", "kalman.acceleration",
                              "kinematic.position", "opening.pressure_p", "opening.pressure_n", "balance.chambers"}
    assert cal.kinematic  # position and acceleration are logged
    assert cal.opening and cal.balance  # on unless asked not to (engine.calibrate.OPENING_DEFAULT, BALANCE_DEFAULT)
    for name, n in cal.norms.items():
        assert 0.1 < n.std < 3.0 and abs(n.mean) < 0.5, (name, n)
        assert n.h_up >= 8.0 and n.h_var >= 8.0
    assert cal.healthy_hours == pytest.approx(2 * 29.5 / 3600, rel=0.05)
    assert any("extrapolate" in note and "beyond what was seen" in note for note in notes)
    assert any(note.startswith("threshold firmness:") for note in notes)


def test_calibration_reports_its_progress_through_the_held_out_fits():
    rig = Rig()
    logs = [(f"h{seed}", simulate(rig, SimConfig(profile="track", duration_s=12.0, seed=seed))[0].actuator(), None)
            for seed in (51, 52, 53)]
    said = []
    _, notes = calibrate(logs, rig, progress=said.append)
    assert any("held-out residuals" in n and "3 fits" in n for n in notes)
    assert said[:3] == ["residuals of h51 (1 of 3)", "residuals of h52 (2 of 3)", "residuals of h53 (3 of 3)"]
    assert said[3:] == ["model-error maps", "held-out maps 1 of 3", "held-out maps 2 of 3", "held-out maps 3 of 3",
                        "thresholds", "isolation on healthy windows of h51 (1 of 3)",
                        "isolation on healthy windows of h52 (2 of 3)", "isolation on healthy windows of h53 (3 of 3)"]


def test_uncalibrated_rig_says_so():
    rig = Rig(name="other").with_(load=Rig().load.__class__(moving_mass_kg=2.0))
    d = Diagnoser(rig, load_rules(), keep_traces=False)
    log, _ = simulate(rig, SimConfig(profile="track", duration_s=6.0, seed=5))
    res = d.diagnose_actuator(log.actuator(), "x")
    assert any("not calibrated" in n for n in res.notes)


def test_implausible_pressures_are_pointed_out(diagnoser):
    log, _ = simulate(Rig(), SimConfig(profile="track", duration_s=4.0, seed=3))
    act = log.actuator()
    gauge = ActuatorLog(act.name, act.time_s, dict(act.signals, pressure_p=act["pressure_p"] - 101_325 * 5))
    res = diagnoser.diagnose_actuator(gauge, "x")
    assert any("below half an atmosphere" in n for n in res.notes)


def test_a_position_far_beyond_the_stroke_is_no_end_stop_contact():
    dt = 1e-3
    # moves there smoothly, so only the distance tells an implausible reading from contact
    beyond = np.concatenate([np.linspace(0.1, 0.25, 150), np.full(200, 0.25)])  # 0.2 m stroke: 50 mm beyond
    below = np.concatenate([np.linspace(0.1, -0.03, 150), np.full(200, -0.03)])
    assert not end_stop_contact(beyond, 0.2, dt)[150:].any()
    assert not end_stop_contact(below, 0.2, dt)[150:].any()
    at_end = np.concatenate([np.linspace(0.1, 0.2005, 150), np.full(200, 0.2005)])  # within the stop's compliance
    assert end_stop_contact(at_end, 0.2, dt)[150:].all()


def _log_with(channels: dict, n=3000, dt=1e-3):
    t = np.arange(n) * dt
    return ActuatorLog("axis-1", t, {k: (v(t) if callable(v) else np.full(n, v)) for k, v in channels.items()})


def test_a_log_without_sensor_channels_is_an_error_not_healthy(diagnoser):
    res = diagnoser.diagnose_actuator(_log_with({"valve_cmd": lambda t: 5 + np.sin(t)}), "cmd-only.csv")
    assert res.status == "error" and res.faults == []
    assert "nothing was evaluated" in res.error and "no sensor channel" in res.error


def test_a_log_masked_throughout_is_an_error_that_says_why(diagnoser):
    # the piston rests on its retracted stop for the whole log while the command moves
    act = _log_with({"valve_cmd": lambda t: 4.5 + 0.1 * np.sin(t), "position": 0.0, "pressure_p": 101325.0,
                     "pressure_n": 701325.0})
    res = diagnoser.diagnose_actuator(act, "at-stop.csv")
    assert res.status == "error"
    assert "every sample is masked" in res.error and "end-stop contact" in res.error


@pytest.mark.parametrize("early_s", [0.0, 0.3, 0.8])
def test_a_stuck_reading_is_found_when_the_onset_estimate_is_early(diagnoser, early_s):
    """A CUSUM's change point is the last time it was at zero, which can come well before the
    fault when the statistic wandered: the stuck test looks for the run of one repeated value
    near the estimated onset, not only at it."""
    from pneudiag.engine.pipeline import Detection, prepare

    log, _ = simulate(Rig(), SimConfig(profile="square", duration_s=12.0, seed=21,
                                       faults=(parse_fault("sensor/acceleration/stuck@6"),)))
    prep = prepare(log.actuator(), diagnoser.model)
    gen, _, zs, *_ = diagnoser.residuals(prep)
    k = int(np.searchsorted(prep.block.t, 6.0))
    first = Detection("kalman.acceleration", "var", k - int(early_s / prep.dt), k + 100)
    finding = diagnoser._isolate(prep, gen, zs, first, [first])
    assert finding is not None and finding.label == "sensor/acceleration/stuck", finding and finding.label
