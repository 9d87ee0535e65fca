"""The same computations on CUDA as on the CPU (skipped without a GPU)."""
from __future__ import annotations

import pytest
import torch

import torchppm as ppm

cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")


def _map(device):
    dom = ppm.Domain.from_shape(64, 80)
    basis = ppm.BSplineBasis(dom, (8, 8))
    g = torch.Generator().manual_seed(0)
    c = torch.randn(1, basis.n, 2, generator=g, dtype=torch.float64) * 0.01
    return ppm.PlanarMap(basis, c, device=device)


@cuda
def test_map_and_certificate_match_cpu():
    cpu, gpu = _map("cpu"), _map("cuda")
    x = cpu.domain.grid(33, 29)
    assert torch.allclose(gpu(x.cuda()).cpu(), cpu(x), atol=1e-12)
    assert torch.allclose(gpu.jacobian(x.cuda()).cpu(), cpu.jacobian(x), atol=1e-12)
    assert torch.allclose(gpu.sampling_grid().cpu(), cpu.sampling_grid(), atol=1e-12)
    cc = ppm.certify(cpu, K=3.0, h=0.01)
    cg = ppm.certify(gpu, K=3.0, h=0.01)
    assert cg.k_max == pytest.approx(cc.k_max, rel=1e-9)
    assert cg.locally_injective == cc.locally_injective


@cuda
def test_registration_runs_on_cuda_and_matches_cpu():
    g = torch.Generator().manual_seed(1)
    base = torch.rand(1, 1, 12, 12, generator=g)
    fixed = torch.nn.functional.interpolate(base, size=(48, 48), mode="bicubic", align_corners=True)[0]
    moving = torch.roll(fixed, shifts=1, dims=-1)
    kw = dict(metric="ssd", grid=7, levels=1, max_iter=20)
    rc = ppm.register(fixed, moving, **kw)
    rg = ppm.register(fixed.cuda(), moving.cuda(), **kw)
    assert rg.warped.is_cuda
    assert torch.allclose(rg.displacement.cpu(), rc.displacement, atol=1e-3)
    assert rg.certificate.locally_injective
