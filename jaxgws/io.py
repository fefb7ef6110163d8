"""Grasp and result files: reading, validating and writing what ``jaxgws score`` and ``sample`` use.

Grasp files (``k`` grasps of ``n`` contacts, normals pointing INTO the object):

- ``.npz``: ``contacts`` and ``normals`` ``(k, n, 3)``; optional ``com`` ``(3,)`` or ``(k, 3)`` and
  ``mu`` scalar or ``(k,)`` (the files ``jaxgws sample`` writes).
- ``.npy``: a float array ``(k, n, 6)``, each contact's point then normal, or a structured array of
  ``k`` records with fields ``contacts`` and ``normals`` of shape ``(n, 3)``.
- ``.csv``: a header row, then one grasp per row. Columns ``p{i}x,p{i}y,p{i}z,n{i}x,n{i}y,n{i}z``
  for contact ``i = 0 .. n-1`` (any order), optionally ``mu`` and a centre of mass per grasp
  ``comx,comy,comz`` (a file of many objects). Blank lines and lines starting with ``#`` are
  skipped.
- ``.parquet`` (needs pyarrow): one grasp per row, the CSV's columns as float columns; a centre of
  mass per grasp (``comx,comy,comz`` columns, e.g. one object per row group) or for the whole file
  in the schema metadata key ``com`` (JSON).

Result files hold ``q`` and ``force_closure`` per grasp (``.npz``, ``.csv``, or ``.parquet`` with
pyarrow). Every problem raises :class:`GraspFileError` with one line naming the file, and the line
and grasp where it applies; writes go through a temporary file, so a crash never leaves half a file.
"""

from __future__ import annotations

import csv
import importlib.util
import json
import os
import re
import zipfile
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

GRASP_SUFFIXES = (".npz", ".npy", ".csv", ".parquet")
RESULT_SUFFIXES = (".npz", ".csv", ".parquet")


class GraspFileError(ValueError):
    """A missing, unreadable or malformed grasp file, or a bad output path."""


@dataclass(frozen=True)
class GraspFile:
    """Grasps read from a file: ``contacts``/``normals`` ``(k, n, 3)``, optional ``com``, ``mu``.

    ``lines``: ``(k,)`` line number of each grasp in a CSV file (None for binary files).
    """

    path: str
    contacts: np.ndarray
    normals: np.ndarray
    com: np.ndarray | None
    mu: np.ndarray | None
    lines: np.ndarray | None

    def where(self, i: int) -> str:
        if self.lines is not None:
            return f"{self.path}: line {int(self.lines[i])} (grasp {i})"
        return f"{self.path}: grasp {i}"


def check_suffix(path: str, allowed: tuple[str, ...], what: str) -> str:
    ext = os.path.splitext(path)[1].lower()
    if ext not in allowed:
        raise GraspFileError(
            f"{path}: {what} must end in one of {', '.join(allowed)}, not {ext or '(none)'}"
        )
    return ext


def _float_array(path: str, name: str, x: Any) -> np.ndarray:
    try:
        return np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise GraspFileError(f"{path}: array {name!r} is not numeric ({err})") from err


def _read_npz(path: str) -> GraspFile:
    if not zipfile.is_zipfile(path):
        raise GraspFileError(f"{path}: not an .npz file (an .npz is a zip archive of .npy arrays)")
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
    except Exception as err:
        raise GraspFileError(f"{path}: cannot read as .npz ({err})") from err
    missing = [k for k in ("contacts", "normals") if k not in arrays]
    if missing:
        raise GraspFileError(
            f"{path}: missing array(s) {', '.join(missing)} (has: {', '.join(arrays) or 'none'})"
        )
    get = {k: _float_array(path, k, v) for k, v in arrays.items() if k in ("contacts", "normals")}
    com = _float_array(path, "com", arrays["com"]) if "com" in arrays else None
    mu = _float_array(path, "mu", arrays["mu"]) if "mu" in arrays else None
    return GraspFile(path, get["contacts"], get["normals"], com, mu, None)


def _read_npy(path: str) -> GraspFile:
    try:
        data = np.load(path, allow_pickle=False, mmap_mode="r")
    except Exception as err:
        raise GraspFileError(f"{path}: cannot read as .npy ({err})") from err
    if data.dtype.names:
        missing = [k for k in ("contacts", "normals") if k not in data.dtype.names]
        if missing:
            raise GraspFileError(f"{path}: structured array lacks field(s) {', '.join(missing)}")
        contacts = _float_array(path, "contacts", data["contacts"])
        normals = _float_array(path, "normals", data["normals"])
    else:
        if data.ndim != 3 or data.shape[-1] != 6:
            raise GraspFileError(
                f"{path}: expected an array of shape (k, n, 6) (point then normal per contact), "
                f"got {data.shape}"
            )
        arr = _float_array(path, "array", data)
        contacts, normals = arr[..., :3], arr[..., 3:]
    return GraspFile(path, contacts, normals, None, None, None)


_CSV_COLUMN = re.compile(r"^([pn])(\d+)([xyz])$")


class _Layout(NamedTuple):
    """Columns of a CSV or Parquet grasp table: ``n`` contacts, ``index`` ``(n, 2, 3)`` of each
    ``(contact, p|n, xyz)`` slot, the ``mu`` column and the ``com`` columns ``(3,)`` (or None)."""

    n: int
    index: np.ndarray
    mu: int | None
    com: np.ndarray | None


_COM_COLUMNS = ("comx", "comy", "comz")


def _csv_layout(path: str, header: list[str], line: int) -> _Layout:
    """The layout of a header; :class:`GraspFileError` for unknown, repeated or missing columns."""
    slots: dict[tuple[int, int, int], int] = {}
    mu_col = None
    com_cols: dict[str, int] = {}
    for j, name in enumerate(header):
        m = _CSV_COLUMN.match(name)
        if name == "mu":
            mu_col = j
        elif name in _COM_COLUMNS:
            com_cols[name] = j
        elif m:
            key = (int(m[2]), "pn".index(m[1]), "xyz".index(m[3]))
            if key in slots:
                raise GraspFileError(f"{path}: line {line}: column {name!r} appears twice")
            slots[key] = j
        else:
            raise GraspFileError(
                f"{path}: line {line}: unknown column {name!r}; expected a header like "
                "p0x,p0y,p0z,n0x,n0y,n0z,p1x,... (and optionally mu, comx,comy,comz)"
            )
    if com_cols and len(com_cols) != 3:
        missing = ", ".join(c for c in _COM_COLUMNS if c not in com_cols)
        raise GraspFileError(f"{path}: line {line}: the header lacks column(s) {missing}")
    if not slots:
        raise GraspFileError(f"{path}: line {line}: the header names no contact columns (p0x, ...)")
    n = 1 + max(k[0] for k in slots)
    index = np.zeros((n, 2, 3), dtype=np.int64)
    for i in range(n):
        for a, kind in enumerate("pn"):
            for b, axis in enumerate("xyz"):
                if (i, a, b) not in slots:
                    raise GraspFileError(
                        f"{path}: line {line}: the header lacks column {kind}{i}{axis}"
                    )
                index[i, a, b] = slots[(i, a, b)]
    com = np.asarray([com_cols[c] for c in _COM_COLUMNS]) if com_cols else None
    return _Layout(n, index, mu_col, com)


def _read_csv(path: str) -> GraspFile:
    header = None
    rows: list[list[float]] = []
    lines: list[int] = []
    try:
        with open(path, newline="", encoding="utf-8") as fh:
            reader = csv.reader(fh)
            for row in reader:
                line = reader.line_num
                if not row or not "".join(row).strip() or row[0].lstrip().startswith("#"):
                    continue
                if header is None:
                    header = [c.strip() for c in row]
                    layout = _csv_layout(path, header, line)
                    continue
                if len(row) != len(header):
                    raise GraspFileError(
                        f"{path}: line {line}: expected {len(header)} fields, got {len(row)}"
                    )
                try:
                    rows.append([float(c) for c in row])
                except ValueError:
                    j = next(j for j, c in enumerate(row) if not _is_float(c))
                    raise GraspFileError(
                        f"{path}: line {line}, column {header[j]!r}: "
                        f"cannot read {row[j].strip()!r} as a number"
                    ) from None
                lines.append(line)
    except UnicodeDecodeError as err:
        raise GraspFileError(f"{path}: not a UTF-8 text CSV file ({err.reason})") from err
    except csv.Error as err:
        raise GraspFileError(f"{path}: malformed CSV ({err})") from err
    if header is None:
        raise GraspFileError(f"{path}: the file is empty (no header row)")
    table = np.asarray(rows, dtype=np.float64).reshape(len(rows), len(header))
    grasp = table[:, layout.index]  # (k, n, 2, 3)
    mu = table[:, layout.mu] if layout.mu is not None else None
    com = table[:, layout.com] if layout.com is not None else None
    return GraspFile(
        path, grasp[:, :, 0], grasp[:, :, 1], com, mu, np.asarray(lines, dtype=np.int64)
    )


def _read_parquet(path: str) -> GraspFile:
    if not have_pyarrow():
        raise GraspFileError(f"{path}: reading .parquet needs pyarrow (pip install pyarrow)")
    import pyarrow.parquet as pq

    try:
        table = pq.read_table(path)
    except Exception as err:  # pyarrow raises several types for damaged files
        raise GraspFileError(f"{path}: cannot read as .parquet ({err})") from err
    names = list(table.column_names)
    layout = _csv_layout(path, names, 1)
    try:
        cols = np.stack([table.column(j).to_numpy() for j in range(len(names))], axis=1)
    except Exception as err:
        raise GraspFileError(f"{path}: columns must be numbers without nulls ({err})") from err
    cols = _float_array(path, "columns", cols)
    grasp = cols[:, layout.index]  # (k, n, 2, 3)
    meta = table.schema.metadata or {}
    com = cols[:, layout.com] if layout.com is not None else None
    if b"com" in meta and com is not None:
        raise GraspFileError(f"{path}: both com columns and a com in the metadata: keep one")
    if b"com" in meta:
        try:
            com = _float_array(path, "com", json.loads(meta[b"com"]))
        except ValueError as err:
            raise GraspFileError(f"{path}: metadata 'com' is not a JSON list of 3 numbers") from err
    mu = cols[:, layout.mu] if layout.mu is not None else None
    return GraspFile(path, grasp[:, :, 0], grasp[:, :, 1], com, mu, None)


def _is_float(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _validate(g: GraspFile) -> GraspFile:
    path = g.path
    if g.contacts.ndim != 3 or g.contacts.shape[-1] != 3:
        raise GraspFileError(f"{path}: contacts must have shape (k, n, 3), got {g.contacts.shape}")
    if g.normals.shape != g.contacts.shape:
        raise GraspFileError(
            f"{path}: normals {g.normals.shape} and contacts {g.contacts.shape} differ in shape"
        )
    k, n, _ = g.contacts.shape
    if k == 0:
        raise GraspFileError(f"{path}: the file holds no grasps")
    if n < 2:
        raise GraspFileError(f"{path}: a grasp needs at least 2 contacts, got {n}")
    for name, x in (("contacts", g.contacts), ("normals", g.normals)):
        bad = ~np.all(np.isfinite(x), axis=(1, 2))
        if bad.any():
            raise GraspFileError(f"{g.where(int(np.argmax(bad)))}: {name} contain NaN or inf")
    length = np.linalg.norm(g.normals, axis=-1)
    zero = length <= 1e-12
    if zero.any():
        i, j = np.argwhere(zero)[0]
        raise GraspFileError(f"{g.where(int(i))}: the normal of contact {int(j)} has zero length")
    if g.com is not None and (g.com.shape not in ((3,), (k, 3)) or not np.all(np.isfinite(g.com))):
        raise GraspFileError(
            f"{path}: com must be finite with shape (3,) or ({k}, 3), got {g.com.shape}"
        )
    if g.mu is not None:
        if g.mu.shape not in ((), (k,)):
            raise GraspFileError(
                f"{path}: mu must be a scalar or have shape ({k},), got {g.mu.shape}"
            )
        bad = ~(np.isfinite(g.mu) & (g.mu > 0))
        if np.any(bad):
            i = int(np.argmax(np.atleast_1d(bad)))
            raise GraspFileError(f"{g.where(i) if g.mu.ndim else path}: mu must be finite and > 0")
    return g


def read_grasps(path: str) -> GraspFile:
    """Read and validate a grasp file (.npz, .npy, .csv); raises :class:`GraspFileError`."""
    ext = check_suffix(path, GRASP_SUFFIXES, "a grasp file")
    if not os.path.isfile(path):
        raise GraspFileError(f"{path}: no such file")
    reader = {".npz": _read_npz, ".npy": _read_npy, ".csv": _read_csv, ".parquet": _read_parquet}
    return _validate(reader[ext](path))


@dataclass(frozen=True)
class GraspFileInfo:
    """What a grasp file holds, read from its headers: ``rows`` grasps, a centre of mass or not."""

    path: str
    rows: int
    has_com: bool


def grasp_file_info(path: str) -> GraspFileInfo:
    """Count the grasps of a file without reading them where the format allows (.npz, .npy,
    .parquet: headers only; .csv is read whole). Raises :class:`GraspFileError`."""
    ext = check_suffix(path, GRASP_SUFFIXES, "a grasp file")
    if not os.path.isfile(path):
        raise GraspFileError(f"{path}: no such file")
    try:
        if ext == ".npz":
            if not zipfile.is_zipfile(path):
                raise GraspFileError(f"{path}: not an .npz file (a zip archive of .npy arrays)")
            with zipfile.ZipFile(path) as z:
                names = set(z.namelist())
                if "contacts.npy" not in names:
                    raise GraspFileError(f"{path}: missing array contacts")
                with z.open("contacts.npy") as fh:
                    version = np.lib.format.read_magic(fh)
                    read = (
                        np.lib.format.read_array_header_1_0
                        if version == (1, 0)
                        else np.lib.format.read_array_header_2_0
                    )
                    shape = read(fh)[0]
            return GraspFileInfo(path, int(shape[0]) if shape else 0, "com.npy" in names)
        if ext == ".npy":
            return GraspFileInfo(path, int(np.load(path, mmap_mode="r").shape[0]), False)
        if ext == ".parquet":
            if not have_pyarrow():
                raise GraspFileError(f"{path}: reading .parquet needs pyarrow")
            import pyarrow.parquet as pq

            f = pq.ParquetFile(path)
            meta = f.schema_arrow.metadata or {}
            has_com = b"com" in meta or set(_COM_COLUMNS) <= set(f.schema_arrow.names)
            return GraspFileInfo(path, int(f.metadata.num_rows), has_com)
    except GraspFileError:
        raise
    except Exception as err:  # damaged headers: numpy, zipfile and pyarrow raise many types
        raise GraspFileError(f"{path}: cannot read as {ext} ({err})") from err
    g = read_grasps(path)
    return GraspFileInfo(path, len(g.contacts), g.com is not None)


def write_grasps(path: str, contacts, normals, com, mu: float, **extra: Any) -> None:
    """Write grasps as .npz (``contacts``, ``normals``, ``com``, ``mu``, extras), .csv or .parquet.

    .csv keeps the points and normals, and a per-grasp com ``(k, 3)`` as ``comx,comy,comz``;
    .parquet adds ``mu`` and the com (columns when per grasp, else the file's metadata).
    """
    ext = check_suffix(path, (".npz", ".csv", ".parquet"), "a grasp output")
    if ext == ".npz":
        atomic_write(
            path,
            lambda fh: np.savez(fh, contacts=contacts, normals=normals, com=com, mu=mu, **extra),
        )
        return
    k, n, _ = contacts.shape
    header = [f"{c}{i}{a}" for i in range(n) for c in "pn" for a in "xyz"]
    table = np.concatenate([contacts, normals], axis=-1).reshape(k, 6 * n)
    com = np.asarray(com, dtype=np.float64)
    if com.ndim == 2:
        header += list(_COM_COLUMNS)
        table = np.concatenate([table, com.reshape(k, 3)], axis=1)
    if ext == ".parquet":
        import pyarrow as pa
        import pyarrow.parquet as pq

        cols = {name: table[:, j] for j, name in enumerate(header)}
        cols["mu"] = np.broadcast_to(np.asarray(mu, dtype=np.float64), (k,))
        t = pa.table(cols)
        if com.ndim == 1:
            t = t.replace_schema_metadata({"com": json.dumps(com.tolist())})
        atomic_write(path, lambda fh: pq.write_table(t, fh))
        return

    def write(fh):
        text = [",".join(header)]
        text += [",".join(repr(float(v)) for v in row) for row in table]
        fh.write(("\n".join(text) + "\n").encode())

    atomic_write(path, write)


def atomic_write(path: str, write: Callable[[Any], None]) -> None:
    """Write through a temporary file and rename, so a crash never leaves a half file."""
    tmp = f"{path}.tmp{os.getpid()}"
    try:
        with open(tmp, "wb") as fh:
            write(fh)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def check_writable(path: str, what: str = "the output") -> None:
    """Raise :class:`GraspFileError` unless ``path`` can be written (or replaced) as a file.

    Checked before any work: ``path`` is not a folder or other non-file, its folder exists, an
    existing file is not read-only, and a temporary file can be created beside it (what
    :func:`atomic_write` needs).
    """
    if os.path.isdir(path):
        raise GraspFileError(f"{path}: {what} is a folder; name a file")
    if os.path.lexists(path) and not os.path.isfile(path):
        raise GraspFileError(f"{path}: {what} exists and is not a regular file")
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        why = "is not a folder" if os.path.exists(folder) else "does not exist"
        raise GraspFileError(f"{path}: the folder of {what}, {folder}, {why}")
    # No write bit counts even for root, who could replace it: the user protected that file.
    if os.path.exists(path) and (not os.access(path, os.W_OK) or not os.stat(path).st_mode & 0o222):
        raise GraspFileError(f"{path}: {what} exists and is read-only; remove it or name another")
    probe = f"{path}.tmp{os.getpid()}"
    try:
        with open(probe, "xb"):
            pass
        os.remove(probe)
    except OSError as err:
        raise GraspFileError(f"{path}: cannot write {what} in {folder} ({err.strerror})") from err


def have_pyarrow() -> bool:
    return importlib.util.find_spec("pyarrow") is not None


def write_results(path: str, q: np.ndarray, fc: np.ndarray, meta: dict[str, Any]) -> None:
    """Write ``q`` and ``force_closure`` (``(k,)`` each) as .npz, .csv or .parquet."""
    ext = check_suffix(path, RESULT_SUFFIXES, "the output")
    if ext == ".npz":
        atomic_write(path, lambda fh: np.savez(fh, q=q, force_closure=fc, **meta))
    elif ext == ".csv":

        def write(fh):
            lines = ["index,q,force_closure"]
            lines += [
                f"{i},{float(v)!r},{int(b)}" for i, (v, b) in enumerate(zip(q, fc, strict=True))
            ]
            fh.write(("\n".join(lines) + "\n").encode())

        atomic_write(path, write)
    else:
        import pyarrow as pa
        import pyarrow.parquet as pq

        table = pa.table({"index": np.arange(len(q)), "q": q, "force_closure": fc})
        table = table.replace_schema_metadata({k: json.dumps(v) for k, v in meta.items()})
        atomic_write(path, lambda fh: pq.write_table(table, fh))
