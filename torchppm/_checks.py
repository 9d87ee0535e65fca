"""Input validation shared by the public functions (clear ``ValueError`` s naming the argument)."""
from __future__ import annotations

from typing import Any, Optional

import numpy as np
import torch

__all__ = [
    "as_tensor",
    "check_points",
    "check_finite",
    "check_positive",
    "check_K",
]


def as_tensor(value: Any, name: str, dtype: Optional[torch.dtype] = None,
              device: Optional[torch.device] = None) -> torch.Tensor:
    """Convert ``value`` (tensor, numpy array, sequence) to a floating tensor."""
    if isinstance(value, torch.Tensor):
        t = value
    else:
        try:
            t = torch.as_tensor(np.asarray(value))
        except Exception as exc:  # pragma: no cover - defensive
            raise ValueError(f"{name}: cannot convert {type(value).__name__} to a tensor") from exc
    if t.dtype == torch.bool or not (t.is_floating_point() or t.dtype in (
            torch.int8, torch.int16, torch.int32, torch.int64, torch.uint8)):
        raise ValueError(f"{name}: expected a real numeric tensor, got dtype {t.dtype}")
    if dtype is not None or not t.is_floating_point():
        t = t.to(dtype or torch.float64)
    if device is not None:
        t = t.to(device)
    return t


def check_finite(t: torch.Tensor, name: str) -> torch.Tensor:
    """Raise ``ValueError`` if ``t`` holds NaN or inf."""
    if t.is_floating_point() and t.numel():
        # one reduction first (cheap); the element-wise test only when the sum is not finite
        with torch.no_grad():
            s = t.detach().sum()
        if not bool(torch.isfinite(s)) and not bool(torch.isfinite(t.detach()).all()):
            raise ValueError(f"{name}: contains NaN or inf values")
    return t


def check_points(points: Any, name: str = "points", dtype: Optional[torch.dtype] = torch.float64,
                 device: Optional[torch.device] = None, allow_batch: bool = True) -> torch.Tensor:
    """Validate points ``(N, 2)`` or ``(B, N, 2)`` in (x, y) order and return a tensor."""
    t = as_tensor(points, name, dtype=dtype, device=device)
    ok = (t.ndim == 2 or (allow_batch and t.ndim == 3)) and t.shape[-1] == 2
    if not ok:
        want = "(N, 2) or (B, N, 2)" if allow_batch else "(N, 2)"
        raise ValueError(f"{name}: expected shape {want} in (x, y) order, got {tuple(t.shape)}")
    return check_finite(t, name)


def check_positive(value: Any, name: str) -> float:
    """A finite, strictly positive scalar."""
    try:
        v = float(value)
    except Exception as exc:
        raise ValueError(f"{name}: expected a positive number, got {value!r}") from exc
    if not np.isfinite(v) or v <= 0:
        raise ValueError(f"{name}: must be finite and > 0, got {value!r}")
    return v


def check_K(K: Any, name: str = "K") -> float:
    """A distortion bound: finite and ``>= 1``."""
    try:
        v = float(K)
    except Exception as exc:
        raise ValueError(f"{name}: expected a number >= 1, got {K!r}") from exc
    if not np.isfinite(v) or v < 1.0:
        raise ValueError(f"{name}: a distortion bound must be finite and >= 1, got {K!r}")
    return v
