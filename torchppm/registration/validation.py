"""Checks at the public edge of registration: images, masks, certificate options, resources.

Everything here runs before the first iteration, so a wrong argument fails at once with a
message naming it (``TypeError`` for a wrong type, ``ValueError`` for a wrong value), and a
run that cannot fit in memory, or that asks for pyramid levels the image does not have, is
refused or clamped up front instead of failing (or repeating the same level) hours later.
"""
from __future__ import annotations

import inspect
import logging
import math
import os
from typing import Any, Dict, Optional, Tuple

import numpy as np
import torch

from .._checks import check_int

__all__ = ["check_image", "check_mask_shape", "check_certify_kwargs", "clamp_levels", "check_memory",
           "memory_estimate", "intensity_scale", "MIN_LEVEL_SIDE"]

log = logging.getLogger(__name__)

#: the coarsest pyramid level keeps at least this many pixels per side (as the level schedule)
MIN_LEVEL_SIDE = 8


def check_image(value: Any, name: str) -> Any:
    """An image argument: a real tensor or array (``TypeError`` for ``None``, a path string,
    complex or non-numeric data), detached from any autograd graph (registration
    differentiates with respect to the map, never through the images).

    >>> check_image(torch.ones(2, 2, requires_grad=True), "fixed").requires_grad
    False
    >>> try:
    ...     check_image("fixed.png", "fixed")
    ... except TypeError as e:
    ...     print(str(e)[:40])
    fixed: expected an image tensor or array
    """
    if value is None or isinstance(value, (str, bytes, os.PathLike)):
        hint = " (read files with torchppm.images.read_image)" if value is not None else ""
        raise TypeError(f"{name}: expected an image tensor or array, got {type(value).__name__}{hint}")
    if isinstance(value, torch.Tensor):
        t = value.detach()
    else:
        try:
            t = torch.as_tensor(np.asarray(value))
        except Exception as exc:
            raise TypeError(f"{name}: expected an image tensor or array, got {type(value).__name__}") from exc
    if t.is_complex() or not (t.is_floating_point() or t.dtype in (
            torch.bool, torch.uint8, torch.int8, torch.int16, torch.int32, torch.int64)):
        raise TypeError(f"{name}: expected real pixel values, got dtype {t.dtype}")
    return t


def check_mask_shape(mask: torch.Tensor, image_shape: Tuple[int, ...], name: str = "mask") -> torch.Tensor:
    """``mask: (1 | B, 1, H, W)`` against images ``(B, C, H, W)``: same ``H, W``, one channel,
    batch 1 or ``B``; weights ``>= 0`` that are not all zero.

    >>> tuple(check_mask_shape(torch.ones(1, 1, 4, 4), (2, 3, 4, 4)).shape)
    (1, 1, 4, 4)
    """
    B, _, H, W = image_shape
    if mask.ndim != 4 or mask.shape[1] != 1 or tuple(mask.shape[-2:]) != (H, W) or mask.shape[0] not in (1, B):
        raise ValueError(f"{name}: expected shape ({H}, {W}) or ({B}, 1, {H}, {W}) like the images, "
                         f"got {tuple(mask.shape)}")
    if bool((mask < 0).any()):
        raise ValueError(f"{name}: weights must be >= 0")
    if not bool((mask.flatten(1) > 0).any(1).all()):
        raise ValueError(f"{name}: selects no pixel")
    return mask


def check_certify_kwargs(kwargs: Optional[Dict[str, Any]]) -> Dict[str, Any]:
    """``certify_kwargs`` of registration: a dict of arguments of
    :func:`torchppm.certificate.certify` other than the map and those registration sets.

    >>> check_certify_kwargs({"h": 0.01})
    {'h': 0.01}
    """
    if kwargs is None:
        return {}
    if not isinstance(kwargs, dict):
        raise TypeError(f"certify_kwargs: expected a dict, got {type(kwargs).__name__}")
    from ..certificate import certify

    known = set(inspect.signature(certify).parameters) - {"pmap", "domain"}
    bad = sorted(str(k) for k in kwargs if k not in known)
    if bad:
        raise ValueError(f"certify_kwargs: {bad} are not arguments of torchppm.certificate.certify "
                         f"(known: {sorted(known)})")
    return dict(kwargs)


def clamp_levels(levels: int, height: int, width: int) -> int:
    """``levels`` pyramid levels, clamped (with a logged warning) to those the image has: each
    level halves the resolution, and a level whose shorter side would fall below
    :data:`MIN_LEVEL_SIDE` pixels would repeat the coarsest one.

    >>> clamp_levels(3, 256, 256), clamp_levels(20, 64, 64)
    (3, 4)
    """
    levels = check_int(levels, "levels", lo=1)
    side = min(int(height), int(width))
    most = 1
    while most < levels and int(round((side - 1) / 2 ** most)) + 1 >= MIN_LEVEL_SIDE:
        most += 1
    if most < levels:
        log.warning("levels: %d pyramid levels requested, but a %dx%d image has %d (the coarsest keeps at "
                    "least %d pixels per side); using %d", levels, height, width, most, MIN_LEVEL_SIDE, most)
    return most


def memory_estimate(n: int) -> int:
    """Bytes of the dense ``(n + 3) x (n + 3)`` float64 forms of one level with ``n`` basis
    functions (the bending form of the loss, the L2 form of the projection and their
    temporaries: about four such matrices).

    >>> memory_estimate(19 * 19) / 2 ** 20 < 5
    True
    """
    return 4 * 8 * (int(n) + 3) ** 2


def _available_bytes() -> Optional[int]:
    try:
        return int(os.sysconf("SC_AVPHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
    except (AttributeError, ValueError, OSError):
        return None


def check_memory(n: int, grid: int, available: Optional[int] = None) -> None:
    """Refuse (``ValueError``) a control grid whose level forms (:func:`memory_estimate`) would
    not fit in half the available memory (``available`` bytes; default: what the OS reports).

    >>> check_memory(19 * 19, 19)
    >>> try:
    ...     check_memory(250 * 250, 250, available=8 * 2 ** 30)
    ... except ValueError as e:
    ...     print(str(e)[:44])
    grid: a 250x250 control grid needs about 116
    """
    avail = _available_bytes() if available is None else int(available)
    need = memory_estimate(n)
    if avail is not None and need > avail // 2:
        raise ValueError(f"grid: a {grid}x{grid} control grid needs about {need / 2 ** 30:.3g} GiB for the "
                         f"registration's quadratic forms, more than half of the {avail / 2 ** 30:.3g} GiB "
                         "available; use a smaller grid")


def intensity_scale(fixed: torch.Tensor) -> torch.Tensor:
    """``(B, 1, 1, 1)`` robust intensity range of the fixed images ``(B, C, H, W)``: the 1st to
    99th percentile (the full range where that is 0). SSD registration divides both images
    by it, so its loss, gradients and stopping tests are those of unit-contrast images.

    >>> round(float(intensity_scale(0.5 + 0.05 * torch.linspace(0, 1, 101).reshape(1, 1, 1, 101))), 4)
    0.049
    """
    flat = fixed.detach().flatten(1).to(torch.float64)
    step = max(1, flat.shape[1] // 1_000_000)  # torch.quantile's input limit; a subsample is plenty
    sub = flat[:, ::step]
    lo, hi = torch.quantile(sub, 0.01, dim=1), torch.quantile(sub, 0.99, dim=1)
    r = hi - lo
    full = flat.amax(1) - flat.amin(1)
    r = torch.where(r > 0, r, full)
    if not bool((r > 0).all()) or not all(math.isfinite(float(v)) for v in r):
        raise ValueError("fixed: image is constant; the similarity (and the registration) is undefined")
    return r.reshape(-1, 1, 1, 1).to(fixed.dtype)
