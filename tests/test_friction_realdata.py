"""The friction law against real measurements (realdata/friction_zillen, TU Delft, CC0).

A single-chamber cylinder (25 mm bore, 25.7 mm for the X-ring257 seal) held at 1, 3, 5 or 7 bar
gauge while its rod is driven back and forth at ~10 mm/s; a load cell measures the rod force.
The files are read as they are, by pneudiag's own reader (tab-separated, no header, irregular
sampling with gaps), and friction is the rod force less the pressure force (fit.friction).
The friction laws are fitted by fit.friction.fit_friction_law, whose solver is the force
balance's in `pneudiag fit`.

What the data show (measured with v_eps = 1 mm/s, all four O-ring files pooled, one zero
offset per file):
  Coulomb + viscous                         rms 1.75 N
  + Coulomb growing with pressure           rms 1.00 N   (k_p ~ 0.6 N/bar, > 20 standard errors)
  + a Stribeck term as well                 rms 0.96 N   (F_s ~ -4.6 N: negative, no breakaway)
The seals' sliding friction grows with pressure (4.0, 5.5, 7.2, 8.0 N at 1, 3, 5, 7 bar); their
friction passes the reversal smoothly, without a breakaway peak above the sliding level: the
best Stribeck term has F_s < 0 and buys only ~4 % of rms. A Stribeck law with F_s > 0 does not
describe these seals; pressure-dependent Coulomb friction does, and the model has it
(load.coulomb_pressure_slope_N_per_Pa, which `pneudiag fit` identifies).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pneudiag.fit.friction import fit_friction_law, measured_friction
from pneudiag.io import read_log
from pneudiag.io.mapping import parse_map
from pneudiag.io.read import ReadOptions

FRICTION = Path("/work/shared/realdata/friction_zillen")
# Columns: time (ms), laser (V), pressure (V), force (V), position (mm), pressure (bar gauge), force (N).
OPTIONS = ReadOptions(delimiter="\t", header=False, sample_tolerance=0.6,
                      channel_map=parse_map(["time=col0:ms", "position=col4:mm", "pressure_p=col5:barg",
                                             "rod_force=col6:N"]))
V_EPS = 1e-3  # m/s: the measured reversals pass |v| < 1 mm/s within a few samples
START_ROWS = 15  # the source drops its first 15 rows as start-up

pytestmark = pytest.mark.skipif(not FRICTION.is_dir(), reason="realdata/friction_zillen not present")


def _measure(name: str, bore_m: float = 0.025):
    log = read_log(FRICTION / name, OPTIONS)
    act = log.actuator()
    s = slice(START_ROWS, None)
    return log, measured_friction(act.time_s[s], act["position"][s], act["pressure_p"][s], act["rod_force"][s], bore_m)


@pytest.fixture(scope="module")
def orings():
    return {bar: _measure(f"O-ring_{bar}bar.csv")[1] for bar in (1, 3, 5, 7)}


def test_the_files_are_read_as_they_are_with_their_gaps():
    log, m = _measure("O-ring_3bar.csv")
    act = log.actuator()
    assert set(act.signals) == {"position", "pressure_p", "rod_force"}
    assert act.n_samples == 7834  # every row of the file
    assert np.median(act["pressure_p"]) == pytest.approx(3.02e5 + 101_325, rel=0.01)  # gauge bar -> absolute Pa
    assert np.ptp(act["position"]) == pytest.approx(0.0398, abs=0.002)  # ~37 mm stroke in m
    # The 2.66 s hole in the recording is reported as a gap; the friction windows skip it.
    assert any(g.end_s - g.start_s > 2.5 for g in log.gaps)
    big = [g for g in log.gaps if g.end_s - g.start_s > 2.5][0]
    assert not ((m.t > big.start_s) & (m.t < big.end_s)).any()
    assert 0.9 * act.n_samples < len(m.t) < act.n_samples
    # The rod is driven at ~10 mm/s each way; friction opposes the motion.
    fast = np.abs(m.velocity) > 5e-3
    assert np.median(np.abs(m.velocity[fast])) == pytest.approx(0.010, abs=0.003)
    assert np.median(m.friction[fast & (m.velocity > 0)]) > np.median(m.friction[fast & (m.velocity < 0)]) + 5.0


def test_sliding_friction_grows_with_pressure(orings):
    half = []
    for bar, m in orings.items():
        fast = np.abs(m.velocity) > 5e-3
        up, down = np.median(m.friction[fast & (m.velocity > 0)]), np.median(m.friction[fast & (m.velocity < 0)])
        half.append((up - down) / 2)
    assert np.all(np.diff(half) > 0.3), half  # 4.0, 5.5, 7.2, 8.0 N at 1, 3, 5, 7 bar
    assert half[-1] > 1.8 * half[0]
    # In the friction law: the Coulomb level's pressure coefficient, significant and positive.
    law = fit_friction_law(list(orings.values()), V_EPS, pressure=True)
    k = law.terms["coulomb_per_Pa_N_per_Pa"]
    assert 0.3e-5 < k < 1.0e-5, k  # 0.3-1.0 N/bar
    assert k > 10 * law.stderr["coulomb_per_Pa_N_per_Pa"]
    plain = fit_friction_law(list(orings.values()), V_EPS)
    assert law.rms_N < 0.7 * plain.rms_N  # 1.75 -> 1.00 N
    assert law.r2 > 0.97  # 0.975


def test_the_seals_show_no_stribeck_breakaway(orings):
    parts = list(orings.values())
    base = fit_friction_law(parts, V_EPS, pressure=True)
    strib = fit_friction_law(parts, V_EPS, pressure=True, stribeck=True)
    fs, se = strib.terms["stribeck_N"], strib.stderr["stribeck_N"]
    # The best Stribeck term lowers the friction near zero speed instead of raising it:
    assert fs < -3 * se, (fs, se)
    # and it buys little: under 10 % of the rms (measured ~4 %).
    assert 0.9 * base.rms_N < strib.rms_N <= base.rms_N
    assert 1e-3 < strib.terms["stribeck_velocity_m_per_s"] < 0.03
    # Each file alone says the same, the X-ring seal's too (no positive breakaway significant at
    # 2 standard errors).
    singles = dict(orings)
    singles["X-ring257 5"] = _measure("X-ring257_5bar.csv", bore_m=0.0257)[1]
    for bar, m in singles.items():
        one = fit_friction_law([m], V_EPS, stribeck=True)
        assert one.terms["stribeck_N"] < 2 * one.stderr["stribeck_N"], (bar, one.terms, one.stderr)


def test_the_models_friction_law_with_its_pressure_slope_reproduces_the_seals(orings):
    # The fitted law, as rig keys (load.coulomb_friction_N, load.viscous_friction_N_s_per_m,
    # load.coulomb_pressure_slope_N_per_Pa), in ActuatorModel.friction: the single chamber is
    # P_p, the other side open (P_n = P_atm). At each file's median speeds each way it gives the
    # file's median sliding friction within 0.8 N (worst 0.72 N, at 5 bar; the fit's rms is 1.0 N).
    import dataclasses

    from pneudiag.model.actuator import ActuatorModel
    from pneudiag.model.params import Rig

    law = fit_friction_law(list(orings.values()), V_EPS, pressure=True)
    base = Rig()
    rig = base.with_(load=dataclasses.replace(
        base.load, coulomb_friction_N=law.terms["coulomb_N"], viscous_friction_N_s_per_m=law.terms["viscous_N_s_per_m"],
        coulomb_pressure_slope_N_per_Pa=law.terms["coulomb_per_Pa_N_per_Pa"], coulomb_smoothing_m_per_s=V_EPS))
    model = ActuatorModel(rig)
    for bar, m in orings.items():
        fast = np.abs(m.velocity) > 5e-3
        up, down = np.median(m.friction[fast & (m.velocity > 0)]), np.median(m.friction[fast & (m.velocity < 0)])
        p = float(np.median(m.pressure))
        v_up, v_down = np.median(m.velocity[fast & (m.velocity > 0)]), np.median(m.velocity[fast & (m.velocity < 0)])
        modelled = float(model.friction(v_up, pp=p, pn=model.p_atm) - model.friction(v_down, pp=p, pn=model.p_atm)) / 2
        assert modelled == pytest.approx((up - down) / 2, abs=0.8), (bar, modelled, (up - down) / 2)
