"""The registration's optimisers side by side on generated pairs: Gauss-Newton steps (the
default, ``optimizer="auto"``) against Adam (``optimizer="adam"``).

Pairs come from :func:`benchmarks.batch.make_pairs` (crops of the bundled images warped by random
certified B-spline fields with a known displacement), written to a temporary folder. Each pair is
registered with each optimiser in this process, one torch thread, the registration's defaults
otherwise (B-spline grid 19, 3 levels, iso K=3); for ``--metric mi`` the moving image's
intensities are mapped by ``1 - (x / max x)^2`` (another modality, a non-linear and decreasing
relation). One JSON line per optimiser: iterations, CPU and wall seconds (totals and per pair),
end-point error against the known displacement (mean over pairs, max), folds and the largest
certified ``k_max``, ``cpu_ratio_vs_adam``, the machine.

    python benchmarks/optimizers.py                 # 16 pairs of 256 x 256, NCC
    python benchmarks/optimizers.py --metric mi --pairs 8
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from typing import Any, Dict, List

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from benchmarks.batch import machine_info, make_pairs  # noqa: E402
from torchppm.images import read_image  # noqa: E402
from torchppm.register import register  # noqa: E402

__all__ = ["run", "main"]


def run(folder: str, metric: str, optimizers: List[str], threads: int = 1) -> List[Dict[str, Any]]:
    """Register every pair of ``folder`` (a :func:`make_pairs` manifest) with each optimiser;
    one record per optimiser."""
    ids = [ln.split(",")[0] for ln in open(os.path.join(folder, "manifest.csv")).read().splitlines()[1:] if ln]
    out = []
    for opt in optimizers:
        its, cpu, wall, epes, folds, kmax = 0, 0.0, 0.0, [], 0, 0.0
        for pid in ids:
            f = read_image(os.path.join(folder, f"{pid}_fixed.png"))[0]
            m = read_image(os.path.join(folder, f"{pid}_moving.png"))[0]
            if metric == "mi":
                m = 1.0 - (m / m.max()) ** 2
            gt = np.load(os.path.join(folder, f"{pid}_gt.npy"))
            c, t = time.process_time(), time.perf_counter()
            res = register(f, m, metric=metric, optimizer=opt, threads=threads)
            cpu += time.process_time() - c
            wall += time.perf_counter() - t
            its += len(res.history)
            epes.append(float(np.linalg.norm(res.displacement[0].numpy() - gt, axis=-1).mean()))
            folds += int(res.qc.folds)
            kmax = max(kmax, float(res.certificate.k_max))
        out.append({"bench": "optimizers", "metric": metric, "optimizer": opt, "pairs": len(ids),
                    "iterations": its, "cpu_s": cpu, "wall_s": wall, "cpu_s_per_pair": cpu / len(ids),
                    "wall_s_per_pair": wall / len(ids), "epe_mean_px": float(np.mean(epes)),
                    "epe_max_px": float(np.max(epes)), "folds": folds, "max_k_max": kmax, "threads": threads})
    base = next((r for r in out if r["optimizer"] == "adam"), None)
    for r in out:
        r["cpu_ratio_vs_adam"] = None if base is None else r["cpu_s"] / base["cpu_s"]
    return out


def main(argv: Any = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--pairs", type=int, default=16)
    p.add_argument("--size", type=int, default=256)
    p.add_argument("--metric", choices=["ncc", "ssd", "mi"], default="ncc")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--K", type=float, default=2.0, help="distortion of the generated warps")
    p.add_argument("--optimizers", nargs="+", default=["auto", "adam"])
    p.add_argument("--quick", action="store_true", help="4 pairs of 128 x 128")
    a = p.parse_args(argv)
    n, size = (4, 128) if a.quick else (a.pairs, a.size)
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as d:
        make_pairs(d, n, size=size, seed=a.seed, K=a.K)
        for rec in run(d, a.metric, a.optimizers):
            rec.update(size=size, seed=a.seed, warp_K=a.K, machine=machine_info())
            print(json.dumps(rec), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
