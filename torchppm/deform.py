"""Handle-based deformation: the interactive loop of Algorithm 1, and drawing deformed images.

:class:`Deformer` keeps a map ``f`` (a :class:`~torchppm.mapping.PlanarMap`), the collocation
state (active set ``Z'`` and frames, :mod:`torchppm.collocation`) and the ARAP frames between
calls, so calling :meth:`Deformer.solve` again with moved handles continues from the current
map, as in an interactive session. One :meth:`Deformer.step` is one pass of Algorithm 1:

1. evaluate ``D`` on all of ``Z`` (sparse products, closed-form singular values);
2. insert the local maxima above ``K_high`` into ``Z'``, remove the points below ``K_low``;
3. solve the cone program of eq. (18) on ``Z' u Z''`` (:class:`torchppm.socp.DistortionSOCP`);
4. set the map and update the frames with eq. (27) (collocation points and ARAP points).

Handles are in model units (:meth:`Domain.pixel_to_model` converts from pixels).
:meth:`Deformer.certify` certifies the current map on the whole domain with the strategies of
Sec. 4 (:func:`torchppm.certificate.strategies.certify_deformation`);
:func:`torchppm.warp.deform_image` draws the deformed image.
"""
from __future__ import annotations

import logging
import time
from dataclasses import asdict, dataclass
from typing import Any, Dict, List, Optional, Tuple, Union

import numpy as np
import torch

from ._checks import check_int, check_K, check_kind, check_nonneg, check_number, check_points
from ._json import to_jsonable
from .bases import Basis
from .certificate.strategies import certify_deformation
from .collocation import ActiveSet, Collocation, fold_aware_rank, normalized_frames
from .distortion import measure as _distortion
from .distortion import similarity_parts
from .domain import CollocationGrid
from .energies import feature_design
from .mapping import PlanarMap
from .socp import DistortionSOCP, InfeasibleError, PreparedPoints, SolveResult

__all__ = ["Deformer", "StepReport", "check_handles"]

log = logging.getLogger(__name__)


# ============================================================================ reports
@dataclass(frozen=True)
class StepReport:
    """What one step of Algorithm 1 did.

    Attributes:
        step: 1-based index within the current :meth:`Deformer.solve` call.
        active: constrained points ``|Z' u Z''|`` in the solve.
        inserted, removed: active-set changes before the solve.
        status: the solver's status (``'solved'``, ``'max_iterations'``, ...).
        ok: the solver succeeded and the map was updated; ``False``: the previous map was kept.
        iterations: interior-point iterations.
        solve_seconds: solver time; setup_seconds: cone-program assembly time.
        seconds: total wall time of the step (evaluation on ``Z``, update, solve, frames).
        max_distortion: maximum distortion on ``Z`` of the map after the step (the kept map).
        violations: points of ``Z`` with distortion above ``K`` after the step (0 when ``K``
            is ``None``, i.e. unconstrained).
        objective: the solver's objective value (``nan`` if not solved).
        min_det: smallest ``det J`` on ``Z`` after the step.
        moved: largest motion ``|f_new - f_old|`` over ``Z`` in model units (``nan`` if the
            solver failed).

    >>> r = StepReport(1, 16, 0, 0, "max_iterations", False, 50, 0.1, 0.01, 0.2, 2.5, 3,
    ...                float("nan"), 0.4, float("nan"))
    >>> r.as_dict()["moved"] is None, r.as_dict()["status"]
    (True, 'max_iterations')
    """

    step: int
    active: int
    inserted: int
    removed: int
    status: str
    ok: bool
    iterations: int
    solve_seconds: float
    setup_seconds: float
    seconds: float
    max_distortion: float
    violations: int
    objective: float
    min_det: float
    moved: float

    def as_dict(self) -> Dict[str, Any]:
        """JSON-safe dict (:func:`torchppm._json.to_jsonable`: ``inf`` / ``nan`` become ``None``)."""
        return to_jsonable(asdict(self))


# ============================================================================ validation
def check_handles(src: Any, dst: Any, domain: Any) -> Tuple[torch.Tensor, torch.Tensor]:
    """Validate handles ``src, dst: (L, 2)`` in model units.

    ``src`` must be finite and inside the domain, ``L >= 1``, ``dst`` finite with the same
    shape; a source repeated with the same target is merged, with a different target it
    raises. Returns float64 ``(L', 2)`` tensors.

    >>> from torchppm import Domain
    >>> s, q = check_handles([[0.1, 0.2], [0.1, 0.2]], [[0.3, 0.2], [0.3, 0.2]], Domain.from_shape(8, 8))
    >>> s.tolist(), q.tolist()
    ([[0.1, 0.2]], [[0.3, 0.2]])
    """
    if src is None or dst is None:
        raise ValueError("src: handles are needed (src and dst, (L, 2) model units)")
    s = check_points(src, "src", allow_batch=False)
    q = check_points(dst, "dst", allow_batch=False)
    if s.shape[0] == 0:
        raise ValueError("src: no handles given (expected (L, 2) with L >= 1)")
    if s.shape != q.shape:
        raise ValueError(f"dst: expected the shape of src {tuple(s.shape)}, got {tuple(q.shape)}")
    inside = domain.contains(s)
    if not bool(inside.all()):
        bad = torch.nonzero(~inside, as_tuple=True)[0].tolist()
        raise ValueError(f"src: handles {bad} lie outside the domain (model units, extent {domain.extent})")
    # repeated sources (exactly equal coordinates, found by sorting: O(L log L), no distance
    # round-off): merge identical pairs, reject conflicting targets
    L = s.shape[0]
    _, inv = torch.unique(s, dim=0, return_inverse=True)
    idx = torch.arange(L)
    first = torch.full((int(inv.max()) + 1,), L, dtype=torch.long).scatter_reduce(0, inv, idx, "amin")[inv]
    differs = (q - q[first]).abs().amax(dim=1) > 1e-9
    if bool(differs.any()):
        j = int(torch.nonzero(differs, as_tuple=True)[0][0])
        raise ValueError(f"dst: source handle {int(first[j])} and {j} coincide but have different targets")
    keep = first == idx
    return s[keep].contiguous(), q[keep].contiguous()


def _report(index: int, active: int, state: ActiveSet, K: Optional[float], res: SolveResult, J: torch.Tensor,
            D: torch.Tensor, moved: float, seconds: float) -> StepReport:
    """The :class:`StepReport` of a step that ended with Jacobians ``J`` and distortion ``D`` on ``Z``."""
    det = J[:, 0, 0] * J[:, 1, 1] - J[:, 0, 1] * J[:, 1, 0]
    viol = 0 if K is None else int((D > K).sum())
    rep = StepReport(step=index, active=active, inserted=state.inserted if K else 0,
                     removed=state.removed if K else 0, status=res.status, ok=bool(res.ok),
                     iterations=int(res.iterations), solve_seconds=float(res.seconds),
                     setup_seconds=float(res.setup_seconds), seconds=seconds,
                     max_distortion=float(D.max()), violations=viol, objective=float(res.objective),
                     min_det=float(det.min()), moved=moved)
    log.info("step %d: active %d (+%d -%d) status %s, %d it, %.3fs; max D on Z %.4g (%d > K), moved %.3g",
             rep.step, rep.active, rep.inserted, rep.removed, rep.status, rep.iterations,
             rep.seconds, rep.max_distortion, rep.violations, moved)
    return rep


# ============================================================================ the map on Z
def _collocation(basis: Basis, collocation: Union[int, CollocationGrid, Collocation], **kw: Any) -> Collocation:
    """The :class:`Collocation` of ``Z``: given, or built from a grid or a side count."""
    if isinstance(collocation, Collocation):
        if collocation.basis is not basis:
            raise ValueError("collocation: built for a different basis")
        return collocation
    if isinstance(collocation, CollocationGrid):
        return Collocation(basis, grid=collocation, **kw)
    return Collocation(basis, n=collocation, **kw)


class _MapOnZ:
    """The current map of a :class:`Deformer` and what Algorithm 1 keeps of it on ``Z``: the
    ``(J, D)`` cache, the active set with its frames (eq. 27), the ARAP frames (eq. 33), and
    snapshots to restore them."""

    def __init__(self, basis: Basis, collocation: Collocation, kind: str, pmap: Optional[PlanarMap],
                 arap_points: Optional[torch.Tensor]) -> None:
        self.basis, self.collocation, self.kind = basis, collocation, kind
        # feature rows at all of Z, evaluated once by the collocation
        Phi, Fx, Fy = collocation.features
        self._Zp = PreparedPoints(collocation.points, Fx, Fy)
        self._Phi_Z = Phi
        self._arap_F = None if arap_points is None else feature_design(basis, arap_points)
        if pmap is None:
            pmap = PlanarMap(basis)
        elif not isinstance(pmap, PlanarMap) or pmap.basis is not basis or pmap.batch_size != 1:
            raise ValueError("pmap: expected a PlanarMap with batch size 1 over the same basis")
        self.pmap = pmap
        self.state: ActiveSet = collocation.initial()
        self.arap_frames: Optional[torch.Tensor] = None
        if arap_points is not None and int(arap_points.shape[0]):
            self.arap_frames = torch.zeros(int(arap_points.shape[0]), 2, dtype=torch.float64)
            self.arap_frames[:, 0] = 1.0
        self._cache: Optional[Tuple[torch.Tensor, torch.Tensor]] = None  # (J, D) of pmap on Z
        if bool((pmap.theta().detach() != PlanarMap(basis).theta()).any()):
            self._reset_frames_from_map()  # eq. (27) from the given starting map

    def _eval(self, theta: Optional[torch.Tensor] = None) -> Tuple[torch.Tensor, torch.Tensor]:
        """``(J (M, 2, 2), D (M,))`` of ``theta`` (default the current map) on ``Z``."""
        if theta is None and self._cache is not None:
            return self._cache
        th = self.pmap.theta().detach()[0] if theta is None else theta
        J = self.collocation.jacobians(th)
        D = _distortion(J, self.kind)
        if theta is None:
            self._cache = (J, D)
        return J, D

    def _arap_JS(self, theta: torch.Tensor) -> torch.Tensor:
        """``J_S`` (eq. 19) of ``theta: (n + 3, 2)`` at the ARAP points, ``(R, 2)``."""
        _, Fx, Fy = self._arap_F
        th = theta.detach().to(torch.float64).cpu().numpy()
        J = torch.from_numpy(np.stack([Fx @ th, Fy @ th], axis=-1))  # J[:, i, j] = d f_i / d x_j
        return similarity_parts(J)[0]

    def distortion(self) -> torch.Tensor:
        """``(M,)`` distortion of the current map on ``Z`` (``inf`` at folds)."""
        return self._eval()[1].clone()

    def _reset_frames_from_map(self) -> None:
        J, _ = self._eval()
        JS, _ = similarity_parts(J)
        self.state = self.collocation.with_frames(self.state, JS)
        if self.arap_frames is not None:
            self.arap_frames = normalized_frames(self._arap_JS(self.pmap.theta().detach()[0]), self.arap_frames)

    def _snapshot(self) -> Tuple[Any, ...]:
        th = self.pmap.theta().detach().clone()
        af = None if self.arap_frames is None else self.arap_frames.clone()
        return th, self.state, af, self._cache

    def _restore(self, snap: Tuple[Any, ...]) -> None:
        th, state, af, cache = snap
        self.pmap.set_theta(th)
        self.state, self.arap_frames, self._cache = state, af, cache

    def _set(self, theta: torch.Tensor) -> None:
        """Set the map to ``theta: (n + 3, 2)`` and refresh the cache and frames (eq. 27)."""
        self.pmap.set_theta(theta.unsqueeze(0).to(self.pmap.coeffs.dtype))
        self._cache = None
        self._reset_frames_from_map()

    def _max_motion(self, dtheta: torch.Tensor) -> float:
        """Max over ``Z`` of ``|f_1 - f_0|`` (model units) for ``dtheta = theta_1 - theta_0``."""
        v = self._Phi_Z @ dtheta.detach().cpu().numpy()
        return float(np.linalg.norm(v, axis=1).max())


# ============================================================================ Deformer
class Deformer(_MapOnZ):
    """Interactive handle deformation with distortion bounds (paper Algorithm 1).

    Args:
        basis: the basis of the map (B-splines, Gaussians, TPS, ...).
        K: distortion bound on the collocation points (``>= 1``); ``None`` solves without
            distortion constraints (the paper's "unconstrained" figures).
        kind: ``"iso"`` (eqs. 23, 26) or ``"conf"`` (eq. 28).
        energy: regulariser ``"arap"`` (eq. 33), ``"biharmonic"`` (eq. 31),
            ``"arap+biharmonic"`` or ``None``; weight ``lam``.
        delta: conformal lower bound on ``sigma`` (eq. 28b); solver default when ``None``.
        collocation: points per side of ``Z`` (paper: 200), a :class:`CollocationGrid` or a
            prepared :class:`~torchppm.collocation.Collocation`.
        positional: ``"soft"`` (energy, always feasible) or ``"hard"`` (equalities; may be
            infeasible: :class:`InfeasibleError`).
        positional_energy: ``"norm"`` (eq. 29) or ``"quadratic"``.
        K_high, K_low: activation thresholds (default ``0.1 + 0.9 K``, ``0.5 + 0.5 K``).
        n_always: size of the always-active farthest-point set ``Z''``.
        max_steps: steps per :meth:`solve`.
        margin: the solver enforces ``1 + (K - 1)(1 - margin)`` so that the check
            ``D <= K`` on ``Z`` passes despite interior-point tolerances.
        tol: :meth:`solve` stops once a step that satisfies the bound moves the map by at most
            ``tol`` (model units, max over ``Z``): the frames (eq. 27) and the ARAP frames make
            the steps a local-global iteration that keeps improving the map. ``tol=inf`` stops
            at the first step whose map satisfies the bound on ``Z``.
        pmap: optional starting map (default the identity) over ``basis``, ``B = 1``; it is
            updated in place by every step.
        seed: seed of the farthest-point set.
        **socp_kwargs: passed to :class:`~torchppm.socp.DistortionSOCP` (e.g. ``arap_points``,
            ``optimise_affine``, ``solver_settings``, ``lam_bh``).

    Attributes:
        pmap: the current map (``B = 1``).
        collocation: the :class:`Collocation` of ``Z``.
        state: the current :class:`ActiveSet` (active indices and frames on ``Z``).
        arap_frames: ``(R, 2)`` frames at the ARAP points (or ``None``).
        reports: :class:`StepReport` list of the last :meth:`solve`.
        converged: the last :meth:`solve` returned a map it computed with ``D <= K`` on all
            of ``Z`` (see :meth:`solve`).
        stationary: its last step moved the map by at most ``tol``.
        kept_previous: it restored an earlier map that satisfied the bound.

    >>> from torchppm import BSplineBasis, Domain
    >>> d = Deformer(BSplineBasis(Domain.from_shape(16, 16), (5, 5)), K=2.0, collocation=12)
    >>> src = torch.tensor([[0.2, 0.2], [0.8, 0.8]], dtype=torch.float64)
    >>> pm = d.solve(src, src + torch.tensor([[0.0, 0.0], [0.05, 0.0]], dtype=torch.float64))
    >>> d.converged, bool(d.distortion().max() <= 2.0), bool((pm(src)[1] - src[1] - 0.05).abs()[0] < 1e-6)
    (True, True, True)
    """

    def __init__(self, basis: Basis, K: Optional[float] = 3.0, kind: str = "iso",
                 energy: Optional[str] = "arap", lam: float = 1e-2, delta: Optional[float] = None,
                 collocation: Union[int, CollocationGrid, Collocation] = 200, positional: str = "soft",
                 positional_energy: str = "norm", K_high: Optional[float] = None,
                 K_low: Optional[float] = None, n_always: int = 16, max_steps: int = 20,
                 margin: float = 1e-4, tol: float = 1e-4, pmap: Optional[PlanarMap] = None,
                 seed: int = 0, **socp_kwargs: Any) -> None:
        if not isinstance(basis, Basis):
            raise TypeError(f"basis: expected a torchppm basis, got {type(basis).__name__}")
        self.basis = basis
        self.kind = check_kind(kind)
        self.max_steps = check_int(max_steps, "max_steps", lo=1)
        self.margin = check_number(margin, "margin", lo=0.0)
        if self.margin >= 1.0:
            raise ValueError(f"margin: expected 0 <= margin < 1, got {margin!r}")
        self.tol = check_nonneg(tol, "tol", allow_inf=True)  # inf: stop at the first map within the bound
        self.collocation = _collocation(basis, collocation, K_high=K_high, K_low=K_low,
                                        n_always=n_always, seed=seed)
        self._K: Optional[float] = None if K is None else check_K(K, "K")
        # Clarabel's reduced-accuracy "almost solved" is accepted by default: every step is
        # checked against D <= K on all of Z afterwards, so an inaccurate solve cannot pass
        socp_kwargs.setdefault("accept_almost", True)
        self._socp_args = dict(kind=kind, delta=delta, energy=energy, lam=lam, positional=positional,
                               positional_energy=positional_energy, **socp_kwargs)
        self.socp = self._make_socp()
        self.delta = self.socp.delta
        self.reports: List[StepReport] = []
        self.converged = self.stationary = self.kept_previous = False
        self._last_handles: Optional[Tuple[torch.Tensor, torch.Tensor]] = None
        _MapOnZ.__init__(self, basis, self.collocation, self.kind, pmap, self.socp.arap_points)

    # ------------------------------------------------------------------ configuration
    @property
    def K(self) -> Optional[float]:
        """The bound enforced on the collocation points (``None``: unconstrained)."""
        return self._K

    @K.setter
    def K(self, value: Optional[float]) -> None:
        new = None if value is None else check_K(value, "K")
        if new != self._K:
            self._K = new
            # reuse what does not depend on K (the biharmonic quadrature, the ARAP points)
            for name in ("Q", "arap_points"):
                if getattr(self.socp, name) is not None:
                    self._socp_args[name] = getattr(self.socp, name)
            self.socp = self._make_socp()

    @property
    def K_solver(self) -> float:
        """The bound given to the cone program (slightly below ``K``, see ``margin``)."""
        if self._K is None:
            return 3.0  # unused: no constrained points
        return 1.0 + (self._K - 1.0) * (1.0 - self.margin)

    def _make_socp(self) -> DistortionSOCP:
        return DistortionSOCP(self.basis, K=self.K_solver, **self._socp_args)

    def active_points(self) -> torch.Tensor:
        """``(k, 2)`` model-unit points of ``Z' u Z''`` (what the next solve constrains)."""
        if self._K is None:
            return torch.zeros(0, 2, dtype=torch.float64)
        return self.collocation.points[self.collocation.constrained(self.state)]

    # ------------------------------------------------------------------ Algorithm 1
    def passes(self, D: Optional[torch.Tensor] = None) -> bool:
        """Whether the current map (or the field ``D: (M,)``) satisfies ``D <= K`` on all of ``Z``."""
        if self._K is None:
            return True
        D = self._eval()[1] if D is None else D
        return bool((D <= self._K).all())

    def step(self, src: Any, dst: Any, _index: int = 1) -> Tuple[PlanarMap, StepReport]:
        """One step of Algorithm 1 for handles ``src -> dst`` (``(L, 2)`` model units).

        Frames: after a step whose map satisfies ``D <= K`` on all of ``Z`` every frame is set
        by eq. (27) from that map; after a step that still violates the bound somewhere the
        frames stay those of the last map that passed, so the next cone program keeps that
        map feasible (with soft handles a solution always exists). The ARAP frames (eq. 33)
        always follow the newest map (``J_S / |J_S|`` is the closest rotation).

        Returns the (updated or, on solver failure, unchanged) map and a :class:`StepReport`.

        Raises:
            InfeasibleError: hard positional constraints conflict with the bound; the map,
                the active set and the frames are left as they were.
        """
        t0 = time.perf_counter()
        s, q = check_handles(src, dst, self.basis.domain)
        coll = self.collocation
        J, D = self._eval()
        old_state = self.state
        if self._K is None:
            idx = torch.zeros(0, dtype=torch.long)
            state = old_state
        else:
            # removal only from a map that satisfies the bound: while it is violated the solves
            # (with the frames of the last passing map) form a cutting-plane sequence
            state = coll.update(old_state, D, self._K, rank=fold_aware_rank(J, D), remove=self.passes(D))
            idx = coll.constrained(state)
        try:
            res: SolveResult = self.socp.solve(self._Zp.subset(idx), state.frames[idx], src=s, dst=q,
                                               arap_frames=self.arap_frames)
        except InfeasibleError:
            log.warning("Deformer.step: hard positional constraints infeasible; keeping the previous map")
            raise
        moved = float("nan")
        if res.ok:
            theta = res.theta.to(torch.float64)
            Jn, Dn = self._eval(theta)
            if self.passes(Dn):
                JSn, _ = similarity_parts(Jn)
                state = coll.with_frames(state, JSn)  # eq. (27) on all of Z
            if self.arap_frames is not None:
                self.arap_frames = normalized_frames(self._arap_JS(theta), self.arap_frames)  # eq. (27) at r_s
            moved = self._max_motion(theta - self.pmap.theta().detach()[0].to(torch.float64))
            self.pmap.set_theta(theta.unsqueeze(0).to(self.pmap.coeffs.dtype))
            self._cache = (Jn, Dn)
        else:
            log.warning("Deformer.step: solver status %r; keeping the previous map", res.status)
            Jn, Dn = J, D
        self.state = state
        rep = _report(int(_index), int(idx.numel()), state, self._K, res, Jn, Dn, moved, time.perf_counter() - t0)
        return self.pmap, rep

    def solve(self, src: Any, dst: Any) -> PlanarMap:
        """Steps of Algorithm 1 until the map satisfies ``D <= K`` on all of ``Z`` and has
        stopped moving (a step moves it by at most ``tol``), or ``max_steps``.

        Warm start: the active set, the frames and the map carry over from previous calls.
        With ``K=None`` only the motion criterion applies (the ARAP frames make the steps a
        local-global iteration). Sets :attr:`reports`, :attr:`converged` and
        :attr:`stationary` (the last step moved the map by at most ``tol``).

        If the steps end with a map that violates the bound on ``Z`` (``max_steps`` reached or a
        solver failure), the last map that satisfied it is restored (:attr:`kept_previous`):
        a step of this call if one passed (then ``converged`` is ``True``), else the map from
        before the call (``converged`` is ``False``; the grown active set is kept, so calling
        again continues). ``converged`` is ``True`` only for a map computed by this call that
        satisfies ``D <= K`` on all of ``Z`` (always, for ``K=None``, unless the solver failed).

        Raises:
            InfeasibleError: hard positional constraints conflict with the bound (in any step);
                the map, the active set and the frames are restored to those before the call.
        """
        s, q = check_handles(src, dst, self.basis.domain)
        self._last_handles = (s, q)
        self.reports = []
        self.converged = False
        self.stationary = False
        self.kept_previous = False
        good = self.pmap.theta().detach()[0].clone() if self.passes() else None
        good_here = False  # whether ``good`` comes from a step of this call
        snapshot = self._snapshot()
        for k in range(1, self.max_steps + 1):
            try:
                _, rep = self.step(s, q, _index=k)
            except InfeasibleError:
                self._restore(snapshot)  # the map, active set and frames from before this call
                raise
            self.reports.append(rep)
            if not rep.ok:
                break
            ok = self._K is None or rep.violations == 0
            if ok:
                good, good_here = self.pmap.theta().detach()[0].clone(), True
            if ok and rep.moved <= self.tol:
                self.stationary = True
                break
        self.converged = self.passes() and any(r.ok for r in self.reports)
        if not self.passes() and good is not None:
            log.warning("Deformer.solve: the last map violates D <= %s on Z (max %.4g); restoring the last "
                        "map that satisfied it%s", self._K, float(self._eval()[1].max()),
                        "" if good_here else " (from before this call)")
            self._set(good)
            self.kept_previous = True
            self.converged = good_here and self.passes()
        if not self.converged:
            log.warning("Deformer.solve: not converged after %d steps (max D on Z %.4g, K %s, status %s)",
                        len(self.reports), float(self._eval()[1].max()), self._K, self.reports[-1].status)
        return self.pmap

    # ------------------------------------------------------------------ certification
    @property
    def last_handles(self) -> Optional[Tuple[torch.Tensor, torch.Tensor]]:
        """``(src, dst)`` of the last :meth:`solve` (validated, model units), or ``None``."""
        return self._last_handles

    def certify(self, K_max: Optional[float] = None, strategy: Optional[int] = None,
                method: str = "local", max_rounds: int = 3, **kw: Any):
        """Certify the current map on the whole domain with strategy 1, 2 or 3 of paper Sec. 4:
        :func:`~torchppm.certificate.strategies.certify_deformation` (its docstring has the
        arguments). Strategy 3 sets :attr:`K` and re-solves with :attr:`last_handles`.

        Returns a :class:`torchppm.certificate.Certificate`.
        """
        return certify_deformation(self, K_max=K_max, strategy=strategy, method=method,
                                   max_rounds=max_rounds, **kw)
