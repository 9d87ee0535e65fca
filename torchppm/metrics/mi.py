"""Mutual information with Parzen-window joint histograms (:mod:`torchppm.metrics`)."""
from __future__ import annotations

import math
from typing import Any, Optional, Sequence, Tuple

import torch
from torch import Tensor

from .._checks import check_choice, check_int, check_positive
from ._common import _channel_mean, _extreme_split, _masked_range, _prepare

__all__ = ["mi_memberships", "mi_similarity", "mutual_information"]


_LOG_EPS = 1e-12  # added inside the logs of the entropy terms
#: Gaussian Parzen weights below this are 0 (no subnormal products in the joint histogram)
_PARZEN_CUT = 1e-15
_PARZEN_LOG_CUT = math.log(_PARZEN_CUT)


def _check_sigma(sigma: Any) -> Optional[float]:
    return None if sigma is None else check_positive(sigma, "sigma")


_KERNELS = ("gaussian", "bspline")


# --------------------------------------------------------------------------- MI
def _normalise01(x: Tensor, w: Optional[Tensor]) -> Tensor:
    """Min-max normalise each (batch, channel) to [0, 1] over the selected pixels."""
    lo, hi = (t[..., None, None] for t in _masked_range(x, w))
    rng = hi - lo
    rng = torch.where(rng > 0, rng, torch.ones_like(rng))  # constant image -> all zeros
    out = (x - lo) / rng
    if w is not None:  # masked-out pixels may lie outside [0, 1]; they have weight 0
        out = torch.where(w.expand_as(x) > 0, out, torch.zeros_like(out))
    return out


def _parzen(x: Tensor, bins: int, kernel: str, sigma: Optional[float]) -> Tensor:
    """Soft bin memberships ``(N, P) -> (N, P, bins)``, each row summing to 1."""
    k, _, idx = _window_kernel(x, bins, kernel, sigma)
    return _dense(k / k.sum(dim=-1, keepdim=True), idx, bins)


def _half_width(bins: int, kernel: str, sigma: Optional[float]) -> int:
    """Bins on each side of a pixel's nearest bin centre that can have a non-zero Parzen weight
    (Gaussian: above :data:`_PARZEN_CUT`; cubic B-spline: inside its support), or ``bins``
    (every bin: the window would not be narrower)."""
    spacing = 1.0 / (bins - 1)
    if kernel == "gaussian":
        s = 0.5 * spacing if sigma is None else sigma
        reach = math.sqrt(-2.0 * _PARZEN_LOG_CUT) * s      # |u| beyond this: weight below the cut
    else:
        reach = 2.0 * (spacing if sigma is None else sigma)
    # the nearest centre is within half a bin of x: every bin with |u| < reach is within h of it
    h = int(math.floor(reach / spacing + 0.5 + 1e-6))
    return h if 2 * h + 1 < bins else bins


def _window_kernel(x: Tensor, bins: int, kernel: str, sigma: Optional[float], slope: bool = False
                   ) -> Tuple[Tensor, Optional[Tensor], Optional[Tensor]]:
    """The Parzen weights of intensities ``x (N, P)`` in ``[0, 1]`` on the window of bins that can
    be non-zero: ``(k, dk/dx or None, idx)``, each ``(N, P, w)``, ``idx`` the bins (``None``:
    the window is every bin, in order). Bins of the window outside ``[0, bins)`` have weight 0
    (their ``idx`` is clamped into the range). The same weights as on every bin: the others are
    0 (below :data:`_PARZEN_CUT`, or outside the B-spline's support)."""
    h = _half_width(bins, kernel, sigma)
    centres = torch.linspace(0.0, 1.0, bins, dtype=x.dtype, device=x.device)
    if h >= bins:
        k, dk = _kernel(x[..., None] - centres, bins, kernel, sigma, slope)
        return k, dk, None
    j = torch.round(x.detach() * (bins - 1)).to(torch.long)[..., None] + torch.arange(-h, h + 1, device=x.device)
    inside = (j >= 0) & (j < bins)
    j = j.clamp(0, bins - 1)
    k, dk = _kernel(x[..., None] - centres[j], bins, kernel, sigma, slope)
    k = k.masked_fill(~inside, 0.0)
    dk = None if dk is None else dk.masked_fill(~inside, 0.0)
    return k, dk, j


def _dense(v: Tensor, idx: Optional[Tensor], bins: int) -> Tensor:
    """Window values ``v (N, P, w)`` at bins ``idx`` (:func:`_window_kernel`) as ``(N, P, bins)``."""
    if idx is None:
        return v
    return v.new_zeros(v.shape[:-1] + (bins,)).scatter_add_(-1, idx, v)


def _kernel(u: Tensor, bins: int, kernel: str, sigma: Optional[float],
            slope: bool = False) -> Tuple[Tensor, Optional[Tensor]]:
    """The unnormalised Parzen weights ``k`` at offsets ``u = x - c`` of intensities ``x`` in
    ``[0, 1]`` from bin centres ``c`` (any shape) and, with ``slope``, their derivatives ``dk/dx``."""
    spacing = 1.0 / (bins - 1)
    if kernel == "gaussian":
        s = 0.5 * spacing if sigma is None else sigma
        k = _gauss(u, s)
        return k, (k * u * (-1.0 / s ** 2) if slope else None)
    # cubic B-spline of width 4 bins (Mattes et al.)
    h = spacing if sigma is None else sigma
    t = (u / h).abs()
    k = torch.where(t < 1.0, 2.0 / 3.0 - t ** 2 + 0.5 * t ** 3,
                    torch.where(t < 2.0, (2.0 - t).clamp_min(0.0) ** 3 / 6.0, torch.zeros_like(t)))
    if not slope:
        return k, None
    dt = torch.where(t < 1.0, -2.0 * t + 1.5 * t ** 2,
                     torch.where(t < 2.0, -0.5 * (2.0 - t).clamp_min(0.0) ** 2, torch.zeros_like(t)))
    return k, dt * torch.sign(u) / h


def _gauss(u: Tensor, s: float) -> Tensor:
    """``exp(-u^2 / (2 s^2))``, 0 where below :data:`_PARZEN_CUT`: the tails would be subnormal
    floats, whose arithmetic (here and in the joint histogram's matmul) is 10-40x slower on
    CPUs, for a change of the histogram below float32 rounding (``bins * _PARZEN_CUT`` a pixel)."""
    z = (u * u * (-0.5 / s ** 2)).clamp_min(_PARZEN_LOG_CUT)
    return torch.exp(z).masked_fill(z <= _PARZEN_LOG_CUT, 0.0)


def _entropy(p: Tensor, dims: Tuple[int, ...]) -> Tensor:
    return -(p * torch.log(p + _LOG_EPS)).sum(dim=dims)


def mi_memberships(b: Tensor, bins: int = 32, sigma: Optional[float] = None, kernel: str = "gaussian") -> Tensor:
    """The Parzen bin memberships of an unmasked image ``b: (B, C, H, W)`` exactly as
    :func:`mi_similarity` computes them for its second image, ``(B * C, H * W, bins)``: computed
    once, they can be passed back as its ``b_memberships`` (a fixed image reused across calls).

    >>> b = torch.rand(1, 1, 16, 16, generator=torch.Generator().manual_seed(2))
    >>> a = b ** 2
    >>> pb = mi_memberships(b, bins=8)
    >>> bool(mi_similarity(a, b, bins=8, b_memberships=pb) == mi_similarity(a, b, bins=8))
    True
    """
    bins = check_int(bins, "bins", lo=2)
    B, C, H, W = b.shape
    return _parzen(_normalise01(b, None).reshape(B * C, H * W), bins, check_choice(kernel, "kernel", _KERNELS),
                   _check_sigma(sigma))


def mi_similarity(a: Tensor, b: Tensor, bins: int = 32, mask: Optional[Tensor] = None,
                  sigma: Optional[float] = None, kernel: str = "gaussian",
                  channel_weights: Optional[Sequence[float]] = None,
                  b_memberships: Optional[Tensor] = None) -> Tensor:
    """Parzen-window mutual information ``H(a) + H(b) - H(a, b)`` in nats, ``(B,)``.

    Intensities are min-max normalised to ``[0, 1]`` per batch item and channel
    (over the masked pixels), then softly assigned to ``bins`` bins centred at
    ``k / (bins - 1)`` with a Gaussian kernel (``sigma`` in normalised
    intensity units, default half the bin spacing) or a cubic B-spline kernel
    (Mattes-style; ``sigma`` is then its scale, default one bin spacing).  The
    (weighted) joint histogram is a batched matrix product, so MI is
    differentiable w.r.t. both images.  Memory is ``O(B * C * H * W * bins)``.
    MI is invariant to any increasing or decreasing affine intensity change;
    a constant image gives MI = 0. Channels are averaged (or weighted by
    ``channel_weights``). ``b_memberships``: ``b``'s memberships from :func:`mi_memberships`
    (the caller vouches that they are ``b``'s where ``mask > 0``, under the normalisation over
    those pixels; rows of weight 0 add nothing to the joint histogram).

    >>> a = torch.rand(1, 1, 16, 16, generator=torch.Generator().manual_seed(2))
    >>> bool(torch.isclose(mi_similarity(a, 1 - a, bins=8), mi_similarity(a, a, bins=8), rtol=1e-6))  # float32
    True
    >>> abs(float(mi_similarity(a, torch.zeros(16, 16), bins=8))) < 1e-5  # float32 rounding
    True
    """
    bins = check_int(bins, "bins", lo=2)
    sigma = _check_sigma(sigma)
    kernel = check_choice(kernel, "kernel", _KERNELS)
    a, b, w = _prepare(a, b, mask)
    return _mi_core(a, b, w, bins, sigma, kernel, channel_weights, b_memberships)


def _mi_core(a: Tensor, b: Tensor, w: Optional[Tensor], bins: int = 32, sigma: Optional[float] = None,
             kernel: str = "gaussian", channel_weights: Optional[Sequence[float]] = None,
             b_memberships: Optional[Tensor] = None) -> Tensor:
    """:func:`mi_similarity` of checked inputs (``a, b (B, C, H, W)`` of one dtype and device,
    ``w`` ``None`` or non-negative weights broadcastable to them with a positive sum)."""
    B, C, H, W = a.shape
    n = B * C
    pb = _parzen(_normalise01(b, w).reshape(n, H * W), bins, kernel, sigma) if b_memberships is None else b_memberships
    if w is None:
        pw = torch.full((n, H * W), 1.0 / (H * W), dtype=a.dtype, device=a.device)
    else:
        wf = w.expand(B, C, H, W).reshape(n, H * W)
        pw = wf / wf.sum(dim=1, keepdim=True)
    if torch.is_grad_enabled() and a.requires_grad and not (pb.requires_grad or pw.requires_grad):
        # the common case (a moving image against a fixed one): the closed-form gradient
        sel = None if w is None else (w.detach() > 0).expand(B, C, H, W).reshape(n, H * W)
        mi = _MI.apply(a.reshape(n, H * W), pb, pw, sel, bins, kernel, sigma)
    else:
        pa = _parzen(_normalise01(a, w).reshape(n, H * W), bins, kernel, sigma)
        mi = _mi_of(pa, pb, pw)[0]
    return _channel_mean(mi.reshape(B, C), channel_weights)


def _mi_of(pa: Tensor, pb: Tensor, pw: Tensor) -> Tuple[Tensor, Tensor, Tensor, Tensor]:
    """MI ``(n,)`` of memberships ``pa, pb (n, P, bins)`` with pixel weights ``pw (n, P)`` (rows
    summing to 1), and the joint histogram ``(n, bins, bins)`` with its two marginals."""
    joint = torch.bmm((pa * pw[..., None]).transpose(1, 2), pb)  # (n, bins, bins), sums to 1
    ma, mb = joint.sum(dim=2), joint.sum(dim=1)
    return _entropy(ma, (1,)) + _entropy(mb, (1,)) - _entropy(joint, (1, 2)), joint, ma, mb


def _dentropy(p: Tensor) -> Tensor:
    """``d/dp`` of the summands of :func:`_entropy`."""
    return -(torch.log(p + _LOG_EPS) + p / (p + _LOG_EPS))


class _MI(torch.autograd.Function):
    """MI ``(n,)`` of intensities ``a (n, P)`` against fixed memberships ``pb (n, P, bins)`` with
    fixed pixel weights ``pw (n, P)`` (the forward of :func:`mi_similarity`: min-max
    normalisation over the pixels ``sel``, Parzen memberships, joint histogram, entropies), with
    the gradient for ``a`` in closed form: with ``G = dMI/dJ`` (``dH(m_a)_j + dH(m_b)_l -
    dH(J)_jl``), ``dMI/dP_ij = pw_i (pb G^T)_ij``, through the row normalisation ``P = k / S``:
    ``dMI/dx_i = (sum_j g_ij k'_ij - (sum_j g_ij P_ij)(sum_j k'_ij)) / S_i``, and through
    ``x = (a - lo) / (hi - lo)`` including the extremes. First order only."""

    @staticmethod
    def forward(ctx: Any, a: Tensor, pb: Tensor, pw: Tensor, sel: Optional[Tensor], bins: int, kernel: str,
                sigma: Optional[float]) -> Tensor:
        lo, hi = (t[:, 0] for t in _masked_range(a[:, None, None], None if sel is None else sel[:, None, None]))
        span = hi - lo
        rng = torch.where(span > 0, span, torch.ones_like(span))
        x = (a - lo[:, None]) / rng[:, None]
        if sel is not None:
            x = torch.where(sel, x, torch.zeros_like(x))
        k, dk, idx = _window_kernel(x, bins, kernel, sigma, slope=True)   # (n, P, w): the bins that can be > 0
        S = k.sum(dim=-1, keepdim=True)
        P = k / S
        mi, joint, ma, mb = _mi_of(_dense(P, idx, bins), pb, pw)
        ctx.save_for_backward(a, x, dk, S, P, joint, ma, mb, pb, pw, sel if sel is not None else a.new_zeros(()),
                              lo, hi, span, rng, idx if idx is not None else a.new_zeros((), dtype=torch.long))
        ctx.sel_none, ctx.idx_none = sel is None, idx is None
        return mi

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx: Any, g: Tensor):
        a, x, dk, S, P, joint, ma, mb, pb, pw, sel, lo, hi, span, rng, idx = ctx.saved_tensors
        sel = None if ctx.sel_none else sel
        G = g[:, None, None] * (_dentropy(ma)[:, :, None] + _dentropy(mb)[:, None, :] - _dentropy(joint))
        gP = torch.bmm(pb, G.transpose(1, 2))                                   # (n, P, bins)
        gP = pw[..., None] * (gP if ctx.idx_none else gP.gather(-1, idx))       # on the window
        gx = ((gP * dk).sum(-1) - (gP * P).sum(-1) * dk.sum(-1)) / S[..., 0]    # (n, P)
        if sel is not None:
            gx = torch.where(sel, gx, torch.zeros_like(gx))
        ga = gx / rng[:, None]
        # through lo and hi (x = (a - lo) / (hi - lo); a constant row keeps the range 1: x = a - lo);
        # the pixels off the selection have gx = 0
        live = span > 0
        ghi = torch.where(live, -(gx * x).sum(dim=1) / rng, torch.zeros_like(rng))
        glo = torch.where(live, (gx * (x - 1.0)).sum(dim=1) / rng, -gx.sum(dim=1))
        ga = ga + ghi[:, None] * _extreme_split(a, sel, hi) + glo[:, None] * _extreme_split(a, sel, lo)
        return ga, None, None, None, None, None, None



def mutual_information(a: Tensor, b: Tensor, bins: int = 32, mask: Optional[Tensor] = None,
                       sigma: Optional[float] = None, kernel: str = "gaussian",
                       channel_weights: Optional[Sequence[float]] = None,
                       b_memberships: Optional[Tensor] = None) -> Tensor:
    """MI loss ``-MI`` (nats) per batch item, ``(B,)``: smaller is better.
    See :func:`mi_similarity`.

    >>> a = torch.rand(1, 1, 16, 16, generator=torch.Generator().manual_seed(2))
    >>> bool(mutual_information(a, a, bins=8, kernel="bspline") < 0)
    True
    """
    return -mi_similarity(a, b, bins=bins, mask=mask, sigma=sigma, kernel=kernel,
                          channel_weights=channel_weights, b_memberships=b_memberships)


def _mi_unchecked(a: Tensor, b: Tensor, bins: int = 32, mask: Optional[Tensor] = None,
                  sigma: Optional[float] = None, kernel: str = "gaussian",
                  channel_weights: Optional[Sequence[float]] = None,
                  b_memberships: Optional[Tensor] = None) -> Tensor:
    """:func:`mutual_information` without the input checks (see :func:`torchppm.metrics.unchecked`)."""
    return -_mi_core(a, b, mask, bins, sigma, kernel, channel_weights, b_memberships)
