"""Assembly of the cone program of paper eq. (18) into conic data (a pure function).

``min_x  1/2 z^T P z + q^T z   s.t.  b - A z in C`` with ``C`` a product of cones, in this order:
a zero cone (gradient definitions, hard handles), a non-negative cone ((26)), then
``soc`` second-order cones of size 3 ((23a+c), (23b) / (28a), (28b), (30)).

Variable layout ``z = [x (nf) | g (4m) | s (m, iso only) | r (L, soft norm handles only)]``:

* ``x``: the free entries of ``theta`` (:class:`~torchppm.socp.objective.Parametrisation`,
  component-major: ``u``'s column, then ``v``'s);
* ``g_i = (u_x, u_y, v_x, v_y)(z_i)`` at ``z[nf + 4 i : nf + 4 i + 4]``: lifted gradients at
  the constrained points, tied to ``x`` by the equality rows ``D x - g_i = -D theta0``;
* ``s_i`` at ``z[nf + 4m + i]`` (``kind="iso"``): the bound on ``|J_A|`` of (23b);
* ``r_l`` at ``z[nf + 4m (+ m) + l]``: the residual bounds of eq. (30).

``J_S``, ``J_A`` (eq. 19) are linear in ``g``: ``J_S = ((g0 + g3)/2, (g1 - g2)/2)``,
``J_A = ((g0 - g3)/2, (g1 + g2)/2)``. Constraints per point (frames ``d_i``, unit vectors):

* ``kind="iso"``: (23a) ``|J_S| <= t_i``, (23b) ``|J_A| <= s_i``, (23c) ``t_i + s_i <= K``,
  (26) ``J_S . d_i - s_i >= 1/K`` -- together ``Sigma <= K`` and ``sigma >= 1/K`` with
  ``det J > 0``. ``t_i`` is eliminated exactly: ``|J_S| <= t_i <= K - s_i`` is the single cone
  ``|J_S| <= K - s_i``;
* ``kind="conf"``: (28a) ``|J_A| <= (K-1)/(K+1) J_S . d_i`` (``Sigma / sigma <= K``),
  (28b) ``|J_A| <= J_S . d_i - delta`` (``sigma >= delta > 0``, so ``det J > 0``).

Handles: ``"hard"``: ``f(p_l) = q_l`` (zero cone); soft ``"norm"``: ``|f(p_l) - q_l| <= r_l``
(eq. 30) with ``sum w_l r_l`` in ``q``; soft ``"quadratic"`` lives in the objective only.

Lifting keeps every cone on 4-5 local variables, so each point couples its basis
coefficients once (in the equality rows) instead of in five dense rows; the KKT factorisation
is about 1.5-2x cheaper. Every block is built from COO index arithmetic (no loop over points).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Dict, List, Sequence, Tuple

import numpy as np
import scipy.sparse as sp

from .cones import bound_violation
from .problem import StepData
from .settings import SOCPSettings

if TYPE_CHECKING:  # pragma: no cover
    from .objective import Objective, Parametrisation

__all__ = ["ConeData", "assemble", "similarity_rows", "lifted_parts", "similarity_at", "point_violations",
           "constraint_violation"]


@dataclass(eq=False)
class ConeData:
    """Conic data of one step, backend-neutral (see the module doc for the layout).

    Attributes:
        P: ``(nz, nz)`` CSC, upper triangle of the objective Hessian.
        q: ``(nz,)`` linear objective; constant: the objective's constant term.
        A: ``(rows, nz)`` CSC; b: ``(rows,)``: ``b - A z`` in the cones.
        zero, nonneg: sizes of the zero and non-negative cones (rows in this order);
        soc: number of size-3 second-order cones after them.
        layout: ``n_variables``, ``n_zero``, ``n_nonneg``, ``n_soc`` (``zero == nonneg == 0``
            problems carry one trivial non-negative row ``0 <= 1``, counted in ``nonneg`` but
            not in ``layout``).

    >>> d = ConeData(sp.csc_matrix((1, 1)), np.zeros(1), sp.csc_matrix(np.ones((1, 1))), np.ones(1), 0, 1, 0, 0.0)
    >>> d.n_variables, d.n_rows
    (1, 1)
    """

    P: sp.csc_matrix
    q: np.ndarray
    A: sp.csc_matrix
    b: np.ndarray
    zero: int
    nonneg: int
    soc: int
    constant: float
    layout: Dict[str, int] = field(default_factory=dict)

    @property
    def n_variables(self) -> int:
        """``nz``."""
        return int(self.A.shape[1])

    @property
    def n_rows(self) -> int:
        """Rows of ``A`` (all cones)."""
        return int(self.A.shape[0])


def similarity_rows(Dx: sp.spmatrix, Dy: sp.spmatrix) -> Tuple[sp.csr_matrix, ...]:
    """Linear maps of eq. (19) on the flat ``theta`` (``[theta[:, 0]; theta[:, 1]]``, ``2p``).

    ``Dx, Dy: (m, p)`` -> ``(JS1, JS2, JA1, JA2)``, each ``(m, 2p)`` CSR, with
    ``J_S = (JS1, JS2) @ flat`` and ``J_A = (JA1, JA2) @ flat``.

    >>> Dx, Dy = sp.csr_matrix([[1.0, 0.0]]), sp.csr_matrix([[0.0, 1.0]])  # u = x, v = y
    >>> [float((R @ np.array([1.0, 0.0, 0.0, 1.0]))[0]) for R in similarity_rows(Dx, Dy)]
    [1.0, 0.0, 0.0, 0.0]
    """
    hx, hy = 0.5 * sp.csr_matrix(Dx), 0.5 * sp.csr_matrix(Dy)
    JS1 = sp.hstack([hx, hy], format="csr")    # (u_x + v_y) / 2
    JS2 = sp.hstack([hy, -hx], format="csr")   # (u_y - v_x) / 2
    JA1 = sp.hstack([hx, -hy], format="csr")   # (u_x - v_y) / 2
    JA2 = sp.hstack([hy, hx], format="csr")    # (u_y + v_x) / 2
    return JS1, JS2, JA1, JA2


def lifted_parts(g: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """``J_S``, ``J_A`` (eq. 19), ``(m, 2)`` each, of lifted gradients ``g = (u_x, u_y, v_x, v_y): (m, 4)``.

    >>> [a.tolist() for a in lifted_parts(np.array([[2.0, 0.0, 0.0, 1.0]]))]  # diag(2, 1)
    [[[1.5, 0.0]], [[0.5, 0.0]]]
    """
    JS = np.stack([0.5 * (g[:, 0] + g[:, 3]), 0.5 * (g[:, 1] - g[:, 2])], 1)
    JA = np.stack([0.5 * (g[:, 0] - g[:, 3]), 0.5 * (g[:, 1] + g[:, 2])], 1)
    return JS, JA


def similarity_at(Dx: sp.spmatrix, Dy: sp.spmatrix, theta: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """``J_S``, ``J_A`` (eq. 19), ``(m, 2)`` each, of ``theta: (p, 2)`` at the points of the
    design rows ``Dx, Dy: (m, p)`` (the lifted gradients, then :func:`lifted_parts`).

    >>> JS, JA = similarity_at(sp.csr_matrix([[1.0, 0.0]]), sp.csr_matrix([[0.0, 1.0]]), np.eye(2))  # u = x, v = y
    >>> JS.tolist(), JA.tolist()
    ([[1.0, 0.0]], [[0.0, 0.0]])
    """
    gx, gy = Dx @ theta, Dy @ theta   # (m, 2): (u_x, v_x), (u_y, v_y)
    return lifted_parts(np.stack([gx[:, 0], gy[:, 0], gx[:, 1], gy[:, 1]], 1))


def point_violations(kind: str, K: float, delta: float, JS: np.ndarray, JA: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Per-point violation of (23)+(26) or (28) with the auxiliaries eliminated: ``(m,)``,
    ``<= 0`` where the point satisfies its constraints (negative: the margin).

    ``JS, JA, d: (m, 2)`` similarity parts (eq. 19) and unit frames at the points.

    >>> I, Z = np.array([[1.0, 0.0]]), np.zeros((1, 2))
    >>> point_violations("iso", 2.0, 0.1, np.concatenate([I, 3 * I]), np.concatenate([Z, Z]), np.concatenate([I, I]))
    array([-0.5,  1. ])
    """
    return bound_violation(kind, K, delta, np.linalg.norm(JS, axis=1), np.linalg.norm(JA, axis=1), (JS * d).sum(1))


def constraint_violation(kind: str, K: float, delta: float, JS: np.ndarray, JA: np.ndarray,
                         d: np.ndarray) -> float:
    """Largest violation of (23)+(26) or (28) with the auxiliaries eliminated (0 if feasible).

    ``JS, JA, d: (m, 2)`` similarity parts (eq. 19) and unit frames at the points.

    >>> I, Z = np.array([[1.0, 0.0]]), np.zeros((1, 2))
    >>> constraint_violation("iso", 2.0, 0.1, I, Z, I), constraint_violation("iso", 2.0, 0.1, 3 * I, Z, I)
    (0.0, 1.0)
    """
    if JS.shape[0] == 0:
        return 0.0
    return float(max(0.0, point_violations(kind, K, delta, JS, JA, d).max()))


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


def _gradient_rows(zero: _Rows, step: StepData, param: "Parametrisation", gcol: np.ndarray) -> None:
    """Equality rows ``D x - g_i = -D theta0`` (rows ``4 i + j``) defining the lifted gradients."""
    pp, m, p = step.points, len(step.points), param.p
    cu, cv = param.colmap[:p], param.colmap[p:]
    th0u, th0v = param.theta0[:p], param.theta0[p:]
    i = np.arange(m)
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


def _distortion_cones(nonneg: _Rows, soc: _Rows, settings: SOCPSettings, d: np.ndarray,
                      gcol: np.ndarray, scol: np.ndarray) -> None:
    """The cones of (23a+c), (23b), (26) (iso) or (28a), (28b) (conf) on the lifted gradients."""
    m = d.shape[0]
    K = settings.K
    # eq. (19) on g: J_S = ((g0 + g3)/2, (g1 - g2)/2), J_A = ((g0 - g3)/2, (g1 + g2)/2)
    d1, d2 = d[:, 0], d[:, 1]
    dS = ((gcol, 0.5 * d1), (gcol + 1, 0.5 * d2), (gcol + 2, -0.5 * d2), (gcol + 3, 0.5 * d1))
    JA1 = _rep(m, (gcol, -0.5), (gcol + 3, 0.5))   # slack (u_x - v_y)/2
    JA2 = _rep(m, (gcol + 1, -0.5), (gcol + 2, -0.5))  # slack (u_y + v_x)/2
    zm = np.zeros(m)
    if settings.iso:
        # (26) J_S . d_i - s_i >= 1/K
        nonneg.add(*_rep(m, *_scaled(dS, -1.0), (scol, 1.0)), np.full(m, -1.0 / K))
        # (23a) + (23c) with t_i = K - s_i eliminated: |J_S| <= K - s_i
        soc.add_soc3(m, [(*_rep(m, (scol, 1.0)), np.full(m, K)),
                         (*_rep(m, (gcol, -0.5), (gcol + 3, -0.5)), zm),
                         (*_rep(m, (gcol + 1, -0.5), (gcol + 2, 0.5)), zm)])
        # (23b) |J_A| <= s_i
        soc.add_soc3(m, [(*_rep(m, (scol, -1.0)), zm), (*JA1, zm), (*JA2, zm)])
    else:
        k = (K - 1.0) / (K + 1.0)
        # (28a) |J_A| <= (K-1)/(K+1) J_S . d_i
        soc.add_soc3(m, [(*_rep(m, *_scaled(dS, -k)), zm), (*JA1, zm), (*JA2, zm)])
        # (28b) |J_A| <= J_S . d_i - delta
        soc.add_soc3(m, [(*_rep(m, *_scaled(dS, -1.0)), np.full(m, -settings.delta)), (*JA1, zm), (*JA2, zm)])


def _handle_rows(zero: _Rows, soc: _Rows, settings: SOCPSettings, step: StepData,
                 param: "Parametrisation", col_r: int) -> None:
    """Hard handles ``f(p_l) = q_l`` or the cones of eq. (30) ``|f(p_l) - q_l| <= r_l``."""
    Phi, q, L, p = step.handle_rows, step.dst, step.src.shape[0], param.p
    cu, cv = param.colmap[:p], param.colmap[p:]
    ru, cuu, vu = _split(Phi, cu)
    rv, cvv, vv_ = _split(Phi, cv)
    fu, fv = Phi @ param.theta0[:p], Phi @ param.theta0[p:]
    if settings.positional == "hard":  # f(p_l) = q_l
        zero.add(np.concatenate([2 * ru, 2 * rv + 1]), np.concatenate([cuu, cvv]),
                 np.concatenate([vu, vv_]), np.stack([q[:, 0] - fu, q[:, 1] - fv], 1).reshape(-1))
    elif settings.soft_norm:  # eq. (30): |f(p_l) - q_l| <= r_l
        soc.add_soc3(L, [(*_rep(L, (col_r + np.arange(L), -1.0)), np.zeros(L)),
                         (ru, cuu, -vu, fu - q[:, 0]),
                         (rv, cvv, -vv_, fv - q[:, 1])])


def assemble(settings: SOCPSettings, param: "Parametrisation", step: StepData, objective: "Objective") -> ConeData:
    """Conic data of one step (layout in the module doc). Pure: no state, no solver.

    Args:
        settings: the problem; param: the variables ``x`` of ``theta``.
        step: points, frames, handles of this step; objective: ``x^T H x + g^T x + c``
            (:func:`~torchppm.socp.objective.reduced_objective`).

    >>> from torchppm import BSplineBasis, Domain
    >>> from torchppm.socp import DistortionSOCP
    >>> b = BSplineBasis(Domain.from_shape(9, 9), (4, 4))
    >>> sc = DistortionSOCP(b, energy=None)
    >>> data = sc.cone_data(np.array([[0.5, 0.5], [0.2, 0.7]]))
    >>> data.n_variables, data.zero, data.nonneg, data.soc  # 32 + 4*2 + 2; 8 rows; 2; 2 x 2 cones
    (42, 8, 2, 4)
    """
    m, L, nf = len(step.points), step.src.shape[0], param.nf
    col_g = nf
    col_s = col_g + 4 * m
    col_r = col_s + (m if settings.iso else 0)
    nz = col_r + (L if settings.soft_norm else 0)
    # ---- objective: x^T Hf x + gf^T x + c  ->  1/2 z^T P z + qv^T z
    Hf, gf, c = objective.H, objective.g, objective.c
    up = Hf.row <= Hf.col
    P = sp.coo_matrix((2.0 * Hf.data[up], (Hf.row[up], Hf.col[up])), shape=(nz, nz)).tocsc()
    qv = np.zeros(nz)
    qv[:nf] = gf
    if settings.soft_norm and L:
        qv[col_r:col_r + L] = step.weights                         # eq. (30): sum w_l r_l
    zero, nonneg, soc = _Rows(), _Rows(), _Rows()
    if m:
        i = np.arange(m)
        gcol = col_g + 4 * i  # g_i0 = u_x, g_i1 = u_y, g_i2 = v_x, g_i3 = v_y
        _gradient_rows(zero, step, param, gcol)
        _distortion_cones(nonneg, soc, settings, step.frames, gcol, col_s + i)
    if L:
        _handle_rows(zero, soc, settings, step, param, col_r)
    nrows = zero.n + nonneg.n + soc.n
    layout = {"n_variables": nz, "n_zero": zero.n, "n_nonneg": nonneg.n, "n_soc": soc.n // 3}
    if nrows:
        parts = [zero.triplets(0), nonneg.triplets(zero.n), soc.triplets(zero.n + nonneg.n)]
        A = sp.csc_matrix((np.concatenate([t[2] for t in parts]),
                           (np.concatenate([t[0] for t in parts]), np.concatenate([t[1] for t in parts]))),
                          shape=(nrows, nz))
        b = np.concatenate(zero.b + nonneg.b + soc.b)
        return ConeData(P, qv, A, b, zero.n, nonneg.n, soc.n // 3, c, layout)
    # unconstrained: one trivial non-negative row keeps solver interfaces happy
    A = sp.csc_matrix((np.zeros(1), (np.zeros(1, np.int64), np.zeros(1, np.int64))), shape=(1, nz))
    return ConeData(P, qv, A, np.ones(1), 0, 1, 0, c, layout)
