"""Where a lockstep tick's wall time goes, per hop, in a real multi-process run.

Runs a command (``swarm run …`` or ``python -m swarm.app.floor run …``) with a
``sitecustomize`` (on a temporary ``PYTHONPATH``) that stamps, in every process
that opens a :class:`~swarm.transport.zenoh_backend.ZenohTransport`, each
``put`` (by key kind), each query's reply read (start, end), and each user callback
(start, end, by key kind) with ``time.perf_counter()`` — CLOCK_MONOTONIC, one
clock for all processes of a machine — and writes them when the transport
closes.  The emulator and the floor share that transport, so the same hops
are stamped in both, and the script lines them up tick by tick:

==============  ==============================================================
``wake1``       world's clock-1 put → the agent starts reading its sense reply
                (clock delivery, the agent's main thread waking)
``sense``       reading the reply of the query sent with the last cmd (or of a ``get``)
``compute1``    the reply read → the agent's ``ready`` put (parse, trigger, event)
``ready_in``    ``ready`` put → the world's ``ready`` callback ends
``gap1``        the last ``ready`` callback → the world's clock-2 put
``wake2``       clock-2 put → the agent's ``cmd`` put (events, control, cmd)
``cmd_in``      ``cmd`` put → the world's ``cmd`` callback ends
``world``       the last ``cmd`` callback → the next clock-1 put (the step)
``tick``        clock-1 put → the next clock-1 put
==============  ==============================================================

Per-agent hops are pooled over agents; the median and 90th percentile are
printed in ms, and ``--json`` writes them.  Two commands are run alternately
``--repeat`` times when a second one is given after ``--vs``, and the table
shows both side by side::

    python bench/tick_trace.py -- swarm run paper-complete --set ticks=600 --no-recording
    python bench/tick_trace.py --repeat 2 -- swarm run paper-complete --set ticks=600 --no-recording \\
        --vs python -m swarm.app.floor run paper-complete --ticks 600

The stamps cost ≈ 1 µs each (a list append); a tick has ≈ 10 per agent.
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

SITECUSTOMIZE = r'''
import os
_DIR = os.environ.get("SWARM_TICK_TRACE")
if _DIR:
    import time
    from swarm.transport import zenoh_backend as _Z
    _pc = time.perf_counter
    _T = _Z.ZenohTransport

    def _kind(key):
        return key.split("/", 1)[0]

    _init = _T.__init__
    def __init__(self, *a, **k):
        self._trace = []
        _init(self, *a, **k)
    _T.__init__ = __init__

    _put = _T.put
    def put(self, key, payload):
        self._trace.append((_pc(), "put", _kind(key)))
        return _put(self, key, payload)
    _T.put = put

    class _Traced:                       # a query's replies, stamped as they are read
        def __init__(self, pending, tr, kind):
            self._p, self._tr, self._kind = pending, tr, kind

        def result(self):
            self._tr.append((_pc(), "get0", self._kind))
            try:
                return self._p.result()
            finally:
                self._tr.append((_pc(), "get1", self._kind))

    _get_async = _T.get_async
    def get_async(self, key, payload=b"", timeout_s=1.0):
        return _Traced(_get_async(self, key, payload, timeout_s), self._trace, _kind(key))
    _T.get_async = get_async                 # (get reads a get_async's result)

    def _wrap(self, fn):
        tr = self._trace
        def cb(key, payload):
            kind = _kind(key)
            tr.append((_pc(), "cb0", kind))
            try:
                return fn(key, payload)
            finally:
                tr.append((_pc(), "cb1", kind))
        return cb

    _sub = _T.subscribe
    _T.subscribe = lambda self, key_expr, callback, **kw: _sub(self, key_expr, _wrap(self, callback), **kw)
    _qbl = _T.queryable
    _T.queryable = lambda self, key_expr, handler: _qbl(self, key_expr, _wrap(self, handler))

    _close = _T.close
    def close(self, *a, **k):
        try:
            return _close(self, *a, **k)
        finally:
            tr = getattr(self, "_trace", None)
            if tr:
                import json
                path = os.path.join(_DIR, f"{os.getpid()}-{id(self)}.json")
                with open(path, "w") as fh:
                    json.dump(tr, fh)
                self._trace = []
    _T.close = close
'''

HOPS = ("wake1", "sense", "compute1", "ready_in", "gap1", "wake2", "cmd_in", "world", "tick")


def _events(rows, what, kind):
    return np.array([t for t, w, k in rows if w == what and k == kind])


def analyse(trace_dir: str) -> dict[str, list[float]]:
    """Hop durations [ms] from one run's stamp files (see the module docstring)."""
    files = sorted(glob.glob(os.path.join(trace_dir, "*.json")))
    if not files:
        raise SystemExit(f"tick_trace: no stamps in {trace_dir} (did the command open a ZenohTransport?)")
    stamps = {}
    for f in files:
        with open(f) as fh:
            stamps[f] = json.load(fh)
    # The world is the session with the most clock puts (the launcher's own session puts none).
    wfile = max(files, key=lambda f: len(_events(stamps[f], "put", "clock")))
    wrows = stamps[wfile]
    agents = [f for f in files if f != wfile]
    clocks = _events(wrows, "put", "clock")
    # Clock puts alternate phase 1, phase 2 (the final one, the end, is unpaired).
    c1, c2 = clocks[0:-1:2], clocks[1:-1:2]
    n = min(len(c1), len(c2))
    c1, c2 = c1[:n], c2[:n]
    ready_cb = _events(wrows, "cb1", "ready")
    cmd_cb = _events(wrows, "cb1", "cmd")
    out: dict[str, list[float]] = {h: [] for h in HOPS}

    def after(ts, t0, t1):
        sel = ts[(ts >= t0) & (ts < t1)]
        return sel

    for k in range(n - 1):
        r = after(ready_cb, c1[k], c2[k])
        m = after(cmd_cb, c2[k], c1[k + 1])
        if len(r):
            out["gap1"].append(c2[k] - r.max())
        if len(m):
            out["world"].append(c1[k + 1] - m.max())
        out["tick"].append(c1[k + 1] - c1[k])
    for f in agents:
        rows = stamps[f]
        g0, g1 = _events(rows, "get0", "sense"), _events(rows, "get1", "sense")
        ready, cmd = _events(rows, "put", "ready"), _events(rows, "put", "cmd")
        if not len(g0):
            continue                    # not an agent of this run (e.g. an injector)
        for k in range(n - 1):
            a = after(g0, c1[k], c2[k])
            b = after(g1, c1[k], c2[k])
            rd = after(ready, c1[k], c2[k])
            cm = after(cmd, c2[k], c1[k + 1])
            if len(a) and len(b) and len(rd):
                out["wake1"].append(a[0] - c1[k])
                out["sense"].append(b[0] - a[0])
                out["compute1"].append(rd[0] - b[0])
                rin = after(ready_cb, rd[0], c2[k] + 1e-9)
                if len(rin):
                    out["ready_in"].append(rin[0] - rd[0])
            if len(cm):
                out["wake2"].append(cm[0] - c2[k])
                cin = after(cmd_cb, cm[0], c1[k + 1] + 1e-9)
                if len(cin):
                    out["cmd_in"].append(cin[0] - cm[0])
    return {h: [x * 1e3 for x in v] for h, v in out.items()}


def run_traced(cmd: list[str], site_dir: str) -> dict[str, list[float]]:
    trace_dir = tempfile.mkdtemp(prefix="swarm-tick-trace-")
    try:
        env = dict(os.environ, SWARM_TICK_TRACE=trace_dir,
                   PYTHONPATH=os.pathsep.join([site_dir] + [p for p in [os.environ.get("PYTHONPATH")] if p]))
        proc = subprocess.run(cmd, env=env, stdout=subprocess.DEVNULL)
        if proc.returncode != 0:
            raise SystemExit(f"tick_trace: {' '.join(cmd)} exited {proc.returncode}")
        hops = analyse(trace_dir)
        if not hops["tick"]:
            raise SystemExit(f"tick_trace: no lockstep ticks stamped for {' '.join(cmd)} "
                             "(no world session closed with clock puts?)")
        return hops
    finally:
        shutil.rmtree(trace_dir, ignore_errors=True)


def summary(hops: dict[str, list[float]]) -> dict[str, dict[str, float]]:
    return {h: {"p50": float(np.percentile(v, 50)), "p90": float(np.percentile(v, 90)), "n": len(v)}
            for h, v in hops.items() if v}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if "--" not in argv:
        raise SystemExit("usage: tick_trace.py [--repeat R] [--json FILE] -- CMD ... [--vs CMD ...]")
    cut = argv.index("--")
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeat", type=int, default=1, help="alternating runs of each command")
    ap.add_argument("--json", help="write the per-hop medians and 90th percentiles here")
    args = ap.parse_args(argv[:cut])
    if args.repeat < 1:
        raise SystemExit("--repeat must be at least 1")
    rest = argv[cut + 1:]
    cmds = [rest]
    if "--vs" in rest:
        v = rest.index("--vs")
        cmds = [rest[:v], rest[v + 1:]]
    if any(not c for c in cmds):
        raise SystemExit("tick_trace: empty command")
    site_dir = tempfile.mkdtemp(prefix="swarm-tick-trace-site-")
    try:
        Path(site_dir, "sitecustomize.py").write_text(SITECUSTOMIZE)
        pooled: list[dict[str, list[float]]] = [{h: [] for h in HOPS} for _ in cmds]
        for _ in range(args.repeat):
            for c, cmd in enumerate(cmds):
                for h, v in run_traced(cmd, site_dir).items():
                    pooled[c][h].extend(v)
    finally:
        shutil.rmtree(site_dir, ignore_errors=True)
    sums = [summary(p) for p in pooled]
    names = ["A", "B"][:len(cmds)]
    for nm, cmd in zip(names, cmds):
        print(f"{nm}: {' '.join(cmd)}")
    head = "".join(f"  {nm} p50   {nm} p90" for nm in names)
    print(f"{'hop':10s}{head}   [ms]" + ("   A−B p50" if len(cmds) == 2 else ""))
    for h in HOPS:
        cells = "".join(f"{s[h]['p50']:7.3f} {s[h]['p90']:7.3f}" if h in s else f"{'—':>7s} {'—':>7s}"
                        for s in sums)
        diff = (f"   {sums[0][h]['p50'] - sums[1][h]['p50']:+7.3f}"
                if len(cmds) == 2 and h in sums[0] and h in sums[1] else "")
        print(f"{h:10s}  {cells}{diff}")
    if args.json:
        Path(args.json).write_text(json.dumps({"commands": cmds, "hops": sums}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
