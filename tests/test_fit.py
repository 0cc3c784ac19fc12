"""`pneudiag fit`: identification of a rig's parameters from simulated healthy logs.

The logs are simulated on a rig whose parameters all differ from the built-in one, and the
fit starts from the built-in rig. Tolerances are about twice the worst error measured over
eight noise seeds of the same experiment (30 s 'track' + 30 s 'chirp'):

  parameter                    worst of 8 seeds   tolerance here
  valve area / K (eq. 15)      0.07 %             2 %
  valve null                   0.0004 V           0.01 V
  underlap leak area           7.9 %              25 %
  moving mass                  0.55 %             3 %
  viscous / Coulomb friction   0.13 % / 0.22 %    3 %
  dead volume p / n            4.5 % / 0.33 %     12 % / 5 %
  sensor noise levels          1.2 %              5 %
"""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
from typer.testing import CliRunner

from pneudiag.cli import app
from pneudiag.errors import UsageError
from pneudiag.fit import GAIN_KEY, IDENTIFIABLE, ExcitationError, identify, rig_value
from pneudiag.fit.identify import NOT_REQUESTED
from pneudiag.fit.signals import quantisation_step
from pneudiag.io import write_log
from pneudiag.logdata import ActuatorLog, Log
from pneudiag.model.params import Rig
from pneudiag.rigfile import load_rig, rig_to_dict, save_rig, valve_gain_at_null
from pneudiag.sim.simulate import SimConfig, simulate

BASE = Rig()
TRUTH = BASE.with_(
    name="truth",
    load=dataclasses.replace(BASE.load, moving_mass_kg=2.5, viscous_friction_N_s_per_m=80.0, coulomb_friction_N=15.0),
    valve=dataclasses.replace(BASE.valve, max_orifice_area_m2=1.5 * BASE.valve.max_orifice_area_m2, null_V=5.1,
                              null_leak_area_m2=2.5e-8),
    cylinder=dataclasses.replace(BASE.cylinder, dead_volume_p_m3=2.2e-5, dead_volume_n_m3=2.4e-5),
    sensors=dataclasses.replace(BASE.sensors, position_noise_m=3e-5, pressure_noise_Pa=800.0,
                                acceleration_noise_m_per_s2=0.08),
)
# Relative tolerances (absolute in V for the null); see the module docstring.
TOLERANCE = {
    "valve.max_orifice_area_m2": 0.02,
    "valve.null_V": 0.01,
    "valve.null_leak_area_m2": 0.25,
    "load.moving_mass_kg": 0.03,
    "load.viscous_friction_N_s_per_m": 0.03,
    "load.coulomb_friction_N": 0.03,
    "cylinder.dead_volume_p_m3": 0.12,
    "cylinder.dead_volume_n_m3": 0.05,
    "sensors.position_noise_m": 0.05,
    "sensors.pressure_noise_Pa": 0.05,
    "sensors.acceleration_noise_m_per_s2": 0.05,
    # the ADC steps the simulator quantised with (the built-in rig's): read off the readings' lattice
    "sensors.position_resolution_m": 1e-6,
    "sensors.pressure_resolution_Pa": 1e-6,
    "sensors.acceleration_resolution_m_per_s2": 1e-6,
}


def _sim(profile: str, seed: int, duration: float = 30.0, **kw) -> ActuatorLog:
    log, _ = simulate(TRUTH, SimConfig(profile=profile, duration_s=duration, seed=seed, **kw))
    return log.actuator()


@pytest.fixture(scope="module")
def healthy() -> list[tuple[str, ActuatorLog]]:
    return [("track.csv", _sim("track", 1)), ("chirp.csv", _sim("chirp", 101))]


@pytest.fixture(scope="module")
def rest() -> ActuatorLog:
    """The piston at rest: the valve held at its null for 10 s."""
    return _sim("sine", 3, duration=10.0, amplitude_v=0.0)


@pytest.fixture(scope="module")
def result(healthy):
    return identify(healthy, Rig())


def _error(key: str, fitted: float) -> float:
    truth = rig_value(TRUTH, key)
    return fitted - truth if key == "valve.null_V" else (fitted - truth) / truth


@pytest.mark.parametrize("key", sorted(TOLERANCE))
def test_fit_recovers_the_true_parameters(result, key):
    p = result.parameter(key)
    assert p.identified, f"{key} refused: {p.reason}"
    assert p.start == rig_value(Rig(), key)
    assert abs(_error(key, p.value)) <= TOLERANCE[key], f"{key}: fitted {p.value:.4g}, truth {rig_value(TRUTH, key):.4g}"
    if "resolution" in key:  # read off the lattice, not estimated: no standard error
        assert p.stderr is None
    else:
        assert p.stderr is not None and p.stderr > 0
    assert rig_value(result.rig, key) == p.value  # the fitted rig carries it


def test_valve_gain_is_reported_in_kg_per_s_per_v(result):
    k = result.parameter(GAIN_KEY)
    assert k.unit == "kg/s/V" and k.identified
    assert k.value == pytest.approx(valve_gain_at_null(result.rig))
    assert k.value == pytest.approx(valve_gain_at_null(TRUTH), rel=0.02)
    assert k.stderr is not None and 0 < k.stderr < 0.01 * k.value


def test_fit_quality_and_bookkeeping(result):
    assert result.logs_used == ["track.csv", "chirp.csv"]
    assert result.rejected == []
    assert result.quality["force_balance_R2"] > 0.99
    assert result.quality["mass_balance_p_R2"] > 0.8 and result.quality["mass_balance_n_R2"] > 0.8
    # Without a supply_pressure channel the supply is kept, and says so.
    supply = result.parameter("supply.supply_pressure_Pa")
    assert not supply.identified and "supply_pressure" in supply.reason
    assert result.rig.supply == Rig().supply and result.rig.cylinder.bore_diameter_m == Rig().cylinder.bore_diameter_m


def test_a_log_at_rest_is_refused(rest, healthy):
    with pytest.raises(ExcitationError) as info:
        identify([("rest.csv", rest)], Rig())
    err = info.value
    assert err.exit_code == 3 and err.log == "rest.csv"
    message = str(err)
    assert message.startswith("rest.csv: nothing to identify")
    assert "moves" in message and "moving mass" in message and "valve gain" in message
    assert "\n" not in message
    # Mixed with usable logs it is left out and listed, and the others are used.
    mixed = identify([healthy[0], ("rest.csv", rest)], Rig(), skip_unusable=True)
    assert mixed.logs_used == ["track.csv"]
    assert [name for name, _ in mixed.rejected] == ["rest.csv"]
    # Its noise levels can still be fitted when nothing else is asked for.
    noise = identify([("rest.csv", rest)], Rig(), only={"sensors.pressure_noise_Pa"})
    assert noise.parameter("sensors.pressure_noise_Pa").identified
    assert abs(_error("sensors.pressure_noise_Pa", noise.parameter("sensors.pressure_noise_Pa").value)) < 0.05


def test_what_a_log_cannot_excite_is_refused_with_the_reason(healthy):
    name, track = healthy[0]
    no_pn = ActuatorLog(track.name, track.time_s, {k: v for k, v in track.signals.items() if k != "pressure_n"})
    fit = identify([("no_pn.csv", no_pn)], Rig())
    for key in ("load.moving_mass_kg", "load.viscous_friction_N_s_per_m", "load.coulomb_friction_N"):
        p = fit.parameter(key)
        assert not p.identified and "pressure_n" in p.reason and p.value == p.start
        assert rig_value(fit.rig, key) == p.start
    v0n = fit.parameter("cylinder.dead_volume_n_m3")
    assert not v0n.identified and "pressure_n" in v0n.reason
    # Chamber p alone still gives the valve and its own dead volume.
    for key in ("valve.max_orifice_area_m2", "valve.null_V", "cylinder.dead_volume_p_m3"):
        p = fit.parameter(key)
        assert p.identified and abs(_error(key, p.value)) <= TOLERANCE[key], (key, p.value, p.reason)


def test_only_fits_the_requested_parameters(healthy):
    fit = identify(healthy[:1], Rig(), only={"valve.null_V"})
    assert fit.parameter("valve.null_V").identified
    assert abs(_error("valve.null_V", fit.parameter("valve.null_V").value)) < 0.02
    for key in IDENTIFIABLE:
        if key != "valve.null_V" and key != "supply.supply_pressure_Pa":
            p = fit.parameter(key)
            assert not p.identified and p.reason.startswith(NOT_REQUESTED) and rig_value(fit.rig, key) == p.start
    with pytest.raises(UsageError, match="load.mass"):
        identify(healthy[:1], Rig(), only={"load.mass"})


def test_the_fitted_rig_round_trips_through_its_file(result, tmp_path):
    path = tmp_path / "fitted.toml"
    save_rig(result.rig, path)
    loaded = load_rig(path)
    assert rig_to_dict(loaded) == rig_to_dict(result.rig)
    for key in TOLERANCE:
        assert rig_value(loaded, key) == rig_value(result.rig, key)


# --- a real rig's physics: a load, an ISO 6358 valve, polytropic air, Stribeck friction -------

# A vertical leg carrying 2.5 kg (load -24.5 N, retracting), a valve with b = 0.3, chamber air at
# n = 1.2 and a 5 N Stribeck breakaway decaying over 30 mm/s, on top of TRUTH's parameters.
REAL = TRUTH.with_(
    name="real",
    load=dataclasses.replace(TRUTH.load, load_force_N=-24.5, stribeck_friction_N=5.0, stribeck_velocity_m_per_s=0.03),
    valve=dataclasses.replace(TRUTH.valve, critical_pressure_ratio=0.3),
    cylinder=dataclasses.replace(TRUTH.cylinder, polytropic_index=1.2),
)
# Worst error over six noise seeds of the same experiment (benchmarks/fit_real_rig.py --seeds 6),
# and the tolerance here (about twice that): absolute for b and n, else relative.
#   b 0.0017 / 0.005; n 0.0059 / 0.015; load 0.07 % / 1 %; mass 0.52 % / 3 %; viscous, Coulomb
#   0.25 %, 0.38 % / 3 %; Stribeck F_s 4.5 % / 10 %, v_s 2.8 % / 6 %; dead volumes 2.9 %, 1.8 % / 6 %, 4 %;
#   valve area 0.09 % / 2 %; underlap leak 13.6 % / 25 %.
REAL_TOLERANCE = {
    "valve.critical_pressure_ratio": 0.005, "cylinder.polytropic_index": 0.015, "load.load_force_N": 0.01,
    "load.moving_mass_kg": 0.03, "load.viscous_friction_N_s_per_m": 0.03, "load.coulomb_friction_N": 0.03,
    "load.stribeck_friction_N": 0.10, "load.stribeck_velocity_m_per_s": 0.06, "cylinder.dead_volume_p_m3": 0.06,
    "cylinder.dead_volume_n_m3": 0.04, "valve.max_orifice_area_m2": 0.02, "valve.null_leak_area_m2": 0.25,
    "valve.null_V": 0.01,
}
_ABSOLUTE = ("valve.critical_pressure_ratio", "cylinder.polytropic_index", "valve.null_V")


@pytest.fixture(scope="module")
def real_result():
    logs = [(f"{p}.csv", simulate(REAL, SimConfig(profile=p, duration_s=30.0, seed=s))[0].actuator())
            for p, s in (("track", 1), ("chirp", 101))]
    return identify(logs, Rig())


@pytest.mark.parametrize("key", sorted(REAL_TOLERANCE))
def test_fit_recovers_a_real_rigs_load_valve_and_air(real_result, key):
    assert_recovered(real_result, REAL, key, REAL_TOLERANCE[key], key in _ABSOLUTE)


def assert_recovered(result, truth_rig, key: str, tolerance: float, absolute: bool) -> None:
    """``key`` identified within ``tolerance`` (absolute, else relative) of ``truth_rig``'s, with a
    standard error, and carried by the fitted rig."""
    p = result.parameter(key)
    assert p.identified, f"{key} refused: {p.reason}"
    truth = rig_value(truth_rig, key)
    err = p.value - truth if absolute else (p.value - truth) / truth
    assert abs(err) <= tolerance, f"{key}: fitted {p.value:.4g} ± {p.stderr}, truth {truth:.4g}"
    assert p.stderr is not None and p.stderr > 0
    assert rig_value(result.rig, key) == p.value


def test_a_rig_without_load_or_stribeck_keeps_them_at_zero_and_says_why(result):
    # TRUTH has neither: the estimates are noise, refused with the reason, and the rig keeps 0.
    for key, words in (("load.load_force_N", "not distinguishable from zero"),
                       ("load.load_force_slope_N_per_m", "not distinguishable from zero"),
                       ("load.stribeck_friction_N", "faster than")):
        p = result.parameter(key)
        assert not p.identified and words in p.reason, (key, p.reason)
        assert rig_value(result.rig, key) == 0.0
    assert any(n.startswith("Stribeck friction not identified") for n in result.notes)
    # The adiabatic truth is found at the adiabatic limit; eq. (2)'s valve as ISO 6358's b ~ 0.53.
    n = result.parameter("cylinder.polytropic_index")
    assert n.identified and abs(n.value - 1.4) <= 0.015
    b = result.parameter("valve.critical_pressure_ratio")
    assert b.identified and abs(b.value - 0.528) < 0.01


def test_fit_says_per_equation_how_much_it_explains_and_where_it_is_worst(real_result, tmp_path):
    q = real_result.quality
    for eq in ("force_balance", "mass_balance_p", "mass_balance_n"):
        assert 0.9 < q[f"{eq}_R2"] <= 1.0 and q[f"{eq}_VAF_percent"] == pytest.approx(100 * q[f"{eq}_R2"])
        regions = q[f"{eq}_worst_regions"]
        assert regions and regions == sorted(regions, key=lambda w: -w["rms_ratio"])
        assert all(w["rms_ratio"] >= 1.0 and w["samples"] > 0 and w["range"][0] < w["range"][1] for w in regions)
    assert {w["feature"] for w in q["mass_balance_p_worst_regions"]} == {"spool opening", "pressure ratio P/P_s",
                                                                        "position", "velocity"}
    assert {w["feature"] for w in q["force_balance_worst_regions"]} == {"velocity", "position", "acceleration"}
    # The rig file carries it: a [fit] table and comment lines, and the file reads back.
    path = tmp_path / "real.toml"
    save_rig(real_result.rig, path)
    text = path.read_text(encoding="utf-8")
    assert "# fit: the force balance (eq. 12) explains" in text and "#   worst where" in text
    loaded = load_rig(path)
    assert loaded.fit == real_result.rig.fit
    assert loaded.fit["equations"]["mass_balance_n"]["R2"] == pytest.approx(q["mass_balance_n_R2"])


def test_a_badly_modelled_equation_gets_a_note_naming_its_worst_region():
    # Fit the real rig's logs with b held at eq. (2)'s 0.528 and n at 1.4: the chamber equations
    # now miss the choked/subsonic split and the polytropic air, and fit say so.
    logs = [("track.csv", simulate(REAL, SimConfig(profile="track", duration_s=20.0, seed=3))[0].actuator())]
    keep = {"valve.critical_pressure_ratio", "cylinder.polytropic_index"}
    good = identify(logs, Rig(), only={k for k in IDENTIFIABLE if k.startswith(("valve.", "cylinder."))})
    held = identify(logs, Rig(), only={k for k in IDENTIFIABLE if k.startswith(("valve.", "cylinder.")) and k not in keep})
    assert held.quality["mass_balance_p_R2"] < good.quality["mass_balance_p_R2"] - 0.01
    assert held.quality["mass_balance_p_rms_Pa_per_s"] > 1.1 * good.quality["mass_balance_p_rms_Pa_per_s"]
    worst = [n for n in held.notes if n.startswith("chamber p's mass balance (eq. 10) fits worst where position is")]
    assert len(worst) == 1 and "x its overall rms" in worst[0]
    assert not any("fits worst" in n for n in good.notes)


# --- the command line -----------------------------------------------------------------------


@pytest.fixture(scope="module")
def log_files(tmp_path_factory, healthy, rest):
    folder = tmp_path_factory.mktemp("fitlogs")
    paths = {}
    for name, act in healthy + [("rest.csv", rest)]:
        paths[name] = folder / name
        write_log(Log(name, act.time_s, {act.name: act}, {"actuator": act.name, "sample_rate_Hz": "1000"}), paths[name])
    (folder / "bad.csv").write_text("this is not a log\n", encoding="utf-8")
    paths["bad.csv"] = folder / "bad.csv"
    return paths


def _run(*args: str):
    return CliRunner().invoke(app, [str(a) for a in args])


def test_cli_fits_writes_the_rig_and_reports_unusable_logs(log_files, tmp_path):
    out = tmp_path / "rig.toml"
    res = _run("fit", log_files["track.csv"], log_files["chirp.csv"], log_files["rest.csv"], log_files["bad.csv"],
               "-o", out, "--no-calibrate")
    assert res.exit_code == 3, res.stderr  # written, but two inputs could not be used
    err_lines = [line for line in res.stderr.splitlines() if line.startswith("pneudiag:")]
    assert len(err_lines) == 2
    assert any("rest.csv" in line and "nothing to identify" in line for line in err_lines)
    assert any("bad.csv" in line for line in err_lines)
    assert "valve.null_V" in res.stdout and "identified" in res.stdout and "R²" in res.stdout
    rig = load_rig(out)
    assert rig.name == "rig"
    for key, tol in TOLERANCE.items():
        assert abs(_error(key, rig_value(rig, key))) <= tol, key


def test_cli_exits_2_with_one_line_when_nothing_is_usable(log_files, tmp_path):
    out = tmp_path / "never.toml"
    res = _run("fit", log_files["rest.csv"], "-o", out)
    assert res.exit_code == 2
    assert res.stdout == ""
    assert len(res.stderr.strip().splitlines()) == 1
    assert "rest.csv" in res.stderr and "nothing to identify" in res.stderr
    assert not out.exists()
    res = _run("fit", log_files["bad.csv"], "-o", out)
    assert res.exit_code == 2 and not out.exists()


def test_cli_json_only_and_bad_arguments(log_files, tmp_path):
    out = tmp_path / "only.toml"
    res = _run("fit", log_files["track.csv"], "-o", out, "--only", "valve.null_V,load.moving_mass_kg",
               "--format", "json", "--no-calibrate")
    assert res.exit_code == 0, res.stderr
    doc = json.loads(res.stdout)
    assert doc["schema"] == "pneudiag.fit/1" and doc["logs_used"] == [str(log_files["track.csv"])]
    by_key = {p["key"]: p for p in doc["parameters"]}
    assert by_key["valve.null_V"]["identified"] and by_key["load.moving_mass_kg"]["identified"]
    assert not by_key["load.coulomb_friction_N"]["identified"]
    assert load_rig(out).load.coulomb_friction_N == Rig().load.coulomb_friction_N
    assert _run("fit", log_files["track.csv"], "-o", out, "--only", "valve.bogus").exit_code == 2
    assert _run("fit", log_files["track.csv"], "-o", tmp_path / "rig.txt").exit_code == 2


def test_cli_start_rig_and_calibration_hook(log_files, tmp_path):
    start = tmp_path / "start.toml"
    save_rig(Rig(name="myrig"), start)
    out = tmp_path / "fitted.toml"
    res = _run("fit", log_files["track.csv"], "-o", out, "--rig", start)
    assert res.exit_code == 0, res.stderr
    rig = load_rig(out)
    assert rig.name == "myrig"  # a start rig keeps its name
    try:
        import pneudiag.engine.calibrate  # noqa: F401
    except ImportError:
        assert not rig.calibration and "not calibrated" in res.stdout
    else:
        assert rig.calibration and math.isfinite(rig.calibration.get("healthy_hours", math.nan))
    assert np.isclose(rig.valve.null_V, 5.1, atol=0.01)


def test_cli_switches_the_test_against_the_opening(log_files, tmp_path):
    """`fit --opening-test / --no-opening-test` writes a calibration with or without the pressures'
    test against the commanded opening (engine.opening)."""
    for flag, want in (("--opening-test", True), ("--no-opening-test", False)):
        out = tmp_path / f"{flag.strip('-')}.toml"
        res = _run("fit", log_files["track.csv"], "-o", out, flag)
        assert res.exit_code == 0, res.stderr
        cal = load_rig(out).calibration
        assert bool(cal.get("opening")) is want
        assert ("opening.pressure_p" in cal["residuals"]) is want, sorted(cal["residuals"])


def test_cli_says_what_a_declared_null_the_fit_contradicts_does_to_analyze(healthy, tmp_path):
    # TRUTH's null is 5.1 V; a logger that writes the nameplate's 5.0 V into every log would have
    # each of them diagnosed with that difference as a null shift (analyze uses the declared null).
    paths = {}
    for name, act in healthy:
        for key, meta in (("declared", {"valve_null_V": "5.0"}), ("plain", {})):
            paths[key, name] = tmp_path / f"{key}_{name}"
            write_log(Log(name, act.time_s, {act.name: act}, {"actuator": act.name, "sample_rate_Hz": "1000", **meta}),
                      paths[key, name])
    out = tmp_path / "fitted.toml"
    res = _run("fit", paths["declared", "track.csv"], paths["declared", "chirp.csv"], "-o", out)
    assert res.exit_code == 0, res.stderr
    said = " ".join(res.stdout.split())
    # one note for the two logs that declare the same null
    assert said.count("the metadata declares valve_null_V 5 V") == 1, said
    assert "null shift of +0.0" in said and "correct the key, or drop it" in said, said
    declared = json.loads(_run("analyze", paths["declared", "track.csv"], "--rig", out, "--format", "json").stdout)
    plain = json.loads(_run("analyze", paths["plain", "track.csv"], "--rig", out, "--format", "json").stdout)
    assert [(f["class"], f["kind"]) for f in declared["results"][0]["faults"]] == [("valve", "null_shift")]
    assert declared["results"][0]["faults"][0]["magnitude"] == pytest.approx(0.1, abs=0.02)
    assert plain["results"][0]["status"] == "healthy"
    # the logs the fit was given without the key: nothing to say
    quiet = _run("fit", paths["plain", "track.csv"], "-o", tmp_path / "quiet.toml", "--only", "valve.null_V")
    assert quiet.exit_code == 0 and "declares valve_null_V" not in " ".join(quiet.stdout.split())


def test_cli_false_alarm_hours_sets_the_calibration_target(log_files, tmp_path):
    # A rarer false alarm asks for higher thresholds on every statistic; the target is stored.
    thresholds = {}
    for hours in (1.0, 10_000.0):
        out = tmp_path / f"fa{hours:g}.toml"
        res = _run("fit", log_files["track.csv"], "-o", out, "--false-alarm-hours", hours, "--only", "valve.null_V")
        assert res.exit_code == 0, res.stderr
        cal = load_rig(out).calibration
        assert cal["false_alarm_hours"] == hours
        assert f"one false alarm per {hours:g} h" in " ".join(res.stdout.split())  # told what was asked for
        thresholds[hours] = {(name, k): v for name, r in cal["residuals"].items() for k, v in r.items() if k.startswith("h_")}
    assert all(thresholds[10_000.0][key] >= thresholds[1.0][key] for key in thresholds[1.0])
    assert sum(thresholds[10_000.0][key] > thresholds[1.0][key] for key in thresholds[1.0]) >= 6
    assert _run("fit", log_files["track.csv"], "-o", tmp_path / "x.toml", "--false-alarm-hours", 0).exit_code == 2


def test_coulomb_growth_with_pressure_is_fitted_only_on_request_and_weakly(real_result):
    # REAL with seals whose Coulomb level grows 0.6 N/bar of summed gauge pressure (as the
    # O-ring data of tests/test_friction_realdata.py). In a double-acting cylinder the summed
    # pressure changes little in motion: k_p and F_c trade off. Three seeds gave k_p -32, -14,
    # +18 % and F_c +11, +5, -6 %; so it is not fitted by default, and when asked for it is
    # found within 40 % (this seed: -32 %), the sum F_c + k_p (mean summed gauge pressure) well.
    rig = REAL.with_(load=dataclasses.replace(REAL.load, coulomb_pressure_slope_N_per_Pa=6e-6))
    logs = [(f"{p}.csv", simulate(rig, SimConfig(profile=p, duration_s=30.0, seed=s))[0].actuator())
            for p, s in (("track", 2), ("chirp", 102))]
    asked = identify(logs, Rig(), only={k for k in IDENTIFIABLE if k.startswith("load.")})
    kp = asked.parameter("load.coulomb_pressure_slope_N_per_Pa")
    assert kp.identified, kp.reason
    assert kp.value == pytest.approx(6e-6, rel=0.4)
    fc = asked.parameter("load.coulomb_friction_N").value
    assert fc == pytest.approx(15.0, rel=0.15)
    gauge = 2 * (5e5 - 1.01325e5)  # a typical summed gauge pressure in motion on this rig (~8 bar)
    assert fc + kp.value * gauge == pytest.approx(15.0 + 6e-6 * gauge, rel=0.03)
    # By default it is not fitted, and says why; the rig keeps its start value.
    default = real_result.parameter("load.coulomb_pressure_slope_N_per_Pa")
    assert not default.identified and "collinear with Coulomb friction" in default.reason
    assert rig_value(real_result.rig, "load.coulomb_pressure_slope_N_per_Pa") == 0.0


def test_a_linear_valve_is_not_given_a_lap_or_a_bend(result):
    # TRUTH's valve has the linear edge (lap 0, k 1): the fit finds it, or refuses and keeps it.
    for key, truth, tol in (("valve.lap", 0.0, 0.005), ("valve.flow_exponent", 1.0, 0.05)):
        p = result.parameter(key)
        assert abs(p.value - truth) <= tol, (key, p.value, p.reason)
        assert rig_value(result.rig, key) == p.value


# --- the sensors' ADC steps ---------------------------------------------------------------------


def test_quantisation_step_reads_the_lattice_and_refuses_continuous_readings():
    rng = np.random.default_rng(3)
    x = 0.15 + 0.1 * np.sin(np.linspace(0, 20, 50_000)) + rng.normal(0, 2e-5, 50_000)
    q = 0.33 / 4096  # a 12-bit sensor over 330 mm
    assert quantisation_step(np.round(x / q) * q) == pytest.approx(q, rel=1e-9)
    # offset lattice, and the readings logged in mm then converted to m (float rounding apart)
    assert quantisation_step(-0.005 + np.round((x + 0.005) / q) * q) == pytest.approx(q, rel=1e-9)
    assert quantisation_step(np.round(x * 1e3 / (q * 1e3)) * (q * 1e3) / 1e3) == pytest.approx(q, rel=1e-9)
    # a CSV written with six decimals is quantised to 1e-6 whatever the sensor
    assert quantisation_step(np.round(x, 6)) == pytest.approx(1e-6, rel=1e-6)
    assert quantisation_step(x) is None  # continuous readings: no lattice
    assert quantisation_step(np.array([1.0, 2.0, np.nan])) is None  # too few distinct readings to tell
    assert quantisation_step(np.full(100, np.nan)) is None


def test_fit_finds_a_coarse_adcs_step_and_the_noise_under_it():
    """A 12-bit position sensor (80 um steps) over 9 um of noise, 270 Pa pressure steps: the
    fit finds the steps, and the noise levels come out right with the quantisation taken off."""
    coarse = TRUTH.with_(sensors=dataclasses.replace(TRUTH.sensors, position_resolution_m=8e-5, position_noise_m=9e-6,
                                                     pressure_resolution_Pa=270.0, acceleration_resolution_m_per_s2=0.05))
    logs = [(f"{p}.csv", simulate(coarse, SimConfig(profile=p, duration_s=20.0, seed=s))[0].actuator())
            for p, s in (("track", 11), ("chirp", 12))]
    fit = identify(logs, Rig(), only={"sensors.position_resolution_m", "sensors.pressure_resolution_Pa",
                                      "sensors.acceleration_resolution_m_per_s2", "sensors.position_noise_m",
                                      "sensors.pressure_noise_Pa"})
    for key, true in (("sensors.position_resolution_m", 8e-5), ("sensors.pressure_resolution_Pa", 270.0),
                      ("sensors.acceleration_resolution_m_per_s2", 0.05)):
        p = fit.parameter(key)
        assert p.identified and p.value == pytest.approx(true, rel=1e-6) and "lattice" in p.reason, (key, p)
        assert rig_value(fit.rig, key) == pytest.approx(true, rel=1e-6)
    assert fit.parameter("sensors.pressure_noise_Pa").value == pytest.approx(800.0, rel=0.05)
    # The detection filter's measurement variance holds the step: noise^2 + q^2 / 12. Under a
    # step 9 x the noise the noise itself is barely seen, but the total is what the filter needs.
    from pneudiag.engine.generator import measurement_variances
    from pneudiag.model.actuator import ActuatorModel

    R = measurement_variances(ActuatorModel(fit.rig))
    assert R[0] == pytest.approx(fit.parameter("sensors.position_noise_m").value ** 2 + 8e-5**2 / 12, rel=1e-9)
    assert math.sqrt(R[0]) == pytest.approx(math.sqrt(9e-6**2 + 8e-5**2 / 12), rel=0.1)  # 6 % low on this log
    # Before the step was fitted: the noise estimated as if the built-in 5 um step were the ADC's.
    # The SG residual's robust spread of a quantised signal misses part of q^2 / 12, so R came out
    # too small, and a piston at rest whose reading toggles between two codes looked like a fault.
    from pneudiag.fit.signals import noise_std

    q0 = Rig().sensors.position_resolution_m
    sd0 = noise_std(np.asarray(logs[0][1]["position"], float), q0)[0]
    true_sd = math.sqrt(9e-6**2 + 8e-5**2 / 12)
    assert math.sqrt(sd0**2 + q0**2 / 12) < 0.85 * true_sd  # 21 % low on this log


def test_continuous_readings_keep_the_start_resolution_and_say_why():
    act = _sim("track", 5, duration=10.0)
    jitter = np.random.default_rng(1).normal(0, 1e-9, act.n_samples)  # off any lattice
    smooth = dataclasses.replace(act, signals={**act.signals, "position": np.asarray(act["position"], float) + jitter})
    fit = identify([("smooth.csv", smooth)], Rig(), only={"sensors.position_resolution_m"})
    p = fit.parameter("sensors.position_resolution_m")
    assert not p.identified and "no common step" in p.reason and p.value == Rig().sensors.position_resolution_m
