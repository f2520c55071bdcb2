"""Injected time (:mod:`swarm.clock`), and realtime mode driven by it: the world's
realtime loop one tick at a time on a :class:`FakeClock` and an in-memory bus —
the watchdog, stale and late commands, the agents' period jitter — with no real
processes and no real sleeps."""

from __future__ import annotations

import threading
import time
import warnings

import numpy as np
import pytest

from swarm import scenario
from swarm.clock import WALL, Clock, FakeClock, TickClock, WallClock
from swarm.protocol import encode, keys
from swarm.transport.memory import MemoryBus


def _load(name, sets=()):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return scenario.load(name, list(sets))


# --------------------------------------------------------------------------- the clocks


def test_clocks_are_clocks():
    for c in (WallClock(), FakeClock(), WALL):
        assert isinstance(c, Clock)
    t = TickClock()
    assert t() == 0 and (t.set(7), t())[1] == 7


def test_fake_clock_moves_only_when_told_and_jumps_for_sleepers_and_waiters():
    c = FakeClock(10.0)
    assert c.now() == 10.0 and c.now() == 10.0
    c.advance(0.5)
    assert c.now() == 10.5
    c.advance_to(10.2)                         # never back
    assert c.now() == 10.5
    with pytest.raises(ValueError):
        c.advance(-1)
    t0 = time.perf_counter()
    c.sleep(3600.0)
    assert c.now() == 3610.5 and time.perf_counter() - t0 < 1.0 and c.sleeps == [3600.0]
    cond = threading.Condition()
    with cond:
        assert c.wait(cond, 2.0) is False
    assert c.now() == 3612.5
    assert c.wall() - c.now() == pytest.approx(1.7e9 - 10.0)


def test_fake_clock_waiter_woken_by_a_notification_does_not_jump():
    c = FakeClock(0.0, autojump_threshold_s=5.0)
    cond = threading.Condition()

    def notify():
        with cond:
            cond.notify_all()
    threading.Timer(0.05, notify).start()
    with cond:
        assert c.wait(cond, 100.0) is True
    assert c.now() == 0.0


def test_fake_clock_waiter_does_not_jump_past_time_another_thread_advanced():
    c = FakeClock(0.0, autojump_threshold_s=0.2)
    cond = threading.Condition()
    threading.Timer(0.02, lambda: c.advance(50.0)).start()
    with cond:
        assert c.wait(cond, 10.0) is False
    assert c.now() == 50.0                     # past the waiter's deadline already: no jump back or on


# --------------------------------------------------------------------------- realtime world on a fake clock


def _cmd(sc, i, k, period_s=0.0, v=0.1, seq=0):
    d = sc.dim
    from swarm.app.floor import dummy_telemetry
    return encode("cmd", i=i, k=k, u=[v] + [0.0] * (d - 1), cmd=[v, 0.0] if sc.unicycle else [0.0, 0.0],
                  tel=dummy_telemetry(sc), period_s=period_s, seq=seq)


def _realtime_world(sc, tmp_path):
    from world.world import World
    bus, clock = MemoryBus(), FakeClock(100.0)
    world = World(sc, bus.transport("rt"), tmp_path, mode="realtime", clock=clock)
    world.start()
    return bus, clock, world


def test_realtime_watchdog_stale_and_late_commands_on_a_fake_clock(tmp_path):
    """Agent 0 commands every tick until tick 9, then stops: the watchdog stops its robot
    once no command came for watchdog_s.  Agent 1 sends commands computed three ticks
    back: applied, counted stale.  Agent 2's commands come after the world opened the
    tick they were for: late.  Agent 3 is on time, with 2 ms of period jitter."""
    sc = _load("paper-complete", ["ticks=40"])        # N = 6: agents 4 and 5 never command
    bus, clock, world = _realtime_world(sc, tmp_path)
    agent = bus.transport("rt")
    for i in range(4):
        agent.liveliness_token(keys.alive(i))     # (the world takes no command from an agent that is not there)
    dt, K, watchdog = sc.dt, 40, sc.emulator["watchdog_s"]
    t_start = clock.now()
    world.start_realtime()
    late_pending = None
    for k in range(K):
        world.realtime_tick(k)
        assert clock.now() == pytest.approx(t_start + k * dt)          # the loop slept to the tick, on fake time
        if late_pending is not None:
            agent.put(keys.cmd(2), _cmd(sc, 2, late_pending))          # tick k−1's command, after tick k opened
        if k < 10:
            agent.put(keys.cmd(0), _cmd(sc, 0, k))
        if k >= 3:
            agent.put(keys.cmd(1), _cmd(sc, 1, k - 3))
        late_pending = k
        agent.put(keys.cmd(3), _cmd(sc, 3, k, period_s=dt + (0.002 if k % 2 else -0.002)))
    world.finish_realtime()
    a = world.rec.a
    rt = world.rec.extra["realtime"]
    stop_after = 9 + int(watchdog / dt)              # the last command came at tick 9's time: 24
    assert stop_after == 24
    assert a["alive"][1:stop_after + 1, 0].all() and not a["alive"][stop_after + 1:K, 0].any()
    pose = a["pose"][:K, 0]
    assert np.array_equal(pose[stop_after + 1], pose[K - 1])          # stopped: it does not move any more
    assert not np.array_equal(pose[1], pose[stop_after])              # it moved while commanded
    assert rt["watchdog_stops"] == 1 and rt["robot_ticks_watchdog"] == K - 1 - stop_after
    # Per robot and tick: fresh (the previous tick's command), stale (older), no command yet.
    fresh = 10 + (K - 1)                     # agent 0 at ticks 1-10; agent 3 at every tick after the first
    stale = (stop_after - 10) + (K - 4) + (K - 2)   # agent 0 at 11-24; agent 1 from 4; agent 2 from 2
    none = 1 + 4 + 2 + 1 + 2 * K
    assert (rt["robot_ticks_fresh"], rt["robot_ticks_stale"], rt["robot_ticks_no_command"]) == (fresh, stale, none)
    assert rt["robot_ticks"] == sc.n * K == fresh + stale + none + rt["robot_ticks_watchdog"]
    assert rt["fresh_fraction"] == pytest.approx(fresh / (sc.n * K))
    assert rt["stale_fraction"] == pytest.approx(stale / (sc.n * K))
    assert a["alive"][4:K, 1].all() and a["alive"][2:K, 2].all()     # stale, but applied
    # late: every command of agents 1 and 2 arrived after the world opened the tick it was for
    assert rt["commands"] == 10 + (K - 3) + (K - 1) + K
    assert rt["commands_late"] == (K - 3) + (K - 1)
    assert rt["commands_late_fraction"] == pytest.approx(rt["commands_late"] / rt["commands"])
    pa = rt["per_agent"]                     # the same, per agent
    assert pa["late"] == [0, K - 3, K - 1, 0, 0, 0] and pa["watchdog_stops"] == [1, 0, 0, 0, 0, 0]
    assert pa["stale"] == [stop_after - 10, K - 4, K - 2, 0, 0, 0] and pa["fresh"] == [10, 0, 0, K - 1, 0, 0]
    assert all(sum(pa[c][i] for c in ("fresh", "stale", "watchdog", "no_command")) == K for i in range(sc.n))
    assert rt["deadline_misses"] == {"late_commands": rt["commands_late"], "stale_ticks": stale,
                                     "watchdog_stops": 1, "watchdog_ticks": K - 1 - stop_after}
    assert rt["world_ticks_late"] == 0 and rt["world_lag_ms_max"] == pytest.approx(0.0, abs=1e-6)
    # jitter: agent 3's periods are dt ± 2 ms
    assert rt["agent_periods"] == K and rt["agent_jitter_ms_max"] == pytest.approx(2.0)
    assert rt["agent_jitter_ms_p50"] == pytest.approx(2.0)
    assert rt["world_period_ms_p50"] == pytest.approx(dt * 1e3)


def test_realtime_agents_and_world_in_one_thread_on_a_fake_clock(tmp_path):
    """Real agents' realtime steps between the world's ticks: every command fresh, each
    period exactly what the fake clock advanced (one agent late by 4 ms every other
    period: 4 ms jitter), and nothing slept for real."""
    from agents.agent import Agent
    sc = _load("paper-complete", ["ticks=30"])
    bus, clock, world = _realtime_world(sc, tmp_path)
    agents = [Agent(sc, i, bus.transport("rt"), clock=clock) for i in range(sc.n)]
    for a in agents:
        a.start(1.0)
    periods = []
    orig = world._on_realtime_cmd

    def spy(i, m, vec):
        if i == 5:
            periods.append(m["period_s"])
        orig(i, m, vec)
    world._on_realtime_cmd = spy
    t0 = time.perf_counter()
    world.start_realtime()
    for k in range(30):
        world.realtime_tick(k)
        for a in agents[:5]:
            assert a.realtime_step()
        if k % 2:
            clock.advance(0.004)
        assert agents[5].realtime_step()
    world.finish_realtime()
    assert time.perf_counter() - t0 < 20.0
    rt = world.rec.extra["realtime"]
    assert rt["commands"] == 30 * sc.n and rt["commands_late"] == 0
    assert rt["robot_ticks_fresh"] == 29 * sc.n and rt["robot_ticks_no_command"] == sc.n
    assert rt["watchdog_stops"] == 0 and rt["stale_fraction"] == 0.0
    assert periods[0] == 0.0 and periods[1:] == pytest.approx([sc.dt + 0.004, sc.dt - 0.004] * 14 + [sc.dt + 0.004])
    assert rt["agent_jitter_ms_max"] == pytest.approx(4.0) and rt["agent_periods"] == 29 * sc.n
    assert world.rec.a["alive"][1:30].all()
    assert all(a.stats.periods == 29 and a.stats.sense_failures == 0 for a in agents)


def test_realtime_held_command_counts_its_trigger_once(tmp_path):
    """A command applied at several ticks (stale: its agent fell behind) records its
    trigger at the first of them only, so τ counts each event once."""
    sc = _load("paper-complete", ["ticks=20"])
    bus, clock, world = _realtime_world(sc, tmp_path)
    agent = bus.transport("rt")
    agent.liveliness_token(keys.alive(0))
    from swarm.app.floor import dummy_telemetry
    tel = dict(dummy_telemetry(sc), tau1=True)
    world.start_realtime()
    for k in range(20):
        world.realtime_tick(k)
        if k in (1, 5, 6):                    # triggered at ticks 1, 5 and 6; held in between
            agent.put(keys.cmd(0), encode("cmd", i=0, k=k, u=[0.1, 0.0], cmd=[0.1, 0.0], tel=tel,
                                          period_s=0.0, seq=(1, 5, 6).index(k) + 1))
    world.finish_realtime()
    trig = world.rec.a["triggered"][:20, 0]
    assert world.rec.a["alive"][2:20, 0].all()              # applied at every tick after the first
    assert np.flatnonzero(trig).tolist() == [2, 6, 7]         # each at the first tick it was applied
    assert world.rec.extra["realtime"]["per_agent"]["stale"][0] == 3 + 12
    assert world.findings.entries() == []


def test_realtime_agent_loop_steps_on_the_world_clock(tmp_path):
    """run_realtime phase-locks to the world's clock: each tick the world opens, the
    agent senses that tick and its command is in before the next one (every robot-tick
    after the first fresh, no late command), and its loop's periods are the world's."""
    from agents.agent import Agent
    K = 25
    sc = _load("paper-complete", [f"ticks={K}"])
    bus = MemoryBus()
    clock = FakeClock(100.0, autojump_threshold_s=2.0)
    from world.world import World
    world = World(sc, bus.transport("rt"), tmp_path, mode="realtime", clock=clock)
    world.start()
    agents = [Agent(sc, i, bus.transport("rt"), clock=clock) for i in range(sc.n)]
    for a in agents:
        a.start(1.0)
    threads = [threading.Thread(target=a.run_realtime, daemon=True) for a in agents]
    for th in threads:
        th.start()
    world.start_realtime()
    for k in range(K):
        world.realtime_tick(k)
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline:            # (real time: the agents' threads answer the clock)
            with world._lock:
                if all(t >= k for t in world._cmd_tick.tolist()):
                    break
            time.sleep(0.001)
    world.finish_realtime()
    world.finish(True)
    for th in threads:
        th.join(10.0)
        assert not th.is_alive()
    rt = world.rec.extra["realtime"]
    assert rt["commands_late"] == 0 and rt["robot_ticks_stale"] == 0
    assert rt["robot_ticks_fresh"] + rt["robot_ticks_no_command"] == K * sc.n    # (tick 0: sensed before it, or not)
    assert rt["robot_ticks_no_command"] <= sc.n
    assert rt["agent_jitter_ms_max"] == pytest.approx(0.0, abs=1e-6)     # every period is the world's dt


def test_realtime_cmd_faults_reach_the_plant(tmp_path):
    """A realtime run's cmd faults act on the robots: agent 0's commands all dropped at
    the world (its robot never moves), agent 1's delayed by 3 ticks (its robot starts
    3 ticks late), agent 2's untouched; each command is counted once, not every tick it is held."""
    from swarm.faults import wiring
    from world.world import World
    sc = _load("paper-complete", ["ticks=20"])
    plan = wiring.load_plan(sc, None, ["drop cmd 1.0 from 0", "delay cmd 3 from 1"])
    bus, clock = MemoryBus(), FakeClock(100.0)
    world = World(sc, bus.transport("rt"), tmp_path, mode="realtime", clock=clock,
                  cmd_faults=wiring.CmdFaults(plan, sc.n))
    world.start()
    agent = bus.transport("rt")
    for i in range(3):
        agent.liveliness_token(keys.alive(i))
    world.start_realtime()
    for k in range(10):
        world.realtime_tick(k)
        if k == 0:
            for i in range(3):
                agent.put(keys.cmd(i), _cmd(sc, i, 0, v=0.1))     # one command each, held
    world.finish_realtime()
    pose = world.rec.a["pose"][:10]
    moved = np.abs(np.diff(pose[:, :, :2], axis=0)).sum(axis=2) > 0   # (tick, robot): moved in the step after
    assert not moved[:, 0].any()                                        # dropped: never applied
    assert moved[:, 2][1:].all() and not moved[:, 2][0]                 # applied from tick 1 (it came after tick 0 opened)
    assert not moved[:3, 1].any() and moved[3:, 1].all()                # delayed: from tick 0 + 3
    c = world.cmd_faults.counts
    assert c["received"] == 3 and c["dropped"] == 1 and c["delayed"] == 1
    world.close()


def test_an_agents_last_command_after_its_exit_at_the_end_is_no_finding(tmp_path):
    """The end of a realtime run: the world puts its end, and an agent's last command can be
    taken after its token is gone (it exits once it has reported).  From an agent alive when
    the end began that is no finding; from one gone before, it is ``from-dead-agent``."""
    sc = _load("paper-complete", ["ticks=40"])
    bus, clock, world = _realtime_world(sc, tmp_path)
    agent = bus.transport("rt")
    tokens = {i: agent.liveliness_token(keys.alive(i)) for i in (0, 1)}
    world.start_realtime()
    for k in range(3):
        world.realtime_tick(k)
        agent.put(keys.cmd(0), _cmd(sc, 0, k))
        agent.put(keys.cmd(1), _cmd(sc, 1, k))
    tokens[1].close()                           # agent 1 leaves before the end

    def on_end(key, payload):                   # (the memory bus delivers inside the world's put)
        tokens[0].close()                       # agent 0 exits at the end ...
        agent.put(keys.cmd(0), _cmd(sc, 0, 3))  # ... and its last command comes after
        agent.put(keys.cmd(1), _cmd(sc, 1, 3))
    world.realtime_tick(3)
    agent.subscribe(keys.CLOCK, on_end)
    world.finish(complete=True)
    found = {(e["kind"], e["key"]) for e in world.findings.entries()}
    assert ("from-dead-agent", keys.cmd(0)) not in found
    assert ("from-dead-agent", keys.cmd(1)) in found
