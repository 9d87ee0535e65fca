"""The model coordinate frame of an image and every coordinate conversion.

This is the only module where coordinate conventions live:

* points are ``(..., 2)`` tensors in ``(x, y)`` order, x to the right (column),
  y down (row), origin at the centre of the top-left pixel;
* pixels may be non-square: ``spacing = (sx, sy)`` physical units per pixel (default
  ``(1, 1)``); the model frame is isotropic in *physical* units, one model unit being the
  larger physical extent ``u = max((W-1) sx, (H-1) sy)``, so the model domain of an
  ``H x W`` image is ``[0, (W-1) sx/u] x [0, (H-1) sy/u]`` (square pixels: one model unit is
  ``s = max(H, W) - 1`` pixels on both axes). Distortion, ``K`` and certificates are
  therefore in physical units: a physical rotation has distortion 1 whatever the spacing;
* pixel <-> physical <-> model conversions of points and of affine maps are the methods
  of :class:`Domain` (:meth:`~Domain.pixel_to_model`, :meth:`~Domain.pixel_to_physical`,
  :meth:`~Domain.affine_to_model`, ...);
* normalized coordinates are those of ``grid_sample(..., align_corners=True)``:
  ``-1`` and ``+1`` are the centres of the first and last pixels.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Optional, Sequence, Tuple

import numpy as np
import torch

from ._checks import check_number, check_positive

__all__ = ["Domain", "CollocationGrid"]


@dataclass(frozen=True)
class CollocationGrid:
    """Collocation points of a domain and their (proved) fill distance.

    Attributes:
        points: ``(M, 2)`` float64 collocation points in model units.
        fill_distance: ``h(Z, Omega)`` of paper eq. (5), in model units; an upper bound
            for masked domains.
        spacing: ``(dx, dy)`` grid spacing in model units.
        shape: ``(ny, nx)`` of the surrounding regular grid.
        index: ``(M,)`` long flat indices of the points into the ``ny * nx`` grid
            (row-major, y outer); ``None`` when every grid point is used.

    >>> cg = Domain.from_shape(9, 9).collocation_grid(n=5)
    >>> len(cg), cg.shape, round(cg.fill_distance, 6)
    (25, (5, 5), 0.176777)
    """

    points: torch.Tensor
    fill_distance: float
    spacing: Tuple[float, float]
    shape: Tuple[int, int]
    index: Optional[torch.Tensor] = None

    @property
    def xs(self) -> torch.Tensor:
        """``(nx,)`` x coordinates of the surrounding grid."""
        return torch.arange(self.shape[1], dtype=torch.float64) * self.spacing[0] + self._origin[0]

    @property
    def ys(self) -> torch.Tensor:
        """``(ny,)`` y coordinates of the surrounding grid."""
        return torch.arange(self.shape[0], dtype=torch.float64) * self.spacing[1] + self._origin[1]

    @property
    def _origin(self) -> Tuple[float, float]:
        if self.index is None:
            return float(self.points[0, 0]), float(self.points[0, 1])
        i = int(self.index[0])
        iy, ix = divmod(i, self.shape[1])
        return (float(self.points[0, 0]) - ix * self.spacing[0],
                float(self.points[0, 1]) - iy * self.spacing[1])

    def __len__(self) -> int:
        return int(self.points.shape[0])


@dataclass(frozen=True)
class Domain:
    """Image domain ``Omega`` with its model frame.

    Build with :meth:`from_shape` (a full rectangle, optionally with a physical pixel
    ``spacing = (sx, sy)``) or :meth:`from_mask` (a boolean ``(H, W)`` mask; ``Omega`` is then
    the union of the closed pixel cells of the mask; square pixels only).

    >>> d = Domain.from_shape(33, 65)
    >>> d.shape, d.extent, d.scale
    ((33, 65), (1.0, 0.5), 64.0)
    >>> d.pixel_to_model(torch.tensor([[64.0, 32.0]]))
    tensor([[1.0000, 0.5000]])
    >>> a = Domain.from_shape(33, 65, spacing=(0.5, 2.0))  # physical extent 32 x 64
    >>> a.extent, a.pixel_scale, a.pixel_to_model(torch.tensor([[64.0, 32.0]])).tolist()
    ((0.5, 1.0), (128.0, 32.0), [[0.5, 1.0]])
    """

    height: int
    width: int
    mask: Optional[torch.Tensor] = field(default=None, compare=False, repr=False)
    spacing: Tuple[float, float] = (1.0, 1.0)

    def __post_init__(self) -> None:
        for name in ("height", "width"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or int(v) < 2:
                raise ValueError(f"{name}: expected an integer >= 2, got {v!r}")
        if self.mask is not None:
            m = self.mask
            if tuple(m.shape) != (self.height, self.width) or m.dtype != torch.bool:
                raise ValueError(f"mask: expected a bool tensor of shape {(self.height, self.width)}")
            if not bool(m.any()):
                raise ValueError("mask: the mask is empty")
        sp = check_spacing(self.spacing)
        object.__setattr__(self, "spacing", sp)
        if self.mask is not None and sp[0] != sp[1]:
            raise ValueError(f"spacing: non-square pixels {sp} are supported on rectangular domains only "
                             "(no mask)")

    # ------------------------------------------------------------------ builders
    @classmethod
    def from_shape(cls, height: int, width: int, spacing: Optional[Sequence[float]] = None) -> "Domain":
        """Rectangular domain of an ``height x width`` image (integers ``>= 2``) whose pixels
        are ``spacing = (sx, sy)`` physical units wide and high (default ``(1, 1)``)."""
        return cls(_as_size(height, "height"), _as_size(width, "width"),
                   spacing=(1.0, 1.0) if spacing is None else check_spacing(spacing))

    @classmethod
    def from_mask(cls, mask: Any) -> "Domain":
        """Domain of the ``True`` pixels of a boolean ``(H, W)`` mask (numpy or torch)."""
        m = torch.as_tensor(np.asarray(mask.cpu() if isinstance(mask, torch.Tensor) else mask))
        if m.ndim != 2:
            raise ValueError(f"mask: expected a 2D (H, W) array, got shape {tuple(m.shape)}")
        if m.dtype != torch.bool:
            if m.is_floating_point() and not bool(torch.isfinite(m).all()):
                raise ValueError("mask: contains NaN or inf")
            m = m > 0.5 if m.is_floating_point() else m != 0
        if not bool(m.any()):
            raise ValueError("mask: the mask is empty")
        return cls(int(m.shape[0]), int(m.shape[1]), m)

    # ------------------------------------------------------------------ frame
    @property
    def shape(self) -> Tuple[int, int]:
        """``(H, W)`` in pixels."""
        return (self.height, self.width)

    @property
    def square(self) -> bool:
        """Whether the pixels are square (``sx == sy``)."""
        return self.spacing[0] == self.spacing[1]

    @property
    def unit(self) -> float:
        """Physical units per model unit: the larger physical extent ``max((W-1) sx, (H-1) sy)``."""
        sx, sy = self.spacing
        return float(max((self.width - 1) * sx, (self.height - 1) * sy))

    @property
    def pixel_scale(self) -> Tuple[float, float]:
        """``(px, py)`` pixels per model unit along x and y (both ``scale`` for square pixels)."""
        if self.square:
            return (self.scale, self.scale)
        u = self.unit
        return (u / self.spacing[0], u / self.spacing[1])

    @property
    def scale(self) -> float:
        """Pixels per model unit, ``s = max(H, W) - 1`` for square pixels; for non-square
        pixels, those of the more finely sampled axis (``max(pixel_scale)``)."""
        if self.square:
            return float(max(self.height, self.width) - 1)
        return max(self.pixel_scale)

    @property
    def extent(self) -> Tuple[float, float]:
        """``(x_max, y_max)`` of the bounding rectangle ``[0, x_max] x [0, y_max]`` in model units."""
        if self.square:
            s = self.scale
            return ((self.width - 1) / s, (self.height - 1) / s)
        u, (sx, sy) = self.unit, self.spacing
        return ((self.width - 1) * sx / u, (self.height - 1) * sy / u)

    @property
    def diameter(self) -> float:
        """Diameter of the bounding rectangle in model units."""
        return math.hypot(*self.extent)

    def pixel_to_model(self, points: Any) -> torch.Tensor:
        """``points: (..., 2)`` pixel coordinates (x, y) -> model units (also for vectors:
        the conversion is linear)."""
        p = _as_pts(points, "points")
        if self.square:
            return p / self.scale
        return p / torch.tensor(self.pixel_scale, dtype=p.dtype, device=p.device)

    def model_to_pixel(self, points: Any) -> torch.Tensor:
        """``points: (..., 2)`` model units -> pixel coordinates (x, y) (also for vectors)."""
        p = _as_pts(points, "points")
        if self.square:
            return p * self.scale
        return p * torch.tensor(self.pixel_scale, dtype=p.dtype, device=p.device)

    def pixel_to_physical(self, points: Any) -> torch.Tensor:
        """``points: (..., 2)`` pixel coordinates -> physical coordinates ``(x sx, y sy)``."""
        p = _as_pts(points, "points")
        return p * torch.tensor(self.spacing, dtype=p.dtype, device=p.device)

    def physical_to_pixel(self, points: Any) -> torch.Tensor:
        """Inverse of :meth:`pixel_to_physical`."""
        p = _as_pts(points, "points")
        return p / torch.tensor(self.spacing, dtype=p.dtype, device=p.device)

    def physical_to_model(self, points: Any) -> torch.Tensor:
        """``points: (..., 2)`` physical coordinates -> model units (divided by :attr:`unit`)."""
        return _as_pts(points, "points") / self.unit

    def model_to_physical(self, points: Any) -> torch.Tensor:
        """Inverse of :meth:`physical_to_model`."""
        return _as_pts(points, "points") * self.unit

    def affine_to_model(self, matrix: Any) -> torch.Tensor:
        """An affine map ``x -> M x + t`` in pixel coordinates, ``matrix: (..., 2, 3)`` as
        ``[M | t]``, written in model units: ``[D^-1 M D | D^-1 t]`` with ``D`` the diagonal of
        :attr:`pixel_scale` (float64).

        >>> d = Domain.from_shape(9, 9)
        >>> d.affine_to_model(torch.tensor([[1.0, 0, 4], [0, 1, 0]])).tolist()  # 4 px right
        [[1.0, 0.0, 0.5], [0.0, 1.0, 0.0]]
        """
        m = _as_affine(matrix)
        D = torch.tensor(self.pixel_scale, dtype=torch.float64, device=m.device)
        lin = m[..., :2] * D[None, :] / D[:, None]
        return torch.cat([lin, (m[..., 2] / D).unsqueeze(-1)], -1)

    def affine_to_pixel(self, matrix: Any) -> torch.Tensor:
        """Inverse of :meth:`affine_to_model`: ``(..., 2, 3)`` model units -> pixels (float64)."""
        m = _as_affine(matrix)
        D = torch.tensor(self.pixel_scale, dtype=torch.float64, device=m.device)
        lin = m[..., :2] * D[:, None] / D[None, :]
        return torch.cat([lin, (m[..., 2] * D).unsqueeze(-1)], -1)

    def model_to_normalized(self, points: Any) -> torch.Tensor:
        """``points: (..., 2)`` model units -> ``grid_sample`` coordinates (``align_corners=True``).

        Valid at any resolution of the same image: the corner pixel centres are ``+-1``.
        This is the formula of the conversion; :mod:`torchppm.warp` is the only module that
        builds ``grid_sample`` fields with it.
        """
        p = _as_pts(points, "points")
        ext = torch.tensor(self.extent, dtype=p.dtype, device=p.device)
        return 2.0 * p / ext - 1.0

    def normalized_to_model(self, points: Any) -> torch.Tensor:
        """Inverse of :meth:`model_to_normalized`."""
        p = _as_pts(points, "points")
        ext = torch.tensor(self.extent, dtype=p.dtype, device=p.device)
        return (p + 1.0) * 0.5 * ext

    # ------------------------------------------------------------------ grids
    def grid_axes(self, nx: int, ny: int, dtype: torch.dtype = torch.float64,
                  device: Optional[torch.device] = None) -> Tuple[torch.Tensor, torch.Tensor]:
        """Axes ``xs: (nx,)``, ``ys: (ny,)`` of a regular grid spanning the bounding rectangle."""
        for name, v in (("nx", nx), ("ny", ny)):
            if int(v) < 2:
                raise ValueError(f"{name}: a grid needs at least 2 points per side, got {v!r}")
        xm, ym = self.extent
        xs = torch.linspace(0.0, xm, int(nx), dtype=dtype, device=device)
        ys = torch.linspace(0.0, ym, int(ny), dtype=dtype, device=device)
        return xs, ys

    def grid(self, nx: int, ny: Optional[int] = None, dtype: torch.dtype = torch.float64,
             device: Optional[torch.device] = None) -> torch.Tensor:
        """Regular grid of ``ny x nx`` points over the bounding rectangle.

        Returns ``(ny * nx, 2)`` points in model units, row-major (y outer, x inner).
        """
        ny = nx if ny is None else ny
        xs, ys = self.grid_axes(nx, ny, dtype=dtype, device=device)
        return mesh(xs, ys)

    def pixel_grid(self, shape: Optional[Tuple[int, int]] = None, dtype: torch.dtype = torch.float64,
                   device: Optional[torch.device] = None) -> torch.Tensor:
        """Pixel centres of the image at resolution ``shape = (h, w)`` (default: the domain's).

        Returns ``(h * w, 2)`` model-unit points, row-major; at the native resolution they
        are ``pixel / s`` (to within one rounding of float64).
        """
        h, w = self.shape if shape is None else (int(shape[0]), int(shape[1]))
        return self.grid(w, h, dtype=dtype, device=device)

    def contains(self, points: Any) -> torch.Tensor:
        """``points: (..., 2)`` model units -> ``(...)`` bool, inside ``Omega`` (closed)."""
        p = _as_pts(points, "points")
        xm, ym = self.extent
        eps = 1e-12
        inside = (p[..., 0] >= -eps) & (p[..., 0] <= xm + eps) & (p[..., 1] >= -eps) & (p[..., 1] <= ym + eps)
        if self.mask is None:
            return inside
        return _in_mask_cells(self, p)

    def collocation_grid(self, n: Optional[int] = None, spacing: Optional[float] = None,
                         dtype: torch.dtype = torch.float64,
                         device: Optional[torch.device] = None) -> CollocationGrid:
        """Collocation points ``Z`` covering ``Omega`` and their fill distance ``h`` (eq. 5).

        Give either ``n`` (points along the longer side of the bounding rectangle) or the
        ``spacing`` in model units. For a rectangle the grid spans it exactly and
        ``h = sqrt(dx^2 + dy^2) / 2``. For a mask the points are those of a surrounding
        uniform grid (spacing ``spacing``) that are corners of a grid cell meeting ``Omega``
        (the mask dilated by one spacing); every point of ``Omega`` lies in a cell whose four
        corners are in ``Z``, so ``h = spacing / sqrt(2)`` is proved, not assumed.
        """
        return collocation_grid(self, n=n, spacing=spacing, dtype=dtype, device=device)

    def describe(self) -> dict:
        """JSON-safe description (the mask is stored separately by :mod:`torchppm.mapping`);
        ``spacing`` only for non-square pixels."""
        d = {"height": self.height, "width": self.width, "masked": self.mask is not None}
        if self.spacing != (1.0, 1.0):
            d["spacing"] = list(self.spacing)
        return d


def collocation_grid(domain: Domain, n: Optional[int] = None, spacing: Optional[float] = None,
                     dtype: torch.dtype = torch.float64,
                     device: Optional[torch.device] = None) -> CollocationGrid:
    """The construction of :meth:`Domain.collocation_grid` (see there; eq. 5).

    >>> collocation_grid(Domain.from_shape(9, 9), n=5).shape
    (5, 5)
    """
    xm, ym = domain.extent
    if (n is None) == (spacing is None):
        raise ValueError("collocation_grid: give exactly one of n or spacing")
    if domain.mask is None:
        if n is not None:
            if int(n) < 2:
                raise ValueError(f"n: at least 2 points per side, got {n!r}")
            longest = max(xm, ym)
            step = longest / (int(n) - 1)
        else:
            step = check_positive(spacing, "spacing")
        nx = max(2, int(math.ceil(xm / step - 1e-9)) + 1)
        ny = max(2, int(math.ceil(ym / step - 1e-9)) + 1)
        xs, ys = domain.grid_axes(nx, ny, dtype=dtype, device=device)
        dx, dy = xm / (nx - 1), ym / (ny - 1)
        h = 0.5 * math.hypot(dx, dy)
        return CollocationGrid(mesh(xs, ys), h, (dx, dy), (ny, nx), None)
    # masked domain: cells of a uniform grid anchored at (-1/2 px, -1/2 px)
    if n is not None:
        if int(n) < 2:
            raise ValueError(f"n: at least 2 points per side, got {n!r}")
        step = max(xm, ym) / (int(n) - 1)
    else:
        step = check_positive(spacing, "spacing")
    half = 0.5 / domain.scale
    x0, y0 = -half, -half
    nx = int(math.ceil((xm + 2 * half) / step - 1e-9)) + 1
    ny = int(math.ceil((ym + 2 * half) / step - 1e-9)) + 1
    # For each mask pixel cell [px-1/2, px+1/2] (pixel units) mark every grid cell it meets.
    iy, ix = torch.nonzero(domain.mask, as_tuple=True)
    lo_x = ((ix.double() - 0.5) / domain.scale - x0) / step
    hi_x = ((ix.double() + 0.5) / domain.scale - x0) / step
    lo_y = ((iy.double() - 0.5) / domain.scale - y0) / step
    hi_y = ((iy.double() + 0.5) / domain.scale - y0) / step
    cells = torch.zeros(ny - 1 + 1, nx - 1 + 1, dtype=torch.bool)
    # a pixel cell spans at most ceil(1px/step)+1 grid cells per axis
    span = int(math.ceil((1.0 / domain.scale) / step)) + 1
    for a in range(span + 1):
        cx = torch.floor(lo_x).long() + a
        okx = (cx >= 0) & (cx < nx - 1) & (cx.double() <= hi_x)
        for b in range(span + 1):
            cy = torch.floor(lo_y).long() + b
            ok = okx & (cy >= 0) & (cy < ny - 1) & (cy.double() <= hi_y)
            cells[cy[ok], cx[ok]] = True
    cells = cells[: ny - 1, : nx - 1]
    corners = torch.zeros(ny, nx, dtype=torch.bool)
    corners[:-1, :-1] |= cells
    corners[1:, :-1] |= cells
    corners[:-1, 1:] |= cells
    corners[1:, 1:] |= cells
    xs = x0 + step * torch.arange(nx, dtype=torch.float64)
    ys = y0 + step * torch.arange(ny, dtype=torch.float64)
    pts = mesh(xs, ys)
    idx = torch.nonzero(corners.reshape(-1), as_tuple=True)[0]
    return CollocationGrid(pts[idx].to(dtype=dtype, device=device), step / math.sqrt(2.0),
                           (step, step), (ny, nx), idx.to(device))


def _in_mask_cells(domain: Domain, p: torch.Tensor) -> torch.Tensor:
    """``p: (..., 2)`` model units -> ``(...)`` bool, in the union of the closed mask pixel cells."""
    # union of closed pixel cells [i - 1/2, i + 1/2]^2 of the mask pixels
    pix = p * domain.scale
    m = domain.mask.to(p.device)
    res = torch.zeros(p.shape[:-1], dtype=torch.bool, device=p.device)
    for ox in (-1e-9, 1e-9):
        for oy in (-1e-9, 1e-9):
            ix = torch.floor(pix[..., 0] + 0.5 + ox).long()
            iy = torch.floor(pix[..., 1] + 0.5 + oy).long()
            ok = (ix >= 0) & (ix < domain.width) & (iy >= 0) & (iy < domain.height)
            v = torch.zeros_like(ok)
            v[ok] = m[iy[ok], ix[ok]]
            res |= v
    return res


def _as_affine(matrix: Any) -> torch.Tensor:
    """``matrix: (..., 2, 3)`` as ``[M | t]`` -> float64 tensor; any other shape raises."""
    m = torch.as_tensor(np.asarray(matrix) if not isinstance(matrix, torch.Tensor) else matrix,
                        dtype=torch.float64)
    if m.ndim < 2 or tuple(m.shape[-2:]) != (2, 3):
        raise ValueError(f"matrix: expected an affine map of shape (2, 3) as [M | t], got {tuple(m.shape)}")
    return m


def check_spacing(spacing: Any, name: str = "spacing") -> Tuple[float, float]:
    """``(sx, sy)``: two finite numbers ``> 0`` (physical units per pixel along x and y).

    >>> check_spacing((0.5, 2))
    (0.5, 2.0)
    """
    if isinstance(spacing, (str, bytes)) or not isinstance(spacing, (Sequence, np.ndarray, torch.Tensor)):
        raise TypeError(f"{name}: expected a pair (sx, sy) of numbers, got {type(spacing).__name__}")
    vals = list(spacing.tolist() if isinstance(spacing, (np.ndarray, torch.Tensor)) else spacing)
    if len(vals) != 2:
        raise ValueError(f"{name}: expected a pair (sx, sy), got {len(vals)} values")
    out = tuple(check_number(v, name, lo=0.0, lo_open=True) for v in vals)
    return (float(out[0]), float(out[1]))


def mesh(xs: torch.Tensor, ys: torch.Tensor) -> torch.Tensor:
    """``xs: (nx,)``, ``ys: (ny,)`` -> ``(ny * nx, 2)`` points, row-major (y outer)."""
    gy, gx = torch.meshgrid(ys, xs, indexing="ij")
    return torch.stack([gx.reshape(-1), gy.reshape(-1)], dim=-1)


def _as_size(value: Any, name: str) -> int:
    """An integral image size (int, numpy integer or integral float); anything else raises."""
    try:
        v = float(value)
    except Exception as exc:
        raise ValueError(f"{name}: expected an integer >= 2, got {value!r}") from exc
    if not math.isfinite(v) or v != int(v):
        raise ValueError(f"{name}: expected an integer >= 2, got {value!r}")
    return int(v)


def _as_pts(points: Any, name: str) -> torch.Tensor:
    t = points if isinstance(points, torch.Tensor) else torch.as_tensor(np.asarray(points), dtype=torch.float64)
    if t.ndim < 1 or t.shape[-1] != 2:
        raise ValueError(f"{name}: expected shape (..., 2) in (x, y) order, got {tuple(t.shape)}")
    if not t.is_floating_point():
        t = t.to(torch.float64)
    return t
