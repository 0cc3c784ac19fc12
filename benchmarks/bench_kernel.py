"""Throughput of the compiled Kalman filter (engine.ekf.ekf_run), nominal and augmented.

    /work/venv/bin/python benchmarks/bench_kernel.py                      # time it
    /work/venv/bin/python benchmarks/bench_kernel.py --save-reference     # store inputs + outputs
    /work/venv/bin/python benchmarks/bench_kernel.py --check              # re-run, compare

A 60 s, 1 kHz 'track' log of the seed rig (seed 1) is prepared as `analyze` does
(engine.pipeline.prepare) and run through KalmanResidual.run_full once to compile, then
timed, best of 5; an augmented filter (6 states, 'plant:leak_p'; 7 states, a drift) is
timed the same way. The reference file holds each case's ekf_run *arguments* as well as
its outputs, so `--check` compares kernels on identical inputs even when the code that
builds the blocks (pipeline, kalman, isolate) changes meanwhile.

RESULTS (2026-12-13; nproc = 2, /proc/cpuinfo "Intel(R) Xeon(R) Processor", a KVM guest,
family 6 model 167, AVX-512; the machine was shared with other jobs, load average 2-5, so
single numbers move by +-30 %; numba 0.68.1, numpy 2.4.6, Python 3.11.7)

  command: /work/venv/bin/python benchmarks/bench_kernel.py      (wall clock, best of 5)
  "before" is this script run in an archive of git HEAD (the original ekf/lpv/linear/valve).

                                            before            after
  nominal, run_full (5 states)       199k-224k /s *     1.9M-2.2M /s   (~10x; ~0.45 us/sample)
  augmented, plant:leak_p (6)        148k-163k /s       460k-500k /s   (~3x)
  augmented, sensor_drift (7)         90k-139k /s       240k-285k /s   (~2x)
  (* 144k-156k in the first, more loaded, measurement; the brief quotes ~130k)
  first call with an empty numba cache: 11.3 s before, 13.8 s after.

Equality (--check: the ORIGINAL code's outputs on 16 cases, stored with their inputs in
/tmp/ekf_reference.npz: nominal with and without mask, with 5 % NaN cells and a NaN-row gap,
every HYP_* kind, 6 and 7 states, the stuck-spool NaN command): NaN patterns identical in
every output; worst max|diff| / max|ref| per column: innovations 1.3e-11, S_ii 9.7e-12,
NIS 7.0e-12, log-likelihood 3.7e-12, prior states 2.5e-11 (innovations element-wise against
|e| + sensor sigma: 7.8e-11). The batch path still matches filterpy's step path to 1.1e-11
(as before). expm_phi_apply(5/_aug) against the reference expm_phi on 2405 of the filter's
own matrices: 6e-15.

What each change buys (the final nominal loop, ~415 ns/sample in 1000-sample slices timed
interleaved; the cost of undoing one change at a time):
  - discretisation: the original expm_phi (allocating, 8 + 2s dense products, phi1 as a
    matrix) +2200 ns; the same algorithm allocation-free but dense with runtime sizes +735 ns;
    kept: Paterson-Stockmeyer (4 products instead of 8), phi1 only applied to the vector
    f (the squarings then act on a vector), 5 x 5 products that skip the spool row's zeros,
    written with locals so they run in place.  Same order-8 polynomial and the same s as
    before, so the same approximation; no fewer squarings, no lower order.
  - no full Jacobian at the prior: only H is needed there, unit rows plus the force
    balance's row (exact; the brief's "reuse the prior's A" approximation was not needed),
    +203 ns if the prior's Jacobian is computed again.
  - the Jacobian called directly in the loop instead of through lpv.continuous +91 ns.
  - the Jacobian kernel (model.linear, model.valve): eq. (2)'s two powers from one exp(log),
    1 / sqrt(R T) once, reciprocals instead of ~12 divisions, tanh and sech^2 from one exp,
    leak orifices skipped when closed, _orifice_c inlined: +83 ns with the original one.
  - P = Ad P Ad' on locals with Ad's spool row +18 ns; one log per sample instead of four
    bought 6 ns and was not kept.
  - FMA contraction and the numpy error model on the pure arithmetic (NaN handling unchanged);
    numba-IR inlining only for small helpers (inlining the Jacobian everywhere gained 7 % and
    cost 2 minutes of compile time: not kept).
  Augmented filters: allocation-free general loop, block algebra for states that are random
  walks (exp of [[N, G], [0, 0]] from 5 x 5 products), H's zeros skipped; drift (7 states,
  a non-zero hypothesis block) keeps the dense form.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pneudiag.engine.calibration import calibration_for  # noqa: E402
from pneudiag.engine.ekf import ekf_run  # noqa: E402
from pneudiag.engine.generator import Block, FilterTuning, measurement_variances  # noqa: E402
from pneudiag.engine.hypotheses import ESTIMATORS  # noqa: E402
from pneudiag.engine.kalman import KalmanResidual, initial_state  # noqa: E402
from pneudiag.engine.lpv import NZ, scale_vector  # noqa: E402
from pneudiag.engine.pipeline import prepare  # noqa: E402
from pneudiag.model.actuator import N_PARAMS, ActuatorModel  # noqa: E402
from pneudiag.model.params import Rig  # noqa: E402
from pneudiag.sim.simulate import SimConfig, simulate  # noqa: E402

REFERENCE = Path(os.environ.get("EKF_REFERENCE", "/tmp/ekf_reference.npz"))
ARGS = ("u_open", "Y", "used", "mask", "P", "F0", "q", "r", "z0", "P0", "dt", "scale", "hyp_kind", "hyp_index",
        "half_range")
OUTPUTS = ("innov", "svar", "nis", "loglik", "zs", "z_end", "P_end")
# Augmented hypotheses checked against the reference: every HYP_* kind, 6 and 7 states.
AUGMENTED = ("plant:leak_p", "plant:leak_internal", "plant:valve_gain_loss", "plant:supply_drop",
             "plant:friction_increase", "valve_null_shift", "sensor_bias:pressure_p",
             "sensor_drift:position", "sensor_gain:acceleration", "sensor_gain:pressure_n")
_P0_WINDOW = np.array([2e3, 2e3, 1e-4, 0.01, 0.02]) ** 2  # as engine.isolate


def setup(duration_s: float = 60.0, seed: int = 1):
    rig = Rig()
    model = ActuatorModel(rig)
    log, _ = simulate(rig, SimConfig(profile="track", duration_s=duration_s, seed=seed))
    prep = prepare(log.actuator(), model, log.valve_null_v)
    tuning = calibration_for(rig).tuning
    gen = KalmanResidual(model, prep.dt, prep.block.present, tuning)
    return model, prep, tuning, gen


def gappy(block: Block, seed: int = 7) -> Block:
    """The same block with missing cells (NaN) in single channels and whole-row gaps."""
    rng = np.random.default_rng(seed)
    Y = block.Y.copy()
    Y[rng.random(Y.shape) < 0.05] = np.nan
    Y[20000:20050] = np.nan
    mask = block.mask | ~np.isfinite(Y).any(axis=1)
    return Block(block.t, block.u_open, Y, mask)


def nominal_args(model, gen, block: Block, mask=None) -> dict:
    z0, P0 = initial_state(model, block)
    return dict(u_open=block.u_open, Y=block.Y, used=gen.used, mask=block.mask if mask is None else mask,
                P=model.params, F0=gen.F, q=gen.q, r=gen.r, z0=z0, P0=P0, dt=gen.dt, scale=gen.scale,
                hyp_kind=0, hyp_index=-1, half_range=model.half_range_v)


def augmented_args(model, gen, block: Block, tuning: FilterTuning, est, u_open=None, spool_var0=None) -> dict:
    """ekf_run's arguments for an estimator, built as engine.isolate._run builds them."""
    z0w, _ = initial_state(model, block)
    n_aug = est.n_params if est is not None and est.hyp_kind is not None else 0
    th = est.theta_scale if n_aug else 1.0
    z0 = np.concatenate([z0w, np.zeros(n_aug)])
    scale = np.concatenate([scale_vector(), np.full(n_aug, th)])
    p0 = np.concatenate([_P0_WINDOW, np.full(n_aug, (3 * th) ** 2)])
    if spool_var0 is not None:
        p0[4] = spool_var0
    q = np.concatenate([tuning.vector(), np.full(n_aug, th**2 / 10.0)])
    if n_aug == 2:
        q[NZ] = (th * 1e-3) ** 2
        p0[NZ] = (th * 0.1) ** 2
    return dict(u_open=block.u_open if u_open is None else u_open, Y=block.Y, used=gen.used, mask=block.mask,
                P=model.params, F0=np.array([1.0, 0, 0, 0, 0, 1.0]), q=q, r=measurement_variances(model),
                z0=z0, P0=np.diag(p0), dt=float(np.median(np.diff(block.t))), scale=scale,
                hyp_kind=est.hyp_kind if n_aug else 0, hyp_index=est.hyp_index if n_aug else -1,
                half_range=model.half_range_v)


def build_cases(model, prep, tuning, gen) -> dict[str, dict]:
    b = prep.block
    bg = gappy(b)
    cases = {"nominal": nominal_args(model, gen, b),
             "nominal_unmasked": nominal_args(model, gen, b, np.zeros(len(b.t), dtype=np.bool_)),
             "nominal_gappy": nominal_args(model, gen, bg)}
    for name in AUGMENTED:
        cases[name] = augmented_args(model, gen, b, tuning, ESTIMATORS[name])
    held = FilterTuning(tuning.q_pressure, tuning.q_position, tuning.q_velocity, 1e-9)
    cases["valve_stuck"] = augmented_args(model, gen, b, held, None, np.full_like(b.u_open, np.nan), 0.3**2)
    cases["plant:leak_p_gappy"] = augmented_args(model, gen, bg, tuning, ESTIMATORS["plant:leak_p"])
    cases["sensor_drift:position_gappy"] = augmented_args(model, gen, bg, tuning, ESTIMATORS["sensor_drift:position"])
    return cases


def load_case(ref, name: str) -> dict:
    a = {k: ref[f"{name}/arg/{k}"] for k in ARGS}
    for k in ("dt", "half_range"):
        a[k] = float(a[k])
    for k in ("hyp_kind", "hyp_index"):
        a[k] = int(a[k])
    if len(a["P"]) < N_PARAMS:
        # A reference saved before the parameter vector grew (polytropic index, load, Stribeck
        # appended): the new fields at the defaults that leave the model as it was.
        a["P"] = np.concatenate([a["P"], ActuatorModel(Rig()).params[len(a["P"]):]])
    return a


def call(args: dict):
    return ekf_run(*(args[k] for k in ARGS))


def best_of(fn, repeats: int = 5) -> float:
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def column_rel(a, b) -> tuple[float, bool]:
    """Max over columns of max|a - b| / max|b| (finite cells), and whether the NaNs coincide."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    same_nan = bool(np.array_equal(np.isnan(a), np.isnan(b)))
    a2 = a.reshape(a.shape[0], -1) if a.ndim > 1 else a.reshape(-1, 1)
    b2 = b.reshape(b.shape[0], -1) if b.ndim > 1 else b.reshape(-1, 1)
    worst = 0.0
    for j in range(b2.shape[1]):
        ok = np.isfinite(a2[:, j]) & np.isfinite(b2[:, j])
        if not ok.any():
            continue
        ref = np.max(np.abs(b2[ok, j]))
        d = float(np.max(np.abs(a2[ok, j] - b2[ok, j])))
        worst = max(worst, d / ref if ref > 0 else d)
    return worst, same_nan


def pointwise_rel(a, b, floor) -> float:
    """Max |a - b| / (|b| + floor_c), element-wise: innovations against the sensor noise std."""
    ok = np.isfinite(a) & np.isfinite(b)
    cols = np.nonzero(ok)[1]
    return float(np.max(np.abs(a[ok] - b[ok]) / (np.abs(b[ok]) + floor[cols]))) if ok.any() else 0.0


def check_expm(model, gen, zs, u_open, every: int = 50) -> tuple[float, float, int]:
    """expm_phi_apply, expm_phi_apply5 and expm_phi_apply_aug (what the filters use) against
    expm_phi (the reference form, order-8 Taylor with the same scaling) on the filter's own
    matrices, nominal and augmented (leak, null shift, friction, bias; theta = 0.3 theta_scale):
    max |difference| / max |reference| of exp(M) and of phi1(M) g over the states zs[::every]."""
    from pneudiag.engine.ekf import _model
    from pneudiag.engine.lpv import expm_phi, expm_phi_apply, expm_phi_apply5, expm_phi_apply_aug
    dE = dphi = 0.0
    count = 0
    hyps = [None] + [ESTIMATORS[e] for e in ("plant:leak_p", "valve_null_shift", "plant:friction_increase",
                                            "sensor_bias:pressure_p")]
    for est in hyps:
        n = NZ + (1 if est else 0)
        sc = np.concatenate([gen.scale, [est.theta_scale]]) if est else gen.scale
        A, f = np.empty((n, n)), np.empty(n)
        scratch = (np.empty((4, 4)), np.empty(4), np.empty(4), np.empty((NZ, NZ)), np.empty(NZ))
        for k in range(0, len(zs), every * 4 if est else every):
            z = np.concatenate([zs[k], [0.3 * est.theta_scale]]) if est else zs[k]
            _model(z, u_open[k], model.params, gen.F, est.hyp_kind if est else 0, est.hyp_index if est else -1,
                   model.half_range_v, A, f, *scratch)
            M = A * sc[None, :] / sc[:, None] * gen.dt
            g = f / sc + (np.arange(n) >= NZ)  # a theta component in g too
            E_ref, Phi_ref = np.empty((n, n)), np.empty((n, n))
            expm_phi(M, E_ref, Phi_ref)
            pg_ref = Phi_ref @ g
            for kind in ("dense", "fast"):
                E, v = np.empty((n, n)), g.copy()
                w = [np.empty((n, n)) for _ in range(6)] + [np.empty(n) for _ in range(7)]
                if kind == "dense":
                    expm_phi_apply(M, E, v, *w[:12])
                elif n == NZ:
                    expm_phi_apply5(M, E, v, *w[:5], *w[6:11])
                else:
                    expm_phi_apply_aug(M, E, v, *w[:5], *w[6:13])
                dE = max(dE, float(np.max(np.abs(E - E_ref)) / np.max(np.abs(E_ref))))
                dphi = max(dphi, float(np.max(np.abs(v - pg_ref)) / np.max(np.abs(pg_ref))))
            count += 1
    return dE, dphi, count


def check_step_path(gen, block: Block, n: int = 4000):
    """Batch (ekf_run) against filterpy's step path on the first n samples: max |residual diff|."""
    sub = Block(block.t[:n], block.u_open[:n], block.Y[:n], block.mask[:n])
    batch = gen.run(sub)
    gen.reset(sub)
    online = np.array([gen.step(float(sub.u_open[k]), sub.Y[k], bool(sub.mask[k])) for k in range(n)])
    ok = np.isfinite(batch)
    return float(np.max(np.abs(batch[ok] - online[ok]))), bool(np.array_equal(np.isnan(batch), np.isnan(online)))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--save-reference", action="store_true", help=f"store cases and outputs in {REFERENCE}")
    ap.add_argument("--check", action="store_true", help="compare with the reference and the filterpy path")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--no-time", action="store_true")
    args = ap.parse_args(argv)

    t0 = time.perf_counter()
    model, prep, tuning, gen = setup()
    b = prep.block
    n = len(b.t)
    gen.run_full(b)  # compile (or load the cache)
    print(f"setup + first call {time.perf_counter() - t0:.1f} s; {n} samples; channels used {gen.used.tolist()}")

    if not args.no_time:
        t_nom = best_of(lambda: gen.run_full(b), args.repeats)
        print(f"nominal   5 states, KalmanResidual.run_full : {n / t_nom:12,.0f} samples/s  ({t_nom * 1e3:7.1f} ms)")
        for name in ("plant:leak_p", "sensor_drift:position"):
            a = augmented_args(model, gen, b, tuning, ESTIMATORS[name])
            call(a)
            t_aug = best_of(lambda: call(a), args.repeats)
            print(f"augmented {len(a['z0'])} states, {name:22s}: {n / t_aug:12,.0f} samples/s  ({t_aug * 1e3:7.1f} ms)")

    if not args.no_time and REFERENCE.exists():
        # The same inputs in every checkout (the reference file's), for before/after numbers.
        for name in ("nominal", "plant:leak_p", "sensor_drift:position"):
            a = load_case(np.load(REFERENCE), name)
            call(a)
            t = best_of(lambda: call(a), args.repeats)
            m = len(a["u_open"])
            print(f"reference case {name:22s} ({len(a['z0'])} states), ekf_run: {m / t:12,.0f} samples/s  ({t * 1e3:7.1f} ms)")

    if args.save_reference:
        cases = build_cases(model, prep, tuning, gen)
        data = {}
        for name, a in cases.items():
            for k in ARGS:
                data[f"{name}/arg/{k}"] = np.asarray(a[k])
            for k, v in zip(OUTPUTS, call(a)):
                data[f"{name}/out/{k}"] = np.asarray(v)
        np.savez(REFERENCE, **data)
        print(f"saved {len(cases)} cases (arguments and outputs) to {REFERENCE}")
    if args.check:
        ref = np.load(REFERENCE)
        names = sorted({key.split("/")[0] for key in ref.files}, key=lambda s: (s.count(":"), s))
        print(f"{'case':28s} {'innov/pt':>8s} | column-relative max |diff| / max |ref|")
        worst = {}
        for name in names:
            a = load_case(ref, name)
            out = call(a)
            parts = []
            for k, v in zip(OUTPUTS, out):
                want = ref[f"{name}/out/{k}"]
                if k == "z_end":  # one column per state
                    v, want = v.reshape(1, -1), want.reshape(1, -1)
                d, same_nan = column_rel(v, want)
                worst[k] = max(worst.get(k, 0.0), d)
                parts.append(f"{k} {d:.1e}{'' if same_nan else ' NAN-MISMATCH'}")
            e = pointwise_rel(out[0], ref[f"{name}/out/innov"], np.sqrt(a["r"]))
            worst["innov/pt"] = max(worst.get("innov/pt", 0.0), e)
            print(f"{name:28s} {e:8.1e} | " + ", ".join(parts))
        print("worst: " + ", ".join(f"{k} {v:.1e}" for k, v in worst.items()))
        dE, dphi, count = check_expm(model, gen, gen.run_full(b)[4], b.u_open)
        print(f"expm_phi_apply(5) vs expm_phi on {count} of the filter's matrices: exp(M) {dE:.1e}, "
              f"phi1(M) g {dphi:.1e} (max |diff| / max |ref|)")
        d, same_nan = check_step_path(gen, b)
        print(f"batch vs filterpy step path (first 4000 samples): max |normalised residual diff| {d:.2e}, "
              f"NaNs {'identical' if same_nan else 'DIFFER'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
