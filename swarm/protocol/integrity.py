"""Plausibility: what a message that passes its schema must also agree with.

A decoder (:mod:`swarm.protocol.codec`) checks a message alone: its shape and
static ranges.  The checks here hold it against what its receiver already knows
of the run, by the rules the run's own processes keep:

* an agent publishes at most one event per tick, from tick 1 on, numbered 1, 2, …
  across its incarnations: between two of its messages its event seq grows by
  at most the ticks between them, and it is never above the tick
  (:func:`seq_follows`);
* the world opens ticks in order, each phase once (:class:`ClockCheck`);
* each (sender, tick) has one ``ready`` and one ``cmd``, each (sender, seq) one event.

A message that fails is not applied and is counted in :class:`Findings`, which
the run's ``summary.json: integrity`` lists (:func:`summary`): ``"ok"`` when no
process saw anything.  What the run's own fault plan does (planned drops,
delays, duplicates, kills, partitions) is accounted in ``summary.json: faults``,
not here.  No I/O and no clock: callers pass the time.
"""

from __future__ import annotations

import logging
import threading
from typing import Any, Callable

from swarm.protocol import keys

__all__ = ["KINDS", "Findings", "ClockCheck", "seq_follows", "summary", "ENTRY_KEYS", "RATE_LIMIT_HZ", "RATE_LIMITS"]

log = logging.getLogger("swarm.protocol")

#: Every kind of finding, and what it means.
KINDS = {
    "rejected": "a message the decoder dropped (kind rejected:<reason>: malformed, a field, the key, the sender)",
    "implausible-seq": "an event seq outside its sender's window (more seqs than ticks, or beyond what was announced)",
    "implausible-tick": "a tick the sender cannot be at (ahead of the world, or behind its own last message)",
    "implausible-phase": "a phase the run does not have, or a cmd before the world opened phase 2",
    "conflict": "a second message for one (sender, tick) or (sender, seq) with other content",
    "duplicate": "the same message twice, where the run (and its fault plan) sends it once",
    "forged-clock": "a clock the world did not put (the world hears other sessions' clocks)",
    "clock-ahead": "a clock whose tick the world had not opened (its sense reply was older)",
    "end-then-clock": "an end of the run followed by more clocks (a forged end)",
    "unannounced-event": "an event no ready (or realtime cmd) of its sender announced",
    "from-dead-agent": "a ready or cmd of an agent whose token is gone",
    "report-before-end": "an end-of-run report before the world ended the run",
    "left-early": "an agent's token gone before the end, with no process fault for it",
    "timeout": "a lockstep phase the agent missed (its robot held still)",
    "event-wait-timeout": "announced events that did not arrive in a phase (stale memory)",
    "sense-failure": "a lockstep tick without a sense reply",
    "cmd-overtaken": "the world went past a tick whose cmd this agent had not sent (a cmd in its name, or a timeout)",
}

#: The router's limit on each client link, per key expression: a sender puts each
#: of these at most once per tick (the world: a clock per phase), and a tick takes
#: more than two round trips, so legitimate puts never come this close together;
#: a flood from one client is cut to below it (swarm.deploy, the world's router).
RATE_LIMIT_HZ = 5000.0
RATE_LIMITS = {k: RATE_LIMIT_HZ for k in (keys.CLOCK, keys.EVENT_ANY, keys.READY_ANY, keys.CMD_ANY)}

#: The fields of one finding, as summary.json lists it.
ENTRY_KEYS = ("kind", "key", "tick", "count", "seen_by")


class Findings:
    """What one process saw that neither the protocol nor the fault plan produces:
    a count and the first tick per (kind, key).  Thread-safe; at most :attr:`LIMIT`
    distinct entries (more fold into key ``"*"``), so a flood of keys stays small.
    ``tick()``: the process's current tick, for :meth:`add` without one."""

    LIMIT = 64

    def __init__(self, by: str, tick: Callable[[], int | None] | None = None):
        self.by = by
        self._tick = tick or (lambda: None)
        self._lock = threading.Lock()
        self._seen: dict[tuple[str, str], list] = {}

    def add(self, kind: str, key: str, tick: int | None = None, count: int = 1) -> None:
        if count <= 0:
            return
        if tick is None:
            tick = self._tick()
        with self._lock:
            e = self._seen.get((kind, key))
            if e is None and len(self._seen) >= self.LIMIT:
                key = "*"
                e = self._seen.get((kind, key))
            if e is None:
                self._seen[(kind, key)] = [count, tick]
                first = True
            else:
                e[0] += count
                if tick is not None and (e[1] is None or tick < e[1]):
                    e[1] = tick
                first = False
        if first and not kind.startswith("rejected:"):     # (the decoder logs those)
            log.warning("%s: %s on %s at tick %s (%s); further ones are counted", self.by, kind, key, tick,
                        KINDS.get(kind.split(":", 1)[0], "?"))

    def __len__(self) -> int:
        with self._lock:
            return len(self._seen)

    def count(self, kind: str | None = None) -> int:
        """How many were seen (of ``kind``, if given)."""
        with self._lock:
            return sum(c for (k, _), (c, _) in self._seen.items() if kind is None or k == kind)

    def entries(self) -> list[dict[str, Any]]:
        """``[{kind, key, tick, count}]`` by first tick, kind and key."""
        with self._lock:
            items = [{"kind": k, "key": key, "tick": t, "count": c} for (k, key), (c, t) in self._seen.items()]
        return sorted(items, key=_order)


def _order(e: dict) -> tuple:
    return (-1 if e["tick"] is None else e["tick"], e["kind"], e["key"])


def summary(by_process: dict[str, list[dict]]) -> str | list[dict[str, Any]]:
    """``summary.json: integrity``: ``"ok"``, or every process's findings with ``seen_by``."""
    out = [dict(e, seen_by=by) for by, entries in by_process.items() for e in entries]
    return sorted(out, key=lambda e: (*_order(e), e["seen_by"])) if out else "ok"


def seq_follows(s0: int, k0: int, s: int, k: int) -> bool:
    """Whether one sender can report event seq ``s`` at tick ``k`` after seq ``s0`` at
    tick ``k0``: at most one event per tick, so seqs are at most as many apart as
    ticks (either way round), and a seq is never above its tick."""
    if s > k:
        return False
    if s > s0:
        return s - s0 <= k - k0
    if s < s0:
        return s0 - s <= k0 - k
    return True


class ClockCheck:
    """An agent's check of the ``clock`` it hears (one per agent; the caller serialises).

    A clock is delivered when it opens a phase after the last delivered one, a phase
    the run has (lockstep: 1, and 2 if ``two_phase``; realtime: 0), and announces for
    the agents in ``watch`` seqs that only grow, by at most one per tick, and are
    never above the tick.  A clock may jump ahead (a session that was away, e.g.
    frozen past its lease, missed some): the agent confirms the tick with the world's
    sense reply (:meth:`confirm`); when the reply is older, the clock was not the
    world's, and :meth:`resync` goes back to where the world is.  A phase 2 is
    delivered only right after its phase 1 (the agent acts in it only then).  An
    ``end`` is plausible from the confirmed tick up to one past the last delivered.
    """

    def __init__(self, watch: list[int], two_phase: bool):
        self.watch = list(watch)
        self.two_phase = two_phase
        self.last: tuple[int, int] | None = None     # (k, phase) of the last delivered clock
        self.last_payload = b""
        self.confirmed = -1                          # the newest tick a sense reply confirmed
        self.realtime: bool | None = None
        self._base: dict[int, int] | None = None     # the watched seqs of the last delivered clock
        self._before: tuple[tuple[int, int], bytes, dict | None] | None = None
        self._parked: list[tuple[dict, bytes]] = []   # clocks behind one not yet confirmed

    @property
    def tick(self) -> int:
        """The tick of the last delivered clock (−1: none yet)."""
        return -1 if self.last is None else self.last[0]

    def announced(self, j: int) -> int | None:
        """Agent j's seq as the last delivered clock announced it (None: not known)."""
        return None if self._base is None else self._base.get(j)

    def _seqs_ok(self, m: dict) -> bool:
        seqs, k = m["seqs"], m["k"]
        if self._base is None:             # (the first clock, or after a resync)
            return all(seqs[j] <= k for j in self.watch)
        last_k = self.last[0]
        for j, s0 in self._base.items():
            s = seqs[j]
            if s > k or s < s0 or s - s0 > k - last_k + 1:
                return False
        return True

    def check(self, m: dict, payload: bytes) -> tuple[bool, str | None]:
        """Whether to deliver clock ``m`` (its raw ``payload``), and the finding it makes."""
        k, phase, last = m["k"], m["phase"], self.last
        if m["end"]:
            top = self.confirmed if last is None else max(last[0], self.confirmed)
            return (True, None) if self.confirmed <= k <= top + 1 else (False, "implausible-tick")
        if (self.realtime is not None and (phase == 0) != self.realtime) or (phase == 2 and not self.two_phase):
            return False, "implausible-phase"
        if last is not None:
            if (k, phase) == last:
                return False, ("duplicate" if payload == self.last_payload else "conflict")
            if (k, phase) < last:
                if last[0] > self.confirmed and k >= self.confirmed:
                    self._parked = [*self._parked[-3:], (m, payload)]   # (the last one may not be the world's)
                    return False, None
                return False, "implausible-tick"
        if phase == 2 and last != (k, 1):
            return False, None             # (the phase 1 before it was missed: nothing to do in it)
        if not self._seqs_ok(m):
            return False, "implausible-seq"
        self._before = (last, self.last_payload, self._base) if last is not None else None
        self.last = (k, phase)
        self.last_payload = payload
        self.realtime = phase == 0
        seqs = m["seqs"]
        self._base = {j: seqs[j] for j in self.watch}
        return True, None

    def confirm(self, k: int) -> None:
        """A sense reply of the world's tick ``k`` came in."""
        if k > self.confirmed:
            self.confirmed = k
        if self.last is not None and self.last[0] <= k:
            self._parked = []

    def resync(self, k: int) -> list[dict]:
        """The world is at tick ``k``, behind the last delivered clock: go back to the
        clock before it (if it was not ahead too), else to just before tick k; returns
        the clocks heard meanwhile that follow from there, to deliver now."""
        if k > self.confirmed:
            self.confirmed = k
        parked, self._parked = sorted(self._parked, key=lambda c: (c[0]["k"], c[0]["phase"])), []
        if self.last is None or self.last[0] <= k:
            return []
        before = self._before
        if before is not None and before[0][0] <= k:
            self.last, self.last_payload, self._base = before
        else:
            self.last = (k - 1, 0) if self.realtime else (k - 1, 2 if self.two_phase else 1)
            self.last_payload, self._base = b"", None
        self._before = None
        return [m for m, payload in parked if self.check(m, payload)[0]]
