"""Proof that a map is injective on the boundary of a rectangular domain.

With local injectivity everywhere (the certificate) and a simply connected domain, an
injective boundary makes the map globally injective (paper Sec. 3, DESIGN item 7).

For the rectangle ``[0, X] x [0, Y]`` write ``f(x) = x + d(x)`` and let
``eta >= sup_{boundary} ||J_f - I||_2`` and ``rho >= sup_{boundary} |d|``. Then ``f`` is
injective on the boundary if ``eta < 1/sqrt(2)`` and ``rho < min(X, Y) / 2``:

* same edge:      ``|f(p) - f(q)| >= (1 - eta) |p - q|``;
* adjacent edges (corner ``c``, ``p = c + a e1``, ``q = c + b e2``):
  ``|f(p) - f(q)| >= |p - q| - eta (a + b) >= (1/sqrt(2) - eta)(a + b)``;
* opposite edges: ``|f(p) - f(q)| >= min(X, Y) - 2 rho``.

``eta`` and ``rho`` are bounded from samples on the edges plus the gradient modulus of the
basis (eq. 8): between samples ``||J(x) - J(p)||_2 <= sqrt(S_u^2 + S_v^2) omega_gradF(t)`` with
``S_l = sum_i |c_i^l|`` and ``t`` half the sample spacing.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Optional

import torch

from .distortion import singular_values
from .mapping import PlanarMap

__all__ = ["BoundaryProof", "boundary_injectivity"]


@dataclass(frozen=True)
class BoundaryProof:
    """Outcome of :func:`boundary_injectivity`.

    Attributes:
        proved: the boundary curve is proved simple (``None`` when no proof was attempted).
        eta: bound on ``||J - I||_2`` along the boundary.
        rho: bound on ``|f(x) - x|`` along the boundary (model units).
        samples: samples per unit length used.
        reason: why it is not proved, if it is not.
    """

    proved: Optional[bool]
    eta: Optional[float]
    rho: Optional[float]
    samples: int
    reason: Optional[str] = None

    def as_dict(self) -> dict:
        return asdict(self)


def boundary_injectivity(pmap: PlanarMap, batch: int = 0, target: float = 0.05,
                         max_samples: int = 200_000) -> BoundaryProof:
    """Try to prove ``f`` injective on the boundary of the (rectangular) domain.

    Args:
        pmap: the map; item ``batch`` of its batch is checked.
        target: the modulus term allowed in ``eta`` (sets the sample spacing).
        max_samples: cap on samples per edge.
    """
    dom = pmap.domain
    if dom.mask is not None:
        return BoundaryProof(None, None, None, 0, "boundary proof is implemented for rectangular domains only")
    basis = pmap.basis
    if not getattr(basis, "has_modulus", False):
        return BoundaryProof(None, None, None, 0, f"no gradient modulus is known for the {basis.name} basis")
    c = pmap.coeffs[batch].detach().to(torch.float64)
    S = float(torch.linalg.vector_norm(c.abs().sum(0)))  # sqrt(S_u^2 + S_v^2)
    X, Y = dom.extent
    # spacing: S * omega(t) <= target, omega monotone; bisection on t in (0, modulus_range]
    lo, hi = 0.0, min(max(X, Y), getattr(basis, "modulus_range", math.inf))
    if S > 0:
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            if S * float(basis.grad_modulus(mid)) <= target:
                lo = mid
            else:
                hi = mid
        t = lo
    else:
        t = hi
    if t <= 0:
        return BoundaryProof(False, None, None, 0, "modulus too large to bound the boundary")
    step = 2.0 * t
    parts = []
    for length, make in ((X, lambda s: torch.stack([s, torch.zeros_like(s)], -1)),
                         (X, lambda s: torch.stack([s, torch.full_like(s, Y)], -1)),
                         (Y, lambda s: torch.stack([torch.zeros_like(s), s], -1)),
                         (Y, lambda s: torch.stack([torch.full_like(s, X), s], -1))):
        n = int(min(max_samples, math.ceil(length / step) + 1))
        parts.append(make(torch.linspace(0.0, length, n, dtype=torch.float64)))
    n_edge = max(p.shape[0] for p in parts)
    spacing = max(X, Y) / (n_edge - 1)
    tt = 0.5 * spacing
    P = torch.cat(parts).to(pmap.coeffs.device)
    with torch.no_grad():
        v, J = pmap.evaluate(P)
    v, J = v[batch], J[batch]
    eye = torch.eye(2, dtype=J.dtype, device=J.device)
    _, smax = singular_values(J - eye)
    mod = S * float(basis.grad_modulus(tt))
    eta = float(smax.max()) + mod
    rho = float(torch.linalg.vector_norm(v - P, dim=-1).max()) + eta * tt
    ok = eta < 1.0 / math.sqrt(2.0) and rho < 0.5 * min(X, Y)
    reason = None
    if not ok:
        reason = (f"boundary not proved simple: need ||J - I|| < 0.7071 (have {eta:.4g}) and "
                  f"|f(x) - x| < {0.5 * min(X, Y):.4g} (have {rho:.4g}) on the boundary")
    return BoundaryProof(ok, eta, rho, n_edge, reason)
