"""Thread policy: how many torch intra-op threads a registration uses.

A registration is thousands of small tensor operations; on a small problem the hand-offs
between threads cost more than they save, and on a machine that other processes keep busy a
second thread mostly waits for a core (a 256 x 256 registration was measured 20x slower with
torch's default 2 threads than with 1 on a 2-core machine at load average 4-5). So:

* an explicit choice wins: ``threads=`` of the call, else the process-wide one of
  :func:`set_threads` (the CLI's ``--threads``);
* otherwise 1 thread below :data:`SMALL_PIXELS` pixels (all pairs of the batch together,
  times the metric's work per pixel: :data:`MI_WORK` for mutual information, whose Parzen
  memberships are ``bins`` numbers a pixel) or when the machine is busy (the *other* processes
  used at least the number of usable cores minus one over the last seconds, :func:`other_load`;
  where ``/proc/stat`` is not available, their 1-minute load average: the load average less this
  process's own share, :func:`own_load`), ``min(cores, 2)`` above. Measured on the
  2-core development machine, idle: the bundled 256 x 256 multimodal pair (MI) 15-30 % less wall
  time with 2 threads (0.77-0.82 s against 0.95-1.14 s), the NCC pairs no gain (0.74-0.89 s
  against 0.75-0.82 s), MI at 128 x 128 8-20 %, all with Adam steps; with Gauss-Newton steps
  (:data:`GAUSS_NEWTON_WORK`, their tensors are of every pixel) the 256 x 256 NCC pairs 12-21 %
  (`smooth` 0.22-0.24 -> 0.19 s, `affine` 0.26-0.28 -> 0.23-0.24 s, `misaligned` 0.46-0.48 ->
  0.41 s) and `multimodal` 25-28 % (0.34-0.35 -> 0.25-0.26 s), the same maps. A registration
  applies the rule to each level's pixels for that level's steps (bundled ``swirl``: its 129^2
  level 0.57 s on one thread, 0.66 s on two; its 257^2 level 0.53 s against 0.44 s). The
  moving image's ``grid_sample`` runs on every thread of the step (:func:`torchppm.sampler.sample`;
  torch's CPU kernel alone parallelises over the batch, one pair ran on one thread): ``swirl``'s
  256^2 Adam steps on two threads 2.7-3.7 -> 1.8-2.1 ms, the registration 0.85 -> 0.75 s
  (median of 5 alternated runs).

:func:`torch_threads` applies a count for the duration of a block and restores the previous
one, so library calls do not change the caller's setting; inside it (and in every projection)
the host BLAS of numpy and scipy runs on one thread (:func:`single_blas`). In a process forked after torchppm
was imported (a ``fork`` pool or Dask worker, a DataLoader worker) it applies one thread
(:func:`fork_safe`): GNU OpenMP's thread team does not survive ``fork``, and a forked child
that enters a parallel region with two or more threads after its parent used OpenMP hangs.
"""
from __future__ import annotations

import logging
import math
import os
import threading
import time
from contextlib import contextmanager
from collections import deque
from typing import Any, Deque, Iterator, Optional, Tuple

import torch

from ._checks import check_int, check_number

__all__ = ["SMALL_PIXELS", "MI_WORK", "GAUSS_NEWTON_WORK", "RECENT_SECONDS", "metric_work", "own_load", "other_load",
           "usable_cores", "choose_threads", "set_threads", "get_threads", "torch_threads", "single_blas",
           "in_forked_child", "fork_safe"]

#: problems with fewer pixels than this run on one thread (a 512 x 512 image)
SMALL_PIXELS = 512 * 512

log = logging.getLogger(__name__)

_explicit: Optional[int] = None
_forked = False

#: work per pixel of mutual information relative to NCC / SSD for the thread rule
MI_WORK = 4.0
#: work per pixel of Gauss-Newton steps (every pixel, the Gauss-Newton matrix) relative to Adam's
GAUSS_NEWTON_WORK = 4.0


def metric_work(metric: str, optimizer: str = "adam") -> float:
    """The ``per_pixel`` of :func:`choose_threads` for a registration's metric name and (resolved)
    optimiser.

    >>> metric_work("mi"), metric_work("ncc"), metric_work("ncc", "gauss-newton")
    (4.0, 1.0, 4.0)
    """
    return max(MI_WORK if metric == "mi" else 1.0, GAUSS_NEWTON_WORK if optimizer == "gauss-newton" else 1.0)

_T0 = (time.perf_counter(), time.process_time())   # about the process start (torch is imported before)

#: :func:`other_load` measures over the samples of the last this many seconds
RECENT_SECONDS = 10.0


def _cpu_sample() -> Optional[Tuple[float, float, float]]:
    """``(wall s, busy CPU s of the machine, this process's CPU s)`` now, from ``/proc/stat``
    (user, nice, system, irq, softirq and steal time of all cores); ``None`` where it cannot be
    read (not Linux)."""
    try:
        with open("/proc/stat", encoding="ascii") as fh:
            f = fh.readline().split()
        v = [int(x) for x in f[1:9]]
    except (OSError, ValueError):
        return None
    if f[0] != "cpu" or len(v) < 8:
        return None
    busy = v[0] + v[1] + v[2] + v[5] + v[6] + v[7]
    return time.perf_counter(), busy / _TICKS, time.process_time()


try:
    _TICKS = float(os.sysconf("SC_CLK_TCK"))
except (AttributeError, ValueError, OSError):   # pragma: no cover - not POSIX
    _TICKS = 100.0
_SAMPLES: Deque[Tuple[float, float, float]] = deque(maxlen=64)
_SAMPLES_LOCK = threading.Lock()


def _restart_samples() -> None:
    """Start :func:`other_load`'s window now (at import; in a forked child, whose CPU time starts
    anew, the parent's samples do not apply)."""
    with _SAMPLES_LOCK:
        _SAMPLES.clear()
        first = _cpu_sample()
        if first is not None:
            _SAMPLES.append(first)


_restart_samples()


def other_load() -> Optional[float]:
    """The cores' worth of CPU that the machine's *other* processes used over the last few
    seconds: the busy time of all cores (``/proc/stat``) less this process's own CPU time, over
    the wall time since the oldest sample of the last :data:`RECENT_SECONDS` (samples are taken
    at the calls, the first when torchppm was imported). Unlike the load average it does not
    count a process that has ended: a registration started right after another (a shell loop
    of CLI calls) saw the first one's load for a minute and ran on one thread. ``None`` where
    ``/proc/stat`` cannot be read, no time has passed, or the last sample is older than
    :data:`RECENT_SECONDS` (this call starts a new window; :func:`choose_threads` then reads the
    load average).

    >>> load = other_load()
    >>> load is None or 0.0 <= load <= usable_cores()
    True
    """
    now = _cpu_sample()
    if now is None:
        return None
    with _SAMPLES_LOCK:
        if not _SAMPLES or now[0] - _SAMPLES[-1][0] > RECENT_SECONDS:
            # no sample of the last seconds (an idle process): this one starts a new window, and
            # until the next call the load average tells
            _SAMPLES.clear()
            _SAMPLES.append(now)
            return None
        while len(_SAMPLES) > 1 and now[0] - _SAMPLES[1][0] >= RECENT_SECONDS:
            _SAMPLES.popleft()
        ref = _SAMPLES[0]
        if now[0] - _SAMPLES[-1][0] >= 0.25:   # a sample every quarter second at most
            _SAMPLES.append(now)
    dt = now[0] - ref[0]
    if dt <= 0.0:
        return None
    return min(float(usable_cores()), max(0.0, (now[1] - ref[1] - (now[2] - ref[2])) / dt))


def own_load() -> float:
    """This process's expected share of the 1-minute load average: its mean CPU use since
    torchppm was imported, damped as the load average is (``1 - exp(-t / 60 s)``).

    >>> 0.0 <= own_load() <= usable_cores()
    True
    """
    dt = time.perf_counter() - _T0[0]
    if dt <= 0.0:
        return 0.0
    u = min(float(usable_cores()), max(0.0, (time.process_time() - _T0[1]) / dt))
    return u * (1.0 - math.exp(-dt / 60.0))


def _mark_forked() -> None:
    global _forked, _SAMPLES_LOCK
    _forked = True
    _SAMPLES_LOCK = threading.Lock()   # a lock held by another thread of the parent stays held here
    _restart_samples()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_mark_forked)


def in_forked_child() -> bool:
    """Whether this process was forked from one that had imported torchppm.

    >>> in_forked_child()
    False
    """
    return _forked


def fork_safe(threads: int) -> int:
    """``threads``, or 1 in a forked child (:func:`in_forked_child`; see the module).

    >>> fork_safe(2)
    2
    """
    threads = check_int(threads, "threads", lo=1)
    if _forked and threads > 1:
        log.debug("forked process: %d torch threads requested, using 1", threads)
        return 1
    return threads


def usable_cores() -> int:
    """Cores this process may run on (its CPU affinity where the OS reports it).

    >>> usable_cores() >= 1
    True
    """
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def set_threads(threads: Optional[int]) -> None:
    """Set (``None``: clear) the process-wide explicit thread count used by :func:`choose_threads`
    when a call passes none; also applies it to torch.

    >>> set_threads(1); get_threads()
    1
    >>> set_threads(None); get_threads() is None
    True
    """
    global _explicit
    if threads is None:
        _explicit = None
        return
    _explicit = check_int(threads, "threads", lo=1)
    torch.set_num_threads(_explicit)


def get_threads() -> Optional[int]:
    """The process-wide explicit thread count (``None`` when not set)."""
    return _explicit


def choose_threads(n_pixels: int, threads: Optional[int] = None, cores: Optional[int] = None,
                   load: Optional[float] = None, per_pixel: float = 1.0) -> int:
    """Torch threads for a problem of ``n_pixels`` pixels (see the module for the rule).

    Args:
        n_pixels: pixels of the problem (``B * H * W``).
        threads: explicit count (wins; then :func:`set_threads`'s).
        cores: usable cores (default :func:`usable_cores`); load: the other processes' load in
            cores (default :func:`other_load`, else ``os.getloadavg()[0]`` less :func:`own_load`,
            0 where neither is available).
        per_pixel: work per pixel relative to NCC (:data:`MI_WORK` for mutual information).

    >>> choose_threads(256 * 256, cores=8, load=0.0), choose_threads(1024 * 1024, cores=8, load=0.0)
    (1, 2)
    >>> choose_threads(1024 * 1024, cores=2, load=3.5), choose_threads(64, threads=3)
    (1, 3)
    >>> choose_threads(256 * 256, cores=2, load=0.0, per_pixel=MI_WORK)
    2
    """
    if threads is not None:
        return check_int(threads, "threads", lo=1)
    if _explicit is not None:
        return _explicit
    n_pixels = check_int(n_pixels, "n_pixels", lo=0)
    per_pixel = check_number(per_pixel, "per_pixel", lo=0.0)
    cores = usable_cores() if cores is None else check_int(cores, "cores", lo=1)
    if load is None:
        load = other_load()
    if load is None:
        try:
            load = max(0.0, os.getloadavg()[0] - own_load())
        except (AttributeError, OSError):
            load = 0.0
    if n_pixels * per_pixel < SMALL_PIXELS or cores == 1 or load >= cores - 1:
        return 1
    return min(cores, 2)


@contextmanager
def torch_threads(threads: int) -> Iterator[int]:
    """Run a block with ``threads`` torch intra-op threads (one in a forked child), restoring the
    previous count after.

    >>> before = torch.get_num_threads()
    >>> with torch_threads(1):
    ...     torch.get_num_threads()
    1
    >>> torch.get_num_threads() == before
    True
    """
    threads = fork_safe(threads)
    old = torch.get_num_threads()
    if threads != old:
        torch.set_num_threads(threads)
    try:
        with single_blas():
            yield threads
    finally:
        if torch.get_num_threads() != old:
            torch.set_num_threads(old)


_blas = threading.Lock()
_blas_depth = 0
_blas_limiter: Any = None
_blas_controller: Any = None   # False: threadpoolctl is not installed


@contextmanager
def single_blas() -> Iterator[None]:
    """Run a block with the host BLAS (numpy's and scipy's OpenBLAS, through ``threadpoolctl``) on
    one thread, restoring the previous counts when the outermost such block ends (blocks nest, and
    overlap across threads). The cone programs' host solves are small (band Cholesky solves of a
    few hundred rows, Schur complements of tens, Anderson products) and a second OpenBLAS thread
    only waits and spins against torch's threads: single LAPACK solves of 34 x 34 systems took
    3-15 ms instead of 0.03 ms, and the bundled ``swirl`` at K=2 took 3.8-4.1 s wall (6.0-6.3 s
    CPU) with two OpenBLAS threads against 2.9-3.6 s (3.8-4.7 s CPU) with one. A no-op where
    ``threadpoolctl`` is not installed. :func:`torch_threads` blocks run inside one.

    >>> from threadpoolctl import threadpool_info
    >>> scipys = lambda: {i["num_threads"] for i in threadpool_info() if "scipy" in i["filepath"]}
    >>> with single_blas():
    ...     scipys()
    {1}
    """
    global _blas_depth, _blas_limiter, _blas_controller
    with _blas:
        if _blas_depth == 0:
            if _blas_controller is None:
                try:
                    from threadpoolctl import ThreadpoolController
                    _blas_controller = ThreadpoolController()
                except ImportError:   # pragma: no cover - a core dependency
                    _blas_controller = False
            if _blas_controller:
                _blas_limiter = _blas_controller.limit(limits=1, user_api="blas")
        _blas_depth += 1
    try:
        yield
    finally:
        with _blas:
            _blas_depth -= 1
            if _blas_depth == 0 and _blas_limiter is not None:
                _blas_limiter.restore_original_limits()
                _blas_limiter = None
