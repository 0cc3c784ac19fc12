"""Rig description files (pneudiag.rigfile): round trip, units, and errors that name key and file."""

from __future__ import annotations

import dataclasses
import tomllib

import pytest

from pneudiag.errors import EXIT_USAGE, RigError
from pneudiag.model.params import Cylinder, Load, Rig, Sensors, Supply, Valve
from pneudiag.rigfile import (GAIN_KEY, dump_rig, load_rig, rig_from_dict, rig_to_dict, save_rig, valve_gain_at_null,
                              with_valve_gain)


def write(tmp_path, text: str, name: str = "rig.toml"):
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def test_defaults_load_without_a_file():
    assert load_rig(None) == Rig()


def test_round_trip_of_the_default_rig(tmp_path):
    path = tmp_path / "seed.toml"
    save_rig(Rig(), path)
    assert load_rig(path) == Rig()


def test_round_trip_of_a_changed_rig_with_calibration(tmp_path):
    rig = Rig(
        name="H1", description="test bench, 32 mm bore",
        cylinder=Cylinder(bore_diameter_m=0.032, rod_diameter_m=0.012, stroke_m=0.3, through_rod=True,
                          dead_volume_p_m3=2.1e-5, dead_volume_n_m3=0.0),
        load=Load(moving_mass_kg=3.25, viscous_friction_N_s_per_m=12.5, coulomb_friction_N=0.0),
        valve=Valve(null_V=4.93, max_orifice_area_m2=2.2e-6, null_leak_area_m2=0.0, critical_pressure_ratio=0.31),
        supply=Supply(supply_pressure_Pa=6.5e5, temperature_K=301.0),
        sensors=Sensors(position_noise_m=1e-5, pressure_resolution_Pa=0.0),
        calibration={"thresholds": {"pressure_p": 1234.5, "position": 3e-4}, "mtbfa_h": 100},
    )
    path = tmp_path / "h1.toml"
    save_rig(rig, path)
    loaded = load_rig(path)
    assert loaded == rig
    assert loaded.cylinder.through_rod is True
    # And the file is SI with the unit in every physical key.
    data = tomllib.loads(path.read_text())
    assert data["cylinder"]["bore_diameter_m"] == 0.032
    assert set(data) >= {"name", "description", "cylinder", "load", "valve", "supply", "sensors", "calibration"}


def test_dump_states_the_valve_gain_it_implies():
    text = dump_rig(Rig())
    k = valve_gain_at_null(Rig())
    assert f"{k:.4g} kg/s/V" in text
    assert GAIN_KEY in text


def test_alternative_unit_suffixes_convert_to_si(tmp_path):
    path = write(tmp_path, """
name = "mm-rig"
[cylinder]
bore_diameter_mm = 38.1
rod_diameter_cm = 1.11
stroke_mm = 203.2
dead_volume_p_cm3 = 11
dead_volume_n_mm3 = 12000
[load]
moving_mass_g = 1500
coulomb_friction_kN = 0.008
[valve]
spool_time_constant_ms = 3
max_orifice_area_mm2 = 1.7
null_leak_area_mm2 = 0.017
[supply]
supply_pressure_bar = 7.01325
atmosphere_kPa = 101.325
[sensors]
position_noise_um = 20
pressure_noise_Pa = 500
""")
    rig = load_rig(path)
    default = Rig()
    approx = lambda a, b: a == pytest.approx(b, rel=1e-12)  # noqa: E731
    for section in ("cylinder", "load", "valve", "supply", "sensors"):
        got, want = getattr(rig, section), getattr(default, section)
        for f in dataclasses.fields(got):
            assert approx(getattr(got, f.name), getattr(want, f.name)), (section, f.name)
    assert rig.name == "mm-rig"


def test_a_quantity_given_in_two_units_is_an_error(tmp_path):
    path = write(tmp_path, "[cylinder]\nbore_diameter_m = 0.04\nbore_diameter_mm = 40\n")
    with pytest.raises(RigError, match="given twice") as exc:
        load_rig(path)
    assert exc.value.key == "cylinder.bore_diameter_mm"


def test_name_defaults_to_the_file_stem(tmp_path):
    assert load_rig(write(tmp_path, "[load]\nmoving_mass_kg = 2.0\n", "bench7.toml")).name == "bench7"


@pytest.mark.parametrize(("text", "key", "words"), [
    ("[cylinder]\ncolour_m = 1.0\n", "cylinder.colour_m", "unknown key"),
    ("[cylindre]\nbore_diameter_m = 0.04\n", "cylindre", "unknown key"),
    ("[cylinder]\nbore = 0.04\n", "cylinder.bore", "missing unit"),
    ("[cylinder]\nstroke = 0.2\n", "cylinder.stroke", "missing unit"),
    ("[load]\nmoving_mass_kg = -1.5\n", "load.moving_mass_kg", "must be > 0"),
    ("[load]\nviscous_friction_N_s_per_m = -3\n", "load.viscous_friction_N_s_per_m", "must be >= 0"),
    ("[supply]\nsupply_pressure_Pa = 90000\n", "supply.supply_pressure_Pa", "above atmosphere"),
    ("[cylinder]\nbore_diameter_m = 0.04\nrod_diameter_m = 0.05\n", "cylinder.rod_diameter_m", "thinner than the bore"),
    ("[valve]\nnull_V = 12\n", "valve.null_V", "inside the command range"),
    ("[valve]\nnull_V = 0\n", "valve.null_V", "inside the command range"),
    ("[valve]\ncritical_pressure_ratio = 1.2\n", "valve.critical_pressure_ratio", "between 0 and 1"),
    ("[valve]\nnull_leak_area_m2 = 2e-6\n", "valve.null_leak_area_m2", "smaller than the full opening"),
    ('[cylinder]\nbore_diameter_m = "wide"\n', "cylinder.bore_diameter_m", "finite number"),
    ("[cylinder]\nbore_diameter_m = true\n", "cylinder.bore_diameter_m", "finite number"),
    ("[cylinder]\nthrough_rod = 1\n", "cylinder.through_rod", "true or false"),
    ("[cylinder]\nstroke_m = nan\n", "cylinder.stroke_m", "finite number"),
    ("cylinder = 5\n", "cylinder", "must be a table"),
    ("name = 5\n", "name", "must be a string"),
    ("calibration = 3\n", "calibration", "must be a table"),
    (f"[valve]\n{GAIN_KEY} = -1e-4\n", f"valve.{GAIN_KEY}", "must be > 0"),
    ("[cylinder]\npolytropic_index = 1.6\n", "cylinder.polytropic_index", "between 1.0 (isothermal) and 1.4"),
    ("[cylinder]\npolytropic_index = 0.9\n", "cylinder.polytropic_index", "between 1.0 (isothermal) and 1.4"),
    ("[load]\nload_force = -20\n", "load.load_force", "missing unit"),
    ("[load]\nstribeck_friction_N = -1\n", "load.stribeck_friction_N", "must be >= 0"),
    ("[load]\nstribeck_velocity_m_per_s = 0\n", "load.stribeck_velocity_m_per_s", "must be > 0"),
    ("[valve]\nsonic_conductance_m3_per_s_Pa = -1e-9\n", "valve.sonic_conductance_m3_per_s_Pa", "must be > 0"),
    ("[valve]\nsonic_conductance_m3_per_s_Pa = 5e-9\nmax_orifice_area_m2 = 2e-6\n",
     "valve.sonic_conductance_m3_per_s_Pa", "not both"),
    ("fit = 1\n", "fit", "must be a table"),
    ("[valve]\nlap = 0.5\n", "valve.lap", "strictly between -0.5 and 0.5"),
    ("[valve]\nlap = -0.7\n", "valve.lap", "strictly between -0.5 and 0.5"),
    ('[valve]\nlap = "3 %"\n', "valve.lap", "finite number"),
    ("[valve]\nflow_exponent = 0.9\n", "valve.flow_exponent", "between 1.0 (linear) and 3.0"),
    ("[valve]\nflow_exponent = 3.5\n", "valve.flow_exponent", "between 1.0 (linear) and 3.0"),
])
def test_errors_name_the_key_and_the_file(tmp_path, text, key, words):
    path = write(tmp_path, text)
    with pytest.raises(RigError) as exc:
        load_rig(path)
    err = exc.value
    assert err.key == key
    assert err.path == str(path)
    message = str(err)
    assert str(path) in message and key in message and words in message
    assert err.exit_code == EXIT_USAGE


def test_invalid_toml_names_the_file(tmp_path):
    path = write(tmp_path, "[cylinder\nbore_diameter_m = = 0.04\n")
    with pytest.raises(RigError, match="not valid TOML") as exc:
        load_rig(path)
    assert exc.value.path == str(path) and str(path) in str(exc.value)


def test_missing_file_is_a_rig_error(tmp_path):
    path = tmp_path / "nope.toml"
    with pytest.raises(RigError, match="no such file") as exc:
        load_rig(path)
    assert exc.value.path == str(path)


def test_a_value_in_another_unit_is_checked_after_conversion(tmp_path):
    with pytest.raises(RigError, match="must be > 0") as exc:
        load_rig(write(tmp_path, "[load]\nmoving_mass_g = -5\n"))
    assert exc.value.key.startswith("load.moving_mass")


def test_datasheet_valve_gain_rescales_the_orifice(tmp_path):
    default_k = valve_gain_at_null(Rig())
    target = 2.5 * default_k
    rig = load_rig(write(tmp_path, f"[valve]\n{GAIN_KEY} = {target!r}\n"))
    assert valve_gain_at_null(rig) == pytest.approx(target, rel=1e-9)
    # K is linear in the metering area (eq. 1), so the area scales by the same factor.
    assert rig.valve.max_orifice_area_m2 == pytest.approx(2.5 * Rig().valve.max_orifice_area_m2, rel=1e-9)
    assert rig.valve.null_leak_area_m2 == Rig().valve.null_leak_area_m2  # the underlap stays
    # Written back, the rig stores the area (SI), and loads the same.
    path = tmp_path / "back.toml"
    save_rig(rig, path)
    assert load_rig(path) == rig


def test_with_valve_gain_in_code_matches_the_file_key():
    rig = with_valve_gain(Rig(), 3e-4)
    assert valve_gain_at_null(rig) == pytest.approx(3e-4, rel=1e-9)
    assert rig_from_dict({"valve": {GAIN_KEY: 3e-4}}).valve == rig.valve


def test_rig_to_dict_is_si_and_complete():
    d = rig_to_dict(Rig())
    assert d["supply"]["supply_pressure_Pa"] == 701_325.0
    assert d["cylinder"]["through_rod"] is False
    assert "calibration" not in d  # empty calibration is left out
    assert rig_from_dict(d) == dataclasses.replace(Rig(), name="seed")


def test_real_rig_keys_with_units_and_the_sonic_conductance(tmp_path):
    from pneudiag.rigfile import area_from_sonic_conductance, sonic_conductance

    path = write(tmp_path, "[cylinder]\npolytropic_index = 1.2\n[load]\nload_force_kN = -0.0245\n"
                           "load_force_slope_N_per_mm = -0.06\nstribeck_friction_N = 4\n"
                           "stribeck_velocity_mm_per_s = 20\ncoulomb_pressure_slope_N_per_bar = 0.6\n"
                           "[valve]\ncritical_pressure_ratio = 0.3\n"
                           "sonic_conductance_m3_per_s_Pa = 5e-9\n")
    rig = load_rig(path)
    assert rig.cylinder.polytropic_index == 1.2
    assert rig.load.load_force_N == pytest.approx(-24.5) and rig.load.load_force_slope_N_per_m == pytest.approx(-60.0)
    assert rig.load.stribeck_friction_N == 4.0 and rig.load.stribeck_velocity_m_per_s == pytest.approx(0.02)
    assert rig.load.coulomb_pressure_slope_N_per_Pa == pytest.approx(6e-6)
    # ISO 6358: choked flow C rho_0 P_u sqrt(T_0/T) = eq. (1)'s A P_u lambda2 / sqrt(R T).
    area = rig.valve.max_orifice_area_m2
    assert area == pytest.approx(area_from_sonic_conductance(5e-9)) and sonic_conductance(area) == pytest.approx(5e-9)
    from pneudiag.model.valve import LAMBDA2, orifice_flow
    T = 300.0
    choked = float(orifice_flow(area, 6e5, 1e5, T, 0.3))
    assert choked == pytest.approx(5e-9 * 1.185 * 6e5 * (293.15 / T) ** 0.5, rel=1e-9)
    assert LAMBDA2 > 0
    # Written back in SI, with the conductance it implies in the header, and read back equal.
    out = tmp_path / "back.toml"
    save_rig(rig, out)
    assert "0.5 l/(s bar)" in out.read_text(encoding="utf-8")
    assert rig_to_dict(load_rig(out)) == rig_to_dict(rig)


def test_new_keys_default_to_the_old_model():
    rig = Rig()
    assert rig.cylinder.polytropic_index == 1.4
    assert rig.load.load_force_N == 0.0 and rig.load.load_force_slope_N_per_m == 0.0
    assert rig.load.stribeck_friction_N == 0.0 and rig.load.coulomb_pressure_slope_N_per_Pa == 0.0


def test_a_plus_minus_10_volt_valve_is_a_valid_rig(tmp_path):
    from pneudiag.rigfile import load_rig

    p = tmp_path / "pm10.toml"
    p.write_text("[valve]\nnull_V = 0.0\ncommand_min_V = -10.0\ncommand_max_V = 10.0\n")
    v = load_rig(p).valve
    assert (v.command_min_V, v.null_V, v.command_max_V) == (-10.0, 0.0, 10.0) and v.half_range_V == 10.0


def test_the_valve_edges_lap_and_exponent_round_trip_and_default_to_the_linear_edge(tmp_path):
    assert (Rig().valve.lap, Rig().valve.flow_exponent) == (0.0, 1.0)
    # A rig file written before the keys existed loads with the defaults.
    old = write(tmp_path, "[valve]\nnull_V = 5.1\nmax_orifice_area_m2 = 2e-6\n", "old.toml")
    v = load_rig(old).valve
    assert (v.lap, v.flow_exponent, v.null_V) == (0.0, 1.0, 5.1)
    rig = Rig().with_(valve=dataclasses.replace(Rig().valve, lap=-0.025, flow_exponent=1.35))
    path = tmp_path / "lapped.toml"
    save_rig(rig, path)
    text = path.read_text(encoding="utf-8")
    assert "lap = -0.025" in text and "flow_exponent = 1.35" in text
    assert load_rig(path) == rig
    # A datasheet K sets the full opening of the linear edge, whatever the lap: the same area
    # for a 2 % underlap as for a 1e-6 overlap, whose own slope at the null is zero.
    areas = [load_rig(write(tmp_path, f"[valve]\nlap = {lap}\nflow_exponent = 1.2\n{GAIN_KEY} = 2e-4\n", "k.toml"))
             .valve.max_orifice_area_m2 for lap in (-0.02, 1e-6, 0.0)]
    assert areas[0] == areas[1] == areas[2]
    assert valve_gain_at_null(load_rig(write(tmp_path, f"[valve]\nlap = 0.03\n{GAIN_KEY} = 2e-4\n", "k.toml"))) == \
        pytest.approx(2e-4, rel=1e-9)


def test_a_bad_lap_is_one_line_naming_the_file_and_key(tmp_path):
    path = write(tmp_path, "[valve]\nlap = 0.6\n")
    with pytest.raises(RigError) as exc:
        load_rig(path)
    assert "\n" not in str(exc.value) and str(exc.value).startswith(f"{path}: valve.lap: ")
