"""Error messages name the argument the user gave (and, on the command line, the user's terms)."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from torchppm import register
from torchppm.cli import main
from torchppm.images import read_image

H = W = 48


def _image() -> np.ndarray:
    g = np.random.default_rng(0)
    return g.random((H, W))


def _err(capsys) -> str:
    return capsys.readouterr().err


# ----------------------------------------------------------------------------- masks
@pytest.mark.parametrize("kw, words", [
    (dict(fixed_mask=np.zeros((H, W))), "fixed_mask: selects no pixel"),
    (dict(fixed_mask=np.ones((5, 5))), r"fixed_mask: expected shape \(48, 48\)"),
    (dict(fixed_mask=np.full((H, W), np.nan)), "fixed_mask: contains NaN"),
    (dict(mask=np.zeros((H, W))), "^mask: selects no pixel"),
    (dict(moving_mask=np.full((H, W), np.inf)), "moving_mask: contains NaN or inf"),
    (dict(moving_mask=np.zeros((H, W))), "moving_mask: selects no pixel"),
])
def test_mask_errors_name_the_argument(kw, words):
    f = _image()
    with pytest.raises(ValueError, match=words):
        register(f, f, grid=6, levels=1, max_iter=1, threads=1, **kw)


# ----------------------------------------------------------------------------- map files
@pytest.mark.parametrize("command", ["certify", "transform-points"])
@pytest.mark.parametrize("content", ["npy", "csv"])
def test_a_file_that_is_not_a_map(tmp_path, capsys, command, content):
    p = tmp_path / f"field.{content}"
    if content == "npy":
        np.save(p, np.zeros((4, 5, 2), np.float32))
    else:
        p.write_text("x,y\n1,2\n")
    pts = tmp_path / "pts.csv"
    pts.write_text("x,y\n1,2\n")
    args = [command, str(p)] + ([str(pts)] if command == "transform-points" else [])
    assert main(args) == 2
    err = _err(capsys)
    assert f"MAP: {str(p)!r} is not a saved torchppm PlanarMap (not a torch.save file)" in err
    assert "register --save-map" in err
    assert "path:" not in err and "objects other than tensors" not in err


def test_a_torch_file_with_objects_still_says_so(tmp_path, capsys):
    from torchppm import PlanarMap

    p = tmp_path / "m.pt"
    torch.save({"format": "torchppm.PlanarMap/1", "x": np.zeros(3)}, p)  # a numpy array: not loaded
    with pytest.raises(ValueError, match="objects other than tensors"):
        PlanarMap.load(str(p))
    assert main(["certify", str(p)]) == 2
    assert "MAP: " in _err(capsys)


# ----------------------------------------------------------------------------- deform handles
def _rgba_disc(path) -> str:
    from skimage import io

    yy, xx = np.mgrid[0:H, 0:W]
    rgba = np.zeros((H, W, 4), np.uint8)
    rgba[..., :3] = (255 * _image()[..., None]).astype(np.uint8)
    rgba[..., 3] = 255 * (((xx - 23.5) ** 2 + (yy - 23.5) ** 2) < 20 ** 2)
    io.imsave(str(path), rgba, check_contrast=False)
    return str(path)


@pytest.mark.parametrize("handles, words", [
    # fixed handles on the transparent border: named as in the file, in pixels
    ({"source": [[30, 24]], "target": [[32, 24]], "fixed": [[24, 24], [1, 1], [46, 2]]},
     "handles: fixed[1] (1, 1), fixed[2] (46, 2) in"),
    ({"src": [[30, 24], [0.5, 47]], "dst": [[32, 24], [1, 47]]}, "handles: src[1] (0.5, 47) in"),
])
def test_deform_handles_outside_name_the_handle(tmp_path, capsys, handles, words):
    img = _rgba_disc(tmp_path / "disc.png")
    h = tmp_path / "h.json"
    h.write_text(json.dumps(handles))
    assert main(["deform", img, "--handles", str(h), "--out", str(tmp_path / "o.png"), "--grid", "4",
                 "--quiet"]) == 2
    err = _err(capsys)
    assert words in err and "opaque part of the image" in err
    assert "model units" not in err
    assert not (tmp_path / "o.png").exists()


def test_deform_handles_outside_an_opaque_image(tmp_path, capsys):
    from skimage import io

    io.imsave(str(tmp_path / "g.png"), (255 * _image()).astype(np.uint8), check_contrast=False)
    h = tmp_path / "h.json"
    h.write_text(json.dumps({"source": [[60, 10]], "target": [[50, 10]]}))
    assert main(["deform", str(tmp_path / "g.png"), "--handles", str(h), "--out", str(tmp_path / "o.png"),
                 "--grid", "4", "--quiet"]) == 2
    assert "source[0] (60, 10) in" in (err := _err(capsys)) and "lies outside the 48 x 48 pixel image" in err


def test_shape_aware_on_an_opaque_image(tmp_path, capsys):
    from skimage import io

    rgba = np.full((H, W, 4), 255, np.uint8)  # an alpha channel, fully opaque
    io.imsave(str(tmp_path / "o.png"), rgba, check_contrast=False)
    h = tmp_path / "h.json"
    h.write_text(json.dumps({"source": [[30, 24]], "target": [[32, 24]]}))
    assert main(["deform", str(tmp_path / "o.png"), "--handles", str(h), "--out", str(tmp_path / "d.png"),
                 "--basis", "shape-aware", "--grid", "4", "--quiet"]) == 2
    assert "not the whole image" in _err(capsys)


# ----------------------------------------------------------------------------- image files
def test_multi_page_tiff_on_the_command_line(tmp_path, capsys):
    import tifffile

    stack = (np.arange(3 * H * W).reshape(3, H, W) % 251).astype(np.uint8)
    tifffile.imwrite(tmp_path / "s.tif", stack, photometric="minisblack")
    assert main(["register", str(tmp_path / "s.tif"), str(tmp_path / "s.tif"), "--out", str(tmp_path / "w.png"),
                 "--quiet"]) == 2
    err = _err(capsys)
    assert "holds 3 pages" in err and "save the 2-D page to use as a file of its own" in err
    np.testing.assert_array_equal((read_image(tmp_path / "s.tif", slice_index=2)[0] * 255).round().numpy(),
                                  stack[2])


def test_npy_image_says_which_formats_are_read(tmp_path, capsys):
    np.save(tmp_path / "f.npy", _image())
    with pytest.raises(ValueError, match=r"'\.npy' is not an image format torchppm reads; supported: \.png"):
        read_image(tmp_path / "f.npy")
    assert main(["register", str(tmp_path / "f.npy"), str(tmp_path / "f.npy"), "--out", str(tmp_path / "w.png"),
                 "--quiet"]) == 2
    err = _err(capsys)
    assert ".nii.gz" in err and "backend" not in err
    # a broken file of a format that is read keeps the reader's reason
    (tmp_path / "b.png").write_bytes(b"not a png")
    with pytest.raises(ValueError, match="cannot read") as ei:
        read_image(tmp_path / "b.png")
    assert "supported:" not in str(ei.value)


# ----------------------------------------------------------------------------- devices
@pytest.mark.skipif(torch.cuda.is_available(), reason="a CUDA device is there: 'cuda' is valid")
def test_a_device_torch_does_not_have_is_a_value_error_naming_it():
    """A CPU build asked for 'cuda': a ValueError naming the argument, before any work (torch's
    own is an AssertionError at the first tensor)."""
    from torchppm import BSplineBasis, Domain, PlanarMap, certify
    from torchppm._checks import check_device

    img = _image()
    with pytest.raises(ValueError, match="device: 'cuda' asked for, but torch has no CUDA device here"):
        register(img, img, device="cuda", grid=5, levels=1)
    with pytest.raises(ValueError, match="device: 'cuda:0' asked for"):
        certify(PlanarMap(BSplineBasis(Domain.from_shape(16, 16), (5, 5))), device="cuda:0")
    with pytest.raises(ValueError, match="device: not a torch device: 'gpu'"):
        register(img, img, device="gpu")
    with pytest.raises(TypeError, match="device: expected a torch.device"):
        check_device(0)
    assert check_device(torch.device("cpu")) == torch.device("cpu")
