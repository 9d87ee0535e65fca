"""torchppm: provably good planar maps in PyTorch.

Smooth image warps certified injective with bounded distortion
(Poranne & Lipman, "Provably Good Planar Mappings", SIGGRAPH 2014).
"""
from __future__ import annotations

from . import distortion
from .bases import Basis, BSplineBasis
from .domain import CollocationGrid, Domain
from .mapping import PlanarMap
from .warp import remap_fields, warp_image

__version__ = "0.1.0"

__all__ = [
    "Basis",
    "BSplineBasis",
    "CollocationGrid",
    "Domain",
    "PlanarMap",
    "distortion",
    "remap_fields",
    "warp_image",
    "__version__",
]
