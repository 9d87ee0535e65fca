"""Certificates: from distortion measured on collocation points to a bound on the whole domain.

Paper Sec. 4. A map ``f(x) = A x + b + sum_i c_i f_i(x)`` has singular-value functions
``Sigma(x)``, ``sigma(x)`` that are ``omega``-continuous (Lemma 2 + eq. 9). Lemma 1 then bounds
them everywhere from their values on a collocation set ``Z`` of fill distance ``h``:
``sigma(z) - omega(h) <= sigma(x) <= Sigma(x) <= Sigma(z) + omega(h)``.

This module provides

* the moduli: :func:`omega_paper` (eq. 9), :func:`paper_modulus`, the B-spline local bound
  :func:`bspline_cell_lipschitz` / :func:`local_modulus` (beyond the paper), wrapped in
  :class:`Modulus` (callable, with a monotone inverse);
* the bounds :func:`iso_bound` (eq. 11, Lemma-1 form) and :func:`conf_bound` (eq. 13);
* the three strategies :func:`strategy1` (eq. 11 / 13), :func:`strategy2` (eq. 14 / 15) and
  :func:`strategy3` (eq. 16 / 17), each returning a :class:`StrategyResult` whose ``value`` is
  ``None`` (with a ``reason``) whenever nothing can be certified;
* :func:`certify`, a tiled dense evaluation of the Jacobian on a collocation grid that turns the
  MEASURED extremes into a :class:`Certificate` (``k_max``, local and global injectivity), and
  :func:`certify_adaptive`, which refines only the blocks whose bound misses a target.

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

Layout of the package (one responsibility per module; the names below are re-exported here):

* :mod:`.moduli`: :class:`Modulus` and eq. (9) (:func:`omega_paper`, :func:`paper_modulus`);
* :mod:`.local_bound`: the B-spline local bound (:class:`CellLipschitz`,
  :func:`bspline_cell_lipschitz`, :func:`local_modulus`);
* :mod:`.bounds`: eq. (11) / (13) and strategies 1-3 (eq. 14-17), :class:`StrategyResult`;
* :mod:`.grid`: the collocation grid and the per-point local modulus field;
* :mod:`.scan`: the dense tiled evaluation of the Jacobian over a grid;
* :mod:`.injectivity`: boundary injectivity and the degree argument (global injectivity);
* :mod:`.certifier`: :class:`Certificate` and :func:`certify`;
* :mod:`.adaptive`: :func:`certify_adaptive`;
* :mod:`._validation`: argument checks shared by the modules above.
"""
from __future__ import annotations

from ._validation import _KINDS, _METHODS, _check_kind, _check_Kv, _check_nonneg, _check_pos  # noqa: F401
from .moduli import (  # noqa: F401 (compatibility re-exports)
    Modulus,
    _as_modulus,
    _basis_modulus,
    _check_coeffs,
    _coeff_norms,
    _gradient_jacobian_modulus,
    omega_paper,
    paper_modulus,
)
from .local_bound import CellLipschitz, _spectral_bound, bspline_cell_lipschitz, local_modulus  # noqa: F401
from .bounds import (  # noqa: F401 (compatibility re-exports)
    StrategyResult,
    _need_delta,
    conf_bound,
    iso_bound,
    strategy1,
    strategy2,
    strategy3,
)
from .grid import (  # noqa: F401 (compatibility re-exports)
    _Grid,
    _LocalField,
    _build_grid,
    _capped_step,
    _cells_for_grid,
    _mask_counts,
    _rect_counts,
)
from .scan import _TILE_ELEMS, _bspline_part_tiles, _generic_part_tiles, _scan, _tile_rows  # noqa: F401
from .injectivity import (  # noqa: F401 (compatibility re-exports)
    MAX_BOUNDARY_SAMPLES,
    _affine_on_boundary,
    _boundary_curve_rectangle,
    _boundary_touching_bspline,
    _global_injectivity,
    _segment_distance,
)
from .certifier import (  # noqa: F401 (compatibility re-exports)
    _BATCH_ELEMS,
    DEFAULT_MAX_POINTS,
    MIN_POINTS_PER_SIDE,
    ROUND_MARGIN,
    Certificate,
    _bounds,
    _json_safe,
    _planning_h,
    _step_for_h,
    certify,
    log,
)
from .adaptive import certify_adaptive

# the public API (unchanged from the former single module torchppm/certificate.py)
__all__ = [
    "Modulus",
    "StrategyResult",
    "CellLipschitz",
    "Certificate",
    "omega_paper",
    "paper_modulus",
    "bspline_cell_lipschitz",
    "local_modulus",
    "iso_bound",
    "conf_bound",
    "strategy1",
    "strategy2",
    "strategy3",
    "certify",
    "certify_adaptive",
]

# Also importable from here, as they were from the former module (the tests and benchmarks use
# some of them): the constants DEFAULT_MAX_POINTS, MIN_POINTS_PER_SIDE, ROUND_MARGIN,
# MAX_BOUNDARY_SAMPLES, _TILE_ELEMS, _BATCH_ELEMS and the private helpers imported above.
# Note: each constant is read by the module that defines it, so patch it there (e.g.
# ``torchppm.certificate.certifier._BATCH_ELEMS``), not on this package.
