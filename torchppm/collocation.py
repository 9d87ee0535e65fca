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
import math
from dataclasses import dataclass, replace
from typing import Any, Optional, Tuple

import numpy as np
import scipy.sparse as sp
import torch
import torch.nn.functional as F

from .bases import Basis
from .distortion import measure as _distortion
from .distortion import similarity_parts
from .domain import CollocationGrid
from .energies import feature_design

__all__ = [
    "ActiveSet",
    "Collocation",
    "default_thresholds",
    "farthest_point_sampling",
    "grid_local_maxima",
    "normalized_frames",
    "fold_aware_rank",
]

log = logging.getLogger(__name__)


# ============================================================================ functional core
def default_thresholds(K: float) -> Tuple[float, float]:
    """Paper Sec. 5 defaults: ``(K_high, K_low) = (0.1 + 0.9 K, 0.5 + 0.5 K)``."""
    K = float(K)
    return 0.1 + 0.9 * K, 0.5 + 0.5 * K


def normalized_frames(JS: torch.Tensor, fallback: Optional[torch.Tensor] = None) -> torch.Tensor:
    """Frames of eq. (27): ``d = J_S / |J_S|``.

    Args:
        JS: ``(..., 2)`` similarity parts ``J_S f(x)``.
        fallback: ``(..., 2)`` frames kept where ``|J_S| = 0`` (default ``(1, 0)``).
    Returns:
        ``(..., 2)`` float64 unit vectors.
    """
    JS = JS.to(torch.float64)
    nrm = torch.linalg.vector_norm(JS, dim=-1, keepdim=True)
    if fallback is None:
        fallback = torch.zeros_like(JS)
        fallback[..., 0] = 1.0
    ok = nrm > 1e-300
    return torch.where(ok, JS / nrm.clamp_min(1e-300), fallback.to(JS))


def fold_aware_rank(J: torch.Tensor, D: torch.Tensor) -> torch.Tensor:
    """A finite ranking of points by distortion for the local-maximum search.

    :mod:`torchppm.distortion` reports folds (``det J <= 0``) as ``inf``, which makes every point
    of a fold a (tied) local maximum. For activation the folded points are ranked above every
    finite distortion, by fold depth ``|J_A| - |J_S| >= 0``, so each fold contributes its
    deepest point(s).

    Args:
        J: ``(..., 2, 2)`` Jacobians; D: ``(...)`` their distortion.
    Returns:
        ``(...)`` float64, equal to ``D`` where it is finite.
    """
    JS, JA = similarity_parts(J)
    depth = torch.linalg.vector_norm(JA, dim=-1) - torch.linalg.vector_norm(JS, dim=-1)
    D = D.to(torch.float64)
    return torch.where(torch.isfinite(D), D, 1e30 * (1.0 + depth.clamp_min(0.0)))


def grid_local_maxima(D: torch.Tensor, shape: Tuple[int, int], index: Optional[torch.Tensor] = None
                      ) -> torch.Tensor:
    """Local maxima of a field on a regular grid (3 x 3 neighbourhood, ties count as maxima).

    Args:
        D: ``(M,)`` values at the grid points; ``M = ny * nx`` row-major, or the masked subset
            given by ``index``.
        shape: ``(ny, nx)`` of the full grid.
        index: ``(M,)`` flat indices of the points into the full grid (``None``: all points).
    Returns:
        ``(M,)`` bool, ``True`` where ``D`` is >= each of its (existing) 8 neighbours.
        Points outside a mask do not count as neighbours. NaN is never a maximum.
    """
    ny, nx = int(shape[0]), int(shape[1])
    D = D.to(torch.float64)
    if D.ndim != 1:
        raise ValueError(f"D: expected shape (M,), got {tuple(D.shape)}")
    if index is None:
        if D.shape[0] != ny * nx:
            raise ValueError(f"D: expected {ny * nx} values for a {ny}x{nx} grid, got {D.shape[0]}")
        full = D.reshape(1, 1, ny, nx)
    else:
        if index.shape != D.shape:
            raise ValueError(f"D: expected {index.shape[0]} values (one per masked point), got {D.shape[0]}")
        full = D.new_full((ny * nx,), -math.inf)
        full[index.to(D.device)] = D
        full = full.reshape(1, 1, ny, nx)
    clean = torch.nan_to_num(full, nan=-math.inf)
    pooled = F.max_pool2d(clean, kernel_size=3, stride=1, padding=1)  # pads with -inf
    is_max = (clean >= pooled) & (clean > -math.inf)
    is_max = is_max.reshape(-1)
    if index is not None:
        is_max = is_max[index.to(D.device)]
    return is_max & ~torch.isnan(D)


def farthest_point_sampling(points: torch.Tensor, k: int, seed: int = 0) -> torch.Tensor:
    """Seeded farthest-point sampling.

    Args:
        points: ``(M, 2)`` candidate points.
        k: number of samples (clipped to ``M``).
        seed: the first sample is drawn uniformly with this seed; each next sample is the
            point farthest from those already chosen.
    Returns:
        ``(k,)`` long indices into ``points`` (distinct), in selection order.
    """
    M = int(points.shape[0])
    k = max(0, min(int(k), M))
    if k == 0:
        return torch.zeros(0, dtype=torch.long)
    first = int(np.random.default_rng(int(seed)).integers(M))
    P = points.detach().to(torch.float64).cpu().numpy()
    chosen = np.empty(k, dtype=np.int64)
    chosen[0] = first
    d2 = ((P - P[first]) ** 2).sum(axis=1)
    for t in range(1, k):  # k iterations, each vectorised over all M points
        nxt = int(np.argmax(d2))
        chosen[t] = nxt
        np.minimum(d2, ((P - P[nxt]) ** 2).sum(axis=1), out=d2)
    return torch.from_numpy(chosen)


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
        points: ``(M, 2)`` float64 model-unit points of ``Z``.
        grid: the :class:`CollocationGrid` (fill distance ``grid.fill_distance``).
        Dx, Dy: ``(M, n)`` scipy CSR, ``d f_i / dx`` and ``d f_i / dy`` at ``Z``.
        features: ``(Phi, Fx, Fy)``, each ``(M, n + 3)`` CSR, the same rows for the features
            ``[f_1..f_n, x, y, 1]`` of ``theta`` (:func:`torchppm.energies.feature_design`):
            ``Fx @ theta = (u_x, v_x)``, ``Fy @ theta = (u_y, v_y)``.
        always: ``(n_always,)`` long indices of ``Z''`` into ``Z``.
    """

    def __init__(self, basis: Basis, n: int = 200, grid: Optional[CollocationGrid] = None,
                 K_high: Optional[float] = None, K_low: Optional[float] = None,
                 n_always: int = 16, seed: int = 0) -> None:
        if not isinstance(basis, Basis):
            raise ValueError(f"basis: expected a torchppm basis, got {type(basis).__name__}")
        if grid is None:
            if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or int(n) < 2:
                raise ValueError(f"n: expected an integer >= 2 (points per side), got {n!r}")
            grid = basis.domain.collocation_grid(n=int(n))
        elif not isinstance(grid, CollocationGrid):
            raise ValueError(f"grid: expected a CollocationGrid, got {type(grid).__name__}")
        for name, v in (("K_high", K_high), ("K_low", K_low)):
            if v is not None and (not np.isfinite(float(v)) or float(v) < 1.0):
                raise ValueError(f"{name}: must be a finite number >= 1, got {v!r}")
        if K_high is not None and K_low is not None and float(K_low) > float(K_high):
            raise ValueError(f"K_low: must not exceed K_high ({K_low!r} > {K_high!r})")
        if isinstance(n_always, bool) or not isinstance(n_always, (int, np.integer)) or int(n_always) < 0:
            raise ValueError(f"n_always: expected an integer >= 0, got {n_always!r}")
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
        self.always = farthest_point_sampling(self.points, int(n_always), self.seed).sort().values

    # ------------------------------------------------------------------ sizes
    @property
    def M(self) -> int:
        """Number of collocation points."""
        return int(self.points.shape[0])

    @property
    def fill_distance(self) -> float:
        """Fill distance ``h(Z, Omega)`` (eq. 5) of the collocation grid, model units."""
        return float(self.grid.fill_distance)

    def __len__(self) -> int:
        return self.M

    def __repr__(self) -> str:
        return f"Collocation(M={self.M}, shape={self.grid.shape}, h={self.fill_distance:.3g}, n_always={len(self.always)})"

    # ------------------------------------------------------------------ state
    def initial(self) -> ActiveSet:
        """Empty ``Z'`` and frames ``d_i = (1, 0)`` for all of ``Z`` (Algorithm 1, first step)."""
        frames = torch.zeros(self.M, 2, dtype=torch.float64)
        frames[:, 0] = 1.0
        return ActiveSet(torch.zeros(0, dtype=torch.long), frames)

    def constrained(self, active: ActiveSet) -> torch.Tensor:
        """``(k,)`` sorted indices of ``Z' u Z''``, the points constrained in the next solve."""
        return torch.unique(torch.cat([active.indices.cpu(), self.always]))

    def thresholds(self, K: float) -> Tuple[float, float]:
        """``(K_high, K_low)`` for bound ``K`` (the fixed ones if given at construction)."""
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
        """
        theta, squeeze = self._theta(x)
        B, p = theta.shape[0], self.basis.n + 3
        C = theta.permute(1, 0, 2).reshape(p, B * 2).numpy()  # (p, B*2): columns (b, u|v)
        # J[b, m, i, j] = d f_i / d x_j = sum_k c_k^i d f_k / d x_j + A_ij      (eq. 3)
        G = torch.from_numpy(np.asarray(self._D @ C)).reshape(2, self.M, B, 2)  # (j, m, b, i)
        J = G.permute(2, 1, 3, 0)  # (B, M, i, j)
        return J[0] if squeeze else J

    def distortion(self, x: Any, kind: str = "iso") -> torch.Tensor:
        """Isometric or conformal distortion (``inf`` at folds) on all of ``Z``.

        ``x`` as in :meth:`jacobians`; returns ``(M,)`` or ``(B, M)`` float64.
        """
        return _distortion(self.jacobians(x), kind)

    def local_maxima(self, D: torch.Tensor) -> torch.Tensor:
        """``D: (M,)`` on ``Z`` -> ``(M,)`` bool local maxima over the grid (3 x 3 neighbourhood;
        masked grids are scattered into the full grid with ``-inf`` outside the mask)."""
        D = self._field(D, "D")
        return grid_local_maxima(D, self.grid.shape, self.grid.index)

    # ------------------------------------------------------------------ Algorithm 1 update
    def update(self, active: ActiveSet, D: torch.Tensor, K: float, JS: Optional[torch.Tensor] = None,
               rank: Optional[torch.Tensor] = None, remove: bool = True) -> ActiveSet:
        """One active-set update of Algorithm 1.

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
        Returns:
            a new :class:`ActiveSet` (``active`` is not modified).
        """
        if not isinstance(active, ActiveSet):
            raise ValueError(f"active: expected an ActiveSet, got {type(active).__name__}")
        D = self._field(D, "D")
        K = float(K)
        if not np.isfinite(K) or K < 1.0:
            raise ValueError(f"K: a distortion bound must be finite and >= 1, got {K!r}")
        K_high, K_low = self.thresholds(K)
        R = D if rank is None else self._field(rank, "rank")
        is_max = grid_local_maxima(R, self.grid.shape, self.grid.index)
        cur = torch.zeros(self.M, dtype=torch.bool)
        cur[active.indices.cpu()] = True
        new = is_max & (D > K_high) & ~cur
        keep = cur & ~(D < K_low) if remove else cur
        removed = int((cur & ~keep).sum())
        idx = torch.nonzero(keep | new, as_tuple=True)[0]
        frames = active.frames
        if JS is not None:
            JS = JS.to(torch.float64).cpu()
            if tuple(JS.shape) != (self.M, 2):
                raise ValueError(f"JS: expected shape ({self.M}, 2), got {tuple(JS.shape)}")
            ins = torch.nonzero(new, as_tuple=True)[0]
            frames = frames.clone()
            frames[ins] = normalized_frames(JS[ins], frames[ins])  # eq. (27)
        log.debug("active set: %d -> %d (+%d, -%d), K_high=%.4g K_low=%.4g",
                  len(active), idx.numel(), int(new.sum()), removed, K_high, K_low)
        return ActiveSet(idx, frames, int(new.sum()), removed)

    def with_frames(self, active: ActiveSet, JS: torch.Tensor, where: Optional[torch.Tensor] = None
                    ) -> ActiveSet:
        """Frames updated by eq. (27) from ``JS: (M, 2)`` at the indices ``where`` (default all of
        ``Z``); returns a new :class:`ActiveSet` with the same active indices."""
        JS = JS.to(torch.float64).cpu()
        if tuple(JS.shape) != (self.M, 2):
            raise ValueError(f"JS: expected shape ({self.M}, 2), got {tuple(JS.shape)}")
        if where is None:
            frames = normalized_frames(JS, active.frames)
        else:
            frames = active.frames.clone()
            frames[where] = normalized_frames(JS[where], frames[where])
        return replace(active, frames=frames)

    # ------------------------------------------------------------------ helpers
    def _field(self, D: Any, name: str) -> torch.Tensor:
        if not isinstance(D, torch.Tensor):
            D = torch.as_tensor(np.asarray(D, dtype=np.float64))
        D = D.to(torch.float64).cpu()
        if D.ndim == 2 and D.shape[0] == 1:
            D = D[0]
        if tuple(D.shape) != (self.M,):
            raise ValueError(f"{name}: expected shape ({self.M},) (one value per collocation point), "
                             f"got {tuple(D.shape)}")
        if bool(torch.isnan(D).any()):
            raise ValueError(f"{name}: contains NaN")
        return D

    def _theta(self, x: Any) -> Tuple[torch.Tensor, bool]:
        from .mapping import PlanarMap

        n = self.basis.n
        if isinstance(x, PlanarMap):
            if x.basis is not self.basis and x.basis.n != n:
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
