"""Mutual information with Parzen-window joint histograms (:mod:`torchppm.metrics`)."""
from __future__ import annotations

import math
from typing import Any, Optional, Sequence, Tuple

import torch
from torch import Tensor

from .._checks import check_choice, check_int, check_positive
from ._common import _channel_mean, _masked_range, _prepare

__all__ = ["mi_memberships", "mi_similarity", "mutual_information"]


_LOG_EPS = 1e-12  # added inside the logs of the entropy terms
#: Gaussian Parzen weights below this are 0 (no subnormal products in the joint histogram)
_PARZEN_CUT = 1e-15
_PARZEN_LOG_CUT = math.log(_PARZEN_CUT)


def _check_sigma(sigma: Any) -> Optional[float]:
    return None if sigma is None else check_positive(sigma, "sigma")


_KERNELS = ("gaussian", "bspline")


# --------------------------------------------------------------------------- MI
def _normalise01(x: Tensor, w: Optional[Tensor]) -> Tensor:
    """Min-max normalise each (batch, channel) to [0, 1] over the selected pixels."""
    lo, hi = (t[..., None, None] for t in _masked_range(x, w))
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
    return _mi_core(a, b, w, bins, sigma, kernel, channel_weights, b_memberships)


def _mi_core(a: Tensor, b: Tensor, w: Optional[Tensor], bins: int = 32, sigma: Optional[float] = None,
             kernel: str = "gaussian", channel_weights: Optional[Sequence[float]] = None,
             b_memberships: Optional[Tensor] = None) -> Tensor:
    """:func:`mi_similarity` of checked inputs (``a, b (B, C, H, W)`` of one dtype and device,
    ``w`` ``None`` or non-negative weights broadcastable to them with a positive sum)."""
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


def _mi_unchecked(a: Tensor, b: Tensor, bins: int = 32, mask: Optional[Tensor] = None,
                  sigma: Optional[float] = None, kernel: str = "gaussian",
                  channel_weights: Optional[Sequence[float]] = None,
                  b_memberships: Optional[Tensor] = None) -> Tensor:
    """:func:`mutual_information` without the input checks (see :func:`torchppm.metrics.unchecked`)."""
    return -_mi_core(a, b, mask, bins, sigma, kernel, channel_weights, b_memberships)
