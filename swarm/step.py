"""One control step, shared by the reference simulator and the agent process.

:class:`Controllers` is the local state of a batch of agents — all N of them
in the reference simulator, exactly one in an agent process — and its methods
are the phases of a lockstep round (DESIGN.md, "One control step"):

1. :meth:`Controllers.sense` stores the sensed own position and relative
   positions in the short buffer of past senses;
2. :meth:`Controllers.trigger` evaluates ``event_distr`` (or the periodic
   schedule) with the memories known so far;
3. the caller publishes events (emulator) or looks them up (reference);
4. :meth:`Controllers.apply_events` sets the memories of neighbours whose
   events arrived, from the sense buffer at the event's tick;
5. :meth:`Controllers.update` sets own memories, recomputes ū for the
   triggered agents and runs the CBF filter (τ¹ and τ² events);
6. :func:`swarm.plant.si_to_unicycle` maps u to (v, ω) for unicycles.

The state holds only what an agent can know: its own senses, its memories of
its neighbours' positions at their last triggers, the held inputs.  Every
array operation is the same whether the batch has one agent or N (see
:mod:`swarm.law`), which is what makes the emulator reproduce the reference
simulator bit for bit.
"""

from __future__ import annotations

from dataclasses import dataclass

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


@dataclass(frozen=True)
class StepOutcome:
    """What :meth:`Controllers.update` decided this tick."""

    u: np.ndarray          #: (A, D) applied SI input [m/s]
    tau1: np.ndarray       #: (A,) bool — update by the trigger (incl. periodic, tick 0)
    tau2: np.ndarray       #: (A,) bool — held input infeasible, replaced by the QP
    qp_active: np.ndarray  #: (A,) bool — u differs from ū (the CBF modified it)


class Controllers:
    """Local state of a batch of agents (ids ``ids``, neighbours padded to m slots).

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
        self.slot_of: list[dict[int, int]] = []
        for row, (nb, d2) in enumerate(zip(neighbours, desired_sq)):
            k = len(nb)
            self.nbr[row, :] = self.ids[row]
            self.nbr[row, :k] = nb
            self.mask[row, :k] = True
            self.dd2[row, :k] = d2
            self.slot_of.append({int(j): s for s, j in enumerate(nb)})
        #: the mask for the law's functions: None when every slot is a neighbour
        #: (an agent's own batch), which skips the masking and gives the same bits
        self._m = None if self.mask.all() else self.mask
        self.mem_self = np.zeros((a, dim))
        self.mem_nbr = np.zeros((a, m, dim))
        self.last_seq = np.full((a, m), -1, dtype=np.int64)   # newest event seq applied per slot
        self.u_bar = np.zeros((a, dim))
        self.u = np.zeros((a, dim))
        self.qps = [cbf.CbfQp(dim, len(nb), params.u_max) for nb in neighbours]
        self._buf: dict[int, tuple[np.ndarray, np.ndarray]] = {}   # tick -> (p, q)
        self.p = np.zeros((a, dim))
        self.r = np.zeros((a, m, dim))
        self.delta2 = np.zeros((a, m))
        self.k = -1
        #: False until the first update: a fresh controller (tick 0, or an agent
        #: restarted with no memory) triggers and takes its memories from its sense.
        self.started = False

    # -- phase 1 ---------------------------------------------------------

    def sense(self, k: int, p: np.ndarray, r: np.ndarray) -> None:
        """Store the tick-k sense: own p_i (A, D) and r_ij (A, m, D) (padding rows: 0)."""
        self.k = k
        self.p = np.asarray(p, dtype=float)
        self.r = np.array(r, dtype=float) if self._m is None else np.where(self.mask[..., None], r, 0.0)
        self.delta2 = law.sq_norm(self.r)        # δ_ij², used by the trigger and the CBF filter
        q = self.p[:, None, :] + self.r          # p_j(t_k) as agent i sees it
        self._buf[k] = (self.p, q)
        for old in [t for t in self._buf if t <= k - self.params.sense_buffer]:
            del self._buf[old]

    def trigger(self) -> law.TriggerTest:
        """Evaluate the trigger at the current tick (tick 0: everyone triggers)."""
        k, prm = self.k, self.params
        test = law.event_distr(self.p, self.r, self._m, self.dd2, self.mem_self, self.mem_nbr, prm.sigma,
                               delta2=self.delta2)
        if not self.started:
            fired = np.ones(len(self.ids), dtype=bool)
        elif prm.trigger == "periodic":
            fired = np.full(len(self.ids), k % prm.period_ticks == 0)
        else:
            return test                     # the distributed trigger decides
        return law.TriggerTest(triggered=fired, lhs=test.lhs, threshold=test.threshold,
                               e_norm=test.e_norm, beta=test.beta, z_norm=test.z_norm)

    # -- phase 2 ---------------------------------------------------------

    def apply_events(self, row: int, sender: int, seq: int, tick: int) -> bool:
        """Set agent ``row``'s memory of ``sender`` to p_sender(t_tick) from the sense buffer.

        A duplicate or an event older than one already applied is ignored
        (``seq`` orders each sender's events).  Returns whether it was applied.
        """
        slot = self.slot_of[row].get(int(sender))
        if slot is None or seq <= self.last_seq[row, slot]:
            return False
        entry = self._buf.get(int(tick))
        self.last_seq[row, slot] = seq
        if entry is None:          # older than the buffer: keep the stale memory
            return False
        self.mem_nbr[row, slot] = entry[1][row, slot]
        return True

    def apply_event_mask(self, fired_slots: np.ndarray, tick: int) -> None:
        """Vectorised :meth:`apply_events` for the reference: ``fired_slots`` (A, m)."""
        sel = fired_slots & self.mask
        if sel.any():
            self.mem_nbr[sel] = self._buf[int(tick)][1][sel]

    def init_memories(self) -> None:
        """First tick (tick 0 for everyone): all triggered and everyone knows it."""
        self.mem_self = self.p.copy()
        self.mem_nbr = self._buf[self.k][1].copy()

    def update(self, triggered: np.ndarray) -> StepOutcome:
        """Own memories, nominal law and CBF filter for this tick."""
        prm = self.params
        triggered = np.asarray(triggered, dtype=bool)
        any_trig = bool(triggered.any())
        if not self.started:
            self.init_memories()
            self.started = True
        elif any_trig:
            self.mem_self[triggered] = self.p[triggered]
        if any_trig:
            ub = law.nominal_control(self.mem_self, self.mem_nbr, self._m, self.dd2, prm.alpha)
            self.u_bar[triggered] = ub[triggered]
            self.u[triggered] = ub[triggered]
        ok = cbf.feasible(self.u, self.r, self._m, prm.delta_min, prm.gamma, prm.u_max, self.delta2)
        tau2 = ~ok & ~triggered
        if not ok.all():
            rows, bounds = cbf.constraint_rows(self.r, self._m, prm.delta_min, prm.gamma, self.delta2)
            for a in np.flatnonzero(~ok):
                deg = self.qps[a].deg
                self.u[a] = self.qps[a].solve(self.u_bar[a], rows[a, :deg], bounds[a, :deg])
        qp_active = (self.u != self.u_bar).any(axis=1)
        return StepOutcome(u=self.u.copy(), tau1=triggered.copy(), tau2=tau2, qp_active=qp_active)

    @property
    def qp_stats(self) -> cbf.QpStats:
        s = cbf.QpStats()
        for q in self.qps:
            s.solves += q.stats.solves
            s.fallbacks += q.stats.fallbacks
            s.infeasible += q.stats.infeasible
        return s
