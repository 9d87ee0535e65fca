"""``torchppm transform-points MAP.pt POINTS.csv``: landmarks through a saved map (or its inverse).

The CSV has a header with columns ``x`` and ``y`` (any case; other columns are kept as they
are); coordinates are those of :func:`torchppm.transforms.transform_points`: ``--units
physical`` (the default) gives ITK physical points (``origin + direction (index * spacing)``,
as ITK-SNAP and SimpleITK's ``TransformIndexToPhysicalPoint`` give them) for maps saved by
``torchppm register --save-map``, which keep the images' geometry (pixels for PNG and TIFF
images; the domain's spacing for maps saved without it); ``--units pixel`` for pixels.
"""
from __future__ import annotations

import csv
import io
import math
import sys
from typing import Any, List, Tuple

from .common import CLIError, Outputs, load_map

__all__ = ["add_parsers", "cmd_transform_points", "read_points_csv"]

_HELP_STATUS = ("exit status: 0 every point was mapped, 1 some points have no inverse (written as nan), "
                "2 error (one-line message on stderr, no output written, existing files untouched)")


def read_points_csv(path: str, label: str = "POINTS") -> Tuple[List[str], List[List[str]], int, int, List[List[float]]]:
    """``(header, rows, ix, iy, points)`` of a CSV with ``x`` and ``y`` columns; a
    :class:`CLIError` naming the file, row and column for anything else (NaN included).

    >>> import os, tempfile
    >>> p = os.path.join(tempfile.mkdtemp(), "p.csv"); _ = open(p, "w").write("id,X,y\\na,1,2.5\\n")
    >>> read_points_csv(p)[2:]
    (1, 2, [[1.0, 2.5]])
    """
    try:
        with open(path, newline="", encoding="utf-8") as fh:
            rows = [r for r in csv.reader(fh) if any(c.strip() for c in r)]
    except (OSError, UnicodeDecodeError) as exc:
        raise CLIError(f"{label}: cannot read {path!r}: {getattr(exc, 'strerror', None) or exc}") from exc
    if not rows:
        raise CLIError(f"{label}: {path!r} is empty (expected a header with columns x, y)")
    header = [c.strip() for c in rows[0]]
    low = [c.lower() for c in header]
    if "x" not in low or "y" not in low:
        raise CLIError(f"{label}: the header of {path!r} needs columns x and y, got {header}")
    ix, iy = low.index("x"), low.index("y")
    pts = []
    for n, r in enumerate(rows[1:], start=2):
        if len(r) != len(header):
            raise CLIError(f"{label}: {path!r} row {n}: {len(r)} fields, the header has {len(header)}")
        vals = []
        for col, i in (("x", ix), ("y", iy)):
            try:
                v = float(r[i])
            except ValueError:
                raise CLIError(f"{label}: {path!r} row {n}: {col}={r[i]!r} is not a number") from None
            if not math.isfinite(v):
                raise CLIError(f"{label}: {path!r} row {n}: {col}={r[i]!r} is not finite")
            vals.append(v)
        pts.append(vals)
    if not pts:
        raise CLIError(f"{label}: {path!r} has no points")
    return header, [list(r) for r in rows[1:]], ix, iy, pts


def _csv_text(header: List[str], rows: List[List[str]], ix: int, iy: int, out_pts: Any) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    for r, (x, y) in zip(rows, out_pts):
        r = list(r)
        r[ix], r[iy] = repr(float(x)), repr(float(y))
        w.writerow(r)
    return buf.getvalue()


def cmd_transform_points(args) -> int:
    from ..transforms import transform_points

    out = Outputs(inputs={"MAP": args.map, "POINTS": args.points})
    out.declare("--out", args.out, (".csv",))
    header, rows, ix, iy, pts = read_points_csv(args.points)
    pmap = load_map(args.map)
    if pmap.batch_size != 1:
        raise CLIError(f"MAP: {args.map!r} holds {pmap.batch_size} maps; transform-points takes one")
    try:
        res = transform_points(pmap, pts, inverse=args.inverse, units=args.units).detach().cpu()
    except (ValueError, TypeError) as exc:
        raise CLIError(str(exc)) from exc
    text = _csv_text(header, rows, ix, iy, res.tolist())
    missing = int(res.isnan().any(-1).sum())
    if args.out:
        def w(p: str) -> None:
            with open(p, "w", encoding="utf-8", newline="") as fh:
                fh.write(text)
        out.add(args.out, w)
        out.commit()
    else:
        sys.stdout.write(text)
    if missing:
        print(f"torchppm transform-points: {missing} of {len(pts)} points have no inverse (outside f(domain)); "
              f"written as nan", file=sys.stderr)
    return 1 if missing else 0


def add_parsers(sub: Any) -> None:
    """Add ``transform-points`` to the sub-command set ``sub``."""
    p = sub.add_parser("transform-points", help="map landmarks (CSV x,y) from the fixed to the moving image "
                                                 "through a saved map, or back with --inverse",
                       epilog=_HELP_STATUS)
    p.add_argument("map", help="map saved by 'torchppm register --save-map' (.pt)")
    p.add_argument("points", help="CSV with a header holding columns x, y (other columns are kept)")
    p.add_argument("--inverse", action="store_true",
                   help="moving -> fixed through the Newton inverse of the map")
    p.add_argument("--units", choices=["physical", "pixel"], default="physical",
                   help="coordinates: physical (the default: ITK physical points of the images the map was "
                        "registered on, origin + direction (index * spacing); pixels for PNG/TIFF images) or pixel")
    p.add_argument("--out", help="output CSV (default: standard output)")
    p.set_defaults(func=cmd_transform_points)
