"""Collocation points ``Z``, the active set ``Z'`` and the always-active set ``Z''``.

Paper Sec. 5, "Activation of constraints" and Algorithm 1. The collocation set ``Z`` is a
regular grid over the domain (:meth:`Domain.collocation_grid`). Basis gradients at every
``z`` in ``Z`` are precomputed once as sparse design matrices, so the distortion of a map on
all of ``Z`` is two sparse matrix products plus closed-form singular values.

Before each step of Algorithm 1 the local maxima (3 x 3 grid neighbourhood) of the
distortion with ``D > K_high`` are inserted into the active set ``Z'`` and active points
with ``D < K_low`` are removed (defaults ``K_high = 0.1 + 0.9 K``, ``K_low = 0.5 + 0.5 K``).
A small farthest-point set ``Z''`` is always constrained.

State is explicit: :class:`Collocation` holds immutable precomputed data; the mutable part of
Algorithm 1 (active indices and the frames ``d_i`` of eq. 26-28 for every point of ``Z``) is
an :class:`ActiveSet` value that :meth:`Collocation.update` returns anew.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, replace
from typing import Any, Optional, Tuple

import numpy as np
import scipy.sparse as sp
import torch

from ._checks import as_tensor, check_K, check_int
from .bases import Basis, BSplineBasis
from .distortion import measure as _distortion
from .domain import CollocationGrid
from .energies import feature_design
from .point_selection import farthest_point_sampling, fold_aware_rank, grid_local_maxima

__all__ = [
    "ActiveSet",
    "Collocation",
    "default_thresholds",
    "farthest_point_sampling",
    "grid_local_maxima",
    "normalized_frames",
    "fold_aware_rank",
    "FRAME_EPS",
]

log = logging.getLogger(__name__)

#: lattices of at least this many points evaluate B-spline Jacobians separably (see ``__init__``)
_SEPARABLE_POINTS = 1024

#: norm of ``J_S`` below which eq. (27) keeps the fallback frame (the direction is round-off)
FRAME_EPS = 1e-12


# ============================================================================ functional core
def default_thresholds(K: float) -> Tuple[float, float]:
    """Paper Sec. 5 defaults: ``(K_high, K_low) = (0.1 + 0.9 K, 0.5 + 0.5 K)``.

    >>> tuple(round(t, 12) for t in default_thresholds(3.0))
    (2.8, 2.0)
    """
    K = float(K)
    return 0.1 + 0.9 * K, 0.5 + 0.5 * K


def normalized_frames(JS: Any, fallback: Optional[torch.Tensor] = None, eps: float = FRAME_EPS) -> torch.Tensor:
    """Frames of eq. (27): ``d = J_S / |J_S|``.

    The one implementation of eq. (27): the deformer, the projector and the solver benchmark
    all use it.

    Args:
        JS: ``(..., 2)`` similarity parts ``J_S f(x)`` (tensor or array).
        fallback: ``(..., 2)`` frames kept where ``|J_S| <= eps`` (default ``(1, 0)``).
        eps: below this norm ``J_S`` has no meaningful direction (default :data:`FRAME_EPS`).
    Returns:
        ``(..., 2)`` float64 unit vectors.

    >>> normalized_frames(torch.tensor([[3.0, 4.0], [0.0, 0.0]])).tolist()
    [[0.6, 0.8], [1.0, 0.0]]
    """
    JS = as_tensor(JS, "JS", dtype=torch.float64)
    if JS.ndim < 1 or JS.shape[-1] != 2:
        raise ValueError(f"JS: expected shape (..., 2), got {tuple(JS.shape)}")
    nrm = torch.linalg.vector_norm(JS, dim=-1, keepdim=True)
    if fallback is None:
        fallback = torch.zeros_like(JS)
        fallback[..., 0] = 1.0
    ok = nrm > eps
    return torch.where(ok, JS / torch.where(ok, nrm, torch.ones_like(nrm)), fallback.to(JS))


# ============================================================================ state
@dataclass(frozen=True)
class ActiveSet:
    """The mutable part of Algorithm 1, as a value.

    Attributes:
        indices: ``(k,)`` long, sorted indices into ``Z`` of the active set ``Z'`` (without
            the always-active ``Z''``, which lives in :attr:`Collocation.always`).
        frames: ``(M, 2)`` float64 unit frames ``d_i`` (eq. 26-28) for every point of ``Z``.
        inserted: how many points the last :meth:`Collocation.update` inserted.
        removed: how many points it removed.

    >>> st = ActiveSet(torch.tensor([2, 5]), torch.tensor([[1.0, 0.0]]).repeat(9, 1))
    >>> len(st), st.inserted
    (2, 0)
    """

    indices: torch.Tensor
    frames: torch.Tensor
    inserted: int = 0
    removed: int = 0

    def __len__(self) -> int:
        return int(self.indices.shape[0])


# ============================================================================ wrapper
class Collocation:
    """Collocation set ``Z`` of a basis's domain with precomputed basis gradients.

    Args:
        basis: the basis of the maps to be constrained.
        n: points along the longer side of the domain (paper: 200 during interaction);
            ignored when ``grid`` is given.
        grid: an explicit :class:`~torchppm.domain.CollocationGrid` of ``basis.domain``.
        K_high, K_low: fixed activation thresholds; ``None`` uses the defaults of
            :func:`default_thresholds` for the ``K`` given to :meth:`update`.
        n_always: size of the always-active farthest-point set ``Z''``.
        seed: seed of the farthest-point sampling.

    Attributes:
        points: ``(M, 2)`` float64 model-unit points of ``Z`` (``M`` = :attr:`num_points`).
        grid: the :class:`CollocationGrid` (fill distance ``grid.fill_distance``).
        Dx, Dy: ``(M, n)`` scipy CSR, ``d f_i / dx`` and ``d f_i / dy`` at ``Z``.
        features: ``(Phi, Fx, Fy)``, each ``(M, n + 3)`` CSR, the same rows for the features
            ``[f_1..f_n, x, y, 1]`` of ``theta`` (:func:`torchppm.energies.feature_design`):
            ``Fx @ theta = (u_x, v_x)``, ``Fy @ theta = (u_y, v_y)``.
        always: ``(n_always,)`` long indices of ``Z''`` into ``Z``.

    >>> from torchppm import BSplineBasis, Domain, PlanarMap
    >>> b = BSplineBasis(Domain.from_shape(9, 9), (4, 4))
    >>> col = Collocation(b, n=10, n_always=4)
    >>> col.num_points, len(col.always), float(col.distortion(PlanarMap(b)).max())
    (100, 4, 1.0)
    """

    def __init__(self, basis: Basis, n: int = 200, grid: Optional[CollocationGrid] = None,
                 K_high: Optional[float] = None, K_low: Optional[float] = None,
                 n_always: int = 16, seed: int = 0) -> None:
        if not isinstance(basis, Basis):
            raise TypeError(f"basis: expected a torchppm basis, got {type(basis).__name__}")
        if grid is None:
            grid = basis.domain.collocation_grid(n=check_int(n, "n", lo=2))
        elif not isinstance(grid, CollocationGrid):
            raise TypeError(f"grid: expected a CollocationGrid, got {type(grid).__name__}")
        K_high = None if K_high is None else check_K(K_high, "K_high")
        K_low = None if K_low is None else check_K(K_low, "K_low")
        if K_high is not None and K_low is not None and K_low > K_high:
            raise ValueError(f"K_low: must not exceed K_high ({K_low!r} > {K_high!r})")
        n_always = check_int(n_always, "n_always", lo=0)
        seed = check_int(seed, "seed")
        self.basis = basis
        self.grid = grid
        self.points = grid.points.to(torch.float64).cpu()
        self.K_high = None if K_high is None else float(K_high)
        self.K_low = None if K_low is None else float(K_low)
        self.seed = int(seed)
        # basis rows evaluated once at all of Z, with the affine feature columns appended
        self.features = feature_design(basis, self.points)
        n = basis.n
        self.Dx = self.features[1][:, :n]
        self.Dy = self.features[2][:, :n]
        # stacked [Fx; Fy] (2M, n + 3): one sparse matmul per evaluation
        self._D = sp.vstack([self.features[1], self.features[2]]).tocsr()
        # B-splines on a large lattice: the Jacobians as separable products instead (small
        # dense matmuls per derivative; measured: 64 x 64 points of a 22 x 22 grid 0.13 ms against
        # the sparse product's 0.47 ms, but 10 x 10 points 0.09 against 0.03 ms)
        self._planes = None
        if isinstance(basis, BSplineBasis) and grid.shape[0] * grid.shape[1] >= _SEPARABLE_POINTS:
            self._axes = (grid.xs, grid.ys)
            self._planes = basis.grid_tables(*self._axes, 1)
        self.always = farthest_point_sampling(self.points, int(n_always), self.seed).sort().values

    # ------------------------------------------------------------------ sizes
    @property
    def num_points(self) -> int:
        """Number ``M`` of collocation points."""
        return int(self.points.shape[0])

    @property
    def fill_distance(self) -> float:
        """Fill distance ``h(Z, Omega)`` (eq. 5) of the collocation grid, model units."""
        return float(self.grid.fill_distance)

    def __len__(self) -> int:
        return self.num_points

    def __repr__(self) -> str:
        return (f"Collocation(num_points={self.num_points}, shape={self.grid.shape}, h={self.fill_distance:.3g}, "
                f"n_always={len(self.always)})")

    # ------------------------------------------------------------------ state
    def initial(self) -> ActiveSet:
        """Empty ``Z'`` and frames ``d_i = (1, 0)`` for all of ``Z`` (Algorithm 1, first step).

        >>> from torchppm import BSplineBasis, Domain, PlanarMap
        >>> col = Collocation(BSplineBasis(Domain.from_shape(9, 9), (4, 4)), n=10, n_always=4)
        >>> st = col.initial()
        >>> len(st), st.frames.shape
        (0, torch.Size([100, 2]))
        """
        frames = torch.zeros(self.num_points, 2, dtype=torch.float64)
        frames[:, 0] = 1.0
        return ActiveSet(torch.zeros(0, dtype=torch.long), frames)

    def constrained(self, active: ActiveSet) -> torch.Tensor:
        """``(k,)`` sorted indices of ``Z' u Z''``, the points constrained in the next solve.

        >>> from torchppm import BSplineBasis, Domain, PlanarMap
        >>> col = Collocation(BSplineBasis(Domain.from_shape(9, 9), (4, 4)), n=10, n_always=4)
        >>> col.constrained(col.initial()).equal(col.always)
        True
        """
        return torch.unique(torch.cat([active.indices.cpu(), self.always]))

    def thresholds(self, K: float) -> Tuple[float, float]:
        """``(K_high, K_low)`` for bound ``K`` (the fixed ones if given at construction).

        >>> from torchppm import BSplineBasis, Domain
        >>> Collocation(BSplineBasis(Domain.from_shape(9, 9), (4, 4)), n=4, K_high=2.5).thresholds(3.0)
        (2.5, 2.0)
        """
        kh, kl = default_thresholds(K)
        kh = kh if self.K_high is None else self.K_high
        kl = kl if self.K_low is None else self.K_low
        return kh, min(kl, kh)

    # ------------------------------------------------------------------ evaluation on Z
    def jacobians(self, x: Any) -> torch.Tensor:
        """Jacobians of a map at every point of ``Z``.

        Args:
            x: a :class:`~torchppm.mapping.PlanarMap` (batch ``B``), or ``theta`` as
                ``(n + 3, 2)`` / ``(B, n + 3, 2)`` rows ``[c_1..c_n, A^T rows, b]``.
        Returns:
            ``(M, 2, 2)`` for an unbatched ``theta``, else ``(B, M, 2, 2)``; float64 on the CPU,
            ``J[..., i, j] = d f_i / d x_j``.

        >>> from torchppm import BSplineBasis, Domain, PlanarMap
        >>> col = Collocation(BSplineBasis(Domain.from_shape(9, 9), (4, 4)), n=10, n_always=4)
        >>> col.jacobians(PlanarMap(col.basis)).shape
        torch.Size([1, 100, 2, 2])
        """
        theta, squeeze = _as_theta(self.basis, x)
        B, p, n = theta.shape[0], self.basis.n + 3, self.basis.n
        # J[b, m, i, j] = d f_i / d x_j = sum_k c_k^i d f_k / d x_j + A_ij      (eq. 3)
        if self._planes is not None:
            ny, nx = self.grid.shape
            _, _, P = next(self.basis.iter_grid_planes(theta[:, :n], *self._axes, ny, 1, False,
                                                       tables=self._planes))        # (B, i, j, ny, nx)
            J = P.permute(0, 3, 4, 1, 2).reshape(B, ny * nx, 2, 2) + theta[:, None, n:n + 2].transpose(-1, -2)
            if self.grid.index is not None:
                J = J[:, self.grid.index]
        else:
            C = theta.permute(1, 0, 2).reshape(p, B * 2).numpy()  # (p, B*2): columns (b, u|v)
            G = torch.from_numpy(np.asarray(self._D @ C)).reshape(2, self.num_points, B, 2)  # (j, m, b, i)
            J = G.permute(2, 1, 3, 0)  # (B, M, i, j)
        return J[0] if squeeze else J

    def distortion(self, x: Any, kind: str = "iso") -> torch.Tensor:
        """Isometric or conformal distortion (``inf`` at folds) on all of ``Z``.

        ``x`` as in :meth:`jacobians`; returns ``(M,)`` or ``(B, M)`` float64.

        >>> from torchppm import BSplineBasis, Domain, PlanarMap
        >>> col = Collocation(BSplineBasis(Domain.from_shape(9, 9), (4, 4)), n=10, n_always=4)
        >>> col.distortion(PlanarMap(col.basis).theta()[0], "conf").max().item()
        1.0
        """
        return _distortion(self.jacobians(x), kind)

    def local_maxima(self, D: torch.Tensor) -> torch.Tensor:
        """``D: (M,)`` on ``Z`` -> ``(M,)`` bool local maxima over the grid (3 x 3 neighbourhood;
        masked grids are scattered into the full grid with ``-inf`` outside the mask).

        >>> from torchppm import BSplineBasis, Domain, PlanarMap
        >>> col = Collocation(BSplineBasis(Domain.from_shape(9, 9), (4, 4)), n=10, n_always=4)
        >>> int(col.local_maxima(-(col.points - 0.5).norm(dim=1)).sum())  # one peak near the centre
        4
        """
        D = _as_field(self.num_points, D, "D")
        return grid_local_maxima(D, self.grid.shape, self.grid.index)

    # ------------------------------------------------------------------ Algorithm 1 update
    def update(self, active: ActiveSet, D: torch.Tensor, K: float, JS: Optional[torch.Tensor] = None,
               rank: Optional[torch.Tensor] = None, remove: bool = True, insert: bool = True,
               add_violated: bool = False) -> ActiveSet:
        """One active-set update of Algorithm 1 (the one implementation, used by the deformer
        and the projector).

        Inserts the local maxima of ``rank`` (default ``D``) with ``D > K_high`` into ``Z'`` and
        removes active points with ``D < K_low``.

        Args:
            active: the current :class:`ActiveSet`.
            D: ``(M,)`` distortion of the current map on ``Z``.
            K: the distortion bound enforced on the collocation points.
            JS: optional ``(M, 2)`` ``J_S`` of the current map on ``Z``; when given, the frames of
                the newly inserted points are set from it with eq. (27), otherwise they keep
                their stored frames (``(1, 0)`` at rest).
            rank: optional ``(M,)`` finite field whose local maxima are searched instead of
                ``D`` (see :func:`fold_aware_rank`).
            remove: apply the removal rule (``False``: only insert, e.g. while the map still
                violates the bound, so that repeated solves form a cutting-plane sequence).
            insert: apply the insertion rule (``False``: only remove, e.g. after a projection
                whose map passed).
            add_violated: also insert every point with ``D > K``, not only the local maxima
                (the projection: each round cuts off all violations seen).
        Returns:
            a new :class:`ActiveSet` (``active`` is not modified).

        >>> from torchppm import BSplineBasis, Domain, PlanarMap
        >>> col = Collocation(BSplineBasis(Domain.from_shape(9, 9), (4, 4)), n=10, n_always=4)
        >>> D = 1.0 + (col.points[:, 0] > 0.9).double() * (2.0 + col.points[:, 1])  # high on the right edge
        >>> st = col.update(col.initial(), D, 2.0)
        >>> st.indices.tolist(), st.inserted  # the local maximum, top right
        ([99], 1)
        >>> len(col.update(col.initial(), D, 2.0, add_violated=True))  # the whole right column
        10
        """
        if not isinstance(active, ActiveSet):
            raise TypeError(f"active: expected an ActiveSet, got {type(active).__name__}")
        D = _as_field(self.num_points, D, "D")
        K = check_K(K, "K")
        R = D if rank is None else _as_field(self.num_points, rank, "rank")
        is_max = grid_local_maxima(R, self.grid.shape, self.grid.index) if insert else None
        return _update_rule(active, D, K, self.thresholds(K), is_max, JS, remove, add_violated)

    def with_frames(self, active: ActiveSet, JS: torch.Tensor, where: Optional[torch.Tensor] = None
                    ) -> ActiveSet:
        """Frames updated by eq. (27) from ``JS: (M, 2)`` at the indices ``where`` (default all of
        ``Z``); returns a new :class:`ActiveSet` with the same active indices. Where
        ``|J_S| <= FRAME_EPS`` the stored frame is kept.

        >>> from torchppm import BSplineBasis, Domain, PlanarMap
        >>> col = Collocation(BSplineBasis(Domain.from_shape(9, 9), (4, 4)), n=10, n_always=4)
        >>> JS = torch.tensor([[0.0, 2.0]]).repeat(100, 1)
        >>> col.with_frames(col.initial(), JS).frames[0].tolist()
        [0.0, 1.0]
        """
        JS = JS.to(torch.float64).cpu()
        if tuple(JS.shape) != (self.num_points, 2):
            raise ValueError(f"JS: expected shape ({self.num_points}, 2), got {tuple(JS.shape)}")
        if where is None:
            frames = normalized_frames(JS, active.frames)
        else:
            frames = active.frames.clone()
            frames[where] = normalized_frames(JS[where], frames[where])
        return replace(active, frames=frames)


def _update_rule(active: ActiveSet, D: torch.Tensor, K: float, thresholds: Tuple[float, float],
                 is_max: Optional[torch.Tensor], JS: Optional[torch.Tensor], remove: bool,
                 add_violated: bool) -> ActiveSet:
    """The insertion / removal rule of Algorithm 1 (see :meth:`Collocation.update`); ``is_max``
    is ``None`` when nothing is inserted."""
    K_high, K_low = thresholds
    M = D.shape[0]
    cur = torch.zeros(M, dtype=torch.bool)
    cur[active.indices.cpu()] = True
    if is_max is not None:
        new = is_max & (D > K_high)
        if add_violated:
            new = new | (D > K)
        new = new & ~cur
    else:
        new = torch.zeros_like(cur)
    keep = cur & ~(D < K_low) if remove else cur
    removed = int((cur & ~keep).sum())
    idx = torch.nonzero(keep | new, as_tuple=True)[0]
    frames = active.frames
    if JS is not None:
        JS = JS.to(torch.float64).cpu()
        if tuple(JS.shape) != (M, 2):
            raise ValueError(f"JS: expected shape ({M}, 2), got {tuple(JS.shape)}")
        ins = torch.nonzero(new, as_tuple=True)[0]
        frames = frames.clone()
        frames[ins] = normalized_frames(JS[ins], frames[ins])  # eq. (27)
    log.debug("active set: %d -> %d (+%d, -%d), K_high=%.4g K_low=%.4g",
              len(active), idx.numel(), int(new.sum()), removed, K_high, K_low)
    return ActiveSet(idx, frames, int(new.sum()), removed)


# ---------------------------------------------------------------------- argument helpers
def _as_field(M: int, D: Any, name: str) -> torch.Tensor:
    """``D`` as a ``(M,)`` float64 CPU tensor without NaN (one value per collocation point)."""
    if not isinstance(D, torch.Tensor):
        D = torch.as_tensor(np.asarray(D, dtype=np.float64))
    D = D.to(torch.float64).cpu()
    if D.ndim == 2 and D.shape[0] == 1:
        D = D[0]
    if tuple(D.shape) != (M,):
        raise ValueError(f"{name}: expected shape ({M},) (one value per collocation point), "
                         f"got {tuple(D.shape)}")
    if bool(torch.isnan(D).any()):
        raise ValueError(f"{name}: contains NaN")
    return D


def _as_theta(basis: Basis, x: Any) -> Tuple[torch.Tensor, bool]:
    """``x`` (a :class:`~torchppm.mapping.PlanarMap` or ``theta``) as ``(B, n+3, 2)`` float64 and
    whether it was given unbatched."""
    from .mapping import PlanarMap

    n = basis.n
    if isinstance(x, PlanarMap):
        if x.basis is not basis and x.basis.n != n:
            raise ValueError("pmap: the map's basis differs from the collocation basis")
        return x.theta().detach().to(torch.float64).cpu(), False
    t = x if isinstance(x, torch.Tensor) else torch.as_tensor(np.asarray(x, dtype=np.float64))
    t = t.detach().to(torch.float64).cpu()
    if t.ndim == 2 and tuple(t.shape) == (n + 3, 2):
        return t.unsqueeze(0), True
    if t.ndim == 3 and tuple(t.shape[1:]) == (n + 3, 2):
        return t, False
    raise ValueError(f"theta: expected a PlanarMap or shape (n+3, 2) = ({n + 3}, 2) "
                     f"[or (B, n+3, 2)], got {tuple(t.shape)}")
