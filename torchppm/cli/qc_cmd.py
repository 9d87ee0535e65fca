"""``torchppm qc FIELD``: folds, det J and distortion statistics of a displacement field from any tool.

Distortions are measured in physical units when the pixel spacing is known: an ITK field file
carries it, a ``.npy`` field takes ``--spacing SX SY`` (default: unit spacing, the pixel frame).
"""
from __future__ import annotations

import os
import sys
from typing import Any, Optional, Tuple

from .._json import dumps
from .common import CLIError, Outputs, json_writer

__all__ = ["add_parsers", "cmd_qc"]


def _spacing(given: Optional[Tuple[float, float]], meta: Any, field_path: str) -> Tuple[float, float]:
    """The ``(sx, sy)`` of the statistics: the ITK file's (``meta``), else ``--spacing``, else ``(1, 1)``."""
    if meta is None:
        return (1.0, 1.0) if given is None else tuple(given)
    if given is not None and tuple(given) != tuple(meta.spacing):
        raise CLIError(f"--spacing: {os.path.basename(field_path)} is an ITK field with spacing "
                       f"{tuple(meta.spacing)}; omit --spacing (it is for .npy fields)")
    if not _orthonormal(meta.direction):
        print(f"torchppm qc: note: {os.path.basename(field_path)} has non-orthonormal direction cosines "
              f"{tuple(meta.direction)}; distortions use the spacing only", file=sys.stderr)
    return tuple(meta.spacing)


def _orthonormal(direction: Tuple[float, ...], tol: float = 1e-6) -> bool:
    """Whether the row-major 2x2 ``direction`` is a rotation or reflection (then it changes no distortion)."""
    a, b, c, d = direction
    return abs(a * a + c * c - 1) <= tol and abs(b * b + d * d - 1) <= tol and abs(a * b + c * d) <= tol


def cmd_qc(args) -> int:
    from ..domain import check_spacing
    from ..qc import jacobian_determinant, load_field, qc_report

    out = Outputs(inputs={"FIELD": args.field})
    out.declare("--report", args.report, "json")
    out.declare("--figure", args.figure, "figure")
    try:
        given = None if args.spacing is None else check_spacing(args.spacing, "--spacing")
        field, info = load_field(args.field, layout=args.layout, with_info=True)
        rep = qc_report(field, spacing=_spacing(given, info["meta"], args.field))
    except (ValueError, TypeError, OSError, ImportError) as exc:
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

    p = sub.add_parser("qc", help="folds, det J and distortion statistics of a displacement field from any tool",
                       epilog="exit status: 0 the statistics were computed (folds or not), 2 error (one-line "
                              "message on stderr, no output written, existing files untouched)")
    p.add_argument("field", help="displacement field: .npy in pixels (see --layout), or an ITK displacement "
                                 "field (.nii, .nii.gz, .mha, .mhd, .nrrd; physical units, needs SimpleITK)")
    p.add_argument("--layout", choices=list(LAYOUTS) + ["hw2", "2hw"], default=None,
                   help="layout of a .npy field: hw2-xy (H, W, 2) in (x, y) order as torchppm writes it, "
                        "hw2-yx, 2hw-xy (2, H, W), 2hw-yx (MONAI / voxelmorph: channel 0 = rows); an optional "
                        "leading batch axis; hw2 / 2hw mean the -xy ones. Default: from the shape, (x, y) "
                        "order (a shape that fits both, e.g. (2, H, 2), needs --layout)")
    p.add_argument("--spacing", nargs=2, type=float, metavar=("SX", "SY"), default=None,
                   help="physical size of a pixel of a .npy field along x (columns) and y (rows), > 0: the "
                        "distortions are then physical (det J and folds do not change). Default 1 1 (pixels); "
                        "an ITK field's own spacing is always used")
    p.add_argument("--report")
    p.add_argument("--figure")
    p.set_defaults(func=cmd_qc)
