"""Differentiable image similarity measures for registration.

Every functional metric takes two images ``a`` and ``b`` of shape ``(B, C, H, W)``
(``(C, H, W)`` and ``(H, W)`` are promoted to a batch of one) and returns a
per-batch **loss to minimise** of shape ``(B,)``:

- :func:`ssd`: mean squared difference; 0 for identical images.
- :func:`ncc`: ``1 - NCC`` in ``[0, 2]``; 0 for a perfect (positive affine)
  intensity match, 1 for uncorrelated or constant images, 2 for inverted ones.
- :func:`lncc`: ``1 - mean local NCC`` in ``[0, 2]``; about 0 for identical
  textured images.
- :func:`mutual_information`: ``-MI`` in nats (``<= 0``); smaller is better,
  and ``b = a`` and ``b = 1 - a`` give exactly the same value.

The raw similarities (larger is better) are available as :func:`ncc_similarity`,
:func:`lncc_similarity` and :func:`mi_similarity`.

Multi-channel images are handled channel by channel: the statistic is computed
per channel and averaged over channels, with equal weights or with
``channel_weights`` (``C`` non-negative numbers, normalised to sum 1; e.g. to
favour one stain or colour channel).

Intensity scale: NCC, LNCC and MI are invariant to a global ``a -> s a + t``
(``s > 0``; MI also ``s < 0``): the ``eps`` of NCC and LNCC is relative, in units
of each image's squared intensity range over the selected pixels, and MI
normalises each image to its range. SSD is in squared intensity units and is
*not* invariant; :func:`torchppm.register.register` therefore divides both images
by the fixed image's robust range before using it.

An optional ``mask`` weights pixels: bool or non-negative float of shape
``(H, W)``, ``(B, H, W)``, ``(B, 1, H, W)`` or ``(B, C, H, W)`` (a batch size of
1 broadcasts).  Pixels of weight 0 do not influence the result at all.

>>> a = torch.rand(1, 1, 16, 16, generator=torch.Generator().manual_seed(0))
>>> float(ssd(a, a)), round(float(ncc(a, 2 * a + 1)), 6)
(0.0, 0.0)
"""
from __future__ import annotations

import logging
import math
from typing import Any, Callable, Dict, Optional, Sequence, Tuple, Union

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from torchppm._checks import as_tensor, check_choice, check_finite, check_int, check_positive

__all__ = [
    "ssd",
    "ncc",
    "ncc_similarity",
    "lncc",
    "lncc_similarity",
    "mutual_information",
    "mi_similarity",
    "mi_memberships",
    "SSD",
    "NCC",
    "LocalNCC",
    "MutualInformation",
    "get_metric",
]

logger = logging.getLogger(__name__)

Window = Union[int, Sequence[int]]

_LOG_EPS = 1e-12  # added inside the logs of the entropy terms
#: Gaussian Parzen weights below this are 0 (no subnormal products in the joint histogram)
_PARZEN_CUT = 1e-15
_PARZEN_LOG_CUT = math.log(_PARZEN_CUT)


# --------------------------------------------------------------------------- checks
def _as_image(x: Any, name: str) -> Tensor:
    t = as_tensor(x, name)
    if t.ndim == 2:
        t = t[None, None]
    elif t.ndim == 3:
        t = t[None]
    elif t.ndim != 4:
        raise ValueError(f"{name}: expected shape (H, W), (C, H, W) or (B, C, H, W), "
                         f"got {tuple(t.shape)}")
    if t.numel() == 0:
        raise ValueError(f"{name}: empty image of shape {tuple(t.shape)}")
    return check_finite(t, name)


def _as_mask(mask: Any, ref: Tensor) -> Optional[Tensor]:
    """Return ``None`` or non-negative float weights broadcastable to ``ref`` (B, C', H, W)."""
    if mask is None:
        return None
    if not isinstance(mask, Tensor):
        mask = torch.as_tensor(np.asarray(mask))
    shape = tuple(mask.shape)
    m = mask if mask.dtype == torch.bool else as_tensor(mask, "mask")
    m = m.to(ref.dtype)
    B, C, H, W = ref.shape
    if m.ndim == 2:
        m = m[None, None]
    elif m.ndim == 3:
        m = m[:, None]
    elif m.ndim != 4:
        raise ValueError(f"mask: expected shape (H, W), (B, H, W), (B, 1, H, W) or (B, C, H, W), "
                         f"got {shape}")
    if (tuple(m.shape[-2:]) != (H, W) or m.shape[0] not in (1, B) or m.shape[1] not in (1, C)):
        raise ValueError(f"mask: shape {shape} does not match images of shape "
                         f"{tuple(ref.shape)}")
    m = m.to(ref.device)
    check_finite(m, "mask")
    if bool((m < 0).any()):
        raise ValueError("mask: weights must be >= 0")
    m = m.expand(B, m.shape[1], H, W)
    if not bool((m.sum(dim=(-2, -1)) > 0).all()):
        raise ValueError("mask: selects no pixel for at least one batch item / channel")
    return m


def _prepare(a: Any, b: Any, mask: Any) -> Tuple[Tensor, Tensor, Optional[Tensor]]:
    a = _as_image(a, "a")
    b = _as_image(b, "b")
    if a.shape != b.shape:
        raise ValueError(f"a, b: shapes differ after promotion to (B, C, H, W): "
                         f"{tuple(a.shape)} vs {tuple(b.shape)}")
    if a.device != b.device:
        raise ValueError(f"a, b: on different devices ({a.device} vs {b.device})")
    dtype = torch.promote_types(a.dtype, b.dtype)
    a, b = a.to(dtype), b.to(dtype)
    return a, b, _as_mask(mask, a)


def _check_window(window: Any) -> Tuple[int, int]:
    """An odd box size ``k`` or a pair ``(wy, wx)`` of odd sizes (``>= 1``)."""
    if isinstance(window, (tuple, list)):
        if len(window) != 2:
            raise ValueError(f"window: expected an odd int or a pair (wy, wx) of odd ints, got {window!r}")
        ks = (check_int(window[0], "window", lo=1), check_int(window[1], "window", lo=1))
    else:
        k = check_int(window, "window", lo=1)
        ks = (k, k)
    if any(k % 2 == 0 for k in ks):
        raise ValueError(f"window: sizes must be odd and >= 1, got {window!r}")
    return ks


def _check_sigma(sigma: Any) -> Optional[float]:
    return None if sigma is None else check_positive(sigma, "sigma")


_KERNELS = ("gaussian", "bspline")


# --------------------------------------------------------------------------- helpers
def _channel_mean(x: Tensor, weights: Optional[Any]) -> Tensor:
    """``(B, C) -> (B,)``: the mean over channels, or the ``weights``-weighted one."""
    if weights is None:
        return x.mean(dim=1)
    return (x * _check_channel_weights(weights, x.shape[1]).to(x)).sum(dim=1)


def _check_channel_weights(weights: Any, channels: int) -> Tensor:
    """``(C,)`` float64 channel weights summing to 1 from ``C`` non-negative numbers."""
    if isinstance(weights, (str, bytes)) or not isinstance(weights, (Sequence, np.ndarray, Tensor)):
        raise TypeError(f"channel_weights: expected {channels} numbers, got {type(weights).__name__}")
    w = as_tensor(weights, "channel_weights", dtype=torch.float64).reshape(-1)
    if w.numel() != channels:
        raise ValueError(f"channel_weights: expected {channels} weights (one per channel), got {w.numel()}")
    check_finite(w, "channel_weights")
    if bool((w < 0).any()) or not bool((w > 0).any()):
        raise ValueError("channel_weights: weights must be >= 0 and not all 0")
    return w / w.sum()


def _range2(x: Tensor, w: Optional[Tensor]) -> Tensor:
    """Squared intensity range ``(max - min)^2`` of each (batch, channel) over the selected
    pixels, ``(B, C)``: the unit of the relative ``eps`` of NCC and LNCC."""
    if w is None:
        lo, hi = x.amin(dim=(-2, -1)), x.amax(dim=(-2, -1))
    else:
        sel = w.detach().expand_as(x) > 0
        inf = torch.full_like(x, float("inf"))
        lo = torch.where(sel, x, inf).amin(dim=(-2, -1))
        hi = torch.where(sel, x, -inf).amax(dim=(-2, -1))
    return (hi - lo) ** 2


#: added to the relative eps terms: keeps a constant image (range 0) at 0 / tiny = 0
_TINY = 1e-30


def _wmean(x: Tensor, w: Optional[Tensor]) -> Tensor:
    """Weighted mean over (H, W): ``(B, C, H, W) -> (B, C)``."""
    if w is None:
        return x.mean(dim=(-2, -1))
    w = w.expand_as(x)
    return (x * w).sum(dim=(-2, -1)) / w.sum(dim=(-2, -1))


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
    return _channel_mean(_wmean((a - b) ** 2, w), channel_weights)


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
    da = a - _wmean(a, w)[..., None, None]
    db = b - _wmean(b, w)[..., None, None]
    va = _wmean(da * da, w) + eps * _range2(a, w) + _TINY
    vb = _wmean(db * db, w) + eps * _range2(b, w) + _TINY
    cov = _wmean(da * db, w)
    r = cov / torch.sqrt(va * vb)
    return _channel_mean(r, channel_weights)


def ncc(a: Tensor, b: Tensor, mask: Optional[Tensor] = None, eps: float = 1e-8,
        channel_weights: Optional[Sequence[float]] = None) -> Tensor:
    """NCC loss ``1 - NCC`` per batch item, ``(B,)``: 0 for a perfect (affine
    intensity) match, 1 for uncorrelated or constant images, 2 for ``b = -a``.
    See :func:`ncc_similarity`.

    >>> float(ncc(torch.ones(4, 4), torch.arange(16.0).reshape(4, 4)))  # a constant image
    1.0
    """
    return 1.0 - ncc_similarity(a, b, mask=mask, eps=eps, channel_weights=channel_weights)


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


# --------------------------------------------------------------------------- MI
def _normalise01(x: Tensor, w: Optional[Tensor]) -> Tensor:
    """Min-max normalise each (batch, channel) to [0, 1] over the selected pixels."""
    if w is None:
        lo = x.amin(dim=(-2, -1), keepdim=True)
        hi = x.amax(dim=(-2, -1), keepdim=True)
    else:
        sel = w.expand_as(x) > 0
        inf = torch.full_like(x, float("inf"))
        lo = torch.where(sel, x, inf).amin(dim=(-2, -1), keepdim=True)
        hi = torch.where(sel, x, -inf).amax(dim=(-2, -1), keepdim=True)
    rng = hi - lo
    rng = torch.where(rng > 0, rng, torch.ones_like(rng))  # constant image -> all zeros
    out = (x - lo) / rng
    if w is not None:  # masked-out pixels may lie outside [0, 1]; they have weight 0
        out = torch.where(w.expand_as(x) > 0, out, torch.zeros_like(out))
    return out


def _parzen(x: Tensor, bins: int, kernel: str, sigma: Optional[float]) -> Tensor:
    """Soft bin memberships ``(N, P) -> (N, P, bins)``, each row summing to 1."""
    spacing = 1.0 / (bins - 1)
    centres = torch.linspace(0.0, 1.0, bins, dtype=x.dtype, device=x.device)
    if kernel == "gaussian":
        s = 0.5 * spacing if sigma is None else sigma
        k = _gauss(x[..., None] - centres, s)
    else:  # cubic B-spline of width 4 bins (Mattes et al.)
        u = x[..., None] - centres
        t = (u / (spacing if sigma is None else sigma)).abs()
        k = torch.where(t < 1.0, 2.0 / 3.0 - t ** 2 + 0.5 * t ** 3,
                        torch.where(t < 2.0, (2.0 - t).clamp_min(0.0) ** 3 / 6.0,
                                    torch.zeros_like(t)))
    return k / k.sum(dim=-1, keepdim=True)


def _gauss(u: Tensor, s: float) -> Tensor:
    """``exp(-u^2 / (2 s^2))``, 0 where below :data:`_PARZEN_CUT`: the tails would be subnormal
    floats, whose arithmetic (here and in the joint histogram's matmul) is 10-40x slower on
    CPUs, for a change of the histogram below float32 rounding (``bins * _PARZEN_CUT`` a pixel)."""
    z = (u * u * (-0.5 / s ** 2)).clamp_min(_PARZEN_LOG_CUT)
    return torch.exp(z).masked_fill(z <= _PARZEN_LOG_CUT, 0.0)


def _entropy(p: Tensor, dims: Tuple[int, ...]) -> Tensor:
    return -(p * torch.log(p + _LOG_EPS)).sum(dim=dims)


def mi_memberships(b: Tensor, bins: int = 32, sigma: Optional[float] = None, kernel: str = "gaussian") -> Tensor:
    """The Parzen bin memberships of an unmasked image ``b: (B, C, H, W)`` exactly as
    :func:`mi_similarity` computes them for its second image, ``(B * C, H * W, bins)``: computed
    once, they can be passed back as its ``b_memberships`` (a fixed image reused across calls).

    >>> b = torch.rand(1, 1, 16, 16, generator=torch.Generator().manual_seed(2))
    >>> a = b ** 2
    >>> pb = mi_memberships(b, bins=8)
    >>> bool(mi_similarity(a, b, bins=8, b_memberships=pb) == mi_similarity(a, b, bins=8))
    True
    """
    bins = check_int(bins, "bins", lo=2)
    B, C, H, W = b.shape
    return _parzen(_normalise01(b, None).reshape(B * C, H * W), bins, check_choice(kernel, "kernel", _KERNELS),
                   _check_sigma(sigma))


def mi_similarity(a: Tensor, b: Tensor, bins: int = 32, mask: Optional[Tensor] = None,
                  sigma: Optional[float] = None, kernel: str = "gaussian",
                  channel_weights: Optional[Sequence[float]] = None,
                  b_memberships: Optional[Tensor] = None) -> Tensor:
    """Parzen-window mutual information ``H(a) + H(b) - H(a, b)`` in nats, ``(B,)``.

    Intensities are min-max normalised to ``[0, 1]`` per batch item and channel
    (over the masked pixels), then softly assigned to ``bins`` bins centred at
    ``k / (bins - 1)`` with a Gaussian kernel (``sigma`` in normalised
    intensity units, default half the bin spacing) or a cubic B-spline kernel
    (Mattes-style; ``sigma`` is then its scale, default one bin spacing).  The
    (weighted) joint histogram is a batched matrix product, so MI is
    differentiable w.r.t. both images.  Memory is ``O(B * C * H * W * bins)``.
    MI is invariant to any increasing or decreasing affine intensity change;
    a constant image gives MI = 0. Channels are averaged (or weighted by
    ``channel_weights``). ``b_memberships``: ``b``'s memberships from :func:`mi_memberships`
    (the caller vouches that they are ``b``'s where ``mask > 0``, under the normalisation over
    those pixels; rows of weight 0 add nothing to the joint histogram).

    >>> a = torch.rand(1, 1, 16, 16, generator=torch.Generator().manual_seed(2))
    >>> bool(mi_similarity(a, 1 - a, bins=8) == mi_similarity(a, a, bins=8))
    True
    >>> abs(float(mi_similarity(a, torch.zeros(16, 16), bins=8))) < 1e-5  # float32 rounding
    True
    """
    bins = check_int(bins, "bins", lo=2)
    sigma = _check_sigma(sigma)
    kernel = check_choice(kernel, "kernel", _KERNELS)
    a, b, w = _prepare(a, b, mask)
    B, C, H, W = a.shape
    n = B * C
    pa = _parzen(_normalise01(a, w).reshape(n, H * W), bins, kernel, sigma)
    pb = _parzen(_normalise01(b, w).reshape(n, H * W), bins, kernel, sigma) if b_memberships is None else b_memberships
    if w is None:
        pw = torch.full((n, H * W), 1.0 / (H * W), dtype=a.dtype, device=a.device)
    else:
        wf = w.expand(B, C, H, W).reshape(n, H * W)
        pw = wf / wf.sum(dim=1, keepdim=True)
    joint = torch.bmm((pa * pw[..., None]).transpose(1, 2), pb)  # (n, bins, bins), sums to 1
    mi = (_entropy(joint.sum(dim=2), (1,)) + _entropy(joint.sum(dim=1), (1,))
          - _entropy(joint, (1, 2)))
    return _channel_mean(mi.reshape(B, C), channel_weights)


def mutual_information(a: Tensor, b: Tensor, bins: int = 32, mask: Optional[Tensor] = None,
                       sigma: Optional[float] = None, kernel: str = "gaussian",
                       channel_weights: Optional[Sequence[float]] = None,
                       b_memberships: Optional[Tensor] = None) -> Tensor:
    """MI loss ``-MI`` (nats) per batch item, ``(B,)``: smaller is better.
    See :func:`mi_similarity`.

    >>> a = torch.rand(1, 1, 16, 16, generator=torch.Generator().manual_seed(2))
    >>> bool(mutual_information(a, a, bins=8, kernel="bspline") < 0)
    True
    """
    return -mi_similarity(a, b, bins=bins, mask=mask, sigma=sigma, kernel=kernel,
                          channel_weights=channel_weights, b_memberships=b_memberships)


# --------------------------------------------------------------------------- modules
_REDUCTIONS = ("mean", "sum", "none")


class _MetricModule(nn.Module):
    def __init__(self, reduction: str = "mean") -> None:
        super().__init__()
        self.reduction = check_choice(reduction, "reduction", _REDUCTIONS)

    def _reduce(self, loss: Tensor) -> Tensor:
        if self.reduction == "mean":
            return loss.mean()
        if self.reduction == "sum":
            return loss.sum()
        return loss

    def extra_repr(self) -> str:
        return f"reduction={self.reduction!r}"


class SSD(_MetricModule):
    """Module form of :func:`ssd`; ``forward(a, b, mask=None)`` returns the loss
    reduced over the batch (``reduction='mean'|'sum'|'none'``).

    >>> SSD(reduction="sum")(torch.zeros(2, 1, 2, 2), torch.ones(2, 1, 2, 2))
    tensor(2.)
    """

    def forward(self, a: Tensor, b: Tensor, mask: Optional[Tensor] = None) -> Tensor:
        return self._reduce(ssd(a, b, mask=mask))


class NCC(_MetricModule):
    """Module form of :func:`ncc` (loss ``1 - NCC``).

    >>> a = torch.arange(16.0).reshape(4, 4)
    >>> round(float(NCC()(a, a)), 6)
    0.0
    """

    def __init__(self, eps: float = 1e-8, reduction: str = "mean") -> None:
        super().__init__(reduction)
        self.eps = check_positive(eps, "eps")

    def forward(self, a: Tensor, b: Tensor, mask: Optional[Tensor] = None) -> Tensor:
        return self._reduce(ncc(a, b, mask=mask, eps=self.eps))


class LocalNCC(_MetricModule):
    """Module form of :func:`lncc` (loss ``1 - mean local NCC``).

    >>> LocalNCC(window=5)
    LocalNCC(window=(5, 5), eps=1e-05, reduction='mean')
    """

    def __init__(self, window: Window = 9, eps: float = 1e-5, reduction: str = "mean") -> None:
        super().__init__(reduction)
        self.window = _check_window(window)
        self.eps = check_positive(eps, "eps")

    def forward(self, a: Tensor, b: Tensor, mask: Optional[Tensor] = None) -> Tensor:
        return self._reduce(lncc(a, b, window=self.window, mask=mask, eps=self.eps))

    def extra_repr(self) -> str:
        return f"window={self.window}, eps={self.eps}, " + super().extra_repr()


class MutualInformation(_MetricModule):
    """Module form of :func:`mutual_information` (loss ``-MI``).

    >>> MutualInformation(bins=16)
    MutualInformation(bins=16, sigma=None, kernel='gaussian', reduction='mean')
    """

    def __init__(self, bins: int = 32, sigma: Optional[float] = None, kernel: str = "gaussian",
                 reduction: str = "mean") -> None:
        super().__init__(reduction)
        self.bins = check_int(bins, "bins", lo=2)
        self.sigma = _check_sigma(sigma)
        self.kernel = check_choice(kernel, "kernel", _KERNELS)

    def forward(self, a: Tensor, b: Tensor, mask: Optional[Tensor] = None) -> Tensor:
        return self._reduce(mutual_information(a, b, bins=self.bins, mask=mask,
                                               sigma=self.sigma, kernel=self.kernel))

    def extra_repr(self) -> str:
        return (f"bins={self.bins}, sigma={self.sigma}, kernel={self.kernel!r}, "
                + super().extra_repr())


# --------------------------------------------------------------------------- registry
_REGISTRY: Dict[str, Callable[..., Tensor]] = {
    "ssd": ssd,
    "ncc": ncc,
    "lncc": lncc,
    "mi": mutual_information,
}


def get_metric(name: str) -> Callable[..., Tensor]:
    """Functional loss for ``name`` in ``'ssd' | 'ncc' | 'lncc' | 'mi'``
    (case-insensitive); each returns a ``(B,)`` loss to minimise.

    >>> get_metric(" NCC ") is ncc
    True
    """
    if not isinstance(name, str):
        raise TypeError(f"name: expected a metric name, one of {sorted(_REGISTRY)}, got {name!r}")
    key = name.strip().lower()
    if key not in _REGISTRY:
        raise ValueError(f"name: unknown metric {name!r}; expected one of {sorted(_REGISTRY)}")
    return _REGISTRY[key]
