"""The agent process: one robot's controller with only local state.

It runs the scenario's controller for its id (an
:class:`swarm.control.AgentControl` from :func:`swarm.control.of`, the step the
reference simulator runs), which holds its neighbours, parameters, memories
and buffer of past senses; this shell knows the controller only through that
interface.  It subscribes only to ``clock`` and its neighbours'
``event/<j>``, senses through the world's ``sense/<i>`` queryable, and
publishes ``event/<i>``, ``ready/<i>`` and ``cmd/<i>`` (the input, the
command and the controller's telemetry; at the end, its report on
``stats/<i>``); keys and messages are :mod:`swarm.protocol`'s, time is its
injected :class:`swarm.clock.Clock`.

Lockstep (docs/architecture.md): on ``clock`` phase 1 it senses, tests its
trigger, publishes its event and ``ready``; on phase 2 it waits for the
events the clock announces (unless the fault plan says they will not arrive
by now), applies them, updates the controller and sends ``cmd``.
With ``event_latency = d ≥ 1`` there is one phase per tick and events of
tick k are applied at tick k + d.  Realtime: its own loop at 1/dt
(:meth:`Agent.realtime_step`, one period at a time).
"""

from __future__ import annotations

import logging
import queue
import threading
from dataclasses import dataclass
from typing import Any, Callable, Protocol

from swarm import control
from swarm.clock import WALL, Clock
from swarm.paper.plant import si_to_unicycle_one
from swarm.protocol import Codec, encode, keys
from swarm.protocol.integrity import RATE_LIMIT_HZ, ClockCheck, Findings, seq_follows
from swarm.protocol.schemas import FAULT_LOG_MAX, INTEGRITY_MAX
from swarm.transport.counts import thread_switches

log = logging.getLogger("swarm.agent")

#: How many ticks past the newest clock heard an event may be (lockstep, realtime):
#: an event's clock comes before it, on the same link.
EVENT_AHEAD_TICKS = {False: 2, True: 3}
#: How many seqs past the newest the clock announced an event may be (lockstep).
EVENT_AHEAD_SEQS = 2
#: Capacity of the agent's pull subscriptions (samples): its clocks (2 a tick; a frozen agent
#: finds its backlog there) and each neighbour's events (at most one a tick).  A full Zenoh
#: channel makes the session's one receive thread wait, and then nothing reaches the agent
#: (its clock, its sense reply, the router's keep-alives) while its thread waits elsewhere
#: (for the clock, a sense reply): so a channel holds 4 s of a flood at the router's rate
#: limit per link (a Zenoh channel grows as it fills; an empty one costs nothing).
CLOCK_INBOX = EVENT_INBOX = int(4 * RATE_LIMIT_HZ)

#: ``arrival_tick(sender, seq, sent_tick) -> tick or None``: when the fault plan
#: lets event (sender, seq) reach this agent (None: never).  No faults: sent_tick.
ArrivalOracle = Callable[[int, int, int], "int | None"]


class WorldLost(RuntimeError):
    """The world process vanished."""


#: How long the world's token may be gone before the agent takes the world for lost:
#: a session that comes back (this agent was frozen past its lease, the router was
#: unreachable for a while) brings the token back within it.
WORLD_LOST_GRACE_S = 3.0

#: What :meth:`Agent._sense` returns for a clock ahead of the world.
AHEAD: Any = type("Ahead", (), {"__repr__": lambda self: "AHEAD"})()
#: What :meth:`Agent._sense` returns for a clock the world is already past (a backlog:
#: the agent was frozen or late): the tick is skipped, and is not a sensing dropout.
STALE: Any = type("Stale", (), {"__repr__": lambda self: "STALE"})()


@dataclass(frozen=True)
class AgentOptions:
    """How the process around the controller treats its senses (from the fault plan:
    :func:`swarm.faults.wiring.agent_faults`)."""

    sense_delay_max_ticks: int = 0   #: a sense reply may be this many ticks old (stacked sense delays)
    sense_faulty: bool = False       #: the plan has sense faults: an empty reply is a dropout, not a retry


class FaultSource(Protocol):
    """What the agent reports of the fault layer it talks through."""

    counters: Any                    #: a FaultCounters (``to_dict()``)

    def fault_log(self) -> list[dict]: ...


#: The fields of a fault log entry an agent reports (``stats``' ``fault_log``).
_FAULT_FIELDS = ("tick", "channel", "sender", "receiver", "seq", "action", "delay_ticks", "delay_ms", "copies")


class MessageCounts:
    """What the agent's thread sent and took in (link messages), how many thread hand-offs
    the messages it took in made on their way to it (an inbox's ``hops``: 1 from a Zenoh
    channel, 2 through the fault layer's dispatcher; a sense reply 1), and the voluntary
    context switches of all of the process's threads (wake-ups) since :meth:`begin`."""

    __slots__ = ("sent", "recv", "handoffs", "_base")

    def __init__(self) -> None:
        self.sent = self.recv = self.handoffs = 0
        self._base: tuple | None = None

    def received(self, inbox, n: int = 1) -> None:
        self.recv += n
        self.handoffs += (1 if inbox is None else inbox.hops) * n

    def begin(self) -> None:
        """Count from now (the first clock): the tick loop's share only."""
        if self._base is None:
            self._base = (self.sent, self.recv, self.handoffs) + thread_switches()

    def report(self) -> dict[str, int]:
        """The counts since :meth:`begin` (``lockstep_*`` entries of the agent's stats)."""
        if self._base is None:
            return {}
        s0, r0, h0, v0, i0, _ = self._base
        v, inv, threads = thread_switches()
        out = {"lockstep_sent": self.sent - s0, "lockstep_recv": self.recv - r0,
               "lockstep_handoffs": self.handoffs - h0, "lockstep_threads": threads}
        if v >= 0 and v0 >= 0:
            out.update(lockstep_wakeups=v - v0, lockstep_preemptions=inv - i0)
        return out



@dataclass
class AgentStats:
    ticks: int = 0
    events_published: int = 0
    events_applied: int = 0
    event_wait_timeouts: int = 0
    sense_failures: int = 0
    sense_dropouts: int = 0
    out_of_range: int = 0
    periods: int = 0          #: realtime loop periods measured (each is sent with its cmd)


class Agent:
    """Agent ``i`` of scenario ``sc`` talking through ``transport``.

    ``arrival`` is the fault plan's oracle (see :data:`ArrivalOracle`);
    ``on_tick(k)`` is called at the start of each phase (the fault layer uses it
    to release delayed messages); ``sense_lost(k)``: the plan drops tick k's
    sense; ``faults``: the fault layer whose counters and log the end-of-run
    report carries; ``clock``: time for deadlines and the realtime loop.
    """

    def __init__(self, sc, i: int, transport, *, arrival: ArrivalOracle | None = None,
                 on_tick: Callable[[int], None] | None = None,
                 sense_lost: Callable[[int], bool] | None = None,
                 options: AgentOptions = AgentOptions(), faults: FaultSource | None = None,
                 clock: Clock = WALL, codec: Codec | None = None):
        if not 0 <= i < sc.n:
            raise ValueError(f"agent id {i} outside 0..{sc.n - 1} for scenario {sc.name}")
        self.sc = sc
        self.i = i
        self.t = transport
        self.options = options
        self.faults = faults
        self.clock = clock
        self.codec = codec or Codec.for_scenario(sc)
        self._k_sense, self._k_event, self._k_ready = keys.sense(i), keys.event(i), keys.ready(i)
        self._k_cmd, self._k_stats = keys.cmd(i), keys.stats(i)
        self.ctl = control.of(sc).agent(sc, i)
        self.nbrs = list(self.ctl.nbrs)               # whom it senses, in the controller's order
        self.arrival = arrival or (lambda j, s, k: k)
        self.on_tick = on_tick or (lambda k: None)
        self.sense_lost = sense_lost or (lambda k: False)
        self._dropout = False
        self._theta = float(sc.initial_pose[i, 2]) if sc.unicycle else 0.0
        self._last_r: dict[int, list[float]] = {}     # slot -> last seen r_ij (range limits)
        self._last_full: list | None = None           # the last reply's rows when all were seen
        self._clock_check = ClockCheck(sorted({i, *self.nbrs}), two_phase=sc.event_latency == 0)
        self._clock_lock = threading.Lock()
        self.findings = Findings(f"agent {i}", tick=lambda: self._clock_check.tick)
        self.dec = self.codec.decoder(f"agent {i}", self.findings)
        self.stats = AgentStats()
        self.seq = 0
        self._period = 0.0                            # realtime: the last loop period [s]
        self._last_step: float | None = None
        self._clocks: "queue.SimpleQueue[dict | None]" = queue.SimpleQueue()   # clocks checked, to act on
        self._clock_inbox = None                      # the clock's pull subscription (start)
        self._event_inboxes: list = []                # each neighbour's events' pull subscription
        self.counts = MessageCounts()
        self._ticks_heard = 0                         # realtime: clocks that opened a tick
        self._ahead: list[dict] = []                  # clocks taken from the queue, to act on next
        self._skipped: dict | None = None             # the newest clock the last _next_clock passed over
        self._cond = threading.Condition()
        self._inbox: dict[int, dict[int, int]] = {j: {} for j in self.nbrs}   # j -> seq -> tick
        self._slot = {j: a for a, j in enumerate(self.nbrs)}
        # Seqs received from j (-> the tick of the first copy) above _floor[j], the newest
        # seq the controller has applied from j: anything at or below it can change
        # nothing (the controller keeps the newest memory), so it holds only events in
        # flight and stays small.  _others: further ticks heard for one seq (a conflict).
        self._received: dict[int, dict[int, int]] = {j: {} for j in self.nbrs}
        self._others: dict[tuple[int, int], list[int]] = {}
        self._floor = {j: 0 for j in self.nbrs}
        self._pending: dict[tuple[int, int], int] = {}     # announced, not yet received -> its tick
        self._expect: dict[int, dict[int, int]] = {j: {} for j in self.nbrs}   # announced, not applied -> tick
        self._announced = {j: 0 for j in self.nbrs}
        self._last_event = {j: (0, 0) for j in self.nbrs}   # newest (seq, tick) applied from j
        self._duplicates = 0          # events heard again, as they were (the fault plan's are subtracted)
        self._ended_at: int | None = None      # realtime: the tick of an end that may be forged
        self._realtime = False                 # (set by the realtime loop, or make_agent)
        self._awaited: set[tuple[int, int]] | None = None   # (sender, seq) _wait_events waits for
        self._world_alive = threading.Event()
        self._world_lost = threading.Event()
        self._world_seen = 0          # appearances of the world's token (under _cond)
        self._world_here = False
        self._handles: list = []
        self._fired = False
        self._phase1_tick = -1
        self._done_tick = -1       # the last tick whose cmd went out
        self._world_k = -1         # the world's tick in the last sense reply older than its clock
        self._first_seq_sync = True
        self._unseen = False       # the last sense lacked a neighbour never seen (range limit)
        self._asked: tuple[int, Any, float] | None = None   # (tick, replies, time): the sense query sent with the last cmd
        self._ask_timeout_s = 2 * sc.emulator["phase_timeout_s"] + 1.0   # (the world may wait a phase for the others)
        self._ask_fresh_s = 0.5 * sc.emulator["phase_timeout_s"]         # (well before the world times it out)

    # -- what comes in -----------------------------------------------------------
    # The clock and the neighbours' events are pulled by the agent's own thread from
    # its pull subscriptions (:meth:`_pull_clocks`, :meth:`_drain_events`), which run
    # _on_clock and _on_event; only the world's liveliness comes on a transport thread.

    def _on_clock(self, key: str, payload: bytes) -> None:
        m = self.dec.decode("clock", payload, key)
        if m is None:
            return
        with self._clock_lock:
            deliver, why = self._clock_check.check(m, payload)
        if why is not None:
            self.findings.add(why, key, m["k"])
        if deliver:
            self._clocks.put(m)
            self._ticks_heard += 1

    def _on_event(self, key: str, payload: bytes) -> None:
        j = self.codec.index(key, "event")
        if j is None:
            self.dec.reject(key, "key")
            return
        m = self.dec.decode("event", payload, key, sender=j)
        if m is None or j not in self._inbox:
            return
        seq, k = m["seq"], m["k"]
        cc = self._clock_check
        realtime = self._realtime or bool(cc.realtime)
        if self._ahead_of_clocks(j, seq, k, realtime):
            # An event's clock comes before it on the wire, but on a channel of its own:
            # after a backlog (a freeze) it may still wait there.  Take the clocks in.
            self._pull_clocks(wait=False)
            realtime = self._realtime or bool(cc.realtime)
        if k > cc.tick + EVENT_AHEAD_TICKS[realtime]:
            self.findings.add("implausible-tick", key, k)
            return
        with self._cond:
            s0, k0 = self._last_event[j]
            ann = None if realtime else cc.announced(j)
            if not seq_follows(s0, k0, seq, k) or (ann is not None and seq > ann + EVENT_AHEAD_SEQS):
                self.findings.add("implausible-seq", key, k)
                return
            received = self._received[j]
            first = received.get(seq)
            if first is not None:
                others = self._others.get((j, seq), ())
                if first == k or k in others:
                    self._duplicates += 1
                    return              # a duplicate: applied once
                self.findings.add("conflict", key, k)
                if len(others) < 3:
                    self._others.setdefault((j, seq), []).append(k)
            elif seq > self._floor[j]:
                received[seq] = k
                self._inbox[j][seq] = k
            # else: a duplicate of an applied event, or a late one overtaken by a
            # newer: nothing to apply, but it is no longer awaited
            sent = self._pending.get((j, seq))
            if sent is None or (k <= sent or seq <= self._floor[j]):
                self._pending.pop((j, seq), None)
                awaited = self._awaited
                if awaited:
                    awaited.discard((j, seq))
                    if not awaited:
                        self._cond.notify_all()     # wake the waiter once, when its last event is in

    def _ahead_of_clocks(self, j: int, seq: int, k: int, realtime: bool) -> bool:
        """Whether event (j, seq, k) is further ahead of the newest clock taken in than
        an event can be (its tick, or, in lockstep, its seq past the announced one)."""
        cc = self._clock_check
        if k > cc.tick + EVENT_AHEAD_TICKS[realtime]:
            return True
        ann = None if realtime else cc.announced(j)
        return ann is not None and seq > ann + EVENT_AHEAD_SEQS

    def _on_world(self, key: str, alive: bool) -> None:
        with self._cond:
            if alive:
                self._world_seen += 1
                self._world_here = True
                self._world_alive.set()
                return
            if not self._world_alive.is_set() or not self._world_here:
                return
            self._world_here = False
            seen = self._world_seen
        threading.Thread(target=self._confirm_world_lost, args=(seen,), name=f"agent-{self.i}-world",
                         daemon=True).start()

    def _confirm_world_lost(self, seen: int) -> None:
        """The world's token vanished: the world is lost unless it is back within the grace."""
        self.clock.sleep(WORLD_LOST_GRACE_S)
        with self._cond:
            if self._world_here or self._world_seen != seen:
                return                  # it came back (our session was away, not the world)
        log.info("agent %d: the world's token has been gone for %.0f s", self.i, WORLD_LOST_GRACE_S)
        self._world_lost.set()
        self._clocks.put(None)
        if self._clock_inbox is not None:
            self._clock_inbox.close()       # (wakes the agent's thread if it waits for a clock)
        with self._cond:
            self._cond.notify_all()

    # -- set-up ----------------------------------------------------------------

    def start(self, timeout_s: float) -> None:
        """Subscribe, declare presence, wait (bounded) for the world."""
        self._clock_inbox = self.t.subscribe_pull(keys.CLOCK, CLOCK_INBOX)
        self._handles.append(self._clock_inbox)
        self._event_inboxes = [self.t.subscribe_pull(keys.event(j), EVENT_INBOX) for j in self.nbrs]
        self._handles.extend(self._event_inboxes)
        self._handles.append(self.t.watch_liveliness(keys.ALIVE_WORLD, self._on_world, history=True))
        self._handles.append(self.t.liveliness_token(keys.alive(self.i)))
        if not self._world_alive.wait(timeout_s):
            raise TimeoutError(f"agent {self.i}: no world on run {self.t.run!r} within {timeout_s:.0f} s "
                               "(is `swarm world` running and reachable at the endpoint?)")

    def _pull_clocks(self, wait: bool) -> None:
        """Check the clocks that came (:meth:`_on_clock`); with ``wait``, until one is
        to act on, or the world is lost (None is queued)."""
        inbox, counts = self._clock_inbox, self.counts
        while True:
            item = inbox.try_recv()
            while item is not None:
                counts.received(inbox)
                self._on_clock(*item)
                item = inbox.try_recv()
            if not wait or not self._clocks.empty():
                return
            item = inbox.recv()           # (then the backlog behind it: after a freeze, all of it)
            if item is None:              # closed: the world is lost (or the agent closes)
                self._clocks.put(None)
                return
            counts.received(inbox)
            self._on_clock(*item)

    def _drain_events(self) -> None:
        """Take in the neighbours' events that came (:meth:`_on_event`)."""
        counts = self.counts
        for inbox in self._event_inboxes:
            item = inbox.try_recv()
            while item is not None:
                counts.received(inbox)
                self._on_event(*item)
                item = inbox.try_recv()

    def _wait_for_event(self, j: int, timeout_s: float) -> None:
        """Wait (at most ``timeout_s``) for an event from neighbour j and take it in."""
        if self.clock is not WALL:       # a test's clock: its time moves when waited on
            with self._cond:
                self.clock.wait(self._cond, timeout_s)
            return
        inbox = self._event_inboxes[self._slot[j]]
        item = inbox.recv(timeout_s)
        if item is not None:
            self.counts.received(inbox)
            self._on_event(*item)

    # -- one tick ----------------------------------------------------------------

    def _sense(self, k: int):
        """Tick k's sense (p_i, θ_i, r), or None (dropout, failure), or :data:`STALE`
        (the world's reply is newer than the clock), or :data:`AHEAD`: the world's reply
        is older than the clock, which the world did not open (the world opens a tick
        before its clock goes out)."""
        q = encode("sense_q", i=self.i, k=k, nbrs=self.nbrs)
        now = self.clock.now
        deadline = now() + self.sc.emulator["phase_timeout_s"]
        oldest = k - self.options.sense_delay_max_ticks
        asked, self._asked = self._asked, None
        # The reply to the query sent with the last cmd came as the world opened tick k.
        # Taken late (the world may have timed this agent out and moved on), ask again.
        early = asked is not None and asked[0] == k and now() - asked[2] <= self._ask_fresh_s
        while now() < deadline and not self._world_lost.is_set():
            if early:
                replies = asked[1].result()
            else:
                replies = self.t.get(self._k_sense, q, timeout_s=max(0.05, deadline - now()))
                self.counts.sent += 1
            self.counts.received(None, len(replies))
            if not replies and self.options.sense_faulty:
                return None               # the fault layer has no reply for this tick: a dropout
            if len(replies) > 1 and len(set(replies)) > 1:
                self.findings.add("conflict", self._k_sense, k)     # another queryable answers too
            behind = None
            for reply in replies:
                m = self.dec.decode("sense", reply, self._k_sense, sender=self.i)
                if m is not None and m["k"] > k:
                    return STALE          # this clock is stale (we were frozen): skip the tick
                if m is None:
                    continue
                if m["k"] < oldest:       # (an older reply than that only comes from a sense-delay fault)
                    behind = m["k"]
                    continue
                parsed = self._parse_sense(m)
                if parsed is None:
                    if self._unseen:
                        return None       # a neighbour never seen yet (range limit): a dropout
                    continue
                with self._clock_lock:
                    self._clock_check.confirm(k)
                return parsed
            if behind is not None and not early:
                self._world_k = behind
                return AHEAD
            early = False                 # (no reply of tick k to the early query: ask now)
        self.stats.sense_failures += 1
        self.findings.add("sense-failure", self._k_sense, k)
        return None

    def _parse_sense(self, m: dict) -> tuple[list, float, list] | None:
        """(p_i, θ_i, r) from a decoded sense reply (the decoder checked the rows and made
        them floats); None (counted) if it has not one row per neighbour, or if a neighbour
        out of range has never been seen (``_unseen``)."""
        self._unseen = False
        p, rows = m["p"], m["r"]
        if len(rows) != len(self.nbrs):
            self.dec.reject(self._k_sense, "shape")
            return None
        if None not in rows:                        # every neighbour seen (the usual case)
            self._last_full = rows                  # last seen rows (for a later range limit)
            return p, float(m["theta"]), rows
        if self._last_full is not None:
            self._last_r.update(enumerate(self._last_full))
            self._last_full = None
        r = list(rows)
        # A neighbour out of sensing range (a null row): keep its last seen relative
        # position; never seen yet, the tick is a dropout.
        for s_, x in enumerate(r):
            if x is None:
                self.stats.out_of_range += 1
                if s_ not in self._last_r:
                    self._unseen = True
                    return None
                r[s_] = self._last_r[s_]
            else:
                self._last_r[s_] = x
        return p, float(m["theta"]), r

    def _note_announced(self, seqs: list, k: int) -> None:
        """Record events the clock announces (sender j, seq s, sent at tick k or, when a
        ready came late, before it)."""
        ann, received, pending, n = self._announced, self._received, self._pending, len(seqs)
        with self._cond:
            for j in self.nbrs:
                s = seqs[j] if j < n else 0
                a = ann[j]
                if type(s) is not int or s <= a:
                    continue                     # nothing new from j (or not a seq)
                expect = self._expect[j]
                for new in range(max(a, self._floor[j]) + 1, s + 1):
                    expect[new] = k
                    if new not in received[j] or self._pick(j, new, k) is None:
                        pending[(j, new)] = k
                ann[j] = s

    def _pick(self, j: int, s: int, hi: int) -> int | None:
        """(lock held) The tick of the copy of event (j, s) to apply, the clock having
        announced it by tick ``hi``: the one at ``hi``, else the first heard before it;
        None if none was (a copy from after it cannot be the announced event)."""
        first = self._received[j].get(s)
        others = self._others.get((j, s))
        if not others:
            return first if first is not None and first <= hi else None
        ticks = [first, *others]
        if hi in ticks:
            return hi
        return next((t for t in ticks if t <= hi), None)

    def _wait_events(self, k: int) -> None:
        """Wait (bounded) for the announced events due by tick k."""
        d = self.sc.event_latency
        deadline = self.clock.now() + self.sc.emulator["phase_timeout_s"]
        while True:
            self.on_tick(k)                    # the fault layer releases what is due by now
            self._drain_events()
            with self._cond:
                due = []
                for (j, s), sent in list(self._pending.items()):
                    arr = self.arrival(j, s, sent)
                    if arr is None:
                        del self._pending[(j, s)]      # the plan drops it: stale memory
                    elif max(arr, sent + d) <= k:
                        due.append((j, s))
                if not due or self._world_lost.is_set():
                    self._awaited = None
                    return
                left = deadline - self.clock.now()
                if left <= 0:
                    self._awaited = None
                    self.stats.event_wait_timeouts += 1
                    self.findings.add("event-wait-timeout", keys.event(due[0][0]), k)
                    log.warning("agent %d: tick %d: events %s did not arrive in time; going on with stale memory",
                                self.i, k, due[:4])
                    for key in due:
                        self._pending.pop(key, None)
                    return
                self._awaited = set(due)
            self._wait_for_event(due[0][0], min(left, 0.05))

    def _apply_events(self, k: int) -> None:
        """Apply received events whose tick + latency ≤ k, oldest first; in lockstep only
        those the clock announced, as it announced them (an event the world never
        announced is never applied)."""
        d = self.sc.event_latency
        lockstep = not (self._realtime or self._clock_check.realtime)
        items = []
        with self._cond:
            for j, box in self._inbox.items():
                if not box:
                    continue
                expect = self._expect[j]
                for s, t in list(box.items()):
                    if lockstep:
                        hi = expect.get(s)
                        t = None if hi is None else self._pick(j, s, hi)
                        if t is None:
                            continue
                    if t + d <= k:
                        items.append((j, s, t))
                        del box[s]
        if not items:
            return
        ctl = self.ctl
        for j, s, t in sorted(items, key=lambda x: (x[1], x[0])):
            if ctl.apply_events(j, s, t):
                self.stats.events_applied += 1
            if s > self._last_event[j][0]:
                self._last_event[j] = (s, t)
        with self._cond:                 # forget what the controller has now seen past
            for j in {j for j, _, _ in items}:
                w = ctl.newest_seq(j)
                if w > self._floor[j]:
                    self._floor[j] = w
                    self._received[j] = {s: t for s, t in self._received[j].items() if s > w}
                    self._expect[j] = {s: t for s, t in self._expect[j].items() if s > w}
                    if self._others:
                        self._others = {key: v for key, v in self._others.items() if key[0] != j or key[1] > w}

    def _put(self, key: str, payload: bytes) -> None:
        self.counts.sent += 1
        self.t.put(key, payload)

    def _publish_event(self, fired: bool, k: int) -> None:
        """A trigger is an event {i, seq, k} for the neighbours, except at tick 0, where
        every agent triggers and takes its memories from its own sense (so all know).
        A fresh controller after tick 0 (a restarted agent) publishes its first trigger:
        its neighbours' memory of it is older than its own."""
        if fired and (self.ctl.started or k > 0):
            self.seq += 1
            self._put(self._k_event, encode("event", i=self.i, seq=self.seq, k=k))
            self.stats.events_published += 1

    def phase1(self, k: int, seqs: list) -> bool:
        """Sense, test the trigger, publish event and ready.  Returns False if sensing failed."""
        self.on_tick(k)
        self._drain_events()
        if self._first_seq_sync:
            # A restarted agent continues its predecessor's seq numbering, and waits
            # for no event older than its first tick (it takes fresh memories).
            self.seq = max(self.seq, int(seqs[self.i]) if self.i < len(seqs) else 0)
            for j in self.nbrs:
                if j < len(seqs) and isinstance(seqs[j], int):
                    self._announced[j] = max(self._announced[j], seqs[j])
            self._first_seq_sync = False
        self._note_announced(seqs, k - 1)
        self._dropout = False
        sensed = None if self.sense_lost(k) else self._sense(k)
        if sensed is AHEAD:
            self._clock_ahead(k)
            return False
        if sensed is STALE:
            return False                # (not a dropout: no ready for a tick the world closed)
        if sensed is None and self.options.sense_faulty:
            # Sensing dropout (fault plan): no trigger test, no new input; hold the
            # applied input and say so, so the round goes on.
            self._dropout, self._fired, self._phase1_tick = True, False, k
            self.stats.sense_dropouts += 1
            self._put(self._k_ready, encode("ready", i=self.i, k=k, triggered=False, seq=self.seq))
            return True
        if sensed is None:
            return False
        p, theta, r = sensed
        self._theta = theta
        self.ctl.sense(k, p, r)
        if self.sc.event_latency >= 1:
            self._wait_events(k)
            self._apply_events(k)
        fired = bool(self.ctl.trigger().triggered)
        self._publish_event(fired, k)
        self._put(self._k_ready, encode("ready", i=self.i, k=k, triggered=fired, seq=self.seq))
        self._fired, self._phase1_tick = fired, k
        return True

    def _clock_ahead(self, k: int) -> None:
        """Clock k was not the world's (the world is at ``_world_k``): count it, go back
        to the world's clock, forget what that clock announced."""
        self.findings.add("clock-ahead", keys.CLOCK, k)
        log.warning("agent %d: a clock of tick %d, the world at tick %d: not the world's; ignored",
                    self.i, k, self._world_k)
        with self._clock_lock:
            again = self._clock_check.resync(self._world_k)
        for m in again:
            self._clocks.put(m)      # (the world's clocks that came while that one was taken)
        c = self._skipped
        if c is not None and c["k"] <= self._world_k:
            self._ahead.insert(0, c)     # the world's clock that this one overtook: act on it
        self._skipped = None
        with self._cond:
            for j in self.nbrs:
                self._announced[j] = self._floor[j]
                self._expect[j] = {}
            self._pending.clear()

    def phase2(self, k: int, seqs: list) -> None:
        """Apply this tick's events, update the control, filter, send the command."""
        if self._phase1_tick != k:
            return                      # missed phase 1 (e.g. frozen): the world timed us out
        if self.sc.event_latency == 0:
            self.on_tick(k)
            self._drain_events()
            self._note_announced(seqs, k)
            self._wait_events(k)
            self._apply_events(k)
        self._done_tick = k
        if self._dropout:
            self._send_held(k)
            return
        self._put(self._k_cmd, self._command(k))
        self.stats.ticks += 1
        self._ask_ahead(k + 1)

    def _ask_ahead(self, k: int) -> None:
        """Send tick k's sense query with the cmd that lets the world open it: the world
        answers it as it opens tick k, so the reply is in when the clock comes
        (lockstep; a backend without asynchronous queries sends it only then)."""
        if k < self.sc.ticks and not (self._realtime or self.options.sense_faulty):
            q = encode("sense_q", i=self.i, k=k, nbrs=self.nbrs, ahead=True)
            self._asked = (k, self.t.get_async(self._k_sense, q, timeout_s=self._ask_timeout_s), self.clock.now())
            self.counts.sent += 1

    def _command(self, k: int) -> bytes:
        """Update the controller and encode tick k's ``cmd``: its input, the command and its telemetry."""
        u = self.ctl.update(self._fired).u
        return encode("cmd", i=self.i, k=k, u=u, cmd=self._unicycle(u), tel=self.ctl.telemetry(),
                      period_s=self._period, seq=self.seq)

    def _unicycle(self, u: list) -> list:
        """(v, ω) for SI input u by the diffeomorphism (as the reference maps its batch); zeros for SI robots."""
        if not self.sc.unicycle:
            return [0.0, 0.0]
        return si_to_unicycle_one(u, self._theta, self.sc.robot.l_m)

    def _send_held(self, k: int) -> None:
        """Command of a tick without a sense: the held input, no events."""
        u = list(self.ctl.u)
        self._put(self._k_cmd, encode("cmd", i=self.i, k=k, u=u, cmd=self._unicycle(u),
                                       tel=self.ctl.held_telemetry(), period_s=self._period, seq=self.seq,
                                       dropout=True))
        self.stats.ticks += 1

    # -- loops --------------------------------------------------------------------

    def _next_clock(self) -> dict | None:
        """The next clock to act on: after a freeze a backlog may have queued up, and
        only the newest clock matters; but a clock before an end is acted on first
        (the end may not be the world's).  The newest clock passed over is kept: if
        the one taken turns out not to be the world's, that one is (:meth:`_clock_ahead`)."""
        self._skipped = None
        self._pull_clocks(wait=not self._ahead)
        m = self._ahead.pop(0) if self._ahead else self._clocks.get()
        while m is not None and not m["end"] and not self._ahead:
            try:
                nxt = self._clocks.get_nowait()
            except queue.Empty:
                break
            if nxt is not None and nxt["end"]:
                self._ahead.append(nxt)
                break
            self._skipped, m = m, nxt
        return m

    def run_lockstep(self) -> None:
        while True:
            m = self._next_clock()
            self.counts.begin()
            if m is None:
                raise WorldLost(f"agent {self.i}: the world vanished; exiting")
            if m["end"]:
                self.report()
                if m["k"] >= self.sc.ticks - 1 and self._done_tick >= m["k"]:
                    return
                m = self._after_end(m)
                if m is None:
                    return
            if m["phase"] == 1:
                if self._done_tick < self._phase1_tick < m["k"] and self.sc.event_latency == 0:
                    # the world closed that tick without this agent's cmd: a forged one, or a timeout
                    self.findings.add("cmd-overtaken", self._k_cmd, self._phase1_tick)
                ok = self.phase1(m["k"], m["seqs"])
                if ok and self.sc.event_latency >= 1:
                    self.phase2(m["k"], m["seqs"])
            elif m["phase"] == 2:
                self.phase2(m["k"], m["seqs"])

    def _after_end(self, end: dict) -> dict | None:
        """After an end before the run's last tick (the world was stopped, or the end is
        forged): wait for the world to go (None), or for a clock after it (returned: the
        end was not the world's)."""
        while True:
            m = self._next_clock()
            if m is None:
                return None
            if m["end"]:
                continue
            self.findings.add("end-then-clock", keys.CLOCK, end["k"])
            log.warning("agent %d: the run went on after an end at tick %d: that end was not the world's",
                        self.i, end["k"])
            return m

    #: realtime: with the world's clocks coming, a step waits this many periods for the next
    #: one before it goes on by itself
    CLOCK_GRACE_PERIODS = 1.5

    def run_realtime(self) -> None:
        """Own loop at 1/dt (:meth:`realtime_step`), phase-locked to the world's clock: a
        step starts when a clock opens a tick (so its sense is of the tick just opened,
        and its command reaches the world before the next one), or, when no clock comes,
        ``CLOCK_GRACE_PERIODS`` periods after the last one and then every period."""
        dt, now = self.sc.dt, self.clock.now
        nxt = now()
        while True:
            heard = self._ticks_heard
            if not self.realtime_step():
                return
            nxt += dt
            locked = self._wait_for_clock(heard, nxt)
            if locked:
                nxt = now() + (self.CLOCK_GRACE_PERIODS - 1.0) * dt    # (the next clock is due in dt)
            elif nxt < now():
                nxt = now()

    def _wait_for_clock(self, heard: int, until: float) -> bool:
        """Realtime: take in the clocks that come until one opens a tick after the
        ``heard``-th (True), or until ``until`` (False; also when the clock's channel
        closes: the world is lost, and None is queued)."""
        inbox, now = self._clock_inbox, self.clock.now
        wall = self.clock is WALL
        while self._ticks_heard == heard:
            left = until - now()
            if left <= 0:
                return False
            item = inbox.recv(left) if wall else inbox.recv(left, clock=self.clock)   # (a test's clock)
            if item is None:
                return False
            self.counts.received(inbox)
            self._on_clock(*item)
        return True

    def realtime_step(self) -> bool:
        """One period of the realtime loop: sense the latest tick, trigger, apply events,
        control, command; no barrier.  False once the world ended the run (reported);
        raises :class:`WorldLost` if the world vanished."""
        self._realtime = True
        self._pull_clocks(wait=False)
        self._drain_events()
        while True:
            try:
                m = self._clocks.get_nowait()
            except queue.Empty:
                break
            if m is None:
                if self._ended_at is not None:
                    return False        # the world ended the run early, and went
                raise WorldLost(f"agent {self.i}: the world vanished; exiting")
            if m["end"]:
                self.report()
                if m["k"] >= self.sc.ticks - 1:
                    return False
                self._ended_at = m["k"]     # early: stopped, or a forged end (more clocks will tell)
            elif self._ended_at is not None:
                self.findings.add("end-then-clock", keys.CLOCK, self._ended_at)
                self._ended_at = None
        if self._ended_at is not None:
            return not self._world_lost.is_set()     # idle until the world goes or its clock goes on
        if self._world_lost.is_set():
            raise WorldLost(f"agent {self.i}: the world vanished; exiting")
        now = self.clock.now()
        if self._last_step is not None:
            self._period = now - self._last_step
            self.stats.periods += 1
        self._last_step = now
        sensed = self._sense_realtime()
        if sensed is not None:
            k, p, theta, r = sensed
            self._theta = theta
            if k > self.ctl.k:
                self.ctl.sense(k, p, r)
                self._apply_events(k)
                fired = bool(self.ctl.trigger().triggered)
                self._publish_event(fired, k)
                self._fired, self._phase1_tick = fired, k
                self.phase2(k, [])
        return True

    def _sense_realtime(self):
        """Realtime: the latest sense, whatever the world's tick: (k, p, θ, r) or None."""
        q = encode("sense_q", i=self.i, k=-1, nbrs=self.nbrs)
        replies = self.t.get(self._k_sense, q, timeout_s=max(0.05, 2 * self.sc.dt))
        self.counts.sent += 1
        self.counts.received(None, len(replies))
        for reply in replies:
            m = self.dec.decode("sense", reply, self._k_sense, sender=self.i)
            parsed = self._parse_sense(m) if m is not None else None
            if parsed is not None:
                with self._clock_lock:
                    self._clock_check.confirm(m["k"])
                return (m["k"],) + parsed
        self.stats.sense_failures += 1
        return None

    def report(self) -> None:
        """Send the end-of-run report to the world: fault counters and the newest
        entries of the fault log, loop statistics, rejected messages."""
        st = self.stats
        faults, log_entries = {}, []
        if self.faults is not None:
            faults = self.faults.counters.to_dict()
            for e in self.faults.fault_log()[-FAULT_LOG_MAX:]:
                entry = {f: e.get(f) for f in _FAULT_FIELDS}
                entry["action"] = str(entry["action"])[:64]
                log_entries.append(entry)
        self.t.put(self._k_stats, encode(
            "stats", i=self.i, faults=faults,
            agent={"ticks": st.ticks, "events_published": st.events_published,
                   "events_applied": st.events_applied, "event_wait_timeouts": st.event_wait_timeouts,
                   "sense_failures": st.sense_failures, "sense_dropouts": st.sense_dropouts,
                   "out_of_range": st.out_of_range,
                   "periods": st.periods, **self.counts.report()},
            messages=self.dec.to_dict(), fault_log=log_entries, integrity=self.integrity()))

    def integrity(self) -> list[dict]:
        """What this agent saw that the run does not produce (for its report): its
        findings, and the events heard twice beyond the fault plan's duplicates."""
        entries = self.findings.entries()
        planned = self.faults.counters.get("event", "duplicated") if self.faults is not None else 0
        extra = self._duplicates - planned
        if extra > 0:
            entries.append({"kind": "duplicate", "key": keys.EVENT_ANY, "tick": None, "count": extra})
        return [dict(e, kind=e["kind"][:48], key=e["key"][:48]) for e in entries[:INTEGRITY_MAX]]

    def close(self) -> None:
        for h in reversed(self._handles):
            try:
                h.close()
            except Exception:
                pass
        self._handles.clear()


def make_agent(sc, i: int, transport, plan=None, *, realtime: bool = False, clock: Clock = WALL) -> Agent:
    """Agent ``i`` on ``transport`` with the fault plan ``plan`` wired in
    (:func:`swarm.faults.wiring.agent_faults`; no plan: none)."""
    from swarm.faults import wiring
    from swarm.faults.plan import FaultPlan
    f = wiring.agent_faults(sc, plan if plan is not None else FaultPlan.empty(sc.seed), i, transport,
                            realtime=realtime, clock=clock)
    a = Agent(sc, i, f.transport, arrival=f.arrival, on_tick=f.on_tick, sense_lost=f.sense_lost,
              options=AgentOptions(sense_delay_max_ticks=f.sense_delay_max_ticks, sense_faulty=f.sense_faulty),
              faults=f.faulty, clock=clock)
    a._realtime = realtime
    return a
