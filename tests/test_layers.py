"""Training layers: WarpLayer / warp_with_coeffs, PlanarMap on graph tensors, CertifiedProjection."""
import multiprocessing as mp
import pickle

import pytest
import torch
from torch import nn

from torchppm import BSplineBasis, Domain, PlanarMap, Projector
from torchppm.projection_layer import CertifiedProjection, certified_projection, projection_jacobian
from torchppm.warp import WarpLayer, warp_image, warp_with_coeffs


def _gen(seed=0):
    return torch.Generator().manual_seed(seed)


# --------------------------------------------------------------------------- warp layer
def test_warp_matches_planar_map_warp():
    b = BSplineBasis(Domain.from_shape(12, 10), (6, 5))
    c = 0.02 * torch.randn(2, b.n, 2, generator=_gen(), dtype=torch.float64)
    A = torch.tensor([[[1.02, 0.01, 0.003], [-0.02, 0.99, 0.0]]] * 2, dtype=torch.float64)
    img = torch.rand(2, 3, 12, 10, generator=_gen(1), dtype=torch.float64)
    out, field = warp_with_coeffs(img, c, A, basis=b)
    ref = warp_image(img, PlanarMap(b, c, A))
    assert torch.allclose(out, ref, atol=1e-12)
    assert torch.allclose(field, PlanarMap(b, c, A).sampling_grid((12, 10)), atol=1e-12)
    out32, f32 = WarpLayer(b)(img.float(), c.float(), A.float())
    assert out32.dtype == f32.dtype == torch.float32
    assert torch.allclose(out32.double(), ref, atol=1e-5)


def test_warp_gradcheck_coeffs_affine_images():
    b = BSplineBasis(Domain.from_shape(5, 6), (4, 4))
    c = (0.05 * torch.randn(1, b.n, 2, generator=_gen(), dtype=torch.float64)).requires_grad_()
    A = (torch.eye(2, 3, dtype=torch.float64)[None] * 0.97).requires_grad_()
    img = torch.rand(1, 1, 5, 6, generator=_gen(2), dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda i, c, a: warp_with_coeffs(i, c, a, basis=b), (img, c, A))


def test_conv_net_gets_gradients():
    layer = WarpLayer(((16, 16), 6))
    net = nn.Sequential(nn.Conv2d(2, 4, 3, padding=1), nn.ReLU(), nn.AdaptiveAvgPool2d(1), nn.Flatten(),
                        nn.Linear(4, layer.n * 2))
    torch.manual_seed(0)
    img = torch.rand(2, 1, 16, 16)
    coeffs = 0.01 * net(torch.cat([img, img.flip(-1)], 1)).reshape(2, layer.n, 2)
    out, field = layer(img, coeffs)
    assert out.dtype == torch.float32 and field.shape == (2, 16, 16, 2)
    ((out - img.flip(-1)) ** 2).mean().backward()
    assert all(p.grad is not None and bool(torch.isfinite(p.grad).all()) for p in net.parameters())
    assert any(float(p.grad.abs().max()) > 0 for p in net.parameters())


def test_warp_layer_other_resolution_and_basis():
    b = BSplineBasis(Domain.from_shape(9, 9), (5, 5))
    c = 0.03 * torch.randn(1, b.n, 2, generator=_gen())
    img = torch.rand(1, 1, 17, 17, generator=_gen(1))
    out, field = WarpLayer(b)(img, c)  # tables built for 17 x 17 on the fly
    ref, _ = warp_with_coeffs(img, c, basis=b)
    assert out.shape == (1, 1, 17, 17) and torch.equal(out, ref)


def test_warp_no_graph_breaks():
    if not hasattr(torch, "_dynamo"):
        pytest.skip("torch._dynamo is not available in this torch build")
    layer = WarpLayer(((16, 16), 6))
    img, c = torch.rand(2, 1, 16, 16), torch.zeros(2, layer.n, 2)
    try:
        ex = torch._dynamo.explain(layer)(img, c)
    except Exception as exc:  # pragma: no cover - platform without a working compiler frontend
        pytest.skip(f"torch.compile is not supported here: {exc}")
    assert ex.graph_break_count == 0, ex.break_reasons
    ex = torch._dynamo.explain(lambda i, c: warp_with_coeffs(i, c, basis=layer.basis))(img, c)
    assert ex.graph_break_count == 0, ex.break_reasons


@pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA is not available")
def test_warp_cuda():
    layer = WarpLayer(((16, 16), 6)).cuda()
    img = torch.rand(2, 1, 16, 16, device="cuda")
    c = torch.zeros(2, layer.n, 2, device="cuda", requires_grad=True)
    out, field = layer(img, c)
    out.sum().backward()
    assert out.device.type == field.device.type == c.grad.device.type == "cuda"
    assert torch.allclose(out, img, atol=1e-5)


@pytest.mark.parametrize("args, exc, word", [
    ((torch.rand(1, 8, 8), torch.zeros(1, 16, 2)), ValueError, "images"),
    ((torch.rand(1, 1, 8, 8), torch.zeros(1, 15, 2)), ValueError, "coeffs"),
    ((torch.rand(3, 1, 8, 8), torch.zeros(2, 16, 2)), ValueError, "coeffs"),
    ((torch.zeros(1, 1, 8, 8, dtype=torch.uint8), torch.zeros(1, 16, 2)), TypeError, "images"),
    ((torch.rand(1, 1, 8, 8), torch.zeros(1, 16, 2, dtype=torch.long)), TypeError, "coeffs"),
    ((torch.rand(1, 1, 8, 8), torch.zeros(1, 16, 2), torch.zeros(1, 3, 3)), ValueError, "affine"),
])
def test_warp_bad_inputs(args, exc, word):
    layer = WarpLayer(((8, 8), 4))
    with pytest.raises(exc, match=word):
        layer(*args)


def test_warp_layer_bad_construction():
    with pytest.raises(TypeError, match="basis"):
        WarpLayer("bspline")
    with pytest.raises(ValueError, match="mode"):
        WarpLayer(((8, 8), 4), mode="cubic")


# --------------------------------------------------------------------------- PlanarMap on graph tensors
def test_planar_map_keeps_the_graph():
    b = BSplineBasis(Domain.from_shape(9, 9), (4, 4))
    net_out = (0.01 * torch.randn(1, b.n, 2, generator=_gen())).requires_grad_()
    pm = PlanarMap(b, coeffs=net_out * 2.0)
    x = torch.tensor([[0.3, 0.6]], dtype=torch.float64)
    (pm(x).sum() + pm.jacobian(x).sum()).backward()
    assert net_out.grad is not None and float(net_out.grad.abs().sum()) > 0
    assert list(pm.parameters()) == []
    with pytest.raises(RuntimeError, match="CertifiedProjection"):
        pm.set_theta(pm.theta().detach())
    plain = PlanarMap(b, coeffs=net_out.detach())  # no grad: own parameters as before
    assert isinstance(plain.coeffs, nn.Parameter)


# --------------------------------------------------------------------------- certified projection
def _proj(K=1.5, kind="iso", colloc=3, solver="clarabel"):
    return Projector(BSplineBasis(Domain.from_shape(9, 9), (4, 4)), K=K, kind=kind, collocation=colloc, solver=solver)


def test_projection_gradcheck_curved_active_set():
    """Random map whose projection is active on the curved part of the cones (J_A != 0): the exact
    second-order term is needed -- without it the check fails."""
    proj = _proj(colloc=6)
    eye = torch.eye(2, 3, dtype=torch.float64)[None]
    c = (0.3 * torch.randn(1, 16, 2, generator=_gen(), dtype=torch.float64)).requires_grad_()
    out, _, reps = certified_projection(c, eye, proj)
    assert reps[0].status != "skipped" and reps[0].solved
    st = proj.new_state()
    fr = st.active.frames.clone()
    th_hat = torch.cat([c.detach()[0], eye[0].T], 0)
    th, _ = proj.project(th_hat, st)
    _, _, info = projection_jacobian(proj, th, th_hat, fr)
    assert info["polished"] and info["kkt_residual"] < 1e-12 and info["min_multiplier"] > 0
    fn = lambda c: certified_projection(c, eye, proj)[0]  # noqa: E731
    assert torch.autograd.gradcheck(fn, (c,), eps=1e-6, atol=1e-5, rtol=1e-4)
    # the same check with the curvature of the cone boundaries neglected fails
    from torchppm.projection_layer import _ProjectFn

    theta_hat = torch.cat([c, eye.transpose(1, 2)], 1)
    run = {"projector": proj, "states": None, "mode": "implicit", "polish": True, "curvature": False}
    f0 = lambda t: _ProjectFn.apply(t, dict(run))  # noqa: E731
    assert not torch.autograd.gradcheck(f0, (theta_hat.detach().requires_grad_(),), eps=1e-6, atol=1e-5,
                                        rtol=1e-4, raise_exception=False)


def test_projection_straight_through_and_skipped():
    proj = _proj(colloc=6)
    eye = torch.eye(2, 3, dtype=torch.float64)[None]
    c = (0.3 * torch.randn(1, 16, 2, generator=_gen(), dtype=torch.float64)).requires_grad_()
    out, _, reps = certified_projection(c, eye, proj, mode="straight_through")
    v = torch.randn(out.shape, generator=_gen(3), dtype=torch.float64)
    (out * v).sum().backward()
    assert torch.allclose(c.grad, v)
    assert float(proj.distortion(torch.cat([out.detach()[0], eye[0].T], 0)).max()) <= 1.5
    c0 = torch.zeros(1, 16, 2, dtype=torch.float64, requires_grad=True)  # the identity: inside
    out, _, reps = certified_projection(c0, eye, proj)
    (out * v).sum().backward()
    assert reps[0].status == "skipped" and torch.equal(out.detach(), c0.detach()) and torch.equal(c0.grad, v)


def test_projection_layer_batch_certificates_and_errors():
    b = BSplineBasis(Domain.from_shape(9, 9), (4, 4))
    layer = CertifiedProjection(b, K=1.5, collocation=6, certify=True, certify_kwargs={"h": 0.02})
    c = torch.stack([torch.zeros(16, 2), 0.6 * torch.randn(16, 2, generator=_gen())]).requires_grad_()
    out = layer(c)
    assert out.coeffs.dtype == torch.float32 and out.solved.tolist() == [True, True]
    assert [r.status == "skipped" for r in out.reports] == [True, False]
    assert len(out.certificates) == 2 and out.certificates[0].k_max == pytest.approx(1.0)
    out.coeffs.sum().backward()
    assert c.grad is not None and c.grad.shape == c.shape
    with pytest.raises(ValueError, match="K"):
        CertifiedProjection(b, K=1.0)
    with pytest.raises(ValueError, match="mode"):
        CertifiedProjection(b, mode="exact")
    with pytest.raises(ValueError, match="coeffs"):
        layer(torch.zeros(1, 15, 2))
    with pytest.raises(TypeError, match="coeffs"):
        layer(torch.zeros(1, 16, 2, dtype=torch.long))
    with pytest.raises(ValueError, match="coeffs: contains NaN"):
        layer(torch.full((1, 16, 2), float("nan")))
    with pytest.raises(ValueError, match="affine: contains NaN"):
        layer(torch.zeros(1, 16, 2), torch.full((1, 2, 3), float("inf")))
    with pytest.raises(ValueError, match="projector"):  # the implicit derivative needs an exact solver
        CertifiedProjection(b, K=1.5, collocation=6, solver="admm")(c)
    assert CertifiedProjection(b, K=1.5, collocation=6, solver="admm", mode="straight_through")(c).solved.all()


def test_projection_layer_certificates_are_tight_by_default():
    """A projected map sits on K at its collocation points (and a little above it between them);
    the layer's certificate (tight pass) equals certify_tight's: within 10 % of the measured
    maximum, where the plain certificate of the same map proves only 3.56."""
    from torchppm.certificate import certify_batch, certify_tight

    b = BSplineBasis(Domain.from_shape(33, 33), (6, 6))
    kw = dict(K=2.0, collocation=24, certify=True, solver="clarabel", mode="straight_through")
    c = (0.3 * torch.randn(1, b.n, 2, generator=_gen(), dtype=torch.float64)).float()
    out = CertifiedProjection(b, **kw)(c)
    pm = PlanarMap(b, out.coeffs.detach().to(torch.float64), out.affine.detach().to(torch.float64))
    tight, plain = out.certificates[0], certify_batch(pm, K=2.0)[0]
    D = tight.max_distortion_on_points
    assert out.reports[0].status == "solved" and 2.0 < D < 2.05
    assert tight.k_max == pytest.approx(certify_tight(pm, K=2.0).k_max, rel=1e-12)
    assert D <= tight.k_max < 1.1 * D < 3.0 < plain.k_max   # aimed at 1.05 D; the grid is at most 16x finer
    plain_layer = CertifiedProjection(b, certify_kwargs={"tight": False}, **kw)(c).certificates[0]
    assert plain_layer.k_max == pytest.approx(plain.k_max, rel=1e-9)


# --------------------------------------------------------------------------- loaders
class _Pairs(torch.utils.data.Dataset):
    """Tiny dataset warping by a layer inside the worker."""

    def __init__(self, warp, proj):
        self.warp, self.proj = warp, proj

    def __len__(self):
        return 2

    def __getitem__(self, i):
        g = torch.Generator().manual_seed(i)
        img = torch.rand(1, 1, 9, 9, generator=g)
        c = 0.3 * torch.randn(1, 16, 2, generator=g)
        c = self.proj(c).coeffs.detach()
        return self.warp(img, c)[0][0], c[0]


def test_layers_pickle_and_spawn_loader():
    b = BSplineBasis(Domain.from_shape(9, 9), (4, 4))
    warp, proj = WarpLayer(b), CertifiedProjection(b, K=1.5, collocation=6)
    w2, p2 = pickle.loads(pickle.dumps(warp)), pickle.loads(pickle.dumps(proj))
    img, c = torch.rand(1, 1, 9, 9, generator=_gen()), torch.zeros(1, 16, 2)
    assert torch.equal(w2(img, c)[0], warp(img, c)[0])
    assert torch.equal(p2(c).coeffs, proj(c).coeffs)
    ds = _Pairs(warp, proj)
    ref = [ds[i] for i in range(2)]
    dl = torch.utils.data.DataLoader(ds, batch_size=1, num_workers=1,
                                     multiprocessing_context=mp.get_context("spawn"))
    got = list(dl)
    for (i0, c0), (i1, c1) in zip(ref, got):
        assert torch.allclose(i0, i1[0]) and torch.allclose(c0, c1[0])
