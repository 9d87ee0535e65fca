"""Shape-aware Gaussians (paper Sec. 6, "Shape aware bases").

``f_i(x) = exp(-d_i(x)^2 / (2 s^2))`` where ``d_i`` is the *interior* shortest-path distance
from centre ``x_i`` inside the mask (model units), instead of the Euclidean ``|x - x_i|``.

Scheme (all tabulated once, at construction; functional helpers below the imports):

1. **Interior distance** per centre on the pixel grid (``distance=``):

   * ``"eikonal"`` (default): the first-order Godunov upwind solution ``T`` of ``|grad T| = 1``
     inside the mask (``T = inf`` outside), by fast sweeping -- Gauss-Seidel over anti-diagonals,
     vectorised over the diagonal and over all centres -- started from exact Euclidean values
     within ``init_radius`` pixels of the centre. Its characteristics are straight rays that bend
     only around reflex corners (true geodesics), but a first-order scheme is ~1-3 % long.
     Hence the **detour ratio**: ``d = |x - x_i| * T(x) / T_free(x)`` with ``T_free`` the same
     scheme without obstacles. Where the rays from the centre are unobstructed (all of a convex
     mask, the part of any mask seen from the centre) ``T = T_free`` and ``d`` is the *exact*
     Euclidean distance; in the shadow of reflex corners the ratio carries the detour.
   * ``"mcp"``: the 8-connected shortest-path distance of :class:`skimage.graph.MCP_Geometric`
     (cost 1 on mask pixels, ``inf`` elsewhere). A chamfer metric: up to ``8.2 %`` long, with
     creases along 8 rays from the centre (jumps of up to ``0.8 |grad f|`` in the gradients),
     and blind to a notch whenever some 8-connected staircase of the same length avoids it.
     Kept as the literal "shortest path on the pixel graph"; farthest-point sampling uses it too.
2. **Extension** outside the mask (``Omega`` is the union of closed pixel cells and collocation
   grids reach beyond it): an outside pixel ``p`` takes the ratio ``d / |x - x_i|`` of its
   nearest mask pixel (Euclidean distance transform), times ``|p - x_i|``; a convex mask
   therefore extends exactly. The table covers the image plus ``pad`` pixels per side; beyond,
   coordinates are clamped (values frozen, the derivative along a clamped axis is 0).
3. ``f_i = exp(-d^2 / 2 s^2)`` is tabulated and **interpolated by a C^2 cubic B-spline**
   (``scipy.ndimage`` prefilter, mirror boundary) with a 4 x 4 stencil per point: the
   interpolant passes through the tabulated values, and gradients / Hessians are the exact
   derivatives of the interpolant (so they agree with autograd of the values to rounding).

Accuracy (measured, full 64 x 64 mask, ``s = 0.2`` = 12.6 px, ``pad = 8``, eikonal): against the
Euclidean :class:`~torchppm.bases.gaussian.GaussianBasis`, values within ``1e-6``, gradients
within ``1e-4`` (largest gradient ``3.0``), Hessians within ``0.04`` (largest ``25``): the
B-spline interpolation error. On non-convex masks the error is that of the distance in the
shadows (a few percent of the detour). Centres sit on pixel centres.

There is no known gradient modulus (the paper defers it), so :attr:`has_modulus` is ``False``
and :meth:`ShapeAwareGaussianBasis.grad_modulus` raises ``NotImplementedError``; certificates
report that they cannot give a number for this basis.
"""
from __future__ import annotations

import logging
import math
from typing import Any, Dict, Optional, Tuple

import numpy as np
import torch
from scipy import ndimage
from skimage.graph import MCP_Geometric

from .._checks import as_tensor, check_choice, check_finite, check_int, check_positive
from ..domain import Domain
from .base import Basis

__all__ = [
    "ShapeAwareGaussianBasis",
    "detour_ratio",
    "eikonal_distances",
    "extended_distances",
    "farthest_point_pixels",
    "geodesic_distances",
]

log = logging.getLogger(__name__)

#: pixels of tabulated field beyond the image on every side
_PAD = 8
#: elements of the ``(N, n)`` temporaries per chunk of points in evaluation (cache-sized)
_CHUNK_ELEMS = 1 << 16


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


def _bspline_weights(t: torch.Tensor, order: int):
    """Uniform cubic B-spline weights of the taps ``k-1 .. k+2`` for ``t = u - k in [0, 1)``:
    ``[(N, 4)]`` for derivatives ``0 .. order`` with respect to ``u``."""
    t2, t3, m = t * t, t * t * t, 1.0 - t
    w = [torch.stack([m * m * m, 3.0 * t3 - 6.0 * t2 + 4.0, -3.0 * t3 + 3.0 * t2 + 3.0 * t + 1.0, t3], -1) / 6.0]
    if order >= 1:
        w.append(torch.stack([-0.5 * m * m, 1.5 * t2 - 2.0 * t, -1.5 * t2 + t + 0.5, 0.5 * t2], -1))
    if order >= 2:
        w.append(torch.stack([m, 3.0 * t - 2.0, 1.0 - 3.0 * t, t], -1))
    return w


class ShapeAwareGaussianBasis(Basis):
    """Gaussians of the interior distance inside a mask, tabulated on the pixel grid.

    Args:
        domain: a :class:`Domain`; its mask (``Domain.from_mask``) bounds the paths (a domain
            without a mask uses the full rectangle).
        centers: ``(n, 2)`` centres in (x, y) model units; each is snapped to its nearest pixel
            centre, which must be a mask pixel (:attr:`centers` holds the snapped positions).
        width: ``s > 0`` (model units); default ``sqrt(area(Omega) / n)``.
        distance: ``"eikonal"`` (default) or ``"mcp"`` (module docstring).
        pad: pixels of tabulated field beyond the image on each side (integer ``>= 2``).

    Construction costs ``O(rounds * (H + W))`` vectorised sweeps over all centres at once
    (``"eikonal"``) or one Dijkstra per centre (``"mcp"``), and keeps ``n`` spline tables of
    ``(H + 2 pad)(W + 2 pad)`` float64 values.

    >>> yy, xx = np.mgrid[0:24, 0:24]
    >>> d = Domain.from_mask((xx - 12) ** 2 + (yy - 12) ** 2 <= 100)
    >>> b = ShapeAwareGaussianBasis.from_mask(d, n_centers=4)
    >>> b.n, b.has_modulus
    (4, False)
    """

    name = "shape_aware_gaussian"
    has_modulus = False

    def __init__(self, domain: Domain, centers: Any, width: Optional[float] = None,
                 distance: str = "eikonal", pad: int = _PAD) -> None:
        super().__init__(domain)
        pd = self._check_options(distance, pad, width)
        c = check_finite(as_tensor(centers, "centers", dtype=torch.float64), "centers").detach().cpu()
        if c.ndim != 2 or c.shape[1] != 2 or c.shape[0] < 1:
            raise ValueError(f"centers: expected shape (n, 2) with n >= 1 in (x, y) model units, got {tuple(c.shape)}")
        mask = _mask_np(domain)
        pix = torch.round(c * domain.scale).long().numpy()  # (n, 2) (col, row)
        H, W = domain.shape
        ok = (pix[:, 0] >= 0) & (pix[:, 0] < W) & (pix[:, 1] >= 0) & (pix[:, 1] < H)
        ok[ok] = mask[pix[ok, 1], pix[ok, 0]]
        if not ok.all():
            k = int(np.nonzero(~ok)[0][0])
            raise ValueError(f"centers: centre {k} at {c[k].tolist()} (model units) does not lie on a mask pixel")
        self._setup(np.stack([pix[:, 1], pix[:, 0]], axis=1), width, distance, pd, None)

    @staticmethod
    def _check_options(distance: Any, pad: Any, width: Any) -> int:
        check_choice(distance, "distance", ("eikonal", "mcp"))
        pd = check_int(pad, "pad", lo=2)
        if width is not None:
            check_positive(width, "width")
        return pd

    def _setup(self, rc: np.ndarray, width: Optional[float], distance: str, pad: int,
               dist: Optional[np.ndarray]) -> None:
        """Tabulate ``f_i`` for centre pixels ``rc (n, 2)`` (row, col); ``dist``: optional MCP
        distances already computed for them."""
        dom = self.domain
        mask = _mask_np(dom)
        n = rc.shape[0]
        if width is None:
            width = math.sqrt(float(mask.sum()) / dom.scale ** 2 / n)
        self.width = check_positive(width, "width")
        self.distance = distance
        self.pad = pad
        self.centers = torch.as_tensor(np.stack([rc[:, 1], rc[:, 0]], 1), dtype=torch.float64) / dom.scale
        ratio = detour_ratio(mask, rc, distance, dist)
        d = extended_distances(mask, rc, ratio, pad) / dom.scale  # model units
        f = np.exp(-0.5 * d * d / self.width ** 2)
        for ax in (1, 2):  # C^2 cubic spline coefficients of each field
            f = ndimage.spline_filter1d(f, order=3, axis=ax, mode="mirror")
        self._table_shape = f.shape[1:]  # (Hp, Wp)
        self._coef = torch.from_numpy(np.ascontiguousarray(f.reshape(n, -1).T))  # (Hp*Wp, n)

    @classmethod
    def from_mask(cls, domain: Domain, n_centers: int = 40, width: Optional[float] = None, seed: int = 0,
                  distance: str = "eikonal", pad: int = _PAD) -> "ShapeAwareGaussianBasis":
        """``n_centers`` centres by farthest-point sampling in the interior distance (seeded).

        See :func:`farthest_point_pixels`; with ``distance="mcp"`` its distance fields are reused.

        >>> yy, xx = np.mgrid[0:24, 0:24]
        >>> d = Domain.from_mask((xx - 12) ** 2 + (yy - 12) ** 2 <= 100)
        >>> ShapeAwareGaussianBasis.from_mask(d, n_centers=3, distance="mcp").centers.shape
        torch.Size([3, 2])
        """
        if not isinstance(domain, Domain):
            raise TypeError(f"domain: expected a torchppm.Domain, got {type(domain).__name__}")
        pd = cls._check_options(distance, pad, width)
        mask = _mask_np(domain)
        n_centers = check_int(n_centers, "n_centers", lo=1, hi=int(mask.sum()))  # at most the mask pixels
        rc, dist = farthest_point_pixels(mask, n_centers, check_int(seed, "seed"))
        self = cls.__new__(cls)
        Basis.__init__(self, domain)
        self._setup(rc, width, distance, pd, dist if distance == "mcp" else None)
        log.debug("shape-aware basis: %d centres by farthest-point sampling (seed %d)", n_centers, seed)
        return self

    @property
    def n(self) -> int:
        return int(self.centers.shape[0])

    # ------------------------------------------------------------------ serialisation
    def describe(self) -> Dict[str, Any]:
        return {"type": self.name, "width": self.width, "distance": self.distance, "pad": self.pad}

    def state(self) -> torch.Tensor:
        """The (snapped) centres ``(n, 2)`` float64 in model units."""
        return self.centers.clone()

    @classmethod
    def _from_description(cls, desc: Dict[str, Any], domain: Domain,
                          state: Optional[Any] = None) -> "ShapeAwareGaussianBasis":
        if state is None:
            raise ValueError("state: a shape-aware basis needs its state (the centres) to be rebuilt")
        return cls(domain, centers=state, width=desc["width"], distance=desc.get("distance", "eikonal"),
                   pad=desc.get("pad", _PAD))

    # ------------------------------------------------------------------ interpolation
    def _stencil(self, points: torch.Tensor, order: int):
        """Flat table indices ``(N, 4, 4)`` (row tap, column tap) and 1D weights.

        Returns ``idx, wx, wy`` with ``wx[d], wy[d]: (N, 4)`` the d-th derivatives (w.r.t. model
        units) of the cubic B-spline weights along x (columns) and y (rows).
        """
        s = self.domain.scale
        Hp, Wp = self._table_shape
        out = []
        for coord, size in ((points[:, 0], Wp), (points[:, 1], Hp)):
            u = coord * s + self.pad  # table index coordinate
            hi = size - 2.0 - 1e-9
            uc = u.clamp(1.0, hi)
            k = torch.floor(uc)
            w = _bspline_weights(uc - k, order)
            if order >= 1:
                inside = ((u >= 1.0) & (u <= hi)).to(u.dtype).unsqueeze(-1)  # clamped: derivative 0
                w = [w[0]] + [wd * (inside * s ** d) for d, wd in enumerate(w[1:], start=1)]
            out.append((k.long() - 1, w))
        (kx, wx), (ky, wy) = out
        offs = torch.arange(4, device=points.device)
        idx = (ky.unsqueeze(-1) + offs).unsqueeze(-1) * Wp + (kx.unsqueeze(-1) + offs).unsqueeze(-2)
        return idx, wx, wy

    def _taps(self, table: torch.Tensor, points: torch.Tensor, order: int):
        """Spline ``table: (Hp*Wp, m)`` at ``points: (N, 2)``: value ``(N, m)`` and derivative lists.

        Returns ``(v, [d/dx, d/dy] | None, [d2/dx2, d2/dxdy, d2/dy2] | None)``.
        """
        idx, wx, wy = self._stencil(points, order)
        N, m = points.shape[0], table.shape[1]
        v = table.new_zeros(N, m)
        g = [table.new_zeros(N, m) for _ in range(2)] if order >= 1 else None
        h = [table.new_zeros(N, m) for _ in range(3)] if order >= 2 else None
        for a in range(4):  # 16 stencil taps, each vectorised over points and fields
            for b in range(4):
                T = table[idx[:, a, b]]  # (N, m)
                v = v + (wy[0][:, a] * wx[0][:, b]).unsqueeze(-1) * T
                if order >= 1:
                    g[0] = g[0] + (wy[0][:, a] * wx[1][:, b]).unsqueeze(-1) * T
                    g[1] = g[1] + (wy[1][:, a] * wx[0][:, b]).unsqueeze(-1) * T
                if order >= 2:
                    h[0] = h[0] + (wy[0][:, a] * wx[2][:, b]).unsqueeze(-1) * T
                    h[1] = h[1] + (wy[1][:, a] * wx[1][:, b]).unsqueeze(-1) * T
                    h[2] = h[2] + (wy[2][:, a] * wx[0][:, b]).unsqueeze(-1) * T
        return v, g, h

    def _eval(self, points: torch.Tensor, order: int):
        """``points: (N, 2)`` -> values ``(N, n)``, gradients ``(N, n, 2)``, Hessians ``(N, n, 2, 2)``."""
        table = self._coef.to(dtype=points.dtype, device=points.device)
        N, n = points.shape[0], self.n
        if N == 0:
            z = points.new_zeros
            return z(0, n), (z(0, n, 2) if order >= 1 else None), (z(0, n, 2, 2) if order >= 2 else None)
        chunk = max(1, _CHUNK_ELEMS // max(1, n))
        V, G, Hs = [], [], []
        for s in range(0, N, chunk):
            v, g, h = self._taps(table, points[s:s + chunk], order)
            V.append(v)
            if order >= 1:
                G.append(torch.stack(g, -1))
            if order >= 2:
                Hs.append(torch.stack([torch.stack([h[0], h[1]], -1), torch.stack([h[1], h[2]], -1)], -2))
        return (torch.cat(V, 0), torch.cat(G, 0) if order >= 1 else None,
                torch.cat(Hs, 0) if order >= 2 else None)

    def combine(self, coeffs: torch.Tensor, points: torch.Tensor, order: int = 1
                ) -> Tuple[torch.Tensor, Optional[torch.Tensor]]:
        """``sum_i c_i f_i`` at ``points: (N, 2)``: values ``(B, N, 2)``, Jacobians ``(B, N, 2, 2)``.

        The fields are combined first (one ``(Hp*Wp, n) @ (n, 2B)`` product), then a single
        ``2B``-channel spline is interpolated: cost independent of ``n`` per point.
        Differentiable in ``coeffs``.
        """
        B, n = coeffs.shape[0], self.n
        table = self._coef.to(dtype=coeffs.dtype, device=coeffs.device) @ coeffs.permute(1, 0, 2).reshape(n, 2 * B)
        pts = points.to(dtype=coeffs.dtype, device=coeffs.device)
        vs, Js = [], []
        chunk = max(1, _CHUNK_ELEMS // (2 * B))
        for s in range(0, pts.shape[0], chunk):
            v, g, _ = self._taps(table, pts[s:s + chunk], min(order, 1))
            vs.append(v.reshape(-1, B, 2).permute(1, 0, 2))
            if order >= 1:
                Js.append(torch.stack(g, -1).reshape(-1, B, 2, 2).permute(1, 0, 2, 3))
        v = torch.cat(vs, 1) if vs else coeffs.new_zeros(B, 0, 2)
        J = (torch.cat(Js, 1) if Js else coeffs.new_zeros(B, 0, 2, 2)) if order >= 1 else None
        return v, J

    # ------------------------------------------------------------------ modulus
    def grad_modulus(self, t: Any) -> torch.Tensor:
        """Not available: raises ``NotImplementedError`` (no modulus is known for this basis)."""
        raise NotImplementedError(
            "shape_aware_gaussian: no gradient modulus is known for this basis (paper Sec. 6 defers it), "
            "so a certificate cannot give a number for maps over it")

    def __repr__(self) -> str:
        return f"ShapeAwareGaussianBasis(n={self.n}, width={self.width:.4g}, domain={self.domain.shape})"
