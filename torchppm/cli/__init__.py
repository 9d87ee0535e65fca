"""The ``torchppm`` command: ``demo``, ``register``, ``deform``, ``certify``, ``qc``, ``transform-points``, ``batch``.

One module per sub-command (each has ``add_parsers(sub)`` adding its parsers with
``set_defaults(func=...)``); :data:`COMMAND_MODULES` lists them in ``--help`` order. Every
sub-command computes everything first and writes its outputs last, through temporary files
renamed into place (:class:`~torchppm.cli.common.Outputs`); on an error nothing partial is
left behind.
"""
from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys
import traceback
from typing import Optional, Sequence


import torch

from .._threads import get_threads, set_threads
from .common import CLIError

__all__ = ["main", "run", "build_parser", "COMMAND_MODULES"]

#: sub-command modules of this package, in ``--help`` order
COMMAND_MODULES = ("register_cmd", "deform_cmd", "certify_cmd", "qc_cmd", "transform_points_cmd", "batch_cmd")


_THREADS_HELP = ("torch intra-op threads (default: 1 for images below 512x512 pixels or on a busy "
                 "machine, else min(cores, 2))")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of the ``torchppm`` command (one sub-command per task).

    >>> build_parser().parse_args(["qc", "field.npy", "--layout", "2hw-yx"]).layout
    '2hw-yx'
    """
    ap = argparse.ArgumentParser(prog="torchppm", description="Provably good planar maps: certified "
                                 "injective, bounded-distortion image registration and deformation.")
    ap.add_argument("-v", "--verbose", action="store_true")
    ap.add_argument("--threads", type=int, default=None, help=_THREADS_HELP)
    sub = ap.add_subparsers(dest="command", required=True)
    for name in COMMAND_MODULES:
        importlib.import_module(f"{__name__}.{name}").add_parsers(sub)
    seen = set()
    for p in sub.choices.values():  # --threads also after the sub-command (it wins there)
        if id(p) not in seen and not any("--threads" in a.option_strings for a in p._actions):
            seen.add(id(p))
            p.add_argument("--threads", type=int, default=argparse.SUPPRESS, help=_THREADS_HELP)
    return ap


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Run the ``torchppm`` command with ``argv`` (default ``sys.argv[1:]``); returns the exit
    status: 0 certified (within ``--K-max`` when given), 1 computed but not certified, 2 an error
    (a one-line message on stderr, no output written, existing files untouched), 130
    interrupted (no output written). Argument-syntax errors also return 2 (``--help``: 0).

    >>> main(["qc", "no-such-field.npy"])
    2
    """
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exc:  # argparse: --help (0) or a usage error (2, message printed)
        return exc.code if isinstance(exc.code, int) else 2
    level = logging.INFO if args.verbose else logging.WARNING
    root = logging.getLogger()
    before = set(root.handlers)
    logging.basicConfig(level=level, format="%(levelname)s %(message)s")
    for handler in set(root.handlers) - before:
        # the level also for the records of libraries that set their own loggers' levels (Dask's
        # INFO lines of a --scheduler local cluster reach the root handler by propagation)
        handler.setLevel(level)
    if args.threads is not None:
        if args.threads < 1:
            print("torchppm: error: --threads must be >= 1", file=sys.stderr)
            return 2
    # the explicit thread count holds for this command only: a caller's (a notebook's, a test's)
    # process keeps its own thread choice after main returns
    threads_before, torch_before = get_threads(), torch.get_num_threads()
    set_threads(args.threads)
    try:
        return _dispatch(args)
    finally:
        set_threads(threads_before)
        if torch.get_num_threads() != torch_before:
            torch.set_num_threads(torch_before)


def _dispatch(args: argparse.Namespace) -> int:
    """Run the parsed sub-command: its status, or 2 (130 on an interrupt) with one line on stderr."""
    try:
        return int(args.func(args) or 0)
    except CLIError as exc:
        msg = str(exc)
    except KeyboardInterrupt as exc:  # outputs: all written (said so) or none
        print(f"torchppm {args.command}: interrupted {exc or '; no output written'}".replace(" ;", ";"),
              file=sys.stderr)
        return 130
    except OSError as exc:
        where = f" {exc.filename!r}" if exc.filename else ""
        msg = f"{exc.strerror or exc}{where}"
    except MemoryError:
        msg = "out of memory (try a smaller --grid or image)"
    except (ValueError, TypeError) as exc:
        msg = str(exc)
    except Exception as exc:  # a bug: still one line and status 2; -v logs the traceback
        if args.verbose:
            traceback.print_exc()
        msg = f"internal error: {type(exc).__name__}: {exc}" + ("" if args.verbose else " (-v for details)")
    msg = " ".join(msg.split()) or "failed"
    print(f"torchppm {args.command}: error: {msg}", file=sys.stderr)
    return 2


def run() -> None:
    """The ``torchppm`` command (``python -m torchppm.cli`` and the console script): exit with
    :func:`main`'s status. After an interrupt (130) the process exits at once, streams flushed
    (``os._exit``): a ``KeyboardInterrupt`` that passed through an ``exec`` on its way to
    :func:`main` (dataclass creation, a lazy import) makes the interpreter's own exit re-raise
    ``SIGINT`` (status -2 instead of 130), although :func:`main` handled it.

    >>> import subprocess, sys
    >>> subprocess.run([sys.executable, "-m", "torchppm.cli", "--threads", "0", "qc", "x"],
    ...                capture_output=True).returncode
    2
    """
    code = main()
    if code == 130:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(130)
    sys.exit(code)
