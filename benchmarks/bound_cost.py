"""What the distortion bound costs: torchppm with the bound active against the same run without it.

For each case (a bundled pair and a bound ``K`` at which the bound binds on most of the finest
level) the registration runs with ``K`` and with ``K=None`` (unconstrained: no projection, no
certificate guarantee) in this process, alternating, ``--repeats`` times; one JSON line per
case: the median wall and process-CPU seconds of both, ``time_ratio_vs_unconstrained`` (wall)
and ``cpu_ratio_vs_unconstrained``, EPE against the known displacement, folds, the certified
``k_max``, iterations and projections of the bounded run, where each run's time went
(``bounded_timing``, ``unconstrained_timing``: per level steps, seconds and the bound's share,
:meth:`~torchppm.registration.result.RegistrationResult.timing`), and the machine::

    .venv/bin/python benchmarks/bound_cost.py
    .venv/bin/python benchmarks/bound_cost.py --cases misaligned:1.2 swirl:2 --repeats 3

Cases are ``pair:K`` (``misaligned`` takes its affine stage, ``init="affine"``, and
``multimodal`` mutual information, as in :mod:`benchmarks.registration`). The pseudo-pair
``generated`` (``--generated N``, default 12, ``--size``, default 256) stands for ``N`` pairs
written to a temporary folder by :func:`benchmarks.batch.make_pairs` (crops of the bundled images
warped by random certified B-spline fields with distortion up to ``K = 5``, seed 0): registered
at a ``K`` of 1.1, the bound presses on most of the finest level of several of them, where one
bundled pair says little (``swirl`` at K=2 lands in one of two basins, EPE 0.23 or 0.36 px, on
small changes); its record sums the pairs' median seconds and gives the mean EPE, the folds and
the per-pair figures::

    .venv/bin/python benchmarks/bound_cost.py --cases generated:1.1 --repeats 1
"""
from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np

from torchppm._json import dumps

if __package__:  # imported as benchmarks.bound_cost
    from . import registration as R
    from ._machine import machine_info
else:  # run as a script: benchmarks/ is the first entry of sys.path
    import registration as R
    from _machine import machine_info

__all__ = ["CASES", "GENERATED", "parse_case", "parse_cases", "run_case", "run_generated", "main"]

#: the default cases: the bound active on most of the finest level (at the default K=3 it never
#: binds on ``misaligned``, ``smooth`` or ``multimodal``)
CASES: Tuple[str, ...] = ("swirl:2", "misaligned:1.2", "smooth:1.1", "multimodal:1.1")
#: the pseudo-pair of generated bound-heavy pairs (:func:`run_generated`)
GENERATED = "generated"


def parse_case(text: str, pairs: Optional[Sequence[str]] = None, none: bool = False) -> Tuple[str, Optional[float]]:
    """``"pair:K"`` -> ``(pair, K)``: ``pair`` one of ``pairs`` (default the bundled pairs and
    :data:`GENERATED`), ``K >= 1`` or, with ``none``, ``"none"`` (``K = None``: unconstrained).

    >>> parse_case("swirl:2"), parse_case("generated:1.1"), parse_case("smooth:none", none=True)
    (('swirl', 2.0), ('generated', 1.1), ('smooth', None))
    """
    pairs = tuple(R.PAIRS + (GENERATED,) if pairs is None else pairs)
    if not isinstance(text, str) or text.count(":") != 1:
        raise ValueError(f"case: expected 'pair:K', got {text!r}")
    pair, k = text.split(":")
    if pair not in pairs:
        raise ValueError(f"case: unknown pair {pair!r}; expected one of {pairs}")
    if none and k == "none":
        return pair, None
    try:
        K = float(k)
    except ValueError:
        raise ValueError(f"case: K must be a number{' or none' if none else ''}, got {k!r}") from None
    if not K >= 1.0:
        raise ValueError(f"case: K must be >= 1, got {K!r}")
    return pair, K


def _timed(fixed: np.ndarray, moving: np.ndarray, multimodal: bool, **kw: Any) -> Tuple[Any, float, float]:
    c0 = time.process_time()
    r = R.run_torchppm(fixed, moving, multimodal=multimodal, **kw)
    return r, r.seconds, time.process_time() - c0


def parse_cases(parser: argparse.ArgumentParser, texts: Sequence[str]) -> List[Tuple[str, float]]:
    """:func:`parse_case` of every ``texts`` entry; a bad one exits through ``parser.error``.

    >>> parse_cases(argparse.ArgumentParser(), ["swirl:2", "misaligned:1.2"])
    [('swirl', 2.0), ('misaligned', 1.2)]
    """
    try:
        return [parse_case(c) for c in texts]
    except ValueError as exc:
        parser.error(str(exc))
        raise   # (parser.error exits)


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
                    f"{name}_iterations": r.info["iterations"], f"{name}_timing": r.info["timing"]})
    b = runs["bounded"][-1][0].info
    rec.update(k_max=b["k_max"], certified=b["certified"], projections=b["projections"], checks=b["checks"],
               time_ratio_vs_unconstrained=round(rec["bounded_seconds"] / rec["unconstrained_seconds"], 3),
               cpu_ratio_vs_unconstrained=round(rec["bounded_cpu_seconds"] / rec["unconstrained_cpu_seconds"], 3),
               **machine_info())
    return rec


def run_generated(K: float, repeats: int = 2, n: int = 12, size: int = 256) -> Dict[str, Any]:
    """One record for ``n`` generated pairs (see the module doc) registered with the bound ``K``
    and without it (NCC, the defaults of :func:`benchmarks.registration.run_torchppm`), each
    pair ``repeats`` times alternating: sums of the per-pair median seconds, mean EPE, folds, and
    the seconds of the bound (projections and checks) summed over the pairs' last runs."""
    from torchppm.batch.manifest import read_manifest
    from torchppm.images import read_image
    from torchppm.qc import qc_report

    if __package__:
        from .batch import make_pairs
    else:
        from batch import make_pairs
    per: Dict[str, List[Any]] = {"bounded": [], "unconstrained": []}
    with tempfile.TemporaryDirectory(prefix="torchppm_bound_cost_") as folder:
        for row in read_manifest(make_pairs(folder, n, size=size, seed=0, K=5.0)):
            fixed, moving = (read_image(row[s])[0].numpy().astype(np.float64) for s in ("fixed", "moving"))
            gt = np.load(row["ground_truth"]).astype(np.float64)
            mask = R.inside_mask(gt)
            runs: Dict[str, List[Tuple[Any, float, float]]] = {"bounded": [], "unconstrained": []}
            for _ in range(repeats):
                runs["bounded"].append(_timed(fixed, moving, False, K=K))
                runs["unconstrained"].append(_timed(fixed, moving, False, K=None))
            for name, rs in runs.items():
                r = rs[-1][0]
                per[name].append((statistics.median(x[1] for x in rs), statistics.median(x[2] for x in rs),
                                  R.endpoint_error(r.displacement, gt, mask)["epe_mean_px"],
                                  int(qc_report(r.displacement).as_dict()["folds"]),
                                  r.info.get("k_max"), bool(r.info.get("certified")),
                                  r.info["timing"]["bound_seconds"]))
    rec: Dict[str, Any] = {"bench": "bound_cost", "pair": GENERATED, "pairs": n, "size": size, "warp_K": 5.0,
                           "K": K, "repeats": repeats}
    for name, rows in per.items():
        rec.update({f"{name}_seconds": round(sum(x[0] for x in rows), 4),
                    f"{name}_cpu_seconds": round(sum(x[1] for x in rows), 4),
                    f"{name}_epe_mean_px": round(statistics.mean(x[2] for x in rows), 4),
                    f"{name}_folds": sum(x[3] for x in rows),
                    f"{name}_bound_seconds": round(sum(x[6] for x in rows), 4),   # (of the last runs)
                    f"{name}_seconds_per_pair": [round(x[0], 3) for x in rows],
                    f"{name}_epe_per_pair": [round(x[2], 4) for x in rows]})
    rec.update(k_max=max(x[4] for x in per["bounded"]), certified=all(x[5] for x in per["bounded"]),
               time_ratio_vs_unconstrained=round(rec["bounded_seconds"] / rec["unconstrained_seconds"], 3),
               cpu_ratio_vs_unconstrained=round(rec["bounded_cpu_seconds"] / rec["unconstrained_cpu_seconds"], 3),
               **machine_info())
    return rec


def main(argv: Optional[Sequence[str]] = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--cases", nargs="+", default=list(CASES), help="pair:K (default: %(default)s)")
    p.add_argument("--repeats", type=int, default=2, help="runs of each setting (median; default 2)")
    p.add_argument("--jsonl", default=None, help="also append the JSON lines to this file")
    p.add_argument("--generated", type=int, default=12, help="pairs of the 'generated' case (default 12)")
    p.add_argument("--size", type=int, default=256, help="side of the generated pairs (default 256)")
    a = p.parse_args(argv)
    cases = parse_cases(p, a.cases)
    if a.repeats < 1:
        p.error("--repeats: must be >= 1")
    if a.generated < 1 or a.size < 32:
        p.error("--generated: must be >= 1, --size >= 32")
    R.warm_up(["torchppm"])
    out = None if a.jsonl is None else open(a.jsonl, "a", encoding="utf-8")
    try:
        for pair, K in cases:
            rec = (run_generated(K, a.repeats, a.generated, a.size) if pair == GENERATED
                   else run_case(pair, K, a.repeats))
            line = dumps(rec)
            print(line, flush=True)
            if out is not None:
                out.write(line + "\n")
    finally:
        if out is not None:
            out.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
