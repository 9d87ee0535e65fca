"""A certificate as tight as a second, finer grid makes it (:func:`certify_tight`).

>>> from torchppm import BSplineBasis, Domain, PlanarMap
>>> round(certify_tight(PlanarMap(BSplineBasis(Domain.from_shape(16, 16), 6)), K=2.0).k_max, 9)
1.0
"""
from __future__ import annotations

import math
from typing import Any, Optional

from ..domain import Domain
from ..mapping import PlanarMap
from .certifier import Certificate

__all__ = ["ABOVE_POINTS", "certify_tight", "REFINE_MAX_POINTS", "refine_note", "tight_aim", "tight_fill_distance"]

#: the most grid points of the finer second certificate of :func:`certify_tight` (a 4000^2
#: grid; ~0.1 s on the CPU for a 19 x 19 B-spline map)
REFINE_MAX_POINTS = 16_000_000
#: a map whose collocation points already exceed the target ``K`` (its points sit on the bound
#: and the certificate's grid is finer than ``Z``) has its finer pass aim at this factor of their
#: maximum instead
ABOVE_POINTS = 1.05


def certify_tight(pmap: PlanarMap, domain: Optional[Domain] = None, K: float = 3.0, target: Optional[float] = None,
                  **kwargs: Any) -> Certificate:
    """:func:`~torchppm.certificate.certify` of one map ``pmap`` on ``domain`` (default the
    basis' domain), with a second pass on a finer grid when the bound exceeds ``target``
    (default ``K``; :data:`ABOVE_POINTS` times the collocation maximum for points above ``K``), as
    a registration's result and :class:`~torchppm.projection_layer.CertifiedProjection` use it.

    The automatic grid is planned for a bound of ``2 K`` (strategy 2 of ``certify``), so a map
    whose collocation distortion ``D_Z`` sits near ``K`` can certify well above ``K``; the local
    bound exceeds ``D_Z`` by about ``L h``, so the second pass takes ``h' = r h`` with
    ``r = 0.8 (T - D_Z) / (k_max - D_Z)`` in ``[1/16, 1/2]`` (``T`` the target) (at most :data:`REFINE_MAX_POINTS`
    points, or ``max_points`` when given) and the tighter of the two certificates is returned
    (both are proofs; a note says which grid). With the isometric local bound on a rectangle the
    finer grid covers only the parts (strips of rows, blocks of their columns) whose bound exceeds the aim
    (:func:`~torchppm.certificate.bands.tight_bands`; ``fill_distance`` stays the first grid's,
    ``points_evaluated`` counts both). A given ``h`` in ``kwargs`` is used as it is.
    It is :func:`~torchppm.certificate.certify_batch` of the one map with ``tight=True``.
    Measured on a generated MI pair (``benchmarks/optimizers.py`` pair 11, ``K = 3``): ``k_max``
    4.30 with ``D_Z`` 2.50 on 150k points, 2.76 on 3.1M points, 0.11 s for both passes.

    Args:
        pmap: one map (batch size 1); domain, K, ``kwargs``: as :func:`~torchppm.certificate.certify`.
        target: the bound to reach everywhere (default ``K``; ``>= 1``).
    Returns:
        the :class:`~torchppm.certificate.Certificate` with the smaller ``k_max``.

    >>> import torch
    >>> from torchppm import BSplineBasis, Domain, PlanarMap
    >>> from torchppm.certificate import certify
    >>> b = BSplineBasis(Domain.from_shape(32, 32), 6)
    >>> g = torch.Generator().manual_seed(2)
    >>> m = PlanarMap(b, 0.08 * torch.randn(1, b.n, 2, generator=g, dtype=torch.float64))
    >>> plain, c = certify(m, K=2.0), certify_tight(m, K=2.0)
    >>> round(plain.max_distortion_on_points, 2), round(plain.k_max, 2), round(c.k_max, 2)
    (1.68, 2.15, 1.88)
    """
    if not isinstance(pmap, PlanarMap):
        raise TypeError(f"pmap: expected a torchppm PlanarMap, got {type(pmap).__name__}")
    if pmap.batch_size != 1:
        raise ValueError(f"pmap: certify_tight takes one map, got a batch of {pmap.batch_size}")
    from .batched import certify_batch   # the one implementation of the pass (it imports this module)

    return certify_batch(pmap, domain, K=K, tight=True, target=target, **kwargs)[0]


def tight_aim(D: float, target: float) -> float:
    """The bound the finer pass aims at for a map of largest distortion ``D`` on the first
    grid's points: ``target``, or :data:`ABOVE_POINTS` ``D`` where the points reach it.

    >>> tight_aim(1.9, 2.0), tight_aim(2.0, 2.0)
    (2.0, 2.1)
    """
    return target if D < target else ABOVE_POINTS * D


def tight_fill_distance(D: float, k_max: Optional[float], h: float, points: int, target: float,
                        cap: int) -> Optional[float]:
    """The fill distance of :func:`certify_tight`'s finer pass for a certificate of collocation
    distortion ``D``, bound ``k_max`` (``None``: not certified) on ``points`` points of fill
    distance ``h``, or ``None`` when no pass is due (the bound is within ``target``, or within
    :data:`ABOVE_POINTS` ``D`` for points above it; a fold; ``cap`` points leave no finer grid).
    The pass aims at ``T = target`` (``ABOVE_POINTS D`` when ``D >= target``: no grid proves
    less than the points show): ``h' = r h`` with ``r = 0.8 (T - D) / (k_max - D)`` (0.25
    without a bound) in ``[1/16, 1/2]`` and at least ``1.05 sqrt(points / cap)`` (the local
    bound exceeds ``D`` by about ``L h``).

    >>> round(tight_fill_distance(2.5, 4.3, 0.01, 150_000, 3.0, 16_000_000), 6)   # r = 0.8 * 0.5 / 1.8
    0.002222
    >>> tight_fill_distance(2.5, 2.9, 0.01, 150_000, 3.0, 16_000_000) is None    # already within
    True
    >>> round(tight_fill_distance(2.0, 2.5, 0.01, 150_000, 2.0, 16_000_000), 6)  # aims at 2.1: r = 0.16
    0.0016
    """
    if not math.isfinite(D) or (k_max is not None and k_max <= target):
        return None
    aim = tight_aim(D, target)
    if k_max is not None and k_max <= aim:
        return None
    r = 0.25 if k_max is None else 0.8 * (aim - D) / max(k_max - D, 1e-12)
    r = max(min(0.5, max(1.0 / 16.0, r)), 1.05 * (points / cap) ** 0.5)
    return None if r >= 0.95 else h * r


def refine_note(k_max: Optional[float], target: float, h: float, h_fine: float,
                fraction: Optional[float] = None) -> str:
    """The note of a certificate that a finer pass (:func:`tight_fill_distance`) replaced; with
    ``fraction``, the pass refined only the parts of the domain above its aim, that fraction of it
    (:func:`~torchppm.certificate.bands.tight_bands`).

    >>> refine_note(2.3, 2.0, 0.01, 0.0025, 0.375)
    'refined: the bound 2.3 exceeded 2 at h = 0.01; the parts above it (38 % of the domain) at h = 0.0025'
    """
    was = "(none)" if k_max is None else f"{k_max:.4g}"
    if fraction is not None:
        return (f"refined: the bound {was} exceeded {target:g} at h = {h:.3g}; the parts above it "
                f"({100 * fraction:.0f} % of the domain) at h = {h_fine:.3g}")
    return f"refined: the bound {was} exceeded {target:g} at h = {h:.3g}; this grid has h = {h_fine:.3g}"
