"""OSQP and Clarabel on the same QPs, as references for tests and benchmarks (CPU, float64).

Both take the solver's form min 1/2 xᵀPx + qᵀx s.t. l ≤ Ax ≤ u for one problem, with numpy
arrays (A dense or a :class:`mpc_jax.admm.BlockDiagonal`). They need the optional packages
``osqp`` and ``clarabel`` (``pip install "mcts-gait[bench]"``).
"""

from __future__ import annotations

import importlib
from typing import NamedTuple

import numpy as np

from mpc_jax.admm import BlockDiagonal


class Reference(NamedTuple):
    """A reference solution: status is 'solved', 'primal_infeasible', 'dual_infeasible' or
    another solver-specific string; x is None unless solved."""

    status: str
    x: np.ndarray | None
    objective: float
    iterations: int
    seconds: float


def _require(name: str):
    try:
        return importlib.import_module(name)
    except ImportError as err:
        raise ImportError(f"the reference solver '{name}' is not installed: "
                          f"pip install 'mcts-gait[bench]'") from err


def _dense(A) -> np.ndarray:
    if isinstance(A, BlockDiagonal):            # densified in float64, not JAX's float32
        return BlockDiagonal(np.asarray(A.blocks, np.float64)).todense()
    return np.asarray(A, np.float64)


class OSQPSolver:
    """OSQP set up once for a sparsity pattern and updated in place (its fastest use).

    ``solve`` re-uses the factorisation when only q, l and u change (``P``/``A`` None).
    """

    def __init__(self, P, q, A, l, u, *, eps_abs: float = 1e-3, eps_rel: float = 1e-3,
                 max_iter: int = 4000, rho: float = 0.1, warm_starting: bool = False, **extra):
        osqp = _require("osqp")
        sparse = _require("scipy.sparse")
        self._solver = osqp.OSQP()
        self._solver.setup(sparse.csc_matrix(np.triu(np.asarray(P, np.float64))),
                           np.asarray(q, np.float64), sparse.csc_matrix(_dense(A)),
                           np.asarray(l, np.float64), np.asarray(u, np.float64),
                           eps_abs=eps_abs, eps_rel=eps_rel, max_iter=max_iter, rho=rho,
                           warm_starting=warm_starting, polishing=False, verbose=False,
                           **extra)

    def set_rho(self, rho: float) -> None:
        """Sets ρ (a refactorisation): what a cold start from the settings' ρ needs once OSQP's
        adaptation has moved it."""
        self._solver.update_settings(rho=rho)

    def solve(self, q=None, l=None, u=None) -> Reference:
        if q is not None or l is not None or u is not None:
            self._solver.update(q=None if q is None else np.asarray(q, np.float64),
                                l=None if l is None else np.asarray(l, np.float64),
                                u=None if u is None else np.asarray(u, np.float64))
        result = self._solver.solve(raise_error=False)
        status = result.info.status.replace(" ", "_")
        solved = status == "solved"
        return Reference(status, np.asarray(result.x) if solved else None,
                         float(result.info.obj_val) if solved else float("nan"),
                         int(result.info.iter), float(result.info.run_time))


def osqp_solve(P, q, A, l, u, **settings) -> Reference:
    """Solves one QP with OSQP (settings are OSQP's keyword names)."""
    return OSQPSolver(P, q, A, l, u, **settings).solve()


def clarabel_solve(P, q, A, l, u, *, tol: float = 1e-9) -> Reference:
    """Solves one QP with the interior-point solver Clarabel (equalities as a zero cone)."""
    clarabel = _require("clarabel")
    sparse = _require("scipy.sparse")
    A = _dense(A)
    l, u = np.asarray(l, np.float64), np.asarray(u, np.float64)
    equal = np.isfinite(l) & np.isfinite(u) & (u - l < 1e-12)
    upper = np.isfinite(u) & ~equal
    lower = np.isfinite(l) & ~equal
    rows = np.vstack([A[equal], A[upper], -A[lower]])
    b = np.concatenate([u[equal], u[upper], -l[lower]])
    cones = []
    if equal.any():
        cones.append(clarabel.ZeroConeT(int(equal.sum())))
    if upper.any() or lower.any():
        cones.append(clarabel.NonnegativeConeT(int(upper.sum() + lower.sum())))
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    settings.tol_gap_abs = settings.tol_gap_rel = settings.tol_feas = tol
    solver = clarabel.DefaultSolver(sparse.csc_matrix(np.triu(np.asarray(P, np.float64))),
                                    np.asarray(q, np.float64), sparse.csc_matrix(rows), b,
                                    cones, settings)
    result = solver.solve()
    status = str(result.status)
    names = {"Solved": "solved", "PrimalInfeasible": "primal_infeasible",
             "DualInfeasible": "dual_infeasible"}
    status = names.get(status, status)
    solved = status == "solved"
    return Reference(status, np.asarray(result.x) if solved else None,
                     float(result.obj_val) if solved else float("nan"),
                     int(result.iterations), float(result.solve_time))
