"""Boundary injectivity and the degree argument for global injectivity (:func:`global_injectivity`):
``f`` affine on the boundary, or, on a rectangle, a certified simple closed boundary curve.

>>> import numpy as np
>>> p = np.array([[0.0, 0.0]]); q = np.array([[0.0, 1.0]])
>>> segment_distance(p, p + [1.0, 0.0], q, q + [1.0, 0.0])
array([1.])
"""
from __future__ import annotations

import math
from typing import Dict, List, Optional, Sequence, Tuple, Union

import numpy as np
import torch

from ..bases.base import Basis
from ..bases.bspline import BSplineBasis
from ..distortion import singular_values
from ..domain import Domain
from ..mapping import evaluate
from .moduli import Modulus

__all__ = [
    "MAX_BOUNDARY_SAMPLES",
    "boundary_touching_bspline",
    "segment_distance",
    "global_injectivity",
    "global_injectivity_batch",
]

#: most boundary samples the boundary-curve certificate may use
MAX_BOUNDARY_SAMPLES = 400_000


# ---------------------------------------------------------------------------- global injectivity
def boundary_touching_bspline(basis: BSplineBasis, domain: Domain) -> torch.Tensor:
    """``(n,)`` bool: B-spline functions that may be nonzero somewhere on the boundary of ``Omega``.

    Rectangle: function ``(i, j)`` has open support ``(i, i+4) x (j, j+4)`` in knot units, the
    domain is ``[3, gx] x [3, gy]``, so it is nonzero on the boundary iff ``i`` or ``j`` is one of
    the three first / last indices (exact). Mask: the closed support meets a closed boundary
    pixel cell (a mask pixel with a non-mask 8-neighbour or on the image border); a superset.

    >>> from torchppm import BSplineBasis
    >>> b = BSplineBasis(Domain.from_shape(16, 16), 7)  # 7 x 7 functions, the inner one is interior
    >>> int(boundary_touching_bspline(b, b.domain).sum())
    48
    """
    gx, gy = basis.grid
    if domain.mask is None:
        ex = torch.zeros(gx, dtype=torch.bool)
        ex[:3] = True
        ex[-3:] = True
        ey = torch.zeros(gy, dtype=torch.bool)
        ey[:3] = True
        ey[-3:] = True
        return (ey.unsqueeze(1) | ex.unsqueeze(0)).reshape(-1)
    from scipy import ndimage

    m = domain.mask.cpu().numpy()
    inner = ndimage.binary_erosion(m, structure=np.ones((3, 3), dtype=bool), border_value=0)
    bnd = (m & ~inner).astype(np.int64)
    sat = np.zeros((bnd.shape[0] + 1, bnd.shape[1] + 1), dtype=np.int64)
    sat[1:, 1:] = bnd.cumsum(0).cumsum(1)
    s = domain.scale
    (ox, oy), (dx, dy) = basis.origin, basis.spacing

    def pix_range(o: float, d: float, g: int, size: int) -> Tuple[np.ndarray, np.ndarray]:
        i = np.arange(g)
        a, b = o + i * d, o + (i + 4) * d  # closed support in model units
        lo = np.clip(np.ceil(a * s - 0.5 - 1e-9), 0, size).astype(np.int64)
        hi = np.clip(np.floor(b * s + 0.5 + 1e-9), -1, size - 1).astype(np.int64)
        return lo, np.maximum(hi + 1, lo)

    xl, xh = pix_range(ox, dx, gx, m.shape[1])
    yl, yh = pix_range(oy, dy, gy, m.shape[0])
    cnt = (sat[yh][:, xh] - sat[yl][:, xh] - sat[yh][:, xl] + sat[yl][:, xl])  # (gy, gx)
    return torch.from_numpy(cnt > 0).reshape(-1)


def _affine_on_boundary(basis: Basis, domain: Domain, c: torch.Tensor) -> bool:
    """Whether the non-affine part ``sum c_i f_i`` vanishes identically on the boundary (exact zeros)."""
    if bool((c == 0).all()):
        return True
    if isinstance(basis, BSplineBasis):
        touch = boundary_touching_bspline(basis, domain).to(c.device)
        return bool((c[touch] == 0).all())
    return False


def segment_distance(p0: np.ndarray, p1: np.ndarray, q0: np.ndarray, q1: np.ndarray) -> np.ndarray:
    """Euclidean distance between segments ``[p0, p1]`` and ``[q0, q1]``, each ``(M, 2)`` -> ``(M,)``.

    >>> segment_distance(np.array([[0.0, 0.0]]), np.array([[1.0, 1.0]]),
    ...                  np.array([[0.0, 1.0]]), np.array([[1.0, 0.0]]))  # crossing
    array([0.])
    """
    def cross(a, b):
        return a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]

    def pt_seg(p, a, b):
        ab = b - a
        L2 = (ab * ab).sum(1)
        t = np.clip(((p - a) * ab).sum(1) / np.where(L2 > 0, L2, 1.0), 0.0, 1.0)
        return np.linalg.norm(p - (a + t[:, None] * ab), axis=1)

    d1, d2 = cross(p1 - p0, q0 - p0), cross(p1 - p0, q1 - p0)
    d3, d4 = cross(q1 - q0, p0 - q0), cross(q1 - q0, p1 - q0)
    crossing = (d1 * d2 < 0) & (d3 * d4 < 0)
    d = np.minimum(np.minimum(pt_seg(p0, q0, q1), pt_seg(p1, q0, q1)),
                   np.minimum(pt_seg(q0, p0, p1), pt_seg(q1, p0, p1)))
    return np.where(crossing, 0.0, d)


def _boundary_samples(domain: Domain, omega_J: Modulus, sigma_lower: float
                      ) -> Union[str, Tuple[Tuple[int, ...], float]]:
    """Sample plan of the boundary-curve certificate: ``(counts per side, eta_p)`` (spacing
    ``<= eta`` with ``omega_J(eta) = sigma_lower / 2``, at most a sixteenth of the longer side),
    or the reason (a string) why there is none."""
    xm, ym = domain.extent
    if omega_J.is_zero:
        eta = max(xm, ym) / 16.0
    else:
        eta = omega_J.inverse(0.5 * sigma_lower)
        if not eta > 0:
            return "boundary curve certificate: no admissible sample spacing"
    eta = min(eta, max(xm, ym) / 16.0)
    lens = [xm, ym, xm, ym]
    counts = tuple(max(1, int(math.ceil(L / eta))) for L in lens)
    N = sum(counts)
    if N > MAX_BOUNDARY_SAMPLES:
        return (f"boundary curve certificate needs {N} boundary samples (> {MAX_BOUNDARY_SAMPLES}); "
                "boundary injectivity not proven")
    return counts, max(L / k for L, k in zip(lens, counts))


def _boundary_points(domain: Domain, counts: Tuple[int, ...], device: torch.device) -> torch.Tensor:
    """``(N, 2)`` float64 boundary samples, ``counts[e]`` per side, counter-clockwise from ``(0, 0)``."""
    xm, ym = domain.extent
    corners = np.array([[0.0, 0.0], [xm, 0.0], [xm, ym], [0.0, ym]])
    pts = []
    for e in range(4):
        t = np.arange(counts[e]) / counts[e]
        p0, p1 = corners[e], corners[(e + 1) % 4]
        pts.append(p0[None] + t[:, None] * (p1 - p0)[None])
    return torch.from_numpy(np.concatenate(pts, 0)).to(device=device, dtype=torch.float64)


def _boundary_curve_test(val: torch.Tensor, J: torch.Tensor, eta_p: float, omega_J: Modulus
                         ) -> Tuple[Optional[bool], str]:
    """Tests (A) and (B) of :func:`_boundary_curve_rectangle` on the sampled curve ``val (N, 2)``
    with Jacobians ``J (N, 2, 2)`` (samples of spacing ``<= eta_p``)."""
    from scipy.spatial import cKDTree

    N = val.shape[0]
    sig, _ = singular_values(J)
    det = J[:, 0, 0] * J[:, 1, 1] - J[:, 0, 1] * J[:, 1, 0]
    wJ = omega_J(eta_p)
    if not math.isfinite(wJ):
        return None, "boundary curve certificate: sample spacing beyond the modulus' validity range"
    if not (bool((det > 0).all()) and wJ < float(sig.min())):
        return None, (f"boundary curve certificate failed the local test (omega_J(eta) = {wJ:.3g} vs "
                      f"min sigma {float(sig.min()):.3g})")
    rho = 0.5 * eta_p * wJ
    g = val.cpu().numpy()
    g1 = np.roll(g, -1, axis=0)
    mids, clen = 0.5 * (g + g1), np.linalg.norm(g1 - g, axis=1)
    eps = 1e-12 * (1.0 + float(np.abs(g).max()))  # float64 rounding of the sampled curve
    r = float(clen.max()) + 2.0 * rho + 2.0 * eps
    pairs = cKDTree(mids).query_pairs(r, output_type="ndarray")
    if pairs.size:
        i, j = pairs[:, 0], pairs[:, 1]
        gap = np.abs(i - j)
        gap = np.minimum(gap, N - gap)
        sel = gap >= 2
        i, j = i[sel], j[sel]
        if i.size:
            d = segment_distance(g[i], g1[i], g[j], g1[j])
            if not bool((d > 2.0 * rho + eps).all()):
                k = int(np.argmin(d))
                return None, (f"boundary curve certificate failed: boundary pieces {int(i[k])} and {int(j[k])} "
                              f"come within {float(d[k]):.3g} (tube 2 rho = {2 * rho:.3g})")
    return True, (f"the boundary image is a simple closed curve ({N} samples, tube {rho:.2g}); with local "
                  "injectivity on the rectangle this gives global injectivity (degree argument)")


def _boundary_curve_rectangle(basis: Basis, c: torch.Tensor, a: torch.Tensor, domain: Domain,
                              omega_J: Modulus, sigma_lower: float) -> Tuple[Optional[bool], str]:
    """Certify that ``f`` restricted to the rectangle's boundary is injective (a simple closed curve).

    Samples ``x_k`` on the boundary (corners included) with spacing ``<= eta``; ``omega_J`` is a
    modulus of ``J`` in the Frobenius norm. Then
    (A) for each sample, ``omega_J(eta) < sigma(J(x_k))`` makes ``f`` injective on the convex set
        ``B(x_k, eta) & Omega`` (``|f(x) - f(y) - J(x_k)(x - y)| <= omega_J(eta) |x - y|``), which
        contains the two boundary pieces at ``x_k``: adjacent pieces never meet except at ``x_k``;
    (B) each piece ``gamma([s_k, s_k+1])`` lies within ``rho = eta omega_J(eta) / 2`` of its chord
        (``|e'| <= omega_J(eta)`` for ``e = gamma - chord``), so non-adjacent pieces are disjoint
        when their chords are more than ``2 rho`` apart (checked exactly on KD-tree candidates).
    """
    plan = _boundary_samples(domain, omega_J, sigma_lower)
    if isinstance(plan, str):
        return None, plan
    counts, eta_p = plan
    P = _boundary_points(domain, counts, c.device)
    with torch.no_grad():
        val, J = evaluate(basis, c.unsqueeze(0), a.unsqueeze(0), P, jacobian=True)
    return _boundary_curve_test(val[0], J[0], eta_p, omega_J)


def _decided_without_curve(basis: Basis, domain: Domain, c: torch.Tensor, a: torch.Tensor, locally: bool,
                           omega_J: Optional[Modulus], det_changes_sign: bool
                           ) -> Optional[Tuple[Optional[bool], Optional[bool], str]]:
    """The answer of :func:`global_injectivity` when it needs no boundary-curve test, else ``None``."""
    rect = domain.mask is None
    if not locally:
        if rect and det_changes_sign:
            return None, False, ("det J takes both signs on the connected domain: f folds and is not "
                                 "injective")
        return None, None, "local injectivity not proven, so global injectivity is not either"
    A = a[:, :2]
    detA = float(A[0, 0] * A[1, 1] - A[0, 1] * A[1, 0])
    if _affine_on_boundary(basis, domain, c):
        if detA > 0:
            return True, True, ("f equals the affine map A x + b (det A > 0) on the boundary and is locally "
                                "injective: globally injective (degree argument)")
        return None, None, "f is affine on the boundary but det A <= 0"
    if not rect:
        return None, None, ("boundary injectivity not proven: on a masked domain it is proven only when f is "
                            "affine on the boundary")
    if omega_J is None:
        return None, None, "boundary injectivity not proven: no modulus for the Jacobian"
    return None


def global_injectivity(basis: Basis, domain: Domain, c: torch.Tensor, a: torch.Tensor, locally: bool,
                       sigma_lower: float, omega_J: Optional[Modulus], det_changes_sign: bool = False
                       ) -> Tuple[Optional[bool], Optional[bool], str]:
    """``(boundary_injective, globally_injective, reason)`` for one map.

    Args:
        basis, domain: the map's basis and the certified domain.
        c: ``(n, 2)`` non-affine coefficients; a: ``(2, 3)`` affine part ``[A | b]``.
        locally: local injectivity is proven (``det J > 0`` on the domain).
        sigma_lower: proven lower bound of ``sigma`` on the domain.
        omega_J: modulus of ``J`` (Frobenius norm) for the boundary-curve test, or ``None``.
        det_changes_sign: ``det J`` was measured with both signs (a proven fold on a rectangle).

    Degree argument: if ``f`` is locally injective with ``det J > 0`` on ``Omega`` and its boundary
    values are those of an injective map ``g`` (affine with ``det A > 0``, or any ``f`` whose
    boundary image is a Jordan curve on a rectangle), then ``deg(f, y) = deg(g, y) in {0, 1}``
    counts the preimages of every ``y`` off ``f(boundary)``; interior points cannot reach
    ``f(boundary)`` because ``f`` is open there. So ``f`` is injective on ``Omega`` (no simple
    connectivity is needed when ``f`` is affine on the boundary of a masked domain).

    >>> from torchppm import BSplineBasis
    >>> b = BSplineBasis(Domain.from_shape(16, 16), 6)
    >>> a = torch.tensor([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], dtype=torch.float64)
    >>> global_injectivity(b, b.domain, torch.zeros(b.n, 2), a, True, 1.0, None)[:2]
    (True, True)
    """
    done = _decided_without_curve(basis, domain, c, a, locally, omega_J, det_changes_sign)
    if done is not None:
        return done
    b_ok, why = _boundary_curve_rectangle(basis, c, a, domain, omega_J, sigma_lower)
    return b_ok, (True if b_ok else None), why


def global_injectivity_batch(basis: Basis, domain: Domain, coeffs: torch.Tensor, aff: torch.Tensor,
                             locally: Sequence[bool], sigma_lower: Sequence[float],
                             omega_J: Sequence[Optional[Modulus]], det_changes_sign: Sequence[bool]
                             ) -> List[Tuple[Optional[bool], Optional[bool], str]]:
    """:func:`global_injectivity` of ``B`` maps of one basis, ``coeffs (B, n, 2)``, ``aff (B, 2, 3)``
    (the other arguments one entry per map): the boundary curves of maps with the same sample plan
    are evaluated in one batched call; each map's answer equals :func:`global_injectivity`'s.

    >>> from torchppm import BSplineBasis
    >>> b = BSplineBasis(Domain.from_shape(16, 16), 6)
    >>> a = torch.tensor([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], dtype=torch.float64).expand(2, 2, 3)
    >>> [r[:2] for r in global_injectivity_batch(b, b.domain, torch.zeros(2, b.n, 2), a,
    ...                                          [True, False], [1.0, 0.0], [None, None], [False, False])]
    [(True, True), (None, None)]
    """
    B = coeffs.shape[0]
    out: List[Optional[Tuple[Optional[bool], Optional[bool], str]]] = [None] * B
    groups: Dict[Tuple[int, ...], List[Tuple[int, float]]] = {}
    for b in range(B):
        done = _decided_without_curve(basis, domain, coeffs[b], aff[b], locally[b], omega_J[b],
                                      det_changes_sign[b])
        if done is None:
            plan = _boundary_samples(domain, omega_J[b], sigma_lower[b])
            if isinstance(plan, str):
                done = None, None, plan
            else:
                groups.setdefault(plan[0], []).append((b, plan[1]))
        out[b] = done
    for counts, members in groups.items():
        idx = torch.tensor([m[0] for m in members], device=coeffs.device)
        P = _boundary_points(domain, counts, coeffs.device)
        with torch.no_grad():
            val, J = evaluate(basis, coeffs.index_select(0, idx), aff.index_select(0, idx), P, jacobian=True)
        for k, (b, eta_p) in enumerate(members):
            b_ok, why = _boundary_curve_test(val[k], J[k], eta_p, omega_J[b])
            out[b] = b_ok, (True if b_ok else None), why
    return out  # type: ignore[return-value]
