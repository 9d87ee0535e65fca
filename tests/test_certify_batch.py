"""certify_batch: equal to per-map certify (verdicts, grids, k_max to 1e-12), inputs, speed."""
import math
import time

import pytest
import torch

import torchppm
from torchppm import BSplineBasis, Domain, GaussianBasis, PlanarMap
from torchppm.certificate import certify, certify_batch

SCALAR_FIELDS = ("k_max", "k_max_paper", "max_distortion_on_points", "min_sigma_on_points",
                 "max_Sigma_on_points", "min_det_on_points", "sigma_lower", "Sigma_upper",
                 "fill_distance", "omega_h", "omega_h_paper")
EXACT_FIELDS = ("kind", "K", "delta", "method", "points_within_K", "locally_injective", "boundary_injective",
                "globally_injective", "points_evaluated", "grid_shape", "notes", "certified")


def _close(a, b):
    if a is None or b is None:
        return a is b
    if not math.isfinite(a) or not math.isfinite(b):
        return a == b or (math.isnan(a) and math.isnan(b))
    return abs(a - b) <= 1e-12 * max(1.0, abs(a))


def _assert_same(batch, single):
    assert len(batch) == len(single)
    for b, (cb, cs) in enumerate(zip(batch, single)):
        assert cb.batch_index == b and cb.batch_size == len(batch)
        for f in EXACT_FIELDS:
            assert getattr(cb, f) == getattr(cs, f), (b, f, getattr(cb, f), getattr(cs, f))
        for f in SCALAR_FIELDS:
            assert _close(getattr(cb, f), getattr(cs, f)), (b, f, getattr(cb, f), getattr(cs, f))
        assert (cb.reason is None) == (cs.reason is None)
        assert cb.injectivity_reason == cs.injectivity_reason


def _mixed_maps(basis, amps, seed=0):
    """Maps of different amplitudes (different grids, a fold at 0.3) and one with an affine part."""
    g = torch.Generator().manual_seed(seed)
    maps = [PlanarMap(basis, a * torch.randn(basis.n, 2, generator=g, dtype=torch.float64)) for a in amps]
    aff = torch.tensor([[1.1, 0.1, 0.02], [-0.05, 0.9, 0.0]], dtype=torch.float64)
    maps.append(PlanarMap(basis, 0.005 * torch.randn(basis.n, 2, generator=g, dtype=torch.float64), aff))
    return maps


@pytest.mark.parametrize("kind", ["iso", "conf"])
def test_equals_per_map_certify_local(kind):
    b = BSplineBasis(Domain.from_shape(64, 64), (8, 8))
    maps = _mixed_maps(b, [0.0, 0.002, 0.01, 0.03, 0.06, 0.3])
    # a map whose first grid does not certify it (iso): the second pass refines that map only
    base = torch.randn(b.n, 2, generator=torch.Generator().manual_seed(5), dtype=torch.float64)
    maps.insert(2, PlanarMap(b, 0.12 * base))
    single = [certify(m, K=2.5, kind=kind) for m in maps]
    assert len({c.grid_shape for c in single}) >= 3  # the maps plan different grids
    assert any(c.certified for c in single) and not all(c.certified for c in single)
    if kind == "iso":
        assert any("second pass" in n for n in single[2].notes)
    assert single[0].globally_injective and single[0].injectivity_reason.startswith("f equals the affine")
    _assert_same(certify_batch(maps, K=2.5, kind=kind), single)


def test_equals_per_map_certify_paper():
    b = BSplineBasis(Domain.from_shape(64, 64), (8, 8))
    maps = _mixed_maps(b, [0.0, 0.002, 0.01, 0.03])
    single = [certify(m, K=2.5, method="paper") for m in maps]
    assert len({c.grid_shape for c in single}) >= 3
    _assert_same(certify_batch(maps, K=2.5, method="paper"), single)


def test_batched_map_given_h_and_delta():
    b = BSplineBasis(Domain.from_shape(48, 64), (6, 7))
    maps = _mixed_maps(b, [0.0, 0.01, 0.03, 0.3], seed=3)
    bm = PlanarMap(b, torch.cat([m.coeffs.detach() for m in maps]), torch.cat([m.affine.detach() for m in maps]))
    single = [certify(m, K=2.0, kind="conf", delta=0.5, h=0.01, method="paper") for m in maps]
    assert not single[3].certified and single[3].globally_injective is False  # the fold
    _assert_same(certify_batch(bm, K=2.0, kind="conf", delta=0.5, h=0.01, method="paper"), single)
    single = [certify(m, K=2.0, boundary=False, max_points=900) for m in maps]
    batch = certify_batch(bm, K=2.0, boundary=False, max_points=900)
    _assert_same(batch, single)
    assert any("capped" in n for c in batch for n in c.notes)


def test_non_bspline_basis():
    b = GaussianBasis(Domain.from_shape(32, 32), grid=(4, 4))
    g = torch.Generator().manual_seed(1)
    maps = [PlanarMap(b, a * torch.randn(b.n, 2, generator=g, dtype=torch.float64)) for a in (0.001, 0.01)]
    single = [certify(m, K=2.0) for m in maps]
    assert single[0].method == "local"   # lattice Gaussians: the decay bound
    _assert_same(certify_batch(maps, K=2.0), single)
    free = GaussianBasis(Domain.from_shape(32, 32), centers=b.centers + 0.02, width=b.width)
    maps = [PlanarMap(free, m.coeffs.detach()[0]) for m in maps]
    single = [certify(m, K=2.0) for m in maps]
    assert single[0].method.startswith("paper (fallback")
    _assert_same(certify_batch(maps, K=2.0), single)


def test_inputs():
    b = BSplineBasis(Domain.from_shape(16, 16), 6)
    m = PlanarMap(b)
    assert torchppm.certify_batch is certify_batch
    assert len(certify_batch([m], h=0.05)) == 1
    assert len(certify_batch([m, PlanarMap(b, batch_size=2)], h=0.05)) == 3
    # an equal basis built separately is accepted
    assert len(certify_batch([m, PlanarMap(BSplineBasis(Domain.from_shape(16, 16), 6))], h=0.05)) == 2
    with pytest.raises(ValueError, match="maps\\[1\\]"):
        certify_batch([m, PlanarMap(BSplineBasis(Domain.from_shape(16, 16), 7))])
    with pytest.raises(ValueError, match="maps: empty"):
        certify_batch([])
    with pytest.raises(TypeError, match="maps\\[0\\]"):
        certify_batch([b])
    with pytest.raises(TypeError, match="maps"):
        certify_batch("map.pt")
    with pytest.raises(ValueError, match="K"):
        certify_batch([m], K=0.5)
    with pytest.raises(ValueError, match="method"):
        certify_batch([m], method="nope")


def test_tight_equals_per_map_certify_tight():
    """tight=True: each certificate equals certify_tight of its map alone; the refined ones are
    tighter than the plain batch's, and a finer grid is taken only where the bound exceeds K."""
    from torchppm.certificate import certify_tight

    b = BSplineBasis(Domain.from_shape(64, 64), 8)
    g = torch.Generator().manual_seed(2)
    maps = [PlanarMap(b, a * torch.randn(1, b.n, 2, generator=g, dtype=torch.float64))
            for a in (0.0, 0.03, 0.06, 0.08, 0.12)]
    plain = certify_batch(maps, K=2.0)
    tight = certify_batch(maps, K=2.0, tight=True)
    _assert_same(tight, [certify_tight(m, K=2.0) for m in maps])
    refined = [i for i, c in enumerate(tight) if any(n.startswith("refined") for n in c.notes)]
    assert refined == [2, 3]
    # map 2: points 1.93 <= K, plain bound 3.63 > K -> within K
    assert plain[2].k_max > 3.0 and tight[2].k_max < 2.0 < plain[2].k_max
    # map 3: points 4.04 > K, plain bound 8.06 -> within ABOVE_POINTS of its points' maximum
    D3 = tight[3].max_distortion_on_points
    assert D3 > 4.0 and plain[3].k_max > 8.0 and D3 <= tight[3].k_max <= 1.05 * D3
    for i in (2, 3):
        assert tight[i].max_distortion_on_points <= tight[i].k_max     # still a bound above the points
        assert tight[i].points_evaluated > plain[i].points_evaluated
    for i in (0, 1, 4):   # within K already, or not certified (a fold): unchanged
        assert tight[i].grid_shape == plain[i].grid_shape and _close(tight[i].k_max, plain[i].k_max)
    # a looser target leaves map 2 alone; a given h is used as it is
    assert certify_batch(maps, K=2.0, tight=True, target=4.0)[2].grid_shape == plain[2].grid_shape
    assert certify_batch(maps[2:3], K=2.0, tight=True, h=0.01)[0].fill_distance <= 0.01
    with pytest.raises(TypeError, match="tight"):
        certify_batch(maps, tight="yes")
    with pytest.raises(ValueError, match="target"):
        certify_batch(maps, target=3.0)
    with pytest.raises(ValueError, match="target"):
        certify_batch(maps, tight=True, target=0.5)


def test_eight_maps_128_faster_than_loop():
    """The training-pipeline case: 8 maps of 128 x 128, B-spline 10 x 10, local method."""
    b = BSplineBasis(Domain.from_shape(128, 128), (10, 10))
    g = torch.Generator().manual_seed(0)
    maps = [PlanarMap(b, 0.003 * torch.randn(b.n, 2, generator=g, dtype=torch.float64)) for _ in range(8)]
    certify_batch(maps, K=3.0)
    t = time.process_time()
    single = [certify(m, K=3.0) for m in maps]
    t_loop = time.process_time() - t
    t = time.process_time()
    batch = certify_batch(maps, K=3.0)
    t_batch = time.process_time() - t
    _assert_same(batch, single)
    assert all(c.certified and c.globally_injective for c in batch)
    assert t_batch < t_loop


@pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA is not available")
def test_cuda_equals_cpu():  # pragma: no cover - needs a GPU
    b = BSplineBasis(Domain.from_shape(64, 64), (8, 8))
    maps = _mixed_maps(b, [0.0, 0.01, 0.3])
    cpu = certify_batch(maps, K=2.5)
    gpu = certify_batch(maps, K=2.5, device="cuda")
    for a, c in zip(cpu, gpu):
        assert a.certified == c.certified and a.grid_shape == c.grid_shape
        assert _close(a.k_max, c.k_max) or abs(a.k_max - c.k_max) < 1e-10
