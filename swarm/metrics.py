"""Performance metrics of the paper's Experiments section.

τ¹_i, τ²_i: counts of trigger and CBF events per agent, τ^k their averages;
F(t) = 1/N Σ_i 1/|N_i| Σ_j |D_ij(t)|  (:func:`swarm.law.formation_error`);
J_F = ∫ F dt by the left rectangle rule over the sampled ticks 0..K−1.
"""

from __future__ import annotations

import numpy as np

from swarm.law import formation_error  # noqa: F401  (re-exported: F(t))
from swarm.plant import pairwise_min_distance


def tau_average(events: np.ndarray) -> float:
    """τ^k = 1/N Σ_i τ_i^k from a (K, N) boolean event array."""
    return float(np.asarray(events).sum(axis=0).mean())


def integral_formation_error(F: np.ndarray, dt: float) -> float:
    """J_F = dt · Σ_{k=0}^{K−1} F(t_k) (left rectangle rule)."""
    return float(dt * np.sum(np.asarray(F, dtype=float)))


def min_pairwise_distance(p: np.ndarray) -> float:
    """Smallest distance between two agents' controlled points [m]."""
    return pairwise_min_distance(p)
