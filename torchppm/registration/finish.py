"""The end of a registration: certify the final map(s) and assemble the result.

:meth:`torchppm.register.Registration.result` calls :func:`assemble_result`: the warped moving
image and the displacement (pixels) of the final map, one certificate per pair
(:func:`certify_within`), one QC report per pair, the stopping status of each pair, the
hard-landmark check and the landmark summary.
"""
from __future__ import annotations

import dataclasses
import logging
import time
from typing import Any, Dict

import torch
import torch.nn.functional as F

from ..mapping import PlanarMap
from ..qc import qc_report
from ..warp import ALIGN_CORNERS, sampling_grid
from .inputs import LandmarkError, landmark_errors, landmark_summary
from .result import RegistrationResult

__all__ = ["assemble_result", "certify_within", "HARD_TOL_PX", "REFINE_MAX_POINTS"]

#: the registration's messages keep the logger of :mod:`torchppm.register`
log = logging.getLogger("torchppm.register")

#: hard landmarks are met by the returned map to this many pixels (the projection's equality
#: constraints hold to the solver's tolerance, ~1e-8 model units)
HARD_TOL_PX = 0.1
#: the most grid points of the finer second certificate of :func:`certify_within` (a 4000^2
#: grid; ~0.1 s on the CPU for a 19 x 19 B-spline map)
REFINE_MAX_POINTS = 16_000_000


def certify_within(pmap: PlanarMap, domain: Any, K: float, **kwargs: Any) -> Any:
    """:func:`torchppm.certificate.certify` of one map ``pmap`` on ``domain``, with a second pass
    on a finer grid when the bound exceeds ``K`` although the points are within it.

    The automatic grid is planned for a bound of ``2 K`` (strategy 2 of ``certify``), so a map
    whose collocation distortion ``D_Z`` sits near ``K`` can certify well above ``K``; the local
    bound exceeds ``D_Z`` by about ``L h``, so the second pass takes ``h' = r h`` with
    ``r = 0.8 (K - D_Z) / (k_max - D_Z)`` in ``[1/16, 1/2]`` (at most :data:`REFINE_MAX_POINTS`
    points, or ``max_points`` when given) and the tighter of the two certificates is returned
    (both are proofs; a note says which grid). A given ``h`` in ``kwargs`` is used as it is.
    Measured on a generated MI pair (``benchmarks/optimizers.py`` pair 11, ``K = 3``): ``k_max``
    4.30 with ``D_Z`` 2.50 on 150k points, 2.76 on 3.1M points, 0.11 s for both passes.

    >>> from torchppm import BSplineBasis, Domain
    >>> from torchppm.certificate import certify
    >>> b = BSplineBasis(Domain.from_shape(32, 32), 6)
    >>> g = torch.Generator().manual_seed(2)
    >>> m = PlanarMap(b, 0.08 * torch.randn(1, b.n, 2, generator=g, dtype=torch.float64))
    >>> plain, c = certify(m, K=2.0), certify_within(m, b.domain, 2.0)
    >>> round(plain.max_distortion_on_points, 2), round(plain.k_max, 2), round(c.k_max, 2)
    (1.68, 2.15, 1.88)
    """
    from ..certificate import certify

    cert = certify(pmap, domain, K=K, **kwargs)
    D = cert.max_distortion_on_points
    if ("h" in kwargs and kwargs["h"] is not None) or not cert.points_within_K or not D < K:
        return cert
    if cert.k_max is not None and cert.k_max <= K:
        return cert
    cap = min(REFINE_MAX_POINTS, kwargs.get("max_points") or REFINE_MAX_POINTS)
    r = 0.25 if cert.k_max is None else 0.8 * (K - D) / max(cert.k_max - D, 1e-12)
    r = max(min(0.5, max(1.0 / 16.0, r)), 1.05 * (cert.points_evaluated / cap) ** 0.5)
    if r >= 0.95:   # the points allowed leave no finer grid
        return cert
    fine = certify(pmap, domain, K=K, h=cert.fill_distance * r, **kwargs)
    if fine.k_max is None or (cert.k_max is not None and fine.k_max >= cert.k_max):
        return cert
    note = (f"refined: the bound {'(none)' if cert.k_max is None else f'{cert.k_max:.4g}'} exceeded K = {K:g} "
            f"at h = {cert.fill_distance:.3g}; this grid has h = {fine.fill_distance:.3g}")
    return dataclasses.replace(fine, notes=tuple(fine.notes) + (note,),
                               seconds=cert.seconds + fine.seconds)


def assemble_result(reg: Any) -> RegistrationResult:
    """Certify the final map(s) of ``reg`` (a finished or stopped
    :class:`~torchppm.register.Registration`) and assemble the :class:`RegistrationResult`.

    The warped image is ``(B, C, H, W)`` float32, the displacement ``(B, H, W, 2)`` pixels.
    Raises :class:`~torchppm.registration.inputs.LandmarkError` when the map misses a hard
    landmark by more than :data:`HARD_TOL_PX` pixels.

    >>> from torchppm.register import Registration
    >>> img = torch.rand(1, 16, 16, generator=torch.Generator().manual_seed(0))
    >>> assemble_result(Registration(img, img, metric="ssd", grid=5, levels=1, max_iter=1)).statuses
    ['no_motion']
    """
    pmap = reg.pmap.detached_copy()
    with torch.no_grad():
        grid = sampling_grid(pmap, reg.domain.shape).to(torch.float32)
        warped = F.grid_sample(reg.moving, grid, mode="bilinear", padding_mode="border",
                               align_corners=ALIGN_CORNERS)
        disp = pmap.displacement()
    certs = []
    for b in range(reg.B):
        one = PlanarMap(pmap.basis, pmap.coeffs[b:b + 1], pmap.affine[b:b + 1])
        # unconstrained runs (K=None) are still certified; K only plans the check grid there
        kw: Dict[str, Any] = dict(kind=reg.kind)
        if reg.delta is not None:
            kw["delta"] = reg.delta
        kw.update(reg.certify_kwargs)
        K = kw.pop("K", reg.K)
        if reg.K is None:
            from ..certificate import certify
            certs.append(certify(one, reg.domain, K=10.0 if K is None else K, **kw))
        else:
            certs.append(certify_within(one, reg.domain, K, **kw))
    qcs = [qc_report(disp[b].cpu()) for b in range(reg.B)]
    moved = disp.flatten(1).abs().amax(1)
    statuses = ["no_motion" if float(moved[b]) < 1e-3 else (reg.reasons[b] or "max_iter")
                for b in range(reg.B)]
    for b, st in enumerate(statuses):
        if st != "converged":
            log.warning("registration%s: %s", f" (pair {b})" if reg.B > 1 else "",
                        "the map did not move (the identity)" if st == "no_motion"
                        else "max_iter reached while the loss was still improving")
    if reg._handles is not None:  # every projection met them; never return a silent violation
        worst = float(landmark_errors(pmap, *reg._handles).max())
        if not worst <= HARD_TOL_PX:
            raise LandmarkError(f"landmarks: the final map misses a hard landmark by {worst:.3g} px "
                                f"(> {HARD_TOL_PX} px)")
    lms = None if reg.landmarks is None else landmark_summary(pmap, *reg.landmarks, reg.landmark_weight)
    return RegistrationResult(map=pmap, warped=warped, displacement=disp, certificates=certs, qcs=qcs,
                              history=reg.history, seconds=time.perf_counter() - reg._t0,
                              settings=reg.settings, statuses=statuses, affine=reg.start_affine,
                              landmarks=lms)
