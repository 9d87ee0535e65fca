"""``torchppm qc FIELD``: folds and det J statistics of a displacement field from any tool."""
from __future__ import annotations

import os
import sys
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
        field, info = load_field(args.field, layout=args.layout, with_info=True)
        rep = qc_report(field)
    except (ValueError, OSError, ImportError) as exc:
        raise CLIError(str(exc)) from exc
    if info["guessed"]:
        print(f"torchppm qc: note: {os.path.basename(args.field)} of shape {tuple(field.shape)} read as "
              f"--layout {info['layout']} (components in (x, y) order); pass --layout "
              f"{info['layout'][:3]}-yx if component 0 is the row (y) displacement (MONAI, voxelmorph)",
              file=sys.stderr)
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
    from ..qc import LAYOUTS

    p = sub.add_parser("qc", help="folds and det J statistics of a displacement field from any tool",
                       epilog="exit status: 0 the statistics were computed (folds or not), 2 error (one-line "
                              "message on stderr, no output written, existing files untouched)")
    p.add_argument("field", help="displacement field: .npy in pixels (see --layout), or an ITK displacement "
                                 "field (.nii, .nii.gz, .mha, .mhd, .nrrd; physical units, needs SimpleITK)")
    p.add_argument("--layout", choices=list(LAYOUTS) + ["hw2", "2hw"], default=None,
                   help="layout of a .npy field: hw2-xy (H, W, 2) in (x, y) order as torchppm writes it, "
                        "hw2-yx, 2hw-xy (2, H, W), 2hw-yx (MONAI / voxelmorph: channel 0 = rows); an optional "
                        "leading batch axis; hw2 / 2hw mean the -xy ones. Default: from the shape, (x, y) "
                        "order (a shape that fits both, e.g. (2, H, 2), needs --layout)")
    p.add_argument("--report")
    p.add_argument("--figure")
    p.set_defaults(func=cmd_qc)
