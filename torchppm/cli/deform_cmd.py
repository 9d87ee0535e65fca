"""``torchppm deform IMAGE --handles h.json``: handle-based deformation (Algorithm 1)."""
from __future__ import annotations

import json
from typing import Any

import numpy as np
import torch

from .common import CLIError, Outputs, json_writer, progress, read

__all__ = ["add_parsers", "cmd_deform", "load_handles"]


# ---------------------------------------------------------------------- deform
def load_handles(path: str):
    try:
        with open(path) as fh:
            d = json.load(fh)
    except (OSError, json.JSONDecodeError) as exc:
        raise CLIError(f"handles: cannot read {path!r}: {exc}") from exc
    if not isinstance(d, dict):
        raise CLIError("handles: expected a JSON object with 'source' and 'target' lists of [x, y] pixels")
    src = d.get("source", d.get("src"))
    dst = d.get("target", d.get("dst"))
    fixed = d.get("fixed", [])
    try:
        src = np.asarray(src if src is not None else [], dtype=np.float64).reshape(-1, 2)
        dst = np.asarray(dst if dst is not None else [], dtype=np.float64).reshape(-1, 2)
        fixed = np.asarray(fixed, dtype=np.float64).reshape(-1, 2)
    except (TypeError, ValueError) as exc:
        raise CLIError(f"handles: malformed points in {path!r}: {exc}") from exc
    if src.shape != dst.shape:
        raise CLIError(f"handles: {len(src)} source points but {len(dst)} targets")
    src = np.concatenate([src, fixed])
    dst = np.concatenate([dst, fixed])
    if len(src) == 0:
        raise CLIError("handles: no handles given")
    if not (np.isfinite(src).all() and np.isfinite(dst).all()):
        raise CLIError("handles: non-finite coordinates")
    return src, dst


def cmd_deform(args) -> int:
    from ..bases import make_basis
    from ..deform import Deformer
    from ..domain import Domain
    from ..images import write_image
    from ..warp import deform_image

    img = read(args.image)
    C, H, W = img.shape
    mask = None
    if C in (2, 4):  # alpha channel defines the domain
        mask = img[-1] > 0.5
    dom = Domain.from_mask(mask) if mask is not None and not bool(mask.all()) else Domain.from_shape(H, W)
    src_px, dst_px = load_handles(args.handles)
    src = dom.pixel_to_model(torch.from_numpy(src_px))
    dst = dom.pixel_to_model(torch.from_numpy(dst_px))
    try:
        basis = make_basis(args.basis, dom, args.grid)
        d = Deformer(basis, K=args.K, kind=args.kind, energy=args.energy, lam=args.lam)
        bar = progress(None, "deform", args.quiet)
        pmap = d.solve(src, dst)
        if bar is not None:
            bar.update(len(d.reports))
            bar.close()
        cert = d.certify(K_max=args.K_max) if args.K_max else d.certify()
        out_img = deform_image(img, pmap)
    except ValueError as exc:
        raise CLIError(str(exc)) from exc
    report = {
        "image": args.image, "handles": args.handles, "basis": basis.describe(), "K": args.K, "kind": args.kind,
        "converged": bool(d.converged),
        "steps": [r.as_dict() for r in d.reports],
        "certificate": cert.as_dict(),
    }
    out = Outputs()
    out.add(args.out, lambda p: write_image(p, out_img[0] if out_img.ndim == 4 else out_img))
    out.add(args.report, json_writer(report))
    out.add(args.save_map, lambda p: pmap.save(p))
    if args.figure:
        from ..plotting import deformation_figure

        ap = d.active_points()
        active = dom.model_to_pixel(ap).cpu().numpy() if len(ap) else None
        out.add(args.figure, lambda p: deformation_figure(p, img, out_img, pmap, src_px, dst_px, kind=args.kind,
                                                         active_px=active, title=cert.summary().splitlines()[0]))
    out.commit()
    print(cert.summary())
    return 0



def add_parsers(sub: Any) -> None:
    """Add ``deform`` to the sub-command set ``sub``."""
    p = sub.add_parser("deform", help="handle-based deformation of an image (Algorithm 1)")
    p.add_argument("image")
    p.add_argument("--handles", required=True, help="JSON: {\"source\": [[x, y], ...], \"target\": [[x, y], ...]}")
    p.add_argument("--out", required=True)
    p.add_argument("--basis", choices=["bspline", "gaussian", "tps", "shape-aware"], default="bspline")
    p.add_argument("--grid", type=int, default=6)
    p.add_argument("--kind", choices=["iso", "conf"], default="iso")
    p.add_argument("--K", type=float, default=3.0)
    p.add_argument("--K-max", type=float, default=None, dest="K_max")
    p.add_argument("--energy", default="arap")
    p.add_argument("--lam", type=float, default=1e-2)
    p.add_argument("--report")
    p.add_argument("--figure")
    p.add_argument("--save-map", dest="save_map")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_deform)

