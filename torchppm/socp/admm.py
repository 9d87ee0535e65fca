"""A structure-exploiting torch solver for the projection cone program (ADMM).

The projection of :class:`torchppm.projection.Projector` is the cone program of eq. (18)
with only a proximity objective,

    min_theta  w sum_k (theta - theta_hat)[:, k]^T M (theta - theta_hat)[:, k]
    s.t.       g_i(theta) = (u_x, u_y, v_x, v_y)(z_i)  in  C_i   (eqs. 23 + 26, or 28),

``M`` the L2 Gram matrix of the features (fixed, SPD on the free rows) and ``C_i`` the
per-point distortion set (:mod:`torchppm.socp.cones`). It is split as
``min f(x) + I_C(z)  s.t.  G x + g0 = z`` (``x`` the free entries of ``theta``, ``G`` the
sparse gradient rows, 16 per row for cubic B-splines) and solved by over-relaxed ADMM
(OSQP / SCS style, scaled duals ``u``; the local-global alternation of Kovalsky et al. 2015):

* x-update: ``(2 w M + rho G^T G) x = 2 w M (theta_hat - theta0) + rho G^T (z - u - g0)``.
  ``G^T G`` is block diagonal in the two components ``u``, ``v`` with equal blocks, so one
  Cholesky factor of size ``n`` (free rows per component) serves both; it is computed once
  per ``(active set, rho)`` and reused by every iteration;
* z-update: the closed-form projection onto each ``C_i`` (vectorised over points and maps);
* rho adapts to the ratio of primal and dual residuals (a refactorisation, rarely).

A batch of maps with different active sets is padded to a common point count (padded rows
have zero coefficients and the identity as their "projection"), factorised as one batched
Cholesky and iterated together. Warm starts carry ``x``, ``z``, ``u`` and ``rho`` of the
previous solve, matched point by point through collocation indices.

Everything runs on the device of the factorisation (``device`` argument, CUDA unchanged); the
sparse rows come from the scipy design of :class:`~torchppm.socp.PreparedPoints`.
A result is ``ok`` only if the constraints hold at the points to the tolerance of the Clarabel
path (``1e-6 max(1, K)``); callers fall back to Clarabel otherwise
(:class:`torchppm.projection.Projector` does, and counts it).
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import Any, List, Optional, Sequence

import numpy as np
import scipy.sparse as sp
import torch

from .._checks import check_bool, check_int, check_number
from .assembly import constraint_violation, lifted_parts
from .cones import project_distortion_set
from .objective import Parametrisation
from .problem import PreparedPoints

__all__ = ["ADMMSettings", "ADMMWarm", "ADMMResult", "ProjectionADMM"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ADMMSettings:
    """Settings of :class:`ProjectionADMM`.

    Attributes:
        rho: initial penalty (``None``: ``trace(2 M) / trace(G^T G)``, the two terms balanced).
        alpha: over-relaxation in ``(0, 2)``.
        eps_prim: primal tolerance on ``|G x + g0 - z|_inf`` (gradient units, times ``max(1, |g|_inf)``).
        eps_dual: dual tolerance relative to the size of the optimality terms.
        max_iter: iterations before giving up; check_every: residual checks (and rho updates)
            every this many iterations.
        adapt_rho: adapt ``rho`` by the residual ratio (OSQP rule, factor >= 5).

    >>> ADMMSettings().alpha, ADMMSettings(max_iter=50).max_iter
    (1.6, 50)
    """

    rho: Optional[float] = None
    alpha: float = 1.6
    eps_prim: float = 1e-8
    eps_dual: float = 1e-6
    max_iter: int = 4000
    check_every: int = 10
    adapt_rho: bool = True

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


@dataclass
class ADMMWarm:
    """Warm-start data of one map: the last solve's iterates.

    Attributes:
        index: ``(m,)`` long identifiers of the constrained points (collocation indices).
        x: ``(nc, 2)`` free rows of ``theta`` per component; z, u: ``(m, 4)``; rho: penalty.

    >>> w = ADMMWarm(torch.arange(3), torch.zeros(4, 2), torch.zeros(3, 4), torch.zeros(3, 4), 1.0)
    >>> w.rho
    1.0
    """

    index: torch.Tensor
    x: torch.Tensor
    z: torch.Tensor
    u: torch.Tensor
    rho: float


@dataclass
class ADMMResult:
    """One map's answer.

    Attributes:
        theta: ``(n + 3, 2)`` float64 (CPU); status: ``'solved'`` or ``'max_iterations'``;
        ok: converged and the constraints hold at the points (``violation <= 1e-6 max(1, K)``);
        iterations, seconds; objective: ``w |theta - theta_hat|_M^2``; violation: as
        :func:`~torchppm.socp.constraint_violation`; warm: the iterates for the next solve;
        factorizations: Cholesky factorisations of the solve (batch-wide).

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


def _match(old: torch.Tensor, new: torch.Tensor):
    """Rows of ``new`` whose identifier is in ``old`` and where (the last one if repeated): ``(sel, frm)`` long
    tensors with ``new[sel] == old[frm]``, ``sel`` increasing."""
    o, n = old.cpu().numpy().astype(np.int64), new.cpu().numpy().astype(np.int64)
    if o.size == 0 or n.size == 0:
        e = torch.zeros(0, dtype=torch.long)
        return e, e
    order = np.argsort(o, kind="stable")
    loc = np.maximum(np.searchsorted(o[order], n, side="right") - 1, 0)   # the last equal id
    hit = o[order][loc] == n
    return torch.from_numpy(np.nonzero(hit)[0]), torch.from_numpy(order[loc[hit]])


def _ell2(Dx: sp.csr_matrix, Dy: sp.csr_matrix, k: int):
    """Two CSR ``(m, nc)`` matrices -> their common padded pattern ``(m, k)`` (column indices)
    and the values of each on it (padding: column 0, value 0)."""
    U = (abs(Dx) + abs(Dy)).tocsr()
    U.sort_indices()
    m = U.shape[0]
    nnz = np.diff(U.indptr)
    idx = np.zeros((m, k), np.int64)
    vx, vy = np.zeros((m, k)), np.zeros((m, k))
    if U.nnz:
        rows = np.repeat(np.arange(m), nnz)
        pos = np.arange(U.nnz) - np.repeat(U.indptr[:-1], nnz)
        idx[rows, pos] = U.indices
        vx[rows, pos] = np.asarray(Dx[rows, U.indices]).ravel()
        vy[rows, pos] = np.asarray(Dy[rows, U.indices]).ravel()
    return idx, vx, vy


class ProjectionADMM:
    """Batched ADMM for the projection cone program (see the module doc).

    Args:
        param: the :class:`~torchppm.socp.Parametrisation` of the maps.
        gram: ``(n + 3, n + 3)`` the L2 Gram matrix ``M`` (scipy sparse or dense).
        kind, K, delta: the distortion constraints (as in :class:`~torchppm.socp.SOCPSettings`).
        settings: :class:`ADMMSettings`; device: where the iterations run (default CPU).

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
                 settings: Optional[ADMMSettings] = None, device: Any = None) -> None:
        self.param = param
        self.kind, self.K, self.delta = kind, float(K), float(delta)
        self.settings = settings or ADMMSettings()
        self.device = torch.device("cpu") if device is None else torch.device(device)
        p = param.p
        self.fc = param.free[: param.nf // 2]                 # free rows of one component
        if not np.array_equal(param.free[param.nf // 2:], self.fc + p):
            raise ValueError("param: the two components must have the same free rows")
        self.gram = sp.csr_matrix(gram, dtype=np.float64)
        self._Mfc = self.gram[self.fc]                         # (nc, p)
        self.th0 = param.theta0.reshape(2, p).T.copy()         # (p, 2)
        self.W = torch.as_tensor(2.0 * self._Mfc[:, self.fc].toarray(), device=self.device)
        self._trW = float(torch.diagonal(self.W).sum())
        self._L0: Optional[torch.Tensor] = None   # Cholesky factor of W (+ a tiny ridge), on first use

    def _cold_factor(self) -> torch.Tensor:
        """Cholesky factor of ``2 w M`` (plus ``1e-12 trace / nc``): the unconstrained x of a cold
        start. ``W`` is fixed, so it is factorised once per solver, not per solve."""
        if self._L0 is None:
            nc = self.W.shape[0]
            eye = torch.eye(nc, dtype=torch.float64, device=self.device)
            self._L0 = torch.linalg.cholesky(self.W + 1e-12 * self._trW / nc * eye)
        return self._L0

    # ------------------------------------------------------------------ data
    def _data(self, points: Sequence[PreparedPoints], frames: Sequence[Any], theta_hat: Sequence[Any]):
        B = len(points)
        m = max([len(pp) for pp in points] + [1])
        dev, fc = self.device, self.fc
        rows = [(sp.csr_matrix(pp.Dx)[:, fc].tocsr(), sp.csr_matrix(pp.Dy)[:, fc].tocsr()) for pp in points]
        k = max([int(np.diff((abs(Dx) + abs(Dy)).tocsr().indptr).max()) if Dx.shape[0] else 1
                 for Dx, Dy in rows] + [1])
        idx = np.zeros((B, m, k), np.int64)
        vx, vy = np.zeros((B, m, k)), np.zeros((B, m, k))
        g0, fr = np.zeros((B, m, 4)), np.zeros((B, m, 2))
        fr[..., 0] = 1.0
        mask = np.zeros((B, m), bool)
        H = np.zeros((B, len(fc), len(fc)))
        rhs = np.zeros((B, len(fc), 2))
        for b, ((Dx, Dy), pp) in enumerate(zip(rows, points)):
            mb = len(pp)
            if mb:
                ix, vxx, vyy = _ell2(Dx, Dy, k)
            else:
                ix, vxx, vyy = idx[b, :0], vx[b, :0], vy[b, :0]
            idx[b, :mb], vx[b, :mb], vy[b, :mb] = ix, vxx, vyy
            ppx, ppy = sp.csr_matrix(pp.Dx), sp.csr_matrix(pp.Dy)
            g0[b, :mb] = np.stack([ppx @ self.th0[:, 0], ppy @ self.th0[:, 0],
                                   ppx @ self.th0[:, 1], ppy @ self.th0[:, 1]], 1)
            if mb:
                fr[b, :mb] = np.asarray(frames[b], dtype=np.float64).reshape(mb, 2)
            mask[b, :mb] = True
            H[b] = (Dx.T @ Dx + Dy.T @ Dy).toarray()
            th = np.asarray(theta_hat[b].detach().cpu() if isinstance(theta_hat[b], torch.Tensor) else theta_hat[b],
                            dtype=np.float64)
            rhs[b] = 2.0 * (self._Mfc @ (th - self.th0))
        t = lambda a: torch.as_tensor(a, device=dev)  # noqa: E731
        return dict(idx=t(idx), vx=t(vx), vy=t(vy), g0=t(g0), frames=t(fr), mask=t(mask), H=t(H), rhs=t(rhs),
                    m=m, k=k)

    # ------------------------------------------------------------------ operators
    @staticmethod
    def _G(x: torch.Tensor, D: dict) -> torch.Tensor:
        """``x: (B, nc, 2)`` -> ``g = G x + g0: (B, m, 4)``."""
        B = x.shape[0]
        xs = x[torch.arange(B, device=x.device)[:, None, None], D["idx"]]  # (B, m, k, 2)
        gx = (D["vx"][..., None] * xs).sum(2)
        gy = (D["vy"][..., None] * xs).sum(2)
        return torch.stack([gx[..., 0], gy[..., 0], gx[..., 1], gy[..., 1]], -1) + D["g0"]

    @staticmethod
    def _GT(w: torch.Tensor, D: dict, nc: int) -> torch.Tensor:
        """``w: (B, m, 4)`` -> ``G^T w: (B, nc, 2)``."""
        B, m, k = D["idx"].shape
        c = D["vx"][..., None] * w[:, :, None, 0::2] + D["vy"][..., None] * w[:, :, None, 1::2]  # (B, m, k, 2)
        out = torch.zeros(B, nc, 2, dtype=w.dtype, device=w.device)
        return out.scatter_add_(1, D["idx"].reshape(B, m * k, 1).expand(-1, -1, 2), c.reshape(B, m * k, 2))

    def _factor(self, H: torch.Tensor, rho: torch.Tensor) -> Optional[torch.Tensor]:
        """Cholesky factors of ``2 w M + rho_b H_b`` (``None`` if one is not positive definite)."""
        L, info = torch.linalg.cholesky_ex(self.W + rho[:, None, None] * H)
        return None if bool((info != 0).any()) else L

    @staticmethod
    def _solve(L: torch.Tensor, r: torch.Tensor) -> torch.Tensor:
        y = torch.linalg.solve_triangular(L, r, upper=False)
        return torch.linalg.solve_triangular(L.mT, y, upper=True)

    # ------------------------------------------------------------------ solve
    def solve(self, points: Sequence[PreparedPoints], frames: Sequence[Any], theta_hat: Sequence[Any],
              warm: Optional[Sequence[Optional[ADMMWarm]]] = None,
              index: Optional[Sequence[Any]] = None) -> List[ADMMResult]:
        """Project ``B`` maps at once.

        Args:
            points: ``B`` :class:`PreparedPoints` (the constrained points of each map, ``m_b``).
            frames: ``B`` ``(m_b, 2)`` unit frames; theta_hat: ``B`` ``(n + 3, 2)`` maps to project.
            warm: per map an :class:`ADMMWarm` of a previous solve (or ``None``).
            index: per map ``(m_b,)`` identifiers of the points (collocation indices) to match
                the warm rows; default ``0..m_b-1``.
        Returns:
            one :class:`ADMMResult` per map.
        """
        t0 = time.perf_counter()
        S = self.settings
        B = len(points)
        D = self._data(points, frames, theta_hat)
        nc, dev = len(self.fc), self.device
        m = D["m"]
        index = [torch.arange(len(pp)) if index is None or index[b] is None else torch.as_tensor(index[b]).long().cpu()
                 for b, pp in enumerate(points)]
        H, rhs0, mask = D["H"], D["rhs"], D["mask"]
        trW = self._trW
        rho = torch.empty(B, dtype=torch.float64, device=dev)
        x = torch.zeros(B, nc, 2, dtype=torch.float64, device=dev)
        z = torch.zeros(B, m, 4, dtype=torch.float64, device=dev)
        u = torch.zeros_like(z)
        have = torch.zeros(B, m, dtype=torch.bool)
        for b in range(B):
            trH = float(torch.diagonal(H[b]).sum())
            rho[b] = S.rho if S.rho is not None else (trW / trH if trH > 0 else 1.0)
            w = None if warm is None else warm[b]
            if w is not None and w.x.shape == (nc, 2):
                x[b] = w.x.to(dev)
                rho[b] = w.rho
                sel, frm = _match(w.index, index[b])
                if sel.numel():
                    z[b, sel.to(dev)] = w.z[frm].to(dev)
                    u[b, sel.to(dev)] = w.u[frm].to(dev)
                    have[b, sel] = True
            elif w is None:
                x[b] = self._solve(self._cold_factor(), rhs0[b]) if nc else x[b]
        # rows without a warm value start at the projection of the current gradients
        g = self._G(x, D)
        zp = torch.where(mask[..., None], project_distortion_set(g, D["frames"], self.kind, self.K, self.delta), g)
        z = torch.where(have.to(dev)[..., None], z, zp)
        L = self._factor(H, rho)
        nfact, it, done = 1, 0, torch.zeros(B, dtype=torch.bool, device=dev)
        if L is None:
            log.info("ProjectionADMM: the x-update matrix is not positive definite")
            return self._results(x, z, u, rho, done, 0, time.perf_counter() - t0, nfact, points, frames,
                                 theta_hat, index)
        a = S.alpha
        mk = mask[..., None]
        for it in range(1, S.max_iter + 1):
            r = rhs0 + rho[:, None, None] * self._GT(torch.where(mk, z - u - D["g0"], torch.zeros_like(z)), D, nc)
            x = self._solve(L, r)
            g = self._G(x, D)
            gh = a * g + (1.0 - a) * z
            z_old = z
            v = gh + u
            z = torch.where(mk, project_distortion_set(v, D["frames"], self.kind, self.K, self.delta), v)
            u = v - z
            if it % S.check_every and it != S.max_iter:
                continue
            rp = torch.where(mk, g - z, torch.zeros_like(z)).abs().amax(dim=(1, 2))
            gs = torch.where(mk, g, torch.zeros_like(g)).abs().amax(dim=(1, 2))
            rd = (rho[:, None, None] * self._GT(z - z_old, D, nc)).abs().amax(dim=(1, 2))
            yd = (rho[:, None, None] * self._GT(u, D, nc)).abs().amax(dim=(1, 2))
            od = (torch.einsum("ij,bjk->bik", self.W, x) - rhs0).abs().amax(dim=(1, 2))
            sd = torch.maximum(yd, od).clamp_min(1e-300)
            ep = S.eps_prim * gs.clamp_min(1.0)
            done = (rp <= ep) & (rd <= S.eps_dual * sd)
            if bool(done.all()):
                break
            if S.adapt_rho and it < S.max_iter:
                ratio = torch.sqrt((rp / gs.clamp_min(1e-300)).clamp_min(1e-300) / (rd / sd).clamp_min(1e-300))
                change = ((ratio > 5.0) | (ratio < 0.2)) & ~done
                if bool(change.any()):
                    new = torch.where(change, rho * ratio.clamp(1e-3, 1e3), rho)
                    L_new = self._factor(H, new)
                    if L_new is not None and bool(torch.isfinite(new).all()):
                        u = u * (rho / new)[:, None, None]
                        rho, L = new, L_new
                        nfact += 1
        secs = time.perf_counter() - t0
        return self._results(x, z, u, rho, done, it, secs, nfact, points, frames, theta_hat, index)

    def _results(self, x, z, u, rho, done, it, secs, nfact, points, frames, theta_hat, index) -> List[ADMMResult]:
        out = []
        p, free = self.param.p, self.param.free
        tol = 1e-6 * max(1.0, self.K)
        xc = x.detach().cpu()
        for b, pp in enumerate(points):
            flat = self.param.theta0.copy()
            flat[free] = xc[b].T.reshape(-1).numpy()
            theta = flat.reshape(2, p).T.copy()
            mb = len(pp)
            viol = 0.0
            if mb:
                Dx, Dy = sp.csr_matrix(pp.Dx), sp.csr_matrix(pp.Dy)
                gx, gy = Dx @ theta, Dy @ theta          # (m, 2): (u_x, v_x), (u_y, v_y)
                JS, JA = lifted_parts(np.stack([gx[:, 0], gy[:, 0], gx[:, 1], gy[:, 1]], 1))   # eq. (19)
                d = np.asarray(frames[b], dtype=np.float64).reshape(mb, 2)
                viol = constraint_violation(self.kind, self.K, self.delta, JS, JA, d)
            th_hat = np.asarray(theta_hat[b].detach().cpu() if isinstance(theta_hat[b], torch.Tensor)
                                else theta_hat[b], dtype=np.float64)
            dlt = theta - th_hat
            obj = float(np.einsum("ik,ik->", dlt, self.gram @ dlt))
            conv = bool(done[b])
            ok = conv and viol <= tol
            warm = ADMMWarm(index[b].clone(), x[b].detach().clone(), z[b, :mb].detach().clone(),
                            u[b, :mb].detach().clone(), float(rho[b]))
            out.append(ADMMResult(torch.from_numpy(theta), "solved" if conv else "max_iterations", ok, it, secs,
                                  obj, viol, warm, nfact))
        return out
