"""Dataset-scale registration and tiled certification.

* :func:`register_many`: every pair of a manifest (:mod:`.manifest`), one task per pair
  (:func:`~.task.run_pair`), in-process, on a local process pool or on a Dask cluster
  (:mod:`.backends`), resumable, with ``summary.csv`` / ``summary.jsonl`` (:mod:`.runner`);
* :func:`certify_tiled`: the certificate of one large map computed tile by tile on a pool or a
  cluster, equal to :func:`torchppm.certificate.certify` (:mod:`.tiled`).

The command line is ``torchppm batch MANIFEST.csv --out DIR`` (:mod:`torchppm.cli.batch_cmd`).
"""
from __future__ import annotations

from .manifest import read_manifest
from .runner import BatchSummary, OutputLock, register_many
from .task import SUMMARY_FIELDS, run_pair
from .tiled import certify_tiled

__all__ = ["register_many", "certify_tiled", "read_manifest", "run_pair", "BatchSummary", "OutputLock",
           "SUMMARY_FIELDS"]
