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

from typing import Callable, Protocol, runtime_checkable

#: ``callback(key, payload)`` for a subscription; ``key`` is run-relative.
SampleCallback = Callable[[str, bytes], None]
#: ``handler(key, payload) -> reply`` for a queryable; ``None`` means no reply.
QueryHandler = Callable[[str, bytes], "bytes | None"]
#: ``callback(key, alive)`` for liveliness changes; ``key`` is run-relative.
LivelinessCallback = Callable[[str, bool], None]


class Closeable(Protocol):
    def close(self) -> None: ...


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
