"""``torchppm certify MAP.pt``: re-certify a saved map."""
from __future__ import annotations

from typing import Any, Dict

from .common import CLIError, Outputs, json_writer

__all__ = ["add_parsers", "cmd_certify"]


def cmd_certify(args) -> int:
    from ..certificate import certify
    from ..mapping import PlanarMap

    try:
        pmap = PlanarMap.load(args.map)
    except ValueError as exc:
        raise CLIError(str(exc)) from exc
    kw: Dict[str, Any] = dict(K=args.K, kind=args.kind, method=args.method)
    if args.h is not None:
        kw["h"] = args.h
    try:
        cert = certify(pmap, pmap.domain, **kw)
    except ValueError as exc:
        raise CLIError(str(exc)) from exc
    d = cert.as_dict()
    if args.K_max is not None:
        d["K_max_requested"] = args.K_max
        d["meets_K_max"] = bool(cert.k_max is not None and cert.k_max <= args.K_max)
    out = Outputs()
    out.add(args.report, json_writer(d))
    out.commit()
    print(cert.summary())
    if args.K_max is not None:
        print(f"K_max {args.K_max:g}: {'met' if d['meets_K_max'] else 'NOT met'}")
        return 0 if d["meets_K_max"] else 1
    return 0 if cert.k_max is not None else 1



def add_parsers(sub: Any) -> None:
    """Add ``certify`` to the sub-command set ``sub``."""
    p = sub.add_parser("certify", help="re-certify a saved map")
    p.add_argument("map")
    p.add_argument("--K", type=float, default=3.0, help="bound the collocation points were held to")
    p.add_argument("--K-max", type=float, default=None, dest="K_max", help="required bound everywhere")
    p.add_argument("--kind", choices=["iso", "conf"], default="iso")
    p.add_argument("--method", choices=["local", "paper"], default="local")
    p.add_argument("--h", type=float, default=None, help="fill distance of the check grid (model units)")
    p.add_argument("--report")
    p.set_defaults(func=cmd_certify)

