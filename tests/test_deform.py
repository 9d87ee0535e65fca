"""Tests for torchppm.deform: Algorithm 1 on a bar (B-splines) and a square (TPS), frames,
hard-constraint infeasibility, certification strategies, inverse maps and image drawing."""
from __future__ import annotations

import math

import pytest
import torch

from torchppm import BSplineBasis, Domain, PlanarMap
from torchppm.bases.tps import TPSBasis
from torchppm.collocation import normalized_frames
from torchppm.deform import Deformer, StepReport, check_handles
from torchppm.distortion import conformal, determinant, isometric, similarity_parts
from torchppm.socp import InfeasibleError
from torchppm.warp import deform_image


@pytest.fixture(autouse=True)
def _one_thread():
    """The per-step work is many small tensor ops; on an oversubscribed 2-core machine torch's
    intra-op threads make each of them ~100x slower. Restored after every test."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _R(a: float) -> torch.Tensor:
    return torch.tensor([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]], dtype=torch.float64)


# ----------------------------------------------------------------------------- the bar (Fig. 5)
BAR = Domain.from_shape(64, 256)
XM, YM = BAR.extent


def bar_basis() -> BSplineBasis:
    return BSplineBasis(BAR, (6, 6))


def bar_u_handles():
    """Left end fixed, right end rotated by 180 degrees and brought back over the bar (a U)."""
    src = torch.tensor([[0.02, 0.02], [0.02, YM - 0.02], [XM - 0.02, 0.02], [XM - 0.02, YM - 0.02]],
                       dtype=torch.float64)
    dst = src.clone()
    c = torch.tensor([XM, YM / 2], dtype=torch.float64)
    for i in (2, 3):
        dst[i] = torch.tensor([0.1, -0.35], dtype=torch.float64) + _R(math.pi) @ (src[i] - c)
    return src, dst


def dense_jacobians(pmap: PlanarMap, n: int = 400) -> torch.Tensor:
    xs, ys = pmap.domain.grid_axes(n, n)
    _, J = pmap.evaluate_grid(xs, ys)
    return J.detach()[0].reshape(-1, 2, 2)


@pytest.fixture(scope="module")
def bar_iso():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        d = Deformer(bar_basis(), K=3.0, kind="iso", energy="arap", lam=1e-2)
        src, dst = bar_u_handles()
        d.solve(src, dst)
    finally:
        torch.set_num_threads(n)
    return d


def test_bar_iso_K3_bounded_on_Z_and_injective_on_dense_grid(bar_iso):
    d = bar_iso
    assert d.converged
    D = d.collocation.distortion(d.pmap)[0]
    assert float(D.max()) <= 3.0
    J = dense_jacobians(d.pmap)
    assert float(determinant(J).min()) > 0.05
    # between collocation points the bound may be exceeded a little, not much
    assert float(isometric(J).max()) < 3.2
    # the handles are nearly met: the U is really bent (right end moved by ~0.9 model units)
    src, dst = bar_u_handles()
    res = torch.linalg.vector_norm(d.pmap(src).detach() - dst, dim=-1)
    assert float(res.max()) < 0.15
    assert float(torch.linalg.vector_norm(dst[2] - src[2])) > 0.8
    # reports: every step solved, the last map satisfies the bound
    reps = d.reports
    assert 1 <= len(reps) <= 20 and all(isinstance(r, StepReport) for r in reps)
    assert all(r.status in ("solved", "almost_solved") for r in reps)
    assert reps[0].active == 16  # first step: only the farthest-point set Z''
    assert max(r.active for r in reps) > 16  # local maxima were activated
    assert all(r.seconds >= r.solve_seconds > 0 for r in reps)
    if not d.kept_previous:
        assert reps[-1].violations == 0 and reps[-1].max_distortion <= 3.0
    assert reps[-1].as_dict()["status"] in ("solved", "almost_solved")


def test_step_report_as_dict_is_strict_json():
    import dataclasses
    import json

    r = StepReport(step=1, active=16, inserted=0, removed=0, status="max_iterations", ok=False, iterations=3,
                   solve_seconds=0.1, setup_seconds=0.01, seconds=0.2, max_distortion=float("inf"),
                   violations=2, objective=float("nan"), min_det=-0.5, moved=float("nan"))
    d = r.as_dict()
    assert d["max_distortion"] is None and d["objective"] is None and d["moved"] is None
    assert d["min_det"] == -0.5 and d["status"] == "max_iterations" and d["ok"] is False
    assert set(d) == {f.name for f in dataclasses.fields(StepReport)}
    json.dumps(d, allow_nan=False)


def test_bar_unconstrained_folds():
    d = Deformer(bar_basis(), K=None, energy="arap", lam=1e-2)
    src, dst = bar_u_handles()
    pm = d.solve(src, dst)
    J = dense_jacobians(pm)
    assert float(determinant(J).min()) < -0.02  # a fold
    assert d.reports[-1].violations == 0 and d.reports[-1].active == 0
    # without constraints the handles are met (the fold is the price)
    assert float(torch.linalg.vector_norm(pm(src).detach() - dst, dim=-1).max()) < 1e-6


def test_bar_conformal_K3():
    d = Deformer(bar_basis(), K=3.0, kind="conf", energy="arap", lam=1e-2)
    src, dst = bar_u_handles()
    pm = d.solve(src, dst)
    assert d.converged
    assert float(d.collocation.distortion(pm, "conf")[0].max()) <= 3.0
    J = dense_jacobians(pm)
    assert float(determinant(J).min()) > 0.0
    assert float(conformal(J).max()) < 3.3
    # (28b) keeps sigma >= delta at the points
    Jz = d.collocation.jacobians(pm)[0]
    assert float(torch.linalg.svdvals(Jz)[:, 1].min()) >= d.delta * (1 - 1e-6)


def test_frames_after_a_step_are_eq27(bar_iso):
    d = Deformer(bar_basis(), K=3.0, energy="arap", lam=1e-2, max_steps=1)
    src, dst = bar_u_handles()
    dst = src + 0.15 * (dst - src)  # a small move: the first step already satisfies the bound
    pm, rep = d.step(src, dst)
    assert rep.ok and rep.violations == 0
    idx = d.collocation.constrained(d.state)
    JS, _ = similarity_parts(pm.jacobian(d.collocation.points[idx]).detach())
    expect = JS / torch.linalg.vector_norm(JS, dim=-1, keepdim=True)
    assert torch.allclose(d.state.frames[idx], expect, atol=1e-12)
    # the ARAP frames follow the map too (closest rotations at the ARAP points)
    JSa, _ = similarity_parts(pm.jacobian(d.socp.arap_points).detach())
    assert torch.allclose(d.arap_frames, normalized_frames(JSa), atol=1e-12)
    # not the rest frames any more
    assert float((d.state.frames[idx] - torch.tensor([1.0, 0.0], dtype=torch.float64)).abs().max()) > 1e-3


def test_warm_start_continues_from_the_previous_map(bar_iso):
    d = Deformer(bar_basis(), K=3.0, energy="arap", lam=1e-2)
    src, dst = bar_u_handles()
    half = src + 0.5 * (dst - src)
    d.solve(src, half)
    assert d.converged
    first = d.reports
    d.solve(src, half)  # again: continues from the map, active set and frames it left
    again = d.reports
    assert d.converged
    assert again[0].active > 16
    assert first[0].moved > 0.3 and again[0].moved < 0.05
    d.solve(src, dst)  # then move on: the U
    assert d.converged
    assert float(d.collocation.distortion(d.pmap)[0].max()) <= 3.0
    assert float(determinant(dense_jacobians(d.pmap, 200)).min()) > 0


def test_not_converged_keeps_the_map_from_before_the_call():
    d = Deformer(bar_basis(), K=3.0, energy="arap", lam=1e-2, max_steps=2)
    src, dst = bar_u_handles()
    pm = d.solve(src, dst)  # two steps from rest: both still fold
    assert all(r.violations > 0 for r in d.reports)
    assert not d.converged and d.kept_previous
    assert torch.equal(pm.theta().detach(), PlanarMap(bar_basis()).theta())  # the rest pose
    assert len(d.collocation.constrained(d.state)) > 16  # the active set grew: calling again continues


def test_solver_failure_keeps_the_map_and_reports_the_status():
    # two interior-point iterations cannot solve the cone program
    d = Deformer(bar_basis(), K=3.0, collocation=60, solver_settings={"max_iter": 2})
    src, dst = bar_u_handles()
    th = d.pmap.theta().detach().clone()
    pm = d.solve(src, dst)
    assert len(d.reports) == 1
    rep = d.reports[0]
    assert not rep.ok and rep.status == "max_iterations"
    assert not d.converged
    assert torch.equal(pm.theta().detach(), th)
    assert rep.max_distortion == pytest.approx(1.0) and rep.violations == 0  # the kept map
    # unconstrained too: a failed solve is never "converged"
    d = Deformer(bar_basis(), K=None, collocation=60, solver_settings={"max_iter": 2})
    d.solve(src, dst)
    assert not d.reports[0].ok and not d.converged


# ----------------------------------------------------------------------------- TPS square (Fig. 8)
SQUARE = Domain.from_shape(101, 101)


def tps_handles(angle_deg: float = 150.0):
    c = torch.tensor([0.5, 0.5], dtype=torch.float64)
    mid = torch.tensor([[0.375, 0.5], [0.625, 0.5]], dtype=torch.float64)
    bnd = torch.tensor([[0, 0], [0.5, 0], [1, 0], [0, 0.5], [1, 0.5], [0, 1], [0.5, 1], [1, 1]],
                       dtype=torch.float64)
    src = torch.cat([mid, bnd])
    dst = src.clone()
    dst[:2] = c + (mid - c) @ _R(math.radians(angle_deg)).T
    return src, dst


@pytest.mark.parametrize("K", [None, 3.0, 5.0])
def test_tps_square_fig8(K):
    # E_pos + lam E_bh; lam = 1e-3 in model units (the paper's 1e-1 is in its own units)
    basis = TPSBasis(SQUARE, grid=(5, 5))
    d = Deformer(basis, K=K, kind="iso", energy="biharmonic", lam=1e-3, collocation=100)
    src, dst = tps_handles()
    pm = d.solve(src, dst)
    J = dense_jacobians(pm)
    det_min = float(determinant(J).min())
    if K is None:
        assert det_min < -0.5  # the middle sub-square folds over
        assert float(torch.linalg.vector_norm(pm(src).detach() - dst, dim=-1).max()) < 1e-6
    else:
        assert d.converged
        assert float(d.collocation.distortion(pm)[0].max()) <= K
        assert det_min > 0.05
        assert float(isometric(J).max()) < 1.1 * K


# ----------------------------------------------------------------------------- hard constraints
def test_hard_constraints_infeasible_raise_and_keep_the_map():
    d = Deformer(bar_basis(), K=2.0, positional="hard", collocation=40)
    src = torch.tensor([[0.4, YM / 2], [0.6, YM / 2]], dtype=torch.float64)
    d.solve(src, src + torch.tensor([[-0.02, 0.0], [0.02, 0.0]], dtype=torch.float64))
    assert d.converged
    # feasible hard handles are met exactly
    assert float((d.pmap(src).detach() - src - torch.tensor([[-0.02, 0.0], [0.02, 0.0]])).abs().max()) < 1e-7
    th = d.pmap.theta().detach().clone()
    state = d.state
    # pulling the handles apart by a factor 4 > K = 2 cannot be done with Sigma <= 2
    with pytest.raises(InfeasibleError):
        d.solve(src, src + torch.tensor([[-0.3, 0.0], [0.3, 0.0]], dtype=torch.float64))
    assert torch.equal(d.pmap.theta().detach(), th)
    assert d.state is state


# ----------------------------------------------------------------------------- certificates, inverse
def test_certify_strategies_and_inverse_round_trip():
    d = Deformer(bar_basis(), K=2.0)
    src = torch.tensor([[0.02, 0.02], [0.02, YM - 0.02], [XM - 0.02, 0.02], [XM - 0.02, YM - 0.02],
                        [0.5, YM / 2]], dtype=torch.float64)
    dst = src.clone()
    dst[4, 1] += 0.08
    pm = d.solve(src, dst)
    assert d.converged
    c1 = d.certify()  # strategy 1
    assert c1.certified and c1.globally_injective and c1.k_max < 3.0
    c2 = d.certify(K_max=3.0, strategy=2)
    assert c2.certified and c2.k_max <= 3.0 and c2.fill_distance > c1.fill_distance * 0.1
    # inverse round trip on the certified map
    g = torch.Generator().manual_seed(0)
    x = torch.rand(2000, 2, generator=g, dtype=torch.float64) * torch.tensor([XM, YM], dtype=torch.float64)
    y = pm(x).detach()
    xr = pm.inverse(y)
    assert float(torch.linalg.vector_norm(xr - x, dim=-1).max()) < 1e-6
    # strategy 3: the bound on the points for K_max = 3 at the collocation fill distance
    c3 = d.certify(K_max=3.0, strategy=3)
    assert 1.0 < d.K < 3.0
    assert c3.certified and c3.k_max <= 3.0
    assert float(d.collocation.distortion(d.pmap)[0].max()) <= d.K


def test_certify_bad_arguments():
    d = Deformer(bar_basis(), K=2.0, collocation=30)
    with pytest.raises(ValueError, match="strategy"):
        d.certify(strategy=4)
    with pytest.raises(ValueError, match="K_max"):
        d.certify(strategy=2)
    with pytest.raises(ValueError, match="src"):
        d.certify(K_max=3.0, strategy=3)  # no handles solved yet


def test_certify_strongly_bent_bar(bar_iso):
    c = bar_iso.certify()
    assert c.certified and c.globally_injective
    x = torch.rand(2000, 2, generator=torch.Generator().manual_seed(1), dtype=torch.float64) \
        * torch.tensor([XM, YM], dtype=torch.float64)
    xr = bar_iso.pmap.inverse(bar_iso.pmap(x).detach())
    assert float(torch.linalg.vector_norm(xr - x, dim=-1).max()) < 1e-6


# ----------------------------------------------------------------------------- images
def test_deform_image_identity_reproduces_the_image():
    dom = Domain.from_shape(32, 48)
    pm = PlanarMap(BSplineBasis(dom, (6, 6)))
    img = torch.rand(3, 32, 48, generator=torch.Generator().manual_seed(0))
    out = deform_image(img, pm)
    assert out.shape == (1, 4, 32, 48) and out.dtype == img.dtype
    assert float((out[0, :3] - img).abs().max()) < 1e-6
    assert float(out[0, 3].min()) == 1.0
    # RGBA: the alpha channel defines the shape and is carried over
    a = (torch.rand(32, 48, generator=torch.Generator().manual_seed(1)) > 0.5).float()
    rgba = torch.cat([img, a[None]], 0)
    out = deform_image(rgba, pm)
    assert out.shape == (1, 4, 32, 48)
    assert float((out[0, 3] - a).abs().max()) < 1e-6
    assert float((out[0, :3][:, a > 0] - img[:, a > 0]).abs().max()) < 1e-6
    # a separate mask does the same for an RGB image; grey images work
    out = deform_image(img[0], pm, mask=a > 0)
    assert out.shape == (1, 2, 32, 48)
    assert float((out[0, 1] - a).abs().max()) < 1e-6


def test_deform_image_translation_is_exact_with_transparent_strip():
    dom = Domain.from_shape(32, 48)
    t = torch.tensor([5.0, 2.0], dtype=torch.float64) / dom.scale  # 5 px right, 2 px down
    A = torch.tensor([[1.0, 0.0, float(t[0])], [0.0, 1.0, float(t[1])]], dtype=torch.float64)
    pm = PlanarMap(BSplineBasis(dom, (6, 6)), affine=A)
    img = torch.rand(3, 32, 48, generator=torch.Generator().manual_seed(2))
    out = deform_image(img, pm, background=0.25)
    assert float((out[0, :3, 2:, 5:] - img[:, :-2, :-5]).abs().max()) < 1e-5
    assert float(out[0, 3, 2:, 5:].min()) == 1.0
    assert float(out[0, 3, :2].max()) == 0.0 and float(out[0, 3, :, :5].max()) == 0.0
    assert float((out[0, :3, :2] - 0.25).abs().max()) == 0.0


def test_deform_image_of_a_bent_bar_samples_the_preimage(bar_iso):
    pm = bar_iso.pmap
    h, w = 32, 128  # half resolution of the domain's 64 x 256 frame (coordinates are resolution free)
    # a linear image: bilinear sampling is exact, so the colours encode f^-1(y) in model units
    xs, ys = BAR.grid_axes(w, h)
    gy, gx = torch.meshgrid(ys, xs, indexing="ij")
    img = torch.stack([gx, gy], 0)  # (2, h, w) float64: channel k = model coordinate k
    out = deform_image(img, pm, alpha=False)
    assert out.shape == (1, 3, h, w) and out.dtype == torch.float64
    alpha = out[0, 2]
    frac = float((alpha > 0.5).double().mean())
    assert 0.05 < frac < 0.95  # the U leaves part of the frame empty
    opaque = alpha.reshape(-1) == 1.0
    pre = out[0, :2].reshape(2, -1).T[opaque]  # decoded f^-1(y) of the opaque pixels
    y = BAR.pixel_grid((h, w))[opaque]
    assert bool(BAR.contains(pre).all())
    assert float(torch.linalg.vector_norm(pm(pre).detach() - y, dim=-1).max()) < 1e-6
    # transparent pixels are not images of domain points: f^-1 fails or leaves the domain
    clear = alpha.reshape(-1) == 0.0
    assert int(clear.sum()) > 0
    x, res = pm.inverse(BAR.pixel_grid((h, w))[clear], return_residual=True)
    assert bool(((res * BAR.scale > 1e-2) | ~BAR.contains(x)).all())


# ----------------------------------------------------------------------------- validation
def test_bad_inputs_raise():
    b = bar_basis()
    with pytest.raises(ValueError, match="K"):
        Deformer(b, K=0.5)
    with pytest.raises(ValueError, match="kind"):
        Deformer(b, kind="area")
    with pytest.raises(ValueError, match="max_steps"):
        Deformer(b, max_steps=0)
    with pytest.raises(TypeError, match="basis"):
        Deformer("bspline")
    d = Deformer(b, collocation=30)
    src = torch.tensor([[0.2, 0.1], [0.5, 0.1]], dtype=torch.float64)
    with pytest.raises(ValueError, match="src"):
        d.solve(torch.tensor([[1.5, 0.1]], dtype=torch.float64), torch.zeros(1, 2))  # outside
    with pytest.raises(ValueError, match="src"):
        d.solve(torch.zeros(0, 2), torch.zeros(0, 2))  # no handles
    with pytest.raises(ValueError, match="src"):
        d.solve(None, None)
    with pytest.raises(ValueError, match="dst"):
        d.solve(src, torch.zeros(3, 2))
    with pytest.raises(ValueError, match="dst"):
        d.solve(src, torch.tensor([[0.2, float("nan")], [0.5, 0.1]]))
    with pytest.raises(ValueError, match="src"):
        d.solve(torch.tensor([[0.2, float("inf")]]), torch.zeros(1, 2))
    # the same source with two different targets
    with pytest.raises(ValueError, match="different targets"):
        d.solve(torch.tensor([[0.2, 0.1], [0.2, 0.1]]), torch.tensor([[0.2, 0.1], [0.3, 0.1]]))
    # repeated identical pairs are merged
    s, q = check_handles(torch.tensor([[0.2, 0.1], [0.2, 0.1]]), torch.tensor([[0.3, 0.1], [0.3, 0.1]]), BAR)
    assert s.shape == (1, 2) and q.shape == (1, 2)
    with pytest.raises(ValueError, match="K"):
        d.K = 0.9
    with pytest.raises(TypeError, match="pmap"):
        deform_image(torch.rand(3, 64, 256), "map")
    with pytest.raises(ValueError, match="image"):
        deform_image(torch.rand(64), PlanarMap(b))
    with pytest.raises(ValueError, match="image"):
        deform_image(torch.full((3, 64, 256), float("nan")), PlanarMap(b))
