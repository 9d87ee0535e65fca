"""Tests of the stochastic-similarity defaults of registration (torchppm.registration.sampling,
the level policy of torchppm.registration.levels, register's ``samples="auto"``) and of the
affine stage's cost controls (torchppm.affine)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from torchppm.affine import AFFINE_PIXELS, affine_align
from torchppm.domain import Domain
from torchppm.metrics import get_metric
from torchppm.register import AUTO_SAMPLES, Registration, register
from torchppm.registration import LevelObjective, level_schedule
from torchppm.registration.levels import MAX_PROJECTED, build_level, projected_fraction
from torchppm.registration.sampling import MAX_FRACTION, OBSERVED_PIXELS, SubLattice

DATA = Path(__file__).resolve().parents[1] / "data"


def smooth_image(n: int = 64, seed: int = 0) -> torch.Tensor:
    from scipy import ndimage

    rng = np.random.default_rng(seed)
    t = ndimage.gaussian_filter(rng.random((n, n)), 2.0)
    return torch.tensor((t - t.min()) / (t.max() - t.min()), dtype=torch.float32)


def test_auto_samples_per_metric():
    assert AUTO_SAMPLES == {"mi": 2048, "ncc": 16384}
    img = smooth_image(32)
    got = {m: Registration(img, img, metric=m, grid=5, levels=1, max_iter=1).samples
           for m in ("ncc", "mi", "ssd", "lncc")}
    assert got == {"ncc": 16384, "mi": 2048, "ssd": None, "lncc": None}
    assert Registration(img, img, metric="ncc", grid=5, levels=1, samples=None).samples is None


def test_ncc_default_subsamples_only_the_256_level():
    # 16384 pixels: only a lattice of at least 32768 pixels is sub-sampled (the 256 x 256 level
    # of the bundled pairs, not its 129 x 129 one)
    assert SubLattice((256, 256), AUTO_SAMPLES["ncc"]).enabled
    assert not SubLattice((129, 129), AUTO_SAMPLES["ncc"]).enabled
    assert SubLattice((256, 256), AUTO_SAMPLES["ncc"]).size == (128, 128)


def test_observed_lattice_is_fixed_and_apart_from_the_draws():
    s = SubLattice((256, 256), 4096, seed=3)
    rows, cols = s.observed
    assert len(rows) * len(cols) == pytest.approx(OBSERVED_PIXELS, rel=0.01)
    assert bool((rows[1:] > rows[:-1]).all()) and int(rows.max()) < 256
    again = SubLattice((256, 256), 16384, seed=3).observed  # the same for any samples
    assert torch.equal(again[0], rows) and torch.equal(again[1], cols)
    d1, d2 = s.draw(), s.draw()
    assert not torch.equal(d1[0], d2[0])  # fresh draws each step
    assert s.observed[0] is rows  # the observed lattice does not move
    # small levels (below OBSERVED_PIXELS / MAX_FRACTION pixels) observe every pixel
    assert SubLattice((129, 129), 2048).enabled and SubLattice((129, 129), 2048).observed is None
    assert 129 * 129 < OBSERVED_PIXELS / MAX_FRACTION <= 256 * 256
    assert SubLattice((256, 256), None).observed is None


def test_projected_fraction_of_a_history():
    h = [{"level": 0, "projected": [False, True]}, {"level": 0, "projected": [False, False]},
         {"level": 1, "projected": [True, True]}]
    assert projected_fraction(h, 0) == 0.5 and projected_fraction(h, 1) == 1.0
    assert projected_fraction(h, -1) == 0.0 and projected_fraction(h, 2) == 0.0


def test_level_after_a_projected_level_keeps_every_pixel():
    img = smooth_image(64)
    reg = Registration(img, torch.roll(img, 1, 1), metric="ncc", grid=5, levels=2, samples=256, optimizer="adam")
    assert reg.sampler.enabled  # 33 x 33 level: sub-sampled
    quiet = [{"level": 0, "projected": [False]}] * 9 + [{"level": 0, "projected": [True]}]
    reg.history = list(quiet)  # 10 %: still sub-sampled
    assert build_level(reg, 1).sampler.enabled and build_level(reg, 1).optimizer.stochastic
    reg.history = quiet + [{"level": 0, "projected": [True]}]  # 2 of 11 > MAX_PROJECTED
    assert projected_fraction(reg.history, 0) > MAX_PROJECTED
    lv = build_level(reg, 1)
    assert lv.sampler.draw() is None and not lv.optimizer.stochastic


def test_affine_stage_evaluates_sub_lattices_and_batches_the_starts():
    from scipy import ndimage

    n = 160
    fx = smooth_image(n, seed=4)
    mv = torch.tensor(ndimage.rotate(fx.numpy(), 10.0, reshape=False, order=3, mode="reflect"),
                      dtype=torch.float32)
    dom = Domain.from_shape(n, n)
    specs = level_schedule(dom, "bspline", 7, 2)  # 41^2 (grid 5), 81^2 (grid 7), 160^2 (grid 7)
    seen = []

    class Spy(LevelObjective):
        def __call__(self, coeffs, affine, items, sub=None):
            npx = self.spec.shape[0] * self.spec.shape[1] if sub is None else len(sub[0]) * len(sub[1])
            seen.append((self.spec.shape, coeffs.shape[0], npx))
            return super().__call__(coeffs, affine, items, sub)

    objs = [Spy(s, fx[None, None], mv[None, None], None, get_metric("ncc"), False, 0.0, overlap=True)
            for s in specs]
    A, hist = affine_align(objs, [s.basis for s in specs], dom, "rigid", 1)
    assert max(p for _, _, p in seen) <= AFFINE_PIXELS
    assert {s for s, _, _ in seen} == {(41, 41), (81, 81), (160, 160)}
    assert seen[0][1] == 7  # the first call: the 7 rotations (no centre-of-mass shift given) at once
    angle = float(torch.rad2deg(torch.atan2(A[0, 1, 0], A[0, 0, 0])))
    assert abs(abs(angle) - 10.0) < 0.5, angle


def bundled(pair: str):
    from skimage import io

    d = DATA / pair
    fx = io.imread(d / "fixed.png").astype(np.float64) / 255.0
    mv = io.imread(d / "moving.png").astype(np.float64) / 255.0
    gt = np.load(d / "displacement.npy").astype(np.float64)
    H, W = fx.shape
    ys, xs = np.mgrid[0:H, 0:W]
    f = np.stack([xs, ys], -1) + gt
    ok = (f[..., 0] >= 0) & (f[..., 0] <= W - 1) & (f[..., 1] >= 0) & (f[..., 1] <= H - 1)
    return fx, mv, gt, ok


# the defaults on the bundled pairs (benchmarks/registration.py's settings and scoring); the
# bounds: elastix's EPE on the pair (benchmark run of this version) and the measured EPE + ~25 %
# (Gauss-Newton steps, the default for NCC; Adam on sub-lattices measured 0.027, 0.032, 0.046)
@pytest.mark.parametrize("pair, kw, measured, elastix", [
    ("smooth", {}, 0.025, 0.042),
    ("affine", {}, 0.026, 0.056),  # elastix affine + B-spline
    ("misaligned", {"init": "affine"}, 0.046, 0.218),  # elastix affine + B-spline
])
def test_defaults_on_bundled_pairs(pair, kw, measured, elastix):
    fx, mv, gt, ok = bundled(pair)
    res = register(fx, mv, metric="ncc", K=3.0, kind="iso", grid=19, levels=3, threads=1, **kw)
    epe = float(np.linalg.norm(res.displacement[0].numpy() - gt, axis=-1)[ok].mean())
    assert epe < min(elastix, 1.25 * measured), epe
    assert res.qc.folds == 0 and res.certificate.locally_injective
    finest = [h["loss"][0] for h in res.history if h["level"] == 2]
    assert len(finest) >= 2 and min(finest[1:]) < 0.9 * finest[0]  # the finest level refines (not ending at its start)


def test_stationary_subsampled_level_ends_without_moving():
    # identical images: the sub-sampled gradient at the identity is below Adam's eps; the step is
    # not taken (Adam would turn the noise into a full step) and the level ends at its next
    # observation, so the map stays the identity exactly
    g = torch.Generator().manual_seed(7)
    img = torch.nn.functional.avg_pool2d(torch.rand(1, 1, 160, 160, generator=g), 5, 1, 2)[0]
    res = register(img, img, metric="ncc", grid=6, levels=1, samples=2048, eval_every=5, max_iter=60,
                   optimizer="adam")
    assert len(res.history) <= 6
    assert float(res.displacement.abs().max()) == 0.0
