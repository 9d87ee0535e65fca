"""Registration benchmark: torchppm vs elastix, ANTs SyN, TV-L1, iterative Lucas-Kanade and
SimpleITK B-splines.

For every bundled pair in ``data/<name>/`` (``identity``, ``smooth``, ``swirl``,
``multimodal``, ``affine``, and ``misaligned`` when present; see ``data/README.md``) all
methods run in the same process,
one after the other, and one JSON line per (pair, method) goes to stdout:

* ``similarity``: NCC between the fixed image and the warped moving image (MI in nats,
  32-bin Parzen histogram, for ``multimodal``), computed the same way for every method:
  ``moving`` is warped by the method's displacement with bilinear ``grid_sample``
  (``align_corners=True``, border padding) over the whole image;
  ``similarity_before`` (identity) and ``similarity_ground_truth`` (warped by the true
  field) give the scale.
* ``epe_mean_px``, ``epe_p95_px``: end-point error ``|d - d_gt|`` in pixels over the pixels
  whose ground-truth ``f(x) = x + d_gt(x)`` lies inside the image (``epe_region``,
  ``epe_fraction``), which excludes the corners of ``affine`` that have no true
  correspondence.
* ``folds``, ``min_det``: pixels with ``det J <= 0`` and the minimum of ``det J`` of
  ``f = x + d`` by central differences (:func:`torchppm.qc.qc_report`);
  ``folds_in_epe_region``: the folds among the ``epe_region`` pixels (the others have no
  true correspondence).
* ``seconds``: wall time of the registration call (``--repeats N``: the median of ``N`` rounds
  of the methods in turn, all in ``seconds_runs``); ``time_ratio_vs_elastix``,
  ``time_ratio_vs_sitk_bspline`` and ``time_ratio_vs_tvl1``: ``seconds / seconds of that
  method on the same pair in this run`` (> 1 = slower); ``cpu_seconds``: the process CPU time of
  the call (elastix and ANTs run their own threads inside it); ``loadavg_1min_before``: the 1-minute
  load average when the method first started (other processes inflate wall times).
* torchppm only: ``certified``, ``locally_injective``, ``globally_injective``, ``k_max``
  from the certificate of the returned map; ``timing`` (of the last round): where the time went
  (:meth:`~torchppm.registration.result.RegistrationResult.timing`, to the millisecond).
* ``machine``: ``cpu_count``, ``torch_threads`` and ``torch_version`` of the run (also
  ``torch_threads`` at the top level); ``settings``: the method's settings.

Non-finite numbers are written as ``null``. A markdown summary table goes to stderr (or to
``--table``). The methods are torchppm and every entry of
:data:`benchmarks._competitors.COMPETITORS` (elastix and ANTs when installed: the ``bench``
extra); ``elastix_affine_bspline`` runs only on the pairs of :data:`ONLY_ON`.

Before anything is timed, every method runs once on a tiny synthetic 48 x 48 pair
(warm-up), so imports, allocator warm-up and solver set-up are not timed.

Usage::

    .venv/bin/python benchmarks/registration.py                   # all five pairs
    .venv/bin/python benchmarks/registration.py --pairs smooth affine
    .venv/bin/python benchmarks/registration.py --quick           # identity + smooth, fewer iterations
    .venv/bin/python benchmarks/registration.py --table out/registration.md --jsonl out/registration.jsonl
    .venv/bin/python benchmarks/registration.py --methods torchppm --device cuda   # torchppm on a GPU
    .venv/bin/python benchmarks/registration.py --size 512 --pairs smooth multimodal  # the pairs resampled

``benchmarks/gpu_check.sh`` runs the CUDA tests and these benchmarks on a GPU machine in one go.
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch
import torch.nn.functional as F

from torchppm._json import dumps, to_jsonable

if __package__:  # imported as benchmarks.registration
    from . import _competitors as C
    from ._device import check_device
    from ._machine import machine_info
else:  # run as a script: benchmarks/ is the first entry of sys.path
    import _competitors as C
    from _device import check_device
    from _machine import machine_info

__all__ = ["PAIRS", "METHODS", "load_pair", "inside_mask", "warp_moving", "similarity", "endpoint_error",
           "run_torchppm", "run_method", "warm_up", "benchmark_pair", "markdown_table", "main"]

log = logging.getLogger("benchmarks.registration")

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DATA = os.path.join(ROOT, "data")
PAIRS: Tuple[str, ...] = tuple(p for p in ("identity", "smooth", "swirl", "multimodal", "affine", "misaligned")
                               if p != "misaligned" or os.path.isdir(os.path.join(DATA, p)))
QUICK_PAIRS: Tuple[str, ...] = ("identity", "smooth")
MULTIMODAL: Tuple[str, ...] = ("multimodal",)
EPE_REGION = "pixels whose ground-truth f(x) = x + d_gt(x) lies inside the image [0, W-1] x [0, H-1]"
SIM_REGION = "whole image; moving warped by bilinear grid_sample (align_corners=True, border padding)"


# --------------------------------------------------------------------------- data
def load_pair(name: str, data_dir: str = DATA, size: Optional[int] = None
              ) -> Tuple[np.ndarray, np.ndarray, np.ndarray, Dict[str, Any]]:
    """Read ``data/<name>/``: fixed, moving ``(H, W)`` float64 in [0, 1], ground-truth
    displacement ``(H, W, 2)`` float64 (pixels, (x, y), fixed -> moving) and ``meta.json``;
    with ``size``, all three resampled to ``size`` pixels on the longer side (:func:`resample_pair`)."""
    from skimage import io

    d = os.path.join(data_dir, name)
    if not os.path.isdir(d):
        raise ValueError(f"name: no pair {name!r} in {data_dir} (expected one of {PAIRS})")
    fixed = io.imread(os.path.join(d, "fixed.png")).astype(np.float64) / 255.0
    moving = io.imread(os.path.join(d, "moving.png")).astype(np.float64) / 255.0
    gt = np.load(os.path.join(d, "displacement.npy")).astype(np.float64)
    with open(os.path.join(d, "meta.json")) as fh:
        meta = json.load(fh)
    if fixed.shape != moving.shape or gt.shape != fixed.shape + (2,):
        raise ValueError(f"name: inconsistent shapes in {d}: {fixed.shape}, {moving.shape}, {gt.shape}")
    if size is not None:
        fixed, moving, gt = resample_pair(fixed, moving, gt, size)
    return fixed, moving, gt, meta


def resample_pair(fixed: np.ndarray, moving: np.ndarray, gt: np.ndarray, size: int
                  ) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A pair at another resolution: ``size`` pixels on the longer side (the other in
    proportion), images and displacement bicubic with the corner pixels kept (``align_corners``),
    the displacement's components scaled by their axis' factor: with ``x = x' / s``,
    ``fixed(x) = moving(x + d(x))`` becomes ``fixed'(x') = moving'(x' + s d(x' / s))``.

    >>> f = np.random.default_rng(0).random((9, 9)); d = np.ones((9, 9, 2))
    >>> f2, m2, d2 = resample_pair(f, f, d, 17)
    >>> f2.shape, d2.shape, float(d2.mean())   # 16 / 8 = 2: one pixel becomes two
    ((17, 17), (17, 17, 2), 2.0)
    """
    if not isinstance(size, int) or size < 8:
        raise ValueError(f"size: expected an int >= 8, got {size!r}")
    H, W = fixed.shape
    h, w = (size, max(2, round((W - 1) * (size - 1) / (H - 1)) + 1)) if H >= W else \
        (max(2, round((H - 1) * (size - 1) / (W - 1)) + 1), size)
    up = lambda a: F.interpolate(torch.from_numpy(np.ascontiguousarray(a))[None].permute(0, 3, 1, 2) if a.ndim == 3
                                 else torch.from_numpy(a)[None, None], size=(h, w), mode="bicubic",
                                 align_corners=True)[0]
    f2, m2 = (up(a)[0].clamp(0.0, 1.0).numpy() for a in (fixed, moving))
    d2 = up(gt).permute(1, 2, 0).numpy() * np.array([(w - 1) / (W - 1), (h - 1) / (H - 1)])
    return f2, m2, d2


def _identity_xy(H: int, W: int) -> np.ndarray:
    """``(H, W, 2)`` pixel centres in (x, y)."""
    ys, xs = np.mgrid[0:H, 0:W].astype(np.float64)
    return np.stack([xs, ys], axis=-1)


def inside_mask(gt: np.ndarray) -> np.ndarray:
    """``(H, W)`` bool: ground-truth ``f(x) = x + gt(x)`` inside ``[0, W-1] x [0, H-1]``.

    Args:
        gt: ``(H, W, 2)`` displacement in pixels, (x, y).
    """
    H, W = gt.shape[:2]
    f = _identity_xy(H, W) + gt
    return (f[..., 0] >= 0) & (f[..., 0] <= W - 1) & (f[..., 1] >= 0) & (f[..., 1] <= H - 1)


def warp_moving(moving: np.ndarray, displacement: np.ndarray) -> np.ndarray:
    """``moving(x + d(x))`` by bilinear ``grid_sample`` (align_corners=True, border padding).

    Args:
        moving: ``(H, W)`` image; displacement: ``(H, W, 2)`` pixels, (x, y).
    Returns:
        ``(H, W)`` float64 warped image.
    """
    H, W = moving.shape
    if displacement.shape != (H, W, 2):
        raise ValueError(f"displacement: expected shape {(H, W, 2)}, got {displacement.shape}")
    f = _identity_xy(H, W) + displacement
    grid = np.stack([2.0 * f[..., 0] / (W - 1) - 1.0, 2.0 * f[..., 1] / (H - 1) - 1.0], axis=-1)
    out = F.grid_sample(torch.from_numpy(np.ascontiguousarray(moving, dtype=np.float64))[None, None],
                        torch.from_numpy(grid)[None], mode="bilinear", padding_mode="border",
                        align_corners=True)
    return out[0, 0].numpy()


def similarity(fixed: np.ndarray, warped: np.ndarray, metric: str) -> float:
    """``"ncc"``: global NCC in [-1, 1]; ``"mi"``: mutual information (nats, 32 bins)."""
    from torchppm.metrics import mi_similarity, ncc_similarity

    a = torch.from_numpy(np.ascontiguousarray(fixed, dtype=np.float64))[None, None]
    b = torch.from_numpy(np.ascontiguousarray(warped, dtype=np.float64))[None, None]
    if metric == "ncc":
        return float(ncc_similarity(a, b)[0])
    if metric == "mi":
        return float(mi_similarity(a, b, bins=32)[0])
    raise ValueError(f"metric: expected 'ncc' or 'mi', got {metric!r}")


def endpoint_error(displacement: np.ndarray, gt: np.ndarray, mask: np.ndarray) -> Dict[str, float]:
    """Mean, median, p95 and max of ``|d - gt|`` (px) over ``mask`` ``(H, W)``."""
    e = np.linalg.norm(displacement - gt, axis=-1)[mask]
    return {"epe_mean_px": float(e.mean()), "epe_median_px": float(np.median(e)),
            "epe_p95_px": float(np.percentile(e, 95)), "epe_max_px": float(e.max())}


# --------------------------------------------------------------------------- methods
def run_torchppm(fixed: np.ndarray, moving: np.ndarray, multimodal: bool = False,
                 **kwargs: Any) -> C.CompetitorResult:
    """``torchppm.register`` (metric ``mi`` if ``multimodal`` else ``ncc``; ``kwargs`` go to it).

    Returns the displacement ``(H, W, 2)`` (pixels, (x, y)), the wall time and the
    certificate fields in ``info``.
    """
    from torchppm._threads import choose_threads, metric_work
    from torchppm.registration.levels import checked
    from torchppm.register import register

    settings = dict(metric="mi" if multimodal else "ncc", K=3.0, kind="iso", grid=19, levels=3)
    settings.update(kwargs)
    t0 = time.perf_counter()
    res = register(fixed, moving, **settings)
    seconds = time.perf_counter() - t0
    disp = res.displacement[0].detach().cpu().numpy().astype(np.float64)
    cert = res.certificate
    cd = cert.as_dict() if hasattr(cert, "as_dict") else dict(cert)
    info = {
        "settings": {k: v for k, v in settings.items()},
        "certified": bool(cd.get("certified", cd.get("k_max") is not None)),
        "locally_injective": cd.get("locally_injective"),
        "globally_injective": cd.get("globally_injective"),
        "k_max": cd.get("k_max"),
        "certificate_method": cd.get("method"),
        "certificate_reason": cd.get("reason"),
        "iterations": len(res.history),
        # iterations that checked the bound (every PROJECT_EVERY-th and each level's last) and
        # those of them that ran the cone program
        "checks": sum(checked(h) for h in res.history),
        "projections": sum(any(h["projected"]) for h in res.history),
        "threads": choose_threads(int(np.asarray(fixed).size), settings.get("threads"),
                                  per_pixel=metric_work(settings.get("metric"), res.settings.get("optimizer"))),
        "register_seconds": float(res.seconds), "timing": res.timing(digits=3),
        "device": str(res.warped.device),
    }
    return C.CompetitorResult("torchppm", disp, seconds, info)


#: name -> ``fn(fixed, moving, multimodal=False, **options) -> CompetitorResult``: torchppm and
#: every entry of :data:`benchmarks._competitors.COMPETITORS`
_RUNNERS: Dict[str, Callable[..., C.CompetitorResult]] = {"torchppm": run_torchppm, **C.COMPETITORS}
METHODS: Tuple[str, ...] = tuple(_RUNNERS)
#: methods that switch to a multimodal metric on a multimodal pair (warmed up in both modes)
MULTIMODAL_AWARE: Tuple[str, ...] = ("torchppm", "sitk_bspline", "elastix", "ants_syn")
#: methods run only on some pairs (an affine stage is for the pairs with a global misalignment)
ONLY_ON: Dict[str, Tuple[str, ...]] = {"elastix_affine_bspline": ("affine", "misaligned")}
#: per pair, extra options of a method (torchppm's affine stage where elastix runs affine + B-spline)
PAIR_OPTIONS: Dict[str, Dict[str, Dict[str, Any]]] = {"misaligned": {"torchppm": {"init": "affine"}}}
#: the time ratios of every record are against these methods (when they ran on the pair)
TIME_REFERENCES: Tuple[str, ...] = ("elastix", "sitk_bspline", "tvl1")
#: small settings of the untimed warm-up run
WARMUP_OPTIONS: Dict[str, Dict[str, Any]] = {
    "torchppm": dict(grid=7, levels=2, max_iter=5),
    "sitk_bspline": dict(mesh=4, iterations=5, shrink=(2, 1), smoothing=(1.0, 0.0)),
    "elastix": dict(resolutions=1, MaximumNumberOfIterations=5),
    "elastix_affine_bspline": dict(resolutions=1, MaximumNumberOfIterations=5),
    "ants_syn": dict(reg_iterations=(5, 0)),
}


def run_method(method: str, fixed: np.ndarray, moving: np.ndarray, multimodal: bool,
               options: Optional[Dict[str, Dict[str, Any]]] = None) -> C.CompetitorResult:
    """Run one method by name (``options[method]`` are extra keyword arguments)."""
    if method not in _RUNNERS:
        raise ValueError(f"method: expected one of {tuple(_RUNNERS)}, got {method!r}")
    kw = dict((options or {}).get(method, {}))
    return _RUNNERS[method](fixed, moving, multimodal=multimodal, **kw)


def _tiny_pair() -> Tuple[np.ndarray, np.ndarray]:
    """48 x 48 smooth texture and its 1.5 px diagonal shift (for warm-up only)."""
    from scipy import ndimage

    rng = np.random.default_rng(0)
    canvas = ndimage.gaussian_filter(rng.random((64, 64)), 2.0)
    canvas = (canvas - canvas.min()) / (canvas.max() - canvas.min())
    moved = ndimage.shift(canvas, (1.5, 1.5), order=3, mode="mirror")
    return canvas[8:56, 8:56].copy(), moved[8:56, 8:56].copy()


def warm_up(methods: Sequence[str], device: Optional[str] = None) -> Dict[str, float]:
    """Run every method once on a tiny pair (imports, allocators, solver set-up; torchppm on
    ``device`` when given); returns the warm-up seconds per method (not part of any result)."""
    fixed, moving = _tiny_pair()
    opts = dict(WARMUP_OPTIONS)
    if device is not None:
        opts["torchppm"] = dict(opts["torchppm"], device=device)
    out = {}
    for m in methods:
        for mm in (False, True) if m in MULTIMODAL_AWARE else (False,):
            t0 = time.perf_counter()
            run_method(m, fixed, moving, multimodal=mm, options=opts)
            out[m + ("_mi" if mm else "")] = time.perf_counter() - t0
    return out


# --------------------------------------------------------------------------- benchmark
def benchmark_pair(pair: str, methods: Sequence[str], options: Optional[Dict[str, Dict[str, Any]]] = None,
                   data_dir: str = DATA, size: Optional[int] = None, repeats: int = 1) -> List[Dict[str, Any]]:
    """All ``methods`` on one pair (resampled to ``size`` pixels on its longer side when given),
    ``repeats`` rounds of every method in turn (a load swing hits them alike; ``seconds`` and
    ``cpu_seconds`` are medians, ``seconds_runs`` every wall time, the scores of the last run);
    one JSON-safe record per method (ratios within this run; non-finite floats -> ``None``),
    each with :func:`machine_info` and the image shape."""
    from torchppm.qc import qc_report

    fixed, moving, gt, _meta = load_pair(pair, data_dir, size)
    multimodal = pair in MULTIMODAL
    metric = "mi" if multimodal else "ncc"
    mask = inside_mask(gt)
    sim_before = similarity(fixed, moving, metric)
    sim_gt = similarity(fixed, warp_moving(moving, gt), metric)
    zero = endpoint_error(np.zeros_like(gt), gt, mask)["epe_mean_px"]
    todo = [m for m in methods if m not in ONLY_ON or pair in ONLY_ON[m]]
    runs: Dict[str, List[Tuple[Any, float]]] = {m: [] for m in todo}
    recs: Dict[str, Dict[str, Any]] = {m: {"pair": pair, "method": m, "image_shape": list(fixed.shape),
                                           "similarity_metric": metric} for m in todo}
    for _ in range(repeats):
        for m in todo:
            if "error" in recs[m]:
                continue
            log.info("pair %s: running %s", pair, m)
            recs[m].setdefault("loadavg_1min_before", round(os.getloadavg()[0], 2))
            try:
                c0 = time.process_time()
                opts = {k: dict(v) for k, v in (options or {}).items()}
                opts.setdefault(m, {}).update(PAIR_OPTIONS.get(pair, {}).get(m, {}))
                runs[m].append((run_method(m, fixed, moving, multimodal, opts), time.process_time() - c0))
            except Exception as exc:  # report, do not hide, a failing method
                log.exception("pair %s: %s failed", pair, m)
                recs[m]["error"] = f"{type(exc).__name__}: {exc}"
    for m in todo:
        rec = recs[m]
        if "error" in rec:
            continue
        r = runs[m][-1][0]
        secs = [x[0].seconds for x in runs[m]]
        rec["seconds_runs"] = [round(t, 4) for t in secs]
        cpu = float(np.median([x[1] for x in runs[m]]))
        q = qc_report(r.displacement).as_dict()
        q_in = qc_report(r.displacement, mask=mask).as_dict()
        rec.update(
            similarity=similarity(fixed, warp_moving(moving, r.displacement), metric),
            similarity_before=sim_before,
            similarity_ground_truth=sim_gt,
            similarity_region=SIM_REGION,
            **endpoint_error(r.displacement, gt, mask),
            epe_identity_mean_px=zero,
            epe_region=EPE_REGION,
            epe_fraction=float(mask.mean()),
            folds=int(q["folds"]),
            fold_fraction=float(q["fold_fraction"]),
            folds_in_epe_region=int(q_in["folds"]),
            min_det=float(q["min_det"]),
            isometric_max=q.get("isometric_max"),
            seconds=float(np.median(secs)),
            cpu_seconds=cpu,
        )
        if m == "torchppm":
            for k in ("certified", "locally_injective", "globally_injective", "k_max",
                      "certificate_method", "certificate_reason", "iterations", "checks", "projections",
                      "threads", "device", "timing"):
                rec[k] = r.info.get(k)
        elif "stop" in r.info:
            rec["optimizer_stop"] = r.info["stop"]
        rec["settings"] = r.info.get("settings")
    records = [recs[m] for m in todo]
    times = {rec["method"]: rec.get("seconds") for rec in records}
    for rec in records:
        for ref in TIME_REFERENCES:
            t, t_ref = rec.get("seconds"), times.get(ref)
            rec[f"time_ratio_vs_{ref}"] = (t / t_ref) if (t is not None and t_ref) else None
        rec["torch_threads"] = torch.get_num_threads()
        rec["machine"] = machine_info()
    return [to_jsonable(rec) for rec in records]


def _fmt(x: Any, spec: str) -> str:
    """``format(x, spec)``; ``"-"`` for a missing (or non-finite, hence ``None``) value."""
    if x is None:
        return "-"
    if isinstance(x, bool):
        return "yes" if x else "no"
    return format(x, spec)


def markdown_table(records: Sequence[Dict[str, Any]], header: str = "") -> str:
    """Markdown summary, one row per (pair, method)."""
    lines = []
    if header:
        lines += [header, ""]
    lines += ["| pair | method | similarity | sim. before / truth | EPE mean (px) | EPE p95 (px) | folds (in region) | "
              "min det J | time (s) | x elastix | x SITK | certificate |",
              "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|"]
    for r in records:
        if "error" in r:
            lines.append(f"| {r['pair']} | {r['method']} | failed: {r['error'][:60]} |" + " |" * 10)
            continue
        cert = "-"
        if r["method"] == "torchppm":
            if r.get("certified"):
                cert = (f"K_max {r['k_max']:.3g}, local {_fmt(r.get('locally_injective'), '')}, "
                        f"global {_fmt(r.get('globally_injective'), '')}")
            else:
                cert = f"not certified ({r.get('certificate_reason') or 'no reason given'})"
        lines.append(
            f"| {r['pair']} | {r['method']} | {r['similarity_metric'].upper()} {_fmt(r['similarity'], '.4f')} | "
            f"{_fmt(r['similarity_before'], '.3f')} / {_fmt(r['similarity_ground_truth'], '.3f')} | "
            f"{_fmt(r['epe_mean_px'], '.3f')} | {_fmt(r['epe_p95_px'], '.3f')} | "
            f"{r['folds']} ({r['folds_in_epe_region']}) | {_fmt(r['min_det'], '.3f')} | "
            f"{_fmt(r['seconds'], '.2f')} | {_fmt(r.get('time_ratio_vs_elastix'), '.2f')} | "
            f"{_fmt(r.get('time_ratio_vs_sitk_bspline'), '.2f')} | {cert} |")
    lines += ["", f"EPE over {EPE_REGION}. Similarity: NCC (MI in nats for `multimodal`), {SIM_REGION}. "
              "Folds: pixels with det J <= 0 (central differences, torchppm.qc); in brackets those inside the EPE "
              "region. "
              "x elastix / x SITK: wall time divided by that method's on the same pair in this run. "
              "Every method was warmed up on a tiny pair first (not timed)."]
    return "\n".join(lines) + "\n"


def _bound(text: str) -> Optional[float]:
    """``--K``: a number, or ``none`` for an unconstrained registration."""
    return None if text.strip().lower() == "none" else float(text)


def main(argv: Optional[Sequence[str]] = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--pairs", nargs="+", choices=PAIRS, default=None, help="pairs to run (default: all)")
    p.add_argument("--methods", nargs="+", choices=METHODS, default=list(METHODS))
    p.add_argument("--quick", action="store_true",
                   help=f"pairs {QUICK_PAIRS} (unless --pairs), torchppm max_iter 40, SITK 30 iterations/level")
    p.add_argument("--K", type=_bound, default=3.0,
                   help="torchppm distortion bound ('none': unconstrained, no projection)")
    p.add_argument("--grid", type=int, default=19, help="torchppm control points per axis (finest level)")
    p.add_argument("--levels", type=int, default=3, help="torchppm pyramid levels")
    p.add_argument("--max-iter", type=int, default=None, help="torchppm iterations per level")
    p.add_argument("--table", default=None, help="write the markdown table here (default: stderr)")
    p.add_argument("--jsonl", default=None, help="also write the JSON lines to this file")
    p.add_argument("--threads", type=int, default=None,
                   help="torch threads, torchppm's too (default: torch's; torchppm: its thread policy)")
    p.add_argument("--size", type=int, default=None,
                   help="resample every pair (images and ground truth) to this many pixels on its longer side")
    p.add_argument("--device", default=None,
                   help="torchppm's device, e.g. cuda (default: the CPU; the peers always run on the CPU)")
    p.add_argument("--repeats", type=int, default=1,
                   help="rounds of every method per pair (median times; the methods in turn)")
    p.add_argument("-v", "--verbose", action="store_true")
    a = p.parse_args(argv)
    if a.repeats < 1:
        p.error(f"--repeats: must be >= 1, got {a.repeats}")
    logging.basicConfig(level=logging.INFO if a.verbose else logging.WARNING,
                        format="%(asctime)s %(name)s %(message)s")
    if a.threads:  # explicit: torchppm uses it too (else its own policy, torchppm._threads)
        from torchppm._threads import set_threads

        set_threads(a.threads)
    check_device(p, a.device)
    pairs = a.pairs or (list(QUICK_PAIRS) if a.quick else list(PAIRS))
    tpp = dict(K=a.K, grid=a.grid, levels=a.levels)
    tpp.update({k: v for k, v in (("device", a.device), ("max_iter", a.max_iter)) if v is not None})
    options: Dict[str, Dict[str, Any]] = {"torchppm": tpp}
    if a.quick:
        tpp.setdefault("max_iter", 40)
        options["sitk_bspline"] = dict(iterations=30)
    warm = warm_up(a.methods, a.device)
    log.info("warm-up seconds (not timed): %s", warm)
    records: List[Dict[str, Any]] = []
    jl = open(a.jsonl, "w") if a.jsonl else None
    try:
        for pair in pairs:
            for rec in benchmark_pair(pair, a.methods, options, size=a.size, repeats=a.repeats):
                line = dumps(rec)
                print(line, flush=True)
                if jl:
                    jl.write(line + "\n")
                records.append(rec)
    finally:
        if jl:
            jl.close()
    header = (f"Registration benchmark ({'quick' if a.quick else 'full'}; torch {torch.__version__}, "
              f"{torch.get_num_threads()} threads, {os.cpu_count()} CPUs"
              + (f", torchppm on {torch.cuda.get_device_name(torch.device(a.device))}"
                 if a.device is not None and torch.device(a.device).type == "cuda" else "")
              + (f", pairs resampled to {a.size} px" if a.size else "") + f"; torchppm {tpp})")
    table = markdown_table(records, header)
    if a.table:
        d = os.path.dirname(os.path.abspath(a.table))
        os.makedirs(d, exist_ok=True)
        with open(a.table, "w") as fh:
            fh.write(table)
    else:
        sys.stderr.write("\n" + table)
    return 0 if all("error" not in r for r in records) else 1


if __name__ == "__main__":
    sys.exit(main())
