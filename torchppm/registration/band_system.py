"""The linear systems of Levenberg-Marquardt steps on B-spline levels, block tridiagonal.

The Gauss-Newton matrix of a B-spline level (:func:`~torchppm.registration.gauss_newton.
gauss_newton_matrix`) is sparse plus, for NCC, a rank-2 correction: ``H = T - U U^T`` with
``T = scale A^T P A + 2 alpha Q`` and ``U`` the mean and normalisation directions (``None`` for
SSD and MI). Cubic B-splines couple coefficients at most 3 grid rows apart, so in the order of
``coeffs.reshape(-1)`` (grid row by grid row, two components each) ``T`` is block tridiagonal
with blocks of 3 grid rows, ``s = 6 g_x`` unknowns. :class:`BlockTridiagonal` keeps those blocks
and solves the damped systems ``(H + lam diag(d)) x = r`` of :func:`~torchppm.registration.
gauss_newton.lm_step` by a block Cholesky factor of ``T + lam diag(d)`` (``k`` sequential
``s x s`` factorisations for ``k = ceil(g_y / 3)`` blocks) and the Woodbury identity for
``- U U^T``, in torch on the matrix's device (the thread pool of the rest of the step; LAPACK's
band Cholesky through scipy runs on OpenBLAS's own threads, whose spinning made the bundled
``misaligned`` pair 18 % slower on its 2-thread levels). Bundled 256^2 level (grid 19, 722
unknowns, 7 blocks of 114): a damped solve (factorisation, Woodbury, substitutions) in 1.8 ms
against 4.6 ms with torch's dense Cholesky; the matrix holds 13 blocks (169k numbers) instead of
the dense 521k.

>>> T = torch.tensor([[4.0, 1.0, 0.0], [1.0, 5.0, 2.0], [0.0, 2.0, 6.0]], dtype=torch.float64)
>>> S = BlockTridiagonal.from_dense(T, 2, U=torch.tensor([[0.5], [0.0], [0.5]], dtype=torch.float64))
>>> S.dense().tolist()
[[3.75, 1.0, -0.25], [1.0, 5.0, 2.0], [-0.25, 2.0, 5.75]]
>>> x = S.solve(0.0, S.diagonal(), torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64))
>>> bool(torch.allclose(S.dense() @ x, torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64)))
True
"""
from __future__ import annotations

from typing import Optional

import torch

__all__ = ["BlockTridiagonal"]


class BlockTridiagonal:
    """``H = T - U U^T`` with ``T`` symmetric block tridiagonal (see the module).

    Args:
        D: ``(k, s, s)`` the diagonal blocks of ``T`` (full, symmetric).
        E: ``(k - 1, s, s)`` the blocks below them, ``E[i] = T[block i + 1, block i]``.
        m: the size of ``H`` (``<= k s``; the rows beyond it are padding, ``D`` the identity there).
        U: ``(m, r)`` or ``None`` (``H = T``).
    """

    def __init__(self, D: torch.Tensor, E: torch.Tensor, m: int, U: Optional[torch.Tensor] = None) -> None:
        self.D, self.E, self.m, self.U = D, E, int(m), U
        self.k, self.s = D.shape[0], D.shape[1]

    @classmethod
    def from_dense(cls, H: torch.Tensor, s: int, U: Optional[torch.Tensor] = None) -> "BlockTridiagonal":
        """The blocks of size ``s`` of a symmetric ``H (m, m)`` that is block tridiagonal with them
        (entries farther out are dropped), padded with the identity to a multiple of ``s``."""
        m = H.shape[0]
        k = -(-m // s)
        P = torch.eye(k * s, dtype=H.dtype, device=H.device)
        P[:m, :m] = H
        B = P.reshape(k, s, k, s)
        i = torch.arange(k, device=H.device)
        return cls(B[i, :, i, :], B[i[1:], :, i[:-1], :], m, U)

    @property
    def shape(self) -> tuple:
        return (self.m, self.m)

    def diagonal(self) -> torch.Tensor:
        """``(m,)`` the diagonal of ``H``."""
        d = torch.diagonal(self.D, dim1=1, dim2=2).reshape(-1)[:self.m]
        return d if self.U is None else d - (self.U * self.U).sum(1)

    def dense(self) -> torch.Tensor:
        """``H`` as a dense ``(m, m)`` tensor (tests, references)."""
        k, s = self.k, self.s
        T = self.D.new_zeros(k, s, k, s)
        i = torch.arange(k, device=self.D.device)
        T[i, :, i, :] = self.D
        T[i[1:], :, i[:-1], :] = self.E
        T[i[:-1], :, i[1:], :] = self.E.transpose(1, 2)
        H = T.reshape(k * s, k * s)[:self.m, :self.m]
        return H if self.U is None else H - self.U @ self.U.T

    def _pad(self, v: torch.Tensor, fill: float = 0.0) -> torch.Tensor:
        """``v (m, ...)`` padded to ``(k, s, ...)``."""
        out = v.new_full((self.k * self.s,) + tuple(v.shape[1:]), fill)
        out[:self.m] = v
        return out.reshape((self.k, self.s) + tuple(v.shape[1:]))

    def solve(self, lam: float, d: torch.Tensor, rhs: torch.Tensor) -> Optional[torch.Tensor]:
        """``x (m,)`` with ``(H + lam diag(d)) x = rhs (m,)``, or ``None`` where the damped matrix is
        not positive definite (a block's Cholesky or the Woodbury capacitance ``I - U^T C^-1 U``
        fails; ``C = T + lam diag(d)``)."""
        k = self.k
        dd = self._pad(d, 1.0)
        R = rhs.reshape(-1, 1) if self.U is None else torch.cat([rhs.reshape(-1, 1), self.U], 1)
        R = self._pad(R.to(self.D.dtype))                                   # (k, s, 1 + r)
        Ls, Ms = [], []
        for i in range(k):   # block Cholesky: L_i L_i^T = D_i + lam diag - M_{i-1} M_{i-1}^T
            A = self.D[i] + torch.diag(lam * dd[i])
            if i:
                A = A - Ms[-1] @ Ms[-1].T
            L, info = torch.linalg.cholesky_ex(A)
            if int(info) != 0:
                return None
            Ls.append(L)
            if i < k - 1:   # M_i = E_i L_i^-T
                Ms.append(torch.linalg.solve_triangular(L, self.E[i].T, upper=False).T)
        Y = []
        for i in range(k):   # forward: L y = R
            r = R[i] if not i else R[i] - Ms[i - 1] @ Y[-1]
            Y.append(torch.linalg.solve_triangular(Ls[i], r, upper=False))
        X = [None] * k
        for i in reversed(range(k)):   # backward: L^T x = y
            y = Y[i] if i == k - 1 else Y[i] - Ms[i].T @ X[i + 1]
            X[i] = torch.linalg.solve_triangular(Ls[i].T, y, upper=True)
        X = torch.cat(X, 0)[:self.m]                                        # C^-1 [rhs | U]
        if self.U is None:
            return X[:, 0]
        y, W = X[:, 0], X[:, 1:]
        cap = torch.eye(W.shape[1], dtype=W.dtype, device=W.device) - self.U.T @ W
        Lc, info = torch.linalg.cholesky_ex(cap)
        if int(info) != 0:
            return None
        return y + W @ torch.cholesky_solve((self.U.T @ y)[:, None], Lc)[:, 0]
