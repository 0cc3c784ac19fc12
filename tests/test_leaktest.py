"""Pressure-decay leak tests: recognition, and the decay analysis on real and simulated data."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from pneudiag.engine.leaktest import (
    DEFAULT_LIMIT, STANDARD_AIR_KG_PER_M3, NotALeakTest, analyse_leak_test, analyse_log, hold_polytropic_index,
    is_leak_test,
)
from pneudiag.io import ReadOptions, parse_map, read_log
from pneudiag.logdata import ActuatorLog
from pneudiag.model.params import GAMMA_AIR, R_AIR_J_PER_KG_K, Rig
from pneudiag.model.valve import orifice_flow
from pneudiag.sim.faultspec import parse_fault
from pneudiag.sim.simulate import SimConfig, simulate
from pneudiag.units import ATM_PA

REALDATA = Path("/work/shared/realdata")
ZILLEN = REALDATA / "pressure_decay_zillen"
ZILLEN_FILES = ("Aluminium", "Formlabs", "Prusa", "Ultimaker_006", "Ultimaker_010", "Ultimaker_015", "Ultimaker_020")
# Headerless, ';'-separated, time in ms with '.' grouping thousands, pressure in bar gauge (README).
ZILLEN_OPTIONS = ReadOptions(delimiter=";", header=False, thousands=".",
                             channel_map=parse_map(["time=col0:ms", "pressure_p=col2:barg"]))
LEAK = "leakage/chamber_p/external:0.01mm^2@0"
TRUE_AREA_MM2 = 0.01


def barg(pa: float) -> float:
    return (pa - ATM_PA) / 1e5


# ---------------------------------------------------------------------------------- real data


@pytest.fixture(scope="module")
def zillen():
    if not ZILLEN.is_dir():
        pytest.skip("real pressure-decay data not available")
    out = {}
    for name in ZILLEN_FILES:
        log = read_log(ZILLEN / f"{name}.csv", ZILLEN_OPTIONS)
        act = log.actuator()
        out[name] = (log, act, analyse_leak_test(act, None))
    return out


def test_zillen_files_are_leak_tests(zillen):
    for name, (log, act, tests) in zillen.items():
        ok, reason = is_leak_test(act)
        assert ok, f"{name}: {reason}"
        assert "no position" in reason and "no valve command" in reason
        assert [lt.chamber for lt in tests] == ["chamber_p"], name
        assert hold_polytropic_index(None) == 1.0  # without a rig: isothermal


def test_zillen_table_pass_fail_and_ordering(zillen):
    rows = {name: tests[0] for name, (_, _, tests) in zillen.items()}
    print(f"\n{'file':15s} {'start barg':>10s} {'end barg':>9s} {'%/min':>8s} {'Pa/s':>8s}  result")
    for name, lt in rows.items():
        print(f"{name:15s} {barg(lt.start_pressure_Pa):10.3f} {barg(lt.end_pressure_Pa):9.3f} "
              f"{lt.decay_percent_per_min:8.3f} {lt.decay_rate_Pa_per_s:8.1f}  {'pass' if lt.passed else 'FAIL'}")

    al = rows["Aluminium"]
    assert barg(al.start_pressure_Pa) == pytest.approx(7.315, abs=0.005)
    assert barg(al.end_pressure_Pa) == pytest.approx(7.284, abs=0.005)
    assert al.duration_s == pytest.approx(151.3, abs=0.5)
    assert al.passed and al.limit_percent_per_min == DEFAULT_LIMIT
    for gross in ("Ultimaker_015", "Ultimaker_020"):
        assert not rows[gross].passed
        assert barg(rows[gross].end_pressure_Pa) < 0.1  # emptied
        assert any("emptied" in n for n in rows[gross].notes)

    rates = {name: lt.decay_percent_per_min for name, lt in rows.items()}
    pa_s = {name: lt.decay_rate_Pa_per_s for name, lt in rows.items()}
    assert min(rates, key=rates.get) == "Aluminium" and min(pa_s, key=pa_s.get) == "Aluminium"
    assert set(sorted(rates, key=rates.get)[-2:]) == {"Ultimaker_015", "Ultimaker_020"}
    assert set(sorted(pa_s, key=pa_s.get)[-2:]) == {"Ultimaker_015", "Ultimaker_020"}
    # The printed parts all leak more than the machined reference.
    assert all(rates[n] > 1.2 * rates["Aluminium"] for n in rates if n != "Aluminium")
    # The fitted leak, A/V, orders the same way at both ends.
    av = {name: lt.area_per_volume_per_m for name, lt in rows.items()}
    assert min(av, key=av.get) == "Aluminium"
    assert set(sorted(av, key=av.get)[-2:]) == {"Ultimaker_015", "Ultimaker_020"}


def test_zillen_without_volume_gives_a_over_v_only(zillen):
    _, act, tests = zillen["Prusa"]
    lt = tests[0]
    assert lt.leak_area_mm2 is None and lt.leak_flow_at_supply_l_per_min is None and lt.volume_m3 is None
    assert lt.area_per_volume_per_m > 0 and lt.time_constant_s > 0
    assert any("volume unknown" in n for n in lt.notes)
    [with_v] = analyse_leak_test(act, None, volume_m3=50e-6)
    assert with_v.leak_area_mm2 == pytest.approx(with_v.area_per_volume_per_m * 50e-6 * 1e6, rel=1e-9)
    assert with_v.leak_flow_at_supply_l_per_min > 0 and with_v.volume_source == "given"
    # No supply known: the flow is quoted at the test's start pressure, and says so.
    assert with_v.leak_flow_reference_pressure_Pa == pytest.approx(with_v.start_pressure_Pa)
    assert any("start pressure" in n for n in with_v.notes)


def test_zillen_limit_is_a_parameter(zillen):
    _, act, tests = zillen["Prusa"]
    assert tests[0].passed  # 0.53 %/min against 1 %/min
    [strict] = analyse_leak_test(act, None, limit_percent_per_min=0.25)
    assert not strict.passed and strict.decay_percent_per_min == pytest.approx(tests[0].decay_percent_per_min)


def test_zillen_gross_leak_with_delayed_decay(zillen):
    """Ultimaker_020 holds 7.67 bar for ~4.5 s (still fed) and then empties: the fit finds the onset."""
    lt = zillen["Ultimaker_020"][2][0]
    assert lt.decay_onset_s is not None and 3.0 < lt.decay_onset_s < 5.5
    assert lt.fit_r2 > 0.98
    assert lt.initial_decay_percent_per_min > 10 * lt.decay_percent_per_min > 100


def test_leak_test_json_is_serialisable(zillen):
    doc = json.loads(json.dumps(zillen["Aluminium"][2][0].to_json()))
    assert doc["result"] == "pass" and doc["chamber"] == "chamber_p"
    assert doc["leak_area_mm2"] is None and isinstance(doc["notes"], list)


def test_real_motion_log_is_not_a_leak_test():
    path = REALDATA / "festo_cylinder_wbident" / "data.mat"
    if not path.is_file():
        pytest.skip("wbident data not available")
    log = read_log(path, ReadOptions(channel_map=parse_map(["time=t:s", "position=desl:mm", "pressure_p=press:bar"])))
    ok, reason = is_leak_test(log.actuator())
    assert not ok and "moves" in reason


# ---------------------------------------------------------------------------------- simulated


@pytest.fixture(scope="module")
def sim_leak():
    return simulate(Rig(), SimConfig(profile="leak-test", duration_s=30, faults=(parse_fault(LEAK),)))[0]


@pytest.fixture(scope="module")
def sim_healthy():
    return simulate(Rig(), SimConfig(profile="leak-test", duration_s=30))[0]


def test_simulated_leak_is_recognised_and_fails(sim_leak):
    act = sim_leak.actuator()
    ok, reason = is_leak_test(act)
    assert ok, reason
    assert "from 2.00 s" in reason  # the fill (valve open for 2 s) is not part of the hold
    assert "not tested: n at" in reason  # chamber n was exhausted during the fill
    tests = analyse_log(sim_leak, Rig())["axis-1"]
    assert [lt.chamber for lt in tests] == ["chamber_p"]  # chamber n was exhausted: nothing to test
    lt = tests[0]
    assert not lt.passed and lt.decay_percent_per_min > 10 * DEFAULT_LIMIT
    assert lt.start_s == pytest.approx(2.0, abs=0.01) and lt.duration_s == pytest.approx(28.0, abs=0.01)
    assert lt.fit_r2 > 0.999
    # Volume from the rig: the piston sits at the extended stop.
    cyl = Rig().cylinder
    assert lt.volume_m3 == pytest.approx(cyl.dead_volume_p_m3 + cyl.area_p_m2 * cyl.stroke_m, rel=1e-3)


def test_simulated_leak_area_within_15_percent(sim_leak):
    """A hold outlasts the chamber's thermal time constant: the simulator integrates it with the
    rig's hold_polytropic_index (1.0 by default), and the analysis uses the same key, whoever
    wrote the log. Analysed with the adiabatic k = gamma the orifice would come out gamma x small."""
    act = sim_leak.actuator()
    assert hold_polytropic_index(Rig()) == 1.0
    [isothermal] = analyse_leak_test(act, Rig(), polytropic_index=hold_polytropic_index(Rig()))
    assert isothermal.polytropic_index == 1.0
    assert isothermal.leak_area_mm2 == pytest.approx(TRUE_AREA_MM2, rel=0.15)
    assert isothermal.leak_area_mm2 == pytest.approx(TRUE_AREA_MM2, rel=0.02)  # in fact much closer
    [adiabatic] = analyse_leak_test(act, Rig(), polytropic_index=GAMMA_AIR)
    assert isothermal.leak_area_mm2 / adiabatic.leak_area_mm2 == pytest.approx(GAMMA_AIR, rel=1e-3)
    # The analysis does not depend on who wrote the log: the same data without the
    # simulator's metadata give the same result.
    anonymous = type(sim_leak)(source="<measured>", time_s=sim_leak.time_s, actuators=sim_leak.actuators,
                               metadata={k: v for k, v in sim_leak.metadata.items() if k != "generator"})
    assert analyse_log(anonymous, Rig())["axis-1"][0].leak_area_mm2 == analyse_log(sim_leak, Rig())["axis-1"][0].leak_area_mm2
    # A rig whose holds are not isothermal (a key of its own) is simulated and analysed with its k.
    import dataclasses

    warm = Rig().with_(cylinder=dataclasses.replace(Rig().cylinder, hold_polytropic_index=1.3))
    log = simulate(warm, SimConfig(profile="leak-test", duration_s=30, faults=(parse_fault(LEAK),)))[0]
    [lt] = analyse_log(log, warm)["axis-1"]
    assert lt.polytropic_index == 1.3 and lt.leak_area_mm2 == pytest.approx(TRUE_AREA_MM2, rel=0.02)
    adiabatic = isothermal  # the flow check below is the same for either
    # Leak flow at the rig's 6 bar(g) supply, l/min of standard air (1.204 kg/m^3).
    rig = Rig()
    m_dot = float(orifice_flow(TRUE_AREA_MM2 * 1e-6, rig.supply.supply_pressure_Pa, ATM_PA, rig.supply.temperature_K))
    expected = m_dot / STANDARD_AIR_KG_PER_M3 * 60e3
    assert adiabatic.leak_flow_at_supply_l_per_min == pytest.approx(expected, rel=0.15)
    assert adiabatic.leak_flow_reference_pressure_Pa == rig.supply.supply_pressure_Pa


def test_simulated_healthy_leak_test_passes(sim_healthy):
    act = sim_healthy.actuator()
    assert is_leak_test(act)[0]
    [lt] = analyse_log(sim_healthy, Rig())["axis-1"]
    assert lt.passed
    assert abs(lt.decay_percent_per_min) < 0.1
    assert lt.leak_area_mm2 < 1e-4  # ~0 against the 0.01 mm^2 of the faulty run
    assert lt.time_constant_s is None
    assert any("no measurable decay" in n for n in lt.notes)


def test_simulated_pressures_only(sim_leak):
    """Without position and command the hold is found from the pressure itself (after the fill)."""
    act = sim_leak.actuator()
    bare = ActuatorLog(act.name, act.time_s, {c: act[c] for c in ("pressure_p", "pressure_n")})
    ok, reason = is_leak_test(bare)
    assert ok and "no position" in reason
    [lt] = analyse_leak_test(bare, Rig(), polytropic_index=hold_polytropic_index(Rig()), volume_m3=Rig().cylinder.dead_volume_p_m3
                             + Rig().cylinder.area_p_m2 * Rig().cylinder.stroke_m)
    assert lt.start_s < 2.0  # the end of the fill, still fed: the decay onset is then fitted
    assert lt.decay_onset_s == pytest.approx(2.0, abs=0.3)
    assert lt.leak_area_mm2 == pytest.approx(TRUE_AREA_MM2, rel=0.15)


@pytest.mark.parametrize("profile", ["square", "track", "sine"])
def test_motion_is_not_a_leak_test(profile):
    log, _ = simulate(Rig(), SimConfig(profile=profile, duration_s=12, faults=(parse_fault(LEAK),)))
    act = log.actuator()
    ok, reason = is_leak_test(act)
    assert not ok and reason.startswith("not a leak test") and "moves" in reason
    with pytest.raises(NotALeakTest):
        analyse_leak_test(act, Rig())
    assert analyse_log(log, Rig()) == {}


def test_command_varying_without_position_is_not_a_leak_test():
    log, _ = simulate(Rig(), SimConfig(profile="square", duration_s=12, channels=("valve_cmd", "pressure_p")))
    ok, reason = is_leak_test(log.actuator())
    assert not ok and "command varies" in reason


def test_short_hold_is_not_a_leak_test():
    log, _ = simulate(Rig(), SimConfig(profile="leak-test", duration_s=6.5, faults=(parse_fault(LEAK),)))
    ok, reason = is_leak_test(log.actuator())
    assert not ok and "5 s" in reason


def test_valve_held_open_is_not_a_leak_test(sim_healthy):
    act = sim_healthy.actuator()
    cmd = np.where(act.time_s >= 2.0, 9.0, act["valve_cmd"])
    held_open = ActuatorLog(act.name, act.time_s, dict(act.signals, valve_cmd=cmd))
    assert is_leak_test(held_open)[0]  # constant command, null unknown
    ok, reason = is_leak_test(held_open, valve_null_v=5.0)
    assert not ok and "off its null" in reason
    with pytest.raises(NotALeakTest):
        analyse_leak_test(held_open, Rig())  # the rig knows the null


# ---------------------------------------------------------------------------------- synthetic


def _chamber_log(t, p, name="bench"):
    return ActuatorLog(name, t, {"pressure_p": p})


def test_isothermal_decay_recovers_orifice():
    """An independent integration of eq. (1) into an isothermal chamber (k = 1) is fitted back."""
    area, volume, temp = 0.02e-6, 80e-6, 293.15
    rt = R_AIR_J_PER_KG_K * temp

    def rhs(_, y):
        return [-rt / volume * float(orifice_flow(area, y[0], ATM_PA, temp))]

    t = np.arange(0.0, 120.0, 0.1)
    sol = solve_ivp(rhs, (0, t[-1]), [ATM_PA + 6e5], t_eval=t, rtol=1e-8, atol=1e-2)
    rng = np.random.default_rng(1)
    p = sol.y[0] + rng.normal(0.0, 200.0, len(t))
    [lt] = analyse_leak_test(_chamber_log(t, p), None, volume_m3=volume)
    assert lt.leak_area_mm2 == pytest.approx(area * 1e6, rel=0.03)
    assert lt.fit_r2 > 0.999 and lt.decay_onset_s is None
    assert not lt.passed


def test_rising_pressure_is_noted():
    t = np.arange(0.0, 60.0, 0.1)
    p = ATM_PA + 5e5 + 20.0 * t + np.random.default_rng(2).normal(0, 100, len(t))  # +1.2 kPa/min inflow
    [lt] = analyse_leak_test(_chamber_log(t, p), None)
    assert lt.decay_rate_Pa_per_s < 0 and lt.passed
    assert any("rises" in n and "inconclusive" in n for n in lt.notes)
    assert lt.area_per_volume_per_m == pytest.approx(0.0, abs=1e-9)


def test_oscillating_pressure_only_log_is_not_a_leak_test():
    t = np.arange(0.0, 20.0, 0.01)
    p = ATM_PA + 3e5 + 1e5 * np.sin(2 * np.pi * 0.5 * t)
    ok, reason = is_leak_test(_chamber_log(t, p))
    assert not ok and "holds its pressure" in reason and "rises" in reason


def test_chamber_at_atmosphere_is_not_a_leak_test():
    t = np.arange(0.0, 20.0, 0.01)
    ok, reason = is_leak_test(_chamber_log(t, np.full(len(t), ATM_PA + 500.0)))
    assert not ok and "above atmosphere" in reason


def test_no_pressure_is_not_a_leak_test():
    t = np.arange(0.0, 20.0, 0.01)
    ok, reason = is_leak_test(ActuatorLog("a", t, {"position": np.zeros(len(t))}))
    assert not ok and "no chamber pressure" in reason
