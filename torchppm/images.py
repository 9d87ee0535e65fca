"""Image tensors at the public edge: promotion to ``(B, C, H, W)``, reading and writing files."""
from __future__ import annotations

import os
from typing import Any, Tuple

import numpy as np
import torch

__all__ = ["as_image_batch", "read_image", "write_image"]


def as_image_batch(image: Any, name: str = "image", dtype: torch.dtype = None) -> Tuple[torch.Tensor, int]:
    """Promote ``(H, W)``, ``(C, H, W)`` or ``(B, C, H, W)`` (tensor or array) to ``(B, C, H, W)``.

    Returns the tensor and the original number of dimensions. Rejects NaN/inf.

    >>> t, nd = as_image_batch(np.zeros((4, 5)))
    >>> tuple(t.shape), nd, t.dtype
    ((1, 1, 4, 5), 2, torch.float64)
    """
    t = image if isinstance(image, torch.Tensor) else torch.as_tensor(np.asarray(image))
    if t.dtype == torch.bool:
        t = t.to(torch.float32)
    if not t.is_floating_point():
        t = t.to(torch.float32)
    if dtype is not None:
        t = t.to(dtype)
    nd = t.ndim
    if nd == 2:
        t = t[None, None]
    elif nd == 3:
        t = t[None]
    elif nd != 4:
        raise ValueError(f"{name}: expected (H, W), (C, H, W) or (B, C, H, W), got shape {tuple(t.shape)}")
    if min(t.shape[-2:]) < 2:
        raise ValueError(f"{name}: image must be at least 2x2 pixels, got {tuple(t.shape[-2:])}")
    if not bool(torch.isfinite(t).all()):
        raise ValueError(f"{name}: contains NaN or inf pixels")
    return t, nd


def read_image(path: str) -> torch.Tensor:
    """Read an image file as ``(C, H, W)`` float32 in ``[0, 1]`` (grey images get ``C = 1``).

    >>> import tempfile
    >>> p = os.path.join(tempfile.mkdtemp(), "a.png"); write_image(p, torch.full((1, 4, 6), 0.5))
    >>> img = read_image(p)
    >>> tuple(img.shape), round(float(img.max()), 3)
    ((1, 4, 6), 0.502)
    """
    from skimage import io, util

    if not os.path.isfile(path):
        raise ValueError(f"image: no such file {path!r}")
    try:
        arr = io.imread(path)
    except Exception as exc:
        raise ValueError(f"image: cannot read {path!r}: {exc}") from exc
    arr = util.img_as_float32(arr)
    if arr.ndim == 2:
        arr = arr[None]
    elif arr.ndim == 3:
        arr = np.moveaxis(arr, -1, 0)
    else:
        raise ValueError(f"image: unsupported array shape {arr.shape} in {path!r}")
    return torch.from_numpy(np.ascontiguousarray(arr))


def write_image(path: str, image: torch.Tensor) -> None:
    """Write ``(C, H, W)`` / ``(H, W)`` float in ``[0, 1]`` as an 8-bit image (PNG by extension).

    >>> import tempfile
    >>> p = os.path.join(tempfile.mkdtemp(), "sub", "b.png")  # folders are created
    >>> write_image(p, torch.rand(3, 4, 4, generator=torch.Generator().manual_seed(0))); os.path.isfile(p)
    True
    """
    from skimage import io

    t = image.detach().cpu().float()
    if t.ndim == 4:
        t = t[0]
    if t.ndim == 3:
        t = t[0] if t.shape[0] == 1 else t.permute(1, 2, 0)
    arr = (t.clamp(0, 1).numpy() * 255.0 + 0.5).astype(np.uint8)
    d = os.path.dirname(os.path.abspath(path))
    os.makedirs(d, exist_ok=True)
    tmp = path + ".tmp" + os.path.splitext(path)[1]
    io.imsave(tmp, arr, check_contrast=False)
    os.replace(tmp, path)
