"""Smooth bases behind one protocol (:class:`~torchppm.bases.base.Basis`)."""
from __future__ import annotations

from typing import Any, Dict, Optional

from ..domain import Domain
from .base import Basis
from .bspline import BSplineBasis
from .gaussian import GaussianBasis
from .shape_aware import ShapeAwareGaussianBasis
from .tps import TPSBasis

__all__ = ["Basis", "BSplineBasis", "from_description", "REGISTRY"]
__all__ += ["GaussianBasis", "ShapeAwareGaussianBasis", "TPSBasis"]

#: basis ``name`` -> class; each class rebuilds itself with ``_from_description``.
REGISTRY: Dict[str, type] = {BSplineBasis.name: BSplineBasis}
REGISTRY[GaussianBasis.name] = GaussianBasis
REGISTRY[TPSBasis.name] = TPSBasis
REGISTRY[ShapeAwareGaussianBasis.name] = ShapeAwareGaussianBasis


def from_description(desc: Dict[str, Any], domain: Domain, state: Optional[Any] = None) -> Basis:
    """Rebuild a basis from :meth:`Basis.describe` (plus the optional tensor ``state``)."""
    if not isinstance(desc, dict) or desc.get("type") not in REGISTRY:
        raise ValueError(f"desc: unknown basis description {desc!r}; known: {sorted(REGISTRY)}")
    cls = REGISTRY[desc["type"]]
    return cls._from_description(desc, domain, state)
