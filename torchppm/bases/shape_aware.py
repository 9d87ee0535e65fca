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

from .._checks import as_tensor, check_choice, check_finite, check_int, check_positive
from ..domain import Domain
from .base import Basis
from .geodesic import _mask_np, detour_ratio, extended_distances, farthest_point_pixels

__all__ = ["ShapeAwareGaussianBasis"]

log = logging.getLogger(__name__)

#: pixels of tabulated field beyond the image on every side
_PAD = 8
#: elements of the ``(N, n)`` temporaries per chunk of points in evaluation (cache-sized)
_CHUNK_ELEMS = 1 << 16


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
