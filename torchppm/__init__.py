"""torchppm: provably good planar maps in PyTorch.

Smooth image warps certified injective with bounded distortion
(Poranne & Lipman, "Provably Good Planar Mappings", SIGGRAPH 2014).
"""
from __future__ import annotations

from . import distortion, metrics, qc
from .bases import Basis, BSplineBasis, GaussianBasis, ShapeAwareGaussianBasis, TPSBasis
from .certificate import Certificate, certify, certify_batch
from .collocation import ActiveSet, Collocation
from .deform import Deformer, StepReport
from .domain import CollocationGrid, Domain
from .mapping import PlanarMap
from .projection import Projector, project_
from .register import Registration, RegistrationResult, register
from .socp import DistortionSOCP, InfeasibleError
from .warp import WarpLayer, deform_image, remap_fields, warp_image, warp_with_coeffs
from .augment import RandomCertifiedWarp
from .projection_layer import CertifiedProjection

__version__ = "0.1.0"

__all__ = [
    "ActiveSet",
    "Basis",
    "BSplineBasis",
    "Certificate",
    "CertifiedProjection",
    "Collocation",
    "CollocationGrid",
    "Deformer",
    "DistortionSOCP",
    "Domain",
    "GaussianBasis",
    "InfeasibleError",
    "PlanarMap",
    "Projector",
    "RandomCertifiedWarp",
    "Registration",
    "RegistrationResult",
    "ShapeAwareGaussianBasis",
    "StepReport",
    "TPSBasis",
    "WarpLayer",
    "certify",
    "certify_batch",
    "deform_image",
    "distortion",
    "metrics",
    "project_",
    "qc",
    "register",
    "remap_fields",
    "warp_image",
    "warp_with_coeffs",
    "__version__",
]
