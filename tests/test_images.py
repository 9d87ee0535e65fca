"""torchppm.images: PNG / TIFF / ITK formats, intensity scaling, geometry, slices, errors."""
from __future__ import annotations

import sys

import numpy as np
import pytest
import torch

from torchppm.images import ImageMeta, read_image, read_mask, write_image


def _ramp(h: int = 6, w: int = 7) -> np.ndarray:
    return np.arange(h * w, dtype=np.float64).reshape(h, w)


# ----------------------------------------------------------------------------- PNG
def test_png_8bit_unchanged(tmp_path):
    from skimage import io, util

    g = np.random.default_rng(0)
    grey = g.integers(0, 256, (9, 11), dtype=np.uint8)
    rgba = g.integers(0, 256, (9, 11, 4), dtype=np.uint8)
    io.imsave(tmp_path / "g.png", grey, check_contrast=False)
    io.imsave(tmp_path / "c.png", rgba, check_contrast=False)
    img, meta = read_image(tmp_path / "g.png", with_meta=True)
    assert img.shape == (1, 9, 11) and img.dtype == torch.float32
    np.testing.assert_array_equal(img[0].numpy(), util.img_as_float32(grey))  # the same numbers as before
    assert meta == ImageMeta(intensity_scale=255.0)
    c = read_image(str(tmp_path / "c.png"))
    assert c.shape == (4, 9, 11)
    np.testing.assert_array_equal(c.numpy(), np.moveaxis(util.img_as_float32(rgba), -1, 0))


def test_png_16bit_scaled_by_its_max(tmp_path):
    from skimage import io

    raw = (_ramp() * 4000 / 41).astype(np.uint16)  # 12-bit data in a 16-bit file
    io.imsave(tmp_path / "a.png", raw, check_contrast=False)
    img, meta = read_image(tmp_path / "a.png", with_meta=True)
    assert float(img.max()) == 1.0 and meta.intensity_scale == float(raw.max())
    np.testing.assert_allclose(img[0].numpy() * meta.intensity_scale, raw, rtol=1e-6)
    io.imsave(tmp_path / "z.png", np.zeros((4, 4), np.uint16), check_contrast=False)
    z, mz = read_image(tmp_path / "z.png", with_meta=True)
    assert float(z.abs().max()) == 0.0 and mz.intensity_scale == 1.0


# ----------------------------------------------------------------------------- TIFF
def test_tiff_pages_planar_float(tmp_path):
    import tifffile

    stack = np.stack([_ramp() + 100 * k for k in range(3)]).astype(np.uint16)
    tifffile.imwrite(tmp_path / "s.tif", stack, photometric="minisblack")
    with pytest.raises(ValueError, match="slice_index"):
        read_image(tmp_path / "s.tif")
    p1, m1 = read_image(tmp_path / "s.tif", slice_index=1, with_meta=True)
    np.testing.assert_allclose(p1[0].numpy() * m1.intensity_scale, stack[1], rtol=1e-6)
    for bad in (3, -1):
        with pytest.raises(ValueError, match="slice_index"):
            read_image(tmp_path / "s.tif", slice_index=bad)
    with pytest.raises(TypeError, match="slice_index"):
        read_image(tmp_path / "s.tif", slice_index=1.0)
    rgb = np.random.default_rng(1).integers(0, 256, (3, 6, 7), dtype=np.uint8)
    tifffile.imwrite(tmp_path / "p.tif", rgb, photometric="rgb", planarconfig="separate")
    from skimage import util

    np.testing.assert_array_equal(read_image(tmp_path / "p.tif").numpy(), util.img_as_float32(rgb))
    tifffile.imwrite(tmp_path / "f.tif", (_ramp() * 0.5).astype(np.float32))
    f, mf = read_image(tmp_path / "f.tif", with_meta=True)
    assert float(f.max()) == 20.5 and mf.intensity_scale == 1.0  # floats keep their values
    one = read_image(tmp_path / "f.tif", slice_index=0)
    assert torch.equal(one, f)


# ----------------------------------------------------------------------------- ITK
@pytest.fixture
def sitk():
    return pytest.importorskip("SimpleITK", reason="SimpleITK (torchppm[itk]) is not installed")


@pytest.mark.parametrize("ext", [".nii.gz", ".nii", ".mha", ".nrrd"])
def test_itk_2d_geometry_and_intensities(sitk, tmp_path, ext):
    raw = (_ramp() - 20).astype(np.int16)  # signed, as CT
    img = sitk.GetImageFromArray(raw)
    img.SetSpacing((0.5, 2.0))
    img.SetOrigin((3.0, -1.0))
    img.SetDirection((0.0, -1.0, 1.0, 0.0))
    sitk.WriteImage(img, str(tmp_path / f"a{ext}"))
    t, meta = read_image(tmp_path / f"a{ext}", with_meta=True)
    assert t.shape == (1, 6, 7)
    assert meta.spacing == (0.5, 2.0) and meta.origin == (3.0, -1.0)
    np.testing.assert_allclose(meta.direction, (0.0, -1.0, 1.0, 0.0), atol=1e-12)
    assert meta.intensity_scale == 21.0 and float(t.min()) == float(np.float32(-20.0 / 21.0)) and float(t.max()) == 1.0
    # the physical point of a pixel as ITK computes it
    pt = img.TransformIndexToPhysicalPoint((2, 3))
    np.testing.assert_allclose(meta.pixel_to_physical([[2.0, 3.0]])[0], pt, atol=1e-12)
    np.testing.assert_allclose(meta.physical_to_pixel([pt])[0], [2.0, 3.0], atol=1e-12)


def test_itk_volumes_need_a_slice(sitk, tmp_path):
    vol = np.stack([_ramp() + 10 * k for k in range(4)]).astype(np.float32)  # (z, y, x)
    img = sitk.GetImageFromArray(vol)
    img.SetSpacing((0.5, 0.25, 3.0))
    img.SetOrigin((1.0, 2.0, 5.0))
    sitk.WriteImage(img, str(tmp_path / "v.nii.gz"))
    with pytest.raises(ValueError, match="slice_index"):
        read_image(tmp_path / "v.nii.gz")
    s, meta = read_image(tmp_path / "v.nii.gz", slice_index=2, with_meta=True)
    np.testing.assert_array_equal(s[0].numpy(), vol[2])
    assert meta.spacing == (0.5, 0.25) and meta.origin == (1.0, 2.0)
    with pytest.raises(ValueError, match="slice_index"):
        read_image(tmp_path / "v.nii.gz", slice_index=4)
    # a volume of one slice is a 2-D image
    sitk.WriteImage(sitk.GetImageFromArray(vol[:1]), str(tmp_path / "one.mha"))
    assert read_image(tmp_path / "one.mha").shape == (1, 6, 7)
    # 4-D: refused
    sitk.WriteImage(sitk.Image([4, 3, 2, 2], sitk.sitkFloat32), str(tmp_path / "t.nii"))
    with pytest.raises(ValueError, match="4-D"):
        read_image(tmp_path / "t.nii")
    # vector pixels are channels
    rgb = np.random.default_rng(2).integers(0, 256, (6, 7, 3), dtype=np.uint8)
    sitk.WriteImage(sitk.GetImageFromArray(rgb, isVector=True), str(tmp_path / "c.mha"))
    from skimage import util

    np.testing.assert_array_equal(read_image(tmp_path / "c.mha").numpy(), np.moveaxis(util.img_as_float32(rgb), -1, 0))


def test_itk_without_simpleitk(monkeypatch, tmp_path):
    (tmp_path / "a.nii.gz").write_bytes(b"not read")
    monkeypatch.setitem(sys.modules, "SimpleITK", None)
    with pytest.raises(ImportError, match=r"torchppm\[itk\]"):
        read_image(tmp_path / "a.nii.gz")


# ----------------------------------------------------------------------------- errors
def test_bad_files_and_meta(tmp_path, sitk):
    with pytest.raises(ValueError, match="no such file"):
        read_image(tmp_path / "missing.png")
    (tmp_path / "bad.png").write_bytes(b"garbage")
    with pytest.raises(ValueError, match="cannot read"):
        read_image(tmp_path / "bad.png")
    (tmp_path / "bad.mha").write_bytes(b"garbage")
    with pytest.raises(ValueError, match="cannot read"):
        read_image(tmp_path / "bad.mha")
    write_image(str(tmp_path / "a.png"), torch.zeros(1, 4, 4))
    with pytest.raises(ValueError, match="slice_index"):
        read_image(tmp_path / "a.png", slice_index=1)
    for sp in ((0.0, 1.0), (1.0, -2.0), (float("nan"), 1.0)):
        with pytest.raises(ValueError, match="spacing"):
            ImageMeta(spacing=sp)
    with pytest.raises(TypeError, match="spacing"):
        ImageMeta(spacing="1")
    with pytest.raises(ValueError, match="origin"):
        ImageMeta(origin=(0.0, float("nan")))
    with pytest.raises(ValueError, match="direction"):
        ImageMeta(direction=(1.0, 2.0, 2.0, 4.0))


def test_cli_medical_image_without_simpleitk(monkeypatch, tmp_path, capsys):
    from torchppm.cli import main

    (tmp_path / "f.nii.gz").write_bytes(b"x")
    write_image(str(tmp_path / "m.png"), torch.zeros(1, 8, 8))
    monkeypatch.setitem(sys.modules, "SimpleITK", None)
    assert main(["register", str(tmp_path / "f.nii.gz"), str(tmp_path / "m.png"), "--out",
                 str(tmp_path / "w.png"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "torchppm[itk]" in err and "internal error" not in err


# ----------------------------------------------------------------------------- masks
def test_read_mask_images_nonzero_is_inside(tmp_path):
    """0 / 1 label PNGs (1 is 1/255 after scaling), 0 / 255, 16-bit and multi-label masks: non-zero inside."""
    from skimage import io

    lab = np.zeros((5, 6), np.uint8)
    lab[1:4, 2:5] = 1
    lab[0, 0] = 3   # another label
    want = (lab > 0).astype(np.float64)
    for name, arr in (("l01.png", lab), ("l255.png", lab * 85), ("l16.png", lab.astype(np.uint16) * 1000)):
        io.imsave(tmp_path / name, arr, check_contrast=False)
        got = read_mask(tmp_path / name)
        assert got.dtype == np.float64 and np.array_equal(got, want), name
    rgb = np.zeros((5, 6, 3), np.uint8)
    rgb[2, 3, 1] = 1   # one channel of one pixel
    io.imsave(tmp_path / "c.png", rgb, check_contrast=False)
    assert np.argwhere(read_mask(tmp_path / "c.png")).tolist() == [[2, 3]]
    # with alpha: a colour channel and the alpha non-zero (black on opaque, white on transparent)
    rgba = np.zeros((5, 6, 4), np.uint8)
    rgba[..., 3] = 255
    rgba[1, 2, :3] = 200
    io.imsave(tmp_path / "a.png", rgba, check_contrast=False)
    assert np.argwhere(read_mask(tmp_path / "a.png")).tolist() == [[1, 2]]
    la = np.zeros((5, 6, 2), np.uint8)
    la[..., 0] = 255
    la[4, 5, 1] = 255
    io.imsave(tmp_path / "la.png", la, check_contrast=False)
    assert np.argwhere(read_mask(tmp_path / "la.png")).tolist() == [[4, 5]]


def test_read_mask_npy_weights_and_errors(tmp_path):
    w = np.linspace(0.0, 1.0, 12).reshape(1, 3, 4)
    np.save(tmp_path / "w.npy", w)
    assert np.array_equal(read_mask(tmp_path / "w.npy"), w[0])   # soft weights kept
    np.save(tmp_path / "b.npy", w[0] > 0.5)
    assert np.array_equal(read_mask(tmp_path / "b.npy"), (w[0] > 0.5).astype(np.float64))
    np.save(tmp_path / "z.npy", np.zeros((3, 4)))
    np.save(tmp_path / "v.npy", np.ones((2, 3, 4)))
    np.save(tmp_path / "o.npy", np.array([None, 1], dtype=object))
    for f, msg in (("z.npy", "--fixed-mask: .* selects no pixel"), ("v.npy", r"--fixed-mask: expected an \(H, W\)"),
                   ("none.npy", "--fixed-mask: no such file"), ("none.png", "--fixed-mask: no such file"),
                   ("o.npy", "--fixed-mask: cannot read")):
        with pytest.raises(ValueError, match=msg):
            read_mask(tmp_path / f, "--fixed-mask")


def test_read_mask_nifti_segmentation(sitk, tmp_path):
    """A NIfTI segmentation (labels 0, 1, 2 as integers) through SimpleITK: every label inside."""
    lab = np.zeros((6, 7), np.int16)
    lab[1:3, 1:4], lab[4, 5] = 1, 2
    img = sitk.GetImageFromArray(lab)
    img.SetSpacing((0.5, 2.0))
    sitk.WriteImage(img, str(tmp_path / "seg.nii.gz"))
    assert np.array_equal(read_mask(tmp_path / "seg.nii.gz"), (lab > 0).astype(np.float64))
