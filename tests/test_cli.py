"""The ``torchppm`` command end to end: outputs written, errors leave nothing behind."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from skimage import io

from torchppm.cli import main

DATA = Path(__file__).resolve().parents[1] / "data"


def _texture(size=48, seed=0):
    g = torch.Generator().manual_seed(seed)
    base = torch.rand(1, 1, size // 4, size // 4, generator=g, dtype=torch.float64)
    return F.interpolate(base, size=(size, size), mode="bicubic", align_corners=True).clamp(0, 1)[0, 0].numpy()


def _write_pair(tmp_path, shift=1.5):
    f = _texture()
    from scipy.ndimage import shift as nd_shift

    m = nd_shift(f, (0.0, shift), order=3, mode="nearest")
    pf, pm = tmp_path / "fixed.png", tmp_path / "moving.png"
    io.imsave(pf, (f * 255).astype(np.uint8), check_contrast=False)
    io.imsave(pm, (np.clip(m, 0, 1) * 255).astype(np.uint8), check_contrast=False)
    return pf, pm


def test_register_writes_all_outputs(tmp_path, capsys):
    pf, pm = _write_pair(tmp_path)
    out = tmp_path / "o"
    rc = main(["register", str(pf), str(pm), "--out", str(out / "w.png"), "--report", str(out / "r.json"),
               "--figure", str(out / "f.png"), "--field", str(out / "d.npy"), "--save-map", str(out / "m.pt"),
               "--grid", "7", "--levels", "1", "--max-iter", "40", "--quiet"])
    assert rc == 0
    for name in ("w.png", "r.json", "f.png", "d.npy", "m.pt"):
        assert (out / name).is_file(), name
    rep = json.loads((out / "r.json").read_text())
    # the summary line: the time, with the bound's and the certificate's shares of the report's timing
    timing, line = rep["timing"], capsys.readouterr().out.splitlines()[-1]
    bound = sum(lv["bound_seconds"] for lv in timing["levels"])
    assert line == (f"time: {rep['seconds']:.2f} s (the bound {bound:.2f} s, "
                    f"the certificate {timing['certificate_seconds']:.2f} s)")
    cert = rep["certificates"][0]
    assert cert["locally_injective"] is True and cert["k_max"] is not None
    d = np.load(out / "d.npy")
    assert d.shape == (48, 48, 2)
    # moving(x) = fixed(x - 1.5): content shifted right, so f(x) = x + 1.5 in x (interior)
    assert float(np.median(d[8:-8, 8:-8, 0])) == pytest.approx(1.5, abs=0.3)
    assert float(np.median(np.abs(d[8:-8, 8:-8, 1]))) < 0.3
    # the saved map re-certifies
    rc = main(["certify", str(out / "m.pt"), "--K", "3", "--K-max", "100", "--report", str(out / "c.json")])
    assert rc == 0
    assert json.loads((out / "c.json").read_text())["meets_K_max"] is True
    # qc of the written field
    rc = main(["qc", str(out / "d.npy"), "--report", str(out / "q.json"), "--figure", str(out / "q.png")])
    assert rc == 0
    q = json.loads((out / "q.json").read_text())
    assert q["folds"] == 0 and q["min_det"] > 0


def test_register_unreadable_file_leaves_nothing(tmp_path, capsys):
    pf, _ = _write_pair(tmp_path)
    bad = tmp_path / "bad.png"
    bad.write_text("not an image")
    out = tmp_path / "o"
    rc = main(["register", str(pf), str(bad), "--out", str(out / "w.png"), "--report", str(out / "r.json"),
               "--quiet"])
    assert rc == 2
    assert "error" in capsys.readouterr().err
    assert not out.exists() or not any(out.iterdir())


def test_qc_detects_folds_and_rejects_bad_fields(tmp_path, capsys):
    H = W = 32
    d = np.zeros((H, W, 2), np.float32)
    d[:, 10:20, 0] = -2.0 * (np.arange(10) - 4.5)  # reverses x order in a strip: folds
    p = tmp_path / "fold.npy"
    np.save(p, d)
    assert main(["qc", str(p), "--report", str(tmp_path / "q.json")]) == 0
    assert json.loads((tmp_path / "q.json").read_text())["folds"] > 0
    np.save(tmp_path / "bad.npy", np.zeros((3, 4, 5)))
    assert main(["qc", str(tmp_path / "bad.npy"), "--report", str(tmp_path / "b.json")]) == 2
    assert not (tmp_path / "b.json").exists()


def test_certify_rejects_non_map(tmp_path):
    p = tmp_path / "x.pt"
    torch.save({"a": 1}, p)
    assert main(["certify", str(p)]) == 2


def test_demo_writes_outputs(tmp_path):
    out = tmp_path / "demo"
    rc = main(["demo", "--out", str(out), "--data", str(DATA), "--levels", "1", "--max-iter", "5", "--grid", "7",
               "--quiet"])
    assert rc == 0
    for name in ("warped.png", "report.json", "registration.png", "certificate.png", "displacement.npy", "map.pt"):
        assert (out / name).is_file(), name
    rep = json.loads((out / "report.json").read_text())
    assert "end_point_error_px" in rep and rep["certificates"][0]["locally_injective"] in (True, False)
    # where the time went: the levels' steps are the report's iterations, within its seconds
    timing = rep["timing"]
    assert sum(lv["steps"] for lv in timing["levels"]) == rep["iterations"]
    spent = sum(lv["seconds"] for lv in timing["levels"]) + timing["affine_seconds"] + timing["certificate_seconds"] \
        + timing["other_seconds"]
    assert spent == pytest.approx(rep["seconds"], rel=1e-6)


def test_deform_writes_outputs_and_strict_json(tmp_path, capsys):
    img = np.stack([_texture(size=48, seed=s) for s in range(3)], -1)[:32]  # (32, 48, 3) RGB
    pi = tmp_path / "img.png"
    io.imsave(pi, (img * 255).astype(np.uint8), check_contrast=False)
    handles = tmp_path / "h.json"
    handles.write_text(json.dumps({"source": [[40.0, 16.0]], "target": [[43.0, 16.0]],
                                   "fixed": [[4.0, 4.0], [4.0, 28.0]]}))
    out = tmp_path / "o"
    rc = main(["deform", str(pi), "--handles", str(handles), "--out", str(out / "d.png"), "--grid", "5",
               "--report", str(out / "r.json"), "--save-map", str(out / "m.pt"), "--quiet"])
    assert rc == 0
    assert (out / "d.png").is_file() and (out / "m.pt").is_file()
    text = (out / "r.json").read_text()
    assert "NaN" not in text and "Infinity" not in text
    rep = json.loads(text)
    assert rep["basis"] == {"type": "bspline", "grid": [5, 5]} and rep["steps"]
    assert rep["certificate"]["locally_injective"] is True
    # the map moved the handle by about 3 px: reload it and check in pixels
    from torchppm.mapping import PlanarMap

    pm = PlanarMap.load(str(out / "m.pt"))
    moved = pm.domain.model_to_pixel(pm(pm.domain.pixel_to_model(torch.tensor([[40.0, 16.0]]))).detach())
    assert float(moved[0, 0]) == pytest.approx(43.0, abs=0.5)
    # a basis the image cannot have is a user error
    rc = main(["deform", str(pi), "--handles", str(handles), "--out", str(out / "e.png"), "--basis", "shape-aware",
               "--quiet"])
    assert rc == 2 and "shape-aware" in capsys.readouterr().err
    assert not (out / "e.png").exists()


@pytest.mark.parametrize("choice, used", [("auto", "gauss-newton"), ("adam", "adam")])
def test_register_optimizer_option(tmp_path, choice, used):
    pf, pm = _write_pair(tmp_path)
    out = tmp_path / "o"
    rc = main(["register", str(pf), str(pm), "--out", str(out / "w.png"), "--report", str(out / "r.json"),
               "--grid", "5", "--levels", "1", "--max-iter", "20", "--quiet", "--optimizer", choice])
    assert rc == 0
    rep = json.loads((out / "r.json").read_text())
    assert rep["settings"]["optimizer"] == used


def test_register_optimizer_option_rejects_what_does_not_apply(tmp_path, capsys):
    pf, pm = _write_pair(tmp_path)
    rc = main(["register", str(pf), str(pm), "--out", str(tmp_path / "w.png"), "--metric", "lncc",
               "--optimizer", "gauss-newton", "--grid", "5", "--levels", "1", "--quiet"])
    assert rc == 2 and "optimizer" in capsys.readouterr().err
    assert not (tmp_path / "w.png").exists()


def test_certify_k_max_takes_a_finer_grid_where_the_first_misses(tmp_path, capsys):
    from torchppm import BSplineBasis, Domain, PlanarMap
    from torchppm.certificate import certify

    b = BSplineBasis(Domain.from_shape(32, 32), 6)
    m = PlanarMap(b, 0.08 * torch.randn(1, b.n, 2, generator=torch.Generator().manual_seed(2), dtype=torch.float64))
    m.save(str(tmp_path / "m.pt"))
    plain = certify(m, K=2.0)
    assert plain.max_distortion_on_points < 2.0 < plain.k_max
    # the grid of the first pass misses K_max = 2; the second, finer one proves it
    rc = main(["certify", str(tmp_path / "m.pt"), "--K", "2", "--K-max", "2", "--report", str(tmp_path / "c.json")])
    assert rc == 0
    rep = json.loads((tmp_path / "c.json").read_text())
    assert rep["meets_K_max"] is True and rep["k_max"] <= 2.0 and "refined" in rep["notes"][-1]
    # a given fill distance is the grid: not met (exit 1)
    args = ["certify", str(tmp_path / "m.pt"), "--K", "2", "--K-max", "2", "--h", repr(plain.fill_distance)]
    assert main(args) == 1
    assert "NOT met" in capsys.readouterr().out


def test_certify_a_saved_batch_of_maps(tmp_path, capsys):
    """A map saved with a batch of two is certified map by map (it raised AttributeError on the
    list of certificates before): one report with both, the exit status of the worse."""
    from torchppm import BSplineBasis, Domain, PlanarMap
    from torchppm.certificate import certify_batch

    b = BSplineBasis(Domain.from_shape(32, 32), 6)
    g = torch.Generator().manual_seed(3)
    c = torch.stack([0.005 * torch.randn(b.n, 2, generator=g, dtype=torch.float64),
                     0.08 * torch.randn(b.n, 2, generator=g, dtype=torch.float64)])
    m = PlanarMap(b, c, batch_size=2)
    m.save(str(tmp_path / "m.pt"))
    ref = certify_batch(m, K=2.0, tight=True, target=1.5)
    assert ref[0].k_max <= 1.5 < ref[1].k_max
    rc = main(["certify", str(tmp_path / "m.pt"), "--K", "2", "--K-max", "1.5", "--report", str(tmp_path / "c.json")])
    rep = json.loads((tmp_path / "c.json").read_text())
    assert rc == 1 and rep["meets_K_max"] is False and len(rep["certificates"]) == 2
    assert [r["k_max"] for r in rep["certificates"]] == pytest.approx([r.k_max for r in ref], rel=1e-12)
    assert "(map 1/2)" in capsys.readouterr().out
    assert main(["certify", str(tmp_path / "m.pt"), "--K", "2"]) == 0


def test_register_fixed_and_moving_mask_files(tmp_path, capsys):
    """--fixed-mask / --moving-mask: a 0 / 1 label PNG and .npy weights give the API's result with
    those masks (and not the unmasked one); a mask that selects nothing is an error naming the flag."""
    from torchppm import register
    from torchppm.images import read_image

    pf, pm = _write_pair(tmp_path)
    lab = np.zeros((48, 48), np.uint8)
    lab[:, :30] = 1
    io.imsave(tmp_path / "fm.png", lab, check_contrast=False)
    mm = np.zeros((48, 48), bool)
    mm[6:, :] = True
    np.save(tmp_path / "mm.npy", mm)
    opts = ["--grid", "7", "--levels", "1", "--max-iter", "30", "--threads", "1", "--quiet"]
    rc = main(["register", str(pf), str(pm), "--out", str(tmp_path / "w.png"), "--field", str(tmp_path / "d.npy"),
               "--fixed-mask", str(tmp_path / "fm.png"), "--moving-mask", str(tmp_path / "mm.npy"), *opts])
    assert rc == 0
    got = np.load(tmp_path / "d.npy")
    kw = dict(grid=7, levels=1, max_iter=30, threads=1)
    f, m = read_image(pf), read_image(pm)
    ref = register(f, m, fixed_mask=torch.as_tensor(lab > 0, dtype=torch.float64),
                   moving_mask=torch.as_tensor(mm, dtype=torch.float64), **kw)
    plain = register(f, m, **kw)
    assert np.abs(got - ref.displacement[0].numpy()).max() < 1e-5
    assert np.abs(got - plain.displacement[0].numpy()).max() > 1e-3
    np.save(tmp_path / "empty.npy", np.zeros((48, 48)))
    rc = main(["register", str(pf), str(pm), "--out", str(tmp_path / "w2.png"),
               "--fixed-mask", str(tmp_path / "empty.npy"), *opts])
    assert rc == 2 and "--fixed-mask:" in capsys.readouterr().err and not (tmp_path / "w2.png").exists()
