"""Bounded readers: what zip entries, .npy headers, image headers and JSON declare is checked first."""

import io
import json
import zipfile
import zlib

import cv2
import numpy as np
import pytest

from pipeline.errors import CaptureError
from pipeline.unpack import (
    MAX_JSON_INT_DIGITS,
    NpzArchive,
    UnpackBudget,
    image_size,
    index_zip,
    parse_json,
    read_member,
)
from tests.pipeline.bombs import (
    Member,
    crc32_zeros,
    npy_header,
    npz_bomb,
    png_bomb,
    stored,
    zeros_member,
    zip_archive,
)

GIB = 1024**3


def _zip(*members: Member) -> zipfile.ZipFile:
    return zipfile.ZipFile(io.BytesIO(zip_archive(members)))


def _index(zf: zipfile.ZipFile, **kw) -> dict[str, zipfile.ZipInfo]:
    return index_zip(zf, "upload", **{"max_bytes": 2 * GIB, "max_ratio": 100, "exempt_bytes": 32 << 20, **kw})


def test_the_bombs_are_honest():
    """The test bombs inflate to exactly what they declare, with a valid CRC: a reader that trusts them pays."""
    for n in (0, 1, 255, (3 << 20) + 7):
        assert crc32_zeros(n, 12345) == zlib.crc32(bytes(n), 12345)
    zf = _zip(zeros_member("z.bin", (2 << 20) + 3, b"head"), stored("a.txt", b"hi"))
    assert zf.testzip() is None and zf.read("z.bin") == b"head" + bytes((2 << 20) + 3)
    with np.load(io.BytesIO(npz_bomb("points", (1000, 3)))) as z:
        assert z["points"].shape == (1000, 3) and not z["points"].any()
    image = cv2.imdecode(np.frombuffer(png_bomb(300, 200), np.uint8), cv2.IMREAD_COLOR)
    assert image.shape == (200, 300, 3) and not image.any()


def test_a_bomb_member_is_refused_from_its_entry():
    zf = _zip(stored("manifest.json", b"{}"), zeros_member("pointcloud.npz", 1_500_000_000))
    with pytest.raises(CaptureError, match=r"'pointcloud.npz' inflates \d+ bytes to 1500000000 .* decompression bomb"):
        _index(zf)
    with pytest.raises(CaptureError, match="declares 1500000000 bytes; the limit is 1000000000"):
        _index(zf, max_bytes=1_000_000_000, max_ratio=None)
    small = _zip(zeros_member("flat.bin", 1 << 20))
    assert list(_index(small)) == ["flat.bin"], "a small member may compress a thousand times"


def test_the_total_declared_is_bounded():
    zf = _zip(*(zeros_member(f"m{i}.bin", 1 << 20) for i in range(5)))
    with pytest.raises(CaptureError, match="unpacks to 5242880 bytes; the limit is 4194304"):
        _index(zf, max_bytes=4 << 20)


@pytest.mark.parametrize("second", ["manifest.json", "./manifest.json", ".//manifest.json"])
def test_a_name_twice_is_refused(second):
    """Two manifests: which one a reader takes is up to the reader, so neither is taken."""
    zf = _zip(stored("manifest.json", b'{"a": 1}'), stored(second, b'{"a": 2}'))
    with pytest.raises(CaptureError, match="'manifest.json' appears twice"):
        _index(zf)


def test_normalised_names_index_the_entries():
    zf = _zip(stored("./views//000.png", b"x"), stored("views/", b""))
    assert sorted(_index(zf)) == ["views/", "views/000.png"]


def test_encrypted_and_unknown_compression_are_refused():
    data = b"secret"
    with pytest.raises(CaptureError, match="'a.bin' is encrypted"):
        _index(_zip(Member("a.bin", data, len(data), zlib.crc32(data), flags=0x1)))
    with pytest.raises(CaptureError, match="'a.bin' uses compression method 99; use deflate"):
        _index(_zip(Member("a.bin", data, len(data), zlib.crc32(data), method=99)))


def test_a_member_that_lies_about_its_size_is_cut_off_there():
    """An entry declaring 1000 bytes over a stream of 256 MiB: 1000 bytes are inflated, then the CRC fails."""
    zf = _zip(zeros_member("liar.bin", 256 << 20, declared=1000))
    (info,) = _index(zf).values()
    budget = UnpackBudget(2 * GIB, 100, 32 << 20)
    with pytest.raises(CaptureError, match="liar.bin: unreadable"):
        read_member(zf, info, budget, "liar.bin")
    assert budget.unpacked == 1000, "charged what the entry declares"


def test_the_budget_refuses_before_charging():
    budget = UnpackBudget(max_bytes=100 << 20, max_ratio=10, exempt_bytes=1 << 20)
    budget.charge("a", 1 << 20)  # under the exempt amount: any ratio
    with pytest.raises(
        CaptureError, match=r"b: the capture would inflate to \d+ bytes from 0 stored .*decompression bomb"
    ):
        budget.charge("b", 1)
    budget.charge("c", 1 << 20, 1 << 20)
    with pytest.raises(
        CaptureError, match="d: declares 104857600 bytes, which takes the capture past its limit of 104857600"
    ):
        budget.charge("d", 100 << 20, 100 << 20)
    assert (budget.unpacked, budget.stored) == (2 << 20, 1 << 20), "a refused charge is not counted"


def test_stored_bytes_are_credited_once_per_archive():
    """Zip entries sharing one compressed stream (an overlapping-entry bomb) earn no extra credit."""
    budget = UnpackBudget(max_bytes=GIB, max_ratio=10, exempt_bytes=0, archive_bytes=1000)
    budget.charge("first", 9000, 1000)
    with pytest.raises(CaptureError, match="decompression bomb"):
        budget.charge("second", 9000, 1000)


def test_npz_headers_are_read_without_the_data():
    archive = NpzArchive(npz_bomb("points", (268_435_456, 3)), "pointcloud.npz")
    (header,) = archive.headers.values()
    assert (header.key, header.shape, header.dtype, header.rows) == (
        "points",
        (268_435_456, 3),
        np.float32,
        268_435_456,
    )
    assert header.nbytes == 3 * GIB


@pytest.mark.parametrize(
    "descr, message",
    [
        ("|O", "dtype object is not accepted"),
        ("<M8[s]", r"dtype datetime64\[s\] is not accepted"),
        ([("x", "<f4")], r"dtype \[\('x', '<f4'\)\] is not accepted"),
    ],
)
def test_npz_dtypes_other_than_numbers_and_strings_are_refused(descr, message):
    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(header, {"descr": descr, "fortran_order": False, "shape": (2,)})
    with pytest.raises(CaptureError, match=message):
        NpzArchive(zip_archive([stored("a.npy", header.getvalue())]), "x.npz")


def test_npz_format_version_3_is_refused():
    header = bytearray(npy_header((2,)))
    header[6:8] = b"\x03\x00"
    with pytest.raises(CaptureError, match=r"'a': .npy format version 3.0 is not supported"):
        NpzArchive(zip_archive([stored("a.npy", bytes(header))]), "x.npz")


def test_a_truncated_npz_array_is_a_capture_error():
    archive = NpzArchive(zip_archive([stored("a.npy", npy_header((1000,)) + bytes(10))]), "x.npz")
    with pytest.raises(CaptureError, match=r"x.npz: not a readable .npz file \('a'"):
        archive.load("a")


def test_image_size_reads_the_header_only():
    assert image_size(png_bomb(20000, 20000), "v.png") == (20000, 20000)
    ok, jpeg = cv2.imencode(".jpg", np.zeros((30, 50, 3), np.uint8))
    assert ok and image_size(jpeg.tobytes(), "v.jpg") == (50, 30)
    ok, bmp = cv2.imencode(".bmp", np.zeros((30, 50, 3), np.uint8))
    with pytest.raises(CaptureError, match=r"v.bmp: not a readable image \(a PNG or JPEG file\)"):
        image_size(bmp.tobytes(), "v.bmp")
    with pytest.raises(CaptureError, match="v.png: not a readable image"):
        image_size(b"\x89PNG\r\n\x1a\n" + b"\0" * 10, "v.png")


@pytest.mark.parametrize(
    "text, message",
    [
        ("[" * 100_000 + "]" * 100_000, r"nested too deeply \(at most 32 levels\)"),
        ('{"a": ' * 40 + "1" + "}" * 40, r"nested too deeply \(at most 32 levels\)"),
        ('{"width": ' + "9" * 5000 + "}", "an integer of 5000 digits; at most 64 are accepted"),
        ('{"t": -' + "9" * 65 + "}", "an integer of 65 digits"),
        ("{broken", "not valid JSON"),
    ],
)
def test_json_beyond_its_bounds_is_a_capture_error(text, message):
    with pytest.raises(CaptureError, match=message):
        parse_json(text.encode(), "manifest.json", max_depth=32)


def test_json_within_its_bounds_parses():
    doc = {"a": [[1, 2], [3, 4]], "t": -(10 ** (MAX_JSON_INT_DIGITS - 1)), "x": 1.5}
    assert parse_json(json.dumps(doc).encode(), "m", max_depth=3) == doc
    with pytest.raises(CaptureError, match="not valid JSON"):
        parse_json(b'{"a": "\xff\xfe"}', "m", max_depth=3)
