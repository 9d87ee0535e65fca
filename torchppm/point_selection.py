"""Point selection on the collocation set: fold-aware ranking, grid local maxima and
farthest-point sampling.

Paper Sec. 5, "Activation of constraints": the local maxima (3 x 3 grid neighbourhood) of the
distortion are the points inserted into the active set ``Z'``; the always-active set ``Z''``
is a seeded farthest-point set. :mod:`torchppm.collocation` applies these rules (and
re-exports the functions).
"""
from __future__ import annotations

import math
from typing import Optional, Tuple

import numpy as np
import torch
import torch.nn.functional as F

from .distortion import similarity_parts

__all__ = ["farthest_point_sampling", "fold_aware_rank", "grid_local_maxima"]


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

    >>> J = torch.tensor([[[2.0, 0.0], [0.0, 1.0]], [[-1.0, 0.0], [0.0, 1.0]]])  # a stretch, a fold
    >>> D = torch.tensor([2.0, float("inf")])
    >>> r = fold_aware_rank(J, D)
    >>> r[0].item(), bool(r[1] > 1e29)
    (2.0, True)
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

    >>> D = torch.tensor([0.0, 3.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 2.0])  # 3 x 3, row-major
    >>> grid_local_maxima(D, (3, 3)).nonzero().flatten().tolist()
    [1, 8]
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

    >>> pts = torch.tensor([[0.0, 0.0], [0.1, 0.0], [1.0, 1.0], [0.0, 1.0]])
    >>> sorted(farthest_point_sampling(pts, 3, seed=0).tolist())
    [1, 2, 3]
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
