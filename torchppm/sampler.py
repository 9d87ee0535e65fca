"""``grid_sample`` of one image on all of torch's threads (:func:`sample`), and the library's
``align_corners`` convention (:data:`ALIGN_CORNERS`).

The registration loss, its Gauss-Newton pixel terms, the result's warp and
:func:`torchppm.warp.warp_image` sample through :func:`sample`; the batched, differentiable
paths of training pipelines (:func:`torchppm.warp.warp_with_coeffs`, the augmentations) call
``grid_sample`` with :data:`ALIGN_CORNERS` directly (a batch is parallel there already, and
they stay traceable by ``torch.compile``). The fields themselves are built in
:mod:`torchppm.warp`.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

__all__ = ["ALIGN_CORNERS", "SPLIT_PIXELS", "sample"]

#: the one ``align_corners`` convention of the library
ALIGN_CORNERS = True

#: :func:`sample` spreads a single image's field of at least this many points over torch's threads
SPLIT_PIXELS = 4096


def sample(image: torch.Tensor, grid: torch.Tensor, mode: str = "bilinear",
           padding_mode: str = "border") -> torch.Tensor:
    """``grid_sample(image, grid, mode, padding_mode, align_corners=True)``, its work spread
    over torch's intra-op threads where torch's CPU kernel would run on one.

    The CPU kernel of ``grid_sample`` (forward and backward) parallelises over the batch only, so
    one image's field runs on one thread however many torch has. For a batch of one on the CPU,
    with an image that needs no gradient and a field of at least :data:`SPLIT_PIXELS` points, the
    field's rows are cut into as many equal bands as threads (the last rows repeated to fill the
    last band) and sampled as a batch of bands from the same image (a view): every output point
    and every gradient of the field is computed as before, to the bit, on all threads (256 x 256
    bicubic forward + backward on 2 threads: 1.22 -> 0.64 ms).

    Args:
        image: ``(N, C, H, W)``; grid: ``(N, h, w, 2)`` normalised (``align_corners=True``); a
            volume ``(N, C, D, H, W)`` with ``(N, d, h, w, 3)`` is ``grid_sample``'s own call.
        mode, padding_mode: as in ``torch.nn.functional.grid_sample``.
    Returns:
        ``(N, C, h, w)``, differentiable as ``grid_sample`` is.

    >>> img = torch.rand(1, 1, 8, 8, generator=torch.Generator().manual_seed(0))
    >>> g = torch.rand(1, 65, 65, 2, generator=torch.Generator().manual_seed(1)) * 2 - 1
    >>> ref = F.grid_sample(img, g, mode="bicubic", padding_mode="border", align_corners=True)
    >>> torch.equal(sample(img, g, "bicubic"), ref)
    True
    """
    k = torch.get_num_threads()
    h, w = (grid.shape[1], grid.shape[2]) if grid.ndim == 4 else (0, 0)   # (volumes: torch's own call)
    if (k < 2 or grid.shape[0] != 1 or image.shape[0] != 1 or image.requires_grad or grid.device.type != "cpu"
            or h < 2 or h * w < SPLIT_PIXELS):
        return F.grid_sample(image, grid, mode=mode, padding_mode=padding_mode, align_corners=ALIGN_CORNERS)
    k = min(k, h)
    rows = -(-h // k)   # rows per band
    g = grid if rows * k == h else torch.cat([grid, grid[:, -1:].expand(1, rows * k - h, w, 2)], 1)
    out = F.grid_sample(image.expand(k, -1, -1, -1), g.reshape(k, rows, w, 2), mode=mode,
                        padding_mode=padding_mode, align_corners=ALIGN_CORNERS)   # (k, C, rows, w)
    C = out.shape[1]
    return out.transpose(0, 1).reshape(1, C, rows * k, w)[:, :, :h]
