"""Thin-plate splines (paper Table 1 and Appendix A).

``f_i(x) = 1/2 r^2 ln r^2`` with ``r = |x - x_i|`` (``0`` at ``r = 0``); gradient
``grad f_i = (x - x_i)(1 + ln r^2)``; Hessian ``H f_i = (1 + ln r^2) I + 2 (x - x_i)(x - x_i)^T / r^2``.

The Hessian is unbounded at a centre (``~ ln r^2 -> -inf``). Exactly at ``r = 0`` (or where
``r^2`` underflows) :meth:`TPSBasis.hessians` returns the finite value ``(1 + ln rho^2) I`` with
``rho`` half a pixel (``1 / (2 s_px)`` model units): the mean of ``H f_i`` over the disc of radius
``rho`` around the centre. Anywhere else the exact Hessian is returned.

The gradient modulus ``omega_gradF(t) = t (5.8 + 5 |ln t|)`` holds only for
``t <= 1 / (1.25 e) ~ 0.2943`` model units (Appendix A); :meth:`TPSBasis.grad_modulus` raises
``ValueError`` beyond it. The model frame (1 unit = ``max(H, W) - 1`` pixels) makes this a
statement about a fixed fraction of the image, whatever its resolution.
"""
from __future__ import annotations

import math
from typing import Any, Dict, Iterator, Optional, Tuple

import torch

from ..domain import Domain
from .base import Basis
from .gaussian import radial_combine, check_modulus_t, resolve_centers

__all__ = ["TPSBasis", "TPS_MODULUS_RANGE"]

#: largest ``t`` for which the TPS gradient modulus of Appendix A is proved: ``1 / (1.25 e)``
TPS_MODULUS_RANGE = 1.0 / (1.25 * math.e)

#: elements of the per-sub-tile temporaries ``(n, rows, nx)`` of the grid path (cache-sized)
_SUBTILE_ELEMS = 1 << 15


def _tps_planes(basis: "TPSBasis", dx: torch.Tensor, dy: torch.Tensor, order: int):
    r2 = dx * dx + dy * dy
    L = torch.log(r2.clamp_min(torch.finfo(r2.dtype).tiny))  # ln r^2
    f = 0.5 * r2 * L  # Table 1
    if order < 1:
        return (f,)
    g = 1.0 + L
    return f, dx * g, dy * g  # Appendix A: (x - x_i)(1 + ln r^2)


class TPSBasis(Basis):
    """Thin-plate spline radial functions ``f_i(x) = 1/2 |x - x_i|^2 ln |x - x_i|^2``.

    Args:
        domain: the image domain.
        centers: ``(n, 2)`` centres in (x, y) model units.
        grid: ``(gx, gy)`` (or an int), ``>= 2`` per axis: centres on the lattice
            ``linspace(0, x_max, gx) x linspace(0, y_max, gy)``, index ``k = j * gx + i``.
            Give at most one of ``centers`` / ``grid``; with neither, ``grid = (5, 5)`` (25 centres,
            the paper's Fig. 8 setting).

    >>> t = TPSBasis(Domain.from_shape(11, 11))
    >>> t.n, round(t.modulus_range, 4)  # 5 x 5 centres; Table 1 holds for t <= 1/(1.25 e)
    (25, 0.2943)
    """

    name = "tps"
    modulus_range = TPS_MODULUS_RANGE

    def __init__(self, domain: Domain, centers: Any = None, grid: Any = None) -> None:
        super().__init__(domain)
        c, g, _ = resolve_centers(domain, centers, grid, (5, 5))
        self.centers = c
        self.grid = g

    @property
    def n(self) -> int:
        return int(self.centers.shape[0])

    @property
    def hessian_radius(self) -> float:
        """``rho`` (model units) of the disc-mean Hessian returned exactly at a centre: half a pixel."""
        return 0.5 / self.domain.scale

    # ------------------------------------------------------------------ serialisation
    def describe(self) -> Dict[str, Any]:
        return {"type": self.name, "grid": None if self.grid is None else list(self.grid)}

    def state(self) -> torch.Tensor:
        """The centres ``(n, 2)`` float64 (model units)."""
        return self.centers.clone()

    @classmethod
    def _from_description(cls, desc: Dict[str, Any], domain: Domain, state: Optional[Any] = None) -> "TPSBasis":
        if state is not None:
            return cls(domain, centers=state)
        if desc.get("grid") is None:
            raise ValueError("desc: a TPS basis with free centres needs its state (the centres)")
        return cls(domain, grid=desc["grid"])

    # ------------------------------------------------------------------ evaluation
    def _eval(self, points: torch.Tensor, order: int):
        """``points: (N, 2)`` -> values ``(N, n)``, gradients ``(N, n, 2)``, Hessians ``(N, n, 2, 2)``."""
        c = self.centers.to(dtype=points.dtype, device=points.device)
        tiny = torch.finfo(points.dtype).tiny
        d = points.unsqueeze(1) - c.unsqueeze(0)  # (N, n, 2): x - x_i
        r2 = (d * d).sum(-1)
        L = torch.log(r2.clamp_min(tiny))  # ln r^2, finite; r2 * L and d * L vanish at r = 0
        v = 0.5 * r2 * L  # Table 1
        g = h = None
        if order >= 1:
            g = d * (1.0 + L).unsqueeze(-1)  # Appendix A: (x - x_i)(1 + ln r^2)
        if order >= 2:
            eye = torch.eye(2, dtype=points.dtype, device=points.device)
            ok = r2 > tiny
            outer = 2.0 * d.unsqueeze(-1) * d.unsqueeze(-2) / torch.where(ok, r2, torch.ones_like(r2))[..., None, None]
            h = (1.0 + L)[..., None, None] * eye + outer
            at_centre = (1.0 + math.log(self.hessian_radius ** 2)) * eye  # disc mean of H f_i
            h = torch.where(ok[..., None, None], h, at_centre.expand_as(h))
        return v, g, h

    # ------------------------------------------------------------------ fast point path
    def combine(self, coeffs: torch.Tensor, points: torch.Tensor, order: int = 1
                ) -> Tuple[torch.Tensor, Optional[torch.Tensor]]:
        """``sum_i c_i f_i`` at ``points: (N, 2)``: values ``(B, N, 2)``, Jacobians ``(B, N, 2, 2)``
        (``None`` for order 0); differentiable in ``coeffs``. ``ln r^2`` once per (point, centre),
        then three ``(N, n) @ (n, 2B)`` products."""
        return radial_combine(self, coeffs, points, order, _tps_planes)

    # ------------------------------------------------------------------ fast grid path
    def grid_planes(self, coeffs: torch.Tensor, xs: torch.Tensor, ys: torch.Tensor, order: int = 1,
                    values: bool = True) -> Tuple[Optional[torch.Tensor], Optional[torch.Tensor]]:
        """Value planes ``(B, 2, ny, nx)`` (``None`` unless ``values``) and Jacobian planes
        ``(B, 2, 2, ny, nx)`` (``None`` for order 0) on the grid ``xs (nx,) x ys (ny,)``."""
        for _, v, J in self.iter_grid_planes(coeffs, xs, ys, ys.shape[0], order, values):
            return v, J
        return None, None  # pragma: no cover - ys is never empty

    def iter_grid_planes(self, coeffs: torch.Tensor, xs: torch.Tensor, ys: torch.Tensor, rows: int,
                         order: int = 1, values: bool = False) -> Iterator[Tuple[slice, Any, Any]]:
        """Tiles of ``rows`` grid rows; yields ``(row_slice, values (B, 2, r, nx) | None,
        jacobian (B, 2, 2, r, nx) | None)``.

        ``(x - x_i)`` and its square are built once per call (``(n, nx)``), ``(y - y_i)`` once per
        tile. Per cache-sized sub-tile, ``ln r^2`` is computed once for every (centre, point) and
        the planes ``sum_i c_il (x - x_i)_j (1 + ln r^2)`` (and ``sum_i c_il r^2 ln r^2 / 2``) are
        accumulated by one matrix product with inner dimension ``n``.
        """
        dt, dev = coeffs.dtype, coeffs.device
        xs = xs.to(dtype=dt, device=dev)
        ys = ys.to(dtype=dt, device=dev)
        c = self.centers.to(dtype=dt, device=dev)
        tiny = torch.finfo(dt).tiny
        n, nx, ny, B = self.n, xs.shape[0], ys.shape[0], coeffs.shape[0]
        DX = (xs.unsqueeze(0) - c[:, :1]).unsqueeze(1)  # (n, 1, nx)
        DX2 = DX * DX
        Ct = coeffs.transpose(1, 2).reshape(B * 2, n)  # (2B, n): row b*2 + l holds c_{., l}
        step = max(1, int(rows))
        sub = max(1, _SUBTILE_ELEMS // max(1, n * nx))
        for s in range(0, ny, step):
            e = min(ny, s + step)
            r = e - s
            v = coeffs.new_empty(B * 2, r, nx) if values else None
            J = coeffs.new_empty(B * 2, 2, r, nx) if order >= 1 else None
            for a in range(s, e, sub):
                b = min(e, a + sub)
                DY = (ys[a:b].unsqueeze(0) - c[:, 1:]).unsqueeze(2)  # (n, q, 1)
                r2 = DY * DY + DX2  # (n, q, nx)
                # ln r^2, once per centre and point (in place when r^2 is not needed for values)
                L = torch.log(r2.clamp_min(tiny)) if values else r2.clamp_min_(tiny).log_()
                q = b - a
                if values:
                    f = r2.mul_(L).mul_(0.5)  # Table 1: 1/2 r^2 ln r^2 (r2 is not needed afterwards)
                    v[:, a - s:b - s] = torch.matmul(Ct, f.reshape(n, q * nx)).reshape(B * 2, q, nx)
                if order >= 1:
                    g = L.add_(1.0)  # 1 + ln r^2
                    gx = (g * DX).reshape(n, q * nx)
                    gy = g.mul_(DY).reshape(n, q * nx)
                    J[:, 0, a - s:b - s] = torch.matmul(Ct, gx).reshape(B * 2, q, nx)
                    J[:, 1, a - s:b - s] = torch.matmul(Ct, gy).reshape(B * 2, q, nx)
            yield (slice(s, e),
                   v.reshape(B, 2, r, nx) if values else None,
                   J.reshape(B, 2, 2, r, nx) if order >= 1 else None)

    # ------------------------------------------------------------------ modulus
    def grad_modulus(self, t: Any) -> torch.Tensor:
        """Appendix A: ``omega_gradF(t) = t (5.8 + 5 |ln t|)`` (``0`` at ``t = 0``).

        Raises:
            ValueError: if any ``t`` exceeds :attr:`modulus_range` ``= 1 / (1.25 e)`` (the
                modulus is not proved there), or is negative / NaN.
        """
        tt = check_modulus_t(t)
        if bool((tt > self.modulus_range * (1.0 + 1e-12)).any()):
            raise ValueError(f"t: the TPS gradient modulus holds only for t <= 1/(1.25 e) = "
                             f"{self.modulus_range:.6f} model units, got max t = {float(tt.max()):.6g}")
        safe = torch.where(tt > 0, tt, torch.ones_like(tt))
        return torch.where(tt > 0, tt * (5.8 + 5.0 * torch.log(safe).abs()), torch.zeros_like(tt))

    def __repr__(self) -> str:
        return f"TPSBasis(n={self.n}, domain={self.domain.shape})"
