"""Tests for the radial bases: Gaussian, thin-plate spline, shape-aware Gaussian.

Each asserts numbers: derivatives against autograd and central finite differences, grid paths
against point paths, Table 1 moduli on sampled pairs (with their measured tightness), the
shape-aware fields against Euclidean Gaussians / exact geodesics, and rebuilds from descriptions.
"""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from torchppm.bases import REGISTRY, GaussianBasis, ShapeAwareGaussianBasis, TPSBasis, from_description
from torchppm.bases.geodesic import detour_ratio, eikonal_distances, geodesic_distances
from torchppm.bases.tps import TPS_MODULUS_RANGE
from torchppm.domain import Domain, mesh
from torchppm.mapping import PlanarMap

H, W = 48, 64  # non-square, so that x/y mix-ups show


def _gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _l_mask(h: int = 40, w: int = 48) -> np.ndarray:
    """L shape: the rectangle minus its top-right quadrant (rows < h/2, cols >= w/2)."""
    m = np.ones((h, w), dtype=bool)
    m[: h // 2, w // 2:] = False
    return m


@pytest.fixture(scope="module")
def dom() -> Domain:
    return Domain.from_shape(H, W)


@pytest.fixture(scope="module")
def bases(dom):
    g = _gen(0)
    free = torch.rand(7, 2, generator=g, dtype=torch.float64) * torch.tensor(dom.extent, dtype=torch.float64)
    ldom = Domain.from_mask(_l_mask())
    return {
        "gauss_grid": GaussianBasis(dom, grid=(6, 5)),
        "gauss_free": GaussianBasis(dom, centers=free, width=0.15),
        "tps": TPSBasis(dom, grid=(5, 5)),
        "shape_aware": ShapeAwareGaussianBasis.from_mask(ldom, n_centers=6, width=0.25, seed=1),
    }


ALL = ["gauss_grid", "gauss_free", "tps", "shape_aware"]


def _points(basis, n: int, seed: int, margin: float = 0.02) -> torch.Tensor:
    """Random points in the bounding rectangle (inset by ``margin``) of the basis' domain."""
    xm, ym = basis.domain.extent
    u = torch.rand(n, 2, generator=_gen(seed), dtype=torch.float64)
    return torch.stack([margin + u[:, 0] * (xm - 2 * margin), margin + u[:, 1] * (ym - 2 * margin)], -1)


def _row_jacobian(out: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """``out: (N, M)`` whose row p depends only on ``points[p]`` -> ``(N, M, 2)`` d out / d point."""
    M = out.shape[1]
    eye = torch.eye(M, dtype=out.dtype).unsqueeze(1).expand(M, out.shape[0], M)
    (g,) = torch.autograd.grad(out, points, grad_outputs=eye, is_grads_batched=True, retain_graph=True)
    return g.permute(1, 0, 2)  # (N, M, 2)


# ---------------------------------------------------------------------------------- derivatives
@pytest.mark.parametrize("name", ALL)
def test_gradients_and_hessians_match_autograd(bases, name):
    b = bases[name]
    P = _points(b, 40, 1).requires_grad_(True)
    v, g, _ = b._eval(P, 1)
    g_auto = _row_jacobian(v, P)  # (N, n, 2)
    h_auto = _row_jacobian(g.reshape(P.shape[0], -1), P).reshape(P.shape[0], b.n, 2, 2)
    Pd = P.detach()
    g_an, h_an = b.gradients(Pd), b.hessians(Pd)
    scale_g, scale_h = float(g_an.abs().max()), float(h_an.abs().max())
    assert torch.allclose(g_an, g_auto, rtol=0, atol=1e-12 * scale_g)
    assert torch.allclose(h_an, h_auto, rtol=0, atol=1e-11 * scale_h)
    assert torch.allclose(h_an, h_an.transpose(-1, -2), rtol=0, atol=1e-12 * scale_h)  # symmetric


@pytest.mark.parametrize("name", ALL)
def test_derivatives_match_central_differences(bases, name):
    b = bases[name]
    P = _points(b, 30, 2)
    eps = 1e-6
    g, h = b.gradients(P), b.hessians(P)
    for j in range(2):
        e = torch.zeros(2, dtype=torch.float64)
        e[j] = eps
        fd_v = (b.values(P + e) - b.values(P - e)) / (2 * eps)  # (N, n)
        fd_g = (b.gradients(P + e) - b.gradients(P - e)) / (2 * eps)  # (N, n, 2)
        assert torch.allclose(g[..., j], fd_v, rtol=0, atol=1e-7 * float(g.abs().max()))
        assert torch.allclose(h[..., :, j], fd_g, rtol=0, atol=1e-6 * float(h.abs().max()))


def test_gaussian_known_values(dom):
    c = torch.tensor([[0.3, 0.2]], dtype=torch.float64)
    b = GaussianBasis(dom, centers=c, width=0.1)
    P = torch.tensor([[0.3, 0.2], [0.4, 0.2], [0.3, 0.05]], dtype=torch.float64)
    v, g, h = b._eval(P, 2)
    assert torch.allclose(v[:, 0], torch.tensor([1.0, math.exp(-0.5), math.exp(-1.125)], dtype=torch.float64))
    # grad = -(x - c)/s^2 f;  H at the centre = -I / s^2 (its 2-norm 1/s^2 is the Table 1 constant)
    assert torch.allclose(g[1, 0], torch.tensor([-10.0 * math.exp(-0.5), 0.0], dtype=torch.float64))
    assert torch.allclose(h[0, 0], -100.0 * torch.eye(2, dtype=torch.float64))


def test_tps_known_values_and_centre(dom):
    b = TPSBasis(dom, centers=[[0.5, 0.3]])
    P = torch.tensor([[0.5, 0.3], [0.6, 0.3], [0.5, 0.1], [0.5 + 1e-170, 0.3]], dtype=torch.float64)
    v, g, h = b._eval(P, 2)
    r2 = torch.tensor([0.0, 0.01, 0.04], dtype=torch.float64)
    assert v[0, 0] == 0.0 and torch.allclose(v[1:3, 0], 0.5 * r2[1:] * torch.log(r2[1:]))
    assert torch.equal(g[0, 0], torch.zeros(2, dtype=torch.float64))
    assert torch.allclose(g[1, 0], torch.tensor([0.1 * (1 + math.log(0.01)), 0.0], dtype=torch.float64))
    # exact Hessian off the centre: (1 + ln r^2) I + 2 d d^T / r^2
    assert torch.allclose(h[2, 0], torch.tensor([[1 + math.log(0.04), 0.0], [0.0, 3 + math.log(0.04)]],
                                                dtype=torch.float64))
    # at the centre (and where r^2 underflows): the disc mean (1 + ln rho^2) I, rho = half a pixel
    rho = 0.5 / dom.scale
    assert b.hessian_radius == pytest.approx(rho)
    for k in (0, 3):
        assert torch.allclose(h[k, 0], (1 + math.log(rho ** 2)) * torch.eye(2, dtype=torch.float64))
    assert bool(torch.isfinite(v).all() and torch.isfinite(g).all() and torch.isfinite(h).all())


# ---------------------------------------------------------------------------------- grid paths
@pytest.mark.parametrize("name", ALL)
def test_grid_path_equals_point_path(bases, name):
    b = bases[name]
    xm, ym = b.domain.extent
    xs = torch.linspace(-0.01, xm + 0.01, 37, dtype=torch.float64)
    ys = torch.linspace(0.0, ym, 23, dtype=torch.float64)
    c = torch.randn(2, b.n, 2, generator=_gen(3), dtype=torch.float64)
    v, J = b.combine_grid(c, xs, ys)  # (B, ny, nx, 2), (B, ny, nx, 2, 2)
    P = mesh(xs, ys)
    v2, J2 = b.combine(c, P)
    # independent reference: sum_i c_i f_i from the per-function values / gradients
    vals, grads, _ = b._eval(P, 1)
    v3 = torch.einsum("nk,bki->bni", vals, c)
    J3 = torch.einsum("nkj,bki->bnij", grads, c)
    sv, sJ = max(1.0, float(v3.abs().max())), max(1.0, float(J3.abs().max()))
    for vv, JJ in ((v.reshape(2, -1, 2), J.reshape(2, -1, 2, 2)), (v2, J2)):
        assert float((vv - v3).abs().max()) <= 1e-12 * sv
        assert float((JJ - J3).abs().max()) <= 1e-12 * sJ
    # tiles (odd row count) reproduce the one-shot planes; values=False gives no value planes
    vp, Jp = b.grid_planes(c, xs, ys)
    tiles = list(b.iter_grid_planes(c, xs, ys, rows=5, order=1, values=True))
    assert torch.allclose(torch.cat([t[1] for t in tiles], 2), vp, rtol=0, atol=1e-13 * sv)
    assert torch.allclose(torch.cat([t[2] for t in tiles], 3), Jp, rtol=0, atol=1e-13 * sJ)
    sl, vn, Jn = next(iter(b.iter_grid_planes(c, xs, ys, rows=4, order=1, values=False)))
    assert vn is None and sl == slice(0, 4) and Jn.shape == (2, 2, 2, 4, 37)
    v0, J0 = b.combine(c, P, order=0)
    assert J0 is None and torch.allclose(v0, v2, rtol=0, atol=1e-13 * sv)


def test_combine_is_differentiable_in_coeffs(bases):
    for name in ("gauss_free", "tps", "shape_aware"):
        b = bases[name]
        P = _points(b, 9, 4)
        c = torch.randn(1, b.n, 2, generator=_gen(5), dtype=torch.float64, requires_grad=True)
        v, J = b.combine(c, P)
        (gc,) = torch.autograd.grad(v[..., 0].sum() + J[..., 1, 0].sum(), c)
        vals, grads, _ = b._eval(P, 1)
        expect = torch.zeros_like(c)
        expect[0, :, 0] = vals.sum(0)
        expect[0, :, 1] = grads[..., 0].sum(0)
        assert torch.allclose(gc, expect, rtol=0, atol=1e-12 * float(expect.abs().max()))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_grid_path_on_cuda(bases):
    for name in ("gauss_grid", "tps"):
        b = bases[name]
        xs, ys = b.domain.grid_axes(50, 40)
        c = torch.randn(1, b.n, 2, generator=_gen(6), dtype=torch.float64)
        v, J = b.combine_grid(c, xs, ys)
        vg, Jg = b.combine_grid(c.cuda(), xs.cuda(), ys.cuda())
        assert torch.allclose(vg.cpu(), v, atol=1e-12) and torch.allclose(Jg.cpu(), J, atol=1e-11)


# ---------------------------------------------------------------------------------- moduli
def _pairs(centers: torch.Tensor, extent, tmax: float, seed: int, m: int = 4000):
    """Pairs (x, y) with |x - y| log-uniform in [1e-6, tmax]: x uniform in the rectangle, x near
    a centre (1e-2 and 1e-4 scatter), and pairs symmetric about a centre."""
    g = _gen(seed)
    ext = torch.tensor(extent, dtype=torch.float64)
    k = torch.randint(len(centers), (3, m), generator=g)
    x = torch.cat([torch.rand(m, 2, generator=g, dtype=torch.float64) * ext,
                   centers[k[0]] + 1e-2 * torch.randn(m, 2, generator=g, dtype=torch.float64),
                   centers[k[1]] + 1e-4 * torch.randn(m, 2, generator=g, dtype=torch.float64)])

    def dirs(n):
        t = torch.exp(torch.empty(n, dtype=torch.float64).uniform_(math.log(1e-6), math.log(tmax), generator=g))
        th = 2 * math.pi * torch.rand(n, generator=g, dtype=torch.float64)
        return t.unsqueeze(-1) * torch.stack([th.cos(), th.sin()], -1)

    y = x + dirs(3 * m)
    u = dirs(m) / 2
    return torch.cat([x, centers[k[2]] + u]), torch.cat([y, centers[k[2]] - u])


@pytest.mark.parametrize("name,tmax,tight", [
    # measured max ratios: 1 - 3e-12 (the bound is attained at a centre: H = -I/s^2)
    ("gauss_grid", 0.5, 0.99),
    ("gauss_free", 0.5, 0.99),
    # measured 0.374: near a centre |grad f(x) - grad f(y)| ~ t |1 + 2 ln(t/2)| vs t (5.8 + 5|ln t|)
    # -> 2/5 as t -> 0, so Appendix A's modulus is within a factor ~2.7 of the worst pair
    ("tps", TPS_MODULUS_RANGE, 0.3),
])
def test_table1_modulus_holds_on_sampled_pairs(bases, name, tmax, tight):
    b = bases[name]
    x, y = _pairs(b.centers, b.domain.extent, tmax, seed=7)
    t = (x - y).norm(dim=-1)
    assert float(t.max()) <= tmax
    diff = (b.gradients(x) - b.gradients(y)).norm(dim=-1)  # (M, n)
    ratio = diff / b.grad_modulus(t).unsqueeze(-1)
    worst = float(ratio.max())
    assert worst <= 1.0 + 1e-9
    assert worst > tight


def test_modulus_functions_and_omega(bases):
    g = bases["gauss_grid"]
    t = torch.tensor([0.0, 0.01, 0.2], dtype=torch.float64)
    assert torch.allclose(g.grad_modulus(t), t / g.width ** 2)
    c = torch.randn(2, g.n, 2, generator=_gen(8), dtype=torch.float64)
    norm = c.abs().sum(1).amax(-1)
    assert torch.allclose(g.omega(c, 0.01), 2 * norm * 0.01 / g.width ** 2)  # eq. (9)
    assert torch.equal(g.omega(torch.zeros(1, g.n, 2, dtype=torch.float64), 0.01),
                       torch.zeros(1, dtype=torch.float64))  # affine-only map: omega = 0
    tp = bases["tps"]
    assert tp.modulus_range == pytest.approx(1 / (1.25 * math.e)) and 0.29 < tp.modulus_range < 0.3
    assert torch.allclose(tp.grad_modulus(t), torch.tensor([0.0, 0.01 * (5.8 + 5 * math.log(100)),
                                                            0.2 * (5.8 + 5 * math.log(5))], dtype=torch.float64))
    assert float(tp.grad_modulus(tp.modulus_range)) > 0
    with pytest.raises(ValueError, match="t"):
        tp.grad_modulus(0.3)
    with pytest.raises(ValueError, match="t"):
        tp.grad_modulus([0.1, 0.5])
    for b in (g, tp):
        with pytest.raises(ValueError, match="t"):
            b.grad_modulus(-0.01)
        with pytest.raises(ValueError, match="t"):
            b.grad_modulus(float("nan"))
    sa = bases["shape_aware"]
    assert sa.has_modulus is False and g.has_modulus and tp.has_modulus
    with pytest.raises(NotImplementedError, match="no gradient modulus is known"):
        sa.grad_modulus(0.01)
    with pytest.raises(ValueError, match="no gradient modulus"):  # eq. (9) needs omega_gradF
        sa.omega(torch.zeros(1, sa.n, 2, dtype=torch.float64), 0.01)
    assert float(tp.omega(torch.ones(1, tp.n, 2, dtype=torch.float64), 0.3)[0]) == math.inf  # beyond range


# ---------------------------------------------------------------------------------- construction
def test_lattices_and_default_widths(dom):
    g = GaussianBasis(dom, grid=(8, 8))
    xm, ym = dom.extent
    assert g.n == 64 and g.width == pytest.approx(max(xm / 7, ym / 7))
    assert torch.allclose(g.centers[0], torch.zeros(2, dtype=torch.float64))
    assert torch.allclose(g.centers[-1], torch.tensor([xm, ym], dtype=torch.float64))
    assert torch.allclose(g.centers[1], torch.tensor([xm / 7, 0.0], dtype=torch.float64))  # x inner
    assert GaussianBasis(dom).n == 64
    free = GaussianBasis(dom, centers=torch.rand(10, 2, generator=_gen(9), dtype=torch.float64))
    assert free.width == pytest.approx(math.sqrt(xm * ym / 10)) and free.grid is None
    t = TPSBasis(dom)
    assert t.n == 25 and t.grid == (5, 5) and TPSBasis(dom, grid=(5, 5)).n == 25
    assert torch.allclose(t.centers[6], torch.tensor([xm / 4, ym / 4], dtype=torch.float64))


@pytest.mark.parametrize("name", ALL)
def test_describe_state_rebuild_reproduces_values(bases, name):
    b = bases[name]
    desc = json.loads(json.dumps(b.describe()))  # JSON-safe
    assert desc["type"] == b.name and REGISTRY[b.name] is type(b)
    b2 = from_description(desc, b.domain, b.state())
    P = _points(b, 25, 10)
    assert torch.equal(b2.values(P), b.values(P)) and torch.equal(b2.gradients(P), b.gradients(P))
    assert torch.equal(b2.state(), b.state())


def test_lattice_rebuilds_without_state_and_map_save_load(bases, dom, tmp_path):
    g = bases["gauss_grid"]
    g2 = from_description(json.loads(json.dumps(g.describe())), dom)
    assert torch.equal(g2.centers, g.centers) and g2.width == g.width
    with pytest.raises(ValueError, match="desc"):
        from_description(bases["gauss_free"].describe(), dom)
    with pytest.raises(ValueError, match="state"):
        from_description(bases["shape_aware"].describe(), bases["shape_aware"].domain)
    for name in ("gauss_free", "tps", "shape_aware"):
        b = bases[name]
        c = 0.01 * torch.randn(1, b.n, 2, generator=_gen(11), dtype=torch.float64)
        m = PlanarMap(b, c)
        path = str(tmp_path / f"{name}.pt")
        m.save(path)
        m2 = PlanarMap.load(path)
        P = _points(b, 20, 12)
        assert type(m2.basis) is type(b) and torch.equal(m2(P), m(P))


def test_bad_inputs_raise(dom):
    for w in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="width"):
            GaussianBasis(dom, grid=(4, 4), width=w)
    with pytest.raises(TypeError, match="width"):
        GaussianBasis(dom, grid=(4, 4), width="wide")
    for c in (torch.zeros(3, 3), torch.zeros(0, 2), [[0.1, float("nan")]], torch.zeros(2, 2, 2)):
        with pytest.raises(ValueError, match="centers"):
            GaussianBasis(dom, centers=c)
        with pytest.raises(ValueError, match="centers"):
            TPSBasis(dom, centers=c)
    with pytest.raises(ValueError, match="centers"):
        GaussianBasis(dom, centers=[[0.1, 0.1]], grid=(3, 3))
    for gr in ((1, 5), (4,), "ab", 1):
        with pytest.raises(ValueError, match="grid"):
            GaussianBasis(dom, grid=gr)
        with pytest.raises(ValueError, match="grid"):
            TPSBasis(dom, grid=gr)
    with pytest.raises(TypeError, match="domain"):
        GaussianBasis("not a domain", grid=(4, 4))
    with pytest.raises(ValueError, match="points"):
        TPSBasis(dom).values(torch.zeros(5, 3))
    ldom = Domain.from_mask(_l_mask())
    s = ldom.scale
    with pytest.raises(ValueError, match="centers"):  # in the removed quadrant
        ShapeAwareGaussianBasis(ldom, [[40 / s, 5 / s]], width=0.2)
    with pytest.raises(ValueError, match="centers"):  # outside the image
        ShapeAwareGaussianBasis(ldom, [[-0.5, 0.1]], width=0.2)
    with pytest.raises(ValueError, match="width"):
        ShapeAwareGaussianBasis(ldom, [[5 / s, 5 / s]], width=-0.2)
    with pytest.raises(ValueError, match="distance"):
        ShapeAwareGaussianBasis(ldom, [[5 / s, 5 / s]], distance="manhattan")
    with pytest.raises(ValueError, match="pad"):
        ShapeAwareGaussianBasis(ldom, [[5 / s, 5 / s]], pad=1)
    for n in (0, 10 ** 6):
        with pytest.raises(ValueError, match="n_centers"):
            ShapeAwareGaussianBasis.from_mask(ldom, n_centers=n)
    with pytest.raises(TypeError, match="n_centers"):
        ShapeAwareGaussianBasis.from_mask(ldom, n_centers=2.5)
    with pytest.raises(TypeError, match="distance"):
        ShapeAwareGaussianBasis(ldom, [[5 / s, 5 / s]], distance=None)
    with pytest.raises(TypeError, match="pad"):
        ShapeAwareGaussianBasis(ldom, [[5 / s, 5 / s]], pad=2.0)
    with pytest.raises(ValueError, match="desc"):
        from_description({"type": "nope"}, dom)


# ---------------------------------------------------------------------------------- shape-aware
def test_shape_aware_on_full_mask_matches_euclidean_gaussian():
    dom = Domain.from_mask(np.ones((64, 64), dtype=bool))
    centers = torch.tensor([[20, 30], [40, 10], [32, 32], [5, 60]], dtype=torch.float64) / dom.scale
    sa = ShapeAwareGaussianBasis(dom, centers, width=0.2)
    eu = GaussianBasis(dom, centers=centers, width=0.2)
    P = torch.rand(3000, 2, generator=_gen(13), dtype=torch.float64) * torch.tensor(dom.extent)
    a, b = sa._eval(P, 2), eu._eval(P, 2)
    # measured: 7.7e-7, 9.6e-5 (largest gradient 3.03), 0.039 (largest Hessian entry 25):
    # the detour ratio is exactly 1 on a convex mask, what remains is spline interpolation error
    assert float((a[0] - b[0]).abs().max()) < 3e-6
    assert float((a[1] - b[1]).abs().max()) < 3e-4
    assert float((a[2] - b[2]).abs().max()) < 0.1
    ratio = detour_ratio(np.ones((64, 64), dtype=bool), np.array([[30, 20], [10, 40]]))
    assert np.abs(ratio - 1.0).max() < 1e-12
    # the literal 8-connected MCP distance is up to 8.2 % long: value errors ~6e-2, gradient jumps
    mcp = ShapeAwareGaussianBasis(dom, centers, width=0.2, distance="mcp")
    err = float((mcp.values(P) - b[0]).abs().max())
    assert 0.02 < err < 0.08


def test_shape_aware_influence_across_the_notch_is_geodesic():
    m = _l_mask(64, 64)  # removed: rows < 32, cols >= 32
    dom = Domain.from_mask(m)
    s, width = dom.scale, 0.3
    sa = ShapeAwareGaussianBasis(dom, torch.tensor([[50.0, 50.0]]) / s, width=width)
    eu = GaussianBasis(dom, centers=sa.centers, width=width)
    c = np.array([50.0, 50.0])
    corner = np.array([31.5, 31.5])  # the reflex corner of the pixel-cell polygon
    shadowed = np.array([[20.0, 5.0], [28.0, 20.0], [30.0, 10.0], [25.0, 2.0], [31.0, 25.0]])  # (x, y) px
    visible = np.array([[5.0, 28.0], [50.0, 40.0], [20.0, 50.0], [40.0, 35.0]])
    for pts, is_vis in ((shadowed, False), (visible, True)):
        P = torch.as_tensor(pts / s)
        f, fe = sa.values(P)[:, 0], eu.values(P)[:, 0]
        d = torch.sqrt(-2 * width ** 2 * torch.log(f)).numpy() * s  # recovered distance (pixels)
        if is_vis:
            exact = np.linalg.norm(pts - c, axis=1)
            assert np.allclose(d, exact, rtol=1e-4)
            assert torch.allclose(f, fe, rtol=1e-4)
        else:
            exact = np.linalg.norm(c - corner) + np.linalg.norm(pts - corner, axis=1)
            assert np.all(np.abs(d / exact - 1) < 0.03)  # measured 1.1 - 1.5 % long
            # less influence than the Euclidean Gaussian: exact geodesic ratios 0.68 - 0.90,
            # measured 0.63 - 0.86
            assert bool((f < 0.9 * fe).all()) and float((f / fe).min()) < 0.7
    # the eikonal distance never undercuts Euclidean and obeys the notch
    T = eikonal_distances(m, np.array([[50, 50]]))[0]
    rr, cc = np.mgrid[0:64, 0:64]
    E = np.hypot(rr - 50, cc - 50)
    assert np.all(T[m] >= E[m] - 1e-9) and np.all(np.isinf(T[~m]))
    assert np.all(detour_ratio(m, np.array([[50, 50]]))[0][m] >= 1 - 1e-12)


def test_farthest_point_sampling_is_seeded_and_covering():
    ldom = Domain.from_mask(_l_mask())
    m = _l_mask()
    a = ShapeAwareGaussianBasis.from_mask(ldom, n_centers=8, seed=3)
    b = ShapeAwareGaussianBasis.from_mask(ldom, n_centers=8, seed=3)
    c = ShapeAwareGaussianBasis.from_mask(ldom, n_centers=8, seed=4)
    assert torch.equal(a.centers, b.centers) and not torch.equal(a.centers, c.centers)
    px = torch.round(a.centers * ldom.scale).long().numpy()
    assert np.allclose(a.centers.numpy() * ldom.scale, px, atol=1e-9)  # on pixel centres
    assert m[px[:, 1], px[:, 0]].all()
    assert len({tuple(p) for p in px.tolist()}) == 8
    assert a.width == pytest.approx(math.sqrt(m.sum() / ldom.scale ** 2 / 8))
    # FPS property (same metric): covering radius <= smallest distance between chosen centres
    D = geodesic_distances(m, np.stack([px[:, 1], px[:, 0]], 1))
    cover = D.min(0)[m].max()
    sep = min(D[i][px[j, 1], px[j, 0]] for i in range(8) for j in range(8) if i != j)
    assert cover <= sep + 1e-9
