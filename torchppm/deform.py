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

:func:`deform_image` draws the deformed image: output pixel ``y`` shows the source at
``f^-1(y)`` (Newton inverse), transparent where ``y`` is not in ``f(Omega)``.
"""
from __future__ import annotations

import logging
import math
import time
from dataclasses import asdict, dataclass
from typing import Any, Dict, List, Optional, Tuple, Union

import numpy as np
import torch
import torch.nn.functional as F

from ._checks import check_K, check_points
from .bases import Basis
from .collocation import ActiveSet, Collocation, fold_aware_rank, normalized_frames
from .distortion import measure as _distortion
from .distortion import similarity_parts
from .domain import CollocationGrid
from .energies import feature_design
from .images import as_image_batch
from .mapping import PlanarMap, evaluate
from .socp import DistortionSOCP, InfeasibleError, PreparedPoints, SolveResult

__all__ = ["Deformer", "StepReport", "InfeasibleError", "deform_image", "check_handles"]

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
        """JSON-safe dict (``inf`` / ``nan`` as strings)."""
        out = asdict(self)
        for k, v in out.items():
            if isinstance(v, float) and not math.isfinite(v):
                out[k] = str(v)
        return out


# ============================================================================ validation
def check_handles(src: Any, dst: Any, domain: Any) -> Tuple[torch.Tensor, torch.Tensor]:
    """Validate handles ``src, dst: (L, 2)`` in model units.

    ``src`` must be finite and inside the domain, ``L >= 1``, ``dst`` finite with the same
    shape; a source repeated with the same target is merged, with a different target it
    raises. Returns float64 ``(L', 2)`` tensors.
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
    # repeated sources: merge identical pairs, reject conflicting targets
    tol = 1e-12
    ds = torch.cdist(s, s) <= tol
    dq = torch.cdist(q, q) <= 1e-9
    if bool((ds & ~dq).any()):
        i, j = torch.nonzero(ds & ~dq, as_tuple=True)
        raise ValueError(f"dst: source handle {int(i[0])} and {int(j[0])} coincide but have different targets")
    first = torch.argmax(ds.to(torch.int8), dim=1)  # index of the first equal source
    keep = first == torch.arange(s.shape[0])
    return s[keep].contiguous(), q[keep].contiguous()


# ============================================================================ Deformer
class Deformer:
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
    """

    def __init__(self, basis: Basis, K: Optional[float] = 3.0, kind: str = "iso",
                 energy: Optional[str] = "arap", lam: float = 1e-2, delta: Optional[float] = None,
                 collocation: Union[int, CollocationGrid, Collocation] = 200, positional: str = "soft",
                 positional_energy: str = "norm", K_high: Optional[float] = None,
                 K_low: Optional[float] = None, n_always: int = 16, max_steps: int = 20,
                 margin: float = 1e-4, tol: float = 1e-4, pmap: Optional[PlanarMap] = None,
                 seed: int = 0, **socp_kwargs: Any) -> None:
        if not isinstance(basis, Basis):
            raise ValueError(f"basis: expected a torchppm basis, got {type(basis).__name__}")
        if kind not in ("iso", "conf"):
            raise ValueError(f"kind: expected 'iso' or 'conf', got {kind!r}")
        if isinstance(max_steps, bool) or not isinstance(max_steps, (int, np.integer)) or int(max_steps) < 1:
            raise ValueError(f"max_steps: expected an integer >= 1, got {max_steps!r}")
        if not (0.0 <= float(margin) < 1.0):
            raise ValueError(f"margin: expected 0 <= margin < 1, got {margin!r}")
        if not float(tol) >= 0.0:
            raise ValueError(f"tol: expected a number >= 0 (inf: stop at the first map within the bound), got {tol!r}")
        self.basis = basis
        self.kind = kind
        self.max_steps = int(max_steps)
        self.margin = float(margin)
        self.tol = float(tol)
        if isinstance(collocation, Collocation):
            if collocation.basis is not basis:
                raise ValueError("collocation: built for a different basis")
            self.collocation = collocation
        elif isinstance(collocation, CollocationGrid):
            self.collocation = Collocation(basis, grid=collocation, K_high=K_high, K_low=K_low,
                                           n_always=n_always, seed=seed)
        else:
            self.collocation = Collocation(basis, n=collocation, K_high=K_high, K_low=K_low,
                                           n_always=n_always, seed=seed)
        self._K: Optional[float] = None if K is None else check_K(K, "K")
        # Clarabel's reduced-accuracy "almost solved" is accepted by default: every step is
        # checked against D <= K on all of Z afterwards, so an inaccurate solve cannot pass
        socp_kwargs.setdefault("accept_almost", True)
        self._socp_args = dict(kind=kind, delta=delta, energy=energy, lam=lam, positional=positional,
                               positional_energy=positional_energy, **socp_kwargs)
        self.socp = self._make_socp()
        self.delta = self.socp.delta
        # feature rows at all of Z, evaluated once by the collocation
        Phi, Fx, Fy = self.collocation.features
        self._Zp = PreparedPoints(self.collocation.points, Fx, Fy)
        self._Phi_Z = Phi
        self._arap_F = None if self.socp.arap_points is None else feature_design(basis, self.socp.arap_points)
        if pmap is None:
            pmap = PlanarMap(basis)
        elif not isinstance(pmap, PlanarMap) or pmap.basis is not basis or pmap.batch_size != 1:
            raise ValueError("pmap: expected a PlanarMap with batch size 1 over the same basis")
        self.pmap = pmap
        self.state: ActiveSet = self.collocation.initial()
        R = 0 if self.socp.arap_points is None else int(self.socp.arap_points.shape[0])
        self.arap_frames: Optional[torch.Tensor] = None
        if R:
            self.arap_frames = torch.zeros(R, 2, dtype=torch.float64)
            self.arap_frames[:, 0] = 1.0
        self.reports: List[StepReport] = []
        self.converged = False
        self.stationary = False
        self.kept_previous = False
        self._cache: Optional[Tuple[torch.Tensor, torch.Tensor]] = None  # (J, D) of pmap on Z
        if bool((pmap.theta().detach() != PlanarMap(basis).theta()).any()):
            self._reset_frames_from_map()  # eq. (27) from the given starting map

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
            old = self.socp
            # reuse what does not depend on K (the biharmonic quadrature, the ARAP points)
            if old.Q is not None:
                self._socp_args["Q"] = old.Q
            if old.arap_points is not None:
                self._socp_args["arap_points"] = old.arap_points
            self.socp = self._make_socp()

    @property
    def K_solver(self) -> float:
        """The bound given to the cone program (slightly below ``K``, see ``margin``)."""
        if self._K is None:
            return 3.0  # unused: no constrained points
        return 1.0 + (self._K - 1.0) * (1.0 - self.margin)

    def _make_socp(self) -> DistortionSOCP:
        return DistortionSOCP(self.basis, K=self.K_solver, **self._socp_args)

    # ------------------------------------------------------------------ evaluation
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
        gx, gy = Fx @ th, Fy @ th  # (u_x, v_x), (u_y, v_y)
        JS = np.stack([0.5 * (gx[:, 0] + gy[:, 1]), 0.5 * (gy[:, 0] - gx[:, 1])], axis=1)
        return torch.from_numpy(JS)

    def distortion(self) -> torch.Tensor:
        """``(M,)`` distortion of the current map on ``Z`` (``inf`` at folds)."""
        return self._eval()[1].clone()

    def active_points(self) -> torch.Tensor:
        """``(k, 2)`` model-unit points of ``Z' u Z''`` (what the next solve constrains)."""
        if self._K is None:
            return torch.zeros(0, 2, dtype=torch.float64)
        return self.collocation.points[self.collocation.constrained(self.state)]

    def _reset_frames_from_map(self) -> None:
        J, _ = self._eval()
        JS, _ = similarity_parts(J)
        self.state = self.collocation.with_frames(self.state, JS)
        if self.arap_frames is not None:
            self.arap_frames = normalized_frames(self._arap_JS(self.pmap.theta().detach()[0]), self.arap_frames)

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
        det = Jn[:, 0, 0] * Jn[:, 1, 1] - Jn[:, 0, 1] * Jn[:, 1, 0]
        viol = 0 if self._K is None else int((Dn > self._K).sum())
        rep = StepReport(step=int(_index), active=int(idx.numel()), inserted=state.inserted if self._K else 0,
                         removed=state.removed if self._K else 0, status=res.status, ok=bool(res.ok),
                         iterations=int(res.iterations), solve_seconds=float(res.seconds),
                         setup_seconds=float(res.setup_seconds), seconds=time.perf_counter() - t0,
                         max_distortion=float(Dn.max()), violations=viol, objective=float(res.objective),
                         min_det=float(det.min()), moved=moved)
        log.info("step %d: active %d (+%d -%d) status %s, %d it, %.3fs; max D on Z %.4g (%d > K), moved %.3g",
                 rep.step, rep.active, rep.inserted, rep.removed, rep.status, rep.iterations,
                 rep.seconds, rep.max_distortion, rep.violations, moved)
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

    # ------------------------------------------------------------------ certification
    def certify(self, K_max: Optional[float] = None, strategy: Optional[int] = None,
                method: str = "local", max_rounds: int = 3, **kw: Any):
        """Certify the current map on the whole domain (paper Sec. 4, :mod:`torchppm.certificate`).

        Args:
            K_max: the distortion bound wanted everywhere (strategies 2 and 3).
            strategy: 1 -- certify the current map at the current ``K`` on a dense grid
                (automatic fill distance, or ``h=`` in ``kw``; bound (11) / (13));
                2 -- compute the fill distance that certifies ``K_max`` from ``K`` (eq. 14 / 15)
                with the current map's modulus, and certify on that grid;
                3 -- compute the bound ``K`` to enforce on the points for ``K_max`` at the
                collocation fill distance (eq. 16 / 17), set :attr:`K` to it, re-solve with the
                last handles and certify at that fill distance. The modulus depends on the
                coefficients, so this repeats (up to ``max_rounds``) while the re-solved map's
                modulus asks for a smaller ``K``.
                Default: 1 without ``K_max``, 2 with it.
            method: ``"local"`` (B-spline local bound, fallback to the paper's) or ``"paper"``
                (eq. 9); used for the modulus of strategies 2 and 3 and by ``certify``.
            **kw: passed to :func:`torchppm.certificate.certify` (``h``, ``max_points``,
                ``device``, ``boundary``).
        Returns:
            a :class:`torchppm.certificate.Certificate` (``certified`` says whether a bound was
            proven; with ``K_max``, compare ``k_max <= K_max``).
        Raises:
            ValueError: bad arguments, or a strategy that cannot reach ``K_max`` (the reason).
        """
        from . import certificate as C

        if strategy is None:
            strategy = 1 if K_max is None else 2
        if strategy not in (1, 2, 3):
            raise ValueError(f"strategy: expected 1, 2 or 3, got {strategy!r}")
        if method not in ("local", "paper"):
            raise ValueError(f"method: expected 'local' or 'paper', got {method!r}")
        if strategy in (2, 3):
            if K_max is None:
                raise ValueError(f"K_max: strategy {strategy} needs the wanted global bound K_max")
            K_max = check_K(K_max, "K_max")
        kind_kw: Dict[str, Any] = dict(kind=self.kind, method=method)
        if self.kind == "conf":
            kind_kw["delta"] = self.delta
        if strategy == 3:
            return self._certify_strategy3(C, K_max, int(max_rounds), kind_kw, kw)
        K = self._certify_K()
        dom = self.basis.domain
        if strategy == 1:
            return C.certify(self.pmap, dom, K=K, **kind_kw, **kw)
        if "h" in kw:
            raise ValueError("h: strategy 2 computes the fill distance itself; use strategy 1 to give h")
        mod = self._modulus(C, method)
        r = C.strategy2(K, K_max, mod, kind=self.kind, delta=self.delta if self.kind == "conf" else None)
        if not r.ok:
            raise ValueError(f"K_max: strategy 2 cannot reach {K_max:g} from K={K:g}: {r.reason}")
        h = float(r.value)
        if not math.isfinite(h):  # affine map: any grid certifies
            h = self.collocation.fill_distance
        log.info("certify: strategy 2, K=%g, K_max=%g -> h=%.4g", K, K_max, h)
        return C.certify(self.pmap, dom, K=K, h=h, **kind_kw, **kw)

    def _certify_K(self) -> float:
        """``K`` for the certificate: the enforced bound, or for ``K=None`` the measured maximum."""
        if self._K is not None:
            return self._K
        D = float(self._eval()[1].max())
        return D if math.isfinite(D) else 1.0

    def _modulus(self, C: Any, method: str):
        """The modulus of ``Sigma``, ``sigma`` of the current map (local or eq. 9)."""
        from .bases import BSplineBasis

        c = self.pmap.coeffs.detach().to(torch.float64)
        if method == "local" and isinstance(self.basis, BSplineBasis):
            return C.local_modulus(self.basis, c)[0]
        if not self.basis.has_modulus:
            raise ValueError(f"basis: no gradient modulus is known for basis {self.basis.name!r}")
        return C.paper_modulus(self.basis, c)[0]

    def _certify_strategy3(self, C: Any, K_max: float, max_rounds: int, kind_kw: Dict[str, Any],
                           kw: Dict[str, Any]):
        if self._last_handles is None:
            raise ValueError("src: strategy 3 re-solves with the last handles; call solve() first")
        if "h" in kw:
            raise ValueError("h: strategy 3 certifies at the collocation fill distance")
        h = self.collocation.fill_distance
        delta = self.delta if self.kind == "conf" else None
        cert = None
        for rnd in range(max(1, max_rounds)):
            r = C.strategy3(K_max, h, self._modulus(C, kind_kw["method"]), kind=self.kind, delta=delta)
            if not r.ok:
                raise ValueError(f"K_max: strategy 3 cannot reach {K_max:g} at the collocation fill "
                                 f"distance h={h:.4g}: {r.reason}; use a finer collocation grid")
            K_pts = float(r.value)
            if cert is not None and not K_pts < self._K:
                break  # the modulus of the re-solved map asks for no smaller K: no progress
            log.info("certify: strategy 3 round %d, K_max=%g, h=%.4g -> K=%.6g", rnd + 1, K_max, h, K_pts)
            self.K = K_pts
            self.solve(*self._last_handles)
            cert = C.certify(self.pmap, self.basis.domain, K=self._K, h=h, **kind_kw, **kw)
            if cert.certified and cert.k_max <= K_max:
                break
        return cert

    _last_handles: Optional[Tuple[torch.Tensor, torch.Tensor]] = None


# ============================================================================ images
def _inverse(pmap: PlanarMap, pts: torch.Tensor, tol: float, quick: int = 2, max_iter: int = 60
             ) -> Tuple[torch.Tensor, torch.Tensor]:
    """``f^-1`` of ``pts: (B, N, 2)`` -> ``(x (B, N, 2), residual (B, N))`` float64.

    A short run of :meth:`PlanarMap.inverse` on every point (its coarse-grid start), then damped
    Newton steps on the points that have not converged only, so the cost follows the hard
    points (mostly those outside ``f(Omega)``, which never converge) instead of ``max_iter``
    passes over the whole image.
    """
    dt = pmap.coeffs.dtype
    with torch.no_grad():
        x, res = pmap.inverse(pts.to(dt), max_iter=quick, return_residual=True)
        x, res = x.to(torch.float64).clone(), res.to(torch.float64).clone()
        c = pmap.coeffs.detach().to(torch.float64)
        a = pmap.affine.detach().to(torch.float64)
        lim = 0.1 * pmap.domain.diameter
        for b in range(x.shape[0]):
            act = torch.nonzero(~(res[b] <= tol), as_tuple=True)[0]
            for _ in range(max_iter):
                if act.numel() == 0:
                    break
                xb, yb = x[b, act], pts[b, act].to(torch.float64)
                fx, J = evaluate(pmap.basis, c[b:b + 1], a[b:b + 1], xb, jacobian=True)
                r, J = fx[0] - yb, J[0]
                det = J[:, 0, 0] * J[:, 1, 1] - J[:, 0, 1] * J[:, 1, 0]
                ok = det.abs() > 1e-14
                adj = torch.stack([torch.stack([J[:, 1, 1], -J[:, 0, 1]], -1),
                                   torch.stack([-J[:, 1, 0], J[:, 0, 0]], -1)], -2)
                step = torch.einsum("nij,nj->ni", adj, r) / torch.where(ok, det, torch.ones_like(det)).unsqueeze(-1)
                step = torch.where(ok.unsqueeze(-1), step, r)
                sn = torch.linalg.vector_norm(step, dim=-1, keepdim=True)
                step = step * torch.clamp(lim / sn.clamp_min(1e-300), max=1.0)
                r0 = torch.linalg.vector_norm(r, dim=-1)
                t = torch.ones_like(r0)
                for _ in range(6):  # backtracking where the residual does not decrease
                    xn = xb - t.unsqueeze(-1) * step
                    fn, _ = evaluate(pmap.basis, c[b:b + 1], a[b:b + 1], xn, jacobian=False)
                    rn = torch.linalg.vector_norm(fn[0] - yb, dim=-1)
                    worse = rn > r0
                    if not bool(worse.any()):
                        break
                    t = torch.where(worse, 0.5 * t, t)
                keep = rn <= r0
                x[b, act] = torch.where(keep.unsqueeze(-1), xn, xb)
                res[b, act] = torch.where(keep, rn, r0)
                # stop on the points that converged or stalled
                moving = (res[b, act] > tol) & (keep | (t > 1.0 / 64))
                act = act[moving]
    return x, res


def deform_image(image: Any, pmap: PlanarMap, background: float = 0.0, mask: Any = None,
                 alpha: Optional[bool] = None, mode: str = "bilinear", tol_px: float = 1e-2
                 ) -> torch.Tensor:
    """Draw the image deformed by the handle map ``f`` (source shape -> deformed shape).

    Output pixel ``y`` samples the source at ``f^-1(y)`` (Newton inverse, model units, then
    ``grid_sample(..., align_corners=True)``). Output pixels not in ``f(Omega)`` -- where the
    inverse does not converge (residual above ``tol_px`` pixels) or ``f^-1(y)`` lies outside the
    domain or outside the mask -- are transparent.

    Args:
        image: ``(B, C, H, W)``, ``(C, H, W)`` or ``(H, W)`` of the domain ``pmap.domain`` (any
            resolution: coordinates are resolution independent). ``B`` is 1 or the map's batch.
        pmap: the deformation.
        background: colour of the transparent pixels.
        mask: optional ``(H, W)`` bool/float mask of the shape (its own pixel grid); defines the
            domain together with ``pmap.domain``'s mask.
        alpha: whether the last channel of ``image`` is an alpha channel (the shape). Default:
            ``True`` for 2 (grey + alpha) and 4 (RGBA) channels.
        mode: ``grid_sample`` interpolation for the colours.
        tol_px: largest accepted inverse residual, pixels.
    Returns:
        ``(B, C', H, W)`` with the colour channels and an alpha channel last: ``C' = C`` when the
        image has an alpha channel (it is replaced by the output alpha), else ``C' = C + 1``.
        The dtype is the image's floating dtype. Output alpha is the (interpolated) source alpha
        or mask at ``f^-1(y)``, times ``1`` inside ``f(Omega)`` and ``0`` outside.
    """
    if not isinstance(pmap, PlanarMap):
        raise ValueError(f"pmap: expected a PlanarMap, got {type(pmap).__name__}")
    img, _ = as_image_batch(image, "image")
    dt = img.dtype
    B, C, h, w = img.shape
    Bm = pmap.batch_size
    if B not in (1, Bm) and Bm != 1:
        raise ValueError(f"image: batch {B} does not match the map's batch {Bm}")
    if not math.isfinite(float(background)):
        raise ValueError(f"background: expected a finite number, got {background!r}")
    if not (math.isfinite(float(tol_px)) and float(tol_px) > 0):
        raise ValueError(f"tol_px: expected a finite number > 0, got {tol_px!r}")
    if mode not in ("bilinear", "nearest", "bicubic"):
        raise ValueError(f"mode: expected 'bilinear', 'nearest' or 'bicubic', got {mode!r}")
    if alpha is None:
        alpha = C in (2, 4)
    if alpha and C < 2:
        raise ValueError("alpha: an alpha channel needs at least 2 channels (colour + alpha)")
    colour = img[:, :-1] if alpha else img
    src_alpha = img[:, -1:] if alpha else torch.ones_like(img[:, :1])
    if mask is not None:
        m = torch.as_tensor(np.asarray(mask.cpu() if isinstance(mask, torch.Tensor) else mask))
        if m.ndim != 2:
            raise ValueError(f"mask: expected an (H, W) mask, got shape {tuple(m.shape)}")
        if not m.dtype == torch.bool and m.is_floating_point() and not bool(torch.isfinite(m).all()):
            raise ValueError("mask: contains NaN or inf")
        m = m.to(torch.float64)[None, None]
        if tuple(m.shape[-2:]) != (h, w):
            m = F.interpolate(m, size=(h, w), mode="nearest")
        src_alpha = src_alpha * m.to(src_alpha)
    dom = pmap.domain
    Bo = max(B, Bm)
    with torch.no_grad():
        y = dom.pixel_grid((h, w), dtype=torch.float64, device=pmap.coeffs.device)  # (h*w, 2)
        pts = y.unsqueeze(0).expand(Bm, -1, -1)
        scale_px = (max(h, w) - 1)  # pixels per model unit at the output resolution
        x, res = _inverse(pmap, pts, float(tol_px) / scale_px)  # (Bm, h*w, 2), (Bm, h*w)
        ok = torch.isfinite(res) & (res * scale_px <= float(tol_px)) & torch.isfinite(x).all(-1)
        ok = ok & dom.contains(torch.nan_to_num(x, nan=-1.0))
        grid = dom.model_to_normalized(torch.nan_to_num(x, nan=-2.0)).reshape(Bm, h, w, 2)
        if Bo > Bm:
            grid, ok = grid.expand(Bo, -1, -1, -1), ok.expand(Bo, -1)
        col = colour.expand(Bo, -1, -1, -1) if colour.shape[0] != Bo else colour
        sa = src_alpha.expand(Bo, -1, -1, -1) if src_alpha.shape[0] != Bo else src_alpha
        g = grid.to(torch.float64)
        out_c = F.grid_sample(col.to(torch.float64), g, mode=mode, padding_mode="border", align_corners=True)
        out_a = F.grid_sample(sa.to(torch.float64), g, mode="bilinear", padding_mode="zeros", align_corners=True)
        okp = ok.reshape(Bo, 1, h, w).to(torch.float64)
        out_a = (out_a * okp).clamp(0.0, 1.0)
        inside = out_a > 0
        out_c = torch.where(inside, out_c, torch.full_like(out_c, float(background)))
    return torch.cat([out_c, out_a], dim=1).to(dt)
