"""Recorded RGB-D sequences on disk: the TUM RGB-D layout and PIPG's plain layout.

Both layouts give, per frame, a colour image, a 16-bit depth image registered
to it (same size and intrinsics) and the camera pose ``T_file_camera`` (OpenCV
camera convention) in the sequence's own world frame, called the file frame
here; :mod:`pipeline.io.rgbd` maps it into W. The layouts are specified in
docs/import.md. This module only reads the index files and checks them; the
images are decoded later, one frame at a time, so a long sequence never has
to fit in memory.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.errors import CaptureError
from pipeline.geometry import NotRigidError, check_rigid

#: TUM RGB-D's Freiburg 1 colour-camera intrinsics (fx, fy, cx, cy), for 640x480
#: images; its distortion (|k1| ~ 0.26) is ignored, as TUM's own tools do.
TUM_FR1_INTRINSICS: tuple[float, float, float, float] = (517.3, 516.5, 318.6, 255.3)
#: TUM depth PNGs store 5000 units per metre.
TUM_DEPTH_SCALE = 5000.0
#: The plain layout's depth PNGs store millimetres unless intrinsics.json says otherwise.
PLAIN_DEPTH_SCALE = 1000.0
#: Colour, depth and pose are associated by nearest timestamp within this (TUM's associate.py).
MAX_ASSOCIATION_DT_S = 0.02

INTRINSICS_FILE = "intrinsics.json"
_IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")


@dataclass(frozen=True, eq=False)
class RGBDFrame:
    """One associated colour/depth pair with its poses, in the file frame.

    Attributes:
        color: Path of the colour image.
        depth: Path of the 16-bit depth image.
        color_timestamp: Seconds.
        depth_timestamp: Seconds.
        T_file_color: (4,4) camera pose at the colour image's time.
        T_file_depth: (4,4) camera pose at the depth image's time.
    """

    color: Path
    depth: Path
    color_timestamp: float
    depth_timestamp: float
    T_file_color: np.ndarray
    T_file_depth: np.ndarray


@dataclass(frozen=True, eq=False)
class RGBDSequence:
    """A sequence's frames and its camera.

    Attributes:
        layout: ``"tum"`` or ``"plain"``.
        root: The sequence directory.
        frames: The associated frames, in time order.
        K: (3,3) intrinsics of colour and depth images.
        width: Image width in pixels.
        height: Image height in pixels.
        depth_scale: Depth image units per metre.
        skipped: Depth frames left out for want of a colour image or pose within
            :data:`MAX_ASSOCIATION_DT_S` (TUM only).
        intrinsics_source: ``"argument"``, ``"intrinsics.json"`` or ``"tum_fr1_default"``.
    """

    layout: str
    root: Path
    frames: tuple[RGBDFrame, ...]
    K: np.ndarray
    width: int
    height: int
    depth_scale: float
    skipped: int
    intrinsics_source: str


def read_sequence(root: str | os.PathLike[str], *, intrinsics: Sequence[float] | None = None) -> RGBDSequence:
    """Read the index of an RGB-D sequence directory, in either layout.

    Args:
        root: The sequence directory.
        intrinsics: ``(fx, fy, cx, cy)`` overriding those of intrinsics.json or TUM's default.

    Raises:
        CaptureError: not a sequence of either layout, or a malformed index file,
            intrinsics, pose or frame list.
    """
    root = Path(root)
    if not root.is_dir():
        raise CaptureError(f"{root}: no such directory" if not root.exists() else f"{root}: not a directory")
    override = None if intrinsics is None else _intrinsics_argument(intrinsics)
    if (root / "rgb.txt").exists() or (root / "depth.txt").exists():
        return _read_tum(root, override)
    if (root / "color").exists() or (root / "depth").exists() or (root / "poses.txt").exists():
        return _read_plain(root, override)
    raise CaptureError(
        f"{root}: not an RGB-D sequence: expected the TUM RGB-D layout (rgb.txt, depth.txt, groundtruth.txt) "
        "or the plain layout (color/, depth/, intrinsics.json, poses.txt); see docs/import.md"
    )


def read_depth(path: Path, width: int, height: int) -> np.ndarray:
    """(H,W) uint16 depth image; 0 means no measurement.

    Raises:
        CaptureError: unreadable, not 16-bit single-channel, or of the wrong size.
    """
    data = _read_bytes(path)
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED) if data else None
    if image is None:
        raise CaptureError(f"{_rel(path)}: not a readable depth image")
    if image.dtype != np.uint16 or image.ndim != 2:
        raise CaptureError(
            f"{_rel(path)}: a depth image must be a 16-bit single-channel PNG, "
            f"got {image.dtype} with shape {image.shape}"
        )
    if image.shape != (height, width):
        raise CaptureError(f"{_rel(path)}: is {image.shape[1]}x{image.shape[0]}, expected {width}x{height}")
    return image


def read_color(path: Path, width: int, height: int) -> np.ndarray:
    """(H,W,3) uint8 RGB colour image (grey or 16-bit images are converted).

    Raises:
        CaptureError: unreadable, or of a size other than the depth images'.
    """
    data = _read_bytes(path)
    bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR) if data else None
    if bgr is None:
        raise CaptureError(f"{_rel(path)}: not a readable colour image")
    if bgr.shape[:2] != (height, width):
        raise CaptureError(
            f"{_rel(path)}: is {bgr.shape[1]}x{bgr.shape[0]}, "
            f"but colour must be registered to depth at {width}x{height}"
        )
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


# --------------------------------------------------------------------------- TUM RGB-D


def _read_tum(root: Path, override: tuple[float, ...] | None) -> RGBDSequence:
    for name in ("rgb.txt", "depth.txt", "groundtruth.txt"):
        if not (root / name).is_file():
            raise CaptureError(f"{root}: TUM RGB-D layout needs {name} (found rgb.txt or depth.txt)")
    rgb = _tum_list(root, "rgb.txt")
    depth = _tum_list(root, "depth.txt")
    gt_t, gt_T = _tum_groundtruth(root)
    rgb_t = np.array([t for t, _ in rgb])
    frames, skipped = [], 0
    for t_depth, depth_path in depth:
        i = _nearest(rgb_t, t_depth)
        j_depth = _nearest(gt_t, t_depth)
        j_color = None if i is None else _nearest(gt_t, rgb_t[i])
        if i is None or j_depth is None or j_color is None:
            skipped += 1
            continue
        frames.append(RGBDFrame(rgb[i][1], depth_path, float(rgb_t[i]), t_depth, gt_T[j_color], gt_T[j_depth]))
    if not frames:
        raise CaptureError(
            f"{root}: none of the {len(depth)} depth frames has a colour image and a groundtruth pose within "
            f"{1000 * MAX_ASSOCIATION_DT_S:g} ms"
        )
    fxfycxcy, size, scale, source = _tum_intrinsics(root, override)
    width, height = _image_size(frames[0].depth, size)
    return RGBDSequence("tum", root, tuple(frames), _K(fxfycxcy), width, height, scale, skipped, source)


def _tum_list(root: Path, name: str) -> list[tuple[float, Path]]:
    """``timestamp filename`` lines of rgb.txt or depth.txt, sorted by time."""
    entries = []
    for lineno, words in _lines(root / name):
        if len(words) != 2:
            raise CaptureError(f"{name}:{lineno}: expected 'timestamp filename', got {' '.join(words)!r}")
        entries.append((_number(f"{name}:{lineno}: timestamp", words[0]), root / words[1]))
    if not entries:
        raise CaptureError(f"{name}: lists no images")
    return sorted(entries, key=lambda e: e[0])


def _tum_groundtruth(root: Path) -> tuple[np.ndarray, list[np.ndarray]]:
    """Timestamps and ``T_file_camera`` of groundtruth.txt (``t tx ty tz qx qy qz qw``)."""
    rows = []
    for lineno, words in _lines(root / "groundtruth.txt"):
        where = f"groundtruth.txt:{lineno}"
        if len(words) != 8:
            raise CaptureError(f"{where}: expected 'timestamp tx ty tz qx qy qz qw', got {len(words)} values")
        values = [_number(where, w) for w in words]
        q = np.array(values[4:])
        norm = float(np.linalg.norm(q))
        if abs(norm - 1.0) > 0.01:
            raise CaptureError(f"{where}: quaternion qx qy qz qw has norm {norm:.3f}; expected a unit quaternion")
        T = np.eye(4)
        T[:3, :3] = Rotation.from_quat(q / norm).as_matrix()  # scipy's order is x, y, z, w, as TUM's
        T[:3, 3] = values[1:4]
        rows.append((values[0], T))
    if not rows:
        raise CaptureError("groundtruth.txt: holds no poses")
    rows.sort(key=lambda r: r[0])
    return np.array([t for t, _ in rows]), [T for _, T in rows]


def _tum_intrinsics(root: Path, override: tuple[float, ...] | None):
    if (root / INTRINSICS_FILE).is_file():
        doc = _intrinsics_json(root, require_focal=override is None)
        fxfycxcy = override or tuple(doc[k] for k in ("fx", "fy", "cx", "cy"))
        source = "argument" if override else INTRINSICS_FILE
        return fxfycxcy, doc["size"], doc.get("depth_scale", TUM_DEPTH_SCALE), source
    if override:
        return override, None, TUM_DEPTH_SCALE, "argument"
    return TUM_FR1_INTRINSICS, None, TUM_DEPTH_SCALE, "tum_fr1_default"


def _nearest(times: np.ndarray, t: float) -> int | None:
    """Index of the entry of sorted ``times`` nearest ``t``, if within the association window."""
    k = int(np.searchsorted(times, t))
    best = min((i for i in (k - 1, k) if 0 <= i < len(times)), key=lambda i: abs(times[i] - t))
    return best if abs(times[best] - t) <= MAX_ASSOCIATION_DT_S + 1e-9 else None


# --------------------------------------------------------------------------- plain layout


def _read_plain(root: Path, override: tuple[float, ...] | None) -> RGBDSequence:
    for name, is_dir in (("color", True), ("depth", True), (INTRINSICS_FILE, False), ("poses.txt", False)):
        if not ((root / name).is_dir() if is_dir else (root / name).is_file()):
            what = "directory" if is_dir else "file"
            raise CaptureError(f"{root}: plain RGB-D layout needs the {what} {name} (see docs/import.md)")
    color = _images(root / "color")
    depth = {p.stem: p for p in sorted((root / "depth").iterdir()) if p.suffix.lower() == ".png"}
    if not color:
        raise CaptureError("color/: holds no .png or .jpg images")
    if set(color) != set(depth):
        missing = sorted(set(color) ^ set(depth))[0]
        where, other = ("color", "depth") if missing in color else ("depth", "color")
        raise CaptureError(
            f"{where}/{missing}: has no matching {other} image ({len(color)} colour, {len(depth)} depth images)"
        )
    stems = sorted(color, key=lambda s: (len(s), s))  # 2 before 10 when names are not zero-padded
    poses = _plain_poses(root / "poses.txt")
    if len(poses) != len(stems):
        raise CaptureError(f"poses.txt: has {len(poses)} poses but there are {len(stems)} frames")
    times = _plain_timestamps(root, len(stems))
    doc = _intrinsics_json(root, require_focal=override is None)
    fxfycxcy = override or tuple(doc[k] for k in ("fx", "fy", "cx", "cy"))
    width, height = _image_size(depth[stems[0]], doc["size"])
    frames = tuple(RGBDFrame(color[s], depth[s], t, t, T, T) for s, t, T in zip(stems, times, poses))
    source = "argument" if override else INTRINSICS_FILE
    scale = doc.get("depth_scale", PLAIN_DEPTH_SCALE)
    return RGBDSequence("plain", root, frames, _K(fxfycxcy), width, height, scale, 0, source)


def _images(folder: Path) -> dict[str, Path]:
    images: dict[str, Path] = {}
    for p in sorted(folder.iterdir()):
        if p.suffix.lower() in _IMAGE_SUFFIXES:
            if p.stem in images:
                raise CaptureError(f"color/: two images are named {p.stem} ({images[p.stem].name}, {p.name})")
            images[p.stem] = p
    return images


def _plain_poses(path: Path) -> list[np.ndarray]:
    poses = []
    for lineno, words in _lines(path):
        where = f"poses.txt:{lineno}"
        if len(words) != 16:
            raise CaptureError(f"{where}: expected 16 numbers (a row-major 4x4 T_world_camera), got {len(words)}")
        try:
            poses.append(check_rigid(np.array([_number(where, w) for w in words]).reshape(4, 4), where))
        except NotRigidError as e:
            raise CaptureError(str(e)) from None
    return poses


def _plain_timestamps(root: Path, n: int) -> list[float]:
    """timestamps.txt (one per frame) when present, else the frame number: only the order matters."""
    path = root / "timestamps.txt"
    if not path.exists():
        return [float(i) for i in range(n)]
    times = []
    for lineno, words in _lines(path):
        if len(words) != 1:
            raise CaptureError(f"timestamps.txt:{lineno}: expected one number (seconds)")
        times.append(_number(f"timestamps.txt:{lineno}", words[0]))
    if len(times) != n:
        raise CaptureError(f"timestamps.txt: has {len(times)} timestamps but there are {n} frames")
    return times


# --------------------------------------------------------------------------- shared


def _intrinsics_json(root: Path, *, require_focal: bool) -> dict:
    """fx, fy, cx, cy (required unless overridden), size (width, height) or None, depth_scale if given."""
    try:
        doc = json.loads(_read_bytes(root / INTRINSICS_FILE))
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CaptureError(f"{INTRINSICS_FILE}: not valid JSON ({e})") from None
    if not isinstance(doc, dict):
        raise CaptureError(f"{INTRINSICS_FILE}: expected a JSON object")
    out: dict = {}
    for key in ("fx", "fy", "cx", "cy"):
        if key not in doc:
            if require_focal:
                raise CaptureError(f"{INTRINSICS_FILE}: missing required key {key!r}")
            continue
        out[key] = _json_number(key, doc[key], positive=key in ("fx", "fy"))
    if "depth_scale" in doc:
        out["depth_scale"] = _json_number("depth_scale", doc["depth_scale"], positive=True)
    size = []
    for key in ("width", "height"):
        value = doc.get(key)
        if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value <= 0):
            raise CaptureError(f"{INTRINSICS_FILE}: {key!r} must be a positive integer number of pixels, got {value!r}")
        size.append(value)
    out["size"] = None if size == [None, None] else tuple(size)
    return out


def _json_number(key: str, value, *, positive: bool) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise CaptureError(f"{INTRINSICS_FILE}: {key!r} must be a finite number, got {value!r}")
    if positive and value <= 0:
        raise CaptureError(f"{INTRINSICS_FILE}: {key!r} must be positive, got {value!r}")
    return float(value)


def _intrinsics_argument(values: Sequence[float]) -> tuple[float, ...]:
    v = tuple(float(x) for x in values)
    if len(v) != 4 or not all(math.isfinite(x) for x in v) or v[0] <= 0 or v[1] <= 0:
        raise CaptureError(f"intrinsics: expected fx,fy,cx,cy (finite, fx and fy > 0), got {list(values)}")
    return v


def _image_size(first_depth: Path, size: tuple | None) -> tuple[int, int]:
    """(width, height) of the first depth image, checked against intrinsics.json's."""
    data = _read_bytes(first_depth)
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED) if data else None
    if image is None:
        raise CaptureError(f"{_rel(first_depth)}: not a readable depth image")
    height, width = image.shape[:2]
    if size is not None and any(s is not None and s != d for s, d in zip(size, (width, height))):
        raise CaptureError(f"{INTRINSICS_FILE}: says {size[0]}x{size[1]} but {_rel(first_depth)} is {width}x{height}")
    return width, height


def _K(fxfycxcy: Sequence[float]) -> np.ndarray:
    fx, fy, cx, cy = fxfycxcy
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def _lines(path: Path):
    """(line number, words) of the non-blank, non-comment lines of a text file."""
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as e:
        raise CaptureError(f"{path.name}: cannot read ({e.strerror or e})") from None
    except UnicodeDecodeError:
        raise CaptureError(f"{path.name}: not a text file") from None
    for lineno, line in enumerate(text.splitlines(), 1):
        words = line.split()
        if words and not words[0].startswith("#"):
            yield lineno, words


def _number(where: str, word: str) -> float:
    try:
        value = float(word)
    except ValueError:
        raise CaptureError(f"{where}: {word!r} is not a number") from None
    if not math.isfinite(value):
        raise CaptureError(f"{where}: {word!r} is not a finite number")
    return value


def _read_bytes(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise CaptureError(f"{_rel(path)}: file is missing") from None
    except OSError as e:
        raise CaptureError(f"{_rel(path)}: cannot read ({e.strerror or e})") from None


def _rel(path: Path) -> str:
    """``folder/name`` of a sequence file: enough to find it, short enough to read."""
    return f"{path.parent.name}/{path.name}" if path.parent.name else path.name
