"""In-process transport: a deterministic broker for fast, single-process tests.

:class:`MemoryBus` plays the Zenoh router; :meth:`MemoryBus.transport` hands
out one :class:`MemoryTransport` per simulated process.  Semantics follow the
Zenoh backend (:mod:`swarm.transport.zenoh_backend`) as closely as a
synchronous broker can:

* keys are run-relative and live under ``swarm/<run>/``, so two runs on one
  bus never hear each other;
* key expressions use Zenoh syntax (``*`` one chunk, ``**`` any number of
  chunks, ``@``-chunks only match themselves) and Zenoh's canon-form rules;
  :func:`key_expr_intersects` is tested against ``zenoh.KeyExpr.intersects``;
* a transport hears its own publications, and its own queryables answer its
  own queries, as a Zenoh session does;
* liveliness is aggregated per key: watchers see a key appear when its first
  token is declared and vanish when its last token goes, as Zenoh reports it.

Delivery is synchronous and deterministic, with no threads: when ``put``
returns, every matching subscriber has run.  A ``put`` made *inside* a
callback is queued and delivered, in FIFO order, after that callback returns
(still before the outermost ``put`` returns), so chains of callbacks that
publish never recurse without bound.  ``get`` calls the matching queryables
directly, in declaration order.  The queue is per thread, so the bus may also
be used from several threads (each thread delivers its own puts).

This module imports nothing from Zenoh.  It also holds the key helpers shared
with the Zenoh backend (:func:`validate_run`, :func:`run_prefix`,
:func:`validate_key_expr`, :class:`CallbackGuard`).
"""

from __future__ import annotations

import logging
import re
import threading
from collections import deque
from typing import Any, Callable

from swarm.errors import Stop
from swarm.transport.base import (
    Deferred,
    LazyGet,
    LivelinessCallback,
    QueryHandler,
    SampleCallback,
)
from swarm.transport.inbox import QueueInbox

logger = logging.getLogger(__name__)

__all__ = [
    "CallbackGuard",
    "MemoryBus",
    "MemoryTransport",
    "key_expr_intersects",
    "run_prefix",
    "strip_prefix",
    "validate_key_expr",
    "validate_run",
]

_RUN_RE = re.compile(r"[A-Za-z0-9_.\-]+")
_FORBIDDEN_CHARS = ("#", "?", "$")


# --------------------------------------------------------------------------
# Keys
# --------------------------------------------------------------------------

def validate_run(run: str) -> str:
    """Check a run name and return it unchanged.

    :param run: the run name; non-empty, only ``[A-Za-z0-9_.-]``.
    :raises ValueError: naming the bad value otherwise.
    """
    if not isinstance(run, str) or not _RUN_RE.fullmatch(run):
        raise ValueError(
            f"invalid run name {run!r}: must be non-empty and use only "
            "letters, digits, '_', '.' and '-'")
    return run


def run_prefix(run: str) -> str:
    """Return the key prefix ``"swarm/<run>/"`` of a (validated) run."""
    return f"swarm/{validate_run(run)}/"


def strip_prefix(prefix: str, key: str) -> str:
    """Return ``key`` relative to ``prefix`` (unchanged if it lacks it)."""
    return key[len(prefix):] if key.startswith(prefix) else key


def validate_key_expr(key_expr: str) -> tuple[str, ...]:
    """Check a key expression in Zenoh canon form and split it into chunks.

    Accepted: non-empty ``/``-separated chunks; a chunk is ``*``, ``**`` or
    free of ``*``; no ``#``, ``?`` or ``$`` (Zenoh's ``$*`` sub-chunk wildcard
    is not supported here); canon form (no ``**/**``, no ``**/*``: write
    ``*/**``), exactly as ``zenoh.KeyExpr`` demands.

    :param key_expr: the expression (run-relative or absolute).
    :returns: its chunks.
    :raises ValueError: naming the expression and the rule it breaks.
    """
    if not isinstance(key_expr, str) or not key_expr:
        raise ValueError(f"invalid key expression {key_expr!r}: empty")
    chunks = tuple(key_expr.split("/"))
    for i, chunk in enumerate(chunks):
        if not chunk:
            raise ValueError(f"invalid key expression {key_expr!r}: empty chunk "
                             "(leading, trailing or double '/')")
        for ch in _FORBIDDEN_CHARS:
            if ch in chunk:
                raise ValueError(f"invalid key expression {key_expr!r}: "
                                 f"{ch!r} is not allowed")
        if "*" in chunk and chunk not in ("*", "**"):
            raise ValueError(f"invalid key expression {key_expr!r}: '*' must "
                             "be a whole chunk ('*' or '**')")
        if chunk == "**" and i + 1 < len(chunks) and chunks[i + 1] in ("*", "**"):
            raise ValueError(f"invalid key expression {key_expr!r}: not in canon "
                             f"form ('**/{chunks[i + 1]}' must be written "
                             f"'{'*/**' if chunks[i + 1] == '*' else '**'}')")
    return chunks


def _chunk_matches(a: str, b: str) -> bool:
    """Whether two single chunks (neither ``**``) can denote the same chunk."""
    if a == b:
        return True
    if a == "*":
        return not b.startswith("@")
    if b == "*":
        return not a.startswith("@")
    return False


def _chunks_intersect(a: tuple[str, ...], b: tuple[str, ...]) -> bool:
    """Whether two chunk sequences denote at least one common key.

    ``**`` matches zero or more chunks, ``*`` exactly one; neither matches a
    verbatim chunk (one starting with ``@``), which only matches itself.
    Dynamic programming over (i, j) positions; O(len(a) * len(b)).
    """
    memo: dict[tuple[int, int], bool] = {}

    def go(i: int, j: int) -> bool:
        if (i, j) in memo:
            return memo[(i, j)]
        if i == len(a):
            res = all(c == "**" for c in b[j:])
        elif j == len(b):
            res = all(c == "**" for c in a[i:])
        elif a[i] == "**":
            # ** matches nothing more, or swallows b[j] (unless verbatim).
            res = go(i + 1, j) or (not b[j].startswith("@") and go(i, j + 1))
        elif b[j] == "**":
            res = go(i, j + 1) or (not a[i].startswith("@") and go(i + 1, j))
        else:
            res = _chunk_matches(a[i], b[j]) and go(i + 1, j + 1)
        memo[(i, j)] = res
        return res

    return go(0, 0)


def key_expr_intersects(a: str, b: str) -> bool:
    """Whether key expressions ``a`` and ``b`` share at least one key.

    Pure-Python equivalent of ``zenoh.KeyExpr(a).intersects(b)`` for the
    syntax :func:`validate_key_expr` accepts.

    :raises ValueError: if either expression is invalid.
    """
    ca, cb = validate_key_expr(a), validate_key_expr(b)
    if "*" not in a and "*" not in b:
        return a == b
    return _chunks_intersect(ca, cb)


# --------------------------------------------------------------------------
# Callback containment (shared with the Zenoh backend)
# --------------------------------------------------------------------------

class CallbackGuard:
    """Runs user callbacks so that nothing they raise escapes.

    Every exception is counted in :attr:`errors` and logged with its
    traceback once per ``(kind, key)``; repeats are logged at DEBUG only.
    Thread-safe.

    :param name: used in log messages (e.g. the run name).
    """

    def __init__(self, name: str) -> None:
        self.name = name
        self.errors = 0
        self._logged: set[tuple[str, str]] = set()
        self._lock = threading.Lock()

    def call(self, kind: str, key: str, fn: Callable[..., Any], *args: Any) -> Any:
        """Return ``fn(*args)``, or ``None`` if it raised.

        :param kind: what is being called (``"subscriber"``, ``"queryable"``,
            ``"liveliness"``), for the log.
        :param key: the run-relative key the call is about, for the log.
        """
        try:
            return fn(*args)
        except BaseException as exc:  # noqa: BLE001 - nothing may escape
            self.record(kind, key, exc)
            return None

    def record(self, kind: str, key: str, exc: BaseException) -> None:
        """Log one failure (fully the first time per key), then count it.

        Counting last means that once :attr:`errors` reaches n, the n-th
        failure has been logged too.  A :class:`~swarm.errors.Stop` is no
        failure: a stop signal landed while a callback ran on the main thread
        (a local delivery inside its own ``put``), where it cannot propagate
        through Zenoh; the signal is noted, and the process's next stop check
        raises it.
        """
        if isinstance(exc, Stop):
            logger.debug("transport %s: a stop signal came during a %s callback for key %r; "
                         "left to the process's stop check", self.name, kind, key)
            return
        with self._lock:
            first = (kind, key) not in self._logged
            self._logged.add((kind, key))
        if first:
            logger.error("transport %s: %s callback for key %r raised "
                         "(further errors on this key are counted, not logged)",
                         self.name, kind, key,
                         exc_info=(type(exc), exc, exc.__traceback__))
        else:
            logger.debug("transport %s: %s callback for key %r raised again: %r",
                         self.name, kind, key, exc)
        with self._lock:
            self.errors += 1


# --------------------------------------------------------------------------
# The bus
# --------------------------------------------------------------------------

class _Entry:
    """One declaration (subscriber, queryable, token or watcher) on the bus."""

    __slots__ = ("owner", "kind", "full_expr", "fn", "active", "remote_only")

    def __init__(self, owner: "MemoryTransport", kind: str, full_expr: str,
                 fn: Callable[..., Any] | None, remote_only: bool = False) -> None:
        self.owner = owner
        self.kind = kind
        self.full_expr = full_expr
        self.fn = fn
        self.active = True
        self.remote_only = remote_only      # (a subscriber: not its own transport's puts)

    def close(self) -> None:
        """Undeclare this entry.  Idempotent."""
        self.owner._bus._undeclare(self)


class MemoryBus:
    """An in-process broker shared by any number of :class:`MemoryTransport`.

    Not a singleton: each test makes its own bus.
    """

    def __init__(self) -> None:
        self._lock = threading.RLock()
        self._subs: list[_Entry] = []
        self._queryables: list[_Entry] = []
        self._watchers: list[_Entry] = []
        #: full key -> tokens alive on it (insertion-ordered).
        self._tokens: dict[str, list[_Entry]] = {}
        self._local = threading.local()

    # ---- public -----------------------------------------------------------

    def transport(self, run: str) -> "MemoryTransport":
        """Open a new transport (one simulated process) on ``run``.

        :raises ValueError: if ``run`` is not a valid run name.
        """
        return MemoryTransport(self, run)

    def kill(self, transport: "MemoryTransport") -> None:
        """Simulate a crash of ``transport``'s process.

        Its liveliness tokens vanish (watchers elsewhere are told), its
        subscribers, queryables and watchers stop, and whatever it sends
        afterwards goes nowhere.  Idempotent.
        """
        if transport._bus is not self:
            raise ValueError("transport belongs to another bus")
        transport._killed = True
        self._shutdown(transport)
        for inbox in transport._inboxes:
            inbox.close()

    def alive_keys(self, run: str) -> list[str]:
        """Run-relative keys that have at least one liveliness token now."""
        prefix = run_prefix(run)
        with self._lock:
            return [strip_prefix(prefix, k) for k in self._tokens
                    if k.startswith(prefix)]

    # ---- delivery queue ---------------------------------------------------

    def _dispatch(self, job: Callable[[], None]) -> None:
        """Queue ``job`` on this thread and run the queue unless already running."""
        local = self._local
        if not hasattr(local, "queue"):
            local.queue = deque()
            local.draining = False
        local.queue.append(job)
        if local.draining:
            return
        local.draining = True
        try:
            while local.queue:
                local.queue.popleft()()
        finally:
            local.draining = False

    # ---- operations used by MemoryTransport ---------------------------------

    def _publish(self, full_key: str, payload: bytes, origin: "MemoryTransport | None" = None) -> None:
        """Deliver ``payload`` on ``full_key`` to every matching subscriber (but those
        of the publishing transport ``origin`` that take only remote samples)."""
        def job() -> None:
            with self._lock:
                targets = [s for s in self._subs
                           if key_expr_intersects(s.full_expr, full_key)
                           and not (s.remote_only and s.owner is origin)]
            for sub in targets:
                if sub.active:  # may have been undeclared by an earlier callback
                    owner = sub.owner
                    key = strip_prefix(owner._prefix, full_key)
                    owner._guard.call("subscriber", key, sub.fn, key, payload)
        self._dispatch(job)

    def _query(self, full_key: str, payload: bytes, timeout_s: float) -> list[bytes]:
        """Call every matching queryable now and return their replies (a deferred
        one waited for up to ``timeout_s``)."""
        with self._lock:
            targets = [q for q in self._queryables
                       if key_expr_intersects(q.full_expr, full_key)]
        replies: list[bytes] = []
        for q in targets:
            if not q.active:
                continue
            owner = q.owner
            key = strip_prefix(owner._prefix, full_key)
            reply = owner._guard.call("queryable", key, _checked_handler(q.fn), key, payload)
            if isinstance(reply, Deferred):
                reply = _wait_deferred(reply, timeout_s)
            if reply is not None:
                replies.append(bytes(reply))
        return replies

    def _declare(self, entry: _Entry, history: bool = False) -> None:
        """Register ``entry`` and send the notifications it causes."""
        notify: list[tuple[str, bool]] = []
        with self._lock:
            if entry.kind == "sub":
                self._subs.append(entry)
            elif entry.kind == "queryable":
                self._queryables.append(entry)
            elif entry.kind == "watch":
                self._watchers.append(entry)
                if history:
                    notify = [(k, True) for k in self._tokens
                              if key_expr_intersects(entry.full_expr, k)]
            elif entry.kind == "token":
                holders = self._tokens.setdefault(entry.full_expr, [])
                holders.append(entry)
                if len(holders) == 1:
                    notify = [(entry.full_expr, True)]
        if entry.kind == "watch":
            for full_key, alive in notify:
                self._notify_one(entry, full_key, alive)
        else:
            for full_key, alive in notify:
                self._notify(full_key, alive)

    def _undeclare(self, entry: _Entry) -> None:
        """Remove ``entry`` (idempotent) and send the notifications it causes."""
        vanished = False
        with self._lock:
            if not entry.active:
                return
            entry.active = False
            if entry.kind == "sub":
                self._subs.remove(entry)
            elif entry.kind == "queryable":
                self._queryables.remove(entry)
            elif entry.kind == "watch":
                self._watchers.remove(entry)
            elif entry.kind == "token":
                holders = self._tokens[entry.full_expr]
                holders.remove(entry)
                if not holders:
                    del self._tokens[entry.full_expr]
                    vanished = True
            entry.owner._entries.discard(entry)
        if vanished:
            self._notify(entry.full_expr, False)

    def _notify(self, full_key: str, alive: bool) -> None:
        """Tell every matching watcher that ``full_key`` appeared/vanished."""
        with self._lock:
            targets = [w for w in self._watchers
                       if key_expr_intersects(w.full_expr, full_key)]
        for w in targets:
            self._notify_one(w, full_key, alive)

    def _notify_one(self, watcher: _Entry, full_key: str, alive: bool) -> None:
        """Queue one liveliness notification for ``watcher``."""
        def job() -> None:
            if watcher.active:
                owner = watcher.owner
                key = strip_prefix(owner._prefix, full_key)
                owner._guard.call("liveliness", key, watcher.fn, key, alive)
        self._dispatch(job)

    def _shutdown(self, transport: "MemoryTransport") -> None:
        """Undeclare everything ``transport`` declared: listeners, then tokens."""
        with self._lock:
            transport._closed = True
            entries = sorted(transport._entries, key=lambda e: e.kind == "token")
        for entry in entries:
            self._undeclare(entry)


def _checked_handler(fn: QueryHandler) -> Callable[[str, bytes], "bytes | Deferred | None"]:
    """Wrap a query handler so that a reply other than bytes or a Deferred counts as an error."""
    def run(key: str, payload: bytes) -> "bytes | Deferred | None":
        reply = fn(key, payload)
        if reply is None or isinstance(reply, Deferred):
            return reply
        if isinstance(reply, (bytes, bytearray, memoryview)):
            return bytes(reply)
        raise TypeError(f"query handler returned {type(reply).__name__}, "
                        "expected bytes or None")
    return run


def _wait_deferred(d: Deferred, timeout_s: float) -> bytes | None:
    """A deferred reply, waited for (None if none came within ``timeout_s``)."""
    done, box = threading.Event(), []
    d.bind(lambda payload: (box.append(payload), done.set()))
    if not done.wait(timeout_s):
        d.resolve(None)                  # (the query timed out: a later reply goes nowhere)
    return box[0] if box else None


class MemoryTransport:
    """One simulated process on a :class:`MemoryBus`; implements ``Transport``.

    Create it with :meth:`MemoryBus.transport`.  After :meth:`close` (or
    :meth:`MemoryBus.kill`) ``put`` is a no-op and ``get`` returns ``[]``;
    declaring anything new raises ``RuntimeError``.

    Attributes:
        run: the run name.
        callback_errors: number of callback/handler exceptions contained.
    """

    def __init__(self, bus: MemoryBus, run: str) -> None:
        self.run = validate_run(run)
        self._bus = bus
        self._prefix = run_prefix(run)
        self._guard = CallbackGuard(f"memory:{run}")
        self._entries: set[_Entry] = set()
        self._inboxes: list[QueueInbox] = []
        self._closed = False
        self._killed = False

    def __repr__(self) -> str:
        state = "killed" if self._killed else "closed" if self._closed else "open"
        return f"<MemoryTransport run={self.run!r} {state}>"

    @property
    def callback_errors(self) -> int:
        """Number of exceptions raised by this transport's callbacks."""
        return self._guard.errors

    @property
    def closed(self) -> bool:
        """Whether :meth:`close` or :meth:`MemoryBus.kill` was called."""
        return self._closed

    def _full(self, key_expr: str) -> str:
        """Validate a run-relative expression and return it prefixed."""
        validate_key_expr(key_expr)
        return self._prefix + key_expr

    def _add(self, kind: str, key_expr: str, fn: Callable[..., Any] | None,
             history: bool = False, remote_only: bool = False) -> _Entry:
        """Declare a new entry of ``kind`` on ``key_expr``."""
        full = self._full(key_expr)
        if self._closed:
            raise RuntimeError(f"{self!r}: cannot declare {kind} on a closed transport")
        entry = _Entry(self, kind, full, fn, remote_only)
        with self._bus._lock:
            self._entries.add(entry)
        self._bus._declare(entry, history=history)
        return entry

    # ---- Transport --------------------------------------------------------

    def put(self, key: str, payload: bytes) -> None:
        """Publish ``payload`` on ``key``; delivered before this returns
        (or, inside a callback, right after that callback)."""
        full = self._full(key)
        if self._closed:
            logger.debug("%r: put on %r after close dropped", self, key)
            return
        self._bus._publish(full, bytes(payload), self)

    def subscribe(self, key_expr: str, callback: SampleCallback, *, remote_only: bool = False) -> _Entry:
        """Call ``callback(key, payload)`` for each sample matching ``key_expr``
        (``remote_only``: not for this transport's own puts)."""
        return self._add("sub", key_expr, callback, remote_only=remote_only)

    def subscribe_pull(self, key_expr: str, capacity: int = 1024) -> QueueInbox:
        """Keep each sample matching ``key_expr`` in a :class:`QueueInbox` to pull from
        (filled on the publisher's thread, as a callback subscription is called)."""
        holder: list[_Entry] = []
        inbox = QueueInbox(capacity, on_close=lambda: holder[0].close() if holder else None)
        holder.append(self._add("sub", key_expr, inbox.push))
        self._inboxes.append(inbox)
        return inbox

    def queryable(self, key_expr: str, handler: QueryHandler) -> _Entry:
        """Answer ``get`` on ``key_expr`` with ``handler(key, payload)``."""
        return self._add("queryable", key_expr, handler)

    def get(self, key: str, payload: bytes = b"", timeout_s: float = 1.0) -> list[bytes]:
        """Call the matching queryables now and return their replies.

        :param timeout_s: how long a deferred reply is waited for (the
            rest is delivered synchronously).
        """
        full = self._full(key)
        if self._closed:
            return []
        return self._bus._query(full, bytes(payload), timeout_s)

    def get_async(self, key: str, payload: bytes = b"", timeout_s: float = 1.0) -> LazyGet:
        """:meth:`get` when the result is asked for (the bus delivers synchronously)."""
        return LazyGet(self.get, key, payload, timeout_s)

    def liveliness_token(self, key: str) -> _Entry:
        """Declare presence on ``key`` until the token (or transport) closes."""
        return self._add("token", key, None)

    def watch_liveliness(self, key_expr: str, callback: LivelinessCallback,
                         history: bool = True) -> _Entry:
        """Call ``callback(key, alive)`` as tokens on ``key_expr`` come and go;
        with ``history`` the keys alive now are reported first."""
        return self._add("watch", key_expr, callback, history=history)

    def alive_now(self, key_expr: str, timeout_s: float = 1.0) -> list[str]:
        """The keys matching ``key_expr`` with a token now."""
        full = self._full(key_expr)
        with self._bus._lock:
            keys = [k for k in self._bus._tokens if key_expr_intersects(full, k)]
        return sorted(strip_prefix(self._prefix, k) for k in keys)

    def close(self) -> None:
        """Undeclare everything (watchers first, tokens last), close the inboxes.  Idempotent."""
        self._bus._shutdown(self)
        for inbox in self._inboxes:
            inbox.close()
