"""One control step, shared by the reference simulator and the agent process.

:class:`AgentController` is one agent's local state and its step — an agent
process holds one, the reference simulator N (in :class:`Controllers`) — and
its methods are the phases of a lockstep round (DESIGN.md, "One control step"):

1. :meth:`AgentController.sense` stores the sensed own position and relative
   positions in the short buffer of past senses;
2. :meth:`AgentController.trigger` evaluates ``event_distr`` (or the periodic
   schedule) with the memories known so far;
3. the caller publishes events (emulator) or looks them up (reference);
4. :meth:`AgentController.apply_events` sets the memories of neighbours whose
   events arrived, from the sense buffer at the event's tick;
5. :meth:`AgentController.update` sets own memories, recomputes ū if
   triggered and runs the CBF filter (τ¹ and τ² events);
6. :func:`swarm.plant.si_to_unicycle` maps u to (v, ω) for unicycles.

The state holds only what an agent can know: its own senses, its memories of
its neighbours' positions at their last triggers, the held inputs, as Python
floats (see :mod:`swarm.law` for why).  :class:`Controllers` is the batch view
the reference simulator uses — arrays in, arrays out — over N
:class:`AgentController`, so the reference runs each agent's very step and the
emulator reproduces it bit for bit.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from swarm import cbf, law


@dataclass(frozen=True)
class ControlParams:
    """Controller parameters (the scenario's, frozen)."""

    alpha: float
    sigma: float
    gamma: float
    delta_min: float
    u_max: float
    trigger: str          #: "event" or "periodic"
    period_ticks: int
    event_latency: int
    sense_buffer: int

    @classmethod
    def from_scenario(cls, sc) -> "ControlParams":
        return cls(alpha=sc.alpha, sigma=sc.sigma, gamma=sc.gamma, delta_min=sc.delta_min,
                   u_max=sc.u_max, trigger=sc.trigger, period_ticks=sc.period_ticks,
                   event_latency=sc.event_latency, sense_buffer=int(sc.emulator["sense_buffer"]))


class AgentStep(NamedTuple):
    """What :meth:`AgentController.update` decided this tick."""

    u: list              #: D floats, the applied SI input [m/s]
    tau1: bool           #: updated by the trigger (incl. periodic, first tick)
    tau2: bool           #: the held input was infeasible and replaced by the QP
    qp_active: bool      #: u differs from ū (the CBF modified it)


class AgentController:
    """One agent's controller: its id, neighbours, δ̃², parameters, memories and senses.

    Parameters
    ----------
    i : agent id
    neighbours : its sorted neighbour ids (at least one)
    desired_sq : δ̃_ij² in the same order [m²]
    dim : spatial dimension D
    params : :class:`ControlParams`
    """

    def __init__(self, i: int, neighbours, desired_sq, dim: int, params: ControlParams):
        self.i = int(i)
        self.params = params
        self.dim = dim
        self.nbrs = [int(j) for j in neighbours]
        self.dd2 = [float(x) for x in desired_sq]
        if not self.nbrs:
            raise ValueError(f"agent {self.i} has no neighbours")
        if len(self.dd2) != len(self.nbrs):
            raise ValueError(f"agent {self.i}: {len(self.dd2)} desired distances for {len(self.nbrs)} neighbours")
        self.slot_of = {j: s for s, j in enumerate(self.nbrs)}
        m = len(self.nbrs)
        self.mem_self = [0.0] * dim
        self.mem_nbr = [[0.0] * dim for _ in range(m)]
        self.last_seq = [-1] * m            # newest event seq applied per slot
        self.u_bar = [0.0] * dim
        self.u = [0.0] * dim
        self.qp = cbf.CbfQp(dim, m, params.u_max)
        self._buf: dict[int, tuple[list, list]] = {}   # tick -> (p, r), oldest first
        self.p: list = [0.0] * dim
        self.r: list = [[0.0] * dim for _ in range(m)]
        self.delta2: list = [0.0] * m
        self.k = -1
        #: False until the first update: a fresh controller (tick 0, or an agent
        #: restarted with no memory) triggers and takes its memories from its sense.
        self.started = False

    # -- phase 1 ---------------------------------------------------------

    def sense(self, k: int, p: list, r: list) -> None:
        """Store the tick-k sense: own p_i (D floats) and r_ij (m rows of D floats)."""
        self.k = k
        self.p, self.r = p, r
        self.delta2 = [law.sq_norm_one(row) for row in r]   # δ_ij², for the trigger and the CBF filter
        buf = self._buf
        buf[k] = (p, r)
        oldest = k - self.params.sense_buffer
        while next(iter(buf)) <= oldest:                  # ticks only grow: the oldest come first
            del buf[next(iter(buf))]

    def trigger(self) -> law.AgentTrigger:
        """Evaluate the trigger at the current tick (a fresh controller triggers)."""
        prm = self.params
        test = law.event_distr_one(self.p, self.r, self.dd2, self.mem_self, self.mem_nbr, prm.sigma, self.delta2)
        if not self.started:
            return test._replace(triggered=True)
        if prm.trigger == "periodic":
            return test._replace(triggered=self.k % prm.period_ticks == 0)
        return test                          # the distributed trigger decides

    # -- phase 2 ---------------------------------------------------------

    def apply_events(self, sender: int, seq: int, tick: int) -> bool:
        """Set the memory of ``sender`` to p_sender(t_tick) = p_i + r_i,sender from the sense buffer.

        A duplicate or an event older than one already applied is ignored
        (``seq`` orders each sender's events).  Returns whether it was applied.
        """
        slot = self.slot_of.get(int(sender))
        if slot is None or seq <= self.last_seq[slot]:
            return False
        entry = self._buf.get(int(tick))
        self.last_seq[slot] = seq
        if entry is None:          # older than the buffer: keep the stale memory
            return False
        p, r = entry
        self.mem_nbr[slot] = [a + b for a, b in zip(p, r[slot])]
        return True

    def init_memories(self) -> None:
        """First tick of a fresh controller: it knows everyone's position now."""
        p = self.p
        self.mem_self = list(p)
        self.mem_nbr = [[a + b for a, b in zip(p, row)] for row in self.r]

    def update(self, triggered: bool) -> AgentStep:
        """Own memories, nominal law and CBF filter for this tick."""
        prm = self.params
        if not self.started:
            self.init_memories()
            self.started = True
        elif triggered:
            self.mem_self = list(self.p)
        if triggered:
            self.u_bar = law.nominal_control_one(self.mem_self, self.mem_nbr, self.dd2, prm.alpha)
            self.u = list(self.u_bar)
        ok = cbf.feasible_one(self.u, self.r, prm.delta_min, prm.gamma, prm.u_max, self.delta2)
        if not ok:
            bounds = cbf.constraint_bounds_one(self.delta2, prm.delta_min, prm.gamma)
            self.u = self.qp.solve(np.array(self.u_bar), np.array(self.r, dtype=float),
                                   np.array(bounds, dtype=float)).tolist()
        qp_active = any(a != b for a, b in zip(self.u, self.u_bar))
        return AgentStep(list(self.u), bool(triggered), not ok and not triggered, qp_active)

    @property
    def qp_stats(self) -> cbf.QpStats:
        return self.qp.stats


@dataclass(frozen=True)
class StepOutcome:
    """What :meth:`Controllers.update` decided this tick for a batch."""

    u: np.ndarray          #: (A, D) applied SI input [m/s]
    tau1: np.ndarray       #: (A,) bool — update by the trigger (incl. periodic, tick 0)
    tau2: np.ndarray       #: (A,) bool — held input infeasible, replaced by the QP
    qp_active: np.ndarray  #: (A,) bool — u differs from ū (the CBF modified it)


class Controllers:
    """A batch of agents' controllers (the reference simulator's N): arrays in, arrays out.

    Each agent is an :class:`AgentController` — the agent process's very
    step; this class only converts.  ``nbr`` (A, m) pads each agent's
    neighbour ids to m slots with its own id (``mask`` False there), so that
    ``x[nbr] − x[:, None]`` gives the relative positions of all in one go.

    Parameters
    ----------
    ids : (A,) agent ids
    neighbours : list of A arrays, each agent's sorted neighbour ids
    desired_sq : list of A arrays, δ̃_ij² in the same order [m²]
    dim : spatial dimension D
    params : :class:`ControlParams`
    """

    def __init__(self, ids, neighbours, desired_sq, dim: int, params: ControlParams):
        self.ids = np.asarray(ids, dtype=np.int64)
        self.params = params
        self.dim = dim
        a = len(self.ids)
        m = max(1, max((len(v) for v in neighbours), default=0))
        self.nbr = np.zeros((a, m), dtype=np.int64)
        self.mask = np.zeros((a, m), dtype=bool)
        self.dd2 = np.zeros((a, m))
        for row, (nb, d2) in enumerate(zip(neighbours, desired_sq)):
            k = len(nb)
            self.nbr[row, :] = self.ids[row]
            self.nbr[row, :k] = nb
            self.mask[row, :k] = True
            self.dd2[row, :k] = d2
        self.agents = [AgentController(i, nb, d2, dim, params)
                       for i, nb, d2 in zip(self.ids.tolist(), neighbours, desired_sq)]
        self._deg = [len(c.nbrs) for c in self.agents]
        self.k = -1
        self._tests: list[law.AgentTrigger] = []

    @property
    def started(self) -> bool:
        return all(c.started for c in self.agents)

    @property
    def u_bar(self) -> np.ndarray:
        return np.array([c.u_bar for c in self.agents], dtype=float).reshape(len(self.agents), self.dim)

    @property
    def u(self) -> np.ndarray:
        return np.array([c.u for c in self.agents], dtype=float).reshape(len(self.agents), self.dim)

    @property
    def r(self) -> np.ndarray:
        """(A, m, D) the current sense (padding rows: 0)."""
        out = np.zeros(self.nbr.shape + (self.dim,))
        for row, c in enumerate(self.agents):
            out[row, :len(c.r)] = c.r
        return out

    def sense(self, k: int, p: np.ndarray, r: np.ndarray) -> None:
        """Store the tick-k sense: own p_i (A, D) and r_ij (A, m, D) (padding rows ignored)."""
        self.k = k
        P, R = np.asarray(p, dtype=float).tolist(), np.asarray(r, dtype=float).tolist()
        for c, pi, ri, deg in zip(self.agents, P, R, self._deg):
            c.sense(k, pi, ri[:deg])

    def trigger(self) -> law.TriggerTest:
        """Evaluate every agent's trigger at the current tick."""
        self._tests = [c.trigger() for c in self.agents]
        return law.TriggerTest.of(self._tests)

    def apply_events(self, row: int, sender: int, seq: int, tick: int) -> bool:
        """Agent ``row``'s :meth:`AgentController.apply_events`."""
        return self.agents[row].apply_events(sender, seq, tick)

    def apply_event_mask(self, fired_slots: np.ndarray, tick: int) -> None:
        """Apply the events of tick ``tick`` of the neighbours in ``fired_slots`` (A, m)."""
        sel = np.asarray(fired_slots, dtype=bool) & self.mask
        for row, slot in np.argwhere(sel).tolist():
            c = self.agents[row]
            c.apply_events(c.nbrs[slot], c.last_seq[slot] + 1, tick)

    def update(self, triggered: np.ndarray) -> StepOutcome:
        """Every agent's :meth:`AgentController.update`."""
        trig = np.asarray(triggered, dtype=bool).tolist()
        outs = [c.update(t) for c, t in zip(self.agents, trig)]
        a = len(outs)
        return StepOutcome(u=np.array([o.u for o in outs], dtype=float).reshape(a, self.dim),
                           tau1=np.array([o.tau1 for o in outs], dtype=bool),
                           tau2=np.array([o.tau2 for o in outs], dtype=bool),
                           qp_active=np.array([o.qp_active for o in outs], dtype=bool))

    @property
    def qp_stats(self) -> cbf.QpStats:
        s = cbf.QpStats()
        for c in self.agents:
            q = c.qp.stats
            s.solves += q.solves
            s.fallbacks += q.fallbacks
            s.infeasible += q.infeasible
        return s
