"""The per-level optimiser of Gauss-Newton steps (:mod:`torchppm.registration.gauss_newton`) and
the choice of a registration's optimiser.

:class:`GaussNewtonOptimizer` takes one Levenberg-Marquardt step per pair and iteration (every
pixel, or a fixed stride sub-lattice on very large levels); a candidate is kept only when it
satisfies the distortion bound on all of ``Z`` and lowers the loss. Where the bound stops
:data:`BOUND_HITS` candidates (the optimum is on it), the pair tries :data:`PROBE_STEPS`
*projected* steps (a stopped candidate is replaced by its projection onto the bound, the cone
program of :class:`~torchppm.registration.constraint.LevelProjection`): kept when they
converge, otherwise undone (map, loss and projection state) and the pair continues the level
with :class:`~torchppm.registration.optimizer.LevelOptimizer`'s Adam and the projection, on the
level's random sub-lattices where the level has them; projected steps that stop while still
gaining (:data:`STALLED_GAIN`) hand over to Adam too. A pair whose probe was undone and which
ended its level (not the coarsest) on the bound starts the next level on Adam (``adam=``; the
probe there would be undone too). A pair whose Adam steps over every pixel stall tries
Gauss-Newton steps again (the *finish*, :data:`FINISH_GAIN`). Systems of :data:`BLOCK_UNKNOWNS`
or more unknowns are solved block tridiagonally (:mod:`torchppm.registration.band_system`).
"""
from __future__ import annotations

import logging
import math
from typing import Any, Callable, List, Optional, Sequence, Tuple

import torch

from .gauss_newton import LAMBDA0, TRIALS, bending_matrix, gauss_newton_matrix, lm_step, surrogate_gradient
from .optimizer import LevelOptimizer
from .sampling import stride_lattice

log = logging.getLogger(__name__)

__all__ = ["BLOCK_UNKNOWNS", "BOUND_HITS", "FINISH_GAIN", "FINISH_WINDOW", "GAUSS_NEWTON_METRICS",
           "GaussNewtonOptimizer", "MAX_COEFFS", "MAX_PIXELS", "OPTIMIZERS", "PROBE_LEFT", "PROBE_RATIO",
           "PROBE_STEPS", "PROJECTED_TOL", "PROJECTED_TRIALS", "STALLED_GAIN", "affine_stage_metric",
           "choose_optimizer", "stalled", "step_value_grad"]

#: the ``optimizer=`` choices of registration
OPTIMIZERS = ("auto", "gauss-newton", "adam", "lbfgs")
#: the metrics with Gauss-Newton steps
GAUSS_NEWTON_METRICS = ("ncc", "ssd", "mi")
#: ``optimizer="auto"`` takes Gauss-Newton steps up to this many coefficients ``2n`` on the finest
#: level. With dense Cholesky factors (bundled ``smooth``, grid 27 (1458): 0.35 s against Adam's
#: 0.74 s; grid 35 (2450): 1.14 s against 0.88 s) it was 1600; with the block-tridiagonal solves
#: (:data:`BLOCK_UNKNOWNS`), wall s min of 2 alternated runs, Gauss-Newton / Adam, EPE px: grid 35
#: ``smooth`` 0.28 / 0.63 (0.027 / 0.029), ``multimodal`` 0.48 / 1.41 (0.037 / 0.204),
#: ``misaligned`` 0.87 / 0.82 (0.131 / 0.161); grid 43 (3698) ``smooth`` 0.46 / 0.63,
#: ``misaligned`` 1.33 / 1.07 (0.129 / 0.209)
MAX_COEFFS = 2500
#: a level of more pixels takes its Gauss-Newton steps on a fixed regular sub-lattice of at most
#: this many (:func:`~torchppm.registration.sampling.stride_lattice`)
MAX_PIXELS = 262144
#: Levenberg-Marquardt systems of at least this many unknowns ``2n`` are solved block
#: tridiagonally (:class:`~torchppm.registration.band_system.BlockTridiagonal`), smaller ones by
#: a dense Cholesky factor (bundled 256^2 pairs, one thread: a damped solve at the finest level,
#: grid 19, 722 unknowns, 4.6 -> 1.8 ms and its matrix 7.1 -> 6.0 ms; at the 129^2 level, grid 11,
#: 242 unknowns, 0.28 ms dense against 0.38 ms in 4 blocks)
BLOCK_UNKNOWNS = 512
#: candidates stopped by the distortion bound after which a pair tries projected steps
#: (:data:`PROBE_STEPS`) and, where they do not converge, continues with Adam
BOUND_HITS = 3
#: projected Levenberg-Marquardt steps tried when the bound binds (a candidate it stops is
#: replaced by its capped projection onto it, :meth:`GaussNewtonOptimizer._project`): kept when
#: they converge -- the gain (relative decrease of the
#: loss) of the second at most ``PROBE_RATIO`` of the first's (near the optimum on the bound),
#: or the loss down to ``PROBE_LEFT`` of its value in the two (a small-residual problem, Gauss-
#: Newton's fast rate) -- else undone, and the pair continues with Adam (a large-residual problem
#: where Gauss-Newton's rate is slow and Adam's steps find better basins). Measured (K=3 unless
#: said; wall s, ``benchmarks/bound_cost.py``): bundled ``misaligned`` at K=1.2 (init affine;
#: gains 0.124, 0.0086): 1.37 -> 0.57 s, EPE 0.051 -> 0.046 px (Adam from the converged map first
#: raised the loss fivefold); ``smooth`` at K=1.1: 2.85 -> 0.93 s, 0.124 -> 0.059 px;
#: ``multimodal`` (MI) at K=1.1: 3.47 -> 0.62 s, 0.120 -> 0.036 px; 48 x 48 sine warps at K=1.2
#: (gains 0.8-0.9, then 0.3-0.9): 4 iterations instead of 12-60, lower losses; ``swirl`` (gains
#: 0.28, 0.13 and 0.31, 0.16: the loss to 0.58-0.63) keeps Adam, whose steps find the right
#: basin (EPE 0.097 px; projected steps: 2.36 px)
PROBE_STEPS, PROBE_RATIO, PROBE_LEFT = 2, 0.2, 0.3
#: projected candidates per projected step after the probe (each a cone program; a step whose
#: candidates all fail to lower the loss: :data:`STALLED_GAIN`). Bundled ``smooth`` at K=1.1
#: (exact projections then): its finest level's steps took 2-6 projections of 26-340 ms for
#: gains of about 1 %
PROJECTED_TRIALS = 2
#: a pair on projected steps has converged when a step lowers the loss by less than this (relative;
#: at least the level's ``tol``): each step costs a cone program for gains that small. Bundled pairs
#: (``benchmarks/bound_cost.py``, EPE px, iterations) at 1e-3 (the ``tol``) / 2e-3: ``misaligned`` at
#: K=1.2 0.0460 / 0.0472, 22 / 21; ``smooth`` at K=1.1 0.0650 / 0.0602, 14 / 9; ``multimodal`` at
#: K=1.1 the same map (84); 6 generated 256^2 NCC pairs at K=1.1 (:mod:`benchmarks.batch`, K=5):
#: 163 / 156 iterations, mean EPE 0.0734 both (3e-3: ``multimodal`` 0.0388 px)
PROJECTED_TOL = 2e-3
#: a projected step none of whose candidates lowers the loss ends the pair's level (converged on
#: the bound) when the step before gained less than this, else the pair continues with Adam (a
#: 32 x 32 zoom by 1.6 at K=1.2: projected steps stopped at gains of 2 % with the loss at 0.098;
#: Adam from there 0.065, Adam alone 0.059)
STALLED_GAIN = 1e-2
#: a pair on Adam steps over every pixel whose best loss fell by less than ``FINISH_GAIN``
#: (relative) over its last ``FINISH_WINDOW`` Adam steps tries Gauss-Newton steps from there once
#: per level (the *finish*): Adam's fixed-size steps crawl along the valley near the optimum, where
#: Gauss-Newton's model is good; the finish goes on while its candidates satisfy the bound and
#: lower the loss, and the pair returns to Adam when the bound stops them or none lowers the loss
#: (no probe: the bound binds there). Bundled ``swirl`` at K=3 (its finest level on Adam, the bound
#: active on one of its steps): that level 97 -> 71 iterations (the last 2 Gauss-Newton steps of
#: 15-40 ms against Adam's 3-6 ms), its seconds 0.39-0.61 -> 0.40-0.59, EPE 0.0982 -> 0.0964 px;
#: gain 0.03 / 0.05: 67 / 63 iterations, 0.0977 / 0.0989 px. Where the bound stops the finish
#: (``swirl`` at K=2, the bound-heavy generated pairs of :mod:`benchmarks.batch` with NCC and MI at
#: K=1.1, the bundled pairs at K=1.1-1.2) the iterates are Adam's alone, as before
FINISH_WINDOW, FINISH_GAIN = 10, 0.02


def stalled(losses: Sequence[float], window: Optional[int] = None, gain: Optional[float] = None) -> bool:
    """Whether the best of ``losses`` fell by less than ``gain`` (relative; default
    :data:`FINISH_GAIN`) over the last ``window`` of them (default :data:`FINISH_WINDOW`; ``False``
    with ``window`` losses or fewer).

    >>> stalled([1.0] + [0.995] * 10), stalled([1.0] + [0.9] * 10), stalled([1.0, 0.5])
    (True, False, False)
    """
    window = FINISH_WINDOW if window is None else window
    gain = FINISH_GAIN if gain is None else gain
    if len(losses) <= window:
        return False
    ref = min(losses[:-window])
    return ref - min(losses[-window:]) < gain * max(abs(ref), 1e-12)


def step_value_grad(objective: Any, metric: str, loss: Callable[..., torch.Tensor], b: int, coeffs: torch.Tensor,
                    affine: torch.Tensor, sub: Optional[Tuple[torch.Tensor, torch.Tensor]] = None
                    ) -> Tuple[float, torch.Tensor]:
    """The loss ``loss(b, coeffs[None], affine)`` of pair ``b`` at ``coeffs (n, 2)`` (``affine (1, 2,
    3)``, on the sub-lattice ``sub`` when given) and the ``(n, 2)`` gradient a Gauss-Newton step
    uses: autograd's, or for mutual information the surrogate's (:func:`surrogate_gradient`).

    >>> f = lambda b, c, a: (c ** 2).sum()
    >>> v, g = step_value_grad(None, "ssd", f, 0, torch.ones(2, 2), torch.eye(2, 3)[None])
    >>> v, g.tolist()
    (4.0, [[2.0, 2.0], [2.0, 2.0]])
    """
    kw = {} if sub is None else {"sub": sub}
    if metric == "mi":
        with torch.no_grad():
            value = float(loss(b, coeffs[None], affine, **kw).sum())
            return value, surrogate_gradient(objective, coeffs.detach(), affine, slice(b, b + 1), sub)
    leaf = coeffs.detach().clone().requires_grad_(True)
    with torch.enable_grad():
        value = loss(b, leaf[None], affine, **kw).sum()
        value.backward()
    return float(value.detach()), leaf.grad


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
        lam0: the first step's damping (:data:`~torchppm.registration.gauss_newton.LAMBDA0`; a
            pyramid's coarsest level: :data:`~torchppm.registration.gauss_newton.COARSE_LAMBDA0`).
        slack: of the projections of projected steps (:data:`PROBE_STEPS`; registration passes
            :data:`~torchppm.registration.levels.STEP_SLACK`).
        adam: per pair, whether it takes Adam steps from the start (``None``: none does; the
            registration's rule and its measurements: :func:`~torchppm.registration.levels.build_level`).
        lr, gain, adam_eps, tol, patience, max_iter, stochastic: as :class:`LevelOptimizer`
            (Adam's after the switch: sub-sampled steps on a ``stochastic`` level); a
            Gauss-Newton pair has converged when a step lowers the loss by less than ``tol``
            (relative; :data:`PROJECTED_TOL` on projected steps) or no candidate lowers it.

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
                 lam0: float = LAMBDA0, slack: float = 0.0, adam: Optional[Sequence[bool]] = None) -> None:
        super().__init__(pmap, lr=lr, gain=gain, adam_eps=adam_eps, tol=tol, patience=patience, max_iter=max_iter,
                         stochastic=stochastic)
        if metric not in GAUSS_NEWTON_METRICS:
            raise ValueError(f"metric: Gauss-Newton steps need one of {GAUSS_NEWTON_METRICS}, got {metric!r}")
        self.objective, self.metric, self.projection = objective, metric, projection
        # slack: of the projected steps' projections (the level's end projects exactly)
        self.channel_weights, self.slack = channel_weights, float(slack)
        #: per pair: still on Gauss-Newton steps (``False``: continues with Adam, the bound binds)
        if adam is not None and len(adam) != self.B:
            raise ValueError(f"adam: expected {self.B} flags (one per pair), got {len(adam)}")
        self.gauss_newton: List[bool] = [True] * self.B if adam is None else [not bool(a) for a in adam]
        self._lam = [float(lam0)] * self.B
        # per pair: loss, gradient and Gauss-Newton matrix (once built: a stopped step's probe reuses it) at its map
        self._current: List[Optional[Tuple[float, torch.Tensor, Any]]] = [None] * self.B
        self._gain: List[float] = [math.inf] * self.B      # relative decrease of the last step
        self._hits = [0] * self.B
        #: Gauss-Newton candidates stopped by the distortion bound (over the pairs)
        self.bound_hits = 0
        #: per pair: candidates the bound stops are projected onto it (:meth:`_probe` kept them)
        self.projected: List[bool] = [False] * self.B
        #: pairs whose projected steps were kept (over the levels' pairs)
        self.probes_kept = 0
        #: per pair: its probe was undone (it went on with Adam because projected steps did not converge)
        self.probe_undone: List[bool] = [False] * self.B
        #: per pair: its Adam steps stalled and it tried Gauss-Newton steps from there (:data:`FINISH_GAIN`)
        self.finish_tried: List[bool] = [False] * self.B
        self._adam_from = [0] * self.B   # the pair's first Adam iteration of the level (in ``losses``)
        # per pair: the last projected candidate and its report, the step's accepted candidate
        self._projected: List[Optional[Tuple[torch.Tensor, Any]]] = [None] * self.B
        self._taken: List[Optional[torch.Tensor]] = [None] * self.B
        #: the fixed sub-lattice of the steps on a level of more than :data:`MAX_PIXELS` pixels
        self.sub = stride_lattice(objective.spec, MAX_PIXELS)
        self._bending: Any = None   # bending_matrix in the form of the level's systems, at the first step

    def full_steps(self, b: int) -> bool:
        return self.gauss_newton[b] or not self.stochastic

    def set_theta(self, b: int, theta: torch.Tensor) -> None:
        super().set_theta(b, theta)
        self._current[b] = None   # the loss and gradient were of the map before

    def _value_grad(self, b: int, loss: Callable[..., torch.Tensor],
                    coeffs: torch.Tensor) -> Tuple[float, torch.Tensor]:
        return step_value_grad(self.objective, self.metric, loss, b, coeffs, self.affine(b).detach()[None], self.sub)

    def _candidate(self, b: int, coeffs: torch.Tensor) -> torch.Tensor:
        """``(n + 3, 2)`` parameters of pair ``b`` with ``coeffs (n, 2)`` (and its fixed affine part)."""
        return torch.cat([coeffs, self.affine(b).detach().T.to(coeffs)], dim=0)

    def _feasible(self, b: int, coeffs: torch.Tensor) -> bool:
        return self.projection is None or self.projection.feasible(b, self._candidate(b, coeffs))

    def step(self, b: int, loss: Callable[[int, torch.Tensor, torch.Tensor], torch.Tensor]) -> float:
        """One Levenberg-Marquardt step of pair ``b`` (an Adam step once it switched); returns the
        loss at the map before the step."""
        self._projected[b] = self._taken[b] = None
        if not (self.gauss_newton[b] or self.finish_tried[b] or self.stochastic) and \
                stalled(self.losses[b][self._adam_from[b]:]):
            self._start_finish(b)
        if not self.gauss_newton[b]:
            return super().step(b, loss)
        lam, last, first = self._lam[b], self._gain[b], self._gain[b] == math.inf
        value, accepted = self._lm(b, loss)
        if self.finishing[b] and not accepted:
            # the finish ends where the bound stops its candidates or none lowers the loss: Adam
            # again, and where that was its first step, Adam's step of this iteration is taken
            # (the iterates are then Adam's alone: on the bound a skipped step moves the cycle of
            # free steps and projections, and the bundled swirl at K=2 ended at 0.43 px, not 0.23)
            log.debug("pair %d: finish ended (%s) after %d iterations on the level", b,
                      "the bound stopped it" if self._hits[b] >= BOUND_HITS else "no lower loss", len(self.losses[b]))
            self.gauss_newton[b], self._gain[b] = False, math.inf
            return super().step(b, loss) if first else value
        if accepted or not self.projected[b] and self._hits[b] < BOUND_HITS:
            return value
        if self.projected[b] and last < STALLED_GAIN:
            return value   # projected steps that stop where they gained little: converged on the bound
        # the bound stopped BOUND_HITS candidates: projected steps if they converge, else Adam;
        # projected steps that stop while they still gained: Adam from here
        if self.projected[b] or self.projection is None or not self._probe(b, loss, lam):
            self.gauss_newton[b] = self.projected[b] = False   # Adam with projections from here
            self._gain[b] = math.inf
            self._adam_from[b] = len(self.losses[b]) + 1
            if self.stochastic:   # the best iterate is chosen among the observed losses from here
                self._min[b], self._best[b] = math.inf, self.theta(b)
        return value

    @property
    def finishing(self) -> List[bool]:
        """Per pair: on the Gauss-Newton steps of its finish (tried it and still on them)."""
        return [t and g for t, g in zip(self.finish_tried, self.gauss_newton)]

    def _start_finish(self, b: int) -> None:
        """Pair ``b``, on Adam over every pixel, stalled: Gauss-Newton steps from here, once a level."""
        log.debug("pair %d: Adam stalled, Gauss-Newton finish from iteration %d", b, len(self.losses[b]))
        self.gauss_newton[b] = self.finish_tried[b] = True
        self._current[b], self._hits[b], self._lam[b], self._gain[b] = None, 0, LAMBDA0, math.inf

    def _lm(self, b: int, loss: Callable[..., torch.Tensor], projected_trials: int = PROJECTED_TRIALS
            ) -> Tuple[float, bool]:
        """One Levenberg-Marquardt step of pair ``b`` (candidates the bound stops are projected
        onto it, at most ``projected_trials``, once the pair takes :attr:`projected` steps);
        ``(the loss before, accepted)``."""
        c = self.leaves[b][0].detach()
        if self._current[b] is None:
            self._current[b] = (*self._value_grad(b, loss, c), None)
        value, grad, H = self._current[b]
        if value < self._min[b]:
            self._min[b], self._best[b] = value, self.theta(b)
        if float(grad.abs().max()) < self.adam_eps:
            self._gain[b] = 0.0   # a stationary point (gradients that small are resampling noise): no step
            return value, True
        blocks = c.numel() >= BLOCK_UNKNOWNS   # block tridiagonal systems (module band_system)
        if H is None:
            self._bending = bending_matrix(self.objective, blocks=blocks) if self._bending is None else self._bending
            H = gauss_newton_matrix(self.objective, self.metric, c, self.affine(b).detach()[None], slice(b, b + 1),
                                    bending=self._bending, sub=self.sub, channel_weights=self.channel_weights,
                                    blocks=blocks)
            self._current[b] = (value, grad, H)
        accepted, self._lam[b], hits = lm_step(
            c, value, grad, H, self._lam[b], lambda x: self._value_grad(b, loss, x),
            admissible=lambda x: self._feasible(b, x),
            max_hits=projected_trials if self.projected[b] else BOUND_HITS - self._hits[b],
            repair=(lambda x: self._project(b, x)) if self.projected[b] else None)
        self.bound_hits, self._hits[b] = self.bound_hits + hits, self._hits[b] + hits
        self._gain[b] = 0.0   # no candidate lowered the loss
        if accepted is None:
            return value, False
        cand, new, new_grad = accepted
        self._taken[b] = cand
        with torch.no_grad():
            self.leaves[b][0].copy_(cand)
        self._current[b] = (new, new_grad, None)
        self._gain[b] = (value - new) / max(abs(value), 1e-12)
        if new < self._min[b]:
            self._min[b], self._best[b] = new, self.theta(b)
        return value, True

    def _project(self, b: int, coeffs: torch.Tensor) -> Optional[torch.Tensor]:
        """The coefficients of pair ``b``'s candidate ``coeffs`` projected onto the bound (an
        intermediate projection with :attr:`slack`, capped: a candidate far outside the bound is
        rejected rather than projected at length), ``None`` where the projection failed."""
        t, rep = self.projection.project(b, self._candidate(b, coeffs), self.slack, exact=self.slack <= 0)
        if not rep.solved or rep.kept_previous:
            return None
        out = coeffs if t is None else t[:coeffs.shape[0]].to(coeffs)
        self._projected[b] = (out, rep)
        return out

    def step_projection(self, b: int) -> Any:
        """The report of the projection that made pair ``b``'s last accepted candidate (``None``:
        the step projected nothing)."""
        last = self._projected[b]
        return None if last is None or last[0] is not self._taken[b] else last[1]

    def _probe(self, b: int, loss: Callable[..., torch.Tensor], lam: float) -> bool:
        """Try :data:`PROBE_STEPS` projected Levenberg-Marquardt steps of pair ``b`` from the
        damping ``lam`` (that of the step the bound stopped): kept (the pair goes on with them,
        :attr:`projected`) when they converge (:data:`PROBE_RATIO`, :data:`PROBE_LEFT`), else
        undone (the pair, its loss and its projection state as before)."""
        saved = (self.theta(b), self._current[b], self._lam[b], self._min[b], self._best[b])
        state = self.projection.snapshot(b)
        self.projected[b], self._lam[b] = True, lam
        gains = []
        for _ in range(PROBE_STEPS):   # every candidate of the probe's steps may be projected (TRIALS)
            if not self._lm(b, loss, TRIALS)[1] or self._gain[b] <= 0.0:
                break
            gains.append(self._gain[b])
            if gains[-1] < self.tol:
                break
        left = math.prod(1.0 - g for g in gains)   # the loss after the steps over the loss before
        keep = (len(gains) >= 2 and (gains[-1] <= PROBE_RATIO * gains[0] or left <= PROBE_LEFT)
                or bool(gains) and gains[-1] < self.tol)
        log.debug("pair %d: projected steps with gains %s %s", b, [round(g, 5) for g in gains],
                  "kept" if keep else "undone")
        if keep:
            self.probes_kept += 1
            return True
        self.projected[b] = False
        self.probe_undone[b] = True
        self._projected[b] = self._taken[b] = None
        self.projection.restore(b, state)
        theta, self._current[b], self._lam[b], self._min[b], self._best[b] = saved
        super().set_theta(b, theta)
        return False

    def finished(self, b: int, value: float, iteration: int) -> bool:
        if not self.gauss_newton[b]:
            return super().finished(b, value, iteration)
        self.losses[b].append(value)
        tol = max(self.tol, PROJECTED_TOL) if self.projected[b] else self.tol   # a projected step: a cone program
        if self._gain[b] < tol or iteration + 1 >= self.max_iter:
            self.reasons[b] = "max_iter" if self._gain[b] >= tol else "converged"
            if self._best[b] is not None:
                self.set_theta(b, self._best[b])
            return True
        return False
