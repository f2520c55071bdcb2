"""The distributed control barrier function filter (eq. ``eq:collision_avoid_inequalities``).

For agent i, with h_ij = δ_ij² − δ_min² and r_ij = x_j − x_i:

    u*_i = argmin ‖u − ū_i‖²   s.t.   r_ijᵀ u ≤ γ h_ij³  ∀ j ∈ N_i,   −u_max ≤ u ≤ u_max.

(−(x_i − x_j)ᵀu = r_ijᵀu.)  The QP is solved with OSQP, one warm-started
workspace per agent, and skipped when ū_i is already feasible.  When OSQP
does not report *solved*, the **fallback** is to stop (u = 0): the held
safe action of a robot that cannot certify a motion; it is counted.

OSQP is reached through its compiled extension directly: the ``osqp``
package's Python layer imports SciPy (≈160 ms and ≈20 MB per process), and
its ``CSC`` constructor only asks ``scipy.sparse.isspmatrix_csc``.  We give it
ready CSC arrays, and a one-function stand-in while the constructor runs, so
agent processes never load SciPy (docs/architecture.md).
"""

from __future__ import annotations

import importlib.machinery
import importlib.util
import sys
import threading
import types
from dataclasses import dataclass

import numpy as np

from swarm.law import dot, sq_norm

#: Relative slack of the feasibility test: a constraint counts as violated
#: when r·u exceeds γh³ by more than this times max(1, |γh³|).
FEAS_TOL = 1e-9

_EXT = None
_EXT_LOCK = threading.Lock()


def _osqp_ext():
    """Load ``osqp.ext_builtin`` without executing ``osqp/__init__.py``."""
    global _EXT
    if _EXT is not None:
        return _EXT
    with _EXT_LOCK:
        if _EXT is None:
            mod = sys.modules.get("osqp.ext_builtin")
            if mod is None:
                spec = importlib.util.find_spec("osqp")
                if spec is None or not spec.submodule_search_locations:
                    raise ImportError("the osqp package is not installed")
                for loc in spec.submodule_search_locations:
                    sub = importlib.machinery.PathFinder.find_spec("ext_builtin", [loc])
                    if sub is not None:
                        break
                else:
                    raise ImportError("osqp.ext_builtin not found")
                mod = importlib.util.module_from_spec(sub)
                sub.loader.exec_module(mod)
            _EXT = mod
    return _EXT


class _CscArrays:
    """Duck-typed CSC matrix for OSQP's ``CSC`` constructor."""

    def __init__(self, shape, data, indices, indptr):
        self.shape = shape
        self.data = np.ascontiguousarray(data, dtype=np.float64)
        self.indices = np.ascontiguousarray(indices, dtype=np.int32)
        self.indptr = np.ascontiguousarray(indptr, dtype=np.int32)
        self.nnz = len(self.data)


def _make_csc(ext, shape, data, indices, indptr):
    mat = _CscArrays(shape, data, indices, indptr)
    if "scipy.sparse" in sys.modules:
        return ext.CSC(mat)
    stub = types.ModuleType("scipy.sparse")
    stub.isspmatrix_csc = lambda a: isinstance(a, _CscArrays)
    with _EXT_LOCK:
        sys.modules["scipy.sparse"] = stub
        try:
            return ext.CSC(mat)
        finally:
            if sys.modules.get("scipy.sparse") is stub:
                del sys.modules["scipy.sparse"]


def constraint_rows(r: np.ndarray, mask: np.ndarray, delta_min: float, gamma: float) -> tuple[np.ndarray, np.ndarray]:
    """Rows ``a = r_ij`` and bounds ``b = γ h_ij³`` of the CBF constraints a·u ≤ b.

    ``r`` (A, m, D) current relative positions; returns a (A, m, D), b (A, m).
    """
    h = sq_norm(r) - delta_min * delta_min
    return r, gamma * (h * h * h)


def feasible(u: np.ndarray, r: np.ndarray, mask: np.ndarray, delta_min: float, gamma: float,
             u_max: float) -> np.ndarray:
    """Whether each agent's input ``u`` (A, D) satisfies all its constraints."""
    a, b = constraint_rows(r, mask, delta_min, gamma)
    lhs = dot(a, u[:, None, :])
    ok_cbf = ((lhs <= b + FEAS_TOL * np.maximum(1.0, np.abs(b))) | ~mask).all(axis=1)
    ok_box = (np.abs(u) <= u_max * (1.0 + FEAS_TOL)).all(axis=1)
    return ok_cbf & ok_box


@dataclass
class QpStats:
    solves: int = 0
    fallbacks: int = 0


class CbfQp:
    """One agent's warm-started OSQP workspace for the CBF QP.

    The problem has D variables and ``deg + D`` constraints; its sparsity is
    fixed (dense constraint rows, identity box), so after the first setup only
    the values are updated and the previous solution warm-starts the next.
    """

    SETTINGS = dict(
        verbose=False, polishing=False, warm_starting=True,
        eps_abs=1e-8, eps_rel=1e-8, max_iter=20000,
        adaptive_rho=True, adaptive_rho_interval=25,  # fixed interval: deterministic
    )

    def __init__(self, dim: int, deg: int, u_max: float):
        self.dim = dim
        self.deg = deg
        self.u_max = float(u_max)
        self._solver = None
        self.stats = QpStats()
        self.last_status = ""

    def _setup(self, q, a_x, lo, hi):
        ext = _osqp_ext()
        n, m = self.dim, self.deg + self.dim
        p = _make_csc(ext, (n, n), np.full(n, 2.0), np.arange(n), np.arange(n + 1))
        # Column c of A: rows 0..deg-1 (constraint rows) then row deg+c (box).
        idx = np.concatenate([np.r_[np.arange(self.deg), self.deg + c] for c in range(n)])
        ptr = np.arange(0, (self.deg + 1) * (n + 1), self.deg + 1)
        a = _make_csc(ext, (m, n), a_x, idx, ptr)
        st = ext.OSQPSettings()
        ext.osqp_set_default_settings(st)
        for k, v in self.SETTINGS.items():
            setattr(st, k, v)
        self._solver = ext.OSQPSolver(p, q, a, lo, hi, m, n, st)

    def solve(self, u_bar: np.ndarray, rows: np.ndarray, bounds: np.ndarray) -> np.ndarray:
        """argmin ‖u − ū‖² s.t. rows·u ≤ bounds, |u| ≤ u_max.

        ``u_bar`` (D,), ``rows`` (deg, D), ``bounds`` (deg,).  Returns (D,).
        """
        ext = _osqp_ext()
        n = self.dim
        q = np.ascontiguousarray(-2.0 * u_bar, dtype=np.float64)
        # CSC values column by column: the rows' column c, then the box 1.
        a_x = np.concatenate([np.r_[rows[:, c], 1.0] for c in range(n)]).astype(np.float64)
        inf = ext.OSQP_INFTY
        lo = np.concatenate([np.full(self.deg, -inf), np.full(n, -self.u_max)])
        hi = np.concatenate([np.minimum(bounds, inf), np.full(n, self.u_max)])
        self.stats.solves += 1
        if self._solver is None:
            self._setup(q, a_x, lo, hi)
        else:
            self._solver.update_data_vec(q=q, l=lo, u=hi)
            self._solver.update_data_mat(P_x=None, P_i=None, A_x=a_x, A_i=None)
        self._solver.solve()
        info = self._solver.info
        self.last_status = str(info.status)
        x = np.array(self._solver.solution.x, dtype=np.float64)
        if info.status_val != ext.OSQP_SOLVED or not np.all(np.isfinite(x)):
            self.stats.fallbacks += 1
            return np.zeros(n)
        y = np.array(self._solver.solution.y, dtype=np.float64)
        return refine_active_set(u_bar, rows, bounds, self.u_max, x, y)


def refine_active_set(u_bar: np.ndarray, rows: np.ndarray, bounds: np.ndarray, u_max: float,
                      x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Polish OSQP's answer: solve the KKT system on its active set exactly.

    OSQP's own polishing prints to stdout from C when it finds no active set,
    so we do the equivalent here: with the constraints that OSQP's duals ``y``
    mark active held as equalities, u = ū − Aᵀ(AAᵀ)⁻¹(Aū − b).  The result
    is kept only if it is feasible and its multipliers are non-negative;
    otherwise OSQP's ``x`` stands.
    """
    n = len(u_bar)
    a_full = np.vstack([rows, np.eye(n), -np.eye(n)])
    b_full = np.concatenate([bounds, np.full(n, u_max), np.full(n, u_max)])
    deg = len(rows)
    dual = np.concatenate([y[:deg], np.maximum(y[deg:], 0.0), np.maximum(-y[deg:], 0.0)])
    scale = max(1.0, float(np.abs(dual).max()))
    act = np.flatnonzero(dual > 1e-7 * scale)
    if len(act) == 0:
        cand = u_bar.copy()
        lam = np.zeros(0)
    else:
        a = a_full[act]
        b = b_full[act]
        try:
            lam = np.linalg.solve(a @ a.T, a @ u_bar - b)
        except np.linalg.LinAlgError:
            return x
        cand = u_bar - a.T @ lam
    slack = a_full @ cand - b_full
    if np.all(lam >= -1e-12) and np.all(slack <= FEAS_TOL * np.maximum(1.0, np.abs(b_full))):
        return cand
    return x
