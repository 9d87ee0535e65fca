"""Quality control of any dense displacement field.

A displacement field ``d`` is ``(B, H, W, 2)`` or ``(H, W, 2)`` in pixels,
(x, y) order, with ``f(p) = p + d(p)`` mapping fixed-image coordinates to
moving-image coordinates (x = column, y = row).  Torch tensors and numpy arrays
are accepted; all maths is done in float64.

The Jacobian ``J[..., i, j] = d f_i / d x_j`` (``i, j`` over (x, y)) is
estimated with ``np.gradient``-style finite differences: central in the
interior, one-sided at the borders.  These are exact for affine fields.

Pixels may be non-square: with ``spacing = (sx, sy)`` physical units per pixel (x = column,
y = row; :class:`torchppm.domain.Domain`, :class:`torchppm.images.ImageMeta`) the map in
physical coordinates ``X = S p``, ``S = diag(sx, sy)``, has the Jacobian ``S J S^-1``
(``J[..., i, j] * s_i / s_j``), and the distortions are those of this physical Jacobian (a
physical rotation has distortion 1 whatever the spacing). ``det J`` and the folds are the same
in both frames (``det(S J S^-1) = det J``). The default spacing ``(1, 1)`` measures the pixel
frame.

Distortions use the closed form of the singular values of a 2x2 matrix, eq. (19)/(20)
(:func:`torchppm.distortion.singular_values`): ``Sigma = |J_S| + |J_A|`` and
``sigma = ||J_S| - |J_A||``.  Isometric distortion is ``max(Sigma, 1/sigma)``,
conformal distortion ``Sigma / sigma``; both are ``inf`` where ``sigma = 0``.
They measure the magnitude of the deformation only (a reflection has distortion
1, unlike :func:`torchppm.distortion.measure`); orientation reversal is reported
separately as folds (``det J <= 0``).

>>> r = qc_report(torch.zeros(8, 8, 2))  # the identity map
>>> r.folds, r.isometric_max, r.min_det
(0, 1.0, 1.0)
"""
from __future__ import annotations

import dataclasses
import logging
import math
import os
from typing import Any, Dict, Optional, Sequence, Tuple, Union

import numpy as np
import torch
from torch import Tensor

from torchppm._checks import as_tensor, check_choice, check_finite
from torchppm._json import to_jsonable
from torchppm.distortion import singular_values
from torchppm.domain import check_spacing

__all__ = [
    "QCReport",
    "jacobian_from_displacement",
    "jacobian_determinant",
    "distortion_from_jacobian",
    "qc_report",
    "load_field",
    "LAYOUTS",
]

logger = logging.getLogger(__name__)

ArrayLike = Union[Tensor, np.ndarray]

_PERCENTILES = (50.0, 95.0, 99.0)


# --------------------------------------------------------------------------- checks
def _as_field(displacement: Any, name: str = "displacement") -> Tensor:
    """Validate and return a float64 ``(B, H, W, 2)`` tensor."""
    d = as_tensor(displacement, name)
    if d.ndim == 3:
        d = d[None]
    if d.ndim != 4 or d.shape[-1] != 2:
        raise ValueError(f"{name}: expected shape (H, W, 2) or (B, H, W, 2) in (x, y) order, "
                         f"got {tuple(d.shape)}")
    if d.shape[0] < 1 or d.shape[1] < 2 or d.shape[2] < 2:
        raise ValueError(f"{name}: need B >= 1 and H, W >= 2 for finite differences, "
                         f"got {tuple(d.shape)}")
    return check_finite(d.to(torch.float64), name)


def _as_mask(mask: Any, shape: Tuple[int, int, int], device: torch.device) -> Tensor:
    """``mask`` (H, W) or (B, H, W); nonzero/True selects a pixel. Returns bool (B, H, W)."""
    if not isinstance(mask, Tensor):
        mask = torch.as_tensor(np.ascontiguousarray(mask))  # also negative-stride views
    if mask.dtype != torch.bool:
        mask = check_finite(as_tensor(mask, "mask"), "mask") != 0
    B, H, W = shape
    m = mask.to(device)
    if m.ndim == 2:
        m = m[None]
    if m.ndim != 3 or tuple(m.shape[1:]) != (H, W) or m.shape[0] not in (1, B):
        raise ValueError(f"mask: expected shape ({H}, {W}) or ({B}, {H}, {W}), "
                         f"got {tuple(mask.shape)}")
    m = m.expand(B, H, W)
    if not bool(m.any()):
        raise ValueError("mask: selects no pixel")
    return m


# --------------------------------------------------------------------------- Jacobian
def _gradient(t: Tensor, dim: int) -> Tensor:
    """``np.gradient`` with unit spacing along ``dim`` (size >= 2)."""
    n = t.shape[dim]
    first = t.narrow(dim, 1, 1) - t.narrow(dim, 0, 1)
    last = t.narrow(dim, n - 1, 1) - t.narrow(dim, n - 2, 1)
    inner = (t.narrow(dim, 2, n - 2) - t.narrow(dim, 0, n - 2)) * 0.5
    return torch.cat([first, inner, last], dim=dim)


def jacobian_from_displacement(displacement: ArrayLike, spacing: Optional[Sequence[float]] = None) -> Tensor:
    """Jacobian of ``f(p) = p + d(p)``.

    Args:
        displacement: ``(B, H, W, 2)`` or ``(H, W, 2)`` in pixels, (x, y) order.
        spacing: ``(sx, sy)`` physical units per pixel along x (columns) and y (rows),
            positive and finite; the Jacobian is then that of the map in physical
            coordinates, ``S J S^-1`` (default ``(1, 1)``: the pixel frame).

    Returns:
        float64 tensor ``(B, H, W, 2, 2)`` with ``J[..., i, j] = d f_i / d x_j``
        (``x_0 = x`` along W, ``x_1 = y`` along H).  Differentiable for tensor
        input.

    >>> d = torch.zeros(4, 5, 2); d[..., 0] = 0.5 * torch.arange(4.0)[:, None]  # x += y / 2
    >>> jacobian_from_displacement(d)[0, 2, 2]
    tensor([[1.0000, 0.5000],
            [0.0000, 1.0000]], dtype=torch.float64)
    >>> jacobian_from_displacement(d, spacing=(1.0, 2.0))[0, 2, 2]  # rows are 2 units high
    tensor([[1.0000, 0.2500],
            [0.0000, 1.0000]], dtype=torch.float64)
    """
    sp = _as_spacing(spacing)
    return _to_physical(_scaled_jacobian(_as_field(displacement), 0), sp)


def _as_spacing(spacing: Any) -> Tuple[float, float]:
    """``(sx, sy)`` validated (:func:`torchppm.domain.check_spacing`); ``None`` is ``(1, 1)``."""
    return (1.0, 1.0) if spacing is None else check_spacing(spacing, "spacing")


def _to_physical(J: Tensor, spacing: Tuple[float, float]) -> Tensor:
    """``S J S^-1`` of a pixel-frame Jacobian ``J: (..., 2, 2)``, ``S = diag(sx, sy)``: the
    off-diagonal entries scaled by ``sx / sy`` and ``sy / sx`` (``J`` itself for square pixels)."""
    sx, sy = spacing
    if sx == sy:
        return J
    r = torch.tensor([[1.0, sx / sy], [sy / sx, 1.0]], dtype=J.dtype, device=J.device)
    return J * r


#: fields whose largest value exceeds ``2**_RANGE_EXP`` pixels are scaled before the statistics
_RANGE_EXP = 400


def _range_exponent(d: Tensor) -> int:
    """``k >= 0`` such that ``d * 2**-k`` is at most 1 in magnitude; 0 unless ``|d|`` exceeds
    ``2**_RANGE_EXP`` (products of such values would overflow float64)."""
    m = float(d.detach().abs().max()) if d.numel() else 0.0
    return 0 if m <= 2.0 ** _RANGE_EXP else int(math.ceil(math.log2(m)))


def _scaled_jacobian(d: Tensor, k: int) -> Tensor:
    """``J * 2**-k`` of ``f(p) = p + d(p)`` for ``d: (B, H, W, 2)`` float64: finite
    differences of ``d * 2**-k`` (scaling by a power of two is exact)."""
    if k:
        d = torch.ldexp(d, torch.tensor(-k, dtype=torch.int32))
    dx = _gradient(d, dim=2)  # d/dx (columns), (B, H, W, 2): components (d_x, d_y)
    dy = _gradient(d, dim=1)  # d/dy (rows)
    J = torch.stack([dx, dy], dim=-1)  # (B, H, W, i, j)
    return J + math.ldexp(1.0, -k) * torch.eye(2, dtype=J.dtype, device=J.device)


def jacobian_determinant(displacement: ArrayLike) -> Tensor:
    """``det J`` of ``f(p) = p + d(p)``: float64 ``(B, H, W)`` (see
    :func:`jacobian_from_displacement`).  Exactly 1 for a zero field; the same for every pixel
    spacing (``det(S J S^-1) = det J``).

    >>> float(jacobian_determinant(np.zeros((3, 3, 2))).min())
    1.0
    """
    J = jacobian_from_displacement(displacement)
    return J[..., 0, 0] * J[..., 1, 1] - J[..., 0, 1] * J[..., 1, 0]


def distortion_from_jacobian(J: ArrayLike) -> Tuple[Tensor, Tensor]:
    """Isometric ``max(Sigma, 1/sigma)`` and conformal ``Sigma/sigma`` distortion.

    Args:
        J: ``(..., 2, 2)``.

    Returns:
        two float64 tensors ``(...)``; ``inf`` where ``sigma == 0`` (a reflection has
        distortion 1: folds are counted separately by :func:`qc_report`).

    >>> iso, conf = distortion_from_jacobian(torch.tensor([[2.0, 0.0], [0.0, -0.5]]))
    >>> float(iso), float(conf)
    (2.0, 4.0)
    """
    J = check_finite(as_tensor(J, "J", dtype=torch.float64), "J")
    if J.ndim < 2 or tuple(J.shape[-2:]) != (2, 2):
        raise ValueError(f"J: expected shape (..., 2, 2), got {tuple(J.shape)}")
    return _distortions(J, 0)


def _distortions(J: Tensor, k: int) -> Tuple[Tensor, Tensor]:
    """Isometric and conformal distortion of ``J * 2**k`` from ``J`` (``k > 0`` for huge fields:
    the conformal ratio is taken before scaling back, so it does not become ``inf / inf``)."""
    small, big = singular_values(J)  # eq. (20)
    pos = small > 0
    inf = torch.full_like(small, math.inf)
    safe = torch.where(pos, small, torch.ones_like(small))
    conf = torch.where(pos, big / safe, inf)
    if k:
        e = torch.tensor(k, dtype=torch.int32)
        big, safe = torch.ldexp(big, e), torch.ldexp(safe, e)
    iso = torch.where(pos, torch.maximum(big, 1.0 / safe), inf)
    return iso, conf


# --------------------------------------------------------------------------- report
@dataclasses.dataclass(frozen=True)
class QCReport:
    """Summary statistics of a displacement field over the selected pixels
    (all batch items pooled).  ``folds`` counts pixels with ``det J <= 0``.
    Percentiles use linear interpolation (``np.percentile`` default); distortion
    values may be ``inf`` (see module docstring).  ``spacing`` is the ``(sx, sy)``
    the distortions were measured with (``(1, 1)``: the pixel frame).

    >>> qc_report(torch.zeros(4, 4, 2)).as_dict()["fold_fraction"]
    0.0
    >>> qc_report(torch.zeros(4, 4, 2), spacing=(0.5, 1.5)).as_dict()["spacing"]
    [0.5, 1.5]
    """

    num_pixels: int
    min_det: float
    max_det: float
    mean_det: float
    folds: int
    fold_fraction: float
    isometric_p50: float
    isometric_p95: float
    isometric_p99: float
    isometric_max: float
    conformal_p50: float
    conformal_p95: float
    conformal_p99: float
    conformal_max: float
    spacing: Tuple[float, float] = (1.0, 1.0)

    def as_dict(self) -> Dict[str, Union[int, float, str, None]]:
        """JSON-safe dict of the fields (:func:`torchppm._json.to_jsonable`: NaN and
        ``inf`` become ``None``)."""
        return to_jsonable({f.name: getattr(self, f.name) for f in dataclasses.fields(self)})


#: :func:`_percentiles` sorts fields of at most this many values (a sort is then the cheaper)
_SORT_BELOW = 4096


def _percentiles(v: Tensor, qs: Tuple[float, ...]) -> Tuple[Tuple[float, ...], float]:
    """Linear-interpolation percentiles (``np.percentile``'s default) of a 1-D tensor that may
    hold ``inf``, and its maximum. Only the order statistics the percentiles read are found:
    the values from the lowest of them up by one ``topk`` when that tail is short, the others by
    ``kthvalue`` (a full sort of a large field was most of the QC report's time); a tensor with
    NaN is sorted (NaN last, as before)."""
    n = v.numel()
    pos = [q / 100.0 * (n - 1) for q in qs]
    need = sorted({int(math.floor(p)) for p in pos} | {min(int(math.floor(p)) + 1, n - 1) for p in pos} | {n - 1})
    if bool(torch.isnan(v).any()) or n <= _SORT_BELOW:
        s = torch.sort(v).values
        at = {i: float(s[i]) for i in need}
    else:
        tail = [i for i in need if i >= n - max(n // 16, 1)]   # a short upper tail: one topk
        at = {}
        if tail:
            top = torch.topk(v, n - tail[0]).values              # descending: top[j] is order stat n-1-j
            at.update({i: float(top[n - 1 - i]) for i in tail})
        for i in need:
            if i not in at:
                at[i] = float(torch.kthvalue(v, i + 1).values)
    out = []
    for p in pos:
        lo = int(math.floor(p))
        hi = min(lo + 1, n - 1)
        frac = p - lo
        vlo, vhi = at[lo], at[hi]
        if frac == 0.0 or vlo == vhi:
            out.append(vlo)
        elif math.isinf(vhi):
            out.append(math.inf)
        else:
            out.append(vlo + frac * (vhi - vlo))
    return tuple(out), at[n - 1]


def _det_value(v: Tensor, k: int) -> float:
    """``v * 4**k`` as a float (``+-inf`` beyond the float64 range; exact for ``k = 0``)."""
    return float(torch.ldexp(v, torch.tensor(2 * k, dtype=torch.int32))) if k else float(v)


#: :func:`_pixel_measures` takes its Jacobians in bands of about this many pixels (a 4096^2 field's
#: ``(B, H, W, 2, 2)`` float64 Jacobian alone was 512 MB; QC of it 9.1 s -> 3 s)
_BAND_PIXELS = 1 << 20


def _pixel_measures(d: Tensor, k: int, spacing: Tuple[float, float] = (1.0, 1.0)) -> Tuple[Tensor, Tensor, Tensor]:
    """``det J * 4**-k``, isometric and conformal distortion ``(B, H, W)`` of ``f(p) = p + d(p)``
    (:func:`_scaled_jacobian`, :func:`_distortions`; the distortions of the physical Jacobian
    :func:`_to_physical` for ``spacing``), computed in bands of rows with one halo row on each
    side: the same finite differences, so the same values as the whole field at once."""
    B, H, W = d.shape[:3]
    rows = max(1, _BAND_PIXELS // max(1, B * W))
    det = d.new_empty((B, H, W))
    iso, conf = torch.empty_like(det), torch.empty_like(det)
    for r0 in range(0, H, rows):
        r1 = min(H, r0 + rows)
        a, b = max(0, r0 - 1), min(H, r1 + 1)
        J = _scaled_jacobian(d[:, a:b], k)[:, r0 - a:r0 - a + (r1 - r0)]
        det[:, r0:r1] = J[..., 0, 0] * J[..., 1, 1] - J[..., 0, 1] * J[..., 1, 0]
        iso[:, r0:r1], conf[:, r0:r1] = _distortions(_to_physical(J, spacing), k)
    return det, iso, conf


def qc_report(displacement: ArrayLike, mask: Optional[ArrayLike] = None,
              spacing: Optional[Sequence[float]] = None) -> QCReport:
    """Quality-control summary of a displacement field.

    Args:
        displacement: ``(B, H, W, 2)`` or ``(H, W, 2)`` in pixels, (x, y) order
            (tensor or numpy array).
        mask: optional ``(H, W)`` or ``(B, H, W)`` bool / numeric (nonzero
            selects) restricting the statistics to a region.
        spacing: ``(sx, sy)`` physical units per pixel along x (columns) and y (rows),
            positive and finite (``ImageMeta.spacing``, ``Domain.spacing``): the distortions
            are then physical (module docstring); ``det J`` and folds do not depend on it.
            Default ``(1, 1)``: the pixel frame.

    Returns:
        :class:`QCReport` over the selected pixels of all batch items.

    Raises:
        TypeError / ValueError: a malformed field, mask or ``spacing`` (named in the message).

    >>> d = torch.zeros(6, 6, 2); d[:, 3:, 0] = -2.0  # columns 3.. jump back: a fold
    >>> r = qc_report(d)
    >>> r.folds, r.num_pixels
    (12, 36)
    >>> d = torch.zeros(4, 4, 2); d[..., 0] = torch.arange(4.0)[:, None]  # a shear: x += y
    >>> round(qc_report(d).isometric_max, 4), round(qc_report(d, spacing=(1.0, 2.0)).isometric_max, 4)
    (1.618, 1.2808)
    """
    sp = _as_spacing(spacing)
    with torch.no_grad():
        # range-safe: a field beyond 2**400 px is scaled by an exact power of two 2**-k first;
        # det J = 4**k det(J 2**-k), and only the final statistics are scaled back
        d = _as_field(displacement)
        k = _range_exponent(d)
        det, iso, conf = _pixel_measures(d, k, sp)
        if mask is not None:
            m = _as_mask(mask, tuple(det.shape), det.device)
            det, iso, conf = det[m], iso[m], conf[m]
        det, iso, conf = det.reshape(-1), iso.reshape(-1), conf.reshape(-1)
        n = det.numel()
        folds = int((det <= 0).sum())
        ip, iso_max = _percentiles(iso, _PERCENTILES)
        cp, conf_max = _percentiles(conf, _PERCENTILES)
        report = QCReport(
            num_pixels=n,
            min_det=_det_value(det.min(), k),
            max_det=_det_value(det.max(), k),
            mean_det=_det_value(det.mean(), k),
            folds=folds,
            fold_fraction=folds / n,
            isometric_p50=ip[0], isometric_p95=ip[1], isometric_p99=ip[2],
            isometric_max=iso_max,
            conformal_p50=cp[0], conformal_p95=cp[1], conformal_p99=cp[2],
            conformal_max=conf_max,
            spacing=sp,
        )
    if folds:
        logger.info("qc_report: %d of %d pixels folded (det J <= 0), min det %.3g",
                    folds, n, report.min_det)
    return report


# --------------------------------------------------------------------------- I/O
#: ``.npy`` layouts of :func:`load_field`: where the components are (``hw2``: last axis,
#: ``2hw``: the axis before H) and their order (``xy``: torchppm / ITK, component 0 along the
#: columns; ``yx``: MONAI / voxelmorph, component 0 along the rows)
LAYOUTS = ("hw2-xy", "hw2-yx", "2hw-xy", "2hw-yx")
_ALIASES = {"hw2": "hw2-xy", "2hw": "2hw-xy"}


def _layout_fits(shape: Tuple[int, ...]) -> Tuple[bool, bool]:
    """Whether ``shape`` fits ``(B,) H, W, 2`` and ``(B,) 2, H, W``."""
    nd = len(shape)
    return nd in (3, 4) and shape[-1] == 2, nd in (3, 4) and shape[-3] == 2


def _resolve_layout(shape: Tuple[int, ...], layout: Optional[str]) -> Tuple[str, bool]:
    """The layout to read an array of ``shape`` with, and whether it was guessed."""
    hw2, chw = _layout_fits(shape)
    if layout is None:
        if hw2 and chw:
            raise ValueError(f"layout: the shape {shape} fits both (H, W, 2) and (2, H, W); pass the "
                             f"layout (layout= / --layout: {', '.join(LAYOUTS)})")
        if not (hw2 or chw):
            raise ValueError(f"path: expected a (H, W, 2), (B, H, W, 2), (2, H, W) or (B, 2, H, W) "
                             f"field, got shape {shape}")
        return ("hw2-xy" if hw2 else "2hw-xy"), True
    check_choice(layout, "layout", LAYOUTS + tuple(_ALIASES))
    layout = _ALIASES.get(layout, layout)
    if layout.startswith("hw2") and not hw2:
        hint = f" (it looks channel-first: pass layout='2hw{layout[3:]}')" if chw else ""
        raise ValueError(f"layout: expected a (H, W, 2) or (B, H, W, 2) field for layout={layout!r}, "
                         f"got shape {shape}{hint}")
    if layout.startswith("2hw") and not chw:
        hint = f" (it looks channel-last: pass layout='hw2{layout[3:]}')" if hw2 else ""
        raise ValueError(f"layout: expected a (2, H, W) or (B, 2, H, W) field for layout={layout!r}, "
                         f"got shape {shape}{hint}")
    return layout, False


def load_field(path: Union[str, "os.PathLike[str]"], layout: Optional[str] = None,
               with_info: bool = False) -> Union[Tensor, Tuple[Tensor, Dict[str, Any]]]:
    """Load a displacement field as torchppm's ``(H, W, 2)`` pixels, (x, y) order.

    Args:
        path: a ``.npy`` array, or an ITK displacement field (``.nii``, ``.nii.gz``, ``.mha``,
            ``.mhd``, ``.nrrd``, ``.nhdr``; SimpleITK, ``torchppm[itk]``) in physical units,
            converted to pixels of its grid (:func:`torchppm.itk_io.read_itk_displacement`;
            ``info["meta"].spacing`` is its pixel spacing, for physical distortions in
            :func:`qc_report`).
        layout: for ``.npy`` files, one of :data:`LAYOUTS` -- ``'hw2-xy'`` ``(H, W, 2)``
            (torchppm), ``'hw2-yx'``, ``'2hw-xy'`` ``(2, H, W)``, ``'2hw-yx'`` (MONAI /
            voxelmorph: channel 0 = rows), each also with a leading batch axis; ``'hw2'`` and
            ``'2hw'`` mean the ``-xy`` ones. ``None``: channel-last or channel-first as the
            shape says, components in (x, y) order; a shape that fits both (e.g.
            ``(2, H, 2)``) is refused. ITK files carry their layout (``layout`` must be ``None``).
        with_info: also return ``{"layout": ..., "guessed": bool, "meta": ImageMeta or None}``.

    Returns:
        float64 tensor ``(H, W, 2)`` or ``(B, H, W, 2)`` (rank preserved).

    Raises:
        ValueError: unknown or mismatching layout, ambiguous shape, non-numeric data, NaN/inf.

    >>> import tempfile
    >>> p = os.path.join(tempfile.mkdtemp(), "d.npy"); np.save(p, np.zeros((2, 3, 4)))
    >>> load_field(p, layout="2hw-yx").shape
    torch.Size([3, 4, 2])
    """
    from .images import ITK_EXTENSIONS, image_suffix

    name = os.fspath(path)
    if image_suffix(name) in ITK_EXTENSIONS:
        if layout is not None:
            raise ValueError(f"layout: ITK files define their layout; got layout={layout!r} for {name!r}")
        from .itk_io import read_itk_displacement

        field, meta = read_itk_displacement(name)
        return (field, {"layout": "itk", "guessed": False, "meta": meta}) if with_info else field
    if layout is not None and not isinstance(layout, str):
        check_choice(layout, "layout", LAYOUTS)
    try:
        arr = np.load(name, allow_pickle=False)
    except OSError:
        raise
    except Exception as exc:
        raise ValueError(f"path: cannot read a .npy array from {name!r}: {exc}") from exc
    if not isinstance(arr, np.ndarray):
        raise ValueError(f"path: {name!r} does not hold a single .npy array")
    if arr.dtype == np.bool_ or not (np.issubdtype(arr.dtype, np.floating)
                                     or np.issubdtype(arr.dtype, np.integer)):
        raise ValueError(f"path: field must be real numeric, got dtype {arr.dtype}")
    used, guessed = _resolve_layout(tuple(arr.shape), layout)
    if guessed:
        logger.info("load_field: %r read as layout %r (components in (x, y) order)", name, used)
    if used.startswith("2hw"):
        arr = np.moveaxis(arr, -3, -1)
    if used.endswith("yx"):
        arr = arr[..., ::-1]
    if arr.shape[-3] < 2 or arr.shape[-2] < 2 or (arr.ndim == 4 and arr.shape[0] < 1):
        raise ValueError(f"path: field needs H, W >= 2, got shape {arr.shape}")
    field = np.ascontiguousarray(arr, dtype=np.float64)
    if not np.isfinite(field).all():
        raise ValueError(f"path: field in {name!r} contains NaN or inf values")
    t = torch.from_numpy(field)
    return (t, {"layout": used, "guessed": guessed, "meta": None}) if with_info else t
