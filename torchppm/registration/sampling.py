"""Stochastic similarity of registration: random sub-lattices of a level's pixels.

As elastix's random sampler does, each optimiser step may evaluate the similarity (and its
gradient) on a random subset of about ``samples`` pixels instead of all of them; every
``eval_every`` steps the loss is observed on a larger, fixed subset (:attr:`SubLattice.observed`:
the whole level up to ``2 x`` :data:`OBSERVED_PIXELS` pixels) -- it decides convergence, the best
iterate and the result, and being fixed, it compares the iterates of a level on the same
pixels. The subset here is a
random *sub-lattice*: ``r`` distinct rows and ``c`` distinct columns drawn uniformly without
replacement (``r c ~ samples``, the level's aspect ratio kept), so every pixel is included
with the same probability ``r c / (h w)`` (a mean over the subset is an unbiased estimate of
the mean over the image), and the map is still evaluated by the separable grid path of the
basis (dense products, no scatter in the backward pass) and the images stay images (masks,
``grid_sample``, every pixel-wise metric apply unchanged). Neighbourhood metrics (``"lncc"``)
need the full lattice.

Measured on the bundled 256 x 256 pairs (CPU time of the registration, min of 3, 1 thread,
one pinned core of a loaded 2-core machine; ``K=3, grid=19, levels=3``, NCC, MI for
``multimodal``, ``init="affine"`` for ``misaligned``): before, NCC on every pixel and MI on
4096 (with the earlier affine stage), against the defaults now (``samples="auto"``, the
observed lattice, :mod:`torchppm.affine`'s sub-lattices):

========== ========= ======== =====================
pair       before    now      EPE (px) before / now
========== ========= ======== =====================
identity   0.14 s    0.22 s   0 / 0
smooth     1.03 s    0.94 s   0.027 / 0.027
multimodal 1.89 s    1.35 s   0.106 / 0.091
affine     0.71 s    0.75 s   0.085 / 0.032
misaligned 2.54 s    1.08 s   0.095 / 0.046
swirl      4.16 s    3.50 s   0.098 / 0.098 (the same steps: every pixel, see below)
========== ========= ======== =====================

0 folds and a certificate on every pair. On ``affine`` the finest level ended at its start with
every pixel (its first full steps left it above its start loss) and refines now; on
``identity`` a sub-sampled step whose gradient is below Adam's eps is not taken and the level
ends at its next observation (6 steps; Adam had turned that noise into full steps, 31 of them,
0.22 s in the table). NCC sub-lattices below 16384 pixels (8192, 4096) ended the finest level before it
improved (EPE 0.066-0.30 px); ``eval_every=3`` ended ``affine``'s at its start, 8 took longer.
A level after one projected on many of its steps keeps every pixel
(:data:`torchppm.registration.levels.MAX_PROJECTED`: ``swirl``).
"""
from __future__ import annotations

import math
from typing import Any, Optional, Tuple

import torch

from .._checks import check_int

__all__ = ["SubLattice", "crop", "lattice_index", "stride_lattice"]

#: use a sub-lattice only when it has at most this fraction of the level's pixels
MAX_FRACTION = 0.5
#: pixels of the fixed random sub-lattice on which a sub-sampled level observes its loss (best
#: iterate, convergence) where the level has at least twice as many; the full lattice below
OBSERVED_PIXELS = 32768
_OBSERVED_SEED = 7919  # the observed sub-lattice's draws: apart from the steps' (seed + level)


def crop(img: torch.Tensor, sub: Optional[Tuple[torch.Tensor, torch.Tensor]]) -> torch.Tensor:
    """The pixels ``(rows[i], cols[j])`` of ``img: (..., h, w)``, ``(..., len(rows), len(cols))``
    (``img`` itself when ``sub`` is ``None``).

    >>> img = torch.arange(12.0).reshape(1, 1, 3, 4)
    >>> crop(img, (torch.tensor([0, 2]), torch.tensor([1, 3])))[0, 0].tolist()
    [[1.0, 3.0], [9.0, 11.0]]
    """
    if sub is None:
        return img
    rows, cols = sub
    h, w = img.shape[-2:]
    flat = lattice_index(sub, w).to(img.device)
    # one gather of the r c pixels (two index_selects would copy r w pixels first)
    return img.reshape(*img.shape[:-2], h * w).index_select(-1, flat).reshape(*img.shape[:-2], len(rows), len(cols))


def lattice_index(sub: Tuple[torch.Tensor, torch.Tensor], width: int) -> torch.Tensor:
    """Row-major flat indices ``(r c,)`` of the sub-lattice ``sub = (rows, cols)`` in a lattice
    of ``width`` columns.

    >>> lattice_index((torch.tensor([0, 2]), torch.tensor([1, 3])), 4).tolist()
    [1, 3, 9, 11]
    """
    rows, cols = sub
    return (rows[:, None] * width + cols[None, :]).reshape(-1)


def stride_lattice(spec: Any, max_pixels: int) -> Optional[Tuple[torch.Tensor, torch.Tensor]]:
    """Rows and columns of the regular sub-lattice of stride ``s`` (the smallest with at most
    ``max_pixels`` pixels) of a level's ``(h, w)`` lattice (``spec.shape``), or ``None`` (the
    full lattice; also for ``spec=None``): the fixed sub-lattices of the affine stage and of
    the Gauss-Newton steps on large levels.

    >>> from torchppm.domain import Domain
    >>> from torchppm.registration.schedule import level_schedule
    >>> spec = level_schedule(Domain.from_shape(256, 256), "bspline", 19, 3)[2]
    >>> [len(t) for t in stride_lattice(spec, 5000)], stride_lattice(spec, 10 ** 5)
    ([64, 64], None)
    """
    if spec is None:
        return None
    h, w = spec.shape
    s = 1
    while -(-h // s) * -(-w // s) > max_pixels:
        s += 1
    return None if s == 1 else (torch.arange(0, h, s), torch.arange(0, w, s))


class SubLattice:
    """Random sub-lattices of about ``samples`` pixels of an ``(h, w)`` lattice.

    Args:
        shape: ``(h, w)`` of the level.
        samples: pixels per draw (``None``: always the full lattice).
        seed: seed of the draws (reproducible registrations).

    Attributes:
        enabled: a draw is smaller than :data:`MAX_FRACTION` of the lattice (else the full
            lattice is used and :meth:`draw` returns ``None``).
        size: ``(r, c)`` rows and columns of a draw.
        observed: ``(rows, cols)`` of the fixed sub-lattice of the observed losses (about
            :data:`OBSERVED_PIXELS` pixels, drawn once), or ``None``: the full lattice (a
            lattice of fewer than ``OBSERVED_PIXELS / MAX_FRACTION`` pixels, or no sub-sampling).

    >>> s = SubLattice((256, 256), 4096, seed=0)
    >>> s.enabled, s.size
    (True, (64, 64))
    >>> rows, cols = s.draw()
    >>> rows.shape, bool((rows[1:] > rows[:-1]).all())
    (torch.Size([64]), True)
    >>> SubLattice((65, 65), 4096).draw() is None  # small level: the full lattice
    True
    >>> [len(t) for t in s.observed], SubLattice((129, 129), 2048).observed is None
    ([181, 181], True)
    """

    def __init__(self, shape: Tuple[int, int], samples: Optional[int], seed: int = 0) -> None:
        h, w = int(shape[0]), int(shape[1])
        self.shape = (h, w)
        self.samples = None if samples is None else check_int(samples, "samples", lo=16)
        self.size = (h, w) if self.samples is None else self._size(self.samples)
        self.enabled = self.size[0] * self.size[1] <= MAX_FRACTION * h * w
        #: the fixed sub-lattice of the observed ("full") losses: on lattices of more than
        #: ``OBSERVED_PIXELS / MAX_FRACTION`` pixels, one random draw of about
        #: :data:`OBSERVED_PIXELS` pixels kept for the whole level; ``None``: the full lattice
        self.observed = None
        if self.enabled and OBSERVED_PIXELS <= MAX_FRACTION * h * w:
            gen = torch.Generator().manual_seed(check_int(seed, "seed") + _OBSERVED_SEED)
            self.observed = self._draw(self._size(OBSERVED_PIXELS), gen)
        self._gen = torch.Generator().manual_seed(check_int(seed, "seed"))

    def _size(self, samples: int) -> Tuple[int, int]:
        """``(r, c)`` rows and columns of a sub-lattice of about ``samples`` pixels."""
        (h, w), r = self.shape, math.sqrt(samples / float(self.shape[0] * self.shape[1]))
        return max(4, min(h, round(h * r))), max(4, min(w, round(w * r)))

    def _draw(self, size: Tuple[int, int], gen: torch.Generator) -> Tuple[torch.Tensor, torch.Tensor]:
        (h, w), (r, c) = self.shape, size
        rows = torch.randperm(h, generator=gen)[:r].sort().values
        cols = torch.randperm(w, generator=gen)[:c].sort().values
        return rows, cols

    def draw(self) -> Optional[Tuple[torch.Tensor, torch.Tensor]]:
        """Sorted row and column indices ``((r,), (c,))`` of a fresh random sub-lattice, or
        ``None`` when sub-sampling is off for this lattice."""
        if not self.enabled:
            return None
        return self._draw(self.size, self._gen)
