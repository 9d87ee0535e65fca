"""``torchppm certify MAP.pt``: re-certify a saved map."""
from __future__ import annotations

from typing import Any, Dict

from .common import EXIT_STATUS_HELP, CLIError, Outputs, exit_status, json_writer, load_map

__all__ = ["add_parsers", "cmd_certify"]


def cmd_certify(args) -> int:
    from .._checks import check_K, check_positive
    from ..certificate import certify_batch

    out = Outputs(inputs={"MAP": args.map})
    out.declare("--report", args.report, "json")
    try:
        check_K(args.K, "--K")
        if args.K_max is not None:
            check_K(args.K_max, "--K-max")
        if args.h is not None:
            check_positive(args.h, "--h")
    except ValueError as exc:
        raise CLIError(str(exc)) from exc
    pmap = load_map(args.map)
    kw: Dict[str, Any] = dict(K=args.K, kind=args.kind, method=args.method)
    if args.h is not None:
        kw["h"] = args.h
    try:
        # a bound to meet: a second, finer grid for a map whose first grid's bound misses it
        certs = certify_batch(pmap, pmap.domain, tight=args.K_max is not None, target=args.K_max, **kw)
    except (ValueError, TypeError) as exc:
        raise CLIError(str(exc)) from exc
    status = max(exit_status(c, args.K_max) for c in certs)
    d = certs[0].as_dict() if len(certs) == 1 else {"certificates": [c.as_dict() for c in certs]}
    if args.K_max is not None:
        d["K_max_requested"] = args.K_max
        d["meets_K_max"] = status == 0
    out.add(args.report, json_writer(d), "json")
    out.commit()
    for c in certs:   # a batch's summaries say which map they are
        print(c.summary())
    if args.K_max is not None:
        print(f"K_max {args.K_max:g}: {'met' if d['meets_K_max'] else 'NOT met'}")
    return status


def add_parsers(sub: Any) -> None:
    """Add ``certify`` to the sub-command set ``sub``."""
    p = sub.add_parser("certify", help="re-certify a saved map", epilog=EXIT_STATUS_HELP)
    p.add_argument("map")
    p.add_argument("--K", type=float, default=3.0, help="bound the collocation points were held to")
    p.add_argument("--K-max", type=float, default=None, dest="K_max",
                   help="required bound everywhere (a second, finer check grid where the first misses it)")
    p.add_argument("--kind", choices=["iso", "conf"], default="iso")
    p.add_argument("--method", choices=["local", "paper"], default="local")
    p.add_argument("--h", type=float, default=None, help="fill distance of the check grid (model units)")
    p.add_argument("--report")
    p.set_defaults(func=cmd_certify)

