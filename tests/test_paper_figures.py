"""The paper experiments (benchmarks/paper/, run by benchmarks/paper_figures.py): set-ups, measurements against known
deformations and closed forms, the renderer against analytic inverses, and a low-resolution
smoke run of each experiment with the numbers the figures claim (folds without bounds, none
with them, certificates)."""
from __future__ import annotations

import json
import math
import os

import numpy as np
import pytest
import torch

from benchmarks import paper as P
from torchppm import BSplineBasis, Domain, PlanarMap
from torchppm import certificate as C
from torchppm.distortion import determinant, measure as distortion

TINY = P.Settings(collocation=100, dense_points=20_000, px=40, paper_n_cap=300, max_points=2_000_000,
                  horse_width=64)


@pytest.fixture(autouse=True)
def _one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _random_bspline_map(seed: int = 0, amp: float = 0.01) -> PlanarMap:
    dom = Domain.from_shape(40, 120)
    basis = BSplineBasis(dom, (6, 5))
    g = torch.Generator().manual_seed(seed)
    c = amp * torch.randn(1, basis.n, 2, generator=g, dtype=torch.float64)
    A = torch.tensor([[1.1, 0.2, 0.01], [-0.1, 0.9, 0.02]], dtype=torch.float64)
    return PlanarMap(basis, c, A)


# ----------------------------------------------------------------------------- set-ups
def test_bar_handles_turn_the_right_end_by_180_degrees():
    dom = Domain.from_shape(*P.BAR_SHAPE)
    xm, ym = dom.extent
    src, dst = P.bar_handles(dom)
    assert torch.equal(src[:2], dst[:2])  # left end fixed
    # rotation by pi about (xm, ym / 2), then the shift (0.1, -0.35)
    assert torch.allclose(dst[2], torch.tensor([0.12, ym / 2 - 0.37], dtype=torch.float64), atol=1e-15)
    assert torch.allclose(dst[3] - dst[2], -(src[3] - src[2]), atol=1e-15)
    assert bool(dom.contains(src).all())
    # the interactive path moves the right end rigidly: dst(0) = src, dst(1) = the U
    s0, d0 = P.bar_handles(dom, 0.0)
    assert torch.allclose(d0, src, atol=1e-15)
    for t in (0.25, 0.5, 0.75):
        _, dt = P.bar_handles(dom, t)
        assert torch.equal(dt[:2], src[:2])
        assert float(torch.linalg.vector_norm(dt[3] - dt[2])) == pytest.approx(ym - 0.04, rel=1e-12)
        ang = math.atan2(float(dt[3, 1] - dt[2, 1]), float(dt[3, 0] - dt[2, 0]))
        assert math.cos(ang - (math.pi / 2 - t * math.pi)) == pytest.approx(1.0, abs=1e-12)  # turned by -t pi
    with pytest.raises(ValueError, match="t"):
        P.bar_handles(dom, 1.5)


def test_tps_handles_rotate_the_middle_points_about_the_centre():
    src, dst = P.tps_handles(150.0)
    c = torch.tensor([0.5, 0.5], dtype=torch.float64)
    assert torch.equal(src[2:], dst[2:])
    a0 = torch.atan2(src[:2, 1] - c[1], src[:2, 0] - c[0])
    a1 = torch.atan2(dst[:2, 1] - c[1], dst[:2, 0] - c[0])
    turn = torch.remainder(a1 - a0, 2 * math.pi)
    assert torch.allclose(turn, torch.full((2,), math.radians(150.0), dtype=torch.float64), atol=1e-12)
    assert torch.allclose(torch.linalg.vector_norm(dst[:2] - c, dim=-1), torch.full((2,), 0.125, dtype=torch.float64))


def test_horse_mask_is_the_horse_and_handles_lie_on_it():
    m = P.horse_mask(64)
    assert m.shape == (52, 64) and m.dtype == bool
    assert 0.25 < m.mean() < 0.45  # the horse (False in skimage) covers about a third of the image
    assert not m[0, 0] and not m[-1, -1]  # corners are background
    src, dst = P.horse_handles(m)
    assert src.shape == dst.shape == (6, 2)
    assert bool(m[src[:, 1].astype(int), src[:, 0].astype(int)].all())  # snapped onto mask pixels
    np.testing.assert_allclose(dst - src, P.HORSE_MOVES * 63)
    with pytest.raises(ValueError, match="width"):
        P.horse_mask(8)
    with pytest.raises(ValueError, match="mask"):
        P.horse_handles(np.zeros((4, 4), dtype=bool))


# ----------------------------------------------------------------------------- measurements
def test_dense_stats_of_known_affine_maps():
    dom = Domain.from_shape(32, 64)
    basis = BSplineBasis(dom, (6, 6))
    stretch = PlanarMap(basis, affine=torch.tensor([[2.0, 0.0, 0.0], [0.0, 0.5, 0.1]], dtype=torch.float64))
    s = P.dense_stats(stretch, "iso", 5000)
    assert s["max_distortion"] == pytest.approx(2.0, abs=1e-12)  # max(Sigma, 1/sigma) = max(2, 2)
    assert s["min_det"] == pytest.approx(1.0, abs=1e-12)
    assert s["folds"] == 0 and s["fold_regions"] == 0
    assert s["points"] == s["grid"][0] * s["grid"][1]
    assert abs(s["points"] - 5000) < 200
    assert P.dense_stats(stretch, "conf", 5000)["max_distortion"] == pytest.approx(4.0, abs=1e-12)
    mirror = PlanarMap(basis, affine=torch.tensor([[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], dtype=torch.float64))
    m = P.dense_stats(mirror, "iso", 5000)
    assert m["folds"] == m["points"] and m["fold_regions"] == 1
    assert m["min_det"] == pytest.approx(-1.0) and m["max_distortion"] == math.inf
    with pytest.raises(ValueError, match="pmap"):
        P.dense_stats(PlanarMap(basis, batch_size=2))
    with pytest.raises(ValueError, match="domain"):
        P.dense_stats(stretch, domain=Domain.from_shape(10, 10))


def test_dense_stats_match_pointwise_jacobians_and_masks():
    pm = _random_bspline_map()
    s = P.dense_stats(pm, "iso", 3000)
    ny, nx = s["grid"]
    xs, ys = pm.domain.grid_axes(nx, ny)
    gy, gx = torch.meshgrid(ys, xs, indexing="ij")
    pts = torch.stack([gx.reshape(-1), gy.reshape(-1)], -1)
    J = pm.jacobian(pts).detach()
    assert s["max_distortion"] == pytest.approx(float(distortion(J, "iso").max()), rel=1e-12)
    assert s["min_det"] == pytest.approx(float(determinant(J).min()), rel=1e-12)
    # a masked domain of the same frame keeps only its points
    mask = torch.zeros(40, 120, dtype=torch.bool)
    mask[5:30, 10:70] = True
    md = Domain.from_mask(mask)
    sm = P.dense_stats(pm, "iso", 3000, md)
    inside = md.contains(pts)
    assert sm["points"] == int(inside.sum()) and 0 < sm["points"] < s["points"]
    assert sm["max_distortion"] == pytest.approx(float(distortion(J[inside], "iso").max()), rel=1e-12)


def test_grid_needed_is_strategy2_with_each_modulus():
    pm = _random_bspline_map(1)
    K, K_max = 1.5, 3.0
    g = P.grid_needed(pm, K, K_max, "iso")
    xm, ym = pm.domain.extent
    for name, mod in (("paper", C.paper_modulus(pm.basis, pm.coeffs)[0]),
                      ("local", C.local_modulus(pm.basis, pm.coeffs)[0])):
        L = mod(1.0)
        h = min(K_max - K, 1 / K - 1 / K_max) / L  # eq. (14) with omega(t) = L t
        assert g[name]["h"] == pytest.approx(h, rel=1e-12)
        step = math.sqrt(2.0) * h
        assert g[name]["n_per_side"] == math.ceil(xm / step - 1e-9) + 1
        assert g[name]["points"] == g[name]["n_per_side"] * (math.ceil(ym / step - 1e-9) + 1)
        assert g[name]["h_injectivity"] == pytest.approx((1 / K) / L, rel=1e-8)
        assert g[name]["h_injectivity"] < (1 / K) / L
    assert g["local"]["n_per_side"] < g["paper"]["n_per_side"]  # the local bound is tighter
    # certify builds exactly that grid for that h
    cert = C.certify(pm, K=K, h=g["local"]["h"], boundary=False)
    assert max(cert.grid_shape) == g["local"]["n_per_side"]
    assert cert.fill_distance <= g["local"]["h"] * (1 + 1e-12)
    # conformal: eq. (15), h = omega^-1(delta (K_max - K) / (K_max + K)); injectivity omega(h) < delta
    gc = P.grid_needed(pm, K, K_max, "conf", delta=0.2)
    Ll = C.local_modulus(pm.basis, pm.coeffs)[0](1.0)
    assert gc["local"]["h"] == pytest.approx(0.2 * (K_max - K) / (K_max + K) / Ll, rel=1e-12)
    assert gc["local"]["h_injectivity"] == pytest.approx(0.2 / Ll, rel=1e-8)


# ----------------------------------------------------------------------------- rendering
def test_scaled_map_is_exact():
    pm = _random_bspline_map(2)
    o, S = (0.3, -0.2), (2.0, 5.0)
    g = P.scaled_map(pm, o, S)
    x = torch.rand(300, 2, generator=torch.Generator().manual_seed(3), dtype=torch.float64) * 0.3
    want = (pm(x).detach() - torch.tensor(o, dtype=torch.float64)) * torch.tensor(S, dtype=torch.float64)
    assert torch.allclose(g(x).detach(), want, atol=1e-13)


def test_preimages_invert_an_affine_map():
    dom = Domain.from_shape(30, 90)
    xm, ym = dom.extent
    a = 0.4
    A = torch.tensor([[0.8 * math.cos(a), -0.8 * math.sin(a), 0.2],
                      [0.8 * math.sin(a), 0.8 * math.cos(a), 0.1]], dtype=torch.float64)
    pm = PlanarMap(BSplineBasis(dom, (6, 6)), affine=A)
    window = (-0.1, -0.1, 1.0, 0.8)
    pre, alpha, (left, right, bottom, top) = P.preimages(pm, window, 60)
    h, w = alpha.shape
    assert pre.shape == (h, w, 2) and (h, w) == (55, 67)  # 60 px per unit, square canvas pixels
    px = (right - left) / w
    assert px == pytest.approx((bottom - top) / h, rel=1e-12)
    ys, xs = np.mgrid[0:h, 0:w]
    canvas = np.stack([left + (xs + 0.5) * px, top + (ys + 0.5) * px], -1)
    Ainv = np.linalg.inv(A[:, :2].numpy())
    truth = (canvas - A[:, 2].numpy()) @ Ainv.T  # f^-1 of every canvas pixel centre
    inside = (truth[..., 0] >= 0) & (truth[..., 0] <= xm) & (truth[..., 1] >= 0) & (truth[..., 1] <= ym)
    on = alpha == 1.0
    assert on.sum() > 0.2 * on.size and (~inside).sum() > 0.2 * on.size
    np.testing.assert_allclose(pre[on], truth[on], atol=1e-9)
    assert not bool((on & ~inside).any())  # nothing drawn outside f(Omega)
    assert int((inside & (alpha == 0)).sum()) <= 0.05 * int(inside.sum())  # the image is drawn
    with pytest.raises(ValueError, match="window"):
        P.preimages(pm, (0.0, 0.0, -1.0, 1.0), 10)
    with pytest.raises(ValueError, match="px_per_unit"):
        P.preimages(pm, window, 0)


def test_checker_rgb_cells_and_special_square():
    pre = np.array([[[0.05, 0.05], [0.15, 0.05], [0.15, 0.15], [0.5, 0.5]]])
    rgb = P.checker_rgb(pre, 0.1)
    np.testing.assert_allclose(rgb[0, 0], P.LIGHT)
    np.testing.assert_allclose(rgb[0, 1], P.DARK)
    np.testing.assert_allclose(rgb[0, 2], P.LIGHT)
    special = P.checker_rgb(pre, 0.1, special=(0.4, 0.4, 0.6, 0.6))
    np.testing.assert_allclose(special[0, 3], P.RED)  # cell (5, 5): light -> full red
    np.testing.assert_allclose(special[0, :3], rgb[0, :3])


# ----------------------------------------------------------------------------- smoke runs
def _collect():
    lines = []
    return lines, (lambda rec: lines.append(json.loads(json.dumps(P.json_safe(rec), allow_nan=False))))


def test_fig5_smoke_unconstrained_folds_bounded_ones_certified(tmp_path):
    lines, emit = _collect()
    recs, dfs = P.run_fig5(str(tmp_path), TINY, emit)
    assert len(lines) == 7 and os.path.getsize(tmp_path / "fig5_bar.png") > 10_000
    by = {(r["kind"], r["K"]): r for r in lines}
    free = by[("iso", None)]
    assert free["dense"]["folds"] > 0 and free["dense"]["min_det"] < 0
    assert free["certificate"]["globally_injective"] is False and not free["certificate"]["certified"]
    assert free["solve"]["handle_residual_max_px"] < 1e-4  # without bound the handles are met
    for kind in ("iso", "conf"):
        for K in (2.0, 3.0, 4.0):
            r = by[(kind, K)]
            assert r["dense"]["folds"] == 0 and r["dense"]["min_det"] > 0
            assert r["collocation"]["max_distortion"] <= K
            g = r["grid_needed"]
            assert g["K_max"] == 2 * K
            assert g["local"]["n_per_side"] < g["paper"]["n_per_side"]
            assert r["at_paper_grid"]["n_per_side"] == 300
    iso3 = by[("iso", 3.0)]["certificate"]
    assert iso3["certified"] and iso3["globally_injective"] and iso3["k_max"] <= 6.0
    assert iso3["grid"].startswith("strategy 2")
    assert all(r["figure"].endswith("fig5_bar.png") for r in lines)


def test_fig8_and_main_cli(tmp_path, capsys):
    P.main(["--quick", "--out", str(tmp_path), "--only", "fig8", "--threads", "1"])
    out = [json.loads(l) for l in capsys.readouterr().out.strip().splitlines()]
    recs = [r for r in out if r["experiment"] == "fig8"]
    assert [r["K"] for r in recs] == [None, 3.0, 5.0] and out[-1]["experiment"] == "total"
    assert os.path.exists(tmp_path / "fig8_tps_square.png")
    free, k3, k5 = recs
    assert free["dense"]["folds"] > 0.05 * free["dense"]["points"]  # the middle folds over
    assert free["certificate"]["globally_injective"] is False
    for r, K in ((k3, 3.0), (k5, 5.0)):
        assert r["dense"]["folds"] == 0 and r["collocation"]["max_distortion"] <= K
        assert r["lam"] == P.TPS_LAM and r["lam_paper"] == P.PAPER_LAM_BH
        # TPS has no local bound: both entries are the paper's modulus
        assert r["grid_needed"]["local"]["n_per_side"] == r["grid_needed"]["paper"]["n_per_side"]
        assert "fallback" in r["grid_needed"]["local"]["modulus"]


def test_shape_aware_smoke_reports_no_certificate(tmp_path):
    lines, emit = _collect()
    P.run_shape_aware(str(tmp_path), TINY, emit)
    assert [r["K"] for r in lines] == [None, 3.0]
    r = lines[1]
    assert r["n_basis"] == 40 and r["domain_px"] == [52, 64]
    assert r["collocation"]["max_distortion"] <= 3.0
    assert r["certificate"]["k_max"] is None and not r["certificate"]["certified"]
    assert "no gradient modulus" in r["certificate"]["reason"]
    assert r["grid_needed"]["paper"]["modulus"] is None
    assert r["dense_inner_2px"]["points"] < r["dense"]["points"]
    assert os.path.exists(tmp_path / "shape_aware_horse.png")


def test_fig3_6_smoke_active_set_grows_as_the_bar_bends(tmp_path):
    lines, emit = _collect()
    P.run_fig3_6(str(tmp_path), TINY, emit=emit)
    assert [r["stage"] for r in lines] == [0.333, 0.667, 1.0]
    assert all(r["always_active"] == 16 and r["active"] >= 16 for r in lines)
    assert lines[-1]["active"] > lines[0]["active"]
    assert all(r["collocation"]["max_distortion"] <= 2.0 and r["collocation"]["folds"] == 0 for r in lines)
    assert lines[0]["K"] == 2.0
    assert lines[0]["K_high"] == pytest.approx(0.1 + 0.9 * 2) and lines[0]["K_low"] == pytest.approx(1.5)
    assert lines[-1]["certificate"]["certified"] and lines[-1]["certificate"]["globally_injective"]
    assert os.path.exists(tmp_path / "fig3_6_active_set.png")


def test_entry_script_help_runs_from_any_directory(tmp_path):
    import subprocess
    import sys

    script = os.path.join(os.path.dirname(__file__), os.pardir, "benchmarks", "paper_figures.py")
    res = subprocess.run([sys.executable, script, "--help"], capture_output=True, text=True, cwd=tmp_path,
                         timeout=120)
    assert res.returncode == 0, res.stderr
    text = " ".join(res.stdout.split())  # argparse wraps lines to the terminal width
    assert "Provably Good Planar Mappings" in text and "--quick" in text
    for name in P.EXPERIMENTS:
        assert name in text
