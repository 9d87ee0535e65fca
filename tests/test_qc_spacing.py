"""QC in physical units: distortions of ``S J S^-1`` for a pixel spacing ``S = diag(sx, sy)``."""
from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
import torch

import torchppm.qc as qc
from torchppm.cli import main
from torchppm.qc import distortion_from_jacobian, jacobian_determinant, jacobian_from_displacement, qc_report

H, W = 14, 19
SPACING = (0.5, 1.5)  # (sx, sy): a pixel is 0.5 wide (x, columns) and 1.5 high (y, rows)


def _grid(h: int = H, w: int = W) -> torch.Tensor:
    """Pixel coordinates ``(h, w, 2)`` in (x, y) order."""
    ys, xs = torch.meshgrid(torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64),
                            indexing="ij")
    return torch.stack([xs, ys], dim=-1)


def _pixel_field_of_physical(A_phys: torch.Tensor, spacing=SPACING, h: int = H, w: int = W) -> torch.Tensor:
    """The pixel displacement ``(h, w, 2)`` of the physical linear map ``X -> A_phys X``, ``X = S p``:
    ``f(p) = S^-1 A_phys S p``."""
    S = torch.diag(torch.tensor(spacing, dtype=torch.float64))
    A_px = torch.linalg.inv(S) @ A_phys @ S
    return _grid(h, w) @ (A_px - torch.eye(2, dtype=torch.float64)).T + torch.tensor([0.3, -0.7])


def _smooth_field(h: int = 20, w: int = 24) -> torch.Tensor:
    p = _grid(h, w)
    xs, ys = p[..., 0], p[..., 1]
    return torch.stack([2.0 * torch.sin(xs / 5) * torch.cos(ys / 7) + 0.1 * ys,
                        1.5 * torch.cos(xs / 6) * torch.sin(ys / 4)], -1)


def _stats(r) -> dict:
    return {f.name: getattr(r, f.name) for f in dataclasses.fields(r) if f.name != "spacing"}


# ----------------------------------------------------------------------------- closed forms
def test_physical_shear_closed_form():
    g = 0.8  # physical shear X += g Y: Sigma = (g + sqrt(g^2 + 4)) / 2, sigma = 1 / Sigma, det 1
    A = torch.tensor([[1.0, g], [0.0, 1.0]], dtype=torch.float64)
    d = _pixel_field_of_physical(A)
    big = (g + math.sqrt(g * g + 4.0)) / 2.0
    r = qc_report(d, spacing=SPACING)
    assert r.spacing == SPACING and r.folds == 0
    assert r.isometric_max == pytest.approx(big, rel=1e-12)
    assert r.isometric_p50 == pytest.approx(big, rel=1e-12)
    assert r.conformal_max == pytest.approx(big * big, rel=1e-12)
    assert r.min_det == pytest.approx(1.0, rel=1e-12) and r.max_det == pytest.approx(1.0, rel=1e-12)
    # in the pixel frame the same field is a shear of g * sy / sx = 3 g: far larger distortion
    gp = g * SPACING[1] / SPACING[0]
    rp = qc_report(d)
    assert rp.spacing == (1.0, 1.0)
    assert rp.isometric_max == pytest.approx((gp + math.sqrt(gp * gp + 4.0)) / 2.0, rel=1e-12)
    assert rp.min_det == pytest.approx(r.min_det, rel=1e-12)


def test_physical_rotation_has_distortion_one():
    th = 0.6
    R = torch.tensor([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]], dtype=torch.float64)
    d = _pixel_field_of_physical(R)
    r = qc_report(d, spacing=SPACING)
    assert r.isometric_max == pytest.approx(1.0, abs=1e-12) and r.conformal_max == pytest.approx(1.0, abs=1e-12)
    assert qc_report(d).isometric_max > 1.5  # the pixel-frame map is no rotation
    J = jacobian_from_displacement(d, spacing=SPACING)
    torch.testing.assert_close(J, R.expand_as(J), rtol=0, atol=1e-13)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_random_affine_matches_svdvals(seed):
    g = torch.Generator().manual_seed(seed)
    A = torch.eye(2, dtype=torch.float64) + 0.4 * torch.randn(2, 2, generator=g, dtype=torch.float64)
    sp = tuple(float(v) for v in 0.25 + 2.0 * torch.rand(2, generator=g, dtype=torch.float64))
    d = _pixel_field_of_physical(A, spacing=sp)
    sv = torch.linalg.svdvals(A)  # descending: the physical singular values
    big, small = float(sv[0]), float(sv[1])
    r = qc_report(d, spacing=sp)
    assert r.isometric_max == pytest.approx(max(big, 1.0 / small), rel=1e-11)
    assert r.isometric_p50 == pytest.approx(max(big, 1.0 / small), rel=1e-11)
    assert r.conformal_max == pytest.approx(big / small, rel=1e-11)
    det = float(torch.linalg.det(A))
    assert r.min_det == pytest.approx(det, rel=1e-11) and r.max_det == pytest.approx(det, rel=1e-11)
    assert r.folds == (H * W if det <= 0 else 0)
    J = jacobian_from_displacement(d, spacing=sp)
    torch.testing.assert_close(J, A.expand_as(J), rtol=0, atol=1e-12)
    iso, conf = distortion_from_jacobian(J)
    assert float(iso.max()) == pytest.approx(r.isometric_max, rel=1e-12)


def test_det_and_folds_do_not_depend_on_spacing():
    d = _smooth_field() * 3.0  # strong enough to fold
    ref = qc_report(d)
    r = qc_report(d, spacing=SPACING)
    assert ref.folds > 0 and r.folds == ref.folds and r.num_pixels == ref.num_pixels
    for name in ("min_det", "max_det", "mean_det"):
        assert getattr(r, name) == getattr(ref, name)
    det = jacobian_determinant(d)
    J = jacobian_from_displacement(d, spacing=SPACING)
    torch.testing.assert_close(J[..., 0, 0] * J[..., 1, 1] - J[..., 0, 1] * J[..., 1, 0], det,
                               rtol=1e-12, atol=1e-12)


# ----------------------------------------------------------------------------- unit spacing
def test_unit_spacing_reproduces_the_pixel_frame_values():
    d = _smooth_field()
    # the values of the pixel-frame implementation (no spacing argument) on this field
    old = {"num_pixels": 480, "min_det": 0.39807972171197287, "max_det": 1.9158993375353408,
           "mean_det": 1.0191239636857239, "folds": 0, "fold_fraction": 0.0,
           "isometric_p50": 1.3099181931856403, "isometric_p95": 1.5776535098727098,
           "isometric_p99": 1.684267541754066, "isometric_max": 1.729857619864108,
           "conformal_p50": 1.286668082514839, "conformal_p95": 1.5288386843283248,
           "conformal_p99": 1.6170913410985173, "conformal_max": 1.6445173560637045}
    r = qc_report(d)
    assert _stats(r) == pytest.approx(old, rel=1e-14)
    assert qc_report(d, spacing=(1.0, 1.0)) == r
    assert qc_report(d, spacing=np.array([1, 1])) == r
    # any square pixel leaves the distortions as they are; only the reported spacing differs
    sq = qc_report(d, spacing=(2.5, 2.5))
    assert _stats(sq) == _stats(r) and sq.spacing == (2.5, 2.5)
    torch.testing.assert_close(jacobian_from_displacement(d, spacing=(1.0, 1.0)), jacobian_from_displacement(d),
                               rtol=0, atol=0)
    iso, conf = distortion_from_jacobian(jacobian_from_displacement(d))
    assert r.isometric_max == float(iso.max()) and r.conformal_max == float(conf.max())


def test_bands_give_the_whole_field_values(monkeypatch):
    d = torch.stack([_smooth_field(), _smooth_field() * 0.5])
    whole = qc_report(d, spacing=SPACING)
    mask = torch.zeros(20, 24, dtype=torch.bool)
    mask[3:15, 2:20] = True
    whole_m = qc_report(d, mask=mask, spacing=SPACING)
    monkeypatch.setattr(qc, "_BAND_PIXELS", 2 * 24 * 3)  # bands of 3 rows
    assert qc_report(d, spacing=SPACING) == whole
    assert qc_report(d, mask=mask, spacing=SPACING) == whole_m
    assert whole.isometric_max != qc_report(d).isometric_max


def test_report_dict_states_the_spacing():
    dct = qc_report(_smooth_field(), spacing=(0.5, 1.5)).as_dict()
    assert dct["spacing"] == [0.5, 1.5]
    assert json.loads(json.dumps(dct, allow_nan=False))["spacing"] == [0.5, 1.5]
    assert qc_report(_smooth_field()).as_dict()["spacing"] == [1.0, 1.0]


@pytest.mark.parametrize("bad, err", [
    ("0.5 1.5", TypeError), (1.0, TypeError), ((1.0, "a"), TypeError), ((True, 1.0), TypeError),
    ((0.0, 1.0), ValueError), ((-1.0, 1.0), ValueError), ((math.nan, 1.0), ValueError),
    ((1.0, math.inf), ValueError), ((1.0, 2.0, 3.0), ValueError), ((1.0,), ValueError),
])
def test_bad_spacing(bad, err):
    with pytest.raises(err, match="spacing"):
        qc_report(torch.zeros(4, 5, 2), spacing=bad)
    with pytest.raises(err, match="spacing"):
        jacobian_from_displacement(torch.zeros(4, 5, 2), spacing=bad)


# ----------------------------------------------------------------------------- CLI
def _write_itk_field(path, v: np.ndarray, spacing) -> None:
    sitk = pytest.importorskip("SimpleITK")
    img = sitk.GetImageFromArray(np.ascontiguousarray(v, dtype=np.float64), isVector=True)
    img.SetSpacing(tuple(spacing))
    img.SetOrigin((10.0, -5.0))
    sitk.WriteImage(img, str(path))


def test_cli_qc_uses_the_itk_spacing_and_spacing_option(tmp_path, capsys):
    pytest.importorskip("SimpleITK")
    g = 0.8
    A = torch.tensor([[1.0, g], [0.0, 1.0]], dtype=torch.float64)
    d = _pixel_field_of_physical(A)
    S = np.diag(SPACING)
    v = d.numpy() @ S.T  # physical displacement of the ITK file: S d
    _write_itk_field(tmp_path / "f.nii.gz", v, SPACING)
    big = (g + math.sqrt(g * g + 4.0)) / 2.0

    assert main(["qc", str(tmp_path / "f.nii.gz"), "--report", str(tmp_path / "q.json")]) == 0
    q = json.loads((tmp_path / "q.json").read_text())
    assert q["spacing"] == [0.5, 1.5]
    assert q["isometric_max"] == pytest.approx(big, rel=1e-9)
    assert q["conformal_max"] == pytest.approx(big * big, rel=1e-9)
    assert q["min_det"] == pytest.approx(1.0, rel=1e-9) and q["folds"] == 0
    assert json.loads(capsys.readouterr().out)["spacing"] == [0.5, 1.5]

    np.save(tmp_path / "d.npy", d.numpy())
    assert main(["qc", str(tmp_path / "d.npy"), "--spacing", "0.5", "1.5", "--report", str(tmp_path / "n.json")]) == 0
    n = json.loads((tmp_path / "n.json").read_text())
    assert n["spacing"] == [0.5, 1.5] and n["isometric_max"] == pytest.approx(q["isometric_max"], rel=1e-9)
    assert main(["qc", str(tmp_path / "d.npy"), "--report", str(tmp_path / "p.json")]) == 0
    p = json.loads((tmp_path / "p.json").read_text())
    gp = g * SPACING[1] / SPACING[0]
    assert p["spacing"] == [1.0, 1.0]
    assert p["isometric_max"] == pytest.approx((gp + math.sqrt(gp * gp + 4.0)) / 2.0, rel=1e-9)
    assert p["min_det"] == pytest.approx(q["min_det"], rel=1e-9)
    # the same spacing as the file's is accepted; another is refused, and nothing is written
    assert main(["qc", str(tmp_path / "f.nii.gz"), "--spacing", "0.5", "1.5"]) == 0
    capsys.readouterr()
    assert main(["qc", str(tmp_path / "f.nii.gz"), "--spacing", "1", "1", "--report", str(tmp_path / "x.json")]) == 2
    assert "--spacing" in capsys.readouterr().err and not (tmp_path / "x.json").exists()
    for bad in (["0", "1"], ["-1", "1"], ["nan", "1"], ["inf", "1"]):
        assert main(["qc", str(tmp_path / "d.npy"), "--spacing", *bad, "--report", str(tmp_path / "x.json")]) == 2
        assert "--spacing" in capsys.readouterr().err and not (tmp_path / "x.json").exists()


# ----------------------------------------------------------------------------- registration
def test_registration_report_qc_is_physical():
    from torchppm import register

    gen = torch.Generator().manual_seed(3)
    base = torch.rand(1, 1, 8, 8, generator=gen, dtype=torch.float64)
    img = torch.nn.functional.interpolate(base, size=(40, 48), mode="bicubic", align_corners=True)[0, 0]
    p = _grid(40, 48)
    bump = torch.exp(-(((p - torch.tensor([24.0, 20.0])) ** 2).sum(-1)) / 80.0)
    moved = torch.nn.functional.grid_sample(
        img[None, None], ((p + 1.5 * bump[..., None]) / torch.tensor([47.0, 39.0]) * 2 - 1)[None],
        mode="bilinear", padding_mode="border", align_corners=True)[0, 0]
    res = register(img.float(), moved.float(), metric="ssd", grid=6, levels=1, max_iter=15, spacing=SPACING,
                   threads=1)
    q = res.qc
    assert q.spacing == SPACING and res.report()["qc"][0]["spacing"] == [0.5, 1.5]
    disp = res.displacement[0].detach().cpu()
    assert q == qc_report(disp, spacing=SPACING)
    pixel_frame = qc_report(disp)
    cert = res.certificate.max_distortion_on_points  # physical, on the collocation points
    assert q.isometric_max == pytest.approx(cert, rel=0.01)
    assert abs(q.isometric_max - cert) < abs(pixel_frame.isometric_max - cert)
