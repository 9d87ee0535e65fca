"""``torchppm qc FIELD``: folds and det J statistics of a displacement field from any tool."""
from __future__ import annotations

import os
from typing import Any

from .._json import dumps
from .common import CLIError, Outputs, json_writer

__all__ = ["add_parsers", "cmd_qc"]


def cmd_qc(args) -> int:
    from ..qc import jacobian_determinant, load_field, qc_report

    out = Outputs(inputs={"FIELD": args.field})
    out.declare("--report", args.report, "json")
    out.declare("--figure", args.figure, "figure")
    try:
        field = load_field(args.field, layout=args.layout)
        rep = qc_report(field)
    except (ValueError, OSError) as exc:
        raise CLIError(str(exc)) from exc
    out.add(args.report, json_writer(rep.as_dict()), "json")
    if args.figure:
        from ..plotting import qc_figure

        det = jacobian_determinant(field).cpu().numpy()
        out.add(args.figure, lambda p: qc_figure(p, det, title=os.path.basename(args.field)), "figure")
    out.commit()
    print(dumps(rep.as_dict(), indent=2))
    return 0



def add_parsers(sub: Any) -> None:
    """Add ``qc`` to the sub-command set ``sub``."""
    p = sub.add_parser("qc", help="folds and det J statistics of a displacement field from any tool",
                       epilog="exit status: 0 the statistics were computed (folds or not), 2 error (one-line "
                              "message on stderr, no output written, existing files untouched)")
    p.add_argument("field", help=".npy displacement in pixels, (H, W, 2) in (x, y) order")
    p.add_argument("--layout", choices=["hw2", "2hw"], default="hw2")
    p.add_argument("--report")
    p.add_argument("--figure")
    p.set_defaults(func=cmd_qc)
