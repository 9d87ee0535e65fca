"""Mutual information: the cached fixed-image memberships give exactly the fresh values."""
import torch

from torchppm import BSplineBasis, Domain
from torchppm.metrics import get_metric, mi_memberships, mi_similarity
from torchppm.registration.objective import LevelObjective
from torchppm.registration.sampling import crop
from torchppm.registration.schedule import LevelSpec


def _pair(seed=0, n=48):
    g = torch.Generator().manual_seed(seed)
    fixed = (torch.rand(2, 1, n, n, generator=g) * 1.6 - 0.3).clamp(0, 1)  # many pixels at 0 and 1
    moving = fixed ** 2 + 0.05 * torch.rand(2, 1, n, n, generator=g)
    return fixed, moving, g


def test_memberships_under_a_mask_with_zeros():
    fixed, moving, _ = _pair()
    mask = torch.ones(2, 1, 48, 48)
    mask[..., 5:9, :] = 0  # the range of the selected pixels is still [0, 1]
    pb = mi_memberships(fixed)
    assert pb.shape == (2, 48 * 48, 32)
    assert torch.equal(mi_similarity(moving, fixed, mask=mask, b_memberships=pb),
                       mi_similarity(moving, fixed, mask=mask))


def test_level_objective_cache_is_exact():
    fixed, moving, g = _pair(1)
    spec = LevelSpec((48, 48), BSplineBasis(Domain.from_shape(48, 48), (6, 6)), 0.0)
    obj = LevelObjective(spec, fixed, moving, None, get_metric("mi"), True, alpha=1e-4, overlap=True)
    coeffs = (0.02 * torch.randn(2, 36, 2, dtype=torch.float64, generator=g)).requires_grad_(True)
    eye = torch.tensor([[[1.0, 0, 0], [0, 1.0, 0]]] * 2, dtype=torch.float64)
    sub = (torch.arange(0, 48, 3), torch.arange(1, 48, 4))
    for s in (None, sub):
        if s is not None:   # a sub-lattice gets its own table when it is asked for twice in a row
            assert obj._fixed_memberships(crop(obj.fixed, s), None, slice(None), s) is None
        assert obj._fixed_memberships(crop(obj.fixed, s), None, slice(None), s) is not None  # the cache is used
        for items in (slice(None), slice(1, 2)):
            a = obj(coeffs[items], eye[items], items, s)
            ga, = torch.autograd.grad(a.sum(), coeffs)
            cache, obj._fixed_mi = obj._fixed_mi, None
            b = obj(coeffs[items], eye[items], items, s)
            gb, = torch.autograd.grad(b.sum(), coeffs)
            obj._fixed_mi = cache
            assert torch.equal(a, b) and torch.equal(ga, gb)


def test_sub_lattice_table_is_that_lattice_s_own_and_random_ones_are_fresh():
    # the table of a repeated sub-lattice is normalised by that lattice's range; a different
    # sub-lattice object (a random draw) is not served from it
    fixed, moving, g = _pair(2)
    spec = LevelSpec((48, 48), BSplineBasis(Domain.from_shape(48, 48), (6, 6)), 0.0)
    obj = LevelObjective(spec, fixed, moving, None, get_metric("mi"), True, alpha=1e-4)
    sub = (torch.arange(1, 48, 5), torch.arange(2, 48, 5))
    f = crop(obj.fixed, sub)
    obj._fixed_memberships(f, None, slice(None), sub)
    P = obj._fixed_memberships(f, None, slice(None), sub)
    assert torch.equal(P, mi_memberships(f))
    other = (sub[0].clone(), sub[1].clone())   # equal values, another draw
    assert obj._fixed_memberships(f, None, slice(None), other) is None


def test_parzen_cut_changes_mi_below_float32_rounding():
    g = torch.Generator().manual_seed(3)
    a = torch.rand(1, 1, 64, 64, generator=g, dtype=torch.float64)
    b = a ** 2 + 0.1 * torch.rand(1, 1, 64, 64, generator=g, dtype=torch.float64)
    # reference: the uncut Gaussian Parzen window in float64
    def full(x):
        x = (x - x.min()) / (x.max() - x.min())
        k = torch.exp(-0.5 * ((x.reshape(1, -1, 1) - torch.linspace(0, 1, 32, dtype=x.dtype)) / (0.5 / 31)) ** 2)
        return k / k.sum(-1, keepdim=True)
    pa, pb = full(a), full(b)
    joint = torch.bmm(pa.transpose(1, 2) / pa.shape[1], pb)[0]
    ent = lambda p: -(p * torch.log(p + 1e-12)).sum()
    ref = ent(joint.sum(0)) + ent(joint.sum(1)) - ent(joint)
    assert abs(float(mi_similarity(a.float(), b.float())[0]) - float(ref)) < 1e-5
