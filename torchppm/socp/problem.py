"""Values exchanged by the parts of the cone program: the inputs of one step, the raw
backend answer and the result.

* :class:`PreparedPoints`: feature derivative rows of the constrained points, reusable;
* :class:`Prox`: the proximity term of a projection;
* :class:`StepData`: everything one solve needs besides the settings (validated once by
  :func:`make_step`);
* :class:`RawSolution`: what a backend (or the cvxpy reference) returns;
* :class:`SolveResult`: what :meth:`DistortionSOCP.solve` returns;
* :class:`InfeasibleError`: hard handles and the distortion bound conflict.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Dict, Optional

import numpy as np
import scipy.sparse as sp
import torch

from .._checks import as_tensor, check_finite, check_nonneg, check_points
from ..energies import _frames as _energy_frames
from ..energies import _weights as _energy_weights
from ..energies import theta_to_numpy

__all__ = ["InfeasibleError", "PreparedPoints", "Prox", "StepData", "RawSolution", "SolveResult",
           "make_step", "unit_frames"]


class InfeasibleError(RuntimeError):
    """Hard positional constraints and the distortion constraints admit no common solution.

    >>> issubclass(InfeasibleError, RuntimeError)
    True
    """


@dataclass(frozen=True)
class PreparedPoints:
    """Feature derivative rows of a point set, reusable across solves.

    Attributes:
        points: ``(m, 2)`` float64 model units.
        Dx, Dy: ``(m, n + 3)`` CSR; ``Dx @ theta = (u_x, v_x)``, ``Dy @ theta = (u_y, v_y)``.

    >>> from torchppm.energies import feature_design
    >>> from torchppm import BSplineBasis, Domain
    >>> b = BSplineBasis(Domain.from_shape(9, 9), (4, 4))
    >>> pts = torch.tensor([[0.2, 0.2], [0.5, 0.5], [0.8, 0.1]], dtype=torch.float64)
    >>> pp = PreparedPoints(pts, *feature_design(b, pts)[1:])
    >>> len(pp), len(pp.subset([0, 2])), pp.Dx.shape
    (3, 2, (3, 19))
    """

    points: torch.Tensor
    Dx: sp.csr_matrix
    Dy: sp.csr_matrix

    def subset(self, index: Any) -> "PreparedPoints":
        """Rows ``index`` (``(k,)`` long indices or a bool mask of length ``m``).

        >>> from torchppm.energies import feature_design
        >>> from torchppm import BSplineBasis, Domain
        >>> b = BSplineBasis(Domain.from_shape(9, 9), (4, 4))
        >>> pts = torch.rand(5, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
        >>> pp = PreparedPoints(pts, *feature_design(b, pts)[1:])
        >>> len(pp.subset(torch.tensor([True, False, True, False, True])))
        3
        """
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


@dataclass(frozen=True, eq=False)
class Prox:
    """Proximity term ``weight * sum_k (theta - theta_hat)[:, k]^T gram (theta - theta_hat)[:, k]``.

    With ``gram`` the L2 Gram matrix of the features (:func:`torchppm.energies.l2_form`) it is
    ``weight * int_Omega |f_theta - f_hat|^2``, the objective of a projection
    (:class:`torchppm.projection.Projector`). Validated on construction.

    Attributes:
        theta_hat: ``(p, 2)`` float64 numpy, ``p = n + 3`` (tensors and arrays accepted).
        gram: ``(p, p)`` PSD, stored as float64 CSR (sparse or dense accepted).
        weight: ``>= 0``.

    >>> import scipy.sparse as sp
    >>> px = Prox(torch.zeros(5, 2), sp.identity(5), 2)
    >>> px.theta_hat.shape, px.gram.shape, px.weight
    ((5, 2), (5, 5), 2.0)
    """

    theta_hat: Any
    gram: Any
    weight: float = 1.0

    def __post_init__(self) -> None:
        th = check_finite(as_tensor(self.theta_hat, "prox.theta_hat", dtype=torch.float64), "prox.theta_hat")
        if th.ndim != 2 or th.shape[1] != 2:
            raise ValueError(f"prox.theta_hat: expected shape (n + 3, 2), got {tuple(th.shape)}")
        p = int(th.shape[0])
        G = self.gram
        if not (sp.issparse(G) or isinstance(G, np.ndarray)):
            raise TypeError(f"prox.gram: expected a scipy sparse matrix or numpy array, got {type(G).__name__}")
        if G.shape != (p, p):
            raise ValueError(f"prox.gram: must be a ({p}, {p}) PSD matrix, got shape {G.shape}")
        G = sp.csr_matrix(G, dtype=np.float64)
        if not np.isfinite(G.data).all():
            raise ValueError("prox.gram: contains NaN or inf")
        object.__setattr__(self, "theta_hat", th.detach().cpu().numpy().astype(np.float64, copy=True))
        object.__setattr__(self, "gram", G)
        object.__setattr__(self, "weight", check_nonneg(self.weight, "prox.weight"))

    @property
    def p(self) -> int:
        """Rows of ``theta`` (``n + 3``).

        >>> import scipy.sparse as sp
        >>> Prox(torch.zeros(4, 2), sp.identity(4)).p
        4
        """
        return int(self.theta_hat.shape[0])

    @classmethod
    def of(cls, value: Any, p: int) -> "Prox":
        """A :class:`Prox` from itself or a tuple ``(theta_hat, gram, weight)``, checked for ``p`` rows.

        >>> import scipy.sparse as sp
        >>> Prox.of((torch.zeros(4, 2), sp.identity(4), 1.0), 4).weight
        1.0
        """
        if isinstance(value, (tuple, list)):
            if len(value) != 3:
                raise ValueError("prox: expected a Prox or a tuple (theta_hat (n+3, 2), gram (n+3, n+3), weight)")
            value = cls(*value)
        elif not isinstance(value, cls):
            raise TypeError(f"prox: expected a Prox or a tuple (theta_hat, gram, weight), got {type(value).__name__}")
        if value.p != p:
            theta_to_numpy(value.theta_hat, p, "prox.theta_hat")  # raises with the expected shape
        return value


@dataclass(frozen=True, eq=False)
class StepData:
    """The numbers of one solve (validated; see :func:`make_step`).

    Attributes:
        points: the constrained points ``Z' u Z''`` (``m``, may be 0).
        frames: ``(m, 2)`` unit frames ``d_i`` of (26) / (28).
        src, dst: ``(L, 2)`` handle sources ``p_l`` and targets ``q_l``; weights: ``(L,)``.
        handle_rows: ``(L, n + 3)`` CSR feature values ``Phi`` at ``src``.
        arap_frames: ``(R, 2)`` frames ``d_s`` at the ARAP points (``None`` without ARAP).
        prox: the proximity term or ``None``.

    >>> from torchppm import BSplineBasis, Domain
    >>> from torchppm.energies import feature_design
    >>> b = BSplineBasis(Domain.from_shape(9, 9), (4, 4))
    >>> pts = torch.tensor([[0.5, 0.5]], dtype=torch.float64)
    >>> st = make_step(PreparedPoints(pts, *feature_design(b, pts)[1:]), None, None, None, None, None,
    ...                None, p=b.n + 3, n_arap=0, handle_rows=lambda s: feature_design(b, s)[0])
    >>> st.frames.tolist(), st.src.shape
    ([[1.0, 0.0]], (0, 2))
    """

    points: PreparedPoints
    frames: np.ndarray
    src: np.ndarray
    dst: np.ndarray
    weights: np.ndarray
    handle_rows: sp.csr_matrix
    arap_frames: Optional[np.ndarray] = None
    prox: Optional[Prox] = None


def unit_frames(frames: Any, m: int, name: str) -> np.ndarray:
    """``(m, 2)`` unit frames (default ``(1, 0)``); non-unit frames raise ``ValueError``.

    >>> unit_frames(None, 2, "frames").tolist()
    [[1.0, 0.0], [1.0, 0.0]]
    """
    a = _energy_frames(frames, m, name)
    if m and frames is not None and not np.allclose(np.linalg.norm(a, axis=1), 1.0, atol=1e-6):
        raise ValueError(f"{name}: frames must be unit vectors (see torchppm.collocation.normalized_frames)")
    return a


def make_step(points: PreparedPoints, frames: Any, src: Any, dst: Any, arap_frames: Any, prox: Any,
              weights: Any, p: int, n_arap: int, handle_rows: Callable[[np.ndarray], sp.csr_matrix]) -> StepData:
    """Validate the inputs of one solve (see :meth:`DistortionSOCP.solve`) into a :class:`StepData`.

    ``p = n + 3`` rows of ``theta``; ``n_arap``: ARAP points ``R`` of the problem (0: none);
    ``handle_rows(src (L, 2)) -> (L, p)`` the feature rows at the handles.

    >>> from torchppm import BSplineBasis, Domain
    >>> from torchppm.energies import feature_design
    >>> b = BSplineBasis(Domain.from_shape(9, 9), (4, 4))
    >>> e = PreparedPoints(torch.zeros(0, 2, dtype=torch.float64), *feature_design(b, torch.zeros(0, 2))[1:])
    >>> src = torch.tensor([[0.5, 0.5]])
    >>> make_step(e, None, src, src, None, None, None, b.n + 3, 0, lambda s: feature_design(b, s)[0]).weights
    array([1.])
    """
    m = len(points)
    d = unit_frames(frames, m, "frames")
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
    w = np.ones(L) if weights is None else _energy_weights(weights, L)
    ad = unit_frames(arap_frames, n_arap, "arap_frames") if n_arap else None
    if arap_frames is not None and n_arap == 0:
        raise ValueError("arap_frames: given but the energy has no ARAP term")
    px = None if prox is None else Prox.of(prox, p)
    sn = s.numpy()
    return StepData(points, d, sn, q.numpy(), w, handle_rows(sn), ad, px)


@dataclass
class RawSolution:
    """A backend's answer for one set of cone data (see :mod:`torchppm.socp.clarabel_backend`).

    Attributes:
        x: ``(n_variables,)`` float64 primal solution of the solved model.
        status: normalised status (``'solved'``, ``'almost_solved'``, ``'infeasible'``, ...).
        iterations, seconds: solver iterations and time; setup_seconds: the solver's setup time.
        objective: the model's objective value at ``x`` (``nan`` unless solved).
        info: backend details (``reused_solver``, ``retried``, ...).

    >>> RawSolution(np.zeros(3), "solved", 5, 0.01, 0.0, 0.0).status
    'solved'
    """

    x: np.ndarray
    status: str
    iterations: int
    seconds: float
    setup_seconds: float
    objective: float
    info: Dict[str, Any] = field(default_factory=dict)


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

    >>> r = SolveResult(torch.zeros(5, 2), "solved", True, 7, 0.01, 0.002, 0.0, 12)
    >>> r.ok, r.violation != r.violation  # violation defaults to nan
    (True, True)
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
