"""Throughput of dataset-scale registration (``torchppm.batch``) per backend, and against a shell
loop of ``torchppm register`` calls.

Pairs are generated deterministically (:func:`make_pairs`) into a temporary folder: a crop of a
bundled image of ``data/`` (cycling over the five pairs' fixed images, random offsets) resized to
``--size``, and a moving image ``fixed(f^-1(x))`` warped by a random certified smooth B-spline
field ``f = id + u`` (:class:`torchppm.RandomCertifiedWarp`, K = 1.5, border padding), so that
``moving(f(x)) = fixed(x)`` and the ground truth displacement is ``u`` (written as ``gt.npy``).

One JSON line per run, each with ``machine`` (CPU count and model, Python, torch, distributed),
``loadavg_1min`` before and after (and the 5-minute figure before), and:

* ``{"bench": "batch", "backend": "pool", "workers": 1}`` (in this process),
  ``{"backend": "pool", "workers": 2, "start_method": ...}`` (a process pool per
  ``--start-methods``: ``auto``, the default, forks this process; ``spawn`` starts fresh
  interpreters that import torch) and ``{"backend":
  "dask_local", "workers": 2}`` (``connect("local", 2)``: a LocalCluster):
  ``wall_s`` and ``pairs_per_s`` **with start-up**: from the call to the end, so the pool's
  worker processes (spawn, imports) and the LocalCluster (scheduler, nannies, workers; its
  start and close) are part of the run; the in-process run has no process to start (the
  registration's Adam is :mod:`torchppm._optim`: ``torch.optim.Adam`` would import
  ``torch._dynamo`` in every process, ~1.3 s). ``first_result_s``: until the first
  result. ``steady_pairs_per_s`` **without start-up**, the same for every backend: the pairs
  after the first ``2 x workers`` results divided by the time between that result and the last.
  ``cpu_s_per_pair``: CPU seconds of this process and its children (workers; Dask's scheduler
  and nannies run in this process), start-up included, split in ``cpu_s_parent`` /
  ``cpu_s_workers``; ``per_pair_s`` / ``per_pair_cpu_s``: distributions (mean, median, p90, max)
  of the wall / CPU seconds measured inside each task (read, register, write).
  ``speedup_vs_1_worker`` (target >= 1.7 for the 2-worker pool) and
  ``steady_speedup_vs_1_worker``; for Dask ``ratio_vs_pool_2`` (target >= 0.85),
  ``steady_ratio_vs_pool_2``, ``cpu_ratio_vs_pool_2`` (CPU per pair, start-up included) and
  ``task_cpu_ratio_vs_pool_2`` (median CPU inside the task). Ratios compare runs of the same
  repetition (``--repeat``).
* ``{"bench": "batch", "backend": "cli_loop"}``: ``torchppm register`` as a subprocess per pair on
  the first ``--loop-pairs`` pairs (start-up included; run in the environment this script started
  with, not the variables a LocalCluster's nannies add to it), extrapolated to pairs/s;
  ``batch_speedup`` = best batch pairs/s / loop pairs/s (target >= 5) and
  ``batch_cpu_advantage`` = loop CPU per pair / the lowest batch CPU per pair.

On a shared machine wall times follow the other jobs; CPU seconds per pair and ratios within one
repetition are the figures to compare.

Usage: ``python benchmarks/batch.py [--pairs 100] [--size 128] [--quick] [--loop-pairs 5]
[--repeat 1] [--no-dask]`` (``--quick``: 10 pairs, 2 loop pairs). Registration options:
``--grid 11 --levels 2 --max-iter 60`` by default (a 128 x 128 pair).
"""
from __future__ import annotations

import argparse
import contextlib
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from typing import Any, Dict, Iterator, List, Optional, Tuple

import numpy as np
import torch
import torch.nn.functional as F

from torchppm._json import dumps

if __package__:  # imported as benchmarks.batch
    from ._machine import machine_info as _machine_info
else:  # run as a script: benchmarks/ is the first entry of sys.path
    from _machine import machine_info as _machine_info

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
    """:func:`benchmarks._machine.machine_info` with the version of Dask's ``distributed``."""
    try:
        import distributed

        dist = distributed.__version__
    except ImportError:
        dist = None
    return _machine_info(distributed_version=dist)


def _dist(secs: List[float]) -> Dict[str, Optional[float]]:
    if not secs:
        return {"mean": None, "median": None, "p90": None, "max": None}
    return {"mean": statistics.mean(secs), "median": statistics.median(secs), "p90": float(np.percentile(secs, 90)),
            "max": max(secs)}


def cpu_now() -> Tuple[float, float]:
    """CPU seconds (this process, its finished children: pool / cluster workers, CLI runs)."""
    s, c = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return s.ru_utime + s.ru_stime, c.ru_utime + c.ru_stime


@contextlib.contextmanager
def result_times() -> Iterator[List[float]]:
    """The ``time.perf_counter()`` at which ``register_many`` receives each result: the backend
    functions of :mod:`torchppm.batch.backends` wrapped for the duration of the block."""
    from torchppm.batch import backends

    stamps: List[float] = []
    saved = {n: getattr(backends, n) for n in ("run_local", "run_pool", "run_dask")}

    def wrap(fn):
        def run(*a, **k):
            for item in fn(*a, **k):
                stamps.append(time.perf_counter())
                yield item
        return run

    try:
        for n, fn in saved.items():
            setattr(backends, n, wrap(fn))
        yield stamps
    finally:
        for n, fn in saved.items():
            setattr(backends, n, fn)


def _record(backend: str, workers: int, summary: Any, t0: float, t1: float, stamps: List[float],
            load0: Tuple[float, ...], cpu0: Tuple[float, float], cpu1: Tuple[float, float]) -> Dict[str, Any]:
    recs = summary.records
    n = len(recs)
    ok = [r for r in recs if r["status"] == "ok"]
    epe = [r["epe_mean"] for r in ok if r.get("epe_mean") is not None]
    wall = t1 - t0
    k = 2 * workers
    steady = (n - k) / (stamps[-1] - stamps[k - 1]) if len(stamps) == n and n > k + 1 else None
    cpu_p, cpu_w = cpu1[0] - cpu0[0], cpu1[1] - cpu0[1]
    return {"bench": "batch", "backend": backend, "workers": workers, "runs_on": summary.backend, "pairs": n,
            "wall_s": wall, "pairs_per_s": n / wall, "first_result_s": stamps[0] - t0 if stamps else None,
            "steady_pairs_per_s": steady, "per_pair_s": _dist([r["seconds"] for r in ok]),
            "per_pair_cpu_s": _dist([r["cpu_seconds"] for r in ok]), "cpu_s_total": cpu_p + cpu_w,
            "cpu_s_parent": cpu_p, "cpu_s_workers": cpu_w, "cpu_s_per_pair": (cpu_p + cpu_w) / n,
            "ok": len(ok), "failed": summary.failed, "epe_mean_px": float(np.mean(epe)) if epe else None,
            "max_k_max": max((r["k_max"] or float("inf")) for r in ok) if ok else None,
            "folds": sum(r["folds"] for r in ok), "loadavg_1min": [load0[0], os.getloadavg()[0]],
            "loadavg_5min_before": load0[1]}


def _ratio(a: Optional[float], b: Optional[float]) -> Optional[float]:
    return a / b if a is not None and b else None


def main(argv: Optional[List[str]] = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", type=int, default=100)
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--loop-pairs", type=int, default=5, dest="loop_pairs")
    ap.add_argument("--quick", action="store_true", help="10 pairs, 2 loop pairs")
    ap.add_argument("--grid", type=int, default=11)
    ap.add_argument("--levels", type=int, default=2)
    ap.add_argument("--max-iter", type=int, default=60, dest="max_iter")
    ap.add_argument("--repeat", type=int, default=1, help="repetitions of the batch runs (ratios within each)")
    ap.add_argument("--no-dask", action="store_true", dest="no_dask")
    ap.add_argument("--start-methods", default="auto,spawn", dest="start_methods",
                    help="comma-separated start methods of the 2-worker pool runs (the first is the one "
                         "the Dask run is compared with)")
    a = ap.parse_args(argv)
    a.start_methods = [m.strip() for m in a.start_methods.split(",") if m.strip()]
    if a.quick:
        a.pairs, a.loop_pairs = 10, 2
    from torchppm.batch import register_many
    from torchppm.batch.backends import pool_context

    env0 = dict(os.environ)
    opts = dict(grid=a.grid, levels=a.levels, max_iter=a.max_iter)
    out: List[Dict[str, Any]] = []

    def emit(rec: Dict[str, Any]) -> None:
        rec.update(size=a.size, options=opts, machine=machine_info())
        out.append(rec)
        print(dumps(rec), flush=True)

    def run(name: str, workers: int, folder: str, client_factory=None, start_method: str = "auto") -> Dict[str, Any]:
        load0, cpu0 = os.getloadavg(), cpu_now()
        with result_times() as stamps:
            t0 = time.perf_counter()
            if client_factory is None:
                s = register_many(manifest, folder, workers=workers, progress=False, start_method=start_method,
                                  **opts)
            else:
                client = client_factory()  # cluster start-up is part of the run
                try:
                    s = register_many(manifest, folder, client=client, progress=False, **opts)
                finally:
                    cluster = client.cluster
                    client.close()
                    cluster.close()
                    os.environ.clear()  # the nannies export their worker environment into this process
                    os.environ.update(env0)
            t1 = time.perf_counter()
        return _record(name, workers, s, t0, t1, stamps, load0, cpu0, cpu_now())

    with tempfile.TemporaryDirectory(prefix="torchppm-batch-bench-") as tmp:
        manifest = make_pairs(os.path.join(tmp, "pairs"), a.pairs, a.size)
        best_rate, lowest_cpu = 0.0, float("inf")
        for rep in range(a.repeat):
            recs = {}
            recs[1] = rec = run("pool", 1, os.path.join(tmp, f"pool1_{rep}"))
            rec.update(start_method=None, repeat=rep)
            emit(rec)
            for j, sm in enumerate(a.start_methods):
                rec = run("pool", 2, os.path.join(tmp, f"pool2_{sm}_{rep}"), start_method=sm)
                recs[2 if j == 0 else f"2-{sm}"] = rec
                rec.update(start_method=sm, start_method_used=pool_context(sm, threads=1).get_start_method(),
                           speedup_vs_1_worker=_ratio(rec["pairs_per_s"], recs[1]["pairs_per_s"]),
                           steady_speedup_vs_1_worker=_ratio(rec["steady_pairs_per_s"], recs[1]["steady_pairs_per_s"]),
                           repeat=rep)
                emit(rec)
            if not a.no_dask:
                from torchppm.batch.backends import connect

                rec = run("dask_local", 2, os.path.join(tmp, f"dask_{rep}"), lambda: connect("local", 2))
                p2 = recs[2]
                rec.update(ratio_vs_pool_2=_ratio(rec["pairs_per_s"], p2["pairs_per_s"]),
                           steady_ratio_vs_pool_2=_ratio(rec["steady_pairs_per_s"], p2["steady_pairs_per_s"]),
                           cpu_ratio_vs_pool_2=_ratio(rec["cpu_s_per_pair"], p2["cpu_s_per_pair"]),
                           task_cpu_ratio_vs_pool_2=_ratio(rec["per_pair_cpu_s"]["median"],
                                                           p2["per_pair_cpu_s"]["median"]),
                           repeat=rep)
                recs["dask"] = rec
                emit(rec)
            best_rate = max(best_rate, *(r["pairs_per_s"] for r in recs.values()))
            lowest_cpu = min(lowest_cpu, *(r["cpu_s_per_pair"] for r in recs.values()))
        # shell loop of `torchppm register` (a new interpreter per pair)
        load0, c0 = os.getloadavg(), sum(cpu_now())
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
            subprocess.run(cmd, check=False, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=ROOT, env=env0)
            secs.append(time.perf_counter() - t0)
        per = statistics.mean(secs)
        loop_cpu = (sum(cpu_now()) - c0) / a.loop_pairs
        emit({"bench": "batch", "backend": "cli_loop", "workers": 1, "pairs": a.loop_pairs, "wall_s": sum(secs),
              "pairs_per_s": 1.0 / per, "per_pair_s": _dist(secs), "extrapolated_wall_s": per * a.pairs,
              "batch_speedup": best_rate * per, "cpu_s_per_pair": loop_cpu,
              "batch_cpu_advantage": loop_cpu / lowest_cpu,
              "loadavg_1min": [load0[0], os.getloadavg()[0]], "loadavg_5min_before": load0[1]})


if __name__ == "__main__":
    main()
