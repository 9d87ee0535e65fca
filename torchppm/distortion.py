"""Distortion of 2x2 Jacobians through their similarity / anti-similarity parts.

All functions take ``J: (..., 2, 2)`` with ``J[..., i, j] = d f_i / d x_j``, i.e.
``J = [[u_x, u_y], [v_x, v_y]]``, and compute in float64.

>>> J = torch.tensor([[2.0, 0.0], [0.0, 0.5]])
>>> singular_values(J)
(tensor(0.5000, dtype=torch.float64), tensor(2., dtype=torch.float64))
>>> measure(J, "conf")
tensor(4., dtype=torch.float64)
"""
from __future__ import annotations

from typing import Tuple

import torch

from ._checks import check_kind

__all__ = [
    "similarity_parts",
    "singular_values",
    "determinant",
    "isometric",
    "conformal",
    "measure",
]


def _check_J(J: torch.Tensor) -> torch.Tensor:
    if not isinstance(J, torch.Tensor):
        raise TypeError(f"J: expected a (..., 2, 2) tensor, got {type(J).__name__}")
    if J.ndim < 2 or tuple(J.shape[-2:]) != (2, 2):
        raise ValueError(f"J: expected a (..., 2, 2) tensor, got {tuple(J.shape)}")
    return J.to(torch.float64) if J.dtype != torch.float64 else J


def similarity_parts(J: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
    """``J_S`` and ``J_A`` of paper eq. (19), each ``(..., 2)``.

    With ``J = [[u_x, u_y], [v_x, v_y]]``:
    ``J_S = ((u_x + v_y)/2, (u_y - v_x)/2)`` and ``J_A = ((u_x - v_y)/2, (u_y + v_x)/2)``.
    (The sign of ``I grad v`` in the extracted text is ambiguous; this choice gives
    ``|J_S| = a``, ``J_A = 0`` for a rotation scaled by ``a``.)

    >>> JS, JA = similarity_parts(torch.tensor([[0.0, -3.0], [3.0, 0.0]]))  # 3 x rotation by 90 deg
    >>> JS.tolist(), JA.tolist()
    ([0.0, -3.0], [0.0, 0.0])
    """
    J = _check_J(J)
    ux, uy, vx, vy = J[..., 0, 0], J[..., 0, 1], J[..., 1, 0], J[..., 1, 1]
    JS = torch.stack([(ux + vy) * 0.5, (uy - vx) * 0.5], dim=-1)
    JA = torch.stack([(ux - vy) * 0.5, (uy + vx) * 0.5], dim=-1)
    return JS, JA


def singular_values(J: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
    """``(sigma, Sigma)``: smallest and largest singular values, each ``(...)`` (eq. 20).

    ``Sigma = |J_S| + |J_A|``, ``sigma = ||J_S| - |J_A||``.

    >>> s, S = singular_values(torch.tensor([[[1.0, 1.0], [0.0, 1.0]]]))  # a shear
    >>> round(float(s * S), 12)  # sigma Sigma = |det J|
    1.0
    """
    JS, JA = similarity_parts(J)
    ns, na = torch.linalg.vector_norm(JS, dim=-1), torch.linalg.vector_norm(JA, dim=-1)
    return (ns - na).abs(), ns + na


def determinant(J: torch.Tensor) -> torch.Tensor:
    """``det J = |J_S|^2 - |J_A|^2``, shape ``(...)``.

    >>> determinant(torch.tensor([[2.0, 1.0], [0.0, 3.0]]))
    tensor(6., dtype=torch.float64)
    """
    JS, JA = similarity_parts(J)
    return (JS * JS).sum(-1) - (JA * JA).sum(-1)


def isometric(J: torch.Tensor) -> torch.Tensor:
    """Isometric distortion ``max(Sigma, 1/sigma)``; ``inf`` where ``det J <= 0``.

    A fold (negative determinant) is reported as infinite distortion: the bound
    ``D <= K`` of the paper also encodes orientation preservation (eq. 26).

    >>> isometric(torch.tensor([[[0.5, 0.0], [0.0, 1.0]], [[-1.0, 0.0], [0.0, 1.0]]]))
    tensor([2., inf], dtype=torch.float64)
    """
    JS, JA = similarity_parts(J)
    ns, na = torch.linalg.vector_norm(JS, dim=-1), torch.linalg.vector_norm(JA, dim=-1)
    sig = ns - na
    inv = torch.where(sig > 0, 1.0 / sig.clamp_min(1e-300), torch.full_like(sig, float("inf")))
    return torch.maximum(ns + na, inv)


def conformal(J: torch.Tensor) -> torch.Tensor:
    """Conformal distortion ``Sigma / sigma``; ``inf`` where ``det J <= 0``.

    >>> conformal(torch.tensor([[3.0, 0.0], [0.0, 3.0]]))  # a similarity
    tensor(1., dtype=torch.float64)
    """
    JS, JA = similarity_parts(J)
    ns, na = torch.linalg.vector_norm(JS, dim=-1), torch.linalg.vector_norm(JA, dim=-1)
    sig = ns - na
    return torch.where(sig > 0, (ns + na) / sig.clamp_min(1e-300), torch.full_like(sig, float("inf")))


def measure(J: torch.Tensor, kind: str = "iso") -> torch.Tensor:
    """Isometric (``kind="iso"``) or conformal (``kind="conf"``) distortion, ``(...)``.

    >>> measure(torch.tensor([[2.0, 0.0], [0.0, 1.0]]), "iso")
    tensor(2., dtype=torch.float64)
    """
    return isometric(J) if check_kind(kind) == "iso" else conformal(J)
