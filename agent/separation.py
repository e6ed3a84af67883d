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
``silent_growth_mps`` about its last plan (which holds its end value: its last known position); once
the radius exceeds ``silent_radius_max_m`` it is forgotten (it could be anywhere near; from then on the
silent robot's own avoidance, which still hears the others' plans, keeps it clear).

Pure: no I/O, no clock reads (``last_*`` figures are measurements, never inputs).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from formflight.wire.poly import PiecewisePolynomial

__all__ = ["SeparationConfig", "Obstacle", "SeparationInfeasible", "SeparatingPlanes", "obstacles_from"]

_BAND_M = 0.05  # rows within this of their bound at the unconstrained optimum are handed to PIQP first
_ROW_TOL_M = 1e-6  # a row counts as violated beyond this
_MAX_ROUNDS = 4
_NS = 1_000_000_000


class SeparationInfeasible(RuntimeError):
    """No plan from the current state keeps the separation at every sample (the caller falls back)."""


@dataclass(frozen=True)
class SeparationConfig:
    """Settings of the separation constraints (``[formation]``, docs/scenario.md).

    Attributes:
        min_separation_m: d, the least distance between two robots' centres (m).
        margin_m: plans keep d + margin apart, so the robots (each a few cm off its plan) keep d (m).
        silent_after_s: a neighbour whose last plan arrived longer ago than this gets an uncertainty radius.
        silent_growth_mps: how fast that radius grows (m/s) ...
        silent_radius_max_m: ... until it exceeds this (m); then the neighbour is no longer avoided.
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
    """A robot to keep clear of: its last plan (which holds its end value) and the extra radius of its
    uncertainty (m; 0 for a neighbour heard recently)."""

    id: int
    plan: PiecewisePolynomial
    radius_m: float = 0.0


def obstacles_from(plans: Mapping[int, tuple[PiecewisePolynomial, int]], t_ns: int, cfg: SeparationConfig,
                   exclude: Sequence[int] = ()) -> list[Obstacle]:
    """The obstacles at fleet time ``t_ns`` from ``{j: (last plan, fleet ns it was last heard)}``: the
    radius is ``silent_growth_mps · (age − silent_after_s)`` once the age passes ``silent_after_s``, and a
    neighbour whose radius would exceed ``silent_radius_max_m`` is left out (forgotten)."""
    out = []
    for j in sorted(plans):
        if j in exclude:
            continue
        plan, heard_ns = plans[j]
        age = (int(t_ns) - int(heard_ns)) / _NS
        radius = cfg.silent_growth_mps * max(0.0, age - cfg.silent_after_s)
        if radius > cfg.silent_radius_max_m:
            continue
        out.append(Obstacle(int(j), plan, radius))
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
                 own_id: int, ids: np.ndarray) -> np.ndarray:
        """(J, K, 3) unit normals n_k of (S): from each neighbour toward the linearisation point, rotated
        about +z by the closing-speed bias."""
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
        c, s = np.cos(theta), np.sin(theta)
        nx = n[..., 0].copy()
        n[..., 0] = c * nx - s * n[..., 1]
        n[..., 1] = s * nx + c * n[..., 1]
        return n

    def solve(self, coeffs: np.ndarray, keep: np.ndarray, obs_p: np.ndarray, obs_v: np.ndarray,
              ids: np.ndarray, own_id: int, lin_p: np.ndarray | None, lin_v: np.ndarray | None,
              p_unc: np.ndarray | None = None) -> np.ndarray | None:
        """The change of the plan's x, y, z coefficients (nv, 3) that solves (P), or None when the
        unconstrained optimum ``coeffs`` (nv, ≥3) already keeps ``keep`` (J,) from every neighbour at every
        sample. ``obs_p``, ``obs_v`` (J, K, 3): the neighbours' plans at the samples; ``lin_p``, ``lin_v``
        (K, 3): the linearisation point (the previous plan; None: the unconstrained optimum); ``p_unc``
        (K, 3): the unconstrained optimum at the samples, if the caller has it.

        Raises SeparationInfeasible when PIQP finds no plan, or the plan it finds asks more than
        ``max_accel_mps2``.
        """
        import piqp

        self.last_rows = self.last_rounds = 0
        if p_unc is None:
            p_unc = self.rows[0] @ coeffs[:, :3]  # (K, 3)
            gap = np.linalg.norm(p_unc[None] - obs_p, axis=2)  # (J, K)
            if np.all(gap >= keep[:, None]):
                return None
        if lin_p is None or lin_v is None:
            lin_p, lin_v = p_unc, self.rows[1] @ coeffs[:, :3]
        n = self._normals(lin_p, lin_v, obs_p, obs_v, own_id, ids)  # (J, K, 3)
        # Row (j, k): n·(p_unc + W z − p_j) ≥ keep_j  →  [n_x W_k, n_y W_k, n_z W_k] z ≥ keep_j − n·(p_unc − p_j)
        g = (n[..., :, None] * self.w_pos[None, :, None, :]).reshape(-1, 3 * self.r)  # (J·K, 3r)
        h = (keep[:, None] - (n * (p_unc[None] - obs_p)).sum(axis=2)).reshape(-1)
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
