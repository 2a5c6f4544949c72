"""Safe file output: atomic writes that never clobber a user's file unless asked, CSV tables
that a spreadsheet opens as text, and the checksums with which finished outputs are verified
before they are trusted.

Every CSV the package writes goes through :func:`write_csv`: a text cell that a spreadsheet
would run as a formula (it starts with ``=``, ``+``, ``-``, ``@``, a tab or a carriage return)
gets a leading ``'``, as OWASP advises against CSV injection [1]_, and a text cell with a
carriage return is quoted so that it stays one cell.  :func:`plain_text` undoes the escape
(:func:`napari_usignal3d.read_results` does); Parquet and JSON files keep the text as it is.

References
----------
.. [1] OWASP Foundation. CSV Injection. https://owasp.org/www-community/attacks/CSV_Injection
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import os
import re
import tempfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np

__all__ = [
    "atomic_path",
    "make_folder",
    "write_error",
    "write_csv",
    "spreadsheet_text",
    "plain_text",
    "OutputExistsError",
    "OutputWriteError",
    "json_default",
    "write_json",
    "file_checksum",
    "bytes_checksum",
    "remove_stale_parts",
]

#: Digest size (bytes) of the BLAKE2b checksums: 128 bits, fast and collision-safe for files.
CHECKSUM_BYTES = 16


class OutputExistsError(FileExistsError):
    """An output file exists and ``overwrite`` was not given."""


class OutputWriteError(OSError):
    """An output could not be written (full disk, read-only folder); the message names the
    destination, never the temporary file it was written through.  ``errno`` is the OS's."""

    def __init__(self, code: int | None, message: str):
        super().__init__(message)
        self.errno = code

    def __str__(self) -> str:
        return str(self.args[0])


_FULL = (errno.ENOSPC, getattr(errno, "EDQUOT", errno.ENOSPC))
_DENIED = (errno.EACCES, errno.EPERM, errno.EROFS)


def _write_error(exc: OSError, path: Path, tmp: Path | None) -> OutputWriteError | None:
    """The error to raise instead of ``exc`` (an OSError while writing ``path`` through a
    temporary file beside it), or None when ``exc`` is not about that (let it through)."""
    name = None if exc.filename is None else Path(exc.filename)
    temporary = name is not None and (name == tmp or _PART_NAME.match(name.name) is not None)
    ours = name is None or temporary or name == path or name in path.parents
    if exc.errno in _FULL:
        what = "the disk quota is exceeded" if exc.errno != errno.ENOSPC else "the disk is full"
        return OutputWriteError(
            exc.errno,
            f"{path}: {what} (no space left on the device of {path.parent}) while writing it;"
            " nothing was replaced; free some space or write to another disk",
        )
    if exc.errno in _DENIED and ours:
        why = "the file system is read-only" if exc.errno == errno.EROFS else "permission denied"
        return OutputWriteError(
            exc.errno,
            f"{path}: cannot write it: {why} in the folder {path.parent}; write to another"
            " folder, or make this one writable",
        )
    if temporary:  # any other failure of the temporary file: say which output it was for
        return OutputWriteError(exc.errno, f"{path}: cannot write it ({exc.strerror or exc})")
    return None


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, *, overwrite: bool = False) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success rename it onto ``path``.

    A crash or an exception leaves ``path`` untouched (old content or absent) and removes the
    temporary file, so a half-written output is never mistaken for a finished one.

    Raises
    ------
    OutputExistsError
        If ``path`` exists and ``overwrite`` is False.
    """
    path = Path(path)
    if path.exists() and not overwrite:
        raise OutputExistsError(
            f"{path} already exists; pass overwrite=True (--overwrite on the command line)"
            " to replace it"
        )
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(
            prefix=f".{path.stem}.", suffix=f".part{path.suffix}", dir=path.parent
        )
    except OSError as exc:
        err = _write_error(exc, path, None)
        if err is None:
            raise
        raise err from exc
    os.close(fd)
    tmp_path = Path(tmp)
    # mkstemp creates 0600; give the output the permissions a plain open() would (umask).
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp_path, 0o666 & ~umask)
    try:
        yield tmp_path
        os.replace(tmp_path, path)
    except OSError as exc:  # a full disk, a folder made read-only meanwhile: name the output
        err = _write_error(exc, path, tmp_path)
        if err is None:
            raise
        raise err from exc
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def write_error(exc: OSError, path: str | os.PathLike) -> OutputWriteError | None:
    """The :class:`OutputWriteError` (naming ``path``, saying what is wrong) for an OSError
    raised while writing ``path``; None when ``exc`` is about something else."""
    return _write_error(exc, Path(path), None)


def make_folder(path: str | os.PathLike) -> Path:
    """Create a folder (and its parents) for outputs; an error names the folder and says
    what is wrong (:class:`OutputWriteError`: read-only, full disk) instead of ``[Errno 13]``."""
    path = Path(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        err = _write_error(exc, path, None)
        if err is None:
            raise
        raise err from exc
    return path


# -- CSV tables that a spreadsheet opens as text ----------------------------------------------
#: what makes a spreadsheet read a text cell as a formula (OWASP), and the escape itself
_FORMULA_START = ("=", "+", "-", "@", "\t", "\r", "'")


def spreadsheet_text(value):
    """``value`` with a leading ``'`` when a spreadsheet would read it as a formula (it starts
    with ``=``, ``+``, ``-``, ``@``, a tab or a carriage return) or when it starts with ``'``
    itself (so that :func:`plain_text` gives every text back); anything but text unchanged."""
    if isinstance(value, str) and value.startswith(_FORMULA_START):
        return "'" + value
    return value


def plain_text(value):
    """The text :func:`spreadsheet_text` escaped (its leading ``'`` removed)."""
    if isinstance(value, str) and len(value) > 1 and value[0] == "'":
        if value[1:].startswith(_FORMULA_START):
            return value[1:]
    return value


def _text_columns(frame) -> list:
    import pandas as pd

    return [
        c
        for c in frame.columns
        if frame[c].dtype == object or pd.api.types.is_string_dtype(frame[c].dtype)
    ]


def write_csv(frame, path: str | os.PathLike, *, overwrite: bool = False) -> Path:
    """Write a DataFrame as CSV (no index), atomically, with spreadsheet-safe text cells.

    Text cells and column names go through :func:`spreadsheet_text`; when any holds a
    carriage return, every text cell is quoted (``csv.QUOTE_NONNUMERIC``: a bare CR would
    end the row for most readers).  Rows end with ``\\n`` on every platform.

    Raises
    ------
    OutputExistsError
        If ``path`` exists and ``overwrite`` is False.
    OutputWriteError
        When it cannot be written (full disk, read-only folder).
    """
    import csv

    out = frame.copy(deep=False)  # copy-on-write: the caller's frame stays as it is
    has_cr = False
    for c in _text_columns(out):
        out[c] = out[c].map(spreadsheet_text, na_action="ignore")
        has_cr = has_cr or bool(out[c].map(lambda v: isinstance(v, str) and "\r" in v).any())
    out.columns = [spreadsheet_text(str(c)) for c in out.columns]
    has_cr = has_cr or any("\r" in c for c in out.columns)
    quoting = csv.QUOTE_NONNUMERIC if has_cr else csv.QUOTE_MINIMAL
    with atomic_path(path, overwrite=overwrite) as tmp:
        out.to_csv(tmp, index=False, quoting=quoting, lineterminator="\n")
    return Path(path)


def json_default(o):
    """``json.dumps(default=...)`` for numpy scalars and arrays and paths (else ``str``)."""
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    if isinstance(o, np.bool_):
        return bool(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


def write_json(path: str | os.PathLike, obj, *, overwrite: bool = False) -> Path:
    """Write ``obj`` as indented JSON, atomically (see :func:`atomic_path`)."""
    with atomic_path(path, overwrite=overwrite) as tmp:
        tmp.write_text(json.dumps(obj, indent=1, default=json_default))
    return Path(path)


def bytes_checksum(data: bytes) -> str:
    """BLAKE2b (128-bit) hex digest of ``data``."""
    return hashlib.blake2b(data, digest_size=CHECKSUM_BYTES).hexdigest()


def file_checksum(path: str | os.PathLike) -> str:
    """BLAKE2b (128-bit) hex digest of a file's content, read in chunks (~1 GB/s).

    Raises
    ------
    OSError
        If the file cannot be read.
    """
    with open(path, "rb") as fh:
        return hashlib.file_digest(
            fh, lambda: hashlib.blake2b(digest_size=CHECKSUM_BYTES)
        ).hexdigest()


def remove_stale_parts(folder: str | os.PathLike) -> list[Path]:
    """Delete the temporary files a killed :func:`atomic_path` left in ``folder``.

    Only names of the form ``.<stem>.<random>.part<suffix>`` are touched: they are never
    user files (:func:`atomic_path` makes them and renames them on success).
    """
    gone: list[Path] = []
    folder = Path(folder)
    if not folder.is_dir():
        return gone
    for p in folder.glob(".*.part*"):
        if _PART_NAME.match(p.name) and p.is_file():
            p.unlink(missing_ok=True)
            gone.append(p)
    return gone


# what tempfile.mkstemp(prefix=".<stem>.", suffix=".part<suffix>") makes: 8 random characters
_PART_NAME = re.compile(r"^\..*\.[a-z0-9_]{8}\.part(\.[^./]+)?$")
