"""Conventions of the competitor wrappers in benchmarks/_competitors.py.

A smooth random texture shifted by a known translation t = (2, 1) px: moving(y) =
fixed(y - t), so f(x) = x + t maps fixed to moving coordinates and every wrapper must
return d ~ (2, 1) in (x, y) order (a swapped or negated convention gives (1, 2) or
(-2, -1)). elastix and ANTs are skipped (with the reason) when not installed.
"""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from scipy import ndimage

from benchmarks import _competitors as C

SHIFT_XY = (2.0, 1.0)


@pytest.fixture(scope="module")
def pair():
    rng = np.random.default_rng(0)
    canvas = ndimage.gaussian_filter(rng.random((96, 96)), 2.0)
    canvas = (canvas - canvas.min()) / (canvas.max() - canvas.min())
    # ndimage.shift(a, s)(p) = a(p - s), s in (row, col): moving(y) = fixed(y - t)
    moved = ndimage.shift(canvas, (SHIFT_XY[1], SHIFT_XY[0]), order=3, mode="mirror")
    return canvas[16:80, 16:80].copy(), moved[16:80, 16:80].copy()


def _interior_median(d: np.ndarray, margin: int = 12) -> np.ndarray:
    assert d.shape == (64, 64, 2) and d.dtype == np.float64
    return np.median(d[margin:-margin, margin:-margin].reshape(-1, 2), axis=0)


def test_flow_to_displacement_swaps_components():
    flow = np.zeros((2, 3, 4))
    flow[0] = 1.5   # v (rows, y)
    flow[1] = -0.5  # u (cols, x)
    d = C.flow_to_displacement(flow)
    assert d.shape == (3, 4, 2)
    np.testing.assert_array_equal(d[..., 0], -0.5)
    np.testing.assert_array_equal(d[..., 1], 1.5)
    with pytest.raises(ValueError, match="flow"):
        C.flow_to_displacement(np.zeros((3, 4, 2)))


@pytest.mark.parametrize("name", ["tvl1", "ilk"])
def test_skimage_translation(pair, name):
    fixed, moving = pair
    res = getattr(C, name)(fixed, moving)
    np.testing.assert_allclose(_interior_median(res.displacement), SHIFT_XY, atol=0.1)
    assert res.seconds > 0


@pytest.mark.skipif(not C.sitk_available(), reason="SimpleITK is not importable")
@pytest.mark.parametrize("metric", ["correlation", "mattes_mi"])
def test_sitk_bspline_translation(pair, metric):
    fixed, moving = pair
    res = C.sitk_bspline(fixed, moving, metric=metric, mesh=4, iterations=50,
                         shrink=(2, 1), smoothing=(1.0, 0.0))
    np.testing.assert_allclose(_interior_median(res.displacement), SHIFT_XY, atol=0.15)
    # deterministic on one thread: all pixels are sampled (with ITK's default thread pool the
    # Mattes histogram's partial sums are merged in a varying order: ~1e-7 differences)
    one = [C.sitk_bspline(fixed, moving, metric=metric, mesh=4, iterations=50, shrink=(2, 1),
                          smoothing=(1.0, 0.0), threads=1) for _ in range(2)]
    np.testing.assert_allclose(one[1].displacement, one[0].displacement, atol=1e-9)


@pytest.mark.skipif(not C.elastix_available(), reason="itk-elastix is not installed (the bench extra)")
@pytest.mark.parametrize("metric", ["AdvancedNormalizedCorrelation", "AdvancedMattesMutualInformation"])
def test_elastix_translation(pair, metric):
    fixed, moving = pair
    res = C.elastix(fixed, moving, metric=metric, resolutions=2, MaximumNumberOfIterations=100)
    np.testing.assert_allclose(_interior_median(res.displacement), SHIFT_XY, atol=0.15)
    assert res.seconds > 0 and res.info["settings"]["maps"][0]["Metric"] == [metric]


@pytest.mark.skipif(not C.elastix_available(), reason="itk-elastix is not installed (the bench extra)")
def test_elastix_affine_then_bspline_and_bad_stage(pair):
    fixed, moving = pair
    res = C.COMPETITORS["elastix_affine_bspline"](fixed, moving, resolutions=2, MaximumNumberOfIterations=100)
    assert res.name == "elastix_affine_bspline"
    assert [m["Transform"] for m in res.info["settings"]["maps"]] == [["AffineTransform"], ["BSplineTransform"]]
    np.testing.assert_allclose(_interior_median(res.displacement), SHIFT_XY, atol=0.15)
    with pytest.raises(ValueError, match="stages"):
        C.elastix(fixed, moving, stages=("nope",))


@pytest.mark.skipif(not C.ants_available(), reason="antspyx is not installed (the bench extra)")
def test_ants_syn_translation(pair):
    fixed, moving = pair
    res = C.ants_syn(fixed, moving, reg_iterations=(40, 20))
    np.testing.assert_allclose(_interior_median(res.displacement), SHIFT_XY, atol=0.2)
    assert res.info["settings"]["syn_metric"] == "CC"
    with pytest.raises(ValueError, match="type_of_transform"):
        C.ants_syn(fixed, moving, type_of_transform="SyN")


def test_bad_inputs(pair):
    fixed, moving = pair
    with pytest.raises(ValueError, match="moving"):
        C.tvl1(fixed, moving[:-1])
    with pytest.raises(ValueError, match="fixed"):
        C.ilk(fixed[None], moving)
    with pytest.raises(ValueError, match="moving"):
        bad = moving.copy()
        bad[0, 0] = np.nan
        C.tvl1(fixed, bad)
    if C.sitk_available():
        with pytest.raises(ValueError, match="metric"):
            C.sitk_bspline(fixed, moving, metric="nope")


def test_registry_entries_share_one_signature(pair):
    fixed, moving = pair
    optional = {"elastix", "elastix_affine_bspline"} if C.elastix_available() else set()
    optional |= {"ants_syn"} if C.ants_available() else set()
    assert set(C.COMPETITORS) == {"tvl1", "ilk", "sitk_bspline"} | optional
    direct = C.tvl1(fixed, moving)
    via = C.COMPETITORS["tvl1"](fixed, moving, multimodal=True)
    assert via.name == "tvl1"
    np.testing.assert_array_equal(via.displacement, direct.displacement)


def test_registration_repeats_take_the_median_of_rounds_of_the_methods_in_turn(monkeypatch):
    from benchmarks import registration as R

    order, walls = [], iter([0.3, 0.5, 0.1, 0.9, 0.2, 0.4])   # tvl1, ilk, tvl1, ilk, tvl1, ilk
    real = R.run_method

    def timed(m, *a, **k):
        r = real(m, *a, **k)
        order.append(m)
        return C.CompetitorResult(r.name, r.displacement, next(walls), r.info)

    monkeypatch.setattr(R, "run_method", timed)
    a, b = R.benchmark_pair("identity", ["tvl1", "ilk"], repeats=3)
    assert order == ["tvl1", "ilk"] * 3
    assert a["seconds_runs"] == [0.3, 0.1, 0.2] and a["seconds"] == pytest.approx(0.2)
    assert b["seconds"] == pytest.approx(0.5) and b["time_ratio_vs_tvl1"] == pytest.approx(2.5)
    assert a["epe_mean_px"] < 0.05


def test_registration_records_carry_machine_info_and_seconds():
    from benchmarks import registration as R

    assert R.METHODS == ("torchppm",) + tuple(C.COMPETITORS)
    (rec,) = R.benchmark_pair("identity", ["tvl1"])
    assert rec["pair"] == "identity" and rec["method"] == "tvl1" and "error" not in rec
    assert {"cpu_count", "cpu_model", "torch_threads", "torch_version", "python", "machine"} <= set(rec["machine"])
    assert rec["machine"]["torch_threads"] == 1  # tests/conftest.py
    assert rec["seconds"] > 0 and rec["time_ratio_vs_tvl1"] == pytest.approx(1.0)
    assert rec["time_ratio_vs_elastix"] is None and rec["cpu_seconds"] >= 0
    assert rec["epe_mean_px"] < 0.05 and rec["folds"] == 0
    json.dumps(rec, allow_nan=False)  # strict JSON (non-finite -> null)


@pytest.mark.parametrize("script", ["registration", "solver", "certify"])
def test_benchmark_device_option_without_cuda_is_a_usage_error(script, capsys):
    # --device cuda on a machine without CUDA: argparse's usage error (exit 2) naming the option,
    # before any measurement
    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    import importlib

    mod = importlib.import_module(f"benchmarks.{script}")
    argv = {"registration": ["--methods", "torchppm", "--pairs", "identity"], "solver": ["--projection-only"],
            "certify": ["--batch-only"]}[script]
    with pytest.raises(SystemExit) as exc:
        mod.main(argv + ["--device", "cuda"])
    assert exc.value.code == 2
    err = capsys.readouterr()
    assert "--device: 'cuda' asked for, but torch has no CUDA device here" in err.err and err.out == ""


def test_torchppm_record_names_its_device_and_certificate():
    from benchmarks import registration as R

    (rec,) = R.benchmark_pair("smooth", ["torchppm"], {"torchppm": {"device": "cpu", "max_iter": 20}})
    assert rec["device"] == "cpu" and rec["settings"]["device"] == "cpu"
    assert rec["epe_mean_px"] < 0.1 and rec["folds"] == 0 and rec["globally_injective"]
    # Gauss-Newton steps within the bound: checked every third iteration and at each level's end,
    # never projected
    assert 0 < rec["checks"] < rec["iterations"] and rec["projections"] == 0


def test_certify_batch_line_on_the_cpu_device_equals_the_loop():
    from benchmarks import certify as B

    rec = B.batch_line(repeats=1, n_maps=2, size=64, grid=6, device="cpu")
    assert rec["device"] == "cpu" and rec["same_as_loop"] and rec["all_certified"]


def test_resampled_pair_keeps_its_ground_truth():
    # the bundled smooth pair at 2x: the resampled displacement still warps moving onto fixed
    # (NCC of the truth as at 256^2) and is the 256^2 one scaled by (511 / 255) at the corners
    from benchmarks import registration as R

    f, m, gt, _ = R.load_pair("smooth")
    f2, m2, gt2, _ = R.load_pair("smooth", size=511)
    assert f2.shape == (511, 511) and gt2.shape == (511, 511, 2)
    s = 510 / 255
    np.testing.assert_allclose(gt2[0, 0], s * gt[0, 0], rtol=1e-6)
    np.testing.assert_allclose(gt2[-1, -1], s * gt[-1, -1], rtol=1e-6)
    before = R.similarity(f2, m2, "ncc")
    truth = R.similarity(f2, R.warp_moving(m2, gt2), "ncc")
    assert truth > 0.998 and truth > before + 0.03
    assert abs(truth - R.similarity(f, R.warp_moving(m, gt), "ncc")) < 2e-3
    with pytest.raises(ValueError, match="size"):
        R.resample_pair(f, m, gt, 4)
