"""Registration on real-style pairs: affine start, landmarks, masks, spacing, intensity scale,
channel weights, and the checks of those inputs."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy import ndimage

from torchppm.register import register
from tests.test_affine import similarity_px, warp_pair

FAST = dict(grid=7, levels=2, max_iter=40, collocation=24)


def _epe(res, M: np.ndarray, n: int, margin: int = 0) -> float:
    """Mean end-point error (px) of the result against the pixel affine ``M`` over the pixels
    whose true image lies inside the image (and ``margin`` px from the border)."""
    ys, xs = np.mgrid[0:n, 0:n].astype(np.float64)
    P = np.stack([xs, ys, np.ones_like(xs)], -1)
    f = P @ M.T
    d = res.displacement[0].numpy() + np.stack([xs, ys], -1)
    ok = (f[..., 0] >= margin) & (f[..., 0] <= n - 1 - margin) & (f[..., 1] >= margin) & (f[..., 1] <= n - 1 - margin)
    return float(np.linalg.norm(d - f, axis=-1)[ok].mean())


# ---------------------------------------------------------------------------- affine stage
def test_init_similarity_recovers_a_misaligned_pair():
    n = 64
    M = similarity_px(n, 22.0, 1.1, (4.0, -3.0))
    fx, mv = warp_pair(n, M, seed=2)
    res = register(fx, mv, init="similarity", **FAST)
    assert _epe(res, M, n) < 0.5
    assert res.qc.folds == 0 and res.certificate.globally_injective
    assert res.certificate.k_max < 1.5  # a rotation and a scale of 1.1 cost ~1.1 of K
    assert res.affine.shape == (1, 2, 3) and abs(float(res.affine[0, 0, 0]) - M[0, 0]) < 0.03
    assert res.report()["settings"]["init"] == "similarity"


def test_init_matrix_and_map():
    n = 48
    M = similarity_px(n, 5.0, 1.0, (2.0, 1.0))
    fx, mv = warp_pair(n, M, seed=3)
    res = register(fx, mv, init=M, max_iter=1, grid=5, levels=1)
    assert np.allclose(res.affine[0].numpy(), M, atol=1e-12)
    again = register(fx, mv, init=res.map, max_iter=1, grid=5, levels=1)
    assert torch.allclose(again.displacement, res.displacement, atol=0.05)


# ---------------------------------------------------------------------------- landmarks
def _periodic_pair(n: int = 64, shift: float = 8.0):
    """A periodic stripe texture (period 8 px) shifted by one period: intensity alone sees
    no motion; landmarks on a few bright dots reveal it."""
    ys, xs = np.mgrid[0:n, 0:n].astype(np.float64)
    fx = 0.5 + 0.4 * np.sin(2 * math.pi * xs / 8.0) * np.cos(2 * math.pi * ys / 16.0)
    mv = 0.5 + 0.4 * np.sin(2 * math.pi * (xs - shift) / 8.0) * np.cos(2 * math.pi * ys / 16.0)
    return torch.tensor(fx, dtype=torch.float32), torch.tensor(mv, dtype=torch.float32)


def test_soft_landmarks_reduce_held_back_tre():
    n, shift = 64, 8.0
    fx, mv = _periodic_pair(n, shift)
    rng = np.random.default_rng(0)
    pts = rng.uniform(12, n - 13, size=(10, 2))
    used, held = pts[:6], pts[6:]
    res = register(fx, mv, landmarks=(used, used + [shift, 0.0]), landmark_weight=1e4, **FAST)
    plain = register(fx, mv, **FAST)

    def tre(r):
        d = r.displacement[0].numpy()
        dd = np.stack([ndimage.map_coordinates(d[..., k], [held[:, 1], held[:, 0]], order=1) for k in range(2)], 1)
        return float(np.linalg.norm(dd - [shift, 0.0], axis=1).mean())

    assert tre(plain) > 5.0
    assert tre(res) < 2.0
    lm = res.report()["landmarks"]
    assert len(lm["tre_px"][0]) == 6 and lm["tre_mean_px"][0] < lm["tre_before_px"][0][0]


@pytest.mark.parametrize("bad, err, match", [
    (([[-1.0, 3.0]], [[3.0, 3.0]]), ValueError, "outside"),
    (([[1.0, float("nan")]], [[3.0, 3.0]]), ValueError, "NaN"),
    (([[4.0, 4.0], [4.0, 4.0]], [[5.0, 5.0], [6.0, 5.0]]), ValueError, "twice"),
    (([[4.0, 4.0]], [[5.0, 5.0], [6.0, 5.0]]), ValueError, "1 fixed points but 2"),
    ("pts.csv", TypeError, "landmarks"),
    ((["a", "b"], [[1, 2]]), TypeError, "landmarks"),
])
def test_bad_landmarks(bad, err, match):
    img = torch.rand(32, 32, generator=torch.Generator().manual_seed(0))
    with pytest.raises(err, match=match):
        register(img, img, landmarks=bad, grid=5, levels=1)


def test_bad_inputs_before_work():
    img = torch.rand(32, 32, generator=torch.Generator().manual_seed(0))
    for sp, err in (((0.0, 1.0), ValueError), ((float("nan"), 1.0), ValueError), ((1.0,), ValueError),
                    ("1,1", TypeError), ((1.0, -2.0), ValueError)):
        with pytest.raises(err, match="spacing"):
            register(img, img, spacing=sp, grid=5, levels=1)
    with pytest.raises(ValueError, match="landmark_weight"):
        register(img, img, landmark_weight=-1.0, grid=5, levels=1)
    with pytest.raises(ValueError, match="init"):
        register(img, img, init="projective", grid=5, levels=1)
    with pytest.raises(ValueError, match="init"):
        register(img, img, init=[[1, 0, 0], [0, -1, 0]], grid=5, levels=1)
    with pytest.raises(TypeError, match="init"):
        register(img, img, init=3, grid=5, levels=1)
    with pytest.raises(ValueError, match="moving_mask"):
        register(img, img, moving_mask=torch.zeros(32, 32), grid=5, levels=1)
    left, right = torch.zeros(32, 32), torch.zeros(32, 32)
    left[:, :10], right[:, 20:] = 1, 1
    with pytest.raises(ValueError, match="overlap"):
        register(img, img, fixed_mask=left, moving_mask=right, grid=5, levels=1)
    with pytest.raises(ValueError, match="channel_weights"):
        register(img, img, channel_weights=[1.0, 2.0], grid=5, levels=1)
    with pytest.raises(TypeError, match="overlap"):
        register(img, img, overlap="yes", grid=5, levels=1)


# ---------------------------------------------------------------------------- masks / overlap
def test_moving_mask_ignores_a_corrupted_region():
    n = 64
    M = similarity_px(n, 0.0, 1.0, (2.0, 1.0))
    fx, mv = warp_pair(n, M, seed=4)
    bad = mv.clone()
    bad[..., 20:44, 36:60] = 1.0  # a bright artefact in the moving image
    mmask = torch.ones(n, n)
    mmask[18:46, 34:62] = 0
    with_mask = register(fx, bad, moving_mask=mmask, **FAST)
    without = register(fx, bad, **FAST)
    assert _epe(with_mask, M, n, margin=4) < 0.5 * _epe(without, M, n, margin=4)


# ---------------------------------------------------------------------------- spacing
def test_physical_rotation_with_anisotropic_spacing_has_distortion_one():
    H, W, sx, sy = 48, 144, 0.5, 1.5  # 71.5 x 70.5 physical units
    ys, xs = np.mgrid[0:H, 0:W].astype(np.float64)
    X, Y = xs * sx, ys * sy
    c = np.array([(W - 1) * sx / 2, (H - 1) * sy / 2])
    a = math.radians(6.0)

    def content(px, py):
        return (np.exp(-((px - 30) ** 2 + (py - 25) ** 2) / 60) + 0.7 * np.exp(-((px - 45) ** 2 + (py - 45) ** 2) / 120)
                + 0.5 * np.exp(-((px - 20) ** 2 + (py - 50) ** 2) / 30))

    # moving(y) = content(g(y)), g = R(-a) about c (physical): f = R(a)
    qx = c[0] + math.cos(a) * (X - c[0]) + math.sin(a) * (Y - c[1])
    qy = c[1] - math.sin(a) * (X - c[0]) + math.cos(a) * (Y - c[1])
    fx = torch.tensor(content(X, Y), dtype=torch.float32)
    mv = torch.tensor(content(qx, qy), dtype=torch.float32)
    res = register(fx, mv, spacing=(sx, sy), init="rigid", grid=7, levels=2, max_iter=40, collocation=24)
    assert res.certificate.k_max < 1.3
    assert res.map.domain.spacing == (sx, sy)
    # the recovered physical rotation: the x displacement at the top centre is ~ a * (c_y) / sx px
    A = res.affine[0].numpy()
    lin_phys = np.diag([sx, sy]) @ A[:, :2] @ np.diag([1 / sx, 1 / sy])
    assert abs(math.degrees(math.atan2(lin_phys[1, 0], lin_phys[0, 0])) - 6.0) < 1.0


# ---------------------------------------------------------------------------- intensities
@pytest.mark.parametrize("metric", ["ncc", "lncc", "ssd", "mi"])
def test_same_map_for_any_intensity_scale(metric):
    n = 48
    M = similarity_px(n, 0.0, 1.0, (1.5, -1.0))
    fx, mv = warp_pair(n, M, seed=5)
    kw = dict(grid=5, levels=1, max_iter=15, collocation=16, metric=metric)
    ref = register(fx, mv, **kw).displacement
    tol = 1e-3 if metric == "mi" else 1e-4
    for s in (16.0, 1000.0):
        d = register(fx * s + 3.0, mv * s + 3.0, **kw).displacement
        assert float((d - ref).abs().max()) < tol, (metric, s)


def test_channel_weights():
    n = 48
    M = similarity_px(n, 0.0, 1.0, (1.5, 0.5))
    fx, mv = warp_pair(n, M, seed=6)
    noise = torch.rand(1, 1, n, n, generator=torch.Generator().manual_seed(1))
    fx3, mv3 = torch.cat([fx, noise, fx], 1), torch.cat([mv, noise.flip(-1), mv], 1)
    kw = dict(grid=5, levels=1, max_iter=15, collocation=16, optimizer="adam")   # as the 3-channel runs
    one = register(fx, mv, **kw).displacement
    w = register(fx3, mv3, channel_weights=[1.0, 0.0, 1.0], **kw).displacement
    assert float((w - one).abs().max()) < 1e-4
    eq = register(fx3, mv3, **kw).displacement
    assert float((eq - one).abs().max()) > 1e-3  # the noise channel counts with equal weights


# ---------------------------------------------------------------------------- bundled pair
@pytest.mark.slow  # ~60-120 s on a loaded 2-core machine (the fast version: the first test above)
@pytest.mark.parametrize("init", ["similarity"])
def test_bundled_misaligned_pair(init):
    from pathlib import Path

    from skimage import io

    d = Path(__file__).resolve().parents[1] / "data" / "misaligned"
    fx, mv = io.imread(d / "fixed.png") / 255.0, io.imread(d / "moving.png") / 255.0
    gt = np.load(d / "displacement.npy")
    res = register(fx, mv, init=init)
    H, W = fx.shape
    ys, xs = np.mgrid[0:H, 0:W]
    f = np.stack([xs, ys], -1) + gt
    ok = (f[..., 0] >= 0) & (f[..., 0] <= W - 1) & (f[..., 1] >= 0) & (f[..., 1] <= H - 1)
    epe = np.linalg.norm(res.displacement[0].numpy() - gt, axis=-1)[ok].mean()
    assert epe < 0.5 and res.qc.folds == 0 and res.certificate.globally_injective
