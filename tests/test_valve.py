"""Orifice flow, eq. (1)-(5), and the 5/3 valve's metering edges (pneudiag.model.valve).

Reference values are computed here from the equations written out independently, not
from the module's own helpers.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from pneudiag.model.actuator import ActuatorModel
from pneudiag.model.params import Rig
from pneudiag.model.valve import (LAMBDA1, LAMBDA2, P_CRIT, PR_LAMINAR, edge_area_slopes, edge_areas, edges_and_slopes, flow_fn,
                                  flow_function, flow_function_and_slope, orifice, orifice_flow,
                                  orifice_flow_partials)

GAMMA = 1.4
R = 287.05
T = 293.15
ISO_B = 0.3  # an ISO 6358 critical ratio, as measured on real valves


def f_reference(pr: float, b: float) -> float:
    """Eq. (2) (isentropic, b = P_crit) or ISO 6358's ellipse (other b), with the laminar end."""
    if pr <= b:
        return math.sqrt(GAMMA * (2 / (GAMMA + 1)) ** ((GAMMA + 1) / (GAMMA - 1)))

    def subsonic(r):
        if abs(b - P_CRIT) < 1e-4:
            return math.sqrt(2 * GAMMA / (GAMMA - 1)) * math.sqrt(r ** (2 / GAMMA) - r ** ((GAMMA + 1) / GAMMA))
        return LAMBDA2 * math.sqrt(1 - ((r - b) / (1 - b)) ** 2)

    if pr < PR_LAMINAR:
        return subsonic(pr)
    return subsonic(PR_LAMINAR) * (1 - pr) / (1 - PR_LAMINAR)


# --- eq. (3)-(5) -------------------------------------------------------------------------

def test_constants_of_eq_3_to_5_match_the_paper():
    # The paper prints them truncated to three decimals: 0.528, 2.645, 0.684.
    assert math.floor(P_CRIT * 1000) / 1000 == 0.528
    assert math.floor(LAMBDA1 * 1000) / 1000 == 2.645
    assert math.floor(LAMBDA2 * 1000) / 1000 == 0.684
    assert P_CRIT == pytest.approx((2 / (GAMMA + 1)) ** (GAMMA / (GAMMA - 1)), rel=1e-14)
    assert LAMBDA1 == pytest.approx(math.sqrt(7.0), rel=1e-14)
    assert LAMBDA2 == pytest.approx(math.sqrt(GAMMA * (2 / (GAMMA + 1)) ** ((GAMMA + 1) / (GAMMA - 1))), rel=1e-14)


def test_the_two_branches_of_eq_2_meet_at_the_critical_ratio_analytically():
    """lambda1 * sqrt(Pc^(2/g) - Pc^((g+1)/g)) == lambda2: why eq. (3)-(5) belong together."""
    pc = P_CRIT
    assert LAMBDA1 * math.sqrt(pc ** (2 / GAMMA) - pc ** ((GAMMA + 1) / GAMMA)) == pytest.approx(LAMBDA2, rel=1e-12)


# --- eq. (2): the flow function ------------------------------------------------------------

@pytest.mark.parametrize("b", [P_CRIT, ISO_B])
@pytest.mark.parametrize("pr", [0.0, 0.05, 0.1, 0.2, 0.29])
def test_choked_branch_is_lambda2_with_zero_slope(pr, b):
    f, df = flow_fn(pr, b)
    assert f == LAMBDA2
    assert df == 0.0


@pytest.mark.parametrize("pr", [0.55, 0.6, 0.7, 0.8, 0.9, 0.95, 0.99])
def test_subsonic_branch_is_eq_2(pr):
    expected = LAMBDA1 * math.sqrt(pr ** (2 / GAMMA) - pr ** ((GAMMA + 1) / GAMMA))
    assert flow_fn(pr, P_CRIT)[0] == pytest.approx(expected, rel=1e-12)
    assert flow_fn(pr, P_CRIT)[0] < LAMBDA2  # subsonic flow is less than the choked one


@pytest.mark.parametrize("pr", [0.35, 0.5, 0.7, 0.9, 0.99])
def test_subsonic_branch_with_an_iso_6358_critical_ratio_is_the_ellipse(pr):
    expected = LAMBDA2 * math.sqrt(1 - ((pr - ISO_B) / (1 - ISO_B)) ** 2)
    assert flow_fn(pr, ISO_B)[0] == pytest.approx(expected, rel=1e-12)


@pytest.mark.parametrize("b", [P_CRIT, ISO_B])
def test_flow_function_is_continuous_at_the_critical_ratio(b):
    eps = 1e-9
    below, at, above = flow_fn(b - eps, b)[0], flow_fn(b, b)[0], flow_fn(b + eps, b)[0]
    assert at == LAMBDA2
    assert above == pytest.approx(below, abs=1e-6)


@pytest.mark.parametrize("b", [P_CRIT, ISO_B])
def test_flow_function_is_continuous_at_the_laminar_end_and_zero_at_equal_pressures(b):
    eps = 1e-10
    below, above = flow_fn(PR_LAMINAR - eps, b)[0], flow_fn(PR_LAMINAR + eps, b)[0]
    assert above == pytest.approx(below, rel=1e-6)
    assert below > 0.05  # a real value is being compared, not two zeros
    assert flow_fn(1.0, b)[0] == 0.0


@pytest.mark.parametrize("b", [P_CRIT, ISO_B])
def test_flow_function_falls_monotonically_from_choked_to_zero(b):
    pr = np.linspace(0.0, 1.0, 20001)
    f = flow_function(pr, b)
    assert np.all(np.diff(f) <= 1e-15)
    assert f[0] == LAMBDA2 and f[-1] == 0.0
    assert np.allclose(f, [f_reference(p, b) for p in pr], rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize(("b", "pr"), [
    (P_CRIT, 0.2), (P_CRIT, 0.6), (P_CRIT, 0.8), (P_CRIT, 0.93), (P_CRIT, 0.99), (P_CRIT, 0.997),
    (ISO_B, 0.1), (ISO_B, 0.4), (ISO_B, 0.7), (ISO_B, 0.98), (ISO_B, 0.998),
])
def test_flow_function_slope_matches_finite_difference_on_each_branch(b, pr):
    h = 1e-7
    fd = (flow_fn(pr + h, b)[0] - flow_fn(pr - h, b)[0]) / (2 * h)
    assert flow_fn(pr, b)[1] == pytest.approx(fd, rel=1e-5, abs=1e-9)


def test_vectorised_flow_function_keeps_shape_and_matches_scalar():
    pr = np.array([[0.1, 0.6], [0.99, 0.999]])
    f, df = flow_function_and_slope(pr)
    assert f.shape == df.shape == (2, 2)
    for idx in np.ndindex(pr.shape):
        assert (f[idx], df[idx]) == flow_fn(pr[idx], P_CRIT)


# --- eq. (1): orifice mass flow -----------------------------------------------------------

@pytest.mark.parametrize("b", [P_CRIT, ISO_B])
@pytest.mark.parametrize(("p_up", "p_down"), [(7e5, 1e5), (7e5, 3e5), (7e5, 5e5), (7e5, 6.99e5), (2e5, 1.01325e5)])
def test_orifice_flow_is_eq_1(p_up, p_down, b):
    area = 1.3e-6
    expected = area * p_up / math.sqrt(R * T) * f_reference(p_down / p_up, b)
    assert orifice(area, p_up, p_down, T, b)[0] == pytest.approx(expected, rel=1e-12)
    # Linear in the area, zero through a closed orifice.
    assert orifice(2 * area, p_up, p_down, T, b)[0] == pytest.approx(2 * expected, rel=1e-12)
    assert orifice(0.0, p_up, p_down, T, b) == (0.0, 0.0, 0.0)


def test_choked_flow_is_independent_of_the_downstream_pressure():
    a = orifice(1e-6, 7e5, 1.0e5, T, P_CRIT)[0]
    b = orifice(1e-6, 7e5, 3.5e5, T, P_CRIT)[0]  # pr = 0.5 < 0.528, still choked
    assert a == b
    assert orifice(1e-6, 7e5, 4.0e5, T, P_CRIT)[0] < a  # subsonic beyond P_crit


def test_full_opening_matches_the_valve_datasheet_flow(rig):
    """params.py: MPYE-5-M5 nominal 100 l/min (ANR) at 6 bar with a 1 bar drop."""
    ps = rig.supply.supply_pressure_Pa
    m = orifice(rig.valve.max_orifice_area_m2, ps, ps - 1e5, T, rig.valve.critical_pressure_ratio)[0]
    rho_anr = 1e5 / (R * 293.15)  # ANR: 20 degC, 100 kPa
    assert m / rho_anr * 60_000 == pytest.approx(100.0, rel=0.1)


@pytest.mark.parametrize("b", [P_CRIT, ISO_B])
@pytest.mark.parametrize(("p1", "p2"), [(7e5, 1e5), (7e5, 5e5), (6e5, 5.99e5), (3e5, 2e5)])
def test_orifice_flow_reverses_sign_when_the_pressures_swap(p1, p2, b):
    fwd = orifice(1e-6, p1, p2, T, b)
    rev = orifice(1e-6, p2, p1, T, b)
    assert fwd[0] > 0
    assert rev[0] == pytest.approx(-fwd[0], rel=1e-14)
    # d/dp_from of one direction is minus d/dp_to of the other.
    assert rev[1] == pytest.approx(-fwd[2], rel=1e-14)
    assert rev[2] == pytest.approx(-fwd[1], rel=1e-14)


@pytest.mark.parametrize("b", [P_CRIT, ISO_B])
@pytest.mark.parametrize(("p_from", "p_to"), [
    (7e5, 1e5),  # choked
    (7e5, 4.5e5),  # subsonic
    (7e5, 6.995e5),  # laminar end
    (1e5, 7e5),  # choked, reversed
    (4.5e5, 7e5),  # subsonic, reversed
    (6.995e5, 7e5),  # laminar, reversed
])
def test_orifice_partials_match_finite_differences(p_from, p_to, b):
    area, h = 1.7e-6, 0.5
    m, d_from, d_to = orifice(area, p_from, p_to, T, b)
    fd_from = (orifice(area, p_from + h, p_to, T, b)[0] - orifice(area, p_from - h, p_to, T, b)[0]) / (2 * h)
    fd_to = (orifice(area, p_from, p_to + h, T, b)[0] - orifice(area, p_from, p_to - h, T, b)[0]) / (2 * h)
    scale = abs(m) / max(p_from, p_to)  # the size a partial has
    assert d_from == pytest.approx(fd_from, rel=1e-5, abs=1e-7 * scale)
    assert d_to == pytest.approx(fd_to, rel=1e-5, abs=1e-7 * scale)
    # Flow grows with the upstream pressure and falls with the downstream one.
    assert d_from >= 0 and d_to <= 0


def test_vectorised_orifice_broadcasts_and_matches_scalar():
    p_to = np.array([1e5, 4e5, 6.9e5, 8e5])
    m, d1, d2 = orifice_flow_partials(1e-6, 7e5, p_to, T)
    assert m.shape == (4,)
    for i, p in enumerate(p_to):
        assert (m[i], d1[i], d2[i]) == orifice(1e-6, 7e5, p, T, P_CRIT)
    assert np.array_equal(orifice_flow(1e-6, 7e5, p_to, T), m)
    assert m[-1] < 0  # 8 bar downstream: flow runs back


# --- the metering edges --------------------------------------------------------------------

AMAX, LEAK = 1.7e-6, 1.7e-8


def test_edge_areas_fully_open_towards_p_pressurises_p_and_exhausts_n():
    sp, pe, sn, ne = edge_areas(1.0, AMAX, LEAK)  # CONTRACT.md section 1
    assert (sp, pe, sn, ne) == pytest.approx((AMAX + LEAK, LEAK, LEAK, AMAX + LEAK), rel=1e-15)


def test_edge_areas_fully_open_towards_n():
    sp, pe, sn, ne = edge_areas(-1.0, AMAX, LEAK)
    assert (sp, pe, sn, ne) == pytest.approx((LEAK, AMAX + LEAK, AMAX + LEAK, LEAK), rel=1e-15)


def test_edge_areas_centred_leave_only_the_underlap():
    assert edge_areas(0.0, AMAX, LEAK) == (LEAK, LEAK, LEAK, LEAK)
    assert edge_areas(0.0, AMAX, 0.0) == (0.0, 0.0, 0.0, 0.0)
    sp, pe, sn, ne = edge_areas(0.25, AMAX, LEAK)
    assert sp == pytest.approx(0.25 * AMAX + LEAK) and pe == LEAK and sn == LEAK and ne == sp


@pytest.mark.parametrize("s", [-0.6, -0.1, 0.0, 0.1, 0.6])
def test_edge_area_slopes_match_finite_differences(s):
    h = 1e-6
    plus, minus = np.array(edge_areas(s + h, AMAX, LEAK)), np.array(edge_areas(s - h, AMAX, LEAK))
    assert np.allclose(edge_area_slopes(s, AMAX), (plus - minus) / (2 * h), rtol=1e-6, atol=1e-12)


@pytest.mark.parametrize("s", [0.05, 0.5, 1.0])
def test_command_above_null_pressurises_p_and_exhausts_n(model, s):
    """CONTRACT.md section 1 on the whole valve: flow into p, out of n, and the reverse."""
    p = 4.0e5
    m_p, m_n = model.flows(p, p, s)
    assert m_p > 0 and m_n < 0
    m_p_rev, m_n_rev = model.flows(p, p, -s)
    assert m_p_rev < 0 and m_n_rev > 0
    d = model.derivatives([p, p, model.stroke / 2, 0.0, s], s)
    assert d[0] > 0 and d[1] < 0
    # What the edges say, via eq. (1): supply->p through the open edge, p->exhaust through the leak.
    expected = (orifice(AMAX * s + model.leak_area, model.p_supply, p, model.temp, model.b)[0]
                - orifice(model.leak_area, p, model.p_atm, model.temp, model.b)[0])
    assert m_p == pytest.approx(expected, rel=1e-12)


# --- the edges' lap and flow exponent (valve.lap, valve.flow_exponent) --------------------


def edge_reference(s: float, lap: float, k: float) -> float:
    """One edge's area by the equation, written out here: A_max max((s - lap) / (1 - lap), 0)^k + A_leak."""
    return AMAX * max((s - lap) / (1.0 - lap), 0.0) ** k + LEAK


@pytest.mark.parametrize("lap, k", [(0.03, 1.4), (-0.03, 1.4), (0.05, 1.0), (-0.02, 1.0), (0.0, 1.5)])
@pytest.mark.parametrize("s", [-1.0, -0.6, -0.1, -0.01, 0.0, 0.01, 0.1, 0.6, 1.0])
def test_edge_areas_follow_the_lapped_power_law(s, lap, k):
    sp, pe, sn, ne = edge_areas(s, AMAX, LEAK, lap, k)
    assert sp == pytest.approx(edge_reference(s, lap, k), rel=1e-13) and ne == sp
    assert pe == pytest.approx(edge_reference(-s, lap, k), rel=1e-13) and sn == pe


def test_lap_and_exponent_where_the_edges_open():
    # An overlap of 3 %: both edges closed (leak only) inside the dead band, at the null too.
    for s in (-0.03, -0.01, 0.0, 0.02, 0.03):
        assert edge_areas(s, AMAX, LEAK, 0.03, 1.4) == (LEAK, LEAK, LEAK, LEAK)
    # An underlap of 3 %: both edges already open at the null, by A_max (0.03 / 1.03)^k.
    sp, pe, _, _ = edge_areas(0.0, AMAX, LEAK, -0.03, 1.0)
    assert sp == pe == pytest.approx(AMAX * 0.03 / 1.03 + LEAK, rel=1e-13)
    # Fully open is A_max whatever the lap and exponent.
    assert edge_areas(1.0, AMAX, 0.0, 0.04, 1.5)[0] == pytest.approx(AMAX, rel=1e-13)
    # k = 1.5 at a quarter opening: half the linear law's flow area (issue #7: the model was 2x).
    assert edge_areas(0.25, AMAX, 0.0, 0.0, 1.5)[0] == pytest.approx(0.5 * edge_areas(0.25, AMAX, 0.0)[0], rel=1e-13)


@pytest.mark.parametrize("lap, k", [(0.03, 1.4), (-0.03, 1.4), (0.05, 1.0), (-0.02, 1.0), (0.0, 2.0)])
@pytest.mark.parametrize("s", [-0.6, -0.1, -0.04, 0.0, 0.04, 0.1, 0.6])
def test_lapped_edge_slopes_match_finite_differences(s, lap, k):
    h = 1e-6
    plus, minus = np.array(edge_areas(s + h, AMAX, LEAK, lap, k)), np.array(edge_areas(s - h, AMAX, LEAK, lap, k))
    assert np.allclose(edge_area_slopes(s, AMAX, lap, k), (plus - minus) / (2 * h), rtol=1e-6, atol=1e-12)


@given(s=st.floats(-1.0, 1.0), lap=st.floats(-0.3, 0.3), k=st.floats(1.0, 3.0))
@settings(max_examples=300, deadline=None)
def test_edge_slopes_are_the_derivative_away_from_the_kinks(s, lap, k):
    h = 1e-7
    assume(abs(s - lap) > 1e-4 and abs(s + lap) > 1e-4)  # the edges open at s = lap and s = -lap: kinks for k = 1
    plus, minus = np.array(edge_areas(s + h, AMAX, LEAK, lap, k)), np.array(edge_areas(s - h, AMAX, LEAK, lap, k))
    slopes = np.array(edge_area_slopes(s, AMAX, lap, k))
    assert np.allclose(slopes, (plus - minus) / (2 * h), rtol=1e-5, atol=1e-6 * AMAX)
    a = edges_and_slopes(s, AMAX, LEAK, lap, k)
    assert a[:4] == pytest.approx(edge_areas(s, AMAX, LEAK, lap, k), rel=1e-14)
    assert a[4:] == pytest.approx(edge_area_slopes(s, AMAX, lap, k), rel=1e-14, abs=1e-30)


def test_at_an_edges_opening_point_the_one_sided_slopes_are_averaged():
    assert edge_area_slopes(0.03, AMAX, 0.03, 1.0)[0] == pytest.approx(0.5 * AMAX / 0.97, rel=1e-13)
    assert edge_area_slopes(-0.03, AMAX, 0.03, 1.0)[1] == pytest.approx(-0.5 * AMAX / 0.97, rel=1e-13)
    assert edge_area_slopes(0.03, AMAX, 0.03, 1.5)[0] == 0.0  # k > 1: the edge opens smoothly


@pytest.mark.parametrize("s", [-1.0, -0.37, -1e-3, 0.0, 1e-3, 0.25, 1.0])
def test_the_defaults_leave_the_edges_and_flows_unchanged_to_the_bit(s):
    assert edge_areas(s, AMAX, LEAK) == edge_areas(s, AMAX, LEAK, 0.0, 1.0) == (
        AMAX * max(s, 0.0) + LEAK, AMAX * max(-s, 0.0) + LEAK, AMAX * max(-s, 0.0) + LEAK, AMAX * max(s, 0.0) + LEAK)
    up = AMAX if s > 0 else (0.0 if s < 0 else 0.5 * AMAX)
    down = -AMAX if s < 0 else (0.0 if s > 0 else -0.5 * AMAX)
    assert edge_area_slopes(s, AMAX) == edge_area_slopes(s, AMAX, 0.0, 1.0) == (up, down, down, up)
    # The whole valve: a rig that states the defaults gives the default rig's flows, bit for bit,
    # and both equal eq. (1) on the linear edges computed here.
    rig = Rig()
    stated = rig.with_(valve=dataclasses.replace(rig.valve, lap=0.0, flow_exponent=1.0))
    m0, m1 = ActuatorModel(rig), ActuatorModel(stated)
    for p in (2.0e5, 4.0e5, 6.5e5):
        assert m0.flows(p, 3e5, s) == m1.flows(p, 3e5, s)
        a_sp, a_pe = AMAX * max(s, 0.0) + LEAK, AMAX * max(-s, 0.0) + LEAK
        expected = orifice(a_sp, m0.p_supply, p, m0.temp, m0.b)[0] - orifice(a_pe, p, m0.p_atm, m0.temp, m0.b)[0]
        assert m0.flows(p, 3e5, s)[0] == expected


def test_a_lapped_valve_changes_the_models_flow_as_the_edge_law_says():
    rig = Rig()
    lapped = ActuatorModel(rig.with_(valve=dataclasses.replace(rig.valve, lap=0.03, flow_exponent=1.4)))
    p = 4.0e5
    # Inside the overlap only the clearance leaks: the flow is the centred valve's.
    assert lapped.flows(p, p, 0.02) == pytest.approx(lapped.flows(p, p, 0.0), rel=1e-12)
    s = 0.3
    a_sp = AMAX * ((s - 0.03) / 0.97) ** 1.4 + LEAK
    expected = (orifice(a_sp, lapped.p_supply, p, lapped.temp, lapped.b)[0]
                - orifice(LEAK, p, lapped.p_atm, lapped.temp, lapped.b)[0])
    assert lapped.flows(p, p, s)[0] == pytest.approx(expected, rel=1e-12)
