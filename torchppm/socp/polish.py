"""The polish of an ADMM solve (:class:`~torchppm.socp.ProjectionADMM`): the equality-constrained
KKT solve on the boundary pieces of an iterate (OSQP-style polishing, a sequential QP over the
pieces of the point sets, Newton steps from its second solve), :func:`pieces`, those pieces'
values and gradients, and :func:`curvature`, their multiplier-weighted Hessians.

>>> import numpy as np
>>> c, n, apex = pieces(np.array([[1.0, 0.0, 0.5, 0.0]]), "iso", 2.0, 0.1)
>>> c.round(3).tolist(), bool(apex[0])   # |(1, 0)| + |(0.5, 0)| - 2, 1/2 - 1 + 0.5
([[-0.5, 0.0]], False)
"""
from __future__ import annotations

import logging
import math
from typing import Any, Optional

import numpy as np
import scipy.sparse as sp
from scipy.linalg import lapack

from .admm_parts import _BAND_FRACTION, XUpdate
from .cones import frame_violation, project_frame_set

__all__ = ["Polish", "pieces"]

log = logging.getLogger(__name__)

#: the polish keeps ``W^-1`` densely up to this size
_DENSE_INVERSE = 600
#: the polish starts from the pieces whose point has a dual above this fraction of the largest
_POLISH_DUAL = 1e-2
#: the polish gives up when, from its second solve on, more than this fraction of its pieces are
#: wrong (negative multipliers plus violated points): on 600 polishes of the bundled ``swirl``
#: registration (K = 2 and 3) no successful one had that many, while cold random problems
#: (``benchmarks/solver.py``) went on for all 10 solves without an answer
_POLISH_UNSETTLED = 0.5
#: ... and at its first solve when it has at least ``_FIRST_PIECES`` pieces and more wrong ones
#: than pieces: of 405 polishes (replayed ADMM solves of the bundled ``swirl`` at K=2 and
#: ``misaligned`` at K=1.2, of six generated bound-heavy pairs at K=1.1 and twelve at K=1.5) the
#: 79 that succeeded had at most 2 wrong per piece at their first solve where they had 7 pieces
#: or fewer, at most 1 with more; 223 failures stop there instead of a solve or more later
_FIRST_UNSETTLED, _FIRST_PIECES = 1.0, 16
#: the polish declines an iterate with more than this many pieces on the boundary: of the
#: polishes of the bundled pairs registered at K = 1.05, 1.1, 1.2, 1.5, 2 and 3, of 12 generated
#: bound-heavy pairs (NCC and MI) at K = 1.1 and 1.2 and of ``benchmarks/solver.py``'s projections
#: none that succeeded had more than 50 (at 361 functions: 9), while the 155 with more than 64 on
#: the generated pairs at K = 1.1 failed at their first KKT solve, 0.65 s of the 12 registrations
#: (the dense Schur complement of hundreds of pieces: 4-11 ms a solve; the answers the same, a
#: failed polish leaves the iterates alone). Where one would succeed, the iterations are faster:
#: a uniform shear on a 19 x 19 grid at K = 1.3 (128 pieces) polished at once in 12 ms, 7 ms by
#: its 15 iterations
_MAX_PIECES = 64
#: ... and, at the polish after an ADMM solve's first iteration (a cold start, or a warm start not
#: polished on its own pieces), more than this many: its pieces are a first guess. None of those
#: that succeeded had more than 9 (the bundled pairs at K = 1.05-3: 19 of 72, 39 failures above
#: 16; the generated pairs at K = 1.1 and 1.5: 12 of 42 with at most 4, 23 failures above 16;
#: ``benchmarks/solver.py``'s cold projections: 6 of 20 with at most 1, 12 failures above 16;
#: the uniform shear above polished after one iteration with its 128 pieces, slower than its
#: iterations)
_FIRST_ITERATION_PIECES = 16
#: the solves after the first carry the curvature of the active pieces, weighted by the last
#: solve's multipliers (:func:`curvature`): a Newton step of the SQP instead of the linearisation
#: alone, whose rounds stalled or diverged where the multipliers are large against ``W`` (the
#: step between linearisations shrank by less than half, or grew). ``benchmarks/solver.py``'s
#: projections (256 functions, 400 points, 4 seeds at each amplitude, the piece limits lifted):
#: 5 of 20 polished before, 18 after, at amplitudes 0.03-0.08, the same objectives (relative to
#: Clarabel's within 1e-3 as before). ``False``: the linearisation alone
_CURVATURE = True
#: an active piece at ``J_A = 0`` (the apex of ``|J_A|``'s cone, where it has no gradient; a
#: projection that clips ``|J_A|`` to 0 lands there) holds ``J_A = 0`` by two equality rows, and
#: leaves the apex along the multiplier of those rows when that exceeds the pieces' (the dual
#: cone of ``|J_A|``). ``False``: such an iterate is left to the iterations, as before
_APEX = True


def pieces(z: np.ndarray, kind: str, K: float, delta: float):
    """The two constraint functions of each point's set at frame coordinates ``z: (m, 4)`` and
    their gradients: ``c (m, 2)``, ``n (m, 2, 4)`` (iso: ``|(alpha, beta)| + |J_A| - K`` (23a+c),
    ``1/K - alpha + |J_A|`` (26); conf: ``|J_A| - k alpha``, ``|J_A| - alpha + delta`` (28a, b)),
    and ``apex (m,)``: ``J_A = 0``, where the gradients do not exist."""
    a, b, A1, A2 = z[:, 0], z[:, 1], z[:, 2], z[:, 3]
    r = np.hypot(A1, A2)
    apex = r <= 1e-12
    ir = 1.0 / np.where(apex, 1.0, r)
    n = np.zeros((len(z), 2, 4))
    n[:, :, 2], n[:, :, 3] = (A1 * ir)[:, None], (A2 * ir)[:, None]
    if kind == "iso":
        s = np.hypot(a, b)
        i_s = 1.0 / np.where(s > 0, s, 1.0)
        c = np.stack([s + r - K, 1.0 / K - a + r], 1)
        n[:, 0, 0], n[:, 0, 1], n[:, 1, 0] = a * i_s, b * i_s, -1.0
    else:
        kk = (K - 1.0) / (K + 1.0)
        c = np.stack([r - kk * a, r - a + delta], 1)
        n[:, 0, 0], n[:, 1, 0] = -kk, -1.0
    return c, n, apex


def curvature(z: np.ndarray, kind: str, nu: np.ndarray):
    """The curvature of the pieces of :func:`pieces` at ``z: (m, 4)`` weighted by their multipliers
    ``nu: (m, 2)`` (``>= 0``), as rank-one terms: the Hessian of ``|v|`` for a 2-vector ``v`` is
    ``t t^T / |v|`` with ``t`` the unit normal of ``v``, so ``sum_a nu_a hess c_a(z)`` is
    ``sum_l kappa_l t_l t_l^T`` over the rows ``l`` (point ``idx_l``, unit direction ``t_l: (4,)``
    in frame coordinates): ``(alpha, beta)`` of iso piece 0 (weight ``nu_0 / |(alpha, beta)|``) and
    ``J_A`` of both pieces (``(nu_0 + nu_1) / |J_A|``). Returns ``idx (l,)``, ``t (l, 4)``,
    ``kappa (l,)``."""
    a, b, A1, A2 = z[:, 0], z[:, 1], z[:, 2], z[:, 3]
    r = np.hypot(A1, A2)
    kA = np.where(r > 1e-12, (nu[:, 0] + nu[:, 1]) / np.where(r > 1e-12, r, 1.0), 0.0)
    tA = np.zeros((len(z), 4))
    tA[:, 2], tA[:, 3] = -A2 / np.where(r > 1e-12, r, 1.0), A1 / np.where(r > 1e-12, r, 1.0)
    ks, ts = [kA], [tA]
    if kind == "iso":
        s = np.hypot(a, b)
        kS = np.where(s > 1e-12, nu[:, 0] / np.where(s > 1e-12, s, 1.0), 0.0)
        tS = np.zeros((len(z), 4))
        tS[:, 0], tS[:, 1] = -b / np.where(s > 1e-12, s, 1.0), a / np.where(s > 1e-12, s, 1.0)
        ks.append(kS)
        ts.append(tS)
    kappa, t = np.concatenate(ks), np.concatenate(ts)
    idx = np.tile(np.arange(len(z)), len(ks))
    keep = kappa > 0
    return idx[keep], t[keep], kappa[keep]


class Polish:
    """The equality-constrained finish of an ADMM solve (OSQP-style polishing): with the pieces
    of the point sets an iterate has on its boundary (rows ``N`` of their linearisations at the
    iterate's ``z``, ``N x <= h``), solve the KKT system

        W x + N^T nu = r,   N x = h      (the objective ``1/2 x^T W x - r^T x``)

    through its Schur complement ``(N W^-1 N^T) nu = N W^-1 r - h`` (``W^-1`` by the host band
    or dense factor of ``W`` + a ``1e-12 trace / nc`` ridge, ``W`` block diagonal in ``u``,
    ``v``); from the second solve on ``W`` carries the pieces' curvature times the last
    multipliers (:func:`curvature`, as more rows of the Schur complement), and points at the apex
    ``J_A = 0`` two equality rows (:meth:`kkt`). Host numpy throughout (the pieces are few).

    >>> import torch
    >>> Polish(XUpdate(np.eye(3), "numpy", torch.device("cpu"))).band
    True
    """

    def __init__(self, lin: XUpdate) -> None:
        nc = self.nc = lin.nc
        ridge = 1e-12 * float(np.trace(lin.W)) / max(nc, 1)
        self.band = nc > 0 and lin.bw < max(8, _BAND_FRACTION * nc)
        if self.band:
            Wb = lin._Wband(lin.bw).copy()
            Wb[0] += ridge
            self.F, info = lapack.dpbtrf(Wb, lower=1)
        else:
            self.F, info = lapack.dpotrf(lin.W + ridge * np.eye(nc), lower=1, clean=0)
        self.ok = info == 0
        # W^-1 itself when it is small: the Schur complement is then sparse-times-dense products
        # (C order: scipy's sparse-times-dense product copies a Fortran-ordered operand, 1 MB per
        # product at nc = 361)
        self.Winv = np.ascontiguousarray(self._solve(np.eye(nc))) if self.ok and nc <= _DENSE_INVERSE else None

    def unconstrained(self, r: np.ndarray) -> np.ndarray:
        """``W^-1 r`` for ``r: (2, nc)`` -> ``(2 nc,)`` (``u`` then ``v``)."""
        return self._solve(r.T).T.reshape(-1)

    def _solve(self, R: np.ndarray) -> np.ndarray:
        """``W^-1 R`` for ``R: (nc, k)``."""
        return (lapack.dpbtrs if self.band else lapack.dpotrs)(self.F, R, lower=1)[0]

    def kkt(self, cols: np.ndarray, vals: np.ndarray, y0: np.ndarray, xu: np.ndarray, z: np.ndarray,
            act: np.ndarray, c: np.ndarray, n: np.ndarray, fix: Optional[np.ndarray] = None,
            curv: Optional[tuple] = None):
        """One KKT solve: the map's frame rows point by point, ``cols (m, k)`` and ``vals (m, 4,
        2k)`` (:func:`assemble`'s ``rows``), ``y0 (m, 4)``, ``xu (2 nc,)`` the unconstrained
        minimiser ``W^-1 r``, pieces ``act (m, 2)`` linearised at ``z (m, 4)`` with values ``c``
        and gradients ``n`` (:func:`pieces`); ``fix``: points held at ``J_A = 0`` (an active piece
        at the apex of its cone, where ``|J_A|`` has no gradient); ``curv``: :func:`curvature`'s
        rank-one terms at ``z`` (the last solve's multipliers times the pieces' Hessians), added
        to the objective as ``1/2 sum_l kappa_l (t_l^T (G x + y0 - z))^2`` (a Newton step of the
        SQP; ``None``: the linearisation alone). The rows of the system: the pieces' gradients,
        ``J_A = 0`` at ``fix`` and the curvature's directions, whose multipliers ``w_l = kappa_l
        t_l^T (G x + y0 - z)`` put ``1 / kappa_l`` on the Schur complement's diagonal.
        Returns ``(x (2 nc,), nu (na,), mu (len(fix), 2))`` (``mu``: the multipliers of ``J_A =
        0``) or ``None`` (a singular Schur complement)."""
        nc = self.nc
        pi, pj = np.nonzero(act)
        na = len(pi)
        if na == 0:
            return xu.copy(), np.zeros(0), np.zeros((0, 2))
        fix = np.zeros(0, np.int64) if fix is None else fix
        nf = len(fix)
        e = np.zeros((2 * nf, 4))
        e[:nf, 2] = e[nf:, 3] = 1.0
        rows_i, g = [pi, fix, fix], [n[pi, pj], e]
        h = [np.einsum("ak,ak->a", n[pi, pj], z[pi] - y0[pi]) - c[pi, pj], -y0[fix, 2], -y0[fix, 3]]
        nl = 0
        if curv is not None:
            ci, ct, kap = curv
            nl = len(ci)
            rows_i.append(ci)
            g.append(ct)
            h.append(np.einsum("ak,ak->a", ct, z[ci] - y0[ci]))
        rows_i, g, h = np.concatenate(rows_i), np.concatenate(g), np.concatenate(h)
        nr, k = len(rows_i), cols.shape[1]
        V = np.einsum("ar,arc->ac", g, vals[rows_i])                   # a row: sum_r g_r G[4 i + r]
        # (32-bit indices, as scipy keeps them: no check and copy of 64-bit ones per matrix)
        ptr, ci = np.arange(0, nr * k + 1, k, dtype=np.int32), cols[rows_i].ravel().astype(np.int32)
        # (sparse products: single-threaded, where a threaded BLAS on these small blocks competes with torch)
        Nu = sp.csr_matrix((V[:, :k].ravel(), ci, ptr), shape=(nr, nc))
        Nv = sp.csr_matrix((V[:, k:].ravel(), ci, ptr), shape=(nr, nc))
        if self.Winv is not None:                                       # W^-1 N^T (W symmetric)
            Yu, Yv = (Nu @ self.Winv).T, (Nv @ self.Winv).T
        else:
            Y = self._solve(np.concatenate([Nu.T.toarray(), Nv.T.toarray()], 1))
            Yu, Yv = Y[:, :nr], Y[:, nr:]
        Sc = Nu @ Yu + Nv @ Yv
        Sc = 0.5 * (Sc + Sc.T)
        Sc[np.diag_indices(nr)] += 1e-12 * max(float(np.trace(Sc)) / nr, 1e-300)
        if nl:
            Sc[np.arange(nr - nl, nr), np.arange(nr - nl, nr)] += 1.0 / kap
        Lc, info = lapack.dpotrf(Sc, lower=1, clean=0)
        if info != 0:
            return None
        nu = lapack.dpotrs(Lc, Nu @ xu[:nc] + Nv @ xu[nc:] - h, lower=1)[0]
        return xu - np.concatenate([Yu @ nu, Yv @ nu]), nu[:na], nu[na:na + 2 * nf].reshape(2, nf).T

    def apply(self, solver: Any, which: np.ndarray, D: dict, xu: list, z: Any, u: Any, rho: np.ndarray,
              points: Any, res: dict, done: np.ndarray, polished: np.ndarray, it: int) -> None:
        """:meth:`run` on the maps ``which`` of ``solver``'s batch from the iterate ``(z, u)``
        (``(B, m, 4)``, the solver's backend); an answer becomes the map's result (``res``, ``done``,
        ``polished`` updated in place, at iteration ``it``) with the scaled duals ``u = lambda / (rho
        e^2)`` of its multipliers (the next solve's warm start)."""
        nc = len(solver.fc)
        for b in np.nonzero(which)[0]:
            P = self.run(solver, D, b, xu[b], solver._host(z[b]), solver._host(u[b]), len(points[b]),
                         max_pieces=_FIRST_ITERATION_PIECES if it == 1 else _MAX_PIECES)
            if P is not None:
                lam = P[2] / (rho[b] * np.where(D["e2"][b] > 0, D["e2"][b], 1.0))[:, None]
                res["x"][b], res["z"][b] = solver._arr(P[0].reshape(2, nc)), solver._arr(P[1])
                res["u"][b] = solver._arr(lam)
                res["it"][b] = it
                done[b] = polished[b] = True

    def run(self, solver: Any, D: dict, b: int, xu: np.ndarray, z: np.ndarray, u: np.ndarray, mb: int,
            rounds: int = 10, max_pieces: int = _MAX_PIECES) -> Optional[tuple]:
        """The polish of map ``b`` of ``solver`` (a :class:`~torchppm.socp.ProjectionADMM`, data
        ``D`` of :func:`assemble` with host copies) from the pieces where its iterate ``(z, u)``
        (frame coordinates, ``(m, 4)``, host) lies on the boundary with a dual above
        ``_POLISH_DUAL`` of the largest: pieces with a negative multiplier leave (all of them
        while a point is violated, else the most negative one) and violated points' pieces
        enter, all linearised again at the projection of the answer (a sequential QP), for up
        to ``rounds`` solves. Returns ``(x (2 nc,), z (m, 4), lambda
        (m, 4))`` (``z`` the projection of the answer, ``lambda`` the multipliers in frame
        coordinates) once every multiplier is ``>= 0``, the true constraints hold at the points
        to half the acceptance tolerance and the answer lies within ``eps_prim`` of the points
        it was linearised at (the linearisation error is of second order in that distance);
        ``None`` when that does not happen (the violation grows tenfold over the last violated
        round, the linearisation does not contract, more than :data:`_POLISH_UNSETTLED` of the
        pieces are wrong from the second solve on or more than all of them at the first
        (:data:`_FIRST_UNSETTLED`), more than ``max_pieces`` pieces at the start (:meth:`apply`
        passes :data:`_MAX_PIECES` or, after the first iteration, :data:`_FIRST_ITERATION_PIECES`),
        more active pieces than the ``2 nc`` variables, or ``rounds``). From the second solve on,
        the pieces' curvature weighted by the last multipliers enters (:data:`_CURVATURE`); a
        point on an active piece at ``J_A = 0`` is held there and leaves along the multiplier of
        ``J_A = 0`` when that exceeds its pieces' (:data:`_APEX`)."""
        S, m, nc = solver.settings, len(z), self.nc
        if not self.ok or mb == 0:
            return None
        kind, K_in, d_in = solver.kind, solver.K_in, solver.delta_in
        cols, vals = D["rows"][0][b], D["rows"][1][b]
        y0 = D["y0_host"][b]
        tol = 1e-6 * max(1.0, solver.K)
        real = np.arange(m) < mb
        c, n, apex = pieces(z, kind, K_in, d_in)
        un = np.abs(u).max(1)
        act = (c >= -1e-9 * max(1.0, solver.K)) & ((un > _POLISH_DUAL * max(float(un.max()), 1e-300)) & real)[:, None]
        if int(act.sum()) > max_pieces:
            log.debug("polish: %d pieces on the boundary (more than %d)", int(act.sum()), max_pieces)
            return None
        prev = prev_step = math.inf
        curv = None
        for r in range(rounds):
            if int(act.sum()) > 2 * nc:
                # more active pieces than variables: their rows are dependent, the Schur complement
                # singular up to its ridge and its dense factor the cost (thousands of points on
                # the bound: 0.16 s a solve on a 7 x 7 grid); left to the iterations
                log.debug("polish: %d pieces for %d variables", int(act.sum()), 2 * nc)
                return None
            fix = np.flatnonzero(act.any(1) & apex) if _APEX else np.zeros(0, np.int64)
            if not _APEX and (act.any(1) & apex).any():   # J_A = 0 on an active piece: no gradient
                log.debug("polish: an active piece at J_A = 0")
                return None
            out = self.kkt(cols, vals, y0, xu, z, act, c, n, fix, curv)
            if out is None:
                log.debug("polish: singular Schur complement")
                return None
            x, nu, mu = out
            nu_pt = np.zeros((m, 2))
            nu_pt[np.nonzero(act)] = np.maximum(nu, 0.0)
            small = 1e-9 * max(float(np.abs(nu).max()) if nu.size else 0.0, 1e-300)
            # an apex point whose J_A = 0 needs more than its pieces' multipliers (outside the dual cone)
            mun = np.hypot(mu[:, 0], mu[:, 1])
            leave = mun > nu_pt[fix].sum(1) + small
            y = np.einsum("irc,ic->ir", vals, np.concatenate([x[:nc][cols], x[nc:][cols]], 1)) + y0
            neg = nu < -small
            viol = frame_violation(y, solver.kind, solver.K, solver.delta)
            bad = (viol > 0.5 * tol) & real
            pi, pj = np.nonzero(act)
            step = float(np.abs(y[pi] - z[pi]).max()) if pi.size else 0.0
            settled = not neg.any() and not bad.any() and not leave.any()
            if settled and step <= S.eps_prim:
                lam = np.zeros((m, 4))
                np.add.at(lam, pi, nu[:, None] * n[pi, pj])
                lam[fix, 2:] += mu
                return x, project_frame_set(y, kind, K_in, d_in), lam
            worst = float(viol[:mb].max())
            log.debug("polish: %d pieces, %d negative, %d points violated (max %.3g), step %.3g",
                      pi.size, int(neg.sum()), int(bad.sum()), worst, step)
            if worst > max(tol, 10.0 * prev):   # diverging: the pieces are not those of the answer
                log.debug("polish: diverging")
                return None
            if settled and step > 0.5 * prev_step:
                # the pieces are settled but the linearisation does not contract (the curvature of
                # the boundaries times the multipliers is not small against W): leave it to the iterations
                log.debug("polish: the linearisation does not contract")
                return None
            wrong = int(neg.sum()) + int(bad.sum()) + int(leave.sum())
            if (r >= 1 and wrong > _POLISH_UNSETTLED * pi.size) or \
                    (r == 0 and pi.size >= _FIRST_PIECES and wrong > _FIRST_UNSETTLED * pi.size):
                # a second linearisation that still has most pieces wrong, or a first with more wrong
                # pieces than pieces: far from the answer's pieces
                log.debug("polish: the pieces do not settle")
                return None
            # the growth test compares with the last violated round: the first violation after a
            # round within the bound (a piece left) is not a divergence
            prev = worst if worst > tol else prev
            prev_step = step if settled else math.inf
            if bad.any():
                act[pi[neg], pj[neg]] = False
            elif neg.any():
                # every point within the bound: only the piece with the most negative multiplier
                # leaves (a primal active-set step; dropping them all at once let their points
                # overshoot the bound, and the polish gave up: bundled swirl at K=2, 38 -> 45
                # polishes kept, 3843 -> 3093 ADMM iterations)
                j = int(np.argmin(nu))
                act[pi[j], pj[j]] = False
            act |= (pieces(y, kind, K_in, d_in)[0] > 0) & bad[:, None]   # violated points enter
            z = project_frame_set(y, kind, K_in, d_in)
            if leave.any():   # off the apex, along the multiplier of J_A = 0
                log.debug("polish: %d points leave J_A = 0", int(leave.sum()))
                z[fix[leave], 2:] = 1e-6 * mu[leave] / mun[leave, None]
            c, n, apex = pieces(z, kind, K_in, d_in)
            curv = curvature(z, kind, nu_pt) if _CURVATURE else None
        log.debug("polish: no answer in %d rounds", rounds)
        return None
