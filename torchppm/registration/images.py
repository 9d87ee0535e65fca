"""The images, masks and metric of a registration, as the loop uses them.

* :func:`image_pair`: the fixed and moving images as one ``(B, C, H, W)`` batch pair;
* :func:`as_mask`: a mask argument as float32 4D weights;
* :func:`metric_function`: the metric by name with its extra arguments bound (checked);
* :func:`on_policy_threads`: a registration's set-up (checks, pyramids, the affine stage) on the
  thread policy's count, as its steps and its result are.

Shape checks against the images are in :mod:`.validation`.
"""
from __future__ import annotations

import functools
import inspect
from typing import Any, Callable, Dict, Optional, Tuple

import numpy as np
import torch

from .._threads import GAUSS_NEWTON_WORK, choose_threads, torch_threads
from ..images import as_image_batch
from ..metrics import get_metric
from .validation import check_image, check_mask_shape

__all__ = ["registration_masks", "image_pair", "as_mask", "metric_function", "on_policy_threads"]


def on_policy_threads(init: Callable[..., None]) -> Callable[..., None]:
    """Run a registration's ``__init__`` (arguments ``fixed``, ``threads``, ``init`` among them) in
    a :func:`~torchppm._threads.torch_threads` block of :func:`~torchppm._threads.choose_threads`'s
    count for the fixed image's pixels (an explicit ``threads`` wins; the work of Gauss-Newton
    steps when an affine stage runs). Under torch's own count, on the 2-core machine with both
    cores busy, one check of a 256^2 image took 40 ms on two threads (``isfinite``; 0.16 ms on
    one); with one other busy process the affine stage's set-up of ``misaligned`` 0.34 s
    against 0.31 s.

    >>> class Toy:
    ...     @on_policy_threads
    ...     def __init__(self, fixed, threads=None, init="none"):
    ...         self.seen = torch.get_num_threads()
    >>> Toy(torch.zeros(8, 8), threads=3).seen, Toy(torch.zeros(8, 8)).seen
    (3, 1)
    """
    sig = inspect.signature(init)

    @functools.wraps(init)
    def wrapper(self: Any, *args: Any, **kwargs: Any) -> None:
        arg = sig.bind_partial(self, *args, **kwargs).arguments
        shape = tuple(np.shape(arg["fixed"])) if hasattr(arg.get("fixed"), "shape") else ()
        pixels = (shape[0] if len(shape) == 4 else 1) * int(np.prod(shape[-2:])) if len(shape) >= 2 else 0
        start = arg.get("init", "none")
        work = 1.0 if isinstance(start, str) and start.strip().lower() == "none" else GAUSS_NEWTON_WORK
        with torch_threads(choose_threads(pixels, arg.get("threads"), per_pixel=work)):
            init(self, *args, **kwargs)

    return wrapper


def image_pair(fixed: Any, moving: Any) -> Tuple[torch.Tensor, torch.Tensor]:
    """``(B, C, H, W)`` fixed and moving images of one shape (a batch of 1 is broadcast),
    detached from any autograd graph; constant images are refused.

    >>> fx, mv = image_pair(torch.rand(8, 8), torch.rand(3, 1, 8, 8))
    >>> fx.shape, mv.shape
    (torch.Size([3, 1, 8, 8]), torch.Size([3, 1, 8, 8]))
    """
    fx, _ = as_image_batch(check_image(fixed, "fixed"), "fixed")
    mv, _ = as_image_batch(check_image(moving, "moving"), "moving")
    if fx.shape[-2:] != mv.shape[-2:]:
        raise ValueError(f"moving: shape {tuple(mv.shape)} does not match fixed {tuple(fx.shape)}: the two images "
                         "are registered on one pixel grid; resample the moving image onto the fixed image's "
                         "first (torchppm.resample.onto_fixed_grid with their geometry, as torchppm register "
                         "does, or SimpleITK.Resample(moving, fixed))")
    if fx.shape[1] != mv.shape[1]:
        raise ValueError(f"moving: {mv.shape[1]} channels where fixed has {fx.shape[1]} (shapes {tuple(mv.shape)} "
                         f"and {tuple(fx.shape)}); convert one, e.g. to grey by its mean over channels")
    if fx.shape[0] != mv.shape[0]:
        if fx.shape[0] == 1:
            fx = fx.expand(mv.shape[0], -1, -1, -1)
        elif mv.shape[0] == 1:
            mv = mv.expand(fx.shape[0], -1, -1, -1)
        else:
            raise ValueError(f"moving: batch {mv.shape[0]} does not match fixed batch {fx.shape[0]}")
    for name, im in (("fixed", fx), ("moving", mv)):
        spread = im.flatten(1).amax(1) - im.flatten(1).amin(1)
        if bool((spread <= 1e-8).any()):
            raise ValueError(f"{name}: image is constant; the similarity (and the registration) is undefined")
    return fx, mv


def metric_function(metric: str, metric_kwargs: Optional[Dict[str, Any]]) -> Callable[..., torch.Tensor]:
    """The metric function, with ``metric_kwargs`` (checked against its signature, and their
    values by one call on a small image pair) bound.

    >>> metric_function("mi", {"bins": 48}).keywords
    {'bins': 48}
    """
    fn = get_metric(metric)
    if metric_kwargs is None:
        return fn
    if not isinstance(metric_kwargs, dict):
        raise TypeError(f"metric_kwargs: expected a dict, got {type(metric_kwargs).__name__}")
    if metric_kwargs:  # e.g. {"bins": 48} for "mi", {"window": 7} for "lncc"
        known = set(inspect.signature(fn).parameters) - {"a", "b", "mask"}
        bad = sorted(set(metric_kwargs) - known)
        if bad:
            raise ValueError(f"metric_kwargs: {bad} are not arguments of the {metric!r} metric "
                             f"(known: {sorted(known)})")
        fn = functools.partial(fn, **dict(metric_kwargs))
        # their values are checked here, once: the registration's loop calls the metric without
        # its input checks (:func:`torchppm.metrics.unchecked`)
        probe = torch.linspace(0.0, 1.0, 64, dtype=torch.float64).reshape(1, 1, 8, 8)
        fn(probe, probe.flip(-1))
    return fn


def as_mask(mask: Any, name: str = "mask") -> torch.Tensor:
    """``(H, W)`` / ``(C, H, W)`` / ``(B, 1, H, W)`` weights (bool or numbers) -> float32 4D
    (``name``: the argument, for the error messages).

    >>> as_mask(np.ones((4, 5), bool)).shape
    torch.Size([1, 1, 4, 5])
    """
    m = torch.as_tensor(np.asarray(mask) if not isinstance(mask, torch.Tensor) else mask).float()
    if not bool(torch.isfinite(m).all()):
        raise ValueError(f"{name}: contains NaN or inf")
    while m.ndim < 4:
        m = m.unsqueeze(0)
    return m


def registration_masks(mask: Any, fixed_mask: Any, moving_mask: Any, image_shape: Tuple[int, ...],
                       device: torch.device, init: str) -> Tuple[Optional[torch.Tensor], Optional[torch.Tensor]]:
    """The ``(fixed, moving)`` masks of a registration as checked ``(1 | B, 1, H, W)`` float
    tensors on ``device`` (or ``None``): ``mask`` and ``fixed_mask`` are two names of one
    argument (``ValueError`` for both); with ``init="none"`` the two must overlap at the
    identity map.

    >>> f, m = registration_masks(np.ones((4, 4), bool), None, None, (1, 1, 4, 4), torch.device("cpu"), "none")
    >>> tuple(f.shape), m
    ((1, 1, 4, 4), None)
    """
    if fixed_mask is not None and mask is not None:
        raise ValueError("fixed_mask: give mask or fixed_mask (the same argument), not both")
    mask, name = (fixed_mask, "fixed_mask") if fixed_mask is not None else (mask, "mask")
    out = [None if m is None else check_mask_shape(as_mask(m, n), tuple(image_shape), n).to(device)
           for m, n in ((mask, name), (moving_mask, "moving_mask"))]
    if (out[0] is not None and out[1] is not None and init == "none"
            and not bool(((out[0] * out[1]).flatten(1) > 0).any(1).all())):
        raise ValueError("moving_mask: does not overlap the fixed mask at the start (identity map); "
                         "give an init that aligns them")
    return out[0], out[1]
