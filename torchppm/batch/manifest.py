"""The pair manifest of a batch run: reading a CSV (or a list of rows), checking it completely
before any work (:func:`read_manifest`), and reading a pair's optional files (masks, landmarks,
ground truth).

A manifest has one row per pair: ``id, fixed, moving`` and optionally ``fixed_mask``,
``moving_mask``, ``landmarks`` (CSV ``fixed_x,fixed_y,moving_x,moving_y`` or ``.npy`` ``(N, 4)``,
pixels) and ``ground_truth`` (``.npy`` ``(H, W, 2)`` displacement in pixels, ``(x, y)``, fixed ->
moving). Relative paths resolve against the manifest's folder (the current folder for a list).

>>> import os, tempfile
>>> d = tempfile.mkdtemp()
>>> for n in ("a.png", "b.png"):
...     open(os.path.join(d, n), "wb").close()
>>> with open(os.path.join(d, "pairs.csv"), "w") as fh:
...     _ = fh.write("id,fixed,moving\\np1,a.png,b.png\\n")
>>> rows = read_manifest(os.path.join(d, "pairs.csv"))
>>> rows[0]["id"], os.path.basename(rows[0]["moving"])
('p1', 'b.png')
"""
from __future__ import annotations

import csv
import inspect
import os
import re
from typing import Any, Dict, Iterable, List, Mapping, Optional, Sequence, Tuple, Union

import numpy as np

__all__ = ["REQUIRED", "OPTIONAL", "read_manifest", "check_id", "register_arguments", "read_landmarks"]

#: columns every row has
REQUIRED = ("id", "fixed", "moving")
#: optional file columns
OPTIONAL = ("fixed_mask", "moving_mask", "landmarks", "ground_truth")
#: names in the output folder that a pair id may not take
RESERVED = ("summary.csv", "summary.jsonl")

_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")
_ROW = Dict[str, Optional[str]]


def check_id(value: Any, where: str) -> str:
    """A pair id usable as a folder name: letters, digits, ``. _ -``, not starting with a dot
    or a dash, at most 128 characters, not a reserved output name.

    >>> check_id("case_01", "manifest row 2")
    'case_01'
    >>> try:
    ...     check_id("../x", "manifest row 2")
    ... except ValueError as e:
    ...     print(e)
    manifest row 2: id '../x' is not a safe folder name (letters, digits, '.', '_', '-'; not starting with '.' or '-')
    """
    s = "" if value is None else str(value).strip()
    if not _ID.match(s) or ".tmp-" in s or ".old-" in s or s in RESERVED:
        raise ValueError(f"{where}: id {s!r} is not a safe folder name (letters, digits, '.', '_', '-'; "
                         "not starting with '.' or '-')")
    return s


def _rows_from_csv(path: str) -> Tuple[List[Mapping[str, Any]], List[str]]:
    if os.path.isdir(path):
        raise ValueError(f"manifest: {path!r} is a folder, not a CSV file")
    if not os.path.isfile(path):
        raise ValueError(f"manifest: no such file {path!r}")
    try:
        with open(path, newline="", encoding="utf-8-sig") as fh:
            reader = csv.DictReader(fh)
            cols = [c.strip() for c in (reader.fieldnames or [])]
            reader.fieldnames = cols
            rows = list(reader)
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise ValueError(f"manifest: cannot read {path!r}: {exc}") from exc
    return rows, cols


def register_arguments() -> Tuple[str, ...]:
    """Names of the arguments the installed :func:`torchppm.register` (and
    :class:`~torchppm.register.Registration`, which receives its ``**kwargs``) accepts."""
    import importlib

    reg_mod = importlib.import_module("torchppm.register")  # the module (the package exports the function)

    names = set()
    for fn in (reg_mod.register, reg_mod.Registration.__init__):
        for p in inspect.signature(fn).parameters.values():
            if p.kind not in (p.VAR_KEYWORD, p.VAR_POSITIONAL) and p.name != "self":
                names.add(p.name)
    return tuple(sorted(names))


def _column_argument(col: str, supported: Sequence[str]) -> Optional[str]:
    """The register argument that receives manifest column ``col`` (``None``: unsupported).
    ``fixed_mask`` falls back to the older ``mask`` (weights of the fixed image)."""
    if col in supported:
        return col
    if col == "fixed_mask" and "mask" in supported:
        return "mask"
    return None


def read_manifest(pairs: Union[str, os.PathLike, Iterable[Mapping[str, Any]]]) -> List[_ROW]:
    """Read and check a manifest: a CSV path, or rows (dicts, or sequences in the column order
    ``id, fixed, moving, fixed_mask, moving_mask, landmarks, ground_truth``).

    Everything is checked before any work, and the first problem raises ``ValueError`` naming
    the row (1-based data rows; ``row 2`` is the first data line of a CSV after its header) and
    the column: missing or unknown columns, empty or duplicate ids, ids that are not safe folder
    names, missing or unreadable files, and columns the installed :func:`torchppm.register`
    does not support (e.g. ``landmarks`` before it has a ``landmarks`` argument).

    Returns one dict per pair with every column (``None`` where empty) and absolute paths.
    (See the module example.)
    """
    if isinstance(pairs, (str, os.PathLike)):
        path = os.fspath(pairs)
        rows, cols = _rows_from_csv(path)
        base = os.path.dirname(os.path.abspath(path))
        first = 2
    else:
        if isinstance(pairs, (bytes, Mapping)):
            raise TypeError(f"pairs: expected a manifest path or a list of rows, got {type(pairs).__name__}")
        try:
            raw = list(pairs)
        except TypeError:
            raise TypeError(f"pairs: expected a manifest path or a list of rows, got {type(pairs).__name__}") from None
        rows, cols, base, first = [], [], os.getcwd(), 1
        seen = set()
        for i, r in enumerate(raw):
            if isinstance(r, Mapping):
                d = {str(k).strip(): v for k, v in r.items()}
            elif isinstance(r, (list, tuple)):
                if len(r) > len(REQUIRED + OPTIONAL):
                    raise ValueError(f"manifest row {i + 1}: {len(r)} values, at most "
                                     f"{len(REQUIRED + OPTIONAL)} columns are known")
                d = dict(zip(REQUIRED + OPTIONAL, r))
            else:
                raise TypeError(f"pairs: row {i + 1} is a {type(r).__name__}, expected a dict or a sequence")
            for k in d:
                if k not in seen:
                    seen.add(k)
                    cols.append(k)
            rows.append(d)
    missing = [c for c in REQUIRED if c not in cols]
    if missing:
        raise ValueError(f"manifest: missing column(s) {missing} (required: {list(REQUIRED)}, "
                         f"optional: {list(OPTIONAL)})")
    unknown = [c for c in cols if c not in REQUIRED + OPTIONAL]
    if unknown:
        raise ValueError(f"manifest: unknown column(s) {unknown} (required: {list(REQUIRED)}, "
                         f"optional: {list(OPTIONAL)})")
    if not rows:
        raise ValueError("manifest: no pairs")
    supported = register_arguments()
    out: List[_ROW] = []
    ids: Dict[str, int] = {}
    for i, r in enumerate(rows):
        where = f"manifest row {i + first}"
        pid = check_id(r.get("id"), where)
        if pid in ids:
            raise ValueError(f"{where}: duplicate id {pid!r} (first on row {ids[pid]})")
        ids[pid] = i + first
        row: _ROW = {"id": pid}
        for col in REQUIRED[1:] + OPTIONAL:
            v = r.get(col)
            v = None if v is None or (isinstance(v, float) and np.isnan(v)) else str(v).strip()
            if not v:
                if col in REQUIRED:
                    raise ValueError(f"{where} (id {pid!r}): column {col!r} is empty")
                row[col] = None
                continue
            p = v if os.path.isabs(v) else os.path.join(base, v)
            p = os.path.normpath(p)
            if not os.path.isfile(p):
                raise ValueError(f"{where} (id {pid!r}): {col} {v!r}: no such file")
            if not os.access(p, os.R_OK):
                raise ValueError(f"{where} (id {pid!r}): {col} {v!r}: not readable")
            if col in ("fixed_mask", "moving_mask", "landmarks") and _column_argument(col, supported) is None:
                raise ValueError(f"{where} (id {pid!r}): column {col!r} needs a torchppm.register with a "
                                 f"{col!r} argument; the installed version has none")
            row[col] = p
        out.append(row)
    return out


def read_landmarks(path: str) -> Tuple[np.ndarray, np.ndarray]:
    """Landmarks ``(fixed_pts (N, 2), moving_pts (N, 2))`` in pixels ``(x, y)`` from a CSV with
    columns ``fixed_x, fixed_y, moving_x, moving_y`` or an ``(N, 4)`` ``.npy``.

    >>> import tempfile
    >>> p = os.path.join(tempfile.mkdtemp(), "lm.csv")
    >>> with open(p, "w") as fh:
    ...     _ = fh.write("fixed_x,fixed_y,moving_x,moving_y\\n1,2,3,4\\n")
    >>> [a.tolist() for a in read_landmarks(p)]
    [[[1.0, 2.0]], [[3.0, 4.0]]]
    """
    if path.lower().endswith(".npy"):
        a = np.asarray(np.load(path, allow_pickle=False), dtype=np.float64)
    else:
        with open(path, newline="", encoding="utf-8-sig") as fh:
            rd = csv.DictReader(fh)
            names = ("fixed_x", "fixed_y", "moving_x", "moving_y")
            if rd.fieldnames is None or any(n not in [c.strip() for c in rd.fieldnames] for n in names):
                raise ValueError(f"landmarks: {path!r} needs the columns {list(names)}")
            rd.fieldnames = [c.strip() for c in rd.fieldnames]
            try:
                a = np.array([[float(r[n]) for n in names] for r in rd], dtype=np.float64)
            except (TypeError, ValueError) as exc:
                raise ValueError(f"landmarks: {path!r}: {exc}") from exc
    if a.ndim != 2 or a.shape[1] != 4 or a.shape[0] == 0:
        raise ValueError(f"landmarks: expected (N, 4) fixed_x, fixed_y, moving_x, moving_y in {path!r}, "
                         f"got shape {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"landmarks: NaN or inf coordinates in {path!r}")
    return a[:, :2].copy(), a[:, 2:].copy()
