"""µs per message of the plausibility checks on the undisturbed path, beside the decode.

Drives one agent's and the world's message callbacks in one process (no
transport, no threads) through an undisturbed lockstep run of paper-complete:
per tick, clock phase 1, agent 0's event (a trigger every third tick), its
ready, clock phase 2, its cmd.  For each kind it times, per message:
``decode`` (the codec's shape and range checks), ``check`` (the plausibility
functions the callback calls: :mod:`swarm.protocol.integrity`, the world's
``_plausible``/``_announce``, with their lock) and ``callback`` (the
whole receiving callback, decode included).  Each figure is the median over
``--ticks`` messages, best of ``--repeat`` passes, the timer's own cost
subtracted::

    python bench/validation_cost.py [--ticks 4000] [--repeat 5]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
import warnings

from swarm import scenario
from swarm.protocol import encode, keys
from swarm.protocol.integrity import ClockCheck, seq_follows

_ns = time.perf_counter_ns


def _timer_cost() -> float:
    samples = []
    for _ in range(20000):
        t0 = _ns()
        samples.append(_ns() - t0)
    return statistics.median(samples)


class Pass:
    """One pass: fresh agent and world, ``ticks`` ticks; per (kind, part) the ns of each message."""

    def __init__(self, ticks: int):
        from agents.agent import make_agent
        from swarm.app.floor import dummy_telemetry
        from swarm.transport.memory import MemoryBus
        from world.world import World
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            self.sc = sc = scenario.load("paper-complete", [f"ticks={ticks + 10}"])
        bus = MemoryBus()
        self.tmp = tempfile.TemporaryDirectory()
        # wc: the checks alone are timed on it; wb: the whole callbacks
        self.wc, self.wb = (World(sc, bus.transport("r"), self.tmp.name) for _ in range(2))
        for w in (self.wc, self.wb):
            w.alive[:] = True
        self.agent = make_agent(sc, 1, bus.transport("r"))
        self.tel = dummy_telemetry(sc)
        self.ticks = ticks
        self.times: dict[tuple[str, str], list[int]] = {}

    def _time(self, kind: str, part: str, fn, *args):
        t0 = _ns()
        out = fn(*args)
        self.times.setdefault((kind, part), []).append(_ns() - t0)
        return out

    def run(self) -> None:
        sc, wc, wb, a, n = self.sc, self.wc, self.wb, self.agent, self.sc.n
        dec_a, dec_w, cc = a.dec, wc.dec, ClockCheck(sorted({1, *a.nbrs}), two_phase=True)
        p, r = [0.0] * sc.dim, [[1.0] + [0.0] * (sc.dim - 1) for _ in a.nbrs]
        seq, last = 0, (0, -1)
        k_ev, k_rd, k_cmd = keys.event(0), keys.ready(0), keys.cmd(0)
        for k in range(self.ticks):
            for w in (wc, wb):
                w.k, w._phase = k, 0
            seqs = [seq] + [0] * (n - 1)
            c1 = encode("clock", k=k, t=k * sc.dt, phase=1, seqs=seqs, end=False)
            self._clock(c1, cc, dec_a)
            a.ctl.sense(k, p, r)
            fired = k > 0 and k % 3 == 0
            if fired:
                seq += 1
                ev = encode("event", i=0, seq=seq, k=k)
                m = self._time("event", "decode", dec_a.decode, "event", ev, k_ev, 0)
                self._time("event", "check (agent)", self._agent_event_check, a, m, last)
                self._time("event", "callback (agent)", a._on_event, k_ev, ev)
                self._time("event", "callback (world)", wb._on_event, k_ev, ev)
                wc._on_event(k_ev, ev)
                last = (seq, k)
            rd = encode("ready", i=0, k=k, triggered=fired, seq=seq)
            m = self._time("ready", "decode", dec_w.decode, "ready", rd, k_rd, 0)
            self._time("ready", "check (world)", self._ready_check, wc, m, rd)
            self._time("ready", "callback (world)", wb._on_ready, k_rd, rd)
            seqs = [seq] + [0] * (n - 1)
            c2 = encode("clock", k=k, t=k * sc.dt, phase=2, seqs=seqs, end=False)
            self._clock(c2, cc, dec_a)
            a._note_announced(seqs, k)
            a._apply_events(k)
            for w in (wc, wb):
                w._phase = 2
            cmd = encode("cmd", i=0, k=k, u=[0.0] * sc.dim, cmd=[0.0, 0.0], tel=self.tel, period_s=0.0, seq=seq)
            m = self._time("cmd", "decode", dec_w.decode, "cmd", cmd, k_cmd, 0)
            self._time("cmd", "check (world)", self._cmd_check, wc, m, cmd)
            self._time("cmd", "callback (world)", wb._on_cmd, k_cmd, cmd)
            while not a._clocks.empty():
                a._clocks.get_nowait()
        for f in (wc.findings, wb.findings, a.findings):
            assert not f.entries(), f.entries()        # (the undisturbed path: nothing found)

    def _clock(self, payload, cc, dec):
        m = self._time("clock", "decode", dec.decode, "clock", payload, keys.CLOCK)
        self._time("clock", "check (agent)", cc.check, m, payload)
        cc.confirm(m["k"])
        self._time("clock", "callback (agent)", self.agent._on_clock, keys.CLOCK, payload)
        self.agent._clock_check.confirm(m["k"])

    @staticmethod
    def _agent_event_check(a, m, last):
        """What Agent._on_event checks before it stores an event."""
        cc = a._clock_check
        if m["k"] > cc.tick + 2:
            return False
        with a._cond:
            ann = cc.announced(0)
            return seq_follows(last[0], last[1], m["seq"], m["k"]) and (ann is None or m["seq"] <= ann + 2)

    @staticmethod
    def _ready_check(w, m, payload):
        """What World._on_ready checks (and records for the next one) before it takes a ready."""
        k, s = m["k"], m["seq"]
        with w._lock:
            why = w._plausible(0, k, s, payload, w._last_ready, w._ready_seq, w._last_cmd, w._cmd_seq)
            s0, lk = w._ready_seq[0], w._last_ready[0][0]
            if why is None and k > 0 and lk == k - 1 and m["triggered"] != (s > s0):
                why = "implausible-seq"
            w._last_ready[0] = (k, payload)
            w._ready_seq[0] = s
            if s > s0:
                w._announce(0, s0, s, lk + 1, k)
        assert why is None, why

    @staticmethod
    def _cmd_check(w, m, payload):
        """What World._on_cmd checks (and records) before it takes a cmd."""
        with w._lock:
            why = w._plausible(0, m["k"], m["seq"], payload, w._last_cmd, w._cmd_seq, w._last_ready, w._ready_seq)
            w._last_cmd[0] = (m["k"], payload)
            w._cmd_seq[0] = m["seq"]
        assert why is None, why


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--ticks", type=int, default=4000)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args(argv)
    overhead = _timer_cost()
    best: dict[tuple[str, str], float] = {}
    for _ in range(args.repeat):
        p = Pass(args.ticks)
        p.run()
        for key, ns in p.times.items():
            med = statistics.median(ns) - overhead
            best[key] = min(best.get(key, med), med)
    cols = ["decode", "check (agent)", "check (world)", "callback (agent)", "callback (world)"]
    print(f"µs per message, median of {args.ticks} ticks, best of {args.repeat} (timer {overhead:.0f} ns subtracted)")
    print(f"  {'':6s}" + "".join(f"{c:>20s}" for c in cols))
    for kind in ("clock", "event", "ready", "cmd"):
        print(f"  {kind:6s}" + "".join(f"{best[(kind, c)] / 1e3:20.2f}" if (kind, c) in best else f"{'—':>20s}"
                                       for c in cols))
    return 0


if __name__ == "__main__":
    sys.exit(main())
