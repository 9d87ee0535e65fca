"""Tests for torchppm.domain: model frame, conversions, grids, collocation fill distance."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import cKDTree

from torchppm.domain import CollocationGrid, Domain, mesh

SHAPES = [(37, 53), (53, 37), (64, 64), (2, 9), (100, 3)]


def _gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _pixel_centres(H: int, W: int) -> torch.Tensor:
    """(H*W, 2) pixel coordinates (x, y), row-major."""
    ys, xs = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64),
                            indexing="ij")
    return torch.stack([xs.reshape(-1), ys.reshape(-1)], -1)


def _disk(H: int = 40, W: int = 31) -> np.ndarray:
    yy, xx = np.mgrid[:H, :W]
    return (xx - 15) ** 2 + (yy - 20) ** 2 <= 12 ** 2


def _ell(H: int = 40, W: int = 31) -> np.ndarray:
    m = np.zeros((H, W), bool)
    m[5:35, 3:12] = True
    m[25:35, 3:28] = True
    return m


# ---------------------------------------------------------------------------- model frame
@pytest.mark.parametrize("H,W", SHAPES)
def test_model_frame(H, W):
    dom = Domain.from_shape(H, W)
    s = max(H, W) - 1
    assert dom.shape == (H, W)
    assert dom.scale == float(s)
    assert dom.extent == pytest.approx(((W - 1) / s, (H - 1) / s), abs=0, rel=1e-15)
    assert max(dom.extent) == 1.0  # the longer side is one model unit
    assert dom.diameter == pytest.approx(math.hypot((W - 1) / s, (H - 1) / s), rel=1e-15)


@pytest.mark.parametrize("H,W", SHAPES)
def test_pixel_model_normalized_corners(H, W):
    dom = Domain.from_shape(H, W)
    corners_px = torch.tensor([[0.0, 0.0], [W - 1, 0.0], [0.0, H - 1], [W - 1, H - 1]], dtype=torch.float64)
    model = dom.pixel_to_model(corners_px)
    xm, ym = dom.extent
    torch.testing.assert_close(model, torch.tensor([[0, 0], [xm, 0], [0, ym], [xm, ym]], dtype=torch.float64),
                               rtol=0, atol=1e-15)
    norm = dom.model_to_normalized(model)
    torch.testing.assert_close(norm, torch.tensor([[-1.0, -1], [1, -1], [-1, 1], [1, 1]], dtype=torch.float64),
                               rtol=0, atol=1e-15)


@pytest.mark.parametrize("H,W", SHAPES)
def test_normalized_matches_grid_sample_convention(H, W):
    """model_to_normalized(pixel / s) == 2 px / (W - 1) - 1 (align_corners=True) for every pixel."""
    dom = Domain.from_shape(H, W)
    px = _pixel_centres(H, W)
    norm = dom.model_to_normalized(dom.pixel_to_model(px))
    ref = torch.stack([2 * px[:, 0] / (W - 1) - 1, 2 * px[:, 1] / (H - 1) - 1], -1)
    torch.testing.assert_close(norm, ref, rtol=0, atol=4e-16)
    # and the same as torch's identity grid for align_corners=True
    ag = F.affine_grid(torch.tensor([[[1.0, 0, 0], [0, 1, 0]]], dtype=torch.float64), (1, 1, H, W),
                       align_corners=True)[0].reshape(-1, 2)
    torch.testing.assert_close(norm, ag, rtol=0, atol=4e-16)


@settings(max_examples=60, deadline=None)
@given(H=st.integers(2, 5000), W=st.integers(2, 5000), seed=st.integers(0, 2 ** 31 - 1))
def test_round_trips_property(H, W, seed):
    dom = Domain.from_shape(H, W)
    g = _gen(seed)
    px = (torch.rand(50, 2, generator=g, dtype=torch.float64) * 1.4 - 0.2) * torch.tensor([W - 1.0, H - 1.0])
    model = dom.pixel_to_model(px)
    torch.testing.assert_close(model * dom.scale, px, rtol=1e-15, atol=1e-12)
    torch.testing.assert_close(dom.model_to_pixel(model), px, rtol=1e-15, atol=1e-12)
    norm = dom.model_to_normalized(model)
    torch.testing.assert_close(dom.normalized_to_model(norm), model, rtol=0, atol=1e-14)
    # batch dimensions are kept
    assert dom.model_to_normalized(model.reshape(5, 10, 2)).shape == (5, 10, 2)


def test_conversions_accept_lists_and_ints():
    dom = Domain.from_shape(11, 21)
    out = dom.pixel_to_model([[20, 10], [0, 0]])
    assert out.dtype == torch.float64
    torch.testing.assert_close(out, torch.tensor([[1.0, 0.5], [0.0, 0.0]], dtype=torch.float64))
    out = dom.pixel_to_model(torch.tensor([[20, 10]]))
    torch.testing.assert_close(out, torch.tensor([[1.0, 0.5]], dtype=torch.float64))
    # float32 stays float32
    assert dom.model_to_normalized(torch.zeros(3, 2)).dtype == torch.float32


# ---------------------------------------------------------------------------- grids
def test_grid_ordering_row_major():
    dom = Domain.from_shape(37, 53)
    nx, ny = 7, 5
    xs, ys = dom.grid_axes(nx, ny)
    assert xs.shape == (nx,) and ys.shape == (ny,)
    assert xs[0] == 0 and ys[0] == 0
    assert float(xs[-1]) == pytest.approx(dom.extent[0], abs=1e-15)
    assert float(ys[-1]) == pytest.approx(dom.extent[1], abs=1e-15)
    torch.testing.assert_close(torch.diff(xs), torch.full((nx - 1,), dom.extent[0] / (nx - 1), dtype=torch.float64))
    P = dom.grid(nx, ny)
    assert P.shape == (ny * nx, 2)
    k = torch.arange(ny * nx)
    torch.testing.assert_close(P[:, 0], xs[k % nx], rtol=0, atol=0)  # x inner
    torch.testing.assert_close(P[:, 1], ys[k // nx], rtol=0, atol=0)  # y outer
    # P[1] moved along x, P[nx] along y
    assert P[1, 1] == 0 and P[1, 0] > 0 and P[nx, 0] == 0 and P[nx, 1] > 0
    assert dom.grid(6).shape == (36, 2)
    assert dom.grid(4, dtype=torch.float32).dtype == torch.float32
    torch.testing.assert_close(mesh(xs, ys), P, rtol=0, atol=0)


@pytest.mark.parametrize("H,W", SHAPES)
def test_pixel_grid_native_is_pixels_over_s(H, W):
    dom = Domain.from_shape(H, W)
    G = dom.pixel_grid()
    torch.testing.assert_close(G, _pixel_centres(H, W) / dom.scale, rtol=0, atol=2.3e-16)
    assert dom.pixel_grid((5, 4)).shape == (20, 2)


# ---------------------------------------------------------------------------- contains
def test_contains_rectangle():
    dom = Domain.from_shape(11, 21)
    xm, ym = dom.extent
    p = torch.tensor([[0, 0], [xm, ym], [0.5, 0.25], [-1e-6, 0.1], [0.1, ym + 1e-6], [xm + 1e-6, 0]],
                     dtype=torch.float64)
    assert dom.contains(p).tolist() == [True, True, True, False, False, False]


@pytest.mark.parametrize("maker", [_disk, _ell])
def test_contains_mask_pixel_cells(maker):
    mask = maker()
    dom = Domain.from_mask(mask)
    px = _pixel_centres(*mask.shape)
    # pixel centres are inside exactly for the mask's pixels
    inside = dom.contains(px / dom.scale).reshape(mask.shape)
    assert torch.equal(inside, torch.from_numpy(mask))
    # the closed cells: corners and edge midpoints of mask pixels are inside
    iy, ix = np.nonzero(mask)
    for ox, oy in [(-0.5, -0.5), (0.5, 0.5), (0.5, 0.0), (0.0, -0.5), (0.4999, -0.4999)]:
        q = torch.from_numpy(np.stack([ix + ox, iy + oy], 1).astype(np.float64)) / dom.scale
        assert bool(dom.contains(q).all())


# ---------------------------------------------------------------------------- collocation: rectangle
def _max_nearest(cg: CollocationGrid, pts: torch.Tensor) -> float:
    d, _ = cKDTree(cg.points.numpy()).query(pts.numpy())
    return float(d.max())


@pytest.mark.parametrize("H,W,n", [(37, 53, 5), (37, 53, 12), (53, 37, 30), (64, 64, 9), (100, 3, 7)])
def test_collocation_rectangle_fill_distance(H, W, n):
    dom = Domain.from_shape(H, W)
    cg = dom.collocation_grid(n=n)
    ny, nx = cg.shape
    xm, ym = dom.extent
    assert max(nx, ny) == n
    assert len(cg) == nx * ny and cg.index is None
    dx, dy = cg.spacing
    assert dx == pytest.approx(xm / (nx - 1), rel=1e-15) and dy == pytest.approx(ym / (ny - 1), rel=1e-15)
    assert max(dx, dy) <= 1.0 / (n - 1) * (1 + 1e-12)
    assert cg.fill_distance == pytest.approx(0.5 * math.hypot(dx, dy), rel=1e-15)
    # the grid spans the rectangle exactly
    torch.testing.assert_close(cg.points.min(0).values, torch.zeros(2, dtype=torch.float64), rtol=0, atol=0)
    torch.testing.assert_close(cg.points.max(0).values, torch.tensor([xm, ym], dtype=torch.float64),
                               rtol=0, atol=1e-15)
    torch.testing.assert_close(mesh(cg.xs, cg.ys), cg.points, rtol=0, atol=1e-15)
    # measured: max over dense random points of the distance to Z is <= h and close to it
    g = _gen(n)
    q = torch.rand(200_000, 2, generator=g, dtype=torch.float64) * torch.tensor([xm, ym])
    measured = _max_nearest(cg, q)
    assert measured <= cg.fill_distance * (1 + 1e-12)
    assert measured >= 0.97 * cg.fill_distance
    # the cell centres attain it
    centres = torch.stack(torch.meshgrid((cg.xs[:-1] + cg.xs[1:]) / 2, (cg.ys[:-1] + cg.ys[1:]) / 2,
                                         indexing="xy"), -1).reshape(-1, 2)
    assert _max_nearest(cg, centres) == pytest.approx(cg.fill_distance, rel=1e-12)


def test_collocation_rectangle_spacing_argument():
    dom = Domain.from_shape(37, 53)
    cg = dom.collocation_grid(spacing=0.07)
    assert max(cg.spacing) <= 0.07
    ny, nx = cg.shape
    # the coarsest grid not exceeding the spacing
    assert dom.extent[0] / (nx - 2) > 0.07 and dom.extent[1] / (ny - 2) > 0.07
    # a spacing larger than the domain still gives a 2 x 2 grid
    assert dom.collocation_grid(spacing=5.0).shape == (2, 2)


# ---------------------------------------------------------------------------- collocation: masks
@pytest.mark.parametrize("maker", [_disk, _ell])
@pytest.mark.parametrize("spacing", [0.2, 0.05, 0.013])
def test_collocation_mask_fill_distance(maker, spacing):
    mask = maker()
    dom = Domain.from_mask(mask)
    cg = dom.collocation_grid(spacing=spacing)
    h = cg.fill_distance
    assert h == pytest.approx(spacing / math.sqrt(2.0), rel=1e-15)
    assert cg.spacing == (spacing, spacing)
    # index / xs / ys describe the points
    full = mesh(cg.xs, cg.ys)
    assert full.shape[0] == cg.shape[0] * cg.shape[1]
    torch.testing.assert_close(full[cg.index], cg.points, rtol=0, atol=1e-15)
    # dense random points of Omega (union of closed pixel cells), plus every cell corner
    half = 0.5 / dom.scale
    xm, ym = dom.extent
    g = _gen(int(spacing * 1000))
    q = torch.rand(300_000, 2, generator=g, dtype=torch.float64) * torch.tensor([xm + 2 * half, ym + 2 * half]) - half
    q = q[dom.contains(q)]
    assert q.shape[0] > 50_000
    iy, ix = np.nonzero(mask)
    corners = torch.from_numpy(np.concatenate([np.stack([ix + a, iy + b], 1) for a in (-.5, .5) for b in (-.5, .5)])
                               .astype(np.float64)) / dom.scale
    measured = _max_nearest(cg, torch.cat([q, corners]))
    assert measured <= h * (1 + 1e-12)
    assert measured >= 0.95 * h  # the bound is tight: some cell centre lies in Omega
    # every collocation point is a corner of a cell that meets Omega: within one cell diagonal of it
    d_to_omega, _ = cKDTree(q.numpy()).query(cg.points.numpy())
    assert float(d_to_omega.max()) <= math.sqrt(2.0) * spacing + 2 * half


def test_collocation_mask_thin_and_single_pixel():
    """Features thinner than the spacing (a diagonal line, one pixel) are still covered."""
    for mask in [np.eye(9, 12, dtype=bool), np.pad(np.ones((1, 1), bool), ((3, 4), (5, 2)))]:
        dom = Domain.from_mask(mask)
        for spacing in [0.3, 0.05, 0.01]:
            cg = dom.collocation_grid(spacing=spacing)
            half = 0.5 / dom.scale
            xm, ym = dom.extent
            g = _gen(7)
            q = torch.rand(100_000, 2, generator=g, dtype=torch.float64) * torch.tensor(
                [xm + 2 * half, ym + 2 * half]) - half
            q = q[dom.contains(q)]
            iy, ix = np.nonzero(mask)
            corners = torch.from_numpy(np.concatenate(
                [np.stack([ix + a, iy + b], 1) for a in (-.5, .5) for b in (-.5, .5)]).astype(np.float64)) / dom.scale
            assert _max_nearest(cg, torch.cat([q, corners])) <= cg.fill_distance * (1 + 1e-12)


def test_collocation_mask_with_n():
    dom = Domain.from_mask(_disk())
    cg = dom.collocation_grid(n=11)
    assert cg.spacing[0] == pytest.approx(max(dom.extent) / 10, rel=1e-15)
    assert cg.fill_distance == pytest.approx(cg.spacing[0] / math.sqrt(2), rel=1e-15)
    assert cg.points.dtype == torch.float64
    assert dom.collocation_grid(n=11, dtype=torch.float32).points.dtype == torch.float32


def test_from_mask_accepts_numpy_torch_and_float():
    m = _ell()
    a = Domain.from_mask(m)
    b = Domain.from_mask(torch.from_numpy(m))
    c = Domain.from_mask(m.astype(np.float32))
    d = Domain.from_mask(m.astype(np.uint8))
    for dom in (a, b, c, d):
        assert dom.shape == m.shape and dom.mask.dtype == torch.bool
        assert torch.equal(dom.mask, torch.from_numpy(m))
    assert a.describe() == {"height": 40, "width": 31, "masked": True}
    assert Domain.from_shape(4, 5).describe() == {"height": 4, "width": 5, "masked": False}


# ---------------------------------------------------------------------------- errors
@pytest.mark.parametrize("call,word", [
    (lambda: Domain.from_mask(np.zeros((4, 4), bool)), "mask"),
    (lambda: Domain.from_mask(np.zeros((4, 4))), "mask"),
    (lambda: Domain.from_mask(np.ones(4, bool)), "mask"),
    (lambda: Domain.from_mask(np.ones((2, 3, 4), bool)), "mask"),
    (lambda: Domain.from_mask(np.full((4, 4), np.nan)), "mask"),
    (lambda: Domain.from_mask(np.ones((1, 4), bool)), "height"),
    (lambda: Domain(4, 4, torch.ones(3, 4, dtype=torch.bool)), "mask"),
    (lambda: Domain(4, 4, torch.ones(4, 4)), "mask"),
    (lambda: Domain.from_shape(1, 7), "height"),
    (lambda: Domain.from_shape(7, 0), "width"),
    (lambda: Domain.from_shape(-3, 7), "height"),
    (lambda: Domain.from_shape(2.5, 7), "height"),
    (lambda: Domain.from_shape("x", 7), "height"),
    (lambda: Domain.from_shape(7, float("nan")), "width"),
    (lambda: Domain(4.0, 4), "height"),
    (lambda: Domain.from_shape(5, 5).collocation_grid(n=1), "n"),
    (lambda: Domain.from_mask(_disk()).collocation_grid(n=1), "n"),
    (lambda: Domain.from_shape(5, 5).collocation_grid(spacing=0), "spacing"),
    (lambda: Domain.from_shape(5, 5).collocation_grid(spacing=-0.1), "spacing"),
    (lambda: Domain.from_shape(5, 5).collocation_grid(spacing=float("nan")), "spacing"),
    (lambda: Domain.from_mask(_disk()).collocation_grid(spacing=0), "spacing"),
    (lambda: Domain.from_shape(5, 5).collocation_grid(), "n or spacing"),
    (lambda: Domain.from_shape(5, 5).collocation_grid(n=3, spacing=0.1), "n or spacing"),
    (lambda: Domain.from_shape(5, 5).grid(1), "nx"),
    (lambda: Domain.from_shape(5, 5).grid_axes(3, 1), "ny"),
    (lambda: Domain.from_shape(5, 5).pixel_to_model(torch.zeros(3)), "points"),
    (lambda: Domain.from_shape(5, 5).model_to_normalized(torch.zeros(4, 3)), "points"),
    (lambda: Domain.from_shape(5, 5).contains(torch.zeros(4, 1)), "points"),
])
def test_bad_inputs_raise(call, word):
    with pytest.raises(ValueError, match=word):
        call()


def test_from_shape_accepts_integral_values():
    assert Domain.from_shape(np.int64(5), 6.0).shape == (5, 6)


# ---------------------------------------------------------------------------- physical spacing
def test_spacing_frame_and_conversions():
    d = Domain.from_shape(33, 65, spacing=(0.5, 2.0))  # physical 32 x 64
    assert d.unit == 64.0 and d.extent == (0.5, 1.0) and d.pixel_scale == (128.0, 32.0)
    px = torch.tensor([[10.0, 4.0], [64.0, 32.0]], dtype=torch.float64)
    assert torch.allclose(d.model_to_pixel(d.pixel_to_model(px)), px)
    assert torch.allclose(d.physical_to_model(d.pixel_to_physical(px)), d.pixel_to_model(px))
    assert torch.allclose(d.physical_to_pixel(d.pixel_to_physical(px)), px)
    # a physical rotation written in pixels and back in model units is a rotation
    a = 0.3
    R = torch.tensor([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]], dtype=torch.float64)
    S = torch.diag(torch.tensor([0.5, 2.0], dtype=torch.float64))
    M_px = torch.cat([torch.linalg.inv(S) @ R @ S, torch.tensor([[3.0], [1.0]], dtype=torch.float64)], 1)
    M_model = d.affine_to_model(M_px)
    assert torch.allclose(M_model[:, :2], R, atol=1e-12)
    assert torch.allclose(d.affine_to_pixel(M_model), M_px, atol=1e-12)
    # the pixel lattice and grid_sample coordinates follow the spacing
    pg = d.pixel_grid()
    assert torch.allclose(d.model_to_pixel(pg).reshape(33, 65, 2)[5, 7], torch.tensor([7.0, 5.0], dtype=torch.float64))
    assert torch.allclose(d.model_to_normalized(torch.tensor([[0.5, 1.0]], dtype=torch.float64)),
                          torch.tensor([[1.0, 1.0]], dtype=torch.float64))


def test_square_spacing_keeps_the_numbers():
    a, b = Domain.from_shape(20, 30), Domain.from_shape(20, 30, spacing=(2.5, 2.5))
    assert a.extent == b.extent and a.scale == b.scale and a.pixel_scale == (29.0, 29.0)
    p = torch.rand(5, 2, dtype=torch.float64, generator=_gen(0))
    assert torch.equal(a.pixel_to_model(p), b.pixel_to_model(p))


@pytest.mark.parametrize("sp, err", [((0.0, 1.0), ValueError), ((1.0, float("nan")), ValueError),
                                     ((1.0, 2.0, 3.0), ValueError), ("11", TypeError), (1.0, TypeError),
                                     ((True, 1.0), TypeError)])
def test_bad_spacing(sp, err):
    with pytest.raises(err, match="spacing"):
        Domain.from_shape(8, 8, spacing=sp)


def test_spacing_with_mask_refused():
    m = torch.ones(8, 8, dtype=torch.bool)
    with pytest.raises(ValueError, match="spacing"):
        Domain(8, 8, m, spacing=(1.0, 2.0))
