"""The world's physics: true poses, sensing, plant integration, tallies.

Shared by the reference simulator and the world process, so both sense, step
and count the same way.  Sensing returns what a robot's odometry and its
camera/LiDAR would: its own controlled point and heading, and the relative
positions r_ij = p_j − p_i of the neighbours it asks for.
"""

from __future__ import annotations

import numpy as np

from swarm import law, plant
from swarm.results import Violations


class Physics:
    """True state of all robots of a scenario."""

    def __init__(self, sc):
        self.sc = sc
        self.pose = np.array(sc.initial_pose, dtype=float)
        self.violations = Violations(sc.n)
        self.k = 0
        # Slots for the swarm-wide metrics (F uses every agent's neighbours).
        from swarm.graph import padded_neighbours
        self._nbr, self._mask = padded_neighbours(list(sc.neighbours))
        self._dd2 = np.zeros(self._nbr.shape)
        for i in range(sc.n):
            d = sc.desired_sq(i)
            self._dd2[i, : len(d)] = d

    # -- sensing -------------------------------------------------------------

    def points(self) -> np.ndarray:
        """Controlled points p (N, D)."""
        if self.sc.unicycle:
            return plant.controlled_point(self.pose, self.sc.robot.l_m)
        return self.pose.copy()

    def headings(self) -> np.ndarray:
        """Headings θ (N,) (zeros for single integrators)."""
        return self.pose[:, 2].copy() if self.sc.unicycle else np.zeros(self.sc.n)

    @staticmethod
    def relative(p: np.ndarray, i: np.ndarray | int, nbr: np.ndarray) -> np.ndarray:
        """r_ij = p_j − p_i for agents ``i`` and neighbour index arrays ``nbr``."""
        return p[nbr] - p[i][..., None, :]

    # -- metrics ---------------------------------------------------------------

    def formation_error(self, p: np.ndarray) -> float:
        """F(t) at controlled points ``p``."""
        r = self.relative(p, np.arange(self.sc.n), self._nbr)
        return law.formation_error(r, self._mask, self._dd2)

    def edge_errors(self, p: np.ndarray) -> np.ndarray:
        """|D_ij| for every edge (M,)."""
        e = self.sc.edges
        d = p[e[:, 1]] - p[e[:, 0]]
        return np.abs(law.sq_norm(d) - self.sc.desired ** 2)

    # -- stepping -------------------------------------------------------------

    def step(self, u_or_cmd: np.ndarray, moving: np.ndarray | None = None, tally: bool = True) -> np.ndarray:
        """Tally this tick's violations and integrate one step.

        ``u_or_cmd``: unicycle commands (v, ω) (N, 2) or SI velocities (N, D).
        ``moving``: robots that move (others hold still: dead or timed-out agents).
        ``tally = False``: count the violations later, with :meth:`tally` (the
        world does it off the critical path of its lockstep round); the counts
        are the same.  Returns the applied command after clipping.
        """
        sc = self.sc
        if moving is not None:
            u_or_cmd = np.where(moving[:, None], u_or_cmd, 0.0)
        self.tally()
        centres = self.pose[:, :2] if sc.unicycle else self.pose
        if sc.unicycle:
            applied, saturated = plant.clip_wheels(u_or_cmd, sc.robot)
            self.pose = plant.unicycle_step(self.pose, applied, sc.dt)
        else:
            applied = u_or_cmd
            saturated = None
            self.pose = plant.single_integrator_step(self.pose, applied, sc.dt)
        self._untallied = (centres, saturated)
        if tally:
            self.tally()
        self.k += 1
        return applied

    _untallied: tuple | None = None

    def tally(self) -> None:
        """Count the violations of the last step (if :meth:`step` left them)."""
        if self._untallied is None:
            return
        centres, saturated = self._untallied
        self._untallied = None
        sc = self.sc
        boundary = plant.boundary_violations(centres, sc.arena)
        collision = plant.collision_violations(centres, sc.robot.footprint_radius_m)
        self.violations.add(boundary, collision,
                            np.zeros(sc.n, dtype=bool) if saturated is None else saturated)
