"""The dense tiled scan: one pass of the Jacobian over a collocation grid in row tiles (bounded
memory, no array of all Jacobians held), reduced to per-map extremes (:func:`scan`,
:class:`ScanStats`).

>>> from torchppm import BSplineBasis, Domain
>>> from torchppm.certificate.grid import build_grid
>>> b = BSplineBasis(Domain.from_shape(16, 16), 6)
>>> A = torch.tensor([[[2.0, 0.0, 0.0], [0.0, 1.0, 0.0]]], dtype=torch.float64)
>>> st = scan(b, torch.zeros(1, b.n, 2, dtype=torch.float64), A, build_grid(b.domain, 0.25, A.device), "iso")
>>> round(float(st.S2max[0]) / 2, 9), round(float(st.sig2min[0]) / 2, 9)  # Sigma = 2, sigma = 1
(2.0, 1.0)
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Dict, Optional, Sequence, Tuple

import torch

from ..bases.base import Basis
from ..bases.bspline import BSplineBasis
from .grid import LocalField, ScanGrid

__all__ = [
    "TILE_ELEMS",
    "ScanStats",
    "scan",
]

#: tile budget: elements of one (B, rows, nx) plane
TILE_ELEMS = 1 << 22


@dataclass(frozen=True)
class ScanStats:
    """Per-map reductions of one :func:`scan`, each a ``(B,)`` CPU tensor.

    Doubled quantities (exact in float64 and cheaper): ``S2 = 2 Sigma``,
    ``s2 = 2 (|J_S| - |J_A|)`` (signed: ``s2 > 0 <=> det J > 0``, ``|s2| = 2 sigma``; eq. 20).

    Attributes:
        S2max: ``max_z S2``; s2min: ``min_z s2``; sig2min: ``min_z |s2|`` (``2 min sigma``).
        det4min: ``min_z S2 s2`` (``4 min det J``).
        nonpos: int64, number of collocation points with ``det J <= 0``.
        confmax: ``max_z Sigma / sigma`` (``inf`` at a point with ``det J <= 0``; conf scans only).
        up2max, lo2min: with a local field, ``max_z (S2 + 2 h L_z)`` and ``min_z (s2 - 2 h L_z)``.
        confloc: with a local field (conf), ``max_z (Sigma_z + h L_z) / (sigma_z - h L_z)``
            (``inf`` where the denominator is ``<= 0``).
        Unused reductions keep their neutral value (``-inf`` for maxima, ``inf`` for minima).

    >>> z = ScanStats.empty(1, torch.device("cpu"))
    >>> float(z.S2max[0]), int(z.nonpos[0])
    (-inf, 0)
    """

    S2max: torch.Tensor
    s2min: torch.Tensor
    sig2min: torch.Tensor
    det4min: torch.Tensor
    nonpos: torch.Tensor
    confmax: torch.Tensor
    up2max: torch.Tensor
    lo2min: torch.Tensor
    confloc: torch.Tensor

    @classmethod
    def empty(cls, B: int, device: torch.device) -> "ScanStats":
        """Neutral reductions for ``B`` maps (before any tile)."""
        def full(v: float) -> torch.Tensor:
            return torch.full((B,), v, dtype=torch.float64, device=device)

        inf = math.inf
        return cls(S2max=full(-inf), s2min=full(inf), sig2min=full(inf), det4min=full(inf),
                   nonpos=torch.zeros((B,), dtype=torch.int64, device=device), confmax=full(-inf),
                   up2max=full(-inf), lo2min=full(inf), confloc=full(-inf))

    @classmethod
    def cat(cls, parts: Sequence["ScanStats"]) -> "ScanStats":
        """Concatenate the statistics of consecutive batch chunks.

        >>> z = ScanStats.empty(1, torch.device("cpu"))
        >>> ScanStats.cat([z, z]).s2min.shape
        torch.Size([2])
        """
        return cls(**{f.name: torch.cat([getattr(p, f.name) for p in parts])
                      for f in dataclasses.fields(cls)})

    def cpu(self) -> "ScanStats":
        """The same statistics on the CPU."""
        return ScanStats(**{f.name: getattr(self, f.name).cpu() for f in dataclasses.fields(self)})

    def reduce_columns(self, cols: Optional[slice] = None) -> "ScanStats":
        """Per-column statistics (fields ``(B, nx)``, :func:`scan`'s ``per_column``) reduced over
        the columns ``cols`` (default all) to ``(B,)``.

        >>> z = ScanStats.empty(1, torch.device("cpu"))
        >>> c = ScanStats(**{f.name: torch.stack([getattr(z, f.name)] * 3, 1) for f in dataclasses.fields(z)})
        >>> c.reduce_columns(slice(0, 2)).s2min.shape
        torch.Size([1])
        """
        sl = slice(None) if cols is None else cols
        ops = {"S2max": "max", "s2min": "min", "sig2min": "min", "det4min": "min", "nonpos": "sum",
               "confmax": "max", "up2max": "max", "lo2min": "min", "confloc": "max"}
        out = {}
        for name, op in ops.items():
            t = getattr(self, name)[:, sl]
            out[name] = t.amax(dim=1) if op == "max" else t.amin(dim=1) if op == "min" else t.sum(dim=1)
        return ScanStats(**out)


# ---------------------------------------------------------------------------- dense scan
def _tile_rows(B: int, nx: int) -> int:
    """Rows per tile: >= 64 (the separable B-spline path is slow on thinner tiles), bounded memory."""
    rows = max(64, int(math.ceil(262_144 / max(nx, 1))))
    cap = max(8, TILE_ELEMS // max(1, B * nx))
    return max(1, min(rows, cap))


def _generic_part_tiles(basis: Basis, coeffs: torch.Tensor, A: torch.Tensor, grid: ScanGrid, rows: int):
    """Row tiles of ``(2 J_S, 2 J_A)`` components ``[p, q, a, b]``, each ``(B, r, nx)``, through
    ``basis.iter_grid_planes`` plus the constant Jacobian ``A`` of the affine part (eq. 19)."""
    B = coeffs.shape[0]
    a00, a01, a10, a11 = A[:, 0, 0], A[:, 0, 1], A[:, 1, 0], A[:, 1, 1]
    consts = [(c.reshape(B, 1, 1), bool((c != 0).any())) for c in (a00 + a11, a01 - a10, a00 - a11, a01 + a10)]
    for sl, _, J in basis.iter_grid_planes(coeffs, grid.xs, grid.ys, rows, 1, False):
        ux, uy, vx, vy = J[:, 0, 0], J[:, 0, 1], J[:, 1, 0], J[:, 1, 1]  # (B, r, nx) each
        parts = [ux + vy, uy - vx, ux - vy, uy + vx]  # 2 J_S, 2 J_A of the non-affine part
        for t, (c, nz) in zip(parts, consts):
            if nz:
                t.add_(c)
        yield sl, parts


def _bspline_part_tiles(basis: BSplineBasis, coeffs: torch.Tensor, A: torch.Tensor, grid: ScanGrid, rows: int):
    """Same tiles as :func:`_generic_part_tiles` for B-splines, one matrix product per tile.

    ``2 J_S`` and ``2 J_A`` are linear in the coefficients: with the 1D factor matrices
    ``By0, By1 (ny, gy)`` and ``CXd = C Bxd^T (gy, nx)`` per component,
    ``u_x + v_y = [By0 | By1] [CX1_u; CX0_v]``, ``u_y - v_x = [By0 | By1] [-CX1_v; CX0_u]``,
    ``u_x - v_y = [By0 | By1] [CX1_u; -CX0_v]``, ``u_y + v_x = [By0 | By1] [CX1_v; CX0_u]``:
    all four planes of a tile come from one ``(r, 2 gy) @ (2 gy, 4 B nx)`` product. On a grid inside
    the bounding rectangle the affine part is added in coefficient space (the Greville abscissae
    ``g_i`` reproduce ``x`` there: ``sum_i (A g_i) f_i = A x``), so it costs nothing per point.
    """
    B = coeffs.shape[0]
    gx, gy = basis.grid
    xs, ys = grid.xs.to(torch.float64), grid.ys.to(torch.float64)
    xm, ym = basis.domain.extent
    inside = (float(xs[0]) >= 0.0 and float(xs[-1]) <= xm * (1 + 1e-15)
              and float(ys[0]) >= 0.0 and float(ys[-1]) <= ym * (1 + 1e-15))
    c = coeffs
    if inside:
        (dx, dy), (ox, oy) = basis.spacing, basis.origin
        X = ox + (torch.arange(gx, dtype=torch.float64, device=c.device) + 2.0) * dx
        Y = oy + (torch.arange(gy, dtype=torch.float64, device=c.device) + 2.0) * dy
        G = torch.stack(torch.broadcast_tensors(X.unsqueeze(0), Y.unsqueeze(1)), -1).reshape(-1, 2)  # (n, 2)
        c = c + torch.einsum("nj,bij->bni", G, A[:, :, :2])  # Greville: sum (A g_i) f_i = A x
    Bx0, Bx1 = (m.transpose(0, 1) for m in basis.axis_matrices(xs, 0, 1))  # (gx, nx)
    By0, By1 = basis.axis_matrices(ys, 1, 1)  # (ny, gy)
    C = c.reshape(B, gy, gx, 2).permute(0, 3, 1, 2)  # (B, 2, gy, gx)
    CX0, CX1 = torch.matmul(C, Bx0), torch.matmul(C, Bx1)  # (B, 2, gy, nx)
    M = torch.stack([torch.cat([CX1[:, 0], CX0[:, 1]], 1), torch.cat([-CX1[:, 1], CX0[:, 0]], 1),
                     torch.cat([CX1[:, 0], -CX0[:, 1]], 1), torch.cat([CX1[:, 1], CX0[:, 0]], 1)], 1)
    nx = xs.shape[0]
    M = M.permute(2, 0, 1, 3).reshape(2 * gy, B * 4 * nx)  # (2 gy, B * 4 * nx)
    Yf = torch.cat([By0, By1], 1)  # (ny, 2 gy)
    consts = None
    if not inside:
        a00, a01, a10, a11 = A[:, 0, 0], A[:, 0, 1], A[:, 1, 0], A[:, 1, 1]
        consts = [cc.reshape(B, 1, 1) for cc in (a00 + a11, a01 - a10, a00 - a11, a01 + a10)]
    # banded rows: grid row y touches the 4 functions j0(y)..j0(y)+3 only (the clamp of
    # BSplineBasis._axis); rows sharing j0 use an (r, 8) @ (8, 4 B nx) product
    ny = ys.shape[0]
    oy_b, dy_b = basis.origin[1], basis.spacing[1]
    j0: Optional[torch.Tensor] = (torch.clamp(torch.floor((ys - oy_b) / dy_b), 3, gy - 1) - 3).long()
    win = j0.unsqueeze(1) + torch.arange(4, device=j0.device)  # (ny, 4)
    outside = By0.abs().sum() + By1.abs().sum() - By0.gather(1, win).abs().sum() - By1.gather(1, win).abs().sum()
    if float(outside) != 0.0:  # pragma: no cover - the window misses a nonzero: use the dense product
        j0 = None
    if j0 is None:
        segs = [(0, ny, None)]
    else:
        jc = j0.cpu()
        cut = (torch.nonzero(jc[1:] != jc[:-1]).reshape(-1) + 1).tolist()
        bounds = [0] + cut + [ny]
        segs = [(a, b, int(jc[a])) for a, b in zip(bounds[:-1], bounds[1:])]
    cache: Dict[int, Tuple[torch.Tensor, torch.Tensor]] = {}
    for a, b, j in segs:
        if j is None:
            cols, Ms = None, M
        else:
            if j not in cache:
                cols = torch.cat([torch.arange(j, j + 4), torch.arange(gy + j, gy + j + 4)]).to(M.device)
                cache = {j: (cols, M.index_select(0, cols))}
            cols, Ms = cache[j]
        for s0 in range(a, b, rows):
            sl = slice(s0, min(b, s0 + rows))
            Ys = Yf[sl] if cols is None else Yf[sl].index_select(1, cols)
            P = torch.matmul(Ys, Ms).view(-1, B, 4, nx).permute(1, 2, 0, 3)  # (B, 4, r, nx) view
            parts = [P[:, k] for k in range(4)]
            if consts is not None:
                parts = [t + cc for t, cc in zip(parts, consts)]
            yield sl, parts


def scan(basis: Basis, coeffs: torch.Tensor, A: torch.Tensor, grid: ScanGrid, kind: str,
         local: Optional[LocalField] = None, fast: bool = True,
         row_stats: Optional[Tuple[torch.Tensor, torch.Tensor]] = None, per_column: bool = False) -> ScanStats:
    """One tiled pass of the Jacobian over ``grid``, reduced per map to a :class:`ScanStats`.

    Args:
        basis: the basis; coeffs: ``(B, n, 2)`` float64; A: ``(B, 2, 3)`` affine part.
        grid: the collocation grid; kind: ``"iso"`` or ``"conf"`` (conf also reduces ratios).
        local: the per-point local modulus field (B-splines) or ``None``.
        fast: use the single-product B-spline path (:func:`_bspline_part_tiles`).
        row_stats: with ``local``, two ``(B, ny)`` float64 tensors filled in place with each grid
            row's ``max (S2 + 2 h L_z)`` and ``min (s2 - 2 h L_z)`` (the ``up2max`` and ``lo2min``
            of the row alone; :mod:`~torchppm.certificate.bands`).
        per_column: the statistics of each grid column, every field ``(B, nx)`` (the reductions
            run over the rows, then, without it, over the columns; blocks of columns:
            :func:`~torchppm.certificate.adaptive.certify_adaptive`).
    (See the module example.)
    """
    B = coeffs.shape[0]
    dev = coeffs.device
    inf = math.inf
    nx = grid.shape[1]

    def col(v: float) -> torch.Tensor:
        return torch.full((B, nx), v, dtype=torch.float64, device=dev)

    # column-wise accumulators (B, nx), reduced over the columns at the end
    S2max, s2min, sig2min, det4min = col(-inf), col(inf), col(inf), col(inf)
    nonpos = torch.zeros((B, nx), dtype=torch.int64, device=dev)
    confmax, up2max, lo2min, confloc = col(-inf), col(-inf), col(inf), col(-inf)

    def red(t: torch.Tensor, m: Optional[torch.Tensor], op: str) -> torch.Tensor:
        """Max / min over the rows of a ``(B, r, nx)`` tile's collocation points (mask ``m`` (r, nx))."""
        if m is not None:
            t = t.masked_fill(~m, -inf if op == "max" else inf)
        return t.amax(dim=1) if op == "max" else t.amin(dim=1)

    rows = _tile_rows(B, nx)
    tiles = _bspline_part_tiles if (fast and isinstance(basis, BSplineBasis)) else _generic_part_tiles
    for sl, parts in tiles(basis, coeffs, A, grid, rows):
        km = None
        if grid.keep is not None:
            km = grid.keep[sl]
            if not bool(km.any()):
                continue
        nS = (parts[0] * parts[0]).addcmul_(parts[1], parts[1]).sqrt_()  # 2 |J_S|
        nA = (parts[2] * parts[2]).addcmul_(parts[3], parts[3]).sqrt_()  # 2 |J_A|
        S2 = nS + nA  # 2 Sigma (eq. 20)
        s2 = nS.sub_(nA)  # 2 (|J_S| - |J_A|): sigma = |s2| / 2, sign(s2) = sign(det J)
        # column extremes per run of rows: the local profile w_z is constant along a run's
        # columns, so max_z (Sigma_z + w_z) = max_columns (max_rows Sigma + w) exactly
        runs = local.runs(sl) if local is not None else [(slice(0, S2.shape[1]), None)]
        smin = col(inf)
        for rs, w2 in runs:
            kr = km[rs] if km is not None else None
            St, st = S2[:, rs], s2[:, rs]
            if kr is not None:
                St, st = St.masked_fill(~kr, -inf), st.masked_fill(~kr, inf)
            cmax, cmin = St.amax(dim=1), st.amin(dim=1)  # (B, nx)
            S2max = torch.maximum(S2max, cmax)
            smin = torch.minimum(smin, cmin)
            if w2 is not None:
                up2max = torch.maximum(up2max, cmax + w2[:, 0])
                lo2min = torch.minimum(lo2min, cmin - w2[:, 0])
                if row_stats is not None:
                    r0 = sl.start + rs.start
                    row_stats[0][:, r0:r0 + St.shape[1]] = (St + w2).amax(dim=2)
                    row_stats[1][:, r0:r0 + St.shape[1]] = (st - w2).amin(dim=2)
        s2min = torch.minimum(s2min, smin)
        det4min = torch.minimum(det4min, red(S2 * s2, km, "min"))
        folded = bool((smin <= 0).any())
        if folded:
            bad = s2 <= 0 if km is None else (s2 <= 0) & km
            nonpos = nonpos + bad.sum(dim=1)
            sig2min = torch.minimum(sig2min, red(s2.abs(), km, "min"))
        else:
            sig2min = torch.minimum(sig2min, smin)
        if kind != "conf":
            continue
        if folded:
            ratio = torch.where(s2 > 0, S2 / s2.clamp_min(1e-300), torch.full_like(s2, inf))
        else:
            ratio = S2 / s2
        confmax = torch.maximum(confmax, red(ratio, km, "max"))
        if local is None:
            continue
        for rs, w2 in runs:  # per point (Sigma_z + w_z) / (sigma_z - w_z); inf where a column's lo <= 0
            kr = km[rs] if km is not None else None
            up_t = torch.add(S2[:, rs], w2)
            lo_t = torch.sub(s2[:, rs], w2)
            lo = red(lo_t, kr, "min")
            r = red(up_t.div_(lo_t.clamp_min(1e-300)), kr, "max")
            confloc = torch.maximum(confloc, torch.where(lo > 0, r, torch.full_like(lo, inf)))
    out = ScanStats(S2max=S2max, s2min=s2min, sig2min=sig2min, det4min=det4min, nonpos=nonpos,
                    confmax=confmax, up2max=up2max, lo2min=lo2min, confloc=confloc)
    return (out if per_column else out.reduce_columns()).cpu()
