"""The ``--device`` option of the benchmark scripts (torchppm's side of a benchmark on a GPU)."""
from __future__ import annotations

import argparse
from typing import Optional

import torch

from torchppm._checks import check_device as _check_device

__all__ = ["check_device", "synchronize"]


def check_device(parser: argparse.ArgumentParser, device: Optional[str]) -> Optional[torch.device]:
    """``device`` (a ``--device`` value, ``None``: not given) as a ``torch.device``; an unknown
    one, or one torch does not have here (CUDA on a CPU build), is the parser's usage error (exit
    2), in the words of the library's own check (:func:`torchppm._checks.check_device`)."""
    if device is None:
        return None
    try:
        return _check_device(device, "--device")
    except (TypeError, ValueError) as exc:
        parser.error(str(exc))


def synchronize(device: Optional[str]) -> None:
    """Wait for the device's queued work (CUDA timings; a no-op on the CPU)."""
    if device is not None and torch.device(device).type == "cuda":
        torch.cuda.synchronize(device)
