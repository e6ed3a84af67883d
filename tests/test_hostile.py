"""Hostile input through the real processes (issue 14): one lockstep formation fleet (with netem) while a
hostile publisher on the same machine (tests/hostile.py) fires every case of the issue's probe list at
scheduled fleet times, floods eight keys with garbage, and sends a hypothesis-generated corpus on every
key. Everything is asserted from what the system produced: the MCAP truth (nothing falls, the shape
holds), the processes' own final events (every bad message counted, no real one refused), the
hostile's report (fleet time kept moving during the flood), /proc (the recorder's memory).

Also here: the pure acceptance path fed hypothesis messages without any process (never raises, only
refuses), SIGTERM to the launcher, a full disk (a 12 MB tmpfs), and failsafe-and-continue in realtime
(a seeded chaos kill).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from formflight.shell.guard import PlanGuard, PlanLimits
from formflight.shell.lockstep import CommandGate, FleetClock, StateGate
from formflight.tools.mcaplog import channel_counts
from formflight.tools.metrics import formation_shape, min_pair_distances, pair_shape_error
from formflight.tools.rundata import load_run
from formflight.wire.keys import parse_key
from formflight.wire.messages import MESSAGE_TYPES, WireError, precheck
from formflight.wire.scenario import load_scenario
from tests.conftest import SCENARIOS, wait_for_file
from tests.test_launcher import _children_of, _cmdline
from tests.test_netns import _wait_line

_NS = 1_000_000_000
# The garbage flood of the suite: messages per second over eight keys (a quarter of the fleet's own
# lockstep traffic); formflight bench --only flood measures the curve up to flat out (docs/security.md).
FLOOD_RATE = 2000
FORMATION = SCENARIOS / "formation.toml"
# The hover after the track 1 -> 4 s (the run 27 -> 30 s): on a host that flies this fleet at RTF 2-3 in lockstep
# the hostile's last phase, bounded in fleet time (tests/hostile.py), ends by ~26 s; its shape window is unchanged.
HOSTILE_SETS = ("netem.success_prob=1.0", "schedule.hover_s=4.0")

# -------------------------------------------------------------------------------- the corpus
_FIELDS = ["id", "seq", "t_ns", "tick", "epoch_ns", "mode", "thrust", "q_d", "w_d", "f", "p", "v", "q", "w",
           "role", "t0_ns", "durations", "coeffs", "session", "kind", "source", "details", "weights", "measured_ns"]
_VALUES = st.one_of(st.integers(-2**63, 2**64 - 1), st.floats(), st.text(max_size=8), st.binary(max_size=16),
                    st.lists(st.floats(), max_size=6), st.lists(st.lists(st.floats(width=32), max_size=4), max_size=3),
                    st.none(), st.booleans(), st.sampled_from(["off", "attitude", "rotor", "leader", "follower"]))
_KEYS = ["clock", "state/1", "state/2", "state/3", "state/4", "cmd/1", "cmd/2", "cmd/3", "cmd/4", "plan/1", "plan/2",
         "plan/3", "plan/4", "rx/2/plan/1", "rx/3/plan/1", "rx/4/plan/3", "rx/1/plan/2", "ack/netem", "ack/agent/1",
         "ack/agent/2", "done/1", "done/3", "netem/config", "status/2", "truth/1", "event/x", "event/world"]


def _shaped(suffix: str):
    """Maps shaped like the key's message with adversarial values (most decode; cores must refuse them)."""
    kind = parse_key(f"formflight/f/{suffix}").kind
    i = parse_key(f"formflight/f/{suffix}").sender or 1
    t = st.one_of(st.integers(0, 2**63), st.sampled_from([0, 10**7, 6 * _NS, 2**62]))
    vec = lambda n: st.lists(st.floats(-1e3, 1e3), min_size=n, max_size=n)  # noqa: E731
    if kind in ("state", "truth"):
        return st.fixed_dictionaries({"id": st.just(i), "t_ns": t, "p": vec(3), "v": vec(3), "q": st.just([1, 0, 0, 0]),
                                      "w": vec(3), "f": vec(4)})
    if kind == "cmd":
        return st.fixed_dictionaries({"id": st.just(i), "seq": st.integers(0, 2**63), "t_ns": t,
                                      "mode": st.sampled_from(["off", "attitude", "rotor"]), "thrust": st.floats(0, 50),
                                      "q_d": st.just([1, 0, 0, 0]), "w_d": vec(3), "f": vec(4),
                                      "session": st.integers(0, 2**64 - 1)})
    if kind in ("plan", "rx"):
        m = st.integers(1, 4)
        return m.flatmap(lambda n: st.fixed_dictionaries({
            "id": st.just(i), "seq": st.integers(0, 2**63), "t_ns": t, "role": st.sampled_from(["leader", "follower"]),
            "t0_ns": t, "durations": st.lists(st.floats(1e-3, 100.0), min_size=n, max_size=n),
            "coeffs": st.lists(st.lists(st.lists(st.floats(-100, 100, width=32), min_size=8, max_size=8), min_size=4,
                                        max_size=4), min_size=n, max_size=n),
            "session": st.integers(0, 2**64 - 1)}))
    if kind in ("clock", "ack", "done"):
        return st.fixed_dictionaries({"t_ns": t, "tick": st.integers(0, 2**62), "epoch_ns": st.integers(0, 2**63)})
    return st.dictionaries(st.sampled_from(_FIELDS), _VALUES, max_size=8)


def _message():
    return st.sampled_from(_KEYS).flatmap(lambda k: st.tuples(st.just(k), st.one_of(
        st.binary(max_size=300),
        st.dictionaries(st.sampled_from(_FIELDS), _VALUES, max_size=10).map(lambda d: msgpack.packb(d)),
        _shaped(k).map(lambda d: msgpack.packb(d, use_single_float=k.startswith(("plan", "rx")))))))


def make_corpus(n: int) -> list[tuple[str, bytes]]:
    """``n`` deterministic hypothesis examples of (key suffix, payload)."""
    out: list[tuple[str, bytes]] = []

    @settings(max_examples=n, derandomize=True, database=None, deadline=None,
              suppress_health_check=list(HealthCheck))
    @given(_message())
    def collect(item):
        out.append(item)

    collect()
    return out[:n]


def malformed(suffix: str, payload: bytes) -> bool:
    """Whether every receiver refuses this payload whatever its state: too big, not a map, or not a
    valid message of its key (netem/config: not a valid change)."""
    pk = parse_key(f"formflight/f/{suffix}")
    if precheck(pk.kind, payload) is not None:
        return True
    if pk.kind == "netem/config":
        from formflight.netem.process import parse_config_change

        scen = load_scenario(FORMATION, list(HOSTILE_SETS))
        try:
            parse_config_change(msgpack.unpackb(payload, strict_map_key=False), scen.netem_config, scen.robot_ids)
        except Exception:
            return True
        return False
    cls = MESSAGE_TYPES.get(pk.kind)
    try:
        cls.from_bytes(payload, expect_id=pk.sender)
    except WireError:
        return True
    return False


# -------------------------------------------------------------------------------- pure: no process
@settings(max_examples=200, deadline=None, suppress_health_check=list(HealthCheck))
@given(_message())
def test_generated_messages_never_escape_the_acceptance_path(item):
    """Every generated message on every key, through the same decode and cores the shells use: a
    verdict or a WireError, nothing else, and nothing taken that breaks the fleet's rules."""
    suffix, payload = item
    pk = parse_key(f"formflight/f/{suffix}")
    if precheck(pk.kind, payload) is not None or pk.kind == "netem/config" or pk.kind not in MESSAGE_TYPES:
        return
    try:
        msg = MESSAGE_TYPES[pk.kind].from_bytes(payload, expect_id=pk.sender)
    except WireError:
        return
    tick = 10_000_000
    if pk.kind in ("clock", "ack"):
        c = FleetClock(tick, 30 * _NS, lockstep=True)
        assert c.offer(0, 0, 0, 0)
        v = c.offer(msg.t_ns, msg.tick, msg.epoch_ns, 1000)
        assert not v or msg.t_ns == tick  # only the very next tick is believed
    elif pk.kind == "state":
        g = StateGate(tick, lockstep=True)
        v = g.offer(msg.t_ns, msg, clock_ns=5 * tick)
        assert not v or (msg.t_ns <= 5 * tick and msg.t_ns % tick == 0)
    elif pk.kind == "cmd":
        g = CommandGate(tick, lockstep=True, window_ns=250_000_000, takeover_ns=250_000_000)
        assert g.offer(msg.id, 77, 1, 0, "off", 0, True)
        v = g.offer(msg.id, msg.session, msg.seq, msg.t_ns, msg.mode, tick, on_ground=False)
        assert not v or (msg.session == 77 and msg.seq == 2 and msg.t_ns == tick and msg.mode != "off")
    elif pk.kind in ("plan", "rx"):
        v, _ = PlanGuard(PlanLimits(max_span_s=30.0), tick, _NS).offer(msg, 6 * _NS)
        if v:  # taken only within the envelope and the window
            assert np.sum(msg.durations) <= 30.0 and msg.t0_ns <= 6.5 * _NS and msg.t_ns <= 6.1 * _NS


# -------------------------------------------------------------------------------- helpers
def _rss_mb(pid: int) -> float:
    try:
        for line in open(f"/proc/{pid}/status"):
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return 0.0


class _RssWatch(threading.Thread):
    """The largest resident set of the launcher's recorder child, sampled every 50 ms."""

    def __init__(self, launcher_pid: int) -> None:
        super().__init__(daemon=True)
        self.launcher_pid, self.peak_mb, self.samples = launcher_pid, 0.0, 0
        self.done = threading.Event()

    def run(self) -> None:
        pid = None
        while not self.done.wait(0.05):
            if pid is None:
                pid = next((k for k in _children_of(self.launcher_pid) if "formflight.tools.record" in _cmdline(k)),
                           None)
                continue
            rss = _rss_mb(pid)
            if rss:
                self.samples += 1
                self.peak_mb = max(self.peak_mb, rss)


def _up(children, tmp_path: Path, name: str, sets=(), extra=()) -> tuple[subprocess.Popen, Path, Path]:
    out = tmp_path / name
    args = ["-m", "formflight", "up", str(FORMATION), "--out", str(out), "--no-progress", *extra]
    for s in sets:
        args += ["--set", s]
    log = tmp_path / f"{name}.log"
    return children.start(args, log=log), out, log


def _flight_ok(run, scen, t_from_s: float, t_to_s: float, skip: tuple[int, ...] = ()) -> dict[str, float]:
    """Nothing falls (every vehicle above 0.5 m over the window) and the shape's RMS per pair (m)."""
    t0, t1 = int(t_from_s * _NS), int(t_to_s * _NS)
    for i in scen.robot_ids:
        if i in skip:
            continue
        t = run.truth_t[i]
        m = (t >= t0) & (t <= t1)
        assert run.truth_p[i][m, 2].min() > 0.5, f"robot {i} fell to {run.truth_p[i][m, 2].min():.2f} m"
    rms = {}
    ids = [i for i in scen.robot_ids if i not in skip]
    for a in range(len(ids)):
        for b in range(a + 1, len(ids)):
            _, e, _ = pair_shape_error(run, formation_shape(scen), ids[a], ids[b], t0, t1)
            rms[f"{ids[a]}-{ids[b]}"] = float(np.sqrt(np.mean(e**2)))
    return rms


def _final(run, kind: str, source: str) -> dict:
    ev = [e for e in run.events if e["kind"] == kind and e["source"] == source]
    assert ev, f"no {kind} from {source}"
    return ev[-1]["details"]


# -------------------------------------------------------------------------------- the hostile run
# Who validates which key (formation with netem, lockstep): the process and where it reports its count.
def _receivers(suffix: str) -> list[str]:
    pk = parse_key(f"formflight/f/{suffix}")
    k = pk.kind
    if k == "clock":  # in lockstep a robot with a vehicle reads fleet time from its own state (docs/wire.md)
        return ["netem"]
    if k == "state":
        return [f"agent/{pk.sender}"]
    if k == "cmd" or (k == "ack" and pk.source.startswith("agent/")):
        # Traffic follows the graph (issue 11): the world takes its vehicles' cmd/<j> and its virtual
        # leaders' ack/agent/<j> by name.
        scen = load_scenario(FORMATION, list(HOSTILE_SETS))
        j = pk.sender if k == "cmd" else int(pk.source.split("/", 1)[1])
        r = next((r for r in scen.robot if r.id == j), None)
        return [] if r is None or r.has_vehicle != (k == "cmd") else ["world"]
    if k == "done":  # the slots' done markers of the robots somebody hears: netem's (the agents hear via netem)
        scen = load_scenario(FORMATION, list(HOSTILE_SETS))
        return ["netem"] if pk.sender in {i for js in scen.listening().values() for i in js} else []
    if k == "plan" or k == "netem/config":
        return ["netem"]
    if k == "rx":  # the leader listens to no plan
        return [f"agent/{pk.receiver}"] if pk.receiver != 1 else []
    if k == "ack":
        return ["agent/2", "agent/3", "agent/4"]
    return []


# What each case sends is refused by every receiver of its keys, whatever the fleet's state.
ALWAYS_REFUSED = {"cmd_seq_2e62_off", "cmd_junk_1e6", "plan_moved_5m", "plan_50mps", "plan_t0_2e62",
                  "plan_100k_segments", "state_t0", "clock_2e63", "clock_ahead_4_9s", "ack_far", "netem_config_burst",
                  "distrust_burst", "plan_claims_other_id", "flood"}


@pytest.mark.timeout(300)
def test_a_hostile_publisher_does_not_take_the_fleet_down(children, tmp_path):
    corpus = make_corpus(300)
    (tmp_path / "corpus.msgpack").write_bytes(msgpack.packb([list(c) for c in corpus]))
    launcher, out, log = _up(children, tmp_path, "hostile", HOSTILE_SETS)
    endpoint = wait_for_file(out / "endpoint", 60, launcher)
    hlog = tmp_path / "hostile-publisher.log"
    hostile = children.start(["-m", "tests.hostile", "--connect", endpoint, "--fleet", "formation", "--report",
                              str(tmp_path / "report.json"), "--corpus", str(tmp_path / "corpus.msgpack"),
                              "--flood-s", "3", "--flood-rate", str(FLOOD_RATE)], log=hlog)
    rss = _RssWatch(launcher.pid)
    rss.start()
    _wait_line(hlog, "hostile ready", 60, hostile)
    rc = launcher.wait(timeout=240)
    rss.done.set()
    assert hostile.wait(timeout=60) == 0, hlog.read_text()[-3000:]
    text = log.read_text()
    assert rc == 0, text[-6000:]
    rep = json.loads((tmp_path / "report.json").read_text())
    summ = json.loads((out / "summary.json").read_text())
    scen = load_scenario(FORMATION, list(HOSTILE_SETS))
    run = load_run(out)

    # --- the flight, from the truth: nothing falls, no contact, the shape holds as in a clean flight. Measured
    # 0.12-0.15 cm RMS per pair (stop 20, twice), the clean default flight's figures to the hundredth; 2x, since
    # which forged markers are taken depends on timing (was 3 cm: it could not have caught the attack mattering).
    rms = _flight_ok(run, scen, scen.leader.start_s + 2.0, scen.track_end_s)
    print("hostile run: shape RMS (cm)", {k: round(v * 100, 2) for k, v in rms.items()}, file=sys.stderr)
    assert max(rms.values()) < 0.003, rms
    assert summ["complete"] is True and not summ["collisions"], summ.get("reason")
    contacts = [e for e in run.events if e["kind"] == "ground_contact"
                and scen.leader.start_s * _NS <= e["t_ns"] <= scen.track_end_s * _NS]
    assert not contacts, contacts

    # --- forged lockstep markers within the tolerance (docs/security.md): taken, as no check can tell them from real
    # ones, and the flight above did not mind. netem is the one that takes done/<i> here (followers wait for its ack).
    forged = rep["cases"]["markers_plausible"]
    netem_rej = _final(run, "netem_end", "netem")["rejected"]
    ahead = sum(netem_rej.get(f"formflight/formation/done/{j}", 0) for j in scen.robot_ids) - 1  # ack_far's done/3
    print(f"hostile run: forged markers {forged}; netem refused {ahead} of the done markers as ahead", file=sys.stderr)
    assert min(forged.values()) >= 20 and ahead < sum(forged[f"done/{j}"] for j in scen.robot_ids) / 2, (forged, ahead)

    # --- fake events on event/x count for nothing
    assert summ["real_time_factor"] < 50 and "collision" not in summ["events"]
    assert summ["untrusted_events"].get("formflight/formation/event/x", 0) >= 3

    # --- lockstep kept moving during the flood: >= 50 % of the clean real-time factor just before
    # the clean RTF around the flood (before and after: the machine's load drifts), against during it
    clean = sum(rep[k]["fleet_s"] for k in ("clean", "clean_after")) / sum(rep[k]["wall_s"] for k in ("clean",
                                                                                                     "clean_after"))
    flood = rep["flood"]["fleet_s"] / rep["flood"]["wall_s"]
    print(f"hostile run: RTF clean {clean:.2f}, during the flood {flood:.2f} ({flood / clean:.0%}); flood "
          f"{rep['flood']['messages']} messages at {rep['flood']['rate_per_s']:.0f}/s; recorder RSS peak "
          f"{rss.peak_mb:.0f} MB", file=sys.stderr)
    assert flood >= 0.5 * clean, (clean, flood)

    # --- the recorder stays small whatever arrives; what it did not write it counted. Its own memory, the queue
    # to its writer, never held a huge message (peak 17-56 kB measured; one of the 30 MB events is 30 000 kB). Its
    # process also holds what Zenoh reassembles of the seven 30 MB events sent back to back: 114-124 MB alone, 232 MB
    # once in a loaded suite (stop 19); keeping all seven would be ~70 MB of process + 210 MB.
    rec = _final(run, "recorder_end", "recorder")
    # (everything the hostile sent went out while the fleet was running, so the record must hold it)
    assert rep["last_sent_fleet_s"] < scen.duration_s - 1.0, (rep["last_sent_fleet_s"], scen.duration_s)
    assert rec["queue_peak_bytes"] < 1_000_000, rec["queue_peak_bytes"]
    assert rss.samples > 20 and rss.peak_mb < 270, rss.peak_mb
    rec_dropped = Counter()
    for per_key in rec["dropped"].values():
        rec_dropped.update(per_key)
    assert rec_dropped["formflight/formation/event/x"] >= 7  # the seven 30 MB events
    counts = channel_counts(out / "run.mcap")
    sent_total = Counter()
    for per_key in rep["sent"].values():
        sent_total.update(per_key)
    for suffix in ("event/x", "netem/config"):  # only the hostile publishes there: nothing lost
        key = f"formflight/formation/{suffix}"
        assert counts.get(key, 0) + rec_dropped[key] == sent_total[suffix], (key, counts.get(key), rec_dropped[key])

    # --- every bad message counted by every process that receives it; no real message refused
    dropped = {"world": _final(run, "run_end", "world")["dropped"],
               "netem": _final(run, "netem_end", "netem")["rejected"]}
    for i in scen.robot_ids:
        dropped[f"agent/{i}"] = _final(run, "agent_end", f"agent/{i}")["dropped"]
    must = Counter()  # (process, key) -> attacker messages it must have refused
    for case, per_key in rep["sent"].items():
        for suffix, n in per_key.items():
            bad = n if case in ALWAYS_REFUSED else 0
            if case == "corpus":
                bad = sum(1 for s, p in corpus if s == suffix and malformed(s, p))
            for proc in _receivers(suffix):
                must[(proc, suffix)] += bad
    for (proc, suffix), n in must.items():
        got = dropped[proc].get(f"formflight/formation/{suffix}", 0)
        assert n <= got <= sent_total[suffix], (proc, suffix, n, got, sent_total[suffix])
    for proc, per_key in dropped.items():
        for key, n in per_key.items():
            suffix = key.split("/formation/", 1)[1]
            assert n <= sent_total[suffix], f"{proc} refused {n - sent_total[suffix]} real messages on {key}"

    # --- the reasons are the ones of the probe list
    world_refused = _final(run, "run_end", "world")["refused"]
    assert world_refused.get("early", 0) >= 1  # the 9 MB command, refused before decoding
    assert {"session_conflict", "seq_jump"} & set(world_refused) or world_refused.get("not_current_tick"), world_refused
    # the leader's plan moved 5 m, at 50 m/s, starting at 2^62: refused for what they are, everywhere
    for who in ("netem", "agent/2", "agent/3", "agent/4"):
        end = _final(run, "netem_end" if who == "netem" else "agent_end", who)
        pr = end["plans_refused"].get("1", {})
        assert {"jump", "speed", "starts_late"} <= set(pr), (who, pr)
    assert _final(run, "agent_end", "agent/2")["refused"].get("stale", 0) >= 1  # the state stamped t = 0
    # the state 5 s ahead is refused by agent/2's fleet clock (it reads the tick from its state in lockstep: a jump,
    # counted on state/2 above); what it refuses as stamped in the future is the rest of the probe list's
    assert _final(run, "agent_end", "agent/2")["refused"].get("future", 0) >= 1
    # clocks at 2^63 and 4.9 s ahead: refused by netem; the agents do not listen to the clock in lockstep
    assert {"inconsistent", "beyond_end", "jump"} <= set(_final(run, "netem_end", "netem")["refused"])
    for i in scen.robot_ids:
        assert "formflight/formation/clock" not in dropped[f"agent/{i}"], dropped[f"agent/{i}"]
    # repeated refusals of robot 3's plans at robot 2: weight 0 as for a failure, then back
    ev2 = [(e["kind"], e["details"].get("neighbour")) for e in run.events if e["source"] == "agent/2"
           and e["kind"].startswith("neighbour_")]
    k = ev2.index(("neighbour_distrusted", 3))
    assert ("neighbour_regained", 3) in ev2[k:], ev2
    # netem_config_rejected at most once a second, every one counted
    nrej = [e for e in run.events if e["kind"] == "netem_config_rejected"]
    assert 1 <= len(nrej) <= summ["wall_time_s"] + 2, len(nrej)
    assert dropped["netem"]["formflight/formation/netem/config"] >= 200


# -------------------------------------------------------------------------------- lifecycle
@pytest.mark.timeout(120)
def test_sigterm_to_the_launcher_stops_cleanly_and_says_the_run_was_cut_short(children, tmp_path):
    launcher, out, log = _up(children, tmp_path, "term", ("leader.duration_s=4",))
    _wait_fleet_time_formation(wait_for_file(out / "endpoint", 60, launcher), 2.0, 60)
    kids = _children_of(launcher.pid)
    launcher.send_signal(signal.SIGTERM)
    assert launcher.wait(timeout=60) == 143
    time.sleep(0.3)
    assert not [k for k in kids if _cmdline(k)], "every process was stopped"
    summ = json.loads((out / "summary.json").read_text())
    assert summ["complete"] is False and "interrupted by SIGTERM" in summ["reason"], summ["reason"]
    assert not list(out.glob(".summary.json.tmp"))
    run = load_run(out)
    assert _final(run, "recorder_end", "recorder")["written"] > 1000  # the final events were recorded
    assert any(e["kind"] == "run_stopped" for e in run.events)


def _wait_fleet_time_formation(endpoint: str, t_s: float, timeout_s: float) -> None:
    from formflight.shell.transport import Endpoints, open_session
    from formflight.wire.keys import Keys
    from formflight.wire.messages import Clock

    seen = threading.Event()

    def on_clock(sample) -> None:
        try:
            if Clock.from_bytes(bytes(sample.payload.to_bytes())).t_ns >= t_s * _NS:
                seen.set()
        except ValueError:
            pass

    with open_session(Endpoints(connect=(endpoint,))) as s:
        sub = s.declare_subscriber(Keys("formation").clock, on_clock)
        assert seen.wait(timeout_s), f"fleet time never reached {t_s} s"
        sub.undeclare()


@pytest.fixture
def small_disk(tmp_path):
    """A 2 MB tmpfs (a formation run records about 4.6 MB; root only); skipped with the reason when it cannot
    be mounted."""
    d = tmp_path / "disk"
    d.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=2m", "tmpfs", str(d)], capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({r.stderr.strip() or 'mount failed'}): the disk-full test needs root")
    try:
        yield d
    finally:
        subprocess.run(["umount", "-l", str(d)], capture_output=True)


@pytest.mark.timeout(180)
def test_a_full_disk_is_reported_readably_off_the_disk_and_leaves_no_torn_summary(children, tmp_path, small_disk):
    out = small_disk / "run"
    args = ["-m", "formflight", "up", str(FORMATION), "--out", str(out), "--no-progress"]
    log = tmp_path / "full.log"  # the launcher's own output: not on the full disk
    p = children.start(args, log=log)
    rc = p.wait(timeout=150)
    text = log.read_text()
    assert rc != 0, text[-3000:]
    # the recorder's death and its reason, shown by the launcher from memory (its log file is on the full disk)
    assert "process recorder exited with status 1; last log lines:" in text, text[-3000:]
    assert "recorder: cannot write" in text and "disk full" in text, text[-3000:]
    assert "summary.json" in text or (out / "summary.json").exists()
    if (out / "summary.json").exists():  # it fitted after all: then whole, and saying why it is incomplete
        summ = json.loads((out / "summary.json").read_text())
        assert summ["complete"] is False and "recorder" in summ["reason"]
    assert not (out / ".summary.json.tmp").exists()
    assert (out / "summary.json").stat().st_size > 0 if (out / "summary.json").exists() else True


def _chaos(children, tmp_path, seed: int, sets=()) -> None:
    """Seeded chaos in realtime: a random agent's process is SIGKILLed at a random time of the track. Its
    vehicle's firmware failsafe lands it; the others keep flying in shape; nobody touches; the launcher
    says what happened and the run is complete."""
    rng = np.random.default_rng(seed)
    scen_sets = ('fleet.clock="realtime"', "leader.duration_s=8", *sets)
    scen = load_scenario(FORMATION, list(scen_sets))
    victim = int(rng.choice(scen.robot_ids))
    t_kill = float(rng.uniform(scen.leader.start_s + 1.0, scen.track_end_s - 3.0))
    launcher, out, log = _up(children, tmp_path, f"chaos{seed}", scen_sets)
    endpoint = wait_for_file(out / "endpoint", 60, launcher)
    _wait_fleet_time_formation(endpoint, t_kill, 90)
    pid = next(k for k in _children_of(launcher.pid) if f"--id {victim} " in _cmdline(k) + " ")
    os.kill(pid, signal.SIGKILL)
    rc = launcher.wait(timeout=120)
    text = log.read_text()
    assert rc == 0, text[-4000:]
    assert f"process agent{victim} exited with status -9" in text and "the fleet flies on" in text, text[-3000:]
    summ = json.loads((out / "summary.json").read_text())
    assert summ["complete"] is True, summ["reason"]
    assert [d["process"] for d in summ["process_deaths"]] == [f"agent{victim}"]
    # Realtime is left to the scheduler: no process pinned (each may run on every CPU the launcher may).
    assert summ["cpu_pinning"] is None
    assert all(p["cpus"] in (sorted(os.sched_getaffinity(0)), None) for p in summ["processes"].values())
    # ... but the agents yield the CPU to the world, which keeps the wall clock (docs/decisions.md).
    assert {summ["processes"][f"agent{r.id}"]["nice"] for r in scen.robot} == {19}
    assert summ["processes"]["world"]["nice"] < 19 and summ["world"]["lag_max_ms"] >= 0.0
    run = load_run(out)
    t = run.truth_t[victim]
    z = run.truth_p[victim][:, 2]
    after = t > (t_kill + 0.5) * _NS
    # the failsafe took it down gently and it stays down; the others flew on in shape, nobody touched
    landed = np.flatnonzero(after & (z < 0.06))
    assert landed.size, f"robot {victim} never landed (z min {z[after].min():.2f})"
    t_down = t[landed[0]] * 1e-9
    v = np.diff(z) / np.diff(t * 1e-9)
    assert v[after[1:]].min() > -1.5, "it fell rather than descended"
    assert (z[landed[0]:] < 0.1).all(), "it took off again"
    _flight_ok(run, scen, scen.leader.start_s + 2.0, scen.track_end_s, skip=(victim,))  # nobody falls
    before = _flight_ok(run, scen, scen.leader.start_s + 2.0, t_kill, skip=(victim,))
    after = _flight_ok(run, scen, t_kill, scen.track_end_s, skip=(victim,))
    # Everyone keeps clear of the dead robot's vehicle (its failsafe's column, docs/formation.md) all the
    # way down and on the ground, the leader too.
    closest = {}
    for j in scen.robot_ids:
        if j == victim:
            continue
        m = np.isin(run.truth_t[j], t) & (run.truth_t[j] >= int(t_kill * _NS))
        closest[j] = float(np.linalg.norm(run.truth_p[j][m] - run.truth_p[victim][np.isin(t, run.truth_t[j][m])],
                                          axis=1).min())
    print(f"chaos seed {seed}: agent {victim} killed at {t_kill:.2f} s, landed {t_down - t_kill:.1f} s later; "
          f"others' shape RMS (cm) before {({k: round(x * 100, 2) for k, x in before.items()})}, after "
          f"{({k: round(x * 100, 2) for k, x in after.items()})}; closest approach to its vehicle (m) "
          f"{({k: round(x, 3) for k, x in closest.items()})}", file=sys.stderr)
    # Realtime on a shared 2-core host: 0.4-0.9 cm alone, up to 6.5 cm under a load average of 10
    # (docs/deploy.md); the formation is kept until the failure. After it, the followers near the wreck's
    # path give way to it (tens of cm: it may come down in a slot), so only safety is asserted there.
    assert max(before.values()) < 0.15, before
    assert min(closest.values()) >= scen.min_separation_m, closest
    survivors = {k: v for k, v in min_pair_distances(run, int(t_kill * _NS)).items() if victim not in k}
    assert min(survivors.values()) >= scen.min_separation_m, survivors
    assert not summ["collisions"], summ["collisions"]


@pytest.mark.timeout(200)
def test_chaos_realtime_a_killed_agent_lands_and_the_others_fly_on(children, tmp_path):
    _chaos(children, tmp_path, seed=20251)


@pytest.mark.slow
@pytest.mark.timeout(300)
@pytest.mark.parametrize("seed", [1, 2, 11])  # 11 kills the leader
def test_chaos_realtime_more_seeds(children, tmp_path, seed):
    _chaos(children, tmp_path, seed=seed)


@pytest.mark.slow
@pytest.mark.timeout(200)
def test_a_frozen_agent_says_so_while_it_happens_and_flies_on(children, tmp_path):
    """Realtime: robot 4's computer freezes for 0.6 s in the track (its agent's process SIGSTOPped, Zenoh's threads
    and all, then SIGCONTed) — the extreme of a starved agent, which acts on the newest state and skips the rest.
    It says so while it happens, not only in its end figures: a ``ticks_missed`` event (agent.tick_share) as the
    first second of fleet time it acted on fewer than 80 % of the ticks closes, ``ticks_regained`` once it is back,
    each once. A 0.6 s freeze leaves at most 0.7 of the ticks in one of the two 1 s windows it spans. Its vehicle's
    firmware levels and descends after 0.25 s without a command until the next one comes; nobody touches."""
    scen_sets = ('fleet.clock="realtime"', "leader.duration_s=8")
    scen = load_scenario(FORMATION, list(scen_sets))
    victim, t_freeze, freeze_s = 4, scen.leader.start_s + 2.0, 0.6
    launcher, out, log = _up(children, tmp_path, "frozen", scen_sets)
    endpoint = wait_for_file(out / "endpoint", 60, launcher)
    _wait_fleet_time_formation(endpoint, t_freeze, 90)
    pid = next(k for k in _children_of(launcher.pid) if f"--id {victim} " in _cmdline(k) + " ")
    os.kill(pid, signal.SIGSTOP)
    try:
        time.sleep(freeze_s)  # the freeze itself (realtime: 0.6 s of fleet time too)
    finally:
        os.kill(pid, signal.SIGCONT)
    rc = launcher.wait(timeout=120)
    assert rc == 0, log.read_text()[-4000:]
    summ = json.loads((out / "summary.json").read_text())
    assert summ["complete"] is True and not summ["collisions"], (summ["reason"], summ["collisions"])
    run = load_run(out)
    mine = [e for e in run.events if e["source"] == f"agent/{victim}" and e["kind"].startswith("ticks_")]
    # The episode of the freeze: its first starved window begins at most 1 s before the freeze and before its end.
    # (A slow hour may starve a window elsewhere too — the 4-robot formation's agents act on 92-100 % of the ticks in
    # realtime — so the episodes elsewhere are allowed, each a ticks_missed then a ticks_regained.)
    k = next(k for k, e in enumerate(mine) if e["kind"] == "ticks_missed"
             and t_freeze - 1.0 <= e["details"]["from_tick"] * scen.tick_ns * 1e-9 < t_freeze + freeze_s)
    assert [e["kind"] for e in mine[k:k + 2]] == ["ticks_missed", "ticks_regained"], mine
    assert all(e["kind"] == ("ticks_missed", "ticks_regained")[i % 2] for i, e in enumerate(mine)), mine
    missed, regained = (e["details"] for e in mine[k:k + 2])
    assert missed["share"] <= 1.0 - freeze_s / 2 + 0.01 and missed["window_ticks"] == 100, missed
    # Said as the freeze's window closed, not at the end of the run: a window starved by it begins before the freeze
    # ends, so it closes within 1 s of that (and a tick to act on; 1.0 s after the freeze began, measured).
    t_said = mine[k]["t_ns"] * 1e-9
    assert t_freeze < t_said <= t_freeze + freeze_s + 1.0 + 0.02, (t_freeze, t_said)
    assert 1 <= regained["windows"] <= 2 and regained["worst_share"] <= missed["share"], (missed, regained)
    end = next(e["details"] for e in run.events if e["kind"] == "agent_end" and e["source"] == f"agent/{victim}")
    ended = sum(e["details"]["windows"] for e in mine if e["kind"] == "ticks_regained")  # (one may last to the end)
    assert end["starved_windows"] == ended if len(mine) % 2 == 0 else end["starved_windows"] > ended, (end, mine)
    assert end["worst_window_share"] <= regained["worst_share"], (end, regained)
    assert "this host is not carrying the agent" in (out / "logs" / f"agent{victim}.log").read_text()
    text = log.read_text()  # and formflight up said it as it happened, from the event
    said = f"formflight: agent/{victim} acted on {missed['share']:.0%} of the ticks of the 1 s to "
    assert said in text, text[-3000:]
    assert f"formflight: agent/{victim} back on the ticks at " in text, text[-3000:]
    # The freeze costs its robot a sag against the others (the firmware's failsafe descends for what is left of the
    # 0.6 s after 0.25 s: 2.9-6.1 cm in seven runs; the bound 1.5x the most), not a fall; nobody comes near it.
    t = run.truth_t[victim]
    for j in scen.robot_ids:
        t = np.intersect1d(t, run.truth_t[j])
    z = {j: run.truth_p[j][np.isin(run.truth_t[j], t), 2] for j in scen.robot_ids}
    dz = z[victim] - np.mean([z[j] for j in scen.robot_ids if j != victim], axis=0)  # its height in the formation
    ts = t * 1e-9
    before, during = (ts >= t_freeze - 0.5) & (ts < t_freeze), (ts >= t_freeze) & (ts <= t_freeze + 2.0)
    sag = float(np.mean(dz[before]) - dz[during].min())
    others = min_pair_distances(run, int(t_freeze * _NS))
    print(f"frozen agent {victim}: said {missed} at {t_said:.2f} s, back {regained}; its vehicle sagged "
          f"{sag * 100:.1f} cm against the others; closest pair after (m) {min(others.values()):.3f}", file=sys.stderr)
    assert 0.0 < sag < 0.09, sag
    assert min(others.values()) >= scen.min_separation_m, others
