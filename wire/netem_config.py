"""The network's configuration — the scenario's ``[netem]`` table and the run-time ``netem/config``
message — as typed, validated dataclasses (docs/netem.md documents every key). Built with the same
builder as the rest of the scenario (:mod:`formflight.wire.config`), so a refusal names the key's path
(``netem.link[0].dst``); the link model that uses it is :class:`formflight.netem.link.LinkModel`.

TOML layout::

    [netem]                      # the default link: LinkParams keys and/or preset = "zigbee" | "ideal"
    [[netem.link]]               # src, dst, then preset / LinkParams keys over the default link
    [[netem.outage]]             # robot, start_s, end_s (inf or omitted-as-null = forever), direction
    [[netem.partition]]          # groups = [[ids...], ...], start_s, end_s
    neighbours = {"<i>" = [j, ...]}   # who hears robot i (omitted: all-to-all)
    [netem.vehicle.cmd]          # agent -> vehicle command link (LinkParams keys over an ideal link)
    [netem.vehicle.state]        # mocap -> agent state link

Keys given beside ``preset`` override it; order: base, preset, keys given.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import asdict, dataclass, field, fields
from typing import Any

from formflight.wire.config import UNBOUNDED, ScenarioError, build, convert, one_of

__all__ = [
    "JITTER_DISTS",
    "LINKS_BY_PRESET",
    "DIRECTIONS",
    "PRESETS",
    "VEHICLE_LINKS",
    "LAB_VEHICLE_LINKS",
    "LinkParams",
    "Outage",
    "Partition",
    "NetemConfig",
    "config_from_mapping",
    "link_params_from_mapping",
    "vehicle_links_from_mapping",
]

JITTER_DISTS = ("uniform", "normal", "exponential")
DIRECTIONS = ("tx", "both")
VEHICLE_LINKS = ("cmd", "state")
_STRUCT_KEYS = ("link", "outage", "partition", "neighbours", "vehicle")

# Whether each preset emulates them by default (world.vehicle_links left out).
LINKS_BY_PRESET = {"ideal": False, "lab": True}

# Each preset names only what it sets; scenario keys given beside `preset` override it.
PRESETS: dict[str, dict[str, Any]] = {
    # AscTec Hummingbird's ZigBee link of the paper (Sect. 5.1): 57.6 kbps. Latency and jitter are
    # typical of a serial XBee hop, not measured in the paper.
    "zigbee": dict(bandwidth_bps=57_600.0, delay_ms=5.0, jitter_ms=5.0, jitter_dist="uniform", queue_limit=16),
    "ideal": dict(success_prob=1.0, delay_ms=0.0, jitter_ms=0.0, bandwidth_bps=None),
}

# The lab's vehicle links (LinkParams keys), in force when world.vehicle_links is on (the "lab" preset's
# default) and the scenario has no [netem.vehicle]. Command: the ZigBee radio at 100 Hz — 5 ms + U[0, 5] ms
# of XBee latency (the "zigbee" preset) plus the 2.8 ms airtime of the Hummingbird's ~20-byte command
# packet at 57.6 kbps, 2 % loss. Our msgpack command is 129 B (18 ms of airtime at 57.6 kbps, more than
# the 10 ms period), so the airtime of the real packet is folded into the delay instead of limiting the
# bandwidth. State: the VICON → ROS → MATLAB hop after world.mocap_latency_ms, 10 ms + U[0, 5] ms, no loss.
LAB_VEHICLE_LINKS: dict[str, dict[str, Any]] = {
    "cmd": dict(success_prob=0.98, delay_ms=7.8, jitter_ms=5.0, jitter_dist="uniform"),
    "state": dict(success_prob=1.0, delay_ms=10.0, jitter_ms=5.0, jitter_dist="uniform"),
}


@dataclass(frozen=True)
class LinkParams:
    """Delivery parameters of one directed link (paper Sect. 5.3: ρ is ``success_prob``).

    Attributes:
        success_prob: ρ, probability a message reaches this destination, in [0, 1].
        delay_ms: fixed one-way latency added after the message leaves the radio (ms, ≥ 0).
        jitter_ms: size of the random extra latency (ms, ≥ 0); its meaning depends on ``jitter_dist``:
            ``"uniform"`` adds U[0, jitter_ms]; ``"normal"`` adds N(0, jitter_ms²) truncated so that
            delay + jitter ≥ 0 (true truncation by inverse CDF, so the mean rises a little when
            jitter is not small against delay); ``"exponential"`` adds Exp with mean jitter_ms.
        bandwidth_bps: sender radio rate (bit/s); ``None`` (or inf) = unlimited (no airtime, no queue).
        queue_limit: messages the sender radio holds, the one on the air included (≥ 1).
        keep_order: never deliver out of send order on this link.
        overhead_bytes: framing bytes added to each message's airtime (≥ 0).
    """

    success_prob: float = 1.0
    delay_ms: float = 0.0
    jitter_ms: float = 0.0
    jitter_dist: str = "uniform"
    bandwidth_bps: float | None = field(default=None, metadata=UNBOUNDED)
    queue_limit: int = 16
    keep_order: bool = True
    overhead_bytes: int = 0

    def __post_init__(self) -> None:
        if self.bandwidth_bps is not None and self.bandwidth_bps == math.inf:
            object.__setattr__(self, "bandwidth_bps", None)
        self._check("LinkParams")

    def _check(self, p: str) -> None:
        for name in ("success_prob", "delay_ms", "jitter_ms"):
            v = getattr(self, name)
            if not _is_real(v) or not math.isfinite(v):
                raise ScenarioError(f"{p}.{name}: must be a finite number, got {v!r}")
        if not 0.0 <= self.success_prob <= 1.0:
            raise ScenarioError(f"{p}.success_prob: must be in [0, 1], got {self.success_prob!r}")
        for name in ("delay_ms", "jitter_ms"):
            if getattr(self, name) < 0.0:
                raise ScenarioError(f"{p}.{name}: must be >= 0, got {getattr(self, name)!r}")
        one_of(f"{p}.jitter_dist", self.jitter_dist, JITTER_DISTS)
        bw = self.bandwidth_bps
        if bw is not None and (not _is_real(bw) or math.isnan(bw) or bw <= 0.0):
            raise ScenarioError(f"{p}.bandwidth_bps: must be > 0 or inf (unlimited), got {bw!r}")
        if not _is_int(self.queue_limit) or self.queue_limit < 1:
            raise ScenarioError(f"{p}.queue_limit: must be an integer >= 1, got {self.queue_limit!r}")
        if not isinstance(self.keep_order, bool):
            raise ScenarioError(f"{p}.keep_order: must be true or false, got {self.keep_order!r}")
        if not _is_int(self.overhead_bytes) or self.overhead_bytes < 0:
            raise ScenarioError(f"{p}.overhead_bytes: must be an integer >= 0, got {self.overhead_bytes!r}")

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready mapping of the scenario keys (``bandwidth_bps`` None = unlimited)."""
        return asdict(self)


_PARAM_KEYS = tuple(f.name for f in fields(LinkParams))


@dataclass(frozen=True)
class Outage:
    """Robot ``robot`` is off the network during ``[start_s, end_s)`` (fleet time, s; end may be ∞).

    ``direction="tx"``: nothing it sends during the window is delivered (checked at send time).
    ``direction="both"``: additionally nothing is delivered to it during the window (checked at
    the delivery time).
    """

    robot: int
    start_s: float
    end_s: float | None = field(metadata=UNBOUNDED)  # None (a JSON null) = forever
    direction: str = "tx"

    def __post_init__(self) -> None:
        if self.end_s is None:
            object.__setattr__(self, "end_s", math.inf)
        self._check("Outage")

    def _check(self, p: str) -> None:
        if not _is_int(self.robot) or self.robot < 0:
            raise ScenarioError(f"{p}.robot: must be a robot id (integer >= 0), got {self.robot!r}")
        _check_window(p, self.start_s, self.end_s)
        one_of(f"{p}.direction", self.direction, DIRECTIONS)

    def to_dict(self) -> dict[str, Any]:
        return dict(robot=int(self.robot), start_s=float(self.start_s),
                    end_s=None if math.isinf(self.end_s) else float(self.end_s), direction=self.direction)


@dataclass(frozen=True)
class Partition:
    """During ``[start_s, end_s)`` robots in different ``groups`` cannot hear each other.

    Robots listed in no group together form one more, implicit group ("the rest"), so a single
    group ``((2, 3),)`` cuts robots 2 and 3 off from everyone else. Checked at send and delivery time.
    """

    groups: tuple[tuple[int, ...], ...]
    start_s: float
    end_s: float | None = field(metadata=UNBOUNDED)

    def __post_init__(self) -> None:
        object.__setattr__(self, "groups", tuple(tuple(g) for g in self.groups))
        if self.end_s is None:
            object.__setattr__(self, "end_s", math.inf)
        self._check("Partition")

    def _check(self, p: str) -> None:
        if not self.groups:
            raise ScenarioError(f"{p}.groups: must hold at least one group")
        seen: set[int] = set()
        for k, g in enumerate(self.groups):
            if not g:
                raise ScenarioError(f"{p}.groups[{k}]: must not be empty")
            for r in g:
                if not _is_int(r) or r < 0:
                    raise ScenarioError(f"{p}.groups[{k}]: holds {r!r}, not a robot id (integer >= 0)")
                if r in seen:
                    raise ScenarioError(f"{p}.groups[{k}]: repeats robot {r}, already in another group")
                seen.add(int(r))
        _check_window(p, self.start_s, self.end_s)

    def to_dict(self) -> dict[str, Any]:
        return dict(groups=[list(g) for g in self.groups], start_s=float(self.start_s),
                    end_s=None if math.isinf(self.end_s) else float(self.end_s))


@dataclass(frozen=True)
class NetemConfig:
    """The whole network: default link params, per-directed-link overrides, schedules, topology.

    ``neighbours[i]`` is the tuple of robots that i's messages go to; ``None`` = all-to-all. A robot
    missing from a given ``neighbours`` sends to nobody. ``vehicle`` holds the optional vehicle links
    (``cmd``, ``state``) the world applies (docs/netem.md).
    """

    default: LinkParams = field(default_factory=LinkParams)
    links: dict[tuple[int, int], LinkParams] = field(default_factory=dict)
    outages: tuple[Outage, ...] = ()
    partitions: tuple[Partition, ...] = ()
    neighbours: dict[int, tuple[int, ...]] | None = None
    vehicle: dict[str, LinkParams] = field(default_factory=dict)

    def __post_init__(self) -> None:
        object.__setattr__(self, "links", dict(self.links))
        object.__setattr__(self, "outages", tuple(self.outages))
        object.__setattr__(self, "partitions", tuple(self.partitions))
        object.__setattr__(self, "vehicle", dict(self.vehicle))
        if self.neighbours is not None:
            object.__setattr__(self, "neighbours",
                               {int(k): tuple(int(j) for j in v) for k, v in self.neighbours.items()})

    def params(self, src: int, dst: int) -> LinkParams:
        """The params of directed link src → dst (its override, else the default)."""
        return self.links.get((src, dst), self.default)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready mapping in the scenario's ``[netem]`` layout; ``config_from_mapping`` inverts it."""
        d: dict[str, Any] = self.default.to_dict()
        d["link"] = [dict(src=s, dst=t, **p.to_dict()) for (s, t), p in sorted(self.links.items())]
        d["outage"] = [o.to_dict() for o in self.outages]
        d["partition"] = [p.to_dict() for p in self.partitions]
        if self.neighbours is not None:
            d["neighbours"] = {str(k): list(v) for k, v in sorted(self.neighbours.items())}
        if self.vehicle:
            d["vehicle"] = {k: p.to_dict() for k, p in sorted(self.vehicle.items())}
        return d


# --------------------------------------------------------------------------------------- parsing


def _is_real(x: Any) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool)


def _is_int(x: Any) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def _check_window(p: str, start_s: float, end_s: float) -> None:
    if not _is_real(start_s) or not math.isfinite(start_s):
        raise ScenarioError(f"{p}.start_s: must be a finite number, got {start_s!r}")
    if not _is_real(end_s) or math.isnan(end_s):
        raise ScenarioError(f"{p}.end_s: must be a number (inf = forever), got {end_s!r}")
    if not end_s > start_s:
        raise ScenarioError(f"{p}.end_s: must be > start_s ({end_s!r} <= {start_s!r})")


def _table(d: Any, path: str) -> Mapping[str, Any]:
    if not isinstance(d, Mapping):
        raise ScenarioError(f"{path}: must be a table, got {type(d).__name__}")
    return d


def link_params_from_mapping(d: Mapping[str, Any], path: str = "netem", base: LinkParams | None = None,
                             extra_keys: Iterable[str] = ()) -> LinkParams:
    """LinkParams from ``d``'s LinkParams keys and optional ``preset``, over ``base`` (default LinkParams()).

    Keys in ``extra_keys`` are the caller's; any other unknown key is refused naming ``path.key``.
    """
    d = _table(d, path)
    vals = asdict(base if base is not None else LinkParams())
    if "preset" in d:
        one_of(f"{path}.preset", d["preset"], tuple(PRESETS))
        vals.update(PRESETS[d["preset"]])
    skip = {"preset", *extra_keys}
    vals.update({k: v for k, v in d.items() if k not in skip})
    return build(LinkParams, vals, path)


def vehicle_links_from_mapping(d: Mapping[str, Any], path: str = "netem") -> dict[str, LinkParams]:
    """The optional vehicle links of ``[netem.vehicle]``: ``cmd`` (agent → vehicle, the paper's ZigBee
    command link) and ``state`` (mocap → agent). Each is a table of LinkParams keys over an ideal
    link; an absent link is not impaired (the default). Bandwidth and queue are per robot's link."""
    v = d.get("vehicle")
    if v is None:
        return {}
    v = _table(v, f"{path}.vehicle")
    for k in v:
        if k not in VEHICLE_LINKS:
            raise ScenarioError(f"{path}.vehicle.{k}: unknown key (known: {', '.join(VEHICLE_LINKS)})")
    return {k: link_params_from_mapping(item, f"{path}.vehicle.{k}") for k, item in v.items()}


def _table_list(d: Mapping[str, Any], key: str, path: str) -> list[Mapping[str, Any]]:
    v = d.get(key, [])
    if isinstance(v, Mapping):  # a single inline table
        v = [v]
    if not isinstance(v, list | tuple):
        raise ScenarioError(f"{path}.{key}: must be an array of tables, got {v!r}")
    return [_table(item, f"{path}.{key}[{k}]") for k, item in enumerate(v)]


def _robot(v: int, where: str, ids: set[int] | None) -> int:
    if ids is not None and v not in ids:
        raise ScenarioError(f"{where}: names robot {v}, not one of {sorted(ids)}")
    return v


@dataclass(frozen=True)
class _LinkEnds:
    src: int
    dst: int


def config_from_mapping(d: Mapping[str, Any], robot_ids: Iterable[int] | None = None,
                        path: str = "netem") -> NetemConfig:
    """NetemConfig from the scenario's ``[netem]`` table (layout in the module docstring); refuses bad
    input naming the key path. With ``robot_ids`` every robot named is checked against it."""
    d = _table(d, path)
    ids = None if robot_ids is None else {int(r) for r in robot_ids}
    default = link_params_from_mapping(d, path, extra_keys=_STRUCT_KEYS)
    vehicle = vehicle_links_from_mapping(d, path)

    links: dict[tuple[int, int], LinkParams] = {}
    for k, item in enumerate(_table_list(d, "link", path)):
        where = f"{path}.link[{k}]"
        ends = build(_LinkEnds, {e: item[e] for e in ("src", "dst") if e in item}, where)
        s, t = _robot(ends.src, f"{where}.src", ids), _robot(ends.dst, f"{where}.dst", ids)
        if s == t:
            raise ScenarioError(f"{where}.dst: must differ from src ({s})")
        if (s, t) in links:
            raise ScenarioError(f"{where}: repeats the link {s} -> {t}")
        links[(s, t)] = link_params_from_mapping(item, where, base=default, extra_keys=("src", "dst"))

    outages = []
    for k, item in enumerate(_table_list(d, "outage", path)):
        o = build(Outage, item, f"{path}.outage[{k}]")
        _robot(o.robot, f"{path}.outage[{k}].robot", ids)
        outages.append(o)

    partitions = []
    for k, item in enumerate(_table_list(d, "partition", path)):
        p = build(Partition, item, f"{path}.partition[{k}]")
        for g in p.groups:
            for r in g:
                _robot(r, f"{path}.partition[{k}].groups", ids)
        partitions.append(p)

    neighbours = None
    if "neighbours" in d:
        nb = convert(f"{path}.neighbours", Mapping[str, tuple[int, ...]], d["neighbours"])
        neighbours = {}
        for key, js in nb.items():
            where = f"{path}.neighbours.{key}"
            if not key.isdigit():
                raise ScenarioError(f"{where}: key must be a robot id")
            i = _robot(int(key), where, ids)
            neighbours[i] = tuple(_robot(j, f"{where}[{n}]", ids) for n, j in enumerate(js))
            if i in neighbours[i]:
                raise ScenarioError(f"{where}: lists robot {i} itself")

    return NetemConfig(default=default, links=links, outages=tuple(outages), partitions=tuple(partitions),
                       neighbours=neighbours, vehicle=vehicle)
