"""The parts of certified registration (:mod:`torchppm.register` puts them together).

* :mod:`.schedule`: the level schedule -- image pyramid and control-grid refinement
  (:class:`LevelSpec`, :func:`level_schedule`, :func:`pyramid_level`, :func:`transfer`);
* :mod:`.objective`: the loss of one level, similarity plus bending (:class:`LevelObjective`);
* :mod:`.optimizer`: the per-level optimiser with its convergence, best-iterate and plateau
  logic (:class:`LevelOptimizer`, Adam / L-BFGS); :mod:`.gauss_newton`: the Gauss-Newton model
  of a level loss for NCC, SSD and MI on B-spline levels and in the affine stage, and the
  Levenberg-Marquardt step (its large systems block tridiagonal: :mod:`.band_system`);
  :mod:`.newton_optimizer`: the per-level optimiser of those steps
  (:class:`~torchppm.registration.newton_optimizer.GaussNewtonOptimizer`, the default) and the
  choice of optimiser;
* :mod:`.constraint`: the projection onto the certified-distortion set (:class:`LevelProjection`),
  hard landmarks included;
* :mod:`.levels`: the set-up of one level (map, projection, loss, sub-lattice, optimiser) and the
  per-pair step; :mod:`.finish`: the certified result of a run;
* :mod:`.sampling`: random and regular sub-lattices of a level's pixels;
* :mod:`.images`, :mod:`.inputs`, :mod:`.validation`: the images, masks and metric; the checks of
  the inputs (landmarks, start, channels) and of the resources;
* :mod:`.result`: :class:`~torchppm.registration.result.RegistrationResult`.
"""
from __future__ import annotations

from .constraint import LevelProjection
from .objective import LevelObjective
from .optimizer import LevelOptimizer
from .schedule import LevelSpec, control_grids, level_schedule, pyramid_level, transfer

__all__ = ["LevelSpec", "LevelObjective", "LevelOptimizer", "LevelProjection", "control_grids",
           "level_schedule", "pyramid_level", "transfer"]
