"""The small protocol every basis follows.

A basis is a fixed set of ``n`` scalar functions ``f_i`` on the model frame of a
:class:`~torchppm.domain.Domain`. It is configuration, not learnable state: the
coefficients live in :class:`~torchppm.mapping.PlanarMap`.

Shapes: ``points: (N, 2)`` in (x, y) model units; ``coeffs: (B, n, 2)``.
"""
from __future__ import annotations

import math
from typing import Any, Dict, Iterator, Optional, Tuple

import numpy as np
import scipy.sparse as sp
import torch

from .._checks import check_points
from ..domain import Domain, mesh

__all__ = ["Basis", "combine"]

#: points per chunk of the default dense evaluation (bounds memory to ~ CHUNK * n * 32 bytes)
_CHUNK_ELEMS = 4_000_000


class Basis:
    """Base class: subclasses implement :meth:`_eval` (and may override the fast paths).

    Attributes:
        domain: the :class:`Domain` whose model frame the basis lives in.
        n: number of (non-affine) basis functions.
        name: short identifier, e.g. ``"bspline"``.
        has_modulus: whether :meth:`grad_modulus` is known (paper Table 1).
        modulus_range: largest ``t`` for which :meth:`grad_modulus` is valid.
        reproduces_affine: whether ``span{f_i}`` contains ``x``, ``y`` and ``1`` on the domain,
            so the affine part of a map is redundant (B-splines: partition of unity and linear
            precision on the rectangle).

    >>> from torchppm.bases import BSplineBasis
    >>> b = BSplineBasis(Domain.from_shape(16, 16), 5)
    >>> b.n, b.reproduces_affine, b.values(torch.tensor([[0.5, 0.5]])).sum().item()  # partition of unity
    (25, True, 1.0)
    """

    name: str = "basis"
    has_modulus: bool = True
    reproduces_affine: bool = False
    modulus_range: float = math.inf

    def __init__(self, domain: Domain) -> None:
        if not isinstance(domain, Domain):
            raise TypeError(f"domain: expected a torchppm.Domain, got {type(domain).__name__}")
        self.domain = domain

    # ------------------------------------------------------------------ to implement
    @property
    def n(self) -> int:  # pragma: no cover - abstract
        raise NotImplementedError

    def _eval(self, points: torch.Tensor, order: int) -> Tuple[torch.Tensor, ...]:
        """``points: (N, 2)`` float64 -> ``(values (N, n), gradients (N, n, 2) | None,
        hessians (N, n, 2, 2) | None)`` for derivatives up to ``order`` (0, 1, 2)."""
        raise NotImplementedError  # pragma: no cover

    def grad_modulus(self, t: Any) -> torch.Tensor:
        """Modulus of continuity ``omega_gradF(t)`` of every basis gradient (Table 1)."""
        raise NotImplementedError(f"{self.name}: no gradient modulus is known")  # pragma: no cover

    def describe(self) -> Dict[str, Any]:
        """JSON-safe description from which :func:`torchppm.bases.from_description` rebuilds it."""
        raise NotImplementedError  # pragma: no cover

    def cache_key(self) -> Optional[Tuple[Any, ...]]:
        """A hashable key that determines every number the basis computes (two bases with equal
        keys are interchangeable), for the caches of :mod:`torchppm._cache`; ``None`` (the default):
        nothing built from this basis is cached."""
        return None

    @classmethod
    def _from_description(cls, desc: Dict[str, Any], domain: Domain, state: Optional[Any] = None) -> "Basis":
        """Default rebuild: ``cls(domain, **desc)`` without the ``type`` key."""
        kw = {k: v for k, v in desc.items() if k != "type"}
        return cls(domain, **kw)

    def state(self) -> Optional[Any]:
        """Tensors needed to rebuild the basis that are not in :meth:`describe` (or ``None``)."""
        return None

    # ------------------------------------------------------------------ public evaluation
    def values(self, points: Any) -> torch.Tensor:
        """``points: (N, 2)`` -> ``(N, n)`` float64 values ``f_i(x)``."""
        return self._eval(self._pts(points), 0)[0]

    def gradients(self, points: Any) -> torch.Tensor:
        """``points: (N, 2)`` -> ``(N, n, 2)`` gradients ``(d/dx, d/dy) f_i``."""
        return self._eval(self._pts(points), 1)[1]

    def hessians(self, points: Any) -> torch.Tensor:
        """``points: (N, 2)`` -> ``(N, n, 2, 2)`` Hessians of ``f_i``."""
        return self._eval(self._pts(points), 2)[2]

    def combine(self, coeffs: torch.Tensor, points: torch.Tensor, order: int = 1
                ) -> Tuple[torch.Tensor, Optional[torch.Tensor]]:
        """``sum_i c_i f_i`` and its Jacobian at points.

        Args:
            coeffs: ``(B, n, 2)``.
            points: ``(N, 2)`` model units.
            order: 0 for values only, 1 for values and Jacobians.
        Returns:
            values ``(B, N, 2)`` and Jacobians ``(B, N, 2, 2)`` (``None`` for order 0),
            with ``J[..., i, j] = d f_i / d x_j``. Differentiable in ``coeffs``.
        """
        n = max(self.n, 1)
        chunk = max(1, _CHUNK_ELEMS // (3 * n))
        vals, jacs = [], []
        for s in range(0, points.shape[0], chunk):
            p = points[s:s + chunk]
            out = self._eval(p, order)
            vals.append(torch.einsum("nk,bki->bni", out[0], coeffs))
            if order >= 1:
                jacs.append(torch.einsum("nkj,bki->bnij", out[1], coeffs))
        v = torch.cat(vals, dim=1) if vals else coeffs.new_zeros(coeffs.shape[0], 0, 2)
        J = (torch.cat(jacs, dim=1) if jacs else coeffs.new_zeros(coeffs.shape[0], 0, 2, 2)) if order >= 1 else None
        return v, J

    def grid_planes(self, coeffs: torch.Tensor, xs: torch.Tensor, ys: torch.Tensor, order: int = 1,
                    values: bool = True) -> Tuple[Optional[torch.Tensor], Optional[torch.Tensor]]:
        """``sum_i c_i f_i`` on the regular grid ``xs (nx,) x ys (ny,)`` as planes.

        Returns value planes ``(B, 2, ny, nx)`` (``None`` unless ``values``) and Jacobian planes
        ``(B, 2, 2, ny, nx)`` with ``[:, i, j] = d f_i / d x_j`` (``None`` for order 0).
        Tensor-product bases override this with a separable path.
        """
        v, J = self.combine(coeffs, mesh(xs, ys), order)
        B, ny, nx = coeffs.shape[0], ys.shape[0], xs.shape[0]
        vp = v.reshape(B, ny, nx, 2).permute(0, 3, 1, 2) if values else None
        Jp = J.reshape(B, ny, nx, 2, 2).permute(0, 3, 4, 1, 2) if J is not None else None
        return vp, Jp

    def iter_grid_planes(self, coeffs: torch.Tensor, xs: torch.Tensor, ys: torch.Tensor, rows: int,
                         order: int = 1, values: bool = False) -> Iterator[Tuple[slice, Any, Any]]:
        """Tiles of :meth:`grid_planes`, ``rows`` grid rows at a time (bounded memory).

        Yields ``(row_slice, values (B, 2, r, nx) | None, jacobian (B, 2, 2, r, nx) | None)``.
        """
        ny = ys.shape[0]
        step = max(1, int(rows))
        for s in range(0, ny, step):
            sl = slice(s, min(ny, s + step))
            v, J = self.grid_planes(coeffs, xs, ys[sl], order, values)
            yield sl, v, J

    def combine_grid(self, coeffs: torch.Tensor, xs: torch.Tensor, ys: torch.Tensor, order: int = 1
                     ) -> Tuple[torch.Tensor, Optional[torch.Tensor]]:
        """:meth:`combine` on the regular grid ``xs (nx,) x ys (ny,)``.

        Returns values ``(B, ny, nx, 2)`` and Jacobians ``(B, ny, nx, 2, 2)`` (``None`` for order 0).
        """
        v, J = self.grid_planes(coeffs, xs, ys, order)
        return v.permute(0, 2, 3, 1), (J.permute(0, 3, 4, 1, 2) if J is not None else None)

    def design(self, points: Any, order: int = 1) -> Tuple[sp.csr_matrix, ...]:
        """Design matrices for solvers: ``(Phi, dPhi/dx, dPhi/dy)``, each ``(N, n)`` CSR.

        ``Phi @ c`` gives values, ``dPhi/dx @ c`` the x-derivatives, for ``c: (n, 2)``.
        """
        p = self._pts(points)
        out = self._eval(p, min(order, 1))
        mats = [sp.csr_matrix(out[0].cpu().numpy())]
        if order >= 1:
            g = out[1].cpu().numpy()
            mats += [sp.csr_matrix(g[..., 0]), sp.csr_matrix(g[..., 1])]
        return tuple(mats)

    def omega(self, coeffs: torch.Tensor, t: Any) -> torch.Tensor:
        """Modulus of the singular values, eq. (9): ``2 |||c||| omega_gradF(t)``, ``(B, *t.shape)``.

        ``|||c||| = max_l sum_i |c_i^l|`` over the non-affine coefficients only; the same as
        :func:`torchppm.certificate.omega_paper` (``inf`` beyond :attr:`modulus_range`).

        >>> from torchppm.bases import BSplineBasis
        >>> b = BSplineBasis(Domain.from_shape(16, 16), 4)  # knot spacing 1
        >>> b.omega(torch.full((1, 16, 2), 0.5), 0.3)  # 2 * 8 * 4/3 * 0.3
        tensor([6.4000], dtype=torch.float64)
        """
        from ..certificate.moduli import omega_paper

        return omega_paper(self, coeffs, t)

    # ------------------------------------------------------------------ helpers
    def _pts(self, points: Any) -> torch.Tensor:
        return check_points(points, "points", allow_batch=False)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(n={self.n}, domain={self.domain.shape})"


def combine(basis: Basis, coeffs: torch.Tensor, points: torch.Tensor, order: int = 1
            ) -> Tuple[torch.Tensor, Optional[torch.Tensor]]:
    """Functional form of :meth:`Basis.combine`.

    >>> from torchppm.bases import BSplineBasis
    >>> b = BSplineBasis(Domain.from_shape(16, 16), 5)
    >>> v, J = combine(b, torch.zeros(1, b.n, 2, dtype=torch.float64), torch.rand(3, 2, dtype=torch.float64))
    >>> v.shape, J.shape
    (torch.Size([1, 3, 2]), torch.Size([1, 3, 2, 2]))
    """
    return basis.combine(coeffs, points, order)


def as_t(t: Any) -> torch.Tensor:
    """Scalar or array ``t`` -> float64 tensor (for the modulus functions)."""
    return t.to(torch.float64) if isinstance(t, torch.Tensor) else torch.as_tensor(np.asarray(t, dtype=np.float64))
