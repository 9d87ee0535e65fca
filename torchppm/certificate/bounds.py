"""Distortion bounds on the domain, eq. (11) (:func:`iso_bound`) and eq. (13) (:func:`conf_bound`),
and the three control strategies of Sec. 4 (:func:`strategy1` eq. 11 / 13, :func:`strategy2`
eq. 14 / 15, :func:`strategy3` eq. 16 / 17), each returning a :class:`StrategyResult`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Optional, Tuple

from ._validation import _check_kind, _check_Kv, _check_nonneg, _check_pos
from .moduli import _as_modulus

__all__ = [
    "iso_bound",
    "conf_bound",
    "StrategyResult",
    "strategy1",
    "strategy2",
    "strategy3",
    "_need_delta",
]

# ============================================================================ bounds (eq. 11, 13)
def iso_bound(Sigma_max: float, sigma_min: float, omega_h: float) -> Optional[float]:
    """Isometric distortion bound on the domain, eq. (11) in its Lemma-1 form.

    ``D_iso(x) <= max(Sigma_max + w, 1 / (sigma_min - w))`` with ``w = omega(h)``, where
    ``Sigma_max`` / ``sigma_min`` bound ``Sigma`` / ``sigma`` on the collocation points (eq. 10
    is the case ``Sigma_max = K``, ``sigma_min = 1/K``). Returns ``None`` when
    ``sigma_min <= w``: then ``sigma`` may vanish and nothing is certified.
    """
    S = _check_nonneg(Sigma_max, "Sigma_max")
    s = _check_nonneg(sigma_min, "sigma_min")
    w = _check_nonneg(omega_h, "omega_h")
    if not math.isfinite(S) or not math.isfinite(s):
        raise ValueError("Sigma_max, sigma_min: must be finite")
    if s > S:
        raise ValueError(f"sigma_min: must be <= Sigma_max, got {sigma_min!r} > {Sigma_max!r}")
    if not s > w:
        return None
    return max(S + w, 1.0 / (s - w))  # eq. (11)


def conf_bound(K: float, delta: float, omega_h: float) -> Optional[float]:
    """Conformal distortion bound on the domain, eq. (13): ``K (delta + w) / (delta - w)``.

    ``K``: conformal distortion bound on the collocation points; ``delta``: lower bound of
    ``sigma`` on them (eq. 12); ``w = omega(h)``. Returns ``None`` when ``delta <= w``.
    (``sigma(x) >= delta - w`` then also holds everywhere.)
    """
    Kv = _check_Kv(K, "K")
    d = _check_pos(delta, "delta")
    w = _check_nonneg(omega_h, "omega_h")
    if not d > w:
        return None
    return Kv * (d + w) / (d - w)  # eq. (13)


# ============================================================================ strategies
@dataclass(frozen=True)
class StrategyResult:
    """Outcome of a control strategy of Sec. 4.

    Attributes:
        strategy: 1, 2 or 3.
        kind: ``"iso"`` or ``"conf"``.
        value: strategy 1: ``K_max``; strategy 2: the fill distance ``h`` (``inf`` when the
            modulus vanishes); strategy 3: the bound ``K`` to enforce on the points.
            ``None`` when nothing can be certified.
        reason: why ``value`` is ``None`` (else ``None``).
        omega_h: ``omega(h)`` used (strategies 1 and 3) or reached (strategy 2).
    """

    strategy: int
    kind: str
    value: Optional[float]
    reason: Optional[str] = None
    omega_h: Optional[float] = None

    @property
    def ok(self) -> bool:
        """Whether a value was certified."""
        return self.value is not None


def _need_delta(kind: str, delta: Any) -> Optional[float]:
    if kind == "conf":
        if delta is None:
            raise ValueError("delta: the conformal bound needs delta > 0 (eq. 12)")
        return _check_pos(delta, "delta")
    if delta is not None:
        _check_pos(delta, "delta")
    return None


def _omega_at(h: float, omega: Any, strategy: int, kind: str) -> Tuple[float, Optional["StrategyResult"]]:
    """``omega(h)`` for strategies 1 and 3, or the "cannot certify" result when ``h`` is beyond
    the modulus' validity range (TPS: ``t <= 0.29``)."""
    hv = _check_pos(h, "h")
    mod = _as_modulus(omega)
    w = mod(hv)
    if not math.isfinite(w):
        return w, StrategyResult(strategy, kind, None, f"h = {hv:.6g} exceeds the modulus' validity "
                                 f"range ({mod.t_max:.6g})", w)
    return w, None


def strategy1(K: float, h: float, omega: Any, kind: str = "iso", delta: Optional[float] = None
              ) -> StrategyResult:
    """Strategy 1: given ``K`` enforced on ``Z`` and its fill distance ``h``, bound ``K_max``.

    iso: eq. (11) ``K_max = max(K + w, 1/(1/K - w))``, needs ``1/K > w``;
    conf: eq. (13) ``K_max = K (delta + w)/(delta - w)``, needs ``delta > w``; ``w = omega(h)``.

    Args:
        K: bound on the collocation points (``>= 1``).
        h: fill distance (``> 0``, model units).
        omega: :class:`Modulus`, callable or Lipschitz constant of ``Sigma``, ``sigma``.
        kind: ``"iso"`` or ``"conf"``; delta: ``sigma`` lower bound on ``Z`` (conf only).
    """
    kind = _check_kind(kind)
    Kv = _check_Kv(K, "K")
    d = _need_delta(kind, delta)
    w, out_of_range = _omega_at(h, omega, 1, kind)
    if out_of_range is not None:
        return out_of_range
    if kind == "iso":
        v = iso_bound(Kv, 1.0 / Kv, w)
        if v is None:
            return StrategyResult(1, kind, None, f"1/K = {1.0 / Kv:.6g} <= omega(h) = {w:.6g}: "
                                                 "cannot bound (eq. 11)", w)
        return StrategyResult(1, kind, v, None, w)
    v = conf_bound(Kv, d, w)
    if v is None:
        return StrategyResult(1, kind, None, f"delta = {d:.6g} <= omega(h) = {w:.6g}: cannot bound (eq. 13)", w)
    return StrategyResult(1, kind, v, None, w)


def strategy2(K: float, K_max: float, omega: Any, kind: str = "iso", delta: Optional[float] = None
              ) -> StrategyResult:
    """Strategy 2: given ``K`` on ``Z`` and a target ``K_max > K``, the fill distance that suffices.

    iso: eq. (14) ``h = omega^-1(min(K_max - K, 1/K - 1/K_max))``;
    conf: eq. (15) ``h = omega^-1(delta (K_max - K)/(K_max + K))``.
    ``omega^-1`` is the largest ``t`` with ``omega(t) <= y`` (bisection for non-Lipschitz moduli,
    capped at the modulus' validity range); ``value = inf`` when ``omega`` vanishes.
    """
    kind = _check_kind(kind)
    Kv = _check_Kv(K, "K")
    Km = _check_Kv(K_max, "K_max")
    mod = _as_modulus(omega)
    d = _need_delta(kind, delta)
    if not Km > Kv:
        if mod.is_zero and Km == Kv:
            return StrategyResult(2, kind, mod.t_max, None, 0.0)
        return StrategyResult(2, kind, None, f"K_max = {Km:.6g} must exceed K = {Kv:.6g}")
    if kind == "iso":
        y = min(Km - Kv, 1.0 / Kv - 1.0 / Km)  # eq. (14)
    else:
        y = d * (Km - Kv) / (Km + Kv)  # eq. (15)
    hv = mod.inverse(y)
    if not hv > 0:
        return StrategyResult(2, kind, None, "the modulus admits no positive fill distance", y)
    return StrategyResult(2, kind, hv, None, mod(hv) if math.isfinite(hv) else 0.0)


def strategy3(K_max: float, h: float, omega: Any, kind: str = "iso", delta: Optional[float] = None
              ) -> StrategyResult:
    """Strategy 3: given ``h`` and a target ``K_max``, the bound ``K`` to enforce on ``Z``.

    iso: eq. (16) ``K = min(K_max - w, 1/(1/K_max + w))``;
    conf: eq. (17) ``K = K_max (delta - w)/(delta + w)`` with ``delta > w`` required
    (``delta`` is the ``sigma`` lower bound enforced on ``Z``). ``None`` when ``K < 1``.
    """
    kind = _check_kind(kind)
    Km = _check_Kv(K_max, "K_max")
    d = _need_delta(kind, delta)
    w, out_of_range = _omega_at(h, omega, 3, kind)
    if out_of_range is not None:
        return out_of_range
    if kind == "iso":
        Kv = min(Km - w, 1.0 / (1.0 / Km + w))  # eq. (16)
    else:
        if not d > w:
            return StrategyResult(3, kind, None, f"delta = {d:.6g} <= omega(h) = {w:.6g} (eq. 17)", w)
        Kv = Km * (d - w) / (d + w)  # eq. (17)
    if Kv < 1.0:
        return StrategyResult(3, kind, None, f"no K >= 1 reaches K_max = {Km:.6g} at h = {float(h):.6g} "
                                             f"(omega(h) = {w:.6g})", w)
    return StrategyResult(3, kind, Kv, None, w)
