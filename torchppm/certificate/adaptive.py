"""Adaptive certification (:func:`certify_adaptive`): per-block grids on a rectangle, refining
only the blocks whose bound misses a target.

>>> from torchppm import BSplineBasis, Domain, PlanarMap
>>> certify_adaptive(PlanarMap(BSplineBasis(Domain.from_shape(16, 16), 6)), 1.5).certified
True
"""
from __future__ import annotations

import dataclasses
import time
from typing import Any, Dict, List, Optional, Tuple, Union

import torch

from .._checks import check_choice, check_int, check_K, check_kind
from ..bases.bspline import BSplineBasis
from ..mapping import PlanarMap
from .bounds import BlockBounds, block_bounds
from .certifier import METHODS, Certificate, _certificate, _check_delta, _map_on_device, _plan_method
from .grid import LocalField, ScanGrid, block_grid
from .injectivity import global_injectivity
from .scan import scan

__all__ = [
    "certify_adaptive",
]


def certify_adaptive(pmap: PlanarMap, K_max: float, kind: str = "iso", method: str = "local",
                     delta: Optional[float] = None, points_per_block: int = 9, max_level: int = 6,
                     blocks: Tuple[int, int] = (16, 16), device: Optional[Union[str, torch.device]] = None,
                     boundary: bool = True) -> Union[Certificate, List[Certificate]]:
    """Certify block by block, refining only the blocks whose bound exceeds ``K_max`` (quadtree-like).

    The rectangle is split into blocks (the knot cells for a B-spline basis, else a uniform
    ``blocks = (bx, by)`` partition). Each closed block gets its own uniform grid with
    ``points_per_block`` points along its longer side at level 0, doubled per level; a block whose
    proven bound is ``None`` or above ``K_max`` is re-evaluated one level finer, up to
    ``max_level`` (blocks with ``det J <= 0`` on their points are not refined: no grid can help).
    Every domain point lies in a block and within the block's fill distance of a point of its grid
    (the segment to it stays in the block), so the maximum of the per-block bounds (same bounds as
    :func:`~torchppm.certificate.certify`, with the block's own ``h``) bounds the distortion on the
    whole domain. The blocks of a level that lie side by side in a row are scanned in one pass
    over their union's grid and reduced block by block (:func:`_scan_blocks`; a point on a block
    edge takes the local constants of the cells on both sides): registered 256^2 maps (grid 19,
    16 x 16 blocks) 14.2 s -> 0.14 s (``swirl`` at K=3), 0.36 -> 0.10 s (``misaligned`` at K=1.2),
    1.5-2.0 -> 0.75-0.84 s (``swirl`` at K=2, 12.5 M points), the same points and bounds to 1e-6.

    Returns a :class:`Certificate` (a list for ``B > 1``) whose ``k_max`` is the proven maximum of
    the block bounds (it may exceed ``K_max`` when ``max_level`` is reached; ``notes`` says so),
    ``fill_distance`` the largest block fill distance, ``points_evaluated`` the total over blocks,
    and ``grid_shape`` the block layout ``(rows, columns)``. Rectangular domains only.

    >>> import torch
    >>> from torchppm import BSplineBasis, Domain, PlanarMap
    >>> b = BSplineBasis(Domain.from_shape(32, 32), 6)
    >>> m = PlanarMap(b, 0.002 * torch.randn(b.n, 2, generator=torch.Generator().manual_seed(0)))
    >>> c = certify_adaptive(m, 1.2, max_level=2)
    >>> c.certified and c.k_max <= 1.2, c.grid_shape
    (True, (3, 3))
    """
    t0 = time.perf_counter()
    if not isinstance(pmap, PlanarMap):
        raise TypeError(f"pmap: expected a torchppm PlanarMap, got {type(pmap).__name__}")
    Km = check_K(K_max, "K_max")
    kind = check_kind(kind)
    check_choice(method, "method", METHODS)
    dv = _check_delta(delta)
    ppb = check_int(points_per_block, "points_per_block", lo=2)
    levels_max = check_int(max_level, "max_level", lo=0)
    try:
        bx, by = (int(blocks[0]), int(blocks[1]))
    except Exception as exc:
        raise ValueError(f"blocks: expected (bx, by) integers, got {blocks!r}") from exc
    if bx < 1 or by < 1:
        raise ValueError(f"blocks: expected (bx, by) >= 1, got {blocks!r}")
    basis = pmap.basis
    dom = basis.domain
    if dom.mask is not None:
        raise ValueError("pmap: adaptive certification supports rectangular domains only; use certify")
    if not basis.has_modulus:
        raise ValueError(f"pmap: no gradient modulus is known for basis {basis.name!r}")
    if pmap.batch_size > 1:
        out = []
        for b in range(pmap.batch_size):
            one = PlanarMap(basis, pmap.coeffs.detach()[b:b + 1], pmap.affine.detach()[b:b + 1],
                            dtype=torch.float64, device=pmap.coeffs.device)
            c = certify_adaptive(one, Km, kind, method, dv, ppb, levels_max, blocks, device, boundary)
            out.append(dataclasses.replace(c, batch_index=b, batch_size=pmap.batch_size))
        return out
    dev, coeffs, aff = _map_on_device(pmap, device)
    plan = _plan_method(basis, coeffs, method)
    xm, ym = dom.extent
    if isinstance(basis, BSplineBasis):
        Ky, Kx = basis.grid[1] - 3, basis.grid[0] - 3
        xe = [xm * p / Kx for p in range(Kx + 1)]
        ye = [ym * q / Ky for q in range(Ky + 1)]
    else:
        xe = [xm * p / bx for p in range(bx + 1)]
        ye = [ym * q / by for q in range(by + 1)]
    pending = [(i, j) for i in range(len(ye) - 1) for j in range(len(xe) - 1)]
    final: Dict[Tuple[int, int], Tuple[BlockBounds, ScanGrid, int]] = {}
    for level in range(levels_max + 1):
        nxt = []
        for i, j0, j1 in _row_runs(pending):
            for j, (r, grid) in _scan_blocks(basis, coeffs, aff, xe, ye, i, j0, j1, ppb, level, kind, dv,
                                             plan, dev).items():
                final[(i, j)] = (r, grid, level)
                if (r.k_max is None or r.k_max > Km) and r.oriented and level < levels_max:
                    nxt.append((i, j))
        pending = nxt
        if not pending:
            break
    rs = [v[0] for v in final.values()]
    hmax = max(v[1].h for v in final.values())
    levels: Dict[int, int] = {}
    for v in final.values():
        levels[v[2]] = levels.get(v[2], 0) + 1
    ks = [r.k_max for r in rs]
    k = max(ks) if all(v is not None for v in ks) else None
    kps = [r.k_max_paper for r in rs]
    failing = [r for r in rs if r.k_max is None]
    reason = None
    if k is None:
        reason = (f"{len(failing)} of {len(rs)} blocks not certified at level {max_level} "
                  f"(e.g. {failing[0].reason})")
    notes = [f"adaptive: blocks per level {dict(sorted(levels.items()))}, target K_max = {Km:.6g}"]
    if k is not None and k > Km:
        notes.append(f"target K_max not reached within max_level = {max_level}")
    whole = BlockBounds(
        s2min=min(r.s2min for r in rs), nonpos=sum(r.nonpos for r in rs), npoints=sum(r.npoints for r in rs),
        Sigma_max=max(r.Sigma_max for r in rs), sigma_min=min(r.sigma_min for r in rs),
        det_min=min(r.det_min for r in rs), D_max=max(r.D_max for r in rs), omega_h_paper=plan.paper[0](hmax),
        k_max=k, k_max_paper=max(kps) if all(v is not None for v in kps) else None,
        sigma_lower=min(r.sigma_lower for r in rs), Sigma_upper=max(r.Sigma_upper for r in rs),
        omega_h=max(r.omega_h for r in rs), reason=reason, locally=all(r.locally for r in rs))
    bnd, glob, why = None, None, "boundary proof skipped (boundary=False)"
    if boundary:
        bnd, glob, why = global_injectivity(basis, dom, coeffs[0], aff[0], whole.locally, whole.sigma_lower,
                                            plan.jacobian_modulus(0), whole.det_changes_sign)
    return _certificate(whole, kind=kind, K=Km, delta=dv, method=plan.label + " (adaptive)",
                        fill_distance=hmax, boundary_injective=bnd, globally_injective=glob,
                        injectivity_reason=why, points_evaluated=whole.npoints,
                        grid_shape=(len(ye) - 1, len(xe) - 1), seconds=time.perf_counter() - t0,
                        batch_index=0, batch_size=1, notes=tuple(notes))


def _row_runs(blocks: List[Tuple[int, int]]) -> List[Tuple[int, int, int]]:
    """The blocks ``(i, j)`` as runs of consecutive columns in a row: ``(i, j0, j1)``.

    >>> _row_runs([(0, 0), (0, 1), (0, 3), (1, 2)])
    [(0, 0, 1), (0, 3, 3), (1, 2, 2)]
    """
    out: List[Tuple[int, int, int]] = []
    for i, j in sorted(blocks):
        if out and out[-1][0] == i and out[-1][2] == j - 1:
            out[-1] = (i, out[-1][1], j)
        else:
            out.append((i, j, j))
    return out


def _scan_blocks(basis: Any, coeffs: torch.Tensor, aff: torch.Tensor, xe: List[float], ye: List[float], i: int,
                 j0: int, j1: int, ppb: int, level: int, kind: str, dv: Optional[float], plan: Any,
                 dev: torch.device) -> Dict[int, Tuple[BlockBounds, ScanGrid]]:
    """The bounds of the blocks ``(i, j0..j1)`` (equal-size, side by side) at ``level``: one scan of
    their union's grid (each block's own grid, its corners included: the union's columns at
    ``(ppb - 1) 2^level`` per block), reduced per block over its columns (:func:`scan`'s
    ``per_column``; a block's edge columns are its neighbours' too). ``{j: (bounds, grid)}``."""
    x0, x1, y0, y1 = xe[j0], xe[j1 + 1], ye[i], ye[i + 1]
    nb = j1 - j0 + 1
    step = max((x1 - x0) / nb, y1 - y0) / ((ppb - 1) * 2 ** level)
    grid = block_grid(x0, x1, y0, y1, step, dev)
    per = (grid.shape[1] - 1) // nb
    out: Dict[int, Tuple[BlockBounds, ScanGrid]] = {}
    if nb > 1 and per * nb != grid.shape[1] - 1:   # not the blocks' own columns (tall blocks): one at a time
        for j in range(j0, j1 + 1):
            out.update(_scan_blocks(basis, coeffs, aff, xe, ye, i, j, j, ppb, level, kind, dv, plan, dev))
        return out
    field = LocalField(plan.cells, grid) if plan.use_local else None
    cols = scan(basis, coeffs, aff, grid, kind, field, per_column=True)
    L = field.grid_lipschitz() if field is not None else None
    for k, j in enumerate(range(j0, j1 + 1)):
        sl = slice(k * per, (k + 1) * per + 1)
        g = dataclasses.replace(grid, xs=grid.xs[sl], npoints=int(grid.shape[0] * (sl.stop - sl.start)))
        out[j] = (block_bounds(cols.reduce_columns(sl), 0, g, kind, dv, plan.paper, L), g)
    return out
