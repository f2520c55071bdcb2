"""Transport backends without processes: the in-memory bus, key expressions,
config building.  Fast; part of the default suite.  (The Zenoh backend across
processes is in ``test_transport_zenoh.py``, marked ``multiprocess``.)"""

from __future__ import annotations

import itertools
import logging
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from swarm.transport import Deferred, Inbox, MemoryBus, Transport
from swarm.transport.memory import (
    CallbackGuard,
    key_expr_intersects,
    run_prefix,
    strip_prefix,
    validate_key_expr,
    validate_run,
)
from swarm.transport.zenoh_backend import (
    ZENOH_RUNTIME,
    apply_zenoh_runtime_env,
    build_config_entries,
    free_tcp_endpoint,
    zenoh_runtime_env,
)


@pytest.fixture
def bus() -> MemoryBus:
    return MemoryBus()


# --------------------------------------------------------------------------
# package hygiene
# --------------------------------------------------------------------------

def test_import_does_not_load_zenoh() -> None:
    code = ("import sys, swarm.transport, swarm.transport.memory, "
            "swarm.transport.zenoh_backend; "
            "print('zenoh' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, timeout=60)
    assert out.stdout.strip() == "False"


@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="needs Linux /proc")
def test_agent_host_imports_zenoh_before_forking_and_the_import_is_inert() -> None:
    # The agent host imports zenoh once so that its children share the module
    # (agents.host._prepare_fork).  That is only safe while importing it
    # starts nothing a fork would lose: no thread (a runtime starts at the
    # first zenoh.open, in each child) and no socket.
    code = ("import os, sys\n"
            "from agents.host import _prepare_fork\n"
            "_prepare_fork()\n"
            "fds = os.listdir('/proc/self/fd')\n"
            "links = []\n"
            "for f in fds:\n"
            "    try: links.append(os.readlink('/proc/self/fd/' + f))\n"
            "    except OSError: pass\n"
            "print('zenoh' in sys.modules, len(os.listdir('/proc/self/task')),\n"
            "      sum(link.startswith('socket:') for link in links))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, timeout=60)
    assert out.stdout.split() == ["True", "1", "0"]


def test_memory_transport_is_a_transport(bus: MemoryBus) -> None:
    assert isinstance(bus.transport("r"), Transport)


# --------------------------------------------------------------------------
# names and key expressions
# --------------------------------------------------------------------------

@pytest.mark.parametrize("run", ["r", "run-1", "a.b_c", "X9"])
def test_valid_runs(run: str) -> None:
    assert validate_run(run) == run
    assert run_prefix(run) == f"swarm/{run}/"


@pytest.mark.parametrize("run", ["", "a b", "a/b", "a*", "é", "run#1", None, 3])
def test_invalid_runs_name_the_value(run: object) -> None:
    with pytest.raises(ValueError, match=repr(run).replace("(", r"\(").replace("*", r"\*")):
        validate_run(run)  # type: ignore[arg-type]


def test_bad_run_rejected_by_bus(bus: MemoryBus) -> None:
    with pytest.raises(ValueError, match="'a/b'"):
        bus.transport("a/b")


def test_strip_prefix() -> None:
    assert strip_prefix("swarm/r/", "swarm/r/event/3") == "event/3"
    assert strip_prefix("swarm/r/", "other/x") == "other/x"


@pytest.mark.parametrize("expr", ["a", "a/b", "*", "**", "a/*", "a/**", "*/**", "a/*/*/**",
                                  "@v/x", "a b/c", "a-b.c_d/1"])
def test_valid_key_exprs(expr: str) -> None:
    assert validate_key_expr(expr) == tuple(expr.split("/"))


@pytest.mark.parametrize("expr", ["", "/a", "a/", "a//b", "a*", "a/*b", "a#", "a?b",
                                  "a/$x", "a$*", "**/**", "a/**/*", "**/*/b"])
def test_invalid_key_exprs(expr: str) -> None:
    with pytest.raises(ValueError, match="invalid key expression"):
        validate_key_expr(expr)


@pytest.mark.parametrize("a, b, expected", [
    ("event/3", "event/3", True),
    ("event/3", "event/4", False),
    ("event/*", "event/3", True),
    ("event/*", "event/3/x", False),
    ("event/**", "event", True),          # ** matches zero chunks
    ("event/**", "event/3/x", True),
    ("**", "a/b/c", True),
    ("*/b", "a/*", True),
    ("a/*/c", "*/b/*", True),
    ("a/**/c", "a/c", True),
    ("a/**/c", "a/x/y/c", True),
    ("a/**/c", "a/x/y/d", False),
    ("*", "a/b", False),
    ("*", "@v", False),                  # verbatim chunks only match themselves
    ("**", "@v/x", False),
    ("@v/**", "@v", True),
    ("a/**/@v", "a/@v", True),
    ("a/**/@v", "a/x/@v", True),
])
def test_intersects_table(a: str, b: str, expected: bool) -> None:
    assert key_expr_intersects(a, b) is expected
    assert key_expr_intersects(b, a) is expected


_CHUNKS = ["a", "b", "@v", "*", "**"]
_WITNESS_CHUNKS = ["a", "b", "@v", "c"]


def _concrete_match(expr: tuple[str, ...], key: tuple[str, ...]) -> bool:
    """Reference matcher: does expression ``expr`` contain concrete ``key``?"""
    if not expr:
        return not key
    head = expr[0]
    if head == "**":
        return _concrete_match(expr[1:], key) or (
            bool(key) and not key[0].startswith("@") and _concrete_match(expr, key[1:]))
    if not key:
        return False
    ok = head == key[0] or (head == "*" and not key[0].startswith("@"))
    return ok and _concrete_match(expr[1:], key[1:])


def _brute_intersects(a: str, b: str) -> bool:
    """Reference: is there a concrete key of bounded length in both sets?"""
    ca, cb = tuple(a.split("/")), tuple(b.split("/"))
    for n in range(1, len(ca) + len(cb) + 1):
        for key in itertools.product(_WITNESS_CHUNKS, repeat=n):
            if _concrete_match(ca, key) and _concrete_match(cb, key):
                return True
    return False


def _valid_exprs(max_len: int) -> list[str]:
    out = []
    for n in range(1, max_len + 1):
        for chunks in itertools.product(_CHUNKS, repeat=n):
            expr = "/".join(chunks)
            try:
                validate_key_expr(expr)
            except ValueError:
                continue
            out.append(expr)
    return out


def test_intersects_matches_brute_force_exhaustively() -> None:
    exprs = _valid_exprs(2)
    for a, b in itertools.product(exprs, repeat=2):
        assert key_expr_intersects(a, b) == _brute_intersects(a, b), (a, b)


@settings(max_examples=150, deadline=None)
@given(st.lists(st.sampled_from(_CHUNKS), min_size=1, max_size=3),
       st.lists(st.sampled_from(_CHUNKS), min_size=1, max_size=3))
def test_intersects_matches_brute_force_random(ca: list[str], cb: list[str]) -> None:
    a, b = "/".join(ca), "/".join(cb)
    try:
        validate_key_expr(a)
        validate_key_expr(b)
    except ValueError:
        return
    assert key_expr_intersects(a, b) == _brute_intersects(a, b)


# --------------------------------------------------------------------------
# pub/sub
# --------------------------------------------------------------------------

def test_pubsub_synchronous_with_relative_keys(bus: MemoryBus) -> None:
    a, b = bus.transport("r"), bus.transport("r")
    got: list[tuple[str, bytes]] = []
    b.subscribe("event/*", lambda k, p: got.append((k, p)))
    a.put("event/3", b"x")
    assert got == [("event/3", b"x")]  # delivered before put returned
    a.put("ready/3", b"y")
    a.put("event/3/extra", b"z")
    assert got == [("event/3", b"x")]


def test_own_puts_are_heard(bus: MemoryBus) -> None:
    a = bus.transport("r")
    got: list[str] = []
    a.subscribe("**", lambda k, p: got.append(k))
    a.put("clock", b"")
    assert got == ["clock"]


def test_a_remote_only_subscriber_hears_other_transports_only(bus: MemoryBus) -> None:
    a, b = bus.transport("r"), bus.transport("r")
    got: list[bytes] = []
    a.subscribe("clock", lambda k, p: got.append(p), remote_only=True)
    a.put("clock", b"own")
    b.put("clock", b"other")
    assert got == [b"other"]


def test_wildcards(bus: MemoryBus) -> None:
    a = bus.transport("r")
    star: list[str] = []
    dstar: list[str] = []
    a.subscribe("sense/*", lambda k, p: star.append(k))
    a.subscribe("sense/**", lambda k, p: dstar.append(k))
    for key in ["sense", "sense/1", "sense/1/x", "other/1"]:
        a.put(key, b"")
    assert star == ["sense/1"]
    assert dstar == ["sense", "sense/1", "sense/1/x"]


def test_delivery_order_is_declaration_order(bus: MemoryBus) -> None:
    a = bus.transport("r")
    got: list[str] = []
    a.subscribe("k", lambda k, p: got.append("first"))
    a.subscribe("*", lambda k, p: got.append("second"))
    a.put("k", b"")
    assert got == ["first", "second"]


def test_payload_bytes_like_and_invalid_key(bus: MemoryBus) -> None:
    a = bus.transport("r")
    got: list[bytes] = []
    a.subscribe("k", lambda k, p: got.append(p))
    a.put("k", bytearray(b"ab"))
    assert got == [b"ab"] and type(got[0]) is bytes
    with pytest.raises(ValueError):
        a.put("k/", b"")
    with pytest.raises(ValueError):
        a.subscribe("a//b", lambda k, p: None)


def test_unsubscribe_and_handle_idempotent(bus: MemoryBus) -> None:
    a = bus.transport("r")
    got: list[str] = []
    h = a.subscribe("k", lambda k, p: got.append(k))
    a.put("k", b"")
    h.close()
    h.close()
    a.put("k", b"")
    assert got == ["k"]


def test_put_inside_callback_is_queued_not_recursive(bus: MemoryBus) -> None:
    """A put made in a callback is delivered after that callback returns, in
    FIFO order; long ping-pong chains do not grow the stack."""
    a, b = bus.transport("r"), bus.transport("r")
    order: list[str] = []
    n = [0]

    def on_ping(k: str, p: bytes) -> None:
        order.append("ping-start")
        b.put("pong", p)
        order.append("ping-end")

    def on_pong(k: str, p: bytes) -> None:
        order.append("pong")
        n[0] += 1
        if n[0] < 5000:
            a.put("ping", p)

    b.subscribe("ping", on_ping)
    a.subscribe("pong", on_pong)
    a.put("ping", b"")
    assert n[0] == 5000
    assert order[:4] == ["ping-start", "ping-end", "pong", "ping-start"]


def test_subscriber_closed_by_earlier_callback_is_skipped(bus: MemoryBus) -> None:
    a = bus.transport("r")
    got: list[str] = []
    handles = {}
    handles["first"] = a.subscribe("k", lambda k, p: handles["second"].close())
    handles["second"] = a.subscribe("k", lambda k, p: got.append(k))
    a.put("k", b"")
    assert got == []


# --------------------------------------------------------------------------
# queryable / get
# --------------------------------------------------------------------------

def test_get_calls_all_matching_queryables(bus: MemoryBus) -> None:
    world, agent = bus.transport("r"), bus.transport("r")
    seen: list[tuple[str, bytes]] = []

    def sense(key: str, payload: bytes) -> bytes:
        seen.append((key, payload))
        return b"pose:" + key.encode()

    world.queryable("sense/*", sense)
    world.queryable("sense/**", lambda k, p: b"second")
    world.queryable("other", lambda k, p: b"never")
    assert agent.get("sense/3", b"q") == [b"pose:sense/3", b"second"]
    assert seen == [("sense/3", b"q")]


def test_get_none_reply_and_no_queryable(bus: MemoryBus) -> None:
    a = bus.transport("r")
    a.queryable("q", lambda k, p: None)
    assert a.get("q") == []
    assert a.get("nobody/home", timeout_s=5.0) == []  # returns at once


def test_get_with_wildcard_key(bus: MemoryBus) -> None:
    a = bus.transport("r")
    a.queryable("sense/1", lambda k, p: b"1")
    a.queryable("sense/2", lambda k, p: b"2")
    assert sorted(a.get("sense/*")) == [b"1", b"2"]


def test_a_deferred_reply_comes_when_resolved_and_none_after_the_timeout(bus: MemoryBus) -> None:
    world, agent = bus.transport("r"), bus.transport("r")
    held: list[Deferred] = []

    def hold(key: str, payload: bytes) -> Deferred:
        held.append(Deferred())
        return held[-1]

    world.queryable("sense/1", hold)
    threading.Timer(0.05, lambda: held[0].resolve(b"later")).start()
    t0 = time.monotonic()
    assert agent.get_async("sense/1", b"q", timeout_s=5.0).result() == [b"later"]
    assert time.monotonic() - t0 < 2.0              # when resolved, not at the timeout
    assert agent.get("sense/1", timeout_s=0.05) == []   # never resolved: nothing, after the timeout
    held[1].resolve(b"too late")                        # (goes nowhere, raises nothing)
    held[1].resolve(b"twice")
    assert world.callback_errors == 0


def test_a_deferred_resolved_before_it_is_bound_still_replies() -> None:
    d, got = Deferred(), []
    d.resolve(b"early")
    d.bind(got.append)
    d.resolve(b"again")
    assert got == [b"early"]


def test_raising_or_bad_handler_is_contained(bus: MemoryBus) -> None:
    world, agent = bus.transport("r"), bus.transport("r")
    world.queryable("q", lambda k, p: 1 / 0)
    world.queryable("q", lambda k, p: "not bytes")  # type: ignore[return-value]
    world.queryable("q", lambda k, p: bytearray(b"ok"))
    assert agent.get("q") == [b"ok"]
    assert world.callback_errors == 2
    assert agent.callback_errors == 0


def test_get_inside_callback(bus: MemoryBus) -> None:
    world, agent = bus.transport("r"), bus.transport("r")
    world.queryable("sense/1", lambda k, p: b"pose")
    got: list[list[bytes]] = []
    agent.subscribe("clock", lambda k, p: got.append(agent.get("sense/1")))
    world.put("clock", b"")
    assert got == [[b"pose"]]


# --------------------------------------------------------------------------
# liveliness
# --------------------------------------------------------------------------

def test_liveliness_appear_vanish(bus: MemoryBus) -> None:
    world, agent = bus.transport("r"), bus.transport("r")
    ev: list[tuple[str, bool]] = []
    world.watch_liveliness("alive/*", lambda k, a: ev.append((k, a)))
    tok = agent.liveliness_token("alive/3")
    assert ev == [("alive/3", True)]
    tok.close()
    tok.close()
    assert ev == [("alive/3", True), ("alive/3", False)]


def test_liveliness_history(bus: MemoryBus) -> None:
    world, a1, a2 = bus.transport("r"), bus.transport("r"), bus.transport("r")
    a1.liveliness_token("alive/1")
    a2.liveliness_token("alive/2")
    a2.liveliness_token("other/2")
    with_hist: list[tuple[str, bool]] = []
    without: list[tuple[str, bool]] = []
    world.watch_liveliness("alive/*", lambda k, a: with_hist.append((k, a)))
    world.watch_liveliness("alive/*", lambda k, a: without.append((k, a)), history=False)
    assert with_hist == [("alive/1", True), ("alive/2", True)]
    assert without == []
    a1.close()
    assert with_hist[-1] == ("alive/1", False)
    assert without == [("alive/1", False)]
    assert bus.alive_keys("r") == ["alive/2", "other/2"]


def test_liveliness_aggregated_per_key(bus: MemoryBus) -> None:
    """As Zenoh reports it: a key is alive while at least one token is."""
    world, old, new = bus.transport("r"), bus.transport("r"), bus.transport("r")
    ev: list[tuple[str, bool]] = []
    world.watch_liveliness("alive/*", lambda k, a: ev.append((k, a)))
    old.liveliness_token("alive/1")
    new.liveliness_token("alive/1")
    assert ev == [("alive/1", True)]
    bus.kill(old)
    assert ev == [("alive/1", True)]
    new.close()
    assert ev == [("alive/1", True), ("alive/1", False)]


def test_kill_simulates_crash(bus: MemoryBus) -> None:
    world, agent = bus.transport("r"), bus.transport("r")
    ev: list[tuple[str, bool]] = []
    world.watch_liveliness("alive/*", lambda k, a: ev.append((k, a)))
    heard_by_agent: list[str] = []
    heard_by_world: list[str] = []
    agent.subscribe("clock", lambda k, p: heard_by_agent.append(k))
    world.subscribe("ready/*", lambda k, p: heard_by_world.append(k))
    agent.queryable("q", lambda k, p: b"agent")
    agent.liveliness_token("alive/7")
    bus.kill(agent)
    bus.kill(agent)  # idempotent
    assert ev == [("alive/7", True), ("alive/7", False)]
    world.put("clock", b"")
    agent.put("ready/7", b"")          # a dead process sends nothing
    assert heard_by_agent == [] and heard_by_world == []
    assert world.get("q") == [] and agent.get("q") == []
    assert agent.closed


def test_watcher_of_a_killed_transport_hears_nothing(bus: MemoryBus) -> None:
    a, b = bus.transport("r"), bus.transport("r")
    ev: list[tuple[str, bool]] = []
    a.watch_liveliness("alive/*", lambda k, al: ev.append((k, al)))
    bus.kill(a)
    b.liveliness_token("alive/1")
    assert ev == []


# --------------------------------------------------------------------------
# isolation, closing, errors
# --------------------------------------------------------------------------

def test_runs_are_isolated(bus: MemoryBus) -> None:
    a1, a2 = bus.transport("run-a"), bus.transport("run-a")
    b1 = bus.transport("run-b")
    got_a: list[str] = []
    got_b: list[str] = []
    lv_b: list[tuple[str, bool]] = []
    a2.subscribe("**", lambda k, p: got_a.append(k))
    b1.subscribe("**", lambda k, p: got_b.append(k))
    b1.watch_liveliness("**", lambda k, al: lv_b.append((k, al)))
    b1.queryable("**", lambda k, p: b"b")
    a1.put("event/1", b"")
    a1.liveliness_token("alive/1")
    assert got_a == ["event/1"]
    assert got_b == [] and lv_b == []
    assert a1.get("sense/1") == []
    assert b1.get("sense/1") == [b"b"]


def test_close_is_idempotent_and_final(bus: MemoryBus) -> None:
    world, agent = bus.transport("r"), bus.transport("r")
    ev: list[tuple[str, bool]] = []
    world.watch_liveliness("alive/*", lambda k, a: ev.append((k, a)))
    own: list[tuple[str, bool]] = []
    agent.watch_liveliness("alive/*", lambda k, a: own.append((k, a)))
    agent.liveliness_token("alive/2")
    agent.close()
    agent.close()
    assert ev == [("alive/2", True), ("alive/2", False)]
    assert own == [("alive/2", True)]  # own watchers are undeclared first
    agent.put("x", b"")                # no-op
    assert agent.get("x") == []
    with pytest.raises(RuntimeError):
        agent.subscribe("x", lambda k, p: None)
    with pytest.raises(RuntimeError):
        agent.liveliness_token("alive/2")


def test_raising_callbacks_are_contained_counted_logged_once(
        bus: MemoryBus, caplog: pytest.LogCaptureFixture) -> None:
    a, b = bus.transport("r"), bus.transport("r")
    got: list[str] = []
    b.subscribe("k/*", lambda k, p: 1 / 0)
    b.subscribe("k/*", lambda k, p: got.append(k))
    b.watch_liveliness("alive/*", lambda k, al: {}["missing"])
    with caplog.at_level(logging.DEBUG, logger="swarm.transport.memory"):
        for _ in range(3):
            a.put("k/1", b"")
        a.put("k/2", b"")
        a.liveliness_token("alive/1")
    assert got == ["k/1"] * 3 + ["k/2"]  # later callbacks still run
    assert b.callback_errors == 5 and a.callback_errors == 0
    errors = [r for r in caplog.records if r.levelno >= logging.ERROR]
    assert len(errors) == 3  # once per (kind, key): k/1, k/2, alive/1
    assert all(r.exc_info for r in errors)


def test_callback_guard_counts_base_exceptions() -> None:
    g = CallbackGuard("t")

    def boom() -> None:
        raise KeyboardInterrupt

    assert g.call("subscriber", "k", boom) is None
    assert g.call("subscriber", "k", lambda: 5) == 5
    assert g.errors == 1


def test_a_stop_signal_during_a_callback_is_no_callback_failure(caplog) -> None:
    """A stop signal that lands while a callback runs on the main thread (a local delivery
    inside the process's own put) is left to the process's stop check: not logged as a
    failure with its traceback, not counted."""
    import signal

    from swarm.errors import Stop, StopSignals
    g = CallbackGuard("t")
    stop = StopSignals()

    def stopped() -> None:
        stop._handler(signal.SIGTERM, None)          # (the signal's handler, as it runs)
        raise Stop(signal.SIGTERM)

    with caplog.at_level(logging.DEBUG, logger="swarm.transport.memory"):
        assert g.call("subscriber", "clock", stopped) is None
    assert g.errors == 0
    assert not [r for r in caplog.records if r.levelno >= logging.ERROR]
    with pytest.raises(Stop):
        stop.check()                                 # the stop is still there for the process


def test_thread_safety_smoke(bus: MemoryBus) -> None:
    import threading
    a, b = bus.transport("r"), bus.transport("r")
    got: list[bytes] = []
    lock = threading.Lock()

    def on(k: str, p: bytes) -> None:
        with lock:
            got.append(p)

    b.subscribe("k/*", on)

    def spam(i: int) -> None:
        for j in range(200):
            a.put(f"k/{i}", b"%d" % j)

    threads = [threading.Thread(target=spam, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(10)
    assert len(got) == 800


# --------------------------------------------------------------------------
# Zenoh backend pieces that need no session
# --------------------------------------------------------------------------

def test_config_entries_isolate_the_run() -> None:
    entries = dict(build_config_entries("client", ["tcp/127.0.0.1:7447"], [],
                                        open_timeout_s=2.5))
    assert entries["mode"] == "client"
    assert entries["scouting/multicast/enabled"] is False
    assert entries["scouting/gossip/enabled"] is False
    assert entries["listen/endpoints"] == []
    assert entries["connect/endpoints"] == ["tcp/127.0.0.1:7447"]
    assert entries["connect/timeout_ms"] == 2500
    assert entries["connect/exit_on_failure"] is True
    assert entries["timestamping/enabled"] is False


def test_config_entries_router_auth_and_overrides() -> None:
    entries = build_config_entries("router", [], ["tcp/127.0.0.1:0"], user="u", password="p",
                                   extra_config={"transport/link/tx/lease": 3000,
                                                 "timestamping/enabled": True})
    d = dict(entries)
    assert d["listen/endpoints"] == ["tcp/127.0.0.1:0"]
    assert "connect/timeout_ms" not in d
    assert d["transport/auth/usrpwd/user"] == "u"
    assert d["transport/auth/usrpwd/password"] == "p"
    assert d["transport/link/tx/lease"] == 3000
    assert entries[-1] == ("timestamping/enabled", True)  # extras come last, override


@pytest.mark.parametrize("kwargs, match", [
    ({"mode": "server"}, "invalid zenoh mode"),
    ({"mode": "client"}, "connect endpoint"),
    ({"mode": "peer", "connect": ["127.0.0.1:7447"]}, "invalid zenoh endpoint"),
    ({"mode": "peer", "user": "u"}, "together"),
    ({"mode": "peer", "open_timeout_s": -1}, "open_timeout_s"),
])
def test_config_entries_reject(kwargs: dict, match: str) -> None:
    args = {"mode": "peer", "connect": [], "listen": []}
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        build_config_entries(**args)


def test_runtime_env() -> None:
    assert zenoh_runtime_env() == {"ZENOH_RUNTIME": ZENOH_RUNTIME}
    assert zenoh_runtime_env("client") == {"ZENOH_RUNTIME": ZENOH_RUNTIME}
    assert zenoh_runtime_env("router") == {}  # a compact router deadlocks (docs/zenoh.md)
    env: dict[str, str] = {}
    assert apply_zenoh_runtime_env(env) is True
    assert env == {"ZENOH_RUNTIME": ZENOH_RUNTIME}
    assert apply_zenoh_runtime_env(env) is False


def test_free_tcp_endpoint() -> None:
    ep = free_tcp_endpoint()
    assert ep.startswith("tcp/127.0.0.1:")
    assert 0 < int(ep.rsplit(":", 1)[1]) < 65536


# --------------------------------------------------------------------------
# pull subscriptions
# --------------------------------------------------------------------------

def test_pull_subscription_keeps_samples_in_order_for_the_caller(bus: MemoryBus) -> None:
    rx, tx, other = bus.transport("r"), bus.transport("r"), bus.transport("other")
    inbox = rx.subscribe_pull("event/*", capacity=8)
    assert isinstance(inbox, Inbox) and inbox.try_recv() is None
    for i in range(5):
        tx.put(f"event/{i}", bytes([i]))
    other.put("event/9", b"x")                     # another run: never heard
    tx.put("ready/1", b"r")                        # another key
    assert [inbox.try_recv() for _ in range(5)] == [(f"event/{i}", bytes([i])) for i in range(5)]
    assert inbox.try_recv() is None
    t0 = time.monotonic()
    assert inbox.recv(0.05) is None and time.monotonic() - t0 >= 0.045
    threading.Timer(0.05, lambda: tx.put("event/7", b"late")).start()
    assert inbox.recv(5.0) == ("event/7", b"late")


def test_closing_a_pull_subscription_wakes_its_waiter_and_stops_delivery(bus: MemoryBus) -> None:
    rx, tx = bus.transport("r"), bus.transport("r")
    inbox = rx.subscribe_pull("clock", capacity=4)
    tx.put("clock", b"1")
    got = []
    threading.Timer(0.05, inbox.close).start()
    got.append(inbox.recv())                      # the queued one first
    got.append(inbox.recv())                      # then None once closed
    assert got == [("clock", b"1"), None]
    tx.put("clock", b"2")
    assert inbox.try_recv() is None
    # a transport's close (or a crash) closes its inboxes too
    a = rx.subscribe_pull("clock")
    b = bus.transport("r")
    bi = b.subscribe_pull("clock")
    rx.close()
    bus.kill(b)
    assert a.recv() is None and bi.recv() is None


def test_a_full_inbox_makes_delivery_wait_then_drops_and_counts() -> None:
    from swarm.transport.inbox import QueueInbox
    q = QueueInbox(2, block_s=0.05)
    assert q.push("k", b"1") and q.push("k", b"2")
    t0 = time.monotonic()
    assert q.push("k", b"3") is False and q.dropped == 1 and time.monotonic() - t0 >= 0.045
    assert [q.try_recv(), q.try_recv(), q.try_recv()] == [("k", b"1"), ("k", b"2"), None]
    q2 = QueueInbox(1, block_s=5.0)           # a consumer that makes room lets the push through
    q2.push("k", b"a")
    threading.Timer(0.05, q2.try_recv).start()
    assert q2.push("k", b"b") is True and q2.try_recv() == ("k", b"b")
    with pytest.raises(ValueError):
        QueueInbox(0)


def test_inbox_waits_on_its_clock() -> None:
    from swarm.clock import FakeClock
    from swarm.transport.inbox import QueueInbox
    clock = FakeClock()
    q = QueueInbox(1, clock=clock)
    t0 = time.monotonic()
    assert q.recv(30.0) is None and clock.now() == 30.0 and time.monotonic() - t0 < 1.0
