"""Certified non-rigid registration.

The map ``f`` sends FIXED coordinates to MOVING coordinates; the warped image is
``moving(f(x))``. Each iteration (coarse to fine over an image pyramid and a refined
control grid, :mod:`torchppm.registration.schedule`):

1. gradient of ``similarity(moving(f), fixed) + alpha * E_bh(f)`` with respect to the
   coefficients, by autograd (``E_bh``: eq. 31, in model units, so ``alpha`` does not need
   retuning per resolution; :mod:`torchppm.registration.objective`);
2. a step (per map) that moves the current positions ``f(p)`` of the pixel centres towards
   better similarity -- these are the similarity-driven targets: for NCC, SSD and MI on B-splines a
   Gauss-Newton (Levenberg-Marquardt) step on every pixel, kept when it satisfies the bound on
   all of ``Z`` (:mod:`torchppm.registration.newton_optimizer`; a few steps per level), else --
   other metrics and bases, or once the bound binds -- an Adam step
   (:mod:`torchppm.registration.optimizer`), on a random sub-lattice of the pixels on large levels;
3. projection onto the certified-distortion set (:mod:`torchppm.registration.constraint`,
   :mod:`torchppm.projection`): the closest map in the L2 metric of the displacement subject to
   the iso/conf cone constraints on the active set with frames -- the same cone program as the
   deformation solver; skipped when the step already satisfies the bound on all of ``Z``;
   every :data:`~torchppm.registration.levels.PROJECT_EVERY` iterations (free optimiser steps
   between, every iteration with hard landmarks) and at the end of each level, so every level
   ends on a projected map;
4. active-set and frame update (inside the projector).

Every result is certified on the returned coefficients, all pairs in one
:func:`torchppm.certificate.certify_batch` call with the finer pass of
:func:`~torchppm.certificate.certify_tight`.
"""
from __future__ import annotations

import functools
import logging
import time
from typing import Any, Callable, Dict, List, Optional, Union

import torch

from ._checks import (check_choice, check_device, check_int, check_K, check_kind, check_nonneg, check_number,
                      check_positive)
from ._threads import choose_threads, metric_work, torch_threads
from .domain import Domain
from .mapping import PlanarMap
from .registration import LevelSpec, level_schedule
from .registration.finish import assemble_result
from .registration.newton_optimizer import affine_stage_metric, choose_optimizer
from .registration.images import image_pair, metric_function, on_policy_threads, registration_masks
from .registration.initial import initial_theta
from .registration.inputs import (check_channel_weights, check_hard_landmarks, check_init, check_landmark_weight,
                                  check_landmarks)
from .registration.levels import (bound_clock, build_level, end_converged, history_record, level_loss, settle,
                                  step_items, sync_map)
from .registration.result import RegistrationResult, settings_record
from .registration.schedule import check_grid_fits, finest_collocation
from .registration.validation import (check_certify_kwargs, check_memory, clamp_levels,
                                      intensity_scale)

__all__ = ["register", "Registration", "RegistrationResult", "LevelSpec", "AUTO_SAMPLES"]

#: default ``samples=`` per metric of Adam steps (``samples="auto"``; Gauss-Newton steps take
#: every pixel; :mod:`torchppm.registration.sampling` has the measurements): a 2048-pixel random
#: sub-lattice per step for mutual information (bundled ``multimodal``: EPE 0.091 px; 4096:
#: 0.106 px at 1.1x the CPU time; every pixel: 0.106 px at 2.9x), 16384 for NCC (on levels of
#: at least 32768 pixels; bundled pairs: ``smooth`` 0.027 px either way at 0.9x the time of every
#: pixel, ``affine`` 0.032 px instead of 0.085, ``misaligned`` 0.046 px instead of 0.095); SSD and
#: LNCC use every pixel
AUTO_SAMPLES: Dict[str, int] = {"mi": 2048, "ncc": 16384}

log = logging.getLogger(__name__)

_METRICS = ("ncc", "ssd", "lncc", "mi")
_BASES = ("bspline", "gaussian", "tps")


class Registration:
    """Step-wise certified registration (for custom loops); :func:`register` runs it to the end.

    Args:
        fixed, moving: images ``(H, W)``, ``(C, H, W)`` or ``(B, C, H, W)`` (real tensors or
            arrays) of the same shape; one map per batch item. They are detached: the
            registration differentiates with respect to the map, not through the images.
            For ``metric="ssd"`` both are divided by the fixed image's robust intensity range
            (1st-99th percentile) inside the loss, so the result does not depend on the contrast.
        metric: ``"ncc"``, ``"ssd"``, ``"lncc"`` or ``"mi"``.
        K: distortion bound at the collocation points (``None``: unconstrained, no projection);
            ``kind``: ``"iso"`` or ``"conf"``.
        basis: ``"bspline"`` (default), ``"gaussian"`` or ``"tps"``.
        grid: control points per axis at the finest level (coarser levels halve the knot
            spacing exactly when ``grid + 3`` is even, e.g. 19 -> 11 -> 7); at most half the
            pixels of the shorter image side, and refused when its quadratic forms would not
            fit in memory.
        levels: control-grid levels of the pyramid (each halves the resolution); clamped, with a
            warning, to the levels whose shorter side keeps at least 8 pixels. On large images the
            grids are registered at about 16 pixels per knot span and a last level takes the
            finest grid to the full image (:func:`~torchppm.registration.schedule.level_schedule`):
            a 512^2 pair runs four levels, 65^2 to 512^2.
        alpha: weight of the biharmonic bending energy (model units; resolution independent).
        lr: Adam step in pixels of the finest image (scaled by the level's downsampling);
            default 0.5 px, 0.25 px for ``metric="mi"`` (a Parzen histogram is a rougher
            landscape; measured on the bundled pairs).
        max_iter: iterations per level; ``tol``: stop a level when the loss improved by less
            than ``tol`` (relative) over ``patience`` iterations.
        collocation: collocation points per side for the distortion check during the loop, on
            the finest level; default: 4 per knot span of a B-spline grid's longer side, 16 to 64
            (64 for the default grid 19 and for other bases:
            :func:`~torchppm.registration.schedule.finest_collocation`). Coarser B-spline levels
            take as many per knot span, at least 16
            (:func:`~torchppm.registration.schedule.level_collocation`).
        delta: conformal lower bound on ``sigma`` (eq. 28b), for ``kind="conf"``.
        mask, fixed_mask: optional ``(H, W)`` / ``(B, 1, H, W)`` weights of the fixed image for
            the metric (two names of one argument); moving_mask: the same for the moving image,
            sampled at ``f(x)`` with the map's field.
        overlap: weight the metric by the overlap ``fixed_mask(x) * moving_mask(f(x)) *
            [f(x) inside the moving image]`` (default; border padding does not drive the map).
        init: the start of the non-rigid stage: ``"none"`` (the identity, default),
            ``"rigid"``, ``"similarity"`` or ``"affine"`` (an affine stage first:
            :mod:`torchppm.affine`, on the same pyramid and loss), a ``(2, 3)`` matrix in pixel
            coordinates fixed -> moving, or a :class:`PlanarMap`. Recommended for pairs with a
            global misalignment (rotation, scale, shift). ``K`` bounds the distortion of the
            *whole* map (affine part included): a rotation costs nothing, a scale ``s`` costs
            ``s`` (iso), an anisotropic affine eats into ``K``.
        landmarks: optional ``(fixed_points, moving_points)``, ``(L, 2)`` pixel ``(x, y)``;
            landmark_weight: the weight ``lambda`` of the soft term
            ``lambda * mean_l |f(p_l) - q_l|^2`` (model units), or ``"hard"``: the paper's
            positional constraints ``f(p_l) = q_l`` inside every projection (each level starts
            projected, and the returned map meets them to <= 0.1 px; needs ``K``). Hard
            landmarks ``K`` cannot meet raise :class:`~torchppm.registration.inputs.LandmarkError`
            (a ``ValueError`` and an :class:`~torchppm.socp.InfeasibleError`) naming them --
            up front when two of them ask for a stretch above ``K`` (``kind="iso"``), else from
            the projection. Every projection then runs the cone program (slower per step). The
            result's report has the target registration error of every landmark before and after.
        spacing: ``(sx, sy)`` physical size of a pixel (default square): the model frame, the
            distortion, ``K`` and the certificate are in physical units; displacements and
            landmarks stay in pixels.
        channel_weights: ``C`` weights of the channels in the metric (default equal).
        optimizer: ``"auto"`` (default): ``"gauss-newton"`` (:mod:`torchppm.registration.newton_optimizer`)
            for ``"ncc"`` / ``"ssd"`` / one-channel ``"mi"`` with B-splines and no landmarks, else
            ``"adam"``; or ``"lbfgs"``. adam_eps: gradients below it (loss units per model unit;
            float32 resampling noise is ~1e-6 for unit-range images) end a level.
        metric_kwargs: extra arguments of the metric, e.g. ``{"bins": 48}`` for ``"mi"``
            (measured on the bundled multimodal pair: 32 bins 0.106 px, 48 bins 0.092 px at
            1.5x the time) or ``{"window": 7}`` for ``"lncc"``.
        certify_kwargs: passed to :func:`torchppm.certificate.certify` for the result (its
            keys are checked up front).
        callback: called as ``callback(record)`` after every iteration (progress bars).
        device: where to run (default: the fixed image's device).
        threads: torch intra-op threads (default: :func:`torchppm._threads.choose_threads` for
            each level's pixels for its steps, for the whole image for the result; torch's own
            setting is restored after each call). The count can change the last bits of the
            result (the order of parallel sums): pass it for bit-identical runs across loads.
        samples: pixels of the random sub-lattice on which each step evaluates the similarity
            and its gradient on the levels with more than twice as many pixels
            (:mod:`torchppm.registration.sampling`; ``None``: every pixel, every step; not for
            ``"lncc"``; Adam steps only; ``"auto"``, the default: :data:`AUTO_SAMPLES` -- 2048
            for ``"mi"``, 16384 for ``"ncc"``, every pixel for ``"ssd"``); the step is halved at every observed
            loss without progress (:class:`~torchppm.registration.optimizer.LevelOptimizer`);
            the measured effect on the bundled pairs is tabulated in
            :mod:`torchppm.registration.sampling`. eval_every: the loss is
            observed every ``eval_every`` iterations there, on a fixed random sub-lattice of
            :data:`~torchppm.registration.sampling.OBSERVED_PIXELS` pixels on the levels of
            twice as many, else on every pixel (best iterate, convergence;
            ``patience`` counts iterations); seed: of the draws.

    >>> img = torch.rand(1, 16, 16, generator=torch.Generator().manual_seed(0))
    >>> reg = Registration(img, img, metric="ssd", grid=5, levels=1, max_iter=3)
    >>> rec = reg.step()
    >>> rec["level"], rec["iteration"], rec["projected"]
    (0, 1, [False])
    >>> reg.run().certificate.locally_injective
    True
    """

    @on_policy_threads
    def __init__(self, fixed: Any, moving: Any, metric: str = "ncc", K: Optional[float] = 3.0, kind: str = "iso",
                 basis: str = "bspline", grid: int = 19, levels: int = 3, alpha: float = 1e-4,
                 lr: Optional[float] = None, max_iter: int = 150, tol: float = 1e-3, patience: int = 10,
                 collocation: Optional[int] = None, delta: Optional[float] = None, mask: Any = None,
                 fixed_mask: Any = None, moving_mask: Any = None, overlap: bool = True, init: Any = "none",
                 landmarks: Any = None, landmark_weight: Any = 100.0, spacing: Any = None,
                 channel_weights: Any = None,
                 optimizer: str = "auto", adam_eps: float = 1e-4,
                 metric_kwargs: Optional[Dict[str, Any]] = None,
                 certify_kwargs: Optional[Dict[str, Any]] = None,
                 callback: Optional[Callable[[Dict[str, Any]], None]] = None,
                 device: Optional[Union[str, torch.device]] = None, threads: Optional[int] = None,
                 samples: Union[int, str, None] = "auto", eval_every: int = 5, seed: int = 0) -> None:
        fx, mv = image_pair(fixed, moving)
        self.device = check_device(device) if device is not None else fx.device
        self.fixed = fx.to(self.device, torch.float32)
        self.moving = mv.to(self.device, torch.float32)
        self.K = None if K is None else check_K(K)
        self.kind = check_kind(kind)
        self.metric_name = check_choice(metric, "metric", _METRICS)
        self.metric = metric_function(metric, metric_kwargs)
        cw = self.channel_weights = check_channel_weights(channel_weights, int(fx.shape[1]))
        if cw is not None:
            self.metric = functools.partial(self.metric, channel_weights=cw)
        check_choice(basis, "basis", _BASES)
        grid, levels = check_int(grid, "grid", lo=4), check_int(levels, "levels", lo=1)
        H, W = self.fixed.shape[-2:]
        check_grid_fits(grid, int(H), int(W))
        if K is not None:
            check_memory(grid * grid, grid)
        levels = clamp_levels(levels, int(H), int(W))
        self.domain = Domain.from_shape(int(H), int(W), spacing=spacing)
        self.landmark_weight = check_landmark_weight(landmark_weight)
        self.landmarks = None if landmarks is None else check_landmarks(landmarks, self.domain)
        self._handles = None  # hard landmarks: positional constraints of every projection
        if self.landmarks is not None and self.landmark_weight == "hard":
            check_hard_landmarks(*self.landmarks, self.K, self.kind, self.domain)
            self._handles = self.landmarks
        self.init = check_init(init, int(self.fixed.shape[0]))
        if not isinstance(overlap, bool):
            raise TypeError(f"overlap: expected a bool, got {type(overlap).__name__}")
        self.overlap = overlap
        self.mask, self.moving_mask = registration_masks(mask, fixed_mask, moving_mask, tuple(self.fixed.shape),
                                                         self.device, self.init)
        self.alpha = check_nonneg(alpha, "alpha")
        self.adam_eps = check_positive(adam_eps, "adam_eps")
        self.optimizer = choose_optimizer(optimizer, self.metric_name, basis, int(fx.shape[1]),
                                          self.landmarks is not None, 2 * grid * grid)
        self.lr_px = check_positive(lr if lr is not None else (0.25 if metric == "mi" else 0.5), "lr")
        self.max_iter = check_int(max_iter, "max_iter", lo=1)
        self.tol = check_nonneg(tol, "tol")
        self.patience = check_int(patience, "patience", lo=1)
        if callback is not None and not callable(callback):
            raise TypeError(f"callback: expected a callable, got {type(callback).__name__}")
        self.callback = callback
        if collocation is not None:
            check_int(collocation, "collocation", lo=2)
        self.delta = check_number(delta, "delta", lo=0.0, lo_open=True, allow_none=True)
        self.certify_kwargs = check_certify_kwargs(certify_kwargs)
        # SSD is in squared intensity units: both images in units of the fixed image's robust
        # range, so that its loss and stopping tests do not depend on the contrast
        self._iscale = intensity_scale(self.fixed) if self.metric_name == "ssd" else None
        self.levels: List[LevelSpec] = level_schedule(self.domain, basis, grid, levels)
        self.collocation = finest_collocation(collocation, self.levels[-1].basis)
        self.settings = settings_record(self, metric, kind, basis, grid, levels, self.optimizer, metric_kwargs, cw)
        self.B = self.fixed.shape[0]
        self._threads, self._work = threads, metric_work(self.metric_name, self.optimizer)
        self.threads = choose_threads(self.B * H * W, threads, per_pixel=self._work)
        if isinstance(samples, str):
            check_choice(samples, "samples", ("auto",))
            samples = AUTO_SAMPLES.get(self.metric_name)
        self.samples = check_int(samples, "samples", lo=16) if samples is not None else None
        self.eval_every = check_int(eval_every, "eval_every", lo=1)
        self.seed = check_int(seed, "seed", lo=0)
        self.history: List[Dict[str, Any]] = []
        self.level = -1
        self.pmap: Optional[PlanarMap] = None
        self.done = False
        self._t0 = time.perf_counter()
        self._objectives: Dict[int, Any] = {}   # the levels' losses the affine stage built (level_loss)
        t_affine = time.perf_counter()
        self._theta0, self.start_affine, self.affine_history = initial_theta(
            self.init, self.levels, self.domain, self.B, functools.partial(level_loss, self), self.fixed,
            self.moving, (self.mask, self.moving_mask), self.lr_px,
            gauss_newton=affine_stage_metric(self.optimizer, self.metric_name, fx.shape[1]))
        #: wall seconds of the start map (the affine stage of ``init``, with the level losses it builds)
        self.affine_seconds = time.perf_counter() - t_affine
        self._next_level()

    # ------------------------------------------------------------------ level set-up
    def _next_level(self) -> None:
        """Move to the next level: transfer the map, build its loss, optimiser and projection."""
        self.level += 1
        if self.level >= len(self.levels):
            self.done = True
            return
        lv = build_level(self, self.level)
        self.pmap, self.projection, self.objective, self.sampler, self.level_optimizer, self._step_threads = lv
        self.active = torch.ones(self.B, dtype=torch.bool)
        self._it = 0
        self.reasons: List[Optional[str]] = [None] * self.B  # of the level that ran last

    # ------------------------------------------------------------------ the loop
    def loss(self) -> torch.Tensor:
        """Per-item loss ``(B,)`` of the current map at the current level (similarity + bending),
        differentiable in ``pmap.coeffs`` (and ``pmap.affine``)."""
        return self.objective(self.pmap.coeffs, self.pmap.affine, slice(None))

    def step(self) -> Dict[str, Any]:
        """One iteration for every unconverged pair: optimiser step on the loss, on every
        ``PROJECT_EVERY``-th iteration and at a level's end the projection onto the
        certified-distortion set with the active-set and frame update; moves to the next level
        when every pair has converged. Returns the iteration's record
        (:attr:`RegistrationResult.history`)."""
        with torch_threads(self._step_threads):
            return self._step()

    def _step(self) -> Dict[str, Any]:
        if self.done:
            raise RuntimeError("registration has finished; read result()")
        t0 = time.perf_counter()
        sub = self.sampler.draw()  # None: the full lattice
        # sub-sampled: the full loss of the map before the step every ``eval_every`` iterations
        # decides the best iterate and convergence (before the step, as the full path does)
        evaluate = sub is None or self._it % self.eval_every == 0
        bound0 = bound_clock(self)
        lv, reps = step_items(self, sub, evaluate)
        end_converged(self, lv, reps, sub)
        sync_map(self)
        self._it += 1
        rec = history_record(self, lv, reps, t0, bound0)
        self.history.append(rec)
        if self.callback is not None:
            self.callback(rec)
        if not bool(self.active.any()):
            self._next_level()
        return rec

    def run(self) -> RegistrationResult:
        """Iterate to convergence on every level and return :meth:`result`."""
        while not self.done:
            self.step()
        return self.result()

    def result(self) -> RegistrationResult:
        """Certify the final map(s) and assemble the :class:`RegistrationResult` (unfinished: projected first)."""
        with torch_threads(self.threads):
            settle(self)
            return assemble_result(self)


def register(fixed: Any, moving: Any, metric: str = "ncc", K: Optional[float] = 3.0, kind: str = "iso",
             **kwargs: Any) -> RegistrationResult:
    """Register ``moving`` to ``fixed`` with a certified injective, bounded-distortion map.

    Args:
        fixed, moving: ``(H, W)``, ``(C, H, W)`` or ``(B, C, H, W)`` tensors or numpy arrays.
        metric: ``"ncc"`` | ``"ssd"`` | ``"lncc"`` | ``"mi"``.
        K: distortion bound on the collocation points; kind: ``"iso"`` | ``"conf"``.
        **kwargs: see :class:`Registration`.
    Returns:
        :class:`RegistrationResult` with ``map``, ``warped``, ``displacement`` (pixels),
        ``certificate``, ``qc`` and ``history``.

    >>> img = torch.rand(1, 16, 16, generator=torch.Generator().manual_seed(0))
    >>> res = register(img, img, metric="ssd", grid=5, levels=1, max_iter=3)
    >>> res.displacement.shape, res.qc.folds, res.report()["iterations"]
    (torch.Size([1, 16, 16, 2]), 0, 1)
    """
    return Registration(fixed, moving, metric=metric, K=K, kind=kind, **kwargs).run()
