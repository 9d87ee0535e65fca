"""Batch runs on medical images: each pair registers in the fixed image's physical units (as
``torchppm register``) and its saved map keeps both images' geometry."""
from __future__ import annotations

import json
import logging
import os

import numpy as np
import pytest
import torch

from torchppm import PlanarMap, register
from torchppm.batch.task import run_pair
from torchppm.images import ImageMeta, pair_spacing, read_image
from torchppm.resample import origin_shift

sitk = pytest.importorskip("SimpleITK", reason="SimpleITK (torchppm[itk]) is not installed")

H, W = 36, 44
_YS, _XS = np.mgrid[0:H, 0:W].astype(np.float64)
FIXED_META = ImageMeta(spacing=(0.5, 2.0), origin=(3.0, -7.0))
MOVING_META = ImageMeta(spacing=(0.5, 2.0), origin=(4.0, -6.0))
#: a shear of 0.6 in pixels (iso distortion 1.35) is 0.6 * 0.5 / 2 = 0.15 in physical units (1.08):
#: K = 1.2 binds the registration in pixel units only
OPTIONS = {"metric": "ssd", "grid": 7, "levels": 1, "max_iter": 25, "K": 1.2}


def _blob(shear: float = 0.0) -> np.ndarray:
    xs = _XS + shear * (_YS - 18.0)
    return 800.0 * (np.exp(-((xs - 20.0) ** 2 + (_YS - 17.0) ** 2) / 30.0)
                    + 0.5 * np.exp(-((xs - 27.0) ** 2 + (_YS - 13.0) ** 2) / 15.0))


def _write(path: str, arr: np.ndarray, meta: ImageMeta) -> str:
    img = sitk.GetImageFromArray(arr.astype(np.float32))
    img.SetSpacing(meta.spacing)
    img.SetOrigin(meta.origin)
    sitk.WriteImage(img, path)
    return path


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    d = tmp_path_factory.mktemp("geom")
    f = _write(str(d / "f.mha"), _blob(), FIXED_META)
    m = _write(str(d / "m.mha"), _blob(0.6), MOVING_META)
    out = str(d / "out")
    rec = run_pair({"id": "p", "fixed": f, "moving": m}, out, OPTIONS)
    assert rec["status"] == "ok", rec
    return f, m, os.path.join(out, "p")


def test_pair_registers_in_physical_units(pair):
    """In the fixed image's physical units, from the physical identity (the grids' origins differ
    by (1, 1), a shift of (-2, -0.5) px: the start map, :func:`torchppm.resample.origin_shift`)."""
    f, m, folder = pair
    fixed, moving = read_image(f), read_image(m)
    torch.set_num_threads(1)
    start = origin_shift(FIXED_META, MOVING_META)
    assert start[:, 2].tolist() == [-2.0, -0.5]
    with_spacing = register(fixed, moving, spacing=FIXED_META.spacing, threads=1, init=start, **OPTIONS)
    in_pixels = register(fixed, moving, threads=1, init=start, **OPTIONS)
    got = np.load(os.path.join(folder, "displacement.npy"))
    want = with_spacing.displacement[0].detach().numpy()
    np.testing.assert_allclose(got, want, atol=1e-4)
    # the spacing matters here (anisotropic): the pixel-unit registration is another map
    assert np.abs(in_pixels.displacement[0].detach().numpy() - want).max() > 1e-2
    with open(os.path.join(folder, "report.json")) as fh:
        settings = json.load(fh)["settings"]
    assert settings["spacing"] == list(FIXED_META.spacing)
    assert np.allclose(settings["init"], start.numpy()[None])


def test_saved_map_keeps_both_geometries(pair):
    _, _, folder = pair
    fm, mm = PlanarMap.load(os.path.join(folder, "map.pt")).image_meta
    assert (fm.spacing, fm.origin) == (FIXED_META.spacing, FIXED_META.origin)
    assert (mm.spacing, mm.origin) == (MOVING_META.spacing, MOVING_META.origin)


def test_explicit_spacing_wins(pair, tmp_path):
    f, m, _ = pair
    rec = run_pair({"id": "q", "fixed": f, "moving": m}, str(tmp_path), dict(OPTIONS, spacing=(1.0, 1.0)))
    with open(tmp_path / "q" / "report.json") as fh:
        assert rec["status"] == "ok" and json.load(fh)["settings"]["spacing"] == [1.0, 1.0]


def test_pair_spacing_warns_on_different_spacings(caplog):
    with caplog.at_level(logging.WARNING, logger="torchppm"):
        assert pair_spacing(FIXED_META, ImageMeta(spacing=(1.0, 1.0))) == (0.5, 2.0)
    assert "differs from the fixed image's" in caplog.text
