"""The transport seam: the one interface every process talks through.

Agents, the world and the launcher never touch Zenoh directly; they hold a
:class:`Transport`.  Backends: :mod:`swarm.transport.zenoh_backend` (real
processes, real network) and :mod:`swarm.transport.memory` (one process, for
fast tests).  Fault injection (:mod:`swarm.faults.layer`) wraps a
Transport and is itself a Transport, so the controller never knows.

Keys are plain strings *relative to the run*: ``"event/3"``, ``"clock"``.
A backend prefixes them with ``swarm/<run>/`` so two runs never hear each
other.  Payloads are ``bytes``; keys and schemas live in :mod:`swarm.protocol`.

Callbacks run on a backend thread.  They must not raise (a backend catches and
counts what escapes) and must not block for long.  A *pull* subscription
(:meth:`Transport.subscribe_pull`) runs no callback: the samples wait in a
bounded :class:`Inbox` until the thread that needs them takes them.
"""

from __future__ import annotations

import threading
from typing import Callable, Protocol, runtime_checkable

#: ``callback(key, payload)`` for a subscription; ``key`` is run-relative.
SampleCallback = Callable[[str, bytes], None]
#: ``handler(key, payload) -> reply`` for a queryable; ``None`` means no reply,
#: a :class:`Deferred` a reply given later.
QueryHandler = Callable[[str, bytes], "bytes | Deferred | None"]
#: ``callback(key, alive)`` for liveliness changes; ``key`` is run-relative.
LivelinessCallback = Callable[[str, bool], None]


class Closeable(Protocol):
    def close(self) -> None: ...


class Deferred:
    """A query's reply given later: a handler returns one at once and calls
    :meth:`resolve` once, from any thread (None: no reply).  The query stays
    open until then, or until the querier's timeout."""

    __slots__ = ("_lock", "_send", "_value", "_done")

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._send: Callable[[bytes | None], None] | None = None
        self._value: bytes | None = None
        self._done = False

    def resolve(self, payload: bytes | None) -> None:
        """Reply with ``payload`` (None: none); a second call is ignored."""
        with self._lock:
            if self._done:
                return
            self._done, self._value, send = True, payload, self._send
        if send is not None:
            send(payload)

    def bind(self, send: Callable[[bytes | None], None]) -> None:
        """(backend) How to send the reply: at once if it was resolved already."""
        with self._lock:
            if not self._done:
                self._send = send
                return
            value = self._value
        send(value)


class PendingReplies(Protocol):
    """The replies of a query sent by :meth:`Transport.get_async`."""

    def result(self) -> list[bytes]:
        """The reply payloads, waiting for them up to the query's timeout."""


class LazyGet:
    """``get_async`` of a backend whose queries do not overlap the caller's work:
    the query is sent when its result is asked for, as :meth:`Transport.get`."""

    __slots__ = ("_get", "_args")

    def __init__(self, get: Callable[..., list[bytes]], key: str, payload: bytes, timeout_s: float) -> None:
        self._get, self._args = get, (key, payload, timeout_s)

    def result(self) -> list[bytes]:
        return self._get(*self._args)


@runtime_checkable
class Inbox(Protocol):
    """The samples of a pull subscription, oldest first, ``(key, payload)`` with a
    run-relative key; bounded (a full inbox makes delivery wait for room)."""

    hops: int   #: thread hand-offs a sample makes on its way to the puller

    def recv(self, timeout_s: float | None = None) -> "tuple[str, bytes] | None":
        """The next sample, waiting at most ``timeout_s`` (None: until one comes);
        None on timeout, or once the inbox (or its transport) is closed."""

    def try_recv(self) -> "tuple[str, bytes] | None":
        """The next sample if one is there now, else None."""

    def close(self) -> None:
        """Undeclare the subscription; a waiting ``recv`` returns None.  Idempotent."""


@runtime_checkable
class Transport(Protocol):
    """Publish, subscribe, query, presence.  All keys are run-relative."""

    run: str

    def put(self, key: str, payload: bytes) -> None:
        """Publish ``payload`` on ``key`` (fire and forget)."""

    def subscribe(self, key_expr: str, callback: SampleCallback, *, remote_only: bool = False) -> Closeable:
        """Call ``callback(key, payload)`` for every sample matching ``key_expr``
        (Zenoh key expression syntax, e.g. ``"event/*"``); with ``remote_only``
        only those other sessions put, never this one's own."""

    def subscribe_pull(self, key_expr: str, capacity: int = 1024) -> Inbox:
        """Keep every sample matching ``key_expr`` in an :class:`Inbox` of
        ``capacity`` samples for the caller to pull (no callback thread)."""

    def queryable(self, key_expr: str, handler: QueryHandler) -> Closeable:
        """Answer ``get`` on ``key_expr`` with ``handler(key, payload)``."""

    def get(self, key: str, payload: bytes = b"", timeout_s: float = 1.0) -> list[bytes]:
        """Query ``key`` and return the reply payloads (empty list on timeout)."""

    def get_async(self, key: str, payload: bytes = b"", timeout_s: float = 1.0) -> PendingReplies:
        """Query ``key`` and return at once; the replies are the result's (a backend
        may send the query only then: :class:`LazyGet`)."""

    def liveliness_token(self, key: str) -> Closeable:
        """Declare presence on ``key`` (e.g. ``"alive/3"``) until closed."""

    def watch_liveliness(self, key_expr: str, callback: LivelinessCallback,
                         history: bool = True) -> Closeable:
        """Call ``callback(key, alive)`` when tokens on ``key_expr`` appear or
        vanish; with ``history`` the tokens alive now are reported first."""

    def alive_now(self, key_expr: str, timeout_s: float = 1.0) -> list[str]:
        """The keys matching ``key_expr`` that have a liveliness token now (asked
        of the network; at most ``timeout_s``)."""

    def close(self) -> None:
        """Undeclare everything and close the session.  Idempotent."""
