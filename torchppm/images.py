"""Image tensors at the public edge: promotion to ``(B, C, H, W)``, reading and writing files.

Formats read by :func:`read_image`: PNG, JPEG, BMP ... (scikit-image), TIFF (tifffile; one page
of a multi-page file by ``slice_index``) and, through SimpleITK (the extra ``torchppm[itk]``),
NIfTI (``.nii``, ``.nii.gz``), MetaImage (``.mha``, ``.mhd``) and NRRD (``.nrrd``, ``.nhdr``);
one slice of a 3-D volume by ``slice_index``.

Intensities (``ImageMeta.intensity_scale`` keeps the divisor, ``raw = value * scale``):

- 8-bit images are divided by 255 (``[0, 1]``), booleans become 0/1;
- wider integer images (16-bit PNG/TIFF, ``int16`` CT, 12-bit data stored in 16 bits ...) are
  divided by their largest absolute value, so they span ``[0, 1]`` (``[-1, 1]`` when signed)
  whatever the bit depth the data actually uses -- a 12-bit image is not squeezed into
  ``[0, 0.0625]``. The metrics of :mod:`torchppm.metrics` compare images up to such a scale;
- floating-point images keep their values.

Geometry: ``ImageMeta.spacing`` ``(sx, sy)`` (physical units per pixel along x = columns and
y = rows), ``origin`` (the physical position of the centre of pixel ``(0, 0)``) and
``direction`` (the 2x2 direction-cosine matrix, row-major), as ITK defines them; files without
geometry (PNG, TIFF) get unit spacing, zero origin and the identity.
"""
from __future__ import annotations

import dataclasses
import logging
import os
from typing import Any, Optional, Tuple, Union

import numpy as np
import torch

__all__ = ["ImageMeta", "ITK_EXTENSIONS", "WRITE_EXTENSIONS", "as_image_batch", "read_image", "write_image",
           "image_suffix"]

log = logging.getLogger(__name__)

#: file suffixes read through SimpleITK (``torchppm[itk]``)
ITK_EXTENSIONS = (".nii", ".nii.gz", ".mha", ".mhd", ".nrrd", ".nhdr")
#: file suffixes :func:`write_image` writes
WRITE_EXTENSIONS = (".png",)
_TIFF_EXTENSIONS = (".tif", ".tiff")


@dataclasses.dataclass(frozen=True)
class ImageMeta:
    """Geometry and intensity scale of an image read by :func:`read_image`.

    Attributes:
        spacing: ``(sx, sy)`` physical size of a pixel along x (columns) and y (rows), ``> 0``.
        origin: ``(ox, oy)`` physical position of the centre of pixel ``(0, 0)``.
        direction: row-major 2x2 direction cosines ``(d00, d01, d10, d11)``.
        intensity_scale: the divisor applied to the stored values (``raw = value * scale``).

    The physical point of pixel ``p = (x, y)`` is ``origin + D diag(spacing) p`` (ITK).

    >>> m = ImageMeta(spacing=(0.5, 2.0), origin=(10.0, 0.0))
    >>> m.pixel_to_physical(np.array([[2.0, 1.0]])).tolist()
    [[11.0, 2.0]]
    """

    spacing: Tuple[float, float] = (1.0, 1.0)
    origin: Tuple[float, float] = (0.0, 0.0)
    direction: Tuple[float, float, float, float] = (1.0, 0.0, 0.0, 1.0)
    intensity_scale: float = 1.0

    def __post_init__(self) -> None:
        from .domain import check_spacing

        sp = check_spacing(self.spacing)
        org = _pair(self.origin, "origin")
        d = np.asarray(self.direction, dtype=np.float64).reshape(-1) if _is_seq(self.direction) else None
        if d is None or d.size != 4:
            raise TypeError(f"direction: expected 4 numbers (row-major 2x2), got {self.direction!r}")
        if not np.isfinite(d).all() or abs(np.linalg.det(d.reshape(2, 2))) < 1e-12:
            raise ValueError(f"direction: expected a finite invertible 2x2 matrix, got {self.direction!r}")
        object.__setattr__(self, "spacing", sp)
        object.__setattr__(self, "origin", org)
        object.__setattr__(self, "direction", tuple(float(v) for v in d))
        object.__setattr__(self, "intensity_scale", float(self.intensity_scale))

    @property
    def matrix(self) -> np.ndarray:
        """``D diag(spacing)``: ``(2, 2)`` float64, pixel steps to physical steps."""
        return np.asarray(self.direction, dtype=np.float64).reshape(2, 2) * np.asarray(self.spacing)

    def pixel_to_physical(self, points: Any) -> np.ndarray:
        """``points: (..., 2)`` pixel coordinates (x, y) -> physical points ``(..., 2)``."""
        p = np.asarray(points, dtype=np.float64)
        return p @ self.matrix.T + np.asarray(self.origin)

    def physical_to_pixel(self, points: Any) -> np.ndarray:
        """Inverse of :meth:`pixel_to_physical`."""
        p = np.asarray(points, dtype=np.float64) - np.asarray(self.origin)
        return p @ np.linalg.inv(self.matrix).T


def _is_seq(v: Any) -> bool:
    return isinstance(v, (tuple, list, np.ndarray, torch.Tensor))


def _pair(v: Any, name: str) -> Tuple[float, float]:
    from ._checks import check_number

    if not _is_seq(v) or len(v) != 2:
        raise TypeError(f"{name}: expected two numbers (x, y), got {v!r}")
    return (check_number(v[0], f"{name}[0]"), check_number(v[1], f"{name}[1]"))


def image_suffix(path: Union[str, "os.PathLike[str]"]) -> str:
    """The lower-case format suffix of ``path``, ``.nii.gz`` counted as one.

    >>> image_suffix("a/b.NII.gz"), image_suffix("c.png")
    ('.nii.gz', '.png')
    """
    p = os.fspath(path).lower()
    if p.endswith(".nii.gz"):
        return ".nii.gz"
    return os.path.splitext(p)[1]


def as_image_batch(image: Any, name: str = "image", dtype: torch.dtype = None) -> Tuple[torch.Tensor, int]:
    """Promote ``(H, W)``, ``(C, H, W)`` or ``(B, C, H, W)`` (tensor or array) to ``(B, C, H, W)``.

    Returns the tensor and the original number of dimensions. Rejects NaN/inf.

    >>> t, nd = as_image_batch(np.zeros((4, 5)))
    >>> tuple(t.shape), nd, t.dtype
    ((1, 1, 4, 5), 2, torch.float64)
    """
    t = image if isinstance(image, torch.Tensor) else torch.as_tensor(np.asarray(image))
    if t.dtype == torch.bool:
        t = t.to(torch.float32)
    if not t.is_floating_point():
        t = t.to(torch.float32)
    if dtype is not None:
        t = t.to(dtype)
    nd = t.ndim
    if nd == 2:
        t = t[None, None]
    elif nd == 3:
        t = t[None]
    elif nd != 4:
        raise ValueError(f"{name}: expected (H, W), (C, H, W) or (B, C, H, W), got shape {tuple(t.shape)}")
    if min(t.shape[-2:]) < 2:
        raise ValueError(f"{name}: image must be at least 2x2 pixels, got {tuple(t.shape[-2:])}")
    if not bool(torch.isfinite(t).all()):
        raise ValueError(f"{name}: contains NaN or inf pixels")
    return t, nd


# --------------------------------------------------------------------------- reading
def _intensities(arr: np.ndarray) -> Tuple[np.ndarray, float]:
    """Stored values -> float32 and the divisor (see the module: 8-bit /255, wider integers by
    their largest absolute value, floats unchanged)."""
    from skimage import util

    if arr.dtype == np.bool_ or arr.dtype == np.uint8 or np.issubdtype(arr.dtype, np.floating):
        scale = 255.0 if arr.dtype == np.uint8 else 1.0
        return util.img_as_float32(arr), scale
    if not np.issubdtype(arr.dtype, np.integer):
        raise ValueError(f"image: unsupported pixel type {arr.dtype}")
    peak = float(np.abs(arr.astype(np.float64)).max()) if arr.size else 0.0
    scale = peak if peak > 0 else 1.0
    return (arr.astype(np.float64) / scale).astype(np.float32), scale


def _pick(n: int, slice_index: Optional[int], what: str, path: str) -> int:
    """The checked index of one of ``n`` pages / slices (``n > 1`` needs ``slice_index``)."""
    from ._checks import check_int

    if slice_index is None:
        if n > 1:
            raise ValueError(f"image: {path!r} holds {n} {what}s (a stack or volume, not one 2-D image); "
                             f"pick one with read_image(path, slice_index=k), 0 <= k < {n}, or save "
                             f"a single 2-D {what} first")
        return 0
    k = check_int(slice_index, "slice_index")
    if not 0 <= k < n:
        raise ValueError(f"slice_index: expected 0 <= slice_index < {n} ({what}s in {path!r}), got {k}")
    return k


def _read_tiff(path: str, slice_index: Optional[int]) -> np.ndarray:
    import tifffile

    with tifffile.TiffFile(path) as tf:
        page = tf.pages[_pick(len(tf.pages), slice_index, "page", path)]
        arr, axes = page.asarray(), page.axes
    if "S" in axes and axes.index("S") == 0 and arr.ndim == 3:  # planar colour: samples first
        arr = np.moveaxis(arr, 0, -1)
    elif arr.ndim == 3 and not axes.endswith("S"):
        raise ValueError(f"image: the TIFF page of {path!r} holds a {axes} volume {arr.shape}; "
                         f"save one 2-D slice of it first")
    return arr


def _read_common(path: str, slice_index: Optional[int]) -> np.ndarray:
    from skimage import io

    if slice_index not in (None, 0):
        _pick(1, slice_index, "page", path)
    return io.imread(path)


def read_image(path: Union[str, "os.PathLike[str]"], with_meta: bool = False,
               slice_index: Optional[int] = None) -> Union[torch.Tensor, Tuple[torch.Tensor, ImageMeta]]:
    """Read an image file as ``(C, H, W)`` float32 (grey images get ``C = 1``).

    Args:
        path: a PNG/JPEG/TIFF/... file, or NIfTI / MHA / MHD / NRRD (SimpleITK, ``torchppm[itk]``).
        with_meta: also return the :class:`ImageMeta` (spacing, origin, direction, intensity scale).
        slice_index: the page of a multi-page TIFF, or the slice along z of a 3-D volume
            (required when the file holds more than one).

    Intensities follow the module's rule (8-bit / 255, wider integers / their max, floats as is).

    Raises:
        ValueError: missing or unreadable file, a stack or volume without ``slice_index``.
        ImportError: a medical format without SimpleITK (names the extra ``torchppm[itk]``).

    >>> import tempfile
    >>> p = os.path.join(tempfile.mkdtemp(), "a.png"); write_image(p, torch.full((1, 4, 6), 0.5))
    >>> img, meta = read_image(p, with_meta=True)
    >>> tuple(img.shape), round(float(img.max()), 3), meta.spacing, meta.intensity_scale
    ((1, 4, 6), 0.502, (1.0, 1.0), 255.0)
    """
    from ._checks import check_int

    path = os.fspath(path)
    if slice_index is not None:
        check_int(slice_index, "slice_index", lo=0)
    if not os.path.isfile(path):
        raise ValueError(f"image: no such file {path!r}")
    suffix = image_suffix(path)
    geometry: dict = {}
    try:
        if suffix in ITK_EXTENSIONS:
            from .itk_io import read_itk_image

            arr, geometry = read_itk_image(path, slice_index=slice_index)
        elif suffix in _TIFF_EXTENSIONS:
            arr = _read_tiff(path, slice_index)
        else:
            arr = _read_common(path, slice_index)
    except (ValueError, ImportError):
        raise
    except Exception as exc:
        raise ValueError(f"image: cannot read {path!r}: {exc}") from exc
    arr, scale = _intensities(np.asarray(arr))
    if arr.ndim == 2:
        arr = arr[None]
    elif arr.ndim == 3:
        arr = np.moveaxis(arr, -1, 0)
    else:
        raise ValueError(f"image: unsupported array shape {arr.shape} in {path!r}")
    img = torch.from_numpy(np.ascontiguousarray(arr))
    if not with_meta:
        return img
    return img, ImageMeta(intensity_scale=scale, **geometry)


def write_image(path: str, image: torch.Tensor) -> None:
    """Write ``(C, H, W)`` / ``(H, W)`` float in ``[0, 1]`` as an 8-bit image (PNG by extension).

    >>> import tempfile
    >>> p = os.path.join(tempfile.mkdtemp(), "sub", "b.png")  # folders are created
    >>> write_image(p, torch.rand(3, 4, 4, generator=torch.Generator().manual_seed(0))); os.path.isfile(p)
    True
    """
    from skimage import io

    t = image.detach().cpu().float()
    if t.ndim == 4:
        t = t[0]
    if t.ndim == 3:
        t = t[0] if t.shape[0] == 1 else t.permute(1, 2, 0)
    arr = (t.clamp(0, 1).numpy() * 255.0 + 0.5).astype(np.uint8)
    d = os.path.dirname(os.path.abspath(path))
    os.makedirs(d, exist_ok=True)
    tmp = path + ".tmp" + os.path.splitext(path)[1]
    io.imsave(tmp, arr, check_contrast=False)
    os.replace(tmp, path)
