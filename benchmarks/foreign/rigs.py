"""Randomised rigs of the independent plant, each with the nameplate a user would know.

A rig is drawn from its seed: bore from the ISO 15552 / 6432 series (20-63 mm) with its
rod, stroke 100-500 mm, moving mass 0.5-10 kg (heavier for larger bores), an axis inclined
0-90 degrees (gravity as a constant load), supply 4-8 bar gauge, and a valve whose sonic
conductance is matched to the bore (a full-open piston speed of 0.4-1.0 m/s). Everything a
user does not read off a nameplate (friction, dead volumes, tubes, valve lap and dynamics,
sensors, polytropic exponent) is drawn over catalogue-typical ranges.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from functools import lru_cache

import numpy as np

from . import plant

# ISO 15552 / ISO 6432 bores and their rods [mm].
BORES_RODS_MM = ((20, 8), (25, 10), (32, 12), (40, 16), (50, 20), (63, 20))
G = 9.80665


@dataclass(frozen=True)
class Nameplate:
    """What a user knows of their rig: the cylinder's catalogue data, the supply they set, the valve's command range."""

    bore_m: float
    rod_m: float
    stroke_m: float
    supply_gauge_Pa: float
    command_min_V: float
    command_max_V: float
    null_V: float

    @property
    def half_range_V(self) -> float:
        return min(self.command_max_V - self.null_V, self.null_V - self.command_min_V)


@dataclass(frozen=True)
class ForeignRig:
    name: str
    seed: int
    nameplate: Nameplate
    # cylinder and tubes
    dead_volume_p_m3: float
    dead_volume_n_m3: float
    tube_length_m: float
    tube_diameter_m: float
    end_stop_N_per_m: float
    # load
    moving_mass_kg: float
    incline_deg: float
    coulomb_N: float
    static_N: float
    stribeck_m_per_s: float
    viscous_N_s_per_m: float
    friction_per_Pa: float  # Coulomb/static rise per Pa of summed chamber gauge pressure
    stick_band_m_per_s: float
    polytropic: float
    full_speed_m_per_s: float  # the valve's design point: piston speed at full opening
    # valve
    valve_C_m3_per_s_Pa: float
    valve_b: float
    valve_lap: float
    valve_exponent: float
    valve_clearance_C: float
    spool_hz: float
    spool_damping: float
    null_true_V: float
    # supply
    regulator_Pa: float  # absolute
    supply_line_C: float
    supply_volume_m3: float
    seal_leak_C: float  # healthy piston-seal bypass
    # sensors: noise std, range (lo, hi) and ADC bits
    position_noise_m: float
    position_bits: int
    pressure_noise_Pa: float
    pressure_bits: int
    pressure_range_Pa: float  # absolute full scale
    accel_noise: float
    accel_bits: int
    accel_range: float
    accel_hz: float
    command_bits: int
    # controller: gains of the rig's tuning (each log draws around them)
    kp_V_per_m: float
    ki_V_per_m_s: float
    kd_V_s_per_m: float
    velocity_filter_hz: float
    # Parts of the physics replaced by the ideal (benchmarks/ablation_foreign.py): "tube" (no tube
    # resistance: its volume joins the chamber's), "supply" (no droop: a supply line of no resistance).
    idealised: tuple[str, ...] = ()

    @property
    def area_p_m2(self) -> float:
        return math.pi / 4 * self.nameplate.bore_m ** 2

    @property
    def area_n_m2(self) -> float:
        return self.area_p_m2 - math.pi / 4 * self.nameplate.rod_m ** 2

    @property
    def valve_max_area_m2(self) -> float:
        """The valve's full opening as an equivalent orifice area (leak sizes are stated against it)."""
        return self.valve_C_m3_per_s_Pa / plant.C_PER_AREA

    @property
    def load_force_N(self) -> float:
        return -self.moving_mass_kg * G * math.sin(math.radians(self.incline_deg))

    def vector(self) -> np.ndarray:
        P = np.zeros(plant.N_PARAMS)
        tube_v = math.pi / 4 * self.tube_diameter_m ** 2 * self.tube_length_m
        P[plant.I_AP], P[plant.I_AN], P[plant.I_L] = self.area_p_m2, self.area_n_m2, self.nameplate.stroke_m
        P[plant.I_VDP], P[plant.I_VDN] = self.dead_volume_p_m3, self.dead_volume_n_m3
        P[plant.I_VTP] = P[plant.I_VTN] = tube_v
        # A tube's conductance: its bore as an orifice, less with length (wall friction).
        P[plant.I_CTUBE] = plant.C_PER_AREA * math.pi / 4 * self.tube_diameter_m ** 2 * 0.8 / math.sqrt(1 + self.tube_length_m / 0.5)
        P[plant.I_BTUBE] = 0.3
        P[plant.I_M], P[plant.I_FLOAD] = self.moving_mass_kg, self.load_force_N
        P[plant.I_FC], P[plant.I_FS], P[plant.I_VS] = self.coulomb_N, self.static_N, self.stribeck_m_per_s
        P[plant.I_BV], P[plant.I_KFP], P[plant.I_VSTICK] = self.viscous_N_s_per_m, self.friction_per_Pa, self.stick_band_m_per_s
        P[plant.I_KSTOP] = self.end_stop_N_per_m
        P[plant.I_CSTOP] = 2.0 * math.sqrt(self.end_stop_N_per_m * self.moving_mass_kg)  # critically damped: no bounce
        P[plant.I_NPOLY], P[plant.I_T] = self.polytropic, plant.T_REF
        P[plant.I_CMAX], P[plant.I_B], P[plant.I_LAP] = self.valve_C_m3_per_s_Pa, self.valve_b, self.valve_lap
        P[plant.I_EXPO], P[plant.I_CCLEAR] = self.valve_exponent, self.valve_clearance_C
        P[plant.I_WN], P[plant.I_ZETA] = 2 * math.pi * self.spool_hz, self.spool_damping
        P[plant.I_PREG], P[plant.I_CSUP], P[plant.I_VSUP] = self.regulator_Pa, self.supply_line_C, self.supply_volume_m3
        P[plant.I_CINT0] = self.seal_leak_C
        if "tube" in self.idealised:
            P[plant.I_VDP] += tube_v
            P[plant.I_VDN] += tube_v
            P[plant.I_CTUBE] = 0.0  # plant.derivs: the valve port is the chamber
        if "supply" in self.idealised:
            P[plant.I_VSUP] = 1e3  # a reservoir: the valve sees the regulator's pressure whatever the flow
        return P

    def sensor_ranges(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        L = self.nameplate.stroke_m
        lo = np.array([-0.005, 0.0, 0.0, -self.accel_range])
        hi = np.array([L + 0.005, self.pressure_range_Pa, self.pressure_range_Pa, self.accel_range])
        bits = np.array([self.position_bits, self.pressure_bits, self.pressure_bits, self.accel_bits])
        return lo, hi, (hi - lo) / (2.0 ** bits)

    def noise_std(self) -> np.ndarray:
        return np.array([self.position_noise_m, self.pressure_noise_Pa, self.pressure_noise_Pa, self.accel_noise])

    def summary(self) -> dict:
        d = asdict(self)
        d.update(area_p_m2=self.area_p_m2, area_n_m2=self.area_n_m2, valve_max_area_m2=self.valve_max_area_m2,
                 load_force_N=self.load_force_N)
        return d


@lru_cache(maxsize=64)
def make_rig(seed: int, name: str | None = None) -> ForeignRig:
    """One rig drawn from ``seed``."""
    rng = np.random.default_rng(np.random.SeedSequence([0xF0E1, seed]))
    u = rng.uniform
    bore_mm, rod_mm = BORES_RODS_MM[int(rng.integers(len(BORES_RODS_MM)))]
    bore, rod = bore_mm * 1e-3, rod_mm * 1e-3
    stroke = float(rng.choice([0.1, 0.125, 0.16, 0.2, 0.25, 0.32, 0.4, 0.5]))
    area = math.pi / 4 * bore ** 2
    # Moving mass: rod and piston plus a payload, more on larger bores (0.5 kg at 20 mm .. 10 kg at 63 mm).
    mass = float(np.clip(u(0.5, 1.5) * (0.5 + 9.5 * ((bore_mm - 20) / 43) ** 1.2) + u(0.0, 0.4), 0.5, 10.0))
    supply_g = round(u(4.0, 8.0) * 2) / 2 * 1e5
    ten_volt = rng.random() < 0.8
    cmin, cmax, null = (0.0, 10.0, 5.0) if ten_volt else (-10.0, 10.0, 0.0)
    half = min(cmax - null, null - cmin)
    full_force = area * supply_g
    coulomb = u(0.01, 0.03) * full_force
    full_speed = u(0.4, 1.0)
    cmax_valve = area * full_speed / (1.5 * 1e5)  # full-open speed v = 1.5 C p_0 / A
    dead_p, dead_n = area * u(0.005, 0.02), area * u(0.008, 0.025)
    tube_length = u(0.2, 2.0)
    tube_d = float(rng.choice([4e-3, 6e-3, 8e-3])) * (1.0 if bore_mm >= 32 else 0.75)
    polytropic = u(1.0, 1.4)
    # Position loop tuned as a commissioning engineer would: crossover kp K_v a fraction of the
    # pneumatic spring's natural frequency at mid-stroke, w_n^2 = n p (A_p^2/V_p + A_n^2/V_n) / M.
    tube_v = math.pi / 4 * tube_d ** 2 * tube_length
    annulus = area - math.pi / 4 * rod ** 2
    p_mid = P_ATM + 0.55 * supply_g
    k_air = polytropic * p_mid * (area ** 2 / (dead_p + tube_v + area * stroke / 2)
                                  + annulus ** 2 / (dead_n + tube_v + annulus * stroke / 2))
    w_n = math.sqrt(k_air / mass)
    kp = u(0.3, 0.6) * w_n / (full_speed / half)
    rig = ForeignRig(
        name=name or f"f{seed}", seed=seed,
        nameplate=Nameplate(bore, rod, stroke, supply_g, cmin, cmax, null),
        dead_volume_p_m3=dead_p, dead_volume_n_m3=dead_n, tube_length_m=tube_length, tube_diameter_m=tube_d,
        end_stop_N_per_m=u(1e7, 3e7),
        moving_mass_kg=mass, incline_deg=float(rng.choice([0.0, 0.0, u(10, 60), 90.0])),
        coulomb_N=coulomb, static_N=coulomb * u(1.2, 1.8), stribeck_m_per_s=u(0.002, 0.01),
        viscous_N_s_per_m=u(0.6, 2.0) * bore_mm, friction_per_Pa=u(0.1, 0.4) * coulomb / (2 * supply_g),
        stick_band_m_per_s=1e-4, polytropic=polytropic, full_speed_m_per_s=full_speed,
        valve_C_m3_per_s_Pa=cmax_valve, valve_b=u(0.15, 0.45), valve_lap=u(-0.03, 0.05), valve_exponent=u(1.0, 1.5),
        valve_clearance_C=u(0.002, 0.01) * cmax_valve, spool_hz=u(80, 200), spool_damping=u(0.6, 0.9),
        null_true_V=null + u(-0.01, 0.01) * half,
        regulator_Pa=P_ATM + supply_g * u(0.98, 1.02), supply_line_C=u(1.5, 4.0) * cmax_valve,
        supply_volume_m3=u(0.05e-3, 0.5e-3), seal_leak_C=u(0.0, 0.005) * cmax_valve,
        position_noise_m=u(5e-6, 40e-6), position_bits=int(rng.integers(12, 17)),
        pressure_noise_Pa=u(200.0, 1000.0), pressure_bits=int(rng.integers(12, 17)), pressure_range_Pa=P_ATM + 10e5,
        accel_noise=u(0.02, 0.15), accel_bits=int(rng.integers(12, 17)), accel_range=u(50.0, 200.0), accel_hz=u(100.0, 500.0),
        command_bits=int(rng.integers(12, 17)),
        kp_V_per_m=kp, ki_V_per_m_s=0.0 if rng.random() < 0.5 else kp * u(0.5, 2.0), kd_V_s_per_m=kp * u(0.01, 0.03),
        velocity_filter_hz=u(30.0, 60.0),
    )
    from .generate import commission  # generate builds on this module

    return commission(rig)


P_ATM = plant.P_ATM
DEFAULT_SEEDS = (1, 2, 3, 4, 5)  # bores 20-63 mm, strokes 100-500 mm, 0.5-10 kg, 4.5-8 bar g


def benchmark_rigs(seeds=DEFAULT_SEEDS) -> dict[str, ForeignRig]:
    out = {}
    for s in seeds:
        r = make_rig(s)
        out[r.name] = r
    return out
