"""Differentiable certified projection: :class:`CertifiedProjection` and :func:`certified_projection`.

Forward: the projection of :class:`~torchppm.projection.Projector` (the proximity cone program
of paper eq. (18), constraints (23)+(26) for ``kind="iso"``, (28) for ``kind="conf"``) per batch
item. Backward, ``mode="implicit"``: implicit differentiation of the KKT conditions of that
program at its solution. With the auxiliaries eliminated, each constrained point ``z_i`` (frame
``d_i``, ``K' = K (1 - margin)`` inside the solver, ``J_S = S_i y``, ``J_A = A_i y`` linear in the
flat coefficients ``y = [theta[:, 0]; theta[:, 1]]``, eq. 19) contributes

* iso: ``g1 = |J_S| + |J_A| - K' <= 0`` and ``g2 = 1/K' - J_S . d_i + |J_A| <= 0``;
* conf: ``g1 = |J_A| - k J_S . d_i <= 0`` (``k = (K'-1)/(K'+1)``) and ``g2 = |J_A| - J_S . d_i + delta <= 0``.

The problem is ``min 1/2 (y - y_hat)^T M (y - y_hat)`` (``M`` the L2 Gram matrix of the
features, per component) subject to these and ``y_fix = theta0`` (the affine rows a B-spline
projection holds at the identity). At the solution ``y*`` with the active constraints ``C``
(gradients, rows) and multipliers ``lambda``, the KKT system
``M (y - y_hat) + C^T lambda = 0``, ``g_active(y) = 0`` gives

    [H  C^T] [dy     ]   [M]
    [C  0  ] [dlambda] = [0] dy_hat,     H = M + sum_j lambda_j grad^2 g_j,

so ``dy*/dy_hat`` is the first block of the solution; with ``H = M`` it is the M-metric
projection ``I - M^-1 C^T (C M^-1 C^T)^-1 C`` onto the tangent space of the active constraints.
The curvature of the cone boundaries is INCLUDED: ``grad^2 |L y| = L^T (I - w w^T / |w|^2) L / |w|``
with ``w = L y``. Where ``J_A = 0`` at an active point (the apex of the cone ``|J_A| <= t``) the
face is linear: the two rows ``J_A = 0`` replace the ``|J_A|`` term (no curvature).

Assumptions (standard for implicit differentiation of a cone program): strict complementarity
(every active constraint has ``lambda > 0``; at an apex, the multiplier of ``J_A`` lies inside
the dual ball), LICQ (``C`` has full row rank), the active set and the frames ``d_i`` locally
constant (the frames of eq. 27 are data of the program, not functions of ``y_hat``). The
active set is read from the solution: constraints with ``g_j > -active_tol``. With
``polish=True`` (default) the solver's solution is refined by Newton steps on the KKT system of
that active set (machine precision, which is what makes finite differences of the forward
meaningful); the polished map is kept only if it still satisfies ``D <= K`` on ``Z`` and every
multiplier is positive.

A map that was already inside (``'skipped'``) passes with the identity Jacobian; a failed
projection (the last good map is returned) passes the identity when the input itself was kept,
else zero. ``mode="straight_through"``: the backward is the identity (the forward is the same
projection), a cheap biased gradient for training with projection in the loop.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any, Dict, List, NamedTuple, Optional, Tuple, Union

import numpy as np
import scipy.sparse as sp
import torch
from torch import nn

from ._checks import check_bool, check_choice, check_number
from .bases import Basis
from .domain import CollocationGrid
from .mapping import PlanarMap
from .projection import ProjectionReport, ProjectionState, Projector
from .socp.assembly import similarity_rows

__all__ = ["CertifiedProjection", "ProjectionOutput", "certified_projection", "projection_jacobian"]

log = logging.getLogger(__name__)

MODES = ("implicit", "straight_through")
#: ``|J_A|`` below this (model units) at an active point: the apex of the cone (linear face)
APEX_TOL = 1e-7


class ProjectionOutput(NamedTuple):
    """Result of :class:`CertifiedProjection`.

    Attributes:
        coeffs: ``(B, n, 2)`` projected coefficients (input dtype); affine: ``(B, 2, 3)``.
        solved: ``(B,)`` bool, ``D <= K`` on the collocation grid ``Z`` (skipped or projected).
        reports: one :class:`~torchppm.projection.ProjectionReport` per item.
        certificates: one :class:`~torchppm.certificate.Certificate` per item when asked
            (``certify=True``), else ``None``.
    """

    coeffs: torch.Tensor
    affine: torch.Tensor
    solved: torch.Tensor
    reports: List[ProjectionReport]
    certificates: Optional[list]


@dataclass
class _Active:
    """Active constraints of one point: ``which`` of (g1, g2), and whether ``J_A`` is at the apex."""

    point: int
    which: Tuple[int, ...]
    apex: bool


class _Program:
    """The constraint functions of a :class:`Projector`'s cone program in flat coefficients."""

    def __init__(self, proj: Projector) -> None:
        _, Fx, Fy = proj.colloc.features
        self.rows = [r.tocsr() for r in similarity_rows(Fx, Fy)]  # JS1, JS2, JA1, JA2: (M, 2p)
        self.kind = proj.kind
        self.K = float(proj.socp.settings.K)  # K' = K (1 - margin) of the solver
        self.delta = float(proj.delta) if proj.delta is not None else 0.0
        par = proj.socp.param
        self.p = int(par.p)
        fixed = np.setdiff1d(np.arange(2 * self.p), par.free)
        self.fixed, self.theta0 = fixed, par.theta0[fixed]
        G = proj.gram.toarray() if sp.issparse(proj.gram) else np.asarray(proj.gram, dtype=np.float64)
        self.M = np.kron(np.eye(2), G)
        self._dense: Dict[int, Tuple[np.ndarray, np.ndarray]] = {}

    def parts(self, y: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """``J_S, J_A: (M, 2)`` at every point of ``Z``."""
        JS = np.stack([self.rows[0] @ y, self.rows[1] @ y], 1)
        JA = np.stack([self.rows[2] @ y, self.rows[3] @ y], 1)
        return JS, JA

    def values(self, y: np.ndarray, frames: np.ndarray) -> np.ndarray:
        """``(M, 2)`` values of ``(g1, g2)`` at every point (``<= 0``: satisfied)."""
        JS, JA = self.parts(y)
        nS, nA = np.linalg.norm(JS, axis=1), np.linalg.norm(JA, axis=1)
        dS = (JS * frames).sum(1)
        if self.kind == "iso":
            return np.stack([nS + nA - self.K, 1.0 / self.K - dS + nA], 1)
        k = (self.K - 1.0) / (self.K + 1.0)
        return np.stack([nA - k * dS, nA - dS + self.delta], 1)

    def _mats(self, i: int) -> Tuple[np.ndarray, np.ndarray]:
        """Dense ``S_i, A_i: (2, 2p)`` of point ``i`` (cached)."""
        if i not in self._dense:
            r = [m.getrow(i).toarray()[0] for m in self.rows]
            self._dense[i] = (np.stack(r[:2]), np.stack(r[2:]))
        return self._dense[i]

    def system(self, y: np.ndarray, frames: np.ndarray, active: List[_Active]
               ) -> Tuple[np.ndarray, List[Tuple[np.ndarray, Optional[Tuple[np.ndarray, float]]]]]:
        """Rows of the active constraints: residuals ``(r,)`` and per row its gradient and the
        curvature pieces ``[(L, sign)]`` of its norm terms (``grad^2 = sum L^T (I - w w^T/|w|^2) L / |w|``)."""
        res: List[float] = []
        rows: List[Tuple[np.ndarray, List[np.ndarray]]] = []
        k = (self.K - 1.0) / (self.K + 1.0)
        for a in active:
            S, A = self._mats(a.point)
            d = frames[a.point]
            wS, wA = S @ y, A @ y
            nS, nA = float(np.linalg.norm(wS)), float(np.linalg.norm(wA))
            dS = d @ S  # gradient of J_S . d
            for j in a.which:
                if self.kind == "iso" and j == 0:
                    val, lin, norms = nS - self.K, S.T @ (wS / nS), [S]
                elif self.kind == "iso":
                    val, lin, norms = 1.0 / self.K - float(dS @ y), -dS, []
                elif j == 0:
                    val, lin, norms = -k * float(dS @ y), -k * dS, []
                else:
                    val, lin, norms = self.delta - float(dS @ y), -dS, []
                if not a.apex:  # the |J_A| term (at the apex the rows J_A = 0 below replace it)
                    val, lin, norms = val + nA, lin + A.T @ (wA / max(nA, 1e-300)), norms + [A]
                res.append(val)
                rows.append((lin, norms))
            if a.apex:
                for r in range(2):
                    res.append(float(wA[r]))
                    rows.append((A[r], []))
        for f, t0 in zip(self.fixed, self.theta0):
            e = np.zeros(2 * self.p)
            e[f] = 1.0
            res.append(float(y[f] - t0))
            rows.append((e, []))
        return np.asarray(res), rows

    def kkt(self, y: np.ndarray, y_hat: np.ndarray, frames: np.ndarray, active: List[_Active],
            lam: Optional[np.ndarray] = None, curvature: bool = True
            ) -> Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """KKT matrix ``[[H, C^T], [C, 0]]``, residual, ``C`` and the multipliers (least squares
        from the stationarity condition when not given); ``curvature=False`` drops the
        second-order terms of the cone boundaries (``H = M``)."""
        res, rows = self.system(y, frames, active)
        C = np.stack([r[0] for r in rows]) if rows else np.zeros((0, 2 * self.p))
        grad = self.M @ (y - y_hat)
        if lam is None:
            lam = np.linalg.lstsq(C.T, -grad, rcond=None)[0] if rows else np.zeros(0)
        H = self.M.copy()
        for (lin, norms), l in zip(rows, lam):
            for L in (norms if curvature else ()):
                w = L @ y
                nw = float(np.linalg.norm(w))
                if nw > 0.0:
                    u = w / nw
                    H += l * (L.T @ (np.eye(2) - np.outer(u, u)) @ L) / nw
        r = C.shape[0]
        Kmat = np.block([[H, C.T], [C, np.zeros((r, r))]])
        F = np.concatenate([grad + C.T @ lam, res])
        return Kmat, F, C, lam

    def ineq_mask(self, active: List[_Active]) -> np.ndarray:
        """Which rows of :meth:`system` are inequality constraints (the others: apex and fixed rows)."""
        m: List[bool] = []
        for a in active:
            m += [True] * len(a.which) + ([False, False] if a.apex else [])
        return np.asarray(m + [False] * len(self.fixed), dtype=bool)


def _find_active(prog: _Program, y: np.ndarray, frames: np.ndarray, tol: float) -> List[_Active]:
    g = prog.values(y, frames)
    _, JA = prog.parts(y)
    nA = np.linalg.norm(JA, axis=1)
    out = []
    for i in np.nonzero((g > -tol).any(1))[0]:
        which = tuple(int(j) for j in np.nonzero(g[i] > -tol)[0])
        out.append(_Active(int(i), which, bool(nA[i] <= APEX_TOL)))
    return out


def _solve(Kmat: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """``Kmat^-1 rhs`` (least squares where ``Kmat`` is singular, e.g. LICQ fails)."""
    try:
        x = np.linalg.solve(Kmat, rhs)
        if np.isfinite(x).all():
            return x
    except np.linalg.LinAlgError:
        pass
    return np.linalg.lstsq(Kmat, rhs, rcond=None)[0]


def projection_jacobian(proj: Projector, theta: torch.Tensor, theta_hat: torch.Tensor, frames: torch.Tensor,
                        polish: bool = True, active_tol: float = 1e-5, newton_steps: int = 8,
                        curvature: bool = True, program: Optional[_Program] = None
                        ) -> Tuple[torch.Tensor, torch.Tensor, Dict[str, Any]]:
    """Implicit derivative of a projection at its solution (module doc), optionally polishing it.

    Args:
        proj: the projector (an exact solver: ``solver="clarabel"`` or ``"reduced"``; the
            ADMM stops inside the bound by its margin, so its active set is not read from its
            solution); theta: ``(p, 2)`` its solution for ``theta_hat: (p, 2)``;
        frames: ``(M, 2)`` the frames the solve used (the state's before :meth:`Projector.project`).
        polish: refine ``theta`` by Newton steps on the active KKT system first.
        active_tol: a constraint with ``g > -active_tol`` is active.
        curvature: include the second-order terms of the cone boundaries (exact; ``False``
            gives the tangent-space projection ``I - M^-1 C^T (C M^-1 C^T)^-1 C``, which is
            exact only where the active constraints are linear, e.g. at an apex).
        program: the constraint functions (built from ``proj`` when omitted; reuse per batch).
    Returns:
        ``(theta (p, 2), jac (2p, 2p), info)``: the (polished) solution, ``d flat(theta) /
        d flat(theta_hat)`` in the flat component-major layout ``[theta[:, 0]; theta[:, 1]]``,
        and ``info`` (``active`` rows, ``polished``, ``kkt_residual``, ``min_multiplier``).

    >>> from torchppm import BSplineBasis, Domain
    >>> proj = Projector(BSplineBasis(Domain.from_shape(9, 9), (4, 4)), K=1.5, collocation=6, solver="clarabel")
    >>> th_hat = proj.identity(); th_hat[:16] *= 0.0; th_hat[16:18] *= 0.5  # f = x / 2
    >>> st = proj.new_state(); fr = st.active.frames.clone()
    >>> th, rep = proj.project(th_hat, st)
    >>> th2, jac, info = projection_jacobian(proj, th, th_hat, fr)
    >>> jac.shape, info["polished"], info["kkt_residual"] < 1e-12
    (torch.Size([38, 38]), True, True)
    """
    prog = _Program(proj) if program is None else program
    y0 = theta.detach().cpu().to(torch.float64).T.reshape(-1).numpy().copy()
    yh = theta_hat.detach().cpu().to(torch.float64).T.reshape(-1).numpy()
    fr = frames.detach().cpu().to(torch.float64).numpy()
    active = _find_active(prog, y0, fr, active_tol)
    y, lam = y0, None
    info: Dict[str, Any] = {"active": len(active), "polished": False}
    Kmat, F, C, lam = prog.kkt(y, yh, fr, active)
    if polish:
        yp, lp = y.copy(), lam.copy()
        ok = False
        for _ in range(newton_steps):
            step = _solve(Kmat, -F)
            yp, lp = yp + step[:y.size], lp + step[y.size:]
            Kmat2, F2, C2, _ = prog.kkt(yp, yh, fr, active, lp)
            if np.abs(F2).max() <= 1e-13 * max(1.0, np.abs(yp).max()):
                ok = True
                Kmat, F, C = Kmat2, F2, C2
                break
            Kmat, F, C = Kmat2, F2, C2
        mask = prog.ineq_mask(active)
        lam_ok = bool((lp[mask] > 0).all()) if mask.any() else True
        th_p = torch.from_numpy(yp.reshape(2, -1).T.copy())
        # a feasible KKT point with positive multipliers of a convex program is its optimum: it
        # can only lower the objective of the solver's (tolerance-limited) solution
        obj = lambda v: float((v - yh) @ (prog.M @ (v - yh)))  # noqa: E731
        near = obj(yp) <= obj(y0) * (1.0 + 1e-6) + 1e-12
        feasible = bool((prog.values(yp, fr) <= 1e-9).all())
        if ok and lam_ok and near and feasible and bool((proj.distortion(th_p) <= proj.K).all()):
            y, lam = yp, lp
            info["polished"] = True
        else:
            log.info("projection_jacobian: polishing kept the solver's solution (converged %s, "
                     "multipliers positive %s, objective not above %s, feasible %s)", ok, lam_ok, near, feasible)
            Kmat, F, C, lam = prog.kkt(y, yh, fr, active)
    if not curvature:
        Kmat, _, _, _ = prog.kkt(y, yh, fr, active, lam, curvature=False)
    info["kkt_residual"] = float(np.abs(F).max()) if F.size else 0.0
    mask = prog.ineq_mask(active)
    info["min_multiplier"] = float(lam[mask].min()) if mask.any() else None
    P = y.size
    rhs = np.concatenate([prog.M, np.zeros((Kmat.shape[0] - P, P))], 0)
    sol = _solve(Kmat, rhs)
    jac = torch.from_numpy(sol[:P].copy())
    return torch.from_numpy(y.reshape(2, -1).T.copy()), jac, info


def _flat(theta: torch.Tensor) -> torch.Tensor:
    """``(B, p, 2) -> (B, 2p)`` component-major (``[theta[:, 0]; theta[:, 1]]``)."""
    return theta.transpose(1, 2).reshape(theta.shape[0], -1)


class _ProjectFn(torch.autograd.Function):
    """``theta_hat (B, p, 2) -> theta (B, p, 2)``; ``run`` carries the projector and the reports."""

    @staticmethod
    def forward(ctx, theta_hat: torch.Tensor, run: Dict[str, Any]) -> torch.Tensor:  # type: ignore[override]
        proj: Projector = run["projector"]
        states = run["states"]
        outs, jacs, reps = [], [], []
        th_all = theta_hat.detach().to(torch.float64).cpu()
        P = 2 * th_all.shape[1]
        prog = None
        for b in range(th_all.shape[0]):
            st = states[b] if states is not None else proj.new_state()
            frames = st.active.frames.clone()
            t, rep = proj.project(th_all[b], st)
            jac = None
            if rep.status == "skipped" or (rep.kept_previous and torch.equal(t, th_all[b])):
                jac = torch.eye(P, dtype=torch.float64)  # the input itself is returned
            elif rep.kept_previous:
                jac = torch.zeros(P, P, dtype=torch.float64)  # the last good map: constant
            elif run["mode"] == "implicit" or run["polish"]:
                prog = _Program(proj) if prog is None else prog
                t, jac_i, info = projection_jacobian(proj, t, th_all[b], frames, polish=run["polish"],
                                                     curvature=run.get("curvature", True), program=prog)
                jac = jac_i if run["mode"] == "implicit" else torch.eye(P, dtype=torch.float64)
            else:
                jac = torch.eye(P, dtype=torch.float64)
            outs.append(t)
            jacs.append(jac)
            reps.append(rep)
        run["reports"] = reps
        ctx.save_for_backward(torch.stack(jacs).to(device=theta_hat.device))
        return torch.stack(outs).to(dtype=theta_hat.dtype, device=theta_hat.device)

    @staticmethod
    def backward(ctx, grad: torch.Tensor):  # type: ignore[override]
        (jac,) = ctx.saved_tensors
        g = torch.einsum("bi,bij->bj", _flat(grad).to(jac.dtype), jac)  # v^T d theta / d theta_hat
        B, p = grad.shape[0], grad.shape[1]
        return g.reshape(B, 2, p).transpose(1, 2).to(grad.dtype), None


def certified_projection(coeffs: torch.Tensor, affine: Optional[torch.Tensor], projector: Projector,
                         mode: str = "implicit", polish: bool = True,
                         states: Optional[List[ProjectionState]] = None
                         ) -> Tuple[torch.Tensor, torch.Tensor, List[ProjectionReport]]:
    """Differentiable projection of coefficients onto the certified-distortion set (module doc).

    Args:
        coeffs: ``(B, n, 2)`` model units (e.g. a network's output); affine: ``(B, 2, 3)``
            ``[A | b]`` or ``None`` (the identity).
        projector: a :class:`~torchppm.projection.Projector` of the coefficients' basis.
        mode: ``"implicit"`` (KKT derivative) or ``"straight_through"`` (identity backward).
        polish: Newton-polish the solver's solution on its active set (module doc).
        states: optional per-item :class:`~torchppm.projection.ProjectionState` (fresh ones at
            rest by default: each call projects independent maps).
    Returns:
        ``(coeffs (B, n, 2), affine (B, 2, 3), reports)``, in the dtype and on the device of
        ``coeffs``, differentiable w.r.t. ``coeffs`` and ``affine``.

    >>> from torchppm import BSplineBasis, Domain
    >>> proj = Projector(BSplineBasis(Domain.from_shape(9, 9), (4, 4)), K=1.5, collocation=6, solver="clarabel")
    >>> c = torch.zeros(1, 16, 2, dtype=torch.float64, requires_grad=True)
    >>> A = torch.tensor([[[0.5, 0.0, 0.0], [0.0, 0.5, 0.0]]], dtype=torch.float64)  # f = x / 2
    >>> out, aff, reps = certified_projection(c, A, proj)
    >>> out.sum().backward(); reps[0].solved, c.grad.shape
    (True, torch.Size([1, 16, 2]))
    """
    if not isinstance(projector, Projector):
        raise TypeError(f"projector: expected a Projector, got {type(projector).__name__}")
    check_choice(mode, "mode", MODES)
    polish = check_bool(polish, "polish")
    if mode == "implicit" and projector.solver == "admm":
        raise ValueError("projector: the implicit derivative reads the active set from an exact solution; "
                         "build it with solver='clarabel' (or 'reduced'), not the ADMM (its answer lies "
                         "inside the bound by a margin), or use mode='straight_through'")
    n = projector.basis.n
    if not isinstance(coeffs, torch.Tensor):
        raise TypeError(f"coeffs: expected a tensor, got {type(coeffs).__name__}")
    if not coeffs.is_floating_point():
        raise TypeError(f"coeffs: expected a floating-point tensor, got dtype {coeffs.dtype}")
    if coeffs.ndim != 3 or tuple(coeffs.shape[1:]) != (n, 2):
        raise ValueError(f"coeffs: expected (B, {n}, 2), got {tuple(coeffs.shape)}")
    B = coeffs.shape[0]
    if affine is None:
        affine = torch.eye(2, 3, dtype=coeffs.dtype, device=coeffs.device).expand(B, 2, 3)
    if not isinstance(affine, torch.Tensor) or not affine.is_floating_point():
        raise TypeError("affine: expected a floating-point tensor (B, 2, 3)")
    if tuple(affine.shape) != (B, 2, 3):
        raise ValueError(f"affine: expected ({B}, 2, 3), got {tuple(affine.shape)}")
    if states is not None and len(states) != B:
        raise ValueError(f"states: one state per batch item is needed ({B}), got {len(states)}")
    for name, t in (("coeffs", coeffs), ("affine", affine)):
        if not bool(torch.isfinite(t.detach()).all()):
            raise ValueError(f"{name}: contains NaN or inf values")
    theta_hat = torch.cat([coeffs, affine.to(coeffs.dtype).transpose(1, 2)], dim=1)  # (B, n + 3, 2)
    run: Dict[str, Any] = {"projector": projector, "states": states, "mode": mode, "polish": polish}
    theta = _ProjectFn.apply(theta_hat, run)
    return theta[:, :n], theta[:, n:].transpose(1, 2), run["reports"]


class CertifiedProjection(nn.Module):
    """Projection layer: coefficients in, certified coefficients out (module doc).

    Args:
        basis: the basis of the coefficients.
        K, kind, collocation, **projector_kw: as for :class:`~torchppm.projection.Projector`
            (``K > 1``).
        mode: ``"implicit"`` or ``"straight_through"``; polish: see :func:`projection_jacobian`.
        certify: also prove the bound on the whole domain (:func:`torchppm.certificate.certify_batch`
            with ``tight=True``: a finer grid for a map whose bound exceeds ``K`` while its points
            are within it) and return the certificates; certify_kwargs: passed to it (e.g.
            ``{"tight": False}`` for the plain, cheaper certificate).

    ``forward(coeffs (B, n, 2), affine=None) -> ProjectionOutput``. The layer pickles
    (the projector rebuilds its native solver lazily).

    >>> from torchppm import BSplineBasis, Domain
    >>> layer = CertifiedProjection(BSplineBasis(Domain.from_shape(9, 9), (4, 4)), K=2.0, collocation=8)
    >>> c = torch.zeros(2, 16, 2, requires_grad=True)
    >>> out = layer(c)
    >>> out.coeffs.dtype, out.solved.tolist(), [r.status for r in out.reports]
    (torch.float32, [True, True], ['skipped', 'skipped'])
    """

    def __init__(self, basis: Basis, K: float = 3.0, kind: str = "iso",
                 collocation: Union[int, CollocationGrid] = 32, mode: str = "implicit", polish: bool = True,
                 certify: bool = False, certify_kwargs: Optional[Dict[str, Any]] = None,
                 **projector_kw: Any) -> None:
        super().__init__()
        K = check_number(K, "K", lo=1.0, lo_open=True)  # K = 1 leaves only similarities: no room to project
        self.mode = check_choice(mode, "mode", MODES)
        # the implicit derivative needs the strictly complementary multipliers of the exact
        # (interior-point) solution; the working-set solver can leave degenerate ones (~ -1e-9)
        # on which the Newton polish, and so the derivative, is refused
        if self.mode == "implicit":
            projector_kw.setdefault("solver", "clarabel")
        self.projector = Projector(basis, K=K, kind=kind, collocation=collocation, **projector_kw)
        self.polish = check_bool(polish, "polish")
        self.certify = check_bool(certify, "certify")
        if certify_kwargs is not None and not isinstance(certify_kwargs, dict):
            raise TypeError(f"certify_kwargs: expected a dict, got {type(certify_kwargs).__name__}")
        self.certify_kwargs = dict(certify_kwargs or {})

    @property
    def basis(self) -> Basis:
        return self.projector.basis

    def extra_repr(self) -> str:
        p = self.projector
        return f"basis={p.basis!r}, K={p.K}, kind={p.kind!r}, mode={self.mode!r}"

    def forward(self, coeffs: torch.Tensor, affine: Optional[torch.Tensor] = None) -> ProjectionOutput:
        c, a, reps = certified_projection(coeffs, affine, self.projector, self.mode, self.polish)
        solved = torch.tensor([r.solved for r in reps], dtype=torch.bool)
        certs = None
        if self.certify:
            from .certificate import certify_batch

            p = self.projector
            pm = PlanarMap(p.basis, c.detach().to(torch.float64).cpu(), a.detach().to(torch.float64).cpu())
            certs = certify_batch(pm, **{"K": p.K, "kind": p.kind, "tight": True, **self.certify_kwargs})
        return ProjectionOutput(c, a, solved, reps, certs)
