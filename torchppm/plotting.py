"""Matplotlib figures (optional extra ``torchppm[plot]``): deformed grids, distortion and
det J heat maps, active sets, before/after panels. Every function writes a PNG and returns
nothing; the figure is closed afterwards."""
from __future__ import annotations

import os
from typing import Any, Dict, Optional, Sequence

import numpy as np
import torch

__all__ = [
    "plot_deformed_grid",
    "registration_figure",
    "deformation_figure",
    "certificate_figure",
    "qc_figure",
    "timing_figure",
]


def _plt():
    try:
        import matplotlib

        matplotlib.use("Agg", force=False)
        import matplotlib.pyplot as plt
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError("figures need matplotlib: pip install 'torchppm[plot]'") from exc
    return plt


def _img(t: Any) -> np.ndarray:
    a = t.detach().cpu().float().numpy() if isinstance(t, torch.Tensor) else np.asarray(t, dtype=np.float32)
    while a.ndim > 3:
        a = a[0]
    if a.ndim == 3:
        if a.shape[0] == 1:
            a = a[0]
        elif a.shape[0] == 2:  # grey + alpha -> RGBA
            a = np.stack([a[0], a[0], a[0], a[1]], -1)
        else:
            a = np.moveaxis(a[:4], 0, -1)
        a = np.clip(a, 0.0, 1.0) if a.ndim == 3 else a
    return a


def _on_display_range(images, reference):
    """``images`` with their intensities mapped to ``[0, 1]`` from
    :func:`torchppm.images.display_range` of ``reference`` (unchanged when that is ``(0, 1)``),
    so that they are drawn on one scale, the scale of the images written by the commands."""
    from .images import _to_unit, display_range

    def tensor(a):
        return a.detach().cpu().float() if isinstance(a, torch.Tensor) else torch.as_tensor(np.asarray(a, np.float32))

    lo, hi = display_range(*(tensor(r) for r in reference))
    return tuple(images) if (lo, hi) == (0.0, 1.0) else tuple(_to_unit(tensor(a), lo, hi) for a in images)


def _save(fig, path: str) -> None:
    d = os.path.dirname(os.path.abspath(path))
    os.makedirs(d, exist_ok=True)
    tmp = path + ".tmp.png"
    fig.savefig(tmp, dpi=110, bbox_inches="tight")
    os.replace(tmp, path)
    _plt().close(fig)


def plot_deformed_grid(ax, pmap, lines: int = 21, samples: int = 200, color: str = "k",
                       pixels: bool = True, batch: int = 0) -> None:
    """Draw the image of a regular grid of ``lines x lines`` lines under the map on ``ax``.

    >>> from torchppm import BSplineBasis, Domain, PlanarMap
    >>> plt = _plt()  # the Agg backend: no display needed
    >>> fig, ax = plt.subplots()
    >>> plot_deformed_grid(ax, PlanarMap(BSplineBasis(Domain.from_shape(16, 16), 5)), lines=3, samples=5)
    >>> len(ax.lines); plt.close(fig)
    6
    """
    dom = pmap.domain
    xm, ym = dom.extent
    t = torch.linspace(0, 1, samples, dtype=torch.float64)
    s = dom.scale if pixels else 1.0
    with torch.no_grad():
        for v in torch.linspace(0, 1, lines, dtype=torch.float64):
            for pts in (torch.stack([t * xm, torch.full_like(t, float(v) * ym)], -1),
                        torch.stack([torch.full_like(t, float(v) * xm), t * ym], -1)):
                y = pmap.evaluate(pts)[0][batch].cpu().numpy() * s
                ax.plot(y[:, 0], y[:, 1], color=color, lw=0.6)
    ax.set_aspect("equal")
    ax.invert_yaxis() if not ax.yaxis_inverted() else None


def _det_map(pmap, batch: int = 0) -> np.ndarray:
    from .distortion import determinant

    xs, ys = pmap.domain.grid_axes(pmap.domain.width, pmap.domain.height)
    with torch.no_grad():
        _, J = pmap.evaluate_grid(xs, ys)
    return determinant(J[batch]).cpu().numpy()


def _dist_map(pmap, kind: str, res: int = 256, batch: int = 0) -> np.ndarray:
    from .distortion import measure as distortion

    xm, ym = pmap.domain.extent
    nx = res if xm >= ym else max(2, int(res * xm / ym))
    ny = res if ym >= xm else max(2, int(res * ym / xm))
    xs, ys = pmap.domain.grid_axes(nx, ny)
    with torch.no_grad():
        _, J = pmap.evaluate_grid(xs, ys)
    return distortion(J[batch], kind).cpu().numpy()


def registration_figure(path: str, fixed, moving, warped, pmap, batch: int = 0,
                        title: Optional[str] = None) -> None:
    """Fixed, moving, warped, |fixed - moving|, |fixed - warped|, deformed grid, det J.

    >>> import tempfile
    >>> from torchppm import BSplineBasis, Domain, PlanarMap
    >>> m = PlanarMap(BSplineBasis(Domain.from_shape(16, 16), 5))
    >>> img = torch.rand(16, 16, generator=torch.Generator().manual_seed(0))
    >>> p = os.path.join(tempfile.mkdtemp(), "reg.png"); registration_figure(p, img, img, img, m)
    >>> os.path.isfile(p)
    True
    """
    plt = _plt()
    f, m, w = (_img(a) for a in _on_display_range((fixed, moving, warped), (fixed, moving)))
    fig, axs = plt.subplots(2, 4, figsize=(16, 8))
    for ax, im, name in zip(axs[0], (f, m, w), ("fixed", "moving", "warped = moving(f(x))")):
        ax.imshow(im, cmap="gray", vmin=0, vmax=1)
        ax.set_title(name)
    axs[0, 3].imshow(np.abs(f - m) if f.shape == m.shape else m, cmap="magma")
    axs[0, 3].set_title("|fixed - moving|")
    axs[1, 0].imshow(np.abs(f - w) if f.shape == w.shape else w, cmap="magma")
    axs[1, 0].set_title("|fixed - warped|")
    axs[1, 1].imshow(m, cmap="gray", vmin=0, vmax=1, alpha=0.5)
    plot_deformed_grid(axs[1, 1], pmap, batch=batch, color="tab:blue")
    axs[1, 1].set_title("f(grid) over moving")
    det = _det_map(pmap, batch)
    im = axs[1, 2].imshow(det, cmap="RdBu", vmin=min(0.0, det.min()), vmax=max(2.0, det.max()))
    axs[1, 2].set_title(f"det J (min {det.min():.3f})")
    fig.colorbar(im, ax=axs[1, 2], fraction=0.046)
    dm = _dist_map(pmap, "iso", batch=batch)
    im2 = axs[1, 3].imshow(dm, cmap="viridis")
    axs[1, 3].set_title(f"isometric distortion (max {np.nanmax(dm):.3f})")
    fig.colorbar(im2, ax=axs[1, 3], fraction=0.046)
    for ax in axs.flat:
        ax.set_xticks([])
        ax.set_yticks([])
    if title:
        fig.suptitle(title)
    _save(fig, path)


def deformation_figure(path: str, image, result, pmap, src_px: np.ndarray, dst_px: np.ndarray,
                       kind: str = "iso", active_px: Optional[np.ndarray] = None,
                       title: Optional[str] = None) -> None:
    """Source with handles, deformed result, distortion heat map with the active points.

    >>> import tempfile
    >>> from torchppm import BSplineBasis, Domain, PlanarMap
    >>> m = PlanarMap(BSplineBasis(Domain.from_shape(16, 16), 5))
    >>> img, pts = torch.rand(16, 16, generator=torch.Generator().manual_seed(0)), np.array([[4.0, 4.0]])
    >>> p = os.path.join(tempfile.mkdtemp(), "def.png"); deformation_figure(p, img, img, m, pts, pts + 1)
    >>> os.path.isfile(p)
    True
    """
    plt = _plt()
    image, result = _on_display_range((image, result), (image,))
    fig, axs = plt.subplots(1, 3, figsize=(15, 5))
    axs[0].imshow(_img(image), cmap="gray", vmin=0, vmax=1)
    axs[0].scatter(src_px[:, 0], src_px[:, 1], c="yellow", s=30, edgecolors="k", label="source")
    axs[0].scatter(dst_px[:, 0], dst_px[:, 1], c="red", s=30, marker="x", label="target")
    for p, q in zip(src_px, dst_px):
        axs[0].annotate("", q, p, arrowprops=dict(arrowstyle="->", color="red"))
    axs[0].legend(loc="lower right", fontsize=8)
    axs[0].set_title("source and handles")
    r = _img(result)
    axs[1].imshow(r if r.ndim == 2 else np.clip(r, 0, 1), cmap="gray", vmin=0, vmax=1)
    axs[1].scatter(dst_px[:, 0], dst_px[:, 1], c="red", s=20, marker="x")
    axs[1].set_title("deformed")
    dm = _dist_map(pmap, kind)
    im = axs[2].imshow(dm, cmap="viridis", extent=(0, pmap.domain.width - 1, pmap.domain.height - 1, 0))
    if active_px is not None and len(active_px):
        axs[2].scatter(active_px[:, 0], active_px[:, 1], c="yellow", s=8, label="active set")
        axs[2].legend(loc="lower right", fontsize=8)
    axs[2].set_title(f"{kind} distortion on the source (max {np.nanmax(dm):.3f})")
    fig.colorbar(im, ax=axs[2], fraction=0.046)
    if title:
        fig.suptitle(title)
    _save(fig, path)


def certificate_figure(path: str, pmap, kind: str = "iso", image=None, title: Optional[str] = None) -> None:
    """Deformed grid (over the warped image when given) and the distortion heat map.

    >>> import tempfile
    >>> from torchppm import BSplineBasis, Domain, PlanarMap
    >>> p = os.path.join(tempfile.mkdtemp(), "cert.png")
    >>> certificate_figure(p, PlanarMap(BSplineBasis(Domain.from_shape(16, 16), 5)), title="identity")
    >>> os.path.isfile(p)
    True
    """
    plt = _plt()
    fig, axs = plt.subplots(1, 2, figsize=(11, 5))
    if image is not None:
        axs[0].imshow(_img(image), cmap="gray", vmin=0, vmax=1, alpha=0.6)
    plot_deformed_grid(axs[0], pmap)
    axs[0].set_title("image of a regular grid")
    dm = _dist_map(pmap, kind)
    im = axs[1].imshow(dm, cmap="viridis")
    axs[1].set_title(f"{kind} distortion (max {np.nanmax(dm):.3f})")
    fig.colorbar(im, ax=axs[1], fraction=0.046)
    if title:
        fig.suptitle(title)
    _save(fig, path)


def qc_figure(path: str, det: np.ndarray, title: Optional[str] = None) -> None:
    """det J map (folds outlined) and its histogram, for a field from any tool.

    >>> import tempfile
    >>> det = np.ones((8, 8)); det[2:4, 2:4] = -0.5  # a folded patch
    >>> p = os.path.join(tempfile.mkdtemp(), "qc.png"); qc_figure(p, det)
    >>> os.path.isfile(p)
    True
    """
    plt = _plt()
    d = np.asarray(det, dtype=np.float64)
    while d.ndim > 2:
        d = d[0]
    fig, axs = plt.subplots(1, 2, figsize=(11, 4.5))
    lim = max(1.0, float(np.nanmax(np.abs(d - 1.0))))
    im = axs[0].imshow(d, cmap="RdBu", vmin=1 - lim, vmax=1 + lim)
    if (d <= 0).any():
        axs[0].contour(d <= 0, levels=[0.5], colors="k", linewidths=0.8)
    fig.colorbar(im, ax=axs[0], fraction=0.046)
    axs[0].set_title(f"det J (folds: {int((d <= 0).sum())})")
    axs[1].hist(d.ravel(), bins=100, color="tab:gray")
    axs[1].axvline(0.0, color="r", lw=1)
    axs[1].set_title("det J histogram")
    if title:
        fig.suptitle(title)
    _save(fig, path)


def timing_figure(path: str, timings: Sequence[Dict[str, Any]], labels: Sequence[str],
                  title: Optional[str] = None) -> None:
    """Where registrations' wall time went, one horizontal stacked bar per run: the affine stage,
    per level its steps without the bound and the bound (projections and checks, hatched), the
    certificate and the rest; ``timings`` are
    :meth:`~torchppm.registration.result.RegistrationResult.timing` dicts, ``labels`` their names.

    >>> import tempfile
    >>> t = {"levels": [{"level": 0, "steps": 3, "seconds": 0.2, "bound_seconds": 0.05, "projections": 1}],
    ...      "affine_seconds": 0.0, "certificate_seconds": 0.01, "other_seconds": 0.02}
    >>> p = os.path.join(tempfile.mkdtemp(), "t.png"); timing_figure(p, [t, t], ["a", "b"])
    >>> os.path.isfile(p)
    True
    """
    if not isinstance(timings, (list, tuple)) or not all(isinstance(t, dict) and "levels" in t for t in timings):
        raise TypeError("timings: expected a list of RegistrationResult.timing() dicts")
    if not isinstance(labels, (list, tuple)) or not all(isinstance(x, str) for x in labels):
        raise TypeError("labels: expected a list of strings")
    if len(timings) != len(labels):
        raise ValueError(f"labels: expected {len(timings)} (one per timing), got {len(labels)}")
    plt = _plt()
    colors = plt.get_cmap("tab10").colors
    fig, ax = plt.subplots(figsize=(9, 0.6 * len(timings) + 1.6))
    shown = set()

    def bar(y: int, left: float, width: float, name: str, **kw: Any) -> float:
        ax.barh(y, width, left=left, label=None if name in shown else name, **kw)
        shown.add(name)
        return left + width

    for y, t in enumerate(timings):
        left = bar(y, 0.0, t.get("affine_seconds", 0.0), "affine stage", color="tab:gray")
        for lv in t["levels"]:
            c = colors[lv["level"] % len(colors)]
            left = bar(y, left, lv["seconds"] - lv["bound_seconds"], f"level {lv['level']} steps", color=c)
            left = bar(y, left, lv["bound_seconds"], f"level {lv['level']} bound", color=c, hatch="//",
                       edgecolor="k", alpha=0.6)
        left = bar(y, left, t["certificate_seconds"], "certificate", color="k")
        bar(y, left, t["other_seconds"], "rest", color="lightgray")
    ax.set_yticks(range(len(timings)))
    ax.set_yticklabels(labels)
    ax.invert_yaxis()
    ax.set_xlabel("wall seconds")
    ax.legend(fontsize=7, ncol=4, loc="lower center", bbox_to_anchor=(0.5, 1.0))
    if title:
        ax.set_title(title, pad=40)
    _save(fig, path)
