"""Local normalized cross-correlation over a sliding window (:mod:`torchppm.metrics`)."""
from __future__ import annotations

from typing import Any, Optional, Sequence, Tuple

import torch
import torch.nn.functional as F
from torch import Tensor

from .._checks import check_int_pair, check_positive
from ._common import Window, _TINY, _channel_mean, _prepare, _range2, _wmean

__all__ = ["lncc_similarity", "lncc"]


def _check_window(window: Any) -> Tuple[int, int]:
    """An odd box size ``k`` or a pair ``(wy, wx)`` of odd sizes (``>= 1``)."""
    ks = check_int_pair(window, "window", lo=1)
    if any(k % 2 == 0 for k in ks):
        raise ValueError(f"window: sizes must be odd and >= 1, got {window!r}")
    return ks


# --------------------------------------------------------------------------- LNCC
def lncc_similarity(a: Tensor, b: Tensor, window: Window = 9, mask: Optional[Tensor] = None,
                    eps: float = 1e-5, channel_weights: Optional[Sequence[float]] = None) -> Tensor:
    """Mean local normalised cross-correlation in ``[-1, 1]``, ``(B,)``.

    Local means, variances and covariance are computed with a ``window`` box
    filter (odd int or ``(wy, wx)``).  Windows are truncated at the image border
    and at the mask (statistics are weighted by the mask), so pixels of weight 0
    never contribute.  The local coefficient is
    ``cov / sqrt((var_a + eps r_a^2) * (var_b + eps r_b^2))`` (the signed NCC,
    not its square) with ``r`` each image's intensity range over the selected
    pixels -- ``eps`` is relative to the variance scale, so the result is
    invariant to ``a -> s * a + t`` (``s > 0``); flat windows give 0 instead of
    NaN.  Local coefficients are averaged over the (weighted) pixels and over
    channels (or weighted by ``channel_weights``).

    >>> a = torch.rand(1, 1, 12, 12, generator=torch.Generator().manual_seed(1))
    >>> round(float(lncc_similarity(a, 3 * a, window=5)), 3)
    1.0
    """
    eps = check_positive(eps, "eps")
    ky, kx = _check_window(window)
    a, b, w = _prepare(a, b, mask)
    B, C, H, W = a.shape
    ea = (eps * _range2(a, w) + _TINY)[..., None, None]
    eb = (eps * _range2(b, w) + _TINY)[..., None, None]
    if w is None:
        w = torch.ones((B, 1, H, W), dtype=a.dtype, device=a.device)
    w = w.expand(B, C, H, W)
    # Removing a constant per channel changes no local statistic but reduces
    # cancellation in E[x^2] - E[x]^2; it is detached because the result is
    # exactly invariant to it.
    a = a - _wmean(a, w).detach()[..., None, None]
    b = b - _wmean(b, w).detach()[..., None, None]
    wa, wb = w * a, w * b
    stack = torch.stack([w, wa, wb, wa * a, wb * b, wa * b], dim=2)  # (B, C, 6, H, W)
    pooled = F.avg_pool2d(stack.reshape(B, C * 6, H, W), kernel_size=(ky, kx), stride=1,
                          padding=(ky // 2, kx // 2), count_include_pad=True)
    pooled = pooled.reshape(B, C, 6, H, W)
    sw, sa, sb, saa, sbb, sab = pooled.unbind(dim=2)
    den = torch.where(sw > 0, sw, torch.ones_like(sw))
    ma, mb = sa / den, sb / den
    va = (saa / den - ma * ma).clamp_min(0.0)
    vb = (sbb / den - mb * mb).clamp_min(0.0)
    cov = sab / den - ma * mb
    cc = cov / torch.sqrt((va + ea) * (vb + eb))
    return _channel_mean((cc * w).sum(dim=(-2, -1)) / w.sum(dim=(-2, -1)), channel_weights)


def lncc(a: Tensor, b: Tensor, window: Window = 9, mask: Optional[Tensor] = None,
         eps: float = 1e-5, channel_weights: Optional[Sequence[float]] = None) -> Tensor:
    """Local NCC loss ``1 - mean local NCC`` per batch item, ``(B,)``; 0 for
    identical textured images.  See :func:`lncc_similarity`.

    >>> a = torch.rand(1, 1, 12, 12, generator=torch.Generator().manual_seed(1))
    >>> round(float(lncc(a, a, window=(3, 5))), 3)
    0.0
    """
    return 1.0 - lncc_similarity(a, b, window=window, mask=mask, eps=eps, channel_weights=channel_weights)
