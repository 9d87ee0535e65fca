"""Argument checks shared by the certificate modules: ``kind``, ``method`` and numbers
(``>= 0``, ``> 0``, ``>= 1``).
"""
from __future__ import annotations

import math
from typing import Any

from .._checks import check_K, check_nonneg, check_positive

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
    return check_nonneg(value, name, allow_inf=True)


def _check_pos(value: Any, name: str) -> float:
    return check_positive(value, name)


def _check_Kv(value: Any, name: str) -> float:
    return check_K(value, name)


def _check_method(method: Any) -> str:
    if method not in _METHODS:
        raise ValueError(f"method: expected 'local' or 'paper', got {method!r}")
    return method


def _check_delta(delta: Any) -> Any:
    """``None`` (use the measured ``sigma``) or a positive ``delta``."""
    return None if delta is None else _check_pos(delta, "delta")
