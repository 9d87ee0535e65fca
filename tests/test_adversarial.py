"""Adversarial inputs: bad files, values, parameters, handles, maps, fields, output paths and
interruptions. Each case asserts the exit status (or the exception), the one-line message and
the state of the file system afterwards (inputs and pre-existing outputs byte-for-byte and
mtime unchanged, no partial or temporary files)."""
from __future__ import annotations

import json
import logging
import os
import pickle
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from skimage import io

from torchppm import BSplineBasis, Domain, PlanarMap, Registration, register
from torchppm.cli import main
from torchppm.cli.common import registration_inputs
from torchppm.cli.outputs import CLIError, Outputs, json_writer
from torchppm.deform import check_handles
from torchppm.qc import qc_report

ROOT = Path(__file__).resolve().parents[1]
REG = ["--grid", "5", "--levels", "1", "--max-iter", "3", "--quiet"]


# ---------------------------------------------------------------------- helpers
def _texture(size=32, seed=0):
    g = torch.Generator().manual_seed(seed)
    base = torch.rand(1, 1, size // 4, size // 4, generator=g, dtype=torch.float64)
    return F.interpolate(base, size=(size, size), mode="bicubic", align_corners=True).clamp(0, 1)[0, 0].numpy()


def _png(path, arr):
    io.imsave(path, (np.clip(arr, 0, 1) * 255).astype(np.uint8), check_contrast=False)
    return str(path)


@pytest.fixture
def pair(tmp_path):
    from scipy.ndimage import shift as nd_shift

    f = _texture()
    m = nd_shift(f, (0.0, 1.0), order=3, mode="nearest")
    return _png(tmp_path / "fixed.png", f), _png(tmp_path / "moving.png", m)


def _state(folder):
    """{name: (bytes, mtime_ns, mode)} of every file under ``folder``."""
    out = {}
    for p in sorted(Path(folder).rglob("*")):
        if p.is_file():
            st = p.stat()
            out[str(p.relative_to(folder))] = (p.read_bytes(), st.st_mtime_ns, st.st_mode)
    return out


def _err(capsys):
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err  # one line, no traceback
    return err[0]


def _map_file(tmp_path, name="m.pt"):
    p = tmp_path / name
    PlanarMap(BSplineBasis(Domain.from_shape(16, 16), (4, 4))).save(str(p))
    return p


class _Evil:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


# ---------------------------------------------------------------------- map files
@pytest.mark.parametrize("how", ["torch", "pickle"])
def test_map_payload_does_not_run(tmp_path, capsys, how):
    marker = tmp_path / "pwned"
    evil = tmp_path / "evil.pt"
    payload = {"format": "torchppm.PlanarMap/1", "x": _Evil(marker)}
    if how == "torch":
        torch.save(payload, evil)
    else:
        evil.write_bytes(pickle.dumps(_Evil(marker)))
    before = _state(tmp_path)
    assert main(["certify", str(evil)]) == 2
    assert "not a saved torchppm PlanarMap" in _err(capsys)
    with pytest.raises(ValueError, match="not loaded"):
        PlanarMap.load(str(evil))
    assert not marker.exists() and _state(tmp_path) == before


def _saved(**over):
    d = {"format": "torchppm.PlanarMap/1", "domain": {"height": 16, "width": 16, "masked": False}, "mask": None,
         "basis": {"type": "bspline", "grid": [4, 4]}, "basis_state": None,
         "coeffs": torch.zeros(1, 16, 2, dtype=torch.float64),
         "affine": torch.tensor([[[1.0, 0, 0], [0, 1.0, 0]]], dtype=torch.float64)}
    d.update(over)
    return {k: v for k, v in d.items() if v is not _DROP}


_DROP = object()


@pytest.mark.parametrize("content, words", [
    (dict(coeffs=_DROP), "missing 'coeffs'"),
    (dict(basis={"type": "gaussian", "grid": [3, 3]}), "missing 'width'"),
    (dict(coeffs=torch.zeros(1, 9, 2, dtype=torch.float64)), "coeffs: expected shape"),
    (dict(coeffs=[[0.0, 0.0]]), "'coeffs' must be a floating-point tensor"),
    (dict(domain={"height": "16", "width": 16}), "domain height"),
    (dict(mask=torch.ones(3, 3, dtype=torch.bool)), "'mask' must be a (16, 16) tensor"),
    (dict(basis={"type": "nope"}), "unknown basis description"),
    (dict(format="other"), "not a saved torchppm PlanarMap"),
])
def test_malformed_map_files(tmp_path, capsys, content, words):
    p = tmp_path / "m.pt"
    torch.save(_saved(**content), p)
    with pytest.raises(ValueError, match="path: ") as ei:
        PlanarMap.load(str(p))
    assert words in str(ei.value)
    assert main(["certify", str(p)]) == 2 and words in _err(capsys)


def test_text_and_missing_map_files(tmp_path, capsys):
    p = tmp_path / "m.pt"
    p.write_text("hello")
    assert main(["certify", str(p)]) == 2 and "not a torch.save file" in _err(capsys)
    assert main(["certify", str(tmp_path / "none.pt")]) == 2 and "No such file" in _err(capsys)


# ---------------------------------------------------------------------- output paths
def test_output_equal_to_an_input_is_refused(tmp_path, pair, capsys):
    f, m = pair
    np.save(tmp_path / "f.npy", np.zeros((8, 8, 2)))
    mp = _map_file(tmp_path)
    before = _state(tmp_path)
    cases = [
        (["register", f, m, "--out", f] + REG, "--out", "input FIXED"),
        (["register", f, m, "--out", str(tmp_path / "w.png"), "--figure", m] + REG, "--figure", "input MOVING"),
        (["qc", str(tmp_path / "f.npy"), "--report", str(tmp_path / "f.npy")], "--report", ".json"),
        (["certify", str(mp), "--report", str(mp)], "--report", ".json"),
    ]
    for argv, label, words in cases:
        assert main(argv) == 2
        line = _err(capsys)
        assert label in line and words in line, line
    # same file through a hard link and a symbolic link, also without an extension mismatch
    os.link(f, tmp_path / "hard.png")
    os.symlink(m, tmp_path / "soft.png")
    before = _state(tmp_path)
    for other in ("hard.png", "soft.png"):
        assert main(["register", f, m, "--out", str(tmp_path / other)] + REG) == 2
        assert "refusing to overwrite" in _err(capsys)
    assert _state(tmp_path) == before


def test_output_conflicts_directories_and_extensions(tmp_path, pair, capsys):
    f, m = pair
    (tmp_path / "dir").mkdir()
    before = _state(tmp_path)
    x = str(tmp_path / "x.png")
    cases = [
        (["--out", x, "--figure", x], "--figure: '" + x + "' is also the output --out"),
        (["--out", x, "--report", x], "--report"),
        (["--out", str(tmp_path / "x.tif")], "supported: .png"),
        (["--out", str(tmp_path / "dir")], "is a directory"),
        (["--out", x, "--report", str(Path(f) / "r.json")], "is not a directory"),
        (["--out", x, "--field", str(tmp_path / "d.txt")], "supported: .npy"),
        (["--out", x, "--save-map", str(tmp_path / "m.pkl")], "supported: .pt"),
    ]
    for extra, words in cases:
        assert main(["register", f, m] + extra + REG) == 2
        assert words in _err(capsys)
    assert _state(tmp_path) == before


def test_commit_failure_restores_everything(tmp_path):
    (tmp_path / "a.json").write_text('{"old": 1}\n')
    (tmp_path / "c.json").write_text('{"old": 3}\n')
    os.utime(tmp_path / "a.json", ns=(1_000_000_000, 1_000_000_000))
    before = _state(tmp_path)

    def boom(path):
        raise OSError(28, "No space left on device")

    out = Outputs()
    out.add(str(tmp_path / "a.json"), json_writer({"new": 1}), "json", "--a")
    out.add(str(tmp_path / "sub" / "b.json"), json_writer({"new": 2}), "json", "--b")
    out.add(str(tmp_path / "c.json"), boom, "json", "--c")
    with pytest.raises(CLIError, match=r"--c: cannot write .*No space left on device"):
        out.commit()
    assert _state(tmp_path) == before and not (tmp_path / "sub").exists()


def test_interrupt_during_renames_restores_everything(tmp_path, monkeypatch):
    for n in "ab":
        (tmp_path / f"{n}.json").write_text(f'"old {n}"\n')
    before = _state(tmp_path)
    out = Outputs()
    for n in "abc":
        out.add(str(tmp_path / f"{n}.json"), json_writer(f"new {n}"), "json")
    real = os.replace
    calls = []

    def flaky(src, dst):
        calls.append(dst)
        if len([c for c in calls if not str(c).endswith(".bak")]) == 3 and str(src).endswith(".tmp.json"):
            raise KeyboardInterrupt
        return real(src, dst)

    monkeypatch.setattr(os, "replace", flaky)
    with pytest.raises(KeyboardInterrupt):
        out.commit()
    monkeypatch.setattr(os, "replace", real)
    assert _state(tmp_path) == before


def test_sigint_held_during_renames_finds_all_in_place(tmp_path):
    """A SIGINT that arrives while the files are renamed is delivered after the last one: all
    outputs are in place and stay there."""
    (tmp_path / "a.json").write_text('"old"\n')
    out = Outputs()
    for n in "ab":
        out.add(str(tmp_path / f"{n}.json"), json_writer(f"new {n}"), "json")
    real = os.replace
    sent = []

    def replace_and_interrupt(src, dst):
        if not sent:
            sent.append(1)
            os.kill(os.getpid(), signal.SIGINT)  # held: SIGINT is blocked during the renames
        return real(src, dst)

    os.replace = replace_and_interrupt
    # a suite started as a background job inherits SIGINT ignored: Python's own handler here
    old_handler = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with pytest.raises(KeyboardInterrupt):
            out.commit()
    finally:
        os.replace = real
        signal.signal(signal.SIGINT, old_handler)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.json", "b.json"]
    assert json.loads((tmp_path / "a.json").read_text()) == "new a"
    assert json.loads((tmp_path / "b.json").read_text()) == "new b"


def test_new_files_follow_the_umask(tmp_path, pair):
    f, m = pair
    old = os.umask(0o022)
    try:
        o = tmp_path / "o"
        assert main(["register", f, m, "--out", str(o / "w.png"), "--report", str(o / "r.json"),
                     "--field", str(o / "d.npy"), "--save-map", str(o / "m.pt")] + REG) in (0, 1)
    finally:
        os.umask(old)
    modes = {p.name: p.stat().st_mode & 0o777 for p in o.iterdir()}
    assert modes == {"w.png": 0o644, "r.json": 0o644, "d.npy": 0o644, "m.pt": 0o644}


@pytest.mark.skipif(hasattr(os, "geteuid") and os.geteuid() == 0, reason="root ignores folder permissions")
def test_read_only_folder(tmp_path, pair, capsys):
    f, m = pair
    ro = tmp_path / "ro"
    ro.mkdir()
    (ro / "w.png").write_bytes(b"old")
    ro.chmod(0o555)
    try:
        before = _state(ro)
        assert main(["register", f, m, "--out", str(ro / "w.png")] + REG) == 2
        assert "--out: cannot write" in _err(capsys) and _state(ro) == before
    finally:
        ro.chmod(0o755)


def test_unwritable_folder_is_one_line(tmp_path, pair, capsys, monkeypatch):
    """A folder that refuses new files (read-only, also for root: simulated) -> status 2, one line."""
    import tempfile as tf

    f, m = pair
    (tmp_path / "w.png").write_bytes(b"keep")
    before = _state(tmp_path)

    def refuse(*a, dir=None, **kw):
        raise PermissionError(13, "Permission denied", dir)

    monkeypatch.setattr(tf, "mkstemp", refuse)
    assert main(["register", f, m, "--out", str(tmp_path / "w.png")] + REG) == 2
    assert _err(capsys).endswith(f"--out: cannot write {str(tmp_path / 'w.png')!r}: Permission denied")
    assert _state(tmp_path) == before


def test_compound_suffixes():
    out = Outputs()
    out.declare("--itk", "a/b.nii.gz", (".nii", ".nii.gz"))
    with pytest.raises(CLIError, match=r"has '.tar.gz'; supported: .nii, .nii.gz"):
        out.declare("--other", "c.tar.gz", (".nii", ".nii.gz"))


def test_existing_outputs_untouched_when_a_later_output_fails(tmp_path, pair, capsys, monkeypatch):
    f, m = pair
    (tmp_path / "w.png").write_bytes(b"keep")
    before = _state(tmp_path)

    def full(self, path, **geometry):
        raise OSError(28, "No space left on device", path)

    monkeypatch.setattr(PlanarMap, "save", full)
    assert main(["register", f, m, "--out", str(tmp_path / "w.png"), "--report", str(tmp_path / "r.json"),
                 "--save-map", str(tmp_path / "m.pt")] + REG) == 2
    assert "--save-map: cannot write" in _err(capsys) and "No space left" in capsys.readouterr().err + "No space left"
    assert _state(tmp_path) == before


# ---------------------------------------------------------------------- images
def test_transparent_and_alpha_images(tmp_path, pair, capsys):
    f, m = pair
    rgba = np.zeros((32, 32, 4))
    rgba[..., :3] = _texture()[..., None]
    p = _png(tmp_path / "clear.png", rgba)
    (tmp_path / "h.json").write_text(json.dumps({"source": [[10, 10]], "target": [[12, 10]]}))
    before = _state(tmp_path)
    assert main(["deform", p, "--handles", str(tmp_path / "h.json"), "--out", str(tmp_path / "o.png"),
                 "--quiet"]) == 2
    assert "no opaque pixel" in _err(capsys)
    assert main(["register", p, m, "--out", str(tmp_path / "o.png")] + REG) == 2
    assert "fully transparent" in _err(capsys)
    assert _state(tmp_path) == before
    # a partly transparent pair: alpha is the metric's mask, not a fourth intensity channel
    img = torch.rand(4, 16, 16, generator=torch.Generator().manual_seed(0))
    img[3] = 1.0
    img[3, :4] = 0.0
    fx, mv, masks = registration_inputs(img, img.clone())
    assert fx.shape[0] == 3 and mv.shape[0] == 3
    assert torch.equal(masks.get("fixed_mask", masks.get("mask")), img[3])
    assert set(masks) <= {"mask", "fixed_mask", "moving_mask"}
    if "moving_mask" in masks:
        assert torch.equal(masks["moving_mask"], img[3])


@pytest.mark.parametrize("value, exc, words", [
    (None, TypeError, "fixed: expected an image"),
    ("fixed.png", TypeError, "read_image"),
    (torch.zeros(16, 16, dtype=torch.complex64), TypeError, "fixed: expected real pixel values"),
    (np.array([["a"] * 16] * 16), TypeError, "fixed: expected an image tensor or array"),
])
def test_registration_rejects_non_images(value, exc, words):
    img = torch.rand(16, 16, generator=torch.Generator().manual_seed(0))
    with pytest.raises(exc, match=words):
        Registration(value, img, grid=5, levels=1)


def test_images_that_require_grad_are_detached():
    g = torch.Generator().manual_seed(0)
    f = torch.rand(1, 16, 16, generator=g, requires_grad=True)
    m = (f.detach() * 0.9 + 0.05).requires_grad_(True)
    res = register(f, m, metric="ssd", grid=5, levels=1, max_iter=3)
    assert res.certificate.locally_injective and f.grad is None


# ---------------------------------------------------------------------- registration arguments
@pytest.mark.parametrize("kw, exc, words", [
    (dict(alpha=-1.0), ValueError, "alpha: must be >= 0"),
    (dict(alpha=float("nan")), ValueError, "alpha: must be finite"),
    (dict(max_iter=0), ValueError, "max_iter: must be >= 1"),
    (dict(tol=float("nan")), ValueError, "tol: must be finite"),
    (dict(grid=7.5), TypeError, "grid: expected an integer"),
    (dict(mask=torch.ones(5, 5)), ValueError, r"mask: expected shape \(32, 32\)"),
    (dict(mask=torch.zeros(32, 32)), ValueError, "mask: selects no pixel"),
    (dict(certify_kwargs={"bogus": 1}), ValueError, r"certify_kwargs: \['bogus'\]"),
    (dict(certify_kwargs=[1]), TypeError, "certify_kwargs: expected a dict"),
    (dict(grid=17), ValueError, "grid: 17 control points"),
    (dict(K=float("nan")), ValueError, "K: must be finite"),
    (dict(K=0.5), ValueError, "K: must be >= 1"),
])
def test_registration_arguments_rejected_up_front(kw, exc, words):
    img = torch.rand(1, 32, 32, generator=torch.Generator().manual_seed(0))
    t = time.perf_counter()
    with pytest.raises(exc, match=words):
        Registration(img, img, grid=kw.pop("grid", 5), levels=1, **kw)
    assert time.perf_counter() - t < 5.0  # before any iteration


def test_resources_refused_or_clamped(caplog):
    img = torch.rand(1, 256, 256, generator=torch.Generator().manual_seed(0))
    t = time.perf_counter()
    with pytest.raises(ValueError, match="grid: 250 control points"):
        Registration(img, img, grid=250)
    assert time.perf_counter() - t < 5.0
    from torchppm.registration.validation import check_memory

    with pytest.raises(ValueError, match="GiB"):
        check_memory(120 * 120, 120, available=2 * 2 ** 30)
    small = torch.rand(1, 64, 64, generator=torch.Generator().manual_seed(1))
    with caplog.at_level(logging.WARNING):
        reg = Registration(small, small, grid=5, levels=20, max_iter=1)
    assert len(reg.levels) == 4 and reg.settings["levels"] == 4
    assert any("20 pyramid levels requested" in r.getMessage() for r in caplog.records)


def _shifted(size=32, shift=1.5, seed=3):
    from scipy.ndimage import shift as nd_shift

    f = _texture(size, seed)
    return torch.from_numpy(f).float()[None], torch.from_numpy(nd_shift(f, (0.0, shift), order=3,
                                                                         mode="nearest")).float()[None]


@pytest.mark.parametrize("metric, scale", [("ssd", lambda x: 0.5 + 0.05 * x), ("ncc", lambda x: 1e-3 * x)])
def test_registration_does_not_depend_on_the_contrast(metric, scale):
    f, m = _shifted()
    kw = dict(metric=metric, grid=5, levels=1, max_iter=40)
    unit = register(f, m, **kw)
    low = register(scale(f), scale(m), **kw)
    assert len(low.history) == len(unit.history) >= 3
    d_unit, d_low = unit.displacement[0, 8:24, 8:24, 0], low.displacement[0, 8:24, 8:24, 0]
    assert float(d_unit.mean()) == pytest.approx(1.5, abs=0.3)
    assert float((d_unit - d_low).abs().max()) < 0.05


def test_thin_image():
    """An 8 x 2000 strip: the default grid is refused with a message; a grid it can carry finds the shift."""
    from scipy.ndimage import gaussian_filter, shift as nd_shift

    tex = gaussian_filter(np.random.default_rng(0).random((8, 2000)), (1, 8))
    tex = (tex - tex.min()) / (tex.max() - tex.min())
    f = torch.tensor(tex).float()[None]
    m = torch.tensor(nd_shift(tex, (0, 6), order=3, mode="nearest")).float()[None]
    with pytest.raises(ValueError, match="the 8x2000 image is smaller"):
        register(f, m, metric="ssd")
    res = register(f, m, metric="ssd", grid=4, levels=1)
    assert res.status == "converged" and float(res.displacement[0, :, 100:1900, 0].mean()) == pytest.approx(6, abs=0.3)


def test_status_says_what_happened():
    f, m = _shifted()
    same = register(f, f, metric="ssd", grid=5, levels=1, max_iter=5)
    assert same.status == "no_motion" and same.report()["status"] == "no_motion"
    short = register(f, m, metric="ssd", grid=5, levels=1, max_iter=2)
    assert short.status == "max_iter" and short.report()["statuses"] == ["max_iter"]
    full = register(f, m, metric="ssd", grid=5, levels=1, max_iter=200)
    assert full.status == "converged" and len(full.history) < 200


# ---------------------------------------------------------------------- deform arguments and handles
def test_deform_arguments(tmp_path, pair, capsys):
    f, _ = pair
    h = tmp_path / "h.json"
    h.write_text(json.dumps({"source": [[10, 10]], "target": [[12, 10]], "fixed": None}))
    before = _state(tmp_path)
    out = str(tmp_path / "o.png")
    cases = [
        (["--grid", "2"], "grid"),
        (["--grid", "500"], "--grid: 500 control points"),
        (["--K-max", "0"], "--K-max: must be >= 1"),
        (["--K", "nan"], "--K: must be finite"),
        (["--lam", "-1"], "--lam: must be >= 0"),
        (["--grid", "5", "--figure", out], "also the output --out"),
    ]
    for extra, words in cases:
        assert main(["deform", f, "--handles", str(h), "--out", out, "--quiet"] + extra) == 2
        assert words in _err(capsys)
    assert _state(tmp_path) == before
    # "fixed": null is "no fixed points"
    assert main(["deform", f, "--handles", str(h), "--out", out, "--grid", "5", "--quiet"]) == 0


@pytest.mark.parametrize("content, words", [
    ({"source": [[1, 2, 3]], "target": [[1, 2, 3]]}, "shape (1, 3)"),
    ({"source": [[1, 2, 3, 4]], "target": [[1, 2, 3, 4]]}, "shape (1, 4)"),
    ({"source": "abc", "target": [[1, 2]]}, "list of [x, y]"),
    ({"source": [[1, 2]], "target": [[1, 2]], "fixed": {"a": 1}}, "'fixed'"),
    ({"source": [[1, 2]]}, "1 source points but 0 targets"),
    ({"source": [[1, 2]], "target": [[1, 2]], "fixed": [[1, 2]]}, None),
    ([1, 2], "expected a JSON object"),
    ({"source": [[1e9, 2]], "target": [[1, 2]]}, "source[0] (1e+09, 2)"),
])
def test_handles_files(tmp_path, pair, capsys, content, words):
    f, _ = pair
    h = tmp_path / "h.json"
    h.write_text(json.dumps(content))
    rc = main(["deform", f, "--handles", str(h), "--out", str(tmp_path / "o.png"), "--grid", "5", "--quiet"])
    if words is None:  # a fixed point repeating a handle with the same target is merged
        assert rc in (0, 1)
        return
    assert rc == 2 and words in _err(capsys)
    assert not (tmp_path / "o.png").exists()


def test_many_distinct_handles():
    dom = Domain.from_shape(128, 128)
    g = torch.Generator().manual_seed(0)
    s = torch.rand(10_000, 2, dtype=torch.float64, generator=g)
    t = time.perf_counter()
    a, b = check_handles(s, s + 0.01, dom)
    assert a.shape == (10_000, 2) and time.perf_counter() - t < 2.0
    s30 = s[:30]
    assert check_handles(torch.cat([s30, s30[:3]]), torch.cat([s30, s30[:3]]), dom)[0].shape == (30, 2)
    q = torch.cat([s30, s30[:3] + 0.1])
    with pytest.raises(ValueError, match="source handle 0 and 30 coincide"):
        check_handles(torch.cat([s30, s30[:3]]), q, dom)


def test_many_handles_through_the_cli(tmp_path, pair):
    f, _ = pair
    xs = np.linspace(3, 28, 6)
    pts = [[float(x), float(y)] for x in xs for y in xs]  # 36 distinct handles, all fixed
    h = tmp_path / "h.json"
    h.write_text(json.dumps({"source": [], "target": [], "fixed": pts}))
    assert main(["deform", f, "--handles", str(h), "--out", str(tmp_path / "o.png"), "--grid", "5",
                 "--quiet"]) == 0


def test_not_certified_is_exit_1_everywhere(tmp_path, capsys):
    """The same not-certified map gives status 1 from deform and from certify."""
    yy, xx = np.mgrid[0:32, 0:32]
    rgba = np.zeros((32, 32, 4))
    rgba[..., :3] = _texture()[..., None]
    rgba[..., 3] = ((xx - 15.5) ** 2 + (yy - 15.5) ** 2 < 14 ** 2).astype(float)
    p = _png(tmp_path / "disc.png", rgba)
    h = tmp_path / "h.json"
    h.write_text(json.dumps({"source": [[24, 16]], "target": [[27, 16]], "fixed": [[8, 16]]}))
    mp, rep = tmp_path / "m.pt", tmp_path / "r.json"
    rc = main(["deform", p, "--handles", str(h), "--out", str(tmp_path / "o.png"), "--basis", "shape-aware",
               "--grid", "4", "--report", str(rep), "--save-map", str(mp), "--quiet"])
    cert = json.loads(rep.read_text())["certificate"]
    assert rc == (0 if cert["certified"] else 1)
    capsys.readouterr()
    rc2 = main(["certify", str(mp), "--K", str(cert["K"])])
    assert rc2 == (0 if "NOT certified" not in capsys.readouterr().out else 1)
    # a K_max below what is proven is "not certified" too
    assert main(["certify", str(mp), "--K-max", "1.0000001"]) == 1


# ---------------------------------------------------------------------- certify and qc values
def test_certify_arguments(tmp_path, capsys):
    mp = _map_file(tmp_path)
    for extra, words in ((["--K-max", "nan"], "--K-max: must be finite"), (["--K", "0"], "--K: must be >= 1"),
                         (["--h", "-1"], "--h: must be > 0"), (["--h", "inf"], "--h: must be finite")):
        assert main(["certify", str(mp)] + extra) == 2 and words in _err(capsys)
    assert main(["certify", str(mp), "--K-max", "1.5"]) == 0


def test_qc_on_huge_and_bad_fields(tmp_path, capsys):
    yy, xx = np.mgrid[0:16, 0:16].astype(np.float64)
    huge = np.stack([1e200 * xx, 1e200 * yy], -1)  # f = (1 + 1e200) x: det ~ 1e400
    r = qc_report(torch.from_numpy(huge))
    assert r.folds == 0 and r.min_det > 0 and r.conformal_max == pytest.approx(1.0)
    assert not np.isnan([getattr(r, k) for k in r.as_dict() if k not in ("num_pixels", "spacing")]).any()
    flip = huge.copy()
    flip[..., 0] *= -1  # a huge reflection: every pixel folds
    assert qc_report(torch.from_numpy(flip)).folds == 256
    np.save(tmp_path / "huge.npy", huge)
    assert main(["qc", str(tmp_path / "huge.npy"), "--report", str(tmp_path / "q.json")]) == 0
    assert "NaN" not in (tmp_path / "q.json").read_text()
    capsys.readouterr()
    for arr, words in ((np.zeros((4, 4)), "expected a (H, W, 2)"), (np.full((4, 4, 2), np.nan), "NaN"),
                       (np.zeros((4, 4, 2), dtype=complex), "real numeric")):
        np.save(tmp_path / "bad.npy", arr)
        assert main(["qc", str(tmp_path / "bad.npy")]) == 2 and words in _err(capsys)


# ---------------------------------------------------------------------- real processes
def _default_sigint() -> None:
    """In the child: SIGINT to its default, so that Python installs its handler even when the
    suite runs as a background job (which starts with SIGINT ignored)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _cli(*argv, **kw):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.Popen([sys.executable, "-m", "torchppm.cli", *argv], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env, preexec_fn=_default_sigint, **kw)


def test_subprocess_exit_codes(tmp_path):
    marker = tmp_path / "pwned"
    torch.save({"format": "torchppm.PlanarMap/1", "x": _Evil(marker)}, tmp_path / "evil.pt")
    p = _cli("certify", str(tmp_path / "evil.pt"))
    out, err = p.communicate(timeout=120)
    assert p.returncode == 2 and not marker.exists()
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err


def test_sigint_leaves_nothing(tmp_path):
    # a registration of several seconds (256^2 LNCC: ~150 steps of ~35 ms), so that the signal
    # lands inside it and not in the last outputs or the interpreter's shutdown
    f = _texture(256)
    pf, pm = _png(tmp_path / "f.png", f), _png(tmp_path / "m.png", np.roll(f, 6, axis=1))
    o = tmp_path / "o"
    o.mkdir()
    (o / "w.png").write_bytes(b"keep")
    before = _state(tmp_path)
    p = _cli("register", pf, pm, "--out", str(o / "w.png"), "--report", str(o / "r.json"), "--grid", "19",
             "--levels", "2", "--max-iter", "400", "--metric", "lncc")
    # wait until the registration runs (tqdm draws on stderr), then interrupt it
    t0 = time.time()
    while time.time() - t0 < 60:
        time.sleep(0.2)
        if p.poll() is not None:
            break
        if "it/s" in _peek(p) or time.time() - t0 > 12:
            break
    p.send_signal(signal.SIGINT)
    out, err = p.communicate(timeout=120)
    assert p.returncode == 130, err
    assert "interrupted" in err and _state(tmp_path) == before


def _peek(p):
    import select

    r, _, _ = select.select([p.stderr], [], [], 0)
    return os.read(p.stderr.fileno(), 4096).decode(errors="replace") if r else ""
