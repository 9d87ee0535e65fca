"""torchppm.resample: a moving image on another pixel grid (size, spacing, origin, direction)
brought onto the fixed image's in physical space, and `torchppm register` / batch runs on such pairs."""
from __future__ import annotations

import logging

import numpy as np
import pytest
import torch

from torchppm.images import ImageMeta
from torchppm.resample import onto_fixed_grid, onto_fixed_grid_inputs, resample_onto, same_grid, source_coordinates


def _smooth(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """A smooth test image as a function of physical coordinates."""
    return 0.5 + 0.3 * np.sin(0.21 * x + 0.1) * np.cos(0.17 * y - 0.3) + 0.1 * np.sin(0.05 * x * y / 7.0)


def _on(shape, meta: ImageMeta) -> np.ndarray:
    ys, xs = np.mgrid[0:shape[0], 0:shape[1]].astype(np.float64)
    p = meta.pixel_to_physical(np.stack([xs, ys], -1))
    return _smooth(p[..., 0], p[..., 1])


FIXED = ImageMeta(spacing=(1.0, 1.0), origin=(12.0, 10.0))
MOVINGS = [
    ImageMeta(),                                                   # another origin (and size)
    ImageMeta(spacing=(0.8, 1.25), origin=(2.0, 3.0)),             # another spacing
    ImageMeta(spacing=(1.0, 1.0), origin=(70.0, 2.0), direction=(0.0, -1.0, 1.0, 0.0)),   # rotated 90 degrees
]


def test_source_coordinates_are_the_same_physical_points():
    g = torch.Generator().manual_seed(0)
    m = ImageMeta(spacing=(0.7, 1.3), origin=(-4.0, 2.5), direction=(0.8, -0.6, 0.6, 0.8))
    c = source_coordinates((5, 7), FIXED, m)
    ys, xs = np.mgrid[0:5, 0:7].astype(np.float64)
    np.testing.assert_allclose(m.pixel_to_physical(c), FIXED.pixel_to_physical(np.stack([xs, ys], -1)), atol=1e-12)
    assert same_grid((5, 7), m, (5, 7), ImageMeta(spacing=(0.7, 1.3), origin=(-4.0, 2.5),
                                                   direction=(0.8, -0.6, 0.6, 0.8)))
    assert not same_grid((5, 7), m, (5, 7), FIXED) and not same_grid((5, 7), FIXED, (5, 8), FIXED)
    del g


@pytest.mark.parametrize("moving_meta", MOVINGS)
def test_resampled_image_matches_the_function_at_the_fixed_points(moving_meta):
    """Linear resampling of a smooth image: within its interpolation error of the values at the
    fixed grid's physical points; the inside mask is the fixed pixels the moving grid covers."""
    shape_m = (70, 76)
    mv = torch.as_tensor(_on(shape_m, moving_meta), dtype=torch.float32)[None]
    out, mask, _, meta = onto_fixed_grid((48, 56), FIXED, mv, moving_meta)
    want = _on((48, 56), FIXED)
    c = source_coordinates((48, 56), FIXED, moving_meta)
    inside = (c[..., 0] >= -0.5) & (c[..., 0] <= 75.5) & (c[..., 1] >= -0.5) & (c[..., 1] <= 69.5)
    got_inside = np.ones((48, 56), bool) if mask is None else mask.numpy() > 0
    np.testing.assert_array_equal(got_inside, inside)
    assert inside.mean() > 0.5
    err = np.abs(out[0].numpy() - want)[inside]
    assert err.max() < 0.02, err.max()
    assert np.abs(out[0].numpy()[~inside]).max(initial=0.0) == 0.0
    assert (meta.spacing, meta.origin, meta.direction) == (FIXED.spacing, FIXED.origin, FIXED.direction)


def test_same_grid_is_a_no_op_and_masks_points_follow():
    mv = torch.rand(1, 6, 8, generator=torch.Generator().manual_seed(1))
    mask = np.ones((6, 8))
    out, m, p, meta = onto_fixed_grid((6, 8), FIXED, mv, FIXED, mask, np.zeros((1, 2)))
    assert out is mv and m is mask and meta is FIXED
    # a moving image at twice the spacing: its mask sampled (nearest) and cut to what it covers
    mm = np.zeros((6, 8))
    mm[:, :4] = 1.0
    kw = {"moving_mask": mm, "landmarks": (np.zeros((1, 2)), np.array([[3.0, 1.0]]))}
    out, meta = onto_fixed_grid_inputs((10, 12), ImageMeta(), mv, ImageMeta(spacing=(2.0, 2.0), origin=(0.25, 0.25)),
                                       kw)
    assert tuple(out.shape) == (1, 10, 12)
    np.testing.assert_allclose(kw["landmarks"][1], [[6.25, 2.25]])
    want = np.zeros((10, 12))
    want[:, :8] = 1.0   # fixed x -> moving x / 2 - 0.125: the nearest of x <= 7 is a column < 4; all inside
    np.testing.assert_array_equal(kw["moving_mask"].numpy(), want)
    with pytest.raises(ValueError, match="mode"):
        resample_onto(mv, np.zeros((2, 2, 2)), "nope")
    with pytest.raises(ValueError, match="coords"):
        resample_onto(mv, np.zeros((2, 2)))
    with pytest.raises(TypeError, match="moving"):
        onto_fixed_grid((6, 8), FIXED, mv.numpy(), FIXED)
    with pytest.raises(TypeError, match="moving_meta"):
        onto_fixed_grid((6, 8), FIXED, mv, None)
    with pytest.raises(ValueError, match="moving_mask"):
        onto_fixed_grid((6, 8), FIXED, mv, ImageMeta(), np.ones((3, 3)))


def _write(sitk, path, arr, meta: ImageMeta):
    img = sitk.GetImageFromArray(arr.astype(np.float32))
    img.SetSpacing(meta.spacing)
    img.SetOrigin(meta.origin)
    img.SetDirection(meta.direction)
    sitk.WriteImage(img, str(path))
    return str(path)


@pytest.mark.parametrize("moving_meta, shape", [(MOVINGS[0], (70, 76)), (MOVINGS[1], (70, 76)),
                                                 (MOVINGS[1], (48, 56))])
def test_cli_and_batch_register_images_on_other_grids(tmp_path, caplog, moving_meta, shape):
    """The same physical image on two grids (another size; another spacing of the same size):
    `register` resamples the moving one (another size raised a shape mismatch before; another
    spacing was registered pixel to pixel from the pixel identity: EPE 26 px here, a 12.5 px
    shift and a 1.25 / 0.8 stretch in pixels, which K = 1.2 cannot hold either), finds
    about the identity and writes an ITK transform that maps the fixed image's physical points
    onto themselves; a batch run does the same, its ground truth (fixed pixels -> moving pixels)
    brought onto the fixed grid for the EPE."""
    sitk = pytest.importorskip("SimpleITK", reason="SimpleITK (torchppm[itk]) is not installed")
    from torchppm.batch.task import run_pair
    from torchppm.cli import main

    f = _write(sitk, tmp_path / "f.mha", 1000 * _on((48, 56), FIXED), FIXED)
    m = _write(sitk, tmp_path / "m.nii.gz", 1000 * _on(shape, moving_meta), moving_meta)
    opts = ["--grid", "7", "--levels", "2", "--max-iter", "40", "--K", "1.2", "--quiet"]
    with caplog.at_level(logging.INFO, logger="torchppm"):
        rc = main(["register", f, m, "--out", str(tmp_path / "w.png"), "--field", str(tmp_path / "d.npy"),
                   "--itk-transform", str(tmp_path / "t.mha"), *opts])
    assert rc == 0 and "resampled onto the fixed image's grid" in caplog.text
    d = np.load(tmp_path / "d.npy")
    assert np.median(np.abs(d[8:-8, 8:-8])) < 0.1, np.abs(d).max()
    T = sitk.DisplacementFieldTransform(sitk.ReadImage(str(tmp_path / "t.mha"), sitk.sitkVectorFloat64))
    for px in ((20.0, 20.0), (30.0, 24.0)):
        p = FIXED.pixel_to_physical(np.array(px))
        assert np.abs(np.array(T.TransformPoint(tuple(p))) - p).max() < 0.2
    # the batch: ground truth in the moving image's pixels
    ys, xs = np.mgrid[0:48, 0:56].astype(np.float64)
    grid = np.stack([xs, ys], -1)
    gt = moving_meta.physical_to_pixel(FIXED.pixel_to_physical(grid)) - grid
    np.save(tmp_path / "gt.npy", gt)
    rec = run_pair({"id": "p", "fixed": f, "moving": m, "ground_truth": str(tmp_path / "gt.npy")},
                   str(tmp_path / "out"), dict(grid=7, levels=2, max_iter=40, K=1.2, threads=1))
    assert rec["status"] == "ok", rec
    assert rec["epe_mean"] < 0.1 and np.abs(gt).max() > 5   # (the grids are far apart in pixels)


def test_grids_that_differ_by_their_origin_stay_pixel_to_pixel():
    """Same size, spacing and direction, another origin: the moving image as it is (the pixel
    steps are the same physical steps; the geometry goes to the outputs)."""
    mv = torch.rand(1, 6, 8, generator=torch.Generator().manual_seed(2))
    kw = {"landmarks": (np.zeros((1, 2)), np.array([[3.0, 1.0]]))}
    meta = ImageMeta(spacing=(0.5, 2.0), origin=(3.0, 1.0))
    out, got = onto_fixed_grid_inputs((6, 8), ImageMeta(spacing=(0.5, 2.0), origin=(-4.0, 9.0)), mv, meta, kw)
    assert out is mv and got is meta and kw["landmarks"][1].tolist() == [[3.0, 1.0]]
    out, got = onto_fixed_grid_inputs((6, 8), ImageMeta(spacing=(0.5, 1.0)), mv, meta, kw)
    assert tuple(out.shape) == (1, 6, 8) and got.spacing == (0.5, 1.0)   # another spacing: resampled


def test_grids_that_differ_by_their_origin_start_from_the_physical_identity(tmp_path, caplog):
    """Same size, spacing and direction, the moving image's origin 10.5 px / 7 px away: the CLI
    starts from the shift between the grids (the physical identity) and finds it, where from the
    pixel identity (and with init="affine") it ended at a median (-3.7, -11.6) px, a wrong
    alignment; the ITK transform maps physical points onto themselves."""
    sitk = pytest.importorskip("SimpleITK", reason="SimpleITK (torchppm[itk]) is not installed")
    from torchppm.cli import main
    from torchppm.resample import origin_shift

    meta_m = ImageMeta(spacing=(1.0, 1.0), origin=(1.5, 3.0))
    f = _write(sitk, tmp_path / "f.mha", 1000 * _on((48, 56), FIXED), FIXED)
    m = _write(sitk, tmp_path / "m.mha", 1000 * _on((48, 56), meta_m), meta_m)
    start = origin_shift(FIXED, meta_m)
    assert start[:, 2].tolist() == [10.5, 7.0]
    args = ["register", f, m, "--field", str(tmp_path / "d.npy"), "--itk-transform", str(tmp_path / "t.mha"),
            "--grid", "7", "--levels", "2", "--max-iter", "40", "--quiet"]
    with caplog.at_level(logging.INFO, logger="torchppm"):
        assert main([*args, "--out", str(tmp_path / "w.png")]) == 0
    assert "starts from the physical identity" in caplog.text
    d = np.load(tmp_path / "d.npy")
    np.testing.assert_allclose(np.median(d[8:-8, 8:-8].reshape(-1, 2), 0), [10.5, 7.0], atol=0.05)
    T = sitk.DisplacementFieldTransform(sitk.ReadImage(str(tmp_path / "t.mha"), sitk.sitkVectorFloat64))
    p = FIXED.pixel_to_physical(np.array([25.0, 22.0]))
    assert np.abs(np.array(T.TransformPoint(tuple(p))) - p).max() < 0.05
    # an affine stage asked for keeps its own start
    kw = {"init": "affine"}
    onto_fixed_grid_inputs((48, 56), FIXED, torch.zeros(1, 48, 56) + 1.0, meta_m, kw)
    assert kw == {"init": "affine"}
