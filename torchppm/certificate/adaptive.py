"""Adaptive certification (:func:`certify_adaptive`): per-block grids on a rectangle, refining
only the blocks whose bound misses a target.
"""
from __future__ import annotations

import dataclasses
import math
import time
from typing import Any, Dict, List, Optional, Tuple, Union

import numpy as np
import torch

from ..bases.bspline import BSplineBasis
from ..mapping import PlanarMap
from ._validation import _check_delta, _check_kind, _check_Kv, _check_method
from .certifier import Certificate, _bounds
from .grid import _Grid, _LocalField
from .injectivity import _global_injectivity
from .local_bound import bspline_cell_lipschitz
from .moduli import Modulus, _gradient_jacobian_modulus, paper_modulus
from .scan import _scan

__all__ = [
    "certify_adaptive",
]

# ---------------------------------------------------------------------------- adaptive certification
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
    :func:`certify`, with the block's own ``h``) bounds the distortion on the whole domain.

    Returns a :class:`Certificate` (a list for ``B > 1``) whose ``k_max`` is the proven maximum of
    the block bounds (it may exceed ``K_max`` when ``max_level`` is reached; ``notes`` says so),
    ``fill_distance`` the largest block fill distance, ``points_evaluated`` the total over blocks,
    and ``grid_shape`` the block layout ``(rows, columns)``. Rectangular domains only.
    """
    t0 = time.perf_counter()
    if not isinstance(pmap, PlanarMap):
        raise ValueError(f"pmap: expected a torchppm PlanarMap, got {type(pmap).__name__}")
    Km = _check_Kv(K_max, "K_max")
    kind = _check_kind(kind)
    _check_method(method)
    dv = _check_delta(delta)
    for name, v, lo in (("points_per_block", points_per_block, 2), ("max_level", max_level, 0)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or int(v) < lo:
            raise ValueError(f"{name}: expected an integer >= {lo}, got {v!r}")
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
            c = certify_adaptive(one, Km, kind, method, dv, points_per_block, max_level, blocks, device, boundary)
            out.append(dataclasses.replace(c, batch_index=b, batch_size=pmap.batch_size))
        return out
    try:
        dev = torch.device(device) if device is not None else pmap.coeffs.device
    except Exception as exc:
        raise ValueError(f"device: not a torch device: {device!r}") from exc
    coeffs = pmap.coeffs.detach().to(device=dev, dtype=torch.float64)
    aff = pmap.affine.detach().to(device=dev, dtype=torch.float64)
    use_local = method == "local" and isinstance(basis, BSplineBasis)
    method_used = ("local" if use_local else ("paper" if method == "paper" else
                   f"paper (fallback: no local bound for basis {basis.name!r})")) + " (adaptive)"
    xm, ym = dom.extent
    cells = bspline_cell_lipschitz(basis, coeffs) if use_local else None
    if isinstance(basis, BSplineBasis):
        Ky, Kx = basis.grid[1] - 3, basis.grid[0] - 3
        xe = [xm * p / Kx for p in range(Kx + 1)]
        ye = [ym * q / Ky for q in range(Ky + 1)]
    else:
        xe = [xm * p / bx for p in range(bx + 1)]
        ye = [ym * q / by for q in range(by + 1)]
    pmod = paper_modulus(basis, coeffs)
    pending = [(i, j) for i in range(len(ye) - 1) for j in range(len(xe) - 1)]
    final: Dict[Tuple[int, int], Tuple[Dict[str, Any], _Grid, int]] = {}
    for level in range(int(max_level) + 1):
        nxt = []
        for (i, j) in pending:
            x0, x1, y0, y1 = xe[j], xe[j + 1], ye[i], ye[i + 1]
            step = max(x1 - x0, y1 - y0) / ((int(points_per_block) - 1) * 2 ** level)
            nx = max(2, int(math.ceil((x1 - x0) / step - 1e-9)) + 1)
            ny = max(2, int(math.ceil((y1 - y0) / step - 1e-9)) + 1)
            xs = torch.linspace(x0, x1, nx, dtype=torch.float64, device=dev)
            ys = torch.linspace(y0, y1, ny, dtype=torch.float64, device=dev)
            dxb, dyb = (x1 - x0) / (nx - 1), (y1 - y0) / (ny - 1)
            grid = _Grid(xs, ys, 0.5 * math.hypot(dxb, dyb), (dxb, dyb), None, nx * ny)
            field = _LocalField(cells, grid) if use_local else None
            raw = _scan(basis, coeffs, aff, grid, kind, field)
            L_blk = None
            if field is not None:
                L_blk = (field._w2.reshape(1, -1).amax(dim=1) / (2.0 * grid.h)).cpu()
            r = _bounds(0, raw, grid, kind, dv, pmod, L_blk)
            final[(i, j)] = (r, grid, level)
            if (r["k_max"] is None or r["k_max"] > Km) and r["s2min"] > 0 and level < int(max_level):
                nxt.append((i, j))
        pending = nxt
        if not pending:
            break
    rs = [v[0] for v in final.values()]
    grids = [v[1] for v in final.values()]
    levels: Dict[int, int] = {}
    for v in final.values():
        levels[v[2]] = levels.get(v[2], 0) + 1
    npts = sum(g.npoints for g in grids)
    stats = {"s2min": min(r["s2min"] for r in rs), "nonpos": sum(r["nonpos"] for r in rs), "npoints": npts}
    locally = all(r["locally"] for r in rs)
    ks = [r["k_max"] for r in rs]
    k = max(ks) if all(v is not None for v in ks) else None
    kps = [r["k_max_paper"] for r in rs]
    kp = max(kps) if all(v is not None for v in kps) else None
    failing = [r for r in rs if r["k_max"] is None]
    reason = None
    if k is None:
        worst = failing[0]["reason"]
        reason = f"{len(failing)} of {len(rs)} blocks not certified at level {max_level} (e.g. {worst})"
    notes = [f"adaptive: blocks per level {dict(sorted(levels.items()))}, target K_max = {Km:.6g}"]
    if k is not None and k > Km:
        notes.append(f"target K_max not reached within max_level = {max_level}")
    sigma_lower = min(r["sigma_lower"] for r in rs)
    bnd, glob, why = None, None, "boundary proof skipped (boundary=False)"
    if boundary:
        if use_local:
            omega_J = Modulus.linear(math.hypot(float(cells.Lu.max()), float(cells.Lv.max())), math.inf,
                                     "local |J| modulus")
        else:
            omega_J = _gradient_jacobian_modulus(basis, coeffs)[0]
        bnd, glob, why = _global_injectivity(basis, dom, coeffs[0], aff[0], stats, locally, sigma_lower, omega_J)
    D_max = max(r["D_max"] for r in rs)
    hmax = max(g.h for g in grids)
    return Certificate(
        kind=kind, K=Km, delta=dv, method=method_used, k_max=k, k_max_paper=kp, max_distortion_on_points=D_max,
        min_sigma_on_points=min(r["sigma_min"] for r in rs), max_Sigma_on_points=max(r["Sigma_max"] for r in rs),
        min_det_on_points=min(r["det_min"] for r in rs), sigma_lower=sigma_lower,
        Sigma_upper=max(r["Sigma_upper"] for r in rs), fill_distance=hmax,
        omega_h=max(r["omega_h"] for r in rs), omega_h_paper=pmod[0](hmax), points_within_K=bool(D_max <= Km),
        locally_injective=locally, boundary_injective=bnd, globally_injective=glob, reason=reason,
        injectivity_reason=why, points_evaluated=npts, grid_shape=(len(ye) - 1, len(xe) - 1),
        seconds=time.perf_counter() - t0, batch_index=0, batch_size=1, notes=tuple(notes))
