"""Certified random warps for training pipelines: :class:`RandomCertifiedWarp`.

A kornia-style augmentation drawing one random cubic B-spline displacement per sample that is
*guaranteed* locally and globally injective with distortion ``<= K`` everywhere on the image
rectangle (not only at the pixels), from a closed-form bound on the coefficients: no projection
and no collocation per sample.

Certificate
-----------
In pixels, the sampling map of an ``H x W`` image is ``f(x) = x + u(x)`` on the rectangle
``R = [0, W-1] x [0, H-1]`` with the uniform cubic B-spline displacement of
:class:`~torchppm.bases.BSplineBasis` (knot spacings ``D_x = (W-1)/(g_x-3)``,
``D_y = (H-1)/(g_y-3)`` pixels, coefficients ``c_ij`` in pixels):
``u(x, y) = sum_ij c_ij B(t_x - i) B(t_y - j)``, ``t = (x - x_0) / D``.

1. *Entry bounds.* ``B'(t) = N(t) - N(t - 1)`` with ``N`` the quadratic B-spline, so
   ``du_k/dx = sum_ij (c_ij,k - c_(i-1)j,k) / D_x * N(t_x - i) B(t_y - j)``: a combination of the
   first differences with non-negative weights that sum to one on ``R`` (partition of unity of
   the quadratic and cubic splines on the lattice's interior span). Hence everywhere on ``R``
   ``|G_kl(x)| <= g_kl := max |first difference of c_.,k along axis l| / D_l`` for the
   displacement gradient ``G = J - I`` (:func:`gradient_bound`).
2. *Singular values.* ``||G||_2 <= ||G||_F <= ||g||_F =: r``, and by Weyl's inequality the
   singular values of ``J = I + G`` lie in ``[1 - r, 1 + r]``. For ``r < 1``: ``det J > 0``,
   isometric distortion ``max(Sigma, 1/sigma) <= max(1 + r, 1/(1 - r)) = 1/(1 - r)`` and conformal
   distortion ``Sigma/sigma <= (1 + r)/(1 - r)`` (paper eqs. 23, 24); these are ``<= K`` iff
   ``r <= 1 - 1/K`` (iso) or ``r <= (K - 1)/(K + 1)`` (conf) (:func:`radius_limit`).
3. *Global injectivity.* ``R`` is convex, so for ``x, y`` in ``R``
   ``|u(x) - u(y)| = |int_0^1 G(y + t(x - y)) (x - y) dt| <= r |x - y|`` and
   ``|f(x) - f(y)| >= (1 - r) |x - y| > 0``. (``u`` need not vanish on the boundary.)
4. *Displacement.* The cubic weights are a partition of unity too, so ``|u(x)| <= max_ij |c_ij|``.

Each sample draws Gaussian coefficients and scales them so that ``max |c_ij| <= max_displacement``
and ``r <= radius_limit(K, kind)``: whichever binds first (the effective displacement bound of
every sample is returned in the parameters). Off ``R`` (keypoints outside the image) the map is
extended as ``x + u(pi(x))`` with ``pi`` the projection onto ``R``; ``u o pi`` is ``r``-Lipschitz
on the plane, so the extension is a bi-Lipschitz bijection of the plane and its inverse is the
unique fixed point of the contraction ``x -> p - u(pi(x))`` (:func:`invert_displacement`).

Conventions (as :mod:`torchppm.warp`): pixel ``(x, y)`` with the origin at the centre of the
top-left pixel, ``grid_sample(..., align_corners=True)``; the output is sampled as
``out(x) = image(f(x))`` (backward map), so a keypoint ``p`` of the input lands at ``f^-1(p)``.
"""
from __future__ import annotations

import math
import numbers
import warnings
from typing import Any, Dict, NamedTuple, Optional, Sequence, Tuple, Union

import torch
import torch.nn.functional as F
from torch import nn

from ._checks import (check_bool, check_choice, check_int, check_kind, check_nonneg, check_number,
                      check_points)
from .bases import BSplineBasis
from .domain import Domain
from .images import as_image_batch
from .warp import ALIGN_CORNERS, field_from_tables, field_tables

__all__ = ["RandomCertifiedWarp", "WarpOutput", "radius_limit", "distortion_bound", "gradient_bound",
           "spline_basis", "knot_spacing_px", "displacement_field", "displacement_at",
           "invert_displacement"]

PADDING_MODES = ("zeros", "border", "reflection")
#: relative margin that keeps ``r <= radius_limit`` under float64 rounding of the scaling
_MARGIN = 1e-12


class WarpOutput(NamedTuple):
    """Result of :class:`RandomCertifiedWarp` when masks or keypoints are given (``None`` where absent)."""

    image: Optional[torch.Tensor]
    mask: Optional[torch.Tensor]
    keypoints: Optional[torch.Tensor]
    keypoints_valid: Optional[torch.Tensor]


# --------------------------------------------------------------------------- closed-form bound
def radius_limit(K: float, kind: str = "iso") -> float:
    """Largest ``r = ||g||_F`` whose bound (step 2 of the module docstring) is ``<= K``.

    ``1 - 1/K`` for ``kind="iso"``, ``(K - 1)/(K + 1)`` for ``kind="conf"``.

    >>> radius_limit(2.0, "iso"), radius_limit(3.0, "conf")
    (0.5, 0.5)
    """
    K = check_number(K, "K", lo=1.0, lo_open=True)
    return 1.0 - 1.0 / K if check_kind(kind) == "iso" else (K - 1.0) / (K + 1.0)


def distortion_bound(r: torch.Tensor, kind: str = "iso") -> torch.Tensor:
    """Distortion bound of a gradient bound ``r: (...)``: ``1/(1 - r)`` (iso) or
    ``(1 + r)/(1 - r)`` (conf); ``inf`` where ``r >= 1``.

    >>> distortion_bound(torch.tensor([0.0, 0.5]), "conf")
    tensor([1., 3.])
    """
    kind = check_kind(kind)
    r = torch.as_tensor(r)
    ok = r < 1.0
    den = torch.where(ok, 1.0 - r, torch.ones_like(r))
    b = 1.0 / den if kind == "iso" else (1.0 + r) / den
    return torch.where(ok, b, torch.full_like(b, math.inf))


def gradient_bound(coeffs: torch.Tensor, spacing: Tuple[float, float]) -> torch.Tensor:
    """``r = ||g||_F`` (step 1-2 of the module docstring), computed in float64.

    Args:
        coeffs: ``(B, g_y, g_x, 2)`` displacement coefficients (pixels, (x, y) components).
        spacing: knot spacings ``(D_x, D_y)`` in the same units (:func:`knot_spacing_px`).
    Returns:
        ``(B,)`` float64 upper bound of ``||J - I||_2`` over the whole image rectangle.

    >>> c = torch.zeros(1, 4, 4, 2); c[0, :, 2:, 0] = 1.0  # a step of 1 px along x
    >>> gradient_bound(c, (2.0, 1.0))
    tensor([0.5000], dtype=torch.float64)
    """
    c = coeffs.detach().to(torch.float64)
    gx = (c[:, :, 1:] - c[:, :, :-1]).abs().amax(dim=(1, 2)) / float(spacing[0])  # (B, 2): d u_k / dx
    gy = (c[:, 1:] - c[:, :-1]).abs().amax(dim=(1, 2)) / float(spacing[1])  # (B, 2): d u_k / dy
    return torch.sqrt((gx * gx).sum(-1) + (gy * gy).sum(-1))


# --------------------------------------------------------------------------- the spline in pixels
def spline_basis(shape: Tuple[int, int], grid: Tuple[int, int]) -> BSplineBasis:
    """The :class:`~torchppm.bases.BSplineBasis` of an ``(H, W)`` image with ``grid = (g_x, g_y)``.

    >>> spline_basis((33, 65), (6, 6)).grid
    (6, 6)
    """
    return BSplineBasis(Domain.from_shape(int(shape[0]), int(shape[1])), grid)


def knot_spacing_px(basis: BSplineBasis) -> Tuple[float, float]:
    """Knot spacings ``(D_x, D_y)`` of ``basis`` in pixels: ``((W-1)/(g_x-3), (H-1)/(g_y-3))``.

    >>> knot_spacing_px(spline_basis((33, 65), (6, 6)))
    (21.333333333333332, 10.666666666666666)
    """
    s = basis.domain.scale
    return (basis.spacing[0] * s, basis.spacing[1] * s)


def displacement_field(coeffs: torch.Tensor, basis: BSplineBasis,
                       dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """``u`` at every pixel centre, ``(B, H, W, 2)`` pixels, from ``coeffs: (B, g_y, g_x, 2)``.

    Separable evaluation (two small matrix products per component, :meth:`BSplineBasis.combine_grid`).

    >>> displacement_field(torch.ones(1, 6, 6, 2), spline_basis((5, 7), (6, 6))).shape
    torch.Size([1, 5, 7, 2])
    """
    H, W = basis.domain.shape
    xs, ys = basis.domain.grid_axes(W, H, dtype=dtype, device=coeffs.device)
    v, _ = basis.combine_grid(coeffs.reshape(coeffs.shape[0], -1, 2).to(dtype), xs, ys, order=0)
    return v


def displacement_at(coeffs: torch.Tensor, basis: BSplineBasis, points: torch.Tensor,
                    jacobian: bool = True) -> Tuple[torch.Tensor, Optional[torch.Tensor]]:
    """``u(pi(x))`` and its Jacobian at per-sample points, batched (no loop over samples).

    Args:
        coeffs: ``(B, g_y, g_x, 2)`` pixels; points: ``(B, N, 2)`` pixels ``(x, y)``.
    Returns:
        ``(B, N, 2)`` displacements and ``(B, N, 2, 2)`` Jacobians ``[k, l] = d u_k / d x_l`` of the
        clamped extension (zero columns across a side of the rectangle it is clamped to).

    >>> u, G = displacement_at(torch.ones(1, 6, 6, 2, dtype=torch.float64), spline_basis((5, 7), (6, 6)),
    ...                        torch.tensor([[[2.0, 1.0], [-9.0, 1.0]]], dtype=torch.float64))
    >>> torch.allclose(u, torch.ones_like(u)), G.abs().max().item() < 1e-12
    (True, True)
    """
    H, W = basis.domain.shape
    s = basis.domain.scale
    B, N, _ = points.shape
    c = coeffs.to(points.dtype)
    x, y = points[..., 0], points[..., 1]
    xc, yc = x.clamp(0.0, W - 1.0), y.clamp(0.0, H - 1.0)
    order = 1 if jacobian else 0
    mx = [m.reshape(B, N, -1) for m in basis.axis_matrices((xc / s).reshape(-1), 0, order)]
    my = [m.reshape(B, N, -1) for m in basis.axis_matrices((yc / s).reshape(-1), 1, order)]
    cx = torch.einsum("bni,bjik->bnjk", mx[0], c)  # contract x first: (B, N, g_y, 2)
    u = torch.einsum("bnj,bnjk->bnk", my[0], cx)
    if not jacobian:
        return u, None
    ux = torch.einsum("bnj,bnjk->bnk", my[0], torch.einsum("bni,bjik->bnjk", mx[1], c)) / s
    uy = torch.einsum("bnj,bnjk->bnk", my[1], cx) / s
    ux = ux * ((x >= 0) & (x <= W - 1)).unsqueeze(-1).to(ux.dtype)
    uy = uy * ((y >= 0) & (y <= H - 1)).unsqueeze(-1).to(uy.dtype)
    return u, torch.stack([ux, uy], dim=-1)


def invert_displacement(coeffs: torch.Tensor, basis: BSplineBasis, targets: torch.Tensor,
                        tol: float = 1e-9, max_iter: int = 60) -> Tuple[torch.Tensor, torch.Tensor]:
    """Solve ``x + u(pi(x)) = p`` for all samples and points at once (safeguarded Newton).

    Each iteration takes the Newton step, or the contraction step ``x <- p - u(pi(x))`` (rate
    ``r < 1``) where the Newton step does not decrease the residual.

    Args:
        coeffs: ``(B, g_y, g_x, 2)``; targets: ``(B, N, 2)`` pixels (float64 recommended).
        tol: stop when every residual ``|f(x) - p|`` is ``<= tol`` pixels.
    Returns:
        ``x: (B, N, 2)`` and the residual norms ``(B, N)``.

    >>> b = spline_basis((9, 9), (6, 6)); c = 0.3 * torch.randn(1, 6, 6, 2, dtype=torch.float64)
    >>> p = torch.tensor([[[4.0, 3.0]]], dtype=torch.float64)
    >>> x, res = invert_displacement(c, b, p); bool(res.max() < 1e-9)
    True
    """
    p = targets
    with torch.no_grad():
        x = p - displacement_at(coeffs, basis, p, jacobian=False)[0]
        u, G = displacement_at(coeffs, basis, x)
        rn = torch.linalg.vector_norm(x + u - p, dim=-1)
        eye = torch.eye(2, dtype=x.dtype, device=x.device)
        for _ in range(max_iter):
            conv = (rn <= tol).unsqueeze(-1)
            if bool(conv.all()):
                break
            xn = x - torch.linalg.solve(G + eye, (x + u - p).unsqueeze(-1)).squeeze(-1)
            xn = torch.where(conv, x, xn)
            un, Gn = displacement_at(coeffs, basis, xn)
            rnn = torch.linalg.vector_norm(xn + un - p, dim=-1)
            bad = (~conv.squeeze(-1)) & (rnn >= rn)  # Newton did not help: contraction step
            if bool(bad.any()):
                xn = torch.where(bad.unsqueeze(-1), p - u, xn)
                un, Gn = displacement_at(coeffs, basis, xn)
                rnn = torch.linalg.vector_norm(xn + un - p, dim=-1)
            x, u, G, rn = xn, un, Gn, rnn
    return x, rn



# --------------------------------------------------------------------------- argument helpers
def _check_grid(grid: Any) -> Tuple[int, int]:
    if isinstance(grid, (tuple, list)) and len(grid) != 2:
        raise ValueError(f"grid: expected an int or (g_x, g_y), got {grid!r}")
    g = tuple(grid) if isinstance(grid, (tuple, list)) else (grid, grid)
    return (check_int(g[0], "grid", lo=4), check_int(g[1], "grid", lo=4))


def _as_generator(generator: Any) -> Optional[torch.Generator]:
    if generator is None or isinstance(generator, torch.Generator):
        if generator is not None and generator.device.type != "cpu":
            raise ValueError("generator: expected a CPU generator (parameters are drawn on the CPU)")
        return generator
    if isinstance(generator, numbers.Integral) and not isinstance(generator, bool):
        return torch.Generator().manual_seed(int(generator))
    raise TypeError(f"generator: expected None, an integer seed or a torch.Generator, got {generator!r}")


def _as_masks(masks: Any, B: int, H: int, W: int) -> torch.Tensor:
    if not isinstance(masks, torch.Tensor):
        raise TypeError(f"masks: expected a tensor, got {type(masks).__name__}")
    ok = masks.ndim in (2, 3, 4) and tuple(masks.shape[-2:]) == (H, W) \
        and (masks.shape[0] == B if masks.ndim > 2 else B == 1)
    if not ok:
        raise ValueError(f"masks: expected (B, H, W) or (B, C, H, W) with B={B}, H={H}, W={W} "
                         f"(or (H, W) for one image), got {tuple(masks.shape)}")
    return masks


def _sample(t: torch.Tensor, grid: torch.Tensor, mode: str, padding_mode: str) -> torch.Tensor:
    """``grid_sample`` in the grid's dtype (exact for masks: nearest, integers in float64)."""
    wd = torch.float64 if t.dtype in (torch.int32, torch.int64, torch.float64) else grid.dtype
    out = F.grid_sample(t.to(wd), grid.to(wd), mode=mode, padding_mode=padding_mode,
                        align_corners=ALIGN_CORNERS)
    return out.to(t.dtype)


# --------------------------------------------------------------------------- the augmentation
class RandomCertifiedWarp(nn.Module):
    """Random elastic warp, certified injective with distortion ``<= K`` everywhere.

    kornia conventions: each sample is warped with probability ``p`` (one draw for the batch with
    ``same_on_batch``); the drawn parameters are kept in ``self._params`` and can be passed back
    (``params=``) to re-apply the same warps, or to :meth:`inverse` to undo them.

    Args:
        grid: control points of the cubic B-spline per axis, ``g`` or ``(g_x, g_y)``, ``>= 4``.
        max_displacement: bound of ``|u|`` in pixels (``>= 0``). ``None`` (default): the largest
            value :meth:`safe_displacement` guarantees K never caps. Larger values warn once per
            image shape: samples whose gradient bound would exceed ``K`` are scaled down, and the
            effective bound of each sample is ``params["displacement_bound"]``.
        K: distortion bound ``> 1``; kind: ``"iso"`` (``max(Sigma, 1/sigma)``) or ``"conf"``
            (``Sigma/sigma``).
        p: probability of warping each sample; same_on_batch: one warp for the whole batch.
        keepdim: return ``(C, H, W)`` / ``(H, W)`` inputs in their shape instead of ``(1, C, H, W)``.
        padding_mode: ``grid_sample`` padding for images and masks (``"zeros"`` as kornia).
        generator: ``None`` (torch's global RNG, seeded per DataLoader worker), an integer seed or
            a CPU ``torch.Generator`` (copied into every worker: the workers then repeat its
            stream).

    ``forward(images, masks=None, keypoints=None, params=None)``: images ``(B, C, H, W)``,
    ``(C, H, W)`` or ``(H, W)``, returned float (integer images become float32, other dtypes are
    kept); masks ``(B, H, W)`` / ``(B, C', H, W)`` resampled nearest, in their dtype; keypoints
    ``(B, N, 2)`` (or ``(N, 2)`` shared by the batch) pixels ``(x, y)`` moved to ``f^-1(p)``. With
    masks or keypoints the result is a :class:`WarpOutput` whose ``keypoints_valid: (B, N)`` flags
    the keypoints inside the output image (the others are kept).

    >>> aug = RandomCertifiedWarp(grid=5, K=1.5, p=1.0, generator=0)
    >>> out = aug(torch.rand(2, 3, 16, 16), keypoints=torch.tensor([[[4.0, 5.0]]] * 2))
    >>> out.image.shape, bool((aug._params["distortion_bound"] <= 1.5).all())
    (torch.Size([2, 3, 16, 16]), True)
    >>> back = aug.inverse(keypoints=out.keypoints).keypoints
    >>> bool((back - torch.tensor([4.0, 5.0])).abs().max() < 1e-3)
    True
    """

    def __init__(self, grid: Union[int, Sequence[int]] = 6, max_displacement: Optional[float] = None,
                 K: float = 2.0, kind: str = "iso", p: float = 0.5, same_on_batch: bool = False,
                 keepdim: bool = False, padding_mode: str = "zeros",
                 generator: Union[None, int, torch.Generator] = None) -> None:
        super().__init__()
        self.grid = _check_grid(grid)
        self.max_displacement = (None if max_displacement is None
                                 else check_nonneg(max_displacement, "max_displacement"))
        self.K = check_number(K, "K", lo=1.0, lo_open=True)
        self.kind = check_kind(kind)
        self.p = check_number(p, "p", lo=0.0, hi=1.0)
        self.same_on_batch = check_bool(same_on_batch, "same_on_batch")
        self.keepdim = check_bool(keepdim, "keepdim")
        self.padding_mode = check_choice(padding_mode, "padding_mode", PADDING_MODES)
        self.generator = _as_generator(generator)
        self._params: Optional[Dict[str, torch.Tensor]] = None
        self._warned: set = set()

    def extra_repr(self) -> str:
        return (f"grid={self.grid}, max_displacement={self.max_displacement}, K={self.K}, "
                f"kind={self.kind!r}, p={self.p}, same_on_batch={self.same_on_batch}")

    @property
    def radius(self) -> float:
        """The gradient bound ``r`` every sample respects: :func:`radius_limit` of ``K``, ``kind``."""
        return radius_limit(self.K, self.kind)

    def safe_displacement(self, shape: Tuple[int, int]) -> float:
        """Largest ``max_displacement`` (pixels) that ``K`` never caps on an ``(H, W)`` image.

        Coefficients of norm ``<= m`` have first differences ``<= 2 m`` per component, so
        ``r <= 2 m sqrt(2 / D_x^2 + 2 / D_y^2)``; this is ``<= radius`` for the returned ``m``.
        """
        dx, dy = knot_spacing_px(spline_basis(shape, self.grid))
        return self.radius / (2.0 * math.sqrt(2.0 / dx ** 2 + 2.0 / dy ** 2))

    # ------------------------------------------------------------------ parameters
    def forward_parameters(self, batch_shape: Sequence[int]) -> Dict[str, torch.Tensor]:
        """Draw the parameters of a ``(B, C, H, W)`` batch (CPU tensors).

        Returns ``batch_prob (B,)`` bool, ``coeffs (B, g_y, g_x, 2)`` float64 pixels (zero where
        not warped), the float64 ``(B,)`` bounds ``gradient_bound`` (``r``), ``distortion_bound``
        (``<= K``) and ``displacement_bound`` (of ``|u|``, pixels), and ``shape`` ``(H, W)``.
        """
        if len(batch_shape) != 4:
            raise ValueError(f"batch_shape: expected (B, C, H, W), got {tuple(batch_shape)}")
        B, H, W = int(batch_shape[0]), int(batch_shape[2]), int(batch_shape[3])
        basis = spline_basis((H, W), self.grid)
        spacing = knot_spacing_px(basis)
        m = self.safe_displacement((H, W)) if self.max_displacement is None else self.max_displacement
        if self.max_displacement is not None and m > self.safe_displacement((H, W)) \
                and (H, W) not in self._warned:
            self._warned.add((H, W))
            warnings.warn(f"max_displacement: {m:g} px exceeds {self.safe_displacement((H, W)):.4g} px, "
                          f"the most that K={self.K:g} ({self.kind}) guarantees for every draw on a "
                          f"{H}x{W} image with grid {self.grid}; samples are scaled down where needed "
                          "(see params['displacement_bound'])", stacklevel=2)
        n, g = (1 if self.same_on_batch else B), self.generator
        if self.p >= 1.0 or self.p <= 0.0:
            prob = torch.full((n,), self.p >= 1.0)
        else:
            prob = torch.rand(n, generator=g, dtype=torch.float64) < self.p
        z = torch.randn(n, self.grid[1], self.grid[0], 2, generator=g, dtype=torch.float64)
        r0 = gradient_bound(z, spacing)
        scale = torch.minimum(m / torch.linalg.vector_norm(z, dim=-1).amax(dim=(1, 2)),
                              self.radius * (1.0 - _MARGIN) / r0)
        coeffs = z * (scale * prob)[:, None, None, None]
        if self.same_on_batch:
            prob, coeffs = prob.expand(B).clone(), coeffs.expand(B, -1, -1, -1).clone()
        r = gradient_bound(coeffs, spacing)
        return {"batch_prob": prob, "coeffs": coeffs, "gradient_bound": r,
                "distortion_bound": distortion_bound(r, self.kind),
                "displacement_bound": torch.linalg.vector_norm(coeffs, dim=-1).amax(dim=(1, 2)),
                "shape": torch.tensor([H, W])}

    def _check_params(self, params: Any, B: Optional[int], H: Optional[int], W: Optional[int]):
        if not isinstance(params, dict) or not {"batch_prob", "coeffs", "shape"} <= set(params):
            raise TypeError("params: expected the dict of forward_parameters (or self._params)")
        c, shape = params["coeffs"], tuple(int(v) for v in params["shape"])
        want = (c.shape[0], self.grid[1], self.grid[0], 2)
        if tuple(c.shape) != want or (B is not None and (c.shape[0], shape) != (B, (H, W))):
            raise ValueError(f"params: drawn for batch {c.shape[0]} of {shape} with coefficients "
                             f"{tuple(c.shape)}, not for batch {B} of {(H, W)} with grid {self.grid}")
        return params, shape

    # ------------------------------------------------------------------ application
    def forward(self, images: Any, masks: Optional[torch.Tensor] = None, keypoints: Any = None,
                params: Optional[Dict[str, torch.Tensor]] = None):
        """Warp ``images`` (and ``masks``, ``keypoints``) by fresh or given parameters."""
        img, nd = as_image_batch(images, "images")
        if params is None:
            params = self.forward_parameters(img.shape)
        self._check_params(params, img.shape[0], *img.shape[-2:])
        self._params = params
        return self._run(img, nd, masks, keypoints, params, inverse=False)

    def inverse(self, images: Any = None, masks: Optional[torch.Tensor] = None, keypoints: Any = None,
                params: Optional[Dict[str, torch.Tensor]] = None):
        """Undo :meth:`forward` with ``params`` (default ``self._params``): images and masks are
        resampled through ``f^-1`` (Newton), keypoints mapped by ``f``."""
        params = self._params if params is None else params
        if params is None:
            raise ValueError("params: nothing to invert; call forward first or pass params")
        _, (H, W) = self._check_params(params, None, None, None)
        img, nd = (None, 4) if images is None else as_image_batch(images, "images")
        if img is not None:
            self._check_params(params, img.shape[0], *img.shape[-2:])
        return self._run(img, nd, masks, keypoints, params, inverse=True, shape=(H, W))

    def displacement(self, params: Optional[Dict[str, torch.Tensor]] = None,
                     dtype: torch.dtype = torch.float32) -> torch.Tensor:
        """``u`` at the pixel centres, ``(B, H, W, 2)`` pixels (x, y), of ``params`` (default last)."""
        params, shape = self._check_params(self._params if params is None else params, None, None, None)
        return displacement_field(params["coeffs"], spline_basis(shape, self.grid), dtype)

    def _run(self, img, nd, masks, keypoints, params, inverse, shape=None):
        H, W = img.shape[-2:] if img is not None else shape
        B = int(params["coeffs"].shape[0])
        dev = img.device if img is not None else (masks.device if isinstance(masks, torch.Tensor)
                                                  else torch.device("cpu"))
        basis = spline_basis((H, W), self.grid)
        sel = params["batch_prob"].cpu().nonzero().squeeze(1)
        c = params["coeffs"][sel].to(dev)
        grid = None
        if sel.numel() and (img is not None or masks is not None):
            grid = self._grid(c, basis, torch.float64 if img is not None and img.dtype == torch.float64
                              else torch.float32, inverse)
        sd = sel.to(dev)
        out_img = out_mask = out_kp = valid = None
        if img is not None:
            out_img = img
            if grid is not None:
                wd = img.dtype if img.dtype in (torch.float32, torch.float64) else torch.float32
                src = img if sel.numel() == B else img[sd]
                warped = _sample(src.to(wd), grid, "bilinear", self.padding_mode).to(img.dtype)
                out_img = warped if sel.numel() == B else img.index_copy(0, sd, warped)
            if self.keepdim and nd < 4:
                out_img = out_img[0] if nd == 3 else out_img[0, 0]
        if masks is not None:
            m = _as_masks(masks, B, H, W)
            m4 = m.reshape(B, -1, H, W)
            out_mask = m4 if grid is None else m4.index_copy(0, sd, _sample(m4[sd], grid, "nearest",
                                                                             self.padding_mode))
            out_mask = out_mask.reshape(m.shape)
        if keypoints is not None:
            out_kp, valid = self._keypoints(keypoints, c, sel, basis, B, inverse)
        if masks is None and keypoints is None:
            return out_img
        return WarpOutput(out_img, out_mask, out_kp, valid)

    def _grid(self, c: torch.Tensor, basis: BSplineBasis, dtype: torch.dtype, inverse: bool) -> torch.Tensor:
        """Normalized ``grid_sample`` field ``(b, H, W, 2)``: ``f`` (forward) or ``f^-1`` (inverse)."""
        H, W = basis.domain.shape
        s = basis.domain.scale
        if inverse:
            ys, xs = torch.meshgrid(torch.arange(H, dtype=dtype, device=c.device),
                                    torch.arange(W, dtype=dtype, device=c.device), indexing="ij")
            pts = torch.stack([xs, ys], -1).reshape(1, -1, 2).expand(c.shape[0], -1, -1).to(torch.float64)
            pos = invert_displacement(c.to(torch.float64), basis, pts)[0].reshape(-1, H, W, 2).to(dtype)
            return basis.domain.model_to_normalized(pos / s)
        # the field of x + u (u in pixels = model units * s) from warp's separable tables
        tab = field_tables(basis, (H, W), dtype, c.device)
        return field_from_tables(c.reshape(c.shape[0], -1, 2).to(dtype) / s, None, tab, basis.grid)

    def _keypoints(self, keypoints, c, sel, basis, B, inverse):
        kp = check_points(keypoints, "keypoints", dtype=None)
        if kp.ndim == 2:
            kp = kp.unsqueeze(0).expand(B, -1, -1)
        if kp.shape[0] != B:
            raise ValueError(f"keypoints: batch {kp.shape[0]} differs from the parameters' {B}")
        out_dt = kp.dtype if kp.is_floating_point() else torch.float32
        kp = kp.to(out_dt)
        sd = sel.to(kp.device)
        if sel.numel():
            p = kp[sd].to(torch.float64)
            cc = c.to(device=kp.device, dtype=torch.float64)
            q = p + displacement_at(cc, basis, p, jacobian=False)[0] if inverse \
                else invert_displacement(cc, basis, p)[0]
            kp = kp.index_copy(0, sd, q.to(out_dt))
        H, W = basis.domain.shape
        x, y = kp[..., 0], kp[..., 1]
        valid = (x >= 0) & (x <= W - 1) & (y >= 0) & (y <= H - 1)
        return kp, valid
