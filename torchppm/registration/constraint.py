"""The projection step of registration: each pair's map onto the certified-distortion set.

After every optimiser step the map of each pair is replaced by the closest map (L2 metric of
the displacement) whose distortion is at most ``K`` on the active set with frames -- the cone
program of :class:`torchppm.projection.Projector`, which also updates the active set and the
frames, and skips the solve when the step already satisfies the bound on all of ``Z``.
"""
from __future__ import annotations

from typing import Any, List, Optional, Tuple

import torch

from ..bases import Basis
from ..projection import Projector

__all__ = ["LevelProjection"]


class LevelProjection:
    """The projector of one level and the per-pair projection states.

    Args:
        basis: the level's basis.
        theta: ``(B, n + 3, 2)`` the maps the level starts from (their frames start the states).
        K, kind, collocation, delta, optimise_affine: see :class:`~torchppm.projection.Projector`.

    >>> from torchppm import BSplineBasis, Domain
    >>> b = BSplineBasis(Domain.from_shape(16, 16), (4, 4))
    >>> th = torch.zeros(1, b.n + 3, 2, dtype=torch.float64); th[0, b.n, 0] = th[0, b.n + 1, 1] = 1.0
    >>> proj = LevelProjection(b, th, K=2.0, collocation=8)
    >>> t, rep = proj.project(0, th[0])
    >>> t is None, rep.status  # the identity satisfies the bound: no solve
    (True, 'skipped')
    """

    def __init__(self, basis: Basis, theta: torch.Tensor, K: float, kind: str = "iso", collocation: Any = 64,
                 delta: Optional[float] = None, optimise_affine: bool = False) -> None:
        self.projector = Projector(basis, K=K, kind=kind, collocation=collocation, delta=delta,
                                   optimise_affine=optimise_affine)
        self.states = [self.projector.new_state(theta[b].cpu()) for b in range(theta.shape[0])]

    def project(self, b: int, theta: torch.Tensor) -> Tuple[Optional[torch.Tensor], Any]:
        """Project pair ``b``'s map ``theta: (n + 3, 2)``; returns the projected ``(n + 3, 2)``
        (``None`` when the solve was skipped: the map is kept) and the
        :class:`~torchppm.projection.ProjectionReport`."""
        t, r = self.projector.project(theta.cpu(), self.states[b])
        return (None if r.status == "skipped" else t), r

    def active_sizes(self) -> List[int]:
        """Size of each pair's active set."""
        return [len(s.active) for s in self.states]
