"""Tests for torchppm.bases.bspline: eq. (39), partition of unity, derivatives, fast paths,
refinement and the Table 1 gradient modulus."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from torchppm.bases import BSplineBasis, from_description
from torchppm.bases.base import Basis
from torchppm.bases.bspline import cubic_bspline
from torchppm.domain import Domain, mesh

DT = torch.float64


def _gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _points(dom: Domain, N: int, seed: int, margin: float = 0.0) -> torch.Tensor:
    """(N, 2) uniform points in the bounding rectangle grown by ``margin`` model units, plus its corners."""
    xm, ym = dom.extent
    g = _gen(seed)
    p = torch.rand(N, 2, generator=g, dtype=DT) * torch.tensor([xm + 2 * margin, ym + 2 * margin]) - margin
    corners = torch.tensor([[0, 0], [xm, 0], [0, ym], [xm, ym]], dtype=DT)
    return torch.cat([p, corners])


def _greville(basis: BSplineBasis) -> torch.Tensor:
    """(n, 2) Greville abscissae x0 + (i + 2) dx of the functions, in coefficient order."""
    gx, gy = basis.grid
    (dx, dy), (x0, y0) = basis.spacing, basis.origin
    X = x0 + (torch.arange(gx, dtype=DT) + 2) * dx
    Y = y0 + (torch.arange(gy, dtype=DT) + 2) * dy
    return mesh(X, Y)  # k = j * gx + i


BASES = [((37, 53), (7, 6)), ((53, 37), (4, 9)), ((64, 64), (12, 12)), ((20, 100), (5, 4))]


@pytest.fixture(params=BASES, ids=lambda b: f"{b[0][0]}x{b[0][1]}-g{b[1][0]}x{b[1][1]}")
def basis(request) -> BSplineBasis:
    (H, W), grid = request.param
    return BSplineBasis(Domain.from_shape(H, W), grid)


# ---------------------------------------------------------------------------- eq. (39)
def test_cubic_bspline_knot_values_and_symmetry():
    t = torch.tensor([-1.0, 0.0, 1.0, 2.0, 3.0, 4.0, 5.0], dtype=DT)
    torch.testing.assert_close(cubic_bspline(t), torch.tensor([0, 0, 1 / 6, 2 / 3, 1 / 6, 0, 0], dtype=DT),
                               rtol=0, atol=1e-16)
    torch.testing.assert_close(cubic_bspline(t, 1), torch.tensor([0, 0, 0.5, 0, -0.5, 0, 0], dtype=DT),
                               rtol=0, atol=1e-16)
    torch.testing.assert_close(cubic_bspline(t, 2), torch.tensor([0, 0, 1, -2, 1, 0, 0], dtype=DT),
                               rtol=0, atol=1e-15)
    s = torch.rand(1000, generator=_gen(0), dtype=DT) * 4
    torch.testing.assert_close(cubic_bspline(s), cubic_bspline(4 - s), rtol=0, atol=1e-15)
    torch.testing.assert_close(cubic_bspline(s, 1), -cubic_bspline(4 - s, 1), rtol=0, atol=1e-14)
    torch.testing.assert_close(cubic_bspline(s, 2), cubic_bspline(4 - s, 2), rtol=0, atol=1e-13)


def test_cubic_bspline_corrected_piece_and_partition():
    t = 2 + torch.rand(500, generator=_gen(1), dtype=DT)
    torch.testing.assert_close(cubic_bspline(t), ((4 - t) ** 3 - 4 * (3 - t) ** 3) / 6, rtol=0, atol=1e-15)
    # shifted copies sum to one on [3, 4] ...
    u = 3 + torch.rand(500, generator=_gen(2), dtype=DT)
    total = sum(cubic_bspline(u - k) for k in range(4))
    torch.testing.assert_close(total, torch.ones_like(u), rtol=0, atol=1e-14)
    # ... while the printed piece ((4 - t)^3 - 4 (t - 3)^3) / 6 does not (the test can fail)
    printed = lambda s: torch.where((s >= 2) & (s < 3), ((4 - s) ** 3 - 4 * (s - 3) ** 3) / 6, cubic_bspline(s))
    bad = sum(printed(u - k) for k in range(4))
    assert float((bad - 1).abs().max()) > 0.1


def test_cubic_bspline_integral_is_one():
    # Simpson's rule is exact for cubics on each unit piece
    t = torch.linspace(0, 4, 4 * 2 * 50 + 1, dtype=DT)
    w = torch.ones_like(t)
    w[1:-1:2], w[2:-1:2] = 4, 2
    integral = float((w * cubic_bspline(t)).sum() * (t[1] - t[0]) / 3)
    assert integral == pytest.approx(1.0, abs=1e-13)


@pytest.mark.parametrize("derivative", [0, 1])
def test_cubic_bspline_derivatives_vs_finite_differences(derivative):
    t = torch.rand(2000, generator=_gen(3), dtype=DT) * 5.0 - 0.5
    t = t[(t - t.round()).abs() > 1e-3]  # away from the knots (third derivative jumps there)
    e = 1e-6
    fd = (cubic_bspline(t + e, derivative) - cubic_bspline(t - e, derivative)) / (2 * e)
    torch.testing.assert_close(cubic_bspline(t, derivative + 1), fd, rtol=0, atol=1e-8)


def test_cubic_bspline_derivatives_vs_autograd():
    t = (torch.rand(1000, generator=_gen(4), dtype=DT) * 5.0 - 0.5).requires_grad_(True)
    d0 = torch.autograd.grad(cubic_bspline(t).sum(), t)[0]
    d1 = torch.autograd.grad(cubic_bspline(t, 1).sum(), t)[0]
    torch.testing.assert_close(d0, cubic_bspline(t.detach(), 1), rtol=0, atol=1e-14)
    torch.testing.assert_close(d1, cubic_bspline(t.detach(), 2), rtol=0, atol=1e-13)


@pytest.mark.parametrize("knot", [0.0, 1.0, 2.0, 3.0, 4.0])
def test_cubic_bspline_c2_across_knots(knot):
    e = 1e-9
    for d in range(3):
        left = float(cubic_bspline(torch.tensor([knot - e], dtype=DT), d))
        right = float(cubic_bspline(torch.tensor([knot + e], dtype=DT), d))
        assert abs(left - right) <= 20 * e, (d, left, right)
    # the third derivative does jump (so the check above is not vacuous): slopes of B'' differ
    h = 1e-4
    k = torch.tensor([knot], dtype=DT)
    s_left = float((cubic_bspline(k - h, 2) - cubic_bspline(k - 2 * h, 2)) / h)
    s_right = float((cubic_bspline(k + 2 * h, 2) - cubic_bspline(k + h, 2)) / h)
    assert abs(s_left - s_right) > 0.5


def test_cubic_bspline_bad_derivative():
    with pytest.raises(ValueError, match="derivative"):
        cubic_bspline(torch.zeros(3, dtype=DT), 3)


# ---------------------------------------------------------------------------- basis maths
def test_partition_of_unity(basis):
    p = _points(basis.domain, 3000, seed=5)
    V = basis.values(p)
    assert V.shape == (p.shape[0], basis.n)
    torch.testing.assert_close(V.sum(1), torch.ones(p.shape[0], dtype=DT), rtol=0, atol=1e-12)
    assert float(V.min()) >= 0.0
    G, Hs = basis.gradients(p), basis.hessians(p)
    torch.testing.assert_close(G.sum(1), torch.zeros(p.shape[0], 2, dtype=DT), rtol=0, atol=1e-10)
    torch.testing.assert_close(Hs.sum(1), torch.zeros(p.shape[0], 2, 2, dtype=DT), rtol=0, atol=1e-7)
    # each point touches at most 16 functions
    assert int((V > 0).sum(1).max()) <= 16


@settings(max_examples=25, deadline=None)
@given(a=st.floats(-5, 5), b=st.floats(-5, 5), c=st.floats(-5, 5), seed=st.integers(0, 1000))
def test_linear_reproduction_at_greville(a, b, c, seed):
    basis = BSplineBasis(Domain.from_shape(37, 53), (7, 6))
    z = _greville(basis)
    coef = a * z[:, 0] + b * z[:, 1] + c
    p = _points(basis.domain, 300, seed=seed)
    lin = a * p[:, 0] + b * p[:, 1] + c
    torch.testing.assert_close(basis.values(p) @ coef, lin, rtol=0, atol=1e-12)
    G = torch.einsum("nkj,k->nj", basis.gradients(p), coef)
    torch.testing.assert_close(G, torch.tensor([a, b], dtype=DT).expand_as(G), rtol=0, atol=1e-10)
    Hs = torch.einsum("nkij,k->nij", basis.hessians(p), coef)
    torch.testing.assert_close(Hs, torch.zeros_like(Hs), rtol=0, atol=1e-7)


def test_linear_reproduction_each_basis(basis):
    z = _greville(basis)
    p = _points(basis.domain, 2000, seed=6)
    C = torch.stack([0.3 * z[:, 0] - 0.7 * z[:, 1] + 0.2, -1.1 * z[:, 0] + 0.4 * z[:, 1]], -1)[None]
    v, J = basis.combine(C, p)
    ref = torch.stack([0.3 * p[:, 0] - 0.7 * p[:, 1] + 0.2, -1.1 * p[:, 0] + 0.4 * p[:, 1]], -1)
    torch.testing.assert_close(v[0], ref, rtol=0, atol=1e-12)
    torch.testing.assert_close(J[0], torch.tensor([[0.3, -0.7], [-1.1, 0.4]], dtype=DT).expand_as(J[0]),
                               rtol=0, atol=1e-11)


def test_derivatives_vs_autograd(basis):
    """Gradients and Hessians of every function at points in and slightly outside the rectangle."""
    p = _points(basis.domain, 60, seed=7, margin=0.01).requires_grad_(True)
    V = basis._eval(p, 0)[0]
    G = basis.gradients(p.detach())
    Hs = basis.hessians(p.detach())
    auto_g = torch.stack([torch.autograd.grad(V[:, k].sum(), p, retain_graph=True)[0] for k in range(basis.n)], 1)
    torch.testing.assert_close(auto_g, G, rtol=0, atol=1e-11)
    Gp = basis._eval(p, 1)[1]
    auto_h = torch.stack([
        torch.stack([torch.autograd.grad(Gp[:, k, i].sum(), p, retain_graph=True)[0] for i in range(2)], 1)
        for k in range(basis.n)], 1)
    torch.testing.assert_close(auto_h, Hs, rtol=0, atol=1e-9)
    torch.testing.assert_close(Hs, Hs.transpose(-1, -2), rtol=0, atol=0)


@pytest.mark.parametrize("where", ["random", "corners"])
def test_derivatives_vs_finite_differences(basis, where):
    """Central differences: O(e^2) accurate at random points; only O(e) at the corners, which
    lie on knots where the third derivative jumps."""
    p = _points(basis.domain, 300, seed=8, margin=0.01)
    p, tol = (p[:300], 1e-7) if where == "random" else (p[300:], 2e-5)
    e = 1e-6
    G, Hs = basis.gradients(p), basis.hessians(p)
    scale_g = float(G.abs().max())
    scale_h = float(Hs.abs().max())
    for j in range(2):
        dp = torch.zeros(2, dtype=DT)
        dp[j] = e
        fd_g = (basis.values(p + dp) - basis.values(p - dp)) / (2 * e)
        torch.testing.assert_close(fd_g, G[..., j], rtol=0, atol=tol * scale_g)
        fd_h = (basis.gradients(p + dp) - basis.gradients(p - dp)) / (2 * e)
        torch.testing.assert_close(fd_h, Hs[..., j], rtol=0, atol=10 * tol * scale_h)


# ---------------------------------------------------------------------------- fast paths
def test_sparse_combine_equals_dense(basis):
    p = _points(basis.domain, 1500, seed=9)
    C = torch.randn(3, basis.n, 2, generator=_gen(10), dtype=DT)
    v, J = basis.combine(C, p, 1)
    vd, Jd = Basis.combine(basis, C, p, 1)
    assert v.shape == (3, p.shape[0], 2) and J.shape == (3, p.shape[0], 2, 2)
    torch.testing.assert_close(v, vd, rtol=0, atol=1e-13)
    torch.testing.assert_close(J, Jd, rtol=0, atol=1e-11)
    # J[..., i, j] = d f_i / d x_j against the per-function gradients
    G = basis.gradients(p)
    torch.testing.assert_close(J, torch.einsum("nkj,bki->bnij", G, C), rtol=0, atol=1e-11)
    v0, J0 = basis.combine(C, p, 0)
    assert J0 is None
    torch.testing.assert_close(v0, v, rtol=0, atol=0)


def test_combine_differentiable_in_coeffs():
    basis = BSplineBasis(Domain.from_shape(9, 12), (4, 5))
    p = _points(basis.domain, 6, seed=11)
    C = torch.randn(1, basis.n, 2, generator=_gen(12), dtype=DT, requires_grad=True)
    assert torch.autograd.gradcheck(lambda c: basis.combine(c, p, 1), (C,))


def test_design_matrices(basis):
    p = _points(basis.domain, 400, seed=13)
    Phi, Dx, Dy = basis.design(p)
    V, G, _ = basis._eval(p, 1)
    np.testing.assert_allclose(Phi.toarray(), V.numpy(), rtol=0, atol=1e-15)
    np.testing.assert_allclose(Dx.toarray(), G[..., 0].numpy(), rtol=0, atol=1e-12)
    np.testing.assert_allclose(Dy.toarray(), G[..., 1].numpy(), rtol=0, atol=1e-12)
    assert Phi.nnz <= 16 * p.shape[0]
    for a, b in zip(Basis.design(basis, p), (Phi, Dx, Dy)):
        np.testing.assert_allclose(a.toarray(), b.toarray(), rtol=0, atol=1e-12)


def test_grid_path_equals_point_path(basis):
    xs, ys = basis.domain.grid_axes(23, 17)
    C = torch.randn(2, basis.n, 2, generator=_gen(14), dtype=DT)
    vp, Jp = basis.grid_planes(C, xs, ys, order=1, values=True)
    assert vp.shape == (2, 2, 17, 23) and Jp.shape == (2, 2, 2, 17, 23)
    v, J = basis.combine(C, mesh(xs, ys), 1)
    torch.testing.assert_close(vp, v.reshape(2, 17, 23, 2).permute(0, 3, 1, 2), rtol=0, atol=1e-13)
    torch.testing.assert_close(Jp, J.reshape(2, 17, 23, 2, 2).permute(0, 3, 4, 1, 2), rtol=0, atol=1e-11)
    vd, Jd = Basis.grid_planes(basis, C, xs, ys, order=1, values=True)
    torch.testing.assert_close(vp, vd, rtol=0, atol=1e-13)
    torch.testing.assert_close(Jp, Jd, rtol=0, atol=1e-11)
    # combine_grid layout (B, ny, nx, 2) / (B, ny, nx, 2, 2)
    vg, Jg = basis.combine_grid(C, xs, ys)
    torch.testing.assert_close(vg, v.reshape(2, 17, 23, 2), rtol=0, atol=1e-13)
    torch.testing.assert_close(Jg, J.reshape(2, 17, 23, 2, 2), rtol=0, atol=1e-11)
    # tiles reassemble the full planes
    tiles = list(basis.iter_grid_planes(C, xs, ys, rows=5, order=1, values=True))
    assert [t[0] for t in tiles] == [slice(0, 5), slice(5, 10), slice(10, 15), slice(15, 17)]
    torch.testing.assert_close(torch.cat([t[1] for t in tiles], 2), vp, rtol=0, atol=1e-15)
    torch.testing.assert_close(torch.cat([t[2] for t in tiles], 3), Jp, rtol=0, atol=1e-13)
    no_v = next(iter(basis.iter_grid_planes(C, xs, ys, rows=64, order=1)))
    assert no_v[1] is None and no_v[2].shape == (2, 2, 2, 17, 23)
    vo, Jo = basis.grid_planes(C, xs, ys, order=0, values=True)
    assert Jo is None
    torch.testing.assert_close(vo, vp, rtol=0, atol=0)


# ---------------------------------------------------------------------------- refinement
@pytest.mark.parametrize("levels", [1, 2])
def test_refinement_reproduces_spline(basis, levels):
    C = torch.randn(2, basis.n, 2, generator=_gen(15), dtype=DT)
    fine, Cf = basis, C
    for _ in range(levels):
        R = fine.refinement_matrix()
        nxt = fine.refine()
        assert R.shape == (nxt.n, fine.n)
        assert nxt.grid == (2 * fine.grid[0] - 3, 2 * fine.grid[1] - 3)
        assert nxt.spacing == pytest.approx((fine.spacing[0] / 2, fine.spacing[1] / 2), rel=1e-14)
        Cf = torch.einsum("fk,bki->bfi", R, Cf)
        fine = nxt
    p = _points(basis.domain, 2000, seed=16)
    v, J = basis.combine(C, p)
    vf, Jf = fine.combine(Cf, p)
    torch.testing.assert_close(vf, v, rtol=0, atol=1e-13)
    torch.testing.assert_close(Jf, J, rtol=0, atol=1e-11)
    # the rows of R sum to one (refinement of the partition of unity)
    torch.testing.assert_close(basis.refinement_matrix().sum(1), torch.ones(basis.refine().n, dtype=DT),
                               rtol=0, atol=1e-15)


# ---------------------------------------------------------------------------- Table 1 modulus
@pytest.mark.parametrize("shape,grid", [((37, 53), (7, 6)), ((64, 64), (8, 8)), ((53, 37), (4, 9))])
def test_gradient_modulus_table1(shape, grid):
    """|grad f_k(x) - grad f_k(y)| <= 4 / (3 Delta^2) |x - y| for every function, on many pairs."""
    basis = BSplineBasis(Domain.from_shape(*shape), grid)
    g = _gen(17)
    N = 4000
    x = _points(basis.domain, N, seed=18)[:N]
    t = 10 ** (torch.rand(N, generator=g, dtype=DT) * 3 - 4) * basis.knot_spacing  # |x - y| in [1e-4, 1e-1] Delta
    ang = torch.rand(N, generator=g, dtype=DT) * 2 * torch.pi
    y = x + t[:, None] * torch.stack([ang.cos(), ang.sin()], -1)
    gx, gy = basis.gradients(x), basis.gradients(y)  # (N, n, 2)
    ratio = torch.linalg.vector_norm(gx - gy, dim=-1) / basis.grad_modulus(t)[:, None]
    rmax = float(ratio.max())
    assert rmax <= 1.0 + 1e-9
    # tightness: the bound is attained up to sampling (measured max ratio 0.992-0.997)
    assert rmax >= 0.97
    # the modulus itself
    torch.testing.assert_close(basis.grad_modulus(torch.tensor([0.0, 0.01, 0.2], dtype=DT)),
                               4 / (3 * basis.knot_spacing ** 2) * torch.tensor([0.0, 0.01, 0.2], dtype=DT))
    assert basis.knot_spacing == min(basis.spacing)


def test_omega_eq9():
    basis = BSplineBasis(Domain.from_shape(37, 53), (7, 6))
    C = torch.randn(2, basis.n, 2, generator=_gen(19), dtype=DT)
    norm = C.abs().sum(1).amax(-1)  # |||c||| = max_l sum_i |c_i^l|
    torch.testing.assert_close(basis.omega(C, 0.01), 2 * norm * 4 / (3 * basis.knot_spacing ** 2) * 0.01)
    # an affine map (no non-affine coefficients) has omega = 0
    torch.testing.assert_close(basis.omega(torch.zeros(1, basis.n, 2, dtype=DT), 0.1), torch.zeros(1, dtype=DT))


# ---------------------------------------------------------------------------- layout, I/O, errors
def test_lattice_layout():
    dom = Domain.from_shape(37, 53)
    basis = BSplineBasis(dom, (7, 6))
    assert basis.n == 42 and basis.grid == (7, 6)
    assert basis.spacing == pytest.approx((1.0 / 4, dom.extent[1] / 3), rel=1e-15)
    assert basis.origin == pytest.approx((-3 * basis.spacing[0], -3 * basis.spacing[1]), rel=1e-15)
    # function k = j * gx + i peaks (2/3 * 2/3) at its Greville point x0 + (i + 2) dx
    z = _greville(basis)
    V = basis.values(z)
    torch.testing.assert_close(V.diagonal(), torch.full((basis.n,), 4 / 9, dtype=DT), rtol=0, atol=1e-15)
    assert BSplineBasis(dom, 5).grid == (5, 5)


def test_description_round_trip():
    dom = Domain.from_shape(37, 53)
    basis = BSplineBasis(dom, (7, 6))
    desc = basis.describe()
    assert desc == {"type": "bspline", "grid": [7, 6]}
    other = from_description(desc, dom)
    assert isinstance(other, BSplineBasis) and other.grid == basis.grid
    p = _points(dom, 50, seed=20)
    torch.testing.assert_close(other.values(p), basis.values(p), rtol=0, atol=0)


@pytest.mark.parametrize("call,word", [
    (lambda b: BSplineBasis(b.domain, 3), "grid"),
    (lambda b: BSplineBasis(b.domain, (4, 3)), "grid"),
    (lambda b: BSplineBasis(b.domain, (4, 5, 6)), "grid"),
    (lambda b: b.values(torch.zeros(3, 3)), "points"),
    (lambda b: b.gradients(torch.zeros(2, 3, 2)), "points"),
    (lambda b: b.hessians(torch.tensor([[float("nan"), 0.0]])), "points"),
    (lambda b: b.design(torch.tensor([[float("inf"), 0.0]])), "points"),
    (lambda b: from_description({"type": "nope"}, b.domain), "desc"),
])
def test_bad_inputs_raise(call, word):
    b = BSplineBasis(Domain.from_shape(9, 12), 5)
    with pytest.raises(ValueError, match=word):
        call(b)


def test_bad_types_raise():
    with pytest.raises(TypeError, match="domain"):
        BSplineBasis("not a domain", 5)
    with pytest.raises(TypeError, match="derivative"):
        cubic_bspline(torch.zeros(3, dtype=DT), 1.5)
