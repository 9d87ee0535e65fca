"""Competitor registration methods, wrapped to torchppm's displacement convention.

Not a script: :mod:`benchmarks.registration` runs every entry of :data:`COMPETITORS`
(``python benchmarks/registration.py --quick``). To add a method, write a function
``fn(fixed, moving, multimodal=False, **options) -> CompetitorResult`` following the
convention below and add it to :data:`COMPETITORS` under its name.

Every wrapper takes two 2D float images ``fixed`` and ``moving`` ``(H, W)`` (intensities
roughly in ``[0, 1]``) and returns a :class:`CompetitorResult` whose ``displacement`` is
``(H, W, 2)`` float64 in **pixels**, **(x, y)** order, ``d(x) = f(x) - x`` with ``f``
mapping FIXED pixel coordinates to MOVING pixel coordinates, so that
``moving(x + d(x)) ~ fixed(x)`` (the convention of ``data/README.md`` and
:func:`torchppm.register`).  ``seconds`` is the wall time of the method call alone
(conversion of inputs and outputs excluded).

Conventions of the wrapped tools (verified in ``tests/test_competitors.py`` on a known
translation and by ``benchmarks/registration.py`` against the ground truth of the bundled
pairs):

* ``skimage.registration.optical_flow_tvl1`` / ``optical_flow_ilk`` return a flow
  ``(2, H, W)`` = ``(v_row, u_col)`` such that ``moving(row + v, col + u) ~ fixed(row, col)``.
  So ``d = (u, v) = (flow[1], flow[0])`` -- only the component order changes.
* SimpleITK registers ``fixed`` to ``moving`` with a transform ``T`` from fixed physical
  points to moving physical points (``moving(T(x)) ~ fixed(x)``).  The images are built
  with spacing 1, origin 0 and identity direction, so physical = pixel (x, y).
  ``sitk.TransformToDisplacementField`` on the fixed grid gives ``T(x) - x`` and
  ``sitk.GetArrayFromImage`` returns it as ``(H, W, 2)`` with components in (x, y) order:
  already our convention.
* elastix (``itk.elastix_registration_method``) also registers ``fixed`` to ``moving`` with a
  transform from fixed to moving physical points; ``itk.image_view_from_array`` gives spacing
  1, origin 0 and identity direction, and ``itk.transformix_deformation_field`` returns
  ``T(x) - x`` on the fixed grid as ``(H, W, 2)`` in (x, y): already our convention.
* ANTs (``ants.registration``): ``ants.from_numpy`` maps numpy axis 0 (rows) to the first
  ITK axis, so the forward warp field ``fwdtransforms[0]`` (fixed -> moving points, spacing 1,
  origin 0, identity direction) reads as ``(H, W, 2)`` with components in (row, col) = (y, x)
  order: ``d = field[..., ::-1]``. ``SyNOnly`` starts from the identity, so the affine file
  ``fwdtransforms[1]`` is the identity (checked).
"""
from __future__ import annotations

import dataclasses
import importlib.util
import logging
import os
import tempfile
import time
from typing import Any, Callable, Dict, Tuple

import numpy as np

__all__ = [
    "CompetitorResult",
    "flow_to_displacement",
    "tvl1",
    "ilk",
    "sitk_available",
    "sitk_bspline",
    "elastix_available",
    "elastix",
    "ants_available",
    "ants_syn",
    "COMPETITORS",
]

log = logging.getLogger(__name__)


@dataclasses.dataclass
class CompetitorResult:
    """Output of a competitor.

    Attributes:
        name: method name (``"tvl1"``, ``"ilk"``, ``"sitk_bspline"``).
        displacement: ``(H, W, 2)`` float64, pixels, (x, y) order, fixed -> moving.
        seconds: wall time of the registration call itself.
        info: JSON-safe settings and diagnostics of the run.
    """

    name: str
    displacement: np.ndarray
    seconds: float
    info: Dict[str, Any] = dataclasses.field(default_factory=dict)


def _check_pair(fixed: Any, moving: Any) -> Tuple[np.ndarray, np.ndarray]:
    """Validate two 2D images of equal shape; return float32 copies ``(H, W)``."""
    out = []
    for name, im in (("fixed", fixed), ("moving", moving)):
        a = np.asarray(im)
        if a.ndim != 2:
            raise ValueError(f"{name}: expected a 2D (H, W) grey image, got shape {a.shape}")
        if a.shape[0] < 8 or a.shape[1] < 8:
            raise ValueError(f"{name}: image must be at least 8x8, got {a.shape}")
        if not np.issubdtype(a.dtype, np.number) or np.iscomplexobj(a):
            raise ValueError(f"{name}: expected a real numeric image, got dtype {a.dtype}")
        a = a.astype(np.float32)
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{name}: contains NaN or inf")
        out.append(a)
    if out[0].shape != out[1].shape:
        raise ValueError(f"moving: shape {out[1].shape} does not match fixed {out[0].shape}")
    return out[0], out[1]


def flow_to_displacement(flow: np.ndarray) -> np.ndarray:
    """skimage flow ``(2, H, W)`` = ``(v_row, u_col)`` -> displacement ``(H, W, 2)`` in (x, y).

    Both describe ``moving(p + d(p)) ~ fixed(p)``; only the component order differs.
    """
    flow = np.asarray(flow)
    if flow.ndim != 3 or flow.shape[0] != 2:
        raise ValueError(f"flow: expected shape (2, H, W) as (v_row, u_col), got {flow.shape}")
    return np.stack([flow[1], flow[0]], axis=-1).astype(np.float64)


def tvl1(fixed: Any, moving: Any, **kwargs: Any) -> CompetitorResult:
    """``skimage.registration.optical_flow_tvl1(fixed, moving, **kwargs)`` (scikit-image
    defaults: attachment 15, tightness 0.3, 5 warps, 10 iterations, coarse-to-fine pyramid).

    Args:
        fixed, moving: ``(H, W)`` float images of the same shape.
    Returns:
        :class:`CompetitorResult` with an ``(H, W, 2)`` (x, y) pixel displacement.
    """
    from skimage.registration import optical_flow_tvl1

    return _skimage_flow("tvl1", optical_flow_tvl1, fixed, moving, kwargs)


def ilk(fixed: Any, moving: Any, **kwargs: Any) -> CompetitorResult:
    """``skimage.registration.optical_flow_ilk(fixed, moving, **kwargs)`` (iterative
    Lucas-Kanade; scikit-image defaults: radius 7, 10 warps, uniform window).

    Args:
        fixed, moving: ``(H, W)`` float images of the same shape.
    Returns:
        :class:`CompetitorResult` with an ``(H, W, 2)`` (x, y) pixel displacement.
    """
    from skimage.registration import optical_flow_ilk

    return _skimage_flow("ilk", optical_flow_ilk, fixed, moving, kwargs)


def _skimage_flow(name: str, fn: Any, fixed: Any, moving: Any, kwargs: dict) -> CompetitorResult:
    """Run a scikit-image optical-flow function, timing the call alone."""
    f, m = _check_pair(fixed, moving)
    t0 = time.perf_counter()
    flow = fn(f, m, **kwargs)
    seconds = time.perf_counter() - t0
    return CompetitorResult(name, flow_to_displacement(flow), seconds,
                            {"settings": {"defaults": "skimage", **_jsonable(kwargs)}})


def sitk_available() -> bool:
    """True when SimpleITK can be imported."""
    try:
        import SimpleITK  # noqa: F401
    except ImportError:
        return False
    return True


_SITK_METRICS = ("correlation", "ants_ncc", "mattes_mi")


def sitk_bspline(fixed: Any, moving: Any, metric: str = "correlation", mesh: int = 8,
                 iterations: int = 100, shrink: Tuple[int, ...] = (4, 2, 1),
                 smoothing: Tuple[float, ...] = (2.0, 1.0, 0.0), bins: int = 32,
                 threads: int = 0) -> CompetitorResult:
    """SimpleITK cubic B-spline free-form registration.

    Setup: ``BSplineTransformInitializer`` on the fixed image with a transform-domain mesh of
    ``mesh x mesh`` cells (``mesh + 3`` control points per axis, i.e. 11 x 11 for the
    default 8), starting from the identity; metric ``"correlation"`` (global NCC,
    mono-modal), ``"ants_ncc"`` (ANTS neighbourhood correlation, radius 2) or
    ``"mattes_mi"`` (Mattes mutual information, ``bins`` bins, multi-modal); linear
    interpolation; L-BFGS-B (``iterations`` per level, gradient tolerance 1e-5, 5
    corrections, cost convergence factor 1e7); a multi-resolution pyramid with shrink
    factors ``shrink`` and Gaussian smoothing ``smoothing`` (in pixels of each level).
    The metric is evaluated on **all** fixed pixels (sampling strategy NONE), so the
    result is deterministic (no random sampling, no seed needed).

    Args:
        fixed, moving: ``(H, W)`` float images of the same shape.
        threads: ITK worker threads for this run; 0 keeps SimpleITK's global default.
    Returns:
        :class:`CompetitorResult` with an ``(H, W, 2)`` (x, y) pixel displacement; ``info``
        holds the settings, the optimizer's stop condition, final metric value and iterations.
    """
    import SimpleITK as sitk

    if metric not in _SITK_METRICS:
        raise ValueError(f"metric: expected one of {_SITK_METRICS}, got {metric!r}")
    if int(mesh) < 1:
        raise ValueError(f"mesh: must be >= 1, got {mesh!r}")
    if int(iterations) < 1:
        raise ValueError(f"iterations: must be >= 1, got {iterations!r}")
    if len(shrink) != len(smoothing) or len(shrink) < 1:
        raise ValueError(f"smoothing: needs one value per shrink level {tuple(shrink)}, got {tuple(smoothing)}")
    f_np, m_np = _check_pair(fixed, moving)
    f = sitk.GetImageFromArray(f_np)  # spacing 1, origin 0, identity direction
    m = sitk.GetImageFromArray(m_np)
    settings = dict(metric=metric, mesh=[int(mesh), int(mesh)], order=3, iterations=int(iterations),
                    optimizer="LBFGSB", shrink=list(shrink), smoothing=list(smoothing),
                    sampling="NONE (all pixels)", interpolator="linear",
                    bins=int(bins) if metric == "mattes_mi" else None)

    t0 = time.perf_counter()
    tx = sitk.BSplineTransformInitializer(f, [int(mesh), int(mesh)], 3)
    R = sitk.ImageRegistrationMethod()
    if metric == "correlation":
        R.SetMetricAsCorrelation()
    elif metric == "ants_ncc":
        R.SetMetricAsANTSNeighborhoodCorrelation(2)
    else:
        R.SetMetricAsMattesMutualInformation(numberOfHistogramBins=int(bins))
    R.SetMetricSamplingStrategy(R.NONE)
    R.SetInterpolator(sitk.sitkLinear)
    R.SetOptimizerAsLBFGSB(gradientConvergenceTolerance=1e-5, numberOfIterations=int(iterations),
                           maximumNumberOfCorrections=5, maximumNumberOfFunctionEvaluations=1000,
                           costFunctionConvergenceFactor=1e7)
    R.SetShrinkFactorsPerLevel([int(s) for s in shrink])
    R.SetSmoothingSigmasPerLevel([float(s) for s in smoothing])
    R.SmoothingSigmasAreSpecifiedInPhysicalUnitsOff()
    R.SetInitialTransform(tx, inPlace=True)
    before = sitk.ProcessObject.GetGlobalDefaultNumberOfThreads()
    if int(threads) > 0:
        # the method's threads and work units, and the global default of the filters it runs
        # inside (its pyramid): with only the first, two single-thread runs of Mattes MI differed
        # by ~1e-7 once in a while (partial sums merged in a varying order)
        R.SetNumberOfThreads(int(threads))
        R.SetNumberOfWorkUnits(int(threads))
        sitk.ProcessObject.SetGlobalDefaultNumberOfThreads(int(threads))
    try:
        out_tx = R.Execute(f, m)
    finally:
        sitk.ProcessObject.SetGlobalDefaultNumberOfThreads(before)
    field = sitk.TransformToDisplacementField(out_tx, sitk.sitkVectorFloat64, f.GetSize(),
                                              f.GetOrigin(), f.GetSpacing(), f.GetDirection())
    seconds = time.perf_counter() - t0
    disp = sitk.GetArrayFromImage(field).astype(np.float64)  # (H, W, 2), (x, y)
    info = {"settings": settings,
            "stop": R.GetOptimizerStopConditionDescription(),
            "final_metric": float(R.GetMetricValue()),
            "iterations_last_level": int(R.GetOptimizerIteration())}
    log.debug("sitk_bspline: %s", info)
    return CompetitorResult("sitk_bspline", disp, seconds, info)


def elastix_available() -> bool:
    """True when itk-elastix is installed (looked up without importing it)."""
    return importlib.util.find_spec("itk") is not None and importlib.util.find_spec("itk.ElastixPython") is not None


_ELASTIX_STAGES = ("bspline", "affine", "rigid", "translation")


def elastix(fixed: Any, moving: Any, metric: str = "AdvancedNormalizedCorrelation",
            stages: Tuple[str, ...] = ("bspline",), resolutions: int = 3, bending_penalty: bool = False,
            threads: int = 0, **parameters: Any) -> CompetitorResult:
    """elastix (itk-elastix) with its default parameter maps.

    Each stage is ``ParameterObject.GetDefaultParameterMap(stage, resolutions)`` (for
    ``"bspline"``: B-spline transform with a 10 px final grid spacing, adaptive stochastic
    gradient descent, 256 iterations per resolution on 2048 random samples, smoothing pyramid)
    with its metric set to ``metric`` (``"AdvancedNormalizedCorrelation"`` or elastix's own
    default ``"AdvancedMattesMutualInformation"``); the B-spline map of elastix also adds
    ``TransformBendingEnergyPenalty``, kept only with ``bending_penalty=True`` (it doubles the
    run time and changes EPE by less than 0.01 px on the bundled mono-modal pairs).
    ``parameters`` override entries of every map (values as strings or lists of strings).
    Stages run in order (e.g. ``("affine", "bspline")``). The sampler is random with
    elastix's fixed default seed, so runs are reproducible.

    Args:
        fixed, moving: ``(H, W)`` float images of the same shape.
        threads: elastix worker threads; 0 keeps elastix's default (all cores).
    Returns:
        :class:`CompetitorResult` with an ``(H, W, 2)`` (x, y) pixel displacement.
    """
    import itk

    for st in stages:
        if st not in _ELASTIX_STAGES:
            raise ValueError(f"stages: expected names from {_ELASTIX_STAGES}, got {st!r}")
    f_np, m_np = _check_pair(fixed, moving)
    f = itk.image_view_from_array(np.ascontiguousarray(f_np))  # spacing 1, origin 0
    m = itk.image_view_from_array(np.ascontiguousarray(m_np))
    po = itk.ParameterObject.New()
    maps = []
    for st in stages:
        p = po.GetDefaultParameterMap(st, int(resolutions))
        extra = [x for x in p["Metric"][1:] if bending_penalty]
        p["Metric"] = [metric] + extra
        for k, v in parameters.items():
            p[k] = [str(x) for x in v] if isinstance(v, (list, tuple)) else [str(v)]
        po.AddParameterMap(p)
        maps.append({k: list(p[k]) for k in ("Transform", "Metric", "NumberOfResolutions",
                                             "MaximumNumberOfIterations", "NumberOfSpatialSamples")
                     if k in p.keys()})
    kw = dict(parameter_object=po, log_to_console=False)
    if int(threads) > 0:
        kw["number_of_threads"] = int(threads)
    with tempfile.TemporaryDirectory(prefix="elastix_") as out:  # elastix writes files there
        t0 = time.perf_counter()
        _, tp = itk.elastix_registration_method(f, m, output_directory=out, **kw)
        field = itk.transformix_deformation_field(m, tp, output_directory=out)
        seconds = time.perf_counter() - t0
    disp = itk.array_from_image(field).astype(np.float64)  # (H, W, 2), (x, y)
    settings = {"stages": list(stages), "resolutions": int(resolutions), "metric": metric,
                "bending_penalty": bool(bending_penalty), "threads": int(threads) or "default",
                "maps": maps, **_jsonable(parameters)}
    return CompetitorResult("elastix", disp, seconds, {"settings": settings})


def ants_available() -> bool:
    """True when antspyx is installed (looked up without importing it)."""
    return importlib.util.find_spec("ants") is not None


def ants_syn(fixed: Any, moving: Any, metric: str = "CC", sampling: int = 4,
             type_of_transform: str = "SyNOnly", **kwargs: Any) -> CompetitorResult:
    """ANTs SyN (antspyx): ``ants.registration(fixed, moving, type_of_transform, syn_metric=metric,
    syn_sampling=sampling, **kwargs)`` with antspyx's other defaults (``reg_iterations``
    ``(40, 20, 0)`` at shrink factors 4, 2, 1, ``grad_step`` 0.2, ``flow_sigma`` 3). For
    ``"CC"`` ``sampling`` is the neighbourhood radius (ANTs' usual 4), for ``"mattes"`` the
    number of histogram bins (32).

    Args:
        fixed, moving: ``(H, W)`` float images of the same shape.
    Returns:
        :class:`CompetitorResult` with an ``(H, W, 2)`` (x, y) pixel displacement.
    """
    import ants

    if type_of_transform != "SyNOnly":
        raise ValueError(f"type_of_transform: only 'SyNOnly' (one warp field) is wrapped, got {type_of_transform!r}")
    f_np, m_np = _check_pair(fixed, moving)
    f, m = ants.from_numpy(f_np), ants.from_numpy(m_np)  # spacing 1, origin 0, numpy axis 0 = ITK x
    t0 = time.perf_counter()
    out = ants.registration(f, m, type_of_transform=type_of_transform, syn_metric=metric,
                            syn_sampling=int(sampling), **kwargs)
    seconds = time.perf_counter() - t0
    warp = [t for t in out["fwdtransforms"] if t.endswith(".nii.gz")]
    mats = [t for t in out["fwdtransforms"] if t.endswith(".mat")]
    for t in mats:  # SyNOnly starts from the identity: its affine must be the identity
        par = np.asarray(ants.read_transform(t).parameters, dtype=np.float64)
        if not np.allclose(par, [1.0, 0.0, 0.0, 1.0, 0.0, 0.0], atol=1e-9):
            raise RuntimeError(f"ants_syn: unexpected non-identity affine {par.tolist()} in {t}")
    field = ants.image_read(warp[0]).numpy().astype(np.float64)  # (H, W, 2) as (row, col)
    disp = np.ascontiguousarray(field[..., ::-1])
    for t in set(out["fwdtransforms"]) | set(out["invtransforms"]):  # antspyx leaves them in /tmp
        if os.path.isfile(t):
            os.remove(t)
    settings = {"type_of_transform": type_of_transform, "syn_metric": metric, "syn_sampling": int(sampling),
                "reg_iterations": list(kwargs.get("reg_iterations", (40, 20, 0))), **_jsonable(kwargs)}
    return CompetitorResult("ants_syn", disp, seconds, {"settings": settings})


def _jsonable(d: Dict[str, Any]) -> Dict[str, Any]:
    return {k: (v if isinstance(v, (int, float, str, bool, type(None))) else repr(v)) for k, v in d.items()}


def _run_tvl1(fixed: Any, moving: Any, multimodal: bool = False, **options: Any) -> CompetitorResult:
    """:data:`COMPETITORS` entry: :func:`tvl1` (the same for both modalities)."""
    return tvl1(fixed, moving, **options)


def _run_ilk(fixed: Any, moving: Any, multimodal: bool = False, **options: Any) -> CompetitorResult:
    """:data:`COMPETITORS` entry: :func:`ilk` (the same for both modalities)."""
    return ilk(fixed, moving, **options)


def _run_sitk_bspline(fixed: Any, moving: Any, multimodal: bool = False, **options: Any) -> CompetitorResult:
    """:data:`COMPETITORS` entry: :func:`sitk_bspline` with Mattes MI for a multimodal pair, else
    correlation."""
    return sitk_bspline(fixed, moving, metric="mattes_mi" if multimodal else "correlation", **options)


def _run_elastix(fixed: Any, moving: Any, multimodal: bool = False, **options: Any) -> CompetitorResult:
    """:data:`COMPETITORS` entry: :func:`elastix` B-spline, NCC (elastix's default Mattes MI for a
    multimodal pair)."""
    options.setdefault("metric", "AdvancedMattesMutualInformation" if multimodal else "AdvancedNormalizedCorrelation")
    return elastix(fixed, moving, **options)


def _run_elastix_affine_bspline(fixed: Any, moving: Any, multimodal: bool = False,
                                **options: Any) -> CompetitorResult:
    """:data:`COMPETITORS` entry: :func:`elastix` with an affine then a B-spline stage."""
    options.setdefault("stages", ("affine", "bspline"))
    r = _run_elastix(fixed, moving, multimodal, **options)
    return CompetitorResult("elastix_affine_bspline", r.displacement, r.seconds, r.info)


def _run_ants_syn(fixed: Any, moving: Any, multimodal: bool = False, **options: Any) -> CompetitorResult:
    """:data:`COMPETITORS` entry: :func:`ants_syn` with CC (radius 4), Mattes MI (32 bins) for a
    multimodal pair."""
    if multimodal:
        options.setdefault("metric", "mattes")
        options.setdefault("sampling", 32)
    return ants_syn(fixed, moving, **options)


#: name -> ``fn(fixed, moving, multimodal=False, **options) -> CompetitorResult``; ``options`` are
#: the method's own keyword arguments (none = its defaults)
COMPETITORS: Dict[str, Callable[..., CompetitorResult]] = {
    "tvl1": _run_tvl1,
    "ilk": _run_ilk,
    "sitk_bspline": _run_sitk_bspline,
}
if elastix_available():
    COMPETITORS["elastix"] = _run_elastix
    COMPETITORS["elastix_affine_bspline"] = _run_elastix_affine_bspline
if ants_available():
    COMPETITORS["ants_syn"] = _run_ants_syn
