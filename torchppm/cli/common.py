"""Shared pieces of the ``torchppm`` sub-commands: the user-error type, the all-or-nothing
output set, reading images, progress bars and the registration options.
"""
from __future__ import annotations

import argparse
import logging
import os
import sys
import tempfile
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional

import numpy as np

from .._json import dumps

__all__ = ["CLIError", "Outputs", "json_writer", "read", "progress", "save_npy", "print_cert",
           "add_reg_options", "run_registration", "register_outputs"]

log = logging.getLogger("torchppm")


class CLIError(Exception):
    """A user error: printed without a traceback, exit status 2."""


class Outputs:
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


def json_writer(obj: Any) -> Callable[[str], None]:
    """Writer of ``obj`` as strict JSON (:func:`torchppm._json.dumps`: non-finite -> ``null``)."""
    def w(path: str) -> None:
        with open(path, "w", encoding="utf-8") as fh:
            fh.write(dumps(obj, indent=2) + "\n")
    return w


def read(path: str):
    from ..images import read_image

    try:
        return read_image(path)
    except ValueError as exc:
        raise CLIError(str(exc)) from exc


def progress(total: Optional[int], desc: str, quiet: bool):
    if quiet:
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="it", leave=False, file=sys.stderr)


def run_registration(fixed, moving, args, desc: str):
    from ..register import Registration

    bar = progress(None, desc, args.quiet)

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


def register_outputs(out: Outputs, res, fixed, moving, warped_path, report_path, figure_path, field_path,
                      map_path, extra: Optional[Dict[str, Any]] = None) -> None:
    from ..images import write_image

    w = res.warped[0]
    out.add(warped_path, lambda p: write_image(p, w))
    rep = res.report()
    if extra:
        rep.update(extra)
    out.add(report_path, json_writer(rep))
    disp = res.displacement[0].detach().cpu().numpy().astype(np.float32)
    out.add(field_path, lambda p: save_npy(p, disp))
    out.add(map_path, lambda p: res.map.save(p))
    if figure_path:
        from ..plotting import registration_figure

        c = res.certificate
        title = (f"K={c.K:g} {c.kind}: k_max={c.k_max if c.k_max is None else round(c.k_max, 3)}, "
                 f"locally injective={c.locally_injective}, globally injective={c.globally_injective}")
        out.add(figure_path, lambda p: registration_figure(p, fixed, moving, res.warped, res.map, title=title))


def save_npy(path: str, arr: np.ndarray) -> None:
    """``np.save`` to exactly ``path`` (a path argument would get ``.npy`` appended)."""
    with open(path, "wb") as fh:
        np.save(fh, arr)


def print_cert(cert, qc=None, seconds=None) -> None:
    msg = cert.summary()
    if qc is not None:
        msg += f"\nQC: folds={qc.folds} min det J={qc.min_det:.4f}"
    if seconds is not None:
        msg += f"\ntime: {seconds:.2f} s"
    print(msg)


def add_reg_options(p: argparse.ArgumentParser, grid: int = 19) -> None:
    p.add_argument("--metric", choices=["ncc", "ssd", "lncc", "mi"], default="ncc")
    p.add_argument("--basis", choices=["bspline", "gaussian", "tps"], default="bspline")
    p.add_argument("--grid", type=int, default=grid, help="control points per axis at the finest level")
    p.add_argument("--K", type=float, default=3.0, help="distortion bound on the collocation points")
    p.add_argument("--kind", choices=["iso", "conf"], default="iso")
    p.add_argument("--levels", type=int, default=3)
    p.add_argument("--max-iter", type=int, default=150, dest="max_iter", help="iterations per level")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


