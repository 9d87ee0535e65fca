"""The quadratic objective of the cone program (paper eqs. 29-33) and the variables it is
written in.

The problem is posed over the stacked linear parameters ``theta: (p, 2)``, ``p = n + 3``
(rows ``[c_1..c_n, A^T row x, A^T row y, b]``, features ``phi = [f_1..f_n, x, y, 1]``), flattened
component-major, ``flat = [theta[:, 0]; theta[:, 1]]`` (``2p``). :class:`Parametrisation`
writes ``flat = S x + theta0`` over the free entries ``x`` (``nf``): all of them, or the
coefficients only with the affine rows fixed at the identity. :class:`Regularisers` holds the
parts built once per basis (ARAP of eq. 33 and biharmonic of eq. 31), and
:func:`reduced_objective` adds the per-step parts (quadratic handles, ARAP frames,
proximity) and restricts the sum to ``x``: ``x^T H x + g^T x + c``.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Optional, Tuple

import numpy as np
import scipy.sparse as sp
import torch

from .._checks import check_points
from ..bases.base import Basis
from ..energies import arap_terms, biharmonic_form, spread_points
from .assembly import similarity_rows
from .problem import StepData
from .settings import SOCPSettings

__all__ = ["Parametrisation", "Regularisers", "Objective", "reduced_objective"]


@dataclass(frozen=True, eq=False)
class Parametrisation:
    """``flat theta = S x + theta0``: which entries of ``flat`` (``2p``) are variables.

    A basis that reproduces affine maps (``basis.reproduces_affine``, B-splines) makes the
    affine rows redundant: the optimum would be unique in ``f`` but not in ``theta`` and the
    KKT system singular, so the affine part is fixed at the identity even when
    ``optimise_affine`` -- the same set of maps, a unique ``theta`` (``affine_free`` says which
    case applies). Compare maps, not coefficients, across formulations.

    Attributes:
        n, p: basis functions and ``p = n + 3``.
        affine_free: whether the affine rows are variables.
        free: ``(nf,)`` indices of the variables in ``flat``; theta0: ``(2p,)`` fixed part.
        colmap: ``(2p,)`` variable index of each ``flat`` entry (``-1``: fixed).

    >>> from torchppm import BSplineBasis, Domain
    >>> par = Parametrisation.of(BSplineBasis(Domain.from_shape(9, 9), (4, 4)), optimise_affine=True)
    >>> par.affine_free, par.nf, par.theta(np.zeros(par.nf))[16:]
    (False, 32, array([[1., 0.],
           [0., 1.],
           [0., 0.]]))
    """

    n: int
    p: int
    affine_free: bool
    free: np.ndarray
    theta0: np.ndarray
    colmap: np.ndarray

    @classmethod
    def of(cls, basis: Basis, optimise_affine: bool) -> "Parametrisation":
        """The parametrisation for ``basis`` (see the class doc)."""
        n = basis.n
        p = n + 3
        affine_free = bool(optimise_affine) and not basis.reproduces_affine
        free = np.arange(2 * p) if affine_free else np.concatenate([np.arange(n), p + np.arange(n)])
        theta0 = np.zeros(2 * p)
        if not affine_free:
            theta0[n] = 1.0          # u = x  (A00)
            theta0[p + n + 1] = 1.0  # v = y  (A11)
        colmap = np.full(2 * p, -1, dtype=np.int64)  # flat theta index -> variable index
        colmap[free] = np.arange(free.shape[0])
        return cls(n, p, affine_free, free, theta0, colmap)

    @property
    def nf(self) -> int:
        """Number of variables ``x``."""
        return int(self.free.shape[0])

    def flat(self, x: np.ndarray) -> np.ndarray:
        """``(2p,)`` flat theta from the first ``nf`` entries of ``x``."""
        flat = self.theta0.copy()
        flat[self.free] = x[: self.nf]
        return flat

    def theta(self, x: np.ndarray) -> np.ndarray:
        """``(p, 2)`` theta from the first ``nf`` entries of ``x``."""
        return self.flat(x).reshape(2, self.p).T.copy()


@dataclass(frozen=True, eq=False)
class Objective:
    """``x^T H x + g^T x + c`` over the variables of a :class:`Parametrisation`.

    Attributes: H: ``(nf, nf)`` COO (symmetric); g: ``(nf,)``; c: constant.

    >>> o = Objective(sp.coo_matrix(np.eye(2)), np.zeros(2), 1.5)
    >>> o.H.shape, o.c
    ((2, 2), 1.5)
    """

    H: sp.coo_matrix
    g: np.ndarray
    c: float


class Regularisers:
    """The fixed (per-basis) part of the objective: ARAP (eq. 33) and biharmonic (eq. 31).

    Args:
        settings: the problem settings (``energy``, ``lam``, ``lam_bh``).
        basis: the basis; param: its :class:`Parametrisation`.
        arap_points: ``(R, 2)`` points ``r_s`` of eq. (33); default about 100 equally spread
            points (:func:`torchppm.energies.spread_points`).
        n_quad: quadrature panels for the biharmonic form; Q: a precomputed ``(p, p)`` form.

    Attributes:
        arap_points: ``(R, 2)`` or ``None``; arap_rows: eq. (19) rows at them (flat theta) or
        ``None``; Q: the biharmonic form or ``None``; H: ``(2p, 2p)`` CSR fixed Hessian part;
        Hx (COO), gx, cx: it restricted to the variables (``x^T Hx x + gx^T x + cx``).

    >>> from torchppm import BSplineBasis, Domain
    >>> b = BSplineBasis(Domain.from_shape(9, 9), (4, 4))
    >>> s = SOCPSettings(energy="arap")
    >>> reg = Regularisers(s, b, Parametrisation.of(b, True), arap_points=torch.rand(5, 2))
    >>> reg.arap_points.shape, reg.Q is None, reg.Hx.shape
    (torch.Size([5, 2]), True, (32, 32))
    """

    def __init__(self, settings: SOCPSettings, basis: Basis, param: Parametrisation,
                 arap_points: Optional[Any] = None, n_quad: Optional[int] = None,
                 Q: Optional[sp.spmatrix] = None) -> None:
        p = param.p
        H = sp.csr_matrix((2 * p, 2 * p))
        self.arap_points: Optional[torch.Tensor] = None
        self.arap_rows: Optional[Tuple[sp.csr_matrix, ...]] = None
        self.Q: Optional[sp.csr_matrix] = None
        if settings.arap:
            ap = spread_points(basis.domain, 100) if arap_points is None else \
                check_points(arap_points, "arap_points", allow_batch=False)
            if ap.shape[0] == 0:
                raise ValueError("arap_points: need at least one point")
            self.arap_points = ap
            Dx, Dy = arap_terms(basis, ap)
            self.arap_rows = similarity_rows(Dx, Dy)
            # eq. (33): |J_A|^2 + |J_S - d|^2 = (|grad u|^2 + |grad v|^2) / 2 - 2 d . J_S + |d|^2;
            # the quadratic part is separable in u and v (kept exactly block diagonal).
            Ga = 0.5 * (Dx.T @ Dx + Dy.T @ Dy)
            H = H + settings.lam * sp.block_diag([Ga, Ga], format="csr")
        if settings.biharmonic:
            if Q is None:
                Q = biharmonic_form(basis, n_quad)
            if not sp.issparse(Q) and not isinstance(Q, np.ndarray):
                raise TypeError(f"Q: expected a sparse ({p}, {p}) matrix, got {type(Q).__name__}")
            if Q.shape != (p, p):
                raise ValueError(f"Q: expected shape ({p}, {p}), got {Q.shape}")
            self.Q = sp.csr_matrix(Q)
            H = H + settings.lam_bh * sp.block_diag([self.Q, self.Q], format="csr")  # eq. (31)
        self.H = sp.csr_matrix(H)
        # the fixed regularisers restricted to the free variables (theta = S x + theta0)
        free, th0 = param.free, param.theta0
        self.Hx_csr = sp.csr_matrix(self.H[free][:, free])
        self.Hx = self.Hx_csr.tocoo()
        self.gx = 2.0 * (self.H @ th0)[free]
        self.cx = float(th0 @ (self.H @ th0))

    @property
    def n_arap(self) -> int:
        """Number ``R`` of ARAP points (0 without ARAP)."""
        return 0 if self.arap_points is None else int(self.arap_points.shape[0])


def _step_terms(settings: SOCPSettings, reg: Regularisers, step: StepData, p: int
                ) -> Tuple[Optional[sp.csr_matrix], np.ndarray, float]:
    """Per-step part of ``theta^T H theta + g^T theta + c`` over flat theta (``2p``);
    ``H`` excludes the fixed regularisers (``None`` when there is no per-step part)."""
    H: Optional[sp.csr_matrix] = None
    g = np.zeros(2 * p)
    c = 0.0
    ad, Phi, q, w = step.arap_frames, step.handle_rows, step.dst, step.weights
    if reg.arap_rows is not None:  # linear part of eq. (33): -2 lam d . J_S + lam |d|^2
        JS1, JS2 = reg.arap_rows[0], reg.arap_rows[1]
        g = g - 2.0 * settings.lam * (JS1.T @ ad[:, 0] + JS2.T @ ad[:, 1])
        c += settings.lam * float((ad ** 2).sum())
    if settings.positional == "soft" and settings.positional_energy == "quadratic" and q.shape[0]:
        PW = Phi.T @ sp.diags(w)
        G = PW @ Phi
        H = sp.block_diag([G, G], format="csr")
        g = g - 2.0 * np.concatenate([PW @ q[:, 0], PW @ q[:, 1]])
        c += float(w @ (q ** 2).sum(1))
    if step.prox is not None:
        th_hat, M, pw = step.prox.theta_hat, step.prox.gram, step.prox.weight
        M2 = sp.block_diag([M, M], format="csr")
        flat_hat = th_hat.T.reshape(-1)
        H = pw * M2 if H is None else H + pw * M2
        g = g - 2.0 * pw * (M2 @ flat_hat)
        c += pw * float(flat_hat @ (M2 @ flat_hat))
    return H, g, c


def reduced_objective(settings: SOCPSettings, param: Parametrisation, reg: Regularisers,
                      step: StepData) -> Objective:
    """The full objective of one step over the variables ``x`` (fixed parts from ``reg``).

    >>> from torchppm import BSplineBasis, Domain
    >>> from torchppm.energies import feature_design
    >>> from torchppm.socp.problem import PreparedPoints, make_step
    >>> b = BSplineBasis(Domain.from_shape(9, 9), (4, 4))
    >>> s, par = SOCPSettings(energy=None, positional_energy="quadratic"), Parametrisation.of(b, True)
    >>> e = PreparedPoints(torch.zeros(0, 2, dtype=torch.float64), *feature_design(b, torch.zeros(0, 2))[1:])
    >>> src = torch.tensor([[0.5, 0.5]])
    >>> st = make_step(e, None, src, src + 0.1, None, None, None, b.n + 3, 0, lambda x: feature_design(b, x)[0])
    >>> round(reduced_objective(s, par, Regularisers(s, b, par), st).c, 6)  # at x = 0 (identity): |(0.1, 0.1)|^2
    0.02
    """
    free, th0 = param.free, param.theta0
    Hv, g, c = _step_terms(settings, reg, step, param.p)
    gf = reg.gx + g[free]
    c = c + reg.cx + float(g @ th0)
    if Hv is None:
        return Objective(reg.Hx, gf, c)
    gf = gf + 2.0 * (Hv @ th0)[free]
    c = c + float(th0 @ (Hv @ th0))
    Hf = (reg.Hx_csr + Hv[free][:, free]).tocoo()
    return Objective(Hf, gf, c)
