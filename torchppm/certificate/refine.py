"""A certificate as tight as a second, finer grid makes it (:func:`certify_tight`).

>>> from torchppm import BSplineBasis, Domain, PlanarMap
>>> round(certify_tight(PlanarMap(BSplineBasis(Domain.from_shape(16, 16), 6)), K=2.0).k_max, 9)
1.0
"""
from __future__ import annotations

import dataclasses
from typing import Any, Optional

from .._checks import check_K
from ..domain import Domain
from ..mapping import PlanarMap
from .certifier import Certificate, certify

__all__ = ["certify_tight", "REFINE_MAX_POINTS"]

#: the most grid points of the finer second certificate of :func:`certify_tight` (a 4000^2
#: grid; ~0.1 s on the CPU for a 19 x 19 B-spline map)
REFINE_MAX_POINTS = 16_000_000


def certify_tight(pmap: PlanarMap, domain: Optional[Domain] = None, K: float = 3.0, target: Optional[float] = None,
                  **kwargs: Any) -> Certificate:
    """:func:`~torchppm.certificate.certify` of one map ``pmap`` on ``domain`` (default the
    basis' domain), with a second pass on a finer grid when the bound exceeds ``target``
    (default ``K``) although the points are within it (what a registration's result uses).

    The automatic grid is planned for a bound of ``2 K`` (strategy 2 of ``certify``), so a map
    whose collocation distortion ``D_Z`` sits near ``K`` can certify well above ``K``; the local
    bound exceeds ``D_Z`` by about ``L h``, so the second pass takes ``h' = r h`` with
    ``r = 0.8 (T - D_Z) / (k_max - D_Z)`` in ``[1/16, 1/2]`` (``T`` the target) (at most :data:`REFINE_MAX_POINTS`
    points, or ``max_points`` when given) and the tighter of the two certificates is returned
    (both are proofs; a note says which grid). A given ``h`` in ``kwargs`` is used as it is.
    Measured on a generated MI pair (``benchmarks/optimizers.py`` pair 11, ``K = 3``): ``k_max``
    4.30 with ``D_Z`` 2.50 on 150k points, 2.76 on 3.1M points, 0.11 s for both passes.

    Args:
        pmap: one map (batch size 1); domain, K, ``kwargs``: as :func:`~torchppm.certificate.certify`.
        target: the bound to reach everywhere (default ``K``; ``>= 1``).
    Returns:
        the :class:`~torchppm.certificate.Certificate` with the smaller ``k_max``.

    >>> import torch
    >>> from torchppm import BSplineBasis, Domain, PlanarMap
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
    T = float(K) if target is None else check_K(target, "target")
    cert = certify(pmap, domain, K=K, **kwargs)
    D = cert.max_distortion_on_points
    if ("h" in kwargs and kwargs["h"] is not None) or not D < T:
        return cert
    if cert.k_max is not None and cert.k_max <= T:
        return cert
    cap = min(REFINE_MAX_POINTS, kwargs.get("max_points") or REFINE_MAX_POINTS)
    r = 0.25 if cert.k_max is None else 0.8 * (T - D) / max(cert.k_max - D, 1e-12)
    r = max(min(0.5, max(1.0 / 16.0, r)), 1.05 * (cert.points_evaluated / cap) ** 0.5)
    if r >= 0.95:   # the points allowed leave no finer grid
        return cert
    fine = certify(pmap, domain, K=K, h=cert.fill_distance * r, **kwargs)
    if fine.k_max is None or (cert.k_max is not None and fine.k_max >= cert.k_max):
        return cert
    note = (f"refined: the bound {'(none)' if cert.k_max is None else f'{cert.k_max:.4g}'} exceeded {T:g} "
            f"at h = {cert.fill_distance:.3g}; this grid has h = {fine.fill_distance:.3g}")
    return dataclasses.replace(fine, notes=tuple(fine.notes) + (note,),
                               seconds=cert.seconds + fine.seconds)
