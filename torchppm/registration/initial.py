"""The starting map of the certified non-rigid stage (``init=`` of registration).

* ``"none"``: the identity;
* ``"rigid"`` / ``"similarity"`` / ``"affine"``: the affine stage of :mod:`torchppm.affine` on
  the registration's own pyramid and loss (same metric, masks, overlap and soft landmarks);
* a ``(2, 3)`` / ``(B, 2, 3)`` matrix in pixel coordinates (fixed -> moving), converted to model
  units by the domain;
* a :class:`~torchppm.mapping.PlanarMap`: its map, expressed over the first level's basis.

For a basis that reproduces affine maps the affine part is folded into the coefficients
(:func:`torchppm.affine.fold_affine`), so the projection and ``K`` act on the whole map.
"""
from __future__ import annotations

from typing import Any, Callable, List, Optional, Sequence, Tuple

import torch

from ..affine import affine_align, centre_of_mass, fold_affine
from ..domain import Domain
from ..mapping import PlanarMap
from .schedule import LevelSpec, transfer

__all__ = ["initial_theta"]


def initial_theta(init: Any, levels: Sequence[LevelSpec], domain: Domain, batch: int,
                  objective: Callable[[LevelSpec], Callable[..., torch.Tensor]],
                  fixed: torch.Tensor, moving: torch.Tensor, masks: Tuple[Optional[torch.Tensor], ...] = (None, None),
                  lr_px: float = 0.5, gauss_newton: Optional[str] = None
                  ) -> Tuple[Optional[torch.Tensor], Optional[torch.Tensor], List[dict]]:
    """``(theta (B, n + 3, 2) over levels[0].basis or None for the identity, the start affine
    (B, 2, 3) in pixels or None, the affine stage's records)``.

    Args:
        init: checked by :func:`torchppm.registration.inputs.check_init`.
        levels: the registration's levels, coarse to fine; domain: the images' domain.
        objective: ``objective(spec)`` -> the loss of a level (the registration's composition).
        fixed, moving: ``(B, C, H, W)`` images (centres of mass of the affine stage's start);
        masks: their optional masks.
        gauss_newton: the metric (``"ncc"`` / ``"ssd"``) when the affine stage takes Gauss-Newton
            steps (:func:`torchppm.affine.affine_align`), else ``None``.

    >>> from torchppm.registration import level_schedule
    >>> dom = Domain.from_shape(16, 16)
    >>> lv = level_schedule(dom, "bspline", 5, 1)
    >>> th, A, _ = initial_theta(torch.tensor([[[1.0, 0, 2], [0, 1, 0]]]), lv, dom, 1, None, None, None)
    >>> A[0, 0].tolist(), th.shape
    ([1.0, 0.0, 2.0], torch.Size([1, 28, 2]))
    """
    basis = levels[0].basis
    records: List[dict] = []
    if isinstance(init, str) and init == "none":
        return None, None, records
    if isinstance(init, PlanarMap):
        th = init.theta().detach().to(torch.float64).cpu()
        th = transfer(th.expand(batch, -1, -1).clone(), init.basis, basis)
        return fold_affine(basis, th), None, records
    if isinstance(init, str):
        com = None
        if fixed is not None:
            com = (centre_of_mass(moving, domain, masks[1]) - centre_of_mass(fixed, domain, masks[0])).cpu()
        objs = [objective(spec) for spec in levels]
        A, records = affine_align(objs, [s.basis for s in levels], domain, init, batch, lr_px=lr_px,
                                  com_shift=com, gauss_newton=gauss_newton)
    else:
        A = domain.affine_to_model(init)
    th = PlanarMap(basis, batch_size=batch).theta().detach().to(torch.float64).cpu().clone()
    th[:, basis.n:] = A.transpose(1, 2).cpu()
    return fold_affine(basis, th), domain.affine_to_pixel(A), records
