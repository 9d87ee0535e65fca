"""Certificates: from distortion measured on collocation points to a bound on the whole domain.

Paper Sec. 4. A map ``f(x) = A x + b + sum_i c_i f_i(x)`` has singular-value functions
``Sigma(x)``, ``sigma(x)`` that are ``omega``-continuous (Lemma 2 + eq. 9). Lemma 1 then bounds
them everywhere from their values on a collocation set ``Z`` of fill distance ``h``:
``sigma(z) - omega(h) <= sigma(x) <= Sigma(x) <= Sigma(z) + omega(h)``.

This module provides

* the moduli: :func:`omega_paper` (eq. 9), :func:`paper_modulus`, the local bounds
  :func:`bspline_cell_lipschitz`, :func:`gaussian_cell_lipschitz` / :func:`local_modulus`
  (beyond the paper), wrapped in
  :class:`Modulus` (callable, with a monotone inverse);
* the bounds :func:`iso_bound` (eq. 11, Lemma-1 form) and :func:`conf_bound` (eq. 13);
* the three strategies :func:`strategy1` (eq. 11 / 13), :func:`strategy2` (eq. 14 / 15) and
  :func:`strategy3` (eq. 16 / 17), each returning a :class:`StrategyResult` whose ``value`` is
  ``None`` (with a ``reason``) whenever nothing can be certified;
* :func:`certify`, a tiled dense evaluation of the Jacobian on a collocation grid that turns the
  MEASURED extremes into a :class:`Certificate` (``k_max``, local and global injectivity),
  :func:`certify_tight`, a second, finer grid when its bound misses a target the points meet
  (what a registration's result uses), and :func:`certify_adaptive`, which refines only the
  blocks whose bound misses a target.

What ``certify`` proves (see its docstring for the exact quantities):

* ``k_max``: ``D(f; x) <= k_max`` for every ``x`` in the domain (``None`` if not proven);
* ``locally_injective``: ``sigma(x) > 0`` everywhere (proven lower bound) and ``det J > 0`` at every
  collocation point, hence ``det J > 0`` on the whole domain (every domain point is joined to a
  collocation point by a segment on which ``sigma > 0``);
* ``globally_injective``: ``True`` only with a proof that ``f`` is injective on the boundary
  (``f`` equals an affine map with ``det A > 0`` on the boundary, or, on a rectangle, the image
  of the boundary is certified to be a simple closed curve); then the degree argument below
  gives injectivity on the whole domain. ``False`` when a fold is proven (``det J`` takes both
  signs on the connected rectangle), ``None`` otherwise, with the reason.

Floating-point rounding of the float64 Jacobians is covered by a margin of
``1e-12 * max(1, Sigma_max)`` added to ``omega(h)`` inside :func:`certify`; the public bound
and strategy functions implement the equations exactly.

Layout of the package (one responsibility per module; the main names are re-exported here):

* :mod:`.moduli`: :class:`Modulus` and eq. (9) (:func:`omega_paper`, :func:`paper_modulus`);
* :mod:`.local_bound`: the local bounds of B-splines and lattice Gaussians
  (:class:`CellLipschitz`, :func:`bspline_cell_lipschitz`, :func:`gaussian_cell_lipschitz`,
  :func:`local_modulus`);
* :mod:`.bounds`: eq. (11) / (13), strategies 1-3 (eq. 14-17), :class:`StrategyResult`, and the
  bounds proven from one scan (:class:`~.bounds.BlockBounds`, :func:`~.bounds.block_bounds`);
* :mod:`.grid`: the collocation grid and the per-point local modulus field on it;
* :mod:`.scan`: the dense tiled evaluation of the Jacobian over a grid (:class:`~.scan.ScanStats`);
* :mod:`.injectivity`: boundary injectivity and the degree argument (global injectivity);
* :mod:`.certifier`: :class:`Certificate` and :func:`certify`;
* :mod:`.adaptive`: :func:`certify_adaptive`;
* :mod:`.refine`: :func:`certify_tight`;
* :mod:`.bands`: the finer pass of a tight certificate on the strips of rows above its aim;
* :mod:`.batched`: :func:`certify_batch` (per-map :func:`certify` of a batch, vectorised);
* :mod:`.strategies`: strategies 1-3 driving a handle deformation (:func:`certify_deformation`).

Argument checks use :mod:`torchppm._checks` (wrong type: ``TypeError``; wrong value: ``ValueError``).

>>> from torchppm import BSplineBasis, Domain, PlanarMap
>>> round(certify(PlanarMap(BSplineBasis(Domain.from_shape(16, 16), 6)), h=0.05).k_max, 9)
1.0
"""
from __future__ import annotations

from .adaptive import certify_adaptive
from .batched import certify_batch
from .bounds import ROUND_MARGIN, StrategyResult, conf_bound, iso_bound, strategy1, strategy2, strategy3
from .certifier import DEFAULT_MAX_POINTS, MIN_POINTS_PER_SIDE, Certificate, certify
from .injectivity import MAX_BOUNDARY_SAMPLES
from .local_bound import CellLipschitz, bspline_cell_lipschitz, gaussian_cell_lipschitz, local_modulus
from .moduli import Modulus, omega_paper, paper_modulus
from .refine import REFINE_MAX_POINTS, certify_tight
from .strategies import certify_deformation

__all__ = [
    "Modulus",
    "StrategyResult",
    "CellLipschitz",
    "Certificate",
    "omega_paper",
    "paper_modulus",
    "bspline_cell_lipschitz",
    "gaussian_cell_lipschitz",
    "local_modulus",
    "iso_bound",
    "conf_bound",
    "strategy1",
    "strategy2",
    "strategy3",
    "certify",
    "certify_adaptive",
    "certify_batch",
    "certify_deformation",
    "certify_tight",
    "DEFAULT_MAX_POINTS",
    "MIN_POINTS_PER_SIDE",
    "ROUND_MARGIN",
    "MAX_BOUNDARY_SAMPLES",
    "REFINE_MAX_POINTS",
]
