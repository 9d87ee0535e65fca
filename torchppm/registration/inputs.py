"""Checks of the inputs of registration on real pairs: landmarks, masks, the start, channels;
landmark errors and the refusal of hard landmarks the distortion bound cannot meet.

Everything runs before any expensive work; a wrong type raises ``TypeError``, a wrong value
``ValueError``, both naming the argument. Landmarks are pixel ``(x, y)`` coordinates and are
converted to model units by the domain (:meth:`torchppm.domain.Domain.pixel_to_model`).
"""
from __future__ import annotations

from typing import Any, Dict, Optional, Sequence, Tuple, Union

import numpy as np
import torch

from .._checks import check_number
from ..domain import Domain
from ..mapping import PlanarMap
from ..socp import InfeasibleError

__all__ = ["INIT_CHOICES", "check_init", "check_landmarks", "check_landmark_weight", "check_channel_weights",
           "landmark_errors", "landmark_summary", "LandmarkError", "largest_stretch", "check_hard_landmarks"]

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
    """``landmark_weight``: a number ``>= 0`` (soft landmarks) or ``"hard"`` (positional
    constraints ``f(p_l) = q_l`` in every projection).

    >>> check_landmark_weight(10), check_landmark_weight("Hard")
    (10.0, 'hard')
    """
    if isinstance(weight, str):
        if weight.strip().lower() == "hard":
            return "hard"
        raise ValueError(f"landmark_weight: expected a number >= 0 or 'hard', got {weight!r}")
    return check_number(weight, "landmark_weight", lo=0.0)


class LandmarkError(InfeasibleError, ValueError):
    """Hard landmarks that no map within the distortion bound meets (the message names them
    and says why). A :class:`~torchppm.socp.InfeasibleError` and a ``ValueError``.

    >>> issubclass(LandmarkError, ValueError) and issubclass(LandmarkError, InfeasibleError)
    True
    """


def largest_stretch(p: torch.Tensor, q: torch.Tensor) -> Tuple[float, int, int]:
    """The largest ratio ``|q_i - q_j| / |p_i - p_j|`` over pairs of landmarks (model units, so
    physical) and its pair ``(ratio, i, j)``; ``(1.0, -1, -1)`` for one landmark. Any map with
    singular values at most ``K`` on the (convex) domain has ``|f(a) - f(b)| <= K |a - b|``.

    >>> largest_stretch(torch.tensor([[0.0, 0.0], [0.1, 0.0]]), torch.tensor([[0.0, 0.0], [0.4, 0.0]]))
    (4.0, 0, 1)
    """
    if p.shape[0] < 2:
        return 1.0, -1, -1
    dp = torch.cdist(p.to(torch.float64), p.to(torch.float64))
    dq = torch.cdist(q.to(torch.float64), q.to(torch.float64))
    ratio = torch.where(dp > 0, dq / dp.clamp_min(1e-300), torch.zeros_like(dp))
    k = int(torch.argmax(ratio))
    i, j = divmod(k, p.shape[0])
    return round(float(ratio[i, j]), 12), min(i, j), max(i, j)


def check_hard_landmarks(p: torch.Tensor, q: torch.Tensor, K: Optional[float], kind: str, domain: Domain) -> None:
    """Refuse hard landmarks (model units ``p -> q``) that ``K`` cannot meet, before any work:
    ``K=None`` (no projection to hold them), and for ``kind="iso"`` two landmarks whose
    distance must grow by more than ``K`` (singular values are at most ``K``).

    >>> d = Domain.from_shape(64, 64)
    >>> p = d.pixel_to_model(torch.tensor([[20.0, 30.0], [30.0, 30.0]], dtype=torch.float64))
    >>> q = d.pixel_to_model(torch.tensor([[10.0, 30.0], [50.0, 30.0]], dtype=torch.float64))
    >>> try:
    ...     check_hard_landmarks(p, q, 2.0, "iso", d)
    ... except LandmarkError as e:
    ...     print(str(e)[:60])
    landmarks: hard landmarks 0 and 1 are incompatible with K=2:
    """
    if K is None:
        raise ValueError("landmark_weight: 'hard' landmarks are positional constraints of the projection "
                         "onto the distortion bound; give K (a number) or use a soft weight")
    if kind != "iso":
        return
    ratio, i, j = largest_stretch(p, q)
    if ratio > K:
        pp, qq = domain.model_to_pixel(p), domain.model_to_pixel(q)
        raise LandmarkError(
            f"landmarks: hard landmarks {i} and {j} are incompatible with K={K:g}: their fixed points "
            f"{pp[i].tolist()} and {pp[j].tolist()} (px) must map to {qq[i].tolist()} and {qq[j].tolist()}, "
            f"a local stretch of {ratio:.3g} > K between them (a map of iso distortion <= K stretches "
            "distances by at most K); raise K, drop one of them, or use a soft landmark_weight")


def landmark_summary(pmap: PlanarMap, p: torch.Tensor, q: torch.Tensor, weight: Union[float, str]) -> Dict[str, Any]:
    """The landmark part of a registration report: per map the target registration errors
    (px) before (the identity) and after ``pmap``, their mean and max, and the weight.

    >>> from torchppm import BSplineBasis
    >>> m = PlanarMap(BSplineBasis(Domain.from_shape(9, 9), (4, 4)))
    >>> landmark_summary(m, torch.tensor([[0.5, 0.5]]), torch.tensor([[0.5, 0.875]]), 1.0)["tre_px"]
    [[3.0]]
    """
    before = landmark_errors(PlanarMap(pmap.basis, batch_size=pmap.batch_size), p, q)
    after = landmark_errors(pmap, p, q)
    return {"tre_before_px": before.tolist(), "tre_px": after.tolist(), "tre_mean_px": after.mean(1).tolist(),
            "tre_max_px": after.amax(1).tolist(), "weight": weight}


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
