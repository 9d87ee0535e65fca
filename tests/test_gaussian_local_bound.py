"""The local bound of lattice Gaussians (``gaussian_cell_lipschitz``): valid per cell against
the maps' own Hessians and gradient differences, tighter than eq. (8), and the certificates it
gives hold on dense samples."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from torchppm import BSplineBasis, Domain, GaussianBasis, PlanarMap
from torchppm.certificate import certify
from torchppm.bases import on_lattice
from torchppm.certificate.local_bound import (_gaussian_hessian_envelope, cell_lipschitz, gaussian_cell_lipschitz,
                                              local_modulus)
from torchppm.certificate.moduli import paper_modulus
from torchppm.distortion import measure

F64 = torch.float64
DOM = Domain.from_shape(48, 64)


def _map(grid=(7, 6), scale=0.02, seed=0, width=None):
    b = GaussianBasis(DOM, grid=grid, width=width)
    pm = PlanarMap(b)
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        pm.coeffs.copy_(scale * torch.randn(pm.coeffs.shape, generator=g, dtype=pm.coeffs.dtype))
    return b, pm


def _cell_points(cells, q, p, k, g):
    x0, y0 = cells.x_left + p * cells.dx, cells.y_top + q * cells.dy
    u = torch.rand(k, 2, generator=g, dtype=F64)
    return torch.stack([x0 + u[:, 0] * cells.dx, y0 + u[:, 1] * cells.dy], 1)


def test_envelope_bounds_the_gaussian_hessian_beyond_each_radius():
    r = torch.linspace(0.0, 6.0, 6001, dtype=F64)
    g = torch.exp(-0.5 * r ** 2) * torch.clamp(torch.abs(r ** 2 - 1.0), min=1.0)
    G = _gaussian_hessian_envelope(r ** 2)
    tail_max = torch.flip(torch.cummax(torch.flip(g, [0]), 0).values, [0])   # sup over r' >= r
    assert bool((G >= tail_max - 1e-12).all()) and float((G - tail_max).max()) < 1e-3
    assert float(G.max()) == 1.0


@pytest.mark.parametrize("seed,pad", [(0, 0), (1, 0), (2, 1)])
def test_cell_constants_bound_the_hessians_and_gradient_differences(seed, pad):
    b, pm = _map(seed=seed)
    cells = gaussian_cell_lipschitz(b, pm.coeffs.detach(), pad=pad)
    assert tuple(cells.Lu.shape) == (1, 6 - 1 + 2 * pad, 7 - 1 + 2 * pad)
    g = torch.Generator().manual_seed(10 + seed)
    c = pm.coeffs.detach()[0].to(F64)
    Ky, Kx = cells.Lu.shape[1:]
    for q in range(Ky):
        for p in range(Kx):
            pts = _cell_points(cells, q, p, 60, g)
            H = torch.einsum("nkij,kl->nlij", b.hessians(pts).to(F64), c)         # (N, 2, 2, 2)
            Hn = torch.linalg.matrix_norm(H, ord=2)                                 # (N, 2)
            assert float(Hn[:, 0].max()) <= float(cells.Lu[0, q, p]) * (1 + 1e-9) + 1e-15
            assert float(Hn[:, 1].max()) <= float(cells.Lv[0, q, p]) * (1 + 1e-9) + 1e-15
            J = pm.jacobian(pts.to(pm.coeffs.dtype)).detach().to(F64)              # (N, 2, 2) rows grad u, grad v
            dJ = (J[:30] - J[30:]).norm(dim=-1)                                     # (30, 2)
            dist = (pts[:30] - pts[30:]).norm(dim=-1)
            assert bool((dJ[:, 0] <= cells.Lu[0, q, p] * dist * (1 + 1e-9) + 1e-12).all())
            assert bool((dJ[:, 1] <= cells.Lv[0, q, p] * dist * (1 + 1e-9) + 1e-12).all())


def test_local_is_tighter_than_the_paper_modulus_and_dispatches():
    b, pm = _map(grid=(10, 8), scale=0.01, seed=3)
    loc = local_modulus(b, pm.coeffs.detach())[0]
    pap = paper_modulus(b, pm.coeffs.detach().to(F64))[0]
    assert 0 < loc.lipschitz < 0.5 * pap(1.0)   # wide kernels: most centres are far from any cell
    assert on_lattice(b) and not on_lattice(GaussianBasis(DOM, centers=[[0.5, 0.3]]))
    assert torch.equal(cell_lipschitz(b, pm.coeffs.detach()).Lu, gaussian_cell_lipschitz(b, pm.coeffs.detach()).Lu)
    bs = BSplineBasis(DOM, 6)
    assert cell_lipschitz(bs, torch.zeros(bs.n, 2)).Lu.shape[1:] == (3, 3)
    with pytest.raises(TypeError, match="basis"):
        gaussian_cell_lipschitz(bs, torch.zeros(bs.n, 2))


@pytest.mark.parametrize("seed", [0, 4])
def test_local_certificate_holds_on_a_dense_sample_and_is_tighter(seed):
    b, pm = _map(scale=0.015, seed=seed)
    loc, pap = certify(pm, K=3.0, method="local"), certify(pm, K=3.0, method="paper")
    assert loc.method == "local" and loc.certified and pap.certified
    assert loc.k_max <= pap.k_max
    xs = torch.linspace(0, DOM.extent[0], 241, dtype=F64)
    ys = torch.linspace(0, DOM.extent[1], 181, dtype=F64)
    yy, xx = torch.meshgrid(ys, xs, indexing="ij")
    J = pm.jacobian(torch.stack([xx.reshape(-1), yy.reshape(-1)], 1).to(pm.coeffs.dtype)).detach().to(F64)
    D = measure(J, "iso")
    assert float(D.max()) <= loc.k_max * (1 + 1e-9)
    assert bool(np.isfinite(loc.k_max))
