"""The per-point cone projections and the ADMM projection solver: against cvxpy and Clarabel,
warm starts, batches, the fallback of the Projector, infeasible problems, CUDA."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from torchppm import BSplineBasis, Domain, PlanarMap, Projector
from torchppm.mapping import evaluate
from torchppm.socp import ADMMSettings, ProjectionADMM, Prox, project_distortion_set
from torchppm.socp.polish import Polish

F64 = torch.float64
DOM = Domain.from_shape(33, 33)
G = DOM.grid(17, 17)


def _theta(basis, scale, seed):
    th = PlanarMap(basis).theta().detach()[0].to(F64)
    g = torch.Generator().manual_seed(seed)
    th[: basis.n] += scale * torch.randn(basis.n, 2, generator=g, dtype=F64)
    return th


def _f(basis, theta):
    n = basis.n
    return evaluate(basis, theta[None, :n], theta[None, n:].transpose(1, 2).contiguous(), G, jacobian=False)[0][0]


def _problem(kind, seed, m=40, scale=0.3):
    basis = BSplineBasis(DOM, (6, 6))
    proj = Projector(basis, K=2.0, kind=kind, collocation=12)
    g = torch.Generator().manual_seed(seed)
    idx = torch.randperm(proj.colloc.num_points, generator=g)[:m].sort().values
    ang = 0.2 * torch.randn(m, generator=g, dtype=F64)
    frames = torch.stack([torch.cos(ang), torch.sin(ang)], 1)
    return basis, proj, idx, frames, _theta(basis, scale, seed)


# ---------------------------------------------------------------------- cone projections
@pytest.mark.parametrize("kind", ["iso", "conf"])
def test_frame_projection_of_the_outside_points_only_is_the_projection_of_all(kind):
    """The numpy path projects only the points outside their set (the rest returned as they
    are): bitwise what the projection of every point gives, and the torch path's answer."""
    from torchppm.socp.cones import _project, ops, project_frame_set

    rng = np.random.default_rng(2)
    y = rng.normal(size=(3, 300, 4)) * rng.choice([0.01, 0.3, 1.0, 3.0], size=(3, 300, 1)) + np.array([1.0, 0, 0, 0])
    y[0, :40, 2:] = 0.0   # J_A = 0
    for K in (1.05, 2.0, 3.0):
        part = project_frame_set(y, kind, K, 0.1)
        full = _project(ops(y), y, kind, K, 0.1)
        assert np.array_equal(part, full)
        t = project_frame_set(torch.from_numpy(y), kind, K, 0.1).numpy()
        assert np.allclose(part, t, rtol=0.0, atol=1e-12)
        moved = ~(part == y).all(-1)
        assert 0 < moved.sum() < moved.size   # some points inside, some outside


@pytest.mark.parametrize("kind", ["iso", "conf"])
@pytest.mark.parametrize("K", [1.0, 1.7, 3.0])
def test_cone_projection_matches_cvxpy(kind, K):
    cp = pytest.importorskip("cvxpy")
    rng = np.random.default_rng(1)
    N = 25
    g = rng.normal(size=(N, 4)) * 1.5 + np.array([1.0, 0.0, 0.0, 1.0])
    g[:5] *= 0.05
    ang = rng.uniform(0, 2 * np.pi, N)
    d = np.stack([np.cos(ang), np.sin(ang)], 1)
    P = project_distortion_set(torch.from_numpy(g), torch.from_numpy(d), kind, K, 0.1).numpy()
    for i in range(N):
        x = cp.Variable(4)
        S = cp.hstack([(x[0] + x[3]) / 2, (x[1] - x[2]) / 2])
        A = cp.hstack([(x[0] - x[3]) / 2, (x[1] + x[2]) / 2])
        dS = S @ d[i]
        cons = [cp.norm(S) + cp.norm(A) <= K, dS - cp.norm(A) >= 1 / K] if kind == "iso" else \
            [cp.norm(A) <= (K - 1) / (K + 1) * dS, cp.norm(A) <= dS - 0.1]
        cp.Problem(cp.Minimize(cp.sum_squares(x - g[i])), cons).solve(solver=cp.CLARABEL)
        # ours is feasible and at most as far as the interior-point answer
        Sp = np.array([(P[i, 0] + P[i, 3]) / 2, (P[i, 1] - P[i, 2]) / 2])
        Ap = np.array([(P[i, 0] - P[i, 3]) / 2, (P[i, 1] + P[i, 2]) / 2])
        ns, na, ds = np.linalg.norm(Sp), np.linalg.norm(Ap), Sp @ d[i]
        if kind == "iso":
            assert ns + na <= K + 1e-10 and ds - na >= 1 / K - 1e-10
        else:
            assert na <= (K - 1) / (K + 1) * ds + 1e-10 and na <= ds - 0.1 + 1e-10
        assert np.sum((P[i] - g[i]) ** 2) <= np.sum((x.value - g[i]) ** 2) * (1 + 1e-6) + 1e-9
        assert np.abs(P[i] - x.value).max() < 5e-4


@pytest.mark.parametrize("kind", ["iso", "conf"])
def test_cone_projection_is_idempotent(kind):
    g = torch.randn(200, 4, dtype=F64, generator=torch.Generator().manual_seed(3))
    g = g + torch.tensor([1.0, 0, 0, 1], dtype=F64)
    d = torch.nn.functional.normalize(torch.randn(200, 2, dtype=F64, generator=torch.Generator().manual_seed(4)), dim=1)
    P = project_distortion_set(g, d, kind, 2.0, 0.1)
    assert torch.allclose(project_distortion_set(P, d, kind, 2.0, 0.1), P, atol=1e-12)


# ---------------------------------------------------------------------- ADMM vs Clarabel / cvxpy
def _tight(proj, kind, **kw):
    """ADMM converged far below the defaults and without the margin: the reference solution."""
    return ProjectionADMM(proj.socp.param, proj.gram, kind, proj.socp.K, proj.delta,
                          ADMMSettings(margin=0.0, eps_prim=1e-10, eps_dual=1e-9, max_iter=20000, polish=False), **kw)


@pytest.mark.parametrize("kind", ["iso", "conf"])
@pytest.mark.parametrize("seed", [0, 1])
def test_admm_matches_clarabel_and_cvxpy(kind, seed):
    basis, proj, idx, frames, th = _problem(kind, seed)
    pts = proj._prepared.subset(idx)
    adm = ProjectionADMM(proj.socp.param, proj.gram, kind, proj.socp.K, proj.delta)
    a = adm.solve([pts], [frames], [th])[0]
    t = _tight(proj, kind).solve([pts], [frames], [th])[0]
    c = proj.socp.solve(pts, frames, prox=Prox(th, proj.gram, 1.0))
    r = proj.socp.reference(pts, frames, prox=Prox(th, proj.gram, 1.0))
    assert a.ok and t.ok and c.ok and a.violation <= 1e-6 * 2.0
    assert c.objective > 1e-4  # the bound is active
    # the reference is the optimum: feasible, at most the interior-point objectives, within their accuracy
    assert t.violation <= 1e-9 and t.objective <= min(c.objective, r.objective) * (1 + 1e-9)
    for other in (c, r):
        assert float((_f(basis, other.theta) - _f(basis, t.theta)).abs().max()) < 2e-4
    # the default solve: feasible (so not below the optimum), close to it (the margin 1e-4 costs ~1e-3 of it)
    assert t.objective <= a.objective <= t.objective * (1 + 2e-3)
    assert float((_f(basis, a.theta) - _f(basis, t.theta)).abs().max()) < 1e-4
    assert abs(a.objective - c.objective) / c.objective < 2e-3


def test_numpy_and_torch_backends_agree():
    basis, proj, idx, frames, th = _problem("iso", 0)
    pts = proj._prepared.subset(idx)
    res = [ProjectionADMM(proj.socp.param, proj.gram, "iso", proj.socp.K, proj.delta, backend=be)
           .solve([pts], [frames], [th])[0] for be in ("numpy", "torch")]
    assert res[0].ok and res[1].ok and res[0].iterations == res[1].iterations
    assert float((res[0].theta - res[1].theta).abs().max()) < 1e-9


def test_free_affine_part_uses_the_general_row_pattern():
    # with the affine part free, u_x and u_y rows have different columns: the padded union pattern
    basis = BSplineBasis(DOM, (6, 6))
    proj = Projector(basis, K=2.0, collocation=12, optimise_affine=True)
    g = torch.Generator().manual_seed(11)
    idx = torch.randperm(proj.colloc.num_points, generator=g)[:40].sort().values
    frames = torch.tensor([[1.0, 0.0]], dtype=F64).repeat(40, 1)
    th = _theta(basis, 0.3, 11)
    pts = proj._prepared.subset(idx)
    a = ProjectionADMM(proj.socp.param, proj.gram, "iso", proj.socp.K, proj.delta).solve([pts], [frames], [th])[0]
    t = _tight(proj, "iso").solve([pts], [frames], [th])[0]
    c = proj.socp.solve(pts, frames, prox=Prox(th, proj.gram, 1.0))
    assert a.ok and c.ok and c.objective > 1e-4
    assert float((_f(basis, a.theta) - _f(basis, t.theta)).abs().max()) < 1e-4
    assert float((_f(basis, t.theta) - _f(basis, c.theta)).abs().max()) < 2e-4


def test_settings_are_validated():
    with pytest.raises(ValueError, match="anderson"):
        ADMMSettings(anderson=-1)
    with pytest.raises(ValueError, match="margin"):
        ADMMSettings(margin=0.5)
    with pytest.raises(TypeError, match="max_iter"):
        ADMMSettings(max_iter="10")
    with pytest.raises(TypeError, match="polish"):
        ADMMSettings(polish=1)
    with pytest.raises(ValueError, match="polish_every"):
        ADMMSettings(polish_every=0)
    basis, proj, idx, frames, th = _problem("iso", 0, m=5)
    with pytest.raises(ValueError, match="backend"):
        ProjectionADMM(proj.socp.param, proj.gram, "iso", 2.0, backend="jax")


def test_warm_start_takes_fewer_iterations_and_agrees():
    basis, proj, idx, frames, th = _problem("iso", 2, m=20)
    pts = proj._prepared.subset(idx)
    adm = ProjectionADMM(proj.socp.param, proj.gram, "iso", proj.socp.K, proj.delta)
    cold = adm.solve([pts], [frames], [th], index=[idx])[0]
    th2 = th.clone()
    th2[: basis.n] += 1e-3 * torch.randn(basis.n, 2, dtype=F64, generator=torch.Generator().manual_seed(9))
    cold2 = adm.solve([pts], [frames], [th2], index=[idx])[0]
    warm2 = adm.solve([pts], [frames], [th2], warm=[cold.warm], index=[idx])[0]
    ref = _tight(proj, "iso").solve([pts], [frames], [th2])[0]
    assert cold.ok and cold2.ok and warm2.ok
    assert warm2.iterations < cold2.iterations
    for r in (cold2, warm2):   # both within the solver's accuracy of the optimum (strong correction here:
        # the margin 1e-4 of the bound moves the map by ~1e-4)
        assert float((_f(basis, r.theta) - _f(basis, ref.theta)).abs().max()) < 2e-4


def test_warm_polish_along_a_projected_descent():
    # the registration's situation: each map to project is the last answer plus one optimiser step
    # (small corrections, the same pieces on the boundary): the moved warm start polishes at once
    basis, proj, idx, frames, th = _problem("iso", 2, m=40)
    pts = proj._prepared.subset(idx)
    adm = ProjectionADMM(proj.socp.param, proj.gram, "iso", proj.socp.K, proj.delta)
    plain = ProjectionADMM(proj.socp.param, proj.gram, "iso", proj.socp.K, proj.delta, ADMMSettings(polish=False))
    step = 3e-3 * torch.randn(basis.n, 2, dtype=F64, generator=torch.Generator().manual_seed(4))
    r = adm.solve([pts], [frames], [th], index=[idx])[0]
    for k in range(3):
        thk = r.theta.clone()
        thk[: basis.n] += step
        q = plain.solve([pts], [frames], [thk], warm=[r.warm], index=[idx])[0]
        r = adm.solve([pts], [frames], [thk], warm=[r.warm], index=[idx])[0]
        ref = _tight(proj, "iso").solve([pts], [frames], [thk])[0]
        assert r.ok and q.ok and not q.polished
        if k:   # the pieces of the previous answer are those of this one
            assert r.polished and r.iterations == 0 < q.iterations
        # as accurate as the iterations: within the margin's effect of the optimum, feasible
        assert float((_f(basis, r.theta) - _f(basis, ref.theta)).abs().max()) < 1e-4
        assert ref.objective <= r.objective <= ref.objective * 1.05 and r.violation <= 1e-6 * 2.0
        assert torch.equal(r.warm.theta_hat, thk)


def test_polish_newton_term_finishes_where_the_linearisation_alone_cannot(monkeypatch):
    # a strong correction: with the linearisation alone (no curvature, no apex rows) the pieces do
    # not settle and the answer comes from the iterations, as without the polish; with the
    # pieces' curvature (a Newton step of the SQP) and the apex rows the polish finishes, at the
    # optimum, in fewer iterations
    import torchppm.socp.polish as P

    solves: list = []
    kkt, run = Polish.kkt, Polish.run

    def counted_run(self, *a, **k):
        solves.append(0)
        return run(self, *a, **k)

    def counted_kkt(self, *a, **k):
        solves[-1] += 1
        return kkt(self, *a, **k)

    monkeypatch.setattr(Polish, "run", counted_run)
    monkeypatch.setattr(Polish, "kkt", counted_kkt)
    basis, proj, idx, frames, th = _problem("iso", 0)
    pts = proj._prepared.subset(idx)

    def solve(**kw):
        return ProjectionADMM(proj.socp.param, proj.gram, "iso", proj.socp.K, proj.delta,
                              ADMMSettings(**kw)).solve([pts], [frames], [th])[0]

    plain = solve(polish=False)
    a = solve()
    ref = _tight(proj, "iso").solve([pts], [frames], [th])[0]
    assert a.ok and a.polished and a.iterations < plain.iterations and a.violation <= 1e-6 * 2.0
    assert float((_f(basis, a.theta) - _f(basis, ref.theta)).abs().max()) < 1e-4
    assert ref.objective <= a.objective <= ref.objective * (1 + 1e-3)
    # the attempt after the first iteration has more pieces than a first guess gets
    # (_FIRST_ITERATION_PIECES) and declines before a solve
    assert solves[0] == 0 and solves[1] > 0
    monkeypatch.setattr(P, "_CURVATURE", False)
    monkeypatch.setattr(P, "_APEX", False)
    b = solve()
    assert b.ok and not b.polished and b.iterations == plain.iterations and torch.equal(b.theta, plain.theta)


@pytest.mark.parametrize("kind", ["iso", "conf"])
def test_polish_curvature_is_the_multiplier_weighted_hessian_of_the_pieces(kind):
    """:func:`curvature`'s rank-one terms sum to ``sum_a nu_a hess c_a(z)`` of the pieces of
    :func:`pieces`, by autograd (frame coordinates, points off the apex)."""
    from torchppm.socp.polish import curvature, pieces

    rng = np.random.default_rng(5)
    m, K, delta = 12, 2.0, 0.1
    z = rng.normal(size=(m, 4)) + np.array([1.5, 0.0, 0.0, 0.0])
    nu = rng.uniform(0.0, 2.0, size=(m, 2))
    nu[:3, 0] = 0.0   # a piece with a zero multiplier: no term
    idx, t, kappa = curvature(z, kind, nu)
    H = np.zeros((m, 4, 4))
    np.add.at(H, idx, kappa[:, None, None] * t[:, :, None] * t[:, None, :])

    def lagrangian_part(zi, i):
        a, b, A = zi[0], zi[1], torch.linalg.vector_norm(zi[2:])
        if kind == "iso":
            c = torch.stack([torch.hypot(a, b) + A - K, 1.0 / K - a + A])
        else:
            kk = (K - 1.0) / (K + 1.0)
            c = torch.stack([A - kk * a, A - a + delta])
        return (torch.from_numpy(nu[i]) * c).sum()

    for i in range(m):
        zi = torch.from_numpy(z[i])
        ref = torch.autograd.functional.hessian(lambda v: lagrangian_part(v, i), zi)
        assert np.allclose(H[i], ref.numpy(), atol=1e-10)
    # the pieces' values of pieces() are those the Hessian was taken of
    c, _, _ = pieces(z, kind, K, delta)
    zt = torch.from_numpy(z)
    A = torch.linalg.vector_norm(zt[:, 2:], dim=1)
    if kind == "iso":
        assert np.allclose(c[:, 0], (torch.hypot(zt[:, 0], zt[:, 1]) + A - K).numpy())


def test_polish_holds_an_apex_point_and_finishes(monkeypatch):
    """A uniform scaling by 1.5 pressed on K = 1.3 (conformal: its projection clips ``|J_A|`` to
    0, the apex of the pieces' cones, at all 16 points): the polish holds ``J_A = 0`` there by two
    equality rows and finishes after one iteration, at the optimum; without those rows it declines
    (no gradient at the apex) and the iterations take 20."""
    import torchppm.socp.polish as P
    from torchppm.collocation import normalized_frames

    basis = BSplineBasis(DOM, (6, 6))
    proj = Projector(basis, K=1.3, collocation=4, n_always=0)
    th = PlanarMap(basis).theta().detach()[0].to(F64)
    th[basis.n:basis.n + 2] *= 1.5
    th[: basis.n] += 0.02 * torch.randn(basis.n, 2, generator=torch.Generator().manual_seed(3), dtype=F64)
    pts = proj._prepared.subset(torch.arange(proj.colloc.num_points))
    frames = normalized_frames(proj.socp.similarity(th, pts)[0])

    def solve():
        adm = ProjectionADMM(proj.socp.param, proj.gram, "iso", proj.socp.K, proj.delta)
        return adm.solve([pts], [frames], [th])[0]

    r = solve()
    ref = _tight(proj, "iso").solve([pts], [frames], [th])[0]
    assert r.ok and r.polished and r.iterations == 1 and r.violation <= 1e-6 * 1.3
    assert float((_f(basis, r.theta) - _f(basis, ref.theta)).abs().max()) < 1e-4
    monkeypatch.setattr(P, "_APEX", False)
    q = solve()
    assert q.ok and not q.polished and q.iterations > r.iterations
    assert float((_f(basis, q.theta) - _f(basis, ref.theta)).abs().max()) < 2e-4


def test_polish_lets_a_point_leave_the_apex(caplog, monkeypatch):
    """An apex point whose ``J_A = 0`` rows need a multiplier larger than its pieces' (outside the
    dual cone of ``|J_A|``) leaves along it; the polish then finishes at the optimum."""
    import logging

    caplog.set_level(logging.DEBUG, logger="torchppm.socp.polish")
    basis, proj, idx, frames, th = _problem("iso", 2, m=40, scale=0.2)
    pts = proj._prepared.subset(idx)
    r = ProjectionADMM(proj.socp.param, proj.gram, "iso", proj.socp.K, proj.delta).solve([pts], [frames], [th])[0]
    msgs = [rec.getMessage() for rec in caplog.records if rec.name == "torchppm.socp.polish"]
    assert any("leave J_A = 0" in msg for msg in msgs)
    ref = _tight(proj, "iso").solve([pts], [frames], [th])[0]
    assert r.ok and r.polished and r.violation <= 1e-6 * 2.0
    assert float((_f(basis, r.theta) - _f(basis, ref.theta)).abs().max()) < 1e-4
    assert ref.objective <= r.objective <= ref.objective * (1 + 1e-3)
    # the same polish through the band factor of W instead of its dense inverse (bases of more
    # than _DENSE_INVERSE functions), with its curvature and apex rows
    import torchppm.socp.polish as P

    monkeypatch.setattr(P, "_DENSE_INVERSE", 0)
    b = ProjectionADMM(proj.socp.param, proj.gram, "iso", proj.socp.K, proj.delta).solve([pts], [frames], [th])[0]
    assert b.polished and b.iterations == r.iterations
    assert torch.allclose(b.theta, r.theta, rtol=0.0, atol=1e-9)


def _polish_rounds(caplog):
    """``(pieces, negative, violated, max violation)`` of each logged polish solve, and the log."""
    import re

    msgs = [r.getMessage() for r in caplog.records if r.name == "torchppm.socp.polish"]
    pat = re.compile(r"polish: (\d+) pieces, (\d+) negative, (\d+) points violated \(max ([-+.\deE]+)\)")
    rounds = [tuple(float(g) for g in mt.groups()) for mt in map(pat.match, msgs) if mt]
    return rounds, msgs


def test_polish_drops_one_piece_at_a_time_while_no_point_is_violated(caplog):
    """A polish solve with two negative multipliers and every point within the bound drops only
    the most negative piece (a primal active-set step), and the polish still ends at the optimum."""
    import logging

    caplog.set_level(logging.DEBUG, logger="torchppm.socp.polish")
    basis, proj, idx, frames, th = _problem("iso", 11, m=80, scale=0.2)
    pts = proj._prepared.subset(idx)
    r = ProjectionADMM(proj.socp.param, proj.gram, "iso", proj.socp.K, proj.delta).solve([pts], [frames], [th])[0]
    rounds, _ = _polish_rounds(caplog)
    steps = [(a, b) for a, b in zip(rounds, rounds[1:]) if a[1] >= 2 and a[2] == 0]
    assert steps and all(b[0] == a[0] - 1 for a, b in steps)   # one piece left, none entered
    ref = _tight(proj, "iso").solve([pts], [frames], [th])[0]
    assert r.ok and r.polished and r.violation <= 1e-6 * 2.0
    assert float((_f(basis, r.theta) - _f(basis, ref.theta)).abs().max()) < 1e-4


def test_polish_goes_on_when_a_point_is_violated_after_a_round_within_the_bound(caplog):
    """After a polish solve with every point within the bound (a piece then leaves), a solve with
    a small violation is not a divergence: the pieces settle two solves later, at the first
    polish (iteration 1; the solve gave up there before and was polished at iteration 25)."""
    import logging

    caplog.set_level(logging.DEBUG, logger="torchppm.socp.polish")
    basis, proj, idx, frames, th = _problem("iso", 14, m=60, scale=0.2)
    pts = proj._prepared.subset(idx)
    r = ProjectionADMM(proj.socp.param, proj.gram, "iso", proj.socp.K, proj.delta).solve([pts], [frames], [th])[0]
    rounds, msgs = _polish_rounds(caplog)
    within = [k for k, rd in enumerate(rounds[:-1]) if rd[3] <= 0 and rounds[k + 1][3] > 0]
    assert within and "polish: diverging" not in msgs
    ref = _tight(proj, "iso").solve([pts], [frames], [th])[0]
    assert r.ok and r.polished and r.iterations == 1 and r.violation <= 1e-6 * 2.0
    assert float((_f(basis, r.theta) - _f(basis, ref.theta)).abs().max()) < 1e-4


def test_polish_declines_more_pieces_than_variables(monkeypatch):
    """A shear pressed on K = 1.2 at every one of 1600 points of a 4 x 4 grid (16 coefficients per
    component): the pieces on the boundary outnumber the variables, their Schur complement is
    singular up to its ridge; the polish declines (its dense factor was the cost: 0.16 s a
    solve on a 7 x 7 grid) and the iterations or Clarabel give the answer within the bound."""
    basis = BSplineBasis(DOM, (4, 4))
    proj = Projector(basis, K=1.2, collocation=40, n_always=0)
    th = PlanarMap(basis).theta().detach()[0].to(F64)
    th[basis.n + 1, 0] += 0.6   # the affine part: x += 0.6 y (a square domain), iso distortion 1.35
    sizes: list = []
    kkt = Polish.kkt
    monkeypatch.setattr(Polish, "kkt", lambda self, cols, vals, y0, xu, z, act, *a: (
        sizes.append((int(act.sum()), 2 * self.nc)) or kkt(self, cols, vals, y0, xu, z, act, *a)))
    idx = torch.arange(proj.colloc.num_points)
    from torchppm.collocation import normalized_frames
    pts = proj._prepared.subset(idx)
    frames = normalized_frames(proj.socp.similarity(th, pts)[0])
    adm = ProjectionADMM(proj.socp.param, proj.gram, "iso", proj.socp.K, proj.delta, ADMMSettings(max_iter=300))
    r = adm.solve([pts], [frames], [th])[0]
    assert all(na <= nv for na, nv in sizes)
    assert not r.polished
    t, rep = proj.project(th, proj.new_state())
    assert rep.solved and float(proj.distortion(t).max()) <= 1.2 * (1 + 1e-6)


def test_polish_declines_an_iterate_with_many_pieces_on_the_boundary(monkeypatch):
    """A uniform shear pressed on K = 1.3 at the 64 points of an 8 x 8 collocation grid of a 19 x
    19 basis (722 variables): 128 pieces on the boundary, more than ``_MAX_PIECES`` (and than
    ``_FIRST_ITERATION_PIECES`` after the first iteration); the polish declines before any KKT
    solve, the answer is the iterations' own (bitwise that of a solve without the polish) and the
    optimum. With the limits lifted this iterate even polishes after one iteration (every point
    alike), at the cost of a KKT system of 128 pieces (12 against 7 ms measured)."""
    import torchppm.socp.polish as P
    from torchppm.collocation import normalized_frames

    basis = BSplineBasis(DOM, (19, 19))
    proj = Projector(basis, K=1.3, collocation=8, n_always=0)
    th = PlanarMap(basis).theta().detach()[0].to(F64)
    th[basis.n + 1, 0] += 0.6   # x += 0.6 y: iso distortion 1.81 everywhere
    idx = torch.arange(proj.colloc.num_points)
    pts = proj._prepared.subset(idx)
    frames = normalized_frames(proj.socp.similarity(th, pts)[0])
    sizes: list = []
    kkt = Polish.kkt
    monkeypatch.setattr(Polish, "kkt", lambda self, cols, vals, y0, xu, z, act, *a: (
        sizes.append(int(act.sum())) or kkt(self, cols, vals, y0, xu, z, act, *a)))

    def solve(**kw):
        return ProjectionADMM(proj.socp.param, proj.gram, "iso", proj.socp.K, proj.delta,
                              ADMMSettings(**kw)).solve([pts], [frames], [th])[0]

    r, plain = solve(), solve(polish=False)
    assert sizes == [] and r.ok and not r.polished
    assert r.iterations == plain.iterations and torch.equal(r.theta, plain.theta)
    limit = min(P._MAX_PIECES, P._FIRST_ITERATION_PIECES)
    monkeypatch.setattr(P, "_MAX_PIECES", 10 ** 9)
    monkeypatch.setattr(P, "_FIRST_ITERATION_PIECES", 10 ** 9)
    lifted = solve()
    assert lifted.ok and lifted.polished and min(sizes) == 128 > limit
    ref = _tight(proj, "iso").solve([pts], [frames], [th])[0]
    for a in (r, lifted):
        assert float((_f(basis, a.theta) - _f(basis, ref.theta)).abs().max()) < 1e-4


def test_solve_max_iter_caps_one_solve():
    basis, proj, idx, frames, th = _problem("iso", 0)
    pts = proj._prepared.subset(idx)
    adm = ProjectionADMM(proj.socp.param, proj.gram, "iso", proj.socp.K, proj.delta, ADMMSettings(polish=False))
    full = adm.solve([pts], [frames], [th])[0]
    capped = adm.solve([pts], [frames], [th], max_iter=3)[0]
    assert full.iterations > 3 and capped.iterations == 3 and capped.status == "max_iterations" and not capped.ok
    with pytest.raises(ValueError, match="max_iter"):
        adm.solve([pts], [frames], [th], max_iter=0)


def test_intermediate_projections_are_within_the_slack_and_the_last_good_map_only_within_K():
    """``slack > 0``: along a projected random walk (a registration's situation) some answers are
    the capped ADMM's, within K (1 + slack) on Z, and those above K never become the state's
    last good map (those within K do); the exact projections of the same walk are all within K."""
    basis = BSplineBasis(DOM, (10, 10))
    K, slack = 2.0, 0.02
    for use_slack in (True, False):
        proj = Projector(basis, K=K, collocation=32)
        g = torch.Generator().manual_seed(1)
        th = PlanarMap(basis).theta().detach()[0].to(F64)
        th[: basis.n] += 0.06 * torch.randn(basis.n, 2, generator=g, dtype=F64)
        st = proj.new_state()
        t, _ = proj.project(th, st)
        drift = 0.01 * torch.randn(basis.n, 2, generator=g, dtype=F64)
        inexact = above = 0
        for _ in range(10):
            good = st.theta_good.clone()
            nxt = t.clone()
            nxt[: basis.n] += drift + 0.004 * torch.randn(basis.n, 2, generator=g, dtype=F64)
            t, r = proj.project(nxt, st, slack=slack if use_slack else 0.0)
            D = float(proj.distortion(t).max())
            assert r.solved and abs(D - r.max_distortion_after) < 1e-9
            if r.inexact:
                inexact += 1
                assert r.status == "inexact" and D <= K * (1 + slack)
                above += D > K
                assert torch.equal(st.theta_good, good if D > K else t)
            else:
                assert D <= K and torch.equal(st.theta_good, t)
        assert (inexact >= 2 and above >= 1) if use_slack else inexact == 0
    with pytest.raises(ValueError, match="slack"):
        proj.project(th, proj.new_state(), slack=-0.1)


def test_capped_projections_return_a_map_within_the_slack_or_fail_without_an_exact_solve(monkeypatch):
    """``exact=False``: only the capped ADMM iterations; an answer within K (1 + slack) on Z comes
    back (checked against the map's own distortion), one beyond it is a failure that returns the
    input and never reaches the exact rounds (no uncapped solve, no Clarabel)."""
    import torchppm.projection_rounds as PR

    basis = BSplineBasis(DOM, (10, 10))
    K, slack = 2.0, 0.02
    g = torch.Generator().manual_seed(2)
    near = PlanarMap(basis).theta().detach()[0].to(F64)
    near[: basis.n] += 0.06 * torch.randn(basis.n, 2, generator=g, dtype=F64)
    far = PlanarMap(basis).theta().detach()[0].to(F64)
    far[: basis.n] += 0.5 * torch.randn(basis.n, 2, generator=g, dtype=F64)
    exact_rounds = []
    monkeypatch.setattr(PR, "_solve_round", lambda *a, **k: exact_rounds.append(1) or (_ for _ in ()).throw(
        AssertionError("an exact round ran")))
    outcomes = []
    for th in (near, far):
        proj = Projector(basis, K=K, collocation=32)
        t, r = proj.project(th, proj.new_state(), slack=slack, exact=False)
        D = float(proj.distortion(t).max())
        if r.solved:
            assert D <= K * (1 + slack) and abs(D - r.max_distortion_after) < 1e-9 and not torch.equal(t, th)
        else:
            assert r.status == "capped" and torch.equal(t, th) and r.max_distortion_after > K * (1 + slack)
        outcomes.append(r.solved)
    assert outcomes == [True, False] and not exact_rounds
    with pytest.raises(TypeError, match="exact"):
        proj.project(near, proj.new_state(), slack=slack, exact="no")
    with pytest.raises(ValueError, match="exact"):
        proj.project(near, proj.new_state(), exact=False)


def test_after_a_failed_admm_round_on_many_points_the_next_goes_to_clarabel(monkeypatch):
    """A state whose last exact ADMM round failed on more points than ``ADMM_MAX_POINTS * 2 nc``
    sends its next such round to Clarabel directly (no ADMM solve, no fallback counted) and tries
    ADMM again on the one after; the answers are within K on Z either way."""
    basis = BSplineBasis(DOM, (4, 4))                     # 16 functions: 32 variables
    g = torch.Generator().manual_seed(5)
    th = PlanarMap(basis).theta().detach()[0].to(F64)
    th[: basis.n] += 0.4 * torch.randn(basis.n, 2, generator=g, dtype=F64)
    calls = []
    solve = ProjectionADMM.solve
    monkeypatch.setattr(ProjectionADMM, "solve", lambda self, *a, **k: calls.append(1) or solve(self, *a, **k))
    # an ADMM that cannot finish (one iteration, no polish): its failure sets the flag
    proj = Projector(basis, K=1.5, collocation=16, admm_settings=ADMMSettings(max_iter=1, polish=False))
    st = proj.new_state()
    reports = []
    for _ in range(3):
        calls.clear()
        t, r = proj.project(th, st)
        assert r.solved and float(proj.distortion(t).max()) <= 1.5 + 1e-6 and r.active > 32
        reports.append((len(calls), r.solver, r.fallbacks, st.admm_failed))
        st.theta_good = None
    # 1: ADMM tried and failed -> Clarabel, flag set; 2: Clarabel directly, flag cleared; 3: ADMM again
    assert reports == [(1, "clarabel", 1, True), (0, "clarabel", 0, False), (1, "clarabel", 1, True)]
    # few points (at most 2 nc): the flag never sends a round past ADMM
    small = Projector(basis, K=1.5, collocation=4, admm_settings=ADMMSettings(max_iter=1, polish=False))
    st = small.new_state()
    st.admm_failed = True
    calls.clear()
    _, r = small.project(th, st)
    assert r.active <= 32 and calls and not st.admm_failed


def test_intermediate_projections_skip_the_polish_after_misses_and_retry(monkeypatch):
    """A state whose intermediate projections' polishes failed ``POLISH_MISSES`` times in a row
    skips the polish, except every ``POLISH_RETRY``-th, until one succeeds; exact projections
    always polish; the answers are the solver's either way (within K (1 + slack) on Z)."""
    import dataclasses

    from torchppm.projection import INEXACT_ITER, POLISH_MISSES, POLISH_RETRY

    basis = BSplineBasis(DOM, (5, 5))
    g = torch.Generator().manual_seed(2)
    th = PlanarMap(basis).theta().detach()[0].to(F64)
    th[: basis.n] += 0.15 * torch.randn(basis.n, 2, generator=g, dtype=F64)
    asked, polishes = [], {"succeed": False}
    solve = ProjectionADMM.solve

    def recording(self, *a, polish=None, max_iter=None, **k):
        asked.append((polish, max_iter))
        out = solve(self, *a, polish=polish, max_iter=max_iter, **k)
        return [dataclasses.replace(r, polished=polish is None and polishes["succeed"]) for r in out]

    monkeypatch.setattr(ProjectionADMM, "solve", recording)
    proj = Projector(basis, K=1.5, collocation=16)
    st = proj.new_state()

    def intermediate():
        asked.clear()
        t, r = proj.project(th, st, slack=0.05)
        assert r.solved and float(proj.distortion(t).max()) <= 1.5 * 1.05 + 1e-9
        st.theta_good, st.warm = None, None   # the same intermediate problem each time
        assert asked[0][1] == INEXACT_ITER
        return asked[0][0] is None            # the polish was tried

    n = POLISH_MISSES + 2 * POLISH_RETRY
    tried = [intermediate() for _ in range(n)]
    assert tried == [i < POLISH_MISSES or (i - POLISH_MISSES) % POLISH_RETRY == POLISH_RETRY - 1 for i in range(n)]
    assert st.polish_misses == n
    polishes["succeed"] = True                # the next try succeeds: the count restarts
    while not intermediate():
        pass
    assert st.polish_misses == 0 and intermediate()
    st.polish_misses = 10 * POLISH_MISSES
    asked.clear()
    proj.project(th, st)                      # exact: the settings' polish, whatever the count
    assert asked and all(p is None and m is None for p, m in asked)


@pytest.mark.parametrize("mode", ["band", "dense"])
@pytest.mark.parametrize("affine", [False, True])
def test_assembled_x_update_matrix_is_the_weighted_gram_of_the_rows(mode, affine):
    """``x_matrix`` (band or dense storage) is the u-u block of ``G^T E^2 G`` from the dense rows
    of ``assemble``, equal to the v-v block with zero u-v blocks, its trace ``trH``; ``GT`` is
    ``(E^2 G)^T``; a padded second map gets its own blocks."""
    from torchppm.socp.admm_parts import assemble, x_matrix

    basis = BSplineBasis(DOM, (6, 6))
    proj = Projector(basis, K=2.0, collocation=12, optimise_affine=affine)
    maps = [_problem("iso", seed, m=m)[2:] for seed, m in ((5, 30), (6, 17))]
    adm = ProjectionADMM(proj.socp.param, proj.gram, "iso", proj.socp.K, proj.delta)
    adm._lin.mode = mode
    P = [proj._prepared.subset(idx) for idx, _, _ in maps]
    D = assemble(P, [f for _, f, _ in maps], [t for _, _, t in maps], adm)
    nc, m = len(adm.fc), D["m"]
    Gd = D["G"].toarray()
    for b in range(2):
        rows = slice(4 * m * b, 4 * m * (b + 1))
        Gb = Gd[rows, 2 * nc * b:2 * nc * (b + 1)]
        E2 = np.repeat(D["e2"][b], 4)
        ref = Gb.T @ (E2[:, None] * Gb)
        np.testing.assert_allclose(ref[:nc, nc:], 0.0, atol=1e-12 * np.abs(ref).max())
        np.testing.assert_allclose(ref[:nc, :nc], ref[nc:, nc:], rtol=0, atol=1e-12 * np.abs(ref).max())
        Hb = x_matrix(D, adm._lin)[b]
        if mode == "band":
            full = np.zeros((nc, nc))
            for k in range(Hb.shape[0]):
                full[np.arange(k, nc), np.arange(nc - k)] = Hb[k, :nc - k]
            Hb = full + np.tril(full, -1).T
        np.testing.assert_allclose(Hb, ref[:nc, :nc], rtol=0, atol=1e-12 * np.abs(ref).max())
        assert D["trH"][b] == pytest.approx(np.trace(ref[:nc, :nc]), rel=1e-12)
        np.testing.assert_allclose(D["GT"].toarray()[2 * nc * b:2 * nc * (b + 1), rows], (E2[:, None] * Gb).T,
                                   rtol=0, atol=1e-14)


def test_batch_equals_one_by_one():
    basis, proj, idx, frames, th = _problem("iso", 3, m=20)
    _, _, idx2, frames2, th2 = _problem("iso", 4, m=12)  # another active set size: padded
    adm = ProjectionADMM(proj.socp.param, proj.gram, "iso", proj.socp.K, proj.delta,
                         ADMMSettings(adapt_rho=False))
    P = [proj._prepared.subset(idx), proj._prepared.subset(idx2)]
    batch = adm.solve(P, [frames, frames2], [th, th2])
    single = [adm.solve([P[b]], [[frames, frames2][b]], [[th, th2][b]])[0] for b in range(2)]
    for a, s in zip(batch, single):
        assert a.ok and s.ok
        # per-map rho, factors, Anderson memory and stopping: the same iterates as one by one
        assert a.iterations == s.iterations
        assert float((_f(basis, a.theta) - _f(basis, s.theta)).abs().max()) < 1e-9


# ---------------------------------------------------------------------- Projector with ADMM
@pytest.mark.parametrize("kind", ["iso", "conf"])
def test_projector_admm_bound_holds_on_Z_and_matches_clarabel(kind):
    basis = BSplineBasis(DOM, (6, 6))
    th = _theta(basis, 0.3, 5)
    pa = Projector(basis, K=2.0, kind=kind, collocation=8, solver="admm")
    pc = Projector(basis, K=2.0, kind=kind, collocation=8, solver="clarabel")
    ta, ra = pa.project(th, pa.new_state())
    tc, rc = pc.project(th, pc.new_state())
    # the guarantee, whichever solver produced the last round (ADMM or its Clarabel fallback)
    assert ra.solved and rc.solved and ra.solver in ("admm", "clarabel") and ra.fallbacks <= ra.rounds
    assert float(pa.distortion(ta).max()) <= 2.0
    assert ra.max_distortion_before > 2.0
    # each within ~1e-4 of the optimum (test_admm_matches_clarabel_and_cvxpy): within 2e-4 of each other
    assert float((_f(basis, ta) - _f(basis, tc)).abs().max()) < 2e-4


def test_projector_counts_fallbacks(monkeypatch):
    """An ADMM that runs out of iterations falls back to Clarabel (counted); the later rounds of
    the same projection go to Clarabel without trying ADMM again."""
    calls = []
    solve = ProjectionADMM.solve

    def counted(self, *a, **k):
        calls.append(1)
        return solve(self, *a, **k)

    monkeypatch.setattr(ProjectionADMM, "solve", counted)
    basis = BSplineBasis(DOM, (6, 6))
    th = _theta(basis, 0.5, 6)
    proj = Projector(basis, K=2.0, collocation=8, solver="admm", admm_settings=ADMMSettings(max_iter=2))
    t, rep = proj.project(th, proj.new_state())
    assert rep.solved and rep.fallbacks == 1 and len(calls) == 1 and rep.solver == "clarabel"
    assert rep.rounds >= 2   # rounds after the failed one: Clarabel at once
    assert float(proj.distortion(t).max()) <= 2.0


def test_projector_caps_admm_then_falls_back_to_clarabel():
    """A projector's ADMM stops at ``ADMM_MAX_ITER`` iterations (then Clarabel): an over-constrained
    problem (a strong random map on a dense grid for few coefficients) that ADMM takes longer on
    comes back within the bound from Clarabel, the fallback counted."""
    from torchppm.projection import ADMM_MAX_ITER

    basis = BSplineBasis(DOM, (4, 4))
    proj = Projector(basis, K=1.3, collocation=16, solver="admm")
    assert proj.admm.settings.max_iter == ADMM_MAX_ITER
    th = _theta(basis, 0.6, 7)
    free = proj.admm.solve
    its = []
    proj.admm.solve = lambda *a, **k: [its.append(r.iterations) or r for r in free(*a, **k)]
    t, rep = proj.project(th, proj.new_state())
    assert rep.solved and float(proj.distortion(t).max()) <= 1.3
    assert its and max(its) == ADMM_MAX_ITER             # the cap was reached (uncapped: 2000)
    assert rep.fallbacks == sum(i >= ADMM_MAX_ITER for i in its) >= 1 and rep.solver == "clarabel"


def test_projector_solver_argument():
    basis = BSplineBasis(DOM, (4, 4))
    with pytest.raises(ValueError, match="solver"):
        Projector(basis, solver="osqp")


def test_infeasible_is_not_reported_as_solved():
    # one point twice with opposite frames: J_S . d >= 1/K and J_S . (-d) >= 1/K cannot both hold
    basis = BSplineBasis(DOM, (6, 6))
    proj = Projector(basis, K=2.0, collocation=8)
    idx = torch.tensor([10, 10])
    frames = torch.tensor([[1.0, 0.0], [-1.0, 0.0]], dtype=F64)
    th = _theta(basis, 0.05, 7)
    adm = ProjectionADMM(proj.socp.param, proj.gram, "iso", proj.socp.K, proj.delta, ADMMSettings(max_iter=300))
    a = adm.solve([proj._prepared.subset(idx)], [frames], [th])[0]
    assert not a.ok and a.status == "max_iterations"
    c = proj.socp.solve(proj._prepared.subset(idx), frames, prox=Prox(th, proj.gram, 1.0))
    assert not c.ok and c.status == "infeasible"


@pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA is not available")
def test_admm_on_cuda_matches_cpu():
    basis, proj, idx, frames, th = _problem("iso", 0)
    pts = proj._prepared.subset(idx)
    cpu = ProjectionADMM(proj.socp.param, proj.gram, "iso", proj.socp.K, proj.delta).solve([pts], [frames], [th])[0]
    gpu = ProjectionADMM(proj.socp.param, proj.gram, "iso", proj.socp.K, proj.delta,
                         device="cuda").solve([pts], [frames], [th])[0]
    assert gpu.ok and torch.allclose(cpu.theta, gpu.theta, atol=1e-7)
