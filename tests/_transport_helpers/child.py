"""A scripted Zenoh client (or router) process for ``tests/test_transport_zenoh.py``.

Client behaviour (run ``R``, name ``N``), all declared before the token:

* ``ping/N`` and ``ping/all`` -> put the payload on ``pong/N``;
* ``relay/N`` -> put ``N`` on ``ping/<payload>`` (a client-to-client hop);
* ``stop/N`` -> close the transport from inside the callback;
* queryables ``q/N`` and ``q/all`` -> reply ``b"N:" + payload``;
* liveliness token ``alive/N``.

It then prints one JSON line (``{"ready": true, "pid": ..., "threads": ...}``)
and waits for stdin to close, then closes the transport (unless
``--no-close``) and exits 0.  SIGTERM closes the transport from the signal
handler and exits 0.  With ``--mode router`` it only listens.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import sys
import threading
import time


def _threads() -> int:
    """OS threads of this process."""
    return len(os.listdir("/proc/self/task"))


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--endpoint", required=True)
    ap.add_argument("--run", required=True)
    ap.add_argument("--name", default="c")
    ap.add_argument("--mode", default="client", choices=["client", "router"])
    ap.add_argument("--no-close", action="store_true")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING, stream=sys.stderr)

    from swarm.transport.zenoh_backend import ZenohTransport

    if args.mode == "router":
        t = ZenohTransport(args.run, mode="router", listen=[args.endpoint])
    else:
        t = ZenohTransport(args.run, mode="client", connect=[args.endpoint],
                           open_timeout_s=10)
    name = args.name
    closed_in_cb = threading.Event()

    def on_term(signum: int, frame: object) -> None:
        t.close()
        raise SystemExit(0)

    signal.signal(signal.SIGTERM, on_term)

    if args.mode == "client":
        def echo(key: str, payload: bytes) -> None:
            t.put(f"pong/{name}", payload)

        def relay(key: str, payload: bytes) -> None:
            t.put(f"ping/{payload.decode()}", name.encode())

        def stop(key: str, payload: bytes) -> None:
            t0 = time.monotonic()
            t.close()
            print(json.dumps({"closed_in_callback": True,
                              "close_s": time.monotonic() - t0}), flush=True)
            closed_in_cb.set()

        t.subscribe(f"ping/{name}", echo)
        t.subscribe("ping/all", echo)
        t.subscribe(f"relay/{name}", relay)
        t.subscribe(f"stop/{name}", stop)
        for key in (f"q/{name}", "q/all"):
            t.queryable(key, lambda key, payload: name.encode() + b":" + payload)
        t.liveliness_token(f"alive/{name}")  # last: routes exist once it is seen
    print(json.dumps({"ready": True, "pid": os.getpid(), "threads": _threads()}), flush=True)
    sys.stdin.read()
    if not args.no_close:
        t.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
