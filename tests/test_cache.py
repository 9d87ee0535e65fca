"""The geometry caches of :mod:`torchppm._cache`: shared only where the numbers are the same,
copies where callers may change them, the same registration with and without them."""
import numpy as np
import pytest
import torch

from torchppm import BSplineBasis, Domain, Projector
from torchppm._cache import COLLOCATIONS, FORMS, PROJECTORS, BoundedCache, clear_caches
from torchppm.energies import _biharmonic, _l2, biharmonic_form, l2_form


def test_projectors_of_one_geometry_share_their_collocation_set_and_no_other():
    clear_caches()
    dom = Domain.from_shape(40, 48)
    a = Projector(BSplineBasis(dom, (7, 7)), K=2.0, collocation=16)
    b = Projector(BSplineBasis(Domain.from_shape(40, 48), (7, 7)), K=3.0, kind="conf", collocation=16)
    assert a.colloc is b.colloc and COLLOCATIONS.hits == 1
    others = [Projector(BSplineBasis(dom, (8, 7)), collocation=16),          # another grid
              Projector(BSplineBasis(dom, (7, 7)), collocation=17),          # another Z
              Projector(BSplineBasis(dom, (7, 7)), collocation=16, n_always=4),
              Projector(BSplineBasis(Domain.from_shape(40, 48, spacing=(1.0, 2.0)), (7, 7)), collocation=16),
              Projector(BSplineBasis(dom, (7, 7)), collocation=dom.collocation_grid(n=16))]   # an explicit grid
    assert all(p.colloc is not a.colloc for p in others)
    mask = torch.ones(40, 48, dtype=torch.bool)
    mask[:5, :5] = False
    masked = BSplineBasis(Domain.from_mask(mask), (7, 7))
    assert masked.cache_key() is None
    assert Projector(masked, collocation=16).colloc is not Projector(masked, collocation=16).colloc
    # the shared set is the one a fresh construction gives
    fresh = Projector(BSplineBasis(dom, (7, 7)), collocation=dom.collocation_grid(n=16)).colloc
    assert torch.equal(fresh.points, a.colloc.points) and torch.equal(fresh.always, a.colloc.always)
    assert (fresh._D != a.colloc._D).nnz == 0


def test_cached_forms_equal_fresh_ones_and_are_copies():
    clear_caches()
    basis = BSplineBasis(Domain.from_shape(30, 30), (6, 6))
    Q, M = biharmonic_form(basis), l2_form(basis)
    assert (Q != _biharmonic(basis, None, 4)).nnz == 0 and (M != _l2(basis, None, 4, 1e-9)).nnz == 0
    Q.data *= 2.0   # a caller that scales its matrix
    assert (biharmonic_form(basis) != _biharmonic(basis, None, 4)).nnz == 0 and FORMS.hits == 1
    assert (l2_form(basis, ridge=0.0) != _l2(basis, None, 4, 0.0)).nnz == 0   # the ridge is part of the key


def test_bounded_cache_evicts_the_least_recently_used():
    c = BoundedCache(2)
    c.get("a", lambda: 1), c.get("b", lambda: 2), c.get("a", lambda: 0), c.get("c", lambda: 3)
    assert c.get("b", lambda: 20) == 20 and c.get("a", lambda: 10) == 10 and len(c) == 2


@pytest.mark.parametrize("K", [3.0, 1.3])
def test_registration_is_the_same_with_and_without_the_caches(K):
    from torchppm.register import register

    g = torch.Generator().manual_seed(4)
    fixed = torch.nn.functional.avg_pool2d(torch.rand(1, 1, 64, 64, generator=g), 5, 1, 2)
    yy, xx = torch.meshgrid(torch.arange(64.0), torch.arange(64.0), indexing="ij")
    grid = torch.stack([(xx + 1.5 * torch.sin(yy / 9)) / 31.5 - 1, (yy + 1.0 * torch.cos(xx / 11)) / 31.5 - 1], -1)
    moving = torch.nn.functional.grid_sample(fixed, grid[None].float(), align_corners=True, padding_mode="border")
    kw = dict(metric="ncc", K=K, grid=9, levels=2, threads=1)
    clear_caches()
    first = register(fixed, moving, **kw)
    assert COLLOCATIONS.misses == 2 and COLLOCATIONS.hits == 0 and PROJECTORS.misses == 2
    second = register(fixed, moving, **kw)
    # the levels' projectors (with their collocation sets and solver factors) are reused whole
    assert PROJECTORS.hits == 2 and COLLOCATIONS.hits == 0 and FORMS.hits > 0
    register(fixed, moving, **dict(kw, K=K + 0.5))   # another bound: other projectors, the same Z
    assert PROJECTORS.misses == 4 and COLLOCATIONS.hits == 2
    # another thread builds its own projectors (their solvers fill lazy tables in place)
    import threading
    worker = threading.Thread(target=register, args=(fixed, moving), kwargs=kw)
    worker.start()
    worker.join()
    assert PROJECTORS.misses == 6 and PROJECTORS.hits == 2
    assert torch.equal(first.displacement, second.displacement)
    assert first.certificate.k_max == second.certificate.k_max and len(first.history) == len(second.history)
    assert np.isfinite(first.certificate.k_max) and first.qc.folds == 0
