"""One pair of a batch run: :func:`run_pair` registers it and writes its outputs atomically, and
returns its summary record. The same function runs in-process, in a process pool and on Dask
workers (a pure function of the manifest row and the options; re-running it rewrites the same
outputs, so a retried task is harmless).

Outputs of pair ``id`` in ``out_dir/id/``: ``report.json`` (the registration report plus the
record under ``"batch"``), ``displacement.npy`` (``(H, W, 2)`` float32 pixels, ``(x, y)``,
``f(x) - x``) and ``map.pt`` (:meth:`PlanarMap.save`). They are written into
``out_dir/id.tmp-<random>/`` and renamed to ``out_dir/id/`` (``os.replace``): a pair's folder
is complete or absent.

>>> import os, tempfile, torch
>>> from torchppm.images import write_image
>>> d = tempfile.mkdtemp()
>>> g = torch.Generator().manual_seed(0)
>>> img = torch.nn.functional.avg_pool2d(torch.rand(1, 1, 36, 36, generator=g), 5, 1)[0]
>>> write_image(os.path.join(d, "f.png"), img); write_image(os.path.join(d, "m.png"), img)
>>> row = {"id": "p", "fixed": os.path.join(d, "f.png"), "moving": os.path.join(d, "m.png")}
>>> rec = run_pair(row, os.path.join(d, "out"), {"grid": 5, "levels": 1, "max_iter": 3})
>>> rec["status"], rec["folds"], sorted(os.listdir(os.path.join(d, "out", "p")))
('ok', 0, ['displacement.npy', 'map.pt', 'report.json'])
"""
from __future__ import annotations

import contextlib
import functools
import json
import logging
import math
import os
import shutil
import time
import uuid
from typing import Any, Dict, Mapping, Optional

import numpy as np
import torch

from .._json import to_jsonable, write_json
from .._threads import torch_threads
from ..images import read_mask
from .manifest import _column_argument, read_landmarks, register_arguments

__all__ = ["SUMMARY_FIELDS", "OUTPUT_FILES", "run_pair", "read_record", "pair_complete", "error_record"]

log = logging.getLogger(__name__)

#: columns of ``summary.csv`` (and keys of every record), in order
SUMMARY_FIELDS = ("id", "status", "error", "seconds", "cpu_seconds", "metric", "loss_before", "loss_after", "epe_mean",
                  "epe_max", "tre_mean", "tre_max", "folds", "min_det_J", "k_max", "certified",
                  "locally_injective", "globally_injective")
#: files of a complete pair folder
OUTPUT_FILES = ("report.json", "displacement.npy", "map.pt")


def error_record(pid: str, message: str, seconds: Optional[float] = None) -> Dict[str, Any]:
    """The record of a pair that failed with ``message``.

    >>> error_record("p", "boom")["status"]
    'error'
    """
    rec: Dict[str, Any] = {k: None for k in SUMMARY_FIELDS}
    rec.update(id=pid, status="error", error=message, seconds=seconds)
    return rec


def pair_complete(out_dir: str, pid: str) -> bool:
    """Whether ``out_dir/pid/`` holds every output file (a previous run finished the pair)."""
    d = os.path.join(out_dir, pid)
    return all(os.path.isfile(os.path.join(d, f)) for f in OUTPUT_FILES)


def read_record(out_dir: str, pid: str) -> Optional[Dict[str, Any]]:
    """The record stored in ``out_dir/pid/report.json`` (``None`` if absent or unreadable)."""
    try:
        with open(os.path.join(out_dir, pid, "report.json"), encoding="utf-8") as fh:
            rec = json.load(fh).get("batch")
    except (OSError, ValueError, AttributeError):
        return None
    if not isinstance(rec, dict) or rec.get("id") != pid:
        return None
    return {k: rec.get(k) for k in SUMMARY_FIELDS}


def _metric_fn(options: Mapping[str, Any]):
    """The registration metric (a loss: lower is better) with its ``metric_kwargs``."""
    from ..metrics import get_metric

    fn = get_metric(options.get("metric", "ncc"))
    kw = options.get("metric_kwargs") or {}
    return functools.partial(fn, **kw) if kw else fn


def _images(row: Mapping[str, Any]):
    """The row's fixed and moving images ``(C, H, W)`` and their :class:`~torchppm.images.ImageMeta`."""
    from ..images import read_image

    (fixed, fixed_meta), (moving, moving_meta) = (read_image(row["fixed"], with_meta=True),
                                                  read_image(row["moving"], with_meta=True))
    if fixed.shape[0] != moving.shape[0]:  # mixed grey / colour inputs: register on grey (as the CLI)
        fixed, moving = fixed.mean(0, keepdim=True), moving.mean(0, keepdim=True)
    return fixed, moving, fixed_meta, moving_meta


def _inputs(row: Mapping[str, Any]) -> Dict[str, Any]:
    """Register arguments from the row's optional files (masks, landmarks)."""
    supported = register_arguments()
    kw: Dict[str, Any] = {}
    for col in ("fixed_mask", "moving_mask"):
        if row.get(col):
            kw[_column_argument(col, supported)] = read_mask(row[col], col)
    if row.get("landmarks"):
        kw["landmarks"] = read_landmarks(row["landmarks"])
    return kw


def _tre(pmap, landmarks) -> np.ndarray:
    """``|f(p_fixed) - p_moving|`` in pixels per landmark (``(N,)``)."""
    fp, mp = landmarks
    dom = pmap.domain
    with torch.no_grad():
        out = dom.model_to_pixel(pmap(dom.pixel_to_model(torch.as_tensor(fp, dtype=torch.float64))))
    return np.linalg.norm(out.cpu().numpy() - mp, axis=-1)


def _commit_dir(tmp: str, final: str) -> None:
    """Rename the finished folder ``tmp`` to ``final`` (an older ``final`` is moved aside first
    and removed after)."""
    old = None
    if os.path.lexists(final):
        old = f"{final}.old-{uuid.uuid4().hex[:8]}"
        os.replace(final, old)
    os.replace(tmp, final)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def _finite(v: Any) -> Optional[float]:
    v = None if v is None else float(v)
    return v if v is not None and math.isfinite(v) else None


def run_pair(row: Mapping[str, Any], out_dir: str, options: Optional[Mapping[str, Any]] = None,
             threads: Optional[int] = 1) -> Dict[str, Any]:
    """Register one manifest row and write its outputs to ``out_dir/<id>/`` atomically.

    Args:
        row: a checked manifest row (:func:`~torchppm.batch.manifest.read_manifest`).
        out_dir: the batch output folder (created if missing).
        options: keyword arguments of :func:`torchppm.register` (``metric``, ``K``, ``grid`` ...).
        threads: torch intra-op threads during the pair (restored after; ``None``: unchanged),
            also register's ``threads`` unless ``options`` has one. One thread by default, so
            every backend computes the same numbers and a forked pool worker never starts an
            OpenMP team (see :mod:`torchppm.batch.backends`).
    Returns:
        the pair's record (keys :data:`SUMMARY_FIELDS`): ``status`` ``"ok"`` or ``"error"``
        (with the message; nothing is written then), ``seconds`` (read, register, write),
        ``cpu_seconds`` (CPU time of the process for the pair), ``loss_before`` / ``loss_after``
        (the metric, a loss: ``1 - NCC`` for ``"ncc"``),
        ``epe_mean`` / ``epe_max`` (pixels, with a ground truth), ``tre_mean`` / ``tre_max``
        (pixels, with landmarks), ``folds`` and ``min_det_J`` (pixel QC), the certificate's
        ``k_max``, ``certified``, ``locally_injective`` and ``globally_injective``.
    (See the module example.)
    """
    from ..images import pair_spacing
    from ..resample import onto_fixed_grid_inputs
    from ..register import register

    t0, c0 = time.perf_counter(), time.process_time()
    opts = dict(options or {})
    pid = str(row["id"])
    if threads is not None and opts.get("threads") is None:  # else register's policy would pick 2 for a large pair
        opts["threads"] = threads
    pinned = contextlib.ExitStack()
    if threads is not None:
        pinned.enter_context(torch_threads(threads))   # restored in the finally below
    tmp = None
    try:
        fixed, moving, fixed_meta, moving_meta = _images(row)
        read_meta = moving_meta
        extra = {**opts, **_inputs(row)}   # the pair's arguments: the options and its files
        # another grid: the moving image resampled onto the fixed one's, or another origin's
        # physical-identity start (as `torchppm register`)
        moving, moving_meta = onto_fixed_grid_inputs(tuple(fixed.shape[-2:]), fixed_meta, moving, moving_meta, extra)
        spacing = pair_spacing(fixed_meta, moving_meta)
        if spacing is not None and opts.get("spacing") is None:   # as `torchppm register`
            extra["spacing"] = spacing
        metric = _metric_fn(opts)
        res = register(fixed, moving, **extra)
        with torch.no_grad():
            fx, mv = fixed[None].double(), moving[None].double()
            before = float(metric(mv, fx)[0])
            after = float(metric(res.warped.double(), fx)[0])
        disp = res.displacement[0].detach().cpu().numpy()
        rec: Dict[str, Any] = {k: None for k in SUMMARY_FIELDS}
        cert, qc = res.certificate, res.qc
        rec.update(id=pid, status="ok", metric=opts.get("metric", "ncc"), loss_before=before, loss_after=after,
                   folds=int(qc.folds), min_det_J=_finite(qc.min_det), k_max=_finite(cert.k_max),
                   certified=bool(cert.certified), locally_injective=bool(cert.locally_injective),
                   globally_injective=cert.globally_injective)
        if row.get("ground_truth"):
            gt = np.load(row["ground_truth"], allow_pickle=False).astype(np.float64)
            if gt.shape != disp.shape:
                raise ValueError(f"ground_truth: shape {gt.shape} differs from the displacement's {disp.shape}")
            if moving_meta is not read_meta:   # the moving image was resampled: its pixels are the fixed grid's
                from ..itk_io import displacement_to_physical, physical_to_displacement

                gt = physical_to_displacement(displacement_to_physical(gt, fixed_meta, read_meta), fixed_meta,
                                              moving_meta)
            epe = np.linalg.norm(disp - gt, axis=-1)
            rec.update(epe_mean=float(epe.mean()), epe_max=float(epe.max()))
        if "landmarks" in extra:
            tre = _tre(res.map, extra["landmarks"])
            rec.update(tre_mean=float(tre.mean()), tre_max=float(tre.max()))
        os.makedirs(out_dir, exist_ok=True)
        tmp = os.path.join(out_dir, f"{pid}.tmp-{uuid.uuid4().hex[:12]}")
        os.mkdir(tmp)
        with open(os.path.join(tmp, "displacement.npy"), "wb") as fh:
            np.save(fh, disp.astype(np.float32))
        res.map.save(os.path.join(tmp, "map.pt"), meta=fixed_meta, moving_meta=moving_meta)
        rec["seconds"], rec["cpu_seconds"] = time.perf_counter() - t0, time.process_time() - c0
        rep = res.report()
        rep["batch"] = to_jsonable(rec)
        rep["inputs"] = {k: row.get(k) for k in row}
        write_json(os.path.join(tmp, "report.json"), rep)
        _commit_dir(tmp, os.path.join(out_dir, pid))
        tmp = None
        return rec
    except Exception as exc:  # a failing pair is a record, never the end of the run
        log.info("pair %s failed: %s", pid, exc)
        msg = str(exc).splitlines()[0] if str(exc) else ""
        return error_record(pid, f"{type(exc).__name__}: {msg}", time.perf_counter() - t0)
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
        pinned.close()
