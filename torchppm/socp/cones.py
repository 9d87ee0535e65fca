"""Closed-form Euclidean projections onto the per-point distortion sets of the cone program.

At a constrained point with unit frame ``d`` the lifted gradient ``g = (u_x, u_y, v_x, v_y)``
must lie in

* ``kind="iso"``: ``{ |J_S| + |J_A| <= K,  J_S . d - |J_A| >= 1/K }`` -- (23a-c) with (26),
  the auxiliaries ``t_i, s_i`` of the assembly eliminated (``Sigma <= K``, ``sigma >= 1/K``,
  ``det J > 0``);
* ``kind="conf"``: ``{ |J_A| <= (K-1)/(K+1) J_S . d,  |J_A| <= J_S . d - delta }`` -- (28a, b),

with ``J_S``, ``J_A`` of eq. (19). ``g -> (J_S, J_A)`` is ``1/sqrt(2)`` times an orthogonal
map, and so is ``g -> y = (alpha, beta, J_A)`` with ``J_S = alpha d + beta d_perp`` (the
*frame coordinates*, :func:`to_frame`): the projection in ``g`` is the projection in ``y``
mapped back. Both sets depend on ``J_A`` only through ``rho = |J_A|`` (its direction is kept):

* conf: ``beta`` is free and ``(alpha, rho)`` is projected onto a polygon with two vertices
  (the closest of the three boundary pieces);
* iso: ``(alpha, beta, rho)`` is projected onto ``F = A ∩ B``, ``A = {rho + |(alpha, beta)| <= K,
  rho >= 0}`` (the cone (23a+c), a triangle in ``(|(alpha, beta)|, rho)``) and
  ``B = {rho - alpha <= -1/K, rho >= 0}`` (the half-space (26), a wedge in ``(alpha, rho)``),
  both projections in closed form. If ``P_A(y)`` lies in ``B`` it is the answer, else if
  ``P_B(y)`` lies in ``A``; otherwise the answer is on both boundaries: the closest of the
  points of the curve where cone and half-space meet (roots of the depressed cubic
  ``w^3 + c (alpha + 1/K + rho) w - c^2 |beta| = 0``, ``c = K + 1/K``, ``w = |beta|`` on the
  curve) and the projection onto the face ``rho = 0``.

:class:`~torchppm.socp.ProjectionADMM` works in frame coordinates throughout
(:func:`project_frame_set`, a few dozen array operations per call). Everything is vectorised
over leading dimensions and written once against the few array functions of :class:`Ops`:
torch tensors (any device) or numpy arrays (on the CPU a numpy operation costs about a third
of a torch one at these sizes, which is what an iteration of ADMM is made of).
"""
from __future__ import annotations

import math
from typing import Any, Union

import numpy as np
import torch

__all__ = ["project_distortion_set", "project_frame_set", "frame_violation", "bound_violation", "to_frame",
           "from_frame", "Ops", "ops"]

_TOL = 1e-12

Array = Union[np.ndarray, torch.Tensor]


class Ops:
    """The array functions the projections and :class:`~torchppm.socp.ProjectionADMM` use,
    for one array library (``"numpy"`` or ``"torch"``); elementwise arithmetic and comparisons
    are the arrays' own operators.

    >>> ops(np.zeros(2)).name, ops(torch.zeros(2)).name
    ('numpy', 'torch')
    >>> float(ops(np.ones(3)).clip(np.arange(3.0), 0.5, 1.5).sum())
    3.0
    """

    def __init__(self, name: str) -> None:
        self.name = name
        t = name == "torch"
        self.where = torch.where if t else np.where
        self.hypot = torch.hypot if t else np.hypot
        self.sqrt = torch.sqrt if t else np.sqrt
        self.abs = torch.abs if t else np.abs
        self.acos = torch.acos if t else np.arccos
        self.cos = torch.cos if t else np.cos
        self.isfinite = torch.isfinite if t else np.isfinite
        self.maximum = torch.maximum if t else np.maximum
        self.cbrt = (lambda x: x ** (1.0 / 3.0)) if t else np.cbrt      # of non-negative values
        self.zeros_like = torch.zeros_like if t else np.zeros_like
        self.full_like = torch.full_like if t else np.full_like

    def clip(self, x: Array, lo: Any = None, hi: Any = None) -> Array:
        if self.name == "torch":
            return x.clamp(lo, hi)
        if lo is not None:                      # the ufuncs: np.clip's wrapper costs more than the work here
            x = np.maximum(x, lo)
        return x if hi is None else np.minimum(x, hi)

    def stack(self, xs: Any, axis: int = -1) -> Array:
        return torch.stack(xs, axis) if self.name == "torch" else np.stack(xs, axis)

    def cat(self, xs: Any, axis: int = -1) -> Array:
        return torch.cat(xs, axis) if self.name == "torch" else np.concatenate(xs, axis)

    def amax(self, x: Array, axis: Any) -> Array:
        return x.amax(dim=axis) if self.name == "torch" else x.max(axis=axis)

    def norm(self, x: Array, axis: int) -> Array:
        return torch.linalg.vector_norm(x, dim=axis) if self.name == "torch" else np.linalg.norm(x, axis=axis)

    def argmin_take(self, dist: Array, *cands: Array):
        """Per row (last axis) the entries of ``cands`` where ``dist`` is smallest."""
        if self.name == "torch":
            k = dist.argmin(dim=-1, keepdim=True)
            return tuple(c.gather(-1, k)[..., 0] for c in cands)
        k = dist.argmin(axis=-1).ravel()
        rows = np.arange(k.size)
        return tuple(c.reshape(k.size, -1)[rows, k].reshape(dist.shape[:-1]) for c in cands)

    def constant(self, values: Any, like: Array) -> Array:
        """``values`` as an array of ``like``'s dtype (and device)."""
        return like.new_tensor(values) if self.name == "torch" else np.asarray(values, dtype=like.dtype)

    def nonzero(self, mask: Array) -> Array:
        """Indices of the true entries of a 1D ``mask``."""
        return mask.nonzero()[:, 0] if self.name == "torch" else np.flatnonzero(mask)


_OPS = {"numpy": Ops("numpy"), "torch": Ops("torch")}


def ops(x: Array) -> Ops:
    """The :class:`Ops` of ``x``'s array library.

    >>> ops(torch.ones(1)).name
    'torch'
    """
    return _OPS["torch" if isinstance(x, torch.Tensor) else "numpy"]


def to_frame(g: Array, d: Array) -> Array:
    """Frame coordinates ``y = (alpha, beta, A_1, A_2): (..., 4)`` of lifted gradients
    ``g: (..., 4)`` at unit frames ``d: (..., 2)``: ``J_S = alpha d + beta d_perp`` (eq. 19).

    >>> to_frame(torch.tensor([[2.0, 0.0, 0.0, 1.0]]), torch.tensor([[0.0, 1.0]])).tolist()  # diag(2, 1)
    [[0.0, -1.5, 0.5, 0.0]]
    """
    S1, S2 = 0.5 * (g[..., 0] + g[..., 3]), 0.5 * (g[..., 1] - g[..., 2])   # eq. (19)
    d1, d2 = d[..., 0], d[..., 1]
    return ops(g).stack([S1 * d1 + S2 * d2, S2 * d1 - S1 * d2,
                         0.5 * (g[..., 0] - g[..., 3]), 0.5 * (g[..., 1] + g[..., 2])], -1)


def from_frame(y: Array, d: Array) -> Array:
    """Inverse of :func:`to_frame`: ``y: (..., 4)``, ``d: (..., 2)`` -> ``g: (..., 4)``.

    >>> d = torch.tensor([[0.6, 0.8]])
    >>> g = torch.tensor([[1.0, 2.0, 3.0, 4.0]])
    >>> torch.allclose(from_frame(to_frame(g, d), d), g)
    True
    """
    a, b, A1, A2 = y[..., 0], y[..., 1], y[..., 2], y[..., 3]
    d1, d2 = d[..., 0], d[..., 1]
    S1, S2 = a * d1 - b * d2, a * d2 + b * d1
    return ops(y).stack([S1 + A1, S2 + A2, A2 - S2, S1 - A1], -1)


def _closest(xp: Ops, a, b, r, A, B, R, feasible):
    """Among the candidates ``A, B, R: (..., c)`` (``feasible`` ones) the one closest to ``(a, b, r)``."""
    dist = (A - a[..., None]) ** 2 + (B - b[..., None]) ** 2 + (R - r[..., None]) ** 2
    return xp.argmin_take(xp.where(feasible, dist, math.inf), A, B, R)


def _iso_keeps(a, r, s, K: float):
    """The tests of :func:`_iso` that keep ``(alpha, rho)`` as it is, at ``s = |(alpha, beta)|``:
    within ``s + rho <= K`` and within ``alpha - rho >= 1/K`` (to the projection's tolerance)."""
    tol = _TOL * max(1.0, K)
    return s + r <= K + tol, a - r >= 1.0 / K - tol


def _conf_inside(a, r, K: float, delta: float):
    """Whether ``(alpha, rho)`` lies in the set of :func:`_conf` (which then keeps it)."""
    kk = (K - 1.0) / (K + 1.0)
    return (r <= kk * a) & (r <= a - delta)


def _conf(xp: Ops, a, b, r, K: float, delta: float):
    """Projection of ``(alpha, rho)`` onto ``{0 <= rho <= kk alpha, rho <= alpha - delta}`` (28a, b)."""
    kk = (K - 1.0) / (K + 1.0)
    a1 = delta / (1.0 - kk)                                   # where the two lines meet
    inside = _conf_inside(a, r, K, delta)
    # the ray rho = 0 (alpha >= delta), the segment rho = alpha - delta (delta <= alpha <= a1),
    # the ray rho = kk alpha (alpha >= a1): every piece is feasible, the closest wins
    A = xp.stack([xp.clip(a, delta), xp.clip(delta + 0.5 * (a - delta + r), delta, a1),
                  xp.clip((a + kk * r) / (1.0 + kk * kk), a1)], -1)
    R = xp.stack([xp.zeros_like(r), A[..., 1] - delta, kk * A[..., 2]], -1)
    ap, rp = xp.argmin_take((A - a[..., None]) ** 2 + (R - r[..., None]) ** 2, A, R)
    return xp.where(inside, a, ap), b, xp.where(inside, r, rp)


def _cubic_roots(xp: Ops, p, q):
    """Real roots of ``w^3 + p w + q = 0`` (``q <= 0``) for 1D ``p, q``: ``(n, 1)`` if every
    cubic has one, else ``(n, 3)`` with NaN where fewer exist (the trigonometric form is
    evaluated only where there are three)."""
    p3 = p / 3.0
    disc = (0.5 * q) ** 2 + p3 ** 3
    # one real root (Cardano, written without cancellation for q <= 0)
    A = xp.cbrt(xp.clip(-0.5 * q + xp.sqrt(xp.clip(disc, 0.0)), 0.0))
    A2 = A * A
    denom = A2 + p3 + p3 * p3 / xp.where(A > 0, A2, 1.0)
    w = xp.where(A > 0, -q / xp.where(denom > 0, denom, 1.0), 0.0)
    W = w[..., None]
    three = disc < 0
    if bool(three.any()):   # three real roots (trigonometric form; here p < 0)
        i = xp.nonzero(three)
        nan = xp.full_like(w, math.nan)
        W = xp.stack([w, nan, nan], -1)
        mp = -p3[i]
        arg = (-0.5 * q[i]) / (mp * xp.sqrt(mp))
        th = xp.acos(xp.clip(arg, -1.0, 1.0))[..., None] / 3.0 - xp.constant([0.0, 2.0 * math.pi / 3.0,
                                                                              4.0 * math.pi / 3.0], p)
        W[i] = 2.0 * xp.sqrt(mp)[..., None] * xp.cos(th)
    pp, qq = p[..., None], q[..., None]
    for _ in range(2):  # Newton polish
        fp = 3.0 * W * W + pp
        ok = xp.abs(fp) > 1e-300
        W = xp.where(ok, W - (W * W * W + pp * W + qq) / xp.where(ok, fp, 1.0), W)
    return W


def _both(xp: Ops, a, b, r, s, K: float):
    """The projection where it lies on both boundaries (or on ``rho = 0``): the closest of the
    curve points and the projection onto the face ``rho = 0`` (see the module doc); 1D inputs."""
    iK, c = 1.0 / K, K + 1.0 / K
    bm = math.sqrt(max(K * K - iK * iK, 0.0))
    sb = xp.where(b >= 0, 1.0, -1.0)
    W = _cubic_roots(xp, c * (a + iK + r), -c * c * xp.abs(b))
    aw = (c * c - W * W) / (2.0 * c)             # the curve: alpha, |beta| = w, rho = alpha - 1/K
    t = xp.clip(K / xp.clip(s, K), None, 1.0)    # face: (alpha, beta) onto {|.| <= K, alpha >= 1/K}
    on_arc = a * t >= iK
    af = xp.where(on_arc, a * t, iK)
    bf = xp.where(on_arc, b * t, xp.clip(b, -bm, bm))
    tol = _TOL * max(1.0, K)
    if W.shape[-1] == 1:    # one curve point: it or the face point, whichever is feasible and closer
        aw, bw = aw[..., 0], sb * W[..., 0]
        rw = aw - iK
        closer = (aw - a) ** 2 + (bw - b) ** 2 + (rw - r) ** 2 <= (af - a) ** 2 + (bf - b) ** 2 + r * r
        use = closer & (rw >= -tol)
        return xp.where(use, aw, af), xp.where(use, bw, bf), xp.where(use, rw, 0.0)
    A = xp.cat([aw, af[..., None]], -1)
    B = xp.cat([sb[..., None] * W, bf[..., None]], -1)
    R = xp.cat([aw - iK, xp.zeros_like(af)[..., None]], -1)
    feas = (R >= -tol) & xp.isfinite(A)
    return _closest(xp, a, b, r, A, B, R, feas)


def _iso(xp: Ops, a, b, r, K: float):
    """Projection of ``(alpha, beta, rho)`` onto ``{rho + |(alpha, beta)| <= K, rho - alpha <= -1/K, rho >= 0}``."""
    iK = 1.0 / K
    tol = _TOL * max(1.0, K)
    s = xp.hypot(a, b)
    keep_a, keep_b = _iso_keeps(a, r, s, K)
    # P_A: the triangle {s + rho <= K, s, rho >= 0} in (s, rho), the direction of (alpha, beta) kept
    s1 = xp.clip((s - r + K) * 0.5, 0.0, K)
    f1 = s1 / xp.clip(s, 1e-300)
    a1, b1, r1 = a * f1, b * f1, K - s1
    use_a = (a1 - r1 >= iK - tol) & ~keep_a
    # P_B: the wedge {alpha - rho >= 1/K, rho >= 0} in (alpha, rho), beta kept
    r2 = xp.clip((a + r - iK) * 0.5, 0.0)
    a2 = r2 + iK
    use_b = (r2 + xp.hypot(a2, b) <= K + tol) & ~keep_b
    a_ = xp.where(use_a, a1, xp.where(use_b, a2, a))
    b_ = xp.where(use_a, b1, b)
    r_ = xp.where(use_a, r1, xp.where(use_b, r2, r))
    rest = ~((keep_a & keep_b) | use_a | use_b)
    if bool(rest.any()):   # on both boundaries: only these points pay for the cubic
        i = xp.nonzero(rest.reshape(-1))
        a_, b_, r_ = a_.reshape(-1), b_.reshape(-1), r_.reshape(-1)
        a_[i], b_[i], r_[i] = _both(xp, a.reshape(-1)[i], b.reshape(-1)[i], r.reshape(-1)[i], s.reshape(-1)[i], K)
        a_, b_, r_ = a_.reshape(a.shape), b_.reshape(a.shape), r_.reshape(a.shape)
    return a_, b_, xp.clip(r_, 0.0)


def project_frame_set(y: Array, kind: str, K: float, delta: float) -> Array:
    """Euclidean projection onto the per-point sets in frame coordinates (see the module doc).

    Args:
        y: ``(..., 4)`` ``(alpha, beta, A_1, A_2)`` per point (:func:`to_frame`), a torch
            tensor or a numpy array.
        kind: ``"iso"`` or ``"conf"``; K: the bound; delta: the conformal lower bound (28b).
    Returns:
        ``(..., 4)`` the closest point of the set (same type, dtype and device as ``y``).

    >>> y = torch.tensor([[2.0, 0.0, 1.0, 0.0], [1.0, 0.0, 0.0, 0.0]], dtype=torch.float64)
    >>> project_frame_set(y, "iso", 2.0, 0.1).tolist()  # diag(3, 1) becomes diag(2, 1); the identity stays
    [[1.5, 0.0, 0.5, 0.0], [1.0, 0.0, 0.0, 0.0]]
    >>> project_frame_set(y.numpy(), "iso", 2.0, 0.1).tolist() == _
    True
    """
    xp = ops(y)
    if xp.name == "numpy" and y.size:
        # the points inside their set are returned as they are: only the others are projected
        # (the same operations on fewer entries; inside the ADMM iterations most points are inside)
        flat = y.reshape(-1, 4)
        out = ~_inside(flat, kind, float(K), float(delta))
        res = flat.copy()
        if out.any():
            i = np.flatnonzero(out)
            res[i] = _project(xp, flat[i], kind, float(K), float(delta))
        return res.reshape(y.shape)
    return _project(xp, y, kind, float(K), float(delta))


def _inside(y: np.ndarray, kind: str, K: float, delta: float) -> np.ndarray:
    """Per row of ``y: (n, 4)`` whether :func:`_project` leaves it as it is (the tests of
    :func:`_iso` and :func:`_conf` that keep a point)."""
    a, r = y[:, 0], np.hypot(y[:, 2], y[:, 3])
    if kind == "iso":
        keep_a, keep_b = _iso_keeps(a, r, np.hypot(a, y[:, 1]), K)
        return keep_a & keep_b
    return _conf_inside(a, r, K, delta)


def _project(xp: Ops, y: Array, kind: str, K: float, delta: float) -> Array:
    """:func:`project_frame_set` on every row of ``y: (..., 4)``."""
    a, b, A1, A2 = y[..., 0], y[..., 1], y[..., 2], y[..., 3]
    r = xp.hypot(A1, A2)
    if kind == "iso":
        a_, b_, r_ = _iso(xp, a, b, r, K)
    else:
        a_, b_, r_ = _conf(xp, a, b, r, K, delta)
    f = r_ / xp.clip(r, 1e-300)     # J_A's direction kept (rho = 0 stays 0)
    return xp.stack([a_, b_, A1 * f, A2 * f], -1)


def bound_violation(kind: str, K: float, delta: float, ns: Array, na: Array, dS: Array) -> Array:
    """The bound (eqs. 23 + 26, or 28) with the auxiliaries eliminated, per point: from
    ``|J_S|``, ``|J_A|`` and ``J_S . d`` (arrays of one shape) -> positive outside, ``<= 0``
    inside. The one formula of :func:`frame_violation` and
    :func:`~torchppm.socp.assembly.point_violations`.

    >>> bound_violation("iso", 2.0, 0.1, np.array([1.0, 3.0]), np.zeros(2), np.array([1.0, 3.0])).tolist()
    [-0.5, 1.0]
    """
    xp = ops(ns)
    if kind == "iso":
        return xp.maximum(ns + na - K, 1.0 / K - (dS - na))
    return xp.maximum(na - (K - 1.0) / (K + 1.0) * dS, na - dS + delta)


def frame_violation(y: Array, kind: str, K: float, delta: float) -> Array:
    """Violation per point ``(..., m)`` of the bound (eqs. 23 + 26, or 28) at frame coordinates
    ``y: (..., m, 4)`` = ``(alpha, beta, J_A)`` (:func:`to_frame`; ``alpha = J_S . d``,
    ``|J_S| = |(alpha, beta)|``): positive outside, ``<= 0`` inside.

    >>> frame_violation(np.array([[1.0, 0.0, 0.0, 0.0], [3.0, 0.0, 0.0, 0.0]]), "iso", 2.0, 0.1).tolist()
    [-0.5, 1.0]
    """
    xp = ops(y)
    a, b = y[..., 0], y[..., 1]
    return bound_violation(kind, K, delta, xp.hypot(a, b), xp.hypot(y[..., 2], y[..., 3]), a)


def project_distortion_set(g: torch.Tensor, d: torch.Tensor, kind: str, K: float, delta: float) -> torch.Tensor:
    """Euclidean projection of lifted gradients onto the per-point sets (see the module doc).

    Args:
        g: ``(..., 4)`` ``(u_x, u_y, v_x, v_y)`` per point; d: ``(..., 2)`` unit frames.
        kind: ``"iso"`` or ``"conf"``; K: the bound; delta: the conformal lower bound (28b).
    Returns:
        ``(..., 4)`` the closest point of the set (same dtype and device as ``g``).

    >>> g = torch.tensor([[3.0, 0.0, 0.0, 1.0], [1.0, 0.0, 0.0, 1.0]], dtype=torch.float64)
    >>> d = torch.tensor([[1.0, 0.0], [1.0, 0.0]], dtype=torch.float64)
    >>> project_distortion_set(g, d, "iso", 2.0, 0.1).tolist()  # a stretch by 3 becomes 2, the identity stays
    [[2.0, 0.0, 0.0, 1.0], [1.0, 0.0, 0.0, 1.0]]
    """
    return from_frame(project_frame_set(to_frame(g, d), kind, K, delta), d)
