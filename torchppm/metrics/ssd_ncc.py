"""Sum of squared differences and normalized cross-correlation (:mod:`torchppm.metrics`)."""
from __future__ import annotations

from typing import Any, Optional, Sequence

import torch
from torch import Tensor

from .._checks import check_positive
from ._common import _TINY, _channel_mean, _extreme_split, _masked_range, _prepare, _wmean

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


def _extremes(x: Tensor, w: Optional[Tensor], lo: Tensor, hi: Tensor) -> Tensor:
    """``d (max - min) / dx`` over the selected pixels of ``x (B, C, H, W)`` (:func:`_extreme_split`
    of the flattened images)."""
    sel = None if w is None else (w.detach() > 0).expand_as(x).flatten(-2)
    xf = x.flatten(-2)
    return (_extreme_split(xf, sel, hi) - _extreme_split(xf, sel, lo)).reshape(x.shape)


class _NCC(torch.autograd.Function):
    """``r = cov(a, b) / sqrt(va vb)`` per batch item and channel, ``(B, C)`` (the statistics of
    :func:`ncc_similarity`), with its gradient in closed form: with ``p = w / sum w`` (or
    ``1 / N``), ``da = a - mean(a)``, ``s = sqrt(va vb)``,

        dr/da_i = p_i (db_i / s - r da_i / va) - r eps (max a - min a) / va * d(max a - min a)/da_i,
        dr/dw_i = ((da_i db_i - cov) / s - r/2 ((da_i^2 - var a) / va + (db_i^2 - var b) / vb)) / sum w

    (``b`` alike; the mean's own derivative drops out because the deviations have weighted mean
    0). Its backward is a handful of element-wise products where autograd would replay the
    ~20 operations of the forward (the registration evaluates it at every step). First-order
    only: a second derivative raises."""

    @staticmethod
    def forward(ctx: Any, a: Tensor, b: Tensor, w: Optional[Tensor], eps: float) -> Tensor:
        ws = None if w is None else w.expand_as(a).sum(dim=(-2, -1))   # one weight sum for the five means
        da = a - _wmean(a, w, ws)[..., None, None]
        db = b - _wmean(b, w, ws)[..., None, None]
        (la, ha), (lb, hb) = _masked_range(a, w), _masked_range(b, w)
        sa, sb = _wmean(da * da, w, ws), _wmean(db * db, w, ws)
        va = sa + eps * (ha - la) ** 2 + _TINY
        vb = sb + eps * (hb - lb) ** 2 + _TINY
        cov = _wmean(da * db, w, ws)
        sq = torch.sqrt(va * vb)
        r = cov / sq
        ctx.eps, ctx.w_none = eps, w is None
        ctx.save_for_backward(a, b, w if w is not None else a.new_zeros(()), da, db, la, ha, lb, hb, sa, sb, va, vb,
                              cov, sq, r)
        return r

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx: Any, g: Tensor):
        a, b, w, da, db, la, ha, lb, hb, sa, sb, va, vb, cov, sq, r = ctx.saved_tensors
        w = None if ctx.w_none else w
        e4 = lambda t: t[..., None, None]  # noqa: E731  (B, C) -> (B, C, 1, 1)
        ws = None if w is None else w.expand_as(a).sum(dim=(-2, -1))
        p = (1.0 / (a.shape[-2] * a.shape[-1])) if w is None else w / e4(ws)
        ga = gb = gw = None
        if ctx.needs_input_grad[0]:
            ga = e4(g) * (p * (db / e4(sq) - e4(r / va) * da)
                          - e4(r / va * ctx.eps * (ha - la)) * _extremes(a, w, la, ha))
        if ctx.needs_input_grad[1]:
            gb = e4(g) * (p * (da / e4(sq) - e4(r / vb) * db)
                          - e4(r / vb * ctx.eps * (hb - lb)) * _extremes(b, w, lb, hb))
        if w is not None and ctx.needs_input_grad[2]:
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
