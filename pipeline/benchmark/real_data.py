"""Real depth scans of people for development: SegFit's EgoBody examples (real data, never committed).

SegFit (github.com/segfit/segfit) ships single-view Kinect scans in ``example/egobody/``:

* ``scans/*.ply``: the Kinect camera frame (OpenCV axes: y down), metres; per point ``x y z``,
  ``red green blue``, ``inst_label`` (0 scene, 1/2 persons) and ``label`` (SMPL-X's 26 part ids
  100–125, as SegFit's ``human3d/datasets/preprocessing`` maps them);
* ``truths/{camera_wearer,interactee}_<scan>.pkl``: each person's SMPL-X parameters in that frame.

Only the recordings dated 2021-09-10 and 2021-09-11 are for development
(:data:`DEVELOPMENT_DATES`); the others are held out for independent measurement, and this
module refuses to open them. The data are research data: point ``PIPG_REAL_DATA`` (or
``pipg bench real --data``) at a local copy; nothing of them goes into the repository.

From each person this module builds two captures, both labelled real data:

* ``upright``: the scene as scanned (floor, furniture, the other person) within
  :data:`SCENE_RADIUS` of the person, turned so that the Kinect's −y is world +z;
* ``lying``: the person's points alone, turned so that the side facing the sensor points up,
  on a flat synthetic mattress (the lying path on real sensor noise).
"""

from __future__ import annotations

import pickle
import re
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.body import COARSE_PARTS, PART_INDEX
from pipeline.capture import Capture, PointCloud
from pipeline.errors import PipgError
from pipeline.geometry import make_transform, transform_points
from pipeline.registration.visibility import solid_mask

DEVELOPMENT_DATES: tuple[str, ...] = ("20210910", "20210911")
SCENE_RADIUS = 1.3  # m, horizontal radius of the scene kept around a person (a bedside's reach)
BELOW_OUTLINE = 0.06  # m: mattress top below the lowest solid point of a face-up person (the rest of the trunk's depth)
_MATTRESS_SPACING = 0.01  # m

# fmt: off
#: SMPL-X part ids (SegFit's labels 100–125, Mixamo-style names) -> PIPG part names.
SMPLX_PARTS: Mapping[int, str] = {
    100: "right_hand", 101: "right_thigh", 102: "left_upper_arm", 103: "head", 104: "head", 105: "head",
    106: "left_calf", 107: "left_foot", 108: "left_foot", 109: "upper_torso", 110: "upper_torso",
    111: "upper_torso", 112: "upper_torso", 113: "right_foot", 114: "right_upper_arm", 115: "left_hand",
    116: "right_calf", 117: "right_hand", 118: "left_forearm", 119: "right_forearm", 120: "neck",
    121: "right_foot", 122: "lower_torso", 123: "left_thigh", 124: "left_hand", 125: "lower_torso",
}
# fmt: on
#: PIPG part index -> coarse part index (order of COARSE_PARTS).
COARSE_OF_PART = np.array(
    [next(i for i, parts in enumerate(COARSE_PARTS.values()) if name in parts) for name in PART_INDEX]
)
_SCAN_NAME = re.compile(r"^recording_(\d{8})_S\d+_S\d+_\d+_frame_\d+$")
_KINECT_UP = np.array([0.0, -1.0, 0.0])


class RealDataError(PipgError):
    """The real-data folder is missing, incomplete, or a file is not what SegFit ships."""


@dataclass(frozen=True, eq=False)
class Person:
    """One person of a scan, in the Kinect frame.

    Attributes:
        scan: The scan's name (``recording_…_frame_…``).
        role: ``camera_wearer`` or ``interactee`` (the truth file it matched).
        points: (M,3) the person's points (m, Kinect frame).
        colors: (M,3) uint8 RGB.
        parts: (M,) PIPG part index per point, −1 where the scan has none.
        scene: (K,3) every point of the scan (person, other person, room).
        scene_colors: (K,3) uint8.
        anterior: (3,) unit direction the person's pelvis faces (SMPL-X's +z of global_orient).
        cranial: (3,) unit direction of the pelvis' up axis (SMPL-X's +y).
        translation: (3,) SMPL-X translation (near the pelvis).
    """

    scan: str
    role: str
    points: np.ndarray
    colors: np.ndarray
    parts: np.ndarray
    scene: np.ndarray
    scene_colors: np.ndarray
    anterior: np.ndarray
    cranial: np.ndarray
    translation: np.ndarray

    @property
    def name(self) -> str:
        return f"{self.scan}/{self.role}"


@dataclass(frozen=True, eq=False)
class RealCase:
    """A capture built from a real person, with what scoring needs.

    Attributes:
        name: ``<scan>/<role>/<variant>``.
        variant: ``upright`` or ``lying``.
        capture: The capture (real data: no views, sensor origin, no priors).
        T_world_kinect: (4,4) maps the Kinect frame to the capture's world frame.
        person: The person, in the Kinect frame.
        points: (M,3) the person's points that the capture holds, in its world frame (scored).
        parts: (M,) their PIPG part index (−1 none).
    """

    name: str
    variant: str
    capture: Capture
    T_world_kinect: np.ndarray
    person: Person
    points: np.ndarray
    parts: np.ndarray

    def truth_directions(self) -> tuple[np.ndarray, np.ndarray]:
        """The person's anterior and cranial directions in the capture's world frame."""
        R = self.T_world_kinect[:3, :3]
        return R @ self.person.anterior, R @ self.person.cranial


class _NumpyOnly(pickle.Unpickler):
    """Unpickles plain containers and numpy arrays only: a truth file cannot run code."""

    _ALLOWED = {
        ("numpy.core.multiarray", "_reconstruct"),
        ("numpy._core.multiarray", "_reconstruct"),
        ("numpy", "ndarray"),
        ("numpy", "dtype"),
        ("numpy.core.multiarray", "scalar"),
        ("numpy._core.multiarray", "scalar"),
        ("_codecs", "encode"),
    }

    def find_class(self, module: str, name: str):  # noqa: ANN201 - pickle's signature
        if (module, name) not in self._ALLOWED:
            raise RealDataError(f"truth file holds {module}.{name}, which is not plain numpy data")
        return super().find_class(module, name)


def development_scans(data_dir: str | Path) -> list[Path]:
    """The development scans (:data:`DEVELOPMENT_DATES`) in ``data_dir``, sorted by name.

    ``data_dir`` is SegFit's ``example/egobody`` (holding ``scans/`` and ``truths/``). Held-out
    recordings are skipped by name, never opened.
    """
    root = Path(data_dir)
    scans = root / "scans"
    if not scans.is_dir() or not (root / "truths").is_dir():
        raise RealDataError(f"{root}: expected SegFit's example/egobody folder with scans/ and truths/")
    out = []
    for path in sorted(scans.glob("*.ply")):
        m = _SCAN_NAME.match(path.stem)
        if m and m.group(1) in DEVELOPMENT_DATES:
            out.append(path)
    if not out:
        raise RealDataError(f"{scans}: no development scans (recordings dated {', '.join(DEVELOPMENT_DATES)})")
    return out


def read_scan_ply(path: Path) -> dict[str, np.ndarray]:
    """The vertex fields of a binary little-endian PLY point cloud, by property name."""
    with open(path, "rb") as f:
        header = []
        while True:
            line = f.readline()
            if not line:
                raise RealDataError(f"{path}: PLY header has no end_header")
            text = line.decode("ascii", "replace").strip()
            header.append(text)
            if text == "end_header":
                break
        if "format binary_little_endian 1.0" not in header:
            raise RealDataError(f"{path}: expected a binary little-endian PLY")
        types = {
            "float": "<f4",
            "double": "<f8",
            "uchar": "u1",
            "char": "i1",
            "ushort": "<u2",
            "short": "<i2",
            "uint": "<u4",
            "int": "<i4",
        }
        count, fields = 0, []
        for text in header:
            parts = text.split()
            if parts[:2] == ["element", "vertex"]:
                count = int(parts[2])
            elif parts[:1] == ["property"] and len(parts) == 3 and parts[1] in types:
                fields.append((parts[2], types[parts[1]]))
        data = np.frombuffer(f.read(count * np.dtype(fields).itemsize), dtype=np.dtype(fields), count=count)
    return {name: np.asarray(data[name]) for name, _ in fields}


def _load_truth(path: Path) -> dict[str, np.ndarray]:
    with open(path, "rb") as f:
        d = _NumpyOnly(f).load()
    if not isinstance(d, dict) or "global_orient" not in d or "transl" not in d:
        raise RealDataError(f"{path}: expected SMPL-X parameters with global_orient and transl")
    return d


def load_persons(scan_path: Path) -> list[Person]:
    """The persons of one development scan, each matched to its SMPL-X truth by position."""
    fields = read_scan_ply(scan_path)
    xyz = np.column_stack([fields["x"], fields["y"], fields["z"]]).astype(np.float64)
    rgb = np.column_stack([fields["red"], fields["green"], fields["blue"]]).astype(np.uint8)
    inst, label = fields["inst_label"].astype(int), fields["label"].astype(int)
    truths = {}
    for wearer_or_interactee in ("camera_wearer", "interactee"):
        path = scan_path.parent.parent / "truths" / f"{wearer_or_interactee}_{scan_path.stem}.pkl"
        if path.exists():
            truths[wearer_or_interactee] = _load_truth(path)
    lut = np.full(256, -1)
    for k, name in SMPLX_PARTS.items():
        lut[k] = PART_INDEX[name]
    persons = []
    for k in sorted(set(np.unique(inst)) - {0}):
        sel = inst == k
        if sel.sum() < 500:
            continue
        centre = np.median(xyz[sel], axis=0)
        role = min(truths, key=lambda r: np.linalg.norm(truths[r]["transl"].reshape(3) - centre), default=None)
        if role is None or np.linalg.norm(truths[role]["transl"].reshape(3) - centre) > 0.6:
            continue  # no truth for this person
        R = Rotation.from_rotvec(np.asarray(truths[role]["global_orient"], float).reshape(3)).as_matrix()
        persons.append(
            Person(
                scan=scan_path.stem,
                role=role,
                points=xyz[sel],
                colors=rgb[sel],
                parts=lut[label[sel]],
                scene=xyz,
                scene_colors=rgb,
                anterior=R[:, 2],
                cranial=R[:, 1],
                translation=np.asarray(truths[role]["transl"], float).reshape(3),
            )
        )
    return persons


def _rotation_taking(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    v, c = np.cross(a, b), float(a @ b)
    if np.linalg.norm(v) < 1e-9:
        return np.eye(3) if c > 0 else Rotation.from_rotvec(np.pi * np.array([1.0, 0.0, 0.0])).as_matrix()
    return Rotation.from_rotvec(v / np.linalg.norm(v) * np.arctan2(np.linalg.norm(v), c)).as_matrix()


def upright_case(person: Person) -> RealCase:
    """The scene around the person as scanned, Kinect −y turned to world +z."""
    T = make_transform(_rotation_taking(_KINECT_UP, np.array([0.0, 0.0, 1.0])), np.zeros(3))
    scene = transform_points(T, person.scene)
    centre = transform_points(T, np.median(person.points, axis=0)[None])[0]
    keep = np.linalg.norm((scene - centre)[:, :2], axis=1) < SCENE_RADIUS
    capture = _capture(scene[keep], person.scene_colors[keep], T[:3, 3], T, person, "upright")
    return RealCase(
        f"{person.name}/upright", "upright", capture, T, person, transform_points(T, person.points), person.parts
    )


def lying_case(person: Person) -> RealCase:
    """The person's points alone, turned so that the side facing the sensor points up, on a flat mattress.

    The sensor looked at the person's front; after the turn it looks down from above, as a
    headset over a supine patient does. The mattress is a flat grid of points
    :data:`BELOW_OUTLINE` under the person's lowest solid point, minus what the person hides from
    the sensor (a z-buffer from the sensor's origin).
    """
    centre = np.median(person.points, axis=0)
    to_sensor = -centre  # the Kinect sits at its frame's origin
    R = _rotation_taking(to_sensor, np.array([0.0, 0.0, 1.0]))
    # Keep the person's head along +x: turn about z so that the cranial axis lies in x–z.
    head = R @ person.cranial
    yaw = -np.arctan2(head[1], head[0])
    R = Rotation.from_rotvec([0.0, 0.0, yaw]).as_matrix() @ R
    T = make_transform(R, -(R @ centre))
    pts = transform_points(T, person.points)
    sensor = T[:3, 3]
    # Below the lowest solid point (the Kinect's flying pixels at the silhouette spread in depth),
    # by about what remains of a trunk's depth under its outline.
    solid = solid_mask(pts, np.broadcast_to(T[:3, 3], pts.shape))
    top = float(np.percentile(pts[solid, 2], 1)) - BELOW_OUTLINE
    above = pts[:, 2] > top + 0.005  # nothing of the person inside the mattress
    pts = pts[above]
    lo, hi = pts[:, :2].min(axis=0) - 0.35, pts[:, :2].max(axis=0) + 0.35
    gx, gy = np.meshgrid(np.arange(lo[0], hi[0], _MATTRESS_SPACING), np.arange(lo[1], hi[1], _MATTRESS_SPACING))
    mattress = np.column_stack([gx.ravel(), gy.ravel(), np.full(gx.size, top)])
    mattress = mattress[~_hidden_by(pts, mattress, sensor)]
    points = np.vstack([pts, mattress])
    colors = np.vstack([person.colors[above], np.full((len(mattress), 3), 200, np.uint8)])
    capture = _capture(points, colors, sensor, T, person, "lying")
    return RealCase(f"{person.name}/lying", "lying", capture, T, person, pts, person.parts[above])


def _hidden_by(occluder: np.ndarray, points: np.ndarray, sensor: np.ndarray, pixel: float = 0.004) -> np.ndarray:
    """(N,) bool: points behind ``occluder`` as seen from ``sensor`` (angular z-buffer, ``pixel`` rad)."""

    def spherical(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        d = p - sensor
        r = np.linalg.norm(d, axis=1)
        az = np.arctan2(d[:, 1], d[:, 0])
        el = np.arcsin(np.clip(d[:, 2] / r, -1, 1))
        return np.column_stack([np.floor(az / pixel), np.floor(el / pixel)]).astype(np.int64), r

    cells_o, r_o = spherical(occluder)
    cells_p, r_p = spherical(points)
    # Dilate the occluder by one pixel so that the gaps between its samples do not leak.
    near: dict[tuple[int, int], float] = {}
    for (i, j), r in zip(map(tuple, cells_o), r_o):
        for di in (-1, 0, 1):
            for dj in (-1, 0, 1):
                key = (i + di, j + dj)
                if r < near.get(key, np.inf):
                    near[key] = r
    return np.array([near.get((int(i), int(j)), np.inf) < r for (i, j), r in zip(cells_p, r_p)], dtype=bool)


def _capture(points, colors, sensor, T, person: Person, variant: str) -> Capture:
    cloud = PointCloud(
        points=points.astype(np.float32), colors=colors, sensor_origins=np.asarray(sensor, np.float32)[None]
    )
    meta = {
        "real_data": {
            "source": "SegFit EgoBody example (Kinect)",
            "scan": person.scan,
            "person": person.role,
            "variant": variant,
        },
        "T_world_file": T.tolist(),
    }
    return Capture(views=(), pointcloud=cloud, metadata=meta)


VARIANTS: tuple[str, ...] = ("upright", "lying")


def development_persons(scans: list[Path]) -> list[Person]:
    """Every person of the given scans, in scan order."""
    return [person for scan in scans for person in load_persons(scan)]


def make_case(person: Person, variant: str) -> RealCase:
    """The capture of ``person`` in ``variant`` (one of :data:`VARIANTS`)."""
    if variant not in VARIANTS:
        raise RealDataError(f"unknown variant {variant!r}; choose one of {', '.join(VARIANTS)}")
    return upright_case(person) if variant == "upright" else lying_case(person)


def development_cases(data_dir: str | Path, variants: tuple[str, ...] = VARIANTS) -> Iterator[RealCase]:
    """Every development person as a capture of each variant, in scan order."""
    for person in development_persons(development_scans(data_dir)):
        for v in variants:
            yield make_case(person, v)
