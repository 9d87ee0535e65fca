"""The loss of one registration level: similarity of ``moving(f)`` to ``fixed`` plus bending.

``L(theta) = similarity(moving(f_theta(x)), fixed(x); w) + alpha * E_bh(f_theta)
+ lambda * mean_l |f_theta(p_l) - q_l|^2`` on the pixel lattice of the level (eq. 31 for
``E_bh``, in model units, so ``alpha`` does not need retuning per resolution; the last term:
soft landmarks ``p_l -> q_l`` in model units). The similarity is weighted by
``w(x) = fixed_mask(x) * moving_mask(f(x)) * [f(x) inside the moving image]`` (the overlap:
border padding does not drive the map), the moving mask sampled with the same field (bilinear,
zero outside; the weight is not differentiated). The sampling field comes from
:func:`torchppm.warp.grid_field`, the one place that turns a map into ``grid_sample``
coordinates.
"""
from __future__ import annotations

from collections import deque
from typing import Any, Callable, Deque, Dict, Optional, Tuple

import numpy as np
import torch

from ..energies import biharmonic_form
from ..mapping import evaluate
from ..metrics import mi_memberships, mutual_information, unchecked
from ..metrics._common import _masked_range
from ..socp.admm import _torch_csr
from ..bases import on_lattice
from ..sampler import sample
from ..warp import field_from_tables, field_tables, grid_field
from .sampling import crop
from .schedule import LevelSpec, pyramid_level

__all__ = ["LevelObjective"]


def _inside_weight(grid: torch.Tensor, shape: Tuple[int, int]) -> Optional[torch.Tensor]:
    """``(b, h, w)`` the bilinear sample of an all-ones ``shape = (H, W)`` image with zero padding
    at the normalised ``grid (b, h, w, 2)`` (``align_corners=True``), in closed form: per axis
    ``clamp(1 - d, 0, 1)`` with ``d = (|g| - 1) (n - 1) / 2`` the distance in pixels outside
    ``[0, n - 1]``, and their product (what ``grid_sample`` of ones computes, without sampling an
    image); an axis whose samples all lie inside (``|g| <= 1``: the corner pixel centres at
    ``+-1``) contributes 1, and ``None`` stands for all ones (every sample inside).

    >>> g = torch.tensor([[[[0.0, 0.0], [1.0, 0.0], [1.5, 0.0], [3.0, 0.0]]]])
    >>> _inside_weight(g, (5, 5))[0, 0].tolist()
    [1.0, 1.0, 0.0, 0.0]
    >>> _inside_weight(torch.tensor([[[[1.25, -1.0]]]]), (5, 5)).item()   # half a pixel out in x
    0.5
    >>> _inside_weight(torch.zeros(1, 2, 2, 2), (5, 5)) is None
    True
    """
    lo, hi = torch.aminmax(grid)   # every sample inside: one contiguous reduction (256^2: 16 us, not 0.43 ms)
    if max(-float(lo), float(hi)) <= 1.0:
        return None
    a = grid.abs()
    top = a.amax(dim=(0, 1, 2)).tolist()   # one reduction for both axes
    out = None
    for k, n in ((0, shape[1]), (1, shape[0])):
        if top[k] <= 1.0:
            continue
        h = 0.5 * (n - 1)
        wk = (a[..., k] - 1.0).mul_(-h).add_(1.0).clamp_(0.0, 1.0)   # 1 - (|g| - 1) h
        out = wk if out is None else out * wk
    return out


class LevelObjective:
    """Per-pair loss ``(b,)`` at one level (differentiable in the coefficients).

    Args:
        spec: the level (shape, basis, blur).
        fixed, moving: full-resolution ``(B, C, H, W)`` float32 images; they are blurred and
            resampled to the level by :func:`~torchppm.registration.schedule.pyramid_level`.
        mask: optional ``(1 | B, 1, H, W)`` weights of the fixed image for the metric.
        metric: ``metric(a, b[, mask=])`` -> ``(b,)`` loss (:func:`torchppm.metrics.get_metric`).
        float32_metric: evaluate the metric in float32 (registration does for NCC, SSD and MI:
            :data:`~torchppm.registration.levels.FLOAT32_METRICS`; MI's Parzen histogram is far
            coarser than float32 rounding, NCC's float32 value agrees to ~1e-8); otherwise float64.
        alpha: weight of the bending energy ``E_bh`` (eq. 31).
        interp: ``grid_sample`` mode of the moving image. Bicubic (C1) by default: bilinear
            sampling has kinks at the pixel centres, exactly where the identity sits, and Adam
            turns kinks into full-size steps.
        moving_mask: optional ``(1 | B, 1, H, W)`` weights of the moving image, sampled at
            ``f(x)``.
        overlap: weight the similarity by the overlap (``f(x)`` inside the moving image).
        landmarks: optional ``(p (L, 2), q (L, 2), weight)`` soft landmarks in model units
            (``p`` fixed, ``q`` moving; shared by the batch or ``(B, L, 2)``).

    >>> from torchppm import BSplineBasis, Domain
    >>> from torchppm.metrics import get_metric
    >>> img = torch.rand(1, 1, 16, 16, generator=torch.Generator().manual_seed(0))
    >>> spec = LevelSpec((16, 16), BSplineBasis(Domain.from_shape(16, 16), (5, 5)), 0.0)
    >>> obj = LevelObjective(spec, img, img, None, get_metric("ssd"), False, alpha=1e-4)
    >>> eye = torch.tensor([[[1.0, 0, 0], [0, 1.0, 0]]], dtype=torch.float64)
    >>> float(obj(torch.zeros(1, 25, 2, dtype=torch.float64), eye, slice(None))[0]) < 1e-12  # identity
    True
    """

    def __init__(self, spec: LevelSpec, fixed: torch.Tensor, moving: torch.Tensor, mask: Optional[torch.Tensor],
                 metric: Callable[..., torch.Tensor], float32_metric: bool, alpha: float,
                 interp: str = "bicubic", moving_mask: Optional[torch.Tensor] = None, overlap: bool = False,
                 landmarks: Optional[Tuple[torch.Tensor, torch.Tensor, float]] = None) -> None:
        self.spec = spec
        self.basis = spec.basis
        self.fixed = pyramid_level(fixed, spec.shape, spec.sigma)
        self.moving = pyramid_level(moving, spec.shape, spec.sigma)
        self.mask = None if mask is None else pyramid_level(mask, spec.shape, 0.0)
        self.moving_mask = None if moving_mask is None else pyramid_level(moving_mask, spec.shape, 0.0)
        self.overlap = bool(overlap) or moving_mask is not None
        self.landmarks = landmarks
        self.metric = unchecked(metric)   # the images are checked once, by the registration
        self.metric_dtype = torch.float32 if float32_metric else torch.float64
        self._fixed_metric = self.fixed.to(self.metric_dtype)  # cast once, not at every step
        self.alpha = float(alpha)
        self.interp = interp
        # mutual information: the fixed image's Parzen memberships, computed when first needed
        self._fixed_mi = _FixedMemberships(self._fixed_metric) if metric is mutual_information else None
        # B-splines and lattice Gaussians: the separable factor tables of the lattice are constant, built
        # once here (float64, the numbers of grid_field) instead of at every step
        self._tables = (field_tables(self.basis, spec.shape, dtype=torch.float64, device=fixed.device)
                        if on_lattice(self.basis) else None)
        # a float32 metric samples the moving image with a float32 field: computed in float32 too
        # (the same tables, cast once)
        self._tables32 = (None if self._tables is None or not float32_metric else
                          {k: v.to(torch.float32) for k, v in self._tables.items()})
        Q = biharmonic_form(spec.basis)
        self.Q = torch.as_tensor(Q.toarray() if hasattr(Q, "toarray") else np.asarray(Q),
                                 dtype=torch.float64, device=fixed.device)
        # the energy's products with Q as a sparse CSR matrix where Q is sparse (B-splines: 14641
        # of 364^2 entries at grid 19; 23 us a product against 118 us dense)
        self._Q_sparse = _torch_csr(Q.tocsr(), fixed.device) if hasattr(Q, "tocsr") else self.Q

    def _field(self, coeffs: torch.Tensor, affine: torch.Tensor,
               sub: Optional[Tuple[torch.Tensor, torch.Tensor]]) -> torch.Tensor:
        """The ``grid_sample`` field of the maps on the level's lattice (or its sub-lattice): in
        float32 for a float32 metric on a lattice basis (the field ``grid_sample`` takes is float32
        anyway; a float64 field and its gradient then cost 12 % of a 256 x 256 level's loss and
        gradient: 4.39 -> 3.87 ms; the loss moves by ~1e-6 relative, the gradient by ~3e-5 of its
        largest entry), else in the coefficients' dtype."""
        rows, cols = (None, None) if sub is None else sub
        if self._tables is None or coeffs.dtype != torch.float64:
            return grid_field(self.basis, coeffs, affine, self.spec.shape, rows, cols)
        if self._tables32 is not None:
            return field_from_tables(coeffs.to(torch.float32), affine.to(torch.float32),
                                     self.tables(sub, torch.float32), self.basis.grid)
        return field_from_tables(coeffs, affine, self.tables(sub), self.basis.grid)

    def tables(self, sub: Optional[Tuple[torch.Tensor, torch.Tensor]] = None,
               dtype: torch.dtype = torch.float64) -> Optional[Dict[str, torch.Tensor]]:
        """The B-spline field tables of the level (:func:`~torchppm.warp.field_tables`, float64, or
        float32 for a float32 metric) on its lattice or on the sub-lattice ``sub = (rows, cols)``
        (the factors' rows / columns of it); ``None`` for other bases."""
        tab = self._tables32 if dtype == torch.float32 else self._tables
        if tab is None or sub is None:
            return tab
        r, c = sub[0].to(tab["by"].device), sub[1].to(tab["by"].device)
        return dict(tab, by=tab["by"].index_select(0, r), bya=tab["bya"].index_select(0, r),
                    bxt=tab["bxt"].index_select(1, c), bxa=tab["bxa"].index_select(1, c))

    def __call__(self, coeffs: torch.Tensor, affine: torch.Tensor, items: slice,
                 sub: Optional[Tuple[torch.Tensor, torch.Tensor]] = None) -> torch.Tensor:
        """Loss ``(b,)`` of the maps ``coeffs (b, n, 2)``, ``affine (b, 2, 3)`` for the pairs ``items``;
        with ``sub = (rows, cols)`` the similarity is evaluated on that sub-lattice of the level's
        pixels only (:class:`~torchppm.registration.sampling.SubLattice`)."""
        grid = self._field(coeffs, affine, sub).to(torch.float32)   # (float32 for grid_sample)
        warped = sample(self.moving[items], grid, self.interp)   # (on every thread, :func:`~torchppm.sampler.sample`)
        warped, fixed = warped.to(self.metric_dtype), crop(self._fixed_metric[items], sub)
        m = self.weights(grid.detach(), items, sub)
        kw = {} if m is None else {"mask": m.to(self.metric_dtype)}
        pf = self._fixed_memberships(fixed, m, items, sub)
        if pf is not None:
            kw["b_memberships"] = pf
        sim = self.metric(warped, fixed, **kw)
        loss = sim.to(torch.float64) + self.alpha * self.bending(coeffs, affine)
        if self.landmarks is not None:
            loss = loss + self.landmark_term(coeffs, affine, items)
        return loss

    def _fixed_memberships(self, fixed: torch.Tensor, m: Optional[torch.Tensor], items: slice,
                           sub: Optional[Tuple[torch.Tensor, torch.Tensor]]) -> Optional[torch.Tensor]:
        """The cached Parzen memberships of ``fixed`` (the level's fixed image on ``sub``) for
        :func:`~torchppm.metrics.mutual_information`, ``(b C, h w, bins)``, or ``None`` (MI
        computes them afresh); see :class:`_FixedMemberships`."""
        return None if self._fixed_mi is None else self._fixed_mi.get(fixed, m, items, sub)

    def weights(self, grid: torch.Tensor, items: slice,
                sub: Optional[Tuple[torch.Tensor, torch.Tensor]] = None) -> Optional[torch.Tensor]:
        """``(b, 1, h, w)`` similarity weights at the field ``grid (b, h, w, 2)``: fixed mask times
        the moving mask (or 1) sampled at ``f(x)`` with zeros outside the image; ``None`` without
        masks and overlap."""
        m = None
        if self.mask is not None:
            m = crop(self.mask if self.mask.shape[0] == 1 else self.mask[items], sub)
        if not self.overlap:
            return m
        if self.moving_mask is None:
            # every f(x) inside the moving image: the bilinear sample of ones is exactly 1
            # everywhere (None), and the weight is the fixed mask alone
            inside = _inside_weight(grid, self.moving.shape[-2:])
            if inside is None:
                return m
            return inside[:, None] if m is None else inside[:, None] * m
        b = grid.shape[0]
        src = self.moving_mask if self.moving_mask.shape[0] == 1 else self.moving_mask[items]
        inside = sample(src.expand(b, -1, -1, -1).to(grid.dtype), grid, "bilinear", "zeros")
        return inside if m is None else inside * m

    def landmark_term(self, coeffs: torch.Tensor, affine: torch.Tensor, items: slice) -> torch.Tensor:
        """``weight * mean_l |f(p_l) - q_l|^2`` (model units) of the maps, ``(b,)``."""
        p, q, w = self.landmarks
        if p.ndim == 3:
            p, q = p[items], q[items]
        fp, _ = evaluate(self.basis, coeffs, affine, p.to(coeffs), jacobian=False)
        return w * ((fp - q.to(coeffs)) ** 2).sum(-1).mean(-1)

    def bending(self, coeffs: torch.Tensor, affine: torch.Tensor) -> torch.Tensor:
        """``E_bh`` (eq. 31) of the maps, ``(b,)``: ``theta^T Q theta`` summed over both components."""
        th = torch.cat([coeffs, affine.transpose(1, 2)], dim=1).to(torch.float64)
        return _Quadratic.apply(th, self._Q_sparse)


class _Quadratic(torch.autograd.Function):
    """``(b,)``: ``sum_k theta[:, :, k]^T Q theta[:, :, k]`` of ``theta (b, m, 2)`` for a symmetric
    constant ``Q (m, m)`` (dense or sparse CSR), with the gradient ``2 Q theta`` from the forward's
    own product (autograd of the einsum formed a second one). First-order only: a second
    derivative raises."""

    @staticmethod
    def forward(ctx: Any, th: torch.Tensor, Q: torch.Tensor) -> torch.Tensor:
        b, m, k = th.shape
        Qth = torch.matmul(Q, th.permute(1, 0, 2).reshape(m, b * k)).reshape(m, b, k).permute(1, 0, 2)
        ctx.save_for_backward(Qth)
        return (th * Qth).sum(dim=(1, 2))

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx: Any, g: torch.Tensor):
        (Qth,) = ctx.saved_tensors
        return 2.0 * g[:, None, None] * Qth, None


#: a memberships table of :class:`_FixedMemberships`: the memberships and the intensity range they were normalised by
_Table = Tuple[torch.Tensor, torch.Tensor, torch.Tensor]
#: sub-lattices remembered by :class:`_FixedMemberships` (one asked for again among them gets a table)
_ASKED = 4


class _FixedMemberships:
    """The Parzen memberships of a level's fixed image ``(B, C, H, W)`` for mutual information,
    each table with the intensity range it was normalised by: the whole lattice's (computed at
    its first use) and that of the last sub-lattice asked for again within :data:`_ASKED` calls
    (the fixed sub-lattice of Gauss-Newton steps on a large level, or the observed lattice of
    sub-sampled steps; random sub-lattices, asked once each, are computed afresh by the metric).

    A table serves a call when the intensity range of the call's pixels of positive weight
    ``m`` is the table's: the min-max normalisation is then the same, pixels of weight 0 add
    nothing to the joint histogram, and the MI is exactly the one computed afresh.

    >>> f = torch.rand(1, 1, 8, 8, generator=torch.Generator().manual_seed(0))
    >>> cache = _FixedMemberships(f)
    >>> cache.get(f, None, slice(None), None).shape
    torch.Size([1, 64, 32])
    >>> sub = (torch.arange(0, 8, 2), torch.arange(0, 8, 2))
    >>> [cache.get(crop(f, sub), None, slice(None), sub) is None for _ in range(2)]   # afresh, then its table
    [True, False]
    """

    def __init__(self, fixed: torch.Tensor) -> None:
        self.fixed = fixed
        self._full: Optional[_Table] = None
        self._sub: Optional[Tuple[Tuple[torch.Tensor, torch.Tensor], _Table]] = None
        self._asked: Deque[Tuple[torch.Tensor, torch.Tensor]] = deque(maxlen=_ASKED)

    def _table(self, sub: Optional[Tuple[torch.Tensor, torch.Tensor]]) -> _Table:
        f = crop(self.fixed, sub)
        return mi_memberships(f), f.amin(dim=(-2, -1)), f.amax(dim=(-2, -1))

    def get(self, fixed: torch.Tensor, m: Optional[torch.Tensor], items: slice,
            sub: Optional[Tuple[torch.Tensor, torch.Tensor]]) -> Optional[torch.Tensor]:
        """The memberships ``(b C, h w, bins)`` of ``fixed`` (the fixed image's pairs ``items`` on
        ``sub``, weights ``m``) from a table, or ``None``."""
        if sub is None:
            self._full = self._full or self._table(None)
            table = self._full
        elif self._sub is not None and _same_lattice(self._sub[0], sub):
            table = self._sub[1]
        elif any(_same_lattice(a, sub) for a in self._asked):
            table = self._table(sub)
            self._sub = (sub, table)
        else:
            self._asked.append(sub)
            return None
        P, lo, hi = table
        flo, fhi = _masked_range(fixed, m)
        if not (torch.equal(flo, lo[items]) and torch.equal(fhi, hi[items])):
            return None
        b, c, h, w = fixed.shape
        return P.reshape(self.fixed.shape[0], c * h * w, -1)[items].reshape(b * c, h * w, -1)


def _same_lattice(a: Tuple[torch.Tensor, torch.Tensor], b: Tuple[torch.Tensor, torch.Tensor]) -> bool:
    """Whether two ``(rows, cols)`` sub-lattices are the same tensors (not merely equal values:
    a random draw is a new lattice even when it repeats an earlier one)."""
    return a[0] is b[0] and a[1] is b[1]
