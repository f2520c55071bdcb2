"""The bare-Zenoh floor of a lockstep round: the emulator's messages, no control work.

A world process and N agent processes exchange *exactly the messages of one
lockstep round* of :mod:`world.world` / :mod:`agents.agent` and wait exactly
where those wait, but compute nothing:

* world (the router session, ``listen``): opens tick k, answers the
  ``sense/<i>`` queries held for it (a ``sense`` reply of the real size),
  puts ``clock`` phase 1 (with every agent's latest event seq), waits for
  every ``ready/<i>``, puts ``clock`` phase 2, waits for every ``cmd/<i>``,
  puts ``state``;
* agent i (a client): on phase 1 reads the reply of the ``sense/<i>`` query
  it sent with its last cmd, puts ``event/<i>`` when it "triggers" — at the
  ticks given (``swarm bench`` replays the reference simulator's trigger
  pattern, which the lockstep emulator reproduces exactly), or at ticks with
  (k + i) % every == 0, k ≥ 1 — then ``ready/<i>``; on
  phase 2 waits for the events of its neighbours that the clock announces,
  then puts ``cmd/<i>`` and sends the next tick's sense query (``ahead``);
* the same keys under ``swarm/<run>/``, payloads built with
  :func:`swarm.protocol.encode` with dummy values of the real shapes, the
  same :class:`~swarm.transport.zenoh_backend.ZenohTransport` settings
  (:func:`swarm.transport.session.open_transport`, so ``SWARM_ZENOH_RUNTIME`` is
  honoured the same way), liveliness tokens ``alive/<i>`` and ``alive/world``;
* the same process layout: the world is one process, the agents are forked
  by one host process that has not imported zenoh; every child opens its own
  session after the fork and closes it explicitly.

The scenario (name or TOML path plus ``--set`` overrides) only supplies N, the
neighbour lists and the dimensions.  :func:`run_floor` launches and supervises
both processes by PID (:class:`swarm.app.supervisor.Supervisor`) and returns the
world's result (ticks, wall_s from tick 0, startup_s, per-tick percentiles,
timeouts) plus the PSS of the agent processes sampled mid-run; the harness (tick
loop, launcher, command line) is :mod:`swarm.app.rounds`'.

Usage (normally through ``swarm bench``)::

    .venv/bin/python -m swarm.app.floor run paper-complete --ticks 300
    .venv/bin/python -m swarm.app.floor run paper-sphere-200 --ticks 40 --runtime compact
"""

from __future__ import annotations

import json
import os
import queue
import signal
import sys
import threading
import time
from pathlib import Path

from swarm.app import rounds
from swarm.app.rounds import EVERY_DEFAULT, telemetry as dummy_telemetry  # noqa: F401  (tests use the name)


def _open(run: str, **kw):
    """The emulator's transport (:func:`swarm.transport.session.open_transport`); ``SWARM_FLOOR_DIRECT=1`` (an
    experiment knob, not the emulator's setting) runs the callbacks on Zenoh's thread instead."""
    from swarm.protocol import keys
    from swarm.transport.session import open_transport
    return open_transport(run, direct_always=os.environ.get("SWARM_FLOOR_DIRECT") == "1", encodings=keys.encoding, **kw)


# --------------------------------------------------------------------------- world


def world_main(scenario: str, sets: list[str], *, run: str, listen: str, ticks: int, out: str,
               every: int = EVERY_DEFAULT) -> int:
    import msgpack
    from swarm.protocol import encode, keys
    from swarm.transport.base import Deferred
    sc, nbrs, pose_dim = rounds.shapes(scenario, sets)
    n, dim = sc.n, sc.dim
    timeout = sc.emulator["phase_timeout_s"]
    rounds.raise_on_sigterm()
    t = _open(run, listen=[listen], router=True, open_timeout_s=sc.emulator["start_timeout_s"], direct=True)
    cond = threading.Condition()
    state = {"k": 0, "ready": set(), "cmds": set(), "alive": set()}
    seqs = [0] * n
    # Dummy values of the real shapes: floats stay floats (9 bytes in msgpack).
    p = [[0.123456789 * (i + 1) + 0.1 * d for d in range(dim)] for i in range(n)]
    r = [[[0.987654321 * (j - i) + 0.01 * d for d in range(dim)] for j in nbrs[i]] for i in range(n)]
    pose = [0.5 + 0.001 * x for x in range(n * pose_dim)]
    # Fail loudly here (not inside a callback) if the message schemas changed.
    encode("sense", i=0, k=0, p=p[0], theta=0.25, r=r[0])
    encode("state", k=0, t=0.0, n=n, pose=pose)

    def sender(key: str, name: str) -> int | None:
        parsed = keys.parse(key, n)
        return parsed[1] if parsed is not None and parsed[0] == name else None

    asked: dict = {}      # agent -> its query for the next tick (sent with its cmd), as the world holds it

    def on_sense(key: str, payload: bytes):
        i = sender(key, "sense")
        if i is None:
            return None
        q = msgpack.unpackb(payload)
        with cond:
            if q.get("ahead") and q["k"] == state["k"] + 1:
                asked[i] = d = Deferred()
                return d
        return encode("sense", i=i, k=state["k"], p=p[i], theta=0.25, r=r[i])

    def on_ready(key: str, payload: bytes):
        i = sender(key, "ready")
        m = msgpack.unpackb(payload)
        with cond:
            if m["seq"] > seqs[i]:
                seqs[i] = m["seq"]
            if m["k"] == state["k"]:
                state["ready"].add(i)
                cond.notify_all()

    def on_cmd(key: str, payload: bytes):
        i = sender(key, "cmd")
        m = msgpack.unpackb(payload)
        with cond:
            if m["k"] == state["k"]:
                state["cmds"].add(i)
                cond.notify_all()

    def on_alive(key: str, alive: bool):
        i = sender(key, "alive")
        if i is None:
            return
        with cond:
            (state["alive"].add if alive else state["alive"].discard)(i)
            cond.notify_all()

    def wait(box: str, deadline: float, expect: set | None = None) -> bool:
        """Until ``box`` holds every expected agent that is still alive (as the world waits)."""
        with cond:
            while True:
                need = (expect & state["alive"]) if expect is not None else set(range(n))
                if need <= state[box]:
                    return True
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                cond.wait(left)

    def clock(k: int, phase: int, end: bool = False):
        with cond:
            s = list(seqs)
        t.put(keys.CLOCK, encode("clock", k=k, t=k * sc.dt, phase=phase, seqs=s, end=end))

    handles = [t.queryable(keys.SENSE_ANY, on_sense), t.subscribe(keys.READY_ANY, on_ready),
               t.subscribe(keys.CMD_ANY, on_cmd), t.watch_liveliness(keys.ALIVE_ANY, on_alive, history=True),
               t.liveliness_token(keys.ALIVE_WORLD)]
    stamps = []          # (clock 1, last ready, last cmd) per tick, as the world records them

    def one_tick(k: int) -> bool:
        a = time.perf_counter()
        with cond:
            state["k"] = k
            state["ready"] = set()
            state["cmds"] = set()
            expect = set(state["alive"])
            due = list(asked.items())
            asked.clear()
        for i, d in due:
            d.resolve(encode("sense", i=i, k=k, p=p[i], theta=0.25, r=r[i]))
        clock(k, 1)
        ok = wait("ready", time.monotonic() + timeout, expect)
        t1 = time.perf_counter()
        with cond:
            got = set(state["ready"])
        clock(k, 2)
        ok = wait("cmds", time.monotonic() + timeout, got) and ok
        stamps.append((a, t1, time.perf_counter()))
        t.put(keys.STATE, encode("state", k=k, t=k * sc.dt, n=n, pose=pose))
        return ok

    result = rounds.new_result(n, every=every)
    code = 0
    try:
        t0 = time.monotonic()
        if not wait("alive", t0 + sc.emulator["start_timeout_s"]):
            print(f"floor world: only {len(state['alive'])} of {n} agents alive", file=sys.stderr)
            code = 3
            return code
        result["startup_s"] = time.monotonic() - t0
        rounds.tick_loop(result, ticks, one_tick, label="floor world")
        with cond:
            result["alive_at_end"] = len(state["alive"])
        result["complete"] = result["complete"] and result["alive_at_end"] == n
        from swarm.paper.metrics import lockstep_timing
        result["lockstep_timing"] = lockstep_timing(stamps)
    except KeyboardInterrupt:
        code = 130
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        try:
            clock(state["k"], 0, end=True)
        except Exception:
            pass
        Path(out).write_text(json.dumps(result) + "\n")
        for h in reversed(handles):
            h.close()
        t.close()
    return code


# --------------------------------------------------------------------------- agents


def agent_main(scenario: str, sets: list[str], *, i: int, run: str, connect: str, every: int,
               shapes=None, fires: "set[int] | None" = None) -> int:
    """One floor agent; ``shapes`` (from :func:`swarm.app.rounds.shapes`) is inherited from the host when forked."""
    import msgpack
    from swarm.protocol import encode, keys
    sc, nbrs_all, _ = shapes or rounds.shapes(scenario, sets)
    nbrs, dim = nbrs_all[i], sc.dim
    timeout = sc.emulator["phase_timeout_s"]
    t = _open(run, connect=[connect], open_timeout_s=sc.emulator["start_timeout_s"], role="agent")
    clocks: "queue.Queue[dict | None]" = queue.Queue()
    cond = threading.Condition()
    got = {j: 0 for j in nbrs}              # highest event seq received from j
    world = threading.Event()
    lost = threading.Event()

    def on_clock(key, payload):
        clocks.put(msgpack.unpackb(payload))

    need: dict = {}                          # j -> seq the agent waits for (empty: not waiting)

    def on_event(key, payload):
        parsed = keys.parse(key, sc.n)
        if parsed is None or parsed[0] != "event":
            return
        j = parsed[1]
        m = msgpack.unpackb(payload)
        with cond:
            if m["seq"] > got.get(j, 0):
                got[j] = m["seq"]
            if need and all(got[x] >= s for x, s in need.items()):
                cond.notify_all()            # as the agent: wake once, when the last awaited event is in

    def on_world(key, alive):
        if alive:
            world.set()
        elif world.is_set():
            lost.set()
            clocks.put(None)

    handles = [t.subscribe(keys.CLOCK, on_clock)]
    handles += [t.subscribe(keys.event(j), on_event) for j in nbrs]
    handles.append(t.watch_liveliness(keys.ALIVE_WORLD, on_world, history=True))
    handles.append(t.liveliness_token(keys.alive(i)))
    k_sense, k_event, k_ready, k_cmd = keys.sense(i), keys.event(i), keys.ready(i), keys.cmd(i)
    asked = None          # (tick, replies) of the sense query sent with the last cmd
    seq = 0
    zero = [0.0] * dim
    tel = dummy_telemetry(sc)
    code = 0
    try:
        if not world.wait(sc.emulator["start_timeout_s"]):
            return 3
        last_k = -1
        while True:
            m = clocks.get()
            while m is not None:                 # only the newest clock matters (as the agent does)
                try:
                    m = clocks.get_nowait()
                except queue.Empty:
                    break
            if m is None or m["end"]:
                break
            k = m["k"]
            if m["phase"] == 1:
                if asked is None or asked[0] != k:
                    asked = (k, t.get_async(k_sense, encode("sense_q", i=i, k=k, nbrs=nbrs), timeout_s=timeout))
                for reply in asked[1].result():
                    msgpack.unpackb(reply)
                asked = None
                fired = rounds.fires_at(fires, i, k, every)
                if fired:
                    seq += 1
                    t.put(k_event, encode("event", i=i, seq=seq, k=k))
                t.put(k_ready, encode("ready", i=i, k=k, triggered=fired, seq=seq))
                last_k = k
            elif m["phase"] == 2 and k == last_k:
                seqs = m["seqs"]
                deadline = time.monotonic() + timeout
                with cond:
                    need.update((j, seqs[j]) for j in nbrs if seqs[j] > got[j])
                    while any(seqs[j] > got[j] for j in nbrs) and not lost.is_set():
                        left = deadline - time.monotonic()
                        if left <= 0:
                            break
                        cond.wait(min(left, 0.05))
                    need.clear()
                t.put(k_cmd, encode("cmd", i=i, k=k, u=[0.01 * (d + 1) for d in range(dim)], cmd=[0.1, -0.2],
                                    tel=tel, period_s=0.0, seq=seq))
                asked = (k + 1, t.get_async(k_sense, encode("sense_q", i=i, k=k + 1, nbrs=nbrs, ahead=True),
                                            timeout_s=2 * timeout + 1.0))
    except KeyboardInterrupt:
        code = 130
    finally:
        for h in reversed(handles):
            h.close()
        t.close()
    return code


def host_main(scenario: str, sets: list[str], *, run: str, connect: str, every: int,
              pattern: str | None = None) -> int:
    """Fork one process per agent, as `agents.host.agent_host_main` does (zenoh not imported)."""
    from agents.host import fork_and_wait
    import msgpack  # noqa: F401
    import swarm.protocol  # noqa: F401
    import swarm.transport.zenoh_backend  # noqa: F401  (zenoh itself only after the fork)
    shapes = rounds.shapes(scenario, sets)     # loaded once, inherited by the children (as the emulator's host does)
    fires = rounds.fires_of(rounds.read_pattern(pattern), shapes[0].n, every)
    if os.environ.get("SWARM_FLOOR_GC_FREEZE") == "1":   # experiment knob: keep the heap shared after fork
        import gc
        gc.collect()
        gc.freeze()
    fork_and_wait(range(shapes[0].n), lambda i: agent_main(scenario, sets, i=i, run=run, connect=connect, every=every,
                                                    shapes=shapes, fires=fires[i]),
                  label="floor agent")
    return 0


# --------------------------------------------------------------------------- launcher


def _env_for(runtime: str | None, extra_env: dict[str, str] | None, role: str = "agent") -> dict[str, str]:
    """The launcher's child environment (:func:`swarm.app.supervisor.child_env`) for
    ``runtime`` and ``role`` ("router" for the world, "agent" for the host), so
    the floor's processes get exactly what the emulator's get."""
    from swarm.app.supervisor import child_env
    saved = os.environ.get("SWARM_ZENOH_RUNTIME")
    try:
        if runtime is not None:
            os.environ["SWARM_ZENOH_RUNTIME"] = runtime
        env = child_env(role)
        if runtime == "default":
            env.pop("ZENOH_RUNTIME", None)
        env.update(extra_env or {})
    finally:
        if saved is None:
            os.environ.pop("SWARM_ZENOH_RUNTIME", None)
        else:
            os.environ["SWARM_ZENOH_RUNTIME"] = saved
    return env


def run_floor(scenario: str, sets: list[str] = (), *, ticks: int, every: int = EVERY_DEFAULT,
              fires: "list[list[int]] | None" = None,
              runtime: str | None = None, pss: bool = True, timeout_s: float | None = None,
              extra_env: dict[str, str] | None = None) -> dict:
    """Launch the floor world and agent host (:func:`swarm.app.rounds.launch`), return the result.

    ``runtime``: ``"default"`` or ``"compact"`` (``SWARM_ZENOH_RUNTIME`` for
    the children), None to inherit this process's setting; ``"compact-agents"``
    (an experiment): compact for the agents only, default for the world.  Every process is
    stopped on return, error or Ctrl-C; the result lists ``pids`` and
    ``left_alive`` (must be empty).  ``extra_env``: more environment for both
    processes (experiments: ``MALLOC_ARENA_MAX``, ``SWARM_FLOOR_DIRECT=1``,
    ``SWARM_FLOOR_GC_FREEZE=1``).  ``fires``: the ticks at which each agent
    puts an event (e.g. the reference simulator's trigger pattern of the same
    scenario, which the lockstep emulator reproduces exactly); None: every
    ``every``-th tick.
    """
    from swarm.transport.zenoh_backend import free_tcp_endpoint
    if runtime == "compact-agents":        # experiment: the router (world) keeps the default runtime
        env, host_env = _env_for("default", extra_env, "router"), _env_for("compact", extra_env, "agent")
    else:
        env, host_env = _env_for(runtime, extra_env, "router"), _env_for(runtime, extra_env, "agent")
    endpoint = free_tcp_endpoint("127.0.0.1")
    common = rounds.common_args(scenario, list(sets), "--run", rounds.run_id("floor"), "--every", str(every))
    py = [sys.executable, "-m", "swarm.app.floor"]

    def procs(tmp, out, pattern):
        return [("world", py + ["world"] + common + ["--listen", endpoint, "--ticks", str(ticks), "--out", str(out)],
                 env),
                ("agents", py + ["host"] + common + ["--connect", endpoint] + pattern, host_env)]
    res = rounds.launch("floor", scenario, sets, procs, ticks=ticks, fires=fires, every=every, pss=pss,
                        timeout_s=timeout_s)
    res["runtime"] = runtime or env.get("SWARM_ZENOH_RUNTIME", "default")
    return res


# --------------------------------------------------------------------------- CLI


def _world_args(p) -> None:
    p.add_argument("--every", type=int, default=EVERY_DEFAULT)
    p.add_argument("--run", required=True)
    p.add_argument("--listen", required=True)
    p.add_argument("--ticks", type=int, required=True)
    p.add_argument("--out", required=True)


def _host_args(p) -> None:
    p.add_argument("--every", type=int, default=EVERY_DEFAULT)
    p.add_argument("--run", required=True)
    p.add_argument("--connect", required=True)
    p.add_argument("--pattern", default=None, help="JSON {\"fires\": [[tick, ...] per agent]}")


def _run_args(p) -> None:
    p.add_argument("--runtime", choices=["default", "compact", "compact-agents"], default=None)
    p.add_argument("--env", action="append", default=[], metavar="KEY=VALUE",
                   help="extra environment for the floor processes (experiments)")


def main(argv: list[str] | None = None) -> int:
    return rounds.cli(argv, prog="python -m swarm.app.floor", doc=__doc__, run=run_floor, roles={
        "world": (_world_args, lambda a: world_main(a.scenario, a.sets, run=a.run, listen=a.listen, ticks=a.ticks,
                                                    out=a.out, every=a.every)),
        "host": (_host_args, lambda a: host_main(a.scenario, a.sets, run=a.run, connect=a.connect, every=a.every,
                                                 pattern=a.pattern))},
        run_add=_run_args, run_kw=lambda a: {"runtime": a.runtime,
                                             "extra_env": dict(e.split("=", 1) for e in a.env)})


if __name__ == "__main__":
    sys.exit(main())
