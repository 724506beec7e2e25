"""The probe's pose in one first-person frame: ArUco markers of the rig, then a perspective-n-point fit.

OpenCV does both halves (``cv2.aruco.ArucoDetector`` with sub-pixel corners, ``cv2.solvePnP``); what is
ours is the rig's geometry and the choice between the poses one square allows:

- one marker seen: IPPE for a square (``SOLVEPNP_IPPE_SQUARE``) gives the two poses a planar square
  allows; the one nearer the caller's prior (the filter's prediction) is kept, else the one that
  reprojects better;
- two or more (not coplanar: different faces of the cube): one pose from all their corners,
  Levenberg-Marquardt from each of the largest marker's two IPPE poses; the better is kept.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from pipeline.geometry import invert_transform, make_transform, rotation_angle
from pipeline.tracking.rig import DEFAULT_RIG, MarkerRig, TrackingError


@dataclass(frozen=True)
class RigObservation:
    """The rig seen in one frame.

    Attributes:
        T_camera_probe: (4,4) P to C (metres).
        marker_ids: The rig's markers found, in the order detected.
        reprojection_px: RMS distance (pixels) between the found corners and the pose's projection of them.
        confidence: In [0, 1]: ``min(1, markers / 2) * exp(-reprojection_px / 2)``; a single marker, whose
            pose a square leaves two-fold ambiguous, reads at most 0.5.
    """

    T_camera_probe: np.ndarray
    marker_ids: tuple[int, ...]
    reprojection_px: float
    confidence: float


def _square(size: float) -> np.ndarray:
    """(4,3) a square's corners in its own frame, as ``SOLVEPNP_IPPE_SQUARE`` wants them."""
    h = size / 2
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


def _transform(rvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
    return make_transform(cv2.Rodrigues(np.asarray(rvec, float))[0], np.asarray(tvec, float).reshape(3))


def detector_parameters() -> cv2.aruco.DetectorParameters:
    """OpenCV's marker-detection settings for the rig."""
    params = cv2.aruco.DetectorParameters()
    # Sub-pixel corners in a small window: a marker's corner lies a few pixels from its face's edge, and
    # a larger window reaching the neighbouring face's border pulls it off (measured on drawn frames:
    # median corner error 0.37 px with a 2 px window, 1.0 px with OpenCV's default 5 px).
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    params.cornerRefinementWinSize = 2
    params.relativeCornerRefinmentWinSize = 1.0  # (OpenCV's spelling) let the 2 px window stand
    params.perspectiveRemovePixelPerCell = 8  # read the bits of small, foreshortened markers
    return params


class RigDetector:
    """Finds the rig in images and fits the probe's pose.

    Args:
        rig: The probe's marker rig.

    Raises:
        TrackingError: the rig names a dictionary OpenCV does not have.
    """

    def __init__(self, rig: MarkerRig = DEFAULT_RIG):
        self.rig = rig
        name = getattr(cv2.aruco, rig.dictionary, None)
        if name is None:
            raise TrackingError(f"OpenCV has no ArUco dictionary {rig.dictionary!r}")
        self._detector = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(name), detector_parameters())
        # Each marker's own frame (x right, y up, z out of the face) in P: IPPE poses a marker in it.
        self._probe_from_marker: dict[int, np.ndarray] = {}
        for f in rig.faces:
            n, up = np.asarray(f.normal, float), np.asarray(f.up, float)
            R = np.column_stack([np.cross(up, n), up, n])
            self._probe_from_marker[f.marker_id] = make_transform(R, np.asarray(f.centre, float))

    def detect(
        self,
        image: np.ndarray,
        K: np.ndarray,
        dist: np.ndarray | None = None,
        prior: np.ndarray | None = None,
    ) -> RigObservation | None:
        """The probe's pose in one image, or None when no marker of the rig is found.

        Args:
            image: (H,W,3) uint8 RGB or (H,W) grey.
            K: (3,3) the camera's pinhole matrix for this image.
            dist: OpenCV distortion coefficients (None: an undistorted image).
            prior: (4,4) an expected ``T_camera_probe`` (e.g. the filter's prediction), which settles a
                single marker's two-fold ambiguity.
        """
        image = np.asarray(image)
        if image.ndim == 3:
            grey = cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2GRAY)
        elif image.ndim == 2:
            grey = image
        else:
            raise TrackingError(f"an image is (H,W) or (H,W,3), got shape {image.shape}")
        K = np.asarray(K, float)
        if K.shape != (3, 3):
            raise TrackingError(f"K must be 3x3, got {K.shape}")
        corners, ids, _ = self._detector.detectMarkers(grey)
        if ids is None:
            return None
        found = [(int(i), c.reshape(4, 2).astype(np.float64)) for i, c in zip(ids.ravel(), corners, strict=True)]
        found = [(i, c) for i, c in found if i in self._probe_from_marker]
        if not found:
            return None
        dist = np.zeros(5) if dist is None else np.asarray(dist, float)
        # The best-conditioned marker (largest in the image) poses the probe first: both of the poses its
        # square allows, each then refined on every corner found; the one that reprojects best is kept.
        found.sort(key=lambda ic: -cv2.contourArea(ic[1].astype(np.float32)))
        obj = np.vstack([self.rig.corners(i) for i, _ in found])
        pts = np.vstack([c for _, c in found])
        candidates = self._candidates(*found[0], K, dist)
        if len(found) == 1 and prior is not None:
            candidates = [min(candidates, key=lambda T: rotation_angle(T[:3, :3].T @ prior[:3, :3]))]
        best: tuple[float, np.ndarray] | None = None
        for T in candidates:
            if len(found) > 1:
                rvec, _ = cv2.Rodrigues(T[:3, :3])
                ok, rvec, tvec = cv2.solvePnP(
                    obj, pts, K, dist, rvec, T[:3, 3].copy(), useExtrinsicGuess=True, flags=cv2.SOLVEPNP_ITERATIVE
                )
                if not ok:
                    continue
                T = _transform(rvec, tvec)
            rms = _rms(obj, pts, T, K, dist)
            if best is None or rms < best[0]:
                best = (rms, T)
        if best is None:
            return None
        rms, T = best
        confidence = min(1.0, len(found) / 2.0) * float(np.exp(-rms / 2.0))
        return RigObservation(T, tuple(i for i, _ in found), rms, confidence)

    def _candidates(self, marker_id: int, img: np.ndarray, K: np.ndarray, dist: np.ndarray) -> list[np.ndarray]:
        """The ``T_camera_probe`` one marker allows: IPPE's two poses of a square, best first."""
        n, rvecs, tvecs, _ = cv2.solvePnPGeneric(
            _square(self.rig.marker_size), img, K, dist, flags=cv2.SOLVEPNP_IPPE_SQUARE
        )
        marker_to_probe = invert_transform(self._probe_from_marker[marker_id])
        return [_transform(r, t) @ marker_to_probe for r, t in zip(rvecs[:n], tvecs[:n], strict=True)]


def _rms(obj: np.ndarray, pts: np.ndarray, T: np.ndarray, K: np.ndarray, dist: np.ndarray) -> float:
    """RMS reprojection error (pixels) of points ``obj`` (P) under ``T_camera_probe`` against ``pts``."""
    rvec, _ = cv2.Rodrigues(T[:3, :3])
    projected, _ = cv2.projectPoints(obj, rvec, T[:3, 3], K, dist)
    return float(np.sqrt(np.mean(np.sum((projected.reshape(-1, 2) - pts) ** 2, axis=1))))
