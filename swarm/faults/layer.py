"""Fault injection as a Transport that wraps a Transport.

:class:`FaultyTransport` applies a :class:`~swarm.faults.FaultPlan` on the
*receiving* side (a per-link fault needs the receiver, and on pub/sub only the
receiver knows it is one): every sample on a faulted channel passes through
:func:`~swarm.faults.decide` and is delivered, dropped, duplicated or held
until its due tick (:meth:`FaultyTransport.release_due`) or time.  The
controller holds it like any other Transport and never knows.
:class:`FaultCounters` counts per channel what happened.

Semantics, the counters and their identities: docs/faults.md, "The fault
layer" and "Counters".
"""

from __future__ import annotations

import heapq
import itertools
import logging
import numbers
import threading
from collections import deque
from typing import Any, Callable, Mapping

from swarm.clock import WALL, Clock
from swarm.faults.plan import CHANNELS, WORLD, Decision, FaultPlan, decide, max_sense_delay_ticks
from swarm.protocol import keys
from swarm.transport.base import (Closeable, LazyGet, LivelinessCallback, QueryHandler, SampleCallback,
                                  Transport)
from swarm.transport.inbox import QueueInbox

__all__ = ["FaultCounters", "FaultyTransport", "default_channel_of", "COUNTER_NAMES"]

log = logging.getLogger(__name__)

COUNTER_NAMES = ("published", "received", "rejected", "dropped", "delayed", "reordered",
                 "pending", "discarded", "delivered", "duplicated")

ChannelOf = Callable[[str], "tuple[str, int] | None"]


def default_channel_of(key: str) -> tuple[str, int] | None:
    """Channel and sender of a run-relative key: ``event/<i>`` -> ("event",
    i), ``cmd/<i>`` -> ("cmd", i), ``sense/<i>`` -> ("sense", WORLD); any
    other key -> ``None`` (not faulted)."""
    parsed = keys.parse(key)
    if parsed is None:
        return None
    name, ident = parsed
    if name in ("event", "cmd"):
        return name, ident
    if name == "sense":
        return "sense", WORLD
    return None


class FaultCounters:
    """Thread-safe per-channel fault counters (names in :data:`COUNTER_NAMES`)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._c: dict[str, dict[str, int]] = {ch: dict.fromkeys(COUNTER_NAMES, 0) for ch in CHANNELS}

    def add(self, channel: str, name: str, n: int = 1) -> None:
        """Add ``n`` to counter ``name`` of ``channel``."""
        with self._lock:
            self._c[channel][name] += n

    def get(self, channel: str, name: str) -> int:
        with self._lock:
            return self._c[channel][name]

    def to_dict(self) -> dict[str, dict[str, int]]:
        """``{channel: {name: n}}`` plus a ``"total"`` entry, for summary.json."""
        with self._lock:
            out = {ch: dict(v) for ch, v in self._c.items()}
        out["total"] = {n: sum(out[ch][n] for ch in CHANNELS) for n in COUNTER_NAMES}
        return out

    @classmethod
    def merge(cls, *parts: "FaultCounters | Mapping[str, Mapping[str, int]]") -> "FaultCounters":
        """Sum several processes' counters (objects or their ``to_dict()``;
        a ``"total"`` entry is ignored and recomputed)."""
        out = cls()
        for part in parts:
            d = part.to_dict() if isinstance(part, FaultCounters) else part
            for ch in CHANNELS:
                for name, n in d.get(ch, {}).items():
                    if name not in COUNTER_NAMES:
                        raise ValueError(f"{ch}.{name}: unknown fault counter")
                    out._c[ch][name] += int(n)
        return out

    def violations(self) -> list[str]:
        """The counter identities (docs/faults.md, "Counters") that do not hold;
        empty when all do."""
        bad = []
        d = self.to_dict()
        for ch in (*CHANNELS, "total"):
            c = d[ch]
            rhs = c["rejected"] + c["dropped"] + c["pending"] + c["discarded"] + c["delivered"] - c["duplicated"]
            if c["received"] != rhs:
                bad.append(f"{ch}: received {c['received']} != rejected + dropped + pending + "
                           f"discarded + delivered - duplicated = {rhs}")
            if c["reordered"] > c["delayed"]:
                bad.append(f"{ch}: reordered {c['reordered']} > delayed {c['delayed']}")
            if c["duplicated"] > c["delivered"]:
                bad.append(f"{ch}: duplicated {c['duplicated']} > delivered {c['delivered']}")
        return bad


class _Subscription:
    """Handle returned by :meth:`FaultyTransport.subscribe`."""

    def __init__(self, callback: SampleCallback) -> None:
        self.callback = callback
        self.closed = False
        self.inner: Closeable | None = None

    def close(self) -> None:
        self.closed = True
        if self.inner is not None:
            self.inner.close()


class FaultyTransport:
    """A Transport that applies a fault plan to what it receives (docs/faults.md).

    Usage::

        tx = FaultyTransport(inner, plan, me=3, tick=TickClock(), counters=FaultCounters(),
                             channel_of=default_channel_of, seq_of=my_seq_of)
        tx.subscribe(keys.EVENT_ANY, on_event)
        tx.release_due(k)    # lockstep: in tick k, after its fresh messages arrived

    Parameters
    ----------
    inner : any :class:`~swarm.transport.base.Transport`.
    plan : the fault plan.
    me : this process as a link endpoint: an agent id, or ``"world"`` (:data:`~swarm.faults.WORLD`).
    tick : ``() -> int``, the current tick (a :class:`swarm.clock.TickClock`): the sent tick of a
        message when ``tick_of`` gives none, and the seq and tick of a sensing query.
    counters : the :class:`FaultCounters` to add to (may be shared).
    channel_of : ``key -> (channel, sender) | None``; ``None``: not subject to faults (passed
        through, not counted).  :func:`default_channel_of` is the run's.
    seq_of : ``payload -> int | None``, the message's seq (event seq; k for a command); ``None``
        or an exception rejects the payload (not delivered, counted, logged).
    tick_of : ``payload -> int | None``, the tick it was sent (its k), for fault windows
        (default ``tick()``): give it, so that a window's edge never depends on arrival time.
    realtime : False: holds are ``Decision.delay_ticks``, released by :meth:`release_due`;
        True: ``Decision.delay_ms``, released by a timer thread that :meth:`close` stops.
    clock : the :class:`swarm.clock.Clock` of realtime holds (default the wall clock).
    fault_log_size : bound of the in-memory fault log (:meth:`fault_log`; 0 disables it).
    """

    def __init__(self, inner: Transport, plan: FaultPlan, me: int | str,
                 tick: Callable[[], int], counters: FaultCounters,
                 channel_of: ChannelOf, seq_of: Callable[[bytes], "int | None"], *,
                 tick_of: Callable[[bytes], "int | None"] | None = None,
                 realtime: bool = False, clock: Clock = WALL, fault_log_size: int = 1000) -> None:
        if me == "world":
            self.me = WORLD
        elif isinstance(me, int) and not isinstance(me, bool) and me >= 0:
            self.me = me
        else:
            raise ValueError(f"me = {me!r}: expected an agent id (int >= 0) or 'world'")
        self.inner = inner
        self.run = inner.run
        self.plan = plan
        self.tick = tick
        self.clock = clock
        self.counters = counters
        self.channel_of = channel_of
        self.seq_of = seq_of
        self.tick_of = tick_of
        self.realtime = realtime
        self._lock = threading.Lock()
        self._order = itertools.count()
        self._held: list[tuple[Any, ...]] = []  # heap
        self._sense_history: dict[str, dict[int, list[bytes]]] = {}
        self._sense_keep = max_sense_delay_ticks(plan)
        self._log: deque[dict[str, Any]] = deque(maxlen=max(0, fault_log_size))
        self._closed = False
        self._inboxes: list[QueueInbox] = []
        self._timer: threading.Thread | None = None
        self._wake = threading.Condition(self._lock)
        if realtime:
            for i, f in enumerate(plan.message):
                if f.kind == "delay" and f.delay_ms == 0.0 and f.delay_ticks != 0:
                    log.warning("fault message[%d] delays only in ticks; it has no effect in realtime", i)

    # ------------------------------------------------------------------ Transport

    def put(self, key: str, payload: bytes) -> None:
        """Publish through the inner transport (counted as published)."""
        ch = self.channel_of(key)
        if ch is not None:
            self.counters.add(ch[0], "published")
        self.inner.put(key, payload)

    def subscribe(self, key_expr: str, callback: SampleCallback, *, remote_only: bool = False) -> Closeable:
        """Subscribe through the inner transport, with faults applied."""
        sub = _Subscription(callback)
        sub.inner = self.inner.subscribe(key_expr, lambda k, p: self._on_sample(sub, k, p), remote_only=remote_only)
        return sub

    def subscribe_pull(self, key_expr: str, capacity: int = 1024) -> QueueInbox:
        """A pull subscription with faults applied: the samples take the same path as a
        callback subscription's (dropped, duplicated, held and released alike) and wait in
        a :class:`~swarm.transport.inbox.QueueInbox` for the caller (``hops`` 2: the inner
        transport's callback thread, then the caller's).  A single key that no fault applies
        to (``channel_of`` is None: the clock) is the inner transport's own pull subscription."""
        if "*" not in key_expr and "$" not in key_expr and self.channel_of(key_expr) is None:
            return self.inner.subscribe_pull(key_expr, capacity)
        sub = _Subscription(lambda key, payload: None)
        inbox = QueueInbox(capacity, clock=self.clock, on_close=sub.close)   # (closing it undeclares)
        inbox.hops = 2
        sub.callback = inbox.push
        sub.inner = self.inner.subscribe(key_expr, lambda k, p: self._on_sample(sub, k, p))
        with self._lock:
            self._inboxes.append(inbox)
        return inbox

    def queryable(self, key_expr: str, handler: QueryHandler) -> Closeable:
        """Passed through unchanged (sense faults act at the querying agent)."""
        return self.inner.queryable(key_expr, handler)

    def get_async(self, key: str, payload: bytes = b"", timeout_s: float = 1.0) -> LazyGet:
        """:meth:`get` when the result is asked for: a sense fault acts at the tick of the query."""
        return LazyGet(self.get, key, payload, timeout_s)

    def get(self, key: str, payload: bytes = b"", timeout_s: float = 1.0) -> list[bytes]:
        """Query through the inner transport; sense faults applied (module
        docstring)."""
        ch = self.channel_of(key)
        replies = self.inner.get(key, payload, timeout_s)
        if ch is None or ch[0] != "sense" or ch[1] == self.me:
            return replies
        channel, sender = ch
        tick = int(self.tick())
        self.counters.add(channel, "received")
        with self._lock:
            hist = self._sense_history.setdefault(key, {})
            hist[tick] = list(replies)
            for old in [t for t in hist if t < tick - self._sense_keep]:
                del hist[old]
        d = decide(self.plan, channel, sender, self.me, tick, tick)
        if d.dropped:
            self._record(channel, sender, tick, tick, d, "drop")
            self.counters.add(channel, "dropped")
            return []
        if self.realtime and d.delay_ms > 0:
            self._record(channel, sender, tick, tick, d, "delay")
            self.counters.add(channel, "delayed")
            self.clock.sleep(d.delay_ms / 1000.0)
        elif not self.realtime and d.delay_ticks > 0:
            with self._lock:
                old = self._sense_history[key].get(tick - d.delay_ticks)
            if old is None:
                self._record(channel, sender, tick, tick, d, "drop (no reply that old)")
                self.counters.add(channel, "dropped")
                return []
            self._record(channel, sender, tick, tick, d, "delay")
            self.counters.add(channel, "delayed")
            replies = list(old)
        self.counters.add(channel, "delivered")
        return replies

    def liveliness_token(self, key: str) -> Closeable:
        return self.inner.liveliness_token(key)

    def watch_liveliness(self, key_expr: str, callback: LivelinessCallback,
                         history: bool = True) -> Closeable:
        return self.inner.watch_liveliness(key_expr, callback, history)

    def alive_now(self, key_expr: str, timeout_s: float = 1.0) -> list[str]:
        return self.inner.alive_now(key_expr, timeout_s)

    def close(self) -> None:
        """Stop the timer thread, discard held messages, close the inner
        transport.  Idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            held, self._held = self._held, []
            self._wake.notify_all()
            timer = self._timer
            inboxes = list(self._inboxes)
        for entry in held:
            self._discard(entry)
        for inbox in inboxes:
            inbox.close()
        if timer is not None and timer is not threading.current_thread():
            timer.join(timeout=5.0)
            if timer.is_alive():  # pragma: no cover - a callback blocked for 5 s
                log.error("fault timer thread did not stop")
        self.inner.close()

    # ------------------------------------------------------------------ holding

    def release_due(self, tick: int) -> int:
        """Lockstep: deliver every held message due at or before ``tick``, in
        (due tick, sent tick, sender, seq) order, in the caller's thread.
        Returns the number of messages (not copies) released.  In realtime
        the timer thread releases them and this returns 0."""
        if self.realtime:
            return 0
        due = []
        with self._lock:
            while self._held and self._held[0][0] <= tick:
                due.append(heapq.heappop(self._held))
        for entry in due:
            self._release(entry)
        return len(due)

    def pending(self) -> int:
        """Messages held now."""
        with self._lock:
            return len(self._held)

    def fault_log(self) -> list[dict[str, Any]]:
        """A copy of the bounded log of injected faults (the newest, oldest first)."""
        with self._lock:
            return list(self._log)

    # ------------------------------------------------------------------ internals

    def _on_sample(self, sub: _Subscription, key: str, payload: bytes) -> None:
        if sub.closed:
            return
        ch = self.channel_of(key)
        if ch is None or ch[1] == self.me:
            self._call(sub, key, payload)
            return
        channel, sender = ch
        self.counters.add(channel, "received")
        try:
            seq = self.seq_of(payload)
        except Exception:  # noqa: BLE001 - undecodable payloads are rejected, never raised
            seq = None
        if seq is None or isinstance(seq, bool) or not isinstance(seq, numbers.Integral):
            self.counters.add(channel, "rejected")
            self._record(channel, sender, None, None, None, "reject")
            return
        seq = int(seq)
        sent_tick = None
        if self.tick_of is not None:
            try:
                sent_tick = self.tick_of(payload)
            except Exception:  # noqa: BLE001
                sent_tick = None
        if sent_tick is None:
            sent_tick = int(self.tick())
        d = decide(self.plan, channel, sender, self.me, seq, sent_tick)
        if d.dropped:
            self.counters.add(channel, "dropped")
            self._record(channel, sender, seq, sent_tick, d, "drop")
            return
        hold_ticks = 0 if self.realtime else d.delay_ticks
        hold_ms = d.delay_ms if self.realtime else 0.0
        if hold_ticks > 0 or hold_ms > 0:
            self.counters.add(channel, "delayed")
            if d.reordered:
                self.counters.add(channel, "reordered")
            self.counters.add(channel, "pending")
            action = "+".join(r.split("[")[0] for r in d.reasons)
            self._record(channel, sender, seq, sent_tick, d, action)
            with self._lock:
                if self._closed:
                    closed = True
                else:
                    closed = False
                    if self.realtime:
                        due: float = self.clock.now() + hold_ms / 1000.0
                    else:
                        due = sent_tick + hold_ticks
                    heapq.heappush(self._held, (due, sent_tick, sender, seq, next(self._order),
                                                channel, key, payload, d.deliver_copies, sub))
                    if self.realtime:
                        self._ensure_timer()
                        self._wake.notify_all()
            if closed:
                self.counters.add(channel, "pending", -1)
                self.counters.add(channel, "discarded")
            return
        if d.deliver_copies > 1:
            self._record(channel, sender, seq, sent_tick, d, "duplicate")
        self._deliver(channel, sub, key, payload, d.deliver_copies)

    def _release(self, entry: tuple[Any, ...]) -> None:
        _, sent_tick, sender, seq, _, channel, key, payload, copies, sub = entry
        self.counters.add(channel, "pending", -1)
        if sub.closed:
            self.counters.add(channel, "discarded")
            return
        log.debug("fault release channel=%s sender=%s receiver=%s seq=%s sent_tick=%s",
                  channel, sender, self.me, seq, sent_tick)
        self._deliver(channel, sub, key, payload, copies)

    def _discard(self, entry: tuple[Any, ...]) -> None:
        channel = entry[5]
        self.counters.add(channel, "pending", -1)
        self.counters.add(channel, "discarded")

    def _deliver(self, channel: str, sub: _Subscription, key: str, payload: bytes, copies: int) -> None:
        self.counters.add(channel, "delivered", copies)
        if copies > 1:
            self.counters.add(channel, "duplicated", copies - 1)
        for _ in range(copies):
            self._call(sub, key, payload)

    def _call(self, sub: _Subscription, key: str, payload: bytes) -> None:
        try:
            sub.callback(key, payload)
        except Exception:  # noqa: BLE001 - callbacks must not raise; never let one kill a release
            log.exception("subscription callback raised on %s", key)

    def _record(self, channel: str, sender: int, seq: int | None, tick: int | None,
                d: Decision | None, action: str) -> None:
        log.debug("fault %s channel=%s sender=%s receiver=%s seq=%s tick=%s reasons=%s",
                  action, channel, sender, self.me, seq, tick, d.reasons if d else ())
        if self._log.maxlen == 0:
            return
        entry = {"channel": channel, "sender": sender, "receiver": self.me, "seq": seq,
                 "tick": tick, "action": action, "reasons": list(d.reasons) if d else [],
                 "copies": d.deliver_copies if d else 0,
                 "delay_ticks": d.delay_ticks if d else 0, "delay_ms": d.delay_ms if d else 0.0}
        with self._lock:
            self._log.append(entry)

    def _ensure_timer(self) -> None:
        """Start the realtime release thread (caller holds ``self._lock``)."""
        if self._timer is None:
            self._timer = threading.Thread(target=self._timer_loop, name="fault-timer", daemon=True)
            self._timer.start()

    def _timer_loop(self) -> None:
        clock = self.clock
        while True:
            with self._lock:
                while not self._closed and (not self._held or self._held[0][0] > clock.now()):
                    timeout = None if not self._held else max(0.0, self._held[0][0] - clock.now())
                    clock.wait(self._wake, timeout)
                if self._closed:
                    return
                now = clock.now()
                due = []
                while self._held and self._held[0][0] <= now:
                    due.append(heapq.heappop(self._held))
            for entry in due:
                self._release(entry)

