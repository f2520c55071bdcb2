"""The world process: true poses, dynamics, clock, sensing, liveness, recording.

It answers ``sense/<i>`` with agent i's own controlled point and heading and
the relative positions of the neighbours it asks for, integrates the plant with
the commands it receives, follows every agent's liveliness token, and writes
``summary.json`` and ``trajectory.npz`` in the reference simulator's schema
(through the same :class:`swarm.sim.recorder.Recorder` and :class:`swarm.sim.physics.Physics`).
It knows the run's controller only by its spec (:func:`swarm.control.of`): a
cmd's telemetry is checked against it and recorded in the arrays it names, and
the swarm metrics are the controller's.

Lockstep: the world opens each phase with a ``clock`` message only after every
live agent has reported the previous one or the phase timeout passed; an agent
that misses it is *timed out* for the tick and its robot holds still.  A dead
agent (token gone) is not waited for; its robot stays as an obstacle.
Realtime: the world steps at 1/dt on its clock (:meth:`World.realtime_tick`,
one tick at a time), holding each robot's last command, and a watchdog stops a
robot whose commands stop; ``summary.json: realtime`` accounts the deadlines
(:mod:`swarm.sim.deadlines`) and the drift from the lockstep twin (:mod:`swarm.sim.twin`).
The faults the agents' fault layers and the world's cmd faults injected go to
``summary.json: fault_log`` and to the live logger's fault lane.
About once a second the world hands the ticks since the last one to its
checkpoint (:mod:`swarm.sim.checkpoint`), so that a world killed outright loses
at most that second; a disk close to full stops the live recording first.
"""

from __future__ import annotations

import errno
import logging
import shutil
import threading
from pathlib import Path
from typing import Any, Callable

import numpy as np

from swarm import control
from swarm.clock import WALL, Clock
from swarm.paper import metrics
from swarm.protocol import Codec, encode, keys
from swarm.protocol.integrity import Findings, seq_follows, summary as integrity_summary
from swarm.sim.deadlines import Deadlines
from swarm.sim.physics import Physics
from swarm.sim.recorder import Recorder
from swarm.transport.base import Deferred
from swarm.transport.counts import thread_switches

log = logging.getLogger("swarm.world")


class World:
    """World of scenario ``sc`` on ``transport``; results go to ``out_dir``.

    ``sense_filter(i, k, p_i, theta_i, r)`` may perturb what agent i senses
    (sensor faults); ``logger`` is an optional live viewer sink with
    ``log_tick`` and ``close`` (and ``log_faults(by_tick)`` for the fault lane,
    if it has one); ``before_tick(k, world)`` runs before tick k opens (process
    faults); ``frozen(k)``: agents the plan holds frozen; ``cmd_faults``: the
    cmd channel's faults, applied here; ``clock``: time for every wait;
    ``checkpoint``: a :class:`swarm.sim.checkpoint.CheckpointWriter` (None: no checkpoints);
    ``twin_plan``: the fault plan of a realtime run's lockstep twin (``realtime.drift``);
    ``stop_check()``: called before each tick, raises to stop the run (a stop signal
    that came where it could not raise is still heard).
    """

    #: Fault log entries kept in summary.json (the earliest by tick).
    FAULT_LOG_KEPT = 2000

    def __init__(self, sc, transport, out_dir: str | Path, *, mode: str = "lockstep",
                 sense_filter: Callable | None = None, logger=None,
                 extra_summary: Callable[[], dict] | None = None, before_tick: Callable | None = None,
                 frozen: Callable[[int], set] | None = None, cmd_faults=None, clock: Clock = WALL,
                 codec: Codec | None = None, checkpoint=None, twin_plan=None,
                 stop_check: Callable[[], None] | None = None):
        if mode not in ("lockstep", "realtime"):
            raise ValueError(f"mode = {mode!r}: must be lockstep or realtime")
        self.sc = sc
        self.t = transport
        self.out = Path(out_dir)
        self.mode = mode
        self.phys = Physics(sc)
        self.rec = Recorder(sc, mode, alive=False)
        self.checkpoint = checkpoint
        self.twin_plan = twin_plan             # realtime: the fault plan its lockstep twin applies
        self.write_problems: list[str] = []     # what :meth:`finish` could not write, or had to give up
        spec = control.of(sc)
        self._check_tel = control.telemetry_checker(spec.telemetry, sc.dim)   # what a cmd's tel must hold
        self._tel_recorded = [f.name for f in spec.telemetry if f.kind != "counter"]
        self._counter_names = [f.name for f in spec.telemetry if f.kind == "counter"]
        self._flags = [f.name for f in spec.telemetry if f.kind == "flag"]
        self.sense_filter = sense_filter
        self.logger = logger
        self.extra_summary = extra_summary
        self.before_tick = before_tick
        self.stop_check = stop_check
        self.cmd_faults = cmd_faults
        self.frozen = frozen
        self.clock = clock
        self.codec = codec or Codec.for_scenario(sc)
        self.findings = Findings("world", tick=lambda: self.k)
        self.dec = self.codec.decoder("world", self.findings)
        n = sc.n
        self._lock = threading.Condition()
        self.alive = np.zeros(n, dtype=bool)
        self.ever_alive = np.zeros(n, dtype=bool)
        self.incarnations = np.zeros(n, dtype=np.int64)   # how often each token appeared
        self._alive_at_end: list[bool] | None = None   # who was alive when the end began (finish)
        self._waiting: dict | None = None      # the box _wait is waiting on
        self._awaited: set[int] = set()        # agents still awaited for it
        self.seqs = [0] * n
        self.k = 0
        self._phase = 0
        self._ready: dict[int, dict] = {}
        self._cmds: dict[int, dict] = {}
        self._p = self.phys.points()
        self._theta = self.phys.headings()
        self._plist, self._thlist = self._p.tolist(), self._theta.tolist()
        self._handles: list = []
        self._backlog: list[tuple[int, dict]] = []     # (tick, cmds) whose telemetry is still to record
        self.state_log: list[dict[str, Any]] = []       # agent state changes (tick, agent, state)
        self.timeouts = np.zeros(n, dtype=np.int64)
        self._last_cmd_time = np.full(n, -np.inf)
        self._held = np.zeros((n, 2 if sc.unicycle else sc.dim))
        self._cmd_tick = np.full(n, -1, dtype=np.int64)    # realtime: the k of each robot's held command
        self._rt: _Realtime | None = None
        self._deadlines = Deadlines(n)                     # realtime: the commands' and ticks' deadlines
        self._applied = -1                                 # realtime: the last tick applied
        self._recorded_k = [-1] * n                        # realtime: the k of each robot's last recorded cmd
        self._faulted_k = [-1] * n                         # realtime: the k of each robot's last cmd the faults saw
        self._periods: list[float] = []
        self.agent_reports: dict[int, dict] = {}           # end-of-run stats per agent
        self.counters: dict[int, dict[str, int]] = {}      # each agent's latest controller counters
        # Plausibility (swarm.protocol.integrity): each agent's last accepted ready and cmd
        # (tick, payload) and event seq through it; the events its readies (realtime: its
        # cmds) announced, seq -> (first, last) tick, and those heard before that.
        self._last_ready: list[tuple[int, bytes]] = [(-1, b"")] * n
        self._last_cmd: list[tuple[int, bytes]] = [(-1, b"")] * n
        self._ready_seq = [0] * n
        self._cmd_seq = [0] * n
        self._announced_ev: list[dict[int, tuple[int, int]]] = [{} for _ in range(n)]
        self._heard_ev: list[dict[int, int]] = [{} for _ in range(n)]
        self._exits: set[int] = set()                      # agents a process fault takes away now
        self._switches: int | None = None                  # the world's wake-ups over its tick loop
        self._asked: dict[int, tuple[Deferred, list]] = {}  # agent -> its sense query for the next tick
        self._senses_ahead = 0                             # sense queries answered as their tick opened
        self._waits_for: list | None = None                # the open tick's awaited agents, once known

    @property
    def _finishing(self) -> bool:
        """Whether the end of the run has begun (:meth:`finish`)."""
        return self._alive_at_end is not None

    # -- callbacks ---------------------------------------------------------------

    def _receive(self, key: str, payload: bytes, name: str, schema: str | None = None) -> tuple[int, dict] | None:
        """The sender and the decoded message on a ``name`` key (``cmd/3`` → 3), of
        schema ``schema`` (default ``name``); None (counted) for a key the protocol
        does not declare, an id outside 0..N−1, or a message its decoder refuses."""
        i = self.codec.index(key, name)
        if i is None:
            self.dec.reject(key, "key")
            return None
        m = self.dec.decode(schema or name, payload, key, sender=i)
        return None if m is None else (i, m)

    def _on_sense(self, key: str, payload: bytes) -> bytes | Deferred | None:
        got = self._receive(key, payload, "sense", "sense_q")
        if got is None:
            return None
        i, q = got
        nbrs = q["nbrs"]
        if self.mode == "lockstep" and q.get("ahead"):
            with self._lock:
                d, k, waits = None, q["k"], self._waits_for
                if self._alive_at_end is None and (k == self.k + 1 or (k == self.k and waits is None)):
                    # Asked with the agent's cmd: answered as that tick opens (_answer_asked).
                    d, old = Deferred(), self._asked.get(i)
                    self._asked[i] = (d, nbrs)
                elif k == self.k and waits is not None and not waits[i]:
                    return None                  # (the tick is open and does not wait for i: no early reply)
            if d is not None:
                if old is not None:
                    old[0].resolve(None)         # (one held query per agent: a second one replaces it)
                return d
        return self._sense_reply(i, nbrs)

    def _answer_asked(self, expect: list | None = None) -> None:
        """Answer the sense queries held for the tick that just opened, of the agents it
        waits for (``expect``); the others' (frozen, gone), and all at the end, get no
        reply: an agent that acts on that tick later asks again, and learns that the
        world has moved on."""
        with self._lock:
            held, self._asked = self._asked, {}
            self._waits_for = list(expect) if expect is not None else [False] * self.sc.n
        answered = 0
        for i, (d, nbrs) in held.items():
            if expect is not None and expect[i]:
                d.resolve(self._sense_reply(i, nbrs))
                answered += 1
            else:
                d.resolve(None)
        self._senses_ahead += answered

    def _sense_reply(self, i: int, nbrs: list) -> bytes:
        """Agent i's ``sense`` of its neighbours ``nbrs`` at the open tick."""
        with self._lock:
            p, theta, k, plist, thlist = self._p, self._theta, self.k, self._plist, self._thlist
        if self.sense_filter is None:
            # r_ij = p_j − p_i from the tick's positions as Python floats: the same
            # IEEE subtraction as numpy's, without array overhead (one reply per agent per tick).
            pi = plist[i]
            r = [[a - b for a, b in zip(plist[j], pi)] for j in nbrs]
            return encode("sense", i=i, k=k, p=pi, theta=thlist[i], r=r)
        idx = np.asarray(nbrs, dtype=np.int64)
        r = p[idx] - p[i]
        pi = p[i]
        th = float(theta[i])
        rows = None
        pi, th, r, seen = self.sense_filter(i, k, pi, th, r, idx)
        if seen is not None and not seen.all():
            rows = [row.tolist() if ok else None for row, ok in zip(r, seen)]   # null: not seen
        return encode("sense", i=i, k=k, p=pi.tolist(), theta=th, r=r.tolist() if rows is None else rows)

    def _plausible(self, i: int, k: int, s: int, payload: bytes, last: list, seqs: list,
                   other_last: list, other_seqs: list) -> str | None:
        """(lock held) The finding agent i's ready or cmd of tick k with event seq s makes
        (None: plausible): one per agent and tick, ticks in order and not ahead of the
        world's, seqs by :func:`seq_follows`, and the ready and the cmd of one tick
        with one seq."""
        if not self.alive[i] and not (self._finishing and self._alive_at_end[i]):
            return "from-dead-agent"     # (at the end, an agent's last messages may trail its exit)
        if k > self.k:
            return "implausible-tick"
        lk, raw = last[i]
        if k == lk:
            if payload == raw:
                return "duplicate"
            return "conflict" if s == seqs[i] else "implausible-seq"
        if k < lk:
            return "implausible-tick"
        if s < seqs[i] or not seq_follows(seqs[i], lk, s, k):
            return "implausible-seq"
        if other_last[i][0] == k and other_seqs[i] != s:
            return "conflict"
        return None

    def _announce(self, i: int, s0: int, s: int, lo: int, hi: int) -> None:
        """(lock held) Agent i's seqs s0+1..s were sent in ticks lo..hi: match the events
        already heard, keep the rest for the events to come."""
        heard, ann = self._heard_ev[i], self._announced_ev[i]
        for q in range(s0 + 1, s + 1):
            t = heard.pop(q, None)
            if t is None or not lo <= t <= hi:
                ann[q] = (lo, hi)           # (the announced one is still to come)
                if t is not None:
                    self.findings.add("unannounced-event", keys.event(i), t)
        if len(ann) > 256:              # announced events never heard: keep the newest
            for q in sorted(ann)[:128]:
                del ann[q]

    def _on_ready(self, key: str, payload: bytes) -> None:
        got = self._receive(key, payload, "ready")
        if got is None:
            return
        i, m = got
        k, s = m["k"], m["seq"]
        with self._lock:
            why = self._plausible(i, k, s, payload, self._last_ready, self._ready_seq, self._last_cmd, self._cmd_seq)
            s0, lk = self._ready_seq[i], self._last_ready[i][0]
            if why is None and k > 0 and lk == k - 1 and m["triggered"] != (s > s0):
                why = "implausible-seq"          # a trigger after tick 0 is a new event, and only a trigger is
            if why is not None:
                self.findings.add(why, key, k)
                return
            self._last_ready[i] = (k, payload)
            self._ready_seq[i] = s
            if s > s0:
                self._announce(i, s0, s, lk + 1, k)
            if s > self.seqs[i]:
                self.seqs[i] = s
            if k == self.k:
                self._ready[i] = m
                self._arrived(self._ready, i)

    def _on_cmd(self, key: str, payload: bytes) -> None:
        got = self._receive(key, payload, "cmd")
        if got is None:
            return
        i, m = got
        # the names and kinds of the telemetry are the run's controller's
        tel = self._check_tel(m["tel"])
        if tel is None:
            self.dec.reject(key, "field:tel")
            return
        m["tel"] = tel
        # (v, ω) for unicycles (which live in the plane), u for single integrators
        vec = m["cmd"] if self.sc.unicycle else m["u"]
        k, s = m["k"], m["seq"]
        with self._lock:
            why = self._plausible(i, k, s, payload, self._last_cmd, self._cmd_seq, self._last_ready, self._ready_seq)
            if why is None and self.mode == "lockstep" and self.sc.event_latency == 0 and k == self.k \
                    and self._phase < 2:
                why = "implausible-phase"        # before the world opened phase 2
            if why is not None:
                self.findings.add(why, key, k)
                return
            s0, lk = self._cmd_seq[i], self._last_cmd[i][0]
            self._last_cmd[i] = (k, payload)
            self._cmd_seq[i] = s
            if s > s0 and self.mode == "realtime":
                self._announce(i, s0, s, lk + 1, k)     # (realtime has no readies)
            if self._counter_names:
                self.counters[i] = {name: tel[name] for name in self._counter_names}
            if self.mode == "realtime":
                self._on_realtime_cmd(i, m, vec)
            elif k == self.k:
                self._cmds[i] = m
                self._arrived(self._cmds, i)

    def _on_event(self, key: str, payload: bytes) -> None:
        """An agent's event: it must be one its readies (realtime: cmds) announce."""
        got = self._receive(key, payload, "event")
        if got is None:
            return
        i, m = got
        s, k = m["seq"], m["k"]
        with self._lock:
            a = self._announced_ev[i].pop(s, None)
            if a is not None:
                if not a[0] <= k <= a[1]:
                    self.findings.add("unannounced-event", key, k)
                return
            if s <= (self._cmd_seq if self.mode == "realtime" else self._ready_seq)[i]:
                self.findings.add("unannounced-event", key, k)     # (its announcement was matched or missed)
                return
            heard = self._heard_ev[i]
            if s in heard:
                self.findings.add("duplicate" if heard[s] == k else "conflict", key, k)
            elif len(heard) >= 64:
                self.findings.add("implausible-seq", key, k)
            else:
                heard[s] = k

    def _on_foreign_clock(self, key: str, payload: bytes) -> None:
        """A clock another session put (the world never hears its own): a forgery."""
        m = self.dec.decode("clock", payload, key)
        if m is not None:
            self.findings.add("forged-clock", key, m["k"])

    def expect_exit(self, i: int) -> None:
        """A process fault is about to take agent i away (its token's loss is planned)."""
        with self._lock:
            self._exits.add(i)

    def _note_state(self, k: int, i: int, state: str, only_after: str | None = None) -> None:
        with self._lock:
            last = [s for s in self.state_log if s["agent"] == i]
            prev = last[-1]["state"] if last else None
            if prev != state and (only_after is None or prev == only_after):
                self.state_log.append({"tick": k, "agent": i, "state": state})

    def _on_stats(self, key: str, payload: bytes) -> None:
        got = self._receive(key, payload, "stats")
        if got is None:
            return
        i, m = got
        with self._lock:
            if not self._finishing:
                self.findings.add("report-before-end", key)    # it heard an end the world did not put
                return
            self.agent_reports[i] = m
            self._lock.notify_all()

    def _on_alive(self, key: str, alive: bool) -> None:
        parsed = self.codec.parse(key)
        if parsed is None or parsed[0] != "alive":
            if parsed is None:
                self.dec.reject(key, "key")
            return                       # (the world's own token, alive/world, is no agent)
        i = parsed[1]
        with self._lock:
            was = bool(self.alive[i])
            self.alive[i] = alive
            if alive:
                self._exits.discard(i)
                state = "restarted" if self.ever_alive[i] and not was else "alive"
                last = [s["state"] for s in self.state_log if s["agent"] == i][-2:]
                if state == "restarted" and "frozen" in last:
                    state = "reconnected"      # a frozen agent's session came back (the same process)
                self.ever_alive[i] = True
                if not was:
                    self.incarnations[i] += 1
            else:
                state = "dead"
            if was != alive and not self._finishing:
                self.state_log.append({"tick": self.k, "agent": i, "state": state})
                log.info("agent %d is %s at tick %d", i, state, self.k)
                if not alive and i not in self._exits and not (self.frozen is not None and i in self.frozen(self.k)):
                    self.findings.add("left-early", key, self.k)
            if not alive:
                self._awaited.discard(i)
            self._lock.notify_all()

    # -- set-up ----------------------------------------------------------------

    def start(self) -> None:
        self._handles.append(self.t.queryable(keys.SENSE_ANY, self._on_sense))
        self._handles.append(self.t.subscribe(keys.READY_ANY, self._on_ready))
        self._handles.append(self.t.subscribe(keys.CMD_ANY, self._on_cmd))
        self._handles.append(self.t.subscribe(keys.STATS_ANY, self._on_stats))
        self._handles.append(self.t.subscribe(keys.EVENT_ANY, self._on_event))
        self._handles.append(self.t.subscribe(keys.CLOCK, self._on_foreign_clock, remote_only=True))
        self._handles.append(self.t.watch_liveliness(keys.ALIVE_ANY, self._on_alive, history=True))
        self._handles.append(self.t.liveliness_token(keys.ALIVE_WORLD))

    def wait_for_agents(self, timeout_s: float) -> None:
        """Block until all N agents are alive (bounded, with a clear message)."""
        deadline = self.clock.now() + timeout_s
        with self._lock:
            while not self.alive.all():
                left = deadline - self.clock.now()
                if left <= 0:
                    missing = np.flatnonzero(~self.alive).tolist()
                    raise TimeoutError(
                        f"world: {len(missing)} of {self.sc.n} agents not alive after {timeout_s:.0f} s "
                        f"(missing {missing[:10]}{'…' if len(missing) > 10 else ''}); are they running and "
                        "connected to the same endpoint and run name?")
                self.clock.wait(self._lock, min(left, 0.5))

    def incarnations_now(self) -> list[int]:
        """How often each agent's token has appeared so far (a restart adds one)."""
        with self._lock:
            return self.incarnations.tolist()

    def wait_for_agent(self, i: int, alive: bool, timeout_s: float, newer_than: int | None = None) -> bool:
        """Block (at most ``timeout_s``) until agent ``i`` is seen dead (``alive`` False) or
        alive — with more than ``newer_than`` incarnations, if given (a restarted agent
        is seen dead, then alive again).  Returns whether it was."""
        deadline = self.clock.now() + timeout_s
        with self._lock:
            while True:
                if alive and self.alive[i] and (newer_than is None or self.incarnations[i] > newer_than):
                    return True
                if not alive and not self.alive[i]:
                    return True
                left = deadline - self.clock.now()
                if left <= 0:
                    return False
                self.clock.wait(self._lock, min(left, 0.05))

    # -- lockstep ----------------------------------------------------------------

    def _clock(self, k: int, phase: int, end: bool = False) -> None:
        with self._lock:
            payload = encode("clock", k=k, t=k * self.sc.dt, phase=phase, seqs=self.seqs, end=end)
            self._phase = phase
        self.t.put(keys.CLOCK, payload)

    def _arrived(self, box: dict, i: int) -> None:
        """(lock held) agent i's message for ``box`` is in; wake the waiter only
        when the last awaited one arrives (not once per message)."""
        if self._waiting is box and i in self._awaited:
            self._awaited.discard(i)
            if not self._awaited:
                self._lock.notify_all()

    def _wait(self, box: dict, expect, timeout_s: float) -> list[bool]:
        """Wait until ``box`` holds an entry for every expected agent that is still alive.

        ``expect``: N flags (list or bool array); returns who is in ``box``, N flags.
        (Python, not numpy: a handful of small numpy calls a tick, on the world's
        busy thread, cost more than these loops; docs/architecture.md.)"""
        now = self.clock.now
        deadline = now() + timeout_s
        exp = expect.tolist() if isinstance(expect, np.ndarray) else expect
        with self._lock:
            self._waiting = box
            alive = self.alive.tolist()
            self._awaited = {i for i, (e, a) in enumerate(zip(exp, alive)) if e and a and i not in box}
            try:
                while self._awaited:
                    left = deadline - now()
                    if left <= 0:
                        late = sorted(self._awaited)
                        self.timeouts[late] += 1
                        name = keys.ready if box is self._ready else keys.cmd
                        for i in late:
                            self.findings.add("timeout", name(i), self.k)
                        log.warning("tick %d: agents %s timed out", self.k, late[:10])
                        break
                    self.clock.wait(self._lock, left)
                have = [False] * self.sc.n
                for i in box:
                    have[i] = True
                return have
            finally:
                self._waiting = None
                self._awaited = set()

    def _snapshot(self, k: int, record: bool = True) -> None:
        """Open tick k: the state the sensing queryable answers from (and record it)."""
        p = self.phys.points()
        theta = self.phys.headings()
        plist, thlist = p.tolist(), theta.tolist()
        with self._lock:
            self.k = k
            self._waits_for = None      # (whom tick k waits for: known once _answer_asked has run)
            self._phase = 0             # (its clock is still to go out)
            self._p = p
            self._theta = theta
            self._plist, self._thlist = plist, thlist
            self._ready = {}
            if self.mode == "lockstep":
                self._cmds = {}
        if record:
            self._record_state(k)

    def _record_state(self, k: int) -> None:
        # The swarm metrics are needed now only for the live viewer; otherwise the
        # recorder computes them after the run (the same function on the same positions).
        p = self._p
        self.rec.state(k, self.phys.pose, p, self.rec.metric_values(p) if self.logger is not None else None)

    def _commands(self, k: int, cmds: dict[int, dict]) -> tuple[np.ndarray, np.ndarray]:
        """The commands the plant applies at tick k (after cmd faults) and which robots move."""
        n, sc = self.sc.n, self.sc
        zero = [0.0] * (2 if sc.unicycle else sc.dim)
        rows, moving = [zero] * n, [False] * n
        field = "cmd" if sc.unicycle else "u"
        applied = self.cmd_faults.apply(k, cmds) if self.cmd_faults is not None else cmds
        for i, m in applied.items():
            if i in cmds or self.alive[i]:
                rows[i] = m[field]
                moving[i] = True
        return np.array(rows, dtype=float), np.array(moving, dtype=bool)

    def _record_control(self, k: int, cmds: dict[int, dict]) -> None:
        """Record the controllers' telemetry of tick k from their cmd messages."""
        self._record_controls([(k, cmds)])

    def _step(self, k: int, vec: np.ndarray, moving: np.ndarray, post: bool = True) -> None:
        applied = self.phys.step(vec, moving, tally=post)   # lockstep: violations counted off the critical path
        if self.sc.unicycle:
            self.rec.a["cmd"][k] = applied
        if post:
            self._post(k)

    def _post(self, k: int) -> None:
        """Publish the state after tick k's step and log tick k to the viewer."""
        self._put_state(k)
        if self.logger is not None:
            try:
                self._log_live(k)
            except Exception as exc:   # the viewer never stops a run
                log.warning("live logging failed at tick %d: %s; disabled", k, exc)
                self.logger = None

    def _put_state(self, k: int) -> None:
        self.t.put(keys.STATE, encode("state", k=k, t=k * self.sc.dt, n=self.sc.n,
                                      pose=self.phys.pose.ravel().tolist()))

    def _log_live(self, k: int) -> None:
        a = self.rec.a
        changes = [s for s in self.state_log if s["tick"] == k]
        # the controller's telemetry and metrics of tick k, by array name
        self.logger.log_tick(k, k * self.sc.dt, p=a["p"][k], pose=a["pose"][k],
                             wall_time=self.clock.wall() if self.mode == "realtime" else None,
                             states=changes or None, **self.rec.tick_values(k))

    def _record_off_path(self, k: int, pending: tuple[int, dict] | None) -> None:
        """While the agents work (off the critical path of the round): record the
        previous tick's controls, publish and log it, record tick k's state."""
        self._flush(pending)
        self.phys.tally(due_only=True)
        self._record_state(k)

    def _flush(self, pending: tuple[int, dict] | None, post: bool = True) -> None:
        if pending is not None:
            if self.logger is None:
                # Nobody looks before the run ends: record in batches (warm caches, bounded memory).
                self._backlog.append(pending)
                if len(self._backlog) >= 32:
                    self._record_backlog()
            else:
                self._record_control(*pending)   # the live viewer shows this tick now
            if post:
                self._post(pending[0])

    def _record_backlog(self) -> None:
        backlog, self._backlog = self._backlog, []
        self._record_controls(backlog)

    def _record_controls(self, entries: list[tuple[int, dict[int, dict]]]) -> None:
        """Record the inputs and the controllers' telemetry of the (tick, cmds) ``entries``
        from their cmd messages, every (tick, agent) by fancy indexing: one numpy call
        per field for a whole backlog instead of one per field and tick."""
        if not entries:
            return
        ks, rows, tels, us = [], [], [], []
        for k, cmds in entries:
            for i, m in cmds.items():
                ks.append(k)
                rows.append(i)
                tels.append(m["tel"])
                us.append(m["u"])
        ticks = [k for k, _ in entries]
        self.rec.reserve(max(ticks))
        a = self.rec.a
        a["alive"][ticks] = False
        if tels:
            self.rec.telemetry(ks, rows, np.array(us, dtype=float),
                               {name: [t[name] for t in tels] for name in self._tel_recorded})
            a["alive"][ks, rows] = True

    def run_lockstep(self, ticks: int | None = None) -> None:
        K = self.sc.ticks if ticks is None else ticks
        timeout = self.sc.emulator["phase_timeout_s"]
        one_phase = self.sc.event_latency >= 1
        pending = None       # (tick, cmds) whose recording, publication and viewer logging are still to do
        timing: list[tuple[float, float, float]] = []   # per tick: clock 1, last ready, last cmd [s]
        sw0 = thread_switches()[0]
        stepped = -1         # the last tick stepped: a stop before a tick's step does not write it
        try:
            for k in range(K):
                if self.stop_check is not None:
                    self.stop_check()
                if self.checkpoint is not None and self.checkpoint.due(self.clock.now()):
                    self._checkpoint(k, pending)
                self._snapshot(k, record=False)
                if self.before_tick is not None:
                    self.before_tick(k, self)          # process faults of this tick (kill, freeze, restart)
                with self._lock:
                    expect = self.alive.copy()
                if self.frozen is not None:
                    fz = self.frozen(k)
                    for i in range(self.sc.n):
                        if i in fz:
                            expect[i] = False          # the plan holds it frozen: do not wait for it
                            self._note_state(k, i, "frozen")
                        elif self.alive[i]:
                            self._note_state(k, i, "alive", only_after="frozen")
                self._answer_asked(expect.tolist())
                t0 = self.clock.now()
                self._clock(k, 1)
                if one_phase:
                    self._record_off_path(k, pending)
                    pending = None
                    # Readies carry the event seqs the next clock announces: wait for them too
                    # (ready and cmd arrive on different subscriber threads, in either order).
                    got = self._wait(self._ready, expect, timeout)
                    t1 = self.clock.now()
                    self._wait(self._cmds, got, timeout)
                else:
                    got = self._wait(self._ready, expect, timeout)
                    t1 = self.clock.now()
                    self._clock(k, 2)
                    # Phase 1 is the busy one for the world (it answers every agent's
                    # sense query): record and publish while the agents compute their controls.
                    self._record_off_path(k, pending)
                    pending = None
                    self._wait(self._cmds, got, timeout)
                t2 = self.clock.now()
                with self._lock:
                    cmds = dict(self._cmds)
                # Between the last cmd and the next clock only what the next tick needs.
                vec, moving = self._commands(k, cmds)
                self._step(k, vec, moving, post=False)
                stepped, pending = k, (k, cmds)
                timing.append((t0, t1, t2))
            self._flush(pending)
            pending = None
        finally:
            self._flush(pending, post=False)     # interrupted: keep the last tick's controls
            # (a tick whose state was recorded but whose commands never came is not written)
            self.rec.keep(stepped + 1)
            self.rec.extra["lockstep_timing"] = dict(metrics.lockstep_timing(timing), senses_ahead=self._senses_ahead)
            sw = thread_switches()[0]
            self._switches = sw - sw0 if sw >= 0 and sw0 >= 0 else None

    # -- checkpoints ----------------------------------------------------------------

    def _checkpoint(self, k: int, pending: tuple[int, dict] | None) -> None:
        """Hand ticks up to k − 1 (all stepped; ``pending``: the last one's commands, whose
        recording is still to do) to the checkpoint; check the disk's room."""
        if pending is not None:
            self._record_control(*pending)   # (recorded again, the same, when it is flushed)
        self._record_backlog()
        ck = self.checkpoint
        first = ck.ticks
        if k > first:
            a = self.rec.a
            rows = {name: a[name][first:k].copy() for name in self.rec.per_tick}
            ck.append(first, rows, self._checkpoint_meta())
        self._check_disk(k)

    def _checkpoint_meta(self) -> dict[str, Any]:
        """The summary's counters so far, for a run rebuilt from the checkpoint."""
        with self._lock:
            state_log = list(self.state_log)
            alive = self.alive.tolist()
        return {
            "violations": self.phys.violations.to_dict(),
            "counters": self._counter_totals(),
            "wall_s": self.clock.now() - self.rec.t0,
            "extra": {"messages": self.dec.to_dict(),
                      "agents": {"state_changes": state_log, "timeouts": self.timeouts.tolist(),
                                 "alive_at_end": alive},
                      **{key: self.rec.extra[key] for key in ("startup_s",) if key in self.rec.extra}},
        }

    #: Room kept on the disk for the results: bytes per recorded tick, times this.
    DISK_ROOM_FACTOR = 3

    def _check_disk(self, k: int) -> None:
        """Stop the live recording when the disk would not keep room for the results."""
        if self.logger is None:
            return
        try:
            free = shutil.disk_usage(self.out).free
        except OSError:
            return
        per_tick = sum(self.rec.a[name][:1].nbytes for name in self.rec.per_tick)
        need = self.DISK_ROOM_FACTOR * per_tick * (k + 1) + (4 << 20)
        if free < need:
            self._stop_recording(f"stopped at tick {k}: {free / 2**20:.1f} MiB left on the disk of {self.out}, "
                                 f"kept for summary.json and trajectory.npz")

    def _stop_recording(self, why: str) -> None:
        logger, self.logger = self.logger, None
        before = self.rec.extra.get("recording")
        self.rec.extra["recording"] = f"{before}; {why}" if before else why
        log.warning("live recording %s", why)
        if logger is not None:
            try:
                logger.close()
            except Exception as exc:    # (a full disk): the recording is given up, the run goes on
                log.warning("closing the live recording failed: %s", exc)

    #: The agents' own counts over their tick loops (stats ``agent``: ``lockstep_*``), summed.
    _COUNTED = (("link_msgs", ("lockstep_sent", "lockstep_recv")), ("sent", ("lockstep_sent",)),
                ("received", ("lockstep_recv",)), ("handoffs", ("lockstep_handoffs",)),
                ("wakeups", ("lockstep_wakeups",)), ("preemptions", ("lockstep_preemptions",)))

    def _per_agent_tick(self, reports: dict[int, dict]) -> None:
        """summary.json ``lockstep_timing``: per agent-tick, what the agents counted over their
        tick loops: link messages they sent and took in, the thread hand-offs those took in
        made on the way to the agent's thread, and the wake-ups (voluntary context switches,
        every thread of the process); and the world's own wake-ups per tick."""
        timing = self.rec.extra.get("lockstep_timing")
        if self.mode != "lockstep" or not isinstance(timing, dict) or not timing.get("ticks"):
            return
        rows = [r["agent"] for r in reports.values() if "lockstep_sent" in r["agent"]]
        per = len(rows) * timing["ticks"]
        out: dict[str, Any] = {"agents_counted": len(rows), "counted_by": "the agents, over their tick loops"}
        if per:
            for name, fields in self._COUNTED:
                if all(f in a for a in rows for f in fields):
                    out[name] = sum(a[f] for a in rows for f in fields) / per
            out["threads_per_agent"] = max(a.get("lockstep_threads", 0) for a in rows)
        if self._switches is not None:
            out["world_wakeups_per_tick"] = self._switches / timing["ticks"]
        timing["per_agent_tick"] = out

    # -- realtime -----------------------------------------------------------------

    def run_realtime(self, ticks: int | None = None) -> None:
        K = self.sc.ticks if ticks is None else ticks
        self.start_realtime()
        for k in range(K):
            if self.stop_check is not None:
                self.stop_check()
            self.realtime_tick(k)
        self.finish_realtime()

    def start_realtime(self) -> None:
        """Start the realtime clock: tick k opens at start + k·dt."""
        self._rt = _Realtime(self.clock.now(), self._deadlines)

    def realtime_tick(self, k: int) -> None:
        """Sleep until tick k is due, open it (snapshot, clock), apply each robot's held
        command unless the watchdog stopped it, step; account the deadlines."""
        rt, dt, now = self._rt, self.sc.dt, self.clock.now
        if self.checkpoint is not None and self.checkpoint.due(now()):
            self._checkpoint(k, None)
        delay = rt.t0 + k * dt - now()
        if delay > 0:
            self.clock.sleep(delay)
        opened = now()
        rt.stamps.append(opened)
        rt.deadlines.opened(max(0.0, opened - (rt.t0 + k * dt)))
        self._snapshot(k)
        self._clock(k, 0)
        t = now()
        with self._lock:
            fresh = (t - self._last_cmd_time) <= self.sc.emulator["watchdog_s"]
            vec = np.where(fresh[:, None], self._held, 0.0)
            cmds = {i: m for i, m in self._cmds.items() if fresh[i]}
            cmd_tick = self._cmd_tick.copy()
            self._applied = k            # (a command of a tick below k arriving from now on is late)
        rt.deadlines.tick(k, fresh.tolist(), cmd_tick.tolist())
        self._record_control(k, self._once(cmds))
        self.rec.a["alive"][k] = fresh
        moving = fresh
        if self.cmd_faults is not None:
            vec, moving = self._realtime_cmd_faults(k, cmds, fresh)
        self._step(k, vec, moving)

    def _realtime_cmd_faults(self, k: int, cmds: dict[int, dict], fresh: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Realtime: the plan's cmd faults see each command once, when it is new; the
        plant gets what they let through by tick k (the fault layer holds the newest)."""
        new = {i: m for i, m in cmds.items() if self._faulted_k[i] != m["k"]}
        for i, m in new.items():
            self._faulted_k[i] = m["k"]
        field = "cmd" if self.sc.unicycle else "u"
        vec, moving = np.zeros_like(self._held), np.zeros(self.sc.n, dtype=bool)
        for i, m in self.cmd_faults.apply(k, new).items():
            if fresh[i]:
                vec[i], moving[i] = m[field], True
        return vec, moving

    def _once(self, cmds: dict[int, dict]) -> dict[int, dict]:
        """Realtime: a held command applied again records its flags (a trigger, a CBF
        event) only at the first tick it was applied, so that τ counts each event once."""
        out = {}
        for i, m in cmds.items():
            if self._recorded_k[i] == m["k"] and self._flags:
                m = dict(m, tel={**m["tel"], **dict.fromkeys(self._flags, False)})
            self._recorded_k[i] = m["k"]
            out[i] = m
        return out

    def _on_realtime_cmd(self, i: int, m: dict, vec: list) -> None:
        """(lock held) hold agent i's newest command, and account it
        (:class:`swarm.sim.deadlines.Deadlines`: late, overtaken)."""
        if not self._deadlines.command(i, m["k"], self._applied, int(self._cmd_tick[i])):
            return                       # overtaken by a newer command: keep that one
        self._held[i] = vec
        self._cmd_tick[i] = m["k"]
        self._last_cmd_time[i] = self.clock.now()
        self._cmds[i] = m
        p = m["period_s"]
        if p > 0:
            self._periods.append(p)

    def finish_realtime(self) -> None:
        """``summary.json: realtime``: the world's rate, the agents' period jitter and
        the deadline accounting."""
        rt, dt = self._rt, self.sc.dt
        stamps = rt.stamps
        periods = np.diff(stamps) if len(stamps) > 1 else np.array([dt])
        jit = np.abs(np.array(self._periods) - dt) * 1e3 if self._periods else None
        nan = float("nan")
        self.rec.extra["realtime"] = {
            "target_rate_hz": 1.0 / dt,
            "world_rate_hz": float(1.0 / periods.mean()) if periods.mean() > 0 else float("inf"),
            "world_period_ms_p50": float(np.percentile(periods, 50) * 1e3),
            "world_period_ms_p99": float(np.percentile(periods, 99) * 1e3),
            "agent_periods": len(self._periods),
            "agent_jitter_ms_p50": nan if jit is None else float(np.percentile(jit, 50)),
            "agent_jitter_ms_p99": nan if jit is None else float(np.percentile(jit, 99)),
            "agent_jitter_ms_max": nan if jit is None else float(jit.max()),
            "watchdog_s": self.sc.emulator["watchdog_s"],
            **rt.deadlines.to_dict(dt),
        }

    # -- end ------------------------------------------------------------------------

    def finish(self, complete: bool) -> dict:
        """Tell agents the run is over, write the results (also after a failure)."""
        alive_at_end = self._alive_at_end = self.alive.tolist()     # (from here on: finishing)
        self._answer_asked()
        self.rec.extra["alive_before_end"] = alive_at_end
        try:
            self._clock(self.k, 0, end=True)
        except Exception as exc:
            log.warning("could not announce the end of the run: %s", exc)
        # Collect the end-of-run reports of every agent alive at the end. (Not only
        # of those still alive now: an agent exits right after reporting, and its
        # token's disappearance can overtake its report.)
        deadline = self.clock.now() + 2.0
        expected = [i for i, a in enumerate(alive_at_end) if a]
        with self._lock:
            while self.clock.now() < deadline and not all(self.agent_reports.get(i) for i in expected):
                self.clock.wait(self._lock, 0.05)
            reports = dict(self.agent_reports)
        from swarm.faults.layer import FaultCounters
        counters = []
        for i, r in sorted(reports.items()):
            if r["faults"]:
                try:
                    counters.append(FaultCounters.merge(r["faults"]))
                except ValueError:
                    self.dec.reject(keys.stats(i), "field:faults")
        if counters:
            self.rec.extra["faults"] = FaultCounters.merge(*counters).to_dict()
        self.rec.extra["agent_reports"] = {str(i): {"agent": r["agent"], "messages": r["messages"]}
                                           for i, r in sorted(reports.items())}
        self._per_agent_tick(reports)
        if self.cmd_faults is not None:
            self.rec.extra.setdefault("faults", {})["cmd_at_world"] = dict(self.cmd_faults.counts)
        self._record_fault_log(reports)
        self.rec.extra["messages"] = self.dec.to_dict()
        self.rec.extra["integrity"] = self.integrity(reports)
        if self._rt is not None and "realtime" not in self.rec.extra:
            self.finish_realtime()             # (an interrupted realtime run)
        self.rec.extra["agents"] = {"state_changes": self.state_log, "timeouts": self.timeouts.tolist(),
                                    "alive_at_end": self.rec.extra.get("alive_before_end", self.alive.tolist())}
        if self.extra_summary is not None:
            try:
                self.rec.extra.update(self.extra_summary())
            except Exception as exc:
                log.warning("extra summary failed: %s", exc)
        self.phys.tally()
        self._record_backlog()
        if self.checkpoint is not None:
            self.checkpoint.close()
        s = self._write_results(complete, self._counter_totals())
        if self.mode == "realtime" and "realtime" in s and "trajectory" not in s:
            s = self._add_drift(s)
        if self.logger is not None:
            try:
                self.logger.close()
            except Exception as exc:
                log.warning("closing the live logger failed: %s", exc)
        if self.checkpoint is not None and "trajectory" not in s:
            self.checkpoint.remove()             # (the results hold it all)
        return s

    def _add_drift(self, s: dict) -> dict:
        """``summary.json: realtime.drift``: the run against its lockstep twin
        (:func:`swarm.sim.twin.twin_drift`), written into the summary once the run's
        results are on disk (a failure here costs only the drift)."""
        from swarm.sim.results import summary_keys, write_summary
        from swarm.sim.twin import twin_drift
        try:
            d = twin_drift(self.sc, s, self.rec.arrays(), plan=self.twin_plan)
        except Exception as exc:
            log.warning("the lockstep twin failed: %s", exc)
            d = {"skipped": f"the twin failed: {exc!r}"[:200]}
        s = dict(s, realtime=dict(s["realtime"], drift=d))
        write_summary(self.out, s, summary_keys(control.of(self.sc)))
        return s

    def _counter_totals(self) -> dict[str, int]:
        """The controller's counters totalled over the agents' latest commands."""
        with self._lock:
            latest = list(self.counters.values())
        return {name: sum(c[name] for c in latest) for name in self._counter_names}

    def _write_results(self, complete: bool, counters: dict[str, int]) -> dict:
        """summary.json and trajectory.npz; on a full disk the recording goes first
        (recording.rrd is removed), and if trajectory.npz still cannot be written,
        summary.json says so (:attr:`write_problems` names the file and the reason)."""
        kw = dict(complete=complete, violations=self.phys.violations, counters=counters)
        rrd = self.out / "recording.rrd"
        try:
            return self.rec.write(self.out, **kw)
        except OSError as exc:
            if exc.errno not in (errno.ENOSPC, errno.EDQUOT):
                raise
            first = exc
        self._stop_recording("removed: the disk was full when the results were written")
        rrd.with_name(rrd.name + ".part").unlink(missing_ok=True)   # (a recording not yet finished)
        if rrd.exists():
            rrd.unlink()
            self.write_problems.append(f"disk full ({first.filename}: {first.strerror}); removed recording.rrd "
                                       "(the viewer stream) to write summary.json and trajectory.npz")
        try:
            return self.rec.write(self.out, **kw)
        except OSError as exc:
            if exc.errno not in (errno.ENOSPC, errno.EDQUOT) or not str(exc.filename).endswith("trajectory.npz"):
                raise
            self.write_problems.append(f"trajectory.npz could not be written: {exc.strerror} ({exc.filename})")
        from swarm.sim.results import write_summary
        s = self.rec.summary(**kw)
        s["trajectory"] = f"not written: {self.write_problems[-1]}"
        write_summary(self.out, s)
        return s

    def integrity(self, reports: dict[int, dict]) -> str | list[dict]:
        """``summary.json: integrity``: what the world and the agents (by their reports)
        saw that the run does not produce, or ``"ok"``.  Events heard that no ready
        announced by now are counted here."""
        with self._lock:
            for i, heard in enumerate(self._heard_ev):
                for t in heard.values():
                    self.findings.add("unannounced-event", keys.event(i), t)
                heard.clear()
        by = {"world": self.findings.entries()}
        for i, r in sorted(reports.items()):
            if r["integrity"]:
                by[f"agent {i}"] = r["integrity"]
        return integrity_summary(by)

    def _record_fault_log(self, reports: dict[int, dict]) -> None:
        """The injected faults (each agent's newest ones and the world's cmd faults) into
        ``summary.json: fault_log`` (bounded: the earliest by tick) and to the live
        logger's fault lane (``logger.log_faults({tick: [entry, ...]})``, if it has one)."""
        entries = [e for _, r in sorted(reports.items()) for e in r["fault_log"]]
        if self.cmd_faults is not None:
            entries += list(self.cmd_faults.log)
        if not entries:
            return
        entries.sort(key=lambda e: (-1 if e["tick"] is None else e["tick"], e["channel"], e["sender"],
                                    e["receiver"], -1 if e["seq"] is None else e["seq"]))
        kept = entries[:self.FAULT_LOG_KEPT]
        self.rec.extra["fault_log"] = {"reported": len(entries), "kept": len(kept), "entries": kept}
        log_faults = getattr(self.logger, "log_faults", None)
        if log_faults is not None:
            by_tick: dict[int, list[dict]] = {}
            for e in kept:
                if e["tick"] is not None:
                    by_tick.setdefault(e["tick"], []).append(e)
            try:
                log_faults(by_tick)
            except Exception as exc:   # the viewer never stops a run
                log.warning("logging the faults live failed: %s", exc)

    def close(self) -> None:
        with self._lock:
            held, self._asked = self._asked, {}
        for d, _ in held.values():
            d.resolve(None)
        for h in reversed(self._handles):
            try:
                h.close()
            except Exception:
                pass
        self._handles.clear()


class _Realtime:
    """A realtime run's clock start, tick stamps and deadline accounting."""

    def __init__(self, t0: float, deadlines: Deadlines):
        self.t0 = t0
        self.stamps: list[float] = []
        self.deadlines = deadlines
