"""The shape-aware experiment (paper Fig. 11 setting): the horse silhouette of
``skimage.data.horse()`` (``False`` = the horse) downsampled to 128 px wide, 40 shape-aware
Gaussians, iso ``K = 3`` and no bound, the hind feet fixed, a front foot lifted forward and the
head lowered. No gradient modulus is known for this basis (the paper defers it), so the
certificate cannot give a number; the distortion is reported on the collocation points and on
a dense grid inside the shape (and inside the shape less its outer 2 pixels).

Run: ``python benchmarks/paper_figures.py --only shape_aware [--quick]``; prints one JSON line
per map and writes ``shape_aware_horse.png``.
"""
from __future__ import annotations

import os
import time
from typing import Any, Callable, Dict, List, Tuple

import numpy as np
import torch

from torchppm import Domain, PlanarMap, ShapeAwareGaussianBasis

from .common import FULL, Settings, emit as _emit, solve_case
from .measure import case_record, dense_stats
from .render import checker_rgb, deformed_window, draw_panel, heat_rgb, panel_title, publish, pyplot

__all__ = ["HORSE_HANDLES", "HORSE_MOVES", "horse_mask", "horse_handles", "run_shape_aware"]

#: horse handles as fractions of the mask's (W, H) and their displacements (fractions of W):
#: hind feet fixed, a front foot lifted forward, muzzle and ear lowered, the back fixed
HORSE_HANDLES = np.array([[0.125, 0.95], [0.30, 0.95], [0.69, 0.95], [0.97, 0.26], [0.89, 0.04],
                          [0.47, 0.38]])
HORSE_MOVES = np.array([[0.0, 0.0], [0.0, 0.0], [0.11, -0.095], [-0.05, 0.14], [0.05, 0.095],
                        [0.0, 0.0]])


def horse_mask(width: int = 128) -> np.ndarray:
    """The horse of ``skimage.data.horse()`` (there ``False`` is the horse) as an ``(H, W)`` bool
    mask ``width`` pixels wide: anti-aliased resize, threshold 1/2, largest component, holes filled."""
    import skimage.data
    import skimage.transform
    from scipy import ndimage

    if isinstance(width, bool) or not isinstance(width, (int, np.integer)) or int(width) < 32:
        raise ValueError(f"width: expected an integer >= 32, got {width!r}")
    full = ~skimage.data.horse()
    H = int(round(full.shape[0] * int(width) / full.shape[1]))
    m = skimage.transform.resize(full.astype(np.float64), (H, int(width)), anti_aliasing=True) > 0.5
    lab, n = ndimage.label(m)
    if n > 1:
        m = lab == 1 + int(np.argmax(np.bincount(lab.ravel())[1:]))
    return ndimage.binary_fill_holes(m)


def horse_handles(mask: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Handles ``src_px, dst_px: (6, 2)`` (x, y) pixels for the horse mask: the requested points
    (:data:`HORSE_HANDLES`) snapped to the nearest mask pixel centre, then moved
    (:data:`HORSE_MOVES`)."""
    from scipy import ndimage

    m = np.asarray(mask, dtype=bool)
    if m.ndim != 2 or not m.any():
        raise ValueError("mask: expected a non-empty (H, W) bool mask")
    H, W = m.shape
    rows, cols = ndimage.distance_transform_edt(~m, return_indices=True)[1]
    want = np.rint(HORSE_HANDLES * [W - 1, H - 1]).astype(int)
    src = np.stack([cols[want[:, 1], want[:, 0]], rows[want[:, 1], want[:, 0]]], 1).astype(np.float64)
    return src, src + HORSE_MOVES * (W - 1)


def run_shape_aware(out: str, settings: Settings = FULL, emit: Callable[[Dict[str, Any]], None] = _emit
                    ) -> List[Dict[str, Any]]:
    """40 shape-aware Gaussians on the horse silhouette, iso K = 3 and without bound."""
    from scipy import ndimage

    mask = horse_mask(settings.horse_width)
    dom = Domain.from_mask(torch.from_numpy(mask))
    t0 = time.perf_counter()
    basis = ShapeAwareGaussianBasis.from_mask(dom, n_centers=40)
    basis_secs = time.perf_counter() - t0
    src_px, dst_px = horse_handles(mask)
    src = dom.pixel_to_model(torch.from_numpy(src_px))
    dst = dom.pixel_to_model(torch.from_numpy(dst_px))
    # the shape less its outer 2 pixels: where the distortion between collocation points stays near K
    inner = Domain.from_mask(torch.from_numpy(ndimage.binary_erosion(mask, iterations=2)))
    recs, dfs = [], {}
    for K in (None, 3.0):
        d, secs = solve_case(basis, K, "iso", "arap", 1e-2, src, dst, collocation=settings.collocation)
        rec = case_record("shape_aware", "shape-aware gaussian 40", d, secs, src, dst, settings.dense_points,
                          max_points=settings.max_points,
                          extra={"energy": "E_pos + 1e-2 E_arap", "lam": 1e-2, "mask_px": int(mask.sum()),
                                 "basis_seconds": round(basis_secs, 3), "width": basis.width,
                                 "dense_inner_2px": dense_stats(d.pmap, "iso", settings.dense_points, inner),
                                 "certificate_note": "no gradient modulus is known for shape-aware Gaussians "
                                                     "(paper Sec. 6 defers it): the certificate cannot give "
                                                     "a number; distortion is only measured (collocation, dense)"})
        dfs[K] = d
        recs.append(rec)
    plt = pyplot()
    fig, axs = plt.subplots(2, 2, figsize=(11, 9.5))
    window = deformed_window([d.pmap for d in dfs.values()])
    cell = 8.0 / dom.scale * settings.horse_width / 128
    tex = lambda pre, alpha: checker_rgb(pre, cell)  # noqa: E731
    draw_panel(axs[0, 0], PlanarMap(basis), window, settings.px, tex, src, dst,
               "Source: 40 shape-aware Gaussian centres (cyan), handles", folds=False,
               points=basis.centers.numpy(), points_color="cyan")
    draw_panel(axs[0, 1], dfs[None].pmap, window, settings.px, tex, src, dst,
               panel_title("No constraints", recs[0]))
    draw_panel(axs[1, 0], dfs[3.0].pmap, window, settings.px, tex, src, dst,
               panel_title("Isometric K=3", recs[1]))
    heat = lambda pre, alpha: heat_rgb(dfs[3.0].pmap, pre, alpha, "iso", 3.0)  # noqa: E731
    r1 = recs[1]
    draw_panel(axs[1, 1], dfs[3.0].pmap, window, settings.px, heat, None, None,
               f"Isometric K=3: distortion (viridis 1 .. 3, yellow beyond)\n"
               f"max on Z {r1['collocation']['max_distortion']:.3f}, dense {r1['dense']['max_distortion']:.3f}, "
               f">= 2 px inside {r1['dense_inner_2px']['max_distortion']:.3f}")
    fig.suptitle("Shape-aware Gaussians (paper Fig. 11 setting) on skimage's horse (magenta: det J <= 0)")
    publish(fig, os.path.join(out, "shape_aware_horse.png"), recs, emit)
    return recs
