"""Speed levers of registration: the thread policy, the sub-sampled similarity and the
bound that skips the distortion check of a step."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy import ndimage

from torchppm import _threads
from torchppm.cli import build_parser
from torchppm.domain import Domain
from torchppm.mapping import PlanarMap
from torchppm.metrics import get_metric
from torchppm.register import Registration, register
from torchppm.registration import LevelObjective, LevelProjection, level_schedule
from torchppm.registration.sampling import SubLattice, crop


# --------------------------------------------------------------------------- thread policy
def test_thread_policy_by_size_load_and_explicit_choice():
    assert _threads.choose_threads(256 * 256, cores=16, load=0.0) == 1
    assert _threads.choose_threads(1024 * 1024, cores=16, load=0.0) == 2
    assert _threads.choose_threads(1024 * 1024, cores=1, load=0.0) == 1
    assert _threads.choose_threads(1024 * 1024, cores=4, load=3.2) == 1  # busy machine
    assert _threads.choose_threads(16, threads=3, cores=2) == 3  # explicit wins
    before = torch.get_num_threads()
    try:
        _threads.set_threads(2)
        assert _threads.choose_threads(16, cores=8, load=0.0) == 2
        assert _threads.choose_threads(16, threads=1) == 1
    finally:
        _threads.set_threads(None)
        torch.set_num_threads(before)   # set_threads applied 2 to torch: later tests expect conftest's 1
    # mutual information: more work per pixel, so 2 threads from a smaller image on
    assert _threads.choose_threads(256 * 256, cores=2, load=0.0, per_pixel=_threads.MI_WORK) == 2
    assert _threads.choose_threads(128 * 128, cores=2, load=0.0, per_pixel=_threads.MI_WORK) == 1
    assert _threads.choose_threads(256 * 256, cores=2, load=1.2, per_pixel=_threads.MI_WORK) == 1  # busy
    # Gauss-Newton steps (every pixel, the Gauss-Newton matrix): the same rule as MI for NCC / SSD
    assert _threads.metric_work("ncc", "gauss-newton") == _threads.GAUSS_NEWTON_WORK > 1.0
    assert _threads.metric_work("ncc", "adam") == 1.0 and _threads.metric_work("mi", "adam") == _threads.MI_WORK
    work = _threads.metric_work("ncc", "gauss-newton")
    assert _threads.choose_threads(256 * 256, cores=2, load=0.0, per_pixel=work) == 2
    assert _threads.choose_threads(256 * 256, cores=2, load=0.0, per_pixel=1.0) == 1
    with pytest.raises(ValueError, match="per_pixel"):
        _threads.choose_threads(16, per_pixel=-1.0)
    with pytest.raises(ValueError, match="threads"):
        _threads.choose_threads(16, threads=0)
    with pytest.raises(TypeError, match="threads"):
        _threads.choose_threads(16, threads=1.5)


def test_own_load_follows_this_process_cpu_use(monkeypatch):
    """The policy takes this process's share off the load average: a process that kept one core
    busy for minutes adds ~1 to it."""
    import time as _time

    t0 = _time.perf_counter()
    monkeypatch.setattr(_threads, "_T0", (t0 - 600.0, _time.process_time() - 600.0))  # busy 10 min
    assert 0.95 <= _threads.own_load() <= 1.05
    monkeypatch.setattr(_threads, "_T0", (t0 - 600.0, _time.process_time()))          # idle 10 min
    assert _threads.own_load() < 0.01
    monkeypatch.setattr(_threads, "_T0", (t0 - 30.0, _time.process_time() - 30.0))    # busy 30 s
    assert 0.35 <= _threads.own_load() <= 0.45                                         # 1 - exp(-1/2)


def test_other_load_counts_the_other_processes_of_recent_seconds(monkeypatch):
    """Busy time of all cores less this process's own, over the samples of the last seconds; a
    stale window starts anew (None: the load average decides); choose_threads reads it first."""
    from collections import deque

    samples = iter([(12.0, 40.0, 3.0), (40.0, 80.0, 5.0), (40.5, 80.5, 5.5), (49.0, 88.0, 6.0), (52.0, 90.0, 6.2)])
    monkeypatch.setattr(_threads, "_cpu_sample", lambda: next(samples))
    monkeypatch.setattr(_threads, "_SAMPLES", deque([(10.0, 30.0, 2.0)], maxlen=64))
    # (busy - own) / wall: 4.5 cores, at most the usable ones
    assert _threads.other_load() == pytest.approx(min(_threads.usable_cores(), (40.0 - 30.0 - (3.0 - 2.0)) / 2.0))
    assert _threads.other_load() is None                 # 28 s without a sample: a new window
    assert _threads.other_load() == pytest.approx(0.0)   # 0.5 s busy, all of it this process's
    assert _threads.other_load() == pytest.approx((88.0 - 80.0 - 1.0) / 9.0)
    # at t = 52 the sample of t = 40 is more than 10 s older than the next one: the window starts at 40.5
    assert _threads.other_load() == pytest.approx((90.0 - 80.5 - 0.7) / 11.5)
    monkeypatch.setattr(_threads.os, "getloadavg", lambda: (0.0, 0.0, 0.0))
    monkeypatch.setattr(_threads, "own_load", lambda: 0.0)
    monkeypatch.setattr(_threads, "other_load", lambda: 1.5)
    assert _threads.choose_threads(1024 * 1024, cores=2) == 1   # the others keep a core busy
    monkeypatch.setattr(_threads, "other_load", lambda: 0.2)
    assert _threads.choose_threads(1024 * 1024, cores=2) == 2
    monkeypatch.setattr(_threads, "other_load", lambda: None)   # no /proc/stat: the load average
    monkeypatch.setattr(_threads.os, "getloadavg", lambda: (3.0, 0.0, 0.0))
    assert _threads.choose_threads(1024 * 1024, cores=2) == 1


@pytest.mark.skipif(_threads._cpu_sample() is None, reason="no /proc/stat on this system")
def test_other_load_sees_a_busy_process_and_not_this_one(monkeypatch):
    import subprocess
    import sys
    import time as _time
    from collections import deque

    monkeypatch.setattr(_threads, "_SAMPLES", deque([_threads._cpu_sample()], maxlen=64))
    t0 = _time.perf_counter()
    while _time.perf_counter() - t0 < 0.6:   # this process busy: not counted
        pass
    own = _threads.other_load()
    spin = subprocess.Popen([sys.executable, "-c", "import time\nt = time.time()\nwhile time.time() - t < 5: pass"])
    try:
        _time.sleep(0.3)
        monkeypatch.setattr(_threads, "_SAMPLES", deque([_threads._cpu_sample()], maxlen=64))
        _time.sleep(0.8)
        other = _threads.other_load()
    finally:
        spin.kill()
        spin.wait()
    assert other >= 0.5 and other - own >= 0.3


def test_torch_threads_restores_the_setting_and_registration_uses_the_policy():
    before = torch.get_num_threads()
    seen = []
    img = torch.rand(1, 24, 24, generator=torch.Generator().manual_seed(0))
    register(img, img, metric="ssd", grid=5, levels=1, max_iter=2, threads=2,
             callback=lambda rec: seen.append(torch.get_num_threads()))
    assert seen and set(seen) == {2}
    assert torch.get_num_threads() == before


def test_registration_steps_take_the_thread_count_of_their_level(monkeypatch):
    """Idle machine: the coarse levels' steps on one thread, the finest level of a 256^2 NCC
    Gauss-Newton registration (257^2 pixels x GAUSS_NEWTON_WORK) on min(cores, 2); the result
    on the whole image's count."""
    monkeypatch.setattr(_threads.os, "getloadavg", lambda: (0.0, 0.0, 0.0))
    monkeypatch.setattr(_threads, "own_load", lambda: 0.0)
    monkeypatch.setattr(_threads, "other_load", lambda: 0.0)
    img = torch.rand(1, 256, 256, generator=torch.Generator().manual_seed(0))
    seen = {}
    reg = Registration(img, torch.roll(img, 1, -1), metric="ncc", max_iter=2,
                       callback=lambda rec: seen.setdefault(rec["level"], torch.get_num_threads()))
    two = min(_threads.usable_cores(), 2)
    assert reg.threads == two and reg.optimizer == "gauss-newton"
    reg.run()
    assert seen == {0: 1, 1: 1, 2: two}
    fixed = Registration(img, img, metric="ncc", max_iter=2, threads=2,
                         callback=lambda rec: seen.update(explicit=torch.get_num_threads()))
    fixed.step()
    assert seen["explicit"] == 2   # an explicit count holds on every level (the coarsest too)


def test_registration_set_up_runs_on_the_policy_threads(monkeypatch):
    """The checks, pyramids and affine stage of ``Registration.__init__`` run on the policy's count
    (here 1 for a small pair, whatever torch's own), an explicit ``threads`` on that; torch's own
    count is restored after."""
    import sys

    reg_mod = sys.modules["torchppm.register"]   # (the package's ``register`` attribute is the function)
    seen = []
    real = reg_mod.initial_theta
    def spy(*a, **k):
        seen.append(torch.get_num_threads())
        return real(*a, **k)

    monkeypatch.setattr(reg_mod, "initial_theta", spy)
    img = torch.rand(1, 32, 32, generator=torch.Generator().manual_seed(0))
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        Registration(img, torch.roll(img, 1, -1), metric="ncc", grid=5, levels=1, init="rigid")
        Registration(img, img, metric="ncc", grid=5, levels=1, threads=2)
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)
    assert seen == [1, 2]
    with pytest.raises(TypeError, match="threads"):
        Registration(img, img, threads="2")


def _blas_threads():
    from threadpoolctl import threadpool_info
    return {i["filepath"]: i["num_threads"] for i in threadpool_info()   # numpy's and scipy's own
            if i["user_api"] == "blas" and ("numpy" in i["filepath"] or "scipy" in i["filepath"])}


def test_single_blas_pins_the_host_blas_in_nested_blocks_and_restores_it():
    """numpy's and scipy's OpenBLAS run on one thread inside the blocks (a projection, a
    registration step) and on their previous counts after the outermost one."""
    pytest.importorskip("threadpoolctl")
    from threadpoolctl import threadpool_limits

    import numpy.linalg  # noqa: F401  (numpy's and scipy's BLAS loaded)
    import scipy.linalg  # noqa: F401

    with threadpool_limits(2, user_api="blas"):   # the 2-core default, set explicitly
        before = _blas_threads()
        assert before and 2 in before.values()
        with _threads.single_blas():
            assert set(_blas_threads().values()) == {1}
            with _threads.torch_threads(1):
                assert set(_blas_threads().values()) == {1}
            assert set(_blas_threads().values()) == {1}   # the inner block did not restore early
        assert _blas_threads() == before
        seen = []
        img = torch.rand(1, 24, 24, generator=torch.Generator().manual_seed(0))
        register(img, torch.roll(img, 1, -1), metric="ssd", grid=5, levels=1, max_iter=2,
                 callback=lambda rec: seen.append(set(_blas_threads().values())))
        assert seen and all(s == {1} for s in seen)
        assert _blas_threads() == before


def _threads_in_child(n, queue):
    with _threads.torch_threads(n):  # would hang in OpenMP with n > 1 threads after the parent's team
        x = torch.randn(400, 400, generator=torch.Generator().manual_seed(0))
        queue.put((_threads.in_forked_child(), torch.get_num_threads(), float((x @ x).sum())))


@pytest.mark.skipif("fork" not in __import__("multiprocessing").get_all_start_methods(), reason="no fork here")
def test_forked_child_runs_on_one_thread():
    import multiprocessing

    x = torch.randn(400, 400, generator=torch.Generator().manual_seed(0))
    with _threads.torch_threads(2):
        ref = float((x @ x).sum())  # this process's OpenMP team of 2 exists now
    assert not _threads.in_forked_child() and _threads.fork_safe(2) == 2
    ctx = multiprocessing.get_context("fork")
    q = ctx.Queue()
    p = ctx.Process(target=_threads_in_child, args=(2, q))
    p.start()
    try:
        forked, n, val = q.get(timeout=60)
    finally:
        if p.is_alive():
            p.kill()
        p.join()
    assert forked and n == 1 and val == pytest.approx(ref, rel=1e-5)


@pytest.mark.parametrize("argv", [["--threads", "2", "qc", "f.npy"], ["qc", "f.npy", "--threads", "2"]])
def test_cli_threads_before_or_after_the_subcommand(argv):
    assert build_parser().parse_args(argv).threads == 2
    assert build_parser().parse_args(["qc", "f.npy"]).threads is None


# --------------------------------------------------------------------------- sub-sampling
def _pair(n=96, shift=(1.5, -1.0)):
    rng = np.random.default_rng(3)
    canvas = ndimage.gaussian_filter(rng.random((n + 32, n + 32)), 3.0)
    canvas = (canvas - canvas.min()) / (canvas.max() - canvas.min())
    moved = ndimage.shift(canvas, (shift[1], shift[0]), order=3, mode="mirror")
    return canvas[16:-16, 16:-16].copy(), moved[16:-16, 16:-16].copy()


def test_sub_lattice_draws_uniform_rows_and_columns():
    s = SubLattice((96, 64), 1536, seed=1)
    assert s.enabled and s.size == (48, 32)
    counts = torch.zeros(96)
    for _ in range(400):
        rows, cols = s.draw()
        assert len(set(rows.tolist())) == 48 and int(cols.max()) < 64
        counts[rows] += 1
    # every row is drawn with probability 1/2: 200 of 400 draws, binomial sd 10
    assert float((counts - 200).abs().max()) < 45
    img = torch.arange(96 * 64.0).reshape(1, 1, 96, 64)
    assert crop(img, (rows, cols)).shape == (1, 1, 48, 32)
    assert not SubLattice((40, 40), 1536).enabled and SubLattice((40, 40), None).draw() is None


@pytest.mark.parametrize("metric", ["ssd", "ncc"])
def test_subsampled_loss_estimates_the_full_loss(metric):
    fixed, moving = _pair()
    fx = torch.tensor(fixed, dtype=torch.float32)[None, None]
    mv = torch.tensor(moving, dtype=torch.float32)[None, None]
    spec = level_schedule(Domain.from_shape(96, 96), "bspline", 7, 1)[0]
    obj = LevelObjective(spec, fx, mv, None, get_metric(metric), False, alpha=1e-4)
    pm = PlanarMap(spec.basis)
    c, a = pm.coeffs.detach(), pm.affine.detach()
    full = float(obj(c, a, slice(None))[0])
    s = SubLattice((96, 96), 1024, seed=0)
    est = np.array([float(obj(c, a, slice(None), s.draw())[0]) for _ in range(200)])
    # unbiased for the mean (SSD); consistent, bias well below the spread, for NCC
    assert abs(est.mean() - full) < 3 * est.std() / np.sqrt(len(est)) + (0 if metric == "ssd" else 0.02 * full)
    assert est.std() > 0  # really random


def test_subsampled_registration_matches_full_on_a_shift():
    fixed, moving = _pair(128)
    res = {}
    for s in (None, 2048):
        r = register(fixed, moving, metric="ssd", grid=7, levels=2, max_iter=100, samples=s)
        d = r.displacement[0, 24:-24, 24:-24].reshape(-1, 2).median(0).values
        res[s] = np.asarray(d)
        assert r.certificate.globally_injective
    np.testing.assert_allclose(res[None], (1.5, -1.0), atol=0.1)
    # the decaying step of the stochastic phase settles on the same shift
    np.testing.assert_allclose(res[2048], res[None], atol=0.03)
    np.testing.assert_allclose(res[2048], (1.5, -1.0), atol=0.03)


# --------------------------------------------------------------------------- check skipped by a bound
def test_distortion_bound_is_an_upper_bound_and_skips_only_feasible_steps():
    from torchppm import BSplineBasis

    b = BSplineBasis(Domain.from_shape(32, 32), (6, 6))
    th = PlanarMap(b).theta().detach()
    proj = LevelProjection(b, th, K=1.5, collocation=16)
    _, rep = proj.project(0, th[0])
    assert rep.status == "skipped" and proj.distortion_bound(0, th[0]) == pytest.approx(1.0)
    g = torch.Generator().manual_seed(0)
    for scale in (1e-3, 3e-3, 1e-2):
        step = th[0].clone()
        step[:b.n] += scale * torch.randn(b.n, 2, generator=g, dtype=torch.float64)
        bound = proj.distortion_bound(0, step)
        true = float(proj.projector.distortion(step).max())
        assert bound is None or bound >= true - 1e-12
    big = th[0].clone()
    big[:b.n] += 0.2 * torch.randn(b.n, 2, generator=g, dtype=torch.float64)
    before = proj.bound_skips
    t, rep = proj.project(0, big)  # far beyond the bound: checked (and projected)
    assert proj.bound_skips == before and float(proj.projector.distortion(t if t is not None else big).max()) <= 1.5


def test_stochastic_steps_halve_on_observations_without_progress_and_end_small():
    from torchppm import BSplineBasis
    from torchppm.registration import LevelOptimizer

    pm = PlanarMap(BSplineBasis(Domain.from_shape(16, 16), (4, 4)))
    opt = LevelOptimizer(pm, lr=0.01, gain=1.0, tol=1e-3, patience=2, max_iter=100, stochastic=True)
    lr = lambda: opt._opts[0].param_groups[0]["lr"]  # noqa: E731
    assert not opt.finished(0, 1.0, 0) and lr() == 0.01  # first observation: the reference
    assert not opt.finished(0, 0.5, 5) and lr() == 0.01  # progress: the step is kept
    assert not opt.finished(0, 0.4999, 10) and lr() == 0.005  # < tol: halved
    ends = [opt.finished(0, 0.6, 15 + 5 * k) for k in range(5)]  # no progress: below 1/32 of lr ends it
    assert ends == [False, False, False, False, True] and opt.reasons[0] == "converged"


def test_full_steps_halve_when_the_best_loss_creeps_down_below_the_plateau_threshold():
    """Adam on every pixel: losses that creep down by 2e-4 (relative) per step -- projected
    steps on a binding bound -- are a plateau (``PLATEAU_THRESHOLD`` 1e-3): the step halves after
    four of them; drops of 2e-3 keep it."""
    from torchppm import BSplineBasis
    from torchppm.registration import LevelOptimizer
    from torchppm.registration.optimizer import PLATEAU_THRESHOLD

    assert PLATEAU_THRESHOLD == pytest.approx(1e-3)
    pm = PlanarMap(BSplineBasis(Domain.from_shape(16, 16), (4, 4)))
    for rate, halved in ((2e-4, True), (2e-3, False)):
        opt = LevelOptimizer(pm, lr=0.01, gain=1.0, tol=1e-4, patience=50, max_iter=100)
        lrs = []
        for it in range(6):
            assert not opt.finished(0, (1.0 - rate) ** it, it)
            lrs.append(opt._opts[0].param_groups[0]["lr"])
        assert lrs[:4] == [0.01] * 4 and (lrs[-1] == 0.005) == halved


def test_overlap_weight_in_closed_form_equals_grid_sample_of_ones():
    """The overlap weight of a pair without a moving mask is grid_sample of an all-ones image
    (zero padding), computed without sampling."""
    import torch.nn.functional as F

    from torchppm.registration.objective import _inside_weight

    g = torch.Generator().manual_seed(3)
    for H, W in ((8, 11), (65, 65), (256, 200)):
        grid = torch.rand(2, 30, 40, 2, generator=g) * 2.6 - 1.3
        ref = F.grid_sample(torch.ones(2, 1, H, W), grid, mode="bilinear", padding_mode="zeros", align_corners=True)
        # grid_sample rounds the pixel coordinate ((g + 1) / 2) (n - 1) to float32 (an ulp of n - 1
        # at the far border); the closed form's distance (|g| - 1) (n - 1) / 2 is exact to an ulp of d
        tol = 2.0 * torch.finfo(torch.float32).eps * max(H, W)
        torch.testing.assert_close(_inside_weight(grid, (H, W)), ref[:, 0], rtol=0, atol=tol)
    assert _inside_weight(torch.rand(1, 4, 4, 2, generator=g) * 2 - 1, (8, 8)) is None   # all inside


@pytest.mark.parametrize("metric", ["ncc", "ssd"])
def test_float32_metric_matches_float64_in_value_and_gradient(metric):
    """Registration evaluates NCC / SSD / MI in float32 (``levels.FLOAT32_METRICS``): on a level
    with a non-trivial map the loss and its gradient in the coefficients agree with float64's."""
    from torchppm import BSplineBasis
    from torchppm.registration.levels import FLOAT32_METRICS
    from torchppm.registration.schedule import LevelSpec

    g = torch.Generator().manual_seed(3)
    n = 64
    fixed = torch.nn.functional.avg_pool2d(torch.rand(1, 1, n, n, generator=g), 5, 1, 2)
    moving = torch.roll(fixed, (2, 1), (-2, -1))
    spec = LevelSpec((n, n), BSplineBasis(Domain.from_shape(n, n), (8, 8)), 0.0)
    coeffs = 0.01 * torch.randn(1, spec.basis.n, 2, generator=g, dtype=torch.float64)
    eye = torch.tensor([[[1.0, 0, 0], [0, 1.0, 0]]], dtype=torch.float64)
    out = {}
    for f32 in (True, False):
        obj = LevelObjective(spec, fixed, moving, None, get_metric(metric), f32, alpha=1e-4)
        leaf = coeffs.clone().requires_grad_(True)
        v = obj(leaf, eye, slice(0, 1)).sum()
        v.backward()
        out[f32] = (float(v.detach()), leaf.grad)
    assert metric in FLOAT32_METRICS and "lncc" not in FLOAT32_METRICS
    assert out[True][0] == pytest.approx(out[False][0], rel=1e-5) and out[True][0] != out[False][0]
    assert torch.allclose(out[True][1], out[False][1], rtol=1e-4, atol=1e-6 * float(out[False][1].abs().max()))


def test_bending_energy_and_gradient_match_the_dense_quadratic_form():
    """``LevelObjective.bending`` (a sparse product, the gradient from the forward's ``Q theta``)
    equals ``theta^T Q theta`` with the dense form, in value and (autograd) gradient, for a
    batch; a second derivative raises instead of being wrong."""
    from torchppm import BSplineBasis
    from torchppm.registration.schedule import LevelSpec

    g = torch.Generator().manual_seed(5)
    img = torch.rand(1, 1, 32, 32, generator=g)
    spec = LevelSpec((32, 32), BSplineBasis(Domain.from_shape(64, 64), (9, 9)), 0.0)
    obj = LevelObjective(spec, img, img, None, get_metric("ncc"), True, alpha=1e-4)
    assert obj._Q_sparse.layout == torch.sparse_csr
    c = (0.05 * torch.randn(3, spec.basis.n, 2, generator=g, dtype=torch.float64)).requires_grad_(True)
    a = (torch.eye(2, 3, dtype=torch.float64) + 0.1 * torch.randn(3, 2, 3, generator=g, dtype=torch.float64)
         ).requires_grad_(True)
    th = torch.cat([c, a.transpose(1, 2)], 1)
    ref = torch.einsum("bki,kl,bli->b", th, obj.Q, th)
    e = obj.bending(c, a)
    torch.testing.assert_close(e, ref, rtol=1e-12, atol=0)
    up = torch.randn(3, generator=g, dtype=torch.float64)
    for x, y in zip(torch.autograd.grad((e * up).sum(), (c, a), retain_graph=True),
                    torch.autograd.grad((ref * up).sum(), (c, a))):
        torch.testing.assert_close(x, y, rtol=1e-12, atol=1e-14)
    (gc,) = torch.autograd.grad(obj.bending(c, a).sum(), c, create_graph=True)
    with pytest.raises(RuntimeError):
        torch.autograd.grad(gc.sum(), c)


def test_cli_threads_hold_for_the_command_only(tmp_path):
    """`main([... --threads 2 ...])` in a process leaves its explicit choice and torch's count as they were."""
    from torchppm import _threads
    from torchppm.cli import main

    np.save(tmp_path / "f.npy", np.zeros((8, 8, 2)))
    before = torch.get_num_threads()
    assert _threads.get_threads() is None
    assert main(["qc", str(tmp_path / "f.npy"), "--threads", "2"]) == 0
    assert _threads.get_threads() is None and torch.get_num_threads() == before
