"""An independent dense check of the certificates.

For random maps of every basis and both distortion kinds (seeded), the Jacobian is estimated
by central finite differences of the public map call ``pmap(points)`` on a lattice finer than
the certificate's grid, and its singular values by ``torch.linalg.svdvals``. Whenever
``certify`` says the map is locally injective, ``det J > 0`` at every lattice point; whenever
it gives ``k_max``, the measured distortion is at most ``k_max * (1 + FD_TOL)``.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

from torchppm import Domain, PlanarMap
from torchppm.bases import make_basis
from torchppm.certificate import certify

#: central differences with step EPS in float64 have an error ~EPS^2 |f'''| + 1e-16 / EPS
EPS = 1e-6
FD_TOL = 1e-6
#: displacement amplitudes, in model units per unit of basis overlap: from mild to folding
AMPLITUDES = (0.02, 0.06, 0.12, 0.25)


def _domain(name):
    if name == "shape-aware":
        yy, xx = np.mgrid[0:48, 0:48]
        return Domain.from_mask(torch.from_numpy((xx - 23.5) ** 2 + (yy - 23.5) ** 2 < 22 ** 2))
    return Domain.from_shape(40, 48)


def _random_map(basis, dom, amp, seed):
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        gain = float(basis.values(dom.grid(33, 33)).abs().sum(1).max())
    c = torch.randn(basis.n, 2, generator=g, dtype=torch.float64) * amp / max(gain, 1.0)
    A = torch.eye(2, dtype=torch.float64) + 0.1 * torch.randn(2, 2, generator=g, dtype=torch.float64)
    b = 0.05 * torch.randn(2, 1, generator=g, dtype=torch.float64)
    return PlanarMap(basis, c, torch.cat([A, b], 1))


def _axes(lo, hi, n):
    return torch.linspace(lo, hi, n, dtype=torch.float64)


def _points(dom, xs, ys):
    gy, gx = torch.meshgrid(ys, xs, indexing="ij")
    p = torch.stack([gx.reshape(-1), gy.reshape(-1)], -1)
    return p[dom.contains(p)]


def _lattice(dom, cert):
    """A lattice of the domain twice as fine as the certificate's grid (at most 401 per side),
    ``2 EPS`` inside the rectangle so that every stencil stays in it."""
    ny, nx = cert.grid_shape
    w, h = dom.extent
    nx, ny = min(max(2 * nx + 1, 121), 401), min(max(2 * ny + 1, 121), 401)
    return _points(dom, _axes(2 * EPS, w - 2 * EPS, nx), _axes(2 * EPS, h - 2 * EPS, ny))


def _windows(dom, cert, centres):
    """Around each centre ``(2,)``: a window of +-8 cells of the certificate's grid sampled at
    a quarter cell (finer than the certificate's grid wherever the global lattice is not)."""
    ny, nx = cert.grid_shape
    w, h = dom.extent
    cx, cy = w / (nx - 1), h / (ny - 1)
    out = []
    for c in centres:
        x0, x1 = max(2 * EPS, float(c[0]) - 8 * cx), min(w - 2 * EPS, float(c[0]) + 8 * cx)
        y0, y1 = max(2 * EPS, float(c[1]) - 8 * cy), min(h - 2 * EPS, float(c[1]) + 8 * cy)
        out.append(_points(dom, _axes(x0, x1, 65), _axes(y0, y1, 65)))
    return torch.cat(out)


def _distortion(J, kind):
    """``(N,)`` distortion from ``torch.linalg.svdvals`` (``inf`` where ``sigma = 0``)."""
    s = torch.linalg.svdvals(J)  # (N, 2), descending
    Sigma, sigma = s[:, 0], s[:, 1]
    return torch.maximum(Sigma, 1.0 / sigma) if kind == "iso" else Sigma / sigma


def _fd_jacobian(pmap, p):
    """``(N, 2, 2)`` central-difference Jacobian of ``pmap`` at ``p: (N, 2)``, ``J[:, i, j] = d f_i / d x_j``."""
    cols = []
    with torch.no_grad():
        for j in range(2):
            e = torch.zeros(2, dtype=torch.float64)
            e[j] = EPS
            cols.append((pmap(p + e) - pmap(p - e)) / (2 * EPS))
    return torch.stack(cols, -1)


CASES = [(name, kind, amp) for name in ("bspline", "gaussian", "tps", "shape-aware")
         for kind in ("iso", "conf") for amp in AMPLITUDES]
_seen = {"injective": 0, "k_max": 0}


@pytest.mark.parametrize("name, kind, amp", CASES)
def test_certificate_holds_densely(name, kind, amp):
    dom = _domain(name)
    basis = make_basis(name, dom, 6)
    seed = CASES.index((name, kind, amp))
    pmap = _random_map(basis, dom, amp, seed)
    cert = certify(pmap, dom, K=3.0, kind=kind)
    p = _lattice(dom, cert)
    assert p.shape[0] > 5000
    J = _fd_jacobian(pmap, p)
    # refine around the worst points of the lattice (largest distortion, smallest det J)
    det = J[:, 0, 0] * J[:, 1, 1] - J[:, 0, 1] * J[:, 1, 0]
    win = _windows(dom, cert, [p[int(_distortion(J, kind).argmax())], p[int(det.argmin())]])
    p, J = torch.cat([p, win]), torch.cat([J, _fd_jacobian(pmap, win)])
    # the oracle itself: finite differences agree with the analytic Jacobian
    Ja = pmap.jacobian(p).detach()
    assert float((J - Ja).abs().max()) <= 1e-6 * max(1.0, float(Ja.abs().max()))
    det = J[:, 0, 0] * J[:, 1, 1] - J[:, 0, 1] * J[:, 1, 0]
    if cert.locally_injective:
        _seen["injective"] += 1
        assert float(det.min()) > 0, f"certified locally injective, but det J = {float(det.min()):.3g} somewhere"
    if cert.k_max is not None:
        _seen["k_max"] += 1
        D = _distortion(J, kind)
        assert float(D.max()) <= cert.k_max * (1 + FD_TOL), (float(D.max()), cert.k_max)
        # the bound is not vacuous: it is within a small factor of the measured maximum
        assert cert.k_max <= 3.0 * float(D.max())


def test_the_dense_check_was_exercised():
    """Most of the cases above were certified (the check is not vacuous); run after them."""
    if _seen["k_max"] == 0:
        pytest.skip("run together with test_certificate_holds_densely")
    assert _seen["injective"] >= 12 and _seen["k_max"] >= 12, _seen
