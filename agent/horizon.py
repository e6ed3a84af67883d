"""The follower's receding-horizon formation planner, paper eq. (7), solved through a KKT factored once.

Each replan the follower chooses its own polynomial x(t_c + τ), τ ∈ [0, t_h], to

    minimise  ∫_0^{t_h} [ eᵀe + Σ_{j=1}^{k} κ_j e⁽ʲ⁾ᵀ e⁽ʲ⁾ ] dτ,   e(τ) = x_d(t_c + τ) − x(t_c + τ)     (7)
    subject to  x⁽ʳ⁾(t_c) = given,  r = 0 … initial_order

with the desired state x_d(t) = Σ_j c_ij (x_j(t) − s_ij) (eq. 5 with its sign fixed, DESIGN.md) taken
from each neighbour's last plan. A plan holds its end value beyond its span (DESIGN.md), and that
hold is a prediction of the robot only if the plan ends at rest: beyond the end of a plan that
ends in motion (a neighbour's horizon plan sent 50 ms ago ends 50 ms before this horizon does) that
neighbour drops out of the average, the others' weights renormalised there (all dropped: the holds).
At 3.5 m/s the hold was a 17 cm error in x_d over the horizon's last 50 ms; it dragged every
follower's plan 1.9 cm behind leader + s on the speed course (docs/control.md).

Formulation (why it is cheap):

- Decision variables: per axis, ``m`` polynomial segments of degree n over the horizon (interior
  knots ``knots_s``, derivatives 0..``continuity`` continuous across them; the fleet flies one
  segment of degree 11, docs/control.md has the alternatives measured). Each segment is written in
  shifted Legendre polynomials of its unit time s = τ/T_k: the same space as monomials, but the KKT
  stays well conditioned (degree 11: 1.2e6 against 1.2e11 in monomials). The four axes are
  decoupled and share the Hessian. Only the first 50 ms of each plan is flown before the next replan;
  the rest is what the neighbours plan against.
- The integral is evaluated by Gauss–Legendre quadrature at ``quadrature_nodes`` nodes shared among
  the segments: exact for the Hessian (degree 2n), and accurate for the linear term even though the
  neighbours' plans have knots inside the horizon (their integrand is only piecewise polynomial).
- With cost aᵀHa − 2bᵀa and constraints Aa = d, the KKT system [[H, Aᵀ], [A, 0]] [a; λ] = [b; d]
  depends only on (t_h, knots, n, κ, r). It is inverted once in ``__init__`` and the linear term is
  itself a fixed matrix times the samples of x_d, so ``a = P · X_d + G · d``: each replan is sampling
  the neighbours' plans and two small matrix products. The inverse is folded with the conversion from
  Legendre to monomial coefficients in seconds (what the wire carries), so ``P`` yields the plan's
  coefficients directly.
- Sampling the neighbours' plans is one batch for all neighbours (few, larger numpy calls: each
  costs ~1 µs whatever its size): the segment of every sample, one Vandermonde row per sample, and
  one batched product with the gathered segment coefficients give every derivative of every axis.

Yaw: each neighbour's yaw term ψ_j − s_ij,ψ is unwrapped, by a single multiple of 2π over the whole
horizon (so it stays continuous), to within π of the follower's own current yaw before averaging —
averaging then works across ±π and the plan turns the short way. Plans' yaw is not wrapped.

Default weights κ: the infinite-horizon optimum of (7) obeys the Euler–Lagrange equation
Σ_j (−1)ʲ κ_j e⁽²ʲ⁾ = 0, whose characteristic polynomial is q(λ) q(−λ) for the closed-loop polynomial
q. Choosing q(λ) = (λ + a)⁴ — four real poles, hence a monotone decay with no overshoot — gives
κ = (4/a², 6/a⁴, 4/a⁶, 1/a⁸) (:func:`kappa_for_pole`). Ideally a 1 m error then falls to 1/e in
4.35/a s with a peak acceleration of 0.131 a² m/s². The 1.5 s horizon and the polynomial basis slow
the closed loop (replanning every 50 ms, perfect tracking): measured for a = 5 /s, t_h = 1.5 s and
degree 11, the error reaches 1/e at 0.88 s, 0.0004 % after 4 s, with no overshoot and a peak
acceleration of 3.2 m/s² (degree 7: 1.08 s, 2.0 m/s²) — within a 0.5 kg Hummingbird's reach.
tests/test_horizon.py measures it.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from functools import lru_cache
from math import comb

import numpy as np

from formflight.agent.separation import (
    Obstacle,
    SeparatingPlanes,
    SeparationConfig,
    SeparationInfeasible,
    column_points,
)
from formflight.wire.formation_change import smoothstep_array
from formflight.wire.poly import PiecewisePolynomial, derivative_basis

_FAR_M = 1e4  # an obstacle sample moved this far is out of every row

__all__ = ["HorizonConfig", "RecedingHorizonPlanner", "bench_horizon", "kappa_for_pole", "AXES",
           "SeparationInfeasible"]

AXES = 4
_SEPARATION_SPACING_S = 0.045  # the separation samples are Gauss nodes at least this far apart
_REST_TOL = 1e-3  # m/s and m/s²: a plan whose end speed and acceleration are below this ends at rest


def kappa_for_pole(a: float, k: int = 4) -> tuple[float, ...]:
    """κ_1..κ_k placing all k closed-loop poles of the infinite-horizon optimum of (7) at −a (1/s).

    From (1 − λ²/a²)^k = Σ_j (−1)ʲ κ_j λ^{2j}: κ_j = C(k, j) / a^{2j}.
    """
    return tuple(comb(k, j) / a ** (2 * j) for j in range(1, k + 1))


@dataclass(frozen=True)
class HorizonConfig:
    """Receding-horizon planner settings (eq. 7). The defaults are what the fleet flies
    (``[formation]`` in wire/scenario.py; docs/control.md has the measurements behind them).

    Attributes:
        horizon_s: t_h, the planning horizon (s).
        degree: n, the degree of every segment's polynomial per axis.
        knots_s: interior knots of the follower's plan, in s from t_c, ascending inside (0, t_h);
            empty: one polynomial over the horizon.
        continuity: derivatives 0..continuity are continuous at each interior knot.
        kappa: κ_1..κ_k, weights on the error's derivatives 1..k (s^{2j}); default poles at −5 /s.
        initial_order: r, the plan matches the given derivatives 0..r at t_c (3: up to jerk).
        quadrature_nodes: Gauss–Legendre nodes over the horizon (shared among the segments in
            proportion to their length, at least degree + 1 each).
        separation: the separation constraints (agent/separation.py); None: none (eq. 7 as in the paper).
    """

    horizon_s: float = 1.5
    degree: int = 11
    knots_s: tuple[float, ...] = ()
    continuity: int = 3
    kappa: tuple[float, ...] = kappa_for_pole(5.0)
    initial_order: int = 3
    quadrature_nodes: int = 32
    separation: SeparationConfig | None = None

    def __post_init__(self) -> None:
        if not (np.isfinite(self.horizon_s) and self.horizon_s > 0.0):
            raise ValueError(f"horizon_s must be positive, got {self.horizon_s}")
        if not 0 <= self.initial_order < self.degree:
            raise ValueError(f"need 0 <= initial_order < degree, got {self.initial_order}, {self.degree}")
        if not all(np.isfinite(k) and k >= 0.0 for k in self.kappa):
            raise ValueError(f"kappa must be nonnegative, got {self.kappa}")
        if len(self.kappa) > self.degree:
            raise ValueError("more kappa weights than the polynomial has derivatives")
        if self.quadrature_nodes < self.degree + 1:
            raise ValueError(f"quadrature_nodes must be >= degree + 1 = {self.degree + 1}")
        k = np.asarray(self.knots_s, dtype=float)
        if k.size and (not np.all(np.isfinite(k)) or k[0] <= 0.0 or k[-1] >= self.horizon_s
                       or np.any(np.diff(k) <= 0.0)):
            raise ValueError(f"knots_s must ascend strictly inside (0, horizon_s), got {self.knots_s}")
        if k.size and not 0 <= self.continuity < self.degree:
            raise ValueError(f"continuity must be in 0..degree-1, got {self.continuity}")

    @property
    def segments_s(self) -> np.ndarray:
        """Durations of the plan's segments (s)."""
        return np.diff(np.concatenate([[0.0], np.asarray(self.knots_s, dtype=float), [self.horizon_s]]))


@lru_cache(maxsize=64)
def _end_rate_weights(n1: int, T: float) -> np.ndarray:
    """(n1, 2): the first and second derivatives at τ = T of the ascending powers τ^p."""
    w = np.zeros((n1, 2))
    for p in range(1, n1):
        w[p, 0] = p * T ** (p - 1)
        if p >= 2:
            w[p, 1] = p * (p - 1) * T ** (p - 2)
    w.setflags(write=False)
    return w


def _ends_at_rest(plan: PiecewisePolynomial) -> bool:
    """Whether the plan's speed and acceleration at its end are below ``_REST_TOL`` (x, y, z)."""
    c = plan.coeffs[-1, :3, :]  # (3, n1) ascending powers of local time
    return bool(np.abs(c @ _end_rate_weights(c.shape[1], float(plan.durations_s[-1]))).max() < _REST_TOL)


def _batch_samples(plans: Sequence[PiecewisePolynomial], t_ns: int, offsets_s: np.ndarray, up_to: int) -> np.ndarray:
    """(J, P, up_to + 1, axes): derivatives 0..up_to of each plan at t_ns + offsets, in one batch (a plan
    holds its end value outside its span, derivatives 0), as ``PiecewisePolynomial.evaluate`` gives them."""
    n1 = max(p.coeffs.shape[2] for p in plans)
    n_ax = plans[0].n_axes
    rows, starts, locs, inside = [], [], [], []
    base = 0
    stack = np.zeros((sum(p.n_segments for p in plans), n_ax, n1))
    for p in plans:
        t_rel = (int(t_ns) - p.t0_ns) * 1e-9 + offsets_s
        inside.append((t_rel >= 0.0) & (t_rel <= p.duration_s))
        tc = np.clip(t_rel, 0.0, p.duration_s)
        k = np.clip(np.searchsorted(p.knots_s, tc, side="right") - 1, 0, p.n_segments - 1)
        locs.append(tc - p.knots_s[k])
        rows.append(k + base)
        stack[base:base + p.n_segments, :, : p.coeffs.shape[2]] = p.coeffs
        base += p.n_segments
        starts.append(base)
    seg = np.concatenate(rows)
    tau = np.concatenate(locs)
    pw = np.empty((tau.size, n1))
    pw[:, 0] = 1.0
    pw[:, 1:] = tau[:, None]
    np.multiply.accumulate(pw, axis=1, out=pw)
    idx, fall = derivative_basis(n1, up_to)
    vals = np.matmul(pw[:, idx] * fall, stack[seg].transpose(0, 2, 1))  # (J·P, up_to + 1, axes)
    vals = vals.reshape(len(plans), offsets_s.size, up_to + 1, n_ax)
    out_of_span = ~np.stack(inside)
    if out_of_span.any():
        vals[:, :, 1:, :][out_of_span] = 0.0
    return vals


class RecedingHorizonPlanner:
    """Solves eq. (7) for one follower; the KKT matrix is built and inverted once here.

    Attributes:
        config: the settings.
        last_solve_s: wall time of the last :meth:`update` (s) — a measurement only, never an input.
    """

    def __init__(self, config: HorizonConfig | None = None) -> None:
        cfg = config or HorizonConfig()
        self.config = cfg
        n1 = cfg.degree + 1
        self._k = len(cfg.kappa)
        self._r = cfg.initial_order
        self._th = float(cfg.horizon_s)
        segs = cfg.segments_s
        self._segs = segs
        m = segs.size
        nv = m * n1
        weights = (1.0,) + tuple(float(k) for k in cfg.kappa)
        # Per segment, shifted Legendre polynomials L_p(2s − 1), s = τ/T_k ∈ [0, 1]: the same space as
        # the monomials, but the KKT stays well conditioned at degree 11 (monomials: cond ~1e11).
        # d^j/dτ^j L_p(2τ/T − 1) = (2/T)^j L_p^(j)(x).
        eye = np.eye(n1)
        leg_d = [np.array([np.polynomial.legendre.legder(eye[p], j) if j <= p else np.zeros(1)
                           for p in range(n1)], dtype=object) for j in range(max(self._k, self._r, cfg.continuity) + 1)]

        def basis(j: int, x: np.ndarray, T: float) -> np.ndarray:  # (len(x), n1): derivative j per τ
            return np.stack([np.polynomial.legendre.legval(x, c) for c in leg_d[j]], axis=1) * (2.0 / T) ** j

        q_seg = [max(n1, int(round(cfg.quadrature_nodes * T / self._th))) for T in segs]
        nodes, wq_all = [], []
        phis = [np.zeros((sum(q_seg), nv)) for _ in range(self._k + 1)]
        row, t_start = 0, 0.0
        for k, (T, q) in enumerate(zip(segs, q_seg, strict=True)):
            x, w = np.polynomial.legendre.leggauss(q)
            for j in range(self._k + 1):
                phis[j][row:row + q, k * n1:(k + 1) * n1] = basis(j, x, T)
            nodes.append(t_start + 0.5 * T * (x + 1.0))
            wq_all.append(0.5 * w * T)
            row, t_start = row + q, t_start + T
        self._nodes_s = np.concatenate(nodes)  # τ of the nodes (s)
        wq = np.concatenate(wq_all)  # quadrature weights for dτ
        hess = sum(wj * (ph.T * wq) @ ph for wj, ph in zip(weights, phis, strict=True))
        # Constraints: derivatives 0..r at τ = 0 (segment 0 at x = −1); continuity 0..c at each knot.
        rows = []
        lo, hi = np.array([-1.0]), np.array([1.0])
        for r in range(self._r + 1):
            a = np.zeros(nv)
            a[:n1] = basis(r, lo, segs[0])[0]
            rows.append(a)
        for k in range(m - 1):
            for r in range(cfg.continuity + 1):
                a = np.zeros(nv)
                a[k * n1:(k + 1) * n1] = basis(r, hi, segs[k])[0]
                a[(k + 1) * n1:(k + 2) * n1] = -basis(r, lo, segs[k + 1])[0]
                rows.append(a)
        amat = np.array(rows)
        nc = amat.shape[0]
        kkt = np.block([[hess, amat.T], [amat, np.zeros((nc, nc))]])
        kinv = np.linalg.inv(kkt)
        g11, g12 = kinv[:nv, :nv], kinv[:nv, nv:nv + self._r + 1]  # continuity rows have zero right side
        # Linear term b = lin @ X with X's rows ordered (node q, derivative j), as the sampler gives them.
        lin = np.stack([wj * (ph.T * wq) for wj, ph in zip(weights, phis, strict=True)], axis=2)
        lin = lin.reshape(nv, -1)  # (nv, Q·(k+1))
        # Legendre → ascending monomials in local seconds, per segment: L_p(2τ/T − 1) = Σ_i M[i, p] τ^i.
        to_seconds = np.zeros((nv, nv))
        for k, T in enumerate(segs):
            M = np.zeros((n1, n1))
            x_of_tau = np.polynomial.Polynomial([-1.0, 2.0 / T])
            for p_ in range(n1):
                mono = np.polynomial.Polynomial(np.polynomial.legendre.leg2poly(eye[p_]))(x_of_tau).coef
                M[: mono.size, p_] = mono
            to_seconds[k * n1:(k + 1) * n1, k * n1:(k + 1) * n1] = M
        self._p_mat = to_seconds @ (g11 @ lin)  # (nv, Q·(k+1)): coefficients, segment-major
        self._g_mat = to_seconds @ g12
        # Kept for solve_with_piqp: the same problem in the Legendre coefficients.
        self._hess, self._amat, self._lin, self._to_seconds = hess, amat, lin, to_seconds
        self._kkt_cond = float(np.linalg.cond(kkt))
        self._offsets = np.concatenate([[0.0], self._nodes_s])
        self._stack: tuple | None = None  # the neighbours' stacked coefficients, see _tables_for
        self._n1 = n1
        self.last_solve_s = 0.0
        self.last_solve_cpu_s = 0.0  # CPU time of this thread in the last update (preemption excluded)
        self.last_separation = "off"  # "off" | "free" (no row active) | "constrained" | "infeasible"
        self.last_way_out = False  # the last constrained solve needed the way out (HorizonConfig, _way_out)
        self.separation: SeparatingPlanes | None = None
        self._raw: tuple | None = None  # the last samples of the neighbours' plans (see _desired_samples)
        if cfg.separation is not None:
            # The separation samples: the quadrature nodes from first_sample_s on, thinned where Gauss
            # nodes crowd (near the horizon's end) to at least _SEPARATION_SPACING_S apart.
            keep_idx, last = [], -np.inf
            for q, tq in enumerate(self._nodes_s):
                if tq >= cfg.separation.first_sample_s and tq - last >= _SEPARATION_SPACING_S - 1e-12:
                    keep_idx.append(q)
                    last = tq
            self._sep_idx = 1 + np.array(keep_idx)  # indices into _offsets
            tau = self._nodes_s[keep_idx]
            self.separation = SeparatingPlanes(hess, amat, to_seconds, self._sample_rows(tau), tau, cfg.separation)

    def _sample_rows(self, tau: np.ndarray) -> np.ndarray:
        """(3, len(tau), nv): value, velocity and acceleration at each τ, acting on the wire's coefficients
        (ascending powers of local seconds, segment-major)."""
        n1, segs = self._n1, self._segs
        starts = np.concatenate([[0.0], np.cumsum(segs)[:-1]])
        k = np.clip(np.searchsorted(starts, tau, side="right") - 1, 0, segs.size - 1)
        loc = tau - starts[k]
        out = np.zeros((3, tau.size, segs.size * n1))
        p = np.arange(n1)
        for r in range(3):
            fall = np.array([math.perm(int(q), r) for q in p], dtype=float)
            powers = np.where(p >= r, loc[:, None] ** np.maximum(p - r, 0), 0.0) * fall
            for row, (kk, pw) in enumerate(zip(k, powers, strict=True)):
                out[r, row, kk * n1:(kk + 1) * n1] = pw
        return out

    @property
    def sample_offsets_s(self) -> np.ndarray:
        """The times (s from t_c) at which the planner samples x_d: 0, then the quadrature nodes. A
        moving shape is given to :meth:`update` as s_ij and its derivatives 0..k at these times."""
        return self._offsets

    # -- desired state ---------------------------------------------------------------------------------

    def _basis(self, n1: int) -> tuple[np.ndarray, np.ndarray]:
        return derivative_basis(n1, self._k)

    def _tables_for(self, plans: list[PiecewisePolynomial], n1: int):
        """The plans' coefficients stacked over all their M segments, (M, 4, n1) (zero-padded to the
        highest degree); each plan's first row in the stack (J, 1); the stacked segment start times
        (M,); each plan's interior knots (J, 1, m_max − 1), padded with +inf, for the segment lookup.

        Cheap to build (a few concatenations, so a fresh plan from every neighbour at every replan
        costs no more); kept while the same plan objects are passed again.
        """
        hit = self._stack
        if hit is not None and hit[0] == n1 and len(hit[1]) == len(plans) and all(
                a is b for a, b in zip(hit[1], plans, strict=True)):
            return hit[2]
        m_max = max(p.n_segments for p in plans)
        inner = np.full((len(plans), 1, max(m_max - 1, 1)), np.inf)
        firsts, row = [], 0
        for i, plan in enumerate(plans):
            inner[i, 0, : plan.n_segments - 1] = plan.knots_s[1:-1]
            firsts.append(row)
            row += plan.n_segments
        stack = np.zeros((row, AXES, n1))  # zero-padded to the widest plan (np.pad costs ~20 µs a call)
        for plan, first in zip(plans, firsts, strict=True):
            stack[first:first + plan.n_segments, :, : plan.coeffs.shape[2]] = plan.coeffs
        # The last slot: whether each plan ends at rest, filled on demand (see _desired_samples).
        out = (stack, np.array(firsts)[:, None], np.concatenate([p.knots_s[:-1] for p in plans]), inner,
               [None] * len(plans))
        self._stack = (n1, tuple(plans), out)
        return out

    def _desired_samples(self, t_ns: int, offsets_s: np.ndarray, plans, weights, shape_to, own_yaw):
        """x_d and its derivatives 0..k at t_ns + offsets (ascending): (P, k+1, 4), eq. (5), sign fixed.

        One batch for all neighbours: locate each sample's segment, raise the local times to every
        power once, and one batched product with the plans' coefficients gives every derivative of every
        axis at every sample. (Few, larger numpy calls: each costs ~1 µs.)
        """
        used = [(j, float(c)) for j, c in weights.items() if c > 0.0 and j in plans]
        if not used:
            raise ValueError("no neighbour with a positive weight and a plan: nothing to plan against")
        ps = [plans[j] for j, _ in used]
        for (j, _), plan in zip(used, ps, strict=True):
            if plan.n_axes != AXES:
                raise ValueError(f"neighbour {j}'s plan has {plan.n_axes} axes, expected {AXES}")
        n_p, n_j = offsets_s.size, len(used)
        K = self._k + 1
        n1 = max(p.coeffs.shape[2] for p in ps)
        stack, firsts, seg_start, inner, rest = self._tables_for(ps, n1)
        t_ns = int(t_ns)
        bases = [(t_ns - p.t0_ns) * 1e-9 for p in ps]
        ends = [p.duration_s for p in ps]
        t_rel = np.add.outer(np.array(bases), offsets_s)  # (J, P), seconds since each plan's start
        off_first, off_last = float(offsets_s[0]), float(offsets_s[-1])
        outside = late = expired = None
        if any(b + off_first < 0.0 or b + off_last > e for b, e in zip(bases, ends, strict=True)):
            # A plan holds its end values outside its span (derivatives zero).
            e_col = np.array(ends)[:, None]
            late = t_rel > e_col
            outside = (t_rel < 0.0) | late
            t_rel = np.minimum(np.maximum(t_rel, 0.0), e_col)
        # Segment of each sample: the number of interior knots at or before it (t_rel is in [0, end]).
        segs = ((t_rel[:, :, None] >= inner).sum(axis=2) + firsts).reshape(-1)
        t_flat = t_rel.reshape(-1)
        pw = np.empty((n_j * n_p, n1))
        pw[:, 0] = 1.0
        pw[:, 1:] = (t_flat - seg_start[segs])[:, None]
        np.multiply.accumulate(pw, axis=1, out=pw)  # τ^p
        idx, fall = self._basis(n1)
        basis = pw[:, idx] * fall  # (J·P, k+1, n1): every derivative of every power of τ
        vals = np.matmul(basis, stack[segs].transpose(0, 2, 1)).reshape(n_j, n_p * K * AXES)
        if outside is not None:
            v3 = vals.reshape(n_j, n_p, K * AXES)
            if late.any():
                # Beyond the end of a plan that ends in motion the hold is no prediction of that robot (a
                # receding-horizon plan sent 50 ms ago ends 50 ms before this horizon does): it drops
                # out of the average there. A late sample is clamped to the end, so its velocity and
                # acceleration (still in vals) are the plan's end rates.
                moving = []
                for k in range(n_j):
                    if rest[k] is None and late[k, -1]:
                        if K >= 3:
                            q = int(np.argmax(late[k]))
                            rates = v3[k, q, AXES:3 * AXES].reshape(2, AXES)[:, :3]
                            rest[k] = bool(np.abs(rates).max() < _REST_TOL)
                        else:
                            rest[k] = _ends_at_rest(ps[k])
                    moving.append(bool(late[k, -1]) and not rest[k])
                expired = late & np.array(moving)[:, None] if any(moving) else None
            v3[:, :, AXES:][outside] = 0.0
        # Renormalise in case the given weights do not sum to 1 over the neighbours with plans.
        w_sum = sum(c for _, c in used)
        w = [c / w_sum for _, c in used]
        # Kept for the separation rows: every neighbour's plan at every sample (derivatives 0 outside a span).
        self._raw = (t_ns, offsets_s, ps, vals.reshape(n_j, n_p, K, AXES))
        yaw0 = vals[:, 3].tolist()
        if any(np.ndim(shape_to[j]) > 1 for j, _ in used):
            return self._desired_moving(vals, expired, w, used, shape_to, yaw0, own_yaw, n_p, K)
        shapes = []
        for (j, _), y0 in zip(used, yaw0, strict=True):
            s = np.asarray(shape_to[j], dtype=float).reshape(AXES).tolist()
            # One 2π shift per neighbour, chosen at the first sample, keeps its yaw term continuous.
            s[3] += 2.0 * math.pi * round((y0 - s[3] - own_yaw) / (2.0 * math.pi))
            shapes.append(s)
        if expired is None:
            shift = [0.0] * AXES
            for wj, s in zip(w, shapes, strict=True):
                for a in range(AXES):
                    shift[a] += wj * s[a]
            acc = (np.array(w) @ vals).reshape(n_p, K, AXES)
            acc[:, 0, :] -= shift
            return acc
        # Per-sample weights: the neighbours whose plans still speak for that instant, renormalised
        # (all expired: the holds, with the given weights).
        wp = np.where(expired, 0.0, np.array(w)[:, None])  # (J, P)
        tot = wp.sum(axis=0)
        wp = np.where(tot > 0.0, wp / np.where(tot > 0.0, tot, 1.0), np.array(w)[:, None])
        acc = np.matmul(wp.T[:, None, :], vals.reshape(n_j, n_p, K * AXES).transpose(1, 0, 2)).reshape(n_p, K, AXES)
        acc[:, 0, :] -= wp.T @ np.array(shapes)
        return acc

    def _desired_moving(self, vals, expired, w, used, shape_to, yaw0, own_yaw, n_p, K) -> np.ndarray:
        """:meth:`_desired_samples` when some shape vector moves (a formation change, ShapeSchedule):
        x_d⁽ʳ⁾ = Σ_j c_ij (x_j⁽ʳ⁾ − s_ij⁽ʳ⁾) at every sample and derivative r, the weights held over the
        horizon (and renormalised where a plan has expired, as for fixed shapes)."""
        n_j = len(used)
        shapes = np.zeros((n_j, n_p, K, AXES))
        for k, ((j, _), y0) in enumerate(zip(used, yaw0, strict=True)):
            sv = np.asarray(shape_to[j], dtype=float)
            if sv.ndim == 1:
                shapes[k, :, 0, :] = sv.reshape(AXES)
            else:
                if sv.shape[0] != n_p or sv.shape[1] < K:
                    raise ValueError(f"the shape samples to {j} must be ({n_p}, >={K}, 4) at sample_offsets_s, "
                                     f"got {sv.shape}")
                shapes[k] = sv[:, :K, :]
            s0 = shapes[k, 0, 0, 3]
            shapes[k, :, 0, 3] += 2.0 * math.pi * round((y0 - s0 - own_yaw) / (2.0 * math.pi))
        v4 = vals.reshape(n_j, n_p, K, AXES) - shapes
        if expired is None:
            return np.tensordot(np.array(w), v4, axes=1)
        wp = np.where(expired, 0.0, np.array(w)[:, None])  # (J, P)
        tot = wp.sum(axis=0)
        wp = np.where(tot > 0.0, wp / np.where(tot > 0.0, tot, 1.0), np.array(w)[:, None])
        return np.einsum("jp,jpka->pka", wp, v4)

    def desired(
        self,
        t_ns: int,
        plans: Mapping[int, PiecewisePolynomial],
        weights: Mapping[int, float],
        shape_to: Mapping[int, np.ndarray],
        own_yaw: float,
    ) -> np.ndarray:
        """x_i,d(t) = Σ_j c_ij (x_j(t) − s_ij) (eq. 5, sign fixed), shape (4,), yaw near ``own_yaw``.

        Only neighbours with a positive weight and a plan count; their weights are rescaled to sum 1.
        """
        x = self._desired_samples(t_ns, np.zeros(1), plans, weights, shape_to, float(own_yaw))
        return x[0, 0].copy()

    # -- the QP ----------------------------------------------------------------------------------------

    def _initial(self, initial: np.ndarray) -> np.ndarray:
        d = np.asarray(initial, dtype=float)
        if d.ndim != 2 or d.shape[1] != AXES or d.shape[0] < self._r + 1:
            raise ValueError(
                f"initial must be ({self._r + 1}, {AXES}) derivatives 0..{self._r}, got {d.shape}"
            )
        if not np.all(np.isfinite(d[: self._r + 1])):
            raise ValueError("initial derivatives must be finite")
        return d[: self._r + 1]

    def _samples(self, t_c_ns, initial, plans, weights, shape_to) -> np.ndarray:
        x = self._desired_samples(t_c_ns, self._offsets, plans, weights, shape_to, float(initial[0, 3]))
        return x[1:].reshape(-1, AXES)  # drop the τ = 0 reference sample; rows ordered (node q, derivative j)

    def update(
        self,
        t_c_ns: int,
        initial: np.ndarray,
        plans: Mapping[int, PiecewisePolynomial],
        weights: Mapping[int, float],
        shape_to: Mapping[int, np.ndarray],
        obstacles: Sequence[Obstacle] = (),
        previous: PiecewisePolynomial | None = None,
        own_id: int = 0,
    ) -> PiecewisePolynomial:
        """Solve eq. (7) at t_c; returns the plan over [t_c, t_c + t_h] (segments ``config.segments_s``).

        Args:
            t_c_ns: the current fleet time t_c (ns).
            initial: (r+1, 4) derivatives 0..r of [x, y, z, ψ] at t_c (SI units, rad); extra rows ignored.
            plans: each neighbour's last plan.
            weights: the confidence row ``{j: c_ij}`` (neighbours with weight 0 or no plan are skipped).
            shape_to: ``{j: s_ij}``, the shape vector from this robot i to neighbour j: a (4,) vector, or
                while the shape moves (a formation change) s_ij and its derivatives 0..k at
                :attr:`sample_offsets_s`, shape (len(sample_offsets_s), k + 1, 4).
            obstacles: the robots to keep clear of (``config.separation``; agent/separation.py).
            previous: this robot's previous plan, the linearisation point of the separation rows.
            own_id: this robot's id (breaks the tie of two robots at one point).

        Raises:
            SeparationInfeasible: no plan keeps the separation (``last_separation`` is "infeasible"; the
                caller falls back, e.g. to :meth:`brake`).
        """
        t0, c0 = time.perf_counter(), time.thread_time()
        try:
            d = self._initial(initial)
            xd = self._samples(t_c_ns, d, plans, weights, shape_to)
            coeffs = self._p_mat @ xd + self._g_mat @ d  # (m·(n+1), 4), seconds, segment-major
            self.last_separation = "off"
            if self.separation is not None and obstacles:
                coeffs = self._separate(int(t_c_ns), coeffs, obstacles, previous, own_id, d[0, :3], d[1, :3])
            return self._plan(t_c_ns, coeffs)
        finally:
            self.last_solve_s = time.perf_counter() - t0
            self.last_solve_cpu_s = time.thread_time() - c0

    def _plan(self, t_c_ns: int, coeffs: np.ndarray) -> PiecewisePolynomial:
        return PiecewisePolynomial(int(t_c_ns), self._segs, coeffs.reshape(-1, self._n1, AXES).transpose(0, 2, 1))

    def _obstacle_samples(self, t_c_ns: int, obstacles: Sequence[Obstacle], velocity: bool) -> np.ndarray:
        """(J, K, 3) each obstacle's position at the separation samples, or with ``velocity`` (J, K, 2, 3)
        position and velocity — taken from the samples of x_d already made when the obstacle is a weighted
        neighbour (the usual case: one fancy index), else sampled in one batch."""
        sep = self.separation
        assert sep is not None
        raw = self._raw
        ks = [-1] * len(obstacles)
        if raw is not None and raw[0] == t_c_ns and raw[1] is self._offsets:
            have = {id(p): k for k, p in enumerate(raw[2])}
            ks = [have.get(id(o.plan), -1) for o in obstacles]
            if min(ks) >= 0:
                rows = np.array(ks)[:, None]
                return raw[3][rows, self._sep_idx, :2, :3] if velocity else raw[3][rows, self._sep_idx, 0, :3]
        out = np.empty((len(obstacles), sep.tau_s.size, 2, 3))
        rest = [n for n, k in enumerate(ks) if k < 0]
        for n, k in enumerate(ks):
            if k >= 0:
                out[n] = raw[3][k, self._sep_idx, :2, :3]
        out[rest] = _batch_samples([obstacles[n].plan for n in rest], t_c_ns, sep.tau_s, 1)[..., :3]
        return out if velocity else out[:, :, 0]

    def _linearisation(self, previous: PiecewisePolynomial, t_c_ns: int) -> tuple[np.ndarray, np.ndarray]:
        """The previous plan's position and velocity at the separation samples (K, 3) each: one
        Vandermonde product for a one-segment plan that covers them (this planner's own last plan)."""
        sep = self.separation
        assert sep is not None
        t_rel = (t_c_ns - previous.t0_ns) * 1e-9 + sep.tau_s
        if previous.n_segments > 1 or t_rel[0] < 0.0:
            lin = _batch_samples([previous], t_c_ns, sep.tau_s, 1)[0, :, :, :3]
            return lin[:, 0], lin[:, 1]
        late = t_rel > previous.duration_s  # beyond its end a plan holds its end value
        t_rel = np.minimum(t_rel, previous.duration_s)
        c = previous.coeffs[0, :3, :]  # (3, n1)
        n1 = c.shape[1]
        pw = np.empty((t_rel.size, n1))
        pw[:, 0] = 1.0
        pw[:, 1:] = t_rel[:, None]
        np.multiply.accumulate(pw, axis=1, out=pw)
        dpw = np.zeros_like(pw)
        dpw[:, 1:] = pw[:, :-1] * np.arange(1, n1)
        dpw[late] = 0.0
        return pw @ c.T, dpw @ c.T

    def _separate(self, t_c_ns: int, coeffs: np.ndarray, obstacles: Sequence[Obstacle],
                  previous: PiecewisePolynomial | None, own_id: int, p0: np.ndarray, v0: np.ndarray) -> np.ndarray:
        """The plan's coefficients with the separation rows of agent/separation.py met (eq. 7 + (S)).
        ``p0``, ``v0``: this robot's position and velocity at t_c (the plan's initial state)."""
        sep = self.separation
        assert sep is not None
        self.last_way_out = False
        obs_p = self._obstacle_samples(t_c_ns, obstacles, velocity=False)  # (J, K, 3)
        radii = [o.radius_m for o in obstacles]
        p_unc = sep.rows[0] @ coeffs[:, :3]
        columns = any(o.floor_m is not None for o in obstacles)  # a silent robot: a column to the ground
        if any(o.lookahead_s is not None for o in obstacles):
            obs_p = obs_p.copy()
            for n, o in enumerate(obstacles):
                if o.lookahead_s is not None:  # rows only up to its lookahead: park the rest far away
                    obs_p[n, sep.tau_s > o.lookahead_s, 0] += _FAR_M
        rel = p_unc[None] - (column_points(obs_p, obstacles, p_unc[:, 2]) if columns else obs_p)
        d2 = np.einsum("jka,jka->jk", rel, rel)
        if max(radii) == 0.0:  # the usual case: one keep distance for all
            free = d2.min() >= sep.cfg.keep_m**2
            keep = np.full(len(obstacles), sep.cfg.keep_m)
        else:
            keep = sep.cfg.keep_m + np.array(radii)
            free = bool(np.all(d2 >= (keep * keep)[:, None]))
        if free:
            self.last_separation = "free"
            return coeffs
        obs_v = self._obstacle_samples(t_c_ns, obstacles, velocity=True)[:, :, 1]
        lin_p = lin_v = None
        if previous is not None:
            lin_p, lin_v = self._linearisation(previous, t_c_ns)
        if columns:
            obs_p = column_points(obs_p, obstacles, (p_unc if lin_p is None else lin_p)[:, 2])
        ids, unbiased = np.array([o.id for o in obstacles]), np.array([o.floor_m is not None for o in obstacles])
        try:
            try:
                delta = sep.solve(coeffs, keep, obs_p, obs_v, ids, own_id, lin_p, lin_v, p_unc=p_unc, unbiased=unbiased)
            except SeparationInfeasible:  # no plan keeps it from here: one that brakes and backs away, if any
                way_out = self._way_out(t_c_ns, obstacles, keep, p0, v0)
                if way_out is keep:
                    raise
                delta = sep.solve(coeffs, way_out, obs_p, obs_v, ids, own_id, lin_p, lin_v, p_unc=p_unc,
                                  unbiased=unbiased)
                self.last_way_out = True
        except SeparationInfeasible:
            self.last_separation = "infeasible"
            raise
        self.last_separation = "constrained"
        if delta is None:
            return coeffs
        out = coeffs.copy()
        out[:, :3] += delta
        return out

    def _way_out(self, t_c_ns: int, obstacles: Sequence[Obstacle], keep: np.ndarray, p0: np.ndarray,
                 v0: np.ndarray) -> np.ndarray:
        """After no plan kept ``keep`` (J,): the (J, K) rows, where the robot cannot keep it from here (an
        obstacle appeared, or grew, next to it or in its way), that ask no more than a brake of the closing speed at
        ``brake_mps2`` and then a retreat at ``exit_speed_mps`` can give, min(keep, d(τ_k)) with
        d(τ) = d₀ − v τ + ½ a τ² up to the stop, then d_stop + v_exit (τ − τ_stop) — so the QP has an answer
        that brakes and backs away instead of none (and a fallback brake along the plan, into it)."""
        sep = self.separation
        assert sep is not None
        cfg = sep.cfg
        now = _batch_samples([o.plan for o in obstacles], t_c_ns, np.zeros(1), 1)[:, :, :2, :3]  # (J, 1, 2, 3)
        pos = column_points(now[:, :, 0], obstacles, np.array([p0[2]]))[:, 0]  # a column's point nearest p0
        vel = now[:, 0, 1]
        rel = p0 - pos
        d0 = np.linalg.norm(rel, axis=1)
        u = rel / np.maximum(d0, 1e-9)[:, None]
        closing = np.maximum(0.0, -(u * (v0 - vel)).sum(axis=1))  # (J,)
        t_stop = closing / cfg.brake_mps2
        d_stop = d0 - 0.5 * closing * t_stop
        tau = sep.tau_s[None, :]
        braking = d0[:, None] - closing[:, None] * tau + 0.5 * cfg.brake_mps2 * tau * tau
        reach = np.where(tau < t_stop[:, None], braking, d_stop[:, None] + cfg.exit_speed_mps * (tau - t_stop[:, None]))
        short = (reach < keep[:, None]).any(axis=1)
        if not short.any():
            return keep
        out = np.repeat(keep[:, None], sep.tau_s.size, axis=1)
        out[short] = np.minimum(keep[short, None], reach[short])
        return out

    def brake(self, t_c_ns: int, initial: np.ndarray, previous: PiecewisePolynomial,
              decel_mps2: float = 2.5) -> PiecewisePolynomial:
        """The fallback when the separation rows cannot be met: brake to a hover along the previous plan.

        The desired state is the previous plan slowed down, x_d(τ) = x̄(t_c + σ(τ)) with σ′ = 1 − b(τ/T)
        (b the septic smoothstep), so σ′, σ″, σ‴ start at 1, 0, 0 (no step in x_d up to jerk) and the
        warp stops at τ = T having covered T/2 of the path; T = 2.1875 ‖v‖ / ``decel_mps2`` (b′ peaks at
        2.1875) within [0.5 s, t_h]. Solved through the KKT path like any replan (eq. 7 against that x_d).
        """
        t0, c0 = time.perf_counter(), time.thread_time()
        d = self._initial(initial)
        K = self._k + 1
        if K > 5:
            raise ValueError("brake: the plan's derivatives reach 4 only")
        speed = float(np.linalg.norm(d[1, :3])) if d.shape[0] > 1 else 0.0
        T = min(max(2.1875 * speed / decel_mps2, 0.5), self._th)
        tau = self._nodes_s
        u = tau / T
        b = smoothstep_array(u, 3)  # the smoothstep and its first three derivatives in u
        # σ(τ) = τ − T·B(u), B(u) = ∫₀ᵘ b = 7u⁵ − 14u⁶ + 10u⁷ − 2.5u⁸ (σ = T/2 beyond T)
        uc = np.clip(u, 0.0, 1.0)
        sigma = np.where(u < 1.0, tau - T * (7 * uc**5 - 14 * uc**6 + 10 * uc**7 - 2.5 * uc**8), 0.5 * T)
        s1, s2, s3, s4 = 1.0 - b[:, 0], -b[:, 1] / T, -b[:, 2] / T**2, -b[:, 3] / T**3
        at = int(t_c_ns) + np.round(sigma * 1e9).astype(np.int64)
        f = [previous.evaluate(at, r) for r in range(K)]  # f⁽ʳ⁾ at σ, (Q, 4) each
        c1, c2, c3, c4 = s1[:, None], s2[:, None], s3[:, None], s4[:, None]
        # Faà di Bruno up to the 4th derivative of f(σ(τ)).
        xs = [f[0], f[1] * c1, f[2] * c1**2 + f[1] * c2, f[3] * c1**3 + 3 * f[2] * c1 * c2 + f[1] * c3,
              f[4] * c1**4 + 6 * f[3] * c1**2 * c2 + f[2] * (3 * c2**2 + 4 * c1 * c3) + f[1] * c4] if K == 5 else None
        if xs is None:
            raise ValueError("brake: needs kappa of length 4 (derivatives 0..4 of x_d)")
        xd = np.stack(xs, axis=1).reshape(-1, AXES)  # rows (node q, derivative j)
        plan = self._plan(t_c_ns, self._p_mat @ xd + self._g_mat @ d)
        self.last_solve_s = time.perf_counter() - t0
        self.last_solve_cpu_s = time.thread_time() - c0
        return plan

    def solve_with_piqp(
        self,
        t_c_ns: int,
        initial: np.ndarray,
        plans: Mapping[int, PiecewisePolynomial],
        weights: Mapping[int, float],
        shape_to: Mapping[int, np.ndarray],
    ) -> PiecewisePolynomial:
        """The same problem as :meth:`update`, solved by PIQP's dense interior-point solver (for checking).

        PIQP minimises ½ aᵀPa + cᵀa s.t. Aa = b; here P = 2H, c = −2·(linear term), per axis.
        """
        import piqp

        d = self._initial(initial)
        xd = self._samples(t_c_ns, d, plans, weights, shape_to)
        lin = self._lin @ xd  # (nv, 4) in Legendre coefficients
        nv, nc = self._hess.shape[0], self._amat.shape[0]
        rhs = np.zeros((nc, AXES))
        rhs[: self._r + 1] = d  # the derivatives at t_c; the continuity rows are homogeneous
        out = np.zeros((nv, AXES))
        for ax in range(AXES):
            solver = piqp.DenseSolver()
            solver.settings.eps_abs = 1e-11
            solver.settings.eps_rel = 1e-12
            solver.setup(
                np.asfortranarray(2.0 * self._hess),
                -2.0 * lin[:, ax],
                np.asfortranarray(self._amat),
                rhs[:, ax].copy(),
            )
            status = solver.solve()
            if status != piqp.PIQP_SOLVED:
                raise RuntimeError(f"piqp failed on axis {ax}: {status}")
            out[:, ax] = solver.result.x
        coeffs = self._to_seconds @ out
        return PiecewisePolynomial(int(t_c_ns), self._segs, coeffs.reshape(-1, self._n1, AXES).transpose(0, 2, 1))

    @property
    def kkt_condition_number(self) -> float:
        """2-norm condition number of the KKT matrix factored in ``__init__``."""
        return self._kkt_cond


def _bench_plans(rng: np.random.Generator, n_plans: int, t0_ns: int) -> dict[int, PiecewisePolynomial]:
    plans = {}
    for j in range(2, 2 + n_plans):
        coeffs = rng.normal(scale=0.3, size=(4, AXES, 8)) / np.arange(1, 9) ** 2
        plans[j] = PiecewisePolynomial(t0_ns, np.array([0.7, 0.9, 1.1, 2.0]), coeffs)
    return plans


def _fleet_plans(planner: RecedingHorizonPlanner) -> dict[int, PiecewisePolynomial]:
    """What a follower of formation.toml holds: the leader's minimum-snap plan over the paper course
    (16 s, 7 segments of degree 7) and two other followers' horizon plans from this planner."""
    from formflight.agent.minsnap import PAPER_COURSE_KEYFRAMES, MinimumSnapPlanner

    lead = MinimumSnapPlanner().plan(np.asarray(PAPER_COURSE_KEYFRAMES), 16.0, t0_ns=0)
    plans = {1: lead}
    for j, off in ((3, np.array([0.0, -1.2, 0.0, 0.0])), (4, np.array([-0.7, -0.6, 0.0, 0.0]))):
        init = lead.derivatives(3_000_000_000, 3)
        init[0] += off
        plans[j] = planner.update(3_000_000_000, init, {1: lead}, {1: 1.0}, {1: -off})
    return plans


def _time_us(fn, n: int, prepare=None) -> tuple[np.ndarray, np.ndarray]:
    """Wall and thread-CPU time (µs) of fn(i, prepare(i)) for i < n; ``prepare`` runs untimed."""
    wall, cpu = np.empty(n), np.empty(n)
    for i in range(n):
        arg = prepare(i) if prepare is not None else None
        t0, c0 = time.perf_counter_ns(), time.thread_time_ns()
        fn(i, arg)
        cpu[i] = (time.thread_time_ns() - c0) * 1e-3
        wall[i] = (time.perf_counter_ns() - t0) * 1e-3
    return wall, cpu


def _time_separated(planner: RecedingHorizonPlanner, fleet: dict[int, PiecewisePolynomial],
                    weights: dict[int, float], at: np.ndarray, slot: np.ndarray, n: int) -> tuple[np.ndarray, str]:
    """Thread CPU time (µs) of n replans of a follower ``at`` an offset from the leader and asked for
    ``slot``, among the fleet's plans, every plan an obstacle, fresh plan objects at every call; and the
    last call's separation status."""
    t_ns, lead = 3_000_000_000, fleet[1]
    shape_to = {1: -slot, 3: np.array([0.0, -1.2, 0.0, 0.0]) - slot, 4: np.array([-0.7, -0.6, 0.0, 0.0]) - slot}

    def initial(t: int) -> np.ndarray:
        d = lead.derivatives(t, 3)
        d[0] += at
        return d

    prev = planner.update(t_ns - 50_000_000, initial(t_ns - 50_000_000), fleet, weights, shape_to)

    def prepare(i: int):  # untimed: fresh plan objects, the obstacles made of them, the initial state
        plans = {j: PiecewisePolynomial(p.t0_ns, p.durations_s, p.coeffs) for j, p in fleet.items()}
        t = t_ns + (i % 10) * 50_000_000
        return t, initial(t), plans, [Obstacle(j, p) for j, p in plans.items()]

    def call(_i: int, arg) -> None:
        t, init, plans, obstacles = arg
        planner.update(t, init, plans, weights, shape_to, obstacles=obstacles, previous=prev, own_id=2)

    for i in range(20):
        call(i, prepare(i))
    _, cpu = _time_us(call, n, prepare)
    return cpu, planner.last_separation


def _bench_separation(config: HorizonConfig | None, fleet: dict[int, PiecewisePolynomial],
                      weights: dict[int, float], n: int) -> dict[str, np.ndarray]:
    """Thread CPU time (µs) of the fleet's replan with the separation rows the fleet flies
    (SeparationConfig's defaults): ``sep_free`` with every robot's plan an obstacle but none within reach
    (the unconstrained path plus the distance check), ``sep_constrained`` with this robot 0.70 m from
    robot 4 and asked for a slot 0.35 m from it (rows active: PIQP solves (P) at every call)."""
    import dataclasses

    planner = RecedingHorizonPlanner(dataclasses.replace(config or HorizonConfig(), separation=SeparationConfig()))
    far = np.array([-1.4, 0.0, 0.0, 0.0])
    free, st_free = _time_separated(planner, fleet, weights, far, far, n)
    con, st_con = _time_separated(planner, fleet, weights, np.array([-0.7, 0.1, 0.0, 0.0]),
                                  np.array([-0.7, -0.25, 0.0, 0.0]), n)
    assert (st_free, st_con) == ("free", "constrained"), (st_free, st_con)
    return {"sep_free_cpu": free, "sep_constrained_cpu": con}


def bench_horizon(n: int = 500, config: HorizonConfig | None = None, seed: int = 0) -> dict[str, float]:
    """Time :meth:`RecedingHorizonPlanner.update` (the configuration the fleet flies by default).

    Returns, in µs per call (the time includes building the returned PiecewisePolynomial):
    ``p50_us``, ``p99_us``, ``mean_us``, ``max_us`` against 3 neighbours with 4-segment degree-7 plans
    reused between calls (as between two arrivals of a neighbour's plan: the coefficient tables are
    cached; the same figure as before the horizon became degree 11, for comparison); ``fresh_*`` with
    new plan objects at every call (a new plan from every neighbour each replan); ``fleet_*`` against
    what a follower of formation.toml holds (:func:`_fleet_plans`), fresh at every call, over the
    course. ``cpu_*`` are the same calls in thread CPU time, which a busy machine's preemption does
    not inflate (the wall-time p99 on a shared host is mostly other processes).
    """
    rng = np.random.default_rng(seed)
    planner = RecedingHorizonPlanner(config)
    shape_to = {j: rng.normal(size=4) for j in (1, 2, 3, 4)}
    weights = {2: 0.5, 3: 0.25, 4: 0.25}
    initial = np.zeros((planner.config.initial_order + 1, AXES))
    plans = _bench_plans(rng, 3, 0)
    for _ in range(20):  # warm up
        planner.update(0, initial, plans, weights, shape_to)
    times, cpu = _time_us(lambda i, _: planner.update((i % 20) * 50_000_000, initial, plans, weights, shape_to), n)

    def copies(src: dict[int, PiecewisePolynomial]):
        return lambda _i: {j: PiecewisePolynomial(p.t0_ns, p.durations_s, p.coeffs) for j, p in src.items()}

    fresh, fresh_cpu = _time_us(lambda i, new: planner.update((i % 20) * 50_000_000, initial, new, weights, shape_to),
                                n, copies(plans))
    fleet = _fleet_plans(planner)
    fleet_w = {1: 1 / 3, 3: 1 / 3, 4: 1 / 3}
    fl, fl_cpu = _time_us(lambda i, new: planner.update(3_000_000_000 + (i % 10) * 50_000_000, initial, new, fleet_w,
                                                        shape_to), n, copies(fleet))

    sep = _bench_separation(config, fleet, fleet_w, n)

    def pct(x: np.ndarray, q: float) -> float:
        return float(np.percentile(x, q))

    return {
        "p50_us": pct(times, 50), "p99_us": pct(times, 99), "mean_us": float(times.mean()),
        "max_us": float(times.max()), "n": float(n),
        "fresh_p50_us": pct(fresh, 50), "fresh_p99_us": pct(fresh, 99),
        "fleet_p50_us": pct(fl, 50), "fleet_p99_us": pct(fl, 99),
        "cpu_p50_us": pct(cpu, 50), "cpu_p99_us": pct(cpu, 99),
        "fresh_cpu_p50_us": pct(fresh_cpu, 50), "fresh_cpu_p99_us": pct(fresh_cpu, 99),
        "fleet_cpu_p50_us": pct(fl_cpu, 50), "fleet_cpu_p99_us": pct(fl_cpu, 99),
        **{f"{k}_{q}_us": pct(v, int(q[1:])) for k, v in sep.items() for q in ("p50", "p99")},
    }
