"""An independent model of the cone program of eq. (18) in cvxpy (solved with CLARABEL
through cvxpy): the reference the tests and ``benchmarks/solver.py`` compare the direct
assembly against. Written from the paper's equations over ``theta`` directly (auxiliary
``t_i`` kept, no lifted gradients), rebuilt and re-canonicalised at every call.
"""
from __future__ import annotations

import logging
import math
import time
from typing import Any, List

import numpy as np
import torch

from ..bases.base import Basis
from ..energies import arap_terms, feature_design
from .objective import Parametrisation, Regularisers
from .problem import RawSolution, StepData
from .settings import SOCPSettings

__all__ = ["reference_solve", "CVXPY_STATUS"]

log = logging.getLogger(__name__)

#: cvxpy status -> normalised status
CVXPY_STATUS = {
    "optimal": "solved",
    "optimal_inaccurate": "almost_solved",
    "infeasible": "infeasible",
    "infeasible_inaccurate": "infeasible",
    "unbounded": "unbounded",
    "unbounded_inaccurate": "unbounded",
    "user_limit": "max_iterations",
    "solver_error": "numerical_error",
}


def reference_solve(settings: SOCPSettings, basis: Basis, param: Parametrisation, reg: Regularisers,
                    step: StepData, **solve_kwargs: Any) -> RawSolution:
    """Solve one step in cvxpy. ``x`` of the result is the flat ``theta`` (``2p``) and
    ``objective`` the full objective (constants included); ``info["n_constraints"]`` counts
    the cvxpy constraint entries. ``solve_kwargs`` go to ``Problem.solve``.

    Use it through :meth:`torchppm.socp.DistortionSOCP.reference`:

    >>> from torchppm import BSplineBasis, Domain
    >>> from torchppm.socp import DistortionSOCP
    >>> sc = DistortionSOCP(BSplineBasis(Domain.from_shape(9, 9), (4, 4)), energy=None)
    >>> src = torch.tensor([[0.3, 0.3], [0.7, 0.6]])
    >>> r = sc.reference(torch.tensor([[0.5, 0.5]]), None, src, src)
    >>> r.status, r.info["backend"], abs(r.objective) < 1e-6
    ('solved', 'cvxpy', True)
    """
    import cvxpy as cp

    t0 = time.perf_counter()
    pp, d, s, q, w, ad, px = step.points, step.frames, step.src, step.dst, step.weights, step.arap_frames, step.prox
    p, n, m, L = param.p, param.n, len(pp), s.shape[0]
    Tu, Tv = cp.Variable(p), cp.Variable(p)
    cons: List[Any] = []
    if not param.affine_free:
        cons += [Tu[n:] == np.array([1.0, 0.0, 0.0]), Tv[n:] == np.array([0.0, 1.0, 0.0])]

    def parts(Dx, Dy):  # eq. (19)
        ux, uy, vx, vy = Dx @ Tu, Dy @ Tu, Dx @ Tv, Dy @ Tv
        return (ux + vy) / 2, (uy - vx) / 2, (ux - vy) / 2, (uy + vx) / 2

    obj: Any = 0.0
    K = settings.K
    if m:
        S1, S2, A1, A2 = parts(pp.Dx, pp.Dy)
        dS = cp.multiply(d[:, 0], S1) + cp.multiply(d[:, 1], S2)
        JA = cp.vstack([A1, A2])
        if settings.kind == "iso":
            t, sv = cp.Variable(m), cp.Variable(m)
            cons += [cp.SOC(t, cp.vstack([S1, S2]), axis=0),  # (23a)
                     cp.SOC(sv, JA, axis=0),                  # (23b)
                     t + sv <= K,                             # (23c)
                     dS - sv >= 1.0 / K]                      # (26)
        else:
            k = (K - 1.0) / (K + 1.0)
            cons += [cp.SOC(k * dS, JA, axis=0),              # (28a)
                     cp.SOC(dS - settings.delta, JA, axis=0)]  # (28b)
    if L:
        Phi = feature_design(basis, torch.from_numpy(s))[0]
        ru, rv = Phi @ Tu - q[:, 0], Phi @ Tv - q[:, 1]
        if settings.positional == "hard":
            cons += [ru == 0, rv == 0]
        elif settings.positional_energy == "norm":
            obj = obj + w @ cp.norm(cp.vstack([ru, rv]), 2, axis=0)  # eq. (29)
        else:
            obj = obj + cp.sum(cp.multiply(w, cp.square(ru) + cp.square(rv)))
    if reg.arap_rows is not None:  # eq. (33)
        Dx, Dy = arap_terms(basis, reg.arap_points)
        S1, S2, A1, A2 = parts(Dx, Dy)
        obj = obj + settings.lam * (cp.sum_squares(A1) + cp.sum_squares(A2)
                                    + cp.sum_squares(S1 - ad[:, 0]) + cp.sum_squares(S2 - ad[:, 1]))
    if reg.Q is not None:  # eq. (31)
        obj = obj + settings.lam_bh * (cp.quad_form(Tu, reg.Q, assume_PSD=True)
                                       + cp.quad_form(Tv, reg.Q, assume_PSD=True))
    if px is not None:
        th_hat, M, pw = px.theta_hat, px.gram, px.weight
        obj = obj + pw * (cp.quad_form(Tu - th_hat[:, 0], M, assume_PSD=True)
                          + cp.quad_form(Tv - th_hat[:, 1], M, assume_PSD=True))
    prob = cp.Problem(cp.Minimize(obj), cons)
    try:
        prob.solve(solver=cp.CLARABEL, **solve_kwargs)
        raw = prob.status
    except cp.error.SolverError as exc:
        log.info("reference_solve: cvxpy solver error %s", exc)
        raw = "solver_error"
    t1 = time.perf_counter()
    status = CVXPY_STATUS.get(raw, raw)
    stats = prob.solver_stats
    secs = float(stats.solve_time) if stats is not None and stats.solve_time is not None else float("nan")
    iters = int(stats.num_iters) if stats is not None and stats.num_iters is not None else -1
    if Tu.value is not None and Tv.value is not None:
        flat = np.concatenate([np.asarray(Tu.value), np.asarray(Tv.value)])
    else:
        flat = np.full(2 * p, np.nan)
    val = prob.value
    obj_v = float(val) if status in ("solved", "almost_solved") and val is not None else float("nan")
    ncons = int(sum(int(getattr(cn, "size", 1)) for cn in cons))
    setup = (t1 - t0) - secs if math.isfinite(secs) else t1 - t0
    return RawSolution(flat, status, iters, secs, setup, obj_v, {"n_constraints": ncons})
