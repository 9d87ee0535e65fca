"""Gauss-Newton (Levenberg-Marquardt) steps of registration for NCC, SSD and MI on B-spline levels.

The similarity of a level is a function of the warped image ``a = moving(f_theta(x))``, whose
derivative in the coefficients is ``dA/dc_{ij,k} = g_k(x) B_i(y) B_j(x)`` (``g``: the gradient of
the sampled image in the field's component ``k``, what ``grid_sample``'s backward gives per
pixel for an all-ones output gradient). Its Gauss-Newton matrix is

* SSD ``mean_p w_p (a_p - b_p)^2`` (weights ``p = w / sum w``): ``2 A^T P A``;
* NCC ``1 - r`` with ``r = <a~, b~>`` of the weighted, centred, normalised images (``1 - r =
  |a~ - b~|^2 / 2``): ``(A^T P A - s s^T - t t^T) / var(a)`` with ``s = A^T p`` (the mean) and
  ``t = A^T (p da) / sd(a)`` (the normalisation), the Jacobian of ``a~`` projected off both;
* mutual information: the candidates come from the Gauss-Newton step of the correlation-ratio
  surrogate ``sum_p p_p (a_p - m(b_p))^2 / var(a)`` (``1 -`` the correlation ratio; ``m(b)`` the
  weighted mean of the warped image given the fixed intensity, ``CR_BINS`` bins, linear between
  their centres, recomputed at every iterate; a functional intensity relation is what MI and
  the correlation ratio both reward; ``var(a)`` held at the iterate): matrix
  ``2 A^T P A / var(a)``, gradient ``2 A^T P (a - m(b)) / var(a)``; a candidate is kept only
  when it lowers the loss itself (MI + bending);

plus ``2 alpha Q`` of the bending energy (eq. 31, exact: it is quadratic). Several channels (NCC,
SSD): the sum of the channels' matrices weighted as the metric averages the channels.
``A^T P A`` of a B-spline map is separable: ``sum_{y,x} G(y,x) By(y,i) By(y,k) Bx(x,j) Bx(x,l)`` for the
pixel products ``G = p g_k g_l``, computed on the bands ``|i - k|, |j - l| <= 3`` of the cubic
B-splines by two dense products per band (:func:`separable_gram`).

Each step solves ``(H + lambda diag H) d = -grad`` (Levenberg-Marquardt; dense, or block
tridiagonal for large grids: ``gauss_newton_matrix(blocks=True)``) and keeps the
candidate only when it satisfies the distortion bound on all of ``Z`` (no cone program: a
:meth:`~torchppm.registration.constraint.LevelProjection.feasible` check) and lowers the loss;
otherwise ``lambda`` grows and the step shrinks towards a scaled gradient step. Where the
candidates keep hitting the bound (the bound is active: the optimum is on it), a stopped
candidate is projected onto the bound (:func:`lm_step`'s ``repair``) while such steps converge,
else the pair continues the level with Adam and the projection
(:class:`~torchppm.registration.newton_optimizer.GaussNewtonOptimizer`,
:class:`~torchppm.registration.optimizer.LevelOptimizer`).
"""
from __future__ import annotations

import functools
import math
from typing import Any, Callable, List, Optional, Sequence, Tuple, Union

import torch

from ..sampler import sample
from .band_system import BlockTridiagonal
from .sampling import crop

__all__ = ["COARSE_LAMBDA0", "CR_BINS", "LAMBDA0", "affine_gauss_newton_matrix", "bending_matrix", "conditional_mean",
           "gauss_newton_matrix", "lm_step", "separable_gram", "surrogate_gradient"]

#: Levenberg-Marquardt: the damping a level starts with, its growth on a rejected candidate and
#: its decay on an accepted one, and the candidates tried per step
LAMBDA0, GROW, SHRINK, TRIALS = 1e-2, 4.0, 3.0, 8
#: the damping the coarsest level of a multi-level registration starts with: its first steps from
#: the identity set the map's large-scale shape, and a nearly full Gauss-Newton step there
#: commits coefficients that the data determine poorly -- at a border where the true f(x) leaves
#: the moving image the step pulled the map inwards onto a spurious match, a crease the finer
#: levels kept (generated 256^2 pairs with warps of distortion 5, NCC, 8 pairs: 711 -> 125
#: steps, 3.5 -> 1.9 CPU s, EPE 0.062 -> 0.056 px; on the other generated sets (K = 2, 3, 5;
#: NCC and MI; 16 pairs each) the same EPE to 0.002 px and CPU time within 5 %; the coarse
#: level's steps are the cheap ones)
COARSE_LAMBDA0 = 1.0
#: fixed-intensity bins of the correlation-ratio surrogate of mutual information (bundled
#: ``multimodal``, EPE px after registration: 16 bins 0.087, 32 0.050, 64 0.037, 128 0.031; fewer
#: pixels per bin on the coarse levels with more; a piecewise-constant conditional mean instead
#: of the linear one was worse at every count)
CR_BINS = 64
def _band_products(B: torch.Tensor, width: int = 4) -> torch.Tensor:
    """``(2 width - 1, m, g)`` products ``B[:, i] B[:, i + o]`` of a banded ``B (m, g)`` for the
    offsets ``o = -(width - 1) .. width - 1`` (0 where ``i + o`` is outside)."""
    m, g = B.shape
    R = B.new_zeros(2 * width - 1, m, g)
    for o in range(-(width - 1), width):
        if abs(o) >= g:
            continue
        if o >= 0:
            R[o + width - 1, :, :g - o] = B[:, :g - o] * B[:, o:]
        else:
            R[o + width - 1, :, -o:] = B[:, -o:] * B[:, :g + o]
    return R


@functools.lru_cache(maxsize=16)
def _band_index(gy: int, gx: int, width: int, device: torch.device, pairs: bool, blocks: bool = False
                ) -> Tuple[torch.Tensor, torch.Tensor]:
    """Where the band products of :func:`_band_blocks` go: flat indices into their
    ``(C, 2w-1, 2w-1, gy, gx)`` (source) and into the target of the valid entries: ``(C, gy, gx,
    gy, gx)`` (``pairs=False``), or the ``(gy, gx, 2, gy, gx, 2)`` matrix of two components from
    the ``C = 3`` products ``xx, xy, yy`` (``pairs=True``: ``xy`` fills both off-diagonal blocks);
    ``blocks=True`` (with ``pairs``): the blocks of that matrix for :class:`~torchppm.registration.
    band_system.BlockTridiagonal`, its ``k`` diagonal blocks then its ``k - 1`` blocks below them,
    ``(2k - 1, s, s)`` with ``s`` = :func:`_block_size` (the entries above the block diagonal,
    the transposes of those below, are left out)."""
    o = torch.arange(-(width - 1), width)
    i, j = torch.arange(gy), torch.arange(gx)
    oy, ox, ii, jj = torch.meshgrid(o, o, i, j, indexing="ij")
    k, l = ii + oy, jj + ox
    ok = (k >= 0) & (k < gy) & (l >= 0) & (l < gx)
    src = torch.arange(ok.numel()).reshape(ok.shape)[ok]
    rows, cols = (ii * gx + jj)[ok], (k * gx + l)[ok]
    if not pairs:
        return src.to(device), (rows * (gy * gx) + cols).to(device)
    S, m = ok.numel(), 2 * gy * gx
    parts = [(0, 0, 0), (1, 0, 1), (1, 1, 0), (2, 1, 1)]   # (product, row component, column component)
    src = torch.cat([src + c * S for c, _, _ in parts])
    R = torch.cat([2 * rows + r for _, r, _ in parts])
    Q = torch.cat([2 * cols + q for _, _, q in parts])
    if not blocks:
        return src.to(device), (R * m + Q).to(device)
    bs = _block_size(gx, width)
    k = -(-m // bs)
    bi, bj = R // bs, Q // bs
    ri, qj = R % bs, Q % bs
    diag, below = bi == bj, bi == bj + 1
    dst = torch.where(diag, bi * bs * bs + ri * bs + qj, (k + bj) * bs * bs + ri * bs + qj)
    keep = diag | below
    return src[keep].to(device), dst[keep].to(device)


def _block_size(gx: int, width: int = 4) -> int:
    """Unknowns per block of :class:`~torchppm.registration.band_system.BlockTridiagonal` for a
    two-component B-spline Gauss-Newton matrix in the order of ``coeffs.reshape(-1)``: ``width - 1``
    grid rows of ``gx`` coefficients (rows farther apart do not couple, so the blocks are tridiagonal).

    >>> _block_size(19)
    114
    """
    return 2 * (width - 1) * gx


def _band_blocks(by: torch.Tensor, bx: torch.Tensor, G: torch.Tensor, width: int = 4) -> torch.Tensor:
    """``(C, 2w-1, 2w-1, gy, gx)``: ``sum_{y,x} G[c] by[y, i] by[y, i + oy] bx[x, j] bx[x, j + ox]`` on the
    bands of the B-spline factor matrices (two dense products per band)."""
    (h, gy), (w, gx), C, o = by.shape, bx.shape, G.shape[0], 2 * width - 1
    # two plain matrix products (broadcast batched products would copy G and T o times)
    Rx = _band_products(bx, width).permute(1, 0, 2).reshape(w, o * gx)      # (w, o gx)
    T = torch.matmul(G.reshape(C * h, w), Rx).reshape(C, h, o * gx)         # sum_x G bx bx
    Ry = _band_products(by, width).transpose(1, 2).reshape(o * gy, h)      # (o gy, h)
    Hb = torch.matmul(Ry, T.permute(1, 0, 2).reshape(h, C * o * gx))       # (o gy, C o gx)
    return Hb.reshape(o, gy, C, o, gx).permute(2, 0, 3, 1, 4)               # (C, oy, ox, gy, gx)


def separable_gram(by: torch.Tensor, bx: torch.Tensor, G: torch.Tensor) -> torch.Tensor:
    """``M[c, i, j, k, l] = sum_{y,x} G[c, y, x] by[y, i] by[y, k] bx[x, j] bx[x, l]``, ``(C, gy, gx, gy, gx)``,
    for cubic B-spline factor matrices ``by (h, gy)``, ``bx (w, gx)`` (at most 4 consecutive
    non-zeros per row) and pixel weights ``G (C, h, w)``.

    >>> by, bx = torch.rand(6, 5, dtype=torch.float64), torch.rand(7, 5, dtype=torch.float64)
    >>> by, bx = torch.tril(torch.triu(by, -3), 0), torch.tril(torch.triu(bx, -1), 2)  # 4-wide bands
    >>> G = torch.rand(2, 6, 7, dtype=torch.float64)
    >>> ref = torch.einsum("cyx,yi,yk,xj,xl->cijkl", G, by, by, bx, bx)
    >>> bool(torch.allclose(separable_gram(by, bx, G), ref))
    True
    """
    (_, gy), (_, gx), C = by.shape, bx.shape, G.shape[0]
    src, dst = _band_index(gy, gx, 4, G.device, False)
    out = G.new_zeros(C * gy * gx * gy * gx)
    offset = (torch.arange(C, device=G.device) * (gy * gx) ** 2)[:, None]
    out[(dst[None] + offset).reshape(-1)] = _band_blocks(by, bx, G).reshape(C, -1)[:, src].reshape(-1)
    return out.reshape(C, gy, gx, gy, gx)


def _pair_gram(by: torch.Tensor, bx: torch.Tensor, G: torch.Tensor) -> torch.Tensor:
    """The ``(2n, 2n)`` matrix ``A^T P A`` of the two field components from the pixel products
    ``G (3, h, w)`` of ``xx, xy, yy`` (:func:`separable_gram` laid out as ``coeffs.reshape(-1)``)."""
    gy, gx = by.shape[1], bx.shape[1]
    src, dst = _band_index(gy, gx, 4, G.device, True)
    out = G.new_zeros(4 * (gy * gx) ** 2)
    out[dst] = _band_blocks(by, bx, G).reshape(-1)[src]
    return out.reshape(2 * gy * gx, 2 * gy * gx)


def _pair_blocks(by: torch.Tensor, bx: torch.Tensor, G: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
    """:func:`_pair_gram` as the ``(D (k, s, s), E (k - 1, s, s))`` blocks of a
    :class:`~torchppm.registration.band_system.BlockTridiagonal` (padding rows zero)."""
    gy, gx = by.shape[1], bx.shape[1]
    bs, m = _block_size(gx), 2 * gy * gx
    k = -(-m // bs)
    src, dst = _band_index(gy, gx, 4, G.device, True, True)
    out = G.new_zeros((2 * k - 1) * bs * bs)
    out[dst] = _band_blocks(by, bx, G).reshape(-1)[src]
    out = out.reshape(2 * k - 1, bs, bs)
    return out[:k], out[k:]


def _pixel_terms(objective: Any, coeffs: torch.Tensor, affine: torch.Tensor, items: slice,
                 sub: Optional[Tuple[torch.Tensor, torch.Tensor]] = None
                 ) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """What every Gauss-Newton matrix of a level loss needs, per pixel of the level's lattice
    (or its sub-lattice ``sub``): ``g (C, 2, h, w)`` the derivative of each channel of the warped
    image in the field's components (model units), the normalised weights ``p (h, w)`` (sum 1)
    and the warped image ``a (C, h, w)`` (float64)."""
    grid = objective._field(coeffs, affine, sub).to(torch.float32)
    mov = objective.moving[items]
    C = mov.shape[1]
    # the channels as a batch: grid_sample's backward then gives each channel's own derivative
    movc, gridc = mov.transpose(0, 1), grid.expand(C, -1, -1, -1).contiguous()
    # (on every thread: :func:`~torchppm.sampler.sample`; the derivative is the field's gradient of the sum)
    leaf = gridc.detach().requires_grad_(True)
    with torch.enable_grad():
        warped = sample(movc, leaf, objective.interp)
        (gg,) = torch.autograd.grad(warped.sum(), leaf)
    warped = warped.detach()
    ends = objective.basis.domain.model_to_normalized(
        torch.tensor([[0.0, 0.0], [1.0, 1.0]], dtype=torch.float64, device=gg.device))
    g = (gg.to(torch.float64) * (ends[1] - ends[0])).permute(0, 3, 1, 2)    # (C, 2, h, w): da_c / dv_k
    w = objective.weights(grid, items, sub)
    a = warped[:, 0].to(torch.float64)
    p = torch.full_like(a[0], 1.0 / a[0].numel()) if w is None else w[0, 0].to(torch.float64) / w.sum()
    return g, p, a


def _metric_parts(metric: str, project: Callable[[torch.Tensor], torch.Tensor], g: torch.Tensor, p: torch.Tensor,
                  a: torch.Tensor) -> Tuple[float, Optional[torch.Tensor]]:
    """The similarity's Gauss-Newton matrix as ``scale A^T P A - U U^T`` (the module's formulas:
    SSD ``2 A^T P A``; NCC with the mean and the normalisation projected off): ``(scale, U (m, 2)
    or None)`` from ``project(q (2, h, w)) = A^T q``."""
    if metric == "ssd":
        return 2.0, None
    da = a - (p * a).sum()
    var = float(_weighted_var(a, p))
    if metric == "mi":
        return 2.0 / var, None
    sd = math.sqrt(var)
    return 1.0 / var, torch.stack([project(g * p), project(g * (p * da)) / sd], 1) / sd


def _weighted_var(a: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
    """The ``p``-weighted variance of ``a`` (``p`` sums to 1), at least 1e-30."""
    return (p * (a - (p * a).sum()) ** 2).sum().clamp_min(1e-30)


def _to_coefficients(by: torch.Tensor, bx: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    """``A^T q``: per-pixel field-component values ``q (2, h, w)`` summed onto the coefficients,
    ``(gy gx 2,)`` in ``coeffs.reshape(-1)`` order (the transpose of the separable field)."""
    return torch.matmul(torch.matmul(by.T, q), bx).permute(1, 2, 0).reshape(-1)


def bending_matrix(objective: Any, blocks: bool = False) -> Union[torch.Tensor, BlockTridiagonal]:
    """``(2n, 2n)``: the bending energy's Hessian ``2 alpha Q`` (eq. 31) for the coefficients in
    ``coeffs.reshape(-1)`` order (kron the identity: the two components do not couple); ``blocks``:
    as a :class:`~torchppm.registration.band_system.BlockTridiagonal` (:func:`gauss_newton_matrix`'s
    ``blocks``; its padding rows the identity)."""
    n = objective.basis.n
    H = torch.kron(2.0 * objective.alpha * objective.Q[:n, :n],
                   torch.eye(2, dtype=objective.Q.dtype, device=objective.Q.device))
    if not blocks:
        return H
    bs = _block_size(objective.basis.grid[0])
    r, c = torch.nonzero(H, as_tuple=True)
    if r.numel() and int((r // bs - c // bs).abs().max()) > 1:
        raise ValueError("objective: its bending form couples coefficients more than 3 grid rows apart "
                         "(not a cubic B-spline basis?)")
    return BlockTridiagonal.from_dense(H, bs)


def gauss_newton_matrix(objective: Any, metric: str, coeffs: torch.Tensor, affine: torch.Tensor,
                        items: slice, bending: Optional[torch.Tensor] = None,
                        sub: Optional[Tuple[torch.Tensor, torch.Tensor]] = None,
                        channel_weights: Optional[Sequence[float]] = None,
                        blocks: bool = False) -> Union[torch.Tensor, BlockTridiagonal]:
    """The Gauss-Newton matrix ``(2n, 2n)`` of a B-spline level loss at ``coeffs (n, 2)``,
    ``affine (1, 2, 3)`` for one pair ``items`` (see the module), ordered as ``coeffs.reshape(-1)``;
    ``blocks``: as a :class:`~torchppm.registration.band_system.BlockTridiagonal` (its blocks and
    the NCC directions ``U``), which :func:`lm_step` solves by block Cholesky.

    Args:
        objective: the level's :class:`~torchppm.registration.objective.LevelObjective` (a
            B-spline basis; one channel for ``"mi"``).
        metric: ``"ncc"``, ``"ssd"`` or ``"mi"`` (the surrogate's matrix, see the module).
        bending: :func:`bending_matrix` of the objective (``blocks=blocks``), when already built
            (the same for every step of a level).
        sub: ``(rows, cols)`` of a sub-lattice of the level's pixels (``None``: all of them).
        channel_weights: the metric's weights of the ``C`` channels (``None``: equal); every
            channel's matrix is weighted by its normalised weight, as the metric's mean is.

    >>> from torchppm import BSplineBasis, Domain
    >>> from torchppm.metrics import get_metric
    >>> from torchppm.registration.schedule import LevelSpec
    >>> from torchppm.registration.objective import LevelObjective
    >>> img = torch.rand(1, 1, 16, 16, generator=torch.Generator().manual_seed(0))
    >>> spec = LevelSpec((16, 16), BSplineBasis(Domain.from_shape(16, 16), (5, 5)), 0.0)
    >>> obj = LevelObjective(spec, img, img, None, get_metric("ssd"), False, alpha=1e-4)
    >>> eye = torch.tensor([[[1.0, 0, 0], [0, 1.0, 0]]], dtype=torch.float64)
    >>> H = gauss_newton_matrix(obj, "ssd", torch.zeros(25, 2, dtype=torch.float64), eye, slice(0, 1))
    >>> H.shape, bool(torch.allclose(H, H.T)), bool(torch.linalg.eigvalsh(H).min() > 0)
    (torch.Size([50, 50]), True, True)
    """
    g, p, a = _pixel_terms(objective, coeffs[None], affine, items, sub)
    wc = _channel_weights(channel_weights, a.shape[0])
    by, bx = _factors(objective, sub)
    project = functools.partial(_to_coefficients, by, bx)
    G, Us = 0.0, []
    for c in range(a.shape[0]):   # the channels' matrices, weighted as the metric averages them
        scale, U = _metric_parts(metric, project, g[c], p, a[c])
        G = G + torch.stack([g[c, 0] * g[c, 0], g[c, 0] * g[c, 1], g[c, 1] * g[c, 1]]) * (p * (scale * wc[c]))
        if U is not None:
            Us.append(U * math.sqrt(wc[c]))
    U = torch.cat(Us, 1) if Us else None
    if blocks:
        D, E = _pair_blocks(by, bx, G)
        Q = bending_matrix(objective, blocks=True) if bending is None else bending
        return BlockTridiagonal(D + Q.D, E + Q.E, 2 * objective.basis.n, U)
    H = _pair_gram(by, bx, G)
    if U is not None:
        H.addmm_(U, U.T, alpha=-1.0)
    return H.add_(bending_matrix(objective) if bending is None else bending)


def _channel_weights(weights: Optional[Sequence[float]], channels: int) -> List[float]:
    """``C`` channel weights summing to 1 (``None``: equal)."""
    if weights is None:
        return [1.0 / channels] * channels
    total = float(sum(weights))
    return [float(v) / total for v in weights]


def _factors(objective: Any, sub: Optional[Tuple[torch.Tensor, torch.Tensor]]) -> Tuple[torch.Tensor, torch.Tensor]:
    """The level's B-spline factor matrices ``by (h, gy)``, ``bx (w, gx)`` (on the sub-lattice)."""
    tab = objective.tables(sub)
    return tab["by"], tab["bxt"].T


def affine_gauss_newton_matrix(objective: Any, metric: str, affine: torch.Tensor, d_affine: torch.Tensor,
                               items: slice, sub: Optional[Tuple[torch.Tensor, torch.Tensor]] = None) -> torch.Tensor:
    """The Gauss-Newton matrix ``(P, P)`` of a level's similarity in the ``P`` parameters of a
    global map ``affine (1, 2, 3)`` (the non-rigid part zero; the affine stage,
    :func:`torchppm.affine.affine_align`), with ``d_affine (6, P)`` the derivative of
    ``affine.reshape(6)`` in the parameters; on the sub-lattice ``sub`` when given.

    >>> from torchppm.domain import Domain
    >>> from torchppm.metrics import get_metric
    >>> from torchppm.registration import LevelObjective, level_schedule
    >>> spec = level_schedule(Domain.from_shape(16, 16), "bspline", 5, 1)[0]
    >>> img = torch.rand(1, 1, 16, 16, generator=torch.Generator().manual_seed(1))
    >>> obj = LevelObjective(spec, img, img.flip(-1), None, get_metric("ncc"), False, 1e-4)
    >>> A = torch.tensor([[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]], dtype=torch.float64)  # [M | b], identity
    >>> P = affine_gauss_newton_matrix(obj, "ncc", A, torch.eye(6, dtype=torch.float64), slice(0, 1))
    >>> P.shape, bool(torch.linalg.eigvalsh(P).min() > -1e-12)   # positive semi-definite
    (torch.Size([6, 6]), True)
    """
    n = objective.basis.n
    g, p, a = _pixel_terms(objective, torch.zeros(1, n, 2, dtype=torch.float64, device=affine.device),
                           affine, items, sub)
    g, a = g[0], a[0]   # one channel (the affine stage takes Gauss-Newton steps on one)
    h, w = a.shape
    xs, ys = objective.basis.domain.grid_axes(objective.spec.shape[1], objective.spec.shape[0],
                                              dtype=torch.float64, device=a.device)
    if sub is not None:
        ys, xs = ys[sub[0].to(a.device)], xs[sub[1].to(a.device)]
    feats = torch.stack([xs.expand(h, w), ys[:, None].expand(h, w), torch.ones_like(a)])     # (3, h, w)
    J = (g[:, None] * feats[None]).reshape(6, h * w).T @ d_affine                 # (h w, P): da / dparams
    project = lambda q: (q[:, None] * feats[None]).reshape(6, -1).sum(1) @ d_affine  # noqa: E731
    scale, U = _metric_parts(metric, project, g, p, a)
    H = scale * (J.T @ (p.reshape(-1, 1) * J))
    return H if U is None else H - U @ U.T


def conditional_mean(b: torch.Tensor, a: torch.Tensor, p: torch.Tensor, bins: int = CR_BINS) -> torch.Tensor:
    """``m(b) (h, w)``: the ``p``-weighted mean of ``a`` given ``b`` (all ``(h, w)``), on ``bins``
    bins of ``b``'s range with linear weights between their centres (the correlation ratio's
    regression of ``a`` on ``b``).

    >>> b = torch.linspace(0, 1, 50, dtype=torch.float64)[None]
    >>> m = conditional_mean(b, 3 * b + 1, torch.full_like(b, 0.02), bins=8)
    >>> bool(torch.allclose(m[:, 8:-8], 3 * b[:, 8:-8] + 1))   # a linear relation, away from the end bins
    True
    """
    lo, hi = b.min(), b.max()
    u = ((b - lo) / (hi - lo).clamp_min(1e-12) * (bins - 1)).reshape(-1)
    k = u.floor().long().clamp(0, bins - 2)
    t = u - k
    pa, pp = (p * a).reshape(-1), p.reshape(-1)
    zero = a.new_zeros(bins)
    num = zero.index_add(0, k, (1 - t) * pa).index_add_(0, k + 1, t * pa)
    den = zero.index_add(0, k, (1 - t) * pp).index_add_(0, k + 1, t * pp)
    m = num / den.clamp_min(1e-300)
    return ((1 - t) * m[k] + t * m[k + 1]).reshape(a.shape)


def surrogate_gradient(objective: Any, coeffs: torch.Tensor, affine: torch.Tensor, items: slice,
                       sub: Optional[Tuple[torch.Tensor, torch.Tensor]] = None) -> torch.Tensor:
    """``(n, 2)`` gradient of the correlation-ratio surrogate of a B-spline level's mutual
    information, ``2 A^T P (a - m(b)) / var(a)`` (:func:`conditional_mean`), plus the bending energy's
    ``2 alpha Q theta``, at ``coeffs (n, 2)``, ``affine (1, 2, 3)`` (see the module; on the
    sub-lattice ``sub`` when given)."""
    g, p, a = _pixel_terms(objective, coeffs[None], affine, items, sub)
    g, a = g[0], a[0]   # one channel (choose_optimizer)
    b = crop(objective.fixed[items], sub)[0, 0].to(torch.float64)
    r = a - conditional_mean(b, a, p)
    by, bx = _factors(objective, sub)
    grad = 2.0 * _to_coefficients(by, bx, g * (p * r / _weighted_var(a, p))).reshape(-1, 2)
    th = torch.cat([coeffs, affine[0].T.to(coeffs)], 0)
    return grad + 2.0 * objective.alpha * (objective.Q @ th)[:coeffs.shape[0]]


def _damped_solver(H: Union[torch.Tensor, BlockTridiagonal]) -> Callable[[float, torch.Tensor], Optional[torch.Tensor]]:
    """``solve(lam, grad)``: ``(H + lam diag H)^-1 grad`` (the diagonal floored at ``1e-12`` of its
    largest entry), or ``None`` where that matrix is not positive definite; ``H`` dense (Cholesky)
    or a :class:`~torchppm.registration.band_system.BlockTridiagonal` (block Cholesky, Woodbury)."""
    dg = H.diagonal() if isinstance(H, BlockTridiagonal) else torch.diagonal(H)
    dg = dg.clamp_min(1e-12 * float(dg.max().clamp_min(1e-300)))
    if isinstance(H, BlockTridiagonal):
        return lambda lam, grad: H.solve(lam, dg, grad.reshape(-1).to(dg))

    def dense_solve(lam: float, grad: torch.Tensor) -> Optional[torch.Tensor]:
        L, info = torch.linalg.cholesky_ex(H + torch.diag(lam * dg))
        return None if int(info) != 0 else torch.cholesky_solve(grad.reshape(-1, 1).to(L), L)
    return dense_solve


def lm_step(x: torch.Tensor, value: float, grad: torch.Tensor, H: torch.Tensor, lam: float,
            evaluate: Callable[[torch.Tensor], Tuple[float, torch.Tensor]],
            admissible: Optional[Callable[[torch.Tensor], bool]] = None, max_hits: int = TRIALS,
            repair: Optional[Callable[[torch.Tensor], Optional[torch.Tensor]]] = None
            ) -> Tuple[Optional[Tuple[torch.Tensor, float, torch.Tensor]], float, int]:
    """One Levenberg-Marquardt step from ``x`` (loss ``value``, gradient ``grad``, both of
    ``x``'s shape) with the matrix ``H (x.numel(), x.numel())`` (a tensor, or a
    :class:`~torchppm.registration.band_system.BlockTridiagonal`): candidates
    ``x - (H + lam diag H)^{-1} grad`` with growing ``lam`` until one is ``admissible`` and
    lowers the loss (``evaluate(x) -> (value, grad)``), at most :data:`TRIALS`, or until
    ``max_hits`` candidates were not admissible. ``repair``: a candidate that is not admissible
    is replaced by ``repair(candidate)`` (an admissible point, e.g. its projection onto the
    bound; ``None``: rejected); ``max_hits`` bounds these too. Returns ``((x, value, grad) of the
    accepted candidate or None, the next lam, the candidates that were not admissible)``.

    >>> H = torch.diag(torch.tensor([2.0, 8.0], dtype=torch.float64))
    >>> f = lambda x: (float((x * x * torch.tensor([1.0, 4.0])).sum()), x * torch.tensor([2.0, 8.0]))
    >>> x0 = torch.tensor([1.0, 1.0], dtype=torch.float64)
    >>> (x1, v1, _), lam, hits = lm_step(x0, *f(x0), H, 1e-6, f)
    >>> [round(v, 4) for v in x1.tolist()], hits   # a quadratic: one step to the minimum
    ([0.0, 0.0], 0)
    """
    solve = _damped_solver(H)
    hits = 0
    for _ in range(TRIALS):
        s = solve(lam, grad)
        if s is None:   # not positive definite
            lam *= GROW
            continue
        cand = x - s.reshape(x.shape).to(x)
        repaired = False
        if admissible is not None and not admissible(cand):
            hits += 1
            cand, repaired = (None, False) if repair is None else (repair(cand), True)
            if cand is None:
                lam *= GROW
                if hits >= max_hits:
                    break
                continue
        new, new_grad = evaluate(cand)
        if new < value:
            return (cand, new, new_grad), max(lam / SHRINK, 1e-8), hits
        lam *= GROW
        if repaired and hits >= max_hits:
            break
    return None, lam, hits
