"""Command line of the paper experiments (``benchmarks/paper_figures.py``, or
``python -m benchmarks.paper`` from the repository root): runs the chosen experiments in the
order fig5, fig3_6, fig8, shape_aware, then prints one ``{"experiment": "total", ...}`` line
with the seconds per experiment, the torch threads and whether it was a quick run.
"""
from __future__ import annotations

import argparse
import logging
import os
import time
from typing import Dict, List, Optional

import torch

from .common import FULL, QUICK, emit
from .fig3_6 import run_fig3_6
from .fig5 import run_fig5
from .fig8 import run_fig8
from .horse import run_shape_aware

__all__ = ["EXPERIMENTS", "DESCRIPTION", "main"]

#: experiment names, in the order they run
EXPERIMENTS = ("fig5", "fig3_6", "fig8", "shape_aware")
DESCRIPTION = 'Reproduce the experiments of Poranne & Lipman, "Provably Good Planar Mappings" (2014).'


def main(argv: Optional[List[str]] = None) -> None:
    """Parse ``argv`` (default ``sys.argv[1:]``) and run the experiments; JSON lines on stdout."""
    ap = argparse.ArgumentParser(description=DESCRIPTION)
    ap.add_argument("--quick", action="store_true", help="low resolution, small grids (a smoke run)")
    ap.add_argument("--out", default=os.path.join("out", "paper"), help="figure directory")
    ap.add_argument("--threads", type=int, default=2,
                    help="torch intra-op threads for evaluation and drawing (the solves use 1)")
    ap.add_argument("--only", nargs="*", default=None, choices=EXPERIMENTS,
                    help="run only these experiments")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    torch.set_num_threads(max(1, args.threads))
    settings = QUICK if args.quick else FULL
    want = set(args.only or EXPERIMENTS)
    t0 = time.perf_counter()
    seconds: Dict[str, float] = {}
    unconstrained = None
    for name in EXPERIMENTS:
        if name not in want:
            continue
        t = time.perf_counter()
        if name == "fig5":
            unconstrained = run_fig5(args.out, settings)[1][("iso", None)]
        elif name == "fig3_6":
            run_fig3_6(args.out, settings, unconstrained)
        elif name == "fig8":
            run_fig8(args.out, settings)
        else:
            run_shape_aware(args.out, settings)
        seconds[name] = round(time.perf_counter() - t, 2)
    emit({"experiment": "total", "seconds": round(time.perf_counter() - t0, 2), "per_experiment": seconds,
          "threads": torch.get_num_threads(), "quick": bool(args.quick)})
