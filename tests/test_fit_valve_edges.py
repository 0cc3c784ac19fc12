"""`pneudiag fit` identifies the valve edges' lap and flow exponent (valve.lap, valve.flow_exponent).

Logs simulated by pneudiag's own simulator (30 s 'track' + 30 s 'chirp') on a rig with an
overlapped, non-linear valve (lap 3 % of the half-stroke, k = 1.4) and on one with an
underlapped valve (lap -3 %, k = 1.2), fitted from the built-in rig (lap 0, k 1).
Worst error over the noise seeds measured (five for the overlap, two for the underlap), and
the tolerance here (about twice that):

  parameter        overlap 0.03, k 1.4     underlap -0.03, k 1.2     tolerance
  lap              0.0002                  0.0007                    0.0015 (absolute)
  flow exponent    0.0013                  0.0019                    0.004 (absolute)
  valve null       0.0004 V                0.0006 V                  0.0015 V
  valve area       0.09 %                  0.06 %                    0.3 %
  clearance leak   6.5 %                   13.8 %                    28 %
"""

from __future__ import annotations

import dataclasses

import pytest

from pneudiag.fit import identify
from pneudiag.model.params import Rig
from pneudiag.sim.simulate import SimConfig, simulate

from test_fit import assert_recovered

BASE = Rig()
LAPPED = BASE.with_(
    name="lapped",
    valve=dataclasses.replace(BASE.valve, lap=0.03, flow_exponent=1.4, null_V=5.1,
                              max_orifice_area_m2=1.5 * BASE.valve.max_orifice_area_m2, null_leak_area_m2=2.5e-8),
    load=dataclasses.replace(BASE.load, moving_mass_kg=2.5, viscous_friction_N_s_per_m=80.0, coulomb_friction_N=15.0),
)
UNDERLAPPED = LAPPED.with_(name="underlapped", valve=dataclasses.replace(LAPPED.valve, lap=-0.03, flow_exponent=1.2))
# Absolute for the lap, the exponent and the null; relative for the areas (module docstring).
TOLERANCE = {"valve.lap": 0.0015, "valve.flow_exponent": 0.004, "valve.null_V": 0.0015,
             "valve.max_orifice_area_m2": 0.003, "valve.null_leak_area_m2": 0.28}
ABSOLUTE = ("valve.lap", "valve.flow_exponent", "valve.null_V")


def _logs(rig: Rig, seeds=(1, 101)):
    return [(f"{p}.csv", simulate(rig, SimConfig(profile=p, duration_s=30.0, seed=s))[0].actuator())
            for p, s in zip(("track", "chirp"), seeds)]


@pytest.fixture(scope="module")
def lapped_result():
    return identify(_logs(LAPPED), Rig())


@pytest.fixture(scope="module")
def underlapped_result():
    return identify(_logs(UNDERLAPPED), Rig())


@pytest.mark.parametrize("which", ["lapped", "underlapped"])
@pytest.mark.parametrize("key", sorted(TOLERANCE))
def test_fit_recovers_the_lap_and_the_flow_exponent(request, which, key):
    truth_rig = {"lapped": LAPPED, "underlapped": UNDERLAPPED}[which]
    assert_recovered(request.getfixturevalue(f"{which}_result"), truth_rig, key, TOLERANCE[key], key in ABSOLUTE)


def test_the_edge_law_explains_the_chambers_better_than_the_linear_edge(lapped_result):
    held = identify(_logs(LAPPED), Rig(), only={"valve.max_orifice_area_m2", "valve.null_leak_area_m2", "valve.null_V",
                                                "cylinder.dead_volume_p_m3", "cylinder.dead_volume_n_m3"})
    for c in ("p", "n"):
        fitted, linear = lapped_result.quality[f"mass_balance_{c}_rms_Pa_per_s"], held.quality[f"mass_balance_{c}_rms_Pa_per_s"]
        assert fitted < 0.8 * linear, (c, fitted, linear)
    assert lapped_result.rig.fit["equations"]["mass_balance_p"]["R2"] > held.rig.fit["equations"]["mass_balance_p"]["R2"]
