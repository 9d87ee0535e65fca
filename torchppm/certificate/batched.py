"""Batched certification: :func:`certify_batch` certifies ``B`` maps of one basis in vectorised
passes and returns exactly what :func:`~torchppm.certificate.certify` returns for each map alone.

:func:`certify` of a batched :class:`~torchppm.PlanarMap` scans one grid for all maps (the finest
any needs); :func:`certify_batch` plans each map's own grid (strategy 2, eq. 14/15, per map),
scans the maps that plan the same grid together (shared grid and basis tables, one matrix
product per tile for all of them), does the second pass per map where :func:`certify` would,
and evaluates the boundary curves of the injectivity proof in one call per sample plan.

>>> import torch
>>> from torchppm import BSplineBasis, Domain, PlanarMap
>>> b = BSplineBasis(Domain.from_shape(32, 32), 6)
>>> g = torch.Generator().manual_seed(0)
>>> maps = [PlanarMap(b, 0.002 * torch.randn(b.n, 2, generator=g)) for _ in range(3)]
>>> certs = certify_batch(maps, K=2.0)
>>> [c.certified for c in certs], certs[1].k_max == certify(maps[1], K=2.0).k_max
([True, True, True], True)
"""
from __future__ import annotations

import dataclasses
import logging
import math
import time
from typing import Any, Dict, List, Optional, Sequence, Tuple, Union

import torch

from ..bases.base import Basis
from ..domain import Domain
from ..mapping import PlanarMap
from .bounds import BlockBounds, block_bounds
from .._threads import choose_threads, torch_threads
from .._checks import check_bool, check_K
from .certifier import (Certificate, _Args, _certificate, _checked_args, _first_step, _injectivity, _plan_method,
                        _refined_step, _scan_maps, _step_for_h, scan_chunk)
from .certifier import certify  # noqa: F401  (the module docstring's example)
from .local_bound import CellLipschitz
from .bands import BAND_POINTS, tight_bands
from .grid import grid_counts
from .scan import ScanStats
from .refine import REFINE_MAX_POINTS, refine_note, tight_aim, tight_fill_distance

__all__ = ["certify_batch"]

log = logging.getLogger(__name__)


def _same_basis(b: Basis, basis: Basis) -> bool:
    """The same basis object, or one with the same description, domain and state tensors."""
    if b is basis:
        return True
    if type(b) is not type(basis) or b.describe() != basis.describe():
        return False
    if b.domain.describe() != basis.domain.describe() or b.domain.mask is not None or basis.domain.mask is not None:
        return False
    s1, s2 = b.state(), basis.state()
    if s1 is None or s2 is None:
        return s1 is None and s2 is None
    return isinstance(s1, torch.Tensor) and isinstance(s2, torch.Tensor) and s1.shape == s2.shape \
        and bool(torch.equal(s1.cpu(), s2.cpu()))


def _stack_maps(maps: Union[PlanarMap, Sequence[PlanarMap]]) -> PlanarMap:
    """One batched :class:`PlanarMap` from a batched map or a non-empty sequence of maps that share
    one basis (the same object, or bases with the same description on a rectangle)."""
    if isinstance(maps, PlanarMap):
        return maps
    if isinstance(maps, (str, bytes)) or not isinstance(maps, Sequence):
        raise TypeError(f"maps: expected a PlanarMap or a sequence of PlanarMaps, got {type(maps).__name__}")
    if len(maps) == 0:
        raise ValueError("maps: empty sequence")
    for i, m in enumerate(maps):
        if not isinstance(m, PlanarMap):
            raise TypeError(f"maps[{i}]: expected a torchppm PlanarMap, got {type(m).__name__}")
    basis = maps[0].basis
    for i, m in enumerate(maps[1:], 1):
        if not _same_basis(m.basis, basis):
            raise ValueError(f"maps[{i}]: its basis differs from maps[0]'s (a batch shares one basis)")
    dev, dt = maps[0].coeffs.device, torch.float64
    coeffs = torch.cat([m.coeffs.detach().to(device=dev, dtype=dt) for m in maps], 0)
    aff = torch.cat([m.affine.detach().to(device=dev, dtype=dt) for m in maps], 0)
    return PlanarMap(basis, coeffs, aff, batch_size=coeffs.shape[0], dtype=dt, device=dev)


def _cells_of(cells: Optional[CellLipschitz], idx: torch.Tensor) -> Optional[CellLipschitz]:
    """The knot-cell bounds of the maps ``idx`` (or ``None``)."""
    if cells is None:
        return None
    return dataclasses.replace(cells, Lu=cells.Lu.index_select(0, idx.to(cells.Lu.device)),
                               Lv=cells.Lv.index_select(0, idx.to(cells.Lv.device)))


def certify_batch(maps: Union[PlanarMap, Sequence[PlanarMap]], domain: Optional[Domain] = None,
                  K: float = 3.0, kind: str = "iso", delta: Optional[float] = None, h: Optional[float] = None,
                  method: str = "local", max_points: Optional[int] = None,
                  device: Optional[Union[str, torch.device]] = None, boundary: bool = True,
                  threads: Optional[int] = None, tight: bool = False,
                  target: Optional[float] = None) -> List[Certificate]:
    """:func:`~torchppm.certificate.certify` of each map, computed together.

    Args:
        maps: a :class:`PlanarMap` with batch size ``B`` or a sequence of ``B`` maps sharing one
            basis (each of batch size 1 or more; the items are taken in order).
        domain, K, kind, delta, h, method, max_points, device, boundary: as for :func:`certify`.
        threads: torch intra-op threads for the call (default: the policy of
            :func:`torchppm._threads.choose_threads` for ``B`` images of the domain's size: one
            thread for small batches or on a busy machine; the caller's setting is restored).
        tight: a further pass, as :func:`~torchppm.certificate.certify_tight` makes it, for
            every map whose bound exceeds ``target`` (default ``K``) while its points are within
            it (maps of the same finer grid scanned together; at most
            :data:`~torchppm.certificate.refine.REFINE_MAX_POINTS` or ``max_points`` points).
    Returns:
        ``B`` certificates; certificate ``b`` equals ``certify`` of map ``b`` alone (``certify_tight``
        with ``tight``; same grid, verdicts and bounds up to float64 rounding of the batched
        products), except ``seconds`` (the time of the whole call) and ``batch_index`` /
        ``batch_size`` (position in the batch).

    >>> import torch
    >>> from torchppm import BSplineBasis, Domain, PlanarMap
    >>> b = BSplineBasis(Domain.from_shape(16, 16), 6)
    >>> m = PlanarMap(b, torch.zeros(2, b.n, 2), batch_size=2)
    >>> [(c.batch_index, round(c.k_max, 9)) for c in certify_batch(m, h=0.05)]
    [(0, 1.0), (1, 1.0)]
    """
    t0 = time.perf_counter()
    pmap = _stack_maps(maps)
    a = _checked_args(pmap, domain, K, kind, delta, h, method, max_points, device, boundary)
    T = None
    if check_bool(tight, "tight"):
        T = a.K if target is None else check_K(target, "target")
    elif target is not None:
        raise ValueError("target: only with tight=True")
    B = a.coeffs.shape[0]
    H, W = a.dom.shape
    with torch_threads(choose_threads(B * H * W, threads)):
        certs = _certify_each(a, B, method, boundary, T)
    secs = time.perf_counter() - t0
    log.debug("certify_batch: %d map(s), %d grid(s), %.3f s", B, len({c.grid_shape for c in certs}), secs)
    return [dataclasses.replace(c, seconds=secs) for c in certs]


def _certify_each(a: _Args, B: int, method: str, boundary: bool, target: Optional[float]) -> List[Certificate]:
    """The certificates of :func:`certify_batch` (``seconds`` left at 0; ``target``: the bound of
    the ``tight`` pass, ``None`` without it)."""
    plan = _plan_method(a.basis, a.coeffs, method)
    mods = plan.planning
    results: List[Optional[BlockBounds]] = [None] * B
    grids: List[Any] = [None] * B
    notes: List[List[str]] = [[] for _ in range(B)]
    capped: List[bool] = [False] * B
    # the tight pass of the isometric local bound on a rectangle refines strips of rows
    # (:func:`~torchppm.certificate.bands.tight_bands`): per map its grid's statistics and rows
    banded = target is not None and a.h is None and plan.cells is not None and a.kind == "iso" and a.dom.mask is None
    firsts: Dict[int, Tuple[ScanStats, torch.Tensor, torch.Tensor, torch.Tensor]] = {}

    def scanned(steps: Dict[int, float], rows: bool = False) -> Dict[int, Tuple[BlockBounds, Any]]:
        """Scan map ``b`` on the grid of spacing ``steps[b]``, maps of equal spacing together:
        ``{b: (bounds, grid)}`` (``rows``: the statistics and per-row extremes into ``firsts``)."""
        groups: Dict[float, List[int]] = {}
        for b, st in steps.items():
            groups.setdefault(st, []).append(b)
        out: Dict[int, Tuple[BlockBounds, Any]] = {}
        for st, members in groups.items():
            idx = torch.tensor(members, device=a.dev)
            grid, raw, lf, per_row = _scan_maps(a.basis, a.dom, a.coeffs.index_select(0, idx),
                                                a.aff.index_select(0, idx), st, a.kind, _cells_of(plan.cells, idx),
                                                a.dev, scan_chunk, rows=rows)
            pm = None if plan.paper is None else [plan.paper[b] for b in members]
            for k, b in enumerate(members):
                out[b] = (block_bounds(raw, k, grid, a.kind, a.delta, pm, lf), grid)
                if per_row is not None and lf is not None:
                    one = ScanStats(**{f.name: getattr(raw, f.name)[k:k + 1] for f in dataclasses.fields(raw)})
                    firsts[b] = (one, per_row[0][k].cpu(), per_row[1][k].cpu(), lf[k:k + 1])
        return out

    def run(steps: Dict[int, Tuple[float, bool]]) -> None:
        for b, (r, grid) in scanned({b: st for b, (st, _) in steps.items()}, rows=banded).items():
            results[b], grids[b], capped[b] = r, grid, steps[b][1]

    first = {b: _first_step(a.dom, None if mods is None else [mods[b]], a.K, a.kind, a.delta, a.h, a.cap)
             for b in range(B)}
    run(first)
    if a.h is None and mods is not None:
        second = {}
        for b in range(B):
            if results[b].k_max is None:
                refined = _refined_step(a.dom, [mods[b]], [results[b]], first[b][0], first[b][1], a.cap)
                if refined is not None:
                    notes[b].append(f"second pass: grid refined from h={grids[b].h:.3g} using the measured "
                                    "sigma_min")
                    second[b] = refined
        if second:
            run(second)
    if target is not None and a.h is None:
        _tighten(a, target, results, grids, notes, capped, scanned, plan, firsts)
    inj = _injectivity(plan, a.dom, a.coeffs, a.aff, results, boundary)
    certs = []
    for b in range(B):
        nb = notes[b] + ([f"grid capped at max_points = {a.cap}"] if capped[b] else [])
        certs.append(_certificate(results[b], kind=a.kind, K=a.K, delta=a.delta, method=plan.label,
                                  fill_distance=grids[b].h, boundary_injective=inj[b][0],
                                  globally_injective=inj[b][1], injectivity_reason=inj[b][2],
                                  points_evaluated=grids[b].npoints, grid_shape=grids[b].shape, seconds=0.0,
                                  batch_index=b, batch_size=B, notes=tuple(nb)))
    return certs


def _tighten(a: _Args, target: float, results: List[Any], grids: List[Any], notes: List[List[str]],
             capped: List[bool], scanned: Any, plan: Any, firsts: Dict[int, Any]) -> None:
    """The ``tight`` pass of :func:`certify_batch` (:func:`~torchppm.certificate.refine.tight_fill_distance`):
    the bounds, grid, notes and capped flag of each map whose finer grid gives a smaller bound are
    replaced in place (the notes then say what :func:`~torchppm.certificate.certify_tight`'s do).
    Maps with their grid's per-row statistics (``firsts``: the isometric local bound on a
    rectangle) whose finer grid has at least :data:`~torchppm.certificate.bands.BAND_POINTS`
    points refine only the parts above the aim (:func:`~torchppm.certificate.bands.tight_bands`);
    the others scan the whole finer grid."""
    cap = min(REFINE_MAX_POINTS, a.cap)
    hs = {b: tight_fill_distance(r.D_max, r.k_max, g.h, g.npoints, target, cap)
          for b, (r, g) in enumerate(zip(results, grids))}
    # the strips pay on large finer grids; small ones are scanned whole, maps of one spacing together
    banded = {b for b, h in hs.items()
              if h is not None and b in firsts and math.prod(grid_counts(a.dom, _step_for_h(a.dom, h))) >= BAND_POINTS}
    finer = scanned({b: _step_for_h(a.dom, h) for b, h in hs.items() if h is not None and b not in banded})
    fractions: Dict[int, Tuple[float, float]] = {}
    for b, h in hs.items():
        if b not in banded:
            continue
        idx = torch.tensor([b], device=a.dev)
        st, points, frac, lmax, h_fine = tight_bands(a.basis, a.coeffs[b:b + 1], a.aff[b:b + 1], grids[b],
                                                     _step_for_h(a.dom, h), _cells_of(plan.cells, idx),
                                                     tight_aim(results[b].D_max, target), first=firsts[b])
        grid = dataclasses.replace(grids[b], npoints=points)
        fractions[b] = (frac, h_fine)
        pm = None if plan.paper is None else [plan.paper[b]]
        finer[b] = (block_bounds(st, 0, grid, a.kind, a.delta, pm, lmax), grid)
    for b, (r, grid) in finer.items():
        old = results[b]
        if r.k_max is None or (old.k_max is not None and r.k_max >= old.k_max):
            continue
        frac, h_fine = fractions.get(b, (None, grid.h))
        notes[b] = [refine_note(old.k_max, target, grids[b].h, h_fine, frac)]
        results[b], grids[b], capped[b] = r, grid, False
