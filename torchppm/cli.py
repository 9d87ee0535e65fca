"""The ``torchppm`` command: ``demo``, ``register``, ``deform``, ``certify``, ``qc``.

Every sub-command computes everything first and writes its outputs last, through
temporary files renamed into place; on an error nothing partial is left behind.
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import tempfile
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Sequence

import numpy as np
import torch

from ._json import dumps

__all__ = ["main", "build_parser"]

log = logging.getLogger("torchppm")


class CLIError(Exception):
    """A user error: printed without a traceback, exit status 2."""


# ---------------------------------------------------------------------- output helpers
class _Outputs:
    """Collects output files and commits them together (atomic per file, all or nothing)."""

    def __init__(self) -> None:
        self._items: List[tuple] = []

    def add(self, path: Optional[str], writer: Callable[[str], None]) -> None:
        if path:
            self._items.append((path, writer))

    def commit(self) -> List[str]:
        written: List[str] = []
        try:
            for path, writer in self._items:
                d = os.path.dirname(os.path.abspath(path))
                os.makedirs(d, exist_ok=True)
                suffix = "".join(Path(path).suffixes[-1:])
                fd, tmp = tempfile.mkstemp(dir=d, prefix=".tmp-", suffix=suffix)
                os.close(fd)
                try:
                    writer(tmp)
                    os.replace(tmp, path)
                finally:
                    if os.path.exists(tmp):
                        os.remove(tmp)
                written.append(path)
        except Exception:
            for p in written:
                try:
                    os.remove(p)
                except OSError:
                    pass
            raise
        return written


def _json_writer(obj: Any) -> Callable[[str], None]:
    """Writer of ``obj`` as strict JSON (:func:`torchppm._json.dumps`: non-finite -> ``null``)."""
    def w(path: str) -> None:
        with open(path, "w", encoding="utf-8") as fh:
            fh.write(dumps(obj, indent=2) + "\n")
    return w


def _read(path: str):
    from .images import read_image

    try:
        return read_image(path)
    except ValueError as exc:
        raise CLIError(str(exc)) from exc


def _progress(total: Optional[int], desc: str, quiet: bool):
    if quiet:
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="it", leave=False, file=sys.stderr)


# ---------------------------------------------------------------------- register
def _registration(fixed, moving, args, desc: str):
    from .register import Registration

    bar = _progress(None, desc, args.quiet)

    def cb(rec: Dict[str, Any]) -> None:
        if bar is not None:
            bar.update(1)
            bar.set_postfix(level=rec["level"], loss=f"{rec['loss'][0]:.4f}")

    try:
        reg = Registration(fixed, moving, metric=args.metric, K=args.K, kind=args.kind, basis=args.basis,
                           grid=args.grid, levels=args.levels, max_iter=args.max_iter, callback=cb)
        res = reg.run()
    except ValueError as exc:
        raise CLIError(str(exc)) from exc
    finally:
        if bar is not None:
            bar.close()
    return res


def _register_outputs(out: _Outputs, res, fixed, moving, warped_path, report_path, figure_path, field_path,
                      map_path, extra: Optional[Dict[str, Any]] = None) -> None:
    from .images import write_image

    w = res.warped[0]
    out.add(warped_path, lambda p: write_image(p, w))
    rep = res.report()
    if extra:
        rep.update(extra)
    out.add(report_path, _json_writer(rep))
    disp = res.displacement[0].detach().cpu().numpy().astype(np.float32)
    out.add(field_path, lambda p: _save_npy(p, disp))
    out.add(map_path, lambda p: res.map.save(p))
    if figure_path:
        from .plotting import registration_figure

        c = res.certificate
        title = (f"K={c.K:g} {c.kind}: k_max={c.k_max if c.k_max is None else round(c.k_max, 3)}, "
                 f"locally injective={c.locally_injective}, globally injective={c.globally_injective}")
        out.add(figure_path, lambda p: registration_figure(p, fixed, moving, res.warped, res.map, title=title))


def _save_npy(path: str, arr: np.ndarray) -> None:
    """``np.save`` to exactly ``path`` (a path argument would get ``.npy`` appended)."""
    with open(path, "wb") as fh:
        np.save(fh, arr)


def cmd_register(args) -> int:
    fixed, moving = _read(args.fixed), _read(args.moving)
    if fixed.shape[0] != moving.shape[0]:
        # mixed grey / colour inputs: register on grey
        fixed, moving = fixed.mean(0, keepdim=True), moving.mean(0, keepdim=True)
    res = _registration(fixed, moving, args, "register")
    out = _Outputs()
    _register_outputs(out, res, fixed, moving, args.out, args.report, args.figure, args.field, args.save_map)
    out.commit()
    _print_cert(res.certificate, res.qc, res.seconds)
    return 0


def _print_cert(cert, qc=None, seconds=None) -> None:
    msg = cert.summary()
    if qc is not None:
        msg += f"\nQC: folds={qc.folds} min det J={qc.min_det:.4f}"
    if seconds is not None:
        msg += f"\ntime: {seconds:.2f} s"
    print(msg)


# ---------------------------------------------------------------------- demo
def _data_dir(explicit: Optional[str]) -> Path:
    cands = [Path(explicit)] if explicit else [Path.cwd() / "data", Path(__file__).resolve().parents[1] / "data"]
    for c in cands:
        if (c / "swirl" / "fixed.png").is_file():
            return c
    raise CLIError("demo: bundled data not found; pass --data DIR (the repository's data/ folder)")


def cmd_demo(args) -> int:
    from .qc import qc_report

    data = _data_dir(args.data)
    pair = data / args.pair
    if not (pair / "fixed.png").is_file():
        raise CLIError(f"demo: no pair {args.pair!r} in {data}")
    fixed, moving = _read(str(pair / "fixed.png")), _read(str(pair / "moving.png"))
    res = _registration(fixed, moving, args, f"demo ({args.pair})")
    extra: Dict[str, Any] = {"pair": args.pair}
    gt_path = pair / "displacement.npy"
    if gt_path.is_file():
        gt = np.load(gt_path).astype(np.float64)
        est = res.displacement[0].detach().cpu().numpy()
        epe = np.linalg.norm(est - gt, axis=-1)
        extra["end_point_error_px"] = {"mean": float(epe.mean()), "median": float(np.median(epe)),
                                       "p95": float(np.percentile(epe, 95)), "max": float(epe.max())}
        extra["ground_truth_qc"] = qc_report(torch.from_numpy(gt)).as_dict()
    o = Path(args.out)
    out = _Outputs()
    _register_outputs(out, res, fixed, moving, str(o / "warped.png"), str(o / "report.json"),
                      str(o / "registration.png"), str(o / "displacement.npy"), str(o / "map.pt"), extra)
    from .plotting import certificate_figure

    out.add(str(o / "certificate.png"), lambda p: certificate_figure(p, res.map, kind=args.kind, image=moving,
                                                                     title=res.certificate.summary().splitlines()[0]))
    written = out.commit()
    _print_cert(res.certificate, res.qc, res.seconds)
    if "end_point_error_px" in extra:
        print(f"mean end-point error vs ground truth: {extra['end_point_error_px']['mean']:.3f} px")
    print("wrote: " + ", ".join(written))
    return 0


# ---------------------------------------------------------------------- qc
def cmd_qc(args) -> int:
    from .qc import jacobian_determinant, load_field, qc_report

    try:
        field = load_field(args.field, layout=args.layout)
    except (ValueError, FileNotFoundError) as exc:
        raise CLIError(str(exc)) from exc
    rep = qc_report(field)
    out = _Outputs()
    out.add(args.report, _json_writer(rep.as_dict()))
    if args.figure:
        from .plotting import qc_figure

        det = jacobian_determinant(field).cpu().numpy()
        out.add(args.figure, lambda p: qc_figure(p, det, title=os.path.basename(args.field)))
    out.commit()
    print(dumps(rep.as_dict(), indent=2))
    return 0


# ---------------------------------------------------------------------- certify
def cmd_certify(args) -> int:
    from .certificate import certify
    from .mapping import PlanarMap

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
    out = _Outputs()
    out.add(args.report, _json_writer(d))
    out.commit()
    print(cert.summary())
    if args.K_max is not None:
        print(f"K_max {args.K_max:g}: {'met' if d['meets_K_max'] else 'NOT met'}")
        return 0 if d["meets_K_max"] else 1
    return 0 if cert.k_max is not None else 1


# ---------------------------------------------------------------------- deform
def _load_handles(path: str):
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
    from .bases import make_basis
    from .deform import Deformer
    from .domain import Domain
    from .images import write_image
    from .warp import deform_image

    img = _read(args.image)
    C, H, W = img.shape
    mask = None
    if C in (2, 4):  # alpha channel defines the domain
        mask = img[-1] > 0.5
    dom = Domain.from_mask(mask) if mask is not None and not bool(mask.all()) else Domain.from_shape(H, W)
    src_px, dst_px = _load_handles(args.handles)
    src = dom.pixel_to_model(torch.from_numpy(src_px))
    dst = dom.pixel_to_model(torch.from_numpy(dst_px))
    try:
        basis = make_basis(args.basis, dom, args.grid)
        d = Deformer(basis, K=args.K, kind=args.kind, energy=args.energy, lam=args.lam)
        bar = _progress(None, "deform", args.quiet)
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
    out = _Outputs()
    out.add(args.out, lambda p: write_image(p, out_img[0] if out_img.ndim == 4 else out_img))
    out.add(args.report, _json_writer(report))
    out.add(args.save_map, lambda p: pmap.save(p))
    if args.figure:
        from .plotting import deformation_figure

        ap = d.active_points()
        active = dom.model_to_pixel(ap).cpu().numpy() if len(ap) else None
        out.add(args.figure, lambda p: deformation_figure(p, img, out_img, pmap, src_px, dst_px, kind=args.kind,
                                                         active_px=active, title=cert.summary().splitlines()[0]))
    out.commit()
    print(cert.summary())
    return 0


# ---------------------------------------------------------------------- parser
def _add_reg_options(p: argparse.ArgumentParser, grid: int = 19) -> None:
    p.add_argument("--metric", choices=["ncc", "ssd", "lncc", "mi"], default="ncc")
    p.add_argument("--basis", choices=["bspline", "gaussian", "tps"], default="bspline")
    p.add_argument("--grid", type=int, default=grid, help="control points per axis at the finest level")
    p.add_argument("--K", type=float, default=3.0, help="distortion bound on the collocation points")
    p.add_argument("--kind", choices=["iso", "conf"], default="iso")
    p.add_argument("--levels", type=int, default=3)
    p.add_argument("--max-iter", type=int, default=150, dest="max_iter", help="iterations per level")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of the ``torchppm`` command (one sub-command per task).

    >>> build_parser().parse_args(["qc", "field.npy"]).layout
    'hw2'
    """
    ap = argparse.ArgumentParser(prog="torchppm", description="Provably good planar maps: certified "
                                 "injective, bounded-distortion image registration and deformation.")
    ap.add_argument("-v", "--verbose", action="store_true")
    ap.add_argument("--threads", type=int, default=None,
                    help="torch intra-op threads (1 is faster on a busy 2-core machine)")
    sub = ap.add_subparsers(dest="command", required=True)

    p = sub.add_parser("demo", help="register a bundled pair and write the warped image, certificate and figures")
    p.add_argument("--out", default="out")
    p.add_argument("--data", default=None, help="folder with the bundled pairs (default: ./data)")
    p.add_argument("--pair", default="swirl")
    _add_reg_options(p)
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser("register", help="register MOVING to FIXED")
    p.add_argument("fixed")
    p.add_argument("moving")
    p.add_argument("--out", required=True, help="warped image (PNG)")
    p.add_argument("--report", help="JSON report: certificate, QC, timings")
    p.add_argument("--figure", help="PNG figure")
    p.add_argument("--field", help="displacement field .npy (H, W, 2), pixels, (x, y), f(x) - x")
    p.add_argument("--save-map", dest="save_map", help="save the map (.pt) for 'torchppm certify'")
    _add_reg_options(p)
    p.set_defaults(func=cmd_register)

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

    p = sub.add_parser("certify", help="re-certify a saved map")
    p.add_argument("map")
    p.add_argument("--K", type=float, default=3.0, help="bound the collocation points were held to")
    p.add_argument("--K-max", type=float, default=None, dest="K_max", help="required bound everywhere")
    p.add_argument("--kind", choices=["iso", "conf"], default="iso")
    p.add_argument("--method", choices=["local", "paper"], default="local")
    p.add_argument("--h", type=float, default=None, help="fill distance of the check grid (model units)")
    p.add_argument("--report")
    p.set_defaults(func=cmd_certify)

    p = sub.add_parser("qc", help="folds and det J statistics of a displacement field from any tool")
    p.add_argument("field", help=".npy displacement in pixels, (H, W, 2) in (x, y) order")
    p.add_argument("--layout", choices=["hw2", "2hw"], default="hw2")
    p.add_argument("--report")
    p.add_argument("--figure")
    p.set_defaults(func=cmd_qc)
    return ap


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Run the ``torchppm`` command with ``argv`` (default ``sys.argv[1:]``); returns the exit
    status: 0 success, 1 a certificate short of the requested bound, 2 a user error (message on
    stderr, no output written).

    >>> main(["qc", "no-such-field.npy"])
    2
    """
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING, format="%(levelname)s %(message)s")
    if args.threads is not None:
        if args.threads < 1:
            print("torchppm: error: --threads must be >= 1", file=sys.stderr)
            return 2
        torch.set_num_threads(args.threads)
    try:
        return int(args.func(args) or 0)
    except CLIError as exc:
        print(f"torchppm {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
