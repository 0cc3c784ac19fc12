"""Parity space (Chow-Willsky): redundancy relations of the re-linearised model over a moving window.

Model. At an operating point z0 = [P_p0, P_n0, x0, v0, s0] measured from the log (both
pressures and the position as window means, the velocity as the position difference across
the window, the spool at the mean command), the actuator is linearised (model.linear.jacobian:
eq. 13-19 without the paper's restrictions) and the spool lag appended, ds/dt = (u - s)/tau:

    dz/dt = f(z0, u0) + A (z - z0) + B (u - u0) + E_g f_g          f_g: a fault of group g

and discretised by zero-order hold (as model.linear.discretise):
    dz[k+1] = Ad dz[k] + Bd du[k] + Gam f(z0, u0) + Gam E_g f_g[k],   dz = z - z0, du = u - u0.
The outputs are the measured channels (eq. 20 generalised, as model.linear.output_matrices):
position and pressures select a state; acceleration is the fourth row of A (eq. 19) about
h0 = raw_acceleration(z0) = f_3(z0), so a force fault reaches it directly too (D_g).

Window. Over s + 1 samples, every channel divided by its noise std (R^-1/2):
    Y = H h0 + O dz0 + T_u (U - u0) + T_f f(z0, u0) + T_w w + T_g F_g + v
    O   = [C; C Ad; ...; C Ad^s]                  (the unknown initial state, spool included)
    T_u, T_f, T_w, T_g the block Toeplitz sums C Ad^(i-1-j) {Bd, Gam, I, Gam E_g} (+ D_g at i = j).
W0, rows an orthonormal basis of the left null space of O, gives residuals
W0 (Y - H h0 - T_u (U - u0) - T_f f) that do not depend on the unknown state. A structured
residual for group g uses the left null space of [O, T_g] instead: it is blind to any time
course of fault g, so the group whose residual stays quiet while the others respond is the
one at fault:
    sensor groups (each present channel)  an additive fault on that channel (its rows drop out)
    chamber_p / chamber_n   an additive mass flow into that chamber (a leak, a valve edge)
    internal                a flow from p to n (gamma R T / V out of p, into n)
    force                   a force on the piston (friction, a load), also seen by the accelerometer
plus "all", the unstructured residual (blind to nothing), for detection.

One number per group. A group's parity vector has d_g components (about (s+1)p - 5 - s).
They are whitened by their predicted covariance (measurement noise, I after R^-1/2, plus the
process noise of FilterTuning through W T_w, as in the Kalman filter), so q_g, their squared
norm, is chi-square with d_g dof under H0: the window's generalised likelihood ratio for
"the model, except for group g, does not hold". The residual is

    parity.no_<g> = ln(q_g / d_g)

healthy ~0 (std ~sqrt(2/d_g) for a perfect model, ~0.4 on the seed rig's simulated logs);
a fault that multiplies the parity power k-fold adds ln k, the scale of the observer bank's
residual (engine.bank). Why not one signed parity vector per group: which of its d_g
directions to pick is arbitrary, a single one can be orthogonal to the very fault to be
seen, and the quadratic form uses all the redundancy of the window. Why the log: q grows
with the square of the fault, so a post-onset mean would be one spike's; the log puts all
groups on one comparable scale.

Schedule. Re-linearising and taking null spaces costs ~1.5 ms (s = 20), far too much per
sample. The stretch's model (O, W0, the groups' bases, the covariance) is recomputed from
the window ending at a refresh sample and applied to every window ending before the next
one. Refreshes follow the data: every REFRESH_S (100 ms) at rest, sooner (but at most every
MIN_REFRESH_S, 10 ms) once the command, a pressure, the velocity or the acceleration has
moved by MOVED since the last refresh, about 15 refreshes per second on 'track' logs. What
a stretch's model does not fix is re-centred per window: each window's own operating point
(means, velocity, command) and f(z0, u0) enter through H h0, T_u u0 and T_f f, so the
stretch's Jacobians act only on deviations within a window, where their error is second
order. Measured on two healthy 30 s 'track' logs (residual std, 99.9th percentile, speed
with single-threaded BLAS): fixed 20 ms 0.38-0.40, 4.2-4.6, ~8k samples/s; fixed 50 ms
0.49-0.55, 4.8-5.0, ~20k/s; this schedule 0.34-0.35, 3.3-3.4, ~35k/s.
The batch path applies each stretch's maps to all its windows at once (sliding_window_view);
the step path keeps a ring buffer and takes the same refresh decisions on the same numbers
(``_schedule``), so both give the same residuals.

Window length: s = WINDOW_ORDER = 20 (21 samples, 21 ms at 1 kHz), by measurement on
simulated closed-loop logs: a 0.085 mm^2 leak adds ~1 kPa per 10 ms, so its parity power
grows like s^3 against the noise; the healthy spread stayed flat from s = 10 to 20 while the
leak's rise tripled (0.13 -> 0.42, log power). Shorter windows suit fast faults only; the
cost per refresh grows like s^3 (the brief's ceiling was ~20).

Masks. Windows touching a masked sample, or a NaN of a used channel or of the command,
give NaN. Missing channels: the model uses the channels present; a group whose sensor is
absent is skipped, and so is a plant group that the remaining relations cannot tell from
"all". A missing pressure's operating point comes from the force balance (eq. 12) with the
measured acceleration (or zero), a missing position's from mid-stroke; without a logged
command the spool is an unknown constant of each window.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from numpy.lib.stride_tricks import sliding_window_view

from ..model.actuator import HEALTHY, ActuatorModel
from ..model.linear import jacobian
from .bank import PRE_WINDOW_S, quiet_one, rise_scores
from .generator import Block, FilterTuning, measurement_variances, register
from .lpv import SENSORS

NZ = 5  # pp, pn, x, v, s
_STATE_OF_CHANNEL = (2, 0, 1, 3)  # position -> x, pressure_p -> P_p, pressure_n -> P_n, (acceleration: row 3 of A)
_STATE_SCALE = np.array([1e5, 1e5, 1e-2, 1e-1, 1.0])  # bar, bar, cm, dm/s: a well-scaled O for the QR/SVD
WINDOW_ORDER = 20
REFRESH_S = 0.1  # the longest a stretch's model is kept
MIN_REFRESH_S = 0.01  # the shortest, however fast the operating point moves
# A stretch ends early when the operating point has moved this far from the refresh sample's
# (opening command, P_p, P_n (Pa), velocity over the window (m/s), acceleration (m/s^2)).
MOVED = np.array([0.2, 1e4, 1e4, 0.06, 10.0])
PLANT_GROUPS = ("chamber_p", "chamber_n", "internal", "force")
# isolate: the quietest structured residual names its group if its log power rose by less than
# QUIET and every other's by at least SEPARATION more. Smaller than the observer bank's: a
# 21 ms window sees a slow fault (a 0.085 mm^2 leak) as a log-power rise of only ~0.2-0.5.
QUIET = 0.15
SEPARATION = 0.15
RATIO = 0.5
POST_WINDOW_S = 1.0


def _left_null(M: np.ndarray, rank: int) -> np.ndarray:
    """Orthonormal rows spanning the left null space of M, taking M to have ``rank``
    (a complete QR when M has full column rank, the generic case; else an SVD)."""
    if M.shape[1] == 0:
        return np.eye(M.shape[0])
    if rank == M.shape[1] and M.shape[0] >= rank:
        return np.linalg.qr(M, mode="complete")[0][:, rank:].T
    return np.linalg.svd(M, full_matrices=True)[0][:, rank:].T


def _col_basis(M: np.ndarray, rank: int) -> np.ndarray:
    """Orthonormal columns spanning the column space of M (taken to have ``rank``)."""
    if rank == M.shape[1]:
        return np.linalg.qr(M, mode="reduced")[0]
    return np.linalg.svd(M, full_matrices=False)[0][:, :rank]


def _rank(M: np.ndarray) -> int:
    if M.size == 0:
        return 0
    sv = np.linalg.svd(M, compute_uv=False)
    return int((sv > sv[0] * 1e-9).sum()) if sv[0] > 0 else 0


def _zoh(A: np.ndarray, B: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Zero-order hold as model.linear.discretise: exp([[A, B], [0, 0]] dt), here by scaling and
    squaring a Taylor series (A is well scaled) rather than scipy's expm, whose threaded BLAS
    calls take ~3 ms on a 12 x 12 matrix on a busy machine (17 us single-threaded)."""
    n, m = B.shape
    M = np.zeros((n + m, n + m))
    M[:n, :n], M[:n, n:] = A * dt, B * dt
    norm = np.abs(M).sum(axis=1).max()
    sq = int(math.ceil(math.log2(norm / 0.25))) if norm > 0.25 else 0
    Ms = M / 2.0**sq
    E = np.eye(n + m)
    term = np.eye(n + m)
    for j in range(1, 11):
        term = term @ Ms / j
        E = E + term
    for _ in range(sq):
        E = E @ E
    return E[:n, :n], E[:n, n:]


@njit(cache=True)
def _derivatives(Z, P, F, out):
    """f(z) of the four model states (eq. 10-12) at each row of Z (n, 5)."""
    A4 = np.empty((4, 4))
    dfds = np.empty(4)
    f4 = np.empty(4)
    for k in range(Z.shape[0]):
        jacobian(Z[k, 0], Z[k, 1], Z[k, 2], Z[k, 3], Z[k, 4], P, F, True, A4, dfds, f4)
        for i in range(4):
            out[k, i] = f4[i]


@njit(cache=True)
def _schedule(feats, moved, n_min, n_max):
    """Refresh samples: the first, then whenever n_max samples have passed, or n_min have and a
    feature has moved more than ``moved`` from its value at the last refresh (NaN: no evidence)."""
    n = feats.shape[0]
    due = np.zeros(n, dtype=np.bool_)
    last = 0
    for k in range(n):
        if k == 0 or k - last >= n_max:
            due[k] = True
        elif k - last >= n_min:
            for j in range(feats.shape[1]):
                if abs(feats[k, j] - feats[last, j]) > moved[j]:
                    due[k] = True
                    break
        if due[k]:
            last = k
    return due


@register
class ParityResidual:
    """Structured parity residuals of the re-linearised model over a moving window of s + 1 samples."""

    name = "parity"

    def __init__(self, model: ActuatorModel, dt: float, present, tuning: FilterTuning = FilterTuning(),
                 order: int = WINDOW_ORDER, refresh: int | None = None, min_refresh: int | None = None,
                 moved=MOVED, faults=HEALTHY):
        self.model, self.dt, self.tuning = model, dt, tuning
        self.s = int(order)
        self.warmup_samples = self.s  # a window touching a gap is NaN: s samples after each one
        self.refresh = int(refresh) if refresh else max(1, int(round(REFRESH_S / dt)))
        n_min = int(min_refresh) if min_refresh else max(1, int(round(MIN_REFRESH_S / dt)))
        self.min_refresh = min(self.refresh, n_min)
        self.moved = np.asarray(moved, dtype=float)
        present = np.asarray(present, dtype=bool)
        self.present = present
        self.chan = np.flatnonzero(present)  # indices into SENSORS of the channels used
        self.p = len(self.chan)
        self.sigma = np.sqrt(measurement_variances(model))[self.chan]
        self.F = faults.vector()
        self.q = tuning.vector()  # continuous spectral densities of pp, pn, x, v, spool
        self._pe = model.equilibrium_pressures()
        self.groups, self.ranks, self.dims = [], {}, {}
        self._configure(True)
        self.residual_names = [f"{self.name}.{'all' if g == 'all' else 'no_' + g}" for g in self.groups]

    def _configure(self, has_command: bool) -> None:
        """Which groups have residuals, and their structural ranks, from a generic operating point."""
        self.has_command = has_command
        if self.p == 0:
            return
        named = bool(self.groups)
        cands = self.groups if named else ["all"] + [SENSORS[c] for c in self.chan] + list(PLANT_GROUPS)
        d = self._design(self._nominal_point(), cands, ranks=None)
        d0 = d["dims"]["all"]
        if not named:
            self.groups = [g for g in cands if d["dims"][g] > 0 and not (g in PLANT_GROUPS and d["dims"][g] >= d0)]
        self.ranks = dict(d["ranks"])
        self.dims = {g: d["dims"][g] for g in self.groups}

    # -- operating points ---------------------------------------------------------------------------
    def _nominal_point(self):
        pp, pn = self._pe
        return np.array([pp, pn, self.model.stroke / 2, 0.05, 0.1]), 0.1

    def _fill(self, x0, pp0, pn0, a0, v0):
        """Operating-point values of absent channels: mid-stroke, and pressures from the force balance (eq. 12)."""
        m = self.model
        ap, an, pa = m.area_p, m.area_n, m.p_atm
        if x0 is None:
            x0 = np.full_like(v0, m.stroke / 2)
        acc = a0 if a0 is not None else np.zeros_like(v0)
        fric = m.friction(v0) - m.external_force(x0)  # friction less the load (eq. 12's other forces)
        # The Coulomb level's growth with pressure, k_p (P_p + P_n - 2 P_atm) tanh(v / v_eps):
        # linear in the unknown pressure, so eq. (12) still solves for it directly.
        kth = m.coulomb_p * np.tanh(np.asarray(v0, float) / m.v_eps)
        if pp0 is None and pn0 is None:
            pp0, pn0 = np.full_like(v0, self._pe[0]), np.full_like(v0, self._pe[1])
        elif pp0 is None:
            pp0 = (m.mass * acc + fric + kth * (pn0 - 2 * pa) + pn0 * an + pa * (ap - an)) / (ap - kth)
        elif pn0 is None:
            pn0 = (pp0 * ap - pa * (ap - an) - fric - kth * (pp0 - 2 * pa) - m.mass * acc) / (an + kth)
        return x0, pp0, pn0

    def _stretch_point(self, Yw: np.ndarray, uw: np.ndarray, mw: np.ndarray, prev):
        """z0, u0 for a stretch's model: means of the unmasked finite samples of the window
        ending at the refresh sample; ``prev`` (or the nominal point) where a channel has none."""
        good = ~mw
        means = {}
        for c in range(4):
            if self.present[c]:
                v = Yw[good, c]
                v = v[np.isfinite(v)]
                if not len(v):
                    return prev if prev is not None else self._nominal_point()
                means[c] = np.array([v.mean()])
        v0 = np.zeros(1)
        if self.present[0]:
            idx = np.flatnonzero(good & np.isfinite(Yw[:, 0]))
            if len(idx) >= 2:
                v0[0] = (Yw[idx[-1], 0] - Yw[idx[0], 0]) / ((idx[-1] - idx[0]) * self.dt)
        u0 = 0.0
        if self.has_command:
            uu = uw[good & np.isfinite(uw)]
            u0 = float(uu.mean()) if len(uu) else (prev[1] if prev is not None else 0.0)
        x0, pp0, pn0 = self._fill(means.get(0), means.get(1), means.get(2), means.get(3), v0)
        return np.array([pp0[0], pn0[0], x0[0], v0[0], u0 if self.has_command else 0.0]), u0

    def _window_points(self, Yw: np.ndarray, uw: np.ndarray):
        """Each window's own operating point, for windows without gaps: Yw (n, s+1, p) of the
        used channels, uw (n, s+1). Returns h0 (n, p) and f (n, 5) at z0, and u0 (n,)."""
        n = Yw.shape[0]
        means = Yw.mean(axis=1)
        col = {c: means[:, i] for i, c in enumerate(self.chan)}
        v0 = np.zeros(n)
        if self.present[0]:
            i = int(np.flatnonzero(self.chan == 0)[0])
            v0 = (Yw[:, -1, i] - Yw[:, 0, i]) / (self.s * self.dt)
        x0, pp0, pn0 = self._fill(col.get(0), col.get(1), col.get(2), col.get(3), v0)
        u0 = uw.mean(axis=1) if self.has_command else np.zeros(n)
        Z = np.column_stack([pp0, pn0, x0, v0, u0])
        f = np.zeros((n, NZ))
        _derivatives(Z, self.model.params, self.F, f)  # f[:, 4] = (u0 - s0) / tau = 0 with s0 = u0
        h0 = np.column_stack([f[:, 3] if c == 3 else Z[:, _STATE_OF_CHANNEL[c]] for c in self.chan])
        return h0, f, u0

    def _features(self, Y: np.ndarray, u: np.ndarray) -> np.ndarray:
        """(n, 5) what the refresh schedule watches: command, pressures, velocity over the window
        (x_k - x_k-s) / (s dt), acceleration; NaN where absent. ``Y`` (n, 4) raw, ``u`` (n,)."""
        n, s = Y.shape[0], self.s
        feats = np.full((n, 5), np.nan)
        if self.has_command:
            feats[:, 0] = u
        feats[:, 1:3] = Y[:, 1:3]
        if n > s:
            feats[s:, 3] = (Y[s:, 0] - Y[:-s, 0]) / (s * self.dt)
        feats[:, 4] = Y[:, 3]
        return feats

    # -- the model of one stretch ---------------------------------------------------------------
    def _continuous(self, z0):
        m = self.model
        A4, dfds, f4 = np.zeros((4, 4)), np.zeros(4), np.zeros(4)
        jacobian(z0[0], z0[1], z0[2], z0[3], z0[4], m.params, self.F, True, A4, dfds, f4)
        A = np.zeros((NZ, NZ))
        A[:4, :4] = A4  # eq. (17)-(19) and the flow-pressure terms
        A[:4, 4] = dfds  # eq. (15): K per unit opening
        B = np.zeros(NZ)
        if self.has_command:
            A[4, 4] = -1.0 / m.tau
            B[4] = 1.0 / m.tau
        vp, vn = m.volumes(z0[2])
        grt = m.grt  # n R T: a mass flow's pressure rate, eq. (10)-(11) with the polytropic n
        E = {
            "chamber_p": np.array([grt / vp, 0, 0, 0, 0]),  # kg/s into p, eq. (10)
            "chamber_n": np.array([0, grt / vn, 0, 0, 0]),  # kg/s into n, eq. (11)
            "internal": np.array([-grt / vp, grt / vn, 0, 0, 0]),  # kg/s from p to n
            "force": np.array([0, 0, 0, 1.0 / m.mass, 0]),  # N on the piston, eq. (12)
        }
        return A, B, E

    def _design(self, op, groups, ranks):
        """The maps of one stretch, in whitened units: for a window with data Yt (whitened,
        time-major), inputs U (s), own operating point (h0, f, u0),
            rt = Yt Wt' - U WTu' + h0 Mh' + (f / scale) Mf' + u0 mu       (d0: the "all" residual, white)
        and for each group Q_g, an orthonormal basis of what the group's fault can do to rt:
        its residual is rt with that part removed. ``ranks`` None: find them numerically."""
        z0, _ = op
        s, p, dt = self.s, self.p, self.dt
        A, B, E = self._continuous(z0)
        sc = _STATE_SCALE
        # Scaled state coordinates z = diag(sc) zt; fault columns normalised (only their direction counts).
        At = A * sc[None, :] / sc[:, None]
        Et = {g: E[g] / sc for g in PLANT_GROUPS}
        Et = {g: v / np.linalg.norm(v) for g, v in Et.items()}
        Ad, Bc = _zoh(At, np.column_stack([B / sc, np.eye(NZ)]), dt)
        Bd, Gam = Bc[:, 0], Bc[:, 1:]  # Gam = int_0^dt exp(A t) dt: the ZOH of a constant drift
        # Output rows, eq. (20) generalised: a selected state, or the force balance's row of A (eq. 19).
        wt = 1.0 / self.sigma  # R^-1/2
        C = np.zeros((p, NZ))
        D = {g: np.zeros(p) for g in PLANT_GROUPS}
        for i, c in enumerate(self.chan):
            if c == 3:
                C[i] = A[3] * sc
                for g in PLANT_GROUPS:
                    D[g][i] = Et[g][3] * sc[3] * wt[i]  # a force moves the measured acceleration at once
            else:
                j = _STATE_OF_CHANNEL[c]
                C[i, j] = sc[j]
        C = C * wt[:, None]
        # Markov parameters CA[i] = C Ad^i, i = 0..s, and the block Toeplitz index of C Ad^(i-1-j).
        CA = np.empty((s + 1, p, NZ))
        M = np.eye(NZ)
        for i in range(s + 1):
            CA[i] = C @ M
            M = Ad @ M
        L = (s + 1) * p
        O = CA.reshape(L, NZ)
        lag = np.arange(s + 1)[:, None] - 1 - np.arange(s)[None, :]  # (s+1, s): i - 1 - j
        below = lag >= 0
        lagc = np.where(below, lag, 0)

        def toeplitz(V, direct=None):
            """sum_j C Ad^(i-1-j) V w_j over the window: (L, s * k); with ``direct``, + D w_i: (L, s + 1)."""
            V = V.reshape(NZ, -1)
            k = V.shape[1]
            G = CA[:s] @ V  # (s, p, k)
            T = (G[lagc] * below[:, :, None, None]).transpose(0, 2, 1, 3).reshape(L, s * k)
            if direct is not None:  # (k = 1) w_j reaches y_j directly too, and w_s only that way
                Dg = np.zeros((s + 1, p, s + 1))
                Dg[np.arange(s + 1), :, np.arange(s + 1)] = direct
                Dg = Dg.reshape(L, s + 1)
                Dg[:, :s] += T
                T = Dg
            return T

        Tu = toeplitz(Bd)
        Tf = toeplitz(Gam).reshape(L, s, NZ).sum(axis=1)  # a constant drift f over the window
        keep = self.q > 0
        Tw = toeplitz(np.diag(np.sqrt(self.q * dt) / sc)[:, keep])  # process noise w ~ N(0, Q dt)
        H = np.zeros((L, p))
        H[np.arange(L), np.tile(np.arange(p), s + 1)] = np.tile(wt, s + 1)
        if ranks is None:
            ranks = {"all": _rank(O)}
        W0 = _left_null(O, ranks["all"])
        WTw = W0 @ Tw
        # r0 = W0 e has covariance I (measurement noise, whitened) + W0 Tw Tw' W0' (process noise);
        # with L0 L0' that, rt = L0^-1 r0 is white: |rt|^2 is the chi-square of "all".
        L0 = np.linalg.cholesky(np.eye(W0.shape[0]) + WTw @ WTw.T)
        Wt = np.linalg.solve(L0, W0)  # numpy's solve: scipy's LAPACK wrappers take ms here (threaded BLAS)
        WTu = Wt @ Tu
        out = {"Wt": Wt, "WTu": WTu, "Mh": -(Wt @ H), "Mf": -(Wt @ Tf),
               "mu": WTu.sum(axis=1) if self.has_command else np.zeros(Wt.shape[0]),
               "Q": {}, "dims": {"all": W0.shape[0]}, "ranks": {"all": ranks["all"]}}
        # Group g: the parity vectors blind to g are N W0 with N M = 0, M = W0 T_g. In the white
        # coordinates rt their own whitened residual is rt less its projection on span(L0^-1 M):
        # q_g = |rt - Q Q' rt|^2, Q an orthonormal basis of Wt T_g (a thin QR, cheaper than a
        # complete null space and a Cholesky factor per group).
        names = [SENSORS[c] for c in self.chan]
        for g in groups:
            if g == "all":
                continue
            if g in PLANT_GROUPS:
                Mt = Wt @ toeplitz(Gam @ Et[g], D[g] if np.any(D[g]) else None)
            else:
                Mt = Wt[:, np.arange(s + 1) * p + names.index(g)]  # an additive fault on that channel, any time course
            rg = ranks.get(g)
            if rg is None:
                rg = _rank(Mt)
            out["ranks"][g] = rg
            out["dims"][g] = Wt.shape[0] - rg
            out["Q"][g] = _col_basis(Mt, rg)
        return out

    def _stretch(self, op):
        d = self._design(op, self.groups, self.ranks)
        return (d["Wt"].T.copy(), d["WTu"].T.copy(), d["Mh"].T.copy(), (d["Mf"] / _STATE_SCALE).T.copy(), d["mu"],
                [d["Q"].get(g) for g in self.groups])

    def _residuals(self, maps, Yw, Uw, h0, f, u0) -> np.ndarray:
        """(n, groups) ln(q_g / d_g) for n gap-free windows: Yw (n, s+1, p) raw, Uw (n, s+1)."""
        Wt, WTu, Mh, Mf, mu, Q = maps
        n = Yw.shape[0]
        Yt = (Yw / self.sigma).reshape(n, -1)
        rt = Yt @ Wt - Uw[:, :self.s] @ WTu + h0 @ Mh + f @ Mf + u0[:, None] * mu
        out = np.empty((n, len(self.groups)))
        for j, g in enumerate(self.groups):
            if self.dims[g] <= 0:  # (no relation left for this group, e.g. without a logged command)
                out[:, j] = np.nan
                continue
            r = rt if Q[j] is None else rt - (rt @ Q[j]) @ Q[j].T
            out[:, j] = np.log(np.einsum("ij,ij->i", r, r) / self.dims[g])
        return out

    # -- batch ------------------------------------------------------------------------------------
    def _begin(self, block: Block) -> None:
        has = bool(np.isfinite(block.u_open).any())
        if has != self.has_command and self.groups:
            self._configure(has)

    def run(self, block: Block) -> np.ndarray:
        self._begin(block)
        n, s = len(block.t), self.s
        out = np.full((n, len(self.groups)), np.nan)
        if not self.groups or n <= s:
            return out
        Y = block.Y[:, self.chan]
        u = block.u_open if self.has_command else np.zeros(n)
        bad = block.mask | ~np.isfinite(Y).all(axis=1) | ~np.isfinite(u)
        # (n - s, s + 1, p): the window ending at k = s..n-1
        Ywin = sliding_window_view(Y, s + 1, axis=0).transpose(0, 2, 1)
        Uwin = sliding_window_view(u, s + 1)
        good = ~sliding_window_view(bad, s + 1).any(axis=1)
        starts = np.flatnonzero(_schedule(self._features(block.Y, block.u_open), self.moved, self.min_refresh,
                                          self.refresh))
        op = None
        for kr, kn in zip(starts, np.append(starts[1:], n)):
            lo = max(0, kr - s)
            op = self._stretch_point(block.Y[lo:kr + 1], block.u_open[lo:kr + 1], block.mask[lo:kr + 1], op)
            a, b = max(kr, s), kn
            if b <= a:
                continue
            idx = np.flatnonzero(good[a - s:b - s]) + a - s
            if not len(idx):
                continue
            maps = self._stretch(op)
            Yw, Uw = Ywin[idx], Uwin[idx]
            out[idx + s] = self._residuals(maps, Yw, Uw, *self._window_points(Yw, Uw))
        return out

    # -- online -----------------------------------------------------------------------------------
    def reset(self, block: Block) -> None:
        self._begin(block)
        s = self.s
        self._k = 0
        self._Y = np.full((s + 1, 4), np.nan)
        self._u = np.full(s + 1, np.nan)
        self._m = np.ones(s + 1, dtype=bool)
        self._bad = np.ones(s + 1, dtype=bool)
        self._op = None
        self._maps = None
        self._last = 0
        self._last_feats = None

    def step(self, u_open: float, y: np.ndarray, masked: bool = False) -> np.ndarray:
        s, k = self.s, self._k
        y = np.asarray(y, dtype=float)
        u = float(u_open) if self.has_command else 0.0
        for buf, val in ((self._Y, y), (self._u, u_open if self.has_command else np.nan), (self._m, bool(masked)),
                         (self._bad, bool(masked) or not np.isfinite(y[self.chan]).all() or not math.isfinite(u))):
            buf[:-1] = buf[1:]
            buf[-1] = val
        self._k += 1
        out = np.full(len(self.groups), np.nan)
        if not self.groups:
            return out
        # the schedule's features, with the batch path's arithmetic (_features)
        v = (y[0] - self._Y[0, 0]) / (s * self.dt) if k >= s else np.nan
        feats = np.array([float(u_open) if self.has_command else np.nan, y[1], y[2], v, y[3]])
        due = k == 0 or k - self._last >= self.refresh or (
            k - self._last >= self.min_refresh and bool((np.abs(feats - self._last_feats) > self.moved).any()))
        if due:
            self._last, self._last_feats = k, feats
            lo = max(0, s - k)  # the buffer's filled part: the last min(k + 1, s + 1) samples
            self._op = self._stretch_point(self._Y[lo:], self._u[lo:], self._m[lo:], self._op)
            self._maps = None
        if k < s or self._bad.any():
            return out
        if self._maps is None:
            self._maps = self._stretch(self._op)
        Yw = self._Y[None, :, self.chan]
        Uw = (self._u if self.has_command else np.zeros(s + 1))[None, :]
        return self._residuals(self._maps, Yw, Uw, *self._window_points(Yw, Uw))[0]

    # -- isolation ---------------------------------------------------------------------------------
    def isolation_scores(self, residuals: np.ndarray, onset_index: int, post_window_s: float = POST_WINDOW_S,
                         pre_window_s: float = PRE_WINDOW_S) -> dict[str, float]:
        """Rise (log power ratio) of each group's residual after ``onset_index``, "all" included."""
        return rise_scores(residuals, self.groups, onset_index, self.dt, post_window_s, pre_window_s)

    def quiet_groups(self, scores: dict[str, float], quiet: float = QUIET) -> list[str]:
        """The structured groups whose residual stayed below ``quiet``: the candidates for the fault."""
        return sorted((g for g, v in scores.items() if g != "all" and math.isfinite(v) and v < quiet), key=scores.get)

    def isolate(self, residuals: np.ndarray, onset_index: int, post_window_s: float = POST_WINDOW_S,
                quiet: float = QUIET, separation: float = SEPARATION,
                ratio: float = RATIO) -> tuple[str | None, dict[str, float]]:
        """The group (sensor name or plant group) whose structured residual stays quiet while every
        other responds; None when several stay quiet (see ``quiet_groups``) or none clearly does."""
        scores = self.isolation_scores(residuals, onset_index, post_window_s)
        return quiet_one({g: v for g, v in scores.items() if g != "all"}, quiet, separation, ratio), scores
