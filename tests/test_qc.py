"""Tests for torchppm.qc: Jacobians, determinants, distortion stats, I/O, errors."""
from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
import torch

from torchppm.qc import (
    QCReport,
    distortion_from_jacobian,
    jacobian_determinant,
    jacobian_from_displacement,
    load_field,
    qc_report,
)

H, W = 12, 15


def _grid(h: int = H, w: int = W) -> torch.Tensor:
    """Pixel coordinates (h, w, 2) in (x, y) order."""
    ys, xs = torch.meshgrid(torch.arange(h, dtype=torch.float64),
                            torch.arange(w, dtype=torch.float64), indexing="ij")
    return torch.stack([xs, ys], dim=-1)


def _affine_field(A: torch.Tensor, t: torch.Tensor, h: int = H, w: int = W) -> torch.Tensor:
    p = _grid(h, w)
    return p @ (A - torch.eye(2, dtype=A.dtype)).T + t


def _random_affine(seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.eye(2, dtype=torch.float64) + 0.4 * torch.randn(2, 2, generator=g, dtype=torch.float64)


# ----------------------------------------------------------------------------- Jacobian
def test_zero_displacement_det_is_one_exactly():
    d = torch.zeros(H, W, 2)
    det = jacobian_determinant(d)
    assert det.shape == (1, H, W)
    assert det.dtype == torch.float64
    assert torch.equal(det, torch.ones(1, H, W, dtype=torch.float64))
    J = jacobian_from_displacement(np.zeros((3, H, W, 2), dtype=np.float32))
    assert J.shape == (3, H, W, 2, 2)
    assert torch.equal(J, torch.eye(2, dtype=torch.float64).expand(3, H, W, 2, 2))
    r = qc_report(d)
    assert (r.min_det, r.max_det, r.mean_det, r.folds) == (1.0, 1.0, 1.0, 0)
    assert r.isometric_max == 1.0 and r.conformal_max == 1.0
    assert r.num_pixels == H * W


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_affine_field_exact(seed):
    A = _random_affine(seed)
    t = torch.tensor([3.5, -2.0], dtype=torch.float64)
    d = _affine_field(A, t)
    J = jacobian_from_displacement(d)
    torch.testing.assert_close(J, A.expand(1, H, W, 2, 2), atol=1e-10, rtol=0)
    det = jacobian_determinant(d)
    assert (det - torch.linalg.det(A)).abs().max().item() < 1e-10
    # J[..., i, j] = d f_i / d x_j: A[0, 1] is d f_x / d y
    assert J[0, 5, 5, 0, 1].item() == pytest.approx(A[0, 1].item(), abs=1e-10)

    s = torch.linalg.svdvals(A)
    iso = max(s[0].item(), 1.0 / s[1].item())
    conf = (s[0] / s[1]).item()
    r = qc_report(d.numpy())
    assert r.min_det == pytest.approx(torch.linalg.det(A).item(), abs=1e-10)
    assert r.max_det == pytest.approx(torch.linalg.det(A).item(), abs=1e-10)
    for v in (r.isometric_p50, r.isometric_p95, r.isometric_p99, r.isometric_max):
        assert v == pytest.approx(iso, abs=1e-9)
    for v in (r.conformal_p50, r.conformal_p95, r.conformal_p99, r.conformal_max):
        assert v == pytest.approx(conf, abs=1e-9)
    expected_folds = H * W if torch.linalg.det(A) <= 0 else 0
    assert r.folds == expected_folds


def test_reflection_is_a_fold_but_undistorted():
    A = torch.tensor([[-1.0, 0.0], [0.0, 1.0]], dtype=torch.float64)
    r = qc_report(_affine_field(A, torch.zeros(2, dtype=torch.float64)))
    assert r.folds == H * W and r.fold_fraction == 1.0
    assert r.min_det == -1.0
    assert r.isometric_max == pytest.approx(1.0) and r.conformal_max == pytest.approx(1.0)


def test_distortion_closed_form_matches_svd():
    g = torch.Generator().manual_seed(5)
    M = torch.randn(200, 2, 2, generator=g, dtype=torch.float64)
    iso, conf = distortion_from_jacobian(M)
    s = torch.linalg.svdvals(M)
    torch.testing.assert_close(iso, torch.maximum(s[:, 0], 1.0 / s[:, 1]), atol=1e-9, rtol=1e-9)
    torch.testing.assert_close(conf, s[:, 0] / s[:, 1], atol=1e-9, rtol=1e-9)
    iso0, conf0 = distortion_from_jacobian(torch.zeros(2, 2))
    assert math.isinf(iso0.item()) and math.isinf(conf0.item())
    isoa, confa = distortion_from_jacobian(M.numpy())  # arrays accepted
    torch.testing.assert_close(isoa, iso, rtol=0, atol=0)


def test_gradient_matches_numpy():
    g = torch.Generator().manual_seed(6)
    d = torch.randn(2, 7, 9, 2, generator=g, dtype=torch.float64)
    J = jacobian_from_displacement(d)
    ddx = np.gradient(d.numpy(), axis=2)
    ddy = np.gradient(d.numpy(), axis=1)
    np.testing.assert_allclose(J[..., 0, 0].numpy(), 1.0 + ddx[..., 0], atol=1e-14)
    np.testing.assert_allclose(J[..., 1, 0].numpy(), ddx[..., 1], atol=1e-14)
    np.testing.assert_allclose(J[..., 0, 1].numpy(), ddy[..., 0], atol=1e-14)
    np.testing.assert_allclose(J[..., 1, 1].numpy(), 1.0 + ddy[..., 1], atol=1e-14)


def test_jacobian_is_differentiable():
    d = torch.zeros(1, 5, 6, 2, dtype=torch.float64, requires_grad=True)
    jacobian_determinant(d).sum().backward()
    assert d.grad is not None and torch.isfinite(d.grad).all()


# ----------------------------------------------------------------------------- folds
def test_strip_reflection_folds_counted_exactly():
    # f_x = x outside [x0, x1], reflected (2 x0 - x) inside, continuous at x1.
    x0, x1 = 4, 8
    p = _grid()
    x = p[..., 0]
    fx = torch.where(x < x0, x, torch.where(x <= x1, 2 * x0 - x, x - 2 * (x1 - x0)))
    d = torch.stack([fx - x, torch.zeros_like(x)], dim=-1)
    det = jacobian_determinant(d)[0]
    assert torch.all(det[:, x0 + 1:x1] == -1.0)
    assert torch.all(det[:, [x0, x1]] == 0.0)
    r = qc_report(d)
    assert r.folds == (x1 - x0 + 1) * H
    assert r.fold_fraction == pytest.approx((x1 - x0 + 1) / W)
    assert r.min_det == -1.0 and r.max_det == 1.0
    # the folds are only in the strip: masking it out leaves a clean field
    mask = torch.ones(H, W, dtype=torch.bool)
    mask[:, x0:x1 + 1] = False
    rm = qc_report(d, mask=mask)
    assert rm.folds == 0 and rm.num_pixels == H * (W - (x1 - x0 + 1))
    # pixels with det 0 have sigma = 0 -> infinite distortion
    assert math.isinf(r.isometric_max) and math.isinf(r.conformal_max)


def test_strong_gaussian_push_folds():
    # f = p + A exp(-|p - c|^2 / s^2) e_x folds where 1 + A dg/dx < 0, i.e. A > ~1.17 s.
    # (A swirl is no good example: it is a diffeomorphism, det J = 1 in the continuum.)
    n, s = 41, 5.0
    p = _grid(n, n)
    c = (n - 1) / 2.0
    g = torch.exp(-((p - c) ** 2).sum(-1) / s ** 2)
    d = torch.stack([15.0 * g, torch.zeros_like(g)], dim=-1)
    rep = qc_report(d)
    assert rep.folds > 0 and rep.min_det < -1.0
    # analytic det J = 1 + A dg/dx; the finite-difference estimate agrees at this resolution
    x = p[..., 0] - c
    exact = 1.0 - 15.0 * 2.0 * x / s ** 2 * g
    assert ((jacobian_determinant(d)[0] - exact).abs()[2:-2, 2:-2].max().item()) < 0.15
    mild = qc_report(d * 0.1)
    assert mild.folds == 0 and mild.min_det > 0.7
    assert 1.0 < mild.isometric_p50 <= mild.isometric_p95 <= mild.isometric_p99 <= mild.isometric_max


def test_percentiles_match_numpy_and_batch_pooling():
    g = torch.Generator().manual_seed(7)
    d = 0.1 * torch.randn(2, 10, 11, 2, generator=g, dtype=torch.float64)
    rep = qc_report(d)
    iso, conf = distortion_from_jacobian(jacobian_from_displacement(d))
    det = jacobian_determinant(d)
    for q, v in ((50, rep.isometric_p50), (95, rep.isometric_p95), (99, rep.isometric_p99)):
        assert v == pytest.approx(np.percentile(iso.numpy(), q), abs=1e-12)
    for q, v in ((50, rep.conformal_p50), (95, rep.conformal_p95), (99, rep.conformal_p99)):
        assert v == pytest.approx(np.percentile(conf.numpy(), q), abs=1e-12)
    assert rep.isometric_max == pytest.approx(iso.max().item())
    assert rep.mean_det == pytest.approx(det.mean().item())
    assert rep.folds == int((det <= 0).sum()) and rep.num_pixels == 2 * 10 * 11
    # a (B, H, W) mask selecting batch item 1 equals the report of item 1 alone
    m = torch.zeros(2, 10, 11, dtype=torch.bool)
    m[1] = True
    assert qc_report(d, mask=m) == qc_report(d[1])


@pytest.mark.parametrize("band", [1, 40, 100, 1 << 20])   # 1, 2, 5, 13 rows of 2 x 9
def test_banded_pixel_measures_equal_the_whole_field(band, monkeypatch):
    """The report takes its Jacobians in bands of rows (one halo row each side): bit-for-bit the
    values of the whole field's finite differences, at any band size, with folds and a mask."""
    import torchppm.qc as Q

    g = torch.Generator().manual_seed(11)
    d = 2.0 * torch.randn(2, 13, 9, 2, generator=g, dtype=torch.float64)   # folds included
    J = jacobian_from_displacement(d)
    det = jacobian_determinant(d)
    iso, conf = distortion_from_jacobian(J)
    monkeypatch.setattr(Q, "_BAND_PIXELS", band)
    det_b, iso_b, conf_b = Q._pixel_measures(d, 0)
    assert torch.equal(det_b, det) and torch.equal(iso_b, iso) and torch.equal(conf_b, conf)
    rep = qc_report(d, mask=d[..., 0] > 0)
    monkeypatch.setattr(Q, "_BAND_PIXELS", 1 << 20)
    assert rep == qc_report(d, mask=d[..., 0] > 0) and rep.folds > 0


def test_as_dict_json_safe():
    p = _grid()
    d = torch.stack([torch.zeros(H, W), -p[..., 1]], dim=-1)  # collapse y: f = (x, 0)
    rep = qc_report(d)
    assert rep.folds == H * W and rep.min_det == 0.0
    dct = rep.as_dict()
    # one JSON rule (torchppm._json): non-finite floats are null
    assert dct["isometric_max"] is None and dct["conformal_p50"] is None and dct["min_det"] == 0.0
    assert dct["folds"] == H * W and isinstance(dct["folds"], int)
    json.loads(json.dumps(dct, allow_nan=False))
    assert set(dct) == {f.name for f in dataclasses.fields(QCReport)}
    with pytest.raises(dataclasses.FrozenInstanceError):
        rep.folds = 0  # type: ignore[misc]


# ----------------------------------------------------------------------------- load_field
def test_load_field_layouts(tmp_path):
    g = np.random.default_rng(8)
    f = g.normal(size=(6, 7, 2))
    np.save(tmp_path / "hw2.npy", f.astype(np.float32))
    np.save(tmp_path / "2hw.npy", np.moveaxis(f, -1, 0))
    np.save(tmp_path / "b2hw.npy", np.stack([np.moveaxis(f, -1, 0)] * 3))
    a = load_field(tmp_path / "hw2.npy")
    b = load_field(str(tmp_path / "2hw.npy"), layout="2hw")
    c = load_field(tmp_path / "b2hw.npy", layout="2hw")
    assert a.shape == b.shape == (6, 7, 2) and c.shape == (3, 6, 7, 2)
    assert a.dtype == torch.float64
    np.testing.assert_allclose(a.numpy(), f, atol=1e-6)
    np.testing.assert_array_equal(b.numpy(), f)
    np.testing.assert_array_equal(c[2].numpy(), f)
    assert qc_report(b).num_pixels == 42


def test_load_field_errors(tmp_path):
    np.save(tmp_path / "cf.npy", np.zeros((2, 6, 7)))
    with pytest.raises(ValueError, match="layout='2hw-xy'"):
        load_field(tmp_path / "cf.npy", layout="hw2")
    np.save(tmp_path / "bad.npy", np.zeros((6, 7, 3)))
    with pytest.raises(ValueError, match="shape"):
        load_field(tmp_path / "bad.npy")
    with pytest.raises(ValueError, match="shape"):
        load_field(tmp_path / "bad.npy", layout="2hw")
    nan = np.zeros((6, 7, 2))
    nan[1, 2, 0] = np.nan
    np.save(tmp_path / "nan.npy", nan)
    with pytest.raises(ValueError, match="NaN"):
        load_field(tmp_path / "nan.npy")
    np.save(tmp_path / "str.npy", np.array([["a", "b"]] * 3).reshape(3, 1, 2))
    with pytest.raises(ValueError, match="dtype"):
        load_field(tmp_path / "str.npy")
    with pytest.raises(ValueError, match="layout"):
        load_field(tmp_path / "bad.npy", layout="xy")
    with pytest.raises(FileNotFoundError):
        load_field(tmp_path / "missing.npy")


# ----------------------------------------------------------------------------- errors
def test_bad_inputs():
    with pytest.raises(ValueError, match="displacement"):
        jacobian_determinant(torch.zeros(H, W, 3))
    with pytest.raises(ValueError, match="displacement"):
        jacobian_determinant(torch.zeros(H, W))
    with pytest.raises(ValueError, match="displacement"):
        jacobian_determinant(torch.zeros(1, 2, H, W, 2))
    with pytest.raises(ValueError, match="displacement"):
        jacobian_determinant(torch.zeros(1, W, 2))
    bad = torch.zeros(H, W, 2)
    bad[3, 4, 1] = float("inf")
    with pytest.raises(ValueError, match="displacement"):
        qc_report(bad)
    with pytest.raises(TypeError, match="displacement"):
        qc_report(torch.zeros(H, W, 2, dtype=torch.complex64))
    with pytest.raises(ValueError, match="mask"):
        qc_report(torch.zeros(H, W, 2), mask=torch.ones(H, W + 1, dtype=torch.bool))
    with pytest.raises(ValueError, match="mask"):
        qc_report(torch.zeros(H, W, 2), mask=np.zeros((H, W), dtype=bool))
    with pytest.raises(ValueError, match="J"):
        distortion_from_jacobian(torch.zeros(3, 2))
    with pytest.raises(TypeError, match="J"):
        distortion_from_jacobian("J")
    with pytest.raises(TypeError, match="layout"):
        load_field("x.npy", layout=2)


# ----------------------------------------------------------------------------- layouts
def _folding_field(h: int = 40, w: int = 48) -> np.ndarray:
    """(h, w, 2) in (x, y) order: a strong push along x and a weaker one along y (folds)."""
    p = _grid(h, w).numpy()
    g = np.exp(-(((p - np.array([w / 2.0, h / 2.0])) ** 2).sum(-1)) / 6.0 ** 2)
    return np.stack([14.0 * g, 3.0 * g * np.sin(p[..., 0] / 3.0)], -1)


def test_layout_yx_gives_the_xy_folds(tmp_path):
    d = _folding_field()
    ref = qc_report(d)
    assert ref.folds > 0
    yx = np.ascontiguousarray(d[..., ::-1])  # MONAI / voxelmorph order: component 0 = rows
    np.save(tmp_path / "hw2yx.npy", yx)
    np.save(tmp_path / "2hwyx.npy", np.moveaxis(yx, -1, 0))
    np.save(tmp_path / "b2hwyx.npy", np.stack([np.moveaxis(yx, -1, 0)] * 2))
    np.save(tmp_path / "2hwxy.npy", np.moveaxis(d, -1, 0))
    for name, layout in (("hw2yx", "hw2-yx"), ("2hwyx", "2hw-yx"), ("2hwxy", "2hw-xy"), ("2hwxy", "2hw")):
        f = load_field(tmp_path / f"{name}.npy", layout=layout)
        np.testing.assert_array_equal(f.numpy(), d)
        assert qc_report(f) == ref
    b = load_field(tmp_path / "b2hwyx.npy", layout="2hw-yx")
    assert b.shape == (2, 40, 48, 2) and qc_report(b[1]) == ref
    # the mis-read (y first taken as x first) counts other folds
    wrong = qc_report(load_field(tmp_path / "hw2yx.npy", layout="hw2-xy"))
    assert wrong.folds != ref.folds
    # negative-stride views are accepted as they are
    assert qc_report(yx[..., ::-1]) == ref
    assert qc_report(d[::-1, ::-1]) == qc_report(np.ascontiguousarray(d[::-1, ::-1]))
    assert qc_report(d, mask=np.ones((40, 48), bool)[::-1]) == ref


def test_layout_guess_and_refusal(tmp_path):
    np.save(tmp_path / "amb.npy", np.zeros((2, 9, 2)))
    with pytest.raises(ValueError, match="layout"):
        load_field(tmp_path / "amb.npy")
    np.save(tmp_path / "amb4.npy", np.zeros((3, 2, 9, 2)))
    with pytest.raises(ValueError, match="fits both"):
        load_field(tmp_path / "amb4.npy")
    assert load_field(tmp_path / "amb.npy", layout="hw2-yx").shape == (2, 9, 2)
    assert load_field(tmp_path / "amb.npy", layout="2hw-xy").shape == (9, 2, 2)
    np.save(tmp_path / "cf.npy", np.zeros((2, 6, 7)))
    f, info = load_field(tmp_path / "cf.npy", with_info=True)
    assert f.shape == (6, 7, 2) and info["layout"] == "2hw-xy" and info["guessed"]
    np.save(tmp_path / "cl.npy", np.zeros((6, 7, 2)))
    _, info = load_field(tmp_path / "cl.npy", with_info=True)
    assert info == {"layout": "hw2-xy", "guessed": True, "meta": None}
    _, info = load_field(tmp_path / "cl.npy", layout="hw2-yx", with_info=True)
    assert info["layout"] == "hw2-yx" and not info["guessed"]
    with pytest.raises(ValueError, match="layout='hw2-yx'"):
        load_field(tmp_path / "cl.npy", layout="2hw-yx")
    with pytest.raises(ValueError, match="layout"):
        load_field(tmp_path / "cl.npy", layout="hw2-zz")


def test_load_field_itk(tmp_path):
    sitk = pytest.importorskip("SimpleITK", reason="SimpleITK (torchppm[itk]) is not installed")
    from torchppm.itk_io import write_itk_displacement

    d = _folding_field(20, 24) * 0.3
    for ext in (".nii.gz", ".mha", ".nrrd"):
        p = tmp_path / f"f{ext}"
        write_itk_displacement(p, d, spacing=(0.5, 2.0), origin=(3.0, -1.0))
        f, info = load_field(p, with_info=True)
        np.testing.assert_allclose(f.numpy(), d, atol=1e-12)
        assert info["meta"].spacing == (0.5, 2.0) and info["layout"] == "itk"
        assert qc_report(f).folds == qc_report(d).folds
    with pytest.raises(ValueError, match="layout"):
        load_field(tmp_path / "f.mha", layout="hw2-xy")
    vol = sitk.GetImageFromArray(np.zeros((3, 5, 6, 3)), isVector=True)  # a 3-D field
    sitk.WriteImage(vol, str(tmp_path / "v.mha"))
    with pytest.raises(ValueError, match="2-D field"):
        load_field(tmp_path / "v.mha")
    sitk.WriteImage(sitk.GetImageFromArray(np.zeros((5, 6))), str(tmp_path / "s.mha"))  # scalars
    with pytest.raises(ValueError, match="component"):
        load_field(tmp_path / "s.mha")


def test_percentiles_of_a_large_field_by_order_statistics():
    # above 4096 pixels the percentiles come from topk / kthvalue instead of a sort: the same
    # numbers as numpy's (finite field) and as the sorted path (a field with folds: inf in the tail)
    from torchppm import qc as Q

    g = torch.Generator().manual_seed(3)
    d = 0.2 * torch.randn(2, 90, 70, 2, generator=g, dtype=torch.float64)
    rep = qc_report(d)
    iso, conf = distortion_from_jacobian(jacobian_from_displacement(d))
    assert iso.numel() > 4096 and rep.folds == 0
    for q, v in ((50, rep.isometric_p50), (95, rep.isometric_p95), (99, rep.isometric_p99)):
        assert v == pytest.approx(np.percentile(iso.numpy(), q), abs=1e-12)
    for q, v in ((50, rep.conformal_p50), (95, rep.conformal_p95), (99, rep.conformal_p99)):
        assert v == pytest.approx(np.percentile(conf.numpy(), q), abs=1e-12)
    assert rep.isometric_max == iso.max().item() and rep.conformal_max == conf.max().item()
    v = iso.reshape(-1).clone()
    v[torch.randperm(v.numel(), generator=g)[:300]] = float("inf")   # 300 folds: p99 inside the inf tail
    fast, vmax = Q._percentiles(v, (50.0, 95.0, 99.0, 97.6))
    s = torch.sort(v).values
    ref = []
    for q in (50.0, 95.0, 99.0, 97.6):
        p = q / 100 * (v.numel() - 1)
        lo, hi = int(p), min(int(p) + 1, v.numel() - 1)
        a, b = float(s[lo]), float(s[hi])
        ref.append(a if a == b or p == lo else (float("inf") if b == float("inf") else a + (p - lo) * (b - a)))
    assert fast == pytest.approx(tuple(ref), abs=1e-12) and vmax == float("inf") and fast[2] == float("inf")
