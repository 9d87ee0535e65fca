"""The end of a registration: certify the final map(s) and assemble the result.

:meth:`torchppm.register.Registration.result` calls :func:`assemble_result`: the warped moving
image and the displacement (pixels) of the final map, one certificate per pair (all pairs in
one :func:`torchppm.certificate.certify_batch` call, with the finer pass of
:func:`~torchppm.certificate.certify_tight` where a bound exceeds ``K``), one QC report per
pair (distortions in the domain's physical units, like the certificates), the stopping status of
each pair, the hard-landmark check and the landmark summary.
"""
from __future__ import annotations

import logging
import time
from typing import Any, Dict

import torch

from ..certificate import certify_batch
from ..qc import qc_report
from ..sampler import sample
from ..warp import displacement_and_grid
from .inputs import LandmarkError, landmark_errors, landmark_summary
from .result import RegistrationResult

__all__ = ["assemble_result", "HARD_TOL_PX"]

#: the registration's messages keep the logger of :mod:`torchppm.register`
log = logging.getLogger("torchppm.register")

#: hard landmarks are met by the returned map to this many pixels (the projection's equality
#: constraints hold to the solver's tolerance, ~1e-8 model units)
HARD_TOL_PX = 0.1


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
        disp, grid = displacement_and_grid(pmap, reg.domain.shape)   # one evaluation on every pixel
        warped = sample(reg.moving, grid.to(torch.float32))
    # unconstrained runs (K=None) are still certified; K only plans the check grid there
    kw: Dict[str, Any] = dict(kind=reg.kind)
    if reg.delta is not None:
        kw["delta"] = reg.delta
    kw.update(reg.certify_kwargs)
    K = kw.pop("K", reg.K)
    t0 = time.perf_counter()
    if reg.K is None:
        certs = certify_batch(pmap, reg.domain, K=10.0 if K is None else K, **kw)
    else:
        certs = certify_batch(pmap, reg.domain, K=K, tight=True, **kw)
    cert_seconds = time.perf_counter() - t0
    # distortions of the physical map, like the certificates (det J and folds do not depend on it)
    qcs = [qc_report(disp[b].cpu(), spacing=reg.domain.spacing) for b in range(reg.B)]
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
                              landmarks=lms, certificate_seconds=cert_seconds,
                              affine_seconds=reg.affine_seconds)
