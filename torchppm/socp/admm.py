"""A structure-exploiting torch solver for the projection cone program (ADMM).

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
* **rho** adapts to the ratio of the relative primal and dual residuals (OSQP rule, factor >= 5).

Stopping: the constraints hold at the points at the true ``K`` to half the acceptance
tolerance, and the relative dual residual is below ``eps_dual`` (and the primal one below
``eps_prim``). A batch of maps with different active sets is padded to a common point count
(padded points have zero rows; their ``y`` stays the identity, inside every set) and
iterated together with per-map ``rho``, factors, Anderson memory and stopping; a map's
result is its iterate at its own stopping iteration, so a batch gives the same maps as one
by one. Warm starts carry ``x``, ``z``, ``u`` (in gradient coordinates, so new frames are
fine) and ``rho`` of the previous solve, matched point by point through collocation indices.

A result is ``ok`` only if the constraints hold at the points to the tolerance of the Clarabel
path (``1e-6 max(1, K)``); callers fall back to Clarabel otherwise
(:class:`torchppm.projection.Projector` does, and counts it).
"""
from __future__ import annotations

import logging
import math
import time
import warnings
from dataclasses import dataclass
from typing import Any, List, Optional, Sequence

import numpy as np
import scipy.sparse as sp
import torch
from scipy.linalg import lapack

from .._checks import check_bool, check_choice, check_int, check_number
from .assembly import constraint_violation, lifted_parts
from .cones import from_frame, ops, project_frame_set, to_frame
from .objective import Parametrisation
from .problem import PreparedPoints

__all__ = ["ADMMSettings", "ADMMWarm", "ADMMResult", "ProjectionADMM"]

log = logging.getLogger(__name__)

#: band Cholesky (CPU) when the bandwidth is below this fraction of the size
_BAND_FRACTION = 0.25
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


@dataclass
class ADMMWarm:
    """Warm-start data of one map: the last solve's iterates.

    Attributes:
        index: ``(m,)`` long identifiers of the constrained points (collocation indices).
        x: ``(nc, 2)`` free rows of ``theta`` per component; z, u: ``(m, 4)`` in gradient
            coordinates ``(u_x, u_y, v_x, v_y)``; rho: penalty.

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
        iterations (this map's), seconds (the batch's); objective: ``w |theta - theta_hat|_M^2``;
        violation: as :func:`~torchppm.socp.constraint_violation`; warm: the iterates for the
        next solve; factorizations: Cholesky factorisations of the solve (batch-wide).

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


def _ell(Dx: sp.csr_matrix, Dy: sp.csr_matrix, colmap: np.ndarray):
    """The free columns (``colmap``: column -> free index or -1) of two CSR ``(m, p)`` matrices
    as one padded pattern with increasing columns per row: ``idx (m, k)`` and the values of
    each on it (padding: the row's last column, value 0)."""
    m = Dx.shape[0]
    parts = []
    for D in (Dx, Dy):
        D.sort_indices()
        cols = colmap[D.indices]
        keep = cols >= 0
        cnt = np.add.reduceat(keep, D.indptr[:-1]) if D.nnz else np.zeros(m, np.int64)
        cnt = np.where(np.diff(D.indptr) > 0, cnt, 0)
        parts.append((cols[keep], D.data[keep], cnt))
    (cx, vx, nx), (cy, vy, ny) = parts
    if np.array_equal(nx, ny) and np.array_equal(cx, cy) and m and (nx == nx[0]).all() and nx[0] > 0:
        k = int(nx[0])                                       # the common case: one pattern, as many per row
        return cx.reshape(m, k), vx.reshape(m, k), vy.reshape(m, k)
    U = sp.csr_matrix((np.ones(cx.size + cy.size), (np.concatenate([np.repeat(np.arange(m), nx), np.repeat(np.arange(m), ny)]),
                                                      np.concatenate([cx, cy]))), shape=(m, int(colmap.max()) + 1))
    U.sum_duplicates()
    cnt = np.diff(U.indptr)
    k = max(int(cnt.max()) if m else 1, 1)
    rows = np.repeat(np.arange(m), cnt)
    pos = np.arange(U.nnz) - np.repeat(U.indptr[:-1], cnt)
    last = np.zeros(m, np.int64)
    last[cnt > 0] = U.indices[U.indptr[1:][cnt > 0] - 1]
    idx = np.repeat(last[:, None], k, 1)
    idx[rows, pos] = U.indices
    out = []
    for c, v, n in ((cx, vx, nx), (cy, vy, ny)):
        A = sp.csr_matrix((v, (np.repeat(np.arange(m), n), c)), shape=U.shape)
        vals = np.zeros((m, k))
        vals[rows, pos] = np.asarray(A[rows, U.indices]).ravel()
        out.append(vals)
    return idx, out[0], out[1]


class _XUpdate:
    """Factorisations and solves of ``(W + rho_b H_b) X_b^T = R_b^T`` for a batch of maps.

    Modes: ``"band"`` (numpy, LAPACK band Cholesky ``pbtrf``/``pbtrs``: ``W``'s bandwidth is
    small), ``"dense"`` (numpy, LAPACK ``potrf``/``potrs``) or ``"torch"`` (batched dense
    Cholesky, any device). ``H_b`` arrive as band arrays ``(bw + 1, nc)`` (band mode), dense
    arrays ``(nc, nc)`` or a tensor ``(B, nc, nc)``.
    """

    def __init__(self, W: np.ndarray, backend: str, device: torch.device) -> None:
        nc = W.shape[0]
        self.nc, self.device = nc, device
        r, c = np.nonzero(W)
        self.bw = int(np.abs(r - c).max()) if r.size else 0
        if backend == "torch":
            self.mode = "torch"
        else:
            self.mode = "band" if nc > 0 and self.bw < max(8, _BAND_FRACTION * nc) else "dense"
        self.W = W
        self.Wt = torch.as_tensor(W, device=device) if self.mode == "torch" else None
        self._wb: Optional[np.ndarray] = None

    def _Wband(self, bw: int) -> np.ndarray:
        """Lower band storage ``(bw + 1, nc)`` of ``W``."""
        if self._wb is None or self._wb.shape[0] != bw + 1:
            nc = self.nc
            self._wb = np.zeros((bw + 1, nc))
            for k in range(min(bw, nc - 1) + 1):
                self._wb[k, :nc - k] = np.diagonal(self.W, -k)
        return self._wb

    def factor(self, H: Any, rho: np.ndarray, which: Sequence[int], old: Optional[list] = None) -> Optional[list]:
        """Factors of ``W + rho_b H_b`` for the maps ``which`` (the others kept from ``old``);
        ``None`` if one is not positive definite."""
        out = list(old) if old is not None else [None] * len(rho)
        if self.mode == "torch":
            sel = torch.as_tensor(list(which), dtype=torch.long, device=self.device)
            r = torch.as_tensor(rho, device=self.device)[sel, None, None]
            L, info = torch.linalg.cholesky_ex(self.Wt + r * H[sel])
            if bool((info != 0).any()):
                return None
            for j, b in enumerate(which):
                out[b] = L[j]
            return out
        for b in which:
            if self.mode == "band":
                c, info = lapack.dpbtrf(self._Wband(H[b].shape[0] - 1) + rho[b] * H[b], lower=1)
            else:
                c, info = lapack.dpotrf(self.W + rho[b] * H[b], lower=1, clean=0)
            if info != 0:
                return None
            out[b] = c
        return out

    def solve(self, F: list, R: Any) -> Any:
        """``R: (B, 2, nc)`` -> ``X`` with ``(W + rho_b H_b) X_b^T = R_b^T`` (same array type)."""
        if self.mode == "torch":
            return torch.cholesky_solve(R.mT, torch.stack(F)).mT
        out = np.empty_like(R)
        trs = lapack.dpbtrs if self.mode == "band" else lapack.dpotrs
        for b, c in enumerate(F):
            out[b] = trs(c, R[b].T, lower=1)[0].T
        return out


class _Anderson:
    """Type-II Anderson acceleration of a fixed-point map ``w -> T(w)`` for ``B`` maps at once
    (``w: (B, N)``, numpy or torch): a ring of ``mem`` secant pairs ``(dF, dT)`` (differences
    of residuals ``f = T(w) - w`` and of images ``T(w)``) with their Gram matrix updated one
    row per step; a map's memory restarts when its residual norm grows or on request."""

    def __init__(self, w: Any, mem: int) -> None:
        B, N = w.shape
        self.xp, self.mem = ops(w), mem
        t = self.xp.name == "torch"
        z3 = (lambda *s: w.new_zeros(*s)) if t else (lambda *s: np.zeros(s))  # noqa: E731
        self.dF, self.dT, self.Gm = z3(B, mem, N), z3(B, mem, N), z3(B, mem, mem)
        self.valid = w.new_zeros(B, mem, dtype=torch.bool) if t else np.zeros((B, mem), bool)
        self.eye = torch.eye(mem, dtype=w.dtype, device=w.device)[None] if t else np.eye(mem)[None]
        self.pos = 0
        self.prev: Any = None                   # (T(w), f, |f|) of the last step
        self.skip = self.valid[:, 0] & False     # maps whose next pair is not a secant of the current map

    def reset(self, maps: Any) -> None:
        """Forget the memory of the maps ``maps`` (bool ``(B,)``), including the next pair."""
        self.valid &= ~maps[:, None]
        self.skip |= maps

    def step(self, w: Any, Tw: Any) -> Any:
        """The next iterate from ``w: (B, N)`` and ``T(w)``."""
        f = Tw - w
        nf = (f * f).sum(1)
        if self.prev is not None:
            T0, f0, nf0 = self.prev
            self.reset(nf > nf0)                                    # the residual grew: restart
            p = self.pos
            self.dF[:, p] = f - f0
            self.dT[:, p] = Tw - T0
            row = (self.dF @ self.dF[:, p, :, None])[..., 0]        # (B, mem)
            self.Gm[:, p, :] = row
            self.Gm[:, :, p] = row
            self.valid[:, p] = ~self.skip
            self.pos = (p + 1) % self.mem
        self.skip = self.skip & False
        self.prev = (Tw, f, nf)
        if not bool(self.valid.any()):
            return Tw
        live = self.valid * 1.0                                      # (B, mem)
        h = (self.dF @ f[..., None])[..., 0] * live                  # (B, mem)
        G = self.Gm * (live[:, :, None] * live[:, None, :])
        eye = self.eye
        G = G + eye * (1e-10 * (G * eye).sum((1, 2))[:, None, None] + 1e-300) + eye * (1.0 - live)[:, None, :]
        if self.xp.name == "torch":
            gam = torch.linalg.solve(G, h)
        else:                                                        # LAPACK directly: the gufunc costs 10x more
            gam = np.stack([lapack.dposv(G[b], h[b])[1] for b in range(G.shape[0])])
        return Tw - (gam[:, None, :] @ self.dT)[:, 0]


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
        self.device = torch.device("cpu") if device is None else torch.device(device)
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
        self._lin = _XUpdate(W, self.backend, self.device)
        self._trW = float(np.trace(W))
        dW = np.diag(W)
        self._iW = np.where(dW > 0, 1.0 / np.where(dW > 0, dW, 1.0), 0.0)
        self._colmap = np.full(p, -1, np.int64)
        self._colmap[self.fc] = np.arange(nc)
        self._F0: Optional[list] = None                        # factor of W (+ a tiny ridge), on first use
        self.K_in = max(1.0, self.K * (1.0 - S.margin))        # the bound inside the iterations
        self.delta_in = self.delta * (1.0 + S.margin)

    # ------------------------------------------------------------------ data
    def _arr(self, a: np.ndarray) -> Any:
        return torch.as_tensor(a, device=self.device) if self.backend == "torch" else a

    def _sparse(self, A: sp.csr_matrix) -> Any:
        if self.backend == "numpy":
            return A
        with warnings.catch_warnings():   # "sparse CSR support is in beta": mv / mm are all we use
            warnings.simplefilter("ignore", UserWarning)
            return torch.sparse_csr_tensor(torch.from_numpy(A.indptr.astype(np.int64)),
                                           torch.from_numpy(A.indices.astype(np.int64)), torch.from_numpy(A.data),
                                           size=A.shape, device=self.device, check_invariants=False)

    def _data(self, points: Sequence[PreparedPoints], frames: Sequence[Any], theta_hat: Sequence[Any]) -> dict:
        """Padded per-map data: ``G`` (frame rows, CSR), ``G^T E^2``, ``y0``, ``H`` (band or dense), ``rhs``."""
        B = len(points)
        nc = len(self.fc)
        m = max([len(pp) for pp in points] + [1])
        ells = [_ell(sp.csr_matrix(pp.Dx), sp.csr_matrix(pp.Dy), self._colmap) if len(pp) else None
                for pp in points]
        k = max([e[0].shape[1] for e in ells if e is not None] + [1])
        idx = np.zeros((B, m, k), np.int64)
        vx, vy = np.zeros((B, m, k)), np.zeros((B, m, k))
        g0 = np.tile(np.array([1.0, 0.0, 0.0, 1.0]), (B, m, 1))   # padded points: the identity
        d = np.tile(np.array([1.0, 0.0]), (B, m, 1))
        rhs = np.zeros((B, 2, nc))
        ths = []
        for b, (pp, e) in enumerate(zip(points, ells)):
            mb = len(pp)
            if mb:
                kb = e[0].shape[1]
                idx[b, :mb, :kb], vx[b, :mb, :kb], vy[b, :mb, :kb] = e
                idx[b, :mb, kb:] = e[0][:, -1:]
                gx, gy = sp.csr_matrix(pp.Dx) @ self.th0, sp.csr_matrix(pp.Dy) @ self.th0
                g0[b, :mb] = np.stack([gx[:, 0], gy[:, 0], gx[:, 1], gy[:, 1]], 1)
                d[b, :mb] = self._host(frames[b]).reshape(mb, 2)
            th = self._host(theta_hat[b]).astype(np.float64)
            rhs[b] = (2.0 * (self._Mfc @ (th - self.th0))).T
            ths.append(th)
        # Jacobi scaling of the dual: every frame row of point i has sum_j G_ij^2 / W_jj = q_i
        q = 0.25 * ((vx * vx + vy * vy) * self._iW[idx]).sum(-1)            # (B, m)
        e2 = np.where(q > 0, 1.0 / np.where(q > 0, q, 1.0), 0.0)
        d1, d2 = d[..., 0:1], d[..., 1:2]
        P, Q = 0.5 * (d1 * vx + d2 * vy), 0.5 * (d1 * vy - d2 * vx)
        hx, hy = 0.5 * vx, 0.5 * vy
        vals = np.stack([np.concatenate([P, Q], -1), np.concatenate([Q, -P], -1),
                         np.concatenate([hx, -hy], -1), np.concatenate([hy, hx], -1)], 2)   # (B, m, 4, 2k)
        cols = np.concatenate([idx, idx + nc], -1)[:, :, None, :] + (2 * nc * np.arange(B))[:, None, None, None]
        cols = np.broadcast_to(cols, vals.shape).ravel().astype(np.int32)
        nrow, nnz = B * m * 4, 2 * k
        crow = np.arange(0, nrow * nnz + 1, nnz, dtype=np.int32)
        G = sp.csr_matrix((vals.ravel(), cols, crow), shape=(nrow, 2 * nc * B))
        GT = sp.csr_matrix(((vals * e2[..., None, None]).ravel(), cols, crow), shape=(nrow, 2 * nc * B)).T.tocsr()
        # H = G^T E^2 G, u-u block (= v-v block; the u-v blocks cancel): 1/2 sum_i e_i^2 (dx dx^T + dy dy^T),
        # summed over the pairs a <= b of a row's (increasing) columns
        ia, ib = np.triu_indices(k)
        wab = 0.5 * e2[..., None] * (vx[..., ia] * vx[..., ib] + vy[..., ia] * vy[..., ib])     # (B, m, k(k+1)/2)
        lo, off = idx[..., ia], idx[..., ib] - idx[..., ia]
        if self._lin.mode == "band":
            bw = max(self._lin.bw, int(off.max()))
            H = [np.bincount((off[b] * nc + lo[b]).ravel(), wab[b].ravel(), minlength=(bw + 1) * nc).reshape(bw + 1, nc)
                 for b in range(B)]
            trH = np.array([h[0].sum() for h in H])
        else:
            H = np.stack([np.bincount((lo[b] * nc + lo[b] + off[b]).ravel(), wab[b].ravel(), minlength=nc * nc)
                          .reshape(nc, nc) for b in range(B)])
            H = H + np.triu(H, 1).swapaxes(1, 2)              # the pairs filled the upper triangle
            trH = np.trace(H, axis1=1, axis2=2)
            H = self._arr(H) if self.backend == "torch" else list(H)
        y0 = to_frame(g0, d)
        return dict(G=self._sparse(G), GT=self._sparse(GT), y0=self._arr(y0), d=d, H=H, rhs=self._arr(rhs), m=m,
                    th=ths, trH=trH)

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

    @staticmethod
    def _host(a: Any) -> np.ndarray:
        return a.detach().cpu().numpy() if isinstance(a, torch.Tensor) else np.asarray(a)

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
        S, xp = self.settings, self.xp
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
        z, u = xp.zeros_like(y0), xp.zeros_like(y0)
        have = np.zeros((B, m), bool)
        for b in range(B):
            w = None if warm is None else warm[b]
            if w is not None and tuple(w.x.shape) == (nc, 2):
                x[b] = self._arr(self._host(w.x).T.copy())
                rho[b] = w.rho
                sel, frm = _match(w.index, index[b])
                if sel.numel():
                    sel, frm = sel.numpy(), frm.numpy()
                    db = D["d"][b, sel]
                    z[b, sel] = self._arr(to_frame(self._host(w.z)[frm], db))
                    u[b, sel] = self._arr(to_frame(self._host(w.u)[frm], db))
                    have[b, sel] = True
        y = self._mv(G, x).reshape(B, m, 4) + y0
        z = xp.where(self._arr(have)[..., None], z, project_frame_set(y, self.kind, self.K_in, self.delta_in))
        F = self._lin.factor(D["H"], rho, range(B))
        nfact = 1
        res = dict(x=x * 1.0, z=z * 1.0, u=u * 1.0, it=np.zeros(B, np.int64))
        done = np.zeros(B, bool)
        if F is None:
            log.info("ProjectionADMM: the x-update matrix is not positive definite")
            return self._results(res, done, rho, time.perf_counter() - t0, nfact, points, index, D)
        a, tol = S.alpha, 1e-6 * max(1.0, self.K)
        w = xp.cat([z, u], 1).reshape(B, -1)
        AA = _Anderson(w, S.anderson) if S.anderson else None
        rho_a = self._arr(rho)
        it, zn, un, x_it = 0, z, u, x
        for it in range(1, S.max_iter + 1):
            z, u = w[:, :4 * m].reshape(B, m, 4), w[:, 4 * m:].reshape(B, m, 4)
            r = rhs + rho_a[:, None, None] * self._mv(GT, z - u - y0).reshape(B, 2, nc)
            x_it = self._lin.solve(F, r)
            y = self._mv(G, x_it).reshape(B, m, 4) + y0
            v = z + a * (y - z) + u                            # a y + (1 - a) z + u (over-relaxed)
            zn = project_frame_set(v, self.kind, self.K_in, self.delta_in)
            un = v - zn
            Tw = xp.cat([zn, un], 1).reshape(B, -1)
            w_next = Tw if AA is None else AA.step(w, Tw)
            if it % S.check_every == 0 or it == 1 or it == S.max_iter:
                # cheap tests first; the dual residual (two more products) only when it can decide
                rp = xp.amax(xp.abs(y - zn), (1, 2))
                cand = self._host((self._violation(y) <= 0.5 * tol) & (rp <= S.eps_prim)) & ~done
                adapt = S.adapt_rho and it < S.max_iter and it % S.check_every == 0 and (it // S.check_every) % _ADAPT_EVERY == 1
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
            res["x"], res["z"], res["u"] = xp.where(lb, x_it, res["x"]), xp.where(lb, zn, res["z"]), xp.where(lb, un, res["u"])
            res["it"][left] = it
        return self._results(res, done, rho, time.perf_counter() - t0, nfact, points, index, D)

    def _violation(self, y: Any) -> Any:
        """Largest violation per map of the true constraints at frame coordinates ``y: (B, m, 4)``."""
        xp = self.xp
        a, b = y[..., 0], y[..., 1]
        r = xp.hypot(y[..., 2], y[..., 3])
        if self.kind == "iso":
            v = xp.maximum(xp.hypot(a, b) + r - self.K, 1.0 / self.K - (a - r))
        else:
            v = xp.maximum(r - (self.K - 1.0) / (self.K + 1.0) * a, r - a + self.delta)
        return xp.clip(xp.amax(v, 1), 0.0)

    def _results(self, res: dict, done: np.ndarray, rho: np.ndarray, secs: float, nfact: int,
                 points: Sequence[PreparedPoints], index: Sequence[torch.Tensor], D: dict) -> List[ADMMResult]:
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
                gx, gy = sp.csr_matrix(pp.Dx) @ theta, sp.csr_matrix(pp.Dy) @ theta   # (m, 2): (u_x, v_x), (u_y, v_y)
                JS, JA = lifted_parts(np.stack([gx[:, 0], gy[:, 0], gx[:, 1], gy[:, 1]], 1))   # eq. (19)
                viol = constraint_violation(self.kind, self.K, self.delta, JS, JA, db)
            dlt = theta - D["th"][b]
            obj = float(np.einsum("ik,ik->", dlt, self.gram @ dlt))
            conv = bool(done[b])
            warm = ADMMWarm(index[b].clone(), torch.from_numpy(X[b].T.copy()).to(self.device),
                            torch.from_numpy(from_frame(Z[b, :mb], db)).to(self.device),
                            torch.from_numpy(from_frame(U[b, :mb], db)).to(self.device), float(rho[b]))
            out.append(ADMMResult(torch.from_numpy(theta), "solved" if conv else "max_iterations", conv and viol <= tol,
                                  int(res["it"][b]), secs, obj, viol, warm, nfact))
        return out
