"""The machine a benchmark ran on: the one record every script puts in its JSON lines."""
from __future__ import annotations

import os
import platform
from typing import Any, Dict, Optional

import torch

__all__ = ["cpu_model", "machine_info"]


def cpu_model() -> Optional[str]:
    """The CPU's model name (``/proc/cpuinfo``; else the platform's processor, ``None`` when unknown).

    >>> cpu_model() is None or isinstance(cpu_model(), str)
    True
    """
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or None


def machine_info(**extra: Any) -> Dict[str, Any]:
    """CPU count and model, torch's intra-op threads and version, Python, the architecture and
    the 1-minute load average at the call, and ``extra``.

    >>> sorted(machine_info(note=1))[:4]
    ['cpu_count', 'cpu_model', 'loadavg_1min', 'machine']
    """
    try:
        load: Optional[float] = round(os.getloadavg()[0], 2)
    except (AttributeError, OSError):
        load = None
    return {"cpu_count": os.cpu_count(), "cpu_model": cpu_model(), "torch_threads": torch.get_num_threads(),
            "torch_version": torch.__version__, "python": platform.python_version(), "machine": platform.machine(),
            "loadavg_1min": load, **extra}
