"""The finer pass of a tight certificate only where the first grid's bound is too large
(:func:`tight_bands`).

The local bound holds point by point (:class:`~torchppm.certificate.grid.LocalField`): every
point ``x`` of a rectangle of consecutive grid rows and columns lies in a grid cell of the
rectangle, within the fill distance of one of the cell's corners, so the largest per-point bound
over the rectangle's grid points bounds the distortion on it, and the certificate's bound is the
largest over any rectangles that cover the domain, each from its own grid. The first grid's rows
are cut into :data:`STRIPS` strips; the strips whose bound exceeds the aim are scanned again, a
band of consecutive ones at a time, at the first grid's spacing column by column
(:func:`~torchppm.certificate.scan.scan`'s ``per_column``), their columns cut into :data:`STRIPS`
blocks, and the blocks above the aim (consecutive ones as one rectangle) are scanned on a finer
block grid of the rectangle (corners included); then the pieces kept whose bound exceeds the
refined rectangles' largest are refined too, so the certificate is as tight as refining every
point would make it. :func:`~torchppm.certificate.certify_batch` with ``tight=True`` takes it
for the isometric local bound on a rectangle (a masked domain or the conformal bound: the whole
grid again). Registered bundled pairs, the same ``k_max`` as refining every row (times: medians
of 3 in one process): ``swirl`` at K=2 4.5 M points (25 % of the domain) in 108-125 ms, against
8.4 M in 189-231 ms with whole strips (53 %) and 14.8 M in 350-366 ms for every row;
``misaligned`` at K=1.2 0.09 M (8 %) in 10-11 ms against 0.30 M and 1.05 M in 19-21 ms;
``smooth`` / ``multimodal`` at K=1.1 within noise. Finer grids below :data:`BAND_POINTS` are
scanned whole (``swirl`` at K=3, 0.31 M points: 20-23 ms part by part, 14-15 ms whole).

>>> from torchppm import BSplineBasis, Domain
>>> from torchppm.certificate.grid import build_grid
>>> from torchppm.certificate.local_bound import bspline_cell_lipschitz
>>> b = BSplineBasis(Domain.from_shape(16, 16), 6)
>>> z, A = torch.zeros(1, b.n, 2, dtype=torch.float64), torch.eye(2, 3, dtype=torch.float64)[None]
>>> g = build_grid(b.domain, 0.25, z.device)
>>> st, points, fraction, L, h = tight_bands(b, z, A, g, 0.1, bspline_cell_lipschitz(b, z), 1.5)
>>> round(float(st.up2max[0]) / 2, 9), points, fraction, h   # the identity: no strip above the aim
(1.0, 25, 0.0, 0.0)
"""
from __future__ import annotations

import dataclasses
import math
from typing import List, Optional, Tuple

import torch

from ..bases.base import Basis
from .bounds import ROUND_MARGIN, local_iso_bound
from .grid import LocalField, ScanGrid, block_grid, cells_for_grid
from .local_bound import CellLipschitz
from .scan import ScanStats, scan

__all__ = ["BAND_POINTS", "STRIPS", "strip_bounds", "tight_bands"]

#: strips of grid rows the first grid is cut into, and column blocks a strip above the aim is cut into
STRIPS = 32
#: the finer grids of at least this many points are refined part by part; smaller ones whole, the
#: maps of one spacing in one scan (each part is a scan of its own, 1-2 ms of set-up: 8 maps of
#: 128^2, grid 10, at K=1.6, 31 k points each, took 285 ms in 177 parts against 30 ms whole)
BAND_POINTS = 500_000


def strip_bounds(up2: torch.Tensor, lo2: torch.Tensor, edges: List[int], margin: float) -> List[float]:
    """The isometric local bound of each strip ``[edges[j], edges[j + 1]]`` (grid rows, both
    included) from the rows' ``max (S2 + 2 h L)`` and ``min (s2 - 2 h L)`` ``up2, lo2 (ny,)``
    (:func:`~torchppm.certificate.bounds.local_iso_bound` of each strip's extremes).

    >>> t = lambda *v: torch.tensor(v, dtype=torch.float64)
    >>> strip_bounds(t(2.0, 2.4, 3.0), t(2.0, 1.6, 0.0), [0, 1, 2], 0.0)
    [1.25, inf]
    """
    return [local_iso_bound(float(up2[a:b + 1].max()), float(lo2[a:b + 1].min()), margin)
            for a, b in zip(edges[:-1], edges[1:])]


def _bands(rows: List[int]) -> List[Tuple[int, int]]:
    """Runs of consecutive strip indices ``rows`` (sorted) as ``(first, last)`` pairs."""
    out: List[Tuple[int, int]] = []
    for j in rows:
        if out and out[-1][1] == j - 1:
            out[-1] = (out[-1][0], j)
        else:
            out.append((j, j))
    return out


def tight_bands(basis: Basis, coeffs: torch.Tensor, aff: torch.Tensor, grid: ScanGrid, step: float,
                cells: CellLipschitz, aim: float,
                first: Optional[Tuple[ScanStats, torch.Tensor, torch.Tensor, torch.Tensor]] = None
                ) -> Tuple[ScanStats, int, float, torch.Tensor, float]:
    """The statistics of one map's certificate with the parts of ``grid`` (a rectangle's) whose
    isometric local bound exceeds ``aim`` scanned again on block grids of spacing at most
    ``step`` (see the module).

    Args:
        basis, coeffs ``(1, n, 2)`` float64, aff ``(1, 2, 3)``: the map; grid: its first grid;
        cells: its knot-cell bounds (:func:`~torchppm.certificate.local_bound.cell_lipschitz`).
        first: the map's :class:`ScanStats` of ``grid`` (batch of 1), its rows' ``up2, lo2 (ny,)``
            and largest local constant ``(1,)`` (the scan's ``row_stats``), when the caller
            scanned it so; else ``grid`` is scanned here.
    Returns:
        ``(stats, points, fraction, L, h)``: :class:`ScanStats` whose point extremes are over
        every point scanned and whose ``up2max`` / ``lo2min`` are the largest / smallest over the
        pieces kept and the rectangles refined (``block_bounds`` of them is the certificate's
        bound), the points of both grids, the fraction of the domain's area refined, the first
        grid's largest local constant ``(1,)`` and the rectangles' largest fill distance (0: none).
    """
    dev = coeffs.device
    ny, nx = grid.shape

    def local_scan(g: ScanGrid, **kw) -> Tuple[ScanStats, LocalField]:
        """The map's scan of ``g`` with its local bound (``kw``: :func:`scan`'s) and that field."""
        field = LocalField(cells_for_grid(basis, coeffs, g, cells), g)
        return scan(basis, coeffs, aff, g, "iso", field, **kw), field

    if first is None:
        rows = (torch.full((1, ny), -math.inf, dtype=torch.float64, device=dev),
                torch.full((1, ny), math.inf, dtype=torch.float64, device=dev))
        st0, field = local_scan(grid, row_stats=rows)
        first = (st0, rows[0][0].cpu(), rows[1][0].cpu(), field.L_max.cpu())
    coarse, up2, lo2, L = first
    margin = ROUND_MARGIN * max(1.0, 0.5 * float(coarse.S2max[0]))
    edges = _edges(ny, STRIPS)
    cedges = _edges(nx, STRIPS)
    # pieces kept at the first grid's spacing: (rows r0..r1, columns c0..c1, up2, lo2), inclusive
    kept: List[Tuple[int, int, int, int, float, float]] = []
    fine: List[Tuple[ScanStats, int, float, float]] = []   # (stats, points, area, h) of the refined rectangles

    def refine(r0: int, r1: int, c0: int, c1: int) -> None:
        x0, x1, y0, y1 = float(grid.xs[c0]), float(grid.xs[c1]), float(grid.ys[r0]), float(grid.ys[r1])
        bg = block_grid(x0, x1, y0, y1, step, dev)
        fine.append((local_scan(bg)[0], bg.npoints, (x1 - x0) * (y1 - y0), bg.h))

    ks = strip_bounds(up2, lo2, edges, margin)
    for j, k in enumerate(ks):
        if k <= aim:
            r0, r1 = edges[j], edges[j + 1]
            kept.append((r0, r1, 0, nx - 1, float(up2[r0:r1 + 1].max()), float(lo2[r0:r1 + 1].min())))
    for a, b in _bands([j for j, k in enumerate(ks) if k > aim]):
        # the band's columns at the first grid's spacing: column blocks above the aim refined
        r0, r1 = edges[a], edges[b + 1]
        sub = dataclasses.replace(grid, ys=grid.ys[r0:r1 + 1], npoints=nx * (r1 - r0 + 1))
        cols = local_scan(sub, per_column=True)[0]
        cu, cl = cols.up2max[0], cols.lo2min[0]
        cks = strip_bounds(cu, cl, cedges, margin)
        for i, k in enumerate(cks):
            if k <= aim:
                c0, c1 = cedges[i], cedges[i + 1]
                kept.append((r0, r1, c0, c1, float(cu[c0:c1 + 1].max()), float(cl[c0:c1 + 1].min())))
        for c, d in _bands([i for i, k in enumerate(cks) if k > aim]):
            refine(r0, r1, cedges[c], cedges[d + 1])
    if fine:   # pieces kept whose bound exceeds the refined rectangles': refined too
        kf = max(local_iso_bound(float(st.up2max[0]), float(st.lo2min[0]), margin) for st, _, _, _ in fine)
        over = [local_iso_bound(q[4], q[5], margin) > kf for q in kept]
        for q in (q for q, o in zip(kept, over) if o):
            refine(*q[:4])
        kept = [q for q, o in zip(kept, over) if not o]
    up = [q[4] for q in kept] + [float(f[0].up2max[0]) for f in fine]
    lo = [q[5] for q in kept] + [float(f[0].lo2min[0]) for f in fine]
    # point extremes over every point scanned (the parts as columns of one reduction); the bound's
    # terms over the pieces kept and the rectangles refined
    parts = [coarse] + [f[0] for f in fine]
    stacked = ScanStats(**{f.name: torch.cat([getattr(p, f.name) for p in parts])[None]
                           for f in dataclasses.fields(ScanStats)})
    stats = dataclasses.replace(stacked.reduce_columns(), up2max=torch.tensor([max(up)], dtype=torch.float64),
                                lo2min=torch.tensor([min(lo)], dtype=torch.float64))
    area = float(grid.xs[-1] - grid.xs[0]) * float(grid.ys[-1] - grid.ys[0])
    refined = sum(f[2] for f in fine)
    return (stats, grid.npoints + sum(f[1] for f in fine), (refined / area if area > 0 else 0.0), L,
            max([f[3] for f in fine], default=0.0))


def _edges(n: int, parts: int) -> List[int]:
    """Indices ``0 .. n - 1`` cut into at most ``parts`` runs sharing their end points.

    >>> _edges(9, 4), _edges(3, 32)
    ([0, 2, 4, 6, 8], [0, 1, 2])
    """
    s = max(1, min(parts, n - 1))
    return sorted({round(j * (n - 1) / s) for j in range(s + 1)})
