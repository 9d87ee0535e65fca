"""Distortion bounds on the domain, eq. (11) (:func:`iso_bound`) and eq. (13) (:func:`conf_bound`),
the three control strategies of Sec. 4 (:func:`strategy1` eq. 11 / 13, :func:`strategy2`
eq. 14 / 15, :func:`strategy3` eq. 16 / 17), each returning a :class:`StrategyResult`, and the
bounds proven from one scan of a grid (:func:`block_bounds`, :class:`BlockBounds`).

>>> strategy1(2.0, 0.01, 10.0).value  # eq. (11): max(2 + 0.1, 1/(0.5 - 0.1))
2.5
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, List, Optional, Tuple

import torch

from .._checks import check_K, check_kind, check_nonneg, check_positive
from .grid import ScanGrid
from .moduli import Modulus, as_modulus
from .scan import ScanStats

__all__ = [
    "ROUND_MARGIN",
    "iso_bound",
    "conf_bound",
    "StrategyResult",
    "strategy1",
    "strategy2",
    "strategy3",
    "BlockBounds",
    "block_bounds",
    "local_iso_bound",
]

#: relative floating-point margin added to omega(h) by :func:`block_bounds`
ROUND_MARGIN = 1e-12

# ============================================================================ bounds (eq. 11, 13)
def iso_bound(Sigma_max: float, sigma_min: float, omega_h: float) -> Optional[float]:
    """Isometric distortion bound on the domain, eq. (11) in its Lemma-1 form.

    ``D_iso(x) <= max(Sigma_max + w, 1 / (sigma_min - w))`` with ``w = omega(h)``, where
    ``Sigma_max`` / ``sigma_min`` bound ``Sigma`` / ``sigma`` on the collocation points (eq. 10
    is the case ``Sigma_max = K``, ``sigma_min = 1/K``). Returns ``None`` when
    ``sigma_min <= w``: then ``sigma`` may vanish and nothing is certified.

    >>> iso_bound(1.5, 0.8, 0.05)
    1.55
    >>> iso_bound(1.5, 0.8, 0.9) is None
    True
    """
    S = check_nonneg(Sigma_max, "Sigma_max", allow_inf=True)
    s = check_nonneg(sigma_min, "sigma_min", allow_inf=True)
    w = check_nonneg(omega_h, "omega_h", allow_inf=True)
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

    >>> conf_bound(2.0, 0.5, 0.25)  # 2 * 0.75 / 0.25
    6.0
    """
    Kv = check_K(K, "K")
    d = check_positive(delta, "delta")
    w = check_nonneg(omega_h, "omega_h", allow_inf=True)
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

    >>> StrategyResult(1, "iso", None, "cannot bound").ok
    False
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
    """``delta`` of eq. (12): required (``> 0``) for ``kind="conf"``, checked and unused for iso."""
    if kind == "conf":
        if delta is None:
            raise ValueError("delta: the conformal bound needs delta > 0 (eq. 12)")
        return check_positive(delta, "delta")
    if delta is not None:
        check_positive(delta, "delta")
    return None


def _omega_at(h: float, omega: Any, strategy: int, kind: str) -> Tuple[float, Optional["StrategyResult"]]:
    """``omega(h)`` for strategies 1 and 3, or the "cannot certify" result when ``h`` is beyond
    the modulus' validity range (TPS: ``t <= 0.29``)."""
    hv = check_positive(h, "h")
    mod = as_modulus(omega)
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

    >>> strategy1(2.0, 0.25, 1.0, "conf", delta=0.5).value  # eq. (13): 2 * 0.75 / 0.25
    6.0
    >>> strategy1(2.0, 0.1, 10.0).reason
    '1/K = 0.5 <= omega(h) = 1: cannot bound (eq. 11)'
    """
    kind = check_kind(kind)
    Kv = check_K(K, "K")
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

    >>> strategy2(2.0, 4.0, 1.0).value  # eq. (14): min(4 - 2, 1/2 - 1/4) / 1
    0.25
    """
    kind = check_kind(kind)
    Kv = check_K(K, "K")
    Km = check_K(K_max, "K_max")
    mod = as_modulus(omega)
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

    >>> strategy3(3.0, 0.5, 1.0, "conf", delta=1.5).value  # eq. (17): 3 * 1 / 2
    1.5
    """
    kind = check_kind(kind)
    Km = check_K(K_max, "K_max")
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


def local_iso_bound(up2: float, lo2: float, margin: float) -> float:
    """The isometric local bound ``max(Sigma_upper, 1 / sigma_lower)`` from a scan's ``up2max =
    max_z (S2 + 2 h L_z)`` and ``lo2min = min_z (s2 - 2 h L_z)`` (:class:`~torchppm.certificate.scan.ScanStats`)
    with the rounding ``margin``: ``Sigma_upper = up2 / 2 + margin``, ``sigma_lower = lo2 / 2 - margin``;
    ``inf`` where ``sigma_lower <= 0`` (nothing proven).

    >>> local_iso_bound(2.4, 1.6, 0.0), local_iso_bound(2.4, 0.0, 0.0)
    (1.25, inf)
    """
    lo = 0.5 * lo2 - margin
    return max(0.5 * up2 + margin, 1.0 / lo) if lo > 0 else math.inf


# ============================================================================ bounds of one scan
@dataclass(frozen=True)
class BlockBounds:
    """What one scan of a grid proves about one map on the grid's block (see :func:`block_bounds`).

    Attributes:
        s2min: ``min_z 2 (|J_S| - |J_A|)`` (signed; ``> 0`` iff ``det J > 0`` on every point).
        nonpos: points with ``det J <= 0``; npoints: collocation points.
        Sigma_max, sigma_min, det_min, D_max: measured extremes on the points (``D_max = inf``
            when ``det J <= 0`` somewhere).
        omega_h_paper: eq. (9) at ``h`` (``nan`` without a paper modulus).
        k_max, k_max_paper: proven distortion bounds (method used / paper), ``None`` if not proven.
        sigma_lower, Sigma_upper: proven bounds of ``sigma`` / ``Sigma`` on the block.
        omega_h: the modulus value used; reason: why ``k_max`` is ``None``.
        locally: ``det J > 0`` on the points and ``sigma > 0`` proven on the block.

    >>> b = BlockBounds(1.0, 0, 4, 1.0, 0.5, 0.5, 2.0, 0.1, 2.5, 2.5, 0.4, 1.1, 0.1, None, True)
    >>> b.oriented, b.det_changes_sign
    (True, False)
    """

    s2min: float
    nonpos: int
    npoints: int
    Sigma_max: float
    sigma_min: float
    det_min: float
    D_max: float
    omega_h_paper: float
    k_max: Optional[float]
    k_max_paper: Optional[float]
    sigma_lower: float
    Sigma_upper: float
    omega_h: float
    reason: Optional[str]
    locally: bool

    @property
    def oriented(self) -> bool:
        """``det J > 0`` at every collocation point."""
        return self.s2min > 0

    @property
    def det_changes_sign(self) -> bool:
        """``det J`` takes both signs on the points (a proven fold on a connected block)."""
        return self.s2min < 0 and self.nonpos < self.npoints


def block_bounds(stats: ScanStats, b: int, grid: ScanGrid, kind: str, delta: Optional[float],
                 paper_mods: Optional[List[Modulus]], local_L: Optional[torch.Tensor]) -> BlockBounds:
    """Turn the scan statistics of map ``b`` into proven bounds (Lemma 1; see
    :func:`~torchppm.certificate.certify` for the exact quantities).

    Args:
        stats: the :class:`ScanStats` of the grid; b: map index.
        grid: the scanned grid (its fill distance ``h``); kind: ``"iso"`` or ``"conf"``.
        delta: given ``sigma`` lower bound (conf, paper method: only loosens) or ``None``.
        paper_mods: per map eq. (9) moduli, or ``None`` when the basis has none.
        local_L: ``(B,)`` largest local Lipschitz constant per map (local method) or ``None``.
    A margin of ``ROUND_MARGIN * max(1, Sigma_max)`` covers float64 rounding.

    >>> from torchppm.certificate.grid import ScanGrid
    >>> g = ScanGrid(torch.zeros(2), torch.zeros(2), 0.01, (0.01, 0.01), None, 4)
    >>> t = lambda v: torch.tensor([v], dtype=torch.float64)
    >>> st = ScanStats(t(2.4), t(1.6), t(1.6), t(3.84), torch.zeros(1, dtype=torch.int64),
    ...                t(-math.inf), t(-math.inf), t(math.inf), t(-math.inf))
    >>> r = block_bounds(st, 0, g, "iso", None, [Modulus.linear(10.0)], None)
    >>> round(r.k_max, 9), r.locally  # max(1.2 + 0.1, 1/(0.8 - 0.1))
    (1.428571429, True)
    """
    v = {k: (float(t[b]) if t.dtype.is_floating_point else int(t[b])) for k, t in vars(stats).items()}
    S_max, s_min = 0.5 * v["S2max"], 0.5 * v["s2min"]
    sigma_min = 0.5 * v["sig2min"]
    det_min = 0.25 * v["det4min"]
    oriented = s_min > 0  # det J > 0 at every collocation point
    if kind == "iso":
        D_max = max(S_max, 1.0 / s_min) if oriented else math.inf
    else:
        D_max = v["confmax"] if oriented else math.inf
    margin = ROUND_MARGIN * max(1.0, S_max)
    h = grid.h
    w_paper = paper_mods[b](h) if paper_mods is not None else math.nan

    def paper_k(w: float) -> Optional[float]:
        if not oriented or not math.isfinite(w):
            return None
        if kind == "iso":
            return iso_bound(S_max, s_min, w + margin)
        d = s_min if delta is None else min(s_min, delta)
        return conf_bound(max(1.0, D_max), d, w + margin)

    k_paper = paper_k(w_paper) if paper_mods is not None else None
    if local_L is not None:
        w = h * float(local_L[b])
        Sigma_upper = 0.5 * v["up2max"] + margin
        sigma_lower = 0.5 * v["lo2min"] - margin
        if oriented and sigma_lower > 0:
            if kind == "iso":
                k = local_iso_bound(v["up2max"], v["lo2min"], margin)
            else:
                # max_z (S + w + m)/(s - w - m) <= r (1 + m/lo)/(1 - m/lo), lo = min_z (s - w) <= S + w
                lo = 0.5 * v["lo2min"]
                k = v["confloc"] * (1.0 + margin / lo) / (1.0 - margin / lo)
        else:
            k = None
    else:
        w = w_paper
        Sigma_upper = S_max + w + margin if math.isfinite(w) else math.inf
        sigma_lower = sigma_min - w - margin if math.isfinite(w) else -math.inf
        k = k_paper
    reason = None
    if paper_mods is None and local_L is None:
        reason = "no gradient modulus is known for this basis"
        k = None
    elif not oriented:
        reason = (f"det J <= 0 at {v['nonpos']} of {grid.npoints} collocation points "
                  "(fold or orientation reversal)")
        k = None
    elif not math.isfinite(w):
        reason = f"h = {h:.4g} exceeds the modulus' validity range"
        k = None
    elif k is None:
        if local_L is not None:
            reason = (f"min over the points of sigma_z - L_z h is {sigma_lower:.4g} <= 0: sigma > 0 is not "
                      "proven (local bound); use a finer grid (smaller h)")
        elif kind == "iso" or sigma_lower <= 0:
            reason = (f"sigma_min on the points ({sigma_min:.4g}) <= omega(h) ({w + margin:.4g}): "
                      "cannot bound (eq. 11, 1/K <= omega(h)); use a finer grid (smaller h)")
        else:
            d = s_min if delta is None else min(s_min, delta)
            reason = f"delta ({d:.4g}) <= omega(h) ({w + margin:.4g}): cannot bound (eq. 13)"
    return BlockBounds(s2min=v["s2min"], nonpos=v["nonpos"], npoints=grid.npoints, Sigma_max=S_max,
                       sigma_min=sigma_min, det_min=det_min, D_max=D_max, omega_h_paper=w_paper,
                       k_max=k, k_max_paper=k_paper, sigma_lower=sigma_lower, Sigma_upper=Sigma_upper,
                       omega_h=w, reason=reason, locally=bool(oriented and sigma_lower > 0))
