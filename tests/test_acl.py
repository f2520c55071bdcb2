"""Access control at a secure router, with every party in its own OS process.

The ACL acts only in the router (a session hears its own traffic), so each
party is a separate process started from this file (``python test_acl.py
ROLE_JSON``) that prints what it sees as JSON lines; the test reads them and
checks the *receiving* side, because a denied put is dropped silently and a
denied get just returns no replies.

``test_acl_enforced`` (≈10 s): a legit world and agent-0 on the real
:class:`swarm.transport.zenoh_backend.ZenohTransport`, a viewer, a rogue
client logged in as agent-1, a ``guest`` with a valid password but no
policy, and clients with no/wrong credentials.

``test_lockstep_through_secure_router_matches_plain`` (≈15 s): the real
``swarm world`` and six ``swarm agent`` processes run under the ACL, bitwise
as through a plain router.

``test_every_acl_rule_is_needed`` (marked slow too, 2–4 min, runs only when
``-m`` names ``slow``): removes each (rule, message) pair of
:func:`swarm.deploy.acl.acl_config` in turn and shows that exactly the
legitimate flows it is stated to enable (:func:`_enabled_by`) stop, while
all others go on — the ACL grants nothing it does not need.

Role processes dump their threads' stacks on SIGUSR1 (faulthandler), for
debugging a stalled party.
"""

from __future__ import annotations

import copy
import json
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable
RUN = "acltest"
#: Deadline of every wait.  Generous: waits end as soon as their condition
#: holds, and a shared 2-core machine can stall a process for seconds.
DEADLINE_S = 30.0
ZENOH_RUNTIME = ("(app: (worker_threads: 1), acc: (handover: app), tx: (handover: app), "
                 "rx: (handover: app), net: (handover: app))")


# --------------------------------------------------------------------------
# The role process (runs in a child: python test_acl.py '{...}')
# --------------------------------------------------------------------------

def _role_main(spec: dict) -> None:
    """Run one party as described by ``spec`` and report on stdout."""
    out_lock = threading.Lock()

    def emit(**kw):
        with out_lock:
            sys.stdout.write(json.dumps({**kw, "t": round(time.monotonic(), 4)}) + "\n")
            sys.stdout.flush()

    import faulthandler
    import signal
    faulthandler.register(signal.SIGUSR1, all_threads=True)
    who, run = spec["who"], spec["run"]
    prefix = f"swarm/{run}/"
    if spec["backend"] == "transport":
        from swarm.transport.zenoh_backend import ZenohTransport
        try:
            t = ZenohTransport(run, connect=[spec["connect"]], user=spec.get("user"),
                               password=spec.get("password"), open_timeout_s=10.0)
        except Exception as e:  # noqa: BLE001
            emit(ev="open_failed", err=str(e)[:300])
            return
        emit(ev="opened")
        keep = [t.subscribe(k, lambda key, p: emit(ev="recv", key=key, payload=p.decode()))
                for k in spec.get("sub", [])]
        keep += [t.watch_liveliness(k, lambda key, alive: emit(ev="live", key=key, alive=alive))
                 for k in spec.get("lsub", [])]
        keep += [t.liveliness_token(k) for k in spec.get("token", [])]
        keep += [t.queryable(k, lambda key, p: f"{who}:{key}".encode())
                 for k in spec.get("queryable", [])]

        def put(k, payload):
            t.put(k, payload.encode())

        def get(k):
            return [p.decode() for p in t.get(k, timeout_s=0.3)]

        def matching(k):
            return t.has_subscribers(k)

        def lget(k):  # the Transport interface has no liveliness get: use its session
            replies = t._session.liveliness().get(prefix + k, timeout=0.3)
            return sorted(str(r.ok.key_expr)[len(prefix):] for r in replies if r.ok is not None)

        close = t.close
    else:
        import zenoh
        cfg = zenoh.Config()
        for path, value in [("mode", "client"), ("connect/endpoints", [spec["connect"]]),
                            ("scouting/multicast/enabled", False),
                            ("scouting/gossip/enabled", False)]:
            cfg.insert_json5(path, json.dumps(value))
        if spec.get("user") is not None:
            cfg.insert_json5("transport/auth/usrpwd/user", json.dumps(spec["user"]))
            cfg.insert_json5("transport/auth/usrpwd/password", json.dumps(spec["password"]))
        try:
            s = zenoh.open(cfg)
        except Exception as e:  # noqa: BLE001
            emit(ev="open_failed", err=str(e)[:300])
            return
        emit(ev="opened")

        def rel(key):
            return str(key)[len(prefix):] if str(key).startswith(prefix) else str(key)

        def on_query(q):
            q.reply(q.key_expr, f"{who}:{rel(q.key_expr)}")

        keep = [s.declare_subscriber(prefix + k, lambda smp: emit(
                    ev="recv", key=rel(smp.key_expr), payload=smp.payload.to_bytes().decode()))
                for k in spec.get("sub", [])]
        keep += [s.liveliness().declare_subscriber(prefix + k, lambda smp: emit(
                    ev="live", key=rel(smp.key_expr), alive=smp.kind == zenoh.SampleKind.PUT),
                    history=True) for k in spec.get("lsub", [])]
        keep += [s.liveliness().declare_token(prefix + k) for k in spec.get("token", [])]
        keep += [s.declare_queryable(prefix + k, on_query) for k in spec.get("queryable", [])]

        def put(k, payload):  # BLOCK: never dropped by a congested queue
            s.put(prefix + k, payload, congestion_control=zenoh.CongestionControl.BLOCK)

        def get(k):
            return [r.ok.payload.to_bytes().decode() for r in s.get(prefix + k, timeout=0.3)
                    if r.ok is not None]

        def lget(k):
            return sorted(rel(r.ok.key_expr) for r in s.liveliness().get(prefix + k, timeout=0.3)
                          if r.ok is not None)

        matching = None

        def close():
            for k in keep:
                k.undeclare()
            s.close()

    emit(ev="declared")
    stop = threading.Event()
    threading.Thread(target=lambda: (sys.stdin.read(), stop.set()), daemon=True).start()
    n, rounds = 0, spec.get("rounds")
    while not stop.is_set():
        if rounds is None or n < rounds:
            for k in spec.get("put", []):
                put(k, f"{who}:{n}")
            for k in spec.get("get", []):
                emit(ev="reply", key=k, payloads=get(k))
            for k in spec.get("lget", []) if lget else []:
                emit(ev="lget", key=k, keys=lget(k))
            for k in spec.get("matching", []) if matching else []:
                emit(ev="matching", key=k, value=matching(k))
            n += 1
            if n % 10 == 0:
                emit(ev="round", n=n)
            if n == rounds:
                emit(ev="done")
        stop.wait(spec.get("period", 0.05))
    close()
    emit(ev="closed")


# --------------------------------------------------------------------------
# The harness (test side)
# --------------------------------------------------------------------------

def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _env() -> dict[str, str]:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    env.pop("RUST_LOG", None)
    env.pop("ZENOH_RUNTIME", None)
    if ZENOH_RUNTIME:
        env["ZENOH_RUNTIME"] = ZENOH_RUNTIME
    return env


class Party:
    """A child process owned by PID, whose JSON-line reports are collected."""

    def __init__(self, name: str, argv: list[str], procs: list["Party"]):
        self.name = name
        self.events: list[dict] = []
        self._cond = threading.Condition()
        self.proc = subprocess.Popen(argv, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, text=True, env=_env(), cwd=ROOT)
        procs.append(self)
        self.stderr: list[str] = []
        threading.Thread(target=self._read, daemon=True).start()
        threading.Thread(target=lambda: self.stderr.extend(self.proc.stderr), daemon=True).start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            if line.startswith("{"):
                with self._cond:
                    self.events.append(json.loads(line))
                    self._cond.notify_all()
        with self._cond:
            self._cond.notify_all()

    def wait_for(self, pred, timeout: float, what: str) -> None:
        """Wait until ``pred(events)`` holds, else fail naming ``what``."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while not pred(self.events):
                left = deadline - time.monotonic()
                if left <= 0 or (self.proc.poll() is not None and not pred(self.events)
                                 and left < timeout - 0.5):
                    raise AssertionError(f"{self.name}: timed out waiting for {what}; "
                                         f"last events {self.events[-5:]}, "
                                         f"stderr {''.join(self.stderr)[-800:]}")
                self._cond.wait(min(left, 0.1))

    def count(self, **match) -> int:
        with self._cond:
            return sum(1 for e in self.events if all(e.get(k) == v for k, v in match.items()))

    def stop(self) -> None:
        """Close stdin (the child closes its session and exits)."""
        try:
            self.proc.stdin.close()
        except OSError:
            pass


def _client(name, procs, port, *, user=None, password=None, backend="raw", **script):
    spec = {"who": name, "run": RUN, "backend": backend,
            "connect": f"tcp/127.0.0.1:{port}", "user": user, "password": password, **script}
    return Party(name, [PY, __file__, json.dumps(spec)], procs)


def _router(procs, port, secure_dir: Path) -> Party:
    r = Party("router", [PY, "-m", "swarm.deploy.router", "--listen",
                         f"tcp/127.0.0.1:{port}", "--secure-dir", str(secure_dir),
                         "--log-level", "WARNING"], procs)
    _wait_port(port, r)
    return r


def _wait_port(port: int, r: Party) -> None:
    """Wait until the router ``r`` accepts TCP connections on ``port``."""
    deadline = time.monotonic() + DEADLINE_S
    while True:
        try:
            socket.create_connection(("127.0.0.1", port), 0.2).close()
            return
        except OSError:
            if r.proc.poll() is not None or time.monotonic() > deadline:
                raise AssertionError(f"router did not start: {''.join(r.stderr)[-800:]}")
            time.sleep(0.05)


def _teardown(procs: list[Party]) -> None:
    """Stop every child politely, then by PID; assert none remains."""
    for p in procs:
        p.stop()
    deadline = time.monotonic() + 5
    for p in procs:
        try:
            p.proc.wait(max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            p.proc.kill()
    for p in procs:
        if p.proc.poll() is None:
            p.proc.kill()
        p.proc.wait(5)
    alive = [p.name for p in procs if p.proc.poll() is None or Path(f"/proc/{p.proc.pid}").exists()
             and _is_our_child(p.proc.pid)]
    assert not alive, f"processes left running: {alive}"


def _is_our_child(pid: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return int(stat.rsplit(")", 1)[1].split()[1]) == os.getpid()


def _creds(keys_dir: Path, user: str) -> dict:
    from swarm.deploy.keys import credential_file, load_credentials
    c = load_credentials(credential_file(keys_dir, user))
    return {"user": c.user, "password": c.password}


def _recv(party: Party, key: str, sender: str) -> int:
    return sum(1 for e in party.events if e["ev"] == "recv" and e["key"] == key
               and e["payload"].split(":")[0] == sender)


# --------------------------------------------------------------------------
# Tests
# --------------------------------------------------------------------------

@pytest.mark.multiprocess
@pytest.mark.timeout(90)
def test_acl_enforced(tmp_path):
    from swarm.deploy.keys import DICTIONARY_FILE, ROUTER_DIR, write_keys

    write_keys(tmp_path, n_agents=2, run=RUN)
    with open(tmp_path / ROUTER_DIR / DICTIONARY_FILE, "a") as f:
        f.write("guest:guest-password-with-no-policy\n")
    port = _free_port()
    procs: list[Party] = []
    try:
        _router(procs, port, tmp_path / ROUTER_DIR)
        world = _client("world", procs, port, backend="transport", **_creds(tmp_path, "world"),
                        queryable=["sense/*"], token=["alive/world"],
                        sub=["ready/*", "cmd/*", "event/*"], lsub=["alive/*"],
                        put=["clock", "state"], matching=["clock", "state"])
        agent0 = _client("agent-0", procs, port, backend="transport",
                         **_creds(tmp_path, "agent-0"), sub=["clock", "event/*"],
                         token=["alive/0"], lsub=["alive/*"],
                         put=["event/0", "ready/0", "cmd/0"], get=["sense/0"])
        viewer = _client("viewer", procs, port, **_creds(tmp_path, "viewer"),
                         sub=["state", "**"], lget=["alive/*"], period=0.1)
        refused = [
            _client("anonymous", procs, port),
            _client("wrong-password", procs, port, user="agent-1", password="not-it"),
            _client("unknown-user", procs, port, user="mallory", password="x"),
        ]

        # Clients without valid credentials are refused at zenoh.open.
        for p in refused:
            p.wait_for(lambda ev: any(e["ev"] in ("open_failed", "opened") for e in ev),
                       DEADLINE_S, "open to finish")
            assert p.count(ev="open_failed") == 1 and p.count(ev="opened") == 0, p.events

        # Legit traffic flows.
        agent0.wait_for(lambda ev: _recv(agent0, "clock", "world") >= 3, DEADLINE_S, "clock")
        world.wait_for(lambda ev: all(_recv(world, k, "agent-0") >= 3
                                      for k in ("event/0", "ready/0", "cmd/0")), DEADLINE_S,
                       "agent-0's puts")
        agent0.wait_for(lambda ev: sum(e["ev"] == "reply" and e["payloads"] == ["world:sense/0"]
                                       for e in ev) >= 3, DEADLINE_S, "sense/0 replies")
        agent0.wait_for(lambda ev: any(e["ev"] == "live" and e["key"] == "alive/world"
                                       and e["alive"] for e in ev), DEADLINE_S, "alive/world")
        world.wait_for(lambda ev: any(e["ev"] == "live" and e["key"] == "alive/0"
                                      and e["alive"] for e in ev), DEADLINE_S, "alive/0")
        world.wait_for(lambda ev: any(e["ev"] == "matching" and e["key"] == "clock"
                                      and e["value"] for e in ev), DEADLINE_S,
                       "matching subscribers on clock")
        viewer.wait_for(lambda ev: _recv(viewer, "state", "world") >= 3, DEADLINE_S, "state")
        viewer.wait_for(lambda ev: any(e["ev"] == "lget" and {"alive/0", "alive/world"}
                                       <= set(e["keys"]) for e in ev), DEADLINE_S, "liveliness get")

        # Now that legit traffic flows, the rogues have a go.
        rogue = _client("rogue", procs, port, **_creds(tmp_path, "agent-1"),
                        sub=["**", "state", "ready/*", "cmd/0", "clock"], queryable=["sense/0"], token=["alive/5"], rounds=20,
                        put=["event/0", "clock", "state", "ready/0", "cmd/0", "event/1"],
                        get=["sense/0", "sense/1"], lsub=["alive/*"])
        guest = _client("guest", procs, port, user="guest",
                        password="guest-password-with-no-policy", sub=["**"], rounds=20,
                        put=["event/0", "clock"], get=["sense/0"], token=["alive/6"])

        # Let the rogues finish their rounds, then let legit traffic run on
        # past them, so anything they sent would have been delivered by now.
        for p in (rogue, guest):
            p.wait_for(lambda ev: any(e["ev"] == "done" for e in ev), DEADLINE_S, "rounds")
        c0, w0 = _recv(agent0, "clock", "world"), _recv(world, "ready/0", "agent-0")
        agent0.wait_for(lambda ev: _recv(agent0, "clock", "world") >= c0 + 5, DEADLINE_S, "more clock")
        world.wait_for(lambda ev: _recv(world, "ready/0", "agent-0") >= w0 + 5, DEADLINE_S,
                       "more ready/0")

        # Controls: the rogue *is* connected and may use its own keys.
        assert _recv(agent0, "event/1", "rogue") >= 3, "rogue's own event/1 must arrive"
        assert _recv(world, "event/1", "rogue") >= 3
        assert any(e["ev"] == "reply" and e["key"] == "sense/1" and e["payloads"]
                   == ["world:sense/1"] for e in rogue.events), "rogue may query sense/1"

        # Nothing the rogue or the guest may not send reached anyone.
        for receiver in (world, agent0, viewer):
            bad = [e for e in receiver.events if e["ev"] == "recv"
                   and e["payload"].split(":")[0] in ("rogue", "guest")
                   and (e["key"], e["payload"].split(":")[0]) != ("event/1", "rogue")]
            assert not bad, f"{receiver.name} received forbidden samples: {bad[:5]}"
        # The rogue cannot read sense/0, nor impersonate its queryable.
        # (its own queryable on sense/0 answers it locally, never the world)
        assert all(set(e["payloads"]) <= {"rogue:sense/0"} for e in rogue.events
                   if e["ev"] == "reply" and e["key"] == "sense/0")
        assert all(set(e["payloads"]) <= {"world:sense/0"} for e in agent0.events
                   if e["ev"] == "reply"), "agent-0 got a reply not from the world"
        assert all(e["payloads"] == [] for e in guest.events if e["ev"] == "reply")
        # Nor fake liveliness.
        for receiver in (world, agent0):
            seen = {e["key"] for e in receiver.events if e["ev"] == "live"}
            assert not seen & {"alive/5", "alive/6"}, seen
        # Snooping on ** yields only what each may receive.
        # (a session also hears its own puts: only samples from others count)
        def heard(p):
            return {e["key"] for e in p.events if e["ev"] == "recv"
                    and e["payload"].split(":")[0] != p.name}
        assert _recv(rogue, "clock", "world") >= 1, "rogue may subscribe to clock"
        assert heard(rogue) <= {"clock", "event/0", "event/1"}, heard(rogue)
        assert heard(viewer) <= {"state", "clock"}, heard(viewer)
        assert not heard(guest), heard(guest)
    finally:
        _teardown(procs)


def _lockstep(tmp_path: Path, name: str, secure: bool, n: int = 6, ticks: int = 40) -> Path:
    """Run ``swarm world`` + ``n`` ``swarm agent`` processes through a standalone
    router (secure or plain); return the run directory."""
    from swarm.deploy.keys import ROUTER_DIR, credential_file
    port = _free_port()
    out = tmp_path / name
    ep = f"tcp/127.0.0.1:{port}"
    # a long phase timeout: on a loaded machine a timed-out agent would hold
    # its last command and the runs would differ for reasons not under test
    common = ["paper-complete", "--set", f"ticks={ticks}", "--set",
              "emulator.phase_timeout_s=60", "--run", RUN, "--connect", ep]
    procs: list[Party] = []
    try:
        if secure:
            _router(procs, port, tmp_path / ROUTER_DIR)
        else:
            r = Party("router", [PY, "-m", "swarm.deploy.router", "--listen", ep,
                                 "--log-level", "WARNING"], procs)
            _wait_port(port, r)
        cred = (lambda user: ["--credentials", str(credential_file(tmp_path, user))]) \
            if secure else (lambda user: [])
        world = Party("world", [PY, "-m", "swarm.app", "-v", "world", *common, "--out", str(out),
                                "--no-recording", *cred("world")], procs)
        for i in range(n):
            Party(f"agent-{i}", [PY, "-m", "swarm.app", "agent", *common, "--id", str(i),
                                 *cred(f"agent-{i}")], procs)
        try:
            world.proc.wait(120)
        except subprocess.TimeoutExpired:
            raise AssertionError(f"world did not finish: {''.join(world.stderr)[-800:]}")
        assert world.proc.returncode == 0, "".join(world.stderr)[-800:]
        return out
    finally:
        _teardown(procs)
        out.mkdir(parents=True, exist_ok=True)
        for p in procs:  # kept beside the run, for a diverging run's post-mortem
            (out / f"{p.name}.log").write_text("".join(p.stderr))


def _agents_died(run_dir: Path) -> list:
    summary = json.loads((run_dir / "summary.json").read_text())
    return [c for c in summary.get("agents", {}).get("state_changes", [])
            if c.get("state") != "alive"]


def _lockstep_settled(tmp_path: Path, name: str, secure: bool) -> Path:
    """:func:`_lockstep`, run once more if the world saw agents die.

    On a heavily loaded machine (load average 20-90 from concurrent work) a
    run occasionally loses every agent at once — the world's and the agents'
    liveliness vanish together ("the world vanished; exiting") — through a
    plain router as well as the secure one (3 of ~25 runs, none with a quiet
    machine).  That is the emulator's behaviour under load, not access
    control, so it is retried once (with a warning) rather than compared."""
    import warnings
    out = _lockstep(tmp_path, name, secure=secure)
    died = _agents_died(out)
    if died:
        warnings.warn(f"{name}: agents died mid-run ({died[:3]}…); retrying once")
        out = _lockstep(tmp_path, name + "-retry", secure=secure)
        assert not _agents_died(out), f"{name}: agents died again: {_agents_died(out)[:5]}"
    return out


@pytest.mark.multiprocess
@pytest.mark.timeout(400)
def test_lockstep_through_secure_router_matches_plain(tmp_path):
    """The real world and agent processes run under the ACL, and the secure
    run is bitwise the run through a plain router."""
    import numpy as np

    from swarm.deploy.keys import write_keys
    write_keys(tmp_path, n_agents=6, run=RUN)
    secure = _lockstep_settled(tmp_path, "secure", secure=True)
    plain = _lockstep_settled(tmp_path, "plain", secure=False)
    for run_dir in (secure, plain):
        summary = json.loads((run_dir / "summary.json").read_text())
        assert summary["complete"] is True and summary["N"] == 6
        timeouts = summary.get("agents", {}).get("timeouts", [])
        assert not any(timeouts), f"{run_dir.name}: agents timed out {timeouts}"
    a, b = np.load(secure / "trajectory.npz"), np.load(plain / "trajectory.npz")
    assert a.files == b.files
    for k in a.files:
        assert np.array_equal(a[k], b[k]), k


# -- ablation ----------------------------------------------------------------

def _flows(parties: list[Party], since: float | None = None) -> set[str]:
    """What each party heard from others: 'B recv K from A', 'B reply K', …

    With ``since`` (a ``time.monotonic()`` value; CLOCK_MONOTONIC is shared by
    all processes) only samples, replies and liveliness-get results reported
    after it count — a *sustained* flow, not a few samples that slipped out
    before a publisher learnt that nobody may hear it.  Liveliness changes
    ('live') happen once, so they always count."""
    f: set[str] = set()
    for p in parties:
        for e in list(p.events):
            if since is not None and e["ev"] in ("recv", "reply", "lget") and e["t"] <= since:
                continue
            if e["ev"] == "recv" and e["payload"].split(":")[0] != p.name:
                f.add(f"{p.name} recv {e['key']} from {e['payload'].split(':')[0]}")
            elif e["ev"] == "reply" and e["payloads"]:
                f.add(f"{p.name} reply {e['key']}")
            elif e["ev"] == "live" and e["alive"]:
                f.add(f"{p.name} live {e['key']}")
            elif e["ev"] == "lget":
                f.update(f"{p.name} lget {k}" for k in e["keys"])
    return f


#: Every legitimate flow of the ablation scenario (see :func:`_ablation_parties`).
ALL_FLOWS = {
    "agent-0 recv clock from world", "agent-1 recv clock from world",
    "viewer recv state from world",
    "agent-0 recv event/1 from agent-1", "agent-1 recv event/0 from agent-0",
    "agent-0 reply sense/0", "agent-1 reply sense/1",
    "agent-0 live alive/world", "agent-0 live alive/1",
    "agent-1 lget alive/world", "agent-1 lget alive/0",
    "world live alive/0", "world live alive/1",
    *(f"world recv {k}/{i} from agent-{i}" for k in ("event", "ready", "cmd") for i in (0, 1)),
}


def _enabled_by(rule_id: str, message: str) -> set[str]:
    """The flows that removing ``message`` from rule ``rule_id`` must stop:
    what each permission is for, stated up front and checked by ablation."""
    def agent_puts(i: int) -> set[str]:
        return ({f"world recv {k}/{i} from agent-{i}" for k in ("event", "ready", "cmd")}
                | {f"agent-{1 - i} recv event/{i} from agent-{i}"})
    world_puts = {"agent-0 recv clock from world", "agent-1 recv clock from world",
                  "viewer recv state from world"}
    sense = {"agent-0 reply sense/0", "agent-1 reply sense/1"}
    table = {
        "world-publish": world_puts,
        "world-answer": sense,
        "world-listen": {f"world recv {k}/{i} from agent-{i}" for k in ("event", "ready", "cmd")
                         for i in (0, 1)},
        "world-token": {"agent-0 live alive/world", "agent-1 lget alive/world"},
        "world-query": set(),          # faults/tick: no injector in the ablation
        "injector-answer": set(),
        "agents-listen": {"agent-0 recv clock from world", "agent-1 recv clock from world",
                          "agent-0 recv event/1 from agent-1",
                          "agent-1 recv event/0 from agent-0"},
        "viewer-listen": {"viewer recv state from world"},
        "agent-0-publish": agent_puts(0),
        "agent-1-publish": agent_puts(1),
        "agent-0-query": {"agent-0 reply sense/0"},
        "agent-1-query": {"agent-1 reply sense/1"},
        "agent-0-token": {"world live alive/0", "agent-1 lget alive/0"},
        "agent-1-token": {"world live alive/1", "agent-0 live alive/1"},
    }
    if rule_id.startswith("world+viewer+agents-watch"):     # (everyone but the injector)
        # watchers (liveliness subscribers): agent-0 and world; querier: agent-1
        watch = {"agent-0 live alive/world", "agent-0 live alive/1", "world live alive/0",
                 "world live alive/1"}
        query = {"agent-1 lget alive/world", "agent-1 lget alive/0"}
        return {"declare_liveliness_subscriber": watch, "liveliness_query": query,
                "liveliness_token": watch | query}[message]
    return table[rule_id.rsplit("-", 1)[0]]


def _ablation_parties(procs: list[Party], port: int, keys_dir: Path) -> list[Party]:
    """world, agent-0 (watches liveliness), agent-1 (only queries liveliness),
    viewer; all on ZenohTransport (declared publishers), running until stopped."""
    t = {"backend": "transport"}
    return [
        _client("world", procs, port, **_creds(keys_dir, "world"), **t,
                queryable=["sense/*"], token=["alive/world"],
                sub=["ready/*", "cmd/*", "event/*"], lsub=["alive/*"], put=["clock", "state"]),
        _client("agent-0", procs, port, **_creds(keys_dir, "agent-0"), **t,
                sub=["clock", "event/*"], token=["alive/0"], lsub=["alive/*"],
                put=["event/0", "ready/0", "cmd/0"], get=["sense/0"]),
        _client("agent-1", procs, port, **_creds(keys_dir, "agent-1"), **t,
                sub=["clock", "event/*"], token=["alive/1"], lget=["alive/*"],
                put=["event/1", "ready/1", "cmd/1"], get=["sense/1"]),
        _client("viewer", procs, port, **_creds(keys_dir, "viewer"), **t, sub=["state"]),
    ]


def _run_scenario(tmp_path: Path, access: dict, must_lose: set[str]) -> set[str]:
    """Router with ``access`` and the ablation parties.  Waits until every
    flow not in ``must_lose`` is seen, then for 20 more rounds of every party,
    and returns the flows sustained in those rounds (see :func:`_flows`)."""
    import shutil

    from swarm.deploy.keys import ACL_FILE, ROUTER_DIR
    sdir = tmp_path / f"router-{time.monotonic_ns()}"
    shutil.copytree(tmp_path / ROUTER_DIR, sdir)
    (sdir / ACL_FILE).write_text(json.dumps(access))
    port = _free_port()
    procs: list[Party] = []
    try:
        _router(procs, port, sdir)
        parties = _ablation_parties(procs, port, tmp_path)
        rest = ALL_FLOWS - must_lose
        deadline = time.monotonic() + 2 * DEADLINE_S
        while not rest <= _flows(parties):
            if time.monotonic() > deadline:
                raise AssertionError(f"flows not seen (load? or a rule does more than "
                                     f"stated): {sorted(rest - _flows(parties))}")
            time.sleep(0.05)
        since = time.monotonic()
        marks = {p.name: max([e["n"] for e in p.events if e["ev"] == "round"], default=0)
                 for p in parties}
        for p in parties:
            p.wait_for(lambda ev, p=p: any(e["ev"] == "round" and e["n"] >= marks[p.name] + 20
                                           for e in ev), DEADLINE_S, "20 more rounds")
        sustained = _flows(parties, since)
        assert rest <= sustained, f"flows stopped: {sorted(rest - sustained)}"
        return sustained
    finally:
        _teardown(procs)


def _without(access: dict, rule_index: int, message: str) -> dict:
    """``access`` with ``message`` removed from rule ``rule_index`` (and the
    rule, and policies left empty, removed when nothing remains)."""
    a = copy.deepcopy(access)
    rule = a["rules"][rule_index]
    rule["messages"] = [m for m in rule["messages"] if m != message]
    if not rule["messages"]:
        a["rules"].pop(rule_index)
        for p in a["policies"]:
            p["rules"] = [r for r in p["rules"] if r != rule["id"]]
        a["policies"] = [p for p in a["policies"] if p["rules"]]
    return a


@pytest.mark.multiprocess
@pytest.mark.slow
@pytest.mark.timeout(300)
def test_every_acl_rule_is_needed(tmp_path, request):
    if "slow" not in (request.config.option.markexpr or ""):
        pytest.skip("ablation (2-4 min) runs only when -m selects 'slow'")
    from swarm.deploy.acl import acl_config
    from swarm.deploy.keys import write_keys

    write_keys(tmp_path, n_agents=2, run=RUN)
    access = acl_config(RUN, 2)
    assert ALL_FLOWS <= _run_scenario(tmp_path, access, set())
    failures = []
    for i, rule in enumerate(access["rules"]):
        for message in rule["messages"]:
            must_lose = _enabled_by(rule["id"], message)
            seen = _run_scenario(tmp_path, _without(access, i, message), must_lose)
            if seen & must_lose:
                failures.append((rule["id"], message, sorted(seen & must_lose)))
    assert not failures, f"permissions that were not needed for what they claim: {failures}"


if __name__ == "__main__":
    _role_main(json.loads(sys.argv[1]))
