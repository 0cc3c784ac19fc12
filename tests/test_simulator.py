"""The fault-injecting simulator (pneudiag.sim): grammar, determinism, and paired runs.

Most tests run a healthy and a faulty log with the same seed, so both see the same sensor
noise and (closed loop) the same reference: before the onset the two logs are identical
bit for bit, and after it every difference is the fault's doing.
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np
import pytest
from scipy.optimize import brentq, fsolve

from pneudiag.errors import UsageError
from pneudiag.faults import all_faults
from pneudiag.model.actuator import ActuatorModel, PlantFaults
from pneudiag.model.params import Rig, Sensors
from pneudiag.sim.faultspec import DEFAULT_SIZES_SI, FaultSpec, parse_fault
from pneudiag.sim.simulate import (KP_V_PER_M, KV_V_S_PER_M, SIMULATED_CHANNELS, VELOCITY_FILTER_HZ, SimConfig,
                                   simulate)

CH = SIMULATED_CHANNELS  # valve_cmd, position, pressure_p, pressure_n, acceleration, supply_pressure
SENSED = ("position", "pressure_p", "pressure_n", "acceleration")
ONSET = 1.0
RATE = 500.0
DURATION = 3.0

SEED_RIG = Rig()
QUIET_RIG = Rig().with_(sensors=Sensors(position_noise_m=0.0, position_resolution_m=0.0, pressure_noise_Pa=0.0,
                                        pressure_resolution_Pa=0.0, acceleration_noise_m_per_s2=0.0,
                                        acceleration_resolution_m_per_s2=0.0))
# A vertical leg: 2.5 kg payload (-24.5 N), a return spring, Stribeck friction, polytropic air, an
# ISO 6358 valve with b = 0.3; noiseless sensors, so force balances can be checked to rounding.
VERTICAL_RIG = QUIET_RIG.with_(
    cylinder=dataclasses.replace(QUIET_RIG.cylinder, polytropic_index=1.2),
    load=dataclasses.replace(QUIET_RIG.load, load_force_N=-24.5, load_force_slope_N_per_m=-60.0,
                             stribeck_friction_N=4.0, stribeck_velocity_m_per_s=0.02),
    valve=dataclasses.replace(QUIET_RIG.valve, critical_pressure_ratio=0.3),
)
RIGS = {"seed": SEED_RIG, "quiet": QUIET_RIG, "vertical": VERTICAL_RIG}
S = SEED_RIG.sensors
RESOLUTION = {"position": S.position_resolution_m, "pressure_p": S.pressure_resolution_Pa,
              "pressure_n": S.pressure_resolution_Pa, "acceleration": S.acceleration_resolution_m_per_s2,
              "supply_pressure": S.pressure_resolution_Pa}
NOISE = {"position": S.position_noise_m, "pressure_p": S.pressure_noise_Pa, "pressure_n": S.pressure_noise_Pa,
         "acceleration": S.acceleration_noise_m_per_s2, "supply_pressure": S.pressure_noise_Pa}
# Open loop with the piston driven into the extended end stop and held there (command +2 V for 5 s).
HOLD_EXTENDED = {"amplitude_v": 2.0, "frequency_hz": 0.1}
HOLD_RETRACTED = {"amplitude_v": -2.0, "frequency_hz": 0.1}


@functools.lru_cache(maxsize=None)
def _run(profile, faults, seed, duration, rate, channels, rig, actuators, options):
    cfg = SimConfig(profile=profile, duration_s=duration, rate_hz=rate, seed=seed, channels=channels,
                    actuators=actuators, faults=tuple(parse_fault(f) for f in faults), **dict(options))
    return simulate(RIGS[rig], cfg)


def run(profile="square", faults=(), *, seed=0, duration=DURATION, rate=RATE, channels=CH, rig="seed", actuators=1,
        **options):
    """(time, {channel: array}, truth) of a simulated log (cached: treat the arrays as read-only)."""
    if isinstance(faults, str):
        faults = (faults,)
    log, truth = _run(profile, tuple(faults), seed, duration, rate, tuple(channels), rig, actuators,
                      tuple(sorted(options.items())))
    return log.time_s, log.actuator().signals, truth


def pair(fault, profile="square", **kw):
    """Healthy and faulty logs with the same seed: (t, healthy, faulty)."""
    t, healthy, _ = run(profile, (), **kw)
    _, faulty, _ = run(profile, (fault,), **kw)
    return t, healthy, faulty


def window_mean(t, x, start, end):
    return float(x[(t >= start) & (t < end)].mean())


def travel(t, x, start, end):
    return float(x[np.searchsorted(t, end)] - x[np.searchsorted(t, start)])


# --- the --fault grammar ---------------------------------------------------------------------

@pytest.mark.parametrize(("spec", "expected"), [
    ("leakage/chamber_p/external:0.9mm^2@12", FaultSpec("leakage", "chamber_p", "external", 12.0, 0.9e-6)),
    ("sensor/position/drift:0.2mm/s@5", FaultSpec("sensor", "position", "drift", 5.0, 0.2e-3)),
    ("valve/valve/gain_loss:30%@8+4", FaultSpec("valve", "valve", "gain_loss", 8.0, 0.3, 4.0)),
    ("axis-3.sensor/pressure_n/bias:-30kPa@10", FaultSpec("sensor", "pressure_n", "bias", 10.0, -30e3, 0.0, "axis-3")),
    ("sensor/pressure_p/bias:0.3bar@1.5", FaultSpec("sensor", "pressure_p", "bias", 1.5, 0.3e5)),
    ("sensor/pressure_p/bias:30@1", FaultSpec("sensor", "pressure_p", "bias", 1.0, 30e3)),  # the display unit, kPa
    ("sensor/acceleration/noise:0.1g@2", FaultSpec("sensor", "acceleration", "noise", 2.0, 0.1 * 9.80665)),
    ("sensor/position/gain:-5%@0", FaultSpec("sensor", "position", "gain", 0.0, -0.05)),
    ("sensor/position/bias:500um@1e1", FaultSpec("sensor", "position", "bias", 10.0, 0.5e-3)),
    ("valve/valve/null_shift:-120mV@.5+2.5", FaultSpec("valve", "valve", "null_shift", 0.5, -0.12, 2.5)),
    ("valve/valve/stuck@3", FaultSpec("valve", "valve", "stuck", 3.0, None)),
    ("sensor/supply_pressure/stuck@3", FaultSpec("sensor", "supply_pressure", "stuck", 3.0, None)),
    ("supply/supply/pressure_drop:1bar@4", FaultSpec("supply", "supply", "pressure_drop", 4.0, 1e5)),
    ("friction/cylinder/increase:50%@4", FaultSpec("friction", "cylinder", "increase", 4.0, 0.5)),
    ("  leakage/piston_seal/internal:0.05mm2@6  ", FaultSpec("leakage", "piston_seal", "internal", 6.0, 0.05e-6)),
])
def test_parse_fault_reads_the_grammar(spec, expected):
    got = parse_fault(spec)
    assert (got.cls, got.component, got.kind, got.actuator) == (expected.cls, expected.component, expected.kind,
                                                                  expected.actuator)
    assert got.onset_s == expected.onset_s and got.ramp_s == expected.ramp_s
    if expected.size_si is None:
        assert got.size_si is None
    else:
        assert got.size_si == pytest.approx(expected.size_si, rel=1e-12)


@pytest.mark.parametrize(("cls", "component", "kind"), all_faults())
def test_every_fault_of_the_vocabulary_parses_with_its_default_size_and_round_trips(cls, component, kind):
    spec = parse_fault(f"{cls}/{component}/{kind}@2")
    if kind == "stuck":
        assert spec.size_si is None and spec.unit is None and spec.magnitude is None
    else:
        default = DEFAULT_SIZES_SI[(cls, kind)]
        assert spec.size_si == (default[component] if isinstance(default, dict) else default)
        assert spec.unit is not None
    again = parse_fault(spec.label())
    assert again == FaultSpec(spec.cls, spec.component, spec.kind, spec.onset_s, again.size_si, spec.ramp_s)
    assert again.size_si == pytest.approx(spec.size_si, rel=1e-12) if spec.size_si else again.size_si is None


@pytest.mark.parametrize(("spec", "words"), [
    ("leak in chamber p", "expected"),
    ("sensor/position/bias:2mm", "expected"),  # no onset
    ("sensor/position/bias@", "expected"),
    ("sensor/position/bias@soon", "expected"),
    ("sensor/position/bias@1.2.3", "expected"),
    ("sensor/position/bias@1+", "expected"),
    ("sensor/position/bias@1+2+3", "expected"),
    ("plumbing/valve/stuck@1", "unknown fault class"),
    ("sensor/elbow/bias@1", "unknown component"),
    ("sensor/position/wobble@1", "unknown kind"),
    ("leakage/chamber_p/internal@1", "unknown kind"),
    ("valve/valve/stuck:3V@1", "takes no size"),
    ("sensor/position/bias:2kPa@1", "is a pressure"),
    ("sensor/position/bias:2furlongs@1", "unknown unit"),
    ("sensor/position/bias:two@1", "not a number"),
    ("sensor/position/drift:0.2mm@1", "rate"),
    ("valve/valve/gain_loss:120%@1", "between 0 and 100"),
    ("valve/valve/gain_loss:-10%@1", "between 0 and 100"),
    ("sensor/position/dropout:0%@1", "between 0 and 100"),
    ("leakage/chamber_p/external:-1mm^2@1", "positive"),
    ("supply/supply/pressure_drop:-50kPa@1", "positive"),
    ("sensor/position/bias@-1", ">= 0"),
])
def test_parse_fault_errors_say_what_is_wrong(spec, words):
    with pytest.raises(UsageError) as exc:
        parse_fault(spec)
    assert words in str(exc.value)
    assert spec.strip() in str(exc.value)


def test_fault_fraction_steps_or_ramps():
    t = np.array([0.0, 0.99, 1.0, 1.5, 2.0, 3.0])
    np.testing.assert_array_equal(parse_fault("valve/valve/gain_loss@1").fraction(t), [0, 0, 1, 1, 1, 1])
    np.testing.assert_allclose(parse_fault("valve/valve/gain_loss@1+2").fraction(t), [0, 0, 0, 0.25, 0.5, 1.0])


@pytest.mark.parametrize(("cfg", "words"), [
    (SimConfig(profile="zigzag"), "unknown profile"),
    (SimConfig(duration_s=0.0), "must be > 0"),
    (SimConfig(actuators=0), "between 1 and 64"),
    (SimConfig(span=1.5), "fraction of the stroke"),
    (SimConfig(channels=("position", "temperature")), "cannot simulate"),
    (SimConfig(faults=(parse_fault("sensor/supply_pressure/bias@1"),)), "no supply_pressure channel"),
    (SimConfig(faults=(parse_fault("axis-7.valve/valve/stuck@1"),), actuators=6), "no actuator 'axis-7'"),
    (SimConfig(duration_s=2.0, faults=(parse_fault("valve/valve/stuck@5"),)), "onset after the end"),
])
def test_sim_config_check_rejects_what_cannot_be_simulated(cfg, words):
    with pytest.raises(UsageError, match=words):
        simulate(SEED_RIG, cfg)


# --- determinism -------------------------------------------------------------------------------

@pytest.mark.parametrize("profile", ["square", "track"])
def test_same_seed_gives_bit_identical_logs_and_another_seed_does_not(profile):
    cfg = SimConfig(profile=profile, duration_s=2.0, rate_hz=RATE, seed=7, channels=CH,
                    faults=(parse_fault("sensor/pressure_p/noise@1"), parse_fault("sensor/position/dropout:10%@1")))
    a, b = simulate(SEED_RIG, cfg)[0].actuator(), simulate(SEED_RIG, cfg)[0].actuator()
    for ch in CH:
        assert a[ch].tobytes() == b[ch].tobytes(), ch
    other = simulate(SEED_RIG, SimConfig(**{**cfg.__dict__, "seed": 8}))[0].actuator()
    for ch in ("position", "pressure_p", "pressure_n", "acceleration", "supply_pressure"):
        assert not np.array_equal(a[ch], other[ch]), ch  # other noise
    if profile == "track":
        assert not np.array_equal(a["valve_cmd"], other["valve_cmd"])  # other random targets


def test_log_starts_settled_at_the_start_position():
    t, h, _ = run("track", rig="quiet")
    stroke = QUIET_RIG.cylinder.stroke_m
    assert h["position"][0] == pytest.approx(0.5 * stroke, abs=1e-4)
    assert abs(h["acceleration"][0]) < 0.05  # from rest, in force balance
    assert np.all(np.diff(t) > 0) and t[0] == 0.0 and t[-1] == pytest.approx(DURATION)


def test_a_vertical_leg_holds_its_payload_with_the_pressure_difference():
    # Settled at rest in closed loop, the pneumatic force carries the load (eq. 12 at rest): the
    # force balance with F_L + k_L x closes to within the Coulomb (+ breakaway) band, and the
    # load's sign shows: chamber p, which lifts, holds a higher pressure than without a load.
    t, h, _ = run("track", rig="vertical")
    model = ActuatorModel(VERTICAL_RIG)
    pneumatic = model.piston_force(h["pressure_p"][0], h["pressure_n"][0])
    load = float(model.external_force(h["position"][0]))
    assert load == pytest.approx(-24.5 - 60.0 * h["position"][0])
    band = model.coulomb + model.stribeck
    assert abs(pneumatic + load) <= band + 1e-6, (pneumatic, load)
    # Starting from rest in the smoothed-Coulomb band leaves a residual ~0.1 N out of the 24.5 N load.
    assert abs(h["acceleration"][0]) * model.mass < 0.01 * 24.5
    _, flat, _ = run("track", rig="quiet")
    assert h["pressure_p"][0] - h["pressure_n"][0] * model.area_n / model.area_p > \
        flat["pressure_p"][0] - flat["pressure_n"][0] * model.area_n / model.area_p + 0.5 * 24.5 / model.area_p


def test_polytropic_index_and_critical_ratio_reach_the_simulated_pressures():
    # The same open-loop square wave (valve stepped to +0.6 V from rest) on rigs that differ only
    # in n, and only in b. Before the piston moves, chamber p's pressure rate is eq. (10)'s flow
    # term, n R T m_dot / V: proportional to n, and to the flow function f(P_p / P_s) of eq. (1)-(2)
    # (eq. 2's isentropic nozzle at b = 0.528, ISO 6358's ellipse at b = 0.3).
    from pneudiag.model.valve import flow_function

    iso = QUIET_RIG.with_(cylinder=dataclasses.replace(QUIET_RIG.cylinder, polytropic_index=1.0))
    choke = QUIET_RIG.with_(valve=dataclasses.replace(QUIET_RIG.valve, critical_pressure_ratio=0.3))
    cfg = SimConfig(profile="square", duration_s=0.2, rate_hz=RATE, channels=CH)
    logs = [simulate(r, cfg)[0].actuator() for r in (QUIET_RIG, iso, choke)]
    base, alt_n, alt_b = (a["pressure_p"] for a in logs)
    rise = lambda p: p[1] - p[0]  # noqa: E731  (one 2 ms sample: the piston has not moved yet)
    assert rise(base) > 100.0
    assert rise(alt_n) / rise(base) == pytest.approx(1.0 / 1.4, rel=0.01)  # 0.716
    # The net mass flow into p at the first sample's pressures, the spool at its mean opening over
    # the sample (it follows the 0.12 step through its lag; the flows are affine in the opening).
    h, tau = 1.0 / RATE, QUIET_RIG.valve.spool_time_constant_s
    s_mean = 0.12 * (1.0 - tau / h * (1.0 - np.exp(-h / tau)))
    flow = [ActuatorModel(r).flows(a["pressure_p"][0], a["pressure_n"][0], s_mean)[0]
            for r, a in ((QUIET_RIG, logs[0]), (choke, logs[2]))]
    assert flow[1] / flow[0] < 0.95  # b = 0.3 passes less in the subsonic range
    assert rise(alt_b) / rise(base) == pytest.approx(flow[1] / flow[0], rel=0.01)
    pr = base[0] / QUIET_RIG.supply.supply_pressure_Pa
    assert flow_function(pr, 0.3) < 0.9 * flow_function(pr, QUIET_RIG.valve.critical_pressure_ratio)


# --- paired runs: every fault of the vocabulary ---------------------------------------------------

PLANT_CHANNELS = {"position", "pressure_p", "pressure_n", "acceleration"}


def expected_changes(cls, component, profile):
    closed = profile == "track"
    if cls == "sensor":
        if closed and component == "position":
            return set(CH) - {"supply_pressure"}  # the loop acts on the measured position
        return {component}
    changed = set(PLANT_CHANNELS)
    if closed:
        changed.add("valve_cmd")
    if cls == "supply":
        changed.add("supply_pressure")
    return changed


@pytest.mark.parametrize("profile", ["square", "track"])
@pytest.mark.parametrize(("cls", "component", "kind"), all_faults())
def test_a_fault_changes_nothing_before_its_onset_and_only_what_it_acts_on_after(cls, component, kind, profile):
    t, healthy, faulty = pair(f"{cls}/{component}/{kind}@{ONSET}", profile)
    before = t < ONSET
    assert before.sum() == int(ONSET * RATE)
    for ch in CH:
        assert healthy[ch][before].tobytes() == faulty[ch][before].tobytes(), f"{ch} changed before the onset"
    changed = {ch for ch in CH if not np.array_equal(healthy[ch], faulty[ch])}
    assert changed == expected_changes(cls, component, profile)


# --- sensor faults, one channel at a time (open loop) ---------------------------------------------

SENSOR_COMPONENTS = ("position", "pressure_p", "pressure_n", "acceleration", "supply_pressure")


def after(t):
    return t >= ONSET


@pytest.mark.parametrize("component", SENSOR_COMPONENTS)
def test_sensor_bias_shifts_the_reading_by_its_size(component):
    spec = parse_fault(f"sensor/{component}/bias@{ONSET}")
    t, h, f = pair(spec.label())
    diff = (f[component] - h[component])[after(t)]
    res = RESOLUTION[component]
    assert np.all(np.abs(diff - spec.size_si) <= res * 1.000001)
    assert diff.mean() == pytest.approx(spec.size_si, abs=res / 2)


def test_a_negative_bias_shifts_down():
    t, h, f = pair("sensor/pressure_n/bias:-30kPa@1")
    assert window_mean(t, f["pressure_n"] - h["pressure_n"], 1.0, 3.0) == pytest.approx(-30e3, abs=50)


@pytest.mark.parametrize("component", SENSOR_COMPONENTS)
def test_sensor_drift_grows_linearly_at_its_rate(component):
    spec = parse_fault(f"sensor/{component}/drift@{ONSET}")
    t, h, f = pair(spec.label())
    m = after(t)
    diff = (f[component] - h[component])[m]
    expected = spec.size_si * (t[m] - ONSET)
    assert np.all(np.abs(diff - expected) <= RESOLUTION[component] * 1.000001)
    slope = np.polyfit(t[m], diff, 1)[0]
    assert slope == pytest.approx(spec.size_si, rel=0.01)


@pytest.mark.parametrize("component", SENSOR_COMPONENTS)
def test_sensor_gain_scales_the_reading(component):
    spec = parse_fault(f"sensor/{component}/gain@{ONSET}")
    g = spec.size_si
    t, h, f = pair(spec.label())
    m = after(t)
    diff, base = (f[component] - h[component])[m], h[component][m]
    res, sigma = RESOLUTION[component], NOISE[component]
    # faulty = q((1+g) x + n), healthy = q(x + n): the difference is g x, up to g n and rounding.
    assert np.all(np.abs(diff - g * base) <= g * (6 * sigma + res) + res)
    assert np.abs(diff).max() > 10 * (g * 6 * sigma + res)  # and the gain is what makes it
    if component != "acceleration":  # channels with a mean well away from zero
        assert f[component][m].mean() / h[component][m].mean() == pytest.approx(1 + g, rel=1e-3)


@pytest.mark.parametrize("component", SENSOR_COMPONENTS)
def test_sensor_stuck_holds_the_last_reading_before_onset(component):
    t, h, f = pair(f"sensor/{component}/stuck@{ONSET}")
    k = int(np.argmax(after(t)))
    held = h[component][k - 1]
    assert np.all(f[component][k:] == held)
    assert np.ptp(h[component][k:]) > 5 * RESOLUTION[component]  # the healthy reading moves on


@pytest.mark.parametrize("component", SENSOR_COMPONENTS)
def test_sensor_noise_raises_the_spread_by_its_size(component):
    spec = parse_fault(f"sensor/{component}/noise@{ONSET}")
    t, h, f = pair(spec.label())
    diff = (f[component] - h[component])[after(t)]
    assert diff.std() == pytest.approx(spec.size_si, rel=0.1)
    assert abs(diff.mean()) < 4 * spec.size_si / np.sqrt(diff.size)
    assert f[component][after(t)].std() > h[component][after(t)].std()


@pytest.mark.parametrize("component", SENSOR_COMPONENTS)
def test_sensor_dropout_reads_zero_on_its_share_of_samples(component):
    t, h, f = pair(f"sensor/{component}/dropout:30%@{ONSET}")
    m = after(t)
    hv, fv = h[component][m], f[component][m]
    dropped = fv != hv
    assert np.all(fv[dropped] == 0.0)  # a lost sample reads 0, a kept one is untouched
    live = hv != 0.0  # (an accelerometer at rest can read exactly 0 by itself)
    assert dropped[live].mean() == pytest.approx(0.30, abs=0.05)


def test_full_dropout_reads_zero_throughout():
    t, h, f = pair(f"sensor/position/dropout@{ONSET}")  # default size: 100 %
    assert np.all(f["position"][after(t)] == 0.0)


def test_ramped_fault_grows_linearly_to_its_size():
    t, h, f = pair("sensor/pressure_p/bias:30kPa@1+1.5")
    diff = f["pressure_p"] - h["pressure_p"]
    expected = 30e3 * np.clip((t - 1.0) / 1.5, 0.0, 1.0)
    assert np.all(np.abs(diff - expected) <= RESOLUTION["pressure_p"] * 1.000001)
    ramp = (t >= 1.0) & (t <= 2.5)
    assert np.polyfit(t[ramp], diff[ramp], 1)[0] == pytest.approx(20e3, rel=0.01)  # kPa/s


# --- sensor faults through the position loop (closed loop) ----------------------------------------

def test_position_bias_in_closed_loop_acts_through_the_controller():
    onset = 1.4  # in the first dwell, where the command is not saturated
    t, h, f = pair(f"sensor/position/bias:2mm@{onset}", "track")
    k = int(np.argmax(t >= onset))
    assert 0.5 < h["valve_cmd"][k] < 9.5 and 0.5 < f["valve_cmd"][k] < 9.5
    # u = u0 + Kp (r - x_m) - Kv v_m, v_m filtered: the step of the reading kicks the command.
    dt = 1 / RATE
    pole = np.exp(-2 * np.pi * VELOCITY_FILTER_HZ * dt)
    kick = -(KP_V_PER_M + KV_V_S_PER_M * (1 - pole) / dt) * 2e-3
    assert f["valve_cmd"][k] - h["valve_cmd"][k] == pytest.approx(kick, rel=1e-6)
    # The loop then brings the *reading* back onto the reference: the piston itself moves 2 mm
    # the other way, so after the transient the faulty reading tracks the healthy one closely.
    late = t > onset + 0.5
    assert np.abs(window_mean(t, f["position"] - h["position"], onset + 0.5, DURATION)) < 0.1e-3
    assert np.abs(f["position"] - h["position"])[late].max() < 1e-3
    for ch in ("pressure_p", "pressure_n", "acceleration"):
        assert not np.array_equal(h[ch], f[ch])


@pytest.mark.parametrize("component", ["pressure_p", "pressure_n", "acceleration", "supply_pressure"])
def test_other_sensor_faults_in_closed_loop_change_only_their_channel(component):
    t, h, f = pair(f"sensor/{component}/bias@{ONSET}", "track")
    for ch in CH:
        assert np.array_equal(h[ch], f[ch]) == (ch != component), ch


# --- plant faults ------------------------------------------------------------------------------

def test_valve_gain_loss_slows_the_piston_in_proportion():
    """Open loop the speed is flow-limited, and the flow is proportional to the edge area (eq. 1)."""
    t, h, f = pair("valve/valve/gain_loss:30%@1")
    healthy, faulty = travel(t, h["position"], 1.1, 1.9), travel(t, f["position"], 1.1, 1.9)
    assert healthy < -0.02  # retracting during the negative half of the square wave
    assert faulty / healthy == pytest.approx(0.7, abs=0.04)


@pytest.mark.parametrize(("shift", "direction"), [(0.5, -1), (-0.5, +1)])
def test_null_shift_moves_the_piston_against_the_shift_with_the_valve_at_null(shift, direction):
    """A positive null shift: the command at the old null now acts like a negative opening."""
    t, h, f = pair(f"valve/valve/null_shift:{shift}V@1", "sine", amplitude_v=0.0)
    assert np.all(h["valve_cmd"] == SEED_RIG.valve.null_V)
    healthy, faulty = travel(t, h["position"], 1.0, 3.0), travel(t, f["position"], 1.0, 3.0)
    assert abs(healthy) < 2e-3  # centred valve: the healthy piston barely creeps
    assert direction * faulty > 0.02
    # Opening 0.1 (0.5 V of a 5 V half range): about the speed a 0.5 V command gives.
    assert abs(faulty) / 2.0 == pytest.approx(0.5 / 0.6 * 0.039, rel=0.35)


def test_stuck_spool_keeps_the_opening_it_had_at_onset():
    t, h, f = pair("valve/valve/stuck@1")
    # At t = 1 s the square wave turns negative: the healthy piston reverses ...
    assert travel(t, h["position"], 1.1, 1.5) < -0.01
    # ... the stuck one carries on at the speed it had, the command no longer matters.
    speed_before = travel(t, f["position"], 0.5, 0.9) / 0.4
    speed_after = travel(t, f["position"], 1.1, 1.5) / 0.4
    assert speed_before > 0.02
    assert speed_after == pytest.approx(speed_before, rel=0.05)
    assert np.all(np.diff(f["position"][(t > 1.1) & (t < 3.0)]) > -5 * NOISE["position"])


def test_friction_increase_slows_the_piston_and_costs_force():
    t, h, f = pair("friction/cylinder/increase:100%@1")
    healthy, faulty = travel(t, h["position"], 1.1, 1.9), travel(t, f["position"], 1.1, 1.9)
    assert abs(faulty) < abs(healthy)
    # Steady motion, eq. (12) with x_ddot = 0: the pneumatic force equals the friction.
    model = ActuatorModel(SEED_RIG)
    for log, factor, dist in ((h, 1.0, healthy), (f, 2.0, faulty)):
        force = window_mean(t, model.piston_force(log["pressure_p"], log["pressure_n"]), 1.1, 1.9)
        assert force == pytest.approx(float(model.friction(dist / 0.8, factor)), rel=0.1)


def static_pressures(s: float, faults: PlantFaults = PlantFaults()):
    """Chamber pressures with the piston held still at spool opening s: the flow balance of eq. (1)."""
    model = ActuatorModel(SEED_RIG)
    lo, hi = model.p_atm * 1.00001, model.p_supply * 0.99999
    if faults.leak_internal_area_m2:
        guess = [hi * 0.99, lo * 1.2] if s > 0 else [lo * 1.2, hi * 0.99]
        return tuple(fsolve(lambda z: np.array(model.flows(z[0], z[1], s, faults)) * 1e6, guess, xtol=1e-12))
    pp = brentq(lambda p: model.flows(p, 2e5, s, faults)[0], lo, hi, xtol=1e-6)
    pn = brentq(lambda p: model.flows(2e5, p, s, faults)[1], lo, hi, xtol=1e-6)
    return pp, pn


@pytest.mark.parametrize("rate", [500.0, 1000.0])
@pytest.mark.parametrize(("hold", "s"), [(HOLD_EXTENDED, 0.4), (HOLD_RETRACTED, -0.4)])
def test_held_at_an_end_stop_the_chambers_settle_at_the_static_flow_balance(hold, s, rate):
    """Against a stop the piston does not move, so each chamber's pressure is where the valve's
    inflow and outflow balance, whatever the sample rate (no virtual motion into the stop)."""
    t, h, _ = run("square", rig="quiet", duration=4.0, rate=rate, **hold)
    stroke = QUIET_RIG.cylinder.stroke_m
    held = t > 3.0
    assert np.all(h["position"][held] == (stroke if s > 0 else 0.0))
    pp, pn = static_pressures(s)
    assert window_mean(t, h["pressure_p"], 3.0, 4.0) == pytest.approx(pp, abs=300)
    assert window_mean(t, h["pressure_n"], 3.0, 4.0) == pytest.approx(pn, abs=300)


@pytest.mark.parametrize(("fault", "hold", "s", "plant", "lowered", "unchanged"), [
    ("leakage/chamber_p/external@2", HOLD_EXTENDED, 0.4, PlantFaults(leak_p_area_m2=0.085e-6), "pressure_p", "pressure_n"),
    ("leakage/chamber_n/external@2", HOLD_RETRACTED, -0.4, PlantFaults(leak_n_area_m2=0.085e-6), "pressure_n", "pressure_p"),
])
def test_external_leak_lowers_its_own_chamber_at_an_end_stop(fault, hold, s, plant, lowered, unchanged):
    t, h, f = pair(fault, duration=4.0, **hold)
    drop = window_mean(t, h[lowered] - f[lowered], 3.0, 4.0)
    healthy_pp, healthy_pn = static_pressures(s)
    faulty_pp, faulty_pn = static_pressures(s, plant)
    expected = (healthy_pp - faulty_pp) if lowered == "pressure_p" else (healthy_pn - faulty_pn)
    assert drop > 1e3
    assert drop == pytest.approx(expected, rel=0.1)
    # The other chamber, sealed off by the piston against its stop, does not notice.
    assert abs(window_mean(t, h[unchanged] - f[unchanged], 3.0, 4.0)) < 100


@pytest.mark.parametrize("chamber", ["chamber_p", "chamber_n"])
def test_external_leak_lowers_its_chamber_pressure_while_moving(chamber):
    t, h, f = pair(f"leakage/{chamber}/external@1")
    ch = "pressure_p" if chamber == "chamber_p" else "pressure_n"
    assert window_mean(t, h[ch] - f[ch], 1.5, 3.0) > 5e3


@pytest.mark.parametrize(("hold", "s"), [(HOLD_EXTENDED, 0.4), (HOLD_RETRACTED, -0.4)])
def test_internal_leak_draws_the_two_pressures_together(hold, s):
    t, h, f = pair("leakage/piston_seal/internal@2", duration=4.0, **hold)
    dp_h = window_mean(t, h["pressure_p"] - h["pressure_n"], 3.0, 4.0)
    dp_f = window_mean(t, f["pressure_p"] - f["pressure_n"], 3.0, 4.0)
    assert abs(dp_f) < abs(dp_h) - 10e3
    assert np.sign(dp_f) == np.sign(dp_h) == np.sign(s)
    pp, pn = static_pressures(s, PlantFaults(leak_internal_area_m2=0.085e-6))
    assert dp_f == pytest.approx(pp - pn, rel=0.02)
    # The high chamber loses, the low one gains.
    high, low = ("pressure_p", "pressure_n") if s > 0 else ("pressure_n", "pressure_p")
    assert window_mean(t, f[high] - h[high], 3.0, 4.0) < -1e3
    assert window_mean(t, f[low] - h[low], 3.0, 4.0) > 10e3


def test_supply_pressure_drop_lowers_the_pressures_the_open_valve_reaches():
    drop = 100e3
    t, h, f = pair(f"supply/supply/pressure_drop:{drop / 1e3:g}kPa@2", duration=4.0, **HOLD_EXTENDED)
    # The supply channel reads the drop exactly (same noise, same rounding steps).
    d_supply = (h["supply_pressure"] - f["supply_pressure"])[t >= 2.0]
    assert np.all(np.abs(d_supply - drop) <= RESOLUTION["supply_pressure"] * 1.000001)
    assert np.array_equal(h["supply_pressure"][t < 2.0], f["supply_pressure"][t < 2.0])
    # Chamber p, open to the supply, follows it down (it sits close to the supply pressure).
    d_pp = window_mean(t, h["pressure_p"] - f["pressure_p"], 3.0, 4.0)
    assert d_pp == pytest.approx(drop, rel=0.05)
    # And in motion the pressures sink too.
    t, h, f = pair("supply/supply/pressure_drop@1")
    for ch in ("pressure_p", "pressure_n"):
        assert window_mean(t, h[ch] - f[ch], 1.5, 3.0) > 10e3


# --- physical bounds ---------------------------------------------------------------------------

def test_end_stops_hold_the_piston_inside_the_stroke():
    """Open loop at the full half range: the piston slams into both stops and is held there."""
    t, h, _ = run("square", rig="quiet", duration=4.0, amplitude_v=5.0, frequency_hz=0.5)
    x, stroke = h["position"], QUIET_RIG.cylinder.stroke_m
    assert x.min() == 0.0 and x.max() == stroke
    # Held against a stop (there before and after the sample), the accelerometer reads nothing.
    for end in (0.0, stroke):
        held = (x[1:-1] == end) & (x[:-2] == end) & (x[2:] == end)
        assert held.sum() > 100
        assert np.all(h["acceleration"][1:-1][held] == 0.0)


@pytest.mark.parametrize("rig_name", ["quiet", "seed"])
def test_long_closed_loop_run_stays_inside_the_stroke_and_the_pressure_range(rig_name):
    t, h, _ = run("track", rig=rig_name, duration=20.0, span=1.0, frequency_hz=1.0, seed=3)
    rig = RIGS[rig_name]
    stroke, sens = rig.cylinder.stroke_m, rig.sensors
    tol_x = 6 * sens.position_noise_m + sens.position_resolution_m
    tol_p = 6 * sens.pressure_noise_Pa + sens.pressure_resolution_Pa
    assert -tol_x <= h["position"].min() and h["position"].max() <= stroke + tol_x
    assert h["position"].min() < 0.005 and h["position"].max() > stroke - 0.005  # it went end to end
    for ch in ("pressure_p", "pressure_n"):
        assert rig.supply.atmosphere_Pa - 1.0 - tol_p < h[ch].min()
        assert h[ch].max() < rig.supply.supply_pressure_Pa + 1.0 + tol_p
    v = rig.valve
    assert v.command_min_V <= h["valve_cmd"].min() and h["valve_cmd"].max() <= v.command_max_V


def test_pressures_stay_between_atmosphere_and_supply_when_slamming_into_the_stops():
    t, h, _ = run("square", rig="quiet", duration=4.0, amplitude_v=5.0, frequency_hz=0.5)
    sup = QUIET_RIG.supply
    for ch in ("pressure_p", "pressure_n"):
        assert sup.atmosphere_Pa * (1 - 1e-6) < h[ch].min() and h[ch].max() < sup.supply_pressure_Pa * (1 + 1e-6)
    # Held open at full opening, a chamber reaches close to either end of the range.
    assert h["pressure_p"].max() > sup.supply_pressure_Pa - 5e3
    assert h["pressure_n"].min() < sup.atmosphere_Pa + 5e3


# --- platforms and ground truth ------------------------------------------------------------------

def test_platform_gives_six_actuators_and_the_fault_hits_axis_3_only():
    fault = "axis-3.sensor/pressure_n/bias:-30kPa@1"
    healthy, _ = _run("square", (), 0, 2.0, RATE, CH, "seed", 6, ())
    faulty, truth = _run("square", (fault,), 0, 2.0, RATE, CH, "seed", 6, ())
    names = [f"axis-{i}" for i in range(1, 7)]
    assert list(faulty.actuators) == names and truth["actuators"] == names
    for name in names:
        h, f = healthy.actuator(name), faulty.actuator(name)
        for ch in CH:
            same = np.array_equal(h[ch], f[ch])
            assert same == (name != "axis-3" or ch != "pressure_n"), (name, ch)
    d = (faulty.actuator("axis-3")["pressure_n"] - healthy.actuator("axis-3")["pressure_n"])[faulty.time_s >= 1.0]
    assert d.mean() == pytest.approx(-30e3, abs=60)
    assert [f["actuator"] for f in truth["faults"]] == ["axis-3"]
    # The legs are staggered in phase and have their own noise.
    a1, a2 = healthy.actuator("axis-1"), healthy.actuator("axis-2")
    assert not np.array_equal(a1["valve_cmd"], a2["valve_cmd"])
    assert not np.array_equal(a1["supply_pressure"], a2["supply_pressure"])


def test_a_fault_without_actuator_goes_to_the_first_leg():
    log, truth = _run("square", ("valve/valve/stuck@1",), 0, 2.0, RATE, CH, "seed", 6, ())
    assert [f["actuator"] for f in truth["faults"]] == ["axis-1"]


def test_ground_truth_lists_each_fault_with_actuator_onset_magnitude_and_unit():
    faults = ("leakage/chamber_p/external:0.9mm^2@1.5", "sensor/position/drift:0.2mm/s@0.5",
              "valve/valve/gain_loss:30%@1+1", "valve/valve/stuck@2")
    t, _, truth = run("square", faults)
    assert truth["schema"] == "pneudiag.truth/1"
    assert truth["healthy"] is False and truth["closed_loop"] is False
    assert truth["duration_s"] == pytest.approx(DURATION) and truth["sample_rate_Hz"] == RATE
    got = [(f["actuator"], f["class"], f["component"], f["kind"], f["onset_s"], f["ramp_s"], f["magnitude"], f["unit"])
           for f in truth["faults"]]
    assert got == [
        ("axis-1", "leakage", "chamber_p", "external", 1.5, 0.0, 0.9, "mm^2"),
        ("axis-1", "sensor", "position", "drift", 0.5, 0.0, 0.2, "mm/s"),
        ("axis-1", "valve", "valve", "gain_loss", 1.0, 1.0, 30.0, "%"),
        ("axis-1", "valve", "valve", "stuck", 2.0, 0.0, None, None),
    ]
    assert truth["faults"][0]["magnitude_si"] == pytest.approx(0.9e-6)
    _, _, healthy = run("track")
    assert healthy["healthy"] is True and healthy["faults"] == [] and healthy["closed_loop"] is True


def test_log_metadata_describes_the_run():
    log, _ = _run("square", (), 5, 1.0, RATE, CH, "seed", 1, ())
    md = log.metadata
    assert md["valve_null_V"] == "5" and md["sample_rate_Hz"] == "500" and md["seed"] == "5"
    assert md["actuator"] == "axis-1" and md["profile"] == "square"
    assert log.actuator().channels == list(CH)
