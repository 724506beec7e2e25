"""The capture: what the headset records of a patient, and its on-disk format.

A capture is the input of a registration: about eight RGB views of the patient
(each with intrinsics ``K`` and pose ``T_world_camera``), one point cloud in
the world frame W accumulated from depth frames, optional per-view human mesh
recovery priors (meshes in each view's camera frame C) and an optional posture
hint. A capture imported from a depth sensor alone may have no views at all
(then no priors either); its point cloud can still say where the sensor stood
(``sensor_origins``), so that visibility can be reasoned about. The format (a
directory, or a .zip of it) is specified in docs/conventions.md; this module is
its only reader and writer.

Loading validates strictly, because a capture comes from outside (a headset, an
upload): every problem is reported as a :class:`~pipeline.errors.CaptureError`
whose message names the offending item and says what was expected.
Saving is atomic: the capture is written into a temporary sibling and renamed
into place, so a failure never leaves a half-written capture behind.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import zipfile
from collections.abc import Collection, Mapping
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import Any

import cv2
import numpy as np
from scipy.spatial import cKDTree

from pipeline.atomic import replace_atomically, staging_directory
from pipeline.errors import CaptureError
from pipeline.geometry import NotRigidError, check_rigid
from pipeline.postures import POSTURES
from pipeline.unpack import (
    DirectoryReadLimit,
    NpzArchive,
    UnpackBudget,
    image_size,
    index_zip,
    parse_json,
    read_file,
    read_member,
)

FORMAT_NAME = "pipg-capture"
FORMAT_VERSION = 1
MANIFEST = "manifest.json"
GROUND_TRUTH_DIR = "gt"

#: A point cloud whose robust extent (:func:`scene_extent`) exceeds this cannot be
#: a bedside scene in metres; it is almost surely in millimetres.
MAX_SCENE_EXTENT_M = 30.0


@dataclass(frozen=True)
class CaptureLimits:
    """Upper bounds a capture must respect; they protect the service from huge uploads.

    Loading checks each of them against what the files *declare* (zip entries, .npy
    headers, image headers) before inflating anything, so a decompression bomb is refused
    in milliseconds (pipeline.unpack).

    Attributes:
        max_image_pixels: Per view, read from the PNG/JPEG header before decoding.
        max_unpacked_bytes: Everything loading materialises: the members read, the
            arrays, the decoded pixels.
        max_compression_ratio: Unpacked bytes per stored byte, for a zip member and for
            the capture as a whole, once over ``ratio_exempt_bytes``. Real views and
            clouds compress 1.2 to 10 times; zeros, a thousand.
        ratio_exempt_bytes: Up to this many unpacked bytes any ratio is accepted.
        max_manifest_bytes: Size of ``manifest.json`` (a 64-view manifest is ~60 kB).
        max_manifest_depth: Nesting of ``manifest.json`` (the format itself needs 5 levels).
        max_zip_directory_bytes: Size of a zip's central directory, which is parsed whole
            on opening: ~4000 entries, where a capture has a few hundred at most.
    """

    max_views: int = 64
    max_points: int = 2_000_000
    max_prior_vertices: int = 500_000
    max_image_pixels: int = 4096 * 4096
    max_unpacked_bytes: int = 2 * 1024**3
    max_sensor_origins: int = 10_000
    max_compression_ratio: float = 100.0
    ratio_exempt_bytes: int = 32 * 1024**2
    max_manifest_bytes: int = 1024**2
    max_manifest_depth: int = 32
    max_zip_directory_bytes: int = 256 * 1024


@dataclass(frozen=True, eq=False)
class CameraView:
    """One RGB view of the headset camera.

    Attributes:
        id: View identifier, unique within the capture (e.g. ``"000"``).
        image: (H,W,3) uint8 RGB image exactly as captured.
        K: (3,3) pinhole intrinsics in pixels for ``image``.
        T_world_camera: (4,4) pose mapping camera-frame points (OpenCV: x right,
            y down, z forward) to the world frame W.
        timestamp: Capture time in seconds (any epoch, monotonic within a capture).
    """

    id: str
    image: np.ndarray
    K: np.ndarray
    T_world_camera: np.ndarray
    timestamp: float = 0.0

    @property
    def width(self) -> int:
        return int(self.image.shape[1])

    @property
    def height(self) -> int:
        return int(self.image.shape[0])

    @property
    def optical_axis(self) -> np.ndarray:
        """(3,) unit optical axis (camera +z) in W."""
        return self.T_world_camera[:3, 2].copy()


@dataclass(frozen=True, eq=False)
class PointCloud:
    """The accumulated depth point cloud in W.

    Attributes:
        points: (N,3) float32 positions in metres.
        normals: Optional (N,3) unit normals.
        colors: Optional (N,3) uint8 RGB.
        confidence: Optional (N,) per-point confidence in [0, 1].
        sensor_origins: Optional (S,3) positions in W (metres) the depth frames or
            views were taken from; a point and its origin span a free line of sight.
        sensor_index: Optional (N,) integer index into ``sensor_origins`` per point;
            only allowed with ``sensor_origins``.
    """

    points: np.ndarray
    normals: np.ndarray | None = None
    colors: np.ndarray | None = None
    confidence: np.ndarray | None = None
    sensor_origins: np.ndarray | None = None
    sensor_index: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.points.shape[0])


@dataclass(frozen=True, eq=False)
class PriorMesh:
    """A human mesh recovery prediction for one view, in that view's camera frame C.

    Attributes:
        view: Id of the view it was predicted from.
        vertices: (V,3) float32 mesh vertices in C, metres.
        faces: (F,3) int32 triangle indices into ``vertices``.
        part_labels: (V,) int body-part index per vertex into ``part_names``.
        part_names: Names of the body parts.
        joints: (J,3) float32 joint estimates in C.
        joint_names: Names of the joints.
        source: Who predicted it (``"sam3d_body"``, ``"simulated-hmr (simulation)"``...).
        params: Optional model parameters as named arrays.
    """

    view: str
    vertices: np.ndarray
    faces: np.ndarray
    part_labels: np.ndarray
    part_names: tuple[str, ...]
    joints: np.ndarray
    joint_names: tuple[str, ...]
    source: str = "unknown"
    params: Mapping[str, np.ndarray] = field(default_factory=dict)


@dataclass(frozen=True, eq=False)
class Capture:
    """Everything the headset sends for one registration.

    Attributes:
        views: The RGB views, in capture order (may be empty: a depth-only capture).
        pointcloud: The accumulated point cloud in W.
        priors: Per-view human mesh recovery priors (may be empty).
        posture_hint: ``"supine"``, ``"left_lateral"``, ``"right_lateral"`` or None.
        metadata: Free-form producer information; a simulated capture says so here
            (``{"simulation": {...}}``).
    """

    views: tuple[CameraView, ...]
    pointcloud: PointCloud
    priors: tuple[PriorMesh, ...] = ()
    posture_hint: str | None = None
    metadata: Mapping[str, Any] = field(default_factory=dict)

    @property
    def is_simulation(self) -> bool:
        return "simulation" in self.metadata

    def view(self, view_id: str) -> CameraView:
        for v in self.views:
            if v.id == view_id:
                return v
        raise KeyError(view_id)

    def ray_origins(self) -> np.ndarray | None:
        """(N,3) float64 position in W each point was seen from, or None when nothing says.

        The best evidence wins: an explicit per-point ``sensor_index``; else the single
        sensor origin; else, with several origins, the nearest one (a depth sensor sees
        mostly what is close to it); else the nearest view's camera centre; else None.
        """
        pc = self.pointcloud
        if pc.sensor_origins is not None:
            origins = np.asarray(pc.sensor_origins, np.float64)
            if pc.sensor_index is not None:
                return origins[np.asarray(pc.sensor_index, np.intp)]
            if len(origins) == 1:
                return np.repeat(origins, len(pc), axis=0)
            return origins[_nearest(pc.points, origins)]
        if self.views:
            centres = np.array([np.asarray(v.T_world_camera, np.float64)[:3, 3] for v in self.views])
            return centres[_nearest(pc.points, centres)]
        return None


def _nearest(points: np.ndarray, sites: np.ndarray) -> np.ndarray:
    """Index of the nearest of ``sites`` for every point (a k-d tree: N may be millions)."""
    _, idx = cKDTree(sites).query(np.asarray(points, np.float64))
    return np.asarray(idx, np.intp)


# --------------------------------------------------------------------------- validation


def _check_array(name: str, a: Any, shape: tuple[int | None, ...], kind: str = "f") -> np.ndarray:
    """Shape/dtype/finiteness check; ``None`` in ``shape`` matches any size."""
    if not isinstance(a, np.ndarray):
        raise CaptureError(f"{name}: expected an array, got {type(a).__name__}")
    if a.ndim != len(shape) or any(s is not None and s != d for s, d in zip(shape, a.shape)):
        want = "(" + ",".join("N" if s is None else str(s) for s in shape) + ")"
        raise CaptureError(f"{name}: expected shape {want}, got {tuple(a.shape)}")
    if kind == "f":
        if not _is_real(a):
            raise CaptureError(f"{name}: expected real numbers, got dtype {a.dtype}")
        if not np.all(np.isfinite(a)):
            bad = int(np.size(a) - np.count_nonzero(np.isfinite(a)))
            raise CaptureError(f"{name}: {bad} non-finite value(s) (NaN or inf)")
    elif kind == "i" and not np.issubdtype(a.dtype, np.integer):
        raise CaptureError(f"{name}: expected integers, got dtype {a.dtype}")
    return a


def _check_rigid(name: str, T: np.ndarray) -> None:
    _check_array(name, T, (4, 4))
    try:
        check_rigid(T, name)
    except NotRigidError as e:
        raise CaptureError(str(e)) from None


def scene_extent(points: np.ndarray) -> float:
    """Largest side of the box holding the central 98% of ``points`` per axis (outliers aside)."""
    lo, hi = np.percentile(points, [1, 99], axis=0)
    return float(np.max(hi - lo))


def validate_capture(capture: Capture, limits: CaptureLimits = CaptureLimits()) -> None:
    """Raise :class:`CaptureError` unless ``capture`` satisfies the format and ``limits``.

    A capture without views is valid (a depth-only import); its priors, if any, still
    have to name views of the capture, so it can have none.
    """
    if len(capture.views) > limits.max_views:
        raise CaptureError(f"capture has {len(capture.views)} views; the limit is {limits.max_views}")
    ids = [v.id for v in capture.views]
    if len(set(ids)) != len(ids):
        raise CaptureError(f"view ids must be unique, got {ids}")
    for v in capture.views:
        where = f"view {v.id!r}"
        if (
            not isinstance(v.image, np.ndarray)
            or v.image.ndim != 3
            or v.image.shape[2] != 3
            or v.image.dtype != np.uint8
        ):
            got = getattr(v.image, "shape", type(v.image).__name__)
            raise CaptureError(f"{where}: image must be an (H,W,3) uint8 RGB array, got {got}")
        if v.image.shape[0] * v.image.shape[1] > limits.max_image_pixels:
            raise CaptureError(f"{where}: image of {v.width}x{v.height} exceeds {limits.max_image_pixels} pixels")
        K = _check_array(f"{where}: K", v.K, (3, 3))
        if K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0, 0, 1]) or K[1, 0] != 0 or K[2, 0] != 0:
            raise CaptureError(f"{where}: K must be a pinhole matrix [[fx,s,cx],[0,fy,cy],[0,0,1]] with fx, fy > 0")
        _check_rigid(f"{where}: T_world_camera", v.T_world_camera)
        if not math.isfinite(v.timestamp):
            raise CaptureError(f"{where}: timestamp must be finite")

    pc = capture.pointcloud
    pts = _check_array("pointcloud.points", pc.points, (None, 3))
    n = len(pts)
    if n == 0:
        raise CaptureError("pointcloud.points is empty")
    if n > limits.max_points:
        raise CaptureError(f"point cloud has {n} points; the limit is {limits.max_points}")
    extent = scene_extent(pts)
    if extent > MAX_SCENE_EXTENT_M:
        raise CaptureError(
            f"point cloud spans {extent:.1f} units across, more than a room ({MAX_SCENE_EXTENT_M:g} m); "
            "it looks like millimetres or centimetres, but PIPG expects metres "
            "(divide millimetres by 1000, centimetres by 100)"
        )
    if pc.normals is not None:
        _check_array("pointcloud.normals", pc.normals, (n, 3))
    if pc.colors is not None:
        _check_array("pointcloud.colors", pc.colors, (n, 3))
        if pc.colors.dtype != np.uint8:
            raise CaptureError(f"pointcloud.colors must be uint8 RGB, got dtype {pc.colors.dtype}")
    if pc.confidence is not None:
        _check_array("pointcloud.confidence", pc.confidence, (n,))
    if pc.sensor_origins is not None:
        origins = _check_array("pointcloud.sensor_origins", pc.sensor_origins, (None, 3))
        s = len(origins)
        if s == 0 or s > limits.max_sensor_origins:
            raise CaptureError(f"pointcloud.sensor_origins has {s} origins; expected 1 to {limits.max_sensor_origins}")
        far = float(np.max(np.linalg.norm(origins - np.median(pts, axis=0), axis=1)))
        if far > MAX_SCENE_EXTENT_M:
            raise CaptureError(
                f"pointcloud.sensor_origins: an origin lies {far:.1f} m from the cloud, farther than a room "
                f"({MAX_SCENE_EXTENT_M:g} m); origins are in W and metres, like the points"
            )
    if pc.sensor_index is not None:
        if pc.sensor_origins is None:
            raise CaptureError("pointcloud.sensor_index is given without pointcloud.sensor_origins to index")
        index = _check_array("pointcloud.sensor_index", pc.sensor_index, (n,), kind="i")
        if index.min() < 0 or index.max() >= len(pc.sensor_origins):
            raise CaptureError(f"pointcloud.sensor_index must index sensor_origins (0..{len(pc.sensor_origins) - 1})")

    view_ids = set(ids)
    for i, p in enumerate(capture.priors):
        where = f"prior {i} (view {p.view!r})"
        if p.view not in view_ids:
            raise CaptureError(f"{where}: refers to a view that is not in the capture")
        V = _check_array(f"{where}: vertices", p.vertices, (None, 3))
        if len(V) == 0 or len(V) > limits.max_prior_vertices:
            raise CaptureError(f"{where}: has {len(V)} vertices; expected 1 to {limits.max_prior_vertices}")
        F = _check_array(f"{where}: faces", p.faces, (None, 3), kind="i")
        if len(F) and (F.min() < 0 or F.max() >= len(V)):
            raise CaptureError(f"{where}: faces index vertices outside [0, {len(V)})")
        L = _check_array(f"{where}: part_labels", p.part_labels, (len(V),), kind="i")
        if L.min() < 0 or L.max() >= len(p.part_names):
            raise CaptureError(f"{where}: part_labels must index part_names (0..{len(p.part_names) - 1})")
        _check_array(f"{where}: joints", p.joints, (len(p.joint_names), 3))

    if capture.posture_hint is not None and capture.posture_hint not in POSTURES:
        raise CaptureError(f"posture_hint must be one of {', '.join(POSTURES)} or null, got {capture.posture_hint!r}")


# --------------------------------------------------------------------------- reading


class _Source:
    """Read access to a capture directory or .zip, refusing paths that escape it.

    Every read is charged to one :class:`~pipeline.unpack.UnpackBudget` for the whole
    load, at its declared size and before inflating; the zip's entries are all checked
    (names, sizes, ratios) when it is opened, before anything is read.
    """

    def __init__(self, path: Path, limits: CaptureLimits):
        self.path = path
        self._file: DirectoryReadLimit | None = None
        self._zip: zipfile.ZipFile | None = None
        self._entries: dict[str, zipfile.ZipInfo] = {}
        self._prefix = ""
        self.budget = UnpackBudget(limits.max_unpacked_bytes, limits.max_compression_ratio, limits.ratio_exempt_bytes)
        if path.is_dir():
            return
        if not path.exists():
            raise CaptureError(f"{path}: no such capture (expected a directory or a .zip)")
        try:
            raw = open(path, "rb")  # noqa: SIM115 (held open for the reads; closed by close())
            self._file = DirectoryReadLimit(raw, limits.max_zip_directory_bytes, str(path))
            self.budget.archive_bytes = path.stat().st_size
            self._zip = zipfile.ZipFile(self._file)
            self._file.limit = None
        except (zipfile.BadZipFile, OSError) as e:
            self.close()
            raise CaptureError(f"{path}: not a readable capture directory or .zip ({e})") from None
        except CaptureError:
            self.close()
            raise
        try:
            self._entries = index_zip(
                self._zip,
                str(path),
                max_bytes=limits.max_unpacked_bytes,
                max_ratio=limits.max_compression_ratio,
                exempt_bytes=limits.ratio_exempt_bytes,
            )
        except CaptureError:
            self.close()
            raise
        if MANIFEST not in self._entries:
            # Accept a zip of the directory itself: one top folder holding the manifest.
            tops = {parts[0] for parts in (PurePosixPath(n).parts for n in self._entries) if parts}
            if len(tops) == 1 and f"{next(iter(tops))}/{MANIFEST}" in self._entries:
                self._prefix = next(iter(tops)) + "/"

    def read(self, rel: str, max_bytes: int | None = None) -> bytes:
        """The bytes of ``rel``; with ``max_bytes``, a larger file is refused before it is read."""
        p = PurePosixPath(rel)
        if p.is_absolute() or ".." in p.parts:
            raise CaptureError(f"manifest refers to {rel!r}, which escapes the capture directory")
        try:
            if self._zip is None:
                return read_file(self.path / p, self.budget, rel, max_bytes)
            info = self._entries.get(self._prefix + str(p))
            if info is None or info.is_dir():
                raise CaptureError(f"{rel}: file is missing from the capture")
            return read_member(self._zip, info, self.budget, rel, max_bytes)
        except FileNotFoundError:
            raise CaptureError(f"{rel}: file is missing from the capture") from None
        except OSError as e:
            raise CaptureError(f"{rel}: unreadable ({e})") from None

    def close(self) -> None:
        if self._zip is not None:
            self._zip.close()
        if self._file is not None:
            self._file.close()


#: Arrays of positions or directions, where float16 is refused: its steps are 1 mm at 1 m
#: and 2 mm at 2 m; only the header still shows it once the loader has converted points.
_GEOMETRY_ARRAYS = frozenset({"points", "normals", "sensor_origins", "vertices", "joints"})
_POINTCLOUD_ARRAYS = ("points", "normals", "colors", "confidence", "sensor_origins", "sensor_index")


def _load_npz(
    src: _Source,
    rel: str,
    limits: CaptureLimits,
    rows: Mapping[str, tuple[int, str]],
    keys: Collection[str] | None = None,
) -> dict[str, np.ndarray]:
    """The arrays ``keys`` (all when None) of the .npz ``rel``.

    Every array's header is checked (dtype, rows) and their bytes are charged to the
    budget together, before any array is read: an npz declaring gigabytes costs nothing.

    Args:
        rows: Per array name, the most rows (first dimension) and what a row is called.
    """
    archive = NpzArchive(src.read(rel), rel)
    try:
        headers = [h for key, h in archive.headers.items() if keys is None or key in keys]
        for h in headers:
            if h.key in _GEOMETRY_ARRAYS and h.dtype == np.float16:
                raise CaptureError(
                    f"{rel}: {h.key!r} is float16, which resolves only 1 mm at 1 m and 2 mm at 2 m; store it as float32"
                )
            limit, unit = rows.get(h.key, (None, ""))
            if limit is not None and h.rows > limit:
                raise CaptureError(f"{rel}: {h.key!r} has {h.rows} {unit}; the limit is {limit}")
        src.budget.charge(rel, sum(h.nbytes for h in headers))
        return {h.key: archive.load(h.key) for h in headers}
    finally:
        archive.close()


def _as_matrix(name: str, value: Any, shape: tuple[int, int]) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise CaptureError(f"{name}: expected a {shape[0]}x{shape[1]} matrix of numbers") from None
    return _check_array(name, a, shape)


def _is_real(a: np.ndarray) -> bool:
    return bool(np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer))


def _as_number(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise CaptureError(f"{name}: expected a number (seconds), got {value!r}")
    return float(value)


def _as_names(name: str, a: np.ndarray) -> tuple[str, ...]:
    if a.ndim != 1 or a.dtype.kind not in "US":
        raise CaptureError(f"{name}: expected a 1-D array of strings, got shape {a.shape} dtype {a.dtype}")
    return tuple(str(s) for s in a)


def _require(d: Mapping[str, Any], key: str, where: str) -> Any:
    if key not in d:
        raise CaptureError(f"{where}: missing required key {key!r}")
    return d[key]


def load_capture(path: str | os.PathLike[str], limits: CaptureLimits = CaptureLimits()) -> Capture:
    """Read and validate a capture directory or .zip.

    Raises:
        CaptureError: with a message naming the problem.
    """
    src = _Source(Path(path), limits)
    try:
        return _load(src, limits)
    finally:
        src.close()


def _decode_view(
    src: _Source, rel: str, limits: CaptureLimits, expected: tuple[int | None, int | None] | None, where: str
) -> np.ndarray:
    """The (H,W,3) RGB pixels of the view image ``rel``, its size checked from the header first.

    The pixel limit, the manifest's width and height and the budget are all checked
    before decoding: a 3.5 MB PNG can declare 20000x20000 pixels (1.2 GB decoded).
    EXIF orientation is ignored: ``K`` is for the image exactly as stored.
    """
    data = src.read(rel)
    width, height = image_size(data, rel)
    if width * height > limits.max_image_pixels:
        raise CaptureError(f"{rel}: image of {width}x{height} exceeds {limits.max_image_pixels} pixels")
    if expected is not None and expected != (width, height):
        raise CaptureError(f"{where}: manifest says {expected[0]}x{expected[1]} but {rel} is {width}x{height}")
    src.budget.charge(f"{rel} (decoded)", width * height * 3)
    bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
    if bgr is None:
        raise CaptureError(f"{rel}: not a readable image")
    if bgr.shape[:2] != (height, width):
        raise CaptureError(
            f"{rel}: decodes to {bgr.shape[1]}x{bgr.shape[0]} pixels, but its header says {width}x{height}"
        )
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def _load(src: _Source, limits: CaptureLimits) -> Capture:
    manifest = parse_json(src.read(MANIFEST, limits.max_manifest_bytes), MANIFEST, max_depth=limits.max_manifest_depth)
    if not isinstance(manifest, dict):
        raise CaptureError(f"{MANIFEST}: expected a JSON object")
    if manifest.get("format") != FORMAT_NAME:
        raise CaptureError(f"{MANIFEST}: 'format' must be {FORMAT_NAME!r}, got {manifest.get('format')!r}")
    if manifest.get("version") != FORMAT_VERSION:
        raise CaptureError(
            f"{MANIFEST}: unsupported version {manifest.get('version')!r} (this PIPG reads {FORMAT_VERSION})"
        )

    views_json = _require(manifest, "views", MANIFEST)
    if not isinstance(views_json, list):
        raise CaptureError(f"{MANIFEST}: 'views' must be a list")
    if len(views_json) > limits.max_views:
        raise CaptureError(f"capture has {len(views_json)} views; the limit is {limits.max_views}")
    views = []
    for i, vj in enumerate(views_json):
        where = f"{MANIFEST}: views[{i}]"
        if not isinstance(vj, dict):
            raise CaptureError(f"{where}: expected an object")
        vid = str(_require(vj, "id", where))
        rel = str(_require(vj, "image", where))
        w, h = vj.get("width"), vj.get("height")
        for key, value in (("width", w), ("height", h)):
            if value is not None and (not isinstance(value, int) or isinstance(value, bool)):
                raise CaptureError(f"{where}: {key!r} must be an integer number of pixels, got {value!r}")
        image = _decode_view(src, rel, limits, expected=None if (w, h) == (None, None) else (w, h), where=where)
        views.append(
            CameraView(
                id=vid,
                image=image,
                K=_as_matrix(f"view {vid!r}: K", _require(vj, "K", where), (3, 3)),
                T_world_camera=_as_matrix(
                    f"view {vid!r}: T_world_camera", _require(vj, "T_world_camera", where), (4, 4)
                ),
                timestamp=_as_number(f"{where}: timestamp", vj.get("timestamp", 0.0)),
            )
        )

    pc_rel = str(_require(manifest, "pointcloud", MANIFEST))
    point_rows = (limits.max_points, "points")
    pcz = _load_npz(
        src,
        pc_rel,
        limits,
        keys=_POINTCLOUD_ARRAYS,
        rows={
            "points": point_rows,
            "normals": point_rows,
            "colors": point_rows,
            "confidence": point_rows,
            "sensor_index": point_rows,
            "sensor_origins": (limits.max_sensor_origins, "origins"),
        },
    )
    if "points" not in pcz:
        raise CaptureError(f"{pc_rel}: missing the 'points' array")
    pointcloud = PointCloud(
        points=pcz["points"].astype(np.float32, copy=False) if _is_real(pcz["points"]) else pcz["points"],
        normals=pcz.get("normals"),
        colors=pcz.get("colors"),
        confidence=pcz.get("confidence"),
        sensor_origins=pcz.get("sensor_origins"),
        sensor_index=pcz.get("sensor_index"),
    )

    priors = []
    priors_json = manifest.get("priors") or []
    if not isinstance(priors_json, list):
        raise CaptureError(f"{MANIFEST}: 'priors' must be a list")
    if len(priors_json) > limits.max_views:
        raise CaptureError(f"capture has {len(priors_json)} priors; the limit is {limits.max_views} (one per view)")
    vertex_rows = (limits.max_prior_vertices, "vertices")
    for i, pj in enumerate(priors_json):
        where = f"{MANIFEST}: priors[{i}]"
        if not isinstance(pj, dict):
            raise CaptureError(f"{where}: expected an object")
        rel = str(_require(pj, "file", where))
        z = _load_npz(src, rel, limits, rows={"vertices": vertex_rows, "part_labels": vertex_rows})
        for key in ("vertices", "faces", "part_labels", "part_names", "joints", "joint_names"):
            if key not in z:
                raise CaptureError(f"{rel}: missing the {key!r} array")
        reserved = {"vertices", "faces", "part_labels", "part_names", "joints", "joint_names"}
        priors.append(
            PriorMesh(
                view=str(_require(pj, "view", where)),
                vertices=z["vertices"],
                faces=z["faces"],
                part_labels=z["part_labels"],
                part_names=_as_names(f"{rel}: part_names", z["part_names"]),
                joints=z["joints"],
                joint_names=_as_names(f"{rel}: joint_names", z["joint_names"]),
                source=str(pj.get("source", "unknown")),
                params={k: v for k, v in z.items() if k not in reserved},
            )
        )

    metadata = manifest.get("metadata") or {}
    if not isinstance(metadata, dict):
        raise CaptureError(f"{MANIFEST}: 'metadata' must be a JSON object, got {type(metadata).__name__}")
    posture_hint = manifest.get("posture_hint")
    if posture_hint is not None and not isinstance(posture_hint, str):
        raise CaptureError(f"{MANIFEST}: 'posture_hint' must be a string or null, got {posture_hint!r}")
    capture = Capture(
        views=tuple(views),
        pointcloud=pointcloud,
        priors=tuple(priors),
        posture_hint=posture_hint,
        metadata=metadata,
    )
    validate_capture(capture, limits)
    return capture


# --------------------------------------------------------------------------- writing


def _manifest(capture: Capture) -> dict[str, Any]:
    m: dict[str, Any] = {
        "format": FORMAT_NAME,
        "version": FORMAT_VERSION,
        "views": [
            {
                "id": v.id,
                "image": f"views/{v.id}.png",
                "width": v.width,
                "height": v.height,
                "K": np.asarray(v.K, float).tolist(),
                "T_world_camera": np.asarray(v.T_world_camera, float).tolist(),
                "timestamp": float(v.timestamp),
            }
            for v in capture.views
        ],
        "pointcloud": "pointcloud.npz",
        "priors": [
            {"view": p.view, "file": f"priors/{i:03d}_{p.view}.npz", "source": p.source}
            for i, p in enumerate(capture.priors)
        ],
        "posture_hint": capture.posture_hint,
    }
    if capture.metadata:
        m["metadata"] = dict(capture.metadata)
    return m


def _write_tree(capture: Capture, root: Path, extras: Mapping[str, bytes]) -> None:
    manifest = _manifest(capture)
    (root / "views").mkdir()
    for v, vj in zip(capture.views, manifest["views"]):
        ok, png = cv2.imencode(".png", cv2.cvtColor(v.image, cv2.COLOR_RGB2BGR))
        if not ok:
            raise CaptureError(f"view {v.id!r}: image could not be encoded as PNG")
        (root / vj["image"]).write_bytes(png.tobytes())
    pc = capture.pointcloud
    arrays = {"points": np.asarray(pc.points, np.float32)}
    if pc.normals is not None:
        arrays["normals"] = np.asarray(pc.normals, np.float32)
    if pc.colors is not None:
        arrays["colors"] = np.asarray(pc.colors, np.uint8)
    if pc.confidence is not None:
        arrays["confidence"] = np.asarray(pc.confidence, np.float32)
    if pc.sensor_origins is not None:
        arrays["sensor_origins"] = np.asarray(pc.sensor_origins, np.float32)
    if pc.sensor_index is not None:
        arrays["sensor_index"] = np.asarray(pc.sensor_index, np.int32)
    # numpy's stub: mypy assumes an unpacked dict may fill `allow_pickle: bool` (numpy >= 2.1) as well.
    np.savez_compressed(root / "pointcloud.npz", **arrays)  # type: ignore[arg-type]
    if capture.priors:
        (root / "priors").mkdir()
    for p, pj in zip(capture.priors, manifest["priors"]):
        np.savez_compressed(
            root / pj["file"],
            vertices=np.asarray(p.vertices, np.float32),
            faces=np.asarray(p.faces, np.int32),
            part_labels=np.asarray(p.part_labels, np.int16),
            part_names=np.array(p.part_names),
            joints=np.asarray(p.joints, np.float32),
            joint_names=np.array(p.joint_names),
            **{k: np.asarray(v) for k, v in p.params.items()},  # type: ignore[arg-type]  # as above
        )
    for rel, data in extras.items():
        rp = PurePosixPath(rel)
        if rp.is_absolute() or ".." in rp.parts:
            raise CaptureError(f"extra file {rel!r} escapes the capture directory")
        (root / rp).parent.mkdir(parents=True, exist_ok=True)
        (root / rp).write_bytes(data)
    (root / MANIFEST).write_text(json.dumps(manifest, indent=1))


def check_destination(path: str | os.PathLike[str], *, overwrite: bool = False) -> Path:
    """Check that a capture can be saved at ``path`` before any work goes into making it.

    Creates the parent directory. Only an existing *capture* may be overwritten, so that a
    mistyped path never replaces someone's other files.

    Raises:
        CaptureError: ``path`` exists (and ``overwrite`` is off, or it is not a capture), or
            its parent cannot be created.
    """
    dest = Path(path)
    if dest.exists():
        if not overwrite:
            raise CaptureError(f"{dest} already exists (overwrite it with --overwrite, or overwrite=True)")
        if not _holds_capture(dest):
            raise CaptureError(f"{dest} exists and is not a PIPG capture; refusing to replace it")
    if dest.parent.exists() and not dest.parent.is_dir():
        raise CaptureError(f"cannot write into {dest.parent}: not a directory")
    try:
        dest.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise CaptureError(f"cannot create {dest.parent}: {e.strerror or e}") from None
    return dest


def _holds_capture(path: Path) -> bool:
    if path.is_dir():
        return (path / MANIFEST).is_file()
    try:
        with zipfile.ZipFile(path) as zf:
            return any(PurePosixPath(n).name == MANIFEST for n in zf.namelist())
    except (zipfile.BadZipFile, OSError):
        return False


def save_capture(
    capture: Capture,
    path: str | os.PathLike[str],
    *,
    extras: Mapping[str, bytes] | None = None,
    overwrite: bool = False,
    limits: CaptureLimits = CaptureLimits(),
) -> Path:
    """Validate and write ``capture`` atomically as a directory, or as a .zip if ``path`` ends in .zip.

    Args:
        capture: The capture to write.
        path: Destination directory or ``*.zip`` file.
        extras: Additional files (relative path -> bytes) written in the same
            transaction, e.g. the simulator's ground truth under ``gt/``.
        overwrite: Replace an existing capture at ``path``; otherwise refuse.
        limits: Limits the capture must satisfy.

    Returns:
        The path written.
    """
    validate_capture(capture, limits)
    dest = check_destination(path, overwrite=overwrite)
    with contextlib.ExitStack() as stack:
        try:
            tmp = stack.enter_context(staging_directory(dest))
        except OSError as e:
            raise CaptureError(f"cannot write a capture in {dest.parent}: {e.strerror or e}") from None
        tree = tmp / "capture"
        tree.mkdir(mode=0o755)
        _write_tree(capture, tree, extras or {})
        if dest.suffix.lower() == ".zip":
            staged = tmp / "capture.zip"
            with zipfile.ZipFile(staged, "w", zipfile.ZIP_STORED) as zf:
                for f in sorted(tree.rglob("*")):
                    if f.is_file():
                        zf.write(f, f.relative_to(tree).as_posix())
        else:
            staged = tree
        replace_atomically(staged, dest)
    return dest


def read_ground_truth(path: str | os.PathLike[str], name: str) -> bytes:
    """Bytes of ``gt/<name>`` beside a capture (simulator output); never used by the registration."""
    src = _Source(Path(path), CaptureLimits())
    try:
        return src.read(f"{GROUND_TRUTH_DIR}/{name}")
    finally:
        src.close()
