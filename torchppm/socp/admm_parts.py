"""The pieces of :class:`~torchppm.socp.ProjectionADMM`: data assembly, x-update solves, Anderson
acceleration.

* :func:`assemble`: the padded per-map data of a batch (numpy): the constraint rows ``G`` in
  frame coordinates (CSR, 4 rows per point: ``alpha, beta, A_1, A_2`` of eq. 19 in the
  point's frame), ``G^T E^2`` with the Jacobi scaling ``e_i``, ``y0 = G theta0``, the x-update
  matrix ``H = G^T E^2 G`` (its ``u``-``u`` block; band storage or dense) and the objective's
  linear term;
* :class:`XUpdate`: factorisations and solves of ``(W + rho H) X = R`` (LAPACK band or dense
  Cholesky on numpy arrays, batched dense Cholesky in torch);
* :class:`Anderson`: type-II Anderson acceleration of the ADMM fixed-point map;
(the KKT finish of a solve, :class:`~torchppm.socp.polish.Polish`, is in :mod:`torchppm.socp.polish`).

>>> XUpdate(np.eye(3), "numpy", torch.device("cpu")).mode
'band'
"""
from __future__ import annotations

import logging
from typing import Any, Optional, Sequence

import numpy as np
import scipy.sparse as sp
import torch
from scipy.linalg import lapack

from .cones import ops, project_frame_set, to_frame
from .problem import PreparedPoints

__all__ = ["assemble", "warm_start", "x_matrix", "XUpdate", "Anderson", "host"]

log = logging.getLogger(__name__)

#: band Cholesky (CPU) when the bandwidth is below this fraction of the size
_BAND_FRACTION = 0.25


def host(a: Any) -> np.ndarray:
    """A tensor or array as a numpy array (on the host).

    >>> host(torch.ones(2)).tolist()
    [1.0, 1.0]
    """
    return a.detach().cpu().numpy() if isinstance(a, torch.Tensor) else np.asarray(a)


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


def _as_csr(D: Any) -> sp.csr_matrix:
    """``D`` itself when it is a scipy CSR matrix (the point sets' design rows are), else as one."""
    return D if sp.isspmatrix_csr(D) else sp.csr_matrix(D)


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
    rows = np.concatenate([np.repeat(np.arange(m), nx), np.repeat(np.arange(m), ny)])
    U = sp.csr_matrix((np.ones(cx.size + cy.size), (rows, np.concatenate([cx, cy]))), shape=(m, int(colmap.max()) + 1))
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


class XUpdate:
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


class Anderson:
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


def x_matrix(D: dict, lin: XUpdate) -> list:
    """The u-u block of ``H = G^T E^2 G`` per map of :func:`assemble`'s data ``D`` (= the v-v
    block; the u-v blocks cancel), ``1/2 sum_i e_i^2 (dx_i dx_i^T + dy_i dy_i^T)`` from the point
    rows ``D["rows"]`` and the Jacobi weights ``D["e2"]``: one sparse product ``A^T A`` of the
    block-diagonal rows ``A = sqrt(e2 / 2) (dx | dy)`` (exactly symmetric). Returns ``B`` band
    arrays ``(bw + 1, nc)`` (``lin`` in band mode; ``bw`` covers ``W``'s band and every row's
    column span) or dense ``(nc, nc)`` arrays."""
    idx, vals = D["rows"]
    B, m, k = idx.shape
    nc = lin.nc
    vx, vy = 2.0 * vals[:, :, 2, :k], 2.0 * vals[:, :, 3, :k]   # the rows of J_A: (dx, -dy) / 2, (dy, dx) / 2
    s = np.sqrt(0.5 * D["e2"])[..., None]
    A = sp.csr_matrix((np.concatenate([s * vx, s * vy], 1).ravel(),
                       (np.concatenate([idx, idx], 1) + (nc * np.arange(B))[:, None, None]).ravel(),
                       np.arange(0, 2 * B * m * k + 1, k)), shape=(2 * B * m, B * nc))
    P = (A.T.tocsr() @ A).tocoo()                            # block diagonal (B nc, B nc)
    b, r, c = P.row // nc, P.row % nc, P.col % nc
    if lin.mode == "band":
        bw = max(lin.bw, int((idx[..., -1] - idx[..., 0]).max()) if idx.size else 0)
        low = r >= c
        H = np.zeros((B, bw + 1, nc))
        H[b[low], (r - c)[low], c[low]] = P.data[low]
        return list(H)
    H = np.zeros((B, nc, nc))
    H[b, r, c] = P.data
    return list(H)


def assemble(points: Sequence[PreparedPoints], frames: Sequence[Any], theta_hat: Sequence[Any], solver: Any) -> dict:
    """The padded data of ``B`` maps for ``solver`` (a :class:`~torchppm.socp.ProjectionADMM`),
    numpy arrays and scipy sparse matrices (see the module doc); keys ``G`` (CSR), ``GT`` (``(E^2
    G)^T``, a CSC view), ``y0 (B, m, 4), d (B, m, 2), rhs (B, 2, nc), m, th`` (the B theta_hat),
    ``trH`` (the traces of :func:`x_matrix`'s blocks, which the solver builds only when it
    iterates), ``e2 (B, m)`` (the Jacobi weights ``e_i^2``) and ``rows``: ``G`` point by point,
    ``(columns (B, m, k), values (B, m, 4, 2k))`` (a point's four rows on its ``k`` columns of
    ``u``, then of ``v``). Padded points have zero rows, frame ``(1, 0)`` and ``y0`` the identity."""
    B = len(points)
    nc = len(solver.fc)
    m = max([len(pp) for pp in points] + [1])
    csr = [(_as_csr(pp.Dx), _as_csr(pp.Dy)) for pp in points]
    ells = [_ell(Dx, Dy, solver._colmap) if len(pp) else None for pp, (Dx, Dy) in zip(points, csr)]
    k = max([e[0].shape[1] for e in ells if e is not None] + [1])
    idx = np.zeros((B, m, k), np.int64)
    vx, vy = np.zeros((B, m, k)), np.zeros((B, m, k))
    g0 = np.tile(np.array([1.0, 0.0, 0.0, 1.0]), (B, m, 1))   # padded points: the identity
    d = np.tile(np.array([1.0, 0.0]), (B, m, 1))
    rhs = np.zeros((B, 2, nc))
    ths = []
    for b, (pp, e, (Dx, Dy)) in enumerate(zip(points, ells, csr)):
        mb = len(pp)
        if mb:
            kb = e[0].shape[1]
            idx[b, :mb, :kb], vx[b, :mb, :kb], vy[b, :mb, :kb] = e
            idx[b, :mb, kb:] = e[0][:, -1:]
            gx, gy = Dx @ solver.th0, Dy @ solver.th0
            g0[b, :mb] = np.stack([gx[:, 0], gy[:, 0], gx[:, 1], gy[:, 1]], 1)
            d[b, :mb] = host(frames[b]).reshape(mb, 2)
        th = host(theta_hat[b]).astype(np.float64)
        rhs[b] = (2.0 * (solver._Mfc @ (th - solver.th0))).T
        ths.append(th)
    # Jacobi scaling of the dual: every frame row of point i has sum_j G_ij^2 / W_jj = q_i
    q = 0.25 * ((vx * vx + vy * vy) * solver._iW[idx]).sum(-1)            # (B, m)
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
    # G^T E^2 as the transposed (CSC) view of a CSR matrix: no conversion, and its products are
    # as fast (a CSC matvec scatters into the 2 nc outputs)
    GT = sp.csr_matrix(((vals * e2[..., None, None]).ravel(), cols, crow), shape=(nrow, 2 * nc * B)).T
    trH = 0.5 * (e2[..., None] * (vx * vx + vy * vy)).sum((1, 2))   # the trace of x_matrix's blocks
    return dict(G=G, GT=GT, y0=to_frame(g0, d), d=d, rhs=rhs, m=m, th=ths, trH=trH, e2=e2,
                rows=(idx, vals))



def warm_start(solver: Any, D: dict, x: Any, rho: np.ndarray, warm: Optional[Sequence[Any]],
               index: Sequence[torch.Tensor]):
    """The first iterate of ``solver`` (a :class:`~torchppm.socp.ProjectionADMM`) for the data
    ``D`` of :func:`assemble`: ``x (B, 2, nc)`` (the unconstrained minimisers) and ``rho (B,)``
    are overwritten (in place) for the maps with an :class:`~torchppm.socp.ADMMWarm`: its ``x``
    moved by the change of ``theta_hat``, its ``rho``, its ``z``, ``u`` on the rows matched by
    identifier (``index``) and re-expressed in the new frames, then one projection of
    ``G x + y0 + u``; cold maps get ``z = P(G x + y0)``, ``u = 0``. Returns ``(x, z, u, warmed
    (B,) bool)`` in the solver's backend."""
    xp, nc, m = solver.xp, len(solver.fc), D["m"]
    B = len(index)
    y0 = D["y0"]
    z, u = xp.zeros_like(y0), xp.zeros_like(y0)
    warmed = np.zeros(B, bool)
    for b in range(B):
        w = None if warm is None else warm[b]
        if w is None or tuple(w.x.shape) != (nc, 2):
            continue
        xw = host(w.x).T.copy()
        if w.theta_hat is not None and tuple(w.theta_hat.shape) == D["th"][b].shape:
            xw += (D["th"][b][solver.fc] - host(w.theta_hat)[solver.fc]).T   # the step of theta_hat
        x[b] = solver._arr(xw)
        warmed[b] = True
        rho[b] = w.rho
        sel, frm = _match(w.index, index[b])
        if sel.numel():
            sel, frm = sel.numpy(), frm.numpy()
            db = D["d"][b, sel]
            z[b, sel] = solver._arr(to_frame(host(w.z)[frm], db))
            u[b, sel] = solver._arr(to_frame(host(w.u)[frm], db))
    y = solver._mv(D["G"], x).reshape(B, m, 4) + y0
    v = y + u
    zw = project_frame_set(v, solver.kind, solver.K_in, solver.delta_in)
    wm = solver._arr(warmed)[:, None, None]
    z = xp.where(wm, zw, project_frame_set(y, solver.kind, solver.K_in, solver.delta_in))
    return x, z, xp.where(wm, v - zw, u * 0.0), warmed
