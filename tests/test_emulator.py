"""The emulator against the reference simulator.

Fast tests run world and agents as threads over the in-memory bus; the
``multiprocess`` ones launch real OS processes over Zenoh with ``swarm run``.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
import warnings
from pathlib import Path

import msgpack
import numpy as np
import pytest

from swarm import control, scenario
from swarm.app.launcher import run as launch
from swarm.protocol import Codec, encode
from swarm.sim import reference, results
from swarm.transport.memory import MemoryBus

def _load(name, sets=()):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return scenario.load(name, list(sets))


def _ref(name, sets=()):
    s = reference.simulate(_load(name, sets))
    return s, s.pop("_arrays")


def run_in_memory(sc, out_dir):
    """World and N agents as threads on one MemoryBus (same code as the processes)."""
    from agents.agent import Agent
    from world.world import World
    bus = MemoryBus()
    world = World(sc, bus.transport("mem"), out_dir)
    world.start()
    agents = [Agent(sc, i, bus.transport("mem")) for i in range(sc.n)]
    threads = []
    for a in agents:
        a.start(5.0)
        th = threading.Thread(target=a.run_lockstep, daemon=True)
        th.start()
        threads.append(th)
    world.wait_for_agents(5.0)
    world.run_lockstep()
    summary = world.finish(True)
    for th in threads:
        th.join(5.0)
        assert not th.is_alive()
    return summary, world.rec.arrays()


def assert_equivalent(ref_summary, ref_arrays, summary, arrays):
    """Every trajectory array equal bit for bit (NaN where NaN), and the controller's
    summary figures (τ per agent for the paper, the event counts and intervals for
    Meng & Chen, …) and the violation tallies equal."""
    assert set(arrays) == set(ref_arrays)
    for k, ref in ref_arrays.items():
        assert arrays[k].shape == ref.shape and arrays[k].dtype == ref.dtype, k
        assert np.array_equal(arrays[k], ref, equal_nan=ref.dtype.kind == "f"), k
    ctl = control.get(ref_summary.get("controller", control.DEFAULT))
    assert summary.get("controller") == ref_summary.get("controller")
    for key in ctl.summary_keys:
        assert summary[key] == ref_summary[key], key
    assert summary["violations"] == ref_summary["violations"]


CASES = [
    ("paper-complete", ["ticks=300"]),
    ("paper-cycle", ["ticks=300"]),
    ("paper-complete", ["ticks=300", "trigger=periodic", "Ts=0.33"]),
    ("paper-cycle", ["ticks=300", "event_latency=1"]),
    ("meng-chen-ex13", ["ticks=800"]),
    ("meng-chen-ex13", ["ticks=800", "event_latency=1"]),
]


@pytest.mark.parametrize("name,sets", CASES, ids=["complete", "cycle", "pt-0.33", "latency-1", "mc", "mc-latency-1"])
def test_in_memory_emulator_reproduces_reference(tmp_path, name, sets):
    ref_s, ref_a = _ref(name, sets)
    s, a = run_in_memory(_load(name, sets), tmp_path)
    assert_equivalent(ref_s, ref_a, s, a)
    assert (tmp_path / "summary.json").exists() and (tmp_path / "trajectory.npz").exists()


def test_latency_changes_the_run():
    s0, _ = _ref("paper-cycle", ["ticks=300"])
    s1, _ = _ref("paper-cycle", ["ticks=300", "event_latency=1"])
    assert s0["tau1_per_agent"] != s1["tau1_per_agent"] or s0["F_T"] != s1["F_T"]


# ------------------------------------------------------------------ decoders

def _clock(a, k, phase, seqs):
    """Deliver clock (k, phase) announcing ``seqs`` to agent ``a``'s callback."""
    a._on_clock("clock", encode("clock", k=k, t=k * a.sc.dt, phase=phase, seqs=seqs, end=False))


def test_event_bookkeeping_stays_bounded_and_duplicates_stay_dropped():
    """An agent remembers only the events in flight: seqs at or below the newest it
    has applied from a neighbour are forgotten (PSS grew ≈ 120 kB per 1000 ticks
    per agent before), yet a duplicate is still applied once, a late event
    overtaken by a newer one is not applied but stops being awaited, and an
    announcement of old seqs does not make the agent wait for them."""
    from agents.agent import Agent
    sc = _load("paper-complete", ["ticks=2100"])         # (a tick beyond the run's is rejected)
    a = Agent(sc, 0, None)
    j = a.nbrs[0]
    key = f"event/{j}"
    p, r = [0.0, 0.0], [[1.0, 0.0] for _ in a.nbrs]

    def seqs(s):
        return [0] * j + [s] + [0] * (sc.n - j - 1)
    for k in range(1, 2001):
        _clock(a, k, 1, seqs(k - 1))
        a.ctl.sense(k, p, r)
        ev = encode("event", i=j, seq=k, k=k)
        a._on_event(key, ev)
        a._on_event(key, ev)                      # a duplicate, before it is applied
        _clock(a, k, 2, seqs(k))
        a._note_announced(seqs(k), k)
        a._apply_events(k)
        a._on_event(key, ev)                      # and after
    assert a.stats.events_applied == 2000
    assert a.ctl.last_seq[a.ctl.slot_of[j]] == 2000
    assert sum(map(len, a._received.values())) == 0 and not any(a._inbox.values())
    assert sum(map(len, a._expect.values())) == 0 and not a._others
    # (copies before it was applied are duplicates; one after it is like a late one: nothing to apply)
    assert a.integrity() == [{"kind": "duplicate", "key": "event/*", "tick": None, "count": 2000}]
    # seq 2002 arrives before 2001 (reordered): 2002 applied, 2001 only un-awaited
    _clock(a, 2001, 1, seqs(2000))
    a.ctl.sense(2001, p, r)
    a.ctl.sense(2002, p, r)
    a._note_announced(seqs(2002), 2002)
    assert set(a._pending) == {(j, 2001), (j, 2002)}
    a._on_event(key, encode("event", i=j, seq=2002, k=2002))
    a._apply_events(2002)
    a._on_event(key, encode("event", i=j, seq=2001, k=2001))
    a._apply_events(2002)
    assert a.stats.events_applied == 2001 and not a._pending
    assert a.ctl.last_seq[a.ctl.slot_of[j]] == 2002
    # an announcement that reaches back below the floor waits for nothing old
    a._announced[j] = 0
    a._note_announced(seqs(2003), 2002)
    assert set(a._pending) == {(j, 2003)}


def test_decoder_rejects_and_counts_bad_messages():
    dec = Codec(6, 2).decoder("test")
    good = encode("event", i=3, seq=1, k=5)
    assert dec.decode("event", good, "event/3", sender=3) == {"v": 1, "type": "event", "i": 3, "seq": 1, "k": 5}
    bad = [
        b"\xc1\xff not msgpack",
        msgpack.packb([1, 2, 3]),
        msgpack.packb({"v": 99, "type": "event", "i": 3, "seq": 1, "k": 5}),
        msgpack.packb({"v": 1, "type": "ready", "i": 3, "seq": 1, "k": 5}),
        msgpack.packb({"v": 1, "type": "event", "i": 3, "k": 5}),
        msgpack.packb({"v": 1, "type": "event", "i": 3, "seq": "one", "k": 5}),
        msgpack.packb({"v": 1, "type": "event", "i": 3, "seq": True, "k": 5}),
    ]
    for b in bad:
        assert dec.decode("event", b, "event/3", sender=3) is None
    assert dec.decode("event", good, "event/4", sender=4) is None   # claims sender 3 on key event/4
    d = dec.to_dict()
    assert d["accepted"] == 1 and d["rejected"] == len(bad) + 1
    assert set(d["rejected_by_reason"]) >= {"malformed", "not-a-map", "version", "type", "field:seq", "sender"}


def test_encode_checks_schema():
    with pytest.raises(ValueError, match="lacks fields"):
        encode("event", i=1, seq=2)


def test_world_survives_garbage_on_its_keys(tmp_path):
    """Garbage on ready/cmd/sense never raises out of a callback and is counted."""
    sc = _load("small-triangle", ["ticks=20"])
    from agents.agent import Agent
    from world.world import World
    bus = MemoryBus()
    world = World(sc, bus.transport("g"), tmp_path)
    world.start()
    rogue = bus.transport("g")
    agents = [Agent(sc, i, bus.transport("g")) for i in range(sc.n)]
    for a in agents:
        a.start(5.0)
    for key in ("ready/0", "cmd/1", "ready/9", "clock", "event/2", "cmd/abc", "ready/-1", "stats/03"):
        rogue.put(key, b"\x00garbage")
    from swarm.app.floor import dummy_telemetry
    good = dummy_telemetry(sc)
    rogue.put("cmd/0", encode("cmd", i=1, k=0, u=[0.0, 0.0], cmd=[0.0, 0.0], tel=good, period_s=0.0, seq=0))
    # well-formed for the protocol, not for the run's controller: a name missing, one extra, a kind wrong
    name = sorted(good)[0]
    for tel in ({k: v for k, v in good.items() if k != name}, {**good, "extra": 0.0},
                {**good, name: [0.0] * sc.dim}):
        rogue.put("cmd/1", encode("cmd", i=1, k=0, u=[0.0, 0.0], cmd=[0.0, 0.0], tel=tel, period_s=0.0, seq=0))
    assert rogue.get("sense/0", b"junk") == []
    threads = [threading.Thread(target=a.run_lockstep, daemon=True) for a in agents]
    for th in threads:
        th.start()
    world.run_lockstep()
    s = world.finish(True)
    assert s["complete"] and s["messages"]["rejected"] >= 4
    assert s["messages"]["rejected_by_reason"]["key"] == 4      # ready/9 (N = 3), cmd/abc, ready/-1, stats/03
    assert s["messages"]["rejected_by_reason"]["field:tel"] == 3
    ref_s, ref_a = _ref("small-triangle", ["ticks=20"])
    assert_equivalent(ref_s, ref_a, s, world.rec.arrays())


# ------------------------------------------------------------ real processes

def _no_leftovers(run_name: str) -> list[str]:
    out = subprocess.run(["ps", "-ww", "-eo", "pid,args"], capture_output=True, text=True).stdout
    return [line for line in out.splitlines() if run_name in line and "ps -eo" not in line]


MP_CASES = [
    ("paper-complete", []),
    ("paper-cycle", []),
    ("paper-complete", ["trigger=periodic", "Ts=0.33", "ticks=600"]),
    ("paper-cycle", ["event_latency=1", "ticks=600"]),
    ("meng-chen-ex13", []),
    ("meng-chen-ex13", ["event_latency=1", "ticks=1500"]),
]


@pytest.mark.multiprocess
@pytest.mark.parametrize("name,sets", MP_CASES,
                         ids=["complete", "cycle", "pt-0.33", "latency-1", "mc", "mc-latency-1"])
def test_processes_reproduce_reference(tmp_path, name, sets):
    run_name = f"eq-{name}-{len(sets)}-{os.getpid()}"
    code, out, s = launch(name, sets=sets, out=str(tmp_path / "run"), run_name=run_name, no_recording=True,
                          quiet=True)
    assert code == 0 and s is not None and s["complete"], (code, s and s.get("complete"))
    ref_s, ref_a = _ref(name, sets)
    assert_equivalent(ref_s, ref_a, s, results.read_trajectory(out))
    # Most senses came from the query an agent sent with its previous cmd (the rest were
    # asked after the world had opened the tick: the same reply).
    n, ticks = _load(name, sets).n, s["ticks"]
    assert s["lockstep_timing"]["senses_ahead"] > 0.5 * n * (ticks - 1), s["lockstep_timing"]
    assert _no_leftovers(run_name) == []
    launch_meta = json.loads((out / "launch.json").read_text())
    assert len(launch_meta["pids"]) == 2 + _load(name, sets).n


@pytest.mark.multiprocess
def test_two_runs_at_once_do_not_hear_each_other(tmp_path):
    cfg = [("a", ["alpha=0.5", "ticks=150"]), ("b", ["alpha=0.2", "ticks=150"])]
    outs: dict[str, tuple] = {}

    def go(tag, sets):
        outs[tag] = launch("small-triangle", sets=sets, out=str(tmp_path / tag), run_name=f"iso-{tag}-{os.getpid()}",
                           no_recording=True, quiet=True)
    ths = [threading.Thread(target=go, args=c) for c in cfg]
    for th in ths:
        th.start()
    for th in ths:
        th.join(120)
    for tag, sets in cfg:
        code, out, s = outs[tag]
        assert code == 0 and s["complete"]
        ref_s, ref_a = _ref("small-triangle", sets)
        assert_equivalent(ref_s, ref_a, s, results.read_trajectory(out))
        assert s["messages"]["rejected"] == 0


@pytest.mark.multiprocess
def test_ctrl_c_saves_partial_run_and_stops_everything(tmp_path):
    run_name = f"int-{os.getpid()}"
    out = tmp_path / "run"
    p = subprocess.Popen([sys.executable, "-m", "swarm.app", "run", "paper-complete", "--set", "ticks=100000",
                          "--out", str(out), "--run", run_name, "--no-recording"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            if (out / "launch.json").exists() and len(_no_leftovers(run_name)) >= 8:
                break
            time.sleep(0.2)
        time.sleep(2.0)
        p.send_signal(signal.SIGINT)
        stdout, stderr = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 130, stderr
    s = json.loads((out / "summary.json").read_text())
    assert s["complete"] is False and s["ticks"] > 0
    assert "INCOMPLETE" in stdout
    time.sleep(0.5)
    assert _no_leftovers(run_name) == []


@pytest.mark.multiprocess
def test_agent_without_world_gives_up_with_a_clear_message(tmp_path):
    from swarm.transport.zenoh_backend import free_tcp_endpoint
    ep = free_tcp_endpoint()
    p = subprocess.run([sys.executable, "-m", "swarm.app", "agent", "small-triangle", "--id", "0", "--run", "lonely",
                        "--connect", ep, "--set", "emulator.start_timeout_s=2"],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 3
    assert "no Zenoh router answered within 2 s" in p.stderr or "no world" in p.stderr


@pytest.mark.multiprocess
def test_realtime_mode_reports_rate_and_jitter(tmp_path):
    code, out, s = launch("small-triangle", sets=["ticks=60"], mode="realtime", out=str(tmp_path / "rt"),
                          run_name=f"rt-{os.getpid()}", no_recording=True, quiet=True)
    assert code == 0 and s["complete"]
    rt = s["realtime"]
    assert 0.5 * rt["target_rate_hz"] < rt["world_rate_hz"] < 1.5 * rt["target_rate_hz"]
    assert rt["agent_periods"] > 0 and rt["agent_jitter_ms_p50"] >= 0
    arr = results.read_trajectory(out)
    assert arr["triggered"].any()
    assert np.linalg.norm(arr["p"][-1] - arr["p"][0]) > 0   # the robots moved


@pytest.mark.multiprocess
def test_a_clean_realtime_run_ends_with_integrity_ok(tmp_path):
    """An agent's last command of a realtime run may trail its exit (its token is gone when
    the world takes it): that is no finding, and the clean run's integrity is ok."""
    for attempt in range(2):
        out = tmp_path / f"rt{attempt}"
        p = subprocess.run([sys.executable, "-m", "swarm.app", "run", "paper-complete", "--mode", "realtime",
                            "--set", "ticks=80", "--no-recording", "--out", str(out)],
                           capture_output=True, text=True, timeout=120)
        assert p.returncode == 0, p.stderr
        s = json.loads((out / "summary.json").read_text())
        assert s["complete"] and s["integrity"] == "ok", s["integrity"]
        assert "INTEGRITY" not in p.stdout + p.stderr


@pytest.mark.multiprocess
def test_realtime_summary_has_its_deadlines_and_its_drift_from_the_lockstep_twin(tmp_path):
    """The realtime section's counts are consistent (every robot-tick in exactly one class,
    per agent and in total; fractions in [0, 1]) and the drift is measured against the
    reference of the same scenario and seed (timing figures are not asserted)."""
    K = 80
    code, out, s = launch("paper-complete", sets=[f"ticks={K}"], mode="realtime", out=str(tmp_path / "rt"),
                          run_name=f"rtd-{os.getpid()}", no_recording=True, quiet=True)
    assert code == 0 and s["complete"] and s["ticks"] == K
    rt, n = s["realtime"], s["N"]
    classes = ("fresh", "stale", "watchdog", "no_command")
    assert rt["robot_ticks"] == K * n == sum(rt[f"robot_ticks_{c}"] for c in classes)
    pa = rt["per_agent"]
    assert all(sum(pa[c][i] for c in classes) == K for i in range(n))
    assert [sum(pa[c]) for c in classes] == [rt[f"robot_ticks_{c}"] for c in classes]
    assert sum(pa["late"]) == rt["commands_late"] <= rt["commands"] == sum(pa["commands"]) > 0
    for key in ("fresh_fraction", "stale_fraction", "watchdog_fraction", "commands_late_fraction"):
        assert 0.0 <= rt[key] <= 1.0, key
    assert all(0.0 <= x <= 1.0 for x in pa["fresh_fraction"] + pa["late_fraction"])
    assert rt["fresh_fraction"] == pytest.approx(rt["robot_ticks_fresh"] / rt["robot_ticks"])
    assert rt["robot_ticks_fresh"] > 0 and rt["deadline_misses"]["stale_ticks"] == rt["robot_ticks_stale"]
    d = rt["drift"]
    ref_s, ref_a = _ref("paper-complete", [f"ticks={K}"])
    p = results.read_trajectory(out)["p"]
    assert d["ticks"] == K
    assert d["position_max_m"] == pytest.approx(np.linalg.norm(p - ref_a["p"], axis=-1).max())
    assert d["figures"]["tau1"]["twin"] == ref_s["tau1"] and d["figures"]["tau1"]["realtime"] == s["tau1"]
    assert d["tau_diff"] == pytest.approx(s["tau"] - ref_s["tau"])


@pytest.mark.multiprocess
def test_secure_run_equals_plain(tmp_path):
    """--secure: per-process credentials, a standalone router with the ACL; same result.
    --keep-keys keeps the credentials, readable by their owner only."""
    run_name = f"sec-{os.getpid()}"
    code, out, s = launch("paper-complete", sets=["ticks=300"], out=str(tmp_path / "run"), run_name=run_name,
                          no_recording=True, quiet=True, secure=True, keep_keys=True)
    assert code == 0 and s["complete"] and s["integrity"] == "ok", s.get("integrity")
    ref_s, ref_a = _ref("paper-complete", ["ticks=300"])
    assert_equivalent(ref_s, ref_a, s, results.read_trajectory(out))
    assert (out / "keys" / "router" / "users.txt").stat().st_mode & 0o077 == 0
    assert (out / "keys" / "world.json").stat().st_mode & 0o077 == 0
    assert _no_leftovers(run_name) == []


@pytest.mark.multiprocess
def test_secure_run_through_an_external_router_with_its_keys(tmp_path):
    """--secure --connect --keys: the `swarm keys` credentials of a router run apart
    (`swarm router --secure-dir`), with a process fault (the injector has its own user):
    complete, its reports and the kill in, integrity ok, the keys left where they were."""
    from swarm.deploy.keys import write_keys
    from swarm.transport.zenoh_backend import free_tcp_endpoint
    run_name = f"ext-{os.getpid()}"
    keys_dir = tmp_path / "keys"
    write_keys(keys_dir, 6, run=run_name)
    before = sorted(p.name for p in keys_dir.iterdir())
    ep = free_tcp_endpoint()
    router = subprocess.Popen([sys.executable, "-m", "swarm.app", "router", "--listen", ep,
                               "--secure-dir", str(keys_dir / "router")],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        code, out, s = launch("paper-complete", sets=["ticks=200"], out=str(tmp_path / "run"), run_name=run_name,
                              no_recording=True, quiet=True, secure=True, connect=ep, keys_dir=str(keys_dir),
                              fault_specs=["kill 2 at 60"])
    finally:
        router.terminate()
        router.wait(10)
    assert code == 0 and s["complete"] and s["integrity"] == "ok", s.get("integrity")
    assert sorted(s["agent_reports"]) == ["0", "1", "3", "4", "5"]
    assert {"tick": 60, "agent": 2, "state": "dead"} in s["agents"]["state_changes"]
    assert sorted(p.name for p in keys_dir.iterdir()) == before and not (out / "keys").exists()
    assert _no_leftovers(run_name) == []


@pytest.mark.multiprocess
def test_swarm_run_of_the_second_controller_writes_a_recording_a_viewer_reads(tmp_path):
    """``swarm run meng-chen-ex13`` (the CLI, real processes): the reference's trajectory and
    figures, a live recording with the controller's own entities, and ``log_run`` (what
    ``swarm view`` makes of a run without one) reads the run directory too."""
    pytest.importorskip("rerun")
    from test_viz_recording import read_recording
    from viz.rerun_log import RunMeta, chunk_counts, log_run
    out = tmp_path / "mc"
    run_name = f"mc-cli-{os.getpid()}"
    p = subprocess.run([sys.executable, "-m", "swarm.app", "run", "meng-chen-ex13", "--set", "ticks=400",
                        "--out", str(out), "--run", run_name], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    assert "events per agent" in p.stdout and "disagreement" in p.stdout
    s = results.read_summary(out)
    assert s["controller"] == "meng-chen" and s["complete"] and s["mode"] == "lockstep"
    ref_s, ref_a = _ref("meng-chen-ex13", ["ticks=400"])
    assert_equivalent(ref_s, ref_a, s, results.read_trajectory(out))
    assert not (out / "recording.rrd.part").exists() and chunk_counts(out / "recording.rrd")["total"] <= 200
    live, _, _ = read_recording(out / "recording.rrd")
    for entity in ("metrics/disagreement", "metrics/average_drift", "metrics/event", "agents/3/trigger",
                   "world/events/trigger"):
        assert live[entity].get("Scalars:scalars", live[entity].get("Points2D:positions")) == 400, entity
    assert RunMeta.from_run(out).controller == "meng-chen"
    offline, _, _ = read_recording(log_run(out, rrd_path=tmp_path / "offline.rrd"))
    assert {e for e in offline if not e.startswith("__")} <= set(live)
    assert _no_leftovers(run_name) == []
