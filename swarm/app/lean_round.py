"""The lean zenoh-python round: the floor a lockstep tick could reach over Zenoh from Python.

The emulator's two-phase round (docs/architecture.md, "Wire protocol") with the
fewest hand-offs zenoh-python allows, and no control work:

* **one Zenoh session per process**; the world's session is the router
  (``listen``), every agent a client of it, configured as the emulator's
  (:func:`swarm.transport.zenoh_backend.build_config_entries`; agents on the
  compact ``ZENOH_RUNTIME`` as ``SWARM_ZENOH_RUNTIME`` says, the router never);
* **the world** opens tick k, answers the sense queries held for it, puts
  ``clock`` phase 1, waits for every ``ready/<i>``, puts ``clock`` phase 2
  (with every agent's latest event seq), waits for every ``cmd/<i>``.  It
  counts readies and cmds in plain callbacks that only increment and signal
  (run on Zenoh's receive threads, ``indirect=False``); its ``sense/<i>``
  queryable answers a ``sense`` reply of the real size in the same kind of
  callback, or holds a query asked ahead for the next tick until it opens;
* **agent i**'s main thread pulls its clock and its neighbours' events from
  ``zenoh.handlers.FifoChannel`` subscribers (no extra Python thread, no
  dispatcher, no condition variable): on phase 1 it reads the reply of the
  ``sense/<i>`` query it sent ahead (waiting for every reply, as the emulator
  does), puts ``event/<i>`` when it triggers and ``ready/<i>``; on phase 2 it
  receives the events the clock announces from its neighbours, puts
  ``cmd/<i>`` and sends the next tick's query (``ahead``);
* the emulator's keys under ``swarm/<run>/`` and payloads of its sizes
  (:mod:`swarm.app.rounds`); events at the reference simulator's trigger ticks
  (``swarm bench``) or every ``every``-th tick;
* the emulator's process layout: one world process, and one host that forks
  the agents (:func:`agents.host.fork_and_wait`), each child opening its own
  session after the fork.

Not sent: the world's ``state`` stream (nobody follows it here) and the
agents' end-of-run ``stats``; liveliness tokens are declared (the world waits
for all agents before tick 0) but nobody watches the world's.

Each process counts its link messages and wake-ups over its tick loop
(:mod:`swarm.app.rounds`).  Usage (normally through ``swarm bench``)::

    .venv/bin/python -m swarm.app.lean_round run paper-complete --ticks 300 [--reference-pattern]
"""

from __future__ import annotations

import json
import signal
import sys
import threading
import time
from pathlib import Path

from swarm.app import rounds
from swarm.app.rounds import EVERY_DEFAULT
#: capacity of an agent's FIFO channels (a clock is consumed before the next is sent; events within a tick)
CLOCK_FIFO = 16
EVENT_FIFO = 256


def _session(mode: str, *, connect=(), listen=(), open_timeout_s: float = 30.0):
    """One Zenoh session with the emulator's configuration."""
    import zenoh
    from swarm.transport.zenoh_backend import build_config_entries
    config = zenoh.Config()
    for path, value in build_config_entries(mode, list(connect), list(listen), open_timeout_s=open_timeout_s):
        config.insert_json5(path, json.dumps(value))
    return zenoh.open(config)


def _encoding(key: str, reply: bool = False):
    """The Zenoh encoding the emulator tags ``key``'s payloads (or its replies) with
    (:func:`swarm.protocol.keys.encoding`), built once per publisher or queryable."""
    import zenoh
    from swarm.protocol import keys
    media, schema, reply_schema = keys.encoding(key)
    return zenoh.Encoding(media).with_schema(reply_schema if reply else schema)


# --------------------------------------------------------------------------- world


def world_main(scenario: str, sets: list[str], *, run: str, listen: str, ticks: int, out: str) -> int:
    import msgpack
    import zenoh
    from swarm.protocol import keys
    from swarm.transport.memory import run_prefix
    sc, nbrs, _ = rounds.shapes(scenario, sets)
    n = sc.n
    timeout = sc.emulator["phase_timeout_s"]
    tpl = rounds.templates(sc, nbrs)
    clock_m, sense_m = tpl["clock"], tpl["sense"]
    packb, unpackb = msgpack.packb, msgpack.unpackb
    pre = run_prefix(run)
    rounds.raise_on_sigterm()
    session = _session("router", listen=[listen], open_timeout_s=sc.emulator["start_timeout_s"])
    lock = threading.Lock()
    seqs = [0] * n
    box = {"k": 0, "ready": 0, "cmds": 0, "alive": 0, "need": n}
    ready_ev, cmd_ev, alive_ev = threading.Event(), threading.Event(), threading.Event()
    plen = len(pre)
    sense_enc = _encoding(keys.SENSE_ANY, reply=True)

    def sender(key) -> int:
        return int(str(key)[plen:].rsplit("/", 1)[1])

    asked: dict = {}      # agent -> its query for the next tick (sent with its cmd)

    def answer(query, i: int, k: int) -> None:
        m = sense_m[i]
        m["k"] = k
        query.reply(query.key_expr, packb(m), encoding=sense_enc)
        query.drop()

    def on_sense(query):
        i = sender(query.key_expr)
        q = unpackb(query.payload.to_bytes())
        with lock:
            k = box["k"]
            if q.get("ahead") and q["k"] == k + 1:
                asked[i] = query          # answered as tick k + 1 opens
                return
        answer(query, i, k)

    def on_ready(sample):
        m = unpackb(sample.payload.to_bytes())
        with lock:
            if m["seq"] > seqs[m["i"]]:
                seqs[m["i"]] = m["seq"]
            if m["k"] == box["k"]:
                box["ready"] += 1
                if box["ready"] >= box["need"]:
                    ready_ev.set()

    def on_cmd(sample):
        m = unpackb(sample.payload.to_bytes())
        with lock:
            if m["k"] == box["k"]:
                box["cmds"] += 1
                if box["cmds"] >= box["need"]:
                    cmd_ev.set()

    def on_alive(sample):
        with lock:
            box["alive"] += 1 if sample.kind == zenoh.SampleKind.PUT else -1
            if box["alive"] >= n:
                alive_ev.set()

    def cb(f):
        return zenoh.handlers.Callback(f, indirect=False)

    ents = [session.declare_queryable(pre + keys.SENSE_ANY, cb(on_sense)),
            session.declare_subscriber(pre + keys.READY_ANY, cb(on_ready)),
            session.declare_subscriber(pre + keys.CMD_ANY, cb(on_cmd)),
            session.liveliness().declare_subscriber(pre + keys.ALIVE_ANY, cb(on_alive), history=True)]
    clock_pub = session.declare_publisher(pre + keys.CLOCK, encoding=_encoding(keys.CLOCK),
                                          congestion_control=zenoh.CongestionControl.BLOCK)

    def clock(k: int, phase: int, end: bool = False):
        clock_m.update(k=k, t=k * sc.dt, phase=phase, end=end)
        with lock:
            clock_m["seqs"] = list(seqs)
        clock_pub.put(packb(clock_m))

    def one_tick(k: int) -> bool:
        with lock:
            box.update(k=k, ready=0, cmds=0)
            ready_ev.clear()
            cmd_ev.clear()
            due = list(asked.items())
            asked.clear()
        while due:
            i, query = due.pop()
            answer(query, i, k)
        query = None              # (a query is finalised when its last reference goes)
        clock(k, 1)
        ok = ready_ev.wait(timeout)
        clock(k, 2)
        return cmd_ev.wait(timeout) and ok

    result = rounds.new_result(n)
    code = 0
    try:
        t0 = time.monotonic()
        if not alive_ev.wait(sc.emulator["start_timeout_s"]):
            print(f"lean world: only {box['alive']} of {n} agents alive", file=sys.stderr)
            return 3
        result["startup_s"] = time.monotonic() - t0
        rounds.tick_loop(result, ticks, one_tick, label="lean world")
    except KeyboardInterrupt:
        code = 130
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        try:
            with lock:
                due = list(asked.values())
                asked.clear()
            for query in due:
                query.drop()
            clock(box["k"], 0, end=True)
            deadline = time.monotonic() + 3.0   # let the agents hear the end and report before the router goes
            while box["alive"] > 0 and time.monotonic() < deadline:
                time.sleep(0.01)
        except Exception:
            pass
        Path(out).write_text(json.dumps(result) + "\n")
        for e in reversed(ents):
            try:
                e.undeclare()
            except Exception:
                pass
        session.close()
    return code


# --------------------------------------------------------------------------- agents


def agent_main(i: int, *, sc, nbrs_all: list[list[int]], run: str, connect: str, fires, every: int,
               report_dir: str) -> int:
    """One lean agent: its main thread does everything (forked from :func:`host_main`)."""
    import msgpack
    import zenoh
    from swarm.protocol import keys
    from swarm.transport.memory import run_prefix
    nbrs = nbrs_all[i]
    tpl = rounds.templates(sc, nbrs_all, i)
    q_m, ev_m, ready_m, cmd_m = tpl["sense_q"], tpl["event"], tpl["ready"], tpl["cmd"]
    packb, unpackb = msgpack.packb, msgpack.unpackb
    pre = run_prefix(run)
    session = _session("client", connect=[connect], open_timeout_s=sc.emulator["start_timeout_s"])
    Fifo = zenoh.handlers.FifoChannel
    clock_sub = session.declare_subscriber(pre + keys.CLOCK, Fifo(CLOCK_FIFO))
    ev_subs = {j: session.declare_subscriber(pre + keys.event(j), Fifo(EVENT_FIFO)) for j in nbrs}
    block = zenoh.CongestionControl.BLOCK
    pub_event, pub_ready, pub_cmd = (session.declare_publisher(pre + k, encoding=_encoding(k), congestion_control=block)
                                     for k in (keys.event(i), keys.ready(i), keys.cmd(i)))
    k_sense, sense_q_enc = pre + keys.sense(i), _encoding(keys.sense(i))
    # A declared publisher sends only once it knows of a subscriber (docs/zenoh.md): wait for the world's.
    deadline = time.monotonic() + sc.emulator["start_timeout_s"]
    while not (pub_ready.matching_status.matching and pub_cmd.matching_status.matching):
        if time.monotonic() > deadline:
            return 3
        time.sleep(0.002)
    token = session.liveliness().declare_token(pre + keys.alive(i))
    got = {j: 0 for j in nbrs}
    seq = sent = recv = events = ticks = 0
    ahead_m = dict(q_m, ahead=True)
    asked = None                  # (tick, replies) of the sense query sent with the last cmd
    ask_timeout_s = 2 * sc.emulator["phase_timeout_s"] + 1.0
    before = None
    last_k = -1
    try:
        while True:
            m = unpackb(clock_sub.recv().payload.to_bytes())
            if before is None:
                before = rounds.wakeups()
            if m["end"]:
                break
            recv += 1
            k = m["k"]
            if m["phase"] == 1:
                if asked is None or asked[0] != k:
                    q_m["k"] = k
                    asked = (k, session.get(k_sense, payload=packb(q_m), encoding=sense_q_enc))
                sent += 1                 # (a query counts once its reply is taken: the last one sent ahead is not)
                for reply in asked[1]:
                    if reply.ok is not None:
                        unpackb(reply.ok.payload.to_bytes())
                        recv += 1
                asked = None
                fired = rounds.fires_at(fires, i, k, every)
                if fired:
                    seq += 1
                    ev_m.update(seq=seq, k=k)
                    pub_event.put(packb(ev_m))
                    sent += 1
                    events += 1
                ready_m.update(k=k, triggered=fired, seq=seq)
                pub_ready.put(packb(ready_m))
                sent += 1
                last_k = k
            elif m["phase"] == 2 and k == last_k:
                seqs = m["seqs"]
                for j in nbrs:
                    sub = ev_subs[j]
                    while got[j] < seqs[j]:
                        e = unpackb(sub.recv().payload.to_bytes())
                        recv += 1
                        if e["seq"] > got[j]:
                            got[j] = e["seq"]
                cmd_m["k"] = k
                pub_cmd.put(packb(cmd_m))
                sent += 1
                ticks += 1
                ahead_m["k"] = k + 1      # the next tick's query, answered as the world opens it
                asked = (k + 1, session.get(k_sense, payload=packb(ahead_m), encoding=sense_q_enc,
                                            timeout=ask_timeout_s))
        counts = rounds.since(before) if before is not None else {"voluntary": None, "involuntary": None}
        Path(report_dir, f"agent-{i}.json").write_text(json.dumps(
            {"i": i, "ticks": ticks, "sent": sent, "recv": recv, "events": events, "wakeups": counts}))
    finally:
        token.undeclare()
        session.close()
    return 0


def host_main(scenario: str, sets: list[str], *, run: str, connect: str, every: int, pattern: str | None,
              report_dir: str) -> int:
    """Fork one process per agent (the emulator's layout: :func:`agents.host.fork_and_wait`)."""
    from agents.host import fork_and_wait
    import msgpack  # noqa: F401  (imported once, shared by the children)
    sc, nbrs, _ = rounds.shapes(scenario, sets)
    fires = rounds.fires_of(rounds.read_pattern(pattern), sc.n, every)
    rounds.templates(sc, nbrs, 0)     # warm the protocol's imports
    return fork_and_wait(range(sc.n), lambda i: agent_main(i, sc=sc, nbrs_all=nbrs, run=run, connect=connect,
                                                           fires=fires[i], every=every, report_dir=report_dir),
                         label="lean agent")


# --------------------------------------------------------------------------- launcher


def run_lean(scenario: str, sets: list[str] = (), *, ticks: int, every: int = EVERY_DEFAULT,
             fires: "list[list[int]] | None" = None, pss: bool = True, timeout_s: float | None = None,
             extra_env: dict[str, str] | None = None) -> dict:
    """Launch the lean world and agent host (:func:`swarm.app.rounds.launch`), return the result
    (ticks, wall_s from tick 0, ``ticks_per_s`` if complete, per agent-tick counts, PSS).

    ``fires``: the ticks at which each agent puts an event (None: every ``every``-th tick)."""
    from swarm.app.supervisor import child_env
    from swarm.transport.zenoh_backend import free_tcp_endpoint
    env, host_env = child_env("router"), child_env("agent")
    env.update(extra_env or {})
    host_env.update(extra_env or {})
    endpoint = free_tcp_endpoint("127.0.0.1")
    common = rounds.common_args(scenario, list(sets), "--run", rounds.run_id("lean"))
    py = [sys.executable, "-m", "swarm.app.lean_round"]

    def procs(tmp, out, pattern):
        return [("world", py + ["world"] + common + ["--listen", endpoint, "--ticks", str(ticks), "--out", str(out)],
                 env),
                ("agents", py + ["host"] + common + ["--connect", endpoint, "--every", str(every),
                                                      "--report-dir", str(tmp)] + pattern, host_env)]
    res = rounds.launch("lean", scenario, sets, procs, ticks=ticks, fires=fires, every=every, pss=pss,
                        timeout_s=timeout_s)
    res["runtime"] = "compact agents" if host_env.get("ZENOH_RUNTIME") else "default"
    return res


# --------------------------------------------------------------------------- CLI


def _world_args(p) -> None:
    p.add_argument("--run", required=True)
    p.add_argument("--listen", required=True)
    p.add_argument("--ticks", type=int, required=True)
    p.add_argument("--out", required=True)


def _host_args(p) -> None:
    p.add_argument("--run", required=True)
    p.add_argument("--connect", required=True)
    p.add_argument("--every", type=int, default=EVERY_DEFAULT)
    p.add_argument("--pattern", default=None)
    p.add_argument("--report-dir", required=True)


def main(argv: list[str] | None = None) -> int:
    return rounds.cli(argv, prog="python -m swarm.app.lean_round", doc=__doc__, run=run_lean, roles={
        "world": (_world_args, lambda a: world_main(a.scenario, a.sets, run=a.run, listen=a.listen, ticks=a.ticks,
                                                    out=a.out)),
        "host": (_host_args, lambda a: host_main(a.scenario, a.sets, run=a.run, connect=a.connect, every=a.every,
                                                 pattern=a.pattern, report_dir=a.report_dir))})


if __name__ == "__main__":
    sys.exit(main())
