"""Moduli of continuity: :class:`Modulus` (callable, with a monotone inverse) and the paper's
modulus of the singular values, eq. (9) (:func:`omega_paper`, :func:`paper_modulus`).

>>> Modulus.linear(2.0)(0.25)
0.5
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable, List, Optional

import numpy as np
import torch

from .._checks import as_tensor, check_nonneg
from ..bases.base import Basis

__all__ = [
    "Modulus",
    "as_modulus",
    "omega_paper",
    "paper_modulus",
    "jacobian_modulus",
]


# ============================================================================ moduli
@dataclass(frozen=True)
class Modulus:
    """A modulus of continuity ``omega(t)``: nondecreasing, ``omega(0) = 0``, valid for ``t <= t_max``.

    ``omega(t)`` is ``inf`` beyond ``t_max`` (no bound is known there). Build a Lipschitz modulus
    ``L t`` with :meth:`linear` (closed-form inverse); any other monotone function is inverted by
    bisection.

    Attributes:
        func: ``t -> omega(t)`` for scalar ``t`` in ``[0, t_max]``.
        t_max: validity range (model units); ``inf`` for Lipschitz moduli.
        lipschitz: ``L`` when ``omega(t) = L t``, else ``None``.
        name: short description (for reports).

    >>> m = Modulus(lambda t: t * t, t_max=2.0)
    >>> m(1.5), m(3.0)
    (2.25, inf)
    >>> round(m.inverse(0.25), 12)
    0.5
    """

    func: Callable[[float], float]
    t_max: float = math.inf
    lipschitz: Optional[float] = None
    name: str = ""

    @classmethod
    def linear(cls, L: float, t_max: float = math.inf, name: str = "") -> "Modulus":
        """``omega(t) = L t`` (``L >= 0``, finite).

        >>> Modulus.linear(4.0).inverse(2.0)
        0.5
        """
        Lf = check_nonneg(L, "L")
        return cls(lambda t, _L=Lf: _L * t, float(t_max), Lf, name or f"{Lf:.6g} t")

    def __call__(self, t: float) -> float:
        """``omega(t)`` for ``t >= 0`` (``inf`` beyond ``t_max``)."""
        tv = check_nonneg(t, "t", allow_inf=True)
        if tv > self.t_max:
            return math.inf
        if self.lipschitz is not None:
            return self.lipschitz * tv if tv > 0 else 0.0
        return float(self.func(tv)) if tv > 0 else 0.0

    @property
    def is_zero(self) -> bool:
        """``omega == 0`` identically (an affine map).

        >>> Modulus.linear(0.0).is_zero
        True
        """
        if self.lipschitz is not None:
            return self.lipschitz == 0.0
        t = min(self.t_max, 1.0)
        return float(self.func(t)) == 0.0

    def inverse(self, y: float) -> float:
        """The largest ``t`` in ``[0, t_max]`` with ``omega(t) <= y`` (``inf`` if unbounded).

        Exact for Lipschitz moduli; otherwise bisection to relative precision ``1e-15`` returning
        the lower end, so ``omega(inverse(y)) <= y`` always holds.

        >>> Modulus.linear(0.0).inverse(1.0)
        inf
        """
        yv = check_nonneg(y, "y", allow_inf=True)
        if self.is_zero:
            return self.t_max
        if self.lipschitz is not None:
            return min(yv / self.lipschitz, self.t_max)
        if yv == 0.0:
            return 0.0
        if math.isfinite(self.t_max):
            hi = self.t_max
            if float(self.func(hi)) <= yv:
                return hi
        else:
            hi = 1.0
            while float(self.func(hi)) <= yv:
                hi *= 2.0
                if hi > 1e300:
                    return math.inf
        lo = 0.0
        for _ in range(2000):
            mid = 0.5 * (lo + hi)
            if mid <= lo or mid >= hi or hi - lo <= 1e-15 * hi:
                break
            if float(self.func(mid)) <= yv:
                lo = mid
            else:
                hi = mid
        return lo


def as_modulus(omega: Any, name: str = "omega") -> Modulus:
    """``Modulus`` | callable ``t -> float`` | number (Lipschitz constant) -> :class:`Modulus`.

    >>> as_modulus(3).lipschitz
    3.0
    """
    if isinstance(omega, Modulus):
        return omega
    if isinstance(omega, bool):
        raise ValueError(f"{name}: expected a Modulus, a callable or a Lipschitz constant, got {omega!r}")
    if isinstance(omega, (int, float, np.integer, np.floating)):
        return Modulus.linear(float(omega))
    if callable(omega):
        return Modulus(lambda t, _f=omega: float(_f(t)), math.inf, None, getattr(omega, "__name__", "omega"))
    raise ValueError(f"{name}: expected a Modulus, a callable or a Lipschitz constant, got {type(omega).__name__}")


def _check_coeffs(basis: Any, coeffs: Any) -> torch.Tensor:
    """``(B, n, 2)`` float64 detached copy of ``(B, n, 2)`` or ``(n, 2)`` coefficients."""
    if not isinstance(basis, Basis):
        raise TypeError(f"basis: expected a torchppm basis, got {type(basis).__name__}")
    c = as_tensor(coeffs, "coeffs").detach()
    if c.ndim == 2:
        c = c.unsqueeze(0)
    if c.ndim != 3 or tuple(c.shape[1:]) != (basis.n, 2):
        raise ValueError(f"coeffs: expected a (B, {basis.n}, 2) or ({basis.n}, 2) tensor, got "
                         f"{tuple(c.shape)}")
    if not bool(torch.isfinite(c).all()):
        raise ValueError("coeffs: contains NaN or inf values")
    return c.to(torch.float64)


def _coeff_norms(c: torch.Tensor) -> torch.Tensor:
    """``(B, 2)``: ``sum_i |c_i^l|`` per component ``l`` (eq. 8)."""
    return c.abs().sum(dim=1)


def _need_modulus(basis: Basis) -> None:
    if not basis.has_modulus:
        raise ValueError(f"basis: no gradient modulus is known for basis {basis.name!r}")


def omega_paper(basis: Basis, coeffs: Any, t: Any) -> torch.Tensor:
    """Modulus of the singular values, eq. (9): ``omega(t) = 2 |||c||| omega_gradF(t)``.

    Args:
        basis: the basis (supplies ``omega_gradF`` of Table 1 and its validity range).
        coeffs: ``(B, n, 2)`` or ``(n, 2)`` NON-AFFINE coefficients ``c``; the affine part of a map
            has a constant Jacobian and does not enter (an affine map has ``omega = 0``).
        t: scalar or array of distances ``>= 0`` (model units).
    Returns:
        ``(B, *t.shape)`` float64 CPU tensor; ``inf`` where ``t`` exceeds ``basis.modulus_range``
        (no bound is known there, e.g. TPS beyond ``0.29``).

    >>> from torchppm import BSplineBasis, Domain
    >>> b = BSplineBasis(Domain.from_shape(16, 16), 4)  # knot spacing 1
    >>> omega_paper(b, torch.full((16, 2), 0.5), [0.0, 0.3])  # 2 * 8 * 4/3 * t
    tensor([[0.0000, 6.4000]], dtype=torch.float64)
    """
    c = _check_coeffs(basis, coeffs).cpu()
    tt = torch.as_tensor(np.asarray(t.detach().cpu() if isinstance(t, torch.Tensor) else t, dtype=np.float64))
    if bool(torch.isnan(tt).any()) or bool((tt < 0).any()):
        raise ValueError(f"t: distances must be >= 0 and not NaN, got {t!r}")
    _need_modulus(basis)
    norm = _coeff_norms(c).amax(dim=-1)  # |||c||| = max_l sum_i |c_i^l|  (B,)
    ok = tt <= basis.modulus_range
    safe = torch.where(ok, tt, torch.zeros_like(tt))
    gF = basis.grad_modulus(safe).to(torch.float64).cpu()
    gF = torch.where(ok, gF, torch.full_like(gF, math.inf))
    out = 2.0 * norm.reshape((-1,) + (1,) * tt.ndim) * gF.unsqueeze(0)  # eq. (9)
    # an affine map (|||c||| = 0) has omega = 0 wherever the modulus is defined
    return torch.where(norm.reshape((-1,) + (1,) * tt.ndim) == 0,
                       torch.where(ok, torch.zeros_like(out), out), out)


def _basis_modulus(basis: Basis, scale: float, name: str) -> Modulus:
    """``scale * omega_gradF`` as a :class:`Modulus` (validity range of the basis)."""
    if scale == 0.0:
        return Modulus.linear(0.0, math.inf, name)
    t_max = float(basis.modulus_range)

    def func(t: float, _b=basis, _s=scale) -> float:
        return _s * float(_b.grad_modulus(t))

    return Modulus(func, t_max, None, name)


def paper_modulus(basis: Basis, coeffs: Any) -> List[Modulus]:
    """Per batch item, eq. (9) as a :class:`Modulus` ``t -> 2 |||c||| omega_gradF(t)``.

    ``coeffs``: ``(B, n, 2)`` or ``(n, 2)`` non-affine coefficients. Returns ``B`` moduli.

    >>> from torchppm import BSplineBasis, Domain
    >>> b = BSplineBasis(Domain.from_shape(16, 16), 4)
    >>> round(paper_modulus(b, torch.full((16, 2), 0.5))[0](0.3), 12)
    6.4
    """
    c = _check_coeffs(basis, coeffs).cpu()
    _need_modulus(basis)
    norms = _coeff_norms(c).amax(dim=-1)
    return [_basis_modulus(basis, 2.0 * float(v), f"2 |||c||| omega_gradF ({basis.name})") for v in norms]


def jacobian_modulus(basis: Basis, coeffs: Any) -> List[Modulus]:
    """Per batch item, a modulus of ``J`` in the Frobenius norm: ``sqrt(n_u^2 + n_v^2) omega_gradF``
    with ``n_l = sum_i |c_i^l|`` (eq. 8 for ``grad u`` and ``grad v``).

    >>> from torchppm import BSplineBasis, Domain
    >>> b = BSplineBasis(Domain.from_shape(16, 16), 4)
    >>> jacobian_modulus(b, torch.zeros(16, 2))[0].is_zero
    True
    """
    c = _check_coeffs(basis, coeffs).cpu()
    _need_modulus(basis)
    n = _coeff_norms(c)
    return [_basis_modulus(basis, float(torch.linalg.vector_norm(v)), "|J| modulus (eq. 8)") for v in n]
