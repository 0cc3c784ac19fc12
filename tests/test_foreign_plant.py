"""The independent plant of benchmarks/foreign: independence from pneudiag's model, physics, seeds."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

from foreign import Fault, LogSpec, make_rig, nominal_faults, simulate_log  # noqa: E402
from foreign import plant  # noqa: E402

FOREIGN = ROOT / "benchmarks" / "foreign"
FORBIDDEN = ("pneudiag.model", "pneudiag.sim")


def _imports(path: Path) -> list[str]:
    names = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.append(node.module)
            names += [f"{node.module}.{a.name}" for a in node.names]
    return names


def test_plant_does_not_import_pneudiags_model_or_simulator():
    files = sorted(FOREIGN.glob("*.py"))
    assert {f.name for f in files} >= {"plant.py", "rigs.py", "generate.py", "__init__.py"}
    for f in files:
        bad = [n for n in _imports(f) if n.startswith(FORBIDDEN) or n in ("pneudiag.model", "pneudiag.sim")]
        assert not bad, f"{f.name} imports {bad}"
    # and at run time: generating a log loads neither
    code = ("import sys; sys.path.insert(0, 'benchmarks'); import foreign; "
            "foreign.simulate_log(foreign.make_rig(1), foreign.LogSpec('square', 0.5, 0)); "
            "bad = [m for m in sys.modules if m.startswith(('pneudiag.model', 'pneudiag.sim'))]; "
            "print(bad); sys.exit(1 if bad else 0)")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stdout + out.stderr


def _held(rig, seconds=3.0, faults=(), command=None, x0=0.5):
    """Open loop with the command held (the nameplate's null unless given)."""
    np_ = rig.nameplate
    import foreign.generate as gen

    def drive(rig_, profile, t, rng):
        return False, np.full_like(t, np_.null_V if command is None else command), {}

    orig = gen._drive
    gen._drive = drive
    try:
        return simulate_log(rig, LogSpec("square", seconds, 3, tuple(faults), start_position=x0), return_states=True)
    finally:
        gen._drive = orig


@pytest.mark.parametrize("seed", [1, 2, 3, 4, 5])
def test_held_valve_at_null_keeps_the_piston_nearly_still(seed):
    rig = make_rig(seed)
    _, _, st = _held(rig, 2.0, command=rig.null_true_V)  # the spool centred
    drift = abs(st[-1, plant.X] - st[0, plant.X])
    assert drift < 0.02 * rig.nameplate.stroke_m, f"{drift * 1e3:.1f} mm in 2 s at null"
    assert np.abs(st[:, plant.V]).max() < 0.05


@pytest.mark.parametrize("seed", [1, 3, 5])
def test_command_above_null_extends_the_piston(seed):
    rig = make_rig(seed)
    np_ = rig.nameplate
    log, _, st = _held(rig, 1.0, command=np_.null_V + 0.6 * np_.half_range_V, x0=0.3)
    x = log.actuator()["position"]
    assert x[-1] > x[0] + 0.2 * np_.stroke_m  # CONTRACT §1: above null, x grows
    assert st[-1, plant.PP] > st[-1, plant.PN]
    log, _, _ = _held(rig, 1.0, command=np_.null_V - 0.6 * np_.half_range_V, x0=0.7)
    x = log.actuator()["position"]
    assert x[-1] < x[0] - 0.2 * np_.stroke_m


@pytest.mark.parametrize("profile", ["square", "track"])
def test_pressures_stay_between_atmosphere_and_supply(profile):
    for seed in (2, 4):
        rig = make_rig(seed)
        _, _, st = simulate_log(rig, LogSpec(profile, 6.0, 1), return_states=True)
        for i in (plant.PP, plant.PN, plant.PTP, plant.PTN, plant.PS):
            assert st[:, i].min() > plant.P_ATM - 2e3
            assert st[:, i].max() < rig.regulator_Pa + 2e3
        assert st[:, plant.X].min() > -1e-3 and st[:, plant.X].max() < rig.nameplate.stroke_m + 1e-3


def test_leak_makes_a_held_chamber_decay():
    rig = make_rig(1)
    np_ = rig.nameplate
    # Piston on its extended stop, chamber p filled; a hole in p from 1 s with the spool stuck at
    # null: the trapped air's pressure falls, far faster than without the leak.
    cmd = np_.null_V
    leak = Fault("leakage", "chamber_p", "external", 0.5, 0.5 * rig.valve_max_area_m2)
    stuck = Fault("valve", "valve", "stuck", 0.5)
    _, _, healthy = _held(rig, 2.5, (stuck,), command=cmd)
    _, _, leaky = _held(rig, 2.5, (stuck, leak), command=cmd)
    k0, k1 = 500, 2500
    drop_healthy = healthy[k0, plant.PP] - healthy[k1, plant.PP]
    drop_leaky = leaky[k0, plant.PP] - leaky[k1, plant.PP]
    assert drop_leaky > 30e3
    assert drop_leaky > 5 * abs(drop_healthy)


@pytest.mark.parametrize("seed", [1, 2, 3, 4, 5])
def test_closed_loop_tracks_its_reference(seed):
    rig = make_rig(seed)
    L = rig.nameplate.stroke_m
    log, truth, st = simulate_log(rig, LogSpec("track-sine", 8.0, 4), return_states=True)
    t = log.time_s
    a, f = truth["drive"]["amplitude_m"], truth["drive"]["frequency_Hz"]
    ref = 0.5 * L + a * np.sin(2 * np.pi * f * t)
    x = st[:, plant.X]
    late = t > 2.0
    assert np.corrcoef(x[late], ref[late])[0, 1] > 0.8
    assert 0.6 < np.ptp(x[late]) / (2 * a) < 1.4  # over the reference's range, no overshoot to the stops
    assert np.sqrt(np.mean((x[late] - ref[late]) ** 2)) < 0.5 * a
    # point-to-point: within 5 % of the stroke of each target by the end of its dwell
    log, _, st = simulate_log(rig, LogSpec("track", 8.0, 4), return_states=True)
    x = st[:, plant.X]
    ref = log.actuator()["position"] * 0  # the reference is not logged: rebuild it from the same seed
    import foreign.generate as gen
    rng = np.random.default_rng(np.random.SeedSequence([0xF0E1, rig.seed, 4]))
    rng.uniform(0.2, 0.8)  # the start position draw
    _, ref, _ = gen._drive(rig, "track", t, rng)
    ends = np.flatnonzero(np.diff(ref) != 0)
    for k in ends[ends > 1000]:
        assert abs(x[k] - ref[k]) < 0.05 * L, f"{abs(x[k] - ref[k]) * 1e3:.1f} mm off the target at {t[k]:.2f} s"


def test_seeds_reproduce_and_differ():
    rig = make_rig(3)
    assert make_rig(3) == rig and make_rig(4) != rig
    a, _ = simulate_log(rig, LogSpec("track", 2.0, 7))
    b, _ = simulate_log(rig, LogSpec("track", 2.0, 7))
    c, _ = simulate_log(rig, LogSpec("track", 2.0, 8))
    for ch in ("valve_cmd", "position", "pressure_p", "pressure_n", "acceleration"):
        assert np.array_equal(a.actuator()[ch], b.actuator()[ch])
    assert not np.array_equal(a.actuator()["position"], c.actuator()["position"])


def test_rigs_span_the_sizes_asked_for():
    rigs = [make_rig(s) for s in range(1, 6)]
    bores = [r.nameplate.bore_m for r in rigs]
    assert min(bores) <= 0.025 and max(bores) >= 0.05
    assert all(0.1 <= r.nameplate.stroke_m <= 0.5 for r in rigs)
    assert all(0.5 <= r.moving_mass_kg <= 10 for r in rigs)
    assert all(4e5 <= r.nameplate.supply_gauge_Pa <= 8e5 for r in rigs)
    assert all(0.15 <= r.valve_b <= 0.45 and 1.0 <= r.polytropic <= 1.4 for r in rigs)


def test_sensor_faults_act_at_their_onset_and_truth_says_so():
    rig = make_rig(2)
    bias = Fault("sensor", "pressure_p", "bias", 1.0, 30e3)
    log0, _ = simulate_log(rig, LogSpec("square", 2.0, 5))
    log1, truth = simulate_log(rig, LogSpec("square", 2.0, 5, (bias,)))
    d = log1.actuator()["pressure_p"] - log0.actuator()["pressure_p"]
    t = log1.time_s
    assert np.all(np.abs(d[t < 1.0]) < 1.0)
    assert abs(np.median(d[t >= 1.0]) - 30e3) < 1e3
    assert truth["faults"][0]["class"] == "sensor" and truth["faults"][0]["magnitude"] == 30 and truth["faults"][0]["unit"] == "kPa"
    assert not truth["healthy"]


def test_every_nominal_fault_is_simulated():
    rig = make_rig(5)
    for cls, comp, kind, size in nominal_faults(rig):
        log, truth = simulate_log(rig, LogSpec("track", 0.6, 1, (Fault(cls, comp, kind, 0.3, size),)))
        assert np.all(np.isfinite(log.actuator()["position"])), (cls, comp, kind)
        assert truth["faults"][0]["kind"] == kind


def test_cli_writes_a_log_pneudiag_reads_with_its_truth(tmp_path):
    out = tmp_path / "leak.csv"
    run = subprocess.run([sys.executable, "benchmarks/foreign", "--rig", "2", "--profile", "square", "--duration", "3",
                          "--fault", "leakage/chamber_p/external*0.5@1.5", "-o", str(out)],
                         cwd=ROOT, capture_output=True, text=True, timeout=120, env={"PYTHONPATH": str(ROOT), "PATH": ""})
    assert run.returncode == 0, run.stderr
    from pneudiag.io import read_log

    log = read_log(out)
    act = log.actuator()
    assert set(act.channels) == {"valve_cmd", "position", "pressure_p", "pressure_n", "acceleration"}
    assert act.n_samples == 3001 and log.valve_null_v == make_rig(2).nameplate.null_V
    import json

    truth = json.loads((tmp_path / "leak.truth.json").read_text())
    f = truth["faults"][0]
    assert (f["class"], f["component"], f["kind"], f["onset_s"]) == ("leakage", "chamber_p", "external", 1.5)
    assert abs(f["magnitude_si"] - 0.5 * 0.05 * make_rig(2).valve_max_area_m2) < 1e-15
    bad = subprocess.run([sys.executable, "benchmarks/foreign", "--fault", "leakage/chamber_q/external@1", "-o", str(out)],
                         cwd=ROOT, capture_output=True, text=True, timeout=120, env={"PYTHONPATH": str(ROOT), "PATH": ""})
    assert bad.returncode != 0 and "not simulated" in bad.stderr
