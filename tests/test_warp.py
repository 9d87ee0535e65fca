"""Tests for torchppm.warp: exact identity, integer shifts, kornia remap, bilinear reference, errors."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from kornia.geometry.transform import remap
from scipy.ndimage import map_coordinates

from torchppm.bases import BSplineBasis
from torchppm.domain import Domain
from torchppm.mapping import PlanarMap
from torchppm.warp import ALIGN_CORNERS, remap_fields, sampling_grid, warp_image

DT = torch.float64
SHAPES = [(37, 53), (53, 37), (32, 32), (2, 9)]


def _gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _identity(H: int, W: int, B: int = 1) -> PlanarMap:
    return PlanarMap(BSplineBasis(Domain.from_shape(H, W), 5), batch_size=B)


def _translation(H: int, W: int, tx: float, ty: float) -> PlanarMap:
    dom = Domain.from_shape(H, W)
    s = dom.scale
    return PlanarMap(BSplineBasis(dom, 5), affine=torch.tensor([[1.0, 0.0, tx / s], [0.0, 1.0, ty / s]], dtype=DT))


def _deformed(H: int, W: int, B: int = 1, seed: int = 0) -> PlanarMap:
    """A smooth map that stays inside the image (so every padding mode agrees)."""
    g = _gen(seed)
    basis = BSplineBasis(Domain.from_shape(H, W), (7, 6))
    C = 0.01 * torch.randn(B, basis.n, 2, generator=g, dtype=DT)
    xm, ym = basis.domain.extent
    # shrink towards the centre by 10 % so that f(domain) is well inside the image
    A = torch.tensor([[0.9, 0.0, 0.05 * xm], [0.0, 0.9, 0.05 * ym]], dtype=DT).expand(B, 2, 3)
    return PlanarMap(basis, C, A)


# ---------------------------------------------------------------------------- identity is exact
@pytest.mark.parametrize("H,W", SHAPES)
def test_identity_exact_all_layouts(H, W):
    g = _gen(H * W)
    m = _identity(H, W)
    img2 = torch.rand(H, W, generator=g)
    img3 = torch.rand(3, H, W, generator=g)
    img4 = torch.rand(1, 2, H, W, generator=g)
    out2, out3, out4 = warp_image(img2, m), warp_image(img3, m), warp_image(img4, m)
    assert out2.shape == (1, 1, H, W) and out3.shape == (1, 3, H, W) and out4.shape == (1, 2, H, W)
    assert out2.dtype == torch.float32
    assert torch.equal(out2[0, 0], img2)
    assert torch.equal(out3[0], img3)
    assert torch.equal(out4, img4)
    # nearest mode too
    assert torch.equal(warp_image(img3, m, mode="nearest")[0], img3)


def test_identity_exact_batches_and_uint8():
    H, W = 37, 53
    g = _gen(1)
    imgs = torch.rand(3, 2, H, W, generator=g)
    # one map for a batch of images (each image warped by it)
    assert torch.equal(warp_image(imgs, _identity(H, W, B=1)), imgs)
    # a batch of maps for one image, and B maps for B images
    out = warp_image(imgs[:1], _identity(H, W, B=4))
    assert out.shape == (4, 2, H, W) and all(torch.equal(out[i], imgs[0]) for i in range(4))
    assert torch.equal(warp_image(imgs, _identity(H, W, B=3)), imgs)
    u8 = (torch.rand(H, W, generator=g) * 255).to(torch.uint8)
    out = warp_image(u8, _identity(H, W))
    assert out.dtype == torch.float32
    torch.testing.assert_close(out[0, 0], u8.float(), rtol=0, atol=255 * 1e-12)


def test_identity_error_next_to_zero_pixels_is_rounding_only():
    """Known limit: grid_sample unnormalizes ``(g + 1) * (W - 1) / 2`` in floating point, which
    is not an exact integer for about a quarter of the pixel centres, so a zero pixel next to a
    bright one comes back as ~1e-13 instead of 0. The error is bounded by rounding x contrast."""
    H, W = 37, 53
    img = torch.zeros(1, H, W)
    img[:, ::2, ::3] = 255.0
    out = warp_image(img, _identity(H, W)).detach()[0]
    err = float((out - img).abs().max())
    assert err <= 255.0 * 1e-13
    assert torch.equal(out.round(), img)


def test_identity_float64_image():
    m = _identity(37, 53)
    img = torch.rand(2, 37, 53, generator=_gen(2), dtype=DT)
    out = warp_image(img, m)
    assert out.dtype == DT
    torch.testing.assert_close(out[0], img, rtol=0, atol=1e-13)


def test_identity_upsampling_hits_original_pixels():
    """At (2H-1, 2W-1) every other output pixel is an original pixel centre."""
    H, W = 17, 23
    img = torch.rand(1, H, W, generator=_gen(3))
    out = warp_image(img, _identity(H, W), shape=(2 * H - 1, 2 * W - 1))
    assert out.shape == (1, 1, 2 * H - 1, 2 * W - 1)
    assert torch.equal(out[0, :, ::2, ::2], img)
    torch.testing.assert_close(out[0, :, ::2, 1::2], (img[:, :, :-1] + img[:, :, 1:]) / 2, rtol=0, atol=1e-6)


# ---------------------------------------------------------------------------- translations
@pytest.mark.parametrize("tx,ty", [(3, -2), (-5, 4), (0, 7), (1, 0)])
@pytest.mark.parametrize("H,W", [(37, 53), (53, 37)])
def test_integer_translation_shifts_exactly(H, W, tx, ty):
    img = torch.rand(2, H, W, generator=_gen(4))
    m = _translation(H, W, tx, ty)
    out = warp_image(img, m)[0]  # out[y, x] = img[y + ty, x + tx]
    ys = slice(max(0, -ty), H - max(0, ty))
    xs = slice(max(0, -tx), W - max(0, tx))
    ys_src = slice(ys.start + ty, ys.stop + ty)
    xs_src = slice(xs.start + tx, xs.stop + tx)
    assert torch.equal(out[:, ys, xs], img[:, ys_src, xs_src])
    # outside: "zeros" padding gives exact zeros; "border" repeats the edge
    outz = warp_image(img, m, padding_mode="zeros")[0]
    assert torch.equal(outz[:, ys, xs], img[:, ys_src, xs_src])
    if tx > 0:
        assert bool((outz[:, :, W - tx:] == 0).all())
        torch.testing.assert_close(out[:, ys, W - 1], img[:, ys_src, W - 1], rtol=0, atol=0)
    if ty < 0:
        assert bool((outz[:, :-ty, :] == 0).all())


def test_subpixel_translation_is_linear_interpolation():
    H, W = 20, 30
    img = torch.rand(1, H, W, generator=_gen(5), dtype=DT)
    out = warp_image(img, _translation(H, W, 0.25, 0.0))[0]
    torch.testing.assert_close(out[:, :, :-1], 0.75 * img[:, :, :-1] + 0.25 * img[:, :, 1:], rtol=0, atol=1e-13)


# ---------------------------------------------------------------------------- references
@pytest.mark.parametrize("H,W", [(37, 53), (53, 37)])
def test_warp_matches_scipy_bilinear(H, W):
    """out(x) = image(f(x)) with bilinear interpolation, against scipy.ndimage.map_coordinates."""
    m = _deformed(H, W, seed=6)
    img = torch.rand(H, W, generator=_gen(7), dtype=DT)
    out = warp_image(img, m)[0, 0].detach()
    pix = m(m.domain.pixel_grid()).detach() * m.domain.scale  # (H*W, 2) (x, y) pixels
    ref = map_coordinates(img.numpy(), [pix[:, 1].numpy(), pix[:, 0].numpy()], order=1, mode="nearest")
    np.testing.assert_allclose(out.numpy().reshape(-1), ref, rtol=0, atol=1e-12)


@pytest.mark.parametrize("B", [1, 2])
def test_remap_fields_match_kornia_remap(B):
    H, W = 37, 53
    m = _deformed(H, W, B=B, seed=8)
    img = torch.rand(B, 3, H, W, generator=_gen(9), dtype=DT)
    mx, my = remap_fields(m)
    assert mx.shape == my.shape == (B, H, W) and mx.dtype == DT
    ref = remap(img, mx.detach(), my.detach(), align_corners=True)
    torch.testing.assert_close(warp_image(img, m).detach(), ref, rtol=0, atol=1e-12)
    ref_b = remap(img, mx.detach(), my.detach(), align_corners=True, padding_mode="border")
    torch.testing.assert_close(warp_image(img, m).detach(), ref_b, rtol=0, atol=1e-12)
    # float32 images: ask for maps in the image's dtype (kornia requires matching dtypes)
    img32 = img.float()
    mx32, my32 = remap_fields(m, dtype=torch.float32)
    assert mx32.dtype == torch.float32
    ref32 = remap(img32, mx32.detach(), my32.detach(), align_corners=True)
    torch.testing.assert_close(warp_image(img32, m).detach(), ref32, rtol=0, atol=1e-5)


def test_remap_fields_identity_and_translation():
    H, W = 37, 53
    mx, my = remap_fields(_identity(H, W))
    ys, xs = torch.meshgrid(torch.arange(H, dtype=DT), torch.arange(W, dtype=DT), indexing="ij")
    torch.testing.assert_close(mx[0].detach(), xs, rtol=0, atol=1e-13)
    torch.testing.assert_close(my[0].detach(), ys, rtol=0, atol=1e-13)
    mx, my = remap_fields(_translation(H, W, 3, -2), shape=(H, W))
    torch.testing.assert_close(mx[0].detach(), xs + 3, rtol=0, atol=1e-13)
    torch.testing.assert_close(my[0].detach(), ys - 2, rtol=0, atol=1e-13)
    # another output resolution still addresses pixels of the domain's image
    mx, my = remap_fields(_identity(H, W), shape=(5, 3))
    torch.testing.assert_close(mx[0, 0].detach(), torch.tensor([0.0, 26.0, 52.0], dtype=DT), rtol=0, atol=1e-13)
    torch.testing.assert_close(my[0, :, 0].detach(), torch.tensor([0.0, 9.0, 18.0, 27.0, 36.0], dtype=DT),
                               rtol=0, atol=1e-13)


def test_sampling_grid_function_and_convention():
    m = _deformed(37, 53, B=2, seed=10)
    torch.testing.assert_close(sampling_grid(m, (9, 11)), m.sampling_grid((9, 11)), rtol=0, atol=0)
    assert ALIGN_CORNERS is True


def test_warp_differentiable_in_coeffs():
    m = _deformed(20, 30, seed=11)
    img = torch.rand(1, 20, 30, generator=_gen(12), dtype=DT)
    warp_image(img, m).sum().backward()
    assert m.coeffs.grad is not None and float(m.coeffs.grad.abs().max()) > 0
    assert float(m.affine.grad.abs().max()) > 0


# ---------------------------------------------------------------------------- errors
@pytest.mark.parametrize("bad,word", [
    (torch.full((37, 53), float("nan")), "NaN"),
    (torch.tensor(np.where(np.eye(37, 53) > 0, np.inf, 0.0)), "NaN or inf"),
    (torch.zeros(53), "image"),
    (torch.zeros(1, 1, 1, 37, 53), "image"),
    (torch.zeros(3, 1, 53), "image"),
])
def test_bad_images_raise(bad, word):
    with pytest.raises(ValueError, match=word):
        warp_image(bad, _identity(37, 53))


def test_batch_mismatch_raises():
    with pytest.raises(ValueError, match="batch"):
        warp_image(torch.zeros(3, 1, 37, 53), _identity(37, 53, B=2))


@pytest.mark.parametrize("shape", [(37, 53), (20, 20)])
def test_field_from_tables_equals_the_basis_grid_path_with_gradients(shape):
    from torchppm.warp import field_from_tables, field_tables, grid_field

    H, W = shape
    basis = BSplineBasis(Domain.from_shape(H, W, spacing=(1.0, 1.5)), (6, 8))
    c = (0.02 * torch.randn(2, basis.n, 2, generator=_gen(3), dtype=DT)).requires_grad_(True)
    A = torch.tensor([[[1.05, 0.1, 0.02], [-0.08, 0.97, -0.01]], [[0.9, 0.0, 0.0], [0.0, 1.1, 0.03]]],
                     dtype=DT, requires_grad=True)
    ref = grid_field(basis, c, A, (H, W))
    got = field_from_tables(c, A, field_tables(basis, (H, W), dtype=DT), basis.grid)
    assert got.shape == (2, H, W, 2)
    assert torch.allclose(got, ref, atol=1e-13, rtol=0)
    w = torch.randn(2, H, W, 2, generator=_gen(4), dtype=DT)
    g_ref = torch.autograd.grad((ref * w).sum(), (c, A))
    g_got = torch.autograd.grad((got * w).sum(), (c, A))
    for a, b in zip(g_got, g_ref):
        assert torch.allclose(a, b, atol=1e-11, rtol=0)
    ident = field_from_tables(c[:1].detach(), None, field_tables(basis, (H, W), dtype=DT), basis.grid)
    eye = torch.eye(2, 3, dtype=DT)[None]
    assert torch.allclose(ident, grid_field(basis, c[:1].detach(), eye, (H, W)), atol=1e-13, rtol=0)


@pytest.mark.parametrize("threads", [1, 2, 3])
@pytest.mark.parametrize("shape,channels,mode,padding", [((256, 256), 1, "bicubic", "border"),
                                                         ((129, 131), 3, "bilinear", "zeros"),
                                                         ((77, 61), 2, "nearest", "border")])
def test_sample_is_grid_sample_to_the_bit_on_every_thread_count(threads, shape, channels, mode, padding):
    from torchppm._threads import torch_threads
    from torchppm.sampler import sample

    g = torch.Generator().manual_seed(threads + channels)
    img = torch.rand(1, channels, 64, 80, generator=g)
    field = torch.rand(1, *shape, 2, generator=g) * 2.2 - 1.1     # some samples outside the image
    weights = torch.rand(1, channels, *shape, generator=g)
    with torch_threads(threads):
        a, b = field.clone().requires_grad_(True), field.clone().requires_grad_(True)
        ref = torch.nn.functional.grid_sample(img, a, mode=mode, padding_mode=padding, align_corners=ALIGN_CORNERS)
        out = sample(img, b, mode, padding)
        (ref * weights).sum().backward()
        (out * weights).sum().backward()
    assert out.shape == ref.shape and torch.equal(out, ref)
    assert torch.equal(b.grad, a.grad)


def test_sample_keeps_gradients_of_the_image_and_batches(monkeypatch):
    import torchppm.sampler as sampler
    from torchppm._threads import torch_threads
    from torchppm.sampler import sample

    g = torch.Generator().manual_seed(0)
    img = torch.rand(1, 1, 32, 32, generator=g, dtype=torch.float64, requires_grad=True)
    field = (torch.rand(1, 90, 90, 2, generator=g, dtype=torch.float64) * 2 - 1).requires_grad_(True)
    with torch_threads(2):
        monkeypatch.setattr(sampler, "SPLIT_PIXELS", 4)   # the banded path on a small field (5 rows: one repeated)
        small = field[:, :5, :4].detach().clone().requires_grad_(True)
        assert torch.autograd.gradcheck(lambda f: sample(img.detach(), f, "bicubic"), (small,))
        monkeypatch.undo()
        out = sample(img, field)
        out.sum().backward()
        ref_img = img.grad.clone()
        img.grad = None
        torch.nn.functional.grid_sample(img, field, align_corners=ALIGN_CORNERS, padding_mode="border").sum().backward()
        assert torch.equal(img.grad, ref_img)   # an image that needs its gradient: torch's own call
        vol = torch.rand(1, 1, 6, 7, 8, generator=g)            # a volume: grid_sample's own call
        vgrid = torch.rand(1, 20, 21, 22, 3, generator=g) * 2 - 1
        assert torch.equal(sample(vol, vgrid), torch.nn.functional.grid_sample(
            vol, vgrid, align_corners=ALIGN_CORNERS, padding_mode="border"))
        two = torch.rand(2, 1, 16, 16, generator=g)
        grid2 = torch.rand(2, 70, 70, 2, generator=g) * 2 - 1
        assert torch.equal(sample(two, grid2), torch.nn.functional.grid_sample(
            two, grid2, align_corners=ALIGN_CORNERS, padding_mode="border"))
