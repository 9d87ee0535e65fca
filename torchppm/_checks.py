"""Input validation shared by every public function.

One rule for the whole package: a value of the wrong *type* raises ``TypeError``, a value of
the right type but out of range (NaN, inf, negative, unknown name ...) raises ``ValueError``;
both messages start with the argument's name.

>>> check_positive(2, "alpha")
2.0
>>> check_kind("conf")
'conf'
>>> try:
...     check_positive("a", "alpha")
... except TypeError as e:
...     print(e)
alpha: expected a number, got 'a'
"""
from __future__ import annotations

import math
import numbers
from typing import Any, Optional, Sequence, Tuple

import numpy as np
import torch

__all__ = [
    "KINDS",
    "as_tensor",
    "check_points",
    "check_finite",
    "check_number",
    "check_positive",
    "check_nonneg",
    "check_K",
    "check_int",
    "check_int_pair",
    "check_choice",
    "check_kind",
    "check_bool",
    "check_device",
]

#: the two distortion kinds of the paper: isometric (eq. 23) and conformal (eq. 24)
KINDS = ("iso", "conf")


def as_tensor(value: Any, name: str, dtype: Optional[torch.dtype] = None,
              device: Optional[torch.device] = None) -> torch.Tensor:
    """Convert ``value`` (tensor, numpy array, sequence) to a real floating tensor.

    Integer inputs become ``float64`` (or ``dtype``); complex, boolean, string and object
    inputs raise ``TypeError``.

    >>> as_tensor([[1, 2]], "points").dtype
    torch.float64
    """
    if isinstance(value, torch.Tensor):
        t = value
    else:
        if value is None or isinstance(value, (str, bytes)):
            raise TypeError(f"{name}: expected a tensor or array, got {type(value).__name__}")
        try:
            arr = np.asarray(value)
            if arr.dtype.kind in "iuf" and arr.strides and any(s < 0 for s in arr.strides):
                arr = np.ascontiguousarray(arr)
            t = torch.as_tensor(arr)
        except Exception as exc:
            raise TypeError(f"{name}: cannot convert {type(value).__name__} to a tensor") from exc
    if t.dtype == torch.bool or not (t.is_floating_point() or t.dtype in (
            torch.int8, torch.int16, torch.int32, torch.int64, torch.uint8)):
        raise TypeError(f"{name}: expected a real numeric tensor, got dtype {t.dtype}")
    if dtype is not None or not t.is_floating_point():
        t = t.to(dtype or torch.float64)
    if device is not None:
        t = t.to(device)
    return t


def check_finite(t: torch.Tensor, name: str) -> torch.Tensor:
    """Raise ``ValueError`` if ``t`` holds NaN or inf; return ``t``.

    >>> check_finite(torch.ones(2), "x").shape
    torch.Size([2])
    """
    if t.is_floating_point() and t.numel():
        # one reduction first (cheap); the element-wise test only when the sum is not finite
        with torch.no_grad():
            s = t.detach().sum()
        if not bool(torch.isfinite(s)) and not bool(torch.isfinite(t.detach()).all()):
            raise ValueError(f"{name}: contains NaN or inf values")
    return t


def check_points(points: Any, name: str = "points", dtype: Optional[torch.dtype] = torch.float64,
                 device: Optional[torch.device] = None, allow_batch: bool = True) -> torch.Tensor:
    """Validate points ``(N, 2)`` or ``(B, N, 2)`` in (x, y) order and return a tensor.

    >>> check_points([[0.0, 1.0]]).shape
    torch.Size([1, 2])
    """
    t = as_tensor(points, name, dtype=dtype, device=device)
    ok = (t.ndim == 2 or (allow_batch and t.ndim == 3)) and t.shape[-1] == 2
    if not ok:
        want = "(N, 2) or (B, N, 2)" if allow_batch else "(N, 2)"
        raise ValueError(f"{name}: expected shape {want} in (x, y) order, got {tuple(t.shape)}")
    return check_finite(t, name)


def check_number(value: Any, name: str, lo: Optional[float] = None, hi: Optional[float] = None,
                 lo_open: bool = False, allow_inf: bool = False, allow_none: bool = False) -> Optional[float]:
    """A real scalar in ``[lo, hi]`` (``(lo, hi]`` with ``lo_open``); ``None`` if allowed.

    Booleans, strings and other non-numbers raise ``TypeError``; NaN, inf (unless
    ``allow_inf``) and values out of range raise ``ValueError``.

    >>> check_number(0.5, "t", lo=0, hi=1)
    0.5
    """
    if value is None and allow_none:
        return None
    if isinstance(value, torch.Tensor) and value.numel() == 1 and not value.is_complex():
        value = value.item()
    elif isinstance(value, np.ndarray) and value.ndim == 0:
        value = value.item()
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name}: expected a number, got {value!r}")
    v = float(value)
    if math.isnan(v) or (math.isinf(v) and not allow_inf):
        raise ValueError(f"{name}: must be finite, got {value!r}")
    if lo is not None and (v < lo or (lo_open and v == lo)):
        op = ">" if lo_open else ">="
        raise ValueError(f"{name}: must be {op} {lo:g}, got {value!r}")
    if hi is not None and v > hi:
        raise ValueError(f"{name}: must be <= {hi:g}, got {value!r}")
    return v


def check_positive(value: Any, name: str, allow_inf: bool = False) -> float:
    """A strictly positive scalar (finite unless ``allow_inf``).

    >>> check_positive(1e-3, "tol")
    0.001
    """
    return check_number(value, name, lo=0.0, lo_open=True, allow_inf=allow_inf)


def check_nonneg(value: Any, name: str, allow_inf: bool = False) -> float:
    """A scalar ``>= 0`` (finite unless ``allow_inf``).

    >>> check_nonneg(0, "alpha")
    0.0
    """
    return check_number(value, name, lo=0.0, allow_inf=allow_inf)


def check_K(K: Any, name: str = "K") -> float:
    """A distortion bound: finite and ``>= 1``.

    >>> check_K(3)
    3.0
    """
    return check_number(K, name, lo=1.0)


def check_int(value: Any, name: str, lo: Optional[int] = None, hi: Optional[int] = None) -> int:
    """An integer in ``[lo, hi]`` (numpy integers and integral tensors accepted, floats not).

    >>> check_int(3, "levels", lo=1)
    3
    """
    if isinstance(value, torch.Tensor) and value.numel() == 1 and not value.is_floating_point() \
            and value.dtype != torch.bool:
        value = int(value.item())
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Integral):
        raise TypeError(f"{name}: expected an integer, got {value!r}")
    v = int(value)
    if lo is not None and v < lo:
        raise ValueError(f"{name}: must be >= {lo}, got {v}")
    if hi is not None and v > hi:
        raise ValueError(f"{name}: must be <= {hi}, got {v}")
    return v


def check_int_pair(value: Any, name: str, lo: Optional[int] = None) -> Tuple[int, int]:
    """An integer ``k`` (meaning ``(k, k)``) or a pair of integers, each ``>= lo``.

    >>> check_int_pair(3, "grid"), check_int_pair((4, 5), "grid")
    ((3, 3), (4, 5))
    """
    if isinstance(value, (tuple, list)):
        if len(value) != 2:
            raise ValueError(f"{name}: expected an int or a pair of ints, got {value!r}")
        return check_int(value[0], name, lo=lo), check_int(value[1], name, lo=lo)
    k = check_int(value, name, lo=lo)
    return k, k


def check_choice(value: Any, name: str, choices: Sequence[str]) -> str:
    """One of ``choices`` (strings).

    >>> check_choice("ncc", "metric", ("ncc", "ssd"))
    'ncc'
    """
    if not isinstance(value, str):
        raise TypeError(f"{name}: expected one of {list(choices)}, got {type(value).__name__} {value!r}")
    if value not in choices:
        raise ValueError(f"{name}: expected one of {list(choices)}, got {value!r}")
    return value


def check_kind(kind: Any, name: str = "kind") -> str:
    """``'iso'`` (isometric distortion) or ``'conf'`` (conformal distortion).

    >>> check_kind("iso")
    'iso'
    """
    return check_choice(kind, name, KINDS)


def check_bool(value: Any, name: str) -> bool:
    """A real boolean (``True`` / ``False``, numpy booleans accepted).

    >>> check_bool(True, "resume")
    True
    """
    if not isinstance(value, (bool, np.bool_)):
        raise TypeError(f"{name}: expected True or False, got {value!r}")
    return bool(value)


def check_device(device: Any, name: str = "device") -> torch.device:
    """A torch device that this process can use: a :class:`torch.device` or its string
    (``"cpu"``, ``"cuda"``, ``"cuda:1"``, ``"mps"``); a CUDA or MPS device where torch has none
    (a CPU build, no GPU, an index past the last GPU) is a ``ValueError`` naming ``name``, not the
    assertion torch raises at the first tensor.

    >>> check_device("cpu")
    device(type='cpu')
    >>> try:
    ...     check_device("gpu")
    ... except ValueError as e:
    ...     print(str(e)[:33])
    device: not a torch device: 'gpu'
    """
    if not isinstance(device, (str, torch.device)):
        raise TypeError(f"{name}: expected a torch.device or a string such as 'cpu' or 'cuda', "
                        f"got {type(device).__name__}")
    try:
        dev = torch.device(device)
    except (RuntimeError, ValueError) as exc:
        raise ValueError(f"{name}: not a torch device: {device!r} ({exc})") from exc
    if dev.type == "cuda":
        n = torch.cuda.device_count() if torch.cuda.is_available() else 0
        if n == 0:
            raise ValueError(f"{name}: {device!r} asked for, but torch has no CUDA device here (torch "
                             f"{torch.__version__}; torch.cuda.is_available() is False); use 'cpu'")
        if dev.index is not None and dev.index >= n:
            raise ValueError(f"{name}: {device!r} asked for, but torch sees {n} CUDA device(s)")
    elif dev.type == "mps" and not (hasattr(torch.backends, "mps") and torch.backends.mps.is_available()):
        raise ValueError(f"{name}: {device!r} asked for, but torch has no MPS device here; use 'cpu'")
    return dev
