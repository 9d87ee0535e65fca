"""The output transaction of the ``torchppm`` sub-commands: all outputs or none, inputs never touched.

:class:`Outputs` collects the files a command will write. Every path is resolved
(``os.path.realpath``) and checked when it is declared -- before the computation: an output
that is an input (the same file, also through a link), another output or a directory, or whose
extension its writer does not produce, is a :class:`CLIError` naming both arguments.
:meth:`Outputs.commit` then

1. writes every output to a temporary file in its target's folder (figures are drawn here,
   before anything is renamed) and gives it the mode of a new file (``0o666 & ~umask``);
2. renames them into place with ``SIGINT`` held, keeping a hard link (or, where links
   are not supported, the renamed original) of every file it replaces;
3. on any failure or interruption, puts every replaced file back exactly as it was (same
   inode: contents, mode and mtime), removes the new files, the temporary files and the
   folders it created, and raises -- an ``OSError`` as a one-line :class:`CLIError`.
"""
from __future__ import annotations

import os
import signal
import tempfile
import threading
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple, Union

import numpy as np

from .._json import dumps

__all__ = ["CLIError", "Outputs", "EXTENSIONS", "json_writer", "save_npy"]


class CLIError(Exception):
    """A user error: printed without a traceback, exit status 2."""


def _image_extensions() -> Tuple[str, ...]:
    from ..images import WRITE_EXTENSIONS  # the formats images.write_image produces

    return tuple(WRITE_EXTENSIONS)


#: file extensions accepted per output kind (``"image"`` follows :func:`torchppm.images.write_image`;
#: figures are PNG files: :mod:`torchppm.plotting` draws PNG)
EXTENSIONS: Dict[str, Union[Tuple[str, ...], Callable[[], Tuple[str, ...]]]] = {
    "image": _image_extensions, "figure": (".png",), "json": (".json",), "npy": (".npy",), "map": (".pt",),
}

Kind = Union[None, str, Sequence[str]]


def _extensions(kind: Kind) -> Optional[Tuple[str, ...]]:
    if kind is None:
        return None
    if isinstance(kind, str):
        if kind not in EXTENSIONS:
            raise KeyError(f"unknown output kind {kind!r}; known: {sorted(EXTENSIONS)}")
        e = EXTENSIONS[kind]
        return tuple(e() if callable(e) else e)
    return tuple(kind)


def _suffix(path: str) -> str:
    """The format suffix of ``path`` (``.nii.gz``-style compressed suffixes counted as one)."""
    root, ext = os.path.splitext(os.path.basename(path))
    if ext.lower() in (".gz", ".bz2", ".xz") and os.path.splitext(root)[1]:
        ext = os.path.splitext(root)[1] + ext
    return ext


def _same_file(a: str, b: str) -> bool:
    """``a`` and ``b`` (real paths) name the same file (equal, or one inode through a hard link)."""
    if a == b:
        return True
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


class _Item:
    __slots__ = ("label", "path", "real", "writer", "tmp", "backup", "placed")

    def __init__(self, label: str, path: str, real: str) -> None:
        self.label, self.path, self.real = label, path, real
        self.writer: Optional[Callable[[str], None]] = None
        self.tmp: Optional[str] = None
        self.backup: Optional[str] = None  # a link to (or the renamed) replaced file
        self.placed = False


class Outputs:
    """The output files of one command, written all together or not at all.

    Args:
        inputs: ``{label: path}`` of the files the command reads (``None`` paths skipped);
            no output may be one of them.

    >>> import os, tempfile
    >>> d = tempfile.mkdtemp(); src = os.path.join(d, "in.json"); _ = open(src, "w").write("{}")
    >>> out = Outputs(inputs={"FIELD": src})
    >>> try:
    ...     out.declare("--report", src, "json")
    ... except CLIError as e:
    ...     print(str(e).split(":")[0])
    --report
    >>> out.add(os.path.join(d, "r.json"), json_writer({"a": 1}), "json", "--report")
    >>> [os.path.basename(p) for p in out.commit()], sorted(os.listdir(d))
    (['r.json'], ['in.json', 'r.json'])
    """

    def __init__(self, inputs: Optional[Dict[str, Optional[str]]] = None) -> None:
        self._inputs: List[Tuple[str, str, str]] = []  # (label, path, real)
        self._items: List[_Item] = []
        for label, path in (inputs or {}).items():
            if path:
                self._inputs.append((label, path, os.path.realpath(path)))

    # ------------------------------------------------------------------ declaring
    def declare(self, label: str, path: Optional[str], kind: Kind = None) -> None:
        """Check the output ``path`` of the argument ``label`` now (``None``: not requested).

        Raises :class:`CLIError` if it is a directory, lies under a file, has an extension
        that ``kind`` (``"image"``, ``"figure"``, ``"json"``, ``"npy"``, ``"map"`` or a tuple of
        extensions) does not allow, or names an input or another output.
        """
        if path is None:
            return
        if not isinstance(path, str) or not path.strip():
            raise CLIError(f"{label}: expected a file name, got {path!r}")
        real = os.path.realpath(path)
        if self._find(real) is not None and self._find(real).label == label:
            return  # the same argument declared again
        if os.path.isdir(real):
            raise CLIError(f"{label}: {path!r} is a directory, not a file name")
        parent = os.path.dirname(real)
        while parent and not os.path.exists(parent):
            parent = os.path.dirname(parent)
        if parent and not os.path.isdir(parent):
            raise CLIError(f"{label}: cannot create {path!r}: {parent!r} is not a directory")
        exts = _extensions(kind)
        if exts is not None and not any(path.lower().endswith(e.lower()) for e in exts):
            got = _suffix(path) or "no extension"
            raise CLIError(f"{label}: {path!r} has {got!r}; supported: {', '.join(exts)}")
        for ilabel, ipath, ireal in self._inputs:
            if _same_file(real, ireal):
                raise CLIError(f"{label}: {path!r} is the input {ilabel} {ipath!r}; refusing to overwrite it")
        for it in self._items:
            if _same_file(real, it.real):
                raise CLIError(f"{label}: {path!r} is also the output {it.label} {it.path!r}")
        self._items.append(_Item(label, path, real))

    def _find(self, real: str) -> Optional[_Item]:
        for it in self._items:
            if it.real == real:
                return it
        return None

    def add(self, path: Optional[str], writer: Callable[[str], None], kind: Kind = None,
            label: Optional[str] = None) -> None:
        """Give the output ``path`` its ``writer(tmp_path)`` (declaring it first if needed);
        ``path=None`` (output not requested) is ignored."""
        if not path:
            return
        it = self._find(os.path.realpath(path))
        if it is None:
            self.declare(label or path, path, kind)
            it = self._items[-1]
        if it.writer is not None:
            raise CLIError(f"{it.label}: {path!r} is written twice")
        it.writer = writer

    @property
    def paths(self) -> List[str]:
        """The declared output paths, in order."""
        return [it.path for it in self._items]

    # ------------------------------------------------------------------ committing
    def commit(self) -> List[str]:
        """Write every output with a writer (see the module); returns the paths written.

        An interruption (``KeyboardInterrupt``) while the files are drawn leaves none of them;
        one that arrives while they are renamed is held until all are in place.
        """
        items = [it for it in self._items if it.writer is not None]
        created: List[str] = []
        cur: Optional[_Item] = None
        try:
            mode = _new_file_mode()
            for cur in items:
                self._write_tmp(cur, mode, created)
            with _SigintHeld():
                try:
                    for cur in items:
                        self._place(cur)
                except BaseException:
                    _rollback(items, created)
                    raise
                for it in items:  # committed: nothing is rolled back from here on
                    if it.backup is not None:
                        _silent_remove(it.backup)
                        it.backup = None
                    it.placed = False
                created.clear()
        except BaseException as exc:
            with _SigintHeld(deliver=False):
                _rollback(items, created)
            if isinstance(exc, OSError):
                raise CLIError(_os_message(exc, cur)) from exc
            raise
        return [it.path for it in items]

    @staticmethod
    def _write_tmp(it: _Item, mode: int, created: List[str]) -> None:
        d = os.path.dirname(it.real)
        missing = []
        p = d
        while p and not os.path.exists(p):
            missing.append(p)
            p = os.path.dirname(p)
        os.makedirs(d, exist_ok=True)
        created.extend(reversed(missing))  # parents first
        base = os.path.basename(it.real)
        # the temporary file keeps the last suffix (writers that need a compound one such as
        # ``.nii.gz`` write ``tmp + suffix`` and rename it onto ``tmp``)
        fd, tmp = tempfile.mkstemp(dir=d, prefix=f".{base}.", suffix=".tmp" + os.path.splitext(base)[1])
        os.close(fd)
        it.tmp = tmp
        it.writer(tmp)
        if not os.path.isfile(tmp):
            raise OSError(f"{it.label}: the writer produced no file")
        os.chmod(tmp, mode)

    @staticmethod
    def _place(it: _Item) -> None:
        if os.path.lexists(it.real):
            d, base = os.path.dirname(it.real), os.path.basename(it.real)
            for _ in range(100):
                bak = tempfile.mktemp(dir=d, prefix=f".{base}.", suffix=".bak")
                try:
                    os.link(it.real, bak)  # the original stays in place until it is replaced
                    break
                except FileExistsError:
                    continue
                except OSError:  # no hard links here: move the original aside
                    os.replace(it.real, bak)
                    break
            it.backup = bak
        os.replace(it.tmp, it.real)
        it.tmp = None
        it.placed = True


def _rollback(items: List[_Item], created: List[str]) -> None:
    """Undo a commit: replaced files back (same inode), new files, temporaries and folders gone."""
    for it in reversed(items):
        if it.backup is not None:
            try:
                os.replace(it.backup, it.real)
            except OSError:
                pass
            it.backup = None
        elif it.placed:
            _silent_remove(it.real)
        if it.tmp is not None:
            _silent_remove(it.tmp)
            it.tmp = None
        it.placed = False
    for d in reversed(created):  # deepest first
        try:
            os.rmdir(d)
        except OSError:
            pass


def _silent_remove(path: str) -> None:
    try:
        os.remove(path)
    except OSError:
        pass


def _new_file_mode() -> int:
    """``0o666 & ~umask``: the mode ``open()`` gives a new file (``mkstemp`` gives 0o600)."""
    um = os.umask(0)
    os.umask(um)
    return 0o666 & ~um


class _SigintHeld:
    """Context manager: a ``SIGINT`` (Ctrl-C) that arrives inside is held and, with ``deliver``,
    raised as ``KeyboardInterrupt("after the outputs were written")`` on a normal exit. A Python
    handler does the holding (a thread signal mask would not: other threads take the signal);
    a no-op off the main thread.

    >>> with _SigintHeld():
    ...     pass
    """

    def __init__(self, deliver: bool = True) -> None:
        self.deliver = deliver
        self._old: Any = None
        self._got = False

    def _hold(self, signum: int, frame: Any) -> None:
        self._got = True

    def __enter__(self) -> "_SigintHeld":
        if threading.current_thread() is threading.main_thread():
            self._old = signal.signal(signal.SIGINT, self._hold)
        return self

    def __exit__(self, exc_type: Any, *exc: Any) -> None:
        if self._old is None:
            return
        signal.signal(signal.SIGINT, self._old)
        if self._got and self.deliver and exc_type is None and self._old is not signal.SIG_IGN:
            raise KeyboardInterrupt("after the outputs were written")


def _os_message(exc: OSError, it: Optional[_Item]) -> str:
    """One line for an ``OSError`` while writing the output ``it``."""
    why = exc.strerror or str(exc)
    if it is None:
        return f"cannot write the outputs: {why}"
    return f"{it.label}: cannot write {it.path!r}: {why}"


def json_writer(obj: Any) -> Callable[[str], None]:
    """Writer of ``obj`` as strict JSON (:func:`torchppm._json.dumps`: non-finite -> ``null``)."""
    def w(path: str) -> None:
        with open(path, "w", encoding="utf-8") as fh:
            fh.write(dumps(obj, indent=2) + "\n")
    return w


def save_npy(path: str, arr: np.ndarray) -> None:
    """``np.save`` to exactly ``path`` (a path argument would get ``.npy`` appended)."""
    with open(path, "wb") as fh:
        np.save(fh, arr)
