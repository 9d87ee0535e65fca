"""Certifying one large map tile by tile (:func:`certify_tiled`), in-process, on a local process
pool or on a Dask cluster.

Why it distributes: :func:`torchppm.certificate.certify` proves its bounds from reductions over
the collocation grid (maxima of ``Sigma_z + h L_z``, minima of ``sigma_z - h L_z``, the count of
points with ``det J <= 0`` ...; :class:`~torchppm.certificate.scan.ScanStats`), and the local
constant ``L_z`` of a point depends only on the knot cells around it. The grid's points are
split into tiles; each tile is scanned with a one-point halo on the sides it shares with a
neighbour (so every owned point sees all of its grid cells, exactly as in the whole grid) and
only its owned points enter the reductions. The max / min / sum of the tiles' reductions are
then the whole grid's, and the certificate -- same grid plan, same second pass, same bounds,
same boundary proof for global injectivity -- is the one :func:`certify` gives: the map is
certified iff every tile is, and ``k_max`` is the maximum of the tiles' bounds.

>>> import torch
>>> from torchppm import BSplineBasis, Domain, PlanarMap, certify
>>> b = BSplineBasis(Domain.from_shape(32, 32), 6)
>>> m = PlanarMap(b, 0.002 * torch.randn(b.n, 2, generator=torch.Generator().manual_seed(0)))
>>> c = certify_tiled(m, 2.0, tiles=(2, 3), h=0.01)
>>> c.k_max == certify(m, K=2.0, h=0.01).k_max, c.globally_injective
(True, True)
"""
from __future__ import annotations

import concurrent.futures as cf
import dataclasses
from typing import Any, Callable, List, Optional, Sequence, Tuple, Union

import torch

from .._checks import check_int
from ..certificate.certifier import Certificate, _certify, scan_chunk
from ..certificate.grid import ScanGrid
from ..certificate.scan import ScanStats
from ..mapping import PlanarMap
from . import backends

__all__ = ["certify_tiled", "tile_grids", "merge_stats"]

_MAX = ("S2max", "confmax", "up2max", "confloc")
_MIN = ("s2min", "sig2min", "det4min", "lo2min")


def merge_stats(parts: Sequence[ScanStats]) -> ScanStats:
    """The reductions of the union of disjoint point sets: max of the maxima, min of the
    minima, sum of the ``det J <= 0`` counts.

    >>> z = ScanStats.empty(1, torch.device("cpu"))
    >>> float(merge_stats([z, dataclasses.replace(z, S2max=torch.ones(1, dtype=torch.float64))]).S2max[0])
    1.0
    """
    out = {}
    for f in dataclasses.fields(ScanStats):
        ts = [getattr(p, f.name) for p in parts]
        if f.name in _MAX:
            out[f.name] = torch.stack(ts).amax(0)
        elif f.name in _MIN:
            out[f.name] = torch.stack(ts).amin(0)
        else:  # nonpos
            out[f.name] = torch.stack(ts).sum(0)
    return ScanStats(**out)


def _splits(n: int, parts: int) -> List[Tuple[int, int]]:
    parts = max(1, min(parts, n))
    cuts = [round(k * n / parts) for k in range(parts + 1)]
    return [(a, b) for a, b in zip(cuts[:-1], cuts[1:]) if b > a]


def tile_grids(grid: ScanGrid, tiles: Tuple[int, int]) -> List[ScanGrid]:
    """Split ``grid`` into ``tiles = (rows, columns)`` tiles of owned points; each tile grid
    carries a one-point halo towards its neighbours and a ``keep`` mask of its owned points
    (intersected with the grid's own ``keep``). Tiles without points are left out.

    >>> from torchppm import Domain
    >>> from torchppm.certificate.grid import build_grid
    >>> g = build_grid(Domain.from_shape(9, 9), 0.25, torch.device("cpu"))  # 5 x 5 points
    >>> [(t.shape, t.npoints) for t in tile_grids(g, (1, 2))]
    [((5, 3), 10), ((5, 4), 15)]
    """
    ny, nx = grid.shape
    out = []
    for r0, r1 in _splits(ny, int(tiles[0])):
        for c0, c1 in _splits(nx, int(tiles[1])):
            a, b = max(0, r0 - 1), min(ny, r1 + 1)
            c, d = max(0, c0 - 1), min(nx, c1 + 1)
            keep = torch.zeros((b - a, d - c), dtype=torch.bool, device=grid.xs.device)
            keep[r0 - a:r1 - a, c0 - c:c1 - c] = True
            if grid.keep is not None:
                keep &= grid.keep[a:b, c:d]
            n = int(keep.sum())
            if n:
                out.append(ScanGrid(grid.xs[c:d], grid.ys[a:b], grid.h, grid.spacing, keep, n))
    return out


class _TiledScan:
    """A grid scanner for :func:`~torchppm.certificate.certifier._certify`: the tiles of each
    grid are scanned by ``mapper(fn, args) -> results`` and their reductions merged."""

    def __init__(self, tiles: Tuple[int, int], mapper: Callable[[Callable, List[tuple]], List[Any]]) -> None:
        self.tiles = tiles
        self.mapper = mapper
        self.tiles_scanned = 0

    def __call__(self, basis, coeffs, aff, grid, kind, cells):
        parts = tile_grids(grid, self.tiles)
        self.tiles_scanned += len(parts)
        res = self.mapper(scan_chunk, [(basis, coeffs, aff, t, kind, cells) for t in parts])
        for r in res:
            if isinstance(r, BaseException):
                raise RuntimeError(f"certify_tiled: a tile scan failed: {r}") from r
        lm = [r[1] for r in res]
        return merge_stats([r[0] for r in res]), (None if lm[0] is None else torch.stack(lm).amax(0))


def _check_tiles(tiles: Any) -> Tuple[int, int]:
    if isinstance(tiles, int) and not isinstance(tiles, bool):
        tiles = (tiles, tiles)
    try:
        ty, tx = tiles
    except (TypeError, ValueError):
        raise TypeError(f"tiles: expected an int or (rows, columns), got {tiles!r}") from None
    return check_int(ty, "tiles", lo=1), check_int(tx, "tiles", lo=1)


def certify_tiled(pmap: PlanarMap, K: float = 3.0, tiles: Union[int, Tuple[int, int]] = (2, 2),
                  client: Any = None, workers: int = 1, kind: str = "iso", delta: Optional[float] = None,
                  h: Optional[float] = None, method: str = "local", max_points: Optional[int] = None,
                  boundary: bool = True) -> Union[Certificate, List[Certificate]]:
    """:func:`torchppm.certificate.certify` with the collocation grid scanned tile by tile.

    Args:
        pmap: the map (on the CPU for a pool or a cluster; ``B > 1`` maps as in ``certify``).
        K, kind, delta, h, method, max_points, boundary: as :func:`~torchppm.certificate.certify`
            (the same grid plan and second pass).
        tiles: ``(rows, columns)`` of tiles (an int: square), split over the grid's points.
        client: a ``dask.distributed.Client``: scan the tiles on its cluster.
        workers: without a client, local processes for the tiles (``1``: in this process).
    Returns:
        the :class:`~torchppm.certificate.Certificate` (a list for ``B > 1``) -- the same verdict,
        ``k_max`` and injectivity as ``certify`` (the tiles' reductions are merged exactly; see
        the module docstring); ``notes`` says how many tiles were scanned.
    (See the module example.)
    """
    if not isinstance(pmap, PlanarMap):
        raise TypeError(f"pmap: expected a torchppm PlanarMap, got {type(pmap).__name__}")
    tl = _check_tiles(tiles)
    workers = check_int(workers, "workers", lo=1)
    ex = None
    if client is not None:
        def mapper(fn, args):
            return [r for _, r in sorted(backends.run_dask(fn, args, client, key_prefix="torchppm-tile"),
                                         key=lambda t: t[0])]
    elif workers > 1:
        ex = cf.ProcessPoolExecutor(max_workers=workers, mp_context=backends.pool_context("auto"),
                                    initializer=backends._init_worker)

        def mapper(fn, args):
            return list(ex.map(fn, *zip(*args)))
    else:
        def mapper(fn, args):
            return [fn(*a) for a in args]
    scanner = _TiledScan(tl, mapper)
    try:
        certs = _certify(pmap, None, K, kind, delta, h, method, max_points, "cpu", boundary, scanner)
    finally:
        if ex is not None:
            ex.shutdown(wait=True, cancel_futures=True)
    note = f"tiled: {tl[0]} x {tl[1]} tiles, {scanner.tiles_scanned} tile scans"
    if isinstance(certs, list):
        return [dataclasses.replace(c, notes=c.notes + (note,)) for c in certs]
    return dataclasses.replace(certs, notes=certs.notes + (note,))
