"""Fig. 5 of the paper: a 64 x 256 px bar, 6 x 6 cubic B-splines, ``E_pos + 1e-2 E_arap``; the
left end fixed and the right end turned by 180 degrees back over the bar (a U), with isometric
and conformal bounds ``K = 2, 3, 4`` and without bound.

Run: ``python benchmarks/paper_figures.py --only fig5 [--quick]``; prints one JSON line per map
(:func:`benchmarks.paper.measure.case_record`) and writes ``fig5_bar.png``.
"""
from __future__ import annotations

import os
from typing import Any, Callable, Dict, List, Optional, Tuple

from torchppm import BSplineBasis, Deformer, Domain, PlanarMap

from .common import BAR_LAM, BAR_SHAPE, FULL, Settings, bar_handles, emit as _emit, solve_case
from .measure import case_record
from .render import checker_rgb, deformed_window, draw_panel, panel_title, publish, pyplot

__all__ = ["run_fig5"]


def run_fig5(out: str, settings: Settings = FULL, emit: Callable[[Dict[str, Any]], None] = _emit
             ) -> Tuple[List[Dict[str, Any]], Dict[Tuple[str, Optional[float]], Deformer]]:
    """Fig. 5: the bar with iso / conf bounds K = 2, 3, 4 and without bound. Returns the records
    and the deformers keyed by ``(kind, K)``."""
    dom = Domain.from_shape(*BAR_SHAPE)
    src, dst = bar_handles(dom)
    cases = [("iso", None)] + [(k, K) for k in ("conf", "iso") for K in (2.0, 3.0, 4.0)]
    recs, dfs = [], {}
    for kind, K in cases:
        d, secs = solve_case(BSplineBasis(dom, (6, 6)), K, kind, "arap", BAR_LAM, src, dst,
                             collocation=settings.collocation)
        rec = case_record("fig5", "bspline 6x6", d, secs, src, dst, settings.dense_points,
                          paper_n=settings.paper_n("fig5"), max_points=settings.max_points,
                          extra={"energy": "E_pos + 1e-2 E_arap", "lam": BAR_LAM})
        dfs[(kind, K)] = d
        recs.append(rec)
    plt = pyplot()
    fig, axs = plt.subplots(2, 4, figsize=(17, 7.4), gridspec_kw={"hspace": 0.45, "wspace": 0.06})
    window = deformed_window([d.pmap for d in dfs.values()])
    cell = dom.extent[1] / 4
    tex = lambda pre, alpha: checker_rgb(pre, cell)  # noqa: E731
    draw_panel(axs[0, 0], PlanarMap(dfs[("iso", None)].basis), window, settings.px, tex, src, dst,
               "Source (yellow: handles, red x: targets)", folds=False)
    order = [(0, 1, "conf", 2.0), (0, 2, "conf", 3.0), (0, 3, "conf", 4.0),
             (1, 0, "iso", None), (1, 1, "iso", 2.0), (1, 2, "iso", 3.0), (1, 3, "iso", 4.0)]
    for r, c, kind, K in order:
        rec = recs[cases.index((kind, K))]
        label = "No constraints" if K is None else f"{'Conformal' if kind == 'conf' else 'Isometric'} K={K:g}"
        draw_panel(axs[r, c], dfs[(kind, K)].pmap, window, settings.px, tex, src, dst, panel_title(label, rec))
    fig.suptitle("Fig. 5: bar, 6x6 cubic B-splines, E_pos + 1e-2 E_arap (magenta: det J <= 0)")
    publish(fig, os.path.join(out, "fig5_bar.png"), recs, emit)
    return recs, dfs
