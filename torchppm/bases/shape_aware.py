"""Shape-aware Gaussians (paper Sec. 6, "Shape aware bases").

``f_i(x) = exp(-d_i(x)^2 / (2 s^2))`` where ``d_i`` is the *interior* shortest-path distance
from centre ``x_i`` inside the mask (model units), instead of the Euclidean ``|x - x_i|``.

Scheme (all tabulated once, at construction):

1. **Geodesic distance** per centre on the pixel grid: :class:`skimage.graph.MCP_Geometric`
   with cost 1 on mask pixels and ``inf`` elsewhere (8-connected steps of length 1 and
   ``sqrt 2``). Such a chamfer distance ``D`` over-estimates the Euclidean one by up to
   ``1/cos(22.5 deg) - 1 = 8.2 %`` and has creases along 8 rays from the centre, which would
   put jumps of up to ``0.8 |grad f|`` into the gradients.
2. **Detour-ratio correction**: ``d = |x - x_i| * D / D_free`` where ``D_free`` is the same
   chamfer distance without obstacles (closed form ``max(|a|, |b|) + (sqrt 2 - 1) min(|a|, |b|)``
   for a pixel offset ``(a, b)``). Wherever a shortest chamfer path is unobstructed (everywhere
   in a convex mask, and in the part of any mask seen from the centre) ``D = D_free`` and ``d``
   is the *exact* Euclidean distance; in the shadow of reflex corners ``d > |x - x_i|`` is
   continuous and carries the chamfer's anisotropy (within 8.2 %) only through the detour ratio.
3. **Extension** outside the mask (``Omega`` is the union of closed pixel cells and collocation
   grids reach beyond it): an outside pixel takes the ratio ``D / D_free`` of its nearest mask
   pixel (Euclidean distance transform), so a convex mask extends exactly. The table covers the
   image plus ``pad`` pixels per side; beyond, coordinates are clamped (values frozen, the
   derivative along a clamped axis is 0).
4. ``f_i = exp(-d^2 / 2 s^2)`` is tabulated and **interpolated by a C^2 cubic B-spline**
   (``scipy.ndimage`` prefilter, mirror boundary) with a 4 x 4 stencil per point: the
   interpolant passes through the tabulated values, and gradients / Hessians are the exact
   derivatives of the interpolant (they agree with autograd of the values to rounding).
   Accuracy against Euclidean Gaussians on a full 64 x 64 mask, ``s = 0.2``: see the tests
   (max value error ~1e-5, gradient error ~1e-3 relative to the largest gradient).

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

from .._checks import as_tensor, check_finite, check_positive
from ..domain import Domain
from .base import Basis
from .bspline import cubic_bspline

__all__ = ["ShapeAwareGaussianBasis", "geodesic_distances", "farthest_point_pixels", "corrected_distances"]

log = logging.getLogger(__name__)

#: pixels of tabulated field beyond the image on every side
_PAD = 8
#: bytes budget of the ``(N, n)`` temporaries per chunk of points in evaluation
_CHUNK_ELEMS = 2_000_000


def _mask_np(domain: Domain) -> np.ndarray:
    if domain.mask is None:
        return np.ones(domain.shape, dtype=bool)
    return domain.mask.cpu().numpy().astype(bool)


def _mcp(mask: np.ndarray) -> MCP_Geometric:
    """8-connected geometric path finder on ``mask (H, W)`` (cost 1 inside, ``inf`` outside)."""
    return MCP_Geometric(np.where(mask, 1.0, np.inf), fully_connected=True)


def geodesic_distances(mask: np.ndarray, sources: np.ndarray) -> np.ndarray:
    """Interior 8-connected shortest-path (chamfer) distances in pixels.

    Args:
        mask: ``(H, W)`` bool, the pixels paths may use.
        sources: ``(n, 2)`` int ``(row, col)`` pixels inside the mask.
    Returns:
        ``(n, H, W)`` float64 distances (pixel units), ``inf`` where unreachable (outside the
        mask or in another component).
    """
    finder = _mcp(mask)
    out = np.empty((len(sources),) + mask.shape, dtype=np.float64)
    for k, (r, c) in enumerate(np.asarray(sources, dtype=np.int64)):  # one Dijkstra per centre
        out[k], _ = finder.find_costs([(int(r), int(c))])
    out[:, ~mask] = np.inf
    return out


def farthest_point_pixels(mask: np.ndarray, n: int, seed: int = 0) -> Tuple[np.ndarray, np.ndarray]:
    """Geodesic farthest-point sampling of ``n`` mask pixels, started at a seeded random pixel.

    Each new pixel maximises the interior distance (:func:`geodesic_distances`) to those already
    chosen (ties: lowest flat index); unreachable components are visited first. Returns
    ``(pixels (n, 2) int (row, col), distances (n, H, W))``.
    """
    rows, cols = np.nonzero(mask)
    first = int(np.random.default_rng(seed).integers(len(rows)))
    finder = _mcp(mask)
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


def corrected_distances(mask: np.ndarray, sources: np.ndarray, dist: np.ndarray, pad: int) -> np.ndarray:
    """Detour-ratio corrected distances on the padded pixel grid (module docstring, steps 2-3).

    Args:
        mask: ``(H, W)`` bool; sources: ``(n, 2)`` int ``(row, col)``;
        dist: ``(n, H, W)`` from :func:`geodesic_distances`; pad: pixels added per side.
    Returns:
        ``(n, H + 2 pad, W + 2 pad)`` float64 pixel distances ``|p - x_i| * D(q) / D_free(q)``,
        ``q`` = ``p`` on the mask, else the nearest mask pixel; ``inf`` where unreachable.
    """
    H, W = mask.shape
    src = np.asarray(sources, dtype=np.float64)
    r = np.arange(H, dtype=np.float64)[None, :, None] - src[:, 0, None, None]  # (n, H, 1)
    c = np.arange(W, dtype=np.float64)[None, None, :] - src[:, 1, None, None]  # (n, 1, W)
    ar, ac = np.abs(r), np.abs(c)
    free = np.maximum(ar, ac) + (math.sqrt(2.0) - 1.0) * np.minimum(ar, ac)  # 8-chamfer, no obstacles
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = np.where(free > 0, dist / np.where(free > 0, free, 1.0), 1.0)
    mp = np.pad(mask, pad, constant_values=False)
    _, (ir, ic) = ndimage.distance_transform_edt(~mp, return_indices=True)  # nearest mask pixel
    ratio = np.pad(ratio, ((0, 0), (pad, pad), (pad, pad)), constant_values=np.inf)[:, ir, ic]
    rp = np.arange(-pad, H + pad, dtype=np.float64)[None, :, None] - src[:, 0, None, None]
    cp = np.arange(-pad, W + pad, dtype=np.float64)[None, None, :] - src[:, 1, None, None]
    euclid = np.sqrt(rp * rp + cp * cp)
    with np.errstate(invalid="ignore"):
        out = euclid * ratio
    return np.where(np.isnan(out), np.inf, out)  # 0 * inf cannot happen at a (reachable) centre


class ShapeAwareGaussianBasis(Basis):
    """Gaussians of the interior (geodesic) distance inside a mask, tabulated on the pixel grid.

    Args:
        domain: a :class:`Domain`; its mask (``Domain.from_mask``) bounds the paths (a domain
            without a mask uses the full rectangle).
        centers: ``(n, 2)`` centres in (x, y) model units; each is snapped to its nearest pixel
            centre, which must be a mask pixel (:attr:`centers` holds the snapped positions).
        width: ``s > 0`` (model units); default ``sqrt(area(Omega) / n)``.
        pad: pixels of tabulated field beyond the image on each side (integer ``>= 2``).

    Construction runs one Dijkstra per centre on the ``H x W`` grid and keeps ``n`` spline
    tables of ``(H + 2 pad) (W + 2 pad)`` float64 values.
    """

    name = "shape_aware_gaussian"
    has_modulus = False

    def __init__(self, domain: Domain, centers: Any, width: Optional[float] = None, pad: int = _PAD) -> None:
        super().__init__(domain)
        pd = self._check_pad(pad)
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
        rc = np.stack([pix[:, 1], pix[:, 0]], axis=1)
        self._setup(rc, geodesic_distances(mask, rc), width, pd)

    @staticmethod
    def _check_pad(pad: Any) -> int:
        if isinstance(pad, bool) or not isinstance(pad, (int, np.integer)) or int(pad) < 2:
            raise ValueError(f"pad: expected an integer >= 2, got {pad!r}")
        return int(pad)

    def _setup(self, rc: np.ndarray, dist: np.ndarray, width: Optional[float], pad: int) -> None:
        """Tabulate ``f_i`` from centre pixels ``rc (n, 2)`` (row, col) and distances ``(n, H, W)``."""
        dom = self.domain
        mask = _mask_np(dom)
        n = rc.shape[0]
        if width is None:
            width = math.sqrt(float(mask.sum()) / dom.scale ** 2 / n)
        self.width = check_positive(width, "width")
        self.pad = pad
        self.centers = torch.as_tensor(np.stack([rc[:, 1], rc[:, 0]], 1), dtype=torch.float64) / dom.scale
        d = corrected_distances(mask, rc, dist, pad) / dom.scale  # model units
        f = np.exp(-0.5 * d * d / self.width ** 2)
        for ax in (1, 2):  # C^2 cubic spline coefficients of each field
            f = ndimage.spline_filter1d(f, order=3, axis=ax, mode="mirror")
        self._table_shape = f.shape[1:]  # (Hp, Wp)
        self._coef = torch.from_numpy(np.ascontiguousarray(f.reshape(n, -1).T))  # (Hp*Wp, n)

    @classmethod
    def from_mask(cls, domain: Domain, n_centers: int = 40, width: Optional[float] = None, seed: int = 0,
                  pad: int = _PAD) -> "ShapeAwareGaussianBasis":
        """``n_centers`` centres by geodesic farthest-point sampling inside the mask (seeded).

        The first centre is a mask pixel drawn with ``numpy.random.default_rng(seed)``; each next
        one is the mask pixel farthest (in interior distance) from those chosen. The distance
        fields computed on the way are reused for the basis.
        """
        if not isinstance(domain, Domain):
            raise ValueError(f"domain: expected a torchppm.Domain, got {type(domain).__name__}")
        pd = cls._check_pad(pad)
        mask = _mask_np(domain)
        if isinstance(n_centers, bool) or not isinstance(n_centers, (int, np.integer)) \
                or not 1 <= int(n_centers) <= int(mask.sum()):
            raise ValueError(f"n_centers: expected an integer in [1, {int(mask.sum())}] (mask pixels), got {n_centers!r}")
        if width is not None:
            check_positive(width, "width")
        rc, dist = farthest_point_pixels(mask, int(n_centers), seed)
        self = cls.__new__(cls)
        Basis.__init__(self, domain)
        self._setup(rc, dist, width, pd)
        log.debug("shape-aware basis: %d centres by farthest-point sampling (seed %d)", n_centers, seed)
        return self

    @property
    def n(self) -> int:
        return int(self.centers.shape[0])

    # ------------------------------------------------------------------ serialisation
    def describe(self) -> Dict[str, Any]:
        return {"type": self.name, "width": self.width, "pad": self.pad}

    def state(self) -> torch.Tensor:
        """The (snapped) centres ``(n, 2)`` float64 in model units."""
        return self.centers.clone()

    @classmethod
    def _from_description(cls, desc: Dict[str, Any], domain: Domain,
                          state: Optional[Any] = None) -> "ShapeAwareGaussianBasis":
        if state is None:
            raise ValueError("state: a shape-aware basis needs its state (the centres) to be rebuilt")
        return cls(domain, centers=state, width=desc["width"], pad=desc.get("pad", _PAD))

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
            uc = u.clamp(1.0, size - 2.0 - 1e-9)
            k0 = torch.floor(uc).long() - 1
            offs = torch.arange(4, device=points.device)
            t = uc.unsqueeze(-1) - (k0.unsqueeze(-1) + offs).to(u.dtype) + 2.0  # in (0, 4)
            inside = ((u >= 1.0) & (u <= size - 2.0 - 1e-9)).to(u.dtype).unsqueeze(-1)
            w = [cubic_bspline(t, 0)]
            if order >= 1:
                w.append(cubic_bspline(t, 1) * s * inside)
            if order >= 2:
                w.append(cubic_bspline(t, 2) * s * s * inside)
            out.append((k0, w))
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
