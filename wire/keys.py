"""Key expressions of the fleet: ``formflight/<fleet>/<kind>[/<id>...]`` (DESIGN.md, wire contract)."""

from __future__ import annotations

import functools
from dataclasses import dataclass

__all__ = ["Keys", "ParsedKey", "parse_key", "ROOT"]

ROOT = "formflight"


@dataclass(frozen=True)
class ParsedKey:
    """A fleet key split into its parts: ``kind`` and the integer ids that follow it.

    ``rx/<j>/plan/<i>`` parses as kind ``"rx"``, ``receiver=j``, ``sender=i``; ``state/<i>`` as kind
    ``"state"``, ``sender=i``; ``event/<source>``, ``ack/<source>`` and ``alive/<source>`` keep
    ``source`` as text, and a source ``agent/<i>`` also gives ``sender=i``; ``recorded/<key>`` keeps the
    key it asks about (the part after the fleet prefix) as ``source``.
    """

    fleet: str
    kind: str
    sender: int | None = None
    receiver: int | None = None
    source: str | None = None


@dataclass(frozen=True)
class Keys:
    """Every key expression one fleet uses; one place, so no process spells a key by hand."""

    fleet: str

    @property
    def prefix(self) -> str:
        return f"{ROOT}/{self.fleet}"

    @property
    def all(self) -> str:
        return f"{self.prefix}/**"

    @property
    def clock(self) -> str:
        return f"{self.prefix}/clock"

    def state(self, i: int | str) -> str:
        return f"{self.prefix}/state/{i}"

    def truth(self, i: int | str) -> str:
        return f"{self.prefix}/truth/{i}"

    def cmd(self, i: int | str) -> str:
        return f"{self.prefix}/cmd/{i}"

    def plan(self, i: int | str) -> str:
        return f"{self.prefix}/plan/{i}"

    def done(self, i: int | str) -> str:
        """Lockstep: robot ``i`` has sent every plan of the radio slot stamped in the payload (a Clock),
        published after that slot's plan (Scenario.plan_slot_ns; docs/wire.md)."""
        return f"{self.prefix}/done/{i}"

    def rx_plan(self, receiver: int | str, sender: int | str) -> str:
        """A plan from ``sender`` as netem delivered it to ``receiver``."""
        return f"{self.prefix}/rx/{receiver}/plan/{sender}"

    def status(self, i: int | str) -> str:
        return f"{self.prefix}/status/{i}"

    def event(self, source: str) -> str:
        return f"{self.prefix}/event/{source}"

    def alive(self, name: str) -> str:
        return f"{self.prefix}/alive/{name}"

    def ack(self, name: str) -> str:
        """Lockstep acknowledgement of a tick by a participant other than an agent (e.g. netem)."""
        return f"{self.prefix}/ack/{name}"

    def recorded(self, key: str) -> str:
        """The recorder's queryable for ``key`` (a key of this fleet): asked ``recorded/<rest of key>``,
        it answers with a :class:`formflight.wire.messages.Recorded` — how many samples on ``key`` it
        has taken in (the shutdown handshake, docs/wire.md)."""
        head = self.prefix + "/"
        if not key.startswith(head):
            raise ValueError(f"key {key!r} is not under {head}")
        return f"{self.prefix}/recorded/{key[len(head):]}"

    @property
    def netem_config(self) -> str:
        return f"{self.prefix}/netem/config"

    @property
    def formation_change(self) -> str:
        """A run-time change of formation (the leader or an operator → every agent)."""
        return f"{self.prefix}/formation/change"


def _int_id(text: str, key: str) -> int:
    if not text.isdigit():
        raise ValueError(f"key {key!r}: robot id {text!r} is not a positive integer")
    return int(text)


@functools.lru_cache(maxsize=1024)
def parse_key(key: str) -> ParsedKey:
    """Split a fleet key; raises ValueError naming the key when it is not one of ours. (Cached: a
    process sees a few dozen keys, each thousands of times; a ParsedKey is immutable.)"""
    parts = str(key).split("/")
    if len(parts) < 3 or parts[0] != ROOT:
        raise ValueError(f"key {key!r} is not under {ROOT}/<fleet>/")
    fleet, kind, rest = parts[1], parts[2], parts[3:]
    if kind in ("state", "truth", "cmd", "plan", "done", "status") and len(rest) == 1:
        return ParsedKey(fleet, kind, sender=_int_id(rest[0], key))
    if kind == "rx" and len(rest) == 3 and rest[1] == "plan":
        return ParsedKey(fleet, kind, sender=_int_id(rest[2], key), receiver=_int_id(rest[0], key))
    if kind in ("event", "alive", "ack") and rest:
        sender = _int_id(rest[1], key) if len(rest) == 2 and rest[0] == "agent" else None
        return ParsedKey(fleet, kind, sender=sender, source="/".join(rest))
    if kind == "recorded" and rest:
        return ParsedKey(fleet, kind, source="/".join(rest))
    if kind == "clock" and not rest:
        return ParsedKey(fleet, kind)
    if kind == "netem" and rest == ["config"]:
        return ParsedKey(fleet, "netem/config")
    if kind == "formation" and rest == ["change"]:
        return ParsedKey(fleet, "formation/change")
    raise ValueError(f"key {key!r} has no meaning in the wire contract")
