"""RandomCertifiedWarp: the closed-form certificate checked densely and independently, keypoint,
mask and image consistency, kornia conventions, argument checks and pickling."""
import math
import pickle
import warnings

import pytest
import torch

from torchppm.augment import (RandomCertifiedWarp, WarpOutput, displacement_field, distortion_bound,
                              gradient_bound, knot_spacing_px, radius_limit, spline_basis)


# --------------------------------------------------------------------------- independent spline
def _bspline3(t):
    """Uniform cubic B-spline on [0, 4] written from its textbook pieces (independent of the library)."""
    out = torch.zeros_like(t)
    for k, piece in enumerate((lambda s: s ** 3,
                               lambda s: -3 * s ** 3 + 3 * s ** 2 + 3 * s + 1,
                               lambda s: 3 * s ** 3 - 6 * s ** 2 + 4,
                               lambda s: (1 - s) ** 3)):
        m = (t >= k) & (t < k + 1)
        out = torch.where(m, piece(t - k) / 6.0, out)
    return out


def _axis_matrix(coords, n_pixels, g):
    """(len(coords), g): B((x + 3 D) / D - i) with D = (n_pixels - 1) / (g - 3), x in pixels."""
    D = (n_pixels - 1) / (g - 3)
    t = (coords[:, None] + 3 * D) / D - torch.arange(g, dtype=torch.float64)[None, :]
    M = _bspline3(t)
    last = coords >= n_pixels - 1  # right end point: the limit from the left
    if bool(last.any()):
        M[last] = _bspline3(t[last] - 1e-12)
    return M


def _field(coeffs, xs, ys, H, W):
    """u at xs x ys (pixels): (B, ny, nx, 2), float64."""
    Mx = _axis_matrix(xs, W, coeffs.shape[2])
    My = _axis_matrix(ys, H, coeffs.shape[1])
    return torch.einsum("yj,bjik,xi->byxk", My, coeffs, Mx)


@pytest.mark.parametrize("kind,K", [("iso", 1.6), ("conf", 2.5)])
def test_dense_certificate_2000_samples(kind, K):
    H, W, grid = 12, 17, (6, 5)
    aug = RandomCertifiedWarp(grid=grid, max_displacement=30.0, K=K, kind=kind, p=1.0, generator=7)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # 30 px is capped by K for most draws, on purpose
        P = aug.forward_parameters((2000, 1, H, W))
    c, r = P["coeffs"], P["gradient_bound"]
    assert c.dtype == torch.float64 and bool((r <= radius_limit(K, kind)).all())
    assert bool((P["distortion_bound"] <= K).all())
    # the library's field at the pixel centres is the spline evaluated here
    ref = _field(c[:50], torch.arange(W, dtype=torch.float64), torch.arange(H, dtype=torch.float64), H, W)
    lib = displacement_field(c[:50], spline_basis((H, W), grid), dtype=torch.float64)
    assert torch.allclose(lib, ref, atol=1e-9)
    # forward differences on a lattice 4x finer than the pixels: each entry is an average of the
    # true partial derivative along a segment, so |G_fd| obeys the same entry bounds as G
    h = 0.25
    xs = torch.arange(4 * (W - 1) + 1, dtype=torch.float64) * h
    ys = torch.arange(4 * (H - 1) + 1, dtype=torch.float64) * h
    ratio_max, worst_dist, min_det = 0.0, 0.0, math.inf
    for s in range(0, c.shape[0], 250):
        u = _field(c[s:s + 250], xs, ys, H, W)
        ux = (u[:, :-1, 1:] - u[:, :-1, :-1]) / h
        uy = (u[:, 1:, :-1] - u[:, :-1, :-1]) / h
        G = torch.stack([ux, uy], dim=-1)  # [k, l] = d u_k / d x_l
        J = G + torch.eye(2, dtype=torch.float64)
        det = J[..., 0, 0] * J[..., 1, 1] - J[..., 0, 1] * J[..., 1, 0]
        sv = torch.linalg.svdvals(J)  # descending
        dist = torch.maximum(sv[..., 0], 1.0 / sv[..., 1]) if kind == "iso" else sv[..., 0] / sv[..., 1]
        fro2 = (G * G).sum(dim=(-2, -1))  # ||G||_2^2 = (|G|_F^2 + sqrt(|G|_F^4 - 4 det(G)^2)) / 2
        detg = G[..., 0, 0] * G[..., 1, 1] - G[..., 0, 1] * G[..., 1, 0]
        gnorm = ((fro2 + (fro2 ** 2 - 4 * detg ** 2).clamp_min(0).sqrt()) / 2).sqrt().amax(dim=(1, 2))
        rs = r[s:s + 250]
        assert bool((gnorm <= rs * (1 + 1e-9)).all())
        ratio_max = max(ratio_max, float((gnorm / rs).max()))
        worst_dist = max(worst_dist, float(dist.max()))
        min_det = min(min_det, float(det.min()))
    assert min_det > 0
    assert worst_dist <= K * (1 + 1e-9)
    assert ratio_max > 0.3  # the bound is not vacuous: the test could fail
    assert worst_dist > 1.1


def test_bound_is_attained_by_rank_one_linear_fields():
    # B-splines reproduce linear fields: c_ij = G (Greville point) gives u(x) = G x with the
    # entry bounds exact, and for G = -r b b^T the iso distortion is 1 / (1 - r) = K exactly
    H, W, grid, K = 12, 17, (6, 5), 1.6
    basis = spline_basis((H, W), grid)
    dx, dy = knot_spacing_px(basis)
    th = torch.linspace(0.1, 3.0, 16, dtype=torch.float64)
    b = torch.stack([th.cos(), th.sin()], -1)
    gy, gx = torch.meshgrid((torch.arange(grid[1], dtype=torch.float64) - 1) * dy,
                            (torch.arange(grid[0], dtype=torch.float64) - 1) * dx, indexing="ij")
    z = torch.einsum("bk,bl,jil->bjik", -b, b, torch.stack([gx, gy], -1))
    c = z * (radius_limit(K, "iso") / gradient_bound(z, (dx, dy)))[:, None, None, None]
    xs = torch.arange(4 * (W - 1) + 1, dtype=torch.float64) * 0.25
    ys = torch.arange(4 * (H - 1) + 1, dtype=torch.float64) * 0.25
    u = _field(c, xs, ys, H, W)
    ux = (u[:, :-1, 1:] - u[:, :-1, :-1]) / 0.25
    uy = (u[:, 1:, :-1] - u[:, :-1, :-1]) / 0.25
    J = torch.stack([ux, uy], dim=-1) + torch.eye(2, dtype=torch.float64)
    sv = torch.linalg.svdvals(J)
    dist = torch.maximum(sv[..., 0], 1.0 / sv[..., 1])
    assert torch.allclose(dist, torch.full_like(dist, K), rtol=1e-9)
    lib = displacement_field(c, basis, dtype=torch.float64)
    assert torch.allclose(lib, _field(c, torch.arange(W, dtype=torch.float64),
                                      torch.arange(H, dtype=torch.float64), H, W), atol=1e-9)
    assert radius_limit(4.0, "iso") == 0.75 and radius_limit(4.0, "conf") == 0.6
    assert float(distortion_bound(torch.tensor(0.75), "iso")) == pytest.approx(4.0)
    assert float(distortion_bound(torch.tensor(0.6), "conf")) == pytest.approx(4.0)
    assert float(distortion_bound(torch.tensor(1.0), "conf")) == math.inf
    assert (dx, dy) == pytest.approx(((W - 1) / 3, (H - 1) / 2))


def test_displacement_bound_and_effective_cap():
    aug = RandomCertifiedWarp(grid=6, max_displacement=3.0, K=3.0, p=1.0, generator=1)
    safe = aug.safe_displacement((64, 64))
    assert safe == pytest.approx((1 - 1 / 3) / (2 * math.sqrt(4 / (63 / 3) ** 2)))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        P = aug.forward_parameters((64, 1, 64, 64))  # 3 px <= safe: no warning, never capped
    assert torch.allclose(P["displacement_bound"], torch.full((64,), 3.0, dtype=torch.float64))
    u = aug.displacement(P, dtype=torch.float64)
    assert bool((torch.linalg.vector_norm(u, dim=-1).amax(dim=(1, 2)) <= P["displacement_bound"] + 1e-9).all())
    big = RandomCertifiedWarp(grid=6, max_displacement=40.0, K=1.2, p=1.0, generator=1)
    with pytest.warns(UserWarning, match="max_displacement"):
        Q = big.forward_parameters((64, 1, 64, 64))
    assert bool((Q["displacement_bound"] < 40.0).all()) and bool((Q["distortion_bound"] <= 1.2).all())
    default = RandomCertifiedWarp(p=1.0, generator=1)
    R = default.forward_parameters((4, 1, 64, 64))
    assert torch.allclose(R["displacement_bound"], torch.full((4,), default.safe_displacement((64, 64)),
                                                             dtype=torch.float64))


# --------------------------------------------------------------------------- consistency
def test_keypoints_round_trip_and_flags():
    aug = RandomCertifiedWarp(grid=(6, 5), max_displacement=6.0, K=2.0, p=1.0, generator=3)
    g = torch.Generator().manual_seed(0)
    kp = torch.rand(8, 50, 2, generator=g, dtype=torch.float64) * torch.tensor([47.0, 31.0])
    kp[:, 0] = torch.tensor([-5.0, 10.0])  # outside the input: kept and transformed
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        out = aug(torch.rand(8, 1, 32, 48), keypoints=kp)
    assert isinstance(out, WarpOutput) and out.mask is None
    assert out.keypoints.shape == (8, 50, 2) and out.keypoints.dtype == torch.float64
    assert not bool(out.keypoints_valid[:, 0].any())
    q = out.keypoints
    inside = (q[..., 0] >= 0) & (q[..., 0] <= 47) & (q[..., 1] >= 0) & (q[..., 1] <= 31)
    assert torch.equal(out.keypoints_valid, inside)
    assert float((q - kp).abs().max()) > 0.5  # the keypoints did move
    back = aug.inverse(keypoints=q)
    assert float((back.keypoints - kp).abs().max()) < 1e-3
    # f(f^-1(p)) = p is the certified map's: the image at f^-1(p) samples the input at p
    u = aug.displacement(dtype=torch.float64)
    assert u.shape == (8, 32, 48, 2)


def test_keypoints_follow_the_image():
    H, W = 48, 48
    aug = RandomCertifiedWarp(grid=5, max_displacement=8.0, K=2.5, p=1.0, generator=5)
    p = torch.tensor([[20.0, 27.0]] * 4)
    ys, xs = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64),
                            indexing="ij")
    blob = torch.exp(-((xs - 20.0) ** 2 + (ys - 27.0) ** 2) / (2 * 1.5 ** 2))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        out = aug(blob.expand(4, 1, H, W), keypoints=p.unsqueeze(1))
    img = out.image[:, 0]
    cx = (img * xs).sum(dim=(1, 2)) / img.sum(dim=(1, 2))
    cy = (img * ys).sum(dim=(1, 2)) / img.sum(dim=(1, 2))
    centroid = torch.stack([cx, cy], -1)
    moved = (out.keypoints[:, 0] - p).norm(dim=-1)
    assert float(moved.max()) > 1.0
    assert float((centroid - out.keypoints[:, 0]).norm(dim=-1).max()) < 0.25


def test_masks_nearest_values_dtype_and_shapes():
    aug = RandomCertifiedWarp(grid=5, max_displacement=4.0, K=2.0, p=1.0, generator=2)
    g = torch.Generator().manual_seed(1)
    labels = torch.tensor([0, 3, 70000])[torch.randint(0, 3, (4, 24, 24), generator=g)]
    img = torch.randint(0, 256, (4, 3, 24, 24), dtype=torch.uint8, generator=g)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        out = aug(img, masks=labels)
        assert out.image.dtype == torch.float32 and out.mask.dtype == torch.int64
        assert out.mask.shape == (4, 24, 24)
        assert set(out.mask.unique().tolist()) <= {0, 3, 70000}
        assert not torch.equal(out.mask, labels)
        # masks and images share the field: a mask equal to an image channel warps like it (nearest)
        same = aug(img.float(), masks=img[:, :1].bool(), params=aug._params)
        assert same.mask.dtype == torch.bool and same.mask.shape == (4, 1, 24, 24)
        assert torch.equal(same.image, out.image)
        with pytest.raises(ValueError, match="masks"):
            aug(img, masks=labels[:, :20])
        with pytest.raises(ValueError, match="masks"):
            aug(img, masks=labels[:3])
        with pytest.raises(TypeError, match="masks"):
            aug(img, masks=labels.numpy())


def test_inverse_images_and_reapply():
    H, W = 40, 40
    ys, xs = torch.meshgrid(torch.linspace(0, 1, H), torch.linspace(0, 1, W), indexing="ij")
    img = torch.stack([torch.sin(3 * xs + 2 * ys), torch.cos(4 * ys - xs)]).expand(3, 2, H, W)
    aug = RandomCertifiedWarp(grid=6, max_displacement=1.5, K=2.0, p=1.0, padding_mode="border",
                              generator=11)
    out = aug(img)
    assert out.dtype == torch.float32 and float((out - img).abs().max()) > 0.05
    assert torch.equal(aug(img, params=aug._params), out)
    back = aug.inverse(out)
    assert float((back - img)[..., 4:-4, 4:-4].abs().max()) < 0.02


def test_same_on_batch_p0_p1_and_keepdim():
    x = torch.rand(5, 2, 20, 20)
    same = RandomCertifiedWarp(grid=5, p=1.0, same_on_batch=True, generator=0)
    same(x)
    u = same.displacement()
    assert float(u.abs().max()) > 0.1 and all(torch.equal(u[0], u[i]) for i in range(5))
    P = same.forward_parameters(x.shape)
    assert torch.equal(P["coeffs"][0], P["coeffs"][4])
    off = RandomCertifiedWarp(grid=5, p=0.0, generator=0)
    kp = torch.rand(5, 3, 2) * 19
    res = off(x, masks=(x[:, 0] > 0.5), keypoints=kp)
    assert torch.equal(res.image, x) and torch.equal(res.mask, x[:, 0] > 0.5) and torch.equal(res.keypoints, kp)
    assert bool(res.keypoints_valid.all())
    half = RandomCertifiedWarp(grid=5, p=0.5, generator=4)
    half(torch.rand(400, 1, 8, 8))
    frac = float(half._params["batch_prob"].double().mean())
    assert 0.4 < frac < 0.6
    assert bool((half._params["coeffs"][~half._params["batch_prob"]] == 0).all())
    one = RandomCertifiedWarp(grid=5, p=1.0, generator=0)
    assert one(torch.rand(3, 20, 20)).shape == (1, 3, 20, 20)
    keep = RandomCertifiedWarp(grid=5, p=1.0, keepdim=True, generator=0)
    assert keep(torch.rand(3, 20, 20)).shape == (3, 20, 20) and keep(torch.rand(20, 20)).shape == (20, 20)


def test_generator_seed_reproducible():
    x = torch.rand(4, 1, 16, 16)
    a = RandomCertifiedWarp(grid=5, p=1.0, generator=9)(x)
    b = RandomCertifiedWarp(grid=5, p=1.0, generator=torch.Generator().manual_seed(9))(x)
    assert torch.equal(a, b)
    torch.manual_seed(0)
    c = RandomCertifiedWarp(grid=5, p=1.0)(x)
    torch.manual_seed(0)
    assert torch.equal(RandomCertifiedWarp(grid=5, p=1.0)(x), c)


@pytest.mark.parametrize("kw,exc", [
    ({"K": 1.0}, ValueError), ({"K": 0.5}, ValueError), ({"K": "2"}, TypeError),
    ({"K": math.inf}, ValueError), ({"grid": 3}, ValueError), ({"grid": (6, 6, 6)}, ValueError),
    ({"grid": 6.0}, TypeError), ({"max_displacement": -1.0}, ValueError),
    ({"max_displacement": "a"}, TypeError), ({"kind": "affine"}, ValueError), ({"kind": 1}, TypeError),
    ({"p": 1.5}, ValueError), ({"p": None}, TypeError), ({"same_on_batch": 1}, TypeError),
    ({"keepdim": "yes"}, TypeError), ({"padding_mode": "wrap"}, ValueError),
    ({"generator": "seed"}, TypeError), ({"generator": 1.5}, TypeError),
])
def test_bad_arguments(kw, exc):
    name = next(iter(kw))
    with pytest.raises(exc, match=name):
        RandomCertifiedWarp(**kw)


def test_bad_inputs():
    aug = RandomCertifiedWarp(grid=5, p=1.0, generator=0)
    with pytest.raises(ValueError, match="images"):
        aug(torch.rand(2, 1, 1, 16, 16))
    with pytest.raises(ValueError, match="images"):
        aug(torch.full((1, 1, 8, 8), float("nan")))
    with pytest.raises(ValueError, match="keypoints"):
        aug(torch.rand(2, 1, 16, 16), keypoints=torch.rand(2, 3, 3))
    with pytest.raises(ValueError, match="keypoints"):
        aug(torch.rand(2, 1, 16, 16), keypoints=torch.rand(3, 4, 2))
    with pytest.raises(ValueError, match="params"):
        RandomCertifiedWarp(grid=5).inverse(torch.rand(1, 1, 8, 8))
    aug(torch.rand(2, 1, 16, 16))
    with pytest.raises(ValueError, match="params"):
        aug(torch.rand(2, 1, 12, 16), params=aug._params)
    with pytest.raises(ValueError, match="params"):
        aug.inverse(torch.rand(3, 1, 16, 16))
    with pytest.raises(TypeError, match="params"):
        aug(torch.rand(2, 1, 16, 16), params={"coeffs": 1})


# --------------------------------------------------------------------------- pickling, devices
class _Dataset(torch.utils.data.Dataset):
    def __init__(self, aug):
        self.aug = aug

    def __len__(self):
        return 4

    def __getitem__(self, i):
        img = torch.full((1, 1, 16, 16), float(i))
        img[..., 4:12, 4:12] += 1.0
        out = self.aug(img, masks=(img[:, 0] > i))
        return out.image[0], out.mask[0], self.aug._params["distortion_bound"][0]


def test_pickle_and_spawn_dataloader():
    aug = RandomCertifiedWarp(grid=5, K=1.8, p=1.0, generator=3)
    x = torch.rand(2, 1, 16, 16)
    clone = pickle.loads(pickle.dumps(aug))
    assert torch.equal(clone(x), aug(x))
    loader = torch.utils.data.DataLoader(_Dataset(RandomCertifiedWarp(grid=5, K=1.8, p=1.0)), batch_size=2,
                                         num_workers=2, multiprocessing_context="spawn")
    batches = list(loader)
    assert len(batches) == 2
    for img, mask, bound in batches:
        assert img.shape == (2, 1, 16, 16) and mask.dtype == torch.bool
        assert bool((bound <= 1.8).all())


@pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA is not available")
def test_cuda_matches_cpu():
    aug = RandomCertifiedWarp(grid=6, K=2.0, p=1.0, generator=0)
    x = torch.rand(4, 3, 64, 64)
    kp = torch.rand(4, 10, 2) * 63
    cpu = aug(x, masks=(x[:, 0] > 0.5), keypoints=kp)
    gpu = aug(x.cuda(), masks=(x[:, 0] > 0.5).cuda(), keypoints=kp.cuda(), params=aug._params)
    assert gpu.image.is_cuda and gpu.mask.is_cuda and gpu.keypoints.is_cuda
    assert float((gpu.image.cpu() - cpu.image).abs().max()) < 1e-4
    assert float((gpu.keypoints.cpu() - cpu.keypoints).abs().max()) < 1e-4
    back = aug.inverse(gpu.image, keypoints=gpu.keypoints)
    assert float((back.keypoints.cpu() - kp).abs().max()) < 1e-3
