"""Tests for torchppm.metrics: values, invariances, gradients, masks, errors."""
from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from torchppm.metrics import (
    NCC,
    SSD,
    LocalNCC,
    MutualInformation,
    get_metric,
    lncc,
    lncc_similarity,
    mi_similarity,
    mutual_information,
    ncc,
    ncc_similarity,
    ssd,
)


def _smooth_image(seed: int = 0, size: int = 64, blur: int = 5, dtype=torch.float64) -> torch.Tensor:
    """Blurred noise rescaled to [0, 1], shape (1, 1, size, size)."""
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(1, 1, size + blur - 1, size + blur - 1, generator=g, dtype=dtype)
    x = F.avg_pool2d(x, blur, stride=1)
    return (x - x.min()) / (x.max() - x.min())


@pytest.fixture
def img() -> torch.Tensor:
    return _smooth_image()


@pytest.fixture
def noise() -> torch.Tensor:
    g = torch.Generator().manual_seed(1)
    return torch.rand(2, 3, 32, 32, generator=g, dtype=torch.float64)


# ----------------------------------------------------------------------------- values
def test_identical_images_zero_loss(noise):
    assert torch.equal(ssd(noise, noise), torch.zeros(2, dtype=torch.float64))
    torch.testing.assert_close(ncc(noise, noise), torch.zeros(2, dtype=torch.float64),
                               atol=1e-6, rtol=0)
    torch.testing.assert_close(lncc(noise, noise, window=5), torch.zeros(2, dtype=torch.float64),
                               atol=1e-3, rtol=0)
    assert ssd(noise, noise).shape == (2,)
    assert ncc(noise, noise).dtype == torch.float64


def test_ssd_value():
    a = torch.zeros(1, 1, 4, 4)
    b = torch.full((1, 1, 4, 4), 2.0)
    assert ssd(a, b).item() == pytest.approx(4.0)
    b[..., :2, :] = 0.0
    assert ssd(a, b).item() == pytest.approx(2.0)


def test_rank_promotion(noise):
    a, b = noise[0, 0], noise[1, 0]
    for fn in (ssd, ncc, lncc, mutual_information):
        v2 = fn(a, b)
        v3 = fn(a[None], b[None])
        v4 = fn(a[None, None], b[None, None])
        assert v2.shape == v3.shape == v4.shape == (1,)
        torch.testing.assert_close(v2, v4)
        torch.testing.assert_close(v3, v4)


def test_ncc_affine_intensity_invariance(img):
    g = torch.Generator().manual_seed(2)
    b = (img + 0.3 * torch.rand(img.shape, generator=g, dtype=img.dtype)).clamp(0, 1)
    base = ncc(img, b)
    assert 0.01 < base.item() < 0.5
    for s, t in [(2.0, 1.0), (0.5, -3.0), (10.0, 0.0)]:
        torch.testing.assert_close(ncc(s * img + t, b), base, atol=1e-6, rtol=0)
        torch.testing.assert_close(ncc(img, s * b + t), base, atol=1e-6, rtol=0)
    torch.testing.assert_close(ncc(img, 3.0 * img + 2.0), torch.zeros(1, dtype=img.dtype),
                               atol=1e-6, rtol=0)


def test_ncc_inverted_is_maximal(img):
    torch.testing.assert_close(ncc(img, 1.0 - img), torch.full((1,), 2.0, dtype=img.dtype),
                               atol=1e-6, rtol=0)
    torch.testing.assert_close(ncc_similarity(img, -img), torch.full((1,), -1.0, dtype=img.dtype),
                               atol=1e-6, rtol=0)
    torch.testing.assert_close(lncc(img, 1.0 - img, window=7),
                               torch.full((1,), 2.0, dtype=img.dtype), atol=1e-2, rtol=0)


def test_ncc_constant_image_no_nan(img):
    c = torch.full_like(img, 0.7)
    for fn in (ncc, lncc, mutual_information):
        c1 = c.clone().requires_grad_(True)
        v = fn(c1, img)
        assert torch.isfinite(v).all()
        v.sum().backward()
        assert torch.isfinite(c1.grad).all()
    assert ncc(c, img).item() == pytest.approx(1.0, abs=1e-12)
    assert lncc(c, c).item() == pytest.approx(1.0, abs=1e-12)
    assert mi_similarity(c, img).item() == pytest.approx(0.0, abs=1e-9)


def test_ncc_float32(img):
    a = img.float()
    assert ncc(a, a).dtype == torch.float32
    assert ncc(a, a).item() == pytest.approx(0.0, abs=1e-5)
    assert lncc(a, a).item() == pytest.approx(lncc(img, img).item(), abs=1e-4)


def test_lncc_identical_near_zero_and_shift_worse(img):
    same = lncc(img, img, window=9).item()
    assert 0.0 <= same < 2e-3
    shifted = torch.roll(img, shifts=(3, 3), dims=(2, 3))
    assert lncc(img, shifted, window=9).item() > 0.3
    # window larger than the image still works
    assert lncc(img, img, window=(101, 3)).item() < 2e-3


def test_lncc_similarity_consistent(noise):
    torch.testing.assert_close(1.0 - lncc_similarity(noise, noise.flip(-1), window=3),
                               lncc(noise, noise.flip(-1), window=3))


def test_mi_aligned_vs_shifted(img):
    shifted = torch.roll(img, shifts=(8, 8), dims=(2, 3))
    aligned = mutual_information(img, img).item()
    mis = mutual_information(img, shifted).item()
    assert aligned < -1.0            # MI(img, img) = H(img) > 1 nat for 32 bins
    assert mis > -0.5                # misaligned: little shared information
    assert aligned < mis - 0.5
    assert mi_similarity(img, img).item() == pytest.approx(-aligned)


@pytest.mark.parametrize("kernel", ["gaussian", "bspline"])
def test_mi_inverted_equals_identical(img, kernel):
    shifted = torch.roll(img, shifts=(8, 8), dims=(2, 3))
    same = mutual_information(img, img, kernel=kernel).item()
    inv = mutual_information(img, 1.0 - img, kernel=kernel).item()
    mis = mutual_information(img, shifted, kernel=kernel).item()
    assert inv == pytest.approx(same, abs=1e-9)
    assert inv < mis - 0.5
    # NCC, by contrast, calls the inverted pair the worst possible match
    assert ncc(img, 1.0 - img).item() > 1.99


def test_mi_affine_intensity_invariance(img):
    shifted = torch.roll(img, shifts=(2, 1), dims=(2, 3))
    base = mutual_information(img, shifted, bins=16).item()
    assert mutual_information(5.0 * img - 2.0, shifted, bins=16).item() == pytest.approx(base, abs=1e-9)


def test_mi_bins_and_sigma(img):
    coarse = mi_similarity(img, img, bins=8).item()
    fine = mi_similarity(img, img, bins=64).item()
    assert 0 < coarse < fine <= np.log(64)
    wide = mi_similarity(img, img, bins=32, sigma=0.2).item()
    assert wide < mi_similarity(img, img, bins=32).item()


def test_batch_items_independent(noise):
    for fn in (ssd, ncc, lncc, mutual_information):
        full = fn(noise, noise.flip(-2))
        one = fn(noise[1:], noise[1:].flip(-2))
        torch.testing.assert_close(full[1:], one)


# ----------------------------------------------------------------------------- gradients
def _small(seed: int, shape=(1, 1, 5, 6)) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.rand(shape, generator=g, dtype=torch.float64)


@pytest.mark.parametrize("name,kwargs", [
    ("ssd", {}),
    ("ncc", {}),
    ("lncc", {"window": 3}),
    ("mi", {"bins": 6}),
    ("mi", {"bins": 6, "kernel": "bspline"}),
])
def test_gradcheck(name, kwargs):
    fn = get_metric(name)
    a = _small(10).requires_grad_(True)
    b = _small(11).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda x: fn(x, b.detach(), **kwargs), (a,), eps=1e-6, atol=1e-5)
    assert torch.autograd.gradcheck(lambda y: fn(a.detach(), y, **kwargs), (b,), eps=1e-6, atol=1e-5)


@pytest.mark.parametrize("name,kwargs", [("ncc", {}), ("lncc", {"window": 3}), ("mi", {"bins": 5})])
def test_gradcheck_masked_multichannel(name, kwargs):
    fn = get_metric(name)
    a = _small(12, (2, 2, 4, 5)).requires_grad_(True)
    b = _small(13, (2, 2, 4, 5))
    mask = torch.ones(2, 1, 4, 5, dtype=torch.float64)
    mask[0, :, :2] = 0.0
    mask[1, :, :, 3:] = 0.5
    assert torch.autograd.gradcheck(lambda x: fn(x, b, mask=mask, **kwargs), (a,),
                                    eps=1e-6, atol=1e-5)


# ----------------------------------------------------------------------------- masks
@pytest.mark.parametrize("name", ["ssd", "ncc", "lncc", "mi"])
def test_mask_ignores_masked_out_region(img, name):
    fn = get_metric(name)
    g = torch.Generator().manual_seed(3)
    b = img.clone()
    b[..., :, 40:] = torch.rand(b[..., :, 40:].shape, generator=g, dtype=img.dtype) * 5.0 - 2.0
    mask = torch.zeros(64, 64, dtype=torch.bool)
    mask[:, :40] = True
    masked = fn(img, b, mask=mask)
    ref = fn(img[..., :, :40], img[..., :, :40])  # same as comparing the kept region only
    torch.testing.assert_close(masked, ref, atol=1e-9, rtol=0)
    # and the unmasked comparison does see the difference
    assert fn(img, b).item() > masked.item() + 1e-3


def test_mask_forms_equivalent(noise):
    m2 = torch.rand(32, 32, generator=torch.Generator().manual_seed(4), dtype=torch.float64)
    b = noise.flip(-1)
    for fn in (ssd, ncc, lncc, mutual_information):
        v2 = fn(noise, b, mask=m2)
        v3 = fn(noise, b, mask=m2.expand(2, 32, 32))
        v4 = fn(noise, b, mask=m2.expand(2, 1, 32, 32))
        vn = fn(noise, b, mask=m2.numpy())
        torch.testing.assert_close(v2, v3)
        torch.testing.assert_close(v2, v4)
        torch.testing.assert_close(v2, vn)


def test_weighted_ssd_value():
    a = torch.zeros(1, 1, 2, 2, dtype=torch.float64)
    b = torch.tensor([[[[1.0, 2.0], [3.0, 4.0]]]], dtype=torch.float64)
    w = torch.tensor([[1.0, 0.0], [0.0, 3.0]], dtype=torch.float64)
    assert ssd(a, b, mask=w).item() == pytest.approx((1.0 + 3.0 * 16.0) / 4.0)


# ----------------------------------------------------------------------------- modules, registry
def test_modules_match_functionals(noise):
    b = noise.flip(-1)
    torch.testing.assert_close(SSD()(noise, b), ssd(noise, b).mean())
    torch.testing.assert_close(NCC(reduction="none")(noise, b), ncc(noise, b))
    torch.testing.assert_close(LocalNCC(window=5, reduction="sum")(noise, b),
                               lncc(noise, b, window=5).sum())
    torch.testing.assert_close(MutualInformation(bins=16)(noise, b),
                               mutual_information(noise, b, bins=16).mean())
    assert "window=(5, 5)" in repr(LocalNCC(window=5))


def test_get_metric():
    assert get_metric("ssd") is ssd
    assert get_metric("NCC") is ncc
    assert get_metric("lncc") is lncc
    assert get_metric("mi") is mutual_information
    with pytest.raises(ValueError, match="name"):
        get_metric("cc")
    with pytest.raises(TypeError, match="name"):
        get_metric(3)  # type: ignore[arg-type]


# ----------------------------------------------------------------------------- errors
def test_bad_inputs(noise):
    a = noise
    with pytest.raises(ValueError, match="a, b"):
        ssd(a, a[..., :-1])
    with pytest.raises(ValueError, match="a:"):
        ncc(a[None], a[None])
    bad = a.clone()
    bad[0, 0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="b:"):
        ncc(a, bad)
    bad[0, 0, 0, 0] = float("inf")
    with pytest.raises(ValueError, match="a:"):
        lncc(bad, a)
    with pytest.raises(ValueError, match="window"):
        lncc(a, a, window=4)
    with pytest.raises(ValueError, match="window"):
        lncc(a, a, window=0)
    with pytest.raises(ValueError, match="window"):
        LocalNCC(window=(3, -1))
    with pytest.raises(ValueError, match="bins"):
        mutual_information(a, a, bins=1)
    with pytest.raises(ValueError, match="sigma"):
        mutual_information(a, a, sigma=0.0)
    with pytest.raises(ValueError, match="kernel"):
        mutual_information(a, a, kernel="box")
    with pytest.raises(ValueError, match="eps"):
        ncc(a, a, eps=0.0)
    with pytest.raises(ValueError, match="mask"):
        ssd(a, a, mask=torch.ones(31, 32))
    with pytest.raises(ValueError, match="mask"):
        ssd(a, a, mask=torch.zeros(32, 32))
    with pytest.raises(ValueError, match="mask"):
        ssd(a, a, mask=-torch.ones(32, 32))
    with pytest.raises(ValueError, match="reduction"):
        SSD(reduction="max")
    # wrong types raise TypeError (torchppm._checks)
    with pytest.raises(TypeError, match="eps"):
        ncc(a, a, eps="small")
    with pytest.raises(TypeError, match="bins"):
        mutual_information(a, a, bins=8.0)
    with pytest.raises(TypeError, match="kernel"):
        MutualInformation(kernel=None)
    with pytest.raises(TypeError, match="window"):
        lncc(a, a, window=5.0)
    with pytest.raises(TypeError, match="sigma"):
        mutual_information(a, a, sigma="wide")


# --------------------------------------------------------------------------- intensity scale, channels
@pytest.mark.parametrize("name", ["ncc", "lncc", "mi"])
def test_invariant_to_a_global_intensity_scale_and_offset(name):
    from torchppm.metrics import get_metric

    g = torch.Generator().manual_seed(7)
    a = torch.rand(2, 1, 20, 20, generator=g, dtype=torch.float64)
    b = 0.6 * a + 0.4 * torch.rand(2, 1, 20, 20, generator=g, dtype=torch.float64)
    fn = get_metric(name)
    ref = fn(a, b)
    for s, t in ((16.0, 0.0), (1000.0, 3.0), (1e-3, -2.0)):
        assert torch.allclose(fn(s * a + t, s * b + t), ref, atol=1e-9, rtol=0), (name, s)


def test_lncc_flat_windows_relative_eps():
    from torchppm.metrics import lncc_similarity

    a = torch.zeros(1, 1, 16, 16, dtype=torch.float64)
    a[..., 8:, :] = 1.0  # flat windows away from the edge
    for s in (1.0, 1e-3, 1e3):
        assert float(lncc_similarity(s * a, s * a, window=5)) == pytest.approx(
            float(lncc_similarity(a, a, window=5)), abs=1e-9)


def test_channel_weights_metrics():
    from torchppm.metrics import get_metric

    g = torch.Generator().manual_seed(8)
    a = torch.rand(1, 3, 12, 12, generator=g, dtype=torch.float64)
    b = torch.rand(1, 3, 12, 12, generator=g, dtype=torch.float64)
    for name in ("ssd", "ncc", "lncc", "mi"):
        fn = get_metric(name)
        w = fn(a, b, channel_weights=[0.0, 2.0, 0.0])
        assert torch.allclose(w, fn(a[:, 1:2], b[:, 1:2]), atol=1e-12), name
        assert torch.allclose(fn(a, b, channel_weights=[1, 1, 1]), fn(a, b), atol=1e-12), name
    with pytest.raises(ValueError, match="channel_weights"):
        get_metric("ncc")(a, b, channel_weights=[1.0, 1.0])
    with pytest.raises(ValueError, match="channel_weights"):
        get_metric("ncc")(a, b, channel_weights=[0.0, 0.0, 0.0])
    with pytest.raises(TypeError, match="channel_weights"):
        get_metric("ncc")(a, b, channel_weights="rgb")


# --------------------------------------------------------------------------- NCC's closed-form gradient
def _ncc_by_autograd(a, b, w, eps):
    """The statistics of ncc_similarity written out, differentiated by autograd (the reference)."""
    from torchppm.metrics._common import _TINY, _range2, _wmean

    ws = None if w is None else w.expand_as(a).sum(dim=(-2, -1))
    da, db = a - _wmean(a, w, ws)[..., None, None], b - _wmean(b, w, ws)[..., None, None]
    va = _wmean(da * da, w, ws) + eps * _range2(a, w) + _TINY
    vb = _wmean(db * db, w, ws) + eps * _range2(b, w) + _TINY
    return _wmean(da * db, w, ws) / torch.sqrt(va * vb)


@pytest.mark.parametrize("weights", ["none", "positive", "with_zeros"])
@pytest.mark.parametrize("eps", [1e-8, 0.3])
@pytest.mark.parametrize("ties", [False, True])
def test_ncc_gradient_matches_autograd_and_finite_differences(weights, eps, ties):
    """The closed-form gradient, range term included: with ``ties``, several pixels share each
    image's max and min (saturated images; the range's gradient is split between them, as
    autograd's amax / amin split it), one of them at a zero weight."""
    from torchppm.metrics.ssd_ncc import _NCC

    g = torch.Generator().manual_seed(7)
    a = torch.rand(2, 3, 7, 6, dtype=torch.float64, generator=g)
    b = torch.rand(2, 3, 7, 6, dtype=torch.float64, generator=g)
    if ties:
        for x in (a, b):
            x[..., 1, 2:5], x[..., 0, 0], x[..., 4, 1:3] = 1.5, 1.5, -0.5
    a.requires_grad_(True), b.requires_grad_(True)
    w = None
    if weights != "none":
        w = torch.rand(2, 1, 7, 6, dtype=torch.float64, generator=g) + 0.1
        if weights == "with_zeros":
            w[:, :, :2] = 0.0
        w.requires_grad_(True)
    ins = [a, b] + ([w] if w is not None else [])
    r, r0 = _NCC.apply(a, b, w, eps), _ncc_by_autograd(a, b, w, eps)
    torch.testing.assert_close(r, r0, rtol=0, atol=1e-15)
    up = torch.randn(r.shape, dtype=torch.float64, generator=g)
    for x, y in zip(torch.autograd.grad(r, ins, up), torch.autograd.grad(r0, ins, up)):
        torch.testing.assert_close(x, y, rtol=0, atol=1e-13)
    if weights != "with_zeros" and not ties:  # at w = 0 or at ties the range is not differentiable
        assert torch.autograd.gradcheck(lambda *t: _NCC.apply(t[0], t[1], t[2] if len(t) > 2 else None, eps),
                                        tuple(ins), eps=1e-6, atol=1e-7)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_ncc_of_a_constant_image_with_zero_weights_has_a_finite_gradient(dtype):
    """A constant image on the pixels of positive weight: NCC 0 and a finite gradient (its range's
    extremes are attained at selected pixels, however the weighted mean rounds: a deviation of
    -4e-16 at every selected pixel once put the max at the fill value of the unselected ones, the
    tie count at 0 and NaN into the gradient)."""
    from torchppm.metrics.ssd_ncc import _NCC

    g = torch.Generator().manual_seed(3)
    for k in range(24):
        a = torch.full((1, 1, 9, 8), 0.5 + 0.37 * k, dtype=dtype)
        a[..., :3] = torch.rand(9, 3, generator=g, dtype=dtype)        # varies where the weight is 0
        b = torch.rand(1, 1, 9, 8, generator=g, dtype=dtype)
        w = torch.rand(1, 1, 9, 8, generator=g, dtype=dtype) + 0.1
        w[..., :3] = 0.0
        a.requires_grad_(True)
        r = _NCC.apply(a, b, w, 1e-8)
        (ga,) = torch.autograd.grad(r.sum(), a)
        assert bool(torch.isfinite(ga).all()) and float(r.abs().max()) < 1e-3, k


def test_ncc_second_derivative_raises_instead_of_being_wrong():
    a = torch.rand(1, 1, 6, 6, dtype=torch.float64, generator=torch.Generator().manual_seed(1)).requires_grad_(True)
    b = torch.rand(1, 1, 6, 6, dtype=torch.float64, generator=torch.Generator().manual_seed(2))
    (ga,) = torch.autograd.grad(ncc(a, b).sum(), a, create_graph=True)
    with pytest.raises(RuntimeError):
        torch.autograd.grad(ga.sum(), a)


# --------------------------------------------------------------------------- MI's closed-form gradient
@pytest.mark.parametrize("kernel", ["gaussian", "bspline"])
@pytest.mark.parametrize("weights", ["none", "with_zeros"])
@pytest.mark.parametrize("constant_item", [False, True])
@pytest.mark.parametrize("bins", [8, 32])
def test_mi_gradient_matches_autograd_and_finite_differences(kernel, weights, constant_item, bins):
    """mi_similarity's closed-form gradient (a moving image against fixed memberships) equals
    autograd's through the same forward, and finite differences (8 bins: the kernel on every
    bin; 32: on the window of bins around each pixel's)."""
    from torchppm.metrics import mi as M

    g = torch.Generator().manual_seed(11)
    B, C, H, W = 2, 1, 9, 8
    a = torch.rand(B, C, H, W, dtype=torch.float64, generator=g)
    if constant_item:
        a[1] = 0.3
    a.requires_grad_(True)
    b = torch.rand(B, C, H, W, dtype=torch.float64, generator=g)
    w = None
    if weights == "with_zeros":
        w = torch.rand(B, 1, H, W, dtype=torch.float64, generator=g) + 0.1
        w[:, :, :2] = 0.0
    n = B * C
    pb = M._parzen(M._normalise01(b, w).reshape(n, H * W), bins, kernel, None)
    pw = (torch.full((n, H * W), 1.0 / (H * W), dtype=torch.float64) if w is None
          else (w.expand(B, C, H, W).reshape(n, H * W) / w.expand(B, C, H, W).reshape(n, H * W).sum(1, keepdim=True)))
    sel = None if w is None else (w > 0).expand(B, C, H, W).reshape(n, H * W)
    r = M._MI.apply(a.reshape(n, H * W), pb, pw, sel, bins, kernel, None)
    r0 = M._mi_of(M._parzen(M._normalise01(a, w).reshape(n, H * W), bins, kernel, None), pb, pw)[0]
    torch.testing.assert_close(r, r0, rtol=0, atol=1e-15)
    up = torch.randn(n, dtype=torch.float64, generator=g)
    torch.testing.assert_close(torch.autograd.grad(r, a, up)[0], torch.autograd.grad(r0, a, up)[0], rtol=0, atol=1e-14)
    if not constant_item:   # a constant item's min = max: not differentiable there
        assert torch.autograd.gradcheck(lambda t: M._MI.apply(t.reshape(n, H * W), pb, pw, sel, bins, kernel, None),
                                        (a,), eps=1e-7, atol=1e-6)
    # the public function takes this path, and the same numbers as the autograd one
    (ga,) = torch.autograd.grad(mi_similarity(a, b, bins=bins, mask=w, kernel=kernel).sum(), a)
    (gb,) = torch.autograd.grad(mi_similarity(a, b.requires_grad_(True), bins=bins, mask=w, kernel=kernel).sum(), a)
    torch.testing.assert_close(ga, gb, rtol=0, atol=1e-14)   # (b requiring a gradient: autograd path)


@pytest.mark.parametrize("kernel,sigma", [("gaussian", None), ("gaussian", 0.02), ("gaussian", 0.2),
                                          ("bspline", None), ("bspline", 0.05)])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_windowed_parzen_memberships_equal_every_bin(kernel, sigma, dtype):
    # the weights on the window of bins around each pixel's nearest centre are the weights on
    # every bin: the others are below the Gaussian's cut or outside the B-spline's support
    from torchppm.metrics import mi as M

    g = torch.Generator().manual_seed(5)
    x = torch.rand(2, 500, generator=g, dtype=torch.float64).to(dtype)
    x[0, :6] = torch.tensor([0.0, 1.0, 0.5, 1 / 62, 31 / 62, 0.999999], dtype=dtype)  # ends and centres
    for bins in (16, 32, 64):
        centres = torch.linspace(0.0, 1.0, bins, dtype=dtype)
        k = M._kernel(x[..., None] - centres, bins, kernel, sigma)[0]
        ref = k / k.sum(-1, keepdim=True)
        got = M._parzen(x, bins, kernel, sigma)
        assert got.shape == ref.shape
        torch.testing.assert_close(got, ref, rtol=0, atol=1e-6 if dtype == torch.float32 else 1e-14)
    # the window is narrower than every bin for the defaults
    assert M._half_width(32, "gaussian", None) == 4 and M._half_width(32, "bspline", None) == 2
    assert M._half_width(8, "gaussian", None) == 8   # 9 bins would not be narrower than 8
