"""Sum of squared differences and normalized cross-correlation (:mod:`torchppm.metrics`)."""
from __future__ import annotations

from typing import Optional, Sequence

import torch
from torch import Tensor

from .._checks import check_positive
from ._common import _TINY, _channel_mean, _prepare, _range2, _wmean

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
    evaluates to 0 there (no NaN, finite gradients).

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
    ws = None if w is None else w.expand_as(a).sum(dim=(-2, -1))  # one weight sum for the five means
    da = a - _wmean(a, w, ws)[..., None, None]
    db = b - _wmean(b, w, ws)[..., None, None]
    va = _wmean(da * da, w, ws) + eps * _range2(a, w) + _TINY
    vb = _wmean(db * db, w, ws) + eps * _range2(b, w) + _TINY
    cov = _wmean(da * db, w, ws)
    r = cov / torch.sqrt(va * vb)
    return _channel_mean(r, channel_weights)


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
