"""The agent's, the world's and the wire's lockstep internals: the agent's event
wait on its own inboxes, the counts per agent-tick, the launcher's state monitor, the world's timing and batched recording,
one msgpack packer per thread."""

from __future__ import annotations

import threading
import warnings

import numpy as np
import pytest

from swarm import scenario
from swarm.protocol import VERSION, encode
from swarm.transport.inbox import QueueInbox


def _load(name, sets=()):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", scenario.ScenarioWarning)
        return scenario.load(name, list(sets))


class _NullTransport:
    run = "t"

    def put(self, key, payload):
        pass


class _AgentTransport(_NullTransport):
    """What an Agent declares at start: pull inboxes, a world that is alive, its token."""

    def subscribe_pull(self, key, capacity=1024):
        return QueueInbox(capacity)

    def watch_liveliness(self, key, cb, history=True):
        cb(key, True)
        return QueueInbox(1)

    def liveliness_token(self, key):
        return QueueInbox(1)


def test_agent_takes_the_awaited_events_from_its_own_inboxes():
    """Phase 2 waits on the neighbour's own pull subscription, on the agent's thread (no
    callback thread, no condition), and returns once the last announced event is in."""
    from agents.agent import Agent
    from swarm.transport.inbox import QueueInbox
    sc = _load("paper-complete")

    class T(_NullTransport):
        inboxes: dict = {}

        def subscribe_pull(self, key, capacity=1024):
            self.inboxes[key] = QueueInbox(capacity)
            return self.inboxes[key]

        def watch_liveliness(self, key, cb, history=True):
            cb(key, True)
            return QueueInbox(1)

        def liveliness_token(self, key):
            return QueueInbox(1)
    t = T()
    ag = Agent(sc, 0, t)
    ag.start(1.0)
    j1, j2 = ag.nbrs[0], ag.nbrs[1]
    t.inboxes["clock"].push("clock", encode("clock", k=4, t=0.12, phase=1, seqs=[0] * 6, end=False))
    ag._pull_clocks(wait=False)
    ag._note_announced([0, 1, 1, 0, 0, 0], 4)       # agents 1 and 2 announced seq 1 at tick 4
    t.inboxes[f"event/{j1}"].push(f"event/{j1}", encode("event", i=j1, seq=1, k=4))
    late = threading.Timer(0.05, lambda: t.inboxes[f"event/{j2}"].push(f"event/{j2}",
                                                                       encode("event", i=j2, seq=1, k=4)))
    late.start()
    ag._wait_events(4)
    late.join()
    assert ag._awaited is None and not ag._pending and ag.stats.event_wait_timeouts == 0
    assert ag._inbox[j1] == {1: 4} and ag._inbox[j2] == {1: 4}
    assert ag.counts.recv == 3 and ag.counts.handoffs == 3


def test_world_reports_lockstep_timing(tmp_path):
    from test_emulator import run_in_memory
    sc = _load("small-triangle", ["ticks=30"])
    s, _ = run_in_memory(sc, tmp_path)
    lt = s["lockstep_timing"]
    assert lt["ticks"] == 30
    for part in ("phase1", "phase2", "world"):
        assert lt[f"{part}_ms_p50"] > 0 and lt[f"{part}_ms_p90"] >= lt[f"{part}_ms_p50"]
    c = lt["per_agent_tick"]            # what the agents counted over their tick loops
    assert c["agents_counted"] == sc.n and c["link_msgs"] == pytest.approx(c["sent"] + c["received"])
    assert c["sent"] >= 3 and c["received"] >= 3       # sense query, ready, cmd; two clocks, the sense reply
    assert c["handoffs"] == c["received"]                # one per message taken in: no dispatcher on the way
    assert c["wakeups"] >= 0 and c["world_wakeups_per_tick"] >= 0


def test_encode_from_many_threads_gives_packb_bytes():
    """encode keeps one msgpack packer per thread: concurrent encodes never mix up."""
    import msgpack
    out: dict[int, list[bytes]] = {}

    def work(t):
        out[t] = [encode("event", i=t, seq=s, k=s + t) for s in range(2000)]

    threads = [threading.Thread(target=work, args=(t,)) for t in range(4)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    for t, payloads in out.items():
        assert payloads == [msgpack.packb({"v": VERSION, "type": "event", "i": t, "seq": s, "k": s + t},
                                          use_bin_type=True) for s in range(2000)]


@pytest.mark.parametrize("name", ["paper-complete", "meng-chen-ex13"])
def test_world_records_a_backlog_as_tick_by_tick(tmp_path, name):
    """The world's batched recording of the controls equals recording them tick by tick,
    including ticks where some agents sent nothing, for any controller's telemetry."""
    from swarm import control
    from world.world import World
    sc = _load(name, ["ticks=40"])
    spec = control.of(sc)
    rng = np.random.default_rng(3)

    class _T:
        run = "t"

        def put(self, key, payload):
            pass

    value = {"flag": lambda: bool(rng.random() < 0.3), "scalar": lambda: float(rng.choice([np.inf, rng.random()])),
             "vector": lambda: rng.normal(size=sc.dim).tolist(), "counter": lambda: int(rng.integers(9))}

    def cmds_of(k):
        out = {}
        for i in range(sc.n):
            if (i + k) % 7 == 0:
                continue                                 # agent i sent no cmd at tick k
            out[i] = {"u": rng.normal(size=sc.dim).tolist(), "tel": {f.name: value[f.kind]() for f in spec.telemetry}}
        return out

    ticks = [(k, cmds_of(k)) for k in range(35)] + [(35, {})]
    one, batch = World(sc, _T(), tmp_path / "a"), World(sc, _T(), tmp_path / "b")
    for k, cmds in ticks:
        one._record_control(k, cmds)
    batch._backlog = list(ticks)
    batch._record_backlog()
    assert batch._backlog == []
    recorded = [f.array for f in spec.telemetry if f.kind != "counter"]
    assert len(recorded) >= 4
    for arr in recorded + ["u", "alive"]:
        assert np.array_equal(one.rec.a[arr], batch.rec.a[arr]), arr
        assert one.rec.a[arr][:35].any(), arr
    assert not batch.rec.a["alive"][35].any() and batch.rec.a["alive"][:35].any()


def test_a_clock_the_world_is_past_is_skipped_not_a_sensing_dropout():
    """With sense faults in the plan, a sense reply newer than the clock (a backlog
    after a freeze) skips the tick: no dropout ready for a tick the world closed, so
    the next clock does not find that tick overtaken."""
    from agents.agent import Agent, AgentOptions
    sc = _load("paper-complete")

    class T(_AgentTransport):
        puts: list = []

        def put(self, key, payload):
            self.puts.append(key)

        def get(self, key, payload=b"", timeout_s=1.0):
            return [encode("sense", i=0, k=9, p=[0.0, 0.0], theta=0.0, r=[[1.0, 0.0]] * 5)]
    t = T()
    ag = Agent(sc, 0, t, options=AgentOptions(sense_faulty=True))
    ag.start(1.0)
    assert ag.phase1(4, [0] * 6) is False
    assert "ready/0" not in t.puts and ag._phase1_tick == -1 and ag.stats.sense_dropouts == 0


def test_an_event_ahead_of_the_clocks_taken_in_takes_its_clock_in_first():
    """After a backlog (a freeze), a neighbour's event may be pulled before the clock
    that came ahead of it on the wire (another channel): the agent takes the clocks in
    and accepts the event, instead of rejecting it as implausible."""
    from agents.agent import Agent
    from swarm.transport.inbox import QueueInbox
    sc = _load("paper-complete")

    class T(_NullTransport):
        inboxes: dict = {}

        def subscribe_pull(self, key, capacity=1024):
            self.inboxes[key] = QueueInbox(capacity)
            return self.inboxes[key]

        def watch_liveliness(self, key, cb, history=True):
            cb(key, True)
            return QueueInbox(1)

        def liveliness_token(self, key):
            return QueueInbox(1)
    t = T()
    ag = Agent(sc, 0, t)
    ag.start(1.0)
    j = ag.nbrs[0]
    t.inboxes["clock"].push("clock", encode("clock", k=4, t=0.12, phase=1, seqs=[0] * 6, end=False))
    ag._pull_clocks(wait=False)
    seqs = [0] * 6
    seqs[j] = 1
    t.inboxes["clock"].push("clock", encode("clock", k=30, t=0.9, phase=1, seqs=seqs, end=False))
    t.inboxes[f"event/{j}"].push(f"event/{j}", encode("event", i=j, seq=2, k=30))
    ag._drain_events()
    assert ag._clock_check.tick == 30 and ag._inbox[j] == {2: 30}
    assert not ag.findings.entries()


def test_the_world_answers_a_sense_query_sent_ahead_as_it_opens_that_tick(tmp_path):
    """An agent sends tick k + 1's sense query with its cmd of tick k: the world holds
    it and answers it with tick k + 1's positions as it opens that tick.  A query
    for the open tick, one not marked ahead and one further ahead are answered at
    once, with the open tick's; the held query of an agent the world does not wait
    for at that tick (frozen) and what is held when the run ends get no reply."""
    import msgpack
    from swarm.transport import MemoryBus
    from world.world import World
    sc = _load("paper-complete", ["ticks=20"])
    bus = MemoryBus()
    world = World(sc, bus.transport("t"), tmp_path)
    world.start()
    agent = bus.transport("t")

    def q(k, **kw):
        return encode("sense_q", i=0, k=k, nbrs=[1, 2], **kw)

    def ask(payload, out):
        th = threading.Thread(target=lambda: out.extend(agent.get("sense/0", payload, timeout_s=10.0)))
        th.start()
        return th

    world._snapshot(3, record=False)
    world._answer_asked([True] * sc.n)                 # tick 3 open, waiting for everyone
    early: list = []
    th = ask(q(4, ahead=True), early)
    for now in (q(3, ahead=True), q(4), q(6, ahead=True)):
        assert msgpack.unpackb(agent.get("sense/0", now)[0])["k"] == 3
    p3 = msgpack.unpackb(agent.get("sense/0", q(3))[0])["p"]
    th.join(0.2)
    assert th.is_alive() and early == []               # held: tick 4 is not open
    world.phys.step(np.full((sc.n, 2), 0.1), np.ones(sc.n, dtype=bool))
    world._snapshot(4, record=False)
    world._answer_asked([True] * sc.n)                 # (run_lockstep: as it opens the tick, for whom it waits)
    th.join(5.0)
    m = msgpack.unpackb(early[0])
    assert m["k"] == 4 and early == agent.get("sense/0", q(4)) and world._senses_ahead == 1
    assert m["p"] != p3 and m["p"] == world._plist[0]   # tick 4's positions, after the step
    frozen: list = []
    th = ask(q(5, ahead=True), frozen)
    th.join(0.2)
    world._snapshot(5, record=False)
    world._answer_asked([False] + [True] * (sc.n - 1))   # agent 0 is not waited for (frozen by the plan)
    th.join(5.0)
    assert not th.is_alive() and frozen == [] and world._senses_ahead == 1
    late: list = []
    th = ask(q(6, ahead=True), late)
    th.join(0.2)
    assert agent.get("sense/0", q(5, ahead=True), timeout_s=0.05) == []   # (open, not waiting for 0: none)
    world._alive_at_end = world.alive.tolist()         # the end begins (World.finish)
    world._answer_asked()
    th.join(5.0)
    assert not th.is_alive() and late == [] and world._senses_ahead == 1
    world.close()


def test_an_agent_takes_the_reply_it_asked_ahead_for_only_for_that_tick_and_only_in_time():
    """After its cmd of tick k an agent sends tick k + 1's query (``ahead``); on clock
    k + 1 it takes that reply without asking again.  A reply it takes after half
    the phase timeout (the world may have timed it out and moved on) is not
    trusted: it asks again, as for a clock it had not asked ahead for."""
    import msgpack
    from agents.agent import Agent
    from swarm.clock import FakeClock
    sc = _load("paper-complete")

    def sense(k):
        return encode("sense", i=0, k=k, p=[0.1, 0.2], theta=0.0, r=[[0.5 * (j + 1), 0.3] for j in range(5)])

    class Pending:
        def __init__(self, k):
            self.k = k

        def result(self):
            return [sense(self.k)]

    class T(_AgentTransport):
        def __init__(self):
            self.gets, self.asks = [], []

        def get(self, key, payload=b"", timeout_s=1.0):
            m = msgpack.unpackb(payload)
            self.gets.append((m["k"], m.get("ahead", False)))
            return [sense(m["k"])]

        def get_async(self, key, payload=b"", timeout_s=1.0):
            m = msgpack.unpackb(payload)
            self.asks.append((m["k"], m.get("ahead", False)))
            return Pending(m["k"])
    t, clock = T(), FakeClock(10.0)
    ag = Agent(sc, 0, t, clock=clock)
    ag.start(1.0)
    seqs = [0] * sc.n
    assert ag.phase1(4, seqs) and t.gets == [(4, False)]      # nothing asked ahead yet: it asks
    ag.phase2(4, seqs)
    assert t.asks == [(5, True)]                              # with its cmd: tick 5's query
    assert ag.phase1(5, seqs) and t.gets == [(4, False)]      # taken, not asked again
    ag.phase2(5, seqs)
    assert t.asks == [(5, True), (6, True)]
    clock.advance(0.6 * sc.emulator["phase_timeout_s"])      # the clock of tick 6 comes late
    assert ag.phase1(6, seqs) and t.gets == [(4, False), (6, False)]
    ag.phase2(6, seqs)
    assert ag.phase1(9, seqs) and t.gets[-1] == (9, False)    # asked for 7, acting on 9: asks for 9
    assert ag.stats.sense_failures == 0 and ag.findings.entries() == []
