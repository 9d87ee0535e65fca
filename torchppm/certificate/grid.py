"""The collocation grid scanned by :func:`~torchppm.certificate.certify` (built without
materialising the points of a rectangle, :func:`build_grid`; one block of the adaptive
certificate, :func:`block_grid`) and the per-point local modulus field on it (:class:`LocalField`).

>>> from torchppm import Domain
>>> build_grid(Domain.from_shape(9, 9), 0.25, torch.device("cpu")).shape
(5, 5)
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, List, Optional, Tuple

import torch

from ..domain import Domain
from .local_bound import CellLipschitz, cell_lipschitz
from .local_bound import bspline_cell_lipschitz  # noqa: F401  (the docstring examples)

__all__ = [
    "ScanGrid",
    "grid_counts",
    "capped_step",
    "build_grid",
    "block_grid",
    "LocalField",
    "cells_for_grid",
]


# ---------------------------------------------------------------------------- grid
@dataclass(frozen=True)
class ScanGrid:
    """A regular collocation grid ``xs x ys`` (optionally restricted by ``keep``).

    Attributes:
        xs: ``(nx,)`` x coordinates (model units, on the evaluation device); ys: ``(ny,)``.
        h: fill distance (eq. 5); spacing: ``(dx, dy)``.
        keep: ``(ny, nx)`` bool, the points inside a masked domain, or ``None`` (all points).
        npoints: number of collocation points (``keep.sum()`` or ``nx * ny``).

    >>> g = ScanGrid(torch.linspace(0, 1, 3), torch.linspace(0, 1, 2), 0.5, (0.5, 1.0), None, 6)
    >>> g.shape
    (2, 3)
    """

    xs: torch.Tensor
    ys: torch.Tensor
    h: float
    spacing: Tuple[float, float]
    keep: Optional[torch.Tensor]
    npoints: int

    @property
    def shape(self) -> Tuple[int, int]:
        """``(ny, nx)``."""
        return (int(self.ys.shape[0]), int(self.xs.shape[0]))


def _rect_counts(domain: Domain, step: float) -> Tuple[int, int]:
    """``(nx, ny)`` of :meth:`Domain.collocation_grid` (rectangle) for a spacing ``step``."""
    xm, ym = domain.extent
    nx = max(2, int(math.ceil(xm / step - 1e-9)) + 1)
    ny = max(2, int(math.ceil(ym / step - 1e-9)) + 1)
    return nx, ny


def _mask_counts(domain: Domain, step: float) -> Tuple[int, int]:
    xm, ym = domain.extent
    half = 0.5 / domain.scale
    return (int(math.ceil((xm + 2 * half) / step - 1e-9)) + 1, int(math.ceil((ym + 2 * half) / step - 1e-9)) + 1)


def grid_counts(domain: Domain, step: float) -> Tuple[int, int]:
    """``(nx, ny)`` of the grid of spacing ``step`` that :func:`build_grid` makes.

    >>> from torchppm import Domain
    >>> grid_counts(Domain.from_shape(9, 17), 0.25)
    (5, 3)
    """
    return (_rect_counts if domain.mask is None else _mask_counts)(domain, step)


def capped_step(domain: Domain, step: float, cap: int) -> Tuple[float, bool]:
    """The smallest spacing ``>= step`` whose grid has at most ``cap`` points, and whether
    ``step`` had to grow.

    >>> from torchppm import Domain
    >>> capped_step(Domain.from_shape(9, 9), 0.25, 100)
    (0.25, False)
    """
    nx, ny = grid_counts(domain, step)
    if nx * ny <= cap:
        return step, False
    xm, ym = domain.extent
    s = max(step, math.sqrt(xm * ym / cap))
    for _ in range(100000):  # scalar search, a few iterations in practice
        nx, ny = grid_counts(domain, s)
        if nx * ny <= cap:
            return s, True
        s *= 1.0 + 1e-3
    raise ValueError(f"max_points: cannot fit a grid in {cap} points")  # pragma: no cover


def build_grid(domain: Domain, step: float, device: torch.device) -> ScanGrid:
    """Collocation grid of spacing ``step`` without materialising the points of a rectangle.

    Mirrors :meth:`Domain.collocation_grid` (same axes and fill distance); masked domains
    use it directly and keep only its points (``CollocationGrid.index``).

    >>> from torchppm import Domain
    >>> g = build_grid(Domain.from_shape(9, 9), 0.25, torch.device("cpu"))
    >>> g.npoints, round(g.h, 6)
    (25, 0.176777)
    """
    if domain.mask is None:
        nx, ny = _rect_counts(domain, step)
        xs, ys = domain.grid_axes(nx, ny, dtype=torch.float64, device=device)
        xm, ym = domain.extent
        dx, dy = xm / (nx - 1), ym / (ny - 1)
        return ScanGrid(xs, ys, 0.5 * math.hypot(dx, dy), (dx, dy), None, nx * ny)
    cg = domain.collocation_grid(spacing=step)
    ny, nx = cg.shape
    keep = torch.zeros(ny * nx, dtype=torch.bool)
    keep[cg.index.cpu()] = True
    return ScanGrid(cg.xs.to(device), cg.ys.to(device), float(cg.fill_distance), tuple(cg.spacing),
                    keep.reshape(ny, nx).to(device), len(cg))


def block_grid(x0: float, x1: float, y0: float, y1: float, step: float, device: torch.device) -> ScanGrid:
    """Uniform grid of the closed block ``[x0, x1] x [y0, y1]`` with spacing at most ``step``
    (at least 2 points per side; corners included).

    >>> g = block_grid(0.0, 1.0, 0.0, 0.5, 0.25, torch.device("cpu"))
    >>> g.shape, g.spacing
    ((3, 5), (0.25, 0.25))
    """
    nx = max(2, int(math.ceil((x1 - x0) / step - 1e-9)) + 1)
    ny = max(2, int(math.ceil((y1 - y0) / step - 1e-9)) + 1)
    xs = torch.linspace(x0, x1, nx, dtype=torch.float64, device=device)
    ys = torch.linspace(y0, y1, ny, dtype=torch.float64, device=device)
    dxb, dyb = (x1 - x0) / (nx - 1), (y1 - y0) / (ny - 1)
    return ScanGrid(xs, ys, 0.5 * math.hypot(dxb, dyb), (dxb, dyb), None, nx * ny)


# ---------------------------------------------------------------------------- local field
class LocalField:
    """Per collocation point ``2 h L_z``, ``L_z`` = max of ``Lu + Lv`` over the knot cells meeting
    the (up to four) grid cells around ``z``; served as runs of grid rows sharing one row profile.

    Why per point: every domain point ``x`` lies in a grid cell ``C`` whose nearest corner ``z`` is
    within ``h``; the segment ``[x, z]`` lies in ``C``, on which ``Sigma`` and ``sigma`` are
    ``L_C``-Lipschitz with ``L_C <= L_z``. The maximum over ``z`` of the per-point bound equals the
    maximum over cells of the per-cell bound (each side dominates the other).

    ``L_z`` depends on the row only through the knot-row range of its star, so consecutive rows
    with the same range form a run whose values are one ``(B, 1, nx)`` profile (broadcast, never
    expanded to a per-point array).

    Attributes:
        L_max: ``(B,)`` largest ``Lu + Lv`` over the knot cells of the basis' domain.

    >>> from torchppm import BSplineBasis, Domain
    >>> b = BSplineBasis(Domain.from_shape(16, 16), 6)
    >>> g = build_grid(b.domain, 0.25, torch.device("cpu"))
    >>> f = LocalField(bspline_cell_lipschitz(b, torch.zeros(b.n, 2)), g)
    >>> f.grid_lipschitz()
    tensor([0.], dtype=torch.float64)
    """

    def __init__(self, cells: CellLipschitz, grid: ScanGrid) -> None:
        L = cells.total  # (B, Ky, Kx)
        B, Ky, Kx = L.shape
        dev = L.device
        self.L_max = cells.total[:, cells.domain_cells()[0], cells.domain_cells()[1]].reshape(B, -1).amax(dim=1)
        xs, ys = grid.xs.to(torch.float64), grid.ys.to(torch.float64)
        sx, sy = grid.spacing

        def ranges(c: torch.Tensor, s: float, o: float, d: float, K: int) -> Tuple[torch.Tensor, torch.Tensor]:
            # knot cells [o + k d, o + (k+1) d] meeting [c - s, c + s] clipped to the grid
            lo_c = torch.clamp(c - s, min=float(c[0]))
            hi_c = torch.clamp(c + s, max=float(c[-1]))
            lo = torch.ceil((lo_c - o) / d - 1.0 - 1e-9).long().clamp(0, K - 1)
            hi = torch.floor((hi_c - o) / d + 1e-9).long().clamp(0, K - 1)
            return lo, torch.maximum(hi, lo)

        plo, phi = ranges(xs, sx, cells.x_left, cells.dx, Kx)
        qlo, qhi = ranges(ys, sy, cells.y_top, cells.dy, Ky)
        # distinct knot-row ranges (runs of consecutive grid rows) and column ranges
        rkey = (qlo * Ky + qhi).cpu()
        change = torch.ones_like(rkey, dtype=torch.bool)
        change[1:] = rkey[1:] != rkey[:-1]
        starts = torch.nonzero(change).reshape(-1).tolist() + [int(rkey.shape[0])]
        self._runs = list(zip(starts[:-1], starts[1:]))  # [start, stop) of each run
        rq_lo = qlo[torch.tensor(starts[:-1], device=qlo.device)]
        rq_hi = qhi[torch.tensor(starts[:-1], device=qhi.device)]
        Lr = L.index_select(1, rq_lo)  # (B, R, Kx): max over each run's knot rows
        for o in range(1, int((rq_hi - rq_lo).max()) + 1):
            Lr = torch.maximum(Lr, L.index_select(1, torch.minimum(rq_lo + o, rq_hi)))
        Lc = Lr.index_select(2, plo)  # (B, R, nx): max over each column's knot columns
        for o in range(1, int((phi - plo).max()) + 1):
            Lc = torch.maximum(Lc, Lr.index_select(2, torch.minimum(plo + o, phi)))
        self._h = grid.h
        self._w2 = ((2.0 * grid.h) * Lc).to(dev)  # (B, R, nx)

    def grid_lipschitz(self) -> torch.Tensor:
        """``(B,)``: ``max_z L_z`` over the grid points (CPU)."""
        B = self._w2.shape[0]
        return (self._w2.reshape(B, -1).amax(dim=1) / (2.0 * self._h)).cpu()

    def runs(self, sl: slice) -> List[Tuple[slice, torch.Tensor]]:
        """For the grid rows ``sl``: ``(local row slice, 2 h L_z profile (B, 1, nx))`` per run."""
        out = []
        for r, (a, b) in enumerate(self._runs):
            lo, hi = max(a, sl.start), min(b, sl.stop)
            if lo < hi:
                out.append((slice(lo - sl.start, hi - sl.start), self._w2[:, r:r + 1]))
        return out


def cells_for_grid(basis: Any, coeffs: torch.Tensor, grid: ScanGrid,
                   unpadded: Optional[CellLipschitz] = None) -> CellLipschitz:
    """Cell bounds (:func:`~torchppm.certificate.local_bound.cell_lipschitz`) padded far enough
    to cover the grid (masked grids overhang by 1/2 px);
    ``unpadded`` is returned as is when no padding is needed.

    >>> from torchppm import BSplineBasis, Domain
    >>> b = BSplineBasis(Domain.from_shape(16, 16), 6)
    >>> g = build_grid(b.domain, 0.25, torch.device("cpu"))
    >>> cells_for_grid(b, torch.zeros(1, b.n, 2), g).pad
    0
    """
    xm, ym = basis.domain.extent
    dx, dy = basis.spacing
    over = max(0.0, -float(grid.xs[0]), float(grid.xs[-1]) - xm)
    overy = max(0.0, -float(grid.ys[0]), float(grid.ys[-1]) - ym)
    pad = 0
    if over > 0 or overy > 0:
        pad = int(math.ceil(max(over / dx, overy / dy))) + 1
    if pad == 0 and unpadded is not None:
        return unpadded
    return cell_lipschitz(basis, coeffs, pad)
