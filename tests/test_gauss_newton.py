"""Gauss-Newton steps of registration: the matrix against autograd Jacobians, the band products
against a dense reference, the optimiser on known deformations and at an active bound."""
import numpy as np
import pytest
import torch
import torch.nn.functional as F

from torchppm import BSplineBasis, Domain, PlanarMap
from torchppm.mapping import evaluate
from torchppm.metrics import get_metric
from torchppm.register import Registration, register
from torchppm.registration.constraint import LevelProjection
from torchppm.registration.gauss_newton import gauss_newton_matrix, separable_gram
from torchppm.registration.newton_optimizer import GaussNewtonOptimizer, choose_optimizer
from torchppm.registration.objective import LevelObjective
from torchppm.registration.schedule import LevelSpec
from torchppm.warp import field_tables


def blob_image(n=32, seed=0):
    g = torch.Generator().manual_seed(seed)
    yy, xx = torch.meshgrid(torch.arange(float(n)), torch.arange(float(n)), indexing="ij")
    img = torch.zeros(n, n)
    for _ in range(6):
        cx, cy, s = (torch.rand(3, generator=g) * torch.tensor([n, n, n / 6.0])).tolist()
        img += torch.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * (2.0 + s) ** 2))
    return img


def level(metric, n=24, grid=6, alpha=1e-4, mask=None, seed=0):
    spec = LevelSpec((n, n), BSplineBasis(Domain.from_shape(n, n), (grid, grid)), 0.0)
    fixed = blob_image(n, seed)[None, None]
    moving = torch.roll(fixed, (1, 2), (-2, -1))
    return LevelObjective(spec, fixed, moving, mask, get_metric(metric), False, alpha=alpha, overlap=True)


def random_coeffs(n, scale=0.01, seed=1):
    return scale * torch.randn(n, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(seed))


EYE = torch.tensor([[[1.0, 0, 0], [0, 1.0, 0]]], dtype=torch.float64)


def warped_of(obj):
    """``c (n, 2) -> a (h w,)``: the level's warped moving image (float64 field and sampling)."""
    def f(c):
        grid = obj._field(c[None], EYE, None)
        return F.grid_sample(obj.moving.double(), grid, mode=obj.interp, padding_mode="border",
                             align_corners=True).reshape(-1)
    return f


def pixel_weights(obj, c):
    grid = obj._field(c[None], EYE, None).to(torch.float32)
    w = obj.weights(grid, slice(0, 1), None)
    a = torch.ones(obj.spec.shape, dtype=torch.float64) if w is None else w[0, 0].double()
    return (a / a.sum()).reshape(-1)


def test_separable_gram_matches_the_dense_sum_on_bspline_tables():
    basis = BSplineBasis(Domain.from_shape(20, 27), (6, 8))
    tab = field_tables(basis, (20, 27), dtype=torch.float64)
    G = torch.rand(3, 20, 27, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    ref = torch.einsum("cyx,yi,yk,xj,xl->cijkl", G, tab["by"], tab["by"], tab["bxt"].T, tab["bxt"].T)
    out = separable_gram(tab["by"], tab["bxt"].T, G)
    assert out.shape == ref.shape
    assert torch.allclose(out, ref, rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("masked", [False, True])
def test_ssd_matrix_is_twice_the_weighted_jacobian_gram(masked):
    mask = None
    if masked:
        mask = torch.ones(1, 1, 24, 24)
        mask[..., :6, :] = 0.0
    obj = level("ssd", mask=mask, alpha=0.0)
    c = random_coeffs(obj.basis.n)
    J = torch.autograd.functional.jacobian(warped_of(obj), c).reshape(-1, 2 * obj.basis.n)
    p = pixel_weights(obj, c)
    ref = 2.0 * J.T @ (p[:, None] * J)
    H = gauss_newton_matrix(obj, "ssd", c, EYE, slice(0, 1))
    assert torch.allclose(H, ref, rtol=1e-4, atol=1e-6 * float(ref.abs().max()))


def test_ncc_matrix_is_the_gram_of_the_normalised_residual():
    obj = level("ncc", alpha=0.0)
    c = random_coeffs(obj.basis.n, seed=3)
    p = pixel_weights(obj, c)

    def normalised(cc):   # a~ = sqrt(p) (a - mean a) / sd(a): 1 - NCC = |a~ - b~|^2 / 2
        a = warped_of(obj)(cc)
        da = a - (p * a).sum()
        return p.sqrt() * da / (p * da * da).sum().sqrt()

    J = torch.autograd.functional.jacobian(normalised, c).reshape(-1, 2 * obj.basis.n)
    ref = J.T @ J
    H = gauss_newton_matrix(obj, "ncc", c, EYE, slice(0, 1))
    assert torch.allclose(H, ref, rtol=1e-4, atol=1e-6 * float(ref.abs().max()))
    # dropping the two projections (mean, normalisation) of the residual's Jacobian fails it
    a = warped_of(obj)(c)
    da = a - (p * a).sum()
    Ja = torch.autograd.functional.jacobian(warped_of(obj), c).reshape(-1, 2 * obj.basis.n)
    naive = Ja.T @ (p[:, None] * Ja) / (p * da * da).sum()
    assert not torch.allclose(naive, ref, rtol=1e-2, atol=1e-3 * float(ref.abs().max()))


def test_bending_adds_two_alpha_q():
    c = random_coeffs(36)
    H0 = gauss_newton_matrix(level("ncc", alpha=0.0), "ncc", c, EYE, slice(0, 1))
    obj = level("ncc", alpha=1e-2)
    H1 = gauss_newton_matrix(obj, "ncc", c, EYE, slice(0, 1))
    Q = obj.Q[:36, :36]
    expected = torch.kron(2e-2 * Q, torch.eye(2, dtype=torch.float64))
    assert torch.allclose(H1 - H0, expected, atol=1e-12 * float(H1.abs().max()))
    # the bending energy is quadratic: its gradient is the matrix times theta (eq. 31)
    th = torch.cat([c, EYE[0].T], 0).requires_grad_(True)
    e = torch.einsum("ki,kl,li->", th, obj.Q, th)
    e.backward()
    assert torch.allclose(th.grad[:36].reshape(-1), (torch.kron(2 * obj.Q, torch.eye(2, dtype=torch.float64))
                                                    @ th.detach().reshape(-1))[:72])


def test_optimizer_recovers_a_shift_and_never_raises_the_loss():
    obj = level("ncc", n=32, grid=6)
    pm = PlanarMap(obj.basis)
    opt = GaussNewtonOptimizer(pm, obj, "ncc", None, lr=0.01, gain=1.0)
    loss = lambda b, c, a: obj(c, a, slice(b, b + 1))  # noqa: E731
    values = []
    for it in range(30):
        values.append(opt.step(0, loss))
        if opt.finished(0, values[-1], it):
            break
    assert all(b <= a for a, b in zip(values, values[1:]))
    assert opt.reasons[0] == "converged" and len(values) < 15
    # the moving image is the fixed one rolled by (1, 2) pixels: f(x) = x + (2, 1) px inside
    th = opt.theta(0)
    dom = obj.basis.domain
    xs = torch.linspace(10.0, 20.0, 5, dtype=torch.float64)
    px = torch.stack(torch.meshgrid(xs, xs, indexing="xy"), -1).reshape(-1, 2)
    pts = dom.pixel_to_model(px)
    v, _ = evaluate(obj.basis, th[None, :-3], th[None, -3:].transpose(1, 2), pts, jacobian=False)
    disp_px = dom.model_to_pixel(v[0]) - px
    assert torch.allclose(disp_px.mean(0), torch.tensor([2.0, 1.0], dtype=torch.float64), atol=0.1)


def test_optimizer_hands_over_to_adam_when_the_bound_binds():
    from torchppm.registration.levels import STEP_SLACK

    n = 32
    fixed = blob_image(n, 2)
    # the moving image zoomed out by 1.6: the map must stretch by 1.6 > K
    grid = F.affine_grid(torch.tensor([[[1 / 1.6, 0, 0], [0, 1 / 1.6, 0]]]), (1, 1, n, n), align_corners=True)
    moving = F.grid_sample(fixed[None, None], grid, align_corners=True, padding_mode="border")[0, 0]
    reg = Registration(fixed, moving, metric="ncc", grid=6, levels=1, K=1.2, max_iter=20, collocation=16,
                       optimizer="gauss-newton")
    opt = reg.level_optimizer
    assert isinstance(opt, GaussNewtonOptimizer)
    res = reg.run()
    assert not opt.gauss_newton[0] and opt.bound_hits >= 3
    assert res.certificate.locally_injective
    assert any(any(h["projected"]) for h in reg.history)   # Adam's steps were projected
    worst = [d for h in reg.history for d in h["max_distortion"] if d is not None]
    # on the bound on all of Z: the steps' projections within K (1 + STEP_SLACK), the last exactly
    assert max(worst) <= 1.2 * (1 + STEP_SLACK) + 1e-9 and max(worst) > 1.15
    assert reg.history[-1]["max_distortion"][0] <= 1.2 + 1e-9


def test_gauss_newton_matrix_is_built_once_per_map(monkeypatch):
    """A step the bound stopped and the probe after it (and a step none of whose candidates lowered
    the loss and the next) reuse the matrix at their map: every matrix is of a new map, and the
    iterates are those of a matrix rebuilt each time."""
    from torchppm.registration import newton_optimizer as NO

    n = 32
    fixed = blob_image(n, 2)
    grid = F.affine_grid(torch.tensor([[[1 / 1.6, 0, 0], [0, 1 / 1.6, 0]]]), (1, 1, n, n), align_corners=True)
    moving = F.grid_sample(fixed[None, None], grid, align_corners=True, padding_mode="border")[0, 0]
    built, real = [], NO.gauss_newton_matrix

    def recording(objective, metric, coeffs, *a, **k):
        built.append(coeffs.clone())
        return real(objective, metric, coeffs, *a, **k)

    def run():
        reg = Registration(fixed, moving, metric="ncc", grid=6, levels=1, K=1.2, max_iter=20, collocation=16,
                           optimizer="gauss-newton")
        return reg, reg.run()

    monkeypatch.setattr(NO, "gauss_newton_matrix", recording)
    reg, res = run()
    assert reg.level_optimizer.bound_hits >= 3 and len(built) >= 2   # the bound stopped steps: a probe ran
    assert all(not torch.equal(a, b) for i, a in enumerate(built) for b in built[:i])
    # rebuilt at every step (the cache emptied before each use): the same iterates
    monkeypatch.setattr(NO.GaussNewtonOptimizer, "_lm", _uncached(NO.GaussNewtonOptimizer._lm))
    again = len(built)
    _, res2 = run()
    assert len(built) - again > again
    assert torch.equal(res.map.coeffs, res2.map.coeffs)


def _uncached(lm):
    def uncached(self, b, *a, **k):
        if self._current[b] is not None:
            self._current[b] = self._current[b][:2] + (None,)
        return lm(self, b, *a, **k)
    return uncached


def _zoom_and_identity_pairs(n=64):
    fixed = blob_image(n, 2)
    grid = F.affine_grid(torch.tensor([[[1 / 1.6, 0, 0], [0, 1 / 1.6, 0]]]), (1, 1, n, n), align_corners=True)
    moving = F.grid_sample(fixed[None, None], grid, align_corners=True, padding_mode="border")[0, 0]
    return torch.stack([fixed, fixed])[:, None], torch.stack([moving, fixed])[:, None]


def _level_optimizers(reg):
    opts = []
    while not reg.done:
        if not opts or opts[-1] is not reg.level_optimizer:
            opts.append(reg.level_optimizer)
        reg.step()
    return opts


@pytest.mark.parametrize("carry", [True, False])
def test_pair_whose_probe_failed_on_the_bound_starts_the_next_level_on_adam(monkeypatch, carry):
    from torchppm.registration import levels

    if not carry:   # every level tries Gauss-Newton again: the bound stops it, a probe is tried
        monkeypatch.setattr(levels, "ended_on_bound", lambda history, level, B: [False] * B)
    fixed, moving = _zoom_and_identity_pairs(96)
    reg = Registration(fixed, moving, metric="ncc", grid=8, levels=3, K=1.2, max_iter=20, collocation=16,
                       optimizer="gauss-newton")
    opts = _level_optimizers(reg)
    # the zoom by 1.6 > K: its probes undone, Adam on the bound; the identity pair: Gauss-Newton
    assert [o.gauss_newton for o in opts] == [[False, True]] * 3
    assert opts[0].probe_undone == [True, False]
    # not carried from the coarsest level: the middle level tries Gauss-Newton and its probe
    assert opts[1].bound_hits >= 3 and opts[1].probe_undone[0]
    if carry:   # the middle level ended on the bound: the finest starts on Adam, no probe there
        assert levels.ended_on_bound(reg.history, 1, 2) == [True, False]
        assert opts[2].bound_hits == 0 and opts[2].probe_undone == [False, False]
    else:
        assert opts[2].bound_hits >= 3 and opts[2].probe_undone[0]
    worst = [h["max_distortion"][0] for h in reg.history if h["max_distortion"][0] is not None]
    assert reg.history[-1]["level"] == 2 and max(worst) <= 1.2 * (1 + levels.STEP_SLACK) + 1e-9
    res = reg.result()
    assert all(c.locally_injective for c in res.certificates)


@pytest.mark.parametrize("metric, grid", [("ssd", 7), ("ncc", 8), ("mi", 6)])
def test_block_tridiagonal_system_equals_the_dense_matrix_and_its_damped_solves(metric, grid):
    """The Gauss-Newton matrix in blocks (grids whose rows are and are not a multiple of the 3
    rows of a block: padding) is the dense one, and its damped solves (block Cholesky + Woodbury
    for NCC's rank-2 part) match ``torch.linalg.solve`` on the dense damped matrix."""
    from torchppm.registration.band_system import BlockTridiagonal
    from torchppm.registration.gauss_newton import _damped_solver, bending_matrix

    obj = level(metric, n=32, grid=grid, alpha=1e-3)
    c = random_coeffs(obj.basis.n, seed=5)
    H = gauss_newton_matrix(obj, metric, c, EYE, slice(0, 1))
    S = gauss_newton_matrix(obj, metric, c, EYE, slice(0, 1), blocks=True)
    assert isinstance(S, BlockTridiagonal) and S.shape == tuple(H.shape)
    assert (S.U is not None) == (metric == "ncc")
    assert torch.allclose(S.dense(), H, rtol=0, atol=1e-12 * float(H.abs().max()))
    assert torch.allclose(S.diagonal(), torch.diagonal(H), rtol=0, atol=1e-12 * float(H.abs().max()))
    same = gauss_newton_matrix(obj, metric, c, EYE, slice(0, 1), bending=bending_matrix(obj, blocks=True),
                               blocks=True)
    assert torch.equal(same.D, S.D) and torch.equal(same.E, S.E)
    g = torch.randn(H.shape[0], dtype=torch.float64, generator=torch.Generator().manual_seed(2))
    d = torch.diagonal(H).clamp_min(1e-12 * float(torch.diagonal(H).max()))
    for lam in (1e-6, 1e-2, 10.0):
        ref = torch.linalg.solve(H + torch.diag(lam * d), g)
        x = _damped_solver(S)(lam, g)
        assert torch.allclose(x, ref, rtol=1e-8, atol=1e-10 * float(ref.abs().max()))
        assert torch.allclose(_damped_solver(H)(lam, g).reshape(-1), ref, rtol=1e-8,
                              atol=1e-10 * float(ref.abs().max()))


def test_block_tridiagonal_reports_an_indefinite_system():
    from torchppm.registration.band_system import BlockTridiagonal

    T = torch.diag(torch.tensor([1.0, 2.0, 3.0, 4.0, 5.0], dtype=torch.float64))
    T[1, 0] = T[0, 1] = 0.5
    S = BlockTridiagonal.from_dense(T, 2)
    assert (S.k, S.s) == (3, 2) and torch.equal(S.dense(), T)
    one = torch.ones(5, dtype=torch.float64)
    assert torch.allclose(T @ S.solve(0.0, S.diagonal(), one), one)
    assert BlockTridiagonal.from_dense(-T, 2).solve(0.0, one, one) is None           # a block fails
    U = torch.zeros(5, 1, dtype=torch.float64)
    U[2, 0] = 2.0                                                                   # T - U U^T: 3 - 4 < 0
    assert BlockTridiagonal.from_dense(T, 2, U).solve(0.0, one, one) is None        # the capacitance fails
    assert BlockTridiagonal.from_dense(T, 2, U).solve(2.0, one, one) is not None     # damped: definite


def _run_level(opt, obj, iters=150):
    loss = lambda b, c, a: obj(c, a, slice(b, b + 1))  # noqa: E731
    values = []
    for it in range(iters):
        values.append(opt.step(0, loss))
        if opt.finished(0, values[-1], it):
            break
    return values


@pytest.mark.parametrize("metric, lr", [("ssd", 0.08), ("ncc", 0.05)])
def test_stalled_adam_pair_finishes_with_gauss_newton_steps(monkeypatch, metric, lr):
    from torchppm.registration import newton_optimizer as no

    obj = level(metric, n=32, grid=6, seed=3)
    runs = {}
    for gain in (0.0, no.FINISH_GAIN):   # gain 0: Adam never counts as stalled
        monkeypatch.setattr(no, "FINISH_GAIN", gain)
        opt = GaussNewtonOptimizer(PlanarMap(obj.basis), obj, metric, None, lr=lr, gain=1.0, adam=[True],
                                   max_iter=400)
        runs[gain] = (opt, _run_level(opt, obj, 400))
    (adam, la), (fin, lf) = runs[0.0], runs[no.FINISH_GAIN]
    assert not adam.finish_tried[0] and fin.finish_tried[0]
    # Adam's steps up to the stall (its first FINISH_WINDOW + 1 at least), then fewer steps to a lower loss
    k = no.FINISH_WINDOW + 1
    assert lf[:k] == la[:k]
    assert len(lf) < len(la) and min(lf) < 0.95 * min(la)
    assert fin.reasons[0] == "converged"
    if metric == "ssd":   # a small-residual problem: the level ends on the finish's Gauss-Newton steps
        assert fin.gauss_newton[0] and fin.finishing[0]


def test_finish_stopped_by_the_bound_keeps_adams_iterates(monkeypatch):
    from torchppm.registration import newton_optimizer as no

    n = 32
    fixed = blob_image(n, 2)
    grid = F.affine_grid(torch.tensor([[[1 / 1.6, 0, 0], [0, 1 / 1.6, 0]]]), (1, 1, n, n), align_corners=True)
    moving = F.grid_sample(fixed[None, None], grid, align_corners=True, padding_mode="border")[0, 0]
    hist = {}
    for gain in (0.0, 0.5):   # 0.5: a stall at once, the bound stops the finish's candidates
        monkeypatch.setattr(no, "FINISH_GAIN", gain)
        reg = Registration(fixed, moving, metric="ncc", grid=6, levels=1, K=1.2, max_iter=40, collocation=16,
                           optimizer="gauss-newton")
        opt = reg.level_optimizer
        reg.run()
        hist[gain] = ([h["loss"][0] for h in reg.history], opt)
    assert hist[0.5][1].finish_tried[0] and not hist[0.5][1].gauss_newton[0]
    assert hist[0.5][1].bound_hits > hist[0.0][1].bound_hits
    assert hist[0.5][0] == hist[0.0][0]   # the Adam step of the stopped finish's iteration was taken


def test_adam_flags_are_one_per_pair():
    obj = level("ssd")
    with pytest.raises(ValueError, match="adam"):
        GaussNewtonOptimizer(PlanarMap(obj.basis), obj, "ssd", None, lr=0.01, gain=1.0, adam=[True, False])
    opt = GaussNewtonOptimizer(PlanarMap(obj.basis), obj, "ssd", None, lr=0.01, gain=1.0, adam=[True])
    assert opt.gauss_newton == [False]


def test_feasible_checks_without_a_solve():
    b = BSplineBasis(Domain.from_shape(16, 16), (5, 5))
    th = PlanarMap(b).theta().detach()[0].to(torch.float64)
    proj = LevelProjection(b, th[None], K=1.5, collocation=8)
    stretch = th.clone()
    stretch[b.n:b.n + 2] *= 2.0   # a uniform scale of 2 > K
    assert proj.feasible(0, th) and not proj.feasible(0, stretch)
    assert proj.states[0].theta_good is not None
    assert proj.projector.socp is not None and proj.bound_skips >= 0


def test_choose_optimizer_rules_and_errors():
    assert choose_optimizer("auto", "ssd", "bspline", 1, False) == "gauss-newton"
    assert choose_optimizer("auto", "ncc", "gaussian", 1, False) == "adam"
    assert choose_optimizer("auto", "ncc", "bspline", 3, False) == "gauss-newton"
    assert choose_optimizer("auto", "mi", "bspline", 3, False) == "adam"
    assert choose_optimizer("auto", "ncc", "bspline", 1, True) == "adam"
    assert choose_optimizer("lbfgs", "mi", "bspline", 1, False) == "lbfgs"
    assert choose_optimizer("auto", "mi", "bspline", 1, False) == "gauss-newton"
    with pytest.raises(ValueError, match="optimizer.*metric is 'lncc'"):
        choose_optimizer("gauss-newton", "lncc", "bspline", 1, False)
    with pytest.raises(ValueError, match="optimizer"):
        choose_optimizer("newton", "ncc", "bspline", 1, False)
    with pytest.raises(TypeError, match="optimizer"):
        choose_optimizer(1, "ncc", "bspline", 1, False)
    img = blob_image(32)
    with pytest.raises(ValueError, match="optimizer"):
        Registration(img, img, metric="lncc", optimizer="gauss-newton", grid=5, levels=1)
    assert Registration(img, img, metric="lncc", grid=5, levels=1).optimizer == "adam"
    assert Registration(img, img, grid=5, levels=1).settings["optimizer"] == "gauss-newton"


def test_gauss_newton_and_adam_agree_on_a_known_deformation():
    n = 64
    fixed = blob_image(n, 5)
    yy, xx = torch.meshgrid(torch.linspace(-1, 1, n), torch.linspace(-1, 1, n), indexing="ij")
    u = 0.04 * torch.sin(np.pi * yy) * torch.cos(np.pi * xx)   # normalised units, ~1.3 px
    grid = torch.stack([xx + u, yy - u], -1)[None]
    moving = F.grid_sample(fixed[None, None], grid, mode="bicubic", align_corners=True, padding_mode="border")[0, 0]
    truth = torch.stack([-u, u], -1) * (n - 1) / 2   # f(x) = x - u: moving(f(x)) = fixed(x)
    inner = (slice(8, -8), slice(8, -8))
    out = {}
    for name in ("gauss-newton", "adam"):
        res = register(fixed, moving, grid=9, levels=2, optimizer=name)
        err = (res.displacement[0] - truth).norm(dim=-1)[inner].mean()
        out[name] = (float(err), len(res.history))
        assert res.certificate.locally_injective and res.qc.folds == 0
    assert out["gauss-newton"][0] < 0.35 and out["adam"][0] < 0.35   # of 0.72 px (flat areas between blobs)
    assert out["gauss-newton"][0] <= out["adam"][0] * 1.25
    assert out["gauss-newton"][1] < out["adam"][1] / 3   # far fewer iterations


@pytest.mark.parametrize("metric", ["ssd", "ncc"])
def test_affine_matrix_matches_autograd_on_a_sub_lattice(metric):
    from torchppm.affine import affine_matrix
    from torchppm.registration.gauss_newton import affine_gauss_newton_matrix

    obj = level(metric, n=24, alpha=0.0)
    centre = torch.tensor(obj.basis.domain.extent, dtype=torch.float64) / 2
    params = torch.tensor([[0.05, 0.02, -0.01, 0.03, 0.01, -0.02]], dtype=torch.float64)
    sub = (torch.arange(0, 24, 2), torch.arange(1, 24, 3))
    zeros = torch.zeros(1, obj.basis.n, 2, dtype=torch.float64)

    def warped(q):
        grid = obj._field(zeros, affine_matrix(q[None], "affine", centre), sub)
        return F.grid_sample(obj.moving.double(), grid, mode=obj.interp, padding_mode="border",
                             align_corners=True).reshape(-1)

    grid = obj._field(zeros, affine_matrix(params, "affine", centre), sub).to(torch.float32)
    w = obj.weights(grid, slice(0, 1), sub)
    p = (torch.ones(12 * 8, dtype=torch.float64) if w is None else w.reshape(-1).double())
    p = p / p.sum()
    J = torch.autograd.functional.jacobian(warped, params[0])                    # (h w, 6)
    if metric == "ssd":
        ref = 2.0 * J.T @ (p[:, None] * J)
    else:
        def normalised(q):
            a = warped(q)
            da = a - (p * a).sum()
            return p.sqrt() * da / (p * da * da).sum().sqrt()
        Jn = torch.autograd.functional.jacobian(normalised, params[0])
        ref = Jn.T @ Jn
    dA = torch.autograd.functional.jacobian(lambda q: affine_matrix(q[None], "affine", centre).reshape(-1), params[0])
    H = affine_gauss_newton_matrix(obj, metric, affine_matrix(params, "affine", centre), dA, slice(0, 1), sub)
    assert torch.allclose(H, ref, rtol=1e-4, atol=1e-6 * float(ref.abs().max()))


def test_affine_stage_with_gauss_newton_recovers_a_rotation():
    from scipy import ndimage

    n = 96
    fixed = torch.nn.functional.avg_pool2d(
        torch.rand(1, 1, n, n, generator=torch.Generator().manual_seed(3)), 9, 1, 4)[0, 0]
    moving = torch.tensor(ndimage.rotate(fixed.numpy(), 12.0, reshape=False, order=3, mode="reflect"))
    out = {}
    for opt in ("gauss-newton", "adam"):
        reg = Registration(fixed, moving, init="rigid", grid=7, levels=2, optimizer=opt, K=None)
        A = reg.start_affine[0]
        angle = float(torch.rad2deg(torch.atan2(A[1, 0], A[0, 0])))
        out[opt] = (angle, sum(r["iterations"] for r in reg.affine_history))
    for opt, (angle, _) in out.items():
        assert abs(abs(angle) - 12.0) < 0.3, (opt, angle)
    assert out["gauss-newton"][1] < out["adam"][1] / 3


def test_conditional_mean_matches_a_direct_sum():
    from torchppm.registration.gauss_newton import conditional_mean

    g = torch.Generator().manual_seed(11)
    b = torch.rand(9, 13, dtype=torch.float64, generator=g)
    a = torch.rand(9, 13, dtype=torch.float64, generator=g)
    p = torch.rand(9, 13, dtype=torch.float64, generator=g)
    p = p / p.sum()
    bins = 6
    u = (b - b.min()) / (b.max() - b.min()) * (bins - 1)
    hat = torch.stack([(1 - (u - k).abs()).clamp_min(0) for k in range(bins)])   # linear weights per bin centre
    m = (hat * p * a).sum((1, 2)) / (hat * p).sum((1, 2))
    ref = (hat * m[:, None, None]).sum(0)
    assert torch.allclose(conditional_mean(b, a, p, bins=bins), ref, atol=1e-12)


def test_surrogate_gradient_is_the_gradient_of_the_correlation_ratio_surrogate():
    from torchppm.registration.gauss_newton import conditional_mean, surrogate_gradient

    obj = level("mi", n=24, alpha=1e-3)
    c = random_coeffs(obj.basis.n, seed=5)
    p = pixel_weights(obj, c)
    a0 = warped_of(obj)(c)
    b = obj.fixed[0, 0].double()
    m = conditional_mean(b, a0.reshape(24, 24), p.reshape(24, 24)).reshape(-1)   # held at the iterate
    var = (p * (a0 - (p * a0).sum()) ** 2).sum()

    def surrogate(cc):
        th = torch.cat([cc, EYE[0].T], 0)
        return (p * (warped_of(obj)(cc) - m) ** 2).sum() / var + obj.alpha * torch.einsum("ki,kl,li->", th, obj.Q, th)

    cc = c.clone().requires_grad_(True)
    surrogate(cc).backward()
    out = surrogate_gradient(obj, c, EYE, slice(0, 1))
    assert torch.allclose(out, cc.grad, rtol=1e-4, atol=1e-6 * float(cc.grad.abs().max()))


def test_mutual_information_steps_beat_adam_on_a_multimodal_pair():
    n = 64
    fixed = blob_image(n, 5)
    yy, xx = torch.meshgrid(torch.linspace(-1, 1, n), torch.linspace(-1, 1, n), indexing="ij")
    u = 0.04 * torch.sin(np.pi * yy) * torch.cos(np.pi * xx)
    grid = torch.stack([xx + u, yy - u], -1)[None]
    warped = F.grid_sample(fixed[None, None], grid, mode="bicubic", align_corners=True, padding_mode="border")[0, 0]
    moving = 1.0 - (warped / warped.max()) ** 2          # another modality: a non-linear, decreasing mapping
    truth = torch.stack([-u, u], -1) * (n - 1) / 2
    out = {}
    for name in ("gauss-newton", "adam"):
        res = register(fixed, moving, metric="mi", grid=9, levels=2, optimizer=name, threads=1)
        out[name] = (float((res.displacement[0] - truth).norm(dim=-1)[8:-8, 8:-8].mean()), len(res.history))
        assert res.certificate.locally_injective and res.qc.folds == 0
    assert out["gauss-newton"][0] < 0.5, out   # of 0.72 px (NCC on the same pair: 0.26)
    assert out["gauss-newton"][0] <= out["adam"][0] * 1.1, out
    assert out["gauss-newton"][1] < out["adam"][1] / 3, out


def test_optimizer_benchmark_prints_one_line_per_optimizer(capsys):
    import json

    from benchmarks import optimizers as B

    assert B.main(["--pairs", "2", "--size", "96", "--optimizers", "auto", "adam"]) == 0
    recs = [json.loads(ln) for ln in capsys.readouterr().out.splitlines() if ln.startswith("{")]
    assert [r["optimizer"] for r in recs] == ["auto", "adam"]
    auto, adam = recs
    assert auto["pairs"] == 2 and auto["folds"] == 0 and adam["cpu_ratio_vs_adam"] == 1.0
    assert auto["iterations"] < adam["iterations"] and auto["epe_mean_px"] < 0.3


def test_large_grids_stay_on_adam_unless_asked():
    from torchppm.registration.newton_optimizer import MAX_COEFFS

    assert choose_optimizer("auto", "ncc", "bspline", 1, False, 2 * 19 * 19) == "gauss-newton"
    assert choose_optimizer("auto", "ncc", "bspline", 1, False, 2 * 35 * 35) == "gauss-newton"
    assert 2 * 43 * 43 > MAX_COEFFS
    assert choose_optimizer("auto", "ncc", "bspline", 1, False, 2 * 43 * 43) == "adam"
    assert choose_optimizer("gauss-newton", "ncc", "bspline", 1, False, 2 * 43 * 43) == "gauss-newton"


def test_matrix_on_a_sub_lattice_matches_autograd(monkeypatch):
    import torchppm.registration.newton_optimizer as G

    obj = level("ssd", n=24, alpha=0.0)
    c = random_coeffs(obj.basis.n, seed=7)
    sub = (torch.arange(0, 24, 2), torch.arange(1, 24, 2))

    def warped_sub(cc):
        grid = obj._field(cc[None], EYE, sub)
        return F.grid_sample(obj.moving.double(), grid, mode=obj.interp, padding_mode="border",
                             align_corners=True).reshape(-1)

    J = torch.autograd.functional.jacobian(warped_sub, c).reshape(-1, 2 * obj.basis.n)
    grid = obj._field(c[None], EYE, sub).to(torch.float32)
    w = obj.weights(grid, slice(0, 1), sub)
    p = torch.ones(J.shape[0], dtype=torch.float64) if w is None else w.reshape(-1).double()
    p = p / p.sum()
    H = gauss_newton_matrix(obj, "ssd", c, EYE, slice(0, 1), sub=sub)
    ref = 2.0 * J.T @ (p[:, None] * J)
    assert torch.allclose(H, ref, rtol=1e-4, atol=1e-6 * float(ref.abs().max()))
    # a level above MAX_PIXELS steps on the stride lattice, and still recovers the shift
    monkeypatch.setattr(G, "MAX_PIXELS", 200)
    opt = GaussNewtonOptimizer(PlanarMap(obj.basis), obj, "ssd", None, lr=0.01, gain=1.0)
    assert opt.sub is not None and len(opt.sub[0]) * len(opt.sub[1]) <= 200
    loss = lambda b, cc, a, sub=None: obj(cc, a, slice(b, b + 1), sub)  # noqa: E731
    values = [opt.step(0, loss) for _ in range(4)]
    assert values[-1] < 0.2 * values[0]


def test_handed_over_pair_takes_the_levels_sub_sampled_steps(monkeypatch):
    n = 160
    fixed = F.avg_pool2d(torch.rand(1, 1, n, n, generator=torch.Generator().manual_seed(4)), 7, 1, 3)[0, 0]
    grid = F.affine_grid(torch.tensor([[[1 / 1.5, 0, 0], [0, 1 / 1.5, 0]]]), (1, 1, n, n), align_corners=True)
    moving = F.grid_sample(fixed[None, None], grid, align_corners=True, padding_mode="border")[0, 0]
    subs = []
    original = LevelObjective.__call__

    def spy(self, coeffs, affine, items, sub=None):
        subs.append(None if sub is None else int(len(sub[0]) * len(sub[1])))
        return original(self, coeffs, affine, items, sub)

    monkeypatch.setattr(LevelObjective, "__call__", spy)
    reg = Registration(fixed, moving, metric="ncc", grid=6, levels=1, K=1.2, max_iter=25, collocation=16,
                       samples=2048, optimizer="gauss-newton")
    opt = reg.level_optimizer
    assert reg.sampler.enabled and opt.stochastic and opt.full_steps(0)   # Gauss-Newton: its own lattice
    res = reg.run()
    assert not opt.gauss_newton[0] and not opt.full_steps(0) and len(reg.history) > 5
    assert subs[0] is None                                     # the Gauss-Newton steps: every pixel
    assert any(s is not None and s <= 4096 for s in subs)      # Adam's random sub-lattices after the hand-over
    worst = [d for h in reg.history for d in h["max_distortion"] if d is not None]
    assert max(worst) <= 1.2 + 1e-9 and res.certificate.locally_injective


def test_multi_channel_ncc_matrix_is_the_weighted_sum_of_the_channels():
    spec = LevelSpec((20, 20), BSplineBasis(Domain.from_shape(20, 20), (5, 5)), 0.0)
    fixed = torch.stack([blob_image(20, 1), blob_image(20, 2), blob_image(20, 3)])[None]
    moving = torch.roll(fixed, 1, -1)
    obj = LevelObjective(spec, fixed, moving, None, get_metric("ncc"), False, alpha=0.0, overlap=True)
    c = random_coeffs(obj.basis.n, seed=9)
    p = pixel_weights(obj, c)
    weights = (1.0, 0.0, 3.0)

    def normalised(cc, ch):
        grid = obj._field(cc[None], EYE, None)
        a = F.grid_sample(obj.moving[:, ch:ch + 1].double(), grid, mode=obj.interp, padding_mode="border",
                          align_corners=True).reshape(-1)
        da = a - (p * a).sum()
        return p.sqrt() * da / (p * da * da).sum().sqrt()

    ref = 0
    for ch, wt in enumerate(weights):
        J = torch.autograd.functional.jacobian(lambda cc: normalised(cc, ch), c).reshape(-1, 2 * obj.basis.n)
        ref = ref + wt / sum(weights) * (J.T @ J)
    H = gauss_newton_matrix(obj, "ncc", c, EYE, slice(0, 1), channel_weights=weights)
    assert torch.allclose(H, ref, rtol=1e-4, atol=1e-6 * float(ref.abs().max()))
    equal = gauss_newton_matrix(obj, "ncc", c, EYE, slice(0, 1))
    assert not torch.allclose(equal, ref, rtol=1e-2, atol=1e-3 * float(ref.abs().max()))


def test_colour_pair_takes_gauss_newton_steps():
    n = 64
    fixed = torch.stack([blob_image(n, 5), blob_image(n, 6), blob_image(n, 7)])
    yy, xx = torch.meshgrid(torch.linspace(-1, 1, n), torch.linspace(-1, 1, n), indexing="ij")
    u = 0.04 * torch.sin(np.pi * yy) * torch.cos(np.pi * xx)
    grid = torch.stack([xx + u, yy - u], -1)[None]
    moving = F.grid_sample(fixed[None], grid, mode="bicubic", align_corners=True, padding_mode="border")[0]
    truth = torch.stack([-u, u], -1) * (n - 1) / 2
    out = {}
    for name in ("auto", "adam"):
        res = register(fixed, moving, grid=9, levels=2, optimizer=name, threads=1, channel_weights=[1, 1, 2])
        out[name] = (float((res.displacement[0] - truth).norm(dim=-1)[8:-8, 8:-8].mean()), len(res.history),
                     res.settings["optimizer"])
        assert res.certificate.locally_injective and res.qc.folds == 0
    assert out["auto"][2] == "gauss-newton"
    assert out["auto"][0] < 0.3 and out["auto"][0] <= 1.25 * out["adam"][0], out
    assert out["auto"][1] < out["adam"][1] / 3, out


def test_coarse_level_damping_keeps_the_border_where_the_truth_leaves_the_image(tmp_path):
    """A generated pair whose true f(x) leaves the moving image along the bottom border (by up
    to 5.4 px): a nearly full first Gauss-Newton step on the coarsest level pulled those rows
    inwards onto a spurious match (a crease: bottom-row EPE 0.90 px, certified k_max 4.7 > K,
    195 steps); the coarsest level starts damped (COARSE_LAMBDA0) and keeps them."""
    from benchmarks.batch import make_pairs
    from torchppm.images import read_image
    from torchppm.registration.gauss_newton import COARSE_LAMBDA0, LAMBDA0

    make_pairs(str(tmp_path), 8, size=256, seed=1, K=5.0)
    f = read_image(str(tmp_path / "p007_fixed.png"))[0]
    m = read_image(str(tmp_path / "p007_moving.png"))[0]
    gt = np.load(tmp_path / "p007_gt.npy")
    assert gt[250:, :, 1].max() > 5.0   # the bottom rows map outside the moving image
    reg = Registration(f, m, threads=1)
    assert reg.level_optimizer._lam == [COARSE_LAMBDA0]
    res = reg.run()
    err = np.linalg.norm(res.displacement[0].numpy() - gt, axis=-1)
    assert err[248:].mean() < 0.3 and err.mean() < 0.08
    assert res.certificate.k_max <= 3.0 and res.qc.folds == 0
    assert len(res.history) < 60
    one = Registration(f, m, threads=1, levels=1, max_iter=1)   # a single level: the usual damping
    assert one.level_optimizer._lam == [LAMBDA0]
