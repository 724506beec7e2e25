"""Bounded reading of untrusted packed data: zip members, .npy arrays, image headers, JSON.

A capture comes from outside (a headset, an upload) and every part of it is packed: a
zip of deflated members, npz files (zips of .npy arrays), PNG or JPEG images. A few
megabytes can declare gigabytes (a decompression bomb). So every reader here first
looks at what the data *declares* (a zip member's size, an array's shape and dtype, an
image's width and height), charges an :class:`UnpackBudget` with it, and inflates only
once the budget has accepted it: a bomb is refused before it costs time or memory.

The budget refuses two things: a total over its limit, and, once past a small exempt
amount, a capture that inflates far more than real data does (real images and point
clouds compress a few times, zeros a thousand times). Every refusal is a
:class:`~pipeline.errors.CaptureError` that names the item and the limit.
"""

from __future__ import annotations

import io
import json
import lzma
import math
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import IO, Any

import numpy as np
from PIL import JpegImagePlugin, PngImagePlugin

from pipeline.errors import CaptureError

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
JPEG_SIGNATURE = b"\xff\xd8\xff"
#: Longest integer literal accepted in JSON: 20 digits hold any int64 (a nanosecond
#: timestamp); Python's own limit (4300 digits) raises a bare ValueError, and
#: a float conversion of a 400-digit integer overflows.
MAX_JSON_INT_DIGITS = 64
#: Compression methods Python's zipfile inflates; anything else is refused up front.
_ZIP_METHODS = {zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED, zipfile.ZIP_BZIP2, zipfile.ZIP_LZMA}
#: What a corrupt member raises while it is inflated (bz2 raises OSError).
_INFLATE_ERRORS = (zipfile.BadZipFile, zlib.error, lzma.LZMAError, EOFError, OSError)


class UnpackBudget:
    """The running account of what a capture unpacks to, charged *before* each inflation.

    Args:
        max_bytes: Most bytes the capture may unpack to in all (member bytes, arrays,
            decoded pixels).
        max_ratio: Most unpacked bytes per stored byte, checked once the total is over
            ``exempt_bytes``.
        exempt_bytes: Below this total any ratio is accepted: a small manifest or a flat
            test image legitimately compresses a thousand times and costs nothing.
        archive_bytes: Size of the archive holding the capture; the stored bytes credited
            never exceed it, so zip entries sharing the same compressed data (an
            overlapping-entry bomb) are not credited twice.
    """

    def __init__(self, max_bytes: int, max_ratio: float, exempt_bytes: int, archive_bytes: int | None = None):
        self.max_bytes = max_bytes
        self.max_ratio = max_ratio
        self.exempt_bytes = exempt_bytes
        self.archive_bytes = archive_bytes
        self.unpacked = 0
        self.stored = 0

    def charge(self, what: str, unpacked: int, stored: int = 0) -> None:
        """Account for ``unpacked`` bytes about to be materialised from ``stored`` bytes.

        Raises:
            CaptureError: the total would pass ``max_bytes``, or the capture would inflate
                more than ``max_ratio`` times; nothing is charged then.
        """
        unpacked_total = self.unpacked + unpacked
        stored_total = self.stored + stored
        if self.archive_bytes is not None:
            stored_total = min(stored_total, self.archive_bytes)
        if unpacked_total > self.max_bytes:
            raise CaptureError(
                f"{what}: declares {unpacked} bytes, which takes the capture past its limit of "
                f"{self.max_bytes} unpacked bytes"
            )
        if unpacked_total > self.exempt_bytes and unpacked_total > self.max_ratio * max(stored_total, 1):
            raise CaptureError(
                f"{what}: the capture would inflate to {unpacked_total} bytes from {stored_total} stored "
                f"({unpacked_total / max(stored_total, 1):.0f} times; real captures stay under "
                f"{self.max_ratio:g} times): refused as a decompression bomb"
            )
        self.unpacked, self.stored = unpacked_total, stored_total


# --------------------------------------------------------------------------- zip


class DirectoryReadLimit(io.RawIOBase):
    """A seekable binary file whose single reads are refused past ``limit`` bytes while it is set.

    Opening a zip, :class:`zipfile.ZipFile` reads its whole central directory in one read
    (the end-of-directory search reads 64 kB at most) and builds an entry object per
    entry, about 23 µs and 0.5 kB each: a 17 MB upload of 200 000 empty entries costs
    4.6 s and 100 MB before anything can be checked. Bounding that one read bounds the
    cost. Clear ``limit`` once the archive is open: members are read in larger reads.

    Args:
        raw: The open file.
        limit: Most bytes one read may ask for, at least 64 kB + 22 (the search).
        where: How to name the archive in messages.
    """

    def __init__(self, raw: IO[bytes], limit: int | None, where: str):
        super().__init__()
        self.raw, self.limit, self.where = raw, limit, where

    def readable(self) -> bool:
        return True

    def seekable(self) -> bool:
        return True

    def seek(self, offset: int, whence: int = io.SEEK_SET) -> int:
        return self.raw.seek(offset, whence)

    def tell(self) -> int:
        return self.raw.tell()

    def read(self, size: int | None = -1) -> bytes:
        if self.limit is not None:
            wanted = size if size is not None and size >= 0 else self._remaining()
            if wanted > self.limit:
                raise CaptureError(
                    f"{self.where}: its zip directory is {wanted} bytes; the limit is {self.limit} "
                    "(a capture lists a few hundred files at most)"
                )
        return self.raw.read(-1 if size is None else size)

    def _remaining(self) -> int:
        here = self.raw.tell()
        end = self.raw.seek(0, io.SEEK_END)
        self.raw.seek(here)
        return end - here

    def close(self) -> None:
        self.raw.close()
        super().close()


def index_zip(
    zf: zipfile.ZipFile,
    where: str,
    *,
    max_bytes: int | None,
    max_ratio: float | None = None,
    exempt_bytes: int = 0,
) -> dict[str, zipfile.ZipInfo]:
    """Each member's normalised name (``./a//b`` is ``a/b``) -> its entry, once every entry is checked.

    Only the central directory is read. A capture is never extracted, but its names are
    still checked as if it were, so that the same archive is safe for any tool.

    Args:
        zf: The open archive.
        where: How to name the archive in messages.
        max_bytes: Most bytes one member, and all of them together, may declare; None
            where what the members hold is bounded otherwise (an npz's array headers).
        max_ratio: Most unpacked bytes per compressed byte of one member over
            ``exempt_bytes``; None for no check.
        exempt_bytes: Members declaring no more than this are not ratio-checked.

    Raises:
        CaptureError: a name escaping the directory; a name twice (which copy would win
            is up to the reader, so a second ``manifest.json`` could hide behind the first);
            an encrypted member or an unsupported compression; a size or ratio over the limit.
    """
    entries: dict[str, zipfile.ZipInfo] = {}
    total = 0
    for info in zf.infolist():
        raw = info.filename
        name = PurePosixPath(raw)
        if name.is_absolute() or ".." in name.parts or "\\" in raw or ":" in raw:
            raise CaptureError(f"{where}: zip entry {raw!r} escapes the capture directory")
        key = str(name) + ("/" if raw.endswith("/") else "")
        if key in entries:
            raise CaptureError(f"{where}: zip entry {str(name)!r} appears twice; an archive must hold each file once")
        if info.flag_bits & 0x1:
            raise CaptureError(f"{where}: zip entry {raw!r} is encrypted; send the capture unencrypted")
        if info.compress_type not in _ZIP_METHODS:
            raise CaptureError(
                f"{where}: zip entry {raw!r} uses compression method {info.compress_type}; "
                "use deflate (or store the files uncompressed)"
            )
        if max_bytes is not None and info.file_size > max_bytes:
            raise CaptureError(f"{where}: zip entry {raw!r} declares {info.file_size} bytes; the limit is {max_bytes}")
        if (
            max_ratio is not None
            and info.file_size > exempt_bytes
            and info.file_size > max_ratio * max(info.compress_size, 1)
        ):
            raise CaptureError(
                f"{where}: zip entry {raw!r} inflates {info.compress_size} bytes to {info.file_size} "
                f"({info.file_size / max(info.compress_size, 1):.0f} times; the limit is {max_ratio:g}): "
                "refused as a decompression bomb"
            )
        total += info.file_size
        entries[key] = info
    if max_bytes is not None and total > max_bytes:
        raise CaptureError(f"{where}: unpacks to {total} bytes; the limit is {max_bytes}")
    return entries


def read_member(
    zf: zipfile.ZipFile, info: zipfile.ZipInfo, budget: UnpackBudget, what: str, max_bytes: int | None = None
) -> bytes:
    """The bytes of ``info``, charged to ``budget`` at its declared size before inflating.

    At most the declared size is ever read, so a member that inflates to more than its
    entry says is cut off there (and then fails its CRC check).

    Raises:
        CaptureError: over ``max_bytes`` or the budget, corrupt, or longer than declared.
    """
    _check_size(what, info.file_size, max_bytes)
    budget.charge(what, info.file_size, info.compress_size)
    try:
        with zf.open(info) as f:
            data = f.read(info.file_size + 1)
    except _INFLATE_ERRORS as e:
        raise CaptureError(f"{what}: unreadable ({e})") from None
    if len(data) > info.file_size:
        raise CaptureError(f"{what}: holds more than the {info.file_size} bytes its zip entry declares")
    return data


def read_file(path: Path, budget: UnpackBudget, what: str, max_bytes: int | None = None) -> bytes:
    """The bytes of a plain file, charged to ``budget`` at its size before reading.

    Raises:
        CaptureError: over ``max_bytes`` or the budget, or it grew while being read.
        OSError: it cannot be read (FileNotFoundError when missing).
    """
    size = path.stat().st_size
    _check_size(what, size, max_bytes)
    budget.charge(what, size, size)
    with open(path, "rb") as f:
        data = f.read(size + 1)
    if len(data) > size:
        raise CaptureError(f"{what}: grew while it was being read")
    return data


def _check_size(what: str, size: int, max_bytes: int | None) -> None:
    if max_bytes is not None and size > max_bytes:
        raise CaptureError(f"{what}: {size} bytes; the limit is {max_bytes}")


# --------------------------------------------------------------------------- npz


@dataclass(frozen=True)
class ArrayHeader:
    """What a .npy member declares about its array, read from its header alone."""

    key: str
    shape: tuple[int, ...]
    dtype: np.dtype

    @property
    def nbytes(self) -> int:
        return math.prod(self.shape) * self.dtype.itemsize

    @property
    def rows(self) -> int:
        return self.shape[0] if self.shape else 1


def read_array_header(f: IO[bytes], what: str) -> tuple[tuple[int, ...], np.dtype]:
    """Shape and dtype of the .npy array starting at ``f``, without reading its data.

    Raises:
        CaptureError: not a .npy header, a format version other than 1.0 or 2.0 (3.0 only
            adds non-Latin-1 field names, i.e. structured dtypes, which are refused anyway),
            or a dtype that is neither numbers nor strings.
    """
    try:
        version = np.lib.format.read_magic(f)
        if version == (1, 0):
            shape, _, dtype = np.lib.format.read_array_header_1_0(f)
        elif version == (2, 0):
            shape, _, dtype = np.lib.format.read_array_header_2_0(f)
        else:
            raise CaptureError(f"{what}: .npy format version {version[0]}.{version[1]} is not supported (1.0 or 2.0)")
    except CaptureError:
        raise
    except (ValueError, EOFError, *_INFLATE_ERRORS) as e:
        raise CaptureError(f"{what}: not a readable .npy array ({e})") from None
    if any(d < 0 for d in shape):
        raise CaptureError(f"{what}: invalid shape {shape}")
    if dtype.kind not in "biufcUS":
        raise CaptureError(f"{what}: dtype {dtype} is not accepted; arrays hold numbers or strings")
    return tuple(shape), dtype


class NpzArchive:
    """An .npz's arrays by name, their shapes and dtypes known before any array is read.

    Its members' zip entries are not size-checked: an array's size is what its header
    declares, and only that many bytes are ever inflated (by :meth:`load`, once charged).

    Args:
        data: The .npz file's bytes (already charged to the budget as stored bytes).
        where: How to name the file in messages.
    """

    def __init__(self, data: bytes, where: str):
        self.where = where
        try:
            self._zip = zipfile.ZipFile(io.BytesIO(data))
        except (zipfile.BadZipFile, OSError) as e:
            raise CaptureError(f"{where}: not a readable .npz file ({e})") from None
        self._entries: dict[str, zipfile.ZipInfo] = {}
        self.headers: dict[str, ArrayHeader] = {}
        for name, info in index_zip(self._zip, where, max_bytes=None).items():
            if not name.endswith(".npy"):
                continue
            key = name[: -len(".npy")]
            try:
                with self._zip.open(info) as f:
                    shape, dtype = read_array_header(f, f"{where}: {key!r}")
            except _INFLATE_ERRORS as e:
                raise CaptureError(f"{where}: not a readable .npz file ({e})") from None
            self._entries[key] = info
            self.headers[key] = ArrayHeader(key, shape, dtype)

    def load(self, key: str) -> np.ndarray:
        """The array ``key``; its bytes must have been charged to the budget already."""
        try:
            with self._zip.open(self._entries[key]) as f:
                return np.lib.format.read_array(f, allow_pickle=False)
        except (ValueError, *_INFLATE_ERRORS) as e:
            raise CaptureError(f"{self.where}: not a readable .npz file ({key!r}: {e})") from None

    def close(self) -> None:
        self._zip.close()


# --------------------------------------------------------------------------- images


def image_size(data: bytes, what: str) -> tuple[int, int]:
    """``(width, height)`` of a PNG or JPEG from its header, without decoding any pixel.

    Pillow's format plugins parse the header when constructed and decode nothing until
    asked; ``PIL.Image.open`` is avoided because its own bomb check raises before the
    size can be reported.

    Raises:
        CaptureError: neither PNG nor JPEG, or a broken header.
    """
    if data.startswith(PNG_SIGNATURE):
        plugin: Any = PngImagePlugin.PngImageFile
    elif data.startswith(JPEG_SIGNATURE):
        plugin = JpegImagePlugin.JpegImageFile
    else:
        raise CaptureError(f"{what}: not a readable image (a PNG or JPEG file)")
    try:
        with plugin(io.BytesIO(data)) as im:
            width, height = im.size
    except (SyntaxError, OSError, ValueError) as e:
        raise CaptureError(f"{what}: not a readable image ({e})") from None
    return int(width), int(height)


# --------------------------------------------------------------------------- JSON


def parse_json(data: bytes, what: str, *, max_depth: int) -> Any:
    """``data`` parsed as JSON, nested at most ``max_depth`` deep, integers of at most
    :data:`MAX_JSON_INT_DIGITS` digits.

    Python's parser raises RecursionError past about 1000 levels and a bare ValueError
    for an integer over 4300 digits; both become a CaptureError here, as does a
    shallower document still deeper than ``max_depth`` (which would only fail later,
    wherever it is written out again).

    Raises:
        CaptureError: not valid UTF-8 JSON, too deep, or an integer too long.
    """

    def bounded_int(text: str) -> int:
        digits = len(text.lstrip("-"))
        if digits > MAX_JSON_INT_DIGITS:
            raise CaptureError(
                f"{what}: holds an integer of {digits} digits; at most {MAX_JSON_INT_DIGITS} are accepted"
            )
        return int(text)

    try:
        value = json.loads(data, parse_int=bounded_int)
    except CaptureError:
        raise
    except RecursionError:
        raise CaptureError(f"{what}: nested too deeply (at most {max_depth} levels)") from None
    except ValueError as e:  # JSONDecodeError, and UnicodeDecodeError for bytes that are not UTF-8
        raise CaptureError(f"{what}: not valid JSON ({e})") from None
    stack: list[tuple[Any, int]] = [(value, 1)]
    while stack:
        node, depth = stack.pop()
        children = node.values() if isinstance(node, dict) else node if isinstance(node, list) else ()
        for child in children:
            if isinstance(child, (dict, list)):
                if depth + 1 > max_depth:
                    raise CaptureError(f"{what}: nested too deeply (at most {max_depth} levels)")
                stack.append((child, depth + 1))
    return value
