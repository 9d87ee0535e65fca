"""``torchppm deform IMAGE --handles h.json``: handle-based deformation (Algorithm 1)."""
from __future__ import annotations

import json
from typing import Any, List, Tuple

import numpy as np
import torch

from .._checks import check_number
from .common import EXIT_STATUS_HELP, CLIError, Outputs, exit_status, json_writer, progress, read

__all__ = ["add_parsers", "cmd_deform", "load_handles"]


# ---------------------------------------------------------------------- deform
def _points(d: dict, keys, path: str) -> Tuple[str, np.ndarray]:
    """The first of ``keys`` in ``d`` and its ``(N, 2)`` pixel points (absent or ``null``: none)."""
    key = next((k for k in keys if d.get(k) is not None), keys[0])
    value = d.get(key)
    if value is None:
        return key, np.zeros((0, 2))
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise CLIError(f"handles: {key!r} in {path!r} must be a list of [x, y] pixel pairs ({exc})") from exc
    if arr.size == 0:
        return key, np.zeros((0, 2))
    if arr.ndim == 1 and arr.shape[0] == 2:
        arr = arr[None]
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise CLIError(f"handles: {key!r} in {path!r} must be a list of [x, y] pixel pairs, "
                       f"got an array of shape {arr.shape}")
    return key, arr


def load_handles(path: str) -> Tuple[np.ndarray, np.ndarray, List[str]]:
    """``(source, target, names)`` of a handles file: pixel points ``(L, 2)`` (``fixed`` points
    appended to both) and each handle's name in the file (``"source[0]"``, ``"fixed[1]"`` ...);
    a user error for anything else.

    >>> import os, tempfile
    >>> p = os.path.join(tempfile.mkdtemp(), "h.json")
    >>> _ = open(p, "w").write('{"source": [[3, 4]], "target": [[5, 4]], "fixed": [[1, 1]]}')
    >>> s, t, names = load_handles(p); s.tolist(), names
    ([[3.0, 4.0], [1.0, 1.0]], ['source[0]', 'fixed[0]'])
    """
    try:
        with open(path, encoding="utf-8") as fh:
            d = json.load(fh)
    except (OSError, ValueError) as exc:
        raise CLIError(f"handles: cannot read {path!r}: {getattr(exc, 'strerror', None) or exc}") from exc
    if not isinstance(d, dict):
        raise CLIError("handles: expected a JSON object with 'source' and 'target' lists of [x, y] pixels")
    skey, src = _points(d, ("source", "src"), path)
    _, dst = _points(d, ("target", "dst"), path)
    fkey, fixed = _points(d, ("fixed",), path)
    if src.shape != dst.shape:
        raise CLIError(f"handles: {len(src)} source points but {len(dst)} targets")
    names = [f"{skey}[{i}]" for i in range(len(src))] + [f"{fkey}[{i}]" for i in range(len(fixed))]
    src = np.concatenate([src, fixed])
    dst = np.concatenate([dst, fixed])
    if len(src) == 0:
        raise CLIError("handles: no handles given")
    if not (np.isfinite(src).all() and np.isfinite(dst).all()):
        raise CLIError("handles: non-finite coordinates")
    return src, dst, names


def _check_inside(dom: Any, src_px: np.ndarray, names: List[str], path: str, masked: bool) -> None:
    """A user error naming the handles (as the file does, in pixels) outside the domain ``dom``."""
    inside = dom.contains(dom.pixel_to_model(torch.from_numpy(src_px))).tolist()
    bad = [f"{n} ({x:g}, {y:g})" for n, (x, y), ok in zip(names, src_px.tolist(), inside) if not ok]
    if bad:
        W, H = dom.width, dom.height
        where = "the opaque part of the image (alpha > 0.5)" if masked else f"the {W} x {H} pixel image"
        verb = "lies" if len(bad) == 1 else "lie"
        raise CLIError(f"handles: {', '.join(bad)} in {path!r} {verb} outside {where} (pixel coordinates x, y)")


def cmd_deform(args) -> int:
    from .._checks import check_K
    from ..bases import make_basis
    from ..deform import Deformer
    from ..domain import Domain
    from ..images import display_range, write_image
    from ..registration.schedule import check_grid_fits
    from ..warp import deform_image

    out = Outputs(inputs={"IMAGE": args.image, "--handles": args.handles})
    for label, path, kind in (("--out", args.out, "image"), ("--report", args.report, "json"),
                              ("--figure", args.figure, "figure"), ("--save-map", args.save_map, "map")):
        out.declare(label, path, kind)
    try:
        check_K(args.K, "--K")
        if args.K_max is not None:
            check_K(args.K_max, "--K-max")
        check_number(args.lam, "--lam", lo=0.0)
    except ValueError as exc:
        raise CLIError(str(exc)) from exc
    img = read(args.image)
    C, H, W = img.shape
    mask = None
    if C in (2, 4):  # alpha channel defines the domain
        mask = img[-1] > 0.5
        if not bool(mask.any()):
            raise CLIError(f"image: {args.image!r} has no opaque pixel (alpha > 0.5): the shape is empty")
    try:
        check_grid_fits(args.grid, H, W, "--grid")
    except ValueError as exc:
        raise CLIError(str(exc)) from exc
    masked = mask is not None and not bool(mask.all())
    dom = Domain.from_mask(mask) if masked else Domain.from_shape(H, W)
    src_px, dst_px, names = load_handles(args.handles)
    _check_inside(dom, src_px, names, args.handles, masked)
    try:
        src = dom.pixel_to_model(torch.from_numpy(src_px))
        dst = dom.pixel_to_model(torch.from_numpy(dst_px))
        basis = make_basis(args.basis, dom, args.grid)
        d = Deformer(basis, K=args.K, kind=args.kind, energy=args.energy, lam=args.lam)
        bar = progress(None, "deform", args.quiet)
        pmap = d.solve(src, dst)
        if bar is not None:
            bar.update(len(d.reports))
            bar.close()
        if not any(r.ok for r in d.reports):
            raise CLIError(f"deform: the solver failed at every step (status {d.reports[-1].status!r}); "
                           "no deformation was computed")
        cert = d.certify(K_max=args.K_max) if args.K_max is not None else d.certify()
        out_img = deform_image(img, pmap)
    except (ValueError, TypeError) as exc:
        raise CLIError(str(exc)) from exc
    report = {
        "image": args.image, "handles": args.handles, "basis": basis.describe(), "K": args.K, "kind": args.kind,
        "converged": bool(d.converged),
        "steps": [r.as_dict() for r in d.reports],
        "certificate": cert.as_dict(),
    }
    shown = display_range(img)  # the deformed image on the input's intensity scale
    out.add(args.out, lambda p: write_image(p, out_img[0] if out_img.ndim == 4 else out_img, value_range=shown),
            "image")
    out.add(args.report, json_writer(report), "json")
    out.add(args.save_map, lambda p: pmap.save(p), "map")
    if args.figure:
        from ..plotting import deformation_figure

        ap = d.active_points()
        active = dom.model_to_pixel(ap).cpu().numpy() if len(ap) else None
        out.add(args.figure, lambda p: deformation_figure(p, img, out_img, pmap, src_px, dst_px, kind=args.kind,
                                                         active_px=active, title=cert.summary().splitlines()[0]),
                "figure")
    out.commit()
    print(cert.summary())
    if not d.converged:
        print("deformation: NOT converged (no map of this run satisfies D <= K on all collocation points)")
    if args.K_max is not None:
        print(f"K_max {args.K_max:g}: {'met' if cert.certified and cert.k_max <= args.K_max else 'NOT met'}")
    return exit_status(cert, args.K_max)



def add_parsers(sub: Any) -> None:
    """Add ``deform`` to the sub-command set ``sub``."""
    p = sub.add_parser("deform", help="handle-based deformation of an image (Algorithm 1)", epilog=EXIT_STATUS_HELP)
    p.add_argument("image")
    p.add_argument("--handles", required=True, help="JSON: {\"source\": [[x, y], ...], \"target\": [[x, y], ...]}")
    p.add_argument("--out", required=True)
    p.add_argument("--basis", choices=["bspline", "gaussian", "tps", "shape-aware"], default="bspline")
    p.add_argument("--grid", type=int, default=6)
    p.add_argument("--kind", choices=["iso", "conf"], default="iso")
    p.add_argument("--K", type=float, default=3.0)
    p.add_argument("--K-max", type=float, default=None, dest="K_max",
                   help="required bound everywhere (>= 1; strategy 3 of Sec. 4 re-solves to meet it)")
    p.add_argument("--energy", default="arap")
    p.add_argument("--lam", type=float, default=1e-2)
    p.add_argument("--report")
    p.add_argument("--figure")
    p.add_argument("--save-map", dest="save_map")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_deform)

