"""Settings of the cone program of paper eq. (18), as one frozen, validated value.

Everything that fixes *which* problem is solved lives here (distortion kind and bound,
regulariser, positional terms, affine freedom, acceptance of reduced accuracy); the numbers
of one step (points, frames, handles, proximity target) are passed to each solve, and the
solver's own options (Clarabel settings) belong to the backend.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

from .._checks import check_bool, check_choice, check_K, check_kind, check_nonneg, check_positive

__all__ = ["SOCPSettings", "ENERGIES", "POSITIONAL", "POSITIONAL_ENERGIES"]

#: regularisers: none, ARAP with frames (eq. 33), biharmonic (eq. 31), or both
ENERGIES = (None, "arap", "biharmonic", "arap+biharmonic")
#: positional constraints: an energy (eq. 29 / quadratic) or equalities ``f(p_l) = q_l``
POSITIONAL = ("soft", "hard")
#: soft positional energies: ``sum w_l |f(p_l) - q_l|`` (eq. 29 via the cones of eq. 30) or squared
POSITIONAL_ENERGIES = ("norm", "quadratic")


@dataclass(frozen=True)
class SOCPSettings:
    """What the cone program of eq. (18) minimises and constrains.

    Attributes:
        kind: ``"iso"`` (isometric, eqs. 23 and 26) or ``"conf"`` (conformal, eq. 28).
        K: distortion bound at the points, ``>= 1``.
        delta: conformal lower bound on the smallest singular value (28b), ``> 0``; ``None``
            gives 0.1 (unused for ``kind="iso"``, where (26) bounds ``sigma >= 1/K``).
        energy: regulariser, one of :data:`ENERGIES`.
        lam: regulariser weight ``>= 0``; lam_bh: biharmonic weight in
            ``"arap+biharmonic"`` (``None``: ``lam``).
        positional: ``"soft"`` or ``"hard"``; positional_energy: ``"norm"`` or ``"quadratic"``.
        optimise_affine: let the affine rows of ``theta`` vary (fixed at the identity
            otherwise, and always for a basis that reproduces affine maps).
        accept_almost: report a reduced-accuracy solve (``almost_solved``) as ``ok``.

    >>> s = SOCPSettings(kind="conf", K=2)
    >>> s.K, s.delta, s.lam_bh == s.lam
    (2.0, 0.1, True)
    >>> SOCPSettings(energy="elastic")
    Traceback (most recent call last):
    ...
    ValueError: energy: expected one of [None, 'arap', 'biharmonic', 'arap+biharmonic'], got 'elastic'
    """

    kind: str = "iso"
    K: float = 3.0
    delta: Optional[float] = None
    energy: Optional[str] = "arap"
    lam: float = 1e-2
    lam_bh: Optional[float] = None
    positional: str = "soft"
    positional_energy: str = "norm"
    optimise_affine: bool = True
    accept_almost: bool = False

    def __post_init__(self) -> None:
        put = object.__setattr__  # frozen: normalise the validated values once, here
        put(self, "kind", check_kind(self.kind))
        put(self, "K", check_K(self.K, "K"))
        put(self, "delta", 0.1 if self.delta is None else check_positive(self.delta, "delta"))
        if self.energy is not None:
            if not isinstance(self.energy, str):
                raise TypeError(f"energy: expected one of {list(ENERGIES)}, got {type(self.energy).__name__}")
            if self.energy not in ENERGIES:
                raise ValueError(f"energy: expected one of {list(ENERGIES)}, got {self.energy!r}")
        put(self, "lam", check_nonneg(self.lam, "lam"))
        put(self, "lam_bh", self.lam if self.lam_bh is None else check_nonneg(self.lam_bh, "lam_bh"))
        put(self, "positional", check_choice(self.positional, "positional", POSITIONAL))
        put(self, "positional_energy", check_choice(self.positional_energy, "positional_energy",
                                                    POSITIONAL_ENERGIES))
        put(self, "optimise_affine", check_bool(self.optimise_affine, "optimise_affine"))
        put(self, "accept_almost", check_bool(self.accept_almost, "accept_almost"))

    @property
    def iso(self) -> bool:
        """``kind == "iso"``.

        >>> SOCPSettings().iso
        True
        """
        return self.kind == "iso"

    @property
    def soft_norm(self) -> bool:
        """Soft handles with the norm energy of eq. (29), i.e. the cones of eq. (30).

        >>> SOCPSettings(positional_energy="quadratic").soft_norm
        False
        """
        return self.positional == "soft" and self.positional_energy == "norm"

    @property
    def arap(self) -> bool:
        """Whether the regulariser has an ARAP term (eq. 33).

        >>> SOCPSettings(energy="arap+biharmonic").arap
        True
        """
        return self.energy in ("arap", "arap+biharmonic")

    @property
    def biharmonic(self) -> bool:
        """Whether the regulariser has a biharmonic term (eq. 31).

        >>> SOCPSettings(energy="arap").biharmonic
        False
        """
        return self.energy in ("biharmonic", "arap+biharmonic")
