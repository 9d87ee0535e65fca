"""Gaussian radial basis functions (paper Table 1).

``f_i(x) = exp(-|x - x_i|^2 / (2 s^2))`` with centres ``x_i`` (model units) and width ``s``.
The gradient modulus is ``omega_gradF(t) = t / s^2`` (Appendix A: ``||H f_i||_2 <= 1/s^2``,
attained at the centre, then Lemma 3).

Centres are either given explicitly or placed on a ``gx x gy`` lattice spanning the bounding
rectangle of the domain (corners included). Because a Gaussian factorises,
``exp(-((x - a)^2 + (y - b)^2) / 2s^2) = g_a(x) g_b(y)``, sums on a regular grid are two
matrix products with inner dimension ``n`` for *any* centres (:meth:`GaussianBasis.iter_grid_planes`).
"""
from __future__ import annotations

import math
from typing import Any, Dict, Iterator, Optional, Sequence, Tuple, Union

import numpy as np
import torch

from .._checks import as_tensor, check_finite, check_positive
from ..domain import Domain
from .base import Basis, as_t

__all__ = ["GaussianBasis", "check_modulus_t", "domain_area", "radial_combine", "resolve_centers"]

#: elements of the ``(N, n)`` temporaries per chunk of points in :meth:`GaussianBasis.combine`
_CHUNK_ELEMS = 1 << 15


def domain_area(domain: Domain) -> float:
    """Area of ``Omega`` in model units^2 (mask pixel count / s^2 for a masked domain).

    >>> round(domain_area(Domain.from_shape(11, 21)), 12)  # [0, 1] x [0, 0.5]
    0.5
    """
    if domain.mask is None:
        xm, ym = domain.extent
        return xm * ym
    return float(domain.mask.sum()) / domain.scale ** 2


def _lattice(domain: Domain, grid: Union[int, Sequence[int]]) -> Tuple[Tuple[int, int], torch.Tensor,
                                                                         Tuple[float, float]]:
    """``grid = (gx, gy)`` -> (grid, centres ``(gx*gy, 2)`` row-major (y outer), spacing ``(dx, dy)``)."""
    if isinstance(grid, (int, np.integer)):
        g = (int(grid), int(grid))
    else:
        try:
            g = tuple(int(v) for v in grid)
        except Exception as exc:
            raise ValueError(f"grid: expected (gx, gy) integers, got {grid!r}") from exc
    if len(g) != 2 or min(g) < 2:
        raise ValueError(f"grid: expected (gx, gy) with at least 2 centres per axis, got {grid!r}")
    xm, ym = domain.extent
    xs = torch.linspace(0.0, xm, g[0], dtype=torch.float64)
    ys = torch.linspace(0.0, ym, g[1], dtype=torch.float64)
    gy, gx = torch.meshgrid(ys, xs, indexing="ij")
    centers = torch.stack([gx.reshape(-1), gy.reshape(-1)], dim=-1)
    return g, centers, (xm / (g[0] - 1), ym / (g[1] - 1))


def resolve_centers(domain: Domain, centers: Any, grid: Any, default_grid: Tuple[int, int]
                    ) -> Tuple[torch.Tensor, Optional[Tuple[int, int]], Optional[Tuple[float, float]]]:
    """Centres from exactly one of ``centers`` (``(n, 2)`` model units) or ``grid = (gx, gy)``.

    With neither, ``grid = default_grid``. Returns ``(centres (n, 2) float64 CPU, grid | None,
    lattice spacing (dx, dy) | None)``.

    >>> c, g, spacing = resolve_centers(Domain.from_shape(11, 11), None, 3, (8, 8))
    >>> c.shape, g, spacing
    (torch.Size([9, 2]), (3, 3), (0.5, 0.5))
    """
    if centers is not None and grid is not None:
        raise ValueError("centers: give either centers or grid, not both")
    if centers is None:
        g, c, spacing = _lattice(domain, default_grid if grid is None else grid)
        return c, g, spacing
    c = check_finite(as_tensor(centers, "centers", dtype=torch.float64), "centers").detach().cpu()
    if c.ndim != 2 or c.shape[1] != 2 or c.shape[0] < 1:
        raise ValueError(f"centers: expected shape (n, 2) with n >= 1 in (x, y) model units, got {tuple(c.shape)}")
    return c.contiguous().clone(), None, None


def check_modulus_t(t: Any) -> torch.Tensor:
    """``t`` (scalar or array, model units) -> float64 tensor; ``ValueError`` if negative or NaN.

    >>> check_modulus_t([0.0, 0.5])
    tensor([0.0000, 0.5000], dtype=torch.float64)
    """
    tt = as_t(t)
    if bool(torch.isnan(tt).any()) or bool((tt < 0).any()):
        raise ValueError(f"t: a modulus argument must be >= 0 and not NaN, got {t!r}")
    return tt


def radial_combine(basis: Basis, coeffs: torch.Tensor, points: torch.Tensor, order: int, planes
                    ) -> Tuple[torch.Tensor, Optional[torch.Tensor]]:
    """Shared point path of the radial bases: ``planes(basis, dx, dy, order)`` maps the
    ``(N, n)`` offsets ``x - x_i``, ``y - y_i`` to ``(f, df/dx, df/dy)`` planes (or ``(f,)``),
    which are contracted with ``coeffs: (B, n, 2)``. Returns ``(B, N, 2)``, ``(B, N, 2, 2) | None``.

    >>> b = GaussianBasis(Domain.from_shape(11, 11), grid=3)
    >>> v, J = radial_combine(b, torch.ones(1, 9, 2, dtype=torch.float64), torch.zeros(1, 2, dtype=torch.float64),
    ...                       1, _gaussian_planes)
    >>> v.shape, J.shape
    (torch.Size([1, 1, 2]), torch.Size([1, 1, 2, 2]))
    """
    B, n = coeffs.shape[0], basis.n
    dt, dev = coeffs.dtype, coeffs.device
    pts = points.to(dtype=dt, device=dev)
    c = basis.centers.to(dtype=dt, device=dev)
    C = coeffs.permute(1, 0, 2).reshape(n, 2 * B)  # column b*2 + l
    chunk = max(1, _CHUNK_ELEMS // max(1, n))
    vs, Js = [], []
    for s in range(0, pts.shape[0], chunk):
        p = pts[s:s + chunk]
        out = planes(basis, p[:, :1] - c[:, 0], p[:, 1:] - c[:, 1], order)
        vs.append((out[0] @ C).reshape(-1, B, 2))
        if order >= 1:
            Js.append(torch.stack([out[1] @ C, out[2] @ C], -1).reshape(-1, B, 2, 2))
    v = torch.cat(vs, 0).permute(1, 0, 2) if vs else coeffs.new_zeros(B, 0, 2)
    if order < 1:
        return v, None
    J = torch.cat(Js, 0).permute(1, 0, 2, 3) if Js else coeffs.new_zeros(B, 0, 2, 2)
    return v, J


def _gaussian_planes(basis: "GaussianBasis", dx: torch.Tensor, dy: torch.Tensor, order: int):
    inv = 1.0 / basis.width ** 2
    f = torch.exp(-0.5 * inv * (dx * dx + dy * dy))  # Table 1
    if order < 1:
        return (f,)
    return f, -inv * dx * f, -inv * dy * f


class GaussianBasis(Basis):
    """Gaussians ``f_i(x) = exp(-|x - x_i|^2 / (2 s^2))`` (Table 1).

    Args:
        domain: the image domain.
        centers: ``(n, 2)`` centres in (x, y) model units (any finite positions).
        grid: ``(gx, gy)`` (or an int for both), ``>= 2`` per axis: ``gx * gy`` centres on the
            lattice ``linspace(0, x_max, gx) x linspace(0, y_max, gy)``, index ``k = j * gx + i``
            (row-major, y outer). Give at most one of ``centers`` / ``grid``; with neither,
            ``grid = (8, 8)``.
        width: ``s > 0`` in model units. Default: on a lattice, the larger lattice spacing
            ``max(dx, dy)``; for free centres ``sqrt(area(Omega) / n)`` (the spacing of a square
            lattice with ``n`` points covering the domain's area).

    >>> g = GaussianBasis(Domain.from_shape(11, 11), grid=(3, 3))
    >>> g.n, g.width, float(g.grad_modulus(0.25))  # Table 1: t / s^2
    (9, 0.5, 1.0)
    """

    name = "gaussian"

    def __init__(self, domain: Domain, centers: Any = None, grid: Any = None,
                 width: Optional[float] = None) -> None:
        super().__init__(domain)
        c, g, spacing = resolve_centers(domain, centers, grid, (8, 8))
        if width is None:
            width = max(spacing) if spacing is not None else math.sqrt(domain_area(domain) / c.shape[0])
        self.width = check_positive(width, "width")
        self.centers = c
        self.grid = g
        #: ``(dx, dy)`` of the centres' lattice (``grid`` given), else ``None``
        self.spacing = spacing if g is not None else None

    @property
    def n(self) -> int:
        return int(self.centers.shape[0])

    def lattice_axes(self) -> Optional[Tuple[torch.Tensor, torch.Tensor]]:
        """``(xs (gx,), ys (gy,))`` float64, the lines of the centres' lattice (centre ``k = j gx +
        i`` at ``(xs[i], ys[j])``), or ``None`` for free centres.

        >>> GaussianBasis(Domain.from_shape(11, 11), grid=(3, 2)).lattice_axes()[1].tolist()
        [0.0, 1.0]
        """
        if self.grid is None:
            return None
        gx = self.grid[0]
        return self.centers[:gx, 0].clone(), self.centers[::gx, 1].clone()

    # ------------------------------------------------------------------ serialisation
    def describe(self) -> Dict[str, Any]:
        return {"type": self.name, "width": self.width, "grid": None if self.grid is None else list(self.grid)}

    def state(self) -> torch.Tensor:
        """The centres ``(n, 2)`` float64 (model units)."""
        return self.centers.clone()

    @classmethod
    def _from_description(cls, desc: Dict[str, Any], domain: Domain, state: Optional[Any] = None) -> "GaussianBasis":
        if state is not None:
            return cls(domain, centers=state, width=desc["width"])
        if desc.get("grid") is None:
            raise ValueError("desc: a Gaussian basis with free centres needs its state (the centres)")
        return cls(domain, grid=desc["grid"], width=desc["width"])

    # ------------------------------------------------------------------ evaluation
    def _eval(self, points: torch.Tensor, order: int):
        """``points: (N, 2)`` -> values ``(N, n)``, gradients ``(N, n, 2)``, Hessians ``(N, n, 2, 2)``."""
        c = self.centers.to(dtype=points.dtype, device=points.device)
        inv = 1.0 / self.width ** 2
        d = points.unsqueeze(1) - c.unsqueeze(0)  # (N, n, 2): x - x_i
        v = torch.exp(-0.5 * inv * (d * d).sum(-1))  # Table 1
        g = h = None
        if order >= 1:
            g = -inv * d * v.unsqueeze(-1)  # grad f_i = -(x - x_i) / s^2 f_i
        if order >= 2:
            eye = torch.eye(2, dtype=points.dtype, device=points.device)
            # H f_i = (d d^T / s^4 - I / s^2) f_i
            h = (inv * inv * d.unsqueeze(-1) * d.unsqueeze(-2) - inv * eye) * v[..., None, None]
        return v, g, h

    def axis_factors(self, coord: torch.Tensor, axis: int, order: int = 1) -> Tuple[torch.Tensor, ...]:
        """1D factors ``g_i(u) = exp(-(u - x_i[axis])^2 / 2s^2)`` for ``coord: (m,)``.

        Returns ``(m, n)`` matrices: the factor and, for ``order >= 1``, its derivative
        ``-(u - x_i[axis]) / s^2 g_i(u)``.
        """
        c = self.centers[:, axis].to(dtype=coord.dtype, device=coord.device)
        inv = 1.0 / self.width ** 2
        du = coord.unsqueeze(1) - c.unsqueeze(0)  # (m, n)
        g = torch.exp(-0.5 * inv * du * du)
        if order < 1:
            return (g,)
        return g, -inv * du * g

    # ------------------------------------------------------------------ fast point path
    def combine(self, coeffs: torch.Tensor, points: torch.Tensor, order: int = 1
                ) -> Tuple[torch.Tensor, Optional[torch.Tensor]]:
        """``sum_i c_i f_i`` at ``points: (N, 2)``: values ``(B, N, 2)``, Jacobians ``(B, N, 2, 2)``
        (``None`` for order 0); differentiable in ``coeffs``.

        Per chunk of points: ``(N, n)`` planes ``f``, ``-(x - x_i) f / s^2``, ``-(y - y_i) f / s^2``
        times ``C: (n, 2B)`` (three matrix products; no ``(N, n, 2)`` temporaries).
        """
        return radial_combine(self, coeffs, points, order, _gaussian_planes)

    # ------------------------------------------------------------------ fast grid path
    def grid_planes(self, coeffs: torch.Tensor, xs: torch.Tensor, ys: torch.Tensor, order: int = 1,
                    values: bool = True) -> Tuple[Optional[torch.Tensor], Optional[torch.Tensor]]:
        """Separable path on the grid ``xs (nx,) x ys (ny,)``: value planes ``(B, 2, ny, nx)``
        (``None`` unless ``values``) and Jacobian planes ``(B, 2, 2, ny, nx)`` (``None`` for order 0)."""
        for _, v, J in self.iter_grid_planes(coeffs, xs, ys, ys.shape[0], order, values):
            return v, J
        return None, None  # pragma: no cover - ys is never empty

    def iter_grid_planes(self, coeffs: torch.Tensor, xs: torch.Tensor, ys: torch.Tensor, rows: int,
                         order: int = 1, values: bool = False) -> Iterator[Tuple[slice, Any, Any]]:
        """Tiles of ``rows`` grid rows: ``plane_l = (G_y diag(c_l)) G_x^T`` (inner dimension ``n``).

        The x factors ``G_x, G_x' : (nx, n)`` are built once per call; per tile the y factors
        ``(r, n)`` are scaled by the coefficients and multiplied. Yields
        ``(row_slice, values (B, 2, r, nx) | None, jacobian (B, 2, 2, r, nx) | None)``.
        """
        dt, dev = coeffs.dtype, coeffs.device
        xs = xs.to(dtype=dt, device=dev)
        ys = ys.to(dtype=dt, device=dev)
        fx = [m.transpose(0, 1).contiguous() for m in self.axis_factors(xs, 0, min(order, 1))]  # (n, nx)
        C = coeffs.transpose(1, 2).unsqueeze(2)  # (B, 2, 1, n)
        ny = ys.shape[0]
        step = max(1, int(rows))
        for s in range(0, ny, step):
            sl = slice(s, min(ny, s + step))
            fy = self.axis_factors(ys[sl], 1, min(order, 1))  # (r, n) each
            L0 = fy[0] * C  # (B, 2, r, n): G_y diag(c_l)
            v = torch.matmul(L0, fx[0]) if values else None
            J = None
            if order >= 1:
                J = torch.stack([torch.matmul(L0, fx[1]), torch.matmul(fy[1] * C, fx[0])], dim=2)
            yield sl, v, J

    # ------------------------------------------------------------------ modulus
    def grad_modulus(self, t: Any) -> torch.Tensor:
        """Table 1: ``omega_gradF(t) = t / s^2`` for ``t >= 0`` (model units)."""
        return check_modulus_t(t) / self.width ** 2

    def __repr__(self) -> str:
        return f"GaussianBasis(n={self.n}, width={self.width:.4g}, domain={self.domain.shape})"
