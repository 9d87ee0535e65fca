"""Projection of coefficients onto the certified-distortion set.

Given a map ``f_hat`` (for instance after an optimiser step, or predicted by a network),
find the closest map in the L2 metric of the displacement over the domain,

    argmin_theta  int_Omega |f_theta(x) - f_hat(x)|^2 dA
    s.t.          D(f_theta; z) <= K  for z in the active set, with frames (eq. 23, 26 / 28),

which is the cone program of paper eq. (18) with the positional energy replaced by a
proximity term (:class:`torchppm.socp.Prox` with the L2 Gram matrix of the features,
:func:`torchppm.energies.l2_form`). The solve is skipped when ``f_hat`` already satisfies the
bound on all of ``Z``; otherwise the active set grows by the update of
:meth:`torchppm.collocation.Collocation.update` (local maxima above ``K_high`` and every
violated point) until no point of ``Z`` is violated, and points below ``K_low`` leave it
after a projection that passed. Frames (eq. 27) follow the last map that passed.

A :class:`Projector` pickles (e.g. for a DataLoader or a process pool with the ``spawn``
start method); the native solver object is rebuilt lazily after unpickling.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import List, Optional, Tuple, Union

import numpy as np
import torch

from ._cache import COLLOCATIONS
from ._threads import single_blas
from ._checks import (as_tensor, check_bool, check_choice, check_finite, check_int, check_K, check_kind, check_number,
                      check_points)
from .bases import Basis
from .collocation import ActiveSet, Collocation
from .distortion import measure as distortion, similarity_parts
from .domain import CollocationGrid
from .energies import l2_form
from .mapping import PlanarMap
from .socp import (PROJECTION_SOLVERS, ADMMSettings, ADMMWarm, DistortionSOCP, PreparedPoints, ProjectionADMM,
                   ReducedProjection)

__all__ = ["ADMM_MAX_ITER", "ADMM_MAX_POINTS", "INEXACT_ITER", "POLISH_MISSES", "POLISH_RETRY", "Projector",
           "ProjectionReport", "ProjectionState", "project_"]

log = logging.getLogger(__name__)

#: ADMM iterations of a :class:`Projector` solve before it falls back to Clarabel (a race: past
#: this many, the interior-point solve is the cheaper way to the answer). Measured per solve,
#: both solvers on the same problems: on the bundled ``swirl`` at K=2 the ADMM solves took
#: 0-550 iterations (median ~100; 0.43 ms each on ~500 active points) against 80-115 ms for
#: Clarabel, so the cap changes nothing there (7.9 s with it, 8.1 s without, one run each); on a
#: pair whose map presses on the bound everywhere (unrelated 256^2 images: ~2000 of the finest
#: level's 4096 points active) solves ran to the former 2000 iterations, seconds each: 130 s for
#: the registration, 32-35 s with the cap (both with the per-span collocation of the coarser
#: levels, :func:`~torchppm.registration.schedule.level_collocation`; more than ten minutes
#: without either). 250 -> 100 later (alternated runs in one process): 12 bound-heavy generated
#: 256^2 pairs at K=1.1 (benchmarks/batch.py's make_pairs, K = 5) 12.7 -> 10.8-11.5 s in all, the
#: same mean EPE (0.0912 px); the bundled pairs at K=1.1-3 the same iterates (swirl at K=2: EPE
#: 0.2315 -> 0.2317 px) in the same times; 60: ``smooth`` at K=1.1 0.0602 -> 0.0627 px
ADMM_MAX_ITER = 100
#: an exact round with more constrained points than this many times the ``2 nc`` variables, after
#: such a round's ADMM failed (ran to :data:`ADMM_MAX_ITER`), goes to Clarabel without trying
#: ADMM; the next one tries ADMM again. The polish declines those rounds (more pieces than
#: variables, :mod:`torchppm.socp.polish`), so the iterations alone must converge, and on heavily
#: constrained maps they often do not: a generated 256^2 pair at K=1.1 (973-1488 points on 361
#: functions) failed every attempt, 210-560 ms each before the Clarabel solve (one projection
#: 1.74 s with three of them). Sending every such round to Clarabel was slower where ADMM solves
#: them (bundled ``misaligned`` at K=1.05: its middle level 0.25 s of ADMM became 0.88 s of
#: Clarabel); ``swirl`` at K=2 (~500 points on 361 functions) is below the limit
ADMM_MAX_POINTS = 1.0
#: an intermediate projection (``slack > 0``): ADMM iterations from the warm start before its
#: answer is taken if within ``K (1 + slack)`` on ``Z`` (else the exact projection goes on from there)
INEXACT_ITER = 40
#: intermediate projections of a state whose ADMM polishes failed this many times in a row skip
#: the polish (about 3 ms a try at 500 points) except every :data:`POLISH_RETRY`-th; a success
#: resets the count. Bundled ``swirl``: at K=3 the middle level's polishes succeed (41 of 46, 60 %
#: of its solves end there), at K=2 the finest level's fail (1 of ~90 in its 40-iteration solves
#: on ~500 points, 0.38 s in all)
POLISH_MISSES, POLISH_RETRY = 3, 4


@dataclass
class ProjectionReport:
    """What one projection did (per batch item).

    Attributes:
        solved: the returned map satisfies ``D <= K`` on ``Z`` (skipped or projected).
        status: ``'skipped'`` (already inside) or the solver status of the last round.
        rounds: active-set rounds; active: constrained points (of the last round when solved,
            else of ``Z'``).
        max_distortion_before, max_distortion_after: ``max D`` on ``Z``.
        seconds: wall time; kept_previous: the last good map was returned (solver failure).
        solver: the solver of the last round (``'reduced'``, ``'clarabel'`` or ``'admm'``);
            fallbacks: rounds where its result was not accepted and Clarabel solved instead.
        inexact: an intermediate projection's answer, within ``K (1 + slack)`` on ``Z`` only
            (``solved`` then means that; status ``'inexact'``).

    >>> ProjectionReport(True, "skipped", 0, 0, 1.5, 1.5, 0.001).solved
    True
    """

    solved: bool
    status: str
    rounds: int
    active: int
    max_distortion_before: float
    max_distortion_after: float
    seconds: float
    kept_previous: bool = False
    solver: str = "clarabel"
    fallbacks: int = 0
    inexact: bool = False


@dataclass
class ProjectionState:
    """What a :class:`Projector` carries from one projection of a map to the next.

    Attributes:
        active: the :class:`~torchppm.collocation.ActiveSet` (``Z'`` and the frames on all of ``Z``).
        theta_good: ``(n + 3, 2)`` the last map that passed the check on ``Z`` (``None``: none yet).
        warm: the ADMM iterates of the last solve (``solver="admm"``), or ``None``.
        admm_failed: the last exact ADMM round on a problem of more points than
            :data:`ADMM_MAX_POINTS` times the variables failed (the next such round goes to
            Clarabel directly, the one after tries ADMM again).
        polish_misses: intermediate projections since the last one whose ADMM polish succeeded
            (:data:`POLISH_MISSES`).

    >>> from torchppm import BSplineBasis, Domain
    >>> proj = Projector(BSplineBasis(Domain.from_shape(9, 9), (4, 4)), K=2.0, collocation=8)
    >>> st = proj.new_state()
    >>> len(st.active), st.theta_good is None
    (0, True)
    """

    active: ActiveSet
    theta_good: Optional[torch.Tensor] = None
    warm: Optional[ADMMWarm] = None
    admm_failed: bool = False
    polish_misses: int = 0


def _collocation(basis: Basis, collocation: Union[int, CollocationGrid], n_always: int) -> Collocation:
    """The :class:`~torchppm.collocation.Collocation` of a :class:`Projector`: on the given
    :class:`~torchppm.domain.CollocationGrid`, or on ``collocation`` points per side, one set per
    geometry in a process (:mod:`torchppm._cache`, :meth:`~torchppm.bases.base.Basis.cache_key`)."""
    if isinstance(collocation, CollocationGrid):
        return Collocation(basis, grid=collocation, n_always=check_int(n_always, "n_always", lo=0))
    n = check_int(collocation, "collocation", lo=2)
    n_always = check_int(n_always, "n_always", lo=0)
    base = basis.cache_key()
    return COLLOCATIONS.get(None if base is None else ("collocation", base, n, n_always),
                            lambda: Collocation(basis, grid=basis.domain.collocation_grid(n=n), n_always=n_always))


class Projector:
    """Reusable projection onto ``{theta : D(f_theta; z) <= K, z in Z}``.

    Args:
        basis: the basis of the maps to project.
        K: distortion bound at the collocation points (``>= 1``).
        kind: ``"iso"`` or ``"conf"``.
        collocation: points per side of the collocation grid ``Z`` (or a :class:`CollocationGrid`).
        delta: conformal lower bound on ``sigma`` (eq. 28b).
        margin: target ``K * (1 - margin)`` inside the solver so the check on ``Z`` passes
            despite solver tolerances, in ``[0, 1)``.
        max_rounds: active-set rounds per projection.
        n_always: size of the always-active farthest-point set ``Z''``.
        optimise_affine: let the projection move the affine part too (default: only when the
            basis does not reproduce affine maps itself, i.e. not for B-splines).
        quad: quadrature panels of the L2 Gram matrix (default of :func:`~torchppm.energies.l2_form`).
        solver: ``"admm"`` (the default: :class:`~torchppm.socp.ProjectionADMM`, warm-started
            from the state's last solve), ``"reduced"`` (:class:`~torchppm.socp.ReducedProjection`:
            exact, Clarabel on a working set with ``theta`` eliminated; fastest when only a few
            points are near their bound, Clarabel on the whole set otherwise) or ``"clarabel"``
            (interior point on the whole active set); a ``"reduced"`` or ``"admm"`` result that
            does not pass its check falls back to Clarabel (counted in
            ``ProjectionReport.fallbacks``). Measured on the bundled ``swirl`` registration
            (CPU time, 1 thread, same run): ``"admm"`` 3.4 s, ``"reduced"`` 4.0 s, same EPE
            (0.097 px) and certificate.
        admm_settings: :class:`~torchppm.socp.ADMMSettings` for ``solver="admm"`` (default:
            ``ADMMSettings(max_iter=ADMM_MAX_ITER)``, then the Clarabel fallback).

    Attributes:
        colloc: the :class:`~torchppm.collocation.Collocation` of ``Z``; socp: the
            :class:`~torchppm.socp.DistortionSOCP`; gram: ``(n + 3, n + 3)`` L2 Gram matrix.

    >>> from torchppm import BSplineBasis, Domain
    >>> b = BSplineBasis(Domain.from_shape(9, 9), (4, 4))
    >>> proj = Projector(b, K=2.0, collocation=12)
    >>> theta = proj.identity()
    >>> theta[5] += torch.tensor([3.0, 0.0], dtype=torch.float64)  # one control point far right: a fold
    >>> t, rep = proj.project(theta, proj.new_state())
    >>> rep.solved, rep.max_distortion_before, float(proj.distortion(t).max()) <= 2.0
    (True, inf, True)
    """

    def __init__(self, basis: Basis, K: float = 3.0, kind: str = "iso",
                 collocation: Union[int, CollocationGrid] = 64, delta: Optional[float] = None,
                 margin: float = 1e-3, max_rounds: int = 6, n_always: int = 16,
                 optimise_affine: Optional[bool] = None, quad: Optional[int] = None,
                 solver: str = "admm", admm_settings: Optional[ADMMSettings] = None) -> None:
        if not isinstance(basis, Basis):
            raise TypeError(f"basis: expected a torchppm basis, got {type(basis).__name__}")
        self.K = check_K(K)
        self.kind = check_kind(kind)
        self.basis = basis
        self.margin = check_number(margin, "margin", lo=0.0, hi=1.0)
        if self.margin >= 1.0:
            raise ValueError(f"margin: must be < 1, got {margin!r}")
        self.max_rounds = check_int(max_rounds, "max_rounds", lo=1)
        # basis gradients at every collocation point, precomputed once (sparse), and Z''
        self.colloc = _collocation(basis, collocation, n_always)
        self.grid = self.colloc.grid
        if optimise_affine is None:
            optimise_affine = not basis.reproduces_affine
        self.optimise_affine = check_bool(optimise_affine, "optimise_affine")
        K_in = self.K * (1.0 - self.margin) if self.K > 1.0 else 1.0
        #: the bound a map is accepted within on ``Z``: ``K``; at ``K = 1`` the solver has no room
        #: for the margin (every map's distortion is at least 1), so its answers are accepted to
        #: the solver's own tolerance (``1 + 1e-6``: before, every projection at ``K = 1``
        #: failed, with a distortion of 1 to the printed digits, and the map never moved)
        self.K_accept = self.K if self.K > 1.0 else self.K + 1e-6
        self.socp = DistortionSOCP(basis, kind=kind, K=max(1.0, K_in), delta=delta, energy=None,
                                   optimise_affine=self.optimise_affine)
        self.delta = self.socp.delta
        _, Fx, Fy = self.colloc.features  # design rows of all of Z, evaluated once
        self._prepared = PreparedPoints(self.colloc.points, Fx, Fy)
        quad = None if quad is None else check_int(quad, "quad", lo=1)
        self.gram = l2_form(basis, n_quad=quad)
        self.solver = check_choice(solver, "solver", PROJECTION_SOLVERS)
        if admm_settings is None:
            admm_settings = ADMMSettings(max_iter=ADMM_MAX_ITER)
        self.admm = ProjectionADMM(self.socp.param, self.gram, self.kind, self.socp.K, self.delta,
                                   admm_settings) if self.solver == "admm" else None
        self.reduced = ReducedProjection(self.socp, self.gram) if self.solver == "reduced" else None

    @property
    def points(self) -> torch.Tensor:
        """``(M, 2)`` float64 collocation points ``Z``."""
        return self.colloc.points

    # ------------------------------------------------------------------ evaluation on Z
    def identity(self) -> torch.Tensor:
        """``(n + 3, 2)`` float64 ``theta`` of the identity map.

        >>> from torchppm import BSplineBasis, Domain
        >>> Projector(BSplineBasis(Domain.from_shape(9, 9), (4, 4)), collocation=4).identity()[16:].tolist()
        [[1.0, 0.0], [0.0, 1.0], [0.0, 0.0]]
        """
        return PlanarMap(self.basis).theta().detach()[0].to(torch.float64)

    def jacobians(self, theta: torch.Tensor) -> torch.Tensor:
        """``theta: (n + 3, 2)`` -> Jacobians ``(M, 2, 2)`` at every collocation point.

        >>> from torchppm import BSplineBasis, Domain
        >>> proj = Projector(BSplineBasis(Domain.from_shape(9, 9), (4, 4)), collocation=4)
        >>> proj.jacobians(proj.identity()).shape
        torch.Size([16, 2, 2])
        """
        return self.colloc.jacobians(theta.detach().to(torch.float64).cpu())

    def distortion(self, theta: torch.Tensor, J: Optional[torch.Tensor] = None) -> torch.Tensor:
        """Distortion ``(M,)`` of the map ``theta`` at every collocation point (inf at folds);
        pass its Jacobians ``J`` when already computed.

        >>> from torchppm import BSplineBasis, Domain
        >>> proj = Projector(BSplineBasis(Domain.from_shape(9, 9), (4, 4)), collocation=4)
        >>> proj.distortion(proj.identity()).max().item()
        1.0
        """
        return distortion(self.jacobians(theta) if J is None else J, self.kind)

    def new_state(self, theta: Optional[torch.Tensor] = None) -> ProjectionState:
        """Fresh per-map state: frames from ``theta`` (eq. 27) when it satisfies the bound,
        else ``(1, 0)``; empty active set.

        >>> from torchppm import BSplineBasis, Domain
        >>> proj = Projector(BSplineBasis(Domain.from_shape(9, 9), (4, 4)), collocation=4)
        >>> proj.new_state(proj.identity()).theta_good is not None
        True
        """
        st = ProjectionState(self.colloc.initial())
        if theta is not None:
            th = self._theta(theta, "theta")
            if bool((self.distortion(th) <= self.K_accept).all()):
                self._accept(st, th)
        return st

    def _accept(self, st: ProjectionState, theta: torch.Tensor, J: Optional[torch.Tensor] = None) -> None:
        """``theta`` passed: frames of all of ``Z`` by eq. (27), and it becomes the last good map."""
        JS, _ = similarity_parts(self.jacobians(theta) if J is None else J)
        st.active = self.colloc.with_frames(st.active, JS)
        st.theta_good = theta.detach().clone().to(torch.float64).cpu()

    def _theta(self, theta: torch.Tensor, name: str) -> torch.Tensor:
        t = check_finite(as_tensor(theta, name, dtype=torch.float64), name).detach().cpu()
        p = self.basis.n + 3
        if tuple(t.shape) != (p, 2):
            raise ValueError(f"{name}: expected shape ({p}, 2) (n + 3 stacked parameters), got {tuple(t.shape)}")
        return t

    # ------------------------------------------------------------------ hard handles
    #: a map meets hard handles when ``max_l |f(src_l) - dst_l| <= handle_tol`` (model units)
    handle_tol = 1e-6

    @property
    def hard_socp(self) -> DistortionSOCP:
        """The cone program with hard positional constraints (built on first use)."""
        if getattr(self, "_hard_socp", None) is None:
            self._hard_socp = DistortionSOCP(self.basis, kind=self.kind, K=self.socp.K, delta=self.delta, energy=None,
                                             optimise_affine=self.optimise_affine, positional="hard")
        return self._hard_socp

    def handle_residual(self, theta: torch.Tensor, handles: Tuple[torch.Tensor, torch.Tensor]) -> float:
        """``max_l |f_theta(src_l) - dst_l|`` (model units) of ``theta: (n + 3, 2)``.

        >>> from torchppm import BSplineBasis, Domain
        >>> proj = Projector(BSplineBasis(Domain.from_shape(9, 9), (4, 4)), collocation=4)
        >>> p = torch.tensor([[0.5, 0.5]], dtype=torch.float64)
        >>> proj.handle_residual(proj.identity(), (p, p + torch.tensor([0.25, 0.0], dtype=torch.float64)))
        0.25
        """
        src, dst = _check_handles(handles)
        Phi = self.hard_socp._handle_rows(src.numpy())  # feature rows at src (cached)
        f = Phi @ theta.detach().to(torch.float64).cpu().numpy()
        return float(np.linalg.norm(f - dst.numpy(), axis=1).max())

    # ------------------------------------------------------------------ projection
    @single_blas()   # small host solves: a second OpenBLAS thread only spins
    def project(self, theta_hat: torch.Tensor, state: ProjectionState,
                handles: Optional[Tuple[torch.Tensor, torch.Tensor]] = None,
                slack: float = 0.0, exact: bool = True) -> Tuple[torch.Tensor, ProjectionReport]:
        """Project one map. ``theta_hat: (n + 3, 2)``; returns ``(theta (n + 3, 2), report)``.

        ``state`` (from :meth:`new_state`) is updated in place. On a solver failure the last
        good map of ``state`` is returned (``kept_previous``). See the class doc for an example.

        ``handles = (src, dst)``, ``(L, 2)`` model units: hard positional constraints
        ``f(src_l) = dst_l`` (the paper's positional constraints, eq. 18 with equalities) in the
        projection; the solve is then skipped only when ``theta_hat`` meets them (to
        :attr:`handle_tol`) and the bound, and runs on Clarabel (:attr:`hard_socp`). Raises
        :class:`~torchppm.socp.InfeasibleError` when they conflict with the bound, or when no
        map meeting them passed (never a silent violation).

        ``slack > 0`` (ADMM, no handles): an intermediate projection of an iterative method whose
        last map is projected exactly. The ADMM runs :data:`INEXACT_ITER` iterations from its warm
        start and its answer is returned (``report.inexact``) when its distortion on ``Z`` is at
        most ``K (1 + slack)``; it becomes the state's last good map only when within ``K``.
        Otherwise the projection is the exact one (continued from there).
        ``exact=False`` (with ``slack > 0``): only those capped iterations, for a caller that needs
        a map within the bound rather than the closest one (projected Gauss-Newton candidates):
        their answer is returned when within ``K (1 + slack)``, else the report says
        ``solved=False`` (status ``"capped"``) and ``theta_hat`` comes back.
        """
        t0 = time.perf_counter()
        th = self._theta(theta_hat, "theta_hat")
        if not isinstance(state, ProjectionState):
            raise TypeError(f"state: expected a ProjectionState (Projector.new_state), got {type(state).__name__}")
        hard = None if handles is None else _check_handles(handles)
        slack = check_number(slack, "slack", lo=0.0)
        exact = check_bool(exact, "exact")
        if not exact and not slack > 0:
            raise ValueError(f"exact: False needs slack > 0 (the capped iterations of an intermediate "
                             f"projection), got slack={slack!r}")
        ok, before, D = self._check(th, state, hard)
        if ok:
            return th, ProjectionReport(True, "skipped", 0, len(state.active), before, before,
                                        time.perf_counter() - t0, solver=self.solver)
        from .projection_rounds import solve_rounds

        return solve_rounds(self, th, state, hard, D, before, t0, slack, exact)

    def check(self, theta: torch.Tensor, state: ProjectionState) -> Tuple[bool, float]:
        """Whether ``theta: (n + 3, 2)`` satisfies the bound on all of ``Z`` (no solve), and its max
        distortion there; a map that does is accepted into ``state`` as :meth:`project` would
        (frames by eq. 27, the last good map).

        >>> from torchppm import BSplineBasis, Domain
        >>> proj = Projector(BSplineBasis(Domain.from_shape(9, 9), (4, 4)), K=2.0, collocation=4)
        >>> proj.check(proj.identity(), proj.new_state())
        (True, 1.0)
        """
        th = self._theta(theta, "theta")
        if not isinstance(state, ProjectionState):
            raise TypeError(f"state: expected a ProjectionState (Projector.new_state), got {type(state).__name__}")
        ok, worst, _ = self._check(th, state, None)
        return ok, worst

    def _check(self, th: torch.Tensor, state: ProjectionState,
               hard: Optional[Tuple[torch.Tensor, torch.Tensor]]) -> Tuple[bool, float, torch.Tensor]:
        """``(feasible, max distortion, distortion (M,))`` of a checked ``th`` on ``Z`` (and the
        hard handles met); a feasible map is accepted into ``state``."""
        J = self.jacobians(th)
        D = self.distortion(th, J)
        worst = float(D.max())
        ok = worst <= self.K_accept and (hard is None or self.handle_residual(th, hard) <= self.handle_tol)
        if ok:
            self._accept(state, th, J)
        return ok, worst, D


def _check_handles(handles: Tuple[torch.Tensor, torch.Tensor]) -> Tuple[torch.Tensor, torch.Tensor]:
    """``handles = (src, dst)``: two ``(L, 2)`` point sets of one shape -> float64 CPU tensors."""
    if not isinstance(handles, (tuple, list)) or len(handles) != 2:
        raise TypeError(f"handles: expected a pair (src, dst) of (L, 2) points, got {type(handles).__name__}")
    src = check_points(handles[0], "handles (src)", allow_batch=False).to(torch.float64).cpu()
    dst = check_points(handles[1], "handles (dst)", allow_batch=False).to(torch.float64).cpu()
    if src.shape != dst.shape:
        raise ValueError(f"handles: src {tuple(src.shape)} and dst {tuple(dst.shape)} differ in shape")
    return src, dst


def project_(pmap: PlanarMap, K: float = 3.0, kind: str = "iso", collocation: Union[int, CollocationGrid] = 64,
             projector: Optional[Projector] = None, states: Optional[List[ProjectionState]] = None
             ) -> List[ProjectionReport]:
    """Project a map's coefficients in place onto the certified-distortion set.

    Call it after your own optimiser step (e.g. on coefficients predicted by a network).
    Works per batch item; gradients are not tracked through the projection.

    Args:
        pmap: the map (``B`` items) to change in place.
        K, kind, collocation: as for :class:`Projector` (ignored when ``projector`` is given).
        projector: a reusable :class:`Projector` for ``pmap.basis`` (build once in a loop).
        states: per-item states from :meth:`Projector.new_state`, kept across calls so the
            active set and frames carry over; created (at rest) when omitted.
    Returns:
        one :class:`ProjectionReport` per batch item.

    >>> from torchppm import BSplineBasis, Domain
    >>> pm = PlanarMap(BSplineBasis(Domain.from_shape(9, 9), (4, 4)))
    >>> [r.status for r in project_(pm, K=2.0, collocation=8)]  # the identity is inside
    ['skipped']
    """
    if not isinstance(pmap, PlanarMap):
        raise TypeError(f"pmap: expected a PlanarMap, got {type(pmap).__name__}")
    if projector is not None and not isinstance(projector, Projector):
        raise TypeError(f"projector: expected a Projector, got {type(projector).__name__}")
    proj = projector or Projector(pmap.basis, K=K, kind=kind, collocation=collocation)
    theta = pmap.theta().detach()
    if states is None:
        states = [proj.new_state() for _ in range(theta.shape[0])]
    if len(states) != theta.shape[0]:
        raise ValueError(f"states: one state per batch item is needed ({theta.shape[0]}), got {len(states)}")
    out, reps = [], []
    for b in range(theta.shape[0]):
        t, r = proj.project(theta[b], states[b])
        out.append(t)
        reps.append(r)
    pmap.set_theta(torch.stack(out).to(dtype=pmap.coeffs.dtype, device=pmap.coeffs.device))
    return reps
