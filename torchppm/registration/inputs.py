"""Checks of the inputs of registration on real pairs: landmarks, masks, the start, channels.

Everything runs before any expensive work; a wrong type raises ``TypeError``, a wrong value
``ValueError``, both naming the argument. Landmarks are pixel ``(x, y)`` coordinates and are
converted to model units by the domain (:meth:`torchppm.domain.Domain.pixel_to_model`).
"""
from __future__ import annotations

from typing import Any, Optional, Sequence, Tuple, Union

import numpy as np
import torch

from .._checks import check_number
from ..domain import Domain
from ..mapping import PlanarMap

__all__ = ["INIT_CHOICES", "check_init", "check_landmarks", "check_landmark_weight", "check_channel_weights",
           "landmark_errors"]

#: the named starts of registration (``init=``); a ``(2, 3)`` matrix or a PlanarMap also work
INIT_CHOICES = ("none", "rigid", "similarity", "affine")


def check_init(init: Any, batch: int) -> Union[str, torch.Tensor, PlanarMap]:
    """``init``: a name of :data:`INIT_CHOICES`, a ``(2, 3)`` / ``(B, 2, 3)`` affine ``[M | t]``
    in pixel coordinates (fixed -> moving; returned as a float64 ``(B, 2, 3)`` tensor), or a
    :class:`PlanarMap` of batch 1 or ``B``.

    >>> check_init("rigid", 1), check_init([[1, 0, 2], [0, 1, 0]], 2).shape
    ('rigid', torch.Size([2, 2, 3]))
    """
    if isinstance(init, str):
        key = init.strip().lower()
        if key not in INIT_CHOICES:
            raise ValueError(f"init: expected one of {INIT_CHOICES}, a (2, 3) matrix or a PlanarMap, got {init!r}")
        return key
    if isinstance(init, PlanarMap):
        if init.batch_size not in (1, batch):
            raise ValueError(f"init: the map has batch {init.batch_size}, the images {batch}")
        return init
    if not isinstance(init, (Sequence, np.ndarray, torch.Tensor)):
        raise TypeError(f"init: expected a name {INIT_CHOICES}, a (2, 3) matrix or a PlanarMap, "
                        f"got {type(init).__name__}")
    try:
        m = torch.as_tensor(np.asarray(init.detach().cpu() if isinstance(init, torch.Tensor) else init,
                                       dtype=np.float64))
    except (TypeError, ValueError) as exc:
        raise TypeError(f"init: expected a (2, 3) matrix of numbers, got {type(init).__name__}") from exc
    if m.ndim == 2:
        m = m.unsqueeze(0)
    if m.ndim != 3 or tuple(m.shape[1:]) != (2, 3) or m.shape[0] not in (1, batch):
        raise ValueError(f"init: expected an affine matrix of shape (2, 3) or ({batch}, 2, 3), got {tuple(m.shape)}")
    if not bool(torch.isfinite(m).all()):
        raise ValueError("init: the matrix contains NaN or inf")
    det = m[:, 0, 0] * m[:, 1, 1] - m[:, 0, 1] * m[:, 1, 0]
    if bool((det <= 0).any()):
        raise ValueError("init: the matrix must preserve orientation (det of its 2x2 part > 0)")
    return m.expand(batch, 2, 3).clone()


def check_landmarks(landmarks: Any, domain: Domain) -> Tuple[torch.Tensor, torch.Tensor]:
    """``landmarks = (fixed_pts, moving_pts)``, two ``(L, 2)`` arrays of pixel ``(x, y)``
    coordinates inside the image, -> ``(p, q)`` float64 model units.

    Refused: a wrong type or shape, NaN / inf, points outside the image, and one fixed point
    given twice with different moving points.

    >>> p, q = check_landmarks(([[0, 0], [8, 8]], [[1, 0], [8, 7]]), Domain.from_shape(9, 9))
    >>> q.tolist()
    [[0.125, 0.0], [1.0, 0.875]]
    """
    if not isinstance(landmarks, (tuple, list)) or len(landmarks) != 2:
        raise TypeError("landmarks: expected a pair (fixed_points, moving_points) of (L, 2) arrays, "
                        f"got {type(landmarks).__name__}")
    out = []
    for side, pts in zip(("fixed", "moving"), landmarks):
        name = f"landmarks ({side} points)"
        if isinstance(pts, (str, bytes)) or not isinstance(pts, (Sequence, np.ndarray, torch.Tensor)):
            raise TypeError(f"{name}: expected an (L, 2) array of pixel (x, y) coordinates, got {type(pts).__name__}")
        try:
            a = np.asarray(pts.detach().cpu() if isinstance(pts, torch.Tensor) else pts, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise TypeError(f"{name}: expected numbers, got {type(pts).__name__}") from exc
        if a.ndim != 2 or a.shape[1] != 2 or a.shape[0] < 1:
            raise ValueError(f"{name}: expected shape (L, 2) with L >= 1, got {a.shape}")
        bad = np.nonzero(~np.isfinite(a).all(1))[0]
        if bad.size:
            raise ValueError(f"{name}: landmarks {bad.tolist()} have NaN or inf coordinates")
        H, W = domain.shape
        outside = np.nonzero((a[:, 0] < 0) | (a[:, 0] > W - 1) | (a[:, 1] < 0) | (a[:, 1] > H - 1))[0]
        if outside.size:
            raise ValueError(f"{name}: landmarks {outside.tolist()} lie outside the {H}x{W} image "
                             f"(pixel x in [0, {W - 1}], y in [0, {H - 1}]), e.g. {a[outside[0]].tolist()}")
        out.append(a)
    p, q = out
    if p.shape[0] != q.shape[0]:
        raise ValueError(f"landmarks: {p.shape[0]} fixed points but {q.shape[0]} moving points")
    _, first, inv = np.unique(p, axis=0, return_index=True, return_inverse=True)
    inv = inv.reshape(-1)
    clash = [i for i in range(len(p)) if first[inv[i]] != i and not np.array_equal(q[i], q[first[inv[i]]])]
    if clash:
        j = int(first[inv[clash[0]]])
        raise ValueError(f"landmarks: fixed point {p[j].tolist()} is given twice with different moving points "
                         f"(landmarks {j} and {clash[0]}: {q[j].tolist()} vs {q[clash[0]].tolist()})")
    keep = np.sort(first)  # exact duplicates are kept once
    return (domain.pixel_to_model(torch.from_numpy(p[keep])), domain.pixel_to_model(torch.from_numpy(q[keep])))


def check_landmark_weight(weight: Any) -> Union[float, str]:
    """``landmark_weight``: a number ``>= 0`` (soft landmarks). Hard positional constraints in
    the projection (``"hard"``) are not available yet and are refused rather than silently
    replaced by a soft term.

    >>> check_landmark_weight(10)
    10.0
    """
    if isinstance(weight, str):
        if weight.strip().lower() == "hard":
            raise NotImplementedError("landmark_weight: 'hard' landmarks (positional constraints in the "
                                      "projection) are not available yet; use a soft weight, e.g. 1e4")
        raise ValueError(f"landmark_weight: expected a number >= 0, got {weight!r}")
    return check_number(weight, "landmark_weight", lo=0.0)


def check_channel_weights(weights: Any, channels: int) -> Optional[Tuple[float, ...]]:
    """``channel_weights``: ``None`` (equal) or ``C`` numbers ``>= 0``, not all 0.

    >>> check_channel_weights([1, 3], 2)
    (1.0, 3.0)
    """
    if weights is None:
        return None
    if isinstance(weights, (str, bytes)) or not isinstance(weights, (Sequence, np.ndarray, torch.Tensor)):
        raise TypeError(f"channel_weights: expected {channels} numbers, got {type(weights).__name__}")
    vals = list(weights.tolist() if isinstance(weights, (np.ndarray, torch.Tensor)) else weights)
    if len(vals) != channels:
        raise ValueError(f"channel_weights: expected {channels} weights (one per channel), got {len(vals)}")
    out = tuple(check_number(v, "channel_weights", lo=0.0) for v in vals)
    if not any(v > 0 for v in out):
        raise ValueError("channel_weights: at least one weight must be > 0")
    return out


def landmark_errors(pmap: PlanarMap, p: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    """Target registration errors ``|f(p_l) - q_l|`` in pixels, ``(B, L)`` (``p``, ``q``: model
    units; the residual is converted per axis by the domain).

    >>> from torchppm import BSplineBasis
    >>> m = PlanarMap(BSplineBasis(Domain.from_shape(9, 9), (4, 4)))
    >>> landmark_errors(m, torch.tensor([[0.5, 0.5]]), torch.tensor([[0.5, 0.875]])).tolist()
    [[3.0]]
    """
    with torch.no_grad():
        fp = pmap(p.to(pmap.coeffs).unsqueeze(0).expand(pmap.batch_size, -1, -1))
        r = pmap.domain.model_to_pixel(fp - q.to(fp))
    return torch.linalg.vector_norm(r, dim=-1)
