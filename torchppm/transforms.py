"""Point transforms of a planar map in image coordinates: fixed -> moving and back.

A :class:`~torchppm.mapping.PlanarMap` works in model units; this module takes and returns
image coordinates ``(x, y)`` (x = column) in pixels (``units="pixel"``) or in physical units
(``units="physical"``, the default):

- when the images' geometry is known (``meta`` / ``moving_meta``, or
  :attr:`PlanarMap.image_meta <torchppm.mapping.PlanarMap.image_meta>` of a map saved with it,
  as ``torchppm register --save-map`` does), physical points are ITK's: the point of pixel
  ``p`` is ``origin + D diag(spacing) p`` (``TransformIndexToPhysicalPoint``), of the fixed
  image for the points ``f`` takes and ``f^{-1}`` returns, of the moving image for the others;
- else the domain's physical units
  (:meth:`Domain.physical_to_model <torchppm.domain.Domain.physical_to_model>`: ``x sx, y sy``
  from the centre of the top-left pixel), which are pixels for the default unit spacing.

``f`` (``inverse=False``) maps fixed-image points to moving-image points, as
``RegistrationResult.displacement`` does; ``f^{-1}`` (``inverse=True``) is the Newton inverse
:meth:`PlanarMap.inverse <torchppm.mapping.PlanarMap.inverse>` (unique on ``f(Omega)`` when the
map is certified globally injective). A point without an inverse (outside ``f(Omega)``, where
Newton stalls) comes back as NaN, with a warning.
"""
from __future__ import annotations

import logging
from typing import Any

import torch

from ._checks import check_bool, check_choice, check_points

__all__ = ["transform_points", "INVERSE_TOL_PX", "UNITS"]

#: coordinates of :func:`transform_points`
UNITS = ("physical", "pixel")

log = logging.getLogger(__name__)

#: a moving point counts as inverted when ``|f(x) - y| <=`` this many pixels
INVERSE_TOL_PX = 1e-6


def transform_points(pmap: Any, points: Any, inverse: bool = False, units: str = "physical", meta: Any = None,
                     moving_meta: Any = None) -> torch.Tensor:
    """Map image points by ``f`` (fixed -> moving) or ``f^{-1}`` (moving -> fixed).

    Args:
        pmap: a :class:`~torchppm.mapping.PlanarMap` (``B`` maps).
        points: ``(N, 2)`` image coordinates ``(x, y)``; NaN/inf refused.
        inverse: apply ``f^{-1}`` instead of ``f``.
        units: ``"physical"`` (see the module: ITK physical points when the geometry is known,
            else the domain's spacing; pixels for unit spacing) or ``"pixel"``.
        meta, moving_meta: the fixed / moving image's :class:`~torchppm.images.ImageMeta`
            (``moving_meta`` defaults to ``meta``; both to ``pmap.image_meta``); used by
            ``units="physical"`` only.

    Returns:
        float64 ``(N, 2)`` (``(B, N, 2)`` for ``B > 1`` maps) in the same coordinates; NaN rows
        where a point has no inverse.

    >>> from torchppm import BSplineBasis, Domain, PlanarMap
    >>> from torchppm.images import ImageMeta
    >>> m = PlanarMap(BSplineBasis(Domain.from_shape(65, 65), (5, 5)))
    >>> with torch.no_grad():
    ...     m.affine[0, 0, 2] = 0.125  # a shift by 8 pixels along x
    >>> transform_points(m, [[10.0, 20.0]]).tolist(), transform_points(m, [[18.0, 20.0]], inverse=True).tolist()
    ([[18.0, 20.0]], [[10.0, 20.0]])
    >>> transform_points(m, [[15.0, 30.0]], meta=ImageMeta(spacing=(0.5, 1.0), origin=(10.0, 10.0))).tolist()
    [[19.0, 30.0]]
    """
    from .images import _meta_pair
    from .mapping import PlanarMap

    if not isinstance(pmap, PlanarMap):
        raise TypeError(f"pmap: expected a PlanarMap, got {type(pmap).__name__}")
    inverse = check_bool(inverse, "inverse")
    units = check_choice(units, "units", UNITS)
    geometry = _meta_pair(meta, moving_meta, pmap.image_meta) if units == "physical" else None
    dt, dev = pmap.coeffs.dtype, pmap.coeffs.device
    p = check_points(points, "points", dtype=dt, device=dev, allow_batch=False)
    dom = pmap.domain
    if geometry is not None:  # ITK physical points: through the pixels of the image they lie in
        given, returned = geometry[::-1] if inverse else geometry
        m = dom.pixel_to_model(given.physical_to_pixel(p))
    else:
        m = dom.physical_to_model(p) if units == "physical" else dom.pixel_to_model(p)
    if inverse:
        x, res = pmap.inverse(m.detach(), return_residual=True)
        bad = ~(res * dom.scale <= INVERSE_TOL_PX)
        if bool(bad.any()):
            log.warning("transform_points: %d of %d points have no inverse (outside f(domain)): NaN",
                        int(bad.sum()), bad.numel())
            x = torch.where(bad.unsqueeze(-1), torch.full_like(x, float("nan")), x)
    else:
        x = pmap(m)
    if geometry is not None:
        return returned.pixel_to_physical(dom.model_to_pixel(x))
    return dom.model_to_physical(x) if units == "physical" else dom.model_to_pixel(x)
