"""Backends solve :class:`~torchppm.socp.assembly.ConeData`; this one with Clarabel.

Backend interface (what :class:`~torchppm.socp.DistortionSOCP` calls; a batched torch ADMM
solver can plug in by providing the same):

* ``name: str`` -- reported in ``SolveResult.info["backend"]``;
* ``solve(data: ConeData) -> RawSolution`` -- ``x`` in the layout of
  :mod:`torchppm.socp.assembly`, the status normalised to the names of :data:`STATUS`
  values, ``objective = 1/2 x^T P x + q^T x`` (without ``data.constant``; ``nan`` unless
  solved or almost solved); a backend may keep state between calls to warm-start (here: the
  factorisation pattern), it must stay correct for any sequence of calls;
* ``reset()`` -- forget that state;
* picklable: state that cannot be pickled (native solver objects) is dropped by
  ``__getstate__`` and rebuilt lazily.

:class:`ClarabelBackend` runs Clarabel first without iterative refinement (about 25% faster);
any status other than ``solved`` is re-checked with Clarabel's careful defaults on a fresh
solver before it is reported. When the sparsity pattern and cones are unchanged from the
previous call (same active set, moving handles, new frames) the solver is updated in place
instead of rebuilt (no new symbolic factorisation).
"""
from __future__ import annotations

import logging
import time
from typing import Any, Dict, Optional, Tuple

import clarabel
import numpy as np

from .assembly import ConeData
from .problem import RawSolution

__all__ = ["ClarabelBackend", "STATUS"]

log = logging.getLogger(__name__)

#: Clarabel status -> normalised status
STATUS = {
    "Solved": "solved",
    "AlmostSolved": "almost_solved",
    "PrimalInfeasible": "infeasible",
    "AlmostPrimalInfeasible": "infeasible",
    "DualInfeasible": "unbounded",
    "AlmostDualInfeasible": "unbounded",
    "MaxIterations": "max_iterations",
    "MaxTime": "max_time",
    "NumericalError": "numerical_error",
    "InsufficientProgress": "insufficient_progress",
    "CallbackTerminated": "terminated",
    "Unsolved": "unsolved",
}


def _status(sol: Any) -> str:
    return STATUS.get(str(sol.status), str(sol.status).lower())


class ClarabelBackend:
    """Clarabel interior-point solver with warm data updates and a careful retry.

    Args:
        solver_settings: Clarabel settings overriding the defaults (``verbose=False``), e.g.
            ``{"tol_gap_rel": 1e-9, "max_iter": 100}``; unknown names raise ``ValueError``.
        reuse: update the previous solver in place when the pattern is unchanged.

    >>> import scipy.sparse as sp
    >>> data = ConeData(sp.csc_matrix(np.eye(1) * 2.0), np.array([-2.0]), sp.csc_matrix(np.ones((1, 1))),
    ...                 np.array([0.5]), 0, 1, 0, 0.0)   # min x^2 - 2x  s.t. x <= 0.5
    >>> sol = ClarabelBackend().solve(data)
    >>> sol.status, round(float(sol.x[0]), 6)
    ('solved', 0.5)
    """

    name = "clarabel"

    def __init__(self, solver_settings: Optional[Dict[str, Any]] = None, reuse: bool = True) -> None:
        if solver_settings is not None and not isinstance(solver_settings, dict):
            raise TypeError(f"solver_settings: expected a dict, got {type(solver_settings).__name__}")
        self.solver_settings = dict(solver_settings or {})
        self.reuse = bool(reuse)
        # careful settings for a second attempt only when the user did not choose refinement
        self._fast = {} if "iterative_refinement_enable" in self.solver_settings else \
            {"iterative_refinement_enable": False}
        self._build_settings()  # validates the names now
        self._solver: Optional[Tuple[Any, ...]] = None  # (key, P, A, clarabel solver)

    # ------------------------------------------------------------------ pickling
    def __getstate__(self) -> Dict[str, Any]:
        state = self.__dict__.copy()
        for k in ("_settings", "_robust", "_solver"):  # native Clarabel objects
            state[k] = None
        return state

    def __setstate__(self, state: Dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._build_settings()

    def _build_settings(self) -> None:
        self._settings = _make_settings({**self._fast, **self.solver_settings})
        self._robust = _make_settings(self.solver_settings) if self._fast else None

    def reset(self) -> None:
        """Forget the warm solver (the next solve builds a new one)."""
        self._solver = None

    # ------------------------------------------------------------------ solve
    def solve(self, data: ConeData) -> RawSolution:
        """Solve ``data``; see the module doc for the semantics."""
        t0 = time.perf_counter()
        cones = _cones(data)
        solver, reused = self._get_solver(data, cones)
        t1 = time.perf_counter()
        sol = solver.solve()
        t2 = time.perf_counter()
        status = _status(sol)
        iters, secs = int(sol.iterations), t2 - t1
        info: Dict[str, int] = {"reused_solver": int(reused)}
        if status != "solved" and self._robust is not None:
            # fast settings (no iterative refinement) did not succeed: confirm or fix the
            # verdict with Clarabel's careful defaults on a fresh solver
            log.info("ClarabelBackend: status %s with fast settings; re-solving with iterative refinement", status)
            t3 = time.perf_counter()
            solver = clarabel.DefaultSolver(data.P, data.q, data.A, data.b, cones, self._robust)
            sol = solver.solve()
            t4 = time.perf_counter()
            status = _status(sol)
            iters, secs = iters + int(sol.iterations), secs + (t4 - t3)
            info["retried"] = 1
            self._solver = None
        obj = float(sol.obj_val) if status in ("solved", "almost_solved") else float("nan")
        return RawSolution(np.asarray(sol.x, dtype=np.float64), status, iters, secs, t1 - t0, obj, info)

    def _get_solver(self, data: ConeData, cones: list) -> Tuple[Any, bool]:
        """A Clarabel solver for the data: the previous one updated in place when the sparsity
        pattern and cones are unchanged (skips the symbolic KKT setup), else a new one."""
        P, A = data.P, data.A
        key = (data.n_variables, data.zero, data.nonneg, data.soc, A.shape)
        if self.reuse and self._solver is not None:
            old_key, oP, oA, solver = self._solver
            if (old_key == key and np.array_equal(oP.indptr, P.indptr) and np.array_equal(oP.indices, P.indices)
                    and np.array_equal(oA.indptr, A.indptr) and np.array_equal(oA.indices, A.indices)):
                try:
                    solver.update(P=P.data.copy(), q=data.q, A=A.data.copy(), b=data.b)
                    return solver, True
                except Exception as exc:  # pragma: no cover - depends on the Clarabel build
                    log.debug("ClarabelBackend: data update failed (%s); rebuilding", exc)
        solver = clarabel.DefaultSolver(P, data.q, A, data.b, cones, self._settings)
        if self.reuse and solver.is_data_update_allowed():
            self._solver = (key, P, A, solver)
        return solver, False


def _make_settings(overrides: Dict[str, Any]) -> Any:
    s = clarabel.DefaultSettings()
    s.verbose = False
    s.presolve_enable = False  # nothing to presolve here, and it forbids data updates
    for k, v in overrides.items():
        if not hasattr(s, k):
            raise ValueError(f"solver_settings: unknown Clarabel setting {k!r}")
        setattr(s, k, v)
    return s


def _cones(data: ConeData) -> list:
    cones: list = []
    if data.zero:
        cones.append(clarabel.ZeroConeT(data.zero))
    if data.nonneg:
        cones.append(clarabel.NonnegativeConeT(data.nonneg))
    cones.extend(clarabel.SecondOrderConeT(3) for _ in range(data.soc))
    return cones
