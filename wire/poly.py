"""The piecewise-polynomial plan: the trajectory representation every robot broadcasts (paper Sect. 2).

Segment k covers ``[t0_ns + T_k, t0_ns + T_k + durations[k])`` (T_k the sum of earlier durations)
and holds ascending-power coefficients in *local* segment time τ (seconds). Evaluation uses
Horner's rule. Outside its span a plan holds its end value with zero derivatives: it is never
extrapolated.
"""

from __future__ import annotations

from bisect import bisect_right
from dataclasses import dataclass
from functools import cached_property, lru_cache
from math import factorial

import numpy as np

__all__ = ["PiecewisePolynomial", "MAX_DERIVATIVE", "horner", "derivative_coeffs", "derivative_basis"]

MAX_DERIVATIVE = 4


@lru_cache(maxsize=64)
def _falling_factorials(n1: int, order: int) -> np.ndarray:
    """k!/(k−order)! for k = order..n1−1 (cached: plans are built at 20 Hz per neighbour)."""
    out = np.array([factorial(k) // factorial(k - order) for k in range(order, n1)], dtype=float)
    out.setflags(write=False)
    return out


def derivative_coeffs(coeffs: np.ndarray, order: int) -> np.ndarray:
    """Ascending-power coefficients (last axis) of the ``order``-th derivative."""
    n1 = coeffs.shape[-1]
    if order == 0:
        return coeffs
    if order >= n1:
        return np.zeros(coeffs.shape[:-1] + (1,))
    return coeffs[..., order:] * _falling_factorials(n1, order)


def horner(coeffs: np.ndarray, tau: np.ndarray) -> np.ndarray:
    """Evaluate ascending-power polynomials (last axis of ``coeffs``) at ``tau`` by Horner's rule.

    ``coeffs`` has shape ``(..., n+1)`` and ``tau`` broadcasts against ``coeffs.shape[:-1]``.
    """
    out = np.zeros(np.broadcast_shapes(coeffs.shape[:-1], np.shape(tau)))
    for k in range(coeffs.shape[-1] - 1, -1, -1):
        out = out * tau + coeffs[..., k]
    return out


@lru_cache(maxsize=64)
def derivative_basis(n1: int, up_to: int) -> tuple[np.ndarray, np.ndarray]:
    """Index and factor tables with d^r/dτ^r τ^p = fall[r, p] · τ^idx[r, p] (fall = 0 where p < r): derivatives
    0..up_to of n1 ascending powers from the powers themselves (the horizon's batched samples, the guard's
    envelope). Read-only, cached."""
    p = np.arange(n1)
    idx = np.zeros((up_to + 1, n1), dtype=np.intp)
    fall = np.zeros((up_to + 1, n1))
    for r in range(up_to + 1):
        ok = p >= r
        idx[r, ok] = p[ok] - r
        fall[r, ok] = [factorial(i) // factorial(i - r) for i in p[ok]]
    idx.setflags(write=False)
    fall.setflags(write=False)
    return idx, fall


@dataclass(frozen=True, eq=False)
class PiecewisePolynomial:
    """x_d(t) over m segments and A axes (A = 4 for x, y, z, ψ), paper eq. (1) with local time.

    Attributes:
        t0_ns: absolute start time of segment 0 on the fleet clock (ns).
        durations_s: shape (m,), positive segment durations (s).
        coeffs: shape (m, A, n+1), ascending powers of local time τ (s).
    """

    t0_ns: int
    durations_s: np.ndarray
    coeffs: np.ndarray

    def __post_init__(self) -> None:
        d = np.asarray(self.durations_s, dtype=float).reshape(-1)
        c = np.asarray(self.coeffs, dtype=float)
        if c.ndim != 3 or c.shape[0] != d.shape[0] or c.shape[0] == 0:
            raise ValueError(f"coeffs must be (m, axes, n+1) with m = len(durations) > 0, got {c.shape}")
        if not ((d > 0).all() and np.isfinite(d).all() and np.isfinite(c).all()):
            raise ValueError("durations must be positive and finite, coeffs finite")
        d.setflags(write=False)
        c.setflags(write=False)
        object.__setattr__(self, "t0_ns", int(self.t0_ns))
        object.__setattr__(self, "durations_s", d)
        object.__setattr__(self, "coeffs", c)
        knots = np.empty(d.size + 1)
        knots[0] = 0.0
        np.cumsum(d, out=knots[1:])
        knots.setflags(write=False)
        object.__setattr__(self, "_knots_s", knots)

    @cached_property
    def _dcoeffs(self) -> tuple[np.ndarray, ...]:
        """Derivative coefficient tables, built on first evaluation (plans are built at 20 Hz per
        neighbour, and many are only ever sampled in value); evaluation is then pure Horner."""
        return tuple(derivative_coeffs(self.coeffs, r) for r in range(MAX_DERIVATIVE + 1))

    @property
    def n_segments(self) -> int:
        return self.coeffs.shape[0]

    @property
    def n_axes(self) -> int:
        return self.coeffs.shape[1]

    @property
    def degree(self) -> int:
        return self.coeffs.shape[2] - 1

    @property
    def knots_s(self) -> np.ndarray:
        """Segment boundaries relative to ``t0_ns`` (s), shape (m+1,)."""
        return self._knots_s

    @property
    def duration_s(self) -> float:
        return float(self._knots_s[-1])

    @property
    def t_end_ns(self) -> int:
        return self.t0_ns + int(round(self.duration_s * 1e9))

    def _locate(self, t_rel: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Segment index, local time, and an inside-span mask; times outside clamp to the ends."""
        t_clamped = np.clip(t_rel, 0.0, self._knots_s[-1])
        k = np.searchsorted(self._knots_s, t_clamped, side="right") - 1
        k = np.clip(k, 0, self.n_segments - 1)
        tau = t_clamped - self._knots_s[k]
        inside = (t_rel >= 0.0) & (t_rel <= self._knots_s[-1])
        return k, tau, inside

    def evaluate(self, t_ns, derivative: int = 0) -> np.ndarray:
        """Value (derivative 0) or a derivative 1–4 at fleet time(s) ``t_ns``.

        Returns shape (A,) for a scalar time, (len(t), A) for a vector of times. Beyond the span the
        value is held at the end point and every derivative is zero.
        """
        if not 0 <= derivative <= MAX_DERIVATIVE:
            raise ValueError(f"derivative must be in 0..{MAX_DERIVATIVE}, got {derivative}")
        scalar = np.ndim(t_ns) == 0
        if scalar:  # one time (the guard, the FSM, the park point): the scalar path, no vector machinery
            return np.array(self._scalar_row(t_ns, derivative))
        t_rel = (np.atleast_1d(np.asarray(t_ns, dtype=np.int64)) - self.t0_ns).astype(float) * 1e-9
        k, tau, inside = self._locate(t_rel)
        c = self._dcoeffs[derivative][k]  # (len, A, n+1-r)
        out = horner(c, tau[:, None])
        if derivative > 0:
            out[~inside] = 0.0
        return out[0] if scalar else out

    def derivatives(self, t_ns, up_to: int = MAX_DERIVATIVE) -> np.ndarray:
        """Stack of derivatives 0..up_to at ``t_ns``: shape (up_to+1, A) or (up_to+1, len(t), A)."""
        if np.ndim(t_ns) != 0:
            return np.stack([self.evaluate(t_ns, r) for r in range(up_to + 1)])
        return np.array(self.derivatives_list(t_ns, up_to))

    def derivatives_list(self, t_ns: int, up_to: int = MAX_DERIVATIVE) -> list[list[float]]:
        """:meth:`derivatives` at one time as nested lists of floats, rows = derivative orders 0..up_to,
        columns = axes (the 100 Hz control loop: no arrays; the same numbers to the bit)."""
        if not 0 <= up_to <= MAX_DERIVATIVE:
            raise ValueError(f"up_to must be in 0..{MAX_DERIVATIVE}, got {up_to}")
        k, tau, inside = self._locate_scalar(t_ns)
        rows = self._rows[k]
        # Horner's rule per derivative and axis, on the derivative's own powers (its highest first):
        # a leading run of zeros would leave the sum at exactly 0.0, so the result is that of the padded table.
        out = [_horner_floats(rows[r], tau) for r in range(up_to + 1)]
        if not inside:
            for r in range(1, up_to + 1):
                out[r] = [0.0] * len(out[r])  # held end value, zero derivatives: never extrapolated
        return out

    def value_at(self, t_ns: int) -> list[float]:
        """The value (derivative 0) at one fleet time as floats, from the coefficients themselves: the numbers
        of ``evaluate(t_ns)`` to the bit, without building the derivative tables (the plan guard's jump test
        of every new plan heard: a neighbour's plan is otherwise only sampled in batches)."""
        k, tau, _ = self._locate_scalar(t_ns)
        return _horner_floats([cs[::-1] for cs in self.coeffs[k].tolist()], tau)

    def _scalar_row(self, t_ns, derivative: int) -> list[float]:
        """One derivative at one time, as floats (the rows of :meth:`derivatives_list`)."""
        k, tau, inside = self._locate_scalar(t_ns)
        cols = self._rows[k][derivative]
        if derivative > 0 and not inside:
            return [0.0] * len(cols)
        return _horner_floats(cols, tau)

    def _locate_scalar(self, t_ns) -> tuple[int, float, bool]:
        """Segment, local time and inside-span flag of one fleet time (as :meth:`_locate`, in floats)."""
        t_rel = (int(t_ns) - self.t0_ns) * 1e-9
        knots, end = self._knots_list
        if t_rel <= 0.0:
            return 0, 0.0, t_rel == 0.0
        if t_rel >= end:
            return len(knots) - 2, self._last_duration, t_rel == end
        k = min(max(bisect_right(knots, t_rel) - 1, 0), len(knots) - 2)
        return k, t_rel - knots[k], True

    @cached_property
    def _knots_list(self) -> tuple[list[float], float]:
        knots = self._knots_s.tolist()
        return knots, knots[-1]

    @cached_property
    def _last_duration(self) -> float:
        return float(self.durations_s[-1])

    @cached_property
    def _rows(self) -> list[list[list[list[float]]]]:
        """[segment][derivative][axis] → that derivative's coefficients, highest power first (floats)."""
        tables = [dc.tolist() for dc in self._dcoeffs]  # (m, A, n+1-r) each; order ≥ n+1: one zero
        return [[[cs[::-1] for cs in tables[r][k]] for r in range(MAX_DERIVATIVE + 1)]
                for k in range(self.n_segments)]

    def covers(self, t_ns: int) -> bool:
        return self.t0_ns <= t_ns <= self.t_end_ns

    def window(self, t_ns: int, span_s: float) -> PiecewisePolynomial:
        """The whole segments that overlap [t_ns, t_ns + span_s] (the plan itself when that is all of them):
        what a receiver needs of a long plan over that span, the same polynomials, starting at the first
        kept segment's start (on the integer-ns clock: < 0.5 ns off the float knot). Past its span the plan
        is not extended (it holds its end value as any plan)."""
        rel = (int(t_ns) - self.t0_ns) * 1e-9
        knots = self._knots_s
        first = max(0, min(int(np.searchsorted(knots, rel, side="right")) - 1, self.n_segments - 1))
        last = max(first, min(int(np.searchsorted(knots, rel + float(span_s), side="left")), self.n_segments))
        if first == 0 and last >= self.n_segments:
            return self
        last = max(last, first + 1)
        return PiecewisePolynomial(self.t0_ns + int(round(knots[first] * 1e9)), self.durations_s[first:last],
                                   self.coeffs[first:last])

    def trimmed(self) -> PiecewisePolynomial:
        """The same plan at the lowest degree that holds it exactly (trailing all-zero powers dropped: a
        hold is a constant); the plan itself when nothing is zero."""
        nz = np.flatnonzero(np.any(self.coeffs != 0.0, axis=(0, 1)))
        n1 = int(nz[-1]) + 1 if nz.size else 1
        if n1 == self.coeffs.shape[2]:
            return self
        return PiecewisePolynomial(self.t0_ns, self.durations_s, self.coeffs[:, :, :n1])


def _horner_floats(cols: list[list[float]], tau: float) -> list[float]:
    """Horner's rule in plain floats, one axis per row of coefficients given highest power first."""
    out = []
    for cs in cols:
        acc = 0.0
        for c in cs:
            acc = acc * tau + c
        out.append(acc)
    return out
