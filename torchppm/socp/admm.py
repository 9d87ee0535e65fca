"""A structure-exploiting solver for the projection cone program (ADMM), numpy / scipy on the
CPU, torch on other devices (the data assembly, x-update solves and Anderson acceleration are in
:mod:`torchppm.socp.admm_parts`).

The projection of :class:`torchppm.projection.Projector` is the cone program of eq. (18)
with only a proximity objective,

    min_theta  w sum_k (theta - theta_hat)[:, k]^T M (theta - theta_hat)[:, k]
    s.t.       g_i(theta) = (u_x, u_y, v_x, v_y)(z_i)  in  C_i   (eqs. 23 + 26, or 28),

``M`` the L2 Gram matrix of the features (fixed, SPD on the free rows) and ``C_i`` the
per-point distortion set (:mod:`torchppm.socp.cones`). It is split as
``min f(x) + I_C(y)  s.t.  G x + y0 = y`` (``x``: the free rows of ``theta`` per component,
``(2, nc)``; ``y_i``: the frame coordinates ``(alpha, beta, J_A)`` of ``g_i``, :func:`~torchppm.
socp.cones.to_frame`, so the rows of ``G`` already hold the frames and the z-update is
:func:`~torchppm.socp.cones.project_frame_set` directly) and solved by over-relaxed ADMM
(OSQP / SCS style, scaled duals ``u``; the local-global alternation of Kovalsky et al. 2015):

* **scaling**: point ``i`` gets the penalty ``rho e_i^2`` with ``e_i^-2`` the mean diagonal of
  its block of ``G W^-1 G^T`` (``W = 2 w M`` replaced by its diagonal): a Jacobi equilibration
  of the dual, so one ``rho`` (``trace W / trace(G^T E^2 G)``) suits every point; without it
  points near the border of the domain (weakly determined coefficients) converge slowly;
* **x-update**: ``(W + rho H) x = 2 w M (theta_hat - theta0) + rho G^T E^2 (z - u - y0)`` with
  ``H = G^T E^2 G`` block diagonal in ``u``, ``v`` with equal blocks: one factor of size
  ``nc`` serves both components. It is banded for B-splines (free rows in grid order): LAPACK
  band Cholesky on the CPU (``O(nc b^2)``), a dense batched Cholesky on other devices or for
  dense Gram matrices. Computed once per ``(active set, rho)``;
* **z-update**: the closed-form projection onto each ``C_i`` with the bound tightened by
  ``margin`` (``K (1 - margin)``), so the approximate solution lands inside the true set;
* **Anderson acceleration** (type II, memory ``anderson``) of the fixed-point map
  ``(z, u) -> (z+, u+)``, restarted when the fixed-point residual grows or ``rho`` changes;
* **rho** adapts to the ratio of the relative primal and dual residuals (OSQP rule, factor >= 5;
  at the first residual check and every fourth after it);
* **polish** (OSQP style, :class:`~torchppm.socp.polish.Polish`): the pieces of the point
  sets (cone (23a+c) and half-space (26), or (28a, b)) where the iterate's ``z`` lies on the
  boundary with a dual above 1e-2 of the largest are linearised at ``z`` and the
  equality-constrained problem is solved through its Schur complement (``W^-1`` dense, a few
  dozen pieces); pieces with negative multipliers leave, violated points enter, and the
  linearisation moves to the projection of the answer, with the pieces' curvature weighted by
  the last multipliers (a sequential QP with Newton steps, up to 10 solves; points at the apex
  ``J_A = 0`` held there by equality rows until their multiplier says they leave;
  abandoned when the violation grows tenfold or when more than half of the pieces are still
  wrong at the second solve). Tried on the warm start itself, after the first iteration (only
  for maps without a warm start: on the bundled ``swirl`` at K=2 and the misaligned pair at
  K=1.2 none of the 109 polishes one iteration after a failed warm-start polish succeeded) and
  every ``polish_every`` iterations.

Cost per iteration: two sparse products (``16`` columns per gradient row for cubic
B-splines), one band solve, the projection (a few dozen array operations) and the Anderson
step; on the CPU a numpy operation on a few hundred points costs about a third of a torch one,
hence the numpy backend there (``backend="torch"`` runs the same code with torch tensors).

Stopping: the constraints hold at the points at the true ``K`` to half the acceptance
tolerance, and the relative dual residual is below ``eps_dual`` (and the primal one below
``eps_prim``); or a polish answer has every multiplier ``>= 0``, the constraints at the points
to half the acceptance tolerance, and lies within ``eps_prim`` of the points of its last
linearisation (so it is the optimum of the problem at ``K (1 - margin)`` up to a second-order
linearisation error, inside the true set by the margin). A batch of maps with different active
sets is padded to a common point count (padded points have zero rows; their ``y`` stays the
identity, inside every set) and iterated together with per-map ``rho``, factors, Anderson memory and stopping; a map's
result is its iterate at its own stopping iteration, so a batch gives the same maps as one
by one. Warm starts carry ``x``, ``z``, ``u`` (in gradient coordinates, so new frames are
fine), ``rho`` and ``theta_hat`` of the previous solve, matched point by point through
collocation indices: ``x`` moves by the change of ``theta_hat`` (consecutive projections of a
registration differ by an optimiser step, mostly along the boundary: the moved ``x`` is about
ten times closer to the new answer than ``theta_hat`` is), and ``(z, u)`` become one
projection of ``G x + y0 + u`` (new points: ``u = 0``). Measured on the 180 projections of
the bundled swirl registration at ``K = 2`` (1 thread, recorded and replayed): without the
polish the finest level needed a median of 207 iterations per solve (10-60 on cold problems)
because the constraints at a few points converge slowly to the ``1e-6`` tolerance; with it
the median is 25 (0 on the coarser levels), 27535 iterations in all become 6092 and the CPU
time 10.6 s becomes 4.9 s (``K = 3``: 8630 iterations, 1.6 s, 2 fallbacks become 314, 0.7 s,
none).

A result is ``ok`` only if the constraints hold at the points to the tolerance of the Clarabel
path (``1e-6 max(1, K)``); callers fall back to Clarabel otherwise
(:class:`torchppm.projection.Projector` does, and counts it).
"""
from __future__ import annotations

import logging
import time
import warnings
from dataclasses import dataclass
from typing import Any, List, Optional, Sequence

import numpy as np
import scipy.sparse as sp
import torch

from .._checks import check_bool, check_choice, check_device, check_int, check_number
from .assembly import constraint_violation, similarity_at
from .admm_parts import Anderson, XUpdate, assemble, host, warm_start, x_matrix
from .polish import Polish
from .cones import frame_violation, from_frame, ops, project_frame_set
from .objective import Parametrisation
from .problem import PreparedPoints

__all__ = ["ADMMSettings", "ADMMWarm", "ADMMResult", "ProjectionADMM"]

log = logging.getLogger(__name__)

#: rho adaptation every this many residual checks
_ADAPT_EVERY = 4


@dataclass(frozen=True)
class ADMMSettings:
    """Settings of :class:`ProjectionADMM`.

    Attributes:
        rho: initial penalty of the scaled problem (``None``: ``trace W / trace H``, the two
            terms of the x-update balanced).
        alpha: over-relaxation in ``(0, 2)``.
        eps_prim: primal tolerance on ``|G x + y0 - z|_inf`` (gradient units).
        eps_dual: dual tolerance, relative to the size of the optimality terms.
        max_iter: iterations before giving up; check_every: residual checks (and rho updates)
            every this many iterations.
        adapt_rho: adapt ``rho`` by the residual ratio (OSQP rule, factor >= 5).
        anderson: memory of the Anderson acceleration (``0``: plain ADMM).
        margin: the bound inside the iterations is ``K (1 - margin)`` (``delta (1 + margin)``),
            in ``[0, 0.1]``.
        polish: try the KKT solve on the boundary pieces of the iterate (:class:`~torchppm.socp.
            polish.Polish`) after the first iteration and every ``polish_every`` after it (15:
            with the polish's Newton term, ``benchmarks/solver.py``'s 256-function projections
            at amplitudes 0.03 and 0.04 polish at iteration 15 where 25 waited for the 25th;
            12 generated bound-heavy registrations at K=1.1 and the bundled ``swirl`` at K=2
            no slower, mean EPE 0.0909 -> 0.0881 px and 0.2322 -> 0.2314 px, one thread).

    >>> ADMMSettings().alpha, ADMMSettings(max_iter=50).max_iter
    (1.6, 50)
    """

    rho: Optional[float] = None
    alpha: float = 1.6
    eps_prim: float = 1e-4
    eps_dual: float = 1e-3
    max_iter: int = 2000
    check_every: int = 5
    adapt_rho: bool = True
    anderson: int = 5
    margin: float = 1e-4
    polish: bool = True
    polish_every: int = 15

    def __post_init__(self) -> None:
        if self.rho is not None:
            object.__setattr__(self, "rho", check_number(self.rho, "rho", lo=0.0))
            if self.rho <= 0:
                raise ValueError(f"rho: must be > 0, got {self.rho!r}")
        a = check_number(self.alpha, "alpha", lo=0.0, hi=2.0)
        if not 0.0 < a < 2.0:
            raise ValueError(f"alpha: must be in (0, 2), got {self.alpha!r}")
        object.__setattr__(self, "alpha", a)
        object.__setattr__(self, "eps_prim", check_number(self.eps_prim, "eps_prim", lo=0.0))
        object.__setattr__(self, "eps_dual", check_number(self.eps_dual, "eps_dual", lo=0.0))
        object.__setattr__(self, "max_iter", check_int(self.max_iter, "max_iter", lo=1))
        object.__setattr__(self, "check_every", check_int(self.check_every, "check_every", lo=1))
        object.__setattr__(self, "adapt_rho", check_bool(self.adapt_rho, "adapt_rho"))
        object.__setattr__(self, "anderson", check_int(self.anderson, "anderson", lo=0, hi=50))
        object.__setattr__(self, "margin", check_number(self.margin, "margin", lo=0.0, hi=0.1))
        object.__setattr__(self, "polish", check_bool(self.polish, "polish"))
        object.__setattr__(self, "polish_every", check_int(self.polish_every, "polish_every", lo=1))


@dataclass
class ADMMWarm:
    """Warm-start data of one map: the last solve's iterates.

    Attributes:
        index: ``(m,)`` long identifiers of the constrained points (collocation indices).
        x: ``(nc, 2)`` free rows of ``theta`` per component; z, u: ``(m, 4)`` in gradient
            coordinates ``(u_x, u_y, v_x, v_y)``; rho: penalty; theta_hat: ``(n + 3, 2)`` the
            map that solve projected (the next solve starts from ``x`` moved by the change of
            ``theta_hat``), or ``None``.

    >>> w = ADMMWarm(torch.arange(3), torch.zeros(4, 2), torch.zeros(3, 4), torch.zeros(3, 4), 1.0)
    >>> w.rho
    1.0
    """

    index: torch.Tensor
    x: torch.Tensor
    z: torch.Tensor
    u: torch.Tensor
    rho: float
    theta_hat: Optional[torch.Tensor] = None


@dataclass
class ADMMResult:
    """One map's answer.

    Attributes:
        theta: ``(n + 3, 2)`` float64 (CPU); status: ``'solved'`` or ``'max_iterations'``;
        ok: converged and the constraints hold at the points (``violation <= 1e-6 max(1, K)``);
        iterations (this map's; ``0``: polished from the warm start), seconds (the batch's);
        objective: ``w |theta - theta_hat|_M^2``;
        violation: as :func:`~torchppm.socp.constraint_violation`; warm: the iterates for the
        next solve; factorizations: Cholesky factorisations of the solve (batch-wide);
        polished: the answer is the KKT solve on the iterate's boundary pieces.

    >>> ADMMResult(torch.zeros(3, 2), "solved", True, 10, 0.01, 0.0, 0.0, None, 1).ok
    True
    """

    theta: torch.Tensor
    status: str
    ok: bool
    iterations: int
    seconds: float
    objective: float
    violation: float
    warm: Optional[ADMMWarm]
    factorizations: int
    polished: bool = False


class ProjectionADMM:
    """Batched ADMM for the projection cone program (see the module doc).

    Args:
        param: the :class:`~torchppm.socp.Parametrisation` of the maps.
        gram: ``(n + 3, n + 3)`` the L2 Gram matrix ``M`` (scipy sparse or dense).
        kind, K, delta: the distortion constraints (as in :class:`~torchppm.socp.SOCPSettings`).
        settings: :class:`ADMMSettings`; device: where the iterations run (default CPU).
        backend: ``"numpy"`` (CPU only: scipy sparse products, LAPACK band Cholesky; the
            default on the CPU) or ``"torch"`` (dense batched Cholesky; the default elsewhere).

    >>> from torchppm import BSplineBasis, Domain, Projector
    >>> proj = Projector(BSplineBasis(Domain.from_shape(9, 9), (4, 4)), K=2.0, collocation=6, n_always=36)
    >>> th = proj.identity(); th[5, 0] += 1.0                       # a fold
    >>> pts = proj.colloc.constrained(proj.new_state().active)
    >>> adm = ProjectionADMM(proj.socp.param, proj.gram, "iso", 1.99)
    >>> r = adm.solve([proj._prepared.subset(pts)], [torch.tensor([[1.0, 0.0]]).repeat(36, 1)], [th])[0]
    >>> r.ok, float(proj.distortion(r.theta).max()) <= 2.0
    (True, True)
    """

    name = "admm"

    def __init__(self, param: Parametrisation, gram: Any, kind: str, K: float, delta: float = 0.1,
                 settings: Optional[ADMMSettings] = None, device: Any = None, backend: Optional[str] = None) -> None:
        self.param = param
        self.kind, self.K, self.delta = kind, float(K), float(delta)
        self.settings = S = settings or ADMMSettings()
        self.device = torch.device("cpu") if device is None else check_device(device)
        if backend is None:
            backend = "numpy" if self.device.type == "cpu" else "torch"
        self.backend = check_choice(backend, "backend", ("numpy", "torch"))
        if self.backend == "numpy" and self.device.type != "cpu":
            raise ValueError(f"backend: 'numpy' runs on the CPU only, got device {self.device}")
        self.xp = ops(torch.zeros(0) if self.backend == "torch" else np.zeros(0))
        p = param.p
        self.fc = param.free[: param.nf // 2]                 # free rows of one component
        if not np.array_equal(param.free[param.nf // 2:], self.fc + p):
            raise ValueError("param: the two components must have the same free rows")
        nc = len(self.fc)
        self.gram = sp.csr_matrix(gram, dtype=np.float64)
        self._Mfc = self.gram[self.fc]                         # (nc, p)
        self.th0 = param.theta0.reshape(2, p).T.copy()         # (p, 2)
        W = 2.0 * self._Mfc[:, self.fc].toarray()
        self._lin = XUpdate(W, self.backend, self.device)
        self._trW = float(np.trace(W))
        dW = np.diag(W)
        self._iW = np.where(dW > 0, 1.0 / np.where(dW > 0, dW, 1.0), 0.0)
        self._colmap = np.full(p, -1, np.int64)
        self._colmap[self.fc] = np.arange(nc)
        self._F0: Optional[list] = None                        # factor of W (+ a tiny ridge), on first use
        self._pol: Optional[Polish] = None                     # its host factor for the polish, on first use
        self.K_in = max(1.0, self.K * (1.0 - S.margin))        # the bound inside the iterations
        self.delta_in = self.delta * (1.0 + S.margin)

    # ------------------------------------------------------------------ data
    def _arr(self, a: np.ndarray) -> Any:
        return torch.as_tensor(a, device=self.device) if self.backend == "torch" else a

    def _sparse(self, A: Any) -> Any:
        return A if self.backend == "numpy" else _torch_csr(A.tocsr(), self.device)

    def _data(self, points: Sequence[PreparedPoints], frames: Sequence[Any], theta_hat: Sequence[Any]) -> dict:
        """Padded per-map data (:func:`~torchppm.socp.admm_parts.assemble`) in this solver's backend."""
        D = assemble(points, frames, theta_hat, self)
        D["y0_host"], D["rhs_host"] = D["y0"], D["rhs"]
        D["G"], D["GT"] = self._sparse(D["G"]), self._sparse(D["GT"])
        D["y0"], D["rhs"] = self._arr(D["y0"]), self._arr(D["rhs"])
        return D

    def _x_matrix(self, D: dict) -> None:
        """``D["H"]``, the x-update's ``G^T E^2 G`` blocks (:func:`~torchppm.socp.admm_parts.x_matrix`),
        in this solver's backend (built by :meth:`solve` only when it iterates)."""
        H = x_matrix(D, self._lin)
        D["H"] = self._arr(np.stack(H)) if self._lin.mode == "torch" else H

    def _cold_x(self, rhs: Any) -> Any:
        """The unconstrained minimiser ``W^-1 rhs`` (``W`` plus ``1e-12 trace / nc``), factorised once."""
        B, nc = rhs.shape[0], rhs.shape[2]
        if self._F0 is None:
            ridge = 1e-12 * self._trW / max(nc, 1)
            if self._lin.mode == "band":
                Z = [np.zeros((self._lin.bw + 1, nc))]
                Z[0][0] = ridge
            elif self._lin.mode == "dense":
                Z = [ridge * np.eye(nc)]
            else:
                Z = ridge * torch.eye(nc, dtype=torch.float64, device=self.device)[None]
            self._F0 = self._lin.factor(Z, np.ones(1), [0])
        return self._lin.solve(self._F0 * B, rhs)

    def _mv(self, A: Any, v: Any) -> Any:
        """Sparse ``A`` times ``v`` (flattened; a matrix of columns if ``v`` is 2D ``(N, c)``)."""
        if self.backend == "numpy":
            return A @ (v.reshape(-1) if v.ndim != 2 else v)
        return torch.mv(A, v.reshape(-1)) if v.ndim != 2 else torch.mm(A, v)

    _host = staticmethod(host)

    # ------------------------------------------------------------------ solve
    def solve(self, points: Sequence[PreparedPoints], frames: Sequence[Any], theta_hat: Sequence[Any],
              warm: Optional[Sequence[Optional[ADMMWarm]]] = None,
              index: Optional[Sequence[Any]] = None, max_iter: Optional[int] = None,
              polish: Optional[bool] = None) -> List[ADMMResult]:
        """Project ``B`` maps at once.

        Args:
            points: ``B`` :class:`PreparedPoints` (the constrained points of each map, ``m_b``).
            frames: ``B`` ``(m_b, 2)`` unit frames; theta_hat: ``B`` ``(n + 3, 2)`` maps to project.
            warm: per map an :class:`ADMMWarm` of a previous solve (or ``None``).
            index: per map ``(m_b,)`` identifiers of the points (collocation indices) to match
                the warm rows; default ``0..m_b-1``.
            max_iter: this solve's iteration cap (default the settings').
            polish: this solve's polish (default the settings' ``polish``).
        Returns:
            one :class:`ADMMResult` per map.
        """
        t0 = time.perf_counter()
        S, xp = self.settings, self.xp
        n_iter = S.max_iter if max_iter is None else check_int(max_iter, "max_iter", lo=1)
        B = len(points)
        D = self._data(points, frames, theta_hat)
        nc, m = len(self.fc), D["m"]
        index = [torch.arange(len(pp)) if index is None or index[b] is None else torch.as_tensor(index[b]).long().cpu()
                 for b, pp in enumerate(points)]
        G, GT, y0, rhs = D["G"], D["GT"], D["y0"], D["rhs"]
        rho = np.where(D["trH"] > 0, self._trW / np.where(D["trH"] > 0, D["trH"], 1.0), 1.0)
        if S.rho is not None:
            rho[:] = S.rho
        x = self._cold_x(rhs) if nc else rhs * 0.0
        polishing, xu = (S.polish if polish is None else bool(polish)) and nc > 0, []
        if polishing:
            self._pol = Polish(self._lin) if self._pol is None else self._pol
            xu = [self._pol.unconstrained(D["rhs_host"][b]) for b in range(B)]
        polished = np.zeros(B, bool)
        x, z, u, warmed = warm_start(self, D, x, rho, warm, index)
        res = dict(x=x * 1.0, z=z * 1.0, u=u * 1.0, it=np.zeros(B, np.int64))
        done = np.zeros(B, bool)
        tried = np.zeros(B, bool)   # maps whose warm start was polished: not again after one iteration
        if polishing and warmed.any():   # the warm start's own pieces first
            self._pol.apply(self, warmed, D, xu, z, u, rho, points, res, done, polished, 0)
            tried = warmed.copy()
            if done.all():   # no iteration: neither H nor a factor was needed
                return self._results(res, done, rho, time.perf_counter() - t0, 0, points, index, D, polished)
        self._x_matrix(D)
        F = self._lin.factor(D["H"], rho, range(B))
        nfact = 1
        if F is None:
            log.info("ProjectionADMM: the x-update matrix is not positive definite")
            return self._results(res, done, rho, time.perf_counter() - t0, nfact, points, index, D, polished)
        a, tol = S.alpha, 1e-6 * max(1.0, self.K)
        w = xp.cat([z, u], 1).reshape(B, -1)
        AA = Anderson(w, S.anderson) if S.anderson else None
        rho_a = self._arr(rho)
        it, zn, un, x_it = 0, z, u, x
        for it in range(1, n_iter + 1):
            z, u = w[:, :4 * m].reshape(B, m, 4), w[:, 4 * m:].reshape(B, m, 4)
            r = rhs + rho_a[:, None, None] * self._mv(GT, z - u - y0).reshape(B, 2, nc)
            x_it = self._lin.solve(F, r)
            y = self._mv(G, x_it).reshape(B, m, 4) + y0
            v = z + a * (y - z) + u                            # a y + (1 - a) z + u (over-relaxed)
            zn = project_frame_set(v, self.kind, self.K_in, self.delta_in)
            un = v - zn
            Tw = xp.cat([zn, un], 1).reshape(B, -1)
            w_next = Tw if AA is None else AA.step(w, Tw)
            if polishing and ((it == 1 and (~done & ~tried).any()) or it % S.polish_every == 0):
                self._pol.apply(self, ~done & ~tried if it == 1 else ~done, D, xu, zn, un, rho, points, res,
                                done, polished, it)
                if done.all():
                    break
            if it % S.check_every == 0 or it == 1 or it == n_iter:
                # cheap tests first; the dual residual (two more products) only when it can decide
                rp = xp.amax(xp.abs(y - zn), (1, 2))
                cand = self._host((self._violation(y) <= 0.5 * tol) & (rp <= S.eps_prim)) & ~done
                adapt = (S.adapt_rho and it < n_iter and it % S.check_every == 0
                         and (it // S.check_every) % _ADAPT_EVERY == 1)
                if cand.any() or adapt:
                    dual = self._mv(GT, xp.stack([(zn - z).reshape(-1), un.reshape(-1)], 1)).reshape(B, 2 * nc, 2)
                    rd = xp.amax(xp.abs(dual[..., 0]), 1)
                    lam = xp.clip(xp.amax(xp.abs(dual[..., 1]), 1), 1e-300)
                    new = cand & self._host(rd <= S.eps_dual * lam)
                    if log.isEnabledFor(logging.DEBUG):
                        log.debug("it %d rho %s rp %s rd/lam %s", it, rho, self._host(rp), self._host(rd / lam))
                    if new.any():
                        nb = self._arr(new)[:, None, None]
                        res["x"], res["z"], res["u"] = (xp.where(nb, x_it, res["x"]), xp.where(nb, zn, res["z"]),
                                                        xp.where(nb, un, res["u"]))
                        res["it"][new] = it
                        done |= new
                    if done.all():
                        break
                    if adapt:   # OSQP rule: rho by the ratio of the relative residuals, factor >= 5
                        ys = xp.clip(xp.maximum(xp.amax(xp.abs(y), (1, 2)), xp.amax(xp.abs(zn), (1, 2))), 1e-300)
                        ratio = self._host(xp.sqrt(xp.clip(rp / ys, 1e-300) / xp.clip(rd / lam, 1e-300)))
                        change = ((ratio > 5.0) | (ratio < 0.2)) & ~done & np.isfinite(ratio)
                        new_rho = np.where(change, rho * np.clip(ratio, 1e-3, 1e3), rho)
                        F_new = self._lin.factor(D["H"], new_rho, np.nonzero(change)[0], F) if change.any() else None
                        if F_new is not None:
                            wv = w_next.reshape(B, 2, m, 4)   # scaled duals u = lambda / rho
                            w_next = xp.cat([wv[:, :1], wv[:, 1:] * self._arr(rho / new_rho)[:, None, None, None]],
                                            1).reshape(B, -1)
                            rho, F, rho_a = new_rho, F_new, self._arr(new_rho)
                            nfact += 1
                            if AA is not None:
                                AA.reset(self._arr(change))
            w = w_next
        left = ~done
        if left.any():
            lb = self._arr(left)[:, None, None]
            res["x"], res["z"] = xp.where(lb, x_it, res["x"]), xp.where(lb, zn, res["z"])
            res["u"] = xp.where(lb, un, res["u"])
            res["it"][left] = it
        return self._results(res, done, rho, time.perf_counter() - t0, nfact, points, index, D, polished)

    def _violation(self, y: Any) -> Any:
        """Largest violation per map of the true constraints at frame coordinates ``y: (B, m, 4)``."""
        return self.xp.clip(self.xp.amax(frame_violation(y, self.kind, self.K, self.delta), 1), 0.0)

    def _results(self, res: dict, done: np.ndarray, rho: np.ndarray, secs: float, nfact: int,
                 points: Sequence[PreparedPoints], index: Sequence[torch.Tensor], D: dict,
                 polished: Optional[np.ndarray] = None) -> List[ADMMResult]:
        out = []
        p, free = self.param.p, self.param.free
        tol = 1e-6 * max(1.0, self.K)
        X, Z, U = self._host(res["x"]), self._host(res["z"]), self._host(res["u"])
        for b, pp in enumerate(points):
            flat = self.param.theta0.copy()
            flat[free] = X[b].reshape(-1)
            theta = flat.reshape(2, p).T.copy()
            mb = len(pp)
            viol = 0.0
            db = D["d"][b, :mb]
            if mb:
                JS, JA = similarity_at(pp.Dx, pp.Dy, theta)   # eq. (19)
                viol = constraint_violation(self.kind, self.K, self.delta, JS, JA, db)
            dlt = theta - D["th"][b]
            obj = float(np.einsum("ik,ik->", dlt, self.gram @ dlt))
            conv = bool(done[b])
            warm = ADMMWarm(index[b].clone(), torch.from_numpy(X[b].T.copy()).to(self.device),
                            torch.from_numpy(from_frame(Z[b, :mb], db)).to(self.device),
                            torch.from_numpy(from_frame(U[b, :mb], db)).to(self.device), float(rho[b]),
                            torch.from_numpy(D["th"][b].copy()))
            out.append(ADMMResult(torch.from_numpy(theta), "solved" if conv else "max_iterations", conv and viol <= tol,
                                  int(res["it"][b]), secs, obj, viol, warm, nfact,
                                  bool(polished is not None and polished[b])))
        return out


def _torch_csr(A: sp.csr_matrix, device: torch.device) -> torch.Tensor:
    """A scipy CSR matrix as a torch sparse CSR tensor on ``device``."""
    with warnings.catch_warnings():   # "sparse CSR support is in beta": mv / mm are all we use
        warnings.simplefilter("ignore", UserWarning)
        return torch.sparse_csr_tensor(torch.from_numpy(A.indptr.astype(np.int64)),
                                       torch.from_numpy(A.indices.astype(np.int64)), torch.from_numpy(A.data),
                                       size=A.shape, device=device, check_invariants=False)
