"""Distortion of 2x2 Jacobians through their similarity / anti-similarity parts.

All functions take ``J: (..., 2, 2)`` with ``J[..., i, j] = d f_i / d x_j``, i.e.
``J = [[u_x, u_y], [v_x, v_y]]``, and compute in float64.
"""
from __future__ import annotations

from typing import Tuple

import torch

__all__ = [
    "similarity_parts",
    "singular_values",
    "determinant",
    "isometric",
    "conformal",
    "measure",
]


def _check_J(J: torch.Tensor) -> torch.Tensor:
    if not isinstance(J, torch.Tensor) or J.ndim < 2 or tuple(J.shape[-2:]) != (2, 2):
        shape = tuple(J.shape) if isinstance(J, torch.Tensor) else type(J).__name__
        raise ValueError(f"J: expected a (..., 2, 2) tensor, got {shape}")
    return J.to(torch.float64) if J.dtype != torch.float64 else J


def similarity_parts(J: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
    """``J_S`` and ``J_A`` of paper eq. (19), each ``(..., 2)``.

    With ``J = [[u_x, u_y], [v_x, v_y]]``:
    ``J_S = ((u_x + v_y)/2, (u_y - v_x)/2)`` and ``J_A = ((u_x - v_y)/2, (u_y + v_x)/2)``.
    (The sign of ``I grad v`` in the extracted text is ambiguous; this choice gives
    ``|J_S| = a``, ``J_A = 0`` for a rotation scaled by ``a``.)
    """
    J = _check_J(J)
    ux, uy, vx, vy = J[..., 0, 0], J[..., 0, 1], J[..., 1, 0], J[..., 1, 1]
    JS = torch.stack([(ux + vy) * 0.5, (uy - vx) * 0.5], dim=-1)
    JA = torch.stack([(ux - vy) * 0.5, (uy + vx) * 0.5], dim=-1)
    return JS, JA


def singular_values(J: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
    """``(sigma, Sigma)``: smallest and largest singular values, each ``(...)`` (eq. 20).

    ``Sigma = |J_S| + |J_A|``, ``sigma = ||J_S| - |J_A||``.
    """
    JS, JA = similarity_parts(J)
    ns, na = torch.linalg.vector_norm(JS, dim=-1), torch.linalg.vector_norm(JA, dim=-1)
    return (ns - na).abs(), ns + na


def determinant(J: torch.Tensor) -> torch.Tensor:
    """``det J = |J_S|^2 - |J_A|^2``, shape ``(...)``."""
    JS, JA = similarity_parts(J)
    return (JS * JS).sum(-1) - (JA * JA).sum(-1)


def isometric(J: torch.Tensor) -> torch.Tensor:
    """Isometric distortion ``max(Sigma, 1/sigma)``; ``inf`` where ``det J <= 0``.

    A fold (negative determinant) is reported as infinite distortion: the bound
    ``D <= K`` of the paper also encodes orientation preservation (eq. 26).
    """
    JS, JA = similarity_parts(J)
    ns, na = torch.linalg.vector_norm(JS, dim=-1), torch.linalg.vector_norm(JA, dim=-1)
    sig = ns - na
    inv = torch.where(sig > 0, 1.0 / sig.clamp_min(1e-300), torch.full_like(sig, float("inf")))
    return torch.maximum(ns + na, inv)


def conformal(J: torch.Tensor) -> torch.Tensor:
    """Conformal distortion ``Sigma / sigma``; ``inf`` where ``det J <= 0``."""
    JS, JA = similarity_parts(J)
    ns, na = torch.linalg.vector_norm(JS, dim=-1), torch.linalg.vector_norm(JA, dim=-1)
    sig = ns - na
    return torch.where(sig > 0, (ns + na) / sig.clamp_min(1e-300), torch.full_like(sig, float("inf")))


def measure(J: torch.Tensor, kind: str = "iso") -> torch.Tensor:
    """Isometric (``kind="iso"``) or conformal (``kind="conf"``) distortion, ``(...)``."""
    if kind == "iso":
        return isometric(J)
    if kind == "conf":
        return conformal(J)
    raise ValueError(f"kind: expected 'iso' or 'conf', got {kind!r}")
