"""The per-level optimiser of Gauss-Newton steps (:mod:`torchppm.registration.gauss_newton`) and
the choice of a registration's optimiser.

:class:`GaussNewtonOptimizer` takes one Levenberg-Marquardt step per pair and iteration (every
pixel, or a fixed stride sub-lattice on very large levels); a candidate is kept only when it
satisfies the distortion bound on all of ``Z`` and lowers the loss. A pair whose candidates
keep hitting the bound continues the level with :class:`~torchppm.registration.optimizer.LevelOptimizer`'s
Adam and the projection, on the level's random sub-lattices where the level has them.
"""
from __future__ import annotations

import math
from typing import Any, Callable, List, Optional, Sequence, Tuple

import torch

from .gauss_newton import LAMBDA0, bending_matrix, gauss_newton_matrix, lm_step, surrogate_gradient
from .optimizer import LevelOptimizer
from .sampling import stride_lattice

__all__ = ["BOUND_HITS", "GAUSS_NEWTON_METRICS", "GaussNewtonOptimizer", "MAX_COEFFS", "MAX_PIXELS", "OPTIMIZERS",
           "affine_stage_metric", "choose_optimizer"]

#: the ``optimizer=`` choices of registration
OPTIMIZERS = ("auto", "gauss-newton", "adam", "lbfgs")
#: the metrics with Gauss-Newton steps
GAUSS_NEWTON_METRICS = ("ncc", "ssd", "mi")
#: ``optimizer="auto"`` takes Gauss-Newton steps up to this many coefficients on the finest level
#: (a dense ``2n x 2n`` Cholesky per candidate; bundled ``smooth``, grid 27 (1458): 0.35 s against
#: Adam's 0.74 s; grid 35 (2450): 1.14 s against 0.88 s)
MAX_COEFFS = 1600
#: a level of more pixels takes its Gauss-Newton steps on a fixed regular sub-lattice of at most
#: this many (:func:`~torchppm.registration.sampling.stride_lattice`)
MAX_PIXELS = 262144
#: candidates stopped by the distortion bound after which a pair continues with Adam
BOUND_HITS = 3


def choose_optimizer(optimizer: str, metric: str, basis: str, channels: int, landmarks: bool,
                     coeffs: int = 0) -> str:
    """The optimiser of a registration: ``"auto"`` is ``"gauss-newton"`` where it applies (metric
    ``"ncc"``, ``"ssd"`` or one-channel ``"mi"``, B-spline basis, no landmarks) and pays (at most
    :data:`MAX_COEFFS` coefficients ``2 n`` on the finest level), and ``"adam"`` elsewhere; an
    explicit ``"gauss-newton"`` where it does not apply raises ``ValueError``.

    >>> choose_optimizer("auto", "ncc", "bspline", 1, False), choose_optimizer("auto", "lncc", "bspline", 1, False)
    ('gauss-newton', 'adam')
    """
    if not isinstance(optimizer, str):
        raise TypeError(f"optimizer: expected a string, got {type(optimizer).__name__}")
    if optimizer not in OPTIMIZERS:
        raise ValueError(f"optimizer: expected one of {OPTIMIZERS}, got {optimizer!r}")
    why = ("the metric is " + repr(metric) if metric not in GAUSS_NEWTON_METRICS else
           "the basis is " + repr(basis) if basis != "bspline" else
           f"the images have {channels} channels (MI: one)" if channels != 1 and metric == "mi" else
           "landmarks are given" if landmarks else None)
    if optimizer == "gauss-newton" and why is not None:
        raise ValueError(f"optimizer: 'gauss-newton' needs metric 'ncc', 'ssd' or 'mi' (one channel), the "
                         f"B-spline basis and no landmarks; here {why} (use 'adam')")
    if optimizer == "auto":
        return "adam" if why is not None or coeffs > MAX_COEFFS else "gauss-newton"
    return optimizer


def affine_stage_metric(optimizer: str, metric: str, channels: int) -> Optional[str]:
    """The ``gauss_newton=`` of :func:`torchppm.affine.affine_align` for a registration with the
    (resolved) ``optimizer``: its metric when the affine stage takes Gauss-Newton steps (NCC and
    SSD on one channel; MI's surrogate steps were slower there), else ``None`` (Adam).

    >>> affine_stage_metric("gauss-newton", "ncc", 1), affine_stage_metric("gauss-newton", "mi", 1)
    ('ncc', None)
    """
    return metric if optimizer == "gauss-newton" and metric in ("ncc", "ssd") and channels == 1 else None


class GaussNewtonOptimizer(LevelOptimizer):
    """Levenberg-Marquardt steps of the ``B`` pairs at one B-spline level (see the module), with
    :class:`~torchppm.registration.optimizer.LevelOptimizer`'s Adam for a pair once the bound
    stops its candidates.

    Args:
        pmap: the level's map (the coefficients start the variables; the affine part is fixed:
            B-splines reproduce affine maps).
        objective: the level's loss (:class:`~torchppm.registration.objective.LevelObjective`).
        metric: ``"ncc"``, ``"ssd"`` or ``"mi"``.
        projection: the level's :class:`~torchppm.registration.constraint.LevelProjection`
            (``None``: no bound).
        channel_weights: the metric's channel weights (``None``: equal).
        lam0: the Levenberg-Marquardt damping of the first step (:data:`~torchppm.registration.
            gauss_newton.LAMBDA0`; the coarsest level of a pyramid starts at :data:`~torchppm.
            registration.gauss_newton.COARSE_LAMBDA0`).
        lr, gain, adam_eps, tol, patience, max_iter, stochastic: as :class:`LevelOptimizer`
            (Adam's after the switch: sub-sampled steps on a ``stochastic`` level); a
            Gauss-Newton pair has converged when a step lowers the loss by less than ``tol``
            (relative) or no candidate lowers it.

    >>> from torchppm import BSplineBasis, Domain, PlanarMap
    >>> from torchppm.metrics import get_metric
    >>> from torchppm.registration.schedule import LevelSpec
    >>> from torchppm.registration.objective import LevelObjective
    >>> yy, xx = torch.meshgrid(torch.arange(24.0), torch.arange(24.0), indexing="ij")
    >>> img = torch.exp(-((xx - 11) ** 2 + (yy - 12) ** 2) / 30)[None, None]
    >>> spec = LevelSpec((24, 24), BSplineBasis(Domain.from_shape(24, 24), (5, 5)), 0.0)
    >>> obj = LevelObjective(spec, img, torch.roll(img, 1, -1), None, get_metric("ssd"), False, alpha=1e-4)
    >>> opt = GaussNewtonOptimizer(PlanarMap(spec.basis), obj, "ssd", None, lr=0.01, gain=1.0)
    >>> loss = lambda b, c, a: obj(c, a, slice(b, b + 1))
    >>> values = [opt.step(0, loss) for _ in range(3)]
    >>> values[-1] < 0.1 * values[0]   # a shift of one pixel: recovered in a few steps
    True
    """

    def __init__(self, pmap: Any, objective: Any, metric: str, projection: Any, lr: float, gain: float,
                 adam_eps: float = 1e-4, tol: float = 1e-3, patience: int = 10, max_iter: int = 150,
                 stochastic: bool = False, channel_weights: Optional[Sequence[float]] = None,
                 lam0: float = LAMBDA0) -> None:
        super().__init__(pmap, lr=lr, gain=gain, adam_eps=adam_eps, tol=tol, patience=patience, max_iter=max_iter,
                         stochastic=stochastic)
        if metric not in GAUSS_NEWTON_METRICS:
            raise ValueError(f"metric: Gauss-Newton steps need one of {GAUSS_NEWTON_METRICS}, got {metric!r}")
        self.objective, self.metric, self.projection = objective, metric, projection
        self.channel_weights = channel_weights
        #: per pair: still on Gauss-Newton steps (``False``: continues with Adam, the bound binds)
        self.gauss_newton: List[bool] = [True] * self.B
        self._lam = [float(lam0)] * self.B
        self._current: List[Optional[Tuple[float, torch.Tensor]]] = [None] * self.B
        self._gain: List[float] = [math.inf] * self.B      # relative decrease of the last step
        self._hits = [0] * self.B
        #: Gauss-Newton candidates stopped by the distortion bound (over the pairs)
        self.bound_hits = 0
        #: the fixed sub-lattice of the steps on a level of more than :data:`MAX_PIXELS` pixels
        self.sub = stride_lattice(objective.spec, MAX_PIXELS)
        self._bending: Optional[torch.Tensor] = None   # 2 alpha Q kron I, built at the first step

    def full_steps(self, b: int) -> bool:
        return self.gauss_newton[b] or not self.stochastic

    def set_theta(self, b: int, theta: torch.Tensor) -> None:
        super().set_theta(b, theta)
        self._current[b] = None   # the loss and gradient were of the map before

    def _value_grad(self, b: int, loss: Callable[..., torch.Tensor],
                    coeffs: torch.Tensor) -> Tuple[float, torch.Tensor]:
        """The loss of pair ``b`` at ``coeffs`` and the gradient the step uses (mutual
        information: the surrogate's, :func:`surrogate_gradient`)."""
        kw = {} if self.sub is None else {"sub": self.sub}
        if self.metric == "mi":
            affine = self.affine(b).detach()[None]
            with torch.no_grad():
                value = float(loss(b, coeffs[None], affine, **kw).sum())
                return value, surrogate_gradient(self.objective, coeffs.detach(), affine, slice(b, b + 1), self.sub)
        leaf = coeffs.detach().clone().requires_grad_(True)
        with torch.enable_grad():
            value = loss(b, leaf[None], self.affine(b).detach()[None], **kw).sum()
            value.backward()
        return float(value.detach()), leaf.grad

    def _feasible(self, b: int, coeffs: torch.Tensor) -> bool:
        if self.projection is None:
            return True
        theta = torch.cat([coeffs, self.affine(b).detach().T.to(coeffs)], dim=0)
        return self.projection.feasible(b, theta)

    def step(self, b: int, loss: Callable[[int, torch.Tensor, torch.Tensor], torch.Tensor]) -> float:
        """One Levenberg-Marquardt step of pair ``b`` (an Adam step once it switched); returns the
        loss at the map before the step."""
        if not self.gauss_newton[b]:
            return super().step(b, loss)
        c = self.leaves[b][0].detach()
        if self._current[b] is None:
            self._current[b] = self._value_grad(b, loss, c)
        value, grad = self._current[b]
        if value < self._min[b]:
            self._min[b], self._best[b] = value, self.theta(b)
        if float(grad.abs().max()) < self.adam_eps:
            self._gain[b] = 0.0   # a stationary point (gradients that small are resampling noise): no step
            return value
        if self._bending is None:
            self._bending = bending_matrix(self.objective)
        H = gauss_newton_matrix(self.objective, self.metric, c, self.affine(b).detach()[None], slice(b, b + 1),
                                bending=self._bending, sub=self.sub, channel_weights=self.channel_weights)
        accepted, self._lam[b], hits = lm_step(
            c, value, grad, H, self._lam[b], lambda x: self._value_grad(b, loss, x),
            admissible=lambda x: self._feasible(b, x), max_hits=BOUND_HITS - self._hits[b])
        self.bound_hits += hits
        self._hits[b] += hits
        self._gain[b] = 0.0   # no candidate lowered the loss
        if accepted is not None:
            cand, new, new_grad = accepted
            with torch.no_grad():
                self.leaves[b][0].copy_(cand)
            self._current[b] = (new, new_grad)
            self._gain[b] = (value - new) / max(abs(value), 1e-12)
            if new < self._min[b]:
                self._min[b], self._best[b] = new, self.theta(b)
        elif self._hits[b] >= BOUND_HITS:
            self.gauss_newton[b] = False   # the bound binds: Adam with projections from here
            self._gain[b] = math.inf
            if self.stochastic:   # the best iterate is chosen among the observed losses from here
                self._min[b], self._best[b] = math.inf, self.theta(b)
        return value

    def finished(self, b: int, value: float, iteration: int) -> bool:
        if not self.gauss_newton[b]:
            return super().finished(b, value, iteration)
        self.losses[b].append(value)
        if self._gain[b] < self.tol or iteration + 1 >= self.max_iter:
            self.reasons[b] = "max_iter" if self._gain[b] >= self.tol else "converged"
            if self._best[b] is not None:
                self.set_theta(b, self._best[b])
            return True
        return False
