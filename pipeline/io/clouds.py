"""Point-cloud files from real scanners, turned into depth-only captures.

Reads PLY (ASCII or binary, any extra per-vertex properties), PCD (ASCII or
binary), XYZ text (``x y z [r g b]``) and NPZ (``points``, optional
``colors``). A file is taken as it is or refused with a message naming the
file and the problem: nothing is dropped, subsampled or repaired silently,
because a registration on a quietly altered scan would mislead the expert.

The imported capture has no RGB views and no priors; the file's frame is
mapped into W by ``T_world_file`` (pipeline.io.axes), recorded in the
capture's metadata.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.capture import MAX_SCENE_EXTENT_M, Capture, CaptureLimits, PointCloud, scene_extent, validate_capture
from pipeline.errors import CaptureError
from pipeline.io.axes import apply, world_from_file
from pipeline.io.pcd import read_pcd
from pipeline.progress import ProgressCallback, no_progress

#: File suffixes :func:`read_cloud` reads, and the format of each.
CLOUD_SUFFIXES: dict[str, str] = {".ply": "ply", ".pcd": "pcd", ".xyz": "xyz", ".npz": "npz"}

_MAX_PLY_HEADER_BYTES = 1 << 16


@dataclass(frozen=True, eq=False)
class CloudFile:
    """A point cloud as stored in a file: the file's own frame and units.

    Attributes:
        points: (N,3) float64 positions.
        colors: (N,3) uint8 RGB, or None when the file has no colour.
        format: ``"ply"``, ``"pcd"``, ``"xyz"`` or ``"npz"``.
    """

    points: np.ndarray
    colors: np.ndarray | None
    format: str

    def __len__(self) -> int:
        return int(self.points.shape[0])


def read_cloud(path: str | os.PathLike[str], *, max_points: int = CaptureLimits().max_points) -> CloudFile:
    """Read a point-cloud file, chosen by its suffix (:data:`CLOUD_SUFFIXES`).

    Raises:
        CaptureError: unknown suffix, unreadable or malformed file, no points,
            non-finite coordinates, more than ``max_points`` points, bad colours.
    """
    path = Path(path)
    fmt = CLOUD_SUFFIXES.get(path.suffix.lower())
    if fmt is None:
        raise CaptureError(
            f"{path.name}: unknown point-cloud format {path.suffix or '(no suffix)'!r}; "
            f"PIPG reads {', '.join(CLOUD_SUFFIXES)}"
        )
    if not path.is_file():
        raise CaptureError(f"{path}: no such file" if not path.exists() else f"{path}: not a file")
    reader = {"ply": _read_ply, "pcd": read_pcd, "xyz": _read_xyz, "npz": _read_npz}[fmt]
    points, colors = reader(path, max_points)
    n = len(points)
    if n == 0:
        raise CaptureError(f"{path.name}: holds no points")
    if n > max_points:
        raise CaptureError(f"{path.name}: holds {n} points; the limit is {max_points} (downsample it first)")
    bad = int(n - np.count_nonzero(np.all(np.isfinite(points), axis=1)))
    if bad:
        raise CaptureError(
            f"{path.name}: {bad} of {n} points have non-finite coordinates (NaN or inf, e.g. invalid pixels "
            "of an organized cloud); remove them before importing"
        )
    return CloudFile(points=points, colors=colors, format=fmt)


def import_cloud(
    path: str | os.PathLike[str],
    *,
    up: str = "+z",
    units: str = "m",
    sensor_origin: Sequence[float] | None = None,
    posture_hint: str | None = None,
    limits: CaptureLimits = CaptureLimits(),
    progress: ProgressCallback | None = None,
) -> Capture:
    """Make a depth-only capture (no views, no priors) from a point-cloud file.

    Args:
        path: The file (see :func:`read_cloud`).
        up: The file axis that points up (against gravity): it becomes W's +z.
        units: ``"m"`` or ``"mm"``, the file's length unit.
        sensor_origin: Where the scanner stood, in the file's frame and units
            (``(0, 0, 0)`` for a single depth frame stored in its camera frame);
            stored as the capture's one sensor origin. None stores none.
        posture_hint: The patient's posture, if known.
        limits: Limits the capture must respect.
        progress: ``progress(stage, fraction)`` callback.

    Returns:
        The validated capture; its metadata holds ``import``, ``source_file``,
        ``format``, ``up``, ``units`` and ``T_world_file`` (4x4, row-major).

    Raises:
        CaptureError: bad arguments, or a file :func:`read_cloud` refuses, or a
            cloud too large to be a bedside scene in metres.
    """
    report = progress or no_progress
    T = world_from_file(up, units)  # bad arguments are reported before any reading
    origin = None if sensor_origin is None else _point("sensor origin", sensor_origin)
    path = Path(path)
    report("reading", 0.0)
    cloud = read_cloud(path, max_points=limits.max_points)
    report("converting", 0.8)
    points = apply(T, cloud.points).astype(np.float32)
    extent = scene_extent(points)
    if extent > MAX_SCENE_EXTENT_M:
        hint = "; if the file is in millimetres, import it with units 'mm' (--units mm)" if units == "m" else ""
        raise CaptureError(
            f"{path.name}: the cloud spans {extent:.1f} m across in {units}, more than a room "
            f"({MAX_SCENE_EXTENT_M:g} m){hint}"
        )
    capture = Capture(
        views=(),
        pointcloud=PointCloud(
            points,
            colors=cloud.colors,
            sensor_origins=None if origin is None else apply(T, origin[None]),
        ),
        posture_hint=posture_hint,
        metadata={
            "import": "cloud",
            "source_file": path.name,
            "format": cloud.format,
            "up": up,
            "units": units,
            "T_world_file": T.tolist(),
        },
    )
    validate_capture(capture, limits)
    report("converting", 1.0)
    return capture


def colors_to_uint8(name: str, values: np.ndarray, n: int) -> np.ndarray:
    """(n,3) uint8 RGB from integer colours 0..255 or real colours (0..1, scaled; or whole 0..255).

    A fourth (alpha) column is dropped. Real colours all within [0, 1] are taken
    as fractions, so a real-valued column of only 0s and 1s means black and white.

    Raises:
        CaptureError: wrong shape, or values outside those ranges.
    """
    c = np.asarray(values)
    if c.ndim != 2 or c.shape[0] != n or c.shape[1] not in (3, 4):
        raise CaptureError(f"{name}: colours must be an (N,3) or (N,4) array for {n} points, got shape {c.shape}")
    c = c[:, :3]
    whole: np.ndarray | None
    if np.issubdtype(c.dtype, np.integer):
        whole = c
    elif np.issubdtype(c.dtype, np.floating) and np.all(np.isfinite(c)):
        if c.min() >= 0 and c.max() <= 1:
            return np.round(c * 255).astype(np.uint8)
        whole = c if np.all(c == np.round(c)) else None
    else:
        whole = None
    if whole is None or whole.min() < 0 or whole.max() > 255:
        raise CaptureError(f"{name}: colours must be whole numbers 0..255 or fractions 0..1 (dtype {c.dtype})")
    return whole.astype(np.uint8)


def _point(what: str, value: Sequence[float]) -> np.ndarray:
    try:
        p = np.asarray(value, np.float64)
    except (TypeError, ValueError):
        raise CaptureError(f"{what}: expected three numbers, got {value!r}") from None
    if p.shape != (3,) or not np.all(np.isfinite(p)):
        raise CaptureError(f"{what}: expected three finite numbers, got {value!r}")
    return p


# --------------------------------------------------------------------------- formats


def _read_ply(path: Path, max_points: int) -> tuple[np.ndarray, np.ndarray | None]:
    from trimesh.exchange.ply import load_ply

    n = _ply_vertex_count(path)
    if n > max_points:  # before trimesh reads it all
        raise CaptureError(f"{path.name}: holds {n} points; the limit is {max_points} (downsample it first)")
    if n == 0:
        raise CaptureError(f"{path.name}: holds no points")
    try:
        with open(path, "rb") as f, warnings.catch_warnings():
            warnings.simplefilter("ignore")
            loaded = load_ply(f)
        vertices = np.asarray(loaded.get("vertices"), dtype=np.float64)
    except OSError as e:
        raise CaptureError(f"{path.name}: cannot read ({e.strerror or e})") from None
    except Exception as e:  # trimesh raises assorted types for a damaged file
        raise CaptureError(f"{path.name}: not a readable PLY file ({e})") from None
    if vertices.shape != (n, 3):
        raise CaptureError(
            f"{path.name}: header says {n} vertices but {vertices.shape[0] if vertices.ndim else 0} were read"
        )
    colors = loaded.get("vertex_colors")
    if colors is not None:
        if np.asarray(colors).dtype == object:  # trimesh's result for ragged ASCII rows
            raise CaptureError(f"{path.name}: malformed vertex colours (is the file truncated?)")
        colors = colors_to_uint8(path.name, colors, n)
    return vertices, colors


def _ply_vertex_count(path: Path) -> int:
    """The vertex count from the header, read by hand so a huge file is refused unread."""
    try:
        with open(path, "rb") as f:
            head = f.read(_MAX_PLY_HEADER_BYTES)
    except OSError as e:
        raise CaptureError(f"{path.name}: cannot read ({e.strerror or e})") from None
    if not head.startswith(b"ply"):
        raise CaptureError(f"{path.name}: not a PLY file (it does not start with 'ply')")
    end = head.find(b"end_header")
    if end < 0:
        raise CaptureError(f"{path.name}: PLY header has no end_header")
    for line in head[:end].decode("ascii", errors="replace").splitlines():
        words = line.split()
        if len(words) == 3 and words[:2] == ["element", "vertex"]:
            try:
                return int(words[2])
            except ValueError:
                break
    raise CaptureError(f"{path.name}: PLY header declares no 'element vertex N'")


def _read_xyz(path: Path, max_points: int) -> tuple[np.ndarray, np.ndarray | None]:
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # "input contained no data": reported as empty
            rows = np.loadtxt(path, dtype=np.float64, comments="#", ndmin=2, max_rows=max_points + 1)
    except OSError as e:
        raise CaptureError(f"{path.name}: cannot read ({e.strerror or e})") from None
    except (ValueError, UnicodeDecodeError) as e:
        raise CaptureError(f"{path.name}: malformed XYZ text; expected lines 'x y z' or 'x y z r g b' ({e})") from None
    if rows.size == 0:
        return np.zeros((0, 3)), None
    if len(rows) > max_points:
        raise CaptureError(f"{path.name}: holds more than {max_points} points, the limit (downsample it first)")
    if rows.shape[1] not in (3, 6):
        raise CaptureError(f"{path.name}: lines have {rows.shape[1]} values; expected 'x y z' or 'x y z r g b'")
    colors = colors_to_uint8(path.name, rows[:, 3:], len(rows)) if rows.shape[1] == 6 else None
    return rows[:, :3].copy(), colors


def _read_npz(path: Path, max_points: int) -> tuple[np.ndarray, np.ndarray | None]:
    try:
        with np.load(path, allow_pickle=False) as z:
            if "points" not in z.files:
                raise CaptureError(f"{path.name}: has no 'points' array (found {', '.join(z.files) or 'none'})")
            points, colors = z["points"], z["colors"] if "colors" in z.files else None
    except CaptureError:
        raise
    except OSError as e:
        raise CaptureError(f"{path.name}: cannot read ({e.strerror or e})") from None
    except Exception as e:  # numpy raises many types for a corrupt file
        raise CaptureError(f"{path.name}: not a readable .npz file ({e})") from None
    if (
        points.ndim != 2
        or points.shape[1] != 3
        or not (np.issubdtype(points.dtype, np.floating) or np.issubdtype(points.dtype, np.integer))
    ):
        raise CaptureError(
            f"{path.name}: 'points' must be an (N,3) array of numbers, got shape {points.shape} dtype {points.dtype}"
        )
    if len(points) > max_points:
        raise CaptureError(f"{path.name}: holds {len(points)} points; the limit is {max_points} (downsample it first)")
    if colors is not None:
        colors = colors_to_uint8(f"{path.name}: colors", colors, len(points))
    return points.astype(np.float64), colors
