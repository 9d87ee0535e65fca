"""Bounded caches of the tables a registration builds from its bases' geometry.

Every level of every registration builds the same geometry-only tables again: the collocation
set ``Z`` with its basis rows (:class:`~torchppm.collocation.Collocation`), the L2 Gram matrix of
the projection (:func:`~torchppm.energies.l2_form`) and the bending form (:func:`~torchppm.
energies.biharmonic_form`). They depend only on numbers the basis and the collocation size
determine (:meth:`Basis.cache_key <torchppm.bases.base.Basis.cache_key>`), so a process that
registers many pairs of one geometry (a dataset, a benchmark, a training loop) builds them once.
Measured on 256 x 256 images, grid 19, 3 levels (one thread): 51 ms of collocation sets and Gram
matrices per registration with a bound, 11 ms of bending forms with or without one. Entries are
the objects themselves (:class:`~torchppm.collocation.Collocation` is not modified after it is
built) or copies of them (the sparse forms, which callers may scale); bases without a key (a
masked domain, bases with data of their own) are never cached.
"""
from __future__ import annotations

import threading
from collections import OrderedDict
from typing import Any, Callable, Hashable, Optional

__all__ = ["BoundedCache", "clear_caches", "COLLOCATIONS", "FORMS", "PROJECTORS"]


class BoundedCache:
    """A thread-safe least-recently-used map of at most ``maxsize`` entries.

    >>> c = BoundedCache(2)
    >>> c.get(("a",), lambda: 1), c.get(("a",), lambda: 2), c.get(None, lambda: 3)   # None: not cached
    (1, 1, 3)
    >>> _ = c.get(("b",), lambda: 4); _ = c.get(("c",), lambda: 5); len(c), c.get(("a",), lambda: 6)
    (2, 6)
    >>> import copy; d = copy.deepcopy(c); len(d), d.maxsize   # copies (and pickles) empty
    (0, 2)
    """

    def __init__(self, maxsize: int) -> None:
        self.maxsize = int(maxsize)
        self._items: "OrderedDict[Hashable, Any]" = OrderedDict()
        self._lock = threading.Lock()
        self.hits = self.misses = 0

    def get(self, key: Optional[Hashable], build: Callable[[], Any]) -> Any:
        """The entry of ``key``, built by ``build()`` when missing (``key=None``: built, not stored)."""
        if key is None:
            return build()
        with self._lock:
            if key in self._items:
                self._items.move_to_end(key)
                self.hits += 1
                return self._items[key]
        value = build()   # outside the lock: building may take milliseconds
        with self._lock:
            self.misses += 1
            self._items[key] = value
            self._items.move_to_end(key)
            while len(self._items) > self.maxsize:
                self._items.popitem(last=False)
        return value

    def __getstate__(self) -> dict:
        """Copies and pickles empty (a cache is rebuilt where it is used; the lock does not pickle)."""
        return {"maxsize": self.maxsize}

    def __setstate__(self, state: dict) -> None:
        self.__init__(state["maxsize"])

    def clear(self) -> None:
        with self._lock:
            self._items.clear()
            self.hits = self.misses = 0

    def __len__(self) -> int:
        return len(self._items)


#: collocation sets (a few MB each at 64 x 64 points: a pyramid's levels for two geometries)
COLLOCATIONS = BoundedCache(6)
#: L2 Gram matrices and bending forms (sparse, ~0.2 MB each at grid 19)
FORMS = BoundedCache(32)
#: the projectors of registration levels with their Jacobian gains, per thread
#: (:class:`~torchppm.registration.constraint.LevelProjection`; ~2 MB each at grid 19, most of it
#: the polish's dense ``W^-1``: 7 ms to build there)
PROJECTORS = BoundedCache(6)


def clear_caches() -> None:
    """Empty every cache of this module (the next registration builds its tables afresh)."""
    COLLOCATIONS.clear()
    FORMS.clear()
    PROJECTORS.clear()
