"""The three control strategies of paper Sec. 4 applied to a handle deformation.

:func:`certify_deformation` certifies the current map of a :class:`torchppm.deform.Deformer`
on the whole domain:

1. certify the map at the bound ``K`` enforced on the collocation points, on a dense grid
   (bound (11) / (13));
2. the fill distance that certifies a wanted ``K_max`` from ``K`` (eq. 14 / 15), with the
   current map's modulus, then certify on that grid;
3. the bound ``K`` to enforce on the points for ``K_max`` at the collocation fill distance
   (eq. 16 / 17): set it on the deformer, re-solve with the last handles and certify. The
   modulus depends on the coefficients, so this repeats while the re-solved map's modulus asks
   for a smaller ``K``.

The equations themselves are :func:`~torchppm.certificate.bounds.strategy2` and
:func:`~torchppm.certificate.bounds.strategy3`; this module only drives them.
"""
from __future__ import annotations

import logging
import math
from typing import Any, Dict, Optional

import torch

from .._checks import check_choice, check_int, check_K
from ..bases import on_lattice
from .bounds import strategy2, strategy3
from .certifier import METHODS, Certificate, certify
from .local_bound import local_modulus
from .moduli import Modulus, paper_modulus

__all__ = ["certify_deformation"]

log = logging.getLogger(__name__)


def certify_deformation(deformer: Any, K_max: Optional[float] = None, strategy: Optional[int] = None,
                        method: str = "local", max_rounds: int = 3, **kw: Any) -> Certificate:
    """Certify the current map of ``deformer`` on the whole domain (paper Sec. 4).

    Args:
        deformer: a :class:`torchppm.deform.Deformer` (its ``pmap``, ``basis``, ``kind``,
            ``delta``, ``K``, ``collocation``; strategy 3 also sets ``K`` and calls ``solve``
            with ``last_handles``).
        K_max: the distortion bound wanted everywhere (strategies 2 and 3).
        strategy: 1, 2 or 3 (see the module); default 1 without ``K_max``, 2 with it.
        method: ``"local"`` (B-spline local bound, the paper's for other bases) or ``"paper"``
            (eq. 9); the modulus of strategies 2 and 3 and the method of ``certify``.
        max_rounds: re-solves of strategy 3 at most.
        **kw: passed to :func:`~torchppm.certificate.certify` (``h`` for strategy 1,
            ``max_points``, ``device``, ``boundary``).
    Returns:
        a :class:`~torchppm.certificate.Certificate` (``certified`` says whether a bound was
        proven; with ``K_max``, compare ``k_max <= K_max``).
    Raises:
        ValueError: bad arguments, or a strategy that cannot reach ``K_max`` (with the reason).

    >>> from torchppm import BSplineBasis, Deformer, Domain
    >>> d = Deformer(BSplineBasis(Domain.from_shape(16, 16), (4, 4)), K=2.0, collocation=8)
    >>> c = certify_deformation(d, K_max=3.0)  # strategy 2 on the identity map
    >>> c.certified, round(c.k_max, 6)
    (True, 1.0)
    """
    if strategy is None:
        strategy = 1 if K_max is None else 2
    strategy = check_int(strategy, "strategy", lo=1, hi=3)
    method = check_choice(method, "method", METHODS)
    max_rounds = check_int(max_rounds, "max_rounds", lo=1)
    if strategy in (2, 3):
        if K_max is None:
            raise ValueError(f"K_max: strategy {strategy} needs the wanted global bound K_max")
        K_max = check_K(K_max, "K_max")
    kind_kw: Dict[str, Any] = dict(kind=deformer.kind, method=method)
    if deformer.kind == "conf":
        kind_kw["delta"] = deformer.delta
    if strategy == 3:
        return _strategy3(deformer, K_max, max_rounds, kind_kw, kw)
    K = _enforced_K(deformer)
    dom = deformer.basis.domain
    if strategy == 1:
        return certify(deformer.pmap, dom, K=K, **kind_kw, **kw)
    if "h" in kw:
        raise ValueError("h: strategy 2 computes the fill distance itself; use strategy 1 to give h")
    delta = deformer.delta if deformer.kind == "conf" else None
    r = strategy2(K, K_max, _modulus(deformer, method), kind=deformer.kind, delta=delta)
    if not r.ok:
        raise ValueError(f"K_max: strategy 2 cannot reach {K_max:g} from K={K:g}: {r.reason}")
    h = float(r.value)
    if not math.isfinite(h):  # affine map: any grid certifies
        h = deformer.collocation.fill_distance
    log.info("certify: strategy 2, K=%g, K_max=%g -> h=%.4g", K, K_max, h)
    return certify(deformer.pmap, dom, K=K, h=h, **kind_kw, **kw)


def _enforced_K(deformer: Any) -> float:
    """``K`` for the certificate: the enforced bound, or for ``K=None`` the maximum on ``Z``."""
    if deformer.K is not None:
        return deformer.K
    D = float(deformer.distortion().max())
    return D if math.isfinite(D) else 1.0


def _modulus(deformer: Any, method: str) -> Modulus:
    """The modulus of ``Sigma``, ``sigma`` of the deformer's current map (local or eq. 9)."""
    basis = deformer.basis
    c = deformer.pmap.coeffs.detach().to(torch.float64)
    if method == "local" and on_lattice(basis):
        return local_modulus(basis, c)[0]
    if not basis.has_modulus:
        raise ValueError(f"basis: no gradient modulus is known for basis {basis.name!r}")
    return paper_modulus(basis, c)[0]


def _strategy3(deformer: Any, K_max: float, max_rounds: int, kind_kw: Dict[str, Any],
               kw: Dict[str, Any]) -> Optional[Certificate]:
    """Strategy 3 (eq. 16 / 17): lower ``K`` on the points until the certificate reaches ``K_max``."""
    handles = deformer.last_handles
    if handles is None:
        raise ValueError("src: strategy 3 re-solves with the last handles; call solve() first")
    if "h" in kw:
        raise ValueError("h: strategy 3 certifies at the collocation fill distance")
    h = deformer.collocation.fill_distance
    delta = deformer.delta if deformer.kind == "conf" else None
    cert = None
    for rnd in range(max_rounds):
        r = strategy3(K_max, h, _modulus(deformer, kind_kw["method"]), kind=deformer.kind, delta=delta)
        if not r.ok:
            raise ValueError(f"K_max: strategy 3 cannot reach {K_max:g} at the collocation fill "
                             f"distance h={h:.4g}: {r.reason}; use a finer collocation grid")
        K_pts = float(r.value)
        if cert is not None and not K_pts < deformer.K:
            break  # the modulus of the re-solved map asks for no smaller K: no progress
        log.info("certify: strategy 3 round %d, K_max=%g, h=%.4g -> K=%.6g", rnd + 1, K_max, h, K_pts)
        deformer.K = K_pts
        deformer.solve(*handles)
        cert = certify(deformer.pmap, deformer.basis.domain, K=deformer.K, h=h, **kind_kw, **kw)
        if cert.certified and cert.k_max <= K_max:
            break
    return cert
