"""The cone-program rounds of :meth:`torchppm.projection.Projector.project`: the active-set
rounds of Algorithm 1 on a map above the bound (each a solve on the constrained points with the
projector's solver, Clarabel when ADMM or the reduced solve does not pass), and the intermediate
projection of an iterative method (``slack > 0``: a few warm-started ADMM iterations, an answer
within ``K (1 + slack)`` on ``Z``).
"""
from __future__ import annotations

import logging
import time
from typing import Any, Optional, Tuple

import torch

from .distortion import similarity_parts
from .projection import (ADMM_MAX_POINTS, INEXACT_ITER, POLISH_MISSES, POLISH_RETRY, ProjectionReport,
                         ProjectionState, Projector)
from .socp import InfeasibleError, PreparedPoints, Prox

__all__ = ["solve_rounds"]

log = logging.getLogger("torchppm.projection")


def solve_rounds(self: Projector, th: torch.Tensor, state: ProjectionState,
                 hard: Optional[Tuple[torch.Tensor, torch.Tensor]], D: torch.Tensor, before: float,
                 t0: float, slack: float = 0.0, exact: bool = True) -> Tuple[torch.Tensor, ProjectionReport]:
    """The cone-program rounds of :meth:`~torchppm.projection.Projector.project` for a map ``th``
    above the bound (``D``: its distortion on ``Z``, max ``before``; ``slack``, ``exact``: see there)."""
    coll = self.colloc
    # insert the local maxima above K_high and every violated point (no removal yet)
    state.active = coll.update(state.active, D, self.K, remove=False, add_violated=True)
    prox = Prox(th, self.gram, 1.0)
    status, rounds, theta, ok, after = "not run", 0, th, False, before
    used, fallbacks = self.solver, 0
    for rounds in range(1, self.max_rounds + 1):
        idx = coll.constrained(state.active)
        pts, frames = self._prepared.subset(idx), state.active.frames[idx]
        res = None
        if rounds == 1 and slack > 0 and hard is None and self.admm is not None:
            res, quick = _inexact_round(self, state, pts, frames, idx, th, slack, before, t0, exact)
            if quick is not None:
                return quick
        if res is None:
            # a round whose ADMM ran out of iterations: the later rounds of this projection (a few
            # more points each) go to Clarabel at once (bundled swirl at K=2: a correction from
            # 2.75 took three rounds, each an ADMM failure of 115-137 ms before Clarabel's solve)
            res, used, fell_back = _solve_round(self, state, pts, frames, idx, th, hard, prox,
                                                admm=fallbacks == 0)
            fallbacks += fell_back
        else:
            used = "admm"
        status = res.status
        if not res.ok:
            break
        theta = res.theta.detach().to(torch.float64).cpu()
        J2 = self.jacobians(theta)
        D2 = self.distortion(theta, J2)
        after = float(D2.max())
        if after <= self.K_accept:
            ok = True
            break
        state.active = coll.update(state.active, D2, self.K, remove=False, add_violated=True)
        if not exact:   # capped: one round only
            return th, ProjectionReport(False, "capped", rounds, int(idx.numel()), before, after,
                                        time.perf_counter() - t0, solver=used, inexact=True)
    secs = time.perf_counter() - t0
    if ok:
        self._accept(state, theta, J2)
        state.active = coll.update(state.active, D2, self.K, insert=False)  # drop D < K_low
        return theta, ProjectionReport(True, status, rounds, int(idx.numel()), before, after, secs,
                                       solver=used, fallbacks=fallbacks)
    log.warning("projection failed (status %s, max distortion %.4g); keeping the last good map",
                status, after)
    keep = state.theta_good if state.theta_good is not None else th
    if hard is not None and not self.handle_residual(keep, hard) <= self.handle_tol:
        raise InfeasibleError(f"projection with {len(hard[0])} hard positional constraints failed (status "
                              f"{status}, max distortion {after:.4g} > K={self.K:g} after {rounds} rounds) and "
                              "no earlier map meets them")
    return keep.clone(), ProjectionReport(False, status, rounds, len(state.active), before,
                                          float(self.distortion(keep).max()), secs, kept_previous=True,
                                          solver=used, fallbacks=fallbacks)


def _admm(proj: Projector, state: ProjectionState, pts: PreparedPoints, frames: torch.Tensor, idx: torch.Tensor,
          th: torch.Tensor, max_iter: Optional[int] = None, polish: Optional[bool] = None) -> Any:
    """The projector's ADMM on the constrained points ``idx``, warm-started from ``state.warm``,
    which it updates; at most ``max_iter`` iterations (default the projector's settings), its
    polish as ``polish`` says (default the settings')."""
    res = proj.admm.solve([pts], [frames], [th], warm=[state.warm], index=[idx], max_iter=max_iter,
                          polish=polish)[0]
    state.warm = res.warm
    return res


def _inexact_round(proj: Projector, state: ProjectionState, pts: PreparedPoints, frames: torch.Tensor,
                   idx: torch.Tensor, th: torch.Tensor, slack: float, before: float,
                   t0: float, exact: bool = True) -> Tuple[Any, Optional[Tuple[torch.Tensor, ProjectionReport]]]:
    """:data:`INEXACT_ITER` warm-started ADMM iterations on the constrained points ``idx``:
    ``(result, None)`` when they converged (the round's result, as an uncapped solve's), ``(None,
    (theta, report))`` when their answer is within ``K (1 + slack)`` on ``Z`` (one within ``K``
    becomes the state's last good map), else ``(None, None)`` (the exact round continues from
    the warm start; not ``exact``: a failure, ``(None, (th, report))``, ``report.solved`` false,
    status ``"capped"``)."""
    misses = state.polish_misses   # (POLISH_MISSES in a row: only every POLISH_RETRY-th tries)
    polish = None if misses < POLISH_MISSES or (misses - POLISH_MISSES) % POLISH_RETRY == POLISH_RETRY - 1 else False
    res = _admm(proj, state, pts, frames, idx, th, INEXACT_ITER, polish)
    state.polish_misses = 0 if res.polished else misses + 1
    if res.ok:
        return res, None
    theta = res.theta.detach().to(torch.float64).cpu()
    J = proj.jacobians(theta)
    D = proj.distortion(theta, J)
    after = float(D.max())
    if after > proj.K * (1.0 + slack):
        if not exact:
            return None, (th, ProjectionReport(False, "capped", 1, int(idx.numel()), before, after,
                                               time.perf_counter() - t0, solver="admm", inexact=True))
        return None, None
    # an iterate within K is taken as it is too (it was continued to the optimum before, often by
    # 250 ADMM iterations and Clarabel: the same iterates on the bundled pairs at K = 1.1-3, swirl
    # at K = 2 included; 12 bound-heavy generated 256^2 pairs (benchmarks/batch.py's make_pairs,
    # K = 5) registered at K = 1.1: 27.6 -> 15.0 s in all, one pair 11.2 -> 3.8 s, mean EPE
    # 0.0966 -> 0.0909 px)
    if after <= proj.K_accept:
        proj._accept(state, theta, J)   # frames by eq. (27) and the last good map
    else:
        JS, _ = similarity_parts(J)
        state.active = proj.colloc.with_frames(state.active, JS)   # frames, but not the last good map
    state.active = proj.colloc.update(state.active, D, proj.K, add_violated=True)
    return None, (theta, ProjectionReport(True, "inexact", 1, int(idx.numel()), before, after,
                                          time.perf_counter() - t0, solver="admm", inexact=True))


def _solve_round(proj: Projector, state: ProjectionState, pts: PreparedPoints, frames: torch.Tensor,
                 idx: torch.Tensor, th: torch.Tensor, hard: Optional[Tuple[torch.Tensor, torch.Tensor]],
                 prox: Prox, admm: bool = True) -> Tuple[Any, str, int]:
    """One active-set round of :meth:`~torchppm.projection.Projector.project`: solve on the constrained points
    ``idx`` with the projector's solver (Clarabel with equalities for hard handles; ``admm=False``:
    Clarabel instead of the projector's ADMM); a ``"reduced"`` or ``"admm"`` result that does not
    pass falls back to Clarabel.

    Returns ``(result, solver used, 1 if it fell back else 0)`` (the result a
    :class:`~torchppm.socp.SolveResult`, or the ADMM result); ``state.warm`` is updated
    for ADMM.
    """
    res, used, fell_back = None, proj.solver, 0
    if hard is not None:  # hard handles: Clarabel with equality constraints
        res = proj.hard_socp.solve(pts, frames, *hard, prox=prox)
        used = "clarabel"
    elif proj.admm is not None and state.admm_failed and _many_points(proj, pts):
        state.admm_failed = False   # Clarabel this time, ADMM again next time (ADMM_MAX_POINTS)
    elif proj.admm is not None and not admm:
        used = "clarabel"
    elif proj.admm is not None:
        res = _admm(proj, state, pts, frames, idx, th)
        used = "admm"
        state.admm_failed = not res.ok and _many_points(proj, pts)
        if not res.ok:
            log.info("projection: ADMM %s (violation %.3g); falling back to Clarabel", res.status, res.violation)
            fell_back = 1
            res = None
    elif proj.reduced is not None:
        res = proj.reduced.solve(pts, frames, th)
        used = "reduced"
        if not res.ok:
            log.info("projection: reduced solver %s (violation %.3g); solving the whole active set with "
                     "Clarabel", res.status, res.violation)
            fell_back = 1
            res = None
    if res is None:
        res = proj.socp.solve(pts, frames, prox=prox)
        used = "clarabel"
    return res, used, fell_back


def _many_points(proj: Projector, pts: PreparedPoints) -> bool:
    """More constrained points than :data:`~torchppm.projection.ADMM_MAX_POINTS` times the
    ``2 nc`` variables of the projector's ADMM."""
    return len(pts) > ADMM_MAX_POINTS * 2 * len(proj.admm.fc)
