"""The ``--device`` option of the benchmark scripts (torchppm's side of a benchmark on a GPU)."""
from __future__ import annotations

import argparse
from typing import Optional

import torch

__all__ = ["check_device", "synchronize"]


def check_device(parser: argparse.ArgumentParser, device: Optional[str]) -> Optional[torch.device]:
    """``device`` (a ``--device`` value, ``None``: not given) as a ``torch.device``; an unknown
    one, or CUDA on a machine without it, is the parser's usage error (exit 2)."""
    if device is None:
        return None
    try:
        dev = torch.device(device)
    except RuntimeError as exc:
        parser.error(f"--device: {exc}")
    if dev.type == "cuda" and not torch.cuda.is_available():
        parser.error(f"--device {device}: CUDA is not available on this machine")
    return dev


def synchronize(device: Optional[str]) -> None:
    """Wait for the device's queued work (CUDA timings; a no-op on the CPU)."""
    if device is not None and torch.device(device).type == "cuda":
        torch.cuda.synchronize(device)
