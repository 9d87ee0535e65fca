"""ITK displacement-field export (SimpleITK, ANTs), point transforms, transform-points / --itk-transform."""
from __future__ import annotations

import csv
import logging
import sys

import numpy as np
import pytest
import torch

from torchppm import BSplineBasis, Domain, PlanarMap, register
from torchppm.cli import main
from torchppm.images import ImageMeta
from torchppm.itk_io import (displacement_to_physical, import_sitk, physical_to_displacement,
                             read_itk_displacement, write_itk_displacement)
from torchppm.transforms import transform_points

sitk = pytest.importorskip("SimpleITK", reason="SimpleITK (torchppm[itk]) is not installed")

H, W = 32, 40
_YS, _XS = np.mgrid[0:H, 0:W].astype(np.float64)


def _blob(cx: float, cy: float) -> np.ndarray:
    return (np.exp(-((_XS - cx) ** 2 + (_YS - cy) ** 2) / 40.0)
            + 0.6 * np.exp(-((_XS - cx - 8) ** 2 + (_YS - cy + 5) ** 2) / 20.0))


FIXED, MOVING = _blob(18.0, 16.0), _blob(20.5, 14.8)


@pytest.fixture(scope="module")
def res():
    r = register(torch.from_numpy(FIXED), torch.from_numpy(MOVING), metric="ssd", grid=7, levels=1, max_iter=30)
    assert float(r.displacement.abs().max()) > 1.0  # it moved
    return r


def _sitk_image(arr: np.ndarray, meta: ImageMeta):
    img = sitk.GetImageFromArray(arr)
    img.SetSpacing(meta.spacing)
    img.SetOrigin(meta.origin)
    img.SetDirection(meta.direction)
    return img


def _resampled(path, fixed_meta: ImageMeta, moving_meta: ImageMeta) -> np.ndarray:
    T = sitk.DisplacementFieldTransform(sitk.ReadImage(str(path), sitk.sitkVectorFloat64))
    out = sitk.Resample(_sitk_image(MOVING, moving_meta), _sitk_image(FIXED, fixed_meta), T, sitk.sitkLinear,
                        0.0, sitk.sitkFloat64)
    return sitk.GetArrayFromImage(out)


GEOMETRIES = [
    (ImageMeta(), None),
    (ImageMeta(spacing=(0.5, 2.0), origin=(3.0, -1.0)), None),
    (ImageMeta(spacing=(0.5, 2.0), origin=(3.0, -1.0), direction=(0.0, -1.0, 1.0, 0.0)), None),  # rotated
    (ImageMeta(spacing=(0.5, 2.0), origin=(3.0, -1.0)), ImageMeta(spacing=(0.7, 1.0), origin=(-2.0, 5.0))),
]


@pytest.mark.parametrize("ext", [".nii.gz", ".mha", ".nrrd"])
@pytest.mark.parametrize("geom", range(len(GEOMETRIES)))
def test_sitk_resample_equals_warped(res, tmp_path, ext, geom):
    fixed_meta, moving_meta = GEOMETRIES[geom]
    p = tmp_path / f"t{ext}"
    res.to_itk(str(p), meta=fixed_meta, moving_meta=moving_meta)
    out = _resampled(p, fixed_meta, moving_meta or fixed_meta)
    warped = res.warped[0, 0].double().numpy()
    # both bilinear; interior pixels (the border padding rules differ)
    np.testing.assert_allclose(out[3:-3, 3:-3], warped[3:-3, 3:-3], atol=1e-5)
    img = sitk.ReadImage(str(p))
    assert img.GetSpacing() == fixed_meta.spacing and img.GetOrigin() == fixed_meta.origin
    # read back as torchppm pixels
    d, meta = read_itk_displacement(p, moving=moving_meta)
    np.testing.assert_allclose(d.numpy(), res.displacement[0].numpy(), atol=1e-9)
    assert meta.spacing == fixed_meta.spacing


def test_ants_apply_transforms(res, tmp_path):
    ants = pytest.importorskip("ants", reason="antspyx (the bench extra) is not installed")
    m = ImageMeta(spacing=(0.5, 2.0), origin=(3.0, -1.0))
    res.to_itk(str(tmp_path / "t.nii.gz"), meta=m)
    for arr, name in ((MOVING, "m.nii.gz"), (FIXED, "f.nii.gz")):
        sitk.WriteImage(_sitk_image(arr, m), str(tmp_path / name))
    out = ants.apply_transforms(fixed=ants.image_read(str(tmp_path / "f.nii.gz")),
                                moving=ants.image_read(str(tmp_path / "m.nii.gz")),
                                transformlist=[str(tmp_path / "t.nii.gz")], interpolator="linear")
    arr = out.numpy().T  # ANTs arrays are indexed (x, y)
    np.testing.assert_allclose(arr[3:-3, 3:-3], res.warped[0, 0].double().numpy()[3:-3, 3:-3], atol=1e-5)


def test_physical_conversions_round_trip():
    g = np.random.default_rng(3)
    d = g.normal(size=(5, 6, 2))
    f = ImageMeta(spacing=(0.5, 2.0), origin=(1.0, 2.0), direction=(0.6, -0.8, 0.8, 0.6))
    m = ImageMeta(spacing=(1.5, 0.25), origin=(-3.0, 0.5))
    for moving in (None, m):
        v = displacement_to_physical(d, f, moving)
        np.testing.assert_allclose(physical_to_displacement(v, f, moving), d, atol=1e-12)
    # same geometry: v = D diag(s) d
    np.testing.assert_allclose(displacement_to_physical(d, f), d @ f.matrix.T)


def test_write_bad_inputs(tmp_path):
    d = np.zeros((4, 5, 2))
    for sp in ((0.0, 1.0), (-1.0, 1.0), (float("nan"), 1.0)):
        with pytest.raises(ValueError, match="spacing"):
            write_itk_displacement(tmp_path / "a.mha", d, spacing=sp)
    with pytest.raises(ValueError, match="origin"):
        write_itk_displacement(tmp_path / "a.mha", d, origin=(float("inf"), 0.0))
    with pytest.raises(ValueError, match="direction"):
        write_itk_displacement(tmp_path / "a.mha", d, direction=(1.0, 1.0, 1.0, 1.0))
    bad = d.copy()
    bad[1, 1, 0] = np.nan
    with pytest.raises(ValueError, match="displacement"):
        write_itk_displacement(tmp_path / "a.mha", bad)
    with pytest.raises(ValueError, match="displacement"):
        write_itk_displacement(tmp_path / "a.mha", np.zeros((4, 5, 3)))
    with pytest.raises(ValueError, match="path"):
        write_itk_displacement(tmp_path / "a.png", d)
    with pytest.raises(TypeError, match="moving"):
        write_itk_displacement(tmp_path / "a.mha", d, moving={"spacing": (1, 1)})
    assert not any(tmp_path.iterdir())


def test_missing_simpleitk_names_the_extra(monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "SimpleITK", None)  # import SimpleITK -> ImportError
    with pytest.raises(ImportError, match=r"torchppm\[itk\]"):
        import_sitk()
    with pytest.raises(ImportError, match=r"torchppm\[itk\]"):
        write_itk_displacement(tmp_path / "a.nii.gz", np.zeros((4, 5, 2)))


# ----------------------------------------------------------------------------- points
def test_transform_points_forward_inverse(res):
    g = np.random.default_rng(0)
    ij = np.stack([g.integers(2, W - 2, 20), g.integers(2, H - 2, 20)], -1)
    p = ij.astype(np.float64)
    q = res.transform_points(p)
    # f at pixel centres is p + displacement
    np.testing.assert_allclose(q.detach().numpy(), p + res.displacement[0].numpy()[ij[:, 1], ij[:, 0]], atol=1e-9)
    back = res.transform_points(q.detach(), inverse=True)
    np.testing.assert_allclose(back.numpy(), p, atol=1e-7)
    assert q.shape == (20, 2) and back.dtype == torch.float64


def test_transform_points_spacing_and_errors(caplog):
    dom = Domain.from_shape(33, 65, spacing=(0.5, 2.0))
    m = PlanarMap(BSplineBasis(dom, (5, 5)))
    with torch.no_grad():
        m.affine[0, 0, 2] = 0.125  # 0.125 model units = 0.125 * 64 physical units along x
    assert m.domain.unit == 64.0
    np.testing.assert_allclose(transform_points(m, [[4.0, 10.0]]).tolist(), [[12.0, 10.0]])
    np.testing.assert_allclose(transform_points(m, [[4.0, 10.0]], units="pixel").tolist(), [[20.0, 10.0]])
    np.testing.assert_allclose(transform_points(m, [[12.0, 10.0]], inverse=True).tolist(), [[4.0, 10.0]])
    with pytest.raises(ValueError, match="points"):
        transform_points(m, [[float("nan"), 1.0]])
    with pytest.raises(ValueError, match="points"):
        transform_points(m, [[1.0, 2.0, 3.0]])
    with pytest.raises(ValueError, match="units"):
        transform_points(m, [[1.0, 2.0]], units="mm")
    with pytest.raises(TypeError, match="pmap"):
        transform_points("map", [[1.0, 2.0]])
    # a point outside f(domain) whose Newton iteration stalls is NaN, with a warning
    fold = PlanarMap(BSplineBasis(Domain.from_shape(17, 17), (5, 5)))
    with torch.no_grad():
        fold.affine[0, :, :2] = torch.tensor([[0.0, 0.0], [0.0, 1.0]], dtype=torch.float64)  # x collapses
    with caplog.at_level(logging.WARNING, logger="torchppm.transforms"):
        out = transform_points(fold, [[5.0, 3.0]], inverse=True)
    assert torch.isnan(out).all() and "no inverse" in caplog.text


def test_planarmap_warns_once_for_pixel_coordinates(caplog):
    m = PlanarMap(BSplineBasis(Domain.from_shape(64, 64), (5, 5)))
    with caplog.at_level(logging.WARNING, logger="torchppm.mapping"):
        assert m(torch.tensor([[0.5, 0.5], [1.2, 1.0]], dtype=torch.float64)).shape == (2, 2)
        assert not caplog.records  # near the domain: no warning
        out = m([[60.0, 60.0]])
        m([[60.0, 60.0]])
    assert out.tolist() == [[60.0, 60.0]]  # result unchanged
    assert len(caplog.records) == 1 and "model units" in caplog.text


# ----------------------------------------------------------------------------- CLI
def _write_png_pair(tmp_path):
    from torchppm.images import write_image

    f, m = tmp_path / "f.png", tmp_path / "m.png"
    write_image(str(f), torch.from_numpy(FIXED / FIXED.max())[None])
    write_image(str(m), torch.from_numpy(MOVING / MOVING.max())[None])
    return f, m


def test_cli_register_itk_transform_and_transform_points(tmp_path, capsys):
    f, mv = _write_png_pair(tmp_path)
    out = tmp_path / "o"
    rc = main(["register", str(f), str(mv), "--out", str(out / "w.png"), "--itk-transform", str(out / "t.nii.gz"),
               "--save-map", str(out / "map.pt"), "--field", str(out / "d.npy"), "--metric", "ssd", "--grid", "7",
               "--levels", "1", "--max-iter", "30", "--quiet"])
    assert rc in (0, 1)
    assert sorted(p.name for p in out.iterdir()) == ["d.npy", "map.pt", "t.nii.gz", "w.png"]
    d, meta = read_itk_displacement(out / "t.nii.gz")
    np.testing.assert_allclose(d.numpy(), np.load(out / "d.npy"), atol=1e-5)
    assert meta.spacing == (1.0, 1.0)
    # landmarks through the saved map and back
    pts = tmp_path / "pts.csv"
    pts.write_text("id,x,y\na,10,12\nb,30.5,20\n")
    assert main(["transform-points", str(out / "map.pt"), str(pts), "--out", str(tmp_path / "q.csv")]) == 0
    rows = list(csv.DictReader(open(tmp_path / "q.csv")))
    assert [r["id"] for r in rows] == ["a", "b"]
    q = np.array([[float(r["x"]), float(r["y"])] for r in rows])
    np.testing.assert_allclose(q[0], np.array([10.0, 12.0]) + np.load(out / "d.npy")[12, 10], atol=1e-5)
    capsys.readouterr()
    assert main(["transform-points", str(out / "map.pt"), str(tmp_path / "q.csv"), "--inverse"]) == 0
    back = list(csv.DictReader(capsys.readouterr().out.splitlines()))
    np.testing.assert_allclose([[float(r["x"]), float(r["y"])] for r in back], [[10, 12], [30.5, 20]], atol=1e-6)


def test_cli_errors(tmp_path, capsys):
    f, mv = _write_png_pair(tmp_path)
    rc = main(["register", str(f), str(mv), "--out", str(tmp_path / "w.png"), "--itk-transform",
               str(tmp_path / "t.gz"), "--quiet"])
    assert rc == 2 and "--itk-transform" in capsys.readouterr().err
    assert not (tmp_path / "w.png").exists()
    m = PlanarMap(BSplineBasis(Domain.from_shape(16, 16), (5, 5)))
    m.save(str(tmp_path / "map.pt"))
    for text, msg in (("x,z\n1,2\n", "columns x and y"), ("x,y\n1,nan\n", "not finite"), ("x,y\n1,a\n", "not a number"),
                      ("x,y\n", "no points"), ("x,y\n1\n", "fields")):
        (tmp_path / "p.csv").write_text(text)
        assert main(["transform-points", str(tmp_path / "map.pt"), str(tmp_path / "p.csv"),
                     "--out", str(tmp_path / "o.csv")]) == 2
        assert msg in capsys.readouterr().err
    assert not (tmp_path / "o.csv").exists()
    (tmp_path / "p.csv").write_text("x,y\n1,2\n")
    assert main(["transform-points", str(tmp_path / "p.csv"), str(tmp_path / "p.csv")]) == 2
    assert main(["transform-points", str(tmp_path / "map.pt"), str(tmp_path / "p.csv"),
                 "--out", str(tmp_path / "p.csv")]) == 2  # the input is never overwritten
    assert (tmp_path / "p.csv").read_text() == "x,y\n1,2\n"


def test_cli_qc_itk_field_and_layouts(tmp_path, capsys):
    d = np.zeros((20, 24, 2))
    d[:, 8:14, 0] = -2.0 * (np.arange(6) - 2.5)  # a strip that reverses x: folds
    write_itk_displacement(tmp_path / "f.mha", d, spacing=(0.5, 0.5))
    assert main(["qc", str(tmp_path / "f.mha"), "--report", str(tmp_path / "q.json")]) == 0
    import json

    ref = json.loads((tmp_path / "q.json").read_text())
    assert ref["folds"] > 0
    np.save(tmp_path / "yx.npy", np.moveaxis(d[..., ::-1], -1, 0))
    capsys.readouterr()
    assert ref["spacing"] == [0.5, 0.5]
    assert main(["qc", str(tmp_path / "yx.npy"), "--layout", "2hw-yx", "--spacing", "0.5", "0.5",
                 "--report", str(tmp_path / "r.json")]) == 0
    assert json.loads((tmp_path / "r.json").read_text()) == ref
    assert main(["qc", str(tmp_path / "yx.npy")]) == 0
    assert "note" in capsys.readouterr().err  # a guessed layout is said
    np.save(tmp_path / "amb.npy", np.zeros((2, 7, 2)))
    assert main(["qc", str(tmp_path / "amb.npy")]) == 2
    assert "--layout" in capsys.readouterr().err
    assert main(["qc", str(tmp_path / "f.mha"), "--layout", "hw2-xy"]) == 2


def test_cli_register_medical_images_keeps_their_geometry(tmp_path):
    m = ImageMeta(spacing=(0.5, 2.0), origin=(3.0, -1.0))
    for arr, name in ((FIXED, "f.mha"), (MOVING, "m.nii.gz")):
        sitk.WriteImage(_sitk_image((arr * 3000).astype(np.int16), m), str(tmp_path / name))
    rc = main(["register", str(tmp_path / "f.mha"), str(tmp_path / "m.nii.gz"), "--out", str(tmp_path / "w.png"),
               "--itk-transform", str(tmp_path / "t.nrrd"), "--field", str(tmp_path / "d.npy"), "--metric", "ssd",
               "--grid", "7", "--levels", "1", "--max-iter", "10", "--quiet"])
    assert rc in (0, 1)
    d, meta = read_itk_displacement(tmp_path / "t.nrrd")
    assert meta.spacing == m.spacing and meta.origin == m.origin
    np.testing.assert_allclose(d.numpy(), np.load(tmp_path / "d.npy"), atol=1e-5)
