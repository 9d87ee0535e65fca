"""Where torchppm's registration time goes: the per-level breakdown of bundled pairs at given bounds.

Each case (``pair:K``, ``K`` a number or ``none`` for the unconstrained run) is registered
``--repeats`` times, the cases alternating within each round (a load swing hits them alike), with
torchppm's own thread policy by default (as :mod:`benchmarks.registration`; ``--threads 1`` for
one thread); one JSON line per case from its median run (by wall time): the seconds,
the EPE against the known displacement, and
:meth:`~torchppm.registration.result.RegistrationResult.timing` -- per level its steps, their
seconds and of those the bound's (projections and checks) and the projections, the affine stage
(``misaligned`` takes ``init="affine"`` as in :mod:`benchmarks.registration`), the certificate and
the rest -- with every run's wall seconds, the device (``--device cuda``: torchppm on a GPU) and
the machine. ``--figure`` draws the median runs as stacked bars
(:func:`torchppm.plotting.timing_figure`; the ``plot`` extra)::

    .venv/bin/python benchmarks/timing.py                       # swirl at K=None, 3 and 2
    .venv/bin/python benchmarks/timing.py --cases misaligned:3 smooth:1.1 --repeats 5 --figure t.png

The README's "Where the time goes" table and ``docs/timing.png`` come from
``--cases swirl:none swirl:3 swirl:2 misaligned:3 smooth:1.1 --figure docs/timing.png``.
"""
from __future__ import annotations

import argparse
import sys
from typing import Any, Dict, List, Optional, Sequence, Tuple

from torchppm._json import dumps

if __package__:  # imported as benchmarks.timing
    from . import bound_cost as B
    from . import registration as R
    from ._device import check_device
    from ._machine import machine_info
else:  # run as a script: benchmarks/ is the first entry of sys.path
    import bound_cost as B
    import registration as R
    from _device import check_device
    from _machine import machine_info

__all__ = ["CASES", "parse_case", "run_cases", "main"]

#: the default cases: ``swirl`` unconstrained, at the default bound and where the bound binds
CASES: Tuple[str, ...] = ("swirl:none", "swirl:3", "swirl:2")


def parse_case(text: str) -> Tuple[str, Optional[float]]:
    """``"pair:K"`` -> ``(pair, K)``, a bundled pair and ``K`` a number or ``none`` (``None``)
    (:func:`benchmarks.bound_cost.parse_case`).

    >>> parse_case("swirl:none"), parse_case("smooth:1.1")
    (('swirl', None), ('smooth', 1.1))
    """
    return B.parse_case(text, R.PAIRS, none=True)


def run_cases(cases: Sequence[Tuple[str, Optional[float]]], repeats: int = 3, threads: Optional[int] = None,
              device: Optional[str] = None) -> List[Dict[str, Any]]:
    """One record per case (see the module doc), the cases alternating in each of ``repeats``
    rounds, torchppm on ``device`` (default the CPU) with ``threads`` torch threads (``None``:
    its own policy, :func:`torchppm._threads.choose_threads`)."""
    dev = {} if device is None else {"device": device}
    pairs = {p: R.load_pair(p) for p in {c[0] for c in cases}}
    runs: List[List[Any]] = [[] for _ in cases]
    for _ in range(repeats):
        for i, (pair, K) in enumerate(cases):
            fixed, moving, _gt, _ = pairs[pair]
            opts = dict(R.PAIR_OPTIONS.get(pair, {}).get("torchppm", {}))
            runs[i].append(R.run_torchppm(fixed, moving, multimodal=pair in R.MULTIMODAL, K=K, threads=threads,
                                          **opts, **dev))
    out = []
    for (pair, K), rs in zip(cases, runs):
        gt = pairs[pair][2]
        secs = [r.seconds for r in rs]
        med = sorted(rs, key=lambda r: r.seconds)[(len(rs) - 1) // 2]
        out.append({"bench": "timing", "pair": pair, "K": K, "repeats": repeats,
                    "threads": "auto" if threads is None else threads,
                    "seconds": round(med.seconds, 4), "seconds_runs": [round(s, 4) for s in secs],
                    "epe_mean_px": round(R.endpoint_error(med.displacement, gt, R.inside_mask(gt))["epe_mean_px"], 4),
                    "k_max": med.info.get("k_max"), "timing": med.info["timing"], "device": med.info["device"],
                    **machine_info()})
    return out


def _label(rec: Dict[str, Any]) -> str:
    """``"swirl K=2: 2.38 s"`` for a record of :func:`run_cases`."""
    K = "None" if rec["K"] is None else f"{rec['K']:g}"
    return f"{rec['pair']} K={K}: {rec['seconds']:.2f} s"


def main(argv: Optional[Sequence[str]] = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--cases", nargs="+", default=list(CASES), help="pair:K, K a number or none (default: %(default)s)")
    p.add_argument("--repeats", type=int, default=3, help="runs of each case (the median's breakdown; default 3)")
    p.add_argument("--threads", default="auto", help="torch threads, or auto: torchppm's policy (default)")
    p.add_argument("--figure", default=None, help="also draw the breakdowns as stacked bars (PNG; extra 'plot')")
    p.add_argument("--jsonl", default=None, help="also append the JSON lines to this file")
    p.add_argument("--device", default=None, help="torchppm's device, e.g. cuda (default: the CPU)")
    a = p.parse_args(argv)
    check_device(p, a.device)
    try:
        cases = [parse_case(c) for c in a.cases]
    except ValueError as exc:
        p.error(str(exc))
    threads = None if a.threads == "auto" else int(a.threads) if a.threads.isdigit() else 0
    if a.repeats < 1 or threads == 0:
        p.error(f"--repeats and --threads: must be >= 1 (--threads also auto), got {a.repeats} and {a.threads!r}")
    if a.figure is not None and not a.figure.lower().endswith(".png"):
        p.error(f"--figure: expected a .png path, got {a.figure!r}")
    R.warm_up(["torchppm"], a.device)
    recs = run_cases(cases, a.repeats, threads, a.device)
    lines = [dumps(r) for r in recs]
    print("\n".join(lines), flush=True)
    if a.jsonl is not None:
        with open(a.jsonl, "a", encoding="utf-8") as f:
            f.write("\n".join(lines) + "\n")
    if a.figure is not None:
        from torchppm.plotting import timing_figure

        timing_figure(a.figure, [r["timing"] for r in recs], [_label(r) for r in recs],
                      title=f"torchppm registration time by level ({a.threads} torch threads, median runs)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
