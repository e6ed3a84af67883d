"""Formations that change shape in flight (beyond the paper, which leaves time-varying shapes to future
work): a schedule of changes every robot knows, blending the shape vectors, the confidence rows and the
graph smoothly from the old formation to the new one.

A change ``k`` (``[[formation.change]]``, or a run-time ``formation/change`` message) starts at
``t_s`` and lasts ``transition_s``. Over it the shape vectors move as

    s_ij(t) = s_ij,old + b(u) (s_ij,new − s_ij,old),   u = (t − t_s) / transition_s ∈ [0, 1]

with the septic smoothstep b(u) = 35u⁴ − 84u⁵ + 70u⁶ − 20u⁷: b, b′, b″, b‴ vanish at both ends, so the
desired state of eq. (7) stays continuous to jerk and the change asks no step in velocity or
acceleration. The yaw part blends the wrapped difference (the short way round). Confidence rows blend
the same way, c_i·(t) = (1 − b) c_i·,old + b c_i·,new — no weight jumps, and a robot heard only in the
new graph fades in. The derivatives of s_ij(t) (chain rule, 1/transition_sᵏ) enter eq. (7)'s
derivative terms.

Shapes that cannot be held are refused when loaded (two robots asked for the same point, or closer
than ``formation.min_separation_m``), naming the pair; a run-time change (:meth:`ShapeSchedule.with_change`)
is checked the same way, and also refused when it starts before the schedule's last change has ended or
less than :data:`RUNTIME_LEAD_S` after it arrives (so every robot has it before it begins).

For the planner, :meth:`ShapeSchedule.s_samples` gives s_ij and its derivatives at many times at once
(vectorised, yaw continuous along the samples), and :meth:`ShapeSchedule.moving` tells whether a change
is in force anywhere in a window (outside changes s_ij is constant and the planner's fast path applies).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from formflight.wire.config import ScenarioError, positive
from formflight.wire.formation import FormationError, Shape, confidence_matrix
from formflight.wire.geometry import wrap_angle

__all__ = [
    "FormationChange",
    "ShapeSchedule",
    "smoothstep",
    "check_holdable",
    "default_min_separation_m",
    "HUMMINGBIRD_ROTOR_RADIUS_M",
    "RUNTIME_LEAD_S",
]

HUMMINGBIRD_ROTOR_RADIUS_M = 0.10  # 8-inch propellers
_SEPARATION_MARGIN_M = 0.05
_NS = 1_000_000_000
RUNTIME_LEAD_S = 0.5
"""A run-time change must start at least this long after it reaches a robot (s)."""
# b(u) = Σ B[k] u^k and its derivatives.
_B = np.array([0.0, 0.0, 0.0, 0.0, 35.0, -84.0, 70.0, -20.0])


def smoothstep_array(u: np.ndarray, order: int = 0) -> np.ndarray:
    """:func:`smoothstep` at many u at once: shape (len(u), order + 1)."""
    u = np.asarray(u, dtype=float).reshape(-1)
    uc = np.clip(u, 0.0, 1.0)
    out = np.zeros((u.size, order + 1))
    c = _B.copy()
    for r in range(order + 1):
        out[:, r] = np.polyval(c[::-1], uc)
        c = c[1:] * np.arange(1, len(c))
    inside = (u > 0.0) & (u < 1.0)
    out[~inside, 1:] = 0.0
    out[u >= 1.0, 0] = 1.0
    out[u <= 0.0, 0] = 0.0
    return out


def smoothstep(u: float, order: int = 0) -> np.ndarray:
    """[b(u), b′(u), …, b⁽ᵒʳᵈᵉʳ⁾(u)] of the septic smoothstep, u clamped to [0, 1] (derivatives 0 outside)."""
    out = np.zeros(order + 1)
    if u <= 0.0:
        return out
    if u >= 1.0:
        out[0] = 1.0
        return out
    c = _B.copy()
    for r in range(order + 1):
        out[r] = np.polyval(c[::-1], u)
        c = c[1:] * np.arange(1, len(c))
    return out


def default_min_separation_m(arm_m: float, rotor_radius_m: float = HUMMINGBIRD_ROTOR_RADIUS_M) -> float:
    """Two vehicles' discs side by side plus a margin: 2 (arm + rotor radius) + 5 cm (0.59 m for a
    Hummingbird)."""
    return 2.0 * (arm_m + rotor_radius_m) + _SEPARATION_MARGIN_M


def check_holdable(shape: Shape, min_separation_m: float, where: str) -> None:
    """Refuse a shape with two robots closer than ``min_separation_m`` (or at the same point)."""
    ids = shape.ids
    pos = {i: shape.s(shape.leader_id, i)[:3] for i in ids}
    for a in range(len(ids)):
        for b in range(a + 1, len(ids)):
            i, j = ids[a], ids[b]
            d = float(np.linalg.norm(pos[j] - pos[i]))
            if d < 1e-9:
                raise ScenarioError(f"{where}: robots {i} and {j} are asked for the same point")
            if d < min_separation_m:
                raise ScenarioError(f"{where}: robots {i} and {j} would be {d:.3f} m apart, closer than "
                                    f"formation.min_separation_m = {min_separation_m:.3f} m")


@dataclass(frozen=True)
class FormationChange:
    """One change of formation (``[[formation.change]]``): from ``t_s`` (fleet s) over ``transition_s``
    to ``shape`` (vectors from the leader, every follower), and optionally a new ``confidence``
    (``"equal"`` or an N×N matrix) and ``graph`` (``{"<id>" = [ids it hears]}``); what is not given
    stays as it was."""

    t_s: float
    transition_s: float
    shape: Mapping[str, tuple[float, float, float, float]]
    confidence: Any = None
    graph: Mapping[str, tuple[int, ...]] | None = None

    def _check(self, p: str) -> None:
        if not (self.t_s >= 0 and math.isfinite(self.t_s)):
            raise ScenarioError(f"{p}.t_s: must be >= 0 s, got {self.t_s}")
        positive(f"{p}.transition_s", self.transition_s)
        if self.confidence is not None and not (self.confidence == "equal" or isinstance(self.confidence,
                                                                                           list | tuple)):
            raise ScenarioError(f"{p}.confidence: must be \"equal\" or an N×N matrix, got {self.confidence!r}")


@dataclass(frozen=True)
class _Phase:
    start_ns: int
    end_ns: int
    old_shape: Shape
    new_shape: Shape
    old_c: np.ndarray
    new_c: np.ndarray
    dur_s: float


@dataclass
class ShapeSchedule:
    """The formation in force at any fleet time: shape vectors with derivatives and confidence rows,
    blended through each change (see the module docstring). Pure; every robot builds the same one."""

    ids: tuple[int, ...]
    leader_id: int
    shape: Shape
    confidence: np.ndarray  # N×N in the order of ids
    phases: list[_Phase] = field(default_factory=list)
    min_separation_m: float = 0.0
    # The confidence and graph given last ("what is not given stays as it was" for the next change).
    confidence_spec: Any = "equal"
    graph_spec: Mapping[int, tuple[int, ...]] | None = None

    @classmethod
    def build(cls, ids: Sequence[int], leader_id: int, shape: Shape, confidence: Any,
              graph: Mapping[int, Sequence[int]] | None, changes: Sequence[FormationChange],
              min_separation_m: float, path: str = "formation") -> ShapeSchedule:
        """The schedule of the scenario's formation; refuses changes that overlap, shapes that are
        inconsistent or cannot be held, and confidence/graph rows that do not validate — naming the
        change (``formation.change[1].shape``)."""
        ids = tuple(ids)
        check_holdable(shape, min_separation_m, f"{path}.shape")
        c0 = confidence_matrix(ids, leader_id, confidence, graph)
        sch = cls(ids, leader_id, shape, c0, [], float(min_separation_m), confidence, graph)
        for k, ch in enumerate(changes):
            sch._append(ch, f"{path}.change[{k}]")
        return sch

    def _append(self, ch: FormationChange, where: str) -> None:
        """Validate one change against the schedule's end and append it (ScenarioError names ``where``)."""
        ch._check(where)
        start, end = int(round(ch.t_s * _NS)), int(round((ch.t_s + ch.transition_s) * _NS))
        old = self.phases[-1] if self.phases else None
        if old is not None and start < old.end_ns:
            raise ScenarioError(f"{where}.t_s: starts at {ch.t_s} s, before the previous change has ended")
        conf, gr = self.confidence_spec, self.graph_spec
        try:
            new_shape = Shape.from_leader(self.leader_id, {int(j): v for j, v in ch.shape.items()}, robot_ids=self.ids)
            if ch.confidence is not None:
                conf = ch.confidence
            if ch.graph is not None:
                gr = {int(i): tuple(int(j) for j in js) for i, js in ch.graph.items()}
            new_c = confidence_matrix(self.ids, self.leader_id, conf, gr)
        except (FormationError, TypeError, ValueError) as e:
            raise ScenarioError(f"{where}: {e}") from None
        check_holdable(new_shape, self.min_separation_m, f"{where}.shape")
        self.phases.append(_Phase(start, end, old.new_shape if old else self.shape, new_shape,
                                  old.new_c if old else self.confidence, new_c, float(ch.transition_s)))
        self.confidence_spec, self.graph_spec = conf, gr

    def with_change(self, ch: FormationChange, now_ns: int, where: str = "formation/change") -> ShapeSchedule:
        """A new schedule with a run-time change appended, or ScenarioError (this schedule unchanged):
        the change must be consistent and holdable like a scheduled one, start after the last change
        has ended, and start at least :data:`RUNTIME_LEAD_S` after ``now_ns``."""
        if ch.t_s * _NS < now_ns + RUNTIME_LEAD_S * _NS:
            raise ScenarioError(f"{where}.t_s: starts at {ch.t_s:g} s, less than {RUNTIME_LEAD_S:g} s after it "
                                f"arrived at {now_ns / _NS:.3f} s")
        new = ShapeSchedule(self.ids, self.leader_id, self.shape, self.confidence, list(self.phases),
                            self.min_separation_m, self.confidence_spec, self.graph_spec)
        new._append(ch, where)
        return new

    def _phase_at(self, t_ns: int) -> tuple[_Phase | None, float]:
        """The change in force at ``t_ns`` (the last one begun) and its progress u ∈ [0, 1]."""
        cur = None
        for ph in self.phases:
            if t_ns >= ph.start_ns:
                cur = ph
            else:
                break
        if cur is None:
            return None, 0.0
        return cur, min(1.0, (t_ns - cur.start_ns) / max(cur.end_ns - cur.start_ns, 1))

    def s(self, i: int, j: int, t_ns: int, order: int = 0) -> np.ndarray:
        """s_ij(t) and its time derivatives, shape (order + 1, 4): rows [s, ṡ, s̈, …] (m, m/s, …; yaw rad)."""
        out = np.zeros((order + 1, 4))
        ph, u = self._phase_at(int(t_ns))
        if ph is None:
            out[0] = self.shape.s(i, j)
            return out
        a, b = ph.old_shape.s(i, j), ph.new_shape.s(i, j)
        d = b - a
        d[3] = wrap_angle(d[3])
        bl = smoothstep(u, order)
        out[0] = a + bl[0] * d
        out[0, 3] = wrap_angle(out[0, 3])
        for r in range(1, order + 1):
            out[r] = bl[r] / ph.dur_s**r * d
        return out

    def row(self, i: int, t_ns: int) -> dict[int, float]:
        """Robot i's confidence row c_i·(t) ``{j: c_ij}`` over the robots with a nonzero weight."""
        k = self.ids.index(i)
        ph, u = self._phase_at(int(t_ns))
        if ph is None:
            r = self.confidence[k]
        else:
            b = smoothstep(u)[0]
            r = (1.0 - b) * ph.old_c[k] + b * ph.new_c[k]
        return {j: c for j, c in zip(self.ids, r.tolist(), strict=True) if j != i and c > 0.0}

    def moving(self, t0_ns: int, t1_ns: int) -> bool:
        """Whether a change is in force anywhere in [t0_ns, t1_ns] (s_ij(t) not constant there)."""
        return any(ph.start_ns < t1_ns and ph.end_ns > t0_ns for ph in self.phases)

    def s_samples(self, i: int, j: int, t_ns: np.ndarray, order: int = 0) -> np.ndarray:
        """s_ij and its derivatives at each of the ascending times ``t_ns`` at once: shape
        (len(t), order + 1, 4), as :meth:`s` row by row, except that the yaw is kept continuous along
        the samples (unwrapped) rather than wrapped at each."""
        t = np.asarray(t_ns, dtype=np.int64).reshape(-1)
        out = np.zeros((t.size, order + 1, 4))
        out[:, 0, :] = self.shape.s(i, j)
        for ph in self.phases:
            m = t >= ph.start_ns
            if not m.any():
                break
            a, b = ph.old_shape.s(i, j), ph.new_shape.s(i, j)
            d = b - a
            d[3] = wrap_angle(d[3])
            u = (t[m] - ph.start_ns) / max(ph.end_ns - ph.start_ns, 1)
            bl = smoothstep_array(u, order)  # (n, order + 1)
            out[m, 0, :] = a + bl[:, :1] * d
            out[m, 1:, :] = 0.0
            for r in range(1, order + 1):
                out[m, r, :] = (bl[:, r:r + 1] / ph.dur_s**r) * d
        out[:, 0, 3] = np.unwrap(out[:, 0, 3])
        return out

    def hears(self, i: int) -> set[int]:
        """Every robot i has a weight on at some time of the schedule (whose plans it must take)."""
        k = self.ids.index(i)
        mats = [self.confidence] + [ph.new_c for ph in self.phases]
        return {j for n, j in enumerate(self.ids) if j != i and any(m[k, n] > 0 for m in mats)}

    def near(self, i: int, radius_m: float) -> set[int]:
        """Every robot whose slot comes within ``radius_m`` of i's at some time of the schedule: in a
        shape, or on the way between two (the blend moves s_ij(t) along the straight segment from the
        old to the new, so its closest point to i is that segment's to the origin). The robots whose
        plans i must keep clear of (formation.separation_range_m)."""
        out: set[int] = set()
        for j in self.ids:
            if j == i:
                continue
            segs = [(self.shape.s(i, j)[:3], self.shape.s(i, j)[:3])]
            segs += [(ph.old_shape.s(i, j)[:3], ph.new_shape.s(i, j)[:3]) for ph in self.phases]
            if any(_closest_to_origin(a, b) <= radius_m for a, b in segs):
                out.add(j)
        return out

    def boundaries_ns(self) -> list[tuple[int, int]]:
        """(start, end) of every change, fleet ns (for the phase events)."""
        return [(ph.start_ns, ph.end_ns) for ph in self.phases]


def _closest_to_origin(a: np.ndarray, b: np.ndarray) -> float:
    """Distance from the origin to the segment [a, b]."""
    d = b - a
    dd = float(d @ d)
    u = 0.0 if dd == 0.0 else min(1.0, max(0.0, -float(a @ d) / dd))
    return float(np.linalg.norm(a + u * d))
