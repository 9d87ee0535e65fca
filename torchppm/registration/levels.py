"""One level of a registration: its set-up (map, projection, loss, sub-lattice, optimiser)
and the per-pair step.

:meth:`torchppm.register.Registration` moves coarse to fine over the levels of
:mod:`torchppm.registration.schedule`; at the start of each it calls :func:`build_level`, which
transfers the map to the level's basis, builds its projection onto the certified-distortion
set (:class:`~torchppm.registration.constraint.LevelProjection`; hard landmarks: the level
starts projected), its loss (:func:`level_objective`), the random sub-lattice of the
stochastic steps and the per-level optimiser; each iteration, :func:`step_items` steps and
projects every unconverged pair.
"""
from __future__ import annotations

import functools
import math
import time
from typing import Any, Dict, List, NamedTuple, Optional, Tuple

import torch

from .._threads import choose_threads
from ..bases.tps import TPSBasis
from ..mapping import PlanarMap
from .constraint import LevelProjection
from .gauss_newton import COARSE_LAMBDA0, LAMBDA0
from .newton_optimizer import GaussNewtonOptimizer
from .objective import LevelObjective
from .optimizer import LevelOptimizer
from .sampling import SubLattice
from .schedule import LevelSpec, level_collocation, level_landmark_weight, transfer

__all__ = ["FLOAT32_METRICS", "Level", "MAX_NODAL_CONDITION", "MAX_PROJECTED", "PROJECT_EVERY", "STEP_SLACK",
           "bound_clock", "build_level", "checked", "end_converged", "end_pair", "ended_on_bound", "history_record",
           "level_loss", "level_objective", "nodal_matrix", "projected_fraction", "settle", "step_items", "sync_map"]

#: the projections between a level's steps are intermediate (:meth:`Projector.project
#: <torchppm.projection.Projector.project>` with this ``slack``: at most
#: :data:`~torchppm.projection.INEXACT_ITER` warm-started ADMM iterations, an answer within
#: ``K (1 + slack)`` on ``Z`` taken as it is); the map a level ends on is projected exactly. The
#: bundled ``swirl`` at K=2 (the bound active on most steps): 6.3 -> 3.1-3.6 s with slack 0.02,
#: EPE 0.353 -> 0.355 px, certified 2.085; 20 / 80 iterations 3.6 / 5.1 s. Later, 0.02 -> 0.05
#: (alternated runs in one process): ``swirl`` at K=2 3.3-3.5 -> 2.4-3.0 s, EPE 0.2345 -> 0.2315
#: px, certified 2.0598 -> 2.0588 (0.1: the same iterates, 0.2: 0.359 px); 12 bound-heavy
#: generated 256^2 pairs (benchmarks/batch.py's make_pairs, K = 5) registered at K = 1.1: 14.7 ->
#: 11.6 s in all, mean EPE 0.0909 -> 0.0912 px (at K = 1.2 and 1.05 the same times and EPE). At
#: K=3 and on the other bundled pairs the same iterates
STEP_SLACK = 0.05
#: a level sub-samples its similarity (``samples=``) only when at most this fraction of the
#: previous level's checked iterations ran a projection
MAX_PROJECTED = 0.1
#: the optimiser's map is checked against the bound (and projected when it violates it) every
#: this many iterations of a level, and always when a pair's level ends (:func:`end_pair`); the
#: steps between are free steps of the optimiser from a projected map. Every iteration with
#: hard landmarks (they hold in every map). Measured on the bundled ``swirl`` pair (Adam with a
#: projection on 144 of the middle level's 150 steps, one thread, CPU s): 1 -> 3 cut the
#: registration 2.29 -> 1.81 at K=3 (EPE 0.0969 -> 0.0975 px); at K=2 a projection after free
#: steps is a larger correction (finest level 44 -> 75 ms each) and the free steps find a better
#: basin in more steps (EPE 0.57 -> 0.37, 4.8 -> 8.5 s)
PROJECT_EVERY = 3
#: metrics evaluated in float32 on a level (:class:`~torchppm.registration.objective.LevelObjective`'s
#: ``float32_metric``; the field and the bending energy stay float64). NCC in float64 took 5.5 ms of
#: a 256^2 level's loss and gradient, 3.6 ms in float32 (the values agree to 4e-9 relative); on the
#: bundled pairs the same iterations and EPE to 1e-4 px (smooth 13 steps instead of 14), wall s
#: swirl 1.35 -> 1.03, misaligned 0.50 -> 0.33, smooth 0.20 -> 0.14, swirl at K=2 4.7 -> 4.0.
#: LNCC stays float64 (its box sums of squares over windows)
FLOAT32_METRICS = ("ncc", "ssd", "mi")


class Level(NamedTuple):
    """What :func:`build_level` returns: the parts of one level of a registration."""

    pmap: PlanarMap
    projection: Optional[LevelProjection]
    objective: LevelObjective
    sampler: SubLattice
    optimizer: LevelOptimizer
    #: torch threads of the level's steps (:func:`~torchppm._threads.choose_threads` of its pixels)
    threads: int


def level_objective(reg: Any, spec: LevelSpec) -> LevelObjective:
    """The loss of a level of ``reg`` (a :class:`~torchppm.register.Registration`):
    similarity (masks, overlap) + bending + soft landmarks.

    >>> from torchppm.register import Registration
    >>> img = torch.rand(1, 16, 16, generator=torch.Generator().manual_seed(0))
    >>> reg = Registration(img, img, metric="ssd", grid=5, levels=1)
    >>> type(level_objective(reg, reg.levels[0])).__name__
    'LevelObjective'
    """
    fixed, moving = reg.fixed, reg.moving
    if reg._iscale is not None:
        fixed, moving = fixed / reg._iscale, moving / reg._iscale
    lm = None
    if reg.landmarks is not None and reg._handles is None:  # soft; hard ones are met by the projection
        w = level_landmark_weight(float(reg.landmark_weight), spec.basis, reg.levels[-1].basis)
        lm = (reg.landmarks[0].to(reg.device), reg.landmarks[1].to(reg.device), w) if w > 0 else None
    return LevelObjective(spec, fixed, moving, reg.mask, reg.metric, float32_metric=reg.metric_name in FLOAT32_METRICS,
                          alpha=reg.alpha, moving_mask=reg.moving_mask, overlap=reg.overlap, landmarks=lm)


def level_loss(reg: Any, spec: LevelSpec, keep: bool = True) -> LevelObjective:
    """The loss of the level ``spec`` of ``reg`` (a :class:`~torchppm.register.Registration`;
    :func:`level_objective`), built once: the affine stage's and the level's are one object
    (pyramid images, field tables, bending form), kept in ``reg._objectives`` until the level's
    set-up takes it (``keep=False``); a ``spec`` not among ``reg.levels`` is built, not kept.

    >>> from torchppm.register import Registration
    >>> reg = Registration(torch.rand(1, 16, 16), torch.rand(1, 16, 16), grid=5, levels=1, metric="ssd")
    >>> level_loss(reg, reg.levels[0]) is level_loss(reg, reg.levels[0])
    True
    """
    key = next((i for i, lv in enumerate(reg.levels) if lv is spec), None)
    if key is None:
        return level_objective(reg, spec)
    obj = reg._objectives.pop(key, None)
    if obj is None:
        obj = level_objective(reg, spec)
    if keep:
        reg._objectives[key] = obj
    return obj


def projected_fraction(history: List[Dict[str, Any]], level: int) -> float:
    """The fraction of the iterations of ``level`` in a registration's ``history`` (its records,
    :attr:`~torchppm.registration.result.RegistrationResult.history`) in which a pair was
    projected; 0 for a level without records (``level < 0``).

    >>> projected_fraction([{"level": 0, "projected": [True]}, {"level": 0, "projected": [False]}], 0)
    0.5
    """
    rec = [h for h in history if h["level"] == level and checked(h)]
    return sum(any(h["projected"]) for h in rec) / len(rec) if rec else 0.0


def ended_on_bound(history: List[Dict[str, Any]], level: int, B: int) -> List[bool]:
    """Per pair of ``B``: whether its last iteration on ``level`` in a registration's ``history``
    (the one in which its level ended) projected its map onto the bound.

    >>> h = [{"level": 1, "loss": [0.2, 0.3], "projected": [False, True]},
    ...      {"level": 1, "loss": [0.1, None], "projected": [True, False]}]
    >>> ended_on_bound(h, 1, 2), ended_on_bound(h, 0, 2)
    ([True, True], [False, False])
    """
    out: List[Optional[bool]] = [None] * B
    for h in reversed([h for h in history if h["level"] == level]):
        for b in range(B):
            if out[b] is None and h["loss"][b] is not None:
                out[b] = bool(h["projected"][b])
    return [bool(o) for o in out]


def checked(record: Dict[str, Any]) -> bool:
    """Whether an iteration's record (:attr:`~torchppm.registration.result.RegistrationResult.history`)
    checked a pair against the bound (records without ``max_distortion`` count as checked).

    >>> checked({"max_distortion": [None, 1.2]}), checked({"max_distortion": [None]})
    (True, False)
    """
    return any(d is not None for d in record.get("max_distortion", [0.0]))


#: the largest condition number of a basis' values at its centres for nodal variables
MAX_NODAL_CONDITION = 1e8


def nodal_matrix(basis: Any) -> Optional[torch.Tensor]:
    """``Phi (n, n)`` float64, a thin-plate spline basis' values at its centres, ``Phi[i, j] =
    f_j(x_i)``, or ``None`` (other bases, or ``cond Phi >`` :data:`MAX_NODAL_CONDITION`).

    With it, the level's variables are the displacements at the centres, ``u = Phi c``
    (:class:`~torchppm.registration.optimizer.LevelOptimizer`'s ``nodal``), and an Adam step
    moves each centre by about ``lr``. On the TPS coefficients themselves a step is ``lr``
    divided by the overlap gain ``max sum_i |f_i|`` (49 for a 19 x 19 grid at 256^2; kernel
    condition 4.9e4), which hardly moves the map: the bundled ``smooth`` pair ended at EPE 1.054
    px, worse than the identity's 0.993 (346 steps, 15.3 s); with nodal variables 0.059 px (166
    steps, 24 s: the dense kernel on every pixel is the cost); resampled to 128^2 (grid 11) 0.509
    -> 0.200 px (identity 0.491). Gaussians keep their coefficients: their cardinal functions
    oscillate (wide kernels, condition 3.8e3), and nodal steps of ``lr`` drove the same pair at
    64^2 to distortion 5.9 and EPE 0.33 px (coefficients: 0.19; identity 0.24).

    >>> from torchppm.bases import make_basis
    >>> from torchppm.domain import Domain
    >>> dom = Domain.from_shape(32, 32)
    >>> tuple(nodal_matrix(make_basis("tps", dom, 4)).shape), nodal_matrix(make_basis("gaussian", dom, 4))
    ((16, 16), None)
    """
    if not isinstance(basis, TPSBasis):
        return None
    with torch.no_grad():
        phi = basis.values(basis.centers.to(torch.float64)).to(torch.float64).cpu()
    cond = float(torch.linalg.cond(phi))
    return phi if math.isfinite(cond) and cond <= MAX_NODAL_CONDITION else None


def build_level(reg: Any, level: int) -> Level:
    """The parts of level ``level`` of ``reg`` (a :class:`~torchppm.register.Registration`),
    starting from ``reg.pmap`` (transferred to the level's basis) or, on the first level,
    from the start map of ``reg``.

    >>> from torchppm.register import Registration
    >>> img = torch.rand(1, 16, 16, generator=torch.Generator().manual_seed(0))
    >>> lv = build_level(Registration(img, img, metric="ssd", grid=5, levels=1), 0)
    >>> lv.pmap.coeffs.shape, lv.projection is not None
    (torch.Size([1, 25, 2]), True)
    """
    spec = reg.levels[level]
    basis = spec.basis
    if reg.pmap is None:
        theta = PlanarMap(basis, batch_size=reg.B).theta().detach() if reg._theta0 is None else reg._theta0
    else:
        theta = transfer(reg.pmap.theta().detach(), reg.pmap.basis, basis)
    pmap = PlanarMap(basis, batch_size=reg.B, device=reg.device)
    pmap.set_theta(theta.to(reg.device))
    optimise_affine = not basis.reproduces_affine
    projection = None
    if reg.K is not None:
        # coarser B-spline levels: as many collocation points per knot span as the finest
        colloc = level_collocation(reg.collocation, basis, reg.levels[-1].basis)
        projection = LevelProjection(basis, theta, K=reg.K, kind=reg.kind, collocation=colloc,
                                     delta=reg.delta, optimise_affine=optimise_affine, handles=reg._handles)
        if reg._handles is not None:  # the level starts from a map that meets the hard landmarks
            for b in range(reg.B):
                t, _ = projection.project(b, theta[b])
                theta[b] = theta[b] if t is None else t.to(theta)
            pmap.set_theta(theta.to(reg.device))
    objective = level_loss(reg, spec, keep=False)   # the affine stage's, where it built one
    nodal = nodal_matrix(basis)   # TPS: the displacements at the centres are the variables
    if nodal is None:   # a coefficient step moves the map by up to its overlap gain times as much
        with torch.no_grad():
            gain = max(1.0, float(basis.values(reg.domain.grid(33, 33)).abs().sum(1).max()))
    else:
        gain = 1.0      # nodal steps move the centres by about lr
    # stochastic similarity on the large levels (not for neighbourhood metrics); the loss is
    # observed on a fixed lattice every ``eval_every`` iterations for the best iterate and
    # convergence (:attr:`SubLattice.observed`)
    # a level after one that was projected on many of its steps keeps every pixel: its steps
    # sit on the distortion bound, each noisy sub-sampled step is projected (a cone program,
    # far costlier than the similarity it saves) and more of them are taken (bundled ``swirl``:
    # 146 steps with 15 projections at its finest level, against 96 with 2 on every pixel)
    lr = reg.lr_px * spec.factor / reg.domain.scale
    sampled = reg.metric_name != "lncc" and projected_fraction(reg.history, level - 1) <= MAX_PROJECTED
    sampler = SubLattice(spec.shape, reg.samples if sampled else None, seed=reg.seed + level)
    sampled = sampler.enabled
    patience = max(2, -(-reg.patience // reg.eval_every)) if sampled else reg.patience
    if reg.optimizer == "gauss-newton":
        # Gauss-Newton steps take every pixel (a few exact steps instead of many noisy ones); a
        # pair handed over to Adam (the bound binds) takes the level's sub-sampled steps; one
        # whose probe was undone starts the next level on Adam where its level ended on the
        # bound (bundled ``affine``: the bound bound on the coarsest level's way, not at its
        # end; Gauss-Newton from there). Not after the coarsest level, whose blurred images
        # predict the next probe poorly: on a generated pair (MI, K=1.1) its probe was undone,
        # the next level's kept and converged in 1 step, where Adam took 31. The carry saves the
        # finer level's probe (bundled swirl: its finest level's first step took 126 ms, a probe of
        # 3 projected steps on every pixel, undone); not for a pair whose kept projected steps
        # stalled while gaining (a generated pair at K=1.1: its next probe was kept and converged
        # in 2 steps, where Adam took 11 to a worse map)
        before = reg.level_optimizer if level > 1 else None
        adam = None
        if isinstance(before, GaussNewtonOptimizer):
            ended = ended_on_bound(reg.history, level - 1, reg.B)
            adam = [u and not g and e for u, g, e in zip(before.probe_undone, before.gauss_newton, ended)]
        optimizer = GaussNewtonOptimizer(pmap, objective, reg.metric_name, projection, lr=lr, gain=gain,
                                         adam_eps=reg.adam_eps, tol=reg.tol, patience=patience,
                                         max_iter=reg.max_iter, stochastic=sampled,
                                         channel_weights=reg.channel_weights,
                                         lam0=COARSE_LAMBDA0 if level == 0 and len(reg.levels) > 1 else LAMBDA0,
                                         slack=STEP_SLACK, adam=adam)
    else:
        optimizer = LevelOptimizer(pmap, lr=lr, gain=gain, optimizer=reg.optimizer, adam_eps=reg.adam_eps,
                                   optimise_affine=optimise_affine, tol=reg.tol, patience=patience,
                                   max_iter=reg.max_iter, stochastic=sampled, nodal=nodal)
    threads = choose_threads(reg.B * spec.shape[0] * spec.shape[1], reg._threads, per_pixel=reg._work)
    return Level(pmap, projection, objective, sampler, optimizer, threads)


def step_items(reg: Any, sub: Any, evaluate: bool) -> Tuple[List[Optional[float]], List[Any]]:
    """One optimiser step for every unconverged pair of ``reg`` (a
    :class:`~torchppm.register.Registration`) at its current level, and its projection on
    every :data:`PROJECT_EVERY`-th iteration (every one with hard landmarks).

    Args:
        reg: the registration; its level optimiser, projection, ``active`` and ``reasons``
            are updated in place.
        sub: the sub-lattice of this step (``None``: the full lattice).
        evaluate: sub-sampled steps: observe the loss of the map before the step on the
            sampler's fixed observed lattice (:attr:`~torchppm.registration.sampling.SubLattice.observed`,
            the full lattice on smaller levels), for the best iterate and convergence; a pair
            that has finished is not stepped.
    Returns:
        ``(loss, reports)``: per pair, the loss ``(B,)`` of this iteration (``None`` for
        pairs not stepped) and the projection report (``None``: not checked).

    >>> from torchppm.register import Registration
    >>> img = torch.rand(1, 16, 16, generator=torch.Generator().manual_seed(0))
    >>> lv, reps = step_items(Registration(img, img, metric="ssd", grid=5, levels=1), None, True)
    >>> len(lv), reps[0] is None   # the level's first iteration is a free step (PROJECT_EVERY)
    (1, True)
    """
    opt = reg.level_optimizer
    lv: List[Optional[float]] = [None] * reg.B
    reps: List[Any] = [None] * reg.B
    loss = functools.partial(_item_loss, reg.objective)
    due = reg.projection is not None and (reg._handles is not None or reg._it % PROJECT_EVERY == PROJECT_EVERY - 1)
    for b in range(reg.B):
        if not bool(reg.active[b]):
            continue
        sub_b = None if opt.full_steps(b) else sub   # Gauss-Newton pairs: their own lattice
        if sub_b is not None and evaluate:
            with torch.no_grad():  # on the level's fixed observed lattice
                lv[b] = float(loss(b, opt.coeffs(b)[None], opt.affine(b)[None],
                                   sub=reg.sampler.observed).sum())
            opt.observe(b, lv[b])
            if opt.finished(b, lv[b], reg._it):
                reps[b] = end_pair(reg, b)
                continue
        value = opt.step(b, loss if sub_b is None else functools.partial(loss, sub=sub_b))
        lv[b] = value if lv[b] is None else lv[b]
        if due:
            reps[b] = _project(reg, b, STEP_SLACK)
        own = opt.step_projection(b)   # a projected Gauss-Newton step projected its own candidate
        if own is not None and (reps[b] is None or reps[b].status == "skipped"):
            reps[b] = own
    return lv, reps


def bound_clock(reg: Any) -> List[float]:
    """Per pair of ``reg`` (a :class:`~torchppm.register.Registration`) the wall seconds its
    level's projection has spent so far (:attr:`LevelProjection.seconds
    <torchppm.registration.constraint.LevelProjection.seconds>`; zeros without a bound): the
    start of :func:`history_record`'s ``bound_seconds``.

    >>> from torchppm.register import Registration
    >>> img = torch.rand(1, 16, 16, generator=torch.Generator().manual_seed(0))
    >>> bound_clock(Registration(img, img, metric="ssd", grid=5, levels=1, K=None))
    [0.0]
    """
    return [0.0] * reg.B if reg.projection is None else list(reg.projection.seconds)


def history_record(reg: Any, loss: List[Optional[float]], reports: List[Any], t0: float,
                   bound0: List[float]) -> Dict[str, Any]:
    """The :attr:`~torchppm.registration.result.RegistrationResult.history` record of ``reg``'s
    iteration that started at ``t0`` (``time.perf_counter``) with the bound clocks ``bound0``
    (:func:`bound_clock`): level, iteration, per pair its ``loss``, the seconds, the seconds of
    the bound, the active-set sizes, whether a cone program ran and the distortion on ``Z``
    after the check (``reports``: :func:`step_items`'s).

    >>> from torchppm.register import Registration
    >>> img = torch.rand(1, 16, 16, generator=torch.Generator().manual_seed(0))
    >>> reg = Registration(img, img, metric="ssd", grid=5, levels=1)
    >>> sorted(history_record(reg, [0.5], [None], time.perf_counter(), bound_clock(reg)))[:4]
    ['active_set', 'bound_seconds', 'iteration', 'level']
    """
    return {
        "level": reg.level, "iteration": reg._it, "loss": loss,
        "seconds": time.perf_counter() - t0,
        "bound_seconds": [s - s0 for s, s0 in zip(bound_clock(reg), bound0)],
        "active_set": [] if reg.projection is None else reg.projection.active_sizes(),
        "projected": [bool(r is not None and r.status != "skipped") for r in reports],
        "max_distortion": [None if r is None else r.max_distortion_after for r in reports],
    }


def end_pair(reg: Any, b: int) -> Any:
    """End pair ``b``'s level in ``reg`` (a :class:`~torchppm.register.Registration` whose level
    optimiser has just reset the pair to its best iterate): the pair leaves the level's active
    items and its map is projected (the best iterate may be one of the free steps between
    projections, :data:`PROJECT_EVERY`), so every level ends on a map within the bound on ``Z``.
    Returns that projection's report (``None`` without a bound).

    >>> from torchppm.register import Registration
    >>> img = torch.rand(1, 16, 16, generator=torch.Generator().manual_seed(0))
    >>> reg = Registration(img, img, metric="ssd", grid=5, levels=1)
    >>> end_pair(reg, 0).status, bool(reg.active[0])
    ('skipped', False)
    """
    reg.active[b] = False
    reg.reasons[b] = reg.level_optimizer.reasons[b]
    return None if reg.projection is None else _project(reg, b)


def end_converged(reg: Any, loss: List[Optional[float]], reports: List[Any], sub: Any) -> None:
    """Test the convergence of every active pair of ``reg`` stepped on the level's full lattice
    (``sub is None`` or a Gauss-Newton pair) on ``loss``, its loss before this iteration's step
    (:func:`step_items`), and end the pairs that converged (:func:`end_pair`); a solved end
    projection replaces the step's report in ``reports``.

    >>> from torchppm.register import Registration
    >>> img = torch.rand(1, 16, 16, generator=torch.Generator().manual_seed(0))
    >>> reg = Registration(img, img, metric="ssd", grid=5, levels=1, max_iter=1)
    >>> lv, reps = step_items(reg, None, True)
    >>> end_converged(reg, lv, reps, None); bool(reg.active[0]), reg.reasons[0] is not None   # max_iter=1
    (False, True)
    """
    opt = reg.level_optimizer
    for b in range(reg.B):
        if (sub is None or opt.full_steps(b)) and bool(reg.active[b]) and opt.finished(b, loss[b], reg._it):
            rep = end_pair(reg, b)
            if rep is not None and (reports[b] is None or rep.status != "skipped"):
                reports[b] = rep


def settle(reg: Any) -> None:
    """Project the map of every pair of ``reg`` (a :class:`~torchppm.register.Registration`)
    still on its level: a registration read before it finished may stand on a free step
    between projections (:data:`PROJECT_EVERY`); its result is then within the bound on ``Z``.

    >>> from torchppm.register import Registration
    >>> img = torch.rand(1, 16, 16, generator=torch.Generator().manual_seed(0))
    >>> reg = Registration(img, img, metric="ssd", grid=5, levels=1)
    >>> settle(reg); bool(reg.active[0])   # projected (here: already within), still running
    True
    """
    if reg.done or reg.projection is None:
        return
    for b in range(reg.B):
        if bool(reg.active[b]):
            _project(reg, b)
    sync_map(reg)


def sync_map(reg: Any) -> None:
    """Set ``reg.pmap`` (a :class:`~torchppm.register.Registration`'s map of the level) to its
    level optimiser's parameters of every pair."""
    opt = reg.level_optimizer
    reg.pmap.set_theta(torch.stack([opt.theta(b) for b in range(reg.B)]).to(reg.pmap.coeffs))


def _project(reg: Any, b: int, slack: float = 0.0) -> Any:
    """Project pair ``b``'s current map onto the bound (kept when it already holds; ``slack``:
    an intermediate projection, :data:`STEP_SLACK`); the report."""
    opt = reg.level_optimizer
    t, rep = reg.projection.project(b, opt.theta(b), slack)
    if t is not None:
        opt.set_theta(b, t)
    return rep


def _item_loss(objective: LevelObjective, b: int, coeffs: torch.Tensor, affine: torch.Tensor,
               sub: Any = None) -> torch.Tensor:
    """The level loss of pair ``b`` alone, ``(1,)`` (on the sub-lattice ``sub`` when given)."""
    return objective(coeffs, affine, slice(b, b + 1), sub)
