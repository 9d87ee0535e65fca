"""The local bound (beyond the paper): per cell Lipschitz constants of the gradients, for
B-splines from second differences of the coefficients (:func:`bspline_cell_lipschitz`), for
Gaussians on a lattice from the decay of their Hessians (:func:`gaussian_cell_lipschitz`), and
the Lipschitz modulus they give (:func:`local_modulus`; :func:`cell_lipschitz` picks the rule).

>>> from torchppm import BSplineBasis, Domain
>>> b = BSplineBasis(Domain.from_shape(16, 16), 6)
>>> local_modulus(b, torch.zeros(b.n, 2))[0].is_zero
True
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, List, Tuple

import torch
import torch.nn.functional as F

from .._checks import check_int
from ..bases import BSplineBasis, GaussianBasis, on_lattice
from .moduli import Modulus, _check_coeffs

__all__ = [
    "CellLipschitz",
    "bspline_cell_lipschitz",
    "cell_lipschitz",
    "gaussian_cell_lipschitz",
    "local_modulus",
]

# ============================================================================ B-spline local bound
@dataclass(frozen=True)
class CellLipschitz:
    """Per knot cell Lipschitz constants of ``grad u`` and ``grad v`` for a uniform cubic B-spline map.

    Knot cell ``(q, p)`` (row ``q``, column ``p``) is the closed rectangle
    ``[x_left + p dx, x_left + (p + 1) dx] x [y_top + q dy, y_top + (q + 1) dy]``; on it
    ``|grad u(x) - grad u(y)| <= Lu[b, q, p] |x - y|`` for ``x, y`` in the cell (Lemma 3).

    Attributes:
        Lu, Lv: ``(B, Ky, Kx)`` float64 (same device as the coefficients).
        x_left, y_top: model coordinates of the corner of cell ``(0, 0)``.
        dx, dy: knot spacing (model units).
        pad: cells added beyond the basis' domain on each side (coefficients there are zero).

    >>> from torchppm import BSplineBasis, Domain
    >>> b = BSplineBasis(Domain.from_shape(16, 16), 6)
    >>> cells = bspline_cell_lipschitz(b, torch.zeros(b.n, 2))
    >>> tuple(cells.Lu.shape), float(cells.total.max())
    ((1, 3, 3), 0.0)
    """

    Lu: torch.Tensor
    Lv: torch.Tensor
    x_left: float
    y_top: float
    dx: float
    dy: float
    pad: int

    @property
    def total(self) -> torch.Tensor:
        """``(B, Ky, Kx)``: ``Lu + Lv``, a Lipschitz constant of ``Sigma`` and ``sigma`` per cell."""
        return self.Lu + self.Lv

    def domain_cells(self) -> Tuple[slice, slice]:
        """Row and column slices of the cells covering the basis' bounding rectangle."""
        P = self.pad
        Ky, Kx = self.Lu.shape[1:]
        return slice(P, Ky - P), slice(P, Kx - P)

    def moduli(self) -> List[Modulus]:
        """Per batch item, the Lipschitz modulus ``max_cells (Lu + Lv) t`` of ``Sigma`` and
        ``sigma`` over all cells (:func:`local_modulus`)."""
        tot = self.total.reshape(self.Lu.shape[0], -1).amax(dim=1).cpu()
        return [Modulus.linear(float(v), math.inf, "local (Lu + Lv) t") for v in tot]

    def jacobian_modulus(self, b: int = 0) -> Modulus:
        """Lipschitz modulus of ``J`` (Frobenius norm) of map ``b``: ``hypot(max Lu, max Lv) t``."""
        Lu = float(self.Lu[b].max())
        Lv = float(self.Lv[b].max())
        return Modulus.linear(math.hypot(Lu, Lv), math.inf, "local |J| modulus")


def _spectral_bound(a: torch.Tensor, b: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
    """Largest ``||H||_2`` over symmetric ``H`` with ``|H_xx| <= a``, ``|H_xy| <= b``, ``|H_yy| <= c``.

    ``||H||_2 <= || |H| ||_2 <= ||M||_2`` for the entrywise bound ``M = [[a, b], [b, c]] >= 0``
    (the spectral norm is monotone on nonnegative matrices), and ``||M||_2`` is its Perron
    eigenvalue ``(a + c)/2 + sqrt(((a - c)/2)^2 + b^2)``; this is <= the Frobenius norm of ``M``.
    """
    return 0.5 * (a + c) + torch.sqrt((0.5 * (a - c)) ** 2 + b * b)


def bspline_cell_lipschitz(basis: BSplineBasis, coeffs: Any, pad: int = 0) -> CellLipschitz:
    """Local Lipschitz constants of the gradients from second differences of the coefficients.

    For ``u = sum_ij c_ij B(X - i) B(Y - j)`` (``X = (x - x0)/dx``) the cardinal B-spline identities
    ``B3' (t) = B2(t) - B2(t - 1)`` and ``B3''(t) = B1(t) - 2 B1(t - 1) + B1(t - 2)`` give

    * ``u_xx = dx^-2 sum_{m,j} (c_{m,j} - 2 c_{m-1,j} + c_{m-2,j}) B1(X - m) B3(Y - j)``,
    * ``u_xy = (dx dy)^-1 sum_{m,l} (c_{m,l} - c_{m-1,l} - c_{m,l-1} + c_{m-1,l-1}) B2(X - m) B2(Y - l)``,
    * ``u_yy = dy^-2 sum_{i,l} (c_{i,l} - 2 c_{i,l-1} + c_{i,l-2}) B3(X - i) B1(Y - l)``.

    On the knot cell ``X in [k, k+1]``, ``Y in [r, r+1]`` the lower-degree B-splines are
    nonnegative and sum to one, so ``|u_xx|`` is at most the largest ``|second difference|`` among
    ``m in {k-1, k}``, ``j in {r-3..r}`` (similarly for ``u_xy``: ``m in {k-2..k}``,
    ``l in {r-2..r}``; ``u_yy``: ``i in {k-3..k}``, ``l in {r-1, r}``). The Hessian norm is
    bounded by :func:`_spectral_bound` of these entry bounds (Lemma 3: Lipschitz constant of
    ``grad u`` on the convex cell). An affine ``u`` has zero second differences, hence ``L = 0``.
    Each cell also takes the minimum with eq. (8) restricted to the 16 functions supported on it,
    ``sum_cell |c_i| * 4/(3 Delta^2)``, so the local constant never exceeds the paper's.

    Args:
        basis: a :class:`BSplineBasis`.
        coeffs: ``(B, n, 2)`` or ``(n, 2)`` coefficients (``k = j * gx + i``).
        pad: extra cells on each side beyond the bounding rectangle (coefficients beyond the
            lattice are zero, exactly how the basis evaluates there).
    Returns:
        :class:`CellLipschitz` with ``(B, gy - 3 + 2 pad, gx - 3 + 2 pad)`` arrays.
    """
    if not isinstance(basis, BSplineBasis):
        raise TypeError(f"basis: expected a BSplineBasis, got {type(basis).__name__}")
    P = check_int(pad, "pad", lo=0)
    c = _check_coeffs(basis, coeffs)
    gx, gy = basis.grid
    B = c.shape[0]
    dx, dy = basis.spacing
    C = c.reshape(B, gy, gx, 2).permute(0, 3, 1, 2)  # (B, 2, gy, gx): [b, l, j, i]
    if P:
        C = F.pad(C, (P, P, P, P))  # zero coefficients beyond the lattice
    d2x = (C[..., 2:] - 2.0 * C[..., 1:-1] + C[..., :-2]).abs()  # (B, 2, Gy, Gx - 2)
    d2y = (C[..., 2:, :] - 2.0 * C[..., 1:-1, :] + C[..., :-2, :]).abs()  # (B, 2, Gy - 2, Gx)
    dxy = (C[..., 1:, 1:] - C[..., 1:, :-1] - C[..., :-1, 1:] + C[..., :-1, :-1]).abs()  # (B, 2, Gy-1, Gx-1)
    axx = F.max_pool2d(d2x, kernel_size=(4, 2), stride=1) / dx ** 2  # (B, 2, Gy - 3, Gx - 3)
    ayy = F.max_pool2d(d2y, kernel_size=(2, 4), stride=1) / dy ** 2
    axy = F.max_pool2d(dxy, kernel_size=(3, 3), stride=1) / (dx * dy)
    L = _spectral_bound(axx, axy, ayy)  # (B, 2, Ky, Kx): Lemma 3 per component
    # eq. (8) restricted to the 16 functions supported on the cell: sum |c_i| * omega_gradF(1)
    win = F.avg_pool2d(C.abs(), kernel_size=4, stride=1) * 16.0
    L = torch.minimum(L, win * float(basis.grad_modulus(1.0)))
    ox, oy = basis.origin
    return CellLipschitz(L[:, 0].contiguous(), L[:, 1].contiguous(),
                         ox + (3 - P) * dx, oy + (3 - P) * dy, dx, dy, P)


#: ``sup`` of ``g(r) = exp(-r^2 / 2) max(|r^2 - 1|, 1)`` over ``r^2 >= 2`` (at ``r^2 = 3``)
_G_PEAK = 2.0 * math.exp(-1.5)


def _gaussian_hessian_envelope(rho2: torch.Tensor) -> torch.Tensor:
    """``G(rho) = sup_{r >= rho} g(r)`` for ``rho2 = rho^2``, ``g(r) = exp(-r^2/2) max(|r^2 - 1|, 1)``:
    ``s^2 ||Hess f||_2`` of a Gaussian of width ``s`` at distance ``r s`` from its centre
    (eigenvalues ``f (r^2 - 1) / s^2`` along ``x - x_i`` and ``-f / s^2`` across). ``g`` falls
    from 1 to ``e^-1`` on ``r^2 <= 2``, rises to :data:`_G_PEAK` at ``r^2 = 3`` and falls after.

    >>> [round(float(v), 4) for v in _gaussian_hessian_envelope(torch.tensor([0.0, 2.5, 3.0, 9.0]))]
    [1.0, 0.4463, 0.4463, 0.0889]
    """
    e = torch.exp(-0.5 * rho2)
    g = e * torch.clamp(torch.abs(rho2 - 1.0), min=1.0)
    return torch.where(rho2 < 3.0, torch.clamp(g, min=_G_PEAK), g)


def gaussian_cell_lipschitz(basis: GaussianBasis, coeffs: Any, pad: int = 0) -> CellLipschitz:
    """Local Lipschitz constants of the gradients of a map on Gaussians centred on a lattice.

    The cells are those of the lattice, ``[p dx, (p + 1) dx] x [q dy, (q + 1) dy]`` (the
    domain's rectangle; ``pad`` more on each side). On a cell ``Q`` the Hessian of ``u = sum_i
    c_i f_i`` (+ affine) is at most ``sum_i |c_i| max_Q ||Hess f_i||_2 <= sum_i |c_i|
    G(d(x_i, Q) / s) / s^2`` (:func:`_gaussian_hessian_envelope`, ``d`` the distance from the
    centre to the cell), the Lipschitz constant of ``grad u`` on the convex cell (Lemma 3). Far
    centres contribute ``exp(-d^2 / 2 s^2)``: the bound follows the map's local coefficients
    where eq. (8) sums all of them (``t / s^2 sum |c_i|``; never below this bound, as ``G <= 1``).

    Args:
        basis: a :class:`~torchppm.bases.GaussianBasis` with ``grid`` (centres on a lattice).
        coeffs: ``(B, n, 2)`` or ``(n, 2)`` coefficients.
        pad: extra cells on each side beyond the domain.
    Returns:
        :class:`CellLipschitz` with ``(B, gy - 1 + 2 pad, gx - 1 + 2 pad)`` arrays.

    >>> from torchppm import Domain
    >>> b = GaussianBasis(Domain.from_shape(16, 16), grid=4)
    >>> c = torch.zeros(b.n, 2); c[5, 0] = 0.01
    >>> L = gaussian_cell_lipschitz(b, c)
    >>> tuple(L.Lu.shape), bool(L.Lu.max() <= 0.01 / b.width ** 2), float(L.Lv.max())
    ((1, 3, 3), True, 0.0)
    """
    if not (isinstance(basis, GaussianBasis) and on_lattice(basis)):
        raise TypeError(f"basis: expected a GaussianBasis with centres on a lattice, got {basis!r}")
    P = check_int(pad, "pad", lo=0)
    c = _check_coeffs(basis, coeffs).abs()                       # (B, n, 2)
    gx, gy = basis.grid
    dx, dy = basis.spacing
    xs, ys = (a.to(c.device) for a in basis.lattice_axes())
    ctr = basis.centers.to(dtype=torch.float64, device=c.device)
    ar = lambda k: torch.arange(-P, k - 1 + P, dtype=torch.float64, device=c.device)  # noqa: E731
    x0, y0 = xs[0] + dx * ar(gx), ys[0] + dy * ar(gy)               # cell left / top edges
    # per axis, the distance from each centre coordinate to each cell's interval
    ddx = torch.clamp(torch.maximum(x0[None] - ctr[:, :1], ctr[:, :1] - (x0[None] + dx)), min=0.0)   # (n, Kx)
    ddy = torch.clamp(torch.maximum(y0[None] - ctr[:, 1:], ctr[:, 1:] - (y0[None] + dy)), min=0.0)   # (n, Ky)
    rho2 = (ddy[:, :, None] ** 2 + ddx[:, None, :] ** 2) / basis.width ** 2                            # (n, Ky, Kx)
    G = _gaussian_hessian_envelope(rho2).reshape(basis.n, -1) / basis.width ** 2                       # (n, Ky Kx)
    L = torch.einsum("bnl,nk->blk", c, G).reshape(c.shape[0], 2, len(y0), len(x0))
    return CellLipschitz(L[:, 0].contiguous(), L[:, 1].contiguous(), float(x0[0]), float(y0[0]), dx, dy, P)


def cell_lipschitz(basis: Any, coeffs: Any, pad: int = 0) -> CellLipschitz:
    """The per-cell bounds of ``basis`` (:func:`bspline_cell_lipschitz` or
    :func:`gaussian_cell_lipschitz`; the bases of :func:`~torchppm.bases.on_lattice`)."""
    if isinstance(basis, BSplineBasis):
        return bspline_cell_lipschitz(basis, coeffs, pad)
    return gaussian_cell_lipschitz(basis, coeffs, pad)


def local_modulus(basis: Any, coeffs: Any) -> List[Modulus]:
    """Per batch item, the Lipschitz modulus ``max_cells (Lu + Lv) t`` of ``Sigma`` and ``sigma``
    over the basis' domain (from :func:`cell_lipschitz`: B-splines, lattice Gaussians).

    Lemma 2 (Appendix B) with separate moduli: ``|J_S(x) - J_S(y)| <= (w_u + w_v)/2`` and the
    same for ``J_A``, so ``Sigma = |J_S| + |J_A|`` and ``sigma = ||J_S| - |J_A||`` are
    ``(w_u + w_v)``-continuous; ``w_u + w_v <= 2 max(w_u, w_v)`` is the paper's form.

    >>> from torchppm import BSplineBasis, Domain
    >>> b = BSplineBasis(Domain.from_shape(16, 16), 6)
    >>> c = torch.zeros(b.n, 2); c[14, 0] = 0.1  # one interior coefficient
    >>> local_modulus(b, c)[0].lipschitz > 0
    True
    """
    return cell_lipschitz(basis, coeffs).moduli()
