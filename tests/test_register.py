"""Certified registration: known deformations, identity, folds, batches, MI, bad input."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

import torchppm as ppm
from torchppm.images import read_image
from torchppm.register import Registration, register

DATA = Path(__file__).resolve().parents[1] / "data"


def _pair(name):
    f = read_image(str(DATA / name / "fixed.png"))
    m = read_image(str(DATA / name / "moving.png"))
    gt = np.load(DATA / name / "displacement.npy").astype(np.float64)
    return f, m, gt


def _epe(res, gt, b=0):
    d = res.displacement[b].detach().cpu().numpy()
    return float(np.linalg.norm(d - gt, axis=-1).mean())


def _swirl_pair(size=64, angle_deg=240.0, radius=0.45, seed=0):
    """A textured image and its swirl (fixed -> moving map f known analytically)."""
    g = torch.Generator().manual_seed(seed)
    base = torch.rand(1, 1, size // 4, size // 4, generator=g, dtype=torch.float64)
    fixed = F.interpolate(base, size=(size, size), mode="bicubic", align_corners=True).clamp(0, 1)
    c = (size - 1) / 2.0
    ys, xs = torch.meshgrid(torch.arange(size, dtype=torch.float64), torch.arange(size, dtype=torch.float64),
                            indexing="ij")
    dx, dy = xs - c, ys - c
    r = torch.sqrt(dx ** 2 + dy ** 2)
    R = radius * size
    w = torch.clamp(1 - r / R, min=0) ** 2
    th = math.radians(angle_deg) * w
    # moving(y) = fixed(g(y)) with g the inverse swirl (rotation by -theta(r), radius preserved)
    gx = c + torch.cos(-th) * dx - torch.sin(-th) * dy
    gy = c + torch.sin(-th) * dx + torch.cos(-th) * dy
    grid = torch.stack([2 * gx / (size - 1) - 1, 2 * gy / (size - 1) - 1], -1)[None]
    moving = F.grid_sample(fixed, grid, mode="bilinear", padding_mode="border", align_corners=True)
    return fixed[0].float(), moving[0].float()


def test_recovers_known_smooth_deformation():
    f, m, gt = _pair("smooth")
    res = register(f, m, metric="ncc", K=3.0)
    assert _epe(res, gt) < 0.5
    assert res.qc.folds == 0
    assert res.certificate.locally_injective
    assert res.certificate.k_max is not None and res.certificate.k_max >= res.certificate.max_distortion_on_points
    # the warped image is moving(f(x)) and is closer to fixed than moving was
    assert float((res.warped[0] - f).abs().mean()) < 0.5 * float((m - f).abs().mean())
    assert res.displacement.shape == (1, 256, 256, 2)
    # history: the loss went down; iterations are recorded
    losses = [h["loss"][0] for h in res.history]
    assert losses[-1] < losses[0]


def test_no_motion_returns_identity():
    f, m, _ = _pair("identity")
    res = register(f, m, metric="ncc", K=3.0)
    assert float(res.displacement.abs().max()) < 0.05
    assert res.certificate.locally_injective
    assert res.certificate.globally_injective is True
    assert res.certificate.k_max == pytest.approx(1.0, abs=0.05)


def test_swirl_unconstrained_folds_constrained_certified():
    f, m = _swirl_pair()
    kw = dict(metric="ssd", grid=11, levels=1, alpha=0.0, lr=4.0, max_iter=200, collocation=48)
    free = Registration(f, m, K=None, **kw).run()
    assert free.qc.folds > 0, "the unconstrained run should fold on this swirl"
    con = Registration(f, m, K=3.0, **kw).run()
    assert con.qc.folds == 0
    assert con.certificate.locally_injective
    assert con.certificate.k_max is not None


def test_projection_every_few_iterations_and_every_level_ends_within_the_bound():
    from torchppm.registration.levels import PROJECT_EVERY

    assert PROJECT_EVERY > 1
    f, m = _swirl_pair(size=64, angle_deg=120)
    reg = Registration(f, m, metric="ncc", K=1.6, grid=11, levels=2, optimizer="adam", lr=2.0,
                       max_iter=25, collocation=32, threads=1)
    ends = []
    while not reg.done:
        level, proj, opt = reg.level, reg.projection, reg.level_optimizer
        rec = reg.step()
        if reg.done or reg.level != level:   # the level ended: its map is within K on all of Z
            D = proj.projector.distortion(opt.theta(0).to(torch.float64))
            ends.append((level, rec["iteration"], float(D.max())))
    assert [e[0] for e in ends] == [0, 1]
    for _, _, dmax in ends:
        assert dmax <= 1.6 * (1 + 1e-6)
    projected = 0
    for h in reg.history:
        checked = h["max_distortion"][0] is not None
        last = any(h["level"] == lv and h["iteration"] == it for lv, it, _ in ends)
        # checked on every PROJECT_EVERY-th iteration of a level and on its last one only
        assert checked == (h["iteration"] % PROJECT_EVERY == 0 or last)
        projected += h["projected"][0]
    assert projected > 0   # the bound binds on this pair: the test exercises the free steps
    # read before the end, on a free step: the result is projected first
    early = Registration(f, m, metric="ncc", K=1.6, grid=11, levels=2, optimizer="adam", lr=2.0,
                         max_iter=25, collocation=32, threads=1)
    while early.level == 0 or early._it % PROJECT_EVERY == 0:
        early.step()
    off = float(early.projection.projector.distortion(early.level_optimizer.theta(0).to(torch.float64)).max())
    early.result()
    on = float(early.projection.projector.distortion(early.pmap.theta()[0].detach().to(torch.float64)).max())
    assert off > 1.6 * (1 + 1e-6) >= on


def test_result_certificate_refines_its_grid_when_the_bound_exceeds_K():
    from torchppm.certificate import certify
    from torchppm.mapping import evaluate

    f, m = _swirl_pair(size=64, angle_deg=120)
    kw = dict(metric="ncc", K=2.0, grid=11, levels=2, optimizer="adam", lr=2.0, max_iter=25, collocation=32,
              threads=1)
    res = Registration(f, m, **kw).run()
    plain = certify(res.map, K=2.0)   # the grid planned for 2 K
    assert plain.max_distortion_on_points < 2.0 < plain.k_max
    c = res.certificate
    # the rows above K scanned again on a finer grid (certificate.bands), the first grid's h kept
    assert c.k_max <= 2.0 < plain.k_max and c.points_evaluated > plain.points_evaluated
    assert "refined" in c.notes[-1] and "% of the domain" in c.notes[-1] and c.globally_injective
    # the refined bound holds: the distortion at 40000 random points of the domain (svdvals)
    xm, ym = res.map.domain.extent
    pts = torch.rand(40000, 2, generator=torch.Generator().manual_seed(5), dtype=torch.float64) * torch.tensor(
        [xm, ym], dtype=torch.float64)
    _, J = evaluate(res.map.basis, res.map.coeffs.detach().double(), res.map.affine.detach().double(), pts)
    s = torch.linalg.svdvals(J[0])
    assert float(torch.maximum(s[:, 0], 1.0 / s[:, 1]).max()) <= c.k_max
    # a given fill distance is used as it is
    given = Registration(f, m, certify_kwargs={"h": plain.fill_distance}, **kw).run().certificate
    assert given.k_max == pytest.approx(plain.k_max, rel=1e-9) and not given.notes[-1:] == c.notes[-1:]


def test_gradients_reach_coefficients():
    f, m = _swirl_pair(size=48, angle_deg=30)
    reg = Registration(f, m, metric="ssd", grid=7, levels=1, max_iter=5, overlap=False)  # the plain mean
    torch.manual_seed(0)
    with torch.no_grad():
        reg.pmap.coeffs.normal_(0, 1e-3)
    loss = reg.loss().sum()
    loss.backward()
    g = reg.pmap.coeffs.grad.clone()
    assert float(g.abs().max()) > 0
    # central finite differences of the same loss evaluated entirely in float64
    mov = reg.objective.moving.double()
    fix = reg.objective.fixed.double()

    def loss64():
        w = F.grid_sample(mov, reg.pmap.sampling_grid(), mode="bicubic", padding_mode="border",
                          align_corners=True)
        th = reg.pmap.theta().detach()
        bend = torch.einsum("bki,kl,bli->b", th, reg.objective.Q, th).sum()
        return float((((w - fix) ** 2).mean() + reg.alpha * bend).detach())

    assert loss64() == pytest.approx(float(loss), rel=1e-5)
    for b, k, i in [(0, 20, 0), (0, 24, 1), (0, 30, 0)]:
        eps = 1e-6
        with torch.no_grad():
            reg.pmap.coeffs[b, k, i] += eps
            lp = loss64()
            reg.pmap.coeffs[b, k, i] -= 2 * eps
            lm = loss64()
            reg.pmap.coeffs[b, k, i] += eps
        fd = (lp - lm) / (2 * eps)
        assert fd == pytest.approx(float(g[b, k, i]), rel=1e-3, abs=1e-8)


def test_batch_of_two_equals_two_single_runs():
    f1, m1 = _swirl_pair(size=48, angle_deg=40, seed=1)
    f2, m2 = _swirl_pair(size=48, angle_deg=90, seed=2)
    kw = dict(metric="ncc", grid=7, levels=2, max_iter=40, K=2.0)
    r1 = register(f1, m1, **kw)
    r2 = register(f2, m2, **kw)
    rb = register(torch.stack([f1, f2]), torch.stack([m1, m2]), **kw)
    assert torch.allclose(rb.displacement[0], r1.displacement[0], atol=1e-5)
    assert torch.allclose(rb.displacement[1], r2.displacement[0], atol=1e-5)
    assert len(rb.certificates) == 2
    assert rb.certificates[1].k_max == pytest.approx(r2.certificate.k_max, rel=1e-6)
    # the pairs are certified in one certify_batch call, each as certify_tight certifies it alone
    from torchppm.certificate import certify_tight
    for b, r in enumerate((r1, r2)):
        alone = certify_tight(r.map, K=2.0)
        assert (rb.certificates[b].batch_index, rb.certificates[b].batch_size) == (b, 2)
        assert r.certificate.k_max == pytest.approx(alone.k_max, rel=1e-12)
        assert r.certificate.fill_distance == alone.fill_distance


def test_intensity_inverted_pair_registers_with_mi():
    f, m, gt = _pair("multimodal")
    before = float(np.linalg.norm(gt, axis=-1).mean())
    res = register(f, m, metric="mi", K=3.0)
    assert _epe(res, gt) < 0.5 * before
    assert res.qc.folds == 0
    assert res.certificate.locally_injective


def test_project_after_own_step():
    dom = ppm.Domain.from_shape(64, 64)
    basis = ppm.BSplineBasis(dom, (7, 7))
    torch.manual_seed(3)
    pmap = ppm.PlanarMap(basis)
    with torch.no_grad():
        pmap.coeffs.normal_(0, 0.15)  # a network's prediction that folds
    from torchppm.projection import Projector

    proj = Projector(basis, K=3.0, collocation=48)
    before = float(proj.distortion(pmap.theta()[0].detach()).max())
    assert before > 3.0
    reps = ppm.project_(pmap, projector=proj)
    after = float(proj.distortion(pmap.theta()[0].detach()).max())
    assert reps[0].solved and after <= 3.0 + 1e-9


@pytest.mark.parametrize("bad", ["shape", "nan", "constant", "small"])
def test_bad_input(bad):
    f, m = _swirl_pair(size=32, angle_deg=10)
    if bad == "shape":
        with pytest.raises(ValueError, match="moving: shape .* resample the moving image"):
            register(f, m[:, :20])
        with pytest.raises(ValueError, match="moving: 3 channels where fixed has 1"):
            register(f, m.expand(3, -1, -1))
    elif bad == "nan":
        m2 = m.clone()
        m2[0, 3, 3] = float("nan")
        with pytest.raises(ValueError, match="NaN"):
            register(f, m2)
    elif bad == "constant":
        with pytest.raises(ValueError, match="constant"):
            register(torch.ones(32, 32), m)
    else:
        with pytest.raises(ValueError, match="smaller than"):
            register(f[:, :12, :12], m[:, :12, :12], grid=19)


def test_gaussian_basis_registers():
    """Bases whose functions overlap (sum |f_i| > 1) take displacement-sized steps too."""
    f, m, gt = _pair("smooth")
    res = register(f, m, metric="ncc", basis="gaussian", grid=10)
    before = float(np.linalg.norm(gt, axis=-1).mean())
    assert _epe(res, gt) < 0.4 * before
    assert res.qc.folds == 0 and res.certificate.locally_injective


def test_metric_kwargs_are_checked_and_used():
    f, m = _swirl_pair(size=32, angle_deg=10)
    with pytest.raises(ValueError, match="metric_kwargs"):
        register(f, m, metric="ncc", metric_kwargs={"bins": 8})
    # values too, up front (the loop calls the metric without its checks)
    for metric, kw, name in (("mi", {"bins": 1}, "bins"), ("mi", {"kernel": "box"}, "kernel"),
                             ("ncc", {"eps": -1.0}, "eps")):
        with pytest.raises(ValueError, match=name):
            register(f, m, metric=metric, metric_kwargs=kw, callback=lambda rec: pytest.fail("work started"))
    r = register(f, 1 - m, metric="mi", metric_kwargs={"bins": 16}, grid=7, levels=1, max_iter=10)
    assert r.settings["metric_kwargs"] == {"bins": 16}


def test_level_schedule_ties_the_grids_to_the_image_content():
    """A B-spline pyramid registers its grids at 16 pixels per knot span (the finest on the largest
    power-of-two reduction keeping it), then the finest grid on the full image."""
    from torchppm.registration.schedule import PIXELS_PER_SPAN, finest_grid_factor, level_schedule

    assert PIXELS_PER_SPAN == 16
    assert [finest_grid_factor(n, n, 19) for n in (256, 383, 512, 1024)] == [1, 1, 2, 4]
    assert finest_grid_factor(1024, 300, 19) == 4 == finest_grid_factor(300, 1024, 19)   # the longer side decides
    assert finest_grid_factor(1024, 1024, 19, "gaussian") == 1
    dom = ppm.Domain.from_shape(1024, 1024)
    specs = level_schedule(dom, "bspline", 19, 3)
    assert [(s.shape, s.basis.grid[0], s.factor, s.sigma) for s in specs] == [
        ((65, 65), 7, 16, 8.0), ((129, 129), 11, 8, 4.0), ((257, 257), 19, 4, 2.0), ((1024, 1024), 19, 1, 0.0)]
    assert specs[-1].basis is specs[-2].basis               # the same grid: the transfer is the identity
    # one level asked: one level; at 256^2 the schedule halves the full image as before
    assert [s.shape for s in level_schedule(dom, "bspline", 19, 1)] == [(1024, 1024)]
    assert [s.shape for s in level_schedule(ppm.Domain.from_shape(256, 256), "bspline", 19, 3)] == [
        (65, 65), (129, 129), (256, 256)]


@pytest.mark.parametrize("cols, levels, most", [
    (slice(None), [(65, 65), (129, 129), (257, 257), (512, 512)], 0.13),
    (slice(64, 192), [(65, 33), (129, 65), (257, 128), (512, 255)], 0.3)])
def test_bundled_swirl_at_512_registers_as_at_256(cols, levels, most):
    """The bundled swirl (0.0988 px at 256^2) and its 128-column crop (0.139 px at 256 x 128)
    resampled to 512 on the longer side: the same EPE in 256-pixel units (0.105 / 0.16). Before
    the grids were tied to the image content the square pair's three levels started at 129^2 and
    reached 0.28 in 4.2 s; with the shorter side setting the schedule the crop kept the old
    coarse levels and failed (1.61)."""
    from benchmarks.registration import resample_pair

    f, m, gt = _pair("swirl")
    f2, m2, gt2 = resample_pair(f.mean(0).numpy()[:, cols].copy(), m.mean(0).numpy()[:, cols].copy(),
                                gt[:, cols].copy(), 512)
    reg = Registration(torch.from_numpy(f2), torch.from_numpy(m2), metric="ncc", K=3.0)
    assert [s.shape for s in reg.levels] == levels
    res = reg.run()
    assert _epe(res, gt2) / 2 < most
    assert res.qc.folds == 0 and res.certificate.certified


def test_pyramid_box_path_matches_the_gaussian_pyramid():
    """From FAST_SIGMA on a level image is a box average and a small Gaussian (20x faster at
    2048^2): within 0.3 % (mean; 0.07-0.19 % measured) of the full-resolution Gaussian blur
    resampled to the level, the same mean, and the 256^2 default levels (sigma 1, 2) stay on the
    exact path."""
    from torchppm.registration.schedule import FAST_SIGMA, _gauss, level_schedule, pyramid_level

    f, _, _ = _pair("swirl")
    big = F.interpolate(f.mean(0)[None, None], size=(1024, 1000), mode="bicubic", align_corners=True)
    rng = float(big.max() - big.min())
    for fac in (8, 16, 32):
        shape = (round(1023 / fac) + 1, round(999 / fac) + 1)
        fast = pyramid_level(big, shape, fac / 2)
        exact = F.interpolate(_gauss(big, fac / 2), size=shape, mode="bilinear", align_corners=True)
        assert fast.shape == exact.shape == (1, 1) + shape
        assert float((fast - exact).abs().mean()) < 0.003 * rng
        assert abs(float(fast.mean() - exact.mean())) < 0.002 * rng
    assert all(s.sigma < FAST_SIGMA for s in level_schedule(ppm.Domain.from_shape(256, 256), "bspline", 19, 3))


@pytest.mark.parametrize("shape", [(1, 1, 256, 256), (1, 1, 129, 131), (1, 3, 256, 256), (2, 1, 64, 80),
                                   (1, 1, 512, 512)])
def test_pyramid_blur_is_kornias_gaussian(shape):
    """The pyramid's Gaussian (``schedule._gauss``, without importing kornia) gives the numbers of
    kornia's ``gaussian_blur2d`` with a replicated border: to the bit on single-channel 256^2 and
    512^2 float32 images (the bundled pairs' registrations are unchanged), within 2e-7 (float32)
    and 1e-15 (float64) of images in [0, 1] otherwise."""
    from kornia.filters import gaussian_blur2d

    from torchppm.registration.schedule import _gauss

    g = torch.Generator().manual_seed(shape[-1])
    for dtype in (torch.float32, torch.float64):
        img = torch.rand(shape, generator=g, dtype=dtype)
        for sigma in (0.5, 1.0, 2.0, 3.3):
            k = 2 * math.ceil(3 * sigma) + 1
            ref = gaussian_blur2d(img, (k, k), (sigma, sigma), border_type="replicate")
            out = _gauss(img, sigma)
            if dtype == torch.float32 and shape[:2] == (1, 1) and shape[-1] in (256, 512):
                assert torch.equal(out, ref), (shape, sigma)
            assert float((out - ref).abs().max()) < (2e-7 if dtype == torch.float32 else 1e-15), (shape, sigma)


def test_a_registration_does_not_import_kornia():
    """kornia (0.15-0.17 s to import after torch) is not needed by a registration: a fresh interpreter
    registers a small pair without importing it."""
    import subprocess
    import sys

    code = ("import sys, torch; from torchppm import register; "
            "img = torch.rand(1, 32, 32, generator=torch.Generator().manual_seed(0)); "
            "register(img, torch.roll(img, 1, -1), metric='ncc', grid=5, levels=2, max_iter=3); "
            "print('kornia' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().splitlines()[-1] == "False"


def test_coarse_levels_collocate_as_densely_per_knot_span_as_the_finest():
    """Coarser B-spline levels check the bound on as many points per knot span as the finest
    level (``level_collocation``): 16 / 32 / 64 points per side for grids 7 / 11 / 19."""
    from torchppm.registration.levels import build_level
    from torchppm.registration.schedule import level_collocation

    img = torch.rand(1, 256, 256, generator=torch.Generator().manual_seed(0))
    reg = Registration(img, img, grid=19, levels=3, collocation=64)
    sides = []
    for level in range(len(reg.levels)):
        pts = build_level(reg, level).projection.projector.points
        sides.append(int(round(math.sqrt(pts.shape[0]))))
    assert sides == [16, 32, 64]
    fine = reg.levels[-1].basis
    assert level_collocation(20, reg.levels[0].basis, fine) == 16          # never below MIN_COLLOCATION
    assert level_collocation(8, reg.levels[0].basis, fine) == 8            # nor above the given count
    with pytest.raises(TypeError, match="collocation"):
        level_collocation(6.5, fine, fine)


def test_default_collocation_is_per_knot_span_of_the_finest_grid():
    """Without ``collocation`` the finest level takes 4 points per knot span, 16 to 64 per side
    (the default grid 19 keeps 64); a given count is kept; a bad one is refused up front."""
    from torchppm.registration.levels import build_level

    img = torch.rand(1, 48, 48, generator=torch.Generator().manual_seed(0))
    for grid, want in ((7, 16), (11, 32), (19, 64)):
        reg = Registration(img, img, grid=grid, levels=1)
        pts = build_level(reg, 0).projection.projector.points
        assert reg.collocation == reg.settings["collocation"] == want == int(round(math.sqrt(pts.shape[0])))
    assert Registration(img, img, grid=7, levels=1, collocation=40).collocation == 40
    with pytest.raises(ValueError, match="collocation"):
        Registration(img, img, grid=7, levels=1, collocation=1)


def test_rigid_registration_at_K_1_moves_and_projects_without_failures(caplog):
    """At K = 1 (only rigid motions are within the bound) the projections are accepted to the
    solver's tolerance: a rotated pair is recovered (the rigid start finds the rotation; the
    convex restriction at K = 1 pins each Jacobian to its frame, so the B-spline levels cannot
    rotate further) and no projection fails (before: every one failed, "max distortion 1")."""
    g = torch.Generator().manual_seed(3)
    base = torch.rand(1, 1, 16, 16, generator=g, dtype=torch.float64)
    size = 64
    canvas = F.interpolate(base, size=(size, size), mode="bicubic", align_corners=True)
    c, a = (size - 1) / 2.0, math.radians(4.0)
    ys, xs = torch.meshgrid(torch.arange(size, dtype=torch.float64), torch.arange(size, dtype=torch.float64),
                            indexing="ij")
    fx = c + math.cos(a) * (xs - c) - math.sin(a) * (ys - c)       # f(x): fixed -> moving, a rotation
    fy = c + math.sin(a) * (xs - c) + math.cos(a) * (ys - c)
    gt = torch.stack([fx - xs, fy - ys], -1).numpy()
    # moving(f(x)) = fixed(x): moving is the fixed texture rotated by -a
    gx = c + math.cos(-a) * (xs - c) - math.sin(-a) * (ys - c)
    gy = c + math.sin(-a) * (xs - c) + math.cos(-a) * (ys - c)
    grid = torch.stack([2 * gx / (size - 1) - 1, 2 * gy / (size - 1) - 1], -1)[None]
    moving = F.grid_sample(canvas, grid, mode="bicubic", padding_mode="border", align_corners=True)[0]
    fixed = canvas[0]
    with caplog.at_level("WARNING", logger="torchppm"):
        res = register(fixed.float(), moving.float(), K=1.0, grid=7, levels=2, collocation=16, threads=1,
                       init="rigid")
    assert not [r for r in caplog.records if "projection failed" in r.getMessage()]
    inner = (slice(12, -12), slice(12, -12))
    epe = float(np.linalg.norm(res.displacement[0].numpy()[inner] - gt[inner], axis=-1).mean())
    before = float(np.linalg.norm(gt[inner], axis=-1).mean())
    assert epe < 0.2 * before, (epe, before)
    assert res.certificate.max_distortion_on_points <= 1.0 + 1e-5


def _sine_pair(S: int = 48):
    """A smooth texture and its warp by a known smooth displacement (pixels, up to 2.5 px)."""
    g = torch.Generator().manual_seed(0)
    mov = F.avg_pool2d(F.avg_pool2d(torch.rand(1, 1, S + 8, S + 8, generator=g), 5, 1), 5, 1)[..., :S, :S]
    mov = (mov - mov.min()) / (mov.max() - mov.min())
    yy, xx = torch.meshgrid(torch.arange(S, dtype=torch.float64), torch.arange(S, dtype=torch.float64), indexing="ij")
    d = torch.stack([2.5 * torch.sin(math.pi * yy / (S - 1)) * torch.sin(math.pi * xx / (S - 1)),
                     1.5 * torch.sin(2 * math.pi * xx / (S - 1)) * torch.sin(math.pi * yy / (S - 1))], -1)
    grid = torch.stack([(xx + d[..., 0]) / (S - 1) * 2 - 1, (yy + d[..., 1]) / (S - 1) * 2 - 1], -1)[None].float()
    return F.grid_sample(mov, grid, align_corners=True, padding_mode="border")[0], mov[0], d


def test_tps_registration_steps_the_displacements_at_the_centres(monkeypatch):
    """TPS levels optimise the displacements at the centres (``nodal_matrix``): a known smooth
    warp (mean 1.17 px) is recovered to < 0.15 px; on the TPS coefficients themselves (steps of
    ``lr`` over the overlap gain) the same run stops at max_iter far from it."""
    import torchppm.registration.levels as L

    fixed, moving, d = _sine_pair()
    res = register(fixed, moving, basis="tps", grid=5, levels=1, K=3.0, metric="ssd", threads=1)
    epe = float((res.displacement[0].double() - d).norm(dim=-1).mean())
    assert epe < 0.15 and res.certificate.certified and res.qc.folds == 0
    monkeypatch.setattr(L, "nodal_matrix", lambda basis: None)
    plain = register(fixed, moving, basis="tps", grid=5, levels=1, K=3.0, metric="ssd", threads=1)
    assert float((plain.displacement[0].double() - d).norm(dim=-1).mean()) > 2 * epe + 0.1


def test_nodal_matrix_is_the_kernel_at_the_centres():
    from torchppm.bases import make_basis
    from torchppm.mapping import evaluate
    from torchppm.registration.levels import nodal_matrix

    basis = make_basis("tps", ppm.Domain.from_shape(40, 40), 5)
    phi = nodal_matrix(basis)
    c = torch.randn(basis.n, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    eye = torch.tensor([[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]], dtype=torch.float64)
    pts = basis.centers.to(torch.float64)
    f, _ = evaluate(basis, c[None], eye, pts, jacobian=False)
    torch.testing.assert_close(phi @ c, f[0] - pts)   # the displacement of the map at the centres
    assert nodal_matrix(make_basis("gaussian", ppm.Domain.from_shape(40, 40), 5)) is None


def test_step_projections_are_intermediate_and_every_level_ends_exact(monkeypatch):
    """The projections between a level's steps may stop within ``K (1 + STEP_SLACK)`` (capped
    ADMM); the projection that ends a level is exact (within K on the collocation points), and the
    result is certified."""
    from torchppm.registration.constraint import LevelProjection
    from torchppm.registration.levels import STEP_SLACK

    calls = []
    project = LevelProjection.project

    def spy(self, b, theta, slack=0.0):
        t, rep = project(self, b, theta, slack)
        calls.append((slack, rep))
        return t, rep

    monkeypatch.setattr(LevelProjection, "project", spy)
    fixed, moving, _ = _sine_pair()
    res = register(fixed, moving, grid=11, levels=2, K=1.1, metric="ssd", threads=1, optimizer="adam")
    inexact = [r for s, r in calls if r.inexact]
    assert inexact and all(s == STEP_SLACK and r.max_distortion_after <= 1.1 * (1 + STEP_SLACK)
                           for s, r in calls if r.inexact)
    assert any(r.max_distortion_after > 1.1 for r in inexact)
    ends = [r for s, r in calls if s == 0.0]
    assert len(ends) == 2 and all(not r.inexact and r.max_distortion_after <= 1.1 for r in ends)
    assert res.certificate.certified and res.qc.folds == 0
