"""Honest decompression bombs, built in milliseconds: zips, npz files and PNGs of zeros.

A bomb of gigabytes of zeros is a few megabytes of deflate data, but compressing the
zeros (or even computing their CRC) would take seconds. So the deflate stream is one
compressed megabyte of zeros repeated (each copy ends on a full flush, so it refers to
nothing before it), and the CRC-32 of n zeros is computed in O(log n): the CRC
register's update for one zero byte is a linear map over GF(2), raised to the n-th
power by squaring. Inflated, every bomb yields exactly the bytes it declares, with a
correct CRC (``test_the_bombs_are_honest``), so a reader that trusts it pays in full.
"""

from __future__ import annotations

import io
import struct
import time
import tracemalloc
import zipfile
import zlib
from collections.abc import Callable, Iterable
from dataclasses import dataclass

import numpy as np

from pipeline.errors import CaptureError

_MASK = 0xFFFFFFFF
_MIB = 1 << 20


def _zero_byte_column(bit: int) -> int:
    # zlib.crc32(data, value) runs the register ~value over data and returns ~register.
    return ~zlib.crc32(b"\0", ~(1 << bit) & _MASK) & _MASK


_ZERO_BYTE = [_zero_byte_column(i) for i in range(32)]


def _apply(matrix: list[int], vector: int) -> int:
    out, i = 0, 0
    while vector:
        if vector & 1:
            out ^= matrix[i]
        vector >>= 1
        i += 1
    return out


def crc32_zeros(n: int, crc: int = 0) -> int:
    """``zlib.crc32(bytes(n), crc)`` without touching n bytes."""
    register, power = ~crc & _MASK, list(_ZERO_BYTE)
    while n:
        if n & 1:
            register = _apply(power, register)
        power = [_apply(power, column) for column in power]
        n >>= 1
    return ~register & _MASK


def _flushed(data: bytes) -> bytes:
    c = zlib.compressobj(9, zlib.DEFLATED, -15)
    return c.compress(data) + c.flush(zlib.Z_FULL_FLUSH)


_MIB_OF_ZEROS = _flushed(bytes(_MIB))
_FINAL_EMPTY_BLOCK = b"\x03\x00"


def deflate_zeros(n: int, prefix: bytes = b"") -> bytes:
    """A raw deflate stream of ``prefix`` followed by ``n`` zero bytes."""
    return _flushed(prefix) + _MIB_OF_ZEROS * (n // _MIB) + _flushed(bytes(n % _MIB)) + _FINAL_EMPTY_BLOCK


@dataclass(frozen=True)
class Member:
    """One zip entry: ``payload`` as stored, declaring ``size`` bytes with CRC ``crc`` once inflated."""

    name: str
    payload: bytes
    size: int
    crc: int
    method: int = 0  # 0 stored, 8 deflated
    flags: int = 0


def stored(name: str, data: bytes) -> Member:
    return Member(name, data, len(data), zlib.crc32(data))


def zeros_member(name: str, n: int, prefix: bytes = b"", *, declared: int | None = None) -> Member:
    """A deflated member of ``prefix`` and ``n`` zeros; ``declared`` makes its entry lie about the size."""
    size = len(prefix) + n
    return Member(
        name, deflate_zeros(n, prefix), size if declared is None else declared, crc32_zeros(n, zlib.crc32(prefix)), 8
    )


def zip_archive(members: Iterable[Member]) -> bytes:
    """A zip of ``members`` exactly as given: duplicates, flags and sizes are not second-guessed."""
    out, central, count = bytearray(), bytearray(), 0
    for m in members:
        name, offset = m.name.encode(), len(out)
        fields = (m.flags, m.method, 0, 0x21, m.crc, len(m.payload), m.size, len(name))
        out += struct.pack("<4sHHHHHLLLHH", b"PK\x03\x04", 20, *fields, 0) + name + m.payload
        central += struct.pack("<4sHHHHHHLLLHHHHHLL", b"PK\x01\x02", 20, 20, *fields, 0, 0, 0, 0, 0, offset) + name
        count += 1
    count = min(count, 0xFFFF)  # readers go by the directory's size; 0xFFFF says "see zip64", which is absent
    return bytes(
        out + central + struct.pack("<4sHHHHLLH", b"PK\x05\x06", 0, 0, count, count, len(central), len(out), 0)
    )


def many_entries(n: int, base: bytes) -> bytes:
    """The zip ``base`` with ``n`` more directory entries, all one empty file ``gt/empty`` (built in a blink)."""
    with zipfile.ZipFile(io.BytesIO(base)) as zf:
        members = [stored(i.filename, zf.read(i)) for i in zf.infolist()]
    archive = zip_archive([*members, stored("gt/empty", b"")])
    cd_size, cd_offset = struct.unpack_from("<LL", archive, len(archive) - 10)
    last_entry = archive[cd_offset + cd_size - (46 + len(b"gt/empty")) : cd_offset + cd_size]
    directory = archive[cd_offset : cd_offset + cd_size] + last_entry * n
    count = min(len(members) + 1 + n, 0xFFFF)
    end = struct.pack("<4sHHHHLLH", b"PK\x05\x06", 0, 0, count, count, len(directory), cd_offset, 0)
    return archive[:cd_offset] + directory + end


def npy_header(shape: tuple[int, ...], dtype: str = "<f4") -> bytes:
    """A .npy header (format 1.0) declaring ``shape`` and ``dtype``, written by numpy."""
    f = io.BytesIO()
    np.lib.format.write_array_header_1_0(f, {"descr": dtype, "fortran_order": False, "shape": shape})
    return f.getvalue()


def npz_bomb(key: str, shape: tuple[int, ...], dtype: str = "<f4") -> bytes:
    """An .npz whose array ``key`` is all zeros of ``shape``: megabytes declaring gigabytes."""
    n = int(np.prod(shape)) * np.dtype(dtype).itemsize
    return zip_archive([zeros_member(f"{key}.npy", n, npy_header(shape, dtype))])


def _png_chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def png_bomb(width: int, height: int) -> bytes:
    """A black 8-bit RGB PNG of ``width`` x ``height``; every filtered scanline is zeros."""
    n = height * (1 + 3 * width)
    adler32 = ((n % 65521) << 16) | 1  # of n zeros: a stays 1, b grows by 1 per byte
    idat = b"\x78\xda" + deflate_zeros(n) + struct.pack(">I", adler32)
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", ihdr) + _png_chunk(b"IDAT", idat) + _png_chunk(b"IEND", b"")


@dataclass(frozen=True)
class Refusal:
    """How a loader refused a bomb: its message, how long it took, the peak memory it traced."""

    message: str
    seconds: float
    peak_bytes: int


def refusal(load: Callable[[], object]) -> Refusal:
    """Run ``load``, which must raise CaptureError, measuring its time and traced peak memory.

    tracemalloc sees every Python and numpy allocation (an inflated zip member, a
    loaded array, a decoded image handed to numpy), which is where a bomb's cost goes.
    """
    tracemalloc.start()
    start = time.perf_counter()
    try:
        load()
    except CaptureError as e:
        message = str(e)
    else:
        raise AssertionError("the bomb was accepted")
    finally:
        seconds = time.perf_counter() - start
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
    return Refusal(message, seconds, peak)
