"""The :class:`Certificate` and :func:`certify`: a dense evaluation of the Jacobian on one
collocation grid turned into proven bounds (:func:`~torchppm.certificate.bounds.block_bounds`)
and injectivity.

(Not named ``certify.py``: the package re-exports the function :func:`certify`, which would
shadow a submodule of the same name.)

>>> from torchppm import BSplineBasis, Domain, PlanarMap
>>> certify(PlanarMap(BSplineBasis(Domain.from_shape(16, 16), 6)), h=0.05).certified
True
"""
from __future__ import annotations

import dataclasses
import logging
import math
import time
from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional, Tuple, Union

import torch

from .._checks import check_bool, check_choice, check_device, check_int, check_K, check_kind, check_positive
from .._json import to_jsonable
from ..bases.base import Basis
from ..bases.bspline import BSplineBasis
from ..domain import Domain
from ..mapping import PlanarMap
from .bounds import BlockBounds, block_bounds, strategy2
from .grid import LocalField, ScanGrid, build_grid, capped_step, cells_for_grid, grid_counts
from .injectivity import global_injectivity_batch
from ..bases import on_lattice
from .local_bound import CellLipschitz, cell_lipschitz
from .local_bound import bspline_cell_lipschitz  # noqa: F401  (the docstring examples)
from .moduli import Modulus, jacobian_modulus, paper_modulus
from .scan import ScanStats, scan

__all__ = [
    "Certificate",
    "certify",
    "METHODS",
    "DEFAULT_MAX_POINTS",
    "MIN_POINTS_PER_SIDE",
    "BATCH_ELEMS",
]

log = logging.getLogger(__name__)

#: the moduli certify can use: the local bound (B-splines, lattice Gaussians) or the paper's eq. (9)
METHODS = ("local", "paper")
#: default cap on the number of evaluated grid points (6000 x 6000)
DEFAULT_MAX_POINTS = 36_000_000
#: points per side of the grid when the modulus vanishes (affine maps) or is very small
MIN_POINTS_PER_SIDE = 65
#: batch-chunk budget: elements of the per-chunk factor matrices (B-spline: 8 gy B nx)
BATCH_ELEMS = 1 << 24


# ============================================================================ certificate
@dataclass(frozen=True)
class Certificate:
    """What :func:`certify` proved about one map (one batch item).

    Measured on the collocation points ``Z`` (the ``*_on_points`` fields) and proven on the
    whole domain (``k_max``, ``Sigma_upper``, ``sigma_lower``, injectivity).

    Attributes:
        kind: ``"iso"`` or ``"conf"``.
        K: the bound the points were expected to satisfy (used to plan the grid);
            ``points_within_K`` says whether they do.
        delta: the ``sigma`` lower bound given for ``kind="conf"`` (``None`` if not given).
        method: ``"local"`` (B-spline second-difference bound, lattice-Gaussian decay bound),
            ``"paper"`` (eq. 9), or
            ``"paper (fallback: ...)"`` when the local bound is unavailable for the basis.
        k_max: proven bound of the distortion on the whole domain; ``None`` if not certified.
        k_max_paper: the same measured values with the paper modulus (eq. 9), for comparison.
        max_distortion_on_points: ``max_z D(z)`` (``inf`` if ``det J <= 0`` somewhere on ``Z``).
        min_sigma_on_points, max_Sigma_on_points, min_det_on_points: extremes on ``Z``.
        sigma_lower, Sigma_upper: proven bounds of ``sigma`` / ``Sigma`` on the domain
            (``sigma_lower <= 0`` means ``sigma > 0`` is not proven).
        fill_distance: ``h`` of ``Z`` (eq. 5, model units).
        omega_h: the modulus at ``h`` that was used: paper ``omega(h)``, local
            ``h * max_cells (Lu + Lv)`` (the largest per-point value).
        omega_h_paper: eq. (9) at ``h`` (``inf`` beyond the modulus' range, ``nan`` if unknown).
        points_within_K: ``max_distortion_on_points <= K``.
        locally_injective: ``sigma > 0`` proven everywhere and ``det J > 0`` on ``Z``.
        boundary_injective: ``True`` if proven, ``None`` if not proven.
        globally_injective: ``True`` (proven), ``False`` (a fold is proven), ``None`` (unknown).
        reason: why ``k_max`` is ``None`` (else ``None``).
        injectivity_reason: how global injectivity was proven, or why not.
        points_evaluated: collocation points used; grid_shape: ``(ny, nx)`` evaluated grid.
        seconds: wall time of the whole :func:`certify` call (shared by a batch).
        batch_index, batch_size: position of this map in the batch.
        notes: extra remarks (grid capped, fallbacks, passes).

    >>> from torchppm import BSplineBasis, Domain, PlanarMap
    >>> cert = certify(PlanarMap(BSplineBasis(Domain.from_shape(16, 16), 6)), h=0.05)
    >>> cert.certified, round(cert.k_max, 9), cert.globally_injective
    (True, 1.0, True)
    >>> cert.as_dict()["grid_shape"]
    [16, 16]
    """

    kind: str
    K: float
    delta: Optional[float]
    method: str
    k_max: Optional[float]
    k_max_paper: Optional[float]
    max_distortion_on_points: float
    min_sigma_on_points: float
    max_Sigma_on_points: float
    min_det_on_points: float
    sigma_lower: float
    Sigma_upper: float
    fill_distance: float
    omega_h: float
    omega_h_paper: float
    points_within_K: bool
    locally_injective: bool
    boundary_injective: Optional[bool]
    globally_injective: Optional[bool]
    reason: Optional[str]
    injectivity_reason: Optional[str]
    points_evaluated: int
    grid_shape: Tuple[int, int]
    seconds: float
    batch_index: int = 0
    batch_size: int = 1
    notes: Tuple[str, ...] = field(default_factory=tuple)

    @property
    def certified(self) -> bool:
        """``k_max`` was proven (which includes local injectivity)."""
        return self.k_max is not None and self.locally_injective

    def as_dict(self) -> Dict[str, Any]:
        """JSON-safe dict of the fields plus ``certified`` (:func:`torchppm._json.to_jsonable`:
        non-finite floats become ``None``, tuples lists)."""
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        d["certified"] = self.certified
        return to_jsonable(d)

    def summary(self) -> str:
        """One line: what was proven, with the grid and the time.

        >>> from torchppm import BSplineBasis, Domain, PlanarMap
        >>> certify(PlanarMap(BSplineBasis(Domain.from_shape(16, 16), 6)), h=0.05).summary()[:56]
        'iso certificate [local]: distortion <= 1 everywhere; glo'
        """
        head = f"{self.kind} certificate [{self.method}]"
        if self.batch_size > 1:
            head += f" (map {self.batch_index + 1}/{self.batch_size})"
        grid = f"{self.points_evaluated:,} points, h={self.fill_distance:.3g}, {self.seconds:.2f} s"
        if self.k_max is None:
            return (f"{head}: NOT certified ({self.reason}); max distortion on points "
                    f"{self.max_distortion_on_points:.4g}; {grid}")
        inj = "globally injective" if self.globally_injective else (
            "locally injective" + ("" if self.globally_injective is None else ", NOT globally injective"))
        return f"{head}: distortion <= {self.k_max:.6g} everywhere; {inj}; {grid}"


# ---------------------------------------------------------------------------- shared by certify and certify_adaptive
def _map_on_device(pmap: Any, device: Optional[Union[str, torch.device]]
                   ) -> Tuple[torch.device, torch.Tensor, torch.Tensor]:
    """Check ``pmap`` and return ``(device, coeffs (B, n, 2), affine (B, 2, 3))``, detached float64."""
    if not isinstance(pmap, PlanarMap):
        raise TypeError(f"pmap: expected a torchppm PlanarMap, got {type(pmap).__name__}")
    dev = check_device(device) if device is not None else pmap.coeffs.device
    coeffs = pmap.coeffs.detach().to(device=dev, dtype=torch.float64)
    aff = pmap.affine.detach().to(device=dev, dtype=torch.float64)
    if not (bool(torch.isfinite(coeffs).all()) and bool(torch.isfinite(aff).all())):
        raise ValueError("pmap: coefficients contain NaN or inf")
    return dev, coeffs, aff


@dataclass(frozen=True)
class _MethodPlan:
    """The moduli one certification uses (see :func:`_plan_method`)."""

    use_local: bool
    label: str  # Certificate.method
    paper: Optional[List[Modulus]]  # eq. (9) per map, None without a basis modulus
    cells: Optional[CellLipschitz]  # per-cell bounds (local method)
    local: Optional[List[Modulus]]  # local Lipschitz moduli per map (local method)
    basis: Basis
    coeffs: torch.Tensor

    @property
    def planning(self) -> Optional[List[Modulus]]:
        """The moduli that plan the grid: local for the local method, else the paper's."""
        return self.local if self.use_local else self.paper

    def jacobian_modulus(self, b: int) -> Optional[Modulus]:
        """Modulus of ``J`` of map ``b`` for the boundary-curve certificate (or ``None``)."""
        if self.use_local:
            return self.cells.jacobian_modulus(b)
        if self.basis.has_modulus:
            return jacobian_modulus(self.basis, self.coeffs[b:b + 1])[0]
        return None


def _plan_method(basis: Basis, coeffs: torch.Tensor, method: str) -> _MethodPlan:
    """Method label and moduli: the local bound for B-splines and lattice Gaussians with
    ``method="local"`` (the paper's eq. 9 otherwise, said in the label), the paper moduli
    whenever the basis has one."""
    use_local = method == "local" and on_lattice(basis)
    if use_local:
        label = "local"
    elif method == "local":
        label = f"paper (fallback: no local bound for basis {basis.name!r})"
    else:
        label = "paper"
    paper = paper_modulus(basis, coeffs) if basis.has_modulus else None
    cells = cell_lipschitz(basis, coeffs) if use_local else None
    local = cells.moduli() if cells is not None else None
    return _MethodPlan(use_local, label, paper, cells, local, basis, coeffs)


def _check_delta(delta: Any) -> Optional[float]:
    """``None`` (use the measured ``sigma``) or a positive ``delta`` (eq. 12)."""
    return None if delta is None else check_positive(delta, "delta")


# ---------------------------------------------------------------------------- certify
def _planning_h(mod: Modulus, K: float, kind: str, delta: Optional[float]) -> float:
    """Fill distance of strategy 2 for ``K_max = 2 K``: iso ``omega^-1(1/(2K))`` (eq. 14),
    conf ``omega^-1(delta / 3)`` with ``delta`` given or ``1/K`` (eq. 15)."""
    if kind == "iso":
        r = strategy2(K, 2.0 * K, mod, "iso")
    else:
        r = strategy2(K, 2.0 * K, mod, "conf", delta if delta is not None else 1.0 / K)
    return r.value if r.value is not None else 0.0


def _step_for_h(domain: Domain, h: float) -> float:
    """Grid spacing whose fill distance is at most ``h`` (rectangle: ``h = |(dx, dy)|/2``)."""
    return h * math.sqrt(2.0)


def certify(pmap: PlanarMap, domain: Optional[Domain] = None, K: float = 3.0, kind: str = "iso",
            delta: Optional[float] = None, h: Optional[float] = None, method: str = "local",
            max_points: Optional[int] = None, device: Optional[Union[str, torch.device]] = None,
            boundary: bool = True) -> Union[Certificate, List[Certificate]]:
    """Prove a distortion bound and injectivity of a map on its whole domain.

    The Jacobian is evaluated densely on a collocation grid ``Z`` of the domain (tiles of rows
    through ``basis.iter_grid_planes`` plus the affine part ``A``; memory stays bounded, no array
    of all Jacobians is held; runs on the map's device or ``device``). From the MEASURED values:

    * ``method="paper"``: Lemma 1 with eq. (9), ``w = omega(h)``:
      iso ``k_max = max(Sigma_max + w, 1/(sigma_min - w))`` (:func:`iso_bound`), with
      ``Sigma_max = max_Z Sigma``, ``sigma_min = min_Z sigma``;
      conf ``k_max = K_Z (delta + w)/(delta - w)`` (eq. 13, :func:`conf_bound`) with
      ``K_Z = max_Z Sigma/sigma`` and ``delta = min_Z sigma`` -- or the given ``delta`` if it is
      smaller (a given delta can only loosen the bound, never assume more than was measured).
    * ``method="local"`` (B-splines, lattice Gaussians): the same Lemma per collocation point with its own
      ``w_z = L_z h`` (:class:`~torchppm.certificate.grid.LocalField`, :func:`bspline_cell_lipschitz`):
      iso ``k_max = max(max_z (Sigma_z + w_z), 1/min_z (sigma_z - w_z))``,
      conf ``k_max = max_z (Sigma_z + w_z)/(sigma_z - w_z)`` (<= eq. 13 at every point; a
      given ``delta`` does not enter: each point uses its own measured ``sigma_z``).
      ``w_z <= h * (local modulus)`` and the local constant never exceeds eq. (9)'s, so the local
      ``k_max`` is never worse than the paper's on the same grid (``k_max_paper`` reports both).
      For other bases it falls back to the paper bound and says so in ``method``.

    ``k_max`` is ``None`` (with ``reason``) unless ``sigma`` is proven positive everywhere and
    ``det J > 0`` on every collocation point (a map with a fold is never certified).

    Grid: ``h`` given -> spacing ``sqrt(2) h`` (fill distance ``<= h``; ``ValueError`` if the grid
    exceeds ``max_points``). ``h=None`` -> the strategy-2 fill distance for ``K_max = 2 K``
    (eq. 14/15 with the method's global modulus), clamped to ``[65 points per side, max_points]``;
    if that does not certify, one more pass at ``omega^-1(sigma_min / 2)`` from the measured
    ``sigma_min`` (capped by ``max_points``).

    Args:
        pmap: the map; ``B > 1`` maps are certified together (one grid, the finest any needs).
        domain: the domain to certify (default the basis' domain; must share its ``(H, W)``
            model frame, e.g. a mask of it).
        K: distortion bound the points are expected to satisfy (``>= 1``): plans the grid and
            sets ``points_within_K``.
        kind: ``"iso"`` or ``"conf"``; delta: optional ``sigma`` bound of eq. (12) (> 0).
        h: fill distance (> 0, model units) or ``None`` for automatic.
        method: ``"local"`` or ``"paper"``.
        max_points: cap on evaluated grid points (default 36e6 = 6000^2).
        device: evaluation device (default: the map's).
        boundary: run the boundary-injectivity proof (global injectivity); ``False`` skips it.
    Returns:
        a :class:`Certificate` for ``B == 1``, else a list of ``B`` certificates
        (``batch_index`` says which).

    >>> import torch
    >>> from torchppm import BSplineBasis, Domain, PlanarMap
    >>> b = BSplineBasis(Domain.from_shape(32, 32), 6)
    >>> m = PlanarMap(b, 0.002 * torch.randn(b.n, 2, generator=torch.Generator().manual_seed(0)))
    >>> c = certify(m, K=2.0, h=0.01)
    >>> c.certified and c.k_max < 1.1 and c.globally_injective
    True
    """
    return _certify(pmap, domain, K, kind, delta, h, method, max_points, device, boundary, scan_chunk)


def scan_chunk(basis: Basis, coeffs: torch.Tensor, aff: torch.Tensor, grid: ScanGrid, kind: str,
               cells: Optional[CellLipschitz], row_stats: Optional[Tuple[torch.Tensor, torch.Tensor]] = None
               ) -> Tuple[ScanStats, Optional[torch.Tensor]]:
    """One scan of ``grid`` for a chunk of maps: the :class:`ScanStats` and, with the knot-cell
    bounds ``cells`` (local method), the ``(B,)`` largest local constants (else ``None``); with
    ``cells``, ``row_stats`` are filled per grid row (:func:`~torchppm.certificate.scan.scan`).
    (A module-level function, so a scan can run in another process: tiled certification.)

    >>> from torchppm import BSplineBasis, Domain
    >>> b = BSplineBasis(Domain.from_shape(16, 16), 6)
    >>> z, A = torch.zeros(1, b.n, 2, dtype=torch.float64), torch.eye(2, 3, dtype=torch.float64)[None]
    >>> st, L = scan_chunk(b, z, A, build_grid(b.domain, 0.25, z.device), "iso", bspline_cell_lipschitz(b, z))
    >>> round(float(st.S2max[0]), 9), float(L[0])  # 2 Sigma of the identity, no local variation
    (2.0, 0.0)
    """
    field_ = None
    if cells is not None:
        field_ = LocalField(cells_for_grid(basis, coeffs, grid, cells), grid)
    return (scan(basis, coeffs, aff, grid, kind, field_, row_stats=row_stats if field_ is not None else None),
            (field_.L_max.cpu() if field_ is not None else None))


@dataclass(frozen=True)
class _Args:
    """The checked arguments of one certification (see :func:`_checked_args`)."""

    basis: Basis
    dom: Domain
    dev: torch.device
    coeffs: torch.Tensor  # (B, n, 2) float64, detached
    aff: torch.Tensor  # (B, 2, 3)
    K: float
    kind: str
    delta: Optional[float]
    h: Optional[float]
    cap: int


def _checked_args(pmap: PlanarMap, domain: Optional[Domain], K: float, kind: str, delta: Optional[float],
                  h: Optional[float], method: str, max_points: Optional[int],
                  device: Optional[Union[str, torch.device]], boundary: bool) -> _Args:
    """Check the arguments of :func:`certify` (``TypeError`` / ``ValueError`` naming the argument)."""
    dev, coeffs, aff = _map_on_device(pmap, device)
    basis = pmap.basis
    dom = basis.domain if domain is None else domain
    if not isinstance(dom, Domain):
        raise TypeError(f"domain: expected a torchppm Domain, got {type(dom).__name__}")
    if dom.shape != basis.domain.shape:
        raise ValueError(f"domain: shape {dom.shape} differs from the map's model frame {basis.domain.shape}")
    Kv = check_K(K, "K")
    kind = check_kind(kind)
    check_choice(method, "method", METHODS)
    dv = _check_delta(delta)
    hv = None if h is None else check_positive(h, "h")
    cap = DEFAULT_MAX_POINTS if max_points is None else check_int(max_points, "max_points", lo=4)
    check_bool(boundary, "boundary")
    return _Args(basis, dom, dev, coeffs, aff, Kv, kind, dv, hv, cap)


def _certify(pmap: PlanarMap, domain: Optional[Domain], K: float, kind: str, delta: Optional[float],
             h: Optional[float], method: str, max_points: Optional[int],
             device: Optional[Union[str, torch.device]], boundary: bool,
             scan_grid: Any) -> Union[Certificate, List[Certificate]]:
    """:func:`certify` with the scan of a grid done by ``scan_grid`` (the signature of
    :func:`scan_chunk`; any function returning the same reductions, e.g. tile by tile)."""
    t0 = time.perf_counter()
    a = _checked_args(pmap, domain, K, kind, delta, h, method, max_points, device, boundary)
    basis, dom, coeffs, aff, dev = a.basis, a.dom, a.coeffs, a.aff, a.dev
    Kv, kind, dv, hv, cap = a.K, a.kind, a.delta, a.h, a.cap
    B = coeffs.shape[0]
    notes: List[str] = []
    plan = _plan_method(basis, coeffs, method)
    paper_mods, plan_mods = plan.paper, plan.planning

    step, capped = _first_step(dom, plan_mods, Kv, kind, dv, hv, cap)
    grid, raw, lfield, _ = _scan_maps(basis, dom, coeffs, aff, step, kind, plan.cells, dev, scan_grid)
    results = [block_bounds(raw, b, grid, kind, dv, paper_mods, lfield) for b in range(B)]
    if hv is None and plan_mods is not None and not all(r.k_max is not None for r in results):
        refined = _refined_step(dom, plan_mods, results, step, capped, cap)
        if refined is not None:
            notes.append(f"second pass: grid refined from h={grid.h:.3g} using the measured sigma_min")
            step, capped = refined
            grid, raw, lfield, _ = _scan_maps(basis, dom, coeffs, aff, step, kind, plan.cells, dev, scan_grid)
            results = [block_bounds(raw, b, grid, kind, dv, paper_mods, lfield) for b in range(B)]
    if capped:
        notes.append(f"grid capped at max_points = {cap}")

    # ------------------------------------------------------------------ certificates
    inj = _injectivity(plan, dom, coeffs, aff, results, boundary)
    certs = [_certificate(results[b], kind=kind, K=Kv, delta=dv, method=plan.label, fill_distance=grid.h,
                          boundary_injective=inj[b][0], globally_injective=inj[b][1],
                          injectivity_reason=inj[b][2], points_evaluated=grid.npoints,
                          grid_shape=grid.shape, seconds=0.0, batch_index=b, batch_size=B,
                          notes=tuple(notes)) for b in range(B)]
    secs = time.perf_counter() - t0
    certs = [dataclasses.replace(c, seconds=secs) for c in certs]
    log.debug("certify: %d map(s), grid %s, %.3f s", B, grid.shape, secs)
    return certs[0] if B == 1 else certs


def _first_step(dom: Domain, mods: Optional[List[Modulus]], K: float, kind: str, delta: Optional[float],
                h: Optional[float], cap: int) -> Tuple[float, bool]:
    """Grid spacing of the first pass and whether ``max_points`` capped it: ``h`` given ->
    ``sqrt(2) h`` (``ValueError`` beyond ``cap``), else the finest strategy-2 spacing the moduli
    ``mods`` need, clamped to ``[MIN_POINTS_PER_SIDE per side, cap]``."""
    if h is not None:
        step = _step_for_h(dom, h)
        nx, ny = grid_counts(dom, step)
        if nx * ny > cap:
            raise ValueError(f"h: a fill distance of {h:.4g} needs a {ny} x {nx} grid, more than "
                             f"max_points = {cap}")
        return step, False
    coarse = max(dom.extent) / (MIN_POINTS_PER_SIDE - 1)
    if mods is None:
        step = coarse
    else:
        hs = [_planning_h(m, K, kind, delta) for m in mods]
        step = min(coarse, _step_for_h(dom, min(hs))) if min(hs) > 0 else coarse
    return capped_step(dom, step, cap)


def _refined_step(dom: Domain, mods: List[Modulus], results: List[BlockBounds], step: float, capped: bool,
                  cap: int) -> Optional[Tuple[float, bool]]:
    """Spacing (and capped flag) of the second pass at ``omega^-1(sigma_min / 2)`` of the oriented
    maps that did not certify, or ``None`` when it would not refine the grid of spacing ``step``."""
    h2s = [m.inverse(0.5 * r.sigma_min) for m, r in zip(mods, results) if r.oriented and r.k_max is None]
    if not h2s:
        return None
    h2 = min(h2s)
    step2, capped2 = capped_step(dom, _step_for_h(dom, h2), cap) if h2 > 0 else (step, capped)
    return (step2, capped2) if step2 < step * (1.0 - 1e-9) else None


def _scan_maps(basis: Basis, dom: Domain, coeffs: torch.Tensor, aff: torch.Tensor, step: float, kind: str,
               cells: Optional[CellLipschitz], dev: torch.device, scan_grid: Any, rows: bool = False
               ) -> Tuple[ScanGrid, ScanStats, Optional[torch.Tensor], Optional[Tuple[torch.Tensor, torch.Tensor]]]:
    """Scan the grid of spacing ``step`` for the maps ``coeffs (B, n, 2)``, ``aff (B, 2, 3)``, a chunk
    of maps at a time (bounded memory); ``cells``: the knot-cell bounds of the same maps (local
    method) or ``None``. Returns the grid, the statistics, the ``(B,)`` local constants and, with
    ``rows`` and ``cells`` (``scan_grid`` :func:`scan_chunk`), the per-row ``(B, ny)`` extremes of
    the local bound (:func:`~torchppm.certificate.scan.scan`'s ``row_stats``; else ``None``)."""
    B = coeffs.shape[0]
    grid = build_grid(dom, step, dev)
    nx = grid.shape[1]
    width = 8 * basis.grid[1] if isinstance(basis, BSplineBasis) else 64
    bchunk = max(1, BATCH_ELEMS // max(1, width * nx))
    per_row = None
    if rows and cells is not None:
        per_row = (torch.full((B, grid.shape[0]), -math.inf, dtype=torch.float64, device=dev),
                   torch.full((B, grid.shape[0]), math.inf, dtype=torch.float64, device=dev))
    stats, lmax = [], []
    for b0 in range(0, B, bchunk):
        bs_ = slice(b0, min(B, b0 + bchunk))
        sub = None if cells is None else dataclasses.replace(cells, Lu=cells.Lu[bs_], Lv=cells.Lv[bs_])
        if per_row is None:
            st, lm = scan_grid(basis, coeffs[bs_], aff[bs_], grid, kind, sub)
        else:
            st, lm = scan_grid(basis, coeffs[bs_], aff[bs_], grid, kind, sub,
                               row_stats=(per_row[0][bs_], per_row[1][bs_]))
        stats.append(st)
        lmax.append(lm)
    return grid, ScanStats.cat(stats), (torch.cat(lmax) if cells is not None else None), per_row


def _injectivity(plan: _MethodPlan, dom: Domain, coeffs: torch.Tensor, aff: torch.Tensor,
                 results: List[BlockBounds], boundary: bool
                 ) -> List[Tuple[Optional[bool], Optional[bool], str]]:
    """``(boundary_injective, globally_injective, reason)`` per map (all maps of ``plan``)."""
    if not boundary:
        return [(None, None, "boundary proof skipped (boundary=False)")] * len(results)
    return global_injectivity_batch(plan.basis, dom, coeffs, aff, [r.locally for r in results],
                                    [r.sigma_lower for r in results],
                                    [plan.jacobian_modulus(b) for b in range(len(results))],
                                    [r.det_changes_sign for r in results])


def _certificate(r: BlockBounds, **kw: Any) -> Certificate:
    """A :class:`Certificate` whose proven and measured values come from ``r``; ``kw`` the rest
    (``points_within_K`` compares ``r.D_max`` with ``kw["K"]``)."""
    return Certificate(k_max=r.k_max, k_max_paper=r.k_max_paper, max_distortion_on_points=r.D_max,
                       min_sigma_on_points=r.sigma_min, max_Sigma_on_points=r.Sigma_max,
                       min_det_on_points=r.det_min, sigma_lower=r.sigma_lower, Sigma_upper=r.Sigma_upper,
                       omega_h=r.omega_h, omega_h_paper=r.omega_h_paper, points_within_K=bool(r.D_max <= kw["K"]),
                       locally_injective=r.locally, reason=r.reason, **kw)
