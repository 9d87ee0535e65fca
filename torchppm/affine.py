"""The affine stage of registration: a rigid, similarity or affine pre-alignment.

Before the certified non-rigid stage, :func:`torchppm.register.register` (``init=...``) can
align the pair globally with a map ``f(x) = c + t + M (x - c)`` (fixed -> moving, model units,
``c`` the centre of the domain):

* ``"rigid"``: ``M = R(phi)``; ``"similarity"``: ``M = s R(phi)``; ``"affine"``:
  ``M = R(phi) [[sx, h], [0, sy]]`` (6 parameters);
* start: the best (lowest loss at the coarsest level after :data:`START_ITERS` Adam steps) of
  a few rotations (``0, +-15, +-30, +-45`` degrees for rigid, similarity and affine) combined
  with no shift or with the shift of the intensity centres of mass (:func:`centre_of_mass`);
  all starts of all pairs are stepped together, one batched loss per step;
* then Adam on the parameters, coarse to fine over the image pyramid of the registration,
  with the same loss (:class:`torchppm.registration.LevelObjective`: the same metric, masks and
  overlap weighting) evaluated on the zero non-rigid part, on a regular sub-lattice of at most
  :data:`AFFINE_PIXELS` pixels per level; the finer levels take steps of :data:`REFINE_STEP`
  times the coarsest's. Torch autograd on at most 6 numbers per pair, so the stage is fast
  (bundled ``misaligned``, 256 x 256, ``init="affine"``: 0.36 s of CPU instead of 0.95 s, 1
  thread).

The result is one affine ``(B, 2, 3)`` ``[M | b]`` per pair; :func:`fold_affine` writes it into
the starting map of the non-rigid stage. For a basis that reproduces affine maps (B-splines)
the affine part is folded into the coefficients -- the cone program fixes the map's own affine
rows at the identity for such bases -- so the non-rigid stage and its projection act on the
whole map: ``K`` bounds the distortion of the whole map, a rotation costs nothing (its
distortion is 1, and the frames of eq. 27 follow the rotation), a scale ``s`` costs ``s`` (iso)
and an anisotropic affine eats into ``K``.
"""
from __future__ import annotations

import logging
import math
from typing import Any, Callable, List, Optional, Sequence, Tuple

import torch

from ._optim import Adam, ReduceOnPlateau
from .bases import Basis
from .domain import Domain
from .registration.gauss_newton import LAMBDA0, affine_gauss_newton_matrix, lm_step
from .registration.sampling import stride_lattice

__all__ = ["AFFINE_KINDS", "AFFINE_PIXELS", "REFINE_STEP", "RESTART_STEP", "START_ITERS", "START_KEEP",
           "START_PRUNE_AFTER", "affine_jacobian", "affine_matrix", "centre_of_mass", "fold_affine", "affine_align",
           "n_params"]

log = logging.getLogger(__name__)

#: the kinds of global alignment of the affine stage
AFFINE_KINDS = ("rigid", "similarity", "affine")

_START_ANGLES_DEG = (0.0, 15.0, -15.0, 30.0, -30.0, 45.0, -45.0)
#: Adam steps of each start of the start search (all starts in one batched loss per step)
START_ITERS = 15
#: the start search drops all but each pair's :data:`START_KEEP` best starts after this many of
#: its steps (bundled ``misaligned``: the affine stage 0.19 -> 0.165 CPU s, the same alignment)
START_PRUNE_AFTER = 5
START_KEEP = 3
#: Adam's step (in units of the per-parameter step) of the kept starts' remaining steps: a new
#: Adam with a full step jolted them away from where the first steps had brought them
RESTART_STEP = 0.25
#: Adam's step (in units of the per-parameter step) on the levels after the first: they refine
#: an alignment, and a full first step (Adam moves every parameter by its whole step) left the
#: finer levels above their start loss, so they ended at it (bundled ``misaligned``: the
#: finer levels then refine, EPE after registration 0.095 -> 0.046 px)
REFINE_STEP = 0.5
#: the affine stage's loss is evaluated on a regular sub-lattice of at most this many pixels
#: per level (stride ``s``: every ``s``-th row and column): six parameters need far fewer
#: pixels than the non-rigid stage
AFFINE_PIXELS = 5000


def n_params(kind: str) -> int:
    """Parameters of a ``kind`` of :data:`AFFINE_KINDS`: rigid 3, similarity 4, affine 6.

    >>> [n_params(k) for k in AFFINE_KINDS]
    [3, 4, 6]
    """
    return {"rigid": 3, "similarity": 4, "affine": 6}[kind]


def affine_matrix(params: torch.Tensor, kind: str, centre: torch.Tensor) -> torch.Tensor:
    """``params: (B, P)`` -> ``(B, 2, 3)`` affine ``[M | b]`` (model units) of
    ``f(x) = c + t + M (x - c)``; differentiable.

    Parameters: ``(phi, tx, ty)`` rigid, ``(phi, log s, tx, ty)`` similarity,
    ``(phi, log sx, log sy, h, tx, ty)`` affine (``M = R(phi) [[sx, h], [0, sy]]``);
    ``phi`` in radians, positive clockwise on screen (y down).

    >>> p = torch.tensor([[math.pi / 2, 0.0, 0.0]], dtype=torch.float64)
    >>> affine_matrix(p, "rigid", torch.tensor([0.5, 0.5], dtype=torch.float64)).round(decimals=6).tolist()
    [[[0.0, -1.0, 1.0], [1.0, 0.0, 0.0]]]
    """
    phi = params[:, 0]
    c, s = torch.cos(phi), torch.sin(phi)
    R = torch.stack([torch.stack([c, -s], -1), torch.stack([s, c], -1)], -2)  # (B, 2, 2)
    if kind == "rigid":
        M, t = R, params[:, 1:3]
    elif kind == "similarity":
        M, t = R * torch.exp(params[:, 1])[:, None, None], params[:, 2:4]
    elif kind == "affine":
        z = torch.zeros_like(phi)
        U = torch.stack([torch.stack([torch.exp(params[:, 1]), params[:, 3]], -1),
                         torch.stack([z, torch.exp(params[:, 2])], -1)], -2)
        M, t = R @ U, params[:, 4:6]
    else:
        raise ValueError(f"kind: expected one of {AFFINE_KINDS}, got {kind!r}")
    cc = centre.to(params).reshape(1, 2)
    b = cc + t - torch.einsum("bij,j->bi", M, cc[0])
    return torch.cat([M, b.unsqueeze(-1)], -1)


def affine_jacobian(params: torch.Tensor, kind: str, centre: torch.Tensor) -> torch.Tensor:
    """``(6, P)``: the derivative of ``affine_matrix(params[None], kind, centre).reshape(6)`` in the
    ``P`` parameters ``params: (P,)``, in closed form (``dR/dphi = R(phi + pi/2)``; ``b = c + t - M
    c``, so ``db = -dM c`` and ``db/dt = I``): the Gauss-Newton steps of the affine stage take it at
    every step, where autograd's Jacobian took one backward pass per entry (1.2-2.0 ms; the
    bundled ``misaligned`` pair's set-up with its affine stage 154 -> 133 ms, median of 8
    alternated runs; autograd's vectorised Jacobian spends 0.5 s on its first call).

    >>> p = torch.tensor([0.3, 0.1, -0.2, 0.05, 0.01, 0.02], dtype=torch.float64)
    >>> c = torch.tensor([0.5, 0.4], dtype=torch.float64)
    >>> ref = torch.autograd.functional.jacobian(lambda q: affine_matrix(q[None], "affine", c).reshape(-1), p)
    >>> bool(torch.allclose(affine_jacobian(p, "affine", c), ref))
    True
    """
    if kind not in AFFINE_KINDS:
        raise ValueError(f"kind: expected one of {AFFINE_KINDS}, got {kind!r}")
    q = params.reshape(-1)
    P = n_params(kind)
    co, si = torch.cos(q[0]), torch.sin(q[0])
    R = torch.stack([torch.stack([co, -si]), torch.stack([si, co])])
    dR = torch.stack([torch.stack([-si, -co]), torch.stack([co, -si])])       # d R / d phi
    zero, one = torch.zeros_like(q[0]), torch.ones_like(q[0])
    if kind == "rigid":
        dMs = [dR]
    elif kind == "similarity":
        e = torch.exp(q[1])
        dMs = [e * dR, e * R]
    else:
        ex, ey, h = torch.exp(q[1]), torch.exp(q[2]), q[3]
        U = torch.stack([torch.stack([ex, h]), torch.stack([zero, ey])])
        E = lambda a, b_, c_, d: torch.stack([torch.stack([a, b_]), torch.stack([c_, d])])  # noqa: E731
        dMs = [dR @ U, R @ E(ex, zero, zero, zero), R @ E(zero, zero, zero, ey), R @ E(zero, one, zero, zero)]
    cc = centre.to(q).reshape(2)
    J = q.new_zeros(2, 3, P)
    for k, dM in enumerate(dMs):
        J[:, :2, k] = dM
        J[:, 2, k] = -(dM @ cc)
    J[0, 2, P - 2] = J[1, 2, P - 1] = 1.0                                      # the translation
    return J.reshape(6, P)


def centre_of_mass(images: torch.Tensor, domain: Domain, mask: Optional[torch.Tensor] = None) -> torch.Tensor:
    """Intensity centres of mass ``(B, 2)`` (model units) of ``images: (B, C, H, W)``, with
    intensities above each image's 5th percentile as the mass (times ``mask``, if given).

    >>> img = torch.zeros(1, 1, 9, 9); img[0, 0, 2, 6] = 1.0
    >>> centre_of_mass(img, Domain.from_shape(9, 9)).tolist()  # pixel (6, 2) = model (0.75, 0.25)
    [[0.75, 0.25]]
    """
    B, _, H, W = images.shape
    x = images.detach().to(torch.float64).mean(1)  # (B, H, W)
    lo = torch.quantile(x.flatten(1)[:, ::max(1, H * W // 100_000)], 0.05, dim=1)
    m = (x - lo[:, None, None]).clamp_min(0.0)
    if mask is not None:
        m = m * mask.detach().to(m).reshape(-1, H, W)
    tot = m.flatten(1).sum(1).clamp_min(1e-300)
    pts = domain.pixel_grid(dtype=torch.float64, device=m.device).reshape(H, W, 2)
    com = torch.einsum("bhw,hwi->bi", m, pts) / tot[:, None]
    centre = torch.tensor(domain.extent, dtype=torch.float64, device=m.device) / 2
    return torch.where((m.flatten(1).sum(1) > 0)[:, None], com, centre.expand(B, 2))


def fold_affine(basis: Basis, theta: torch.Tensor) -> torch.Tensor:
    """``theta: (B, n + 3, 2)`` with its affine rows written into the coefficients when the basis
    reproduces affine maps (B-splines; the affine rows become the identity), unchanged
    otherwise. The map is the same function (exactly, to rounding).

    >>> from torchppm import BSplineBasis, PlanarMap
    >>> b = BSplineBasis(Domain.from_shape(16, 16), (5, 5))
    >>> th = PlanarMap(b).theta().detach(); th[0, b.n:] = torch.tensor([[0.9, 0.2], [-0.2, 0.9], [0.1, 0.0]])
    >>> th2 = fold_affine(b, th)
    >>> p = b.domain.grid(7)
    >>> f = lambda t: b.values(p) @ t[0, :b.n] + p @ t[0, b.n:b.n + 2] + t[0, b.n + 2]
    >>> bool(torch.allclose(f(th), f(th2), atol=1e-10)), th2[0, b.n:].tolist()
    (True, [[1.0, 0.0], [0.0, 1.0], [0.0, 0.0]])
    """
    if not basis.reproduces_affine:
        return theta
    n = basis.n
    eye = torch.tensor([[1.0, 0.0], [0.0, 1.0], [0.0, 0.0]], dtype=theta.dtype, device=theta.device)
    lin = theta[:, n:] - eye  # (B, 3, 2): the affine part beyond the identity
    if float(lin.abs().max()) == 0.0:
        return theta
    pts = basis.domain.grid(4 * int(math.sqrt(n)) + 8).to(theta)
    V = basis.values(pts).to(theta)  # (N, n)
    X = torch.cat([pts, torch.ones_like(pts[:, :1])], 1)  # (N, 3)
    target = torch.einsum("nk,bki->bni", X, lin)
    sol = torch.linalg.lstsq(V.expand(theta.shape[0], -1, -1), target).solution
    return torch.cat([theta[:, :n] + sol, eye.expand(theta.shape[0], 3, 2)], 1)


def affine_align(objectives: Sequence[Callable[..., torch.Tensor]], bases: Sequence[Basis], domain: Domain,
                 kind: str, batch: int, start: Optional[torch.Tensor] = None, lr_px: float = 0.5,
                 max_iter: int = 100, tol: float = 1e-3, patience: int = 10,
                 com_shift: Optional[torch.Tensor] = None, gauss_newton: Optional[str] = None
                 ) -> Tuple[torch.Tensor, List[dict]]:
    """The affine stage: ``(B, 2, 3)`` model-unit affines ``[M | b]`` (fixed -> moving).

    Args:
        objectives: the level losses, coarse to fine, ``loss(coeffs (m, n, 2), affine (m, 2, 3),
            items[, sub]) -> (m,)`` (:class:`~torchppm.registration.LevelObjective`): ``items``
            a slice or an ``(m,)`` index tensor of the pairs (the start search evaluates every
            start of every pair in one call), ``sub`` the ``(rows, cols)`` of a sub-lattice
            (passed to objectives with a ``spec`` whose lattice exceeds :data:`AFFINE_PIXELS`).
        bases: the basis of each level (the non-rigid part is held at zero).
        domain: the images' domain; kind: one of :data:`AFFINE_KINDS`; batch: ``B``.
        start: optional ``(B, P)`` starting parameters (skips the start search).
        lr_px: Adam's step for the translation in pixels of the finest level (the angle and
            the log-scales take the same step divided by the domain's radius).
        max_iter, tol, patience: per level: at most ``max_iter`` steps; a level ends when the
            summed loss improved by less than ``tol`` times the level's first loss over
            ``patience`` steps (relative to the first loss, not to the current one: an NCC loss
            ``1 - NCC`` tends to 0 at a good alignment, where a relative gain asks for ever
            smaller absolute ones -- the bundled ``misaligned`` pair's coarsest level ran all
            of its 100 steps, now 46).
        com_shift: optional ``(B, 2)`` centre-of-mass shift tried as a starting translation.
        gauss_newton: ``"ncc"`` or ``"ssd"``: the metric of the objectives (one-channel
            :class:`~torchppm.registration.LevelObjective` s), whose levels then take
            Levenberg-Marquardt steps (:mod:`torchppm.registration.gauss_newton`) after the
            start search, each pair on its own; a level ends when a step gains less than ``tol``
            times its first loss (bundled ``misaligned``: 96 Adam steps -> 9 such steps, the same
            EPE after registration); ``None``: Adam.
    Returns:
        the affines and one record per level (``level``, ``iterations``, ``loss``).

    >>> from torchppm.registration import LevelObjective, level_schedule
    >>> from torchppm.metrics import get_metric
    >>> dom = Domain.from_shape(32, 32)
    >>> yy, xx = torch.meshgrid(torch.arange(32.0), torch.arange(32.0), indexing="ij")
    >>> blob = lambda cx: (torch.exp(-((xx - cx) ** 2 + (yy - 16) ** 2) / 30)
    ...                    + torch.exp(-((xx - cx - 6) ** 2 + (yy - 10) ** 2) / 8))[None, None]
    >>> specs = level_schedule(dom, "bspline", 5, 1)
    >>> objs = [LevelObjective(s, blob(14.0), blob(17.0), None, get_metric("ssd"), False, 0.0) for s in specs]
    >>> A, _ = affine_align(objs, [s.basis for s in specs], dom, "rigid", 1, max_iter=60)
    >>> round(float(dom.affine_to_pixel(A)[0, 0, 2]), 1)  # the 3 px shift
    3.0
    """
    P = n_params(kind)
    dev = getattr(objectives[0], "fixed", torch.empty(0)).device
    centre = torch.tensor(domain.extent, dtype=torch.float64, device=dev) / 2
    radius = max(domain.extent) / 2
    step = lr_px / domain.scale
    zeros = [torch.zeros(1, b.n, 2, dtype=torch.float64, device=dev) for b in bases]
    subs = [stride_lattice(getattr(o, "spec", None), AFFINE_PIXELS) for o in objectives]

    def loss_of(level: int, params: torch.Tensor, items: Any) -> torch.Tensor:
        A = affine_matrix(params, kind, centre)
        c = zeros[level].expand(params.shape[0], -1, -1)
        if subs[level] is None:
            return objectives[level](c, A, items)
        return objectives[level](c, A, items, subs[level])

    # per-parameter steps: the translation ``step``, the angle / log-scales / shear ``step / radius``
    unit = torch.full((1, P), step / radius, dtype=torch.float64, device=dev)
    unit[:, P - 2:] = step
    L = len(objectives)

    def run_level(level: int, params: torch.Tensor, iters: int, lr: float = 1.0, items: Any = slice(None)
                  ) -> Tuple[torch.Tensor, torch.Tensor, int]:
        """Adam on one level from ``params (m, P)`` (the maps of the pairs ``items``): the best
        parameters, their losses ``(m,)``."""
        scale = unit * 2 ** (L - 1 - level)  # coarser levels take larger steps
        u = (params.to(dev) / scale).requires_grad_(True)  # Adam steps of about ``lr`` in u
        opt = Adam([u], lr=lr)  # torch.optim.Adam's update without its import cost (torchppm._optim)
        sched = ReduceOnPlateau(opt, factor=0.5, patience=3, threshold=1e-4)
        values: List[float] = []
        m = params.shape[0]
        best, best_v, it = params.to(dev).clone(), torch.full((m,), math.inf, dtype=torch.float64), 0
        for it in range(1, iters + 1):
            opt.zero_grad()
            v = loss_of(level, u * scale, items)
            v.sum().backward()
            vb = v.detach().cpu().to(torch.float64)
            better = vb < best_v
            best = torch.where(better[:, None].to(dev), u.detach() * scale, best)
            best_v = torch.where(better, vb, best_v)
            fv = float(vb.sum())
            values.append(fv)
            opt.step()
            sched.step(fv)
            stalled = len(values) > patience and values[-patience - 1] - min(values[-patience:]) < tol * max(
                abs(values[0]), 1e-12)
            if stalled or opt.param_groups[0]["lr"] < lr / 64:
                break
        return best, best_v, it

    def run_level_gn(level: int, params: torch.Tensor, iters: int) -> Tuple[torch.Tensor, torch.Tensor, int]:
        """Levenberg-Marquardt on one level from ``params (B, P)``, pair by pair."""
        out, losses, most = [], [], 0
        for b in range(params.shape[0]):
            items = slice(b, b + 1)

            def value_grad(x: torch.Tensor) -> Tuple[float, torch.Tensor]:
                leaf = x.detach().clone().requires_grad_(True)
                with torch.enable_grad():
                    v = loss_of(level, leaf, items).sum()
                    v.backward()
                return float(v.detach()), leaf.grad

            x = params[items].to(dev)
            value, grad = value_grad(x)
            first, lam, it = value, LAMBDA0, 0
            for it in range(1, iters + 1):
                dA = affine_jacobian(x[0], kind, centre)
                H = affine_gauss_newton_matrix(objectives[level], gauss_newton, affine_matrix(x, kind, centre), dA,
                                               items, subs[level])
                accepted, lam, _ = lm_step(x, value, grad, H, lam, value_grad)
                if accepted is None:
                    break
                x, new, grad = accepted
                gain, value = value - new, new
                if gain < tol * max(abs(first), 1e-12):
                    break
            out.append(x.detach())
            losses.append(value)
            most = max(most, it)
        return torch.cat(out, 0), torch.tensor(losses, dtype=torch.float64), most

    if start is None:  # a short run at the coarsest level from each start; the best one goes on
        starts = _starts(kind, batch, com_shift)
        S = len(starts)
        # one batched loss of the S x B maps per step (start-major); the step schedule and the
        # stopping test follow their summed loss
        iters, lr, pairs = min(START_ITERS, max_iter), 1.0, torch.arange(batch, device=dev)
        if S > START_KEEP and START_PRUNE_AFTER < iters:
            # every start for a few steps; each pair goes on from its START_KEEP best (kept in
            # their order of the start list, so ties still prefer the smaller rotation)
            p0, v0, _ = run_level(0, torch.cat(starts, 0), START_PRUNE_AFTER, items=pairs.repeat(S))
            order = torch.sort(v0.reshape(S, batch), dim=0, stable=True).indices[:START_KEEP]
            order = order.sort(0).values   # (keep, B)
            p0 = p0.reshape(S, batch, P).to(dev)
            starts = [p0[order[i].to(dev), pairs] for i in range(START_KEEP)]
            S, iters, lr = START_KEEP, iters - START_PRUNE_AFTER, RESTART_STEP
        p1, v1, _ = run_level(0, torch.cat(starts, 0), iters, lr=lr, items=pairs.repeat(S))
        runs = list(zip(p1.reshape(S, batch, P), v1.reshape(S, batch)))
        best, best_v = runs[0]
        for p1, v1 in runs[1:]:
            better = v1 < best_v - 1e-9 * best_v.abs()  # ties keep the earlier (smaller) rotation
            best = torch.where(better[:, None].to(dev), p1, best)
            best_v = torch.minimum(v1, best_v)
        start = best
    params = start.detach().clone().to(torch.float64)
    history: List[dict] = []
    for level in range(L):
        if gauss_newton is not None:
            params, v, it = run_level_gn(level, params, max_iter)
        else:
            params, v, it = run_level(level, params, max_iter, lr=1.0 if level == 0 else REFINE_STEP)
        history.append({"level": level, "iterations": it, "loss": v.tolist()})
    return affine_matrix(params.to(dev), kind, centre), history


def _starts(kind: str, batch: int, com_shift: Optional[torch.Tensor]) -> List[torch.Tensor]:
    """Starting parameters ``(B, P)``: rotations (:data:`_START_ANGLES_DEG`) x {no shift,
    the centre-of-mass shift}; the identity first."""
    P = n_params(kind)
    shifts = [torch.zeros(batch, 2, dtype=torch.float64)]
    if com_shift is not None:
        shifts.append(com_shift.detach().to(torch.float64).cpu())
    out = []
    for deg in _START_ANGLES_DEG:
        for sh in shifts:
            p = torch.zeros(batch, P, dtype=torch.float64)
            p[:, 0] = math.radians(deg)
            p[:, P - 2:] = sh
            out.append(p)
    return out
