"""Rig parameters, SI throughout, the unit in every field name.

Defaults describe the seed paper's rig (Grewal, Dixon, Pearson): a Bimba double-acting
cylinder driven by a Festo MPYE 5/3 proportional valve at 6 bar. The paper gives no
numbers, so each default is a datasheet-typical value for that hardware and says where
it comes from. ``pneudiag fit`` replaces what a user's rig does not match.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

R_AIR_J_PER_KG_K = 287.05  # specific gas constant of dry air
GAMMA_AIR = 1.4  # ratio of specific heats (paper, after eq. 2)


@dataclass(frozen=True)
class Cylinder:
    # Bimba Original Line, 1-1/2 in bore (38.1 mm), 7/16 in rod (11.1 mm), 8 in stroke.
    bore_diameter_m: float = 0.0381
    rod_diameter_m: float = 0.0111
    stroke_m: float = 0.2032
    # Rod on both sides (equal areas, the paper's symmetric case).
    through_rod: bool = False
    # Cylinder end-cap volume (~5 cm^3, Bimba drawing) plus 0.5 m of 4 mm bore tubing (~6.3 cm^3).
    dead_volume_p_m3: float = 1.1e-5
    dead_volume_n_m3: float = 1.2e-5
    # Polytropic exponent n of the chamber air in the pressure dynamics, eq. (10)-(11) with n
    # for gamma: 1.4 (adiabatic, the paper's) for fast strokes, towards 1.0 (isothermal) when
    # the walls exchange heat within a stroke (slow motion, small chambers, long holds).
    polytropic_index: float = GAMMA_AIR
    # ... and during a pressure hold (a leak test): the chamber's thermal time constant (2-5 s for
    # ~100 cm^3 at 7 bar, engine.leaktest) is far shorter than a hold of tens of seconds, so the
    # held air sits at wall temperature: isothermal, 1.0.
    hold_polytropic_index: float = 1.0

    @property
    def area_p_m2(self) -> float:
        """Piston area on the cap side (chamber p); the annulus if the rod runs through."""
        bore = math.pi / 4 * self.bore_diameter_m**2
        return bore - self.rod_area_m2 if self.through_rod else bore

    @property
    def rod_area_m2(self) -> float:
        return math.pi / 4 * self.rod_diameter_m**2

    @property
    def area_n_m2(self) -> float:
        """Annulus area on the rod side (chamber n): A_n = A_p - A_rod for a single rod."""
        return math.pi / 4 * self.bore_diameter_m**2 - self.rod_area_m2


@dataclass(frozen=True)
class Load:
    # Piston, rod and the share of the platform carried by one leg (assumed; fit identifies it).
    moving_mass_kg: float = 1.5
    # Seal friction of a 38 mm bore cylinder: typical catalogue magnitudes (fit identifies them).
    viscous_friction_N_s_per_m: float = 40.0
    coulomb_friction_N: float = 8.0
    # Velocity over which Coulomb friction changes sign (a smooth tanh, for the integrator).
    coulomb_smoothing_m_per_s: float = 0.005
    # Stribeck friction: breakaway force above Coulomb, decaying as exp(-(v / v_s)^2) with
    # the speed (0: off, the plain Coulomb + viscous law).
    stribeck_friction_N: float = 0.0
    stribeck_velocity_m_per_s: float = 0.01
    # Coulomb friction's growth with the chambers' gauge pressures, per Pa of
    # (P_p - P_atm) + (P_n - P_atm): pressure presses the seals' lips (realdata friction_zillen:
    # ~0.6 N/bar on a 25 mm O-ring seal; tests/test_friction_realdata.py). 0: off.
    coulomb_pressure_slope_N_per_Pa: float = 0.0
    # External load on the rod, positive in the extending direction, at x = 0 (retracted):
    # a payload's weight on a vertical axis is -m g (m g sin(angle) inclined). Plus a part
    # linear in the position (a spring pulling back: a negative slope).
    load_force_N: float = 0.0
    load_force_slope_N_per_m: float = 0.0


@dataclass(frozen=True)
class Valve:
    # Festo MPYE-5-M5-010-B: command 0-10 V, spool centred at 5 V.
    null_V: float = 5.0
    command_min_V: float = 0.0
    command_max_V: float = 10.0
    # Nominal flow 100 l/min (ANR) at 6 bar, 1 bar drop => effective area ~1.7 mm^2 by eq. (1).
    max_orifice_area_m2: float = 1.7e-6
    # Underlap leakage of each metering edge at the null (MPYE datasheet: leakage ~ 1 % of nominal flow).
    null_leak_area_m2: float = 1.7e-8
    # Eq. (3) for air: (2/(gamma+1))^(gamma/(gamma-1)) = 0.528. Another value switches to ISO 6358
    # (real valves: b ~ 0.2-0.45); the rig file may also give the sonic conductance C (valve section).
    critical_pressure_ratio: float = 0.5283
    # MPYE step response ~ 100 Hz bandwidth => first-order spool lag of ~3 ms.
    spool_time_constant_s: float = 0.003
    # The metering edges' characteristic near the null (model.valve.edge_opening): an edge's area
    # is A_max max((+-s - lap) / (1 - lap), 0)^k + A_leak. lap: where the edge starts to open, a
    # fraction of the half-stroke (> 0 overlap, a dead band; < 0 underlap; real spools a few %);
    # flow_exponent k: the flow's rise over the opening (1 linear; 1-1.5 for round ports). The
    # defaults are the linear edge that opens at the null, the MPYE's datasheet idealisation.
    lap: float = 0.0
    flow_exponent: float = 1.0

    @property
    def half_range_V(self) -> float:
        return min(self.command_max_V - self.null_V, self.null_V - self.command_min_V)


@dataclass(frozen=True)
class Supply:
    # 6 bar gauge supply, as in the paper, absolute.
    supply_pressure_Pa: float = 701_325.0
    atmosphere_Pa: float = 101_325.0
    temperature_K: float = 293.15


@dataclass(frozen=True)
class Sensors:
    # LRT position transducer through a 16-bit DAQ: ~20 um rms noise, 5 um steps.
    position_noise_m: float = 2e-5
    position_resolution_m: float = 5e-6
    # Piezo-resistive 0-10 bar transducers: ~0.5 kPa rms noise, 0.1 kPa steps.
    pressure_noise_Pa: float = 500.0
    pressure_resolution_Pa: float = 100.0
    # iMEMS accelerometer (ADXL-class): ~0.05 m/s^2 rms noise, 0.01 m/s^2 steps.
    acceleration_noise_m_per_s2: float = 0.05
    acceleration_resolution_m_per_s2: float = 0.01
    # How late the accelerometer reports (its sensing and anti-alias bandwidth: two first-order
    # poles at f_c lag 2 / (2 pi f_c)); `fit` chooses it on healthy logs (engine.kinematic).
    acceleration_lag_s: float = 0.0


@dataclass(frozen=True)
class Rig:
    name: str = "seed"
    description: str = "Bimba 1.5in x 8in double-acting cylinder, Festo MPYE-5-M5 valve, 6 bar (Grewal et al.)"
    cylinder: Cylinder = field(default_factory=Cylinder)
    load: Load = field(default_factory=Load)
    valve: Valve = field(default_factory=Valve)
    supply: Supply = field(default_factory=Supply)
    sensors: Sensors = field(default_factory=Sensors)
    # Detection calibration written by `pneudiag fit`; opaque to the physics.
    calibration: dict = field(default_factory=dict)
    # How well the fitted model explains its healthy logs, per equation (`pneudiag fit`); opaque too.
    fit: dict = field(default_factory=dict)

    def with_(self, **sections) -> "Rig":
        """A copy with whole sections or fields replaced: ``rig.with_(load=Load(...))``."""
        return replace(self, **sections)


SECTIONS = ("cylinder", "load", "valve", "supply", "sensors")
