"""Reading and writing rig descriptions (TOML).

Every physical field carries its unit in its name (``bore_diameter_m``). A field may also
be given in another unit of the same quantity (``bore_diameter_mm = 38.1``); it is
converted to SI on reading and written back in SI. Problems name the key and the file:
an unknown key, a key without a unit, a value of the wrong type, a physically impossible
value (negative mass, supply below atmosphere, ...).
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from pathlib import Path

import tomli_w

from . import atomic
from .errors import RigError
from .model.actuator import ActuatorModel
from .model.linear import OperatingPoint, linearise
from .model.params import GAMMA_AIR, R_AIR_J_PER_KG_K, SECTIONS, Cylinder, Load, Rig, Sensors, Supply, Valve
from .model.valve import LAMBDA2

_SECTION_TYPES = {"cylinder": Cylinder, "load": Load, "valve": Valve, "supply": Supply, "sensors": Sensors}

# Unit suffixes a field may be written in: suffix -> (SI suffix, factor to SI).
_ALT_UNITS: dict[str, tuple[str, float]] = {
    "mm": ("m", 1e-3),
    "cm": ("m", 1e-2),
    "g": ("kg", 1e-3),
    "ms": ("s", 1e-3),
    "kPa": ("Pa", 1e3),
    "bar": ("Pa", 1e5),
    "MPa": ("Pa", 1e6),
    "mm2": ("m2", 1e-6),
    "cm3": ("m3", 1e-6),
    "mm3": ("m3", 1e-9),
    "l": ("m3", 1e-3),
    "um": ("m", 1e-6),
    "kN": ("N", 1e3),
    "mm_per_s": ("m_per_s", 1e-3),
    "N_per_mm": ("N_per_m", 1e3),
    "N_per_bar": ("N_per_Pa", 1e-5),
}
_UNITLESS = {"through_rod", "critical_pressure_ratio", "polytropic_index", "hold_polytropic_index", "lap", "flow_exponent"}
# The valve edges' characteristic (model.valve.edge_opening): the lap, a fraction of the half-stroke
# (negative: underlap), and the flow exponent k of e^k. Beyond these limits a spool valve is not
# proportional any more (a dead band of half the stroke) or the law is not the valve's.
LAP_RANGE = (-0.5, 0.5)  # open interval
FLOW_EXPONENT_RANGE = (1.0, 3.0)  # closed
# Optional in [valve]: K of eq. (15) from a datasheet; sets max_orifice_area_m2 (see with_valve_gain).
GAIN_KEY = "gain_kg_per_s_per_V"
# Optional in [valve]: ISO 6358 sonic conductance C of one fully open metering edge; sets
# max_orifice_area_m2 (see with_sonic_conductance). With critical_pressure_ratio (b) it is the
# form valve datasheets give.
CONDUCTANCE_KEY = "sonic_conductance_m3_per_s_Pa"
# ISO 6358 reference conditions: rho_0 = 1.185 kg/m^3 at T_0 = 293.15 K (ANR air).
ISO_RHO0_KG_PER_M3 = 1.185
ISO_T0_K = 293.15
SIGNED = {"null_V", "command_min_V", "command_max_V", "load_force_N", "load_force_slope_N_per_m"}  # a +-10 V valve

# Physical limits: field -> (predicate, what it must be).
_POSITIVE = "must be > 0"
_NON_NEGATIVE = "must be >= 0"


def _check_value(section: str, name: str, value, path: str) -> None:
    key = f"{section}.{name}"
    if name == "through_rod":
        if not isinstance(value, bool):
            raise RigError(path, key, f"must be true or false, not {value!r}")
        return
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise RigError(path, key, f"must be a finite number, not {value!r}")
    non_negative = {"dead_volume_p_m3", "dead_volume_n_m3", "viscous_friction_N_s_per_m", "coulomb_friction_N",
                    "null_leak_area_m2", "rod_diameter_m", "position_noise_m", "pressure_noise_Pa",
                    "acceleration_noise_m_per_s2", "position_resolution_m", "pressure_resolution_Pa",
                    "acceleration_resolution_m_per_s2", "acceleration_lag_s", "stribeck_friction_N",
                    "coulomb_pressure_slope_N_per_Pa"}
    if name in SIGNED:
        return
    if name == "lap":
        if not LAP_RANGE[0] < value < LAP_RANGE[1]:
            raise RigError(path, key, f"must lie strictly between {LAP_RANGE[0]} and {LAP_RANGE[1]} (a fraction of the "
                                      f"half-stroke; negative for an underlap), not {value}")
        return
    if name == "flow_exponent":
        if not FLOW_EXPONENT_RANGE[0] <= value <= FLOW_EXPONENT_RANGE[1]:
            raise RigError(path, key, f"must lie between {FLOW_EXPONENT_RANGE[0]} (linear) and {FLOW_EXPONENT_RANGE[1]}, not {value}")
        return
    if name == "critical_pressure_ratio":
        if not 0.0 < value < 1.0:
            raise RigError(path, key, f"must lie between 0 and 1, not {value}")
        return
    if name in ("polytropic_index", "hold_polytropic_index"):
        if not 1.0 <= value <= GAMMA_AIR:  # isothermal .. adiabatic
            raise RigError(path, key, f"must lie between 1.0 (isothermal) and {GAMMA_AIR} (adiabatic), not {value}")
        return
    if name in non_negative:
        if value < 0:
            raise RigError(path, key, f"{_NON_NEGATIVE}, not {value}")
    elif value <= 0:
        raise RigError(path, key, f"{_POSITIVE}, not {value}")


def _check_rig(rig: Rig, path: str) -> None:
    """Constraints across fields."""
    c, v, s = rig.cylinder, rig.valve, rig.supply
    if c.rod_diameter_m >= c.bore_diameter_m:
        raise RigError(path, "cylinder.rod_diameter_m", f"rod ({c.rod_diameter_m} m) must be thinner than the bore ({c.bore_diameter_m} m)")
    if s.supply_pressure_Pa <= s.atmosphere_Pa:
        raise RigError(path, "supply.supply_pressure_Pa",
                       f"supply ({s.supply_pressure_Pa:.0f} Pa) must be above atmosphere ({s.atmosphere_Pa:.0f} Pa); pressures are absolute")
    if not v.command_min_V < v.null_V < v.command_max_V:
        raise RigError(path, "valve.null_V", f"the null ({v.null_V} V) must lie inside the command range {v.command_min_V}..{v.command_max_V} V")
    if v.null_leak_area_m2 >= v.max_orifice_area_m2:
        raise RigError(path, "valve.null_leak_area_m2", "the underlap leak must be smaller than the full opening")


def _field_map(cls) -> dict[str, dataclasses.Field]:
    return {f.name: f for f in dataclasses.fields(cls)}


def _resolve_key(section: str, key: str, fields: dict, path: str) -> tuple[str, float]:
    """The SI field a key names, and the factor to SI. Raises RigError for unknown or unit-less keys."""
    if key in fields:
        return key, 1.0
    # Longest suffix first: "N_per_mm" must not be read as "N_per_m" in millimetres ("mm").
    for suffix, (si, factor) in sorted(_ALT_UNITS.items(), key=lambda kv: -len(kv[0])):
        if key.endswith("_" + suffix):
            candidate = key[: -len(suffix)] + si
            if candidate in fields:
                return candidate, factor
    for name in fields:  # a field written without its unit
        if name not in _UNITLESS and (name.rsplit("_", 1)[0] == key or name.startswith(key + "_")):
            raise RigError(path, f"{section}.{key}", f"missing unit: write it as '{name}' (SI) or with another unit suffix")
    known = ", ".join(fields)
    raise RigError(path, f"{section}.{key}", f"unknown key; [{section}] takes: {known}")


def rig_from_dict(data: dict, path: str = "<rig>") -> Rig:
    top_known = {"name", "description", "calibration", "fit", *SECTIONS}
    for key in data:
        if key not in top_known:
            raise RigError(path, key, f"unknown key; a rig file has: {', '.join(sorted(top_known))}")
    sections = {}
    valve_gain = None
    for section in SECTIONS:
        table = data.get(section, {})
        if not isinstance(table, dict):
            raise RigError(path, section, "must be a table ([" + section + "])")
        if section == "valve" and GAIN_KEY in table:
            table = dict(table)
            valve_gain = table.pop(GAIN_KEY)
            _check_value(section, GAIN_KEY, valve_gain, path)
        if section == "valve" and CONDUCTANCE_KEY in table:
            table = dict(table)
            if valve_gain is not None:
                raise RigError(path, f"valve.{CONDUCTANCE_KEY}", f"give either {GAIN_KEY} or {CONDUCTANCE_KEY}, not both")
            conductance = table.pop(CONDUCTANCE_KEY)
            _check_value(section, CONDUCTANCE_KEY, conductance, path)
            if "max_orifice_area_m2" in table:
                raise RigError(path, f"valve.{CONDUCTANCE_KEY}", "give either max_orifice_area_m2 or the sonic conductance, not both")
            table["max_orifice_area_m2"] = area_from_sonic_conductance(float(conductance))
        cls = _SECTION_TYPES[section]
        fields = _field_map(cls)
        values = {}
        for key, value in table.items():
            name, factor = _resolve_key(section, key, fields, path)
            if name in values:
                raise RigError(path, f"{section}.{key}", f"'{name}' is given twice (in two units)")
            if factor != 1.0 and isinstance(value, (int, float)) and not isinstance(value, bool):
                value = float(value) * factor
            _check_value(section, name, value, path)
            values[name] = float(value) if name != "through_rod" else value
        sections[section] = cls(**values)
    for key in ("name", "description"):
        if key in data and not isinstance(data[key], str):
            raise RigError(path, key, "must be a string")
    calibration = data.get("calibration", {})
    if not isinstance(calibration, dict):
        raise RigError(path, "calibration", "must be a table ([calibration])")
    if calibration:
        from .engine.calibration import Calibration

        try:
            Calibration.from_dict(calibration)
        except (KeyError, TypeError, ValueError) as exc:
            raise RigError(path, "calibration", f"unusable: {exc} (run `pneudiag fit` again)") from None
    fit = data.get("fit", {})
    if not isinstance(fit, dict):
        raise RigError(path, "fit", "must be a table ([fit])")
    rig = Rig(name=data.get("name", Path(path).stem), description=data.get("description", ""),
              calibration=calibration, fit=fit, **sections)
    if valve_gain is not None:
        rig = with_valve_gain(rig, float(valve_gain))
    _check_rig(rig, path)
    return rig


def area_from_sonic_conductance(c_m3_per_s_pa: float) -> float:
    """Effective area of eq. (1) with the same choked flow as ISO 6358's C:
    C rho_0 P_u sqrt(T_0 / T) = A P_u / sqrt(R T) lambda2  =>  A = C rho_0 sqrt(R T_0) / lambda2
    (the temperature cancels)."""
    return c_m3_per_s_pa * ISO_RHO0_KG_PER_M3 * math.sqrt(R_AIR_J_PER_KG_K * ISO_T0_K) / LAMBDA2


def sonic_conductance(area_m2: float) -> float:
    """ISO 6358 C (m^3/(s Pa)) of an effective area, the inverse of area_from_sonic_conductance."""
    return area_m2 * LAMBDA2 / (ISO_RHO0_KG_PER_M3 * math.sqrt(R_AIR_J_PER_KG_K * ISO_T0_K))


def with_valve_gain(rig: Rig, gain_kg_per_s_per_v: float) -> Rig:
    """The rig with its valve scaled so that K of eq. (15) at the null is ``gain``.

    K is linear in the metering edges' area (eq. 1), so a datasheet K fixes the area.
    """
    area = rig.valve.max_orifice_area_m2 * gain_kg_per_s_per_v / valve_gain_at_null(rig)
    return rig.with_(valve=dataclasses.replace(rig.valve, max_orifice_area_m2=area))


def valve_gain_at_null(rig: Rig) -> float:
    """K of eq. (15) (kg/s/V): d m_dot_p / d u at the null, chamber p at its centred-valve pressure,
    of the linear edge with the rig's full opening (lap 0, flow exponent 1).

    A datasheet's K is that nominal gain, and the lap and exponent only bend the flow about it:
    the lapped edge's own slope at the null jumps from 0 (any overlap) to twice the linear
    edge's (any underlap), so it would make K, and an area scaled from it, jump with a lap of 1e-6."""
    rig = rig.with_(valve=dataclasses.replace(rig.valve, lap=0.0, flow_exponent=1.0))
    model = ActuatorModel(rig)
    pp, pn = model.equilibrium_pressures()
    return linearise(model, OperatingPoint(pp, pn, rig.cylinder.stroke_m / 2)).valve_gain_p


def load_rig(path: str | Path | None) -> Rig:
    """The rig in ``path``, or the built-in seed rig when ``path`` is None."""
    if path is None:
        return Rig()
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise RigError(str(path), None, "no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise RigError(str(path), None, f"cannot read: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise RigError(str(path), None, f"not valid TOML: {exc}") from None
    return rig_from_dict(data, str(path))


def rig_to_dict(rig: Rig) -> dict:
    out: dict = {"name": rig.name, "description": rig.description}
    for section in SECTIONS:
        out[section] = dataclasses.asdict(getattr(rig, section))
    if rig.calibration:
        out["calibration"] = rig.calibration
    if rig.fit:
        out["fit"] = rig.fit
    return out


def dump_rig(rig: Rig) -> str:
    header = (
        "# pneudiag rig description. SI units; the unit is the last part of each key.\n"
        f"# Valve gain K of eq. (15) at the null (of the linear edge): {valve_gain_at_null(rig):.4g} kg/s/V "
        f"(set [valve] {GAIN_KEY} to scale max_orifice_area_m2 to a datasheet K).\n"
        f"# ISO 6358 sonic conductance of a fully open edge: {sonic_conductance(rig.valve.max_orifice_area_m2):.4g} "
        f"m^3/(s Pa) = {sonic_conductance(rig.valve.max_orifice_area_m2) * 1e8:.4g} l/(s bar), "
        f"b = {rig.valve.critical_pressure_ratio:.3g} ([valve] {CONDUCTANCE_KEY} sets the area from C).\n"
    )
    return header + fit_comments(rig.fit) + tomli_w.dumps(rig_to_dict(rig))


def fit_comments(fit: dict) -> str:
    """Comment lines that say, per model equation, how much of the healthy logs the fitted
    model explains and where it fits worst (from the [fit] table `pneudiag fit` writes)."""
    lines = []
    for name, eq in (fit.get("equations") or {}).items():
        if not isinstance(eq, dict) or "R2" not in eq:
            continue
        lines.append(f"# fit: {eq.get('equation', name)} explains {eq.get('VAF_percent', float('nan')):.1f} % of "
                     f"its variance (R^2 {eq['R2']:.4f}, rms {eq.get('rms', float('nan')):.3g} {eq.get('unit', '')}, "
                     f"{eq.get('samples', 0)} samples)")
        for w in eq.get("worst_regions", [])[:3]:
            lo, hi = w.get("range", [float("nan")] * 2)
            lines.append(f"#   worst where {w.get('feature')} in {lo:.3g}..{hi:.3g} {w.get('unit', '')}: rms "
                         f"{w.get('rms', float('nan')):.3g} ({w.get('rms_ratio', float('nan')):.2f} x overall)")
    return "".join(line + "\n" for line in lines)


def save_rig(rig: Rig, path: str | Path) -> None:
    atomic.write_text(path, dump_rig(rig))
