"""The projection step of registration: each pair's map onto the certified-distortion set.

After every optimiser step the map of each pair is replaced by the closest map (L2 metric of
the displacement) whose distortion is at most ``K`` on the active set with frames -- the cone
program of :class:`torchppm.projection.Projector`, which also updates the active set and the
frames, and skips the solve when the step already satisfies the bound on all of ``Z``.

The check itself (Jacobians and distortion on all of ``Z``) is skipped for ``kind="iso"`` when
a bound proves the step feasible: a change ``dtheta`` of the parameters changes every Jacobian
on ``Z`` by at most ``eps = G max_k |dtheta_k|`` in spectral norm, with
``G = max_{z in Z} sum_k |grad F_k(z)|`` (the features of the map, affine ones included), so the
singular values move by at most ``eps`` (Weyl). From the last checked map, whose distortion
``D = max(sigma_1, 1 / sigma_2)`` was at most ``D0`` on ``Z``, the new map has
``D <= max(D0 + eps, 1 / (1 / D0 - eps))``; when that is at most ``K`` the map is kept as it is
(as the check would have), only the frames of the state are not refreshed.
"""
from __future__ import annotations

import copy
import threading
import time
from typing import Any, List, Optional, Tuple

import numpy as np
import torch

from .._cache import PROJECTORS
from ..bases import Basis
from ..projection import ProjectionReport, Projector
from ..socp import InfeasibleError
from .inputs import LandmarkError, largest_stretch

__all__ = ["LevelProjection"]


class LevelProjection:
    """The projector of one level and the per-pair projection states.

    Args:
        basis: the level's basis.
        theta: ``(B, n + 3, 2)`` the maps the level starts from (their frames start the states).
        K, kind, collocation, delta, optimise_affine: see :class:`~torchppm.projection.Projector`.
        handles: hard landmarks ``(p, q)``, ``(L, 2)`` model units: every projection enforces
            ``f(p_l) = q_l`` (never skipped while they are not met); a conflict with ``K`` raises
            :class:`~torchppm.registration.inputs.LandmarkError`.

    >>> from torchppm import BSplineBasis, Domain
    >>> b = BSplineBasis(Domain.from_shape(16, 16), (4, 4))
    >>> th = torch.zeros(1, b.n + 3, 2, dtype=torch.float64); th[0, b.n, 0] = th[0, b.n + 1, 1] = 1.0
    >>> proj = LevelProjection(b, th, K=2.0, collocation=8)
    >>> t, rep = proj.project(0, th[0])
    >>> t is None, rep.status  # the identity satisfies the bound: no solve
    (True, 'skipped')
    """

    def __init__(self, basis: Basis, theta: torch.Tensor, K: float, kind: str = "iso", collocation: Any = 64,
                 delta: Optional[float] = None, optimise_affine: bool = False,
                 handles: Optional[Tuple[torch.Tensor, torch.Tensor]] = None) -> None:
        def build() -> Tuple[Projector, Optional[float]]:
            p = Projector(basis, K=K, kind=kind, collocation=collocation, delta=delta, optimise_affine=optimise_affine)
            return p, (_jacobian_gain(p) if p.kind == "iso" else None)

        # one projector per geometry and bound in a thread (its solver's factors and the polish's
        # W^-1 built once: 10-13 ms a registration with a bound at grid 19, :mod:`torchppm._cache`);
        # not shared across threads: its solvers fill lazy tables in place
        base = basis.cache_key() if isinstance(collocation, int) and not isinstance(collocation, bool) else None
        key = None if base is None else ("projector", threading.get_ident(), base, K, kind, collocation, delta,
                                         optimise_affine)
        self.projector, self.gain = PROJECTORS.get(key, build)
        #: hard landmarks ``(p, q)`` (model units): ``f(p_l) = q_l`` in every projection
        self.handles = handles
        self.states = [self.projector.new_state(theta[b].cpu()) for b in range(theta.shape[0])]
        self.K = float(K)
        #: per pair: the last checked map and its max distortion on ``Z`` (the skip test's origin)
        self._checked: List[Optional[Tuple[torch.Tensor, float]]] = [None] * theta.shape[0]
        self.bound_skips = 0
        #: per pair: wall seconds spent in :meth:`project` and :meth:`feasible` (the bound's cost)
        self.seconds = [0.0] * theta.shape[0]

    def project(self, b: int, theta: torch.Tensor, slack: float = 0.0,
                exact: bool = True) -> Tuple[Optional[torch.Tensor], Any]:
        """Project pair ``b``'s map ``theta: (n + 3, 2)``; returns the projected ``(n + 3, 2)``
        (``None`` when the solve was skipped: the map is kept) and the
        :class:`~torchppm.projection.ProjectionReport`; ``slack > 0``: an intermediate
        projection, within ``K (1 + slack)``, ``exact=False``: capped (:meth:`Projector.project
        <torchppm.projection.Projector.project>`; not with hard landmarks)."""
        t0 = time.perf_counter()
        try:
            return self._project(b, theta, slack, exact)
        finally:
            self.seconds[b] += time.perf_counter() - t0

    def _project(self, b: int, theta: torch.Tensor, slack: float, exact: bool) -> Tuple[Optional[torch.Tensor], Any]:
        theta = theta.detach().cpu()
        bound = None if self.handles is not None else self._proved(b, theta)
        if bound is not None:
            return None, ProjectionReport(True, "skipped", 0, len(self.states[b].active), bound, bound, 0.0)
        try:
            t, r = self.projector.project(theta, self.states[b], handles=self.handles,
                                          slack=slack if self.handles is None else 0.0,
                                          exact=exact or self.handles is not None)
        except InfeasibleError as exc:
            if self.handles is None or isinstance(exc, LandmarkError):
                raise
            ratio, i, j = largest_stretch(*self.handles)
            pair = f"; the largest stretch they ask is {ratio:.3g} (landmarks {i} and {j})" if i >= 0 else ""
            raise LandmarkError(
                f"landmarks: the {len(self.handles[0])} hard landmarks cannot be met within the "
                f"{self.projector.kind} distortion bound K={self.K:g} on the {self.projector.basis.n}-function "
                f"level{pair}: they ask for more local distortion than K allows where they are (paper Sec. 7); "
                f"raise K, a finer grid, fewer landmarks, or a soft landmark_weight. ({exc})") from exc
        ok = r.solved and not getattr(r, "kept_previous", False) and r.max_distortion_after is not None
        self._checked[b] = (t.detach().to(torch.float64).clone(), float(r.max_distortion_after)) if ok else None
        return (None if r.status == "skipped" else t), r

    def feasible(self, b: int, theta: torch.Tensor) -> bool:
        """Whether pair ``b``'s map ``theta: (n + 3, 2)`` satisfies the bound on all of ``Z``,
        without a solve (a map that does becomes the pair's last checked map, as a skipped
        :meth:`project` makes it). Not with hard landmarks (they need :meth:`project`).

        >>> from torchppm import BSplineBasis, Domain
        >>> b = BSplineBasis(Domain.from_shape(16, 16), (4, 4))
        >>> th = torch.zeros(1, b.n + 3, 2, dtype=torch.float64); th[0, b.n, 0] = th[0, b.n + 1, 1] = 1.0
        >>> proj = LevelProjection(b, th, K=2.0, collocation=8)
        >>> fold = th[0].clone(); fold[b.n, 0] = -1.0   # a mirror: infinite distortion
        >>> proj.feasible(0, th[0]), proj.feasible(0, fold)
        (True, False)
        """
        if self.handles is not None:
            raise ValueError("feasible: the projection has hard landmarks; use project")
        t0 = time.perf_counter()
        theta = theta.detach().cpu()
        ok = self._proved(b, theta) is not None
        if not ok:
            ok, worst = self.projector.check(theta, self.states[b])
            if ok:
                self._checked[b] = (theta.to(torch.float64).clone(), worst)
        self.seconds[b] += time.perf_counter() - t0
        return ok

    def _proved(self, b: int, theta: torch.Tensor) -> Optional[float]:
        """:meth:`distortion_bound` when it proves ``theta`` within ``K`` (counted in
        :attr:`bound_skips`), else ``None``."""
        bound = self.distortion_bound(b, theta)
        if bound is None or bound > self.K:
            return None
        self.bound_skips += 1
        return bound

    def distortion_bound(self, b: int, theta: torch.Tensor) -> Optional[float]:
        """Upper bound on the max distortion on ``Z`` of pair ``b``'s map ``theta: (n + 3, 2)`` from
        its last checked map (see the module); ``None`` when there is none or no bound applies.

        >>> from torchppm import BSplineBasis, Domain
        >>> b = BSplineBasis(Domain.from_shape(16, 16), (4, 4))
        >>> th = torch.zeros(1, b.n + 3, 2, dtype=torch.float64); th[0, b.n, 0] = th[0, b.n + 1, 1] = 1.0
        >>> proj = LevelProjection(b, th, K=2.0, collocation=8)
        >>> _ = proj.project(0, th[0])  # checked: distortion 1 on Z
        >>> step = th[0].clone(); step[:b.n] += 1e-4
        >>> 1.0 < proj.distortion_bound(0, step) < 1.01
        True
        """
        last = self._checked[b]
        if self.gain is None or last is None:
            return None
        t0, d0 = last
        eps = self.gain * float(torch.linalg.vector_norm(theta.to(torch.float64) - t0, dim=1).max())
        inv = 1.0 / d0 - eps
        if inv <= 0.0:
            return None
        return max(d0 + eps, 1.0 / inv)

    def snapshot(self, b: int) -> Any:
        """A copy of pair ``b``'s projection state (active set, frames, warm start, last checked
        map), for :meth:`restore`."""
        return copy.deepcopy((self.states[b], self._checked[b]))

    def restore(self, b: int, snap: Any) -> None:
        """Put back pair ``b``'s state of :meth:`snapshot` ``snap`` (as if the projections since
        had not run).

        >>> from torchppm import BSplineBasis, Domain
        >>> b = BSplineBasis(Domain.from_shape(16, 16), (4, 4))
        >>> th = torch.zeros(1, b.n + 3, 2, dtype=torch.float64); th[0, b.n, 0] = th[0, b.n + 1, 1] = 1.0
        >>> proj = LevelProjection(b, th, K=1.5, collocation=8)
        >>> snap, before = proj.snapshot(0), len(proj.states[0].active)
        >>> stretch = th[0].clone(); stretch[b.n, 0] = 3.0
        >>> _ = proj.project(0, stretch); len(proj.states[0].active) > before
        True
        >>> proj.restore(0, snap); len(proj.states[0].active) == before
        True
        """
        self.states[b], self._checked[b] = snap

    def active_sizes(self) -> List[int]:
        """Size of each pair's active set."""
        return [len(s.active) for s in self.states]


def _jacobian_gain(projector: Projector) -> float:
    """``G = max_{z in Z} sum_k |grad F_k(z)|`` over the features of the map (CSR design rows of
    the collocation points): a parameter change ``dtheta`` moves every Jacobian on ``Z`` by at
    most ``G max_k |dtheta_k|`` in spectral norm."""
    _, Fx, Fy = projector.colloc.features
    S = (Fx.multiply(Fx) + Fy.multiply(Fy)).tocsr()
    S.data = np.sqrt(S.data)
    return float(np.asarray(S.sum(axis=1)).max())
