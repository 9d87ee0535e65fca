"""The finer pass of a tight certificate only where the first grid's bound is too large
(:func:`tight_bands`).

The local bound holds point by point (:class:`~torchppm.certificate.grid.LocalField`): every
point ``x`` of a strip of consecutive grid rows lies in a grid cell of the strip, within the
fill distance of one of the cell's corners, so the largest per-point bound over the strip's rows
bounds the distortion on the strip, and the certificate's bound is the largest over any strips
that cover the domain, each from its own grid. The first grid's rows are cut into
:data:`STRIPS` strips; the strips whose bound exceeds the aim are scanned again, consecutive
ones as one band, on a finer block grid of the band (corners included); then the strips not
refined whose bound exceeds the bands' largest are refined too, so the certificate is as tight
as refining every row would make it. :func:`~torchppm.certificate.certify_batch` with
``tight=True`` takes it for the isometric local bound on a rectangle (a masked domain or the
conformal bound: the whole grid again). Registered bundled pairs, the finer pass on the strips
against every row refined (the same ``k_max`` in each case): ``swirl`` at K=2 8.4 M points (53 %
of the rows) in 0.24-0.32 s against 14.8 M in 0.37-0.46 s, ``misaligned`` at K=1.2 0.30 M (28 %)
in 13-16 ms against 1.05 M in 22-24 ms, ``smooth`` and ``multimodal`` at K=1.1 (59-85 %) and
``swirl`` at K=3 within noise.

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

import math
from typing import List, Optional, Tuple

import torch

from ..bases.base import Basis
from .bounds import ROUND_MARGIN, local_iso_bound
from .grid import LocalField, ScanGrid, block_grid, cells_for_grid
from .local_bound import CellLipschitz
from .scan import ScanStats, scan

__all__ = ["STRIPS", "strip_bounds", "tight_bands"]

#: strips of grid rows the first grid is cut into (each refined or kept as a whole)
STRIPS = 32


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
    """The statistics of one map's certificate with the strips of ``grid`` (a rectangle's) whose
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
        strips kept and the bands refined (``block_bounds`` of them is the certificate's bound),
        the points scanned (both grids), the fraction of the domain's height refined, the first
        grid's largest local constant ``(1,)`` and the bands' largest fill distance (0: none).
    """
    dev = coeffs.device
    ny = grid.shape[0]
    if first is None:
        rows = (torch.full((1, ny), -math.inf, dtype=torch.float64, device=dev),
                torch.full((1, ny), math.inf, dtype=torch.float64, device=dev))
        field = LocalField(cells_for_grid(basis, coeffs, grid, cells), grid)
        first = (scan(basis, coeffs, aff, grid, "iso", field, row_stats=rows), rows[0][0].cpu(), rows[1][0].cpu(),
                 field.L_max.cpu())
    coarse, up2, lo2, L = first
    margin = ROUND_MARGIN * max(1.0, 0.5 * float(coarse.S2max[0]))
    s = max(1, min(STRIPS, ny - 1))
    edges = sorted({round(j * (ny - 1) / s) for j in range(s + 1)})
    ks = strip_bounds(up2, lo2, edges, margin)
    done: dict = {}   # strip index -> the statistics of the band that refined it

    def refine(strips: List[int]) -> None:
        for a, b in _bands(strips):
            y0, y1 = float(grid.ys[edges[a]]), float(grid.ys[edges[b + 1]])
            bg = block_grid(float(grid.xs[0]), float(grid.xs[-1]), y0, y1, step, dev)
            st = scan(basis, coeffs, aff, bg, "iso", LocalField(cells_for_grid(basis, coeffs, bg, cells), bg))
            for j in range(a, b + 1):
                done[j] = (st, bg.npoints, (a, b), bg.h)

    refine([j for j, k in enumerate(ks) if k > aim])
    if done:   # strips kept whose bound exceeds the refined bands': refined too
        fine = [v[0] for v in {v[2]: v for v in done.values()}.values()]
        kf = max(local_iso_bound(float(st.up2max[0]), float(st.lo2min[0]), margin) for st in fine)
        refine([j for j, k in enumerate(ks) if j not in done and k > kf])
    bands = list({v[2]: v for v in done.values()}.values())
    kept = [j for j in range(len(ks)) if j not in done]
    up = [float(up2[edges[j]:edges[j + 1] + 1].max()) for j in kept] + [float(v[0].up2max[0]) for v in bands]
    lo = [float(lo2[edges[j]:edges[j + 1] + 1].min()) for j in kept] + [float(v[0].lo2min[0]) for v in bands]
    parts = [coarse] + [v[0] for v in bands]

    def red(name: str, op: str) -> torch.Tensor:
        t = torch.stack([getattr(p, name) for p in parts])
        return t.amax(0) if op == "max" else t.amin(0) if op == "min" else t.sum(0)

    one = lambda v: torch.tensor([v], dtype=torch.float64)   # noqa: E731
    stats = ScanStats(S2max=red("S2max", "max"), s2min=red("s2min", "min"), sig2min=red("sig2min", "min"),
                      det4min=red("det4min", "min"), nonpos=red("nonpos", "sum"), confmax=red("confmax", "max"),
                      up2max=one(max(up)), lo2min=one(min(lo)), confloc=red("confloc", "max"))
    height = float(grid.ys[-1] - grid.ys[0])
    refined = sum(float(grid.ys[edges[v[2][1] + 1]] - grid.ys[edges[v[2][0]]]) for v in bands)
    h_fine = max([bh for _, _, _, bh in done.values()], default=0.0)
    return (stats, grid.npoints + sum(n for _, n, _, _ in bands), (refined / height if height > 0 else 0.0),
            L, h_fine)
