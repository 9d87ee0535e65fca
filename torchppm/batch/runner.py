"""Dataset-scale registration: :func:`register_many` runs every pair of a manifest, resumable,
on one of the backends of :mod:`torchppm.batch.backends`, and writes ``summary.csv`` and
``summary.jsonl``; :class:`OutputLock` keeps two runs from writing one folder at once.
"""
from __future__ import annotations

import csv
import io
import logging
import os
import shutil
import socket
import sys
import time
from dataclasses import dataclass, field
from typing import Any, Dict, Iterable, List, Mapping, Optional, Union

from .._checks import check_bool, check_int
from .._json import dumps, to_jsonable
from . import backends
from .manifest import OPTIONAL, read_manifest, register_arguments
from .task import SUMMARY_FIELDS, error_record, pair_complete, read_record, run_pair

__all__ = ["LOCK_NAME", "OutputLock", "BatchSummary", "register_many"]

log = logging.getLogger(__name__)

#: the lock file in the output folder
LOCK_NAME = ".torchppm-batch.lock"
#: register arguments that come from the manifest or the runner, not from ``register_options``
_FROM_MANIFEST = ("fixed", "moving", "mask", "fixed_mask", "moving_mask", "landmarks", "callback")


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by someone else
        return True
    return True


class OutputLock:
    """Exclusive use of a batch output folder: ``DIR/.torchppm-batch.lock`` created with
    ``O_EXCL`` holding ``pid host``. A lock left by a dead process of this host is taken over;
    a live one raises ``RuntimeError`` naming its holder.

    >>> import tempfile
    >>> d = tempfile.mkdtemp()
    >>> with OutputLock(d):
    ...     try:
    ...         OutputLock(d).acquire()
    ...     except RuntimeError as e:
    ...         print(str(e)[:29])
    output folder in use: another
    """

    def __init__(self, out_dir: str) -> None:
        self.path = os.path.join(out_dir, LOCK_NAME)
        self._held = False

    def acquire(self) -> "OutputLock":
        me = f"{os.getpid()} {socket.gethostname()}"
        for _ in range(3):
            try:
                fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                try:
                    with open(self.path, encoding="utf-8") as fh:
                        parts = fh.read().split()
                except OSError:
                    continue
                pid = int(parts[0]) if parts and parts[0].isdigit() else None
                host = parts[1] if len(parts) > 1 else None
                if pid is not None and host == socket.gethostname() and not _pid_alive(pid):
                    log.warning("taking over the stale lock %s of the dead process %d", self.path, pid)
                    try:
                        os.remove(self.path)
                    except FileNotFoundError:
                        pass
                    continue
                raise RuntimeError(f"output folder in use: another torchppm batch run (pid {pid}, host {host}) "
                                   f"holds {self.path}; wait for it, or remove the file if that run is gone")
            with os.fdopen(fd, "w", encoding="utf-8") as fh:
                fh.write(me + "\n")
            self._held = True
            return self
        raise RuntimeError(f"output folder in use: cannot take the lock {self.path}")

    def release(self) -> None:
        if self._held:
            try:
                os.remove(self.path)
            except FileNotFoundError:
                pass
            self._held = False

    def __enter__(self) -> "OutputLock":
        return self.acquire()

    def __exit__(self, *exc: Any) -> None:
        self.release()


@dataclass
class BatchSummary:
    """Outcome of :func:`register_many`.

    Attributes:
        records: one dict per pair in manifest order (keys :data:`~torchppm.batch.task.SUMMARY_FIELDS`);
            pairs not run (an interrupted run) are absent.
        out_dir: the output folder; seconds: wall time of the run; backend: ``"in-process"``,
            ``"pool(N)"`` or ``"dask(ADDRESS)"``.
    """

    records: List[Dict[str, Any]]
    out_dir: str
    seconds: float
    backend: str
    counts: Dict[str, int] = field(default_factory=dict)

    @property
    def failed(self) -> int:
        """Number of pairs with status ``error``."""
        return self.counts.get("error", 0)

    def line(self) -> str:
        """One-line summary, e.g. ``3 pairs: 2 ok, 1 skipped, 0 failed in 4.1 s (pool(2))``."""
        n = len(self.records)
        return (f"{n} pairs: {self.counts.get('ok', 0)} ok, {self.counts.get('skipped', 0)} skipped, "
                f"{self.failed} failed in {self.seconds:.1f} s ({self.backend}); summary in "
                f"{os.path.join(self.out_dir, 'summary.csv')}")


def _check_out_dir(out_dir: Any) -> str:
    if not isinstance(out_dir, (str, os.PathLike)):
        raise TypeError(f"out_dir: expected a folder path, got {type(out_dir).__name__}")
    d = os.path.abspath(os.fspath(out_dir))
    if os.path.exists(d) and not os.path.isdir(d):
        raise ValueError(f"out_dir: {d!r} exists and is not a folder")
    try:
        os.makedirs(d, exist_ok=True)
    except OSError as exc:
        raise ValueError(f"out_dir: cannot create {d!r}: {exc.strerror or exc}") from exc
    return d


def _check_options(options: Mapping[str, Any]) -> Dict[str, Any]:
    known = set(register_arguments()) - set(_FROM_MANIFEST)
    bad = sorted(set(options) - known)
    if bad:
        raise TypeError(f"register_options: {bad} are not arguments of torchppm.register "
                        f"(or come from the manifest: {list(OPTIONAL)})")
    return dict(options)


def _atomic_text(path: str, text: str) -> None:
    tmp = f"{path}.tmp-{os.getpid()}"
    with open(tmp, "w", encoding="utf-8", newline="") as fh:
        fh.write(text)
    os.replace(tmp, path)


def _write_summary(out_dir: str, records: List[Dict[str, Any]]) -> None:
    """``summary.csv`` (empty cells for missing values) and ``summary.jsonl`` (strict JSON, ``null``)."""
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(SUMMARY_FIELDS), lineterminator="\n")
    w.writeheader()
    for r in records:
        w.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in SUMMARY_FIELDS})
    _atomic_text(os.path.join(out_dir, "summary.csv"), buf.getvalue())
    _atomic_text(os.path.join(out_dir, "summary.jsonl"),
                 "".join(dumps({k: r.get(k) for k in SUMMARY_FIELDS}) + "\n" for r in records))


def _clean_partial(out_dir: str) -> None:
    """Remove the ``<id>.tmp-*`` / ``<id>.old-*`` folders an interrupted run left (lock held)."""
    for name in os.listdir(out_dir):
        if (".tmp-" in name or ".old-" in name) and os.path.isdir(os.path.join(out_dir, name)):
            shutil.rmtree(os.path.join(out_dir, name), ignore_errors=True)


def register_many(pairs: Union[str, os.PathLike, Iterable[Mapping[str, Any]]], out_dir: Union[str, os.PathLike],
                  workers: Optional[int] = None, client: Any = None, resume: bool = True, progress: bool = True,
                  retries: int = backends.DEFAULT_RETRIES, start_method: str = "auto",
                  **register_options: Any) -> BatchSummary:
    """Register every pair of a manifest and write per-pair outputs and a summary.

    Args:
        pairs: a manifest CSV path or a list of rows (see :mod:`torchppm.batch.manifest`);
            checked completely before any work (``ValueError`` naming the row).
        out_dir: output folder: ``<id>/`` per pair (report.json, displacement.npy, map.pt;
            :func:`~torchppm.batch.task.run_pair`), ``summary.csv``, ``summary.jsonl``.
        workers: processes of the local pool (default ``os.cpu_count()``); ``1`` runs in this
            process. Ignored with ``client``.
        client: a ``dask.distributed.Client``: run the pairs on its cluster instead.
        resume: skip pairs whose outputs are complete (status ``skipped``, numbers re-read from
            their report.json); ``False`` registers every pair again.
        progress: a tqdm bar over the pairs on stderr with the running count of failures.
        retries: re-runs of a task whose worker died.
        start_method: how the local pool starts its workers (:func:`~torchppm.batch.backends.pool_context`):
            ``"auto"`` (default) forks this process where the platform can and the pairs run on
            one CPU thread (no per-worker imports), else spawns; or ``"fork"``, ``"forkserver"``,
            ``"spawn"``.
        **register_options: arguments of :func:`torchppm.register` (``metric``, ``K``, ``kind``,
            ``grid``, ``levels``, ``basis``, ``max_iter`` ...), the same for every pair.
    Returns:
        a :class:`BatchSummary`. A failing pair (unreadable image, constant image, infeasible
        constraints) is recorded with its error and does not stop the run.

    Raises ``RuntimeError`` when another run holds the folder's lock, ``ValueError`` for a bad
    manifest or an output folder that is a file. On ``KeyboardInterrupt`` the summary of the
    pairs finished so far is written before the interrupt propagates; a later run with
    ``resume=True`` continues from there.

    >>> import os, tempfile, torch
    >>> from torchppm.images import write_image
    >>> d = tempfile.mkdtemp()
    >>> noise = torch.rand(1, 1, 36, 36, generator=torch.Generator().manual_seed(0))
    >>> img = torch.nn.functional.avg_pool2d(noise, 5, 1)[0]
    >>> write_image(os.path.join(d, "f.png"), img); write_image(os.path.join(d, "m.png"), img)
    >>> rows = [{"id": "a", "fixed": os.path.join(d, "f.png"), "moving": os.path.join(d, "m.png")}]
    >>> s = register_many(rows, os.path.join(d, "out"), workers=1, progress=False, grid=5, levels=1, max_iter=3)
    >>> s.counts, register_many(rows, os.path.join(d, "out"), workers=1, progress=False).counts
    ({'ok': 1}, {'skipped': 1})
    """
    t0 = time.perf_counter()
    rows = read_manifest(pairs)
    options = _check_options(register_options)
    resume = check_bool(resume, "resume")
    check_bool(progress, "progress")
    retries = check_int(retries, "retries", lo=0)
    context = backends.pool_context(start_method, threads=options.get("threads") or 1,
                                    device=options.get("device")) if client is None else None
    if client is None:
        workers = (os.cpu_count() or 1) if workers is None else check_int(workers, "workers", lo=1)
    d = _check_out_dir(out_dir)
    records: Dict[int, Dict[str, Any]] = {}
    with OutputLock(d):
        _clean_partial(d)
        todo = []
        for i, r in enumerate(rows):
            prev = read_record(d, r["id"]) if resume and pair_complete(d, r["id"]) else None
            if prev is not None:
                prev["status"] = "skipped"
                records[i] = prev
            else:
                todo.append(i)
        args = [(rows[i], d, options) for i in todo]
        if client is not None:
            backend = f"dask({getattr(client.scheduler, 'address', '?')})"
            it = backends.run_dask(run_pair, args, client, retries=retries)
        elif workers == 1 or len(todo) <= 1:
            backend = "in-process"
            it = backends.run_local(run_pair, args)
        else:
            backend = f"pool({workers})"
            it = backends.run_pool(run_pair, args, workers, retries=retries, context=context)
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=len(rows), initial=len(rows) - len(todo), desc="batch", unit="pair", file=sys.stderr)
        failed = 0
        try:
            for j, rec in it:
                i = todo[j]
                if isinstance(rec, BaseException):
                    rec = error_record(rows[i]["id"], f"task failed: {type(rec).__name__}: {rec}")
                records[i] = rec
                failed += rec["status"] == "error"
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix(failed=failed)
        finally:
            if bar is not None:
                bar.close()
            ordered = [to_jsonable(records[i]) for i in sorted(records)]
            _write_summary(d, ordered)
    counts: Dict[str, int] = {}
    for r in ordered:
        counts[r["status"]] = counts.get(r["status"], 0) + 1
    return BatchSummary(records=ordered, out_dir=d, seconds=time.perf_counter() - t0, backend=backend,
                        counts=counts)
