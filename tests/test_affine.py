"""Tests for torchppm.affine: the affine stage's parametrisation, folding and alignment."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy import ndimage

from torchppm import BSplineBasis, PlanarMap
from torchppm.affine import affine_align, affine_jacobian, affine_matrix, centre_of_mass, fold_affine, n_params
from torchppm.domain import Domain
from torchppm.metrics import get_metric
from torchppm.registration import LevelObjective, level_schedule


def texture(n: int, seed: int, pad: int = 24, sigma: float = 3.0) -> np.ndarray:
    """A smooth random ``(n + 2 pad)^2`` canvas in [0, 1]."""
    rng = np.random.default_rng(seed)
    t = ndimage.gaussian_filter(rng.random((n + 2 * pad, n + 2 * pad)), sigma)
    return (t - t.min()) / (t.max() - t.min())


def warp_pair(n: int, M: np.ndarray, seed: int = 0, pad: int = 24):
    """fixed = canvas centre, moving(y) = canvas(A^-1 y) for the pixel affine ``M (2, 3)``
    fixed -> moving; returns float32 tensors (1, 1, n, n)."""
    canvas = texture(n, seed, pad)
    ys, xs = np.mgrid[0:n, 0:n].astype(np.float64)
    A, b = M[:, :2], M[:, 2]
    Ai = np.linalg.inv(A)
    q = np.stack([xs - b[0], ys - b[1]], -1) @ Ai.T
    mv = ndimage.map_coordinates(canvas, [q[..., 1] + pad, q[..., 0] + pad], order=3, mode="mirror")
    fx = canvas[pad:pad + n, pad:pad + n]
    return (torch.tensor(fx, dtype=torch.float32)[None, None], torch.tensor(mv, dtype=torch.float32)[None, None])


def similarity_px(n: int, deg: float, s: float, shift) -> np.ndarray:
    """``(2, 3)`` pixel matrix of f(x) = c + t + s R (x - c), c the image centre."""
    c = np.array([(n - 1) / 2.0, (n - 1) / 2.0])
    a = math.radians(deg)
    A = s * np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    return np.concatenate([A, (c + np.asarray(shift) - A @ c)[:, None]], 1)


def test_affine_matrix_kinds():
    c = torch.tensor([0.5, 0.4], dtype=torch.float64)
    p = torch.tensor([[0.3, 0.1, -0.2]], dtype=torch.float64)
    A = affine_matrix(p, "rigid", c)[0]
    M = A[:, :2]
    assert torch.allclose(M @ M.T, torch.eye(2, dtype=torch.float64), atol=1e-12)
    assert torch.allclose(A[:, :2] @ c + A[:, 2], c + torch.tensor([0.1, -0.2], dtype=torch.float64))
    ps = torch.tensor([[0.0, math.log(1.5), 0.0, 0.0]], dtype=torch.float64)
    assert torch.allclose(affine_matrix(ps, "similarity", c)[0, :, :2], 1.5 * torch.eye(2, dtype=torch.float64))
    pa = torch.tensor([[0.0, math.log(2.0), math.log(0.5), 0.25, 0.0, 0.0]], dtype=torch.float64)
    Ma = affine_matrix(pa, "affine", c)[0, :, :2]
    assert Ma.tolist() == [[2.0, 0.25], [0.0, 0.5]]
    assert [n_params(k) for k in ("rigid", "similarity", "affine")] == [3, 4, 6]
    with pytest.raises(ValueError, match="kind"):
        affine_matrix(p, "projective", c)


@pytest.mark.parametrize("kind", ["rigid", "similarity", "affine"])
def test_affine_jacobian_matches_autograd(kind):
    g = torch.Generator().manual_seed(4)
    c = torch.tensor([0.6, 0.45], dtype=torch.float64)
    for _ in range(3):
        p = 0.5 * torch.randn(n_params(kind), generator=g, dtype=torch.float64)
        ref = torch.autograd.functional.jacobian(lambda q: affine_matrix(q[None], kind, c).reshape(-1), p)
        J = affine_jacobian(p, kind, c)
        assert J.shape == (6, n_params(kind))
        torch.testing.assert_close(J, ref, rtol=1e-12, atol=1e-14)
    with pytest.raises(ValueError, match="kind"):
        affine_jacobian(p, "shear", c)


def test_fold_affine_is_the_same_map():
    b = BSplineBasis(Domain.from_shape(40, 30), (7, 7))
    th = PlanarMap(b).theta().detach().clone()
    th[0, :b.n] = 0.01 * torch.randn(b.n, 2, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    th[0, b.n:] = torch.tensor([[1.05, 0.3], [-0.3, 0.95], [0.1, -0.05]], dtype=torch.float64)
    th2 = fold_affine(b, th)
    m1 = PlanarMap(b, th[:, :b.n], th[:, b.n:].transpose(1, 2))
    m2 = PlanarMap(b, th2[:, :b.n], th2[:, b.n:].transpose(1, 2))
    pts = b.domain.grid(13)
    assert torch.allclose(m1(pts), m2(pts), atol=1e-10)
    assert torch.allclose(m1.jacobian(pts), m2.jacobian(pts), atol=1e-9)
    assert th2[0, b.n:].tolist() == [[1.0, 0.0], [0.0, 1.0], [0.0, 0.0]]


def test_centre_of_mass():
    img = torch.zeros(1, 1, 17, 33)
    img[0, 0, 4, 8] = 2.0
    img[0, 0, 12, 24] = 2.0
    com = centre_of_mass(img, Domain.from_shape(17, 33))
    assert torch.allclose(com, torch.tensor([[16 / 32, 8 / 32]], dtype=torch.float64))


@pytest.mark.parametrize("kind", ["rigid", "similarity", "affine"])
def test_affine_align_recovers_a_similarity(kind):
    n = 64
    scale = 1.0 if kind == "rigid" else 1.08
    M = similarity_px(n, 20.0, scale, (4.0, -3.0))
    fx, mv = warp_pair(n, M, seed=1)
    dom = Domain.from_shape(n, n)
    specs = level_schedule(dom, "bspline", 7, 2)
    objs = [LevelObjective(s, fx, mv, None, get_metric("ncc"), False, 0.0, overlap=True) for s in specs]
    A, hist = affine_align(objs, [s.basis for s in specs], dom, kind, 1)
    got = dom.affine_to_pixel(A)[0].numpy()
    ys, xs = np.mgrid[0:n, 0:n].astype(np.float64)
    P = np.stack([xs, ys, np.ones_like(xs)], -1)
    err = np.linalg.norm(P @ got.T - P @ M.T, axis=-1)
    assert err.mean() < 0.3, (got, M)
    assert len(hist) == 2 and all(h["iterations"] >= 1 for h in hist)


def test_start_search_keeps_each_pair_s_best_starts():
    # two pairs of the batch rotated by +35 and -40 degrees: the start search prunes to each
    # pair's START_KEEP best starts after START_PRUNE_AFTER steps (different ones per pair) and
    # both alignments are recovered
    from torchppm import affine as AF

    n = 64
    Ms = [similarity_px(n, 35.0, 1.0, (3.0, 2.0)), similarity_px(n, -40.0, 1.0, (-2.0, 4.0))]
    pairs = [warp_pair(n, M, seed=3) for M in Ms]
    fx = torch.cat([p[0] for p in pairs]); mv = torch.cat([p[1] for p in pairs])
    dom = Domain.from_shape(n, n)
    specs = level_schedule(dom, "bspline", 7, 2)
    objs = [LevelObjective(s, fx, mv, None, get_metric("ncc"), False, 0.0, overlap=True) for s in specs]
    assert AF.START_KEEP < 2 * len(AF._START_ANGLES_DEG) and AF.START_PRUNE_AFTER < AF.START_ITERS
    A, _ = affine_align(objs, [s.basis for s in specs], dom, "rigid", 2)
    ys, xs = np.mgrid[0:n, 0:n].astype(np.float64)
    P = np.stack([xs, ys, np.ones_like(xs)], -1)
    for b, M in enumerate(Ms):
        got = dom.affine_to_pixel(A)[b].numpy()
        assert np.linalg.norm(P @ got.T - P @ M.T, axis=-1).mean() < 0.3, (b, got, M)
