"""The one JSON encoder of the package: reports, certificates, summaries.

One rule: a non-finite float (NaN, inf) becomes ``null``; tensors and numpy values become
plain Python numbers and lists; dataclasses become dicts; paths become strings.

>>> to_jsonable({"k": float("nan"), "n": torch.tensor(2)})
{'k': None, 'n': 2}
>>> dumps({"x": float("inf")})
'{"x": null}'
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
from typing import Any

import numpy as np
import torch

__all__ = ["to_jsonable", "dumps", "write_json"]


def to_jsonable(obj: Any) -> Any:
    """Recursively convert ``obj`` to JSON-safe Python values (non-finite floats -> ``None``).

    >>> to_jsonable((1.5, np.float32(2), [float("-inf")]))
    [1.5, 2.0, [None]]
    """
    if obj is None or isinstance(obj, (str, bool)):
        return obj
    if isinstance(obj, (np.bool_,)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)) and not isinstance(obj, bool):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        f = float(obj)
        return f if math.isfinite(f) else None
    if isinstance(obj, torch.Tensor):
        return to_jsonable(obj.detach().cpu().tolist() if obj.ndim else obj.item())
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple, set, frozenset)):
        return [to_jsonable(v) for v in obj]
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        if hasattr(obj, "as_dict"):
            return to_jsonable(obj.as_dict())
        return to_jsonable({f.name: getattr(obj, f.name) for f in dataclasses.fields(obj)})
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    if hasattr(obj, "as_dict"):
        return to_jsonable(obj.as_dict())
    return str(obj)


def dumps(obj: Any, **kwargs: Any) -> str:
    """``json.dumps`` of :func:`to_jsonable` (strict JSON: never ``NaN`` / ``Infinity``).

    >>> dumps([1, float("nan")])
    '[1, null]'
    """
    return json.dumps(to_jsonable(obj), allow_nan=False, **kwargs)


def write_json(path: str, obj: Any, indent: int = 2) -> None:
    """Write ``obj`` as strict JSON to ``path`` (plain write; callers make it atomic).

    >>> import tempfile, os
    >>> p = os.path.join(tempfile.mkdtemp(), "r.json"); write_json(p, {"a": float("nan")})
    >>> open(p).read()
    '{\\n  "a": null\\n}'
    """
    with open(path, "w", encoding="utf-8") as fh:
        fh.write(dumps(obj, indent=indent))
