"""Tests of torchppm.certificate: moduli, bounds, strategies, dense certification, injectivity."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from torchppm import BSplineBasis, Domain, PlanarMap
from torchppm.bases.gaussian import GaussianBasis
from torchppm.bases.tps import TPSBasis
from torchppm.certificate import (
    Certificate,
    Modulus,
    bspline_cell_lipschitz,
    certify,
    certify_adaptive,
    conf_bound,
    iso_bound,
    local_modulus,
    omega_paper,
    paper_modulus,
    strategy1,
    strategy2,
    strategy3,
)
from torchppm.certificate.grid import LocalField, build_grid, cells_for_grid
from torchppm.certificate.injectivity import boundary_touching_bspline, segment_distance
from torchppm.certificate.scan import scan
from torchppm.distortion import conformal, isometric, singular_values


# ---------------------------------------------------------------------------- helpers
def _greville(basis: BSplineBasis) -> torch.Tensor:
    """``(n, 2)`` Greville abscissae: ``sum_i g_i f_i(x) = x`` on the domain."""
    gx, gy = basis.grid
    dx, dy = basis.spacing
    ox, oy = basis.origin
    X = ox + (torch.arange(gx, dtype=torch.float64) + 2.0) * dx
    Y = oy + (torch.arange(gy, dtype=torch.float64) + 2.0) * dy
    yy, xx = torch.meshgrid(Y, X, indexing="ij")
    return torch.stack([xx.reshape(-1), yy.reshape(-1)], -1)


def _smooth_coeffs(basis: BSplineBasis, amp: float, seed: int, batch: int = 1) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return amp * torch.randn(batch, basis.n, 2, generator=g, dtype=torch.float64)


def _jac_grad(basis, coeffs, pts):
    """grad u and grad v at pts: (N, 2) each, from the basis gradients."""
    G = basis.gradients(pts)  # (N, n, 2)
    gu = torch.einsum("nkj,k->nj", G, coeffs[:, 0])
    gv = torch.einsum("nkj,k->nj", G, coeffs[:, 1])
    return gu, gv


@pytest.fixture(scope="module")
def dom():
    return Domain.from_shape(97, 129)


@pytest.fixture(scope="module")
def bs(dom):
    return BSplineBasis(dom, (9, 7))


# ---------------------------------------------------------------------------- Modulus
def test_modulus_linear_and_inverse():
    m = Modulus.linear(4.0)
    assert m(0.25) == pytest.approx(1.0, rel=1e-15)
    assert m.inverse(2.0) == pytest.approx(0.5, rel=1e-15)
    z = Modulus.linear(0.0)
    assert z.is_zero and z(1.0) == 0.0 and z.inverse(1.0) == math.inf


def test_modulus_bisection_tps_like():
    f = lambda t: t * (5.8 + 5 * abs(math.log(t)))  # Table 1, TPS, valid for t <= 0.29
    m = Modulus(f, 1 / (1.25 * math.e))
    for y in (1e-4, 1e-2, 0.5):
        t = m.inverse(y)
        assert f(t) <= y
        assert f(t * (1 + 1e-12)) == pytest.approx(y, rel=1e-9)
    assert m(0.3) == math.inf
    assert m.inverse(100.0) == pytest.approx(1 / (1.25 * math.e))


# ---------------------------------------------------------------------------- omega (eq. 9)
def test_omega_paper_formula_and_affine_zero(bs):
    c = _smooth_coeffs(bs, 0.01, 1, batch=2)
    t = torch.tensor([0.0, 0.01, 0.1])
    w = omega_paper(bs, c, t)
    norm = c.abs().sum(1).amax(-1)
    expect = 2 * norm[:, None] * 4.0 / (3 * bs.knot_spacing ** 2) * t[None]
    torch.testing.assert_close(w, expect, rtol=1e-14, atol=0)
    assert torch.all(omega_paper(bs, torch.zeros(bs.n, 2), 0.3) == 0)
    # a B-spline representation of an affine map still has the paper modulus > 0 (|||c||| > 0)
    g = _greville(bs)
    assert float(omega_paper(bs, g, 0.01)) > 1.0


def test_lemma2_paper_modulus_random_pairs(bs):
    """|Sigma(x) - Sigma(y)| <= omega(|x - y|) and the same for sigma, with omega of eq. (9)."""
    c = _smooth_coeffs(bs, 0.02, 2)
    m = PlanarMap(bs, c).requires_grad_(False)
    g = torch.Generator().manual_seed(3)
    xm, ym = bs.domain.extent
    x = torch.rand(4000, 2, generator=g, dtype=torch.float64) * torch.tensor([xm, ym])
    y = (x + 0.05 * torch.randn(4000, 2, generator=g, dtype=torch.float64)).clamp(min=0)
    y = torch.minimum(y, torch.tensor([xm, ym]))
    Jx, Jy = m.jacobian(x), m.jacobian(y)
    sx, Sx = torch.linalg.svdvals(Jx).unbind(-1)[::-1]
    sy, Sy = torch.linalg.svdvals(Jy).unbind(-1)[::-1]
    w = omega_paper(bs, c, (x - y).norm(dim=-1))[0]
    assert torch.all((Sx - Sy).abs() <= w + 1e-12)
    assert torch.all((sx - sy).abs() <= w + 1e-12)
    # gradient modulus of eq. (8): |grad u(x) - grad u(y)| <= sum |c^1| omega_gradF
    gux, gvx = _jac_grad(bs, c[0], x)
    guy, gvy = _jac_grad(bs, c[0], y)
    wF = bs.grad_modulus((x - y).norm(dim=-1))
    assert torch.all((gux - guy).norm(dim=-1) <= c[0, :, 0].abs().sum() * wF + 1e-12)
    assert torch.all((gvx - gvy).norm(dim=-1) <= c[0, :, 1].abs().sum() * wF + 1e-12)


def test_lemma2_gaussian_random_pairs(dom):
    gb = GaussianBasis(dom, grid=(4, 3))
    c = _smooth_coeffs(gb, 0.01, 4)
    m = PlanarMap(gb, c).requires_grad_(False)
    g = torch.Generator().manual_seed(5)
    x = torch.rand(3000, 2, generator=g, dtype=torch.float64) * torch.tensor(dom.extent)
    y = x + 0.1 * torch.randn(3000, 2, generator=g, dtype=torch.float64)
    sx, Sx = singular_values(m.jacobian(x))
    sy, Sy = singular_values(m.jacobian(y))
    w = omega_paper(gb, c, (x - y).norm(dim=-1))[0]
    ratio = torch.maximum((Sx - Sy).abs(), (sx - sy).abs()) / w
    assert float(ratio.max()) <= 1.0
    assert float(ratio.max()) > 1e-3  # the bound is not vacuous


# ---------------------------------------------------------------------------- local B-spline bound
def _cell_pairs(cells, basis, n, gen, pad=0):
    """Random pairs of points inside random knot cells: (x, y, q, p)."""
    Ky, Kx = cells.Lu.shape[1:]
    q = torch.randint(0, Ky, (n,), generator=gen)
    p = torch.randint(0, Kx, (n,), generator=gen)
    lo = torch.stack([cells.x_left + p * cells.dx, cells.y_top + q * cells.dy], -1).double()
    size = torch.tensor([cells.dx, cells.dy], dtype=torch.float64)
    x = lo + torch.rand(n, 2, generator=gen, dtype=torch.float64) * size
    y = lo + torch.rand(n, 2, generator=gen, dtype=torch.float64) * size
    return x, y, q, p


@pytest.mark.parametrize("kind", ["smooth", "spike", "rough"])
def test_local_bound_is_safe(bs, kind):
    """|grad u(x) - grad u(y)| <= L_cell |x - y| for x, y in the same knot cell (incl. padded cells)."""
    gen = torch.Generator().manual_seed(11)
    if kind == "smooth":
        c = _smooth_coeffs(bs, 0.02, 7)[0] + 0.3 * _greville(bs) ** 2
    elif kind == "spike":
        c = torch.zeros(bs.n, 2, dtype=torch.float64)
        c[3 * bs.grid[0] + 4, 0] = 1.0
        c[2 * bs.grid[0] + 2, 1] = -0.7
    else:
        c = torch.randn(bs.n, 2, generator=gen, dtype=torch.float64)
    cells = bspline_cell_lipschitz(bs, c, pad=1)
    x, y, q, p = _cell_pairs(cells, bs, 6000, gen)
    gux, gvx = _jac_grad(bs, c, x)
    guy, gvy = _jac_grad(bs, c, y)
    d = (x - y).norm(dim=-1)
    Lu, Lv = cells.Lu[0, q, p], cells.Lv[0, q, p]
    assert torch.all((gux - guy).norm(dim=-1) <= Lu * d * (1 + 1e-9) + 1e-13)
    assert torch.all((gvx - gvy).norm(dim=-1) <= Lv * d * (1 + 1e-9) + 1e-13)
    # Hessian norms at random points of the cells never exceed the bound, and come close to it
    H = bs.hessians(x)  # (N, n, 2, 2)
    Hu = torch.linalg.matrix_norm(torch.einsum("nkij,k->nij", H, c[:, 0]), ord=2)
    assert torch.all(Hu <= Lu * (1 + 1e-9) + 1e-13)
    assert float((Hu / Lu)[Lu > 0].max()) > 0.3
    assert bool((Lu == 0).any()) == (kind == "spike")  # a spike leaves far cells at exactly 0


def test_local_bound_zero_for_affine_coefficients(bs):
    A = torch.tensor([[1.3, -0.4], [0.2, 0.8]], dtype=torch.float64)
    c = _greville(bs) @ A.T + torch.tensor([0.1, -0.2], dtype=torch.float64)
    cells = bspline_cell_lipschitz(bs, c)
    assert float(cells.total.max()) < 1e-12
    assert local_modulus(bs, c)[0](0.1) < 1e-13
    assert paper_modulus(bs, c)[0](0.1) > 1.0


def test_local_bound_never_exceeds_paper(bs):
    for seed in range(3):
        c = _smooth_coeffs(bs, 0.05, 20 + seed)
        L_loc = float(local_modulus(bs, c)[0](1.0))
        L_pap = float(paper_modulus(bs, c)[0](1.0))
        assert L_loc <= L_pap
        assert L_loc < 0.5 * L_pap  # dense coefficients: the local bound is much smaller
    c = torch.zeros(bs.n, 2, dtype=torch.float64)
    c[30, 0] = 1.0  # a single function: the window form of eq. (8) keeps local <= paper
    assert local_modulus(bs, c)[0](1.0) <= paper_modulus(bs, c)[0](1.0) * (1 + 1e-12)


def test_lemma2_local_form_pairs_in_cells(bs):
    """Sigma and sigma are (Lu + Lv)-Lipschitz on each cell (Lemma 2 with separate moduli)."""
    c = _smooth_coeffs(bs, 0.03, 8)
    m = PlanarMap(bs, c).requires_grad_(False)
    cells = bspline_cell_lipschitz(bs, c)
    gen = torch.Generator().manual_seed(9)
    x, y, q, p = _cell_pairs(cells, bs, 5000, gen)
    sx, Sx = singular_values(m.jacobian(x))
    sy, Sy = singular_values(m.jacobian(y))
    L = cells.total[0, q, p] * (x - y).norm(dim=-1)
    assert torch.all((Sx - Sy).abs() <= L + 1e-13)
    assert torch.all((sx - sy).abs() <= L + 1e-13)


# ---------------------------------------------------------------------------- bounds and strategies
def test_iso_conf_bounds_numbers():
    assert iso_bound(2.0, 0.5, 0.1) == pytest.approx(max(2.1, 1 / 0.4))
    assert iso_bound(2.0, 0.5, 0.5) is None
    assert conf_bound(2.0, 0.5, 0.1) == pytest.approx(2.0 * 0.6 / 0.4)
    assert conf_bound(2.0, 0.5, 0.5) is None
    assert iso_bound(1.5, 1.5, 0.0) == 1.5


@pytest.mark.parametrize("kind", ["iso", "conf"])
@pytest.mark.parametrize("mod", ["linear", "tps"])
def test_strategies_round_trip(kind, mod):
    omega = Modulus.linear(37.0) if mod == "linear" else Modulus(
        lambda t: 3.0 * t * (5.8 + 5 * abs(math.log(t))), 0.29)
    delta = 0.4 if kind == "conf" else None
    K, Kmax = 2.0, 2.6
    h = strategy2(K, Kmax, omega, kind, delta)
    assert h.ok and 0 < h.value < 0.29
    back = strategy1(K, h.value, omega, kind, delta)
    assert back.value <= Kmax * (1 + 1e-12)
    assert back.value == pytest.approx(Kmax, rel=1e-9)
    k3 = strategy3(Kmax, h.value, omega, kind, delta)
    assert k3.value == pytest.approx(K, rel=1e-9)
    h_small = 0.3 * h.value
    k3 = strategy3(Kmax, h_small, omega, kind, delta)
    assert k3.value > K
    assert strategy1(k3.value, h_small, omega, kind, delta).value == pytest.approx(Kmax, rel=1e-12)


def test_strategy_formulas_exact():
    w = Modulus.linear(10.0)
    r = strategy1(2.0, 0.01, w)  # eq. (11): max(2 + 0.1, 1/(0.5 - 0.1))
    assert r.value == pytest.approx(2.5) and r.omega_h == pytest.approx(0.1)
    r = strategy2(2.0, 3.0, w)  # eq. (14): min(1, 1/2 - 1/3) / 10
    assert r.value == pytest.approx((0.5 - 1 / 3) / 10)
    r = strategy2(2.0, 3.0, w, "conf", delta=0.5)  # eq. (15): 0.5 * 1/5 / 10
    assert r.value == pytest.approx(0.01)
    r = strategy3(3.0, 0.01, w)  # eq. (16): min(2.9, 1/(1/3 + 0.1))
    assert r.value == pytest.approx(min(2.9, 1 / (1 / 3 + 0.1)))
    r = strategy3(3.0, 0.01, w, "conf", delta=0.5)  # eq. (17)
    assert r.value == pytest.approx(3.0 * 0.4 / 0.6)


def test_cannot_certify_returns_none_with_reason():
    w = Modulus.linear(10.0)
    r = strategy1(2.0, 0.05, w)  # 1/K = 0.5 <= omega(h) = 0.5
    assert r.value is None and "omega" in r.reason
    r = strategy1(2.0, 0.05, w, "conf", delta=0.4)  # delta <= omega(h)
    assert r.value is None and "delta" in r.reason
    r = strategy2(2.0, 2.0, w)
    assert r.value is None and "K_max" in r.reason
    r = strategy3(1.2, 0.05, w)  # K would be < 1
    assert r.value is None and r.reason
    r = strategy3(3.0, 0.05, w, "conf", delta=0.3)
    assert r.value is None and "delta" in r.reason
    tps = Modulus(lambda t: t * (5.8 + 5 * abs(math.log(t))), 0.29)
    r = strategy1(2.0, 0.3, tps)
    assert r.value is None and "validity" in r.reason


def test_bad_inputs_raise():
    w = Modulus.linear(1.0)
    for bad in (0.5, -1, float("nan")):
        with pytest.raises(ValueError, match="K"):
            strategy1(bad, 0.1, w)
    for bad in ("x", True):
        with pytest.raises(TypeError, match="K"):
            strategy1(bad, 0.1, w)
    for bad in (0.0, -0.1, float("nan")):
        with pytest.raises(ValueError, match="h"):
            strategy1(2.0, bad, w)
    with pytest.raises(TypeError, match="h"):
        strategy1(2.0, "h", w)
    with pytest.raises(ValueError, match="delta"):
        strategy1(2.0, 0.1, w, "conf")
    with pytest.raises(ValueError, match="delta"):
        strategy1(2.0, 0.1, w, "conf", delta=0.0)
    with pytest.raises(ValueError, match="kind"):
        strategy1(2.0, 0.1, w, "angle")
    with pytest.raises(ValueError, match="omega"):
        strategy1(2.0, 0.1, "fast")
    with pytest.raises(ValueError, match="omega_h"):
        iso_bound(2.0, 0.5, -1.0)
    with pytest.raises(ValueError, match="sigma_min"):
        iso_bound(1.0, 2.0, 0.1)
    with pytest.raises(ValueError, match="delta"):
        conf_bound(2.0, -0.1, 0.1)


def test_certify_bad_inputs(bs):
    m = PlanarMap(bs)
    with pytest.raises(TypeError, match="pmap"):
        certify("map")
    with pytest.raises(TypeError, match="method"):
        certify(m, method=1)
    with pytest.raises(TypeError, match="max_points"):
        certify(m, max_points=1e6)
    with pytest.raises(TypeError, match="boundary"):
        certify(m, boundary=1)
    with pytest.raises(TypeError, match="domain"):
        certify(m, domain="mask")
    with pytest.raises(ValueError, match="K"):
        certify(m, K=0.9)
    with pytest.raises(ValueError, match="delta"):
        certify(m, kind="conf", delta=0.0)
    with pytest.raises(ValueError, match="h"):
        certify(m, h=-1e-3)
    with pytest.raises(ValueError, match="kind"):
        certify(m, kind="area")
    with pytest.raises(ValueError, match="method"):
        certify(m, method="fast")
    with pytest.raises(ValueError, match="max_points"):
        certify(m, max_points=0)
    with pytest.raises(ValueError, match="h"):
        certify(m, h=1e-5, max_points=10_000)
    with pytest.raises(ValueError, match="domain"):
        certify(m, domain=Domain.from_shape(10, 10))
    with pytest.raises(ValueError, match="coeffs"):
        omega_paper(bs, torch.zeros(3, 2), 0.1)
    with pytest.raises(ValueError, match="t"):
        omega_paper(bs, torch.zeros(bs.n, 2), -0.1)


# ---------------------------------------------------------------------------- certify
def test_grid_mirrors_collocation_grid(dom):
    for step in (0.05, 0.0123):
        g = build_grid(dom, step, torch.device("cpu"))
        cg = dom.collocation_grid(spacing=step)
        assert g.shape == cg.shape and g.h == pytest.approx(cg.fill_distance, rel=1e-15)
        torch.testing.assert_close(g.xs, cg.xs)
        torch.testing.assert_close(g.ys, cg.ys)


@pytest.mark.parametrize("masked", [False, True])
def test_fast_bspline_path_matches_generic(dom, masked):
    """The single-product B-spline tiles give the same reductions as ``basis.iter_grid_planes``."""
    d = dom
    if masked:
        yy, xx = np.mgrid[0:dom.height, 0:dom.width]
        d = Domain.from_mask((xx - 60) ** 2 + (yy - 50) ** 2 <= 45 ** 2)
    b = BSplineBasis(d, (9, 7))
    c = _smooth_coeffs(b, 0.01, 30, batch=2)
    A = torch.tensor([[[1.1, 0.2, 0.3], [-0.1, 0.9, 0.1]], [[0.8, -0.3, 0.0], [0.25, 1.2, 0.0]]],
                     dtype=torch.float64)
    grid = build_grid(d, 0.013, torch.device("cpu"))
    field = LocalField(cells_for_grid(b, c, grid), grid)
    fast = scan(b, c, A, grid, "conf", field, fast=True)
    slow = scan(b, c, A, grid, "conf", field, fast=False)
    for k, v in vars(fast).items():
        torch.testing.assert_close(v, getattr(slow, k), rtol=1e-12, atol=1e-13)
    assert bool(torch.isfinite(fast.confloc).all())


def test_measured_extremes_match_svdvals(bs):
    c = _smooth_coeffs(bs, 0.01, 12)
    A = torch.tensor([[1.1, 0.2, 0.0], [-0.1, 0.9, 0.1]], dtype=torch.float64)
    m = PlanarMap(bs, c, A).requires_grad_(False)
    h = 0.011
    for kind in ("iso", "conf"):
        cert = certify(m, K=2.0, kind=kind, h=h)
        g = build_grid(bs.domain, h * math.sqrt(2), torch.device("cpu"))
        gy, gx = torch.meshgrid(g.ys, g.xs, indexing="ij")
        J = m.jacobian(torch.stack([gx.reshape(-1), gy.reshape(-1)], -1))
        sv = torch.linalg.svdvals(J)
        assert cert.max_Sigma_on_points == pytest.approx(float(sv[:, 0].max()), rel=1e-12)
        assert cert.min_sigma_on_points == pytest.approx(float(sv[:, 1].min()), rel=1e-12)
        assert cert.min_det_on_points == pytest.approx(float(torch.linalg.det(J).min()), rel=1e-11)
        D = isometric(J) if kind == "iso" else conformal(J)
        assert cert.max_distortion_on_points == pytest.approx(float(D.max()), rel=1e-12)
        assert cert.points_evaluated == J.shape[0] and cert.grid_shape == g.shape


@pytest.mark.parametrize("method", ["local", "paper"])
def test_certificate_bounds_hold_off_grid(bs, method):
    """k_max really bounds the distortion at random points between the collocation points."""
    c = _smooth_coeffs(bs, 0.008, 13)
    m = PlanarMap(bs, c).requires_grad_(False)
    cert = certify(m, K=2.0, method=method, h=0.004)
    assert cert.certified and cert.locally_injective
    gen = torch.Generator().manual_seed(14)
    x = torch.rand(20000, 2, generator=gen, dtype=torch.float64) * torch.tensor(bs.domain.extent)
    J = m.jacobian(x)
    s, S = singular_values(J)
    assert float(isometric(J).max()) <= cert.k_max
    assert float(s.min()) >= cert.sigma_lower and float(S.max()) <= cert.Sigma_upper
    assert cert.k_max >= cert.max_distortion_on_points
    if method == "local":
        assert cert.k_max_paper is None or cert.k_max <= cert.k_max_paper


def test_local_tighter_than_paper_same_grid(bs):
    c = _smooth_coeffs(bs, 0.005, 15)
    m = PlanarMap(bs, c)
    loc = certify(m, h=0.002, method="local", boundary=False)
    pap = certify(m, h=0.002, method="paper", boundary=False)
    assert loc.k_max < pap.k_max
    assert loc.omega_h < 0.5 * pap.omega_h
    assert pap.k_max == pytest.approx(loc.k_max_paper, rel=1e-15)
    assert pap.max_distortion_on_points == loc.max_distortion_on_points


@pytest.mark.parametrize("kind", ["iso", "conf"])
def test_affine_map_certifies_with_its_own_distortion(bs, kind):
    A = torch.tensor([[1.3, -0.4, 0.05], [0.2, 0.8, -0.1]], dtype=torch.float64)
    J = A[:, :2].unsqueeze(0)
    own = float(isometric(J) if kind == "iso" else conformal(J))
    # (1) affine part only: omega = 0 for both methods
    m = PlanarMap(bs, affine=A)
    for method in ("paper", "local"):
        cert = certify(m, kind=kind, method=method, h=0.02)
        assert cert.omega_h == 0.0
        assert cert.k_max == pytest.approx(own, rel=1e-10)
        assert cert.globally_injective is True and "affine" in cert.injectivity_reason
    # (2) the same map from B-spline coefficients reproducing A x + b: local omega ~ 0, paper not
    c = _greville(bs) @ A[:, :2].T + A[:, 2] - _greville(bs)
    m2 = PlanarMap(bs, c)
    loc = certify(m2, kind=kind, method="local", h=0.02)
    pap = certify(m2, kind=kind, method="paper", h=0.02)
    assert loc.max_distortion_on_points == pytest.approx(own, rel=1e-12)
    assert loc.omega_h < 1e-12
    assert loc.k_max == pytest.approx(own, rel=1e-9)
    assert pap.k_max is None or pap.k_max > own * 1.01
    assert loc.globally_injective is True  # boundary curve certificate


def test_identity_auto_grid():
    dom = Domain.from_shape(64, 64)
    cert = certify(PlanarMap(BSplineBasis(dom, 8)))
    assert cert.k_max == pytest.approx(1.0, abs=1e-10)
    assert cert.grid_shape == (65, 65)
    assert cert.globally_injective is True


def _folded_map(basis: BSplineBasis) -> PlanarMap:
    """u = x - a bump(x): u_x < 0 in the middle column band, a fold."""
    gx, gy = basis.grid
    c = torch.zeros(gy, gx, 2, dtype=torch.float64)
    c[:, gx // 2, 0] = 0.6 * basis.spacing[0] * 3  # a column of big x-displacements
    return PlanarMap(basis, c.reshape(-1, 2)).requires_grad_(False)


@pytest.mark.parametrize("method", ["local", "paper"])
def test_folded_map_never_certified(bs, method):
    m = _folded_map(bs)
    J = m.jacobian(bs.domain.grid(60, 50))
    assert float(torch.linalg.det(J).min()) < 0 < float(torch.linalg.det(J).max())
    for h in (0.02, 0.003):
        cert = certify(m, method=method, h=h)
        assert cert.k_max is None and not cert.certified
        assert cert.locally_injective is False
        assert cert.globally_injective is False and "fold" in cert.injectivity_reason
        assert "det J <= 0" in cert.reason
        assert cert.max_distortion_on_points == math.inf


def test_coarse_grid_cannot_certify(bs):
    c = _smooth_coeffs(bs, 0.03, 16)
    m = PlanarMap(bs, c)
    cert = certify(m, method="paper", h=0.03)
    assert cert.k_max is None and cert.locally_injective is False
    assert "omega(h)" in cert.reason and cert.sigma_lower <= 0
    assert cert.globally_injective is None
    cconf = certify(m, method="paper", kind="conf", h=0.03)
    assert cconf.k_max is None and ("omega(h)" in cconf.reason)


def test_conf_given_delta_only_loosens(bs):
    c = _smooth_coeffs(bs, 0.005, 17)
    m = PlanarMap(bs, c)
    a = certify(m, kind="conf", method="paper", h=0.002, boundary=False)
    b = certify(m, kind="conf", method="paper", h=0.002, delta=0.5 * a.min_sigma_on_points, boundary=False)
    big = certify(m, kind="conf", method="paper", h=0.002, delta=10.0, boundary=False)
    assert b.k_max > a.k_max
    assert big.k_max == pytest.approx(a.k_max, rel=1e-15)
    Kz, d, w = a.max_distortion_on_points, a.min_sigma_on_points, a.omega_h
    assert a.k_max == pytest.approx(Kz * (d + w) / (d - w), rel=1e-9)  # eq. (13)


def test_batched_maps_match_individual(bs):
    c = _smooth_coeffs(bs, 0.006, 18, batch=2)
    certs = certify(PlanarMap(bs, c), h=0.003)
    assert isinstance(certs, list) and len(certs) == 2
    for b in range(2):
        one = certify(PlanarMap(bs, c[b:b + 1]), h=0.003)
        assert certs[b].batch_index == b and certs[b].batch_size == 2
        assert certs[b].k_max == pytest.approx(one.k_max, rel=1e-14)
        assert certs[b].min_sigma_on_points == pytest.approx(one.min_sigma_on_points, rel=1e-14)


def test_batch_chunks_match(bs, monkeypatch):
    import torchppm.certificate.certifier as tc  # the module that reads BATCH_ELEMS

    c = _smooth_coeffs(bs, 0.006, 32, batch=3)
    whole = certify(PlanarMap(bs, c), h=0.004, boundary=False)
    monkeypatch.setattr(tc, "BATCH_ELEMS", 1)  # one map per chunk
    chunked = certify(PlanarMap(bs, c), h=0.004, boundary=False)
    for a, b in zip(whole, chunked):
        assert a.k_max == b.k_max and a.min_det_on_points == b.min_det_on_points


def test_masked_domain(dom):
    yy, xx = np.mgrid[0:dom.height, 0:dom.width]
    mask = (xx - 64) ** 2 / 50 ** 2 + (yy - 48) ** 2 / 35 ** 2 <= 1.0
    mdom = Domain.from_mask(mask)
    bsm = BSplineBasis(mdom, (12, 10))
    touch = boundary_touching_bspline(bsm, mdom)
    assert 0 < int(touch.sum()) < bsm.n
    gen = torch.Generator().manual_seed(19)
    c = 0.004 * torch.randn(bsm.n, 2, generator=gen, dtype=torch.float64)
    c[touch] = 0.0  # identity on the boundary: global injectivity is provable
    m = PlanarMap(bsm, c).requires_grad_(False)
    cert = certify(m, h=0.004)
    cg = mdom.collocation_grid(spacing=0.004 * math.sqrt(2))
    assert cert.points_evaluated == len(cg) and cert.grid_shape == cg.shape
    J = m.jacobian(cg.points)
    assert cert.min_sigma_on_points == pytest.approx(float(torch.linalg.svdvals(J)[:, 1].min()), rel=1e-12)
    assert cert.certified and cert.globally_injective is True
    # the boundary values really are the identity
    bnd_px = np.argwhere(mask & ~np.roll(mask, 1, 0))[:50]
    pts = torch.tensor(bnd_px[:, ::-1].copy(), dtype=torch.float64) / mdom.scale
    pts = pts - torch.tensor([0.0, 0.5]) / mdom.scale  # the top edge of boundary pixels
    torch.testing.assert_close(m(pts), pts, rtol=0, atol=1e-15)
    c2 = c.clone()
    c2[touch] = 1e-4
    cert2 = certify(PlanarMap(bsm, c2), h=0.004)
    assert cert2.locally_injective and cert2.globally_injective is None
    assert "masked" in cert2.injectivity_reason


def test_rectangle_interior_coefficients_affine_boundary(bs):
    """Coefficients only on functions vanishing on the boundary: f = A x + b there, proven exactly."""
    gx, gy = bs.grid
    c = torch.zeros(gy, gx, 2, dtype=torch.float64)
    gen = torch.Generator().manual_seed(31)
    c[3:gy - 3, 3:gx - 3] = 0.01 * torch.randn(gy - 6, gx - 6, 2, generator=gen, dtype=torch.float64)
    A = torch.tensor([[1.1, 0.1, 0.2], [0.0, 0.95, -0.1]], dtype=torch.float64)
    m = PlanarMap(bs, c.reshape(-1, 2), A).requires_grad_(False)
    cert = certify(m, h=0.004)
    assert cert.certified and cert.globally_injective is True and "affine" in cert.injectivity_reason
    xm, ym = bs.domain.extent
    t = torch.linspace(0, 1, 101, dtype=torch.float64)
    edge = torch.cat([torch.stack([t * xm, 0 * t], -1), torch.stack([t * xm, 0 * t + ym], -1),
                      torch.stack([0 * t, t * ym], -1), torch.stack([0 * t + xm, t * ym], -1)])
    torch.testing.assert_close(m(edge), edge @ A[:, :2].T + A[:, 2], rtol=0, atol=1e-15)
    c[2, 4, 0] = 1e-6  # one boundary-touching coefficient: the exact test no longer applies
    cert2 = certify(PlanarMap(bs, c.reshape(-1, 2), A), h=0.004)
    assert cert2.globally_injective is True and "simple closed curve" in cert2.injectivity_reason


def _arc_map(basis: BSplineBasis, turns: float) -> PlanarMap:
    """Control points of the bar bent along a circular arc of total angle 2 pi turns."""
    xm, ym = basis.domain.extent
    g = _greville(basis)
    phi = 2 * math.pi * turns / xm
    R = 1.0 / phi * 1.0
    th = (g[:, 0] - 0.5 * xm) * phi
    rad = R + 0.5 * ym - g[:, 1]
    P = torch.stack([0.5 * xm + rad * torch.sin(th), R + 0.5 * ym - rad * torch.cos(th)], -1)
    return PlanarMap(basis, P - g).requires_grad_(False)


def test_boundary_curve_certificate_detects_overlap():
    dom = Domain.from_shape(33, 257)  # an 8:1 bar
    basis = BSplineBasis(dom, (40, 6))
    ok = _arc_map(basis, 0.25)
    cert = certify(ok, h=0.001)
    assert cert.locally_injective and cert.globally_injective is True
    assert "simple closed curve" in cert.injectivity_reason
    over = _arc_map(basis, 1.15)  # wraps around more than once: locally injective, overlapping
    c2 = certify(over, h=0.001)
    assert c2.locally_injective
    x = torch.tensor([[0.02, 0.06], [0.02 + 1.0 / 1.15, 0.06]], dtype=torch.float64)
    y = over(x)
    assert float((y[0] - y[1]).norm()) < 0.05  # the two ends land on top of each other
    assert c2.globally_injective is None and c2.boundary_injective is None


def test_segment_distance():
    p0 = np.array([[0.0, 0.0], [0.0, 0.0], [0.0, 0.0]])
    p1 = np.array([[1.0, 0.0], [1.0, 0.0], [1.0, 1.0]])
    q0 = np.array([[0.0, 1.0], [2.0, 0.5], [0.0, 1.0]])
    q1 = np.array([[1.0, 1.0], [3.0, 0.5], [1.0, 0.0]])
    np.testing.assert_allclose(segment_distance(p0, p1, q0, q1), [1.0, math.hypot(1.0, 0.5), 0.0])


def test_gaussian_with_free_centres_falls_back_to_paper(dom):
    lattice = GaussianBasis(dom, grid=(4, 3))
    gb = GaussianBasis(dom, centers=lattice.centers + 0.01, width=lattice.width)   # off the lattice
    c = _smooth_coeffs(gb, 0.003, 21)
    m = PlanarMap(gb, c)
    cert = certify(m, h=0.003)
    assert cert.method.startswith("paper (fallback")
    on = certify(PlanarMap(lattice, c), h=0.003)
    assert on.method == "local" and on.k_max <= on.k_max_paper   # the lattice has the local bound
    w = float(omega_paper(gb, c, cert.fill_distance))
    assert cert.omega_h == pytest.approx(w, rel=1e-14)
    assert cert.k_max == pytest.approx(iso_bound(cert.max_Sigma_on_points, cert.min_sigma_on_points,
                                                 w + 1e-12 * cert.max_Sigma_on_points), rel=1e-12)


def test_tps_lemma2_and_certificate():
    dom = Domain.from_shape(64, 64)
    tb = TPSBasis(dom, grid=(3, 3))
    c = _smooth_coeffs(tb, 0.003, 24)
    m = PlanarMap(tb, c).requires_grad_(False)
    g = torch.Generator().manual_seed(25)
    x = torch.rand(3000, 2, generator=g, dtype=torch.float64)
    y = x + 0.08 * torch.randn(3000, 2, generator=g, dtype=torch.float64)
    d = (x - y).norm(dim=-1)
    keep = d <= tb.modulus_range
    sx, Sx = singular_values(m.jacobian(x[keep]))
    sy, Sy = singular_values(m.jacobian(y[keep]))
    w = omega_paper(tb, c, d[keep])[0]
    assert torch.all((Sx - Sy).abs() <= w) and torch.all((sx - sy).abs() <= w)
    assert omega_paper(tb, c, 0.3)[0] == math.inf  # beyond 1/(1.25 e): no bound
    # strategy 2 inverts the TPS modulus by bisection: omega(h) reaches the target
    mod = paper_modulus(tb, c)[0]
    r = strategy2(1.5, 1.55, mod)
    assert r.value < tb.modulus_range
    assert mod(r.value) == pytest.approx(min(0.05, 1 / 1.5 - 1 / 1.55), rel=1e-9)
    r = strategy2(1.5, 3.0, mod)  # the target exceeds omega(t_max): h is capped at the range
    assert r.value == pytest.approx(tb.modulus_range, rel=1e-15)
    cert = certify(m, K=1.5)
    assert cert.method.startswith("paper (fallback") and cert.certified
    J = m.jacobian(x)
    assert float(isometric(J).max()) <= cert.k_max
    far = certify(m, h=0.71)  # a 2 x 2 grid: h beyond the modulus' validity range
    assert far.k_max is None and "validity" in far.reason


def test_as_dict_and_summary(bs):
    cert = certify(_folded_map(bs), h=0.01)
    d = cert.as_dict()
    json.dumps(d, allow_nan=False)
    # one JSON rule (torchppm._json): non-finite floats are null
    assert d["max_distortion_on_points"] is None and d["k_max"] is None and d["certified"] is False
    assert d["grid_shape"] == list(cert.grid_shape) and d["min_det_on_points"] < 0
    good = certify(PlanarMap(bs, _smooth_coeffs(bs, 0.002, 22)), h=0.004)
    s = good.summary()
    assert f"{good.k_max:.6g}" in s and "injective" in s
    assert isinstance(good, Certificate) and good.seconds > 0


def _local_twist_map() -> PlanarMap:
    dom = Domain.from_shape(256, 256)
    b = BSplineBasis(dom, (16, 16))
    g = torch.Generator().manual_seed(40)
    c = 0.0005 * torch.randn(16, 16, 2, generator=g, dtype=torch.float64)
    c[3:6, 3:6] += 0.012 * torch.randn(3, 3, 2, generator=g, dtype=torch.float64)
    return PlanarMap(b, c.reshape(-1, 2)).requires_grad_(False)


def test_adaptive_refines_only_where_needed():
    m = _local_twist_map()
    K_max = 1.23
    a = certify_adaptive(m, K_max)
    assert a.certified and a.k_max <= K_max and a.globally_injective is True
    assert a.method == "local (adaptive)" and "blocks per level" in a.notes[0]
    gen = torch.Generator().manual_seed(41)
    x = torch.rand(20000, 2, generator=gen, dtype=torch.float64) * torch.tensor(m.domain.extent)
    assert float(isometric(m.jacobian(x)).max()) <= a.k_max
    u = certify(m, h=1 / 399 / math.sqrt(2), boundary=False)  # a uniform grid with more points ...
    assert u.points_evaluated > 2 * a.points_evaluated
    assert u.k_max > K_max  # ... still misses the target the adaptive grid reached
    p = certify_adaptive(m, K_max, method="paper", max_level=1, boundary=False)
    assert p.method == "paper (adaptive)" and (p.k_max is None or p.k_max > a.k_max)


def test_adaptive_blocks_of_a_row_scanned_together_bound_as_one_at_a_time(monkeypatch):
    """The blocks of a level side by side in a row, scanned in one pass and reduced block by block,
    give the points and (to the local constants of the cells beside a block's edge, which only
    loosen it) the bounds of one scan per block; non-square blocks too."""
    from torchppm.certificate import adaptive

    for m, K_max in ((_local_twist_map(), 1.23),
                     (PlanarMap(BSplineBasis(Domain.from_shape(64, 128), (8, 6)),
                                0.01 * torch.randn(1, 48, 2, generator=torch.Generator().manual_seed(3),
                                                   dtype=torch.float64)), 1.2)):
        together = certify_adaptive(m, K_max)
        with monkeypatch.context() as mp:
            mp.setattr(adaptive, "_row_runs", lambda blocks: [(i, j, j) for i, j in sorted(blocks)])
            alone = certify_adaptive(m, K_max)
        assert together.points_evaluated == alone.points_evaluated and together.notes == alone.notes
        assert alone.k_max <= together.k_max <= alone.k_max * (1 + 1e-5)
        assert together.max_distortion_on_points == pytest.approx(alone.max_distortion_on_points, rel=1e-12)


def test_adaptive_folded_and_bad_inputs(bs):
    f = certify_adaptive(_folded_map(bs), 2.0, max_level=3)
    assert f.k_max is None and not f.locally_injective and f.globally_injective is False
    with pytest.raises(ValueError, match="K_max"):
        certify_adaptive(PlanarMap(bs), 0.5)
    with pytest.raises(ValueError, match="points_per_block"):
        certify_adaptive(PlanarMap(bs), 2.0, points_per_block=1)
    mdom = Domain.from_mask(np.ones((20, 20), dtype=bool))
    with pytest.raises(ValueError, match="rectangular"):
        certify_adaptive(PlanarMap(BSplineBasis(mdom, 6)), 2.0)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_certify_cuda_matches_cpu(bs):
    c = _smooth_coeffs(bs, 0.006, 23)
    m = PlanarMap(bs, c)
    cpu = certify(m, h=0.002)
    gpu = certify(m, h=0.002, device="cuda")
    assert gpu.k_max == pytest.approx(cpu.k_max, rel=1e-12)
    mc = PlanarMap(bs, c.cuda(), device="cuda")
    assert certify(mc, h=0.002).k_max == pytest.approx(cpu.k_max, rel=1e-12)


def test_tight_bands_refine_part_of_the_domain_as_tightly_as_all_of_it(monkeypatch):
    """The finer pass on the strips above the aim gives the bound the finer pass on every row gives
    (to the placement of the grids), with fewer points, and stays a bound (svdvals of the map at
    random points); a conformal bound, a masked domain or a finer grid of fewer than BAND_POINTS
    points is refined whole."""
    from torchppm.certificate import batched, bands, certify, certify_tight
    from torchppm.mapping import evaluate

    b = BSplineBasis(Domain.from_shape(64, 64), 8)
    yy, xx = torch.meshgrid(torch.linspace(0, 1, 8, dtype=torch.float64), torch.linspace(0, 1, 8, dtype=torch.float64),
                            indexing="ij")
    bump = torch.exp(-((xx - 0.3) ** 2 + (yy - 0.25) ** 2) / 0.02)   # a twist near the top: a few rows at the bound
    c = torch.stack([2.0 * bump * (yy - 0.25), -2.0 * bump * (xx - 0.3)], -1).reshape(1, b.n, 2)
    m = PlanarMap(b, c)
    plain = certify(m, K=1.3)
    assert plain.max_distortion_on_points < 1.3 < plain.k_max
    part = certify_tight(m, K=1.3)
    real = bands.tight_bands
    monkeypatch.setattr(batched, "tight_bands", lambda *a, **k: real(*a[:-1], -math.inf, **k))   # every strip refined
    whole = certify_tight(m, K=1.3)
    assert "(100 % of the domain)" in whole.notes[-1] and "% of the domain" in part.notes[-1]
    assert part.points_evaluated < 0.7 * whole.points_evaluated
    assert part.k_max < plain.k_max and part.k_max <= whole.k_max * (1 + 1e-3)
    pts = torch.rand(100000, 2, generator=torch.Generator().manual_seed(5), dtype=torch.float64)
    pts = pts * torch.tensor(b.domain.extent, dtype=torch.float64)
    _, J = evaluate(b, m.coeffs.detach(), m.affine.detach(), pts)
    s = torch.linalg.svdvals(J[0])
    assert float(torch.maximum(s[:, 0], 1.0 / s[:, 1]).max()) <= part.k_max
    conf = certify_tight(m, K=1.3, kind="conf")
    assert "% of the domain" not in "".join(conf.notes)
    monkeypatch.setattr(batched, "BAND_POINTS", 10 ** 9)   # a finer grid below it: scanned whole, in one scan
    small = certify_tight(m, K=1.3)
    assert "this grid has h" in small.notes[-1] and small.k_max == pytest.approx(whole.k_max, rel=1e-3)


def test_certify_tight_refines_only_when_the_bound_exceeds_K_and_stays_a_bound():
    from torchppm.certificate import certify, certify_tight
    from torchppm.mapping import evaluate

    b = BSplineBasis(Domain.from_shape(32, 32), 6)
    g = torch.Generator().manual_seed(2)
    m = PlanarMap(b, 0.08 * torch.randn(1, b.n, 2, generator=g, dtype=torch.float64))
    plain = certify(m, K=2.0)
    assert plain.max_distortion_on_points < 2.0 < plain.k_max
    c = certify_tight(m, K=2.0)
    # a finer grid of fewer than BAND_POINTS points: scanned whole (larger ones part by part, below)
    assert c.k_max < 2.0 and c.fill_distance < plain.fill_distance and "refined" in c.notes[-1]
    pts = torch.rand(50000, 2, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    pts = pts * torch.tensor(b.domain.extent, dtype=torch.float64)
    _, J = evaluate(b, m.coeffs.detach(), m.affine.detach(), pts)
    s = torch.linalg.svdvals(J[0])
    assert float(torch.maximum(s[:, 0], 1.0 / s[:, 1]).max()) <= c.k_max
    # within K already, a given h, or no finer grid allowed: the plain certificate
    assert certify_tight(m, K=3.0).k_max == certify(m, K=3.0).k_max
    assert certify_tight(m, K=2.0, h=plain.fill_distance).k_max == pytest.approx(plain.k_max, rel=1e-12)
    assert certify_tight(m, K=2.0, max_points=plain.points_evaluated).k_max == pytest.approx(plain.k_max, rel=1e-12)
    with pytest.raises(TypeError, match="pmap"):
        certify_tight(m.coeffs, K=2.0)
    with pytest.raises(ValueError, match="batch of 2"):
        certify_tight(PlanarMap(b, batch_size=2), K=2.0)
