"""The level schedule of registration: image pyramid and control-grid refinement, coarse to fine.

Every level keeps the model frame of the full-resolution image: a level of shape ``(h, w)``
samples the image on the ``align_corners=True`` lattice of ``(h, w)`` pixels (corner pixel
centres at the same model points as the original's), so a map is the same function of model
coordinates on every level and only the coefficients move between levels (exactly, by knot
insertion, for B-splines whose grid refines).

``kornia.geometry.transform.build_pyramid`` does not serve here: it halves the size with
``floor(H / 2)`` after a fixed 5x5 binomial blur, so its lattices (e.g. 256 -> 128 -> 64
pixels) do not put the corner pixel centres of a level on those of the original, whereas this
schedule uses ``round((H - 1) / f) + 1`` pixels (256 -> 129 -> 65) and a Gaussian blur of
``sigma = f / 2`` per level factor ``f``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import List, Optional, Tuple

import torch
import torch.nn.functional as F

from .._checks import check_int, check_nonneg
from ..bases import Basis, BSplineBasis, make_basis
from ..domain import Domain

__all__ = ["FAST_SIGMA", "LevelSpec", "MAX_COLLOCATION", "MIN_COLLOCATION", "POINTS_PER_SPAN", "PIXELS_PER_SPAN",
           "check_grid_fits", "control_grids", "finest_collocation", "finest_grid_factor", "level_collocation",
           "level_landmark_weight", "level_schedule", "pyramid_level", "transfer"]

#: a B-spline pyramid registers its finest control grid on the largest power-of-two reduction of
#: the image that keeps at least this many pixels per knot span on the longer side (at 256^2
#: with grid 19: the full image, as the coarser grids' levels halve it), and then on the full
#: image with the same grid: the grids' levels see the image content a pyramid of the same image
#: at 256 pixels on its longer side sees, at every input size. Before, the levels halved the
#: full image whatever its size, so a 1024^2 image started on a 257^2 level with grid 7 (64
#: pixels per span) and Adam's steps (half a level pixel) covered a quarter of the model
#: distance they cover at 256^2 (bundled ``swirl`` resampled, wall s, EPE in 256^2 pixels:
#: 512^2 4.19 s / 0.28 px -> 1.56 s / 0.105; 1024^2 11.9 s / 2.48 px -> 2.27 s / 0.108; the other
#: bundled pairs: the same EPE to 0.004 px (256^2 units), time within -17 % .. +18 %). The
#: longer side decides: with the shorter, ``swirl``'s 128-column crop resampled to 512 x 255 /
#: 1024 x 510 kept the old schedule's coarse levels and failed (1.61 / 1.47 px against 0.139 at
#: 256 x 128; 0.156 / 0.163 px with the longer side)
PIXELS_PER_SPAN = 16
#: the fewest collocation points per side of a coarser B-spline level (:func:`level_collocation`)
MIN_COLLOCATION = 16


#: the default collocation of a registration's finest level: this many points per knot span of
#: the longer side, between :data:`MIN_COLLOCATION` and :data:`MAX_COLLOCATION` per side
POINTS_PER_SPAN = 4
MAX_COLLOCATION = 64


def finest_collocation(collocation: Optional[int], basis: Basis) -> int:
    """Collocation points per side of the finest level: ``collocation`` when given, else (the
    default) :data:`POINTS_PER_SPAN` per knot span of a B-spline basis' longer side, clamped to
    ``[MIN_COLLOCATION, MAX_COLLOCATION]``, and :data:`MAX_COLLOCATION` for other bases.

    The default grid 19 (16 spans) keeps the 64 x 64 points it always had. A coarse single-level
    grid took 64 x 64 too, 16 points per span: a 7 x 7 grid on a 36 x 44 pair pressed on K = 1.2
    by a shear made thousands of them active against 49 coefficients per component, and each
    cone program ran ADMM to its cap and then Clarabel (8.2 s; 16 x 16 points: 1.2 s, the same
    certified bound 1.233).

    >>> from torchppm.domain import Domain
    >>> dom = Domain.from_shape(64, 64)
    >>> [finest_collocation(None, BSplineBasis(dom, (g, g))) for g in (5, 7, 11, 19, 27)]
    [16, 16, 32, 64, 64]
    >>> finest_collocation(40, BSplineBasis(dom, (7, 7)))
    40
    """
    if collocation is not None:
        return check_int(collocation, "collocation", lo=2)
    if not isinstance(basis, BSplineBasis):
        return MAX_COLLOCATION
    return min(MAX_COLLOCATION, max(MIN_COLLOCATION, POINTS_PER_SPAN * (max(basis.grid) - 3)))


@dataclass(frozen=True)
class LevelSpec:
    """One pyramid level: image ``shape``, the basis used there, the blur ``sigma`` (pixels of the
    full image) and the downsampling ``factor`` ``f`` (the level has about ``1/f`` the resolution).

    >>> from torchppm.domain import Domain
    >>> s = level_schedule(Domain.from_shape(64, 64), "bspline", grid=11, levels=2)
    >>> [(l.shape, l.basis.grid, l.sigma, l.factor) for l in s]
    [((33, 33), (7, 7), 1.0, 2), ((64, 64), (11, 11), 0.0, 1)]
    """

    shape: Tuple[int, int]
    basis: Basis
    sigma: float
    factor: int = 1


def check_grid_fits(grid: int, height: int, width: int, name: str = "grid") -> int:
    """``grid`` control points per axis for an image of ``height x width`` pixels: an integer
    ``>= 2`` and at most half the pixels of the shorter axis (a finer grid has more unknowns
    than the image can determine, and its cone programs grow as ``grid^4``).

    >>> check_grid_fits(19, 64, 64)
    19
    >>> try:
    ...     check_grid_fits(40, 64, 64)
    ... except ValueError as e:
    ...     print(str(e).replace("; ", ";\\n"))
    grid: 40 control points per axis need at least 80 pixels per side;
    the 64x64 image is smaller than that (at most 32 points)
    """
    g = check_int(grid, name, lo=2)
    most = min(int(height), int(width)) // 2
    if g > most:
        raise ValueError(f"{name}: {g} control points per axis need at least {2 * g} pixels per side; the "
                         f"{int(height)}x{int(width)} image is smaller than that (at most {most} points)")
    return g


def control_grids(grid: int, levels: int, basis: str) -> List[int]:
    """Control points per axis for each level, coarse to fine; B-spline grids halve their knot
    spacing exactly where possible (``g -> (g + 3) / 2`` while that keeps at least 5 points).

    >>> control_grids(19, 3, "bspline"), control_grids(10, 2, "gaussian")
    ([7, 11, 19], [10, 10])
    """
    gs = [check_int(grid, "grid", lo=4)]
    for _ in range(check_int(levels, "levels", lo=1) - 1):
        g = gs[0]
        if basis == "bspline" and (g + 3) % 2 == 0 and (g + 3) // 2 >= 5:
            gs.insert(0, (g + 3) // 2)
        else:
            gs.insert(0, g)
    return gs


def finest_grid_factor(height: int, width: int, grid: int, basis: str = "bspline") -> int:
    """The reduction factor ``f`` (a power of two) of the level of the finest control grid: the
    largest that keeps :data:`PIXELS_PER_SPAN` pixels per knot span (``grid - 3`` spans) on the
    longer side, to 1 %; 1 for other bases than ``"bspline"``.

    >>> [finest_grid_factor(n, n, 19) for n in (256, 384, 512, 1024, 2048)]
    [1, 1, 2, 4, 8]
    """
    if basis != "bspline":
        return 1
    side, spans, f = max(int(height), int(width)) - 1, int(grid) - 3, 1
    while side / (2 * f) >= 0.99 * PIXELS_PER_SPAN * spans:
        f *= 2
    return f


def level_collocation(collocation: int, basis: Basis, finest: Basis) -> int:
    """Collocation points per side of a level with ``basis`` when the finest level (``finest``)
    has ``collocation``: as many per knot span as there (B-splines; the spans of the longer
    side), at least :data:`MIN_COLLOCATION`, at most ``collocation``; other bases keep it.

    A coarse grid's map varies on the scale of its spans, so the bound is checked and enforced as
    densely per span as on the finest level. The same points on every level over-constrained
    the coarse ones: 64 x 64 points for a 7 x 7 grid (4 spans) is 16 per span, and on a pair
    whose map presses on the bound everywhere (unrelated images, or a misaligned pair without
    an affine start) up to 3000 of them became active against 49 coefficients per component,
    a cone program ADMM crawled on (minutes per registration). Bundled pairs (two threads, idle
    machine, medians of three in one process): ``swirl`` 1.17 -> 1.01 s (EPE 0.0988 -> 0.0973 px,
    the middle level 150 -> 136 steps), at K=2 5.05 -> 4.79 s, at K=2.5 1.22 -> 0.94 s; the others
    the same steps and EPE, time within noise (``affine`` on one thread on a loaded machine: 0.90
    -> 0.53 s, its coarse level's five projections).

    >>> from torchppm.domain import Domain
    >>> s = level_schedule(Domain.from_shape(256, 256), "bspline", grid=19, levels=3)
    >>> [level_collocation(64, l.basis, s[-1].basis) for l in s]
    [16, 32, 64]
    """
    collocation = check_int(collocation, "collocation", lo=2)
    if not (isinstance(basis, BSplineBasis) and isinstance(finest, BSplineBasis)):
        return collocation
    spans, fine = max(basis.grid) - 3, max(finest.grid) - 3
    if spans >= fine:
        return collocation
    return min(collocation, max(MIN_COLLOCATION, int(round(collocation * spans / fine))))


def level_landmark_weight(weight: float, basis: Basis, finest: Basis) -> float:
    """The soft-landmark weight of a level with ``basis`` when the finest level (``finest``) has
    ``weight``: scaled by the square of the ratio of their knot spans (B-splines; the longer
    side), so a coarse grid, which can meet landmarks of a motion finer than its spans only by
    distorting the map around them, is pulled less; other bases keep it.

    Measured on the bundled ``swirl`` with six exact landmarks (ground-truth positions), EPE px
    (no landmarks: 0.099): weight 10 / 100 / 1000 gave 0.097 / 1.09 / 1.09 with one weight on every
    level (at 100 the coarsest level ended at 8.8 px, worse than the identity's 6.0), 0.096 /
    0.096 / 0.33 with this scaling (the ratio itself instead of its square: 0.096 / 0.35 / 1.42).

    >>> from torchppm.domain import Domain
    >>> s = level_schedule(Domain.from_shape(256, 256), "bspline", grid=19, levels=3)
    >>> [level_landmark_weight(100.0, l.basis, s[-1].basis) for l in s]
    [6.25, 25.0, 100.0]
    """
    if not (isinstance(basis, BSplineBasis) and isinstance(finest, BSplineBasis)):
        return float(weight)
    spans, fine = max(basis.grid) - 3, max(finest.grid) - 3
    return float(weight) * min(1.0, spans / fine) ** 2


def level_schedule(domain: Domain, basis: str, grid: int, levels: int) -> List[LevelSpec]:
    """The levels of a registration of images of ``domain``, coarse to fine.

    Control grid ``l`` of the ``L`` of :func:`control_grids` is registered at factor
    ``f = F 2^(L - 1 - l)``, shape ``round((H - 1) / f) + 1`` (at least 8) per side and blur
    ``sigma = f / 2`` (none at full resolution), ``F`` the :func:`finest_grid_factor` of a
    B-spline pyramid (``L > 1``; else 1); when ``F > 1`` a last level registers the finest grid
    on the full image. Levels with the same control grid share one basis
    (:func:`make_basis`), so their transfer is the identity.

    >>> from torchppm.domain import Domain
    >>> [l.shape for l in level_schedule(Domain.from_shape(256, 256), "bspline", grid=19, levels=3)]
    [(65, 65), (129, 129), (256, 256)]
    >>> [(l.shape, l.basis.grid[0]) for l in level_schedule(Domain.from_shape(512, 512), "bspline", 19, 3)]
    [((65, 65), 7), ((129, 129), 11), ((257, 257), 19), ((512, 512), 19)]
    """
    H, W = domain.shape
    gs = control_grids(grid, levels, basis)
    top = finest_grid_factor(H, W, gs[-1], basis) if len(gs) > 1 else 1
    factors = [top * 2 ** (len(gs) - 1 - li) for li in range(len(gs))]
    if top > 1:
        gs, factors = gs + [gs[-1]], factors + [1]
    out: List[LevelSpec] = []
    for li, (g, f) in enumerate(zip(gs, factors)):
        shape = (max(8, int(round((H - 1) / f)) + 1), max(8, int(round((W - 1) / f)) + 1))
        b = out[-1].basis if li and gs[li - 1] == g else make_basis(basis, domain, g)
        out.append(LevelSpec(shape, b, 0.5 * f if f > 1 else 0.0, f))
    return out


#: a pyramid blur of at least this ``sigma`` (pixels; level factors of 8 and more, images of
#: 512 pixels and more with the default grid) is a box average over ``k x k`` pixels (``k`` the
#: largest power of two ``<= sigma / 2``, variance ``(k^2 - 1) / 12``) followed by the rest of the
#: Gaussian (about two averaged pixels) on the ``k`` times smaller image: within 0.07-0.19 % (mean;
#: 2 % at the border) of the full-resolution Gaussian at factors 8-32, 5-25x faster; the blurs at
#: full resolution with kernels of up to ``6 sigma + 1`` taps took 5.2 s of a 4096^2 registration
FAST_SIGMA = 4.0


def pyramid_level(img: torch.Tensor, shape: Tuple[int, int], sigma: float) -> torch.Tensor:
    """Blur ``img: (B, C, H, W)`` by ``sigma`` (pixels, replicated border) and resample it on the
    ``align_corners=True`` lattice of ``shape`` (same model frame); ``(B, C, h, w)``. From
    :data:`FAST_SIGMA` on, the blur is a box average and a small Gaussian on the averaged image
    (:func:`_box_then_gauss`; the same variance).

    >>> img = torch.arange(16.0).reshape(1, 1, 4, 4)
    >>> pyramid_level(img, (3, 3), 0.0)[0, 0].tolist()
    [[0.0, 1.5, 3.0], [6.0, 7.5, 9.0], [12.0, 13.5, 15.0]]
    """
    if check_nonneg(sigma, "sigma") >= FAST_SIGMA:
        return _box_then_gauss(img, shape, sigma)
    if sigma > 0:
        img = _gauss(img, sigma)
    if tuple(img.shape[-2:]) == tuple(shape):
        return img
    return F.interpolate(img, size=shape, mode="bilinear", align_corners=True)


def _gauss(img: torch.Tensor, sigma: float) -> torch.Tensor:
    """Gaussian blur of ``img (B, C, H, W)`` by ``sigma`` pixels, replicated border: the
    normalised kernel of ``2 ceil(3 sigma) + 1`` taps ``exp(-x^2 / 2 sigma^2)`` in the image's
    dtype, along the rows, then the columns, as a sum of shifted slices of the padded image
    (one multiply-add a tap). The numbers of kornia's ``gaussian_blur2d`` (``border_type=
    "replicate"``; to the bit on 256^2 and 512^2 float32 images, within 2e-7 elsewhere, tested)
    without its import (0.15-0.17 s after torch) or its grouped convolution (256^2: 0.5-1.3 ms a
    blur against 0.2-0.45 ms, and 30-60 ms for each of the first calls of a process).

    >>> img = torch.zeros(1, 1, 9, 9); img[0, 0, 4, 4] = 1.0   # an impulse: the kernel, 7 x 7
    >>> out = _gauss(img, 1.0)
    >>> round(float(out.sum()), 6), bool(torch.equal(out[0, 0], out[0, 0].T)), float(out[0, 0, 0, 0])
    (1.0, True, 0.0)
    """
    k = 2 * int(math.ceil(3 * sigma)) + 1
    r = k // 2
    x = torch.arange(k, dtype=img.dtype, device=img.device) - float(r)
    g = torch.exp(-(x * x) / (2 * torch.tensor(float(sigma), dtype=img.dtype, device=img.device).pow(2.0)))
    g = g / g.sum()
    out = img
    for axis, pad in ((-1, (r, r, 0, 0)), (-2, (0, 0, r, r))):
        n = out.shape[axis]
        padded = F.pad(out, pad, mode="replicate")
        out = padded.narrow(axis, 0, n) * g[0]
        for t in range(1, k):
            out.addcmul_(padded.narrow(axis, t, n), g[t])
    return out


def _box_then_gauss(img: torch.Tensor, shape: Tuple[int, int], sigma: float) -> torch.Tensor:
    """:func:`pyramid_level` for ``sigma >= FAST_SIGMA``: average ``k x k`` blocks (the image
    padded by replication on both sides to a multiple of ``k``; block ``j`` centred at pixel
    ``j k + (k - 1) / 2 - p``, ``p`` the padding before),
    blur the averages by ``sqrt(sigma^2 - (k^2 - 1) / 12) / k``, and sample them bilinearly at the
    pixel centres of the level's lattice.

    >>> img = torch.rand(1, 1, 64, 48, generator=torch.Generator().manual_seed(0))
    >>> out = pyramid_level(img, (9, 7), 4.0)
    >>> out.shape, bool((out - img.mean()).abs().max() < 0.1)   # a blurred, resampled image
    (torch.Size([1, 1, 9, 7]), True)
    """
    H, W = img.shape[-2:]
    k = 2 ** int(math.floor(math.log2(sigma / 2.0)))
    px, py = (-W) % k, (-H) % k
    pad = (px // 2, px - px // 2, py // 2, py - py // 2)   # as even as it goes on both sides
    x = F.pad(img, pad, mode="replicate") if any(pad) else img
    x = _gauss(F.avg_pool2d(x, k), math.sqrt(sigma * sigma - (k * k - 1) / 12.0) / k)
    hr, wr = x.shape[-2:]
    h, w = shape

    def axis(n: int, size: int, reduced: int, before: int) -> torch.Tensor:
        pos = (torch.linspace(0.0, n - 1.0, size, dtype=torch.float64) if size > 1
               else torch.zeros(1, dtype=torch.float64))
        u = (pos + before - (k - 1) / 2.0) / k   # reduced-pixel coordinate of each level pixel centre
        return (2.0 * u / max(reduced - 1, 1) - 1.0).to(img.dtype)

    gy, gx = torch.meshgrid(axis(H, h, hr, pad[2]), axis(W, w, wr, pad[0]), indexing="ij")
    grid = torch.stack([gx, gy], -1).to(img.device).expand(img.shape[0], h, w, 2)
    return F.grid_sample(x, grid, mode="bilinear", padding_mode="border", align_corners=True)


def transfer(theta: torch.Tensor, old: Basis, new: Basis) -> torch.Tensor:
    """Coefficients ``theta: (B, n_old + 3, 2)`` of a map over ``old`` expressed over ``new``,
    ``(B, n_new + 3, 2)``: exact for B-spline knot refinement (:meth:`BSplineBasis.refinement_matrix`),
    least squares on a grid of the domain otherwise; the affine rows are kept.

    >>> from torchppm.domain import Domain
    >>> dom = Domain.from_shape(32, 32)
    >>> b0, b1 = BSplineBasis(dom, (5, 5)), BSplineBasis(dom, (7, 7))
    >>> th = torch.cat([torch.rand(1, 25, 2, dtype=torch.float64), torch.zeros(1, 3, 2, dtype=torch.float64)], 1)
    >>> th1 = transfer(th, b0, b1)
    >>> p = dom.grid(9)
    >>> bool(torch.allclose(b0.values(p) @ th[0, :25], b1.values(p) @ th1[0, :49]))
    True
    """
    if old is new:
        return theta
    n0, n1 = old.n, new.n
    if isinstance(old, BSplineBasis) and isinstance(new, BSplineBasis):
        if old.grid == new.grid:
            return theta
        if new.grid == (2 * old.grid[0] - 3, 2 * old.grid[1] - 3):
            R = old.refinement_matrix().to(theta)
            return torch.cat([torch.einsum("fk,bki->bfi", R, theta[:, :n0]), theta[:, n0:]], 1)
    pts = new.domain.grid(4 * int(math.sqrt(n1)) + 8)
    V0 = old.values(pts).to(theta)
    V1 = new.values(pts).to(theta)
    target = torch.einsum("nk,bki->bni", V0, theta[:, :n0])
    sol = torch.linalg.lstsq(V1.expand(theta.shape[0], -1, -1), target).solution
    return torch.cat([sol, theta[:, n0:]], 1)
