"""Faces in a coloured cloud: which way the patient's head looks, from the sensor's own colours.

Seen from one side by a depth sensor, a body's front and back differ in shape by little more
than the sensor's noise: on real scans a fit turned back to front explains the surface as well
as the right one. A face is unmistakable in colour, though. Splatting the coloured points seen
from a sensor origin into an image recreates (part of) what that sensor saw, and OpenCV's
bundled Haar cascade finds frontal faces in it. Each finding is a :class:`FaceSighting`: where
the face is (W), looking toward the sensor. A body fit whose head is there but looks away from
the sensor is back to front.

Frontal faces only: OpenCV's profile cascade also finds profiles (and which way they look, from
the image and its mirror), and on upright views of the development scans those agreed with the
truth; but in the turned views a lying patient needs, profiles were found along the neck and
the chin, and steering the search by them made five good real fits bad.

The splatting is hand-written: a z-ordered point splat into a colour and an index image is a
few array operations, and no library at hand renders points into an image that remembers which
point each pixel came from (which a sighting needs for its position).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import cv2
import numpy as np

from pipeline.body import BodyModel
from pipeline.registration.visibility import DepthView

PIXEL = 0.004  # m, image pixel size at the patient's distance: a face spans 30–60 pixels
FACE_SIZE = (0.08, 0.32)  # m, the side of a cascade's face box that can be a person's face
MAX_ORIGINS = 2  # sensor origins rendered (those that saw most of the patient): each costs ~0.1–0.3 s
MIN_POINTS = 8  # observed points inside a face box's centre for a sighting
NEAR_HEAD = 0.25  # m, a sighting this close to a fit's head is about that head
CLEAR = 0.3  # cosine: a sighting disagrees with a head whose face looks this far past 90° away


@dataclass(frozen=True, eq=False)
class FaceSighting:
    """A face found in the colours of the points one sensor saw.

    Attributes:
        position: (3,) the face's centre in W (median of the observed points it covers).
        looks: (3,) unit direction the face looks in W: toward the sensor.
        origin: (3,) the sensor origin it was seen from.
    """

    position: np.ndarray
    looks: np.ndarray
    origin: np.ndarray


def _cascade(name: str) -> cv2.CascadeClassifier:
    path = cv2.data.haarcascades + name  # type: ignore[attr-defined]  # cv2.data ships with opencv-python
    cascade = cv2.CascadeClassifier(path)
    if cascade.empty():
        raise RuntimeError(f"OpenCV's bundled cascade {path} could not be loaded")
    return cascade


@functools.cache
def _frontal_cascade() -> cv2.CascadeClassifier:
    return _cascade("haarcascade_frontalface_default.xml")


def splat(view: DepthView, points: np.ndarray, colors: np.ndarray, radius: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Render coloured points into ``view``: nearer points drawn over farther ones.

    Args:
        view: The pinhole view.
        points: (N,3) in W, with (N,3) uint8 RGB ``colors``.
        radius: Each point covers a (2r+1)² square of pixels (fills the gaps between samples).

    Returns:
        (size,size,3) uint8 RGB image (black where nothing) and (size,size) index of the point
        drawn at each pixel's own position (−1 where none).
    """
    pix, depth = view.project(points)
    ok = np.flatnonzero(pix[:, 0] >= 0)
    order = ok[np.argsort(-depth[ok])]  # far first, so that near points overwrite them
    image = np.zeros((view.size, view.size, 3), np.uint8)
    index = np.full((view.size, view.size), -1, np.int64)
    rows, cols = pix[order, 0], pix[order, 1]
    for dr in range(-radius, radius + 1):
        for dc in range(-radius, radius + 1):
            r, c = np.clip(rows + dr, 0, view.size - 1), np.clip(cols + dc, 0, view.size - 1)
            image[r, c] = colors[order]
    index[rows, cols] = order
    return image, index


def _rolled(view: DepthView, quarter_turns: int) -> DepthView:
    """``view`` rolled about its optical axis by 90° steps: the cascade finds upright faces only."""
    x, y, forward = view.rows
    for _ in range(quarter_turns % 4):
        x, y = y, -x
    return DepthView(view.origin, np.stack([x, y, forward]), view.focal, view.half)


def find_faces(points: np.ndarray, colors: np.ndarray, origins: np.ndarray) -> list[FaceSighting]:
    """Faces in the colours of a patient's points, per sensor origin (see the module docstring).

    Args:
        points: (N,3) the patient's points in W (the colours of the rest of the room only add
            false findings).
        colors: (N,3) uint8 RGB.
        origins: (N,3) each point's sensor origin.

    Returns:
        Every sighting, from at most :data:`MAX_ORIGINS` origins (those with most points); empty
        for a cloud without faces or without colour.
    """
    if len(points) == 0:
        return []
    # One OpenCV thread: its pool's workers keep spinning after a parallel detection and slowed the
    # registration's torch and numpy work that follows by 15–25 % on two cores.
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        return _find_faces(points, colors, origins)
    finally:
        cv2.setNumThreads(threads)


def _find_faces(points: np.ndarray, colors: np.ndarray, origins: np.ndarray) -> list[FaceSighting]:
    cascade = _frontal_cascade()
    keys, which, counts = np.unique(np.round(origins, 3), axis=0, return_inverse=True, return_counts=True)
    which = which.reshape(-1)
    out: list[FaceSighting] = []
    for k in np.argsort(-counts)[:MAX_ORIGINS]:
        sel = np.flatnonzero(which == k)
        pts, origin = points[sel], keys[k].astype(np.float64)
        centre = pts.mean(axis=0)
        dist = float(np.linalg.norm(centre - origin))
        if dist < 0.3:
            continue
        reach = float(np.max(np.linalg.norm(pts - centre, axis=1)))
        focal = dist / PIXEL
        half = int(np.ceil(focal * min(reach, 1.3) / dist)) + 8
        base = DepthView(origin, DepthView.looking_at(origin, centre).rows, focal, half)
        for turns in range(4):
            view = _rolled(base, turns)
            image, index = splat(view, pts, colors[sel])
            # The cascade scans the drawn part only (a lying patient fills a band of the image).
            rows, cols = np.nonzero(index >= 0)
            if len(rows) == 0:
                continue
            r0, c0 = max(rows.min() - 16, 0), max(cols.min() - 16, 0)
            r1, c1 = rows.max() + 17, cols.max() + 17
            gray = cv2.cvtColor(image[r0:r1, c0:c1], cv2.COLOR_RGB2GRAY)
            for x, y, w, h in _detect(cascade, gray):
                sighting = _sighting((x + c0, y + r0, w, h), view, index, pts)
                if sighting is not None:
                    out.append(sighting)
    return out


def _detect(cascade: cv2.CascadeClassifier, gray: np.ndarray) -> list[tuple[int, int, int, int]]:
    # Only box sizes a face can have at about the patient's distance (the pyramid is most of the cost).
    small, large = int(0.7 * FACE_SIZE[0] / PIXEL), int(1.3 * FACE_SIZE[1] / PIXEL)
    boxes = cascade.detectMultiScale(gray, 1.05, 4, minSize=(small, small), maxSize=(large, large))
    return [tuple(int(v) for v in b) for b in boxes]  # type: ignore[misc]


def _sighting(
    box: tuple[int, int, int, int], view: DepthView, index: np.ndarray, pts: np.ndarray
) -> FaceSighting | None:
    """The sighting of one cascade box, or None when too few points back it or its size is no face's."""
    x, y, w, h = box
    centre = index[y + h // 4 : y + 3 * h // 4, x + w // 4 : x + 3 * w // 4]
    ids = centre[centre >= 0]
    if len(ids) < MIN_POINTS:
        return None
    position = np.median(pts[ids], axis=0)
    size = w * float(np.linalg.norm(position - view.origin)) / view.focal
    if not FACE_SIZE[0] <= size <= FACE_SIZE[1]:
        return None
    looks = view.origin - position
    return FaceSighting(position, looks / np.linalg.norm(looks), view.origin.copy())


@dataclass(frozen=True)
class HeadLandmarks:
    """The vertices that say where a body model's head is and which way its face looks.

    Attributes:
        head: (H,) indices of the head's vertices.
        nose: Index of the head's most anterior vertex in the rest pose (the nose tip).
    """

    head: np.ndarray
    nose: int

    @staticmethod
    def of(body: BodyModel) -> HeadLandmarks:
        rest = body.posed(body.default_params()).vertices  # in B: +y posterior
        head = np.flatnonzero(body.part_mask("head"))
        return HeadLandmarks(head, int(head[np.argmin(rest[head, 1])]))

    def face(self, vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(3,) the head's centre and (3,) the unit direction its face looks, for posed ``vertices``."""
        centre = vertices[self.head].mean(axis=0)
        looks = vertices[self.nose] - centre
        return centre, looks / np.linalg.norm(looks)


@dataclass(frozen=True)
class FaceAgreement:
    """How a fitted head agrees with the faces seen.

    Attributes:
        seen: Sightings in all.
        near: Sightings within :data:`NEAR_HEAD` of the head.
        disagreeing: Of those, the ones looking clearly away from the head's face (past 90° by a
            margin, :data:`CLEAR`: a face seen from the side says little about the facing).
    """

    seen: int
    near: int
    disagreeing: int

    @property
    def share(self) -> float:
        """Share of the nearby sightings that disagree (0 without any)."""
        return self.disagreeing / self.near if self.near else 0.0

    @property
    def penalty(self) -> float:
        """What the faces say against the body, in [0, 1]: the share of nearby sightings that disagree;
        one half where faces were seen but none near its head (a head elsewhere than every face seen
        is no better than one facing away from it half the time: a cascade also finds faces in
        shirts and hands, so an unexplained sighting cannot count fully); 0 without sightings."""
        if self.near:
            return self.share
        return 0.5 if self.seen else 0.0


def face_agreement(sightings: list[FaceSighting], landmarks: HeadLandmarks, vertices: np.ndarray) -> FaceAgreement:
    """Whether a body (posed ``vertices``) looks the way the faces near its head were seen looking."""
    if not sightings:
        return FaceAgreement(0, 0, 0)
    centre, looks = landmarks.face(vertices)
    near = [s for s in sightings if np.linalg.norm(s.position - centre) <= NEAR_HEAD]
    return FaceAgreement(len(sightings), len(near), sum(1 for s in near if float(s.looks @ looks) < -CLEAR))


__all__ = [
    "FaceAgreement",
    "FaceSighting",
    "HeadLandmarks",
    "face_agreement",
    "find_faces",
    "splat",
]
