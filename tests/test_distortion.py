"""Tests for torchppm.distortion: eq. (19)-(20), determinant, isometric / conformal distortion."""
from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from torchppm.distortion import (
    conformal,
    determinant,
    measure as distortion,
    isometric,
    similarity_parts,
    singular_values,
)

DT = torch.float64


def _rot(theta: torch.Tensor) -> torch.Tensor:
    c, s = theta.cos(), theta.sin()
    return torch.stack([torch.stack([c, -s], -1), torch.stack([s, c], -1)], -2)


def _random_J(N: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randn(N, 2, 2, generator=g, dtype=DT)


def test_similarity_parts_explicit():
    J = torch.tensor([[1.0, 2.0], [3.0, 4.0]], dtype=DT)  # u_x=1, u_y=2, v_x=3, v_y=4
    JS, JA = similarity_parts(J)
    torch.testing.assert_close(JS, torch.tensor([2.5, -0.5], dtype=DT), rtol=0, atol=0)
    torch.testing.assert_close(JA, torch.tensor([-1.5, 2.5], dtype=DT), rtol=0, atol=0)


def test_similarity_parts_reconstruct_J():
    """J = [[s1 + a1, s2 + a2], [-s2 + a2, s1 - a1]]: a similarity plus an anti-similarity."""
    J = _random_J(500, 0)
    (s1, s2), (a1, a2) = similarity_parts(J)[0].unbind(-1), similarity_parts(J)[1].unbind(-1)
    R = torch.stack([torch.stack([s1 + a1, s2 + a2], -1), torch.stack([-s2 + a2, s1 - a1], -1)], -2)
    torch.testing.assert_close(R, J, rtol=0, atol=1e-15)


@pytest.mark.parametrize("a", [0.01, 0.5, 1.0, 3.0, 250.0])
def test_rotation_times_scale(a):
    theta = torch.linspace(-math.pi, math.pi, 37, dtype=DT)
    J = a * _rot(theta)
    JS, JA = similarity_parts(J)
    torch.testing.assert_close(torch.linalg.vector_norm(JS, dim=-1), torch.full((37,), a, dtype=DT),
                               rtol=1e-14, atol=0)
    torch.testing.assert_close(JA, torch.zeros_like(JA), rtol=0, atol=1e-13 * a)
    sig, Sig = singular_values(J)
    torch.testing.assert_close(sig, torch.full((37,), a, dtype=DT), rtol=1e-13, atol=0)
    torch.testing.assert_close(Sig, torch.full((37,), a, dtype=DT), rtol=1e-13, atol=0)
    torch.testing.assert_close(determinant(J), torch.full((37,), a * a, dtype=DT), rtol=1e-13, atol=0)
    torch.testing.assert_close(isometric(J), torch.full((37,), max(a, 1 / a), dtype=DT), rtol=1e-12, atol=0)
    torch.testing.assert_close(conformal(J), torch.ones(37, dtype=DT), rtol=0, atol=1e-12)


def test_reflection_has_no_similarity_part():
    theta = torch.linspace(0, 2 * math.pi, 19, dtype=DT)
    F = torch.tensor([[1.0, 0.0], [0.0, -1.0]], dtype=DT)
    J = 2.0 * _rot(theta) @ F
    JS, JA = similarity_parts(J)
    torch.testing.assert_close(JS, torch.zeros_like(JS), rtol=0, atol=1e-15)
    torch.testing.assert_close(torch.linalg.vector_norm(JA, dim=-1), torch.full((19,), 2.0, dtype=DT))
    torch.testing.assert_close(determinant(J), torch.full((19,), -4.0, dtype=DT), rtol=1e-14, atol=0)
    assert bool(torch.isinf(isometric(J)).all()) and bool(torch.isinf(conformal(J)).all())
    assert bool((isometric(J) > 0).all())  # +inf, not -inf or NaN


def test_random_against_svdvals_and_det():
    J = _random_J(5000, 1)
    sig, Sig = singular_values(J)
    sv = torch.linalg.svdvals(J)
    torch.testing.assert_close(Sig, sv[:, 0], rtol=1e-12, atol=1e-14)
    torch.testing.assert_close(sig, sv[:, 1], rtol=1e-9, atol=1e-13)
    JS, JA = similarity_parts(J)
    det = determinant(J)
    torch.testing.assert_close(det, torch.linalg.det(J), rtol=1e-12, atol=1e-14)
    torch.testing.assert_close(det, (JS ** 2).sum(-1) - (JA ** 2).sum(-1), rtol=0, atol=0)
    # |det| = sigma * Sigma
    torch.testing.assert_close(det.abs(), sig * Sig, rtol=1e-12, atol=1e-14)


def test_isometric_and_conformal_definitions():
    J = _random_J(5000, 2)
    sv = torch.linalg.svdvals(J)
    Sig, sig = sv[:, 0], sv[:, 1]
    pos = torch.linalg.det(J) > 0
    assert 1000 < int(pos.sum()) < 4000  # both orientations occur
    iso, conf = isometric(J), conformal(J)
    torch.testing.assert_close(iso[pos], torch.maximum(Sig, 1 / sig)[pos], rtol=1e-9, atol=0)
    torch.testing.assert_close(conf[pos], (Sig / sig)[pos], rtol=1e-9, atol=0)
    assert bool(torch.isinf(iso[~pos]).all()) and bool(torch.isinf(conf[~pos]).all())
    assert bool((iso[pos] >= 1).all()) and bool((conf[pos] >= 1).all())
    torch.testing.assert_close(distortion(J, "iso"), iso, rtol=0, atol=0)
    torch.testing.assert_close(distortion(J, "conf"), conf, rtol=0, atol=0)
    torch.testing.assert_close(distortion(J), iso, rtol=0, atol=0)


def test_known_distortions():
    J = torch.tensor([[[2.0, 0.0], [0.0, 0.5]],    # stretch: iso 2, conf 4
                      [[1.0, 1.0], [0.0, 1.0]],    # shear
                      [[0.0, 0.0], [0.0, 0.0]],    # collapsed: det 0 -> inf
                      [[1.0, 2.0], [2.0, 4.0]]],   # rank one: det 0 -> inf
                     dtype=DT)
    iso, conf = isometric(J), conformal(J)
    assert iso[0] == 2.0 and conf[0] == 4.0
    phi = (1 + math.sqrt(5)) / 2  # shear singular values: phi, 1/phi
    assert float(iso[1]) == pytest.approx(phi, rel=1e-14)
    assert float(conf[1]) == pytest.approx(phi ** 2, rel=1e-14)
    assert math.isinf(float(iso[2])) and math.isinf(float(conf[2]))
    assert math.isinf(float(iso[3])) and math.isinf(float(conf[3]))


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(-10, 10, allow_nan=False), min_size=4, max_size=4))
def test_singular_values_property(entries):
    J = torch.tensor(entries, dtype=DT).reshape(2, 2)
    sig, Sig = singular_values(J)
    sv = torch.linalg.svdvals(J)
    scale = max(1.0, float(sv[0]))
    assert abs(float(Sig) - float(sv[0])) <= 1e-12 * scale
    assert abs(float(sig) - float(sv[1])) <= 1e-12 * scale
    assert abs(float(determinant(J)) - float(torch.linalg.det(J))) <= 1e-12 * scale ** 2


def test_shapes_and_dtype():
    J = _random_J(24, 3).reshape(2, 3, 4, 2, 2).to(torch.float32)
    JS, JA = similarity_parts(J)
    assert JS.shape == (2, 3, 4, 2) and JA.dtype == torch.float64
    for f in (determinant, isometric, conformal):
        out = f(J)
        assert out.shape == (2, 3, 4) and out.dtype == torch.float64
    sig, Sig = singular_values(J)
    assert sig.shape == Sig.shape == (2, 3, 4)
    torch.testing.assert_close(Sig, torch.linalg.svdvals(J.double())[..., 0], rtol=1e-12, atol=1e-14)
    # a single (2, 2) matrix works
    assert determinant(torch.eye(2)).shape == ()
    assert float(determinant(torch.eye(2))) == 1.0


def test_differentiable():
    J = (_random_J(10, 4) + 3 * torch.eye(2, dtype=DT)).requires_grad_(True)
    assert bool((torch.linalg.det(J) > 0).all())
    assert torch.autograd.gradcheck(lambda j: singular_values(j)[1], (J,))
    assert torch.autograd.gradcheck(determinant, (J,))


@pytest.mark.parametrize("bad", [torch.zeros(2), torch.zeros(3, 3), torch.zeros(5, 2, 3), torch.zeros(4, 3, 2)])
@pytest.mark.parametrize("fn", [similarity_parts, singular_values, determinant, isometric, conformal, distortion])
def test_bad_shapes_raise(bad, fn):
    with pytest.raises(ValueError, match="J"):
        fn(bad)


@pytest.mark.parametrize("bad", [[[1.0, 0.0], [0.0, 1.0]], "J"])
@pytest.mark.parametrize("fn", [similarity_parts, singular_values, determinant, isometric, conformal, distortion])
def test_bad_types_raise(bad, fn):
    with pytest.raises(TypeError, match="J"):
        fn(bad)


def test_bad_kind_raises():
    with pytest.raises(ValueError, match="kind"):
        distortion(torch.eye(2), "area")
    with pytest.raises(TypeError, match="kind"):
        distortion(torch.eye(2), 1)
