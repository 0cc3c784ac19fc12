"""The linearised model, eq. (13)-(20), and its discretisation (pneudiag.model.linear).

The analytic Jacobian is checked against central differences of the nonlinear model's
``derivatives`` (spool static: its state equals the opening the command asks for), at
operating points at rest and moving, at and off the null, for single-rod, through-rod and
rodless (equal-area) cylinders. At the paper's point it must reduce to eq. (20) exactly.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.signal import cont2discrete

from pneudiag.model.actuator import ActuatorModel, PlantFaults
from pneudiag.model.linear import (STATE_NAMES, OperatingPoint, discretise, discretise_affine, linearise,
                                   output_matrices)
from pneudiag.model.params import GAMMA_AIR, R_AIR_J_PER_KG_K, Cylinder, Load, Rig, Valve
from pneudiag.model.valve import flow_fn

RIGS = {
    "single_rod": Rig(),
    "through_rod": Rig().with_(cylinder=Cylinder(through_rod=True)),
    "no_rod": Rig().with_(cylinder=Cylinder(rod_diameter_m=0.0)),
}

POINTS = [
    OperatingPoint(5.66e5, 5.66e5, 0.1016),  # at rest, valve centred (the underlap's mid pressure)
    OperatingPoint(4.0e5, 3.0e5, 0.05, 0.0, 5.0),  # at rest, unequal pressures, null given explicitly
    OperatingPoint(5.5e5, 2.5e5, 0.15, 0.12, 6.2),  # extending, valve open towards p
    OperatingPoint(2.2e5, 6.0e5, 0.03, -0.25, 3.4),  # retracting fast, open towards n
    OperatingPoint(3.5e5, 4.5e5, 0.18, 0.002, 5.05),  # creeping, inside the Coulomb smoothing band
    OperatingPoint(6.5e5, 1.5e5, 0.10, 0.30, 9.0),  # near full opening
]

STEPS = (1.0, 1.0, 1e-6, 1e-6)  # Pa, Pa, m, m/s
STEP_U = 1e-5  # V


def numeric_linearisation(model: ActuatorModel, point: OperatingPoint, faults: PlantFaults = PlantFaults()):
    """Central-difference A, B and f0 of the nonlinear model, first four rows (spool static)."""
    u = model.null_v if point.command_V is None else point.command_V
    s = float(model.opening_command(u))
    y = np.array([point.pressure_p_Pa, point.pressure_n_Pa, point.position_m, point.velocity_m_per_s, s])
    A = np.zeros((4, 4))
    for i, h in enumerate(STEPS):
        e = np.zeros(5)
        e[i] = h
        A[:, i] = (model.derivatives(y + e, s, faults)[:4] - model.derivatives(y - e, s, faults)[:4]) / (2 * h)
    cols = []
    for du in (STEP_U, -STEP_U):
        s_u = float(model.opening_command(u + du))
        y_u = y.copy()
        y_u[4] = s_u
        cols.append(model.derivatives(y_u, s_u, faults)[:4])
    B = ((cols[0] - cols[1]) / (2 * STEP_U)).reshape(4, 1)
    return A, B, model.derivatives(y, s, faults)[:4]


def check_jacobian(model: ActuatorModel, point: OperatingPoint, faults: PlantFaults = PlantFaults()):
    """linearise at ``point`` against central differences of the nonlinear model; the linear model."""
    lin = linearise(model, point, faults=faults)
    A, B, f0 = numeric_linearisation(model, point, faults)
    assert_close(lin.A, A)
    assert_close(lin.B.T, B.T)
    assert_close(lin.f0.reshape(1, -1), f0.reshape(1, -1), rtol=1e-12)
    return lin


def assert_close(analytic, numeric, rtol=1e-5):
    """Element-wise relative agreement; exact zeros of the numeric Jacobian must be (near) zeros."""
    analytic, numeric = np.atleast_2d(analytic), np.atleast_2d(numeric)
    atol = 1e-12 * np.abs(numeric).max(axis=1, keepdims=True)  # round-off floor per row
    assert np.all(np.abs(analytic - numeric) <= rtol * np.abs(numeric) + atol), (analytic, numeric)


@pytest.mark.parametrize("rig_name", RIGS)
@pytest.mark.parametrize("point", POINTS, ids=lambda p: f"v{p.velocity_m_per_s:g}_u{p.command_V}")
def test_analytic_jacobian_matches_finite_differences(rig_name, point):
    lin = check_jacobian(ActuatorModel(RIGS[rig_name]), point)
    assert lin.B[0, 0] != 0.0 and lin.A[0, 3] != 0.0  # the checks above compared real numbers


@pytest.mark.parametrize("faults", [
    PlantFaults(leak_p_area_m2=0.1e-6),
    PlantFaults(leak_n_area_m2=0.1e-6, leak_internal_area_m2=0.05e-6),
    PlantFaults(valve_gain=0.7, supply_drop_Pa=1e5, friction_factor=2.0),
], ids=["leak_p", "leak_n_and_internal", "gain_supply_friction"])
def test_jacobian_with_plant_faults_matches_finite_differences(faults):
    model = ActuatorModel(Rig())
    for point in POINTS[1:4]:
        lin = linearise(model, point, faults=faults)
        A, B, f0 = numeric_linearisation(model, point, faults)
        assert_close(lin.A, A)
        assert_close(lin.B.T, B.T)
        assert_close(lin.f0.reshape(1, -1), f0.reshape(1, -1), rtol=1e-12)


def test_saturated_command_has_no_input_gain(model):
    point = OperatingPoint(5.0e5, 3.0e5, 0.1, 0.1, 10.5)  # beyond the 10 V end of the range
    lin = linearise(model, point)
    A, B, _ = numeric_linearisation(model, point)
    assert np.all(lin.B == 0.0) and np.all(B == 0.0)
    assert_close(lin.A, A)


def test_coulomb_ignore_keeps_only_viscous_damping(model):
    point = OperatingPoint(4e5, 4e5, 0.1, 0.001)
    smooth, ignore = linearise(model, point), linearise(model, point, coulomb="ignore")
    assert ignore.A[3, 3] == pytest.approx(-model.viscous / model.mass, rel=1e-14)
    # tanh' at 0.2 v_eps: F_c / v_eps / cosh^2 adds to the damping.
    extra = model.coulomb / model.v_eps / np.cosh(0.001 / model.v_eps) ** 2 / model.mass
    assert smooth.A[3, 3] == pytest.approx(ignore.A[3, 3] - extra, rel=1e-12)
    np.testing.assert_array_equal(smooth.A[:3], ignore.A[:3])


# --- the paper's special case: eq. (20) ----------------------------------------------------

def paper_model(cylinder: Cylinder) -> ActuatorModel:
    return ActuatorModel(Rig().with_(cylinder=cylinder, valve=Valve(null_leak_area_m2=0.0)))


PAPER_CYLINDERS = {"through_rod": Cylinder(through_rod=True), "no_rod": Cylinder(rod_diameter_m=0.0)}


@pytest.mark.parametrize("cyl", PAPER_CYLINDERS)
@pytest.mark.parametrize("x", [0.05, 0.1016, 0.18])
def test_paper_point_gives_exactly_the_structure_of_eq_20(cyl, x):
    model = paper_model(PAPER_CYLINDERS[cyl])
    area = model.area_p
    assert model.area_n == pytest.approx(area, rel=1e-14)  # equal areas, the paper's A
    p0 = 4.5e5
    lin = linearise(model, OperatingPoint(p0, p0, x), coulomb="ignore")
    A, B = lin.A, lin.B
    vp0, vn0 = model.volumes(x)
    g, rt = GAMMA_AIR, R_AIR_J_PER_KG_K * model.temp
    zero = np.array([[1, 1, 1, 0], [1, 1, 1, 0], [1, 1, 1, 0], [0, 0, 1, 0]], dtype=bool)
    assert np.all(A[zero] == 0.0), A
    assert A[0, 3] == pytest.approx(-g * area * p0 / vp0, rel=1e-12)  # eq. (17)
    assert A[1, 3] == pytest.approx(+g * area * p0 / vn0, rel=1e-12)  # eq. (18)
    assert A[2, 3] == 1.0
    assert A[3, 0] == pytest.approx(area / model.mass, rel=1e-12)  # eq. (19)
    assert A[3, 1] == pytest.approx(-area / model.mass, rel=1e-12)
    assert A[3, 3] == pytest.approx(-model.viscous / model.mass, rel=1e-12)
    K = lin.valve_gain_p
    assert B[0, 0] == pytest.approx(K * g * rt / vp0, rel=1e-12)
    assert B[1, 0] == pytest.approx(-K * g * rt / vn0, rel=1e-12)
    assert B[2, 0] == 0.0 and B[3, 0] == 0.0
    assert lin.valve_gain_n == pytest.approx(-K, rel=1e-12)  # eq. (15): +K into p, -K into n
    # An equilibrium: no flow through a closed, leak-free valve, no motion, no net force.
    np.testing.assert_allclose(lin.f0, 0.0, atol=1e-9)


def test_valve_gain_at_the_paper_point_follows_from_eq_1():
    """K = d m_dot_p / d u at the null: half the full-opening slope of each metering edge (the
    one-sided slopes of filling and exhausting chamber p, averaged), per volt."""
    model = paper_model(Cylinder(through_rod=True))
    p0 = 4.5e5
    lin = linearise(model, OperatingPoint(p0, p0, 0.1))
    c = model.max_area / np.sqrt(R_AIR_J_PER_KG_K * model.temp)
    fill = c * model.p_supply * flow_fn(p0 / model.p_supply, model.b)[0]  # supply -> p, subsonic
    exhaust = c * p0 * flow_fn(model.p_atm / p0, model.b)[0]  # p -> atmosphere, choked
    expected = 0.5 * (fill + exhaust) / model.half_range_v
    assert lin.valve_gain_p == pytest.approx(expected, rel=1e-12)
    assert 1e-4 < lin.valve_gain_p < 1e-3  # kg/s/V: an MPYE-5-M5's order of magnitude


@pytest.mark.parametrize("cyl", PAPER_CYLINDERS)
def test_paper_point_has_two_zero_eigenvalues_and_a_pneumatic_spring_mode(cyl):
    """DESIGN.md: position and the stored air mass are integrators. The other pair is the
    mass on the air springs: lambda^2 + (F_f/M) lambda + (A/M) g A (P_p0/V_p0 + P_n0/V_n0) = 0."""
    model = paper_model(PAPER_CYLINDERS[cyl])
    p0, x = 4.5e5, 0.08
    lin = linearise(model, OperatingPoint(p0, p0, x), coulomb="ignore")
    eig = np.linalg.eigvals(lin.A)
    order = np.argsort(np.abs(eig))
    scale = np.abs(eig).max()
    assert np.all(np.abs(eig[order[:2]]) < 1e-9 * scale)
    pair = eig[order[2:]]
    vp0, vn0 = model.volumes(x)
    stiffness = model.area_p / model.mass * GAMMA_AIR * model.area_p * (p0 / vp0 + p0 / vn0)
    assert np.prod(pair).real == pytest.approx(stiffness, rel=1e-9)
    assert np.sum(pair).real == pytest.approx(-model.viscous / model.mass, rel=1e-9)
    assert np.all(pair.real < 0) and np.all(np.abs(pair.imag) > 0)  # a damped oscillation
    # The null space: position, and equal pressure changes in both chambers.
    for direction in ([0, 0, 1, 0], [1, 1, 0, 0]):
        np.testing.assert_allclose(lin.A @ np.array(direction, float), 0.0, atol=1e-12 * scale)


def observability(A, C):
    """The observability matrix, each row normalised (its powers of A span many decades)."""
    rows = np.vstack([C @ np.linalg.matrix_power(A, k) for k in range(A.shape[0])])
    norms = np.linalg.norm(rows, axis=1, keepdims=True)
    return np.divide(rows, norms, out=np.zeros_like(rows), where=norms > 0)


def test_position_alone_does_not_observe_the_pressures_at_the_paper_point():
    model = paper_model(Cylinder(through_rod=True))
    lin = linearise(model, OperatingPoint(4.5e5, 4.5e5, 0.1), coulomb="ignore")
    scale = np.diag([1e5, 1e5, 0.1, 1.0])  # states in comparable units for the rank
    A_s = np.linalg.solve(scale, lin.A @ scale)
    common_mode = np.array([1.0, 1.0, 0.0, 0.0])
    C_pos, _ = output_matrices(lin, ["position"])
    O_pos = observability(A_s, C_pos @ scale)
    np.testing.assert_allclose(O_pos @ common_mode, 0.0, atol=1e-12)  # unobservable direction
    assert np.linalg.matrix_rank(O_pos, tol=1e-9) == 3
    C_all, _ = output_matrices(lin, ["position", "pressure_p", "pressure_n"])
    O_all = observability(A_s, C_all @ scale)
    assert np.linalg.matrix_rank(O_all, tol=1e-9) == 4


# --- output matrices -----------------------------------------------------------------------

def test_output_matrices_select_states_and_build_acceleration_from_the_force_balance(model):
    lin = linearise(model, POINTS[2])
    C, D = output_matrices(lin, ["velocity"])  # eq. (20): y = [0 0 0 1] x
    np.testing.assert_array_equal(C, [[0, 0, 0, 1]])
    np.testing.assert_array_equal(D, [[0]])
    channels = ["pressure_n", "acceleration", "position", "pressure_p"]
    C, D = output_matrices(lin, channels)
    assert C.shape == (4, 4) and D.shape == (4, 1)
    for i, ch in enumerate(channels):
        if ch == "acceleration":
            np.testing.assert_array_equal(C[i], lin.A[3])
            np.testing.assert_array_equal(D[i], lin.B[3])
        else:
            expected = np.zeros(4)
            expected[STATE_NAMES.index(ch)] = 1.0
            np.testing.assert_array_equal(C[i], expected)
            assert D[i, 0] == 0.0
    C, D = output_matrices(lin, ["acceleration"])
    assert C.shape == (1, 4) and D.shape == (1, 1)
    with pytest.raises(ValueError):
        output_matrices(lin, ["valve_cmd"])


def test_acceleration_row_predicts_the_nonlinear_acceleration_change(model):
    point = POINTS[2]
    lin = linearise(model, point)
    C, D = output_matrices(lin, ["acceleration"])
    dx = np.array([200.0, -150.0, 1e-4, 1e-3])
    du = 1e-3
    s0 = float(model.opening_command(point.command_V))
    s1 = float(model.opening_command(point.command_V + du))
    y0 = np.array([point.pressure_p_Pa, point.pressure_n_Pa, point.position_m, point.velocity_m_per_s, s0])
    y1 = y0 + np.append(dx, s1 - s0)
    change = model.derivatives(y1, s1)[3] - model.derivatives(y0, s0)[3]
    assert (C @ dx + D[:, 0] * du)[0] == pytest.approx(change, rel=1e-3)


# --- discretisation ------------------------------------------------------------------------

@pytest.mark.parametrize("dt", [1e-3, 2e-3])
@pytest.mark.parametrize("point", [POINTS[0], POINTS[2], POINTS[3]], ids=["rest", "extending", "retracting"])
def test_discretise_equals_scipy_zoh(model, point, dt):
    lin = linearise(model, point)
    Ad, Bd = discretise(lin.A, lin.B, dt)
    Ad_ref, Bd_ref, *_ = cont2discrete((lin.A, lin.B, np.eye(4), np.zeros((4, 1))), dt, method="zoh")
    np.testing.assert_allclose(Ad, Ad_ref, rtol=1e-9, atol=1e-12 * np.abs(Ad_ref).max())
    np.testing.assert_allclose(Bd, Bd_ref, rtol=1e-9, atol=1e-12 * np.abs(Bd_ref).max())


@pytest.mark.parametrize("point", [POINTS[2], POINTS[3], POINTS[5]], ids=["extending", "retracting", "fast"])
def test_discretise_affine_propagates_the_affine_system_exactly(model, point):
    lin = linearise(model, point)
    dt = 2e-3
    Ad, Bd, fd = discretise_affine(lin, dt)
    x0 = np.array([3e3, -2e3, 5e-4, -0.02])
    u = 0.15
    rhs = lambda _t, x: lin.A @ x + lin.B[:, 0] * u + lin.f0  # noqa: E731
    scale = np.array([1e5, 1e5, 0.1, 1.0])
    sol = solve_ivp(rhs, (0.0, dt), x0, method="DOP853", rtol=1e-12, atol=1e-14 * scale)
    x1 = Ad @ x0 + Bd[:, 0] * u + fd
    np.testing.assert_allclose(x1 / scale, sol.y[:, -1] / scale, rtol=0, atol=1e-9)
    assert np.abs(x1 - x0).max() > 1.0  # one step moves the state: a real comparison


def test_discretisation_in_the_small_step_limit_is_euler(model):
    lin = linearise(model, POINTS[2])
    dt = 1e-8
    Ad, Bd, fd = discretise_affine(lin, dt)
    err = np.abs(Ad - np.eye(4) - lin.A * dt).max()
    assert err <= np.abs(lin.A @ lin.A).max() * dt**2  # second order: A^2 dt^2 / 2 bounds it
    assert err < 1e-3 * np.abs(lin.A * dt).max()
    # Rows without a direct input (x, v) get it at second order only.
    np.testing.assert_allclose(Bd, lin.B * dt, rtol=1e-4, atol=1e-6 * np.abs(lin.B * dt).max())
    np.testing.assert_allclose(fd, lin.f0 * dt, rtol=1e-4, atol=1e-6 * np.abs(lin.f0 * dt).max())


def test_discretisation_composes_over_steps(model):
    """exp(A 2dt) = exp(A dt)^2 and Bd(2dt) = Ad Bd + Bd: ZOH of a held input."""
    lin = linearise(model, POINTS[3])
    Ad1, Bd1 = discretise(lin.A, lin.B, 1e-3)
    Ad2, Bd2 = discretise(lin.A, lin.B, 2e-3)
    np.testing.assert_allclose(Ad2, Ad1 @ Ad1, rtol=1e-9, atol=1e-12 * np.abs(Ad2).max())
    np.testing.assert_allclose(Bd2, Ad1 @ Bd1 + Bd1, rtol=1e-9, atol=1e-12 * np.abs(Bd2).max())



# --- real-rig physics: polytropic air, a load, Stribeck friction, an ISO 6358 valve -----------

REAL_RIG = Rig().with_(
    cylinder=Cylinder(polytropic_index=1.2),
    load=Load(load_force_N=-14.7, load_force_slope_N_per_m=-120.0, stribeck_friction_N=6.0,
              stribeck_velocity_m_per_s=0.02, coulomb_pressure_slope_N_per_Pa=6e-6),
    valve=Valve(critical_pressure_ratio=0.3),
)


@pytest.mark.parametrize("point", POINTS, ids=lambda p: f"v{p.velocity_m_per_s:g}_u{p.command_V}")
def test_jacobian_of_a_real_rig_matches_finite_differences(point):
    # The load's position slope (A[3, 2]), the Stribeck term in the damping (A[3, 3]), the seal
    # friction's growth with pressure (A[3, 0], A[3, 1]) and the polytropic n in every pressure
    # row must all be in the analytic Jacobian.
    model = ActuatorModel(REAL_RIG)
    lin = linearise(model, point)
    A, B, f0 = numeric_linearisation(model, point)
    assert_close(lin.A, A)
    assert_close(lin.B.T, B.T)
    assert_close(lin.f0.reshape(1, -1), f0.reshape(1, -1), rtol=1e-12)
    assert lin.A[3, 2] == pytest.approx(-120.0 / model.mass)  # k_L / M, nonzero


def test_polytropic_index_scales_the_pressure_dynamics_and_the_load_shifts_the_force_balance():
    point = POINTS[2]
    base = linearise(ActuatorModel(Rig()), point)
    poly = linearise(ActuatorModel(Rig().with_(cylinder=Cylinder(polytropic_index=1.0))), point)
    # eq. (10)-(11) with n for gamma: every pressure-row term is proportional to n
    np.testing.assert_allclose(poly.A[:2], base.A[:2] * (1.0 / GAMMA_AIR), rtol=1e-12)
    np.testing.assert_allclose(poly.f0[:2], base.f0[:2] * (1.0 / GAMMA_AIR), rtol=1e-12)
    np.testing.assert_array_equal(poly.A[2:], base.A[2:])
    # K of eq. (15) is a mass flow per volt: it does not depend on n
    assert poly.valve_gain_p == pytest.approx(base.valve_gain_p, rel=1e-12)
    loaded = ActuatorModel(Rig().with_(load=Load(load_force_N=-30.0)))
    lin = linearise(loaded, point)
    assert lin.f0[3] - base.f0[3] == pytest.approx(-30.0 / loaded.mass, rel=1e-9)  # F_L / M
    np.testing.assert_array_equal(lin.A, base.A)  # a constant force moves no slope


def test_default_keys_leave_the_model_unchanged():
    # The new keys' defaults are the old model: adiabatic, no load, no Stribeck term.
    model = ActuatorModel(Rig())
    y = np.array([5.5e5, 2.5e5, 0.15, 0.12, 0.4])
    P = model.params.copy()
    from pneudiag.model.actuator import P_LOAD, P_LOAD_SLOPE, P_POLY, P_STRIBECK

    assert P[P_POLY] == GAMMA_AIR and P[P_LOAD] == 0.0 and P[P_LOAD_SLOPE] == 0.0 and P[P_STRIBECK] == 0.0
    d = model.derivatives(y, 0.4)
    v = y[3]
    force = y[0] * model.area_p - y[1] * model.area_n - model.p_atm * (model.area_p - model.area_n)
    expect = (force - model.viscous * v - model.coulomb * np.tanh(v / model.v_eps)) / model.mass
    assert d[3] == pytest.approx(expect, rel=1e-12)


def test_stribeck_friction_peaks_at_breakaway_and_decays_to_coulomb():
    model = ActuatorModel(REAL_RIG)
    ve = model.v_eps
    slow = float(model.friction(4 * ve)) - model.viscous * 4 * ve  # just past the tanh knee
    fast = float(model.friction(0.3)) - model.viscous * 0.3  # far beyond v_s
    assert slow == pytest.approx((model.coulomb + 6.0 * np.exp(-(4 * ve / 0.02) ** 2)) * np.tanh(4.0), rel=1e-12)
    assert fast == pytest.approx(model.coulomb, rel=1e-6)
    assert float(model.friction(-0.3)) == pytest.approx(-float(model.friction(0.3)))


# --- a lapped valve with a non-linear flow characteristic (valve.lap, valve.flow_exponent) ----

LAPPED = {"overlap": Rig().with_(valve=Valve(lap=0.03, flow_exponent=1.4)),
          "underlap": Rig().with_(valve=Valve(lap=-0.03, flow_exponent=1.4)),
          "underlap_linear": Rig().with_(valve=Valve(lap=-0.02))}


@pytest.mark.parametrize("rig_name", LAPPED)
@pytest.mark.parametrize("point", POINTS[1:], ids=lambda p: f"v{p.velocity_m_per_s:g}_u{p.command_V}")
def test_jacobian_of_a_lapped_valve_matches_finite_differences(rig_name, point):
    # B carries the edges' slope k e^(k-1) / (1 - lap) (model.valve.edge_opening).
    check_jacobian(ActuatorModel(LAPPED[rig_name]), point)


def test_an_overlapped_valve_has_no_gain_at_its_null_and_an_underlapped_one_has():
    point = OperatingPoint(4.0e5, 3.0e5, 0.05, 0.0, 5.0)
    assert linearise(ActuatorModel(LAPPED["overlap"]), point).valve_gain_p == 0.0  # inside the dead band
    under = linearise(ActuatorModel(LAPPED["underlap_linear"]), point).valve_gain_p
    linear = linearise(ActuatorModel(Rig()), point).valve_gain_p
    assert under > linear > 0.0  # both edges open at the null: twice the one-sided slope / (1 - lap), not its mean
