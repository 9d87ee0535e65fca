"""``torchppm register FIXED MOVING`` and ``torchppm demo`` (a bundled pair with its ground truth)."""
from __future__ import annotations

from pathlib import Path
from typing import Any, Dict, Optional

import numpy as np
import torch

from .common import (EXIT_STATUS_HELP, CLIError, Outputs, add_reg_options, declare_register_outputs, exit_status,
                     print_cert, read, register_outputs, registration_inputs, run_registration)

__all__ = ["add_parsers", "cmd_register", "cmd_demo"]


def _declare_itk(out: Outputs, path: Optional[str]) -> None:
    """Check the ``--itk-transform`` path (one of the single-file ITK formats)."""
    from ..images import image_suffix
    from ..itk_io import ITK_FIELD_EXTENSIONS, import_sitk

    if path is None:
        return
    try:
        import_sitk()
    except ImportError as exc:
        raise CLIError(f"--itk-transform: {exc}") from exc
    if image_suffix(path) not in ITK_FIELD_EXTENSIONS:
        raise CLIError(f"--itk-transform: {path!r} has {image_suffix(path) or 'no extension'!r}; "
                       f"supported: {', '.join(ITK_FIELD_EXTENSIONS)}")
    out.declare("--itk-transform", path)


def _itk_writer(res, suffix: str, fixed_meta, moving_meta):
    """Writer of the ITK displacement-field transform of ``res`` to a temporary path (SimpleITK
    picks the format by the suffix, so the file is written under ``tmp + suffix`` and renamed)."""
    import os

    def w(tmp: str) -> None:
        if tmp.lower().endswith(suffix):  # the temporary file keeps the format suffix
            res.to_itk(tmp, meta=fixed_meta, moving_meta=moving_meta)
            return
        named = tmp + suffix
        try:
            res.to_itk(named, meta=fixed_meta, moving_meta=moving_meta)
            os.replace(named, tmp)
        finally:
            if os.path.exists(named):
                os.remove(named)
    return w


def cmd_register(args) -> int:
    out = Outputs(inputs={"FIXED": args.fixed, "MOVING": args.moving})
    declare_register_outputs(out, args.out, args.report, args.figure, args.field, args.save_map)
    _declare_itk(out, args.itk_transform)
    (fixed, fixed_meta), (moving, moving_meta) = read(args.fixed, "fixed", True), read(args.moving, "moving", True)
    fixed, moving, masks = registration_inputs(fixed, moving)
    from ..images import pair_spacing
    from ..resample import onto_fixed_grid_inputs

    masks.update(_real_pair_options(args))
    # another grid (size, spacing, direction): the moving image resampled onto the fixed one's;
    # another origin alone: the physical identity as the start map
    moving, moving_meta = onto_fixed_grid_inputs(tuple(fixed.shape[-2:]), fixed_meta, moving, moving_meta, masks)
    spacing = pair_spacing(fixed_meta, moving_meta)
    if spacing is not None:
        masks["spacing"] = spacing
    res = run_registration(fixed, moving, args, "register", **masks)
    register_outputs(out, res, fixed, moving, args.out, args.report, args.figure, args.field, args.save_map,
                     meta=fixed_meta, moving_meta=moving_meta)
    if args.itk_transform:
        from ..images import image_suffix

        out.add(args.itk_transform, _itk_writer(res, image_suffix(args.itk_transform), fixed_meta, moving_meta))
    out.commit()
    print_cert(res.certificate, res.qc, res.seconds, status=res.status, timing=res.timing())
    return exit_status(res.certificate)


# ---------------------------------------------------------------------- demo
def _data_dir(explicit: Optional[str]) -> Path:
    cands = [Path(explicit)] if explicit else [Path.cwd() / "data", Path(__file__).resolve().parents[2] / "data"]
    for c in cands:
        if (c / "swirl" / "fixed.png").is_file():
            return c
    raise CLIError("demo: bundled data not found; pass --data DIR (the repository's data/ folder)")


def cmd_demo(args) -> int:
    from ..qc import qc_report

    data = _data_dir(args.data)
    pair = data / args.pair
    if not (pair / "fixed.png").is_file():
        raise CLIError(f"demo: no pair {args.pair!r} in {data}")
    o = Path(args.out)
    fixed_p, moving_p = str(pair / "fixed.png"), str(pair / "moving.png")
    out = Outputs(inputs={"fixed": fixed_p, "moving": moving_p})
    names = ("warped.png", "report.json", "registration.png", "displacement.npy", "map.pt")
    paths = [str(o / n) for n in names]
    declare_register_outputs(out, *paths, labels=tuple(f"--out {n}" for n in names))
    out.declare("--out certificate.png", str(o / "certificate.png"), "figure")
    fixed, moving, masks = registration_inputs(read(fixed_p, "fixed"), read(moving_p, "moving"))
    res = run_registration(fixed, moving, args, f"demo ({args.pair})", **masks)
    extra: Dict[str, Any] = {"pair": args.pair}
    gt_path = pair / "displacement.npy"
    if gt_path.is_file():
        gt = np.load(gt_path).astype(np.float64)
        est = res.displacement[0].detach().cpu().numpy()
        epe = np.linalg.norm(est - gt, axis=-1)
        extra["end_point_error_px"] = {"mean": float(epe.mean()), "median": float(np.median(epe)),
                                       "p95": float(np.percentile(epe, 95)), "max": float(epe.max())}
        extra["ground_truth_qc"] = qc_report(torch.from_numpy(gt)).as_dict()
    register_outputs(out, res, fixed, moving, *paths, extra)
    from ..plotting import certificate_figure

    title = res.certificate.summary().splitlines()[0]
    out.add(str(o / "certificate.png"),
            lambda p: certificate_figure(p, res.map, kind=args.kind, image=moving, title=title), "figure")
    written = out.commit()
    print_cert(res.certificate, res.qc, res.seconds, status=res.status, timing=res.timing())
    if "end_point_error_px" in extra:
        print(f"mean end-point error vs ground truth: {extra['end_point_error_px']['mean']:.3f} px")
    print("wrote: " + ", ".join(written))
    return exit_status(res.certificate)



def add_parsers(sub: Any) -> None:
    """Add ``demo`` and ``register`` to the sub-command set ``sub``."""
    p = sub.add_parser("demo", help="register a bundled pair and write the warped image, certificate and figures",
                       epilog=EXIT_STATUS_HELP)
    p.add_argument("--out", default="out")
    p.add_argument("--data", default=None, help="folder with the bundled pairs (default: ./data)")
    p.add_argument("--pair", default="swirl")
    add_reg_options(p)
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser("register", help="register MOVING to FIXED", epilog=EXIT_STATUS_HELP,
                       description="Register MOVING to FIXED with a certified map. A MOVING image of another "
                                   "size, spacing or direction is first resampled onto FIXED's grid in physical "
                                   "space (the geometry of medical files; plain images: unit pixels from the "
                                   "top-left); one of another origin alone starts from the shift between them.")
    p.add_argument("fixed")
    p.add_argument("moving")
    p.add_argument("--out", required=True, help="warped image (PNG)")
    p.add_argument("--report", help="JSON report: certificate, QC, timings")
    p.add_argument("--figure", help="PNG figure")
    p.add_argument("--field", help="displacement field .npy (H, W, 2), pixels, (x, y), f(x) - x")
    p.add_argument("--save-map", dest="save_map", help="save the map (.pt) for 'torchppm certify'")
    p.add_argument("--itk-transform", dest="itk_transform",
                   help="ITK displacement-field transform (.nii.gz, .nii, .mha, .nrrd; needs SimpleITK) in the "
                        "images' physical space, fixed -> moving, for SimpleITK / ANTs")
    p.add_argument("--init", default="none", choices=["none", "rigid", "similarity", "affine"],
                   help="affine stage before the certified non-rigid one (for globally misaligned pairs)")
    p.add_argument("--landmarks", help="CSV with columns fixed_x,fixed_y,moving_x,moving_y (pixels)")
    p.add_argument("--landmark-weight", dest="landmark_weight", default="100",
                   help="weight of the soft landmark term (model units), or 'hard': positional constraints "
                        "met to 0.1 px in every projection (an error when K cannot meet them)")
    p.add_argument("--fixed-mask", dest="fixed_mask",
                   help="mask of the fixed image: an image (non-zero in any channel: used; replaces the fixed "
                        "image's alpha) or .npy weights; the metric counts only the pixels it selects")
    p.add_argument("--moving-mask", dest="moving_mask",
                   help="mask of the moving image, as --fixed-mask, sampled at f(x)")
    add_reg_options(p)
    p.set_defaults(func=cmd_register)


def _landmarks_csv(path: str):
    """``(fixed (L, 2), moving (L, 2))`` pixel coordinates from a CSV with the columns
    ``fixed_x,fixed_y,moving_x,moving_y``."""
    import csv

    cols = ("fixed_x", "fixed_y", "moving_x", "moving_y")
    try:
        with open(path, newline="") as fh:
            rows = list(csv.DictReader(fh))
    except OSError as exc:
        raise CLIError(f"--landmarks: cannot read {path!r}: {exc.strerror or exc}") from exc
    if not rows or any(c not in rows[0] for c in cols):
        raise CLIError(f"--landmarks: {path!r} needs a header with the columns {','.join(cols)} and at least one row")
    try:
        a = np.array([[float(r[c]) for c in cols] for r in rows], dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise CLIError(f"--landmarks: {path!r} has a value that is not a number ({exc})") from exc
    return a[:, :2], a[:, 2:]


def _real_pair_options(args) -> Dict[str, Any]:
    """The ``init``, landmark and mask arguments of ``register`` (a mask file replaces an image's alpha)."""
    kw: Dict[str, Any] = {"init": args.init}
    if args.landmarks:
        kw["landmarks"] = _landmarks_csv(args.landmarks)
        w = args.landmark_weight
        try:
            kw["landmark_weight"] = "hard" if w.strip().lower() == "hard" else float(w)
        except ValueError as exc:
            raise CLIError(f"--landmark-weight: expected a number or 'hard', got {w!r}") from exc
    from ..images import read_mask

    for key, flag in (("fixed_mask", "--fixed-mask"), ("moving_mask", "--moving-mask")):
        path = getattr(args, key)
        if path:
            try:
                kw[key] = read_mask(path, flag)
            except (ValueError, ImportError) as exc:   # ImportError: a medical format without SimpleITK
                raise CLIError(str(exc)) from exc
    return kw

