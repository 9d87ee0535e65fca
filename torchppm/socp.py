"""The cone program of paper eq. (18) / Algorithm 1, assembled directly for Clarabel.

``min_theta  E_pos(f) + lam E_reg(f) [+ w ||theta - theta_hat||_M^2]``
``s.t.       D(f; z_i) <= K  at the constrained points z_i``

over the stacked linear parameters ``theta: (p, 2)``, ``p = n + 3`` (rows
``[c_1..c_n, A^T row x, A^T row y, b]``, features ``phi = [f_1..f_n, x, y, 1]``, see
:mod:`torchppm.energies`). ``J_S``, ``J_A`` (eq. 19) are linear in ``theta`` through the
derivative rows ``Dx``, ``Dy`` of the features at ``z_i``:
``J_S = ((u_x + v_y)/2, (u_y - v_x)/2)``, ``J_A = ((u_x - v_y)/2, (u_y + v_x)/2)``.

Constraints per point (frames ``d_i``, unit vectors):

* ``kind="iso"``: (23a) ``|J_S| <= t_i``, (23b) ``|J_A| <= s_i``, (23c) ``t_i + s_i <= K``,
  (26) ``J_S . d_i - s_i >= 1/K`` -- together ``Sigma <= K`` and ``sigma >= 1/K`` with
  ``det J > 0``;
* ``kind="conf"``: (28a) ``|J_A| <= (K-1)/(K+1) J_S . d_i`` (``Sigma / sigma <= K``),
  (28b) ``|J_A| <= J_S . d_i - delta`` (``sigma >= delta > 0``, so ``det J > 0``).

Positional terms: ``"soft"`` with ``positional_energy="norm"`` (eq. 29 via the cones of
eq. 30, ``|f(p_l) - q_l| <= r_l``, minimise ``sum w_l r_l``) or ``"quadratic"``
(``sum w_l |f(p_l) - q_l|^2``); ``"hard"``: ``f(p_l) = q_l`` (zero cone). Regularisers:
ARAP with frames (eq. 33) and/or biharmonic (eq. 31), built once in ``__init__``.

Variables of the Clarabel problem: the free entries ``x`` of ``theta`` (component-major:
``u``'s column, then ``v``'s), the lifted gradients ``g_i = (u_x, u_y, v_x, v_y)(z_i)`` (4 per
point, tied to ``x`` by equality rows ``D x - g_i = 0``), ``s_i`` (iso) and ``r_l`` (norm
positional energy). ``t_i`` of (23a)/(23c) is eliminated exactly: ``|J_S| <= t_i <= K - s_i``
is the single cone ``|J_S| <= K - s_i``. Lifting keeps every cone on 4-5 local variables, so
each point couples its basis coefficients once (in the equality rows) instead of in five
dense rows; the KKT factorisation is about 1.5-2x cheaper. Cones, in order: zero (gradient
definitions, hard handles), non-negative ((26)), then one ``SecondOrderConeT(3)`` per
(23a+c), (23b) / (28a), (28b) and (30) block. Every block is built from COO index arithmetic
(no loop over points). When the sparsity pattern is unchanged from the previous call (same
active set, moving handles, new frames), the Clarabel solver is updated in place instead of
rebuilt (no new symbolic factorisation). Clarabel runs first without iterative refinement
(about 25% faster); any status other than ``solved`` is re-checked with Clarabel's careful
defaults before it is reported.

Reuse of design rows: :meth:`DistortionSOCP.prepare` evaluates the basis derivatives at a
point set once and returns a :class:`PreparedPoints`; ``prepared.subset(index)`` slices
rows without re-evaluating the basis (the collocation module prepares the whole grid ``Z``
once and passes ``Z.subset(active)`` each step). Raw point tensors are also accepted and
go through a small cache keyed by their bytes.

``optimise_affine=False`` fixes the affine rows of ``theta`` at the identity and removes
them from the variables. B-splines reproduce affine maps, so with a free affine part the
optimum would be unique in ``f`` but not in ``theta`` (and the KKT system singular): for such a
basis (:func:`reproduces_affine`) the affine part is fixed at the identity even with
``optimise_affine=True`` -- the set of maps is the same -- and ``affine_free`` says which
case applies. Compare maps, not coefficients, across formulations.

:meth:`DistortionSOCP.reference` formulates the same problem independently in cvxpy
(solved with CLARABEL through cvxpy) as the reference the tests compare against.
"""
from __future__ import annotations

import hashlib
import logging
import math
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional, Sequence, Tuple

import clarabel
import numpy as np
import scipy.sparse as sp
import torch

from ._checks import as_tensor, check_finite, check_K, check_points
from .bases.base import Basis
from .energies import (arap_terms, biharmonic_form, feature_design, spread_points,
                       theta_to_numpy)
from .energies import _frames as _energy_frames
from .energies import _weights as _energy_weights

__all__ = [
    "InfeasibleError",
    "SolveResult",
    "PreparedPoints",
    "DistortionSOCP",
    "update_frames",
    "similarity_rows",
    "reproduces_affine",
]

log = logging.getLogger(__name__)

_KINDS = ("iso", "conf")
_ENERGIES = (None, "arap", "biharmonic", "arap+biharmonic")
_CACHE_SIZE = 16

_CLARABEL_STATUS = {
    "Solved": "solved",
    "AlmostSolved": "almost_solved",
    "PrimalInfeasible": "infeasible",
    "AlmostPrimalInfeasible": "infeasible",
    "DualInfeasible": "unbounded",
    "AlmostDualInfeasible": "unbounded",
    "MaxIterations": "max_iterations",
    "MaxTime": "max_time",
    "NumericalError": "numerical_error",
    "InsufficientProgress": "insufficient_progress",
    "CallbackTerminated": "terminated",
    "Unsolved": "unsolved",
}
_CVXPY_STATUS = {
    "optimal": "solved",
    "optimal_inaccurate": "almost_solved",
    "infeasible": "infeasible",
    "infeasible_inaccurate": "infeasible",
    "unbounded": "unbounded",
    "unbounded_inaccurate": "unbounded",
    "user_limit": "max_iterations",
    "solver_error": "numerical_error",
}


class InfeasibleError(RuntimeError):
    """Hard positional constraints and the distortion constraints admit no common solution."""


@dataclass
class SolveResult:
    """Outcome of one cone program.

    Attributes:
        theta: ``(n + 3, 2)`` float64 stacked parameters (see :meth:`PlanarMap.set_theta`);
            NaN when the problem was reported infeasible (a certificate, not a point).
            Use it only when ``ok``.
        status: ``'solved'``, ``'almost_solved'`` (reduced accuracy), ``'infeasible'``,
            ``'unbounded'``, ``'max_iterations'``, ``'max_time'``, ``'numerical_error'``, ...
        ok: ``status == 'solved'`` (or ``'almost_solved'`` with ``accept_almost=True``) and
            the constraints hold at the points to the solver tolerance.
        iterations: interior-point iterations.
        seconds: solver time; setup_seconds: assembly + solver setup time.
        objective: the full objective (constants included), ``nan`` if not solved.
        n_constraints: rows of the cone program (all cones).
        violation: largest constraint violation of ``theta`` at the constrained points,
            measured directly on ``J_S``, ``J_A`` (0 if feasible).
    """

    theta: torch.Tensor
    status: str
    ok: bool
    iterations: int
    seconds: float
    setup_seconds: float
    objective: float
    n_constraints: int
    violation: float = float("nan")
    info: Dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class PreparedPoints:
    """Feature derivative rows of a point set, reusable across solves.

    Attributes:
        points: ``(m, 2)`` float64 model units.
        Dx, Dy: ``(m, n + 3)`` CSR; ``Dx @ theta = (u_x, v_x)``, ``Dy @ theta = (u_y, v_y)``.
    """

    points: torch.Tensor
    Dx: sp.csr_matrix
    Dy: sp.csr_matrix

    def subset(self, index: Any) -> "PreparedPoints":
        """Rows ``index`` (``(k,)`` long indices or a bool mask of length ``m``)."""
        idx = torch.as_tensor(np.asarray(index.cpu() if isinstance(index, torch.Tensor) else index))
        if idx.dtype == torch.bool:
            if idx.shape != (len(self),):
                raise ValueError(f"index: a mask must have shape ({len(self)},), got {tuple(idx.shape)}")
            idx = torch.nonzero(idx, as_tuple=True)[0]
        if idx.ndim != 1 or idx.is_floating_point():
            raise ValueError("index: expected 1D integer indices or a bool mask")
        if idx.numel() and (int(idx.min()) < -len(self) or int(idx.max()) >= len(self)):
            raise ValueError(f"index: out of range for {len(self)} points")
        ii = idx.long().numpy()
        return PreparedPoints(self.points[idx.long()], self.Dx[ii], self.Dy[ii])

    def __len__(self) -> int:
        return int(self.points.shape[0])


def update_frames(JS: Any, eps: float = 1e-12) -> torch.Tensor:
    """Frames of eq. (27): ``d = J_S / |J_S|``; ``(1, 0)`` where ``|J_S| <= eps``.

    ``JS: (m, 2)`` similarity parts (eq. 19) at the points -> ``(m, 2)`` float64 unit frames.
    """
    t = check_finite(as_tensor(JS, "JS", dtype=torch.float64), "JS")
    if t.ndim != 2 or t.shape[-1] != 2:
        raise ValueError(f"JS: expected shape (m, 2), got {tuple(t.shape)}")
    nrm = torch.linalg.vector_norm(t, dim=-1, keepdim=True)
    ok = nrm > eps
    d = t / torch.where(ok, nrm, torch.ones_like(nrm))
    rest = torch.zeros_like(t)
    rest[:, 0] = 1.0
    return torch.where(ok, d, rest)


def similarity_rows(Dx: sp.spmatrix, Dy: sp.spmatrix) -> Tuple[sp.csr_matrix, ...]:
    """Linear maps of eq. (19) on the flat ``theta`` (``[theta[:, 0]; theta[:, 1]]``, ``2p``).

    ``Dx, Dy: (m, p)`` -> ``(JS1, JS2, JA1, JA2)``, each ``(m, 2p)`` CSR, with
    ``J_S = (JS1, JS2) @ flat`` and ``J_A = (JA1, JA2) @ flat``.
    """
    hx, hy = 0.5 * sp.csr_matrix(Dx), 0.5 * sp.csr_matrix(Dy)
    JS1 = sp.hstack([hx, hy], format="csr")    # (u_x + v_y) / 2
    JS2 = sp.hstack([hy, -hx], format="csr")   # (u_y - v_x) / 2
    JA1 = sp.hstack([hx, -hy], format="csr")   # (u_x - v_y) / 2
    JA2 = sp.hstack([hy, hx], format="csr")    # (u_y + v_x) / 2
    return JS1, JS2, JA1, JA2


class _Rows:
    """Constraint rows as COO triplets, appended block by block (slack ``b - A z``)."""

    def __init__(self) -> None:
        self.r: List[np.ndarray] = []
        self.c: List[np.ndarray] = []
        self.v: List[np.ndarray] = []
        self.b: List[np.ndarray] = []
        self.n = 0

    def add(self, rows: np.ndarray, cols: np.ndarray, vals: np.ndarray, b: np.ndarray) -> None:
        """``k = len(b)`` rows; ``rows`` are local indices ``0..k-1``."""
        self.r.append(np.asarray(rows, dtype=np.int64) + self.n)
        self.c.append(np.asarray(cols, dtype=np.int64))
        self.v.append(np.asarray(vals, dtype=np.float64))
        self.b.append(np.asarray(b, dtype=np.float64))
        self.n += int(len(b))

    def add_soc3(self, k: int, parts: Sequence[Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]) -> None:
        """``k`` cones of size 3; ``parts[j] = (cone index, cols, vals, b (k,))`` for row ``j``."""
        rows, cols, vals = [], [], []
        for j, (ri, ci, vi, _) in enumerate(parts):
            rows.append(3 * np.asarray(ri, dtype=np.int64) + j)
            cols.append(ci)
            vals.append(vi)
        b = np.stack([p[3] for p in parts], axis=1).reshape(-1)
        self.add(np.concatenate(rows), np.concatenate(cols), np.concatenate(vals), b)

    def triplets(self, offset: int) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        """All entries with rows shifted by ``offset``."""
        if not self.r:
            z = np.zeros(0, np.int64)
            return z, z, np.zeros(0)
        return np.concatenate(self.r) + offset, np.concatenate(self.c), np.concatenate(self.v)


def _split(D: sp.csr_matrix, colmap: np.ndarray) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Entries of the CSR ``D: (k, p)`` on free columns: ``(row, variable index, value)``."""
    rows = np.repeat(np.arange(D.shape[0], dtype=np.int64), np.diff(D.indptr))
    vi = colmap[D.indices]
    keep = vi >= 0
    return rows[keep], vi[keep], D.data[keep]


def _scaled(pairs: Sequence[Tuple[np.ndarray, Any]], f: float) -> Tuple[Tuple[np.ndarray, Any], ...]:
    """``(cols, vals)`` pairs with the values multiplied by ``f``."""
    return tuple((c, f * np.asarray(v)) for c, v in pairs)


def _rep(k: int, *cols_vals: Tuple[np.ndarray, Any]) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Triplets ``(i, col_i, val_i)`` for ``i < k`` from pairs of ``(cols (k,), vals)``."""
    i = np.arange(k)
    rows = np.concatenate([i] * len(cols_vals)) if cols_vals else np.zeros(0, np.int64)
    cols = np.concatenate([c for c, _ in cols_vals]) if cols_vals else np.zeros(0, np.int64)
    vals = np.concatenate([np.broadcast_to(np.asarray(v, dtype=np.float64), (k,)) for _, v in cols_vals]) \
        if cols_vals else np.zeros(0)
    return rows, cols, vals


class DistortionSOCP:
    """The SOCP of eq. (18) for one basis, built once, solved per step.

    Args:
        basis: the basis of the map.
        kind: ``"iso"`` (isometric, eqs. 23 and 26) or ``"conf"`` (conformal, eq. 28).
        K: distortion bound at the points, ``>= 1``.
        delta: conformal lower bound on the smallest singular value (28b), ``> 0``; default
            0.1 (ignored for ``kind="iso"``, where (26) bounds ``sigma >= 1/K``).
        energy: regulariser ``None``, ``"arap"`` (eq. 33), ``"biharmonic"`` (eq. 31) or
            ``"arap+biharmonic"``; weighted by ``lam`` (the biharmonic part by ``lam_bh``,
            default ``lam``). ARAP is the plain sum of eq. (33) over the ARAP points.
        lam: regulariser weight ``>= 0``.
        arap_points: ``(R, 2)`` points ``r_s`` of eq. (33); default about 100 equally spread
            points (:func:`torchppm.energies.spread_points`).
        positional: ``"soft"`` (energy) or ``"hard"`` (equalities ``f(p_l) = q_l``).
        positional_energy: ``"norm"`` (eq. 29/30) or ``"quadratic"``; soft only.
        optimise_affine: if ``False`` the affine part is fixed at the identity. With a basis
            that reproduces affine maps it is fixed anyway (same maps, unique ``theta``).
        solver_settings: Clarabel settings overriding the defaults (``verbose=False``), e.g.
            ``{"tol_gap_rel": 1e-9, "max_iter": 100}``.
        lam_bh: biharmonic weight in ``"arap+biharmonic"`` (default ``lam``).
        n_quad: quadrature panels for the biharmonic form (see :func:`biharmonic_form`).
        Q: a precomputed biharmonic form ``(n + 3, n + 3)`` (skips the quadrature).
        accept_almost: also report ``ok=True`` on Clarabel's reduced-accuracy ``AlmostSolved``.
    """

    def __init__(self, basis: Basis, kind: str = "iso", K: float = 3.0, delta: Optional[float] = None,
                 energy: Optional[str] = "arap", lam: float = 1e-2, arap_points: Optional[Any] = None,
                 positional: str = "soft", positional_energy: str = "norm",
                 optimise_affine: bool = True, solver_settings: Optional[Dict[str, Any]] = None,
                 lam_bh: Optional[float] = None, n_quad: Optional[int] = None,
                 Q: Optional[sp.spmatrix] = None, accept_almost: bool = False) -> None:
        if not isinstance(basis, Basis):
            raise ValueError(f"basis: expected a torchppm basis, got {type(basis).__name__}")
        if kind not in _KINDS:
            raise ValueError(f"kind: expected 'iso' or 'conf', got {kind!r}")
        if energy not in _ENERGIES:
            raise ValueError(f"energy: expected one of {_ENERGIES}, got {energy!r}")
        if positional not in ("soft", "hard"):
            raise ValueError(f"positional: expected 'soft' or 'hard', got {positional!r}")
        if positional_energy not in ("norm", "quadratic"):
            raise ValueError(f"positional_energy: expected 'norm' or 'quadratic', got {positional_energy!r}")
        self.basis = basis
        self.kind = kind
        self.K = check_K(K, "K")
        d = 0.1 if delta is None else delta
        try:
            d = float(d)
        except Exception as exc:
            raise ValueError(f"delta: expected a positive number, got {delta!r}") from exc
        if not math.isfinite(d) or d <= 0:
            raise ValueError(f"delta: the conformal sigma bound must be finite and > 0, got {delta!r}")
        self.delta = d
        self.lam = _nonneg(lam, "lam")
        self.lam_bh = self.lam if lam_bh is None else _nonneg(lam_bh, "lam_bh")
        self.energy = energy
        self.positional = positional
        self.positional_energy = positional_energy
        self.optimise_affine = bool(optimise_affine)
        self.accept_almost = bool(accept_almost)
        self.solver_settings = dict(solver_settings or {})
        fast = {} if "iterative_refinement_enable" in self.solver_settings else {"iterative_refinement_enable": False}
        self._settings = self._make_settings({**fast, **self.solver_settings})
        # careful settings for a second attempt (None when the user chose refinement himself)
        self._robust = self._make_settings(self.solver_settings) if fast else None
        n = basis.n
        self.n, self.p = n, n + 3
        p = self.p
        # free entries of flat theta = [theta[:, 0]; theta[:, 1]] and the fixed part theta0.
        # A basis that reproduces affine maps (B-splines) makes the affine columns redundant:
        # the optimum is then unique in f only and the KKT system singular, so the affine part
        # is fixed at the identity -- the same set of maps, a unique theta (``affine_free``).
        self.affine_free = self.optimise_affine and not basis.reproduces_affine
        if self.affine_free:
            self._free = np.arange(2 * p)
        else:
            self._free = np.concatenate([np.arange(n), p + np.arange(n)])
        self._theta0 = np.zeros(2 * p)
        if not self.affine_free:
            self._theta0[n] = 1.0          # u = x  (A00)
            self._theta0[p + n + 1] = 1.0  # v = y  (A11)
        self.nf = int(self._free.shape[0])
        self._colmap = np.full(2 * p, -1, dtype=np.int64)  # flat theta index -> variable index
        self._colmap[self._free] = np.arange(self.nf)
        # fixed objective parts, in flat theta space (2p)
        self._H_fixed = sp.csr_matrix((2 * p, 2 * p))
        self.arap_points: Optional[torch.Tensor] = None
        self._arap_rows: Optional[Tuple[sp.csr_matrix, ...]] = None
        self.Q: Optional[sp.csr_matrix] = None
        if energy in ("arap", "arap+biharmonic"):
            ap = spread_points(basis.domain, 100) if arap_points is None else \
                check_points(arap_points, "arap_points", allow_batch=False)
            if ap.shape[0] == 0:
                raise ValueError("arap_points: need at least one point")
            self.arap_points = ap
            Dx, Dy = arap_terms(basis, ap)
            self._arap_rows = similarity_rows(Dx, Dy)
            # eq. (33): |J_A|^2 + |J_S - d|^2 = (|grad u|^2 + |grad v|^2) / 2 - 2 d . J_S + |d|^2;
            # the quadratic part is separable in u and v (kept exactly block diagonal).
            Ga = 0.5 * (Dx.T @ Dx + Dy.T @ Dy)
            self._H_fixed = self._H_fixed + self.lam * sp.block_diag([Ga, Ga], format="csr")
        if energy in ("biharmonic", "arap+biharmonic"):
            if Q is None:
                Q = biharmonic_form(basis, n_quad)
            if not sp.issparse(Q) and not isinstance(Q, np.ndarray):
                raise ValueError("Q: expected a sparse (n + 3, n + 3) matrix")
            if Q.shape != (p, p):
                raise ValueError(f"Q: expected shape ({p}, {p}), got {Q.shape}")
            self.Q = sp.csr_matrix(Q)
            self._H_fixed = self._H_fixed + self.lam_bh * sp.block_diag([self.Q, self.Q], format="csr")  # eq. (31)
        self._H_fixed = sp.csr_matrix(self._H_fixed)
        # the fixed regularisers restricted to the free variables (theta = S x + theta0)
        free, th0 = self._free, self._theta0
        self._fixed_Hf_csr = sp.csr_matrix(self._H_fixed[free][:, free])
        self._fixed_Hf = self._fixed_Hf_csr.tocoo()
        self._fixed_g = 2.0 * (self._H_fixed @ th0)[free]
        self._fixed_c = float(th0 @ (self._H_fixed @ th0))
        self._cache: "OrderedDict[bytes, PreparedPoints]" = OrderedDict()
        self.reuse_solver = True
        self._handles: Optional[Tuple[bytes, sp.csr_matrix]] = None
        self._solver: Optional[Tuple[Any, ...]] = None  # (key, P, A, clarabel solver)

    # ------------------------------------------------------------------ helpers
    @staticmethod
    def _make_settings(overrides: Dict[str, Any]) -> Any:
        s = clarabel.DefaultSettings()
        s.verbose = False
        s.presolve_enable = False  # nothing to presolve here, and it forbids data updates
        for k, v in overrides.items():
            if not hasattr(s, k):
                raise ValueError(f"solver_settings: unknown Clarabel setting {k!r}")
            setattr(s, k, v)
        return s

    def prepare(self, points: Any) -> PreparedPoints:
        """Evaluate the feature derivative rows at ``points: (m, 2)`` once (see module doc)."""
        if isinstance(points, PreparedPoints):
            if points.Dx.shape[1] != self.p:
                raise ValueError(f"points: prepared for {points.Dx.shape[1] - 3} basis functions, not {self.n}")
            return points
        pts = check_points(points, "points", allow_batch=False)
        key = hashlib.sha1(pts.cpu().numpy().tobytes()).digest() + bytes(str(tuple(pts.shape)), "ascii")
        hit = self._cache.get(key)
        if hit is not None:
            self._cache.move_to_end(key)
            return hit
        _, Dx, Dy = feature_design(self.basis, pts)
        out = PreparedPoints(pts.clone(), Dx, Dy)
        self._cache[key] = out
        if len(self._cache) > _CACHE_SIZE:
            self._cache.popitem(last=False)
        return out

    def _handle_rows(self, src: np.ndarray) -> sp.csr_matrix:
        """Feature values ``Phi: (L, p)`` at the handle sources (cached: handles rarely move)."""
        if src.shape[0] == 0:
            return sp.csr_matrix((0, self.p))
        key = src.tobytes()
        if self._handles is not None and self._handles[0] == key:
            return self._handles[1]
        Phi = sp.csr_matrix(feature_design(self.basis, torch.from_numpy(src))[0])
        self._handles = (key, Phi)
        return Phi

    def similarity(self, theta: Any, points: Any) -> Tuple[torch.Tensor, torch.Tensor]:
        """``J_S``, ``J_A`` (eq. 19) of ``theta: (n + 3, 2)`` at ``points`` -> ``(m, 2)`` each."""
        pp = self.prepare(points)
        flat = theta_to_numpy(theta, self.p).T.reshape(-1)
        JS1, JS2, JA1, JA2 = similarity_rows(pp.Dx, pp.Dy)
        JS = np.stack([JS1 @ flat, JS2 @ flat], 1)
        JA = np.stack([JA1 @ flat, JA2 @ flat], 1)
        return torch.from_numpy(JS), torch.from_numpy(JA)

    def violation(self, theta: Any, points: Any, frames: Optional[Any] = None) -> float:
        """Largest violation of the distortion constraints of ``theta`` at ``points`` (0 if
        feasible), measured on ``|J_S|``, ``|J_A|`` directly (auxiliaries eliminated)."""
        pp = self.prepare(points)
        d = _frames(frames, len(pp), "frames")
        JS, JA = (t.numpy() for t in self.similarity(theta, pp))
        return _violation(self.kind, self.K, self.delta, JS, JA, d)

    def _inputs(self, points: Any, frames: Any, src: Any, dst: Any, arap_frames: Any, prox: Any,
                weights: Any):
        pp = self.prepare(points)
        m = len(pp)
        d = _frames(frames, m, "frames")
        if (src is None) != (dst is None):
            raise ValueError("src: give both src and dst handles, or neither")
        if src is not None:
            s = check_points(src, "src", allow_batch=False)
            q = check_points(dst, "dst", allow_batch=False)
            if s.shape != q.shape:
                raise ValueError(f"dst: expected the shape of src {tuple(s.shape)}, got {tuple(q.shape)}")
            L = s.shape[0]
        else:
            s = q = torch.zeros(0, 2, dtype=torch.float64)
            L = 0
        if weights is not None and L == 0:
            raise ValueError("weights: given without handles")
        w = np.ones(L) if weights is None else _handle_weights(weights, L)
        R = 0 if self.arap_points is None else self.arap_points.shape[0]
        ad = _frames(arap_frames, R, "arap_frames") if R else None
        if arap_frames is not None and R == 0:
            raise ValueError("arap_frames: given but the energy has no ARAP term")
        px = None
        if prox is not None:
            if not isinstance(prox, (tuple, list)) or len(prox) != 3:
                raise ValueError("prox: expected a tuple (theta_hat (n+3, 2), M (n+3, n+3), weight)")
            th_hat = theta_to_numpy(prox[0], self.p, "prox theta_hat")
            M = prox[1]
            if not (sp.issparse(M) or isinstance(M, np.ndarray)) or M.shape != (self.p, self.p):
                raise ValueError(f"prox: M must be a ({self.p}, {self.p}) PSD matrix")
            M = sp.csr_matrix(M, dtype=np.float64)
            if not np.isfinite(M.data).all():
                raise ValueError("prox: M contains NaN or inf")
            pw = _nonneg(prox[2], "prox weight")
            px = (th_hat, M, pw)
        if self.positional == "soft" and L == 0 and self.energy is None and px is None:
            log.debug("DistortionSOCP: empty objective (feasibility problem)")
        return pp, d, s.numpy(), q.numpy(), w, ad, px

    def _objective(self, Phi: sp.csr_matrix, q: np.ndarray, w: np.ndarray, ad: Optional[np.ndarray],
                   px) -> Tuple[Optional[sp.csr_matrix], np.ndarray, float]:
        """Per-solve part of ``theta^T H theta + g^T theta + c`` over flat theta (``2p``);
        ``H`` excludes the fixed regularisers (``None`` when there is no per-solve part)."""
        p = self.p
        H: Optional[sp.csr_matrix] = None
        g = np.zeros(2 * p)
        c = 0.0
        if self._arap_rows is not None:  # linear part of eq. (33): -2 lam d . J_S + lam |d|^2
            JS1, JS2 = self._arap_rows[0], self._arap_rows[1]
            g = g - 2.0 * self.lam * (JS1.T @ ad[:, 0] + JS2.T @ ad[:, 1])
            c += self.lam * float((ad ** 2).sum())
        if self.positional == "soft" and self.positional_energy == "quadratic" and q.shape[0]:
            PW = Phi.T @ sp.diags(w)
            G = PW @ Phi
            H = sp.block_diag([G, G], format="csr")
            g = g - 2.0 * np.concatenate([PW @ q[:, 0], PW @ q[:, 1]])
            c += float(w @ (q ** 2).sum(1))
        if px is not None:
            th_hat, M, pw = px
            M2 = sp.block_diag([M, M], format="csr")
            flat_hat = th_hat.T.reshape(-1)
            H = pw * M2 if H is None else H + pw * M2
            g = g - 2.0 * pw * (M2 @ flat_hat)
            c += pw * float(flat_hat @ (M2 @ flat_hat))
        return H, g, c

    def _reduced_objective(self, Phi: sp.csr_matrix, q: np.ndarray, w: np.ndarray, ad: Optional[np.ndarray],
                           px) -> Tuple[sp.coo_matrix, np.ndarray, float]:
        """Objective over the free variables ``x``: ``x^T Hf x + gf^T x + c`` (fixed parts cached)."""
        free, th0 = self._free, self._theta0
        Hv, g, c = self._objective(Phi, q, w, ad, px)
        gf = self._fixed_g + g[free]
        c = c + self._fixed_c + float(g @ th0)
        if Hv is None:
            return self._fixed_Hf, gf, c
        gf = gf + 2.0 * (Hv @ th0)[free]
        c = c + float(th0 @ (Hv @ th0))
        Hf = (self._fixed_Hf_csr + Hv[free][:, free]).tocoo()
        return Hf, gf, c

    # ------------------------------------------------------------------ direct Clarabel path
    def solve(self, points: Any, frames: Any = None, src: Any = None, dst: Any = None,
              arap_frames: Any = None, prox: Any = None, weights: Any = None) -> SolveResult:
        """Solve one step with Clarabel.

        Args:
            points: ``(m, 2)`` constrained points (the active set ``Z' u Z''``) or a
                :class:`PreparedPoints`; ``m`` may be 0.
            frames: ``(m, 2)`` unit frames ``d_i`` of (26) / (28); default ``(1, 0)``.
            src, dst: ``(L, 2)`` handle sources ``p_l`` and targets ``q_l`` (model units).
            arap_frames: ``(R, 2)`` frames ``d_s`` at the ARAP points (default ``(1, 0)``).
            prox: ``(theta_hat (n+3, 2), M (n+3, n+3) PSD, weight)``: adds
                ``weight * sum_k (theta - theta_hat)[:, k]^T M (theta - theta_hat)[:, k]``.
            weights: ``(L,)`` non-negative per-handle weights (default 1).
        Returns:
            :class:`SolveResult`; ``ok=False`` with the status on anything but success.
        Raises:
            InfeasibleError: hard positional constraints and the distortion bound conflict.
        """
        t0 = time.perf_counter()
        pp, d, s, q, w, ad, px = self._inputs(points, frames, src, dst, arap_frames, prox, weights)
        P, qv, A, b, cones, c, layout = self._assemble(pp, d, s, q, w, ad, px)
        solver = self._get_solver(P, qv, A, b, cones, layout)
        t1 = time.perf_counter()
        sol = solver.solve()
        t2 = time.perf_counter()
        status = _CLARABEL_STATUS.get(str(sol.status), str(sol.status).lower())
        iters, secs = int(sol.iterations), t2 - t1
        if status != "solved" and self._robust is not None:
            # fast settings (no iterative refinement) did not succeed: confirm or fix the
            # verdict with Clarabel's careful defaults on a fresh solver
            log.info("DistortionSOCP: status %s with fast settings; re-solving with iterative refinement", status)
            t3 = time.perf_counter()
            solver = clarabel.DefaultSolver(P, qv, A, b, cones, self._robust)
            sol = solver.solve()
            t4 = time.perf_counter()
            status = _CLARABEL_STATUS.get(str(sol.status), str(sol.status).lower())
            iters, secs = iters + int(sol.iterations), secs + (t4 - t3)
            layout["retried"] = 1
            self._solver = None
        x = np.asarray(sol.x, dtype=np.float64)
        flat = self._theta0.copy()
        flat[self._free] = x[: self.nf]
        obj = float(sol.obj_val) + c if status in ("solved", "almost_solved") else float("nan")
        return self._finish(flat, status, iters, secs, t1 - t0, obj, A.shape[0],
                            pp, d, s, q, "clarabel", layout)

    def _get_solver(self, P: sp.csc_matrix, qv: np.ndarray, A: sp.csc_matrix, b: np.ndarray,
                    cones: List[Any], layout: Dict[str, int]) -> Any:
        """A Clarabel solver for the data: the previous one updated in place when the sparsity
        pattern and cones are unchanged (skips the symbolic KKT setup), else a new one."""
        key = (layout["n_variables"], layout["n_zero"], layout["n_nonneg"], layout["n_soc"], A.shape)
        if self.reuse_solver and self._solver is not None:
            old_key, oP, oA, solver = self._solver
            if (old_key == key and np.array_equal(oP.indptr, P.indptr) and np.array_equal(oP.indices, P.indices)
                    and np.array_equal(oA.indptr, A.indptr) and np.array_equal(oA.indices, A.indices)):
                try:
                    solver.update(P=P.data.copy(), q=qv, A=A.data.copy(), b=b)
                    layout["reused_solver"] = 1
                    return solver
                except Exception as exc:  # pragma: no cover - depends on the Clarabel build
                    log.debug("DistortionSOCP: Clarabel data update failed (%s); rebuilding", exc)
        solver = clarabel.DefaultSolver(P, qv, A, b, cones, self._settings)
        layout["reused_solver"] = 0
        if self.reuse_solver and solver.is_data_update_allowed():
            self._solver = (key, P, A, solver)
        return solver

    def _finish(self, flat: np.ndarray, status: str, iters: int, secs: float, setup: float, obj: float,
                ncons: int, pp: PreparedPoints, d: np.ndarray, s: np.ndarray, q: np.ndarray,
                backend: str, layout: Dict[str, int]) -> SolveResult:
        if status == "infeasible" and self.positional == "hard" and s.shape[0]:
            raise InfeasibleError(
                f"hard positional constraints are infeasible with the {self.kind} distortion bound "
                f"K={self.K:g} at {len(pp)} constrained points ({backend}). The convexified problem "
                "uses frames d_i, so one cannot tell whether the handles ask for more distortion "
                "than K allows or the frames are badly chosen (paper Sec. 7); use soft positional "
                "constraints, move the handles back, or update the frames.")
        theta = flat.reshape(2, self.p).T.copy()
        if status == "infeasible":
            theta[:] = np.nan
        viol = float("nan")
        if np.isfinite(theta).all():
            JS1, JS2, JA1, JA2 = similarity_rows(pp.Dx, pp.Dy)
            JS = np.stack([JS1 @ flat, JS2 @ flat], 1)
            JA = np.stack([JA1 @ flat, JA2 @ flat], 1)
            viol = _violation(self.kind, self.K, self.delta, JS, JA, d)
            if self.positional == "hard" and s.shape[0]:
                viol = max(viol, float(np.abs(self._handle_rows(s) @ theta - q).max()))
        good = status == "solved" or (status == "almost_solved" and self.accept_almost)
        tol = 1e-6 * max(1.0, self.K)
        if good and not viol <= tol:
            log.warning("DistortionSOCP: %s reported %s but the constraints are violated by %.3g",
                        backend, status, viol)
            good = False
        if not good:
            log.info("DistortionSOCP: %s status %s (violation %.3g)", backend, status, viol)
        return SolveResult(torch.from_numpy(theta), status, bool(good), iters, float(secs), float(setup),
                           obj, int(ncons), viol, {"backend": backend, **layout})

    def _assemble(self, pp: PreparedPoints, d: np.ndarray, src: np.ndarray, q: np.ndarray,
                  w: np.ndarray, ad: Optional[np.ndarray], px):
        """Clarabel data ``(P, q, A, b, cones, constant, layout)`` (see module doc).

        Variables ``z = [x (nf) | g (4m) | s (m, iso) | r (L, norm)]`` where
        ``g_i = (u_x, u_y, v_x, v_y)(z_i)`` are lifted gradients tied to ``x`` by equality
        rows, so every cone touches a handful of local variables only.
        """
        m, L, nf, p = len(pp), src.shape[0], self.nf, self.p
        th0, cmap = self._theta0, self._colmap
        cu, cv = cmap[:p], cmap[p:]
        th0u, th0v = th0[:p], th0[p:]
        iso = self.kind == "iso"
        soft_norm = self.positional == "soft" and self.positional_energy == "norm"
        col_g = nf
        col_s = col_g + 4 * m
        col_r = col_s + (m if iso else 0)
        nz = col_r + (L if soft_norm else 0)
        Phi = self._handle_rows(src)
        # ---- objective: x^T Hf x + gf^T x + c  ->  1/2 z^T P z + qv^T z
        Hf, gf, c = self._reduced_objective(Phi, q, w, ad, px)
        up = Hf.row <= Hf.col
        P = sp.coo_matrix((2.0 * Hf.data[up], (Hf.row[up], Hf.col[up])), shape=(nz, nz)).tocsc()
        qv = np.zeros(nz)
        qv[:nf] = gf
        if soft_norm and L:
            qv[col_r:col_r + L] = w                                   # eq. (30): sum w_l r_l
        zero, nonneg, soc = _Rows(), _Rows(), _Rows()
        if m:
            i = np.arange(m)
            gcol = col_g + 4 * i  # g_i0 = u_x, g_i1 = u_y, g_i2 = v_x, g_i3 = v_y
            # gradient definitions: D x - g = -D theta0  (rows 4 i + j)
            gr, gc, gv = [4 * i, 4 * i + 1, 4 * i + 2, 4 * i + 3], [gcol, gcol + 1, gcol + 2, gcol + 3], \
                [-np.ones(m)] * 4
            gb = np.zeros(4 * m)
            for j, (D, cm, t0) in enumerate(((pp.Dx, cu, th0u), (pp.Dy, cu, th0u),
                                             (pp.Dx, cv, th0v), (pp.Dy, cv, th0v))):
                r, cc, vv = _split(D, cm)
                gr.append(4 * r + j)
                gc.append(cc)
                gv.append(vv)
                gb[j::4] = -(D @ t0)
            zero.add(np.concatenate(gr), np.concatenate(gc), np.concatenate(gv), gb)
            # eq. (19) on g: J_S = ((g0 + g3)/2, (g1 - g2)/2), J_A = ((g0 - g3)/2, (g1 + g2)/2)
            d1, d2 = d[:, 0], d[:, 1]
            dS = ((gcol, 0.5 * d1), (gcol + 1, 0.5 * d2), (gcol + 2, -0.5 * d2), (gcol + 3, 0.5 * d1))
            JA1 = _rep(m, (gcol, -0.5), (gcol + 3, 0.5))   # slack (u_x - v_y)/2
            JA2 = _rep(m, (gcol + 1, -0.5), (gcol + 2, -0.5))  # slack (u_y + v_x)/2
            zm = np.zeros(m)
            if iso:
                scol = col_s + i
                # (26) J_S . d_i - s_i >= 1/K
                nonneg.add(*_rep(m, *_scaled(dS, -1.0), (scol, 1.0)), np.full(m, -1.0 / self.K))
                # (23a) + (23c) with t_i = K - s_i eliminated: |J_S| <= K - s_i
                soc.add_soc3(m, [(*_rep(m, (scol, 1.0)), np.full(m, self.K)),
                                 (*_rep(m, (gcol, -0.5), (gcol + 3, -0.5)), zm),
                                 (*_rep(m, (gcol + 1, -0.5), (gcol + 2, 0.5)), zm)])
                # (23b) |J_A| <= s_i
                soc.add_soc3(m, [(*_rep(m, (scol, -1.0)), zm), (*JA1, zm), (*JA2, zm)])
            else:
                k = (self.K - 1.0) / (self.K + 1.0)
                # (28a) |J_A| <= (K-1)/(K+1) J_S . d_i
                soc.add_soc3(m, [(*_rep(m, *_scaled(dS, -k)), zm), (*JA1, zm), (*JA2, zm)])
                # (28b) |J_A| <= J_S . d_i - delta
                soc.add_soc3(m, [(*_rep(m, *_scaled(dS, -1.0)), np.full(m, -self.delta)), (*JA1, zm), (*JA2, zm)])
        if L:
            ru, cuu, vu = _split(Phi, cu)
            rv, cvv, vv_ = _split(Phi, cv)
            fu, fv = Phi @ th0u, Phi @ th0v
            if self.positional == "hard":  # f(p_l) = q_l
                zero.add(np.concatenate([2 * ru, 2 * rv + 1]), np.concatenate([cuu, cvv]),
                         np.concatenate([vu, vv_]), np.stack([q[:, 0] - fu, q[:, 1] - fv], 1).reshape(-1))
            elif soft_norm:  # eq. (30): |f(p_l) - q_l| <= r_l
                soc.add_soc3(L, [(*_rep(L, (col_r + np.arange(L), -1.0)), np.zeros(L)),
                                 (ru, cuu, -vu, fu - q[:, 0]),
                                 (rv, cvv, -vv_, fv - q[:, 1])])
        cones: List[Any] = []
        if zero.n:
            cones.append(clarabel.ZeroConeT(zero.n))
        if nonneg.n:
            cones.append(clarabel.NonnegativeConeT(nonneg.n))
        cones.extend(clarabel.SecondOrderConeT(3) for _ in range(soc.n // 3))
        nrows = zero.n + nonneg.n + soc.n
        if nrows:
            parts = [zero.triplets(0), nonneg.triplets(zero.n), soc.triplets(zero.n + nonneg.n)]
            A = sp.csc_matrix((np.concatenate([t[2] for t in parts]),
                               (np.concatenate([t[0] for t in parts]), np.concatenate([t[1] for t in parts]))),
                              shape=(nrows, nz))
            b = np.concatenate(zero.b + nonneg.b + soc.b)
        else:  # unconstrained: one trivial non-negative row keeps the solver interface happy
            A = sp.csc_matrix((np.zeros(1), (np.zeros(1, np.int64), np.zeros(1, np.int64))), shape=(1, nz))
            b = np.ones(1)
            cones = [clarabel.NonnegativeConeT(1)]
        layout = {"n_variables": nz, "n_zero": zero.n, "n_nonneg": nonneg.n, "n_soc": soc.n // 3}
        return P, qv, A, b, cones, c, layout

    # ------------------------------------------------------------------ cvxpy reference
    def reference(self, points: Any, frames: Any = None, src: Any = None, dst: Any = None,
                  arap_frames: Any = None, prox: Any = None, weights: Any = None,
                  **solve_kwargs: Any) -> SolveResult:
        """The same problem written independently in cvxpy and solved with CLARABEL.

        Same arguments and result semantics as :meth:`solve` (the test reference; rebuilt
        and re-canonicalised at every call). ``solve_kwargs`` go to ``Problem.solve``.
        """
        import cvxpy as cp

        t0 = time.perf_counter()
        pp, d, s, q, w, ad, px = self._inputs(points, frames, src, dst, arap_frames, prox, weights)
        p, n, m, L = self.p, self.n, len(pp), s.shape[0]
        Tu, Tv = cp.Variable(p), cp.Variable(p)
        cons: List[Any] = []
        if not self.affine_free:
            cons += [Tu[n:] == np.array([1.0, 0.0, 0.0]), Tv[n:] == np.array([0.0, 1.0, 0.0])]

        def parts(Dx, Dy):  # eq. (19)
            ux, uy, vx, vy = Dx @ Tu, Dy @ Tu, Dx @ Tv, Dy @ Tv
            return (ux + vy) / 2, (uy - vx) / 2, (ux - vy) / 2, (uy + vx) / 2

        obj: Any = 0.0
        if m:
            S1, S2, A1, A2 = parts(pp.Dx, pp.Dy)
            dS = cp.multiply(d[:, 0], S1) + cp.multiply(d[:, 1], S2)
            JA = cp.vstack([A1, A2])
            if self.kind == "iso":
                t, sv = cp.Variable(m), cp.Variable(m)
                cons += [cp.SOC(t, cp.vstack([S1, S2]), axis=0),  # (23a)
                         cp.SOC(sv, JA, axis=0),                  # (23b)
                         t + sv <= self.K,                        # (23c)
                         dS - sv >= 1.0 / self.K]                 # (26)
            else:
                k = (self.K - 1.0) / (self.K + 1.0)
                cons += [cp.SOC(k * dS, JA, axis=0),              # (28a)
                         cp.SOC(dS - self.delta, JA, axis=0)]     # (28b)
        if L:
            Phi = feature_design(self.basis, torch.from_numpy(s))[0]
            ru, rv = Phi @ Tu - q[:, 0], Phi @ Tv - q[:, 1]
            if self.positional == "hard":
                cons += [ru == 0, rv == 0]
            elif self.positional_energy == "norm":
                obj = obj + w @ cp.norm(cp.vstack([ru, rv]), 2, axis=0)  # eq. (29)
            else:
                obj = obj + cp.sum(cp.multiply(w, cp.square(ru) + cp.square(rv)))
        if self._arap_rows is not None:  # eq. (33)
            Dx, Dy = arap_terms(self.basis, self.arap_points)
            S1, S2, A1, A2 = parts(Dx, Dy)
            obj = obj + self.lam * (cp.sum_squares(A1) + cp.sum_squares(A2)
                                    + cp.sum_squares(S1 - ad[:, 0]) + cp.sum_squares(S2 - ad[:, 1]))
        if self.Q is not None:  # eq. (31)
            obj = obj + self.lam_bh * (cp.quad_form(Tu, self.Q, assume_PSD=True)
                                       + cp.quad_form(Tv, self.Q, assume_PSD=True))
        if px is not None:
            th_hat, M, pw = px
            obj = obj + pw * (cp.quad_form(Tu - th_hat[:, 0], M, assume_PSD=True)
                              + cp.quad_form(Tv - th_hat[:, 1], M, assume_PSD=True))
        prob = cp.Problem(cp.Minimize(obj), cons)
        try:
            prob.solve(solver=cp.CLARABEL, **solve_kwargs)
            raw = prob.status
        except cp.error.SolverError as exc:
            log.info("DistortionSOCP.reference: cvxpy solver error %s", exc)
            raw = "solver_error"
        t1 = time.perf_counter()
        status = _CVXPY_STATUS.get(raw, raw)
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
        return self._finish(flat, status, iters, secs, setup, obj_v, ncons, pp, d, s, q, "cvxpy", {})


# ---------------------------------------------------------------------- module helpers
def reproduces_affine(basis: Basis) -> bool:
    """Whether ``span{f_i}`` contains ``x``, ``y`` and ``1`` on the domain (the affine part of
    ``theta`` is then redundant). True for :class:`~torchppm.bases.BSplineBasis` (partition of
    unity and linear precision on the whole rectangle); a basis may declare it with a
    ``reproduces_affine`` attribute."""
    flag = getattr(basis, "reproduces_affine", None)
    if flag is not None:
        return bool(flag)
    return basis.name == "bspline"


def _nonneg(v: Any, name: str) -> float:
    try:
        x = float(v)
    except Exception as exc:
        raise ValueError(f"{name}: expected a number >= 0, got {v!r}") from exc
    if not math.isfinite(x) or x < 0:
        raise ValueError(f"{name}: must be finite and >= 0, got {v!r}")
    return x


def _handle_weights(weights: Any, L: int) -> np.ndarray:
    """``(L,)`` non-negative handle weights (shared with :mod:`torchppm.energies`)."""
    return _energy_weights(weights, L)


def _frames(frames: Any, m: int, name: str) -> np.ndarray:
    """``(m, 2)`` unit frames (default ``(1, 0)``); non-unit frames raise ``ValueError``."""
    a = _energy_frames(frames, m, name)
    if m and frames is not None and not np.allclose(np.linalg.norm(a, axis=1), 1.0, atol=1e-6):
        raise ValueError(f"{name}: frames must be unit vectors (use update_frames)")
    return a


def _violation(kind: str, K: float, delta: float, JS: np.ndarray, JA: np.ndarray, d: np.ndarray) -> float:
    """Largest violation of (23)+(26) or (28) with the auxiliaries eliminated."""
    if JS.shape[0] == 0:
        return 0.0
    ns, na = np.linalg.norm(JS, axis=1), np.linalg.norm(JA, axis=1)
    dS = (JS * d).sum(1)
    if kind == "iso":
        v = np.maximum(ns + na - K, 1.0 / K - (dS - na))
    else:
        v = np.maximum(na - (K - 1.0) / (K + 1.0) * dS, na - dS + delta)
    return float(max(0.0, v.max()))
