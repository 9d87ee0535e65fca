"""Sum of squared differences and normalized cross-correlation (:mod:`torchppm.metrics`)."""
from __future__ import annotations

from typing import Any, Optional, Sequence, Tuple

import torch
from torch import Tensor

from .._checks import check_positive
from ._common import _TINY, _channel_mean, _prepare, _wmean

__all__ = ["ssd", "ncc_similarity", "ncc"]


# --------------------------------------------------------------------------- SSD
def ssd(a: Tensor, b: Tensor, mask: Optional[Tensor] = None,
        channel_weights: Optional[Sequence[float]] = None) -> Tensor:
    """Mean squared difference ``mean((a - b)^2)`` per batch item.

    Args:
        a, b: images ``(B, C, H, W)`` (or ``(C, H, W)``, ``(H, W)``), same shape.
        mask: optional pixel weights (see module docstring).
        channel_weights: optional ``(C,)`` weights of the channels (default equal).

    Returns:
        ``(B,)`` loss, 0 for identical images.  With a mask the mean is weighted.
        In squared intensity units: not invariant to the intensity scale.

    >>> ssd(torch.zeros(2, 2), torch.ones(2, 2))
    tensor([1.])
    """
    a, b, w = _prepare(a, b, mask)
    return _ssd_unchecked(a, b, w, channel_weights)


# --------------------------------------------------------------------------- NCC
def ncc_similarity(a: Tensor, b: Tensor, mask: Optional[Tensor] = None,
                   eps: float = 1e-8, channel_weights: Optional[Sequence[float]] = None) -> Tensor:
    """Global normalised cross-correlation in ``[-1, 1]`` per batch item, ``(B,)``.

    ``NCC = cov(a, b) / sqrt((var(a) + eps r_a^2) * (var(b) + eps r_b^2))`` with
    (weighted) statistics over the pixels of each channel, averaged over channels
    (or weighted by ``channel_weights``); ``r`` is each image's intensity range over
    the selected pixels, so ``eps`` is relative and NCC is invariant to
    ``a -> s * a + t`` (``s > 0``).  NCC is undefined for a constant image; it
    evaluates to 0 there (no NaN, finite gradients). Differentiable in ``a``, ``b`` and a float
    ``mask`` with the gradient in closed form (first order: a second derivative raises).

    >>> a = torch.arange(16.0).reshape(4, 4)
    >>> round(float(ncc_similarity(a, -a)), 6)
    -1.0
    """
    eps = check_positive(eps, "eps")
    a, b, w = _prepare(a, b, mask)
    return _ncc_core(a, b, w, eps, channel_weights)


def _ncc_core(a: Tensor, b: Tensor, w: Optional[Tensor], eps: float = 1e-8,
              channel_weights: Optional[Sequence[float]] = None) -> Tensor:
    """:func:`ncc_similarity` of checked inputs: ``a, b (B, C, H, W)`` of one dtype and device,
    ``w`` ``None`` or non-negative weights broadcastable to them with a positive sum."""
    return _channel_mean(_NCC.apply(a, b, w, float(eps)), channel_weights)


def _reduce_to(x: Tensor, shape: Sequence[int]) -> Tensor:
    """Sum ``x`` over the dimensions that were broadcast from ``shape`` (same ndim)."""
    dims = [d for d, (n, m) in enumerate(zip(shape, x.shape)) if n == 1 and m != 1]
    return x.sum(dim=dims, keepdim=True) if dims else x


def _selection(w: Optional[Tensor]) -> Optional[Tensor]:
    """The pixels of positive weight as a float ``0 / 1`` tensor of ``w``'s shape (``sign``: ``w >= 0``),
    ``None`` when every weight is positive (or no ``w``). Float arithmetic, not boolean masks: on
    the CPU a comparison, ``all`` or ``masked_fill`` of a 256 x 256 image costs 5-10 times a
    product."""
    return None if w is None or float(w.detach().amin()) > 0 else torch.sign(w.detach())


def _deviation_range(d: Tensor, s: Optional[Tensor]) -> Tuple[Tensor, Tensor]:
    """Min and max ``(B, C)`` of the deviations ``d (B, C, H, W)`` from their mean over the
    selected pixels ``s`` (:func:`_selection`; the range of ``x`` is that of ``x - mean``): the
    unselected set to 0, which lies inside the selected pixels' range (their weighted mean); where
    an extreme is that 0 (an image constant on the selection up to the rounding of its mean: 0
    may then be no selected pixel's value), the unselected are moved beyond every selected one
    instead (by ``2 max |d| + 1``), so each extreme is a selected pixel's value, exactly."""
    if s is None:
        return d.amin(dim=(-2, -1)), d.amax(dim=(-2, -1))
    x = d * s
    lo, hi = x.amin(dim=(-2, -1)), x.amax(dim=(-2, -1))
    if bool(((lo == 0) | (hi == 0)).any()):
        away = (1.0 - s) * (2.0 * float(d.detach().abs().amax()) + 1.0)
        lo, hi = (d + away).amin(dim=(-2, -1)), (d - away).amax(dim=(-2, -1))
    return lo, hi


def _extremes(d: Tensor, s: Optional[Tensor], lo: Tensor, hi: Tensor) -> Tensor:
    """``d (max - min) / dx`` over the selected pixels ``s`` of ``x`` from its deviations ``d (B, C,
    H, W)`` and their range ``lo, hi (B, C)``: ``1/k`` at the ``k`` pixels at the max, ``-1/k`` at
    the min (the gradient of ``amax`` / ``amin`` as torch splits it between ties); ``1 - sign(hi -
    d)`` is 1 exactly at the max (``d <= hi`` on the selected pixels)."""
    e_hi = 1.0 - torch.sign(hi[..., None, None] - d)
    e_lo = 1.0 - torch.sign(d - lo[..., None, None])
    if s is not None:
        e_hi, e_lo = e_hi * s, e_lo * s
    return e_hi / e_hi.sum(dim=(-2, -1), keepdim=True) - e_lo / e_lo.sum(dim=(-2, -1), keepdim=True)


class _NCC(torch.autograd.Function):
    """``r = cov(a, b) / sqrt(va vb)`` per batch item and channel, ``(B, C)`` (the statistics of
    :func:`ncc_similarity`), with its gradient in closed form: with ``p = w / sum w`` (or
    ``1 / N``), ``da = a - mean(a)``, ``s = sqrt(va vb)``,

        dr/da_i = p_i (db_i / s - r da_i / va) - r eps (max a - min a) / va * d(max a - min a)/da_i,
        dr/dw_i = ((da_i db_i - cov) / s - r/2 ((da_i^2 - var a) / va + (db_i^2 - var b) / vb)) / sum w

    (``b`` alike; the mean's own derivative drops out because the deviations have weighted mean
    0). Its backward is a handful of element-wise products where autograd would replay the
    ~20 operations of the forward (the registration evaluates it at every step); forward and
    backward use float arithmetic only (:func:`_selection`: a 256 x 256 level's NCC and gradient
    with a border of zero weight 0.97 -> 0.68 ms in float32). First-order only: a second
    derivative raises."""

    @staticmethod
    def forward(ctx: Any, a: Tensor, b: Tensor, w: Optional[Tensor], eps: float) -> Tensor:
        s = _selection(w)
        p = (1.0 / (a.shape[-2] * a.shape[-1])) if w is None else w / w.sum(dim=(-2, -1), keepdim=True)
        da = a - (a * p).sum(dim=(-2, -1), keepdim=True)
        db = b - (b * p).sum(dim=(-2, -1), keepdim=True)
        pda, pdb = da * p, db * p
        sa, sb, cov = (pda * da).sum(dim=(-2, -1)), (pdb * db).sum(dim=(-2, -1)), (pda * db).sum(dim=(-2, -1))
        (la, ha), (lb, hb) = _deviation_range(da, s), _deviation_range(db, s)
        va = sa + eps * (ha - la) ** 2 + _TINY
        vb = sb + eps * (hb - lb) ** 2 + _TINY
        sq = torch.sqrt(va * vb)
        r = cov / sq
        ctx.eps, ctx.w_none, ctx.s_none = eps, w is None, s is None
        none = a.new_zeros(())
        ctx.save_for_backward(none if w is None else w, none if s is None else s, da, db, pda, pdb, la, ha, lb, hb,
                              sa, sb, va, vb, cov, sq, r)
        return r

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx: Any, g: Tensor):
        w, s, da, db, pda, pdb, la, ha, lb, hb, sa, sb, va, vb, cov, sq, r = ctx.saved_tensors
        w = None if ctx.w_none else w
        s = None if ctx.s_none else s
        e4 = lambda t: t[..., None, None]  # noqa: E731  (B, C) -> (B, C, 1, 1)
        ga = gb = gw = None
        if ctx.needs_input_grad[0]:
            ga = (e4(g / sq) * pdb - e4(g * r / va) * pda
                  - e4(g * r / va * ctx.eps * (ha - la)) * _extremes(da, s, la, ha))
        if ctx.needs_input_grad[1]:
            gb = (e4(g / sq) * pda - e4(g * r / vb) * pdb
                  - e4(g * r / vb * ctx.eps * (hb - lb)) * _extremes(db, s, lb, hb))
        if w is not None and ctx.needs_input_grad[2]:
            ws = w.expand_as(da).sum(dim=(-2, -1))
            t = ((da * db - e4(cov)) / e4(sq)
                 - 0.5 * e4(r) * ((da * da - e4(sa)) / e4(va) + (db * db - e4(sb)) / e4(vb)))
            gw = _reduce_to(e4(g / ws) * t, w.shape)
        return ga, gb, gw, None


def _ncc_unchecked(a: Tensor, b: Tensor, mask: Optional[Tensor] = None, eps: float = 1e-8,
                   channel_weights: Optional[Sequence[float]] = None) -> Tensor:
    """:func:`ncc` without the input checks (see :func:`torchppm.metrics.unchecked`)."""
    return 1.0 - _ncc_core(a, b, mask, eps, channel_weights)


def _ssd_unchecked(a: Tensor, b: Tensor, mask: Optional[Tensor] = None,
                   channel_weights: Optional[Sequence[float]] = None) -> Tensor:
    """:func:`ssd` without the input checks (see :func:`torchppm.metrics.unchecked`)."""
    return _channel_mean(_wmean((a - b) ** 2, mask), channel_weights)


def ncc(a: Tensor, b: Tensor, mask: Optional[Tensor] = None, eps: float = 1e-8,
        channel_weights: Optional[Sequence[float]] = None) -> Tensor:
    """NCC loss ``1 - NCC`` per batch item, ``(B,)``: 0 for a perfect (affine
    intensity) match, 1 for uncorrelated or constant images, 2 for ``b = -a``.
    See :func:`ncc_similarity`.

    >>> float(ncc(torch.ones(4, 4), torch.arange(16.0).reshape(4, 4)))  # a constant image
    1.0
    """
    return 1.0 - ncc_similarity(a, b, mask=mask, eps=eps, channel_weights=channel_weights)
