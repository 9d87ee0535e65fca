"""Where the tasks of a batch run: in-process (:func:`run_local`, ``workers=1``), a local
process pool (:func:`run_pool`: one torch thread per worker, workers started as
:func:`pool_context` says) or a Dask cluster (:func:`run_dask`, the ``torchppm[distributed]``
extra). Each yields ``(index, result)`` as tasks finish; every backend runs the same task function.

Pool start-up. A spawned worker imports torch and torchppm (~2 s of CPU on the 2-core
development machine, paid by every worker, which on 100 pairs of 128 x 128 was 15 % of the
run); a forked worker inherits them from the caller at no cost. Forking is safe here only
because a worker runs its tasks on one torch thread: GNU OpenMP's thread pool does not survive
``fork``, and a forked child that enters a parallel region with two or more threads after the
parent used OpenMP hangs (reproduced with torch 2.13). So ``"auto"`` forks on Linux when
the tasks run on one CPU thread, and spawns otherwise (CUDA, more threads, macOS,
Windows).

>>> list(run_local(pow, [(2, 3), (3, 2)]))
[(0, 8), (1, 9)]
"""
from __future__ import annotations

import concurrent.futures as cf
import logging
import multiprocessing
import os
import sys
from typing import Any, Callable, Iterator, List, Optional, Sequence, Tuple

__all__ = ["START_METHODS", "pool_context", "run_local", "run_pool", "run_dask", "import_distributed", "connect",
           "DEFAULT_RETRIES", "LOCAL_CLUSTER_CONFIG"]

log = logging.getLogger(__name__)

#: times a task is re-run after its worker died (pool and Dask)
DEFAULT_RETRIES = 2

#: Dask settings under which :func:`connect` starts its ``LocalCluster``, so that a Dask worker
#: spends on a pair the CPU a pool worker does (measured on 128 x 128 pairs, 1 thread each):
#:
#: * the nanny's default ``MALLOC_TRIM_THRESHOLD_=65536`` in the worker's environment is dropped:
#:   setting it also fixes glibc's mmap threshold at 128 KiB, so every freed tensor buffer above
#:   that goes back to the kernel and is faulted in again on the next allocation (~40,000 page
#:   faults and ~0.05 s of system time per pair, 30-60 % more CPU in the task). The workers get
#:   glibc's defaults, as pool workers do; the nanny's ``OMP/MKL/OPENBLAS_NUM_THREADS=1`` stay.
#: * the worker's statistical profiler (a thread sampling every thread's stack every 10 ms) is
#:   off: only the dashboard reads its samples, and the dashboard is off.
#: * the event-loop tick of every server (a diagnostic: it logs a loop blocked for over 3 s)
#:   every 500 ms instead of 20 ms, and the memory monitors of the workers and nannies every
#:   500 ms instead of 100 ms: together the idle cluster of 2 workers used ~120 ms of CPU per
#:   second (6 % of 2 cores), now ~30 ms.
LOCAL_CLUSTER_CONFIG = {
    "distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None,
    "distributed.worker.profile.enabled": False,
    "distributed.admin.tick.interval": "500ms",
    "distributed.worker.memory.monitor-interval": "500ms",
}


#: accepted ``start_method`` values of :func:`pool_context`
START_METHODS = ("auto", "fork", "forkserver", "spawn")


def pool_context(start_method: str = "auto", threads: Optional[int] = 1,
                 device: Any = None) -> multiprocessing.context.BaseContext:
    """The multiprocessing context of a local pool whose tasks run on ``threads`` torch threads
    on ``device``: ``"auto"`` is ``"fork"`` on Linux when the tasks are single-threaded CPU
    work, else ``"spawn"``; ``"fork"`` for any other task raises ``ValueError`` (a forked
    worker would hang in OpenMP, or fail to initialise CUDA); ``"forkserver"`` preloads the
    registration modules in the server, so its workers start without importing them.

    >>> pool_context("auto", threads=4).get_start_method()
    'spawn'
    """
    from .._checks import check_choice

    start_method = check_choice(start_method, "start_method", START_METHODS)
    single = threads is not None and int(threads) == 1 and (device is None or _device_type(device) == "cpu")
    # Linux only: macOS has fork, but system frameworks are not fork-safe (Python spawns there by default)
    have_fork = sys.platform.startswith("linux") and "fork" in multiprocessing.get_all_start_methods()
    if start_method == "auto":
        start_method = "fork" if single and have_fork else "spawn"
    if start_method == "fork" and not single:
        raise ValueError(f"start_method: 'fork' needs tasks on one CPU thread (got threads={threads}, "
                         f"device={device}); use 'spawn' or 'forkserver'")
    ctx = multiprocessing.get_context(start_method)
    if start_method == "forkserver":
        ctx.set_forkserver_preload(["torchppm.batch.task"])
    return ctx


def _device_type(device: Any) -> str:
    """``"cpu"`` / ``"cuda"`` ... of a device given as a string or ``torch.device``."""
    return str(device).split(":")[0]


def run_local(fn: Callable[..., Any], args: Sequence[Tuple[Any, ...]]) -> Iterator[Tuple[int, Any]]:
    """Run ``fn(*a)`` for each ``a`` in order, in this process."""
    for i, a in enumerate(args):
        yield i, fn(*a)


def _init_worker() -> None:
    """Pool worker start-up: one torch thread, the registration modules imported once (a
    no-op import in a forked worker)."""
    import torch

    torch.set_num_threads(1)
    import torchppm.batch.task  # noqa: F401  (import cost paid once per worker)


def run_pool(fn: Callable[..., Any], args: Sequence[Tuple[Any, ...]], workers: int,
             retries: int = DEFAULT_RETRIES, context: Optional[multiprocessing.context.BaseContext] = None
             ) -> Iterator[Tuple[int, Any]]:
    """Run ``fn(*a)`` on a ``concurrent.futures.ProcessPoolExecutor`` of ``workers`` processes
    started by ``context`` (default: spawned). A worker that dies breaks the pool: the
    unfinished tasks are run again on a new pool, up to ``retries`` times (then their result
    is the exception)."""
    ctx = context if context is not None else multiprocessing.get_context("spawn")
    todo = list(range(len(args)))
    attempt = 0
    while todo:
        broken: List[int] = []
        ex = cf.ProcessPoolExecutor(max_workers=min(workers, len(todo)), mp_context=ctx, initializer=_init_worker)
        try:
            futs = {ex.submit(fn, *args[i]): i for i in todo}
            for f in cf.as_completed(futs):
                i = futs[f]
                try:
                    yield i, f.result()
                except cf.process.BrokenProcessPool as exc:
                    if attempt >= retries:
                        yield i, exc
                    else:
                        broken.append(i)
        finally:
            ex.shutdown(wait=True, cancel_futures=True)
        if broken:
            log.warning("a pool worker died; re-running %d task(s)", len(broken))
        todo, attempt = sorted(broken), attempt + 1


def import_distributed():
    """The ``distributed`` module, or an ``ImportError`` naming the extra to install."""
    try:
        import distributed
    except ImportError as exc:
        raise ImportError("Dask support needs the 'distributed' extra: pip install 'torchppm[distributed]' "
                          f"(dask[distributed]); import failed: {exc}") from exc
    return distributed


def connect(scheduler: str, workers: Optional[int], timeout: float = 10.0, start_method: str = "auto"):
    """A ``distributed.Client``: ``"local"`` starts a ``LocalCluster`` of ``workers`` processes
    with one thread each, no dashboard, under :data:`LOCAL_CLUSTER_CONFIG`, its worker processes
    started by ``start_method`` (``"auto"``: forked from this process where the platform can,
    as the local pool's, else spawned; a worker restarted later, e.g. after it died, is spawned;
    forked workers run their pairs on one thread, see :func:`torchppm._threads.fork_safe`);
    anything else is a scheduler address (``tcp://host:8786``), and one that does not answer
    within ``timeout`` seconds raises ``ValueError``. The caller closes the client (and, for
    ``"local"``, its cluster: ``client.cluster``)."""
    distributed = import_distributed()
    if scheduler == "local":
        import dask

        n = workers or os.cpu_count() or 1
        method = pool_context(start_method).get_start_method()
        config = dict(LOCAL_CLUSTER_CONFIG, **{"distributed.worker.multiprocessing-method": method})
        with dask.config.set(config):  # read by each nanny when it is created and starts its worker
            cluster = distributed.LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                                               dashboard_address=None)
        return distributed.Client(cluster)
    if "://" not in scheduler and ":" not in scheduler:
        raise ValueError(f"scheduler: expected 'local' or an address like tcp://host:8786, got {scheduler!r}")
    try:
        return distributed.Client(scheduler, timeout=timeout)
    except (OSError, TimeoutError) as exc:
        raise ValueError(f"scheduler: no Dask scheduler answers at {scheduler!r} within {timeout:g} s ({exc})") from exc


def run_dask(fn: Callable[..., Any], args: Sequence[Tuple[Any, ...]], client: Any, retries: int = DEFAULT_RETRIES,
             key_prefix: str = "torchppm") -> Iterator[Tuple[int, Any]]:
    """Submit ``fn(*a)`` for each ``a`` to the Dask ``client`` (``retries`` re-runs, e.g. after
    a worker died; Dask also reschedules the tasks of a lost worker) and yield results as they
    finish (a task that failed for good yields its exception)."""
    distributed = import_distributed()
    import uuid

    run = uuid.uuid4().hex[:8]
    futs = {}
    for i, a in enumerate(args):
        f = client.submit(fn, *a, key=f"{key_prefix}-{run}-{i}", pure=False, retries=retries)
        futs[f] = i
    try:
        for f in distributed.as_completed(list(futs)):
            i = futs[f]
            try:
                yield i, f.result()
            except Exception as exc:  # KilledWorker after the retries, a lost scheduler ...
                yield i, exc
    finally:
        for f in futs:
            f.cancel()
