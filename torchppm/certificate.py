"""Certificates: from distortion measured on collocation points to a bound on the whole domain.

Paper Sec. 4. A map ``f(x) = A x + b + sum_i c_i f_i(x)`` has singular-value functions
``Sigma(x)``, ``sigma(x)`` that are ``omega``-continuous (Lemma 2 + eq. 9). Lemma 1 then bounds
them everywhere from their values on a collocation set ``Z`` of fill distance ``h``:
``sigma(z) - omega(h) <= sigma(x) <= Sigma(x) <= Sigma(z) + omega(h)``.

This module provides

* the moduli: :func:`omega_paper` (eq. 9), :func:`paper_modulus`, the B-spline local bound
  :func:`bspline_cell_lipschitz` / :func:`local_modulus` (beyond the paper), wrapped in
  :class:`Modulus` (callable, with a monotone inverse);
* the bounds :func:`iso_bound` (eq. 11, Lemma-1 form) and :func:`conf_bound` (eq. 13);
* the three strategies :func:`strategy1` (eq. 11 / 13), :func:`strategy2` (eq. 14 / 15) and
  :func:`strategy3` (eq. 16 / 17), each returning a :class:`StrategyResult` whose ``value`` is
  ``None`` (with a ``reason``) whenever nothing can be certified;
* :func:`certify`, a tiled dense evaluation of the Jacobian on a collocation grid that turns the
  MEASURED extremes into a :class:`Certificate` (``k_max``, local and global injectivity), and
  :func:`certify_adaptive`, which refines only the blocks whose bound misses a target.

What ``certify`` proves (see its docstring for the exact quantities):

* ``k_max``: ``D(f; x) <= k_max`` for every ``x`` in the domain (``None`` if not proven);
* ``locally_injective``: ``sigma(x) > 0`` everywhere (proven lower bound) and ``det J > 0`` at every
  collocation point, hence ``det J > 0`` on the whole domain (every domain point is joined to a
  collocation point by a segment on which ``sigma > 0``);
* ``globally_injective``: ``True`` only with a proof that ``f`` is injective on the boundary
  (``f`` equals an affine map with ``det A > 0`` on the boundary, or, on a rectangle, the image
  of the boundary is certified to be a simple closed curve); then the degree argument below
  gives injectivity on the whole domain. ``False`` when a fold is proven (``det J`` takes both
  signs on the connected rectangle), ``None`` otherwise, with the reason.

Floating-point rounding of the float64 Jacobians is covered by a margin of
``1e-12 * max(1, Sigma_max)`` added to ``omega(h)`` inside :func:`certify`; the public bound
and strategy functions implement the equations exactly.
"""
from __future__ import annotations

import dataclasses
import logging
import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Dict, List, Optional, Tuple, Union

import numpy as np
import torch
import torch.nn.functional as F

from ._checks import check_K, check_positive
from .bases.base import Basis
from .bases.bspline import BSplineBasis
from .distortion import singular_values
from .domain import Domain
from .mapping import PlanarMap, evaluate

__all__ = [
    "Modulus",
    "StrategyResult",
    "CellLipschitz",
    "Certificate",
    "omega_paper",
    "paper_modulus",
    "bspline_cell_lipschitz",
    "local_modulus",
    "iso_bound",
    "conf_bound",
    "strategy1",
    "strategy2",
    "strategy3",
    "certify",
    "certify_adaptive",
]

log = logging.getLogger(__name__)

#: default cap on the number of evaluated grid points (6000 x 6000)
DEFAULT_MAX_POINTS = 36_000_000
#: points per side of the grid when the modulus vanishes (affine maps) or is very small
MIN_POINTS_PER_SIDE = 65
#: relative floating-point margin added to omega(h) inside ``certify``
ROUND_MARGIN = 1e-12
#: most boundary samples the boundary-curve certificate may use
MAX_BOUNDARY_SAMPLES = 400_000
#: tile budget: elements of one (B, rows, nx) plane
_TILE_ELEMS = 1 << 22
#: batch-chunk budget: elements of the per-chunk factor matrices (B-spline: 8 gy B nx)
_BATCH_ELEMS = 1 << 24

_KINDS = ("iso", "conf")
_METHODS = ("local", "paper")


# ============================================================================ checks
def _check_kind(kind: Any) -> str:
    if kind not in _KINDS:
        raise ValueError(f"kind: expected 'iso' or 'conf', got {kind!r}")
    return kind


def _check_nonneg(value: Any, name: str) -> float:
    if isinstance(value, bool):
        raise ValueError(f"{name}: expected a number >= 0, got {value!r}")
    try:
        v = float(value)
    except Exception as exc:
        raise ValueError(f"{name}: expected a number >= 0, got {value!r}") from exc
    if math.isnan(v) or v < 0:
        raise ValueError(f"{name}: must be >= 0 (inf allowed), got {value!r}")
    return v


def _check_pos(value: Any, name: str) -> float:
    if isinstance(value, bool):
        raise ValueError(f"{name}: expected a positive number, got {value!r}")
    return check_positive(value, name)


def _check_Kv(value: Any, name: str) -> float:
    if isinstance(value, bool):
        raise ValueError(f"{name}: expected a number >= 1, got {value!r}")
    return check_K(value, name)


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
    """

    func: Callable[[float], float]
    t_max: float = math.inf
    lipschitz: Optional[float] = None
    name: str = ""

    @classmethod
    def linear(cls, L: float, t_max: float = math.inf, name: str = "") -> "Modulus":
        """``omega(t) = L t`` (``L >= 0``)."""
        Lf = _check_nonneg(L, "L")
        if not math.isfinite(Lf):
            raise ValueError(f"L: a Lipschitz constant must be finite, got {L!r}")
        return cls(lambda t, _L=Lf: _L * t, float(t_max), Lf, name or f"{Lf:.6g} t")

    def __call__(self, t: float) -> float:
        """``omega(t)`` for ``t >= 0`` (``inf`` beyond ``t_max``)."""
        tv = _check_nonneg(t, "t")
        if tv > self.t_max:
            return math.inf
        if self.lipschitz is not None:
            return self.lipschitz * tv if tv > 0 else 0.0
        return float(self.func(tv)) if tv > 0 else 0.0

    @property
    def is_zero(self) -> bool:
        """``omega == 0`` identically (an affine map)."""
        if self.lipschitz is not None:
            return self.lipschitz == 0.0
        t = min(self.t_max, 1.0)
        return float(self.func(t)) == 0.0

    def inverse(self, y: float) -> float:
        """The largest ``t`` in ``[0, t_max]`` with ``omega(t) <= y`` (``inf`` if unbounded).

        Exact for Lipschitz moduli; otherwise bisection to relative precision ``1e-15`` returning
        the lower end, so ``omega(inverse(y)) <= y`` always holds.
        """
        yv = _check_nonneg(y, "y")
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


def _as_modulus(omega: Any, name: str = "omega") -> Modulus:
    """``Modulus`` | callable ``t -> float`` | number (Lipschitz constant) -> :class:`Modulus`."""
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
    if not isinstance(basis, Basis):
        raise ValueError(f"basis: expected a torchppm basis, got {type(basis).__name__}")
    if not isinstance(coeffs, torch.Tensor):
        try:
            coeffs = torch.as_tensor(np.asarray(coeffs, dtype=np.float64))
        except Exception as exc:
            raise ValueError(f"coeffs: cannot convert {type(coeffs).__name__} to a tensor") from exc
    c = coeffs.detach()
    if c.ndim == 2:
        c = c.unsqueeze(0)
    if c.ndim != 3 or tuple(c.shape[1:]) != (basis.n, 2) or not c.is_floating_point():
        raise ValueError(f"coeffs: expected a float (B, {basis.n}, 2) or ({basis.n}, 2) tensor, got "
                         f"{tuple(coeffs.shape)} {coeffs.dtype}")
    if not bool(torch.isfinite(c).all()):
        raise ValueError("coeffs: contains NaN or inf values")
    return c.to(torch.float64)


def _coeff_norms(c: torch.Tensor) -> torch.Tensor:
    """``(B, 2)``: ``sum_i |c_i^l|`` per component ``l`` (eq. 8)."""
    return c.abs().sum(dim=1)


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
    """
    c = _check_coeffs(basis, coeffs).cpu()
    tt = torch.as_tensor(np.asarray(t.detach().cpu() if isinstance(t, torch.Tensor) else t, dtype=np.float64))
    if bool(torch.isnan(tt).any()) or bool((tt < 0).any()):
        raise ValueError(f"t: distances must be >= 0 and not NaN, got {t!r}")
    if not basis.has_modulus:
        raise ValueError(f"basis: no gradient modulus is known for basis {basis.name!r}")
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
    """
    c = _check_coeffs(basis, coeffs).cpu()
    if not basis.has_modulus:
        raise ValueError(f"basis: no gradient modulus is known for basis {basis.name!r}")
    norms = _coeff_norms(c).amax(dim=-1)
    return [_basis_modulus(basis, 2.0 * float(v), f"2 |||c||| omega_gradF ({basis.name})") for v in norms]


def _gradient_jacobian_modulus(basis: Basis, c: torch.Tensor) -> List[Modulus]:
    """Per batch item, a modulus of ``J`` in the Frobenius norm: ``sqrt(n_u^2 + n_v^2) omega_gradF``
    with ``n_l = sum_i |c_i^l|`` (eq. 8 for ``grad u`` and ``grad v``)."""
    n = _coeff_norms(c.cpu())
    return [_basis_modulus(basis, float(torch.linalg.vector_norm(v)), "|J| modulus (eq. 8)") for v in n]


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
        raise ValueError(f"basis: expected a BSplineBasis, got {type(basis).__name__}")
    if isinstance(pad, bool) or not isinstance(pad, (int, np.integer)) or int(pad) < 0:
        raise ValueError(f"pad: expected an integer >= 0, got {pad!r}")
    c = _check_coeffs(basis, coeffs)
    gx, gy = basis.grid
    B = c.shape[0]
    dx, dy = basis.spacing
    P = int(pad)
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


def local_modulus(basis: BSplineBasis, coeffs: Any) -> List[Modulus]:
    """Per batch item, the Lipschitz modulus ``max_cells (Lu + Lv) t`` of ``Sigma`` and ``sigma``
    over the basis' domain (from :func:`bspline_cell_lipschitz`).

    Lemma 2 (Appendix B) with separate moduli: ``|J_S(x) - J_S(y)| <= (w_u + w_v)/2`` and the
    same for ``J_A``, so ``Sigma = |J_S| + |J_A|`` and ``sigma = ||J_S| - |J_A||`` are
    ``(w_u + w_v)``-continuous; ``w_u + w_v <= 2 max(w_u, w_v)`` is the paper's form.
    """
    cells = bspline_cell_lipschitz(basis, coeffs)
    tot = cells.total.reshape(cells.Lu.shape[0], -1).amax(dim=1).cpu()
    return [Modulus.linear(float(v), math.inf, "local B-spline (Lu + Lv) t") for v in tot]


# ============================================================================ bounds (eq. 11, 13)
def iso_bound(Sigma_max: float, sigma_min: float, omega_h: float) -> Optional[float]:
    """Isometric distortion bound on the domain, eq. (11) in its Lemma-1 form.

    ``D_iso(x) <= max(Sigma_max + w, 1 / (sigma_min - w))`` with ``w = omega(h)``, where
    ``Sigma_max`` / ``sigma_min`` bound ``Sigma`` / ``sigma`` on the collocation points (eq. 10
    is the case ``Sigma_max = K``, ``sigma_min = 1/K``). Returns ``None`` when
    ``sigma_min <= w``: then ``sigma`` may vanish and nothing is certified.
    """
    S = _check_nonneg(Sigma_max, "Sigma_max")
    s = _check_nonneg(sigma_min, "sigma_min")
    w = _check_nonneg(omega_h, "omega_h")
    if not math.isfinite(S) or not math.isfinite(s):
        raise ValueError("Sigma_max, sigma_min: must be finite")
    if s > S:
        raise ValueError(f"sigma_min: must be <= Sigma_max, got {sigma_min!r} > {Sigma_max!r}")
    if not s > w:
        return None
    return max(S + w, 1.0 / (s - w))  # eq. (11)


def conf_bound(K: float, delta: float, omega_h: float) -> Optional[float]:
    """Conformal distortion bound on the domain, eq. (13): ``K (delta + w) / (delta - w)``.

    ``K``: conformal distortion bound on the collocation points; ``delta``: lower bound of
    ``sigma`` on them (eq. 12); ``w = omega(h)``. Returns ``None`` when ``delta <= w``.
    (``sigma(x) >= delta - w`` then also holds everywhere.)
    """
    Kv = _check_Kv(K, "K")
    d = _check_pos(delta, "delta")
    w = _check_nonneg(omega_h, "omega_h")
    if not d > w:
        return None
    return Kv * (d + w) / (d - w)  # eq. (13)


# ============================================================================ strategies
@dataclass(frozen=True)
class StrategyResult:
    """Outcome of a control strategy of Sec. 4.

    Attributes:
        strategy: 1, 2 or 3.
        kind: ``"iso"`` or ``"conf"``.
        value: strategy 1: ``K_max``; strategy 2: the fill distance ``h`` (``inf`` when the
            modulus vanishes); strategy 3: the bound ``K`` to enforce on the points.
            ``None`` when nothing can be certified.
        reason: why ``value`` is ``None`` (else ``None``).
        omega_h: ``omega(h)`` used (strategies 1 and 3) or reached (strategy 2).
    """

    strategy: int
    kind: str
    value: Optional[float]
    reason: Optional[str] = None
    omega_h: Optional[float] = None

    @property
    def ok(self) -> bool:
        """Whether a value was certified."""
        return self.value is not None


def _need_delta(kind: str, delta: Any) -> Optional[float]:
    if kind == "conf":
        if delta is None:
            raise ValueError("delta: the conformal bound needs delta > 0 (eq. 12)")
        return _check_pos(delta, "delta")
    if delta is not None:
        _check_pos(delta, "delta")
    return None


def strategy1(K: float, h: float, omega: Any, kind: str = "iso", delta: Optional[float] = None
              ) -> StrategyResult:
    """Strategy 1: given ``K`` enforced on ``Z`` and its fill distance ``h``, bound ``K_max``.

    iso: eq. (11) ``K_max = max(K + w, 1/(1/K - w))``, needs ``1/K > w``;
    conf: eq. (13) ``K_max = K (delta + w)/(delta - w)``, needs ``delta > w``; ``w = omega(h)``.

    Args:
        K: bound on the collocation points (``>= 1``).
        h: fill distance (``> 0``, model units).
        omega: :class:`Modulus`, callable or Lipschitz constant of ``Sigma``, ``sigma``.
        kind: ``"iso"`` or ``"conf"``; delta: ``sigma`` lower bound on ``Z`` (conf only).
    """
    kind = _check_kind(kind)
    Kv = _check_Kv(K, "K")
    hv = _check_pos(h, "h")
    mod = _as_modulus(omega)
    d = _need_delta(kind, delta)
    w = mod(hv)
    if not math.isfinite(w):
        return StrategyResult(1, kind, None, f"h = {hv:.6g} exceeds the modulus' validity range "
                                             f"({mod.t_max:.6g})", w)
    if kind == "iso":
        v = iso_bound(Kv, 1.0 / Kv, w)
        if v is None:
            return StrategyResult(1, kind, None, f"1/K = {1.0 / Kv:.6g} <= omega(h) = {w:.6g}: "
                                                 "cannot bound (eq. 11)", w)
        return StrategyResult(1, kind, v, None, w)
    v = conf_bound(Kv, d, w)
    if v is None:
        return StrategyResult(1, kind, None, f"delta = {d:.6g} <= omega(h) = {w:.6g}: cannot bound (eq. 13)", w)
    return StrategyResult(1, kind, v, None, w)


def strategy2(K: float, K_max: float, omega: Any, kind: str = "iso", delta: Optional[float] = None
              ) -> StrategyResult:
    """Strategy 2: given ``K`` on ``Z`` and a target ``K_max > K``, the fill distance that suffices.

    iso: eq. (14) ``h = omega^-1(min(K_max - K, 1/K - 1/K_max))``;
    conf: eq. (15) ``h = omega^-1(delta (K_max - K)/(K_max + K))``.
    ``omega^-1`` is the largest ``t`` with ``omega(t) <= y`` (bisection for non-Lipschitz moduli,
    capped at the modulus' validity range); ``value = inf`` when ``omega`` vanishes.
    """
    kind = _check_kind(kind)
    Kv = _check_Kv(K, "K")
    Km = _check_Kv(K_max, "K_max")
    mod = _as_modulus(omega)
    d = _need_delta(kind, delta)
    if not Km > Kv:
        if mod.is_zero and Km == Kv:
            return StrategyResult(2, kind, mod.t_max, None, 0.0)
        return StrategyResult(2, kind, None, f"K_max = {Km:.6g} must exceed K = {Kv:.6g}")
    if kind == "iso":
        y = min(Km - Kv, 1.0 / Kv - 1.0 / Km)  # eq. (14)
    else:
        y = d * (Km - Kv) / (Km + Kv)  # eq. (15)
    hv = mod.inverse(y)
    if not hv > 0:
        return StrategyResult(2, kind, None, "the modulus admits no positive fill distance", y)
    return StrategyResult(2, kind, hv, None, mod(hv) if math.isfinite(hv) else 0.0)


def strategy3(K_max: float, h: float, omega: Any, kind: str = "iso", delta: Optional[float] = None
              ) -> StrategyResult:
    """Strategy 3: given ``h`` and a target ``K_max``, the bound ``K`` to enforce on ``Z``.

    iso: eq. (16) ``K = min(K_max - w, 1/(1/K_max + w))``;
    conf: eq. (17) ``K = K_max (delta - w)/(delta + w)`` with ``delta > w`` required
    (``delta`` is the ``sigma`` lower bound enforced on ``Z``). ``None`` when ``K < 1``.
    """
    kind = _check_kind(kind)
    Km = _check_Kv(K_max, "K_max")
    hv = _check_pos(h, "h")
    mod = _as_modulus(omega)
    d = _need_delta(kind, delta)
    w = mod(hv)
    if not math.isfinite(w):
        return StrategyResult(3, kind, None, f"h = {hv:.6g} exceeds the modulus' validity range "
                                             f"({mod.t_max:.6g})", w)
    if kind == "iso":
        Kv = min(Km - w, 1.0 / (1.0 / Km + w))  # eq. (16)
    else:
        if not d > w:
            return StrategyResult(3, kind, None, f"delta = {d:.6g} <= omega(h) = {w:.6g} (eq. 17)", w)
        Kv = Km * (d - w) / (d + w)  # eq. (17)
    if Kv < 1.0:
        return StrategyResult(3, kind, None, f"no K >= 1 reaches K_max = {Km:.6g} at h = {hv:.6g} "
                                             f"(omega(h) = {w:.6g})", w)
    return StrategyResult(3, kind, Kv, None, w)


# ============================================================================ certificate
def _json_safe(v: Any) -> Any:
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return v
    if isinstance(v, (tuple, list)):
        return [_json_safe(x) for x in v]
    if isinstance(v, dict):
        return {str(k): _json_safe(x) for k, x in v.items()}
    if isinstance(v, (np.floating, np.integer)):
        return _json_safe(v.item())
    return v


@dataclass(frozen=True)
class Certificate:
    """What :func:`certify` proved about one map (one batch item).

    Measured on the collocation points ``Z`` (the ``*_on_points`` fields) and proven on the
    whole domain (``k_max``, ``Sigma_upper``, ``sigma_lower``, injectivity).

    Attributes:
        kind: ``"iso"`` or ``"conf"``.
        K: the bound the points were expected to satisfy (used to plan the grid);
            ``points_within_K`` says whether they do.
        delta: the ``sigma`` lower bound given for ``kind="conf"`` (``None`` if not given).
        method: ``"local"`` (B-spline second-difference bound), ``"paper"`` (eq. 9), or
            ``"paper (fallback: ...)"`` when the local bound is unavailable for the basis.
        k_max: proven bound of the distortion on the whole domain; ``None`` if not certified.
        k_max_paper: the same measured values with the paper modulus (eq. 9), for comparison.
        max_distortion_on_points: ``max_z D(z)`` (``inf`` if ``det J <= 0`` somewhere on ``Z``).
        min_sigma_on_points, max_Sigma_on_points, min_det_on_points: extremes on ``Z``.
        sigma_lower, Sigma_upper: proven bounds of ``sigma`` / ``Sigma`` on the domain
            (``sigma_lower <= 0`` means ``sigma > 0`` is not proven).
        fill_distance: ``h`` of ``Z`` (eq. 5, model units).
        omega_h: the modulus at ``h`` that was used: paper ``omega(h)``, local
            ``h * max_cells (Lu + Lv)`` (the largest per-point value).
        omega_h_paper: eq. (9) at ``h`` (``inf`` beyond the modulus' range, ``nan`` if unknown).
        points_within_K: ``max_distortion_on_points <= K``.
        locally_injective: ``sigma > 0`` proven everywhere and ``det J > 0`` on ``Z``.
        boundary_injective: ``True`` if proven, ``None`` if not proven.
        globally_injective: ``True`` (proven), ``False`` (a fold is proven), ``None`` (unknown).
        reason: why ``k_max`` is ``None`` (else ``None``).
        injectivity_reason: how global injectivity was proven, or why not.
        points_evaluated: collocation points used; grid_shape: ``(ny, nx)`` evaluated grid.
        seconds: wall time of the whole :func:`certify` call (shared by a batch).
        batch_index, batch_size: position of this map in the batch.
        notes: extra remarks (grid capped, fallbacks, passes).
    """

    kind: str
    K: float
    delta: Optional[float]
    method: str
    k_max: Optional[float]
    k_max_paper: Optional[float]
    max_distortion_on_points: float
    min_sigma_on_points: float
    max_Sigma_on_points: float
    min_det_on_points: float
    sigma_lower: float
    Sigma_upper: float
    fill_distance: float
    omega_h: float
    omega_h_paper: float
    points_within_K: bool
    locally_injective: bool
    boundary_injective: Optional[bool]
    globally_injective: Optional[bool]
    reason: Optional[str]
    injectivity_reason: Optional[str]
    points_evaluated: int
    grid_shape: Tuple[int, int]
    seconds: float
    batch_index: int = 0
    batch_size: int = 1
    notes: Tuple[str, ...] = field(default_factory=tuple)

    @property
    def certified(self) -> bool:
        """``k_max`` was proven (which includes local injectivity)."""
        return self.k_max is not None and self.locally_injective

    def as_dict(self) -> Dict[str, Any]:
        """JSON-safe dict (non-finite floats become the strings ``"inf"``, ``"-inf"``, ``"nan"``)."""
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        d["certified"] = self.certified
        return _json_safe(d)

    def summary(self) -> str:
        """One line: what was proven, with the grid and the time."""
        head = f"{self.kind} certificate [{self.method}]"
        if self.batch_size > 1:
            head += f" (map {self.batch_index + 1}/{self.batch_size})"
        grid = f"{self.points_evaluated:,} points, h={self.fill_distance:.3g}, {self.seconds:.2f} s"
        if self.k_max is None:
            return (f"{head}: NOT certified ({self.reason}); max distortion on points "
                    f"{self.max_distortion_on_points:.4g}; {grid}")
        inj = "globally injective" if self.globally_injective else (
            "locally injective" + ("" if self.globally_injective is None else ", NOT globally injective"))
        return f"{head}: distortion <= {self.k_max:.6g} everywhere; {inj}; {grid}"


# ---------------------------------------------------------------------------- grid
@dataclass(frozen=True)
class _Grid:
    xs: torch.Tensor  # (nx,) on the evaluation device
    ys: torch.Tensor  # (ny,)
    h: float
    spacing: Tuple[float, float]
    keep: Optional[torch.Tensor]  # (ny, nx) bool (masked domains) or None
    npoints: int

    @property
    def shape(self) -> Tuple[int, int]:
        return (int(self.ys.shape[0]), int(self.xs.shape[0]))


def _rect_counts(domain: Domain, step: float) -> Tuple[int, int]:
    """``(nx, ny)`` of :meth:`Domain.collocation_grid` (rectangle) for a spacing ``step``."""
    xm, ym = domain.extent
    nx = max(2, int(math.ceil(xm / step - 1e-9)) + 1)
    ny = max(2, int(math.ceil(ym / step - 1e-9)) + 1)
    return nx, ny


def _mask_counts(domain: Domain, step: float) -> Tuple[int, int]:
    xm, ym = domain.extent
    half = 0.5 / domain.scale
    return (int(math.ceil((xm + 2 * half) / step - 1e-9)) + 1, int(math.ceil((ym + 2 * half) / step - 1e-9)) + 1)


def _capped_step(domain: Domain, step: float, cap: int) -> Tuple[float, bool]:
    """The smallest spacing ``>= step`` whose grid has at most ``cap`` points."""
    counts = _rect_counts if domain.mask is None else _mask_counts
    nx, ny = counts(domain, step)
    if nx * ny <= cap:
        return step, False
    xm, ym = domain.extent
    s = max(step, math.sqrt(xm * ym / cap))
    for _ in range(100000):  # scalar search, a few iterations in practice
        nx, ny = counts(domain, s)
        if nx * ny <= cap:
            return s, True
        s *= 1.0 + 1e-3
    raise ValueError(f"max_points: cannot fit a grid in {cap} points")  # pragma: no cover


def _build_grid(domain: Domain, step: float, device: torch.device) -> _Grid:
    """Collocation grid of spacing ``step`` without materialising the points of a rectangle.

    Mirrors :meth:`Domain.collocation_grid` (same axes and fill distance); masked domains
    use it directly and keep only its points (``CollocationGrid.index``).
    """
    if domain.mask is None:
        nx, ny = _rect_counts(domain, step)
        xs, ys = domain.grid_axes(nx, ny, dtype=torch.float64, device=device)
        xm, ym = domain.extent
        dx, dy = xm / (nx - 1), ym / (ny - 1)
        return _Grid(xs, ys, 0.5 * math.hypot(dx, dy), (dx, dy), None, nx * ny)
    cg = domain.collocation_grid(spacing=step)
    ny, nx = cg.shape
    keep = torch.zeros(ny * nx, dtype=torch.bool)
    keep[cg.index.cpu()] = True
    return _Grid(cg.xs.to(device), cg.ys.to(device), float(cg.fill_distance), tuple(cg.spacing),
                 keep.reshape(ny, nx).to(device), len(cg))


# ---------------------------------------------------------------------------- local field
class _LocalField:
    """Per collocation point ``2 h L_z``, ``L_z`` = max of ``Lu + Lv`` over the knot cells meeting
    the (up to four) grid cells around ``z``; served as runs of grid rows sharing one row profile.

    Why per point: every domain point ``x`` lies in a grid cell ``C`` whose nearest corner ``z`` is
    within ``h``; the segment ``[x, z]`` lies in ``C``, on which ``Sigma`` and ``sigma`` are
    ``L_C``-Lipschitz with ``L_C <= L_z``. The maximum over ``z`` of the per-point bound equals the
    maximum over cells of the per-cell bound (each side dominates the other).

    ``L_z`` depends on the row only through the knot-row range of its star, so consecutive rows
    with the same range form a run whose values are one ``(B, 1, nx)`` profile (broadcast, never
    expanded to a per-point array).
    """

    def __init__(self, cells: CellLipschitz, grid: _Grid) -> None:
        L = cells.total  # (B, Ky, Kx)
        B, Ky, Kx = L.shape
        dev = L.device
        self.L_max = cells.total[:, cells.domain_cells()[0], cells.domain_cells()[1]].reshape(B, -1).amax(dim=1)
        xs, ys = grid.xs.to(torch.float64), grid.ys.to(torch.float64)
        sx, sy = grid.spacing

        def ranges(c: torch.Tensor, s: float, o: float, d: float, K: int) -> Tuple[torch.Tensor, torch.Tensor]:
            # knot cells [o + k d, o + (k+1) d] meeting [c - s, c + s] clipped to the grid
            lo_c = torch.clamp(c - s, min=float(c[0]))
            hi_c = torch.clamp(c + s, max=float(c[-1]))
            lo = torch.ceil((lo_c - o) / d - 1.0 - 1e-9).long().clamp(0, K - 1)
            hi = torch.floor((hi_c - o) / d + 1e-9).long().clamp(0, K - 1)
            return lo, torch.maximum(hi, lo)

        plo, phi = ranges(xs, sx, cells.x_left, cells.dx, Kx)
        qlo, qhi = ranges(ys, sy, cells.y_top, cells.dy, Ky)
        # distinct knot-row ranges (runs of consecutive grid rows) and column ranges
        rkey = (qlo * Ky + qhi).cpu()
        change = torch.ones_like(rkey, dtype=torch.bool)
        change[1:] = rkey[1:] != rkey[:-1]
        starts = torch.nonzero(change).reshape(-1).tolist() + [int(rkey.shape[0])]
        self._runs = list(zip(starts[:-1], starts[1:]))  # [start, stop) of each run
        rq_lo = qlo[torch.tensor(starts[:-1], device=qlo.device)]
        rq_hi = qhi[torch.tensor(starts[:-1], device=qhi.device)]
        Lr = L.index_select(1, rq_lo)  # (B, R, Kx): max over each run's knot rows
        for o in range(1, int((rq_hi - rq_lo).max()) + 1):
            Lr = torch.maximum(Lr, L.index_select(1, torch.minimum(rq_lo + o, rq_hi)))
        Lc = Lr.index_select(2, plo)  # (B, R, nx): max over each column's knot columns
        for o in range(1, int((phi - plo).max()) + 1):
            Lc = torch.maximum(Lc, Lr.index_select(2, torch.minimum(plo + o, phi)))
        self._w2 = ((2.0 * grid.h) * Lc).to(dev)  # (B, R, nx)

    def runs(self, sl: slice) -> List[Tuple[slice, torch.Tensor]]:
        """For the grid rows ``sl``: ``(local row slice, 2 h L_z profile (B, 1, nx))`` per run."""
        out = []
        for r, (a, b) in enumerate(self._runs):
            lo, hi = max(a, sl.start), min(b, sl.stop)
            if lo < hi:
                out.append((slice(lo - sl.start, hi - sl.start), self._w2[:, r:r + 1]))
        return out


def _cells_for_grid(basis: BSplineBasis, coeffs: torch.Tensor, grid: _Grid,
                    unpadded: Optional[CellLipschitz] = None) -> CellLipschitz:
    """Knot-cell bounds padded far enough to cover the grid (masked grids overhang by 1/2 px);
    ``unpadded`` is returned as is when no padding is needed."""
    xm, ym = basis.domain.extent
    dx, dy = basis.spacing
    over = max(0.0, -float(grid.xs[0]), float(grid.xs[-1]) - xm)
    overy = max(0.0, -float(grid.ys[0]), float(grid.ys[-1]) - ym)
    pad = 0
    if over > 0 or overy > 0:
        pad = int(math.ceil(max(over / dx, overy / dy))) + 1
    if pad == 0 and unpadded is not None:
        return unpadded
    return bspline_cell_lipschitz(basis, coeffs, pad)


# ---------------------------------------------------------------------------- dense scan
def _tile_rows(B: int, nx: int) -> int:
    """Rows per tile: >= 64 (the separable B-spline path is slow on thinner tiles), bounded memory."""
    rows = max(64, int(math.ceil(262_144 / max(nx, 1))))
    cap = max(8, _TILE_ELEMS // max(1, B * nx))
    return max(1, min(rows, cap))


def _generic_part_tiles(basis: Basis, coeffs: torch.Tensor, A: torch.Tensor, grid: _Grid, rows: int):
    """Row tiles of ``(2 J_S, 2 J_A)`` components ``[p, q, a, b]``, each ``(B, r, nx)``, through
    ``basis.iter_grid_planes`` plus the constant Jacobian ``A`` of the affine part (eq. 19)."""
    B = coeffs.shape[0]
    a00, a01, a10, a11 = A[:, 0, 0], A[:, 0, 1], A[:, 1, 0], A[:, 1, 1]
    consts = [(c.reshape(B, 1, 1), bool((c != 0).any())) for c in (a00 + a11, a01 - a10, a00 - a11, a01 + a10)]
    for sl, _, J in basis.iter_grid_planes(coeffs, grid.xs, grid.ys, rows, 1, False):
        ux, uy, vx, vy = J[:, 0, 0], J[:, 0, 1], J[:, 1, 0], J[:, 1, 1]  # (B, r, nx) each
        parts = [ux + vy, uy - vx, ux - vy, uy + vx]  # 2 J_S, 2 J_A of the non-affine part
        for t, (c, nz) in zip(parts, consts):
            if nz:
                t.add_(c)
        yield sl, parts


def _bspline_part_tiles(basis: BSplineBasis, coeffs: torch.Tensor, A: torch.Tensor, grid: _Grid, rows: int):
    """Same tiles as :func:`_generic_part_tiles` for B-splines, one matrix product per tile.

    ``2 J_S`` and ``2 J_A`` are linear in the coefficients: with the 1D factor matrices
    ``By0, By1 (ny, gy)`` and ``CXd = C Bxd^T (gy, nx)`` per component,
    ``u_x + v_y = [By0 | By1] [CX1_u; CX0_v]``, ``u_y - v_x = [By0 | By1] [-CX1_v; CX0_u]``,
    ``u_x - v_y = [By0 | By1] [CX1_u; -CX0_v]``, ``u_y + v_x = [By0 | By1] [CX1_v; CX0_u]``:
    all four planes of a tile come from one ``(r, 2 gy) @ (2 gy, 4 B nx)`` product. On a grid inside
    the bounding rectangle the affine part is added in coefficient space (the Greville abscissae
    ``g_i`` reproduce ``x`` there: ``sum_i (A g_i) f_i = A x``), so it costs nothing per point.
    """
    B = coeffs.shape[0]
    gx, gy = basis.grid
    xs, ys = grid.xs.to(torch.float64), grid.ys.to(torch.float64)
    xm, ym = basis.domain.extent
    inside = (float(xs[0]) >= 0.0 and float(xs[-1]) <= xm * (1 + 1e-15)
              and float(ys[0]) >= 0.0 and float(ys[-1]) <= ym * (1 + 1e-15))
    c = coeffs
    if inside:
        (dx, dy), (ox, oy) = basis.spacing, basis.origin
        X = ox + (torch.arange(gx, dtype=torch.float64, device=c.device) + 2.0) * dx
        Y = oy + (torch.arange(gy, dtype=torch.float64, device=c.device) + 2.0) * dy
        G = torch.stack(torch.broadcast_tensors(X.unsqueeze(0), Y.unsqueeze(1)), -1).reshape(-1, 2)  # (n, 2)
        c = c + torch.einsum("nj,bij->bni", G, A[:, :, :2])  # Greville: sum (A g_i) f_i = A x
    Bx0, Bx1 = (m.transpose(0, 1) for m in basis.axis_matrices(xs, 0, 1))  # (gx, nx)
    By0, By1 = basis.axis_matrices(ys, 1, 1)  # (ny, gy)
    C = c.reshape(B, gy, gx, 2).permute(0, 3, 1, 2)  # (B, 2, gy, gx)
    CX0, CX1 = torch.matmul(C, Bx0), torch.matmul(C, Bx1)  # (B, 2, gy, nx)
    M = torch.stack([torch.cat([CX1[:, 0], CX0[:, 1]], 1), torch.cat([-CX1[:, 1], CX0[:, 0]], 1),
                     torch.cat([CX1[:, 0], -CX0[:, 1]], 1), torch.cat([CX1[:, 1], CX0[:, 0]], 1)], 1)
    nx = xs.shape[0]
    M = M.permute(2, 0, 1, 3).reshape(2 * gy, B * 4 * nx)  # (2 gy, B * 4 * nx)
    Yf = torch.cat([By0, By1], 1)  # (ny, 2 gy)
    consts = None
    if not inside:
        a00, a01, a10, a11 = A[:, 0, 0], A[:, 0, 1], A[:, 1, 0], A[:, 1, 1]
        consts = [cc.reshape(B, 1, 1) for cc in (a00 + a11, a01 - a10, a00 - a11, a01 + a10)]
    # banded rows: grid row y touches the 4 functions j0(y)..j0(y)+3 only (the clamp of
    # BSplineBasis._axis); rows sharing j0 use an (r, 8) @ (8, 4 B nx) product
    ny = ys.shape[0]
    oy_b, dy_b = basis.origin[1], basis.spacing[1]
    j0: Optional[torch.Tensor] = (torch.clamp(torch.floor((ys - oy_b) / dy_b), 3, gy - 1) - 3).long()
    win = j0.unsqueeze(1) + torch.arange(4, device=j0.device)  # (ny, 4)
    outside = By0.abs().sum() + By1.abs().sum() - By0.gather(1, win).abs().sum() - By1.gather(1, win).abs().sum()
    if float(outside) != 0.0:  # pragma: no cover - the window misses a nonzero: use the dense product
        j0 = None
    if j0 is None:
        segs = [(0, ny, None)]
    else:
        jc = j0.cpu()
        cut = (torch.nonzero(jc[1:] != jc[:-1]).reshape(-1) + 1).tolist()
        bounds = [0] + cut + [ny]
        segs = [(a, b, int(jc[a])) for a, b in zip(bounds[:-1], bounds[1:])]
    cache: Dict[int, Tuple[torch.Tensor, torch.Tensor]] = {}
    for a, b, j in segs:
        if j is None:
            cols, Ms = None, M
        else:
            if j not in cache:
                cols = torch.cat([torch.arange(j, j + 4), torch.arange(gy + j, gy + j + 4)]).to(M.device)
                cache = {j: (cols, M.index_select(0, cols))}
            cols, Ms = cache[j]
        for s0 in range(a, b, rows):
            sl = slice(s0, min(b, s0 + rows))
            Ys = Yf[sl] if cols is None else Yf[sl].index_select(1, cols)
            P = torch.matmul(Ys, Ms).view(-1, B, 4, nx).permute(1, 2, 0, 3)  # (B, 4, r, nx) view
            parts = [P[:, k] for k in range(4)]
            if consts is not None:
                parts = [t + cc for t, cc in zip(parts, consts)]
            yield sl, parts


def _scan(basis: Basis, coeffs: torch.Tensor, A: torch.Tensor, grid: _Grid, kind: str,
          local: Optional[_LocalField], fast: bool = True) -> Dict[str, torch.Tensor]:
    """One tiled pass over the grid; returns per-batch ``(B,)`` reductions (doubled quantities:
    ``S2 = 2 Sigma``, ``s2 = 2 (|J_S| - |J_A|)``, signed, ``s2 > 0 <=> det J > 0``).
    ``fast`` uses the single-product B-spline path (:func:`_bspline_part_tiles`)."""
    B = coeffs.shape[0]
    dev = coeffs.device
    inf = math.inf

    def full(v: float) -> torch.Tensor:
        return torch.full((B,), v, dtype=torch.float64, device=dev)

    acc = {"S2max": full(-inf), "s2min": full(inf), "sig2min": full(inf),
           "det4min": full(inf), "nonpos": torch.zeros((B,), dtype=torch.int64, device=dev),
           "confmax": full(-inf), "up2max": full(-inf), "lo2min": full(inf), "confloc": full(-inf)}

    def red(t: torch.Tensor, m: Optional[torch.Tensor], op: str) -> torch.Tensor:
        """Max / min over the collocation points of a ``(B, r, nx)`` tile (mask ``m`` (r, nx))."""
        if m is not None:
            t = t.masked_fill(~m, -inf if op == "max" else inf)
        t = t.reshape(B, -1)
        return t.amax(dim=1) if op == "max" else t.amin(dim=1)

    rows = _tile_rows(B, grid.shape[1])
    tiles = _bspline_part_tiles if (fast and isinstance(basis, BSplineBasis)) else _generic_part_tiles
    for sl, parts in tiles(basis, coeffs, A, grid, rows):
        km = None
        if grid.keep is not None:
            km = grid.keep[sl]
            if not bool(km.any()):
                continue
        nS = (parts[0] * parts[0]).addcmul_(parts[1], parts[1]).sqrt_()  # 2 |J_S|
        nA = (parts[2] * parts[2]).addcmul_(parts[3], parts[3]).sqrt_()  # 2 |J_A|
        S2 = nS + nA  # 2 Sigma (eq. 20)
        s2 = nS.sub_(nA)  # 2 (|J_S| - |J_A|): sigma = |s2| / 2, sign(s2) = sign(det J)
        # column extremes per run of rows: the local profile w_z is constant along a run's
        # columns, so max_z (Sigma_z + w_z) = max_columns (max_rows Sigma + w) exactly
        runs = local.runs(sl) if local is not None else [(slice(0, S2.shape[1]), None)]
        smin = full(inf)
        for rs, w2 in runs:
            kr = km[rs] if km is not None else None
            St, st = S2[:, rs], s2[:, rs]
            if kr is not None:
                St, st = St.masked_fill(~kr, -inf), st.masked_fill(~kr, inf)
            cmax, cmin = St.amax(dim=1), st.amin(dim=1)  # (B, nx)
            acc["S2max"] = torch.maximum(acc["S2max"], cmax.amax(dim=1))
            smin = torch.minimum(smin, cmin.amin(dim=1))
            if w2 is not None:
                acc["up2max"] = torch.maximum(acc["up2max"], (cmax + w2[:, 0]).amax(dim=1))
                acc["lo2min"] = torch.minimum(acc["lo2min"], (cmin - w2[:, 0]).amin(dim=1))
        acc["s2min"] = torch.minimum(acc["s2min"], smin)
        acc["det4min"] = torch.minimum(acc["det4min"], red(S2 * s2, km, "min"))
        folded = bool((smin <= 0).any())
        if folded:
            bad = s2 <= 0 if km is None else (s2 <= 0) & km
            acc["nonpos"] += bad.reshape(B, -1).sum(dim=1)
            acc["sig2min"] = torch.minimum(acc["sig2min"], red(s2.abs(), km, "min"))
        else:
            acc["sig2min"] = torch.minimum(acc["sig2min"], smin)
        if kind != "conf":
            continue
        if folded:
            ratio = torch.where(s2 > 0, S2 / s2.clamp_min(1e-300), torch.full_like(s2, inf))
        else:
            ratio = S2 / s2
        acc["confmax"] = torch.maximum(acc["confmax"], red(ratio, km, "max"))
        if local is None:
            continue
        for rs, w2 in runs:  # per point (Sigma_z + w_z) / (sigma_z - w_z)
            kr = km[rs] if km is not None else None
            up_t = torch.add(S2[:, rs], w2)
            lo_t = torch.sub(s2[:, rs], w2)
            lo = red(lo_t, kr, "min")
            if bool((lo > 0).all()):
                r = red(up_t.div_(lo_t), kr, "max")
            else:
                r = torch.where(lo > 0, red(up_t.div_(lo_t.clamp_min(1e-300)), kr, "max"),
                                torch.full_like(lo, inf))
            acc["confloc"] = torch.maximum(acc["confloc"], r)
    return {k: v.cpu() for k, v in acc.items()}


# ---------------------------------------------------------------------------- global injectivity
def _boundary_touching_bspline(basis: BSplineBasis, domain: Domain) -> torch.Tensor:
    """``(n,)`` bool: B-spline functions that may be nonzero somewhere on the boundary of ``Omega``.

    Rectangle: function ``(i, j)`` has open support ``(i, i+4) x (j, j+4)`` in knot units, the
    domain is ``[3, gx] x [3, gy]``, so it is nonzero on the boundary iff ``i`` or ``j`` is one of
    the three first / last indices (exact). Mask: the closed support meets a closed boundary
    pixel cell (a mask pixel with a non-mask 8-neighbour or on the image border); a superset.
    """
    gx, gy = basis.grid
    if domain.mask is None:
        ex = torch.zeros(gx, dtype=torch.bool)
        ex[:3] = True
        ex[-3:] = True
        ey = torch.zeros(gy, dtype=torch.bool)
        ey[:3] = True
        ey[-3:] = True
        return (ey.unsqueeze(1) | ex.unsqueeze(0)).reshape(-1)
    from scipy import ndimage

    m = domain.mask.cpu().numpy()
    inner = ndimage.binary_erosion(m, structure=np.ones((3, 3), dtype=bool), border_value=0)
    bnd = (m & ~inner).astype(np.int64)
    sat = np.zeros((bnd.shape[0] + 1, bnd.shape[1] + 1), dtype=np.int64)
    sat[1:, 1:] = bnd.cumsum(0).cumsum(1)
    s = domain.scale
    (ox, oy), (dx, dy) = basis.origin, basis.spacing

    def pix_range(o: float, d: float, g: int, size: int) -> Tuple[np.ndarray, np.ndarray]:
        i = np.arange(g)
        a, b = o + i * d, o + (i + 4) * d  # closed support in model units
        lo = np.clip(np.ceil(a * s - 0.5 - 1e-9), 0, size).astype(np.int64)
        hi = np.clip(np.floor(b * s + 0.5 + 1e-9), -1, size - 1).astype(np.int64)
        return lo, np.maximum(hi + 1, lo)

    xl, xh = pix_range(ox, dx, gx, m.shape[1])
    yl, yh = pix_range(oy, dy, gy, m.shape[0])
    cnt = (sat[yh][:, xh] - sat[yl][:, xh] - sat[yh][:, xl] + sat[yl][:, xl])  # (gy, gx)
    return torch.from_numpy(cnt > 0).reshape(-1)


def _affine_on_boundary(basis: Basis, domain: Domain, c: torch.Tensor) -> bool:
    """Whether the non-affine part ``sum c_i f_i`` vanishes identically on the boundary (exact zeros)."""
    if bool((c == 0).all()):
        return True
    if isinstance(basis, BSplineBasis):
        touch = _boundary_touching_bspline(basis, domain).to(c.device)
        return bool((c[touch] == 0).all())
    return False


def _segment_distance(p0: np.ndarray, p1: np.ndarray, q0: np.ndarray, q1: np.ndarray) -> np.ndarray:
    """Euclidean distance between segments ``[p0, p1]`` and ``[q0, q1]``, each ``(M, 2)`` -> ``(M,)``."""
    def cross(a, b):
        return a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]

    def pt_seg(p, a, b):
        ab = b - a
        L2 = (ab * ab).sum(1)
        t = np.clip(((p - a) * ab).sum(1) / np.where(L2 > 0, L2, 1.0), 0.0, 1.0)
        return np.linalg.norm(p - (a + t[:, None] * ab), axis=1)

    d1, d2 = cross(p1 - p0, q0 - p0), cross(p1 - p0, q1 - p0)
    d3, d4 = cross(q1 - q0, p0 - q0), cross(q1 - q0, p1 - q0)
    crossing = (d1 * d2 < 0) & (d3 * d4 < 0)
    d = np.minimum(np.minimum(pt_seg(p0, q0, q1), pt_seg(p1, q0, q1)),
                   np.minimum(pt_seg(q0, p0, p1), pt_seg(q1, p0, p1)))
    return np.where(crossing, 0.0, d)


def _boundary_curve_rectangle(basis: Basis, c: torch.Tensor, a: torch.Tensor, domain: Domain,
                              omega_J: Modulus, sigma_lower: float) -> Tuple[Optional[bool], str]:
    """Certify that ``f`` restricted to the rectangle's boundary is injective (a simple closed curve).

    Samples ``x_k`` on the boundary (corners included) with spacing ``<= eta``; ``omega_J`` is a
    modulus of ``J`` in the Frobenius norm. Then
    (A) for each sample, ``omega_J(eta) < sigma(J(x_k))`` makes ``f`` injective on the convex set
        ``B(x_k, eta) & Omega`` (``|f(x) - f(y) - J(x_k)(x - y)| <= omega_J(eta) |x - y|``), which
        contains the two boundary pieces at ``x_k``: adjacent pieces never meet except at ``x_k``;
    (B) each piece ``gamma([s_k, s_k+1])`` lies within ``rho = eta omega_J(eta) / 2`` of its chord
        (``|e'| <= omega_J(eta)`` for ``e = gamma - chord``), so non-adjacent pieces are disjoint
        when their chords are more than ``2 rho`` apart (checked exactly on KD-tree candidates).
    """
    from scipy.spatial import cKDTree

    xm, ym = domain.extent
    corners = np.array([[0.0, 0.0], [xm, 0.0], [xm, ym], [0.0, ym]])
    if omega_J.is_zero:
        eta = max(xm, ym) / 16.0
    else:
        eta = omega_J.inverse(0.5 * sigma_lower)
        if not eta > 0:
            return None, "boundary curve certificate: no admissible sample spacing"
    eta = min(eta, max(xm, ym) / 16.0)
    lens = [xm, ym, xm, ym]
    counts = [max(1, int(math.ceil(L / eta))) for L in lens]
    N = sum(counts)
    if N > MAX_BOUNDARY_SAMPLES:
        return None, (f"boundary curve certificate needs {N} boundary samples (> {MAX_BOUNDARY_SAMPLES}); "
                      "boundary injectivity not proven")
    pts = []
    for e in range(4):
        t = np.arange(counts[e]) / counts[e]
        p0, p1 = corners[e], corners[(e + 1) % 4]
        pts.append(p0[None] + t[:, None] * (p1 - p0)[None])
    P = torch.from_numpy(np.concatenate(pts, 0)).to(device=c.device, dtype=torch.float64)
    eta_p = max(L / k for L, k in zip(lens, counts))
    with torch.no_grad():
        val, J = evaluate(basis, c.unsqueeze(0), a.unsqueeze(0), P, jacobian=True)
    sig, _ = singular_values(J[0])
    det = J[0, :, 0, 0] * J[0, :, 1, 1] - J[0, :, 0, 1] * J[0, :, 1, 0]
    wJ = omega_J(eta_p)
    if not math.isfinite(wJ):
        return None, "boundary curve certificate: sample spacing beyond the modulus' validity range"
    if not (bool((det > 0).all()) and wJ < float(sig.min())):
        return None, (f"boundary curve certificate failed the local test (omega_J(eta) = {wJ:.3g} vs "
                      f"min sigma {float(sig.min()):.3g})")
    rho = 0.5 * eta_p * wJ
    g = val[0].cpu().numpy()
    g1 = np.roll(g, -1, axis=0)
    mids, clen = 0.5 * (g + g1), np.linalg.norm(g1 - g, axis=1)
    eps = 1e-12 * (1.0 + float(np.abs(g).max()))  # float64 rounding of the sampled curve
    r = float(clen.max()) + 2.0 * rho + 2.0 * eps
    pairs = cKDTree(mids).query_pairs(r, output_type="ndarray")
    if pairs.size:
        i, j = pairs[:, 0], pairs[:, 1]
        gap = np.abs(i - j)
        gap = np.minimum(gap, N - gap)
        sel = gap >= 2
        i, j = i[sel], j[sel]
        if i.size:
            d = _segment_distance(g[i], g1[i], g[j], g1[j])
            if not bool((d > 2.0 * rho + eps).all()):
                k = int(np.argmin(d))
                return None, (f"boundary curve certificate failed: boundary pieces {int(i[k])} and {int(j[k])} "
                              f"come within {float(d[k]):.3g} (tube 2 rho = {2 * rho:.3g})")
    return True, (f"the boundary image is a simple closed curve ({N} samples, tube {rho:.2g}); with local "
                  "injectivity on the rectangle this gives global injectivity (degree argument)")


def _global_injectivity(basis: Basis, domain: Domain, c: torch.Tensor, a: torch.Tensor, stats: Dict[str, float],
                        locally: bool, sigma_lower: float, omega_J: Optional[Modulus]
                        ) -> Tuple[Optional[bool], Optional[bool], str]:
    """``(boundary_injective, globally_injective, reason)`` for one map.

    Degree argument: if ``f`` is locally injective with ``det J > 0`` on ``Omega`` and its boundary
    values are those of an injective map ``g`` (affine with ``det A > 0``, or any ``f`` whose
    boundary image is a Jordan curve on a rectangle), then ``deg(f, y) = deg(g, y) in {0, 1}``
    counts the preimages of every ``y`` off ``f(boundary)``; interior points cannot reach
    ``f(boundary)`` because ``f`` is open there. So ``f`` is injective on ``Omega`` (no simple
    connectivity is needed when ``f`` is affine on the boundary of a masked domain).
    """
    rect = domain.mask is None
    if not locally:
        if rect and stats["s2min"] < 0 and stats["nonpos"] < stats["npoints"]:
            return None, False, ("det J takes both signs on the connected domain: f folds and is not "
                                 "injective")
        return None, None, "local injectivity not proven, so global injectivity is not either"
    A = a[:, :2]
    detA = float(A[0, 0] * A[1, 1] - A[0, 1] * A[1, 0])
    if _affine_on_boundary(basis, domain, c):
        if detA > 0:
            return True, True, ("f equals the affine map A x + b (det A > 0) on the boundary and is locally "
                                "injective: globally injective (degree argument)")
        return None, None, "f is affine on the boundary but det A <= 0"
    if not rect:
        return None, None, ("boundary injectivity not proven: on a masked domain it is proven only when f is "
                            "affine on the boundary")
    if omega_J is None:
        return None, None, "boundary injectivity not proven: no modulus for the Jacobian"
    b_ok, why = _boundary_curve_rectangle(basis, c, a, domain, omega_J, sigma_lower)
    return b_ok, (True if b_ok else None), why


# ---------------------------------------------------------------------------- certify
def _planning_h(mod: Modulus, K: float, kind: str, delta: Optional[float]) -> float:
    """Fill distance of strategy 2 for ``K_max = 2 K``: iso ``omega^-1(1/(2K))`` (eq. 14),
    conf ``omega^-1(delta / 3)`` with ``delta`` given or ``1/K`` (eq. 15)."""
    if kind == "iso":
        r = strategy2(K, 2.0 * K, mod, "iso")
    else:
        r = strategy2(K, 2.0 * K, mod, "conf", delta if delta is not None else 1.0 / K)
    return r.value if r.value is not None else 0.0


def _step_for_h(domain: Domain, h: float) -> float:
    """Grid spacing whose fill distance is at most ``h`` (rectangle: ``h = |(dx, dy)|/2``)."""
    return h * math.sqrt(2.0)


def certify(pmap: PlanarMap, domain: Optional[Domain] = None, K: float = 3.0, kind: str = "iso",
            delta: Optional[float] = None, h: Optional[float] = None, method: str = "local",
            max_points: Optional[int] = None, device: Optional[Union[str, torch.device]] = None,
            boundary: bool = True) -> Union[Certificate, List[Certificate]]:
    """Prove a distortion bound and injectivity of a map on its whole domain.

    The Jacobian is evaluated densely on a collocation grid ``Z`` of the domain (tiles of rows
    through ``basis.iter_grid_planes`` plus the affine part ``A``; memory stays bounded, no array
    of all Jacobians is held; runs on the map's device or ``device``). From the MEASURED values:

    * ``method="paper"``: Lemma 1 with eq. (9), ``w = omega(h)``:
      iso ``k_max = max(Sigma_max + w, 1/(sigma_min - w))`` (:func:`iso_bound`), with
      ``Sigma_max = max_Z Sigma``, ``sigma_min = min_Z sigma``;
      conf ``k_max = K_Z (delta + w)/(delta - w)`` (eq. 13, :func:`conf_bound`) with
      ``K_Z = max_Z Sigma/sigma`` and ``delta = min_Z sigma`` -- or the given ``delta`` if it is
      smaller (a given delta can only loosen the bound, never assume more than was measured).
    * ``method="local"`` (B-spline bases): the same Lemma per collocation point with its own
      ``w_z = L_z h`` (:class:`_LocalField`, :func:`bspline_cell_lipschitz`):
      iso ``k_max = max(max_z (Sigma_z + w_z), 1/min_z (sigma_z - w_z))``,
      conf ``k_max = max_z (Sigma_z + w_z)/(sigma_z - w_z)`` (<= eq. 13 at every point; a
      given ``delta`` does not enter: each point uses its own measured ``sigma_z``).
      ``w_z <= h * (local modulus)`` and the local constant never exceeds eq. (9)'s, so the local
      ``k_max`` is never worse than the paper's on the same grid (``k_max_paper`` reports both).
      For other bases it falls back to the paper bound and says so in ``method``.

    ``k_max`` is ``None`` (with ``reason``) unless ``sigma`` is proven positive everywhere and
    ``det J > 0`` on every collocation point (a map with a fold is never certified).

    Grid: ``h`` given -> spacing ``sqrt(2) h`` (fill distance ``<= h``; ``ValueError`` if the grid
    exceeds ``max_points``). ``h=None`` -> the strategy-2 fill distance for ``K_max = 2 K``
    (eq. 14/15 with the method's global modulus), clamped to ``[65 points per side, max_points]``;
    if that does not certify, one more pass at ``omega^-1(sigma_min / 2)`` from the measured
    ``sigma_min`` (capped by ``max_points``).

    Args:
        pmap: the map; ``B > 1`` maps are certified together (one grid, the finest any needs).
        domain: the domain to certify (default the basis' domain; must share its ``(H, W)``
            model frame, e.g. a mask of it).
        K: distortion bound the points are expected to satisfy (``>= 1``): plans the grid and
            sets ``points_within_K``.
        kind: ``"iso"`` or ``"conf"``; delta: optional ``sigma`` bound of eq. (12) (> 0).
        h: fill distance (> 0, model units) or ``None`` for automatic.
        method: ``"local"`` or ``"paper"``.
        max_points: cap on evaluated grid points (default 36e6 = 6000^2).
        device: evaluation device (default: the map's).
        boundary: run the boundary-injectivity proof (global injectivity); ``False`` skips it.
    Returns:
        a :class:`Certificate` for ``B == 1``, else a list of ``B`` certificates
        (``batch_index`` says which).
    """
    t0 = time.perf_counter()
    if not isinstance(pmap, PlanarMap):
        raise ValueError(f"pmap: expected a torchppm PlanarMap, got {type(pmap).__name__}")
    basis = pmap.basis
    dom = basis.domain if domain is None else domain
    if not isinstance(dom, Domain):
        raise ValueError(f"domain: expected a torchppm Domain, got {type(dom).__name__}")
    if dom.shape != basis.domain.shape:
        raise ValueError(f"domain: shape {dom.shape} differs from the map's model frame {basis.domain.shape}")
    Kv = _check_Kv(K, "K")
    kind = _check_kind(kind)
    if method not in _METHODS:
        raise ValueError(f"method: expected 'local' or 'paper', got {method!r}")
    dv = None if delta is None else _check_pos(delta, "delta")
    hv = None if h is None else _check_pos(h, "h")
    if max_points is None:
        cap = DEFAULT_MAX_POINTS
    else:
        if isinstance(max_points, bool) or not isinstance(max_points, (int, np.integer)) or int(max_points) < 4:
            raise ValueError(f"max_points: expected an integer >= 4, got {max_points!r}")
        cap = int(max_points)
    if not isinstance(boundary, bool):
        raise ValueError(f"boundary: expected a bool, got {boundary!r}")
    try:
        dev = torch.device(device) if device is not None else pmap.coeffs.device
    except Exception as exc:
        raise ValueError(f"device: not a torch device: {device!r}") from exc

    coeffs = pmap.coeffs.detach().to(device=dev, dtype=torch.float64)
    aff = pmap.affine.detach().to(device=dev, dtype=torch.float64)
    if not (bool(torch.isfinite(coeffs).all()) and bool(torch.isfinite(aff).all())):
        raise ValueError("pmap: coefficients contain NaN or inf")
    B = coeffs.shape[0]
    notes: List[str] = []
    use_local = method == "local" and isinstance(basis, BSplineBasis)
    if use_local:
        method_used = "local"
    elif method == "local":
        method_used = f"paper (fallback: no local bound for basis {basis.name!r})"
    else:
        method_used = "paper"
    paper_mods = paper_modulus(basis, coeffs) if basis.has_modulus else None
    cells_dom = bspline_cell_lipschitz(basis, coeffs) if use_local else None
    local_mods = None
    if cells_dom is not None:  # same as local_modulus(basis, coeffs), computed once
        tot = cells_dom.total.reshape(B, -1).amax(dim=1).cpu()
        local_mods = [Modulus.linear(float(v), math.inf, "local B-spline (Lu + Lv) t") for v in tot]
    plan_mods = local_mods if use_local else paper_mods

    # ------------------------------------------------------------------ grid plan
    capped = False
    if hv is not None:
        step = _step_for_h(dom, hv)
        counts = _rect_counts if dom.mask is None else _mask_counts
        nx, ny = counts(dom, step)
        if nx * ny > cap:
            raise ValueError(f"h: a fill distance of {hv:.4g} needs a {ny} x {nx} grid, more than "
                             f"max_points = {cap}")
    else:
        longest = max(dom.extent)
        coarse = longest / (MIN_POINTS_PER_SIDE - 1)
        if plan_mods is None:
            step = coarse
        else:
            hs = [_planning_h(m, Kv, kind, dv) for m in plan_mods]
            step = min(coarse, _step_for_h(dom, min(hs))) if min(hs) > 0 else coarse
        step, capped = _capped_step(dom, step, cap)

    def run(step_: float) -> Tuple[_Grid, Dict[str, torch.Tensor], Optional[torch.Tensor]]:
        """Scan the grid of spacing ``step_``, a chunk of batch items at a time (bounded memory)."""
        grid_ = _build_grid(dom, step_, dev)
        nx_ = grid_.shape[1]
        width = 8 * basis.grid[1] if isinstance(basis, BSplineBasis) else 64
        bchunk = max(1, _BATCH_ELEMS // max(1, width * nx_))
        raws, lmax = [], []
        for b0 in range(0, B, bchunk):
            bs_ = slice(b0, min(B, b0 + bchunk))
            field_ = None
            if use_local:
                sub = dataclasses.replace(cells_dom, Lu=cells_dom.Lu[bs_], Lv=cells_dom.Lv[bs_])
                field_ = _LocalField(_cells_for_grid(basis, coeffs[bs_], grid_, sub), grid_)
                lmax.append(field_.L_max.cpu())
            raws.append(_scan(basis, coeffs[bs_], aff[bs_], grid_, kind, field_))
        raw_ = {k: torch.cat([r[k] for r in raws]) for k in raws[0]}
        return grid_, raw_, (torch.cat(lmax) if use_local else None)

    grid, raw, lfield = run(step)
    results = [_bounds(b, raw, grid, kind, dv, paper_mods, lfield) for b in range(B)]
    if hv is None and plan_mods is not None and not all(r["k_max"] is not None for r in results):
        h2s = [m.inverse(0.5 * r["sigma_min"]) for m, r in zip(plan_mods, results)
               if r["s2min"] > 0 and r["k_max"] is None]
        if h2s:
            h2 = min(h2s)
            step2, capped2 = _capped_step(dom, _step_for_h(dom, h2), cap) if h2 > 0 else (step, capped)
            if step2 < step * (1.0 - 1e-9):
                notes.append(f"second pass: grid refined from h={grid.h:.3g} using the measured sigma_min")
                step, capped = step2, capped2
                grid, raw, lfield = run(step)
                results = [_bounds(b, raw, grid, kind, dv, paper_mods, lfield) for b in range(B)]
    if capped:
        notes.append(f"grid capped at max_points = {cap}")

    # ------------------------------------------------------------------ certificates
    certs: List[Certificate] = []
    for b in range(B):
        r = results[b]
        bnd, glob, why = None, None, "boundary proof skipped (boundary=False)"
        if boundary:
            omega_J = None
            if use_local:
                Lu = float(cells_dom.Lu[b].max())
                Lv = float(cells_dom.Lv[b].max())
                omega_J = Modulus.linear(math.hypot(Lu, Lv), math.inf, "local |J| modulus")
            elif basis.has_modulus:
                omega_J = _gradient_jacobian_modulus(basis, coeffs[b:b + 1])[0]
            bnd, glob, why = _global_injectivity(basis, dom, coeffs[b], aff[b], r, r["locally"],
                                                 r["sigma_lower"], omega_J)
        certs.append(Certificate(
            kind=kind, K=Kv, delta=dv, method=method_used, k_max=r["k_max"], k_max_paper=r["k_max_paper"],
            max_distortion_on_points=r["D_max"], min_sigma_on_points=r["sigma_min"],
            max_Sigma_on_points=r["Sigma_max"], min_det_on_points=r["det_min"],
            sigma_lower=r["sigma_lower"], Sigma_upper=r["Sigma_upper"], fill_distance=grid.h,
            omega_h=r["omega_h"], omega_h_paper=r["omega_h_paper"],
            points_within_K=bool(r["D_max"] <= Kv), locally_injective=r["locally"],
            boundary_injective=bnd, globally_injective=glob, reason=r["reason"], injectivity_reason=why,
            points_evaluated=grid.npoints, grid_shape=grid.shape, seconds=0.0, batch_index=b,
            batch_size=B, notes=tuple(notes)))
    secs = time.perf_counter() - t0
    certs = [dataclasses.replace(c, seconds=secs) for c in certs]
    log.debug("certify: %d map(s), grid %s, %.3f s", B, grid.shape, secs)
    return certs[0] if B == 1 else certs


def _bounds(b: int, raw: Dict[str, torch.Tensor], grid: _Grid, kind: str, delta: Optional[float],
            paper_mods: Optional[List[Modulus]], lfield: Optional[torch.Tensor]) -> Dict[str, Any]:
    """Turn the scan's reductions for map ``b`` into the bounds (see :func:`certify`).

    ``lfield``: ``(B,)`` largest local Lipschitz constant per map (local method) or ``None``."""
    v = {k: (float(t[b]) if t.dtype.is_floating_point else int(t[b])) for k, t in raw.items()}
    S_max, s_min = 0.5 * v["S2max"], 0.5 * v["s2min"]
    sigma_min = 0.5 * v["sig2min"]
    det_min = 0.25 * v["det4min"]
    oriented = s_min > 0  # det J > 0 at every collocation point
    if kind == "iso":
        D_max = max(S_max, 1.0 / s_min) if oriented else math.inf
    else:
        D_max = v["confmax"] if oriented else math.inf
    margin = ROUND_MARGIN * max(1.0, S_max)
    h = grid.h
    w_paper = paper_mods[b](h) if paper_mods is not None else math.nan
    out: Dict[str, Any] = dict(s2min=v["s2min"], nonpos=v["nonpos"], npoints=grid.npoints, Sigma_max=S_max,
                               sigma_min=sigma_min, det_min=det_min, D_max=D_max, omega_h_paper=w_paper)

    def paper_k(w: float) -> Optional[float]:
        if not oriented or not math.isfinite(w):
            return None
        if kind == "iso":
            return iso_bound(S_max, s_min, w + margin)
        d = s_min if delta is None else min(s_min, delta)
        return conf_bound(max(1.0, D_max), d, w + margin)

    k_paper = paper_k(w_paper) if paper_mods is not None else None
    if lfield is not None:
        w = h * float(lfield[b])
        Sigma_upper = 0.5 * v["up2max"] + margin
        sigma_lower = 0.5 * v["lo2min"] - margin
        if oriented and sigma_lower > 0:
            if kind == "iso":
                k = max(Sigma_upper, 1.0 / sigma_lower)
            else:
                # max_z (S + w + m)/(s - w - m) <= r (1 + m/lo)/(1 - m/lo), lo = min_z (s - w) <= S + w
                lo = 0.5 * v["lo2min"]
                k = v["confloc"] * (1.0 + margin / lo) / (1.0 - margin / lo)
        else:
            k = None
    else:
        w = w_paper
        Sigma_upper = S_max + w + margin if math.isfinite(w) else math.inf
        sigma_lower = sigma_min - w - margin if math.isfinite(w) else -math.inf
        k = k_paper
    reason = None
    if paper_mods is None and lfield is None:
        reason = "no gradient modulus is known for this basis"
        k = None
    elif not oriented:
        reason = (f"det J <= 0 at {v['nonpos']} of {grid.npoints} collocation points "
                  "(fold or orientation reversal)")
        k = None
    elif not math.isfinite(w):
        reason = f"h = {h:.4g} exceeds the modulus' validity range"
        k = None
    elif k is None:
        if lfield is not None:
            reason = (f"min over the points of sigma_z - L_z h is {sigma_lower:.4g} <= 0: sigma > 0 is not "
                      "proven (local bound); use a finer grid (smaller h)")
        elif kind == "iso" or sigma_lower <= 0:
            reason = (f"sigma_min on the points ({sigma_min:.4g}) <= omega(h) ({w + margin:.4g}): "
                      "cannot bound (eq. 11, 1/K <= omega(h)); use a finer grid (smaller h)")
        else:
            d = s_min if delta is None else min(s_min, delta)
            reason = f"delta ({d:.4g}) <= omega(h) ({w + margin:.4g}): cannot bound (eq. 13)"
    locally = bool(oriented and sigma_lower > 0)
    out.update(k_max=k, k_max_paper=k_paper, sigma_lower=sigma_lower, Sigma_upper=Sigma_upper,
               omega_h=w, reason=reason, locally=locally)
    return out


# ---------------------------------------------------------------------------- adaptive certification
def certify_adaptive(pmap: PlanarMap, K_max: float, kind: str = "iso", method: str = "local",
                     delta: Optional[float] = None, points_per_block: int = 9, max_level: int = 6,
                     blocks: Tuple[int, int] = (16, 16), device: Optional[Union[str, torch.device]] = None,
                     boundary: bool = True) -> Union[Certificate, List[Certificate]]:
    """Certify block by block, refining only the blocks whose bound exceeds ``K_max`` (quadtree-like).

    The rectangle is split into blocks (the knot cells for a B-spline basis, else a uniform
    ``blocks = (bx, by)`` partition). Each closed block gets its own uniform grid with
    ``points_per_block`` points along its longer side at level 0, doubled per level; a block whose
    proven bound is ``None`` or above ``K_max`` is re-evaluated one level finer, up to
    ``max_level`` (blocks with ``det J <= 0`` on their points are not refined: no grid can help).
    Every domain point lies in a block and within the block's fill distance of a point of its grid
    (the segment to it stays in the block), so the maximum of the per-block bounds (same bounds as
    :func:`certify`, with the block's own ``h``) bounds the distortion on the whole domain.

    Returns a :class:`Certificate` (a list for ``B > 1``) whose ``k_max`` is the proven maximum of
    the block bounds (it may exceed ``K_max`` when ``max_level`` is reached; ``notes`` says so),
    ``fill_distance`` the largest block fill distance, ``points_evaluated`` the total over blocks,
    and ``grid_shape`` the block layout ``(rows, columns)``. Rectangular domains only.
    """
    t0 = time.perf_counter()
    if not isinstance(pmap, PlanarMap):
        raise ValueError(f"pmap: expected a torchppm PlanarMap, got {type(pmap).__name__}")
    Km = _check_Kv(K_max, "K_max")
    kind = _check_kind(kind)
    if method not in _METHODS:
        raise ValueError(f"method: expected 'local' or 'paper', got {method!r}")
    dv = None if delta is None else _check_pos(delta, "delta")
    for name, v, lo in (("points_per_block", points_per_block, 2), ("max_level", max_level, 0)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or int(v) < lo:
            raise ValueError(f"{name}: expected an integer >= {lo}, got {v!r}")
    try:
        bx, by = (int(blocks[0]), int(blocks[1]))
    except Exception as exc:
        raise ValueError(f"blocks: expected (bx, by) integers, got {blocks!r}") from exc
    if bx < 1 or by < 1:
        raise ValueError(f"blocks: expected (bx, by) >= 1, got {blocks!r}")
    basis = pmap.basis
    dom = basis.domain
    if dom.mask is not None:
        raise ValueError("pmap: adaptive certification supports rectangular domains only; use certify")
    if not basis.has_modulus:
        raise ValueError(f"pmap: no gradient modulus is known for basis {basis.name!r}")
    if pmap.batch_size > 1:
        out = []
        for b in range(pmap.batch_size):
            one = PlanarMap(basis, pmap.coeffs.detach()[b:b + 1], pmap.affine.detach()[b:b + 1],
                            dtype=torch.float64, device=pmap.coeffs.device)
            c = certify_adaptive(one, Km, kind, method, dv, points_per_block, max_level, blocks, device, boundary)
            out.append(dataclasses.replace(c, batch_index=b, batch_size=pmap.batch_size))
        return out
    try:
        dev = torch.device(device) if device is not None else pmap.coeffs.device
    except Exception as exc:
        raise ValueError(f"device: not a torch device: {device!r}") from exc
    coeffs = pmap.coeffs.detach().to(device=dev, dtype=torch.float64)
    aff = pmap.affine.detach().to(device=dev, dtype=torch.float64)
    use_local = method == "local" and isinstance(basis, BSplineBasis)
    method_used = ("local" if use_local else ("paper" if method == "paper" else
                   f"paper (fallback: no local bound for basis {basis.name!r})")) + " (adaptive)"
    xm, ym = dom.extent
    cells = bspline_cell_lipschitz(basis, coeffs) if use_local else None
    if isinstance(basis, BSplineBasis):
        Ky, Kx = basis.grid[1] - 3, basis.grid[0] - 3
        xe = [xm * p / Kx for p in range(Kx + 1)]
        ye = [ym * q / Ky for q in range(Ky + 1)]
    else:
        xe = [xm * p / bx for p in range(bx + 1)]
        ye = [ym * q / by for q in range(by + 1)]
    pmod = paper_modulus(basis, coeffs)
    pending = [(i, j) for i in range(len(ye) - 1) for j in range(len(xe) - 1)]
    final: Dict[Tuple[int, int], Tuple[Dict[str, Any], _Grid, int]] = {}
    for level in range(int(max_level) + 1):
        nxt = []
        for (i, j) in pending:
            x0, x1, y0, y1 = xe[j], xe[j + 1], ye[i], ye[i + 1]
            step = max(x1 - x0, y1 - y0) / ((int(points_per_block) - 1) * 2 ** level)
            nx = max(2, int(math.ceil((x1 - x0) / step - 1e-9)) + 1)
            ny = max(2, int(math.ceil((y1 - y0) / step - 1e-9)) + 1)
            xs = torch.linspace(x0, x1, nx, dtype=torch.float64, device=dev)
            ys = torch.linspace(y0, y1, ny, dtype=torch.float64, device=dev)
            dxb, dyb = (x1 - x0) / (nx - 1), (y1 - y0) / (ny - 1)
            grid = _Grid(xs, ys, 0.5 * math.hypot(dxb, dyb), (dxb, dyb), None, nx * ny)
            field = _LocalField(cells, grid) if use_local else None
            raw = _scan(basis, coeffs, aff, grid, kind, field)
            L_blk = None
            if field is not None:
                L_blk = (field._w2.reshape(1, -1).amax(dim=1) / (2.0 * grid.h)).cpu()
            r = _bounds(0, raw, grid, kind, dv, pmod, L_blk)
            final[(i, j)] = (r, grid, level)
            if (r["k_max"] is None or r["k_max"] > Km) and r["s2min"] > 0 and level < int(max_level):
                nxt.append((i, j))
        pending = nxt
        if not pending:
            break
    rs = [v[0] for v in final.values()]
    grids = [v[1] for v in final.values()]
    levels: Dict[int, int] = {}
    for v in final.values():
        levels[v[2]] = levels.get(v[2], 0) + 1
    npts = sum(g.npoints for g in grids)
    stats = {"s2min": min(r["s2min"] for r in rs), "nonpos": sum(r["nonpos"] for r in rs), "npoints": npts}
    locally = all(r["locally"] for r in rs)
    ks = [r["k_max"] for r in rs]
    k = max(ks) if all(v is not None for v in ks) else None
    kps = [r["k_max_paper"] for r in rs]
    kp = max(kps) if all(v is not None for v in kps) else None
    failing = [r for r in rs if r["k_max"] is None]
    reason = None
    if k is None:
        worst = failing[0]["reason"]
        reason = f"{len(failing)} of {len(rs)} blocks not certified at level {max_level} (e.g. {worst})"
    notes = [f"adaptive: blocks per level {dict(sorted(levels.items()))}, target K_max = {Km:.6g}"]
    if k is not None and k > Km:
        notes.append(f"target K_max not reached within max_level = {max_level}")
    sigma_lower = min(r["sigma_lower"] for r in rs)
    bnd, glob, why = None, None, "boundary proof skipped (boundary=False)"
    if boundary:
        if use_local:
            omega_J = Modulus.linear(math.hypot(float(cells.Lu.max()), float(cells.Lv.max())), math.inf,
                                     "local |J| modulus")
        else:
            omega_J = _gradient_jacobian_modulus(basis, coeffs)[0]
        bnd, glob, why = _global_injectivity(basis, dom, coeffs[0], aff[0], stats, locally, sigma_lower, omega_J)
    D_max = max(r["D_max"] for r in rs)
    hmax = max(g.h for g in grids)
    return Certificate(
        kind=kind, K=Km, delta=dv, method=method_used, k_max=k, k_max_paper=kp, max_distortion_on_points=D_max,
        min_sigma_on_points=min(r["sigma_min"] for r in rs), max_Sigma_on_points=max(r["Sigma_max"] for r in rs),
        min_det_on_points=min(r["det_min"] for r in rs), sigma_lower=sigma_lower,
        Sigma_upper=max(r["Sigma_upper"] for r in rs), fill_distance=hmax,
        omega_h=max(r["omega_h"] for r in rs), omega_h_paper=pmod[0](hmax), points_within_K=bool(D_max <= Km),
        locally_injective=locally, boundary_injective=bnd, globally_injective=glob, reason=reason,
        injectivity_reason=why, points_evaluated=npts, grid_shape=(len(ye) - 1, len(xe) - 1),
        seconds=time.perf_counter() - t0, batch_index=0, batch_size=1, notes=tuple(notes))
