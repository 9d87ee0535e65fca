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

For training pipelines, :func:`warp_with_coeffs` and its module :class:`WarpLayer` warp a batch
of images by coefficients from any source (a network's output), differentiable in the
coefficients, the affine part and the images, float32 by default, on the inputs' device, and
traceable by ``torch.compile`` without graph breaks (the B-spline tables are built in float64
once per resolution and cast to the working dtype).
"""
from __future__ import annotations

from typing import Any, Dict, Optional, Tuple, Union

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ._checks import check_bool, check_choice, check_number, check_positive
from .bases import Basis, BSplineBasis, on_lattice
from .images import as_image_batch
from .mapping import PlanarMap, evaluate_grid
from .sampler import ALIGN_CORNERS, sample

__all__ = ["ALIGN_CORNERS", "displacement_and_grid", "grid_field", "sampling_grid", "warp_image", "deform_image",
           "remap_fields", "field_tables", "field_from_tables", "warp_with_coeffs", "WarpLayer"]

_MODES = ("bilinear", "nearest", "bicubic")

def grid_field(basis: Basis, coeffs: torch.Tensor, affine: torch.Tensor, shape: Tuple[int, int],
               rows: Optional[torch.Tensor] = None, cols: Optional[torch.Tensor] = None) -> torch.Tensor:
    """``f`` at the pixel centres of an ``(h, w)`` image of ``basis.domain``, as a ``grid_sample``
    field (``align_corners=True``), differentiable in ``coeffs`` and ``affine``.

    The map is evaluated on the grid by the basis' grid path (separable for B-splines) in the
    dtype of ``coeffs``; the pixel lattice is the ``align_corners=True`` lattice of ``shape`` in
    the domain's model frame, so any resolution of the same image gets the same map.

    Args:
        basis: the basis of the map.
        coeffs: ``(B, n, 2)``; affine: ``(B, 2, 3)`` as ``[A | b]``.
        shape: ``(h, w)`` of the lattice.
        rows, cols: optional indices of a sub-lattice (the pixels ``(rows[i], cols[j])``; e.g. a
            random subset for a stochastic similarity): the output is then ``(B, len(rows),
            len(cols), 2)``.
    Returns:
        ``(B, h, w, 2)`` normalized coordinates in the dtype of ``coeffs``.

    >>> from torchppm import BSplineBasis, Domain
    >>> b = BSplineBasis(Domain.from_shape(4, 5), (4, 4))
    >>> eye = torch.tensor([[[1.0, 0, 0], [0, 1.0, 0]]], dtype=torch.float64)
    >>> g = grid_field(b, torch.zeros(1, b.n, 2, dtype=torch.float64), eye, (4, 5))
    >>> g.shape, g[0, 0, 0].tolist(), g[0, -1, -1].tolist()
    (torch.Size([1, 4, 5, 2]), [-1.0, -1.0], [1.0, 1.0])
    """
    v, _, _ = _lattice_values(basis, coeffs, affine, shape, rows, cols)
    return basis.domain.model_to_normalized(v)


def _lattice_values(basis: Basis, coeffs: torch.Tensor, affine: torch.Tensor, shape: Tuple[int, int],
                    rows: Optional[torch.Tensor] = None, cols: Optional[torch.Tensor] = None
                    ) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``f`` in model units ``(B, h, w, 2)`` at the ``align_corners=True`` pixel centres of an
    ``(h, w)`` image of ``basis.domain`` (the sub-lattice ``rows`` x ``cols`` when given), and
    the centres' axes ``xs (w,)``, ``ys (h,)``, in the dtype of ``coeffs``."""
    h, w = int(shape[0]), int(shape[1])
    xs, ys = basis.domain.grid_axes(w, h, dtype=coeffs.dtype, device=coeffs.device)
    if rows is not None:
        ys = ys[rows.to(ys.device)]
    if cols is not None:
        xs = xs[cols.to(xs.device)]
    v, _ = evaluate_grid(basis, coeffs, affine, xs, ys, jacobian=False)
    return v, xs, ys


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


def displacement_and_grid(pmap: PlanarMap, shape: Optional[Tuple[int, int]] = None
                          ) -> Tuple[torch.Tensor, torch.Tensor]:
    """``f(x) - x`` in pixels and the :func:`sampling_grid` of ``f`` at the pixel centres of an
    ``(h, w)`` image of the map's domain (default its shape), from one evaluation of the map:
    two ``(B, h, w, 2)`` tensors in the coefficients' dtype (``PlanarMap.displacement`` is the
    first).

    >>> from torchppm import BSplineBasis, Domain
    >>> d, g = displacement_and_grid(PlanarMap(BSplineBasis(Domain.from_shape(3, 5), 4)))
    >>> tuple(d.shape), float(d.abs().max()), g[0, 0, :, 0].tolist()
    ((1, 3, 5, 2), 0.0, [-1.0, -0.5, 0.0, 0.5, 1.0])
    """
    if not isinstance(pmap, PlanarMap):
        raise TypeError(f"pmap: expected a PlanarMap, got {type(pmap).__name__}")
    dom = pmap.domain
    v, xs, ys = _lattice_values(pmap.basis, pmap.coeffs, pmap.affine, dom.shape if shape is None else shape)
    gy, gx = torch.meshgrid(ys, xs, indexing="ij")
    return dom.model_to_pixel(v - torch.stack([gx, gy], -1)), dom.model_to_normalized(v)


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
    out = sample(img.to(grid.dtype), grid, mode, padding_mode)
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
    pix = pmap.domain.model_to_pixel(v)
    if dtype is not None:
        pix = pix.to(dtype)
    return pix[..., 0], pix[..., 1]


# --------------------------------------------------------------------------- training layers
_PADDINGS = ("zeros", "border", "reflection")


def field_tables(basis: Basis, shape: Tuple[int, int], dtype: torch.dtype = torch.float32,
                 device: Optional[Union[str, torch.device]] = None) -> Dict[str, torch.Tensor]:
    """Constant tables of the normalized field of a B-spline basis (or Gaussians on a lattice,
    :func:`~torchppm.bases.on_lattice`) on an ``(h, w)`` pixel lattice.

    Built in float64 (:meth:`BSplineBasis.axis_matrices` or the 1D Gaussians, :meth:`Domain.model_to_normalized`)
    and cast once to ``dtype``. With them the ``grid_sample`` field of coefficients ``C`` and
    ``[A | b]`` is ``(By C Bx^T + A P + b) * slope + offset`` (the normalization is affine, ``P``
    the pixel centres).

    Returns:
        ``by: (h, g_y)``, ``bxt: (g_x, w)`` the 1D factor matrices, ``slope: (2,)`` and
        ``offset: (2,)`` of the normalization, and the factors with the pixel centres' axes and
        ones appended for :func:`field_from_tables`, ``bya: (h, g_y + 2)`` = ``[By | Y | 1]`` and
        ``bxa: (g_x + 2, w)`` = ``[Bx | X | 1]^T`` (every table is ``O(h + w)``: no per-pixel array).

    >>> from torchppm import Domain
    >>> t = field_tables(BSplineBasis(Domain.from_shape(5, 9), (4, 6)), (5, 9))
    >>> t["by"].shape, t["bxt"].shape, t["bya"].shape, t["slope"].dtype
    (torch.Size([5, 6]), torch.Size([4, 9]), torch.Size([5, 8]), torch.float32)
    """
    if not on_lattice(basis):
        raise TypeError(f"basis: expected a BSplineBasis or a GaussianBasis on a lattice, got {basis!r}")
    dom = basis.domain
    h, w = int(shape[0]), int(shape[1])
    xs, ys = dom.grid_axes(w, h, dtype=torch.float64)
    if isinstance(basis, BSplineBasis):
        bxt = basis.axis_matrices(xs, 0, 0)[0].transpose(0, 1).contiguous()
        by = basis.axis_matrices(ys, 1, 0)[0]
    else:   # Gaussians on a lattice: exp(-|x - x_ij|^2 / 2 s^2) = g(x - x_i) g(y - y_j)
        cx, cy = basis.lattice_axes()
        g = lambda u, v: torch.exp(-0.5 * ((u[:, None] - v[None]) / basis.width) ** 2)  # noqa: E731
        bxt, by = g(xs, cx).transpose(0, 1).contiguous(), g(ys, cy)
    ends = dom.model_to_normalized(torch.tensor([[0.0, 0.0], [1.0, 1.0]], dtype=torch.float64))
    out = {"by": by, "bxt": bxt, "slope": ends[1] - ends[0], "offset": ends[0],
           "bya": torch.cat([by, ys[:, None], torch.ones_like(ys)[:, None]], 1),
           "bxa": torch.cat([bxt, xs[None], torch.ones_like(xs)[None]], 0)}
    return {k: v.to(dtype=dtype, device=device) for k, v in out.items()}


def _check_layer_inputs(images: Any, coeffs: Any, affine: Any, n: int) -> None:
    """Shapes and dtypes only (static: no data-dependent checks, so ``torch.compile`` traces it)."""
    for name, t in (("images", images), ("coeffs", coeffs)) + ((("affine", affine),) if affine is not None else ()):
        if not isinstance(t, torch.Tensor):
            raise TypeError(f"{name}: expected a tensor, got {type(t).__name__}")
        if not t.is_floating_point():
            raise TypeError(f"{name}: expected a floating-point tensor, got dtype {t.dtype}")
    if images.ndim != 4 or min(images.shape[-2:]) < 2:
        raise ValueError(f"images: expected (B, C, H, W) with H, W >= 2, got {tuple(images.shape)}")
    B = images.shape[0]
    if coeffs.ndim != 3 or tuple(coeffs.shape[1:]) != (n, 2) or coeffs.shape[0] not in (1, B):
        raise ValueError(f"coeffs: expected ({B}, {n}, 2) (or batch 1), got {tuple(coeffs.shape)}")
    if affine is not None and (affine.ndim != 3 or tuple(affine.shape[1:]) != (2, 3)
                               or affine.shape[0] not in (1, B)):
        raise ValueError(f"affine: expected ({B}, 2, 3) (or batch 1) as [A | b], got {tuple(affine.shape)}")


def field_from_tables(coeffs: torch.Tensor, affine: Optional[torch.Tensor], tab: Dict[str, torch.Tensor],
                       grid: Tuple[int, int]) -> torch.Tensor:
    """``(B, h, w, 2)`` normalized field of ``coeffs: (B, n, 2)`` and ``affine: (B, 2, 3)`` (``None``:
    the identity) from the tables of :func:`field_tables` (differentiable, the tables' dtype).

    One separable product per component: the affine part and the normalization are separable
    too (``A x + b`` is ``A_0 X(x) + A_1 Y(y) + b``, ``X``, ``Y`` the pixel centres' axes), so
    they enter as two extra columns of each factor, ``[By | Y | 1]`` and ``[Bx | X | 1]``, and
    two extra rows / columns of the coefficient matrix: ``v_k = slope_k [By Y 1] C'_k [Bx X 1]^T
    + offset_k`` with ``C'_k = [[C_k, 0, 0], [0, 0, A_k1], [0, A_k0, b_k]]`` (no pass over the
    lattice besides the product).

    >>> from torchppm import Domain
    >>> b = BSplineBasis(Domain.from_shape(3, 3), (4, 4))
    >>> field_from_tables(torch.zeros(1, 16, 2), None, field_tables(b, (3, 3)), b.grid)[0, 1].tolist()
    [[-1.0, 0.0], [0.0, 0.0], [1.0, 0.0]]
    """
    B = coeffs.shape[0]
    gx, gy = grid
    C = coeffs.reshape(B, gy, gx, 2).permute(0, 3, 1, 2)  # (B, 2, gy, gx)
    if affine is None:
        affine = torch.eye(2, 3, dtype=C.dtype, device=C.device).expand(B, 2, 3)
    z = C.new_zeros(B, 2, 1, gx)
    row_y = torch.cat([z, C.new_zeros(B, 2, 1, 1), affine[:, :, 1, None, None]], -1)            # Y(y) A_k1
    row_1 = torch.cat([z, affine[:, :, 0, None, None], affine[:, :, 2, None, None]], -1)        # X(x) A_k0 + b_k
    core = torch.cat([torch.cat([C, C.new_zeros(B, 2, gy, 2)], -1), row_y, row_1], -2)  # (B, 2, gy + 2, gx + 2)
    off = C.new_zeros(2, gy + 2, gx + 2)
    off[:, gy + 1, gx + 1] = tab["offset"]
    core = core * tab["slope"][:, None, None] + off
    return torch.matmul(torch.matmul(tab["bya"], core), tab["bxa"]).permute(0, 2, 3, 1)


def warp_with_coeffs(images: torch.Tensor, coeffs: torch.Tensor, affine: Optional[torch.Tensor] = None,
                     basis: Optional[Basis] = None, mode: str = "bilinear", padding_mode: str = "border",
                     tables: Optional[Dict[str, torch.Tensor]] = None) -> Tuple[torch.Tensor, torch.Tensor]:
    """Backward warp ``out(x) = image(f(x))`` of a batch by coefficients from any source.

    ``f(x) = A x + b + sum_i c_i f_i(x)`` (model units, as :class:`~torchppm.mapping.PlanarMap`);
    the field is evaluated at the pixel centres of the images' ``(H, W)`` lattice of
    ``basis.domain`` (any resolution of the domain) and sampled with
    ``grid_sample(..., align_corners=True)``. Differentiable in ``images``, ``coeffs`` and
    ``affine``; the field and the output are in the images' dtype (``coeffs``/``affine`` are cast
    to it), on the images' device. B-spline bases use separable tables (:func:`field_tables`,
    pass ``tables`` to reuse them), other bases :func:`grid_field`.

    Args:
        images: ``(B, C, H, W)`` floating images.
        coeffs: ``(B, n, 2)`` (or ``(1, n, 2)`` for the whole batch), model units.
        affine: optional ``(B, 2, 3)`` / ``(1, 2, 3)`` ``[A | b]``; default the identity.
        basis: the basis of the coefficients (required).
        mode, padding_mode: as in ``torch.nn.functional.grid_sample``.
    Returns:
        ``(warped (B, C, H, W), field (B, H, W, 2))`` with the normalized field.

    >>> from torchppm import Domain
    >>> b = BSplineBasis(Domain.from_shape(6, 7), (5, 5))
    >>> img = torch.rand(2, 3, 6, 7, generator=torch.Generator().manual_seed(0))
    >>> out, field = warp_with_coeffs(img, torch.zeros(2, b.n, 2), basis=b)
    >>> out.dtype, tuple(field.shape), bool((out - img).abs().max() < 1e-5)
    (torch.float32, (2, 6, 7, 2), True)
    """
    if not isinstance(basis, Basis):
        raise TypeError(f"basis: expected a torchppm basis, got {type(basis).__name__}")
    _check_layer_inputs(images, coeffs, affine, basis.n)
    if mode not in _MODES:
        raise ValueError(f"mode: expected one of {_MODES}, got {mode!r}")
    if padding_mode not in _PADDINGS:
        raise ValueError(f"padding_mode: expected one of {_PADDINGS}, got {padding_mode!r}")
    dt, dev = images.dtype, images.device
    h, w = images.shape[-2], images.shape[-1]
    c = coeffs.to(dtype=dt, device=dev)
    a = None if affine is None else affine.to(dtype=dt, device=dev)
    if isinstance(basis, BSplineBasis):
        tab = field_tables(basis, (h, w), dt, dev) if tables is None else tables
        field = field_from_tables(c, a, tab, basis.grid)
    else:
        if a is None:
            a = torch.eye(2, 3, dtype=dt, device=dev).expand(c.shape[0], 2, 3)
        field = grid_field(basis, c, a, (h, w))
    B = images.shape[0]
    if field.shape[0] != B:
        field = field.expand(B, -1, -1, -1)
    out = F.grid_sample(images, field, mode=mode, padding_mode=padding_mode, align_corners=ALIGN_CORNERS)
    return out, field


class WarpLayer(nn.Module):
    """``nn.Module`` form of :func:`warp_with_coeffs` for a fixed basis.

    Args:
        basis: the basis of the coefficients, or ``(shape, grid)`` for a :class:`BSplineBasis`
            of an ``(H, W)`` image with ``grid = g`` or ``(g_x, g_y)``.
        mode, padding_mode: ``grid_sample`` interpolation and padding.

    ``forward(images (B, C, H, W), coeffs (B, n, 2), affine=None) -> (warped, field (B, H, W, 2))``.
    The tables of the domain's resolution are kept (float64, cast to the images' dtype in the
    forward; non-persistent buffers, so ``.to(device)`` moves them); other resolutions build
    theirs per call. The layer pickles (DataLoader workers, ``spawn``).

    >>> layer = WarpLayer(((8, 8), 6))
    >>> img = torch.rand(1, 1, 8, 8, generator=torch.Generator().manual_seed(0))
    >>> c = torch.zeros(1, layer.n, 2, requires_grad=True)
    >>> out, field = layer(img, c)
    >>> out.sum().backward(); c.grad.shape
    torch.Size([1, 36, 2])
    """

    def __init__(self, basis: Union[Basis, Tuple[Tuple[int, int], Any]], mode: str = "bilinear",
                 padding_mode: str = "border") -> None:
        super().__init__()
        if isinstance(basis, tuple) and len(basis) == 2:
            from .domain import Domain

            shape, grid = basis
            basis = BSplineBasis(Domain.from_shape(int(shape[0]), int(shape[1])), grid)
        if not isinstance(basis, Basis):
            raise TypeError(f"basis: expected a torchppm basis or (shape, grid), got {type(basis).__name__}")
        self.basis = basis
        self.mode = check_choice(mode, "mode", _MODES)
        self.padding_mode = check_choice(padding_mode, "padding_mode", _PADDINGS)
        self._shape = tuple(basis.domain.shape)
        self._table_keys: Tuple[str, ...] = ()
        if isinstance(basis, BSplineBasis):
            tab = field_tables(basis, self._shape, torch.float64)
            self._table_keys = tuple(tab)
            for k, v in tab.items():
                self.register_buffer("_t_" + k, v, persistent=False)

    @property
    def n(self) -> int:
        """Number of basis functions (``coeffs`` are ``(B, n, 2)``)."""
        return self.basis.n

    def extra_repr(self) -> str:
        return f"basis={self.basis!r}, mode={self.mode!r}, padding_mode={self.padding_mode!r}"

    def forward(self, images: torch.Tensor, coeffs: torch.Tensor, affine: Optional[torch.Tensor] = None
                ) -> Tuple[torch.Tensor, torch.Tensor]:
        tables = None
        if isinstance(images, torch.Tensor) and images.ndim == 4 and isinstance(self.basis, BSplineBasis) \
                and tuple(images.shape[-2:]) == self._shape:
            tables = {k: getattr(self, "_t_" + k).to(dtype=images.dtype, device=images.device)
                      for k in self._table_keys}
        return warp_with_coeffs(images, coeffs, affine, self.basis, self.mode, self.padding_mode, tables)
