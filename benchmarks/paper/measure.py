"""Measurements of a solved map for the paper experiments: distortion and ``det J`` on a dense
grid and on the collocation points, handle residuals, the grid strategy 2 needs with each
modulus, the certificate and the one record per case that every JSON line holds.

Not a script: imported by the experiment modules of :mod:`benchmarks.paper`.
"""
from __future__ import annotations

import math
from typing import Any, Dict, Optional, Tuple

import numpy as np
import torch

from torchppm import BSplineBasis, Deformer, Domain, PlanarMap
from torchppm import certificate as C
from torchppm.distortion import determinant, measure as distortion

from .common import MAX_POINTS, PAPER_REPORTED, grid_for

__all__ = [
    "dense_stats",
    "collocation_stats",
    "handle_residual_px",
    "grid_needed",
    "certificate_summary",
    "certify_case",
    "at_paper_grid",
    "case_record",
]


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
    nx, ny = grid_for(dom, int(points))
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
    return {"points": len(coll), "fill_distance": float(coll.fill_distance),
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
    """The fields of a :class:`torchppm.certificate.Certificate` the report needs.

    Read from the attributes (not ``as_dict``, which writes non-finite floats as ``None``), so
    an infinite distortion at a fold is reported as ``"inf"`` like the other measurements
    (:func:`benchmarks.paper.common.json_safe`)."""
    keys = ("certified", "k_max", "k_max_paper", "locally_injective", "globally_injective", "fill_distance",
            "method", "grid_shape", "points_evaluated", "max_distortion_on_points", "min_det_on_points",
            "reason", "injectivity_reason", "seconds")
    out = {k: getattr(cert, k) for k in keys}
    out["grid_shape"] = list(out["grid_shape"])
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
