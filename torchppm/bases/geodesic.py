"""Interior (geodesic) distances inside a mask on the pixel grid, for the shape-aware bases.

``"eikonal"``: a first-order Godunov upwind solution of ``|grad T| = 1`` by fast sweeping,
corrected by the detour ratio so that it is exact where the centre has a clear line of sight;
``"mcp"``: the 8-connected shortest path of :class:`skimage.graph.MCP_Geometric`. See
:mod:`torchppm.bases.shape_aware` for the scheme and its measured accuracy.
"""
from __future__ import annotations

import logging
import math
from typing import Any, Optional, Tuple

import numpy as np
from scipy import ndimage
from skimage.graph import MCP_Geometric

from ..domain import Domain

log = logging.getLogger(__name__)

__all__ = [
    "detour_ratio",
    "eikonal_distances",
    "extended_distances",
    "farthest_point_pixels",
    "geodesic_distances",
]


def _mask_np(domain: Domain) -> np.ndarray:
    if domain.mask is None:
        return np.ones(domain.shape, dtype=bool)
    return domain.mask.cpu().numpy().astype(bool)


def _sources(sources: Any) -> np.ndarray:
    return np.asarray(sources, dtype=np.int64).reshape(-1, 2)


def geodesic_distances(mask: np.ndarray, sources: Any) -> np.ndarray:
    """8-connected interior shortest-path (chamfer) distances, :class:`MCP_Geometric`.

    Args:
        mask: ``(H, W)`` bool, the pixels paths may use.
        sources: ``(n, 2)`` int ``(row, col)`` pixels inside the mask.
    Returns:
        ``(n, H, W)`` float64 distances in pixels, ``inf`` where unreachable (outside the mask
        or in another component).

    >>> m = np.ones((3, 5), dtype=bool)
    >>> geodesic_distances(m, [(0, 0)])[0, 0].tolist()
    [0.0, 1.0, 2.0, 3.0, 4.0]
    """
    finder = MCP_Geometric(np.where(mask, 1.0, np.inf), fully_connected=True)
    src = _sources(sources)
    out = np.empty((len(src),) + mask.shape, dtype=np.float64)
    for k, (r, c) in enumerate(src):  # one Dijkstra per centre
        out[k], _ = finder.find_costs([(int(r), int(c))])
    out[:, ~mask] = np.inf
    return out


def _sweep_orders(H: int, W: int, Wp: int):
    """Flat indices (grid padded by one pixel, row length ``Wp``) of the anti-diagonals and
    diagonals of an ``H x W`` grid, in the four Gauss-Seidel sweep orders."""
    I, J = np.mgrid[1:H + 1, 1:W + 1]
    flat = (I * Wp + J).ravel()
    orders = []
    for key in ((I + J).ravel(), (I - J).ravel()):
        srt = np.argsort(key, kind="stable")
        groups = np.split(flat[srt], np.flatnonzero(np.diff(key[srt])) + 1)
        orders += [groups, groups[::-1]]
    return orders


def _init_exact(mask: np.ndarray, src: np.ndarray, radius: float):
    """Mask pixels within ``radius`` of each source whose segment to it stays in the mask.

    Returns ``(source index, row, col, Euclidean distance)``, four ``(K,)`` arrays: the exact
    start values of :func:`eikonal_distances`."""
    H, W = mask.shape
    R = int(math.floor(radius))
    oy, ox = np.mgrid[-R:R + 1, -R:R + 1]
    keep = oy * oy + ox * ox <= radius * radius
    oy, ox = oy[keep], ox[keep]  # (K,) offsets of the disc
    r = src[:, 0, None] + oy[None]  # (n, K)
    c = src[:, 1, None] + ox[None]
    ok = (r >= 0) & (r < H) & (c >= 0) & (c < W)
    rc_, cc_ = np.clip(r, 0, H - 1), np.clip(c, 0, W - 1)
    ok &= mask[rc_, cc_]
    for t in np.linspace(0.0, 1.0, 4 * R + 3)[1:-1]:  # sample the segment to the source
        pr = np.clip(np.rint(src[:, 0, None] + t * oy[None]), 0, H - 1).astype(np.int64)
        pc = np.clip(np.rint(src[:, 1, None] + t * ox[None]), 0, W - 1).astype(np.int64)
        ok &= mask[pr, pc]
    k, j = np.nonzero(ok)
    return k, rc_[k, j], cc_[k, j], np.hypot(oy[j], ox[j]).astype(np.float64)


def eikonal_distances(mask: np.ndarray, sources: Any, init_radius: float = 4.0, tol: float = 1e-9,
                      max_rounds: int = 200) -> np.ndarray:
    """First-order upwind solution of ``|grad T| = 1`` inside ``mask`` by fast sweeping.

    Godunov update at a pixel whose smallest axis neighbours are ``lo <= hi``: ``T = lo + 1`` if
    ``hi - lo >= 1``, else ``(lo + hi + sqrt(2 - (hi - lo)^2)) / 2``. Mask pixels within
    ``init_radius`` pixels of a source and seen from it start (and stay) at their Euclidean
    distance. Rounds of four sweeps (each over the ``H + W - 1`` (anti-)diagonals, vectorised
    over a diagonal's pixels and all sources) run until no value changes by more than ``tol``.

    Args:
        mask: ``(H, W)`` bool; sources: ``(n, 2)`` int ``(row, col)`` mask pixels.
    Returns:
        ``(n, H, W)`` float64 distances in pixels, ``inf`` outside the mask / unreachable.

    >>> m = np.ones((3, 5), dtype=bool)
    >>> np.round(eikonal_distances(m, [(0, 0)])[0, 0], 6).tolist()
    [0.0, 1.0, 2.0, 3.0, 4.0]
    """
    src = _sources(sources)
    H, W = mask.shape
    n, Hp, Wp = len(src), H + 2, W + 2
    T = np.full((Hp * Wp, n), np.inf)  # pixel-major: a diagonal's gather reads whole rows
    pen = np.full((Hp * Wp, n), np.inf)  # 0 where a pixel may be updated, inf where fixed
    inner = (np.arange(1, H + 1)[:, None] * Wp + np.arange(1, W + 1)[None, :]).ravel()
    pen[inner[mask.ravel()]] = 0.0
    k, r, c, dist = _init_exact(mask, src, init_radius)
    flat = (r + 1) * Wp + (c + 1)
    T[flat, k] = dist
    pen[flat, k] = np.inf
    steps = [[(idx, idx - Wp, idx + Wp, idx - 1, idx + 1) for idx in groups]
             for groups in _sweep_orders(H, W, Wp)]
    with np.errstate(invalid="ignore"):
        for _ in range(max_rounds):
            before = T.copy()
            for order in steps:
                for idx, up, down, left, right in order:  # one diagonal, all its pixels and sources
                    a = np.minimum(T[up], T[down])
                    b = np.minimum(T[left], T[right])
                    lo = np.minimum(a, b)
                    gap = np.abs(a - b)
                    two = 0.5 * (a + b + np.sqrt(np.maximum(2.0 - gap * gap, 0.0)))
                    new = np.where(gap < 1.0, two, lo + 1.0) + pen[idx]
                    T[idx] = np.minimum(T[idx], new)
            finite = np.isfinite(before)
            if np.array_equal(finite, np.isfinite(T)) and \
                    float(np.max(before[finite] - T[finite], initial=0.0)) <= tol:
                break
        else:
            log.warning("eikonal_distances: not converged after %d rounds", max_rounds)
    return np.ascontiguousarray(T[inner].T.reshape(n, H, W))


def detour_ratio(mask: np.ndarray, sources: Any, distance: str = "eikonal",
                 dist: Optional[np.ndarray] = None) -> np.ndarray:
    """``d / |x - x_i|`` on the mask pixels (``1`` at the centre, ``inf`` unreachable / outside).

    ``distance="eikonal"``: ``T / T_free`` (module docstring); ``"mcp"``: chamfer distance over
    Euclidean (``dist`` may pass precomputed :func:`geodesic_distances`). Returns ``(n, H, W)``.

    >>> m = np.ones((3, 5), dtype=bool)
    >>> float(detour_ratio(m, [(1, 2)]).max())  # a convex mask: no detour
    1.0
    """
    src = _sources(sources)
    H, W = mask.shape
    if distance == "eikonal":
        T = eikonal_distances(mask, src)
        # free field of a corner source: by the reflection symmetry of the scheme it is the free
        # solution at offset (|dr|, |dc|) for any source
        Tf = eikonal_distances(np.ones((H, W), dtype=bool), [(0, 0)])[0]
        ref = Tf[np.abs(np.arange(H)[None, :, None] - src[:, 0, None, None]),
                 np.abs(np.arange(W)[None, None, :] - src[:, 1, None, None])]
    elif distance == "mcp":
        T = geodesic_distances(mask, src) if dist is None else dist
        rr, cc = np.mgrid[0:H, 0:W]
        ref = np.hypot(rr[None] - src[:, 0, None, None], cc[None] - src[:, 1, None, None])
    else:
        raise ValueError(f"distance: expected 'eikonal' or 'mcp', got {distance!r}")
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = np.where(ref > 0, T / np.where(ref > 0, ref, 1.0), 1.0)
    ratio[:, ~mask] = np.inf
    return ratio


def extended_distances(mask: np.ndarray, sources: Any, ratio: np.ndarray, pad: int) -> np.ndarray:
    """Pixel distances on the grid padded by ``pad``: ``|p - x_i| * ratio(q)``, ``q`` = ``p`` on
    the mask, else its nearest mask pixel. ``ratio: (n, H, W)`` -> ``(n, H + 2 pad, W + 2 pad)``.

    >>> m = np.ones((3, 5), dtype=bool)
    >>> extended_distances(m, [(1, 2)], detour_ratio(m, [(1, 2)]), pad=2).shape
    (1, 7, 9)
    """
    src = _sources(sources).astype(np.float64)
    H, W = mask.shape
    mp = np.pad(mask, pad, constant_values=False)
    _, (ir, ic) = ndimage.distance_transform_edt(~mp, return_indices=True)  # nearest mask pixel
    ext = np.pad(ratio, ((0, 0), (pad, pad), (pad, pad)), constant_values=np.inf)[:, ir, ic]
    rp = np.arange(-pad, H + pad, dtype=np.float64)[None, :, None] - src[:, 0, None, None]
    cp = np.arange(-pad, W + pad, dtype=np.float64)[None, None, :] - src[:, 1, None, None]
    with np.errstate(invalid="ignore"):
        out = np.sqrt(rp * rp + cp * cp) * ext
    return np.where(np.isnan(out), np.inf, out)  # 0 * inf: only at an unreachable centre


def farthest_point_pixels(mask: np.ndarray, n: int, seed: int = 0) -> Tuple[np.ndarray, np.ndarray]:
    """Farthest-point sampling of ``n`` mask pixels in the interior (MCP) distance.

    Starts at a mask pixel drawn by ``numpy.random.default_rng(seed)``; each next pixel maximises
    the distance to those chosen (ties: lowest flat index); unreachable components come first.
    Returns ``(pixels (n, 2) int (row, col), distances (n, H, W))``.

    >>> rc, _ = farthest_point_pixels(np.ones((5, 5), dtype=bool), 3)
    >>> rc.shape
    (3, 2)
    """
    rows, cols = np.nonzero(mask)
    first = int(np.random.default_rng(seed).integers(len(rows)))
    finder = MCP_Geometric(np.where(mask, 1.0, np.inf), fully_connected=True)
    picks = [(int(rows[first]), int(cols[first]))]
    dists = np.empty((n,) + mask.shape, dtype=np.float64)
    nearest = np.full(mask.shape, np.inf)
    big = np.finfo(np.float64).max
    for k in range(n):  # one Dijkstra per centre
        d, _ = finder.find_costs([picks[-1]])
        d[~mask] = np.inf
        dists[k] = d
        nearest = np.minimum(nearest, d)
        if k + 1 < n:
            score = np.where(mask, np.where(np.isinf(nearest), big, nearest), -1.0)
            picks.append(tuple(int(v) for v in np.unravel_index(int(np.argmax(score)), mask.shape)))
    return np.asarray(picks, dtype=np.int64), dists
