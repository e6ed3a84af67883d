"""Plan plausibility and event rate limits: pure cores every receiver uses (netem and each agent);
unit-tested without Zenoh (tests/test_guard.py). Decisions and figures: docs/security.md.

A plan that decodes is still only a claim. :class:`PlanGuard` takes one from sender j only if

1. its size is within the contract: at most ``max_segments`` segments and ``max_span_s`` of span;
2. its stamps are in the window: sent no later than ``now + stamp_tolerance``, starting in
   ``[now − max_span, now + max_lead]`` (a plan in force started at most its span ago — the leader's
   whole course is one plan — and nobody plans from the future);
3. it is within the vehicle's envelope: speed, acceleration and jerk sampled over the whole span;
4. it is the newest of j's current session (:class:`~formflight.shell.lockstep.Sessions`: the highest
   sequence, no faster than one per tick; another session only after the current one fell quiet);
5. it does not jump: at the switch (now) its position is within ``jump_m`` of j's previous plan,
   plus ``drift_mps`` for every second since that plan was sent (an old plan forecasts less well).

Every refusal is counted per sender and reason. ``distrust_after`` consecutive content refusals
(1–3 and 5: the sender's own plans are implausible, not a stale copy) make the verdict say so, and
the agent gives that neighbour weight 0 as for a failure, until one of its plans is taken again.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass

import numpy as np

from formflight.shell.lockstep import ACCEPT, Sessions, Verdict
from formflight.wire.messages import PLAN_MAX_SEGMENTS, Plan
from formflight.wire.poly import PiecewisePolynomial, derivative_basis
from formflight.wire.scenario import Scenario

__all__ = ["PlanLimits", "PlanGuard", "PlanVerdict", "RateLimit", "BoundedCounter", "CONTENT_REASONS", "plan_guard"]

_NS = 1_000_000_000
# Reasons that say the sender's plan itself is implausible (towards distrust); stale or conflicting
# sequences are what a forger or a reordering network produces and say nothing about the sender.
CONTENT_REASONS = frozenset({"segments", "span", "sent_ahead", "starts_late", "starts_early", "speed", "accel",
                             "jerk", "jump", "below_ground"})


@dataclass(frozen=True)
class PlanLimits:
    """The stated limits; :func:`plan_guard` takes them from the scenario's ``[guard]`` (docs/scenario.md),
    whose defaults these are."""

    max_segments: int = PLAN_MAX_SEGMENTS
    max_span_s: float = 60.0
    max_lead_s: float = 0.5
    stamp_tolerance_s: float = 0.1
    max_speed_mps: float = 10.0
    max_accel_mps2: float = 40.0
    max_jerk_mps3: float = 2000.0
    jump_m: float = 0.3
    drift_mps: float = 3.0
    min_z_m: float = -0.1
    distrust_after: int = 3
    samples_per_segment: int = 16


@dataclass(frozen=True)
class PlanVerdict(Verdict):
    """A :class:`Verdict` for a plan; ``distrust``: this refusal completes a run of ``distrust_after``
    content refusals of the sender."""

    distrust: bool = False


@dataclass
class _Prev:
    plan: Plan
    poly: PiecewisePolynomial


class PlanGuard:
    """Which neighbour plans a receiver believes (see the module docstring)."""

    def __init__(self, limits: PlanLimits, tick_ns: int, takeover_ns: int) -> None:
        self.limits = limits
        self._grid = np.linspace(0.0, 1.0, limits.samples_per_segment + 1)  # the envelope's points per segment
        self.sessions = Sessions(tick_ns, takeover_ns)
        self._prev: dict[int, _Prev] = {}
        self.refused: Counter[tuple[int, str]] = Counter()
        self.accepted: Counter[int] = Counter()
        self._streak: Counter[int] = Counter()

    # -------------------------------------------------------------------------------------- checks
    def _size_and_time(self, p: Plan, now_ns: int) -> Verdict:
        lim = self.limits
        m = int(p.durations.shape[0])
        if m > lim.max_segments:
            return Verdict(False, "segments", f"Plan from robot {p.id}: {m} segments (at most {lim.max_segments})")
        span = float(np.sum(p.durations))
        if span > lim.max_span_s:
            return Verdict(False, "span", f"Plan from robot {p.id}: spans {span:.1f} s (at most {lim.max_span_s:g} s)")
        tol = int(lim.stamp_tolerance_s * _NS)
        if p.t_ns > now_ns + tol:
            return Verdict(False, "sent_ahead", f"Plan.t_ns from robot {p.id}: sent {(p.t_ns - now_ns) * 1e-9:.3f} s "
                                                f"ahead of the fleet time {now_ns * 1e-9:.3f} s")
        if p.t0_ns > now_ns + int(lim.max_lead_s * _NS):
            return Verdict(False, "starts_late", f"Plan.t0_ns from robot {p.id}: starts "
                                                 f"{(p.t0_ns - now_ns) * 1e-9:.3f} s ahead "
                                                 f"(at most {lim.max_lead_s:g} s)")
        if p.t0_ns < now_ns - int(lim.max_span_s * _NS):
            return Verdict(False, "starts_early", f"Plan.t0_ns from robot {p.id}: started "
                                                  f"{(now_ns - p.t0_ns) * 1e-9:.1f} s ago (longer than any plan lasts)")
        return ACCEPT

    def _envelope(self, p: Plan) -> Verdict:
        """The plan's height, speed, acceleration and jerk at ``samples_per_segment + 1`` points of each segment
        against the limits: the powers of the sample times once, each derivative one batched product with its
        falling-factorial coefficients (116 → 30 µs for a follower's plan: every new plan heard pays it)."""
        lim = self.limits
        tau = p.durations[:, None] * self._grid  # (m, S)
        pos = p.coeffs[:, :3, :]  # (m, 3, n+1)
        n1 = pos.shape[2]
        powers = tau[:, :, None] ** np.arange(n1)  # (m, S, n+1)
        fall = derivative_basis(n1, 3)[1]
        z = np.matmul(powers, pos[:, 2, :, None])  # (m, S, 1)
        if float(z.min()) < lim.min_z_m:
            return Verdict(False, "below_ground", f"Plan from robot {p.id}: z reaches {float(z.min()):.2f} m "
                                                  f"(at least {lim.min_z_m:g} m)")
        for r, name, bound, unit in ((1, "speed", lim.max_speed_mps, "m/s"), (2, "accel", lim.max_accel_mps2, "m/s²"),
                                     (3, "jerk", lim.max_jerk_mps3, "m/s³")):
            if r >= n1:  # a polynomial of lower degree: this derivative (and every higher one) is zero
                break
            d = np.matmul(powers[:, :, : n1 - r], (pos[:, :, r:] * fall[r, r:]).transpose(0, 2, 1))  # (m, S, 3)
            peak = float(np.sqrt(np.max(np.einsum("msa,msa->ms", d, d))))
            if not peak <= bound:
                return Verdict(False, name, f"Plan from robot {p.id}: peak {name} {peak:.3g} {unit} beyond the "
                                            f"envelope {bound:g} {unit}")
        return ACCEPT

    def _jump(self, p: Plan, poly: PiecewisePolynomial, now_ns: int) -> Verdict:
        prev = self._prev.get(p.id)
        if prev is None:
            return ACCEPT
        lim = self.limits
        a, b = poly.value_at(now_ns), prev.poly.value_at(now_ns)
        d = math.hypot(a[0] - b[0], a[1] - b[1], a[2] - b[2])
        age_s = max(0.0, (now_ns - prev.plan.t_ns) * 1e-9)
        allowed = lim.jump_m + lim.drift_mps * age_s
        if d > allowed:
            return Verdict(False, "jump", f"Plan from robot {p.id} seq {p.seq}: {d:.2f} m from its previous plan "
                                          f"at the switch (at most {allowed:.2f} m)")
        return ACCEPT

    @staticmethod
    def _same_content(a: Plan, b: Plan) -> bool:
        return (a.t0_ns == b.t0_ns and a.durations.shape == b.durations.shape and a.coeffs.shape == b.coeffs.shape
                and np.array_equal(a.durations, b.durations) and np.array_equal(a.coeffs, b.coeffs))

    # -------------------------------------------------------------------------------------- offer
    def offer(self, p: Plan, now_ns: int) -> tuple[PlanVerdict, PiecewisePolynomial | None]:
        """Check plan ``p`` (decoded, id matching its key) at the receiver's fleet time ``now_ns``.
        Returns the verdict and, when taken, the polynomial to use."""
        v = self._size_and_time(p, now_ns)
        poly = None
        if v:
            v = self.sessions.check(p.id, p.session, p.seq, p.t_ns, now_ns)
        if v:
            prev = self._prev.get(p.id)
            same = prev is not None and self._same_content(p, prev.plan)  # a rebroadcast: checked already
            poly = prev.poly if same else p.to_polynomial()
            if not same:
                v = self._envelope(p)
                if v:
                    v = self._jump(p, poly, now_ns)
        if not v:
            self.refused[(p.id, v.reason)] += 1
            distrust = False
            if v.reason in CONTENT_REASONS:
                self._streak[p.id] += 1
                distrust = self._streak[p.id] == self.limits.distrust_after
            return PlanVerdict(False, v.reason, v.detail, distrust=distrust), None
        self.sessions.commit(p.id, p.session, p.seq, p.t_ns, now_ns)
        self._prev[p.id] = _Prev(p, poly)
        self._streak[p.id] = 0
        self.accepted[p.id] += 1
        return PlanVerdict(True), poly

    def counts(self) -> dict[str, dict[str, int]]:
        """``{sender: {reason: refusals}}`` (JSON-ready)."""
        out: dict[str, dict[str, int]] = {}
        for (j, reason), n in sorted(self.refused.items()):
            out.setdefault(str(j), {})[reason] = n
        return out

    @property
    def total_refused(self) -> int:
        return sum(self.refused.values())


def plan_guard(s: Scenario, tick_ns: int) -> PlanGuard:
    """The guard every receiver of scenario ``s`` uses: the scenario's ``[guard]`` limits, the run's
    length as the longest span, and the failure timeout as the quiet time before another session."""
    g = s.guard
    limits = PlanLimits(max_span_s=s.duration_s, max_lead_s=g.plan_max_lead_s,
                        stamp_tolerance_s=g.stamp_tolerance_ms * 1e-3, max_speed_mps=g.max_speed_mps,
                        max_accel_mps2=g.max_accel_mps2, max_jerk_mps3=g.max_jerk_mps3, jump_m=g.plan_jump_m,
                        drift_mps=g.plan_drift_mps, distrust_after=g.distrust_after)
    failure_timeout_s = s.formation.failure_timeout_s if s.formation is not None else 1.0
    return PlanGuard(limits, tick_ns, int(round(failure_timeout_s * _NS)))


class RateLimit:
    """At most one report per ``interval_ns`` per key (e.g. per sender and event kind); the rest are
    counted as suppressed, and the next report carries how many. Pure: the caller passes the time.
    Bounded: at most ``max_keys`` keys are tracked (the rest share one)."""

    def __init__(self, interval_ns: int = _NS, max_keys: int = 256) -> None:
        self.interval_ns, self.max_keys = int(interval_ns), int(max_keys)
        self._last: dict[object, int] = {}
        self.suppressed: Counter[object] = Counter()

    def allow(self, key: object, now_ns: int) -> tuple[bool, int]:
        """(whether to report now, how many were suppressed since the last report of ``key``)."""
        if key not in self._last and len(self._last) >= self.max_keys:
            key = "(other)"
        last = self._last.get(key)
        if last is not None and now_ns - last < self.interval_ns:
            self.suppressed[key] += 1
            return False, 0
        self._last[key] = int(now_ns)
        return True, self.suppressed.pop(key, 0)


class BoundedCounter(Counter):
    """A Counter of at most ``max_keys`` keys: a flood over made-up keys (``cmd/98765``) is counted
    under ``other`` rather than growing the table."""

    def __init__(self, max_keys: int = 64, other: str = "(other keys)") -> None:
        super().__init__()
        self.max_keys, self.other = int(max_keys), other

    def add(self, key: str, n: int = 1) -> int:
        if key not in self and len(self) >= self.max_keys:
            key = self.other
        self[key] += n
        return self[key]
