"""8-bit image outputs of images whose values are not in [0, 1]: rescaled from the input's range, not clipped."""
from __future__ import annotations

import logging

import numpy as np
import pytest
import torch

from torchppm.cli import main
from torchppm.images import display_range, write_image

H, W = 48, 56
_YS, _XS = np.mgrid[0:H, 0:W].astype(np.float64)
#: a smooth pattern in [0, 1] that spans it (min 0, max 1)
PATTERN = 0.5 + 0.5 * np.sin(_XS / 6.0) * np.cos(_YS / 7.0)
PATTERN = (PATTERN - PATTERN.min()) / (PATTERN.max() - PATTERN.min())


def _image_logs(caplog) -> list:
    return [r.getMessage() for r in caplog.records if r.name == "torchppm.images"]


def _png8(path) -> np.ndarray:
    from skimage import io

    a = io.imread(str(path))
    assert a.dtype == np.uint8
    return a.astype(np.float64)


# ----------------------------------------------------------------------------- library
def test_display_range_rule():
    g = torch.Generator().manual_seed(0)
    assert display_range(torch.rand(5, 5, generator=g)) == (0.0, 1.0)
    assert display_range(torch.tensor([[0.25, 0.5]])) == (0.0, 1.0)  # inside [0, 1]: never stretched
    assert display_range(torch.tensor([[-0.5, 0.5]]), np.array([[0.0, 3.0]])) == (-0.5, 3.0)  # joint
    with pytest.raises(TypeError, match=r"images\[1\]"):
        display_range(torch.zeros(2, 2), [[1.0]])
    with pytest.raises(ValueError, match=r"images\[0\]"):
        display_range(torch.tensor([[float("nan"), 1.0]]))
    with pytest.raises(ValueError, match="images"):
        display_range()


def test_in_range_image_is_written_as_before(tmp_path, caplog):
    t = torch.from_numpy(PATTERN * 0.8 + 0.1).float()[None]  # [0.1, 0.9]: not stretched
    with caplog.at_level(logging.WARNING, logger="torchppm.images"):
        write_image(str(tmp_path / "a.png"), t)
    assert not _image_logs(caplog)
    np.testing.assert_array_equal(_png8(tmp_path / "a.png"), np.floor(t[0].numpy() * 255.0 + 0.5))


@pytest.mark.parametrize("lo, hi", [(0.0, 255.0), (-1000.0, 1040.0), (-0.9615, 1.0)])
def test_out_of_range_image_is_rescaled_with_a_message(tmp_path, caplog, lo, hi):
    t = torch.from_numpy(lo + (hi - lo) * PATTERN).float()[None]
    with caplog.at_level(logging.WARNING, logger="torchppm.images"):
        write_image(str(tmp_path / "a.png"), t)
    logs = _image_logs(caplog)
    assert len(logs) == 1 and "written as 0..255" in logs[0]
    a = _png8(tmp_path / "a.png")
    assert a.min() == 0.0 and a.max() == 255.0
    np.testing.assert_allclose(a, PATTERN * 255.0, atol=0.51 + 1e-3 * 255)


def test_value_range_sets_the_scale_and_is_checked(tmp_path):
    t = torch.tensor([[-10.0, 0.0], [10.0, 30.0]])
    write_image(str(tmp_path / "a.png"), t, value_range=(-10.0, 10.0))  # 30 clipped to white
    np.testing.assert_array_equal(_png8(tmp_path / "a.png"), [[0.0, 128.0], [255.0, 255.0]])
    write_image(str(tmp_path / "b.png"), torch.full((3, 3), 5.0), value_range=(5.0, 5.0))  # a constant range
    np.testing.assert_array_equal(_png8(tmp_path / "b.png"), np.full((3, 3), 255.0))
    with pytest.raises(TypeError, match="value_range"):
        write_image(str(tmp_path / "c.png"), t, value_range=3.0)
    with pytest.raises(ValueError, match="value_range"):
        write_image(str(tmp_path / "c.png"), t, value_range=(1.0, 0.0))
    with pytest.raises(ValueError, match=r"value_range\[1\]"):
        write_image(str(tmp_path / "c.png"), t, value_range=(0.0, float("nan")))
    with pytest.raises(TypeError, match="image"):
        write_image(str(tmp_path / "c.png"), np.zeros((3, 3)))
    assert not (tmp_path / "c.png").exists()


# ----------------------------------------------------------------------------- CLI
def _nifti(path, arr: np.ndarray) -> str:
    sitk = pytest.importorskip("SimpleITK", reason="SimpleITK (torchppm[itk]) is not installed")
    img = sitk.GetImageFromArray(arr)
    img.SetSpacing((0.5, 1.5))
    img.SetOrigin((10.0, -5.0))
    sitk.WriteImage(img, str(path))
    return str(path)


_REG = ["--metric", "ssd", "--grid", "6", "--levels", "1", "--max-iter", "5", "--quiet"]


@pytest.mark.parametrize("raw", [
    (255.0 * PATTERN).astype(np.float32),                       # a float NIfTI in 0..255
    (1040.0 * PATTERN - 1000.0 * (1 - PATTERN)).astype(np.int16),  # a CT-like int16, -1000..1040
])
def test_register_out_png_of_medical_images_is_not_saturated(tmp_path, caplog, raw):
    f = _nifti(tmp_path / "f.nii.gz", raw)
    m = _nifti(tmp_path / "m.nii.gz", raw)
    with caplog.at_level(logging.WARNING, logger="torchppm.images"):
        rc = main(["register", f, m, "--out", str(tmp_path / "w.png"), "--field", str(tmp_path / "d.npy")] + _REG)
    assert rc in (0, 1)
    assert len(_image_logs(caplog)) == 1 and "written as 0..255" in _image_logs(caplog)[0]
    d = np.load(tmp_path / "d.npy")
    assert float(np.abs(d).max()) < 0.05  # identical images: (nearly) the identity map
    w = _png8(tmp_path / "w.png")
    # the warped image on the input's own range: the pattern, not a white or half-black image
    ref = (raw.astype(np.float64) - raw.min()) / (float(raw.max()) - float(raw.min())) * 255.0
    assert np.mean(w == 255.0) < 0.02 and np.mean(w == 0.0) < 0.02
    np.testing.assert_allclose(w, ref, atol=2.0)


def test_register_out_png_of_8bit_images_keeps_their_scale(tmp_path, caplog):
    img = (40 + 160 * PATTERN + 0.5).astype(np.uint8)  # 40..200: must not be stretched to 0..255
    from skimage import io

    for name in ("f.png", "m.png"):
        io.imsave(str(tmp_path / name), img, check_contrast=False)
    with caplog.at_level(logging.WARNING, logger="torchppm.images"):
        rc = main(["register", str(tmp_path / "f.png"), str(tmp_path / "m.png"), "--out", str(tmp_path / "w.png")]
                  + _REG)
    assert rc in (0, 1) and not _image_logs(caplog)
    w = _png8(tmp_path / "w.png")
    assert w.min() >= 39 and w.max() <= 201
    np.testing.assert_allclose(w, img.astype(np.float64), atol=2.0)


def test_deform_out_png_of_a_float_image_is_rescaled(tmp_path, caplog):
    import json

    raw = (-200.0 + 600.0 * PATTERN).astype(np.float32)
    f = _nifti(tmp_path / "img.nii.gz", raw)
    h = tmp_path / "h.json"
    h.write_text(json.dumps({"source": [[20, 20]], "target": [[20, 20]]}))  # the identity
    with caplog.at_level(logging.WARNING, logger="torchppm.images"):
        rc = main(["deform", f, "--handles", str(h), "--out", str(tmp_path / "o.png"), "--grid", "5", "--quiet"])
    assert rc in (0, 1) and len(_image_logs(caplog)) == 1
    o = _png8(tmp_path / "o.png")
    assert o.shape == (H, W, 2)  # grey + the alpha of f(domain)
    alpha = o[..., 1]
    assert set(np.unique(alpha).tolist()) <= {0.0, 255.0} and np.mean(alpha == 255.0) > 0.95  # not rescaled
    inside = alpha == 255.0
    np.testing.assert_allclose(o[..., 0][inside], (PATTERN * 255.0)[inside], atol=2.0)
