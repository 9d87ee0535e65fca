"""A moving image brought onto the fixed image's pixel grid in physical space (:func:`onto_fixed_grid`).

torchppm registers two images on one pixel grid, in the fixed image's physical units. A moving
image of another size, spacing or direction than the fixed one (read with its geometry,
:class:`~torchppm.images.ImageMeta`: a medical file's, or a plain image's unit pixels with the
top-left pixel at the origin) is first put on the fixed image's grid (:func:`onto_fixed_grid`):
it is resampled at the physical points of the fixed image's pixels (the physical identity,
linear interpolation), as ``SimpleITK.Resample(moving, fixed)`` does, and the pixels whose point
lies outside the moving image leave the metric (a moving mask). The registration then starts
from the physical identity and its distortion is the physical one; its map, displacement and
pixel-unit outputs refer to the fixed grid the moving image was resampled on, and the physical
outputs (ITK transforms, points in physical units) are the moving image's physical points, since
that grid carries the fixed image's geometry. Grids that differ by their origin alone (a
translation: pixel steps are the same physical steps) are registered pixel to pixel as they are,
their geometry carried to the outputs, and the registration starts from the physical identity
there too: the shift between the grids (:func:`origin_shift`) is its start map where it has no
other (:func:`onto_fixed_grid_inputs`).
"""
from __future__ import annotations

import dataclasses
import logging
from typing import Any, Optional, Tuple

import numpy as np
import torch

from ._checks import check_choice, check_int_pair
from .domain import Domain
from .images import ImageMeta, _pixel_grid
from .sampler import sample

__all__ = ["same_grid", "source_coordinates", "origin_shift", "resample_onto", "onto_fixed_grid",
           "onto_fixed_grid_inputs"]

log = logging.getLogger(__name__)


def _check_image(t: Any, name: str) -> None:
    """A ``(C, h, w)`` floating-point tensor of at least 2 x 2 pixels."""
    if not isinstance(t, torch.Tensor) or not t.is_floating_point():
        raise TypeError(f"{name}: expected a floating-point tensor, got {type(t).__name__}")
    if t.ndim != 3 or min(t.shape[-2:]) < 2:
        raise ValueError(f"{name}: expected a (C, h, w) image of at least 2 x 2 pixels, got shape {tuple(t.shape)}")


def same_grid(shape_a: Tuple[int, int], meta_a: ImageMeta, shape_b: Tuple[int, int], meta_b: ImageMeta,
              tol: float = 1e-9) -> bool:
    """Whether two ``(H, W)`` pixel grids with their geometry are the same (spacing, origin and
    direction equal to ``tol`` relative to the spacing).

    >>> same_grid((4, 5), ImageMeta(), (4, 5), ImageMeta()), same_grid((4, 5), ImageMeta(), (4, 6), ImageMeta())
    (True, False)
    """
    if tuple(shape_a) != tuple(shape_b):
        return False
    scale = tol * max(max(meta_a.spacing), max(meta_b.spacing))
    return (np.allclose(meta_a.spacing, meta_b.spacing, rtol=0, atol=scale)
            and np.allclose(meta_a.origin, meta_b.origin, rtol=0, atol=scale)
            and np.allclose(meta_a.direction, meta_b.direction, rtol=0, atol=tol))


def source_coordinates(shape: Tuple[int, int], meta: ImageMeta, source: ImageMeta) -> np.ndarray:
    """``(H, W, 2)`` float64: for every pixel ``(x, y)`` of the ``shape = (H, W)`` grid with
    geometry ``meta``, the pixel coordinates ``(x', y')`` in the grid of ``source`` of the same
    physical point.

    >>> c = source_coordinates((2, 3), ImageMeta(spacing=(2.0, 2.0)), ImageMeta(origin=(1.0, 0.0)))
    >>> c[1, 2].tolist()   # pixel (2, 1) at the physical point (4, 2): source pixel (3, 2)
    [3.0, 2.0]
    """
    return source.physical_to_pixel(meta.pixel_to_physical(_pixel_grid(int(shape[0]), int(shape[1]))))


def origin_shift(fixed_meta: ImageMeta, moving_meta: ImageMeta) -> torch.Tensor:
    """The physical identity between two grids of one spacing and direction as a map of pixels,
    fixed -> moving: ``[I | t]`` ``(2, 3)`` float64 with ``t = (D diag(spacing))^-1 (o_f - o_m)``
    (a start map for ``register(init=...)``).

    >>> f, m = ImageMeta(spacing=(0.5, 2.0), origin=(3.0, -7.0)), ImageMeta(spacing=(0.5, 2.0), origin=(4.0, -6.0))
    >>> origin_shift(f, m)
    tensor([[ 1.0000,  0.0000, -2.0000],
            [ 0.0000,  1.0000, -0.5000]], dtype=torch.float64)
    """
    t = moving_meta.physical_to_pixel(fixed_meta.pixel_to_physical(np.zeros((1, 2))))[0]
    out = torch.eye(2, 3, dtype=torch.float64)
    out[:, 2] = torch.as_tensor(t)
    return out


def resample_onto(image: torch.Tensor, coords: np.ndarray, mode: str = "bilinear") -> Tuple[torch.Tensor, torch.Tensor]:
    """``image (C, h, w)`` sampled at the pixel coordinates ``coords (H, W, 2)`` (``(x, y)``, as
    :func:`source_coordinates` gives them): ``(C, H, W)`` in the image's dtype, border values
    where a point lies within half a pixel outside the centres, and the ``(H, W)`` float64 inside
    mask (1 where the point lies within the image's extent ``[-0.5, w - 0.5] x [-0.5, h - 0.5]``,
    else 0, where the output is 0).

    >>> img = torch.arange(6.0).reshape(1, 2, 3)
    >>> out, inside = resample_onto(img, np.array([[[0.5, 0.0], [2.0, 1.0], [5.0, 0.0]]]))
    >>> out[0].tolist(), inside.tolist()
    ([[0.5, 5.0, 0.0]], [[1.0, 1.0, 0.0]])
    """
    _check_image(image, "image")
    mode = check_choice(mode, "mode", ("bilinear", "nearest"))
    c = torch.as_tensor(np.asarray(coords, dtype=np.float64))
    if c.ndim != 3 or c.shape[-1] != 2:
        raise ValueError(f"coords: expected (H, W, 2) pixel coordinates, got shape {tuple(c.shape)}")
    C, h, w = image.shape
    inside = ((c[..., 0] >= -0.5) & (c[..., 0] <= w - 0.5) & (c[..., 1] >= -0.5) & (c[..., 1] <= h - 0.5))
    dom = Domain.from_shape(h, w)   # the one pixel -> grid_sample conversion (align_corners=True)
    g = dom.model_to_normalized(dom.pixel_to_model(c))
    out = sample(image[None].to(torch.float32), g[None].to(torch.float32), mode, "border")[0]
    out = (out * inside.to(out.dtype)).to(image.dtype)
    return out, inside.to(torch.float64)


def onto_fixed_grid(fixed_shape: Tuple[int, int], fixed_meta: ImageMeta, moving: torch.Tensor, moving_meta: ImageMeta,
                    moving_mask: Any = None, moving_points: Optional[np.ndarray] = None
                    ) -> Tuple[torch.Tensor, Optional[torch.Tensor], Optional[np.ndarray], ImageMeta]:
    """The moving image ``(C, h, w)`` (with geometry ``moving_meta``) on the fixed image's
    ``(H, W)`` grid (geometry ``fixed_meta``), as the module says; a no-op on the same grid.

    Args:
        moving_mask: optional ``(h, w)`` weights of the moving image (nearest sample).
        moving_points: optional ``(L, 2)`` pixel coordinates in the moving image (landmarks).
    Returns:
        ``(moving (C, H, W), mask (H, W) float64 or None, points (L, 2) or None, meta)``: the mask
        is the resampled one times the inside mask (``None`` where there was none and every
        point lies inside), the points in the fixed grid's pixels, and ``meta`` the geometry of
        the grid the moving image now lies on (the fixed one, with the moving image's intensity
        scale).

    >>> mv = torch.rand(1, 4, 6, generator=torch.Generator().manual_seed(0))
    >>> out, m, p, meta = onto_fixed_grid((2, 3), ImageMeta(spacing=(2.0, 2.0)), mv, ImageMeta(),
    ...                                   moving_points=np.array([[4.0, 2.0]]))
    >>> tuple(out.shape), torch.allclose(out[0, 1], mv[0, 2, ::2], atol=1e-6), p.tolist(), m is None, meta.spacing
    ((1, 2, 3), True, [[2.0, 1.0]], True, (2.0, 2.0))
    """
    _check_image(moving, "moving")
    for name, m in (("fixed_meta", fixed_meta), ("moving_meta", moving_meta)):
        if not isinstance(m, ImageMeta):
            raise TypeError(f"{name}: expected an ImageMeta, got {type(m).__name__}")
    fixed_shape = check_int_pair(fixed_shape, "fixed_shape", lo=2)
    h, w = int(moving.shape[-2]), int(moving.shape[-1])
    if moving_mask is not None and tuple(np.shape(moving_mask)) != (h, w):
        raise ValueError(f"moving_mask: expected shape {(h, w)} like the moving image, "
                         f"got {tuple(np.shape(moving_mask))}")
    if same_grid(fixed_shape, fixed_meta, (h, w), moving_meta):
        return moving, moving_mask, moving_points, moving_meta
    log.info("moving: resampled onto the fixed image's grid in physical space (%dx%d, spacing %s -> %dx%d, "
             "spacing %s)", w, h, moving_meta.spacing, fixed_shape[1], fixed_shape[0], fixed_meta.spacing)
    coords = source_coordinates(fixed_shape, fixed_meta, moving_meta)
    out, inside = resample_onto(moving, coords)
    mask = None if bool(inside.min() > 0) else inside
    if moving_mask is not None:
        mm = torch.as_tensor(np.asarray(moving_mask, dtype=np.float64) if not isinstance(moving_mask, torch.Tensor)
                             else moving_mask.to(torch.float64))
        mm = resample_onto(mm.reshape(1, h, w), coords, "nearest")[0][0]
        mask = mm if mask is None else mm * mask
    pts = None
    if moving_points is not None:
        pts = fixed_meta.physical_to_pixel(moving_meta.pixel_to_physical(np.asarray(moving_points, np.float64)))
    meta = dataclasses.replace(fixed_meta, intensity_scale=moving_meta.intensity_scale)
    return out, mask, pts, meta


def onto_fixed_grid_inputs(fixed_shape: Tuple[int, int], fixed_meta: ImageMeta, moving: torch.Tensor,
                           moving_meta: ImageMeta, kwargs: dict) -> Tuple[torch.Tensor, ImageMeta]:
    """:func:`onto_fixed_grid` for the arguments of a registration, where the moving image
    ``(C, h, w)`` has another size, spacing or direction than the fixed grid ``(H, W)`` (one that
    differs by its origin alone is returned as it is: pixel-to-pixel registration, the module
    docstring): ``kwargs`` (of :func:`torchppm.register`) has its ``moving_mask`` and the moving
    points of its ``landmarks`` (``(fixed (L, 2), moving (L, 2))`` pixels) brought onto the fixed
    grid in place (and a ``moving_mask`` added where the moving image does not cover the fixed
    one); returns the moving image on the fixed grid and the geometry of its grid. Grids that
    differ by their origin alone get :func:`origin_shift` as ``kwargs["init"]`` where that is
    ``"none"`` or absent (an affine stage asked for keeps its own start).

    >>> kw = {"landmarks": (np.zeros((1, 2)), np.array([[4.0, 2.0]]))}
    >>> mv, meta = onto_fixed_grid_inputs((2, 3), ImageMeta(spacing=(2.0, 2.0)), torch.rand(1, 4, 6), ImageMeta(), kw)
    >>> tuple(mv.shape), kw["landmarks"][1].tolist(), "moving_mask" in kw
    ((1, 2, 3), [[2.0, 1.0]], False)
    """
    if not isinstance(kwargs, dict):
        raise TypeError(f"kwargs: expected a dict of registration arguments, got {type(kwargs).__name__}")
    _check_image(moving, "moving")
    if not isinstance(moving_meta, ImageMeta):
        raise TypeError(f"moving_meta: expected an ImageMeta, got {type(moving_meta).__name__}")
    if same_grid(fixed_shape, fixed_meta, tuple(moving.shape[-2:]),
                 dataclasses.replace(moving_meta, origin=fixed_meta.origin)):
        init = kwargs.get("init", "none")
        if (not same_grid(fixed_shape, fixed_meta, tuple(moving.shape[-2:]), moving_meta)
                and isinstance(init, str) and init.strip().lower() == "none"):
            kwargs["init"] = origin_shift(fixed_meta, moving_meta)
            log.info("moving: another origin; the registration starts from the physical identity (a shift "
                     "of (%.4g, %.4g) px)", float(kwargs["init"][0, 2]), float(kwargs["init"][1, 2]))
        return moving, moving_meta
    lm = kwargs.get("landmarks")
    out, mask, pts, meta = onto_fixed_grid(fixed_shape, fixed_meta, moving, moving_meta, kwargs.get("moving_mask"),
                                           None if lm is None else lm[1])
    if mask is not None:
        kwargs["moving_mask"] = mask
    if lm is not None:
        kwargs["landmarks"] = (lm[0], pts)
    return out, meta
