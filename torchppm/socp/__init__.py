"""The cone program of paper eq. (18) / Algorithm 1.

``min_theta  E_pos(f) + lam E_reg(f) [+ w ||theta - theta_hat||_M^2]``
``s.t.       D(f; z_i) <= K  at the constrained points z_i``

over the stacked linear parameters ``theta: (p, 2)``, ``p = n + 3`` (rows
``[c_1..c_n, A^T row x, A^T row y, b]``, see :mod:`torchppm.energies`), split the way a
conic solver interface is (apply -> solve via data -> invert):

* :mod:`.settings`: :class:`SOCPSettings`, the frozen, validated problem settings;
* :mod:`.objective`: the variables (:class:`Parametrisation`) and the quadratic objective
  (regularisers eqs. 31 and 33, positional terms eq. 29, proximity);
* :mod:`.assembly`: a pure function from settings + points + frames + objective to conic data
  (:class:`ConeData`, variable layout documented there; cones of eqs. 23, 26, 28, 30);
* :mod:`.clarabel_backend`: :class:`ClarabelBackend` (warm data updates, careful retry,
  status map) and the backend interface other solvers implement;
* :mod:`.reference`: an independent cvxpy model, the reference of the tests;
* :mod:`.reduced`: :class:`ReducedProjection`, the projection problem solved exactly on a
  working set of points with ``theta`` eliminated (Clarabel on a problem of a few variables);
* :mod:`.cones` and :mod:`.admm`: closed-form projections onto the per-point distortion sets
  and :class:`ProjectionADMM`, a batched torch ADMM for the projection problem (proximity
  objective only), the second backend; :data:`PROJECTION_SOLVERS` names the choices of
  :class:`torchppm.projection.Projector` (``solver=``);
* here: :class:`DistortionSOCP`, the facade that ties them together, maps the solution back
  to ``theta`` and checks it.

Reuse of design rows: :meth:`DistortionSOCP.prepare` evaluates the basis derivatives at a
point set once and returns a :class:`PreparedPoints`; ``prepared.subset(index)`` slices rows
without re-evaluating the basis (the collocation module prepares the whole grid ``Z`` once and
passes ``Z.subset(active)`` each step). Raw point tensors go through a small cache keyed by
their bytes. Frames ``d_i`` (eq. 27) come from :func:`torchppm.collocation.normalized_frames`.
"""
from __future__ import annotations

import hashlib
import logging
import time
from typing import Any, Dict, Optional, Tuple

import numpy as np
import scipy.sparse as sp
import torch

from .._cache import BoundedCache
from .._checks import check_points
from ..bases.base import Basis
from ..energies import feature_design, theta_to_numpy
from .assembly import ConeData, assemble, constraint_violation, similarity_at, similarity_rows
from .admm import ADMMResult, ADMMSettings, ADMMWarm, ProjectionADMM
from .clarabel_backend import ClarabelBackend
from .cones import project_distortion_set
from .objective import Objective, Parametrisation, Regularisers, reduced_objective
from .problem import (InfeasibleError, PreparedPoints, Prox, RawSolution, SolveResult, StepData, make_step,
                      unit_frames)
from .reduced import ReducedProjection
from .reference import reference_solve
from .settings import SOCPSettings

__all__ = [
    "DistortionSOCP", "InfeasibleError", "SolveResult", "PreparedPoints", "Prox", "SOCPSettings",
    "ConeData", "ClarabelBackend", "Parametrisation", "Regularisers", "Objective", "StepData", "RawSolution",
    "similarity_rows", "constraint_violation", "ProjectionADMM", "ADMMSettings", "ADMMWarm", "ADMMResult",
    "project_distortion_set", "ReducedProjection", "PROJECTION_SOLVERS",
]

#: solvers of the projection problem (:class:`torchppm.projection.Projector`): the working-set
#: solver of :mod:`.reduced` (exact, Clarabel on a small eliminated problem; the default),
#: Clarabel on the whole active set, and the warm-started batched ADMM of :mod:`.admm`
PROJECTION_SOLVERS = ("reduced", "clarabel", "admm")

log = logging.getLogger(__name__)

_CACHE_SIZE = 16


def _setting(name: str, doc: str) -> property:
    return property(lambda self: getattr(self.settings, name), doc=doc)


class DistortionSOCP:
    """The SOCP of eq. (18) for one basis, built once, solved per step.

    Args:
        basis: the basis of the map.
        kind, K, delta, energy, lam, lam_bh, positional, positional_energy, optimise_affine,
            accept_almost: see :class:`SOCPSettings` (``delta`` default 0.1).
        arap_points, n_quad, Q: see :class:`~torchppm.socp.objective.Regularisers`.
        solver_settings: Clarabel settings (see :class:`ClarabelBackend`).
        backend: a solver backend (default a :class:`ClarabelBackend` with ``solver_settings``).

    >>> from torchppm import BSplineBasis, Domain
    >>> sc = DistortionSOCP(BSplineBasis(Domain.from_shape(9, 9), (4, 4)), K=1.5, energy=None)
    >>> src = torch.tensor([[0.3, 0.5], [0.7, 0.5]], dtype=torch.float64)
    >>> dst = torch.tensor([[0.2, 0.5], [0.8, 0.5]], dtype=torch.float64)  # stretch by 1.5
    >>> res = sc.solve(torch.tensor([[0.5, 0.5]]), None, src, dst)
    >>> res.ok, res.theta.shape, res.violation <= 1e-6
    (True, torch.Size([19, 2]), True)
    """

    kind = _setting("kind", "``'iso'`` or ``'conf'``.")
    K = _setting("K", "Distortion bound at the points.")
    delta = _setting("delta", "Conformal lower bound on sigma (28b).")
    energy = _setting("energy", "Regulariser name.")
    lam = _setting("lam", "Regulariser weight.")
    lam_bh = _setting("lam_bh", "Biharmonic weight.")
    positional = _setting("positional", "``'soft'`` or ``'hard'``.")
    positional_energy = _setting("positional_energy", "``'norm'`` or ``'quadratic'``.")
    optimise_affine = _setting("optimise_affine", "Whether the affine part may vary (if the basis allows).")
    accept_almost = _setting("accept_almost", "Whether ``almost_solved`` counts as ``ok``.")

    def __init__(self, basis: Basis, kind: str = "iso", K: float = 3.0, delta: Optional[float] = None,
                 energy: Optional[str] = "arap", lam: float = 1e-2, arap_points: Optional[Any] = None,
                 positional: str = "soft", positional_energy: str = "norm",
                 optimise_affine: bool = True, solver_settings: Optional[Dict[str, Any]] = None,
                 lam_bh: Optional[float] = None, n_quad: Optional[int] = None,
                 Q: Optional[sp.spmatrix] = None, accept_almost: bool = False, backend: Any = None) -> None:
        if not isinstance(basis, Basis):
            raise TypeError(f"basis: expected a torchppm basis, got {type(basis).__name__}")
        self.settings = SOCPSettings(kind=kind, K=K, delta=delta, energy=energy, lam=lam, lam_bh=lam_bh,
                                     positional=positional, positional_energy=positional_energy,
                                     optimise_affine=optimise_affine, accept_almost=accept_almost)
        self.basis = basis
        self.param = Parametrisation.of(basis, self.settings.optimise_affine)
        self.n, self.p, self.nf = self.param.n, self.param.p, self.param.nf
        self.affine_free = self.param.affine_free
        self.regularisers = Regularisers(self.settings, basis, self.param, arap_points, n_quad, Q)
        self.backend = ClarabelBackend(solver_settings) if backend is None else backend
        self._cache = BoundedCache(_CACHE_SIZE)   # prepared point sets by content
        self._handles: Optional[Tuple[bytes, sp.csr_matrix]] = None

    @property
    def arap_points(self) -> Optional[torch.Tensor]:
        """``(R, 2)`` ARAP points of eq. (33) (``None`` without ARAP)."""
        return self.regularisers.arap_points

    @property
    def Q(self) -> Optional[sp.csr_matrix]:
        """The biharmonic form ``(n + 3, n + 3)`` of eq. (31) (``None`` without it)."""
        return self.regularisers.Q

    # ------------------------------------------------------------------ inputs
    def prepare(self, points: Any) -> PreparedPoints:
        """Evaluate the feature derivative rows at ``points: (m, 2)`` once (see module doc).

        >>> from torchppm import BSplineBasis, Domain
        >>> sc = DistortionSOCP(BSplineBasis(Domain.from_shape(9, 9), (4, 4)), energy=None)
        >>> Z = torch.rand(6, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
        >>> sc.prepare(Z) is sc.prepare(Z.clone()), len(sc.prepare(Z))
        (True, 6)
        """
        if isinstance(points, PreparedPoints):
            if points.Dx.shape[1] != self.p:
                raise ValueError(f"points: prepared for {points.Dx.shape[1] - 3} basis functions, not {self.n}")
            return points
        pts = check_points(points, "points", allow_batch=False)
        key = hashlib.sha1(pts.cpu().numpy().tobytes()).digest() + bytes(str(tuple(pts.shape)), "ascii")
        return self._cache.get(key, lambda: PreparedPoints(pts.clone(), *feature_design(self.basis, pts)[1:]))

    def _handle_rows(self, src: np.ndarray) -> sp.csr_matrix:
        """Feature values ``Phi: (L, p)`` at the handle sources (cached: handles rarely move)."""
        if src.shape[0] == 0:
            return sp.csr_matrix((0, self.p))
        key = src.tobytes()
        if self._handles is not None and self._handles[0] == key:
            return self._handles[1]
        Phi = sp.csr_matrix(feature_design(self.basis, torch.from_numpy(src))[0])
        self._handles = (key, Phi)
        return Phi

    def step_data(self, points: Any, frames: Any = None, src: Any = None, dst: Any = None,
                  arap_frames: Any = None, prox: Any = None, weights: Any = None) -> StepData:
        """Validated :class:`StepData` of one solve (arguments as for :meth:`solve`)."""
        return make_step(self.prepare(points), frames, src, dst, arap_frames, prox, weights, self.p,
                         self.regularisers.n_arap, self._handle_rows)

    # ------------------------------------------------------------------ measurements
    def similarity(self, theta: Any, points: Any) -> Tuple[torch.Tensor, torch.Tensor]:
        """``J_S``, ``J_A`` (eq. 19) of ``theta: (n + 3, 2)`` at ``points`` -> ``(m, 2)`` each.

        >>> from torchppm import BSplineBasis, Domain, PlanarMap
        >>> b = BSplineBasis(Domain.from_shape(9, 9), (4, 4))
        >>> JS, JA = DistortionSOCP(b, energy=None).similarity(PlanarMap(b).theta()[0], torch.rand(3, 2))
        >>> JS.tolist()[0], JA.abs().max().item()  # identity: J_S = (1, 0), J_A = 0
        ([1.0, 0.0], 0.0)
        """
        pp = self.prepare(points)
        JS, JA = similarity_at(pp.Dx, pp.Dy, theta_to_numpy(theta, self.p))
        return torch.from_numpy(JS), torch.from_numpy(JA)

    def violation(self, theta: Any, points: Any, frames: Optional[Any] = None) -> float:
        """Largest violation of the distortion constraints of ``theta`` at ``points`` (0 if
        feasible), measured on ``|J_S|``, ``|J_A|`` directly (auxiliaries eliminated).

        >>> from torchppm import BSplineBasis, Domain, PlanarMap
        >>> b = BSplineBasis(Domain.from_shape(9, 9), (4, 4))
        >>> DistortionSOCP(b, K=1.2, energy=None).violation(PlanarMap(b).theta()[0], torch.rand(3, 2))
        0.0
        """
        pp = self.prepare(points)
        d = unit_frames(frames, len(pp), "frames")
        JS, JA = (t.numpy() for t in self.similarity(theta, pp))
        return constraint_violation(self.kind, self.K, self.delta, JS, JA, d)

    # ------------------------------------------------------------------ solve
    def cone_data(self, points: Any, frames: Any = None, src: Any = None, dst: Any = None,
                  arap_frames: Any = None, prox: Any = None, weights: Any = None) -> ConeData:
        """The conic data of one step (the "apply" stage; arguments as for :meth:`solve`)."""
        step = self.step_data(points, frames, src, dst, arap_frames, prox, weights)
        return assemble(self.settings, self.param, step,
                        reduced_objective(self.settings, self.param, self.regularisers, step))

    def solve(self, points: Any, frames: Any = None, src: Any = None, dst: Any = None,
              arap_frames: Any = None, prox: Any = None, weights: Any = None) -> SolveResult:
        """Solve one step with the backend.

        Args:
            points: ``(m, 2)`` constrained points (the active set ``Z' u Z''``) or a
                :class:`PreparedPoints`; ``m`` may be 0.
            frames: ``(m, 2)`` unit frames ``d_i`` of (26) / (28); default ``(1, 0)``.
            src, dst: ``(L, 2)`` handle sources ``p_l`` and targets ``q_l`` (model units).
            arap_frames: ``(R, 2)`` frames ``d_s`` at the ARAP points (default ``(1, 0)``).
            prox: a :class:`Prox` or a tuple ``(theta_hat (n+3, 2), gram (n+3, n+3) PSD, weight)``:
                adds ``weight * sum_k (theta - theta_hat)[:, k]^T gram (theta - theta_hat)[:, k]``.
            weights: ``(L,)`` non-negative per-handle weights (default 1).
        Returns:
            :class:`SolveResult`; ``ok=False`` with the status on anything but success.
        Raises:
            InfeasibleError: hard positional constraints and the distortion bound conflict.
        """
        t0 = time.perf_counter()
        step = self.step_data(points, frames, src, dst, arap_frames, prox, weights)
        data = assemble(self.settings, self.param, step,
                        reduced_objective(self.settings, self.param, self.regularisers, step))
        t1 = time.perf_counter()
        raw = self.backend.solve(data)
        flat = self.param.flat(raw.x)
        obj = raw.objective + data.constant if raw.status in ("solved", "almost_solved") else float("nan")
        return self._finish(flat, raw, (t1 - t0) + raw.setup_seconds, obj, data.n_rows, step,
                            self.backend.name, {**data.layout, **raw.info})

    def reference(self, points: Any, frames: Any = None, src: Any = None, dst: Any = None,
                  arap_frames: Any = None, prox: Any = None, weights: Any = None,
                  **solve_kwargs: Any) -> SolveResult:
        """The same problem written independently in cvxpy (:mod:`torchppm.socp.reference`).

        Same arguments and result semantics as :meth:`solve`; ``solve_kwargs`` go to cvxpy's
        ``Problem.solve`` (see :func:`~torchppm.socp.reference.reference_solve` for an example).
        """
        step = self.step_data(points, frames, src, dst, arap_frames, prox, weights)
        raw = reference_solve(self.settings, self.basis, self.param, self.regularisers, step, **solve_kwargs)
        return self._finish(raw.x, raw, raw.setup_seconds, raw.objective, raw.info["n_constraints"], step,
                            "cvxpy", {})

    def _finish(self, flat: np.ndarray, raw: RawSolution, setup: float, obj: float, ncons: int,
                step: StepData, backend: str, info: Dict[str, Any]) -> SolveResult:
        """The "invert" stage: ``theta`` from the solution, checked against the constraints."""
        status, s = raw.status, step.src
        if status == "infeasible" and self.positional == "hard" and s.shape[0]:
            raise InfeasibleError(
                f"hard positional constraints are infeasible with the {self.kind} distortion bound "
                f"K={self.K:g} at {len(step.points)} constrained points ({backend}). The convexified problem "
                "uses frames d_i, so one cannot tell whether the handles ask for more distortion "
                "than K allows or the frames are badly chosen (paper Sec. 7); use soft positional "
                "constraints, move the handles back, or update the frames.")
        theta = flat.reshape(2, self.p).T.copy()
        if status == "infeasible":
            theta[:] = np.nan
        viol = float("nan")
        if np.isfinite(theta).all():
            JS, JA = similarity_at(step.points.Dx, step.points.Dy, theta)
            viol = constraint_violation(self.kind, self.K, self.delta, JS, JA, step.frames)
            if self.positional == "hard" and s.shape[0]:
                viol = max(viol, float(np.abs(step.handle_rows @ theta - step.dst).max()))
        good = status == "solved" or (status == "almost_solved" and self.accept_almost)
        tol = 1e-6 * max(1.0, self.K)
        if good and not viol <= tol:
            log.warning("DistortionSOCP: %s reported %s but the constraints are violated by %.3g",
                        backend, status, viol)
            good = False
        if not good:
            log.info("DistortionSOCP: %s status %s (violation %.3g)", backend, status, viol)
        return SolveResult(torch.from_numpy(theta), status, bool(good), raw.iterations, float(raw.seconds),
                           float(setup), obj, int(ncons), viol, {"backend": backend, **info})
