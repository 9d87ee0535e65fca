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

Usage: ``python benchmarks/paper_figures.py [--quick] [--out DIR] [--threads N] [--only NAME ...]``
(from the repository root, also ``python -m benchmarks.paper ...``). The code lives in the
package :mod:`benchmarks.paper`, one module per experiment.
"""

if __package__:  # imported as benchmarks.paper_figures
    from .paper.cli import main
else:  # run as a script: benchmarks/ is the first entry of sys.path
    from paper.cli import main

__all__ = ["main"]

if __name__ == "__main__":
    main()
