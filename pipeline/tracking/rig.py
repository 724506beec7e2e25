"""The probe's marker rig: a cube of ArUco markers behind the transducer (docs/tracking.md).

The rig is what the headset's first-person camera sees of the probe. Its geometry is fixed in the
probe frame P (docs/conventions.md: origin at the centre of the transducer face, +z the beam, +y the
orientation marker), so that a detected marker gives ``T_camera_probe`` directly.

The default rig (:data:`DEFAULT_RIG`): a 40 mm cube standing on a corner on the probe's axis, that corner
80 mm behind the face (a 6 cm transducer body, then a 20 mm stem), each face carrying one 30 mm marker of
OpenCV's ``DICT_4X4_50`` (ids 0-5). Each marker's corners are stored in P in OpenCV's order (top-left,
top-right, bottom-right, bottom-left, as the marker image is printed).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from pipeline.errors import PipgError


class TrackingError(PipgError, ValueError):
    """A rig, image or camera that tracking cannot use (the message says why)."""


@dataclass(frozen=True)
class RigFace:
    """One marker on the rig.

    Attributes:
        marker_id: The ArUco id printed on this face.
        centre: (3,) the marker's centre in P (m).
        normal: (3,) the face's outward normal in P.
        up: (3,) the direction in P from the marker's bottom edge to its top edge (as printed).
    """

    marker_id: int
    centre: tuple[float, float, float]
    normal: tuple[float, float, float]
    up: tuple[float, float, float]


@dataclass(frozen=True)
class MarkerRig:
    """A set of square ArUco markers fixed on the probe, in P.

    Attributes:
        dictionary: OpenCV's predefined dictionary name (``cv2.aruco.<name>``).
        marker_size: Side of each marker's black square (m).
        face_size: Side of each face of the carrier (m): the white margin around a marker is
            ``(face_size - marker_size) / 2``.
        faces: The markers.
    """

    dictionary: str
    marker_size: float
    face_size: float
    faces: tuple[RigFace, ...] = field(default_factory=tuple)

    def __post_init__(self) -> None:
        if not 0 < self.marker_size <= self.face_size:
            raise TrackingError(f"marker size {self.marker_size} must be positive and fit its face {self.face_size}")
        ids = [f.marker_id for f in self.faces]
        if len(set(ids)) != len(ids) or not ids:
            raise TrackingError(f"a rig needs markers with distinct ids, got {ids}")
        for f in self.faces:
            n, u = np.asarray(f.normal, float), np.asarray(f.up, float)
            if abs(np.linalg.norm(n) - 1) > 1e-9 or abs(np.linalg.norm(u) - 1) > 1e-9 or abs(n @ u) > 1e-9:
                raise TrackingError(f"marker {f.marker_id}: normal and up must be orthogonal unit vectors")

    @cached_property
    def ids(self) -> tuple[int, ...]:
        return tuple(f.marker_id for f in self.faces)

    def face(self, marker_id: int) -> RigFace:
        for f in self.faces:
            if f.marker_id == marker_id:
                return f
        raise KeyError(f"marker {marker_id} is not on this rig (ids {self.ids})")

    def corners(self, marker_id: int, size: float | None = None) -> np.ndarray:
        """(4,3) the corners in P of a marker's square of side ``size`` (default the marker's), in OpenCV's
        order: top-left, top-right, bottom-right, bottom-left, seen from outside the face."""
        f = self.face(marker_id)
        c, n, up = (np.asarray(v, float) for v in (f.centre, f.normal, f.up))
        right = np.cross(up, n)  # seen from outside (looking along -n), x right and y up
        h = 0.5 * (self.marker_size if size is None else size)
        return np.array([c + h * (-right + up), c + h * (right + up), c + h * (right - up), c + h * (-right - up)])


def cube_rig(
    side: float = 0.040,
    marker_size: float = 0.030,
    stem: float = 0.080,
    first_id: int = 0,
    dictionary: str = "DICT_4X4_50",
) -> MarkerRig:
    """A cube of six markers behind the probe, standing on a corner: its body diagonal lies on the probe's
    axis, one corner touching the stem ``stem`` metres behind the transducer face, so that from behind
    the probe (where a headset sees it, the beam pointing away) three faces are in view, and at least
    two from almost anywhere.

    Face ``first_id + i`` has the outward normal ``R @ axis_i`` for the cube's axes ``+x, -x, +y, -y,
    +z, -z`` (``R`` turns the diagonal (1, 1, 1) onto the probe's -z, the back); a marker's "up" is the
    cube's next axis (``R @ y`` on the x faces, ``R @ z`` on the y faces, ``R @ x`` on the z faces), so
    that every marker sits square on its face.
    """
    back = np.array([0.0, 0.0, -1.0])
    diagonal = np.ones(3) / np.sqrt(3.0)
    axis = np.cross(diagonal, back)
    angle = np.arccos(np.clip(diagonal @ back, -1.0, 1.0))
    R = _axis_angle(axis / np.linalg.norm(axis), angle)
    centre = (stem + side * np.sqrt(3.0) / 2) * back
    faces = []
    for i, (axis_index, sign) in enumerate([(0, 1), (0, -1), (1, 1), (1, -1), (2, 1), (2, -1)]):
        n = sign * R[:, axis_index]
        up = R[:, (axis_index + 1) % 3]  # along one of the cube's edges, so that the marker is square to its face
        faces.append(
            RigFace(
                first_id + i,
                tuple(float(x) for x in centre + side / 2 * n),  # type: ignore[arg-type]
                tuple(float(x) for x in n),  # type: ignore[arg-type]
                tuple(float(x) for x in up),  # type: ignore[arg-type]
            )
        )
    return MarkerRig(dictionary=dictionary, marker_size=marker_size, face_size=side, faces=tuple(faces))


def _axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    """(3,3) the rotation by ``angle`` about the unit ``axis`` (Rodrigues' formula)."""
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * (k @ k)


#: The documented rig (docs/tracking.md): print it with ``python -m pipeline.tracking rig``.
DEFAULT_RIG = cube_rig()
