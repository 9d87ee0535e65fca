"""Maps as sampling fields: ``grid_sample`` / kornia, and image warping.

The only place where model coordinates become ``grid_sample`` coordinates
(``align_corners=True``: -1 and +1 are the centres of the corner pixels).
"""
from __future__ import annotations

from typing import Optional, Tuple

import torch
import torch.nn.functional as F

from .images import as_image_batch
from .mapping import PlanarMap

__all__ = ["warp_image", "sampling_grid", "remap_fields", "ALIGN_CORNERS"]

#: the one ``align_corners`` convention of the library
ALIGN_CORNERS = True


def sampling_grid(pmap: PlanarMap, shape: Optional[Tuple[int, int]] = None) -> torch.Tensor:
    """``(B, h, w, 2)`` normalized field ``f(x)`` at the output pixels (see :meth:`PlanarMap.sampling_grid`)."""
    return pmap.sampling_grid(shape)


def warp_image(image: torch.Tensor, pmap: PlanarMap, shape: Optional[Tuple[int, int]] = None,
               mode: str = "bilinear", padding_mode: str = "border") -> torch.Tensor:
    """Backward warp: ``out(x) = image(f(x))``.

    Args:
        image: ``(B, C, H, W)``, ``(C, H, W)`` or ``(H, W)``; ``B`` must be 1, the map's batch,
            or any ``B`` for a map of batch 1 (the one map warps every image).
        pmap: the map from output (fixed) coordinates to image (moving) coordinates.
        shape: output ``(h, w)``; default the image's.
        mode, padding_mode: as in ``torch.nn.functional.grid_sample`` (``"border"`` by default:
            samples outside the image repeat the edge; use ``"zeros"`` for transparency).
    Returns:
        ``(max(B_image, B_map), C, h, w)`` in the image's dtype.
    """
    img, _ = as_image_batch(image, "image")
    h, w = img.shape[-2:] if shape is None else shape
    grid = pmap.sampling_grid((h, w))
    B = grid.shape[0]
    if img.shape[0] not in (1, B) and B != 1:
        raise ValueError(f"image: batch {img.shape[0]} does not match the map's batch {B}")
    if img.shape[0] == 1 and B > 1:
        img = img.expand(B, -1, -1, -1)
    elif B == 1 and img.shape[0] > 1:
        grid = grid.expand(img.shape[0], -1, -1, -1)
    out = F.grid_sample(img.to(grid.dtype), grid, mode=mode, padding_mode=padding_mode,
                        align_corners=ALIGN_CORNERS)
    return out.to(img.dtype) if img.is_floating_point() else out


def remap_fields(pmap: PlanarMap, shape: Optional[Tuple[int, int]] = None,
                 dtype: Optional[torch.dtype] = None) -> Tuple[torch.Tensor, torch.Tensor]:
    """``(map_x, map_y)``, each ``(B, h, w)`` in PIXELS of the domain's image, for
    ``kornia.geometry.transform.remap(image, map_x, map_y, align_corners=True)``.

    kornia needs the maps in the image's dtype: pass ``dtype=image.dtype`` (default: the
    map's dtype, float64; the maps are computed in it and cast at the end).
    """
    h, w = pmap.domain.shape if shape is None else shape
    xs, ys = pmap.domain.grid_axes(w, h, dtype=pmap.coeffs.dtype, device=pmap.coeffs.device)
    v, _ = pmap.evaluate_grid(xs, ys, jacobian=False)
    pix = v * pmap.domain.scale
    if dtype is not None:
        pix = pix.to(dtype)
    return pix[..., 0], pix[..., 1]
