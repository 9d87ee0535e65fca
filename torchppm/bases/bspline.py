"""Uniform cubic tensor-product B-splines on a control lattice over the domain.

``f_k(x, y) = B((x - x0)/dx - i) * B((y - y0)/dy - j)`` with ``k = j * gx + i``, where ``B`` is
the cubic B-spline on ``[0, 4]`` of paper eq. (39) (corrected on ``2 <= t <= 3``) and the lattice
is placed so that the ``gx x gy`` functions form a partition of unity on the whole
bounding rectangle of the domain: ``x0 = -3 dx``, ``dx = x_max / (gx - 3)``.
"""
from __future__ import annotations

from typing import Any, Dict, Optional, Sequence, Tuple, Union

import numpy as np
import scipy.sparse as sp
import torch

from .._checks import check_int
from ..domain import Domain
from .base import Basis, as_t

__all__ = ["BSplineBasis", "cubic_bspline"]


def cubic_bspline(t: torch.Tensor, derivative: int = 0) -> torch.Tensor:
    """Cubic B-spline of eq. (39) on ``[0, 4]`` (zero outside) or its 1st/2nd derivative.

    The piece on ``2 <= t <= 3`` is ``((4 - t)^3 - 4 (3 - t)^3) / 6``; the extracted text's
    ``(t - 3)^3`` breaks the partition of unity.

    >>> cubic_bspline(torch.tensor([0.0, 1.0, 2.0, 3.0, 4.0], dtype=torch.float64)) * 6
    tensor([0., 1., 4., 1., 0.], dtype=torch.float64)
    """
    a = t
    b = t - 1.0
    c = 3.0 - t
    d = 4.0 - t
    if derivative == 0:
        p0 = a ** 3 / 6.0
        p1 = (a ** 3 - 4.0 * b ** 3) / 6.0
        p2 = (d ** 3 - 4.0 * c ** 3) / 6.0
        p3 = d ** 3 / 6.0
    elif derivative == 1:
        p0 = a ** 2 / 2.0
        p1 = (a ** 2 - 4.0 * b ** 2) / 2.0
        p2 = (-d ** 2 + 4.0 * c ** 2) / 2.0
        p3 = -d ** 2 / 2.0
    elif derivative == 2:
        p0 = a
        p1 = a - 4.0 * b
        p2 = d - 4.0 * c
        p3 = d
    else:
        check_int(derivative, "derivative", lo=0, hi=2)
        raise ValueError(f"derivative: expected 0, 1 or 2, got {derivative!r}")
    out = torch.where(t < 1.0, p0, torch.where(t < 2.0, p1, torch.where(t < 3.0, p2, p3)))
    return torch.where((t >= 0.0) & (t <= 4.0), out, torch.zeros_like(out))


class BSplineBasis(Basis):
    """Uniform cubic tensor-product B-splines.

    Args:
        domain: the image domain.
        grid: ``(gx, gy)`` control points per axis in (x, y) order (an int for both); ``>= 4``.
            ``n = gx * gy``; coefficient ``k = j * gx + i`` (row-major, y outer).

    >>> b = BSplineBasis(Domain.from_shape(33, 65), (8, 6))
    >>> b.n, b.knot_spacing == min(b.spacing), round(b.spacing[0], 6)
    (48, True, 0.2)
    """

    name = "bspline"
    reproduces_affine = True

    def __init__(self, domain: Domain, grid: Union[int, Sequence[int]] = (16, 16)) -> None:
        super().__init__(domain)
        g = (int(grid), int(grid)) if isinstance(grid, (int, np.integer)) else tuple(int(v) for v in grid)
        if len(g) != 2 or min(g) < 4:
            raise ValueError(f"grid: expected (gx, gy) with at least 4 control points per axis, got {grid!r}")
        self.grid = g
        xm, ym = domain.extent
        self.spacing = (xm / (g[0] - 3), ym / (g[1] - 3))
        self.origin = (-3.0 * self.spacing[0], -3.0 * self.spacing[1])

    @property
    def n(self) -> int:
        return self.grid[0] * self.grid[1]

    @property
    def knot_spacing(self) -> float:
        """The smaller knot spacing ``Delta`` (model units), used by the modulus."""
        return min(self.spacing)

    def describe(self) -> Dict[str, Any]:
        return {"type": self.name, "grid": list(self.grid)}

    def cache_key(self) -> Optional[Tuple[Any, ...]]:
        """``("bspline", grid, height, width, spacing)`` on a rectangle (a masked domain: ``None``).

        >>> BSplineBasis(Domain.from_shape(33, 65), (8, 6)).cache_key()
        ('bspline', (8, 6), 33, 65, (1.0, 1.0))
        """
        d = self.domain
        return None if d.mask is not None else ("bspline", self.grid, d.height, d.width, tuple(d.spacing))

    # ------------------------------------------------------------------ 1D factors
    def _axis(self, coord: torch.Tensor, axis: int, order: int
              ) -> Tuple[torch.Tensor, Sequence[torch.Tensor]]:
        """For coordinates ``(N,)``: first index ``(N,)`` of the 4 supported functions and
        their values / derivatives ``(N, 4)`` w.r.t. the coordinate (model units)."""
        g, dlt, o = self.grid[axis], self.spacing[axis], self.origin[axis]
        u = (coord - o) / dlt
        k = torch.clamp(torch.floor(u), 3, g - 1).long()
        j0 = k - 3
        offs = torch.arange(4, device=coord.device)
        arg = u.unsqueeze(-1) - (j0.unsqueeze(-1) + offs).to(u.dtype)  # (N, 4)
        facs = [cubic_bspline(arg, 0)]
        if order >= 1:
            facs.append(cubic_bspline(arg, 1) / dlt)
        if order >= 2:
            facs.append(cubic_bspline(arg, 2) / dlt ** 2)
        return j0, facs

    def _local(self, points: torch.Tensor, order: int):
        """Sparse form: flat indices ``(N, 16)`` and values/derivatives ``(N, 16[, 2[, 2]])``."""
        ix, fx = self._axis(points[:, 0], 0, order)
        iy, fy = self._axis(points[:, 1], 1, order)
        offs = torch.arange(4, device=points.device)
        idx = ((iy.unsqueeze(-1) + offs).unsqueeze(-1) * self.grid[0]
               + (ix.unsqueeze(-1) + offs).unsqueeze(-2)).reshape(-1, 16)  # (N, 4y, 4x)

        def outer(a, b):  # a: y-factor, b: x-factor -> (N, 16)
            return (a.unsqueeze(-1) * b.unsqueeze(-2)).reshape(-1, 16)

        vals = outer(fy[0], fx[0])
        grads = hess = None
        if order >= 1:
            grads = torch.stack([outer(fy[0], fx[1]), outer(fy[1], fx[0])], dim=-1)
        if order >= 2:
            hxx, hxy, hyy = outer(fy[0], fx[2]), outer(fy[1], fx[1]), outer(fy[2], fx[0])
            hess = torch.stack([torch.stack([hxx, hxy], -1), torch.stack([hxy, hyy], -1)], -2)
        return idx, vals, grads, hess

    def _eval(self, points: torch.Tensor, order: int):
        idx, vals, grads, hess = self._local(points, order)
        N, n = points.shape[0], self.n
        rows = torch.arange(N, device=points.device).unsqueeze(-1).expand(-1, 16)
        V = points.new_zeros(N, n)
        V.index_put_((rows, idx), vals, accumulate=True)
        G = H = None
        if order >= 1:
            G = points.new_zeros(N, n, 2)
            G.index_put_((rows, idx), grads, accumulate=True)
        if order >= 2:
            H = points.new_zeros(N, n, 2, 2)
            H.index_put_((rows, idx), hess, accumulate=True)
        return V, G, H

    # ------------------------------------------------------------------ fast paths
    def combine(self, coeffs: torch.Tensor, points: torch.Tensor, order: int = 1):
        """Sparse path: each point touches 16 coefficients."""
        idx, vals, grads, _ = self._local(points.to(coeffs.dtype), order)
        c = coeffs[:, idx]  # (B, N, 16, 2)
        v = torch.einsum("nk,bnki->bni", vals, c)
        J = torch.einsum("nkj,bnki->bnij", grads, c) if order >= 1 else None
        return v, J

    def axis_matrices(self, coord: torch.Tensor, axis: int, order: int = 1):
        """Dense 1D factor matrices ``(len(coord), g_axis)`` for derivatives ``0..order``."""
        j0, facs = self._axis(coord, axis, order)
        g = self.grid[axis]
        offs = torch.arange(4, device=coord.device)
        cols = j0.unsqueeze(-1) + offs
        rows = torch.arange(coord.shape[0], device=coord.device).unsqueeze(-1).expand(-1, 4)
        mats = []
        for f in facs:
            M = coord.new_zeros(coord.shape[0], g)
            M.index_put_((rows, cols), f, accumulate=True)
            mats.append(M)
        return mats

    def grid_planes(self, coeffs: torch.Tensor, xs: torch.Tensor, ys: torch.Tensor, order: int = 1,
                    values: bool = True):
        """Separable path: ``By @ C @ Bx^T`` per component (two small matrix products).

        Returns value planes ``(B, 2, ny, nx)`` (``None`` if not ``values``) and Jacobian planes
        ``(B, 2, 2, ny, nx)`` with ``[:, i, j] = d f_i / d x_j`` (``None`` for order 0).
        """
        for _, v, J in self.iter_grid_planes(coeffs, xs, ys, ys.shape[0], order, values):
            return v, J

    def grid_tables(self, xs: torch.Tensor, ys: torch.Tensor, order: int = 1):
        """The 1D factor matrices of the lattice ``xs x ys`` for :meth:`iter_grid_planes`:
        ``(Bx^T per derivative (g_x, nx), By per derivative (ny, g_y))``."""
        Bx = [m.transpose(0, 1).contiguous() for m in self.axis_matrices(xs, 0, order)]
        return Bx, self.axis_matrices(ys, 1, order)

    def iter_grid_planes(self, coeffs: torch.Tensor, xs: torch.Tensor, ys: torch.Tensor, rows: int,
                         order: int = 1, values: bool = False, tables=None):
        """Tiles of :meth:`grid_planes` over ``rows`` grid rows at a time; the 1D factor
        matrices are built once (or passed as ``tables``, :meth:`grid_tables` of ``xs, ys`` in
        ``coeffs``' dtype). Yields ``(row_slice, values | None, jacobian | None)``."""
        dt = coeffs.dtype
        Bx, By = self.grid_tables(xs.to(dt), ys.to(dt), order) if tables is None else tables
        B = coeffs.shape[0]
        C = coeffs.reshape(B, self.grid[1], self.grid[0], 2).permute(0, 3, 1, 2)  # (B, 2, gy, gx)
        CX = [torch.matmul(C, m) for m in Bx]  # (B, 2, gy, nx): contract x first, once
        ny = ys.shape[0]
        for s in range(0, ny, max(1, int(rows))):
            sl = slice(s, min(ny, s + max(1, int(rows))))
            v = torch.matmul(By[0][sl], CX[0]) if values else None
            J = None
            if order >= 1:
                J = torch.stack([torch.matmul(By[0][sl], CX[1]), torch.matmul(By[1][sl], CX[0])], dim=2)
            yield sl, v, J

    def design(self, points: Any, order: int = 1):
        p = self._pts(points)
        idx, vals, grads, _ = self._local(p, min(order, 1))
        N = p.shape[0]
        rows = np.repeat(np.arange(N), 16)
        cols = idx.cpu().numpy().reshape(-1)

        def mk(v):
            m = sp.csr_matrix((v.cpu().numpy().reshape(-1), (rows, cols)), shape=(N, self.n))
            m.sum_duplicates()
            return m

        mats = [mk(vals)]
        if order >= 1:
            mats += [mk(grads[..., 0]), mk(grads[..., 1])]
        return tuple(mats)

    # ------------------------------------------------------------------ modulus
    def grad_modulus(self, t: Any) -> torch.Tensor:
        """Table 1: ``omega_gradF(t) = 4 / (3 Delta^2) t`` with ``Delta`` the smaller spacing."""
        return 4.0 / (3.0 * self.knot_spacing ** 2) * as_t(t)

    # ------------------------------------------------------------------ refinement
    def refine(self) -> "BSplineBasis":
        """The basis with knot spacing halved: ``(2 g - 3)`` control points per axis."""
        return BSplineBasis(self.domain, (2 * self.grid[0] - 3, 2 * self.grid[1] - 3))

    def refinement_matrix(self) -> torch.Tensor:
        """``R: (n_fine, n)`` with ``c_fine = R @ c`` reproducing the same spline exactly.

        Uses the cubic subdivision mask ``(1, 4, 6, 4, 1) / 8`` per axis (knot insertion).
        """
        Rx = _refine_1d(self.grid[0])
        Ry = _refine_1d(self.grid[1])
        return torch.kron(Ry, Rx)


def _refine_1d(g: int) -> torch.Tensor:
    """1D knot-insertion matrix ``(2g - 3, g)`` for a lattice starting at ``-3 delta``.

    Coarse function ``j`` spans ``[j, j+4]`` (coarse units) = ``[2j, 2j+8]`` fine units and
    equals ``sum_r w_r Bfine_{2j + r}`` with ``w = (1, 4, 6, 4, 1) / 8``. With the fine lattice
    also starting at ``-3 delta_fine``, fine index = ``2j + r - 3``.
    """
    gf = 2 * g - 3
    R = torch.zeros(gf, g, dtype=torch.float64)
    w = torch.tensor([1.0, 4.0, 6.0, 4.0, 1.0], dtype=torch.float64) / 8.0
    for j in range(g):
        for r in range(5):
            f = 2 * j + r - 3
            if 0 <= f < gf:
                R[f, j] += w[r]
    return R
