"""Projection of coefficients onto the certified-distortion set.

Given a map ``f_hat`` (for instance after an optimiser step, or predicted by a network),
find the closest map in the L2 metric of the displacement over the domain,

    argmin_theta  int_Omega |f_theta(x) - f_hat(x)|^2 dA
    s.t.          D(f_theta; z) <= K  for z in the active set, with frames (eq. 23, 26 / 28),

which is the cone program of paper eq. (18) with the positional energy replaced by a
proximity term: dense sample points ``p_l`` whose targets are ``q_l = f_hat(p_l)`` (the
similarity-driven targets of registration) with a quadratic positional energy in the limit
of a dense quadrature. The solve is skipped when ``f_hat`` already satisfies the bound on
all of ``Z``; violated points are added to the active set until none is left.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import List, Optional

import numpy as np
import torch

from ._checks import check_K
from .bases import Basis
from .collocation import Collocation, grid_local_maxima
from .distortion import measure as distortion, similarity_parts
from .domain import CollocationGrid
from .energies import l2_form
from .mapping import PlanarMap
from .socp import DistortionSOCP, update_frames

__all__ = ["Projector", "ProjectionReport", "project_"]

log = logging.getLogger(__name__)


@dataclass
class ProjectionReport:
    """What one projection did (per batch item)."""

    solved: bool
    status: str
    rounds: int
    active: int
    max_distortion_before: float
    max_distortion_after: float
    seconds: float
    kept_previous: bool = False


@dataclass
class _ItemState:
    frames: torch.Tensor  # (M, 2) frames at every collocation point (eq. 27 of the last good map)
    active: np.ndarray  # (M,) bool active set
    theta_good: Optional[torch.Tensor] = None  # (n + 3, 2) last map that passed the check


class Projector:
    """Reusable projection onto ``{theta : D(f_theta; z) <= K, z in Z}``.

    Args:
        basis: the basis of the maps to project.
        K: distortion bound at the collocation points (``>= 1``).
        kind: ``"iso"`` or ``"conf"``.
        collocation: points per side of the collocation grid ``Z`` (or a :class:`CollocationGrid`).
        delta: conformal lower bound on ``sigma`` (eq. 28b).
        margin: target ``K * (1 - margin)`` inside the solver so the check on ``Z`` passes
            despite solver tolerances.
        max_rounds: active-set rounds per projection.
        n_always: size of the always-active farthest-point set ``Z''``.
        optimise_affine: let the projection move the affine part too (default: only when the
            basis does not reproduce affine maps itself, i.e. not for B-splines).
    """

    def __init__(self, basis: Basis, K: float = 3.0, kind: str = "iso", collocation=64,
                 delta: Optional[float] = None, margin: float = 1e-3, max_rounds: int = 6,
                 n_always: int = 16, optimise_affine: Optional[bool] = None, quad: Optional[int] = None) -> None:
        self.K = check_K(K)
        if kind not in ("iso", "conf"):
            raise ValueError(f"kind: expected 'iso' or 'conf', got {kind!r}")
        self.kind = kind
        self.basis = basis
        self.margin = float(margin)
        self.max_rounds = int(max_rounds)
        grid = collocation if isinstance(collocation, CollocationGrid) else basis.domain.collocation_grid(n=int(collocation))
        self.grid = grid
        # basis gradients at every collocation point, precomputed once (sparse), and Z''
        self.colloc = Collocation(basis, grid=grid, n_always=int(n_always))
        self.points = grid.points
        if optimise_affine is None:
            optimise_affine = not basis.reproduces_affine
        self.optimise_affine = bool(optimise_affine)
        K_in = self.K * (1.0 - self.margin) if self.K > 1.0 else 1.0
        self.socp = DistortionSOCP(basis, kind=kind, K=max(1.0, K_in), delta=delta, energy=None,
                                   optimise_affine=self.optimise_affine)
        self.delta = self.socp.delta
        self._prepared = self.socp.prepare(self.points)  # design rows of all of Z, once
        M = l2_form(basis, n_quad=quad)
        self.M = M
        self.always = np.zeros(self.points.shape[0], dtype=bool)
        self.always[self.colloc.always.numpy()] = True

    # ------------------------------------------------------------------ evaluation on Z
    def jacobians(self, theta: torch.Tensor) -> torch.Tensor:
        """``theta: (n + 3, 2)`` -> Jacobians ``(M, 2, 2)`` at every collocation point."""
        return self.colloc.jacobians(theta.detach().to(torch.float64).cpu())

    def distortion(self, theta: torch.Tensor, J: Optional[torch.Tensor] = None) -> torch.Tensor:
        """Distortion ``(M,)`` of the map ``theta`` at every collocation point (inf at folds);
        pass its Jacobians ``J`` when already computed."""
        return distortion(self.jacobians(theta) if J is None else J, self.kind)

    def new_state(self, theta: Optional[torch.Tensor] = None) -> _ItemState:
        """Fresh per-map state: frames from ``theta`` (eq. 27) or ``(1, 0)``, empty active set."""
        m = self.points.shape[0]
        frames = torch.zeros(m, 2, dtype=torch.float64)
        frames[:, 0] = 1.0
        st = _ItemState(frames=frames, active=np.zeros(m, dtype=bool))
        if theta is not None and bool((self.distortion(theta) <= self.K).all()):
            self._accept(st, theta)
        return st

    def _accept(self, st: _ItemState, theta: torch.Tensor, J: Optional[torch.Tensor] = None) -> None:
        JS, _ = similarity_parts(self.jacobians(theta) if J is None else J)
        st.frames = update_frames(JS)
        st.theta_good = theta.detach().clone().to(torch.float64).cpu()

    # ------------------------------------------------------------------ projection
    def project(self, theta_hat: torch.Tensor, state: _ItemState) -> tuple:
        """Project one map. ``theta_hat: (n + 3, 2)``; returns ``(theta (n + 3, 2), report)``.

        On a solver failure the last good map of ``state`` is returned (``kept_previous``).
        """
        t0 = time.perf_counter()
        th = theta_hat.detach().to(torch.float64).cpu()
        J = self.jacobians(th)
        D = self.distortion(th, J)
        before = float(D.max())
        if before <= self.K:
            self._accept(state, th, J)
            return th, ProjectionReport(True, "skipped", 0, int(state.active.sum()), before, before,
                                        time.perf_counter() - t0)
        K_high = 0.1 + 0.9 * self.K
        status, rounds, theta = "not run", 0, th
        viol = D.numpy() > K_high
        state.active |= _local_maxima(D.numpy(), self.grid) & viol
        state.active |= D.numpy() > self.K
        prox = (th, self.M, 1.0)
        ok = False
        after = before
        for rounds in range(1, self.max_rounds + 1):
            idx = np.flatnonzero(state.active | self.always)
            res = self.socp.solve(self._prepared.subset(idx), state.frames[idx], prox=prox)
            status = res.status
            if not res.ok:
                break
            theta = res.theta.detach().to(torch.float64).cpu()
            J2 = self.jacobians(theta)
            D2t = self.distortion(theta, J2)
            D2 = D2t.numpy()
            after = float(D2.max())
            if after <= self.K:
                ok = True
                break
            state.active |= (D2 > self.K) | (_local_maxima(D2, self.grid) & (D2 > K_high))
        secs = time.perf_counter() - t0
        if ok:
            self._accept(state, theta, J2)
            # drop points far below the bound (paper: K_low = 0.5 + 0.5 K)
            K_low = 0.5 + 0.5 * self.K
            state.active &= ~(D2 < K_low)
            return theta, ProjectionReport(True, status, rounds, int(idx.size), before, after, secs)
        log.warning("projection failed (status %s, max distortion %.4g); keeping the last good map",
                    status, after)
        keep = state.theta_good if state.theta_good is not None else th
        return keep.clone(), ProjectionReport(False, status, rounds, int(state.active.sum()), before,
                                              float(self.distortion(keep).max()), secs, kept_previous=True)


def project_(pmap: PlanarMap, K: float = 3.0, kind: str = "iso", collocation=64,
             projector: Optional[Projector] = None, states: Optional[List[_ItemState]] = None
             ) -> List[ProjectionReport]:
    """Project a map's coefficients in place onto the certified-distortion set.

    Call it after your own optimiser step (e.g. on coefficients predicted by a network).
    Works per batch item; gradients are not tracked through the projection.

    Args:
        pmap: the map (``B`` items) to change in place.
        K, kind, collocation: as for :class:`Projector` (ignored when ``projector`` is given).
        projector: a reusable :class:`Projector` for ``pmap.basis`` (build once in a loop).
        states: per-item states from :meth:`Projector.new_state`, kept across calls so the
            active set and frames carry over; created (at rest) when omitted.
    Returns:
        one :class:`ProjectionReport` per batch item.
    """
    if not isinstance(pmap, PlanarMap):
        raise ValueError(f"pmap: expected a PlanarMap, got {type(pmap).__name__}")
    proj = projector or Projector(pmap.basis, K=K, kind=kind, collocation=collocation)
    theta = pmap.theta().detach()
    if states is None:
        states = [proj.new_state() for _ in range(theta.shape[0])]
    if len(states) != theta.shape[0]:
        raise ValueError("states: one state per batch item is needed")
    out, reps = [], []
    for b in range(theta.shape[0]):
        t, r = proj.project(theta[b], states[b])
        out.append(t)
        reps.append(r)
    pmap.set_theta(torch.stack(out).to(dtype=pmap.coeffs.dtype, device=pmap.coeffs.device))
    return reps


def _local_maxima(D: np.ndarray, grid: CollocationGrid) -> np.ndarray:
    """``D: (M,)`` on the collocation grid -> ``(M,)`` bool, 3x3 local maxima."""
    return grid_local_maxima(torch.from_numpy(D), grid.shape, grid.index).cpu().numpy()
