"""Energies of paper Sec. 5 (eqs. 29, 31, 33) and the L2 metric, against direct quadrature."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from torchppm import BSplineBasis, Domain
from torchppm.distortion import similarity_parts
from torchppm.energies import (arap_energy, arap_terms, biharmonic_energy, biharmonic_form,
                               feature_design, l2_form, positional_energy, quadrature,
                               spread_points)
from torchppm.mapping import evaluate


def _map(basis, theta):
    n = basis.n
    return theta[None, :n], theta[None, n:].transpose(1, 2).contiguous()


def _random_theta(basis, seed, scale=0.05):
    g = torch.Generator().manual_seed(seed)
    th = torch.zeros(basis.n + 3, 2, dtype=torch.float64)
    th[: basis.n] = scale * torch.randn(basis.n, 2, generator=g, dtype=torch.float64)
    th[basis.n:] = torch.tensor([[1.0, 0.1], [-0.2, 0.9], [0.05, -0.03]], dtype=torch.float64)
    th[basis.n:] += 0.05 * torch.randn(3, 2, generator=g, dtype=torch.float64)
    return th


def _gauss_grid(dom, per_axis_panels, order):
    """Independent tensor Gauss-Legendre rule (numpy) over the bounding rectangle."""
    xm, ym = dom.extent
    xg, wg = np.polynomial.legendre.leggauss(order)

    def axis(lo, hi, k):
        e = np.linspace(lo, hi, k + 1)
        h = 0.5 * np.diff(e)
        c = 0.5 * (e[1:] + e[:-1])
        return (c[:, None] + h[:, None] * xg).ravel(), (h[:, None] * wg).ravel()

    x, wx = axis(0.0, xm, per_axis_panels[0])
    y, wy = axis(0.0, ym, per_axis_panels[1])
    X, Y = np.meshgrid(x, y)
    pts = torch.from_numpy(np.stack([X.ravel(), Y.ravel()], 1))
    w = torch.from_numpy((wy[:, None] * wx[None, :]).ravel())
    return pts, w


def _autograd_hessians(basis, theta, pts):
    """Hessians of u and v by differentiating the analytic Jacobian with autograd: (N, 2, 2, 2)."""
    c, a = _map(basis, theta)
    p = pts.clone().requires_grad_(True)
    _, J = evaluate(basis, c, a, p)
    H = torch.zeros(pts.shape[0], 2, 2, 2, dtype=torch.float64)  # [comp, d/dx_j, d/dx_k]
    for i in range(2):
        for j in range(2):
            (gr,) = torch.autograd.grad(J[0, :, i, j].sum(), p, retain_graph=True)
            H[:, i, j] = gr
    return H


@pytest.fixture(scope="module")
def setup():
    dom = Domain.from_shape(41, 61)
    basis = BSplineBasis(dom, (7, 6))
    return dom, basis


def test_feature_design_matches_evaluate(setup):
    dom, basis = setup
    th = _random_theta(basis, 0)
    pts = torch.rand(50, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(1)) \
        * torch.tensor(dom.extent, dtype=torch.float64)
    Phi, Dx, Dy = feature_design(basis, pts)
    assert Phi.shape == Dx.shape == Dy.shape == (50, basis.n + 3)
    v, J = evaluate(basis, *_map(basis, th), pts)
    t = th.numpy()
    np.testing.assert_allclose(Phi @ t, v[0].numpy(), atol=1e-13)
    np.testing.assert_allclose(Dx @ t, J[0, :, :, 0].numpy(), atol=1e-12)  # (u_x, v_x)
    np.testing.assert_allclose(Dy @ t, J[0, :, :, 1].numpy(), atol=1e-12)  # (u_y, v_y)


def test_biharmonic_form_vs_autograd_quadrature(setup):
    dom, basis = setup
    th = _random_theta(basis, 2)
    Q = biharmonic_form(basis)
    assert Q.shape == (basis.n + 3, basis.n + 3)
    assert abs(Q - Q.T).max() == 0.0
    assert np.abs(Q.toarray()[basis.n:]).max() == 0.0  # affine rows are zero
    # Gauss with 5 nodes on each knot span: exact for the piecewise polynomial integrand
    pts, w = _gauss_grid(dom, (basis.grid[0] - 3, basis.grid[1] - 3), 5)
    H = _autograd_hessians(basis, th, pts)
    direct = float((w * (H ** 2).sum(dim=(1, 2, 3))).sum())
    got = biharmonic_energy(th, Q)
    assert direct > 1.0
    assert got == pytest.approx(direct, rel=1e-10)
    # and a crude midpoint rule agrees to its own accuracy (checks the quadrature, not the code)
    xs = (torch.arange(120, dtype=torch.float64) + 0.5) * dom.extent[0] / 120
    ys = (torch.arange(80, dtype=torch.float64) + 0.5) * dom.extent[1] / 80
    gy, gx = torch.meshgrid(ys, xs, indexing="ij")
    mp = torch.stack([gx.reshape(-1), gy.reshape(-1)], 1)
    Hm = _autograd_hessians(basis, th, mp)
    mid = float((Hm ** 2).sum(dim=(1, 2, 3)).mean()) * dom.extent[0] * dom.extent[1]
    assert got == pytest.approx(mid, rel=2e-3)


def test_biharmonic_psd_and_affine_zero(setup):
    dom, basis = setup
    Q = biharmonic_form(basis)
    ev = np.linalg.eigvalsh(Q.toarray())
    assert ev.min() > -1e-9 * ev.max()
    # a pure affine theta
    th = torch.zeros(basis.n + 3, 2, dtype=torch.float64)
    th[basis.n:] = torch.tensor([[1.3, 0.2], [-0.4, 0.7], [0.1, 0.2]], dtype=torch.float64)
    assert biharmonic_energy(th, Q) == 0.0
    # B-spline coefficients at the Greville abscissae reproduce an affine map: Q c = 0
    gx, gy = basis.grid
    (dx, dy), (x0, y0) = basis.spacing, basis.origin
    ii, jj = np.meshgrid(np.arange(gx), np.arange(gy))
    nodes = np.stack([x0 + (ii.ravel() + 2) * dx, y0 + (jj.ravel() + 2) * dy], 1)  # k = j * gx + i
    A = np.array([[1.3, -0.4], [0.2, 0.7]])
    c = nodes @ A.T + np.array([0.1, 0.2])
    th2 = torch.zeros(basis.n + 3, 2, dtype=torch.float64)
    th2[: basis.n] = torch.from_numpy(c)
    # check the reproduction itself, then the energy
    pts = dom.grid(9, 7)
    v, _ = evaluate(basis, *_map(basis, th2), pts)
    np.testing.assert_allclose(v[0].numpy(), pts.numpy() @ A.T + np.array([0.1, 0.2]), atol=1e-12)
    scale = float(np.abs(Q.toarray()).sum() * np.abs(c).max() ** 2)
    assert biharmonic_energy(th2, Q) < 1e-13 * scale
    assert biharmonic_energy(_random_theta(basis, 3), Q) > 1e-3


def test_l2_form_vs_direct_quadrature(setup):
    dom, basis = setup
    th, th_hat = _random_theta(basis, 4), _random_theta(basis, 5)
    M0 = l2_form(basis, ridge=0.0)
    pts, w = _gauss_grid(dom, (basis.grid[0] - 3, basis.grid[1] - 3), 6)
    v1, _ = evaluate(basis, *_map(basis, th), pts, jacobian=False)
    v2, _ = evaluate(basis, *_map(basis, th_hat), pts, jacobian=False)
    direct = float((w * ((v1 - v2)[0] ** 2).sum(-1)).sum())
    dlt = (th - th_hat).numpy()
    got = float(np.einsum("ik,ik->", dlt, M0 @ dlt))
    assert got == pytest.approx(direct, rel=1e-10)
    # area: the constant feature integrates to |Omega|
    assert M0[basis.n + 2, basis.n + 2] == pytest.approx(dom.extent[0] * dom.extent[1], rel=1e-12)


def test_l2_form_ridge_makes_it_definite(setup):
    dom, basis = setup
    M0 = l2_form(basis, ridge=0.0).toarray()
    M = l2_form(basis).toarray()
    # B-splines reproduce affine maps: theta = (Greville affine coeffs, -affine) maps to f = 0
    gx, gy = basis.grid
    (dx, dy), (x0, y0) = basis.spacing, basis.origin
    ii, jj = np.meshgrid(np.arange(gx), np.arange(gy))
    nodes = np.stack([x0 + (ii.ravel() + 2) * dx, y0 + (jj.ravel() + 2) * dy], 1)
    z = np.concatenate([nodes[:, 0], [-1.0, 0.0, 0.0]])  # u = x - x = 0
    assert z @ M0 @ z < 1e-12 * (z @ z) * np.abs(M0).max()
    ev = np.linalg.eigvalsh(M)
    assert ev.min() > 0
    np.testing.assert_allclose(M - M0, 1e-9 * np.mean(np.diag(M0)) * np.eye(M.shape[0]), rtol=0, atol=1e-15)


def test_arap_energy_matches_similarity_parts(setup):
    dom, basis = setup
    th = _random_theta(basis, 6, scale=0.1)
    pts = spread_points(dom, 60)
    g = torch.Generator().manual_seed(7)
    ang = torch.rand(pts.shape[0], generator=g, dtype=torch.float64) * 6.28
    d = torch.stack([torch.cos(ang), torch.sin(ang)], 1)
    Dx, Dy = arap_terms(basis, pts)
    got = arap_energy(th, Dx, Dy, d)
    _, J = evaluate(basis, *_map(basis, th), pts)
    JS, JA = similarity_parts(J[0])
    direct = float((JA ** 2).sum() + ((JS - d) ** 2).sum())
    assert got == pytest.approx(direct, rel=1e-12)
    # (33) is half of (32) with Q the rotation of the frame: Q = [[d1, d2], [-d2, d1]]
    Qr = torch.stack([torch.stack([d[:, 0], d[:, 1]], -1), torch.stack([-d[:, 1], d[:, 0]], -1)], -2)
    assert got == pytest.approx(0.5 * float(((J[0] - Qr) ** 2).sum()), rel=1e-12)
    # identity map with frames (1, 0): zero energy
    ident = torch.zeros(basis.n + 3, 2, dtype=torch.float64)
    ident[basis.n, 0] = ident[basis.n + 1, 1] = 1.0
    assert arap_energy(ident, Dx, Dy) == pytest.approx(0.0, abs=1e-24)


def test_positional_energy(setup):
    dom, basis = setup
    th = _random_theta(basis, 8)
    g = torch.Generator().manual_seed(9)
    src = torch.rand(5, 2, generator=g, dtype=torch.float64) * 0.6
    dst = src + 0.1 * torch.randn(5, 2, generator=g, dtype=torch.float64)
    w = torch.tensor([1.0, 2.0, 0.5, 0.0, 3.0], dtype=torch.float64)
    v, _ = evaluate(basis, *_map(basis, th), src, jacobian=False)
    r = torch.linalg.vector_norm(v[0] - dst, dim=1)
    assert positional_energy(basis, th, src, dst) == pytest.approx(float(r.sum()), rel=1e-13)
    assert positional_energy(basis, th, src, dst, "quadratic", w) == pytest.approx(float((w * r ** 2).sum()), rel=1e-13)


def test_quadrature_integrates_area_and_mask():
    dom = Domain.from_shape(30, 50)
    basis = BSplineBasis(dom, 6)
    pts, w = quadrature(basis)
    assert float(w.sum()) == pytest.approx(dom.extent[0] * dom.extent[1], rel=1e-13)
    pts2, w2 = quadrature(basis, n_quad=10, order=2)
    assert pts2.shape[0] == 20 * 12 and float(w2.sum()) == pytest.approx(dom.extent[0] * dom.extent[1], rel=1e-13)
    mask = torch.zeros(30, 50, dtype=torch.bool)
    mask[:, :25] = True
    mdom = Domain.from_mask(mask)
    mb = BSplineBasis(mdom, 6)
    _, wm = quadrature(mb, n_quad=64)
    # left half of the pixel cells: [0, 24.5 px] of [0, 49 px] in x
    assert float(wm.sum()) == pytest.approx(24.5 / 49 * dom.extent[0] * dom.extent[1], rel=0.03)


def test_spread_points():
    dom = Domain.from_shape(50, 100)
    p = spread_points(dom, 100)
    assert 80 <= p.shape[0] <= 120
    assert bool(dom.contains(p).all())
    d = torch.cdist(p, p) + torch.eye(p.shape[0], dtype=torch.float64) * 10
    assert float(d.min(1).values.min()) > 0.05  # spread, not clustered
    mask = torch.zeros(40, 40, dtype=torch.bool)
    mask[5:35, 5:20] = True
    mdom = Domain.from_mask(mask)
    q = spread_points(mdom, 30)
    assert q.shape[0] == 30 and bool(mdom.contains(q).all())


def test_bad_inputs(setup):
    dom, basis = setup
    th = _random_theta(basis, 0)
    with pytest.raises(TypeError, match="basis"):
        feature_design("nope", torch.zeros(3, 2))
    with pytest.raises(TypeError, match="kind"):
        positional_energy(basis, th, torch.zeros(1, 2), torch.zeros(1, 2), kind=1)
    with pytest.raises(TypeError, match="n_quad"):
        biharmonic_form(basis, n_quad=2.5)
    with pytest.raises(TypeError, match="domain"):
        spread_points("domain", 10)
    with pytest.raises(ValueError, match="points"):
        feature_design(basis, torch.zeros(3, 3))
    with pytest.raises(ValueError, match="points"):
        feature_design(basis, torch.tensor([[0.1, float("nan")]]))
    with pytest.raises(ValueError, match="theta"):
        biharmonic_energy(th[:-1], biharmonic_form(basis))
    with pytest.raises(ValueError, match="ridge"):
        l2_form(basis, ridge=-1.0)
    with pytest.raises(ValueError, match="n_quad"):
        biharmonic_form(basis, n_quad=0)
    with pytest.raises(ValueError, match="kind"):
        positional_energy(basis, th, torch.zeros(1, 2), torch.zeros(1, 2), kind="l1")
    with pytest.raises(ValueError, match="dst"):
        positional_energy(basis, th, torch.zeros(2, 2), torch.zeros(1, 2))
    with pytest.raises(ValueError, match="weights"):
        positional_energy(basis, th, torch.zeros(2, 2), torch.zeros(2, 2), weights=[1.0, -1.0])
    Dx, Dy = arap_terms(basis, torch.rand(4, 2, dtype=torch.float64) * 0.5)
    with pytest.raises(ValueError, match="frames"):
        arap_energy(th, Dx, Dy, torch.zeros(3, 2))
    with pytest.raises(ValueError, match="count"):
        spread_points(dom, 0)


@pytest.mark.parametrize("shape,grid", [((64, 256), (6, 6)), ((100, 80), (7, 9)), ((48, 48), (11, 11))])
def test_separable_bspline_forms_equal_generic_quadrature(shape, grid, monkeypatch):
    """The tensor-product fast path gives the same biharmonic and L2 forms as 2D quadrature."""
    from torchppm import energies as E

    b = BSplineBasis(Domain.from_shape(*shape), grid)
    Qf, Mf = E.biharmonic_form(b), E.l2_form(b)
    monkeypatch.setattr(E, "_separable_grams", lambda *a, **k: None)
    Qg, Mg = E.biharmonic_form(b), E.l2_form(b)
    assert abs(Qf - Qg).max() <= 1e-12 * abs(Qg).max()
    assert abs(Mf - Mg).max() <= 1e-12 * abs(Mg).max()
    assert Qf.shape == Qg.shape == (b.n + 3, b.n + 3)
