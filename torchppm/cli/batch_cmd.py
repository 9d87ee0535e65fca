"""``torchppm batch MANIFEST.csv --out DIR``: register every pair of a manifest
(:func:`torchppm.batch.register_many`) on a local process pool or a Dask cluster.

Exit status: 0 when every pair succeeded (``ok`` or ``skipped``), 1 when at least one pair
failed (its error is in ``DIR/summary.csv``), 2 for a user error before any work (bad manifest,
output folder that is a file or in use by another run, a scheduler that does not answer), 130
when interrupted (the pairs finished so far are kept; run again to resume).
"""
from __future__ import annotations

import argparse
import sys
from typing import Any, Dict, List

from .common import CLIError, add_reg_options
from ..batch.backends import START_METHODS

__all__ = ["add_parsers", "cmd_batch"]

#: dests of the shared registration options (filled by add_parsers)
_REG_DESTS: List[str] = []


def _register_options(args: argparse.Namespace) -> Dict[str, Any]:
    """The shared registration options that are arguments of the installed ``register``."""
    from ..batch.manifest import register_arguments

    known = set(register_arguments())
    return {d: getattr(args, d) for d in _REG_DESTS if d in known and getattr(args, d, None) is not None}


def cmd_batch(args: argparse.Namespace) -> int:
    from ..batch import register_many
    from ..batch.backends import connect

    if args.workers is not None and args.workers < 1:
        raise CLIError("--workers must be >= 1")
    options = _register_options(args)
    client = None
    try:
        try:
            if args.scheduler is not None:
                client = connect(args.scheduler, args.workers, timeout=args.timeout, start_method=args.start_method)
            summary = register_many(args.manifest, args.out, workers=args.workers, client=client,
                                    resume=args.resume, progress=not args.quiet,
                                    start_method=args.start_method, **options)
        except (ValueError, TypeError, RuntimeError, ImportError, OSError) as exc:
            raise CLIError(str(exc).splitlines()[0]) from exc
        except KeyboardInterrupt:
            print(f"torchppm batch: interrupted; finished pairs are kept in {args.out} "
                  "(run again to resume)", file=sys.stderr)
            return 130
    finally:
        if client is not None:
            cluster = getattr(client, "cluster", None) if args.scheduler == "local" else None
            client.close()
            if cluster is not None:
                cluster.close()
    print(summary.line())
    return 1 if summary.failed else 0


def add_parsers(sub: Any) -> None:
    """Add ``batch`` to the sub-command set ``sub``."""
    p = sub.add_parser("batch", help="register every pair of a manifest CSV (process pool or Dask cluster)",
                       description="Register every pair of MANIFEST (CSV: id, fixed, moving[, fixed_mask, "
                       "moving_mask, landmarks, ground_truth]; relative paths resolve against its folder). "
                       "Writes DIR/<id>/{report.json,displacement.npy,map.pt} per pair and DIR/summary.csv, "
                       "DIR/summary.jsonl. Exit status: 0 all pairs ok, 1 some pair failed, 2 user error.")
    p.add_argument("manifest")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--workers", type=int, default=None,
                   help="local worker processes (default: the CPU count; 1 runs in-process)")
    p.add_argument("--scheduler", default=None,
                   help="'local' (a dask LocalCluster of --workers processes) or a Dask scheduler address "
                        "tcp://host:8786 (needs torchppm[distributed])")
    p.add_argument("--timeout", type=float, default=10.0, help="seconds to wait for a scheduler address")
    p.add_argument("--resume", action=argparse.BooleanOptionalAction, default=True,
                   help="skip pairs whose outputs are complete (default); --no-resume redoes every pair")
    p.add_argument("--start-method", default="auto", choices=START_METHODS,
                   help="how the local pool (and --scheduler local) starts its workers: auto (default) "
                        "forks this process when the pairs run on one CPU thread, else spawns")
    before = {a.dest for a in p._actions}
    add_reg_options(p)
    _REG_DESTS[:] = [a.dest for a in p._actions if a.dest not in before and a.dest != "quiet"]
    p.set_defaults(func=cmd_batch)
