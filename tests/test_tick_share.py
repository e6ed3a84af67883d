"""agent.tick_share: a realtime agent's share of the fleet's ticks, judged per second as it flies."""

import pytest

from formflight.agent.tick_share import SHARE_WINDOW_TICKS, STARVED_SHARE, TickShare
from formflight.wire.scenario import load_scenario


def _feed(share: TickShare, ticks) -> list[tuple[str, dict]]:
    out = []
    for k in ticks:
        out += share.note(k)
    return out


def test_the_windows_are_a_second_of_the_fleets_control_ticks():
    s = load_scenario("formation")
    assert SHARE_WINDOW_TICKS * s.tick_ns == 1_000_000_000 and STARVED_SHARE == 0.8


def test_an_agent_on_every_tick_says_nothing():
    share = TickShare()
    assert _feed(share, range(3, 3 + 750)) == []  # from its first tick, as the 7.5 s realtime test flies
    assert share.figures() == {"share_windows": 7, "starved_windows": 0, "worst_window_share": 1.0}


def test_a_starved_episode_is_said_once_at_its_start_and_once_at_its_end():
    share = TickShare()
    ticks = list(range(0, 200))  # two full seconds
    ticks += list(range(200, 400, 2))  # two seconds on every other tick
    ticks += list(range(400, 500, 4))[:1] + list(range(500, 800))  # a second with one tick, then full again
    ev = _feed(share, ticks)
    assert ev == [("ticks_missed", {"share": 0.5, "from_tick": 200, "window_ticks": 100}),
                  ("ticks_regained", {"worst_share": 0.01, "windows": 3, "from_tick": 200, "window_ticks": 100})]
    assert share.figures() == {"share_windows": 7, "starved_windows": 3, "worst_window_share": 0.01}


def test_windows_with_no_tick_at_all_are_closed_at_share_zero():
    share = TickShare()
    ev = _feed(share, [*range(0, 100), 350, *range(351, 501)])  # nothing from 100 to 349: 2.5 s frozen
    assert ev[0] == ("ticks_missed", {"share": 0.0, "from_tick": 100, "window_ticks": 100})
    # 100-199 and 200-299 empty, 300-399 holds 350-399 (0.5): one episode; 400-499 full ends it (judged at 500)
    assert ev[1] == ("ticks_regained", {"worst_share": 0.0, "windows": 3, "from_tick": 100, "window_ticks": 100})
    assert share.figures()["starved_windows"] == 3


def test_the_bound_is_strict_and_ticks_must_ascend():
    share = TickShare()
    # 80 of 100 is not starved; 79 is
    ev = _feed(share, [*range(0, 80), *range(100, 179), 200])
    assert ev == [("ticks_missed", {"share": 0.79, "from_tick": 100, "window_ticks": 100})]
    with pytest.raises(ValueError, match="tick 200 noted after tick 200"):
        share.note(200)
    with pytest.raises(ValueError, match="window_ticks 0"):
        TickShare(window_ticks=0)
