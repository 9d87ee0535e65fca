"""Shared set-up of the paper experiments: constants, run settings, the bar of Figs. 3, 5 and 6,
the solve with one torch thread and the JSON line writer.

Not a script: imported by the experiment modules of :mod:`benchmarks.paper`.
"""
from __future__ import annotations

import contextlib
import json
import math
import time
from dataclasses import dataclass
from typing import Any, Dict, Iterator, Optional, Tuple

import numpy as np
import torch

from torchppm import Deformer, Domain
from torchppm import certificate as C

__all__ = [
    "BAR_SHAPE",
    "BAR_LAM",
    "PAPER_GRID",
    "PAPER_REPORTED",
    "ACCEPT_ALMOST",
    "MAX_POINTS",
    "Settings",
    "FULL",
    "QUICK",
    "rotation",
    "bar_handles",
    "num_threads",
    "solve_case",
    "grid_for",
    "json_safe",
    "emit",
]

#: the bar of Fig. 5 (H, W) pixels: 4:1
BAR_SHAPE = (64, 256)
#: ARAP weight of Fig. 5 (paper: E_pos + 1e-2 E_arap)
BAR_LAM = 1e-2
#: grid (points per side) the paper reports for each figure, and the bounds it found there
PAPER_GRID = {"fig5": 3000, "fig8": 6000}
PAPER_REPORTED = {
    ("fig5", "iso", 2.0): 3.2, ("fig5", "iso", 3.0): 10.0, ("fig5", "iso", 4.0): 49.0,
    ("fig5", "conf", 2.0): 14.0, ("fig5", "conf", 3.0): 35.0, ("fig5", "conf", 4.0): 33.0,
    ("fig8", "iso", 3.0): 7.0,
}
#: accept Clarabel's reduced-accuracy "AlmostSolved" steps (``DistortionSOCP(accept_almost=True)``):
#: every step's map is still checked against ``D <= K`` on all of ``Z`` and the deformer keeps the
#: last map that passed, and every reported number is measured or certified on the final map;
#: without it one such step ends the solve (at low collocation resolutions often in the rest pose)
ACCEPT_ALMOST = True
#: certify never evaluates more grid points than this (6000^2, the library default)
MAX_POINTS = C.DEFAULT_MAX_POINTS


@dataclass(frozen=True)
class Settings:
    """Resolutions of a run.

    Attributes:
        collocation: collocation points per long side of ``Z`` (paper: 200).
        dense_points: points of the dense evaluation grid (about; square cells).
        px: canvas pixels per model unit of the figures.
        paper_n_cap: cap on the paper's grid (3000 / 6000 per side) for ``at_paper_grid``.
        max_points: cap on the certificate grid (:func:`benchmarks.paper.measure.certify_case`).
        horse_width: width of the horse mask in pixels.
    """

    collocation: int = 200
    dense_points: int = 1_000_000
    px: int = 400
    paper_n_cap: Optional[int] = None
    max_points: int = MAX_POINTS
    horse_width: int = 128

    def paper_n(self, experiment: str) -> int:
        """Points per side of the paper's grid for ``experiment`` (capped by ``paper_n_cap``)."""
        n = PAPER_GRID[experiment]
        return n if self.paper_n_cap is None else min(n, int(self.paper_n_cap))


#: the full run (the paper's resolutions)
FULL = Settings()
#: a smoke run (``--quick``)
QUICK = Settings(collocation=80, dense_points=40_000, px=90, paper_n_cap=600, max_points=1_000_000,
                 horse_width=64)


def rotation(angle: float) -> torch.Tensor:
    """``(2, 2)`` float64 rotation by ``angle`` radians (counter-clockwise in (x, y))."""
    c, s = math.cos(angle), math.sin(angle)
    return torch.tensor([[c, -s], [s, c]], dtype=torch.float64)


def bar_handles(domain: Domain, t: float = 1.0) -> Tuple[torch.Tensor, torch.Tensor]:
    """Fig. 5 handles ``src, dst: (4, 2)`` model units: the left corners fixed, the right corners
    turned by 180 degrees about the right end's centre ``c`` and brought back over the bar (a U).

    ``t`` in ``[0, 1]`` moves the right end rigidly part of the way, as a user dragging it would:
    ``dst(t) = c + t (shift - c) + R(-t pi) (src - c)`` with ``shift = (0.1, -0.35)``, so
    ``dst(0) = src`` and ``dst(1) = shift + R(pi) (src - c)`` (the end swings up and over, as in the U).
    """
    if not 0.0 <= float(t) <= 1.0:
        raise ValueError(f"t: expected a number in [0, 1], got {t!r}")
    xm, ym = domain.extent
    e = 0.02
    src = torch.tensor([[e, e], [e, ym - e], [xm - e, e], [xm - e, ym - e]], dtype=torch.float64)
    dst = src.clone()
    centre = torch.tensor([xm, ym / 2], dtype=torch.float64)
    shift = torch.tensor([0.1, -0.35], dtype=torch.float64)
    dst[2:] = centre + float(t) * (shift - centre) + (src[2:] - centre) @ rotation(-float(t) * math.pi).T
    return src, dst


@contextlib.contextmanager
def num_threads(n: int) -> Iterator[None]:
    """Run the block with ``n`` torch intra-op threads (restored afterwards)."""
    old = torch.get_num_threads()
    torch.set_num_threads(int(n))
    try:
        yield
    finally:
        torch.set_num_threads(old)


def solve_case(basis: Any, K: Optional[float], kind: str, energy: str, lam: float,
               src: torch.Tensor, dst: torch.Tensor, **kw: Any) -> Tuple[Deformer, float]:
    """Build a :class:`Deformer` and solve ``src -> dst`` (``(L, 2)`` model units).

    ``kw`` go to :class:`Deformer` (``accept_almost`` defaults to :data:`ACCEPT_ALMOST`).
    The solve runs with one torch thread (many small operations: thread hand-offs cost more than
    they save on a small machine). Returns the deformer and the wall seconds of
    :meth:`Deformer.solve`."""
    kw.setdefault("accept_almost", ACCEPT_ALMOST)
    with num_threads(1):
        d = Deformer(basis, K=K, kind=kind, energy=energy, lam=lam, **kw)
        t = time.perf_counter()
        d.solve(src, dst)
        secs = time.perf_counter() - t
    return d, secs


def grid_for(domain: Domain, points: int) -> Tuple[int, int]:
    """``(nx, ny)`` of a regular grid of about ``points`` points with square cells."""
    xm, ym = domain.extent
    nx = max(2, int(round(math.sqrt(points * xm / ym))))
    ny = max(2, int(round(math.sqrt(points * ym / xm))))
    return nx, ny


def json_safe(v: Any) -> Any:
    """``v`` with non-finite floats as the strings ``"inf"`` / ``"-inf"`` / ``"nan"`` (a folded
    map's maximum distortion is infinite, which ``null`` would not tell apart from "not measured")
    and numpy scalars as Python numbers."""
    if isinstance(v, float):
        return v if math.isfinite(v) else ("inf" if v > 0 else "-inf" if v < 0 else "nan")
    if isinstance(v, dict):
        return {str(k): json_safe(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [json_safe(x) for x in v]
    if isinstance(v, (np.floating, np.integer)):
        return json_safe(v.item())
    return v


def emit(rec: Dict[str, Any]) -> None:
    """Print ``rec`` as one strict JSON line on stdout (:func:`json_safe`)."""
    print(json.dumps(json_safe(rec), allow_nan=False), flush=True)
