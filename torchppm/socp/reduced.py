"""The projection cone program solved exactly on a small reduced problem (working set + elimination).

The projection of :class:`torchppm.projection.Projector` is eq. (18) with only a proximity
objective,

    min_x  |x - x_hat|_M^2    s.t.   g_i = G_i x + g0_i  in  C_i,   i = 1..m

(``x``: the free rows of ``theta`` per component, ``M`` the L2 Gram matrix on them, SPD and
shared by ``u`` and ``v``; ``g_i = (u_x, u_y, v_x, v_y)(z_i)``; ``C_i`` the per-point cones of
eqs. 23 + 26 or 28). Two exact reductions make it small:

* **working set** (up to :data:`DENSE_MAX` points; with more points near their bound the whole
  active set goes to Clarabel at once, as ``solver="clarabel"``): the problem restricted to a
  subset ``W`` of the points is a relaxation; if its solution satisfies the constraints at every
  point, it solves the full problem. Start with the points violated (or nearly) at ``x_hat``,
  add the points the solution violates, repeat (the set only grows: at most ``m`` rounds, typically one or two);
* **elimination of x**: for fixed ``g_W``, the best ``x`` is
  ``x_hat + M^-1 R^T T^+ (g - g_hat)`` with ``R`` the gradient rows of ``W`` per component and
  ``T = R M^-1 R^T`` (``2|W| x 2|W|``), and the objective is ``(g - g_hat)^T T^+ (g - g_hat)``.
  With ``T = V diag(lam) V^T`` and ``g = g_hat + sigma V sqrt(lam) w`` the objective is
  ``sigma^2 |w|^2`` (identity Hessian) over ``w`` in the range of ``R`` (rank-deficient ``T``,
  e.g. a repeated point, keeps only its range: still exact). ``sigma`` scales ``w`` to order 1
  (the objective is about ``1e-8`` in model units: Clarabel's absolute tolerances would
  otherwise be as large as the objective).

The reduced cone program has ``2 rank(T)`` variables plus the auxiliaries of the cones
(built by the same :func:`~torchppm.socp.assembly._distortion_cones` as the full problem) and
is solved by Clarabel (:class:`~torchppm.socp.ClarabelBackend`). ``M`` is factorised once.
A result is ``ok`` only if the constraints hold at all ``m`` points to ``1e-6 max(1, K)`` (the
tolerance of :class:`~torchppm.socp.DistortionSOCP`); an infeasible restricted problem proves
the full one infeasible.

>>> from torchppm import BSplineBasis, Domain, Projector
>>> proj = Projector(BSplineBasis(Domain.from_shape(9, 9), (4, 4)), K=2.0, collocation=8, solver="reduced")
>>> th = proj.identity(); th[5, 0] += 1.0                       # a fold
>>> t, rep = proj.project(th, proj.new_state())
>>> rep.solved, rep.solver, float(proj.distortion(t).max()) <= 2.0
(True, 'reduced', True)
"""
from __future__ import annotations

import logging
import time
from typing import Any, Optional

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
import torch

from .assembly import ConeData, _distortion_cones, _Rows, lifted_parts, point_violations
from .clarabel_backend import ClarabelBackend
from .objective import Parametrisation
from .problem import PreparedPoints, Prox, SolveResult, unit_frames
from .settings import SOCPSettings

__all__ = ["ReducedProjection", "MAX_ROUNDS", "NEAR", "DENSE_MAX"]

log = logging.getLogger(__name__)

#: working-set rounds before giving up (status ``'max_rounds'``)
MAX_ROUNDS = 20
#: largest working set solved in the eliminated (dense) form
DENSE_MAX = 24
#: points within ``NEAR * K`` of their bound (``violation > -NEAR K``) join the working set
NEAR = 0.02


class ReducedProjection:
    """Exact projection solver on a working set with ``x`` eliminated (see the module doc).

    Args:
        socp: the :class:`~torchppm.socp.DistortionSOCP` of the projection (its settings and
            parametrisation; it solves working sets of more than ``dense_max`` points).
        gram: ``(n + 3, n + 3)`` the L2 Gram matrix ``M`` (SPD on the free rows).
        solver_settings: Clarabel settings of the eliminated problems.
        dense_max: largest working set solved with ``x`` eliminated (the eliminated problem is
            dense); with more points near their bound ``socp`` (Clarabel) solves the whole
            active set at once, as ``solver="clarabel"`` does.

    ``solve(points, frames, theta_hat)`` returns a :class:`~torchppm.socp.SolveResult` like
    :meth:`DistortionSOCP.solve` with ``prox=Prox(theta_hat, gram, 1)`` (``info``: ``rounds``,
    ``working_set``, ``rank``).
    """

    name = "reduced"

    def __init__(self, socp: Any, gram: Any, solver_settings: Optional[dict] = None,
                 dense_max: int = DENSE_MAX) -> None:
        self.socp = socp
        self.settings: SOCPSettings = socp.settings
        self.param: Parametrisation = socp.param
        param, settings = self.param, self.settings
        self.dense_max = int(dense_max)
        p = param.p
        self.fc = param.free[: param.nf // 2]
        if not np.array_equal(param.free[param.nf // 2:], self.fc + p):
            raise ValueError("param: the two components must have the same free rows")
        G = sp.csr_matrix(gram, dtype=np.float64)
        self._gram = G
        self._G2 = sp.block_diag([G, G], format="csr")            # M on flat theta (objective)
        self._Mfc = G[self.fc]                                    # (nc, p)
        Mc = self._Mfc[:, self.fc].toarray()
        self._chol = sla.cho_factor(Mc, lower=True)               # M factorised once
        self.th0 = param.theta0.reshape(2, p).T.copy()            # (p, 2)
        self.backend = ClarabelBackend(solver_settings, reuse=False)
        self.tol = 1e-6 * max(1.0, settings.K)

    # ------------------------------------------------------------------ pieces
    def _violations(self, g: np.ndarray, d: np.ndarray) -> np.ndarray:
        """``g: (m, 4)`` -> per-point violations ``(m,)`` (eq. 19 then (23)+(26) or (28))."""
        JS, JA = lifted_parts(g)
        s = self.settings
        return point_violations(s.kind, s.K, s.delta, JS, JA, d)

    def _reduced(self, Rx: np.ndarray, Ry: np.ndarray, ghat: np.ndarray, d: np.ndarray, scale: float):
        """Solve the eliminated problem on ``k`` points: ``Rx, Ry (k, nc)`` rows, ``ghat (k, 4)``.
        Returns ``(raw solution, dx (nc, 2) change of x, rank)``."""
        k = Rx.shape[0]
        R = np.concatenate([Rx, Ry], 0)                            # (2k, nc): g_u = R x_u
        Y = sla.cho_solve(self._chol, R.T)                         # M^-1 R^T
        T = R @ Y
        lam, V = np.linalg.eigh(0.5 * (T + T.T))
        keep = lam > 1e-12 * max(float(lam[-1]), 1e-300)
        lam, V = lam[keep], V[:, keep]
        r = int(lam.shape[0])
        L = V * np.sqrt(lam)                                       # T = L L^T on its range
        sigma = scale / np.sqrt(float(lam[-1]))
        # temporary layout [g (4k) | s (k)] for the cones, then g = ghat + sigma E w
        gcol = 4 * np.arange(k)
        scol = 4 * k + np.arange(k)
        nonneg, soc = _Rows(), _Rows()
        _distortion_cones(nonneg, soc, self.settings, d, gcol, scol)
        parts = [nonneg.triplets(0), soc.triplets(nonneg.n)]
        nrows = nonneg.n + soc.n
        ns = k if self.settings.iso else 0
        A0 = sp.csr_matrix((np.concatenate([t[2] for t in parts]),
                            (np.concatenate([t[0] for t in parts]), np.concatenate([t[1] for t in parts]))),
                           shape=(nrows, 4 * k + ns))
        b0 = np.concatenate(nonneg.b + soc.b)
        E = np.zeros((4 * k, 2 * r))                               # g (point-major) from w = [w_u, w_v]
        E[0::4, :r], E[1::4, :r] = L[:k], L[k:]                    # u_x, u_y
        E[2::4, r:], E[3::4, r:] = L[:k], L[k:]                    # v_x, v_y
        Ag = A0[:, :4 * k]
        A = sp.hstack([sp.csr_matrix(Ag @ (sigma * E)), A0[:, 4 * k:]], format="csc")
        b = b0 - Ag @ ghat.reshape(-1)
        nz = 2 * r + ns
        P = sp.diags(np.concatenate([np.full(2 * r, 2.0), np.zeros(ns)]), format="csc")
        data = ConeData(sp.triu(P, format="csc"), np.zeros(nz), A, b, 0, nonneg.n, soc.n // 3, 0.0)
        raw = self.backend.solve(data)
        if raw.status not in ("solved", "almost_solved"):
            return raw, None, r
        w = raw.x[:2 * r]
        Z = Y @ (V / np.sqrt(lam))                                 # M^-1 R^T V lam^-1/2: (nc, r)
        dx = sigma * np.stack([Z @ w[:r], Z @ w[r:]], 1)
        return raw, dx, r

    # ------------------------------------------------------------------ solve
    def solve(self, points: PreparedPoints, frames: Any, theta_hat: Any) -> SolveResult:
        """Project ``theta_hat: (n + 3, 2)`` subject to the constraints at ``points`` with
        ``frames: (m, 2)`` (see the class doc)."""
        t0 = time.perf_counter()
        m = len(points)
        d = unit_frames(frames, m, "frames")
        th = np.asarray(theta_hat.detach().cpu() if isinstance(theta_hat, torch.Tensor) else theta_hat,
                        dtype=np.float64)
        fc, th0 = self.fc, self.th0
        Dx, Dy = sp.csr_matrix(points.Dx), sp.csr_matrix(points.Dy)
        Dxc, Dyc = Dx[:, fc], Dy[:, fc]
        g0 = np.stack([Dx @ th0[:, 0], Dy @ th0[:, 0], Dx @ th0[:, 1], Dy @ th0[:, 1]], 1)
        xhat = sla.cho_solve(self._chol, self._Mfc @ (th - th0))  # (nc, 2): best x without constraints
        # the part of theta_hat no x reaches (fixed rows): a constant of the objective
        flat_hat = th.T.reshape(-1)

        def grads(x: np.ndarray) -> np.ndarray:
            return np.stack([Dxc @ x[:, 0], Dyc @ x[:, 0], Dxc @ x[:, 1], Dyc @ x[:, 1]], 1) + g0

        ghat = grads(xhat)
        v = self._violations(ghat, d)
        x = xhat
        inW = v > -NEAR * self.settings.K
        status, iters, rounds, rank, secs = "solved", 0, 0, 0, 0.0
        viol = float(max(0.0, v.max())) if m else 0.0
        scale = max(viol, 1e-3)
        while inW.any() and viol > self.tol:
            rounds += 1
            if rounds > MAX_ROUNDS:
                status = "max_rounds"
                break
            W = np.nonzero(inW)[0]
            if len(W) <= self.dense_max:
                raw, dx, rank = self._reduced(Dxc[W].toarray(), Dyc[W].toarray(), ghat[W], d[W], scale)
                iters += raw.iterations
                secs += raw.seconds
                status = raw.status
                if dx is None:
                    break
                x = xhat + dx
            else:  # many points at the bound: Clarabel on all of them is faster than rounds
                res = self.socp.solve(points, d, prox=Prox(torch.from_numpy(th), self._gram, 1.0))
                if rounds == 1:  # the whole problem, checked at every point by the backend: its result
                    info = {**res.info, "backend": self.name, "rounds": 1, "working_set": int(m), "rank": -1}
                    return SolveResult(res.theta, res.status, res.ok, res.iterations, res.seconds,
                                       time.perf_counter() - t0 - res.seconds, res.objective, int(m),
                                       res.violation, info)
                iters += res.iterations
                secs += res.seconds
                status, rank = res.status, -1
                if status not in ("solved", "almost_solved"):
                    break
                x = res.theta.numpy()[fc]
                inW[:] = True
            g = grads(x)
            v = self._violations(g, d)
            viol = float(max(0.0, v.max()))
            new = (v > 0.1 * self.tol) & ~inW
            if not new.any():
                break
            inW |= new | ((v > -NEAR * self.settings.K) & ~inW)
        theta = th0.copy()
        theta[fc] = x
        good = status == "solved" or (status == "almost_solved" and self.settings.accept_almost)
        if status == "infeasible":
            theta[:] = np.nan
            viol = float("nan")
        ok = bool(good and viol <= self.tol)
        obj = float("nan")
        if good:
            diff = theta.T.reshape(-1) - flat_hat
            obj = float(diff @ (self._G2 @ diff))
        return SolveResult(torch.from_numpy(theta), status, ok, iters, secs, time.perf_counter() - t0 - secs, obj,
                           int(m), viol, {"backend": self.name, "rounds": rounds,
                                          "working_set": int(inW.sum()) if m else 0, "rank": rank})
