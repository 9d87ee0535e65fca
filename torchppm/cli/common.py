"""Shared pieces of the ``torchppm`` sub-commands: the user-error type, the all-or-nothing
output set, reading images, progress bars and the registration options.
"""
from __future__ import annotations

import argparse
import logging
import sys
from typing import Any, Dict, Optional

import numpy as np

from .outputs import CLIError, Outputs, json_writer, save_npy

__all__ = ["CLIError", "Outputs", "json_writer", "read", "load_map", "split_alpha", "progress", "save_npy",
           "print_cert", "exit_status", "EXIT_STATUS_HELP", "add_reg_options", "registration_inputs",
           "run_registration", "declare_register_outputs", "register_outputs"]

#: the exit-status rule of every sub-command (also in ``--help``)
EXIT_STATUS_HELP = ("exit status: 0 certified (and within --K-max when given), 1 computed but NOT certified, "
                    "2 error (one-line message on stderr, no output written, existing files untouched)")

log = logging.getLogger("torchppm")


def read(path: str, label: str = "image", with_meta: bool = False):
    """Read the image file ``path`` (argument ``label``) as ``(C, H, W)`` (``with_meta``: and its
    :class:`~torchppm.images.ImageMeta`, from the same read); a user error if unreadable."""
    from ..images import read_image

    try:
        return read_image(path, with_meta=with_meta)
    except (ValueError, OSError, ImportError) as exc:  # ImportError: a medical format without SimpleITK
        msg = str(exc)
        raise CLIError(msg if msg.startswith("image:") else f"{label}: {msg}") from exc


def load_map(path: str, label: str = "MAP"):
    """The :class:`~torchppm.mapping.PlanarMap` saved in ``path`` (argument ``label``); a user
    error naming the argument when the file is not a saved map."""
    from ..mapping import PlanarMap

    try:
        return PlanarMap.load(path)
    except ValueError as exc:  # PlanarMap.load names its argument 'path'
        msg = str(exc)
        raise CLIError(f"{label}: {msg[len('path: '):] if msg.startswith('path: ') else msg}; expected a map "
                       "saved by 'torchppm register --save-map' or 'torchppm deform --save-map'") from exc


def split_alpha(img, label: str = "image"):
    """``(C, H, W)`` -> ``(colour, alpha)``: grey+alpha (``C = 2``) and RGBA (``C = 4``) lose their
    last channel, returned as ``(H, W)`` (``None`` for other images and fully opaque ones).
    A fully transparent image is a user error.

    >>> import torch
    >>> c, a = split_alpha(torch.ones(4, 3, 3)); tuple(c.shape), a
    ((3, 3, 3), None)
    """
    if img.shape[0] not in (2, 4):
        return img, None
    colour, alpha = img[:-1], img[-1]
    if not bool((alpha > 0).any()):
        raise CLIError(f"{label}: the image is fully transparent (alpha is 0 everywhere)")
    return colour, (None if bool((alpha >= 1).all()) else alpha)


def progress(total: Optional[int], desc: str, quiet: bool):
    if quiet:
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="it", leave=False, file=sys.stderr)


def registration_inputs(fixed, moving):
    """``(fixed, moving, masks)`` for :func:`run_registration` from images read by :func:`read`.

    An alpha channel is not an intensity: it is removed, the fixed image's alpha weights the
    metric (``fixed_mask``, or ``mask``), and the moving image's becomes ``moving_mask`` where
    the registration supports one. Mixed grey / colour pairs are registered on grey.
    """
    import inspect

    from ..register import Registration

    fixed, fa = split_alpha(fixed, "fixed")
    moving, ma = split_alpha(moving, "moving")
    if fixed.shape[0] != moving.shape[0]:
        fixed, moving = fixed.mean(0, keepdim=True), moving.mean(0, keepdim=True)
    params = inspect.signature(Registration).parameters
    masks: Dict[str, Any] = {}
    if fa is not None:
        masks["fixed_mask" if "fixed_mask" in params else "mask"] = fa
    if ma is not None:
        if "moving_mask" in params:
            masks["moving_mask"] = ma
        else:
            log.warning("moving: the alpha channel is ignored (no moving-image mask in this registration)")
    return fixed, moving, masks


def run_registration(fixed, moving, args, desc: str, **kwargs: Any):
    """Run :class:`~torchppm.register.Registration` with the options of :func:`add_reg_options`
    (``kwargs``: more arguments, e.g. the masks of :func:`registration_inputs`); library
    argument errors become :class:`CLIError`."""
    from ..register import Registration

    bar = progress(None, desc, args.quiet)

    def cb(rec: Dict[str, Any]) -> None:
        if bar is not None:
            bar.update(1)
            bar.set_postfix(level=rec["level"], loss=f"{rec['loss'][0]:.4f}")

    try:
        reg = Registration(fixed, moving, metric=args.metric, K=args.K, kind=args.kind, basis=args.basis,
                           grid=args.grid, levels=args.levels, max_iter=args.max_iter,
                           optimizer=getattr(args, "optimizer", "auto"), callback=cb, **kwargs)
        res = reg.run()
    except (ValueError, TypeError) as exc:
        raise CLIError(str(exc)) from exc
    finally:
        if bar is not None:
            bar.close()
    return res


def declare_register_outputs(out: Outputs, warped_path, report_path, figure_path, field_path, map_path,
                             labels=("--out", "--report", "--figure", "--field", "--save-map")) -> None:
    """Check the output paths of a registration before it runs (see :meth:`Outputs.declare`)."""
    for label, path, kind in zip(labels, (warped_path, report_path, figure_path, field_path, map_path),
                                 ("image", "json", "figure", "npy", "map")):
        out.declare(label, path, kind)


def register_outputs(out: Outputs, res, fixed, moving, warped_path, report_path, figure_path, field_path,
                      map_path, extra: Optional[Dict[str, Any]] = None, meta=None, moving_meta=None) -> None:
    """Give ``out`` the writers of a registration's outputs: the warped image on the intensity
    scale of the input pair (:func:`~torchppm.images.display_range`), the report, the field, the
    map (with the images' geometry ``meta`` / ``moving_meta`` when known) and the figure."""
    from ..images import display_range, write_image

    w, shown = res.warped[0], display_range(fixed, moving)
    out.add(warped_path, lambda p: write_image(p, w, value_range=shown), "image")
    rep = res.report()
    if extra:
        rep.update(extra)
    out.add(report_path, json_writer(rep), "json")
    disp = res.displacement[0].detach().cpu().numpy().astype(np.float32)
    out.add(field_path, lambda p: save_npy(p, disp), "npy")
    out.add(map_path, lambda p: res.map.save(p, meta=meta, moving_meta=moving_meta), "map")
    if figure_path:
        from ..plotting import registration_figure

        c = res.certificate
        title = (f"K={c.K:g} {c.kind}: k_max={c.k_max if c.k_max is None else round(c.k_max, 3)}, "
                 f"locally injective={c.locally_injective}, globally injective={c.globally_injective}")
        out.add(figure_path, lambda p: registration_figure(p, fixed, moving, res.warped, res.map, title=title),
                "figure")


def exit_status(cert, K_max: Optional[float] = None) -> int:
    """The exit status of a command that computed ``cert`` (:data:`EXIT_STATUS_HELP`): 0 if it
    is certified (and ``k_max <= K_max`` when a ``K_max`` is given), else 1."""
    ok = bool(cert.certified)
    if ok and K_max is not None:
        ok = cert.k_max <= K_max
    return 0 if ok else 1


def print_cert(cert, qc=None, seconds=None, status: Optional[str] = None,
               timing: Optional[Dict[str, Any]] = None) -> None:
    """Print the certificate's summary, the registration's status, QC and time (with a
    registration's ``timing``, :meth:`~torchppm.registration.result.RegistrationResult.timing`:
    the seconds of the bound and of the certificate within it)."""
    msg = cert.summary()
    if status is not None:
        msg += f"\nregistration: {status}"
    if qc is not None:
        msg += f"\nQC: folds={qc.folds} min det J={qc.min_det:.4f}"
    if seconds is not None:
        msg += f"\ntime: {seconds:.2f} s"
        if timing is not None:
            msg += (f" (the bound {timing['bound_seconds']:.2f} s, "
                    f"the certificate {timing['certificate_seconds']:.2f} s)")
    print(msg)


def add_reg_options(p: argparse.ArgumentParser, grid: int = 19) -> None:
    p.add_argument("--metric", choices=["ncc", "ssd", "lncc", "mi"], default="ncc")
    p.add_argument("--basis", choices=["bspline", "gaussian", "tps"], default="bspline")
    p.add_argument("--grid", type=int, default=grid, help="control points per axis at the finest level")
    p.add_argument("--K", type=float, default=3.0, help="distortion bound on the collocation points")
    p.add_argument("--kind", choices=["iso", "conf"], default="iso")
    p.add_argument("--levels", type=int, default=3,
                   help="control-grid levels (large images add a last full-resolution level)")
    p.add_argument("--max-iter", type=int, default=150, dest="max_iter", help="iterations per level")
    p.add_argument("--optimizer", choices=["auto", "gauss-newton", "adam", "lbfgs"], default="auto",
                   help="auto: Gauss-Newton steps for ncc, ssd and one-channel mi with B-splines, else Adam")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


