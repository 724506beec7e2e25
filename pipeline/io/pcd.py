"""A reader for PCL's .pcd point-cloud files (ASCII and binary).

Written by hand on purpose: the only libraries that read PCD (open3d, pcl
bindings, pypcd) are large native dependencies or unmaintained, and the
format is a short text header followed by a table, which numpy reads
directly. Only what PIPG needs is kept: the ``x y z`` fields and PCL's packed
colour (``rgb`` or ``rgba``). ``binary_compressed`` (LZF) files are refused
with a hint to convert them, rather than decompressed slowly in Python.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np

from pipeline.errors import CaptureError

# The header is a few hundred bytes; a "header" longer than this is not a PCD file.
_MAX_HEADER_LINES = 64
_TYPES = {"F": "f", "I": "i", "U": "u"}


def read_pcd(path: Path, max_points: int) -> tuple[np.ndarray, np.ndarray | None]:
    """Read a .pcd file.

    Args:
        path: The file.
        max_points: Refuse a file holding more points, before its data is read.

    Returns:
        (N,3) float64 points in the file's frame and units, and (N,3) uint8 RGB
        colours or None.

    Raises:
        CaptureError: the file is unreadable, malformed, too large or compressed.
    """
    name = path.name
    try:
        with open(path, "rb") as f:
            header, data = _read_header(f, name)
            n = _point_count(header, name)
            if n == 0:
                raise CaptureError(f"{name}: holds no points")
            if n > max_points:
                raise CaptureError(f"{name}: holds {n} points; the limit is {max_points} (downsample it first)")
            dtype, columns = _layout(header, name)
            table: np.ndarray | dict[str, np.ndarray]
            if data == "ascii":
                table = _read_ascii(f.read(), n, columns, name)
            elif data == "binary":
                raw = f.read(n * dtype.itemsize)
                if len(raw) < n * dtype.itemsize:
                    raise CaptureError(
                        f"{name}: truncated: {n} points need {n * dtype.itemsize} bytes of data, found {len(raw)}"
                    )
                table = np.frombuffer(raw, dtype=dtype, count=n)
            elif data == "binary_compressed":
                raise CaptureError(
                    f"{name}: binary_compressed PCD is not supported; convert it first, "
                    f"e.g. `pcl_convert_pcd_ascii_binary {name} out.pcd 1`"
                )
            else:
                raise CaptureError(f"{name}: DATA must be ascii, binary or binary_compressed, got {data!r}")
    except OSError as e:
        raise CaptureError(f"{name}: cannot read ({e.strerror or e})") from None
    points = np.stack([np.asarray(table[axis], np.float64).reshape(n) for axis in "xyz"], axis=1)
    return points, _colours(table, header["FIELDS"], n)


def _read_header(f, name: str) -> tuple[dict[str, list[str]], str]:
    """The header's fields (key -> values) up to DATA, and the DATA mode, lower-cased."""
    header: dict[str, list[str]] = {}
    for _ in range(_MAX_HEADER_LINES):
        line = f.readline()
        if not line:
            break
        text = line.decode("ascii", errors="replace").strip()
        if not text or text.startswith("#"):
            continue
        key, *values = text.split()
        if key == "DATA":
            return header, values[0].lower() if values else ""
        header[key.upper()] = values
    raise CaptureError(f"{name}: not a PCD file (no DATA line in its header)")


def _point_count(header: dict[str, list[str]], name: str) -> int:
    try:
        if "POINTS" in header:
            return int(header["POINTS"][0])
        return int(header["WIDTH"][0]) * int(header["HEIGHT"][0])
    except (KeyError, IndexError, ValueError):
        raise CaptureError(f"{name}: header needs POINTS (or WIDTH and HEIGHT) as integers") from None


def _layout(header: dict[str, list[str]], name: str) -> tuple[np.dtype, list[tuple[str, int]]]:
    """The binary record dtype, and (field name, column) of each field's first value in ASCII."""
    fields = header.get("FIELDS")
    if not fields:
        raise CaptureError(f"{name}: header has no FIELDS")
    sizes, types = header.get("SIZE", []), header.get("TYPE", [])
    counts = header.get("COUNT", ["1"] * len(fields))
    if not (len(sizes) == len(types) == len(counts) == len(fields)):
        raise CaptureError(f"{name}: FIELDS, SIZE, TYPE and COUNT must list as many entries as there are fields")
    for axis in "xyz":
        if axis not in fields:
            raise CaptureError(f"{name}: has no {axis!r} field (FIELDS {' '.join(fields)})")
    spec, columns, column = [], [], 0
    for i, (field, size, kind, count) in enumerate(zip(fields, sizes, types, counts)):
        if kind.upper() not in _TYPES or size not in ("1", "2", "4", "8") or not count.isdigit() or int(count) < 1:
            raise CaptureError(f"{name}: field {field!r} has an unsupported SIZE/TYPE/COUNT ({size} {kind} {count})")
        label = field if field != "_" else f"_pad{i}"  # PCL names every padding field "_"
        c = int(count)
        spec.append(
            (label, f"<{_TYPES[kind.upper()]}{size}", (c,)) if c > 1 else (label, f"<{_TYPES[kind.upper()]}{size}")
        )
        columns.append((label, column))
        column += c
        if field in ("x", "y", "z", "rgb", "rgba") and c != 1:
            raise CaptureError(f"{name}: field {field!r} must have COUNT 1")
    try:
        return np.dtype(spec), columns
    except (TypeError, ValueError) as e:
        raise CaptureError(f"{name}: fields cannot be laid out ({e})") from None


def _read_ascii(text: bytes, n: int, columns: list[tuple[str, int]], name: str) -> dict[str, np.ndarray]:
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # "input contained no data": reported below
            rows = np.loadtxt(text.decode("ascii").splitlines(), dtype=np.float64, ndmin=2, max_rows=n + 1)
    except (ValueError, UnicodeDecodeError) as e:
        raise CaptureError(f"{name}: malformed ASCII data ({e})") from None
    if rows.shape[0] != n:
        raise CaptureError(f"{name}: header says {n} points but the data has {rows.shape[0]} rows")
    width = columns[-1][1] + 1
    if rows.shape[1] < width:
        raise CaptureError(f"{name}: data rows have {rows.shape[1]} values; the fields need at least {width}")
    return {label: rows[:, col] for label, col in columns}


def _colours(table: np.ndarray | dict[str, np.ndarray], fields: list[str], n: int) -> np.ndarray | None:
    """PCL packs colour as 0x00RRGGBB (``rgb``, often typed float) or 0xAARRGGBB (``rgba``)."""
    label = "rgb" if "rgb" in fields else "rgba" if "rgba" in fields else None
    if label is None:
        return None
    values = np.asarray(table[label]).reshape(n)
    if isinstance(table, dict):  # ASCII: modern PCL writes the packed integer, older PCL the float's value
        integral = np.isfinite(values) & (values == np.round(values)) & (values >= 0) & (values < 2**32)
        packed = np.where(integral, values, 0).astype(np.uint32)
        as_float = np.asarray(values, np.float32).view(np.uint32)
        packed = np.where(integral, packed, as_float)
    else:
        packed = values.view(np.uint32) if values.dtype.itemsize == 4 else values.astype(np.uint32)
    return np.stack([(packed >> 16) & 0xFF, (packed >> 8) & 0xFF, packed & 0xFF], axis=1).astype(np.uint8)
