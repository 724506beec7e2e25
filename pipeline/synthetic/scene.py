"""The simulated examination room: a patient on an exam bed, a chair or the floor (SIMULATION).

The bed runs along world +x (head end at +x), the floor is z = 0. The mattress
and the pillow are height fields that conform to the body lying on them (the
body sinks a little into the mattress), so the body never penetrates them
beyond the height-field resolution. Per posture (:data:`pipeline.postures.SUPPORTS`):

* lying (supine, lateral, prone): on the flat bed, as before;
* semi-recumbent: the bed's back section is raised to the head-of-bed angle about a
  hinge under the buttocks; each section conforms to the body along its own normal;
* seated: on a chair beside the bed (cushioned seat, backrest, armrests where the arms
  leave room), feet on the floor, facing away from the bed;
* standing: on the floor beside the bed, touching nothing else.

The furniture is fitted to the body, not the body to the furniture: a seat's height is the
patient's lower-leg length, the hinge of the raised back section sits where the trunk and
thighs meet the two sections. Optional clutter (:data:`CLUTTER_ITEMS`) adds a bedside
table, a visitor chair, a monitor stand, a standing bystander (a second body-model
instance, never labelled as the patient) and a blanket over the legs; each is placed
clear of the patient and of the other furniture.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any, cast

import numpy as np
import torch
import trimesh
from scipy.ndimage import maximum_filter, minimum_filter, uniform_filter

from pipeline.body import PART_INDEX, BodyModel, BodyParams, PosedBody
from pipeline.errors import PipgError
from pipeline.postures import SUPPORTS, support_frame
from pipeline.synthetic.headset import view_direction
from pipeline.synthetic.postures import TRUNK_ELEVATION_RANGE_DEG, posture_params
from pipeline.synthetic.subjects import Subject, sample_subject, synthetic_body

# Material ids of the scene's faces.
SKIN, SHORTS, HAIR, SHEET, PILLOW, FRAME, FLOOR, BLANKET, WOOD, METAL, SCREEN, UPHOLSTERY, SCRUBS, OTHER_SKIN = range(
    14
)
MATERIAL_NAMES = (
    "skin",
    "shorts",
    "hair",
    "sheet",
    "pillow",
    "frame",
    "floor",
    "blanket",
    "wood",
    "metal",
    "screen",
    "upholstery",
    "scrubs",
    "other_skin",
)
_ALBEDO = {
    SHORTS: (52, 66, 110),
    HAIR: (58, 42, 30),
    SHEET: (196, 214, 226),
    PILLOW: (236, 236, 230),
    FRAME: (120, 124, 130),
    FLOOR: (150, 140, 125),
    BLANKET: (96, 128, 150),
    WOOD: (150, 112, 78),
    METAL: (172, 174, 178),
    SCREEN: (32, 34, 38),
    UPHOLSTERY: (74, 96, 84),
    SCRUBS: (70, 140, 150),
    OTHER_SKIN: (205, 158, 122),
}

#: What a scene's faces belong to (:attr:`Scene.face_object` indexes this). ``seat`` is the
#: chair a seated patient sits on; the others after ``seat`` are the optional clutter.
OBJECT_NAMES: tuple[str, ...] = ("patient", "bed", "floor", "seat", "table", "chair", "monitor", "person", "blanket")
OBJECT_INDEX = {n: i for i, n in enumerate(OBJECT_NAMES)}
#: Optional clutter: bedside table, visitor chair, monitor stand, a standing bystander, a blanket over the legs.
CLUTTER_ITEMS: tuple[str, ...] = ("table", "chair", "monitor", "person", "blanket")


@dataclass(frozen=True)
class BedConfig:
    """Exam bed geometry in metres."""

    length: float = 2.0
    width: float = 0.9
    mattress_top: float = 0.65
    mattress_thickness: float = 0.12
    sink: float = 0.015  # how far the body sinks into the mattress
    pillow_size: tuple[float, float] = (0.45, 0.6)
    pillow_compression: float = 0.03
    head_margin: float = 0.1  # from the crown of the head to the head end of the mattress
    grid: float = 0.012  # height-field resolution
    back_length: float = 0.8  # the raisable back section, from its hinge (longer when the trunk needs it)


@dataclass(frozen=True)
class ChairConfig:
    """The chair a seated patient sits on (fitted to the patient: seat height = lower-leg length)."""

    seat_width: float = 0.48  # at least; wider for wide hips
    cushion: float = 0.05  # cushion thickness
    sink: float = 0.012  # how far the body sinks into the cushion
    backrest_height: float = 0.5  # above the seat
    armrest_height: float = 0.22  # above the seat
    gap_to_bed: float = 0.3  # between the backrest and the bed's side


@dataclass(frozen=True)
class SceneConfig:
    """What is in the room besides the patient and their support (defaults: as before, nothing).

    Attributes:
        bed: Whether the (empty) bed stands in the room when the patient is off it (seated,
            standing); a patient on the bed always has one.
        clutter: Any of :data:`CLUTTER_ITEMS`.
        trunk_elevation_deg: Range of a semi-recumbent patient's trunk elevation (pelvis to thorax
            above horizontal), drawn per capture; the bed's back section is raised under the back.
        chair: The patient's chair when seated.
        beside_bed: Horizontal gap (m) between the bed's side and a standing or seated patient.
    """

    bed: bool = True
    clutter: tuple[str, ...] = ()
    trunk_elevation_deg: tuple[float, float] = TRUNK_ELEVATION_RANGE_DEG
    chair: ChairConfig = ChairConfig()
    beside_bed: float = 0.3

    def __post_init__(self) -> None:
        unknown = [c for c in self.clutter if c not in CLUTTER_ITEMS]
        if unknown:
            raise PipgError(f"unknown clutter {', '.join(map(repr, unknown))}; choose from {', '.join(CLUTTER_ITEMS)}")
        lo, hi = self.trunk_elevation_deg
        if not (10.0 <= lo <= hi <= 75.0):
            raise PipgError(
                f"trunk elevations must satisfy 10 <= low <= high <= 75 degrees, got {self.trunk_elevation_deg}"
            )

    def to_json(self) -> dict:
        return asdict(self)


@dataclass(frozen=True, eq=False)
class Box:
    """A box primitive of the scene (furniture), for collision and contact checks.

    Attributes:
        object: Name in :data:`OBJECT_NAMES`.
        T_world_box: (4,4) pose of the box centre.
        extents: (3,) side lengths along the box axes.
    """

    object: str
    T_world_box: np.ndarray
    extents: np.ndarray

    def contains(self, points: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """(N,) whether each point lies inside the box grown by ``margin`` (negative: shrunk)."""
        local = (np.asarray(points, float) - self.T_world_box[:3, 3]) @ self.T_world_box[:3, :3]
        return np.all(np.abs(local) <= self.extents / 2 + margin, axis=1)

    def to_json(self) -> dict:
        return {"object": self.object, "T_world_box": self.T_world_box.tolist(), "extents": self.extents.tolist()}


@dataclass(frozen=True, eq=False)
class Scene:
    """Everything the cameras see, as one mesh.

    Attributes:
        mesh: Body, support (mattress, pillow, bed frame; or chair), floor and clutter in W.
        material: (F,) material id per face.
        face_part: (F,) body-part label per face, -1 off the patient's body.
        body: The patient's skin surface in W (ground truth).
        body_params: The ground-truth body parameters (synthetic model, with local changes).
        skin_tone: sRGB skin colour.
        face_object: (F,) index into :data:`OBJECT_NAMES` per face.
        support: What the patient rests on: ``{"type": "bed"|"chair"|"floor", ...}`` with its
            geometry (JSON-ready; ``gt/subject.json`` holds it).
        items: The clutter placed, one JSON-ready dict each (name, centre, size).
        boxes: Box primitives of the furniture (the patient's chair, bedside table...).
        up: (3,) unit vector against gravity (W's +z).
    """

    mesh: trimesh.Trimesh
    material: np.ndarray
    face_part: np.ndarray
    body: PosedBody
    body_params: BodyParams
    skin_tone: tuple[int, int, int]
    face_object: np.ndarray | None = None
    support: dict = field(default_factory=dict)
    items: tuple[dict, ...] = ()
    boxes: tuple[Box, ...] = ()
    up: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 1.0]))

    def albedo(self) -> np.ndarray:
        """(F,3) float albedo in [0, 1] per face."""
        table = np.array([self.skin_tone] + [_ALBEDO[m] for m in range(1, len(MATERIAL_NAMES))], float) / 255.0
        return table[self.material]

    @property
    def torso_center(self) -> np.ndarray:
        return self.body.vertices[self.body.torso_mask].mean(axis=0)

    def object_mask(self, *names: str) -> np.ndarray:
        """(F,) whether each face belongs to one of the named objects."""
        if self.face_object is None:
            return np.zeros(len(self.material), bool)
        return np.isin(self.face_object, [OBJECT_INDEX[n] for n in names])

    def submesh(self, faces: np.ndarray) -> trimesh.Trimesh:
        """The scene's faces selected by the (F,) boolean ``faces`` as one mesh."""
        return _submesh(self.mesh, np.flatnonzero(faces))


def _concatenate(meshes: list[trimesh.Trimesh]) -> trimesh.Trimesh:
    """``trimesh.util.concatenate``, typed: of Trimeshes it returns a Trimesh (its stub says Geometry)."""
    return cast(trimesh.Trimesh, trimesh.util.concatenate(meshes))


def _submesh(mesh: trimesh.Trimesh, faces: np.ndarray) -> trimesh.Trimesh:
    """The faces ``faces`` (indices or a boolean mask) of ``mesh`` as one mesh (``append=True``: never a list)."""
    return cast(trimesh.Trimesh, mesh.submesh([faces], append=True))


def _grid_mesh(xs: np.ndarray, ys: np.ndarray, top: np.ndarray, bottom: float) -> trimesh.Trimesh:
    """A closed slab whose top is the height field ``top`` (len(xs), len(ys)) over a regular grid."""
    nx, ny = len(xs), len(ys)
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    v_top = np.column_stack([X.ravel(), Y.ravel(), top.ravel()])
    idx = np.arange(nx * ny).reshape(nx, ny)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    faces = [np.column_stack([a, b, c]), np.column_stack([a, c, d])]
    # Side walls down to `bottom` along the border.
    border = np.concatenate([idx[:, 0], idx[-1, 1:], idx[-2::-1, -1], idx[0, -2:0:-1]])
    n = len(v_top)
    v_bottom = v_top[border].copy()
    v_bottom[:, 2] = bottom
    ring = np.arange(len(border))
    nxt = np.roll(ring, -1)
    faces += [np.column_stack([border[ring], n + nxt, border[nxt]]), np.column_stack([border[ring], n + ring, n + nxt])]
    return trimesh.Trimesh(np.vstack([v_top, v_bottom]), np.vstack(faces), process=False)


def _underside(body_mesh: trimesh.Trimesh, xs: np.ndarray, ys: np.ndarray, below: float) -> np.ndarray:
    """Lowest body surface height above each grid point (inf where the body is not above it)."""
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    origins = np.column_stack([X.ravel(), Y.ravel(), np.full(X.size, below)])
    dirs = np.tile([0.0, 0.0, 1.0], (len(origins), 1))
    z = np.full(len(origins), np.inf)
    loc, ray, _ = body_mesh.ray.intersects_location(origins, dirs, multiple_hits=False)
    np.minimum.at(z, ray, loc[:, 2])
    return z.reshape(X.shape)


def _splat_min(top: np.ndarray, xs: np.ndarray, ys: np.ndarray, points: np.ndarray | None) -> np.ndarray:
    """``top`` lowered to each point's height at its nearest grid node, so that (after the 3x3 minimum
    filter) no point lies below the surface however small the feature carrying it (a fingertip)."""
    if points is None:
        return top
    i = np.rint((points[:, 0] - xs[0]) / (xs[1] - xs[0])).astype(int)
    j = np.rint((points[:, 1] - ys[0]) / (ys[1] - ys[0])).astype(int)
    inside = (i >= 0) & (i < len(xs)) & (j >= 0) & (j < len(ys))
    out = top.copy()
    np.minimum.at(out, (i[inside], j[inside]), points[inside, 2])
    return out


def _topside(mesh: trimesh.Trimesh, xs: np.ndarray, ys: np.ndarray, above: float = 3.0) -> np.ndarray:
    """Highest surface of ``mesh`` under each grid point (-inf where nothing is below it)."""
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    origins = np.column_stack([X.ravel(), Y.ravel(), np.full(X.size, above)])
    dirs = np.tile([0.0, 0.0, -1.0], (len(origins), 1))
    z = np.full(len(origins), -np.inf)
    loc, ray, _ = mesh.ray.intersects_location(origins, dirs, multiple_hits=False)
    np.maximum.at(z, ray, loc[:, 2])
    return z.reshape(X.shape)


def _clothing(rest: PosedBody) -> np.ndarray:
    """Material per body face (by its rest-pose centroid).

    Shorts over the pelvis and thighs, hair on the back of the skull.
    """
    c = rest.vertices[rest.faces].mean(axis=1)
    lab = rest.part_labels[rest.faces[:, 0]]
    mat = np.full(len(c), SKIN)
    hips = (lab == PART_INDEX["lower_torso"]) & (c[:, 2] < rest.joint("pelvis")[2] + 0.08)
    thighs = np.isin(lab, [PART_INDEX["left_thigh"], PART_INDEX["right_thigh"]]) & (
        c[:, 2] > rest.joint("left_knee")[2] + 0.2
    )
    mat[hips | thighs] = SHORTS
    head = rest.joint("head")
    mat[(lab == PART_INDEX["head"]) & (c[:, 2] > head[2] + 0.05) & (c[:, 1] > head[1] - 0.04)] = HAIR
    return mat


def _scrubs(rest: PosedBody) -> np.ndarray:
    """Material per face of a bystander: scrubs over trunk, upper arms and legs, dark shoes, skin elsewhere."""
    mat = _clothing(rest)
    lab = rest.part_labels[rest.faces[:, 0]]
    dressed = [
        "upper_torso",
        "lower_torso",
        "left_upper_arm",
        "right_upper_arm",
        "left_thigh",
        "right_thigh",
        "left_calf",
        "right_calf",
    ]
    out = np.where(mat == HAIR, HAIR, OTHER_SKIN)
    out[np.isin(lab, [PART_INDEX[p] for p in dressed])] = SCRUBS
    out[np.isin(lab, [PART_INDEX["left_foot"], PART_INDEX["right_foot"]])] = SCREEN
    return out


def _in_frame(points: np.ndarray, origin: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Points in a local frame (columns of ``R`` are its axes in W, ``origin`` its origin)."""
    return (points - origin) @ R


def _box_mesh(center, extents, R: np.ndarray | None = None) -> trimesh.Trimesh:
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    T[:3, 3] = center
    return trimesh.creation.box(extents=np.asarray(extents, float), transform=T)


class _Room:
    """Collects the scene's meshes with their materials, objects and box primitives."""

    def __init__(self) -> None:
        self.meshes: list[trimesh.Trimesh] = []
        self.material: list[np.ndarray] = []
        self.part: list[np.ndarray] = []
        self.object: list[np.ndarray] = []
        self.boxes: list[Box] = []

    def add(self, mesh: trimesh.Trimesh, material: int | np.ndarray, obj: str, part: np.ndarray | None = None) -> None:
        n = len(mesh.faces)
        self.meshes.append(mesh)
        self.material.append(np.broadcast_to(np.asarray(material), (n,)).astype(np.int64))
        self.part.append(np.full(n, -1, np.int64) if part is None else part.astype(np.int64))
        self.object.append(np.full(n, OBJECT_INDEX[obj], np.int64))

    def box(self, obj: str, material: int, center, extents, R: np.ndarray | None = None) -> trimesh.Trimesh:
        mesh = _box_mesh(center, extents, R)
        self.add(mesh, material, obj)
        T = np.eye(4)
        T[:3, :3] = np.eye(3) if R is None else R
        T[:3, 3] = center
        self.boxes.append(Box(obj, T, np.asarray(extents, float)))
        return mesh

    def mesh(self) -> trimesh.Trimesh:
        return _concatenate(self.meshes)


def _pillow(
    bed: BedConfig,
    body_mesh: trimesh.Trimesh,
    head_mesh: trimesh.Trimesh,
    pxs: np.ndarray,
    pys: np.ndarray,
    top: float,
    below: float,
    splat: bool = False,
) -> trimesh.Trimesh:
    """The pillow: a height field over (pxs, pys) at least ``top`` high, squeezed under the head
    (and under every body vertex with ``splat``; see :func:`_splat_min`)."""
    head_under = _underside(head_mesh, pxs, pys, top)
    head_low = float(np.min(head_under))
    nominal = max(0.06, head_low - top + bed.pillow_compression) if np.isfinite(head_low) else 0.1
    pillow_under = _underside(body_mesh, pxs, pys, below)
    pillow_under = _splat_min(pillow_under, pxs, pys, body_mesh.vertices if splat else None)
    pillow_top = minimum_filter(np.minimum(top + nominal, pillow_under), size=3, mode="nearest")
    # Where the body presses down to the mattress, the pillow is squeezed flat (hidden in the mattress).
    pillow_top = np.where(pillow_top < top + 0.01, top - 0.02, pillow_top)
    return _grid_mesh(pxs, pys, pillow_top, top - 0.03)


def _bed_frame(bed: BedConfig, x0: float, x1: float) -> trimesh.Trimesh:
    """The bed's base frame under the mattress from x0 to x1 (foot to head), with four legs."""
    below = bed.mattress_top - bed.mattress_thickness
    half_w = bed.width / 2
    cx, length = (x0 + x1) / 2, x1 - x0
    frame = trimesh.creation.box(extents=(length + 0.06, bed.width + 0.06, 0.08))
    frame.apply_translation((cx, 0, below - 0.04))
    legs = [
        trimesh.creation.box(extents=(0.05, 0.05, below - 0.08)).apply_translation(
            (cx + sx * (length / 2 - 0.05), sy * (half_w - 0.05), (below - 0.08) / 2)
        )
        for sx in (-1, 1)
        for sy in (-1, 1)
    ]
    return _concatenate([frame, *legs])


def _flat_bed(
    room: _Room, bed: BedConfig, body_mesh: trimesh.Trimesh | None, head_mesh: trimesh.Trimesh | None
) -> list[trimesh.Trimesh]:
    """The flat bed centred at the origin: mattress and pillow conforming to the body lying on it,
    if any. Returns the mattress and the pillow."""
    half_l, half_w = bed.length / 2, bed.width / 2
    xs = np.arange(-half_l, half_l + 1e-9, bed.grid)
    ys = np.arange(-half_w, half_w + 1e-9, bed.grid)
    below = bed.mattress_top - bed.mattress_thickness
    px, py = bed.pillow_size
    pxs = np.arange(half_l - 0.02 - px, half_l - 0.02 + 1e-9, bed.grid)
    pys = np.arange(-py / 2, py / 2 + 1e-9, bed.grid)
    if body_mesh is not None:
        assert head_mesh is not None  # the callers pass both meshes or neither
        under = _underside(body_mesh, xs, ys, below)
        mattress_top = minimum_filter(np.minimum(bed.mattress_top, under), size=3, mode="nearest")
        pillow = _pillow(bed, body_mesh, head_mesh, pxs, pys, bed.mattress_top, below)
    else:
        mattress_top = np.full((len(xs), len(ys)), bed.mattress_top)
        pillow = _grid_mesh(pxs, pys, np.full((len(pxs), len(pys)), bed.mattress_top + 0.1), bed.mattress_top - 0.03)
    mattress = _grid_mesh(xs, ys, mattress_top, below)
    room.add(mattress, SHEET, "bed")
    room.add(pillow, PILLOW, "bed")
    room.add(_bed_frame(bed, -half_l, half_l), FRAME, "bed")
    return [mattress, pillow]


def _floor(room: _Room) -> None:
    floor = trimesh.Trimesh([[-4, -4, 0], [4, -4, 0], [4, 4, 0], [-4, 4, 0]], [[0, 1, 2], [0, 2, 3]], process=False)
    room.add(floor, FLOOR, "floor")


def _bed_info(bed: BedConfig, occupied: bool, **extra: object) -> dict:
    half_w = bed.width / 2
    return {
        "present": True,
        "occupied": occupied,
        "length": bed.length,
        "width": bed.width,
        "mattress_top": bed.mattress_top,
        "footprint_xy": [[-bed.length / 2 - 0.03, -half_w - 0.03], [bed.length / 2 + 0.03, half_w + 0.03]],
        **extra,
    }


def _back_angle(points: np.ndarray, guess_deg: float) -> float:
    """Angle (degrees above horizontal, about W's y) of the plane a back rests on: the line in the
    x-z plane touching the trunk's points from behind at two places, buttocks and upper back.

    A shallower plane touches the buttocks only, a steeper one the upper back only; the angle where
    the contact jumps from one to the other is the bitangent's.
    """
    xz = points[:, [0, 2]]
    angles = np.radians(np.arange(guess_deg - 25.0, guess_deg + 25.0, 0.1))
    n = np.column_stack([-np.sin(angles), np.cos(angles)])  # (A,2) plane normals
    u = np.column_stack([np.cos(angles), np.sin(angles)])
    contact = np.argmin(xz @ n.T, axis=0)  # (A,) the touching point per angle
    along = np.einsum("ij,ij->i", xz[contact], u)
    mid = 0.5 * (along.min() + along.max())
    upper = np.flatnonzero(along > mid)
    if len(upper) == 0 or upper[0] == 0:
        return guess_deg
    return float(np.degrees(angles[upper[0]]))


def _raised_bed(
    room: _Room,
    bed: BedConfig,
    skin: np.ndarray,
    head: np.ndarray,
    trunk: np.ndarray,
    faces: np.ndarray,
    guess_deg: float,
) -> tuple[np.ndarray, dict, list[trimesh.Trimesh]]:
    """Place the semi-recumbent body (pelvis at the origin) on a bed whose back section is raised.

    The back section's angle is the one the trunk's back rests on at buttocks and upper back
    (:func:`_back_angle`, near ``guess_deg``). The body's lower envelope then fixes both
    sections: the flat (seat and leg) section touches its lowest point and the back section
    touches it along its own normal; the hinge is where the two planes meet. Both then sink
    ``bed.sink`` into the body's shape.

    Returns:
        The (3,) offset that moves the body into the room, the support description and the
        mattress sections and the pillow.
    """
    angle_deg = _back_angle(skin[trunk], guess_deg)
    a = math.radians(angle_deg)
    ta = math.tan(a)
    u = np.array([math.cos(a), 0.0, math.sin(a)])
    n = np.array([-math.sin(a), 0.0, math.cos(a)])
    R_sec = np.column_stack([u, [0.0, 1.0, 0.0], n])
    z_f = float(skin[:, 2].min())
    c2 = float((skin[:, 2] - skin[:, 0] * ta).min())
    top_f = z_f + bed.sink  # nominal flat top (body frame)
    x_h = (top_f - c2 - bed.sink / math.cos(a)) / ta  # where the nominal back plane meets it
    hinge = np.array([x_h, 0.0, top_f])
    u_crown = float(_in_frame(skin[head], hinge, R_sec)[:, 0].max())
    back_len = max(bed.back_length, u_crown + 0.08)
    flat_len = max(bed.length - back_len, x_h - float(skin[:, 0].min()) + 0.05)
    torso_y = float(skin[:, 1].mean())
    offset = np.array([-bed.length / 2 + flat_len - x_h, -torso_y, bed.mattress_top - top_f])
    skin = skin + offset
    hinge = hinge + offset
    body_mesh = trimesh.Trimesh(skin, faces, process=False)

    half_w = bed.width / 2
    below = bed.mattress_top - bed.mattress_thickness
    x_foot = hinge[0] - flat_len
    # Flat section, reaching under the raised one to close the wedge below the hinge.
    xs = np.arange(x_foot, hinge[0] + bed.mattress_thickness * math.sin(a) + 1e-9, bed.grid)
    ys = np.arange(-half_w, half_w + 1e-9, bed.grid)
    under = _splat_min(_underside(body_mesh, xs, ys, below), xs, ys, skin)
    flat_top = minimum_filter(np.minimum(bed.mattress_top, under), size=3, mode="nearest")
    flat = _grid_mesh(xs, ys, flat_top, below)
    room.add(flat, SHEET, "bed")

    # Back section: the same construction in the section's frame (u up the slope, y, n its normal).
    local = trimesh.Trimesh(_in_frame(skin, hinge, R_sec), faces, process=False)
    us = np.arange(0.0, back_len + 1e-9, bed.grid)
    under = _splat_min(_underside(local, us, ys, -bed.mattress_thickness), us, ys, local.vertices)
    back_top = minimum_filter(np.minimum(0.0, under), size=3, mode="nearest")
    back = _grid_mesh(us, ys, back_top, -bed.mattress_thickness)
    back.vertices = back.vertices @ R_sec.T + hinge
    room.add(back, SHEET, "bed")

    px, py = bed.pillow_size
    pus = np.arange(max(0.0, u_crown + 0.05 - px), min(back_len - 0.02, u_crown + 0.05) + 1e-9, bed.grid)
    pys = np.arange(-py / 2, py / 2 + 1e-9, bed.grid)
    head_local = _submesh(local, np.all(head[faces], axis=1))
    pillow = _pillow(bed, local, head_local, pus, pys, 0.0, -bed.mattress_thickness, splat=True)
    pillow.vertices = pillow.vertices @ R_sec.T + hinge
    room.add(pillow, PILLOW, "bed")

    x_head = hinge[0] + back_len * math.cos(a)
    frame = _bed_frame(bed, x_foot, max(x_head, x_foot + bed.length))
    plate = _box_mesh(
        hinge + R_sec @ [back_len / 2, 0.0, -bed.mattress_thickness - 0.015], (back_len, bed.width, 0.03), R_sec
    )
    room.add(_concatenate([frame, plate]), FRAME, "bed")
    x1 = max(x_head, x_foot + bed.length)
    info = _bed_info(
        bed,
        True,
        head_of_bed_deg=angle_deg,
        hinge=hinge.tolist(),
        back_section_length=back_len,
        back_section_normal=n.tolist(),
        footprint_xy=[[x_foot - 0.03, -half_w - 0.03], [x1 + 0.03, half_w + 0.03]],
    )
    return offset, info, [flat, back, pillow]


def _chair(
    room: _Room, cfg: ChairConfig, q: np.ndarray, labels: np.ndarray, faces: np.ndarray
) -> tuple[dict, list[float]]:
    """Build a chair fitted to a seated body given in its support frame S (x forward, z up, feet at z = 0).

    Everything is built in S; the caller maps it to W. Returns the chair's description (in S)
    and its footprint [x0, y0, x1, y1] in S.
    """

    def parts(*names: str) -> np.ndarray:
        return np.isin(labels, [PART_INDEX[p] for p in names])

    sit = parts("lower_torso", "left_thigh", "right_thigh")
    legs = parts("left_calf", "right_calf", "left_foot", "right_foot")
    seat_low = float(q[sit, 2].min())
    nominal = seat_low + cfg.sink
    front = float(q[legs & (q[:, 2] < seat_low + 0.05), 0].min()) - 0.02  # clear of the calves
    yc = float(q[sit, 1].mean())
    half = max(cfg.seat_width / 2, float(np.abs(q[sit, 1] - yc).max()) + 0.03)
    band = (
        (q[:, 2] > seat_low - 0.01) & (q[:, 2] < nominal + cfg.backrest_height) & (np.abs(q[:, 1] - yc) < half + 0.02)
    )
    back = float(q[band, 0].min()) - 0.003  # the backrest's front face touches the body's most posterior point
    grid = 0.012
    xs = np.arange(back, front + 1e-9, grid)
    ys = np.arange(yc - half, yc + half + 1e-9, grid)
    body_mesh = trimesh.Trimesh(q, faces, process=False)
    under = _splat_min(_underside(body_mesh, xs, ys, 0.0), xs, ys, q)
    top = minimum_filter(np.minimum(nominal, under), size=3, mode="nearest")
    bottom = nominal - cfg.cushion
    if np.any(top < bottom + 0.005):
        raise PipgError("the simulated seated body does not fit its chair (the legs reach under the seat)")
    room.add(_grid_mesh(xs, ys, top, bottom), UPHOLSTERY, "seat")
    depth = front - back
    cx = (front + back) / 2
    room.box("seat", FRAME, (cx, yc, bottom - 0.015), (depth, 2 * half, 0.03))
    leg_h = bottom - 0.03
    for sx in (back + 0.02, front - 0.02):
        for sy in (yc - half + 0.02, yc + half - 0.02):
            room.box("seat", METAL, (sx, sy, leg_h / 2), (0.03, 0.03, leg_h))
    room.box(
        "seat",
        UPHOLSTERY,
        (back - 0.025, yc, bottom + (nominal + cfg.backrest_height - bottom) / 2),
        (0.05, 2 * half, nominal + cfg.backrest_height - bottom),
    )
    arm_top = nominal + cfg.armrest_height
    arms = (q[:, 2] > bottom) & (q[:, 2] < arm_top + 0.03) & (q[:, 0] > back - 0.01) & (q[:, 0] < front + 0.01)
    armrests = []
    for side in (1.0, -1.0):
        reach = float((side * (q[arms, 1] - yc)).max()) if arms.any() else half
        inner = max(half, reach + 0.02)
        if inner - half > 0.12:  # the arm hangs well outside the seat: no armrest on that side
            continue
        y = yc + side * (inner + 0.025)
        room.box("seat", WOOD, (cx, y, arm_top - 0.015), (depth, 0.05, 0.03))
        for sx in (back + 0.03, front - 0.03):
            room.box("seat", METAL, (sx, y, (nominal + arm_top - 0.03) / 2), (0.025, 0.025, arm_top - 0.03 - nominal))
        armrests.append("left" if side > 0 else "right")
    outer = half + (0.05 + 0.12 if armrests else 0.0)
    info = {
        "seat_top": nominal,
        "seat_x": [back, front],
        "seat_y": [yc - half, yc + half],
        "backrest_plane_x": back,
        "backrest_top": nominal + cfg.backrest_height,
        "armrest_top": arm_top if armrests else None,
        "armrests": armrests,
    }
    return info, [back - 0.05, yc - outer, front, yc + outer]


def _bystander(
    rng: np.random.Generator, R_world_support: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
    """A second adult standing (another body-model instance): vertices (feet on the floor, centred
    on their pelvis in x and y), faces, material per face and a description."""
    subject = sample_subject(int(rng.integers(2**31)))
    body = synthetic_body()
    params = body.default_params()
    params.shape, params.local_shape = subject.shape_tensor(body), subject.local_tensor(body)
    rest_params = params.detach()
    params = posture_params(body, params, "standing", rng, R_world_support=R_world_support)
    posed = body.posed(params)
    rest = body.posed(rest_params)
    v = posed.vertices.copy()
    v[:, 2] -= v[:, 2].min() - 0.001
    return v, posed.faces, _scrubs(rest), {"subject_seed": subject.seed, "height_m": subject.height_m}


def _aabb(points: np.ndarray) -> np.ndarray:
    return np.array([points.min(axis=0), points.max(axis=0)])


def _overlap(a: np.ndarray, b: np.ndarray, margin: float) -> bool:
    return bool(np.all(a[0] - margin < b[1]) and np.all(b[0] - margin < a[1]))


class _Placer:
    """Puts clutter where it touches neither the patient nor other furniture, pushing it outward."""

    def __init__(self, patient: np.ndarray, obstacles: list[np.ndarray]) -> None:
        self.patient = patient
        self.obstacles = list(obstacles)

    def free(self, box: np.ndarray, margin: float = 0.03) -> bool:
        if any(_overlap(box, o, margin) for o in self.obstacles):
            return False
        inside = np.all((self.patient > box[0] - margin) & (self.patient < box[1] + margin), axis=1)
        return not inside.any()

    def place(
        self, points: np.ndarray, start: np.ndarray, away: np.ndarray, step: float = 0.05, tries: int = 60
    ) -> np.ndarray | None:
        """The offset (3,) that moves ``points`` (an item built around the origin) to ``start`` or
        further along ``away`` until it is free; None when it never is."""
        away = np.array([away[0], away[1], 0.0]) / max(np.linalg.norm(away[:2]), 1e-9)
        box0 = _aabb(points)
        for k in range(tries):
            t = np.array([start[0], start[1], 0.0]) + k * step * away
            if self.free(box0 + t):
                self.obstacles.append(box0 + t)
                return t
        return None


def _yaw(facing: np.ndarray) -> np.ndarray:
    """Rotation about +z taking +x to the horizontal direction ``facing``."""
    a = math.atan2(facing[1], facing[0])
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _item_boxes(name: str) -> list[tuple[int, tuple, tuple]]:
    """(material, centre, extents) of each box of a clutter item, built facing +x around the origin."""
    if name == "table":  # bedside cabinet with a top, a cup and a box of gloves on it
        return [
            (WOOD, (0.0, 0.0, 0.36), (0.4, 0.42, 0.68)),
            (WOOD, (0.0, 0.0, 0.71), (0.46, 0.5, 0.03)),
            (SCREEN, (0.05, 0.1, 0.77), (0.08, 0.08, 0.1)),
            (PILLOW, (-0.05, -0.08, 0.765), (0.13, 0.24, 0.08)),
        ]
    if name == "chair":  # a plain visitor chair facing +x
        return [
            (WOOD, (0.0, 0.0, 0.45), (0.44, 0.44, 0.04)),
            (WOOD, (-0.2, 0.0, 0.7), (0.04, 0.44, 0.46)),
            *[(METAL, (sx, sy, 0.215), (0.03, 0.03, 0.43)) for sx in (-0.2, 0.2) for sy in (-0.2, 0.2)],
        ]
    if name == "monitor":  # a monitor on a pole on a wheeled base, its screen facing +x
        return [
            (METAL, (0.0, 0.0, 0.03), (0.5, 0.5, 0.06)),
            (METAL, (0.0, 0.0, 0.75), (0.04, 0.04, 1.4)),
            (SCREEN, (0.04, 0.0, 1.5), (0.06, 0.48, 0.34)),
        ]
    raise ValueError(name)


def _clutter(
    room: _Room,
    clutter: tuple[str, ...],
    placer: _Placer,
    centre: np.ndarray,
    toward_camera: np.ndarray,
    on_bed: bool,
    bed: BedConfig | None,
    rng: np.random.Generator,
) -> list[dict]:
    """Place the furniture items of ``clutter`` around the patient (``centre``: torso centre).

    On the bed, the table, monitor and bystander stand across the bed from the cameras and the
    visitor chair on the cameras' side toward the foot end; off the bed they stand beside the
    patient. Every item faces the patient.
    """
    a = np.array([toward_camera[0], toward_camera[1], 0.0])
    a /= np.linalg.norm(a)
    lat = np.cross([0.0, 0.0, 1.0], a)
    if on_bed and lat[0] > 0:  # along the bed, +lat toward the foot end
        lat = -lat
    c = np.array([centre[0], centre[1], 0.0])
    if on_bed:
        assert bed is not None  # the caller passes the bed the patient lies on
        # Start at the bed's edge and move outward until clear.
        edge = bed.width / 2 + 0.03
        spots = {
            "table": (c - a * (edge + 0.25) - lat * 0.3, -a, a),
            "monitor": (c - a * (edge + 0.3) - lat * 0.95, -a, a),
            "person": (c - a * (edge + 0.2) + lat * 0.4, -a, a),
            "chair": (c + a * (edge + 0.3) + lat * 0.85, a, -a),
        }
    else:
        # Beside the patient, level with them (the cameras stand in front, the bed behind).
        spots = {
            "table": (c - lat * 0.65, -lat, lat),
            "monitor": (c + lat * 0.7, lat, -lat),
            "person": (c + lat * 1.25, lat, -lat),
            "chair": (c - lat * 0.7 + a * 0.7, -lat, lat),
        }
    items = []
    for name in ("table", "monitor", "person", "chair"):
        if name not in clutter:
            continue
        start, away, facing = spots[name]
        R = _yaw(facing)
        if name == "person":
            v, faces, material, desc = _bystander(rng, support_frame(facing, np.array([0.0, 0.0, 1.0])))
            v = v - np.array([v[:, 0].mean(), v[:, 1].mean(), 0.0])
            t = placer.place(v, start, away)
            if t is None:
                continue
            room.add(trimesh.Trimesh(v + t, faces, process=False), material, "person")
            items.append({"item": "person", "center": (t + [0, 0, float(v[:, 2].max()) / 2]).tolist(), **desc})
            continue
        boxes = _item_boxes(name)
        corners = np.concatenate(
            [(trimesh.creation.box(extents=e).vertices + np.asarray(p)) @ R.T for _, p, e in boxes]
        )
        t = placer.place(corners, start, away)
        if t is None:
            continue
        for mat, p, e in boxes:
            room.box(name, mat, R @ np.asarray(p, float) + t, e, R)
        box = _aabb(corners + t)
        items.append({"item": name, "center": box.mean(0).tolist(), "aabb": box.tolist()})
    return items


def _blanket(room: _Room, bed: BedConfig, covered: trimesh.Trimesh, x0: float, x1: float) -> dict:
    """A blanket over the bed from its foot end (x0) to x1, draped over whatever ``covered`` holds
    (body, mattress, pillow) and hanging a little over the bed's sides and foot."""
    g = 0.015
    half_w = bed.width / 2 + 0.04
    xs = np.arange(x0 - 0.04, x1 + 1e-9, g)
    ys = np.arange(-half_w, half_w + 1e-9, g)
    under = _topside(covered, xs, ys)
    under = np.where(np.isfinite(under), under, bed.mattress_top)
    thickness = 0.006
    drape = uniform_filter(maximum_filter(under, size=7, mode="nearest"), size=5, mode="nearest")
    top = np.maximum(drape, under) + thickness
    top[:, [0, -1]] = bed.mattress_top + thickness  # over the mattress's long edges ...
    top[0, :] = bed.mattress_top + thickness  # ... and its foot end, from where it hangs down
    room.add(_grid_mesh(xs, ys, top, bed.mattress_top - bed.mattress_thickness - 0.06), BLANKET, "blanket")
    return {"item": "blanket", "x_range": [float(xs[0]), float(xs[-1])], "width": 2 * half_w}


def build_scene(
    body: BodyModel,
    params: BodyParams,
    subject: Subject,
    bed: BedConfig = BedConfig(),
    *,
    posture: str = "supine",
    scene: SceneConfig = SceneConfig(),
    trunk_elevation_deg: float | None = None,
    toward_camera: np.ndarray | None = None,
    rng: np.random.Generator | None = None,
) -> Scene:
    """Rest the posed body (pelvis at the origin) on its support and assemble the room.

    Args:
        body: The synthetic body model.
        params: Posed parameters, oriented in W (on the bed: along +x; seated or standing: facing
            away from the bed, −y).
        subject: The patient (soft-tissue offset, skin tone).
        bed: Bed geometry.
        posture: Which support the body rests on follows from it (:data:`pipeline.postures.SUPPORTS`).
        scene: Off-bed bed, clutter.
        trunk_elevation_deg: Semi-recumbent only: the trunk's elevation the body was posed at
            (recorded; the back section's angle follows from the body's back).
        toward_camera: (3,) horizontal direction from the patient toward where the cameras stand
            (clutter goes elsewhere); default the patient's front.
        rng: Random source of the clutter (a bystander's shape and pose).
    """
    support = SUPPORTS[posture]
    rest_params = params.detach()
    rest_params.pose = torch.zeros_like(rest_params.pose)
    rest_params.global_orient = torch.zeros_like(rest_params.global_orient)
    rest = body.posed(rest_params)
    posed = body.posed(params)

    # Soft tissue / clothing: a smooth offset along the normals, moving with the body.
    normals = trimesh.Trimesh(posed.vertices, posed.faces, process=False).vertex_normals
    skin = posed.vertices + normals * subject.tissue_offset(rest.vertices)[:, None]
    head = posed.part_mask("head") | posed.part_mask("neck")
    torso = posed.torso_mask
    room = _Room()
    obstacles: list[np.ndarray] = []
    bed_tops: list[trimesh.Trimesh]
    support_info: dict[str, Any]  # JSON-ready (Scene.support)
    flat = support == "bed" and posture != "semi_recumbent"

    if flat:
        # Place it: crown near the head end, torso centred across the bed, resting on the mattress.
        offset = np.array(
            [
                bed.length / 2 - bed.head_margin - skin[posed.part_mask("head"), 0].max(),
                -skin[torso, 1].mean(),
                bed.mattress_top - bed.sink - skin[~head, 2].min(),
            ]
        )
        skin = skin + offset
        body_mesh = trimesh.Trimesh(skin, posed.faces, process=False)
        head_mesh = _submesh(body_mesh, np.all(head[posed.faces], axis=1))
        room.add(body_mesh, _clothing(rest), "patient", posed.part_labels[posed.faces[:, 0]])
        bed_tops = _flat_bed(room, bed, body_mesh, head_mesh)
        support_info = {"type": "bed", "bed": _bed_info(bed, True, head_of_bed_deg=0.0)}
    elif support == "bed":
        d = posed.joint("thorax") - posed.joint("pelvis")
        elevation = math.degrees(math.atan2(d[2], math.hypot(d[0], d[1])))
        room.add(
            trimesh.Trimesh(skin, posed.faces, process=False),
            _clothing(rest),
            "patient",
            posed.part_labels[posed.faces[:, 0]],
        )
        offset, bed_info, bed_tops = _raised_bed(room, bed, skin, head, torso, posed.faces, elevation)
        bed_info["trunk_elevation_deg"] = elevation if trunk_elevation_deg is None else float(trunk_elevation_deg)
        skin = skin + offset
        room.meshes[0] = trimesh.Trimesh(skin, posed.faces, process=False)
        support_info = {"type": "bed", "bed": bed_info}
    else:
        # Off the bed: beside its −y side, facing away from it (the params face −y). The chair is
        # built in the support frame S (x forward = −y of W, y = +x of W, z up), then moved into W.
        R_ws = support_frame(np.array([0.0, -1.0, 0.0]), np.array([0.0, 0.0, 1.0]))
        q = skin @ R_ws
        lift = 0.001 - float(q[:, 2].min())  # feet on the floor
        q[:, 2] += lift
        seat = _Room()
        if support == "chair":
            chair_info, (rear, by0, _, by1) = _chair(seat, scene.chair, q, posed.part_labels, posed.faces)
        else:
            rear, by0, by1 = float(q[:, 0].min()), float(q[:, 1].min()), float(q[:, 1].max())
        # The rear (smallest S x) stands scene.beside_bed in front of the bed's side.
        t = np.array([0.25 - (by0 + by1) / 2, -(bed.width / 2 + 0.03) - scene.beside_bed + rear, 0.0])
        offset = t + np.array([0.0, 0.0, lift])  # S's z is W's: a pure translation of the body
        skin = skin + offset
        room.add(
            trimesh.Trimesh(skin, posed.faces, process=False),
            _clothing(rest),
            "patient",
            posed.part_labels[posed.faces[:, 0]],
        )
        if support == "chair":
            for m, mat, part, obj in zip(seat.meshes, seat.material, seat.part, seat.object):
                m.vertices = m.vertices @ R_ws.T + t
                room.meshes.append(m)
                room.material.append(mat)
                room.part.append(part)
                room.object.append(obj)
            for b in seat.boxes:
                T = b.T_world_box.copy()
                T[:3, :3] = R_ws @ T[:3, :3]
                T[:3, 3] = R_ws @ T[:3, 3] + t
                room.boxes.append(Box(b.object, T, b.extents))
            obstacles.append(_aabb(np.concatenate([m.vertices for m in seat.meshes])))
            xy = lambda sx, sy: (R_ws @ [sx, sy, 0.0] + t)[:2].tolist()  # noqa: E731
            support_info = {
                "type": "chair",
                "seat_top": chair_info["seat_top"],
                "seat_corners_xy": [
                    xy(chair_info["seat_x"][i], chair_info["seat_y"][j]) for i in (0, 1) for j in (0, 1)
                ],
                "backrest_point": (R_ws @ [chair_info["backrest_plane_x"], 0.0, chair_info["seat_top"]] + t).tolist(),
                "backrest_normal": R_ws[:, 0].tolist(),
                "backrest_top": chair_info["backrest_top"],
                "armrests": chair_info["armrests"],
                "armrest_top": chair_info["armrest_top"],
            }
        else:
            support_info = {"type": "floor", "floor_z": 0.0}
        bed_tops = []
        if scene.bed:
            bed_tops = _flat_bed(room, bed, None, None)
            support_info["bed"] = _bed_info(bed, False)
        else:
            support_info["bed"] = {"present": False}
    _floor(room)

    joints = posed.joints + offset
    world_params = params.detach()
    world_params.translation = params.translation + torch.as_tensor(offset, dtype=params.translation.dtype)
    gt = PosedBody(
        vertices=skin,
        faces=posed.faces,
        part_labels=posed.part_labels,
        joints=joints,
        model_name=posed.model_name,
        shape=posed.shape,
    )

    items: list[dict] = []
    if scene.clutter:
        rng = np.random.default_rng(0) if rng is None else rng
        if support_info["bed"].get("present"):
            (x0, y0), (x1, y1) = support_info["bed"]["footprint_xy"]
            obstacles.append(np.array([[x0, y0, 0.0], [x1, y1, bed.mattress_top + 0.25]]))
        if toward_camera is None:
            toward_camera = view_direction(world_params.R_world_body()[0].double().numpy(), support == "bed")
        placer = _Placer(skin, obstacles)
        items = _clutter(
            room,
            scene.clutter,
            placer,
            gt.vertices[gt.torso_mask].mean(axis=0),
            np.asarray(toward_camera, float),
            support == "bed",
            bed,
            rng,
        )
        if "blanket" in scene.clutter and support == "bed":
            knee_x = float((gt.joint("left_knee")[0] + gt.joint("right_knee")[0]) / 2)
            x1 = min(knee_x + 0.22, float(gt.joint("pelvis")[0]) - 0.1)
            if posture == "semi_recumbent":
                x1 = min(x1, support_info["bed"]["hinge"][0] - 0.05)
            covered = _concatenate([room.meshes[0], *bed_tops])
            x0 = float(support_info["bed"]["footprint_xy"][0][0]) + 0.03
            items.append(_blanket(room, bed, covered, x0, x1))

    return Scene(
        mesh=room.mesh(),
        material=np.concatenate(room.material),
        face_part=np.concatenate(room.part),
        body=gt,
        body_params=world_params,
        skin_tone=subject.skin_tone,
        face_object=np.concatenate(room.object),
        support=support_info,
        items=tuple(items),
        boxes=tuple(room.boxes),
    )
