"""Figs. 3 and 6 of the paper: the active set ``Z' u Z''`` over the distortion of the bar
(iso, K = 2) at three stages of an interactive session -- the right end turned rigidly by 60,
120 and 180 degrees, each solve warm-started from the last -- and the unconstrained map with
its fold for comparison.

Run: ``python benchmarks/paper_figures.py --only fig3_6 [--quick]``; prints one JSON line per
stage (active set sizes, thresholds, collocation and dense distortion, certificate) and writes
``fig3_6_active_set.png``.
"""
from __future__ import annotations

import os
import time
from typing import Any, Callable, Dict, List, Optional

import torch

from torchppm import BSplineBasis, Deformer, Domain

from .common import (ACCEPT_ALMOST, BAR_LAM, BAR_SHAPE, FULL, Settings, bar_handles, emit as _emit,
                     num_threads, solve_case)
from .measure import (certificate_summary, certify_case, collocation_stats, dense_stats,
                      handle_residual_px)
from .render import deformed_window, draw_panel, heat_rgb, publish, pyplot

__all__ = ["run_fig3_6"]


def run_fig3_6(out: str, settings: Settings = FULL, unconstrained: Optional[Deformer] = None,
               emit: Callable[[Dict[str, Any]], None] = _emit) -> List[Dict[str, Any]]:
    """Figs. 3 / 6: the active set of the iso K = 2 bar at three stages of an interactive session
    (the right end turned rigidly a third of the way each time,
    :func:`benchmarks.paper.common.bar_handles` with ``t = 1/3, 2/3, 1``, warm-started), over
    the distortion. ``unconstrained``: the bar solved without bound (solved here when ``None``)."""
    dom = Domain.from_shape(*BAR_SHAPE)
    src, dst = bar_handles(dom)
    K = 2.0
    d = Deformer(BSplineBasis(dom, (6, 6)), K=K, kind="iso", energy="arap", lam=BAR_LAM,
                 collocation=settings.collocation, accept_almost=ACCEPT_ALMOST)
    stages, maps, actives, recs = (1 / 3, 2 / 3, 1.0), [], [], []
    for t in stages:
        q = bar_handles(dom, t)[1]
        t0 = time.perf_counter()
        with num_threads(1):
            d.solve(src, q)
        secs = time.perf_counter() - t0
        z = d.active_points()
        with torch.no_grad():
            fz = d.pmap(z).reshape(-1, 2).numpy()
        maps.append(d.pmap.detached_copy())
        actives.append(fz)
        K_high, K_low = d.collocation.thresholds(K)
        rec = {"experiment": "fig3_6", "basis": "bspline 6x6", "kind": "iso", "K": K, "stage": round(t, 3),
               "solve": {"steps": len(d.reports), "seconds": round(secs, 3), "converged": d.converged,
                         "handle_residual_max_px": handle_residual_px(d.pmap, src, q)},
               "active": int(z.shape[0]), "always_active": int(len(d.collocation.always)),
               "inserted": int(sum(r.inserted for r in d.reports)),
               "removed": int(sum(r.removed for r in d.reports)),
               "K_high": K_high, "K_low": K_low,
               "collocation": collocation_stats(d),
               "dense": dense_stats(d.pmap, "iso", settings.dense_points)}
        cert, how = certify_case(d, 2.0 * K, settings.max_points)
        rec["certificate"] = certificate_summary(cert, how)
        recs.append(rec)
    if unconstrained is None:
        unconstrained, _ = solve_case(BSplineBasis(dom, (6, 6)), None, "iso", "arap", BAR_LAM, src, dst,
                                      collocation=settings.collocation)
    plt = pyplot()
    fig, axs = plt.subplots(2, 2, figsize=(12, 7))
    window = deformed_window(maps + [unconstrained.pmap])
    for ax, pm, fz, t, rec in zip(axs.flat, maps, actives, stages, recs):
        heat = lambda pre, alpha, _pm=pm: heat_rgb(_pm, pre, alpha, "iso", K)  # noqa: E731
        draw_panel(ax, pm, window, settings.px, heat, None, None,
                   f"iso K={K:g}, right end turned {180 * t:.0f} deg: {rec['active']} active points "
                   f"(max D on Z {rec['collocation']['max_distortion']:.3f})", points=fz)
    heat_u = lambda pre, alpha: heat_rgb(unconstrained.pmap, pre, alpha, "iso", K)  # noqa: E731
    draw_panel(axs.flat[3], unconstrained.pmap, window, settings.px, heat_u, None, None,
               "without distortion constraints: folds (magenta, det J <= 0)")
    fig.suptitle("Figs. 3 / 6: active set Z' u Z'' (yellow, drawn at f(z)) over the isometric distortion "
                 "(viridis, 1 .. K)")
    publish(fig, os.path.join(out, "fig3_6_active_set.png"), recs, emit)
    return recs
