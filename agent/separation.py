"""Separation in the follower's horizon QP (beyond the paper; docs/formation.md): every robot keeps at
least ``min_separation_m`` (+ a tracking margin) from each neighbour's broadcast plan at the QP's
sample times, through linearised separating-plane constraints solved by PIQP.

The non-convex condition ‖p_i(τ_k) − p_j(τ_k)‖ ≥ d at a sample time τ_k is replaced by a half-space,

    n_kᵀ (p_i(τ_k) − p_j(τ_k)) ≥ d,    n_k a unit vector,                                    (S)

which implies it (Cauchy–Schwarz: ‖x‖ ≥ nᵀx), so (S) is safe for *any* unit n_k; the choice only decides
how conservative it is. n_k is the direction from the neighbour's plan p_j(τ_k) to this robot's
*previous* plan p̄_i(τ_k) (the linearisation point: the plan it flew into this replan, so successive
replans form a sequential convex programme) — horizontal when the two are further apart horizontally
than vertically, so robots pass beside each other, never over (the downwash) — rotated about +z by a
bias angle that grows with the
pair's closing speed −n_kᵀ(v̄_i − v_j): both robots of a pair compute the same angle and so the same
plane (n_ji = −n_ij), and a head-on pair — which a straight blend of two swapping robots always is —
slides past on the right instead of stopping face to face. At zero closing speed (holding a shape)
there is no bias and no extra conservatism.

The QP in the null space of eq. (7)'s equalities: with a* the unconstrained optimum (the KKT path),
every plan meeting the initial conditions is a = a* + N z, and because a* is optimal the cost is
cost(a*) + zᵀ(NᵀHN)z exactly. N is chosen H-orthonormal (NᵀHN = I), so the constrained problem is the
projection of the origin onto a polyhedron,

    minimise ‖z‖²   subject to   G z ≥ h,                                                     (P)

3 × 8 variables for a degree-11 plan (x, y, z; the yaw is unconstrained and stays a*), one row per
(neighbour, sample). Rows are generated: PIQP first sees the rows within ``_BAND_M`` (5 cm) of their bound at
a*, then any row the answer violates, until all hold. When a* already keeps every distance at every
sample, (P) is not solved at all (the fast path of today's planner).

A neighbour unheard for longer than ``silent_after_s`` is kept away from with a radius growing at
``silent_growth_mps`` (up to ``silent_radius_max_m``) about its last plan: most likely a lossy link, and
its plan still says where it flies. Unheard for ``dead_after_s`` (the fleet's failure timeout, when its
weight goes to 0) it is presumed a dead agent whose vehicle the firmware failsafe has flown since
``silent_after_s`` (the command timeout) after it was last heard: level (so only drag slows it),
descending at ``descent_mps``, motors cut on the ground. It is then kept clear of as that vehicle would
move (:func:`failsafe_coast`): from its last plan's state when the failsafe took over, coasting with its
horizontal velocity decaying at ``coast_tau_s``, descending through the failsafe's v_z loop — and as a
**column** down to the ground (:attr:`Obstacle.floor_m`: a descending vehicle may be anywhere below its
path, and once down it is a wreck), the radius standing for what the model leaves out (wind, the last
command's tilt before the timeout, a neighbour's downwash). It is never forgotten: a robot that fell
silent but still flies (a dead radio) keeps clear of the others itself, from their plans; the others
keep clear of where its vehicle would be if it were dead.

Pure: no I/O, no clock reads (``last_*`` figures are measurements, never inputs).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from formflight.wire.poly import PiecewisePolynomial
from formflight.wire.vehicle import FAILSAFE_DESCENT_GAIN_PER_S, FAILSAFE_DESCENT_MPS, GRAVITY_MPS2

__all__ = ["SeparationConfig", "Obstacle", "SeparationInfeasible", "SeparatingPlanes", "obstacles_from",
           "failsafe_coast", "failsafe_coast_from", "column_points"]

_BAND_M = 0.05  # rows within this of their bound at the unconstrained optimum are handed to PIQP first
_ROW_TOL_M = 1e-6  # a row counts as violated beyond this
_MAX_ROUNDS = 4
_NS = 1_000_000_000
# The failsafe's v_z loop is proportional on the vehicle's own estimate, so it settles short of its descent
# speed by ε g / k with ε the thrust error it cannot see (unit spread, battery sag: ~5 % in the lab plant,
# docs/plant.md): 0.34 m/s, against 0.35-0.40 measured. Predicting the slower descent errs high, which is
# the safe side for a column's top.
_FAILSAFE_THRUST_ERROR = 0.05


class SeparationInfeasible(RuntimeError):
    """No plan from the current state keeps the separation at every sample (the caller falls back)."""


@dataclass(frozen=True)
class SeparationConfig:
    """Settings of the separation constraints (``[formation]``, docs/scenario.md).

    Attributes:
        min_separation_m: d, the least distance between two robots' centres (m).
        margin_m: plans keep d + margin apart, so the robots (each a few cm off its plan) keep d (m).
        silent_after_s: a neighbour whose last plan arrived longer ago than this is predicted as its failsafe
            would fly it (from this long after it was last heard: the firmware's command timeout).
        silent_growth_mps: how fast that prediction's radius grows (m/s) ...
        silent_radius_max_m: ... up to this (m), where it stays (a silent robot is never forgotten).
        dead_after_s: silent this long, a neighbour is presumed dead (its vehicle flown by the failsafe;
            before, a lossy link: its last plan with the growing radius). The fleet's failure timeout.
        column_lookahead_s: until then its failsafe column too, at the samples this far ahead only (s): the
            clearance a robot has now is kept, while a live robot's lossy link brakes no one (docs/formation.md).
        seen_radius_m: the radius about a silent robot as the mocap saw it (m; its state's error and the
            failsafe's first moments), growing at ``silent_growth_mps`` with the sighting's age.
        exit_speed_mps, brake_mps2: a robot that cannot keep an obstacle's distance from where it is (one
            appeared or grew next to it or in its way) is asked only to brake its closing speed at this
            deceleration (m/s²), then back away at this speed (m/s), rather than given no plan.
        coast_tau_s: the failsafe's level coast: horizontal speed decays as exp(−t/τ) (s; drag).
        descent_mps, descent_gain_per_s: the failsafe's descent speed as flown (m/s; below the firmware's
            0.5: its proportional loop settles short) and its v_z loop gain (1/s).
        ground_z_m: the floor of a silent robot's column (m).
        first_sample_s: constraints at the QP's sample times from here on (s): earlier, the plan is fixed
            by the initial state up to jerk (its position can move ~τ⁴ only), so a row there can't be acted on.
        bias_rad: the separating plane's rotation about +z at full closing speed (the right-hand rule).
        bias_speed_mps: the closing speed at which the full bias applies (m/s; linear below).
        max_accel_mps2: a constrained plan asking more acceleration than this at a sample counts as
            infeasible (the robot could not fly it).
    """

    min_separation_m: float = 0.59
    margin_m: float = 0.05
    silent_after_s: float = 0.25
    silent_growth_mps: float = 0.25
    silent_radius_max_m: float = 0.25
    dead_after_s: float = 1.0
    column_lookahead_s: float = 0.25
    seen_radius_m: float = 0.05
    exit_speed_mps: float = 0.5
    brake_mps2: float = 5.0
    coast_tau_s: float = 1.5
    descent_mps: float = FAILSAFE_DESCENT_MPS - _FAILSAFE_THRUST_ERROR * GRAVITY_MPS2 / FAILSAFE_DESCENT_GAIN_PER_S
    descent_gain_per_s: float = FAILSAFE_DESCENT_GAIN_PER_S
    ground_z_m: float = 0.0
    first_sample_s: float = 0.15
    bias_rad: float = math.radians(30.0)
    bias_speed_mps: float = 0.5
    max_accel_mps2: float = 20.0

    @property
    def keep_m(self) -> float:
        """The distance plans keep between centres (m)."""
        return self.min_separation_m + self.margin_m


@dataclass(frozen=True, eq=False)
class Obstacle:
    """A robot to keep clear of: its plan (which holds its end value), the extra radius of its uncertainty
    (m; 0 for a neighbour heard recently) and, for a silent one, the floor of its column (m; None: a point
    on the plan). A column is every point from ``floor_m`` up to the plan's height + ``radius_m`` below
    the plan's horizontal position: kept clear of beside it, or above its top (:func:`column_points`)."""

    id: int
    plan: PiecewisePolynomial
    radius_m: float = 0.0
    floor_m: float | None = None
    lookahead_s: float | None = None  # rows only at the samples up to this far ahead (None: all)


def column_points(obs_p: np.ndarray, obstacles: Sequence[Obstacle], ref_z: np.ndarray) -> np.ndarray:
    """``obs_p`` (J, K, 3) with each column obstacle's height moved to its point nearest ``ref_z`` (K,):
    the separating plane of (S) then holds for the whole column — horizontal when ``ref_z`` is within its
    height (every point of the column has the same nᵀp), tilted up from its top when above it."""
    out = obs_p
    for n, o in enumerate(obstacles):
        if o.floor_m is None:
            continue
        if out is obs_p:
            out = obs_p.copy()
        out[n, :, 2] = np.clip(ref_z, o.floor_m, obs_p[n, :, 2] + o.radius_m)
    return out


_COAST_KNOTS_S = (0.0, 0.1, 0.25, 0.5, 0.75, 1.0, 1.5, 2.0, 3.0, 4.0, 6.0, 9.0)


def failsafe_coast(plan: PiecewisePolynomial, heard_ns: int, cfg: SeparationConfig) -> PiecewisePolynomial:
    """Where a silent robot's vehicle goes if its agent is dead: its last ``plan`` (heard at ``heard_ns``)
    until the failsafe takes over at t_f = heard + ``silent_after_s``, then :func:`failsafe_coast_from`
    its state on that plan at t_f."""
    t_f = int(heard_ns) + int(round(cfg.silent_after_s * _NS))
    d = plan.derivatives(min(max(t_f, plan.t0_ns), plan.t_end_ns), 1)
    if t_f > plan.t_end_ns:  # beyond its end a plan holds its end value
        d[1] = 0.0
    return failsafe_coast_from(t_f, d[0], d[1], cfg)


def failsafe_coast_from(t_f: int, p0: np.ndarray, v0: np.ndarray, cfg: SeparationConfig) -> PiecewisePolynomial:
    """The failsafe's flight from position ``p0`` and velocity ``v0`` (x, y, z[, ψ]) at fleet time ``t_f``
    on, Δ = t − t_f:

        p_xy(Δ) = p_xy(t_f) + v_xy(t_f) τ (1 − e^(−Δ/τ))                      (level: drag only, τ = coast_tau_s)
        z(Δ)    = z(t_f) − r Δ + (v_z(t_f) + r)(1 − e^(−kΔ))/k, down to the ground   (r = descent_mps, k = gain)

    as cubic Hermite pieces through exact values and velocities at fixed knots (a plan on the wire's form,
    so the QP samples it like any other), holding its end value. Position error of the pieces < 1 mm."""
    p0 = np.concatenate([np.asarray(p0, float)[:3], [float(p0[3]) if len(p0) > 3 else 0.0]])
    v0 = np.asarray(v0, float)[:3]
    tau, r, k = cfg.coast_tau_s, cfg.descent_mps, cfg.descent_gain_per_s
    floor = cfg.ground_z_m
    t = np.array(_COAST_KNOTS_S)
    decay = np.exp(-t / tau)
    pos = np.empty((t.size, 4))
    vel = np.zeros((t.size, 4))
    pos[:, :2] = p0[:2] + v0[:2] * tau * (1.0 - decay)[:, None]
    vel[:, :2] = v0[:2] * decay[:, None]
    ez = np.exp(-k * t)
    pos[:, 2] = p0[2] - r * t + (v0[2] + r) * (1.0 - ez) / k
    vel[:, 2] = -r + (v0[2] + r) * ez
    down = pos[:, 2] <= floor
    pos[down, 2], vel[down, 2] = floor, 0.0
    pos[:, 3] = p0[3]
    dt = np.diff(t)
    a, b = pos[:-1], pos[1:]
    va, vb = vel[:-1] * dt[:, None], vel[1:] * dt[:, None]  # Hermite in s = Δ/dt, then back to seconds
    c = np.stack([a, va, 3.0 * (b - a) - 2.0 * va - vb, 2.0 * (a - b) + va + vb], axis=2)  # (m, 4, 4)
    c = c / (dt[:, None, None] ** np.arange(4))
    return PiecewisePolynomial(int(t_f), dt, c)


def obstacles_from(plans: Mapping[int, tuple[PiecewisePolynomial, int]], t_ns: int, cfg: SeparationConfig,
                   exclude: Sequence[int] = (), predictions: dict | None = None,
                   seen: Mapping[int, tuple[int, np.ndarray, np.ndarray]] | None = None) -> list[Obstacle]:
    """The obstacles at fleet time ``t_ns`` from ``{j: (last plan, fleet ns it was last heard)}``: a
    neighbour heard within ``silent_after_s`` is its last plan; one silent longer gets the radius
    ``silent_growth_mps · (age − silent_after_s)`` up to ``silent_radius_max_m``, about its last plan while
    it is presumed alive (a lossy link: up to ``dead_after_s``), then about its failsafe column
    (:func:`failsafe_coast`). ``predictions``: a dict the caller keeps, so a prediction is built once.
    ``seen``: ``{j: (fleet ns, position, velocity)}`` of silent robots as the mocap last saw them; newer
    than the last plan, the column starts there (radius ``seen_radius_m`` + growth since), not from the plan."""
    out = []
    for j in sorted(plans):
        if j in exclude:
            continue
        plan, heard_ns = plans[j]
        age = (int(t_ns) - int(heard_ns)) / _NS
        if age <= cfg.silent_after_s:
            out.append(Obstacle(int(j), plan))
            continue
        radius = min(cfg.silent_growth_mps * (age - cfg.silent_after_s), cfg.silent_radius_max_m)
        alive = age <= cfg.dead_after_s  # presumed alive (a lossy link): about its last plan ...
        if alive:
            out.append(Obstacle(int(j), plan, radius))
            if cfg.column_lookahead_s <= 0.0:
                continue
        sj = seen.get(j) if seen is not None else None
        if sj is not None and sj[0] > heard_ns:  # seen on the mocap since: its failsafe from there
            coast = failsafe_coast_from(sj[0], sj[1], sj[2], cfg)
            r_seen = min(cfg.seen_radius_m + cfg.silent_growth_mps * max(0.0, (int(t_ns) - sj[0]) / _NS),
                         cfg.silent_radius_max_m)
            out.append(Obstacle(int(j), coast, r_seen, floor_m=cfg.ground_z_m,
                                lookahead_s=cfg.column_lookahead_s if alive else None))
            continue
        key = (int(j), int(heard_ns))
        coast = predictions.get(key) if predictions is not None else None
        if coast is None:
            coast = failsafe_coast(plan, heard_ns, cfg)
            if predictions is not None:
                for old in [q for q in predictions if q[0] == key[0]]:
                    del predictions[old]
                predictions[key] = coast
        # ... and, as it may be dead, where its failsafe flies it: near term only while presumed alive
        out.append(Obstacle(int(j), coast, radius, floor_m=cfg.ground_z_m,
                            lookahead_s=cfg.column_lookahead_s if alive else None))
    return out


class SeparatingPlanes:
    """Problem (P) for one planner: the sample rows and the H-orthonormal null space, built once.

    Args:
        hess: the per-axis Hessian H of eq. (7) in the planner's (Legendre) coefficients (nv, nv).
        amat: the equality constraints A (initial derivatives, knot continuity) in the same (nc, nv).
        to_seconds: the map from those coefficients to the wire's ascending powers in seconds (nv, nv).
        rows: (3, K, nv) value, velocity and acceleration at the K sample times, acting on the wire's
            coefficients (segment-major, as the planner lays them out).
        tau_s: the K sample times (s from t_c).
    """

    def __init__(self, hess: np.ndarray, amat: np.ndarray, to_seconds: np.ndarray, rows: np.ndarray,
                 tau_s: np.ndarray, cfg: SeparationConfig) -> None:
        self.cfg = cfg
        nv, nc = hess.shape[0], amat.shape[0]
        q, _ = np.linalg.qr(amat.T, mode="complete")
        n0 = q[:, nc:]  # a basis of A's null space (A has full row rank)
        chol = np.linalg.cholesky(n0.T @ hess @ n0)
        n_h = n0 @ np.linalg.inv(chol).T  # H-orthonormal: n_hᵀ H n_h = I
        self.null = to_seconds @ n_h  # (nv, r): a change of the wire's coefficients per unit z
        self.r = self.null.shape[1]
        self.tau_s = np.asarray(tau_s, dtype=float)
        self.rows = rows  # (3, K, nv)
        self.w_pos = rows[0] @ self.null  # (K, r): position change at each sample per unit z
        self.w_acc = rows[2] @ self.null
        self.tau_ns = np.round(self.tau_s * _NS).astype(np.int64)
        self.last_rows = 0  # rows handed to PIQP in the last solve (0: the unconstrained optimum held)
        self.last_rounds = 0
        self._p = np.asfortranarray(2.0 * np.eye(3 * self.r))
        self._c = np.zeros(3 * self.r)
        assert nv == self.null.shape[0]

    def _normals(self, lin_p: np.ndarray, lin_v: np.ndarray, obs_p: np.ndarray, obs_v: np.ndarray,
                 own_id: int, ids: np.ndarray, unbiased: np.ndarray | None = None) -> np.ndarray:
        """(J, K, 3) unit normals n_k of (S): from each neighbour toward the linearisation point, rotated
        about +z by the closing-speed bias — except for the ``unbiased`` (J,) ones: a dead robot's column
        slides past no one (the bias is for two live robots agreeing on one plane)."""
        rel = lin_p[None, :, :] - obs_p  # (J, K, 3)
        # A pair more apart horizontally than vertically is separated by a vertical plane: passing above or
        # below another robot puts the lower one in the upper one's downwash (docs/formation.md).
        level = rel[..., 0] ** 2 + rel[..., 1] ** 2 >= rel[..., 2] ** 2
        rel[..., 2] = np.where(level, 0.0, rel[..., 2])
        norm = np.sqrt((rel * rel).sum(axis=2))
        tiny = norm < 1e-6
        if tiny.any():  # coincident: any unit vector is safe; one both robots of the pair agree on (±y)
            sign = np.where(own_id > ids, 1.0, -1.0)[:, None] * np.ones(tiny.shape)
            rel[tiny] = 0.0
            rel[tiny, 1] = sign[tiny]
            norm[tiny] = 1.0
        n = rel / norm[..., None]
        closing = -(n * (lin_v[None, :, :] - obs_v)).sum(axis=2)
        theta = (self.cfg.bias_rad / self.cfg.bias_speed_mps) * np.clip(closing, 0.0, self.cfg.bias_speed_mps)
        if unbiased is not None and unbiased.any():
            theta[unbiased] = 0.0
        c, s = np.cos(theta), np.sin(theta)
        nx = n[..., 0].copy()
        n[..., 0] = c * nx - s * n[..., 1]
        n[..., 1] = s * nx + c * n[..., 1]
        return n

    def solve(self, coeffs: np.ndarray, keep: np.ndarray, obs_p: np.ndarray, obs_v: np.ndarray,
              ids: np.ndarray, own_id: int, lin_p: np.ndarray | None, lin_v: np.ndarray | None,
              p_unc: np.ndarray | None = None, unbiased: np.ndarray | None = None) -> np.ndarray | None:
        """The change of the plan's x, y, z coefficients (nv, 3) that solves (P), or None when the
        unconstrained optimum ``coeffs`` (nv, ≥3) already keeps ``keep`` (J,) or (J, K) from every neighbour at every
        sample. ``obs_p``, ``obs_v`` (J, K, 3): the neighbours' plans at the samples; ``lin_p``, ``lin_v``
        (K, 3): the linearisation point (the previous plan; None: the unconstrained optimum); ``p_unc``
        (K, 3): the unconstrained optimum at the samples, if the caller has it.

        Raises SeparationInfeasible when PIQP finds no plan, or the plan it finds asks more than
        ``max_accel_mps2``.
        """
        import piqp

        self.last_rows = self.last_rounds = 0
        keep2 = keep if keep.ndim == 2 else keep[:, None]  # (J, K) or (J, 1)
        if p_unc is None:
            p_unc = self.rows[0] @ coeffs[:, :3]  # (K, 3)
            gap = np.linalg.norm(p_unc[None] - obs_p, axis=2)  # (J, K)
            if np.all(gap >= keep2):
                return None
        if lin_p is None or lin_v is None:
            lin_p, lin_v = p_unc, self.rows[1] @ coeffs[:, :3]
        n = self._normals(lin_p, lin_v, obs_p, obs_v, own_id, ids, unbiased)  # (J, K, 3)
        # Row (j, k): n·(p_unc + W z − p_j) ≥ keep_j  →  [n_x W_k, n_y W_k, n_z W_k] z ≥ keep_j − n·(p_unc − p_j)
        g = (n[..., :, None] * self.w_pos[None, :, None, :]).reshape(-1, 3 * self.r)  # (J·K, 3r)
        h = (keep2 - (n * (p_unc[None] - obs_p)).sum(axis=2)).reshape(-1)
        active = h > -_BAND_M
        z = np.zeros(3 * self.r)
        for _ in range(_MAX_ROUNDS):
            self.last_rounds += 1
            self.last_rows = int(active.sum())
            solver = piqp.DenseSolver()
            solver.settings.verbose = False
            solver.setup(self._p, self._c, None, None, np.asfortranarray(g[active]), h[active],
                         np.full(self.last_rows, np.inf))
            status = solver.solve()
            if status != piqp.PIQP_SOLVED:
                raise SeparationInfeasible(f"PIQP: {status.name if hasattr(status, 'name') else status} with "
                                           f"{self.last_rows} separation rows")
            z = np.asarray(solver.result.x)
            violated = g @ z < h - _ROW_TOL_M
            if not violated.any():
                break
            active |= violated
        else:
            raise SeparationInfeasible("separation rows still violated after constraint generation")
        delta = self.null @ z.reshape(3, self.r).T  # (nv, 3)
        acc = self.rows[2] @ (coeffs[:, :3] + delta)
        peak = float(np.linalg.norm(acc, axis=1).max())
        if peak > self.cfg.max_accel_mps2:
            raise SeparationInfeasible(f"the separated plan asks {peak:.1f} m/s² (limit {self.cfg.max_accel_mps2:g})")
        return delta
