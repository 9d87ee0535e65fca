"""Fig. 8 of the paper: a square, 25 thin-plate splines on a 5 x 5 lattice, two middle points
rotated by 150 degrees about the centre, eight boundary points fixed, ``E_pos + lam E_bh``
without bound and with iso ``K = 3, 5``.

``lam = 1e-3``: in our model units (1 unit = the image side) the paper's ``1e-1`` makes the
biharmonic term dominate and the handles are not followed at all (every line states ``lam``
and ``lam_paper = 0.1``).

Run: ``python benchmarks/paper_figures.py --only fig8 [--quick]``; prints one JSON line per map
(:func:`benchmarks.paper.measure.case_record`) and writes ``fig8_tps_square.png``.
"""
from __future__ import annotations

import math
import os
from typing import Any, Callable, Dict, List, Tuple

import torch

from torchppm import Domain, PlanarMap, TPSBasis

from .common import FULL, Settings, emit as _emit, rotation, solve_case
from .measure import case_record
from .render import checker_rgb, deformed_window, draw_panel, panel_title, publish, pyplot

__all__ = ["SQUARE_SHAPE", "TPS_LAM", "PAPER_LAM_BH", "tps_handles", "run_fig8"]

#: the square of Fig. 8 (H, W) pixels
SQUARE_SHAPE = (101, 101)
#: biharmonic weight used for Fig. 8 in model units; the paper's value (its own units) is 1e-1
TPS_LAM = 1e-3
PAPER_LAM_BH = 1e-1


def tps_handles(angle_deg: float = 150.0) -> Tuple[torch.Tensor, torch.Tensor]:
    """Fig. 8 handles ``src, dst: (10, 2)`` on the unit square: two middle points rotated by
    ``angle_deg`` about the centre, eight boundary points (corners and edge midpoints) fixed."""
    c = torch.tensor([0.5, 0.5], dtype=torch.float64)
    mid = torch.tensor([[0.375, 0.5], [0.625, 0.5]], dtype=torch.float64)
    bnd = torch.tensor([[0, 0], [0.5, 0], [1, 0], [0, 0.5], [1, 0.5], [0, 1], [0.5, 1], [1, 1]],
                       dtype=torch.float64)
    src = torch.cat([mid, bnd])
    dst = src.clone()
    dst[:2] = c + (mid - c) @ rotation(math.radians(angle_deg)).T
    return src, dst


def run_fig8(out: str, settings: Settings = FULL, emit: Callable[[Dict[str, Any]], None] = _emit
             ) -> List[Dict[str, Any]]:
    """Fig. 8: the TPS square without bound and with iso K = 3, 5."""
    dom = Domain.from_shape(*SQUARE_SHAPE)
    src, dst = tps_handles()
    recs, dfs = [], {}
    for K in (None, 3.0, 5.0):
        d, secs = solve_case(TPSBasis(dom, grid=(5, 5)), K, "iso", "biharmonic", TPS_LAM, src, dst,
                             collocation=settings.collocation)
        rec = case_record("fig8", "tps 5x5", d, secs, src, dst, settings.dense_points,
                          paper_n=settings.paper_n("fig8"), max_points=settings.max_points,
                          extra={"energy": f"E_pos + {TPS_LAM:g} E_bh", "lam": TPS_LAM, "lam_paper": PAPER_LAM_BH,
                                 "rotation_deg": 150.0})
        dfs[K] = d
        recs.append(rec)
    plt = pyplot()
    fig, axs = plt.subplots(2, 2, figsize=(9, 9.6))
    window = deformed_window([d.pmap for d in dfs.values()])
    tex = lambda pre, alpha: checker_rgb(pre, 0.125, special=(0.375, 0.375, 0.625, 0.625))  # noqa: E731
    draw_panel(axs[0, 0], PlanarMap(dfs[None].basis), window, settings.px, tex, src, dst,
               "Source (yellow: handles, red x: targets)", folds=False)
    for ax, K in ((axs[0, 1], 5.0), (axs[1, 0], None), (axs[1, 1], 3.0)):
        label = "No bounds" if K is None else f"Isometric distortion = {K:g}"
        draw_panel(ax, dfs[K].pmap, window, settings.px, tex, src, dst,
                   panel_title(label, recs[(None, 3.0, 5.0).index(K)]))
    fig.suptitle(f"Fig. 8: square, 25 TPS (5x5), E_pos + {TPS_LAM:g} E_bh (paper: 1e-1 in its units); "
                 "magenta: det J <= 0")
    publish(fig, os.path.join(out, "fig8_tps_square.png"), recs, emit)
    return recs
