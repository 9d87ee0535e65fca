"""Physical points of maps registered on medical images: ITK's (origin + direction (index * spacing)), as SimpleITK."""
from __future__ import annotations

import csv

import numpy as np
import pytest
import torch

from torchppm import BSplineBasis, Domain, PlanarMap
from torchppm.cli import main
from torchppm.images import ImageMeta
from torchppm.transforms import transform_points

sitk = pytest.importorskip("SimpleITK", reason="SimpleITK (torchppm[itk]) is not installed")

H, W = 40, 48
_YS, _XS = np.mgrid[0:H, 0:W].astype(np.float64)
_C, _S = np.cos(np.deg2rad(30.0)), np.sin(np.deg2rad(30.0))
#: anisotropic spacing, non-zero origins (different for the two images) and a rotated direction
FIXED_META = ImageMeta(spacing=(0.5, 1.5), origin=(10.0, -5.0), direction=(_C, -_S, _S, _C))
MOVING_META = ImageMeta(spacing=(0.5, 1.5), origin=(12.5, -3.0), direction=(_C, -_S, _S, _C))
PIXELS = np.array([[10.0, 20.0], [30.5, 12.25], [5.0, 33.0], [40.0, 8.0]])


def _blob(cx: float, cy: float) -> np.ndarray:
    return 1000.0 * (np.exp(-((_XS - cx) ** 2 + (_YS - cy) ** 2) / 40.0)
                     + 0.6 * np.exp(-((_XS - cx - 8) ** 2 + (_YS - cy + 5) ** 2) / 20.0))


def _sitk_image(arr: np.ndarray, meta: ImageMeta):
    img = sitk.GetImageFromArray(arr.astype(np.float32))
    img.SetSpacing(meta.spacing)
    img.SetOrigin(meta.origin)
    img.SetDirection(meta.direction)
    return img


def _points_csv(path, pts) -> str:
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["id", "x", "y"])
        w.writerows([[f"p{i}", repr(float(x)), repr(float(y))] for i, (x, y) in enumerate(pts)])
    return str(path)


def _run_points(capsys, *args) -> np.ndarray:
    capsys.readouterr()
    assert main(["transform-points", *args]) == 0
    return np.array([[float(r["x"]), float(r["y"])] for r in csv.DictReader(capsys.readouterr().out.splitlines())])


@pytest.fixture(scope="module")
def registered(tmp_path_factory):
    d = tmp_path_factory.mktemp("phys")
    fixed, moving = _sitk_image(_blob(20.0, 18.0), FIXED_META), _sitk_image(_blob(22.5, 16.8), MOVING_META)
    sitk.WriteImage(fixed, str(d / "f.nii.gz"))
    sitk.WriteImage(moving, str(d / "m.nii.gz"))
    rc = main(["register", str(d / "f.nii.gz"), str(d / "m.nii.gz"), "--out", str(d / "w.png"),
               "--save-map", str(d / "map.pt"), "--field", str(d / "d.npy"), "--itk-transform", str(d / "t.nii.gz"),
               "--metric", "ssd", "--grid", "7", "--levels", "1", "--max-iter", "30", "--quiet"])
    assert rc in (0, 1)
    assert float(np.abs(np.load(d / "d.npy")).max()) > 1.0  # it moved
    return d, fixed, moving


def test_saved_map_keeps_the_images_geometry(registered):
    d, _, _ = registered
    pmap = PlanarMap.load(str(d / "map.pt"))
    f, m = pmap.image_meta
    assert (f.spacing, f.origin) == (FIXED_META.spacing, FIXED_META.origin)
    assert (m.spacing, m.origin) == (MOVING_META.spacing, MOVING_META.origin)
    np.testing.assert_allclose(f.direction, FIXED_META.direction, atol=1e-12)


def test_physical_points_are_sitk_physical_points(registered, tmp_path, capsys):
    d, fixed, moving = registered
    mp = str(d / "map.pt")
    q_px = _run_points(capsys, mp, _points_csv(tmp_path / "px.csv", PIXELS), "--units", "pixel")
    phys = [fixed.TransformContinuousIndexToPhysicalPoint(tuple(p)) for p in PIXELS]
    q = _run_points(capsys, mp, _points_csv(tmp_path / "ph.csv", phys))  # --units physical, the default
    want = np.array([moving.TransformContinuousIndexToPhysicalPoint(tuple(p)) for p in q_px])
    np.testing.assert_allclose(q, want, atol=1e-9)
    assert np.abs(q - np.asarray(phys)).max() > 2.0  # not the identity: the map and the origins moved them
    # the way back: moving physical points -> fixed physical points of the pixel-unit inverse
    back_px = _run_points(capsys, mp, _points_csv(tmp_path / "qpx.csv", q_px), "--units", "pixel", "--inverse")
    back = _run_points(capsys, mp, _points_csv(tmp_path / "q.csv", q), "--inverse")
    want_back = np.array([fixed.TransformContinuousIndexToPhysicalPoint(tuple(p)) for p in back_px])
    np.testing.assert_allclose(back, want_back, atol=1e-9)
    np.testing.assert_allclose(back, phys, atol=1e-6)


def test_physical_points_agree_with_the_itk_transform(registered, tmp_path, capsys):
    """At pixel centres the ITK displacement field is exact: its TransformPoint is the map."""
    d, fixed, _ = registered
    T = sitk.DisplacementFieldTransform(sitk.ReadImage(str(d / "t.nii.gz"), sitk.sitkVectorFloat64))
    centres = np.array([[10.0, 20.0], [30.0, 12.0], [5.0, 33.0]])
    phys = [fixed.TransformContinuousIndexToPhysicalPoint(tuple(p)) for p in centres]
    q = _run_points(capsys, str(d / "map.pt"), _points_csv(tmp_path / "ph.csv", phys))
    np.testing.assert_allclose(q, [T.TransformPoint(p) for p in phys], atol=1e-4)


def test_pixel_units_are_unchanged(registered, tmp_path, capsys):
    d, _, _ = registered
    disp = np.load(d / "d.npy")
    centres = np.array([[10.0, 20.0], [30.0, 12.0]])
    q = _run_points(capsys, str(d / "map.pt"), _points_csv(tmp_path / "px.csv", centres), "--units", "pixel")
    np.testing.assert_allclose(q, centres + disp[centres[:, 1].astype(int), centres[:, 0].astype(int)], atol=1e-5)


# ----------------------------------------------------------------------------- library
def _shift_map(spacing=None) -> PlanarMap:
    m = PlanarMap(BSplineBasis(Domain.from_shape(33, 65, spacing=spacing), (5, 5)))
    with torch.no_grad():
        m.affine[0, 0, 2] = 0.125  # 8 pixels along x for unit spacing
    return m


def test_transform_points_with_meta_matches_image_meta():
    m = _shift_map()
    g = np.random.default_rng(0)
    px = np.stack([g.uniform(0, 64, 6), g.uniform(0, 32, 6)], -1)
    phys = FIXED_META.pixel_to_physical(px)
    out = transform_points(m, phys, meta=FIXED_META, moving_meta=MOVING_META)
    np.testing.assert_allclose(out.detach().numpy(), MOVING_META.pixel_to_physical(px + [8.0, 0.0]), atol=1e-10)
    back = transform_points(m, out, inverse=True, meta=FIXED_META, moving_meta=MOVING_META)
    np.testing.assert_allclose(back.detach().numpy(), phys, atol=1e-8)
    # units="pixel" ignores the geometry
    in_px = transform_points(m, px, units="pixel", meta=FIXED_META).detach().numpy()
    np.testing.assert_allclose(in_px, px + [8.0, 0.0], atol=1e-10)


def test_map_without_geometry_keeps_the_domain_frame(tmp_path):
    m = _shift_map(spacing=(0.5, 2.0))  # unit 64: 8 physical units along x
    np.testing.assert_allclose(transform_points(m, [[4.0, 10.0]]).detach().numpy(), [[12.0, 10.0]])
    m.save(str(tmp_path / "a.pt"))
    loaded = PlanarMap.load(str(tmp_path / "a.pt"))
    assert loaded.image_meta is None
    np.testing.assert_allclose(transform_points(loaded, [[4.0, 10.0]]).detach().numpy(), [[12.0, 10.0]])
    # saved with a geometry (moving defaults to fixed); saved again, the geometry stays
    meta = ImageMeta(spacing=(0.5, 2.0), origin=(100.0, 0.0))
    m.save(str(tmp_path / "b.pt"), meta=meta)
    b = PlanarMap.load(str(tmp_path / "b.pt"))
    assert b.image_meta == (meta, meta)
    b.save(str(tmp_path / "c.pt"))
    assert PlanarMap.load(str(tmp_path / "c.pt")).image_meta == (meta, meta)
    np.testing.assert_allclose(transform_points(b, [[104.0, 10.0]]).detach().numpy(), [[112.0, 10.0]])


def test_geometry_arguments_are_checked(tmp_path):
    m = _shift_map()
    with pytest.raises(TypeError, match="meta"):
        transform_points(m, [[1.0, 2.0]], meta={"spacing": (1, 1)})
    with pytest.raises(TypeError, match="moving_meta"):
        transform_points(m, [[1.0, 2.0]], meta=FIXED_META, moving_meta="x")
    with pytest.raises(ValueError, match="moving_meta"):
        transform_points(m, [[1.0, 2.0]], moving_meta=MOVING_META)
    with pytest.raises(TypeError, match="meta"):
        m.save(str(tmp_path / "m.pt"), meta=(1.0, 1.0))
    assert not (tmp_path / "m.pt").exists()
    bad = torch.load(_saved(m, tmp_path), weights_only=True)
    bad["geometry"] = {"fixed": {"spacing": [1.0, 1.0]}, "moving": [1]}
    torch.save(bad, tmp_path / "bad.pt")
    with pytest.raises(ValueError, match="malformed PlanarMap: 'geometry'"):
        PlanarMap.load(str(tmp_path / "bad.pt"))


def _saved(m: PlanarMap, tmp_path) -> str:
    p = str(tmp_path / "ok.pt")
    m.save(p, meta=FIXED_META)
    return p
