"""Client CPU and wall time per Zenoh query: ``Session.get`` against a declared querier.

A router process answers a queryable (a 120-byte reply, as a sense reply);
this process, a client over loopback TCP, sends ``--queries`` queries of 40
bytes each way in turn, alternating the two ways ``--pairs`` times, and
prints the CPU of this process (``time.process_time``) and the wall time per
query.  ``ZenohTransport.get`` uses the querier (bench/README.md, "Measured
choices in the code")::

    .venv/bin/python bench/query_cost.py
    .venv/bin/python bench/query_cost.py --pairs 3 --queries 5000
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import statistics
import sys
import time


def _config(mode: str, **entries):
    import zenoh
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("scouting/multicast/enabled", "false")
    for path, value in entries.items():
        c.insert_json5(path, json.dumps(value))
    return c


def _router(endpoint: str) -> None:
    import zenoh
    s = zenoh.open(_config("router", **{"listen/endpoints": [endpoint]}))

    def on_query(q):
        q.reply(q.key_expr, b"x" * 120)
        q.drop()
    s.declare_queryable("bench/sense/0", zenoh.handlers.Callback(on_query, indirect=False))
    signal.pause()


def _run(session, querier, n: int) -> tuple[float, float]:
    import zenoh
    payload = b"q" * 40
    c0, t0 = time.process_time(), time.perf_counter()
    for _ in range(n):
        if querier is None:
            replies = session.get("bench/sense/0", payload=payload, target=zenoh.QueryTarget.ALL,
                                  consolidation=zenoh.ConsolidationMode.NONE,
                                  congestion_control=zenoh.CongestionControl.BLOCK, timeout=5.0)
        else:
            replies = querier.get(payload=payload)
        if len(list(replies)) != 1:
            raise RuntimeError("expected one reply")
    return (time.process_time() - c0) / n * 1e6, (time.perf_counter() - t0) / n * 1e6


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--queries", type=int, default=5000)
    ap.add_argument("--pairs", type=int, default=3)
    args = ap.parse_args(argv)
    if args.queries < 1 or args.pairs < 1:
        ap.error("--queries and --pairs must be >= 1")
    import zenoh
    from swarm.transport.zenoh_backend import free_tcp_endpoint
    endpoint = free_tcp_endpoint()
    pid = os.fork()
    if pid == 0:                                   # (no session is open before the fork)
        try:
            _router(endpoint)
        finally:
            os._exit(0)
    try:
        time.sleep(1.0)
        s = zenoh.open(_config("client", **{"connect/endpoints": [endpoint]}))
        time.sleep(0.5)
        querier = s.declare_querier("bench/sense/0", target=zenoh.QueryTarget.ALL,
                                    consolidation=zenoh.ConsolidationMode.NONE,
                                    congestion_control=zenoh.CongestionControl.BLOCK, timeout=5.0)
        _run(s, querier, 200)                      # (warm both paths)
        _run(s, None, 200)
        res: dict[str, list[tuple[float, float]]] = {"Session.get": [], "querier": []}
        for i in range(args.pairs):
            order = ("Session.get", "querier") if i % 2 == 0 else ("querier", "Session.get")
            for way in order:
                res[way].append(_run(s, querier if way == "querier" else None, args.queries))
        for way, runs in res.items():
            cpu = [c for c, _ in runs]
            wall = [w for _, w in runs]
            print(f"{way:12s} client CPU {statistics.median(cpu):6.1f} µs/query "
                  f"({', '.join(f'{c:.0f}' for c in cpu)}), wall {statistics.median(wall):6.1f} µs")
        s.close()
    finally:
        os.kill(pid, signal.SIGTERM)
        os.waitpid(pid, 0)
    return 0


if __name__ == "__main__":
    sys.exit(main())
