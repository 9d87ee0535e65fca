"""Quadratic and cone energies of paper Sec. 5 over the stacked linear parameters ``theta``.

A map ``f(x) = A x + b + sum_i c_i f_i(x)`` is linear in ``theta: (n + 3, 2)`` (see
:meth:`torchppm.mapping.PlanarMap.theta`): with the *features*
``phi(x) = [f_1(x) .. f_n(x), x, y, 1]`` (``p = n + 3`` of them),
``f(x) = phi(x)^T theta``, column 0 of ``theta`` giving ``u`` and column 1 giving ``v``.

Everything here is built once per basis / point set (scipy sparse, float64) and consumed by
:mod:`torchppm.socp`:

* :func:`feature_design` -- value and derivative rows ``(N, p)`` of the features;
* :func:`biharmonic_form` -- ``Q`` with ``E_bh = sum_k theta[:, k]^T Q theta[:, k]`` (eq. 31);
* :func:`l2_form` -- the Gram matrix ``M`` with ``int |f - f_hat|^2 dA = sum_k d_k^T M d_k``;
* :func:`arap_terms` -- derivative rows at the spread points ``r_s`` of eq. (33);
* evaluators :func:`positional_energy` (eq. 29 or quadratic), :func:`arap_energy` (eq. 33),
  :func:`biharmonic_energy` (eq. 31) used by tests and diagnostics.

Quadrature: composite Gauss-Legendre on a tensor grid of panels over the bounding rectangle
of the domain. For a :class:`~torchppm.bases.BSplineBasis` the default panels are the knot
spans and 4 nodes per panel axis integrate every product of the (piecewise polynomial) basis
functions and their derivatives *exactly* (degree <= 7 per axis). For a masked domain the
quadrature weights are multiplied by ``domain.contains`` at the nodes (a midpoint-type
approximation of the integral over ``Omega``, not exact).

>>> from torchppm import BSplineBasis, Domain
>>> b = BSplineBasis(Domain.from_shape(16, 16), 5)
>>> biharmonic_form(b).shape  # (n + 3, n + 3)
(28, 28)
"""
from __future__ import annotations

import logging
import math
from typing import Any, Optional, Tuple

import numpy as np
import scipy.sparse as sp
import torch

from ._cache import FORMS
from ._checks import as_tensor, check_choice, check_finite, check_int, check_nonneg, check_points
from .bases.base import Basis
from .distortion import similarity_parts
from .domain import Domain, mesh

__all__ = [
    "feature_design",
    "quadrature",
    "biharmonic_form",
    "l2_form",
    "arap_terms",
    "spread_points",
    "positional_energy",
    "arap_energy",
    "biharmonic_energy",
    "theta_to_numpy",
]

log = logging.getLogger(__name__)

#: dense elements per chunk when Hessians / values are evaluated for quadrature
_CHUNK_ELEMS = 4_000_000
#: Gauss-Legendre nodes per panel axis (exact to polynomial degree 7)
_GAUSS = 4


# ---------------------------------------------------------------------- helpers
def _check_basis(basis: Any) -> Basis:
    if not isinstance(basis, Basis):
        raise TypeError(f"basis: expected a torchppm basis, got {type(basis).__name__}")
    return basis


def theta_to_numpy(theta: Any, p: int, name: str = "theta") -> np.ndarray:
    """Validate ``theta: (p, 2)`` (tensor or array) and return a float64 numpy copy.

    >>> theta_to_numpy(torch.zeros(1, 4, 2), 4).shape
    (4, 2)
    """
    t = check_finite(as_tensor(theta, name, dtype=torch.float64), name)
    if t.ndim == 3 and t.shape[0] == 1:
        t = t[0]
    if tuple(t.shape) != (p, 2):
        raise ValueError(f"{name}: expected shape ({p}, 2) (n + 3 stacked parameters), got {tuple(t.shape)}")
    return t.detach().cpu().numpy().astype(np.float64, copy=True)


def feature_design(basis: Basis, points: Any) -> Tuple[sp.csr_matrix, sp.csr_matrix, sp.csr_matrix]:
    """Design rows of the features ``phi = [f_1..f_n, x, y, 1]`` at points.

    Args:
        basis: any basis with ``n`` functions.
        points: ``(N, 2)`` in (x, y) model units.
    Returns:
        ``(Phi, Dx, Dy)``, each a ``(N, n + 3)`` float64 CSR matrix: ``Phi @ theta`` is
        ``f(points)`` ``(N, 2)``, ``Dx @ theta`` is ``(u_x, v_x)`` and ``Dy @ theta`` is
        ``(u_y, v_y)``. The affine columns are ``(x, y, 1)``, ``(1, 0, 0)``, ``(0, 1, 0)``.

    >>> from torchppm import BSplineBasis, Domain
    >>> b = BSplineBasis(Domain.from_shape(16, 16), 5)
    >>> Phi, Dx, Dy = feature_design(b, torch.tensor([[0.5, 0.5]]))
    >>> Phi.shape, Dx[0, -3:].toarray().tolist()  # d/dx of (x, y, 1)
    ((1, 28), [[1.0, 0.0, 0.0]])
    """
    basis = _check_basis(basis)
    p = check_points(points, "points", allow_batch=False)
    N = p.shape[0]
    if N == 0:
        z = sp.csr_matrix((0, basis.n + 3))
        return z, z.copy(), z.copy()
    Phi, Gx, Gy = basis.design(p, order=1)
    pn = p.cpu().numpy()
    ones, zeros = np.ones((N, 1)), np.zeros((N, 1))
    aff_v = sp.csr_matrix(np.hstack([pn, ones]))
    aff_x = sp.csr_matrix(np.hstack([ones, zeros, zeros]))
    aff_y = sp.csr_matrix(np.hstack([zeros, ones, zeros]))
    out = tuple(sp.hstack([sp.csr_matrix(M, dtype=np.float64), a], format="csr")
                for M, a in ((Phi, aff_v), (Gx, aff_x), (Gy, aff_y)))
    return out  # type: ignore[return-value]


# ---------------------------------------------------------------------- quadrature
def _gauss_1d(lo: float, hi: float, panels: int, order: int) -> Tuple[np.ndarray, np.ndarray]:
    """Composite Gauss-Legendre nodes and weights on ``[lo, hi]`` (``panels * order`` each)."""
    xg, wg = np.polynomial.legendre.leggauss(order)
    edges = np.linspace(lo, hi, panels + 1)
    half = 0.5 * np.diff(edges)  # (panels,)
    mid = 0.5 * (edges[:-1] + edges[1:])
    nodes = (mid[:, None] + half[:, None] * xg[None, :]).reshape(-1)
    weights = (half[:, None] * wg[None, :]).reshape(-1)
    return nodes, weights


def quadrature(basis: Basis, n_quad: Optional[int] = None, order: int = _GAUSS
               ) -> Tuple[torch.Tensor, torch.Tensor]:
    """Quadrature nodes and weights over the domain of ``basis``.

    Args:
        n_quad: panels along the longer side of the bounding rectangle (the other side gets
            a proportional count, at least 1). Default: the knot spans of a B-spline basis
            (exact), otherwise 32.
        order: Gauss-Legendre nodes per panel and axis (exact to degree ``2 order - 1``).
    Returns:
        nodes ``(Q, 2)`` model units and weights ``(Q,)`` (summing to the area of ``Omega``
        for a rectangle; masked domains zero the weights of nodes outside the mask).

    >>> from torchppm import BSplineBasis, Domain
    >>> b = BSplineBasis(Domain.from_shape(16, 32), 5)
    >>> pts, w = quadrature(b, n_quad=4, order=2)
    >>> xm, ym = b.domain.extent
    >>> pts.shape, abs(float(w.sum()) - xm * ym) < 1e-12  # the area of the rectangle
    (torch.Size([32, 2]), True)
    """
    basis = _check_basis(basis)
    dom: Domain = basis.domain
    xm, ym = dom.extent
    order = check_int(order, "order", lo=1)
    if n_quad is None:
        grid = getattr(basis, "grid", None)
        if basis.name == "bspline" and grid is not None:
            px, py = int(grid[0]) - 3, int(grid[1]) - 3  # knot spans cover the rectangle exactly
        else:
            n_quad = 32
    if n_quad is not None:
        n_quad = check_int(n_quad, "n_quad", lo=1)
        longest = max(xm, ym)
        px = max(1, int(round(int(n_quad) * xm / longest)))
        py = max(1, int(round(int(n_quad) * ym / longest)))
    nx_, wx = _gauss_1d(0.0, xm, px, int(order))
    ny_, wy = _gauss_1d(0.0, ym, py, int(order))
    pts = mesh(torch.from_numpy(nx_), torch.from_numpy(ny_))
    w = torch.from_numpy((wy[:, None] * wx[None, :]).reshape(-1))
    if dom.mask is not None:
        w = w * dom.contains(pts).to(w.dtype)
    return pts, w


def _sparse_rows(dense: torch.Tensor) -> sp.csr_matrix:
    """Dense ``(N, n)`` tensor -> CSR dropping exact zeros (compact supports stay sparse)."""
    a = dense.detach().cpu().numpy()
    r, c = np.nonzero(a)
    return sp.csr_matrix((a[r, c], (r, c)), shape=a.shape)


class _Gram:
    """Accumulates ``sum_q w_q g_q g_q^T`` from chunks of rows ``G: (c, n)``: dense BLAS for
    dense rows (global bases), sparse products for compactly supported ones."""

    def __init__(self, n: int) -> None:
        self.n = n
        self.dense: Optional[torch.Tensor] = None
        self.sparse = sp.csr_matrix((n, n))

    def add(self, G: torch.Tensor, w: torch.Tensor, factor: float = 1.0) -> None:
        density = float((G != 0).sum()) / max(1, G.numel())
        if density > 0.1:
            upd = (G * (factor * w).unsqueeze(1)).T @ G
            self.dense = upd if self.dense is None else self.dense + upd
        else:
            S = _sparse_rows(G)
            self.sparse = self.sparse + factor * (S.T @ sp.diags(w.numpy()) @ S)

    def result(self) -> sp.csr_matrix:
        out = self.sparse
        if self.dense is not None:
            out = out + sp.csr_matrix(self.dense.numpy())
        out = sp.csr_matrix(0.5 * (out + out.T))  # exact symmetry
        out.eliminate_zeros()
        return out


def _chunks(N: int, n: int, per_point: int):
    step = max(1, _CHUNK_ELEMS // max(1, n * per_point))
    for s in range(0, N, step):
        yield slice(s, min(N, s + step))


def _separable_grams(basis: Basis, order: int) -> Optional[Tuple[np.ndarray, ...]]:
    """Tensor-product fast path (B-splines on a rectangle, default quadrature).

    Per axis, the 1D features are ``[B_0 .. B_{g-1}, t, 1]`` and every 2D feature of
    ``[f_1..f_n, x, y, 1]`` is a product of one x- and one y-feature, so each Gram entry is a
    product of 1D Gram entries ``G_d[a, b] = int d^d phi_a d^d phi_b`` (Gauss-Legendre on the
    knot spans: exact). Returns ``(ix, iy, Gx0, Gx1, Gx2, Gy0, Gy1, Gy2)`` or ``None``.
    """
    if basis.name != "bspline" or basis.domain.mask is not None or not hasattr(basis, "axis_matrices"):
        return None
    xm, ym = basis.domain.extent
    gx, gy = basis.grid
    out = []
    for axis, length, g in ((0, xm, gx), (1, ym, gy)):
        t, w = _gauss_1d(0.0, length, g - 3, int(order))
        tt = torch.from_numpy(t)
        F0, F1, F2 = basis.axis_matrices(tt, axis, 2)  # (q, g) values / d / d2 per axis
        one, zero = torch.ones_like(tt)[:, None], torch.zeros_like(tt)[:, None]
        feats = [torch.cat([F0, tt[:, None], one], 1), torch.cat([F1, one, zero], 1),
                 torch.cat([F2, zero, zero], 1)]
        W = torch.from_numpy(w)[:, None]
        out.append([(f * W).T @ f for f in feats])  # (g + 2, g + 2) each
    n = basis.n
    k = np.arange(n)
    ix = np.concatenate([k % gx, [gx, gx + 1, gx + 1]])  # x-feature of each 2D feature
    iy = np.concatenate([k // gx, [gy + 1, gy, gy + 1]])  # y-feature: x -> 1, y -> t, 1 -> 1
    return (ix, iy, *[m.numpy() for m in out[0]], *[m.numpy() for m in out[1]])


def _csr(M: np.ndarray) -> sp.csr_matrix:
    out = sp.csr_matrix(np.where(np.abs(M) > 0, M, 0.0))
    out.eliminate_zeros()
    return out


def biharmonic_form(basis: Basis, n_quad: Optional[int] = None, order: int = _GAUSS) -> sp.csr_matrix:
    """The biharmonic energy (eq. 31) as a sparse PSD form ``Q: (n + 3, n + 3)``.

    ``E_bh(f) = int ||H_u||_F^2 + ||H_v||_F^2 dA = sum_k theta[:, k]^T Q theta[:, k]`` with
    ``Q = sum_q w_q (Hxx^T Hxx + 2 Hxy^T Hxy + Hyy^T Hyy)`` over the quadrature nodes of
    :func:`quadrature` (exact for B-splines by default). The affine feature rows/columns
    are zero (an affine map has no Hessian).

    >>> from torchppm import BSplineBasis, Domain
    >>> Q = biharmonic_form(BSplineBasis(Domain.from_shape(16, 16), 5))
    >>> float(abs(Q[-3:, -3:]).sum())  # the affine features have no Hessian
    0.0
    """
    basis = _check_basis(basis)
    key = basis.cache_key() if n_quad is None and order == _GAUSS else None   # (:mod:`torchppm._cache`)
    return FORMS.get(None if key is None else ("biharmonic", key), lambda: _biharmonic(basis, n_quad, order)).copy()


def _biharmonic(basis: Basis, n_quad: Optional[int], order: int) -> sp.csr_matrix:
    """The construction of :func:`biharmonic_form`."""
    sep = _separable_grams(basis, order) if n_quad is None else None
    if sep is not None:  # exact tensor-product path: Q = G2x G0y + 2 G1x G1y + G0x G2y
        ix, iy, X0, X1, X2, Y0, Y1, Y2 = sep
        n = basis.n
        Q = np.zeros((n + 3, n + 3))
        a, b = ix[:n], iy[:n]
        Q[:n, :n] = (X2[np.ix_(a, a)] * Y0[np.ix_(b, b)] + 2.0 * X1[np.ix_(a, a)] * Y1[np.ix_(b, b)]
                     + X0[np.ix_(a, a)] * Y2[np.ix_(b, b)])
        return _csr(0.5 * (Q + Q.T))
    pts, w = quadrature(basis, n_quad, order)
    n, p = basis.n, basis.n + 3
    acc = _Gram(n)
    for sl in _chunks(pts.shape[0], n, 4):
        H = basis.hessians(pts[sl])  # (c, n, 2, 2)
        for (i, j), fac in (((0, 0), 1.0), ((0, 1), 2.0), ((1, 1), 1.0)):  # ||H||_F^2
            acc.add(H[:, :, i, j], w[sl], fac)
    out = sp.block_diag([acc.result(), sp.csr_matrix((3, 3))], format="csr")
    out.eliminate_zeros()
    return out if out.shape == (p, p) else sp.csr_matrix(out, shape=(p, p))


def l2_form(basis: Basis, n_quad: Optional[int] = None, order: int = _GAUSS,
            ridge: float = 1e-9) -> sp.csr_matrix:
    """The ``L2(Omega)`` Gram matrix of the features, ``M: (n + 3, n + 3)`` sparse PD.

    ``||theta - theta_hat||_M^2 = sum_k (theta - theta_hat)[:, k]^T M (theta - theta_hat)[:, k]
    = int |f(x) - f_hat(x)|^2 dA`` (up to the ridge), the metric of the projection step of
    registration (``prox`` of :meth:`torchppm.socp.DistortionSOCP.solve`).

    The features ``[f_1..f_n, x, y, 1]`` are linearly dependent for bases that reproduce
    affine maps (B-splines: the Gram matrix is singular, only ``f`` is determined, not
    ``theta``). A ridge ``ridge * mean(diag M) * I`` is therefore always added (default
    relative ``1e-9``): it makes ``M`` positive definite, so the projection has a unique
    ``theta``, and changes the metric by a relative ``1e-9`` only. ``ridge=0`` disables it.

    >>> from torchppm import BSplineBasis, Domain
    >>> M = l2_form(BSplineBasis(Domain.from_shape(16, 16), 5), ridge=0.0)
    >>> round(float(M[-1, -1]), 12)  # int 1 * 1 dA = area
    1.0
    """
    basis = _check_basis(basis)
    ridge = check_nonneg(ridge, "ridge")
    key = basis.cache_key() if n_quad is None and order == _GAUSS else None   # (:mod:`torchppm._cache`)
    return FORMS.get(None if key is None else ("l2", key, ridge), lambda: _l2(basis, n_quad, order, ridge)).copy()


def _l2(basis: Basis, n_quad: Optional[int], order: int, ridge: float) -> sp.csr_matrix:
    """The construction of :func:`l2_form`."""
    p = basis.n + 3
    sep = _separable_grams(basis, order) if n_quad is None else None
    if sep is not None:  # exact tensor-product path: M = G0x G0y over the product features
        ix, iy, X0, _, _, Y0, _, _ = sep
        M = X0[np.ix_(ix, ix)] * Y0[np.ix_(iy, iy)]
        M = _csr(0.5 * (M + M.T))
        if ridge > 0:
            M = sp.csr_matrix(M + ridge * float(M.diagonal().mean()) * sp.identity(p, format="csr"))
        return M
    pts, w = quadrature(basis, n_quad, order)
    acc = _Gram(p)
    for sl in _chunks(pts.shape[0], p, 1):
        V = basis.values(pts[sl])
        q = pts[sl]
        acc.add(torch.cat([V, q, torch.ones_like(q[:, :1])], dim=1), w[sl])  # features (c, p)
    M = acc.result()
    if ridge > 0:
        M = M + ridge * float(M.diagonal().mean()) * sp.identity(p, format="csr")
    M = sp.csr_matrix(M)
    M.eliminate_zeros()
    return M


def arap_terms(basis: Basis, points: Any) -> Tuple[sp.csr_matrix, sp.csr_matrix]:
    """Derivative rows ``(Dx, Dy)``, each ``(R, n + 3)`` CSR, at the ARAP points ``r_s`` (eq. 33).

    ``points: (R, 2)`` model units. ``Dx @ theta = (u_x, v_x)`` and ``Dy @ theta = (u_y, v_y)``.

    >>> from torchppm import BSplineBasis, Domain
    >>> Dx, Dy = arap_terms(BSplineBasis(Domain.from_shape(16, 16), 5), torch.rand(3, 2))
    >>> Dx.shape
    (3, 28)
    """
    _, Dx, Dy = feature_design(basis, points)
    return Dx, Dy


def spread_points(domain: Domain, count: int = 100) -> torch.Tensor:
    """About ``count`` equally spread points of the domain, ``(R, 2)`` model units.

    A rectangle gets the cell centres of a regular grid with the aspect ratio of the domain
    (``R`` close to ``count``); a masked domain gets ``count`` farthest-point samples of a
    fine grid of its inside points (deterministic: the first is the point nearest the
    centroid).

    >>> from torchppm import Domain
    >>> spread_points(Domain.from_shape(16, 32), 8).shape  # a 4 x 2 grid of cell centres
    torch.Size([8, 2])
    """
    if not isinstance(domain, Domain):
        raise TypeError(f"domain: expected a torchppm.Domain, got {type(domain).__name__}")
    count = check_int(count, "count", lo=1)
    xm, ym = domain.extent
    if domain.mask is None:
        nx = max(1, int(round(math.sqrt(count * xm / ym))))
        ny = max(1, int(round(count / nx)))
        xs = (torch.arange(nx, dtype=torch.float64) + 0.5) * (xm / nx)
        ys = (torch.arange(ny, dtype=torch.float64) + 0.5) * (ym / ny)
        return mesh(xs, ys)
    cand = domain.grid(96, 96)
    cand = cand[domain.contains(cand)]
    if cand.shape[0] <= count:
        return cand
    first = int(torch.linalg.vector_norm(cand - cand.mean(0), dim=1).argmin())
    chosen = [first]
    dmin = torch.linalg.vector_norm(cand - cand[first], dim=1)
    for _ in range(int(count) - 1):  # count iterations, each vectorised over candidates
        k = int(dmin.argmax())
        chosen.append(k)
        dmin = torch.minimum(dmin, torch.linalg.vector_norm(cand - cand[k], dim=1))
    return cand[torch.tensor(chosen)]


# ---------------------------------------------------------------------- evaluators
def positional_energy(basis: Basis, theta: Any, src: Any, dst: Any, kind: str = "norm",
                      weights: Optional[Any] = None) -> float:
    """Positional energy of the handles ``src -> dst`` (both ``(L, 2)`` model units).

    ``kind="norm"``: eq. (29), ``sum_l w_l |f(p_l) - q_l|``; ``kind="quadratic"``:
    ``sum_l w_l |f(p_l) - q_l|^2``. ``theta: (n + 3, 2)``; ``weights: (L,)`` (default 1).

    >>> from torchppm import BSplineBasis, Domain
    >>> b = BSplineBasis(Domain.from_shape(16, 16), 5)
    >>> th = torch.zeros(b.n + 3, 2); th[-3, 0] = th[-2, 1] = 1.0  # the identity: A = I
    >>> round(positional_energy(b, th, torch.tensor([[0.5, 0.5]]), torch.tensor([[0.5, 0.75]])), 12)
    0.25
    """
    basis = _check_basis(basis)
    check_choice(kind, "kind", ("norm", "quadratic"))
    th = theta_to_numpy(theta, basis.n + 3)
    s = check_points(src, "src", allow_batch=False)
    d = check_points(dst, "dst", allow_batch=False)
    if s.shape != d.shape:
        raise ValueError(f"dst: expected the shape of src {tuple(s.shape)}, got {tuple(d.shape)}")
    w = np.ones(s.shape[0]) if weights is None else _weights(weights, s.shape[0])
    Phi, _, _ = feature_design(basis, s)
    r = np.linalg.norm(Phi @ th - d.numpy(), axis=1)
    if kind == "norm":
        return float(w @ r)
    return float(w @ r ** 2)


def _weights(weights: Any, L: int) -> np.ndarray:
    w = check_finite(as_tensor(weights, "weights", dtype=torch.float64), "weights").reshape(-1)
    if w.shape[0] != L:
        raise ValueError(f"weights: expected {L} handle weights, got {w.shape[0]}")
    if bool((w < 0).any()):
        raise ValueError("weights: handle weights must be >= 0")
    return w.numpy().astype(np.float64)


def arap_energy(theta: Any, Dx: sp.spmatrix, Dy: sp.spmatrix, frames: Optional[Any] = None) -> float:
    """ARAP energy with frames, eq. (33): ``sum_s |J_A(r_s)|^2 + |J_S(r_s) - d_s|^2``.

    Args:
        theta: ``(n + 3, 2)``; Dx, Dy: ``(R, n + 3)`` from :func:`arap_terms`;
        frames: ``(R, 2)`` unit frames ``d_s`` (default ``(1, 0)``).
    ``J_S``, ``J_A`` follow eq. (19) as in :func:`torchppm.distortion.similarity_parts`. This
    equals ``1/2 sum_s ||J - Q_s||_F^2`` with ``Q_s`` the rotation of frame ``d_s``.

    >>> from torchppm import BSplineBasis, Domain
    >>> b = BSplineBasis(Domain.from_shape(16, 16), 5)
    >>> Dx, Dy = arap_terms(b, torch.tensor([[0.3, 0.4], [0.6, 0.2]]))
    >>> th = torch.zeros(b.n + 3, 2); th[-3, 0] = th[-2, 1] = 2.0  # f(x) = 2 x
    >>> round(arap_energy(th, Dx, Dy), 12)  # |J_S - (1, 0)|^2 = 1 per point
    2.0
    """
    if not (sp.issparse(Dx) or isinstance(Dx, np.ndarray)) or Dx.shape != Dy.shape:
        raise ValueError("Dx: expected matching (R, n + 3) matrices Dx and Dy")
    th = theta_to_numpy(theta, Dx.shape[1])
    R = Dx.shape[0]
    d = _frames(frames, R, "frames")
    gx, gy = Dx @ th, Dy @ th  # (R, 2): (u_x, v_x), (u_y, v_y)
    J = torch.from_numpy(np.stack([gx, gy], axis=-1))  # (R, 2, 2): J[:, i, j] = d f_i / d x_j
    JS, JA = (t.numpy() for t in similarity_parts(J))  # eq. (19)
    return float((JA ** 2).sum() + ((JS - d) ** 2).sum())


def _frames(frames: Optional[Any], m: int, name: str) -> np.ndarray:
    if frames is None:
        d = np.zeros((m, 2))
        d[:, 0] = 1.0
        return d
    f = check_finite(as_tensor(frames, name, dtype=torch.float64), name)
    if tuple(f.shape) != (m, 2):
        raise ValueError(f"{name}: expected shape ({m}, 2), got {tuple(f.shape)}")
    return f.detach().cpu().numpy().astype(np.float64)


def biharmonic_energy(theta: Any, Q: sp.spmatrix) -> float:
    """``E_bh = sum_k theta[:, k]^T Q theta[:, k]`` (eq. 31) for ``Q`` of :func:`biharmonic_form`.

    >>> from torchppm import BSplineBasis, Domain
    >>> b = BSplineBasis(Domain.from_shape(16, 16), 5)
    >>> th = torch.zeros(b.n + 3, 2); th[-3, 0] = 1.0  # affine: no bending
    >>> biharmonic_energy(th, biharmonic_form(b))
    0.0
    """
    if not (sp.issparse(Q) or isinstance(Q, np.ndarray)) or Q.ndim != 2 or Q.shape[0] != Q.shape[1]:
        raise ValueError("Q: expected a square (n + 3, n + 3) matrix")
    th = theta_to_numpy(theta, Q.shape[0])
    return float(np.einsum("ik,ik->", th, Q @ th))
