"""A follower's neighbour table: last plan from each neighbour, its age, the live confidence row (Sect. 4).

"When communication performance degrades, the robots assume that the last trajectory specification
from each neighboring robot is still active ... when critical failures occur (determined by a long
interval without communication), the robots simply modify c_ij accordingly." (Sect. 4)

Pure: time comes in as arguments (fleet-clock ns). State changes are reported by :meth:`update` as
:class:`NeighbourEvent` s:

- ``heard``    a neighbour is heard for the first time;
- ``lost``     a neighbour's last plan arrived more than ``failure_timeout_s`` ago (strictly older:
  at an age exactly equal to the timeout it is still alive);
- ``regained`` a lost neighbour is heard again;
- ``isolated`` no neighbour is left alive (only after at least one had been heard; the caller hovers);
- ``rejoined`` the first neighbour comes back after ``isolated``;
- ``distrusted`` a neighbour whose plans were refused repeatedly (:meth:`NeighbourTable.distrust`) gets
  weight 0 as for a failure, until one of its plans is taken again (then ``regained``).

Every event carries the renormalised row after the update (:func:`wire.formation.renormalise_row`).

Beyond the paper: the table also keeps the plans of robots this one gives no weight (``others``: every
robot of the fleet, for the separation constraints, docs/formation.md), and its nominal row may change
in flight (:meth:`NeighbourTable.set_row`, a formation change). Liveness and the lost/heard events cover
every robot heard; the weights and ``isolated`` only the weighted ones.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass

from formflight.wire.formation import renormalise_row
from formflight.wire.poly import PiecewisePolynomial

__all__ = ["NeighbourEvent", "NeighbourTable", "EVENT_KINDS"]

EVENT_KINDS = ("heard", "lost", "regained", "isolated", "rejoined", "distrusted")


@dataclass(frozen=True)
class NeighbourEvent:
    """A change in the neighbour table at fleet time ``t_ns``.

    ``neighbour`` is the robot concerned (None for ``isolated``/``rejoined``); ``weights`` the
    confidence row in force after the change.
    """

    t_ns: int
    kind: str
    neighbour: int | None
    weights: Mapping[int, float]


class NeighbourTable:
    """Last plan per neighbour, liveness by a failure timeout, and the renormalised confidence row.

    Args:
        own_id: this robot's id (ignored if it appears in ``nominal_row`` or sends a plan).
        nominal_row: ``{j: c_ij}``, the nominal confidence row over the robots this one hears.
        failure_timeout_s: a neighbour whose last plan is older than this is lost (weight 0).
        others: robots whose plans are kept too, with no weight (for the separation constraints).
    """

    def __init__(self, own_id: int, nominal_row: Mapping[int, float], failure_timeout_s: float,
                 others: Iterable[int] = ()) -> None:
        if not failure_timeout_s > 0.0:
            raise ValueError(f"failure_timeout_s must be positive, got {failure_timeout_s}")
        self.own_id = int(own_id)
        self.nominal_row = {int(j): float(c) for j, c in nominal_row.items() if int(j) != self.own_id}
        self.others = frozenset(int(j) for j in others) - {self.own_id}
        self.failure_timeout_s = float(failure_timeout_s)
        self._timeout_ns = int(round(failure_timeout_s * 1e9))
        self._plans: dict[int, PiecewisePolynomial] = {}
        self._heard_ns: dict[int, int] = {}
        self._alive: set[int] = set()
        self._ever_heard: set[int] = set()
        self._isolated = False
        self._weights: dict[int, float] = {}
        self._weights_row: Mapping[int, float] | None = None  # the nominal row _weights were computed from
        self._distrusted: dict[int, int] = {}  # neighbour -> the time it was distrusted at
        self._newly_distrusted: list[int] = []

    def on_plan(self, j: int, plan: PiecewisePolynomial, t_ns_received: int) -> bool:
        """Record neighbour ``j``'s plan received at ``t_ns_received``; False if ``j`` is not a neighbour.

        The plan replaces the one held: which plan is newest is decided before it gets here, by the
        sender's session and sequence (shell.guard.PlanGuard), never by its start time. A plan received
        after ``j`` was distrusted ends the distrust. Liveness changes show at the next :meth:`update`.
        """
        j = int(j)
        if j == self.own_id or (j not in self.nominal_row and j not in self.others):
            return False
        t = int(t_ns_received)
        self._heard_ns[j] = max(t, self._heard_ns.get(j, t))
        self._plans[j] = plan
        if j in self._distrusted and t > self._distrusted[j]:
            del self._distrusted[j]
        return True

    def distrust(self, j: int, t_ns: int) -> bool:
        """Neighbour ``j``'s plans were refused repeatedly (decided at ``t_ns``): weight 0 from the next
        :meth:`update` (event ``distrusted``) until a plan of it received after ``t_ns`` is taken. False
        if ``j`` is not a neighbour."""
        j = int(j)
        if j == self.own_id or (j not in self.nominal_row and j not in self.others):
            return False
        if j not in self._distrusted:
            self._newly_distrusted.append(j)
        self._distrusted[j] = int(t_ns)
        return True

    def update(self, t_ns: int) -> list[NeighbourEvent]:
        """Re-evaluate liveness at ``t_ns``; returns the events, in neighbour-id order then table events."""
        t_ns = int(t_ns)
        alive = {j for j, h in self._heard_ns.items() if t_ns - h <= self._timeout_ns and j not in self._distrusted}
        if alive == self._alive and not self._newly_distrusted and self.nominal_row is self._weights_row:
            return []  # nothing moved since the last update (its result is a fixed point): every tick but a few
        changes: list[tuple[str, int | None]] = []
        for j in sorted(alive - self._alive):
            changes.append(("heard" if j not in self._ever_heard else "regained", j))
        newly, self._newly_distrusted = set(self._newly_distrusted), []
        for j in sorted(self._alive - alive):
            changes.append(("distrusted" if j in newly else "lost", j))
        weighted = alive & set(self.nominal_row)
        if not weighted and self._ever_heard & set(self.nominal_row) and not self._isolated:
            changes.append(("isolated", None))
            self._isolated = True
        elif weighted and self._isolated:
            changes.append(("rejoined", None))
            self._isolated = False
        self._ever_heard |= alive
        self._alive = alive
        self._weights = renormalise_row(self.nominal_row, alive)
        self._weights_row = self.nominal_row
        return [NeighbourEvent(t_ns, kind, j, dict(self._weights)) for kind, j in changes]

    def set_row(self, nominal_row: Mapping[int, float]) -> None:
        """A new nominal row (a formation change blends it in flight); the weights follow at :meth:`update`.
        Robots that leave the row stay in ``others`` (their plans are still kept)."""
        row = {int(j): float(c) for j, c in nominal_row.items() if int(j) != self.own_id}
        self.others = self.others | (set(self.nominal_row) - set(row))
        self.nominal_row = row

    def quiet(self, t_ns: int, after_ns: int) -> list[int]:
        """The robots heard at least once whose last plan arrived more than ``after_ns`` before ``t_ns``."""
        return [j for j, h in self._heard_ns.items() if t_ns - h > after_ns]

    def heard(self) -> dict[int, tuple[PiecewisePolynomial, int]]:
        """``{j: (last plan, fleet ns it was last heard)}`` of every robot heard at least once, weighted or not."""
        return {j: (p, self._heard_ns[j]) for j, p in self._plans.items()}

    @property
    def weights(self) -> dict[int, float]:
        """The current renormalised row ``{j: c_ij}`` (silent neighbours 0); ``{}`` when none is alive."""
        return dict(self._weights)

    @property
    def alive(self) -> frozenset[int]:
        return frozenset(self._alive)

    @property
    def isolated(self) -> bool:
        """True when no weighted neighbour is alive (including before any has been heard)."""
        return not (self._alive & set(self.nominal_row))

    def ages(self, t_ns: int) -> dict[int, float]:
        """Seconds since the last plan from each neighbour arrived (only neighbours heard at least once)."""
        return {j: (int(t_ns) - h) * 1e-9 for j, h in sorted(self._heard_ns.items())}

    @property
    def plans(self) -> dict[int, PiecewisePolynomial]:
        """The last plan of each neighbour whose current weight is positive."""
        return {j: p for j, p in self._plans.items() if self._weights.get(j, 0.0) > 0.0}
