"""Projector / project_: the projection onto the certified-distortion set (paper eq. 18 with a
proximity term), against the cvxpy reference, the bound on Z, the no-op case, pickling and
argument checks."""
from __future__ import annotations

import pickle

import pytest
import torch

from torchppm import BSplineBasis, Domain, PlanarMap, Projector, project_
from torchppm.distortion import determinant
from torchppm.mapping import evaluate
from torchppm.projection import ProjectionReport, ProjectionState
from torchppm.socp import ADMMSettings, Prox

F64 = torch.float64
DOM = Domain.from_shape(33, 33)


def _basis():
    return BSplineBasis(DOM, (6, 6))


def _folding(basis, amount=1.2):
    """The identity with one interior control point pushed far: the map folds."""
    th = PlanarMap(basis).theta().detach()[0].to(F64)
    th[2 * 6 + 2] += torch.tensor([amount, 0.3 * amount], dtype=F64)
    return th


def _random(basis, scale, seed):
    th = PlanarMap(basis).theta().detach()[0].to(F64)
    g = torch.Generator().manual_seed(seed)
    th[: basis.n] += scale * torch.randn(basis.n, 2, generator=g, dtype=F64)
    return th


def _f(basis, theta, pts):
    n = basis.n
    v, J = evaluate(basis, theta[None, :n], theta[None, n:].transpose(1, 2).contiguous(), pts)
    return v[0], J[0]


# ---------------------------------------------------------------------- numbers
@pytest.mark.parametrize("kind", ["iso", "conf"])
@pytest.mark.parametrize("solver,tol", [("clarabel", 1e-5), ("admm", 1e-4)])
def test_projection_matches_cvxpy_reference(kind, solver, tol):
    basis = _basis()
    # every point of Z always active (Z'' = Z): one round solves the full problem on Z with
    # frames (1, 0), which the cvxpy reference solves independently. Clarabel is the exact path;
    # the ADMM (the default) stops inside the bound by its margin (1e-4 of K): ~5e-5 here. This
    # cold start from a folded map takes the ADMM 150-190 iterations: above the projector's cap
    # (ADMM_MAX_ITER, then Clarabel), so the cap is raised to compare the ADMM's own answer
    settings = ADMMSettings(max_iter=400) if solver == "admm" else None
    proj = Projector(basis, K=2.0, kind=kind, collocation=9, n_always=81, solver=solver, admm_settings=settings)
    th_hat = _folding(basis)
    t, rep = proj.project(th_hat, proj.new_state())
    assert rep.solved and rep.rounds == 1 and rep.active == 81 and rep.status == "solved"
    assert rep.solver == solver and rep.fallbacks == 0
    ref = proj.socp.reference(proj.points, None, prox=Prox(th_hat, proj.gram, 1.0))
    assert ref.ok
    G = DOM.grid(17, 17)
    f1, _ = _f(basis, t, G)
    f2, _ = _f(basis, ref.theta, G)
    assert float((f1 - f2).abs().max()) < tol
    gram = torch.as_tensor(proj.gram.toarray())
    dist = lambda th: float(((th - th_hat).T @ gram @ (th - th_hat)).trace())  # noqa: E731
    assert dist(t) == pytest.approx(ref.objective, rel=10 * tol, abs=1e-9)
    assert dist(t) >= ref.objective * (1 - 1e-6)  # no feasible map is closer than the optimum


@pytest.mark.parametrize("kind", ["iso", "conf"])
def test_projected_map_satisfies_the_bound_on_Z(kind):
    basis = _basis()
    K = 2.0
    proj = Projector(basis, K=K, kind=kind, collocation=24)
    th_hat = _folding(basis)
    _, J = _f(basis, th_hat, proj.points)
    assert float(determinant(J).min()) < 0  # folds before
    st = proj.new_state()
    t, rep = proj.project(th_hat, st)
    assert isinstance(rep, ProjectionReport) and rep.solved and not rep.kept_previous
    D = proj.distortion(t)
    assert float(D.max()) <= K and rep.max_distortion_after == pytest.approx(float(D.max()))
    assert rep.max_distortion_before == float("inf")
    _, J2 = _f(basis, t, proj.points)
    assert float(determinant(J2).min()) > 0
    # the state carries the map that passed and the frames of eq. (27) from it
    assert torch.equal(st.theta_good, t)
    assert torch.allclose(st.active.frames.norm(dim=1), torch.ones(len(proj.points), dtype=F64))
    # closer to theta_hat (in the L2 metric) than the identity, which also satisfies the bound
    M = torch.as_tensor(proj.gram.toarray())
    d = lambda th: float(((th - th_hat).T @ M @ (th - th_hat)).trace())  # noqa: E731
    assert d(t) < d(proj.identity())


def test_map_inside_is_returned_unchanged():
    basis = _basis()
    proj = Projector(basis, K=3.0, collocation=20)
    th = _random(basis, 0.01, seed=1)
    assert float(proj.distortion(th).max()) <= 3.0
    st = proj.new_state()
    t, rep = proj.project(th, st)
    assert torch.equal(t, th) and rep.status == "skipped" and rep.rounds == 0 and rep.solved
    pm = PlanarMap(basis)
    pm.set_theta(th[None])
    before = pm.theta().detach().clone()
    reps = project_(pm, projector=proj)
    assert [r.status for r in reps] == ["skipped"] and torch.equal(pm.theta().detach(), before)


def test_project_batch_in_place_with_states():
    basis = _basis()
    proj = Projector(basis, K=2.0, collocation=20)
    pm = PlanarMap(basis, batch_size=2)
    pm.set_theta(torch.stack([_folding(basis), _random(basis, 0.005, seed=2)]).to(pm.coeffs.dtype))
    states = [proj.new_state() for _ in range(2)]
    reps = project_(pm, projector=proj, states=states)
    assert [r.status for r in reps] == ["solved", "skipped"]
    th = pm.theta().detach().to(F64)
    assert all(float(proj.distortion(th[b]).max()) <= 2.0 for b in range(2))
    assert len(states[0].active) > 0  # the active set carries over to the next call


# ---------------------------------------------------------------------- pickling
def test_projector_pickles_and_projects_the_same():
    basis = _basis()
    proj = Projector(basis, K=2.0, kind="conf", collocation=20)
    th1, th2 = _folding(basis), _folding(basis, 0.9)
    st = proj.new_state()
    proj.project(th1, st)  # leaves a warm native solver inside
    clone = pickle.loads(pickle.dumps(proj))
    st_clone = pickle.loads(pickle.dumps(st))
    assert isinstance(st_clone, ProjectionState)
    t_a, r_a = proj.project(th2, st)
    t_b, r_b = clone.project(th2, st_clone)
    assert torch.equal(t_a, t_b)
    assert (r_a.status, r_a.rounds, r_a.active) == (r_b.status, r_b.rounds, r_b.active)
    assert torch.equal(st.active.indices, st_clone.active.indices)


@pytest.mark.slow
def test_projector_in_a_spawned_process():
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    basis = _basis()
    proj = Projector(basis, K=2.0, collocation=16)
    th = _folding(basis)
    local, _ = proj.project(th, proj.new_state())
    with ProcessPoolExecutor(1, mp_context=mp.get_context("spawn")) as ex:
        remote, rep = ex.submit(proj.project, th, proj.new_state()).result(timeout=120)
    assert rep.solved and torch.equal(local, remote)


# ---------------------------------------------------------------------- arguments
def test_bad_inputs_name_the_argument():
    basis = _basis()
    with pytest.raises(TypeError, match="basis"):
        Projector("bspline")
    with pytest.raises(ValueError, match="K"):
        Projector(basis, K=0.5)
    with pytest.raises(ValueError, match="kind"):
        Projector(basis, kind="area")
    with pytest.raises(TypeError, match="collocation"):
        Projector(basis, collocation=12.5)
    with pytest.raises(ValueError, match="collocation"):
        Projector(basis, collocation=1)
    with pytest.raises(ValueError, match="margin"):
        Projector(basis, margin=1.0)
    with pytest.raises(ValueError, match="max_rounds"):
        Projector(basis, max_rounds=0)
    with pytest.raises(TypeError, match="optimise_affine"):
        Projector(basis, optimise_affine="no")
    with pytest.raises(ValueError, match="delta"):
        Projector(basis, kind="conf", delta=-1.0)
    proj = Projector(basis, K=2.0, collocation=10)
    st = proj.new_state()
    with pytest.raises(ValueError, match="theta_hat"):
        proj.project(torch.zeros(basis.n, 2), st)
    with pytest.raises(ValueError, match="theta_hat"):
        proj.project(torch.full((basis.n + 3, 2), float("nan")), st)
    with pytest.raises(TypeError, match="theta_hat"):
        proj.project("theta", st)
    with pytest.raises(TypeError, match="state"):
        proj.project(proj.identity(), None)
    with pytest.raises(ValueError, match="theta"):
        proj.new_state(torch.zeros(3, 2))
    with pytest.raises(TypeError, match="pmap"):
        project_(proj.identity())
    with pytest.raises(TypeError, match="projector"):
        project_(PlanarMap(basis), projector="p")
    with pytest.raises(ValueError, match="states"):
        project_(PlanarMap(basis), projector=proj, states=[])
