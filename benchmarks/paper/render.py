"""Rendering of the paper figures: the deformed texture drawn through the inverse map
(:func:`torchppm.deform_image` of the source coordinate field), checkerboard and distortion
colours, the folded region, handles, panel titles and saving a figure with its records.

Not a script: imported by the experiment modules of :mod:`benchmarks.paper` (needs matplotlib,
Agg backend).
"""
from __future__ import annotations

import math
import os
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch

from torchppm import PlanarMap, deform_image
from torchppm.distortion import determinant, measure as distortion

from .common import grid_for

__all__ = [
    "LIGHT",
    "DARK",
    "RED",
    "FOLD",
    "scaled_map",
    "preimages",
    "checker_rgb",
    "heat_rgb",
    "fold_image_points",
    "deformed_window",
    "draw_panel",
    "pyplot",
    "panel_title",
    "publish",
]

#: rendering colours (RGB in [0, 1])
LIGHT, DARK, RED = (0.93, 0.93, 0.88), (0.35, 0.45, 0.62), (0.85, 0.2, 0.15)
#: colour of the image of the folded region (det J <= 0)
FOLD = (1.0, 0.0, 1.0)


def scaled_map(pmap: PlanarMap, origin: Sequence[float], scale: Sequence[float]) -> PlanarMap:
    """``g = S (f - origin)`` with ``S = diag(scale)``: the same basis with coefficient columns
    scaled by ``S`` and affine part ``S [A | b - origin]`` (exact)."""
    S = torch.as_tensor(scale, dtype=torch.float64).reshape(1, 1, 2)
    c = pmap.coeffs.detach().to(torch.float64) * S
    a = pmap.affine.detach().to(torch.float64).clone()
    a[:, :, 2] -= torch.as_tensor(origin, dtype=torch.float64)
    return PlanarMap(pmap.basis, c, a * S.reshape(1, 2, 1))


def preimages(pmap: PlanarMap, window: Sequence[float], px_per_unit: float
              ) -> Tuple[np.ndarray, np.ndarray, Tuple[float, float, float, float]]:
    """``f^-1`` of the pixel centres of a canvas covering ``window = (x0, y0, x1, y1)`` (model
    units of the deformed plane), through :func:`torchppm.deform_image`.

    :func:`deform_image` draws on the frame ``[0, x_max] x [0, y_max]`` of the map's own domain,
    so the map is composed with ``y -> S (y - o)``, ``o = (x0, y0)``, ``S = diag(x_max / (x1 - x0),
    y_max / (y1 - y0))`` (exactly representable, :func:`scaled_map`), which sends the window
    onto the frame; the output resolution ``(h, w)`` is chosen for square canvas pixels of
    ``1 / px_per_unit``. The "image" is the source coordinate field (linear, so bilinear sampling
    returns ``f^-1(y)`` exactly). Returns ``pre: (h, w, 2)`` source points (model units),
    ``alpha: (h, w)`` (1 inside ``f(Omega)``, 0 outside) and the canvas extent
    ``(left, right, bottom, top)`` for ``imshow``.
    """
    x0, y0, x1, y1 = (float(v) for v in window)
    if not (x1 > x0 and y1 > y0):
        raise ValueError(f"window: expected (x0, y0, x1, y1) with x1 > x0, y1 > y0, got {window!r}")
    if not px_per_unit > 0:
        raise ValueError(f"px_per_unit: expected a positive number, got {px_per_unit!r}")
    dom = pmap.domain
    xm, ym = dom.extent
    w = max(8, int(round(px_per_unit * (x1 - x0))) + 1)
    h = max(8, int(round(px_per_unit * (y1 - y0))) + 1)
    xs, ys = dom.grid_axes(w, h)
    gy, gx = torch.meshgrid(ys, xs, indexing="ij")
    coords = torch.stack([gx, gy], 0)  # (2, h, w): the source point of each texture pixel
    g = scaled_map(pmap, (x0, y0), (xm / (x1 - x0), ym / (y1 - y0)))
    out = deform_image(coords, g, alpha=False)[0]  # (3, h, w)
    # output pixel (i, j) shows the canvas point (x0 + j (x1 - x0)/(w - 1), y0 + i (y1 - y0)/(h - 1))
    pre = out[:2].permute(1, 2, 0).numpy()
    alpha = out[2].numpy()
    px, py = (x1 - x0) / (w - 1), (y1 - y0) / (h - 1)
    extent = (x0 - 0.5 * px, x1 + 0.5 * px, y1 + 0.5 * py, y0 - 0.5 * py)
    return pre, alpha, extent


def checker_rgb(pre: np.ndarray, cell: float, special: Optional[Tuple[float, float, float, float]] = None
                ) -> np.ndarray:
    """Checkerboard colours ``(h, w, 3)`` at source points ``pre: (h, w, 2)`` (cells of ``cell``
    model units); ``special = (x0, y0, x1, y1)`` paints that source rectangle red."""
    k = (np.floor(pre[..., 0] / cell) + np.floor(pre[..., 1] / cell)).astype(np.int64) % 2
    rgb = np.where(k[..., None] == 0, np.array(LIGHT), np.array(DARK))
    if special is not None:
        a, b, c, d = special
        sel = (pre[..., 0] >= a) & (pre[..., 0] <= c) & (pre[..., 1] >= b) & (pre[..., 1] <= d)
        rgb[sel] = np.array(RED) * np.where(k[sel][:, None] == 0, 1.0, 0.7)
    return rgb


def heat_rgb(pmap: PlanarMap, pre: np.ndarray, alpha: np.ndarray, kind: str, vmax: float) -> np.ndarray:
    """``(h, w, 3)`` viridis colours of the distortion of ``pmap`` at the source points ``pre``."""
    import matplotlib

    pts = torch.from_numpy(pre.reshape(-1, 2).copy())
    ok = alpha.reshape(-1) > 0
    D = np.zeros(pts.shape[0])
    with torch.no_grad():
        if bool(ok.any()):
            D[ok] = distortion(pmap.jacobian(pts[torch.from_numpy(ok)]).detach(), kind).numpy()
    rgb = matplotlib.colormaps["viridis"](np.clip((D - 1.0) / max(vmax - 1.0, 1e-9), 0, 1))[:, :3]
    return rgb.reshape(pre.shape[0], pre.shape[1], 3)


def fold_image_points(pmap: PlanarMap, n: int = 400) -> np.ndarray:
    """``f(x)`` of the points of an ``n``-per-long-side source grid where ``det J <= 0``, ``(M, 2)``."""
    dom = pmap.domain
    nx, ny = grid_for(dom, n * n * min(dom.extent) / max(dom.extent))
    pts = dom.grid(nx, ny)
    if dom.mask is not None:
        pts = pts[dom.contains(pts)]
    with torch.no_grad():
        y, J = pmap.evaluate(pts)
    bad = determinant(J[0]) <= 0
    return y[0][bad].numpy()


def deformed_window(pmaps: Sequence[PlanarMap], pad: float = 0.04, samples: int = 400
                    ) -> Tuple[float, float, float, float]:
    """Bounding box ``(x0, y0, x1, y1)`` of the source domain and of every ``f(Omega)`` (sampled on
    a grid), widened by ``pad`` model units."""
    lo = np.array([math.inf, math.inf])
    hi = -lo
    for pm in pmaps:
        dom = pm.domain
        nx, ny = grid_for(dom, samples * samples * min(dom.extent) / max(dom.extent))
        pts = dom.grid(nx, ny)
        if dom.mask is not None:
            pts = pts[dom.contains(pts)]
        with torch.no_grad():
            y = pm(pts).reshape(-1, 2).numpy()
        lo = np.minimum(lo, np.minimum(y.min(0), pts.numpy().min(0)))
        hi = np.maximum(hi, np.maximum(y.max(0), pts.numpy().max(0)))
    return float(lo[0] - pad), float(lo[1] - pad), float(hi[0] + pad), float(hi[1] + pad)


def draw_panel(ax, pmap: PlanarMap, window, px: float, texture: Callable[[np.ndarray, np.ndarray], np.ndarray],
          src: Optional[torch.Tensor], dst: Optional[torch.Tensor], title: str, folds: bool = True,
          points: Optional[np.ndarray] = None, points_color: str = "yellow") -> None:
    """One panel: the deformed texture on a white canvas, the image of the boundary, the folded
    region (magenta), handles (yellow = where they went, red x = targets) and optional ``points``."""
    pre, alpha, extent = preimages(pmap, window, px)
    rgb = texture(pre, alpha)
    a = np.clip(alpha, 0, 1)[..., None]
    ax.imshow(rgb * a + (1.0 - a), extent=extent, interpolation="nearest")
    if folds:
        fp = fold_image_points(pmap)
        if len(fp):
            ax.scatter(fp[:, 0], fp[:, 1], s=1.5, c=[FOLD], alpha=0.6, linewidths=0, rasterized=True, zorder=3)
    dom = pmap.domain
    if dom.mask is None:  # image of the rectangle's boundary
        xm, ym = dom.extent
        t = torch.linspace(0, 1, 400, dtype=torch.float64)
        z, o = torch.zeros_like(t), torch.ones_like(t)
        loop = torch.cat([torch.stack([t * xm, z], 1), torch.stack([o * xm, t * ym], 1),
                          torch.stack([(1 - t) * xm, o * ym], 1), torch.stack([z, (1 - t) * ym], 1)])
        with torch.no_grad():
            b = pmap(loop).reshape(-1, 2).numpy()
        ax.plot(b[:, 0], b[:, 1], color="k", lw=0.8)
    if points is not None and len(points):
        ax.scatter(points[:, 0], points[:, 1], s=7, c=points_color, edgecolors="k", linewidths=0.3, zorder=4)
    if src is not None:
        with torch.no_grad():
            got = pmap(src).reshape(-1, 2).numpy()
        ax.scatter(got[:, 0], got[:, 1], s=22, c="yellow", edgecolors="k", linewidths=0.6, zorder=5)
        ax.scatter(dst[:, 0].numpy(), dst[:, 1].numpy(), s=30, c="red", marker="x", linewidths=1.2, zorder=6)
    x0, y0, x1, y1 = window
    ax.set_xlim(x0, x1)
    ax.set_ylim(y1, y0)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_title(title, fontsize=9)


def pyplot():
    """``matplotlib.pyplot`` with the non-interactive Agg backend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: str) -> str:
    """Write ``fig`` to ``path`` (130 dpi, parent folders made), close it; returns ``path``."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fig.savefig(path, dpi=130, bbox_inches="tight")
    pyplot().close(fig)
    return path


def _fmt(v: Optional[float], nd: int = 3) -> str:
    """``v`` with ``nd`` significant digits, ``"n/a"`` when missing or not finite."""
    return "n/a" if v is None or not math.isfinite(v) else f"{v:.{nd}g}"


def panel_title(label: str, rec: Dict[str, Any]) -> str:
    """Three-line panel title: ``label``, the dense max distortion and folds of ``rec``, and what
    its certificate proves."""
    cert = rec["certificate"]
    k = cert["k_max"]
    dense = rec["dense"]
    line2 = (f"max D {_fmt(dense['max_distortion'])}, folds {dense['folds']}")
    if isinstance(k, float):
        line3 = f"certified D <= {_fmt(k)}, injective" if cert["globally_injective"] else f"certified D <= {_fmt(k)}"
    elif cert["globally_injective"] is False:
        line3 = "fold proven: not injective"
    elif "modulus" in str(cert["reason"]):
        line3 = "no certificate (no modulus known)"
    else:
        line3 = f"not certified on {cert['grid_shape'][0]}x{cert['grid_shape'][1]} ({cert['method'].split()[0]} bound)"
    return f"{label}\n{line2}\n{line3}"


def publish(fig, path: str, recs: List[Dict[str, Any]], emit: Callable[[Dict[str, Any]], None]) -> None:
    """Save the figure and emit each record with its path."""
    path = _save(fig, path)
    for rec in recs:
        rec["figure"] = path
        emit(rec)
