"""Zenoh backend of :class:`swarm.transport.base.Transport` (eclipse-zenoh 1.10).

One :class:`ZenohTransport` is one Zenoh session.  In a local run the world's
session is the router (``mode="router"``, ``listen=[endpoint]``) and every
agent is a client of it (``mode="client"``, ``connect=[endpoint]``); for
containers or several hosts a standalone router plays that role.  The session
is configured so that a run only ever talks to the endpoints it was given (no
scouting, no gossip, no default listeners, no shared memory).  Every entity is
declared ``indirect=False`` and its callbacks run on this transport's two
daemon dispatcher threads (or, with ``direct_callbacks``, on Zenoh's own), so
an unclosed transport never blocks exit.  Zenoh is imported when the first
transport is created, so ``import swarm.transport`` stays light.

How Zenoh 1.10.2 behaves where this module relies on it (opening, reconnection,
the runtime layouts, callbacks, liveliness): docs/zenoh.md.
"""

from __future__ import annotations

import atexit
import json
import logging
import os
import queue
import socket
import threading
import time
from types import ModuleType
from typing import Any, Callable, Iterable, Sequence

from swarm.transport.base import Deferred, LivelinessCallback, QueryHandler, SampleCallback
from swarm.transport.memory import (
    CallbackGuard,
    run_prefix,
    strip_prefix,
    validate_key_expr,
    validate_run,
)

logger = logging.getLogger(__name__)

__all__ = [
    "ZENOH_RUNTIME",
    "ZenohTransport",
    "apply_zenoh_runtime_env",
    "build_config_entries",
    "downsampling_config",
    "free_tcp_endpoint",
    "zenoh_runtime_env",
]

#: Zenoh runtime layout for small processes: one application worker thread
#: that also does accept/tx/rx/net work (docs/zenoh.md, "Runtime and threads").
ZENOH_RUNTIME = ("(app: (worker_threads: 1), acc: (handover: app), "
                 "tx: (handover: app), rx: (handover: app), net: (handover: app))")

_MODES = ("client", "peer", "router")


def zenoh_runtime_env(mode: str = "client") -> dict[str, str]:
    """Environment entries to give a child process before it opens Zenoh.

    The launcher merges this into each child's environment.  It must be in the
    environment before the child's first ``zenoh.open`` (Zenoh reads it once,
    when its runtime starts).

    Only for client processes: a *router* on this single-worker runtime
    deadlocks under load (its one worker blocks in the receive path, waiting
    to forward a ``CongestionControl.BLOCK`` message into a transmit queue
    that only that same worker would drain; reproduced with
    ``bench/transport_latency.py --fanout 6 --runtime all``).

    :param mode: the session mode the child will open (``"client"``,
        ``"peer"`` or ``"router"``).
    :returns: ``{"ZENOH_RUNTIME": ZENOH_RUNTIME}`` for clients and peers,
        ``{}`` for routers (Zenoh's default runtime).
    """
    if mode not in _MODES:
        raise ValueError(f"invalid zenoh mode {mode!r}: expected one of {_MODES}")
    return {} if mode == "router" else {"ZENOH_RUNTIME": ZENOH_RUNTIME}


def apply_zenoh_runtime_env(environ: Any = None) -> bool:
    """Put :data:`ZENOH_RUNTIME` into this process's environment if absent.

    Only has an effect if called before the process's first ``zenoh.open``,
    and only meant for client processes (see :func:`zenoh_runtime_env`).

    :param environ: the mapping to update (default ``os.environ``).
    :returns: whether the value was set (False if already present).
    """
    env = os.environ if environ is None else environ
    if "ZENOH_RUNTIME" in env:
        return False
    env["ZENOH_RUNTIME"] = ZENOH_RUNTIME
    return True


def free_tcp_endpoint(host: str = "127.0.0.1") -> str:
    """Return ``"tcp/<host>:<port>"`` for a port that is free right now.

    The port is found by binding port 0 and releasing it, so another process
    could take it before it is used; good enough for tests and local runs.
    """
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        port = s.getsockname()[1]
    return f"tcp/{host}:{port}"


def _name_os_thread(name: str) -> None:
    """Give the calling thread ``name`` (15 bytes at most) in the OS, where a
    new thread otherwise inherits its creator's: a dispatcher started from a
    Zenoh callback would show as Zenoh's ``app-0`` in ``/proc/<pid>/task``,
    ``top -H`` and ``bench/cpu_per_tick.py --threads``.  Linux only; a no-op
    elsewhere or on failure."""
    try:
        with open("/proc/thread-self/comm", "w") as fh:
            fh.write(name[:15])
    except OSError:
        pass


def _zenoh() -> ModuleType:
    """Import and return the zenoh module (lazily, on first use)."""
    import zenoh  # noqa: PLC0415 - deliberately lazy
    return zenoh


def build_config_entries(mode: str, connect: Sequence[str], listen: Sequence[str],
                         user: str | None = None, password: str | None = None,
                         extra_config: dict[str, Any] | None = None,
                         open_timeout_s: float = 10.0) -> list[tuple[str, Any]]:
    """The ``(path, value)`` pairs the Zenoh config is built from, in order.

    Pure function (no Zenoh import), so the choices are testable.

    :param mode: ``"client"``, ``"peer"`` or ``"router"``.
    :param connect: endpoints to connect to, e.g. ``"tcp/127.0.0.1:7447"``.
    :param listen: endpoints to listen on (nothing else is bound).
    :param user: user name for ``transport/auth/usrpwd`` (with ``password``).
    :param password: password for ``transport/auth/usrpwd``.
    :param extra_config: further ``{path: value}`` entries, applied last (so
        they override), e.g. ``{"transport/link/tx/lease": 3000}``.
    :param open_timeout_s: how long ``open`` retries the connect endpoints, s.
    :raises ValueError: on a bad mode, missing endpoints or half credentials.
    """
    if mode not in _MODES:
        raise ValueError(f"invalid zenoh mode {mode!r}: expected one of {_MODES}")
    connect, listen = list(connect), list(listen)
    for ep in connect + listen:
        if not isinstance(ep, str) or "/" not in ep:
            raise ValueError(f"invalid zenoh endpoint {ep!r}: expected e.g. "
                             "'tcp/127.0.0.1:7447'")
    if mode == "client" and not connect:
        raise ValueError("a client session needs at least one connect endpoint "
                         "(scouting is disabled)")
    if (user is None) != (password is None):
        raise ValueError("user and password must be given together")
    if open_timeout_s < 0:
        raise ValueError(f"open_timeout_s must be >= 0, got {open_timeout_s!r}")
    entries: list[tuple[str, Any]] = [
        ("mode", mode),
        # Runs never discover strangers: only the endpoints given are used.
        ("scouting/multicast/enabled", False),
        ("scouting/gossip/enabled", False),
        # With scouting off, waiting for scouted peers only delays open (0.5 s).
        ("scouting/delay", 0),
        ("listen/endpoints", listen),
        ("listen/exit_on_failure", True),
        ("connect/endpoints", connect),
        ("timestamping/enabled", False),
        # Messages are small; a SHM provider would reserve a 16 MB pool per
        # process (the default pool_size): too much for 200 agents.
        ("transport/shared_memory/enabled", False),
        ("adminspace/enabled", False),
    ]
    if connect:
        entries += [
            ("connect/timeout_ms", int(round(open_timeout_s * 1000))),
            ("connect/exit_on_failure", True),
            ("connect/retry", {"period_init_ms": 100, "period_max_ms": 1000,
                               "period_increase_factor": 2}),
        ]
    if user is not None:
        entries += [("transport/auth/usrpwd/user", user),
                    ("transport/auth/usrpwd/password", password)]
    entries += list((extra_config or {}).items())
    return entries


def downsampling_config(prefix: str, rate_limits: dict[str, float]) -> list[dict[str, Any]]:
    """A router's ``downsampling`` for ``{key expression: Hz}`` (relative to
    ``prefix``, e.g. ``"swarm/*/"``): on each client's link, a put on an expression
    within 1/Hz of the last one passed there is dropped (no burst allowance).
    Pure function."""
    return [{"id": "swarm-rate-limits", "flows": ["ingress"], "messages": ["put"],
             "rules": [{"key_expr": prefix + k, "freq": float(hz)} for k, hz in sorted(rate_limits.items())]}]


class _Handle:
    """A declared Zenoh entity owned by a :class:`ZenohTransport`.

    Created before the entity is declared (its callback checks
    :attr:`active`, so that nothing queued for it runs once it is closed).
    ``close()`` undeclares it; idempotent, thread-safe, never raises.
    """

    __slots__ = ("_owner", "entity", "kind", "key", "active")

    def __init__(self, owner: "ZenohTransport", kind: str, key: str) -> None:
        self._owner = owner
        self.entity: Any = None
        self.kind = kind
        self.key = key
        self.active = True

    def __repr__(self) -> str:
        return f"<{self.kind} {self.key!r}{'' if self.active else ' closed'}>"

    def close(self) -> None:
        """Undeclare the entity.  Idempotent; never raises."""
        if not self.active:
            return
        self.active = False
        self._owner._handles.pop(id(self), None)
        entity, self.entity = self.entity, None
        if entity is None:
            return
        try:
            entity.undeclare()
        except Exception as exc:  # noqa: BLE001 - e.g. session already closed
            logger.debug("undeclare %r: %r", self, exc)


class _ZenohInbox:
    """The :class:`~swarm.transport.base.Inbox` of :meth:`ZenohTransport.subscribe_pull`.

    Zenoh 1.10's channel has a blocking ``recv`` (the GIL released) and a
    ``try_recv``, but no timed receive: ``recv(timeout_s)`` polls ``try_recv``,
    sleeping 20 µs at first and doubling to 1 ms, so it may return up to 1 ms after
    a sample came; ``recv()`` without a timeout wakes at once.  Undeclaring the
    subscriber (``close``, or closing the transport) ends a waiting ``recv``.
    """

    __slots__ = ("_handle", "_h", "_prefix", "_put")

    #: thread hand-offs of a sample on its way to the puller: Zenoh's receive thread to it
    hops = 1

    def __init__(self, handle: _Handle, channel: Any, prefix: str, put_kind: Any) -> None:
        self._handle, self._h, self._prefix, self._put = handle, channel, prefix, put_kind

    def _sample(self, sample: Any) -> tuple[str, bytes] | None:
        if sample is None or sample.kind != self._put:
            return None
        return strip_prefix(self._prefix, str(sample.key_expr)), sample.payload.to_bytes()

    def try_recv(self) -> tuple[str, bytes] | None:
        while self._handle.active:
            try:
                sample = self._h.try_recv()
            except Exception:  # noqa: BLE001 - ZError: the channel is closed
                return None
            if sample is None:
                return None
            item = self._sample(sample)
            if item is not None:
                return item
        return None

    def recv(self, timeout_s: float | None = None) -> tuple[str, bytes] | None:
        if timeout_s is None:
            while self._handle.active:
                try:
                    item = self._sample(self._h.recv())
                except Exception:  # noqa: BLE001 - ZError: undeclared or the session closed
                    return None
                if item is not None:
                    return item
            return None
        deadline = time.monotonic() + timeout_s
        pause = 20e-6
        while True:
            item = self.try_recv()
            if item is not None or not self._handle.active:
                return item
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            time.sleep(min(pause, left))
            pause = min(pause * 2, 1e-3)

    def close(self) -> None:
        self._handle.close()


class _PendingGet:
    """The replies of :meth:`ZenohTransport.get_async`: Zenoh's reply channel, read on ``result``."""

    __slots__ = ("_replies", "_owner")

    def __init__(self, replies: Any, owner: "ZenohTransport") -> None:
        self._replies, self._owner = replies, owner

    def result(self) -> list[bytes]:
        replies, self._replies = self._replies, None
        if replies is None:
            return []
        out = []
        try:
            for reply in replies:
                sample = reply.ok
                if sample is not None:
                    out.append(sample.payload.to_bytes())
                else:
                    logger.debug("%r: error reply: %r", self._owner, reply.err.payload.to_bytes())
        except Exception:
            if self._owner.closed:
                return []
            raise
        return out


_STOP = object()


class _Dispatcher:
    """One daemon thread that runs queued callback jobs in FIFO order.

    Zenoh hands samples to a tiny callback on its own network thread
    (``indirect=False``); that callback only queues a job here, so user
    callbacks run one at a time, in arrival order, off the network thread, and
    may block or call :meth:`ZenohTransport.get`.  The thread is started on
    first use and is a daemon, so it never keeps a process alive.

    :param name: thread name.
    :param os_name: the thread's name in the OS (15 bytes; default ``name``).
    """

    def __init__(self, name: str, os_name: str | None = None) -> None:
        self._name = name
        self._os_name = os_name or name
        self._queue: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()
        self._stopped = False

    def submit(self, job: Callable[[], None]) -> None:
        """Queue ``job`` (dropped once stopped)."""
        if self._stopped:
            return
        if self._thread is None:
            with self._lock:
                if self._thread is None and not self._stopped:
                    thread = threading.Thread(target=self._run, name=self._name,
                                              daemon=True)
                    thread.start()
                    self._thread = thread
        self._queue.put(job)

    def on_thread(self) -> bool:
        """Whether the caller is this dispatcher's thread."""
        return threading.current_thread() is self._thread

    def _run(self) -> None:
        """Thread body: run jobs until stopped."""
        _name_os_thread(self._os_name)
        while True:
            job = self._queue.get()
            if job is _STOP or self._stopped:
                return
            job()

    def stop(self, timeout_s: float) -> None:
        """Stop (queued jobs are dropped) and join for at most ``timeout_s`` s."""
        with self._lock:
            self._stopped = True
            thread = self._thread
        self._queue.put(_STOP)
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout_s)


class ZenohTransport:
    """A :class:`~swarm.transport.base.Transport` over one Zenoh session.

    :param run: run name; keys live under ``swarm/<run>/``.
    :param mode: ``"client"`` (default), ``"peer"`` or ``"router"``.  A
        router session listening on an endpoint is the router that client
        sessions of other processes connect to.
    :param connect: endpoints to connect to, e.g. ``["tcp/127.0.0.1:7447"]``.
    :param listen: endpoints to listen on; nothing else is bound.
    :param user: user name for the router's user/password authentication.
    :param password: password for the router's user/password authentication.
    :param extra_config: further Zenoh config ``{path: value}``, applied last.
    :param open_timeout_s: how long to keep trying the connect endpoints
        before raising :class:`ConnectionError`, s (default 10).
    :param close_timeout_s: upper bound on :meth:`close`, s (default 2).
    :param express: publish, query and reply without batching.  Off by
        default: on loopback it measured no faster (pub/sub round trip
        equal or ~10 % slower with it; ``bench/transport_latency.py
        --express``), since Zenoh already sends a lone message at once.
    :param direct_callbacks: run user callbacks on Zenoh's network thread
        instead of this transport's dispatcher threads (one thread fewer and
        a few µs less latency, but a callback that blocks, or calls
        :meth:`get`, then stalls the whole session).
    :param encodings: the payloads' Zenoh encoding per run-relative key
        expression, ``key -> (media type, schema, reply schema)`` or None
        (:func:`swarm.protocol.keys.encoding`, which the processes pass): a put
        on the key and a query of it carry ``Encoding(media).with_schema(schema)``,
        a reply on it ``…with_schema(reply schema)``.  Asked once per key and kept
        (a declared publisher carries its encoding; a queryable its replies'), so
        a message costs at most a dict lookup.  None, or None for a key: Zenoh's
        default encoding (``zenoh/bytes``).
    :raises ValueError: on a bad run name, mode, endpoint or config entry.
    :raises ConnectionError: if the connect endpoints cannot be reached
        within ``open_timeout_s``.
    :raises OSError: if a listen endpoint cannot be bound.

    Callbacks: subscriber and liveliness callbacks run one at a time, in
    arrival order, on one daemon thread (``swarm-sub-<run>``); query handlers
    on another (``swarm-query-<run>``), so a subscriber callback may call
    :meth:`get` even on this transport's own queryables.  A query handler
    must not ``get`` from a queryable of the same transport (it would wait
    for itself until the timeout).  Nothing queued runs after :meth:`close`.

    Attributes:
        run: the run name.
        callback_errors: number of exceptions contained from callbacks.

    After :meth:`close`, ``put`` is a no-op and ``get`` returns ``[]``;
    declaring anything raises ``RuntimeError``.
    """

    def __init__(self, run: str, *, mode: str = "client", connect: Iterable[str] = (),
                 listen: Iterable[str] = (), user: str | None = None,
                 password: str | None = None, extra_config: dict[str, Any] | None = None,
                 open_timeout_s: float = 10.0, close_timeout_s: float = 2.0,
                 express: bool = False, direct_callbacks: bool = False,
                 encodings: Callable[[str], tuple[str, str | None, str | None] | None] | None = None) -> None:
        self.run = validate_run(run)
        self.mode = mode
        self.connect = list(connect)
        self.listen = list(listen)
        self._prefix = run_prefix(run)
        self._express = express
        self._direct = direct_callbacks
        self._close_timeout_s = close_timeout_s
        self._guard = CallbackGuard(f"zenoh:{run}")
        self._lock = threading.RLock()
        self._handles: dict[int, _Handle] = {}
        self._publishers: dict[str, Any] = {}                 # run-relative key -> Publisher
        self._encodings = encodings
        self._encoding_of: dict[str, tuple[Any, Any]] = {}   # key -> (put/query, reply) Encoding
        self._closed = False
        self._sub_dispatch = _Dispatcher(f"swarm-sub-{run}", os_name="swarm-sub")
        self._query_dispatch = _Dispatcher(f"swarm-query-{run}", os_name="swarm-query")
        entries = build_config_entries(mode, self.connect, self.listen, user, password,
                                       extra_config, open_timeout_s)
        self._z = _zenoh()
        self._session = self._open(entries, open_timeout_s)
        atexit.register(self.close)

    # ---- opening ----------------------------------------------------------

    def _open(self, entries: list[tuple[str, Any]], open_timeout_s: float) -> Any:
        """Build the config and open the session, translating failures."""
        z = self._z
        config = z.Config()
        for path, value in entries:
            try:
                config.insert_json5(path, json.dumps(value))
            except Exception as exc:  # ZError
                raise ValueError(f"invalid zenoh config {path}={value!r}: {exc}") from None
        if self.mode == "router" and "worker_threads: 1" in os.environ.get("ZENOH_RUNTIME", ""):
            logger.warning("zenoh router session for run %r on a single-worker ZENOH_RUNTIME: "
                           "routing may deadlock under load; run routers on Zenoh's "
                           "default runtime", self.run)
        t0 = time.monotonic()
        try:
            session = z.open(config)
        except Exception as exc:  # ZError (a PanicException is no Exception)
            msg = str(exc).split(" at /", 1)[0]
            if "listener" in msg.lower() or "bind" in msg.lower():
                raise OSError(f"zenoh {self.mode} session for run {self.run!r} cannot "
                              f"listen on {self.listen}: {msg}") from None
            raise ConnectionError(
                f"zenoh {self.mode} session for run {self.run!r} could not reach "
                f"{self.connect} within {open_timeout_s:g} s "
                f"(gave up after {time.monotonic() - t0:.2f} s): {msg}") from None
        logger.debug("zenoh %s session %s open for run %r (connect=%s listen=%s) in %.3f s",
                     self.mode, session.zid(), self.run, self.connect, self.listen,
                     time.monotonic() - t0)
        return session

    def __repr__(self) -> str:
        state = "closed" if self._closed else "open"
        return f"<ZenohTransport run={self.run!r} mode={self.mode} {state}>"

    def __enter__(self) -> "ZenohTransport":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---- introspection ----------------------------------------------------

    @property
    def callback_errors(self) -> int:
        """Number of exceptions raised by this transport's callbacks."""
        return self._guard.errors

    @property
    def closed(self) -> bool:
        """Whether :meth:`close` has been called."""
        return self._closed

    @property
    def zid(self) -> str:
        """This session's Zenoh id (hex string)."""
        return str(self._session.zid())

    def connected_routers(self) -> list[str]:
        """Zenoh ids of the routers this session is connected to now."""
        if self._closed:
            return []
        return [str(z) for z in self._session.info.routers_zid()]

    def wait_for_router(self, timeout_s: float = 10.0, poll_s: float = 0.01) -> bool:
        """Wait until the session is connected to a router (e.g. again, after
        the router restarted).  A router session returns True at once.

        :param timeout_s: deadline, s.
        :param poll_s: polling interval, s.
        :returns: whether a router is connected.
        """
        if self.mode == "router":
            return not self._closed
        deadline = time.monotonic() + timeout_s
        while not self._closed:
            if self.connected_routers():
                return True
            if time.monotonic() >= deadline:
                return False
            time.sleep(poll_s)
        return False

    def has_subscribers(self, key: str) -> bool:
        """Whether a subscriber (here or remote) matches ``key`` now, as far
        as this session knows (Zenoh publisher matching status)."""
        pub = self._publisher(key)
        return pub is not None and bool(pub.matching_status.matching)

    def wait_for_subscribers(self, key: str, timeout_s: float = 5.0,
                             poll_s: float = 0.002) -> bool:
        """Wait until :meth:`has_subscribers` is true for ``key``.

        :param timeout_s: deadline, s.
        :param poll_s: polling interval, s.
        :returns: whether a subscriber matches.
        """
        deadline = time.monotonic() + timeout_s
        while not self._closed:
            if self.has_subscribers(key):
                return True
            if time.monotonic() >= deadline:
                return False
            time.sleep(poll_s)
        return False

    # ---- helpers ----------------------------------------------------------

    def _full(self, key_expr: str) -> str:
        """Validate a run-relative key expression and return it prefixed."""
        validate_key_expr(key_expr)
        return self._prefix + key_expr

    def _new_handle(self, kind: str, key: str) -> _Handle:
        """Create and track a handle (before declaring its entity)."""
        handle = _Handle(self, kind, key)
        with self._lock:
            if self._closed:
                raise RuntimeError(f"{self!r}: cannot declare {kind} on a closed transport")
            self._handles[id(handle)] = handle
        return handle

    def _attach(self, handle: _Handle, entity: Any) -> _Handle:
        """Give ``handle`` its declared entity; undeclare at once if closed
        meanwhile (close() raced with the declaration)."""
        handle.entity = entity
        if not handle.active or self._closed:
            handle.active = True
            handle.close()
            raise RuntimeError(f"{self!r}: closed during declaration of {handle!r}")
        return handle

    def _run_later(self, dispatcher: _Dispatcher, handle: _Handle, kind: str,
                   key: str, fn: Callable[..., Any], *args: Any) -> None:
        """Run ``fn(*args)`` guarded, on ``dispatcher`` (or inline if
        ``direct_callbacks``), unless ``handle`` is closed by then."""
        guard = self._guard

        def job() -> None:
            if handle.active:
                guard.call(kind, key, fn, *args)

        if self._direct:
            job()
        else:
            dispatcher.submit(job)

    def _encoding(self, key: str) -> tuple[Any, Any]:
        """The Zenoh encodings ``(put or query, reply)`` of run-relative ``key``
        (either None: Zenoh's default), built once per key from ``encodings``."""
        enc = self._encoding_of.get(key)
        if enc is None:
            spec = self._encodings(key) if self._encodings is not None else None
            if spec is None:
                enc = (None, None)
            else:
                media, schema, reply = spec
                base = self._z.Encoding(media)
                enc = (base.with_schema(schema) if schema else base,
                       base.with_schema(reply) if reply else base)
            self._encoding_of[key] = enc
        return enc

    def _publisher(self, key: str) -> Any:
        """Return the cached publisher of run-relative ``key`` (validated and
        declared on first use, with its encoding); None once closed."""
        pub = self._publishers.get(key)
        if pub is not None:
            return pub
        full = self._full(key)
        z = self._z
        with self._lock:
            if self._closed:
                return None
            pub = self._publishers.get(key)
            if pub is None:
                pub = self._session.declare_publisher(
                    full, encoding=self._encoding(key)[0],
                    congestion_control=z.CongestionControl.BLOCK, express=self._express)
                self._publishers[key] = pub
        return pub

    # ---- Transport --------------------------------------------------------

    def put(self, key: str, payload: bytes) -> None:
        """Publish ``payload`` on ``key``: reliable, never dropped by a full
        queue (congestion control BLOCK), fire and forget.  No-op once closed.

        :raises ValueError: if ``key`` is not a valid key expression.
        :raises TypeError: if ``payload`` is not bytes-like.
        """
        data = payload if isinstance(payload, bytes) else bytes(payload)
        if self._closed:
            logger.debug("%r: put on %r after close dropped", self, key)
            return
        pub = self._publisher(key)
        if pub is None:
            return
        try:
            pub.put(data)
        except Exception:
            if self._closed:  # lost a race with close()
                return
            raise

    def subscribe(self, key_expr: str, callback: SampleCallback, *, remote_only: bool = False) -> _Handle:
        """Call ``callback(key, payload)`` for each sample matching
        ``key_expr``; ``key`` is run-relative.  Exceptions are contained.
        ``remote_only``: not for this session's own puts (Zenoh delivers those
        on the putting thread, inside its ``put``)."""
        full = self._full(key_expr)
        handle = self._new_handle("subscriber", key_expr)
        prefix, put_kind = self._prefix, self._z.SampleKind.PUT

        def on_sample(sample: Any) -> None:  # Zenoh network thread
            try:
                if sample.kind != put_kind:
                    return
                key = strip_prefix(prefix, str(sample.key_expr))
                payload = sample.payload.to_bytes()
            except BaseException as exc:  # noqa: BLE001 - never into Zenoh
                self._guard.record("subscriber", key_expr, exc)
                return
            self._run_later(self._sub_dispatch, handle, "subscriber", key,
                            callback, key, payload)

        try:
            origin = {"allowed_origin": self._z.Locality.REMOTE} if remote_only else {}
            sub = self._session.declare_subscriber(
                full, self._z.handlers.Callback(on_sample, indirect=False), **origin)
        except BaseException:
            handle.close()
            raise
        return self._attach(handle, sub)

    def subscribe_pull(self, key_expr: str, capacity: int = 1024) -> "_ZenohInbox":
        """Keep each sample matching ``key_expr`` in a Zenoh ``FifoChannel`` of
        ``capacity`` samples, for the caller to pull: Zenoh's receive thread queues
        it without taking the GIL, and no dispatcher thread is involved.  A full
        channel makes that receive thread wait (as ``CongestionControl.BLOCK``)."""
        if type(capacity) is not int or capacity < 1:
            raise ValueError(f"capacity = {capacity!r}: expected an int >= 1")
        full = self._full(key_expr)
        handle = self._new_handle("pull subscriber", key_expr)
        try:
            sub = self._session.declare_subscriber(full, self._z.handlers.FifoChannel(capacity))
        except BaseException:
            handle.close()
            raise
        self._attach(handle, sub)
        return _ZenohInbox(handle, sub.handler, self._prefix, self._z.SampleKind.PUT)

    def queryable(self, key_expr: str, handler: QueryHandler) -> _Handle:
        """Answer ``get`` on ``key_expr`` with ``handler(key, payload)``; a
        ``bytes`` result is replied on the query's own key, ``None`` means no
        reply.  Exceptions are contained (the query then gets no reply from
        this queryable, and completes without waiting for the timeout)."""
        full = self._full(key_expr)
        handle = self._new_handle("queryable", key_expr)
        prefix, express = self._prefix, self._express
        encoding = self._encoding(key_expr)[1]

        def send(query: Any, reply: Any) -> None:
            try:
                if reply is not None and handle.active:
                    if not isinstance(reply, (bytes, bytearray, memoryview)):
                        raise TypeError(f"query handler returned "
                                        f"{type(reply).__name__}, expected bytes, a Deferred or None")
                    query.reply(query.key_expr, bytes(reply), encoding=encoding, express=express)
            finally:
                try:
                    query.drop()  # finalise now, so the querier need not time out
                except Exception:  # noqa: BLE001
                    pass

        def answer(query: Any, key: str, payload: bytes) -> None:  # dispatcher
            reply = None
            try:
                if handle.active:
                    reply = handler(key, payload)
            finally:
                if isinstance(reply, Deferred):
                    reply.bind(lambda later: self._guard.call("queryable", key, send, query, later))
                else:
                    send(query, reply)

        def on_query(query: Any) -> None:  # Zenoh network thread
            try:
                key = strip_prefix(prefix, str(query.key_expr))
                zpayload = query.payload
                payload = zpayload.to_bytes() if zpayload is not None else b""
            except BaseException as exc:  # noqa: BLE001 - never into Zenoh
                self._guard.record("queryable", key_expr, exc)
                query.drop()
                return
            if self._direct:
                self._guard.call("queryable", key, answer, query, key, payload)
                return
            if self._query_dispatch._stopped:
                query.drop()
                return
            self._query_dispatch.submit(
                lambda: self._guard.call("queryable", key, answer, query, key, payload))

        try:
            qbl = self._session.declare_queryable(
                full, self._z.handlers.Callback(on_query, indirect=False))
        except BaseException:
            handle.close()
            raise
        return self._attach(handle, qbl)

    def get(self, key: str, payload: bytes = b"", timeout_s: float = 1.0) -> list[bytes]:
        """Query ``key`` and return every reply payload (all matching
        queryables, no consolidation), as soon as every queryable has
        answered, or after ``timeout_s`` with what arrived; ``[]`` once closed.

        :param timeout_s: deadline for the replies, s.
        """
        return self.get_async(key, payload, timeout_s).result()

    def get_async(self, key: str, payload: bytes = b"", timeout_s: float = 1.0) -> "_PendingGet":
        """Send the query now and return; its replies are the result's, so the query's round trip
        overlaps the caller's work (and a queryable may hold it: :class:`Deferred`)."""
        full = self._full(key)
        data = payload if isinstance(payload, bytes) else bytes(payload)
        if self._closed:
            return _PendingGet(None, self)
        z = self._z
        try:
            handler = self._session.get(
                full, payload=data if data else None, encoding=self._encoding(key)[0] if data else None,
                target=z.QueryTarget.ALL, consolidation=z.ConsolidationMode.NONE,
                congestion_control=z.CongestionControl.BLOCK, express=self._express,
                timeout=timeout_s)
        except Exception:
            if self._closed:
                return _PendingGet(None, self)
            raise
        return _PendingGet(handler, self)

    def liveliness_token(self, key: str) -> _Handle:
        """Declare presence on ``key`` until the token or the session closes
        (or the process dies: then it vanishes within milliseconds)."""
        full = self._full(key)
        handle = self._new_handle("token", key)
        try:
            token = self._session.liveliness().declare_token(full)
        except BaseException:
            handle.close()
            raise
        return self._attach(handle, token)

    def watch_liveliness(self, key_expr: str, callback: LivelinessCallback,
                         history: bool = True) -> _Handle:
        """Call ``callback(key, alive)`` when tokens on ``key_expr`` appear or
        vanish (aggregated per key: alive at the first token, gone with the
        last); with ``history`` the keys alive now are reported first.
        Reports are asynchronous, on the subscriber dispatcher thread."""
        full = self._full(key_expr)
        handle = self._new_handle("liveliness watcher", key_expr)
        prefix, put_kind = self._prefix, self._z.SampleKind.PUT

        def on_change(sample: Any) -> None:  # Zenoh network thread
            try:
                key = strip_prefix(prefix, str(sample.key_expr))
                alive = sample.kind == put_kind
            except BaseException as exc:  # noqa: BLE001 - never into Zenoh
                self._guard.record("liveliness", key_expr, exc)
                return
            self._run_later(self._sub_dispatch, handle, "liveliness", key,
                            callback, key, alive)

        try:
            sub = self._session.liveliness().declare_subscriber(
                full, self._z.handlers.Callback(on_change, indirect=False),
                history=history)
        except BaseException:
            handle.close()
            raise
        return self._attach(handle, sub)

    def alive_now(self, key_expr: str, timeout_s: float = 1.0) -> list[str]:
        """The keys matching ``key_expr`` with a liveliness token now: a liveliness
        query of the network, answered within ``timeout_s``; ``[]`` once closed."""
        if self._closed:
            return []
        try:
            replies = self._session.liveliness().get(self._full(key_expr), timeout=timeout_s)
            return sorted({strip_prefix(self._prefix, str(r.ok.key_expr)) for r in replies if r.ok is not None})
        except Exception:
            if self._closed:
                return []
            raise

    # ---- closing ----------------------------------------------------------

    def close(self) -> None:
        """Undeclare every subscriber, watcher, queryable, token and publisher
        this transport declared, stop its dispatcher threads, close the session.

        Idempotent and never raises.  Bounded by ``close_timeout_s``: the work
        runs on a helper thread and, if it overruns, a warning is logged and
        close returns anyway.  Safe from atexit, from a signal handler and
        from inside a callback.
        """
        with self._lock:
            if self._closed:
                return
            self._closed = True
        try:
            atexit.unregister(self.close)
        except Exception:  # noqa: BLE001
            pass
        try:
            worker = threading.Thread(target=self._teardown, daemon=True,
                                      name=f"swarm-close-{self.run}")
            worker.start()
        except RuntimeError:  # no new threads (interpreter shutting down)
            self._teardown()
            return
        worker.join(self._close_timeout_s)
        if worker.is_alive():
            logger.warning("%r: close did not finish within %.1f s; abandoning it",
                           self, self._close_timeout_s)

    def _teardown(self) -> None:
        """Undeclare listeners first, then tokens and publishers; stop the
        dispatchers; close the session.

        Reads the registries without taking the lock (the thread that called
        close() may hold it, e.g. when close runs in a signal handler).
        """
        handles = list(self._handles.values())
        handles.sort(key=lambda h: h.kind == "token")  # tokens last
        for handle in handles:
            handle.close()
        for pub in list(self._publishers.values()):
            try:
                pub.undeclare()
            except Exception as exc:  # noqa: BLE001
                logger.debug("undeclare publisher: %r", exc)
        self._publishers.clear()
        share = max(self._close_timeout_s / 4, 0.05)
        self._sub_dispatch.stop(share)
        self._query_dispatch.stop(share)
        try:
            self._session.close()
        except Exception as exc:  # noqa: BLE001
            logger.debug("%r: session close: %r", self, exc)
        logger.debug("%r: closed", self)
