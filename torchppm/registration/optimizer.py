"""The per-level optimiser of registration: one independent optimiser per image pair.

Adam (default) or L-BFGS on the coefficients (and on the affine part for bases that do not
reproduce affine maps), with

* a step of about ``lr`` in displacement for every basis (the coefficient step is divided by
  the basis' overlap gain ``max sum_i |f_i|``; B-splines: 1); with ``nodal = Phi`` the
  variables are the displacements at the basis' centres, ``u = Phi c``, and the step is ``lr``
  (:func:`~torchppm.registration.levels.nodal_matrix`: thin-plate splines);
* Adam's step halved when the loss stalls (``ReduceLROnPlateau``: a fixed step never settles);
  with stochastic steps, halved at every observed full loss without progress (a decaying gain,
  as in stochastic approximation), and the level ends when the step is small;
* the best iterate: each loss is measured at the map before the step, and the level ends at
  the best map seen (projected when the level ends, :func:`~torchppm.registration.levels.end_pair`:
  it may be one of the free steps between projections);
* convergence per pair: the loss improved by less than ``tol`` (relative) over ``patience``
  iterations, the step became tiny, the gradient fell below Adam's ``eps`` (a stationary
  point: gradients that small are resampling noise), or ``max_iter``.
"""
from __future__ import annotations

import math
from typing import Any, Callable, List, Optional

import torch

from .._optim import Adam, ReduceOnPlateau
from ..mapping import PlanarMap

__all__ = ["LevelOptimizer", "PLATEAU_THRESHOLD"]

#: Adam on every pixel halves its step after 3 steps none of which lowers the best loss by this
#: much (relative). On a level where the bound binds, Adam's free steps leave the bound and the
#: projections every few steps bring the map back: the best loss falls by a few 1e-4 per cycle
#: for dozens of steps while the map hardly moves (bundled ``swirl``, 128^2 level: loss 0.02655
#: -> 0.02573 and EPE 1.61 -> 1.58 px over its last 55 of 136 steps), and a threshold of 1e-4
#: never halved the step there. 1e-3: ``swirl`` 261 -> 234 iterations, 41 -> 34 projections,
#: EPE 0.0981 -> 0.0982 px (at K=2: 269 -> 255, 0.350 -> 0.358 px); ``smooth`` with LNCC 224
#: -> 186, 0.043 -> 0.046 px; the other bundled pairs the same iterates
PLATEAU_THRESHOLD = 1e-3


class LevelOptimizer:
    """Optimisation variables and optimisers of the ``B`` pairs at one level.

    Args:
        pmap: the level's map (``B`` items); its coefficients start the variables.
        lr: step in model units (Adam's learning rate for the affine part; the coefficients'
            is ``lr / gain``).
        gain: the basis' overlap gain ``max_x sum_i |f_i(x)|`` (at least 1).
        optimizer: ``"adam"`` or ``"lbfgs"`` (strong-Wolfe line search, one iteration per step).
        adam_eps: Adam's ``eps``, also the gradient size that counts as stationary.
        optimise_affine: optimise the affine part too.
        tol, patience, max_iter: the convergence test (see the module).
        stochastic: the step losses are estimates (a sub-sampled similarity); the best iterate
            then comes from the full losses passed to :meth:`observe`.
        nodal: ``(n, n)`` the basis' values at its centres ``Phi`` (invertible): the variables
            are then ``u = Phi c`` (:meth:`coeffs` gives ``c``; ``None``: the coefficients).

    >>> from torchppm import BSplineBasis, Domain, PlanarMap
    >>> pm = PlanarMap(BSplineBasis(Domain.from_shape(16, 16), (4, 4)))
    >>> opt = LevelOptimizer(pm, lr=0.01, gain=1.0)
    >>> loss = lambda b, c, a: ((c - 0.1) ** 2).sum(dim=(1, 2))  # minimum at c = 0.1
    >>> for it in range(3):
    ...     _ = opt.step(0, loss)
    >>> round(float(opt.theta(0)[:pm.basis.n].mean()), 2)  # three Adam steps of about 0.01
    0.03
    """

    def __init__(self, pmap: PlanarMap, lr: float, gain: float, optimizer: str = "adam", adam_eps: float = 1e-4,
                 optimise_affine: bool = False, tol: float = 1e-3, patience: int = 10, max_iter: int = 150,
                 stochastic: bool = False, nodal: Optional[torch.Tensor] = None) -> None:
        self.B = pmap.batch_size
        self.n = pmap.basis.n
        # nodal variables: the displacements at the basis' centres, ``u = Phi c``
        self._phi = None if nodal is None else nodal.detach().to(pmap.coeffs)
        self._phi_inv = None if nodal is None else torch.linalg.inv(nodal.detach().double()).to(pmap.coeffs)
        self.lr, self.gain, self.kind, self.adam_eps = lr, gain, optimizer, adam_eps
        self.optimise_affine = optimise_affine
        self.tol, self.patience, self.max_iter = tol, patience, max_iter
        self.stochastic = bool(stochastic)
        self._affine = [pmap.affine[b].detach().clone() for b in range(self.B)]
        self.leaves: List[List[torch.Tensor]] = []
        for b in range(self.B):
            c0 = pmap.coeffs[b].detach()
            lv = [(c0 if self._phi is None else self._phi @ c0).clone().requires_grad_(True)]
            if optimise_affine:
                lv.append(pmap.affine[b].detach().clone().requires_grad_(True))
            self.leaves.append(lv)
        self._opts = [self._make(b) for b in range(self.B)]
        # Adam: halve the step when the loss stalls (a fixed step never settles)
        # (stochastic steps: see :meth:`_decay`)
        self._scheds = [ReduceOnPlateau(o, factor=0.5, patience=3, threshold=PLATEAU_THRESHOLD)
                        if optimizer == "adam" and not self.stochastic else None for o in self._opts]
        self._ref = [math.inf] * self.B  # stochastic steps: the full loss that counts as progress
        self.losses: List[List[float]] = [[] for _ in range(self.B)]
        self._stationary = [False] * self.B
        self._best: List[Optional[torch.Tensor]] = [None] * self.B
        self._min = [math.inf] * self.B
        #: why each pair's level ended: ``"converged"`` (loss stalled, step or gradient tiny),
        #: ``"max_iter"``, or ``None`` while it runs
        self.reasons: List[Optional[str]] = [None] * self.B

    def _make(self, b: int) -> Any:
        leaves = self.leaves[b]
        if self.kind == "lbfgs":
            return torch.optim.LBFGS(leaves, lr=1.0, max_iter=1, max_eval=8, history_size=10,
                                     line_search_fn="strong_wolfe", tolerance_grad=1e-9,
                                     tolerance_change=1e-12)
        # a coefficient step moves f by up to ``gain`` times as much (sum_i |f_i| <= gain); scale it
        # so that every basis takes steps of about ``lr`` in displacement (B-splines: gain 1)
        groups = [{"params": [leaves[0]], "lr": self.lr / self.gain}]
        if len(leaves) > 1:
            groups.append({"params": leaves[1:], "lr": self.lr})
        return Adam(groups, lr=self.lr, eps=self.adam_eps)  # torch.optim.Adam's update (torchppm._optim)

    def full_steps(self, b: int) -> bool:
        """Whether pair ``b``'s steps take the level's whole lattice (not a sub-sampled one)."""
        return not self.stochastic

    def step_projection(self, b: int) -> Any:
        """The projection report of pair ``b``'s last step when the step itself projected its
        map (projected Gauss-Newton steps); ``None`` here.

        >>> from torchppm import BSplineBasis, Domain
        >>> opt = LevelOptimizer(PlanarMap(BSplineBasis(Domain.from_shape(8, 8), (4, 4))), lr=0.01, gain=1.0)
        >>> opt.step_projection(0) is None
        True
        """
        return None

    def coeffs(self, b: int) -> torch.Tensor:
        """``(n, 2)`` coefficients of pair ``b`` (differentiable in the variables)."""
        u = self.leaves[b][0]
        return u if self._phi_inv is None else self._phi_inv @ u

    def affine(self, b: int) -> torch.Tensor:
        """``(2, 3)`` affine part of pair ``b`` (a variable when optimised, else fixed)."""
        return self.leaves[b][1] if self.optimise_affine else self._affine[b]

    def theta(self, b: int) -> torch.Tensor:
        """``(n + 3, 2)`` current parameters of pair ``b`` (detached)."""
        return torch.cat([self.coeffs(b).detach(), self.affine(b).detach().T], dim=0)

    def set_theta(self, b: int, theta: torch.Tensor) -> None:
        """Set pair ``b`` to ``theta: (n + 3, 2)`` (e.g. after a projection); L-BFGS restarts
        (its curvature pairs are stale)."""
        with torch.no_grad():
            c = theta[:self.n].to(self.leaves[b][0])
            self.leaves[b][0].copy_(c if self._phi is None else self._phi @ c)
            if self.optimise_affine:
                self.leaves[b][1].copy_(theta[self.n:].T.to(self.leaves[b][1]))
        if self.kind == "lbfgs":
            self._opts[b] = self._make(b)

    def step(self, b: int, loss: Callable[[int, torch.Tensor, torch.Tensor], torch.Tensor]) -> float:
        """One optimiser step of pair ``b`` on ``loss(b, coeffs (1, n, 2), affine (1, 2, 3)) -> (1,)``;
        returns the loss at the map before the step and records the best iterate."""
        opt, leaves = self._opts[b], self.leaves[b]

        def closure():
            opt.zero_grad()
            value = loss(b, self.coeffs(b)[None], self.affine(b)[None]).sum()
            value.backward()
            return value

        before = self.theta(b)
        if self.kind == "adam":
            with torch.enable_grad():
                value = float(closure().detach())
        else:
            value = float(opt.step(closure).detach())
        # a gradient below Adam's eps is resampling noise: the pair is at a stationary point (a
        # sub-sampled gradient is a mean over thousands of pixels too: the same test holds)
        grads = [p.grad for p in leaves if p.grad is not None]
        self._stationary[b] = bool(grads) and max(float(g.abs().max()) for g in grads) < self.adam_eps
        if self.kind == "adam" and not (self.stochastic and self._stationary[b]):
            # (a stationary sub-sampled step is not taken: Adam would turn the noise into a full
            # step, and the level ends at its next observation, see :meth:`finished`)
            opt.step()
        if self.stochastic:  # an estimate: the best iterate comes from :meth:`observe`
            return value
        if value < self._min[b]:
            self._min[b] = value
            self._best[b] = before  # the loss was measured at the map before the step
        return value

    def observe(self, b: int, value: float) -> None:
        """Record the full loss ``value`` of pair ``b``'s current map (stochastic steps: the
        best iterate is chosen among the observed maps)."""
        if value < self._min[b]:
            self._min[b] = value
            self._best[b] = self.theta(b)

    def _decay(self, b: int, value: float) -> None:
        """The decaying gain of stochastic steps: the full loss ``value`` is observed only every
        few iterations and, near the optimum, sits on the noise floor of the estimated gradient
        (a fixed step keeps the iterate a step's size away from it); every observation that does
        not improve on the last reference by ``tol`` (relative) halves the step, so the level ends
        (step below 1/32 of ``lr``) after a few observations without progress."""
        ref = self._ref[b]
        if value < ref - self.tol * max(abs(ref), 1e-12) if math.isfinite(ref) else True:
            self._ref[b] = value
            return
        for g in self._opts[b].param_groups:
            g["lr"] *= 0.5

    def finished(self, b: int, value: float, iteration: int) -> bool:
        """Record the loss ``value`` of pair ``b`` at ``iteration`` (0-based) and test convergence;
        a finished pair is reset to its best iterate."""
        L = self.losses[b]
        L.append(value)
        if self._scheds[b] is not None:
            self._scheds[b].step(value)
        elif self.stochastic and self.kind == "adam":
            self._decay(b, value)
        small = self._opts[b].param_groups[0]["lr"] < self.lr / self.gain / 32
        p = self.patience
        stalled = len(L) > p and L[-p - 1] - min(L[-p:]) < self.tol * max(abs(L[-p - 1]), 1e-12)
        stalled = stalled and not (self.stochastic and self.kind == "adam")  # the step decides (:meth:`_decay`)
        if stalled or small or self._stationary[b] or iteration + 1 >= self.max_iter:
            self.reasons[b] = "converged" if (stalled or small or self._stationary[b]) else "max_iter"
            if self._best[b] is not None:
                self.set_theta(b, self._best[b])
            return True
        return False
