"""Tests for torchppm.mapping: PlanarMap evaluation, layouts, autograd, inverse, I/O, errors."""
from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from torchppm.bases import BSplineBasis
from torchppm.domain import Domain, mesh
from torchppm.mapping import PlanarMap, evaluate, evaluate_grid

DT = torch.float64


def _gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


@pytest.fixture
def basis() -> BSplineBasis:
    return BSplineBasis(Domain.from_shape(37, 53), (8, 7))


def _pts(dom: Domain, N: int, seed: int) -> torch.Tensor:
    return torch.rand(N, 2, generator=_gen(seed), dtype=DT) * torch.tensor(dom.extent)


def _random_map(basis: BSplineBasis, B: int = 1, scale: float = 0.02, seed: int = 0) -> PlanarMap:
    g = _gen(seed)
    C = scale * torch.randn(B, basis.n, 2, generator=g, dtype=DT)
    A = torch.eye(2, 3, dtype=DT).expand(B, 2, 3) + 0.05 * torch.randn(B, 2, 3, generator=g, dtype=DT)
    return PlanarMap(basis, C, A)


def _features(basis: BSplineBasis, p: torch.Tensor) -> torch.Tensor:
    """(N, n + 3) features [f_1..f_n, x, y, 1]."""
    return torch.cat([basis.values(p), p, torch.ones(p.shape[0], 1, dtype=DT)], 1)


# ---------------------------------------------------------------------------- identity
def test_identity_map(basis):
    m = PlanarMap(basis)
    p = _pts(basis.domain, 500, 1)
    assert m.batch_size == 1 and m.coeffs.shape == (1, basis.n, 2) and m.affine.shape == (1, 2, 3)
    torch.testing.assert_close(m(p), p, rtol=0, atol=0)
    torch.testing.assert_close(m.jacobian(p), torch.eye(2, dtype=DT).expand(500, 2, 2), rtol=0, atol=0)
    v, J = m.evaluate(p)
    assert v.shape == (1, 500, 2) and J.shape == (1, 500, 2, 2)
    torch.testing.assert_close(v[0], p, rtol=0, atol=0)
    assert m.coeffs.dtype == DT and m.coeffs.requires_grad and m.affine.requires_grad
    assert {n for n, _ in m.named_parameters()} == {"coeffs", "affine"}


# ---------------------------------------------------------------------------- values and Jacobians
def test_forward_matches_features_theta(basis):
    """f(x) = [f_1..f_n, x, y, 1] @ theta: checks coeffs, A, b and the theta layout at once."""
    m = _random_map(basis, B=2, seed=2)
    p = _pts(basis.domain, 300, 3)
    ref = torch.einsum("nk,bki->bni", _features(basis, p), m.theta().detach())
    torch.testing.assert_close(m(p).detach(), ref, rtol=0, atol=1e-14)
    A, b = m.affine.detach()[..., :2], m.affine.detach()[..., 2]
    ref2 = torch.einsum("nk,bki->bni", basis.values(p), m.coeffs.detach()) + p @ A.transpose(1, 2) + b[:, None]
    torch.testing.assert_close(m(p).detach(), ref2, rtol=0, atol=1e-14)


def test_jacobian_matches_autograd_of_forward(basis):
    m = _random_map(basis, seed=4)
    p = _pts(basis.domain, 40, 5).requires_grad_(True)
    f = m(p)
    auto = torch.stack([torch.autograd.grad(f[:, i].sum(), p, retain_graph=True)[0] for i in range(2)], 1)
    torch.testing.assert_close(m.jacobian(p.detach()).detach(), auto, rtol=0, atol=1e-12)


def test_jacobian_matches_finite_differences(basis):
    m = _random_map(basis, seed=6)
    p = _pts(basis.domain, 200, 7)
    e = 1e-6
    J = m.jacobian(p).detach()
    for j in range(2):
        dp = torch.zeros(2, dtype=DT)
        dp[j] = e
        fd = (m(p + dp) - m(p - dp)).detach() / (2 * e)
        torch.testing.assert_close(J[..., j], fd, rtol=0, atol=1e-8)


def test_jacobian_gradcheck_in_coeffs():
    basis = BSplineBasis(Domain.from_shape(9, 12), (4, 5))
    p = _pts(basis.domain, 5, 8)
    C = 0.1 * torch.randn(1, basis.n, 2, generator=_gen(9), dtype=DT)
    A = torch.eye(2, 3, dtype=DT)[None] + 0.1 * torch.randn(1, 2, 3, generator=_gen(10), dtype=DT)
    C.requires_grad_(True)
    A.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda c, a: evaluate(basis, c, a, p)[1], (C, A))
    # and through the module: grads reach the parameters with the analytic values
    m = PlanarMap(basis, C.detach(), A.detach())
    w = torch.randn(5, 2, 2, generator=_gen(11), dtype=DT)
    (m.jacobian(p) * w).sum().backward()
    G = basis.gradients(p)  # (N, n, 2); d J[n,i,j] / d c[k,i] = G[n,k,j]
    torch.testing.assert_close(m.coeffs.grad[0], torch.einsum("nkj,nij->ki", G, w), rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(m.affine.grad[0, :, :2], w.sum(0), rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(m.affine.grad[0, :, 2], torch.zeros(2, dtype=DT), rtol=0, atol=0)


# ---------------------------------------------------------------------------- batching and layouts
def test_batched_layouts(basis):
    m = _random_map(basis, B=2, seed=12)
    p = _pts(basis.domain, 50, 13)
    singles = [PlanarMap(basis, m.coeffs.detach()[i], m.affine.detach()[i]) for i in range(2)]
    out = m(p)
    assert out.shape == (2, 50, 2) and m.jacobian(p).shape == (2, 50, 2, 2)
    for i in range(2):
        torch.testing.assert_close(out[i], singles[i](p), rtol=0, atol=1e-15)
    # (B, N, 2): batch i evaluated at its own points
    pb = torch.stack([p, _pts(basis.domain, 50, 14)])
    outb, Jb = m(pb), m.jacobian(pb)
    assert outb.shape == (2, 50, 2) and Jb.shape == (2, 50, 2, 2)
    for i in range(2):
        torch.testing.assert_close(outb[i], singles[i](pb[i]), rtol=0, atol=1e-15)
        torch.testing.assert_close(Jb[i], singles[i].jacobian(pb[i]), rtol=0, atol=1e-15)
    v, J = m.evaluate(pb)
    torch.testing.assert_close(v, outb, rtol=0, atol=0)
    torch.testing.assert_close(J, Jb, rtol=0, atol=0)
    # B == 1: unbatched in -> unbatched out; batched in -> batched out; evaluate always batched
    s = singles[0]
    assert s(p).shape == (50, 2) and s.jacobian(p).shape == (50, 2, 2)
    assert s(p[None]).shape == (1, 50, 2) and s.jacobian(p[None]).shape == (1, 50, 2, 2)
    assert s.evaluate(p)[0].shape == (1, 50, 2)
    # numpy and float32 inputs are accepted and computed in the map's dtype
    assert s(p.numpy()).dtype == DT
    torch.testing.assert_close(s(p.float()), s(p.float().double()), rtol=0, atol=0)


def test_batch_size_and_broadcasting(basis):
    C1 = 0.01 * torch.randn(1, basis.n, 2, generator=_gen(15), dtype=DT)
    A2 = torch.eye(2, 3, dtype=DT).expand(2, 2, 3).clone()
    A2[1, 0, 2] = 0.1
    m = PlanarMap(basis, C1, A2)  # coeffs of batch 1 broadcast to the affine batch
    assert m.batch_size == 2
    torch.testing.assert_close(m.coeffs[0], m.coeffs[1], rtol=0, atol=0)
    C2 = 0.01 * torch.randn(2, basis.n, 2, generator=_gen(16), dtype=DT)
    m = PlanarMap(basis, C2, torch.eye(2, 3, dtype=DT))  # affine (2, 3) broadcast to the coeffs batch
    assert m.batch_size == 2 and m.affine.shape == (2, 2, 3)
    assert PlanarMap(basis, batch_size=3).coeffs.shape == (3, basis.n, 2)
    assert PlanarMap(basis, C2[0]).batch_size == 1  # (n, 2) coefficients
    # parameters do not alias the inputs
    m = PlanarMap(basis, C2)
    with torch.no_grad():
        m.coeffs.zero_()
    assert float(C2.abs().sum()) > 0


def test_evaluate_grid_matches_points(basis):
    m = _random_map(basis, B=2, seed=17)
    xs, ys = basis.domain.grid_axes(19, 13)
    v, J = m.evaluate_grid(xs, ys)
    assert v.shape == (2, 13, 19, 2) and J.shape == (2, 13, 19, 2, 2)
    vp, Jp = m.evaluate(mesh(xs, ys))
    torch.testing.assert_close(v, vp.reshape(2, 13, 19, 2), rtol=0, atol=1e-14)
    torch.testing.assert_close(J, Jp.reshape(2, 13, 19, 2, 2), rtol=0, atol=1e-12)
    v0, J0 = evaluate_grid(basis, m.coeffs, m.affine, xs, ys, jacobian=False)
    assert J0 is None
    torch.testing.assert_close(v0, v, rtol=0, atol=0)


# ---------------------------------------------------------------------------- sampling grid, displacement
@pytest.mark.parametrize("dom_shape", [(37, 53), (53, 37), (16, 16)])
@pytest.mark.parametrize("shape", [None, (37, 53), (5, 7), (80, 21)])
def test_sampling_grid_identity(dom_shape, shape):
    dom = Domain.from_shape(*dom_shape)
    m = PlanarMap(BSplineBasis(dom, 6), batch_size=2)
    h, w = dom_shape if shape is None else shape
    g = m.sampling_grid(shape).detach()
    assert g.shape == (2, h, w, 2)
    ref = F.affine_grid(torch.eye(2, 3, dtype=DT).expand(2, 2, 3), (2, 1, h, w), align_corners=True)
    torch.testing.assert_close(g, ref, rtol=0, atol=3e-16)
    torch.testing.assert_close(g[0, 0, :, 0], torch.linspace(-1, 1, w, dtype=DT), rtol=0, atol=3e-16)
    torch.testing.assert_close(g[0, :, 0, 1], torch.linspace(-1, 1, h, dtype=DT), rtol=0, atol=3e-16)


def test_sampling_grid_of_deformed_map(basis):
    m = _random_map(basis, seed=18)
    g = m.sampling_grid().detach()
    v = m(basis.domain.pixel_grid()).detach()
    torch.testing.assert_close(g[0], basis.domain.model_to_normalized(v).reshape(37, 53, 2), rtol=0, atol=1e-15)


@pytest.mark.parametrize("shape", [None, (20, 30)])
def test_displacement_of_translation(basis, shape):
    s = basis.domain.scale
    A = torch.tensor([[1.0, 0.0, 3.0 / s], [0.0, 1.0, -2.5 / s]], dtype=DT)
    d = PlanarMap(basis, affine=A).displacement(shape).detach()
    h, w = basis.domain.shape if shape is None else shape
    assert d.shape == (1, h, w, 2)
    torch.testing.assert_close(d[..., 0], torch.full((1, h, w), 3.0, dtype=DT), rtol=0, atol=1e-13)
    torch.testing.assert_close(d[..., 1], torch.full((1, h, w), -2.5, dtype=DT), rtol=0, atol=1e-13)
    # a deformed map: displacement = (f(x) - x) * s at the pixel centres
    m = _random_map(basis, seed=19)
    p = basis.domain.pixel_grid()
    torch.testing.assert_close(m.displacement()[0].detach().reshape(-1, 2), (m(p) - p).detach() * s,
                               rtol=0, atol=1e-12)


# ---------------------------------------------------------------------------- inverse
def test_inverse_round_trip_deformed(basis):
    m = _random_map(basis, scale=0.03, seed=20)
    J = m.jacobian(basis.domain.grid(120, 90)).detach()
    assert float(torch.linalg.det(J).min()) > 0.5  # injective, moderately deformed
    assert float((m(basis.domain.grid(30, 20)).detach() - basis.domain.grid(30, 20)).abs().max()) > 0.02
    x = _pts(basis.domain, 2000, 21)
    x = torch.cat([x, torch.tensor([[0.0, 0.0], list(basis.domain.extent)], dtype=DT)])
    y = m(x).detach()
    xi, res = m.inverse(y, return_residual=True)
    assert xi.shape == x.shape and res.shape == (x.shape[0],)
    torch.testing.assert_close(xi, x, rtol=0, atol=1e-8)
    assert float(res.max()) <= 1e-10


def test_inverse_affine_and_batched(basis):
    A = torch.tensor([[[1.2, 0.3, 0.05], [-0.2, 0.9, -0.1]], [[0.8, -0.1, 0.0], [0.1, 1.1, 0.02]]], dtype=DT)
    m = PlanarMap(basis, affine=A)
    x = _pts(basis.domain, 500, 22)
    y = m(x).detach()  # (2, N, 2)
    xi = m.inverse(y)
    torch.testing.assert_close(xi, x.expand(2, -1, -1), rtol=0, atol=1e-8)
    # (N, 2) targets are shared by the batch: solve A_b x = y for each b
    y0 = _pts(basis.domain, 100, 23) * 0.5 + 0.1
    xi = m.inverse(y0)
    ref = torch.linalg.solve(A[:, None, :, :2], (y0[None] - A[:, None, :, 2]).unsqueeze(-1)).squeeze(-1)
    torch.testing.assert_close(xi, ref, rtol=0, atol=1e-9)


# ---------------------------------------------------------------------------- theta, copies, I/O
def test_theta_round_trip(basis):
    m = _random_map(basis, B=2, seed=24)
    th = m.theta().detach().clone()
    assert th.shape == (2, basis.n + 3, 2)
    torch.testing.assert_close(th[:, :basis.n], m.coeffs.detach(), rtol=0, atol=0)
    torch.testing.assert_close(th[:, basis.n:], m.affine.detach().transpose(1, 2), rtol=0, atol=0)
    other = PlanarMap(basis, batch_size=2)
    other.set_theta(th)
    torch.testing.assert_close(other.coeffs.detach(), m.coeffs.detach(), rtol=0, atol=0)
    torch.testing.assert_close(other.affine.detach(), m.affine.detach(), rtol=0, atol=0)
    p = _pts(basis.domain, 100, 25)
    torch.testing.assert_close(other(p), m(p), rtol=0, atol=0)
    # theta is differentiable (cat of the parameters)
    m.theta().sum().backward()
    torch.testing.assert_close(m.coeffs.grad, torch.ones_like(m.coeffs), rtol=0, atol=0)


@pytest.mark.parametrize("bad", [torch.zeros(1, 59, 2), torch.zeros(2, 58, 2), torch.zeros(2, 59, 3),
                                 torch.zeros(59, 2), torch.full((2, 59, 2), float("nan")), [[0.0]]])
def test_set_theta_rejects_bad_theta(basis, bad):
    m = PlanarMap(basis, batch_size=2)
    assert basis.n + 3 == 59
    before = m.theta().detach().clone()
    with pytest.raises(TypeError if isinstance(bad, list) else ValueError, match="theta"):
        m.set_theta(bad)
    torch.testing.assert_close(m.theta().detach(), before, rtol=0, atol=0)


def test_detached_copy(basis):
    m = _random_map(basis, seed=26)
    c = m.detached_copy()
    p = _pts(basis.domain, 50, 27)
    torch.testing.assert_close(c(p), m(p), rtol=0, atol=0)
    with torch.no_grad():
        c.coeffs.zero_()
    assert float(m.coeffs.detach().abs().sum()) > 0


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_save_load_round_trip(basis, tmp_path, dtype):
    g = _gen(28)
    C = 0.02 * torch.randn(2, basis.n, 2, generator=g, dtype=DT)
    A = torch.eye(2, 3, dtype=DT).expand(2, 2, 3) + 0.05 * torch.randn(2, 2, 3, generator=g, dtype=DT)
    m = PlanarMap(basis, C, A, dtype=dtype)
    path = str(tmp_path / "map.pt")
    m.save(path)
    l = PlanarMap.load(path)
    assert l.coeffs.dtype == dtype and l.batch_size == 2
    assert l.domain.shape == basis.domain.shape and l.basis.grid == basis.grid
    p = _pts(basis.domain, 200, 29).to(dtype)
    torch.testing.assert_close(l(p), m(p), rtol=0, atol=0)
    torch.testing.assert_close(l.jacobian(p), m.jacobian(p), rtol=0, atol=0)


def test_save_load_masked_domain(tmp_path):
    yy, xx = np.mgrid[:30, :40]
    mask = (xx - 20) ** 2 + (yy - 15) ** 2 <= 12 ** 2
    basis = BSplineBasis(Domain.from_mask(mask), (6, 5))
    m = _random_map(basis, seed=30)
    path = str(tmp_path / "masked.pt")
    m.save(path)
    l = PlanarMap.load(path)
    assert l.domain.mask is not None and torch.equal(l.domain.mask, torch.from_numpy(mask))
    p = _pts(basis.domain, 100, 31)
    torch.testing.assert_close(l(p), m(p), rtol=0, atol=0)


def test_load_rejects_other_files(tmp_path):
    p1 = tmp_path / "junk.pt"
    p1.write_bytes(b"not a torch file")
    with pytest.raises(ValueError, match="path"):
        PlanarMap.load(str(p1))
    p2 = tmp_path / "dict.pt"
    torch.save({"format": "something else"}, str(p2))
    with pytest.raises(ValueError, match="path"):
        PlanarMap.load(str(p2))
    with pytest.raises(ValueError, match="path"):
        PlanarMap.load(str(tmp_path / "missing.pt"))


# ---------------------------------------------------------------------------- errors
@pytest.mark.parametrize("kwargs,word", [
    (dict(coeffs=torch.full((56, 2), float("nan"))), "coeffs"),
    (dict(coeffs=torch.full((1, 56, 2), float("inf"))), "coeffs"),
    (dict(coeffs=torch.zeros(57, 2)), "coeffs"),
    (dict(coeffs=torch.zeros(1, 56, 3)), "coeffs"),
    (dict(coeffs=torch.zeros(56)), "coeffs"),
    (dict(affine=torch.zeros(2, 2)), "affine"),
    (dict(affine=torch.zeros(1, 3, 3)), "affine"),
    (dict(affine=torch.tensor([[1.0, 0, float("nan")], [0, 1, 0]])), "affine"),
    (dict(coeffs=torch.zeros(2, 56, 2), affine=torch.zeros(3, 2, 3)), "affine"),
    (dict(batch_size=0), "batch_size"),
])
def test_constructor_rejects_bad_inputs(basis, kwargs, word):
    assert basis.n == 56
    with pytest.raises(ValueError, match=word):
        PlanarMap(basis, **kwargs)


def test_constructor_rejects_wrong_dtype(basis):
    with pytest.raises(TypeError, match="coeffs"):
        PlanarMap(basis, coeffs=torch.zeros(56, 2, dtype=torch.bool))


def test_constructor_rejects_non_basis():
    with pytest.raises(TypeError, match="basis"):
        PlanarMap("bspline")
    with pytest.raises(TypeError, match="batch_size"):
        PlanarMap(BSplineBasis(Domain.from_shape(8, 8), (4, 4)), batch_size=1.5)


@pytest.mark.parametrize("bad", [torch.zeros(3, 5, 2), torch.zeros(5, 3), torch.zeros(5), torch.zeros(1, 2, 5, 2),
                                 torch.tensor([[float("nan"), 0.0]]), torch.tensor([[0.0, float("inf")]])])
@pytest.mark.parametrize("method", ["forward", "jacobian", "evaluate", "inverse"])
def test_points_rejected(basis, bad, method):
    m = PlanarMap(basis, batch_size=2)
    with pytest.raises(ValueError, match="points"):
        getattr(m, method)(bad)


def test_displacement_and_grid_equal_the_two_calls():
    """One evaluation for both (the registration result's warp and displacement): the grid is
    bit-for-bit warp.sampling_grid, the displacement the map evaluated at the pixel centres as
    points (the other evaluation path) minus those centres, in pixels; anisotropic spacing, a
    batch, another shape; PlanarMap.displacement is its first part."""
    from torchppm.warp import displacement_and_grid, sampling_grid

    dom = Domain.from_shape(37, 29, spacing=(0.7, 1.3))
    b = BSplineBasis(dom, (7, 6))
    g = torch.Generator().manual_seed(0)
    m = PlanarMap(b, 0.05 * torch.randn(2, b.n, 2, generator=g, dtype=torch.float64), batch_size=2)
    for shape in (None, (20, 17)):
        h, w = (37, 29) if shape is None else shape
        d, grid = displacement_and_grid(m, shape)
        assert torch.equal(grid, sampling_grid(m, shape)) and torch.equal(d, m.displacement(shape))
        xs, ys = dom.grid_axes(w, h, dtype=torch.float64)
        gy, gx = torch.meshgrid(ys, xs, indexing="ij")
        p = torch.stack([gx, gy], -1).reshape(-1, 2)
        ref = dom.model_to_pixel(m(p) - p).reshape(2, h, w, 2)
        assert d.shape == (2, h, w, 2) and torch.allclose(d, ref, atol=1e-12, rtol=0)
