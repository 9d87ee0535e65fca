"""Reproduce the experiments of Poranne & Lipman, "Provably Good Planar Mappings" (2014).

Experiments (one JSON line per map on stdout, PNG figures under ``--out``):

* ``fig5``: a 64 x 256 px bar, 6 x 6 cubic B-splines, ``E_pos + 1e-2 E_arap``; the left end is
  fixed and the right end is turned by 180 degrees back over the bar (a U). Isometric and
  conformal bounds ``K = 2, 3, 4`` and no bound. The unconstrained map folds; the bounded ones
  are certified injective.
* ``fig3_6``: the active set ``Z' u Z''`` (yellow) over the distortion of the bar (iso, K = 2)
  at three stages of an interactive session -- the right end turned rigidly by 60, 120 and 180
  degrees, each solve warm-started from the last -- and the unconstrained map with its fold
  (magenta) for comparison (paper Figs. 3 and 6).
* ``fig8``: a square, 25 thin-plate splines on a 5 x 5 lattice, two middle points rotated by
  150 degrees about the centre, eight boundary points fixed, ``E_pos + lam E_bh`` with
  ``lam = 1e-3``: in our model units (1 unit = the image side) the paper's ``1e-1`` makes the
  biharmonic term dominate and the handles are not followed at all, so 1e-3 is used (stated in
  every line as ``lam`` with ``lam_paper = 0.1``). No bound folds; ``K = 3, 5`` do not.
* ``shape_aware``: the horse silhouette of ``skimage.data.horse()`` (``False`` = the horse),
  downsampled to 128 px wide, 40 shape-aware Gaussians, iso ``K = 3`` (and no bound) with
  the hind feet fixed, a front foot lifted forward and the head lowered. No gradient modulus is
  known for this basis (the paper defers it), so the certificate cannot give a number; the
  distortion is reported on the collocation points and on a dense grid inside the shape.

Every line holds: the distortion ``K`` enforced on the collocation points (``null`` =
unconstrained), the solve (steps, seconds, largest handle residual in pixels), max distortion /
min ``det J`` / fold count (``det J <= 0``) on the collocation points and on a dense grid of
about 1e6 points, the certificate (``Deformer.certify``: strategy 2 for ``K_max = 2 K`` on the
grid the local bound needs, or the grid capped at 6000^2 when that is larger), and the grid size
per (long) side that strategy 2 (eq. 14 / 15) needs for ``K_max = 2 K`` with the paper's modulus
(eq. 9) and with the local B-spline bound, plus the grid each needs for injectivity alone
(``K_max -> inf``: ``omega(h) < 1/K`` iso, ``omega(h) < delta`` conf). ``at_paper_grid`` certifies
on the grid the paper reports (3000 per side for Fig. 5, 6000 for Fig. 8) with both bounds,
next to the numbers the paper gives for it.

Usage: ``python benchmarks/paper_figures.py [--quick] [--out DIR] [--threads N] [--only NAME ...]``.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import logging
import math
import os
import time
from dataclasses import dataclass
from typing import Any, Callable, Dict, Iterator, List, Optional, Sequence, Tuple

import numpy as np
import torch

from torchppm import BSplineBasis, Deformer, Domain, PlanarMap, ShapeAwareGaussianBasis, TPSBasis
from torchppm import certificate as C
from torchppm.deform import deform_image
from torchppm.distortion import determinant, measure as distortion

__all__ = [
    "BAR_SHAPE",
    "SQUARE_SHAPE",
    "TPS_LAM",
    "PAPER_LAM_BH",
    "ACCEPT_ALMOST",
    "rotation",
    "bar_handles",
    "tps_handles",
    "horse_mask",
    "horse_handles",
    "solve_case",
    "dense_stats",
    "collocation_stats",
    "handle_residual_px",
    "grid_needed",
    "certificate_summary",
    "certify_case",
    "at_paper_grid",
    "case_record",
    "preimages",
    "checker_rgb",
    "fold_image_points",
    "deformed_window",
    "Settings",
    "FULL",
    "QUICK",
    "run_fig5",
    "run_fig3_6",
    "run_fig8",
    "run_shape_aware",
    "main",
]

log = logging.getLogger("paper_figures")

#: the bar of Fig. 5 (H, W) pixels: 4:1
BAR_SHAPE = (64, 256)
#: the square of Fig. 8 (H, W) pixels
SQUARE_SHAPE = (101, 101)
#: biharmonic weight used for Fig. 8 in model units; the paper's value (its own units) is 1e-1
TPS_LAM = 1e-3
PAPER_LAM_BH = 1e-1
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
#: rendering colours (RGB in [0, 1])
LIGHT, DARK, RED = (0.93, 0.93, 0.88), (0.35, 0.45, 0.62), (0.85, 0.2, 0.15)
#: colour of the image of the folded region (det J <= 0)
FOLD = (1.0, 0.0, 1.0)


# ============================================================================ set-ups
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


#: horse handles as fractions of the mask's (W, H) and their displacements (fractions of W):
#: hind feet fixed, a front foot lifted forward, muzzle and ear lowered, the back fixed
_HORSE_HANDLES = np.array([[0.125, 0.95], [0.30, 0.95], [0.69, 0.95], [0.97, 0.26], [0.89, 0.04],
                           [0.47, 0.38]])
_HORSE_MOVES = np.array([[0.0, 0.0], [0.0, 0.0], [0.11, -0.095], [-0.05, 0.14], [0.05, 0.095],
                         [0.0, 0.0]])


def horse_handles(mask: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Handles ``src_px, dst_px: (6, 2)`` (x, y) pixels for the horse mask: the requested points
    snapped to the nearest mask pixel centre, then moved (see ``_HORSE_MOVES``)."""
    from scipy import ndimage

    m = np.asarray(mask, dtype=bool)
    if m.ndim != 2 or not m.any():
        raise ValueError("mask: expected a non-empty (H, W) bool mask")
    H, W = m.shape
    rows, cols = ndimage.distance_transform_edt(~m, return_indices=True)[1]
    want = np.rint(_HORSE_HANDLES * [W - 1, H - 1]).astype(int)
    src = np.stack([cols[want[:, 1], want[:, 0]], rows[want[:, 1], want[:, 0]]], 1).astype(np.float64)
    return src, src + _HORSE_MOVES * (W - 1)


# ============================================================================ solve and measure
@contextlib.contextmanager
def _num_threads(n: int) -> Iterator[None]:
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
    with _num_threads(1):
        d = Deformer(basis, K=K, kind=kind, energy=energy, lam=lam, **kw)
        t = time.perf_counter()
        d.solve(src, dst)
        secs = time.perf_counter() - t
    return d, secs


def _grid_for(domain: Domain, points: int) -> Tuple[int, int]:
    """``(nx, ny)`` of a regular grid of about ``points`` points with square cells."""
    xm, ym = domain.extent
    nx = max(2, int(round(math.sqrt(points * xm / ym))))
    ny = max(2, int(round(math.sqrt(points * ym / xm))))
    return nx, ny


def dense_stats(pmap: PlanarMap, kind: str = "iso", points: int = 1_000_000,
                domain: Optional[Domain] = None) -> Dict[str, Any]:
    """Distortion and ``det J`` of ``pmap`` (``B = 1``) on a dense regular grid of the domain.

    The Jacobian planes come from ``basis.iter_grid_planes`` in tiles of at least 64 rows, plus
    the affine part ``A``; a masked ``domain`` (default the map's) keeps only the grid points
    inside it (it must share the map's model frame).

    Returns ``grid: [ny, nx]``, ``points`` (inside the domain), ``max_distortion`` (``inf`` at a
    fold), ``max_distortion_unfolded`` (over points with ``det J > 0``), ``min_det``, ``folds``
    (points with ``det J <= 0``) and ``fold_regions`` (8-connected components of those points).
    """
    from scipy import ndimage

    if not isinstance(pmap, PlanarMap) or pmap.batch_size != 1:
        raise ValueError("pmap: expected a PlanarMap with batch size 1")
    dom = pmap.domain if domain is None else domain
    if not isinstance(dom, Domain) or dom.shape != pmap.domain.shape:
        raise ValueError("domain: expected a Domain with the map's model frame (same (H, W))")
    if isinstance(points, bool) or not isinstance(points, (int, np.integer)) or int(points) < 4:
        raise ValueError(f"points: expected an integer >= 4, got {points!r}")
    nx, ny = _grid_for(dom, int(points))
    xs, ys = dom.grid_axes(nx, ny)
    keep = None
    if dom.mask is not None:
        gy, gx = torch.meshgrid(ys, xs, indexing="ij")
        keep = dom.contains(torch.stack([gx, gy], -1))  # (ny, nx)
    c = pmap.coeffs.detach().to(torch.float64)
    A = pmap.affine.detach().to(torch.float64)[0, :, :2]
    rows = max(64, (1 << 20) // nx)
    folded = np.zeros((ny, nx), dtype=bool)
    dmax, dmax_ok, det_min, n_in = -math.inf, -math.inf, math.inf, 0
    with torch.no_grad():
        for sl, _, Jp in pmap.basis.iter_grid_planes(c, xs, ys, rows, order=1, values=False):
            J = Jp[0].permute(2, 3, 0, 1) + A  # (r, nx, 2, 2), J[..., i, j] = d f_i / d x_j
            D, det = distortion(J, kind), determinant(J)
            k = torch.ones_like(det, dtype=torch.bool) if keep is None else keep[sl]
            if not bool(k.any()):
                continue
            folded[sl] = ((det <= 0) & k).numpy()
            D, det = D[k], det[k]
            n_in += int(D.numel())
            dmax = max(dmax, float(D.max()))
            det_min = min(det_min, float(det.min()))
            ok = det > 0
            if bool(ok.any()):
                dmax_ok = max(dmax_ok, float(D[ok].max()))
    regions = int(ndimage.label(folded, structure=np.ones((3, 3), dtype=bool))[1])
    return {"grid": [ny, nx], "points": n_in, "max_distortion": dmax, "max_distortion_unfolded": dmax_ok,
            "min_det": det_min, "folds": int(folded.sum()), "fold_regions": regions}


def collocation_stats(deformer: Deformer) -> Dict[str, Any]:
    """Distortion of the current map on the collocation points ``Z`` of the deformer."""
    coll = deformer.collocation
    J = coll.jacobians(deformer.pmap)[0]
    D = distortion(J, deformer.kind)
    det = determinant(J)
    return {"points": int(coll.M), "fill_distance": float(coll.fill_distance),
            "max_distortion": float(D.max()), "min_det": float(det.min()), "folds": int((det <= 0).sum()),
            "active": int(deformer.active_points().shape[0])}


def handle_residual_px(pmap: PlanarMap, src: torch.Tensor, dst: torch.Tensor) -> float:
    """Largest ``|f(src) - dst|`` over the handles, in pixels of the map's domain."""
    with torch.no_grad():
        r = torch.linalg.vector_norm(pmap(src).reshape(-1, 2) - dst, dim=-1)
    return float(r.max()) * pmap.domain.scale


def _moduli(pmap: PlanarMap) -> Dict[str, Tuple[Optional[C.Modulus], str]]:
    """``{"paper": (eq. 9 modulus, name), "local": (local B-spline bound or eq. 9 fallback, name)}``;
    ``(None, reason)`` where no modulus is known for the basis."""
    basis, c = pmap.basis, pmap.coeffs.detach().to(torch.float64)
    if not basis.has_modulus:
        why = f"no gradient modulus is known for basis {basis.name!r}"
        return {"paper": (None, why), "local": (None, why)}
    paper = C.paper_modulus(basis, c)[0]
    if isinstance(basis, BSplineBasis):
        return {"paper": (paper, "paper eq. 9"), "local": (C.local_modulus(basis, c)[0], "local B-spline")}
    return {"paper": (paper, "paper eq. 9"),
            "local": (paper, f"paper eq. 9 (fallback: no local bound for basis {basis.name!r})")}


def _n_per_side(domain: Domain, h: Optional[float]) -> Tuple[Optional[int], Optional[int]]:
    """Points per long side and in total of the rectangle grid with fill distance ``<= h``
    (spacing ``sqrt(2) h``, as :func:`torchppm.certify` builds it)."""
    if h is None or not h > 0:
        return None, None
    if not math.isfinite(h):
        return 2, 4
    step = math.sqrt(2.0) * h
    xm, ym = domain.extent
    nx = int(math.ceil(xm / step - 1e-9)) + 1
    ny = int(math.ceil(ym / step - 1e-9)) + 1
    return max(nx, ny), nx * ny


def grid_needed(pmap: PlanarMap, K: float, K_max: float, kind: str = "iso",
                delta: Optional[float] = None) -> Dict[str, Any]:
    """Strategy 2 with each modulus (eq. 14 iso, eq. 15 conf): the fill distance ``h`` that proves
    ``K_max`` everywhere from ``D <= K`` on the points, and the grid it needs (points per long
    side, total); and the same for injectivity alone (``K_max -> inf``: ``omega(h) < 1/K`` iso,
    ``omega(h) < delta`` conf). ``delta``: the conformal ``sigma`` bound (conf only)."""
    out: Dict[str, Any] = {"K": K, "K_max": K_max}
    dom = pmap.domain
    for name, (mod, label) in _moduli(pmap).items():
        if mod is None:
            out[name] = {"modulus": None, "reason": label}
            continue
        r = C.strategy2(K, K_max, mod, kind, delta)
        y_inj = 1.0 / K if kind == "iso" else float(delta)  # eq. 14 / 15 in the limit K_max -> inf
        h_inj = mod.inverse(y_inj)
        h_inj = h_inj * (1.0 - 1e-9)  # strict: omega(h) < y
        n, pts = _n_per_side(dom, r.value)
        n_inj, pts_inj = _n_per_side(dom, h_inj if h_inj > 0 else None)
        out[name] = {"modulus": label, "h": r.value, "n_per_side": n, "points": pts,
                     "reason": r.reason, "h_injectivity": h_inj, "n_per_side_injectivity": n_inj,
                     "points_injectivity": pts_inj}
    return out


def certificate_summary(cert: Any, how: str) -> Dict[str, Any]:
    """The fields of a :class:`torchppm.certificate.Certificate` the report needs."""
    d = cert.as_dict()
    keys = ("certified", "k_max", "k_max_paper", "locally_injective", "globally_injective", "fill_distance",
            "method", "grid_shape", "points_evaluated", "max_distortion_on_points", "min_det_on_points",
            "reason", "injectivity_reason", "seconds")
    out = {k: d[k] for k in keys}
    out["grid"] = how
    return out


def certify_case(deformer: Deformer, K_max: Optional[float], max_points: int = MAX_POINTS) -> Tuple[Any, str]:
    """Certificate of the deformer's map.

    ``K`` enforced: strategy 2 for ``K_max`` with the local modulus when its grid fits in
    ``max_points``, else strategy 1 on the automatic grid (capped at ``max_points``).
    Unconstrained (``K_max=None``): strategy 1 on the collocation fill distance, which proves a fold.
    Returns ``(certificate, description of the grid)``.
    """
    if K_max is None or deformer.K is None:
        h = deformer.collocation.fill_distance
        return deformer.certify(strategy=1, h=h), f"strategy 1 at the collocation fill distance h={h:.4g}"
    need = grid_needed(deformer.pmap, deformer.K, K_max, deformer.kind,
                       deformer.delta if deformer.kind == "conf" else None)["local"]
    if need.get("points") is not None and need["points"] <= max_points:
        return (deformer.certify(K_max=K_max, strategy=2, max_points=max_points),
                f"strategy 2, K_max={K_max:g}, local modulus")
    return (deformer.certify(strategy=1, max_points=max_points),
            f"strategy 1, automatic grid (the strategy-2 grid exceeds max_points={max_points})")


def at_paper_grid(deformer: Deformer, n: int, experiment: str) -> Dict[str, Any]:
    """Certify on the grid of ``n`` points per long side (the paper's) with the local bound; the
    same measurement with the paper's modulus is ``k_max_paper``. Adds the paper's number."""
    dom = deformer.basis.domain
    step = max(dom.extent) / (int(n) - 1)
    kw: Dict[str, Any] = {"delta": deformer.delta} if deformer.kind == "conf" else {}
    cert = C.certify(deformer.pmap, dom, K=deformer.K, kind=deformer.kind, h=step / math.sqrt(2.0),
                     method="local", boundary=False, max_points=10 ** 9, **kw)
    return {"n_per_side": int(n), "grid_shape": list(cert.grid_shape), "k_max_local": cert.k_max,
            "k_max_paper": cert.k_max_paper, "method": cert.method, "reason": cert.reason,
            "paper_reported_k_max": PAPER_REPORTED.get((experiment, deformer.kind, deformer.K)),
            "seconds": round(cert.seconds, 3)}


def case_record(experiment: str, basis_label: str, deformer: Deformer, seconds: float,
                src: torch.Tensor, dst: torch.Tensor, dense_points: int, K_max_factor: float = 2.0,
                paper_n: Optional[int] = None, max_points: int = MAX_POINTS,
                extra: Optional[Dict[str, Any]] = None) -> Dict[str, Any]:
    """Everything one JSON line reports for a solved case (see the module docstring)."""
    K, kind, pm = deformer.K, deformer.kind, deformer.pmap
    rec: Dict[str, Any] = {"experiment": experiment, "basis": basis_label, "n_basis": deformer.basis.n,
                           "domain_px": list(deformer.basis.domain.shape), "kind": kind, "K": K}
    if kind == "conf":
        rec["delta"] = deformer.delta
    rec["solve"] = {"steps": len(deformer.reports), "seconds": round(seconds, 3), "converged": deformer.converged,
                    "kept_previous": deformer.kept_previous,
                    "handle_residual_max_px": handle_residual_px(pm, src, dst)}
    rec["collocation"] = collocation_stats(deformer)
    rec["dense"] = dense_stats(pm, kind, dense_points)
    K_max = None if K is None else K_max_factor * K
    if pm.basis.has_modulus:
        cert, how = certify_case(deformer, K_max, max_points)
        rec["certificate"] = certificate_summary(cert, how)
    else:
        cert = C.certify(pm, pm.basis.domain, K=3.0 if K is None else K, kind=kind, max_points=max_points)
        rec["certificate"] = certificate_summary(cert, "none: the basis has no known gradient modulus")
    if K is None:
        rec["grid_needed"] = {"K_max": None, "reason": "unconstrained: det J <= 0 on the collocation points, "
                              "no grid certifies a map with a fold"}
    else:
        rec["grid_needed"] = grid_needed(pm, K, K_max, kind, deformer.delta if kind == "conf" else None)
        if paper_n is not None and pm.basis.has_modulus:
            rec["at_paper_grid"] = at_paper_grid(deformer, paper_n, experiment)
    if extra:
        rec.update(extra)
    return rec


# ============================================================================ rendering
def _scaled_map(pmap: PlanarMap, origin: Sequence[float], scale: Sequence[float]) -> PlanarMap:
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
    y_max / (y1 - y0))`` (exactly representable, :func:`_scaled_map`), which sends the window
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
    g = _scaled_map(pmap, (x0, y0), (xm / (x1 - x0), ym / (y1 - y0)))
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


def _heat_rgb(pmap: PlanarMap, pre: np.ndarray, alpha: np.ndarray, kind: str, vmax: float) -> np.ndarray:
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
    nx, ny = _grid_for(dom, n * n * min(dom.extent) / max(dom.extent))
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
        nx, ny = _grid_for(dom, samples * samples * min(dom.extent) / max(dom.extent))
        pts = dom.grid(nx, ny)
        if dom.mask is not None:
            pts = pts[dom.contains(pts)]
        with torch.no_grad():
            y = pm(pts).reshape(-1, 2).numpy()
        lo = np.minimum(lo, np.minimum(y.min(0), pts.numpy().min(0)))
        hi = np.maximum(hi, np.maximum(y.max(0), pts.numpy().max(0)))
    return float(lo[0] - pad), float(lo[1] - pad), float(hi[0] + pad), float(hi[1] + pad)


def _draw(ax, pmap: PlanarMap, window, px: float, texture: Callable[[np.ndarray, np.ndarray], np.ndarray],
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


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: str) -> str:
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fig.savefig(path, dpi=130, bbox_inches="tight")
    _plt().close(fig)
    return path


def _fmt(v: Optional[float], nd: int = 3) -> str:
    return "n/a" if v is None or not math.isfinite(v) else f"{v:.{nd}g}"


def _panel_title(label: str, rec: Dict[str, Any]) -> str:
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


# ============================================================================ experiments
def _emit(rec: Dict[str, Any]) -> None:
    print(json.dumps(_json_safe(rec), allow_nan=False), flush=True)


def _json_safe(v: Any) -> Any:
    if isinstance(v, float):
        return v if math.isfinite(v) else ("inf" if v > 0 else "-inf" if v < 0 else "nan")
    if isinstance(v, dict):
        return {str(k): _json_safe(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_json_safe(x) for x in v]
    if isinstance(v, (np.floating, np.integer)):
        return _json_safe(v.item())
    return v


@dataclass(frozen=True)
class Settings:
    """Resolutions of a run.

    Attributes:
        collocation: collocation points per long side of ``Z`` (paper: 200).
        dense_points: points of the dense evaluation grid (about; square cells).
        px: canvas pixels per model unit of the figures.
        paper_n_cap: cap on the paper's grid (3000 / 6000 per side) for ``at_paper_grid``.
        max_points: cap on the certificate grid (:func:`certify_case`).
        horse_width: width of the horse mask in pixels.
    """

    collocation: int = 200
    dense_points: int = 1_000_000
    px: int = 400
    paper_n_cap: Optional[int] = None
    max_points: int = MAX_POINTS
    horse_width: int = 128

    def paper_n(self, experiment: str) -> int:
        n = PAPER_GRID[experiment]
        return n if self.paper_n_cap is None else min(n, int(self.paper_n_cap))


#: the full run (the paper's resolutions)
FULL = Settings()
#: a smoke run (``--quick``)
QUICK = Settings(collocation=80, dense_points=40_000, px=90, paper_n_cap=600, max_points=1_000_000,
                 horse_width=64)


def _publish(fig, path: str, recs: List[Dict[str, Any]], emit: Callable[[Dict[str, Any]], None]) -> None:
    """Save the figure and emit each record with its path."""
    path = _save(fig, path)
    for rec in recs:
        rec["figure"] = path
        emit(rec)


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
    plt = _plt()
    fig, axs = plt.subplots(2, 4, figsize=(17, 7.4), gridspec_kw={"hspace": 0.45, "wspace": 0.06})
    window = deformed_window([d.pmap for d in dfs.values()])
    cell = dom.extent[1] / 4
    tex = lambda pre, alpha: checker_rgb(pre, cell)  # noqa: E731
    _draw(axs[0, 0], PlanarMap(dfs[("iso", None)].basis), window, settings.px, tex, src, dst,
          "Source (yellow: handles, red x: targets)", folds=False)
    order = [(0, 1, "conf", 2.0), (0, 2, "conf", 3.0), (0, 3, "conf", 4.0),
             (1, 0, "iso", None), (1, 1, "iso", 2.0), (1, 2, "iso", 3.0), (1, 3, "iso", 4.0)]
    for r, c, kind, K in order:
        rec = recs[cases.index((kind, K))]
        label = "No constraints" if K is None else f"{'Conformal' if kind == 'conf' else 'Isometric'} K={K:g}"
        _draw(axs[r, c], dfs[(kind, K)].pmap, window, settings.px, tex, src, dst, _panel_title(label, rec))
    fig.suptitle("Fig. 5: bar, 6x6 cubic B-splines, E_pos + 1e-2 E_arap (magenta: det J <= 0)")
    _publish(fig, os.path.join(out, "fig5_bar.png"), recs, emit)
    return recs, dfs


def run_fig3_6(out: str, settings: Settings = FULL, unconstrained: Optional[Deformer] = None,
               emit: Callable[[Dict[str, Any]], None] = _emit) -> List[Dict[str, Any]]:
    """Figs. 3 / 6: the active set of the iso K = 2 bar at three stages of an interactive session
    (the right end turned rigidly a third of the way each time, :func:`bar_handles` with
    ``t = 1/3, 2/3, 1``, warm-started), over the distortion."""
    dom = Domain.from_shape(*BAR_SHAPE)
    src, dst = bar_handles(dom)
    K = 2.0
    d = Deformer(BSplineBasis(dom, (6, 6)), K=K, kind="iso", energy="arap", lam=BAR_LAM,
                 collocation=settings.collocation, accept_almost=ACCEPT_ALMOST)
    stages, maps, actives, recs = (1 / 3, 2 / 3, 1.0), [], [], []
    for t in stages:
        q = bar_handles(dom, t)[1]
        t0 = time.perf_counter()
        with _num_threads(1):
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
    plt = _plt()
    fig, axs = plt.subplots(2, 2, figsize=(12, 7))
    window = deformed_window(maps + [unconstrained.pmap])
    for ax, pm, fz, t, rec in zip(axs.flat, maps, actives, stages, recs):
        heat = lambda pre, alpha, _pm=pm: _heat_rgb(_pm, pre, alpha, "iso", K)  # noqa: E731
        _draw(ax, pm, window, settings.px, heat, None, None,
              f"iso K={K:g}, right end turned {180 * t:.0f} deg: {rec['active']} active points "
              f"(max D on Z {rec['collocation']['max_distortion']:.3f})", points=fz)
    heat_u = lambda pre, alpha: _heat_rgb(unconstrained.pmap, pre, alpha, "iso", K)  # noqa: E731
    _draw(axs.flat[3], unconstrained.pmap, window, settings.px, heat_u, None, None,
          "without distortion constraints: folds (magenta, det J <= 0)")
    fig.suptitle("Figs. 3 / 6: active set Z' u Z'' (yellow, drawn at f(z)) over the isometric distortion "
                 "(viridis, 1 .. K)")
    _publish(fig, os.path.join(out, "fig3_6_active_set.png"), recs, emit)
    return recs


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
    plt = _plt()
    fig, axs = plt.subplots(2, 2, figsize=(9, 9.6))
    window = deformed_window([d.pmap for d in dfs.values()])
    tex = lambda pre, alpha: checker_rgb(pre, 0.125, special=(0.375, 0.375, 0.625, 0.625))  # noqa: E731
    _draw(axs[0, 0], PlanarMap(dfs[None].basis), window, settings.px, tex, src, dst,
          "Source (yellow: handles, red x: targets)", folds=False)
    for ax, K in ((axs[0, 1], 5.0), (axs[1, 0], None), (axs[1, 1], 3.0)):
        label = "No bounds" if K is None else f"Isometric distortion = {K:g}"
        _draw(ax, dfs[K].pmap, window, settings.px, tex, src, dst,
              _panel_title(label, recs[(None, 3.0, 5.0).index(K)]))
    fig.suptitle(f"Fig. 8: square, 25 TPS (5x5), E_pos + {TPS_LAM:g} E_bh (paper: 1e-1 in its units); "
                 "magenta: det J <= 0")
    _publish(fig, os.path.join(out, "fig8_tps_square.png"), recs, emit)
    return recs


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
    plt = _plt()
    fig, axs = plt.subplots(2, 2, figsize=(11, 9.5))
    window = deformed_window([d.pmap for d in dfs.values()])
    cell = 8.0 / dom.scale * settings.horse_width / 128
    tex = lambda pre, alpha: checker_rgb(pre, cell)  # noqa: E731
    _draw(axs[0, 0], PlanarMap(basis), window, settings.px, tex, src, dst,
          "Source: 40 shape-aware Gaussian centres (cyan), handles", folds=False,
          points=basis.centers.numpy(), points_color="cyan")
    _draw(axs[0, 1], dfs[None].pmap, window, settings.px, tex, src, dst, _panel_title("No constraints", recs[0]))
    _draw(axs[1, 0], dfs[3.0].pmap, window, settings.px, tex, src, dst, _panel_title("Isometric K=3", recs[1]))
    heat = lambda pre, alpha: _heat_rgb(dfs[3.0].pmap, pre, alpha, "iso", 3.0)  # noqa: E731
    r1 = recs[1]
    _draw(axs[1, 1], dfs[3.0].pmap, window, settings.px, heat, None, None,
          f"Isometric K=3: distortion (viridis 1 .. 3, yellow beyond)\n"
          f"max on Z {r1['collocation']['max_distortion']:.3f}, dense {r1['dense']['max_distortion']:.3f}, "
          f">= 2 px inside {r1['dense_inner_2px']['max_distortion']:.3f}")
    fig.suptitle("Shape-aware Gaussians (paper Fig. 11 setting) on skimage's horse (magenta: det J <= 0)")
    _publish(fig, os.path.join(out, "shape_aware_horse.png"), recs, emit)
    return recs


def main(argv: Optional[List[str]] = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="low resolution, small grids (a smoke run)")
    ap.add_argument("--out", default=os.path.join("out", "paper"), help="figure directory")
    ap.add_argument("--threads", type=int, default=2,
                    help="torch intra-op threads for evaluation and drawing (the solves use 1)")
    ap.add_argument("--only", nargs="*", default=None, choices=("fig5", "fig3_6", "fig8", "shape_aware"),
                    help="run only these experiments")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    torch.set_num_threads(max(1, args.threads))
    settings = QUICK if args.quick else FULL
    want = set(args.only or ("fig5", "fig3_6", "fig8", "shape_aware"))
    t0 = time.perf_counter()
    seconds: Dict[str, float] = {}
    unconstrained = None
    for name in ("fig5", "fig3_6", "fig8", "shape_aware"):
        if name not in want:
            continue
        t = time.perf_counter()
        if name == "fig5":
            unconstrained = run_fig5(args.out, settings)[1][("iso", None)]
        elif name == "fig3_6":
            run_fig3_6(args.out, settings, unconstrained)
        elif name == "fig8":
            run_fig8(args.out, settings)
        else:
            run_shape_aware(args.out, settings)
        seconds[name] = round(time.perf_counter() - t, 2)
    _emit({"experiment": "total", "seconds": round(time.perf_counter() - t0, 2), "per_experiment": seconds,
           "threads": torch.get_num_threads(), "quick": bool(args.quick)})


if __name__ == "__main__":
    main()
