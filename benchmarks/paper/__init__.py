"""The experiments of Poranne & Lipman, "Provably Good Planar Mappings" (2014), one module each.

* :mod:`.common`: constants, run settings (:data:`FULL`, :data:`QUICK`), the bar handles, the
  one-thread solve, the JSON line writer.
* :mod:`.measure`: dense / collocation distortion, the grid strategy 2 needs, certificates and
  the record of a case.
* :mod:`.render`: drawing a deformed texture through the inverse map, panels, saving.
* :mod:`.fig5`, :mod:`.fig3_6`, :mod:`.fig8`, :mod:`.horse`: the experiments.
* :mod:`.cli`: the command line (``benchmarks/paper_figures.py``, ``python -m benchmarks.paper``).

The names below are re-exported for convenience.
"""
from .cli import EXPERIMENTS, main
from .common import (ACCEPT_ALMOST, BAR_LAM, BAR_SHAPE, FULL, MAX_POINTS, PAPER_GRID, PAPER_REPORTED,
                     QUICK, Settings, bar_handles, emit, json_safe, rotation, solve_case)
from .fig3_6 import run_fig3_6
from .fig5 import run_fig5
from .fig8 import PAPER_LAM_BH, SQUARE_SHAPE, TPS_LAM, run_fig8, tps_handles
from .horse import HORSE_HANDLES, HORSE_MOVES, horse_handles, horse_mask, run_shape_aware
from .measure import (at_paper_grid, case_record, certificate_summary, certify_case, collocation_stats,
                      dense_stats, grid_needed, handle_residual_px)
from .render import (DARK, FOLD, LIGHT, RED, checker_rgb, deformed_window, fold_image_points, preimages,
                     scaled_map)

__all__ = [
    "BAR_SHAPE", "BAR_LAM", "SQUARE_SHAPE", "TPS_LAM", "PAPER_LAM_BH", "PAPER_GRID", "PAPER_REPORTED",
    "ACCEPT_ALMOST", "MAX_POINTS", "HORSE_HANDLES", "HORSE_MOVES", "LIGHT", "DARK", "RED", "FOLD",
    "Settings", "FULL", "QUICK", "EXPERIMENTS",
    "rotation", "bar_handles", "tps_handles", "horse_mask", "horse_handles",
    "solve_case", "dense_stats", "collocation_stats", "handle_residual_px", "grid_needed",
    "certificate_summary", "certify_case", "at_paper_grid", "case_record",
    "scaled_map", "preimages", "checker_rgb", "fold_image_points", "deformed_window",
    "json_safe", "emit",
    "run_fig5", "run_fig3_6", "run_fig8", "run_shape_aware", "main",
]
