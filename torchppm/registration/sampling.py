"""Stochastic similarity of registration: random sub-lattices of a level's pixels.

As elastix's random sampler does, each optimiser step may evaluate the similarity (and its
gradient) on a random subset of about ``samples`` pixels instead of all of them; the full
evaluation still decides convergence, the best iterate and the result. The subset here is a
random *sub-lattice*: ``r`` distinct rows and ``c`` distinct columns drawn uniformly without
replacement (``r c ~ samples``, the level's aspect ratio kept), so every pixel is included
with the same probability ``r c / (h w)`` (a mean over the subset is an unbiased estimate of
the mean over the image), and the map is still evaluated by the separable grid path of the
basis (dense products, no scatter in the backward pass) and the images stay images (masks,
``grid_sample``, every pixel-wise metric apply unchanged). Neighbourhood metrics (``"lncc"``)
need the full lattice.
"""
from __future__ import annotations

import math
from typing import Optional, Tuple

import torch

from .._checks import check_int

__all__ = ["SubLattice", "crop"]

#: use a sub-lattice only when it has at most this fraction of the level's pixels
MAX_FRACTION = 0.5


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
    return img.index_select(-2, rows.to(img.device)).index_select(-1, cols.to(img.device))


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

    >>> s = SubLattice((256, 256), 4096, seed=0)
    >>> s.enabled, s.size
    (True, (64, 64))
    >>> rows, cols = s.draw()
    >>> rows.shape, bool((rows[1:] > rows[:-1]).all())
    (torch.Size([64]), True)
    >>> SubLattice((65, 65), 4096).draw() is None  # small level: the full lattice
    True
    """

    def __init__(self, shape: Tuple[int, int], samples: Optional[int], seed: int = 0) -> None:
        h, w = int(shape[0]), int(shape[1])
        self.shape = (h, w)
        self.samples = None if samples is None else check_int(samples, "samples", lo=16)
        if self.samples is None:
            self.size = (h, w)
        else:
            r = math.sqrt(self.samples / float(h * w))
            self.size = (max(4, min(h, round(h * r))), max(4, min(w, round(w * r))))
        self.enabled = self.size[0] * self.size[1] <= MAX_FRACTION * h * w
        self._gen = torch.Generator().manual_seed(check_int(seed, "seed"))

    def draw(self) -> Optional[Tuple[torch.Tensor, torch.Tensor]]:
        """Sorted row and column indices ``((r,), (c,))`` of a fresh random sub-lattice, or
        ``None`` when sub-sampling is off for this lattice."""
        if not self.enabled:
            return None
        (h, w), (r, c) = self.shape, self.size
        rows = torch.randperm(h, generator=self._gen)[:r].sort().values
        cols = torch.randperm(w, generator=self._gen)[:c].sort().values
        return rows, cols
