"""Shared input handling of the similarity measures: image and mask checks, channel weights and
averaging, masked means and intensity ranges (:mod:`torchppm.metrics`)."""
from __future__ import annotations

from typing import Any, Optional, Sequence, Tuple, Union

import numpy as np
import torch
from torch import Tensor

from .._checks import as_tensor, check_finite

__all__ = []


Window = Union[int, Sequence[int]]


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


def _masked_range(x: Tensor, w: Optional[Tensor]) -> Tuple[Tensor, Tensor]:
    """Min and max ``(B, C)`` of each (batch, channel) of ``x: (B, C, H, W)`` over the pixels
    of positive weight ``w`` (all pixels without ``w``, or when every weight is positive;
    not differentiated through ``w``)."""
    if w is not None:
        sel = w.detach() > 0
        if not bool(sel.all()):
            off = ~sel.expand_as(x)
            return x.masked_fill(off, float("inf")).amin(dim=(-2, -1)), \
                x.masked_fill(off, float("-inf")).amax(dim=(-2, -1))
    return x.amin(dim=(-2, -1)), x.amax(dim=(-2, -1))


def _extreme_split(x: Tensor, sel: Optional[Tensor], v: Tensor) -> Tensor:
    """``1/k`` at the ``k`` entries of ``x (..., P)`` equal to ``v (...)`` along the last dimension
    (among the entries ``sel``, when given): the gradient of ``amax`` / ``amin`` as torch splits
    it between ties, for the closed-form gradients of NCC and MI."""
    e = x == v[..., None]
    if sel is not None:
        e = e & sel
    e = e.to(x.dtype)
    return e / e.sum(dim=-1, keepdim=True)


def _range2(x: Tensor, w: Optional[Tensor]) -> Tensor:
    """Squared intensity range ``(max - min)^2`` of each (batch, channel) over the selected
    pixels, ``(B, C)``: the unit of the relative ``eps`` of NCC and LNCC."""
    lo, hi = _masked_range(x, w)
    return (hi - lo) ** 2


#: added to the relative eps terms: keeps a constant image (range 0) at 0 / tiny = 0
_TINY = 1e-30


def _wmean(x: Tensor, w: Optional[Tensor], wsum: Optional[Tensor] = None) -> Tensor:
    """Weighted mean over (H, W): ``(B, C, H, W) -> (B, C)``; ``wsum``: ``w``'s sum over
    (H, W) when already computed (the same number)."""
    if w is None:
        return x.mean(dim=(-2, -1))
    w = w.expand_as(x)
    return (x * w).sum(dim=(-2, -1)) / (w.sum(dim=(-2, -1)) if wsum is None else wsum)
