"""The Zenoh backend across real OS processes (eclipse-zenoh 1.10).

A router session lives in the test process on a free 127.0.0.1 port; the
children are ``tests/_transport_helpers/child.py`` processes, owned by PID
and killed in the fixture's ``finally``; each test asserts that none of its
processes outlives it.  Every wait is on a condition with a deadline.

Run with ``pytest tests/test_transport_zenoh.py -m multiprocess``.
"""

from __future__ import annotations

import itertools
import json
import logging
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any, Callable, Iterator

import pytest

from swarm.transport.base import Deferred
from swarm.transport.memory import key_expr_intersects, validate_key_expr
from swarm.transport.zenoh_backend import (
    ZenohTransport,
    free_tcp_endpoint,
    zenoh_runtime_env,
)

pytestmark = [pytest.mark.multiprocess, pytest.mark.timeout(60)]

log = logging.getLogger(__name__)
HELPER = Path(__file__).parent / "_transport_helpers" / "child.py"
ROOT = Path(__file__).resolve().parents[1]
RUN = "tz"


def wait_until(cond: Callable[[], bool], timeout_s: float, poll_s: float = 0.002) -> bool:
    """Poll ``cond`` until true or ``timeout_s`` s passed; return its last value."""
    deadline = time.monotonic() + timeout_s
    while True:
        if cond():
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(poll_s)


def _exists(pid: int) -> bool:
    """Whether a (non-zombie) process ``pid`` exists."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


class Children:
    """Starts helper processes and owns them by PID."""

    def __init__(self) -> None:
        self.procs: list[subprocess.Popen] = []
        self._lines: dict[int, queue.Queue[str]] = {}

    def start(self, endpoint: str, name: str, *flags: str, run: str = RUN,
              env: dict[str, str] | None = None) -> subprocess.Popen:
        """Start one child (client unless ``--mode router`` in ``flags``)."""
        full_env = {k: v for k, v in os.environ.items() if k != "ZENOH_RUNTIME"}
        full_env.update(env or {})
        full_env["PYTHONPATH"] = str(ROOT)
        p = subprocess.Popen(
            [sys.executable, str(HELPER), "--endpoint", endpoint, "--run", run,
             "--name", name, *flags],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=full_env)
        self.procs.append(p)
        lines: queue.Queue[str] = queue.Queue()
        self._lines[p.pid] = lines
        threading.Thread(target=lambda: [lines.put(x) for x in p.stdout], daemon=True).start()
        return p

    def message(self, p: subprocess.Popen, timeout_s: float = 15.0) -> dict[str, Any]:
        """The child's next JSON line, within ``timeout_s`` s."""
        try:
            return json.loads(self._lines[p.pid].get(timeout=timeout_s))
        except queue.Empty:
            raise AssertionError(f"child {p.args[-1]} said nothing in {timeout_s} s "
                                 f"(rc={p.poll()})") from None

    def start_ready(self, endpoint: str, name: str, *flags: str, **kw: Any) -> subprocess.Popen:
        """Start a child and wait for its ready line."""
        p = self.start(endpoint, name, *flags, **kw)
        assert self.message(p)["ready"]
        return p

    def kill_all(self) -> None:
        """SIGKILL and reap every child still running."""
        for p in self.procs:
            if p.poll() is None:
                p.kill()
            p.wait(10)


@pytest.fixture
def children() -> Iterator[Children]:
    c = Children()
    try:
        yield c
    finally:
        c.kill_all()
    left = [p.pid for p in c.procs if _exists(p.pid)]
    assert not left, f"processes outlived the test: {left}"


@pytest.fixture
def router() -> Iterator[tuple[str, ZenohTransport]]:
    """A router session in the test process, on a free loopback port."""
    ep = free_tcp_endpoint()
    t = ZenohTransport(RUN, mode="router", listen=[ep])
    try:
        yield ep, t
    finally:
        t.close()


class Inbox:
    """Thread-safe collector for callbacks."""

    def __init__(self) -> None:
        self.items: list[Any] = []
        self._lock = threading.Lock()

    def add(self, *item: Any) -> None:
        with self._lock:
            self.items.append(item if len(item) > 1 else item[0])

    def __call__(self, *item: Any) -> None:
        self.add(*item)

    def has(self, item: Any) -> bool:
        with self._lock:
            return item in self.items

    def snapshot(self) -> list[Any]:
        with self._lock:
            return list(self.items)


def watch_alive(t: ZenohTransport) -> Inbox:
    """Record (key, alive) liveliness changes of ``alive/*`` on ``t``."""
    ev = Inbox()
    t.watch_liveliness("alive/*", ev)
    return ev


# --------------------------------------------------------------------------


def test_pubsub_router_to_client_and_client_to_client(router, children) -> None:
    ep, r = router
    alive = watch_alive(r)
    pongs = Inbox()
    r.subscribe("pong/*", pongs)
    children.start_ready(ep, "a")
    children.start_ready(ep, "b")
    assert wait_until(lambda: alive.has(("alive/a", True)) and alive.has(("alive/b", True)), 5)
    # The token is declared after the subscribers: once it is seen, one put suffices.
    r.put("ping/a", b"hello")
    assert wait_until(lambda: pongs.has(("pong/a", b"hello")), 5)
    # Client a -> client b through the router: relay/a makes a put ping/b.
    r.put("relay/a", b"b")
    assert wait_until(lambda: pongs.has(("pong/b", b"a")), 5)


def test_own_session_hears_itself(router) -> None:
    _, r = router
    got = Inbox()
    r.subscribe("self/*", got)
    r.queryable("selfq", lambda k, p: b"me")
    r.put("self/1", b"x")
    assert wait_until(lambda: got.has(("self/1", b"x")), 2)
    assert r.get("selfq") == [b"me"]


def test_a_remote_only_subscriber_hears_other_sessions_only(router) -> None:
    ep, r = router
    remote, every = Inbox(), Inbox()
    r.subscribe("ro/*", remote, remote_only=True)
    r.subscribe("ro/*", every)
    c = ZenohTransport(RUN, connect=[ep])
    try:
        assert c.wait_for_subscribers("ro/1", 5)
        r.put("ro/0", b"own")
        c.put("ro/1", b"other")
        assert wait_until(lambda: every.has(("ro/1", b"other")) and remote.has(("ro/1", b"other")), 5)
        assert every.has(("ro/0", b"own")) and not remote.has(("ro/0", b"own"))
    finally:
        c.close()


def test_get_through_router(router, children) -> None:
    ep, r = router
    alive = watch_alive(r)
    children.start_ready(ep, "a")
    children.start_ready(ep, "b")
    assert wait_until(lambda: len(alive.snapshot()) >= 2, 5)
    assert r.get("q/a", b"x") == [b"a:x"]
    assert sorted(r.get("q/all", b"y")) == [b"a:y", b"b:y"]  # every queryable, unconsolidated
    assert sorted(r.get("q/*")) == [b"a:", b"a:", b"b:", b"b:"]
    t0 = time.monotonic()
    assert r.get("q/nobody", timeout_s=3.0) == []
    assert time.monotonic() - t0 < 1.0  # no matching queryable: no need to time out


def test_liveliness_lost_within_1s_of_sigkill(router, children) -> None:
    ep, r = router
    alive = watch_alive(r)
    p = children.start_ready(ep, "k")
    assert wait_until(lambda: alive.has(("alive/k", True)), 5)
    t0 = time.monotonic()
    p.send_signal(signal.SIGKILL)
    assert wait_until(lambda: alive.has(("alive/k", False)), 1.0)
    log.info("liveliness loss after SIGKILL seen in %.1f ms", (time.monotonic() - t0) * 1e3)
    p.wait(5)


def test_liveliness_history_and_aggregation(router, children) -> None:
    ep, r = router
    first = watch_alive(r)
    p1 = children.start_ready(ep, "same")
    assert wait_until(lambda: first.has(("alive/same", True)), 5)
    late = Inbox()
    r.watch_liveliness("alive/*", late, history=True)
    assert wait_until(lambda: late.has(("alive/same", True)), 5)
    p2 = children.start_ready(ep, "same")  # a second token on the same key
    p1.kill()
    p1.wait(5)
    # Still alive (p2 holds a token); the key only vanishes with the last token.
    assert not wait_until(lambda: first.has(("alive/same", False)), 0.3)
    p2.kill()
    p2.wait(5)
    assert wait_until(lambda: first.has(("alive/same", False)), 1.0)
    assert first.snapshot().count(("alive/same", True)) == 1


def test_two_runs_on_one_router_are_isolated(router, children) -> None:
    ep, ra = router                                   # run "tz"
    tb = ZenohTransport("other", connect=[ep])        # run "other", same router
    try:
        alive_a, alive_b = watch_alive(ra), watch_alive(tb)
        heard_a, heard_b = Inbox(), Inbox()
        ra.subscribe("**", heard_a)
        tb.subscribe("**", heard_b)
        children.start_ready(ep, "a")
        children.start_ready(ep, "b", run="other")
        assert wait_until(lambda: alive_a.has(("alive/a", True)), 5)
        assert wait_until(lambda: alive_b.has(("alive/b", True)), 5)
        ra.put("ping/all", b"A")
        tb.put("ping/all", b"B")
        assert wait_until(lambda: heard_a.has(("pong/a", b"A")), 5)
        assert wait_until(lambda: heard_b.has(("pong/b", b"B")), 5)
        assert sorted(ra.get("q/*")) == [b"a:", b"a:"]
        assert sorted(tb.get("q/*")) == [b"b:", b"b:"]
        # Nothing crossed over (a quiet period, as a deadline that must pass).
        assert not wait_until(lambda: any(k.endswith("b") or p == b"B"
                                          for k, p in heard_a.snapshot()), 0.3)
        assert all(p != b"A" and not k.endswith("/a") for k, p in heard_b.snapshot())
        assert alive_a.snapshot() == [("alive/a", True)]
        assert alive_b.snapshot() == [("alive/b", True)]
    finally:
        tb.close()


def test_client_open_fails_cleanly_without_router() -> None:
    ep = free_tcp_endpoint()  # nobody listens there
    t0 = time.monotonic()
    with pytest.raises(ConnectionError, match=ep.rsplit(":", 1)[1]) as info:
        ZenohTransport(RUN, connect=[ep], open_timeout_s=0.5)
    elapsed = time.monotonic() - t0
    assert 0.4 < elapsed < 3.0, elapsed
    assert ep in str(info.value)
    t0 = time.monotonic()
    with pytest.raises(ConnectionError):
        ZenohTransport(RUN, connect=[ep], open_timeout_s=0)
    assert time.monotonic() - t0 < 1.0


def test_client_waits_for_a_late_router() -> None:
    ep = free_tcp_endpoint()
    box: dict[str, ZenohTransport] = {}

    def late_router() -> None:
        time.sleep(0.4)  # the point of the test: the router comes up late
        box["r"] = ZenohTransport(RUN, mode="router", listen=[ep])

    th = threading.Thread(target=late_router)
    th.start()
    t0 = time.monotonic()
    try:
        c = ZenohTransport(RUN, connect=[ep], open_timeout_s=5)
        elapsed = time.monotonic() - t0
        assert elapsed < 3.0, elapsed
        assert c.wait_for_router(1.0)
        c.close()
    finally:
        th.join(10)
        if "r" in box:
            box["r"].close()


def test_listen_on_a_busy_port_is_an_oserror(router) -> None:
    ep, _ = router
    with pytest.raises(OSError, match="listen"):
        ZenohTransport(RUN, mode="router", listen=[ep])


def test_close_is_bounded_when_the_router_is_gone(children) -> None:
    ep = free_tcp_endpoint()
    rp = children.start_ready(ep, "router", "--mode", "router")
    c = ZenohTransport(RUN, connect=[ep])
    c.subscribe("x/*", lambda k, p: None)
    c.queryable("q", lambda k, p: b"")
    c.liveliness_token("alive/c")
    c.watch_liveliness("alive/*", lambda k, a: None)
    c.put("x/1", b"")
    rp.kill()
    rp.wait(5)
    t0 = time.monotonic()
    c.put("x/1", b"after")          # must not block
    assert c.get("q", timeout_s=0.3) == [b""]  # own queryable still answers locally
    c.close()
    c.close()
    assert time.monotonic() - t0 < 2.0
    assert c.closed and c.get("q") == [] and c.put("x/1", b"") is None
    with pytest.raises(RuntimeError):
        c.subscribe("y", lambda k, p: None)


def test_unclosed_transport_does_not_block_exit(router, children) -> None:
    ep, _ = router
    p = children.start_ready(ep, "lazy", "--no-close")
    p.stdin.close()
    assert p.wait(10) == 0


def test_close_from_a_signal_handler(router, children) -> None:
    ep, r = router
    alive = watch_alive(r)
    p = children.start_ready(ep, "term")
    assert wait_until(lambda: alive.has(("alive/term", True)), 5)
    p.send_signal(signal.SIGTERM)
    assert p.wait(10) == 0
    assert wait_until(lambda: alive.has(("alive/term", False)), 2)


def test_close_from_inside_a_callback(router, children) -> None:
    ep, r = router
    alive = watch_alive(r)
    p = children.start_ready(ep, "cb")
    assert wait_until(lambda: alive.has(("alive/cb", True)), 5)
    r.put("stop/cb", b"")
    msg = children.message(p, 10)
    assert msg["closed_in_callback"] and msg["close_s"] < 2.0
    assert wait_until(lambda: alive.has(("alive/cb", False)), 2)
    p.stdin.close()
    assert p.wait(10) == 0


def test_raising_callbacks_are_contained(router, caplog: pytest.LogCaptureFixture) -> None:
    ep, r = router
    c = ZenohTransport(RUN, connect=[ep])
    try:
        good = Inbox()
        c.subscribe("boom/*", lambda k, p: 1 / 0)
        c.subscribe("boom/*", good)
        c.queryable("qboom", lambda k, p: 1 / 0)
        c.queryable("qbad", lambda k, p: "not bytes")
        assert r.wait_for_subscribers("boom/1", 5)
        with caplog.at_level(logging.ERROR, logger="swarm.transport.memory"):
            for i in range(3):
                r.put("boom/1", b"%d" % i)
            assert wait_until(lambda: len(good.snapshot()) == 3, 5)
            t0 = time.monotonic()
            assert r.get("qboom", timeout_s=3.0) == []
            assert r.get("qbad", timeout_s=3.0) == []
            assert time.monotonic() - t0 < 2.0  # finalised, not timed out
            assert wait_until(lambda: c.callback_errors == 5, 2)
        assert good.snapshot() == [("boom/1", b"0"), ("boom/1", b"1"), ("boom/1", b"2")]
        logged = [rec for rec in caplog.records if rec.levelno >= logging.ERROR]
        assert len(logged) == 3  # once per (kind, key)
        assert r.callback_errors == 0
    finally:
        c.close()


def test_callbacks_run_in_arrival_order_on_one_thread(router) -> None:
    ep, r = router
    c = ZenohTransport(RUN, connect=[ep])
    try:
        got = Inbox()
        threads: set[str] = set()

        def on(k: str, p: bytes) -> None:
            threads.add(threading.current_thread().name)
            got.add(k, p)

        c.subscribe("seq/a", on)
        c.subscribe("seq/b", on)
        assert r.wait_for_subscribers("seq/a", 5) and r.wait_for_subscribers("seq/b", 5)
        sent = [(f"seq/{'ab'[i % 2]}", b"%d" % i) for i in range(200)]
        for k, p in sent:
            r.put(k, p)
        assert wait_until(lambda: len(got.snapshot()) == 200, 5)
        assert got.snapshot() == sent
        assert threads == {f"swarm-sub-{RUN}"}
    finally:
        c.close()


def test_get_from_a_subscriber_callback_reaches_own_queryable(router) -> None:
    ep, r = router
    c = ZenohTransport(RUN, connect=[ep])
    try:
        c.queryable("sense/1", lambda k, p: b"pose")
        got = Inbox()
        c.subscribe("clock", lambda k, p: got.add(c.get("sense/1", timeout_s=2.0)))
        assert r.wait_for_subscribers("clock", 5)
        t0 = time.monotonic()
        r.put("clock", b"")
        assert wait_until(lambda: got.snapshot() == [[b"pose"]], 3)
        assert time.monotonic() - t0 < 1.5  # answered, not timed out
    finally:
        c.close()


def test_a_query_sent_ahead_is_answered_when_its_deferred_reply_is_resolved(router) -> None:
    """get_async returns at once; the queryable holds the query (a Deferred) and
    replies from another thread; an unresolved one ends at the querier's timeout."""
    ep, r = router
    c = ZenohTransport(RUN, connect=[ep])
    held: list = []
    try:
        r.queryable("sense/*", lambda k, p: held.append(Deferred()) or held[-1])
        assert c.wait_for_router(5)
        t0 = time.monotonic()
        pending = c.get_async("sense/1", b"q", timeout_s=5.0)
        assert time.monotonic() - t0 < 0.5                      # returned before any reply
        assert wait_until(lambda: len(held) == 1, 3)
        threading.Timer(0.2, lambda: held[0].resolve(b"opened")).start()
        assert pending.result() == [b"opened"]
        assert time.monotonic() - t0 < 3.0                      # the reply, not the timeout
        t1 = time.monotonic()
        assert c.get_async("sense/2", b"q", timeout_s=0.5).result() == []
        assert 0.3 < time.monotonic() - t1 < 3.0
        held[1].resolve(b"late")                                # (after the timeout: dropped)
        assert r.callback_errors == 0
    finally:
        c.close()


def test_client_reconnects_to_a_restarted_router() -> None:
    ep = free_tcp_endpoint()
    r1 = ZenohTransport(RUN, mode="router", listen=[ep])
    c = ZenohTransport(RUN, connect=[ep])
    r2 = None
    try:
        got = Inbox()
        c.subscribe("k", got)
        c.liveliness_token("alive/c")
        assert c.connected_routers()
        r1.close()
        assert wait_until(lambda: not c.connected_routers(), 2)
        r2 = ZenohTransport(RUN, mode="router", listen=[ep])
        assert c.wait_for_router(5)
        alive = watch_alive(r2)
        assert wait_until(lambda: alive.has(("alive/c", True)), 5)  # token re-declared
        assert r2.wait_for_subscribers("k", 5)                     # subscriber too
        r2.put("k", b"again")
        assert wait_until(lambda: got.has(("k", b"again")), 2)
    finally:
        c.close()
        r1.close()
        if r2 is not None:
            r2.close()


def test_key_expr_matcher_agrees_with_zenoh() -> None:
    import zenoh

    chunks = ["a", "b", "@v", "*", "**"]
    exprs = ["/".join(c) for n in (1, 2, 3) for c in itertools.product(chunks, repeat=n)]
    valid = []
    for e in exprs:
        try:
            zenoh.KeyExpr(e)
            z_ok = True
        except Exception:
            z_ok = False
        try:
            validate_key_expr(e)
            ours = True
        except ValueError:
            ours = False
        assert ours == z_ok, e
        if ours:
            valid.append(e)
    assert len(valid) > 60
    for a, b in itertools.product(valid, repeat=2):
        assert key_expr_intersects(a, b) == zenoh.KeyExpr(a).intersects(b), (a, b)


def test_zenoh_runtime_env_cuts_threads(router, children) -> None:
    ep, _ = router
    default = children.start(ep, "t0")
    compact = children.start(ep, "t1", env=zenoh_runtime_env())
    n_default = children.message(default)["threads"]
    n_compact = children.message(compact)["threads"]
    log.info("client threads after setup: default runtime %d, ZENOH_RUNTIME %d",
             n_default, n_compact)
    assert n_compact < n_default


@pytest.mark.skipif(not Path("/proc/thread-self/comm").exists(), reason="needs Linux /proc")
def test_dispatcher_threads_carry_their_own_os_names(router) -> None:
    # A thread inherits its creator's OS name; dispatchers are started from a
    # Zenoh callback and would otherwise show as Zenoh's runtime threads in
    # /proc/<pid>/task (and in bench/cpu_per_tick.py --threads).
    ep, r = router
    seen = Inbox()
    c = ZenohTransport(RUN, connect=[ep])
    try:
        c.subscribe("names/*", lambda k, p: seen(("sub", Path("/proc/thread-self/comm").read_text().strip())))
        c.queryable("names-q", lambda k, p: (seen(("query", Path("/proc/thread-self/comm").read_text().strip())),
                                             b"ok")[1])
        assert wait_until(lambda: (r.put("names/1", b"x"), seen.has(("sub", "swarm-sub")))[1], 5)
        assert r.get("names-q", timeout_s=2) == [b"ok"]
        assert seen.has(("query", "swarm-query"))
    finally:
        c.close()


def test_pull_subscription_from_zenohs_channel(router) -> None:
    """A pull subscription on the router's own session and on a client in this process:
    FIFO order, nothing lost past the capacity while the caller pulls, try_recv and
    timed recv, a blocking recv woken by a put, and closing (the inbox or the
    transport) ending a waiting recv."""
    from swarm.transport.base import Inbox
    ep, r = router
    c = ZenohTransport(RUN, mode="client", connect=[ep])
    try:
        inbox = c.subscribe_pull("pull/*", capacity=4)
        assert isinstance(inbox, Inbox) and inbox.try_recv() is None
        assert wait_until(lambda: r.has_subscribers("pull/x"), 5)     # the client's (before one of its own)
        own = r.subscribe_pull("pull/*", capacity=64)
        got = []
        t = threading.Thread(target=lambda: got.extend(inbox.recv(5.0) for _ in range(20)))
        t.start()
        for i in range(20):
            r.put(f"pull/{i}", str(i).encode())
        t.join(10)
        assert got == [(f"pull/{i}", str(i).encode()) for i in range(20)]       # in order, none lost
        assert [own.try_recv() for _ in range(20)] == got and own.try_recv() is None   # its own puts too
        t0 = time.monotonic()
        assert inbox.recv(0.05) is None and 0.045 <= time.monotonic() - t0 < 1.0
        threading.Timer(0.1, lambda: r.put("pull/late", b"x")).start()
        t0 = time.monotonic()
        assert inbox.recv() == ("pull/late", b"x") and time.monotonic() - t0 < 2.0
        threading.Timer(0.1, inbox.close).start()
        assert inbox.recv() is None and inbox.try_recv() is None
        waiting = c.subscribe_pull("pull/*")
        threading.Timer(0.1, c.close).start()
        t0 = time.monotonic()
        assert waiting.recv() is None and time.monotonic() - t0 < 3.0
        with pytest.raises(ValueError):
            r.subscribe_pull("pull/*", capacity=0)
    finally:
        c.close()


def test_router_rate_limits_cut_a_burst_and_pass_paced_puts() -> None:
    """A router opened with ``rate_limits`` (the world's, per the protocol): a client's
    burst on a limited expression is cut; puts 1/Hz apart, and other keys, all pass."""
    from swarm.transport.session import open_transport
    with pytest.raises(ValueError, match="router"):
        open_transport(RUN, connect=["tcp/127.0.0.1:1"], rate_limits={"lim/*": 100.0})
    ep = free_tcp_endpoint()
    r = open_transport(RUN, listen=[ep], router=True, rate_limits={"lim/*": 100.0})
    c = ZenohTransport(RUN, connect=[ep])
    try:
        got = Inbox()
        r.subscribe("lim/*", got)
        r.subscribe("free/*", got)
        assert wait_until(lambda: (c.put("free/probe", b""), got.has(("free/probe", b"")))[1], 5)
        for n in range(500):
            c.put("lim/0", b"%d" % n)
            c.put("free/0", b"%d" % n)
        assert wait_until(lambda: sum(k == "free/0" for k, _ in got.snapshot()) == 500, 5)
        time.sleep(0.05)
        for n in range(10):
            c.put("lim/1", b"%d" % n)
            time.sleep(0.02)                     # (twice the limit's 10 ms)
        assert wait_until(lambda: sum(k == "lim/1" for k, _ in got.snapshot()) == 10, 5)
        burst = sum(k == "lim/0" for k, _ in got.snapshot())
        assert 1 <= burst < 50, burst
    finally:
        c.close()
        r.close()
