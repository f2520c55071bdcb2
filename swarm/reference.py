"""The single-process, vectorised reference simulator.

It runs the very step functions of the agent process (:mod:`swarm.step`) for
all N agents at once, on the same sensed quantities (own pose plus relative
positions) that the world hands an agent, so that the emulator in lockstep
reproduces it bit for bit.  Events are delivered by construction: with
``event_latency = 0`` every agent learns its neighbours' tick-k triggers in
tick k (both phases in one round); with latency d ≥ 1, at tick k + d.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Callable

import numpy as np

from swarm.graph import padded_neighbours
from swarm.physics import Physics
from swarm.plant import si_to_unicycle
from swarm.recorder import Recorder
from swarm.step import ControlParams, Controllers


def make_controllers(sc) -> Controllers:
    """All N agents' controllers in one batch."""
    return Controllers(np.arange(sc.n), list(sc.neighbours), [sc.desired_sq(i) for i in range(sc.n)],
                       sc.dim, ControlParams.from_scenario(sc))


def simulate(sc, out_dir: str | Path | None = None, progress: Callable[[int, int], None] | None = None,
             ticks: int | None = None, plan=None) -> dict:
    """Run scenario ``sc``; write ``summary.json`` and ``trajectory.npz`` to ``out_dir``.

    ``plan``: a :class:`swarm.faults.FaultPlan` whose *event-channel* faults
    (drop, delay, duplicate, reorder, partition) are applied by the same pure
    decisions the emulator's fault layer makes, so a faulty lockstep run has a
    predicted twin here.  Other faults are not modelled by the reference.

    Returns the summary.  On an exception or Ctrl-C the ticks run so far are
    written (``complete = false``) before the exception propagates.
    """
    if plan is not None and (plan.message or plan.partitions):
        return _simulate_event_faults(sc, plan, out_dir, progress, ticks)
    t0 = time.perf_counter()
    phys = Physics(sc)
    ctl = make_controllers(sc)
    rec = Recorder(sc, "reference")
    nbr, mask = padded_neighbours(list(sc.neighbours))
    ids = np.arange(sc.n)
    K = sc.ticks if ticks is None else min(ticks, sc.ticks)
    d = sc.event_latency
    fired_hist: dict[int, np.ndarray] = {}
    complete = False
    try:
        for k in range(K):
            p = phys.points()
            theta = phys.headings()
            r = phys.relative(p, ids, ctl.nbr)
            rec.state(k, phys.pose, p, phys.formation_error(p))
            ctl.sense(k, p, r)
            if d >= 1 and k - d >= 1:
                ctl.apply_event_mask(fired_hist.pop(k - d)[ctl.nbr], k - d)
            test = ctl.trigger()
            fired = test.triggered
            if d == 0 and k >= 1:
                ctl.apply_event_mask(fired[ctl.nbr], k)
            elif d >= 1:
                fired_hist[k] = fired
            out = ctl.update(fired)
            cmd = si_to_unicycle(out.u, theta, sc.robot.l_m) if sc.unicycle else None
            rec.control(k, ids, triggered=out.tau1, cbf_event=out.tau2, qp_active=out.qp_active,
                        u_bar=ctl.u_bar, u=out.u, e_norm=test.e_norm, threshold=test.threshold,
                        trigger_lhs=test.lhs)
            applied = phys.step(cmd if sc.unicycle else out.u)
            if sc.unicycle:
                rec.a["cmd"][k] = applied
            if progress is not None:
                progress(k + 1, K)
        complete = K == sc.ticks
    finally:
        if out_dir is not None:
            summary = rec.write(out_dir, complete=complete, violations=phys.violations, qp=ctl.qp_stats,
                                wall_s=time.perf_counter() - t0)
        else:
            summary = rec.summary(complete=complete, violations=phys.violations, qp=ctl.qp_stats,
                                  wall_s=time.perf_counter() - t0)
    summary["_arrays"] = rec.arrays()
    return summary


def _simulate_event_faults(sc, plan, out_dir, progress, ticks) -> dict:
    """The reference loop with events delivered per the fault plan (per agent,
    in the order an agent applies its inbox: oldest seq first)."""
    from swarm import faults as fl
    t0 = time.perf_counter()
    phys = Physics(sc)
    ctl = make_controllers(sc)
    rec = Recorder(sc, "reference")
    ids = np.arange(sc.n)
    K = sc.ticks if ticks is None else min(ticks, sc.ticks)
    d = sc.event_latency
    seq = np.zeros(sc.n, dtype=np.int64)
    inbox: dict[int, list[tuple[int, int, int, int]]] = {}   # due tick -> (row, sender, seq, sent tick)
    counts = {"published": 0, "delivered": 0, "dropped": 0}
    complete = False
    try:
        for k in range(K):
            p = phys.points()
            theta = phys.headings()
            r = phys.relative(p, ids, ctl.nbr)
            rec.state(k, phys.pose, p, phys.formation_error(p))
            ctl.sense(k, p, r)

            def apply_due(upto: int) -> None:
                # An agent applies an event at the first tick that is both at or after
                # its arrival and at least event_latency after it was sent.
                due = [e for t in sorted(x for x in inbox if x <= upto) for e in inbox.pop(t)]
                for row in sorted({e[0] for e in due}):
                    for _, j, s_, sent in sorted((e for e in due if e[0] == row), key=lambda e: (e[2], e[1])):
                        ctl.apply_events(row, j, s_, sent)
            if d >= 1:
                apply_due(k)
            test = ctl.trigger()
            fired = test.triggered
            if k >= 1 and ctl.started:
                for j in np.flatnonzero(fired):
                    seq[j] += 1
                    counts["published"] += 1
                    for i in sc.neighbours[j]:
                        dec = fl.decide(plan, "event", int(j), int(i), int(seq[j]), k)
                        if dec.dropped:
                            counts["dropped"] += 1
                            continue
                        counts["delivered"] += 1
                        when = max(k + dec.delay_ticks, k + d)
                        inbox.setdefault(when, []).append((int(i), int(j), int(seq[j]), k))
            if d == 0:
                apply_due(k)
            out = ctl.update(fired)
            cmd = si_to_unicycle(out.u, theta, sc.robot.l_m) if sc.unicycle else None
            rec.control(k, ids, triggered=out.tau1, cbf_event=out.tau2, qp_active=out.qp_active,
                        u_bar=ctl.u_bar, u=out.u, e_norm=test.e_norm, threshold=test.threshold,
                        trigger_lhs=test.lhs)
            applied = phys.step(cmd if sc.unicycle else out.u)
            if sc.unicycle:
                rec.a["cmd"][k] = applied
            if progress is not None:
                progress(k + 1, K)
        complete = K == sc.ticks
    finally:
        rec.extra["event_faults"] = counts
        kw = dict(complete=complete, violations=phys.violations, qp=ctl.qp_stats, wall_s=time.perf_counter() - t0)
        summary = rec.write(out_dir, **kw) if out_dir is not None else rec.summary(**kw)
    summary["_arrays"] = rec.arrays()
    return summary
