"""Tests for torchppm.collocation: Jacobians on Z, local maxima, active-set thresholds, FPS."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from torchppm import BSplineBasis, Domain, PlanarMap
from torchppm.collocation import (
    ActiveSet,
    Collocation,
    default_thresholds,
    farthest_point_sampling,
    fold_aware_rank,
    grid_local_maxima,
    normalized_frames,
)
from torchppm.distortion import similarity_parts


def _bar():
    dom = Domain.from_shape(64, 256)
    return dom, BSplineBasis(dom, (6, 6))


def _random_map(basis, seed=0, scale=0.05):
    g = torch.Generator().manual_seed(seed)
    c = scale * torch.randn(1, basis.n, 2, generator=g, dtype=torch.float64)
    a = torch.tensor([[[1.1, 0.2, 0.03], [-0.1, 0.9, -0.02]]], dtype=torch.float64)
    return PlanarMap(basis, c, a)


# ----------------------------------------------------------------------------- evaluation on Z
def test_jacobians_match_pmap_and_theta():
    dom, b = _bar()
    col = Collocation(b, n=80)
    pm = _random_map(b, 1)
    J = col.jacobians(pm)
    assert J.shape == (1, col.num_points, 2, 2)
    Jref = pm.jacobian(col.points).detach()
    assert torch.allclose(J[0], Jref, atol=1e-13, rtol=0)
    # unbatched theta rows [c, A^T, b] give the same
    J2 = col.jacobians(pm.theta()[0].detach())
    assert J2.shape == (col.num_points, 2, 2)
    assert torch.allclose(J2, Jref, atol=1e-13, rtol=0)
    # batched theta
    pm2 = _random_map(b, 2)
    th = torch.cat([pm.theta(), pm2.theta()], 0).detach()
    JB = col.jacobians(th)
    assert torch.allclose(JB[1], pm2.jacobian(col.points).detach(), atol=1e-13, rtol=0)


def test_distortion_on_Z_against_svdvals():
    dom, b = _bar()
    col = Collocation(b, n=60)
    pm = _random_map(b, 3)
    D = col.distortion(pm, "iso")[0]
    Jref = pm.jacobian(col.points).detach()
    sv = torch.linalg.svdvals(Jref)
    det = torch.linalg.det(Jref)
    assert bool((det > 0).all())
    ref = torch.maximum(sv[:, 0], 1.0 / sv[:, 1])
    assert torch.allclose(D, ref, rtol=1e-12, atol=0)
    Dc = col.distortion(pm, "conf")[0]
    assert torch.allclose(Dc, sv[:, 0] / sv[:, 1], rtol=1e-12, atol=0)


def test_identity_has_unit_distortion_and_affine_is_exact():
    dom, b = _bar()
    col = Collocation(b, n=40)
    pm = PlanarMap(b)
    assert torch.allclose(col.distortion(pm)[0], torch.ones(col.num_points, dtype=torch.float64), atol=1e-14)
    A = torch.tensor([[2.0, 0.0, 0.0], [0.0, 0.5, 0.0]], dtype=torch.float64)
    pm = PlanarMap(b, affine=A)
    D = col.distortion(pm)[0]
    assert torch.allclose(D, torch.full_like(D, 2.0), atol=1e-14)
    Dc = col.distortion(pm, "conf")[0]
    assert torch.allclose(Dc, torch.full_like(D, 4.0), atol=1e-13)


def test_default_thresholds_paper_values():
    assert default_thresholds(3.0) == pytest.approx((2.8, 2.0))
    assert default_thresholds(1.0) == pytest.approx((1.0, 1.0))
    dom, b = _bar()
    col = Collocation(b, n=20, K_high=2.5)
    assert col.thresholds(3.0) == pytest.approx((2.5, 2.0))


# ----------------------------------------------------------------------------- local maxima
def _bumps(col, centres, heights, width=0.02, base=1.0):
    P = col.points
    D = torch.full((col.num_points,), base, dtype=torch.float64)
    for c, h in zip(centres, heights):
        d2 = ((P - P[c]) ** 2).sum(-1)
        D = D + (h - base) * torch.exp(-d2 / (2 * width ** 2))
    return D


def test_local_maxima_of_synthetic_field():
    dom, b = _bar()
    col = Collocation(b, n=100)
    ny, nx = col.grid.shape
    centres = [5 * nx + 10, 12 * nx + 50, 20 * nx + 90, 0 * nx + 99]  # includes a boundary peak
    D = _bumps(col, centres, [3.0, 2.5, 4.0, 2.0], width=0.03)
    m = col.local_maxima(D)
    found = torch.nonzero(m, as_tuple=True)[0].tolist()
    assert sorted(found) == sorted(centres)


def test_local_maxima_random_field_against_bruteforce():
    g = torch.Generator().manual_seed(7)
    ny, nx = 13, 17
    D = torch.rand(ny * nx, generator=g, dtype=torch.float64)
    m = grid_local_maxima(D, (ny, nx))
    Dg = D.reshape(ny, nx).numpy()
    ref = np.zeros((ny, nx), bool)
    for i in range(ny):
        for j in range(nx):
            nb = Dg[max(0, i - 1):i + 2, max(0, j - 1):j + 2]
            ref[i, j] = Dg[i, j] >= nb.max()
    assert np.array_equal(m.reshape(ny, nx).numpy(), ref)
    assert int(m.sum()) >= 1


def test_local_maxima_masked_grid():
    mask = torch.zeros(40, 40, dtype=torch.bool)
    mask[5:35, 5:20] = True
    mask[25:35, 5:35] = True  # an L shape
    dom = Domain.from_mask(mask)
    b = BSplineBasis(dom, (6, 6))
    col = Collocation(b, n=40)
    assert col.grid.index is not None and col.num_points < col.grid.shape[0] * col.grid.shape[1]
    # a field that increases with x: inside the mask the maxima are at the right-most points
    # of each row band, points outside the mask must not count as neighbours
    D = col.points[:, 0].clone()
    m = col.local_maxima(D)
    ny, nx = col.grid.shape
    full = torch.full((ny * nx,), -math.inf, dtype=torch.float64)
    full[col.grid.index] = D
    Dg = full.reshape(ny, nx).numpy()
    ref = np.zeros((ny, nx), bool)
    for i in range(ny):
        for j in range(nx):
            if np.isfinite(Dg[i, j]):
                ref[i, j] = Dg[i, j] >= Dg[max(0, i - 1):i + 2, max(0, j - 1):j + 2].max()
    assert np.array_equal(m.numpy(), ref.reshape(-1)[col.grid.index.numpy()])
    xs = col.points[m, 0]
    assert float(xs.max()) == pytest.approx(float(col.points[:, 0].max()))
    # the right edge of the vertical arm (x ~ 20 px) is a maximum for rows above the foot
    arm = (col.points[:, 1] * dom.scale < 22) & m
    assert int(arm.sum()) > 0 and float((col.points[arm, 0] * dom.scale).min()) > 18


def test_fold_aware_rank_orders_folds_by_depth():
    J = torch.tensor([[[1.0, 0.0], [0.0, 1.0]],
                      [[1.0, 0.0], [0.0, -0.5]],
                      [[1.0, 0.0], [0.0, -2.0]]], dtype=torch.float64)
    from torchppm.distortion import isometric
    D = isometric(J)
    assert math.isinf(float(D[1])) and math.isinf(float(D[2]))
    r = fold_aware_rank(J, D)
    assert float(r[0]) == 1.0
    assert math.isfinite(float(r[2])) and float(r[2]) > float(r[1]) > 1e29


# ----------------------------------------------------------------------------- update
def test_update_insertion_and_removal_thresholds():
    dom, b = _bar()
    col = Collocation(b, n=100, n_always=0)
    ny, nx = col.grid.shape
    K = 3.0  # K_high = 2.8, K_low = 2.0
    peaks = [10 * nx + 10, 10 * nx + 40, 10 * nx + 70]
    D = _bumps(col, peaks, [2.81, 2.79, 3.5], width=0.02)
    st = col.initial()
    st1 = col.update(st, D, K)
    assert sorted(st1.indices.tolist()) == sorted([peaks[0], peaks[2]])
    assert st1.inserted == 2 and st1.removed == 0
    assert len(st) == 0  # functional: the old state is untouched
    # the points stay while D >= K_low, leave when D < K_low
    D2 = torch.ones(col.num_points, dtype=torch.float64)
    D2[peaks[0]] = 2.01
    D2[peaks[2]] = 1.99
    st2 = col.update(st1, D2, K)
    assert st2.indices.tolist() == [peaks[0]]
    assert st2.removed == 1 and st2.inserted == 0
    # a non-maximum above K_high is not inserted: neighbours of a higher peak
    D3 = _bumps(col, [peaks[1]], [5.0], width=0.03)
    st3 = col.update(col.initial(), D3, K)
    assert st3.indices.tolist() == [peaks[1]]
    assert int((D3 > 2.8).sum()) > 1


def test_update_sets_frames_of_inserted_points_eq27():
    dom, b = _bar()
    col = Collocation(b, n=60, n_always=0)
    pm = _random_map(b, 4, scale=0.3)
    J = col.jacobians(pm)[0]
    JS, _ = similarity_parts(J)
    D = col.distortion(pm)[0]
    st = col.update(col.initial(), D, 1.05, JS=JS, rank=fold_aware_rank(J, D))
    assert len(st) > 0
    ins = st.indices
    expect = JS[ins] / torch.linalg.vector_norm(JS[ins], dim=-1, keepdim=True)
    assert torch.allclose(st.frames[ins], expect, atol=1e-15)
    others = torch.ones(col.num_points, dtype=torch.bool)
    others[ins] = False
    assert torch.equal(st.frames[others], col.initial().frames[others])
    # without JS the frames stay at (1, 0)
    st0 = col.update(col.initial(), D, 1.05)
    assert torch.equal(st0.frames, col.initial().frames)
    # with_frames updates all frames by eq. (27)
    st_all = col.with_frames(st, JS)
    norms = torch.linalg.vector_norm(st_all.frames, dim=-1)
    assert torch.allclose(norms, torch.ones(col.num_points, dtype=torch.float64))
    assert torch.allclose(st_all.frames, normalized_frames(JS), atol=0)


def test_update_insert_only_remove_only_and_all_violations():
    dom, b = _bar()
    col = Collocation(b, n=100, n_always=0)
    ny, nx = col.grid.shape
    K = 3.0  # K_high = 2.8, K_low = 2.0
    peak = 10 * nx + 40
    D = _bumps(col, [peak], [5.0], width=0.03)
    violated = torch.nonzero(D > K, as_tuple=True)[0]
    assert violated.numel() > 1
    st = col.update(col.initial(), D, K, remove=False, add_violated=True)
    assert st.indices.tolist() == violated.tolist() and st.inserted == violated.numel()
    # insert=False only removes: every active point has D < K_low under D = 1
    ones = torch.ones(col.num_points, dtype=torch.float64)
    st2 = col.update(st, ones, K, insert=False)
    assert len(st2) == 0 and st2.removed == violated.numel() and st2.inserted == 0
    # and inserts nothing even above K_high
    st3 = col.update(col.initial(), D, K, insert=False)
    assert len(st3) == 0


def test_normalized_frames_eps_keeps_fallback():
    JS = torch.tensor([[1e-13, 0.0], [0.0, 1e-11]], dtype=torch.float64)
    fb = torch.tensor([[0.0, 1.0], [0.0, -1.0]], dtype=torch.float64)
    f = normalized_frames(JS, fb)
    assert f.tolist() == [[0.0, 1.0], [0.0, 1.0]]  # below FRAME_EPS = 1e-12: the fallback
    assert normalized_frames(JS, fb, eps=0.0).tolist() == [[1.0, 0.0], [0.0, 1.0]]


def test_normalized_frames_zero_uses_fallback():
    JS = torch.tensor([[3.0, 4.0], [0.0, 0.0]], dtype=torch.float64)
    f = normalized_frames(JS)
    assert torch.allclose(f, torch.tensor([[0.6, 0.8], [1.0, 0.0]], dtype=torch.float64))


# ----------------------------------------------------------------------------- FPS
def test_farthest_point_set_is_spread():
    dom = Domain.from_shape(101, 101)
    b = BSplineBasis(dom, (5, 5))
    col = Collocation(b, n=101, n_always=16, seed=3)
    Zs = col.points[col.always]
    assert len(set(col.always.tolist())) == 16
    d = torch.cdist(Zs, Zs) + torch.eye(16, dtype=torch.float64) * 10
    min_pair = float(d.min())
    # covering radius of Z'' over Z; FPS guarantees min pairwise distance >= covering radius
    cover = float(torch.cdist(col.points, Zs).min(dim=1).values.max())
    assert min_pair >= cover - 1e-12
    # 16 points in the unit square: the optimum spacing is 1/3 for a 4x4 grid; FPS is within 2x
    assert min_pair >= 0.25
    # far better spread than random subsets of the same size
    g = torch.Generator().manual_seed(0)
    rnd = []
    for _ in range(20):
        idx = torch.randperm(col.num_points, generator=g)[:16]
        R = col.points[idx]
        rnd.append(float((torch.cdist(R, R) + torch.eye(16, dtype=torch.float64) * 10).min()))
    assert min_pair > 2.0 * max(rnd)
    # seeded: same seed, same set; the set depends on the seed only through the first point
    assert torch.equal(farthest_point_sampling(col.points, 16, 3).sort().values, col.always)


def test_constrained_is_union_of_active_and_always():
    dom, b = _bar()
    col = Collocation(b, n=50, n_always=8)
    st = ActiveSet(torch.tensor([1, 2, int(col.always[0])]), col.initial().frames)
    u = col.constrained(st)
    assert u.tolist() == sorted(set([1, 2] + col.always.tolist()))


# ----------------------------------------------------------------------------- validation
def test_bad_inputs_raise():
    dom, b = _bar()
    with pytest.raises(TypeError, match="basis"):
        Collocation("nope")
    with pytest.raises(TypeError, match="grid"):
        Collocation(b, grid="fine")
    with pytest.raises(TypeError, match="n"):
        Collocation(b, n=10.5)
    with pytest.raises(ValueError, match="n"):
        Collocation(b, n=1)
    with pytest.raises(ValueError, match="K_high"):
        Collocation(b, n=10, K_high=0.5)
    with pytest.raises(ValueError, match="K_low"):
        Collocation(b, n=10, K_high=2.0, K_low=3.0)
    with pytest.raises(ValueError, match="n_always"):
        Collocation(b, n=10, n_always=-1)
    col = Collocation(b, n=20)
    with pytest.raises(ValueError, match="D"):
        col.local_maxima(torch.ones(3))
    with pytest.raises(ValueError, match="D"):
        col.update(col.initial(), torch.full((col.num_points,), float("nan")), 3.0)
    with pytest.raises(ValueError, match="K"):
        col.update(col.initial(), torch.ones(col.num_points), 0.5)
    with pytest.raises(TypeError, match="active"):
        col.update(None, torch.ones(col.num_points), 3.0)
    with pytest.raises(ValueError, match="theta"):
        col.jacobians(torch.zeros(5, 2))
    with pytest.raises(ValueError, match="JS"):
        col.update(col.initial(), torch.ones(col.num_points), 3.0, JS=torch.zeros(3, 2))


@pytest.mark.parametrize("masked", [False, True])
def test_separable_jacobians_equal_the_sparse_product(masked):
    """Large B-spline lattices take the separable Jacobians; they equal the design's sparse product."""
    import torch

    from torchppm import BSplineBasis, Domain
    from torchppm.collocation import Collocation

    g = torch.Generator().manual_seed(5)
    if masked:
        m = torch.zeros(120, 100, dtype=torch.bool)
        m[10:90, 20:95] = True
        dom = Domain.from_mask(m)
    else:
        dom = Domain.from_shape(120, 100)
    b = BSplineBasis(dom, (9, 11))
    col = Collocation(b, n=48, n_always=4)
    assert col._planes is not None
    th = torch.cat([0.05 * torch.randn(b.n, 2, generator=g, dtype=torch.float64),
                    torch.tensor([[1.1, 0.2], [-0.1, 0.9], [0.3, -0.2]], dtype=torch.float64)])
    th = torch.stack([th, 1.5 * th])
    J = col.jacobians(th)
    col._planes = None
    torch.testing.assert_close(J, col.jacobians(th), rtol=0, atol=1e-13)
