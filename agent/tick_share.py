"""The share of the fleet's ticks a realtime agent acts on, judged as the flight goes.

In realtime an agent acts on the newest state only, so an agent starved of CPU skips ticks: its robot is
controlled at less than the control rate and its plans go out late. The end of the run counts it
(``agent_end.ticks``, summary.json ``ticks_share``); :class:`TickShare` says it while it happens, once per
episode, so that whoever watches the fleet live (Foxglove, ``formflight up``'s log) sees which robot's
computer cannot keep up and since when: a ``ticks_missed`` event when a window of ticks falls below
:data:`STARVED_SHARE`, and ``ticks_regained`` with the episode's worst share when one is back above it.
"""

from __future__ import annotations

__all__ = ["STARVED_SHARE", "SHARE_WINDOW_TICKS", "TICKS_MISSED", "TICKS_REGAINED", "TickShare"]

# Below this share of a window's ticks the host is not carrying the agent (the launcher's verdict on the whole
# run uses the same figure).
STARVED_SHARE = 0.8
SHARE_WINDOW_TICKS = 100  # 1 s of fleet time at the paper's 100 Hz control
TICKS_MISSED, TICKS_REGAINED = "ticks_missed", "ticks_regained"  # the event kinds


class TickShare:
    """Ticks acted on per window of ``window_ticks`` consecutive fleet ticks, from the first one acted on.

    :meth:`note` takes the index of each tick acted on (ascending) and returns the ``(kind, details)``
    events that the windows it closed call for: ``ticks_missed`` as an episode of starved windows begins
    (``share`` of that window, ``from_tick``), ``ticks_regained`` as it ends (``worst_share``, ``windows``
    starved, ``from_tick``). A window without a single tick acted on is closed with share 0 by the next
    tick that is. The window still open when the run ends is not judged."""

    def __init__(self, window_ticks: int = SHARE_WINDOW_TICKS, starved: float = STARVED_SHARE) -> None:
        if window_ticks < 1 or not 0.0 < starved <= 1.0:
            raise ValueError(f"window_ticks {window_ticks} must be >= 1 and starved {starved} in (0, 1]")
        self.window, self.starved = int(window_ticks), float(starved)
        self._origin: int | None = None
        self._win = 0  # index of the open window
        self._acted = 0  # ticks acted on in it
        self._last = -1
        self._episode: list | None = None  # [from_tick, worst share, windows]
        self.windows = 0  # windows judged
        self.starved_windows = 0
        self.worst_share = 1.0

    def note(self, tick: int) -> list[tuple[str, dict]]:
        tick = int(tick)
        if tick <= self._last:
            raise ValueError(f"tick {tick} noted after tick {self._last}: ticks are acted on in order")
        self._last = tick
        if self._origin is None:
            self._origin = tick
        w = (tick - self._origin) // self.window
        out: list[tuple[str, dict]] = []
        while self._win < w:
            out += self._judge(self._origin + self._win * self.window, self._acted / self.window)
            self._acted = 0
            self._win += 1
        self._acted += 1
        return out

    def _judge(self, from_tick: int, share: float) -> list[tuple[str, dict]]:
        self.windows += 1
        if share < self.starved:
            self.starved_windows += 1
            self.worst_share = min(self.worst_share, share)
            if self._episode is None:
                self._episode = [from_tick, share, 1]
                return [(TICKS_MISSED, {"share": share, "from_tick": from_tick, "window_ticks": self.window})]
            ep = self._episode
            ep[1], ep[2] = min(ep[1], share), ep[2] + 1
            return []
        if self._episode is None:
            return []
        start, worst, n = self._episode
        self._episode = None
        return [(TICKS_REGAINED, {"worst_share": worst, "windows": n, "from_tick": start,
                                    "window_ticks": self.window})]

    def figures(self) -> dict[str, float | int]:
        """For the agent's end event: windows judged, starved windows, the worst window's share."""
        return {"share_windows": self.windows, "starved_windows": self.starved_windows,
                "worst_window_share": self.worst_share}
