"""Closed-form Euclidean projections onto the per-point distortion sets of the cone program.

At a constrained point with unit frame ``d`` the lifted gradient ``g = (u_x, u_y, v_x, v_y)``
must lie in

* ``kind="iso"``: ``{ |J_S| + |J_A| <= K,  J_S . d - |J_A| >= 1/K }`` -- (23a-c) with (26),
  the auxiliaries ``t_i, s_i`` of the assembly eliminated (``Sigma <= K``, ``sigma >= 1/K``,
  ``det J > 0``);
* ``kind="conf"``: ``{ |J_A| <= (K-1)/(K+1) J_S . d,  |J_A| <= J_S . d - delta }`` -- (28a, b),

with ``J_S``, ``J_A`` of eq. (19). ``g -> (J_S, J_A)`` is ``1/sqrt(2)`` times an orthogonal
map, so the projection in ``g`` is the projection in ``(J_S, J_A)`` mapped back. Both sets
depend on ``J_A`` only through ``rho = |J_A|`` (its direction is kept), and write ``J_S`` in
the frame, ``J_S = alpha d + beta d_perp``:

* conf: ``beta`` is free and ``(alpha, rho)`` is projected onto a polygon with two vertices
  (the closest of the three boundary pieces);
* iso: ``(alpha, beta, rho)`` is projected onto the intersection of the second-order cone
  ``rho + |(alpha, beta)| <= K`` (a size-3 cone in ``(K - rho, J_S)``, closed-form projection),
  the half-space ``rho - alpha <= -1/K`` of (26) and ``rho >= 0``. The projection is the
  closest feasible point among the stationary points of every active set: each face in
  closed form, the curve where cone and half-space meet through the roots of the depressed
  cubic ``w^3 + c (alpha + 1/K + rho) w - c^2 |beta| = 0`` (``c = K + 1/K``, ``w = |beta|`` on
  the curve).

Everything is vectorised over leading dimensions and runs on any device.
"""
from __future__ import annotations

import math

import torch

__all__ = ["project_distortion_set"]

_TOL = 1e-12


def _to_frame(g: torch.Tensor, d: torch.Tensor):
    """``g: (..., 4)``, ``d: (..., 2)`` -> ``alpha, beta, rho`` and the unit direction of ``J_A``."""
    S1, S2 = 0.5 * (g[..., 0] + g[..., 3]), 0.5 * (g[..., 1] - g[..., 2])   # eq. (19)
    A1, A2 = 0.5 * (g[..., 0] - g[..., 3]), 0.5 * (g[..., 1] + g[..., 2])
    d1, d2 = d[..., 0], d[..., 1]
    alpha, beta = S1 * d1 + S2 * d2, -S1 * d2 + S2 * d1
    rho = torch.sqrt(A1 * A1 + A2 * A2)
    pos = rho > 0
    safe = torch.where(pos, rho, torch.ones_like(rho))
    e1 = torch.where(pos, A1 / safe, torch.ones_like(rho))
    e2 = torch.where(pos, A2 / safe, torch.zeros_like(rho))
    return alpha, beta, rho, e1, e2


def _from_frame(alpha, beta, rho, e1, e2, d: torch.Tensor) -> torch.Tensor:
    d1, d2 = d[..., 0], d[..., 1]
    S1, S2 = alpha * d1 - beta * d2, alpha * d2 + beta * d1
    A1, A2 = rho * e1, rho * e2
    return torch.stack([S1 + A1, S2 + A2, A2 - S2, S1 - A1], dim=-1)


def _pick(a: torch.Tensor, b: torch.Tensor, r: torch.Tensor, av, bv, rv, feasible: torch.Tensor):
    """The feasible candidate (last dim) closest to ``(av, bv, rv)``."""
    dist = (a - av[..., None]) ** 2 + (b - bv[..., None]) ** 2 + (r - rv[..., None]) ** 2
    dist = torch.where(feasible, dist, torch.full_like(dist, math.inf))
    k = dist.argmin(dim=-1, keepdim=True)
    return a.gather(-1, k)[..., 0], b.gather(-1, k)[..., 0], r.gather(-1, k)[..., 0]


def _conf(alpha, beta, rho, K: float, delta: float):
    """Projection of ``(alpha, rho)`` onto ``{0 <= rho <= kk alpha, rho <= alpha - delta}`` (28a, b)."""
    kk = (K - 1.0) / (K + 1.0)
    a1 = delta / (1.0 - kk)                                   # where the two lines meet
    inside = (rho <= kk * alpha) & (rho <= alpha - delta)
    # ray rho = 0, alpha >= delta
    a_0, r_0 = torch.clamp(alpha, min=delta), torch.zeros_like(rho)
    # segment rho = alpha - delta, delta <= alpha <= a1
    a_1 = torch.clamp(delta + 0.5 * (alpha - delta + rho), min=delta, max=a1)
    r_1 = a_1 - delta
    # ray rho = kk alpha, alpha >= a1
    a_2 = torch.clamp((alpha + kk * rho) / (1.0 + kk * kk), min=a1)
    r_2 = kk * a_2
    A = torch.stack([alpha, a_0, a_1, a_2], -1)
    R = torch.stack([rho, r_0, r_1, r_2], -1)
    feas = torch.stack([inside, torch.ones_like(inside), torch.ones_like(inside), torch.ones_like(inside)], -1)
    a, _, r = _pick(A, torch.zeros_like(A), R, alpha, torch.zeros_like(alpha), rho, feas)
    return a, beta, r


def _cubic_roots(p: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    """Real roots of ``w^3 + p w + q = 0`` (``q <= 0``) as ``(..., 3)``, NaN where fewer exist."""
    disc = (0.5 * q) ** 2 + (p / 3.0) ** 3
    one = disc >= 0
    sq = torch.sqrt(torch.clamp(disc, min=0.0))
    A = torch.pow(torch.clamp(-0.5 * q + sq, min=0.0), 1.0 / 3.0)
    denom = A * A + p / 3.0 + (p / 3.0) ** 2 / torch.where(A > 0, A * A, torch.ones_like(A))
    w_one = torch.where(A > 0, -q / torch.where(denom > 0, denom, torch.ones_like(denom)), torch.zeros_like(A))
    mp = torch.clamp(-p / 3.0, min=0.0)
    m = 2.0 * torch.sqrt(mp)
    arg = torch.where(mp > 0, (-0.5 * q) / torch.where(mp > 0, mp * torch.sqrt(mp), torch.ones_like(mp)),
                      torch.zeros_like(mp))
    th = torch.acos(torch.clamp(arg, -1.0, 1.0)) / 3.0
    nan = torch.full_like(p, math.nan)
    roots = [torch.where(one, w_one, m * torch.cos(th)),
             torch.where(one, nan, m * torch.cos(th - 2.0 * math.pi / 3.0)),
             torch.where(one, nan, m * torch.cos(th - 4.0 * math.pi / 3.0))]
    W = torch.stack(roots, -1)
    for _ in range(2):  # Newton polish
        f = W ** 3 + p[..., None] * W + q[..., None]
        fp = 3.0 * W * W + p[..., None]
        W = torch.where(fp.abs() > 1e-300, W - f / torch.where(fp.abs() > 1e-300, fp, torch.ones_like(fp)), W)
    return W


def _iso(alpha, beta, rho, K: float):
    """Projection of ``(alpha, beta, rho)`` onto ``{rho + |(alpha, beta)| <= K, rho - alpha <= -1/K, rho >= 0}``."""
    iK, c = 1.0 / K, K + 1.0 / K
    r = torch.sqrt(alpha * alpha + beta * beta)
    rs = torch.where(r > 0, r, torch.ones_like(r))
    ua = torch.where(r > 0, alpha / rs, torch.ones_like(r))   # direction of J_S in the frame
    ub = torch.where(r > 0, beta / rs, torch.zeros_like(r))
    sb = torch.where(beta >= 0, torch.ones_like(beta), -torch.ones_like(beta))
    zero = torch.zeros_like(rho)
    cand_a, cand_b, cand_r = [alpha], [beta], [rho]
    # cone (23a+c): project (t, J_S) with t = K - rho onto |J_S| <= t
    t = K - rho
    tc = torch.where(r <= t, t, torch.where(r <= -t, zero, 0.5 * (t + r)))
    sc = torch.where(r <= t, r, tc)
    cand_a.append(sc * ua), cand_b.append(sc * ub), cand_r.append(K - tc)
    # half-space (26): rho - alpha <= -1/K
    lam = torch.clamp(0.5 * (rho - alpha + iK), min=0.0)
    cand_a.append(alpha + lam), cand_b.append(beta), cand_r.append(rho - lam)
    # rho >= 0 alone, with the cone, with the half-space, with both
    cand_a += [alpha, K * ua, torch.full_like(alpha, iK), torch.full_like(alpha, iK)]
    cand_b += [beta, K * ub, beta, sb * math.sqrt(max(K * K - iK * iK, 0.0))]
    cand_r += [zero, zero, zero, zero]
    # the curve where cone and half-space meet: alpha = (c^2 - w^2) / (2c), |beta| = w
    W = _cubic_roots(c * (alpha + iK + rho), -c * c * beta.abs())
    aw = (c * c - W * W) / (2.0 * c)
    A = torch.cat([torch.stack(cand_a, -1), aw], -1)
    B = torch.cat([torch.stack(cand_b, -1), sb[..., None] * W], -1)
    R = torch.cat([torch.stack(cand_r, -1), aw - iK], -1)
    tol = _TOL * max(1.0, K)
    feas = (R >= -tol) & (R + torch.sqrt(A * A + B * B) <= K + tol) & (R - A <= -iK + tol) & (W.new_ones(()) > 0)
    feas = feas & torch.isfinite(A) & torch.isfinite(B)
    a, b, rr = _pick(A, B, R, alpha, beta, rho, feas)
    return a, b, torch.clamp(rr, min=0.0)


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
    alpha, beta, rho, e1, e2 = _to_frame(g, d)
    if kind == "iso":
        a, b, r = _iso(alpha, beta, rho, float(K))
    else:
        a, b, r = _conf(alpha, beta, rho, float(K), float(delta))
    return _from_frame(a, b, r, e1, e2, d)
