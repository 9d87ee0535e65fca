"""The cone program of eq. (18): direct Clarabel path vs the cvxpy reference, constraints,
feasibility of the rest pose, closed-form special cases, infeasibility and projection."""
from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
import torch

from torchppm import BSplineBasis, Domain
from torchppm.distortion import conformal, determinant, isometric, similarity_parts
from torchppm.energies import biharmonic_form, feature_design, l2_form
from torchppm.mapping import evaluate
from torchppm.collocation import normalized_frames
from torchppm.socp import (ClarabelBackend, ConeData, DistortionSOCP, InfeasibleError, PreparedPoints, Prox,
                           SOCPSettings, SolveResult, similarity_rows)

TIGHT = {"tol_gap_abs": 1e-9, "tol_gap_rel": 1e-9, "tol_feas": 1e-9}
F64 = torch.float64

DOM = Domain.from_shape(41, 41)  # model domain [0, 1]^2
Z = DOM.collocation_grid(n=12).points  # 144 constrained points
SRC = torch.tensor([[0.25, 0.25], [0.75, 0.25], [0.5, 0.75], [0.45, 0.5]], dtype=F64)
# a horizontal stretch by 1.6 plus a small shear: needs more than K = 1.3 (iso and conf)
DST = torch.tensor([[0.1, 0.22], [0.9, 0.28], [0.52, 0.8], [0.45, 0.52]], dtype=F64)


def _basis(name):
    if name == "bspline":
        return BSplineBasis(DOM, (7, 7))
    if name == "gaussian":
        mod = pytest.importorskip("torchppm.bases.gaussian", reason="GaussianBasis not written yet")
        return mod.GaussianBasis(DOM, grid=(5, 5))
    if name == "tps":
        mod = pytest.importorskip("torchppm.bases.tps", reason="TPSBasis not written yet")
        return mod.TPSBasis(DOM, grid=(5, 5))
    raise AssertionError(name)


def _map(basis, theta):
    n = basis.n
    return theta[None, :n], theta[None, n:].transpose(1, 2).contiguous()


def _f(basis, theta, pts):
    v, J = evaluate(basis, *_map(basis, theta), pts)
    return v[0], J[0]


def _identity(basis):
    th = torch.zeros(basis.n + 3, 2, dtype=F64)
    th[basis.n, 0] = th[basis.n + 1, 1] = 1.0
    return th


# ---------------------------------------------------------------------- conventions
def test_similarity_rows_match_distortion_module():
    basis = _basis("bspline")
    g = torch.Generator().manual_seed(0)
    th = _identity(basis)
    th[: basis.n] = 0.05 * torch.randn(basis.n, 2, generator=g, dtype=F64)
    th[basis.n:] += 0.1 * torch.randn(3, 2, generator=g, dtype=F64)
    sc = DistortionSOCP(basis, energy=None)
    JS, JA = sc.similarity(th, Z)
    _, J = _f(basis, th, Z)
    JS_ref, JA_ref = similarity_parts(J)
    torch.testing.assert_close(JS, JS_ref, rtol=0, atol=1e-13)
    torch.testing.assert_close(JA, JA_ref, rtol=0, atol=1e-13)
    # and through similarity_rows on flat theta = [theta[:, 0]; theta[:, 1]]
    _, Dx, Dy = feature_design(basis, Z)
    S1, S2, A1, A2 = similarity_rows(Dx, Dy)
    flat = th.numpy().T.reshape(-1)
    np.testing.assert_allclose(np.stack([S1 @ flat, S2 @ flat], 1), JS_ref.numpy(), atol=1e-13)
    np.testing.assert_allclose(np.stack([A1 @ flat, A2 @ flat], 1), JA_ref.numpy(), atol=1e-13)


# ---------------------------------------------------------------------- vs cvxpy
CASES = [
    ("bspline", "iso", "arap", "norm", True),
    ("bspline", "conf", "arap", "norm", True),
    ("bspline", "iso", "arap+biharmonic", "quadratic", False),
    ("bspline", "conf", "biharmonic", "quadratic", False),
    ("gaussian", "iso", "arap", "norm", True),
    ("gaussian", "conf", "arap+biharmonic", "quadratic", True),
    ("tps", "iso", "arap", "quadratic", True),
    ("tps", "conf", "arap", "norm", True),
]


@pytest.mark.parametrize("bname,kind,energy,pos,affine", CASES)
def test_clarabel_matches_cvxpy_reference(bname, kind, energy, pos, affine):
    basis = _basis(bname)
    sc = DistortionSOCP(basis, kind=kind, K=1.3, energy=energy, lam=1e-2, positional_energy=pos,
                        optimise_affine=affine, solver_settings=TIGHT, arap_points=DOM.grid(6, 6))
    res = sc.solve(Z, None, SRC, DST)
    ref = sc.reference(Z, None, SRC, DST, **TIGHT)
    assert isinstance(res, SolveResult)
    assert res.ok and ref.ok, (res.status, ref.status)
    assert res.status == "solved" and res.iterations > 0 and res.n_constraints > 0
    assert res.theta.shape == (basis.n + 3, 2) and res.theta.dtype == F64
    assert res.objective == pytest.approx(ref.objective, rel=1e-6, abs=1e-9)
    G = DOM.grid(15, 15)
    f1, _ = _f(basis, res.theta, G)
    f2, _ = _f(basis, ref.theta, G)
    assert float((f1 - f2).abs().max()) < 1e-5
    # the bound is active: without distortion constraints the optimum exceeds it
    free = sc.solve(torch.zeros(0, 2, dtype=F64), None, SRC, DST)
    _, Jf = _f(basis, free.theta, Z)
    D = isometric(Jf) if kind == "iso" else conformal(Jf)
    assert float(D.max()) > 1.3 * 1.01 and free.objective < res.objective


@pytest.mark.parametrize("kind", ["iso", "conf"])
def test_constraints_hold_at_points(kind):
    basis = _basis("bspline")
    K = 1.3
    sc = DistortionSOCP(basis, kind=kind, K=K, energy="arap", lam=1e-2)
    res = sc.solve(Z, None, SRC, DST)
    assert res.ok and res.violation <= 1e-7
    _, J = _f(basis, res.theta, Z)
    assert float(determinant(J).min()) > 0
    D = isometric(J) if kind == "iso" else conformal(J)
    assert float(D.max()) <= K * (1 + 1e-6)
    assert float(D.max()) >= K * (1 - 1e-3)  # and it is active somewhere
    if kind == "conf":  # (28b): sigma >= delta
        JS, JA = similarity_parts(J)
        sig = JS.norm(dim=-1) - JA.norm(dim=-1)
        assert float(sig.min()) >= sc.delta * (1 - 1e-6)


@pytest.mark.parametrize("kind", ["iso", "conf"])
def test_identity_is_feasible_at_rest(kind):
    basis = _basis("bspline")
    ident = _identity(basis)
    sc = DistortionSOCP(basis, kind=kind, K=1.1, energy="arap+biharmonic", lam=1e-2, optimise_affine=False)
    assert sc.violation(ident, Z) == 0.0
    res = sc.solve(Z, None, SRC, SRC)  # handles at rest, frames (1, 0)
    assert res.ok
    assert res.objective == pytest.approx(0.0, abs=1e-6)
    G = DOM.grid(11, 11)
    f, _ = _f(basis, res.theta, G)
    assert float((f - G).abs().max()) < 1e-6


# ---------------------------------------------------------------------- closed forms
def test_unconstrained_quadratic_is_regularised_least_squares():
    basis = _basis("bspline")
    lam = 1e-3
    w = torch.tensor([1.0, 2.0, 0.5, 1.5], dtype=F64)
    sc = DistortionSOCP(basis, energy="biharmonic", lam=lam, positional_energy="quadratic",
                        optimise_affine=False, solver_settings=TIGHT)
    res = sc.solve(torch.zeros(0, 2, dtype=F64), None, SRC, DST, weights=w)
    assert res.ok and res.n_constraints >= 0
    # closed form: min sum w |Phi_c c + p - q|^2 + lam c^T Q c per component (affine = identity)
    n = basis.n
    Phi = feature_design(basis, SRC)[0].toarray()[:, :n]
    Q = biharmonic_form(basis).toarray()[:n, :n]
    W = np.diag(w.numpy())
    rhs = Phi.T @ W @ (DST.numpy() - SRC.numpy())
    c = np.linalg.solve(Phi.T @ W @ Phi + lam * Q, rhs)
    np.testing.assert_allclose(res.theta[:n].numpy(), c, atol=1e-6)
    r = Phi @ c + SRC.numpy() - DST.numpy()
    expect = float((w.numpy() * (r ** 2).sum(1)).sum() + lam * np.einsum("ik,ik->", c, Q @ c))
    assert res.objective == pytest.approx(expect, rel=1e-7)


def test_hard_handles_with_identity_prox_are_least_norm():
    basis = _basis("bspline")
    g = torch.Generator().manual_seed(3)
    th_hat = _identity(basis)
    th_hat[: basis.n] = 0.01 * torch.randn(basis.n, 2, generator=g, dtype=F64)
    I = sp.identity(basis.n + 3, format="csr")
    sc = DistortionSOCP(basis, energy=None, positional="hard", optimise_affine=False, solver_settings=TIGHT)
    res = sc.solve(torch.zeros(0, 2, dtype=F64), None, SRC, DST, prox=(th_hat, I, 1.0))
    assert res.ok
    n = basis.n
    Phi = feature_design(basis, SRC)[0].toarray()[:, :n]
    c_hat = th_hat[:n].numpy()
    resid = DST.numpy() - SRC.numpy() - Phi @ c_hat
    c = c_hat + np.linalg.pinv(Phi) @ resid  # least-norm correction of theta_hat
    np.testing.assert_allclose(res.theta[:n].numpy(), c, atol=1e-7)
    f, _ = _f(basis, res.theta, SRC)
    assert float((f - DST).abs().max()) < 1e-8


# ---------------------------------------------------------------------- infeasibility
def test_hard_handles_pulled_apart_beyond_K_raise():
    basis = _basis("bspline")
    K = 1.5
    src = torch.tensor([[0.4, 0.5], [0.6, 0.5]], dtype=F64)
    dst = torch.tensor([[0.5 - 0.1 * 1.1 * K, 0.5], [0.5 + 0.1 * 1.1 * K, 0.5]], dtype=F64)  # 1.1 K apart
    hard = DistortionSOCP(basis, kind="iso", K=K, energy="arap", positional="hard")
    with pytest.raises(InfeasibleError, match="frames"):
        hard.solve(Z, None, src, dst)
    with pytest.raises(InfeasibleError, match="Sec. 7"):
        hard.reference(Z, None, src, dst)
    soft = DistortionSOCP(basis, kind="iso", K=K, energy="arap")
    res = soft.solve(Z, None, src, dst)  # soft handles: always solvable, bound kept
    assert res.ok
    _, J = _f(basis, res.theta, Z)
    assert float(isometric(J).max()) <= K * (1 + 1e-6)
    # within the bound the hard problem is solvable and meets the handles
    ok = hard.solve(Z, None, src, torch.tensor([[0.38, 0.5], [0.62, 0.5]], dtype=F64))
    f, _ = _f(basis, ok.theta, src)
    assert ok.ok and float((f - torch.tensor([[0.38, 0.5], [0.62, 0.5]], dtype=F64)).abs().max()) < 1e-7


def test_non_optimal_status_is_reported():
    basis = _basis("bspline")
    sc = DistortionSOCP(basis, K=1.3, energy="arap", solver_settings={"max_iter": 2})
    res = sc.solve(Z, None, SRC, DST)
    assert res.status == "max_iterations" and not res.ok


# ---------------------------------------------------------------------- frames
def test_normalized_frames_eq27():
    g = torch.Generator().manual_seed(5)
    JS = torch.randn(20, 2, generator=g, dtype=F64) * 3
    JS[3] = 0.0
    d = normalized_frames(JS)
    assert d.shape == (20, 2) and d.dtype == F64
    keep = torch.ones(20, dtype=torch.bool)
    keep[3] = False
    torch.testing.assert_close(d[keep].norm(dim=1), torch.ones(19, dtype=F64))
    torch.testing.assert_close(d[keep] * JS[keep].norm(dim=1, keepdim=True), JS[keep])  # J_S = |J_S| d
    torch.testing.assert_close(d[3], torch.tensor([1.0, 0.0], dtype=F64))
    with pytest.raises(ValueError, match="JS"):
        normalized_frames(torch.zeros(3))


def test_frames_updated_from_a_solution_keep_it_feasible():
    basis = _basis("bspline")
    sc = DistortionSOCP(basis, kind="iso", K=1.3, energy="arap", lam=1e-2)
    r1 = sc.solve(Z, None, SRC, DST)
    JS, _ = sc.similarity(r1.theta, Z)
    d = normalized_frames(JS)
    torch.testing.assert_close((JS * d).sum(1), JS.norm(dim=1))
    assert sc.violation(r1.theta, Z, d) <= 1e-7  # (27) frames keep the last solution feasible
    r2 = sc.solve(Z, d, SRC, DST)
    assert r2.ok and r2.objective <= r1.objective + 1e-7


# ---------------------------------------------------------------------- projection (prox)
def test_prox_of_feasible_theta_returns_it():
    basis = _basis("bspline")
    g = torch.Generator().manual_seed(11)
    th_hat = _identity(basis)
    th_hat[: basis.n] = 0.004 * torch.randn(basis.n, 2, generator=g, dtype=F64)
    M = l2_form(basis)
    sc = DistortionSOCP(basis, kind="iso", K=2.0, energy=None, solver_settings=TIGHT)
    assert sc.violation(th_hat, Z) == 0.0
    res = sc.solve(Z, None, prox=Prox(th_hat, M, 1.0))
    assert res.ok
    G = DOM.grid(21, 21)
    assert float((_f(basis, res.theta, G)[0] - _f(basis, th_hat, G)[0]).abs().max()) < 1e-7
    # theta too (M is definite thanks to its ridge; corner functions barely meet Omega, so
    # their coefficients are the least determined)
    torch.testing.assert_close(res.theta, th_hat, rtol=0, atol=2e-5)
    assert res.objective == pytest.approx(0.0, abs=1e-9)


@pytest.mark.parametrize("kind", ["iso", "conf"])
def test_prox_projects_a_folding_map(kind):
    basis = _basis("bspline")
    K = 2.0
    th_hat = _identity(basis)
    # push one central control point far: the map folds around it
    k = 3 * 7 + 3
    th_hat[k] = torch.tensor([1.5, 0.0], dtype=F64)
    _, J = _f(basis, th_hat, Z)
    assert float(determinant(J).min()) < 0
    M = l2_form(basis)
    sc = DistortionSOCP(basis, kind=kind, K=K, energy=None)
    res = sc.solve(Z, None, prox=(th_hat, M, 1.0))
    assert res.ok
    _, J2 = _f(basis, res.theta, Z)
    assert float(determinant(J2).min()) > 0
    D = isometric(J2) if kind == "iso" else conformal(J2)
    assert float(D.max()) <= K * (1 + 1e-6)
    # it is a projection: closer to theta_hat (in M) than the identity is
    dist = lambda t: float(np.einsum("ik,ik->", (t - th_hat).numpy(), M @ (t - th_hat).numpy()))  # noqa: E731
    assert dist(res.theta) < dist(_identity(basis))
    assert res.objective == pytest.approx(dist(res.theta), rel=1e-6)


# ---------------------------------------------------------------------- plumbing
def test_prepared_subset_and_solver_reuse():
    basis = _basis("bspline")
    sc = DistortionSOCP(basis, kind="iso", K=1.3, energy="arap+biharmonic", lam=1e-2, solver_settings=TIGHT)
    Zp = sc.prepare(Z)
    assert isinstance(Zp, PreparedPoints) and len(Zp) == Z.shape[0]
    idx = torch.arange(0, Z.shape[0], 3)
    sub = Zp.subset(idx)
    direct = sc.prepare(Z[idx])
    assert abs(sub.Dx - direct.Dx).max() == 0 and abs(sub.Dy - direct.Dy).max() == 0
    mask = torch.zeros(Z.shape[0], dtype=torch.bool)
    mask[idx] = True
    assert abs(Zp.subset(mask).Dx - direct.Dx).max() == 0
    r1 = sc.solve(sub, None, SRC, DST)
    r2 = sc.solve(sub, None, SRC, DST * 0.98 + 0.01)  # same structure: the solver is updated
    assert r1.info["reused_solver"] == 0 and r2.info["reused_solver"] == 1
    fresh = DistortionSOCP(basis, kind="iso", K=1.3, energy="arap+biharmonic", lam=1e-2, solver_settings=TIGHT)
    r3 = fresh.solve(Z[idx], None, SRC, DST * 0.98 + 0.01)
    assert r3.info["reused_solver"] == 0
    assert r2.objective == pytest.approx(r3.objective, rel=1e-8)
    G = DOM.grid(9, 9)
    assert float((_f(basis, r2.theta, G)[0] - _f(basis, r3.theta, G)[0]).abs().max()) < 1e-6


def test_zero_weight_handle_is_ignored():
    basis = _basis("bspline")
    sc = DistortionSOCP(basis, kind="conf", K=1.3, energy="arap", lam=1e-2, solver_settings=TIGHT)
    w = torch.tensor([1.0, 1.0, 1.0, 0.0], dtype=F64)
    far = DST.clone()
    far[3] = torch.tensor([0.9, 0.9], dtype=F64)
    r1 = sc.solve(Z, None, SRC, far, weights=w)
    r2 = sc.solve(Z, None, SRC[:3], DST[:3])
    assert r1.objective == pytest.approx(r2.objective, rel=1e-7)


def test_bad_inputs():
    basis = _basis("bspline")
    with pytest.raises(ValueError, match="K"):
        DistortionSOCP(basis, K=0.9)
    with pytest.raises(ValueError, match="kind"):
        DistortionSOCP(basis, kind="area")
    with pytest.raises(ValueError, match="energy"):
        DistortionSOCP(basis, energy="elastic")
    with pytest.raises(ValueError, match="positional"):
        DistortionSOCP(basis, positional="medium")
    with pytest.raises(ValueError, match="positional_energy"):
        DistortionSOCP(basis, positional_energy="l1")
    with pytest.raises(ValueError, match="lam"):
        DistortionSOCP(basis, lam=-1.0)
    with pytest.raises(ValueError, match="delta"):
        DistortionSOCP(basis, kind="conf", delta=0.0)
    with pytest.raises(TypeError, match="basis"):
        DistortionSOCP("bspline")
    with pytest.raises(TypeError, match="kind"):
        DistortionSOCP(basis, kind=3)
    with pytest.raises(TypeError, match="optimise_affine"):
        DistortionSOCP(basis, optimise_affine="yes")
    with pytest.raises(ValueError, match="solver_settings"):
        DistortionSOCP(basis, solver_settings={"no_such_setting": 1})
    sc = DistortionSOCP(basis, energy="arap")
    with pytest.raises(ValueError, match="points"):
        sc.solve(torch.zeros(4, 3, dtype=F64))
    with pytest.raises(ValueError, match="frames"):
        sc.solve(Z, torch.ones(3, 2, dtype=F64))
    with pytest.raises(ValueError, match="frames"):
        sc.solve(Z[:2], torch.tensor([[2.0, 0.0], [1.0, 0.0]], dtype=F64))
    with pytest.raises(ValueError, match="src"):
        sc.solve(Z, None, SRC, None)
    with pytest.raises(ValueError, match="dst"):
        sc.solve(Z, None, SRC, DST[:2])
    with pytest.raises(ValueError, match="weights"):
        sc.solve(Z, None, SRC, DST, weights=torch.tensor([1.0, -1.0, 1.0, 1.0]))
    with pytest.raises(ValueError, match="weights"):
        sc.solve(Z, None, SRC, DST, weights=torch.ones(3))
    with pytest.raises(ValueError, match="arap_frames"):
        sc.solve(Z, None, SRC, DST, arap_frames=torch.ones(2, 2))
    with pytest.raises(ValueError, match="prox"):
        sc.solve(Z, None, prox=(torch.zeros(basis.n + 3, 2), sp.identity(3), 1.0))
    with pytest.raises(ValueError, match="prox"):
        sc.solve(Z, None, prox=(torch.zeros(basis.n, 2), sp.identity(basis.n + 3), 1.0))
    with pytest.raises(ValueError, match="prox"):
        sc.solve(Z, None, prox=(torch.zeros(basis.n + 3, 2), sp.identity(basis.n + 3), -1.0))
    with pytest.raises(ValueError, match="prox"):
        sc.solve(Z, None, prox=(torch.zeros(basis.n + 3, 2), sp.identity(basis.n + 3)))
    with pytest.raises(TypeError, match="prox"):
        sc.solve(Z, None, prox="near")
    with pytest.raises(TypeError, match="prox.gram"):
        Prox(torch.zeros(4, 2), "identity")
    with pytest.raises(ValueError, match="prox.theta_hat"):
        sc.solve(Z, None, prox=Prox(torch.zeros(4, 2), sp.identity(4)))
    with pytest.raises(ValueError, match="index"):
        sc.prepare(Z).subset(torch.tensor([0, 10_000]))


# ---------------------------------------------------------------------- the parts
def test_settings_are_frozen_and_validated():
    s = SOCPSettings(kind="conf", K=2, lam=0)
    assert (s.K, s.delta, s.lam, s.lam_bh) == (2.0, 0.1, 0.0, 0.0)
    with pytest.raises(Exception):
        s.K = 3.0  # frozen
    with pytest.raises(ValueError, match="delta"):
        SOCPSettings(delta=-1.0)
    with pytest.raises(TypeError, match="lam"):
        SOCPSettings(lam="big")
    assert DistortionSOCP(_basis("bspline"), kind="conf", K=2).settings.kind == "conf"


@pytest.mark.parametrize("kind,positional,pos", [("iso", "soft", "norm"), ("conf", "soft", "quadratic"),
                                                 ("iso", "hard", "norm")])
def test_cone_data_layout(kind, positional, pos):
    basis = _basis("bspline")
    sc = DistortionSOCP(basis, kind=kind, K=1.3, energy="arap", positional=positional, positional_energy=pos)
    m, L = 10, SRC.shape[0]
    data = sc.cone_data(Z[:m], None, SRC, DST)
    assert isinstance(data, ConeData)
    nf = 2 * basis.n  # B-splines: the affine part is fixed
    iso, norm = kind == "iso", positional == "soft" and pos == "norm"
    assert data.n_variables == nf + 4 * m + (m if iso else 0) + (L if norm else 0)
    assert data.zero == 4 * m + (2 * L if positional == "hard" else 0)
    assert data.nonneg == (m if iso else 0)
    assert data.soc == 2 * m + (L if norm else 0)
    assert data.n_rows == data.zero + data.nonneg + 3 * data.soc
    # the identity with lifted gradients (1, 0, 0, 1) and s_i = 0 satisfies every cone but (26)'s slack
    z = np.zeros(data.n_variables)
    z[nf:nf + 4 * m] = np.tile([1.0, 0.0, 0.0, 1.0], m)
    np.testing.assert_allclose((data.b - data.A @ z)[:4 * m], 0.0, atol=1e-12)  # gradient rows


def test_backend_reports_and_warm_updates():
    basis = _basis("bspline")
    sc = DistortionSOCP(basis, K=1.3, energy="arap", backend=ClarabelBackend(TIGHT))
    r1 = sc.solve(Z, None, SRC, DST)
    r2 = sc.solve(Z, None, SRC, DST * 0.99)
    assert r1.info["backend"] == "clarabel" and r1.info["reused_solver"] == 0 and r2.info["reused_solver"] == 1
    sc.backend.reset()
    assert sc.solve(Z, None, SRC, DST * 0.99).info["reused_solver"] == 0
    with pytest.raises(ValueError, match="solver_settings"):
        ClarabelBackend({"no_such_setting": 1})
    with pytest.raises(TypeError, match="solver_settings"):
        ClarabelBackend(["max_iter", 2])


def test_pickle_round_trip_solves_the_same():
    import pickle

    basis = _basis("bspline")
    sc = DistortionSOCP(basis, kind="conf", K=1.3, energy="arap+biharmonic", solver_settings={"max_iter": 80})
    r1 = sc.solve(Z, None, SRC, DST)  # leaves a warm (unpicklable) Clarabel solver behind
    sc2 = pickle.loads(pickle.dumps(sc))
    r2 = sc2.solve(Z, None, SRC, DST)
    assert r2.info["reused_solver"] == 0  # rebuilt lazily
    assert torch.equal(r1.theta, r2.theta) and r1.objective == r2.objective


def test_affine_part_follows_the_basis():
    bs = DistortionSOCP(_basis("bspline"), energy=None)
    assert bs.basis.reproduces_affine and not bs.affine_free and bs.nf == 2 * bs.n
    mod = pytest.importorskip("torchppm.bases.gaussian")
    g = DistortionSOCP(mod.GaussianBasis(DOM, grid=(4, 4)), energy=None)
    assert not g.basis.reproduces_affine and g.affine_free and g.nf == 2 * g.p
    assert not DistortionSOCP(g.basis, energy=None, optimise_affine=False).affine_free
