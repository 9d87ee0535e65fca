"""Argument checks shared by the certificate modules: ``kind``, ``method`` and numbers
(``>= 0``, ``> 0``, ``>= 1``).
"""
from __future__ import annotations

import math
from typing import Any

from .._checks import check_K, check_positive

__all__ = [
    "_KINDS",
    "_METHODS",
    "_check_kind",
    "_check_nonneg",
    "_check_pos",
    "_check_Kv",
    "_check_method",
    "_check_delta",
]

_KINDS = ("iso", "conf")
_METHODS = ("local", "paper")


# ============================================================================ checks
def _check_kind(kind: Any) -> str:
    if kind not in _KINDS:
        raise ValueError(f"kind: expected 'iso' or 'conf', got {kind!r}")
    return kind


def _check_nonneg(value: Any, name: str) -> float:
    if isinstance(value, bool):
        raise ValueError(f"{name}: expected a number >= 0, got {value!r}")
    try:
        v = float(value)
    except Exception as exc:
        raise ValueError(f"{name}: expected a number >= 0, got {value!r}") from exc
    if math.isnan(v) or v < 0:
        raise ValueError(f"{name}: must be >= 0 (inf allowed), got {value!r}")
    return v


def _check_pos(value: Any, name: str) -> float:
    if isinstance(value, bool):
        raise ValueError(f"{name}: expected a positive number, got {value!r}")
    return check_positive(value, name)


def _check_Kv(value: Any, name: str) -> float:
    if isinstance(value, bool):
        raise ValueError(f"{name}: expected a number >= 1, got {value!r}")
    return check_K(value, name)


def _check_method(method: Any) -> str:
    if method not in _METHODS:
        raise ValueError(f"method: expected 'local' or 'paper', got {method!r}")
    return method


def _check_delta(delta: Any) -> Any:
    """``None`` (use the measured ``sigma``) or a positive ``delta``."""
    return None if delta is None else _check_pos(delta, "delta")
