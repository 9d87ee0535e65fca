"""Throughput of dataset-scale registration (``torchppm.batch``) against a shell loop of
``torchppm register`` calls.

Pairs are generated deterministically (:func:`make_pairs`) into a temporary folder: a crop of a
bundled image of ``data/`` (cycling over the five pairs' fixed images, random offsets) resized to
``--size``, and a moving image ``fixed(f^-1(x))`` warped by a random certified smooth B-spline
field ``f = id + u`` (:class:`torchppm.RandomCertifiedWarp`, K = 1.5, border padding), so that
``moving(f(x)) = fixed(x)`` and the ground truth displacement is ``u`` (written as ``gt.npy``).

One JSON line per configuration, each with the machine (``cpu_count``, ``torch_version``),
``loadavg_1min`` before and after, and absolute times:

* ``{"bench": "batch", "backend": "pool", "workers": 1 | 2}`` and ``{"backend": "dask_local",
  "workers": 2}``: ``pairs``, ``wall_s``, ``pairs_per_s``, per-pair seconds (``median``, ``p90``,
  ``max``; measured inside the task: read, register, write), ``ok`` / ``failed``, mean EPE;
  ``speedup_vs_1_worker`` (target >= 1.7 for the 2-worker pool) and for Dask
  ``ratio_vs_pool_2`` (target >= 0.85).
* ``{"bench": "batch", "backend": "cli_loop"}``: ``torchppm register`` as a subprocess per pair on
  the first ``--loop-pairs`` pairs (start-up included), extrapolated to pairs/s;
  ``batch_speedup`` = best batch pairs/s / loop pairs/s (target >= 5).

Every line also has CPU seconds (``cpu_s_total``, ``cpu_s_per_pair``: this process and its
children, start-up included; ``per_pair_cpu_s``: inside the task), which a busy shared machine
does not distort as it does wall times; ``batch_cpu_advantage`` = loop CPU per pair / the lowest
batch CPU per pair.

Usage: ``python benchmarks/batch.py [--pairs 100] [--size 128] [--quick] [--loop-pairs 5]``
(``--quick``: 10 pairs, 2 loop pairs). Registration options: ``--grid 11 --levels 2 --max-iter 60``
by default (a 128 x 128 pair).
"""
from __future__ import annotations

import argparse
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from typing import Any, Dict, List, Optional

import numpy as np
import torch
import torch.nn.functional as F

from torchppm._json import dumps

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DATA = os.path.join(ROOT, "data")
SOURCES = ("smooth", "swirl", "multimodal", "identity", "affine")


def make_pairs(folder: str, n: int, size: int = 128, seed: int = 0, K: float = 1.5) -> str:
    """Write ``n`` pairs ``pNNN_{fixed,moving}.png`` + ``pNNN_gt.npy`` and ``manifest.csv``
    (columns ``id, fixed, moving, ground_truth``, relative paths) into ``folder``; returns the
    manifest path. Deterministic for a given ``seed``."""
    from torchppm import RandomCertifiedWarp
    from torchppm.images import read_image, write_image

    os.makedirs(folder, exist_ok=True)
    srcs = [read_image(os.path.join(DATA, s, "fixed.png")).mean(0, keepdim=True) for s in SOURCES]
    g = torch.Generator().manual_seed(seed)
    aug = RandomCertifiedWarp(grid=6, K=K, p=1.0, padding_mode="border", generator=seed)
    lines = ["id,fixed,moving,ground_truth"]
    for i in range(n):
        src = srcs[i % len(srcs)]
        H, W = src.shape[-2:]
        c = int(torch.randint(0, 64, (1,), generator=g))
        r = int(torch.randint(0, 64, (1,), generator=g))
        crop = src[:, r:r + H - 64, c:c + W - 64][None]
        fixed = F.interpolate(crop, size=(size, size), mode="area")[0]
        params = aug.forward_parameters((1, 1, size, size))
        moving = aug.inverse(fixed[None], params=params)
        moving = moving.image if hasattr(moving, "image") else moving
        gt = aug.displacement(params)[0].numpy().astype(np.float32)
        pid = f"p{i:03d}"
        write_image(os.path.join(folder, f"{pid}_fixed.png"), fixed)
        write_image(os.path.join(folder, f"{pid}_moving.png"), moving.reshape(1, size, size))
        with open(os.path.join(folder, f"{pid}_gt.npy"), "wb") as fh:
            np.save(fh, gt)
        lines.append(f"{pid},{pid}_fixed.png,{pid}_moving.png,{pid}_gt.npy")
    path = os.path.join(folder, "manifest.csv")
    with open(path, "w", encoding="utf-8") as fh:
        fh.write("\n".join(lines) + "\n")
    return path


def machine_info() -> Dict[str, Any]:
    return {"cpu_count": os.cpu_count(), "torch_version": torch.__version__}


def _dist(secs: List[float]) -> Dict[str, Optional[float]]:
    if not secs:
        return {"median": None, "p90": None, "max": None}
    return {"median": statistics.median(secs), "p90": float(np.percentile(secs, 90)), "max": max(secs)}


def cpu_now() -> float:
    """CPU seconds of this process and its finished children (pool / cluster workers, CLI runs)."""
    s, c = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return s.ru_utime + s.ru_stime + c.ru_utime + c.ru_stime


def _record(backend: str, workers: int, summary: Any, wall: float, load0: float, cpu: float) -> Dict[str, Any]:
    recs = summary.records
    ok = [r for r in recs if r["status"] == "ok"]
    epe = [r["epe_mean"] for r in ok if r.get("epe_mean") is not None]
    return {"bench": "batch", "backend": backend, "workers": workers, "pairs": len(recs), "wall_s": wall,
            "pairs_per_s": len(recs) / wall, "per_pair_s": _dist([r["seconds"] for r in ok]),
            "per_pair_cpu_s": _dist([r["cpu_seconds"] for r in ok]), "cpu_s_total": cpu,
            "cpu_s_per_pair": cpu / len(recs),
            "ok": len(ok), "failed": summary.failed, "epe_mean_px": float(np.mean(epe)) if epe else None,
            "max_k_max": max((r["k_max"] or float("inf")) for r in ok) if ok else None,
            "folds": sum(r["folds"] for r in ok), "loadavg_1min": [load0, os.getloadavg()[0]]}


def main(argv: Optional[List[str]] = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", type=int, default=100)
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--loop-pairs", type=int, default=5, dest="loop_pairs")
    ap.add_argument("--quick", action="store_true", help="10 pairs, 2 loop pairs")
    ap.add_argument("--grid", type=int, default=11)
    ap.add_argument("--levels", type=int, default=2)
    ap.add_argument("--max-iter", type=int, default=60, dest="max_iter")
    ap.add_argument("--no-dask", action="store_true", dest="no_dask")
    a = ap.parse_args(argv)
    if a.quick:
        a.pairs, a.loop_pairs = 10, 2
    from torchppm.batch import register_many

    opts = dict(grid=a.grid, levels=a.levels, max_iter=a.max_iter)
    out: List[Dict[str, Any]] = []

    def emit(rec: Dict[str, Any]) -> None:
        rec.update(size=a.size, options=opts, machine=machine_info())
        out.append(rec)
        print(dumps(rec), flush=True)

    with tempfile.TemporaryDirectory(prefix="torchppm-batch-bench-") as tmp:
        manifest = make_pairs(os.path.join(tmp, "pairs"), a.pairs, a.size)
        rates: Dict[str, float] = {}
        for w in (1, 2):
            load0, c0 = os.getloadavg()[0], cpu_now()
            t0 = time.perf_counter()
            s = register_many(manifest, os.path.join(tmp, f"pool{w}"), workers=w, progress=False, **opts)
            rec = _record("pool", w, s, time.perf_counter() - t0, load0, cpu_now() - c0)
            rates[f"pool{w}"] = rec["pairs_per_s"]
            if w == 2:
                rec["speedup_vs_1_worker"] = rec["pairs_per_s"] / rates["pool1"]
            emit(rec)
        if not a.no_dask:
            from torchppm.batch.backends import connect

            load0, c0 = os.getloadavg()[0], cpu_now()
            t0 = time.perf_counter()  # cluster start-up included
            client = connect("local", 2)
            try:
                s = register_many(manifest, os.path.join(tmp, "dask"), client=client, progress=False, **opts)
            finally:
                cluster = client.cluster
                client.close()
                cluster.close()
            rec = _record("dask_local", 2, s, time.perf_counter() - t0, load0, cpu_now() - c0)
            rec["ratio_vs_pool_2"] = rec["pairs_per_s"] / rates["pool2"]
            rates["dask"] = rec["pairs_per_s"]
            emit(rec)
        # shell loop of `torchppm register` (a new interpreter per pair)
        load0, c0 = os.getloadavg()[0], cpu_now()
        secs = []
        pdir = os.path.join(tmp, "pairs")
        for i in range(a.loop_pairs):
            pid = f"p{i:03d}"
            cmd = [sys.executable, "-m", "torchppm.cli", "register", os.path.join(pdir, f"{pid}_fixed.png"),
                   os.path.join(pdir, f"{pid}_moving.png"), "--out", os.path.join(tmp, f"loop_{pid}.png"),
                   "--field", os.path.join(tmp, f"loop_{pid}.npy"), "--save-map", os.path.join(tmp, f"loop_{pid}.pt"),
                   "--report", os.path.join(tmp, f"loop_{pid}.json"), "--grid", str(a.grid), "--levels",
                   str(a.levels), "--max-iter", str(a.max_iter), "--quiet"]
            t0 = time.perf_counter()
            subprocess.run(cmd, check=False, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=ROOT)
            secs.append(time.perf_counter() - t0)
        per = statistics.mean(secs)
        loop_cpu = (cpu_now() - c0) / a.loop_pairs
        best = max(rates.values())
        emit({"bench": "batch", "backend": "cli_loop", "workers": 1, "pairs": a.loop_pairs, "wall_s": sum(secs),
              "pairs_per_s": 1.0 / per, "per_pair_s": _dist(secs), "extrapolated_wall_s": per * a.pairs,
              "batch_speedup": best * per, "cpu_s_per_pair": loop_cpu,
              "batch_cpu_advantage": loop_cpu / min(r["cpu_s_per_pair"] for r in out),
              "loadavg_1min": [load0, os.getloadavg()[0]]})


if __name__ == "__main__":
    main()
