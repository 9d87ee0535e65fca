"""What the distortion bound costs: torchppm with the bound active against the same run without it.

For each case (a bundled pair and a bound ``K`` at which the bound binds on most of the finest
level) the registration runs with ``K`` and with ``K=None`` (unconstrained: no projection, no
certificate guarantee) in this process, alternating, ``--repeats`` times; one JSON line per
case: the median wall and process-CPU seconds of both, ``time_ratio_vs_unconstrained`` (wall)
and ``cpu_ratio_vs_unconstrained``, EPE against the known displacement, folds, the certified
``k_max``, iterations and projections of the bounded run, and the machine::

    .venv/bin/python benchmarks/bound_cost.py
    .venv/bin/python benchmarks/bound_cost.py --cases misaligned:1.2 swirl:2 --repeats 3

Cases are ``pair:K`` (``misaligned`` takes its affine stage, ``init="affine"``, and
``multimodal`` mutual information, as in :mod:`benchmarks.registration`).
"""
from __future__ import annotations

import argparse
import platform
import statistics
import sys
import time
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np

from torchppm._json import dumps

if __package__:  # imported as benchmarks.bound_cost
    from . import registration as R
else:  # run as a script: benchmarks/ is the first entry of sys.path
    import registration as R

__all__ = ["CASES", "parse_case", "run_case", "main"]

#: the default cases: the bound active on most of the finest level (at the default K=3 it never
#: binds on ``misaligned``, ``smooth`` or ``multimodal``)
CASES: Tuple[str, ...] = ("swirl:2", "misaligned:1.2", "smooth:1.1", "multimodal:1.1")


def parse_case(text: str) -> Tuple[str, float]:
    """``"pair:K"`` -> ``(pair, K)``.

    >>> parse_case("swirl:2")
    ('swirl', 2.0)
    """
    if not isinstance(text, str) or text.count(":") != 1:
        raise ValueError(f"case: expected 'pair:K', got {text!r}")
    pair, k = text.split(":")
    if pair not in R.PAIRS:
        raise ValueError(f"case: unknown pair {pair!r}; expected one of {R.PAIRS}")
    try:
        K = float(k)
    except ValueError:
        raise ValueError(f"case: K must be a number, got {k!r}") from None
    if not K >= 1.0:
        raise ValueError(f"case: K must be >= 1, got {K!r}")
    return pair, K


def _timed(fixed: np.ndarray, moving: np.ndarray, multimodal: bool, **kw: Any) -> Tuple[Any, float, float]:
    c0 = time.process_time()
    r = R.run_torchppm(fixed, moving, multimodal=multimodal, **kw)
    return r, r.seconds, time.process_time() - c0


def run_case(pair: str, K: float, repeats: int = 2) -> Dict[str, Any]:
    """One record: ``pair`` registered with the bound ``K`` and without it, ``repeats`` times each."""
    from torchppm.qc import qc_report

    fixed, moving, gt, _ = R.load_pair(pair)
    mask = R.inside_mask(gt)
    multimodal = pair in R.MULTIMODAL
    opts = dict(R.PAIR_OPTIONS.get(pair, {}).get("torchppm", {}))
    runs: Dict[str, List[Tuple[Any, float, float]]] = {"bounded": [], "unconstrained": []}
    for _ in range(repeats):
        runs["bounded"].append(_timed(fixed, moving, multimodal, K=K, **opts))
        runs["unconstrained"].append(_timed(fixed, moving, multimodal, K=None, **opts))
    rec: Dict[str, Any] = {"bench": "bound_cost", "pair": pair, "K": K, "repeats": repeats}
    for name, rs in runs.items():
        r = rs[-1][0]
        wall, cpu = statistics.median(x[1] for x in rs), statistics.median(x[2] for x in rs)
        rec.update({f"{name}_seconds": round(wall, 4), f"{name}_cpu_seconds": round(cpu, 4),
                    f"{name}_epe_mean_px": round(R.endpoint_error(r.displacement, gt, mask)["epe_mean_px"], 4),
                    f"{name}_folds": int(qc_report(r.displacement).as_dict()["folds"]),
                    f"{name}_iterations": r.info["iterations"]})
    b = runs["bounded"][-1][0].info
    rec.update(k_max=b["k_max"], certified=b["certified"], projections=b["projections"], checks=b["checks"],
               time_ratio_vs_unconstrained=round(rec["bounded_seconds"] / rec["unconstrained_seconds"], 3),
               cpu_ratio_vs_unconstrained=round(rec["bounded_cpu_seconds"] / rec["unconstrained_cpu_seconds"], 3),
               machine=platform.processor() or platform.machine(), **R.machine_info())
    return rec


def main(argv: Optional[Sequence[str]] = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--cases", nargs="+", default=list(CASES), help="pair:K (default: %(default)s)")
    p.add_argument("--repeats", type=int, default=2, help="runs of each setting (median; default 2)")
    p.add_argument("--jsonl", default=None, help="also append the JSON lines to this file")
    a = p.parse_args(argv)
    try:
        cases = [parse_case(c) for c in a.cases]
    except ValueError as exc:
        p.error(str(exc))
    if a.repeats < 1:
        p.error("--repeats: must be >= 1")
    R.warm_up(["torchppm"])
    out = None if a.jsonl is None else open(a.jsonl, "a", encoding="utf-8")
    try:
        for pair, K in cases:
            line = dumps(run_case(pair, K, a.repeats))
            print(line, flush=True)
            if out is not None:
                out.write(line + "\n")
    finally:
        if out is not None:
            out.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
