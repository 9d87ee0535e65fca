"""``nn.Module`` forms of the similarity measures (:mod:`torchppm.metrics`)."""
from __future__ import annotations

from typing import Optional

import torch  # noqa: F401  (the docstring examples)
from torch import Tensor, nn

from .._checks import check_choice, check_int, check_positive
from ._common import Window
from .lncc import _check_window, lncc
from .mi import _KERNELS, _check_sigma, mutual_information
from .ssd_ncc import ncc, ssd

__all__ = ["SSD", "NCC", "LocalNCC", "MutualInformation"]


# --------------------------------------------------------------------------- modules
_REDUCTIONS = ("mean", "sum", "none")


class _MetricModule(nn.Module):
    def __init__(self, reduction: str = "mean") -> None:
        super().__init__()
        self.reduction = check_choice(reduction, "reduction", _REDUCTIONS)

    def _reduce(self, loss: Tensor) -> Tensor:
        if self.reduction == "mean":
            return loss.mean()
        if self.reduction == "sum":
            return loss.sum()
        return loss

    def extra_repr(self) -> str:
        return f"reduction={self.reduction!r}"


class SSD(_MetricModule):
    """Module form of :func:`ssd`; ``forward(a, b, mask=None)`` returns the loss
    reduced over the batch (``reduction='mean'|'sum'|'none'``).

    >>> SSD(reduction="sum")(torch.zeros(2, 1, 2, 2), torch.ones(2, 1, 2, 2))
    tensor(2.)
    """

    def forward(self, a: Tensor, b: Tensor, mask: Optional[Tensor] = None) -> Tensor:
        return self._reduce(ssd(a, b, mask=mask))


class NCC(_MetricModule):
    """Module form of :func:`ncc` (loss ``1 - NCC``).

    >>> a = torch.arange(16.0).reshape(4, 4)
    >>> round(float(NCC()(a, a)), 6)
    0.0
    """

    def __init__(self, eps: float = 1e-8, reduction: str = "mean") -> None:
        super().__init__(reduction)
        self.eps = check_positive(eps, "eps")

    def forward(self, a: Tensor, b: Tensor, mask: Optional[Tensor] = None) -> Tensor:
        return self._reduce(ncc(a, b, mask=mask, eps=self.eps))


class LocalNCC(_MetricModule):
    """Module form of :func:`lncc` (loss ``1 - mean local NCC``).

    >>> LocalNCC(window=5)
    LocalNCC(window=(5, 5), eps=1e-05, reduction='mean')
    """

    def __init__(self, window: Window = 9, eps: float = 1e-5, reduction: str = "mean") -> None:
        super().__init__(reduction)
        self.window = _check_window(window)
        self.eps = check_positive(eps, "eps")

    def forward(self, a: Tensor, b: Tensor, mask: Optional[Tensor] = None) -> Tensor:
        return self._reduce(lncc(a, b, window=self.window, mask=mask, eps=self.eps))

    def extra_repr(self) -> str:
        return f"window={self.window}, eps={self.eps}, " + super().extra_repr()


class MutualInformation(_MetricModule):
    """Module form of :func:`mutual_information` (loss ``-MI``).

    >>> MutualInformation(bins=16)
    MutualInformation(bins=16, sigma=None, kernel='gaussian', reduction='mean')
    """

    def __init__(self, bins: int = 32, sigma: Optional[float] = None, kernel: str = "gaussian",
                 reduction: str = "mean") -> None:
        super().__init__(reduction)
        self.bins = check_int(bins, "bins", lo=2)
        self.sigma = _check_sigma(sigma)
        self.kernel = check_choice(kernel, "kernel", _KERNELS)

    def forward(self, a: Tensor, b: Tensor, mask: Optional[Tensor] = None) -> Tensor:
        return self._reduce(mutual_information(a, b, bins=self.bins, mask=mask,
                                               sigma=self.sigma, kernel=self.kernel))

    def extra_repr(self) -> str:
        return (f"bins={self.bins}, sigma={self.sigma}, kernel={self.kernel!r}, "
                + super().extra_repr())
