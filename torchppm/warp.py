"""Maps as sampling fields: ``grid_sample`` / kornia, image warping and drawing deformed images.

This is the only module that builds ``grid_sample`` fields. The formula from model units to
``grid_sample``'s normalized coordinates is :meth:`Domain.model_to_normalized
<torchppm.domain.Domain.model_to_normalized>` (``align_corners=True``: -1 and +1 are the
centres of the corner pixels); every field of the package -- :meth:`PlanarMap.sampling_grid`,
the registration loss, :func:`warp_image`, :func:`deform_image` -- goes through
:func:`grid_field` or calls that formula here.

Two directions:

* :func:`warp_image` is the backward warp of registration, ``out(x) = image(f(x))``;
* :func:`deform_image` draws a handle deformation, ``out(y) = image(f^-1(y))`` (Newton inverse,
  :func:`torchppm.mapping.invert`), transparent outside ``f(Omega)``.
"""
from __future__ import annotations

from typing import Any, Optional, Tuple

import numpy as np
import torch
import torch.nn.functional as F

from ._checks import check_bool, check_choice, check_number, check_positive
from .bases import Basis
from .images import as_image_batch
from .mapping import PlanarMap, evaluate_grid

__all__ = ["ALIGN_CORNERS", "grid_field", "sampling_grid", "warp_image", "deform_image", "remap_fields"]

#: the one ``align_corners`` convention of the library
ALIGN_CORNERS = True

_MODES = ("bilinear", "nearest", "bicubic")


def grid_field(basis: Basis, coeffs: torch.Tensor, affine: torch.Tensor, shape: Tuple[int, int]
               ) -> torch.Tensor:
    """``f`` at the pixel centres of an ``(h, w)`` image of ``basis.domain``, as a ``grid_sample``
    field (``align_corners=True``), differentiable in ``coeffs`` and ``affine``.

    The map is evaluated on the grid by the basis' grid path (separable for B-splines) in the
    dtype of ``coeffs``; the pixel lattice is the ``align_corners=True`` lattice of ``shape`` in
    the domain's model frame, so any resolution of the same image gets the same map.

    Args:
        basis: the basis of the map.
        coeffs: ``(B, n, 2)``; affine: ``(B, 2, 3)`` as ``[A | b]``.
        shape: ``(h, w)`` of the output.
    Returns:
        ``(B, h, w, 2)`` normalized coordinates in the dtype of ``coeffs``.

    >>> from torchppm import BSplineBasis, Domain
    >>> b = BSplineBasis(Domain.from_shape(4, 5), (4, 4))
    >>> eye = torch.tensor([[[1.0, 0, 0], [0, 1.0, 0]]], dtype=torch.float64)
    >>> g = grid_field(b, torch.zeros(1, b.n, 2, dtype=torch.float64), eye, (4, 5))
    >>> g.shape, g[0, 0, 0].tolist(), g[0, -1, -1].tolist()
    (torch.Size([1, 4, 5, 2]), [-1.0, -1.0], [1.0, 1.0])
    """
    dom = basis.domain
    h, w = int(shape[0]), int(shape[1])
    xs, ys = dom.grid_axes(w, h, dtype=coeffs.dtype, device=coeffs.device)
    v, _ = evaluate_grid(basis, coeffs, affine, xs, ys, jacobian=False)
    return dom.model_to_normalized(v)


def sampling_grid(pmap: PlanarMap, shape: Optional[Tuple[int, int]] = None) -> torch.Tensor:
    """``(B, h, w, 2)`` normalized field ``f(x)`` at the pixel centres of an ``(h, w)`` image of
    the map's domain (default: the domain's shape), for ``grid_sample(..., align_corners=True)``.

    The identity map gives the identity grid at any ``shape``.

    >>> from torchppm import BSplineBasis, Domain
    >>> m = PlanarMap(BSplineBasis(Domain.from_shape(3, 3), (4, 4)))
    >>> sampling_grid(m)[0, :, :, 0].tolist()
    [[-1.0, 0.0, 1.0], [-1.0, 0.0, 1.0], [-1.0, 0.0, 1.0]]
    """
    if not isinstance(pmap, PlanarMap):
        raise TypeError(f"pmap: expected a PlanarMap, got {type(pmap).__name__}")
    shape = pmap.domain.shape if shape is None else shape
    return grid_field(pmap.basis, pmap.coeffs, pmap.affine, shape)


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

    >>> from torchppm import BSplineBasis, Domain
    >>> img = torch.arange(12.0).reshape(1, 1, 3, 4)
    >>> m = PlanarMap(BSplineBasis(Domain.from_shape(3, 4), (4, 4)))
    >>> bool(torch.allclose(warp_image(img, m), img))
    True
    """
    if not isinstance(pmap, PlanarMap):
        raise TypeError(f"pmap: expected a PlanarMap, got {type(pmap).__name__}")
    img, _ = as_image_batch(image, "image")
    h, w = img.shape[-2:] if shape is None else shape
    grid = sampling_grid(pmap, (h, w))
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


def deform_image(image: Any, pmap: PlanarMap, background: float = 0.0, mask: Any = None,
                 alpha: Optional[bool] = None, mode: str = "bilinear", tol_px: float = 1e-2
                 ) -> torch.Tensor:
    """Draw the image deformed by the handle map ``f`` (source shape -> deformed shape).

    Output pixel ``y`` samples the source at ``f^-1(y)`` (Newton inverse
    :func:`torchppm.mapping.invert`, model units, then ``grid_sample(..., align_corners=True)``).
    Output pixels not in ``f(Omega)`` -- where the inverse does not converge (residual above
    ``tol_px`` pixels) or ``f^-1(y)`` lies outside the domain or outside the mask -- are
    transparent.

    Args:
        image: ``(B, C, H, W)``, ``(C, H, W)`` or ``(H, W)`` of the domain ``pmap.domain`` (any
            resolution: coordinates are resolution independent). ``B`` is 1 or the map's batch.
        pmap: the deformation.
        background: colour of the transparent pixels.
        mask: optional ``(H, W)`` bool/float mask of the shape (its own pixel grid); defines the
            domain together with ``pmap.domain``'s mask.
        alpha: whether the last channel of ``image`` is an alpha channel (the shape). Default:
            ``True`` for 2 (grey + alpha) and 4 (RGBA) channels.
        mode: ``grid_sample`` interpolation for the colours.
        tol_px: largest accepted inverse residual, pixels.
    Returns:
        ``(B, C', H, W)`` with the colour channels and an alpha channel last: ``C' = C`` when the
        image has an alpha channel (it is replaced by the output alpha), else ``C' = C + 1``.
        The dtype is the image's floating dtype. Output alpha is the (interpolated) source alpha
        or mask at ``f^-1(y)``, times ``1`` inside ``f(Omega)`` and ``0`` outside.

    >>> from torchppm import BSplineBasis, Domain
    >>> m = PlanarMap(BSplineBasis(Domain.from_shape(8, 8), (4, 4)))
    >>> img = torch.rand(3, 8, 8, generator=torch.Generator().manual_seed(0))
    >>> out = deform_image(img, m)
    >>> out.shape, bool((out[0, :3] - img).abs().max() < 1e-6), float(out[0, 3].min())
    (torch.Size([1, 4, 8, 8]), True, 1.0)
    """
    if not isinstance(pmap, PlanarMap):
        raise TypeError(f"pmap: expected a PlanarMap, got {type(pmap).__name__}")
    img, _ = as_image_batch(image, "image")
    dt = img.dtype
    B, C, h, w = img.shape
    Bm = pmap.batch_size
    if B not in (1, Bm) and Bm != 1:
        raise ValueError(f"image: batch {B} does not match the map's batch {Bm}")
    background = check_number(background, "background")
    tol_px = check_positive(tol_px, "tol_px")
    check_choice(mode, "mode", _MODES)
    alpha = C in (2, 4) if alpha is None else check_bool(alpha, "alpha")
    if alpha and C < 2:
        raise ValueError("alpha: an alpha channel needs at least 2 channels (colour + alpha)")
    colour = img[:, :-1] if alpha else img
    src_alpha = img[:, -1:] if alpha else torch.ones_like(img[:, :1])
    if mask is not None:
        m = torch.as_tensor(np.asarray(mask.cpu() if isinstance(mask, torch.Tensor) else mask))
        if m.ndim != 2:
            raise ValueError(f"mask: expected an (H, W) mask, got shape {tuple(m.shape)}")
        if not m.dtype == torch.bool and m.is_floating_point() and not bool(torch.isfinite(m).all()):
            raise ValueError("mask: contains NaN or inf")
        m = m.to(torch.float64)[None, None]
        if tuple(m.shape[-2:]) != (h, w):
            m = F.interpolate(m, size=(h, w), mode="nearest")
        src_alpha = src_alpha * m.to(src_alpha)
    dom = pmap.domain
    Bo = max(B, Bm)
    with torch.no_grad():
        y = dom.pixel_grid((h, w), dtype=torch.float64, device=pmap.coeffs.device)  # (h*w, 2)
        pts = y.unsqueeze(0).expand(Bm, -1, -1)
        scale_px = (max(h, w) - 1)  # pixels per model unit at the output resolution
        # Newton to the inverse's own tolerance (quadratic convergence makes the last steps
        # cheap); ``tol_px`` only decides which pixels are in f(Omega)
        x, res = pmap.inverse(pts, max_iter=60, return_residual=True)
        x, res = x.to(torch.float64), res.to(torch.float64)  # (Bm, h*w, 2), (Bm, h*w)
        ok = torch.isfinite(res) & (res * scale_px <= tol_px) & torch.isfinite(x).all(-1)
        ok = ok & dom.contains(torch.nan_to_num(x, nan=-1.0))
        grid = dom.model_to_normalized(torch.nan_to_num(x, nan=-2.0)).reshape(Bm, h, w, 2)
        if Bo > Bm:
            grid, ok = grid.expand(Bo, -1, -1, -1), ok.expand(Bo, -1)
        col = colour.expand(Bo, -1, -1, -1) if colour.shape[0] != Bo else colour
        sa = src_alpha.expand(Bo, -1, -1, -1) if src_alpha.shape[0] != Bo else src_alpha
        out_c = F.grid_sample(col.to(torch.float64), grid, mode=mode, padding_mode="border",
                              align_corners=ALIGN_CORNERS)
        out_a = F.grid_sample(sa.to(torch.float64), grid, mode="bilinear", padding_mode="zeros",
                              align_corners=ALIGN_CORNERS)
        okp = ok.reshape(Bo, 1, h, w).to(torch.float64)
        out_a = (out_a * okp).clamp(0.0, 1.0)
        inside = out_a > 0
        out_c = torch.where(inside, out_c, torch.full_like(out_c, background))
    return torch.cat([out_c, out_a], dim=1).to(dt)


def remap_fields(pmap: PlanarMap, shape: Optional[Tuple[int, int]] = None,
                 dtype: Optional[torch.dtype] = None) -> Tuple[torch.Tensor, torch.Tensor]:
    """``(map_x, map_y)``, each ``(B, h, w)`` in PIXELS of the domain's image, for
    ``kornia.geometry.transform.remap(image, map_x, map_y, align_corners=True)``.

    kornia needs the maps in the image's dtype: pass ``dtype=image.dtype`` (default: the
    map's dtype, float64; the maps are computed in it and cast at the end).

    >>> from torchppm import BSplineBasis, Domain
    >>> mx, my = remap_fields(PlanarMap(BSplineBasis(Domain.from_shape(2, 3), (4, 4))))
    >>> mx[0].tolist(), my[0].tolist()
    ([[0.0, 1.0, 2.0], [0.0, 1.0, 2.0]], [[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]])
    """
    if not isinstance(pmap, PlanarMap):
        raise TypeError(f"pmap: expected a PlanarMap, got {type(pmap).__name__}")
    h, w = pmap.domain.shape if shape is None else shape
    xs, ys = pmap.domain.grid_axes(w, h, dtype=pmap.coeffs.dtype, device=pmap.coeffs.device)
    v, _ = pmap.evaluate_grid(xs, ys, jacobian=False)
    pix = v * pmap.domain.scale
    if dtype is not None:
        pix = pix.to(dtype)
    return pix[..., 0], pix[..., 1]
