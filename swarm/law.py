"""The paper's mathematics: D_ij, z_i, B_i, β_i, the trigger ``event_distr`` and
the nominal law ``eq:distributed_ctrl_i``.

Every function works on a *batch* of agents ``A`` with ``m`` neighbour slots:

* ``r``      ``(A, m, D)`` relative positions r_ij = x_j − x_i (sensed),
* ``mask``   ``(A, m)``    which slots hold a real neighbour,
* ``dd2``    ``(A, m)``    desired squared distances δ̃_ij²,

so the reference simulator calls them once for all N agents (``A = N``,
``m`` = max degree) and an agent process calls them for itself (``A = 1``,
``m`` = its degree).  To make both produce *bitwise* identical results, sums
over neighbours are accumulated slot by slot in ascending neighbour order
(:func:`slot_sum`), masked slots add an exact ``0.0``, and vector norms add
their components in order (:func:`norm`) — never ``np.sum``'s pairwise
summation or BLAS, whose association depends on the array length.
Only correctly rounded IEEE operations (+, −, ×, ÷, √) are used.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def slot_sum(x: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Σ over neighbour slots (axis 1) in slot order; masked slots contribute 0.

    ``x`` is ``(A, m)`` or ``(A, m, D)``; returns ``(A,)`` or ``(A, D)``.
    ``mask = None``: every slot holds a neighbour (an agent's own batch; the
    same bits as an all-true mask, without the masking).
    ``np.add.accumulate`` adds strictly left to right (acc₀ = x₀, acc_s =
    acc_{s−1} + x_s), so this is the slot-by-slot loop in one call.
    """
    xm = x if mask is None else np.where(mask.reshape(mask.shape + (1,) * (x.ndim - 2)), x, 0.0)
    return np.add.accumulate(xm, axis=1)[:, -1]


#: Below this many elements :func:`sq_norm` and :func:`dot` use one
#: left-to-right ``np.add.accumulate`` (fewer calls: an agent's own small
#: arrays); above it, the explicit component loop (faster on the reference's
#: large batches).  Both add the components in the same order: same bits.
_ACCUMULATE_MAX = 256


def _component_sum(prod: np.ndarray) -> np.ndarray:
    """Σ over the last axis, components added in order (see :data:`_ACCUMULATE_MAX`)."""
    if prod.size <= _ACCUMULATE_MAX:
        return np.add.accumulate(prod, axis=-1)[..., -1]
    acc = prod[..., 0]
    for d in range(1, prod.shape[-1]):
        acc = acc + prod[..., d]
    return acc


def sq_norm(v: np.ndarray) -> np.ndarray:
    """‖v‖² over the last axis, components added in order."""
    return _component_sum(v * v)


def norm(v: np.ndarray) -> np.ndarray:
    """‖v‖ over the last axis (see :func:`sq_norm`)."""
    return np.sqrt(sq_norm(v))


def dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """aᵀb over the last axis, components added in order."""
    return _component_sum(a * b)


def distance_error(delta2: np.ndarray, dd2: np.ndarray) -> np.ndarray:
    """D_ij = δ_ij² − δ̃_ij²."""
    return delta2 - dd2


def z_vector(r: np.ndarray, d_ij: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """z_i = Σ_j D_ij (x_i − x_j) = Σ_j D_ij (−r_ij)."""
    return slot_sum(d_ij[..., None] * (-r), mask)


def b_term(delta: np.ndarray, d_ij: np.ndarray, sum_delta3: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """B_i = ½ (Σ_j δ_ij |D_ij| / Σ_j δ_ij³ + 1)   (eq. ``eq:B_i``)."""
    return 0.5 * (slot_sum(delta * np.abs(d_ij), mask) / sum_delta3 + 1.0)


def beta(z_norm: np.ndarray, sum_delta3: np.ndarray, b: np.ndarray, sigma: float | np.ndarray) -> np.ndarray:
    """β_i = σ_i (√(‖z_i‖ / Σ_j δ_ij³ + B_i²) − B_i)   (eq. ``eq:beta_i``)."""
    return sigma * (np.sqrt(z_norm / sum_delta3 + b * b) - b)


def trigger_threshold(beta_i: np.ndarray, delta: np.ndarray) -> np.ndarray:
    """Right-hand side of ``event_distr`` per slot: (√(β_i + 1) − 1) δ_ij."""
    return (np.sqrt(beta_i + 1.0) - 1.0)[:, None] * delta


@dataclass(frozen=True)
class TriggerTest:
    """Outcome of ``event_distr`` for a batch of agents."""

    triggered: np.ndarray   #: (A,) bool — the condition holds for some neighbour
    lhs: np.ndarray         #: (A,) max_j ‖e_j − e_i‖ [m]
    threshold: np.ndarray   #: (A,) min_j (√(β_i+1) − 1) δ_ij [m]
    e_norm: np.ndarray      #: (A,) ‖e_i‖ [m]
    beta: np.ndarray        #: (A,) β_i
    z_norm: np.ndarray      #: (A,) ‖z_i‖


def event_distr(p: np.ndarray, r: np.ndarray, mask: np.ndarray | None, dd2: np.ndarray,
                mem_self: np.ndarray, mem_nbr: np.ndarray, sigma: float | np.ndarray,
                delta2: np.ndarray | None = None) -> TriggerTest:
    """The distributed trigger (eq. ``event_distr``) at the current positions.

    Parameters
    ----------
    p : (A, D) own controlled point p_i(t_k) [m]
    r : (A, m, D) sensed r_ij = p_j(t_k) − p_i(t_k) [m]
    mask, dd2 : slot mask and desired squared distances δ̃_ij² [m²]
    mem_self : (A, D) p_i(t_ki), own position at the last own trigger [m]
    mem_nbr : (A, m, D) p_j(t_kj) as agent i remembers it [m]
    sigma : σ_i ∈ (0, 1)
    delta2 : optional (A, m) δ_ij² = ‖r_ij‖² (:func:`sq_norm` of ``r``) if already computed

    The measurement errors are e_i = p_i(t_ki) − p_i(t_k) and
    e_j = p_j(t_kj) − p_j(t_k), with p_j(t_k) = p_i(t_k) + r_ij.
    """
    if delta2 is None:
        delta2 = sq_norm(r)
    delta = np.sqrt(delta2)
    d_ij = distance_error(delta2, dd2)
    z = z_vector(r, d_ij, mask)
    z_norm = norm(z)
    sum_delta3 = slot_sum(delta2 * delta, mask)
    b = b_term(delta, d_ij, sum_delta3, mask)
    beta_i = beta(z_norm, sum_delta3, b, sigma)
    thr = trigger_threshold(beta_i, delta)
    e_i = mem_self - p
    e_j = mem_nbr - (p[:, None, :] + r)
    lhs = norm(e_j - e_i[:, None, :])
    fires = lhs >= thr
    if mask is not None:
        fires &= mask
        lhs, thr = np.where(mask, lhs, 0.0), np.where(mask, thr, np.inf)
    return TriggerTest(
        triggered=fires.any(axis=1),
        lhs=lhs.max(axis=1),
        threshold=thr.min(axis=1),
        e_norm=norm(e_i),
        beta=beta_i,
        z_norm=z_norm,
    )


def nominal_control(mem_self: np.ndarray, mem_nbr: np.ndarray, mask: np.ndarray, dd2: np.ndarray,
                    alpha: float) -> np.ndarray:
    """ū_i = −α Σ_j (δ_ij² − δ̃_ij²)(x_i(t_ki) − x_j(t_kj))   (eq. ``eq:distributed_ctrl_i``),

    with δ_ij = ‖x_j(t_kj) − x_i(t_ki)‖ from the memories.  Returns (A, D) [m/s].
    """
    diff = mem_self[:, None, :] - mem_nbr          # x_i(t_ki) − x_j(t_kj)
    d_ij = distance_error(sq_norm(diff), dd2)
    return -alpha * slot_sum(d_ij[..., None] * diff, mask)


def formation_error(r: np.ndarray, mask: np.ndarray, dd2: np.ndarray) -> float:
    """F(t) = 1/N Σ_i 1/|N_i| Σ_j |D_ij(t)| from true relative positions."""
    d_ij = np.abs(distance_error(sq_norm(r), dd2))
    deg = mask.sum(axis=1)
    per_agent = slot_sum(d_ij, mask) / np.maximum(deg, 1)
    return float(per_agent.mean())


def lyapunov(r: np.ndarray, mask: np.ndarray, dd2: np.ndarray, alpha: float) -> float:
    """V(x) = 1/(8α) Σ_i Σ_{j∈N_i} D_ij²   (eq. ``eq:LF``)."""
    d_ij = distance_error(sq_norm(r), dd2)
    return float(slot_sum(d_ij * d_ij, mask).sum() / (8.0 * alpha))
