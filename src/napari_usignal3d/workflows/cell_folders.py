"""The folder of one finished batch cell: names, markers with checksums, verification.

A cell folder counts as finished only through its marker ``complete.json``, written last.  The
marker lists every output with its size and BLAKE2b checksum, records the fingerprint of the
input (size, modification time and BLAKE2b hash of the content) and carries a checksum of its
own content.  Before a finished cell is reused, all of it is verified; anything that does not
match (a file cut short, replaced or bit-flipped, a marker edited or truncated, an input changed
in place) makes the cell *damaged* or *changed*, and it is recomputed.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import unicodedata
from pathlib import Path

from napari_usignal3d.atomic_files import (
    bytes_checksum,
    file_checksum,
    json_default,
    write_json,
)

__all__ = [
    "MARKER",
    "DamagedCellError",
    "folder_name",
    "input_fingerprint",
    "same_input",
    "output_record",
    "write_marker",
    "read_marker",
    "check_marker",
    "verify_outputs",
    "read_verified",
    "clear_cell_folder",
    "marker_folders",
]

MARKER = "complete.json"
_MAX_NAME = 80  # characters of a sanitised name before its hash (folder names: 255 bytes)


class DamagedCellError(ValueError):
    """A finished cell's file does not match the checksum its marker recorded."""


def _safe(name: str) -> str:
    s = re.sub(r"[^A-Za-z0-9._+-]+", "_", str(name)).strip("._")
    return s or "_"


def folder_name(name: str) -> str:
    """A file-system-safe name for an id (cell, condition, channel), unique per id.

    A plain ASCII id (letters, digits and ``._+-``, not starting with ``.`` or ``_``) is its own
    name, so its folder is stable across versions.  Any other id becomes its sanitised form,
    ``~`` and 8 hex digits of a BLAKE2b hash of the id, NFC-normalised so that the same accented
    name typed on macOS and on Linux gives one folder (``"cell 1"`` -> ``"cell_1~78e08a2c"``;
    ``"cell_1"`` stays ``"cell_1"``).  As ``~`` never occurs in a plain name, two ids share a
    name only if they are equal or their hashes collide, which the batch planner refuses.
    """
    nfc = unicodedata.normalize("NFC", str(name))
    safe = _safe(nfc)
    if safe == nfc and len(safe) <= _MAX_NAME:
        return safe
    digest = hashlib.blake2b(nfc.encode("utf-8"), digest_size=4).hexdigest()
    return f"{safe[:_MAX_NAME]}~{digest}"


# -- inputs ---------------------------------------------------------------------------------
def input_fingerprint(path: str | os.PathLike) -> dict:
    """``{"size", "mtime_ns", "blake2b"}`` of an input file (the hash reads the whole file);
    of a zarr store (a folder), over all its files and their names.

    Raises
    ------
    OSError
        If the file cannot be read.
    """
    if Path(path).is_dir():  # a zarr store: every file of it, by relative path
        return _folder_fingerprint(Path(path))
    st = os.stat(path)
    return {"size": st.st_size, "mtime_ns": st.st_mtime_ns, "blake2b": file_checksum(path)}


def _folder_fingerprint(folder: Path) -> dict:
    """Size, latest modification time and BLAKE2b hash of a folder's files (names included)."""
    h = hashlib.blake2b(digest_size=16)
    size, mtime = 0, 0
    for p in sorted(q for q in folder.rglob("*") if q.is_file()):
        st = p.stat()
        size, mtime = size + st.st_size, max(mtime, st.st_mtime_ns)
        h.update(p.relative_to(folder).as_posix().encode("utf-8") + b"\0")
        h.update(file_checksum(p).encode("ascii"))
    return {"size": size, "mtime_ns": mtime, "blake2b": h.hexdigest()}


def same_input(recorded: dict | None, current: dict | None) -> bool:
    """Whether an input is unchanged: same size and content hash (the time stamp may differ:
    a copy that keeps the content keeps its results)."""
    if not recorded or not current or "blake2b" not in recorded:
        return False
    return recorded.get("size") == current.get("size") and (
        recorded["blake2b"] == current.get("blake2b")
    )


# -- markers --------------------------------------------------------------------------------
def output_record(folder: Path, names) -> dict[str, dict]:
    """``{name: {"size", "blake2b"}}`` of files just written to ``folder``."""
    out = {}
    for n in names:
        p = Path(folder) / n
        out[n] = {"size": p.stat().st_size, "blake2b": file_checksum(p)}
    return out


def _record_checksum(record: dict) -> str:
    body = {k: v for k, v in record.items() if k != "checksum"}
    blob = json.dumps(body, sort_keys=True, default=json_default)
    # canonical form of what a reader gets back: numpy scalars become plain numbers
    return bytes_checksum(json.dumps(json.loads(blob), sort_keys=True).encode())


def write_marker(folder: Path, record: dict) -> None:
    """Write ``complete.json`` (atomically, replacing) with a checksum of its own content."""
    record = dict(record)
    record["checksum"] = _record_checksum(record)
    write_json(Path(folder) / MARKER, record, overwrite=True)


def read_marker(folder: Path) -> dict | None:
    """The completion record of a cell folder, or None when absent or unreadable.

    The record is not verified here; see :func:`check_marker`.
    """
    try:
        rec = json.loads((Path(folder) / MARKER).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return rec if isinstance(rec, dict) else None


def check_marker(folder: Path) -> tuple[dict | None, str]:
    """``(record, "")`` for a verified marker, else ``(None, why)``; ``why`` is ``"missing"``
    when the folder has no marker at all."""
    path = Path(folder) / MARKER
    if not path.exists():
        return None, "missing"
    rec = read_marker(folder)
    if rec is None:
        return None, f"{MARKER} is unreadable"
    if "checksum" not in rec or not isinstance(rec.get("files"), dict):
        return None, f"{MARKER} has no checksums (written by an older version)"
    if rec["checksum"] != _record_checksum(rec):
        return None, f"{MARKER} does not match its checksum"
    return rec, ""


def verify_outputs(folder: Path, record: dict) -> str:
    """``""`` when every file the marker lists matches its size and checksum, else why not."""
    for name, meta in record["files"].items():
        p = Path(folder) / name
        try:
            if p.stat().st_size != meta.get("size") or file_checksum(p) != meta.get("blake2b"):
                return f"{name} does not match its checksum"
        except OSError:
            return f"{name} is missing"
    return ""


def read_verified(folder: Path, record: dict, name: str) -> bytes:
    """The bytes of one output of a finished cell, after checking them against the marker.

    Raises
    ------
    DamagedCellError
        If the file is missing, not listed, or does not match its checksum.
    """
    meta = record["files"].get(name)
    try:
        data = (Path(folder) / name).read_bytes()
    except OSError as exc:
        raise DamagedCellError(f"{Path(folder) / name}: {exc}") from exc
    if meta is None or bytes_checksum(data) != meta.get("blake2b"):
        raise DamagedCellError(f"{Path(folder) / name} does not match its checksum")
    return data


def clear_cell_folder(folder: Path) -> None:
    """Remove the marker first, then leftovers of a killed run (temp files, old outputs)."""
    folder = Path(folder)
    (folder / MARKER).unlink(missing_ok=True)
    if folder.exists():
        for p in folder.iterdir():
            if p.is_file():
                p.unlink(missing_ok=True)


def marker_folders(output_dir: str | os.PathLike) -> list[Path]:
    """Every cell folder under ``output_dir/cells`` that holds a marker, sorted (label cells
    grouped by hundreds: ``cells/<condition>/<cell>/labels/<group>/<label>/t0000``)."""
    cells = Path(output_dir) / "cells"
    found = [*cells.glob(f"*/*/t*/{MARKER}"), *cells.glob(f"*/*/labels/*/*/t*/{MARKER}")]
    return sorted(p.parent for p in found)
