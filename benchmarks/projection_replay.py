"""The projections of a real registration, replayed: the ADMM solver against Clarabel on them.

``benchmarks/solver.py`` times the projection on random maps and random point subsets; inside a
registration the problems are other ones: warm-started, most constrained points near the bound,
capped at :data:`~torchppm.projection_rounds.INEXACT_ITER` iterations between a level's steps.
This script registers a bundled pair with a bound ``K`` (the settings of
:func:`benchmarks.registration.run_torchppm`), records the input of every ADMM solve of its
projections (points, frames, the map projected, the warm start, the iteration cap), then solves
each again in this process with the projector's ADMM (warm start as recorded) and with Clarabel
(the exact projection of the same problem, :meth:`torchppm.socp.DistortionSOCP.solve`), process
CPU time. One JSON line per case and group (``"capped"``: the intermediate solves, ``"exact"``:
the rest): solves, median / p90 / total ms of both, ADMM iterations, polished and converged
counts, the median objective ratio ADMM / Clarabel of the solves both answered (where Clarabel's
objective is above its absolute tolerance, 1e-6) and their median largest map difference on a
40 x 40 grid (model units), and the machine::

    .venv/bin/python benchmarks/projection_replay.py --cases swirl:2 misaligned:1.2

The recording wraps the projector's solve call of :mod:`torchppm.projection_rounds` for the
duration of the registration (a measurement hook; the registration itself is unchanged).
"""
from __future__ import annotations

import argparse
import copy
import statistics
import sys
import time
from typing import Any, Dict, List, Optional, Sequence

import numpy as np
import torch

from torchppm._json import dumps

if __package__:  # imported as benchmarks.projection_replay
    from . import registration as R
    from ._machine import machine_info
    from .bound_cost import parse_cases
else:  # run as a script: benchmarks/ is the first entry of sys.path
    import registration as R
    from _machine import machine_info
    from bound_cost import parse_cases

__all__ = ["record", "replay", "main"]


def record(pair: str, K: float) -> List[tuple]:
    """Register the bundled ``pair`` at ``K`` and return the inputs of its ADMM solves:
    ``(projector, points, frames, index, theta_hat, warm, max_iter, polish)`` each."""
    import torchppm.projection_rounds as PR

    if pair not in R.PAIRS:
        raise ValueError(f"pair: expected one of {R.PAIRS}, got {pair!r}")
    fixed, moving, _, _ = R.load_pair(pair)
    opts = dict(R.PAIR_OPTIONS.get(pair, {}).get("torchppm", {}))
    calls: List[tuple] = []
    solve = PR._admm

    def recorded(proj, state, pts, frames, idx, th, max_iter=None, polish=None):
        calls.append((proj, pts, frames.clone(), idx.clone(), th.clone(), copy.deepcopy(state.warm), max_iter, polish))
        return solve(proj, state, pts, frames, idx, th, max_iter, polish)

    PR._admm = recorded
    try:
        R.run_torchppm(fixed, moving, multimodal=pair in R.MULTIMODAL, K=K, **opts)
    finally:
        PR._admm = solve
    return calls


def _map_diff(basis: Any, ta: torch.Tensor, tb: torch.Tensor) -> float:
    """Largest distance between the maps of ``ta`` and ``tb`` (``(n + 3, 2)``) on a 40 x 40 grid
    of the domain (model units; the coefficients themselves are not unique where the L2 metric is
    nearly singular)."""
    from torchppm.mapping import evaluate

    G = basis.domain.grid(40, 40)
    n = basis.n
    f = [evaluate(basis, t[None, :n], t[None, n:].transpose(1, 2).contiguous(), G, jacobian=False)[0][0]
         for t in (ta.to(torch.float64), tb.to(torch.float64))]
    return float((f[0] - f[1]).abs().max())


def _ms(fn) -> tuple:
    t = time.process_time()
    out = fn()
    return out, 1e3 * (time.process_time() - t)


def replay(pair: str, K: float) -> List[Dict[str, Any]]:
    """The records of one case (see the module doc)."""
    from torchppm._threads import single_blas
    from torchppm.socp import Prox

    calls = record(pair, K)
    rows: Dict[str, List[tuple]] = {"capped": [], "exact": []}
    with single_blas():
        for proj, pts, frames, idx, th, warm, max_iter, polish in calls:
            a, a_ms = _ms(lambda: proj.admm.solve([pts], [frames], [th], warm=[copy.deepcopy(warm)], index=[idx],
                                                  max_iter=max_iter, polish=polish)[0])
            c, c_ms = _ms(lambda: proj.socp.solve(pts, frames, prox=Prox(th, proj.gram, 1.0)))
            both = a.ok and c.ok
            # (objectives below 1e-6 are within Clarabel's absolute tolerance: no ratio)
            ratio = a.objective / c.objective if both and c.objective > 1e-6 else None
            diff = _map_diff(proj.basis, a.theta.cpu(), c.theta) if both else None
            rows["capped" if max_iter is not None else "exact"].append((a_ms, c_ms, a.iterations, a.polished, a.ok,
                                                                        c.ok, ratio, len(pts), diff))
    out = []
    for group, rs in rows.items():
        if not rs:
            continue
        a_ms, c_ms = [r[0] for r in rs], [r[1] for r in rs]
        ratios = [r[6] for r in rs if r[6] is not None]
        diffs = [r[8] for r in rs if r[8] is not None]
        out.append({"bench": "projection_replay", "pair": pair, "K": K, "group": group, "solves": len(rs),
                    "points_median": statistics.median(r[7] for r in rs),
                    "admm_ms_median": round(statistics.median(a_ms), 2),
                    "admm_ms_p90": round(float(np.percentile(a_ms, 90)), 2), "admm_ms_total": round(sum(a_ms), 1),
                    "clarabel_ms_median": round(statistics.median(c_ms), 2),
                    "clarabel_ms_p90": round(float(np.percentile(c_ms, 90)), 2),
                    "clarabel_ms_total": round(sum(c_ms), 1),
                    "admm_over_clarabel_total": round(sum(a_ms) / max(sum(c_ms), 1e-9), 3),
                    "admm_iterations_median": statistics.median(r[2] for r in rs),
                    "admm_polished": sum(r[3] for r in rs), "admm_converged": sum(r[4] for r in rs),
                    "clarabel_solved": sum(r[5] for r in rs),
                    "objective_ratio_median": round(statistics.median(ratios), 6) if ratios else None,
                    "map_max_diff_median": float(statistics.median(diffs)) if diffs else None,
                    "clock": "process CPU", **machine_info()})
    return out


def main(argv: Optional[Sequence[str]] = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--cases", nargs="+", default=["swirl:2", "misaligned:1.2"], help="pair:K (default: %(default)s)")
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    a = p.parse_args(argv)
    cases = parse_cases(p, a.cases)
    if any(pair not in R.PAIRS for pair, _ in cases):
        p.error(f"--cases: bundled pairs only ({R.PAIRS})")
    if a.threads < 1:
        p.error("--threads: must be >= 1")
    torch.set_num_threads(a.threads)
    R.warm_up(["torchppm"])
    for pair, K in cases:
        for rec in replay(pair, K):
            print(dumps(rec), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
