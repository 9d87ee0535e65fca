"""ReducedProjection (working set + elimination): against Clarabel on the whole active set and
cvxpy, the dense and sparse paths, infeasible problems, the Projector default and its fallback."""
from __future__ import annotations

import pytest
import torch

from torchppm import BSplineBasis, Domain, GaussianBasis, Projector
from torchppm.collocation import normalized_frames
from torchppm.mapping import evaluate
from torchppm.socp import Prox, ReducedProjection

F64 = torch.float64
DOM = Domain.from_shape(33, 33)
G = DOM.grid(17, 17)


def _f(basis, theta):
    n = basis.n
    return evaluate(basis, theta[None, :n], theta[None, n:].transpose(1, 2).contiguous(), G, jacobian=False)[0][0]


def _case(kind, seed, scale, basis=None, m=60):
    basis = basis or BSplineBasis(DOM, (8, 8))
    proj = Projector(basis, K=2.0, kind=kind, collocation=12, solver="clarabel")
    g = torch.Generator().manual_seed(seed)
    th = proj.identity()
    th[: basis.n] += scale * torch.randn(basis.n, 2, generator=g, dtype=F64)
    idx = torch.randperm(proj.colloc.num_points, generator=g)[:m].sort().values
    pts = proj._prepared.subset(idx)
    JS, _ = proj.socp.similarity(th, pts)
    return basis, proj, pts, normalized_frames(JS), th


@pytest.mark.parametrize("kind", ["iso", "conf"])
@pytest.mark.parametrize("scale,dense", [(0.08, True), (0.15, False)])
def test_matches_clarabel_and_cvxpy(kind, scale, dense):
    basis, proj, pts, frames, th = _case(kind, 0, scale)
    rp = ReducedProjection(proj.socp, proj.gram)
    r = rp.solve(pts, frames, th)
    c = proj.socp.solve(pts, frames, prox=Prox(th, proj.gram, 1.0))
    ref = proj.socp.reference(pts, frames, prox=Prox(th, proj.gram, 1.0))
    assert r.ok and c.ok and r.violation <= 1e-6 * 2.0
    assert r.info["rounds"] >= 1 and (r.info["rank"] > 0) == dense  # which path solved it
    assert c.objective > 0
    # the same optimum: our objective is never worse than Clarabel's (to its tolerance)
    assert r.objective <= c.objective * (1 + 1e-4)
    assert abs(r.objective - c.objective) / c.objective < 1e-2
    fr, fc = _f(basis, r.theta), _f(basis, c.theta)
    disp = float((fc - G).abs().max())
    # Clarabel's answer at this objective scale (about 1e-6) is accurate to a few 1e-3 of the
    # displacement (its objective is the larger one)
    assert float((fr - fc).abs().max()) < 5e-3 * disp
    assert float((fr - _f(basis, ref.theta)).abs().max()) < 2e-2 * disp


def test_already_feasible_is_returned_unchanged():
    basis, proj, pts, frames, th = _case("iso", 1, 0.001)
    r = ReducedProjection(proj.socp, proj.gram).solve(pts, frames, th)
    assert r.ok and r.info["rounds"] == 0 and torch.allclose(r.theta, th, atol=1e-12)


def test_affine_free_basis():
    basis = GaussianBasis(DOM, grid=(4, 4))
    _, proj, pts, frames, th = _case("iso", 2, 0.01, basis=basis, m=40)
    proj2 = Projector(basis, K=2.0, collocation=12, optimise_affine=True, solver="clarabel")
    r = ReducedProjection(proj2.socp, proj2.gram).solve(pts, frames, th)
    c = proj2.socp.solve(pts, frames, prox=Prox(th, proj2.gram, 1.0))
    assert r.ok and c.ok
    assert float((_f(basis, r.theta) - _f(basis, c.theta)).abs().max()) < 1e-4


def test_infeasible_is_reported():
    # one point twice with opposite frames: J_S . d >= 1/K and J_S . (-d) >= 1/K cannot both hold
    basis = BSplineBasis(DOM, (6, 6))
    proj = Projector(basis, K=2.0, collocation=8)
    pts = proj._prepared.subset(torch.tensor([10, 10]))
    frames = torch.tensor([[1.0, 0.0], [-1.0, 0.0]], dtype=F64)
    r = ReducedProjection(proj.socp, proj.gram).solve(pts, frames, proj.identity())
    assert not r.ok and r.status == "infeasible" and torch.isnan(r.theta).all()


def test_projector_reduced_and_bound_on_Z():
    basis = BSplineBasis(DOM, (6, 6))
    pr = Projector(basis, K=2.0, collocation=8, solver="reduced")
    pc = Projector(basis, K=2.0, collocation=8, solver="clarabel")
    assert Projector(basis, K=2.0, collocation=8).solver == "admm"  # the default
    g = torch.Generator().manual_seed(5)
    th = pr.identity()
    th[: basis.n] += 0.3 * torch.randn(basis.n, 2, generator=g, dtype=F64)
    tr, rr = pr.project(th, pr.new_state())
    tc, rc = pc.project(th, pc.new_state())
    assert rr.solved and rc.solved and rr.solver == "reduced" and rr.fallbacks == 0
    assert rr.max_distortion_before > 2.0 and float(pr.distortion(tr).max()) <= 2.0
    # Clarabel on the whole active set is itself accurate to about 1e-3 of the displacement here
    assert float((_f(basis, tr) - _f(basis, tc)).abs().max()) < 5e-3 * float((_f(basis, tc) - G).abs().max())


def test_projector_falls_back_and_counts(monkeypatch):
    basis = BSplineBasis(DOM, (6, 6))
    pr = Projector(basis, K=2.0, collocation=8, solver="reduced")
    g = torch.Generator().manual_seed(5)
    th = pr.identity()
    th[: basis.n] += 0.3 * torch.randn(basis.n, 2, generator=g, dtype=F64)
    real = pr.reduced.solve

    def failing(*a, **k):
        res = real(*a, **k)
        res.ok = False
        return res

    monkeypatch.setattr(pr.reduced, "solve", failing)
    t, rep = pr.project(th, pr.new_state())
    assert rep.solved and rep.solver == "clarabel" and rep.fallbacks == rep.rounds >= 1
    assert float(pr.distortion(t).max()) <= 2.0
