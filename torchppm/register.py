"""Certified non-rigid registration.

The map ``f`` sends FIXED coordinates to MOVING coordinates; the warped image is
``moving(f(x))``. Each iteration (coarse to fine over an image pyramid and a refined
control grid):

1. gradient of ``similarity(moving(f), fixed) + alpha * E_bh(f)`` with respect to the
   coefficients, by autograd (``E_bh``: eq. 31, in model units, so ``alpha`` does not need
   retuning per resolution);
2. an Adam step (per map, vectorised): it moves the current positions ``f(p)`` of the pixel
   centres towards better similarity -- these are the similarity-driven targets;
3. projection onto the certified-distortion set (:mod:`torchppm.projection`): the closest map
   in the L2 metric of the displacement subject to the iso/conf cone constraints on the active
   set with frames -- the same cone program as the deformation solver; skipped when the step
   already satisfies the bound on all of ``Z``;
4. active-set and frame update (inside the projector).

Every result is certified with :func:`torchppm.certificate.certify` on the returned
coefficients.
"""
from __future__ import annotations

import functools
import inspect
import logging
import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Dict, List, Optional, Tuple, Union

import numpy as np
import torch
import torch.nn.functional as F

from ._checks import check_K, check_positive
from .bases import Basis, BSplineBasis
from .domain import Domain
from .energies import biharmonic_form
from .images import as_image_batch
from .mapping import PlanarMap, evaluate_grid
from .metrics import get_metric
from .projection import Projector
from .qc import QCReport, qc_report
from .warp import ALIGN_CORNERS

__all__ = ["register", "Registration", "RegistrationResult", "LevelSpec"]

log = logging.getLogger(__name__)


@dataclass
class RegistrationResult:
    """Outcome of :func:`register`.

    Attributes:
        map: the :class:`PlanarMap` (``B`` maps), fixed -> moving coordinates.
        warped: ``(B, C, H, W)`` moving image resampled by the map, ``moving(f(x))``.
        displacement: ``(B, H, W, 2)`` in pixels, ``(x, y)`` order, ``f(x) - x``.
        certificate: certificate of the first (or only) map; ``certificates`` has all.
        qc: quality report of the first (or only) map's displacement; ``qcs`` has all.
        history: per iteration: level, iteration, loss per item, seconds, active-set size,
            projections.
        seconds: wall time of the whole registration.
    """

    map: PlanarMap
    warped: torch.Tensor
    displacement: torch.Tensor
    certificates: List[Any]
    qcs: List[QCReport]
    history: List[Dict[str, Any]]
    seconds: float
    settings: Dict[str, Any] = field(default_factory=dict)

    @property
    def certificate(self):
        return self.certificates[0]

    @property
    def qc(self) -> QCReport:
        return self.qcs[0]

    def report(self) -> Dict[str, Any]:
        """JSON-safe summary: settings, certificates, QC, timings."""
        return {
            "settings": self.settings,
            "seconds": self.seconds,
            "iterations": len(self.history),
            "certificates": [c.as_dict() for c in self.certificates],
            "qc": [q.as_dict() for q in self.qcs],
            "final_loss": self.history[-1]["loss"] if self.history else None,
        }


@dataclass(frozen=True)
class LevelSpec:
    """One pyramid level: image ``shape`` and the basis used there."""

    shape: Tuple[int, int]
    basis: Basis
    sigma: float


def _make_basis(name: str, dom: Domain, grid: int) -> Basis:
    if name == "bspline":
        return BSplineBasis(dom, (grid, grid))
    from . import bases as _b

    if name == "gaussian" and hasattr(_b, "GaussianBasis"):
        return _b.GaussianBasis(dom, grid=(grid, grid))
    if name == "tps" and hasattr(_b, "TPSBasis"):
        return _b.TPSBasis(dom, grid=(grid, grid))
    raise ValueError(f"basis: expected 'bspline', 'gaussian' or 'tps', got {name!r}")


def _grids(grid: int, levels: int, basis: str) -> List[int]:
    """Control grids per level, coarse to fine; B-spline grids halve exactly where possible."""
    gs = [int(grid)]
    for _ in range(levels - 1):
        g = gs[0]
        if basis == "bspline" and (g + 3) % 2 == 0 and (g + 3) // 2 >= 5:
            gs.insert(0, (g + 3) // 2)
        else:
            gs.insert(0, g)
    return gs


def _pyramid(img: torch.Tensor, shape: Tuple[int, int], sigma: float) -> torch.Tensor:
    """Blur then resample on the ``align_corners=True`` lattice of ``shape`` (same model frame)."""
    if sigma > 0:
        from kornia.filters import gaussian_blur2d

        k = 2 * int(math.ceil(3 * sigma)) + 1
        img = gaussian_blur2d(img, (k, k), (sigma, sigma), border_type="replicate")
    if tuple(img.shape[-2:]) == tuple(shape):
        return img
    return F.interpolate(img, size=shape, mode="bilinear", align_corners=True)


def _transfer(theta: torch.Tensor, old: Basis, new: Basis) -> torch.Tensor:
    """Coefficients ``(B, n_old + 3, 2)`` of ``old`` expressed in ``new`` (exact for B-spline
    knot refinement, least squares otherwise)."""
    if old is new:
        return theta
    n0, n1 = old.n, new.n
    if isinstance(old, BSplineBasis) and isinstance(new, BSplineBasis):
        if old.grid == new.grid:
            return theta
        if new.grid == (2 * old.grid[0] - 3, 2 * old.grid[1] - 3):
            R = old.refinement_matrix().to(theta)
            return torch.cat([torch.einsum("fk,bki->bfi", R, theta[:, :n0]), theta[:, n0:]], 1)
    pts = new.domain.grid(4 * int(math.sqrt(n1)) + 8)
    V0 = old.values(pts).to(theta)
    V1 = new.values(pts).to(theta)
    target = torch.einsum("nk,bki->bni", V0, theta[:, :n0])
    sol = torch.linalg.lstsq(V1.expand(theta.shape[0], -1, -1), target).solution
    return torch.cat([sol, theta[:, n0:]], 1)


class _FieldEvaluator:
    """The map on a fixed pixel lattice, built once per level: for B-splines the separable
    factors ``By (h, gy)`` and ``Bx (w, gx)``, so each iteration is two small float32 matrix
    products (the maths of certificates stays in float64)."""

    def __init__(self, pmap: PlanarMap, shape: Tuple[int, int]) -> None:
        dom = pmap.domain
        h, w = shape
        dev = pmap.coeffs.device
        xs, ys = dom.grid_axes(w, h, dtype=torch.float64, device=dev)
        self.axes = (xs, ys)
        self.basis = pmap.basis
        self.shape = shape
        self.ext = torch.tensor(dom.extent, dtype=torch.float32, device=dev)
        gy, gx = torch.meshgrid(ys, xs, indexing="ij")
        self.P = torch.stack([gx, gy], -1).to(torch.float32)  # (h, w, 2)
        if isinstance(self.basis, BSplineBasis):
            self.Bx = self.basis.axis_matrices(xs, 0, 0)[0].to(torch.float32).T.contiguous()  # (gx, w)
            self.By = self.basis.axis_matrices(ys, 1, 0)[0].to(torch.float32)  # (h, gy)
        else:
            self.Bx = self.By = None

    def normalized(self, coeffs: torch.Tensor, affine: torch.Tensor) -> torch.Tensor:
        """``coeffs (B, n, 2)``, ``affine (B, 2, 3)`` -> ``(B, h, w, 2)`` float32 sampling grid
        (``align_corners=True``), differentiable."""
        B = coeffs.shape[0]
        if self.Bx is None:
            xs, ys = self.axes
            v, _ = evaluate_grid(self.basis, coeffs, affine, xs, ys, jacobian=False)
            return (2.0 * v / self.ext.to(v.dtype) - 1.0).to(torch.float32)
        gxn, gyn = self.basis.grid
        C = coeffs.to(torch.float32).reshape(B, gyn, gxn, 2).permute(0, 3, 1, 2)
        v = torch.matmul(torch.matmul(self.By, C), self.Bx).permute(0, 2, 3, 1)  # (B, h, w, 2)
        a = affine.to(torch.float32)
        v = v + torch.einsum("bij,hwj->bhwi", a[..., :2], self.P) + a[:, None, None, :, 2]
        return 2.0 * v / self.ext - 1.0


class Registration:
    """Step-wise certified registration (for custom loops); :func:`register` runs it to the end.

    Args:
        fixed, moving: images ``(H, W)``, ``(C, H, W)`` or ``(B, C, H, W)`` (tensors or arrays)
            of the same shape; one map per batch item.
        metric: ``"ncc"``, ``"ssd"``, ``"lncc"`` or ``"mi"``.
        K: distortion bound at the collocation points; ``kind``: ``"iso"`` or ``"conf"``.
        basis: ``"bspline"`` (default), ``"gaussian"`` or ``"tps"``.
        grid: control points per axis at the finest level (coarser levels halve the knot
            spacing exactly when ``grid + 3`` is even, e.g. 19 -> 11 -> 7).
        levels: pyramid levels (each halves the resolution).
        alpha: weight of the biharmonic bending energy (model units; resolution independent).
        lr: Adam step in pixels of the finest image (scaled by the level's downsampling);
            default 0.5 px, 0.25 px for ``metric="mi"``.
        max_iter: iterations per level; ``tol``: stop a level when the loss improved by less
            than ``tol`` (relative) over ``patience`` iterations.
        collocation: collocation points per side for the distortion check during the loop.
        mask: optional ``(H, W)`` / ``(B, 1, H, W)`` weights of the fixed image for the metric.
        metric_kwargs: extra arguments of the metric, e.g. ``{"bins": 48}`` for ``"mi"``
            (measured on the bundled multimodal pair: 32 bins 0.106 px, 48 bins 0.092 px at
            1.5x the time) or ``{"window": 7}`` for ``"lncc"``.
        callback: called as ``callback(record)`` after every iteration (progress bars).
    """

    def __init__(self, fixed: Any, moving: Any, metric: str = "ncc", K: float = 3.0, kind: str = "iso",
                 basis: str = "bspline", grid: int = 19, levels: int = 3, alpha: float = 1e-4,
                 lr: Optional[float] = None, max_iter: int = 150, tol: float = 1e-3, patience: int = 10,
                 collocation: int = 64, delta: Optional[float] = None, mask: Any = None,
                 optimizer: str = "adam", adam_eps: float = 1e-4,
                 metric_kwargs: Optional[Dict[str, Any]] = None,
                 certify_kwargs: Optional[Dict[str, Any]] = None,
                 callback: Optional[Callable[[Dict[str, Any]], None]] = None,
                 device: Optional[Union[str, torch.device]] = None) -> None:
        fx, fnd = as_image_batch(fixed, "fixed")
        mv, _ = as_image_batch(moving, "moving")
        if fx.shape[-2:] != mv.shape[-2:] or fx.shape[1] != mv.shape[1]:
            raise ValueError(f"moving: shape {tuple(mv.shape)} does not match fixed {tuple(fx.shape)}")
        if fx.shape[0] != mv.shape[0]:
            if fx.shape[0] == 1:
                fx = fx.expand(mv.shape[0], -1, -1, -1)
            elif mv.shape[0] == 1:
                mv = mv.expand(fx.shape[0], -1, -1, -1)
            else:
                raise ValueError(f"moving: batch {mv.shape[0]} does not match fixed batch {fx.shape[0]}")
        for name, im in (("fixed", fx), ("moving", mv)):
            spread = im.flatten(1).amax(1) - im.flatten(1).amin(1)
            if bool((spread <= 1e-8).any()):
                raise ValueError(f"{name}: image is constant; the similarity (and the registration) is undefined")
        self.device = torch.device(device) if device is not None else fx.device
        self.fixed = fx.to(self.device, torch.float32)
        self.moving = mv.to(self.device, torch.float32)
        self.K = None if K is None else check_K(K)  # None: unconstrained (no projection)
        if kind not in ("iso", "conf"):
            raise ValueError(f"kind: expected 'iso' or 'conf', got {kind!r}")
        self.kind = kind
        self.metric_name = metric
        self.metric = get_metric(metric)
        if metric_kwargs:  # e.g. {"bins": 48} for "mi", {"window": 7} for "lncc"
            known = set(inspect.signature(self.metric).parameters) - {"a", "b", "mask"}
            bad = sorted(set(metric_kwargs) - known)
            if bad:
                raise ValueError(f"metric_kwargs: {bad} are not arguments of the {metric!r} metric "
                                 f"(known: {sorted(known)})")
            self.metric = functools.partial(self.metric, **dict(metric_kwargs))
        H, W = self.fixed.shape[-2:]
        self.domain = Domain.from_shape(int(H), int(W))
        if int(levels) < 1:
            raise ValueError(f"levels: must be >= 1, got {levels!r}")
        grid = int(grid)
        if grid < 4:
            raise ValueError(f"grid: at least 4 control points per axis, got {grid!r}")
        if min(H, W) < grid:
            raise ValueError(f"fixed: image {H}x{W} is smaller than the {grid}x{grid} control grid")
        self.alpha = float(alpha)
        # Adam's eps in loss units per model unit: gradients below it (float32 resampling noise
        # is ~1e-6 for unit-range images) do not produce full-size steps
        self.adam_eps = float(adam_eps)
        if optimizer not in ("lbfgs", "adam"):
            raise ValueError(f"optimizer: expected 'lbfgs' or 'adam', got {optimizer!r}")
        self.optimizer = optimizer
        # the similarity is sampled with a C1 interpolant: bilinear sampling has kinks at the pixel
        # centres, exactly where the identity sits, and Adam turns kinks into full-size steps
        self.interp = "bicubic"
        # Adam step in pixels of the finest level; mutual information (a Parzen histogram) is a
        # rougher landscape and takes half the step (measured on the bundled pairs)
        self.lr_px = check_positive(lr if lr is not None else (0.25 if metric == "mi" else 0.5), "lr")
        self.max_iter = int(max_iter)
        self.tol = float(tol)
        self.patience = int(patience)
        self.callback = callback
        self.collocation = int(collocation)
        self.delta = delta
        self.certify_kwargs = dict(certify_kwargs or {})
        self.mask = None
        if mask is not None:
            m = torch.as_tensor(np.asarray(mask) if not isinstance(mask, torch.Tensor) else mask).float()
            while m.ndim < 4:
                m = m.unsqueeze(0)
            self.mask = m.to(self.device)
        self.settings = dict(metric=metric, K=self.K, kind=kind, basis=basis, grid=grid, levels=int(levels),
                             alpha=self.alpha, lr=self.lr_px, optimizer=optimizer,
                             metric_kwargs=dict(metric_kwargs or {}), max_iter=self.max_iter, tol=self.tol,
                             collocation=self.collocation)
        # ---- pyramid and bases, coarse to fine
        gs = _grids(grid, int(levels), basis)
        self.levels: List[LevelSpec] = []
        for li, g in enumerate(gs):
            f = 2 ** (len(gs) - 1 - li)
            shape = (max(8, int(round((H - 1) / f)) + 1), max(8, int(round((W - 1) / f)) + 1))
            # levels with the same control grid share one basis (transfer is then the identity)
            b = self.levels[-1].basis if li and gs[li - 1] == g else _make_basis(basis, self.domain, g)
            self.levels.append(LevelSpec(shape, b, 0.5 * f if f > 1 else 0.0))
        self.B = self.fixed.shape[0]
        self.history: List[Dict[str, Any]] = []
        self.level = -1
        self.pmap: Optional[PlanarMap] = None
        self.done = False
        self._t0 = time.perf_counter()
        self._next_level()

    # ------------------------------------------------------------------ level set-up
    def _next_level(self) -> None:
        self.level += 1
        if self.level >= len(self.levels):
            self.done = True
            return
        spec = self.levels[self.level]
        basis = spec.basis
        if self.pmap is None:
            theta = PlanarMap(basis, batch_size=self.B).theta().detach()
        else:
            theta = _transfer(self.pmap.theta().detach(), self.pmap.basis, basis)
        self.pmap = PlanarMap(basis, batch_size=self.B, device=self.device)
        self.pmap.set_theta(theta.to(self.device))
        self.optimise_affine = not basis.reproduces_affine
        self.projector = None
        self.states = []
        if self.K is not None:
            self.projector = Projector(basis, K=self.K, kind=self.kind, collocation=self.collocation,
                                       delta=self.delta, optimise_affine=self.optimise_affine)
            self.states = [self.projector.new_state(theta[b].cpu()) for b in range(self.B)]
        Q = biharmonic_form(basis)
        self.Q = torch.as_tensor(Q.toarray() if hasattr(Q, "toarray") else np.asarray(Q),
                                 dtype=torch.float64, device=self.device)
        self.fixed_l = _pyramid(self.fixed, spec.shape, spec.sigma)
        self.moving_l = _pyramid(self.moving, spec.shape, spec.sigma)
        self.mask_l = None
        if self.mask is not None:
            self.mask_l = F.interpolate(self.mask, size=spec.shape, mode="bilinear", align_corners=True)
        # per-pair optimisation variables and optimisers (pairs are independent)
        f = 2 ** (len(self.levels) - 1 - self.level)
        self.lr = self.lr_px * f / self.domain.scale
        self._affine = [self.pmap.affine[b].detach().clone() for b in range(self.B)]
        self._leaves = []
        for b in range(self.B):
            lv = [self.pmap.coeffs[b].detach().clone().requires_grad_(True)]
            if self.optimise_affine:
                lv.append(self.pmap.affine[b].detach().clone().requires_grad_(True))
            self._leaves.append(lv)
        with torch.no_grad():
            probe = basis.values(self.domain.grid(33, 33)).abs().sum(1)
        self._gain = max(1.0, float(probe.max()))
        self._opts = [self._make_optimizer(b) for b in range(self.B)]
        # Adam: halve the step when the loss stalls (a fixed step never settles)
        self._scheds = [torch.optim.lr_scheduler.ReduceLROnPlateau(o, factor=0.5, patience=3, threshold=1e-4)
                        if self.optimizer == "adam" else None for o in self._opts]
        self.active = torch.ones(self.B, dtype=torch.bool)
        self._losses: List[List[float]] = [[] for _ in range(self.B)]
        self._stationary = [False] * self.B
        self._best_theta: List[Optional[torch.Tensor]] = [None] * self.B
        self._min = [math.inf] * self.B
        self._it = 0
        self._field = _FieldEvaluator(self.pmap, spec.shape)

    # ------------------------------------------------------------------ the loop
    def loss(self) -> torch.Tensor:
        """Per-item loss ``(B,)`` of the current map at the current level (similarity + bending)."""
        return self._loss(self.pmap.coeffs, self.pmap.affine, slice(None))

    def _loss(self, coeffs: torch.Tensor, affine: torch.Tensor, items) -> torch.Tensor:
        """Loss ``(b,)`` of the maps ``coeffs (b, n, 2)``, ``affine (b, 2, 3)`` for the pairs ``items``."""
        grid = self._field.normalized(coeffs, affine)
        warped = F.grid_sample(self.moving_l[items], grid, mode=self.interp, padding_mode="border",
                               align_corners=ALIGN_CORNERS)
        # the metric in float64 (float32 rounding is the noise floor at the identity), except
        # the mutual information, whose Parzen histogram is far coarser than float32 rounding
        mdt = torch.float32 if self.metric_name == "mi" else torch.float64
        warped, fixed = warped.to(mdt), self.fixed_l[items].to(mdt)
        if self.mask_l is not None:
            m = self.mask_l if self.mask_l.shape[0] == 1 else self.mask_l[items]
            sim = self.metric(warped, fixed, mask=m)
        else:
            sim = self.metric(warped, fixed)
        th = torch.cat([coeffs, affine.transpose(1, 2)], dim=1)
        bend = torch.einsum("bki,kl,bli->b", th.to(torch.float64), self.Q, th.to(torch.float64))
        return sim.to(torch.float64) + self.alpha * bend

    def _make_optimizer(self, b: int):
        leaves = self._leaves[b]
        if self.optimizer == "lbfgs":
            return torch.optim.LBFGS(leaves, lr=1.0, max_iter=1, max_eval=8, history_size=10,
                                     line_search_fn="strong_wolfe", tolerance_grad=1e-9,
                                     tolerance_change=1e-12)
        # a coefficient step moves f by up to ``gain`` times as much (sum_i |f_i| <= gain); scale it
        # so that every basis takes steps of about ``lr`` in displacement (B-splines: gain 1)
        groups = [{"params": [leaves[0]], "lr": self.lr / self._gain}]
        if len(leaves) > 1:
            groups.append({"params": leaves[1:], "lr": self.lr})
        return torch.optim.Adam(groups, lr=self.lr, eps=self.adam_eps)

    def _restore_best(self, b: int) -> None:
        """End of a level for pair ``b``: keep the best map seen (each was projected, so feasible)."""
        th = self._best_theta[b]
        if th is None:
            return
        n = self.pmap.basis.n
        with torch.no_grad():
            self._leaves[b][0].copy_(th[:n].to(self._leaves[b][0]))
            if self.optimise_affine:
                self._leaves[b][1].copy_(th[n:].T.to(self._leaves[b][1]))

    def _theta_of(self, b: int) -> torch.Tensor:
        c, a = self._leaves[b][0], (self._leaves[b][1] if self.optimise_affine else self._affine[b])
        return torch.cat([c.detach(), a.detach().T], dim=0)

    def step(self) -> Dict[str, Any]:
        """One iteration for every unconverged pair: optimiser step on the similarity (L-BFGS with
        a strong-Wolfe line search by default, or Adam), projection onto the certified-distortion
        set, active-set and frame update. Returns the iteration's record."""
        if self.done:
            raise RuntimeError("registration has finished; read result()")
        t0 = time.perf_counter()
        lv: List[Optional[float]] = [None] * self.B
        reps: List[Any] = [None] * self.B
        for b in range(self.B):
            if not bool(self.active[b]):
                continue
            opt, leaves = self._opts[b], self._leaves[b]
            aff = (lambda: leaves[1][None]) if self.optimise_affine else (lambda: self._affine[b][None])

            def closure():
                opt.zero_grad()
                loss = self._loss(leaves[0][None], aff(), slice(b, b + 1)).sum()
                loss.backward()
                return loss

            before = self._theta_of(b)
            lv[b] = float(opt.step(closure).detach())
            # a gradient below Adam's eps is resampling noise: the pair is at a stationary point
            grads = [p.grad for p in leaves if p.grad is not None]
            self._stationary[b] = bool(grads) and max(float(g.abs().max()) for g in grads) < self.adam_eps
            if lv[b] < self._min[b]:
                self._min[b] = lv[b]
                self._best_theta[b] = before  # the loss was measured at the map before the step
            if self.projector is not None:
                theta = self._theta_of(b).cpu()
                t, r = self.projector.project(theta, self.states[b])
                reps[b] = r
                if r.status != "skipped":
                    n = self.pmap.basis.n
                    with torch.no_grad():
                        leaves[0].copy_(t[:n].to(leaves[0]))
                        if self.optimise_affine:
                            leaves[1].copy_(t[n:].T.to(leaves[1]))
                    if self.optimizer == "lbfgs":  # curvature pairs are stale after a projection
                        self._opts[b] = self._make_optimizer(b)
        # convergence per item (on the loss before this iteration's step): stop a level when the
        # loss improved by less than ``tol`` (relative) over the last ``patience`` iterations
        for b in range(self.B):
            if not bool(self.active[b]):
                continue
            L = self._losses[b]
            L.append(lv[b])
            if self._scheds[b] is not None:
                self._scheds[b].step(lv[b])
            small = self._opts[b].param_groups[0]["lr"] < self.lr / self._gain / 32
            stalled = len(L) > self.patience and \
                L[-self.patience - 1] - min(L[-self.patience:]) < self.tol * max(abs(L[-self.patience - 1]), 1e-12)
            if stalled or small or self._stationary[b] or self._it + 1 >= self.max_iter:
                self.active[b] = False
                self._restore_best(b)
        self.pmap.set_theta(torch.stack([self._theta_of(b) for b in range(self.B)]).to(self.pmap.coeffs))
        self._it += 1
        rec = {
            "level": self.level, "iteration": self._it, "loss": lv,
            "seconds": time.perf_counter() - t0,
            "active_set": [int(s.active.sum()) for s in self.states],
            "projected": [bool(r is not None and r.status != "skipped") for r in reps],
            "max_distortion": [None if r is None else r.max_distortion_after for r in reps],
        }
        self.history.append(rec)
        if self.callback is not None:
            self.callback(rec)
        if not bool(self.active.any()):
            self._next_level()
        return rec

    def run(self) -> "RegistrationResult":
        """Iterate to convergence on every level and return :meth:`result`."""
        while not self.done:
            self.step()
        return self.result()

    def result(self) -> RegistrationResult:
        """Certify the final map(s) and assemble the :class:`RegistrationResult`."""
        from .certificate import certify

        pmap = self.pmap.detached_copy()
        with torch.no_grad():
            grid = pmap.sampling_grid(self.domain.shape).to(torch.float32)
            warped = F.grid_sample(self.moving, grid, mode="bilinear", padding_mode="border",
                                   align_corners=ALIGN_CORNERS)
            disp = pmap.displacement()
        certs = []
        for b in range(self.B):
            one = PlanarMap(pmap.basis, pmap.coeffs[b:b + 1], pmap.affine[b:b + 1])
            # unconstrained runs (K=None) are still certified; K only plans the check grid there
            kw = dict(K=self.K if self.K is not None else 10.0, kind=self.kind)
            if self.delta is not None:
                kw["delta"] = self.delta
            kw.update(self.certify_kwargs)
            certs.append(certify(one, self.domain, **kw))
        qcs = [qc_report(disp[b].cpu()) for b in range(self.B)]
        return RegistrationResult(map=pmap, warped=warped, displacement=disp, certificates=certs, qcs=qcs,
                                  history=self.history, seconds=time.perf_counter() - self._t0,
                                  settings=self.settings)


def register(fixed: Any, moving: Any, metric: str = "ncc", K: float = 3.0, kind: str = "iso",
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
    """
    return Registration(fixed, moving, metric=metric, K=K, kind=kind, **kwargs).run()
