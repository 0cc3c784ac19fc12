"""Every registered residual generator through the same checks, then what each one detects.

Conformance (each generator in engine.generators.REGISTRY):
  - ``run(block)`` equals the stacked ``step`` outputs after ``reset(block)``, on a block with
    NaN samples (one channel, and a whole row) and a masked stretch: to 1e-8, NaN where NaN
    (what a generator gives inside a mask is its own: the Kalman filter keeps tracking there,
    the bank and parity give NaN);
  - ``residual_names`` has the output's width, and names only channels the block has;
  - healthy closed-loop residuals are of unit scale (mean |x| < 3) and finite outside masks
    (a windowed generator may add ``warmup_samples`` NaNs after each gap);
  - without the pressure_n channel it still runs and names no pressure_n residual.
Detection (seeded closed-loop 'track' scenarios, fault at 4 s):
  - ObserverBank.isolate_sensor names pressure_p for a pressure_p bias, position for a
    position bias and a stuck position sensor, and no sensor for a chamber-p leak;
  - ParityResidual: no_pressure_p stays quiet while the others respond to a pressure_p bias;
    no_chamber_p stays quiet while no_chamber_n responds to a chamber-p leak.
"""

from __future__ import annotations

import numpy as np
import pytest

from pneudiag.engine.bank import ObserverBank, first_rise
from pneudiag.engine.generator import Block
from pneudiag.engine.generators import REGISTRY
from pneudiag.engine.lpv import SENSORS
from pneudiag.engine.parity import ParityResidual
from pneudiag.engine.pipeline import prepare
from pneudiag.sim.faultspec import parse_fault
from pneudiag.sim.simulate import DEFAULT_CHANNELS, SimConfig, simulate

ONSET_S = 4.0
GENERATORS = sorted(REGISTRY)


def _prepared(model, rig, duration_s, seed, faults=(), channels=DEFAULT_CHANNELS):
    cfg = SimConfig(profile="track", duration_s=duration_s, seed=seed, channels=channels,
                    faults=tuple(parse_fault(f) for f in faults))
    log, _ = simulate(rig, cfg)
    return prepare(next(iter(log.actuators.values())), model)


def _make(name, model, prep):
    return REGISTRY[name](model, prep.dt, prep.block.present)


def _outside_gaps(block: Block, extra: int) -> np.ndarray:
    """Samples neither masked nor within ``extra`` samples after a masked or incomplete one."""
    gap = block.mask | ~np.isfinite(block.Y[:, block.present]).all(axis=1)
    out = ~gap
    for k in range(1, extra + 1):
        out[k:] &= ~gap[:-k]
    return out


def test_registry_has_every_generator():
    assert {"kalman", "bank", "parity"} <= set(REGISTRY)


# -- conformance ------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def gappy(model, rig):
    """3 s of closed-loop motion (fast moves among them) with a NaN stretch on one channel, a NaN
    row and a masked stretch."""
    prep = _prepared(model, rig, 3.0, seed=3)
    b = prep.block
    assert not b.mask[1000:].any()  # (prepare masks the start-up only)
    Y, mask = b.Y.copy(), b.mask.copy()
    Y[1100:1106, 1] = np.nan  # pressure_p drops out for 6 samples
    Y[1300, :] = np.nan  # a whole sample lost (not masked: the generators must cope)
    mask[1500:1560] = True
    prep.block = Block(b.t, b.u_open, Y, mask)
    return prep


@pytest.mark.parametrize("name", GENERATORS)
def test_run_equals_step(name, model, gappy):
    gen = _make(name, model, gappy)
    b = gappy.block
    batch = gen.run(b)
    gen.reset(b)
    online = np.array([gen.step(b.u_open[k], b.Y[k], bool(b.mask[k])) for k in range(len(b.t))])
    assert batch.shape == online.shape == (len(b.t), len(gen.residual_names))
    assert np.array_equal(np.isnan(batch), np.isnan(online))
    ok = np.isfinite(batch)
    assert ok.any(axis=0).all(), "every residual has values"
    np.testing.assert_allclose(online[ok], batch[ok], rtol=1e-8, atol=1e-9)


def test_parity_windows_touching_gaps_are_nan(model, gappy):
    gen = ParityResidual(model, gappy.dt, gappy.block.present)
    x = gen.run(gappy.block)
    s = gen.warmup_samples
    assert np.isnan(x[1500:1560 + s]).all() and np.isnan(x[1100:1106 + s]).all() and np.isnan(x[1300:1301 + s]).all()
    assert np.isfinite(x[1560 + s]).all() and np.isfinite(x[1106 + s]).all() and np.isfinite(x[1301 + s]).all()


@pytest.fixture(scope="module")
def healthy(model, rig):
    return _prepared(model, rig, 6.0, seed=5)


@pytest.mark.parametrize("name", GENERATORS)
def test_healthy_residuals_are_unit_scale(name, model, healthy):
    gen = _make(name, model, healthy)
    x = gen.run(healthy.block)
    assert x.shape[1] == len(gen.residual_names) > 0
    assert len(set(gen.residual_names)) == len(gen.residual_names)
    assert all(n.startswith(gen.name + ".") for n in gen.residual_names)
    ok = _outside_gaps(healthy.block, getattr(gen, "warmup_samples", 0))
    assert np.isfinite(x[ok]).all(), "no NaN outside masks"
    assert (np.mean(np.abs(x[ok]), axis=0) < 3.0).all()


@pytest.fixture(scope="module")
def no_pressure_n(model, rig):
    return _prepared(model, rig, 3.0, seed=6, channels=tuple(c for c in DEFAULT_CHANNELS if c != "pressure_n"))


@pytest.mark.parametrize("name", GENERATORS)
def test_missing_channel(name, model, no_pressure_n):
    b = no_pressure_n.block
    assert not b.present[SENSORS.index("pressure_n")]
    gen = _make(name, model, no_pressure_n)
    assert gen.residual_names and not any(n.endswith("pressure_n") for n in gen.residual_names)
    x = gen.run(b)
    assert x.shape == (len(b.t), len(gen.residual_names))
    ok = _outside_gaps(b, getattr(gen, "warmup_samples", 0))
    assert np.isfinite(x[ok]).all()
    assert (np.mean(np.abs(x[ok]), axis=0) < 3.0).all()


# -- detection --------------------------------------------------------------------------------------
SCENARIOS = {
    "pressure_p_bias": "sensor/pressure_p/bias:30kPa@4",
    "position_bias": "sensor/position/bias:2mm@4",
    "position_stuck": "sensor/position/stuck@4",
    "leak_p": "leakage/chamber_p/external:0.085mm^2@4",
}


@pytest.fixture(scope="module")
def scenario(model, rig):
    cache = {}

    def get(key):
        if key not in cache:
            prep = _prepared(model, rig, 8.0, seed=8, faults=(SCENARIOS[key],))
            bank = ObserverBank(model, prep.dt, prep.block.present)
            rb = bank.run(prep.block)
            # isolation starts at the change point (here the bank's first clear rise)
            inj = int(round(ONSET_S / prep.dt))
            onset = first_rise(rb, inj, prep.dt)
            cache[key] = (prep, bank, rb, inj if onset is None else onset)
        return cache[key]

    return get


@pytest.mark.parametrize("key, sensor", [("pressure_p_bias", "pressure_p"), ("position_bias", "position"),
                                         ("position_stuck", "position"), ("leak_p", None)])
def test_bank_isolates_sensor_faults(scenario, key, sensor):
    prep, bank, rb, onset = scenario(key)
    assert onset - int(round(ONSET_S / prep.dt)) < int(2.5 / prep.dt), "the bank responds to the fault"
    found, scores = bank.isolate_sensor(rb, onset)
    assert found == sensor, scores
    if sensor is None:  # a plant fault: every observer responds
        assert min(scores.values()) > 0.3, scores


def test_parity_isolates_pressure_bias(model, scenario):
    prep, _, _, onset = scenario("pressure_p_bias")
    par = ParityResidual(model, prep.dt, prep.block.present)
    scores = par.isolation_scores(par.run(prep.block), onset)
    assert scores["pressure_p"] < 0.2, scores
    assert scores["pressure_p"] == min(v for g, v in scores.items() if g != "all")
    # A constant pressure bias looks, over a 21 ms window, much like a force on the piston (and
    # the residual blind to the other pressure absorbs part of it): those stay low too. The
    # relations that use the biased pressure in the chamber and motion equations respond.
    for g in ("all", "position", "acceleration", "chamber_p", "chamber_n", "internal"):
        assert scores[g] > 1.0, (g, scores)


def test_parity_separates_chamber_leaks(model, scenario):
    prep, _, _, onset = scenario("leak_p")
    par = ParityResidual(model, prep.dt, prep.block.present)
    scores = par.isolation_scores(par.run(prep.block), onset)
    assert scores["chamber_p"] < 0.2, scores
    assert scores["chamber_n"] > scores["chamber_p"] + 0.4, scores
    assert scores["all"] > 0.3, scores
    assert "chamber_n" not in par.quiet_groups(scores)


def test_reversal_variance_is_the_friction_linearisation_error_across_the_knee(model):
    from pneudiag.engine.lpv import reversal_variance
    from pneudiag.model.actuator import HEALTHY, P_COUL, P_MASS, P_VEPS

    P, F, dt = model.params, HEALTHY.vector(), 1e-3
    ve = P[P_VEPS]
    bound = (2.0 * P[P_COUL] * dt / P[P_MASS]) ** 2 / 3.0  # the whole Coulomb jump for a whole step
    across = reversal_variance(3 * ve, -3 * ve, P, F, dt)
    assert 0.5 * bound < across <= bound
    assert reversal_variance(-3 * ve, 3 * ve, P, F, dt) == pytest.approx(across)  # symmetric
    # Where the tanh is a line (stuck, |v| << v_eps) or flat (sliding clear of v = 0) the
    # step's linearisation holds: no extra variance.
    assert reversal_variance(0.05 * ve, -0.05 * ve, P, F, dt) < 1e-4 * bound
    assert reversal_variance(40 * ve, 30 * ve, P, F, dt) < 1e-8 * bound
    assert reversal_variance(0.1, 0.1, P, F, dt) == 0.0


def test_a_fast_transient_is_predicted_in_relinearised_pieces():
    from pneudiag.engine.lpv import MAX_SUBSTEPS, SUBSTEP_PRESSURE_PA, SUBSTEP_SPOOL, SUBSTEP_VELOCITY_M_PER_S, substeps

    assert substeps(0.5 * SUBSTEP_PRESSURE_PA, -0.5 * SUBSTEP_PRESSURE_PA, 0.5 * SUBSTEP_VELOCITY_M_PER_S, 0.0) == 1
    assert substeps(-2.5 * SUBSTEP_PRESSURE_PA, 0.0, 0.0, 0.0) == 3  # the largest ratio, rounded up
    assert substeps(0.0, 0.0, 1.5 * SUBSTEP_VELOCITY_M_PER_S, 0.0) == 2
    assert substeps(0.0, 0.0, 0.0, 100 * SUBSTEP_SPOOL) == MAX_SUBSTEPS  # capped


def test_the_run_equals_step_block_has_cut_samples(model, gappy):
    # test_run_equals_step covers the re-linearised pieces only if its block has any.
    from pneudiag.engine.lpv import substeps

    gen = REGISTRY["kalman"](model, gappy.dt, gappy.block.present)
    dz = np.diff(gen.run_full(gappy.block)[4], axis=0)
    n = np.array([substeps(d[0], d[1], d[3], d[4]) for d in dz])
    assert (n > 1).sum() >= 20


# -- a real rig's physics: the load, Stribeck friction, polytropic air, ISO 6358 valve -------------
@pytest.fixture(scope="module")
def real_rig():
    from pneudiag.model.params import Cylinder, Load, Rig, Valve

    base = Rig()
    return base.with_(
        cylinder=Cylinder(polytropic_index=1.2),
        load=Load(load_force_N=-24.5, load_force_slope_N_per_m=-50.0, stribeck_friction_N=5.0,
                  stribeck_velocity_m_per_s=0.03, coulomb_pressure_slope_N_per_Pa=3e-6),
        valve=Valve(critical_pressure_ratio=0.3),
    )


@pytest.fixture(scope="module")
def real_model(real_rig):
    from pneudiag.model.actuator import ActuatorModel

    return ActuatorModel(real_rig)


@pytest.fixture(scope="module")
def real_gappy(real_model, real_rig):
    prep = _prepared(real_model, real_rig, 3.0, seed=5)
    b = prep.block
    Y = b.Y.copy()
    Y[1100:1106, 1] = np.nan  # past the start-up mask
    prep.block = Block(b.t, b.u_open, Y, b.mask)
    return prep


@pytest.mark.parametrize("name", GENERATORS)
def test_run_equals_step_on_a_real_rig(name, real_model, real_gappy):
    # The compiled batch path and the filterpy / ring-buffer step path agree with the load,
    # Stribeck friction and polytropic air in every kernel they share.
    gen = _make(name, real_model, real_gappy)
    b = real_gappy.block
    batch = gen.run(b)
    gen.reset(b)
    online = np.array([gen.step(b.u_open[k], b.Y[k], bool(b.mask[k])) for k in range(len(b.t))])
    assert np.array_equal(np.isnan(batch), np.isnan(online))
    ok = np.isfinite(batch)
    assert ok.any(axis=0).all()
    np.testing.assert_allclose(online[ok], batch[ok], rtol=1e-8, atol=1e-9)


@pytest.mark.parametrize("name", GENERATORS)
def test_a_real_rigs_healthy_residuals_are_unit_scale_only_with_its_physics(name, model, real_model, real_gappy):
    # The rig's own model keeps the healthy residuals small; the seed rig's model (no load,
    # adiabatic, eq. 2 valve, no Stribeck) on the same log does not.
    b = real_gappy.block
    ok = _outside_gaps(b, 25)
    ok[:500] = False  # the filters' start-up
    own = np.abs(_make(name, real_model, real_gappy).run(b))[ok]
    seed = np.abs(_make(name, model, real_gappy).run(b))[ok]
    assert np.nanmean(own) < 3.0
    assert np.nanmean(seed) > 1.5 * np.nanmean(own), (np.nanmean(seed), np.nanmean(own))


def test_reversal_variance_follows_the_stribeck_hump(real_model):
    from pneudiag.engine.lpv import reversal_variance
    from pneudiag.model.actuator import HEALTHY, P_COUL, P_MASS, P_STRIBECK, P_VEPS

    P, F, dt = real_model.params, HEALTHY.vector(), 1e-3
    ve = P[P_VEPS]
    pa = real_model.p_atm
    pp, pn = pa + 4e5, pa + 2e5  # 6 bar of summed gauge pressure: k_p adds 1.8 N to the level
    level = P[P_COUL] + real_model.coulomb_p * (pp + pn - 2 * pa)

    def rv(v0, v1):
        return reversal_variance(v0, v1, P, F, dt, pp + pn)

    def expected(v0, v1):  # the friction's departure from its tangent at v0, from ActuatorModel.friction
        phi = lambda v: float(real_model.friction(v, pp=pp, pn=pn)) - real_model.viscous * v  # noqa: E731
        h = 1e-7
        r = abs(phi(v1) - phi(v0) - (phi(v0 + h) - phi(v0 - h)) / (2 * h) * (v1 - v0))
        return (r * dt / P[P_MASS]) ** 2 / 3.0

    # Across the knee the jump is the breakaway level F_c + k_p p + F_s, not F_c alone.
    bound = (2.0 * (level + P[P_STRIBECK]) * dt / P[P_MASS]) ** 2 / 3.0
    across = rv(3 * ve, -3 * ve)
    coulomb_only = (2.0 * P[P_COUL] * dt / P[P_MASS]) ** 2 / 3.0
    assert across == pytest.approx(expected(3 * ve, -3 * ve), rel=1e-6)
    assert coulomb_only < 0.6 * bound < across
    # Anywhere, the variance is the law's departure from its tangent (the Stribeck slope included).
    vs = real_model.v_stribeck
    for v0, v1 in ((0.5 * vs, 1.5 * vs), (-2 * ve, 0.5 * ve), (2 * vs, 3 * vs), (-vs, -0.2 * vs)):
        assert rv(v0, v1) == pytest.approx(expected(v0, v1), rel=1e-5)
    # Far beyond it the law is a line again.
    assert rv(20 * vs, 21 * vs) < 1e-9 * bound


# -- a logged supply pressure is the model's input ---------------------------------------------------
@pytest.fixture(scope="module")
def supply_drop_log(model, rig):
    channels = DEFAULT_CHANNELS + ("supply_pressure",)
    return _prepared(model, rig, 8.0, seed=11, faults=("supply/supply/pressure_drop:100kPa@4",), channels=channels)


@pytest.mark.parametrize("name", GENERATORS)
def test_run_equals_step_with_a_supply_input(name, model, supply_drop_log):
    b = supply_drop_log.block
    assert b.supply is not None and np.nanmin(b.supply) < model.p_supply - 9e4
    gen = _make(name, model, supply_drop_log)
    batch = gen.run(b)
    gen.reset(b)
    step = gen.step
    takes_supply = "supply" in step.__code__.co_varnames
    online = np.array([step(b.u_open[k], b.Y[k], bool(b.mask[k]), b.supply[k]) if takes_supply else
                       step(b.u_open[k], b.Y[k], bool(b.mask[k])) for k in range(len(b.t))])
    ok = np.isfinite(batch)
    assert np.array_equal(np.isnan(batch), np.isnan(online))
    np.testing.assert_allclose(online[ok], batch[ok], rtol=1e-8, atol=1e-9)


def test_the_filter_takes_the_logged_supply_and_stays_quiet_through_a_supply_drop(model, supply_drop_log):
    # With the supply as its input the filter explains the slower filling; with the rig's fixed
    # supply (the log's channel ignored) the pressure residuals respond to the drop.
    b = supply_drop_log.block
    gen = REGISTRY["kalman"](model, supply_drop_log.dt, b.present)
    after = (b.t > 4.5) & ~b.mask
    before = (b.t > 1.0) & (b.t < 4.0) & ~b.mask
    used = gen.run(b)
    blind = gen.run(Block(b.t, b.u_open, b.Y, b.mask))  # supply=None
    p = [gen.residual_names.index("kalman.pressure_p"), gen.residual_names.index("kalman.pressure_n")]
    rms = lambda x, sel: float(np.sqrt(np.nanmean(x[sel][:, p] ** 2)))  # noqa: E731
    assert rms(used, after) < 1.5 * rms(used, before)
    assert rms(blind, after) > 2.0 * rms(used, after)
    # Before the drop the logged supply is the rig's plus sensor noise: about the same residuals.
    assert rms(used, before) == pytest.approx(rms(blind, before), rel=0.1)
