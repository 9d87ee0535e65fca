"""ITK files through SimpleITK (the extra ``torchppm[itk]``): medical images and displacement fields.

ITK's displacement-field transform maps a point ``x`` of the fixed (output) image's physical
space to the moving (input) image's point ``x + v(x)``; ``v`` is stored on the fixed image's
pixel grid (its spacing, origin and direction) with components in physical (x, y) order. The
torchppm displacement ``d`` is in pixels: ``f(p) = p + d(p)`` maps a fixed pixel ``p = (x, y)``
(x = column) to a moving pixel. With the physical point of pixel ``p`` being
``o + D diag(s) p`` (:class:`~torchppm.images.ImageMeta`),

    ``v(p) = o_m + M_m (p + d(p)) - o_f - M_f p``,   ``M = D diag(s)``,

which is ``M d(p)`` when both images share one geometry. ``sitk.Resample(moving, fixed,
sitk.DisplacementFieldTransform(field))`` then equals torchppm's ``moving(f(p))``; ANTs
(``ants.apply_transforms``) reads the same files.
"""
from __future__ import annotations

import logging
import os
from typing import Any, Dict, Optional, Sequence, Tuple, Union

import numpy as np
import torch

from ._checks import as_tensor, check_finite
from .images import ITK_EXTENSIONS, ImageMeta, _pick, _pixel_grid, image_suffix

__all__ = ["import_sitk", "read_itk_image", "displacement_to_physical", "physical_to_displacement",
           "write_itk_displacement", "read_itk_displacement", "ITK_FIELD_EXTENSIONS"]

log = logging.getLogger(__name__)

PathLike = Union[str, "os.PathLike[str]"]

#: suffixes of single-file ITK formats a displacement field is written to
ITK_FIELD_EXTENSIONS = (".nii.gz", ".nii", ".mha", ".nrrd")


def import_sitk():
    """The ``SimpleITK`` module, or an ``ImportError`` naming the extra that installs it.

    >>> import_sitk().__name__
    'SimpleITK'
    """
    try:
        import SimpleITK
    except ImportError as exc:
        raise ImportError("SimpleITK is needed for NIfTI / MHA / MHD / NRRD files: "
                          "pip install 'torchppm[itk]' (or pip install SimpleITK)") from exc
    return SimpleITK


def _geometry(img: Any) -> Dict[str, Any]:
    return {"spacing": tuple(img.GetSpacing()), "origin": tuple(img.GetOrigin()),
            "direction": tuple(img.GetDirection())}


def read_itk_image(path: PathLike, slice_index: Optional[int] = None) -> Tuple[np.ndarray, Dict[str, Any]]:
    """The pixels and 2-D geometry of an ITK image file.

    Args:
        path: ``.nii``, ``.nii.gz``, ``.mha``, ``.mhd``, ``.nrrd`` or ``.nhdr``.
        slice_index: the slice along z of a 3-D volume (required unless it has one slice);
            its in-plane geometry is the x, y block of the volume's.

    Returns:
        the stored values ``(H, W)`` or ``(H, W, C)`` (C components per pixel) and a dict of
        ``spacing``, ``origin``, ``direction`` for :class:`~torchppm.images.ImageMeta`.

    >>> import tempfile; sitk = import_sitk()
    >>> img = sitk.GetImageFromArray(np.zeros((3, 4, 5), np.int16)); img.SetSpacing((0.5, 0.5, 2.0))
    >>> p = os.path.join(tempfile.mkdtemp(), "v.nii.gz"); sitk.WriteImage(img, p)
    >>> arr, g = read_itk_image(p, slice_index=2)
    >>> arr.shape, g["spacing"], g["origin"]
    ((4, 5), (0.5, 0.5), (0.0, 0.0))
    """
    sitk = import_sitk()
    path = os.fspath(path)
    img = _read(sitk, path, "image")
    dim = img.GetDimension()
    if dim == 2:
        _pick(1, slice_index, "slice", path)
        return sitk.GetArrayFromImage(img), _geometry(img)
    if dim != 3:
        raise ValueError(f"image: {path!r} is a {dim}-D image; torchppm reads 2-D images and single "
                         f"slices of 3-D volumes")
    nz = img.GetSize()[2]
    k = _pick(nz, slice_index, "slice", path) if nz > 1 or slice_index is not None else 0
    D = np.asarray(img.GetDirection(), dtype=np.float64).reshape(3, 3)
    o = np.asarray(img.GetOrigin()) + D @ np.array([0.0, 0.0, k * img.GetSpacing()[2]])
    if max(np.abs(D[:2, 2]).max(), np.abs(D[2, :2]).max()) > 1e-6:
        log.warning("image: %r is an oblique volume; the slice's in-plane geometry keeps the x, y "
                    "block of its direction", path)
    arr = sitk.GetArrayFromImage(img)[k]  # (z, y, x[, C]) -> (y, x[, C])
    return arr, {"spacing": tuple(img.GetSpacing()[:2]), "origin": (float(o[0]), float(o[1])),
                 "direction": tuple(D[:2, :2].reshape(-1))}


# --------------------------------------------------------------------------- conversions
def _field(displacement: Any, name: str = "displacement") -> torch.Tensor:
    d = check_finite(as_tensor(displacement, name, dtype=torch.float64), name)
    if d.ndim == 4 and d.shape[0] == 1:
        d = d[0]
    if d.ndim != 3 or d.shape[-1] != 2 or min(d.shape[:2]) < 2:
        raise ValueError(f"{name}: expected shape (H, W, 2) in pixels, (x, y) order, got {tuple(d.shape)}")
    return d


def displacement_to_physical(displacement: Any, fixed: Optional[ImageMeta] = None,
                             moving: Optional[ImageMeta] = None) -> np.ndarray:
    """The ITK displacement ``v`` ``(H, W, 2)`` (physical units, (x, y)) of a torchppm
    displacement ``d`` ``(H, W, 2)`` (pixels): ``v = o_m + M_m (p + d) - o_f - M_f p``.

    Args:
        fixed, moving: the images' geometry (default: unit spacing; ``moving`` defaults to
            ``fixed``, when ``v = M d``).

    >>> d = np.zeros((2, 3, 2)); d[..., 0] = 1.0  # one pixel to the right
    >>> displacement_to_physical(d, ImageMeta(spacing=(0.5, 2.0)))[0, 0].tolist()
    [0.5, 0.0]
    """
    d = _field(displacement).detach().cpu().numpy()
    fixed = fixed or ImageMeta()
    if moving is None or (moving.spacing, moving.origin, moving.direction) == (
            fixed.spacing, fixed.origin, fixed.direction):
        return d @ fixed.matrix.T
    p = _pixel_grid(*d.shape[:2])
    return moving.pixel_to_physical(p + d) - fixed.pixel_to_physical(p)


def physical_to_displacement(field: Any, fixed: Optional[ImageMeta] = None,
                             moving: Optional[ImageMeta] = None) -> np.ndarray:
    """Inverse of :func:`displacement_to_physical`: ITK ``v`` -> torchppm ``d`` (pixels).

    >>> v = np.zeros((2, 3, 2)); v[..., 1] = 4.0
    >>> physical_to_displacement(v, ImageMeta(spacing=(0.5, 2.0)))[0, 0].tolist()
    [0.0, 2.0]
    """
    v = _field(field, "field").detach().cpu().numpy()
    fixed = fixed or ImageMeta()
    if moving is None or (moving.spacing, moving.origin, moving.direction) == (
            fixed.spacing, fixed.origin, fixed.direction):
        return v @ np.linalg.inv(fixed.matrix).T
    p = _pixel_grid(*v.shape[:2])
    return moving.physical_to_pixel(fixed.pixel_to_physical(p) + v) - p


# --------------------------------------------------------------------------- files
def _meta(spacing: Sequence[float], origin: Sequence[float], direction: Optional[Sequence[float]]) -> ImageMeta:
    return ImageMeta(spacing=tuple(spacing), origin=tuple(origin),
                     direction=(1.0, 0.0, 0.0, 1.0) if direction is None else tuple(np.ravel(direction)))


def write_itk_displacement(path: PathLike, displacement_px: Any, spacing: Sequence[float] = (1.0, 1.0),
                           origin: Sequence[float] = (0.0, 0.0), direction: Optional[Sequence[float]] = None,
                           moving: Optional[ImageMeta] = None) -> None:
    """Write a torchppm displacement as an ITK displacement-field transform file.

    Args:
        path: ``.nii.gz``, ``.nii``, ``.mha`` or ``.nrrd`` (also ``.mhd`` / ``.nhdr`` with their
            data files).
        displacement_px: ``(H, W, 2)`` (or ``(1, H, W, 2)``) pixels, (x, y) order, ``f(p) - p``
            from fixed to moving pixels (``RegistrationResult.displacement``).
        spacing, origin, direction: the fixed image's geometry ``(sx, sy)``, ``(ox, oy)``,
            row-major 2x2 (default: the identity); the field is stored on its grid.
        moving: the moving image's :class:`~torchppm.images.ImageMeta` when it differs.

    The file holds float64 vectors; ``sitk.DisplacementFieldTransform(sitk.ReadImage(path,
    sitk.sitkVectorFloat64))`` and ``ants.apply_transforms(..., transformlist=[path])`` apply it.

    >>> import tempfile; sitk = import_sitk()
    >>> p = os.path.join(tempfile.mkdtemp(), "t.nii.gz")
    >>> write_itk_displacement(p, np.ones((4, 5, 2)), spacing=(2.0, 0.5))
    >>> t = sitk.DisplacementFieldTransform(sitk.ReadImage(p, sitk.sitkVectorFloat64))
    >>> t.TransformPoint((2.0, 1.0))
    (4.0, 1.5)
    """
    sitk = import_sitk()
    path = os.fspath(path)
    if image_suffix(path) not in ITK_EXTENSIONS:
        raise ValueError(f"path: expected one of {', '.join(ITK_EXTENSIONS)}, got {path!r}")
    fixed = _meta(spacing, origin, direction)
    if moving is not None and not isinstance(moving, ImageMeta):
        raise TypeError(f"moving: expected an ImageMeta, got {type(moving).__name__}")
    v = displacement_to_physical(displacement_px, fixed, moving)
    img = sitk.GetImageFromArray(np.ascontiguousarray(v, dtype=np.float64), isVector=True)
    img.SetSpacing(fixed.spacing)
    img.SetOrigin(fixed.origin)
    img.SetDirection(fixed.direction)
    try:
        sitk.WriteImage(img, path)
    except RuntimeError as exc:
        raise OSError(f"path: cannot write {path!r}: {' '.join(str(exc).split())[-300:]}") from exc


def read_itk_displacement(path: PathLike, moving: Optional[ImageMeta] = None) -> Tuple[torch.Tensor, ImageMeta]:
    """Read an ITK displacement field as a torchppm displacement.

    Args:
        path: a 2-D image of 2-component vectors (physical units, ITK convention).
        moving: the moving image's geometry when it differs from the field's.

    Returns:
        float64 ``(H, W, 2)`` pixels, (x, y) order (:func:`physical_to_displacement`), and the
        field's :class:`~torchppm.images.ImageMeta`.

    >>> import tempfile
    >>> p = os.path.join(tempfile.mkdtemp(), "t.mha")
    >>> write_itk_displacement(p, np.full((4, 5, 2), 0.25), spacing=(2.0, 0.5))
    >>> d, meta = read_itk_displacement(p)
    >>> tuple(d.shape), float(d[1, 1, 1]), meta.spacing
    ((4, 5, 2), 0.25, (2.0, 0.5))
    """
    sitk = import_sitk()
    path = os.fspath(path)
    img = _read(sitk, path, "path")
    dim, comps = img.GetDimension(), img.GetNumberOfComponentsPerPixel()
    if dim != 2 or comps != 2:
        size = " x ".join(str(s) for s in img.GetSize())
        raise ValueError(f"path: expected a 2-D field of 2-vectors, got a {dim}-D image ({size}) with "
                         f"{comps} component(s) per pixel in {path!r}")
    v = sitk.GetArrayFromImage(img).astype(np.float64)
    if not np.isfinite(v).all():
        raise ValueError(f"path: field in {path!r} contains NaN or inf values")
    meta = ImageMeta(**_geometry(img))
    return torch.from_numpy(np.ascontiguousarray(physical_to_displacement(v, meta, moving))), meta


def _read(sitk: Any, path: str, name: str) -> Any:
    """``sitk.ReadImage(path)``; ITK's error becomes a ``ValueError`` naming the argument ``name``."""
    try:
        return sitk.ReadImage(path)
    except RuntimeError as exc:
        raise ValueError(f"{name}: cannot read {path!r}: {' '.join(str(exc).split())[-300:]}") from exc
