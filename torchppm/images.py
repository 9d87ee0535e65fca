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

Writing (:func:`write_image`, 8-bit PNG): values in ``[0, 1]`` are written as they are
(``value * 255``); an image with values outside ``[0, 1]`` (a float NIfTI in its own units, a
signed CT read as ``[-1, 1]``) is rescaled from its :func:`display_range` -- or the range given,
e.g. that of the input it came from -- to black..white, and a log message says so.

Geometry: ``ImageMeta.spacing`` ``(sx, sy)`` (physical units per pixel along x = columns and
y = rows), ``origin`` (the physical position of the centre of pixel ``(0, 0)``) and
``direction`` (the 2x2 direction-cosine matrix, row-major), as ITK defines them; files without
geometry (PNG, TIFF) get unit spacing, zero origin and the identity.
"""
from __future__ import annotations

import dataclasses
import logging
import os
from typing import Any, Optional, Sequence, Tuple, Union

import numpy as np
import torch

__all__ = ["ImageMeta", "ITK_EXTENSIONS", "READ_EXTENSIONS", "WRITE_EXTENSIONS", "as_image_batch", "read_image",
           "read_mask", "write_image", "display_range", "image_suffix", "pair_spacing"]

log = logging.getLogger(__name__)

#: file suffixes read through SimpleITK (``torchppm[itk]``)
ITK_EXTENSIONS = (".nii", ".nii.gz", ".mha", ".mhd", ".nrrd", ".nhdr")
#: file suffixes :func:`write_image` writes
WRITE_EXTENSIONS = (".png",)
_TIFF_EXTENSIONS = (".tif", ".tiff")
#: file suffixes of the formats :func:`read_image` reads (others that scikit-image reads are tried too)
READ_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".gif") + _TIFF_EXTENSIONS + ITK_EXTENSIONS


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

    def geometry(self) -> dict:
        """``spacing``, ``origin`` and ``direction`` as lists (``ImageMeta(**...)`` rebuilds them).

        >>> ImageMeta(origin=(1.0, 2.0)).geometry()["origin"]
        [1.0, 2.0]
        """
        return {"spacing": list(self.spacing), "origin": list(self.origin), "direction": list(self.direction)}

    def _frame(self, points: Any, inverse: bool) -> Tuple[Any, Any, Any]:
        """``(points, M or M^-1, origin)`` as tensors of ``points``' dtype and device for a
        floating-point tensor (autograd kept), else as float64 numpy arrays."""
        M = np.linalg.inv(self.matrix) if inverse else self.matrix
        if isinstance(points, torch.Tensor) and points.is_floating_point():
            return points, *(torch.as_tensor(a, dtype=points.dtype, device=points.device)
                             for a in (M, self.origin))
        return np.asarray(points, dtype=np.float64), M, np.asarray(self.origin)

    def pixel_to_physical(self, points: Any) -> Any:
        """``points: (..., 2)`` pixel coordinates (x, y) -> physical points ``(..., 2)`` (a
        floating-point tensor gives a tensor, anything else float64 numpy)."""
        p, M, o = self._frame(points, inverse=False)
        return p @ M.T + o

    def physical_to_pixel(self, points: Any) -> Any:
        """Inverse of :meth:`pixel_to_physical`."""
        p, Minv, o = self._frame(points, inverse=True)
        return (p - o) @ Minv.T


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
                             f"save the 2-D {what} to use as a file of its own (in Python: "
                             f"read_image(path, slice_index=k), 0 <= k < {n})")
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
        if suffix not in READ_EXTENSIONS:
            raise ValueError(f"image: cannot read {path!r}: {suffix or 'no extension'!r} is not an image format "
                             f"torchppm reads; supported: {', '.join(READ_EXTENSIONS)} (NIfTI, MetaImage and "
                             f"NRRD with SimpleITK, torchppm[itk])") from exc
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


def read_mask(path: Union[str, "os.PathLike[str]"], name: str = "mask",
              slice_index: Optional[int] = None) -> np.ndarray:
    """Read a mask file as ``(H, W)`` float64 weights.

    An image file (any format of :func:`read_image`) is a mask by the ITK convention: a pixel
    is inside (1) where any channel is non-zero, outside (0) elsewhere, so 0 / 1 and 0 / 255
    label images and multi-label segmentations all work; an image with alpha (grey + alpha,
    RGBA) is inside where a colour channel and its alpha are both non-zero (a black mask drawn
    opaque, or a white one on a transparent ground). A ``.npy`` array (read without pickles) is
    taken as the weights it holds (``bool`` as 0 / 1; ``(H, W)`` or ``(1, H, W)``).

    Raises:
        ValueError: naming ``name``: an unreadable file, an array that is not 2-D, or one
            without a positive weight.

    >>> import tempfile
    >>> p = os.path.join(tempfile.mkdtemp(), "m.png")
    >>> write_image(p, torch.tensor([[[0.0, 1 / 255, 1.0]]]))   # a label 1 is inside too
    >>> read_mask(p).tolist()
    [[0.0, 1.0, 1.0]]
    """
    path = os.fspath(path)
    if path.lower().endswith(".npy"):
        if not os.path.isfile(path):
            raise ValueError(f"{name}: no such file {path!r}")
        try:
            m = np.load(path, allow_pickle=False)
        except (OSError, ValueError) as exc:
            raise ValueError(f"{name}: cannot read {path!r} as a .npy array ({exc})") from exc
        m = np.asarray(m, dtype=np.float64)
    else:
        try:
            img = read_image(path, slice_index=slice_index).numpy() != 0
            m = img.any(0) if img.shape[0] not in (2, 4) else img[:-1].any(0) & img[-1]
            m = m.astype(np.float64)
        except ValueError as exc:
            msg = str(exc)
            raise ValueError(f"{name}: {msg[len('image: '):] if msg.startswith('image: ') else msg}") from exc
    if m.ndim == 3 and m.shape[0] == 1:
        m = m[0]
    if m.ndim != 2:
        raise ValueError(f"{name}: expected an (H, W) mask in {path!r}, got shape {m.shape}")
    if not np.isfinite(m).all() or not (m > 0).any():
        raise ValueError(f"{name}: {path!r} has no positive weight (or a NaN / inf): it selects no pixel")
    return m


def _pixel_grid(h: int, w: int) -> np.ndarray:
    """``(h, w, 2)`` float64 pixel coordinates ``(x, y)`` of an ``(h, w)`` grid's pixel centres
    (the points :meth:`ImageMeta.pixel_to_physical` takes)."""
    ys, xs = np.meshgrid(np.arange(h, dtype=np.float64), np.arange(w, dtype=np.float64), indexing="ij")
    return np.stack([xs, ys], -1)


def _colour(t: torch.Tensor) -> torch.Tensor:
    """The intensity channels of ``(H, W)``, ``(C, H, W)`` or ``(B, C, H, W)``: all but the last
    (alpha) of grey + alpha (``C = 2``) and RGBA (``C = 4``) images."""
    return t[..., :-1, :, :] if t.ndim >= 3 and t.shape[-3] in (2, 4) else t


def _value_range(img: Any, name: str) -> Tuple[float, float]:
    """``(min, max)`` of the intensity channels of the tensor or array ``img``."""
    if not isinstance(img, (torch.Tensor, np.ndarray)):
        raise TypeError(f"{name}: expected a tensor or array, got {type(img).__name__}")
    t = _colour(torch.as_tensor(img).detach())
    if t.numel() == 0 or t.is_complex() or not bool(torch.isfinite(t.double()).all()):
        raise ValueError(f"{name}: expected a non-empty image of finite real values")
    return float(t.min()), float(t.max())


def pair_spacing(fixed_meta: ImageMeta, moving_meta: ImageMeta) -> Optional[Tuple[float, float]]:
    """The ``spacing=`` of a registration of two images read with their geometry: the fixed
    image's pixel size ``(sx, sy)`` when it is not the unit (medical images: the model frame in
    physical units), else ``None``; a moving image of another spacing is registered on the
    fixed image's (its pixel grid is resampled as it is), with a logged warning (``torchppm
    register`` and batch runs first resample such an image onto the fixed grid in physical
    space, :mod:`torchppm.resample`).

    >>> pair_spacing(ImageMeta(spacing=(0.5, 0.5)), ImageMeta(spacing=(0.5, 0.5)))
    (0.5, 0.5)
    >>> pair_spacing(ImageMeta(), ImageMeta()) is None
    True
    """
    if fixed_meta.spacing == (1.0, 1.0):
        return None
    if moving_meta.spacing != fixed_meta.spacing:
        log.warning("moving: spacing %s differs from the fixed image's %s; the pixel grids are registered "
                    "with the fixed spacing", moving_meta.spacing, fixed_meta.spacing)
    return tuple(fixed_meta.spacing)


def display_range(*images: Any) -> Tuple[float, float]:
    """The intensities shown as black and white when ``images`` are written to 8-bit files or drawn.

    ``(0, 1)`` when every intensity of every image lies in ``[0, 1]`` (what :func:`read_image`
    gives for 8-bit and unsigned integer files), else their joint ``(min, max)``, so images given
    together share one scale. Images are ``(H, W)``, ``(C, H, W)`` or ``(B, C, H, W)``; the
    alpha channel of 2- and 4-channel images is not an intensity and is left out.

    >>> display_range(torch.rand(4, 4, generator=torch.Generator().manual_seed(0)))
    (0.0, 1.0)
    >>> display_range(torch.tensor([[-1000.0, 40.0]]), np.array([[0.0, 1040.0]]))
    (-1000.0, 1040.0)
    """
    if not images:
        raise ValueError("images: give at least one image")
    return _shown([_value_range(img, f"images[{k}]") for k, img in enumerate(images)])


def _shown(ranges: Sequence[Tuple[float, float]]) -> Tuple[float, float]:
    """The rule of :func:`display_range` for images with the value ranges ``ranges``."""
    lo, hi = min(r[0] for r in ranges), max(r[1] for r in ranges)
    return (0.0, 1.0) if lo >= 0.0 and hi <= 1.0 else (lo, hi)


def _to_unit(t: torch.Tensor, lo: float, hi: float) -> torch.Tensor:
    """``t``'s intensity channels mapped from ``[lo, hi]`` to ``[0, 1]`` (not clipped; alpha
    kept; a constant range ``lo == hi`` maps values ``>= hi`` to 1, the others to 0)."""
    c = _colour(t)
    u = (c - lo) / (hi - lo) if hi > lo else (c >= hi).to(c.dtype)
    return torch.cat([u, t[..., -1:, :, :]], dim=-3) if c.shape != t.shape else u


def write_image(path: str, image: torch.Tensor, value_range: Optional[Tuple[float, float]] = None) -> None:
    """Write ``(C, H, W)`` / ``(H, W)`` float as an 8-bit image (PNG by extension).

    Args:
        path: the file (its folders are created).
        image: values in ``[0, 1]`` are written as ``value * 255``; the last channel of a
            2- or 4-channel image is alpha, always written that way.
        value_range: ``(lo, hi)``, ``lo <= hi``, the intensities written as black and white,
            values outside clipped (default: :func:`display_range` of ``image``: ``(0, 1)``, or
            its min and max when it has values outside ``[0, 1]``). Give the range of the input
            an image came from (e.g. ``display_range(fixed, moving)`` for a warped image) so that
            images of one input share one scale. A range other than ``(0, 1)`` logs a warning
            that the intensities were rescaled; a constant range writes values ``>= hi`` white.

    >>> import tempfile
    >>> p = os.path.join(tempfile.mkdtemp(), "sub", "b.png")  # folders are created
    >>> write_image(p, torch.rand(3, 4, 4, generator=torch.Generator().manual_seed(0))); os.path.isfile(p)
    True
    >>> write_image(p, torch.tensor([[0.0, 50.0], [100.0, 200.0]]))  # 0..200 -> 0..255
    >>> (read_image(p)[0] * 255).round().tolist()
    [[0.0, 64.0], [128.0, 255.0]]
    """
    from skimage import io

    from ._checks import check_number

    if not isinstance(image, torch.Tensor):
        raise TypeError(f"image: expected a tensor, got {type(image).__name__}")
    t = image.detach().cpu().float()
    if t.ndim == 4:
        t = t[0]
    if value_range is None:
        lo, hi = _shown([_value_range(t, "image")])
    elif not _is_seq(value_range) or len(value_range) != 2:
        raise TypeError(f"value_range: expected a pair (lo, hi) of numbers, got {value_range!r}")
    else:
        lo, hi = check_number(value_range[0], "value_range[0]"), check_number(value_range[1], "value_range[1]")
        if lo > hi:
            raise ValueError(f"value_range: expected lo <= hi, got {tuple(value_range)!r}")
    if (lo, hi) != (0.0, 1.0):
        log.warning("image with values outside [0, 1]: intensities %.6g..%.6g written as 0..255 (8-bit)", lo, hi)
        t = _to_unit(t, lo, hi)
    if t.ndim == 3:
        t = t[0] if t.shape[0] == 1 else t.permute(1, 2, 0)
    arr = (t.clamp(0, 1).numpy() * 255.0 + 0.5).astype(np.uint8)
    d = os.path.dirname(os.path.abspath(path))
    os.makedirs(d, exist_ok=True)
    tmp = path + ".tmp" + os.path.splitext(path)[1]
    io.imsave(tmp, arr, check_contrast=False)
    os.replace(tmp, path)


def _meta_pair(meta: Any, moving_meta: Any, stored: Optional[Tuple[Any, Any]] = None) -> Optional[Tuple[Any, Any]]:
    """``(fixed, moving)`` :class:`ImageMeta` from ``meta`` and ``moving_meta`` (default
    ``meta``), else ``stored`` (``None`` when neither is known); type-checked."""
    for name, m in (("meta", meta), ("moving_meta", moving_meta)):
        if m is not None and not isinstance(m, ImageMeta):
            raise TypeError(f"{name}: expected an ImageMeta, got {type(m).__name__}")
    if meta is None and moving_meta is not None:
        raise ValueError("moving_meta: give meta (the fixed image's geometry) too")
    return (meta, moving_meta or meta) if meta is not None else stored


def _geometry_record(pair: Optional[Tuple[Any, Any]]) -> Optional[dict]:
    """The ``"geometry"`` entry of a saved map: ``{"fixed": ..., "moving": ...}`` of
    :meth:`ImageMeta.geometry` of a :func:`_meta_pair`, ``None`` without one."""
    return None if pair is None else {"fixed": pair[0].geometry(), "moving": pair[1].geometry()}


def _geometry_from_record(g: Any) -> Optional[Tuple[Any, Any]]:
    """``(fixed, moving)`` :class:`ImageMeta` of a saved ``"geometry"`` entry."""
    if g is None:
        return None
    if not isinstance(g, dict) or not all(isinstance(g.get(k), dict) for k in ("fixed", "moving")):
        raise TypeError("'geometry' must be a dict with 'fixed' and 'moving' dicts")
    return tuple(ImageMeta(**{k: tuple(v) for k, v in g[side].items()}) for side in ("fixed", "moving"))
