"""Smooth bases behind one protocol (:class:`~torchppm.bases.base.Basis`)."""
from __future__ import annotations

from typing import Any, Dict, Optional

from ..domain import Domain
from .base import Basis
from .bspline import BSplineBasis
from .gaussian import GaussianBasis
from .shape_aware import ShapeAwareGaussianBasis
from .tps import TPSBasis

__all__ = ["Basis", "BSplineBasis", "from_description", "make_basis", "on_lattice", "BASIS_NAMES", "REGISTRY"]
__all__ += ["GaussianBasis", "ShapeAwareGaussianBasis", "TPSBasis"]

#: names accepted by :func:`make_basis` (``"shape-aware"`` needs a masked domain)
BASIS_NAMES = ("bspline", "gaussian", "tps", "shape-aware")

#: basis ``name`` -> class; each class rebuilds itself with ``_from_description``.
REGISTRY: Dict[str, type] = {BSplineBasis.name: BSplineBasis}
REGISTRY[GaussianBasis.name] = GaussianBasis
REGISTRY[TPSBasis.name] = TPSBasis
REGISTRY[ShapeAwareGaussianBasis.name] = ShapeAwareGaussianBasis


def from_description(desc: Dict[str, Any], domain: Domain, state: Optional[Any] = None) -> Basis:
    """Rebuild a basis from :meth:`Basis.describe` (plus the optional tensor ``state``).

    >>> from torchppm.domain import Domain
    >>> d = Domain.from_shape(16, 16)
    >>> from_description(make_basis("tps", d, grid=3).describe(), d).n
    9
    """
    if not isinstance(desc, dict) or desc.get("type") not in REGISTRY:
        raise ValueError(f"desc: unknown basis description {desc!r}; known: {sorted(REGISTRY)}")
    cls = REGISTRY[desc["type"]]
    return cls._from_description(desc, domain, state)



def on_lattice(basis: Any) -> bool:
    """Whether ``basis`` is a tensor product of 1D factors on a lattice (B-splines, Gaussians
    with ``grid``): its fields are separable products on pixel lattices
    (:func:`torchppm.warp.field_tables`) and it has per-cell bounds
    (:func:`torchppm.certificate.local_bound.cell_lipschitz`); ``basis.spacing`` is the lattice's.

    >>> dom = Domain.from_shape(8, 8)
    >>> on_lattice(GaussianBasis(dom, grid=3)), on_lattice(GaussianBasis(dom, centers=[[0.5, 0.5]]))
    (True, False)
    """
    return isinstance(basis, BSplineBasis) or (isinstance(basis, GaussianBasis) and basis.grid is not None)


def make_basis(name: str, domain: Domain, grid: Any = 16, **kwargs: Any) -> Basis:
    """The one factory of bases by name, used by registration, deformation and the CLI.

    Args:
        name: ``"bspline"``, ``"gaussian"``, ``"tps"`` or ``"shape-aware"``.
        domain: the :class:`~torchppm.domain.Domain` (a mask is needed for ``"shape-aware"``).
        grid: control grid ``g`` or ``(gx, gy)``; for ``"shape-aware"`` the number of centres
            is ``gx * gy``.
        **kwargs: passed to the basis class.

    >>> from torchppm.domain import Domain
    >>> make_basis("bspline", Domain.from_shape(64, 64), grid=8).n
    64
    """
    from .._checks import check_choice, check_int_pair

    check_choice(name, "basis", BASIS_NAMES)
    g = check_int_pair(grid, "grid", lo=2)
    if name == "bspline":
        return BSplineBasis(domain, g, **kwargs)
    if name == "gaussian":
        return GaussianBasis(domain, grid=g, **kwargs)
    if name == "tps":
        return TPSBasis(domain, grid=g, **kwargs)
    if domain.mask is None:
        raise ValueError("basis: 'shape-aware' needs a masked domain (Domain.from_mask of a shape that is "
                         "not the whole image; for an image file, an alpha channel transparent outside the shape)")
    return ShapeAwareGaussianBasis.from_mask(domain, n_centers=g[0] * g[1], **kwargs)
