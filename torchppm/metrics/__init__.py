"""Differentiable image similarity measures for registration.

Every functional metric takes two images ``a`` and ``b`` of shape ``(B, C, H, W)``
(``(C, H, W)`` and ``(H, W)`` are promoted to a batch of one) and returns a
per-batch **loss to minimise** of shape ``(B,)``:

- :func:`ssd`: mean squared difference; 0 for identical images.
- :func:`ncc`: ``1 - NCC`` in ``[0, 2]``; 0 for a perfect (positive affine)
  intensity match, 1 for uncorrelated or constant images, 2 for inverted ones.
- :func:`lncc`: ``1 - mean local NCC`` in ``[0, 2]``; about 0 for identical
  textured images.
- :func:`mutual_information`: ``-MI`` in nats (``<= 0``); smaller is better,
  and ``b = a`` and ``b = 1 - a`` give exactly the same value.

The raw similarities (larger is better) are available as :func:`ncc_similarity`,
:func:`lncc_similarity` and :func:`mi_similarity`.

Multi-channel images are handled channel by channel: the statistic is computed
per channel and averaged over channels, with equal weights or with
``channel_weights`` (``C`` non-negative numbers, normalised to sum 1; e.g. to
favour one stain or colour channel).

Intensity scale: NCC, LNCC and MI are invariant to a global ``a -> s a + t``
(``s > 0``; MI also ``s < 0``): the ``eps`` of NCC and LNCC is relative, in units
of each image's squared intensity range over the selected pixels, and MI
normalises each image to its range. SSD is in squared intensity units and is
*not* invariant; :func:`torchppm.register.register` therefore divides both images
by the fixed image's robust range before using it.

An optional ``mask`` weights pixels: bool or non-negative float of shape
``(H, W)``, ``(B, H, W)``, ``(B, 1, H, W)`` or ``(B, C, H, W)`` (a batch size of
1 broadcasts).  Pixels of weight 0 do not influence the result at all.

>>> import torch
>>> a = torch.rand(1, 1, 16, 16, generator=torch.Generator().manual_seed(0))
>>> float(ssd(a, a)), round(float(ncc(a, 2 * a + 1)), 6)
(0.0, 0.0)
"""
from __future__ import annotations

import functools
import logging
from typing import Callable, Dict

from torch import Tensor

from .lncc import lncc, lncc_similarity
from .mi import _mi_unchecked, mi_memberships, mi_similarity, mutual_information
from .modules import LocalNCC, MutualInformation, NCC, SSD
from .ssd_ncc import _ncc_unchecked, _ssd_unchecked, ncc, ncc_similarity, ssd

__all__ = [
    "ssd",
    "ncc",
    "ncc_similarity",
    "lncc",
    "lncc_similarity",
    "mutual_information",
    "mi_similarity",
    "mi_memberships",
    "SSD",
    "NCC",
    "LocalNCC",
    "MutualInformation",
    "get_metric",
    "unchecked",
]

logger = logging.getLogger(__name__)


# --------------------------------------------------------------------------- registry
_REGISTRY: Dict[str, Callable[..., Tensor]] = {
    "ssd": ssd,
    "ncc": ncc,
    "lncc": lncc,
    "mi": mutual_information,
}


def get_metric(name: str) -> Callable[..., Tensor]:
    """Functional loss for ``name`` in ``'ssd' | 'ncc' | 'lncc' | 'mi'``
    (case-insensitive); each returns a ``(B,)`` loss to minimise.

    >>> get_metric(" NCC ") is ncc
    True
    """
    if not isinstance(name, str):
        raise TypeError(f"name: expected a metric name, one of {sorted(_REGISTRY)}, got {name!r}")
    key = name.strip().lower()
    if key not in _REGISTRY:
        raise ValueError(f"name: unknown metric {name!r}; expected one of {sorted(_REGISTRY)}")
    return _REGISTRY[key]


#: the metrics with an unchecked twin (same arithmetic, no input checks)
_UNCHECKED: Dict[Callable[..., Tensor], Callable[..., Tensor]] = {ncc: _ncc_unchecked, ssd: _ssd_unchecked,
                                                                   mutual_information: _mi_unchecked}


def unchecked(metric: Callable[..., Tensor]) -> Callable[..., Tensor]:
    """The same loss as ``metric`` (one of :func:`get_metric`'s, or a ``functools.partial`` of
    one) without its input checks, for a caller that evaluates it thousands of times on inputs
    it has checked once: ``a, b (B, C, H, W)`` of one floating dtype and device, ``mask`` ``None``
    or non-negative weights broadcastable to them with a positive sum per item and channel.
    The checks (finite values, shapes, mask range) cost a dozen tensor operations and three
    device synchronisations per call. Metrics without a twin are returned as they are.

    >>> import torch
    >>> a = torch.rand(1, 1, 8, 8, generator=torch.Generator().manual_seed(0))
    >>> bool(unchecked(ncc)(a, 2 * a) == ncc(a, 2 * a)), unchecked(lncc) is lncc
    (True, True)
    """
    if isinstance(metric, functools.partial) and metric.func in _UNCHECKED and not metric.args:
        return functools.partial(_UNCHECKED[metric.func], **metric.keywords)
    return _UNCHECKED.get(metric, metric)
